//! A procedural synthetic driving world, deterministic from a seed: a road network along the
//! ego's route (straights, curves, 4-way junctions) with kerbs, sidewalks, buildings, street
//! furniture and other vehicles; the ego driven by a kinematic bicycle model; a front pinhole
//! camera rendered by exact ray casting (RGB, z-depth, camera-frame point map).
//!
//! Frames are at 2 Hz: four history frames at t = -1.5 .. 0 s, the next frame at +0.5 s and
//! eight future ego poses at +0.5 .. +4 s, all in the last history frame's ego frame (x
//! forward, y left, z up, origin at the rear axle on the ground).
//!
//! - `road`: path and road pieces, ground classification.
//! - `ego`: scenario sampling and the ego's drive.
//! - `world`: the static decor (buildings, poles, trees, parked cars), colours, per-frame scenes.
//! - `render`: ray casting and frame rendering.
//! - `sample`: a sequence as training and evaluation read it.
//! - `truth`: what a plan is scored against (surfaces, lanes, objects over time, the reference).

mod ego;
mod render;
mod road;
mod sample;
mod truth;
mod world;

pub use ego::{
    LeadMode, Scenario, DT, EGO_FRONT, EGO_REAR, MAX_STEER, VEHICLE_HALF_LEN, VEHICLE_HALF_WIDTH,
    WHEELBASE,
};
pub use render::{Hit, HitKind, ObjectKind, Scene, SceneBox, Sphere, MAX_DISTANCE};
pub use road::{Surface, RAISE};
pub use sample::{sample, Sample, MAX_DEPTH_M};
pub use truth::{Track, Truth};
pub use world::World;

use unidwm_core::camera::CameraConfig;
pub use unidwm_core::camera::{transform_point, Camera};
use unidwm_core::domain::DrivingCommand;
use unidwm_core::error::{Error, Result};

/// The seeds training draws from; evaluation uses seeds outside this range. The three-way
/// split (docs/training.md): train on these, make every choice on [`VALIDATION_SEEDS`], and
/// evaluate on [`TEST_SEEDS`] once, at the end.
pub const TRAIN_SEEDS: std::ops::Range<u64> = 0..1_000_000;
/// The seeds every choice (recipe, steps, temperatures) is measured on.
pub const VALIDATION_SEEDS: std::ops::Range<u64> = 2_000_000..2_001_000;
/// The seeds of the final figures, evaluated once after the last choice; none of them had been
/// looked at when it was defined. (The earlier test ranges, 1_000_000..1_000_100,
/// 3_000_000..3_000_200, 4_000_000..4_000_200, 5_000_000..5_000_200, 6_000_000..6_000_200,
/// 7_000_000..7_000_200, 8_000_000..8_000_200, 9_000_000..9_000_200, 9_100_000..9_100_200 and
/// 9_200_000..9_200_200, have been looked at, each for one shipped default.)
pub const TEST_SEEDS: std::ops::Range<u64> = 9_300_000..9_301_000;

/// History and next frames are at 2 Hz.
pub const FPS_HZ: f32 = 2.0;
pub const HISTORY_FRAMES: usize = 4;
/// Future poses at 0.5 s intervals (4 s horizon).
pub const FUTURE_POSES: usize = 8;
/// Camera mount on the ego: height above the ground and forward offset from the rear axle.
pub const CAMERA_HEIGHT: f32 = 1.5;
pub const CAMERA_FORWARD: f32 = 1.5;
/// Horizontal field of view of the front camera (NAVSIM's f = 1545 px at 1920 wide).
pub const HFOV_DEG: f32 = 64.0;

/// The sim's front camera (NAVSIM's f = 1545 px at 1920 wide), as a model's `camera` section.
pub const FRONT_CAMERA: CameraConfig = CameraConfig {
    hfov_deg: HFOV_DEG,
    height_m: CAMERA_HEIGHT,
    forward_m: CAMERA_FORWARD,
};

/// The front camera's intrinsics at some image size.
pub fn front_camera(height: usize, width: usize) -> Camera {
    FRONT_CAMERA.intrinsics(height, width)
}

/// The camera-to-ego transform (row-major 3x4 [R | t]) of the front camera mount.
pub fn mount_transform() -> [f32; 12] {
    FRONT_CAMERA.mount_transform()
}

/// One rendered camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub height: usize,
    pub width: usize,
    /// H*W*3, row-major.
    pub rgb: Vec<u8>,
    /// H*W z-depth in metres, 0 = sky / invalid.
    pub depth: Vec<f32>,
    /// H*W*3 camera-frame points (x right, y down, z forward) = depth * ray; 0 for sky.
    pub points: Vec<f32>,
    /// Camera pose in the reference frame (the last history frame's ego frame: x forward, y
    /// left, z up, origin at the rear axle on the ground): row-major 3x4 [R | t] mapping
    /// camera-frame (OpenCV) points to reference-frame points.
    pub cam_to_ref: [f32; 12],
}

