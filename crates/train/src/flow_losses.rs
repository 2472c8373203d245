//! The DiTs' rectified-flow losses (Eq. 9) on a fixed z: the frame DiT's next frame and the
//! trajectory DiT's future poses, each from noise at drawn diffusion times.

use std::path::Path;

use candle_core::{Device, Tensor};

use unidwm_core::error::{Error, Result};
use unidwm_core::rng::Rng;
use unidwm_models::frame_dit::{FrameContext, FrameDit};
use unidwm_models::trajectory_dit::TrajectoryDit;
use unidwm_models::world_model::Component;

use crate::losses;
use crate::params::{load_tensors, save_tensors};
use crate::trainer::Trainer;

/// The rectified-flow pair for `data` at per-row times `taus`: `x_tau = tau x_1 + (1 - tau) x_0`
/// with Gaussian noise `x_0` from `seed`, and the target velocity `x_1 - x_0`.
fn interpolate(data: &Tensor, taus: &[f32], seed: u64) -> Result<(Tensor, Tensor)> {
    let noise = Tensor::from_vec(
        Rng::new(seed).normals(data.elem_count()),
        data.shape(),
        data.device(),
    )?;
    let mut shape = vec![1; data.rank()];
    shape[0] = taus.len();
    let tau = Tensor::from_slice(taus, shape, data.device())?;
    let x = (data.broadcast_mul(&tau)? + noise.broadcast_mul(&(1.0 - &tau)?)?)?;
    Ok((x, (data - noise)?))
}

/// `count` diffusion times, uniform in (0, 1], from `seed`.
fn diffusion_times(seed: u64, count: usize) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..count).map(|_| rng.uniform() as f32).collect()
}

/// What the flow losses read: world states `[B, n + 1, T, c]` (fixed), the history's ego status
/// `[B, n, 8]`, commands `[B, 4]` and future poses `[B, 8, 3]`; for stage 2, all of its
/// sequences, which batches are drawn from.
pub(crate) struct FlowItems {
    z: Tensor,
    ego: Tensor,
    command: Tensor,
    future: Tensor,
}

impl FlowItems {
    /// The items of sequences with world states `z` and ego status `ego` `[B, n + 1, 8]` of
    /// every frame, the next one included (the planner reads the history's only).
    pub(crate) fn new(z: Tensor, ego: &Tensor, command: Tensor, future: Tensor) -> Result<Self> {
        let history = ego.dim(1)? - 1;
        Ok(FlowItems {
            z,
            ego: ego.narrow(1, 0, history)?.contiguous()?,
            command,
            future,
        })
    }

    /// A batch of `size` sequences drawn uniformly (with replacement) by `seed`.
    pub(crate) fn draw(&self, size: usize, seed: u64) -> Result<FlowItems> {
        let index = draw_rows(self.z.dim(0)?, size, seed, self.z.device())?;
        Ok(FlowItems {
            z: self.z.index_select(&index, 0)?,
            ego: self.ego.index_select(&index, 0)?,
            command: self.command.index_select(&index, 0)?,
            future: self.future.index_select(&index, 0)?,
        })
    }

    /// What the trajectory DiT reads of these sequences: the last history frame's z.
    pub(crate) fn planner_items(&self) -> Result<PlannerItems> {
        let n = self.z.dim(1)? - 1;
        Ok(PlannerItems {
            z: self.z.narrow(1, n - 1, 1)?.squeeze(1)?,
            ego: self.ego.clone(),
            command: self.command.clone(),
            future: self.future.clone(),
        })
    }
}

/// `size` row indices of `count` rows, drawn uniformly (with replacement) by `seed`.
fn draw_rows(count: usize, size: usize, seed: u64, device: &Device) -> Result<Tensor> {
    if count == 0 {
        return Err(Error::invalid("cannot draw a batch from no items"));
    }
    let mut rng = Rng::new(seed ^ 0x6472_6177);
    let picks: Vec<u32> = (0..size)
        .map(|_| (rng.next_u64() % count as u64) as u32)
        .collect();
    Ok(Tensor::new(picks.as_slice(), device)?)
}

