use super::im2col::im2col_conv2d;
use super::nchw::{nchw_to_nhwc, nhwc_to_nchw};
use super::rearrange::Rearrange;
use super::*;
use crate::precision::Compute;
use crate::testing::{max_abs_diff, mean_abs_diff, uniform};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};

fn randn(shape: &[usize], seed: u64) -> Tensor {
    uniform(shape, seed, 1.0)
}

/// Candle's NCHW operation `f` applied to the channel-last `x`, its result channel-last.
fn via_nchw(x: &Tensor, f: impl FnOnce(&Tensor) -> Tensor) -> Tensor {
    nchw_to_nhwc(&f(&nhwc_to_nchw(x).unwrap())).unwrap()
}

/// `y` (NCHW) plus a per-channel `bias`, when there is one.
fn with_channel_bias(y: Tensor, bias: Option<&Tensor>) -> Tensor {
    match bias {
        Some(b) => y
            .broadcast_add(&b.reshape((1, b.dim(0).unwrap(), 1, 1)).unwrap())
            .unwrap(),
        None => y,
    }
}

/// Asserts that `fast` and `reference` differ by less than `tol` anywhere.
fn assert_near(fast: &Tensor, reference: &Tensor, tol: f32, what: &str) {
    let err = max_abs_diff(fast, reference);
    assert!(err < tol, "{what}: max abs error {err}");
}

/// The gradients of `sum(y * weights)`.
fn weighted_sum_gradients(y: &Tensor, weights: &Tensor) -> GradStore {
    y.mul(weights)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap()
}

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
        let reference = via_nchw(&x, |x| {
            with_channel_bias(
                x.conv2d(&weight, k / 2, 1, 1, c).unwrap(),
                bias.then_some(&b),
            )
        });
        assert_near(&fast, &reference, 1e-5, &format!("k={k}"));
        assert!(max_abs_diff(&fast, &x) > 0.1, "k={k}: output equals input");
    }
}

#[test]
fn dense_conv_matches_candle_conv() {
    for (k, ci, co, stride) in [
        (3, 5, 7, 1),
        (1, 6, 4, 1),
        (5, 3, 2, 1),
        (3, 5, 7, 2),
        (1, 6, 4, 3),
    ] {
        let x = randn(&[2, 6, 9, ci], 4);
        let weight = randn(&[co, ci, k, k], 5);
        let b = randn(&[co], 6);
        let conv = Conv2d::from_torch(&weight, Some(&b), stride, Compute::F32).unwrap();
        let fast = conv.forward(&x).unwrap();
        let reference = via_nchw(&x, |x| {
            with_channel_bias(x.conv2d(&weight, k / 2, stride, 1, 1).unwrap(), Some(&b))
        });
        assert_near(&fast, &reference, 1e-4, &format!("k={k} stride={stride}"));
    }
}

/// `x` with every element rounded to bf16 (what a bf16 GEMM multiplies).
fn rounded_to_bf16(x: &Tensor) -> Tensor {
    use crate::bf16::gemm::{from_bf16, to_bf16};
    let v: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
    let r: Vec<f32> = v.into_iter().map(|v| from_bf16(to_bf16(v))).collect();
    Tensor::from_vec(r, x.dims(), x.device()).unwrap()
}

