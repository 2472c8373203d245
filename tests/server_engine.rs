//! The engine behind `unidwm serve`, observed from outside: dynamic batching in /metrics, 429
//! under a flood, 504 on timeout, dropped work for clients that left, graceful shutdown.

mod server_support;

use std::time::Duration;

use server_support::{form, metric, metric_sum, Server};

const A: &str = "astronaut_224x384.png";
/// Flags under which the engine runs each request alone, as soon as it comes.
const ONE_AT_A_TIME: [&str; 4] = ["--max-batch", "1", "--batch-window-ms", "0"];

/// Plans the fixture frame: the status, or 0 if the request failed.
async fn plan(client: &reqwest::Client, server: &Server) -> u16 {
    client
        .post(server.url("/v1/plan"))
        .multipart(form(&[A], &[]))
        .send()
        .await
        .map(|r| r.status().as_u16())
        .unwrap_or(0)
}

#[tokio::test]
async fn concurrent_requests_run_in_fewer_batches() {
    let server = Server::start(&["--max-batch", "8", "--batch-window-ms", "300"]).await;
    let client = reqwest::Client::new();
    let before = server.metrics().await;
    let requests = 6;
    let statuses = futures_join(requests, || plan(&client, &server)).await;
    assert!(statuses.iter().all(|s| *s == 200), "{statuses:?}");
    let after = server.metrics().await;
    let batches = metric(&after, "unidwm_engine_batches_total{task=\"plan\"}")
        - metric(&before, "unidwm_engine_batches_total{task=\"plan\"}");
    let batched = metric_sum(&after, "unidwm_batch_size_sum{task=\"plan\"}")
        - metric_sum(&before, "unidwm_batch_size_sum{task=\"plan\"}");
    assert_eq!(batched, requests as f64, "every request ran once\n{after}");
    assert!(
        batches < requests as f64,
        "{batches} batches for {requests} requests\n{after}"
    );
}

#[tokio::test]
async fn a_full_queue_answers_429_at_once() {
    let server = Server::start(&[&["--queue-size", "1"][..], &ONE_AT_A_TIME].concat()).await;
    let client = reqwest::Client::new();
    let statuses = futures_join(10, || plan(&client, &server)).await;
    let ok = statuses.iter().filter(|s| **s == 200).count();
    let refused = statuses.iter().filter(|s| **s == 429).count();
    assert_eq!(ok + refused, 10, "{statuses:?}");
    assert!(ok >= 1 && refused >= 1, "{statuses:?}");
    let text = server.metrics().await;
    assert_eq!(
        metric(&text, "unidwm_rejected_requests_total"),
        refused as f64
    );
    assert!(
        metric(
            &text,
            "unidwm_requests_total{endpoint=\"/v1/plan\",status=\"429\"}"
        ) >= 1.0
    );
}

#[tokio::test]
async fn timeouts_answer_504_and_work_of_departed_clients_is_dropped() {
    // Long enough for the engine to take the second request before its own timeout on a
    // loaded machine; the first, of 3200 DiT steps, runs far past it.
    // 16 frames of maps at the astronaut's 384 x 224 (1.4 MP) need more than the default answer
    // budget.
    let flags = ["--request-timeout-s", "5", "--max-answer-pixels", "2000000"];
    let server = Server::start(&[&flags[..], &ONE_AT_A_TIME].concat()).await;
    let client = reqwest::Client::new();
    // A long predict runs past the timeout (504); another's client gives up once the engine
    // has its request (giving up on a clock instead raced the admission on a loaded machine:
    // the request could be abandoned before the engine had it, and was never work to drop).
    // The engine stops both at their next step: each counts as dropped, for its own reason.
    let predict = || {
        client
            .post(server.url("/v1/predict?horizon=16&steps=200"))
            .multipart(form(&[A], &[]))
            .send()
    };
    assert_eq!(predict().await.unwrap().status(), 504);
    let impatient = tokio::spawn(predict());
    // The engine counts a batch when it encodes a new request: the second one is its second.
    let batches = "unidwm_engine_batches_total{task=\"predict\"}";
    let mut admitted = false;
    for _ in 0..3000 {
        if metric(&server.metrics().await, batches) >= 2.0 {
            admitted = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(admitted, "the engine never took the second predict");
    impatient.abort();
    let dropped = "unidwm_dropped_requests_total";
    let mut text = String::new();
    for _ in 0..600 {
        text = server.metrics().await;
        if metric_sum(&text, dropped) >= 2.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(metric_sum(&text, dropped), 2.0, "{text}");
    let by_reason = |reason: &str| metric(&text, &format!("{dropped}{{reason=\"{reason}\"}}"));
    assert_eq!((by_reason("timeout"), by_reason("client_left")), (1.0, 1.0));
}

#[tokio::test]
async fn shutdown_answers_accepted_requests_then_exits() {
    let mut server = Server::start(&["--shutdown-grace-s", "30", "--max-batch", "1"]).await;
    let client = reqwest::Client::new();
    let in_flight = {
        let client = client.clone();
        let url = server.url("/v1/predict?horizon=1&steps=1");
        tokio::spawn(async move { client.post(url).multipart(form(&[A], &[])).send().await })
    };
    // Wait until the request is accepted (in flight) before signalling.
    let mut accepted = false;
    for _ in 0..200 {
        if metric(&server.metrics().await, "unidwm_in_flight_requests") >= 1.0 {
            accepted = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(accepted, "the predict request was never in flight");
    server.terminate();
    let response = in_flight
        .await
        .unwrap()
        .expect("the accepted request is answered");
    assert_eq!(response.status(), 200);
    let status = tokio::task::spawn_blocking(move || {
        let status = server.wait_exit(Duration::from_secs(20));
        (status, server)
    })
    .await
    .unwrap();
    let (status, server) = status;
    let status = status.expect("the server exits after answering");
    assert!(status.success(), "{status}");
    // Nothing listens any more.
    assert!(client.get(server.url("/health/live")).send().await.is_err());
}

/// Runs `n` copies of a request future concurrently.
async fn futures_join<F, Fut>(n: usize, make: F) -> Vec<u16>
where
    F: Fn() -> Fut,
    Fut: std::future::Future<Output = u16>,
{
    futures_util::future::join_all((0..n).map(|_| make())).await
}
