//! Starts the real `unidwm serve` binary on loopback ports picked by the OS and talks to it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use tonic::transport::Channel;
use unidwm::server::proto::inference::grpc_inference_service_client::GrpcInferenceServiceClient;
use unidwm::server::proto::unidwm::world_model_client::WorldModelClient;

/// The size of the fixture `astronaut_224x384.png` (height, width): maps and predicted frames
/// are answered at the size the frames were sent.
pub const ASTRONAUT_H: usize = 224;
pub const ASTRONAUT_W: usize = 384;

/// A running `unidwm serve` process, killed when dropped.
pub struct Server {
    child: Child,
    /// `http://127.0.0.1:PORT`
    pub http: String,
    /// `http://127.0.0.1:PORT` (for the gRPC client)
    pub grpc: String,
}

impl Server {
    /// Starts the server with the embedded model and `args`, once it has bound its ports
    /// (the model may still be loading).
    pub fn spawn(args: &[&str]) -> Server {
        let mut command = serve_command(args);
        command
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stderr(Stdio::inherit());
        Server::spawn_command(command)
    }

    /// Starts a prepared [`serve_command`] (its stdout is taken for the listening line), once
    /// it has bound its ports.
    pub fn spawn_command(mut command: Command) -> Server {
        let mut child = command
            .stdout(Stdio::piped())
            .spawn()
            .expect("starting unidwm serve");
        let stdout = child.stdout.take().expect("piped stdout");
        let mut line = String::new();
        BufReader::new(stdout)
            .read_line(&mut line)
            .expect("reading the listening line");
        let v: serde_json::Value =
            serde_json::from_str(&line).unwrap_or_else(|e| panic!("listening line `{line}`: {e}"));
        assert_eq!(v["event"], "listening", "{v}");
        Server {
            child,
            http: format!("http://{}", v["http"].as_str().unwrap()),
            grpc: format!("http://{}", v["grpc"].as_str().unwrap()),
        }
    }

    /// Starts the server and waits until it is ready.
    pub async fn start(args: &[&str]) -> Server {
        let server = Server::spawn(args);
        server.wait_ready().await;
        server
    }

    /// The server's HTTP URL of `path`.
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.http)
    }

    /// Waits (up to 120 s) until `/health/ready` answers 200.
    pub async fn wait_ready(&self) {
        let client = reqwest::Client::new();
        let deadline = Instant::now() + Duration::from_secs(120);
        while Instant::now() < deadline {
            if let Ok(r) = client.get(self.url("/health/ready")).send().await {
                if r.status() == 200 {
                    return;
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("the server was not ready within 120 s");
    }

    /// POSTs the multipart `form` to `path` with `client`: the answer, whatever its status.
    pub async fn post_form(
        &self,
        client: &reqwest::Client,
        path: &str,
        form: reqwest::multipart::Form,
    ) -> reqwest::Response {
        client
            .post(self.url(path))
            .multipart(form)
            .send()
            .await
            .unwrap()
    }

    /// POSTs `body` as JSON to `path` with `client`: the answer, whatever its status.
    pub async fn post_json(
        &self,
        client: &reqwest::Client,
        path: &str,
        body: &serde_json::Value,
    ) -> reqwest::Response {
        client.post(self.url(path)).json(body).send().await.unwrap()
    }

    /// POSTs an OIP body in the binary tensor extension to `path`: the JSON `header`, then
    /// the tensors' raw bytes.
    pub async fn post_binary_tensors(
        &self,
        client: &reqwest::Client,
        path: &str,
        header: &serde_json::Value,
        raw: &[u8],
    ) -> reqwest::Response {
        let header = header.to_string();
        let mut body = header.clone().into_bytes();
        body.extend_from_slice(raw);
        client
            .post(self.url(path))
            .header("content-type", "application/octet-stream")
            .header("inference-header-content-length", header.len())
            .body(body)
            .send()
            .await
            .expect("answered, not aborted")
    }

    /// GETs `path` with `client`: the answer, whatever its status.
    pub async fn get(&self, client: &reqwest::Client, path: &str) -> reqwest::Response {
        client.get(self.url(path)).send().await.unwrap()
    }

    /// GETs `path` with `client` and parses the answer as JSON.
    pub async fn get_json(&self, client: &reqwest::Client, path: &str) -> serde_json::Value {
        self.get(client, path).await.json().await.unwrap()
    }

    /// A gRPC channel to the server.
    pub async fn channel(&self) -> Channel {
        Channel::from_shared(self.grpc.clone())
            .unwrap()
            .connect()
            .await
            .unwrap()
    }

    /// A client of the `unidwm.v1.WorldModel` gRPC service, on a connection of its own.
    pub async fn world_model(&self) -> WorldModelClient<Channel> {
        WorldModelClient::connect(self.grpc.clone()).await.unwrap()
    }

    /// A client of the Open Inference Protocol gRPC service, on a connection of its own.
    pub async fn inference(&self) -> GrpcInferenceServiceClient<Channel> {
        GrpcInferenceServiceClient::connect(self.grpc.clone())
            .await
            .unwrap()
    }

    /// The Prometheus text of `/metrics`.
    pub async fn metrics(&self) -> String {
        reqwest::get(self.url("/metrics"))
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }

    /// Sends SIGTERM.
    pub fn terminate(&self) {
        let status = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .expect("running kill");
        assert!(status.success());
    }

    /// Waits for the process to exit, up to `timeout`.
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Some(status) = self.child.try_wait().unwrap() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

/// `unidwm serve` with the embedded model on loopback ports picked by the OS, then `args`.
pub fn serve_command(args: &[&str]) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_unidwm"));
    command
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ])
        .args(args);
    command
}

