//! bf16 compute through the command line, on every kernel this CPU has (forced with
//! `UNIDWM_BF16_KERNEL`): `encode --precision bf16` on the DINOv3 and DC-AE parity fixtures must
//! be within 1.5x of PyTorch bf16 autocast's error against the same f32 reference
//! (`tests/fixtures/bf16_autocast_errors.json`, from `tools/check_bf16_accuracy.py --write`),
//! and `info` must report the precision and kernel in force.

mod common;

use candle_core::D;
use common::accuracy::*;
use common::*;

fn kernels_here() -> Vec<&'static str> {
    unidwm::precision::features()
        .kernels()
        .into_iter()
        .map(|k| k.name())
        .collect()
}

#[test]
fn encode_in_bf16_is_as_accurate_as_autocast_on_every_kernel() {
    let kernels = kernels_here();
    if kernels.is_empty() {
        eprintln!("this CPU has no bf16 kernel; nothing to check");
        return;
    }
    let bar = bar("bf16_autocast_errors.json");
    let dinov3 = load_tensors(&fixtures().join("dinov3").join("reference.safetensors"));
    let dcae = load_tensors(&fixtures().join("dcae").join("reference.safetensors"));
    for kernel in kernels {
        for name in ["registers-gelu", "gated-silu"] {
            let ours = encode(
                ("bf16", kernel),
                &fixtures().join("dinov3").join(name),
                false,
            );
            let reference = &dinov3[&format!("{name}.last_hidden_state")];
            check(
                &bar,
                (&format!("dinov3/{name}"), kernel, "autocast"),
                errors(&ours["features"], reference, D::Minus1),
            );
        }
        for name in ["mixed-f16", "conv-interp-f4"] {
            let decode = dcae.contains_key(&format!("{name}.reconstruction"));
            let ours = encode(
                ("bf16", kernel),
                &fixtures().join("dcae").join(name),
                decode,
            );
            let latent = &dcae[&format!("{name}.latent")];
            check(
                &bar,
                (&format!("dcae/{name}/latent"), kernel, "autocast"),
                errors(&ours["latent"], latent, D::Minus(3)),
            );
            if decode {
                let rec = ours["reconstruction"].narrow(0, RECONSTRUCTED, 1).unwrap();
                let reference = &dcae[&format!("{name}.reconstruction")];
                check(
                    &bar,
                    (&format!("dcae/{name}/reconstruction"), kernel, "autocast"),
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
    // auto (the default) times f32 and every bf16 and int8 kernel here on the preset's GEMM
    // shapes, takes the fastest (never one slower than f32) and reports what it measured and
    // checked.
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
    expected.extend(
        unidwm::precision::features()
            .int8_kernels()
            .into_iter()
            .map(|k| k.name()),
    );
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
