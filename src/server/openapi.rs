//! `/openapi.json`: the HTTP API described with utoipa's builders, from the same endpoint list
//! and parameter names the handlers check.

use axum::Json;
use utoipa::openapi::path::{
    HttpMethod, OperationBuilder, ParameterBuilder, ParameterIn, PathItem,
};
use utoipa::openapi::request_body::RequestBodyBuilder;
use utoipa::openapi::{
    Content, Info, OpenApi, OpenApiBuilder, PathsBuilder, RefOr, Required, ResponseBuilder, Schema,
};

struct Endpoint {
    method: HttpMethod,
    path: &'static str,
    summary: &'static str,
    query: &'static [(&'static str, &'static str)],
    body: &'static [&'static str],
    responses: &'static [(&'static str, &'static str, &'static str)],
}

const TASK_BODY: &[&str] = &["multipart/form-data", "application/json"];
const ERRORS: &[(&str, &str, &str)] = &[
    (
        "400",
        "Unreadable request (image, JSON, command, format): {\"error\", \"field\"}",
        "application/json",
    ),
    ("413", "Body over the limit", "application/json"),
    (
        "422",
        "Frames or ego values the model cannot take",
        "application/json",
    ),
    ("429", "Queue full", "application/json"),
    ("503", "Loading or shutting down", "application/json"),
    ("504", "Request timeout", "application/json"),
];

fn endpoints() -> Vec<Endpoint> {
    vec![
        Endpoint {
            method: HttpMethod::Post,
            path: "/v1/plan",
            summary: "Plan: 8 poses (x forward, y left, heading) at 0.5 s in the current ego frame",
            query: &[
                ("seed", "Noise seed"),
                ("steps", "Euler steps of the trajectory DiT"),
            ],
            body: TASK_BODY,
            responses: &[(
                "200",
                "{\"trajectory\": {\"poses\", \"interval_s\"}, \"model\"}",
                "application/json",
            )],
        },
        Endpoint {
            method: HttpMethod::Post,
            path: "/v1/reconstruct",
            summary: "Depth, point maps, confidences and ego poses of every input frame",
            query: &[
                ("format", "json | npz | ply"),
                ("min_conf", "PLY: drop points below this confidence"),
            ],
            body: TASK_BODY,
            responses: &[(
                "200",
                "JSON tensors {shape, dtype, data_b64}, or an .npz / binary .ply file",
                "application/json",
            )],
        },
        Endpoint {
            method: HttpMethod::Post,
            path: "/v1/predict",
            summary: "The next frames with their geometry, and the trajectory",
            query: &[
                ("format", "json | png (the first predicted frame)"),
                ("horizon", "Future frames (1 to 16)"),
                ("steps", "Euler steps of the frame DiT"),
                ("seed", "Noise seed"),
            ],
            body: TASK_BODY,
            responses: &[("200", "JSON, or image/png", "application/json")],
        },
        Endpoint {
            method: HttpMethod::Post,
            path: "/v2/models/{name}/infer",
            summary:
                "Open Inference Protocol inference (JSON tensors or the binary tensor extension)",
            query: &[],
            body: &["application/json", "application/octet-stream"],
            responses: &[("200", "Output tensors", "application/json")],
        },
        get("/v2", "Open Inference Protocol server metadata"),
        get("/v2/health/live", "Liveness"),
        get(
            "/v2/health/ready",
            "Readiness: 503 while loading or shutting down",
        ),
        get(
            "/v2/models/{name}",
            "Model metadata: input and output tensors",
        ),
        get("/v2/models/{name}/ready", "Model readiness"),
        get("/health/live", "Liveness"),
        get(
            "/health/ready",
            "Readiness: 503 while loading or shutting down",
        ),
        Endpoint {
            method: HttpMethod::Get,
            path: "/metrics",
            summary: "Prometheus metrics",
            query: &[],
            body: &[],
            responses: &[("200", "Prometheus text format", "text/plain")],
        },
    ]
}

fn get(path: &'static str, summary: &'static str) -> Endpoint {
    Endpoint {
        method: HttpMethod::Get,
        path,
        summary,
        query: &[],
        body: &[],
        responses: &[("200", "OK", "application/json")],
    }
}

fn no_schema() -> Content {
    Content::new(None::<RefOr<Schema>>)
}

pub fn build() -> OpenApi {
    let mut paths = PathsBuilder::new();
    for e in endpoints() {
        let mut op = OperationBuilder::new().summary(Some(e.summary));
        for (name, description) in e.query {
            op = op.parameter(
                ParameterBuilder::new()
                    .name(*name)
                    .parameter_in(ParameterIn::Query)
                    .required(Required::False)
                    .description(Some(*description)),
            );
        }
        if e.path.contains("{name}") {
            op = op.parameter(
                ParameterBuilder::new()
                    .name("name")
                    .parameter_in(ParameterIn::Path)
                    .required(Required::True)
                    .description(Some("The model name (`unidwm`)")),
            );
        }
        if !e.body.is_empty() {
            let mut body = RequestBodyBuilder::new().required(Some(Required::True));
            for ct in e.body {
                body = body.content(*ct, no_schema());
            }
            op = op.request_body(Some(body.build()));
        }
        let errors: &[(&str, &str, &str)] = if e.method == HttpMethod::Post {
            ERRORS
        } else {
            &[]
        };
        for (status, description, ct) in e.responses.iter().chain(errors) {
            op = op.response(
                *status,
                ResponseBuilder::new()
                    .description(*description)
                    .content(*ct, no_schema())
                    .build(),
            );
        }
        paths = paths.path(e.path, PathItem::new(e.method, op));
    }
    OpenApiBuilder::new()
        .info(Info::new("unidwm", env!("CARGO_PKG_VERSION")))
        .paths(paths)
        .build()
}

pub async fn document() -> Json<OpenApi> {
    Json(build())
}
