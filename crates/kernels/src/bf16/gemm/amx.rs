//! The AMX kernel: tiles 0-3 accumulate the 2 x 2 blocks of 16 x 16 f32, tiles 4-5 hold the
//! two A tiles and 6-7 the two B tiles of one k block (configured by [`crate::amx::Tiles`]).

use super::layout::{APanel, Line};

/// `d (+)= A B` straight in the destination: a whole 32 x 32 f32 block at `d` with rows
/// `stride` bytes apart, loaded first when `accumulate`. Requirements as for [`block`].
///
/// # Safety
/// `d` must point at 32 rows of 32 writable f32, `stride` bytes apart.
#[inline]
pub unsafe fn block_in_place(
    a: APanel,
    b: *const Line,
    kblocks: usize,
    d: *mut f32,
    stride: isize,
    accumulate: bool,
) {
    debug_assert!(kblocks >= 1);
    let lower = d.offset(16 * stride / 4);
    crate::amx::start_accumulators(d as *const u8, stride, accumulate);
    // The two A tiles: rows 0..16 and 16..32 of the panel, each `a.row` bytes apart.
    std::arch::asm!(
        "2:",
        "tileloadd tmm4, [{a0} + {ar}*1]",
        "tileloadd tmm5, [{a1} + {ar}*1]",
        "tileloadd tmm6, [{b} + {s}*1]",
        "tileloadd tmm7, [{b} + {s}*1 + 1024]",
        "tdpbf16ps tmm0, tmm4, tmm6",
        "tdpbf16ps tmm1, tmm4, tmm7",
        "tdpbf16ps tmm2, tmm5, tmm6",
        "tdpbf16ps tmm3, tmm5, tmm7",
        "add {a0}, {ak}",
        "add {a1}, {ak}",
        "add {b}, 2048",
        "dec {kb}",
        "jnz 2b",
        "tilestored [{d} + {ds}*1], tmm0",
        "tilestored [{d} + {ds}*1 + 64], tmm1",
        "tilestored [{l} + {ds}*1], tmm2",
        "tilestored [{l} + {ds}*1 + 64], tmm3",
        a0 = inout(reg) a.ptr => _,
        a1 = inout(reg) a.ptr.offset(16 * a.row) => _,
        ar = in(reg) a.row,
        ak = in(reg) a.kblock,
        b = inout(reg) b => _,
        kb = inout(reg) kblocks => _,
        s = in(reg) 64usize,
        d = in(reg) d,
        l = in(reg) lower,
        ds = in(reg) stride,
        options(nostack),
    );
}

/// `c = A B` for one 32-row A panel and one 32-column B panel over `kblocks` k blocks.
/// Requires a live [`crate::amx::Tiles`] on this thread and `kblocks >= 1`.
#[inline]
pub fn block(a: APanel, b: *const Line, kblocks: usize, c: &mut [f32; 1024]) {
    // SAFETY: c is one 32 x 32 f32 block with 128-byte rows; the panels and the tiles are
    // as `block_in_place` needs them (caller).
    unsafe { block_in_place(a, b, kblocks, c.as_mut_ptr(), 128, false) }
}
