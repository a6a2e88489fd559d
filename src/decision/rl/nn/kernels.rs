//! The kernel sets' contract ([`Kernels`], and [`Op`] for a pass written once over any set) and
//! the portable set: plain Rust over 8-lane arrays, which LLVM vectorises for whatever SIMD
//! the target has. They are the reference: every other path ([`super::avx2`]) must give their
//! bits exactly, element by element, and on ARM boards they are the only path that runs.
//!
//! Every sum has a fixed order and every product-add is one `mul_add` (a single rounding), so the
//! bits depend on the inputs only, not on the machine or on how wide its registers are.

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

    /// [`gemm_acc`]: `c[r] = start[r] + Σ_t a(r, t) · b[t]`.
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

    /// [`dots`]: `out[b·os + j] = w[j] · d[b]`.
    #[allow(clippy::too_many_arguments)]
    fn dots(self, out: &mut [f32], os: usize, w: &[f32], n_rows: usize, d: &[f32], batch: usize, stride: usize);

    /// [`tanh`](super::tanh) of every element.
    fn tanh_all(self, xs: &mut [f32]);

    /// `delta[j] = f'(x_j) · delta[j]` given the outputs `ys`. For ReLU, +0 where `ys[j]` is zero
    /// (its derivative there); for tanh everywhere, zeros included (tanh′(0) = 1; the padding
    /// lanes' deltas are +0 already, their weights being zero). See
    /// [`Activation`](super::Activation)'s use in the backward passes.
    fn through_nonzero(self, tanh: bool, delta: &mut [f32], ys: &[f32]);

    /// [`sum_of_squares_blocks`] over the blocks of 32 in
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

/// The portable kernels as a [`Kernels`] set, for [`super::dispatch::dispatch`] to fall back on.
#[derive(Debug, Clone, Copy)]
pub(super) struct Portable;

impl Kernels for Portable {
    #[inline(always)]
    fn axpy(self, y: &mut [f32], a: f32, x: &[f32]) {
        axpy(y, a, x)
    }

    #[inline(always)]
    fn accumulate_rows(self, out: &mut [f32], weights: &[f32], input: &[f32], rows: &[u32], stride: usize) {
        accumulate_rows(out, weights, input, rows, stride)
    }

    #[inline(always)]
    fn dot_rows(self, out: &mut [f32], weights: &[f32], stride: usize, rows: &[u32], d: &[f32]) {
        dot_rows(out, weights, stride, rows, d)
    }

    #[inline(always)]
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
    ) {
        gemm_acc(c, bias, a, ars, ats, b, rows, inner, stride)
    }

    #[inline(always)]
    fn dots(self, out: &mut [f32], os: usize, w: &[f32], n_rows: usize, d: &[f32], batch: usize, stride: usize) {
        dots(out, os, w, n_rows, d, batch, stride)
    }

    #[inline(always)]
    fn tanh_all(self, xs: &mut [f32]) {
        for x in xs {
            *x = tanh(*x);
        }
    }

    #[inline(always)]
    fn through_nonzero(self, tanh: bool, delta: &mut [f32], ys: &[f32]) {
        for (d, &y) in delta.iter_mut().zip(ys) {
            // A mask, not a branch: which outputs are zero is data-dependent and unpredictable.
            let keep = 0u32.wrapping_sub(u32::from(tanh || y != 0.0));
            let scaled = if tanh { *d * (1.0 - y * y) } else { *d };
            *d = f32::from_bits(scaled.to_bits() & keep);
        }
    }

    #[inline(always)]
    fn sum_of_squares_blocks(self, xs: &[f32], blocks: impl Iterator<Item = std::ops::Range<usize>>) -> f32 {
        sum_of_squares_blocks(xs, blocks)
    }
}

/// `y += a · x`, eight lanes at a time (vectorises with SSE or AVX alike).
#[inline(always)]
pub(super) fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    let (yc, yr) = y.as_chunks_mut::<8>();
    let (xc, xr) = x.as_chunks::<8>();
    for (yv, xv) in yc.iter_mut().zip(xc) {
        for l in 0..8 {
            yv[l] = a.mul_add(xv[l], yv[l]);
        }
    }
    for (y, x) in yr.iter_mut().zip(xr) {
        *y = a.mul_add(*x, *y);
    }
}

