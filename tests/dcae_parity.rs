//! DC-AE parity against diffusers' `AutoencoderDC` on perturbed random weights, using the
//! fixtures written by `tools/make_dcae_fixtures.py` (no Python needed here), and the
//! `encode --decode` command.

mod common;

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use common::*;
use unidwm::image_input::{images_to_tensor, read_image, PixelNorm};
use unidwm::static_encoder::StaticEncoder;

const CONFIGS: [&str; 2] = ["mixed-f16", "conv-interp-f4"];
const IMAGES: [&str; 3] = ["coffee.png", "rocket.jpg", "astronaut_224x384.png"];
/// The image whose 224x384 reconstruction is in the fixture (it needs no resize).
const RECONSTRUCTED: usize = 2;
/// Max abs error relative to the reference tensor's max abs value.
const TOLERANCE: f32 = 1e-4;

fn dcae_dir() -> PathBuf {
    fixtures().join("dcae")
}

fn reference() -> HashMap<String, Tensor> {
    load_tensors(&dcae_dir().join("reference.safetensors"))
}

fn image_paths() -> Vec<String> {
    IMAGES
        .iter()
        .map(|n| fixtures().join("images").join(n).display().to_string())
        .collect()
}

/// The fixture images at 224x384 in [-1, 1], as `encode` preprocesses them.
fn image_pixels() -> Tensor {
    let images: Vec<_> = IMAGES
        .iter()
        .map(|n| read_image(&fixtures().join("images").join(n)).unwrap())
        .collect();
    images_to_tensor(&images, 224, 384, PixelNorm::SignedUnit, &Device::Cpu).unwrap()
}

fn assert_close(what: &str, ours: &Tensor, expected: &Tensor) {
    let err = max_abs_diff(ours, expected);
    let scale = max_abs(expected);
    println!(
        "{what}: max abs error {err:.3e}, max |x| {scale:.3}, relative {:.3e}",
        err / scale
    );
    assert!(scale > 0.1, "{what}: reference is all but zero");
    assert!(
        err <= TOLERANCE * scale,
        "{what}: max abs error {err:.3e} (max |x| {scale:.3})"
    );
}

fn load(name: &str) -> StaticEncoder {
    StaticEncoder::load(
        &dcae_dir().join(name),
        &Device::Cpu,
        unidwm::precision::Compute::F32,
    )
    .unwrap()
}

#[test]
fn latents_and_reconstruction_match_diffusers_on_images() {
    let reference = reference();
    let pixels = image_pixels();
    for name in CONFIGS {
        let model = load(name);
        let latent = model.encode_pixels(&pixels).unwrap().features;
        assert_close(
            &format!("{name} latent"),
            &latent,
            &reference[&format!("{name}.latent")],
        );
        if let Some(expected) = reference.get(&format!("{name}.reconstruction")) {
            let one = latent.narrow(0, RECONSTRUCTED, 1).unwrap();
            let reconstruction = model.decode(&one).unwrap();
            assert_eq!(reconstruction.dims(), &[1, 3, 224, 384]);
            assert_close(&format!("{name} reconstruction"), &reconstruction, expected);
        }
    }
}

/// On 16x32 inputs the deepest stages have no more pixels than `attention_head_dim`, so
/// diffusers (and we) switch to quadratic attention there.
#[test]
fn small_inputs_match_diffusers_with_quadratic_attention() {
    let reference = reference();
    let pixels = &reference["small.pixel_values"];
    for name in CONFIGS {
        let model = load(name);
        let latent = model.encode_pixels(pixels).unwrap().features;
        assert_close(
            &format!("small {name} latent"),
            &latent,
            &reference[&format!("small.{name}.latent")],
        );
        // Decode the reference latent, so the decoder is checked on its own.
        let expected_latent = &reference[&format!("small.{name}.latent")];
        let reconstruction = model.decode(expected_latent).unwrap();
        assert_close(
            &format!("small {name} reconstruction"),
            &reconstruction,
            &reference[&format!("small.{name}.reconstruction")],
        );
    }
}

#[test]
fn config_fields_are_read() {
    let StaticEncoder::DcAe(model) = load("mixed-f16") else {
        panic!("mixed-f16 did not load as DC-AE");
    };
    assert_eq!(model.scaling_factor(), 0.41);
    assert_eq!(model.config().spatial_compression(), 16);
    assert!(model.check_input_size(224, 384).is_ok());
    assert!(model.check_input_size(224, 392).is_err());
}

