//! The one place that chooses between the AVX2 kernels and the portable ones.
//!
//! A pass is written once, generic over a [`Kernels`] set, as an [`Op`]; [`dispatch`] runs it
//! with `avx2::Avx2` where the CPU has AVX2 and FMA, else with [`Portable`]. The AVX2 run enters
//! through a single `#[target_feature]` function into which the whole pass is inlined, so the
//! pass's glue code (lookups, index lists, the ReLU) gets AVX2 and hardware FMA as well, not only
//! the kernels it calls.

use super::kernels::Portable;

/// The inner loops a pass is made of. Each set computes the same bits: the portable set is the
/// reference, and a SIMD set only changes how many lanes one instruction does. The methods take
/// `self`, a zero-sized token, so that a set which needs a CPU feature can only be used once its
/// token has been obtained from a run-time check.
pub(super) trait Kernels: Copy {
    /// `y += a · x`.
    fn axpy(self, y: &mut [f32], a: f32, x: &[f32]);

    /// `out += Σ_j input[j] · weights[j]` over the rows `j` in `rows` (rows of `stride`).
    fn accumulate_rows(self, out: &mut [f32], weights: &[f32], input: &[f32], rows: &[u32], stride: usize);

    /// `out[j] = weights[j] · d` for the rows `j` in `rows` (rows of `stride`).
    fn dot_rows(self, out: &mut [f32], weights: &[f32], stride: usize, rows: &[u32], d: &[f32]);

    /// [`gemm_acc`](super::kernels::gemm_acc): `c[r] = start[r] + Σ_t a(r, t) · b[t]`.
    #[allow(clippy::too_many_arguments)]
    fn gemm_acc(
        self,
        c: &mut [f32],
        bias: Option<&[f32]>,
        a: &[f32],
        ars: usize,
        ats: usize,
        b: &[f32],
        rows: usize,
        inner: usize,
        stride: usize,
    );

    /// [`dots`](super::kernels::dots): `out[b·os + j] = w[j] · d[b]`.
    #[allow(clippy::too_many_arguments)]
    fn dots(self, out: &mut [f32], os: usize, w: &[f32], n_rows: usize, d: &[f32], batch: usize, stride: usize);

    /// [`tanh`](super::tanh) of every element.
    fn tanh_all(self, xs: &mut [f32]);

    /// `delta[j] = f'(x_j) · delta[j]` given the outputs `ys`. For ReLU, +0 where `ys[j]` is zero
    /// (its derivative there); for tanh everywhere, zeros included (tanh′(0) = 1; the padding
    /// lanes' deltas are +0 already, their weights being zero). See
    /// [`Activation`](super::Activation)'s use in the backward passes.
    fn through_nonzero(self, tanh: bool, delta: &mut [f32], ys: &[f32]);

    /// [`sum_of_squares_blocks`](super::kernels::sum_of_squares_blocks) over the blocks of 32 in
    /// `blocks`.
    fn sum_of_squares_blocks(self, xs: &[f32], blocks: impl Iterator<Item = std::ops::Range<usize>>) -> f32;
}

/// A computation written once for any [`Kernels`] set. A trait rather than a closure because a
/// closure cannot be generic over the set. `run` must be `#[inline(always)]` so that it is
/// compiled inside the caller's target features.
pub(super) trait Op {
    type Output;

    fn run<K: Kernels>(self, k: K) -> Self::Output;
}

/// Runs `op` with the fastest kernels this CPU has. The check is one load of a cached flag.
#[inline(always)]
pub(super) fn dispatch<O: Op>(op: O) -> O::Output {
    #[cfg(target_arch = "x86_64")]
    if let Some(avx2) = super::avx2::Avx2::detect() {
        return avx2.run(op);
    }
    op.run(Portable)
}
