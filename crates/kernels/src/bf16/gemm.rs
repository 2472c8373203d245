//! The bf16 GEMM: `dst = alpha * dst + beta * lhs * rhs` with both inputs rounded to bf16 and
//! f32 accumulation.
//!
//! Both kernels read one packed layout, built in 64-byte lines (one AMX tile row):
//!
//! * lhs (activations, packed per call): panels of 32 rows; for each block of 32 k, 32 lines,
//!   line `r` = row `r`'s 32 k values. Lines 0..16 and 16..32 are the two 16 x 32 A tiles.
//! * rhs ([`PackedB`], weights packed once): panels of 32 columns; for each block of 32 k, two
//!   VNNI tiles of 16 lines, line `kp` = `(B[2kp, n], B[2kp + 1, n])` for 16 columns `n`, the
//!   layout `tdpbf16ps` expects for its B operand (and one `vdpbf16ps` operand per line).
//!
//! Ragged edges are zero-padded in the packed copies, so the kernels only ever see whole
//! 32 x 32 x 32 blocks. Whole blocks of a product with no scaling go straight to dst, the
//! bias or residual added on the way (AVX512-BF16) or accumulated in dst itself (AMX); edge
//! blocks and scaled products are written back through a 32 x 32 f32 scratch block.
//!
//! Submodules: `layout` (the line and block sizes, bf16 conversion), `pack` (both sides into
//! that layout), `amx` and `avx512` (the two block kernels). This file drives them: it splits
//! the product into parallel tasks and writes each block's results back.

mod amx;
mod avx512;
mod layout;
mod pack;
#[cfg(test)]
mod tests;

use rayon::prelude::*;

use self::layout::{APanel, Line, KB, LINES, MR, NR};

/// The kernels' block width in k and in output columns: a product whose k or n it does not
/// divide is padded to whole blocks.
pub(crate) const BLOCK_WIDTH: usize = KB;
const _: () = assert!(KB == NR);
use self::pack::{pack_a_into, pack_b_into};
use crate::precision::{Compute, Kernel};
use crate::simd::with_best_simd;

pub(crate) use self::layout::PAIR_INTERLEAVE;
pub use self::layout::{from_bf16, to_bf16};
pub use self::pack::{round_into, round_into_uninit, PackedB};

/// Register blocks per parallel task: up to 4 x 8 blocks = 128 rows x 256 columns. A task
/// sweeps its B panels one by one, each over all its A panels, so those A panels and one B
/// panel must stay in L2 together ([`task_rows`]).
const TASK_M: usize = 4;
const TASK_N: usize = 8;

/// L2 bytes a task's panels may take: well under the 1 MiB per core of the CPUs this runs on
/// (the packing buffers and the output rows need the rest).
const TASK_L2_BYTES: usize = 640 * 1024;

/// Register blocks of rows per task for `kblocks` k blocks: as many A panels as fit in
/// [`TASK_L2_BYTES`] beside one B panel (a panel is 2 KiB per k block), at most [`TASK_M`].
/// DINOv3's MLP down projection (k = 3072, 192 KiB panels) ran at 0.8x the speed of its up
/// projection with 4: the four A panels and the B panel overflowed L2.
fn task_rows(kblocks: usize) -> usize {
    let panel = kblocks * LINES * std::mem::size_of::<Line>();
    (TASK_L2_BYTES / panel.max(1))
        .saturating_sub(1)
        .clamp(1, TASK_M)
}

/// The register blocks per task, `(rows, columns)`: at most [`task_rows`] x [`TASK_N`], the
/// tasks of each dimension evened out, and at least two per thread where the grid allows. A
/// trajectory-DiT projection (11 x 11 blocks) made tasks of 8 and 3 column blocks, and one
/// thread waited while the other finished the large ones.
fn task_grid(mblocks: usize, nblocks: usize, kblocks: usize, threads: usize) -> (usize, usize) {
    let mut row_tasks = mblocks.div_ceil(task_rows(kblocks));
    let col_tasks = nblocks.div_ceil(TASK_N);
    while row_tasks * col_tasks < 2 * threads && row_tasks < mblocks {
        row_tasks += 1;
    }
    (mblocks.div_ceil(row_tasks), nblocks.div_ceil(col_tasks))
}

