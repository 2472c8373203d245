//! Open Inference Protocol REST: `/v2`, health, model metadata and readiness, and
//! `POST /v2/models/{name}/infer` with JSON tensors or the binary tensor extension.

use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};

use super::error::{ApiError, ErrorKind};
use super::oip::{
    check_model, data_to_json, element_count, infer, metadata_json, params_from_json, Data,
    InTensor, OutTensor, Param, EXTENSIONS, MODEL_VERSION,
};
use super::oip_json::{InferBody, InputJson, Inputs};
use super::tasks::read_body;
use super::{wire, AppState};

/// The binary extension's header: the length of the JSON part of the body.
pub const HEADER_LENGTH: &str = "inference-header-content-length";

#[utoipa::path(get, path = "/v2", tag = "oip",
    responses((status = 200, description = "Server metadata", body = wire::OipJson)))]
pub async fn server_metadata() -> Json<Value> {
    Json(json!({"name": "unidwm", "version": env!("CARGO_PKG_VERSION"), "extensions": EXTENSIONS}))
}

/// `/v2/models/{name}[/versions/{version}]/...`: the model, and its version when the path
/// names one.
#[derive(serde::Deserialize)]
pub struct ModelPath {
    pub name: String,
    #[serde(default)]
    pub version: String,
}

#[utoipa::path(get, path = "/v2/models/{name}", tag = "oip", params(("name" = String, Path)),
    responses((status = 200, description = "Model metadata: input and output tensors", body = wire::OipJson), wire::TaskErrors, wire::NotFound))]
pub async fn model_metadata(
    State(state): State<AppState>,
    Path(model): Path<ModelPath>,
) -> Result<Json<Value>, ApiError> {
    check_model(&model.name, &model.version)?;
    let engine = state.engine()?;
    Ok(Json(metadata_json(engine.info(), &engine.limits())))
}

#[utoipa::path(get, path = "/v2/models/{name}/ready", tag = "oip", params(("name" = String, Path)),
    responses((status = 200, description = "Ready", body = wire::ProbeJson), wire::TaskErrors, wire::NotFound))]
pub async fn model_ready(
    State(state): State<AppState>,
    Path(model): Path<ModelPath>,
) -> Result<Response, ApiError> {
    check_model(&model.name, &model.version)?;
    Ok(readiness(&state))
}

/// 200 `{"ready": true}` when the server can serve; 503 while loading or shutting down.
pub fn readiness(state: &AppState) -> Response {
    probe("ready", state.serving())
}

/// A health probe's answer: 200 `{key: true}`, or 503 `{key: false}`.
pub fn probe(key: &str, ok: bool) -> Response {
    let status = if ok {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(json!({ key: ok }))).into_response()
}

/// Open Inference Protocol inference: JSON tensors, or the binary tensor extension.
#[utoipa::path(post, path = "/v2/models/{name}/infer", tag = "oip", params(("name" = String, Path)),
    request_body(content((wire::OipJson = "application/json"), (String = "application/octet-stream"))),
    responses((status = 200, description = "Output tensors", content(
        (wire::OipJson = "application/json"), (String = "application/octet-stream"))), wire::TaskErrors,
        wire::NotFound))]
pub async fn infer_handler(
    State(state): State<AppState>,
    Path(model): Path<ModelPath>,
    headers: HeaderMap,
    body: Body,
) -> Response {
    infer_rest(state, model, headers, body)
        .await
        .unwrap_or_else(IntoResponse::into_response)
}

async fn infer_rest(
    state: AppState,
    model: ModelPath,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    check_model(&model.name, &model.version)?;
    let name = model.name;
    let engine = state.engine()?;
    let bytes = read_body(body, state.body_limit).await?;
    let (header, inputs) = parse_body(headers.get(HEADER_LENGTH), &bytes, state.json_limit)?;
    let params = params_from_json(header.get("parameters"));
    let all_binary = matches!(params.get("binary_data_output"), Some(Param::Bool(true)));
    let (requested, binary_outputs) = requested_outputs(&header)?;
    let outputs = infer(engine, &state.sessions, inputs, &params, &requested).await?;
    let binary = |name: &str| all_binary || binary_outputs.iter().any(|b| b == name);
    encode_response(&name, header.get("id"), &outputs, binary)
}

/// A REST inference body split at its JSON header (`Inference-Header-Content-Length` bytes,
/// the whole body when absent): the header and its input tensors, with their data from JSON or
/// from the binary tail. Pure, so the fuzz target calls it as the handler does.
pub(super) fn parse_body(
    header_length: Option<&HeaderValue>,
    bytes: &[u8],
    json_limit: usize,
) -> Result<(Value, Vec<InTensor>), ApiError> {
    let json_len = match header_length {
        None => bytes.len(),
        Some(v) => v
            .to_str()
            .ok()
            .and_then(|s| s.trim().parse::<usize>().ok())
            .filter(|n| *n <= bytes.len())
            .ok_or_else(|| {
                ApiError::bad_request(
                    HEADER_LENGTH,
                    format!(
                        "{HEADER_LENGTH}: not a length within the {}-byte body",
                        bytes.len()
                    ),
                )
            })?,
    };
    // Tensor data is read into compact lists (`oip_json`); the rest of the body is parsed as a
    // JSON tree, some 20 times its text, which this bound on the text bounds.
    if json_len > json_limit {
        return Err(ApiError::new(
            ErrorKind::PayloadTooLarge,
            Some("body"),
            format!(
                "the JSON part of the request is {json_len} bytes, over the {json_limit}-byte \
                 limit (--max-json-mb); send large tensors in the binary tensor extension \
                 ({HEADER_LENGTH})"
            ),
        ));
    }
    let body: InferBody = serde_json::from_slice(&bytes[..json_len]).map_err(|e| {
        ApiError::bad_request(
            "body",
            format!("the inference request is not valid JSON: {e}"),
        )
    })?;
    let inputs = parse_inputs(body.inputs, &bytes[json_len..])?;
    Ok((body.header, inputs))
}

