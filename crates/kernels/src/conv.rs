//! Convolutions on channel-last (`[N, H, W, C]`) f32 tensors, with CPU kernels for the cases
//! where Candle's generic path is slow:
//!
//! * [`Conv2d`]: dense k x k convolution (stride 1, "same" padding) as k GEMMs over a padded
//!   copy of the input, without an im2col buffer: in channel-last layout the k taps of one
//!   kernel row are contiguous in memory, so each kernel row is one GEMM with K = k * C_in whose
//!   left-hand rows overlap. A 1x1 convolution is a single GEMM ([`ops::linear`]).
//! * [`DepthwiseConv2d`]: groups == channels. Candle's grouped convolution runs one convolution
//!   per group (thousands of calls for GLUMBConv); here every output pixel is a vectorised
//!   multiply-add over all channels, rows split over threads.
//! * [`GroupedPointwise`]: a grouped 1x1 convolution as one small GEMM per group.
//!
//! Every layer also runs through ordinary Candle operations (NCHW `conv2d`) when the fast path
//! does not apply (another device or dtype); that path is the reference the kernels are tested
//! against.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::bf16::{self, Compute, PackedB, PackedCache};
use crate::ops::{self, f32_slice, fast_path, with_best_simd, SendPtr};

type CResult<T> = candle_core::Result<T>;

fn nhwc_to_nchw(x: &Tensor) -> CResult<Tensor> {
    x.permute((0, 3, 1, 2))?.contiguous()
}

fn nchw_to_nhwc(x: &Tensor) -> CResult<Tensor> {
    x.permute((0, 2, 3, 1))?.contiguous()
}

/// Dense 2D convolution with "same" padding (`k / 2`) on channel-last tensors.
#[derive(Debug, Clone)]
pub struct Conv2d {
    form: ConvForm,
    bias: Tensor,
    kernel: usize,
    stride: usize,
    out_channels: usize,
    /// The precision its GEMMs run at.
    compute: Compute,
    /// The GEMM weights in bf16, packed on first use under bf16 compute.
    packed: PackedCache,
}

/// The weight, prepared once for the kernel that will run it.
#[derive(Debug, Clone)]
enum ConvForm {
    /// PyTorch's `[C_out, C_in, k, k]`, run by Candle's conv2d (strided convolutions, devices
    /// and dtypes without a fast kernel).
    Torch(Tensor),
    /// k = 1: `[C_out, C_in]`, a linear layer over channels.
    Linear(Tensor),
    /// k = 3: Winograd F(2x2, 3x3) weights `U = G g G^T`, `[16, C_in, C_out]`.
    Winograd(Tensor),
    /// Other k: `[k, k * C_in, C_out]`; row `dx * C_in + c` of slab `dy` is `w[:, c, dy, dx]`.
    Rows(Tensor),
}

/// `U = G g G^T` for every (c_out, c_in) pair, with G = [[1,0,0],[.5,.5,.5],[.5,-.5,.5],[0,0,1]],
/// stored `[16, C_in, C_out]` so that each of the 16 products is one GEMM.
fn winograd_weights(weight: &Tensor) -> CResult<Tensor> {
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

impl Conv2d {
    /// From a PyTorch `Conv2d` weight `[C_out, C_in, k, k]` (odd k, padding k / 2).
    /// `compute` is the precision it will run at, fixed here because it decides the weights'
    /// form (Winograd only under f32).
    pub fn from_torch(
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: usize,
        compute: Compute,
    ) -> CResult<Self> {
        let (co, ci, kh, kw) = weight.dims4()?;
        if kh != kw || kh % 2 == 0 || stride == 0 {
            candle_core::bail!("conv2d: only odd square kernels and positive strides supported");
        }
        let bias = match bias {
            Some(b) => b.contiguous()?,
            None => Tensor::zeros(co, weight.dtype(), weight.device())?,
        };
        let form = if stride != 1 || !fast_path(&[weight, &bias]) {
            ConvForm::Torch(weight.contiguous()?)
        } else if kh == 1 {
            ConvForm::Linear(weight.reshape((co, ci))?.contiguous()?)
        } else if kh == 3 && compute == Compute::F32 {
            // Not under bf16: Winograd's transformed operands lose more to bf16 rounding than
            // a direct convolution does (DC-AE decoder error 1.7x autocast's; docs/precision.md).
            ConvForm::Winograd(winograd_weights(weight)?)
        } else {
            ConvForm::Rows(weight.permute((2, 3, 1, 0))?.contiguous()?.reshape((
                kh,
                kw * ci,
                co,
            ))?)
        };
        Ok(Self {
            form,
            bias,
            kernel: kh,
            stride,
            out_channels: co,
            compute,
            packed: PackedCache::default(),
        })
    }

    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// `x`: `[N, H, W, C_in]` -> `[N, H', W', C_out]`.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        let fast = || -> CResult<Tensor> {
            if !fast_path(&[x]) {
                candle_core::bail!("conv2d: weights are prepared for f32 CPU input");
            }
            x.contiguous()
        };
        match &self.form {
            ConvForm::Torch(w) if x.device().is_cpu() && (x.track_op() || w.track_op()) => {
                im2col_conv2d(x, w, &self.bias, self.stride)
            }
            ConvForm::Torch(w) => {
                let y = nhwc_to_nchw(x)?.conv2d(w, self.kernel / 2, self.stride, 1, 1)?;
                let y = y.broadcast_add(&self.bias.reshape((1, self.out_channels, 1, 1))?)?;
                nchw_to_nhwc(&y)
            }
            ConvForm::Linear(w) => {
                ops::linear_cached(x, w, Some(&self.bias), self.compute, Some(&self.packed))
            }
            ConvForm::Winograd(u) => fast()?.apply_op3_no_bwd(
                u,
                &self.bias,
                &WinogradOp {
                    compute: self.compute,
                    packed: &self.packed,
                },
            ),
            ConvForm::Rows(w) => fast()?.apply_op3_no_bwd(
                w,
                &self.bias,
                &ConvSameOp {
                    kernel: self.kernel,
                    compute: self.compute,
                    packed: &self.packed,
                },
            ),
        }
    }
}

