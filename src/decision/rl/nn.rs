//! A small dense network of our own (SPEC §5.1): the agents' networks have ≈ 10–20 k parameters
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

use rand::RngExt;
use serde::{Deserialize, Serialize};

/// Hidden-layer activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Relu,
    Tanh,
}

impl Activation {
    /// Applies the activation to every element (tanh eight lanes at a time with AVX2).
    #[inline(always)]
    fn apply_all(self, xs: &mut [f32]) {
        match self {
            Activation::Relu => {
                for x in xs {
                    *x = x.max(0.0);
                }
            }
            Activation::Tanh => {
                let mut done = 0;
                #[cfg(target_arch = "x86_64")]
                if has_avx2() {
                    // SAFETY: AVX2 and FMA were detected at run time.
                    done = unsafe { avx::tanh_all(xs) };
                }
                for x in &mut xs[done..] {
                    *x = tanh(*x);
                }
            }
        }
    }

    /// `delta[j] = f'(x_j) · delta[j]` given the outputs `ys`, where `ys[j]` is not zero, and 0
    /// where it is: a zero output passes no delta down (ReLU's derivative there is 0; for tanh
    /// only the padding is exactly 0). With AVX2 an AND with a comparison mask (the compiler's
    /// own version is a masked store, very slow on AMD's cores).
    #[inline(always)]
    fn through_nonzero(self, delta: &mut [f32], ys: &[f32]) {
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if has_avx2() {
            // SAFETY: AVX2 and FMA were detected at run time.
            done = unsafe { avx::through_nonzero(self == Activation::Tanh, delta, ys) };
        }
        for (d, &y) in delta[done..].iter_mut().zip(&ys[done..]) {
            let keep = 0u32.wrapping_sub(u32::from(y != 0.0));
            let scaled = if self == Activation::Tanh { *d * (1.0 - y * y) } else { *d };
            *d = f32::from_bits(scaled.to_bits() & keep);
        }
    }
}

