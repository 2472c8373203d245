//! The options of a training run (`unidwm train`'s flags) and their checks.

use std::path::{Path, PathBuf};

use unidwm_core::error::{Error, Result};

/// What `unidwm train` does.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub out: PathBuf,
    pub preset: String,
    /// Tokens of this many x this many latent cells of the static autoencoder; `None`: the
    /// preset's for the autoencoder (`preset_token_patch`).
    pub static_token_patch: Option<usize>,
    pub seed: u64,
    /// Sequences per batch, per stage (stage 0 trains on every frame of them).
    pub batch_size: [usize; 3],
    pub steps: [usize; 3],
    /// Steps at the end of stage 1 that train the geometry decoder alone on the frozen
    /// encoder's z (with their own optimiser and schedule), after `steps[1]` joint ones.
    pub geometry_refine_steps: usize,
    /// Peak learning rate of the geometry refinement (a fine-tune: at stage 1's peak rate its
    /// fresh optimiser's first updates undo what stage 1 learnt).
    pub geometry_refine_lr: f64,
    /// Steps at the end of stage 2 that train the frame DiT alone (the trajectory DiT is done),
    /// after `steps[2]` joint ones: it restarts from its moving average, the weights the model
    /// ships, with its own optimiser and schedule.
    pub frame_refine_steps: usize,
    /// Peak learning rate of the frame refinement (a fine-tune of the averaged weights).
    pub frame_refine_lr: f64,
    pub lr: [f64; 3],
    /// Sequences rendered once for stage 2, whose batches are drawn from them.
    pub stage2_sequences: usize,
    /// Sequences per trajectory-DiT batch in stage 2.
    pub trajectory_batch2: usize,
    /// Trajectory-DiT updates per stage-2 step: with z fixed the two flow losses share no
    /// parameters, and the trajectory DiT (a fraction of the frame DiT's cost per sequence)
    /// gains from more updates on smaller batches.
    pub trajectory_updates2: usize,
    /// Noisy next frames drawn per sequence of a stage-2 frame-DiT batch, each with its own
    /// noise and diffusion time. They share one pass of the history through the DiT (its
    /// frames sit at time 1 and attention is causal), so k draws cost about (n + k) / (n + 1)
    /// of one while giving k flow samples.
    pub frame_draws2: usize,
    /// Share of the frame DiT's diffusion times drawn at the times its sampler evaluates it
    /// (`sampling.frame_steps` on the `sampling.frame_time_shift` grid), the rest uniform:
    /// with two steps the served forecast reads the velocity at only two times.
    pub frame_sampler_times: f64,
    /// Decays of the moving averages of the DiTs' weights kept through stage 2 (one update per
    /// step). The model is written with the first one's averages (the raw weights when there
    /// is none); every one is kept in the checkpoint, beside the raw weights, for comparison.
    pub ema_decays: Vec<f64>,
    pub checkpoint_every: usize,
    pub resume: bool,
    /// Show progress bars (off for logs / tests).
    pub progress: bool,
}

impl TrainOptions {
    /// A run of one step per stage on one-sequence batches, without refinements or moving
    /// averages, writing to `out`: the base that tests and profiles change what they need in.
    pub fn small(out: &Path) -> Self {
        TrainOptions {
            out: out.to_path_buf(),
            preset: "sim".into(),
            static_token_patch: None,
            seed: 0,
            batch_size: [1, 1, 1],
            steps: [1, 1, 1],
            geometry_refine_steps: 0,
            geometry_refine_lr: 1e-4,
            frame_refine_steps: 0,
            frame_refine_lr: 2e-4,
            lr: [1e-3; 3],
            stage2_sequences: 2,
            trajectory_batch2: 2,
            trajectory_updates2: 1,
            frame_draws2: 1,
            frame_sampler_times: 0.0,
            ema_decays: Vec::new(),
            checkpoint_every: 1,
            resume: false,
            progress: false,
        }
    }

    /// Refuses options no run can train with: empty batches, no draws or updates, a share
    /// outside [0, 1], a learning rate that is not positive and finite, a decay outside [0, 1).
    pub(crate) fn validate(&self) -> Result<()> {
        if self.batch_size.contains(&0) || self.trajectory_batch2 == 0 {
            return Err(Error::invalid("--batch-size must be at least 1"));
        }
        if self.frame_draws2 == 0 {
            return Err(Error::invalid("--frame-draws2 must be at least 1"));
        }
        if !(0.0..=1.0).contains(&self.frame_sampler_times) {
            return Err(Error::invalid(format!(
                "--frame-sampler-times must be a share in [0, 1], got {}",
                self.frame_sampler_times
            )));
        }
        if self.trajectory_updates2 == 0 {
            return Err(Error::invalid("--trajectory-updates2 must be at least 1"));
        }
        if self.stage2_sequences == 0 {
            return Err(Error::invalid("--stage2-sequences must be at least 1"));
        }
        let rates = [
            ("--lr0", self.lr[0]),
            ("--lr1", self.lr[1]),
            ("--lr2", self.lr[2]),
            ("--geometry-refine-lr", self.geometry_refine_lr),
            ("--frame-refine-lr", self.frame_refine_lr),
        ];
        if let Some((flag, lr)) = rates.iter().find(|(_, lr)| !(lr.is_finite() && *lr > 0.0)) {
            return Err(Error::invalid(format!(
                "{flag} {lr}: a learning rate must be positive and finite"
            )));
        }
        if let Some(d) = self.ema_decays.iter().find(|d| !(0.0..1.0).contains(*d)) {
            return Err(Error::invalid(format!(
                "--ema-decay {d}: each decay must be in [0, 1)"
            )));
        }
        Ok(())
    }
}
