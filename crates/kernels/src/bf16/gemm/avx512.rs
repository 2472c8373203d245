//! The AVX512-BF16 kernel on the packed B panels: each B line is one `vdpbf16ps` operand
//! (16 columns x one k pair), each A pair is broadcast; 8 rows x 32 columns per pass.

use super::layout::{APanel, Line};

/// `c = A B` for one 32-row A panel and one 32-column B panel over `kblocks` k blocks.
pub fn block(a: APanel, b: *const Line, kblocks: usize, c: &mut [f32; 1024]) {
    // SAFETY: `Kernel::Avx512Bf16` is only handed out when the CPU has AVX512F and
    // AVX512-BF16; the pointers cover the panels (see `amx::block`); c is 32 rows of 32.
    unsafe { block_in_place(a, b, kblocks, c.as_mut_ptr(), 32, false) }
}

/// `d (+)= A B` for a whole 32 x 32 f32 block at `d` with rows `stride` elements apart,
/// loaded into the accumulators first when `accumulate`. [`block`] runs it on a scratch block
/// from zero; the product then adds that onto its destination.
///
/// # Safety
/// The CPU has AVX512F and AVX512-BF16; the panels are as for [`block`]; `d` points at 32
/// rows of 32 writable f32, `stride` apart.
#[target_feature(enable = "avx512f,avx512bf16")]
pub unsafe fn block_in_place(
    a: APanel,
    b: *const Line,
    kblocks: usize,
    d: *mut f32,
    stride: isize,
    accumulate: bool,
) {
    // k in chunks of `K_CHUNK` blocks, each chunk's B lines (16 KiB) read by all four passes
    // while they are in L1: a pass over the whole of a long k (3072 in DINOv3's MLP) evicted
    // them before the next pass, and the kernel ran at half the speed it has on short k.
    for k0 in (0..kblocks).step_by(K_CHUNK) {
        let chunk = k0..(k0 + K_CHUNK).min(kblocks);
        let load = accumulate || k0 > 0;
        for g in 0..4 {
            pass(
                a,
                b,
                chunk.clone(),
                d.offset((g * 8) as isize * stride),
                stride,
                g,
                load,
            );
        }
    }
}

/// k blocks per chunk of [`block_in_place`]: 8 x 2 KiB of B lines.
const K_CHUNK: usize = 8;

/// Rows `8 g .. 8 g + 8` of the block over the k blocks `kbs`, at `rows` (onto what is there
/// when `load`).
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn pass(
    a: APanel,
    b: *const Line,
    kbs: std::ops::Range<usize>,
    rows: *mut f32,
    stride: isize,
    g: usize,
    load: bool,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 2]; 8];
    if load {
        for (r, acc) in acc.iter_mut().enumerate() {
            let row = rows.offset(r as isize * stride);
            *acc = [_mm512_loadu_ps(row), _mm512_loadu_ps(row.add(16))];
        }
    }
    for kb in kbs {
        let ap = a
            .ptr
            .offset(kb as isize * a.kblock + (g * 8) as isize * a.row);
        let bp = b.add(kb * 32) as *const __m512i;
        for kp in 0..16 {
            let b0: __m512bh = std::mem::transmute(_mm512_load_si512(bp.add(kp)));
            let b1: __m512bh = std::mem::transmute(_mm512_load_si512(bp.add(16 + kp)));
            for (r, acc) in acc.iter_mut().enumerate() {
                let pair = (ap.offset(r as isize * a.row) as *const i32).add(kp);
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair.read_unaligned()));
                acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        let row = rows.offset(r as isize * stride);
        _mm512_storeu_ps(row, acc[0]);
        _mm512_storeu_ps(row.add(16), acc[1]);
    }
}