/// A "same" convolution of `[N, H, W, C_in]` for training: an im2col kernel (with col2im as
/// its backward pass) and one matmul, both differentiable. Candle's CPU `conv2d` backward runs
/// a direct transposed convolution, and composing im2col from shifted views spends its time in
/// strided copies. Stride `s` keeps every `s`-th output row / column.
fn im2col_conv2d(x: &Tensor, weight: &Tensor, bias: &Tensor, stride: usize) -> CResult<Tensor> {
    let (n, h, w, ci) = x.dims4()?;
    let (co, _, k, _) = weight.dims4()?;
    let cols = x
        .contiguous()?
        .apply_op1(Im2Col { kernel: k })?
        .reshape((n * h * w, k * k * ci))?;
    // [C_out, C_in, k, k] -> [(ky, kx, C_in), C_out], the column order of `cols`.
    let wmat = weight.permute((2, 3, 1, 0))?.reshape((k * k * ci, co))?;
    let y = cols
        .matmul(&wmat)?
        .broadcast_add(bias)?
        .reshape((n, h, w, co))?;
    if stride == 1 {
        return Ok(y);
    }
    let keep = |len: usize| -> CResult<Tensor> {
        let idx: Vec<u32> = (0..len).step_by(stride).map(|i| i as u32).collect();
        Tensor::new(idx.as_slice(), x.device())
    };
    y.index_select(&keep(h)?, 1)?.index_select(&keep(w)?, 2)
}

/// `[N, H, W, C]` -> `[N, H, W, k*k*C]`: for each pixel, its `k x k` zero-padded neighbourhood
/// (tap-major, channels inner).
#[derive(Clone, Copy)]
struct Im2Col {
    kernel: usize,
}

/// The adjoint of [`Im2Col`]: sums each tap's columns back onto the pixel it was read from.
#[derive(Clone, Copy)]
struct Col2Im {
    kernel: usize,
}

impl candle_core::CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "unidwm-im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, "im2col input")?;
        let (n, h, w, c) = layout.shape().dims4()?;
        let k = self.kernel;
        let p = (k / 2) as isize;
        let row = w * k * k * c;
        let mut out = vec![0f32; n * h * row];
        out.par_chunks_mut(row).enumerate().for_each(|(ny, dst)| {
            let (img, y) = (ny / h, ny % h);
            for dy in 0..k {
                let sy = y as isize + dy as isize - p;
                if sy < 0 || sy >= h as isize {
                    continue;
                }
                let src_row = &x[(img * h + sy as usize) * w * c..][..w * c];
                for xo in 0..w {
                    for dx in 0..k {
                        let sx = xo as isize + dx as isize - p;
                        if sx < 0 || sx >= w as isize {
                            continue;
                        }
                        let o = (xo * k * k + dy * k + dx) * c;
                        dst[o..o + c].copy_from_slice(&src_row[sx as usize * c..][..c]);
                    }
                }
            }
        });
        Ok((
            CpuStorage::F32(out),
            Shape::from_dims(&[n, h, w, k * k * c]),
        ))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Col2Im {
            kernel: self.kernel,
        })?))
    }
}

impl candle_core::CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "unidwm-col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let cols = f32_slice(storage, layout, "col2im input")?;
        let (n, h, w, kkc) = layout.shape().dims4()?;
        let k = self.kernel;
        let c = kkc / (k * k);
        let p = (k / 2) as isize;
        let mut out = vec![0f32; n * h * w * c];
        // Each output row gathers from the k input rows that read it (no write conflicts).
        out.par_chunks_mut(w * c).enumerate().for_each(|(ny, dst)| {
            let (img, sy) = (ny / h, ny % h);
            for dy in 0..k {
                let y = sy as isize - dy as isize + p;
                if y < 0 || y >= h as isize {
                    continue;
                }
                let src_row = &cols[(img * h + y as usize) * w * kkc..][..w * kkc];
                for dx in 0..k {
                    for sx in 0..w {
                        let xo = sx as isize - dx as isize + p;
                        if xo < 0 || xo >= w as isize {
                            continue;
                        }
                        let o = (xo as usize * k * k + dy * k + dx) * c;
                        for (d, s) in dst[sx * c..][..c].iter_mut().zip(&src_row[o..o + c]) {
                            *d += s;
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, h, w, c])))
    }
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
struct WinogradOp<'a> {
    compute: Compute,
    /// The 16 `U[e]` (`[C_in, C_out]`) in bf16.
    packed: &'a PackedCache,
}

/// Tiles per work item: large enough for efficient GEMMs, small enough for the cache.
const WINOGRAD_TILES: usize = 256;

