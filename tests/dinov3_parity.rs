//! DINOv3 parity against transformers' `DINOv3ViTModel` on perturbed random weights, using the
//! fixtures written by `tools/make_dinov3_fixtures.py` (no Python needed here).

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use unidwm::image_input::{images_to_tensor, read_image, PixelNorm};
use unidwm::static_encoder::StaticEncoder;

const CONFIGS: [&str; 2] = ["registers-gelu", "gated-silu"];
const IMAGES: [&str; 3] = ["coffee.png", "rocket.jpg", "astronaut_224x384.png"];
const TOLERANCE: f32 = 1e-4;

fn dinov3_dir() -> std::path::PathBuf {
    fixtures().join("dinov3")
}

fn reference() -> std::collections::HashMap<String, Tensor> {
    load_tensors(&dinov3_dir().join("reference.safetensors"))
}

#[test]
fn model_matches_transformers_on_reference_pixels() {
    let reference = reference();
    let pixels = &reference["pixel_values"];
    for name in CONFIGS {
        let encoder = StaticEncoder::load(
            &dinov3_dir().join(name),
            &Device::Cpu,
            unidwm::precision::Compute::F32,
        )
        .unwrap();
        let features = encoder.encode_pixels(pixels).unwrap().features;
        let expected = &reference[&format!("{name}.last_hidden_state")];
        let err = max_abs_diff(&features, expected);
        println!(
            "{name}: max abs error {err:.3e} (max |x| {:.3})",
            max_abs(expected)
        );
        assert!(err <= TOLERANCE, "{name}: max abs error {err:.3e}");
    }
}

#[test]
fn preprocessing_matches_transformers_image_processor() {
    let reference = reference();
    let expected = &reference["pixel_values"];
    let images: Vec<_> = IMAGES
        .iter()
        .map(|n| read_image(&fixtures().join("images").join(n)).unwrap())
        .collect();
    let ours = images_to_tensor(&images, 224, 384, PixelNorm::imagenet(), &Device::Cpu).unwrap();
    for (i, name) in IMAGES.iter().enumerate() {
        let err = max_abs_diff(&ours.get(i).unwrap(), &expected.get(i).unwrap());
        println!("{name}: max abs error {err:.3e}");
        assert!(err <= 1e-5, "{name}: preprocessing max abs error {err:.3e}");
    }
}

#[test]
fn encode_command_reproduces_last_hidden_state() {
    let reference = reference();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("features.safetensors");
    let images: Vec<String> = IMAGES
        .iter()
        .map(|n| fixtures().join("images").join(n).display().to_string())
        .collect();
    let encoder = dinov3_dir().join("registers-gelu").display().to_string();
    let mut args = vec![
        "encode",
        "--encoder",
        &encoder,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend(images.iter().map(String::as_str));
    let run = unidwm(&args);
    assert_eq!(run.code, Some(0), "stderr: {}", run.stderr);
    let features = &load_tensors(&out)["features"];
    assert_eq!(features.dtype(), DType::F32);
    assert_eq!(features.dims(), &[3, 1 + 4 + 14 * 24, 96]);
    let err = max_abs_diff(features, &reference["registers-gelu.last_hidden_state"]);
    assert!(err <= TOLERANCE, "max abs error {err:.3e}");
}

#[test]
fn encode_accepts_other_multiples_of_the_patch() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("f.safetensors");
    let image = fixtures().join("images").join("coffee.png");
    let encoder = dinov3_dir().join("gated-silu");
    let run = unidwm(&[
        "encode",
        "--encoder",
        encoder.to_str().unwrap(),
        "--size",
        "64x96",
        "--out",
        out.to_str().unwrap(),
        image.to_str().unwrap(),
    ]);
    assert_eq!(run.code, Some(0), "stderr: {}", run.stderr);
    let features = &load_tensors(&out)["features"];
    // patch 32: 2 x 3 patches + cls, no registers.
    assert_eq!(features.dims(), &[1, 7, 64]);
}

#[test]
fn sharded_checkpoint_loads_the_same_model() {
    // transformers writes large checkpoints as shards listed in model.safetensors.index.json.
    let source = dinov3_dir().join("registers-gelu");
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(source.join("config.json"), dir.path().join("config.json")).unwrap();
    let tensors = load_tensors(&source.join("model.safetensors"));
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let (first, second) = names.split_at(names.len() / 2);
    let mut weight_map = serde_json::Map::new();
    for (file, part) in [
        ("model-00001-of-00002.safetensors", first),
        ("model-00002-of-00002.safetensors", second),
    ] {
        let shard: std::collections::HashMap<String, Tensor> = part
            .iter()
            .map(|n| ((*n).clone(), tensors[*n].clone()))
            .collect();
        candle_core::safetensors::save(&shard, dir.path().join(file)).unwrap();
        for n in part {
            weight_map.insert((*n).clone(), file.into());
        }
    }
    let index = serde_json::json!({"metadata": {}, "weight_map": weight_map});
    std::fs::write(
        dir.path().join("model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();

    let reference = reference();
    let encoder =
        StaticEncoder::load(dir.path(), &Device::Cpu, unidwm::precision::Compute::F32).unwrap();
    let features = encoder
        .encode_pixels(&reference["pixel_values"])
        .unwrap()
        .features;
    let err = max_abs_diff(&features, &reference["registers-gelu.last_hidden_state"]);
    assert!(err <= TOLERANCE, "max abs error {err:.3e}");
}
