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
//! 32 x 32 x 32 blocks; results are written back through a 32 x 32 f32 scratch block.

use rayon::prelude::*;

use crate::ops::with_best_simd;

use super::{Compute, Kernel};

/// bf16 values per line (and k per block).
const KB: usize = 32;
/// Rows / columns per register block (2 x 2 AMX tiles of 16 x 16 f32).
const MR: usize = 32;
const NR: usize = 32;
/// Lines per packed (panel, k block): 32 rows of A, or two 16-line B tiles.
const LINES: usize = 32;
/// Register blocks per parallel task: 4 x 8 blocks = 128 rows x 256 columns, so a task's
/// A panels and B panels stay in L2 while it sweeps them.
const TASK_M: usize = 4;
const TASK_N: usize = 8;

/// One AMX tile row: 32 bf16 values, 64-byte aligned.
#[repr(C, align(64))]
#[derive(Clone, Copy, Debug)]
struct Line([u16; KB]);

const ZERO_LINE: Line = Line([0; KB]);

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

/// A right-hand side `[K, N]` in bf16, packed for the kernels.
#[derive(Debug, Clone)]
pub struct PackedB {
    lines: Vec<Line>,
    k: usize,
    n: usize,
}

impl PackedB {
    /// Packs `B[p, j] = src[p * rs + j * cs]` for `p < k`, `j < n`.
    ///
    /// # Safety
    /// Every such element must be readable.
    pub unsafe fn pack(k: usize, n: usize, src: *const f32, rs: isize, cs: isize) -> Self {
        let mut lines = Vec::new();
        pack_b_into(&mut lines, k, n, src, rs, cs);
        Self { lines, k, n }
    }

