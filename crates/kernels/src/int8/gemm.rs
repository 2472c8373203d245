//! The int8 product `dst = post(residual + bias + dequant(qa qw))`, split into parallel tasks
//! of [`TASK_ROWS`] x [`TASK_PANELS`] panels. A task sums k in chunks of [`CHUNK_QUADS`] quads
//! (its weight panels' chunk, 16 KiB, stays in L1 while its row blocks pass over it) into a
//! 32-bit tile of its own, then scales each row of the tile to f32 once, adds the bias and
//! residual, and hands the row to `post`, so the output is written once and never read.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::quantize::{quantize_rows, PackedI8, QuantizedRows, MAX_K, NR, ROW_PADDING};
use crate::cpu::SendPtr;
use crate::precision::Int8Kernel;

/// Rows per task (whole register blocks).
const TASK_ROWS: usize = 64;
/// Weight panels (of [`NR`] columns) per task.
const TASK_PANELS: usize = 8;
/// k quads per chunk: a panel's chunk is `CHUNK_QUADS * 64` bytes (16 KiB).
const CHUNK_QUADS: usize = 256;
const TILE: usize = TASK_ROWS * TASK_PANELS * NR;

pub use crate::cpu::RowPost;

thread_local! {
    /// Each thread's 32-bit tile, reused across tasks and calls.
    static TILE_SCRATCH: std::cell::Cell<Vec<i32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// `dst = post(residual + bias + x w^T)` with `x` (`m x w.k()`, f32, row-major) rounded to 8
/// bits per row and `w` the packed int8 weight; `residual` `m x n`, `bias` `n`, either
/// optional. Writes every element of `dst` (`m x n`) without reading it.
///
/// # Panics
/// If a buffer is smaller than its shape, `n` exceeds the weight's columns, or k exceeds
/// [`MAX_K`] (whose exact sums would overflow 32 bits).
#[allow(clippy::too_many_arguments)]
pub fn matmul_quantized(
    kernel: Int8Kernel,
    (m, n): (usize, usize),
    dst: &mut [MaybeUninit<f32>],
    (bias, residual): (Option<&[f32]>, Option<&[f32]>),
    post: Option<RowPost<'_>>,
    x: &[f32],
    w: &PackedI8,
    parallel: bool,
) {
    let k = w.k;
    assert!(
        dst.len() >= m * n
            && x.len() >= m * k
            && bias.is_none_or(|b| b.len() >= n)
            && residual.is_none_or(|r| r.len() >= m * n),
        "int8 matmul buffers smaller than their shapes"
    );
    assert!(n <= w.n, "weight has {} columns, {n} asked", w.n);
    assert!(k <= MAX_K, "int8 matmul: k = {k} above {MAX_K}");
    if m == 0 || n == 0 {
        return;
    }
    let qa = quantize_rows(x, m, k);
    let row_tasks = m.div_ceil(TASK_ROWS);
    let col_tasks = n.div_ceil(NR).div_ceil(TASK_PANELS);
    let out = Output {
        dst: SendPtr(dst.as_mut_ptr().cast::<f32>()),
        m,
        n,
        bias,
        residual,
        post,
    };
    let task = |t: usize| {
        let mut tile = TILE_SCRATCH.take();
        tile.resize(TILE, 0);
        // Column-major over tasks: the two cores work on one block of weight panels (kept in
        // L2) over successive row blocks, the quantised rows (2 MiB for DINOv3) staying in L3
        // across column blocks. Row-major, every row block streamed all the weights again:
        // 1.9x the time on DINOv3's MLP up projection (4.7 MiB of panels).
        let (rows, panels) = (t % row_tasks * TASK_ROWS, t / row_tasks * TASK_PANELS);
        sum_tile(kernel, &qa, w, (rows, panels), &mut tile);
        out.write_tile(&qa, w, (rows, panels), &tile);
        TILE_SCRATCH.set(tile);
    };
    if parallel {
        (0..row_tasks * col_tasks).into_par_iter().for_each(task);
    } else {
        (0..row_tasks * col_tasks).for_each(task);
    }
}

/// The task's exact sums: rows `row0..`, panels `panel0..` (as many as the shape has, up to a
/// task's), into `tile` (`TASK_ROWS x TASK_PANELS * NR`).
fn sum_tile(
    kernel: Int8Kernel,
    qa: &QuantizedRows,
    w: &PackedI8,
    (row0, panel0): (usize, usize),
    tile: &mut [i32],
) {
    let quads = w.k.div_ceil(4);
    if quads == 0 {
        tile.fill(0);
        return;
    }
    let (block_rows, block_panels) = block_shape(kernel);
    let _tiles = (kernel == Int8Kernel::AmxInt8).then(crate::amx::Tiles::configure);
    let rows = qa.scales.len();
    let blocks = (rows - row0).min(TASK_ROWS).div_ceil(block_rows);
    let panels = (w.n.div_ceil(NR) - panel0).min(TASK_PANELS);
    let ldc = TASK_PANELS * NR;
    for chunk0 in (0..quads).step_by(CHUNK_QUADS) {
        let chunk = CHUNK_QUADS.min(quads - chunk0);
        for p in (0..panels).step_by(block_panels) {
            let count = block_panels.min(panels - p);
            let b = w.panels_from(panel0 + p, count, chunk0);
            for blk in 0..blocks {
                let a = &qa.values[(row0 + blk * block_rows) * qa.kq + 4 * chunk0..];
                let c = &mut tile[blk * block_rows * ldc + p * NR..];
                debug_assert!(
                    a.len() >= (block_rows - 1) * qa.kq + 4 * chunk
                        && b.len() >= (count - 1) * w.panel_stride() + chunk * 4 * NR
                        && c.len() >= (block_rows - 1) * ldc + count * NR
                );
                let panels = Panels {
                    b: b.as_ptr(),
                    stride: w.panel_stride(),
                    count,
                };
                // SAFETY: the quantised rows are padded to whole blocks of ROW_PADDING rows (a
                // multiple of the block's) of `kq` values (at most 127), `b` holds `count`
                // panels' quads from `chunk0` (at least -127), and `c` reaches the block's rows
                // and columns of the tile (debug-asserted above); the kernel's features are
                // the ones `kernel` names, which the caller resolved against this CPU.
                unsafe {
                    block(
                        kernel,
                        chunk,
                        (a.as_ptr(), qa.kq),
                        panels,
                        (c.as_mut_ptr(), ldc),
                        chunk0 > 0,
                    )
                }
            }
        }
    }
}

/// Rows and weight panels of `kernel`'s register block. The rows divide [`ROW_PADDING`] and
/// [`TASK_ROWS`], the panels [`TASK_PANELS`].
pub(super) fn block_shape(kernel: Int8Kernel) -> (usize, usize) {
    let shape = match kernel {
        Int8Kernel::AmxInt8 => (super::amx::ROWS, super::amx::PANELS),
        Int8Kernel::Avx512Vnni => (super::vnni::AVX512_ROWS, super::vnni::AVX512_PANELS),
        Int8Kernel::AvxVnni => (super::vnni::AVX_ROWS, 1),
        Int8Kernel::Avx2 => (super::avx2::ROWS, 1),
    };
    debug_assert!(ROW_PADDING.is_multiple_of(shape.0) && TASK_ROWS.is_multiple_of(shape.0));
    debug_assert!(TASK_PANELS.is_multiple_of(shape.1));
    shape
}

/// The weight panels one block reads: `count` panels, `stride` values apart, from `b`.
#[derive(Clone, Copy)]
struct Panels {
    b: *const i8,
    stride: usize,
    count: usize,
}

/// One register block on `kernel`: `a`'s rows (the block's), `panels.count` panels (at most
/// the block's), over `quads` quads, into `c`.
///
/// # Safety
/// As for the kernel's block function (`amx::block`, with the tiles configured,
/// `avx2::block_4x16`, `vnni::block_avx512`, `vnni::block_avx`); `panels.count` is 1 for the
/// one-panel kernels.
unsafe fn block(
    kernel: Int8Kernel,
    quads: usize,
    (a, lda): (*const u8, usize),
    panels: Panels,
    (c, ldc): (*mut i32, usize),
    accumulate: bool,
) {
    #[cfg(target_arch = "x86_64")]
    {
        use super::{amx, avx2, vnni};
        let Panels { b, stride, count } = panels;
        match (kernel, count) {
            (Int8Kernel::AmxInt8, _) => {
                amx::block(quads, a, lda, b, stride, count, c, ldc, accumulate)
            }
            (Int8Kernel::Avx512Vnni, 2) => {
                vnni::block_avx512::<2>(quads, a, lda, b, stride, c, ldc, accumulate)
            }
            (Int8Kernel::Avx512Vnni, _) => {
                vnni::block_avx512::<1>(quads, a, lda, b, stride, c, ldc, accumulate)
            }
            (Int8Kernel::AvxVnni, _) => vnni::block_avx(quads, a, lda, b, c, ldc, accumulate),
            (Int8Kernel::Avx2, _) => avx2::block_4x16(quads, a, lda, b, c, ldc, accumulate),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (quads, a, lda, panels, c, ldc, accumulate);
        unreachable!("no int8 kernel off x86-64: {kernel:?}")
    }
}

/// Where and how the tiles are written.
struct Output<'a> {
    dst: SendPtr,
    m: usize,
    n: usize,
    bias: Option<&'a [f32]>,
    residual: Option<&'a [f32]>,
    post: Option<RowPost<'a>>,
}

impl Output<'_> {
    /// Scales the tile's sums back to f32 (`acc * (row scale * column scale)`), adds them onto
    /// the addends (`residual + bias`, the order of the other paths), applies the post-op, and
    /// writes the rows inside the output.
    fn write_tile(
        &self,
        qa: &QuantizedRows,
        w: &PackedI8,
        (row0, panel0): (usize, usize),
        tile: &[i32],
    ) {
        let ldc = TASK_PANELS * NR;
        let j0 = panel0 * NR;
        let cols = (self.n - j0).min(ldc);
        let scales = &w.scales[j0..j0 + cols];
        let col_sums = &w.sums[j0..j0 + cols];
        let bias = self.bias.map(|b| &b[j0..j0 + cols]);
        for r in 0..(self.m - row0).min(TASK_ROWS) {
            let i = row0 + r;
            let (sa, zero) = (qa.scales[i], qa.zeros[i]);
            let sums = &tile[r * ldc..][..cols];
            let residual = self.residual.map(|res| &res[i * self.n + j0..][..cols]);
            // SAFETY: row i, columns j0..j0 + cols lie inside the m x n output, and this task
            // is the only writer of this tile's rows and columns.
            let out = unsafe {
                std::slice::from_raw_parts_mut(
                    self.dst
                        .get()
                        .add(i * self.n + j0)
                        .cast::<MaybeUninit<f32>>(),
                    cols,
                )
            };
            scale_onto(out, (sums, zero, col_sums), (sa, scales), residual, bias);
            // SAFETY: every element of `out` was written just above.
            let out = unsafe { &mut *(out as *mut [MaybeUninit<f32>] as *mut [f32]) };
            if let Some(post) = self.post {
                post(i, j0, out);
            }
        }
    }
}

