//! What this machine's core can do at best, for the RL agents' floor (docs/results.md, "The floor
//! on this machine"): the f32 fused multiply-add rate with every FMA pipe busy, and the rate of
//! the square root + division that every exact Adam or RMSprop step needs per parameter, alone and
//! with 12 or 24 FMAs beside every 8 parameters (if the divider and the FMA pipes worked in
//! parallel, those would take about as long as the longer part). `cargo bench --bench peak`.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};

#[cfg(target_arch = "x86_64")]
mod avx {
    use std::arch::x86_64::*;

    /// One round of 12 independent 8-lane FMA chains (enough to cover the FMA latency).
    #[target_feature(enable = "avx2,fma")]
    fn fma_round(acc: &mut [__m256; 12]) {
        let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-6));
        for x in acc {
            *x = _mm256_fmadd_ps(*x, a, b);
        }
    }

    /// The chains' sum, so the work cannot be optimised away.
    #[target_feature(enable = "avx2,fma")]
    fn checksum(acc: [__m256; 12]) -> f32 {
        let mut s = _mm256_setzero_ps();
        for x in acc {
            s = _mm256_add_ps(s, x);
        }
        let mut out = [0f32; 8];
        // SAFETY: `out` holds 8 floats.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
        out.iter().sum()
    }

    /// `n` rounds of the FMA chains.
    #[target_feature(enable = "avx2,fma")]
    pub fn fma_chains(n: usize) -> f32 {
        let mut acc = [_mm256_setzero_ps(); 12];
        for _ in 0..n {
            fma_round(&mut acc);
        }
        checksum(acc)
    }

    /// `p −= lr / (sqrt(v) + eps)` over `p`, `reps` times: the divider-bound core of an exact
    /// Adam/RMSprop step; with `rounds × 12` independent FMAs issued beside each chunk, to see
    /// whether the FMA pipes keep working while the divider is busy.
    #[target_feature(enable = "avx2,fma")]
    pub fn sqrt_div(p: &mut [f32], v: &[f32], reps: usize, rounds: usize) -> f32 {
        let (lr, eps) = (_mm256_set1_ps(1e-4), _mm256_set1_ps(1e-8));
        let mut acc = [_mm256_setzero_ps(); 12];
        for _ in 0..reps {
            for (pc, vc) in p.chunks_exact_mut(8).zip(v.chunks_exact(8)) {
                // SAFETY: both chunks hold exactly 8 floats.
                unsafe {
                    let d = _mm256_add_ps(_mm256_sqrt_ps(_mm256_loadu_ps(vc.as_ptr())), eps);
                    let x = _mm256_sub_ps(_mm256_loadu_ps(pc.as_ptr()), _mm256_div_ps(lr, d));
                    _mm256_storeu_ps(pc.as_mut_ptr(), x);
                }
                for _ in 0..rounds {
                    fma_round(&mut acc);
                }
            }
        }
        checksum(acc)
    }
}

#[cfg(target_arch = "x86_64")]
fn peak(c: &mut Criterion) {
    if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
        eprintln!("no AVX2/FMA on this machine: nothing to measure");
        return;
    }
    let mut group = c.benchmark_group("peak");
    let rounds = 100_000;
    // 12 chains × 8 lanes per round.
    group.throughput(Throughput::Elements((rounds * 96) as u64));
    // SAFETY: AVX2 and FMA were detected above.
    group.bench_function("f32 FMA", |b| b.iter(|| unsafe { avx::fma_chains(std::hint::black_box(rounds)) }));
    // The DQN network's parameter count, padded to whole lanes.
    let n = 9_544;
    let (mut p, v) = (vec![1.0f32; n], vec![2.0f32; n]);
    group.throughput(Throughput::Elements(n as u64));
    for fmas in [0, 1, 2] {
        let name = format!("sqrt + division per parameter, {} FMAs beside each 8", fmas * 12);
        // SAFETY: AVX2 and FMA were detected above.
        group.bench_function(name, |b| b.iter(|| unsafe { avx::sqrt_div(&mut p, &v, 1, fmas) }));
    }
    group.finish();
}

#[cfg(not(target_arch = "x86_64"))]
fn peak(_: &mut Criterion) {
    eprintln!("this benchmark measures x86-64 AVX2 units only");
}

criterion_group!(benches, peak);
criterion_main!(benches);
