//! One request contract for every transport: the same options over HTTP and gRPC give the same
//! answer, the CLI refuses what the server refuses with the server's message, and a fault of
//! the server's own answers 500 / INTERNAL with the request id and without its detail.

mod common;
mod server_support;

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use serde_json::Value;
use server_support::{form, image, image_path, Server};
use unidwm::server::proto::unidwm::{self as pb};

const A: &str = "astronaut_224x384.png";
const C: &str = "coffee.png";

#[tokio::test]
async fn grpc_plan_takes_steps_and_seed_and_answers_as_http_does() {
    // A model that samples at temperature 1 (the embedded default plans at 0, where the seed
    // would not show).
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    let run = common::unidwm(&["init", "--preset", "tiny", "--out", dir.to_str().unwrap()]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let config: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["sampling"]["trajectory_temperature"], 1.0);
    let server = Server::start(&["--model", dir.to_str().unwrap()]).await;
    let client = reqwest::Client::new();
    let ego = r#"{"velocity":[4,0],"acceleration":[0.5,0]}"#;
    let http_plan = |query: &'static str| {
        let client = client.clone();
        let url = server.url(&format!("/v1/plan{query}"));
        async move {
            let r = client
                .post(url)
                .multipart(form(&[A, A], &[("ego", ego), ("command", "left")]))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 200);
            let v: Value = r.json().await.unwrap();
            let poses: Vec<[f32; 3]> =
                serde_json::from_value(v["trajectory"]["poses"].clone()).expect("poses");
            poses
        }
    };
    let mut world = server.world_model().await;
    let grpc_plan = |steps: u32, seed: u64| pb::PlanRequest {
        input: Some(pb::FrameInput {
            frames: vec![image(A), image(A)],
            ego: vec![pb::EgoStatus {
                velocity: vec![4.0, 0.0],
                acceleration: vec![0.5, 0.0],
            }],
            command: "left".into(),
            seed,
        }),
        steps,
    };
    let poses = |r: pb::PlanResponse| -> Vec<[f32; 3]> {
        r.trajectory
            .unwrap()
            .poses
            .iter()
            .map(|p| [p.x, p.y, p.heading])
            .collect()
    };
    let over_http = http_plan("?steps=1&seed=7").await;
    let over_grpc = poses(world.plan(grpc_plan(1, 7)).await.unwrap().into_inner());
    assert_eq!(over_http, over_grpc, "the same options, the same plan");
    // Both options matter, so the equality above is not the defaults agreeing.
    let default_steps = poses(world.plan(grpc_plan(0, 7)).await.unwrap().into_inner());
    let other_seed = poses(world.plan(grpc_plan(1, 8)).await.unwrap().into_inner());
    assert_ne!(over_grpc, default_steps);
    assert_ne!(over_grpc, other_seed);
    assert_eq!(default_steps, http_plan("?seed=7").await);
    // The contract's range check holds on gRPC too.
    let e = world.plan(grpc_plan(201, 7)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
    assert!(e.message().contains("steps"), "{e}");
}

#[tokio::test]
async fn the_cli_refuses_mixed_frame_sizes_with_the_servers_message() {
    let server = Server::start(&[]).await;
    let r = server
        .post_form(&reqwest::Client::new(), "/v1/plan", form(&[A, C], &[]))
        .await;
    assert_eq!(r.status(), 422);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["field"], "frames");
    let message = body["error"].as_str().unwrap();
    assert!(message.starts_with("frames differ in size"), "{message}");
    let run = common::unidwm(&[
        "plan",
        image_path(A).to_str().unwrap(),
        image_path(C).to_str().unwrap(),
    ]);
    assert_eq!(run.code, Some(1), "{}", run.stderr);
    assert_eq!(run.stderr.trim(), format!("error: {message}"));
}