/// `out = (sums - zero * column sums) * (row_scale * column scales) + (residual + bias)`: the
/// exact product of `q - zero` and the weights, scaled. One loop per case of the addends so
/// that each vectorises (a branch per element kept the loop scalar).
fn scale_onto(
    out: &mut [MaybeUninit<f32>],
    (sums, zero, col_sums): (&[i32], i32, &[i32]),
    (row_scale, scales): (f32, &[f32]),
    residual: Option<&[f32]>,
    bias: Option<&[f32]>,
) {
    crate::simd::with_best_simd!({
        // Zipped iterators, not indexing in a closure: the closure's bounds checks and
        // captured slices kept the loop scalar (14 % of a DINOv3 forward).
        let products = sums
            .iter()
            .zip(col_sums)
            .zip(scales)
            .map(|((&s, &cs), &sc)| (s - zero * cs) as f32 * (row_scale * sc));
        match (residual, bias) {
            (Some(r), Some(b)) => {
                for (((o, p), r), b) in out.iter_mut().zip(products).zip(r).zip(b) {
                    o.write(p + (r + b));
                }
            }
            (Some(r), None) => {
                for ((o, p), r) in out.iter_mut().zip(products).zip(r) {
                    o.write(p + r);
                }
            }
            (None, Some(b)) => {
                for ((o, p), b) in out.iter_mut().zip(products).zip(b) {
                    o.write(p + b);
                }
            }
            (None, None) => {
                for (o, p) in out.iter_mut().zip(products) {
                    o.write(p);
                }
            }
        }
    })
}
