//! The HTTP task API of `unidwm serve` against the real server on loopback: every endpoint and
//! format, each error class, health, metrics and OpenAPI.

mod server_support;

use base64::Engine;
use serde_json::{json, Value};
use server_support::{form, image, metric, tensor, Server, ASTRONAUT_H as A_H, ASTRONAUT_W as A_W};
use unidwm::server::proto::unidwm::{self as pb};

const A: &str = "astronaut_224x384.png";

/// Asserts `r` is a JSON error of `status` naming `field`; its message.
async fn json_error(r: reqwest::Response, status: u16, field: &str) -> String {
    let got = r.status().as_u16();
    let v: Value = r.json().await.unwrap();
    assert_eq!(got, status, "{v}");
    assert_eq!(v["field"], field, "{v}");
    v["error"].as_str().unwrap().to_string()
}

#[tokio::test]
async fn plan_from_multipart_and_json_with_request_id() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let r = client
        .post(server.url("/v1/plan"))
        .header("x-request-id", "trip-42")
        .multipart(form(
            &[A, "coffee.png", "rocket.jpg"],
            &[
                ("ego", r#"{"velocity":[5.0,0.0],"acceleration":[0.1,0.0]}"#),
                ("command", "left"),
            ],
        ))
        .send()
        .await
        .unwrap();
    // Frames of different sizes are each resized, but must agree: coffee and rocket differ.
    assert_eq!(r.status(), 422);
    assert_eq!(r.headers()["x-request-id"], "trip-42");

    let r = client
        .post(server.url("/v1/plan"))
        .header("x-request-id", "trip-43")
        .multipart(form(&[A, A], &[("command", "left")]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["x-request-id"], "trip-43");
    let v: Value = r.json().await.unwrap();
    let poses = v["trajectory"]["poses"].as_array().unwrap();
    assert_eq!(poses.len(), 8);
    assert!(poses.iter().all(|p| p.as_array().unwrap().len() == 3));
    assert_eq!(v["trajectory"]["interval_s"], 0.5);
    assert_eq!(v["model"]["trained"], true);

    // The same request as JSON gives the same trajectory (same seed).
    let b64 = base64::engine::general_purpose::STANDARD.encode(image(A));
    let body = json!({"frames": [b64, b64], "command": "left"});
    let r = server.post_json(&client, "/v1/plan", &body).await;
    assert_eq!(r.status(), 200);
    assert!(
        r.headers().contains_key("x-request-id"),
        "a generated id is echoed"
    );
    let w: Value = r.json().await.unwrap();
    assert_eq!(w["trajectory"], v["trajectory"]);

    // A per-frame ego list changes the input, and is accepted.
    let body = json!({"frames": [b64, b64], "ego": [{"velocity": [1, 0]}, {"velocity": [2, 0]}]});
    let r = server.post_json(&client, "/v1/plan?seed=3", &body).await;
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn reconstruct_in_json_npz_and_ply() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let post = |q: &str| {
        client
            .post(server.url(&format!("/v1/reconstruct{q}")))
            .multipart(form(&[A, A], &[]))
            .send()
    };
    let r = post("?format=json").await.unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    let (shape, depth) = tensor(&v["depth"]);
    assert_eq!(shape, [2, A_H, A_W]);
    assert!(depth.iter().all(|d| d.is_finite()));
    assert_eq!(tensor(&v["points"]).0, [2, A_H, A_W, 3]);
    assert_eq!(tensor(&v["depth_conf"]).0, [2, A_H, A_W]);
    assert_eq!(tensor(&v["points_conf"]).0, [2, A_H, A_W]);
    assert_eq!(tensor(&v["ego_poses"]).0, [2, 3]);

    let r = post("?format=npz").await.unwrap();
    assert_eq!(r.status(), 200);
    let npz = r.bytes().await.unwrap();
    assert_eq!(&npz[..4], b"PK\x03\x04");
    for name in [
        "depth.npy",
        "points.npy",
        "depth_conf.npy",
        "points_conf.npy",
        "ego_poses.npy",
    ] {
        assert!(
            npz.windows(name.len()).any(|w| w == name.as_bytes()),
            "{name} in the npz"
        );
    }

    let vertices = |ply: &[u8]| -> usize {
        let text = String::from_utf8_lossy(&ply[..200]);
        let line = text
            .lines()
            .find(|l| l.starts_with("element vertex"))
            .unwrap()
            .to_string();
        line.rsplit(' ').next().unwrap().parse().unwrap()
    };
    let all = post("?format=ply").await.unwrap().bytes().await.unwrap();
    assert!(all.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
    assert!(String::from_utf8_lossy(&all[..300]).contains("property uchar red"));
    let n_all = vertices(&all);
    assert_eq!(n_all, 2 * A_H * A_W);
    // Confidences are 1 + exp(c) > 1, so a threshold between drops some points.
    let (_, conf) = tensor(&v["points_conf"]);
    let mut sorted = conf.clone();
    sorted.sort_by(f32::total_cmp);
    let median = sorted[sorted.len() / 2];
    let some = post(&format!("?format=ply&min_conf={median}"))
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let kept = vertices(&some);
    assert!(kept < n_all && kept > 0, "{kept} of {n_all}");
    assert_eq!(kept, conf.iter().filter(|c| **c >= median).count());
}

#[tokio::test]
async fn predict_json_and_png() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let straight = || form(&[A], &[("command", "straight")]);
    let r = server
        .post_form(
            &client,
            "/v1/predict?format=json&horizon=2&steps=1&seed=7",
            straight(),
        )
        .await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 2);
    let png = base64::engine::general_purpose::STANDARD
        .decode(frames[0]["png_b64"].as_str().unwrap())
        .unwrap();
    let img = image::load_from_memory(&png).unwrap();
    assert_eq!((img.width() as usize, img.height() as usize), (A_W, A_H));
    assert_eq!(tensor(&frames[1]["depth"]).0, [A_H, A_W]);
    assert_eq!(v["trajectory"]["poses"].as_array().unwrap().len(), 8);

    let r = server
        .post_form(&client, "/v1/predict?format=png&steps=1&seed=7", straight())
        .await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/png");
    let bytes = r.bytes().await.unwrap();
    // The same seed gives the same first frame.
    assert_eq!(bytes.as_ref(), png.as_slice());

    // `render=decoded` answers the RGB decoder's frame: another image, the same size.
    let r = server
        .post_form(
            &client,
            "/v1/predict?format=png&steps=1&seed=7&render=decoded",
            straight(),
        )
        .await;
    assert_eq!(r.status(), 200);
    let decoded = r.bytes().await.unwrap();
    let img = image::load_from_memory(&decoded).unwrap();
    assert_eq!((img.width() as usize, img.height() as usize), (A_W, A_H));
    assert_ne!(decoded.as_ref(), png.as_slice());
    let r = server
        .post_form(&client, "/v1/predict?render=sharp", straight())
        .await;
    assert_eq!(r.status(), 400);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "render", "{v}");
    assert!(v["error"].as_str().unwrap().contains("`sharp`"), "{v}");
}

