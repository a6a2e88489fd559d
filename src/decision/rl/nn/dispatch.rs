//! The one place that chooses between the AVX2 kernels and the portable ones.
//!
//! A pass is written once, generic over a [`Kernels`](super::kernels::Kernels) set, as an [`Op`]; [`dispatch`] runs it
//! with `avx2::Avx2` where the CPU has AVX2 and FMA, else with [`Portable`]. The AVX2 run enters
//! through a single `#[target_feature]` function into which the whole pass is inlined, so the
//! pass's glue code (lookups, index lists, the ReLU) gets AVX2 and hardware FMA as well, not only
//! the kernels it calls.

use super::kernels::{Op, Portable};

/// Runs `op` with the fastest kernels this CPU has. The check is one load of a cached flag.
#[inline(always)]
pub(super) fn dispatch<O: Op>(op: O) -> O::Output {
    #[cfg(target_arch = "x86_64")]
    if let Some(avx2) = super::avx2::Avx2::detect() {
        return avx2.run(op);
    }
    op.run(Portable)
}
