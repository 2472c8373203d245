//! A bounded load benchmark of `unidwm serve` on loopback: p50 / p99 latency and throughput of
//! `/v1/plan` at several concurrencies, against the bare pipeline time of the same request.
//!
//!     cargo run --release --example server_load -- [REQUESTS_PER_LEVEL] [CONCURRENCY ...]
//!
//! Starts the server in-process with the embedded model on free loopback ports.

use std::time::{Duration, Instant};

#[path = "support/mod.rs"]
mod support;

use unidwm::domain::{DrivingCommand, EgoInput};
use unidwm::embedded::embedded_model;
use unidwm::image_input::decode_image;
use unidwm::pipeline::Pipeline;
use unidwm::request::{History, PlanRequest, Sampling};

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

#[tokio::main]
async fn main() {
    let mut argv = std::env::args().skip(1);
    let per_level: usize = argv.next().and_then(|s| s.parse().ok()).unwrap_or(32);
    let mut levels: Vec<usize> = argv.filter_map(|s| s.parse().ok()).collect();
    if levels.is_empty() {
        levels = vec![1, 4, 16];
    }
    let frame_path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/images/astronaut_224x384.png"
    );
    let frame = std::fs::read(frame_path).expect("the fixture image");

    // Bare pipeline: decode + plan, in this process, one at a time.
    let pipeline =
        Pipeline::new(embedded_model(&candle_core::Device::Cpu).expect("embedded model"));
    let history = History::new(
        vec![decode_image(&frame, "frame").unwrap()],
        EgoInput::default(),
        DrivingCommand::Unknown,
        &pipeline.limits(),
    )
    .unwrap();
    let request = PlanRequest {
        history,
        sampling: Sampling::default(),
    };
    pipeline.plan(&request).unwrap();
    let mut bare: Vec<f64> = (0..8)
        .map(|_| {
            let t = Instant::now();
            pipeline.plan(&request).unwrap();
            t.elapsed().as_secs_f64()
        })
        .collect();
    bare.sort_by(f64::total_cmp);
    let bare_p50 = percentile(&bare, 0.5);
    drop(pipeline);

    let base = support::serve(
        &["--queue-size".to_string(), "256".to_string()],
        Duration::from_secs(120),
    )
    .await;
    let client = reqwest::Client::new();

    println!("bare pipeline plan (1 frame): p50 {:.1} ms", bare_p50 * 1e3);
    println!("concurrency  requests  p50_ms  p99_ms  req_per_s  overhead_at_p50");
    for &c in &levels {
        let url = format!("{base}/v1/plan");
        let start = Instant::now();
        let mut latencies = Vec::with_capacity(per_level);
        let per_worker = per_level.div_ceil(c);
        let workers = (0..c).map(|_| {
            let (client, url, frame) = (client.clone(), url.clone(), frame.clone());
            async move {
                let mut out = Vec::with_capacity(per_worker);
                for _ in 0..per_worker {
                    let form = reqwest::multipart::Form::new().part(
                        "frame",
                        reqwest::multipart::Part::bytes(frame.clone()).file_name("a.png"),
                    );
                    let t = Instant::now();
                    let r = client
                        .post(&url)
                        .multipart(form)
                        .send()
                        .await
                        .expect("request");
                    assert_eq!(r.status(), 200);
                    r.bytes().await.unwrap();
                    out.push(t.elapsed().as_secs_f64());
                }
                out
            }
        });
        for l in futures_util::future::join_all(workers).await {
            latencies.extend(l);
        }
        let wall = start.elapsed().as_secs_f64();
        latencies.sort_by(f64::total_cmp);
        let p50 = percentile(&latencies, 0.5);
        let overhead = if c == 1 {
            format!("{:.1}%", 100.0 * (p50 - bare_p50) / p50)
        } else {
            "-".into()
        };
        println!(
            "{c:>11}  {:>8}  {:>6.1}  {:>6.1}  {:>9.2}  {overhead:>15}",
            latencies.len(),
            p50 * 1e3,
            percentile(&latencies, 0.99) * 1e3,
            latencies.len() as f64 / wall
        );
    }
}