impl CustomOp3 for WinogradOp<'_> {
    fn name(&self) -> &'static str {
        "unidwm-conv3x3-winograd-nhwc"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "conv input")?;
        let u = f32_slice(s2, l2, "winograd weight")?;
        let bias = f32_slice(s3, l3, "conv bias")?;
        let (n, h, wd, ci) = l1.shape().dims4()?;
        let co = bias.len();
        if l2.dims() != [16, ci, co] {
            candle_core::bail!(
                "winograd conv: weight {:?} for {ci} input channels",
                l2.dims()
            );
        }
        let (th, tw) = (h.div_ceil(2), wd.div_ceil(2));
        // Padded so that every tile's 4x4 patch is inside: 1 before, up to 2 after.
        let (hp, wp) = (2 * th + 2, 2 * tw + 2);
        let img_len = hp * wp * ci;
        let mut padded = vec![0f32; n * img_len];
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
        let packed = match self.compute {
            Compute::F32 => None,
            Compute::Bf16(kernel) => Some((
                kernel,
                self.packed.get_or_pack(|| {
                    (0..16)
                        // SAFETY: U[e] is the contiguous [ci, co] slab e of `u` (checked above).
                        .map(|e| unsafe {
                            PackedB::pack(ci, co, u.as_ptr().add(e * ci * co), co as isize, 1)
                        })
                        .collect()
                }),
            )),
        };
        let tiles = th * tw;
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
                let nt = WINOGRAD_TILES.min(tiles - t0);
                let src = &padded[img * img_len..(img + 1) * img_len];
                // V[e][t][c] = (B^T d B)[e] for tile t, vectorised over channels.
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
                            let (d0, d1, d2, d3) =
                                (patch[c], patch[4 + c], patch[8 + c], patch[12 + c]);
                            for r in 0..4 {
                                let dst = &mut rows[(r * 4 + c) * ci..(r * 4 + c + 1) * ci];
                                combine(dst, r, d0, d1, d2, d3);
                            }
                        }
                        // Columns: (B^T d) B, into V.
                        for r in 0..4 {
                            let e: [&[f32]; 4] = std::array::from_fn(|c| {
                                &rows[(r * 4 + c) * ci..(r * 4 + c + 1) * ci]
                            });
                            for c in 0..4 {
                                let o = ((r * 4 + c) * nt + t) * ci;
                                combine(&mut v[o..o + ci], c, e[0], e[1], e[2], e[3]);
                            }
                        }
                    }
                });
                for e in 0..16 {
                    // SAFETY: V[e] is [nt, ci], U[e] is [ci, co], M[e] is [nt, co], all
                    // contiguous row-major inside their buffers.
                    if let Some((kernel, packed)) = packed {
                        unsafe {
                            bf16::gemm::matmul_packed(
                                kernel,
                                nt,
                                co,
                                m.as_mut_ptr().add(e * nt * co),
                                1,
                                co as isize,
                                false,
                                v.as_ptr().add(e * nt * ci),
                                1,
                                ci as isize,
                                &packed[e],
                                0.0,
                                1.0,
                                false,
                            );
                        }
                        continue;
                    }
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
                // Y = A^T M A (+ bias), A^T = [[1, 1, 1, 0], [0, 1, -1, -1]].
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
                            let r: [&[f32]; 4] = std::array::from_fn(|c| {
                                &rows[(a * 4 + c) * co..(a * 4 + c + 1) * co]
                            });
                            for b in 0..2 {
                                let (oy, ox) = (2 * ty + a, 2 * tx + b);
                                if oy >= h || ox >= wd {
                                    continue;
                                }
                                inverse(&mut y, b, r[0], r[1], r[2], r[3]);
                                y.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
                                let o = ((img * h + oy) * wd + ox) * co;
                                // SAFETY: each output pixel belongs to exactly one tile.
                                // (`with_best_simd!` may already be an unsafe context.)
                                #[allow(unused_unsafe)]
                                unsafe {
                                    std::ptr::copy_nonoverlapping(
                                        y.as_ptr(),
                                        out_ptr.get().add(o),
                                        co,
                                    )
                                };
                            }
                        }
                    }
                });
            },
        );
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, h, wd, co])))
    }
}

struct ConvSameOp<'a> {
    kernel: usize,
    compute: Compute,
    /// The k kernel-row slabs (`[k * C_in, C_out]`) in bf16.
    packed: &'a PackedCache,
}

impl CustomOp3 for ConvSameOp<'_> {
    fn name(&self) -> &'static str {
        "unidwm-conv2d-nhwc"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "conv input")?;
        let w = f32_slice(s2, l2, "conv weight")?;
        let bias = f32_slice(s3, l3, "conv bias")?;
        let (n, h, wd, ci) = l1.shape().dims4()?;
        let co = bias.len();
        let k = self.kernel;
        let p = k / 2;
        let (hp, wp) = (h + 2 * p, wd + 2 * p);
        // The last kernel row of the last extended output row reads k - 1 pixels past the
        // padded image.
        let img_len = (hp * wp + k - 1) * ci;
        let mut padded = vec![0f32; n * img_len];
        for img in 0..n {
            let src = &x[img * h * wd * ci..(img + 1) * h * wd * ci];
            let dst = &mut padded[img * img_len..img * img_len + hp * wp * ci];
            dst.par_chunks_mut(wp * ci)
                .enumerate()
                .for_each(|(y, row)| {
                    if y < p || y >= h + p {
                        return;
                    }
                    let s = &src[(y - p) * wd * ci..(y - p + 1) * wd * ci];
                    row[p * ci..(p + wd) * ci].copy_from_slice(s);
                });
        }
        // The output over the padded width ("extended" rows q = y * wp + x; columns x >= W are
        // discarded), in blocks of rows small enough to stay in L2 while the k GEMMs
        // accumulate into them; one single-threaded GEMM chain per block and thread.
        let packed = match self.compute {
            Compute::F32 => None,
            Compute::Bf16(kernel) => Some((
                kernel,
                self.packed.get_or_pack(|| {
                    (0..k)
                        // SAFETY: slab dy is the contiguous [k * ci, co] block dy of `w`.
                        .map(|dy| unsafe {
                            PackedB::pack(
                                k * ci,
                                co,
                                w.as_ptr().add(dy * k * ci * co),
                                co as isize,
                                1,
                            )
                        })
                        .collect()
                }),
            )),
        };
        let ext_rows = h * wp;
        let block = (128 * 1024 / co.max(1)).clamp(64, 1024);
        let blocks_per_img = ext_rows.div_ceil(block);
        let mut out = vec![0f32; n * h * wd * co];
        let out_ptr = SendPtr(out.as_mut_ptr());
        (0..n * blocks_per_img).into_par_iter().for_each_init(
            || vec![0f32; block * co],
            |acc, task| {
                let (img, bi) = (task / blocks_per_img, task % blocks_per_img);
                let q0 = bi * block;
                let m = block.min(ext_rows - q0);
                let acc = &mut acc[..m * co];
                acc.chunks_exact_mut(co)
                    .for_each(|r| r.copy_from_slice(bias));
                let base = &padded[img * img_len..(img + 1) * img_len];
                for dy in 0..k {
                    // SAFETY: lhs rows q0..q0+m start at (q + dy * wp) * ci and span k * ci
                    // elements, all within the image's padded buffer (see `img_len`); rhs is
                    // the [k*ci, co] slab dy of `w`; dst is the local [m, co] block.
                    if let Some((kernel, packed)) = packed {
                        unsafe {
                            bf16::gemm::matmul_packed(
                                kernel,
                                m,
                                co,
                                acc.as_mut_ptr(),
                                1,
                                co as isize,
                                true,
                                base.as_ptr().add((q0 + dy * wp) * ci),
                                1,
                                ci as isize,
                                &packed[dy],
                                1.0,
                                1.0,
                                false,
                            );
                        }
                        continue;
                    }
                    unsafe {
                        gemm::gemm(
                            m,
                            co,
                            k * ci,
                            acc.as_mut_ptr(),
                            1,
                            co as isize,
                            true,
                            base.as_ptr().add((q0 + dy * wp) * ci),
                            1,
                            ci as isize,
                            w.as_ptr().add(dy * k * ci * co),
                            1,
                            co as isize,
                            1.0,
                            1.0,
                            false,
                            false,
                            false,
                            gemm::Parallelism::None,
                        );
                    }
                }
                for (r, row) in acc.chunks_exact(co).enumerate() {
                    let q = q0 + r;
                    let (y, xx) = (q / wp, q % wp);
                    if xx < wd {
                        let o = ((img * h + y) * wd + xx) * co;
                        // SAFETY: each valid (img, y, x) belongs to exactly one block.
                        unsafe {
                            std::ptr::copy_nonoverlapping(row.as_ptr(), out_ptr.get().add(o), co)
                        };
                    }
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, h, wd, co])))
    }
}