/// Under each bf16 kernel, the direct convolution is Candle's convolution of the bf16-rounded
/// input and weight, up to f32 summation order: with `k * C_in` a multiple of 32 its kernel
/// rows read the padded bf16 input in place (several row blocks, ragged 32-row panels, two
/// images), otherwise they pack it. Under int8 (linear layers only) it is the f32 one. (3x3
/// ones with 32-multiple `C_in` take the row-pair form under AVX512-BF16, tested below.)
#[test]
fn dense_conv_in_bf16_matches_candle_on_rounded_operands() {
    crate::testing::each_compute("dense_conv_in_bf16", |compute| {
        if compute == Compute::F32 {
            return;
        }
        for (k, ci, co, h, w, stride) in [
            (5, 32, 256, 20, 30, 1),
            (5, 32, 40, 6, 9, 1),
            (3, 5, 7, 6, 9, 1),
            (3, 64, 48, 13, 24, 2),
        ] {
            let x = randn(&[2, h, w, ci], 30);
            let weight = randn(&[co, ci, k, k], 31);
            let b = randn(&[co], 32);
            let conv = Conv2d::from_torch(&weight, Some(&b), stride, compute).unwrap();
            let fast = conv.forward(&x).unwrap();
            if let Compute::Int8 { .. } = compute {
                let f32_conv = Conv2d::from_torch(&weight, Some(&b), stride, Compute::F32).unwrap();
                let exact = f32_conv.forward(&x).unwrap();
                assert_eq!(
                    max_abs_diff(&fast, &exact),
                    0.0,
                    "{compute}: not the f32 result"
                );
                continue;
            }
            let (xr, wr) = (rounded_to_bf16(&x), rounded_to_bf16(&weight));
            let reference = via_nchw(&xr, |x| {
                with_channel_bias(x.conv2d(&wr, k / 2, stride, 1, 1).unwrap(), Some(&b))
            });
            // |terms| <= 1 and k * k * ci of them: f32 reordering stays far below 1e-3.
            let what = format!("{compute} k={k} ci={ci} co={co} stride={stride}");
            assert_near(&fast, &reference, 1e-3, &what);
            let unrounded = via_nchw(&x, |x| {
                with_channel_bias(x.conv2d(&weight, k / 2, stride, 1, 1).unwrap(), Some(&b))
            });
            assert!(
                max_abs_diff(&fast, &unrounded) > 1e-3,
                "{what}: the bf16 path gave the f32 result"
            );
        }
    });
}

/// Rows `i, i + 2, i + 4, ...` (`pairs` of them) of the NHWC `x` along H.
fn every_other_row(x: &Tensor, i: usize, pairs: usize) -> Tensor {
    let (n, _, w, c) = x.dims4().unwrap();
    x.narrow(1, i, 2 * pairs)
        .unwrap()
        .reshape((n, pairs, 2, w, c))
        .unwrap()
        .narrow(2, 0, 1)
        .unwrap()
        .squeeze(2)
        .unwrap()
}

