//! One sequence as the trainer and the evaluator read it: RGB through the serving path and
//! exact geometry.
//!
//! RGB goes through the serving path: the world is rendered at twice the model's input size
//! (the `unidwm sim` default) and resized by the same antialiased resize the server applies, so
//! the model trains and is evaluated on exactly what it is served. Geometry is rendered at the
//! input size, where each pixel's depth is the exact hit of its centre ray.

use image::RgbImage;

use super::generate::generate;
use super::options::SimOptions;
use super::sequence::{Sequence, FPS_HZ, HISTORY_FRAMES};
use super::world::World;
use unidwm_core::domain::{DrivingCommand, EGO_STATUS_DIM};
use unidwm_core::error::Result;

/// Depth beyond this is not supervised (as in the evaluation).
pub const MAX_DEPTH_M: f32 = 80.0;

/// One training sequence as host arrays.
pub struct Sample {
    /// The history frames then the next frame, as images at twice the input size.
    pub images: Vec<RgbImage>,
    /// The sequence rendered at the input size (exact geometry, poses, ego status).
    pub sequence: Sequence,
    /// `[n, H, W]` metres (0 where invalid).
    pub depth: Vec<f32>,
    /// `[n, H, W, 3]` in the last history frame's camera frame.
    pub points: Vec<f32>,
    /// `[n + 1, 8]`: velocity, acceleration, command one-hot; the next frame's status is
    /// estimated from the future poses.
    pub ego: Vec<f32>,
    pub command: DrivingCommand,
    /// `[n, 3]` in the last history ego frame.
    pub history_poses: Vec<f32>,
    /// `[8, 3]`.
    pub future: Vec<f32>,
}

fn ego_row(velocity: [f32; 2], acceleration: [f32; 2], command: DrivingCommand) -> Vec<f32> {
    let mut row = vec![velocity[0], velocity[1], acceleration[0], acceleration[1]];
    row.extend_from_slice(&command.one_hot());
    row
}

/// The ego status at the first future pose (+0.5 s), from finite differences of the poses.
fn next_ego_status(future: &[[f32; 3]; 8], dt: f32) -> ([f32; 2], [f32; 2]) {
    let dist = |a: [f32; 3], b: [f32; 3]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    let origin = [0.0; 3];
    let v_before = dist(future[0], origin) / dt;
    let v_after = dist(future[1], future[0]) / dt;
    let speed = 0.5 * (v_before + v_after);
    let yaw_rate = (future[1][2] - origin[2]) / (2.0 * dt);
    ([speed, 0.0], [(v_after - v_before) / dt, speed * yaw_rate])
}

/// `cam_to_ref` rows `[R | t]` as (R, t).
fn pose(m: &[f32; 12]) -> ([[f32; 3]; 3], [f32; 3]) {
    let r = [[m[0], m[1], m[2]], [m[4], m[5], m[6]], [m[8], m[9], m[10]]];
    (r, [m[3], m[7], m[11]])
}

/// The camera frames `frames` of `seed` as [`Sample::images`] are: at twice the input size
/// (as `unidwm sim` output is served), without depth. Frames past the next one (up to
/// [`crate::world::LAST_FRAME`]) are the truth of a rollout.
pub fn pictures(
    seed: u64,
    height: usize,
    width: usize,
    frames: impl IntoIterator<Item = usize>,
) -> Result<Vec<RgbImage>> {
    let world = World::new(seed, None)?;
    let opts = SimOptions {
        height: 2 * height,
        width: 2 * width,
        supersample: 2,
        ..SimOptions::default()
    };
    frames
        .into_iter()
        .map(|f| world.render_rgb(f, &opts))
        .collect()
}

/// Renders the sequence of `seed` for a model reading `height` x `width` frames.
pub fn sample(seed: u64, height: usize, width: usize) -> Result<Sample> {
    let geometry = generate(
        seed,
        &SimOptions {
            height,
            width,
            supersample: 1,
            ..SimOptions::default()
        },
    )?;
    let images = pictures(seed, height, width, 0..=HISTORY_FRAMES)?;
    let n = geometry.history.len();
    let (r_last, t_last) = pose(&geometry.history[n - 1].cam_to_ref);
    let mut depth = Vec::with_capacity(n * height * width);
    let mut points = Vec::with_capacity(3 * n * height * width);
    for frame in &geometry.history {
        let (r, t) = pose(&frame.cam_to_ref);
        for (d, p) in frame.depth.iter().zip(frame.points.chunks_exact(3)) {
            let valid = *d > 0.0 && *d <= MAX_DEPTH_M;
            depth.push(if valid { *d } else { 0.0 });
            // Camera i -> reference (last ego frame) -> last camera.
            let world: [f32; 3] =
                std::array::from_fn(|k| r[k][0] * p[0] + r[k][1] * p[1] + r[k][2] * p[2] + t[k]);
            let rel = [
                world[0] - t_last[0],
                world[1] - t_last[1],
                world[2] - t_last[2],
            ];
            // R_last^T rel: column k of R_last dotted with rel.
            points.extend((0..3).map(|k| {
                let v = r_last[0][k] * rel[0] + r_last[1][k] * rel[1] + r_last[2][k] * rel[2];
                if valid {
                    v
                } else {
                    0.0
                }
            }));
        }
    }
    let command = geometry.command;
    let history_poses = geometry.history_poses.iter().flatten().copied().collect();
    let future = geometry.future_poses.iter().flatten().copied().collect();
    let mut ego = Vec::with_capacity((n + 1) * EGO_STATUS_DIM);
    for s in &geometry.ego {
        ego.extend(ego_row(s.velocity, s.acceleration, command));
    }
    let (v, a) = next_ego_status(&geometry.future_poses, 1.0 / FPS_HZ);
    ego.extend(ego_row(v, a, command));
    Ok(Sample {
        images,
        depth,
        points,
        ego,
        command,
        history_poses,
        future,
        sequence: geometry,
    })
}