/// A GEMM's operand or result: a strided f32 matrix, element `(i, j)` at
/// `ptr + i * rs + j * cs` (strides in elements).
#[derive(Clone, Copy, Debug)]
pub struct StridedMatrix<P> {
    /// Where element `(0, 0)` is.
    pub ptr: P,
    /// The column stride, from element `(i, j)` to `(i, j + 1)`.
    pub cs: isize,
    /// The row stride, from element `(i, j)` to `(i + 1, j)`.
    pub rs: isize,
}

impl<P> StridedMatrix<P> {
    /// The matrix at `ptr` with column stride `cs` and row stride `rs` (`gemm::gemm`'s order).
    pub fn new(ptr: P, cs: isize, rs: isize) -> Self {
        Self { ptr, cs, rs }
    }
}

#[derive(Clone, Copy)]
struct SendMut(*mut f32);
// SAFETY: tasks write disjoint blocks of the output.
unsafe impl Send for SendMut {}
unsafe impl Sync for SendMut {}
impl SendMut {
    fn get(self) -> *mut f32 {
        self.0
    }
}

thread_local! {
    /// Packing buffers reused across calls on this thread (taken, not borrowed: a rayon
    /// worker may run another GEMM while it waits inside this one).
    static SCRATCH_A: std::cell::Cell<Vec<Line>> = const { std::cell::Cell::new(Vec::new()) };
    static SCRATCH_B: std::cell::Cell<Vec<Line>> = const { std::cell::Cell::new(Vec::new()) };
}

/// `gemm::gemm` (minus the conjugation flags) with [`StridedMatrix`] operands:
/// `dst = alpha * dst + beta * lhs * rhs` (`dst` only read when `read_dst`), with `lhs`
/// `m x k`, `rhs` `k x n`. f32 runs `gemm::gemm` unchanged; bf16 packs both sides (rhs per
/// call; use [`matmul_packed`] for weights); int8, which quantises only linear layers, runs
/// its unquantised path.
///
/// # Safety
/// The pointers and strides must describe valid matrices; `dst` must not alias the inputs.
#[allow(clippy::too_many_arguments)]
pub unsafe fn matmul(
    compute: Compute,
    m: usize,
    n: usize,
    k: usize,
    dst: StridedMatrix<*mut f32>,
    read_dst: bool,
    lhs: StridedMatrix<*const f32>,
    rhs: StridedMatrix<*const f32>,
    alpha: f32,
    beta: f32,
    parallelism: gemm::Parallelism,
) {
    // int8 quantises linear layers only: the products of attention and the like run on its
    // unquantised path (f32, or its companion bf16 kernel).
    match compute.unquantized() {
        Compute::Bf16(kernel) => {
            let mut b = SCRATCH_B.take();
            pack_b_into(&mut b, k, n, rhs.ptr, rhs.rs, rhs.cs);
            let packed = PackedB { lines: b, k, n };
            let parallel = !matches!(parallelism, gemm::Parallelism::None);
            matmul_packed(
                kernel, m, n, dst, read_dst, lhs, &packed, alpha, beta, parallel,
            );
            SCRATCH_B.set(packed.lines);
        }
        Compute::F32 | Compute::Int8 { .. } => gemm::gemm(
            m,
            n,
            k,
            dst.ptr,
            dst.cs,
            dst.rs,
            read_dst,
            lhs.ptr,
            lhs.cs,
            lhs.rs,
            rhs.ptr,
            rhs.cs,
            rhs.rs,
            alpha,
            beta,
            false,
            false,
            false,
            parallelism,
        ),
    }
}

