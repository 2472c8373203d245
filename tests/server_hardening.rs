//! Requests a careless or hostile client sends, against the real server: declared sizes that
//! would allocate without bound, image bombs, batches over the limit, missing or wrong API keys,
//! cross-origin browsers. Each is refused with its status and field, and the server stays up.

mod server_support;

use serde_json::{json, Value};
use server_support::{form, image, Server};
use unidwm::server::proto::inference::grpc_inference_service_client::GrpcInferenceServiceClient;
use unidwm::server::proto::inference::{self as oip};
use unidwm::server::proto::unidwm::world_model_client::WorldModelClient;
use unidwm::server::proto::unidwm::{self as pb};

const A: &str = "astronaut_224x384.png";

async fn infer(client: &reqwest::Client, server: &Server, body: Value) -> (u16, Value) {
    let r = client
        .post(server.url("/v2/models/unidwm/infer"))
        .json(&body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

fn frames(shape: Value, data: Value) -> Value {
    json!({"inputs": [{"name": "FRAMES", "datatype": "UINT8", "shape": shape, "data": data}]})
}

/// rocket.jpg with its frame header (SOF0 at byte 766) declaring 60000 x 60000 pixels.
fn jpeg_bomb() -> Vec<u8> {
    let mut jpeg = image("rocket.jpg");
    assert_eq!(&jpeg[766..768], &[0xFF, 0xC0], "the fixture's SOF0 marker");
    jpeg[771..773].copy_from_slice(&60_000u16.to_be_bytes());
    jpeg[773..775].copy_from_slice(&60_000u16.to_be_bytes());
    jpeg
}

#[tokio::test]
async fn declared_sizes_are_checked_never_allocated() {
    let server = Server::start(&["--max-batch-items", "4", "--max-image-pixels", "1000000"]).await;
    let client = reqwest::Client::new();
    // A huge B with no frames: the element count is 0 and matches the empty data.
    let (status, v) = infer(
        &client,
        &server,
        frames(json!([1e15 as i64, 0, 1, 1, 3]), json!([])),
    )
    .await;
    assert_eq!((status, v["field"].as_str()), (422, Some("FRAMES")), "{v}");
    // A shape whose element count overflows, with 12 bytes.
    let big = (1i64 << 62) + 2;
    let (status, v) = infer(
        &client,
        &server,
        frames(json!([1, 1, big, big, 3]), json!(vec![0; 12])),
    )
    .await;
    assert_eq!((status, v["field"].as_str()), (422, Some("FRAMES")), "{v}");
    // 2^32 x 2^32 with no data.
    let (status, _) = infer(
        &client,
        &server,
        frames(json!([1, 1, 1i64 << 32, 1i64 << 32, 3]), json!([])),
    )
    .await;
    assert!(status == 400 || status == 422, "{status}");
    // A BYTES command declared as 10^13 strings, with one.
    let mut body = frames(json!([1, 1, 2, 2, 3]), json!(vec![0; 12]));
    body["inputs"].as_array_mut().unwrap().push(
        json!({"name": "COMMAND", "datatype": "BYTES", "shape": [10_000_000_000_000i64], "data": ["left"]}),
    );
    let (status, v) = infer(&client, &server, body).await;
    assert_eq!((status, v["field"].as_str()), (400, Some("COMMAND")), "{v}");
    // More items than --max-batch-items.
    let (status, v) = infer(
        &client,
        &server,
        frames(json!([5, 1, 1, 1, 3]), json!(vec![0; 15])),
    )
    .await;
    assert_eq!((status, v["field"].as_str()), (422, Some("FRAMES")), "{v}");
    assert!(
        v["error"].as_str().unwrap().contains("--max-batch-items"),
        "{v}"
    );
    // Raw pixels over the pixel limit.
    let (status, v) = infer(
        &client,
        &server,
        frames(json!([1, 1, 1001, 1000, 3]), json!(vec![0; 3_003_000])),
    )
    .await;
    assert_eq!((status, v["field"].as_str()), (422, Some("FRAMES")), "{v}");

    // The same huge B over gRPC ModelInfer.
    let mut grpc = GrpcInferenceServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let request = oip::ModelInferRequest {
        model_name: "unidwm".into(),
        inputs: vec![oip::model_infer_request::InferInputTensor {
            name: "FRAMES".into(),
            datatype: "UINT8".into(),
            shape: vec![1_000_000_000_000_000, 0, 1, 1, 3],
            ..Default::default()
        }],
        raw_input_contents: vec![Vec::new()],
        ..Default::default()
    };
    let e = grpc.model_infer(request).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");

    // An image bomb: a 60000 x 60000 JPEG header in 20 kB is refused before decoding.
    let bomb = jpeg_bomb();
    let r = client
        .post(server.url("/v1/plan"))
        .multipart(reqwest::multipart::Form::new().part(
            "frame",
            reqwest::multipart::Part::bytes(bomb).file_name("bomb.jpg"),
        ))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "frame", "{v}");
    assert!(v["error"].as_str().unwrap().contains("60000x60000"), "{v}");

    // Still serving.
    let r = client
        .post(server.url("/v1/plan"))
        .multipart(form(&[A], &[]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn api_keys_guard_inference_and_metadata_but_not_probes() {
    let server = Server::start(&["--api-key", "first,second"]).await;
    let client = reqwest::Client::new();
    let plan = |auth: Option<(&'static str, &'static str)>| {
        let mut req = client
            .post(server.url("/v1/plan"))
            .multipart(form(&[A], &[]));
        if let Some((k, v)) = auth {
            req = req.header(k, v);
        }
        req.send()
    };
    let r = plan(None).await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "authorization", "{v}");
    assert_eq!(
        plan(Some(("authorization", "Bearer wrong")))
            .await
            .unwrap()
            .status(),
        401
    );
    assert_eq!(
        plan(Some(("authorization", "Bearer second")))
            .await
            .unwrap()
            .status(),
        200
    );
    assert_eq!(
        plan(Some(("x-api-key", "first"))).await.unwrap().status(),
        200
    );
    for open in [
        "/health/ready",
        "/health/live",
        "/v2/health/ready",
        "/metrics",
        "/ui",
    ] {
        let r = client.get(server.url(open)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{open}");
    }
    // The page is served whole; its calls send the key the user enters.
    let page = client
        .get(server.url("/ui"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(page.contains("<title>UniDWM</title>") && page.contains("Authorization"));
    let r = client
        .get(server.url("/v2/models/unidwm"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);

    let mut world = WorldModelClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let request = || pb::PlanRequest {
        input: Some(pb::FrameInput {
            frames: vec![image(A)],
            ..Default::default()
        }),
        steps: 0,
    };
    let e = world.plan(request()).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e}");
    let mut keyed = tonic::Request::new(request());
    keyed
        .metadata_mut()
        .insert("authorization", "Bearer first".parse().unwrap());
    assert!(world.plan(keyed).await.is_ok());
}

#[tokio::test]
async fn cors_is_off_unless_origins_are_named() {
    let preflight = |server: &Server, origin: &'static str| {
        reqwest::Client::new()
            .request(reqwest::Method::OPTIONS, server.url("/v1/plan"))
            .header("origin", origin)
            .header("access-control-request-method", "POST")
            .send()
    };
    let closed = Server::start(&[]).await;
    let r = preflight(&closed, "https://evil.example").await.unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
    let r = reqwest::Client::new()
        .post(closed.url("/v1/plan"))
        .header("origin", "https://evil.example")
        .multipart(form(&[A], &[]))
        .send()
        .await
        .unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
    drop(closed);

    let open = Server::start(&["--cors-origin", "https://ui.example"]).await;
    let r = preflight(&open, "https://ui.example").await.unwrap();
    assert_eq!(
        r.headers()["access-control-allow-origin"],
        "https://ui.example"
    );
    let r = preflight(&open, "https://evil.example").await.unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
}

#[tokio::test]
async fn slow_bodies_get_408_and_open_connections_are_bounded() {
    use std::time::Duration;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::net::TcpStream;
    let server = Server::start(&["--body-timeout-s", "1", "--max-connections", "2"]).await;
    let addr = server.http.trim_start_matches("http://").to_string();
    // A slow client: the headers and 1 byte of a 100-byte body, then nothing.
    let mut slow = TcpStream::connect(&addr).await.unwrap();
    slow.write_all(
        b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\
          Content-Length: 100\r\n\r\n{",
    )
    .await
    .unwrap();
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(10), slow.read(&mut buf))
        .await
        .expect("answered, not held")
        .unwrap();
    let head = String::from_utf8_lossy(&buf[..n]).to_string();
    assert!(head.starts_with("HTTP/1.1 408"), "{head}");
    assert!(head.contains("\"field\":\"body\""), "{head}");
    drop(slow);
    tokio::time::sleep(Duration::from_millis(500)).await;
    // Two idle connections hold both places: a third waits until one closes.
    let first = TcpStream::connect(&addr).await.unwrap();
    let _second = TcpStream::connect(&addr).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let impatient = reqwest::Client::builder()
        .timeout(Duration::from_millis(1500))
        .build()
        .unwrap();
    assert!(
        impatient
            .get(server.url("/health/live"))
            .send()
            .await
            .is_err(),
        "a third connection is not served while two are open"
    );
    drop(first);
    let r = reqwest::Client::new()
        .get(server.url("/health/live"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
}