/// A sender and the stream of what it sends: the outbound half of a streaming gRPC call.
pub fn outbound<T: Send + 'static>(
    capacity: usize,
) -> (
    tokio::sync::mpsc::Sender<T>,
    impl futures_util::Stream<Item = T>,
) {
    let (tx, rx) = tokio::sync::mpsc::channel(capacity);
    let stream =
        futures_util::stream::unfold(rx, |mut rx: tokio::sync::mpsc::Receiver<T>| async move {
            rx.recv().await.map(|m| (m, rx))
        });
    (tx, stream)
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The path of the fixture image `name`.
pub fn image_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/images")
        .join(name)
}

/// The bytes of the fixture image `name`.
pub fn image(name: &str) -> Vec<u8> {
    std::fs::read(image_path(name)).unwrap()
}

/// A multipart form with the named fixture images as `frame` parts, plus text parts.
pub fn form(frames: &[&str], text: &[(&str, &str)]) -> reqwest::multipart::Form {
    let mut form = reqwest::multipart::Form::new();
    for f in frames {
        form = form.part(
            "frame",
            reqwest::multipart::Part::bytes(image(f)).file_name(f.to_string()),
        );
    }
    for (k, v) in text {
        form = form.text(k.to_string(), v.to_string());
    }
    form
}

/// The value of a Prometheus series (first sample whose line starts with `prefix`), 0 when
/// absent.
pub fn metric(text: &str, prefix: &str) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .find(|l| l.starts_with(prefix))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0)
}

/// The sum of every sample of series whose line starts with `prefix`.
pub fn metric_sum(text: &str, prefix: &str) -> f64 {
    text.lines()
        .filter(|l| !l.starts_with('#') && l.starts_with(prefix))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// Decodes a `{"shape", "dtype", "data_b64"}` tensor into its shape and values.
pub fn tensor(v: &serde_json::Value) -> (Vec<usize>, Vec<f32>) {
    use base64::Engine;
    assert_eq!(v["dtype"], "float32", "{v}");
    let shape: Vec<usize> = v["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d.as_u64().unwrap() as usize)
        .collect();
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(v["data_b64"].as_str().unwrap())
        .unwrap();
    let values: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(values.len(), shape.iter().product::<usize>());
    (shape, values)
}
