//! The AMX-INT8 register block: `tdpbusd` multiplies a 16 x 64 tile of u8 activations by a
//! 64 x 16 tile of s8 weights (16 rows of 16 columns' quads, the rows of a weight panel as
//! `quantize` lays them out) and adds the exact sums onto a 16 x 16 tile of `i32`. Four of
//! them make a 32 x 32 block per 16 quads: tiles 0-3 the 2 x 2 accumulators, 4-5 the two A
//! tiles, 6-7 the two panels' B tiles ([`crate::amx::Tiles`]).
//!
//! A chunk's last `quads % 16` quads, which do not fill a tile, and single-panel blocks run
//! on the AVX512-VNNI block onto the same sums: every kernel computes the same exact
//! integers, so the split leaves the bits as they are.

use super::quantize::NR;
use super::vnni;

/// Rows and panels of the block.
pub(super) const ROWS: usize = 32;
pub(super) const PANELS: usize = 2;
/// k quads per tile (64 bytes of a row).
const TILE_QUADS: usize = 16;

/// `c[r, 16 p + j] (+)= sum over q < quads of a[r, 4q..4q + 4] . b_p[q, j]` for `r < 32`,
/// `p < panels` (1 or 2), `j < 16`, as [`vnni::block_avx512`] with 32 rows.
///
/// # Safety
/// The CPU must have AMX-INT8 and AVX512-VNNI, with a live [`crate::amx::Tiles`] on this
/// thread; `a` must hold 32 rows of `4 * quads` values `lda` bytes apart, each panel `64 *
/// quads` values, and `c` 32 rows of `16 * panels` `i32` `ldc` apart.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn block(
    quads: usize,
    a: *const u8,
    lda: usize,
    b: *const i8,
    panel_stride: usize,
    panels: usize,
    c: *mut i32,
    ldc: usize,
    accumulate: bool,
) {
    let tiles = if panels == PANELS {
        quads / TILE_QUADS
    } else {
        0
    };
    if tiles > 0 {
        tile_block(tiles, a, lda, b, panel_stride, c, ldc, accumulate);
    }
    let done = tiles * TILE_QUADS;
    if done == quads {
        return;
    }
    // The rest on the VNNI block, 8 rows at a time, onto what the tiles summed.
    let (a, b) = (a.add(4 * done), b.add(4 * NR * done));
    let accumulate = accumulate || done > 0;
    for r in (0..ROWS).step_by(vnni::AVX512_ROWS) {
        let (a, c) = (a.add(r * lda), c.add(r * ldc));
        if panels == PANELS {
            vnni::block_avx512::<2>(quads - done, a, lda, b, panel_stride, c, ldc, accumulate);
        } else {
            vnni::block_avx512::<1>(quads - done, a, lda, b, panel_stride, c, ldc, accumulate);
        }
    }
}

/// The 32 x 32 block over `tiles` whole tiles of k (16 quads each) on the AMX unit.
///
/// # Safety
/// As for [`block`], with `tiles * 16 <= quads`.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_block(
    tiles: usize,
    a: *const u8,
    lda: usize,
    b: *const i8,
    panel_stride: usize,
    c: *mut i32,
    ldc: usize,
    accumulate: bool,
) {
    let ldc_bytes = ldc * 4;
    let lower = c.add(16 * ldc);
    crate::amx::start_accumulators(c as *const u8, ldc_bytes as isize, accumulate);
    // Per tile of k: the A tiles are rows 0..16 and 16..32, 64 bytes (16 quads) of each; a
    // panel's 16 quads are 16 consecutive 64-byte rows, so its B tile has a 64-byte stride.
    std::arch::asm!(
        "2:",
        "tileloadd tmm4, [{a0} + {ar}*1]",
        "tileloadd tmm5, [{a1} + {ar}*1]",
        "tileloadd tmm6, [{b0} + {s}*1]",
        "tileloadd tmm7, [{b1} + {s}*1]",
        "tdpbusd tmm0, tmm4, tmm6",
        "tdpbusd tmm1, tmm4, tmm7",
        "tdpbusd tmm2, tmm5, tmm6",
        "tdpbusd tmm3, tmm5, tmm7",
        "add {a0}, 64",
        "add {a1}, 64",
        "add {b0}, 1024",
        "add {b1}, 1024",
        "dec {n}",
        "jnz 2b",
        "tilestored [{c} + {cs}*1], tmm0",
        "tilestored [{c} + {cs}*1 + 64], tmm1",
        "tilestored [{l} + {cs}*1], tmm2",
        "tilestored [{l} + {cs}*1 + 64], tmm3",
        a0 = inout(reg) a => _,
        a1 = inout(reg) a.add(16 * lda) => _,
        ar = in(reg) lda,
        b0 = inout(reg) b => _,
        b1 = inout(reg) b.add(panel_stride) => _,
        s = in(reg) 64usize,
        n = inout(reg) tiles => _,
        c = in(reg) c,
        l = in(reg) lower,
        cs = in(reg) ldc_bytes,
        options(nostack),
    );
}