/// Depthwise convolution (groups == channels), "same" padding, on channel-last tensors.
#[derive(Debug, Clone)]
pub struct DepthwiseConv2d {
    /// `[k * k, C]`: tap-major so that each tap's weights are contiguous over channels.
    weight: Tensor,
    bias: Option<Tensor>,
    kernel: usize,
}

impl DepthwiseConv2d {
    /// From a PyTorch depthwise `Conv2d` weight `[C, 1, k, k]` (odd k, padding k / 2).
    pub fn from_torch(weight: &Tensor, bias: Option<&Tensor>) -> CResult<Self> {
        let (c, one, kh, kw) = weight.dims4()?;
        if one != 1 || kh != kw || kh % 2 == 0 {
            candle_core::bail!("depthwise conv2d: expected a [C, 1, k, k] weight with odd k");
        }
        let weight = weight.reshape((c, kh * kw))?.t()?.contiguous()?;
        Ok(Self {
            weight,
            bias: bias.cloned(),
            kernel: kh,
        })
    }

    fn channels(&self) -> usize {
        self.weight.dims()[1]
    }

    /// Candle's grouped NCHW convolution (one convolution per channel).
    pub fn forward_reference(&self, x: &Tensor) -> CResult<Tensor> {
        let (c, k) = (self.channels(), self.kernel);
        let w = self.weight.t()?.reshape((c, 1, k, k))?;
        let y = nhwc_to_nchw(x)?.conv2d(&w, k / 2, 1, 1, c)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, c, 1, 1))?)?,
            None => y,
        };
        nchw_to_nhwc(&y)
    }

    /// `x`: `[N, H, W, C]` -> `[N, H, W, C]`.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        let mut all = vec![x, &self.weight];
        all.extend(self.bias.as_ref());
        if !fast_path(&all) {
            return self.forward_reference(x);
        }
        let bias = match &self.bias {
            Some(b) => b.contiguous()?,
            None => Tensor::zeros(self.channels(), DType::F32, x.device())?,
        };
        x.contiguous()?.apply_op3_no_bwd(
            &self.weight,
            &bias,
            &DepthwiseOp {
                kernel: self.kernel,
            },
        )
    }
}

struct DepthwiseOp {
    kernel: usize,
}

impl CustomOp3 for DepthwiseOp {
    fn name(&self) -> &'static str {
        "unidwm-depthwise-conv2d-nhwc"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "depthwise input")?;
        let w = f32_slice(s2, l2, "depthwise weight")?;
        let bias = f32_slice(s3, l3, "depthwise bias")?;
        let (n, h, wd, c) = l1.shape().dims4()?;
        let k = self.kernel;
        let p = k / 2;
        let mut out = vec![0f32; n * h * wd * c];
        // One task per output row; each output pixel accumulates its k * k taps over all
        // channels (contiguous in this layout, so the inner loop is a vector FMA).
        out.par_chunks_mut(wd * c)
            .enumerate()
            .for_each(|(row_index, out_row)| {
                let (img, y) = (row_index / h, row_index % h);
                let src = &x[img * h * wd * c..(img + 1) * h * wd * c];
                with_best_simd!(for (xo, o) in out_row.chunks_exact_mut(c).enumerate() {
                    o.copy_from_slice(bias);
                    for dy in 0..k {
                        let iy = y + dy;
                        if iy < p || iy >= h + p {
                            continue;
                        }
                        let iy = iy - p;
                        for dx in 0..k {
                            let ix = xo + dx;
                            if ix < p || ix >= wd + p {
                                continue;
                            }
                            let ix = ix - p;
                            let inp = &src[(iy * wd + ix) * c..(iy * wd + ix + 1) * c];
                            let tap = &w[(dy * k + dx) * c..(dy * k + dx + 1) * c];
                            for ((o, i), t) in o.iter_mut().zip(inp).zip(tap) {
                                *o = i.mul_add(*t, *o);
                            }
                        }
                    }
                })
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Grouped 1x1 convolution without bias on channel-last tensors: each of `groups` blocks of
/// channels gets its own `[C_out/g, C_in/g]` matrix.
#[derive(Debug, Clone)]
pub struct GroupedPointwise {
    /// PyTorch layout `[C_out, C_in / groups]`.
    weight: Tensor,
    groups: usize,
    compute: Compute,
}

impl GroupedPointwise {
    /// From a PyTorch `Conv2d(k=1, groups)` weight `[C_out, C_in / groups, 1, 1]`.
    pub fn from_torch(weight: &Tensor, groups: usize, compute: Compute) -> CResult<Self> {
        let (co, cig, kh, kw) = weight.dims4()?;
        if kh != 1 || kw != 1 || groups == 0 || co % groups != 0 {
            candle_core::bail!("grouped pointwise conv: expected a [C_out, C_in/g, 1, 1] weight");
        }
        Ok(Self {
            weight: weight.reshape((co, cig))?.contiguous()?,
            groups,
            compute,
        })
    }

    pub fn forward_reference(&self, x: &Tensor) -> CResult<Tensor> {
        let (co, cig) = self.weight.dims2()?;
        let w = self.weight.reshape((co, cig, 1, 1))?;
        nchw_to_nhwc(&nhwc_to_nchw(x)?.conv2d(&w, 0, 1, 1, self.groups)?)
    }

    /// `x`: `[..., C_in]` -> `[..., C_out]`.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        if !fast_path(&[x, &self.weight]) {
            return self.forward_reference(x);
        }
        x.contiguous()?.apply_op2_no_bwd(
            &self.weight,
            &GroupedPointwiseOp {
                groups: self.groups,
                compute: self.compute,
            },
        )
    }
}

struct GroupedPointwiseOp {
    groups: usize,
    compute: Compute,
}

