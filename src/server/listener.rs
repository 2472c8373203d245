//! Listeners with a bound on open connections (`--max-connections`, shared by the HTTP and gRPC
//! ports): past it, new connections wait in the kernel's backlog until one closes, so a flood of
//! idle or slow clients cannot grow the server's memory without bound. [`serve`] runs the HTTP
//! connections with a header read timeout (`--header-timeout-s`), so a client that never
//! finishes its request head cannot hold a place either, and with the HTTP/2 bounds of
//! [`ConnectionLimits`], which also hold for gRPC on its own port.

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::serve::Listener;
use http_body::{Frame, SizeHint};
use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, OwnedSemaphorePermit, Semaphore};

pub struct LimitedListener {
    inner: TcpListener,
    permits: Arc<Semaphore>,
}

impl LimitedListener {
    /// A listener whose connections each hold one of `permits` while open; listeners given
    /// the same permits share the bound.
    pub fn new(inner: TcpListener, permits: Arc<Semaphore>) -> Self {
        Self { inner, permits }
    }

    /// The accepted connections as a stream, for tonic's server.
    pub fn into_incoming(self) -> impl futures_util::Stream<Item = io::Result<LimitedStream>> {
        futures_util::stream::unfold(self, |mut listener| async move {
            let (io, _) = axum::serve::Listener::accept(&mut listener).await;
            Some((Ok(io), listener))
        })
    }
}

/// What one connection may ask of the server at once.
#[derive(Clone, Copy, Debug)]
pub struct ConnectionLimits {
    /// HTTP/1.1: time to send a request head (`--header-timeout-s`).
    pub header_timeout: Duration,
    /// HTTP/2: streams open at once (`--grpc-max-streams`), announced in the connection's
    /// settings, so a client queues further calls itself.
    pub max_streams: u32,
    /// Requests being handled at once (`--grpc-concurrency`); the rest wait.
    pub concurrency: usize,
    /// gRPC port: a call's handling until its response starts, its request message's arrival
    /// included (`--body-timeout-s` + `--request-timeout-s`, so the engine's own deadline
    /// answers first); a client's `grpc-timeout` shortens it.
    pub grpc_call_timeout: Duration,
}

/// A connection holding its place until it closes.
pub struct LimitedStream {
    stream: TcpStream,
    _permit: OwnedSemaphorePermit,
}

impl axum::serve::Listener for LimitedListener {
    type Io = LimitedStream;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        let permit = self
            .permits
            .clone()
            .acquire_owned()
            .await
            .expect("the semaphore is never closed");
        let (stream, addr) = axum::serve::Listener::accept(&mut self.inner).await;
        let stream = LimitedStream {
            stream,
            _permit: permit,
        };
        (stream, addr)
    }

    fn local_addr(&self) -> io::Result<Self::Addr> {
        self.inner.local_addr()
    }
}

impl tonic::transport::server::Connected for LimitedStream {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.connect_info()
    }
}

impl AsyncRead for LimitedStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for LimitedStream {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    // Forwarded, so that hyper sees a vectored transport and queues a body's chunks for
    // `writev`. Without it hyper copies every body into its connection's write buffer, which
    // then keeps the capacity of the largest answer the connection ever sent: a soak's 12
    // keep-alive connections held 210 MiB of it once answers came at the camera's size.
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }
}

/// A request body that fails with [`ShuttingDown`] if shutdown begins before it has fully
/// arrived, so that a client that never finishes its body does not hold the shutdown until
/// its deadline: its request is answered 503 and its connection closed.
struct UntilShutdown {
    inner: Incoming,
    shutdown: Pin<Box<dyn Future<Output = ()> + Send>>,
}

/// The error of a request body cut off by shutdown.
#[derive(Debug)]
pub struct ShuttingDown;

impl std::fmt::Display for ShuttingDown {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("the server is shutting down")
    }
}

impl std::error::Error for ShuttingDown {}

