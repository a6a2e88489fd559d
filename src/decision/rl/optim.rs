//! Optimisers with PyTorch's update rules (Adam, RMSprop without momentum) and global
//! gradient-norm clipping, over one flat parameter vector.
//!
//! The loops are written with AVX2/FMA intrinsics where the CPU has them (the compiler's own
//! vectorisation of the portable loops shuffled lanes and ran 4× slower); both versions do the same
//! IEEE operations lane by lane, so the results are the same bits. The one liberty against PyTorch's
//! operation order: Adam's `√v / √(1 − β2^t) + ε` is one FMA with the reciprocal of the bias
//! correction, one division fewer per parameter (the difference is within an ulp).

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::decision::rl::nn::OneHotRows;

/// One Adam step's constants, the same for every parameter.
#[derive(Clone, Copy)]
struct AdamStep {
    b1: f32,
    b2: f32,
    eps: f32,
    step_size: f32,
    inv_bc2_sqrt: f32,
}

impl AdamStep {
    #[inline(always)]
    fn apply(&self, p: &mut f32, g: f32, m: &mut f32, v: &mut f32) {
        *m = self.b1.mul_add(*m, (1.0 - self.b1) * g);
        *v = self.b2.mul_add(*v, (1.0 - self.b2) * g * g);
        let denom = v.sqrt().mul_add(self.inv_bc2_sqrt, self.eps);
        *p -= (self.step_size * *m) / denom;
    }
}

/// `torch.optim.Adam` (no weight decay, not amsgrad).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub step: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl Adam {
    pub fn new(n: usize, lr: f32, eps: f32) -> Adam {
        Adam { lr, beta1: 0.9, beta2: 0.999, eps, step: 0, m: vec![0.0; n], v: vec![0.0; n] }
    }

    /// `p -= lr / (1 − β1^t) · m / (√v / √(1 − β2^t) + ε)` for the gradient `scale · grads`
    /// (the clipping coefficient of [`clip_scale`], applied here instead of in a pass of its own).
    /// Consumes the gradient: `grads` is left zero for the next backward pass, which saves the
    /// separate pass that would clear it.
    pub fn update(&mut self, params: &mut [f32], grads: &mut [f32], scale: f32) {
        self.step += 1;
        let t = self.step as i32;
        let k = AdamStep {
            b1: self.beta1,
            b2: self.beta2,
            eps: self.eps,
            step_size: self.lr / (1.0 - self.beta1.powi(t)),
            inv_bc2_sqrt: 1.0 / (1.0 - self.beta2.powi(t)).sqrt(),
        };
        let n = params.len().min(grads.len()).min(self.m.len()).min(self.v.len());
        // How many elements the AVX2 path did; the portable loop does the rest (all on other CPUs).
        #[cfg(target_arch = "x86_64")]
        let done = if crate::decision::rl::nn::has_avx2() {
            // SAFETY: AVX2 and FMA were detected at run time.
            unsafe { avx::adam(&k, scale, &mut params[..n], &mut grads[..n], &mut self.m[..n], &mut self.v[..n]) }
        } else {
            0
        };
        #[cfg(not(target_arch = "x86_64"))]
        let done = 0;
        for i in done..n {
            k.apply(&mut params[i], grads[i] * scale, &mut self.m[i], &mut self.v[i]);
            grads[i] = 0.0;
        }
    }
}

/// `torch.optim.RMSprop` (no momentum, not centred): ε is added outside the square root.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RmsProp {
    pub lr: f32,
    pub alpha: f32,
    pub eps: f32,
    pub square_avg: Vec<f32>,
}

impl RmsProp {
    pub fn new(n: usize, lr: f32, alpha: f32, eps: f32) -> RmsProp {
        RmsProp { lr, alpha, eps, square_avg: vec![0.0; n] }
    }

    /// `v = α·v + (1 − α)·g²; p -= lr · g / (√v + ε)` for `g = scale · grads` (as [`Adam::update`],
    /// which see; `grads` is left zero). A zero gradient only decays `v`: `α·v + 0` and `p − 0` are
    /// exactly what the full update computes, so those elements skip the rest.
    pub fn update(&mut self, params: &mut [f32], grads: &mut [f32], scale: f32) {
        let n = params.len().min(grads.len()).min(self.square_avg.len());
        self.dense(&mut params[..n], &mut grads[..n], 0, scale);
    }

