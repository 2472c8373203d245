# UniDWM inference server.
#   docker build -t unidwm .
#   docker run --rm -p 8080:8080 -p 8081:8081 unidwm
#   docker run --rm -p 8080:8080 -p 8081:8081 -v "$PWD/my-model:/models/model:ro" \
#       -e UNIDWM_MODEL=/models/model unidwm

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
# The protos compile in pure Rust (protox) and mozjpeg's C code with the image's gcc: no other
# system packages are needed.
RUN cargo build --release --locked --bin unidwm \
    && cp target/release/unidwm /usr/local/bin/unidwm

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends curl ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /nonexistent --shell /usr/sbin/nologin unidwm \
    && mkdir -p /models && chown unidwm /models
COPY --from=build /usr/local/bin/unidwm /usr/local/bin/unidwm
USER unidwm
# A model directory (from `unidwm init` or training), selected with UNIDWM_MODEL; without it
# the embedded default is served.
VOLUME ["/models"]
# The embedded default is written once to this cache at start (the user has no home).
ENV UNIDWM_CACHE_DIR=/tmp/unidwm \
    UNIDWM_ADDR=0.0.0.0:8080 \
    UNIDWM_GRPC_ADDR=0.0.0.0:8081 \
    UNIDWM_LOG_FORMAT=json \
    UNIDWM_SHUTDOWN_GRACE_S=8
EXPOSE 8080 8081
# Readiness, not liveness: 503 while the model loads and while shutting down.
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8080/v2/health/ready || exit 1
# SIGTERM drains: readiness 503, accepted requests answered, exit within the grace period
# (8 s, inside `docker stop`'s default 10 s; raise both together with --stop-timeout).
STOPSIGNAL SIGTERM
ENTRYPOINT ["unidwm", "serve"]
