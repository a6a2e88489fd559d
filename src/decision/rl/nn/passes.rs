//! The forward and backward passes, one sample at a time and by minibatch. Each pass is an [`Op`]
//! written once over a [`Kernels`] set, which [`dispatch`] runs with the best set the CPU has, so
//! the portable and the AVX2 builds are the same code and cannot drift apart.

use super::dispatch::dispatch;
use super::kernels::{Kernels, Op};
use super::{Activation, Backprop, BatchBackprop, BatchTrace, Input, Layer, Mlp, Trace};

impl Activation {
    /// Applies the activation to every element.
    #[inline(always)]
    fn apply_all<K: Kernels>(self, kern: K, xs: &mut [f32]) {
        match self {
            Activation::Relu => {
                for x in xs {
                    *x = x.max(0.0);
                }
            }
            Activation::Tanh => kern.tanh_all(xs),
        }
    }

    /// `delta[j] = f'(x_j) · delta[j]` given the outputs `ys`. A ReLU output of zero passes no
    /// delta down (its derivative there is 0): with AVX2 an AND with a comparison mask (the
    /// compiler's own version is a masked store, very slow on AMD's cores). A tanh output of
    /// exactly zero passes it whole (tanh′(0) = 1): an index network fed x = 0 with zero biases,
    /// as a fresh one is, has every first-layer output exactly 0, and reading those as "no
    /// gradient" would lose observation 0's first update.
    #[inline(always)]
    fn through_nonzero<K: Kernels>(self, kern: K, delta: &mut [f32], ys: &[f32]) {
        kern.through_nonzero(self == Activation::Tanh, delta, ys)
    }
}

/// Writes to `out` the indices of the inputs `xs` a delta passes down to through `activation`,
/// returning how many: the non-zero ones for ReLU, every one for tanh.
#[inline(always)]
fn passing_indices(activation: Activation, xs: &[f32], out: &mut Vec<u32>) -> usize {
    match activation {
        Activation::Relu => nonzero_indices(xs, out),
        Activation::Tanh => {
            out.clear();
            out.extend(0..xs.len() as u32);
            xs.len()
        }
    }
}

/// Writes the indices of the non-zero entries of `xs` to `out` without a data-dependent branch
/// (ReLU zeros are unpredictable), returning how many there are.
#[inline(always)]
fn nonzero_indices(xs: &[f32], out: &mut Vec<u32>) -> usize {
    if out.len() < xs.len() {
        out.resize(xs.len(), 0);
    }
    let mut n = 0;
    for (j, &x) in xs.iter().enumerate() {
        out[n] = j as u32;
        n += usize::from(x != 0.0);
    }
    n
}

impl Mlp {
    /// Forward pass for observation `obs`, keeping the activations in `trace`.
    pub fn forward(&self, params: &[f32], obs: usize, trace: &mut Trace) {
        dispatch(Forward { net: self, params, obs, trace })
    }

    /// Backward pass: adds to `grads` the gradient of a loss whose gradient with respect to the
    /// output of `trace`'s forward pass is `d_out`.
    pub fn backward(&self, params: &[f32], trace: &Trace, d_out: &[f32], grads: &mut [f32], scratch: &mut Backprop) {
        dispatch(Backward { net: self, params, trace, d_out, grads, scratch })
    }

    /// Forward passes for a batch of observations, layer by layer, keeping the activations in
    /// `trace`: each layer is one matrix product over the whole batch, in register blocks, instead
    /// of one row-vector product per sample. Sample by sample the same bits as [`Mlp::forward`].
    pub fn forward_batch(&self, params: &[f32], obs: &[usize], trace: &mut BatchTrace) {
        dispatch(ForwardBatch { net: self, params, obs, trace })
    }

    /// Backward pass for the first `d_outs.len() / n_out` samples of `trace`: adds to `grads` the
    /// gradients of every sample, sample `b`'s output gradient being `d_outs[b·n_out..]`. The same
    /// sums in the same order as calling [`Mlp::backward`] for each sample in turn, so the same
    /// bits, but with the batch's deltas and weight gradients as register-blocked matrix products.
    pub fn backward_batch(
        &self,
        params: &[f32],
        trace: &BatchTrace,
        d_outs: &[f32],
        grads: &mut [f32],
        scratch: &mut BatchBackprop,
    ) {
        dispatch(BackwardBatch { net: self, params, trace, d_outs, grads, scratch })
    }

