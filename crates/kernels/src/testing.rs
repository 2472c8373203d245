//! Helpers shared by the library's unit tests.

use candle_core::{Device, Tensor};

/// The largest absolute element-wise difference of two tensors of the same shape.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Asserts `ours` is within `rel` of `theirs`, relative to the largest magnitude in `theirs`
/// (at least 1): the tolerance of a gradient computed in another summation order.
/// Mean |a - b| over every element.
pub fn mean_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

pub fn assert_close(ours: &Tensor, theirs: &Tensor, rel: f32, what: &str) {
    let scale = theirs
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let diff = max_abs_diff(ours, theirs);
    assert!(
        diff <= rel * scale.max(1.0),
        "{what}: {diff} (scale {scale})"
    );
}

/// Deterministic values uniform in `[-half_width, half_width)` from a 64-bit LCG, independent
/// of Candle's (unseedable on CPU) generator.
pub fn uniform(shape: &[usize], seed: u64, half_width: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let step = |s: u64| {
        s.wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407)
    };
    let mut state = step(seed);
    let data: Vec<f32> = (0..n)
        .map(|_| {
            state = step(state);
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * half_width
        })
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
}

/// The q, k and v heads of a packed `[B, T, 3 * heads * hd]` projection (per token
/// `[3, heads, hd]`), each `[B, heads, T, hd]`.
pub fn split_qkv(qkv: &Tensor, heads: usize) -> [Tensor; 3] {
    let (b, t, d3) = qkv.dims3().unwrap();
    let parts = qkv
        .reshape((b, t, 3, heads, d3 / 3 / heads))
        .unwrap()
        .permute((2, 0, 3, 1, 4))
        .unwrap();
    std::array::from_fn(|i| parts.get(i).unwrap().contiguous().unwrap())
}

/// Heads `[B, heads, T, hd]` side by side again, `[B, T, heads * hd]`.
pub fn merge_heads(x: &Tensor) -> Tensor {
    let (b, h, t, hd) = x.dims4().unwrap();
    x.transpose(1, 2).unwrap().reshape((b, t, h * hd)).unwrap()
}

/// Runs `check` on every compute path this CPU has, f32 and each bf16 kernel, and prints a
/// `SKIPPED` line (visible with `--nocapture`, and in the output of a failing run) for each
/// path this build has that the CPU lacks: a kernel test never passes silently on a machine
/// that could not run its subject, and never leaves out a kernel the machine has.
pub fn each_compute(test: &str, mut check: impl FnMut(crate::precision::Compute)) {
    let here = crate::precision::features();
    for compute in crate::selection::ALL_COMPUTES {
        if compute.available(here) {
            check(compute);
        } else {
            println!(
                "SKIPPED {test} on {}: this CPU (or its OS) lacks it",
                compute.kernel_name()
            );
        }
    }
}
