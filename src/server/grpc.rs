//! gRPC: `unidwm.v1.WorldModel`, the Open Inference Protocol's `inference.GRPCInferenceService`
//! and the standard health service, with message limits raised to the body limit.

use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicU64, Ordering};

use futures_util::FutureExt;

use tokio::sync::watch;
use tonic::server::NamedService;
use tonic::{Request as GrpcRequest, Response as GrpcResponse, Status};
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

use super::auth::grpc_interceptor;
use super::engine::Submit;
use super::error::{ApiError, ErrorKind, REQUEST_ID_HEADER};
use super::input::validated;
use super::listener::{ConnectionLimits, LimitedListener};
use super::oip::{self, Data, InTensor, Param};
use super::proto::inference as pb_oip;
use super::proto::unidwm as pb;
use super::sessions::{push, EndReason};
use super::triton;
use super::AppState;
use tonic::service::interceptor::InterceptedService;
use unidwm_core::domain::{EgoInput, EgoStatus, Pose};
use unidwm_core::error::panic_message;
use unidwm_runtime::export::{f32_le_bytes, png_bytes};
use unidwm_runtime::pipeline::{FrameGeometry, PredictedFrame, Trajectory};
use unidwm_runtime::request::{
    PlanRequest, PredictRequest, RawEgo, RawFrame, RawNumber, RawOptions, RawRequest,
    ReconstructRequest, TaskInput,
};

use pb::world_model_server::{WorldModel, WorldModelServer};
use pb_oip::grpc_inference_service_server::{GrpcInferenceService, GrpcInferenceServiceServer};

/// Sets the overall status (`""`) and both services' to `status`.
async fn set_health(reporter: &HealthReporter, status: ServingStatus) {
    reporter.set_service_status("", status).await;
    reporter
        .set_service_status(
            <WorldModelServer<WorldModelService> as NamedService>::NAME,
            status,
        )
        .await;
    reporter
        .set_service_status(
            <GrpcInferenceServiceServer<InferenceService> as NamedService>::NAME,
            status,
        )
        .await;
}

/// The file descriptor set of this server's protos (build.rs), for reflection.
const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/unidwm_descriptor.bin"));

/// Every gRPC service: health (following readiness until `shutdown`), reflection,
/// `unidwm.v1.WorldModel` and `inference.GRPCInferenceService`.
pub async fn routes(
    state: AppState,
    shutdown: watch::Receiver<bool>,
) -> Result<tonic::service::Routes, String> {
    let limit = state.body_limit;
    let (reporter, health) = tonic_health::server::health_reporter();
    set_health(&reporter, ServingStatus::NotServing).await;
    // Health follows readiness: serving once the model is ready, not serving when draining.
    let watched = state.clone();
    let mut stop = shutdown.clone();
    tokio::spawn(async move {
        while !watched.serving() && !*stop.borrow() {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        if !*stop.borrow() {
            set_health(&reporter, ServingStatus::Serving).await;
        }
        let _ = stop.wait_for(|s| *s).await;
        set_health(&reporter, ServingStatus::NotServing).await;
    });
    let world = InterceptedService::new(
        WorldModelServer::new(WorldModelService(state.clone()))
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit),
        grpc_interceptor(state.keys.clone()),
    );
    let inference = InterceptedService::new(
        GrpcInferenceServiceServer::new(InferenceService(state.clone()))
            .max_decoding_message_size(limit)
            .max_encoding_message_size(limit),
        grpc_interceptor(state.keys.clone()),
    );
    // Both reflection versions: grpcurl and tonic clients ask `v1`; Python's grpcio-reflection,
    // older grpcurl and Postman ask `v1alpha`.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection()
        .build_v1()
        .map_err(|e| format!("gRPC reflection: {e}"))?;
    let reflection_v1alpha = reflection()
        .build_v1alpha()
        .map_err(|e| format!("gRPC reflection: {e}"))?;
    Ok(tonic::service::Routes::new(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(world)
        .add_service(inference))
}

/// Serves [`routes`] on a listener of its own until `shutdown`, with the per-connection bounds
/// of `limits` (streams open at once, requests running at once).
pub async fn serve(
    state: AppState,
    listener: LimitedListener,
    limits: ConnectionLimits,
    shutdown: watch::Receiver<bool>,
) -> Result<(), String> {
    let routes = routes(state, shutdown.clone()).await?;
    let mut rx = shutdown;
    tonic::transport::Server::builder()
        .max_concurrent_streams(limits.max_streams)
        .concurrency_limit_per_connection(limits.concurrency)
        .timeout(limits.grpc_call_timeout)
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
        .add_routes(routes)
        .serve_with_incoming_shutdown(listener.into_incoming(), async move {
            let _ = rx.wait_for(|s| *s).await;
        })
        .await
        .map_err(|e| format!("gRPC server: {e}"))
}

/// New requests are refused while draining, as over HTTP.
fn check_accepting(state: &AppState) -> Result<(), ApiError> {
    if state.is_draining() {
        return Err(ApiError::new(
            ErrorKind::Unavailable,
            None,
            "the server is shutting down",
        ));
    }
    Ok(())
}

/// The client's `x-request-id`, or a new one: errors quote it, as over HTTP.
fn request_id(metadata: &tonic::metadata::MetadataMap) -> String {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    metadata
        .get(REQUEST_ID_HEADER)
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 128)
        .map(str::to_string)
        .unwrap_or_else(|| {
            let n = NEXT.fetch_add(1, Ordering::Relaxed);
            format!("unidwm-grpc-{}-{n}", std::process::id())
        })
}

