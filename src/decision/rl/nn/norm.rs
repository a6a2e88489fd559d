//! `Σ x²` of a gradient for the global norm clip, skipping the rows a backward pass left at zero.

use super::dispatch::dispatch;
use super::kernels::{Kernels, Op};

/// `Σ x²` for the gradient norm: four 8-lane accumulators over blocks of 32, combined in a fixed
/// order, so the same bits with or without AVX2.
#[cfg(test)]
pub(crate) fn sum_of_squares(xs: &[f32]) -> f32 {
    sum_of_squares_except(xs, &[])
}

/// [`sum_of_squares`] of `xs` whose elements in the sorted, disjoint ranges `zero` are known to be
/// zero (the gradient rows a backward pass did not touch). The blocks of 32 that lie wholly inside
/// them are skipped: each would add `0·0 = +0` to accumulators that start at +0 and only grow, which
/// changes no bit, so the result is the full sum's.
pub(crate) fn sum_of_squares_except(xs: &[f32], zero: &[std::ops::Range<usize>]) -> f32 {
    struct Blocks<'a> {
        xs: &'a [f32],
        n_blocks: usize,
        zero: &'a [std::ops::Range<usize>],
    }
    impl Op for Blocks<'_> {
        type Output = f32;

        #[inline(always)]
        fn run<K: Kernels>(self, kern: K) -> f32 {
            kern.sum_of_squares_blocks(self.xs, dense_blocks(self.n_blocks, self.zero))
        }
    }
    let n_blocks = xs.len() / 32;
    let tail = xs[n_blocks * 32..].iter().fold(0f32, |t, x| x.mul_add(*x, t));
    dispatch(Blocks { xs, n_blocks, zero }) + tail
}

/// The ranges of blocks of 32 elements, out of the first `n_blocks`, not wholly inside one of the
/// sorted, disjoint element ranges `zero`.
pub(super) fn dense_blocks(
    n_blocks: usize,
    zero: &[std::ops::Range<usize>],
) -> impl Iterator<Item = std::ops::Range<usize>> {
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
