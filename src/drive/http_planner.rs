//! A running server as a closed-loop planner, through the session API a car would call over
//! HTTP: `POST /v1/sessions` once per episode, then `POST /v1/sessions/{id}/frames` with each
//! frame (PNG, so the server decodes the very pixels the sim rendered), its ego status and the
//! command; the session is closed (`DELETE`) when the planner is dropped.

use std::io::Cursor;

use reqwest::multipart::{Form, Part};
use serde_json::Value;

use super::{ego_status, observed_frame, plan_of, MODEL_PLANNER};
use crate::proto::API_KEY_HEADER;
use unidwm_core::domain::Pose;
use unidwm_core::error::{Error, Result};
use unidwm_eval::closed_loop::{Observation, Plan, Planner};

/// One episode's session on a running server.
pub struct ServerPlanner {
    runtime: tokio::runtime::Runtime,
    client: reqwest::Client,
    /// `http://host:port`, without a trailing slash.
    base: String,
    api_key: Option<String>,
    session_id: String,
}

impl ServerPlanner {
    /// Opens a session on the server at `base` (`http://host:port`, see [`ServerUrl`]), with
    /// the server's API key when it asks for one.
    pub fn connect(base: &str, api_key: Option<&str>) -> Result<Self> {
        let base = base.to_string();
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| Error::internal(format!("could not start the async runtime: {e}")))?;
        let mut planner = Self {
            runtime,
            client: reqwest::Client::new(),
            base,
            api_key: api_key.map(str::to_string),
            session_id: String::new(),
        };
        let created = planner.send(
            planner
                .request(reqwest::Method::POST, "/v1/sessions")
                .json(&serde_json::json!({})),
            "POST /v1/sessions",
        )?;
        planner.session_id = created["session_id"]
            .as_str()
            .ok_or_else(|| Error::internal(format!("the server's session has no id: {created}")))?
            .to_string();
        Ok(planner)
    }

    fn request(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let builder = self.client.request(method, format!("{}{path}", self.base));
        match &self.api_key {
            Some(key) => builder.header(API_KEY_HEADER, key),
            None => builder,
        }
    }

    /// Sends `request` and reads its JSON answer; a failure names the server's own message.
    fn send(&self, request: reqwest::RequestBuilder, what: &str) -> Result<Value> {
        let base = &self.base;
        self.runtime.block_on(async {
            let response = request
                .send()
                .await
                .map_err(|e| Error::invalid(format!("{what} to {base}: {e}")))?;
            let status = response.status();
            let body: Value = response.json().await.map_err(|e| {
                Error::invalid(format!("{what} to {base}: {status}, not JSON ({e})"))
            })?;
            if !status.is_success() {
                return Err(Error::invalid(format!(
                    "{what} to {base}: {status}: {}",
                    body["error"].as_str().unwrap_or("(no message)")
                )));
            }
            Ok::<Value, Error>(body)
        })
    }
}

/// A frame as a PNG file (lossless: the server decodes the pixels the sim rendered).
pub(crate) fn png_bytes(frame: &image::RgbImage) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    frame
        .write_to(&mut Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| Error::internal(format!("closed loop: cannot encode the frame: {e}")))?;
    Ok(bytes)
}

impl Planner for ServerPlanner {
    fn name(&self) -> String {
        MODEL_PLANNER.into()
    }

    fn needs_frames(&self) -> bool {
        true
    }

    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan> {
        let png = png_bytes(observed_frame(observation)?)?;
        let ego = serde_json::to_string(&ego_status(observation))
            .map_err(|e| Error::internal(format!("closed loop: ego status: {e}")))?;
        let form = Form::new()
            .part("frame", Part::bytes(png).file_name("frame.png"))
            .text("ego", ego)
            .text("command", observation.command.name());
        let path = format!("/v1/sessions/{}/frames", self.session_id);
        let reply = self.send(
            self.request(reqwest::Method::POST, &path).multipart(form),
            &format!("POST {path}"),
        )?;
        let poses: Vec<Pose> = serde_json::from_value(reply["trajectory"]["poses"].clone())
            .map_err(|e| Error::internal(format!("the server's plan has no poses ({e})")))?;
        plan_of(&poses)
    }
}

impl Drop for ServerPlanner {
    fn drop(&mut self) {
        if self.session_id.is_empty() {
            return;
        }
        let path = format!("/v1/sessions/{}", self.session_id);
        let request = self.request(reqwest::Method::DELETE, &path).send();
        // Best effort: an unclosed session ends at its TTL anyway.
        let _ = self.runtime.block_on(request);
    }
}