/// Runs a handler body with the request's id attached to its error, and its panics caught.
async fn handled<T>(
    metadata: &tonic::metadata::MetadataMap,
    body: impl std::future::Future<Output = Result<T, ApiError>>,
) -> Result<GrpcResponse<T>, Status> {
    let id = request_id(metadata);
    caught(&id, body)
        .await
        .map(GrpcResponse::new)
        .map_err(|e| e.with_request_id(&id).into())
}

/// A handler body's result, a panic inside it answered as an internal error (its text goes to
/// the log) so that the server and the other calls go on.
async fn caught<T>(
    id: &str,
    body: impl std::future::Future<Output = Result<T, ApiError>>,
) -> Result<T, ApiError> {
    match AssertUnwindSafe(body).catch_unwind().await {
        Ok(result) => result,
        Err(panic) => {
            tracing::error!(request_id = %id, "a gRPC handler panicked: {}", panic_message(panic.as_ref()));
            Err(ApiError::internal("a request handler panicked"))
        }
    }
}

pub struct WorldModelService(AppState);

/// A message's ego status (`at` names it in errors); each field holds none or two values.
fn ego_status(at: &str, e: &pb::EgoStatus) -> Result<EgoStatus, ApiError> {
    let pair = |v: &[f32], what: &str| -> Result<[f32; 2], ApiError> {
        match v {
            [] => Ok([0.0, 0.0]),
            [a, b] => Ok([*a, *b]),
            _ => Err(ApiError::unprocessable(
                "ego",
                format!("{at}.{what}: {} values (expected 2)", v.len()),
            )),
        }
    };
    Ok(EgoStatus {
        velocity: pair(&e.velocity, "velocity")?,
        acceleration: pair(&e.acceleration, "acceleration")?,
        command: None,
    })
}

/// A `FrameInput` as a raw request: frames, ego, command and seed.
fn raw_request(input: Option<pb::FrameInput>) -> Result<RawRequest, ApiError> {
    let input =
        input.ok_or_else(|| ApiError::bad_request("input", "the request has no `input`"))?;
    let ego = match input.ego.len() {
        0 => RawEgo::Absent,
        _ => RawEgo::Given(EgoInput::from(
            input
                .ego
                .iter()
                .enumerate()
                .map(|(i, e)| ego_status(&format!("ego[{i}]"), e))
                .collect::<Result<Vec<_>, ApiError>>()?,
        )),
    };
    Ok(RawRequest {
        frames: input
            .frames
            .into_iter()
            .enumerate()
            .map(|(i, bytes)| RawFrame::Encoded {
                name: format!("frame {i}"),
                bytes,
            })
            .collect(),
        ego,
        command: Some(input.command),
        options: RawOptions {
            seed: Some(RawNumber::Unsigned(input.seed)),
            ..Default::default()
        },
    })
}

