//! The VNNI register blocks: `vpdpbusd` multiplies 4 u8 x s8 pairs per 32-bit lane and adds
//! their sum onto the lane in one instruction, where AVX2 needs three (`vpmaddubsw`,
//! `vpmaddwd`, `vpaddd`). The sums are the same exact integers as AVX2's: the four products
//! are summed in 32 bits (no 16-bit pair sum to saturate), and the inputs keep AVX2's ranges
//! so that every kernel gives the same bits.
//!
//! * AVX512-VNNI: 8 rows x 32 columns (two panels) in 16 zmm accumulators, enough independent
//!   sums to cover the instruction's latency at two per cycle.
//! * AVX-VNNI (the VEX form, on CPUs without AVX-512 too): 4 rows x 16 columns in 8 ymm
//!   accumulators, which with the two weight registers and a broadcast fits AVX2's 16 registers.
//!
//! The weight layout is `quantize`'s: a panel quad is 64 bytes whose 32-bit lane `l` holds
//! column `l`'s four values, one zmm (or two ymm) in column order.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::quantize::NR;

/// Rows and panels of the AVX512-VNNI block.
pub(super) const AVX512_ROWS: usize = 8;
pub(super) const AVX512_PANELS: usize = 2;
/// Rows of the AVX-VNNI block (one panel).
pub(super) const AVX_ROWS: usize = 4;

/// `c[r, 16 p + j] (+)= sum over q < quads of a[r, 4q..4q + 4] . b_p[q, j]` for `r < 8`,
/// `p < PANELS` (1 or 2), `j < 16`: `a` rows (u8) are `lda` bytes apart, panel `p`'s quads
/// start at `b + p * panel_stride`, `c` rows are `ldc` `i32`s apart; `accumulate` adds onto
/// `c` instead of overwriting it.
///
/// # Safety
/// The CPU must have AVX512F and AVX512-VNNI; `a` must hold 8 rows of `4 * quads` values,
/// each panel `64 * quads` values, and `c` 8 rows of `16 * PANELS`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn block_avx512<const PANELS: usize>(
    quads: usize,
    a: *const u8,
    lda: usize,
    b: *const i8,
    panel_stride: usize,
    c: *mut i32,
    ldc: usize,
    accumulate: bool,
) {
    const _: () = assert!(NR == 16);
    let mut acc = [[_mm512_setzero_si512(); PANELS]; AVX512_ROWS];
    if accumulate {
        for (r, row) in acc.iter_mut().enumerate() {
            for (p, v) in row.iter_mut().enumerate() {
                *v = _mm512_loadu_si512(c.add(r * ldc + p * NR).cast());
            }
        }
    }
    // One pointer per row, each stepped on its own: one base plus `r * lda` per row made a
    // serial chain of address adds as long as the quad's products.
    let mut rows = [a; AVX512_ROWS];
    for (r, p) in rows.iter_mut().enumerate() {
        *p = a.add(r * lda);
    }
    let mut bq = b;
    for _ in 0..quads {
        let mut wv = [_mm512_setzero_si512(); PANELS];
        for (p, v) in wv.iter_mut().enumerate() {
            *v = _mm512_loadu_si512(bq.add(p * panel_stride).cast());
        }
        for (row, ptr) in acc.iter_mut().zip(rows.iter_mut()) {
            let av = _mm512_set1_epi32(ptr.cast::<i32>().read_unaligned());
            for (v, w) in row.iter_mut().zip(&wv) {
                *v = _mm512_dpbusd_epi32(*v, av, *w);
            }
            *ptr = ptr.add(4);
        }
        bq = bq.add(4 * NR);
    }
    for (r, row) in acc.iter().enumerate() {
        for (p, v) in row.iter().enumerate() {
            _mm512_storeu_si512(c.add(r * ldc + p * NR).cast(), *v);
        }
    }
}

/// As [`block_avx512`] for 4 rows of one panel, on AVX-VNNI's 256-bit registers.
///
/// # Safety
/// The CPU must have AVX2 and AVX-VNNI; `a` must hold 4 rows of `4 * quads` values, `b`
/// `64 * quads` values, and `c` 4 rows of 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avxvnni")]
pub(super) unsafe fn block_avx(
    quads: usize,
    a: *const u8,
    lda: usize,
    b: *const i8,
    c: *mut i32,
    ldc: usize,
    accumulate: bool,
) {
    const _: () = assert!(AVX_ROWS == super::avx2::ROWS);
    // SAFETY: the caller's guarantees are `ymm_block_4x16`'s; the features are enabled here.
    unsafe {
        super::avx2::ymm_block_4x16(quads, a, lda, b, c, ldc, accumulate, |sums, quad, w| {
            _mm256_dpbusd_avx_epi32(sums, quad, w)
        })
    }
}
