//! The network's unit tests: the passes against finite differences and against each other, and
//! every kernel set against the portable one, bit for bit, on shapes with every leftover.

use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};

#[cfg(target_arch = "x86_64")]
use super::avx2::Avx2;
use super::kernels::Kernels;
use super::kernels::{Portable, dot, dots, gemm_acc, sum_of_squares_blocks};
use super::norm::dense_blocks;
use super::*;

#[test]
fn tanh_is_within_two_ulp_and_the_same_in_every_lane_width() {
    let ulps = |a: f32, b: f32| (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs();
    let mut xs = vec![0.0f32, -0.0, 0.4999999, 0.5, -0.5, 9.5, 10.0, -30.0, 1e30, 1e-30, -1e-40];
    let mut x = 1e-6f32;
    while x < 12.0 {
        xs.extend([x, -x, x * 1.37, -x * 1.61]);
        x *= 1.01;
    }
    let mut worst = 0;
    for &x in &xs {
        let exact = (x as f64).tanh() as f32;
        worst = worst.max(ulps(tanh(x), exact));
    }
    assert!(worst <= 2, "worst error {worst} ulp");
    // Every kernel set (the AVX2 loop where present) gives the scalar function's bits, chunk and
    // tail alike.
    let check = |name: &str, vector: &[f32]| {
        for (v, &x) in vector.iter().zip(&xs) {
            assert_eq!(v.to_bits(), tanh(x).to_bits(), "{name} tanh({x})");
        }
    };
    let mut vector = xs.clone();
    Portable.tanh_all(&mut vector);
    check("portable", &vector);
    #[cfg(target_arch = "x86_64")]
    if let Some(avx2) = Avx2::detect() {
        let mut vector = xs.clone();
        avx2.tanh_all(&mut vector);
        check("AVX2", &vector);
    }
}

#[test]
fn sum_of_squares_is_exact_on_integers_and_the_same_everywhere() {
    // 1² + … + 77² = 77·78·155/6, exactly representable: every order gives it.
    let xs: Vec<f32> = (1..=77).map(|i| i as f32).collect();
    assert_eq!(sum_of_squares(&xs), 155_155.0);
    let ys: Vec<f32> = (0..1003).map(|i| (i as f32 * 0.731).sin()).collect();
    let exact: f64 = ys.iter().map(|&y| f64::from(y) * f64::from(y)).sum();
    assert!((f64::from(sum_of_squares(&ys)) - exact).abs() < 1e-4);
}

#[test]
fn batched_passes_give_the_bits_of_sample_by_sample() {
    let bits = |xs: &[f32]| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for activation in [Activation::Relu, Activation::Tanh] {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let net = Mlp::new(11, &[64, 64], 2, activation, 3);
        let mut params = vec![0f32; net.end()];
        net.init(&mut params, Init::PyTorchDefault, &mut rng);
        // An odd batch, repeated observations: every block shape and leftover of the kernels.
        let obs = [3usize, 7, 3, 0, 10, 7, 7, 1, 5];
        let traces: Vec<Trace> = obs
            .iter()
            .map(|&o| {
                let mut t = Trace::default();
                net.forward(&params, o, &mut t);
                t
            })
            .collect();
        let mut batch = BatchTrace::default();
        net.forward_batch(&params, &obs, &mut batch);
        assert_eq!(batch.len(), obs.len());
        for (b, t) in traces.iter().enumerate() {
            assert_eq!(bits(batch.output(b)), bits(t.output()), "{activation:?} output {b}");
        }
        let d_outs: Vec<f32> = (0..obs.len() * 2).map(|i| ((i as f32) * 0.7).sin() * 0.1).collect();
        let mut one_by_one = vec![0f32; net.end()];
        let mut scratch = Backprop::default();
        for (b, t) in traces.iter().enumerate() {
            net.backward(&params, t, &d_outs[b * 2..b * 2 + 2], &mut one_by_one, &mut scratch);
        }
        let mut batched = vec![0f32; net.end()];
        net.backward_batch(&params, &batch, &d_outs, &mut batched, &mut BatchBackprop::default());
        assert_eq!(bits(&batched), bits(&one_by_one), "{activation:?}");
        assert!(batched.iter().filter(|g| **g != 0.0).count() > 1000);
        // Fewer output gradients than forward passes: the first samples only.
        let mut first = vec![0f32; net.end()];
        let mut reference = vec![0f32; net.end()];
        net.backward_batch(&params, &batch, &d_outs[..8], &mut first, &mut BatchBackprop::default());
        for (b, t) in traces[..4].iter().enumerate() {
            net.backward(&params, t, &d_outs[b * 2..b * 2 + 2], &mut reference, &mut scratch);
        }
        assert_eq!(bits(&first), bits(&reference), "{activation:?}, 4 of 9");
        // No output gradients: nothing to add.
        let mut none = vec![0f32; net.end()];
        net.backward_batch(&params, &batch, &[], &mut none, &mut BatchBackprop::default());
        assert!(none.iter().all(|g| g.to_bits() == 0));
    }
}

#[test]
fn matrix_kernels_give_the_same_bits_with_and_without_avx2() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut random = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
    let bits = |xs: &[f32]| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    // Shapes with every leftover: rows and columns not multiples of the register blocks.
    for (rows, inner, stride) in [
        (7usize, 13usize, 24usize),
        (4, 64, 64),
        (1, 5, 8),
        (9, 3, 16),
        (5, 8, 16),
        (6, 9, 64),
        (5, 9, 64),
        (1, 7, 72),
        (3, 6, 56),
        (7, 10, 8),
        (13, 5, 8),
    ] {
        let (a, b, c0) = (random(rows * inner), random(inner * stride), random(rows * stride));
        let mut want = c0.clone();
        for r in 0..rows {
            for t in 0..inner {
                for k in 0..stride {
                    want[r * stride + k] = a[r * inner + t].mul_add(b[t * stride + k], want[r * stride + k]);
                }
            }
        }
        let mut portable = c0.clone();
        gemm_acc(&mut portable, None, &a, inner, 1, &b, rows, inner, stride);
        assert_eq!(bits(&portable), bits(&want), "gemm {rows}×{inner}×{stride}");
        // The transposed coefficients (the weight-gradient form) give the same.
        let mut a_t = vec![0f32; rows * inner];
        for r in 0..rows {
            for t in 0..inner {
                a_t[t * rows + r] = a[r * inner + t];
            }
        }
        let mut transposed = c0.clone();
        gemm_acc(&mut transposed, None, &a_t, 1, rows, &b, rows, inner, stride);
        assert_eq!(bits(&transposed), bits(&want));
        // Starting every row from one bias row instead of from `c`.
        let bias = random(stride);
        let mut from_bias = vec![f32::NAN; rows * stride];
        gemm_acc(&mut from_bias, Some(&bias), &a, inner, 1, &b, rows, inner, stride);
        let mut want_bias = bias.repeat(rows);
        gemm_acc(&mut want_bias, None, &a, inner, 1, &b, rows, inner, stride);
        assert_eq!(bits(&from_bias), bits(&want_bias), "gemm from a bias row");
        #[cfg(target_arch = "x86_64")]
        if let Some(avx2) = Avx2::detect() {
            let mut fast = vec![f32::NAN; rows * stride];
            avx2.gemm_acc(&mut fast, Some(&bias), &a, inner, 1, &b, rows, inner, stride);
            assert_eq!(bits(&fast), bits(&want_bias), "AVX2 gemm from a bias row");
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(avx2) = Avx2::detect() {
            let mut fast = c0.clone();
            avx2.gemm_acc(&mut fast, None, &a_t, 1, rows, &b, rows, inner, stride);
            assert_eq!(bits(&fast), bits(&want), "AVX2 gemm {rows}×{inner}×{stride}");
        }
        // An empty sum: the bias rows, or `c` untouched, from empty coefficients and rows.
        let mut empty = c0.clone();
        gemm_acc(&mut empty, Some(&bias), &[], inner, 1, &[], rows, 0, stride);
        assert_eq!(bits(&empty), bits(&bias.repeat(rows)));
        #[cfg(target_arch = "x86_64")]
        if let Some(avx2) = Avx2::detect() {
            let mut fast = c0.clone();
            avx2.gemm_acc(&mut fast, None, &[], 1, rows, &[], rows, 0, stride);
            assert_eq!(bits(&fast), bits(&c0));
            avx2.gemm_acc(&mut fast, Some(&bias), &[], 1, rows, &[], rows, 0, stride);
            assert_eq!(bits(&fast), bits(&bias.repeat(rows)));
        }
        // Dots: rows of `b` against rows of `c0`, into rows of `os`.
        let (n_rows, batch, os) = (inner, rows, inner + 3);
        let mut portable = vec![0f32; batch * os];
        dots(&mut portable, os, &b, n_rows, &c0, batch, stride);
        for bb in 0..batch {
            for j in 0..n_rows {
                let want = dot(&b[j * stride..(j + 1) * stride], &c0[bb * stride..(bb + 1) * stride]);
                assert_eq!(portable[bb * os + j].to_bits(), want.to_bits(), "dot {bb},{j}");
            }
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(avx2) = Avx2::detect() {
            let mut fast = vec![0f32; batch * os];
            avx2.dots(&mut fast, os, &b, n_rows, &c0, batch, stride);
            assert_eq!(bits(&fast), bits(&portable), "AVX2 dots {n_rows}×{batch}×{stride}");
        }
    }
}

fn check_gradients(activation: Activation) {
    let net = Mlp::new(7, &[9, 6], 3, activation, 0);
    let checked = check_net_gradients(&net, Init::PyTorchDefault, 4, 3);
    assert!(checked > 15, "only {checked} non-zero gradients");
}

#[test]
fn gradients_match_finite_differences_tanh() {
    check_gradients(Activation::Tanh);
}

#[test]
fn gradients_match_finite_differences_relu() {
    check_gradients(Activation::Relu);
}

#[test]
fn one_hot_rows_outside_the_observation_get_no_gradient() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let net = Mlp::new(5, &[4], 2, Activation::Tanh, 0);
    let mut params = vec![0f32; net.len()];
    net.init(&mut params, Init::PyTorchDefault, &mut rng);
    let mut t = Trace::default();
    net.forward(&params, 2, &mut t);
    let mut g = vec![0f32; net.len()];
    net.backward(&params, &t, &[1.0, 0.0], &mut g, &mut Backprop::default());
    let first = net.layers[0];
    for obs in [0, 1, 3, 4] {
        assert!(g[first.row(obs)].iter().all(|&x| x == 0.0));
    }
    assert!(g[first.row(2)].iter().any(|&x| x != 0.0));
}

/// The rows a batched backward pass leaves alone are exactly those `OneHotRows::others` names,
/// and the gradient norm that skips them has the full sum's bits.
#[test]
fn untouched_rows_are_the_zero_gradient_and_the_norm_skips_them() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // Starting at 3, the rows of 8 cross the blocks of 32 at odd places.
    let net = Mlp::new(30, &[8, 8], 2, Activation::Tanh, 3);
    let mut params = vec![0f32; net.end()];
    net.init(&mut params, Init::PyTorchDefault, &mut rng);
    let obs = [17usize, 4, 5, 17, 29];
    let mut trace = BatchTrace::default();
    net.forward_batch(&params, &obs, &mut trace);
    let d_outs = [0.3, -0.2, 0.1, 0.5, -0.7, 0.2, 0.4, 0.1, 0.9, -0.3];
    let mut grads = vec![0f32; net.end()];
    net.backward_batch(&params, &trace, &d_outs, &mut grads, &mut BatchBackprop::default());
    let rows = net.one_hot_rows();
    assert_eq!((rows.offset, rows.stride, rows.n_obs), (3, 8, 30));
    // An entry already there stays: `others` appends.
    let mut zero = Vec::new();
    zero.push(0..1);
    rows.others(&[4, 5, 17, 29], &mut zero);
    let row = |o| rows.row(o);
    assert_eq!(zero, [0..1, row(0).start..row(4).start, row(6).start..row(17).start, row(18).start..row(29).start]);
    zero.remove(0);
    for (i, g) in grads.iter().enumerate().skip(3) {
        if zero.iter().any(|z| z.contains(&i)) {
            assert_eq!(g.to_bits(), 0, "element {i} is in an untouched row");
        }
    }
    for o in [4, 5, 17, 29] {
        assert!(grads[row(o)].iter().any(|&g| g != 0.0), "row {o} has a gradient");
    }
    assert_eq!(sum_of_squares_except(&grads, &zero).to_bits(), sum_of_squares(&grads).to_bits());
    // No observation: the whole first layer; every observation: nothing.
    let mut all = Vec::new();
    rows.others(&[], &mut all);
    assert_eq!(all, [net.layers[0].weights()]);
    all.clear();
    rows.others(&(0..30).collect::<Vec<_>>(), &mut all);
    assert!(all.is_empty());
}