/// proto3 has no absent scalars: 0 means "the default".
fn nonzero(v: u32) -> Option<RawNumber> {
    (v != 0).then_some(RawNumber::Unsigned(u64::from(v)))
}

impl WorldModelService {
    async fn run<T: TaskInput + Submit>(&self, raw: RawRequest) -> Result<T::Reply, ApiError> {
        check_accepting(&self.0)?;
        let engine = self.0.engine()?;
        let request: T = validated(raw, engine.limits()).await?;
        Ok(engine.submit(request).await?)
    }
}

fn pose(p: Pose) -> pb::Pose {
    pb::Pose {
        x: p[0],
        y: p[1],
        heading: p[2],
    }
}

fn trajectory(t: &Trajectory) -> pb::Trajectory {
    pb::Trajectory {
        poses: t.poses.iter().copied().map(pose).collect(),
        interval_s: t.interval_s,
    }
}

fn tensor(shape: &[usize], values: &[f32]) -> pb::Tensor {
    pb::Tensor {
        shape: shape.iter().map(|d| *d as i64).collect(),
        data: f32_le_bytes(values),
    }
}

fn geometry(g: &FrameGeometry) -> pb::FrameGeometry {
    let (h, w) = (g.height, g.width);
    pb::FrameGeometry {
        depth: Some(tensor(&[h, w], &g.depth)),
        depth_conf: Some(tensor(&[h, w], &g.depth_conf)),
        points: Some(tensor(&[h, w, 3], &g.points)),
        points_conf: Some(tensor(&[h, w], &g.points_conf)),
    }
}

fn predicted_frame(f: &PredictedFrame) -> Result<pb::PredictedFrame, ApiError> {
    let image = f
        .image
        .to_image()
        .ok_or_else(|| ApiError::internal("a predicted image has an inconsistent size"))?;
    Ok(pb::PredictedFrame {
        png: png_bytes(&image).map_err(ApiError::from_library)?,
        geometry: Some(geometry(&f.geometry)),
        ego_pose: Some(pose(f.ego_pose)),
    })
}

/// One `Drive` message as a session push.
fn drive_request(m: pb::DriveRequest) -> Result<RawRequest, ApiError> {
    Ok(RawRequest {
        frames: vec![RawFrame::Encoded {
            name: "frame".into(),
            bytes: m.frame,
        }],
        ego: match &m.ego {
            Some(e) => RawEgo::Given(EgoInput::One(ego_status("ego", e)?)),
            None => RawEgo::Absent,
        },
        command: Some(m.command),
        options: RawOptions {
            steps: m.steps.map(|s| RawNumber::Unsigned(u64::from(s))),
            seed: m.seed.map(RawNumber::Unsigned),
            ..Default::default()
        },
    })
}

/// What a `Drive` stream does with each message; the order, the panic guard and the draining
/// are [`answer_in_order`]'s, the same for every stream.
trait DriveSteps: Send {
    /// The answer to one message.
    fn answer(
        &mut self,
        m: pb::DriveRequest,
    ) -> impl std::future::Future<Output = Result<pb::DriveResponse, ApiError>> + Send;
    /// Resolves once the server starts draining.
    fn draining(&self) -> impl std::future::Future<Output = ()> + Send;
}

/// Answers a stream's messages in order until the client closes it, a message is bad or
/// panics (answered INTERNAL, as a unary call would be), or the server drains (the message in
/// flight is answered first).
async fn answer_in_order<S>(
    id: &str,
    mut inbound: S,
    steps: &mut impl DriveSteps,
    out: tokio::sync::mpsc::Sender<Result<pb::DriveResponse, Status>>,
) where
    S: futures_util::Stream<Item = Result<pb::DriveRequest, Status>> + Unpin,
{
    use futures_util::StreamExt;
    loop {
        let message = tokio::select! {
            m = inbound.next() => m,
            _ = steps.draining() => break,
        };
        let Some(Ok(m)) = message else { break };
        let answer = caught(id, steps.answer(m)).await;
        let failed = answer.is_err();
        let sent = out
            .send(answer.map_err(|e| e.with_request_id(id).into()))
            .await;
        if failed || sent.is_err() {
            break;
        }
    }
}

