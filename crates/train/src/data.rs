//! Training batches rendered on the fly from the synthetic world ([`unidwm_sim::sample`]):
//! every seed is a new sequence, so the data never repeats.

use candle_core::{Device, Tensor};
use image::RgbImage;
use rayon::prelude::*;

use unidwm_core::domain::{compose_poses, invert_pose, Pose, EGO_STATUS_DIM};
use unidwm_core::error::{Error, Result};
use unidwm_models::image_input::{images_to_tensor, PixelNorm};
use unidwm_sim::{sample, Sample};

/// A batch on the device.
pub struct Batch {
    /// `[B, n + 1, 3, H, W]` in [-1, 1]: history frames, then the next frame.
    pub rgb: Tensor,
    /// `[B, n, H, W]`.
    pub depth: Tensor,
    /// `[B, n, H, W]`, 1 where depth is supervised.
    pub valid: Tensor,
    /// `[B, n, H, W, 3]`.
    pub points: Tensor,
    /// `[B, n + 1, 8]`.
    pub ego: Tensor,
    /// `[B, 4]`.
    pub command: Tensor,
    /// `[B, n, 3]`: the history frames' ego poses in the last history frame's ego frame.
    pub history_poses: Tensor,
    /// `[B, n, 3]`: the ego poses of history frames 1..n and the next frame, in the next
    /// frame's ego frame: the window `predict` decodes a generated frame's pose in.
    pub next_window_poses: Tensor,
    /// `[B, 8, 3]`.
    pub future: Tensor,
}

/// Renders `seeds` in parallel and stacks them.
pub fn batch(seeds: &[u64], height: usize, width: usize, device: &Device) -> Result<Batch> {
    let samples: Vec<Sample> = seeds
        .par_iter()
        .map(|&s| sample(s, height, width))
        .collect::<Result<_>>()?;
    stack(&samples, height, width, device)
}

fn stack(samples: &[Sample], height: usize, width: usize, device: &Device) -> Result<Batch> {
    let b = samples.len();
    let first = samples
        .first()
        .ok_or_else(|| Error::invalid("a batch needs at least one sequence"))?;
    let frames = first.images.len();
    let n = frames - 1;
    let images: Vec<RgbImage> = samples.iter().flat_map(|s| s.images.clone()).collect();
    let rgb = images_to_tensor(&images, height, width, PixelNorm::SignedUnit, device)?
        .reshape((b, frames, 3, height, width))?;
    let cat = |f: &dyn Fn(&Sample) -> &Vec<f32>| -> Vec<f32> {
        samples.iter().flat_map(|s| f(s).iter().copied()).collect()
    };
    let depth_host = cat(&|s| &s.depth);
    let valid_host: Vec<f32> = depth_host
        .iter()
        .map(|d| f32::from(u8::from(*d > 0.0)))
        .collect();
    let commands: Vec<f32> = samples.iter().flat_map(|s| s.command.one_hot()).collect();
    let next_window: Vec<f32> = samples.iter().flat_map(next_window_poses).collect();
    Ok(Batch {
        rgb,
        depth: Tensor::from_vec(depth_host, (b, n, height, width), device)?,
        valid: Tensor::from_vec(valid_host, (b, n, height, width), device)?,
        points: Tensor::from_vec(cat(&|s| &s.points), (b, n, height, width, 3), device)?,
        ego: Tensor::from_vec(cat(&|s| &s.ego), (b, frames, EGO_STATUS_DIM), device)?,
        command: Tensor::from_vec(commands, (b, 4), device)?,
        history_poses: Tensor::from_vec(cat(&|s| &s.history_poses), (b, n, 3), device)?,
        next_window_poses: Tensor::from_vec(next_window, (b, n, 3), device)?,
        future: Tensor::from_vec(cat(&|s| &s.future), (b, 8, 3), device)?,
    })
}

/// The poses of history frames 1..n and the next frame (the first future pose) in the next
/// frame's ego frame, flattened: `inverse(next) o pose` for each.
fn next_window_poses(s: &Sample) -> Vec<f32> {
    let pose = |p: &[f32]| -> Pose { [p[0], p[1], p[2]] };
    let to_next = invert_pose(pose(&s.future[..3]));
    s.history_poses
        .chunks_exact(3)
        .skip(1)
        .map(pose)
        .chain([pose(&s.future[..3])])
        .flat_map(|p| compose_poses(to_next, p))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_next_window_is_the_history_shifted_by_one_frame_in_the_next_frames_ego_frame() {
        let s = sample(1_000_007, 32, 56).unwrap();
        let shifted: Vec<Pose> = next_window_poses(&s)
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect();
        let history: Vec<&[f32]> = s.history_poses.chunks_exact(3).collect();
        assert_eq!(shifted.len(), history.len());
        // The window's last frame is its own origin.
        assert!(shifted.last().unwrap().iter().all(|v| v.abs() < 1e-5));
        // Mapped back into the current frame, frame k of the window is history frame k + 1.
        let next = [s.future[0], s.future[1], s.future[2]];
        for (k, p) in shifted[..shifted.len() - 1].iter().enumerate() {
            let back = compose_poses(next, *p);
            for (a, b) in back.iter().zip(history[k + 1]) {
                assert!(
                    (a - b).abs() < 1e-4,
                    "frame {k}: {back:?} vs {:?}",
                    history[k + 1]
                );
            }
        }
        // The car moves: the current frame sits behind the next one.
        assert!(shifted[shifted.len() - 2][0] < -0.5, "{shifted:?}");
    }
}
