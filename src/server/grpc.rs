//! gRPC: `unidwm.v1.WorldModel`, the Open Inference Protocol's `inference.GRPCInferenceService`
//! and the standard health service, with message limits raised to the body limit.

use std::collections::HashMap;
use std::io::Cursor;

use tokio::sync::watch;
use tonic::server::NamedService;
use tonic::{Request as GrpcRequest, Response as GrpcResponse, Status};
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

use super::engine::{Output, Task};
use super::error::{ApiError, ErrorKind};
use super::input::{prepare, EncodedFrame, RawEgo, RawInput};
use super::oip::{self, Data, InTensor, Param};
use super::proto::inference as pb_oip;
use super::proto::unidwm as pb;
use super::tasks::{MAX_HORIZON, MAX_STEPS};
use super::AppState;
use crate::pipeline::{EgoInput, EgoStatus, FrameGeometry, SamplingOptions, Trajectory};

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

pub async fn serve(
    state: AppState,
    listener: tokio::net::TcpListener,
    shutdown: watch::Receiver<bool>,
) -> Result<(), String> {
    let limit = state.body_limit;
    let (reporter, health) = tonic_health::server::health_reporter();
    set_health(&reporter, ServingStatus::NotServing).await;
    // Health follows readiness: serving once the model is ready, not serving when draining.
    let watched = state.clone();
    let mut stop = shutdown.clone();
    tokio::spawn(async move {
        while !watched.engine.is_ready() && !*stop.borrow() {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        if !*stop.borrow() {
            set_health(&reporter, ServingStatus::Serving).await;
        }
        let _ = stop.wait_for(|s| *s).await;
        set_health(&reporter, ServingStatus::NotServing).await;
    });
    let world = WorldModelServer::new(WorldModelService(state.clone()))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    let inference = GrpcInferenceServiceServer::new(InferenceService(state.clone()))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    let mut rx = shutdown;
    tonic::transport::Server::builder()
        .add_service(health)
        .add_service(world)
        .add_service(inference)
        .serve_with_incoming_shutdown(
            tonic::transport::server::TcpIncoming::from(listener),
            async move {
                let _ = rx.wait_for(|s| *s).await;
            },
        )
        .await
        .map_err(|e| format!("gRPC server: {e}"))
}

/// New requests are refused while draining, as over HTTP.
fn check_accepting(state: &AppState) -> Result<(), Status> {
    if state.is_draining() {
        return Err(
            ApiError::new(ErrorKind::Unavailable, None, "the server is shutting down").into(),
        );
    }
    Ok(())
}

pub struct WorldModelService(AppState);

impl WorldModelService {
    async fn run(
        &self,
        input: Option<pb::FrameInput>,
        task: Task,
        frame_steps: Option<usize>,
    ) -> Result<Output, Status> {
        check_accepting(&self.0)?;
        let info = self.0.engine.ready_info()?.clone();
        let input =
            input.ok_or_else(|| ApiError::bad_request("input", "the request has no `input`"))?;
        let ego = match input.ego.len() {
            0 => RawEgo::Absent,
            _ => {
                let statuses = input
                    .ego
                    .iter()
                    .enumerate()
                    .map(|(i, e)| {
                        let pair = |v: &[f32], what: &str| -> Result<[f32; 2], ApiError> {
                            match v {
                                [] => Ok([0.0, 0.0]),
                                [a, b] => Ok([*a, *b]),
                                _ => Err(ApiError::unprocessable(
                                    "ego",
                                    format!("ego[{i}].{what}: {} values (expected 2)", v.len()),
                                )),
                            }
                        };
                        Ok(EgoStatus {
                            velocity: pair(&e.velocity, "velocity")?,
                            acceleration: pair(&e.acceleration, "acceleration")?,
                            command: None,
                        })
                    })
                    .collect::<Result<Vec<_>, ApiError>>()?;
                RawEgo::Given(if statuses.len() == 1 {
                    EgoInput::One(statuses[0])
                } else {
                    EgoInput::PerFrame(statuses)
                })
            }
        };
        let raw = RawInput {
            frames: input
                .frames
                .into_iter()
                .enumerate()
                .map(|(i, bytes)| EncodedFrame {
                    name: format!("frame {i}"),
                    bytes,
                })
                .collect(),
            ego,
            command: Some(input.command),
        };
        let sampling = SamplingOptions {
            seed: input.seed,
            frame_steps,
            trajectory_steps: None,
        };
        let request = prepare(raw, sampling, info).await?;
        Ok(self.0.engine.submit(task, request).await?)
    }
}

fn pose(p: [f32; 3]) -> pb::Pose {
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
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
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

fn unexpected() -> Status {
    ApiError::internal("the engine answered with another task's output").into()
}

#[tonic::async_trait]
impl WorldModel for WorldModelService {
    async fn plan(
        &self,
        request: GrpcRequest<pb::PlanRequest>,
    ) -> Result<GrpcResponse<pb::PlanResponse>, Status> {
        match self
            .run(request.into_inner().input, Task::Plan, None)
            .await?
        {
            Output::Plan(p) => Ok(GrpcResponse::new(pb::PlanResponse {
                trajectory: Some(trajectory(&p.trajectory)),
            })),
            _ => Err(unexpected()),
        }
    }

    async fn reconstruct(
        &self,
        request: GrpcRequest<pb::ReconstructRequest>,
    ) -> Result<GrpcResponse<pb::ReconstructResponse>, Status> {
        match self
            .run(request.into_inner().input, Task::Reconstruct, None)
            .await?
        {
            Output::Reconstruct(r) => Ok(GrpcResponse::new(pb::ReconstructResponse {
                frames: r.frames.iter().map(geometry).collect(),
                ego_poses: r.ego_poses.iter().copied().map(pose).collect(),
            })),
            _ => Err(unexpected()),
        }
    }

    async fn predict(
        &self,
        request: GrpcRequest<pb::PredictRequest>,
    ) -> Result<GrpcResponse<pb::PredictResponse>, Status> {
        let r = request.into_inner();
        let ranged = |v: u32, name: &str, max: usize| -> Result<Option<usize>, Status> {
            match v as usize {
                0 => Ok(None),
                v if v > max => Err(ApiError::unprocessable(
                    name,
                    format!("{name}: {v} is out of range (1 to {max})"),
                )
                .into()),
                v => Ok(Some(v)),
            }
        };
        let horizon = ranged(r.horizon, "horizon", MAX_HORIZON)?.unwrap_or(1);
        let steps = ranged(r.steps, "steps", MAX_STEPS)?;
        match self.run(r.input, Task::Predict { horizon }, steps).await? {
            Output::Predict(p) => {
                let frames = p
                    .frames
                    .iter()
                    .map(|f| {
                        let image = f.image.to_image().ok_or_else(|| {
                            ApiError::internal("a predicted image has an inconsistent size")
                        })?;
                        let mut png = Cursor::new(Vec::new());
                        image
                            .write_to(&mut png, image::ImageFormat::Png)
                            .map_err(|e| ApiError::internal(format!("PNG encoding failed: {e}")))?;
                        Ok(pb::PredictedFrame {
                            png: png.into_inner(),
                            geometry: Some(geometry(&f.geometry)),
                            ego_pose: Some(pose(f.ego_pose)),
                        })
                    })
                    .collect::<Result<Vec<_>, ApiError>>()?;
                Ok(GrpcResponse::new(pb::PredictResponse {
                    frames,
                    trajectory: Some(trajectory(&p.trajectory)),
                }))
            }
            _ => Err(unexpected()),
        }
    }
}

pub struct InferenceService(AppState);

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
        oip::check_model(&self.0.engine, &r.name, &r.version)?;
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
        oip::check_model(&self.0.engine, &r.name, &r.version)?;
        let info = self.0.engine.ready_info()?;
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
        check_accepting(&self.0)?;
        let r = request.into_inner();
        oip::check_model(&self.0.engine, &r.model_name, &r.model_version)?;
        let raw = !r.raw_input_contents.is_empty();
        if raw && r.raw_input_contents.len() != r.inputs.len() {
            return Err(ApiError::bad_request(
                "raw_input_contents",
                format!(
                    "{} raw contents for {} inputs",
                    r.raw_input_contents.len(),
                    r.inputs.len()
                ),
            )
            .into());
        }
        let mut raw_contents = r.raw_input_contents.into_iter();
        let mut inputs = Vec::with_capacity(r.inputs.len());
        for t in r.inputs {
            let count = t
                .shape
                .iter()
                .map(|d| (*d).max(0) as usize)
                .product::<usize>();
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
        let params: HashMap<String, Param> = r
            .parameters
            .iter()
            .filter_map(|(k, v)| Some((k.clone(), param(v)?)))
            .collect();
        let requested: Vec<String> = r.outputs.iter().map(|o| o.name.clone()).collect();
        let outputs = oip::infer(&self.0.engine, inputs, &params, &requested).await?;
        Ok(GrpcResponse::new(pb_oip::ModelInferResponse {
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
        }))
    }
}
