//! A small dense network of our own (docs/methods.md#reinforcement-learning-agents): the agents' networks have ≈ 10–20 k parameters
//! and one-hot inputs, where a general tensor library would spend its time on overhead.
//!
//! An [`Mlp`] is a layout, not the numbers: parameters and gradients live in flat `f32` slices
//! owned by the caller, so one optimiser and one global gradient clip can span several networks
//! (A2C/PPO's actor and critic). The first layer takes a one-hot observation, so its forward pass is
//! a row lookup and its gradient touches one row. Weights are stored input-major (row `j` holds the
//! weights from input `j` to every output). One sample at a time ([`Mlp::forward`], for acting),
//! the forward pass is a sum of AXPYs over the inputs that are not zero (ReLU makes many zero), and
//! the backward pass a dot product per input. A minibatch ([`Mlp::forward_batch`],
//! [`Mlp::backward_batch`]) goes through each layer as register-blocked matrix products over every
//! input, zeros included, with each sum in the same order: for finite values the same bits as one
//! sample at a time.
//!
//! Arithmetic has a fixed order (8-lane partial sums for dot products) and uses fused multiply-add
//! everywhere (one rounding, by the hardware where it has FMA, by `libm` otherwise), so results are
//! the same on every x86-64 and AArch64 machine, with or without AVX2.
//!
//! The files: this one has the public types; `layout` places the layers in the flat vector,
//! `init` fills them, `passes` has the forward and backward passes, `norm` the gradient norm.
//! Those are written once over a kernel set (`dispatch`): `kernels` is the portable set, the
//! reference every other must match bit for bit, and `avx2` the x86-64 one.

#[cfg(target_arch = "x86_64")]
mod avx2;
mod dispatch;
mod init;
mod kernels;
mod layout;
mod norm;
mod passes;
#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};

#[cfg(target_arch = "x86_64")]
pub(crate) use avx2::has_avx2;
pub use init::orthonormal;
pub use kernels::tanh;
use layout::Layer;
#[cfg(test)]
pub(crate) use norm::sum_of_squares;
pub(crate) use norm::sum_of_squares_except;

/// Hidden-layer activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Tanh,
}

/// How a layer's weights are initialised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// PyTorch's `nn.Linear` default: weights and biases uniform in ±1/√fan_in.
    PyTorchDefault,
    /// Orthogonal weights with a gain per layer (hidden layers, then output), zero biases
    /// (Stable-Baselines3's `ortho_init`).
    Orthogonal { hidden_gain: f64, output_gain: f64 },
}

/// How an observation (a point's index `o`, `0 ≤ o < n_obs`) enters the network.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Input {
    /// `n_obs` inputs, 1 at `o` and 0 elsewhere (SB3's preprocessing of a `Discrete(n)` space):
    /// the first layer is a row lookup, its gradient touches one row.
    #[default]
    OneHot,
    /// One input holding `x = (o + first) / divisor`, as SB3 sees a `Box(shape=(1,))` it does not
    /// normalise: the first layer is `b + x·w`, its gradient `x·δ`.
    Index { n_obs: usize, first: f32, divisor: f32 },
}

impl Input {
    /// The value of the one input for observation `o` (`Index` only).
    #[inline(always)]
    pub fn x(self, o: usize) -> f32 {
        match self {
            Input::OneHot => 1.0,
            Input::Index { first, divisor, .. } => (o as f32 + first) / divisor,
        }
    }
}

/// An MLP `input(n_obs) → hidden… → n_out`, with `activation` after every hidden layer and a
/// linear output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mlp {
    layers: Vec<Layer>,
    activation: Activation,
    /// How the observation is fed (absent from the state files written before it existed: one-hot).
    #[serde(default, skip_serializing_if = "Input::is_one_hot")]
    input: Input,
    /// Where this network starts in the caller's flat vector.
    start: usize,
    len: usize,
}

/// A network's first-layer weights: one row of `stride` floats per observation, from `offset`
/// (none, `n_obs` 0, for an [`Input::Index`] network, whose one row every sample touches).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OneHotRows {
    pub offset: usize,
    pub stride: usize,
    pub n_obs: usize,
}

/// The activations of one forward pass, kept for the backward pass.
#[derive(Debug, Clone, Default)]
pub struct Trace {
    obs: usize,
    /// `acts[l]`: output of layer `l` (after its activation, except for the last).
    acts: Vec<Vec<f32>>,
    /// Scratch: indices of the non-zero inputs of a layer.
    nonzero: Vec<u32>,
}

impl Trace {
    /// The network's output.
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], Vec::as_slice)
    }
}

/// Reusable scratch space for [`Mlp::backward`].
#[derive(Debug, Clone, Default)]
pub struct Backprop {
    deltas: Vec<f32>,
    nonzero: Vec<u32>,
}

/// Reusable scratch space for [`Mlp::backward_batch`].
#[derive(Debug, Clone, Default)]
pub struct BatchBackprop {
    /// The current layer's deltas, one row of the layer's stride per sample.
    deltas: Vec<f32>,
    /// The deltas of the layer below, the same way.
    below: Vec<f32>,
    /// A narrow layer's weights, output-major.
    transposed: Vec<f32>,
}

/// The activations of a batch of forward passes ([`Mlp::forward_batch`]), kept for
/// [`Mlp::backward_batch`].
#[derive(Debug, Clone, Default)]
pub struct BatchTrace {
    obs: Vec<usize>,
    /// `acts[l]`: the outputs of layer `l` (after its activation, except for the last), one row of
    /// the layer's stride per sample.
    acts: Vec<Vec<f32>>,
    n_out: usize,
    /// The last layer's stride.
    top: usize,
}

impl BatchTrace {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.obs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// The network's output for sample `b`.
    pub fn output(&self, b: usize) -> &[f32] {
        let top = self.acts.last().map_or(&[][..], Vec::as_slice);
        &top[b * self.top..b * self.top + self.n_out]
    }
}
