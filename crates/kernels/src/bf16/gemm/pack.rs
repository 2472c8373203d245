//! Packing into the kernels' layout: the rhs once ([`PackedB`], weights) or per call, the lhs
//! per call, both rounded to bf16.

use rayon::prelude::*;

use super::layout::{to_bf16, Line, KB, LINES, MR, NR, PAIR_INTERLEAVE, ZERO_LINE};
use crate::precision::features;
use crate::simd::with_best_simd;

/// A right-hand side `[K, N]` in bf16, packed for the kernels.
#[derive(Debug, Clone)]
pub struct PackedB {
    pub(super) lines: Vec<Line>,
    pub(super) k: usize,
    pub(super) n: usize,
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

    pub(super) fn kblocks(&self) -> usize {
        self.k.div_ceil(KB)
    }
}

/// Packs B into `lines` (resized; every line is written, padding with zeros).
pub(super) unsafe fn pack_b_into(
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
    *OK.get_or_init(|| features().avx512_bf16 && std::is_x86_feature_detected!("avx512bw"))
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
    // Lower half row 0, upper half row 1.
    let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(
        _mm512_loadu_ps(r1),
        _mm512_loadu_ps(r0),
    ));
    let idx = _mm512_loadu_si512(PAIR_INTERLEAVE.as_ptr() as *const __m512i);
    _mm512_store_si512(
        line.0.as_mut_ptr() as *mut __m512i,
        _mm512_permutexvar_epi16(idx, both),
    );
}

/// Packs the lhs `scale * A[i, p]` with `A[i, p] = src[i * rs + p * cs]` (`m x k`) into
/// `lines`, in parallel when asked.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn pack_a_into(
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
    // Every line is written below (the rows past `m` and the k tails as zeros), so the reused
    // buffer is not cleared first: zeroing all of it on every call cost as much as a pass of
    // the packing itself.
    let len = panels * kblocks * LINES;
    lines.truncate(len);
    lines.resize(len, ZERO_LINE);
    let src = SendConst(src);
    let pack_panel = move |pi: usize, panel: &mut [Line]| {
        let src = src.get();
        for r in 0..MR {
            let i = pi * MR + r;
            if i >= m {
                for kb in 0..kblocks {
                    panel[kb * LINES + r] = ZERO_LINE;
                }
                continue;
            }
            let row = src.offset(i as isize * rs);
            for kb in 0..kblocks {
                let line = &mut panel[kb * LINES + r].0;
                let p0 = kb * KB;
                let len = KB.min(k - p0);
                line[len..].fill(0);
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

/// Rounds `src` to bf16 into `dst` (as long as `src`), as [`to_bf16`] does.
pub fn round_into(src: &[f32], dst: &mut [u16]) {
    // SAFETY: the same memory, only ever written with initialised values.
    let dst = unsafe { &mut *(dst as *mut [u16] as *mut [std::mem::MaybeUninit<u16>]) };
    round_into_uninit(src, dst)
}

/// [`round_into`] memory not yet written.
pub fn round_into_uninit(src: &[f32], dst: &mut [std::mem::MaybeUninit<u16>]) {
    assert_eq!(
        src.len(),
        dst.len(),
        "bf16 rounding: buffers of different lengths"
    );
    with_best_simd!(for (d, v) in dst.iter_mut().zip(src) {
        *d = std::mem::MaybeUninit::new(to_bf16(*v));
    })
}

/// Rounds up to 32 contiguous f32 into the start of one line.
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