    /// [`RmsProp::update`] for a gradient that is +0 in `sparsity.zero` (the one-hot rows of the
    /// observations not in the batch). There only `v` would change, by `α·v` once per step: each
    /// row counts the decays it misses instead, and catches up on them (the same multiplications,
    /// in registers) before its next gradient or at [`RmsProp::settle`]. The same bits as `update`
    /// once settled, without reading and writing the idle rows every step.
    pub fn update_sparse(&mut self, params: &mut [f32], grads: &mut [f32], scale: f32, sparsity: &mut Sparsity) {
        let n = params.len().min(grads.len()).min(self.square_avg.len());
        let alpha = self.alpha;
        for (rows, pending) in sparsity.rows.iter().zip(&mut sparsity.pending) {
            for &o in sparsity.sorted.iter().filter(|&&o| o < rows.n_obs) {
                decay_times(alpha, &mut self.square_avg[rows.row(o)], std::mem::take(&mut pending[o]));
            }
        }
        let mut at = 0;
        for z in sparsity.zero.iter().chain(std::iter::once(&(n..n))) {
            let (start, end) = (z.start.clamp(at, n), z.end.clamp(at, n));
            self.dense(&mut params[at..start], &mut grads[at..start], at, scale);
            debug_assert!(grads[start..end].iter().all(|g| g.to_bits() == 0), "a gradient in {z:?} is not +0");
            at = end;
        }
        for (rows, pending) in sparsity.rows.iter().zip(&mut sparsity.pending) {
            for k in pending.iter_mut() {
                *k += 1;
            }
            for &o in sparsity.sorted.iter().filter(|&&o| o < rows.n_obs) {
                pending[o] = 0;
            }
        }
    }

    /// Applies the decays [`RmsProp::update_sparse`] deferred, leaving `v` as `update` would have.
    pub fn settle(&mut self, sparsity: &mut Sparsity) {
        for (rows, pending) in sparsity.rows.iter().zip(&mut sparsity.pending) {
            for (o, k) in pending.iter_mut().enumerate() {
                decay_times(self.alpha, &mut self.square_avg[rows.row(o)], std::mem::take(k));
            }
        }
    }

    /// The full update of the elements from `offset` on.
    fn dense(&mut self, params: &mut [f32], grads: &mut [f32], offset: usize, scale: f32) {
        let (lr, a, eps) = (self.lr, self.alpha, self.eps);
        let v = &mut self.square_avg[offset..offset + params.len()];
        #[cfg(target_arch = "x86_64")]
        let done = if crate::decision::rl::nn::has_avx2() {
            // SAFETY: AVX2 and FMA were detected at run time.
            unsafe { avx::rmsprop(lr, a, eps, scale, params, grads, v) }
        } else {
            0
        };
        #[cfg(not(target_arch = "x86_64"))]
        let done = 0;
        for i in done..params.len() {
            let (g, v) = (grads[i] * scale, &mut v[i]);
            grads[i] = 0.0;
            *v = a.mul_add(*v, (1.0 - a) * g * g);
            if g != 0.0 {
                params[i] -= (lr * g) / (v.sqrt() + eps);
            }
        }
    }
}

