//! The kernels again in AVX2/FMA intrinsics, chosen at run time on x86-64 CPUs that have both.
//! The default x86-64 target has neither, so there the portable loops run on SSE2 with a library
//! call for every `mul_add`; these get hardware FMA, 256-bit registers and register blocking.
//!
//! Lane `l` of each accumulator sums exactly the products the portable kernels' `acc[l]` sums,
//! with the same fused rounding, so both give identical bits: only the speed differs.

use std::arch::x86_64::*;

use super::kernels::{EXP_TAYLOR, Kernels, LN2_HI, LN2_LO, Op, Portable, ROUND, TANH_CLAMP, TANH_TAYLOR};

/// Whether this CPU can run the AVX2+FMA builds of the hot loops (same arithmetic, wider registers,
/// hardware FMA). `STAYGO_PORTABLE=1` in the environment forces the portable loops, to check that
/// both give the same bits (`bench train` prints a digest of the learned state).
pub(crate) fn has_avx2() -> bool {
    static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVX2.get_or_init(|| {
        std::env::var_os("STAYGO_PORTABLE").is_none_or(|v| v != "1")
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
    })
}

/// The AVX2 kernel set. A value is proof that [`has_avx2`] said yes: [`Avx2::detect`] is the only
/// way to make one, which is what makes the `unsafe` calls below sound.
#[derive(Debug, Clone, Copy)]
pub(super) struct Avx2(());

impl Avx2 {
    #[inline(always)]
    pub(super) fn detect() -> Option<Avx2> {
        has_avx2().then_some(Avx2(()))
    }

    /// `op` with these kernels, the whole of it compiled for AVX2 and FMA.
    #[inline(always)]
    pub(super) fn run<O: Op>(self, op: O) -> O::Output {
        // SAFETY: an `Avx2` exists only where AVX2 and FMA were detected.
        unsafe { self.run_enabled(op) }
    }

    /// The single `#[target_feature]` entry: `O::run` is inlined here, and with it the pass's glue
    /// code, which is thus compiled with hardware FMA and 256-bit registers as well.
    #[target_feature(enable = "avx2,fma")]
    fn run_enabled<O: Op>(self, op: O) -> O::Output {
        op.run(self)
    }
}

impl Kernels for Avx2 {
    #[inline(always)]
    fn axpy(self, y: &mut [f32], a: f32, x: &[f32]) {
        // SAFETY: `self` proves that AVX2 and FMA were detected.
        unsafe { axpy(y, a, x) }
    }

    #[inline(always)]
    fn accumulate_rows(self, out: &mut [f32], weights: &[f32], input: &[f32], rows: &[u32], stride: usize) {
        // SAFETY: `self` proves that AVX2 and FMA were detected.
        unsafe { accumulate_any(out, weights, input, rows, stride) }
    }

    #[inline(always)]
    fn dot_rows(self, out: &mut [f32], weights: &[f32], stride: usize, rows: &[u32], d: &[f32]) {
        // SAFETY: `self` proves that AVX2 and FMA were detected.
        unsafe { dot_rows(out, weights, stride, rows, d) }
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
        // SAFETY: `self` proves that AVX2 and FMA were detected.
        unsafe { gemm_acc(c, bias, a, ars, ats, b, rows, inner, stride) }
    }

    #[inline(always)]
    fn dots(self, out: &mut [f32], os: usize, w: &[f32], n_rows: usize, d: &[f32], batch: usize, stride: usize) {
        // SAFETY: `self` proves that AVX2 and FMA were detected.
        unsafe { dots(out, os, w, n_rows, d, batch, stride) }
    }

    #[inline(always)]
    fn tanh_all(self, xs: &mut [f32]) {
        // SAFETY: `self` proves that AVX2 and FMA were detected.
        let done = unsafe { tanh_all(xs) };
        Portable.tanh_all(&mut xs[done..]);
    }

    #[inline(always)]
    fn through_nonzero(self, tanh: bool, delta: &mut [f32], ys: &[f32]) {
        // SAFETY: `self` proves that AVX2 and FMA were detected.
        let done = unsafe { through_nonzero(tanh, delta, ys) };
        Portable.through_nonzero(tanh, &mut delta[done..], &ys[done..]);
    }