/// [`matmul`] with a pre-packed rhs (`k = rhs.k()`, which must have at least `n` columns).
///
/// # Safety
/// As for [`matmul`].
#[allow(clippy::too_many_arguments)]
pub unsafe fn matmul_packed(
    kernel: Kernel,
    m: usize,
    n: usize,
    dst: StridedMatrix<*mut f32>,
    read_dst: bool,
    lhs: StridedMatrix<*const f32>,
    rhs: &PackedB,
    alpha: f32,
    beta: f32,
    parallel: bool,
) {
    assert!(n <= rhs.n, "rhs has {} columns, {n} asked", rhs.n);
    if m == 0 || n == 0 {
        return;
    }
    // Without a prior dst, `beta` scales the packed lhs instead of the results, so whole
    // blocks can still go straight from the tiles to dst (attention's `q k^T / sqrt(d)`).
    let (a_scale, beta) = if read_dst { (1.0, beta) } else { (beta, 1.0) };
    let out = Out {
        dst: SendMut(dst.ptr),
        rs: dst.rs,
        cs: dst.cs,
        read_dst,
        alpha,
        beta,
        addend: Addend::NONE,
        post: None,
    };
    packed_product(kernel, (m, n), &out, lhs, a_scale, rhs, parallel);
}

/// The lhs of [`matmul_packed_sum`], row-major `m x rhs.k()`: f32 rows, packed to bf16 for
/// the call, or rows already in bf16 (an earlier product's [`RowPost`] wrote them), read
/// where they lie. The bf16 rows need `k` a multiple of 32 and whole panels of 32 rows
/// (`m` rounded up; the padding rows' results are discarded).
#[derive(Clone, Copy)]
pub enum RowsIn<'a> {
    F32(&'a [f32]),
    Bf16(&'a [u16]),
}

/// `dst = post((residual + bias) + lhs rhs)` on row-major buffers (`lhs` `m x rhs.k()`,
/// `residual` and `dst` `m x n`, `bias` `n`; either addend and `post` optional), writing every
/// element of `dst` without reading it: a linear layer's output needs no pass that fills it
/// with its bias or residual first, no pass that adds them after, and none for its activation.
#[allow(clippy::too_many_arguments)]
pub fn matmul_packed_sum(
    kernel: Kernel,
    (m, n): (usize, usize),
    dst: &mut [std::mem::MaybeUninit<f32>],
    (bias, residual): (Option<&[f32]>, Option<&[f32]>),
    post: Option<RowPost<'_>>,
    lhs: RowsIn<'_>,
    rhs: &PackedB,
    parallel: bool,
) {
    let k = rhs.k;
    let lhs_fits = match lhs {
        RowsIn::F32(x) => x.len() >= m * k,
        RowsIn::Bf16(x) => k.is_multiple_of(KB) && x.len() >= m.next_multiple_of(MR) * k,
    };
    assert!(
        dst.len() >= m * n
            && lhs_fits
            && bias.is_none_or(|b| b.len() >= n)
            && residual.is_none_or(|r| r.len() >= m * n),
        "matmul buffers smaller than their shapes (or bf16 rows not whole blocks and panels)"
    );
    assert!(n <= rhs.n, "rhs has {} columns, {n} asked", rhs.n);
    if m == 0 || n == 0 {
        return;
    }
    let out = Out {
        dst: SendMut(dst.as_mut_ptr() as *mut f32),
        rs: n as isize,
        cs: 1,
        read_dst: false,
        alpha: 1.0,
        beta: 1.0,
        addend: Addend {
            bias: bias.map_or(std::ptr::null(), <[f32]>::as_ptr),
            residual: residual.map_or(std::ptr::null(), <[f32]>::as_ptr),
        },
        post,
    };
    // SAFETY: the asserted sizes make every pointer cover its row-major matrix (bf16 rows
    // up to whole panels); `dst`, borrowed mutably, aliases none of the inputs, and is only
    // written.
    unsafe {
        match lhs {
            RowsIn::F32(x) => {
                let x = StridedMatrix::new(x.as_ptr(), 1, k as isize);
                packed_product(kernel, (m, n), &out, x, 1.0, rhs, parallel)
            }
            RowsIn::Bf16(_) if k == 0 => packed_product(
                kernel,
                (m, n),
                &out,
                StridedMatrix::new(std::ptr::null(), 1, 0),
                1.0,
                rhs,
                parallel,
            ),
            RowsIn::Bf16(x) => {
                let rows = Lhs::Rows(BfRows {
                    ptr: x.as_ptr(),
                    rs: k as isize,
                });
                run_product(kernel, (m, n), rows, rhs, &out, parallel)
            }
        }
    }
}

/// The product of [`matmul_packed`] into `out`, the lhs packed (scaled by `a_scale`) here.
///
/// # Safety
/// As for [`matmul_packed`]; `m` and `n` are not 0.
unsafe fn packed_product(
    kernel: Kernel,
    (m, n): (usize, usize),
    out: &Out<'_>,
    lhs: StridedMatrix<*const f32>,
    a_scale: f32,
    rhs: &PackedB,
    parallel: bool,
) {
    let k = rhs.k;
    if k == 0 {
        for i in 0..m {
            for j in 0..n {
                out.write(i, j, 0.0);
            }
            if let Some(post) = out.post {
                post(i, 0, std::slice::from_raw_parts_mut(out.block_ptr(i, 0), n));
            }
        }
        return;
    }
    let mut a = SCRATCH_A.take();
    pack_a_into(&mut a, m, k, lhs.ptr, lhs.rs, lhs.cs, a_scale, parallel);
    let lhs = Lhs::Packed(&a);
    run_product(kernel, (m, n), lhs, rhs, out, parallel);
    SCRATCH_A.set(a);
}

/// `dst (+)= lhs rhs` (added to dst when `read_dst`) with the lhs already in bf16 and read
/// where it lies, unpacked: row `i` is the `rhs.k()` values at `lhs + i * rs` (elements).
/// A convolution's kernel rows are such rows of its padded input, so it converts that input
/// once instead of packing it again for every kernel row.
///
/// # Safety
/// `rhs.k()` must be a multiple of 32 and `rs` of 2 (the kernels read k in aligned pairs).
/// The kernels read whole panels of 32 rows: rows up to `m` rounded up to 32 must be readable
/// (their results are discarded). `dst` (row-major, `dst_rs` apart) must not alias the lhs.
#[allow(clippy::too_many_arguments)]
pub unsafe fn matmul_bf16_rows(
    kernel: Kernel,
    (m, n): (usize, usize),
    dst: *mut f32,
    dst_rs: isize,
    read_dst: bool,
    lhs: *const u16,
    rs: isize,
    rhs: &PackedB,
    parallel: bool,
) {
    assert!(n <= rhs.n, "rhs has {} columns, {n} asked", rhs.n);
    assert!(
        rhs.k.is_multiple_of(KB) && rs % 2 == 0,
        "bf16 rows: k = {} and the row stride {rs} must be whole blocks and pairs",
        rhs.k
    );
    if m == 0 || n == 0 || rhs.k == 0 {
        return;
    }
    let out = Out {
        dst: SendMut(dst),
        rs: dst_rs,
        cs: 1,
        read_dst,
        alpha: 1.0,
        beta: 1.0,
        addend: Addend::NONE,
        post: None,
    };
    let lhs = Lhs::Rows(BfRows { ptr: lhs, rs });
    run_product(kernel, (m, n), lhs, rhs, &out, parallel);
}

/// Runs the product over its register blocks, in parallel tasks when asked.
unsafe fn run_product(
    kernel: Kernel,
    (m, n): (usize, usize),
    lhs: Lhs<'_>,
    rhs: &PackedB,
    out: &Out<'_>,
    parallel: bool,
) {
    let (mblocks, nblocks) = (m.div_ceil(MR), n.div_ceil(NR));
    let threads = if parallel {
        rayon::current_num_threads()
    } else {
        1
    };
    let (task_m, task_n) = task_grid(mblocks, nblocks, rhs.kblocks(), threads);
    // No scaling on the way to dst (`dst (+)= lhs rhs`), so whole blocks go straight there.
    let direct = out.cs == 1 && out.beta == 1.0 && (out.alpha == 1.0 || !out.read_dst);
    let product = Product {
        kernel,
        lhs,
        rhs,
        kblocks: rhs.kblocks(),
        m,
        n,
        mblocks,
        nblocks,
        task_cols: nblocks.div_ceil(task_n),
        task_m,
        task_n,
        direct,
        out,
    };
    let tasks = mblocks.div_ceil(product.task_m) * product.task_cols;
    if parallel && tasks > 1 {
        (0..tasks)
            .into_par_iter()
            .for_each_init(Block::default, |c, task| product.run_task(task, c));
    } else {
        let mut c = Block::default();
        (0..tasks).for_each(|task| product.run_task(task, &mut c));
    }
}

/// bf16 rows in memory, `rs` elements apart.
#[derive(Clone, Copy)]
struct BfRows {
    ptr: *const u16,
    rs: isize,
}

/// The lhs as the kernels read it.
#[derive(Clone, Copy)]
enum Lhs<'a> {
    /// Packed for this call into panels of lines.
    Packed(&'a [Line]),
    /// bf16 rows read in place ([`matmul_bf16_rows`]).
    Rows(BfRows),
}

// SAFETY: the rows are only read, from buffers that outlive the product.
unsafe impl Send for Lhs<'_> {}
unsafe impl Sync for Lhs<'_> {}

impl Lhs<'_> {
    /// Where register block `mb`'s 32 rows are.
    fn panel(&self, mb: usize, kblocks: usize) -> APanel {
        match *self {
            Lhs::Packed(lines) => APanel::packed(lines, mb, kblocks),
            Lhs::Rows(BfRows { ptr, rs }) => APanel {
                // SAFETY (of the offset): rows up to the panel's end are readable (caller of
                // `matmul_bf16_rows`).
                ptr: unsafe { ptr.offset((mb * MR) as isize * rs) } as *const u8,
                row: rs * 2,
                kblock: (KB * 2) as isize,
            },
        }
    }
}

