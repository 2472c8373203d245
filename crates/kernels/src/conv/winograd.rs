//! 3x3 "same" convolution by Winograd F(2x2, 3x3), and the transform of its weights.

use candle_core::{CpuStorage, Shape, Tensor};
use rayon::prelude::*;

use crate::bf16::{self, PackedB};
use crate::cpu::{CResult, F32Inputs, F32Kernel, SendPtr};
use crate::packed::PackedCache;
use crate::precision::{Compute, Kernel};
use crate::simd::with_best_simd;

/// `U = G g G^T` for every (c_out, c_in) pair, with G = [[1,0,0],[.5,.5,.5],[.5,-.5,.5],[0,0,1]],
/// stored `[16, C_in, C_out]` so that each of the 16 products is one GEMM.
pub(super) fn winograd_weights(weight: &Tensor) -> CResult<Tensor> {
    let (co, ci, _, _) = weight.dims4()?;
    let g = weight.flatten_all()?.to_vec1::<f32>()?;
    let mut u = vec![0f32; 16 * ci * co];
    let transform = |a: f32, b: f32, c: f32| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
    for o in 0..co {
        for i in 0..ci {
            let k = &g[(o * ci + i) * 9..(o * ci + i + 1) * 9];
            // Rows of G g (4 x 3), then G applied to each of them as columns.
            let cols: Vec<[f32; 4]> = (0..3)
                .map(|c| transform(k[c], k[3 + c], k[6 + c]))
                .collect();
            for r in 0..4 {
                let row = transform(cols[0][r], cols[1][r], cols[2][r]);
                for (c, v) in row.iter().enumerate() {
                    u[((r * 4 + c) * ci + i) * co + o] = *v;
                }
            }
        }
    }
    Tensor::from_vec(u, (16, ci, co), weight.device())
}

/// Row `r` of `B^T x` over channel vectors, B^T = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]].
#[inline(always)]
fn combine(dst: &mut [f32], r: usize, x0: &[f32], x1: &[f32], x2: &[f32], x3: &[f32]) {
    let it = dst.iter_mut().zip(x0.iter().zip(x1)).zip(x2.iter().zip(x3));
    match r {
        0 => it.for_each(|((d, (a, _)), (c, _))| *d = a - c),
        1 => it.for_each(|((d, (_, b)), (c, _))| *d = b + c),
        2 => it.for_each(|((d, (_, b)), (c, _))| *d = c - b),
        _ => it.for_each(|((d, (_, b)), (_, e))| *d = b - e),
    }
}

/// Row `a` of `A^T x` over channel vectors, A^T = [[1, 1, 1, 0], [0, 1, -1, -1]].
#[inline(always)]
fn inverse(dst: &mut [f32], a: usize, x0: &[f32], x1: &[f32], x2: &[f32], x3: &[f32]) {
    let it = dst.iter_mut().zip(x0.iter().zip(x1)).zip(x2.iter().zip(x3));
    match a {
        0 => it.for_each(|((d, (p, q)), (r, _))| *d = p + q + r),
        _ => it.for_each(|((d, (_, q)), (r, s))| *d = q - r - s),
    }
}

/// 3x3 "same" convolution by Winograd F(2x2, 3x3): per 2x2 output tile, the 4x4 input patch is
/// transformed (`B^T d B`), multiplied elementwise by `U` and summed over input channels (16
/// GEMMs over a block of tiles), then transformed back (`A^T M A`). 2.25x fewer multiplies than
/// direct convolution; channel-last data makes every transform a vector loop over channels.
pub(super) struct WinogradOp<'a> {
    pub(super) compute: Compute,
    /// The 16 `U[e]` (`[C_in, C_out]`) in bf16.
    pub(super) packed: &'a PackedCache,
}

/// Tiles per work item: large enough for efficient GEMMs, small enough for the cache.
const WINOGRAD_TILES: usize = 256;

/// The shapes of one Winograd convolution: the image, its grid of 2x2 output tiles, and the
/// zero-padded copy of the input that the tiles' 4x4 patches are read from.
#[derive(Clone, Copy)]
struct TileGrid {
    h: usize,
    wd: usize,
    ci: usize,
    co: usize,
    /// Tile rows and tile columns.
    th: usize,
    tw: usize,
    /// Height and width of the padded input.
    hp: usize,
    wp: usize,
}

impl TileGrid {
    fn new(h: usize, wd: usize, ci: usize, co: usize) -> Self {
        let (th, tw) = (h.div_ceil(2), wd.div_ceil(2));
        // Padded so that every tile's 4x4 patch is inside: 1 before, up to 2 after.
        let (hp, wp) = (2 * th + 2, 2 * tw + 2);
        Self {
            h,
            wd,
            ci,
            co,
            th,
            tw,
            hp,
            wp,
        }
    }