/// Skipping the blocks of 32 wholly inside zero ranges gives the full sum's bits, in both
/// kernels, whatever the ranges' alignment.
#[test]
fn the_sum_of_squares_skips_whole_zero_blocks_only() {
    let mut xs: Vec<f32> = (0..1003).map(|i| (i as f32 * 0.731).sin()).collect();
    let zero = [5..70, 100..101, 128..400, 990..1003];
    for z in &zero {
        xs[z.clone()].fill(0.0);
    }
    let n_blocks = xs.len() / 32;
    assert_eq!(dense_blocks(n_blocks, &zero).collect::<Vec<_>>(), [0..1, 2..4, 12..31]);
    assert!(dense_blocks(n_blocks, &[]).eq(std::iter::once(0..31)));
    assert_eq!(dense_blocks(n_blocks, std::slice::from_ref(&(0..1003))).count(), 0);
    let skipping = sum_of_squares_blocks(&xs, dense_blocks(n_blocks, &zero));
    assert_eq!(skipping.to_bits(), sum_of_squares_blocks(&xs, std::iter::once(0..n_blocks)).to_bits());
    #[cfg(target_arch = "x86_64")]
    if let Some(avx2) = Avx2::detect() {
        let fast = avx2.sum_of_squares_blocks(&xs, dense_blocks(n_blocks, &zero));
        assert_eq!(fast.to_bits(), skipping.to_bits());
    }
    assert_eq!(sum_of_squares_except(&xs, &zero).to_bits(), sum_of_squares(&xs).to_bits());
}