/// Plan forms the server refuses: each answers its status, naming its field (and the problem).
async fn assert_bad_plan_forms_are_refused(server: &Server, client: &reqwest::Client) {
    let bad_image = reqwest::multipart::Form::new().part(
        "frame",
        reqwest::multipart::Part::bytes(b"not an image".to_vec()).file_name("x.png"),
    );
    let ego_list = r#"[{"velocity":[1,0]},{"velocity":[1,0]},{"velocity":[1,0]}]"#;
    let velocity_3d = r#"{"velocity":[1,2,3]}"#;
    for (what, body, status, field, named) in [
        ("not an image", bad_image, 400, "frame", Some("x.png")),
        (
            "frames of two sizes",
            form(&["coffee.png", "rocket.jpg"], &[]),
            422,
            "frames",
            Some("differ in size"),
        ),
        ("five frames", form(&[A; 5], &[]), 422, "frames", None),
        (
            "no frame",
            form(&[], &[("command", "left")]),
            422,
            "frames",
            None,
        ),
        (
            "three egos for two frames",
            form(&[A, A], &[("ego", ego_list)]),
            422,
            "ego",
            None,
        ),
        (
            "a 3D velocity",
            form(&[A], &[("ego", velocity_3d)]),
            422,
            "ego",
            None,
        ),
        (
            "ego that is not JSON",
            form(&[A], &[("ego", "{velocity")]),
            400,
            "ego",
            None,
        ),
        (
            "an unknown command",
            form(&[A], &[("command", "backwards")]),
            400,
            "command",
            Some("backwards"),
        ),
    ] {
        let r = server.post_form(client, "/v1/plan", body).await;
        let msg = json_error(r, status, field).await;
        if let Some(named) = named {
            assert!(msg.contains(named), "{what}: {msg}");
        }
    }
}