/// `y += a · x`, eight lanes at a time (vectorises with SSE or AVX alike).
#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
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
fn dot(x: &[f32], y: &[f32]) -> f32 {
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
fn gemm_acc(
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
#[allow(clippy::too_many_arguments)]
fn dots(out: &mut [f32], os: usize, w: &[f32], n_rows: usize, d: &[f32], batch: usize, stride: usize) {
    for b in 0..batch {
        let db = &d[b * stride..(b + 1) * stride];
        for j in 0..n_rows {
            out[b * os + j] = dot(&w[j * stride..(j + 1) * stride], db);
        }
    }
}

/// Odd Taylor coefficients of tanh after `x` (`x³ … x¹⁵`): below |x| = 0.5 eight terms are within
/// 1e-8 relative.
const TANH_TAYLOR: [f32; 7] = [
    -1.0 / 3.0,
    2.0 / 15.0,
    -17.0 / 315.0,
    62.0 / 2835.0,
    -1382.0 / 155_925.0,
    21_844.0 / 6_081_075.0,
    -929_569.0 / 638_512_875.0,
];
/// `ln 2` split so that `k · LN2_HI` is exact for the small `k` of [`exp`].
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// `1.5 · 2²³`: adding and subtracting it rounds an `f32` below 2²² to an integer.
const ROUND: f32 = 12_582_912.0;
/// `1/n!` for `n = 7 … 0`, Horner order.
const EXP_TAYLOR: [f32; 8] = [1.0 / 5040.0, 1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0];
/// Above this `tanh` is 1 in `f32`; clamping keeps [`exp`] in range.
const TANH_CLAMP: f32 = 10.0;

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

/// The same kernels with AVX2/FMA intrinsics: lane `l` of the accumulator sums exactly the
/// products the portable kernels' `acc[l]` sums, with the same fused rounding, so both give
/// identical results.
#[cfg(target_arch = "x86_64")]
mod avx {
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
        let n = y.len().min(x.len());
        let chunks = n / 8;
        let va = _mm256_set1_ps(a);
        for c in 0..chunks {
            // SAFETY: c·8 + 8 ≤ n ≤ both lengths.
            unsafe {
                let yp = y.as_mut_ptr().add(c * 8);
                let v = _mm256_fmadd_ps(va, _mm256_loadu_ps(x.as_ptr().add(c * 8)), _mm256_loadu_ps(yp));
                _mm256_storeu_ps(yp, v);
            }
        }
        for i in chunks * 8..n {
            y[i] = a.mul_add(x[i], y[i]);
        }
    }

    /// `out += Σ_j input[j] · weights[j]` over the rows `j` in `rows`, for rows of `C` 8-lane
    /// chunks: `out` stays in registers across the rows instead of being stored and reloaded by
    /// every AXPY. Lane by lane the same fused operations in the same order as repeated `axpy`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn accumulate_rows<const C: usize>(out: &mut [f32], weights: &[f32], input: &[f32], rows: &[u32]) {
        let stride = C * 8;
        assert!(out.len() >= stride);
        let mut acc = [_mm256_setzero_ps(); C];
        for (c, a) in acc.iter_mut().enumerate() {
            // SAFETY: c·8 + 8 ≤ stride ≤ out.len().
            *a = unsafe { _mm256_loadu_ps(out.as_ptr().add(c * 8)) };
        }
        for &j in rows {
            let j = j as usize;
            let row = &weights[j * stride..(j + 1) * stride];
            let h = _mm256_set1_ps(input[j]);
            for (c, a) in acc.iter_mut().enumerate() {
                // SAFETY: `row` has `stride` elements.
                *a = _mm256_fmadd_ps(h, unsafe { _mm256_loadu_ps(row.as_ptr().add(c * 8)) }, *a);
            }
        }
        for (c, a) in acc.iter().enumerate() {
            // SAFETY: as above.
            unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(c * 8), *a) };
        }
    }

    /// [`accumulate_rows`] for any stride: registers kept across rows for the study's widths.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn accumulate_any(out: &mut [f32], weights: &[f32], input: &[f32], rows: &[u32], stride: usize) {
        match stride {
            64 => accumulate_rows::<8>(out, weights, input, rows),
            8 => accumulate_rows::<1>(out, weights, input, rows),
            _ => {
                for &j in rows {
                    let j = j as usize;
                    axpy(out, input[j], &weights[j * stride..(j + 1) * stride]);
                }
            }
        }
    }

    /// `out[j] = weights[j] · d` for the rows `j` in `rows` (rows of `stride`, a multiple of 8),
    /// four rows at a time so that their FMA chains overlap. Each dot is computed exactly as [`dot`].
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn dot_rows(out: &mut [f32], weights: &[f32], stride: usize, rows: &[u32], d: &[f32]) {
        let chunks = stride / 8;
        let d = &d[..stride];
        let mut groups = rows.chunks_exact(4);
        for g in &mut groups {
            let r = [g[0] as usize, g[1] as usize, g[2] as usize, g[3] as usize];
            let rows4 = r.map(|j| &weights[j * stride..(j + 1) * stride]);
            let mut acc = [_mm256_setzero_ps(); 4];
            for c in 0..chunks {
                // SAFETY: c·8 + 8 ≤ stride = every slice's length.
                unsafe {
                    let dv = _mm256_loadu_ps(d.as_ptr().add(c * 8));
                    for (a, row) in acc.iter_mut().zip(&rows4) {
                        *a = _mm256_fmadd_ps(_mm256_loadu_ps(row.as_ptr().add(c * 8)), dv, *a);
                    }
                }
            }
            for (a, &j) in acc.iter().zip(&r) {
                out[j] = reduce(*a);
            }
        }
        for &j in groups.remainder() {
            let j = j as usize;
            out[j] = dot(&weights[j * stride..(j + 1) * stride], d);
        }
    }

    /// One block of [`gemm_acc`]: `R` rows of `c` × `C` 8-lane chunks, kept in registers over the
    /// whole sum, so each loaded chunk of `b` feeds `R` FMAs. The sums start from `init`, rows
    /// `init_stride` apart (0: the same bias row for all).
    ///
    /// # Safety
    /// AVX2/FMA present; `c`, `a` and `b` valid for every element the loops touch (checked by
    /// [`gemm_acc`]).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm_block<const R: usize, const C: usize>(
        c: *mut f32,
        init: *const f32,
        init_stride: usize,
        a: *const f32,
        ars: usize,
        ats: usize,
        b: *const f32,
        inner: usize,
        stride: usize,
    ) {
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); C]; R];
            for (r, row) in acc.iter_mut().enumerate() {
                for (k, x) in row.iter_mut().enumerate() {
                    *x = _mm256_loadu_ps(init.add(r * init_stride + k * 8));
                }
            }
            for t in 0..inner {
                let bt = b.add(t * stride);
                let bv: [__m256; C] = std::array::from_fn(|k| _mm256_loadu_ps(bt.add(k * 8)));
                for (r, row) in acc.iter_mut().enumerate() {
                    let h = _mm256_broadcast_ss(&*a.add(r * ars + t * ats));
                    for (x, v) in row.iter_mut().zip(&bv) {
                        *x = _mm256_fmadd_ps(h, *v, *x);
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                for (k, x) in row.iter().enumerate() {
                    _mm256_storeu_ps(c.add(r * stride + k * 8), *x);
                }
            }
        }
    }

    /// [`super::gemm_acc`], in register blocks of 4 rows × 2 chunks: per step of the sum 2 loads
    /// and 4 broadcasts feed 8 FMAs (one row at a time needs a load per FMA). Element by element
    /// the same fused operations in the same order.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub fn gemm_acc(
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
        assert!(stride.is_multiple_of(8), "rows of whole 8-lane chunks");
        assert!(c.len() >= rows * stride && b.len() >= inner * stride);
        assert!(bias.is_none_or(|bias| bias.len() >= stride));
        if rows == 0 || inner == 0 {
            // An empty sum: the bias, or `c` as it is (no pointer into an empty `a` or `b`).
            if let Some(bias) = bias {
                for r in 0..rows {
                    c[r * stride..(r + 1) * stride].copy_from_slice(&bias[..stride]);
                }
            }
            return;
        }
        assert!(a.len() > (rows - 1) * ars + (inner - 1) * ats);
        let chunks = stride / 8;
        let (cp, ap, bp) = (c.as_mut_ptr(), a.as_ptr(), b.as_ptr());
        let (ip, is) = match bias {
            Some(bias) => (bias.as_ptr(), 0),
            None => (cp.cast_const(), stride),
        };
        let mut r = 0;
        while r < rows {
            let n = (rows - r).min(4);
            let mut k = 0;
            while k < chunks {
                let w = (chunks - k).min(2);
                // SAFETY: rows r..r+n < rows and chunks k..k+w < chunks, inside the bounds checked
                // above; AVX2/FMA are enabled on this function.
                unsafe {
                    let (c0, a0, b0) = (cp.add(r * stride + k * 8), ap.add(r * ars), bp.add(k * 8));
                    let i0 = ip.add(r * is + k * 8);
                    match (n, w) {
                        (4, 2) => gemm_block::<4, 2>(c0, i0, is, a0, ars, ats, b0, inner, stride),
                        (4, _) => gemm_block::<4, 1>(c0, i0, is, a0, ars, ats, b0, inner, stride),
                        (3, 2) => gemm_block::<3, 2>(c0, i0, is, a0, ars, ats, b0, inner, stride),
                        (3, _) => gemm_block::<3, 1>(c0, i0, is, a0, ars, ats, b0, inner, stride),
                        (2, 2) => gemm_block::<2, 2>(c0, i0, is, a0, ars, ats, b0, inner, stride),
                        (2, _) => gemm_block::<2, 1>(c0, i0, is, a0, ars, ats, b0, inner, stride),
                        (_, 2) => gemm_block::<1, 2>(c0, i0, is, a0, ars, ats, b0, inner, stride),
                        _ => gemm_block::<1, 1>(c0, i0, is, a0, ars, ats, b0, inner, stride),
                    }
                }
                k += w;
            }
            r += n;
        }
    }

    /// The fixed-order sums of four registers' lanes at once (as [`reduce`] each), in lanes 0–3.
    /// Each is `((a0 + a4) + (a1 + a5)) + ((a2 + a6) + (a3 + a7))`: halves added first, then pairs
    /// gathered by shuffles and added (Zen's `vperm2f128` and `vhaddps` are slow).
    #[inline(always)]
    fn reduce4(x: [__m256; 4]) -> __m128 {
        // SAFETY: register-only AVX operations, on functions compiled with AVX2 enabled.
        unsafe {
            // [a0 + a4, a1 + a5, a2 + a6, a3 + a7] of each register.
            let h = x.map(|v| _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v)));
            // Lane pairs side by side, added: [p, q] of two registers, then p + q of four, where
            // p = (a0 + a4) + (a1 + a5) and q = (a2 + a6) + (a3 + a7).
            let pairs = |u: __m128, v: __m128| {
                _mm_add_ps(_mm_shuffle_ps::<0b10_00_10_00>(u, v), _mm_shuffle_ps::<0b11_01_11_01>(u, v))
            };
            pairs(pairs(h[0], h[1]), pairs(h[2], h[3]))
        }
    }

    /// One block of [`dots`]: rows `j..j + 4` of `w` against samples `b..b + S` of `d`, 4 + S
    /// loads feeding 4·S FMAs.
    ///
    /// # Safety
    /// AVX2/FMA present; the rows, samples and outputs inside the bounds [`dots`] checks.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn dots_block<const S: usize>(
        out: *mut f32,
        os: usize,
        w: *const f32,
        d: *const f32,
        j: usize,
        b: usize,
        stride: usize,
    ) {
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); 4]; S];
            for c in 0..stride / 8 {
                let dv: [__m256; S] = std::array::from_fn(|s| _mm256_loadu_ps(d.add((b + s) * stride + c * 8)));
                for jj in 0..4 {
                    let wv = _mm256_loadu_ps(w.add((j + jj) * stride + c * 8));
                    for (a, dv) in acc.iter_mut().zip(&dv) {
                        a[jj] = _mm256_fmadd_ps(wv, *dv, a[jj]);
                    }
                }
            }
            for (s, a) in acc.iter().enumerate() {
                _mm_storeu_ps(out.add((b + s) * os + j), reduce4(*a));
            }
        }
    }

    /// [`super::dots`] in blocks of 4 rows × 3 samples (7 loads feed 12 FMAs, and 12 independent
    /// chains hide the FMA latency), the sums reduced four at a time by [`reduce4`]; rows left over
    /// one dot at a time. Each dot is computed exactly as [`dot`].
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub fn dots(out: &mut [f32], os: usize, w: &[f32], n_rows: usize, d: &[f32], batch: usize, stride: usize) {
        if n_rows == 0 || batch == 0 {
            return;
        }
        assert!(stride.is_multiple_of(8), "rows of whole 8-lane chunks");
        assert!(w.len() >= n_rows * stride && d.len() >= batch * stride);
        assert!(os >= n_rows && out.len() >= (batch - 1) * os + n_rows);
        let (op, wp, dp) = (out.as_mut_ptr(), w.as_ptr(), d.as_ptr());
        let rows4 = n_rows / 4 * 4;
        let mut b = 0;
        while b < batch {
            let s = (batch - b).min(3);
            for j in (0..rows4).step_by(4) {
                // SAFETY: rows j..j+4 ≤ n_rows, samples b..b+s ≤ batch, outputs inside `out`: the
                // bounds checked above; AVX2/FMA are enabled on this function.
                unsafe {
                    match s {
                        3 => dots_block::<3>(op, os, wp, dp, j, b, stride),
                        2 => dots_block::<2>(op, os, wp, dp, j, b, stride),
                        _ => dots_block::<1>(op, os, wp, dp, j, b, stride),
                    }
                }
            }
            b += s;
        }
        for b in 0..batch {
            for j in rows4..n_rows {
                out[b * os + j] = dot(&w[j * stride..(j + 1) * stride], &d[b * stride..(b + 1) * stride]);
            }
        }
    }

    /// [`super::Activation::through_nonzero`] on whole chunks of 8; returns how many leading
    /// elements it did.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn through_nonzero(tanh: bool, delta: &mut [f32], ys: &[f32]) -> usize {
        let chunks = delta.len().min(ys.len()) / 8;
        let (zero, one) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0));
        for c in 0..chunks {
            // SAFETY: c·8 + 8 ≤ both lengths.
            unsafe {
                let y = _mm256_loadu_ps(ys.as_ptr().add(c * 8));
                let mut d = _mm256_loadu_ps(delta.as_ptr().add(c * 8));
                if tanh {
                    d = _mm256_mul_ps(d, _mm256_sub_ps(one, _mm256_mul_ps(y, y)));
                }
                let keep = _mm256_cmp_ps::<_CMP_NEQ_UQ>(y, zero);
                _mm256_storeu_ps(delta.as_mut_ptr().add(c * 8), _mm256_and_ps(d, keep));
            }
        }
        chunks * 8
    }

    /// [`super::tanh`] on whole chunks of 8, lane by lane the same operations; returns how many
    /// leading elements it did.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn tanh_all(xs: &mut [f32]) -> usize {
        use super::{EXP_TAYLOR, LN2_HI, LN2_LO, ROUND, TANH_CLAMP, TANH_TAYLOR};
        let chunks = xs.len() / 8;
        let sign = _mm256_set1_ps(-0.0);
        for c in 0..chunks {
            // SAFETY: c·8 + 8 ≤ xs.len().
            let x = unsafe { _mm256_loadu_ps(xs.as_ptr().add(c * 8)) };
            let a = _mm256_min_ps(_mm256_andnot_ps(sign, x), _mm256_set1_ps(TANH_CLAMP));
            let small = || {
                let z = _mm256_mul_ps(a, a);
                let mut p = _mm256_set1_ps(TANH_TAYLOR[6]);
                for &k in TANH_TAYLOR[..6].iter().rev() {
                    p = _mm256_fmadd_ps(p, z, _mm256_set1_ps(k));
                }
                _mm256_fmadd_ps(_mm256_mul_ps(a, z), p, a)
            };
            let large = || {
                // exp(2a)
                let y = _mm256_mul_ps(_mm256_set1_ps(2.0), a);
                let round = _mm256_set1_ps(ROUND);
                let k = _mm256_sub_ps(
                    _mm256_add_ps(_mm256_mul_ps(y, _mm256_set1_ps(std::f32::consts::LOG2_E)), round),
                    round,
                );
                let nk = _mm256_xor_ps(k, sign);
                let r = _mm256_fmadd_ps(nk, _mm256_set1_ps(LN2_LO), _mm256_fmadd_ps(nk, _mm256_set1_ps(LN2_HI), y));
                let mut e = _mm256_set1_ps(EXP_TAYLOR[0]);
                for &t in &EXP_TAYLOR[1..] {
                    e = _mm256_fmadd_ps(e, r, _mm256_set1_ps(t));
                }
                let pow = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(k), _mm256_set1_epi32(127)), 23);
                e = _mm256_mul_ps(e, _mm256_castsi256_ps(pow));
                let one = _mm256_set1_ps(1.0);
                _mm256_sub_ps(one, _mm256_div_ps(_mm256_set1_ps(2.0), _mm256_add_ps(e, one)))
            };
            // Lanes below 0.5 take the polynomial: a chunk all on one side skips the other branch.
            let below = _mm256_cmp_ps::<_CMP_LT_OQ>(a, _mm256_set1_ps(0.5));
            let t = match _mm256_movemask_ps(below) {
                0 => large(),
                0xff => small(),
                _ => _mm256_blendv_ps(large(), small(), below),
            };
            let out = _mm256_or_ps(t, _mm256_and_ps(sign, x));
            // SAFETY: as above.
            unsafe { _mm256_storeu_ps(xs.as_mut_ptr().add(c * 8), out) };
        }
        chunks * 8
    }

    /// [`super::sum_of_squares_except`] over the blocks of 32 in `blocks`, lane by lane the same;
    /// returns the four accumulators' lanes summed pairwise as the portable code does.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn sum_of_squares_blocks(xs: &[f32], blocks: impl Iterator<Item = std::ops::Range<usize>>) -> f32 {
        let mut acc = [_mm256_setzero_ps(); 4];
        for range in blocks {
            assert!(range.end * 32 <= xs.len());
            for b in range {
                for (k, a) in acc.iter_mut().enumerate() {
                    // SAFETY: b·32 + k·8 + 8 ≤ range.end·32 ≤ xs.len(), asserted above.
                    let x = unsafe { _mm256_loadu_ps(xs.as_ptr().add(b * 32 + k * 8)) };
                    *a = _mm256_fmadd_ps(x, x, *a);
                }
            }
        }
        reduce(_mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3])))
    }

    /// The fixed-order sum of a register's lanes, as the portable `dot` combines its partial sums.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn reduce(acc: __m256) -> f32 {
        let mut lanes = [0f32; 8];
        // SAFETY: `lanes` holds 8 floats.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), acc) };
        ((lanes[0] + lanes[4]) + (lanes[1] + lanes[5])) + ((lanes[2] + lanes[6]) + (lanes[3] + lanes[7]))
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn dot(x: &[f32], y: &[f32]) -> f32 {
        let n = x.len().min(y.len());
        let chunks = n / 8;
        let mut acc = _mm256_setzero_ps();
        for c in 0..chunks {
            // SAFETY: c·8 + 8 ≤ n ≤ both lengths.
            unsafe {
                acc = _mm256_fmadd_ps(
                    _mm256_loadu_ps(x.as_ptr().add(c * 8)),
                    _mm256_loadu_ps(y.as_ptr().add(c * 8)),
                    acc,
                );
            }
        }
        let mut lanes = [0f32; 8];
        // SAFETY: `lanes` holds 8 floats.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), acc) };
        let mut tail = 0.0f32;
        for i in chunks * 8..n {
            tail = x[i].mul_add(y[i], tail);
        }
        ((lanes[0] + lanes[4]) + (lanes[1] + lanes[5])) + ((lanes[2] + lanes[6]) + (lanes[3] + lanes[7])) + tail
    }
}

