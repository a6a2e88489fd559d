//! What this machine's core can do at best, for the RL agents' floor (README, "The floor on this
//! machine"): the f32 fused multiply-add rate with every FMA pipe busy, and the rate of the
//! square root + division that every exact Adam or RMSprop step needs per parameter.
//! `cargo run --release --example peak`

use std::time::Instant;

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

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            println!("no AVX2/FMA on this machine: nothing to measure");
            return;
        }
        let rounds = 100_000_000;
        let start = Instant::now();
        // SAFETY: AVX2 and FMA were detected above.
        let check = unsafe { avx::fma_chains(rounds) };
        let secs_fma = start.elapsed().as_secs_f64();
        println!(
            "f32 FMA: {:.1} G per second on one core (checksum {check:.3})",
            (rounds * 96) as f64 / secs_fma / 1e9
        );
        // The DQN network's parameter count, padded to whole lanes.
        let n = 9_544;
        let (mut p, v) = (vec![1.0f32; n], vec![2.0f32; n]);
        let reps = 20_000;
        let start = Instant::now();
        // SAFETY: AVX2 and FMA were detected above.
        unsafe { avx::sqrt_div(&mut p, &v, reps, 0) };
        let secs = start.elapsed().as_secs_f64();
        println!(
            "sqrt + division: {:.2} ns per parameter ({} parameters × {reps} steps, checksum {:.3})",
            secs / (n * reps) as f64 * 1e9,
            n,
            p[0]
        );
        // The same steps with 12 or 24 8-lane FMAs beside each chunk. If the divider and the FMA
        // pipes worked in parallel, the whole would take about the longer of the two parts.
        let chunks = (n / 8 * reps) as f64;
        for fma_rounds in [1, 2] {
            let fma_alone = chunks * (fma_rounds * 96) as f64 / (rounds * 96) as f64 * secs_fma;
            let start = Instant::now();
            // SAFETY: AVX2 and FMA were detected above.
            let check = unsafe { avx::sqrt_div(&mut p, &v, reps, fma_rounds) };
            let both = start.elapsed().as_secs_f64();
            println!(
                "the same with {} FMAs beside each 8 parameters: {both:.3} s \
                 (apart: {secs:.3} s + {fma_alone:.3} s = {:.3} s; checksum {check:.3})",
                fma_rounds * 12,
                secs + fma_alone
            );
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    println!("this example measures x86-64 AVX2 units only");
}
