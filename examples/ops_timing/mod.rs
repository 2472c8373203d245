//! What the per-operation and per-stage benchmarks share: the precision from the first
//! argument, a timer that prints each operation's mean time and GFLOP/s, random weights for a
//! network, and f32 against a second precision taking turns.
//!
//! Each benchmark takes the part it needs.
#![allow(dead_code)]

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use unidwm::models::vars::Vars;
use unidwm::models::world_model::{preset_static_encoder, WorldModelConfig};
use unidwm::precision::{Compute, Precision};

/// The server's allocator (`src/main.rs`), so that the benchmarks see the memory it runs with:
/// under the system allocator every activation above 32 MiB is faulted in afresh, and a third
/// of a full-resolution convolution's time went to the kernel's page handling.
#[global_allocator]
static ALLOCATOR: unidwm_core::large_blocks::KeepLargeBlocks =
    unidwm_core::large_blocks::KeepLargeBlocks;

/// The kernel of the first argument, a `--precision` value (f32, the default, bf16, int8,
/// int8+bf16 or auto; auto as `Precision::resolve` has it, without the model's own timing).
pub fn compute_from_args() -> Compute {
    let precision: Precision = std::env::args()
        .nth(1)
        .map_or(Ok(Precision::F32), |p| p.parse())
        .expect("precision");
    let compute = precision.resolve().expect("precision");
    println!("precision: {compute}");
    compute
}

/// The count of the second argument (`PAIRS`), or `default` without one.
pub fn pairs_from_args(default: usize) -> usize {
    std::env::args()
        .nth(2)
        .map_or(default, |p| p.parse().expect("PAIRS: a count"))
}

/// The world-model configuration of the paper preset, `unidwm-dinov3-b`.
pub fn paper_preset() -> candle_core::Result<WorldModelConfig> {
    let preset = "unidwm-dinov3-b";
    let arch = preset_static_encoder(preset).map_err(candle_core::Error::wrap)?;
    WorldModelConfig::preset(preset, &arch, "static_encoder", None)
        .map_err(candle_core::Error::wrap)
}

/// Prints the mean time of `f` over at least 5 calls and half a second, after one warm-up,
/// and its GFLOP/s when `flops` is known. A second argument keeps only the operations whose
/// label contains it.
pub fn time<T>(label: &str, flops: f64, mut f: impl FnMut() -> T) {
    if std::env::args()
        .nth(2)
        .is_some_and(|only| !label.contains(only.as_str()))
    {
        return;
    }
    f();
    let (start, mut calls) = (Instant::now(), 0u32);
    while calls < 5 || start.elapsed().as_secs_f64() < 0.5 {
        std::hint::black_box(f());
        calls += 1;
    }
    let s = start.elapsed().as_secs_f64() / f64::from(calls);
    if flops > 0.0 {
        println!(
            "{label:<28} {:>8.3} ms  {:>7.1} GFLOP/s",
            s * 1e3,
            flops / s / 1e9
        );
    } else {
        println!("{label:<28} {:>8.3} ms", s * 1e3);
    }
}

/// The network `build` makes, at `compute`, with random weights (normal, std 0.02) as plain
/// tensors: the variables of a `VarMap` are tracked for gradients, and tracked weights take the
/// training kernels (f32 attention), which is not what a server runs.
pub fn random_network<M, E: std::error::Error + Send + Sync + 'static>(
    build: impl Fn(Vars) -> Result<M, E>,
    compute: Compute,
) -> candle_core::Result<M> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    // Built once only to learn the parameters' names and shapes.
    build(Vars::new(vb, Compute::F32)).map_err(candle_core::Error::wrap)?;
    let weights = varmap
        .data()
        .lock()
        .expect("the var map")
        .iter()
        .map(|(name, var)| {
            let w = Tensor::randn(0f32, 0.02, var.shape(), &Device::Cpu)?;
            Ok((name.clone(), w))
        })
        .collect::<candle_core::Result<HashMap<_, _>>>()?;
    let vb = VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
    build(Vars::new(vb, compute)).map_err(candle_core::Error::wrap)
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// Times `run(0)` (f32) and `run(1)` (`second`) in turn, `pairs` times after one warm-up call
/// of each, and prints both medians and the median of the pairs' ratios: the host's load
/// drifts over minutes, each pair's two calls are moments apart.
pub fn paired(
    label: &str,
    pairs: usize,
    second: Compute,
    mut run: impl FnMut(usize) -> candle_core::Result<()>,
) -> candle_core::Result<()> {
    let mut timed = |i: usize| -> candle_core::Result<f64> {
        let start = Instant::now();
        run(i)?;
        Ok(start.elapsed().as_secs_f64())
    };
    timed(0)?;
    timed(1)?;
    let mut times = [Vec::new(), Vec::new()];
    for _ in 0..pairs {
        for (i, t) in times.iter_mut().enumerate() {
            t.push(timed(i)?);
        }
    }
    let ratios: Vec<f64> = times[1].iter().zip(&times[0]).map(|(b, a)| b / a).collect();
    println!(
        "{label}, {pairs} pairs: f32 {:.4} s, {second} {:.4} s, ratio {:.2}x \
         (median of the pairs' ratios)",
        median(times[0].clone()),
        median(times[1].clone()),
        median(ratios)
    );
    Ok(())
}
