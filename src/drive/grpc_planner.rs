//! A running server as a closed-loop planner over gRPC: one `Drive` stream per episode (the
//! stream is the session), one `DriveRequest` per frame (PNG, so the server decodes the very
//! pixels the sim rendered, with its ego status and the command) and the plan of each
//! `DriveResponse`. The stream ends when the planner is dropped.

use futures_util::stream;
use tokio::sync::mpsc;
use tonic::metadata::MetadataValue;
use tonic::Streaming;

use super::http_planner::png_bytes;
use super::{ego_status, observed_frame, plan_of, MODEL_PLANNER};
use crate::proto::unidwm::world_model_client::WorldModelClient;
use crate::proto::unidwm::{DriveRequest, DriveResponse, EgoStatus};
use crate::proto::API_KEY_HEADER;
use unidwm_core::domain::Pose;
use unidwm_core::error::{Error, Result};
use unidwm_eval::closed_loop::{Observation, Plan, Planner};

/// One episode's `Drive` stream on a running server.
pub struct GrpcPlanner {
    runtime: tokio::runtime::Runtime,
    /// The stream's requests; dropping it ends the stream.
    requests: Option<mpsc::Sender<DriveRequest>>,
    responses: Streaming<DriveResponse>,
    endpoint: String,
}

impl GrpcPlanner {
    /// Opens a `Drive` stream on the server at `endpoint` (`http://host:port`, the server's
    /// gRPC port), with the server's API key as metadata when it asks for one.
    pub fn connect(endpoint: &str, api_key: Option<&str>) -> Result<Self> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| Error::internal(format!("could not start the async runtime: {e}")))?;
        let fail = |e: &dyn std::fmt::Display| {
            Error::invalid(format!("gRPC Drive stream to {endpoint}: {e}"))
        };
        let (requests, receiver) = mpsc::channel::<DriveRequest>(1);
        let outgoing = stream::unfold(receiver, |mut r| async { r.recv().await.map(|m| (m, r)) });
        let mut request = tonic::Request::new(outgoing);
        if let Some(key) = api_key {
            let value: MetadataValue<_> = key.parse().map_err(|e| fail(&e))?;
            request.metadata_mut().insert(API_KEY_HEADER, value);
        }
        let responses = runtime.block_on(async {
            let mut client = WorldModelClient::connect(endpoint.to_string())
                .await
                .map_err(|e| fail(&e))?;
            Ok::<_, Error>(
                client
                    .drive(request)
                    .await
                    .map_err(|e| fail(&e))?
                    .into_inner(),
            )
        })?;
        Ok(Self {
            runtime,
            requests: Some(requests),
            responses,
            endpoint: endpoint.to_string(),
        })
    }
}

impl Planner for GrpcPlanner {
    fn name(&self) -> String {
        MODEL_PLANNER.into()
    }

    fn needs_frames(&self) -> bool {
        true
    }

    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan> {
        let ego = ego_status(observation);
        let message = DriveRequest {
            frame: png_bytes(observed_frame(observation)?)?,
            ego: Some(EgoStatus {
                velocity: ego.velocity.to_vec(),
                acceleration: ego.acceleration.to_vec(),
            }),
            command: observation.command.name().to_string(),
            ..Default::default()
        };
        let endpoint = &self.endpoint;
        let fail = |e: &dyn std::fmt::Display| {
            Error::invalid(format!("gRPC Drive stream to {endpoint}: {e}"))
        };
        let requests = self
            .requests
            .as_ref()
            .ok_or_else(|| Error::internal("the Drive stream is closed"))?;
        let reply = self.runtime.block_on(async {
            requests.send(message).await.map_err(|e| fail(&e))?;
            self.responses
                .message()
                .await
                .map_err(|status| fail(&status.message()))?
                .ok_or_else(|| fail(&"the server ended the stream"))
        })?;
        let poses: Vec<Pose> = reply
            .trajectory
            .map(|t| t.poses.iter().map(|p| [p.x, p.y, p.heading]).collect())
            .unwrap_or_default();
        plan_of(&poses)
    }
}

impl Drop for GrpcPlanner {
    fn drop(&mut self) {
        // Closing the request side ends the stream, and with it the server's session.
        self.requests.take();
        let responses = &mut self.responses;
        let _ = self.runtime.block_on(responses.message());
    }
}