#[test]
fn orthogonal_init_is_orthogonal_with_its_gain() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for (rows, cols) in [(81, 64), (64, 64), (64, 2)] {
        let m = orthonormal(rows, cols, &mut rng);
        let (n, along_rows) = if rows >= cols { (cols, false) } else { (rows, true) };
        for a in 0..n {
            for b in 0..n {
                let d: f64 = if along_rows {
                    (0..cols).map(|k| m[a * cols + k] * m[b * cols + k]).sum()
                } else {
                    (0..rows).map(|k| m[k * cols + a] * m[k * cols + b]).sum()
                };
                let expected = if a == b { 1.0 } else { 0.0 };
                assert!((d - expected).abs() < 1e-9, "{rows}x{cols} [{a},{b}] = {d}");
            }
        }
    }
    let net = Mlp::new(81, &[64, 64], 2, Activation::Tanh, 0);
    let mut params = vec![1f32; net.len()];
    net.init(&mut params, Init::Orthogonal { hidden_gain: 2f64.sqrt(), output_gain: 0.01 }, &mut rng);
    let out = net.layers[2];
    let norm: f32 = params[out.weights()].iter().map(|x| x * x).sum::<f32>();
    assert_eq!(out.stride, 8);
    assert!((norm - 2.0 * 0.0001).abs() < 1e-6, "two orthonormal columns scaled by 0.01: {norm}");
    assert!(params[out.biases()].iter().all(|&b| b == 0.0));
}

