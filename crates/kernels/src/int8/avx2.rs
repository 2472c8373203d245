//! The AVX2 register block: 4 rows x 16 columns of 32-bit sums in 8 registers. Per quad of k
//! values it loads the panel's two registers of weights once, broadcasts each row's quad,
//! and per register runs `vpmaddubsw` (32 u8 x s8 products summed in pairs to 16 bits),
//! `vpmaddwd` with ones (pairs of those to 32 bits) and `vpaddd`: 32 exact multiply-adds per
//! two multiplies, where an f32 FMA does 8 per one. On Zen 3 that is 1.3x the rate of
//! `vpmaddwd` on 16-bit values, whose `vpaddd` per 16 products left the multipliers idle.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::quantize::NR;

/// Rows of the block (one panel of [`NR`] columns).
pub(super) const ROWS: usize = 4;

/// `c[r, 0..16] (+)= sum over q < quads of a[r, 4q..4q + 4] . b[q]` for `r < 4`: `a` rows (u8,
/// 0..=127) are `lda` bytes apart, `b` holds `quads` groups of 64 i8 (see `quantize`'s layout),
/// `c` rows are `ldc` `i32`s apart; `accumulate` adds onto `c` instead of overwriting it.
///
/// # Safety
/// The CPU must have AVX2; `a` must hold 4 rows of `4 * quads` values, `b` `64 * quads`
/// values, and `c` 4 rows of 16. `a`'s values must be at most 127 and `b`'s at least -127, so
/// that no pair sum saturates.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn block_4x16(
    quads: usize,
    a: *const u8,
    lda: usize,
    b: *const i8,
    c: *mut i32,
    ldc: usize,
    accumulate: bool,
) {
    const _: () = assert!(NR == 16);
    let ones = _mm256_set1_epi16(1);
    // SAFETY: the caller's guarantees are `ymm_block_4x16`'s; the features are enabled here.
    unsafe {
        ymm_block_4x16(
            quads,
            a,
            lda,
            b,
            c,
            ldc,
            accumulate,
            |sums, quad, weights| {
                let pairs = _mm256_madd_epi16(_mm256_maddubs_epi16(quad, weights), ones);
                _mm256_add_epi32(sums, pairs)
            },
        )
    }
}

/// The frame of a 4 x 16 block in 8 ymm accumulators, shared by the AVX2 and AVX-VNNI blocks:
/// loads (or zeroes) the sums; per quad loads the panel's two weight registers, broadcasts
/// each row's quad and adds `dot(sums, quad, weights)` of each register; stores the sums.
/// Always inlined into a caller with the features enabled, so that its intrinsics compile
/// there.
///
/// # Safety
/// The CPU must have AVX2 and whatever `dot` uses; the operands as for [`block_4x16`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn ymm_block_4x16(
    quads: usize,
    a: *const u8,
    lda: usize,
    b: *const i8,
    c: *mut i32,
    ldc: usize,
    accumulate: bool,
    dot: impl Fn(__m256i, __m256i, __m256i) -> __m256i,
) {
    // SAFETY: the caller guarantees the features and that the pointers reach the block.
    unsafe {
        let mut acc = [[_mm256_setzero_si256(); 2]; ROWS];
        if accumulate {
            for (r, row) in acc.iter_mut().enumerate() {
                row[0] = _mm256_loadu_si256(c.add(r * ldc).cast());
                row[1] = _mm256_loadu_si256(c.add(r * ldc + 8).cast());
            }
        }
        for q in 0..quads {
            let b0 = _mm256_loadu_si256(b.add(q * 4 * NR).cast());
            let b1 = _mm256_loadu_si256(b.add(q * 4 * NR + 32).cast());
            for (r, row) in acc.iter_mut().enumerate() {
                let quad = _mm256_set1_epi32(a.add(r * lda + 4 * q).cast::<i32>().read_unaligned());
                row[0] = dot(row[0], quad, b0);
                row[1] = dot(row[1], quad, b1);
            }
        }
        for (r, row) in acc.iter().enumerate() {
            _mm256_storeu_si256(c.add(r * ldc).cast(), row[0]);
            _mm256_storeu_si256(c.add(r * ldc + 8).cast(), row[1]);
        }
    }
}