impl CustomOp2 for GroupedPointwiseOp {
    fn name(&self) -> &'static str {
        "unidwm-grouped-pointwise"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "grouped pointwise input")?;
        let w = f32_slice(s2, l2, "grouped pointwise weight")?;
        let (co, cig) = l2.shape().dims2()?;
        let dims = l1.shape().dims();
        let ci = *dims.last().unwrap_or(&0);
        let g = self.groups;
        if ci != cig * g {
            candle_core::bail!(
                "grouped pointwise: {ci} input channels, expected {}",
                cig * g
            );
        }
        let cog = co / g;
        let rows = x.len() / ci.max(1);
        let mut out = vec![0f32; rows * co];
        let dst = SendPtr(out.as_mut_ptr());
        let compute = self.compute;
        (0..g).into_par_iter().for_each(|gi| {
            // SAFETY: group gi writes only columns gi*cog..(gi+1)*cog of the [rows, co]
            // output; lhs is the [rows, cig] column block of x (row stride ci); rhs is the
            // transpose of the group's [cog, cig] weight block.
            unsafe {
                bf16::matmul(
                    compute,
                    rows,
                    cog,
                    cig,
                    dst.get().add(gi * cog),
                    1,
                    co as isize,
                    false,
                    x.as_ptr().add(gi * cig),
                    1,
                    ci as isize,
                    w.as_ptr().add(gi * cog * cig),
                    cig as isize,
                    1,
                    0.0,
                    1.0,
                    gemm::Parallelism::None,
                );
            }
        });
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().expect("rank >= 1") = co;
        Ok((CpuStorage::F32(out), Shape::from_dims(&out_dims)))
    }
}

/// Channel-last rearrangements with PyTorch's NCHW channel order, for the pixel (un)shuffle
/// blocks and the channel-averaging / repeating shortcuts of DC-AE.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Rearrange {
    /// `[N, H, W, C]` -> `[N, H/f, W/f, C f^2]`, channel `c f^2 + i f + j` = pixel `(f y + i, f x + j)`.
    Unshuffle(usize),
    /// The inverse: `[N, H, W, C f^2]` -> `[N, H f, W f, C]`.
    Shuffle(usize),
    /// `[..., C]` -> `[..., C / g]`: the mean of each run of `g` consecutive channels.
    GroupMean(usize),
    /// `[..., C]` -> `[..., C r]`: every channel repeated `r` times in place.
    RepeatInterleave(usize),
}

impl Rearrange {
    fn out_dims(self, dims: &[usize]) -> CResult<Vec<usize>> {
        let mut d = dims.to_vec();
        let r = d.len();
        match self {
            Rearrange::Unshuffle(f) | Rearrange::Shuffle(f) if r != 4 || f == 0 => {
                candle_core::bail!("pixel (un)shuffle expects [N, H, W, C] and a positive factor")
            }
            Rearrange::Unshuffle(f) => {
                if !d[1].is_multiple_of(f) || !d[2].is_multiple_of(f) {
                    candle_core::bail!("pixel unshuffle: {}x{} not divisible by {f}", d[1], d[2]);
                }
                d[1] /= f;
                d[2] /= f;
                d[3] *= f * f;
            }
            Rearrange::Shuffle(f) => {
                if !d[3].is_multiple_of(f * f) {
                    candle_core::bail!(
                        "pixel shuffle: {} channels not divisible by {}",
                        d[3],
                        f * f
                    );
                }
                d[1] *= f;
                d[2] *= f;
                d[3] /= f * f;
            }
            Rearrange::GroupMean(g) => {
                if g == 0 || r == 0 || !d[r - 1].is_multiple_of(g) {
                    candle_core::bail!("group mean: channels not divisible by {g}");
                }
                d[r - 1] /= g;
            }
            Rearrange::RepeatInterleave(n) => {
                if r == 0 {
                    candle_core::bail!("repeat interleave of a scalar");
                }
                d[r - 1] *= n;
            }
        }
        Ok(d)
    }

    /// The same rearrangement from Candle operations.
    fn reference(self, x: &Tensor) -> CResult<Tensor> {
        match self {
            Rearrange::Unshuffle(f) => {
                let (n, h, w, c) = x.dims4()?;
                x.reshape((n, h / f, f, w / f, f, c))?
                    .permute((0, 1, 3, 5, 2, 4))?
                    .contiguous()?
                    .reshape((n, h / f, w / f, c * f * f))
            }
            Rearrange::Shuffle(f) => {
                let (n, h, w, c) = x.dims4()?;
                let c = c / (f * f);
                x.reshape((n, h, w, c, f, f))?
                    .permute((0, 1, 4, 2, 5, 3))?
                    .contiguous()?
                    .reshape((n, h * f, w * f, c))
            }
            Rearrange::GroupMean(g) => {
                let mut dims = x.dims().to_vec();
                let c = dims.pop().unwrap_or(0);
                dims.extend([c / g, g]);
                x.reshape(dims)?.mean(candle_core::D::Minus1)
            }
            Rearrange::RepeatInterleave(r) => {
                let out_dims = self.out_dims(x.dims())?;
                x.unsqueeze(x.rank())?
                    .repeat(vec![1; x.rank()].into_iter().chain([r]).collect::<Vec<_>>())?
                    .reshape(out_dims)
            }
        }
    }

    fn apply(self, x: &Tensor) -> CResult<Tensor> {
        self.out_dims(x.dims())?;
        if fast_path(&[x]) {
            x.contiguous()?.apply_op1_no_bwd(&self)
        } else if x.device().is_cpu() && x.dtype() == DType::F32 {
            // Training: the same kernel, with its adjoint as the backward pass.
            x.contiguous()?.apply_op1(self)
        } else {
            self.reference(x)
        }
    }

    /// The adjoint rearrangement: `<adjoint(g), x> = <g, self(x)>`.
    fn adjoint(self, grad: &Tensor) -> CResult<Tensor> {
        let grad = grad.contiguous()?;
        match self {
            Rearrange::Unshuffle(f) => grad.apply_op1_no_bwd(&Rearrange::Shuffle(f)),
            Rearrange::Shuffle(f) => grad.apply_op1_no_bwd(&Rearrange::Unshuffle(f)),
            Rearrange::GroupMean(g) => {
                grad.apply_op1_no_bwd(&Rearrange::RepeatInterleave(g))? / g as f64
            }
            Rearrange::RepeatInterleave(r) => {
                grad.apply_op1_no_bwd(&Rearrange::GroupMean(r))? * r as f64
            }
        }
    }
}

