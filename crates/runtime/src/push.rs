//! One frame of a streaming session as the engine runs it: the new frame, the window of frames
//! the session already holds, and what the answer includes.

use candle_core::Tensor;

use crate::pipeline::{FrameGeometry, Pipeline, PlanResponse};
pub use crate::request::Include;
use crate::request::{History, Sampling};
use unidwm_core::domain::{EgoStatus, ORIGIN};

/// One frame of a session's window: what the dynamic encoder needs of it.
#[derive(Clone, Debug)]
pub struct WindowFrame {
    /// Static tokens `[1, 1, l, c]`.
    pub tokens: Tensor,
    pub ego: EgoStatus,
}

/// The engine's work for one push: the new frame (a one-frame history with its ego status and
/// the current command) and the frames already in the window, oldest first.
pub struct PushRequest {
    pub frame: History,
    pub window: Vec<WindowFrame>,
    pub sampling: Sampling,
    pub include: Include,
}

pub struct PushReply {
    /// The new frame, as the window keeps it.
    pub frame: WindowFrame,
    pub plan: PlanResponse,
    /// The newest frame's geometry, when asked for.
    pub geometry: Option<FrameGeometry>,
}

impl PushRequest {
    /// Runs on the engine thread; `tokens` are the new frame's static tokens when the engine
    /// batched them with other requests.
    pub fn run(
        &self,
        pipeline: &Pipeline,
        tokens: Option<&Tensor>,
    ) -> unidwm_core::Result<PushReply> {
        let new_tokens = match tokens {
            Some(t) => t.clone(),
            None => pipeline.static_tokens(self.frame.frames())?,
        };
        let mut all: Vec<&Tensor> = self.window.iter().map(|f| &f.tokens).collect();
        all.push(&new_tokens);
        let window_tokens = Tensor::cat(&all, 1)?;
        let new_ego = self.frame.ego()[0];
        let mut ego: Vec<EgoStatus> = self.window.iter().map(|f| f.ego).collect();
        ego.push(new_ego);
        let enc = pipeline.encode_window(&window_tokens, &ego, self.frame.command())?;
        let plan = pipeline.plan_encoded(&enc, &self.sampling)?;
        let geometry = match self.include {
            Include::Nothing => None,
            Include::Depth | Include::Points => {
                let n = enc.latent.dim(1)?;
                pipeline
                    .geometry(&enc.latent.narrow(1, n - 1, 1)?, &[ORIGIN])?
                    .into_iter()
                    .next()
            }
        };
        Ok(PushReply {
            frame: WindowFrame {
                tokens: new_tokens,
                ego: new_ego,
            },
            plan,
            geometry,
        })
    }
}