/// `k` of RMSprop's steps for a gradient of +0: `fma(α, v, (1 − α)·0·0) = α·v` exactly, one
/// rounding each, `k` times over.
fn decay_times(alpha: f32, v: &mut [f32], k: u32) {
    if k == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    let done = if crate::decision::rl::nn::has_avx2() {
        // SAFETY: AVX2 was detected at run time.
        unsafe { avx::scale_times(alpha, v, k) }
    } else {
        0
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    for x in &mut v[done..] {
        for _ in 0..k {
            *x *= alpha;
        }
    }
}

/// Which parts of a gradient a batch leaves zero: the one-hot rows of the observations it does not
/// contain. The gradient norm skips them ([`clip_scale`] with `zero`) and RMSprop defers their
/// decay ([`RmsProp::update_sparse`]).
#[derive(Debug, Clone, Default)]
pub struct Sparsity {
    rows: Vec<OneHotRows>,
    /// The batch's observations, increasing, no repeats.
    sorted: Vec<usize>,
    /// The rows of the other observations, increasing, merged where adjacent.
    pub zero: Vec<Range<usize>>,
    /// Per network of `rows`, per row: the RMSprop decays it has missed.
    pending: Vec<Vec<u32>>,
}

impl Sparsity {
    /// For networks whose first layers are `rows`, in increasing order of offset.
    pub fn new(rows: &[OneHotRows]) -> Sparsity {
        Sparsity {
            rows: rows.to_vec(),
            sorted: Vec::new(),
            zero: Vec::new(),
            pending: rows.iter().map(|r| vec![0; r.n_obs]).collect(),
        }
    }

    /// The next gradient comes from a batch of `obs`.
    pub fn set_batch(&mut self, obs: &[usize]) {
        self.sorted.clear();
        self.sorted.extend_from_slice(obs);
        self.sorted.sort_unstable();
        self.sorted.dedup();
        self.zero.clear();
        for rows in &self.rows {
            rows.others(&self.sorted, &mut self.zero);
        }
    }
}

/// The optimisers' loops with AVX2/FMA intrinsics: lane by lane the same operations as the
/// portable code, so the same bits. Each returns how many leading elements it did (whole chunks of
/// 8); the caller does the rest.
#[cfg(target_arch = "x86_64")]
mod avx {
    use std::arch::x86_64::*;

    use super::AdamStep;

    #[target_feature(enable = "avx2,fma")]
    pub fn adam(k: &AdamStep, scale: f32, p: &mut [f32], g: &mut [f32], m: &mut [f32], v: &mut [f32]) -> usize {
        let chunks = p.len() / 8;
        let scale = _mm256_set1_ps(scale);
        let (b1, b2) = (_mm256_set1_ps(k.b1), _mm256_set1_ps(k.b2));
        let (c1, c2) = (_mm256_set1_ps(1.0 - k.b1), _mm256_set1_ps(1.0 - k.b2));
        let (eps, step, inv) = (_mm256_set1_ps(k.eps), _mm256_set1_ps(k.step_size), _mm256_set1_ps(k.inv_bc2_sqrt));
        for c in 0..chunks {
            let i = c * 8;
            // SAFETY: i + 8 ≤ p.len(), and the caller passes slices of equal length.
            unsafe {
                let gv = _mm256_mul_ps(_mm256_loadu_ps(g.as_ptr().add(i)), scale);
                _mm256_storeu_ps(g.as_mut_ptr().add(i), _mm256_setzero_ps());
                let mv = _mm256_fmadd_ps(b1, _mm256_loadu_ps(m.as_ptr().add(i)), _mm256_mul_ps(c1, gv));
                let vv =
                    _mm256_fmadd_ps(b2, _mm256_loadu_ps(v.as_ptr().add(i)), _mm256_mul_ps(_mm256_mul_ps(c2, gv), gv));
                let denom = _mm256_fmadd_ps(_mm256_sqrt_ps(vv), inv, eps);
                let pv =
                    _mm256_sub_ps(_mm256_loadu_ps(p.as_ptr().add(i)), _mm256_div_ps(_mm256_mul_ps(step, mv), denom));
                _mm256_storeu_ps(m.as_mut_ptr().add(i), mv);
                _mm256_storeu_ps(v.as_mut_ptr().add(i), vv);
                _mm256_storeu_ps(p.as_mut_ptr().add(i), pv);
            }
        }
        chunks * 8
    }

    #[target_feature(enable = "avx2,fma")]
    pub fn rmsprop(lr: f32, alpha: f32, eps: f32, scale: f32, p: &mut [f32], g: &mut [f32], v: &mut [f32]) -> usize {
        let chunks = p.len() / 8;
        let scale = _mm256_set1_ps(scale);
        let (a, c) = (_mm256_set1_ps(alpha), _mm256_set1_ps(1.0 - alpha));
        let (lr, eps) = (_mm256_set1_ps(lr), _mm256_set1_ps(eps));
        for k in 0..chunks {
            let i = k * 8;
            // SAFETY: i + 8 ≤ p.len(), and the caller passes slices of equal length.
            unsafe {
                let gv = _mm256_mul_ps(_mm256_loadu_ps(g.as_ptr().add(i)), scale);
                _mm256_storeu_ps(g.as_mut_ptr().add(i), _mm256_setzero_ps());
                let vv =
                    _mm256_fmadd_ps(a, _mm256_loadu_ps(v.as_ptr().add(i)), _mm256_mul_ps(_mm256_mul_ps(c, gv), gv));
                _mm256_storeu_ps(v.as_mut_ptr().add(i), vv);
                let zero = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_EQ_OQ>(gv, _mm256_setzero_ps()));
                if zero == 0xff {
                    continue;
                }
                if zero & 0xf0 == 0xf0 {
                    // Only the lower four lanes move (a narrow output layer's padded rows): half
                    // the square roots and divisions, which the upper lanes would not use.
                    let (v4, g4) = (_mm256_castps256_ps128(vv), _mm256_castps256_ps128(gv));
                    let denom = _mm_add_ps(_mm_sqrt_ps(v4), _mm256_castps256_ps128(eps));
                    let step = _mm_div_ps(_mm_mul_ps(_mm256_castps256_ps128(lr), g4), denom);
                    _mm_storeu_ps(p.as_mut_ptr().add(i), _mm_sub_ps(_mm_loadu_ps(p.as_ptr().add(i)), step));
                    continue;
                }
                let denom = _mm256_add_ps(_mm256_sqrt_ps(vv), eps);
                let pv = _mm256_sub_ps(_mm256_loadu_ps(p.as_ptr().add(i)), _mm256_div_ps(_mm256_mul_ps(lr, gv), denom));
                _mm256_storeu_ps(p.as_mut_ptr().add(i), pv);
            }
        }
        chunks * 8
    }

    /// `v ← a·v`, `k` times over, four chunks at a time in registers (four independent chains of
    /// multiplications), then chunk by chunk.
    #[target_feature(enable = "avx2")]
    pub fn scale_times(a: f32, v: &mut [f32], k: u32) -> usize {
        let chunks = v.len() / 8;
        let a = _mm256_set1_ps(a);
        let vp = v.as_mut_ptr();
        let mut c = 0;
        while c < chunks {
            let w = (chunks - c).min(4);
            // SAFETY: chunks c..c+w < chunks, so every access is inside `v`.
            unsafe {
                let mut x: [__m256; 4] = std::array::from_fn(|i| _mm256_loadu_ps(vp.add((c + i.min(w - 1)) * 8)));
                for _ in 0..k {
                    for r in &mut x {
                        *r = _mm256_mul_ps(a, *r);
                    }
                }
                for (i, r) in x.iter().enumerate().take(w) {
                    _mm256_storeu_ps(vp.add((c + i) * 8), *r);
                }
            }
            c += w;
        }
        chunks * 8
    }
}

