//! The world model as the simulator (`unidwm drive --imagine`): after the warm-up and the first
//! real frame, the model plans on frames it imagines instead of the sim's renders. Each
//! imagined frame is the next frame the model predicts from its window of imagined frames,
//! drawn from the newest one at the pose the car actually reached
//! ([`unidwm_runtime::reproject`]), its predicted depth carrying each pixel.
//!
//! The car still moves in the sim, so the episode is scored as any other. Beside it, the same
//! model plans on the sim's real renders of the same states (a second session, whose plans are
//! not followed): each step records how far the imagined frame is from the real render (PSNR)
//! and how far apart the two plans are, which says when imagination stops being good enough to
//! drive on.
//!
//! The imaginer stands for the simulator, so it reads the ego's actual pose (the loop's
//! privileged `pose`) to know where the car went; the planner it feeds reads only frames, ego
//! status and command, as a car would.

use std::collections::VecDeque;

use image::RgbImage;
use serde::Serialize;

use super::{ego_status, observed_frame, InProcessModel, ModelPlanner, MODEL_PLANNER};
use unidwm_core::domain::{DrivingCommand, EgoInput, EgoStatus, Pose};
use unidwm_core::error::{Error, Result};
use unidwm_eval::closed_loop::{Observation, Plan, Planner};
use unidwm_eval::metrics::psnr;
use unidwm_runtime::pipeline::Pipeline;
use unidwm_runtime::request::{History, Sampling};

/// One imagined step: the imagined frame against the sim's render of the same state, and the
/// plan made on it against the plan made on the render.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ImaginedStep {
    /// Seconds since the start.
    pub t: f64,
    /// PSNR (dB) of the imagined frame against the real render.
    pub psnr_db: f32,
    /// Mean distance (m) between the 8 poses of the two plans.
    pub plan_divergence_m: f64,
}

/// The model planning on imagined frames, with a witness planning on real ones.
pub struct ImaginingPlanner<'a> {
    dreamer: ModelPlanner<'a>,
    witness: ModelPlanner<'a>,
    /// Predicts the imagined frames: its own copy of the model, beside the engine's.
    pipeline: &'a Pipeline,
    /// The frames the dreamer was given (the newest last) and their ego statuses.
    window: VecDeque<(RgbImage, EgoStatus)>,
    /// The ego's pose (episode frame) at the newest frame.
    newest_pose: Option<[f64; 3]>,
    steps: Vec<ImaginedStep>,
    /// Each imagined step's frame beside the sim's render of the same state.
    pairs: Vec<[RgbImage; 2]>,
}

impl<'a> ImaginingPlanner<'a> {
    /// Two sessions of `model` (one on imagined frames, one on real ones) and `pipeline`, a
    /// second load of the same model, to imagine with. The model needs a camera section.
    pub fn new(model: &'a InProcessModel, pipeline: &'a Pipeline) -> Result<Self> {
        if pipeline.config().camera.is_none() {
            return Err(Error::invalid(
                "--imagine: the model has no `camera` section, so its frames cannot be drawn at a pose",
            ));
        }
        Ok(Self {
            dreamer: model.planner()?,
            witness: model.planner()?,
            pipeline,
            window: VecDeque::new(),
            newest_pose: None,
            steps: Vec::new(),
            pairs: Vec::new(),
        })
    }

    /// What each imagined step recorded.
    pub fn steps(&self) -> &[ImaginedStep] {
        &self.steps
    }

    /// Each imagined step's `[imagined, real]` frames, in the order of [`Self::steps`].
    pub fn frames(&self) -> &[[RgbImage; 2]] {
        &self.pairs
    }