    /// Elements of one padded image.
    fn img_len(&self) -> usize {
        self.hp * self.wp * self.ci
    }
}

/// One work item: `nt` consecutive tiles of image `img`, from tile `t0` (row-major over the
/// tile grid).
#[derive(Clone, Copy)]
struct TileBlock {
    img: usize,
    t0: usize,
    nt: usize,
}

impl F32Kernel<3> for WinogradOp<'_> {
    const NAME: &'static str = "unidwm-conv3x3-winograd-nhwc";
    const INPUTS: [&'static str; 3] = ["conv input", "winograd weight", "conv bias"];

    fn forward(&self, [(x, l1), (u, l2), (bias, _)]: F32Inputs<3>) -> CResult<(CpuStorage, Shape)> {
        let (n, h, wd, ci) = l1.shape().dims4()?;
        let co = bias.len();
        if l2.dims() != [16, ci, co] {
            candle_core::bail!(
                "winograd conv: weight {:?} for {ci} input channels",
                l2.dims()
            );
        }
        let grid = TileGrid::new(h, wd, ci, co);
        let padded = pad_for_tiles(x, n, &grid);
        let packed = self.packed_weights(u, ci, co);
        let tiles = grid.th * grid.tw;
        let blocks_per_img = tiles.div_ceil(WINOGRAD_TILES);
        let mut out = vec![0f32; n * h * wd * co];
        let out_ptr = SendPtr(out.as_mut_ptr());
        (0..n * blocks_per_img).into_par_iter().for_each_init(
            || {
                (
                    vec![0f32; 16 * WINOGRAD_TILES * ci],
                    vec![0f32; 16 * WINOGRAD_TILES * co],
                )
            },
            |(v, m), task| {
                let (img, bi) = (task / blocks_per_img, task % blocks_per_img);
                let t0 = bi * WINOGRAD_TILES;
                let block = TileBlock {
                    img,
                    t0,
                    nt: WINOGRAD_TILES.min(tiles - t0),
                };
                let src = &padded[img * grid.img_len()..(img + 1) * grid.img_len()];
                transform_input(&grid, block, src, v);
                multiply_transformed(&grid, block.nt, u, packed, v, m);
                // SAFETY: each output pixel belongs to exactly one tile, so to one block.
                unsafe { transform_output(&grid, block, m, bias, out_ptr) };
            },
        );
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, h, wd, co])))
    }
}

impl WinogradOp<'_> {
    /// Under bf16, the kernel and the 16 `U[e]` packed (once, on first use); `None` under f32
    /// and int8 (convolutions stay f32 under int8).
    fn packed_weights(&self, u: &[f32], ci: usize, co: usize) -> Option<(Kernel, &[PackedB])> {
        match self.compute {
            Compute::F32 | Compute::Int8 { .. } => None,
            Compute::Bf16(kernel) => Some((
                kernel,
                self.packed.get_or_pack(|| {
                    (0..16)
                        // SAFETY: U[e] is the contiguous [ci, co] slab e of `u` (its
                        // shape checked by `cpu_fwd`).
                        .map(|e| unsafe {
                            PackedB::pack(ci, co, u.as_ptr().add(e * ci * co), co as isize, 1)
                        })
                        .collect()
                }),
            )),
        }
    }
}

/// `[N, hp, wp, C_in]`: the input with its zero border ([`TileGrid`]).
fn pad_for_tiles(x: &[f32], n: usize, grid: &TileGrid) -> Vec<f32> {
    let TileGrid {
        h, wd, ci, hp, wp, ..
    } = *grid;
    let mut padded = vec![0f32; n * grid.img_len()];
    padded
        .par_chunks_mut(wp * ci)
        .enumerate()
        .for_each(|(r, row)| {
            let (img, y) = (r / hp, r % hp);
            if y == 0 || y > h {
                return;
            }
            let src = &x[(img * h + y - 1) * wd * ci..(img * h + y) * wd * ci];
            row[ci..(wd + 1) * ci].copy_from_slice(src);
        });
    padded
}