/// A model whose trajectory DiT weights are all NaN: a fault of the server's, not the client's.
fn broken_model(dir: &std::path::Path) {
    let run = common::unidwm(&["init", "--preset", "tiny", "--out", dir.to_str().unwrap()]);
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let path = dir.join("trajectory_dit.safetensors");
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let poisoned: HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, t)| {
            let nan = Tensor::full(f32::NAN, t.dims(), &Device::Cpu).unwrap();
            (k, nan.to_dtype(t.dtype()).unwrap())
        })
        .collect();
    candle_core::safetensors::save(&poisoned, &path).unwrap();
}

#[tokio::test]
async fn an_internal_fault_answers_500_and_internal_with_the_request_id_only() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("broken");
    broken_model(&dir);
    // No warm-up: it would meet the fault before readiness.
    let server = Server::start(&["--model", dir.to_str().unwrap(), "--warmup-requests", "0"]).await;
    let r = reqwest::Client::new()
        .post(server.url("/v1/plan"))
        .header("x-request-id", "fault-42")
        .multipart(form(&[A], &[]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 500);
    assert_eq!(r.headers()["x-request-id"], "fault-42");
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["request_id"], "fault-42", "{body}");
    let text = body.to_string();
    assert!(
        !text.contains("non-finite"),
        "the detail stays in the log: {text}"
    );
    assert!(body["field"].is_null(), "{body}");

    let mut world = server.world_model().await;
    let mut request = tonic::Request::new(pb::PlanRequest {
        input: Some(pb::FrameInput {
            frames: vec![image(A)],
            ..Default::default()
        }),
        steps: 0,
    });
    request
        .metadata_mut()
        .insert("x-request-id", "fault-43".parse().unwrap());
    let e = world.plan(request).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Internal, "{e}");
    assert!(e.message().contains("fault-43"), "{e}");
    assert!(!e.message().contains("non-finite"), "{e}");
    assert_eq!(e.metadata().get("x-request-id").unwrap(), "fault-43");
    // Client mistakes stay client errors on the same server.
    let r = server
        .post_form(&reqwest::Client::new(), "/v1/plan?steps=0", form(&[A], &[]))
        .await;
    assert_eq!(r.status(), 422);
}