/// Bodies over a 1 MiB `--body-limit-mb`: 413 over HTTP, OUT_OF_RANGE over gRPC.
async fn assert_bodies_over_the_limit_are_refused(server: &Server) {
    // 413 over the 1 MiB limit, both with a declared length and as JSON.
    // (Their own client: the server closes a connection whose body it refused unread.)
    let big = vec![0u8; 2 << 20];
    let over =
        reqwest::multipart::Form::new().part("frame", reqwest::multipart::Part::bytes(big.clone()));
    let r = server
        .post_form(&reqwest::Client::new(), "/v1/plan", over)
        .await;
    json_error(r, 413, "body").await;
    let r = reqwest::Client::new()
        .post(server.url("/v1/plan"))
        .header("content-type", "application/json")
        .body(big)
        .send()
        .await
        .unwrap();
    json_error(r, 413, "body").await;

    // gRPC messages have the same limit.
    let mut world = server.world_model().await;
    let input = pb::FrameInput {
        frames: vec![vec![0u8; 2 << 20]],
        ..Default::default()
    };
    let e = world
        .plan(pb::PlanRequest {
            input: Some(input),
            steps: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::OutOfRange, "{e}");
}

#[tokio::test]
async fn each_error_class_has_its_status_and_field() {
    let server = Server::start(&["--body-limit-mb", "1"]).await;
    let client = reqwest::Client::new();
    assert_bad_plan_forms_are_refused(&server, &client).await;
    for (path, status, field) in [
        ("/v1/reconstruct?format=obj", 400, "format"),
        ("/v1/predict?horizon=0", 422, "horizon"),
        ("/v1/plan?sed=1", 400, "sed"),
    ] {
        let r = server.post_form(&client, path, form(&[A], &[])).await;
        json_error(r, status, field).await;
    }
    // Refused before the body is read: the server still reads it off the connection, so a
    // client that is still sending gets the answer, not a broken pipe.
    let nearly_full = reqwest::multipart::Form::new().part(
        "frame",
        reqwest::multipart::Part::bytes(vec![0u8; 1000 << 10]).file_name("big.png"),
    );
    let r = server
        .post_form(&client, "/v1/plan?sed=1", nearly_full)
        .await;
    json_error(r, 400, "sed").await;

    assert_bodies_over_the_limit_are_refused(&server).await;
    json_error(server.get(&client, "/v1/nothing").await, 404, "path").await;
    json_error(server.get(&client, "/v2/models/other").await, 404, "model").await;

    // The server is still up after all that.
    let r = server.post_form(&client, "/v1/plan", form(&[A], &[])).await;
    assert_eq!(r.status(), 200);
    let text = server.metrics().await;
    assert!(
        metric(
            &text,
            "unidwm_requests_total{endpoint=\"/v1/plan\",status=\"422\"}"
        ) >= 4.0,
        "{text}"
    );
    assert!(
        metric(
            &text,
            "unidwm_requests_total{endpoint=\"/v1/plan\",status=\"200\"}"
        ) >= 1.0
    );
}

#[tokio::test]
async fn readiness_is_503_until_the_model_is_ready() {
    // Warm-up requests keep the model from being ready for a while after the ports are bound.
    let server = Server::spawn(&["--warmup-requests", "6"]);
    let client = reqwest::Client::new();
    let first = server.get(&client, "/health/ready").await;
    assert_eq!(first.status(), 503);
    let ready = server.get(&client, "/v2/health/ready").await;
    assert_eq!(ready.status(), 503);
    let live = server.get(&client, "/health/live").await;
    assert_eq!(live.status(), 200);
    let r = server.post_form(&client, "/v1/plan", form(&[A], &[])).await;
    assert_eq!(r.status(), 503, "requests before readiness are refused");
    server.wait_ready().await;
    let ready = server.get(&client, "/v2/health/ready").await;
    assert_eq!(ready.status(), 200);

    let text = server.metrics().await;
    for series in [
        "unidwm_model_info{",
        "unidwm_queue_depth",
        "unidwm_requests_total{",
        "unidwm_request_duration_seconds_bucket{",
    ] {
        assert!(text.contains(series), "{series} in\n{text}");
    }
    let info = text
        .lines()
        .find(|l| l.starts_with("unidwm_model_info{"))
        .unwrap();
    assert!(
        info.contains("precision=\"") && info.contains("kernel=\""),
        "{info}"
    );
    if unidwm::memory::heap_usage().is_some() {
        // The heap the process holds: tens of MB with the model loaded, never zero.
        let held = metric(&text, "unidwm_heap_in_use_bytes");
        assert!(held > 1e6, "unidwm_heap_in_use_bytes {held}");
    } else {
        println!("SKIPPED the heap gauges: this allocator is not glibc's");
    }
    let r = server.post_form(&client, "/v1/plan", form(&[A], &[])).await;
    assert_eq!(r.status(), 200);
    let text = server.metrics().await;
    for series in [
        "unidwm_queue_wait_seconds_bucket",
        "unidwm_stage_duration_seconds_bucket{stage=\"decode\"",
        "unidwm_stage_duration_seconds_bucket{stage=\"inference\"",
        "unidwm_batch_size_bucket",
        "unidwm_in_flight_requests",
    ] {
        assert!(text.contains(series), "{series} in\n{text}");
    }

    let doc = server.get_json(&client, "/openapi.json").await;
    for path in [
        "/v1/plan",
        "/v1/reconstruct",
        "/v1/predict",
        "/v2/models/{name}/infer",
    ] {
        assert!(
            doc["paths"][path].is_object(),
            "{path} in the OpenAPI document"
        );
    }
}