impl candle_core::CustomOp1 for Rearrange {
    fn name(&self) -> &'static str {
        "unidwm-channel-last-rearrange"
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        Ok(Some(self.adjoint(grad)?))
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, "rearrange input")?;
        let dims = layout.shape().dims();
        let out_dims = self.out_dims(dims)?;
        let total: usize = out_dims.iter().product();
        let mut out = vec![0f32; total];
        let c_out = *out_dims.last().unwrap_or(&1);
        match *self {
            Rearrange::Unshuffle(f) => {
                let (h, w, c) = (dims[1], dims[2], dims[3]);
                let (ho, wo) = (h / f, w / f);
                // One task per output row (image, y).
                out.par_chunks_mut(wo * c_out)
                    .enumerate()
                    .for_each(|(row, o)| {
                        let (img, y) = (row / ho, row % ho);
                        for xo in 0..wo {
                            let px = &mut o[xo * c_out..(xo + 1) * c_out];
                            for i in 0..f {
                                for j in 0..f {
                                    let src = ((img * h + f * y + i) * w + f * xo + j) * c;
                                    for (ci, v) in x[src..src + c].iter().enumerate() {
                                        px[ci * f * f + i * f + j] = *v;
                                    }
                                }
                            }
                        }
                    });
            }
            Rearrange::Shuffle(f) => {
                let (h, w, cin) = (dims[1], dims[2], dims[3]);
                let (ho, wo) = (h * f, w * f);
                out.par_chunks_mut(wo * c_out)
                    .enumerate()
                    .for_each(|(row, o)| {
                        let (img, yo) = (row / ho, row % ho);
                        let (y, i) = (yo / f, yo % f);
                        for xo in 0..wo {
                            let (xi, j) = (xo / f, xo % f);
                            let src = &x[((img * h + y) * w + xi) * cin..][..cin];
                            for (c, v) in o[xo * c_out..(xo + 1) * c_out].iter_mut().enumerate() {
                                *v = src[c * f * f + i * f + j];
                            }
                        }
                    });
            }
            Rearrange::GroupMean(g) => {
                let c_in = c_out * g;
                let rows_per_task = (16 * 1024 / c_in.max(1)).max(1);
                out.par_chunks_mut(rows_per_task * c_out)
                    .zip(x.par_chunks(rows_per_task * c_in))
                    .for_each(|(o, src)| {
                        for (v, group) in o.iter_mut().zip(src.chunks_exact(g)) {
                            *v = group.iter().sum::<f32>() / g as f32;
                        }
                    });
            }
            Rearrange::RepeatInterleave(r) => {
                let c_in = c_out / r.max(1);
                let rows_per_task = (16 * 1024 / c_out.max(1)).max(1);
                out.par_chunks_mut(rows_per_task * c_out)
                    .zip(x.par_chunks(rows_per_task * c_in))
                    .for_each(|(o, src)| {
                        for (group, v) in o.chunks_exact_mut(r).zip(src) {
                            group.iter_mut().for_each(|d| *d = *v);
                        }
                    });
            }
        }
        Ok((CpuStorage::F32(out), Shape::from_dims(&out_dims)))
    }
}

/// `F.pixel_unshuffle(x, f)` on channel-last data.
pub fn pixel_unshuffle(x: &Tensor, factor: usize) -> CResult<Tensor> {
    Rearrange::Unshuffle(factor).apply(x)
}

/// `F.pixel_shuffle(x, f)` on channel-last data.
pub fn pixel_shuffle(x: &Tensor, factor: usize) -> CResult<Tensor> {
    Rearrange::Shuffle(factor).apply(x)
}

/// `x.unflatten(channel, (-1, g)).mean(g)` on channel-last data.
pub fn channel_group_mean(x: &Tensor, group: usize) -> CResult<Tensor> {
    Rearrange::GroupMean(group).apply(x)
}

/// `x.repeat_interleave(r, dim=channel)` on channel-last data.
pub fn channel_repeat_interleave(x: &Tensor, repeats: usize) -> CResult<Tensor> {
    Rearrange::RepeatInterleave(repeats).apply(x)
}

/// Transposed convolution whose kernel equals its stride, without padding (DPT's x2 / x4
/// resize layers), on channel-last tensors. The k x k output patches of different input pixels
/// do not overlap, so the layer is one GEMM to `C_out k^2` channels and a pixel shuffle.
#[derive(Debug, Clone)]
pub struct PatchConvTranspose2d {
    /// `[C_out k^2, C_in]`; row `c k^2 + i k + j` is `w[:, c, i, j]`, pixel shuffle's order.
    weight: Tensor,
    /// `[C_out k^2]`: each output channel's bias repeated over its k^2 patch positions.
    bias: Option<Tensor>,
    kernel: usize,
    compute: Compute,
    packed: PackedCache,
}

impl PatchConvTranspose2d {
    /// From a PyTorch `ConvTranspose2d` weight `[C_in, C_out, k, k]` with stride k, padding 0.
    pub fn from_torch(weight: &Tensor, bias: Option<&Tensor>, compute: Compute) -> CResult<Self> {
        let (ci, co, kh, kw) = weight.dims4()?;
        if kh != kw || kh == 0 {
            candle_core::bail!("patch conv transpose: only square kernels supported");
        }
        let kk = kh * kw;
        let bias = match bias {
            Some(b) => Some(b.reshape((co, 1))?.broadcast_as((co, kk))?.flatten_all()?),
            None => None,
        };
        Ok(Self {
            weight: weight.reshape((ci, co * kk))?.t()?.contiguous()?,
            bias: bias.map(|b| b.contiguous()).transpose()?,
            kernel: kh,
            compute,
            packed: PackedCache::default(),
        })
    }

    /// `x`: `[N, H, W, C_in]` -> `[N, H k, W k, C_out]`.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        pixel_shuffle(
            &ops::linear_cached(
                x,
                &self.weight,
                self.bias.as_ref(),
                self.compute,
                Some(&self.packed),
            )?,
            self.kernel,
        )
    }
}

