//! Requests a careless or hostile client sends, against the real server: declared sizes that
//! would allocate without bound, image bombs, batches over the limit, missing or wrong API keys,
//! cross-origin browsers. Each is refused with its status and field, and the server stays up.

mod common;
mod server_support;

use serde_json::{json, Value};
use server_support::{form, image, Server};
use unidwm::server::proto::inference::grpc_inference_service_client::GrpcInferenceServiceClient;
use unidwm::server::proto::inference::{self as oip};
use unidwm::server::proto::unidwm::world_model_client::WorldModelClient;
use unidwm::server::proto::unidwm::{self as pb};

const A: &str = "astronaut_224x384.png";
/// The OIP REST inference path of the served model.
const INFER: &str = "/v2/models/unidwm/infer";

/// Asserts the server still plans a plain request (after whatever was refused before).
async fn assert_still_serving(client: &reqwest::Client, server: &Server) {
    let r = server.post_form(client, "/v1/plan", form(&[A], &[])).await;
    assert_eq!(r.status(), 200);
}

/// POSTs `body` to the OIP REST inference path: the status and the JSON answer (null if none).
async fn infer(client: &reqwest::Client, server: &Server, body: Value) -> (u16, Value) {
    let r = server.post_json(client, INFER, &body).await;
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// An OIP REST body of one FRAMES tensor of `shape` with JSON `data`.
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
    let mut grpc = server.inference().await;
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
    let bomb = reqwest::multipart::Form::new().part(
        "frame",
        reqwest::multipart::Part::bytes(bomb).file_name("bomb.jpg"),
    );
    let r = server.post_form(&client, "/v1/plan", bomb).await;
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "frame", "{v}");
    assert!(v["error"].as_str().unwrap().contains("60000x60000"), "{v}");

    // Still serving.
    assert_still_serving(&client, &server).await;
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
    let page = server.get(&client, "/ui").await.text().await.unwrap();
    assert!(page.contains("<title>UniDWM</title>") && page.contains("Authorization"));
    let r = server.get(&client, "/v2/models/unidwm").await;
    assert_eq!(r.status(), 401);

    let mut world = server.world_model().await;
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
    let r = server.get(&reqwest::Client::new(), "/health/live").await;
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn grpc_connections_share_the_connection_limit_and_their_streams_are_bounded() {
    use std::time::Duration;
    for bad in ["0", "-1", "x"] {
        for flag in ["--grpc-max-streams", "--grpc-concurrency"] {
            let run = common::unidwm(&["serve", &format!("{flag}={bad}")]);
            assert_eq!(run.code, Some(2), "{flag}={bad}: {}", run.stderr);
            assert!(run.stderr.contains(flag), "{}", run.stderr);
        }
    }
    let server = Server::start(&["--max-connections", "2", "--grpc-max-streams", "1"]).await;
    let channel = server.channel().await;
    // An open `Drive` session holds the connection's only stream: another call on the same
    // connection waits until it ends.
    let mut world = WorldModelClient::new(channel.clone());
    let (tx, outbound) = server_support::outbound::<pb::DriveRequest>(1);
    let session = world.drive(outbound).await.unwrap().into_inner();
    let mut probe = GrpcInferenceServiceClient::new(channel.clone());
    let live = || oip::ServerLiveRequest {};
    let held = tokio::time::timeout(Duration::from_millis(1500), probe.server_live(live())).await;
    assert!(
        held.is_err(),
        "a second stream was served beside the open session"
    );
    drop((tx, session));
    let answered = tokio::time::timeout(Duration::from_secs(10), probe.server_live(live()))
        .await
        .expect("served once the session ended")
        .unwrap();
    assert!(answered.into_inner().live);

    // The gRPC connection holds one of the two places, an idle HTTP connection the other: a
    // third connection waits until the gRPC one closes.
    let addr = server.http.trim_start_matches("http://").to_string();
    let _idle = tokio::net::TcpStream::connect(&addr).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let impatient = reqwest::Client::builder()
        .timeout(Duration::from_millis(1500))
        .build()
        .unwrap();
    let third = impatient.get(server.url("/health/live")).send().await;
    assert!(
        third.is_err(),
        "a third connection was served beside two open ones"
    );
    drop((world, probe, channel));
    drop(_idle);
    let r = reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .build()
        .unwrap()
        .get(server.url("/health/live"))
        .send()
        .await
        .expect("served once the gRPC connection closed");
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn a_grpc_message_that_never_arrives_is_answered_within_the_timeouts() {
    use std::time::{Duration, Instant};
    let server = Server::start(&["--body-timeout-s", "1", "--request-timeout-s", "1"]).await;
    // A unary call whose request message never comes: headers, then an open, silent body.
    let (_tx, silent) = server_support::outbound::<Result<Vec<u8>, std::io::Error>>(1);
    let client = reqwest::Client::builder()
        .http2_prior_knowledge()
        .build()
        .unwrap();
    let started = Instant::now();
    let call = client
        .post(format!(
            "{}/inference.GRPCInferenceService/ServerLive",
            server.grpc
        ))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(reqwest::Body::wrap_stream(silent))
        .send();
    let r = tokio::time::timeout(Duration::from_secs(15), call)
        .await
        .expect("answered, not held")
        .unwrap();
    let status = r
        .headers()
        .get("grpc-status")
        .map(|v| v.to_str().unwrap().to_string());
    assert!(
        status.as_deref().is_some_and(|s| s != "0"),
        "a gRPC error, not {status:?}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "{:?}",
        started.elapsed()
    );
}

#[tokio::test]
async fn a_slow_request_head_is_closed_within_the_header_timeout() {
    use std::time::{Duration, Instant};
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::net::TcpStream;
    // A non-finite or non-positive timeout is refused at start, naming the flag.
    for bad in ["inf", "NaN", "-1", "0"] {
        let run = common::unidwm(&["serve", &format!("--header-timeout-s={bad}")]);
        assert_eq!(run.code, Some(2), "{bad}: {}", run.stderr);
        assert!(run.stderr.contains("--header-timeout-s"), "{}", run.stderr);
    }
    let server = Server::start(&["--header-timeout-s", "1"]).await;
    let addr = server.http.trim_start_matches("http://").to_string();
    // Reads until the server closes the connection; what it sent, and when it closed.
    async fn until_closed(mut stream: TcpStream, start: Instant) -> (String, Duration) {
        let mut got = Vec::new();
        let mut buf = [0u8; 1024];
        loop {
            match tokio::time::timeout(Duration::from_secs(10), stream.read(&mut buf)).await {
                Err(_) => panic!("the connection is still open after 10 s"),
                Ok(Ok(0)) | Ok(Err(_)) => break,
                Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            }
        }
        (String::from_utf8_lossy(&got).into_owned(), start.elapsed())
    }
    // Half a request line, then nothing.
    let start = Instant::now();
    let mut half = TcpStream::connect(&addr).await.unwrap();
    half.write_all(b"POST /v1/pl").await.unwrap();
    let half = tokio::spawn(until_closed(half, start));
    // Headers trickling in, a byte every 100 ms: still late, though never silent for long.
    let start = Instant::now();
    let trickle = TcpStream::connect(&addr).await.unwrap();
    let (mut reader, mut writer) = trickle.into_split();
    let writing = tokio::spawn(async move {
        for b in
            b"GET /health/live HTTP/1.1\r\nHost: x\r\nX-Slow: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa"
        {
            if writer.write_all(&[*b]).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    });
    // Meanwhile others are served.
    let r = reqwest::get(server.url("/health/live")).await.unwrap();
    assert_eq!(r.status(), 200);
    let (sent, after) = half.await.unwrap();
    assert!(!sent.contains("200 OK"), "{sent}");
    assert!(after < Duration::from_secs(5), "closed after {after:?}");
    let mut got = Vec::new();
    let closed = tokio::time::timeout(Duration::from_secs(10), reader.read_to_end(&mut got)).await;
    assert!(
        closed.is_ok(),
        "the trickling connection is still open after 10 s"
    );
    assert!(
        start.elapsed() < Duration::from_secs(5),
        "{:?}",
        start.elapsed()
    );
    assert!(!String::from_utf8_lossy(&got).contains("200 OK"));
    writing.abort();
    // A prompt client on a fresh connection is still answered.
    let r = reqwest::get(server.url("/health/live")).await.unwrap();
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn binary_bytes_shapes_are_checked_never_allocated() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    // The binary extension: 12 pixels, then a BYTES COMMAND holding one 4-byte string whose
    // declared shape claims 10^13 (or 2^60) of them.
    for declared in [10_000_000_000_000i64, 1 << 60] {
        let header = json!({"inputs": [
            {"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, 2, 2, 3],
             "parameters": {"binary_data_size": 12}},
            {"name": "COMMAND", "datatype": "BYTES", "shape": [declared],
             "parameters": {"binary_data_size": 8}},
        ]});
        let mut raw = vec![0; 12];
        raw.extend_from_slice(&4u32.to_le_bytes());
        raw.extend_from_slice(b"left");
        let r = server
            .post_binary_tensors(&client, INFER, &header, &raw)
            .await;
        assert_eq!(r.status(), 400, "{declared}");
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["field"], "COMMAND", "{v}");
    }
    // The same over gRPC ModelInfer's raw contents.
    let mut grpc = server.inference().await;
    let tensor =
        |name: &str, datatype: &str, shape: Vec<i64>| oip::model_infer_request::InferInputTensor {
            name: name.into(),
            datatype: datatype.into(),
            shape,
            ..Default::default()
        };
    let mut command = 4u32.to_le_bytes().to_vec();
    command.extend_from_slice(b"left");
    let request = oip::ModelInferRequest {
        model_name: "unidwm".into(),
        inputs: vec![
            tensor("FRAMES", "UINT8", vec![1, 1, 2, 2, 3]),
            tensor("COMMAND", "BYTES", vec![10_000_000_000_000]),
        ],
        raw_input_contents: vec![vec![0; 12], command],
        ..Default::default()
    };
    let e = grpc.model_infer(request).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
    assert!(e.message().contains("COMMAND"), "{e}");
    // Still serving.
    assert_still_serving(&client, &server).await;
}

#[tokio::test]
async fn truncated_images_are_refused_and_frames_are_counted_before_decoding() {
    let server = Server::start(&[]).await;
    let client = reqwest::Client::new();
    let post =
        |form: reqwest::multipart::Form| client.post(server.url("/v1/plan")).multipart(form).send();
    let part = |bytes: Vec<u8>, name: &str| {
        reqwest::multipart::Part::bytes(bytes).file_name(name.to_string())
    };
    // Half a JPEG: libjpeg warns "premature end of data" and would fill the rest with grey.
    // Half a PNG: the decoder runs out of data inside the pixels.
    let jpeg = image("rocket.jpg");
    let png = image("coffee.png");
    for (cut, name) in [(&jpeg, "half.jpg"), (&png, "half.png")] {
        let half = cut[..cut.len() / 2].to_vec();
        let r = post(reqwest::multipart::Form::new().part("frame", part(half, name)))
            .await
            .unwrap();
        assert_eq!(r.status(), 400, "{name}");
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["field"], "frame", "{v}");
        let error = v["error"].as_str().unwrap_or_default();
        assert!(error.contains("truncated"), "{name}: {v}");
    }
    // Five undecodable frames: the count (the model takes 1 to 4) is refused first, so none is
    // decoded.
    let mut five = reqwest::multipart::Form::new();
    for i in 0..5 {
        five = five.part("frame", part(b"not an image".to_vec(), &format!("{i}.png")));
    }
    let r = post(five).await.unwrap();
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["field"], "frames", "{v}");
    // The whole JPEG is fine.
    let r = post(reqwest::multipart::Form::new().part("frame", part(jpeg, "rocket.jpg")))
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn json_logs_carry_no_query_strings_or_keys() {
    let logs = tempfile::NamedTempFile::new().unwrap();
    let mut command =
        server_support::serve_command(&["--log-format", "json", "--api-key", "k3y-s3cr3t"]);
    command
        .env("RUST_LOG", "info,tower_http=debug")
        .stderr(logs.reopen().unwrap());
    let server = Server::spawn_command(command);
    server.wait_ready().await;
    let client = reqwest::Client::new();
    let r = client
        .post(server.url("/v1/plan?seed=424242&steps=2"))
        .header("authorization", "Bearer k3y-s3cr3t")
        .multipart(form(&[A], &[]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let r = client
        .post(server.url("/v1/plan?seed=424242"))
        .header("x-api-key", "wr0ng-k3y")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    drop(server); // kills the server and waits for it, so the log is complete
    let text = std::fs::read_to_string(logs.path()).unwrap();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    for l in &lines {
        let v: Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}"));
        assert!(v.is_object(), "{l}");
    }
    assert!(
        lines.iter().any(|l| l.contains("/v1/plan")),
        "requests are logged: {text}"
    );
    for secret in ["424242", "k3y-s3cr3t", "wr0ng-k3y"] {
        assert!(!text.contains(secret), "{secret} in the log: {text}");
    }
}

#[tokio::test]
async fn shutdown_does_not_wait_for_a_body_that_never_arrives() {
    use std::time::Duration;
    use tokio::io::AsyncWriteExt;
    let mut server = Server::start(&["--shutdown-grace-s", "30"]).await;
    let addr = server.http.trim_start_matches("http://").to_string();
    let mut half = tokio::net::TcpStream::connect(&addr).await.unwrap();
    half.write_all(
        b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\
          Content-Length: 100\r\n\r\n{",
    )
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    server.terminate();
    let status = tokio::task::spawn_blocking(move || server.wait_exit(Duration::from_secs(10)))
        .await
        .unwrap();
    assert!(
        status.is_some_and(|s| s.success()),
        "exited cleanly without waiting out the grace: {status:?}"
    );
    drop(half);
}

#[tokio::test]
async fn metrics_need_the_key_with_metrics_auth() {
    let server = Server::start(&["--api-key", "m3trics", "--metrics-auth"]).await;
    let client = reqwest::Client::new();
    let r = server.get(&client, "/metrics").await;
    assert_eq!(r.status(), 401);
    let r = client
        .get(server.url("/metrics"))
        .header("authorization", "Bearer m3trics")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.text().await.unwrap().contains("unidwm_"));
    // Probes stay open.
    let r = server.get(&client, "/health/ready").await;
    assert_eq!(r.status(), 200);
}

/// JSON tensors cost about 20 times their text while parsed, so the JSON part of an OIP REST
/// body is bounded (`--max-json-mb`): a frame as 1.6 MB of JSON numbers is refused with 413
/// before it is parsed, and the same frame in the binary tensor extension is served.
#[tokio::test]
async fn json_bodies_are_bounded_and_binary_tensors_are_not() {
    let server = Server::start(&["--max-json-mb", "1"]).await;
    let client = reqwest::Client::new();
    let (h, w) = (448usize, 600usize);
    let pixels = vec![7u8; h * w * 3];
    let (status, v) = infer(
        &client,
        &server,
        frames(json!([1, 1, h, w, 3]), json!(pixels)),
    )
    .await;
    assert_eq!((status, v["field"].as_str()), (413, Some("body")), "{v}");
    assert!(
        v["error"]
            .as_str()
            .unwrap_or_default()
            .contains("--max-json-mb"),
        "{v}"
    );
    let header = json!({"inputs": [
        {"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, h, w, 3],
         "parameters": {"binary_data_size": pixels.len()}},
    ]});
    let r = server
        .post_binary_tensors(&client, INFER, &header, &pixels)
        .await;
    assert_eq!(r.status(), 200);
}

/// Maps are answered at the frames' size, so their size is bounded by `--max-answer-pixels`:
/// over it, predict and reconstruct (HTTP and OIP) answer 422 `frames` saying the limit, and a
/// plan of the same frames still answers.
#[tokio::test]
async fn an_answer_larger_than_the_pixel_budget_is_refused_with_the_budget() {
    // The astronaut is 384 x 224 = 86016 pixels.
    let server = Server::start(&["--max-answer-pixels", "80000"]).await;
    let client = reqwest::Client::new();
    for path in ["/v1/reconstruct", "/v1/predict"] {
        let r = server.post_form(&client, path, form(&[A], &[])).await;
        assert_eq!(r.status(), 422, "{path}");
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["field"], "frames", "{path}: {v}");
        let message = v["error"].as_str().unwrap();
        assert!(
            message.contains("384x224") && message.contains("80000 pixels"),
            "{path}: {message}"
        );
    }
    let pixels: Vec<u8> = vec![90; 300 * 300 * 3];
    let mut body = frames(json!([1, 1, 300, 300, 3]), json!(pixels));
    body["parameters"] = json!({"task": "reconstruct"});
    let (status, v) = infer(&client, &server, body).await;
    assert_eq!((status, v["field"].as_str()), (422, Some("FRAMES")), "{v}");
    assert_still_serving(&client, &server).await;
    let meta: Value = server
        .get(&client, "/v2/models/unidwm")
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(meta["parameters"]["max_answer_pixels"], 80000);
}