/// V[e][t][c] = (B^T d B)[e] for tile t, vectorised over channels.
fn transform_input(grid: &TileGrid, block: TileBlock, src: &[f32], v: &mut [f32]) {
    let TileGrid { ci, tw, wp, .. } = *grid;
    let TileBlock { t0, nt, .. } = block;
    with_best_simd!({
        let mut rows = vec![0f32; 16 * ci];
        for t in 0..nt {
            let (ty, tx) = ((t0 + t) / tw, (t0 + t) % tw);
            let patch: [&[f32]; 16] = std::array::from_fn(|i| {
                let o = ((2 * ty + i / 4) * wp + 2 * tx + i % 4) * ci;
                &src[o..o + ci]
            });
            // Rows: B^T d, rows[r * 4 + c].
            for c in 0..4 {
                let (d0, d1, d2, d3) = (patch[c], patch[4 + c], patch[8 + c], patch[12 + c]);
                for r in 0..4 {
                    let dst = &mut rows[(r * 4 + c) * ci..(r * 4 + c + 1) * ci];
                    combine(dst, r, d0, d1, d2, d3);
                }
            }
            // Columns: (B^T d) B, into V.
            for r in 0..4 {
                let e: [&[f32]; 4] =
                    std::array::from_fn(|c| &rows[(r * 4 + c) * ci..(r * 4 + c + 1) * ci]);
                for c in 0..4 {
                    let o = ((r * 4 + c) * nt + t) * ci;
                    combine(&mut v[o..o + ci], c, e[0], e[1], e[2], e[3]);
                }
            }
        }
    });
}

/// `M[e] = V[e] U[e]` for the 16 transformed positions `e`: the sum over input channels, one
/// single-threaded GEMM each.
fn multiply_transformed(
    grid: &TileGrid,
    nt: usize,
    u: &[f32],
    packed: Option<(Kernel, &[PackedB])>,
    v: &[f32],
    m: &mut [f32],
) {
    let TileGrid { ci, co, .. } = *grid;
    for e in 0..16 {
        if let Some((kernel, packed)) = packed {
            bf16::gemm::matmul_packed_row_major(
                kernel,
                (nt, co),
                &mut m[e * nt * co..(e + 1) * nt * co],
                false,
                &v[e * nt * ci..(e + 1) * nt * ci],
                &packed[e],
                false,
            );
            continue;
        }
        // SAFETY: V[e] is [nt, ci], U[e] is [ci, co], M[e] is [nt, co], all
        // contiguous row-major inside their buffers.
        unsafe {
            gemm::gemm(
                nt,
                co,
                ci,
                m.as_mut_ptr().add(e * nt * co),
                1,
                co as isize,
                false,
                v.as_ptr().add(e * nt * ci),
                1,
                ci as isize,
                u.as_ptr().add(e * ci * co),
                1,
                co as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
}

/// Y = A^T M A (+ bias), A^T = [[1, 1, 1, 0], [0, 1, -1, -1]], written to the block's output
/// pixels (those inside the image).
///
/// # Safety
/// `out` must point at the `[N, H, W, C_out]` output, and no other thread may write the
/// pixels of this block's tiles meanwhile.
unsafe fn transform_output(
    grid: &TileGrid,
    block: TileBlock,
    m: &[f32],
    bias: &[f32],
    out: SendPtr,
) {
    let TileGrid { h, wd, co, tw, .. } = *grid;
    let TileBlock { img, t0, nt } = block;
    with_best_simd!({
        let mut rows = vec![0f32; 8 * co];
        let mut y = vec![0f32; co];
        for t in 0..nt {
            let (ty, tx) = ((t0 + t) / tw, (t0 + t) % tw);
            let me: [&[f32]; 16] =
                std::array::from_fn(|e| &m[(e * nt + t) * co..(e * nt + t + 1) * co]);
            // Rows: A^T M, rows[a * 4 + c].
            for c in 0..4 {
                for a in 0..2 {
                    let dst = &mut rows[(a * 4 + c) * co..(a * 4 + c + 1) * co];
                    inverse(dst, a, me[c], me[4 + c], me[8 + c], me[12 + c]);
                }
            }
            for a in 0..2 {
                let r: [&[f32]; 4] =
                    std::array::from_fn(|c| &rows[(a * 4 + c) * co..(a * 4 + c + 1) * co]);
                for b in 0..2 {
                    let (oy, ox) = (2 * ty + a, 2 * tx + b);
                    if oy >= h || ox >= wd {
                        continue;
                    }
                    inverse(&mut y, b, r[0], r[1], r[2], r[3]);
                    y.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
                    let o = ((img * h + oy) * wd + ox) * co;
                    // SAFETY: each output pixel belongs to exactly one tile (caller).
                    // (`with_best_simd!` may already be an unsafe context.)
                    #[allow(unused_unsafe)]
                    unsafe {
                        std::ptr::copy_nonoverlapping(y.as_ptr(), out.get().add(o), co)
                    };
                }
            }
        }
    });
}