/// `torch.nn.utils.clip_grad_norm_` over all gradients at once: the factor `max_norm / (‖g‖ +
/// 1e-6)` when that is below 1, else 1. The optimisers' `update` multiplies the gradients by it as
/// it reads them, which gives the bits of scaling them first. `zero`: ranges (sorted, disjoint)
/// known to hold only zeros, such as [`Sparsity::zero`], which the sum skips (the same bits; see
/// [`sum_of_squares_except`](crate::decision::rl::nn::sum_of_squares_except)).
pub fn clip_scale(grads: &[f32], max_norm: f32, zero: &[Range<usize>]) -> f32 {
    let norm = crate::decision::rl::nn::sum_of_squares_except(grads, zero).sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 { coef } else { 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The vector loops (37 = 4 chunks + a tail of 5) give the same bits as the scalar formulas,
    /// with a chunk whose upper half has no gradient (RMSprop's half-width path).
    #[test]
    fn vector_and_scalar_updates_agree_bit_for_bit() {
        let zero = |i: usize| i.is_multiple_of(3) || (12..16).contains(&i);
        let grads: Vec<f32> = (0..37).map(|i| if zero(i) { 0.0 } else { (i as f32 * 0.37).sin() }).collect();
        let start: Vec<f32> = (0..37).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut adam = Adam::new(37, 1e-3, 1e-8);
        let mut rms = RmsProp::new(37, 7e-4, 0.99, 1e-5);
        let (mut pa, mut pr) = (start.clone(), start.clone());
        let (mut m, mut v, mut sq) = (vec![0f32; 37], vec![0f32; 37], vec![0f32; 37]);
        let (mut ea, mut er) = (start.clone(), start);
        for t in 1..=3 {
            adam.update(&mut pa, &mut grads.clone(), 1.0);
            rms.update(&mut pr, &mut grads.clone(), 1.0);
            let k = AdamStep {
                b1: 0.9,
                b2: 0.999,
                eps: 1e-8,
                step_size: 1e-3 / (1.0 - 0.9f32.powi(t)),
                inv_bc2_sqrt: 1.0 / (1.0 - 0.999f32.powi(t)).sqrt(),
            };
            for i in 0..37 {
                k.apply(&mut ea[i], grads[i], &mut m[i], &mut v[i]);
                let g = grads[i];
                sq[i] = 0.99f32.mul_add(sq[i], (1.0 - 0.99) * g * g);
                if g != 0.0 {
                    er[i] -= (7e-4 * g) / (sq[i].sqrt() + 1e-5);
                }
            }
        }
        let bits = |xs: &[f32]| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&pa), bits(&ea));
        assert_eq!(bits(&adam.m), bits(&m));
        assert_eq!(bits(&adam.v), bits(&v));
        assert_eq!(bits(&pr), bits(&er));
        assert_eq!(bits(&rms.square_avg), bits(&sq));
    }

    #[test]
    fn adam_first_steps_by_hand() {
        // Step 1: m = 0.1·g, v = 0.001·g², m̂ = g, v̂ = g² → Δ = lr · g / (|g| + ε) ≈ lr · sign(g).
        let mut opt = Adam::new(2, 0.1, 1e-8);
        let mut p = [1.0f32, -2.0];
        opt.update(&mut p, &mut [0.5, -4.0], 1.0);
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6, "{p:?}");
        // Step 2 with g = 0.5 again on param 0: m = 0.09·0.5·… by hand:
        // m = 0.9·0.05 + 0.1·0.5 = 0.095; v = 0.999·0.00025 + 0.001·0.25 = 0.00049975
        // m̂ = 0.095 / 0.19 = 0.5; √v̂ = √(0.00049975 / 0.001999) = 0.5 → Δ = 0.1
        opt.update(&mut p, &mut [0.5, 0.0], 1.0);
        assert!((p[0] - 0.8).abs() < 1e-5, "{p:?}");
        assert_eq!(opt.step, 2);
    }

    #[test]
    fn rmsprop_step_by_hand() {
        // v = 0.01·g² = 0.04 for g = 2; Δ = lr · 2 / (0.2 + 1e-5)
        let mut opt = RmsProp::new(1, 7e-4, 0.99, 1e-5);
        let mut p = [0.0f32];
        opt.update(&mut p, &mut [2.0], 1.0);
        let expected = -7e-4 * 2.0 / (0.2 + 1e-5);
        assert!((p[0] - expected).abs() < 1e-8, "{} vs {expected}", p[0]);
        assert!((opt.square_avg[0] - 0.04).abs() < 1e-7);
        // A zero gradient only decays the average.
        opt.update(&mut p, &mut [0.0], 1.0);
        let mut chunked = RmsProp::new(8, 7e-4, 0.99, 1e-5);
        let mut q = [1.0f32; 8];
        chunked.update(&mut q, &mut [2.0; 8], 1.0);
        let before = q;
        chunked.update(&mut q, &mut [0.0; 8], 1.0);
        assert_eq!(q, before);
        assert!((chunked.square_avg[0] - 0.0396).abs() < 1e-7);
        assert!((p[0] - expected).abs() < 1e-8);
        assert!((opt.square_avg[0] - 0.0396).abs() < 1e-7);
    }

    /// Deferring the idle rows' decays changes no bit once settled, over steps with different
    /// batches and averages down to subnormals; the rows' counts start over at each gradient.
    #[test]
    fn rmsprop_with_deferred_decays_gives_the_full_update_bits() {
        let n = 61;
        // Rows of 8 from 3 (obs 0..6 cover 3..51), a tail of other parameters after them.
        let rows = OneHotRows { offset: 3, stride: 8, n_obs: 6 };
        let mut sparsity = Sparsity::new(&[rows]);
        let (mut a, mut b) = (RmsProp::new(n, 7e-4, 0.99, 1e-5), RmsProp::new(n, 7e-4, 0.99, 1e-5));
        a.square_avg = (0..n).map(|i| 1e-38 * (i as f32 + 1.0) * if i % 2 == 0 { 1.0 } else { 1e6 }).collect();
        b.square_avg = a.square_avg.clone();
        let start = a.square_avg.clone();
        let (mut pa, mut pb) = (vec![0.5f32; n], vec![0.5f32; n]);
        for (step, batch) in [vec![2, 3], vec![3], vec![0, 5, 5], vec![1], vec![]].into_iter().enumerate() {
            let mut grads: Vec<f32> = (0..n).map(|i| ((i + step) as f32 * 0.41).sin()).collect();
            for o in (0..6).filter(|o| !batch.contains(o)) {
                grads[rows.row(o)].fill(0.0);
            }
            sparsity.set_batch(&batch);
            assert!(sparsity.zero.iter().all(|z| grads[z.clone()].iter().all(|&g| g == 0.0)));
            let scale = clip_scale(&grads, 0.5, &sparsity.zero);
            assert_eq!(scale.to_bits(), clip_scale(&grads, 0.5, &[]).to_bits());
            let (mut ga, mut gb) = (grads.clone(), grads);
            a.update_sparse(&mut pa, &mut ga, scale, &mut sparsity);
            b.update(&mut pb, &mut gb, scale);
            assert!(ga.iter().chain(&gb).all(|g| g.to_bits() == 0), "the gradient is consumed");
        }
        // Row 4 never had a gradient: five decays wait; row 1 has one left from the last step.
        assert_eq!(sparsity.pending[0], [2, 1, 4, 3, 5, 2]);
        assert_eq!(a.square_avg[rows.row(4)], start[rows.row(4)], "deferred");
        a.settle(&mut sparsity);
        assert_eq!(sparsity.pending[0], [0; 6]);
        let bits = |xs: &[f32]| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&pa), bits(&pb));
        assert_eq!(bits(&a.square_avg), bits(&b.square_avg));
        assert!(a.square_avg[rows.row(4).start] < start[rows.row(4).start] && pa[rows.row(4)] == [0.5; 8]);
    }

    #[test]
    fn clipping_scales_the_global_norm() {
        assert_eq!(clip_scale(&[3.0, 4.0], 10.0, &[]), 1.0);
        let coef = clip_scale(&[3.0, 4.0], 0.5, &[]);
        assert!((coef - 0.1).abs() < 1e-6, "{coef}");
    }

    /// The scale applied as the optimisers read the gradient gives the bits of scaling it first,
    /// and the gradient is left zero, tails included.
    #[test]
    fn the_update_scales_and_consumes_the_gradient() {
        let grads: Vec<f32> = (0..21).map(|i| (i as f32 * 0.53).sin()).collect();
        let coef = clip_scale(&grads, 0.3, &[]);
        assert!(coef < 1.0);
        let scaled: Vec<f32> = grads.iter().map(|g| g * coef).collect();
        let bits = |xs: &[f32]| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let (mut adam_a, mut adam_b) = (Adam::new(21, 1e-3, 1e-8), Adam::new(21, 1e-3, 1e-8));
        let (mut rms_a, mut rms_b) = (RmsProp::new(21, 7e-4, 0.99, 1e-5), RmsProp::new(21, 7e-4, 0.99, 1e-5));
        let (mut pa, mut pb, mut ra, mut rb) = (vec![1f32; 21], vec![1f32; 21], vec![1f32; 21], vec![1f32; 21]);
        let mut g = grads.clone();
        adam_a.update(&mut pa, &mut g, coef);
        assert!(g.iter().all(|&x| x.to_bits() == 0), "Adam leaves the gradient zero");
        adam_b.update(&mut pb, &mut scaled.clone(), 1.0);
        assert_eq!(bits(&pa), bits(&pb));
        let mut g = grads.clone();
        rms_a.update(&mut ra, &mut g, coef);
        assert!(g.iter().all(|&x| x.to_bits() == 0), "RMSprop leaves the gradient zero");
        rms_b.update(&mut rb, &mut scaled.clone(), 1.0);
        assert_eq!(bits(&ra), bits(&rb));
        assert_ne!(bits(&pa), bits(&[1f32; 21]));
    }
}
