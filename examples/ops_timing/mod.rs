//! What the per-operation benchmarks share: the precision from the first argument, and a timer
//! that prints each operation's mean time and GFLOP/s.

use std::time::Instant;

use unidwm::precision::{Compute, Precision};

/// The kernel of the first argument, a `--precision` value: f32 (the default), bf16 or auto.
pub fn compute_from_args() -> Compute {
    let precision = match std::env::args().nth(1).as_deref() {
        None | Some("f32") => Precision::F32,
        Some("bf16") => Precision::Bf16,
        Some("auto") => Precision::Auto,
        Some(other) => panic!("unknown precision `{other}` (f32, bf16 or auto)"),
    };
    let compute = precision.resolve().expect("precision");
    println!("precision: {compute}");
    compute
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
