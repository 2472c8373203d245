//! What the load examples share: `unidwm serve` in this process on free loopback ports.

use std::time::{Duration, Instant};

use clap::Parser;
use unidwm::server::config::ServeArgs;

#[derive(Parser)]
struct Serve {
    #[command(flatten)]
    args: ServeArgs,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// Starts the server with `extra` flags on free ports and returns its HTTP base URL once it is
/// ready (within `ready_within`).
pub async fn serve(extra: &[String], ready_within: Duration) -> String {
    let (http, grpc) = (free_port(), free_port());
    let mut argv = vec![
        "serve".to_string(),
        "--addr".into(),
        format!("127.0.0.1:{http}"),
        "--grpc-addr".into(),
        format!("127.0.0.1:{grpc}"),
    ];
    argv.extend_from_slice(extra);
    let serve = Serve::parse_from(argv);
    let f32 = unidwm::selection::choose(unidwm::precision::Precision::F32, &[]).expect("f32 runs");
    std::thread::spawn(move || unidwm::server::serve(serve.args, f32).expect("server"));
    let base = format!("http://127.0.0.1:{http}");
    let client = reqwest::Client::new();
    let deadline = Instant::now() + ready_within;
    loop {
        if let Ok(r) = client.get(format!("{base}/health/ready")).send().await {
            if r.status() == 200 {
                return base;
            }
        }
        assert!(
            Instant::now() < deadline,
            "the server was not ready in time"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