#[tokio::test]
async fn versioned_oip_paths_null_ego_and_absurd_flags() {
    // A non-finite or non-positive duration is refused at start, naming the flag.
    for bad in ["inf", "NaN", "-1", "0"] {
        let run = common::unidwm(&["serve", &format!("--request-timeout-s={bad}")]);
        assert_eq!(run.code, Some(2), "{bad}: {}", run.stderr);
        assert!(run.stderr.contains("--request-timeout-s"), "{}", run.stderr);
    }
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let get = |path: &str| client.get(server.url(path)).send();
    assert_eq!(
        get("/v2/models/unidwm/versions/1").await.unwrap().status(),
        200
    );
    assert_eq!(
        get("/v2/models/unidwm/versions/1/ready")
            .await
            .unwrap()
            .status(),
        200
    );
    let r = get("/v2/models/unidwm/versions/2").await.unwrap();
    assert_eq!(r.status(), 404);
    let pixels = vec![0u8; 8 * 8 * 3];
    let body = serde_json::json!({"inputs": [
        {"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, 8, 8, 3], "data": pixels}
    ]});
    let r = server
        .post_json(&client, "/v2/models/unidwm/versions/1/infer", &body)
        .await;
    assert_eq!(r.status(), 200);
    // `ego: null` means absent.
    use base64::Engine as _;
    let frame = base64::engine::general_purpose::STANDARD.encode(image(A));
    let body = serde_json::json!({"frames": [frame], "ego": null});
    let r = server.post_json(&client, "/v1/plan", &body).await;
    assert_eq!(r.status(), 200);
}

/// Checks `instance` against `#/components/schemas/{schema}` of the OpenAPI document.
fn assert_matches_schema(doc: &Value, schema: &str, instance: &Value) {
    let mut root = serde_json::json!({"$ref": format!("#/components/schemas/{schema}")});
    root["components"] = doc["components"].clone();
    let validator = jsonschema::validator_for(&root).unwrap_or_else(|e| panic!("{schema}: {e}"));
    let errors: Vec<String> = validator
        .iter_errors(instance)
        .map(|e| e.to_string())
        .collect();
    assert!(errors.is_empty(), "{schema}: {errors:?}");
}

#[tokio::test]
async fn real_requests_and_answers_match_the_generated_openapi_document() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let doc = server.get_json(&client, "/openapi.json").await;
    // Every route of the router is in the document, with its method.
    for (method, path) in [
        ("post", "/v1/plan"),
        ("post", "/v1/reconstruct"),
        ("post", "/v1/predict"),
        ("get", "/v1/drive"),
        ("post", "/v1/sessions"),
        ("get", "/v1/sessions/{id}"),
        ("delete", "/v1/sessions/{id}"),
        ("post", "/v1/sessions/{id}/frames"),
        ("post", "/v2/models/{name}/infer"),
        ("get", "/v2/models/{name}"),
        ("get", "/health/ready"),
        ("get", "/metrics"),
    ] {
        assert!(doc["paths"][path][method].is_object(), "{method} {path}");
    }
    let plan = server
        .post_form(
            &client,
            "/v1/plan?steps=2",
            form(&[A], &[("command", "left")]),
        )
        .await;
    assert_eq!(plan.status(), 200);
    assert_matches_schema(&doc, "PlanReply", &plan.json().await.unwrap());
    for (path, schema) in [
        ("/v1/reconstruct", "ReconstructReply"),
        ("/v1/predict?steps=1", "PredictReply"),
    ] {
        let reply = server.post_form(&client, path, form(&[A], &[])).await;
        assert_matches_schema(&doc, schema, &reply.json().await.unwrap());
    }
    let refused = server
        .post_form(&client, "/v1/plan?steps=0", form(&[A], &[]))
        .await;
    assert_eq!(refused.status(), 422);
    let body: Value = refused.json().await.unwrap();
    assert_matches_schema(&doc, "ErrorBody", &body);
    let created = client
        .post(server.url("/v1/sessions"))
        .send()
        .await
        .unwrap();
    let created: Value = created.json().await.unwrap();
    assert_matches_schema(&doc, "SessionCreated", &created);
    let id = created["session_id"].as_str().unwrap();
    let pushed = server
        .post_form(
            &client,
            &format!("/v1/sessions/{id}/frames?include=depth"),
            form(&[A], &[]),
        )
        .await;
    assert_matches_schema(&doc, "SessionPushReply", &pushed.json().await.unwrap());
    let state = server
        .get_json(&client, &format!("/v1/sessions/{id}"))
        .await;
    assert_matches_schema(&doc, "SessionState", &state);
    // The schemas are not vacuous: a wrong body fails them.
    let wrong = serde_json::json!({"trajectory": {"poses": "none"}, "model": {}});
    let mut root = serde_json::json!({"$ref": "#/components/schemas/PlanReply"});
    root["components"] = doc["components"].clone();
    assert!(!jsonschema::validator_for(&root).unwrap().is_valid(&wrong));
}

#[tokio::test]
async fn routes_that_name_a_model_or_session_document_their_404() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let doc = server.get_json(&client, "/openapi.json").await;
    let paths = doc["paths"].as_object().unwrap();
    let mut checked = 0;
    for (path, ops) in paths.iter().filter(|(p, _)| p.contains('{')) {
        for (method, op) in ops.as_object().unwrap() {
            assert!(
                op["responses"].get("404").is_some(),
                "{method} {path} answers 404 for an unknown {{..}} but does not document it"
            );
            checked += 1;
        }
    }
    assert!(checked >= 6, "{checked}");
    // As the server answers.
    for path in [
        "/v2/models/nope",
        "/v2/models/nope/ready",
        "/v1/sessions/nope",
    ] {
        let r = server.get(&client, path).await;
        assert_eq!(r.status(), 404, "{path}");
        let body: Value = r.json().await.unwrap();
        assert_matches_schema(&doc, "ErrorBody", &body);
    }
}