/// A `Drive` stream's session: opened by the first message (whose command it keeps), one push
/// per message, closed when the stream ends.
struct SessionSteps {
    state: AppState,
    session: Option<String>,
}

impl DriveSteps for SessionSteps {
    async fn answer(&mut self, m: pb::DriveRequest) -> Result<pb::DriveResponse, ApiError> {
        let engine = self.state.engine()?;
        let sid = match &self.session {
            Some(sid) => sid.clone(),
            None => {
                let command = unidwm_runtime::request::parse_command(Some(&m.command))?;
                let created = self.state.sessions.create(command, None)?;
                self.session = Some(created.id.clone());
                created.id
            }
        };
        let handle = self.state.sessions.get(&sid)?;
        let pushed = push(engine, &handle, drive_request(m)?).await?;
        Ok(pb::DriveResponse {
            trajectory: Some(trajectory(&pushed.plan.trajectory)),
            frames_in_window: pushed.frames_in_window as u32,
        })
    }

    async fn draining(&self) {
        while !self.state.is_draining() {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
    }
}

/// Serves one `Drive` stream; its session ends with it.
async fn drive_session(
    state: AppState,
    id: String,
    inbound: tonic::Streaming<pb::DriveRequest>,
    out: tokio::sync::mpsc::Sender<Result<pb::DriveResponse, Status>>,
) {
    let mut steps = SessionSteps {
        state,
        session: None,
    };
    answer_in_order(&id, inbound, &mut steps, out).await;
    if let Some(sid) = steps.session {
        steps.state.sessions.remove(&sid, EndReason::Closed);
    }
}

type DriveStream =
    std::pin::Pin<Box<dyn futures_util::Stream<Item = Result<pb::DriveResponse, Status>> + Send>>;

#[tonic::async_trait]
impl WorldModel for WorldModelService {
    type DriveStream = DriveStream;

    async fn drive(
        &self,
        request: GrpcRequest<tonic::Streaming<pb::DriveRequest>>,
    ) -> Result<GrpcResponse<DriveStream>, Status> {
        check_accepting(&self.0)?;
        let (metadata, _, inbound) = request.into_parts();
        let id = request_id(&metadata);
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tokio::spawn(drive_session(self.0.clone(), id, inbound, tx));
        let stream = futures_util::stream::unfold(rx, |mut rx| async move {
            rx.recv().await.map(|item| (item, rx))
        });
        Ok(GrpcResponse::new(Box::pin(stream)))
    }

    async fn plan(
        &self,
        request: GrpcRequest<pb::PlanRequest>,
    ) -> Result<GrpcResponse<pb::PlanResponse>, Status> {
        let (metadata, _, r) = request.into_parts();
        handled(&metadata, async {
            let mut raw = raw_request(r.input)?;
            raw.options.steps = nonzero(r.steps);
            let p = self.run::<PlanRequest>(raw).await?;
            Ok(pb::PlanResponse {
                trajectory: Some(trajectory(&p.trajectory)),
            })
        })
        .await
    }

    async fn reconstruct(
        &self,
        request: GrpcRequest<pb::ReconstructRequest>,
    ) -> Result<GrpcResponse<pb::ReconstructResponse>, Status> {
        let (metadata, _, r) = request.into_parts();
        handled(&metadata, async {
            let mut raw = raw_request(r.input)?;
            // Reconstruction samples nothing: the input's seed field does not apply.
            raw.options.seed = None;
            let rec = self.run::<ReconstructRequest>(raw).await?;
            Ok(pb::ReconstructResponse {
                frames: rec.frames.iter().map(geometry).collect(),
                ego_poses: rec.ego_poses.iter().copied().map(pose).collect(),
            })
        })
        .await
    }