/// The row-pair form composed of Candle operations on NCHW data, rounding what it rounds:
/// the transformed input rows `B^T d` (padded input rows 2q .. 2q + 3) and weights `G g`
/// (down each kernel column) to bf16, four 1x3 convolutions, then `A^T M` interleaved back
/// into rows.
fn row_pairs_by_candle(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Tensor {
    let (n, h, w, _) = x.dims4().unwrap();
    let co = weight.dim(0).unwrap();
    let pairs = h.div_ceil(2);
    // Padded to 2 * pairs + 3 rows, so that row 2q + 3 exists for every pair.
    let xp = x
        .pad_with_zeros(1, 1, 2 * pairs + 2 - h)
        .unwrap()
        .pad_with_zeros(2, 1, 1)
        .unwrap();
    let d: Vec<Tensor> = (0..4).map(|i| every_other_row(&xp, i, pairs)).collect();
    let v = [
        (&d[0] - &d[2]).unwrap(),
        (&d[1] + &d[2]).unwrap(),
        (&d[2] - &d[1]).unwrap(),
        (&d[1] - &d[3]).unwrap(),
    ];
    let g: Vec<Tensor> = (0..3).map(|dy| weight.narrow(2, dy, 1).unwrap()).collect();
    let half_sum = |sign: f64| {
        ((&g[0] + g[1].affine(sign, 0.0).unwrap()).unwrap() + &g[2])
            .unwrap()
            .affine(0.5, 0.0)
            .unwrap()
    };
    let u = [g[0].clone(), half_sum(1.0), half_sum(-1.0), g[2].clone()];
    let m: Vec<Tensor> = v
        .iter()
        .zip(&u)
        .map(|(v, u)| {
            let v = nhwc_to_nchw(&rounded_to_bf16(v)).unwrap();
            v.conv2d(&rounded_to_bf16(u), 0, 1, 1, 1).unwrap()
        })
        .collect();
    let even = ((&m[0] + &m[1]).unwrap() + &m[2]).unwrap();
    let odd = ((&m[1] - &m[2]).unwrap() - &m[3]).unwrap();
    let y = Tensor::stack(&[even, odd], 3)
        .unwrap()
        .reshape((n, co, 2 * pairs, w))
        .unwrap()
        .narrow(2, 0, h)
        .unwrap();
    nchw_to_nhwc(&with_channel_bias(y, Some(bias))).unwrap()
}

/// Under AVX512-BF16, 3x3 convolutions with `C_in` a multiple of 32 run in the row-pair form
/// (Winograd F(2, 3) down the columns): the Candle composition of the same roundings, up to
/// f32 summation order (odd and even heights, several row blocks, two images), and within
/// 1.5x the direct bf16 convolution's error against f32 (`row_pairs`' module docs predict
/// 1.29x).
#[test]
fn row_pair_conv_matches_its_candle_composition() {
    let here = crate::precision::features();
    let compute = Compute::Bf16(crate::precision::Kernel::Avx512Bf16);
    if !compute.available(here) {
        println!("SKIPPED row_pair_conv on avx512-bf16: this CPU (or its OS) lacks it");
        return;
    }
    for (ci, co, h, w) in [(64, 48, 13, 24), (32, 512, 20, 30), (96, 32, 7, 5)] {
        let x = randn(&[2, h, w, ci], 40);
        let weight = randn(&[co, ci, 3, 3], 41).affine(0.1, 0.0).unwrap();
        let b = randn(&[co], 42);
        let conv = Conv2d::from_torch(&weight, Some(&b), 1, compute).unwrap();
        let fast = conv.forward(&x).unwrap();
        let what = format!("ci={ci} co={co} {h}x{w}");
        // |terms| <= 0.1 and 9 ci of them: f32 reordering stays far below 1e-3.
        assert_near(&fast, &row_pairs_by_candle(&x, &weight, &b), 1e-3, &what);
        let exact = via_nchw(&x, |x| {
            with_channel_bias(x.conv2d(&weight, 1, 1, 1, 1).unwrap(), Some(&b))
        });
        let direct = via_nchw(&rounded_to_bf16(&x), |x| {
            let y = x.conv2d(&rounded_to_bf16(&weight), 1, 1, 1, 1).unwrap();
            with_channel_bias(y, Some(&b))
        });
        let (ours, theirs) = (mean_abs_diff(&fast, &exact), mean_abs_diff(&direct, &exact));
        println!("{what}: mean error {ours:.3e}, direct bf16 {theirs:.3e}");
        assert!(ours > 0.0, "{what}: the bf16 path gave the f32 result");
        assert!(
            ours < 1.5 * theirs,
            "{what}: error {ours} against direct {theirs}"
        );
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
        let ours = im2col_conv2d(&x, &w, &b, stride).unwrap();
        let reference = via_nchw(&x, |x| {
            with_channel_bias(x.conv2d(&w, k / 2, stride, 1, 1).unwrap(), Some(&b))
        });
        assert_near(&ours, &reference, 1e-4, &format!("k={k} s={stride}"));
        if stride != 1 {
            // Candle's own strided backward mis-sizes odd outputs; values suffice here.
            continue;
        }
        let probe = randn(ours.dims(), 23);
        let g1 = weighted_sum_gradients(&ours, &probe);
        let g2 = weighted_sum_gradients(&reference, &probe);
        for v in [&x, &w, &b] {
            let err = max_abs_diff(g1.get(v).unwrap(), g2.get(v).unwrap());
            assert!(err < 1e-4, "k={k} s={stride}: gradient error {err}");
        }
    }
}

const REARRANGEMENTS: [Rearrange; 4] = [
    Rearrange::Unshuffle(2),
    Rearrange::Shuffle(2),
    Rearrange::GroupMean(4),
    Rearrange::RepeatInterleave(3),
];

/// Each rearrangement's backward pass is its adjoint.
#[test]
fn rearrangement_gradients_match_candle_compositions() {
    for op in REARRANGEMENTS {
        let x = candle_core::Var::from_tensor(&randn(&[2, 4, 6, 8], 24)).unwrap();
        let y = op.apply(&x).unwrap();
        let r = op.reference(&x).unwrap();
        let weights = randn(y.dims(), 25);
        let g1 = weighted_sum_gradients(&y, &weights);
        let g2 = weighted_sum_gradients(&r, &weights);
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
    let reference = via_nchw(&x, |x| x.conv2d(&weight, 0, 1, 1, g).unwrap());
    assert_near(&fast, &reference, 1e-5, "grouped pointwise");
}

/// Element `index` of `x`, as a scalar.
fn element(x: &Tensor, index: [usize; 4]) -> f32 {
    index
        .iter()
        .fold(x.clone(), |t, &i| t.get(i).unwrap())
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn rearrangements_match_candle_compositions() {
    let x = randn(&[2, 4, 6, 8], 9);
    for op in REARRANGEMENTS {
        let fast = op.apply(&x).unwrap();
        let reference = op.reference(&x).unwrap();
        assert_near(&fast, &reference, 1e-6, &format!("{op:?}"));
    }
    // Shuffle undoes unshuffle, and unshuffle puts pixel (2y+i, 2x+j) at channel c*4+i*2+j.
    let u = pixel_unshuffle(&x, 2).unwrap();
    assert_eq!(max_abs_diff(&pixel_shuffle(&u, 2).unwrap(), &x), 0.0);
    assert_eq!(
        element(&u, [1, 1, 2, 3 * 4 + 2 + 1]),
        element(&x, [1, 3, 5, 3])
    );
}

#[test]
fn patch_conv_transpose_matches_candle() {
    for (k, bias) in [(2, true), (4, false)] {
        let (ci, co) = (5, 3);
        let x = randn(&[2, 3, 4, ci], 10);
        let weight = randn(&[ci, co, k, k], 11);
        let b = randn(&[co], 12);
        let conv =
            PatchConvTranspose2d::from_torch(&weight, bias.then_some(&b), Compute::F32).unwrap();
        let fast = conv.forward(&x).unwrap();
        let reference = via_nchw(&x, |x| {
            let y = x.conv_transpose2d(&weight, 0, 0, k, 1).unwrap();
            with_channel_bias(y, bias.then_some(&b))
        });
        assert_near(&fast, &reference, 1e-5, &format!("k={k}"));
    }
}

#[test]
fn bilinear_resize_matches_candle() {
    let x = randn(&[2, 5, 7, 6], 13);
    for (h, w) in [(10, 14), (23, 9), (1, 3), (5, 7)] {
        let fast = resize_bilinear_align_corners(&x, h, w).unwrap();
        let reference = via_nchw(&x, |x| x.upsample_bilinear2d(h, w, true).unwrap());
        assert_near(&fast, &reference, 1e-5, &format!("{h}x{w}"));
    }
    // Corners are copied exactly and the midpoint of a 2 -> 3 resize is the mean.
    let x = Tensor::from_vec(vec![1f32, 3.0], (1, 1, 2, 1), &Device::Cpu).unwrap();
    let y = resize_bilinear_align_corners(&x, 1, 3).unwrap();
    assert_eq!(
        y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        [1.0, 2.0, 3.0]
    );
}