/// Whether this CPU can run the AVX2+FMA builds of the hot loops (same arithmetic, wider registers,
/// hardware FMA). `STAYGO_PORTABLE=1` in the environment forces the portable loops, to check that
/// both give the same bits (`bench train` prints a digest of the learned state).
#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2() -> bool {
    static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVX2.get_or_init(|| {
        std::env::var_os("STAYGO_PORTABLE").is_none_or(|v| v != "1")
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
    })
}

/// `Σ x²` for the gradient norm: four 8-lane accumulators over blocks of 32 (one FMA chain would
/// wait on its own latency), combined in a fixed order, so the same bits with or without AVX2.
#[cfg(test)]
pub(crate) fn sum_of_squares(xs: &[f32]) -> f32 {
    sum_of_squares_except(xs, &[])
}

/// [`sum_of_squares`] of `xs` whose elements in the sorted, disjoint ranges `zero` are known to be
/// zero (the gradient rows a backward pass did not touch). The blocks of 32 that lie wholly inside
/// them are skipped: each would add `0·0 = +0` to accumulators that start at +0 and only grow, which
/// changes no bit, so the result is the full sum's.
pub(crate) fn sum_of_squares_except(xs: &[f32], zero: &[std::ops::Range<usize>]) -> f32 {
    let n_blocks = xs.len() / 32;
    let blocks = dense_blocks(n_blocks, zero);
    let tail = xs[n_blocks * 32..].iter().fold(0f32, |t, x| x.mul_add(*x, t));
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: AVX2 and FMA were detected at run time.
        return unsafe { avx::sum_of_squares_blocks(xs, blocks) } + tail;
    }
    sum_of_squares_blocks(xs, blocks) + tail
}