    /// Packs `W^T` for a linear layer's weight `W` (`[out, in]` row-major): `K = in`,
    /// `N = out`.
    pub fn from_linear_weight(w: &[f32], out_features: usize, in_features: usize) -> Self {
        assert_eq!(w.len(), out_features * in_features, "weight size");
        // SAFETY: W^T[p, j] = w[j * in + p] lies inside `w` for p < in, j < out.
        unsafe {
            Self::pack(
                in_features,
                out_features,
                w.as_ptr(),
                1,
                in_features as isize,
            )
        }
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn n(&self) -> usize {
        self.n
    }

    fn kblocks(&self) -> usize {
        self.k.div_ceil(KB)
    }
}

/// Packs B into `lines` (resized; every line is written, padding with zeros).
unsafe fn pack_b_into(
    lines: &mut Vec<Line>,
    k: usize,
    n: usize,
    src: *const f32,
    rs: isize,
    cs: isize,
) {
    let kblocks = k.div_ceil(KB);
    let panels = n.div_ceil(NR);
    lines.clear();
    lines.resize(panels * kblocks * LINES, ZERO_LINE);
    let at = |p: usize, j: usize| *src.offset(p as isize * rs + j as isize * cs);
    for (pi, panel) in lines.chunks_exact_mut(kblocks * LINES).enumerate() {
        for (kb, block) in panel.chunks_exact_mut(LINES).enumerate() {
            let (k0, klen) = (kb * KB, KB.min(k - kb * KB));
            for half in 0..2 {
                let j0 = pi * NR + half * 16;
                if j0 >= n {
                    break;
                }
                let cols = 16.min(n - j0);
                let tile = &mut block[half * 16..half * 16 + 16];
                if rs == 1 {
                    // Columns contiguous in k (a linear weight, K^T): convert 32 k at once,
                    // then spread the pairs over the tile's lines.
                    for c in 0..cols {
                        let mut pairs = [0u16; KB];
                        let col = src.offset((j0 + c) as isize * cs + k0 as isize);
                        convert_line(std::slice::from_raw_parts(col, klen), &mut pairs);
                        for (kp, line) in tile.iter_mut().enumerate() {
                            // One (k, k + 1) pair is one u32 of the line.
                            let pair = (pairs[2 * kp] as u32) | ((pairs[2 * kp + 1] as u32) << 16);
                            (line.0.as_mut_ptr() as *mut u32).add(c).write(pair);
                        }
                    }
                } else if cs == 1 {
                    // Rows contiguous in n (V, convolution weights): interleave row pairs.
                    for (kp, line) in tile.iter_mut().enumerate() {
                        let p = k0 + 2 * kp;
                        if cols == 16 && p + 1 < k && simd_interleave() {
                            let r0 = src.offset(p as isize * rs + j0 as isize);
                            interleave_rows(r0, r0.offset(rs), line);
                            continue;
                        }
                        for e in 0..2 {
                            let p = k0 + 2 * kp + e;
                            if p >= k {
                                break;
                            }
                            let row = std::slice::from_raw_parts(
                                src.offset(p as isize * rs + j0 as isize),
                                cols,
                            );
                            for (c, v) in row.iter().enumerate() {
                                line.0[2 * c + e] = to_bf16(*v);
                            }
                        }
                    }
                } else {
                    for c in 0..cols {
                        for (kp, line) in tile.iter_mut().enumerate() {
                            for e in 0..2 {
                                let p = k0 + 2 * kp + e;
                                if p < k {
                                    line.0[2 * c + e] = to_bf16(at(p, j0 + c));
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Whether [`interleave_rows`] may run (its instructions are there).
fn simd_interleave() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(|| super::features().avx512_bf16 && std::is_x86_feature_detected!("avx512bw"))
}

/// One B line from two rows of 16 f32: `(r0[c], r1[c])` pairs, rounded as [`to_bf16`]
/// (`vcvtne2ps2bf16`, then one 16-bit permute).
///
/// # Safety
/// 16 f32 readable at `r0` and `r1`; AVX512F, AVX512BW and AVX512-BF16 present
/// ([`simd_interleave`]).
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn interleave_rows(r0: *const f32, r1: *const f32, line: &mut Line) {
    use std::arch::x86_64::*;
    const ORDER: [u16; 32] = {
        let mut o = [0u16; 32];
        let mut i = 0;
        while i < 32 {
            o[i] = (i / 2 + (i % 2) * 16) as u16;
            i += 1;
        }
        o
    };
    // Lower half row 0, upper half row 1.
    let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(
        _mm512_loadu_ps(r1),
        _mm512_loadu_ps(r0),
    ));
    let idx = _mm512_loadu_si512(ORDER.as_ptr() as *const __m512i);
    _mm512_store_si512(
        line.0.as_mut_ptr() as *mut __m512i,
        _mm512_permutexvar_epi16(idx, both),
    );
}

/// Packs the lhs `scale * A[i, p]` with `A[i, p] = src[i * rs + p * cs]` (`m x k`) into
/// `lines`, in parallel when asked.
#[allow(clippy::too_many_arguments)]
unsafe fn pack_a_into(
    lines: &mut Vec<Line>,
    m: usize,
    k: usize,
    src: *const f32,
    rs: isize,
    cs: isize,
    scale: f32,
    parallel: bool,
) {
    let kblocks = k.div_ceil(KB);
    let panels = m.div_ceil(MR);
    lines.clear();
    lines.resize(panels * kblocks * LINES, ZERO_LINE);
    let src = SendConst(src);
    let pack_panel = move |pi: usize, panel: &mut [Line]| {
        let src = src.get();
        for r in 0..MR {
            let i = pi * MR + r;
            if i >= m {
                break;
            }
            let row = src.offset(i as isize * rs);
            for kb in 0..kblocks {
                let line = &mut panel[kb * LINES + r].0;
                let p0 = kb * KB;
                let len = KB.min(k - p0);
                if cs == 1 {
                    let vals = std::slice::from_raw_parts(row.add(p0), len);
                    if scale == 1.0 {
                        convert_line(vals, line);
                    } else {
                        convert_line_scaled(vals, scale, line);
                    }
                } else {
                    for (t, v) in line[..len].iter_mut().enumerate() {
                        *v = to_bf16(scale * *row.offset((p0 + t) as isize * cs));
                    }
                }
            }
        }
    };
    if parallel && panels > 1 {
        lines
            .par_chunks_mut(kblocks * LINES)
            .enumerate()
            .for_each(|(pi, panel)| pack_panel(pi, panel));
    } else {
        for (pi, panel) in lines.chunks_mut(kblocks * LINES).enumerate() {
            pack_panel(pi, panel);
        }
    }
}

/// Rounds up to 32 contiguous f32 into one line (the tail stays as it was: zero).
#[inline(always)]
fn convert_line(vals: &[f32], line: &mut [u16; KB]) {
    with_best_simd!(for (d, v) in line.iter_mut().zip(vals) {
        *d = to_bf16(*v);
    })
}

/// [`convert_line`] of `scale * vals`.
#[inline(always)]
fn convert_line_scaled(vals: &[f32], scale: f32, line: &mut [u16; KB]) {
    with_best_simd!(for (d, v) in line.iter_mut().zip(vals) {
        *d = to_bf16(scale * *v);
    })
}

#[derive(Clone, Copy)]
struct SendConst(*const f32);
// SAFETY: only read, from buffers that outlive the parallel region.
unsafe impl Send for SendConst {}
unsafe impl Sync for SendConst {}
impl SendConst {
    fn get(self) -> *const f32 {
        self.0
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

/// A drop-in for `gemm::gemm` (same arguments, minus the conjugation flags):
/// `dst = alpha * dst + beta * lhs * rhs` (`dst` only read when `read_dst`), with `lhs`
/// `m x k`, `rhs` `k x n`, strides in elements. f32 runs `gemm::gemm` unchanged; bf16 packs
/// both sides (rhs per call; use [`matmul_packed`] for weights).
///
/// # Safety
/// The pointers and strides must describe valid matrices; `dst` must not alias the inputs.
#[allow(clippy::too_many_arguments)]
pub unsafe fn matmul(
    compute: Compute,
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_cs: isize,
    dst_rs: isize,
    read_dst: bool,
    lhs: *const f32,
    lhs_cs: isize,
    lhs_rs: isize,
    rhs: *const f32,
    rhs_cs: isize,
    rhs_rs: isize,
    alpha: f32,
    beta: f32,
    parallelism: gemm::Parallelism,
) {
    match compute {
        Compute::Bf16(kernel) => {
            let mut b = SCRATCH_B.take();
            pack_b_into(&mut b, k, n, rhs, rhs_rs, rhs_cs);
            let packed = PackedB { lines: b, k, n };
            matmul_packed(
                kernel,
                m,
                n,
                dst,
                dst_cs,
                dst_rs,
                read_dst,
                lhs,
                lhs_cs,
                lhs_rs,
                &packed,
                alpha,
                beta,
                !matches!(parallelism, gemm::Parallelism::None),
            );
            SCRATCH_B.set(packed.lines);
        }
        Compute::F32 => gemm::gemm(
            m,
            n,
            k,
            dst,
            dst_cs,
            dst_rs,
            read_dst,
            lhs,
            lhs_cs,
            lhs_rs,
            rhs,
            rhs_cs,
            rhs_rs,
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
    dst: *mut f32,
    dst_cs: isize,
    dst_rs: isize,
    read_dst: bool,
    lhs: *const f32,
    lhs_cs: isize,
    lhs_rs: isize,
    rhs: &PackedB,
    alpha: f32,
    beta: f32,
    parallel: bool,
) {
    assert!(n <= rhs.n, "rhs has {} columns, {n} asked", rhs.n);
    let k = rhs.k;
    if m == 0 || n == 0 {
        return;
    }
    // Without a prior dst, `beta` scales the packed lhs instead of the results, so whole
    // blocks can still go straight from the tiles to dst (attention's `q k^T / sqrt(d)`).
    let (a_scale, beta) = if read_dst { (1.0, beta) } else { (beta, 1.0) };
    let out = Out {
        dst: SendMut(dst),
        rs: dst_rs,
        cs: dst_cs,
        read_dst,
        alpha,
        beta,
    };
    if k == 0 {
        for i in 0..m {
            for j in 0..n {
                out.write(i, j, 0.0);
            }
        }
        return;
    }
    let mut a = SCRATCH_A.take();
    pack_a_into(&mut a, m, k, lhs, lhs_rs, lhs_cs, a_scale, parallel);
    let kblocks = rhs.kblocks();
    let (mblocks, nblocks) = (m.div_ceil(MR), n.div_ceil(NR));
    let (tm, tn) = (mblocks.div_ceil(TASK_M), nblocks.div_ceil(TASK_N));
    let a_lines: &[Line] = &a;
    // dst = dst + lhs rhs (or = lhs rhs): no scaling, so tiles can accumulate in dst.
    let direct = dst_cs == 1 && beta == 1.0 && (alpha == 1.0 || !read_dst);
    let run = |task: usize, c: &mut Block| {
        let (ti, tj) = (task / tn, task % tn);
        let _tiles = (kernel == Kernel::Amx).then(amx::Tiles::configure);
        for nb in tj * TASK_N..((tj + 1) * TASK_N).min(nblocks) {
            let bp = rhs.lines[nb * kblocks * LINES..].as_ptr();
            for mb in ti * TASK_M..((ti + 1) * TASK_M).min(mblocks) {
                let ap = a_lines[mb * kblocks * LINES..].as_ptr();
                let (rows, cols) = (MR.min(m - mb * MR), NR.min(n - nb * NR));
                if kernel == Kernel::Amx && direct {
                    let d = out
                        .dst
                        .get()
                        .offset((mb * MR) as isize * out.rs + (nb * NR) as isize);
                    if rows == MR && cols == NR {
                        // Whole block, plain accumulate: the tiles load and store dst itself.
                        amx::block_in_place(ap, bp, kblocks, d, out.rs * 4, read_dst);
                    } else {
                        // An edge block accumulates onto a copy of its part of dst, in the
                        // same order as a whole block does in dst: a row's result never
                        // depends on the block it falls in (so on how many rows come with it).
                        c.0.fill(0.0);
                        if read_dst {
                            for r in 0..rows {
                                let src =
                                    std::slice::from_raw_parts(d.offset(r as isize * out.rs), cols);
                                c.0[r * NR..r * NR + cols].copy_from_slice(src);
                            }
                        }
                        amx::block_in_place(
                            ap,
                            bp,
                            kblocks,
                            c.0.as_mut_ptr(),
                            (NR * 4) as isize,
                            true,
                        );
                        for r in 0..rows {
                            let dst =
                                std::slice::from_raw_parts_mut(d.offset(r as isize * out.rs), cols);
                            dst.copy_from_slice(&c.0[r * NR..r * NR + cols]);
                        }
                    }
                    continue;
                }
                match kernel {
                    Kernel::Amx => amx::block(ap, bp, kblocks, &mut c.0),
                    Kernel::Avx512Bf16 => avx512::block(ap, bp, kblocks, &mut c.0),
                }
                out.store(mb * MR, nb * NR, rows, cols, &c.0);
            }
        }
    };
    if parallel && tm * tn > 1 {
        (0..tm * tn)
            .into_par_iter()
            .for_each_init(Block::default, |c, task| run(task, c));
    } else {
        let mut c = Block::default();
        (0..tm * tn).for_each(|task| run(task, &mut c));
    }
    SCRATCH_A.set(a);
}

/// One 32 x 32 f32 result block, row-major.
#[repr(C, align(64))]
struct Block([f32; MR * NR]);

impl Default for Block {
    fn default() -> Self {
        Block([0.0; MR * NR])
    }
}

/// Where and how results are written.
struct Out {
    dst: SendMut,
    rs: isize,
    cs: isize,
    read_dst: bool,
    alpha: f32,
    beta: f32,
}

// SAFETY: `dst` is only written at disjoint blocks by concurrent tasks.
unsafe impl Sync for Out {}

impl Out {
    #[inline(always)]
    unsafe fn write(&self, i: usize, j: usize, acc: f32) {
        let d = self
            .dst
            .get()
            .offset(i as isize * self.rs + j as isize * self.cs);
        *d = if self.read_dst {
            self.alpha * *d + self.beta * acc
        } else {
            self.beta * acc
        };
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
                } else {
                    with_best_simd!(d.iter_mut().zip(acc).for_each(|(d, a)| *d = beta * a));
                }
            } else {
                for (c, a) in acc.iter().enumerate() {
                    self.write(i0 + r, j0 + c, *a);
                }
            }
        }
    }
}

/// The AMX kernel: tiles 0-3 accumulate the 2 x 2 blocks of 16 x 16 f32, tiles 4-5 hold the
/// two A tiles and 6-7 the two B tiles of one k block.
mod amx {
    use super::Line;

    /// Palette 1, all eight tiles 16 rows x 64 bytes.
    #[repr(C, align(64))]
    struct Config {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
    }

    const CONFIG: Config = Config {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
        rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
    };

    /// The tile configuration for this thread while alive; released on drop so that the OS
    /// need not save 8 KiB of tile data on every context switch.
    pub struct Tiles(());

    impl Tiles {
        pub fn configure() -> Self {
            // SAFETY: only reachable with `Kernel::Amx`, which `features()` grants after the
            // CPU, the OS and the tile-data permission were all checked.
            unsafe {
                std::arch::asm!("ldtilecfg [{0}]", in(reg) &CONFIG, options(nostack, readonly));
            }
            Tiles(())
        }
    }

    impl Drop for Tiles {
        fn drop(&mut self) {
            // SAFETY: as in `configure`.
            unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
        }
    }

    /// `d (+)= A B` straight in the destination: a whole 32 x 32 f32 block at `d` with rows
    /// `stride` bytes apart, loaded first when `accumulate`. Requirements as for [`block`].
    ///
    /// # Safety
    /// `d` must point at 32 rows of 32 writable f32, `stride` bytes apart.
    #[inline]
    pub unsafe fn block_in_place(
        a: *const Line,
        b: *const Line,
        kblocks: usize,
        d: *mut f32,
        stride: isize,
        accumulate: bool,
    ) {
        debug_assert!(kblocks >= 1);
        let lower = d.offset(16 * stride / 4);
        if accumulate {
            std::arch::asm!(
                "tileloadd tmm0, [{d} + {s}*1]",
                "tileloadd tmm1, [{d} + {s}*1 + 64]",
                "tileloadd tmm2, [{l} + {s}*1]",
                "tileloadd tmm3, [{l} + {s}*1 + 64]",
                d = in(reg) d, l = in(reg) lower, s = in(reg) stride,
                options(nostack, readonly),
            );
        } else {
            std::arch::asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nostack, nomem)
            );
        }
        std::arch::asm!(
            "2:",
            "tileloadd tmm4, [{a} + {s}*1]",
            "tileloadd tmm5, [{a} + {s}*1 + 1024]",
            "tileloadd tmm6, [{b} + {s}*1]",
            "tileloadd tmm7, [{b} + {s}*1 + 1024]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "add {a}, 2048",
            "add {b}, 2048",
            "dec {kb}",
            "jnz 2b",
            "tilestored [{d} + {ds}*1], tmm0",
            "tilestored [{d} + {ds}*1 + 64], tmm1",
            "tilestored [{l} + {ds}*1], tmm2",
            "tilestored [{l} + {ds}*1 + 64], tmm3",
            a = inout(reg) a => _,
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
    /// Requires a live [`Tiles`] on this thread and `kblocks >= 1`.
    #[inline]
    pub fn block(a: *const Line, b: *const Line, kblocks: usize, c: &mut [f32; 1024]) {
        // SAFETY: c is one 32 x 32 f32 block with 128-byte rows; the panels and the tiles are
        // as `block_in_place` needs them (caller).
        unsafe { block_in_place(a, b, kblocks, c.as_mut_ptr(), 128, false) }
    }
}

/// The AVX512-BF16 kernel on the same packed panels: each B line is one `vdpbf16ps` operand
/// (16 columns x one k pair), each A pair is broadcast; 8 rows x 32 columns per pass.
mod avx512 {
    use super::Line;

    pub fn block(a: *const Line, b: *const Line, kblocks: usize, c: &mut [f32; 1024]) {
        // SAFETY: `Kernel::Avx512Bf16` is only handed out when the CPU has AVX512F and
        // AVX512-BF16; the pointers cover the packed panels (see `amx::block`).
        unsafe { block_impl(a, b, kblocks, c) }
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn block_impl(a: *const Line, b: *const Line, kblocks: usize, c: &mut [f32; 1024]) {
        use std::arch::x86_64::*;
        for g in 0..4 {
            let mut acc = [[_mm512_setzero_ps(); 2]; 8];
            for kb in 0..kblocks {
                let ap = a.add(kb * 32 + g * 8) as *const i32;
                let bp = b.add(kb * 32) as *const __m512i;
                for kp in 0..16 {
                    let b0: __m512bh = std::mem::transmute(_mm512_load_si512(bp.add(kp)));
                    let b1: __m512bh = std::mem::transmute(_mm512_load_si512(bp.add(16 + kp)));
                    for (r, acc) in acc.iter_mut().enumerate() {
                        let av: __m512bh =
                            std::mem::transmute(_mm512_set1_epi32(*ap.add(r * 16 + kp)));
                        acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                        acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                let row = c.as_mut_ptr().add((g * 8 + r) * 32);
                _mm512_storeu_ps(row, acc[0]);
                _mm512_storeu_ps(row.add(16), acc[1]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::features;
    use super::*;

    /// Deterministic values in [-1, 1).
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    fn round(x: f32) -> f64 {
        from_bf16(to_bf16(x)) as f64
    }

    /// Strided matrix: element (i, j) at `i * rs + j * cs` of `data`.
    struct Mat {
        data: Vec<f32>,
        rs: isize,
        cs: isize,
    }

    /// How a test matrix is laid out in memory.
    #[derive(Clone, Copy, Debug)]
    enum Layout {
        /// Row-major (with padding at each row's end).
        Rows,
        /// Column-major: a transposed matrix.
        Cols,
        /// Neither stride is 1 (every other element of a wider buffer).
        Strided,
    }
    use Layout::*;

    impl Mat {
        fn with_layout(rows: usize, cols: usize, layout: Layout, seed: u64) -> Self {
            match layout {
                Rows => Self::new(rows, cols, false, 3, seed),
                Cols => Self::new(rows, cols, true, 5, seed),
                Strided => {
                    let rs = 2 * cols + 3;
                    Mat {
                        data: values(rows * rs, seed),
                        rs: rs as isize,
                        cs: 2,
                    }
                }
            }
        }

        /// Row-major or column-major, with `pad` extra elements per line (a strided view).
        fn new(rows: usize, cols: usize, transposed: bool, pad: usize, seed: u64) -> Self {
            let (lines, len) = if transposed {
                (cols, rows)
            } else {
                (rows, cols)
            };
            let data = values(lines * (len + pad), seed);
            let ld = (len + pad) as isize;
            let (rs, cs) = if transposed { (1, ld) } else { (ld, 1) };
            Mat { data, rs, cs }
        }
        fn at(&self, i: usize, j: usize) -> f32 {
            self.data[(i as isize * self.rs + j as isize * self.cs) as usize]
        }
    }

    /// Checks `matmul` against an f64 product of the bf16-rounded inputs, so the only
    /// difference allowed is f32 accumulation order.
    #[allow(clippy::too_many_arguments)]
    fn check(
        compute: Compute,
        m: usize,
        n: usize,
        k: usize,
        a_t: Layout,
        b_t: Layout,
        read_dst: bool,
        parallel: bool,
    ) {
        let a = Mat::with_layout(m, k, a_t, (m * 31 + k) as u64);
        let b = Mat::with_layout(k, n, b_t, (n * 17 + k) as u64 + 7);
        // Output with a row stride wider than n, to check nothing outside is touched.
        let ld = n + 2;
        let init = values(m * ld, 99);
        let mut dst = init.clone();
        let (alpha, beta) = (0.5f32, 1.25f32);
        let par = if parallel {
            gemm::Parallelism::Rayon(2)
        } else {
            gemm::Parallelism::None
        };
        // The kernels themselves (bf16 packs rhs per call in `matmul`, once in layers).
        unsafe {
            match compute {
                Compute::F32 => matmul(
                    compute,
                    m,
                    n,
                    k,
                    dst.as_mut_ptr(),
                    1,
                    ld as isize,
                    read_dst,
                    a.data.as_ptr(),
                    a.cs,
                    a.rs,
                    b.data.as_ptr(),
                    b.cs,
                    b.rs,
                    alpha,
                    beta,
                    par,
                ),
                Compute::Bf16(kernel) => matmul_packed(
                    kernel,
                    m,
                    n,
                    dst.as_mut_ptr(),
                    1,
                    ld as isize,
                    read_dst,
                    a.data.as_ptr(),
                    a.cs,
                    a.rs,
                    &PackedB::pack(k, n, b.data.as_ptr(), b.rs, b.cs),
                    alpha,
                    beta,
                    parallel,
                ),
            }
        }
        let quant = !matches!(compute, Compute::F32);
        for i in 0..m {
            for j in 0..ld {
                let got = dst[i * ld + j];
                if j >= n {
                    assert_eq!(got, init[i * ld + j], "wrote outside at ({i}, {j})");
                    continue;
                }
                let (mut exact, mut mag) = (0f64, 0f64);
                // Without a prior dst the bf16 path rounds `beta * lhs` (beta folded into the
                // packed lhs); with one it scales the f32 results.
                let folded = quant && !read_dst;
                for p in 0..k {
                    let (x, y) = if folded {
                        (round(beta * a.at(i, p)), round(b.at(p, j)))
                    } else if quant {
                        (round(a.at(i, p)), round(b.at(p, j)))
                    } else {
                        (a.at(i, p) as f64, b.at(p, j) as f64)
                    };
                    exact += x * y;
                    mag += (x * y).abs();
                }
                let prior = if read_dst {
                    alpha as f64 * init[i * ld + j] as f64
                } else {
                    0.0
                };
                let want = prior + if folded { exact } else { beta as f64 * exact };
                let tol = 1e-6 * (1.0 + beta as f64 * mag) * (k as f64).sqrt().max(1.0);
                assert!(
                    (got as f64 - want).abs() <= tol,
                    "{compute} m={m} n={n} k={k} a={a_t:?} b={b_t:?} at ({i},{j}): {got} vs {want}"
                );
            }
        }
    }

    fn computes() -> Vec<Compute> {
        let mut c = vec![Compute::F32];
        c.extend(features().kernels().into_iter().map(Compute::Bf16));
        c
    }

    #[test]
    fn ragged_strided_and_transposed_shapes_match_f64() {
        let shapes = [
            (1, 1, 1),
            (1, 17, 1),
            (5, 1, 40),
            (33, 47, 1),
            (32, 32, 32),
            (31, 33, 63),
            (67, 70, 100),
            (130, 290, 65),
            (16, 16, 768),
        ];
        for compute in computes() {
            for &(m, n, k) in &shapes {
                for a_t in [Rows, Cols, Strided] {
                    for b_t in [Rows, Cols, Strided] {
                        check(compute, m, n, k, a_t, b_t, true, m > 100);
                    }
                }
                check(compute, m, n, k, Rows, Cols, false, true);
            }
        }
    }

    #[test]
    fn bf16_rounding_is_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to the even mantissa (1.0).
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: ties up to even.
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(to_bf16(-2.0), 0xc000);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
        assert_eq!(from_bf16(to_bf16(f32::MAX)), f32::INFINITY);
    }

    #[test]
    fn a_rows_result_does_not_depend_on_the_rows_beside_it() {
        // 29 rows alone (one edge block) against the same rows as the top of 58 (a whole block
        // and an edge): with a bias in dst, bit for bit, so batched requests equal serial ones.
        let (out_f, in_f) = (70, 90);
        let x = values(58 * in_f, 3);
        let w = values(out_f * in_f, 4);
        let bias = values(out_f, 5);
        let packed = PackedB::from_linear_weight(&w, out_f, in_f);
        for kernel in features().kernels() {
            let run = |m: usize| {
                let mut y: Vec<f32> = (0..m).flat_map(|_| bias.iter().copied()).collect();
                unsafe {
                    matmul_packed(
                        kernel,
                        m,
                        out_f,
                        y.as_mut_ptr(),
                        1,
                        out_f as isize,
                        true,
                        x.as_ptr(),
                        1,
                        in_f as isize,
                        &packed,
                        1.0,
                        1.0,
                        true,
                    );
                }
                y
            };
            let (alone, together) = (run(29), run(58));
            assert_eq!(alone[..], together[..29 * out_f], "{kernel:?}");
        }
    }

    #[test]
    fn prepacked_weights_match_per_call_packing() {
        let (m, out_f, in_f) = (45, 70, 90);
        let x = values(m * in_f, 1);
        let w = values(out_f * in_f, 2);
        let packed = PackedB::from_linear_weight(&w, out_f, in_f);
        for kernel in features().kernels() {
            let mut y1 = vec![0f32; m * out_f];
            let mut y2 = vec![0f32; m * out_f];
            unsafe {
                matmul_packed(
                    kernel,
                    m,
                    out_f,
                    y1.as_mut_ptr(),
                    1,
                    out_f as isize,
                    false,
                    x.as_ptr(),
                    1,
                    in_f as isize,
                    &packed,
                    1.0,
                    1.0,
                    true,
                );
                matmul(
                    Compute::Bf16(kernel),
                    m,
                    out_f,
                    in_f,
                    y2.as_mut_ptr(),
                    1,
                    out_f as isize,
                    false,
                    x.as_ptr(),
                    1,
                    in_f as isize,
                    w.as_ptr(),
                    in_f as isize,
                    1,
                    0.0,
                    1.0,
                    gemm::Parallelism::None,
                );
            }
            assert_eq!(y1, y2, "{kernel:?}");
        }
    }

    #[test]
    fn the_kernels_agree() {
        let kernels = features().kernels();
        if kernels.len() < 2 {
            eprintln!("only {kernels:?} here: nothing to compare");
            return;
        }
        let (m, n, k) = (77, 91, 300);
        let x = values(m * k, 3);
        let w = values(n * k, 4);
        let packed = PackedB::from_linear_weight(&w, n, k);
        let run = |kernel| {
            let mut y = vec![0f32; m * n];
            unsafe {
                matmul_packed(
                    kernel,
                    m,
                    n,
                    y.as_mut_ptr(),
                    1,
                    n as isize,
                    false,
                    x.as_ptr(),
                    1,
                    k as isize,
                    &packed,
                    1.0,
                    1.0,
                    true,
                )
            };
            y
        };
        let (a, b) = (run(kernels[0]), run(kernels[1]));
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-4, "kernels differ by {worst}");
    }

    #[test]
    fn two_threads_use_tiles_at_once() {
        if !features().amx {
            eprintln!("no AMX here");
            return;
        }
        // Different shapes per thread, each repeated, each checked: tile state is per thread,
        // so neither may see the other's configuration or data.
        let threads: Vec<_> = [(70usize, 50usize, 200usize), (33, 129, 65)]
            .into_iter()
            .map(|(m, n, k)| {
                std::thread::spawn(move || {
                    for _ in 0..20 {
                        check(Compute::Bf16(Kernel::Amx), m, n, k, Rows, Cols, true, false);
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().expect("tile thread panicked");
        }
    }
}
