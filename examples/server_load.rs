//! A bounded load benchmark of `unidwm serve` on loopback: p50 / p99 latency and throughput of
//! `/v1/plan` at several concurrencies, against the bare pipeline time of the same request;
//! then the latency of plans sent one at a time while 3 long predicts (16 frames at 200 steps)
//! run, against the idle latency.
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

/// A multipart body of one PNG frame.
fn frame_form(frame: Vec<u8>) -> reqwest::multipart::Form {
    reqwest::multipart::Form::new().part(
        "frame",
        reqwest::multipart::Part::bytes(frame).file_name("a.png"),
    )
}

/// Sends one plan of `frame` and returns its latency in seconds.
async fn timed_plan(client: &reqwest::Client, url: &str, frame: &[u8]) -> f64 {
    let form = frame_form(frame.to_vec());
    let t = Instant::now();
    let r = client
        .post(url)
        .multipart(form)
        .send()
        .await
        .expect("request");
    assert_eq!(r.status(), 200);
    r.bytes().await.unwrap();
    t.elapsed().as_secs_f64()
}

/// The latency percentile `p` (0 to 1) of ascending `sorted` latencies.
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
    let bare_p50 = bare_plan_p50(&frame);

    let flags = ["--queue-size", "256", "--request-timeout-s", "600"];
    let base = support::serve(&flags.map(String::from), Duration::from_secs(120)).await;
    let client = reqwest::Client::new();

    println!("bare pipeline plan (1 frame): p50 {:.1} ms", bare_p50 * 1e3);
    let idle_p50 = print_levels(&client, &base, &frame, &levels, per_level, bare_p50).await;
    print_plans_behind_predicts(&client, &base, &frame, per_level, idle_p50).await;
    print_steps(
        &client
            .get(format!("{base}/metrics"))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap(),
    );
}

/// The median time of the bare pipeline (decode + plan, in this process, one at a time) on
/// `frame`.
fn bare_plan_p50(frame: &[u8]) -> f64 {
    let pipeline = Pipeline::new(
        embedded_model(&candle_core::Device::Cpu, unidwm::precision::Compute::F32)
            .expect("embedded model"),
    );
    let history = History::from_images(
        &[decode_image(frame, "frame").unwrap()],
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
    percentile(&bare, 0.5)
}

/// Prints the latency and throughput of `per_level` plans at each concurrency of `levels`;
/// the p50 at concurrency 1, if measured.
async fn print_levels(
    client: &reqwest::Client,
    base: &str,
    frame: &[u8],
    levels: &[usize],
    per_level: usize,
    bare_p50: f64,
) -> Option<f64> {
    println!("concurrency  requests  p50_ms  p99_ms  req_per_s  overhead_at_p50");
    let mut throughput = Vec::new();
    let mut idle_p50 = None;
    for &c in levels {
        let url = format!("{base}/v1/plan");
        let start = Instant::now();
        let mut latencies = Vec::with_capacity(per_level);
        let per_worker = per_level.div_ceil(c);
        let workers = (0..c).map(|_| {
            let (client, url, frame) = (client.clone(), url.clone(), frame.to_vec());
            async move {
                let mut out = Vec::with_capacity(per_worker);
                for _ in 0..per_worker {
                    out.push(timed_plan(&client, &url, &frame).await);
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
        let rate = latencies.len() as f64 / wall;
        println!(
            "{c:>11}  {:>8}  {:>6.1}  {:>6.1}  {:>9.2}  {overhead:>15}",
            latencies.len(),
            p50 * 1e3,
            percentile(&latencies, 0.99) * 1e3,
            rate
        );
        if c == 1 {
            idle_p50 = Some(p50);
        }
        throughput.push((c, rate));
    }
    if let (Some(&(1, base_rate)), Some(&(top, top_rate))) = (throughput.first(), throughput.last())
    {
        println!(
            "req/s at concurrency {top} / concurrency 1: {:.2}",
            top_rate / base_rate
        );
    }
    idle_p50
}

/// Prints the latency of `per_level` plans sent one at a time behind 3 long predicts (the
/// engine interleaves them at every Euler step), against the idle p50.
async fn print_plans_behind_predicts(
    client: &reqwest::Client,
    base: &str,
    frame: &[u8],
    per_level: usize,
    idle_p50: Option<f64>,
) {
    let predict_url = format!("{base}/v1/predict?horizon=16&steps=200");
    let predicts: Vec<_> = (0..3)
        .map(|_| {
            let (client, url, frame) = (client.clone(), predict_url.clone(), frame.to_vec());
            tokio::spawn(async move { client.post(&url).multipart(frame_form(frame)).send().await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let url = format!("{base}/v1/plan");
    let mut behind = Vec::with_capacity(per_level);
    for _ in 0..per_level {
        behind.push(timed_plan(client, &url, frame).await);
    }
    let predicts_running = predicts.iter().filter(|p| !p.is_finished()).count();
    for p in predicts {
        p.abort(); // the client leaves; the engine stops those predicts at their next step
    }
    behind.sort_by(f64::total_cmp);
    let p99 = percentile(&behind, 0.99);
    println!(
        "plans behind 3 long predicts ({predicts_running} still running at the end): p50 {:.1} ms, p99 {:.1} ms",
        percentile(&behind, 0.5) * 1e3,
        p99 * 1e3
    );
    if let Some(idle) = idle_p50 {
        println!("p99 behind predicts / idle p50: {:.2}", p99 / idle);
    }
}

/// Mean time and requests per engine step, by step, from the server's metrics.
fn print_steps(metrics: &str) {
    let value = |series: &str| -> f64 {
        metrics
            .lines()
            .find(|l| l.starts_with(series))
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0)
    };
    println!("engine step   count  mean_ms  mean_requests");
    for step in ["encode", "trajectory", "decode", "frame"] {
        let label = format!("{{step=\"{step}\"}}");
        let count = value(&format!("unidwm_engine_step_seconds_count{label}"));
        if count == 0.0 {
            continue;
        }
        let seconds = value(&format!("unidwm_engine_step_seconds_sum{label}"));
        let requests = value(&format!("unidwm_engine_step_requests_sum{label}"));
        println!(
            "{step:<12} {count:>6}  {:>7.2}  {:>13.2}",
            1e3 * seconds / count,
            requests / count
        );
    }
}