impl Frame {
    pub fn to_image(&self) -> image::RgbImage {
        image::RgbImage::from_raw(self.width as u32, self.height as u32, self.rgb.clone())
            .expect("rgb holds height * width * 3 bytes")
    }
}

/// Ego status at a frame, in that frame's ego coordinates (x forward, y left).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoState {
    /// m/s (the rear axle does not slip: [v, 0]).
    pub velocity: [f32; 2],
    /// m/s^2 of the rear-axle point: [dv/dt, v * yaw_rate].
    pub acceleration: [f32; 2],
}

/// The ego data of a sequence without images (cheap: no decor, no rendering).
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    pub seed: u64,
    pub scenario: Scenario,
    /// At the last history frame.
    pub command: DrivingCommand,
    /// One per history frame, oldest first.
    pub ego: Vec<EgoState>,
    /// Ego poses (x, y, heading) of the history frames in the last history ego frame (the last
    /// one is [0, 0, 0]).
    pub history_poses: Vec<[f32; 3]>,
    /// Ego poses at +0.5 .. +4.0 s in the last history ego frame.
    pub future_poses: [[f32; 3]; FUTURE_POSES],
    /// The ego's speed at the next frame (+0.5 s), m/s.
    pub next_speed: f32,
}

/// A full training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    pub seed: u64,
    /// At the last history frame.
    pub command: DrivingCommand,
    /// 4 frames, oldest first, at t = -1.5, -1.0, -0.5, 0 s.
    pub history: Vec<Frame>,
    /// One per history frame.
    pub ego: Vec<EgoState>,
    /// Ego poses (x, y, heading) of the history frames in the last history ego frame.
    pub history_poses: Vec<[f32; 3]>,
    /// t = +0.5 s.
    pub next: Frame,
    /// Ego poses at +0.5 .. +4.0 s in the last history ego frame (x fwd, y left, heading rad).
    pub future_poses: [[f32; 3]; FUTURE_POSES],
}

/// What to render.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOptions {
    pub height: usize,
    pub width: usize,
    /// RGB anti-aliasing: the mean of supersample x supersample sub-pixel samples.
    pub supersample: usize,
    /// Forces an intersection scenario with this turn (left, straight or right).
    pub command: Option<DrivingCommand>,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            height: 64,
            width: 112,
            supersample: 2,
            command: None,
        }
    }
}

impl SimOptions {
    pub fn validate(&self) -> Result<()> {
        if self.height == 0 || self.width == 0 {
            return Err(Error::invalid(format!(
                "sim: image size {}x{} must be positive",
                self.height, self.width
            )));
        }
        if self.height > 4096 || self.width > 4096 {
            return Err(Error::invalid(format!(
                "sim: image size {}x{} is larger than 4096x4096",
                self.height, self.width
            )));
        }
        if !(1..=8).contains(&self.supersample) {
            return Err(Error::invalid(format!(
                "sim: supersample {} must be 1 to 8",
                self.supersample
            )));
        }
        check_command(self.command)
    }
}

pub(crate) fn check_command(command: Option<DrivingCommand>) -> Result<()> {
    if command == Some(DrivingCommand::Unknown) {
        return Err(Error::invalid(
            "sim: a forced command must be left, straight or right",
        ));
    }
    Ok(())
}

/// The full sample of a seed: 4 history frames, the next frame, ego states and poses.
pub fn generate(seed: u64, opts: &SimOptions) -> Result<Sequence> {
    opts.validate()?;
    let world = World::new(seed, opts.command)?;
    let motion = world.motion();
    let history = (0..HISTORY_FRAMES)
        .map(|f| world.render(f, opts))
        .collect::<Result<Vec<_>>>()?;
    let next = world.render(HISTORY_FRAMES, opts)?;
    Ok(Sequence {
        seed,
        command: motion.command,
        history,
        ego: motion.ego,
        history_poses: motion.history_poses,
        next,
        future_poses: motion.future_poses,
    })
}

/// The ego data of a seed without rendering (what [`generate`] returns, less the frames).
pub fn generate_motion(seed: u64) -> Motion {
    ego::drive(seed, None).motion(seed)
}

/// [`generate_motion`] with a forced intersection turn (`Unknown` is an error).
pub fn generate_motion_with(seed: u64, command: Option<DrivingCommand>) -> Result<Motion> {
    check_command(command)?;
    Ok(ego::drive(seed, command).motion(seed))
}

/// Seeded uniform numbers for the generators (one named stream each).
pub(crate) struct Rand(unidwm_core::rng::Rng);

impl Rand {
    pub fn new(seed: u64, name: &str) -> Self {
        Self(unidwm_core::rng::Rng::for_name(seed, name))
    }

    /// Uniform in [0, 1).
    pub fn f(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.f()
    }

    pub fn chance(&mut self, p: f64) -> bool {
        self.f() < p
    }

    pub fn below(&mut self, n: usize) -> usize {
        ((self.f() * n as f64) as usize).min(n - 1)
    }
}