/// Bilinear resize of `[N, H, W, C]` to `[N, h, w, C]` with `align_corners=True`, as DPT heads
/// call `F.interpolate` (Candle's NCHW kernel is single-threaded and works in f64).
pub fn resize_bilinear_align_corners(x: &Tensor, h: usize, w: usize) -> CResult<Tensor> {
    let (_, hi, wi, _) = x.dims4()?;
    if (hi, wi) == (h, w) {
        return Ok(x.clone());
    }
    if hi == 0 || wi == 0 || h == 0 || w == 0 {
        candle_core::bail!("bilinear resize: empty size {hi}x{wi} -> {h}x{w}");
    }
    if fast_path(&[x]) {
        x.contiguous()?.apply_op1_no_bwd(&BilinearOp { h, w })
    } else if x.track_op() {
        // Candle's bilinear upsampling has no backward pass: two interpolation matmuls do.
        let (n, _, _, c) = x.dims4()?;
        let rows = interpolation_matrix(hi, h, x.device())?;
        let cols = interpolation_matrix(wi, w, x.device())?;
        let y = rows
            .broadcast_matmul(&x.reshape((n, hi, wi * c))?)?
            .reshape((n, h, wi, c))?;
        let y = y.transpose(2, 3)?.broadcast_matmul(&cols.t()?)?;
        y.transpose(2, 3)?.contiguous()
    } else {
        nchw_to_nhwc(&nhwc_to_nchw(x)?.upsample_bilinear2d(h, w, true)?)
    }
}

/// `[to, from]` weights of a 1-D linear resize with `align_corners=True`.
fn interpolation_matrix(from: usize, to: usize, device: &candle_core::Device) -> CResult<Tensor> {
    let mut m = vec![0f32; to * from];
    let scale = if to > 1 {
        (from - 1) as f64 / (to - 1) as f64
    } else {
        0.0
    };
    for i in 0..to {
        let src = i as f64 * scale;
        let lo = (src.floor() as usize).min(from - 1);
        let hi = (lo + 1).min(from - 1);
        let frac = (src - lo as f64) as f32;
        m[i * from + lo] += 1.0 - frac;
        m[i * from + hi] += frac;
    }
    Tensor::from_vec(m, (to, from), device)
}

struct BilinearOp {
    h: usize,
    w: usize,
}

/// For each output index: the two input indices and the weight of the second, with
/// `align_corners=True` (output ends map onto input ends).
fn bilinear_taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = if output > 1 {
        (input - 1) as f64 / (output - 1) as f64
    } else {
        0.0
    };
    (0..output)
        .map(|o| {
            let src = scale * o as f64;
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            (i0, i1, (src - i0 as f64).clamp(0.0, 1.0) as f32)
        })
        .collect()
}

