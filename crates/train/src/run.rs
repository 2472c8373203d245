//! Running the stages: each step's objective, batch and update, and the checkpoints between.

use std::time::Instant;

use unidwm_core::error::{Error, Result};
use unidwm_core::rng::Rng;

use crate::checkpoint::{part_key, read_state, StateFile, TrainState};
use crate::data;
use crate::flow_losses::FlowItems;
use crate::objective::Objective;
use crate::params::AdamW;
use crate::progress::{LossWindows, StageProgress};
use crate::schedule::{batch_seeds, StagePlan};
use crate::trainer::Trainer;

impl Trainer {
    /// Runs the stages not yet finished (all of them unless resuming).
    pub fn run(&mut self) -> Result<()> {
        self.run_until(2)
    }

    /// Runs the stages not yet finished up to `last_stage`. After all three it writes the
    /// model directory; after stage 0 or 1 only the trained static encoder folder (in the
    /// model directory's place for it), and a later run with `resume` goes on from there.
    pub fn run_until(&mut self, last_stage: usize) -> Result<()> {
        if last_stage > 2 {
            return Err(Error::invalid(format!(
                "there are stages 0, 1 and 2, not {last_stage}"
            )));
        }
        std::fs::create_dir_all(&self.opts.out).map_err(|e| Error::io(&self.opts.out, e))?;
        let mut start = TrainState { stage: 0, step: 0 };
        if self.opts.resume {
            if let Some(StateFile { at: state, seconds }) = read_state(&self.opts.out)? {
                self.load_checkpoint(state)?;
                self.part_seconds = seconds;
                start = state;
                eprintln!("resuming at stage {} step {}", state.stage, state.step);
            }
        }
        for stage in start.stage..=last_stage {
            let first = if stage == start.stage { start.step } else { 0 };
            self.run_stage(stage, first)?;
        }
        if last_stage == 2 {
            self.write_model()
        } else {
            self.write_static_encoder()
        }
    }

    /// Runs `stage` from `first_step` to its end (its refinement included), checkpointing as
    /// it goes.
    fn run_stage(&mut self, stage: usize, first_step: usize) -> Result<()> {
        let plan = self.stage_plan(stage);
        let mut opts = self.resumed_optimizers(&plan, first_step)?;
        let progress = StageProgress::new(self.opts.progress, stage, plan.total, first_step)?;
        let world = if stage == 2 && first_step < plan.total {
            Some(self.stage2_world(&progress.bar)?)
        } else {
            None
        };
        let first_objective = plan.objective_at(first_step);
        // What earlier invocations ran of each part (the map changes as this one checkpoints).
        let earlier_seconds = self.part_seconds.clone();
        let earlier = |objective: Objective| {
            earlier_seconds
                .get(&part_key(stage, objective))
                .copied()
                .unwrap_or(0.0)
        };
        let mut losses = LossWindows::new(
            first_objective,
            plan.part_steps(first_objective),
            progress.started,
            earlier(first_objective),
        );
        for step in first_step..plan.total {
            let objective = plan.objective_at(step);
            if objective != losses.objective {
                let next = LossWindows::new(
                    objective,
                    plan.part_steps(objective),
                    Instant::now(),
                    earlier(objective),
                );
                self.reports
                    .push(std::mem::replace(&mut losses, next).report(stage));
            }
            if plan.starts_refinement(step) {
                self.start_refinement(&mut opts, objective, step > first_step)?;
            }
            let (value, parts) =
                self.train_step(&mut opts, world.as_ref(), &plan, step, objective)?;
            losses.push(value);
            progress.step_done(step, value, &parts);
            self.checkpoint_after(&plan, step, objective, &losses, &opts)?;
        }
        progress.bar.finish();
        // A stage resumed at its end ran no step and has nothing to report.
        if losses.steps > 0 {
            self.reports.push(losses.report(stage));
        }
        Ok(())
    }

    /// Starts refinement `objective` at its first step: the frame refinement restarts the frame
    /// DiT from its moving average; with `new_optimizers` (unless the stage resumed right there,
    /// where its optimisers are the refinement's already), the refinement gets its own.
    fn start_refinement(
        &self,
        opts: &mut Vec<AdamW>,
        objective: Objective,
        new_optimizers: bool,
    ) -> Result<()> {
        if objective == Objective::FrameRefinement {
            self.restart_frame_dit_from_average()?;
        }
        if new_optimizers {
            *opts = self.optimizers_for(objective)?;
        }
        eprintln!("stage {}: {}", objective.stage(), objective.describe());
        Ok(())
    }

    /// Step `step` of `plan`'s stage, of `objective`: on a batch drawn from stage 2's `world`
    /// when there is one (then an update of the DiTs' moving averages), else on a freshly
    /// rendered batch. Returns the loss and its parts.
    fn train_step(
        &mut self,
        opts: &mut [AdamW],
        world: Option<&FlowItems>,
        plan: &StagePlan,
        step: usize,
        objective: Objective,
    ) -> Result<(f32, Vec<(&'static str, f32)>)> {
        let stage = plan.stage;
        let lr = self.learning_rate_at(plan, objective, step);
        let step_seed = Rng::for_name(self.opts.seed, &format!("step{stage}/{step}")).next_u64();
        match world {
            Some(world) => {
                let out = self.stage2_step(opts, world, objective, lr, step_seed)?;
                self.update_averages(step, objective)?;
                Ok(out)
            }
            None => {
                let batch_size = self.opts.batch_size[stage];
                let seeds = batch_seeds(self.opts.seed, stage, step, batch_size);
                let (h, w) = (self.config.input.height, self.config.input.width);
                let batch = data::batch(&seeds, h, w, &self.device)?;
                self.optimise(opts, &batch, objective, lr, step_seed)
            }
        }
    }

    /// After `step` of `plan`'s stage, of `objective`: a checkpoint every `checkpoint_every`
    /// steps and at the stage's end (stage 0's end first calibrates the latent scaling factor),
    /// with the part's time up to there from `losses`.
    fn checkpoint_after(
        &mut self,
        plan: &StagePlan,
        step: usize,
        objective: Objective,
        losses: &LossWindows,
        opts: &[AdamW],
    ) -> Result<()> {
        let stage = plan.stage;
        let done = step + 1 == plan.total;
        if !(done || (step + 1).is_multiple_of(self.opts.checkpoint_every.max(1))) {
            return Ok(());
        }
        if done && stage == 0 {
            self.calibrate_scaling_factor()?;
        }
        let next = if done {
            TrainState {
                stage: stage + 1,
                step: 0,
            }
        } else {
            TrainState {
                stage,
                step: step + 1,
            }
        };
        self.part_seconds
            .insert(part_key(stage, objective), losses.total_seconds());
        self.save_checkpoint(next, opts)
    }
}