#[test]
fn pytorch_default_init_is_bounded_by_one_over_sqrt_fan_in() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let net = Mlp::new(81, &[64, 64], 2, Activation::Relu, 0);
    let mut params = vec![0f32; net.len()];
    net.init(&mut params, Init::PyTorchDefault, &mut rng);
    let l1 = net.layers[1];
    let bound = 1.0 / 8.0;
    assert!(params[l1.weights()].iter().all(|x| x.abs() <= bound));
    assert!(params[l1.weights()].iter().any(|x| x.abs() > 0.9 * bound));
    // The 2-wide output layer is padded to 8 columns of zeros.
    assert_eq!(net.len(), 81 * 64 + 64 + 64 * 64 + 64 + 64 * 8 + 8);
    let out = net.layers[2];
    assert!((0..64).all(|j| params[out.row(j)][2..].iter().all(|&x| x == 0.0)));
}

#[test]
fn dot_is_exact_on_small_integers_and_handles_tails() {
    let x: Vec<f32> = (0..13).map(|i| i as f32).collect();
    assert_eq!(dot(&x, &x), (0..13).map(|i| (i * i) as f32).sum::<f32>());
}

/// An index network, as the agents build one: `n` points, the study's numbering (x = o + 2).
fn index_net(n: usize, hidden: &[usize], n_out: usize, activation: Activation, first: f32) -> Mlp {
    Mlp::with_input(Input::Index { n_obs: n, first, divisor: 1.0 }, n, hidden, n_out, activation, 0)
}

