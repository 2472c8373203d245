//! The schedule of a stage: which objective each step trains, at which learning rate, on
//! which sequences.

use unidwm_sim::TRAIN_SEEDS;

use crate::objective::Objective;
use crate::trainer::Trainer;

/// Linear warm-up over the first 5% of steps (at least 30: Adam's first updates are the
/// largest), then cosine decay to a tenth.
pub(crate) fn learning_rate(base: f64, step: usize, total: usize) -> f64 {
    let warmup = (total / 20).max(30).min(total.max(1));
    if step < warmup {
        return base * (step + 1) as f64 / warmup as f64;
    }
    let progress = (step - warmup) as f64 / (total - warmup).max(1) as f64;
    base * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
}

/// The seeds of one step's batch: disjoint per stage, inside [`TRAIN_SEEDS`].
pub(crate) fn batch_seeds(run_seed: u64, stage: usize, step: usize, batch: usize) -> Vec<u64> {
    let span = TRAIN_SEEDS.end - TRAIN_SEEDS.start;
    let base = run_seed.wrapping_mul(7919) + stage as u64 * (span / 3);
    (0..batch)
        .map(|i| TRAIN_SEEDS.start + (base + (step * batch + i) as u64) % span)
        .collect()
}

/// The steps of one stage: its joint steps, then (stages 1 and 2) its refinement's, counted
/// in the stage's steps.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StagePlan {
    pub(crate) stage: usize,
    /// The refinement's first step (the count of joint steps).
    pub(crate) refine_from: usize,
    /// The refinement that ends the stage, if it has one.
    pub(crate) refinement: Option<Objective>,
    /// The joint and refinement steps together.
    pub(crate) total: usize,
}

impl StagePlan {
    /// What `step` of the stage optimises.
    pub(crate) fn objective_at(&self, step: usize) -> Objective {
        match self.refinement {
            Some(r) if step >= self.refine_from => r,
            _ => Objective::of_stage(self.stage),
        }
    }

    /// The steps of the part of the stage whose steps optimise `objective`.
    pub(crate) fn part_steps(&self, objective: Objective) -> usize {
        if Some(objective) == self.refinement {
            self.total - self.refine_from
        } else {
            self.refine_from
        }
    }

    /// Whether `step` is the refinement's first, where it starts its own optimiser.
    pub(crate) fn starts_refinement(&self, step: usize) -> bool {
        self.refinement.is_some() && step == self.refine_from
    }
}

impl Trainer {
    /// The steps of `stage`.
    pub(crate) fn stage_plan(&self, stage: usize) -> StagePlan {
        // Stages 1 and 2 end with their refinements, counted in the stage's steps.
        let refine_from = self.opts.steps[stage];
        let refinement = Objective::refinement_of(stage);
        let total = refine_from + refinement.map_or(0, |r| self.refine_steps(r));
        StagePlan {
            stage,
            refine_from,
            refinement,
            total,
        }
    }

    /// The learning rate of `step` of `plan`'s stage, a step of `objective`.
    pub(crate) fn learning_rate_at(
        &self,
        plan: &StagePlan,
        objective: Objective,
        step: usize,
    ) -> f64 {
        // The refinement has its own warm-up and decay.
        if Some(objective) == plan.refinement {
            learning_rate(
                self.refine_lr(objective),
                step - plan.refine_from,
                plan.total - plan.refine_from,
            )
        } else {
            learning_rate(self.opts.lr[plan.stage], step, plan.refine_from)
        }
    }

    /// The steps of refinement `objective` (after its stage's joint ones).
    pub(crate) fn refine_steps(&self, objective: Objective) -> usize {
        match objective {
            Objective::GeometryRefinement => self.opts.geometry_refine_steps,
            Objective::FrameRefinement => self.opts.frame_refine_steps,
            _ => 0,
        }
    }

    /// The peak learning rate of refinement `objective`.
    pub(crate) fn refine_lr(&self, objective: Objective) -> f64 {
        match objective {
            Objective::FrameRefinement => self.opts.frame_refine_lr,
            _ => self.opts.geometry_refine_lr,
        }
    }
}
