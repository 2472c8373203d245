//! The fast paths of this module against their composed Candle references.

use super::*;
use candle_core::{DType, Tensor, D};

use crate::cpu::CResult;
use crate::precision::Compute;
use crate::testing::{max_abs_diff, uniform};

fn randn(shape: &[usize], seed: u64) -> Tensor {
    uniform(shape, seed, 3.0)
}

#[test]
fn exp_matches_std() {
    for i in -8700..8800i32 {
        let x = i as f32 * 0.01;
        let (a, b) = (fast_exp(x), x.exp());
        assert!(((a - b) / b).abs() < 3e-7, "exp({x}) = {a}, expected {b}");
    }
}

#[test]
fn activations_match_candle() {
    let x = randn(&[3, 1000], 1);
    for op in [Unary::GeluErf, Unary::GeluTanh, Unary::Silu, Unary::Relu] {
        let fast = op.forward(&x).unwrap();
        let reference = op.reference(&x).unwrap();
        assert!(max_abs_diff(&fast, &reference) < 2e-6, "{op:?}");
    }
}

#[test]
fn activation_gradients_match_candle() {
    let x = randn(&[3, 1000], 8);
    let weights = randn(&[3, 1000], 9);
    for op in [Unary::GeluTanh, Unary::Silu] {
        let grad_of = |f: &dyn Fn(&Tensor) -> CResult<Tensor>| {
            let var = candle_core::Var::from_tensor(&x).unwrap();
            let loss = f(var.as_tensor())
                .unwrap()
                .mul(&weights)
                .unwrap()
                .sum_all()
                .unwrap();
            loss.backward()
                .unwrap()
                .get(var.as_tensor())
                .unwrap()
                .clone()
        };
        let fast = grad_of(&|t| op.forward(t));
        let reference = grad_of(&|t| op.reference(t));
        assert!(max_abs_diff(&fast, &reference) < 1e-5, "{op:?}");
    }
}

#[test]
fn layer_norm_matches_composition() {
    let x = (randn(&[7, 96], 2) + 50.0).unwrap();
    let w = randn(&[96], 3);
    let b = randn(&[96], 4);
    let fast = layer_norm(&x, &w, &b, 1e-5).unwrap();
    let x64 = x.to_dtype(DType::F64).unwrap();
    let mean = x64.mean_keepdim(D::Minus1).unwrap();
    let c = x64.broadcast_sub(&mean).unwrap();
    let var = c.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
    let reference = c
        .broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
        .unwrap()
        .broadcast_mul(&w.to_dtype(DType::F64).unwrap())
        .unwrap()
        .broadcast_add(&b.to_dtype(DType::F64).unwrap())
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    assert!(max_abs_diff(&fast, &reference) < 1e-4);
}