impl http_body::Body for UntilShutdown {
    type Data = Bytes;
    type Error = Box<dyn std::error::Error + Send + Sync>;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        if let Poll::Ready(frame) = Pin::new(&mut self.inner).poll_frame(cx) {
            return Poll::Ready(frame.map(|f| f.map_err(Into::into)));
        }
        match self.shutdown.as_mut().poll(cx) {
            Poll::Ready(()) => Poll::Ready(Some(Err(Box::new(ShuttingDown)))),
            Poll::Pending => Poll::Pending,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// Serves `app` (HTTP/1.1, and h2c for the single-port mode) on `listener` until `shutdown`
/// resolves, then stops accepting, lets each connection finish its requests and returns when
/// all have closed. This is `axum::serve` with graceful shutdown, plus hyper's HTTP/1 header
/// read timeout, which `axum::serve` does not set (it gives hyper no timer): a connection whose
/// request head has not fully arrived `limits.header_timeout` after hyper starts reading it
/// (idle keep-alive connections included) is closed. On shutdown, a request whose body is still
/// arriving is answered 503 at once ([`UntilShutdown`]).
pub async fn serve(
    mut listener: LimitedListener,
    app: axum::Router,
    limits: ConnectionLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) {
    // Connections watch `signal_rx` being dropped (shutdown) and hold `close_rx` until they end.
    let (signal_tx, signal_rx) = watch::channel(());
    tokio::spawn(async move {
        shutdown.await;
        drop(signal_rx);
    });
    let (close_tx, close_rx) = watch::channel(());
    loop {
        let (io, _) = tokio::select! {
            conn = listener.accept() => conn,
            _ = signal_tx.closed() => break,
        };
        let signal = signal_tx.clone();
        let service = tower::ServiceExt::map_request(
            app.clone(),
            move |req: axum::http::Request<Incoming>| {
                // gRPC streams (single-port mode) end on shutdown in their own way.
                let grpc = req
                    .headers()
                    .get(axum::http::header::CONTENT_TYPE)
                    .is_some_and(|v| v.as_bytes().starts_with(b"application/grpc"));
                if grpc {
                    return req.map(Body::new);
                }
                let signal = signal.clone();
                req.map(|inner| {
                    Body::new(UntilShutdown {
                        inner,
                        // Fused: a body may be polled again after it failed.
                        shutdown: Box::pin(futures_util::FutureExt::fuse(async move {
                            signal.closed().await
                        })),
                    })
                })
            },
        );
        // Per connection, as tonic applies it on the gRPC port.
        let service = TowerToHyperService::new(tower::limit::ConcurrencyLimit::new(
            service,
            limits.concurrency,
        ));
        let signal_tx = signal_tx.clone();
        let close_rx = close_rx.clone();
        tokio::spawn(async move {
            let mut builder = Builder::new(TokioExecutor::new());
            builder
                .http1()
                .timer(TokioTimer::new())
                .header_read_timeout(limits.header_timeout);
            // CONNECT protocol, as axum::serve enables it (HTTP/2 websockets).
            builder
                .http2()
                .enable_connect_protocol()
                .max_concurrent_streams(limits.max_streams);
            let conn = builder.serve_connection_with_upgrades(TokioIo::new(io), service);
            tokio::pin!(conn);
            // Fused: after it fires once, the loop waits for the connection alone.
            let mut signalled = std::pin::pin!(futures_util::FutureExt::fuse(signal_tx.closed()));
            loop {
                tokio::select! {
                    result = conn.as_mut() => {
                        if let Err(e) = result {
                            tracing::debug!("connection ended: {e}");
                        }
                        break;
                    }
                    _ = &mut signalled => conn.as_mut().graceful_shutdown(),
                }
            }
            drop(close_rx);
        });
    }
    drop(close_rx);
    drop(listener);
    close_tx.closed().await;
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// hyper writes bodies with `writev` only through a transport that says it can; through
    /// one that does not, it copies every body into a buffer that keeps its largest size.
    #[tokio::test]
    async fn a_limited_connection_writes_vectored_like_its_socket() {
        let tcp = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = tcp.local_addr().unwrap();
        let mut listener = LimitedListener::new(tcp, Arc::new(Semaphore::new(1)));
        let mut client = TcpStream::connect(addr).await.unwrap();
        let (mut io, _) = listener.accept().await;
        assert!(
            io.stream.is_write_vectored(),
            "the socket itself writes vectored"
        );
        assert!(io.is_write_vectored());
        let parts = [io::IoSlice::new(b"head "), io::IoSlice::new(b"body")];
        let mut written = io.write_vectored(&parts).await.unwrap();
        while written < 9 {
            written += io.write(&b"head body"[written..]).await.unwrap();
        }
        io.shutdown().await.unwrap();
        let mut got = Vec::new();
        client.read_to_end(&mut got).await.unwrap();
        assert_eq!(got, b"head body");
    }
}
