//! `unidwm drive` and `unidwm eval --closed-loop` end to end: the model drives a short episode
//! in process, through a running server's HTTP sessions and through its gRPC Drive stream, and
//! all three give the same episode;
//! `episode.json` holds every pose, plan and score; bad flags fail with one clear line.

mod common;
mod server_support;

use std::path::Path;
use std::process::Command;

use serde_json::Value;
use server_support::{metric, serve_command, Server};
use unidwm_sim::CLOSED_LOOP_DEV_SEEDS;

/// Plans per test episode: the three warm-up frames and a full window of the model's own.
const STEPS: usize = 4;

/// Both sides on the exact f32 path: `auto` picks its kernel by timing, per process.
fn drive(args: &[&str]) -> common::Run {
    common::run(
        Command::new(env!("CARGO_BIN_EXE_unidwm"))
            .env("UNIDWM_PRECISION", "f32")
            .arg("drive")
            .args(args),
    )
}

fn episode(dir: &Path) -> Value {
    let text = std::fs::read_to_string(dir.join("episode.json")).expect("episode.json");
    serde_json::from_str(&text).expect("episode.json is JSON")
}

fn drive_model(seed: u64, out: &Path, server: Option<&str>) -> Value {
    let (seed, steps) = (seed.to_string(), STEPS.to_string());
    let mut args = vec!["--seed", &seed, "--steps", &steps, "--out"];
    args.push(out.to_str().unwrap());
    if let Some(url) = server {
        args.extend(["--server", url]);
    }
    let run = drive(&args);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let summary: Value = serde_json::from_str(run.stdout.trim()).expect("a JSON summary line");
    assert_eq!(summary["planner"], "model");
    episode(out)
}

#[tokio::test]
async fn the_model_drives_the_same_episode_in_process_over_http_and_over_grpc() {
    let mut command = serve_command(&[]);
    command
        .env("UNIDWM_PRECISION", "f32")
        .env("RUST_LOG", "warn");
    let server = Server::spawn_command(command);
    server.wait_ready().await;
    let dir = tempfile::tempdir().unwrap();
    let seed = CLOSED_LOOP_DEV_SEEDS.start + 3;
    let local = drive_model(seed, &dir.path().join("local"), None);
    let remote = drive_model(seed, &dir.path().join("remote"), Some(&server.http));
    let grpc_url = server.grpc.replace("http://", "grpc://");
    let grpc = drive_model(seed, &dir.path().join("grpc"), Some(&grpc_url));

    // 0.5 s per plan at the sim's 0.05 s step, t = 0 included (unless it ended early).
    let poses = local["poses"].as_array().unwrap();
    assert!(
        poses.len() <= STEPS * 10 + 1 && poses.len() > 10,
        "{}",
        poses.len()
    );
    assert_eq!(poses[0].as_array().unwrap().len(), 3);
    let plans: Vec<&Value> = local["steps"].as_array().unwrap().iter().collect();
    assert!(!plans.is_empty());
    assert_eq!(plans[0]["plan"].as_array().unwrap().len(), 8);
    for term in [
        "composite",
        "no_at_fault_collisions",
        "drivable_area_compliance",
        "driving_direction_compliance",
        "making_progress",
        "ego_progress",
        "time_to_collision",
        "speed_limit_compliance",
        "comfort",
    ] {
        let v = local["scores"][term].as_f64();
        assert!(v.is_some_and(|v| (0.0..=1.0).contains(&v)), "{term}: {v:?}");
    }
    // The model moved the car: the poses are not a replay of the start.
    assert_ne!(poses[0], poses[poses.len() - 1]);

    for key in ["poses", "speeds", "steps", "scores", "end"] {
        assert_eq!(
            local[key], remote[key],
            "{key} differs in process and over HTTP"
        );
        assert_eq!(
            local[key], grpc[key],
            "{key} differs in process and over gRPC"
        );
    }
    // The server's sessions were closed after the episodes.
    let text = server.metrics().await;
    assert_eq!(metric(&text, "unidwm_sessions_active"), 0.0, "{text}");
}

/// The events of a `/v1/drive` stream: `(event, data)` in order.
fn sse_events(text: &str) -> Vec<(String, Value)> {
    text.split("\n\n")
        .filter(|block| !block.trim().is_empty())
        .map(|block| {
            let field = |name: &str| {
                block
                    .lines()
                    .filter_map(|l| l.strip_prefix(name))
                    .map(str::trim)
                    .collect::<String>()
            };
            let data = serde_json::from_str(&field("data:")).expect("each event's data is JSON");
            (field("event:"), data)
        })
        .collect()
}