/// A row's result is the same bits however many rows share the call: the server batches
/// requests and promises the serial answers. Shapes cover gemm's one-row and tiny paths.
#[test]
fn linear_rows_do_not_depend_on_the_batch() {
    for (rows, others, inp, out) in [
        (1, 2, 64, 128),
        (8, 16, 128, 3),
        (1, 1, 4, 128),
        (3, 60, 33, 17),
    ] {
        let x = randn(&[rows, inp], 11);
        let more = Tensor::cat(&[&x, &randn(&[others, inp], 12)], 0).unwrap();
        let w = randn(&[out, inp], 13);
        let b = randn(&[out], 14);
        let alone = linear(&x, &w, Some(&b)).unwrap();
        let batched = linear(&more, &w, Some(&b))
            .unwrap()
            .narrow(0, 0, rows)
            .unwrap();
        let bits = |t: &Tensor| -> Vec<u32> {
            t.flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        assert_eq!(
            bits(&alone),
            bits(&batched),
            "{rows}+{others} rows, {inp} -> {out}"
        );
    }
}

/// Under int8 each row is rounded on its own, so a row's result does not depend on the rows
/// batched with it (the server batches requests) either; the residual form is the plain one
/// plus the residual; and the result is f32's within the rounding of 7-bit rows and 8-bit
/// weights.
#[test]
fn int8_linear_rows_stand_alone_and_stay_near_f32() {
    crate::testing::each_compute("int8_linear_rows_stand_alone", |compute| {
        if !matches!(compute, Compute::Int8 { .. }) {
            return;
        }
        let (rows, others, inp, out) = (5, 70, 300, 90);
        let x = randn(&[rows, inp], 11);
        let more = Tensor::cat(&[&x, &randn(&[others, inp], 12)], 0).unwrap();
        let w = (randn(&[out, inp], 13) * 0.05).unwrap();
        let b = randn(&[out], 14);
        let alone = linear_cached(&x, &w, Some(&b), compute, None).unwrap();
        let batched = linear_cached(&more, &w, Some(&b), compute, None).unwrap();
        let head = batched.narrow(0, 0, rows).unwrap();
        assert_eq!(
            max_abs_diff(&alone, &head),
            0.0,
            "{compute}: batch-dependent rows"
        );
        let residual = randn(&[rows + others, out], 15);
        let summed = linear_residual_cached(&more, &w, Some(&b), &residual, compute, None).unwrap();
        let composed = (&batched + &residual).unwrap();
        assert!(
            max_abs_diff(&summed, &composed) < 1e-5,
            "{compute}: residual form"
        );
        let exact = linear(&more, &w, Some(&b)).unwrap();
        // 7-bit rows of values in [-3, 3): steps of 6/127, errors of 0.024 at most per value,
        // summed over 300 products of weights in [-0.15, 0.15) as a random walk.
        crate::testing::assert_close(&batched, &exact, 0.02, &format!("{compute} vs f32"));
        let err = max_abs_diff(&batched, &exact);
        assert!(err > 1e-3, "{compute}: the f32 result ({err})");
    });
}

#[test]
fn linear_matches_matmul() {
    let x = randn(&[2, 5, 33], 5);
    let w = randn(&[17, 33], 6);
    let b = randn(&[17], 7);
    let fast = linear(&x, &w, Some(&b)).unwrap();
    let reference = x
        .broadcast_matmul(&w.t().unwrap())
        .unwrap()
        .broadcast_add(&b)
        .unwrap();
    assert!(max_abs_diff(&fast, &reference) < 1e-4);
    let fast = linear(&x, &w, None).unwrap();
    let reference = x.broadcast_matmul(&w.t().unwrap()).unwrap();
    assert!(max_abs_diff(&fast, &reference) < 1e-4);
}

/// The training path's own backward pass (`dx = dy W`, `dW = dy^T x`, `db` the column
/// sums) against Candle's gradients of the composed matmul and broadcast bias.
#[test]
fn linear_gradients_match_the_composed_linear() {
    use candle_core::Var;
    let x = Var::from_tensor(&randn(&[2, 5, 33], 8)).unwrap();
    let w = Var::from_tensor(&randn(&[17, 33], 9)).unwrap();
    let b = Var::from_tensor(&randn(&[17], 10)).unwrap();
    let weights = randn(&[2, 5, 17], 11);
    let loss = |y: &Tensor| (y * &weights).unwrap().sqr().unwrap().sum_all().unwrap();
    for bias in [Some(b.as_tensor()), None] {
        let ours = linear(&x, &w, bias).unwrap();
        let composed = x.broadcast_matmul(&w.t().unwrap()).unwrap();
        let composed = match bias {
            Some(b) => composed.broadcast_add(b).unwrap(),
            None => composed,
        };
        assert!(max_abs_diff(&ours, &composed) < 1e-4);
        let (g1, g2) = (
            loss(&ours).backward().unwrap(),
            loss(&composed).backward().unwrap(),
        );
        let mut vars = vec![&x, &w];
        if bias.is_some() {
            vars.push(&b);
        }
        for v in vars {
            let (a, r) = (g1.get(v).unwrap(), g2.get(v).unwrap());
            crate::testing::assert_close(a, r, 1e-5, &format!("{:?}", v.dims()));
        }
        assert_eq!(g1.get(&b).is_some(), bias.is_some());
    }
}
#[test]
fn linear_residual_matches_composition() {
    let x = randn(&[2, 5, 33], 11);
    let w = randn(&[17, 33], 12);
    let b = randn(&[17], 13);
    let r = randn(&[2, 5, 17], 14);
    for bias in [Some(&b), None] {
        let fast = linear_residual(&x, &w, bias, &r).unwrap();
        let reference = (&r + linear(&x, &w, bias).unwrap()).unwrap();
        assert!(max_abs_diff(&fast, &reference) < 1e-5);
    }
}

#[test]
fn packed_self_attention_matches_composition() {
    let (b, t, heads, hd, prefix) = (2, 7, 3, 8, 2);
    let qkv = randn(&[b, t, 3 * heads * hd], 15);
    let angles = randn(&[t - prefix, hd / 2], 16);
    let angles = Tensor::cat(&[&angles, &angles], 1).unwrap();
    let (cos, sin) = (angles.cos().unwrap(), angles.sin().unwrap());
    let fast = packed_self_attention(&qkv, heads, prefix, &cos, &sin, Compute::F32).unwrap();
    let f64s = |x: &Tensor| x.to_dtype(DType::F64).unwrap();
    let reference = packed_self_attention(
        &f64s(&qkv),
        heads,
        prefix,
        &f64s(&cos),
        &f64s(&sin),
        Compute::F32,
    )
    .unwrap()
    .to_dtype(DType::F32)
    .unwrap();
    assert_eq!(fast.dims(), &[b, t, heads * hd]);
    assert!(max_abs_diff(&fast, &reference) < 1e-5);
}

/// The packed attention (no rotary embeddings) is the head split, `attention` and head merge,
/// plain and causal, on every compute path: f32 below 16 tokens, the CPU's bf16 kernels above
/// (compared with the composition at the same precision, which packs the same bf16 operands).
#[test]
fn packed_attention_matches_split_attention_and_merge() {
    crate::testing::each_compute("packed_attention", |compute| {
        for (b, t, heads, hd) in [(2, 7, 3, 8), (1, 40, 2, 32)] {
            let qkv = randn(&[b, t, 3 * heads * hd], 17);
            let [q, k, v] = crate::testing::split_qkv(&qkv, heads);
            for causal in [false, true] {
                let fast = packed_attention(&qkv, heads, causal, compute)
                    .unwrap()
                    .unwrap();
                let scale = 1.0 / (hd as f64).sqrt();
                let reference = crate::testing::merge_heads(
                    &attention(&q, &k, &v, scale, causal, compute).unwrap(),
                );
                let err = max_abs_diff(&fast, &reference);
                assert!(err < 1e-5, "{compute} t={t} causal={causal}: {err}");
            }
        }
    });
}

#[test]
fn attention_matches_composition() {
    let q = randn(&[2, 3, 6, 8], 8);
    let k = randn(&[2, 3, 6, 8], 9);
    let v = randn(&[2, 3, 6, 5], 10);
    for causal in [false, true] {
        let fast = attention(&q, &k, &v, 0.3, causal, Compute::F32).unwrap();
        // Force the composed path by asking for it on an f64 copy.
        let reference = attention(
            &q.to_dtype(DType::F64).unwrap(),
            &k.to_dtype(DType::F64).unwrap(),
            &v.to_dtype(DType::F64).unwrap(),
            0.3,
            causal,
            Compute::F32,
        )
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
        assert!(max_abs_diff(&fast, &reference) < 1e-5, "causal={causal}");
    }
    // Causal: the first query sees only the first key, so its output is v[0].
    let out = attention(&q, &k, &v, 0.3, true, Compute::F32).unwrap();
    let first = out.narrow(2, 0, 1).unwrap();
    let v0 = v.narrow(2, 0, 1).unwrap();
    assert!(max_abs_diff(&first, &v0) < 1e-6);
}

#[test]
fn channel_norms_match_compositions() {
    let x = (randn(&[5, 3, 40], 11) + 2.0).unwrap();
    let w = randn(&[40], 12);
    let b = randn(&[40], 13);
    let r = randn(&[5, 3, 40], 14);
    for bias in [None, Some(&b)] {
        for residual in [None, Some(&r)] {
            let fast = rms_norm(&x, &w, bias, 1e-5, residual).unwrap();
            let x64 = x.to_dtype(DType::F64).unwrap();
            let to64 = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
            let reference = rms_norm(
                &x64,
                &to64(&w),
                bias.map(to64).as_ref(),
                1e-5,
                residual.map(to64).as_ref(),
            )
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
            assert!(max_abs_diff(&fast, &reference) < 1e-5);
        }
    }
    let fast = channel_affine(&x, &w, &b, Some(&r)).unwrap();
    let reference = ((x.broadcast_mul(&w).unwrap().broadcast_add(&b).unwrap()) + &r).unwrap();
    assert!(max_abs_diff(&fast, &reference) < 1e-5);
}

#[test]
fn glu_silu_and_add_match_compositions() {
    let x = randn(&[4, 2, 18], 15);
    let fast = glu_silu(&x).unwrap();
    let reference = x
        .narrow(2, 0, 9)
        .unwrap()
        .mul(&x.narrow(2, 9, 9).unwrap().silu().unwrap())
        .unwrap();
    assert!(max_abs_diff(&fast, &reference) < 1e-5);
    let y = randn(&[4, 2, 18], 16);
    assert!(max_abs_diff(&add(&x, &y).unwrap(), &(&x + &y).unwrap()) < 1e-6);
}

/// The activation fused into a linear layer's writes is the layer and then the activation,
/// bit for bit, on every compute path, with and without a bias, over whole and edge blocks.
#[test]
fn an_activated_linear_is_the_linear_then_its_activation() {
    let x = randn(&[70, 300], 21);
    let w = randn(&[45, 300], 22);
    let b = randn(&[45], 23);
    crate::testing::each_compute(
        "an_activated_linear_is_the_linear_then_its_activation",
        |compute| {
            for act in [Unary::GeluErf, Unary::GeluTanh, Unary::Silu, Unary::Relu] {
                for bias in [Some(&b), None] {
                    let fused = linear_activated(&x, &w, bias, act, compute, None).unwrap();
                    let composed = act
                        .forward(&linear_cached(&x, &w, bias, compute, None).unwrap())
                        .unwrap();
                    let bits = |t: &Tensor| -> Vec<u32> {
                        let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                        v.iter().map(|v| v.to_bits()).collect()
                    };
                    assert_eq!(
                        bits(&fused),
                        bits(&composed),
                        "{compute} {act:?} bias {}",
                        bias.is_some()
                    );
                }
            }
        },
    );
}

/// The MLP in one op is its two linear layers composed, bit for bit, on every compute path:
/// a hidden of whole k blocks (read by the down projection as the bf16 rows the up
/// projection wrote) and a ragged one (packed from f32), with and without biases.
#[test]
fn an_mlp_in_one_op_is_its_two_layers_composed() {
    let x = randn(&[2, 35, 40], 31);
    let residual = randn(&[2, 35, 24], 32);
    crate::testing::each_compute("an_mlp_in_one_op_is_its_two_layers_composed", |compute| {
        for inter in [96, 70] {
            let (w1, b1) = (randn(&[inter, 40], 33), randn(&[inter], 34));
            let (w2, b2) = (randn(&[24, inter], 35), randn(&[24], 36));
            for bias in [true, false] {
                let up = MlpLinear {
                    weight: &w1,
                    bias: bias.then_some(&b1),
                    cache: None,
                };
                let down = MlpLinear {
                    weight: &w2,
                    bias: bias.then_some(&b2),
                    cache: None,
                };
                let act = Unary::GeluErf;
                let fused = mlp_residual(&x, up, act, down, &residual, compute).unwrap();
                let h = linear_activated(&x, &w1, up.bias, act, compute, None).unwrap();
                let composed =
                    linear_residual_cached(&h, &w2, down.bias, &residual, compute, None).unwrap();
                let bits = |t: &Tensor| -> Vec<u32> {
                    let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    v.iter().map(|v| v.to_bits()).collect()
                };
                assert_eq!(fused.dims(), composed.dims());
                assert_eq!(
                    bits(&fused),
                    bits(&composed),
                    "{compute} {inter} bias {bias}"
                );
            }
        }
        let w1 = randn(&[96, 40], 33);
        let w2 = randn(&[24, 95], 35);
        let layer = |weight| MlpLinear {
            weight,
            bias: None,
            cache: None,
        };
        let err = mlp_residual(&x, layer(&w1), Unary::Relu, layer(&w2), &residual, compute)
            .unwrap_err()
            .to_string();
        assert!(err.contains("do not chain"), "{compute}: {err}");
    });
}

#[test]
fn attention_products_leave_the_bf16_gemm_where_its_blocks_would_be_mostly_padding() {
    use super::attention::{head_products, HeadProducts};
    use crate::precision::Kernel;
    let bf16 = Compute::Bf16(Kernel::Avx512Bf16);
    let gemm = HeadProducts::Gemm;
    // DINOv3 and the paper's encoders and frame DiT: heads of 64 over hundreds of tokens.
    assert_eq!(head_products(1364, 1364, 64, bf16), gemm(bf16));
    assert_eq!(head_products(344, 344, 32, bf16), gemm(bf16));
    // The paper's trajectory DiT: heads of 42, which the GEMM pads to 64.
    let narrow = if super::narrow_heads::available() {
        HeadProducts::NarrowBf16
    } else {
        gemm(Compute::F32)
    };
    assert_eq!(head_products(344, 344, 42, bf16), narrow);
    assert_eq!(
        head_products(344, 344, 42, Compute::Bf16(Kernel::Amx)),
        gemm(Compute::F32)
    );
    // Temporal attention over 4 frames.
    assert_eq!(head_products(4, 4, 64, bf16), gemm(Compute::F32));
    assert_eq!(
        head_products(344, 344, 42, Compute::F32),
        gemm(Compute::F32)
    );
}
