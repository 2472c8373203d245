//! The Open Inference Protocol (REST with JSON and binary tensors, gRPC) and the unidwm.v1
//! gRPC service and gRPC health, against the real server on loopback.

mod server_support;

use std::collections::HashMap;

use serde_json::{json, Value};
use server_support::{form, image, Server, ASTRONAUT_H, ASTRONAUT_W};
use unidwm::server::proto::inference::{
    self as oip, infer_parameter::ParameterChoice, InferParameter,
};
use unidwm::server::proto::unidwm::{self as pb};

const A: &str = "astronaut_224x384.png";
/// The OIP REST inference path of the served model.
const INFER: &str = "/v2/models/unidwm/infer";

/// The astronaut fixture as raw RGB, `[224, 384, 3]`.
fn pixels() -> Vec<u8> {
    image::load_from_memory(&image(A))
        .unwrap()
        .to_rgb8()
        .into_raw()
}

#[tokio::test]
async fn rest_metadata_health_and_json_infer() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let get = |p: &str| client.get(server.url(p)).send();
    let v: Value = get("/v2").await.unwrap().json().await.unwrap();
    assert_eq!(v["name"], "unidwm");
    assert!(v["extensions"]
        .as_array()
        .unwrap()
        .contains(&json!("binary_tensor_data")));
    assert_eq!(get("/v2/health/live").await.unwrap().status(), 200);
    assert_eq!(get("/v2/health/ready").await.unwrap().status(), 200);
    assert_eq!(get("/v2/models/unidwm/ready").await.unwrap().status(), 200);
    let meta = server.get_json(&client, "/v2/models/unidwm").await;
    let names = |k: &str| -> Vec<String> {
        meta[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t["name"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(names("inputs"), ["FRAMES", "EGO", "COMMAND"]);
    assert!(names("outputs").contains(&"TRAJECTORY".to_string()));
    assert_eq!(meta["parameters"]["trained"], true);
    // The GEMM precision in force: `auto` by default, which timed f32 and every bf16 and int8
    // kernel here and took the fastest that passed its self-check.
    let parameters = &meta["parameters"];
    // The size every frame is resized to, and the outputs come at.
    assert_eq!(parameters["working_size"], json!([64, 112]), "{parameters}");
    let kernel = parameters["kernel"].as_str().unwrap();
    let features = unidwm::precision::features();
    let bf16: Vec<&str> = features.kernels().iter().map(|k| k.name()).collect();
    let int8: Vec<&str> = features.int8_kernels().iter().map(|k| k.name()).collect();
    let precision = match kernel {
        "f32" => "f32",
        k if bf16.contains(&k) => "bf16",
        k if int8.contains(&k) => "int8",
        _ => panic!("a kernel this CPU lacks: {parameters}"),
    };
    assert_eq!(parameters["precision"], precision, "{parameters}");
    assert_eq!(parameters["kernels"]["kernel"], kernel, "{parameters}");
    assert_eq!(parameters["kernels"]["self_check"]["passed"], true);
    assert_eq!(
        parameters["kernels"]["candidates"].as_array().map(Vec::len),
        Some(1 + bf16.len() + int8.len()),
        "{parameters}"
    );

    // Two batch items at a quarter of the model's size: resized by the server.
    let small = image::imageops::resize(
        &image::load_from_memory(&image(A)).unwrap().to_rgb8(),
        96,
        56,
        image::imageops::FilterType::Triangle,
    )
    .into_raw();
    let frames: Vec<u8> = small.iter().chain(small.iter()).copied().collect();
    let body = json!({
        "id": "req-1",
        "inputs": [
            {"name": "FRAMES", "datatype": "UINT8", "shape": [2, 1, 56, 96, 3], "data": frames},
            {"name": "EGO", "datatype": "FP32", "shape": [2, 4], "data": [[1, 0, 0, 0], [2, 0, 0, 0]]},
            {"name": "COMMAND", "datatype": "BYTES", "shape": [1], "data": ["right"]}
        ],
    });
    let r = server.post_json(&client, INFER, &body).await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["id"], "req-1");
    assert_eq!(v["model_name"], "unidwm");
    let out = &v["outputs"][0];
    assert_eq!(out["name"], "TRAJECTORY");
    assert_eq!(out["shape"], json!([2, 8, 3]));
    assert_eq!(out["data"].as_array().unwrap().len(), 48);

    // Unknown model and malformed tensors.
    let r = server
        .post_json(&client, "/v2/models/gpt/infer", &body)
        .await;
    assert_eq!(r.status(), 404);
    let bad = json!({"inputs": [{"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, 2, 2, 3], "data": [1, 2]}]});
    let r = server.post_json(&client, INFER, &bad).await;
    assert_eq!(r.status(), 400);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "FRAMES", "{v}");
    let nan = json!({"inputs": [
        {"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, 1, 1, 3], "data": [1, 2, 3]},
        {"name": "EGO", "datatype": "FP32", "shape": [1, 3], "data": [1, 2, 3]}
    ]});
    let r = server.post_json(&client, INFER, &nan).await;
    assert_eq!(r.status(), 422);
}

#[tokio::test]
async fn rest_binary_tensor_extension() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let raw = pixels();
    let head = json!({
        "inputs": [{"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, 224, 384, 3],
                    "parameters": {"binary_data_size": raw.len()}}],
        "outputs": [{"name": "TRAJECTORY", "parameters": {"binary_data": true}}],
        "parameters": {"task": "plan"}
    });
    let r = server
        .post_binary_tensors(&client, INFER, &head, &raw)
        .await;
    assert_eq!(r.status(), 200);
    let json_len: usize = r.headers()["inference-header-content-length"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    let bytes = r.bytes().await.unwrap();
    let v: Value = serde_json::from_slice(&bytes[..json_len]).unwrap();
    let out = &v["outputs"][0];
    assert_eq!(out["parameters"]["binary_data_size"], 8 * 3 * 4);
    let poses: Vec<f32> = bytes[json_len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(poses.len(), 24);

    // The same frame through the task API plans the same trajectory.
    let plan: Value = server
        .post_form(&client, "/v1/plan", form(&[A], &[]))
        .await
        .json()
        .await
        .unwrap();
    let expected: Vec<f32> = plan["trajectory"]["poses"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|p| {
            p.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(poses, expected);
}

/// An OIP request parameter holding the string `s`.
fn string_param(s: &str) -> InferParameter {
    InferParameter {
        parameter_choice: Some(ParameterChoice::StringParam(s.into())),
    }
}

#[tokio::test]
async fn grpc_world_model_inference_service_and_health() {
    let server = Server::start(&[]).await;
    assert_world_model_answers_and_refuses(&server).await;
    assert_inference_service_answers(&server).await;
    assert_every_service_is_serving(&server).await;
}

/// unidwm.v1 over gRPC: plan, reconstruct and predict answer; bad inputs are INVALID_ARGUMENT.
async fn assert_world_model_answers_and_refuses(server: &Server) {
    let mut world = server.world_model().await;
    let input = pb::FrameInput {
        frames: vec![image(A), image(A)],
        ego: vec![pb::EgoStatus {
            velocity: vec![3.0, 0.0],
            acceleration: vec![],
        }],
        command: "straight".into(),
        seed: 0,
    };
    let plan = world
        .plan(pb::PlanRequest {
            input: Some(input.clone()),
            steps: 0,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(plan.trajectory.unwrap().poses.len(), 8);
    let rec = world
        .reconstruct(pb::ReconstructRequest {
            input: Some(input.clone()),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(rec.frames.len(), 2);
    let depth = rec.frames[0].depth.as_ref().unwrap();
    assert_eq!(depth.shape, [ASTRONAUT_H as i64, ASTRONAUT_W as i64]);
    assert_eq!(depth.data.len(), ASTRONAUT_H * ASTRONAUT_W * 4);
    let pred = world
        .predict(pb::PredictRequest {
            input: Some(input.clone()),
            horizon: 1,
            steps: 1,
            render: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(pred.frames[0].png.starts_with(b"\x89PNG"));
    // `render` as the HTTP option reads it: `decoded` draws another frame, a typo is refused.
    let decoded = world
        .predict(pb::PredictRequest {
            input: Some(input.clone()),
            horizon: 1,
            steps: 1,
            render: "decoded".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_ne!(decoded.frames[0].png, pred.frames[0].png);
    let status = world
        .predict(pb::PredictRequest {
            input: Some(input.clone()),
            horizon: 1,
            steps: 1,
            render: "sharp".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(status.message().contains("render"), "{}", status.message());

    // Errors: INVALID_ARGUMENT naming the problem.
    let mut bad_command = input.clone();
    bad_command.command = "sideways".into();
    let mut bad_frame = input.clone();
    bad_frame.frames[1] = b"garbage".to_vec();
    let mut nan_ego = input.clone();
    nan_ego.ego[0].velocity = vec![f32::NAN, 0.0];
    // Over tonic's 4 MiB default message limit: read (the limit is the body limit), then refused.
    let big = pb::FrameInput {
        frames: vec![vec![0u8; 5 << 20]],
        ..input.clone()
    };
    for (what, bad, named) in [
        ("an unknown command", bad_command, Some("sideways")),
        ("an undecodable frame", bad_frame, None),
        ("a NaN velocity", nan_ego, Some("NaN")),
        (
            "a 5 MiB message is read, then rejected as an image",
            big,
            None,
        ),
    ] {
        let e = world
            .plan(pb::PlanRequest {
                input: Some(bad),
                steps: 0,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{what}");
        if let Some(named) = named {
            assert!(e.message().contains(named), "{}", e.message());
        }
    }
}

/// The Open Inference Protocol over gRPC: liveness, readiness, metadata and a raw-tensor infer.
async fn assert_inference_service_answers(server: &Server) {
    let mut oip_client = server.inference().await;
    assert!(
        oip_client
            .server_live(oip::ServerLiveRequest {})
            .await
            .unwrap()
            .into_inner()
            .live
    );
    assert!(
        oip_client
            .server_ready(oip::ServerReadyRequest {})
            .await
            .unwrap()
            .into_inner()
            .ready
    );
    let meta = oip_client
        .model_metadata(oip::ModelMetadataRequest {
            name: "unidwm".into(),
            version: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(meta.inputs[0].name, "FRAMES");
    let e = oip_client
        .model_ready(oip::ModelReadyRequest {
            name: "nope".into(),
            version: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    let raw = pixels();
    let request = oip::ModelInferRequest {
        model_name: "unidwm".into(),
        id: "g1".into(),
        parameters: HashMap::from([("task".to_string(), string_param("reconstruct"))]),
        inputs: vec![oip::model_infer_request::InferInputTensor {
            name: "FRAMES".into(),
            datatype: "UINT8".into(),
            shape: vec![1, 1, 224, 384, 3],
            ..Default::default()
        }],
        outputs: vec![oip::model_infer_request::InferRequestedOutputTensor {
            name: "EGO_POSES".into(),
            ..Default::default()
        }],
        raw_input_contents: vec![raw],
        ..Default::default()
    };
    let r = oip_client.model_infer(request).await.unwrap().into_inner();
    assert_eq!(r.id, "g1");
    assert_eq!(r.outputs.len(), 1);
    assert_eq!(r.outputs[0].shape, [1, 1, 3]);
    assert_eq!(r.raw_output_contents[0].len(), 12);
}

/// gRPC health reports the server and each of its services as serving.
async fn assert_every_service_is_serving(server: &Server) {
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    for service in ["", "unidwm.v1.WorldModel", "inference.GRPCInferenceService"] {
        let status = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner()
            .status;
        assert_eq!(
            status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32,
            "{service}"
        );
    }
}