/// The four accumulators of [`sum_of_squares_except`] over the blocks of 32 in `blocks`, combined.
fn sum_of_squares_blocks(xs: &[f32], blocks: impl Iterator<Item = std::ops::Range<usize>>) -> f32 {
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

/// The ranges of blocks of 32 elements, out of the first `n_blocks`, not wholly inside one of the
/// sorted, disjoint element ranges `zero`.
fn dense_blocks(n_blocks: usize, zero: &[std::ops::Range<usize>]) -> impl Iterator<Item = std::ops::Range<usize>> {
    let mut at = 0;
    let mut zero = zero.iter();
    std::iter::from_fn(move || {
        while at < n_blocks {
            let Some(z) = zero.next() else {
                let dense = at..n_blocks;
                at = n_blocks;
                return Some(dense);
            };
            // The whole blocks inside `z`.
            let (first, end) = (z.start.div_ceil(32).max(at), (z.end / 32).min(n_blocks));
            if first >= end {
                continue;
            }
            let dense = at..first;
            at = end;
            if !dense.is_empty() {
                return Some(dense);
            }
        }
        None
    })
}

/// Where one layer's weights and biases are in the flat parameter vector. Rows are padded to a
/// multiple of 8 (`stride`) with weights that stay zero, so every loop runs whole 8-lane chunks: a
/// 2-wide output layer would otherwise fall to masked loads and stores, slow on some CPUs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
struct Layer {
    inputs: usize,
    outputs: usize,
    stride: usize,
    /// Offset of the `inputs × stride` weights (input-major), followed by the `stride` biases.
    offset: usize,
}

impl Layer {
    fn weights(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.inputs * self.stride
    }

    #[cfg(test)]
    fn row(&self, j: usize) -> std::ops::Range<usize> {
        let start = self.offset + j * self.stride;
        start..start + self.stride
    }

    fn biases(&self) -> std::ops::Range<usize> {
        let start = self.offset + self.inputs * self.stride;
        start..start + self.stride
    }

    fn len(&self) -> usize {
        (self.inputs + 1) * self.stride
    }
}

/// An MLP `one-hot(n_obs) → hidden… → n_out`, with `activation` after every hidden layer and a
/// linear output.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Mlp {
    layers: Vec<Layer>,
    activation: Activation,
    /// Where this network starts in the caller's flat vector.
    start: usize,
    len: usize,
}