impl candle_core::CustomOp1 for BilinearOp {
    fn name(&self) -> &'static str {
        "unidwm-bilinear-nhwc"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_slice(storage, layout, "bilinear input")?;
        let (n, hi, wi, c) = layout.shape().dims4()?;
        let (h, w) = (self.h, self.w);
        let (ys, xs) = (bilinear_taps(hi, h), bilinear_taps(wi, w));
        let mut out = vec![0f32; n * h * w * c];
        out.par_chunks_mut(w * c).enumerate().for_each(|(r, row)| {
            let (img, y) = (r / h, r % h);
            let (y0, y1, fy) = ys[y];
            let src = &x[img * hi * wi * c..(img + 1) * hi * wi * c];
            let (top, bottom) = (&src[y0 * wi * c..], &src[y1 * wi * c..]);
            with_best_simd!(for (o, &(x0, x1, fx)) in row.chunks_exact_mut(c).zip(&xs) {
                let (a, b) = (&top[x0 * c..x0 * c + c], &top[x1 * c..x1 * c + c]);
                let (p, q) = (&bottom[x0 * c..x0 * c + c], &bottom[x1 * c..x1 * c + c]);
                let corners = a.iter().zip(b).zip(p.iter().zip(q));
                for (o, ((a, b), (p, q))) in o.iter_mut().zip(corners) {
                    let t = a * (1.0 - fx) + b * fx;
                    let u = p * (1.0 - fx) + q * fx;
                    *o = t * (1.0 - fy) + u * fy;
                }
            })
        });
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, h, w, c])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{max_abs_diff, uniform};

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        uniform(shape, seed, 1.0)
    }
    use candle_core::Device;

    #[test]
    fn depthwise_matches_candle_grouped_conv() {
        for (k, bias) in [(3, true), (5, false), (1, true)] {
            let (n, h, w, c) = (2, 7, 11, 37);
            let x = randn(&[n, h, w, c], 1);
            let weight = randn(&[c, 1, k, k], 2);
            let b = randn(&[c], 3);
            let conv = DepthwiseConv2d::from_torch(&weight, bias.then_some(&b)).unwrap();
            let fast = conv.forward(&x).unwrap();
            // Candle's own grouped convolution on NCHW data, independent of our weight layout.
            let reference = x
                .permute((0, 3, 1, 2))
                .unwrap()
                .contiguous()
                .unwrap()
                .conv2d(&weight, k / 2, 1, 1, c)
                .unwrap();
            let reference = if bias {
                reference
                    .broadcast_add(&b.reshape((1, c, 1, 1)).unwrap())
                    .unwrap()
            } else {
                reference
            };
            let reference = reference.permute((0, 2, 3, 1)).unwrap();
            let err = max_abs_diff(&fast, &reference);
            assert!(err < 1e-5, "k={k}: max abs error {err}");
            assert!(max_abs_diff(&fast, &x) > 0.1, "k={k}: output equals input");
        }
    }

    #[test]
    fn dense_conv_matches_candle_conv() {
        for (k, ci, co) in [(3, 5, 7), (1, 6, 4), (5, 3, 2)] {
            let x = randn(&[2, 6, 9, ci], 4);
            let weight = randn(&[co, ci, k, k], 5);
            let b = randn(&[co], 6);
            let conv = Conv2d::from_torch(&weight, Some(&b), 1, Compute::F32).unwrap();
            let fast = conv.forward(&x).unwrap();
            let reference = x
                .permute((0, 3, 1, 2))
                .unwrap()
                .contiguous()
                .unwrap()
                .conv2d(&weight, k / 2, 1, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, co, 1, 1)).unwrap())
                .unwrap()
                .permute((0, 2, 3, 1))
                .unwrap();
            let err = max_abs_diff(&fast, &reference);
            assert!(err < 1e-4, "k={k}: max abs error {err}");
        }
    }

    /// The training convolution (im2col / col2im) gives Candle's values and gradients.
    #[test]
    fn training_conv_matches_candle_values_and_gradients() {
        for (k, stride) in [(3, 1), (1, 1), (3, 2)] {
            let (ci, co) = (3, 4);
            let x = candle_core::Var::from_tensor(&randn(&[2, 5, 6, ci], 20)).unwrap();
            let w = candle_core::Var::from_tensor(&randn(&[co, ci, k, k], 21)).unwrap();
            let b = candle_core::Var::from_tensor(&randn(&[co], 22)).unwrap();
            let probe = |y: &Tensor| randn(y.dims(), 23).mul(y).unwrap().sum_all().unwrap();
            let ours = im2col_conv2d(&x, &w, &b, stride).unwrap();
            let reference = nchw_to_nhwc(
                &nhwc_to_nchw(&x)
                    .unwrap()
                    .conv2d(&w, k / 2, stride, 1, 1)
                    .unwrap()
                    .broadcast_add(&b.reshape((1, co, 1, 1)).unwrap())
                    .unwrap(),
            )
            .unwrap();
            assert!(max_abs_diff(&ours, &reference) < 1e-4, "k={k} s={stride}");
            if stride != 1 {
                // Candle's own strided backward mis-sizes odd outputs; values suffice here.
                continue;
            }
            let (g1, g2) = (
                probe(&ours).backward().unwrap(),
                probe(&reference).backward().unwrap(),
            );
            for v in [&x, &w, &b] {
                let err = max_abs_diff(g1.get(v).unwrap(), g2.get(v).unwrap());
                assert!(err < 1e-4, "k={k} s={stride}: gradient error {err}");
            }
        }
    }

    /// Each rearrangement's backward pass is its adjoint.
    #[test]
    fn rearrangement_gradients_match_candle_compositions() {
        for op in [
            Rearrange::Unshuffle(2),
            Rearrange::Shuffle(2),
            Rearrange::GroupMean(4),
            Rearrange::RepeatInterleave(3),
        ] {
            let x = candle_core::Var::from_tensor(&randn(&[2, 4, 6, 8], 24)).unwrap();
            let y = op.apply(&x).unwrap();
            let r = op.reference(&x).unwrap();
            let weights = randn(y.dims(), 25);
            let g1 = y
                .mul(&weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g2 = r
                .mul(&weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let err = max_abs_diff(g1.get(&x).unwrap(), g2.get(&x).unwrap());
            assert!(err < 1e-5, "{op:?}: gradient error {err}");
        }
    }

    #[test]
    fn grouped_pointwise_matches_candle_conv() {
        let (ci, co, g) = (12, 12, 4);
        let x = randn(&[2, 3, 5, ci], 7);
        let weight = randn(&[co, ci / g, 1, 1], 8);
        let conv = GroupedPointwise::from_torch(&weight, g, Compute::F32).unwrap();
        let fast = conv.forward(&x).unwrap();
        let reference = x
            .permute((0, 3, 1, 2))
            .unwrap()
            .contiguous()
            .unwrap()
            .conv2d(&weight, 0, 1, 1, g)
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap();
        let err = max_abs_diff(&fast, &reference);
        assert!(err < 1e-5, "max abs error {err}");
    }

    #[test]
    fn rearrangements_match_candle_compositions() {
        let x = randn(&[2, 4, 6, 8], 9);
        for op in [
            Rearrange::Unshuffle(2),
            Rearrange::Shuffle(2),
            Rearrange::GroupMean(4),
            Rearrange::RepeatInterleave(3),
        ] {
            let fast = op.apply(&x).unwrap();
            let reference = op.reference(&x).unwrap();
            let err = max_abs_diff(&fast, &reference);
            assert!(err < 1e-6, "{op:?}: max abs error {err}");
        }
        // Shuffle undoes unshuffle, and unshuffle puts pixel (2y+i, 2x+j) at channel c*4+i*2+j.
        let u = pixel_unshuffle(&x, 2).unwrap();
        assert_eq!(max_abs_diff(&pixel_shuffle(&u, 2).unwrap(), &x), 0.0);
        let got = u
            .get(1)
            .unwrap()
            .get(1)
            .unwrap()
            .get(2)
            .unwrap()
            .get(3 * 4 + 2 + 1)
            .unwrap();
        let want = x
            .get(1)
            .unwrap()
            .get(3)
            .unwrap()
            .get(5)
            .unwrap()
            .get(3)
            .unwrap();
        assert_eq!(
            got.to_scalar::<f32>().unwrap(),
            want.to_scalar::<f32>().unwrap()
        );
    }
    #[test]
    fn patch_conv_transpose_matches_candle() {
        for (k, bias) in [(2, true), (4, false)] {
            let (ci, co) = (5, 3);
            let x = randn(&[2, 3, 4, ci], 10);
            let weight = randn(&[ci, co, k, k], 11);
            let b = randn(&[co], 12);
            let conv = PatchConvTranspose2d::from_torch(&weight, bias.then_some(&b), Compute::F32).unwrap();
            let fast = conv.forward(&x).unwrap();
            let reference = x
                .permute((0, 3, 1, 2))
                .unwrap()
                .contiguous()
                .unwrap()
                .conv_transpose2d(&weight, 0, 0, k, 1)
                .unwrap();
            let reference = if bias {
                reference
                    .broadcast_add(&b.reshape((1, co, 1, 1)).unwrap())
                    .unwrap()
            } else {
                reference
            };
            let reference = reference.permute((0, 2, 3, 1)).unwrap();
            let err = max_abs_diff(&fast, &reference);
            assert!(err < 1e-5, "k={k}: max abs error {err}");
        }
    }

    #[test]
    fn bilinear_resize_matches_candle() {
        let x = randn(&[2, 5, 7, 6], 13);
        for (h, w) in [(10, 14), (23, 9), (1, 3), (5, 7)] {
            let fast = resize_bilinear_align_corners(&x, h, w).unwrap();
            let reference = x
                .permute((0, 3, 1, 2))
                .unwrap()
                .contiguous()
                .unwrap()
                .upsample_bilinear2d(h, w, true)
                .unwrap()
                .permute((0, 2, 3, 1))
                .unwrap();
            let err = max_abs_diff(&fast, &reference);
            assert!(err < 1e-5, "{h}x{w}: max abs error {err}");
        }
        // Corners are copied exactly and the midpoint of a 2 -> 3 resize is the mean.
        let x = Tensor::from_vec(vec![1f32, 3.0], (1, 1, 2, 1), &Device::Cpu).unwrap();
        let y = resize_bilinear_align_corners(&x, 1, 3).unwrap();
        assert_eq!(
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            [1.0, 2.0, 3.0]
        );
    }
}
