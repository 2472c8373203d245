//! A streaming session's push against a stateless plan of the same window, on loopback:
//! median latency of `POST /v1/sessions/{id}/frames` (one new frame; the window's other frames
//! are already encoded) and of `POST /v1/plan` with the window's four frames, alternated in
//! one run, and their ratio.
//!
//!     cargo run --release --example session_bench -- [--model DIR] [--pushes N]
//!
//! Starts the server in-process (the embedded model without `--model`) on free loopback ports.

use std::time::{Duration, Instant};

#[path = "support/mod.rs"]
mod support;

use clap::Parser;
use image::RgbImage;
use unidwm::export::png_bytes;

#[derive(Parser)]
struct Args {
    /// A model directory (`unidwm init --preset unidwm-dinov3-b`); the embedded default when
    /// absent.
    #[arg(long)]
    model: Option<String>,
    /// Timed pushes (and as many stateless plans).
    #[arg(long, default_value_t = 8)]
    pushes: usize,
    /// Frame size as HEIGHTxWIDTH (resized to the model's input by the server).
    #[arg(long, default_value = "224x384")]
    size: String,
}

/// The median of `v`.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// A PNG frame whose content depends on `k`.
fn frame(k: usize, h: u32, w: u32) -> Vec<u8> {
    let image = RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            ((x + 3 * k as u32) % 256) as u8,
            ((y * 2 + k as u32) % 256) as u8,
            ((x ^ y) % 256) as u8,
        ])
    });
    png_bytes(&image).expect("PNG encoding")
}

/// Sends `request` and parses its answer as JSON.
async fn json_answer(request: reqwest::RequestBuilder) -> serde_json::Value {
    request.send().await.unwrap().json().await.unwrap()
}

/// A multipart `frame` part holding the PNG `bytes`.
fn frame_part(bytes: &[u8]) -> reqwest::multipart::Part {
    reqwest::multipart::Part::bytes(bytes.to_vec()).file_name("frame.png")
}

#[tokio::main]
async fn main() {
    let args = Args::parse();
    let (h, w) = args
        .size
        .split_once('x')
        .map(|(h, w)| (h.parse().unwrap(), w.parse().unwrap()))
        .expect("--size HEIGHTxWIDTH");
    let mut extra = vec!["--request-timeout-s".to_string(), "600".to_string()];
    if let Some(m) = &args.model {
        extra.extend(["--model".to_string(), m.clone()]);
    }
    let base = support::serve(&extra, Duration::from_secs(900)).await;
    let client = reqwest::Client::new();
    let model = json_answer(client.get(format!("{base}/v2/models/unidwm"))).await;
    let frames: Vec<Vec<u8>> = (0..args.pushes + 4).map(|k| frame(k, h, w)).collect();
    let created = json_answer(
        client
            .post(format!("{base}/v1/sessions"))
            .json(&serde_json::json!({"command": "straight", "ttl_s": 3600})),
    )
    .await;
    let id = created["session_id"].as_str().unwrap().to_string();
    let push = |k: usize| {
        let form = reqwest::multipart::Form::new().part("frame", frame_part(&frames[k]));
        client
            .post(format!("{base}/v1/sessions/{id}/frames"))
            .multipart(form)
            .send()
    };
    let plan = |k: usize| {
        let mut form = reqwest::multipart::Form::new().text("command", "straight");
        for f in &frames[k - 3..=k] {
            form = form.part("frame", frame_part(f));
        }
        client
            .post(format!("{base}/v1/plan"))
            .multipart(form)
            .send()
    };
    // Fill the window (and warm both paths) before timing.
    for k in 0..4 {
        assert_eq!(push(k).await.unwrap().status(), 200);
    }
    assert_eq!(plan(3).await.unwrap().status(), 200);
    let (mut pushes, mut plans) = (Vec::new(), Vec::new());
    for k in 4..4 + args.pushes {
        let t = Instant::now();
        let r = push(k).await.unwrap();
        assert_eq!(r.status(), 200);
        r.bytes().await.unwrap();
        pushes.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let r = plan(k).await.unwrap();
        assert_eq!(r.status(), 200);
        r.bytes().await.unwrap();
        plans.push(t.elapsed().as_secs_f64());
    }
    let (push_s, plan_s) = (median(pushes), median(plans));
    println!(
        "{}",
        serde_json::json!({
            "preset": model["parameters"]["preset"],
            "source": model["parameters"]["source"],
            "frame": [h, w],
            "timed": args.pushes,
            "push_median_s": (push_s * 1e4).round() / 1e4,
            "stateless_plan_4_frames_median_s": (plan_s * 1e4).round() / 1e4,
            "push_over_plan": (push_s / plan_s * 1000.0).round() / 1000.0,
        })
    );
}