    async fn predict(
        &self,
        request: GrpcRequest<pb::PredictRequest>,
    ) -> Result<GrpcResponse<pb::PredictResponse>, Status> {
        let (metadata, _, r) = request.into_parts();
        handled(&metadata, async {
            let mut raw = raw_request(r.input)?;
            raw.options.horizon = nonzero(r.horizon);
            raw.options.steps = nonzero(r.steps);
            raw.options.render = Some(r.render).filter(|s| !s.is_empty());
            let p = self.run::<PredictRequest>(raw).await?;
            Ok(pb::PredictResponse {
                frames: p
                    .frames
                    .iter()
                    .map(predicted_frame)
                    .collect::<Result<_, _>>()?,
                trajectory: Some(trajectory(&p.trajectory)),
            })
        })
        .await
    }
}

pub struct InferenceService(AppState);

impl InferenceService {
    async fn infer(
        &self,
        mut r: pb_oip::ModelInferRequest,
    ) -> Result<pb_oip::ModelInferResponse, ApiError> {
        check_accepting(&self.0)?;
        oip::check_model(&r.model_name, &r.model_version)?;
        let engine = self.0.engine()?;
        let (inputs, params, requested) = infer_inputs(
            std::mem::take(&mut r.inputs),
            std::mem::take(&mut r.raw_input_contents),
            &r.parameters,
            &r.outputs,
        )?;
        let outputs = oip::infer(engine, &self.0.sessions, inputs, &params, &requested).await?;
        Ok(pb_oip::ModelInferResponse {
            model_name: r.model_name,
            model_version: oip::MODEL_VERSION.into(),
            id: r.id,
            parameters: HashMap::new(),
            raw_output_contents: outputs.iter().map(|t| t.data.to_raw()).collect(),
            outputs: outputs
                .into_iter()
                .map(|t| pb_oip::model_infer_response::InferOutputTensor {
                    name: t.name.into(),
                    datatype: t.datatype.into(),
                    shape: t.shape.iter().map(|d| *d as i64).collect(),
                    parameters: HashMap::new(),
                    contents: None,
                })
                .collect(),
        })
    }
}

/// The input tensors, parameters and requested output names of an inference.
pub(super) type InferInputs = (Vec<InTensor>, HashMap<String, Param>, Vec<String>);

/// The input tensors (data from `raw_input_contents` or typed `contents`), parameters and
/// requested output names of a `ModelInfer` request. Pure, so the fuzz target calls it as the
/// service does.
pub(super) fn infer_inputs(
    inputs_pb: Vec<pb_oip::model_infer_request::InferInputTensor>,
    raw_input_contents: Vec<Vec<u8>>,
    parameters: &HashMap<String, pb_oip::InferParameter>,
    outputs: &[pb_oip::model_infer_request::InferRequestedOutputTensor],
) -> Result<InferInputs, ApiError> {
    let raw = !raw_input_contents.is_empty();
    if raw && raw_input_contents.len() != inputs_pb.len() {
        return Err(ApiError::bad_request(
            "raw_input_contents",
            format!(
                "{} raw contents for {} inputs",
                raw_input_contents.len(),
                inputs_pb.len()
            ),
        ));
    }
    let mut raw_contents = raw_input_contents.into_iter();
    let mut inputs = Vec::with_capacity(inputs_pb.len());
    for t in inputs_pb {
        let count = oip::element_count(&t.name, &t.shape)?;
        let data = match raw_contents.next() {
            Some(bytes) => Data::from_raw(&t.name, &t.datatype, &bytes, count)?,
            None => contents_data(&t.name, &t.datatype, t.contents.unwrap_or_default())?,
        };
        inputs.push(InTensor {
            name: t.name,
            datatype: t.datatype,
            shape: t.shape,
            data,
        });
    }
    let params: HashMap<String, Param> = parameters
        .iter()
        .filter_map(|(k, v)| Some((k.clone(), param(v)?)))
        .collect();
    let requested: Vec<String> = outputs.iter().map(|o| o.name.clone()).collect();
    Ok((inputs, params, requested))
}

fn param(p: &pb_oip::InferParameter) -> Option<Param> {
    use pb_oip::infer_parameter::ParameterChoice;
    Some(match p.parameter_choice.as_ref()? {
        ParameterChoice::BoolParam(b) => Param::Bool(*b),
        ParameterChoice::Int64Param(i) => Param::Int(*i),
        ParameterChoice::StringParam(s) => Param::Str(s.clone()),
    })
}

fn contents_data(
    name: &str,
    datatype: &str,
    c: pb_oip::InferTensorContents,
) -> Result<Data, ApiError> {
    match datatype {
        "UINT8" => c
            .uint_contents
            .into_iter()
            .map(|v| {
                u8::try_from(v)
                    .map_err(|_| ApiError::bad_request(name, format!("{name}: {v} is not a UINT8")))
            })
            .collect::<Result<_, _>>()
            .map(Data::U8),
        "FP32" => Ok(Data::F32(c.fp32_contents)),
        "BYTES" => Ok(Data::Bytes(c.bytes_contents)),
        other => Err(ApiError::bad_request(
            name,
            format!("{name}: unsupported datatype {other}"),
        )),
    }
}

#[tonic::async_trait]
impl GrpcInferenceService for InferenceService {
    async fn server_live(
        &self,
        _: GrpcRequest<pb_oip::ServerLiveRequest>,
    ) -> Result<GrpcResponse<pb_oip::ServerLiveResponse>, Status> {
        Ok(GrpcResponse::new(pb_oip::ServerLiveResponse { live: true }))
    }

