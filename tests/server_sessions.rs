//! Streaming driving sessions against the real server: after every push, the plan equals the
//! stateless `/v1/plan` of the current window (HTTP sessions, gRPC `Drive` and the OIP sequence
//! extension); TTL eviction, capacity, DELETE, a size change, interleaved sessions, shutdown.

mod common;
mod server_support;

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde_json::{json, Value};
use server_support::{metric, Server};
use unidwm::server::proto::unidwm::{self as pb};

const STEPS: u32 = 2;
const SEED: u64 = 3;
const TOLERANCE: f32 = 1e-5;
/// The OIP REST inference path of the served model.
const INFER: &str = "/v2/models/unidwm/infer";

/// A drive of six 128x224 frames from `unidwm sim`: seed A's history and next frame, then seed
/// B's first frame; each with an ego status of its own.
struct Drive {
    frames: Vec<Vec<u8>>,
    ego: Vec<Value>,
}

/// Writes `unidwm sim --seed seed` into `out`.
fn sim(seed: u64, out: &Path) {
    let run = common::unidwm(&[
        "sim",
        "--seed",
        &seed.to_string(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
}

/// Simulates the two drives into `dir` and collects the six frames of [`Drive`].
fn drive(dir: &Path) -> Drive {
    let (a, b) = (dir.join("a"), dir.join("b"));
    sim(1_000_001, &a);
    sim(1_000_002, &b);
    let mut paths: Vec<PathBuf> = (0..4).map(|i| a.join(format!("frame{i}.png"))).collect();
    paths.push(a.join("next.png"));
    paths.push(b.join("frame0.png"));
    let frames = paths.iter().map(|p| std::fs::read(p).unwrap()).collect();
    let ego = (0..6)
        .map(
            |k| json!({"velocity": [4.0 + k as f32, 0.1 * k as f32], "acceleration": [0.3, -0.05]}),
        )
        .collect();
    Drive { frames, ego }
}

/// A tiny random model sampling at temperature 1, so steps and seeds both show.
fn tiny_model(dir: &Path) -> String {
    let out = dir.join("tiny");
    let run = common::unidwm(&["init", "--preset", "tiny", "--out", out.to_str().unwrap()]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    out.to_str().unwrap().to_string()
}

/// The trajectory poses of a JSON plan answer.
fn poses(v: &Value) -> Vec<[f32; 3]> {
    serde_json::from_value(v["trajectory"]["poses"].clone()).expect("poses")
}

/// Asserts two trajectories agree within [`TOLERANCE`].
fn assert_close(a: &[[f32; 3]], b: &[[f32; 3]], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    let err = a
        .iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(err <= TOLERANCE, "{what}: max abs difference {err}");
}

/// A session push form: one frame, its ego status and optionally a command.
fn frame_form(frame: &[u8], ego: &Value, command: Option<&str>) -> reqwest::multipart::Form {
    let form = reqwest::multipart::Form::new()
        .part(
            "frame",
            reqwest::multipart::Part::bytes(frame.to_vec()).file_name("frame.png"),
        )
        .text("ego", ego.to_string());
    match command {
        Some(c) => form.text("command", c.to_string()),
        None => form,
    }
}

/// The stateless plan of frames `range` of the drive.
async fn stateless(
    client: &reqwest::Client,
    server: &Server,
    d: &Drive,
    range: std::ops::Range<usize>,
    command: &str,
) -> Vec<[f32; 3]> {
    let mut form = reqwest::multipart::Form::new();
    for k in range.clone() {
        form = form.part(
            "frame",
            reqwest::multipart::Part::bytes(d.frames[k].clone()).file_name(format!("f{k}.png")),
        );
    }
    let ego: Vec<&Value> = d.ego[range].iter().collect();
    form = form
        .text("ego", serde_json::to_string(&ego).unwrap())
        .text("command", command.to_string());
    let path = format!("/v1/plan?steps={STEPS}&seed={SEED}");
    let r = server.post_form(client, &path, form).await;
    assert_eq!(r.status(), 200);
    poses(&r.json().await.unwrap())
}

/// Opens an HTTP session with `body` as its options; its id.
async fn open(client: &reqwest::Client, server: &Server, body: Value) -> String {
    let r = server.post_json(client, "/v1/sessions", &body).await;
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["window"], 4, "{v}");
    v["session_id"].as_str().unwrap().to_string()
}

/// Pushes one frame (with the test's steps and seed) to session `id`: the answer.
async fn push(
    client: &reqwest::Client,
    server: &Server,
    id: &str,
    frame: &[u8],
    ego: &Value,
    command: Option<&str>,
) -> reqwest::Response {
    let path = format!("/v1/sessions/{id}/frames?steps={STEPS}&seed={SEED}");
    let form = frame_form(frame, ego, command);
    server.post_form(client, &path, form).await
}

/// gRPC `Drive` (the stream is the session) over the drive's frames, turning left, answers the
/// `expected` plans in turn.
async fn assert_drive_stream_plans_as(server: &Server, d: &Drive, expected: &[Vec<[f32; 3]>]) {
    let mut world = server.world_model().await;
    let (tx, outbound) = server_support::outbound(1);
    let mut inbound = world.drive(outbound).await.unwrap().into_inner();
    for (k, want) in expected.iter().enumerate() {
        let e = &d.ego[k];
        let pair = |key: &str| -> Vec<f32> { serde_json::from_value(e[key].clone()).unwrap() };
        tx.send(pb::DriveRequest {
            frame: d.frames[k].clone(),
            ego: Some(pb::EgoStatus {
                velocity: pair("velocity"),
                acceleration: pair("acceleration"),
            }),
            command: if k == 0 { "left".into() } else { String::new() },
            steps: Some(STEPS),
            seed: Some(SEED),
        })
        .await
        .unwrap();
        let answer = inbound
            .message()
            .await
            .unwrap()
            .expect("an answer per message");
        assert_eq!(answer.frames_in_window as usize, (k + 1).min(4));
        let got: Vec<[f32; 3]> = answer
            .trajectory
            .unwrap()
            .poses
            .iter()
            .map(|p| [p.x, p.y, p.heading])
            .collect();
        assert_close(&got, want, &format!("gRPC Drive message {k}"));
    }
    drop(tx);
    assert!(
        inbound.message().await.unwrap().is_none(),
        "the stream ends cleanly"
    );
}

/// The Open Inference Protocol's sequence extension, as tritonclient sends it: one sequence
/// over the drive's frames answers the `expected` plans, and its id is unknown once it ended.
async fn assert_oip_sequence_plans_as(
    client: &reqwest::Client,
    server: &Server,
    d: &Drive,
    expected: &[Vec<[f32; 3]>],
) {
    for (k, want) in expected.iter().enumerate() {
        let img = image::load_from_memory(&d.frames[k]).unwrap().to_rgb8();
        let (w, h) = img.dimensions();
        let e = &d.ego[k];
        let ego: Vec<f32> = [
            &e["velocity"][0],
            &e["velocity"][1],
            &e["acceleration"][0],
            &e["acceleration"][1],
        ]
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
        let mut params = json!({"sequence_id": 7, "steps": STEPS, "seed": SEED});
        params["sequence_start"] = json!(k == 0);
        params["sequence_end"] = json!(k == 5);
        let mut inputs = vec![
            json!({"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, h, w, 3], "data": img.as_raw()}),
            json!({"name": "EGO", "datatype": "FP32", "shape": [1, 4], "data": ego}),
        ];
        if k == 0 {
            inputs.push(
                json!({"name": "COMMAND", "datatype": "BYTES", "shape": [1], "data": ["left"]}),
            );
        }
        let body = json!({"inputs": inputs, "parameters": params});
        let r = server.post_json(client, INFER, &body).await;
        assert_eq!(r.status(), 200);
        let v: Value = r.json().await.unwrap();
        let data: Vec<f32> = serde_json::from_value(v["outputs"][0]["data"].clone()).unwrap();
        let got: Vec<[f32; 3]> = data.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        assert_close(&got, want, &format!("OIP sequence request {k}"));
    }
    // The sequence ended with its last request: its id is unknown again.
    let img = image::load_from_memory(&d.frames[0]).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    let body = json!({
        "inputs": [{"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, h, w, 3], "data": img.as_raw()}],
        "parameters": {"sequence_id": 7}
    });
    let r = server.post_json(client, INFER, &body).await;
    assert_eq!(r.status(), 400);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "sequence_id", "{v}");
}

#[tokio::test]
async fn every_push_plans_as_the_stateless_plan_of_its_window_on_every_transport() {
    let tmp = tempfile::tempdir().unwrap();
    let d = drive(tmp.path());
    let model = tiny_model(tmp.path());
    let server = Server::start(&["--model", &model]).await;
    let client = reqwest::Client::new();
    let window = |k: usize| k.saturating_sub(3)..k + 1;

    // HTTP: two sessions interleaved (the second drives the frames in reverse, turning right).
    let left = open(&client, &server, json!({"command": "left"})).await;
    let right = open(&client, &server, json!({"command": "right", "ttl_s": 60})).await;
    let mut expected = Vec::new();
    for k in 0..6 {
        let r = push(&client, &server, &left, &d.frames[k], &d.ego[k], None).await;
        assert_eq!(r.status(), 200);
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["frames_in_window"], (k + 1).min(4), "{v}");
        let want = stateless(&client, &server, &d, window(k), "left").await;
        assert_close(&poses(&v), &want, &format!("HTTP push {k}"));
        expected.push(want);

        // The reverse drive of the other session: frames 5, 4, ... with their statuses.
        let j = 5 - k;
        let r = push(&client, &server, &right, &d.frames[j], &d.ego[j], None).await;
        assert_eq!(r.status(), 200);
        let got = poses(&r.json().await.unwrap());
        let reversed = Drive {
            frames: d.frames.iter().rev().cloned().collect(),
            ego: d.ego.iter().rev().cloned().collect(),
        };
        let want = stateless(&client, &server, &reversed, window(k), "right").await;
        assert_close(&got, &want, &format!("interleaved session, push {k}"));
    }
    let v = server
        .get_json(&client, &format!("/v1/sessions/{left}"))
        .await;
    assert_eq!(v["frames_in_window"], 4);
    assert_eq!(v["frame_size"], json!({"width": 224, "height": 128}));
    assert!(v["expires_in_s"].as_f64().unwrap() > 0.0);

    assert_drive_stream_plans_as(&server, &d, &expected).await;
    assert_oip_sequence_plans_as(&client, &server, &d, &expected).await;
    let meta = server.get_json(&client, "/v2").await;
    assert!(meta["extensions"]
        .as_array()
        .unwrap()
        .contains(&json!("sequence")));
    let text = server.metrics().await;
    assert_eq!(metric(&text, "unidwm_sessions_active"), 2.0, "{text}");
    assert!(text.contains("unidwm_request_duration_seconds_bucket{endpoint=\"session_frame\""));
}

#[tokio::test]
async fn sessions_expire_are_bounded_deleted_and_keep_one_frame_size() {
    let tmp = tempfile::tempdir().unwrap();
    let d = drive(tmp.path());
    let server = Server::start(&["--max-sessions", "2", "--session-ttl-s", "1"]).await;
    let client = reqwest::Client::new();
    let a = open(&client, &server, json!({"ttl_s": 60})).await;
    let b = open(&client, &server, json!({})).await;
    // Capacity: a third session gets 429.
    let r = client
        .post(server.url("/v1/sessions"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 429);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "session");
    // TTL: b is idle past its second and is evicted.
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let r = server.get(&client, &format!("/v1/sessions/{b}")).await;
    assert_eq!(r.status(), 404);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "session");
    let text = server.metrics().await;
    assert!(
        metric(&text, "unidwm_session_evictions_total{reason=\"ttl\"}") >= 1.0,
        "{text}"
    );
    assert!(metric(&text, "unidwm_session_evictions_total{reason=\"capacity\"}") >= 1.0);
    // A size change: the session's frames are 224x128; a 384x224 frame is refused.
    let r = push(&client, &server, &a, &d.frames[0], &d.ego[0], Some("left")).await;
    assert_eq!(r.status(), 200);
    let other = server_support::image("astronaut_224x384.png");
    let r = push(&client, &server, &a, &other, &d.ego[1], None).await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "frame", "{v}");
    // DELETE, then 404 for everything about it.
    let delete = || {
        client
            .delete(server.url(&format!("/v1/sessions/{a}")))
            .send()
    };
    assert_eq!(delete().await.unwrap().status(), 204);
    assert_eq!(delete().await.unwrap().status(), 404);
    let r = push(&client, &server, &a, &d.frames[1], &d.ego[1], None).await;
    assert_eq!(r.status(), 404);
    let text = server.metrics().await;
    assert!(metric(&text, "unidwm_session_evictions_total{reason=\"closed\"}") >= 1.0);
    assert_eq!(metric(&text, "unidwm_sessions_active"), 0.0, "{text}");
}

#[tokio::test]
async fn a_drive_stream_ends_cleanly_on_shutdown() {
    let tmp = tempfile::tempdir().unwrap();
    let d = drive(tmp.path());
    let mut server = Server::start(&[]).await;
    let mut world = server.world_model().await;
    let (tx, outbound) = server_support::outbound(2);
    let mut inbound = world.drive(outbound).await.unwrap().into_inner();
    let message = |k: usize| pb::DriveRequest {
        frame: d.frames[k].clone(),
        command: "straight".into(),
        ..Default::default()
    };
    tx.send(message(0)).await.unwrap();
    assert!(inbound.message().await.unwrap().is_some());
    tx.send(message(1)).await.unwrap();
    // Time for the second push to reach the server, which then works on it (or has answered it).
    tokio::time::sleep(Duration::from_millis(300)).await;
    server.terminate();
    // The push in flight is answered; then the stream ends without an error.
    let mut answers = 0;
    loop {
        match inbound.message().await {
            Ok(Some(_)) => answers += 1,
            Ok(None) => break,
            Err(e) => panic!("the stream ended with an error: {e}"),
        }
    }
    assert_eq!(
        answers, 1,
        "the push sent before SIGTERM is answered, nothing after it"
    );
    let status = server
        .wait_exit(Duration::from_secs(30))
        .expect("the server exits");
    assert!(status.success(), "{status:?}");
}
