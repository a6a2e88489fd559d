//! Micro-benchmark of the RL network kernels on the study's DQN shape (one-hot 81 → 64 → 64 → 2):
//! one forward pass, one forward + backward pass, a DQN minibatch's batched passes (26 distinct
//! observations), one Adam step.
//! `cargo run --release --example nn_micro`

use rand::SeedableRng;
use staygo_agent::decision::rl::nn::{Activation, Backprop, BatchBackprop, BatchTrace, Init, Mlp, Trace};
use staygo_agent::decision::rl::optim::Adam;

fn main() {
    let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(1);
    let net = Mlp::new(81, &[64, 64], 2, Activation::Relu, 0);
    let mut params = vec![0f32; net.len()];
    net.init(&mut params, Init::PyTorchDefault, &mut rng);
    let mut trace = Trace::default();
    let n = 1_000_000;
    let start = std::time::Instant::now();
    let mut checksum = 0.0;
    for i in 0..n {
        net.forward(&params, i % 81, &mut trace);
        checksum += trace.output()[0];
    }
    println!("forward: {:.0} ns (checksum {checksum})", start.elapsed().as_nanos() as f64 / n as f64);
    let mut grads = vec![0f32; net.len()];
    let mut scratch = Backprop::default();
    let start = std::time::Instant::now();
    for i in 0..n {
        net.forward(&params, i % 81, &mut trace);
        net.backward(&params, &trace, &[0.1, 0.0], &mut grads, &mut scratch);
    }
    println!("forward + backward: {:.0} ns", start.elapsed().as_nanos() as f64 / n as f64);
    // A DQN minibatch has ≈ 26 distinct observations of 81.
    let obs: Vec<usize> = (0..26).map(|i| (i * 7) % 81).collect();
    let d_outs: Vec<f32> = (0..obs.len() * 2).map(|i| ((i as f32) * 0.7).sin() * 0.01).collect();
    let (mut batch, mut back) = (BatchTrace::default(), BatchBackprop::default());
    let reps = 100_000;
    let start = std::time::Instant::now();
    for _ in 0..reps {
        net.forward_batch(&params, &obs, &mut batch);
        net.backward_batch(&params, &batch, &d_outs, &mut grads, &mut back);
    }
    let per = start.elapsed().as_nanos() as f64 / reps as f64;
    println!(
        "batched forward + backward of {} samples: {:.1} µs ({:.0} ns per sample)",
        obs.len(),
        per / 1000.0,
        per / obs.len() as f64
    );
    let mut adam = Adam::new(net.len(), 1e-4, 1e-8);
    let steps = 20_000;
    let start = std::time::Instant::now();
    for _ in 0..steps {
        adam.update(&mut params, &mut grads.clone(), 1.0);
    }
    let per_step = start.elapsed().as_nanos() as f64 / steps as f64;
    println!("Adam step: {:.1} µs ({:.2} ns per parameter)", per_step / 1000.0, per_step / net.len() as f64);
}