/// [`matmul_packed`] on row-major slices: `dst` (`m x n`) `= lhs rhs`, or `+=` onto it when
/// `read_dst`, for `lhs` `m x rhs.k()`; safe, as the slices' sizes are checked.
pub fn matmul_packed_row_major(
    kernel: Kernel,
    (m, n): (usize, usize),
    dst: &mut [f32],
    read_dst: bool,
    lhs: &[f32],
    rhs: &PackedB,
    parallel: bool,
) {
    let k = rhs.k;
    assert!(
        dst.len() >= m * n && lhs.len() >= m * k,
        "matmul buffers smaller than their shapes"
    );
    let dst = StridedMatrix::new(dst.as_mut_ptr(), 1, n as isize);
    let lhs = StridedMatrix::new(lhs.as_ptr(), 1, k as isize);
    // SAFETY: the asserted sizes make `dst` and `lhs` cover their row-major matrices, and
    // `dst`, borrowed mutably, cannot alias `lhs`.
    unsafe { matmul_packed(kernel, m, n, dst, read_dst, lhs, rhs, 1.0, 1.0, parallel) }
}

/// One product `lhs rhs` over packed panels, split into tasks of `task_m x task_n` register
/// blocks (row-major over a grid `task_cols` wide).
struct Product<'a> {
    kernel: Kernel,
    lhs: Lhs<'a>,
    rhs: &'a PackedB,
    kblocks: usize,
    m: usize,
    n: usize,
    mblocks: usize,
    nblocks: usize,
    task_cols: usize,
    /// Register blocks of rows and of columns per task ([`task_grid`]).
    task_m: usize,
    task_n: usize,
    /// The results need no scaling on the way to dst (see [`matmul_packed`]).
    direct: bool,
    out: &'a Out<'a>,
}

