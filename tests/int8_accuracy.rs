//! int8 compute through the command line, on every int8 kernel this CPU has: `encode
//! --precision int8` on the DINOv3 and DC-AE parity fixtures must be within 1.5x of PyTorch's
//! dynamic int8 quantisation's error (`quantize_dynamic` of every `nn.Linear`) against the
//! same f32 reference (`tests/fixtures/int8_dynamic_errors.json`, from
//! `tools/check_int8_accuracy.py --write`), and so must `--precision int8+bf16` where the CPU
//! has both kinds of kernel; `info` must report int8 where asked.

mod common;

use candle_core::D;
use common::accuracy::*;
use common::*;

fn int8_kernels_here() -> Vec<&'static str> {
    unidwm::precision::features()
        .int8_kernels()
        .into_iter()
        .map(|k| k.name())
        .collect()
}

#[test]
fn encode_in_int8_is_as_accurate_as_torch_dynamic_quantization() {
    let kernels = int8_kernels_here();
    if kernels.is_empty() {
        println!("SKIPPED int8 accuracy: this CPU has no int8 kernel (AVX2)");
        return;
    }
    // `resolve` takes the first int8 kernel, and there is no override to force another: the
    // kernels agree bit for bit (the kernels crate's `the_int8_product_is_exact_on_the_rounded_
    // inputs` runs each one this CPU has), so the first stands for all of them here.
    check_against_torch_dynamic("int8", kernels[0]);
}

/// `int8+bf16`, what `auto` runs where int8 and bf16 both beat f32, holds int8's bar: its
/// bf16 convolutions and attention products add bf16's error (a third of int8's or less) to
/// int8's.
#[test]
fn int8_with_bf16_for_the_rest_holds_the_int8_bar() {
    let here = unidwm::precision::features();
    match (int8_kernels_here().first(), here.kernels().first()) {
        (Some(kernel), Some(bf16)) => {
            check_against_torch_dynamic("int8+bf16", &format!("{kernel}+{}", bf16.name()))
        }
        _ => println!("SKIPPED int8+bf16 accuracy: this CPU lacks an int8 or a bf16 kernel"),
    }
}

/// `encode --precision <precision>` on the DINOv3 and DC-AE parity fixtures against the f32
/// reference, within 1.5x of PyTorch's dynamic quantisation's errors.
fn check_against_torch_dynamic(precision: &str, kernel: &str) {
    let bar = bar("int8_dynamic_errors.json");
    let dinov3 = load_tensors(&fixtures().join("dinov3").join("reference.safetensors"));
    let dcae = load_tensors(&fixtures().join("dcae").join("reference.safetensors"));
    for name in ["registers-gelu", "gated-silu"] {
        let ours = encode(
            (precision, ""),
            &fixtures().join("dinov3").join(name),
            false,
        );
        let reference = &dinov3[&format!("{name}.last_hidden_state")];
        check(
            &bar,
            (&format!("dinov3/{name}"), kernel, "torch quantize_dynamic"),
            errors(&ours["features"], reference, D::Minus1),
        );
    }
    for name in ["mixed-f16", "conv-interp-f4"] {
        let ours = encode((precision, ""), &fixtures().join("dcae").join(name), false);
        check(
            &bar,
            (
                &format!("dcae/{name}/latent"),
                kernel,
                "torch quantize_dynamic",
            ),
            errors(
                &ours["latent"],
                &dcae[&format!("{name}.latent")],
                D::Minus(3),
            ),
        );
    }
}

#[test]
fn info_reports_int8_or_why_not() {
    let run = unidwm(&["info", "--preset", "tiny", "--precision", "int8"]);
    if int8_kernels_here().is_empty() {
        assert_clean_failure(&run, &["int8", "AVX2"]);
        println!("SKIPPED info under int8: this CPU has no int8 kernel (AVX2)");
        return;
    }
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let v: serde_json::Value = serde_json::from_str(&run.stdout).unwrap();
    assert_eq!(v["precision"], "int8", "{v}");
    assert_eq!(v["kernel"], int8_kernels_here()[0], "{v}");
    assert_eq!(v["kernels"]["self_check"]["passed"], true, "{v}");
}
