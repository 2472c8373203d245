//! `GET /v1/drive?seed=S&steps=N`: the server drives one closed-loop episode of the sim with
//! its own model and streams it as Server-Sent Events, for the UI's Drive page and anyone who
//! wants to watch. The model plans through a session of the server's own store and engine, as
//! a car's pushes would (so it batches with other traffic and shows in the session metrics).
//!
//! Events, in order: one `step` per plan (the time, pose, speed, command, plan, the scores of
//! the drive so far and the frame of the episode's animation as a base64 PNG: the camera with
//! the plan beside a bird's-eye view), then one `end` (how it ended, the episode's scores and
//! the wall time), or one `error` if the drive failed after the stream began.

use std::collections::HashMap;
use std::convert::Infallible;
use std::time::Instant;

use axum::extract::{Query, State};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use base64::Engine as _;
use futures_util::stream;
use serde_json::{json, Value};
use tokio::sync::mpsc;

use super::error::ApiError;
use super::{wire, AppState};
use crate::drive::{ModelPlanner, Waiter};
use unidwm_core::error::Result;
use unidwm_eval::closed_loop::{animation_frame, EpisodeOptions, EpisodeRun};
use unidwm_runtime::export::png_bytes;
use unidwm_runtime::request::quote;
use unidwm_sim::Episode;

/// Episodes driven at once: each holds a blocking thread and a session for its 20 s.
pub const MAX_DRIVES: usize = 2;

/// How long a client may leave an event unread before its drive is ended (one that stops
/// reading would otherwise hold one of the [`MAX_DRIVES`] for as long as it stays connected).
const SEND_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(30);

/// The checked query: the episode's seed and its plans.
fn drive_query(query: &HashMap<String, String>) -> Result<(u64, usize), ApiError> {
    if let Some(other) = query
        .keys()
        .find(|k| !["seed", "steps"].contains(&k.as_str()))
    {
        return Err(ApiError::bad_request(
            other,
            format!("{}: /v1/drive takes `seed` and `steps`", quote(other)),
        ));
    }
    let number = |name: &str| -> Result<Option<u64>, ApiError> {
        query
            .get(name)
            .map(|v| {
                v.trim().parse::<u64>().map_err(|_| {
                    ApiError::bad_request(
                        name,
                        format!("{name}: {} is not a non-negative integer", quote(v)),
                    )
                })
            })
            .transpose()
    };
    let seed = number("seed")?
        .ok_or_else(|| ApiError::bad_request("seed", "seed: the episode's seed is required"))?;
    let most = EpisodeOptions::default().steps;
    let steps = number("steps")?.unwrap_or(most as u64);
    if steps == 0 || steps > most as u64 {
        return Err(ApiError::bad_request(
            "steps",
            format!("steps: {steps} plans; an episode is 1 to {most} plans of 0.5 s"),
        ));
    }
    Ok((seed, steps as usize))
}

#[utoipa::path(
    get, path = "/v1/drive", tag = "drive",
    params(
        ("seed" = u64, Query, description = "The episode's seed"),
        ("steps" = Option<u64>, Query, description = "Plans of 0.5 s to drive (1 to the episode's 40, all by default)")
    ),
    responses(
        (status = 200, content_type = "text/event-stream", body = String,
         description = "Server-Sent Events: one `step` per plan (time, pose, speed, command, plan, the scores so far, the frame as a base64 PNG), then `end` (how it ended, the scores, the wall time) or `error`"),
        wire::TaskErrors
    )
)]
pub async fn drive(
    State(state): State<AppState>,
    Query(query): Query<HashMap<String, String>>,
) -> Result<Response, ApiError> {
    let (seed, steps) = drive_query(&query)?;
    state.engine()?;
    let permit = state.drives.clone().try_acquire_owned().map_err(|_| {
        ApiError::new(
            super::error::ErrorKind::QueueFull,
            None,
            format!("{MAX_DRIVES} episodes are being driven already; try again when one ends"),
        )
    })?;
    let (events, receiver) = mpsc::channel::<Event>(2);
    let handle = tokio::runtime::Handle::current();
    tokio::task::spawn_blocking(move || {
        let _permit = permit;
        let sink = EventSink { events, handle };
        if let Err(e) = drive_episode(&state, seed, steps, &sink) {
            sink.send("error", &ApiError::from_library(e).body());
        }
    });
    let stream = stream::unfold(receiver, |mut r| async {
        r.recv().await.map(|e| (Ok::<_, Infallible>(e), r))
    });
    Ok(Sse::new(stream)
        .keep_alive(KeepAlive::default())
        .into_response())
}

