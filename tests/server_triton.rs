//! Triton's model_configuration and statistics extensions (REST and gRPC), gRPC reflection and
//! the single-port mode, against the real server on loopback.

mod server_support;

use serde_json::{json, Value};
use server_support::{form, Server};
use unidwm::server::proto::inference::{self as oip, model_config::SchedulingChoice};
use unidwm::server::proto::unidwm as pb;

const A: &str = "astronaut_224x384.png";

/// GETs `path`: the status and the JSON answer.
async fn get(server: &Server, path: &str) -> (u16, Value) {
    let r = reqwest::get(server.url(path)).await.unwrap();
    (r.status().as_u16(), r.json().await.unwrap())
}

#[tokio::test]
async fn model_config_matches_the_metadata_and_the_flags() {
    let server = Server::start(&["--max-batch", "5", "--batch-window-ms", "3"]).await;
    let (status, meta) = get(&server, "/v2/models/unidwm").await;
    assert_eq!(status, 200);
    let (status, config) = get(&server, "/v2/models/unidwm/config").await;
    assert_eq!(status, 200, "{config}");
    assert_eq!(config["name"], "unidwm");
    assert_eq!(config["max_batch_size"], 5);
    // Each tensor's dims are the metadata's shape without the batch dimension.
    for (kind, key) in [("inputs", "input"), ("outputs", "output")] {
        let specs = meta[kind].as_array().unwrap();
        let tensors = config[key].as_array().unwrap();
        assert_eq!(specs.len(), tensors.len());
        for (m, c) in specs.iter().zip(tensors) {
            assert_eq!(m["name"], c["name"]);
            let shape = m["shape"].as_array().unwrap();
            let dims = if shape.len() == 1 {
                vec![json!(1)]
            } else {
                shape[1..].to_vec()
            };
            assert_eq!(c["dims"], json!(dims), "{}", c["name"]);
            let expected = match m["datatype"].as_str().unwrap() {
                "UINT8" => "TYPE_UINT8",
                "FP32" => "TYPE_FP32",
                _ => "TYPE_STRING",
            };
            assert_eq!(c["data_type"], expected);
        }
    }
    assert_eq!(config["input"][0]["optional"], false);
    assert_eq!(config["input"][1]["optional"], true);
    let oldest = &config["sequence_batching"]["oldest"];
    assert_eq!(oldest["preferred_batch_size"], json!([5]));
    assert_eq!(oldest["max_queue_delay_microseconds"], 3000);
    assert_eq!(oldest["max_candidate_sequences"], 64);
    assert_eq!(
        config["sequence_batching"]["max_sequence_idle_microseconds"],
        30_000_000
    );
    let (status, v) = get(&server, "/v2/models/unidwm/versions/1/config").await;
    assert_eq!((status, &v["name"]), (200, &json!("unidwm")));
    let (status, v) = get(&server, "/v2/models/other/config").await;
    assert_eq!((status, &v["field"]), (404, &json!("model")), "{v}");
    let (_, v) = get(&server, "/v2").await;
    let extensions = v["extensions"].as_array().unwrap();
    assert!(extensions.contains(&json!("model_configuration")));
    assert!(extensions.contains(&json!("statistics")));

    // gRPC ModelConfig carries the same.
    let mut grpc = server.inference().await;
    let c = grpc
        .model_config(oip::ModelConfigRequest {
            name: "unidwm".into(),
            version: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .config
        .unwrap();
    assert_eq!(c.max_batch_size, 5);
    assert_eq!(c.input.len(), 3);
    assert_eq!(c.input[0].dims, [-1, -1, -1, 3]);
    assert_eq!(c.input[0].data_type(), oip::DataType::TypeUint8);
    assert!(matches!(
        c.scheduling_choice,
        Some(SchedulingChoice::SequenceBatching(_))
    ));
    let err = grpc
        .model_config(oip::ModelConfigRequest {
            name: "other".into(),
            version: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound);
}

/// The number at `path` in the first model's statistics.
fn count(stats: &Value, path: &[&str]) -> u64 {
    let mut v = &stats["model_stats"][0];
    for p in path {
        v = &v[*p];
    }
    v.as_u64().unwrap_or_else(|| panic!("{path:?} in {stats}"))
}

#[tokio::test]
async fn statistics_count_what_the_engine_ran() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    // The warm-up runs before the engine, so a fresh server has counted nothing.
    let (status, before) = get(&server, "/v2/models/unidwm/stats").await;
    assert_eq!(status, 200, "{before}");
    assert_eq!(count(&before, &["inference_count"]), 0);
    assert_eq!(count(&before, &["last_inference"]), 0);

    let r = server.post_form(&client, "/v1/plan", form(&[A], &[])).await;
    assert_eq!(r.status(), 200);
    // An OIP request of two items counts two inferences.
    let frames = vec![7u8; 2 * 2 * 2 * 3];
    let body = json!({"inputs": [
        {"name": "FRAMES", "datatype": "UINT8", "shape": [2, 1, 2, 2, 3], "data": frames}
    ]});
    let r = server
        .post_json(&client, "/v2/models/unidwm/infer", &body)
        .await;
    assert_eq!(r.status(), 200);
    // A refused request never reaches the engine: not counted.
    let r = server
        .post_form(&client, "/v1/plan", form(&[A, A, A, A, A], &[]))
        .await;
    assert_eq!(r.status(), 422);

    let (_, after) = get(&server, "/v2/models/stats").await;
    assert_eq!(after["model_stats"][0]["name"], "unidwm");
    assert_eq!(count(&after, &["inference_count"]), 3);
    let batches = count(&after, &["execution_count"]);
    assert!((2..=3).contains(&batches), "{after}");
    for d in ["success", "queue", "compute_infer"] {
        assert_eq!(count(&after, &["inference_stats", d, "count"]), 3, "{d}");
    }
    assert_eq!(count(&after, &["inference_stats", "fail", "count"]), 0);
    let success_ns = count(&after, &["inference_stats", "success", "ns"]);
    let parts_ns = count(&after, &["inference_stats", "queue", "ns"])
        + count(&after, &["inference_stats", "compute_infer", "ns"]);
    assert!(
        success_ns > 0 && success_ns.abs_diff(parts_ns) <= 3,
        "{after}"
    );
    let batched: u64 = after["model_stats"][0]["batch_stats"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["batch_size"].as_u64().unwrap() * b["compute_infer"]["count"].as_u64().unwrap())
        .sum();
    assert_eq!(batched, 3, "{after}");
    assert!(count(&after, &["last_inference"]) > 0);
    let (status, v) = get(&server, "/v2/models/other/stats").await;
    assert_eq!((status, &v["field"]), (404, &json!("model")));

    // gRPC ModelStatistics: the same numbers, for the model or (empty name) every model.
    let mut grpc = server.inference().await;
    for name in ["unidwm", ""] {
        let s = grpc
            .model_statistics(oip::ModelStatisticsRequest {
                name: name.into(),
                version: String::new(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(s.model_stats.len(), 1);
        let m = &s.model_stats[0];
        assert_eq!(m.inference_count, 3);
        assert_eq!(m.execution_count, batches);
        assert_eq!(
            m.inference_stats.as_ref().unwrap().success.unwrap().count,
            3
        );
    }
}

/// The service names listed by gRPC reflection on `server`, over the reflection protocol's
/// package `$pb` (`v1` or `v1alpha`: the same messages in two packages, so one body for both).
macro_rules! reflected_services {
    ($server:expr, $pb:ident) => {{
        use tonic_reflection::pb::$pb::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::$pb::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::$pb::server_reflection_response::MessageResponse;
        use tonic_reflection::pb::$pb::ServerReflectionRequest;
        let mut client = ServerReflectionClient::new($server.channel().await);
        let request = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut replies = client
            .server_reflection_info(one_message(request))
            .await
            .unwrap()
            .into_inner();
        let reply = replies.message().await.unwrap().unwrap();
        match reply.message_response {
            Some(MessageResponse::ListServicesResponse(list)) => list
                .service
                .into_iter()
                .map(|s| s.name)
                .collect::<Vec<String>>(),
            other => panic!("not a service list: {other:?}"),
        }
    }};
}

/// A stream holding only `item`: the requests of a streaming call that sends one message.
fn one_message<T: Send + 'static>(item: T) -> impl futures_util::Stream<Item = T> {
    futures_util::stream::iter([item])
}

#[tokio::test]
async fn reflection_lists_every_service_over_v1_and_v1alpha() {
    let server = Server::start(&[]).await;
    // Python's grpcio-reflection, older grpcurl and Postman ask v1alpha; newer clients v1.
    let over_v1 = reflected_services!(server, v1);
    let over_v1alpha = reflected_services!(server, v1alpha);
    for s in [
        "unidwm.v1.WorldModel",
        "inference.GRPCInferenceService",
        "grpc.health.v1.Health",
    ] {
        assert!(over_v1.iter().any(|n| n == s), "{s} in {over_v1:?}");
    }
    // Each lists the same services, and itself as the reflection service.
    let without_reflection = |names: &[String]| -> Vec<String> {
        let mut kept: Vec<String> = names
            .iter()
            .filter(|n| !n.starts_with("grpc.reflection."))
            .cloned()
            .collect();
        kept.sort();
        kept
    };
    assert_eq!(
        without_reflection(&over_v1),
        without_reflection(&over_v1alpha)
    );
    assert!(over_v1.contains(&"grpc.reflection.v1.ServerReflection".to_string()));
    assert!(over_v1alpha.contains(&"grpc.reflection.v1alpha.ServerReflection".to_string()));
}

#[tokio::test]
async fn single_port_serves_http_and_grpc_on_one_port() {
    let server = Server::start(&["--single-port"]).await;
    assert_eq!(server.http, server.grpc);
    let r = server
        .post_form(&reqwest::Client::new(), "/v1/plan?seed=3", form(&[A], &[]))
        .await;
    assert_eq!(r.status(), 200);
    let http: Value = r.json().await.unwrap();
    assert_eq!(http["trajectory"]["poses"].as_array().unwrap().len(), 8);

    let mut world = server.world_model().await;
    let plan = world
        .plan(pb::PlanRequest {
            input: Some(pb::FrameInput {
                frames: vec![server_support::image(A)],
                seed: 3,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let poses = plan.trajectory.unwrap().poses;
    assert_eq!(poses.len(), 8);
    // The same request on both transports plans the same.
    let x0 = http["trajectory"]["poses"][0][0].as_f64().unwrap();
    assert!(
        (poses[0].x as f64 - x0).abs() < 1e-5,
        "{} vs {x0}",
        poses[0].x
    );
    // Health and reflection on the same port too.
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    let services = reflected_services!(server, v1);
    assert!(services.contains(&"unidwm.v1.WorldModel".to_string()));
}