/// A network's first-layer weights: one row of `stride` floats per observation, from `offset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OneHotRows {
    pub offset: usize,
    pub stride: usize,
    pub n_obs: usize,
}

impl OneHotRows {
    /// The weights of observation `o`.
    pub fn row(&self, o: usize) -> std::ops::Range<usize> {
        let start = self.offset + o * self.stride;
        start..start + self.stride
    }

    /// Appends to `out`, in increasing order and merged where adjacent, the rows of the
    /// observations not in `sorted` (increasing, no repeats).
    pub fn others(&self, sorted: &[usize], out: &mut Vec<std::ops::Range<usize>>) {
        let mut at = self.offset;
        for &o in sorted.iter().filter(|&&o| o < self.n_obs) {
            if self.row(o).start > at {
                out.push(at..self.row(o).start);
            }
            at = self.row(o).end;
        }
        if self.row(self.n_obs).start > at {
            out.push(at..self.row(self.n_obs).start);
        }
    }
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

impl Trace {
    /// The network's output.
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], Vec::as_slice)
    }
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

impl Mlp {
    /// The layout of a network starting at `start` in a flat vector.
    pub fn new(n_obs: usize, hidden: &[usize], n_out: usize, activation: Activation, start: usize) -> Mlp {
        let pad = |w: usize| w.div_ceil(8) * 8;
        let mut widths = vec![n_obs];
        widths.extend_from_slice(hidden);
        widths.push(n_out);
        let mut offset = start;
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(l, w)| {
                // A layer's inputs are the previous layer's padded outputs (the one-hot input is not).
                let inputs = if l == 0 { w[0] } else { pad(w[0]) };
                let layer = Layer { inputs, outputs: w[1], stride: pad(w[1]), offset };
                offset += layer.len();
                layer
            })
            .collect();
        Mlp { layers, activation, start, len: offset - start }
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Number of inputs (observations, one-hot).
    pub fn inputs(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inputs)
    }

    /// Where the network's parameters end in the flat vector.
    pub fn end(&self) -> usize {
        self.start + self.len
    }

    pub fn n_out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.outputs)
    }

    /// Fills this network's part of `params` (the padding with zeros).
    pub fn init(&self, params: &mut [f32], init: Init, rng: &mut impl rand::Rng) {
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            params[layer.offset..layer.offset + layer.len()].fill(0.0);
            // Real inputs: the previous layer's real width (the rest are padding rows).
            let real_inputs = if l == 0 { layer.inputs } else { self.layers[l - 1].outputs };
            let at = |j: usize, k: usize| layer.offset + j * layer.stride + k;
            match init {
                Init::PyTorchDefault => {
                    let bound = 1.0 / (real_inputs as f64).sqrt();
                    for j in 0..real_inputs {
                        for k in 0..layer.outputs {
                            params[at(j, k)] = rng.random_range(-bound..bound) as f32;
                        }
                    }
                    for k in 0..layer.outputs {
                        params[layer.biases().start + k] = rng.random_range(-bound..bound) as f32;
                    }
                }
                Init::Orthogonal { hidden_gain, output_gain } => {
                    let gain = if l == last { output_gain } else { hidden_gain };
                    // PyTorch's weight is outputs × inputs; ours is its transpose. Either way one
                    // side is orthonormal, scaled by the gain. Biases stay zero.
                    let q = orthonormal(real_inputs, layer.outputs, rng);
                    for j in 0..real_inputs {
                        for k in 0..layer.outputs {
                            params[at(j, k)] = (gain * q[j * layer.outputs + k]) as f32;
                        }
                    }
                }
            }
        }
    }

    /// Forward pass for observation `obs`, keeping the activations in `trace`.
    pub fn forward(&self, params: &[f32], obs: usize, trace: &mut Trace) {
        #[cfg(target_arch = "x86_64")]
        if has_avx2() {
            // SAFETY: AVX2 was detected at run time.
            return unsafe { self.forward_avx2(params, obs, trace) };
        }
        self.forward_with(params, obs, trace, accumulate_rows)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_avx2(&self, params: &[f32], obs: usize, trace: &mut Trace) {
        self.forward_with(params, obs, trace, |out, weights, input, rows, stride| {
            avx::accumulate_any(out, weights, input, rows, stride)
        })
    }

    #[inline(always)]
    fn forward_with(
        &self,
        params: &[f32],
        obs: usize,
        trace: &mut Trace,
        rows: impl Fn(&mut [f32], &[f32], &[f32], &[u32], usize),
    ) {
        trace.obs = obs;
        trace.acts.resize_with(self.layers.len(), Vec::new);
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let (done, rest) = trace.acts.split_at_mut(l);
            let out = &mut rest[0];
            out.clear();
            out.extend_from_slice(&params[layer.biases()]);
            let weights = &params[layer.weights()];
            let stride = layer.stride;
            if l == 0 {
                for (o, w) in out.iter_mut().zip(&weights[obs * stride..(obs + 1) * stride]) {
                    *o += w;
                }
            } else {
                let input = &done[l - 1];
                let n = nonzero_indices(input, &mut trace.nonzero);
                rows(out, weights, input, &trace.nonzero[..n], stride);
            }
            if l < last {
                self.activation.apply_all(out);
            } else {
                out.truncate(layer.outputs);
            }
        }
    }

    /// The delta of the layer below `layer` for one sample: `below = (Wᵀ·d) ⊙ f'(input)` over the
    /// non-zero inputs (the others stay 0). Leaves their indices in `nonzero` and returns how many.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn delta_below(
        &self,
        layer: Layer,
        weights: &[f32],
        input: &[f32],
        d: &[f32],
        below: &mut [f32],
        nonzero: &mut Vec<u32>,
        dots: &impl Fn(&mut [f32], &[f32], usize, &[u32], &[f32]),
    ) -> usize {
        let stride = layer.stride;
        let n = nonzero_indices(input, nonzero);
        let rows = &nonzero[..n];
        if layer.outputs < 8 {
            // A narrow layer (the output heads) has zero padding lanes: summing only the real
            // outputs, in order, beats an 8-lane reduction.
            for &j in rows {
                let w = &weights[j as usize * stride..];
                below[j as usize] = (0..layer.outputs).fold(0.0f32, |acc, k| w[k].mul_add(d[k], acc));
            }
        } else {
            dots(below, weights, stride, rows, d);
        }
        self.activation.through_nonzero(below, input);
        n
    }

    /// Backward pass: adds to `grads` the gradient of a loss whose gradient with respect to the
    /// output of `trace`'s forward pass is `d_out`.
    pub fn backward(&self, params: &[f32], trace: &Trace, d_out: &[f32], grads: &mut [f32], scratch: &mut Backprop) {
        #[cfg(target_arch = "x86_64")]
        if has_avx2() {
            // SAFETY: AVX2 was detected at run time.
            return unsafe { self.backward_avx2(params, trace, d_out, grads, scratch) };
        }
        self.backward_with(params, trace, d_out, grads, scratch, axpy, dot_rows)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn backward_avx2(
        &self,
        params: &[f32],
        trace: &Trace,
        d_out: &[f32],
        grads: &mut [f32],
        scratch: &mut Backprop,
    ) {
        self.backward_with(
            params,
            trace,
            d_out,
            grads,
            scratch,
            |y, a, x| avx::axpy(y, a, x),
            |out, weights, stride, rows, d| avx::dot_rows(out, weights, stride, rows, d),
        )
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn backward_with(
        &self,
        params: &[f32],
        trace: &Trace,
        d_out: &[f32],
        grads: &mut [f32],
        scratch: &mut Backprop,
        axpy: impl Fn(&mut [f32], f32, &[f32]),
        dots: impl Fn(&mut [f32], &[f32], usize, &[u32], &[f32]),
    ) {
        // `scratch` holds two halves: the current layer's delta and the one below.
        let widest = self.layers.iter().map(|l| l.inputs.max(l.stride)).max().unwrap_or(0);
        if scratch.deltas.len() < 2 * widest {
            scratch.deltas.resize(2 * widest, 0.0);
        }
        let (mut delta, mut next) = scratch.deltas[..2 * widest].split_at_mut(widest);
        delta.fill(0.0);
        delta[..d_out.len()].copy_from_slice(d_out);
        for l in (0..self.layers.len()).rev() {
            let layer = self.layers[l];
            let d = &delta[..layer.stride];
            axpy(&mut grads[layer.biases()], 1.0, d);
            let (gw, weights) = (layer.weights(), &params[layer.weights()]);
            if l == 0 {
                let row = layer.offset + trace.obs * layer.stride;
                axpy(&mut grads[row..row + layer.stride], 1.0, d);
                break;
            }
            let input = &trace.acts[l - 1];
            let below = &mut next[..layer.inputs];
            below.fill(0.0);
            let stride = layer.stride;
            let grads_w = &mut grads[gw];
            let n = self.delta_below(layer, weights, input, d, below, &mut scratch.nonzero, &dots);
            for &j in &scratch.nonzero[..n] {
                let j = j as usize;
                axpy(&mut grads_w[j * stride..(j + 1) * stride], input[j], d);
            }
            std::mem::swap(&mut delta, &mut next);
        }
    }
}

impl Mlp {
    /// Where the first layer's rows are: a backward pass gives a gradient only to the rows of the
    /// observations it goes through.
    pub fn one_hot_rows(&self) -> OneHotRows {
        let first = self.layers.first().copied().unwrap_or(Layer { inputs: 0, outputs: 0, stride: 0, offset: 0 });
        OneHotRows { offset: first.offset, stride: first.stride, n_obs: first.inputs }
    }

    /// Forward passes for a batch of observations, layer by layer, keeping the activations in
    /// `trace`: each layer is one matrix product over the whole batch, in register blocks, instead
    /// of one row-vector product per sample. Sample by sample the same bits as [`Mlp::forward`].
    pub fn forward_batch(&self, params: &[f32], obs: &[usize], trace: &mut BatchTrace) {
        #[cfg(target_arch = "x86_64")]
        if has_avx2() {
            // SAFETY: AVX2 was detected at run time.
            return unsafe { self.forward_batch_avx2(params, obs, trace) };
        }
        self.forward_batch_with(params, obs, trace, gemm_acc)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_batch_avx2(&self, params: &[f32], obs: &[usize], trace: &mut BatchTrace) {
        self.forward_batch_with(params, obs, trace, |c, bias, a, ars, ats, b, rows, inner, stride| {
            avx::gemm_acc(c, bias, a, ars, ats, b, rows, inner, stride)
        })
    }

    #[inline(always)]
    fn forward_batch_with(
        &self,
        params: &[f32],
        obs: &[usize],
        trace: &mut BatchTrace,
        gemm: impl Fn(&mut [f32], Option<&[f32]>, &[f32], usize, usize, &[f32], usize, usize, usize),
    ) {
        let batch = obs.len();
        trace.obs.clear();
        trace.obs.extend_from_slice(obs);
        trace.acts.resize_with(self.layers.len(), Vec::new);
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let (done, rest) = trace.acts.split_at_mut(l);
            let out = &mut rest[0];
            let stride = layer.stride;
            // Every element is written below (no clearing pass).
            out.resize(batch * stride, 0.0);
            let (weights, bias) = (&params[layer.weights()], &params[layer.biases()]);
            if l == 0 {
                for (row, &o) in out.chunks_exact_mut(stride).zip(obs) {
                    for ((x, b), w) in row.iter_mut().zip(bias).zip(&weights[o * stride..(o + 1) * stride]) {
                        *x = b + w;
                    }
                }
            } else {
                gemm(out, Some(bias), &done[l - 1], layer.inputs, 1, weights, batch, layer.inputs, stride);
            }
            if l < last {
                self.activation.apply_all(out);
            }
        }
        trace.n_out = self.n_out();
        trace.top = self.layers[last].stride;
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
        #[cfg(target_arch = "x86_64")]
        if has_avx2() {
            // SAFETY: AVX2 was detected at run time.
            return unsafe { self.backward_batch_avx2(params, trace, d_outs, grads, scratch) };
        }
        self.backward_batch_with(params, trace, d_outs, grads, scratch, axpy, gemm_acc, dots)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn backward_batch_avx2(
        &self,
        params: &[f32],
        trace: &BatchTrace,
        d_outs: &[f32],
        grads: &mut [f32],
        scratch: &mut BatchBackprop,
    ) {
        self.backward_batch_with(
            params,
            trace,
            d_outs,
            grads,
            scratch,
            |y, a, x| avx::axpy(y, a, x),
            |c, bias, a, ars, ats, b, rows, inner, stride| avx::gemm_acc(c, bias, a, ars, ats, b, rows, inner, stride),
            |out, os, w, n_rows, d, batch, stride| avx::dots(out, os, w, n_rows, d, batch, stride),
        )
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn backward_batch_with(
        &self,
        params: &[f32],
        trace: &BatchTrace,
        d_outs: &[f32],
        grads: &mut [f32],
        scratch: &mut BatchBackprop,
        axpy: impl Fn(&mut [f32], f32, &[f32]),
        gemm: impl Fn(&mut [f32], Option<&[f32]>, &[f32], usize, usize, &[f32], usize, usize, usize),
        dots: impl Fn(&mut [f32], usize, &[f32], usize, &[f32], usize, usize),
    ) {
        let n_out = self.n_out();
        let batch = d_outs.len() / n_out.max(1);
        assert!(batch <= trace.len(), "{batch} output gradients for {} forward passes", trace.len());
        if batch == 0 {
            return;
        }
        let widest = self.layers.iter().map(|l| l.inputs.max(l.stride)).max().unwrap_or(0);
        let s = scratch;
        for v in [&mut s.deltas, &mut s.below] {
            if v.len() < batch * widest {
                v.resize(batch * widest, 0.0);
            }
        }
        let top = self.layers.last().map_or(0, |l| l.stride);
        let (mut delta, mut below) = (&mut s.deltas[..], &mut s.below[..]);
        for b in 0..batch {
            let row = &mut delta[b * top..(b + 1) * top];
            row.fill(0.0);
            row[..n_out].copy_from_slice(&d_outs[b * n_out..(b + 1) * n_out]);
        }
        for l in (0..self.layers.len()).rev() {
            let layer = self.layers[l];
            let stride = layer.stride;
            for b in 0..batch {
                axpy(&mut grads[layer.biases()], 1.0, &delta[b * stride..(b + 1) * stride]);
            }
            if l == 0 {
                for (b, &o) in trace.obs[..batch].iter().enumerate() {
                    let row = layer.offset + o * stride;
                    axpy(&mut grads[row..row + stride], 1.0, &delta[b * stride..(b + 1) * stride]);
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
                        axpy(row, delta[b * stride + k], &s.transposed[k * inputs..(k + 1) * inputs]);
                    }
                }
            } else {
                dots(below_l, inputs, weights, inputs, delta, batch, stride);
            }
            // Only inputs that are not zero pass a delta down (`delta_below` skips the others).
            self.activation.through_nonzero(below_l, input);
            // ∂W[j] += Σ_b input_b[j] · delta_b: rows j of the weights, coefficients down the batch.
            gemm(&mut grads[layer.weights()], None, input, 1, inputs, delta, inputs, batch, stride);
            std::mem::swap(&mut delta, &mut below);
        }
    }
}

/// A standard normal sample (Box–Muller), f64.
fn normal(rng: &mut impl rand::Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A random `rows × cols` matrix (row-major) with orthonormal columns if `rows ≥ cols`, orthonormal
/// rows otherwise: modified Gram–Schmidt on Gaussian vectors, as `torch.nn.init.orthogonal_`'s QR
/// with its sign correction.
pub fn orthonormal(rows: usize, cols: usize, rng: &mut impl rand::Rng) -> Vec<f64> {
    let (tall, short) = (rows.max(cols), rows.min(cols));
    // `short` vectors of length `tall`.
    let mut v: Vec<Vec<f64>> = (0..short).map(|_| (0..tall).map(|_| normal(rng)).collect()).collect();
    for i in 0..short {
        for j in 0..i {
            let (a, b) = v.split_at_mut(i);
            let proj: f64 = a[j].iter().zip(&b[0]).map(|(x, y)| x * y).sum();
            for (x, y) in b[0].iter_mut().zip(&a[j]) {
                *x -= proj * y;
            }
        }
        let norm = v[i].iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        for x in &mut v[i] {
            *x /= norm;
        }
    }
    let mut m = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            m[r * cols + c] = if rows >= cols { v[c][r] } else { v[r][c] };
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::ChaCha8Rng;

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
        // The AVX2 loop (when present) gives the scalar function's bits, chunk and tail alike.
        let mut vector = xs.clone();
        Activation::Tanh.apply_all(&mut vector);
        for (v, &x) in vector.iter().zip(&xs) {
            assert_eq!(v.to_bits(), tanh(x).to_bits(), "tanh({x})");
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
            if has_avx2() {
                let mut fast = vec![f32::NAN; rows * stride];
                // SAFETY: AVX2 and FMA were detected at run time.
                unsafe { avx::gemm_acc(&mut fast, Some(&bias), &a, inner, 1, &b, rows, inner, stride) };
                assert_eq!(bits(&fast), bits(&want_bias), "AVX2 gemm from a bias row");
            }
            #[cfg(target_arch = "x86_64")]
            if has_avx2() {
                let mut fast = c0.clone();
                // SAFETY: AVX2 and FMA were detected at run time.
                unsafe { avx::gemm_acc(&mut fast, None, &a_t, 1, rows, &b, rows, inner, stride) };
                assert_eq!(bits(&fast), bits(&want), "AVX2 gemm {rows}×{inner}×{stride}");
            }
            // An empty sum: the bias rows, or `c` untouched, from empty coefficients and rows.
            let mut empty = c0.clone();
            gemm_acc(&mut empty, Some(&bias), &[], inner, 1, &[], rows, 0, stride);
            assert_eq!(bits(&empty), bits(&bias.repeat(rows)));
            #[cfg(target_arch = "x86_64")]
            if has_avx2() {
                let mut fast = c0.clone();
                // SAFETY: AVX2 and FMA were detected at run time.
                unsafe { avx::gemm_acc(&mut fast, None, &[], 1, rows, &[], rows, 0, stride) };
                assert_eq!(bits(&fast), bits(&c0));
                unsafe { avx::gemm_acc(&mut fast, Some(&bias), &[], 1, rows, &[], rows, 0, stride) };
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
            if has_avx2() {
                let mut fast = vec![0f32; batch * os];
                // SAFETY: AVX2 and FMA were detected at run time.
                unsafe { avx::dots(&mut fast, os, &b, n_rows, &c0, batch, stride) };
                assert_eq!(bits(&fast), bits(&portable), "AVX2 dots {n_rows}×{batch}×{stride}");
            }
        }
    }

    /// The loss `Σ c_k · out_k` and its gradient by central finite differences (in f64 around f32).
    fn check_gradients(activation: Activation) {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let net = Mlp::new(7, &[9, 6], 3, activation, 0);
        let mut params = vec![0f32; net.len()];
        net.init(&mut params, Init::PyTorchDefault, &mut rng);
        let c = [0.7f32, -1.3, 0.4];
        let loss = |p: &[f32]| {
            let mut t = Trace::default();
            net.forward(p, 4, &mut t);
            t.output().iter().zip(&c).map(|(o, c)| f64::from(o * c)).sum::<f64>()
        };
        let mut trace = Trace::default();
        net.forward(&params, 4, &mut trace);
        let mut grads = vec![0f32; net.len()];
        net.backward(&params, &trace, &c, &mut grads, &mut Backprop::default());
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
            if analytic != 0.0 {
                checked += 1;
            }
        }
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
        if has_avx2() {
            // SAFETY: AVX2 and FMA were detected at run time.
            let fast = unsafe { avx::sum_of_squares_blocks(&xs, dense_blocks(n_blocks, &zero)) };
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
}