impl Product<'_> {
    /// Runs task `task`, with `c` as its scratch block.
    ///
    /// # Safety
    /// As for [`matmul_packed`]; no other task with the same index may run at the same time.
    unsafe fn run_task(&self, task: usize, c: &mut Block) {
        let (ti, tj) = (task / self.task_cols, task % self.task_cols);
        let kblocks = self.kblocks;
        let _tiles = (self.kernel == Kernel::Amx).then(crate::amx::Tiles::configure);
        for nb in tj * self.task_n..((tj + 1) * self.task_n).min(self.nblocks) {
            let bp = self.rhs.lines[nb * kblocks * LINES..].as_ptr();
            for mb in ti * self.task_m..((ti + 1) * self.task_m).min(self.mblocks) {
                let ap = self.lhs.panel(mb, kblocks);
                let (rows, cols) = (MR.min(self.m - mb * MR), NR.min(self.n - nb * NR));
                let whole = rows == MR && cols == NR;
                // The AMX tiles accumulate in dst itself, so a product with an addend takes
                // the scratch block (and the addend on the way out) there.
                let no_addend =
                    self.out.addend.bias.is_null() && self.out.addend.residual.is_null();
                match (self.kernel, self.direct) {
                    (Kernel::Amx, true) if no_addend => {
                        let d = self.out.block_ptr(mb * MR, nb * NR);
                        self.block_in_dst(ap, bp, d, rows, cols, c);
                    }
                    (Kernel::Avx512Bf16, true) if whole => {
                        let sink = self.out.sink(mb * MR, nb * NR);
                        avx512::block_to(ap, bp, kblocks, c.0.as_mut_ptr(), sink);
                    }
                    (Kernel::Amx, _) => {
                        amx::block(ap, bp, kblocks, &mut c.0);
                        self.out.store(mb * MR, nb * NR, rows, cols, &c.0);
                    }
                    (Kernel::Avx512Bf16, _) => {
                        avx512::block(ap, bp, kblocks, &mut c.0);
                        self.out.store(mb * MR, nb * NR, rows, cols, &c.0);
                    }
                }
            }
        }
        if let Some(post) = self.out.post {
            self.post_task(post, ti, tj);
        }
    }

    /// Runs `post` on each row of task `(ti, tj)`'s output, all of whose blocks are final.
    ///
    /// # Safety
    /// As for [`Product::run_task`]; the output is row-major (`cs` = 1).
    unsafe fn post_task(&self, post: RowPost<'_>, ti: usize, tj: usize) {
        debug_assert_eq!(self.out.cs, 1, "a post-op needs a row-major output");
        let rows = ti * self.task_m * MR..((ti + 1) * self.task_m * MR).min(self.m);
        let cols = tj * self.task_n * NR..((tj + 1) * self.task_n * NR).min(self.n);
        for i in rows {
            let row = self.out.block_ptr(i, cols.start);
            post(
                i,
                cols.start,
                std::slice::from_raw_parts_mut(row, cols.len()),
            );
        }
    }

    /// One `rows x cols` block accumulated by the AMX tiles in dst itself, at `d` (a direct
    /// product), through `c` when the block is an edge one.
    ///
    /// # Safety
    /// `d` is the block's top-left element of dst; this task alone writes the block.
    unsafe fn block_in_dst(
        &self,
        ap: APanel,
        bp: *const Line,
        d: *mut f32,
        rows: usize,
        cols: usize,
        c: &mut Block,
    ) {
        let (out, kblocks, read_dst) = (self.out, self.kblocks, self.out.read_dst);
        // Strides in elements; the AMX tiles take bytes.
        let in_place = |d: *mut f32, stride: isize, accumulate: bool| {
            amx::block_in_place(ap, bp, kblocks, d, stride * 4, accumulate)
        };
        if rows == MR && cols == NR {
            // Whole block, plain accumulate: the kernel loads and stores dst itself.
            in_place(d, out.rs, read_dst);
            return;
        }
        // An edge block accumulates onto a copy of its part of dst, in the
        // same order as a whole block does in dst: a row's result never
        // depends on the block it falls in (so on how many rows come with it).
        c.0.fill(0.0);
        if read_dst {
            for r in 0..rows {
                let src = std::slice::from_raw_parts(d.offset(r as isize * out.rs), cols);
                c.0[r * NR..r * NR + cols].copy_from_slice(src);
            }
        }
        in_place(c.0.as_mut_ptr(), NR as isize, true);
        for r in 0..rows {
            let dst = std::slice::from_raw_parts_mut(d.offset(r as isize * out.rs), cols);
            dst.copy_from_slice(&c.0[r * NR..r * NR + cols]);
        }
    }
}