    /// The next frame of the window, imagined at `pose` (episode frame): the frame DiT's next
    /// latent, its decoded depth carrying the newest frame's pixels there
    /// ([`Pipeline::reprojection_source`], as a reprojected predict draws its frames).
    fn imagine(&self, pose: [f64; 3], command: DrivingCommand) -> Result<RgbImage> {
        let newest_pose = self
            .newest_pose
            .ok_or_else(|| Error::internal("--imagine: no frame to imagine from"))?;
        let (frames, ego): (Vec<RgbImage>, Vec<EgoStatus>) = self.window.iter().cloned().unzip();
        let history = History::from_images(
            &frames,
            EgoInput::PerFrame(ego),
            command,
            &self.pipeline.limits(),
        )?;
        let encoded = self.pipeline.encode(&history)?;
        let source = self
            .pipeline
            .reprojection_source(&encoded)?
            .ok_or_else(|| Error::internal("--imagine: nothing to draw the next frame from"))?;
        let sampling = Sampling::new(None, 0)?;
        let next = self
            .pipeline
            .rollout(&encoded.latent, &encoded.command, 1, &sampling)?;
        let z = next
            .first()
            .ok_or_else(|| Error::internal("--imagine: the rollout made no frame"))?;
        let (image, geometry) = self.pipeline.decode_generated(z)?;
        let size = encoded.answer_size;
        let drawn = source.draw(
            &geometry.depth_at(size),
            relative_pose(newest_pose, pose),
            image.resampled(size),
        );
        drawn
            .to_image()
            .ok_or_else(|| Error::internal("--imagine: the drawn frame has the wrong size"))
    }

    /// Gives the dreamer `frame` (real or imagined) at `pose` and keeps it in the window.
    fn dream(&mut self, observation: &Observation<'_>, frame: RgbImage) -> Result<Plan> {
        let plan = self.dreamer.plan(&Observation {
            frame: Some(&frame),
            ..*observation
        })?;
        self.window.push_back((frame, ego_status(observation)));
        let keep = self.pipeline.config().history_frames;
        while self.window.len() > keep {
            self.window.pop_front();
        }
        self.newest_pose = Some(observation.pose);
        Ok(plan)
    }
}

/// `to` in the ego frame of `from` (both in the episode frame).
fn relative_pose(from: [f64; 3], to: [f64; 3]) -> Pose {
    let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
    let (s, c) = from[2].sin_cos();
    let dh = to[2] - from[2];
    [
        (c * dx + s * dy) as f32,
        (-s * dx + c * dy) as f32,
        dh.sin().atan2(dh.cos()) as f32,
    ]
}

/// Mean distance between the poses of two plans.
fn divergence(a: &Plan, b: &Plan) -> f64 {
    let sum: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| f64::from((p[0] - q[0]).hypot(p[1] - q[1])))
        .sum();
    sum / a.len() as f64
}

impl Planner for ImaginingPlanner<'_> {
    fn name(&self) -> String {
        format!("{MODEL_PLANNER} (imagining)")
    }

    fn needs_frames(&self) -> bool {
        true
    }

    /// The warm-up and the first frame are real; every later one is imagined.
    fn plan(&mut self, observation: &Observation<'_>) -> Result<Plan> {
        let real = observed_frame(observation)?.clone();
        let witnessed = self.witness.plan(observation)?;
        if observation.warmup || self.newest_pose.is_none() || observation.time_s <= 0.0 {
            return self.dream(observation, real);
        }
        let imagined = self.imagine(observation.pose, observation.command)?;
        let psnr_db = psnr(imagined.as_raw(), real.as_raw());
        let plan = self.dream(observation, imagined.clone())?;
        self.pairs.push([imagined, real]);
        self.steps.push(ImaginedStep {
            t: observation.time_s,
            psnr_db,
            plan_divergence_m: divergence(&plan, &witnessed),
        });
        Ok(plan)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pose_relative_to_another_is_in_its_ego_frame() {
        use std::f64::consts::FRAC_PI_2;
        // From (10, 5) heading +y, 3 m further along +y and turned 0.1 rad left: 3 m ahead.
        let p = relative_pose([10.0, 5.0, FRAC_PI_2], [10.0, 8.0, FRAC_PI_2 + 0.1]);
        assert!((p[0] - 3.0).abs() < 1e-6 && p[1].abs() < 1e-6, "{p:?}");
        assert!((p[2] - 0.1).abs() < 1e-6, "{p:?}");
        // 2 m to its right (-x in the episode frame) is y = -2.
        let q = relative_pose([10.0, 5.0, FRAC_PI_2], [12.0, 5.0, FRAC_PI_2]);
        assert!(q[0].abs() < 1e-6 && (q[1] + 2.0).abs() < 1e-6, "{q:?}");
    }

    #[test]
    fn plans_diverge_by_their_mean_pose_distance() {
        let a = [[1.0, 0.0, 0.0]; 8];
        let mut b = a;
        b[7] = [1.0, 8.0, 0.5];
        assert_eq!(divergence(&a, &a), 0.0);
        assert!((divergence(&a, &b) - 1.0).abs() < 1e-12);
    }
}
