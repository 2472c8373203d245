//! What the accuracy tests of the reduced precisions share: `encode` on the parity fixtures
//! through the command line, the two error measures, and the check against the bar that a
//! Python tool stored beside PyTorch's own error (`tools/check_*_accuracy.py --write`).

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use candle_core::{DType, Tensor, D};

use super::*;

/// The images the parity fixtures encode.
pub const IMAGES: [&str; 3] = ["coffee.png", "rocket.jpg", "astronaut_224x384.png"];
/// The image the DC-AE reconstruction fixture decodes (the one already at 224x384).
pub const RECONSTRUCTED: usize = 2;

/// `unidwm args...` with `UNIDWM_BF16_KERNEL=kernel` (and no inherited precision).
pub fn run_with_kernel(kernel: &str, args: &[&str]) -> Run {
    run(Command::new(env!("CARGO_BIN_EXE_unidwm"))
        .args(args)
        .env("UNIDWM_BF16_KERNEL", kernel)
        .env_remove("UNIDWM_PRECISION"))
}

/// (max abs error / max |reference|, 1 - mean cosine similarity over `dim`).
pub fn errors(x: &Tensor, reference: &Tensor, dim: D) -> (f64, f64) {
    let rel_max = max_abs_diff(x, reference) as f64 / max_abs(reference) as f64;
    let (x, r) = (
        x.to_dtype(DType::F64).unwrap(),
        reference.to_dtype(DType::F64).unwrap(),
    );
    let dot = (&x * &r).unwrap().sum(dim).unwrap();
    let norms = (x.sqr().unwrap().sum(dim).unwrap().sqrt().unwrap()
        * r.sqr().unwrap().sum(dim).unwrap().sqrt().unwrap())
    .unwrap();
    let cos = (dot / norms)
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    (rel_max, 1.0 - cos)
}

/// The bar file `name` in the fixtures: `{"bar": x, "checks": {check: {rel_max, cos_dist}}}`.
pub fn bar(name: &str) -> serde_json::Value {
    let path = fixtures().join(name);
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

/// Asserts `(rel_max, cos_dist)` of check `name` on `path` (a kernel's name) within the bar
/// times PyTorch's error (`theirs`, how the report names PyTorch's setting), and far enough
/// from f32 that the reduced precision visibly ran.
pub fn check(
    bar: &serde_json::Value,
    (name, path, theirs_name): (&str, &str, &str),
    (rel_max, cos_dist): (f64, f64),
) {
    let limit = bar["bar"].as_f64().unwrap();
    let theirs = &bar["checks"][name];
    let (t_rel, t_cos) = (
        theirs["rel_max"].as_f64().unwrap(),
        theirs["cos_dist"].as_f64().unwrap(),
    );
    println!(
        "{path} {name}: rel_max {rel_max:.3e} ({:.2}x {theirs_name}), cos_dist {cos_dist:.3e} ({:.2}x)",
        rel_max / t_rel,
        cos_dist / t_cos
    );
    assert!(
        rel_max <= limit * t_rel,
        "{path} {name}: rel_max {rel_max:.3e} vs {theirs_name} {t_rel:.3e}"
    );
    assert!(
        cos_dist <= limit * t_cos,
        "{path} {name}: cos_dist {cos_dist:.3e} vs {theirs_name} {t_cos:.3e}"
    );
    // The reduced precision must actually have run: f32 is within 1e-4 of the reference.
    assert!(
        rel_max > 1e-4,
        "{path} {name}: error {rel_max:.3e} looks like f32"
    );
}

/// `encode --precision precision` of the fixture images with the encoder in `folder` (and
/// `--decode`), on bf16 kernel `kernel` (empty: the default).
pub fn encode(
    (precision, kernel): (&str, &str),
    folder: &Path,
    decode: bool,
) -> HashMap<String, Tensor> {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.safetensors");
    let images: Vec<String> = IMAGES
        .iter()
        .map(|n| fixtures().join("images").join(n).display().to_string())
        .collect();
    let mut args = vec![
        "encode",
        "--precision",
        precision,
        "--encoder",
        folder.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    if decode {
        args.push("--decode");
    }
    args.extend(images.iter().map(String::as_str));
    let run = run_with_kernel(kernel, &args);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    load_tensors(&out)
}