/// One 32 x 32 f32 result block, row-major.
#[repr(C, align(64))]
struct Block([f32; MR * NR]);

impl Default for Block {
    fn default() -> Self {
        Block([0.0; MR * NR])
    }
}

/// Where and how results are written: `dst = alpha * dst + beta * AB` when `read_dst`, else
/// `dst = addend + beta * AB`.
struct Out<'p> {
    dst: SendMut,
    rs: isize,
    cs: isize,
    read_dst: bool,
    alpha: f32,
    beta: f32,
    addend: Addend,
    /// Applied to each row of each task's output once its values are final (an activation;
    /// row-major products only).
    post: Option<RowPost<'p>>,
}

pub use crate::cpu::RowPost;

/// `residual + bias` (either alone, or nothing), what a product is added onto when dst is not
/// read: the residual laid out as dst, the bias one value per column; null when absent.
#[derive(Clone, Copy)]
struct Addend {
    bias: *const f32,
    residual: *const f32,
}

impl Addend {
    const NONE: Addend = Addend {
        bias: std::ptr::null(),
        residual: std::ptr::null(),
    };

    /// The addend at element offset `at` (of dst's layout) and column `j`; `None` for none,
    /// so that a product with nothing to add is stored as it is (`-0.0` included).
    #[inline(always)]
    unsafe fn at(&self, at: isize, j: usize) -> Option<f32> {
        match (self.residual.is_null(), self.bias.is_null()) {
            (true, true) => None,
            (true, false) => Some(*self.bias.add(j)),
            (false, true) => Some(*self.residual.offset(at)),
            (false, false) => Some(*self.residual.offset(at) + *self.bias.add(j)),
        }
    }
}

