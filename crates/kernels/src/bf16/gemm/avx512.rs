//! The AVX512-BF16 kernel on the packed B panels: each B line is one `vdpbf16ps` operand
//! (16 columns x one k pair), each A pair is broadcast; 8 rows x 32 columns per pass.

use super::layout::{APanel, Line};

/// Where a block's results go once its last k chunk is done, and what they are added onto.
/// The product is always summed from zero and added last: accumulating onto what dst already
/// holds (a bias, the earlier kernel rows of a convolution) tripled the DC-AE decoder's error
/// against autocast's on this CPU's `vdpbf16ps` (`bf16_accuracy`).
#[derive(Clone, Copy)]
pub struct Sink {
    /// The block's top-left element; rows `stride` elements apart.
    pub d: *mut f32,
    pub stride: isize,
    /// `d = d + AB` (else `d = addend + AB`).
    pub read_dst: bool,
    /// Added per column (32 values from the block's first column), or null.
    pub bias: *const f32,
    /// Added per element, at the same offsets as `d`, or null.
    pub residual: *const f32,
}

/// `c = A B` for one 32-row A panel and one 32-column B panel over `kblocks` k blocks.
pub fn block(a: APanel, b: *const Line, kblocks: usize, c: &mut [f32; 1024]) {
    let c = c.as_mut_ptr();
    let sink = Sink {
        d: c,
        stride: 32,
        read_dst: false,
        bias: std::ptr::null(),
        residual: std::ptr::null(),
    };
    // SAFETY: `Kernel::Avx512Bf16` is only handed out when the CPU has AVX512F and
    // AVX512-BF16; the pointers cover the panels (see `amx::block`); c is 32 rows of 32,
    // also the partial sums' scratch (each pass reads its own rows before writing them).
    unsafe { block_to(a, b, kblocks, c, sink) }
}

/// `A B` for a whole 32 x 32 block, written to `sink`; `scratch` (32 x 32 f32) holds the
/// partial sums between k chunks.
///
/// # Safety
/// The CPU has AVX512F and AVX512-BF16; the panels are as for [`block`]; `sink.d` (and
/// `sink.residual`, when not null) point at 32 rows of 32 f32 `stride` apart, writable for
/// `d`; `sink.bias`, when not null, at 32 f32.
#[target_feature(enable = "avx512f,avx512bf16")]
pub unsafe fn block_to(a: APanel, b: *const Line, kblocks: usize, scratch: *mut f32, sink: Sink) {
    // k in chunks of `K_CHUNK` blocks, each chunk's B lines (16 KiB) read by all four passes
    // while they are in L1: a pass over the whole of a long k (3072 in DINOv3's MLP) evicted
    // them before the next pass, and the kernel ran at half the speed it has on short k.
    let partial = scratch;
    for k0 in (0..kblocks).step_by(K_CHUNK) {
        let end = (k0 + K_CHUNK).min(kblocks);
        for g in 0..4 {
            let rows = partial.add(g * 8 * 32);
            let acc = pass(a, b, k0..end, g, (k0 > 0).then_some(rows as *const f32));
            if end < kblocks {
                store(&acc, rows, 32);
            } else {
                finish(&acc, sink, g * 8);
            }
        }
    }
}

/// k blocks per chunk of [`block_to`]: 8 x 2 KiB of B lines.
const K_CHUNK: usize = 8;

type Acc = [[std::arch::x86_64::__m512; 2]; 8];

/// Rows `8 g .. 8 g + 8` of the block over the k blocks `kbs`, from zero or from the partial
/// sums at `init` (rows 32 apart).
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn pass(
    a: APanel,
    b: *const Line,
    kbs: std::ops::Range<usize>,
    g: usize,
    init: Option<*const f32>,
) -> Acc {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 2]; 8];
    if let Some(rows) = init {
        for (r, acc) in acc.iter_mut().enumerate() {
            let row = rows.add(r * 32);
            *acc = [_mm512_loadu_ps(row), _mm512_loadu_ps(row.add(16))];
        }
    }
    for kb in kbs {
        let ap = a
            .ptr
            .offset(kb as isize * a.kblock + (g * 8) as isize * a.row);
        // One pointer per row, each stepped on its own: addressing row r as `ap + r * row`
        // made one serial chain of seven adds per k pair, as long as its 16 products.
        let rows: [*const i32; 8] =
            std::array::from_fn(|r| ap.offset(r as isize * a.row) as *const i32);
        let bp = b.add(kb * 32) as *const __m512i;
        for kq in 0..4 {
            for kp in 4 * kq..4 * kq + 4 {
                let b0: __m512bh = std::mem::transmute(_mm512_load_si512(bp.add(kp)));
                let b1: __m512bh = std::mem::transmute(_mm512_load_si512(bp.add(16 + kp)));
                for (acc, row) in acc.iter_mut().zip(rows) {
                    let pair = row.add(kp).read_unaligned();
                    let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                    acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                    acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
                }
            }
        }
    }
    acc
}

#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn store(acc: &Acc, rows: *mut f32, stride: isize) {
    use std::arch::x86_64::*;
    for (r, acc) in acc.iter().enumerate() {
        let row = rows.offset(r as isize * stride);
        _mm512_storeu_ps(row, acc[0]);
        _mm512_storeu_ps(row.add(16), acc[1]);
    }
}

/// Rows `r0 .. r0 + 8` of the finished block into the sink, each element `addend + AB` with
/// `addend` = dst, or residual + bias (either one alone, or nothing), summed in that order as
/// the scalar epilogue does.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn finish(acc: &Acc, sink: Sink, r0: usize) {
    use std::arch::x86_64::*;
    let at = |r: usize| (r0 + r) as isize * sink.stride;
    if sink.read_dst {
        for (r, acc) in acc.iter().enumerate() {
            let d = sink.d.offset(at(r));
            _mm512_storeu_ps(d, _mm512_add_ps(_mm512_loadu_ps(d), acc[0]));
            _mm512_storeu_ps(d.add(16), _mm512_add_ps(_mm512_loadu_ps(d.add(16)), acc[1]));
        }
    } else {
        finish_sum(acc, sink, r0);
    }
}

/// [`finish`] when dst is not read: `addend + AB`.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn finish_sum(acc: &Acc, sink: Sink, r0: usize) {
    use std::arch::x86_64::*;
    let at = |r: usize| (r0 + r) as isize * sink.stride;
    let bias = (!sink.bias.is_null()).then(|| {
        [
            _mm512_loadu_ps(sink.bias),
            _mm512_loadu_ps(sink.bias.add(16)),
        ]
    });
    for (r, acc) in acc.iter().enumerate() {
        let addend = match (sink.residual.is_null(), bias) {
            (true, None) => None,
            (true, Some(b)) => Some(b),
            (false, b) => {
                let res = sink.residual.offset(at(r));
                let res = [_mm512_loadu_ps(res), _mm512_loadu_ps(res.add(16))];
                Some(match b {
                    Some(b) => [_mm512_add_ps(res[0], b[0]), _mm512_add_ps(res[1], b[1])],
                    None => res,
                })
            }
        };
        let v = match addend {
            Some(e) => [_mm512_add_ps(e[0], acc[0]), _mm512_add_ps(e[1], acc[1])],
            None => *acc,
        };
        let d = sink.d.offset(at(r));
        _mm512_storeu_ps(d, v[0]);
        _mm512_storeu_ps(d.add(16), v[1]);
    }
}
