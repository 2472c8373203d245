//! GEMM throughput on the model's shapes: the f32 `gemm` crate path, each bf16 kernel and each
//! int8 kernel this CPU has (weights pre-packed, as linear layers run them; activations
//! converted, or rounded to 7 bits, per call).
//! Prints one JSON line per shape and path. `tools/bench_gemm.py` runs it next to
//! `torch.matmul` in bf16.
//!
//! `cargo run --release --example bf16_gemm_bench [-- --iters 20 MxKxN ...]`
use std::time::Instant;

use unidwm::bf16::{gemm::matmul_packed_row_major, PackedB};
use unidwm::int8::{matmul_quantized, PackedI8};
use unidwm::precision::{self, Compute};

fn median_seconds(iters: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut times: Vec<f64> = (0..iters)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn main() {
    let mut iters = 20;
    let mut shapes = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        if a == "--iters" {
            iters = args.next().and_then(|v| v.parse().ok()).expect("--iters N");
        } else {
            let d: Vec<usize> = a.split('x').map(|v| v.parse().expect("MxKxN")).collect();
            shapes.push((d[0], d[1], d[2]));
        }
    }
    if shapes.is_empty() {
        shapes = vec![(1344, 768, 3072), (1344, 3072, 768), (2048, 2048, 2048)];
    }
    let mut paths = vec![Compute::F32];
    paths.extend(
        precision::features()
            .kernels()
            .into_iter()
            .map(Compute::Bf16),
    );
    paths.extend(
        precision::features()
            .int8_kernels()
            .into_iter()
            .map(Compute::int8),
    );
    for (m, k, n) in shapes {
        // Values as a trained layer's: activations O(1), weights O(0.02).
        let x: Vec<f32> = (0..m * k)
            .map(|i| ((i % 97) as f32 - 48.0) / 48.0)
            .collect();
        let w: Vec<f32> = (0..n * k)
            .map(|i| ((i % 89) as f32 - 44.0) / 2200.0)
            .collect();
        let packed = PackedB::from_linear_weight(&w, n, k);
        let packed_int8 = PackedI8::from_linear_weight(&w, n, k);
        let mut y = vec![0f32; m * n];
        for &compute in &paths {
            let s = median_seconds(iters, || unsafe {
                match compute {
                    Compute::F32 => gemm::gemm(
                        m,
                        n,
                        k,
                        y.as_mut_ptr(),
                        1,
                        n as isize,
                        false,
                        x.as_ptr(),
                        1,
                        k as isize,
                        w.as_ptr(),
                        k as isize,
                        1,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        unidwm::ops::gemm_parallelism(),
                    ),
                    Compute::Bf16(kernel) => {
                        matmul_packed_row_major(kernel, (m, n), &mut y, false, &x, &packed, true)
                    }
                    // The rows are rounded to 7 bits inside the call, as in a layer.
                    Compute::Int8 { kernel, .. } => {
                        let out = std::slice::from_raw_parts_mut(
                            y.as_mut_ptr().cast::<std::mem::MaybeUninit<f32>>(),
                            y.len(),
                        );
                        matmul_quantized(
                            kernel,
                            (m, n),
                            out,
                            (None, None),
                            None,
                            &x,
                            &packed_int8,
                            true,
                        )
                    }
                }
                std::hint::black_box(&y);
            });
            let flops = 2.0 * (m * n * k) as f64;
            println!(
                "{}",
                serde_json::json!({
                    "m": m, "k": k, "n": n,
                    "kernel": compute.kernel_name(),
                    "median_s": s,
                    "gflops": flops / s / 1e9,
                    "threads": rayon::current_num_threads(),
                })
            );
        }
    }
}
