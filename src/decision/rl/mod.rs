pub mod nn;
pub mod optim;