// SAFETY: `dst` is only written at disjoint blocks by concurrent tasks; the addend is only read.
unsafe impl Sync for Out<'_> {}

impl Out<'_> {
    #[inline(always)]
    unsafe fn write(&self, i: usize, j: usize, acc: f32) {
        let at = i as isize * self.rs + j as isize * self.cs;
        let d = self.dst.get().offset(at);
        *d = if self.read_dst {
            self.alpha * *d + self.beta * acc
        } else {
            match self.addend.at(at, j) {
                Some(e) => e + self.beta * acc,
                None => self.beta * acc,
            }
        };
    }

    /// dst's element `(i, j)`.
    unsafe fn block_ptr(&self, i: usize, j: usize) -> *mut f32 {
        self.dst
            .get()
            .offset(i as isize * self.rs + j as isize * self.cs)
    }

    /// The AVX512-BF16 kernel's sink for the whole block at `(i, j)` of a direct product.
    unsafe fn sink(&self, i: usize, j: usize) -> avx512::Sink {
        let at = i as isize * self.rs + j as isize;
        let addend = self.addend;
        avx512::Sink {
            d: self.dst.get().offset(at),
            stride: self.rs,
            read_dst: self.read_dst,
            bias: if addend.bias.is_null() {
                addend.bias
            } else {
                addend.bias.add(j)
            },
            residual: if addend.residual.is_null() {
                addend.residual
            } else {
                addend.residual.offset(at)
            },
        }
    }

    /// Writes the top-left `rows x cols` of block `c` at `(i0, j0)`.
    unsafe fn store(&self, i0: usize, j0: usize, rows: usize, cols: usize, c: &[f32]) {
        for r in 0..rows {
            let acc = &c[r * NR..r * NR + cols];
            if self.cs == 1 {
                let d = std::slice::from_raw_parts_mut(
                    self.dst
                        .get()
                        .offset((i0 + r) as isize * self.rs + j0 as isize),
                    cols,
                );
                let (alpha, beta) = (self.alpha, self.beta);
                if self.read_dst {
                    with_best_simd!(d
                        .iter_mut()
                        .zip(acc)
                        .for_each(|(d, a)| *d = alpha * *d + beta * a));
                } else if self.addend.bias.is_null() && self.addend.residual.is_null() {
                    with_best_simd!(d.iter_mut().zip(acc).for_each(|(d, a)| *d = beta * a));
                } else {
                    let row = (i0 + r) as isize * self.rs + j0 as isize;
                    for (c, (d, a)) in d.iter_mut().zip(acc).enumerate() {
                        let e = self.addend.at(row + c as isize, j0 + c).unwrap_or(0.0);
                        *d = e + beta * a;
                    }
                }
            } else {
                for (c, a) in acc.iter().enumerate() {
                    self.write(i0 + r, j0 + c, *a);
                }
            }
        }
    }
}
