//! What the pipeline answers: trajectories, geometry, images and predicted frames, as plain
//! data. The modules that resample or draw these ([`crate::resample`], [`crate::reproject`])
//! and the pipeline that makes them all read this one, below them.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use unidwm_core::domain::Pose;
use unidwm_core::plan_guard::GuardOutcome;

/// `poses[i]` = `(x forward, y left, heading rad)` at `(i + 1) * interval_s` seconds, in the
/// current ego frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub poses: Vec<Pose>,
    pub interval_s: f32,
    /// With the model's plan guard: the obstacle it found on the path, and whether it slowed
    /// the plan for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guard: Option<GuardOutcome>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanResponse {
    pub trajectory: Trajectory,
}

/// Geometry of one frame at the model's input resolution, row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameGeometry {
    pub height: usize,
    pub width: usize,
    /// `[H * W]`, metres.
    pub depth: Vec<f32>,
    pub depth_conf: Vec<f32>,
    /// `[H * W * 3]`, in the current (last history) frame's camera frame (OpenCV axes).
    pub points: Vec<f32>,
    pub points_conf: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReconstructResponse {
    pub frames: Vec<FrameGeometry>,
    /// `(x, y, heading)` per input frame, in the current ego frame.
    pub ego_poses: Vec<Pose>,
}

/// An RGB image, row-major `[H * W * 3]` bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RgbFrame {
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

impl RgbFrame {
    pub fn of(image: &RgbImage) -> Self {
        Self {
            height: image.height() as usize,
            width: image.width() as usize,
            data: image.as_raw().clone(),
        }
    }

    /// A black frame of `(height, width)`.
    pub fn black((height, width): (usize, usize)) -> Self {
        Self {
            height,
            width,
            data: vec![0; height * width * 3],
        }
    }

    pub fn to_image(&self) -> Option<RgbImage> {
        RgbImage::from_raw(self.width as u32, self.height as u32, self.data.clone())
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictedFrame {
    /// `[tokens, channels]`, the generated latent z (ego token last).
    pub latent_shape: [usize; 2],
    pub latent: Vec<f32>,
    pub image: RgbFrame,
    pub geometry: FrameGeometry,
    /// The ego pose the frame shows, in the current ego frame: the plan's pose for its time
    /// when the frame is reprojected, the generated frame's decoded pose when it is decoded.
    pub ego_pose: Pose,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictResponse {
    pub frames: Vec<PredictedFrame>,
    pub trajectory: Trajectory,
}