#[test]
fn encode_command_writes_latent_and_reconstruction() {
    let reference = reference();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("dcae.safetensors");
    let images = image_paths();
    let encoder = dcae_dir().join("mixed-f16").display().to_string();
    let mut args = vec![
        "encode",
        "--encoder",
        &encoder,
        "--decode",
        "--batch-size",
        "2",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend(images.iter().map(String::as_str));
    let run = unidwm(&args);
    assert_eq!(run.code, Some(0), "stderr: {}", run.stderr);
    let written = load_tensors(&out);
    let latent = &written["latent"];
    let reconstruction = &written["reconstruction"];
    assert_eq!(latent.dtype(), DType::F32);
    assert_eq!(latent.dims(), &[3, 8, 14, 24]);
    assert_eq!(reconstruction.dtype(), DType::F32);
    assert_eq!(reconstruction.dims(), &[3, 3, 224, 384]);
    assert!(!written.contains_key("features"));
    assert_close("encode latent", latent, &reference["mixed-f16.latent"]);
    assert_close(
        "encode reconstruction",
        &reconstruction.narrow(0, RECONSTRUCTED, 1).unwrap(),
        &reference["mixed-f16.reconstruction"],
    );
}

#[test]
fn encode_without_decode_writes_only_the_latent() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("dcae.safetensors");
    let image = fixtures().join("images").join("coffee.png");
    let encoder = dcae_dir().join("conv-interp-f4");
    let run = unidwm(&[
        "encode",
        "--encoder",
        encoder.to_str().unwrap(),
        "--size",
        "32x48",
        "--out",
        out.to_str().unwrap(),
        image.to_str().unwrap(),
    ]);
    assert_eq!(run.code, Some(0), "stderr: {}", run.stderr);
    let written = load_tensors(&out);
    assert_eq!(written.len(), 1);
    assert_eq!(written["latent"].dims(), &[1, 4, 8, 12]);
}

/// A copy of a fixture folder with its config.json edited by `edit`.
fn edited_config(name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> tempfile::TempDir {
    let src = dcae_dir().join(name);
    let dir = tempfile::tempdir().unwrap();
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap()).unwrap();
    edit(&mut config);
    std::fs::write(dir.path().join("config.json"), config.to_string()).unwrap();
    std::fs::copy(
        src.join("diffusion_pytorch_model.safetensors"),
        dir.path().join("diffusion_pytorch_model.safetensors"),
    )
    .unwrap();
    dir
}

fn encode_run(encoder: &std::path::Path, extra: &[&str]) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.safetensors");
    let image = fixtures().join("images").join("coffee.png");
    let mut args = vec!["encode", "--encoder", encoder.to_str().unwrap()];
    args.extend_from_slice(extra);
    args.extend(["--out", out.to_str().unwrap(), image.to_str().unwrap()]);
    unidwm(&args)
}

#[test]
fn unsupported_block_type_is_a_clean_error() {
    let dir = edited_config("mixed-f16", |c| {
        c["encoder_block_types"][1] = "AttnBlock".into();
    });
    let run = encode_run(dir.path(), &[]);
    assert_clean_failure(
        &run,
        &[
            "config.json",
            "encoder_block_types[1]",
            "unsupported block type `AttnBlock`",
        ],
    );
}

#[test]
fn unsupported_upsample_and_norm_are_clean_errors() {
    let dir = edited_config("mixed-f16", |c| {
        c["upsample_block_type"] = "transposed_conv".into();
    });
    assert_clean_failure(
        &encode_run(dir.path(), &[]),
        &["config.json", "upsample_block_type", "`transposed_conv`"],
    );
    let dir = edited_config("conv-interp-f4", |c| {
        c["decoder_norm_types"] = "layer_norm".into();
    });
    assert_clean_failure(
        &encode_run(dir.path(), &[]),
        &["config.json", "decoder_norm_types[0]", "`layer_norm`"],
    );
}

#[test]
fn decode_on_a_dinov3_folder_is_a_clean_error() {
    let dinov3 = fixtures().join("dinov3").join("registers-gelu");
    let run = encode_run(&dinov3, &["--decode"]);
    assert_clean_failure(&run, &["--decode", "registers-gelu", "not a DC-AE"]);
}

#[test]
fn size_not_a_multiple_of_the_downsampling_is_a_clean_error() {
    let encoder = dcae_dir().join("mixed-f16");
    let run = encode_run(&encoder, &["--size", "224x200"]);
    assert_clean_failure(&run, &["--size", "224x200", "downsampling factor 16"]);
}

#[test]
fn missing_tensor_is_reported() {
    let src = dcae_dir().join("mixed-f16");
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(src.join("config.json"), dir.path().join("config.json")).unwrap();
    let mut tensors = load_tensors(&src.join("diffusion_pytorch_model.safetensors"));
    let name = "decoder.up_blocks.2.1.attn.norm_out.running_var";
    assert!(tensors.remove(name).is_some(), "fixture lacks {name}");
    candle_core::safetensors::save(
        &tensors,
        dir.path().join("diffusion_pytorch_model.safetensors"),
    )
    .unwrap();
    let run = encode_run(dir.path(), &[]);
    assert_clean_failure(
        &run,
        &[
            "diffusion_pytorch_model.safetensors",
            &format!("missing tensor `{name}`"),
        ],
    );
}