/// The `inputs` of a request, with their data from JSON or from the binary tail.
fn parse_inputs(inputs_json: Inputs, mut binary: &[u8]) -> Result<Vec<InTensor>, ApiError> {
    let Inputs::List(inputs_json) = inputs_json else {
        return Err(ApiError::bad_request(
            "inputs",
            "the inference request has no `inputs` list",
        ));
    };
    let mut inputs = Vec::with_capacity(inputs_json.len());
    for InputJson { fields, data } in inputs_json {
        let input = fields.map(Value::Object).unwrap_or(Value::Null);
        let name = input
            .get("name")
            .and_then(Value::as_str)
            .ok_or_else(|| ApiError::bad_request("inputs", "an input has no `name`"))?
            .to_string();
        let datatype = input
            .get("datatype")
            .and_then(Value::as_str)
            .unwrap_or("")
            .to_string();
        let shape: Vec<i64> = input
            .get("shape")
            .and_then(Value::as_array)
            .and_then(|s| s.iter().map(Value::as_i64).collect())
            .ok_or_else(|| {
                ApiError::bad_request(&name, format!("{name}: `shape` must be a list of integers"))
            })?;
        let count = element_count(&name, &shape)?;
        let binary_size = input
            .get("parameters")
            .and_then(|p| p.get("binary_data_size"))
            .and_then(Value::as_u64);
        let data = match (binary_size, data) {
            (Some(size), _) => {
                let size = usize::try_from(size)
                    .ok()
                    .filter(|s| *s <= binary.len())
                    .ok_or_else(|| {
                        ApiError::bad_request(
                            &name,
                            format!("{name}: binary_data_size {size} runs past the body"),
                        )
                    })?;
                let (mine, rest) = binary.split_at(size);
                binary = rest;
                Data::from_raw(&name, &datatype, mine, count)?
            }
            (None, Some(data)) => data.into_data(&name, &datatype)?,
            (None, None) => {
                return Err(ApiError::bad_request(
                    &name,
                    format!("{name}: neither `data` nor binary_data_size"),
                ))
            }
        };
        inputs.push(InTensor {
            name,
            datatype,
            shape,
            data,
        });
    }
    Ok(inputs)
}

/// The names of the requested outputs, and those asked for as binary data.
pub(super) fn requested_outputs(header: &Value) -> Result<(Vec<String>, Vec<String>), ApiError> {
    let mut requested = Vec::new();
    let mut binary = Vec::new();
    for o in header
        .get("outputs")
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
    {
        let name = o
            .get("name")
            .and_then(Value::as_str)
            .ok_or_else(|| ApiError::bad_request("outputs", "a requested output has no `name`"))?;
        requested.push(name.to_string());
        if o.get("parameters")
            .and_then(|p| p.get("binary_data"))
            .and_then(Value::as_bool)
            == Some(true)
        {
            binary.push(name.to_string());
        }
    }
    Ok((requested, binary))
}

/// The response: JSON alone, or JSON then the binary tensors (the binary extension).
fn encode_response(
    name: &str,
    id: Option<&Value>,
    outputs: &[OutTensor],
    binary: impl Fn(&str) -> bool,
) -> Result<Response, ApiError> {
    let mut json_outputs = Vec::with_capacity(outputs.len());
    let mut tail = Vec::new();
    for t in outputs {
        let mut o = json!({"name": t.name, "datatype": t.datatype, "shape": t.shape});
        if binary(t.name) {
            let raw = t.data.to_raw();
            o["parameters"] = json!({"binary_data_size": raw.len()});
            tail.extend_from_slice(&raw);
        } else {
            o["data"] = data_to_json(&t.data);
        }
        json_outputs.push(o);
    }
    let mut response_json =
        json!({"model_name": name, "model_version": MODEL_VERSION, "outputs": json_outputs});
    if let Some(id) = id {
        response_json["id"] = id.clone();
    }
    let head = serde_json::to_vec(&response_json).map_err(|e| ApiError::internal(e.to_string()))?;
    if tail.is_empty() {
        let mut response = Body::from(head).into_response();
        response.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        );
        return Ok(response);
    }
    let head_len = head.len();
    let mut body = head;
    body.extend_from_slice(&tail);
    let mut response = Body::from(body).into_response();
    let h = response.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    h.insert(HEADER_LENGTH, HeaderValue::from(head_len));
    Ok(response)
}