/// The loss `Σ c_k · out_k` at `obs` and its gradient by central finite differences (in f64 around
/// f32), after `init`: every parameter agrees; returns how many gradients are not zero.
fn check_net_gradients(net: &Mlp, init: Init, obs: usize, seed: u64) -> usize {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut params = vec![0f32; net.len()];
    net.init(&mut params, init, &mut rng);
    let c = [0.7f32, -1.3, 0.4];
    let loss = |p: &[f32]| {
        let mut t = Trace::default();
        net.forward(p, obs, &mut t);
        t.output().iter().zip(&c).map(|(o, c)| f64::from(o * c)).sum::<f64>()
    };
    let mut trace = Trace::default();
    net.forward(&params, obs, &mut trace);
    let mut grads = vec![0f32; net.len()];
    net.backward(&params, &trace, &c[..net.n_out()], &mut grads, &mut Backprop::default());
    let h = 1e-3f32;
    let mut checked = 0;
    for i in 0..params.len() {
        let mut plus = params.clone();
        plus[i] += h;
        let mut minus = params.clone();
        minus[i] -= h;
        let numeric = (loss(&plus) - loss(&minus)) / (2.0 * f64::from(h));
        let analytic = f64::from(grads[i]);
        assert!((numeric - analytic).abs() < 2e-3 * (1.0 + numeric.abs()), "param {i}: {analytic} vs {numeric}");
        checked += usize::from(analytic != 0.0);
    }
    checked
}

#[test]
fn index_gradients_match_finite_differences() {
    for activation in [Activation::Relu, Activation::Tanh] {
        // x = 6 and x = 2: the first layer's weights get x·δ, its biases δ.
        for obs in [4, 0] {
            let net = index_net(7, &[9, 6], 3, activation, 2.0);
            let checked = check_net_gradients(&net, Init::PyTorchDefault, obs, 3);
            assert!(checked > 15, "{activation:?} obs {obs}: only {checked} non-zero gradients");
        }
    }
}

/// The trap of a fresh A2C/PPO agent: x = 0 and zero biases make every tanh output of the first
/// layer exactly 0, where tanh′ is 1, not 0: the first layer's biases must still get a gradient.
#[test]
fn a_tanh_output_of_exactly_zero_passes_its_gradient() {
    let net = index_net(5, &[8, 8], 3, Activation::Tanh, 0.0);
    let init = Init::Orthogonal { hidden_gain: 2f64.sqrt(), output_gain: 1.0 };
    let mut params = vec![0f32; net.len()];
    net.init(&mut params, init, &mut ChaCha8Rng::seed_from_u64(8));
    let mut t = Trace::default();
    net.forward(&params, 0, &mut t);
    assert!(t.acts[0][..8].iter().all(|&a| a == 0.0), "x = 0 with zero biases: {:?}", t.acts[0]);
    // The finite differences see the biases move the loss; the backward pass must too.
    assert!(check_net_gradients(&net, init, 0, 8) > 10);
    let mut g = vec![0f32; net.len()];
    net.backward(&params, &t, &[0.7, -1.3, 0.4], &mut g, &mut Backprop::default());
    let first = net.layers[0];
    assert!(g[first.biases()][..8].iter().all(|&b| b != 0.0), "{:?}", &g[first.biases()]);
    assert!(g[first.weights()].iter().all(|&w| w == 0.0), "x = 0: no weight gradient");
    // The batched pass agrees.
    let mut batch = BatchTrace::default();
    net.forward_batch(&params, &[0], &mut batch);
    let mut gb = vec![0f32; net.len()];
    net.backward_batch(&params, &batch, &[0.7, -1.3, 0.4], &mut gb, &mut BatchBackprop::default());
    assert_eq!(gb.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), g.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
}