#[tokio::test]
async fn the_server_drives_an_episode_and_streams_each_plan_as_it_is_made() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let seed = CLOSED_LOOP_DEV_SEEDS.start + 3;
    let response = server
        .get(&client, &format!("/v1/drive?seed={seed}&steps={STEPS}"))
        .await;
    assert_eq!(response.status(), 200);
    assert_eq!(
        response.headers()["content-type"],
        "text/event-stream",
        "{:?}",
        response.headers()
    );
    let events = sse_events(&response.text().await.unwrap());
    let (last, steps) = events.split_last().expect("events");
    assert_eq!(last.0, "end", "{last:?}");
    assert_eq!(steps.len(), STEPS, "this seed drives all its plans");
    for (k, (name, step)) in steps.iter().enumerate() {
        assert_eq!(name, "step");
        assert_eq!(step["step"], k);
        assert_eq!(step["plan"].as_array().unwrap().len(), 8);
        let png = base64::Engine::decode(
            &base64::engine::general_purpose::STANDARD,
            step["frame_png_b64"].as_str().unwrap(),
        )
        .unwrap();
        let frame = image::load_from_memory(&png).unwrap();
        assert_eq!((frame.width(), frame.height()), (708, 256));
        let composite = step["scores"]["composite"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&composite), "{composite}");
    }
    assert_eq!(last.1["end"], "completed");
    assert_eq!(last.1["scores"], steps[STEPS - 1].1["scores"]);
    // The drive's session was closed with its stream.
    let text = server.metrics().await;
    assert_eq!(metric(&text, "unidwm_sessions_active"), 0.0, "{text}");

    for (query, field) in [("steps=3", "seed"), ("seed=1&steps=41", "steps")] {
        let refused = server.get(&client, &format!("/v1/drive?{query}")).await;
        assert_eq!(refused.status(), 400, "{query}");
        let body: Value = refused.json().await.unwrap();
        assert_eq!(body["field"], field, "{body}");
    }
}