    #[inline(always)]
    fn sum_of_squares_blocks(self, xs: &[f32], blocks: impl Iterator<Item = std::ops::Range<usize>>) -> f32 {
        // SAFETY: `self` proves that AVX2 and FMA were detected.
        unsafe { sum_of_squares_blocks(xs, blocks) }
    }
}

/// `y += a · x`, as [`super::kernels::axpy`].
#[inline]
#[target_feature(enable = "avx2,fma")]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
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
fn accumulate_rows<const C: usize>(out: &mut [f32], weights: &[f32], input: &[f32], rows: &[u32]) {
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
fn accumulate_any(out: &mut [f32], weights: &[f32], input: &[f32], rows: &[u32], stride: usize) {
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

/// `out[j] = weights[j] · d` for the rows `j` in `rows` (rows of `stride`, a multiple of 8), four
/// rows at a time so that their FMA chains overlap. Each dot is computed exactly as
/// [`super::kernels::dot`].
#[inline]
#[target_feature(enable = "avx2,fma")]
fn dot_rows(out: &mut [f32], weights: &[f32], stride: usize, rows: &[u32], d: &[f32]) {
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

/// [`super::kernels::gemm_acc`], in register blocks of 4 rows × 2 chunks: per step of the sum 2
/// loads and 4 broadcasts feed 8 FMAs (one row at a time needs a load per FMA). Element by element
/// the same fused operations in the same order.
#[inline]
#[target_feature(enable = "avx2,fma")]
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

/// [`super::kernels::dots`] in blocks of 4 rows × 3 samples (7 loads feed 12 FMAs, and 12
/// independent chains hide the FMA latency), the sums reduced four at a time by [`reduce4`]; rows
/// left over one dot at a time. Each dot is computed exactly as [`super::kernels::dot`].
#[inline]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
fn dots(out: &mut [f32], os: usize, w: &[f32], n_rows: usize, d: &[f32], batch: usize, stride: usize) {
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

/// [`Kernels::through_nonzero`] on whole chunks of 8; returns how many leading
/// elements it did.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn through_nonzero(tanh: bool, delta: &mut [f32], ys: &[f32]) -> usize {
    let chunks = delta.len().min(ys.len()) / 8;
    let (zero, one) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0));
    for c in 0..chunks {
        // SAFETY: c·8 + 8 ≤ both lengths.
        unsafe {
            let y = _mm256_loadu_ps(ys.as_ptr().add(c * 8));
            let mut d = _mm256_loadu_ps(delta.as_ptr().add(c * 8));
            if tanh {
                d = _mm256_mul_ps(d, _mm256_sub_ps(one, _mm256_mul_ps(y, y)));
            } else {
                d = _mm256_and_ps(d, _mm256_cmp_ps::<_CMP_NEQ_UQ>(y, zero));
            }
            _mm256_storeu_ps(delta.as_mut_ptr().add(c * 8), d);
        }
    }
    chunks * 8
}

/// [`super::tanh`] on whole chunks of 8, lane by lane the same operations; returns how many
/// leading elements it did.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn tanh_all(xs: &mut [f32]) -> usize {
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
            let k =
                _mm256_sub_ps(_mm256_add_ps(_mm256_mul_ps(y, _mm256_set1_ps(std::f32::consts::LOG2_E)), round), round);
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

/// [`super::kernels::sum_of_squares_blocks`] over the blocks of 32 in `blocks`, lane by lane the
/// same; returns the four accumulators' lanes summed pairwise as the portable code does.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn sum_of_squares_blocks(xs: &[f32], blocks: impl Iterator<Item = std::ops::Range<usize>>) -> f32 {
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

/// [`super::kernels::dot`], one register of partial sums.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn dot(x: &[f32], y: &[f32]) -> f32 {
    let n = x.len().min(y.len());
    let chunks = n / 8;
    let mut acc = _mm256_setzero_ps();
    for c in 0..chunks {
        // SAFETY: c·8 + 8 ≤ n ≤ both lengths.
        unsafe {
            acc = _mm256_fmadd_ps(_mm256_loadu_ps(x.as_ptr().add(c * 8)), _mm256_loadu_ps(y.as_ptr().add(c * 8)), acc);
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