    /// The delta of the layer below `layer` for one sample: `below = (Wᵀ·d) ⊙ f'(input)` over the
    /// inputs a delta passes to (the others stay 0). Leaves their indices in `nonzero` and returns
    /// how many.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn delta_below<K: Kernels>(
        &self,
        kern: K,
        layer: Layer,
        weights: &[f32],
        input: &[f32],
        d: &[f32],
        below: &mut [f32],
        nonzero: &mut Vec<u32>,
    ) -> usize {
        let stride = layer.stride;
        let n = passing_indices(self.activation, input, nonzero);
        let rows = &nonzero[..n];
        if layer.outputs < 8 {
            // A narrow layer (the output heads) has zero padding lanes: summing only the real
            // outputs, in order, beats an 8-lane reduction.
            for &j in rows {
                let w = &weights[j as usize * stride..];
                below[j as usize] = (0..layer.outputs).fold(0.0f32, |acc, k| w[k].mul_add(d[k], acc));
            }
        } else {
            kern.dot_rows(below, weights, stride, rows, d);
        }
        self.activation.through_nonzero(kern, below, input);
        n
    }
}

/// [`Mlp::forward`]'s arguments.
struct Forward<'a> {
    net: &'a Mlp,
    params: &'a [f32],
    obs: usize,
    trace: &'a mut Trace,
}

impl Op for Forward<'_> {
    type Output = ();

    #[inline(always)]
    fn run<K: Kernels>(self, kern: K) {
        let Forward { net, params, obs, trace } = self;
        trace.obs = obs;
        trace.acts.resize_with(net.layers.len(), Vec::new);
        let last = net.layers.len() - 1;
        for (l, layer) in net.layers.iter().enumerate() {
            let (done, rest) = trace.acts.split_at_mut(l);
            let out = &mut rest[0];
            out.clear();
            out.extend_from_slice(&params[layer.biases()]);
            let weights = &params[layer.weights()];
            let stride = layer.stride;
            if l == 0 {
                match net.input {
                    Input::OneHot => {
                        for (o, w) in out.iter_mut().zip(&weights[obs * stride..(obs + 1) * stride]) {
                            *o += w;
                        }
                    }
                    Input::Index { .. } => kern.axpy(out, net.input.x(obs), &weights[..stride]),
                }
            } else {
                let input = &done[l - 1];
                let n = nonzero_indices(input, &mut trace.nonzero);
                kern.accumulate_rows(out, weights, input, &trace.nonzero[..n], stride);
            }
            if l < last {
                net.activation.apply_all(kern, out);
            } else {
                out.truncate(layer.outputs);
            }
        }
    }
}

/// [`Mlp::backward`]'s arguments.
struct Backward<'a> {
    net: &'a Mlp,
    params: &'a [f32],
    trace: &'a Trace,
    d_out: &'a [f32],
    grads: &'a mut [f32],
    scratch: &'a mut Backprop,
}

impl Op for Backward<'_> {
    type Output = ();

    #[inline(always)]
    fn run<K: Kernels>(self, kern: K) {
        let Backward { net, params, trace, d_out, grads, scratch } = self;
        // `scratch` holds two halves: the current layer's delta and the one below.
        let widest = net.layers.iter().map(|l| l.inputs.max(l.stride)).max().unwrap_or(0);
        if scratch.deltas.len() < 2 * widest {
            scratch.deltas.resize(2 * widest, 0.0);
        }
        let (mut delta, mut next) = scratch.deltas[..2 * widest].split_at_mut(widest);
        delta.fill(0.0);
        delta[..d_out.len()].copy_from_slice(d_out);
        for l in (0..net.layers.len()).rev() {
            let layer = net.layers[l];
            let d = &delta[..layer.stride];
            kern.axpy(&mut grads[layer.biases()], 1.0, d);
            let (gw, weights) = (layer.weights(), &params[layer.weights()]);
            if l == 0 {
                match net.input {
                    Input::OneHot => {
                        let row = layer.offset + trace.obs * layer.stride;
                        kern.axpy(&mut grads[row..row + layer.stride], 1.0, d);
                    }
                    Input::Index { .. } => kern.axpy(&mut grads[gw], net.input.x(trace.obs), d),
                }
                break;
            }
            let input = &trace.acts[l - 1];
            let below = &mut next[..layer.inputs];
            below.fill(0.0);
            let stride = layer.stride;
            let grads_w = &mut grads[gw];
            let n = net.delta_below(kern, layer, weights, input, d, below, &mut scratch.nonzero);
            for &j in &scratch.nonzero[..n] {
                let j = j as usize;
                kern.axpy(&mut grads_w[j * stride..(j + 1) * stride], input[j], d);
            }
            std::mem::swap(&mut delta, &mut next);
        }
    }
}

/// [`Mlp::forward_batch`]'s arguments.
struct ForwardBatch<'a> {
    net: &'a Mlp,
    params: &'a [f32],
    obs: &'a [usize],
    trace: &'a mut BatchTrace,
}