#[test]
fn index_batched_passes_give_the_bits_of_sample_by_sample() {
    let bits = |xs: &[f32]| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for activation in [Activation::Relu, Activation::Tanh] {
        for first in [0.0, 2.0] {
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let net = index_net(11, &[64, 64], 2, activation, first);
            let mut params = vec![0f32; net.end()];
            net.init(&mut params, Init::PyTorchDefault, &mut rng);
            let obs = [3usize, 7, 3, 0, 10, 7, 7, 1, 5];
            let mut batch = BatchTrace::default();
            net.forward_batch(&params, &obs, &mut batch);
            let d_outs: Vec<f32> = (0..obs.len() * 2).map(|i| ((i as f32) * 0.7).sin() * 0.1).collect();
            let mut one_by_one = vec![0f32; net.end()];
            for (b, &o) in obs.iter().enumerate() {
                let mut t = Trace::default();
                net.forward(&params, o, &mut t);
                assert_eq!(bits(batch.output(b)), bits(t.output()), "{activation:?} output {b}");
                net.backward(&params, &t, &d_outs[b * 2..b * 2 + 2], &mut one_by_one, &mut Backprop::default());
            }
            let mut batched = vec![0f32; net.end()];
            net.backward_batch(&params, &batch, &d_outs, &mut batched, &mut BatchBackprop::default());
            assert_eq!(bits(&batched), bits(&one_by_one), "{activation:?} first {first}");
            // The samples move the one input row (but for ReLU units off at every sample).
            let moved = batched[net.layers[0].weights()][..64].iter().filter(|&&g| g != 0.0).count();
            assert!(moved > 20, "{activation:?}: {moved} of 64");
        }
    }
}

/// SB3's init of a `Linear(1, 64)`: orthogonal (a 64×1 matrix, so one unit column) times √2, zero
/// bias; PyTorch's default for DQN: uniform in ±1/√1.
#[test]
fn the_one_input_layer_is_initialised_as_sb3_does() {
    let net = index_net(81, &[64, 64], 2, Activation::Tanh, 2.0);
    assert_eq!(net.inputs(), 1);
    assert_eq!(net.observations(), 81);
    assert_eq!(net.len(), 64 + 64 + 64 * 64 + 64 + 64 * 8 + 8);
    let one_hot = Mlp::new(81, &[64, 64], 2, Activation::Tanh, 0);
    assert!(net.len() * 2 < one_hot.len() + 64 * 8, "{} against {}", net.len(), one_hot.len());
    let first = net.layers[0];
    let mut worst = 0f64;
    for seed in 0..20 {
        let mut params = vec![1f32; net.len()];
        net.init(
            &mut params,
            Init::Orthogonal { hidden_gain: 2f64.sqrt(), output_gain: 0.01 },
            &mut ChaCha8Rng::seed_from_u64(seed),
        );
        let norm: f64 = params[first.weights()].iter().map(|&w| f64::from(w) * f64::from(w)).sum();
        worst = worst.max((norm - 2.0).abs());
        assert!(params[first.biases()].iter().all(|&b| b == 0.0));
    }
    assert!(worst < 1e-5, "|w|² = 2 for every seed, off by {worst}");
    // PyTorch's default over many draws: uniform in ±1, variance 1/3.
    let mut ws = Vec::new();
    for seed in 0..50 {
        let mut params = vec![0f32; net.len()];
        net.init(&mut params, Init::PyTorchDefault, &mut ChaCha8Rng::seed_from_u64(seed));
        ws.extend_from_slice(&params[first.weights()]);
        ws.extend_from_slice(&params[first.biases()]);
    }
    assert!(ws.iter().all(|w| w.abs() <= 1.0));
    let mean = ws.iter().map(|&w| f64::from(w)).sum::<f64>() / ws.len() as f64;
    let var = ws.iter().map(|&w| (f64::from(w) - mean).powi(2)).sum::<f64>() / ws.len() as f64;
    assert!(mean.abs() < 0.03 && (var - 1.0 / 3.0).abs() < 0.02, "mean {mean}, variance {var}");
}

/// An index network has no one-hot rows: the sparse-gradient bookkeeping leaves it whole.
#[test]
fn an_index_network_has_no_rows_to_skip() {
    let net = index_net(9, &[8], 2, Activation::Relu, 2.0);
    let rows = net.one_hot_rows();
    assert_eq!(rows.n_obs, 0);
    let mut out = Vec::new();
    rows.others(&[0, 3], &mut out);
    assert!(out.is_empty(), "{out:?}");
}
