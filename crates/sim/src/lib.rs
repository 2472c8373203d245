//! A procedural synthetic driving world, deterministic from a seed: a road network along the
//! ego's route (straights, curves, 4-way junctions) with kerbs, sidewalks, buildings, street
//! furniture and other vehicles; the ego driven by a kinematic bicycle model; a front pinhole
//! camera rendered by exact ray casting (RGB, z-depth, camera-frame point map).
//!
//! Frames are at 2 Hz: four history frames at t = -1.5 .. 0 s, the next frame at +0.5 s and
//! eight future ego poses at +0.5 .. +4 s, all in the last history frame's ego frame (x
//! forward, y left, z up, origin at the rear axle on the ground).
//!
//! - `random`: the seeded random numbers everything is drawn from.
//! - `camera`: the front camera and its mount.
//! - `options`: what to render.
//! - `sequence`: a sequence's timing, frames, ego states and poses.
//! - `scenario`: what a sequence shows.
//! - `road`: path and road pieces, ground classification.
//! - `ego`: scenario sampling and the ego's drive.
//! - `world`: the static decor (buildings, poles, trees, parked cars), colours, per-frame scenes.
//! - `render`: ray casting and frame rendering.
//! - `generate`: a seed's sequence, with its frames or without them.
//! - `sample`: a sequence as training and evaluation read it.
//! - `truth`: what a plan is scored against (surfaces, lanes, objects over time, the reference).
//! - `vehicle`: the sim car's limits and its kinematic bicycle step.
//! - `tracker`: following a plan of poses with the car (pure pursuit and a speed loop).
//! - `episode`: a closed-loop episode's world (20 s of route, scripted vehicles, the expert)
//!   and the camera rendered from any ego pose at any time.

mod camera;
mod ego;
mod episode;
mod expert;
mod generate;
mod options;
mod random;
mod render;
mod road;
mod route;
mod sample;
mod scenario;
mod sequence;
mod tracker;
mod truth;
mod vehicle;
mod world;

pub use camera::{
    front_camera, mount_transform, CAMERA_FORWARD, CAMERA_HEIGHT, FRONT_CAMERA, HFOV_DEG,
    SIM_PLAN_GUARD,
};
pub use episode::{Episode, EPISODE_MARGIN_SECONDS, EPISODE_SECONDS};
pub use generate::{generate, generate_motion, generate_motion_with};
pub use options::SimOptions;
pub use render::{Hit, HitKind, ObjectKind, Scene, SceneBox, Sphere, MAX_DISTANCE};
pub use road::{Surface, RAISE};
pub use sample::{pictures, sample, Sample, MAX_DEPTH_M};
pub use scenario::{LeadMode, Scenario};
pub use sequence::{EgoState, Frame, Motion, Sequence, DT, FPS_HZ, FUTURE_POSES, HISTORY_FRAMES};
pub use tracker::{track, PlanTracker};
pub use truth::{Track, Truth};
pub use vehicle::{CarLimits, CarState, SIM_CAR};
pub use vehicle::{
    EGO_FRONT, EGO_REAR, MAX_STEER, VEHICLE_HALF_LEN, VEHICLE_HALF_WIDTH, WHEELBASE,
};
pub use world::{World, LAST_FRAME};

pub use unidwm_core::camera::{transform_point, Camera};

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

/// The seeds closed-loop work is developed and tuned on (the tracker, the reference planner,
/// the scores' tests); disjoint from every range above.
pub const CLOSED_LOOP_DEV_SEEDS: std::ops::Range<u64> = 12_000_000..12_001_000;
/// The seeds of closed-loop figures, evaluated once at the end; none looked at so far.
pub const CLOSED_LOOP_TEST_SEEDS: std::ops::Range<u64> = 13_000_000..13_001_000;