impl Op for ForwardBatch<'_> {
    type Output = ();

    #[inline(always)]
    fn run<K: Kernels>(self, kern: K) {
        let ForwardBatch { net, params, obs, trace } = self;
        let batch = obs.len();
        trace.obs.clear();
        trace.obs.extend_from_slice(obs);
        trace.acts.resize_with(net.layers.len(), Vec::new);
        let last = net.layers.len() - 1;
        for (l, layer) in net.layers.iter().enumerate() {
            let (done, rest) = trace.acts.split_at_mut(l);
            let out = &mut rest[0];
            let stride = layer.stride;
            // Every element is written below (no clearing pass).
            out.resize(batch * stride, 0.0);
            let (weights, bias) = (&params[layer.weights()], &params[layer.biases()]);
            if l == 0 {
                for (row, &o) in out.chunks_exact_mut(stride).zip(obs) {
                    match net.input {
                        Input::OneHot => {
                            for ((x, b), w) in row.iter_mut().zip(bias).zip(&weights[o * stride..(o + 1) * stride]) {
                                *x = b + w;
                            }
                        }
                        Input::Index { .. } => {
                            row.copy_from_slice(bias);
                            kern.axpy(row, net.input.x(o), &weights[..stride]);
                        }
                    }
                }
            } else {
                kern.gemm_acc(out, Some(bias), &done[l - 1], layer.inputs, 1, weights, batch, layer.inputs, stride);
            }
            if l < last {
                net.activation.apply_all(kern, out);
            }
        }
        trace.n_out = net.n_out();
        trace.top = net.layers[last].stride;
    }
}

/// [`Mlp::backward_batch`]'s arguments.
struct BackwardBatch<'a> {
    net: &'a Mlp,
    params: &'a [f32],
    trace: &'a BatchTrace,
    d_outs: &'a [f32],
    grads: &'a mut [f32],
    scratch: &'a mut BatchBackprop,
}

impl Op for BackwardBatch<'_> {
    type Output = ();

    #[inline(always)]
    fn run<K: Kernels>(self, kern: K) {
        let BackwardBatch { net, params, trace, d_outs, grads, scratch } = self;
        let n_out = net.n_out();
        let batch = d_outs.len() / n_out.max(1);
        assert!(batch <= trace.len(), "{batch} output gradients for {} forward passes", trace.len());
        if batch == 0 {
            return;
        }
        let widest = net.layers.iter().map(|l| l.inputs.max(l.stride)).max().unwrap_or(0);
        let s = scratch;
        for v in [&mut s.deltas, &mut s.below] {
            if v.len() < batch * widest {
                v.resize(batch * widest, 0.0);
            }
        }
        let top = net.layers.last().map_or(0, |l| l.stride);
        let (mut delta, mut below) = (&mut s.deltas[..], &mut s.below[..]);
        for b in 0..batch {
            let row = &mut delta[b * top..(b + 1) * top];
            row.fill(0.0);
            row[..n_out].copy_from_slice(&d_outs[b * n_out..(b + 1) * n_out]);
        }
        for l in (0..net.layers.len()).rev() {
            let layer = net.layers[l];
            let stride = layer.stride;
            for b in 0..batch {
                kern.axpy(&mut grads[layer.biases()], 1.0, &delta[b * stride..(b + 1) * stride]);
            }
            if l == 0 {
                for (b, &o) in trace.obs[..batch].iter().enumerate() {
                    let (row, x) = match net.input {
                        Input::OneHot => (layer.offset + o * stride, 1.0),
                        Input::Index { .. } => (layer.offset, net.input.x(o)),
                    };
                    kern.axpy(&mut grads[row..row + stride], x, &delta[b * stride..(b + 1) * stride]);
                }
                break;
            }
            let weights = &params[layer.weights()];
            let inputs = layer.inputs;
            let input = &trace.acts[l - 1][..batch * inputs];
            let below_l = &mut below[..batch * inputs];
            if layer.outputs < 8 {
                // A narrow layer (the output heads): `delta_below` sums only the real outputs, in
                // order. Here the same sums run down 8 rows at a time, over the weights transposed.
                s.transposed.clear();
                s.transposed.resize(layer.outputs * inputs, 0.0);
                for j in 0..inputs {
                    for k in 0..layer.outputs {
                        s.transposed[k * inputs + j] = weights[j * stride + k];
                    }
                }
                below_l.fill(0.0);
                for b in 0..batch {
                    let row = &mut below_l[b * inputs..(b + 1) * inputs];
                    for k in 0..layer.outputs {
                        kern.axpy(row, delta[b * stride + k], &s.transposed[k * inputs..(k + 1) * inputs]);
                    }
                }
            } else {
                kern.dots(below_l, inputs, weights, inputs, delta, batch, stride);
            }
            // For ReLU only inputs that are not zero pass a delta down (`delta_below` skips the others).
            net.activation.through_nonzero(kern, below_l, input);
            // ∂W[j] += Σ_b input_b[j] · delta_b: rows j of the weights, coefficients down the batch.
            kern.gemm_acc(&mut grads[layer.weights()], None, input, 1, inputs, delta, inputs, batch, stride);
            std::mem::swap(&mut delta, &mut below);
        }
    }
}
