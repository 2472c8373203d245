//! `unidwm encode` fails on bad input with one line naming the file and the problem.

mod common;

use std::path::Path;

use candle_core::{Device, Tensor};
use common::*;

fn encoder_fixture() -> std::path::PathBuf {
    fixtures().join("dinov3").join("registers-gelu")
}

fn image_fixture() -> String {
    fixtures()
        .join("images")
        .join("coffee.png")
        .display()
        .to_string()
}

fn encode(encoder: &Path, size: &str, images: &[&str]) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("f.safetensors");
    let mut args = vec![
        "encode",
        "--encoder",
        encoder.to_str().unwrap(),
        "--size",
        size,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(images);
    unidwm(&args)
}

/// A copy of the fixture encoder folder with its checkpoint edited by `edit`.
fn edited_encoder(
    edit: impl FnOnce(&mut std::collections::HashMap<String, Tensor>),
) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        encoder_fixture().join("config.json"),
        dir.path().join("config.json"),
    )
    .unwrap();
    let mut tensors = load_tensors(&encoder_fixture().join("model.safetensors"));
    edit(&mut tensors);
    candle_core::safetensors::save(&tensors, dir.path().join("model.safetensors")).unwrap();
    dir
}

#[test]
fn missing_image() {
    let run = encode(&encoder_fixture(), "224x384", &["/nonexistent/frame.png"]);
    assert_clean_failure(&run, &["/nonexistent/frame.png", "No such file"]);
}

#[test]
fn not_an_image() {
    let dir = tempfile::tempdir().unwrap();
    let bogus = dir.path().join("notes.png");
    std::fs::write(&bogus, b"this is text, not pixels").unwrap();
    let run = encode(&encoder_fixture(), "224x384", &[bogus.to_str().unwrap()]);
    assert_clean_failure(&run, &["notes.png", "not a decodable PNG or JPEG"]);
}

#[test]
fn truncated_png() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(image_fixture()).unwrap();
    let cut = dir.path().join("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let run = encode(&encoder_fixture(), "224x384", &[cut.to_str().unwrap()]);
    assert_clean_failure(&run, &["cut.png", "truncated PNG data"]);
}

#[test]
fn truncated_jpeg() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixtures().join("images").join("rocket.jpg")).unwrap();
    let cut = dir.path().join("cut.jpg");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let run = encode(&encoder_fixture(), "224x384", &[cut.to_str().unwrap()]);
    assert_clean_failure(&run, &["cut.jpg", "truncated JPEG data"]);
}

#[test]
fn corrupt_jpeg() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.jpg");
    std::fs::write(&bad, b"\xff\xd8\xff\xe0 not really a jpeg stream").unwrap();
    let run = encode(&encoder_fixture(), "224x384", &[bad.to_str().unwrap()]);
    assert_clean_failure(&run, &["bad.jpg", "not a decodable PNG or JPEG"]);
}

#[test]
fn unknown_model_type() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("config.json"),
        r#"{"model_type": "resnet"}"#,
    )
    .unwrap();
    let run = encode(dir.path(), "224x384", &[&image_fixture()]);
    assert_clean_failure(&run, &["config.json", "unsupported model_type `resnet`"]);
}

#[test]
fn missing_folder_and_config() {
    let run = encode(
        Path::new("/nonexistent/encoder"),
        "224x384",
        &[&image_fixture()],
    );
    assert_clean_failure(&run, &["/nonexistent/encoder", "not found"]);
    let dir = tempfile::tempdir().unwrap();
    let run = encode(dir.path(), "224x384", &[&image_fixture()]);
    assert_clean_failure(&run, &["config.json", "No such file"]);
}

#[test]
fn missing_tensor() {
    let dir = edited_encoder(|t| {
        t.remove("layer.1.mlp.up_proj.bias");
    });
    let run = encode(dir.path(), "224x384", &[&image_fixture()]);
    assert_clean_failure(
        &run,
        &[
            "model.safetensors",
            "missing tensor `layer.1.mlp.up_proj.bias`",
        ],
    );
}

#[test]
fn misshaped_and_unexpected_tensors_are_listed_together() {
    let dir = edited_encoder(|t| {
        t.insert(
            "layer.0.attention.q_proj.weight".into(),
            Tensor::zeros((96, 95), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
        t.insert(
            "layer.7.extra".into(),
            Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let run = encode(dir.path(), "224x384", &[&image_fixture()]);
    assert_clean_failure(
        &run,
        &[
            "model.safetensors",
            "`layer.0.attention.q_proj.weight` has shape [96, 95], expected [96, 96]",
            "unexpected tensors [\"layer.7.extra\"]",
        ],
    );
}

#[test]
fn size_not_a_multiple_of_the_patch() {
    let run = encode(&encoder_fixture(), "225x384", &[&image_fixture()]);
    assert_clean_failure(&run, &["--size", "225x384", "patch size 16"]);
}

#[test]
fn malformed_size_flag() {
    let run = encode(&encoder_fixture(), "big", &[&image_fixture()]);
    assert_ne!(run.code, Some(0));
    assert!(
        run.stderr.contains("--size") && run.stderr.contains("HEIGHTxWIDTH"),
        "{}",
        run.stderr
    );
    assert!(!run.stderr.contains("panicked"));
}