    async fn server_ready(
        &self,
        _: GrpcRequest<pb_oip::ServerReadyRequest>,
    ) -> Result<GrpcResponse<pb_oip::ServerReadyResponse>, Status> {
        Ok(GrpcResponse::new(pb_oip::ServerReadyResponse {
            ready: self.0.serving(),
        }))
    }

    async fn model_ready(
        &self,
        request: GrpcRequest<pb_oip::ModelReadyRequest>,
    ) -> Result<GrpcResponse<pb_oip::ModelReadyResponse>, Status> {
        let r = request.into_inner();
        oip::check_model(&r.name, &r.version)?;
        Ok(GrpcResponse::new(pb_oip::ModelReadyResponse {
            ready: self.0.serving(),
        }))
    }

    async fn server_metadata(
        &self,
        _: GrpcRequest<pb_oip::ServerMetadataRequest>,
    ) -> Result<GrpcResponse<pb_oip::ServerMetadataResponse>, Status> {
        Ok(GrpcResponse::new(pb_oip::ServerMetadataResponse {
            name: "unidwm".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            extensions: oip::EXTENSIONS.iter().map(|s| s.to_string()).collect(),
        }))
    }

    async fn model_metadata(
        &self,
        request: GrpcRequest<pb_oip::ModelMetadataRequest>,
    ) -> Result<GrpcResponse<pb_oip::ModelMetadataResponse>, Status> {
        let r = request.into_inner();
        oip::check_model(&r.name, &r.version)?;
        let info = self.0.engine()?.info();
        let spec = |v: Vec<oip::TensorSpec>| {
            v.into_iter()
                .map(
                    |(name, datatype, shape)| pb_oip::model_metadata_response::TensorMetadata {
                        name: name.into(),
                        datatype: datatype.into(),
                        shape,
                    },
                )
                .collect()
        };
        Ok(GrpcResponse::new(pb_oip::ModelMetadataResponse {
            name: info.name.clone(),
            versions: vec![oip::MODEL_VERSION.into()],
            platform: oip::PLATFORM.into(),
            inputs: spec(oip::input_specs()),
            outputs: spec(oip::output_specs(info)),
        }))
    }

    async fn model_infer(
        &self,
        request: GrpcRequest<pb_oip::ModelInferRequest>,
    ) -> Result<GrpcResponse<pb_oip::ModelInferResponse>, Status> {
        let (metadata, _, r) = request.into_parts();
        handled(&metadata, self.infer(r)).await
    }

    async fn model_config(
        &self,
        request: GrpcRequest<pb_oip::ModelConfigRequest>,
    ) -> Result<GrpcResponse<pb_oip::ModelConfigResponse>, Status> {
        let (metadata, _, r) = request.into_parts();
        handled(&metadata, async {
            oip::check_model(&r.name, &r.version)?;
            let config = triton::model_config(self.0.engine()?, self.0.sessions.settings());
            Ok(pb_oip::ModelConfigResponse {
                config: Some(config),
            })
        })
        .await
    }

