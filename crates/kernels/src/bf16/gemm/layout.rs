//! The packed layout's unit, a 64-byte line of 32 bf16 values, its block sizes, and the
//! f32 <-> bf16 conversions: what the packing and both kernels share.

/// bf16 values per line (and k per block).
pub(super) const KB: usize = 32;
/// Rows / columns per register block (2 x 2 AMX tiles of 16 x 16 f32).
pub(super) const MR: usize = 32;
pub(super) const NR: usize = 32;
/// Lines per packed (panel, k block): 32 rows of A, or two 16-line B tiles.
pub(super) const LINES: usize = 32;

/// One AMX tile row: 32 bf16 values, 64-byte aligned.
#[repr(C, align(64))]
#[derive(Clone, Copy, Debug)]
pub(super) struct Line(pub(super) [u16; KB]);

pub(super) const ZERO_LINE: Line = Line([0; KB]);

/// Where a kernel reads one 32-row A panel: line `r` (row `r`'s 32 k values) of k block `kb`
/// at `ptr + r * row + kb * kblock` bytes. A packed panel has `row` = 64 and `kblock` = 2048
/// (32 lines a block); bf16 rows already in memory (a convolution's padded input) are read
/// where they lie, with `row` their stride and `kblock` = 64.
#[derive(Clone, Copy)]
pub(super) struct APanel {
    pub(super) ptr: *const u8,
    pub(super) row: isize,
    pub(super) kblock: isize,
}

impl APanel {
    /// Panel `pi` of a packed lhs of `kblocks` k blocks.
    pub(super) fn packed(lines: &[Line], pi: usize, kblocks: usize) -> Self {
        Self {
            ptr: lines[pi * kblocks * LINES..].as_ptr() as *const u8,
            row: std::mem::size_of::<Line>() as isize,
            kblock: (LINES * std::mem::size_of::<Line>()) as isize,
        }
    }
}

/// The `vpermw` indices that interleave two rows of 16 bf16 (the lower and upper halves of one
/// `vcvtne2ps2bf16` result) into 16 pairs `(r0[c], r1[c])`: one VNNI line of a B operand.
pub(crate) const PAIR_INTERLEAVE: [u16; 32] = {
    let mut o = [0u16; 32];
    let mut i = 0;
    while i < 32 {
        o[i] = (i / 2 + (i % 2) * 16) as u16;
        i += 1;
    }
    o
};

/// f32 -> bf16 with round-to-nearest-even, as `vcvtne2ps2bf16` and PyTorch round (NaNs stay
/// quiet NaNs).
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    if x.is_nan() {
        ((b >> 16) as u16) | 0x40
    } else {
        rounded
    }
}

/// bf16 -> f32 (exact).
#[inline(always)]
pub fn from_bf16(x: u16) -> f32 {
    f32::from_bits((x as u32) << 16)
}