/// What the trajectory DiT's flow loss reads of each item: the current frame's world state z
/// `[B, T, c]`, the history's ego status `[B, n, 8]`, the command `[B, 4]` and the future poses
/// `[B, 8, 3]` it should plan. Stage 2 takes them from its rendered sequences; the planner's
/// tuning ([`crate::planner_tuning`]) from the states a closed loop visits.
#[derive(Clone)]
pub struct PlannerItems {
    pub z: Tensor,
    pub ego: Tensor,
    pub command: Tensor,
    pub future: Tensor,
}

impl PlannerItems {
    const NAMES: [&'static str; 4] = ["z", "ego", "command", "future"];

    pub fn len(&self) -> usize {
        self.z.dim(0).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A batch of `size` items drawn uniformly (with replacement) by `seed`.
    pub fn draw(&self, size: usize, seed: u64) -> Result<PlannerItems> {
        let index = draw_rows(self.len(), size, seed, self.z.device())?;
        self.select(&index)
    }

    fn select(&self, index: &Tensor) -> Result<PlannerItems> {
        Ok(PlannerItems {
            z: self.z.index_select(index, 0)?,
            ego: self.ego.index_select(index, 0)?,
            command: self.command.index_select(index, 0)?,
            future: self.future.index_select(index, 0)?,
        })
    }

    /// The items of every part, in order.
    pub fn cat(parts: &[&PlannerItems]) -> Result<PlannerItems> {
        let field = |f: fn(&PlannerItems) -> &Tensor| -> Result<Tensor> {
            Ok(Tensor::cat(
                &parts.iter().map(|p| f(p)).collect::<Vec<_>>(),
                0,
            )?)
        };
        Ok(PlannerItems {
            z: field(|p| &p.z)?,
            ego: field(|p| &p.ego)?,
            command: field(|p| &p.command)?,
            future: field(|p| &p.future)?,
        })
    }

    fn tensors(&self) -> [&Tensor; 4] {
        [&self.z, &self.ego, &self.command, &self.future]
    }

    /// Writes the items to a safetensors file (a temporary name first: a file present is whole).
    pub fn save(&self, path: &Path) -> Result<()> {
        let tmp = path.with_extension("tmp");
        save_tensors(
            Self::NAMES
                .iter()
                .zip(self.tensors())
                .map(|(n, t)| (n.to_string(), t.clone())),
            &tmp,
        )?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    }

    pub fn load(path: &Path, device: &Device) -> Result<PlannerItems> {
        let mut map = load_tensors(path, device)?;
        let mut take = |name: &str| {
            map.remove(name).ok_or_else(|| {
                Error::config(path, format!("planner items are missing tensor `{name}`"))
            })
        };
        let items = PlannerItems {
            z: take("z")?,
            ego: take("ego")?,
            command: take("command")?,
            future: take("future")?,
        };
        let rows: Vec<usize> = items
            .tensors()
            .iter()
            .map(|t| t.dim(0))
            .collect::<std::result::Result<_, _>>()?;
        if rows.iter().any(|&r| r != rows[0]) {
            return Err(Error::config(
                path,
                format!("planner items of unequal counts {rows:?}"),
            ));
        }
        Ok(items)
    }
}

/// The trajectory DiT's rectified-flow loss (Eq. 9): the future poses, divided by the
/// trajectory's `pose_scale`, from noise, given the current frame's z, with a diffusion time
/// drawn per item.
pub(crate) fn trajectory_flow_loss(
    traj_dit: &TrajectoryDit,
    pose_scale: &Tensor,
    items: &PlannerItems,
    seed: u64,
) -> Result<Tensor> {
    let ctx = traj_dit.context(&items.z, &items.ego)?;
    let future = items.future.broadcast_div(pose_scale)?;
    let taus = diffusion_times(seed ^ 0x7472_616a, future.dim(0)?);
    let (x, velocity) = interpolate(&future, &taus, seed ^ 0x706f_7365)?;
    let v = traj_dit.velocity(&x, &taus, &items.command, &ctx)?;
    losses::mse(&v, &velocity)
}

impl Trainer {
    /// The frame DiT's rectified-flow loss (Eq. 9) on a fixed z: the next frame's z from noise,
    /// given the history, with `frame_draws2` noisy frames per sequence, each at its own
    /// diffusion time. With several draws the history runs once, through the sampler's own
    /// cached path ([`FrameDit::context`], [`FrameDit::velocity`]), and every draw attends to
    /// it; with one, the joint form computes the same loss.
    pub(crate) fn frame_flow_loss(&self, items: &FlowItems, seed: u64) -> Result<Tensor> {
        let z = &items.z;
        let n = z.dim(1)? - 1;
        let draws = self.opts.frame_draws2;
        let frame_dit = FrameDit::new(
            &self.config.frame_dit,
            self.params(Component::FrameDit).var_builder(),
        )?;
        let history = z.narrow(1, 0, n)?;
        let target = z.narrow(1, n, 1)?.detach().repeat((draws, 1, 1, 1))?;
        let command = items.command.repeat((draws, 1))?;
        let taus = self.frame_diffusion_times(seed ^ 0x7461_7573, target.dim(0)?);
        let (x, velocity) = interpolate(&target, &taus, seed ^ 0x666c_6f77)?;
        let v = if draws == 1 {
            // One draw: the history and the noisy frame in one pass costs what the cached
            // path costs, and takes the fused attention (the cache's prefix attention has no
            // fused form).
            frame_dit.velocity_joint(&history, &x, &taus, &command)?
        } else {
            let context = frame_dit.context(&history, &items.command)?;
            // Rows draw-major: row d * B + b is draw d of sequence b.
            let context = FrameContext::cat(&vec![&context; draws])?;
            frame_dit.velocity(&x, &taus, &command, &context)?
        };
        losses::mse(&v, &velocity)
    }

    /// The frame DiT's diffusion times: `frame_sampler_times` of them at the sampler's own
    /// evaluation times, the rest uniform (all uniform, as before the option, at share 0).
    fn frame_diffusion_times(&self, seed: u64, count: usize) -> Vec<f32> {
        let share = self.opts.frame_sampler_times;
        if share == 0.0 {
            return diffusion_times(seed, count);
        }
        let sampling = &self.config.sampling;
        let grid =
            unidwm_models::flow::euler_times(sampling.frame_steps, sampling.frame_time_shift);
        let evaluated = &grid[..grid.len() - 1];
        let mut rng = Rng::new(seed);
        (0..count)
            .map(|_| {
                let pick = rng.uniform();
                let tau = rng.uniform();
                // `pick` is in (0, 1], so this holds with probability `share` (always at 1).
                if pick <= share {
                    let k = ((tau * evaluated.len() as f64) as usize).min(evaluated.len() - 1);
                    evaluated[k] as f32
                } else {
                    tau as f32
                }
            })
            .collect()
    }

    /// The trajectory DiT's rectified-flow loss (Eq. 9) on stage-2 items.
    pub(crate) fn trajectory_flow_loss(&self, items: &FlowItems, seed: u64) -> Result<Tensor> {
        let cfg = &self.config;
        let traj_dit = TrajectoryDit::new(
            &cfg.trajectory_dit,
            self.params(Component::TrajectoryDit).var_builder(),
        )?;
        let pose_scale = Tensor::new(&cfg.trajectory.pose_scale, &self.device)?;
        trajectory_flow_loss(&traj_dit, &pose_scale, &items.planner_items()?, seed)
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use candle_core::Device;

    use super::*;
    use crate::options::TrainOptions;

    fn trainer(draws: usize, out: &Path) -> Trainer {
        let opts = TrainOptions {
            batch_size: [1, 1, 2],
            frame_draws2: draws,
            ..TrainOptions::small(out)
        };
        Trainer::new(opts, &Device::Cpu).unwrap()
    }

    /// At share 0 the frame DiT's times are the uniform draw of before; at share 1 every one
    /// is a time the two-step sampler on the shifted grid evaluates (0 and 2/3); in between,
    /// about that share of them.
    #[test]
    fn frame_times_put_their_share_at_the_samplers_times() {
        let dir = tempfile::tempdir().unwrap();
        let with_share = |share: f64| {
            let opts = TrainOptions {
                frame_sampler_times: share,
                ..TrainOptions::small(dir.path())
            };
            let mut trainer = Trainer::new(opts, &Device::Cpu).unwrap();
            trainer.config.sampling.frame_steps = 2;
            trainer.config.sampling.frame_time_shift = 0.5;
            trainer.frame_diffusion_times(5, 4000)
        };
        assert_eq!(with_share(0.0), diffusion_times(5, 4000));
        let at_grid = |t: f32| t == 0.0 || (t - 2.0 / 3.0).abs() < 1e-6;
        let all = with_share(1.0);
        assert!(all.iter().all(|&t| at_grid(t)), "{:?}", &all[..8]);
        let zeros = all.iter().filter(|&&t| t == 0.0).count();
        assert!((1800..2200).contains(&zeros), "{zeros} of 4000 at 0");
        let half = with_share(0.5);
        let grid = half.iter().filter(|&&t| at_grid(t)).count();
        assert!((1800..2200).contains(&grid), "{grid} of 4000 on the grid");
        assert!(half.iter().all(|&t| (0.0..=1.0).contains(&t)));
    }

    /// The frame loss with several draws per sequence equals the training-time joint form on
    /// the batch repeated draw-major, with the same times and noise: each draw attends to its
    /// own sequence's history.
    #[test]
    fn frame_draws_share_the_history_of_their_own_sequence() {
        let dir = tempfile::tempdir().unwrap();
        let trainer = trainer(3, dir.path());
        let dit = trainer.params(Component::FrameDit);
        // Away from adaLN-Zero, so the velocity depends on the history.
        for (i, (_, var)) in dit.vars().enumerate() {
            let noise =
                unidwm_models::flow::seeded_noise(var.shape(), i as u64, &Device::Cpu).unwrap();
            var.set(&(var.as_tensor() + (noise * 0.2).unwrap()).unwrap())
                .unwrap();
        }
        let (b, frames, tokens, c) = (2, 5, 29, trainer.config.frame_dit.latent_dim);
        let z = unidwm_models::flow::seeded_noise((b, frames, tokens, c), 7, &Device::Cpu).unwrap();
        let command = Tensor::new(&[[1f32, 0., 0., 0.], [0., 0., 1., 0.]], &Device::Cpu).unwrap();
        let ego = Tensor::zeros((b, frames, 8), candle_core::DType::F32, &Device::Cpu).unwrap();
        let future = Tensor::zeros((b, 8, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
        let items = FlowItems::new(z.clone(), &ego, command.clone(), future).unwrap();
        let seed = 99;
        let loss = trainer.frame_flow_loss(&items, seed).unwrap();

        let model = FrameDit::new(&trainer.config.frame_dit, dit.var_builder()).unwrap();
        let history = z
            .narrow(1, 0, frames - 1)
            .unwrap()
            .repeat((3, 1, 1, 1))
            .unwrap();
        let target = z
            .narrow(1, frames - 1, 1)
            .unwrap()
            .repeat((3, 1, 1, 1))
            .unwrap();
        let taus = diffusion_times(seed ^ 0x7461_7573, 3 * b);
        let (x, velocity) = interpolate(&target, &taus, seed ^ 0x666c_6f77).unwrap();
        let v = model
            .velocity_joint(&history, &x, &taus, &command.repeat((3, 1)).unwrap())
            .unwrap();
        let expected = losses::mse(&v, &velocity).unwrap();
        let (got, want) = (
            loss.to_scalar::<f32>().unwrap(),
            expected.to_scalar::<f32>().unwrap(),
        );
        assert!((got - want).abs() <= 1e-5 * want, "{got} vs {want}");
        // Swapping the two histories (next frames kept) changes it: the velocity reads the
        // history, so the check above would catch a draw paired with the wrong sequence.
        let swap = Tensor::new(&[1u32, 0], &Device::Cpu).unwrap();
        let swapped = Tensor::cat(
            &[
                &z.index_select(&swap, 0)
                    .unwrap()
                    .narrow(1, 0, frames - 1)
                    .unwrap(),
                &z.narrow(1, frames - 1, 1).unwrap(),
            ],
            1,
        )
        .unwrap();
        let other = FlowItems::new(swapped, &ego, command, items.future.clone()).unwrap();
        let changed = trainer.frame_flow_loss(&other, seed).unwrap();
        assert!((changed.to_scalar::<f32>().unwrap() - got).abs() > 1e-4 * got);
    }
}
