//! bf16 compute through the command line, on every kernel this CPU has (forced with
//! `UNIDWM_BF16_KERNEL`): `encode --precision bf16` on the DINOv3 and DC-AE parity fixtures must
//! be within 1.5x of PyTorch bf16 autocast's error against the same f32 reference
//! (`tests/fixtures/bf16_autocast_errors.json`, from `tools/check_bf16_accuracy.py --write`),
//! and `info` must report the precision and kernel in force.

mod common;

use std::process::Command;

use candle_core::{DType, Tensor, D};
use common::*;

const IMAGES: [&str; 3] = ["coffee.png", "rocket.jpg", "astronaut_224x384.png"];
/// The image the DC-AE reconstruction fixture decodes (the one already at 224x384).
const RECONSTRUCTED: usize = 2;

fn kernels_here() -> Vec<&'static str> {
    unidwm::bf16::features()
        .kernels()
        .into_iter()
        .map(|k| k.name())
        .collect()
}

/// `unidwm args...` with `UNIDWM_BF16_KERNEL=kernel` (and no inherited precision).
fn run_with_kernel(kernel: &str, args: &[&str]) -> Run {
    run(Command::new(env!("CARGO_BIN_EXE_unidwm"))
        .args(args)
        .env("UNIDWM_BF16_KERNEL", kernel)
        .env_remove("UNIDWM_PRECISION"))
}

/// (max abs error / max |reference|, 1 - mean cosine similarity over `dim`).
fn errors(x: &Tensor, reference: &Tensor, dim: D) -> (f64, f64) {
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

fn autocast_errors() -> serde_json::Value {
    let path = fixtures().join("bf16_autocast_errors.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn check(bar: &serde_json::Value, name: &str, kernel: &str, (rel_max, cos_dist): (f64, f64)) {
    let limit = bar["bar"].as_f64().unwrap();
    let theirs = &bar["checks"][name];
    let (a_rel, a_cos) = (
        theirs["rel_max"].as_f64().unwrap(),
        theirs["cos_dist"].as_f64().unwrap(),
    );
    println!(
        "{kernel} {name}: rel_max {rel_max:.3e} ({:.2}x autocast), cos_dist {cos_dist:.3e} ({:.2}x)",
        rel_max / a_rel,
        cos_dist / a_cos
    );
    assert!(
        rel_max <= limit * a_rel,
        "{kernel} {name}: rel_max {rel_max:.3e} vs autocast {a_rel:.3e}"
    );
    assert!(
        cos_dist <= limit * a_cos,
        "{kernel} {name}: cos_dist {cos_dist:.3e} vs autocast {a_cos:.3e}"
    );
    // bf16 must actually have run: f32 is within 1e-4 of the reference, bf16 is not that close.
    assert!(
        rel_max > 1e-4,
        "{kernel} {name}: error {rel_max:.3e} looks like f32"
    );
}

fn encode(
    kernel: &str,
    folder: &std::path::Path,
    decode: bool,
) -> std::collections::HashMap<String, Tensor> {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.safetensors");
    let images: Vec<String> = IMAGES
        .iter()
        .map(|n| fixtures().join("images").join(n).display().to_string())
        .collect();
    let mut args = vec![
        "encode",
        "--precision",
        "bf16",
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

#[test]
fn encode_in_bf16_is_as_accurate_as_autocast_on_every_kernel() {
    let kernels = kernels_here();
    if kernels.is_empty() {
        eprintln!("this CPU has no bf16 kernel; nothing to check");
        return;
    }
    let bar = autocast_errors();
    let dinov3 = load_tensors(&fixtures().join("dinov3").join("reference.safetensors"));
    let dcae = load_tensors(&fixtures().join("dcae").join("reference.safetensors"));
    for kernel in kernels {
        for name in ["registers-gelu", "gated-silu"] {
            let ours = encode(kernel, &fixtures().join("dinov3").join(name), false);
            let reference = &dinov3[&format!("{name}.last_hidden_state")];
            check(
                &bar,
                &format!("dinov3/{name}"),
                kernel,
                errors(&ours["features"], reference, D::Minus1),
            );
        }
        for name in ["mixed-f16", "conv-interp-f4"] {
            let decode = dcae.contains_key(&format!("{name}.reconstruction"));
            let ours = encode(kernel, &fixtures().join("dcae").join(name), decode);
            let latent = &dcae[&format!("{name}.latent")];
            check(
                &bar,
                &format!("dcae/{name}/latent"),
                kernel,
                errors(&ours["latent"], latent, D::Minus(3)),
            );
            if decode {
                let rec = ours["reconstruction"].narrow(0, RECONSTRUCTED, 1).unwrap();
                let reference = &dcae[&format!("{name}.reconstruction")];
                check(
                    &bar,
                    &format!("dcae/{name}/reconstruction"),
                    kernel,
                    errors(&rec, reference, D::Minus(3)),
                );
            }
        }
    }
}

#[test]
fn info_reports_the_precision_and_the_forced_kernel() {
    let json = |run: &Run| -> serde_json::Value {
        assert_eq!(run.code, Some(0), "{}", run.stderr);
        serde_json::from_str(&run.stdout).unwrap()
    };
    let here = kernels_here();
    for kernel in ["amx", "avx512-bf16"] {
        let run = run_with_kernel(kernel, &["info", "--preset", "tiny", "--precision", "bf16"]);
        if here.contains(&kernel) {
            let v = json(&run);
            assert_eq!(v["precision"], "bf16");
            assert_eq!(v["kernel"], kernel);
        } else {
            assert_clean_failure(&run, &["UNIDWM_BF16_KERNEL", kernel]);
        }
        // f32 ignores the kernel override.
        let v = json(&run_with_kernel(
            kernel,
            &["info", "--preset", "tiny", "--precision", "f32"],
        ));
        assert_eq!(
            (v["precision"].as_str(), v["kernel"].as_str()),
            (Some("f32"), Some("f32"))
        );
    }
    // auto (the default) times f32 and every kernel here on the preset's GEMM shapes, takes
    // the fastest (never one slower than f32) and reports what it measured and checked.
    let v = json(&run_with_kernel("", &["info", "--preset", "tiny"]));
    let report = &v["kernels"];
    assert_eq!(report["requested"], "auto", "{v}");
    assert_eq!(report["kernel"], v["kernel"], "{v}");
    let timed: Vec<&str> = report["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["kernel"].as_str().unwrap())
        .collect();
    let mut expected = vec!["f32"];
    expected.extend(&here);
    assert_eq!(timed, expected, "{v}");
    let speed = |k: &str| {
        report["candidates"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["kernel"] == k)
            .map(|c| c["gflops"].as_f64().unwrap())
            .unwrap()
    };
    let chosen = v["kernel"].as_str().unwrap();
    assert!(speed(chosen) >= speed("f32"), "{v}");
    assert_eq!(report["self_check"]["passed"], true, "{v}");
    assert_eq!(report["self_check"]["kernel"], chosen, "{v}");
    assert!(!report["cpu"]["model"].as_str().unwrap().is_empty(), "{v}");
    let run = run_with_kernel("tpu", &["info", "--preset", "tiny", "--precision", "bf16"]);
    assert_clean_failure(&run, &["unknown kernel"]);
}