/// Drives the episode on this (blocking) thread, sending each step; stops early when the
/// client has gone.
fn drive_episode(state: &AppState, seed: u64, steps: usize, sink: &EventSink) -> Result<()> {
    let started = Instant::now();
    let episode = Episode::new(seed, None)?;
    let engine = state
        .engine()
        .map_err(|e| unidwm_core::error::Error::internal(e.message))?;
    let waiter = Waiter::Handle(sink.handle.clone());
    let mut planner = ModelPlanner::on_sessions(engine, &state.sessions, waiter)?;
    let opts = EpisodeOptions {
        steps,
        ..EpisodeOptions::default()
    };
    let mut run = EpisodeRun::start(&episode, &mut planner, &opts)?;
    loop {
        let going = run.step(&mut planner)?;
        let record = run.record(&planner)?;
        let k = record.steps.len() - 1;
        let frame = png_bytes(&animation_frame(&episode, &record, k)?)?;
        let step = &record.steps[k];
        let data = json!({
            "seed": seed,
            "step": k,
            "steps": steps,
            "t": step.t,
            "pose": step.pose,
            "speed": step.speed,
            "command": step.command,
            "speed_limit": step.speed_limit,
            "progress_m": step.progress_m,
            "plan": step.plan,
            "scores": record.scores,
            "frame_png_b64": base64::engine::general_purpose::STANDARD.encode(frame),
        });
        if !sink.send("step", &data) {
            return Ok(());
        }
        if !going {
            let end = json!({
                "seed": seed,
                "end": record.end,
                "duration_s": record.duration_s,
                "scores": record.scores,
                "wall_s": started.elapsed().as_secs_f64(),
            });
            sink.send("end", &end);
            return Ok(());
        }
    }
}

/// Where a drive's events go: the response stream, from the drive's blocking thread.
struct EventSink {
    events: mpsc::Sender<Event>,
    handle: tokio::runtime::Handle,
}

impl EventSink {
    /// Sends one event; false once the client has gone or left events unread too long.
    fn send(&self, name: &str, data: &Value) -> bool {
        let event = Event::default().event(name).data(data.to_string());
        self.handle
            .block_on(self.events.send_timeout(event, SEND_TIMEOUT))
            .is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn query(pairs: &[(&str, &str)]) -> HashMap<String, String> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    #[test]
    fn the_query_names_what_is_wrong() {
        assert_eq!(drive_query(&query(&[("seed", "7")])).unwrap(), (7, 40));
        assert_eq!(
            drive_query(&query(&[("seed", "7"), ("steps", "3")])).unwrap(),
            (7, 3)
        );
        for (pairs, field, needle) in [
            (&[][..], "seed", "required"),
            (&[("seed", "-1")][..], "seed", "not a non-negative integer"),
            (&[("seed", "1"), ("steps", "41")][..], "steps", "1 to 40"),
            (&[("seed", "1"), ("steps", "0")][..], "steps", "1 to 40"),
            (
                &[("seed", "1"), ("speed", "3")][..],
                "speed",
                "takes `seed`",
            ),
        ] {
            let e = drive_query(&query(pairs)).unwrap_err();
            assert_eq!(e.field.as_deref(), Some(field), "{}", e.message);
            assert!(e.message.contains(needle), "{}", e.message);
        }
    }
}