/// The full episode of constant velocity on the development seed `start + offset`.
fn constant_velocity_episode(offset: u64) -> Value {
    let dir = tempfile::tempdir().unwrap();
    let seed = (CLOSED_LOOP_DEV_SEEDS.start + offset).to_string();
    let out = dir.path().join("cv");
    let run = drive(&[
        "--seed",
        &seed,
        "--planner",
        "constant-velocity",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    episode(&out)
}

#[test]
fn a_baseline_drives_a_full_episode() {
    let e = constant_velocity_episode(5);
    assert_eq!(e["planner"], "constant-velocity");
    let steps = e["steps"].as_array().unwrap().len();
    let poses = e["poses"].as_array().unwrap().len();
    assert_eq!(poses, steps.min(40) * 10 + 1, "end {}", e["end"]);
    assert!(e["collision"].is_null(), "ended {}", e["end"]);
}

/// Constant velocity never brakes: on this seed it runs into a car stopped in its lane, and
/// the episode says what it hit, where and how fast.
#[test]
fn an_episode_ended_by_a_collision_says_what_was_hit() {
    let e = constant_velocity_episode(6);
    assert_eq!(e["end"], "at_fault_collision");
    let c = &e["collision"];
    assert_eq!(c["kind"], "stopped_ahead", "{c}");
    assert_eq!(c["other_speed"], 0.0, "{c}");
    let ahead = c["relative_position"][0].as_f64().unwrap();
    assert!(ahead > 0.0 && ahead < 8.0, "{c}");
    assert!(c["ego_speed"].as_f64().unwrap() > 1.0, "{c}");
    let t = c["t"].as_f64().unwrap();
    assert!((t - e["duration_s"].as_f64().unwrap()).abs() <= 0.5, "{c}");
}

/// The same car standing in the lane, with the shipped default planning: its plan guard reads
/// the car from the model's own depth and stops short of it, and the episode runs its full
/// 20 s without a collision.
#[test]
fn the_default_stops_for_the_car_constant_velocity_runs_into() {
    let dir = tempfile::tempdir().unwrap();
    let seed = (CLOSED_LOOP_DEV_SEEDS.start + 6).to_string();
    let run = drive(&["--seed", &seed, "--out", dir.path().to_str().unwrap()]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let e = episode(dir.path());
    assert_eq!(e["end"], "completed", "{}", e["collision"]);
    assert!(e["collision"].is_null());
    // It came to a stop on the way (the car stands for the whole episode).
    let speeds = e["speeds"].as_array().unwrap();
    let slowest = speeds
        .iter()
        .map(|v| v.as_f64().unwrap())
        .fold(f64::INFINITY, f64::min);
    assert!(slowest < 0.5, "slowest {slowest} m/s");
}

/// `--imagine`: after the first real frame the model plans on frames it imagines, and each
/// imagined step is scored against the sim's render of the same state.
#[test]
fn the_model_drives_on_frames_it_imagines() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("imagine");
    let (seed, steps) = (
        (CLOSED_LOOP_DEV_SEEDS.start + 3).to_string(),
        STEPS.to_string(),
    );
    let run = drive(&[
        "--seed",
        &seed,
        "--steps",
        &steps,
        "--imagine",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let e = episode(&out);
    assert_eq!(e["planner"], "model (imagining)");
    let planned = e["steps"].as_array().unwrap().len();
    let imagined = e["imagination"]["steps"].as_array().unwrap();
    assert_eq!(imagined.len(), planned - 1, "every plan after t = 0");
    for s in imagined {
        let psnr = s["psnr_db"].as_f64().unwrap();
        let apart = s["plan_divergence_m"].as_f64().unwrap();
        assert!(psnr > 8.0 && psnr < 60.0, "{s}");
        assert!(apart.is_finite() && apart >= 0.0, "{s}");
    }
    let pair = image::open(out.join("imagined-01.png")).unwrap();
    assert_eq!(
        (pair.width(), pair.height()),
        (224, 256),
        "imagined above real"
    );
    assert!(!e["imagination"]["per_second"]
        .as_array()
        .unwrap()
        .is_empty());
}

#[test]
fn bad_flags_fail_with_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let cases: [(&[&str], &[&str]); 5] = [
        (
            &["--seed", "1", "--planner", "pid", "--out", out],
            &["--planner pid", "constant-velocity"],
        ),
        (
            &["--seed", "1", "--steps", "41", "--out", out],
            &["--steps 41", "1 to 40"],
        ),
        (
            &[
                "--seed",
                "1",
                "--planner",
                "reference",
                "--server",
                "http://127.0.0.1:1",
                "--out",
                out,
            ],
            &["--server", "reference"],
        ),
        (
            &[
                "--seed",
                "1",
                "--server",
                "https://127.0.0.1:1",
                "--out",
                out,
            ],
            &["--server https://127.0.0.1:1", "grpc://HOST:PORT"],
        ),
        (
            &[
                "--seed",
                "1",
                "--planner",
                "ego-mlp",
                "--imagine",
                "--out",
                out,
            ],
            &["--imagine", "only the model"],
        ),
    ];
    for (args, needles) in cases {
        common::assert_clean_failure(&drive(args), needles);
    }
    let eval = common::unidwm(&["eval", "--closed-loop", "--seeds", "0..10"]);
    common::assert_clean_failure(&eval, &["--seeds 0..10", "12000000..12001000"]);
    let eval = common::unidwm(&[
        "eval",
        "--closed-loop",
        "--seeds",
        "12000000..12000001",
        "--planners",
        "reference,nope",
    ]);
    common::assert_clean_failure(&eval, &["nope", "unknown planner"]);
}

#[test]
fn eval_closed_loop_prints_a_row_per_planner() {
    let run = common::unidwm(&[
        "eval",
        "--closed-loop",
        "--seeds",
        "12000000..12000002",
        "--planners",
        "constant-velocity,reference",
    ]);
    assert_eq!(run.code, Some(0), "{}", run.stdout);
    let (scores, collisions) = run
        .stdout
        .split_once("At-fault collisions by what was hit")
        .expect("a table of collisions by kind");
    let rows: Vec<&str> = scores.lines().filter(|l| l.starts_with("| ")).collect();
    assert_eq!(rows.len(), 3, "{}", run.stdout);
    let by_kind: Vec<&str> = collisions.lines().filter(|l| l.starts_with("| ")).collect();
    assert_eq!(by_kind.len(), 3, "{collisions}");
    assert!(by_kind[0].contains("stopped ahead") && by_kind[0].contains("oncoming"));
    assert!(
        by_kind[2].starts_with("| reference | 0% |"),
        "{}",
        by_kind[2]
    );
    assert!(rows[0].contains("composite") && rows[0].contains("open-loop PDMS"));
    assert!(
        rows[1].starts_with("| constant-velocity | 2 |"),
        "{}",
        rows[1]
    );
    assert!(rows[2].starts_with("| reference | 2 |"), "{}", rows[2]);
}
