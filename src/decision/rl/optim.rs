//! Optimisers with PyTorch's exact update rules (Adam, RMSprop without momentum) and global
//! gradient-norm clipping, over one flat parameter vector.

use serde::{Deserialize, Serialize};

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

    /// `p -= lr / (1 − β1^t) · m / (√v / √(1 − β2^t) + ε)`.
    pub fn update(&mut self, params: &mut [f32], grads: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        if crate::decision::rl::nn::has_avx2() {
            // SAFETY: AVX2 and FMA were detected at run time.
            return unsafe { self.update_avx2(params, grads) };
        }
        self.update_generic(params, grads)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn update_avx2(&mut self, params: &mut [f32], grads: &[f32]) {
        self.update_generic(params, grads)
    }

    #[inline(always)]
    fn update_generic(&mut self, params: &mut [f32], grads: &[f32]) {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = self.lr / bc1;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        // In chunks of 8 so that it vectorises; the arithmetic per element is the same.
        let (pc, pr) = params.as_chunks_mut::<8>();
        let (gc, gr) = grads.as_chunks::<8>();
        let (mc, mr) = self.m.as_chunks_mut::<8>();
        let (vc, vr) = self.v.as_chunks_mut::<8>();
        for (((p, g), m), v) in pc.iter_mut().zip(gc).zip(mc.iter_mut()).zip(vc.iter_mut()) {
            for l in 0..8 {
                m[l] = b1 * m[l] + (1.0 - b1) * g[l];
                v[l] = b2 * v[l] + (1.0 - b2) * g[l] * g[l];
                p[l] -= step_size * m[l] / (v[l].sqrt() / bc2_sqrt + eps);
            }
        }
        for (((p, g), m), v) in pr.iter_mut().zip(gr).zip(mr.iter_mut()).zip(vr.iter_mut()) {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step_size * *m / (v.sqrt() / bc2_sqrt + eps);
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

    /// `v = α·v + (1 − α)·g²; p -= lr · g / (√v + ε)`.
    pub fn update(&mut self, params: &mut [f32], grads: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        if crate::decision::rl::nn::has_avx2() {
            // SAFETY: AVX2 and FMA were detected at run time.
            return unsafe { self.update_avx2(params, grads) };
        }
        self.update_generic(params, grads)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn update_avx2(&mut self, params: &mut [f32], grads: &[f32]) {
        self.update_generic(params, grads)
    }

    #[inline(always)]
    fn update_generic(&mut self, params: &mut [f32], grads: &[f32]) {
        let (lr, a, eps) = (self.lr, self.alpha, self.eps);
        let (pc, pr) = params.as_chunks_mut::<8>();
        let (gc, gr) = grads.as_chunks::<8>();
        let (vc, vr) = self.square_avg.as_chunks_mut::<8>();
        for ((p, g), v) in pc.iter_mut().zip(gc).zip(vc.iter_mut()) {
            if g.iter().all(|&x| x == 0.0) {
                // A zero gradient (one-hot rows of unvisited states) only decays the average:
                // `α·v + 0` and `p − 0` are exactly what the full update computes.
                for x in v.iter_mut() {
                    *x *= a;
                }
                continue;
            }
            for l in 0..8 {
                v[l] = a * v[l] + (1.0 - a) * g[l] * g[l];
                p[l] -= lr * g[l] / (v[l].sqrt() + eps);
            }
        }
        for ((p, g), v) in pr.iter_mut().zip(gr).zip(vr.iter_mut()) {
            *v = a * *v + (1.0 - a) * g * g;
            *p -= lr * g / (v.sqrt() + eps);
        }
    }
}

/// `torch.nn.utils.clip_grad_norm_` over all gradients at once: scales them by
/// `max_norm / (‖g‖ + 1e-6)` when that is below 1. Returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut [f32], max_norm: f32) -> f32 {
    let norm = grads.iter().map(|g| g * g).sum::<f32>().sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        for g in grads.iter_mut() {
            *g *= coef;
        }
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_first_steps_by_hand() {
        // Step 1: m = 0.1·g, v = 0.001·g², m̂ = g, v̂ = g² → Δ = lr · g / (|g| + ε) ≈ lr · sign(g).
        let mut opt = Adam::new(2, 0.1, 1e-8);
        let mut p = [1.0f32, -2.0];
        opt.update(&mut p, &[0.5, -4.0]);
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6, "{p:?}");
        // Step 2 with g = 0.5 again on param 0: m = 0.09·0.5·… by hand:
        // m = 0.9·0.05 + 0.1·0.5 = 0.095; v = 0.999·0.00025 + 0.001·0.25 = 0.00049975
        // m̂ = 0.095 / 0.19 = 0.5; √v̂ = √(0.00049975 / 0.001999) = 0.5 → Δ = 0.1
        opt.update(&mut p, &[0.5, 0.0]);
        assert!((p[0] - 0.8).abs() < 1e-5, "{p:?}");
        assert_eq!(opt.step, 2);
    }

    #[test]
    fn rmsprop_step_by_hand() {
        // v = 0.01·g² = 0.04 for g = 2; Δ = lr · 2 / (0.2 + 1e-5)
        let mut opt = RmsProp::new(1, 7e-4, 0.99, 1e-5);
        let mut p = [0.0f32];
        opt.update(&mut p, &[2.0]);
        let expected = -7e-4 * 2.0 / (0.2 + 1e-5);
        assert!((p[0] - expected).abs() < 1e-8, "{} vs {expected}", p[0]);
        assert!((opt.square_avg[0] - 0.04).abs() < 1e-7);
        // A zero gradient only decays the average.
        opt.update(&mut p, &[0.0]);
        let mut chunked = RmsProp::new(8, 7e-4, 0.99, 1e-5);
        let mut q = [1.0f32; 8];
        chunked.update(&mut q, &[2.0; 8]);
        let before = q;
        chunked.update(&mut q, &[0.0; 8]);
        assert_eq!(q, before);
        assert!((chunked.square_avg[0] - 0.0396).abs() < 1e-7);
        assert!((p[0] - expected).abs() < 1e-8);
        assert!((opt.square_avg[0] - 0.0396).abs() < 1e-7);
    }

    #[test]
    fn clipping_scales_the_global_norm() {
        let mut g = [3.0f32, 4.0];
        assert_eq!(clip_grad_norm(&mut g, 10.0), 5.0);
        assert_eq!(g, [3.0, 4.0]);
        clip_grad_norm(&mut g, 0.5);
        assert!((g[0] - 0.3).abs() < 1e-6 && (g[1] - 0.4).abs() < 1e-6);
    }
}