    async fn model_statistics(
        &self,
        request: GrpcRequest<pb_oip::ModelStatisticsRequest>,
    ) -> Result<GrpcResponse<pb_oip::ModelStatisticsResponse>, Status> {
        let (metadata, _, r) = request.into_parts();
        handled(&metadata, async {
            triton::statistics(self.0.engine()?, &r.name, &r.version)
        })
        .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A panicking handler answers INTERNAL with a generic message and the request id; the
    /// panic's text stays in the log and the server keeps serving.
    #[tokio::test]
    async fn a_handler_panic_answers_internal_with_the_request_id_only() {
        let mut metadata = tonic::metadata::MetadataMap::new();
        metadata.insert(REQUEST_ID_HEADER, "req-7".parse().unwrap());
        let status = handled::<()>(&metadata, async { panic!("secret detail") })
            .await
            .unwrap_err();
        assert_eq!(status.code(), tonic::Code::Internal);
        assert!(status.message().contains("req-7"), "{}", status.message());
        assert!(!status.message().contains("secret"), "{}", status.message());
        assert_eq!(status.metadata().get(REQUEST_ID_HEADER).unwrap(), "req-7");
    }

    /// A stream whose `panic_at`-th message panics (None: never), and never drains.
    struct Scripted {
        panic_at: Option<u32>,
        seen: u32,
    }

    impl DriveSteps for Scripted {
        async fn answer(&mut self, _m: pb::DriveRequest) -> Result<pb::DriveResponse, ApiError> {
            self.seen += 1;
            if Some(self.seen) == self.panic_at {
                panic!("secret detail of a failed push");
            }
            Ok(pb::DriveResponse {
                trajectory: None,
                frames_in_window: self.seen,
            })
        }

        async fn draining(&self) {
            std::future::pending::<()>().await
        }
    }

    /// The answers a stream of four messages gets.
    async fn drive_four(panic_at: Option<u32>) -> Vec<Result<u32, Status>> {
        let inbound = futures_util::stream::iter((0..4).map(|_| Ok(pb::DriveRequest::default())));
        let (tx, mut rx) = tokio::sync::mpsc::channel(8);
        let task = tokio::spawn(async move {
            let mut steps = Scripted { panic_at, seen: 0 };
            answer_in_order("req-9", inbound, &mut steps, tx).await;
        });
        let mut answers = Vec::new();
        while let Some(a) = rx.recv().await {
            answers.push(a.map(|r| r.frames_in_window));
        }
        task.await.expect("the stream's task itself does not panic");
        answers
    }

    /// A push that panics ends its own stream with INTERNAL (its text in the log only), after
    /// the answers before it; a stream beside it gets every answer.
    #[tokio::test]
    async fn a_panicking_push_ends_its_stream_with_internal_and_others_go_on() {
        let (failing, healthy) = tokio::join!(drive_four(Some(2)), drive_four(None));
        assert_eq!(failing.len(), 2, "{failing:?}");
        assert_eq!(failing[0].as_ref().ok(), Some(&1));
        let status = failing[1].as_ref().unwrap_err();
        assert_eq!(status.code(), tonic::Code::Internal);
        assert!(status.message().contains("req-9"), "{}", status.message());
        assert!(!status.message().contains("secret"), "{}", status.message());
        let healthy: Vec<u32> = healthy.into_iter().map(|a| a.unwrap()).collect();
        assert_eq!(healthy, [1, 2, 3, 4]);
    }

    /// The Python client's gRPC messages come from this descriptor of unidwm.proto; it must be
    /// the one this server was built with. `UNIDWM_BLESS=1 cargo test python_clients` writes it.
    #[test]
    fn the_python_clients_descriptor_is_the_servers() {
        const BUILT: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/unidwm_world_model.desc"));
        let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("clients/python/src/unidwm_client/unidwm.desc");
        if std::env::var_os("UNIDWM_BLESS").is_some() {
            std::fs::write(&shipped, BUILT).unwrap();
        }
        let on_disk = std::fs::read(&shipped).unwrap_or_default();
        assert!(
            on_disk == BUILT,
            "{} differs from proto/unidwm.proto as built: run UNIDWM_BLESS=1 cargo test python_clients",
            shipped.display()
        );
    }
}