/// `x · y` with 8 partial sums combined in a fixed order: vectorises, and gives the same result on
/// every machine.
#[inline(always)]
pub(super) fn dot(x: &[f32], y: &[f32]) -> f32 {
    let (xc, xr) = x.as_chunks::<8>();
    let (yc, yr) = y.as_chunks::<8>();
    let mut acc = [0f32; 8];
    for (xv, yv) in xc.iter().zip(yc) {
        for l in 0..8 {
            acc[l] = xv[l].mul_add(yv[l], acc[l]);
        }
    }
    let mut tail = 0.0f32;
    for (a, b) in xr.iter().zip(yr) {
        tail = a.mul_add(*b, tail);
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// `out += Σ_j input[j] · weights[j]` over the rows `j` in `rows` (rows of `stride`).
#[inline(always)]
fn accumulate_rows(out: &mut [f32], weights: &[f32], input: &[f32], rows: &[u32], stride: usize) {
    for &j in rows {
        let j = j as usize;
        axpy(out, input[j], &weights[j * stride..(j + 1) * stride]);
    }
}

/// `out[j] = weights[j] · d` for the rows `j` in `rows` (rows of `stride`).
#[inline(always)]
fn dot_rows(out: &mut [f32], weights: &[f32], stride: usize, rows: &[u32], d: &[f32]) {
    for &j in rows {
        let j = j as usize;
        out[j] = dot(&weights[j * stride..(j + 1) * stride], &d[..stride]);
    }
}

/// `c[r] = start[r] + Σ_t a(r, t) · b[t]` for the rows `r < rows` of `c` and `t < inner` of `b`
/// (rows of `stride` floats), with `a(r, t) = a[r·ars + t·ats]` and `start[r]` the row `bias` if
/// there is one (the forward pass), else `c[r]` itself (`+=`, the weight gradients): each element
/// sums its `inner` products in increasing `t`, one fused multiply-add each, as repeated [`axpy`]
/// would. A product with a zero coefficient adds ±0, which leaves every sum that starts from +0 or
/// a non-zero value as it is, so for finite rows of `b` this dense form gives the bits of
/// [`accumulate_rows`] over the non-zero coefficients only (0 · ∞ would be NaN here).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm_acc(
    c: &mut [f32],
    bias: Option<&[f32]>,
    a: &[f32],
    ars: usize,
    ats: usize,
    b: &[f32],
    rows: usize,
    inner: usize,
    stride: usize,
) {
    for r in 0..rows {
        let cr = &mut c[r * stride..(r + 1) * stride];
        if let Some(bias) = bias {
            cr.copy_from_slice(&bias[..stride]);
        }
        for t in 0..inner {
            axpy(cr, a[r * ars + t * ats], &b[t * stride..(t + 1) * stride]);
        }
    }
}

/// `out[b·os + j] = w[j] · d[b]` for the rows `j < n_rows` of `w` and `b < batch` of `d` (both
/// rows of `stride` floats), each dot computed exactly as [`dot`].
#[inline(always)]
pub(super) fn dots(out: &mut [f32], os: usize, w: &[f32], n_rows: usize, d: &[f32], batch: usize, stride: usize) {
    for b in 0..batch {
        let db = &d[b * stride..(b + 1) * stride];
        for j in 0..n_rows {
            out[b * os + j] = dot(&w[j * stride..(j + 1) * stride], db);
        }
    }
}

/// The four 8-lane accumulators of the gradient norm over the blocks of 32 in `blocks`, combined
/// in a fixed order (one FMA chain would wait on its own latency).
pub(super) fn sum_of_squares_blocks(xs: &[f32], blocks: impl Iterator<Item = std::ops::Range<usize>>) -> f32 {
    let mut acc = [[0f32; 8]; 4];
    for range in blocks {
        for block in xs[range.start * 32..range.end * 32].as_chunks::<32>().0 {
            for (a, lanes) in acc.iter_mut().zip(block.as_chunks::<8>().0) {
                for l in 0..8 {
                    a[l] = lanes[l].mul_add(lanes[l], a[l]);
                }
            }
        }
    }
    let mut lanes = [0f32; 8];
    for l in 0..8 {
        lanes[l] = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
    }
    ((lanes[0] + lanes[4]) + (lanes[1] + lanes[5])) + ((lanes[2] + lanes[6]) + (lanes[3] + lanes[7]))
}

/// Odd Taylor coefficients of tanh after `x` (`x³ … x¹⁵`): below |x| = 0.5 eight terms are within
/// 1e-8 relative.
pub(super) const TANH_TAYLOR: [f32; 7] = [
    -1.0 / 3.0,
    2.0 / 15.0,
    -17.0 / 315.0,
    62.0 / 2835.0,
    -1382.0 / 155_925.0,
    21_844.0 / 6_081_075.0,
    -929_569.0 / 638_512_875.0,
];
/// `ln 2` split so that `k · LN2_HI` is exact for the small `k` of [`exp`].
pub(super) const LN2_HI: f32 = 0.693_145_75;
pub(super) const LN2_LO: f32 = 1.428_606_8e-6;
/// `1.5 · 2²³`: adding and subtracting it rounds an `f32` below 2²² to an integer.
pub(super) const ROUND: f32 = 12_582_912.0;
/// `1/n!` for `n = 7 … 0`, Horner order.
pub(super) const EXP_TAYLOR: [f32; 8] = [1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0];
/// Above this `tanh` is 1 in `f32`; clamping keeps [`exp`] in range.
pub(super) const TANH_CLAMP: f32 = 10.0;

/// `eʸ` for `0 ≤ y ≤ 20`: `2ᵏ · eʳ` with `|r| ≤ ln 2 / 2` and a degree-7 Taylor polynomial.
#[inline(always)]
fn exp(y: f32) -> f32 {
    let k = (y * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = (-k).mul_add(LN2_LO, (-k).mul_add(LN2_HI, y));
    let p = EXP_TAYLOR[1..].iter().fold(EXP_TAYLOR[0], |p, &c| p.mul_add(r, c));
    p * f32::from_bits(((k as i32 + 127) as u32) << 23)
}

/// `tanh` within 2 ulp, made only of IEEE operations (so the same bits on every machine, and the
/// same as the AVX2 version lane by lane): a Taylor polynomial below |x| = 0.5, `1 − 2/(e²ˣ + 1)`
/// above. `libm`'s `tanhf` cost A2C and PPO 40 % of their training time.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let a = x.abs().min(TANH_CLAMP);
    let t = if a < 0.5 {
        let z = a * a;
        let p = TANH_TAYLOR[..6].iter().rev().fold(TANH_TAYLOR[6], |p, &c| p.mul_add(z, c));
        (a * z).mul_add(p, a)
    } else {
        1.0 - 2.0 / (exp(2.0 * a) + 1.0)
    };
    t.copysign(x)
}
