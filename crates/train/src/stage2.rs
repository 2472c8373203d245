//! Stage 2: the frame-DiT and trajectory-DiT flow-matching losses (Eq. 9) on z from the
//! stage-1 encoder, held fixed (a stop-gradient), on batches drawn from a rendered set; then
//! the frame DiT alone, from its moving average (`frame_refine_steps`).

use indicatif::ProgressBar;

use unidwm_core::error::Result;
use unidwm_models::dynamic_encoder::DynamicEncoder;
use unidwm_models::world_model::Component;

use crate::flow_losses::FlowItems;
use crate::latents::LatentSet;
use crate::objective::Objective;
use crate::optimise::total_of;
use crate::params::AdamW;
use crate::schedule::batch_seeds;
use crate::trainer::Trainer;

impl Trainer {
    /// Stage 2's data: the static tokens of `stage2_sequences` rendered sequences (built once,
    /// then read from the checkpoint directory) and their world states under the stage-1 encoder,
    /// both as the packed model computes them.
    pub(crate) fn stage2_world(&self, bar: &ProgressBar) -> Result<FlowItems> {
        let seeds = batch_seeds(self.opts.seed, 2, 0, self.opts.stage2_sequences);
        let dir = self.checkpoint_dir().join("stage2_latents");
        let input = (self.config.input.height, self.config.input.width);
        eprintln!(
            "stage 2: {} sequences' static tokens in {}",
            seeds.len(),
            dir.display()
        );
        let render_bar = if bar.is_hidden() {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(seeds.len() as u64).with_message("rendering stage-2 sequences")
        };
        // The DiTs learn the z that the packed model computes: the frozen autoencoder and
        // encoder with their weights rounded as `unidwm pack` stores them.
        let shipped = unidwm_models::weights::SHIPPED_DTYPE;
        let ae = self.frozen_autoencoder(true)?;
        let set = LatentSet::build_or_load(
            &dir,
            &seeds,
            input,
            &ae,
            self.config.static_encoder.token_patch,
            &self.device,
            &render_bar,
        )?;
        render_bar.finish_and_clear();
        let encoder = DynamicEncoder::new(
            &self.config.dynamic_encoder,
            self.params(Component::DynamicEncoder)
                .frozen_var_builder_rounded(shipped)?,
        )?;
        FlowItems::new(
            set.world_states(&encoder)?,
            &set.ego,
            set.command,
            set.future,
        )
    }

    /// One stage-2 step of `objective`. Of the joint steps: an update of both DiTs (Eq. 9),
    /// then the trajectory DiT's further updates, each on its own batch; of the frame
    /// refinement: an update of the frame DiT alone. Returns the first update's loss and parts.
    pub(crate) fn stage2_step(
        &self,
        opts: &mut [AdamW],
        world: &FlowItems,
        objective: Objective,
        lr: f64,
        seed: u64,
    ) -> Result<(f32, Vec<(&'static str, f32)>)> {
        let frames = world.draw(self.opts.batch_size[2], seed)?;
        let with_trajectory = objective.trains(Component::TrajectoryDit);
        let trajectory_batch = |k: usize| {
            world.draw(
                self.opts.trajectory_batch2,
                seed.rotate_left(32).wrapping_add(k as u64),
            )
        };
        let trajectories = if with_trajectory {
            Some(trajectory_batch(0)?)
        } else {
            None
        };
        let first = self.optimise_with(opts, 2, lr, || {
            let mut parts = vec![("frame_flow", self.frame_flow_loss(&frames, seed)?)];
            if let Some(trajectories) = &trajectories {
                parts.push(("traj_flow", self.trajectory_flow_loss(trajectories, seed)?));
            }
            total_of(parts)
        })?;
        if !with_trajectory {
            return Ok(first);
        }
        // `optimizers(2)` follows `Component::WORLD`: the frame DiT's, then the trajectory DiT's.
        let trajectory_opt = &mut opts[1..];
        for k in 1..self.opts.trajectory_updates2 {
            let trajectories = trajectory_batch(k)?;
            let update_seed = seed.wrapping_add(k as u64);
            self.optimise_with(trajectory_opt, 2, lr, || {
                total_of(vec![(
                    "traj_flow",
                    self.trajectory_flow_loss(&trajectories, update_seed)?,
                )])
            })?;
        }
        Ok(first)
    }
}
