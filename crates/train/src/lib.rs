//! Training in Candle (`unidwm train`): the paper's recipe on the synthetic world.
//!
//! - Stage 0: the static encoder (a DC-AE-layout autoencoder) on rendered frames, then frozen,
//!   as the paper freezes its pretrained static encoder.
//! - Stage 1: dynamic encoder and decoders: ego L2, VGGT's confidence-weighted depth and point
//!   losses with their gradient term, RGB L1 with an edge term, plus lambda * SIGReg on z; then
//!   the geometry decoder alone on the frozen encoder's z (`geometry_refine_steps`).
//! - Stage 2: the frame-DiT and trajectory-DiT flow-matching losses (Eq. 9) on z from the
//!   stage-1 encoder, held fixed (a stop-gradient; see [`Trainer::world_loss`]); then the
//!   frame DiT alone, from its moving average (`frame_refine_steps`).
//!
//! Checkpoints (weights and AdamW moments) are written every `checkpoint_every` steps and at the
//! end of each stage, so an interrupted run resumes where it stopped.

pub mod data;
pub mod latents;
pub mod losses;
pub mod params;
pub mod sigreg;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor, D};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use unidwm_core::error::{Error, Result};
use unidwm_models::dcae::DcAe;
use unidwm_models::dynamic_encoder::DynamicEncoder;
use unidwm_models::ego_decoder::EgoDecoder;
use unidwm_models::frame_dit::{FrameContext, FrameDit};
use unidwm_models::geometry_decoder::GeometryDecoder;
use unidwm_models::trajectory_dit::TrajectoryDit;
use unidwm_models::world_model::{
    preset_static_encoder, preset_token_patch, write_json, Component, RgbDecoderKind,
    StaticEncoderArch, WorldModelConfig,
};
use unidwm_core::rng::Rng;
use unidwm_kernels::bf16::Compute;
use data::Batch;
use latents::LatentSet;
use params::{AdamW, AdamWConfig, Params};

pub use unidwm_sim::TRAIN_SEEDS;
/// SIGReg weight (paper: 2e-4).
pub const SIGREG_LAMBDA: f64 = 2e-4;
/// Random 1-D projections per SIGReg evaluation.
const SIGREG_DIRECTIONS: usize = 64;
/// VGGT's confidence regulariser weight.
const CONF_ALPHA: f64 = 0.2;
/// Depth and points are regressed in units of this many metres (VGGT normalises its scenes to
/// unit scale; the synthetic world is metric, so a fixed scale plays that role).
const GEOMETRY_UNIT_M: f64 = 10.0;
/// History frames whose geometry is supervised (the most recent ones).
const GEOMETRY_FRAMES: usize = 2;
/// Units of the stage-1 ego-pose loss (x, y in metres, yaw in 0.1 rad). It had used the
/// trajectory DiT's pose scale (x / 20 m, y / 5 m, yaw / 0.5 rad), under which a 0.6 m error
/// in x costs 0.0003: the shipped decoder ended at that loss, 0.64 m off on validation.
const EGO_LOSS_UNIT: [f32; 3] = [1.0, 1.0, 0.1];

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
}

/// Where training stands, in `checkpoint/state.json`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
struct TrainState {
    stage: usize,
    step: usize,
}

/// `checkpoint/state.json`: where training stands, and how long each part of a stage has run
/// up to there over every invocation of the run.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StateFile {
    #[serde(flatten)]
    at: TrainState,
    /// Seconds per part (`"stage/objective"`, see [`part_key`]); checkpoints written before it
    /// was kept have none.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    seconds: BTreeMap<String, f64>,
}

/// The key of a part of a stage in [`StateFile::seconds`].
fn part_key(stage: usize, objective: Objective) -> String {
    format!("{stage}/{}", objective.name())
}

/// Per-step loss values, for logs and tests.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StepLosses {
    pub total: f32,
    pub parts: Vec<(&'static str, f32)>,
}

/// Mean losses of the first and last steps of one part of a stage: its joint steps or its
/// refinement, reported apart because their losses measure different things.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StageReport {
    pub stage: usize,
    /// `Objective::name` of the part's steps.
    pub objective: &'static str,
    pub steps: usize,
    pub first_loss: f32,
    pub last_loss: f32,
    /// This invocation's time on the part.
    pub seconds: f64,
    /// The part's time over every invocation of the run: `seconds` plus what earlier ones had
    /// run of it up to the checkpoint this one resumed from (work after an interrupted run's
    /// last checkpoint is redone, and counted once).
    pub total_seconds: f64,
}

/// The losses of one part of a stage as its steps run, for its [`StageReport`].
struct LossWindows {
    objective: Objective,
    window: usize,
    steps: usize,
    first: Vec<f32>,
    last: std::collections::VecDeque<f32>,
    started: Instant,
    /// Seconds earlier invocations ran of the part.
    earlier_seconds: f64,
}

impl LossWindows {
    /// `started`: when the part's time begins (a stage's first part counts its data's set-up).
    fn new(objective: Objective, steps: usize, started: Instant, earlier_seconds: f64) -> Self {
        Self {
            objective,
            window: (steps / 10).clamp(1, 50),
            steps: 0,
            first: Vec::new(),
            last: std::collections::VecDeque::new(),
            started,
            earlier_seconds,
        }
    }

    fn total_seconds(&self) -> f64 {
        self.earlier_seconds + self.started.elapsed().as_secs_f64()
    }

    fn push(&mut self, loss: f32) {
        self.steps += 1;
        if self.first.len() < self.window {
            self.first.push(loss);
        }
        self.last.push_back(loss);
        if self.last.len() > self.window {
            self.last.pop_front();
        }
    }

    fn report(self, stage: usize) -> StageReport {
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
        let seconds = self.started.elapsed().as_secs_f64();
        let last: Vec<f32> = self.last.into_iter().collect();
        StageReport {
            stage,
            objective: self.objective.name(),
            steps: self.steps,
            first_loss: mean(&self.first),
            last_loss: mean(&last),
            seconds,
            total_seconds: self.earlier_seconds + seconds,
        }
    }
}

fn read_state(dir: &Path) -> Result<Option<StateFile>> {
    let path = dir.join("checkpoint").join("state.json");
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| Error::config(&path, format!("invalid training state ({e})")))
}

/// Linear warm-up over the first 5% of steps (at least 30: Adam's first updates are the
/// largest), then cosine decay to a tenth.
fn learning_rate(base: f64, step: usize, total: usize) -> f64 {
    let warmup = (total / 20).max(30).min(total.max(1));
    if step < warmup {
        return base * (step + 1) as f64 / warmup as f64;
    }
    let progress = (step - warmup) as f64 / (total - warmup).max(1) as f64;
    base * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
}

/// The seeds of one step's batch: disjoint per stage, inside [`TRAIN_SEEDS`].
fn batch_seeds(run_seed: u64, stage: usize, step: usize, batch: usize) -> Vec<u64> {
    let span = TRAIN_SEEDS.end - TRAIN_SEEDS.start;
    let base = run_seed.wrapping_mul(7919) + stage as u64 * (span / 3);
    (0..batch)
        .map(|i| TRAIN_SEEDS.start + (base + (step * batch + i) as u64) % span)
        .collect()
}

fn dcae_config(arch: &StaticEncoderArch) -> Result<&unidwm_models::dcae::DcAeConfig> {
    match arch {
        StaticEncoderArch::DcAe(c) => Ok(c),
        StaticEncoderArch::Dinov3(_) => Err(Error::invalid(
            "training builds a DC-AE-layout static encoder (stage 0); this preset uses DINOv3",
        )),
    }
}

/// A trainer: the model configuration, the parameters and where they are written.
pub struct Trainer {
    opts: TrainOptions,
    config: WorldModelConfig,
    arch: StaticEncoderArch,
    device: Device,
    static_params: Params,
    world: Vec<(Component, Params)>,
    /// Per entry of `opts.ema_decays`: the moving averages of the DiTs' weights, once stage 2
    /// has started (see [`Trainer::update_averages`]).
    averages: Vec<Vec<(Component, Params)>>,
    pub reports: Vec<StageReport>,
    /// [`StateFile::seconds`] up to the last checkpoint (loaded on resume).
    part_seconds: BTreeMap<String, f64>,
}

impl Trainer {
    pub fn new(opts: TrainOptions, device: &Device) -> Result<Self> {
        Self::with_static_encoder(opts, None, device)
    }

    /// A trainer whose static encoder is `static_encoder` (a DC-AE layout) instead of the
    /// preset's; the world components are sized for its stride and latent channels. A run
    /// resumed from a checkpoint must use the same one.
    pub fn with_static_encoder(
        opts: TrainOptions,
        static_encoder: Option<StaticEncoderArch>,
        device: &Device,
    ) -> Result<Self> {
        // Training allocates and frees the same few-MiB tensors at every step (also when the
        // trainer runs outside `unidwm`, as in tests).
        unidwm_core::memory::keep_freed_memory();
        if opts.batch_size.contains(&0) || opts.trajectory_batch2 == 0 {
            return Err(Error::invalid("--batch-size must be at least 1"));
        }
        if opts.frame_draws2 == 0 {
            return Err(Error::invalid("--frame-draws2 must be at least 1"));
        }
        if !(0.0..=1.0).contains(&opts.frame_sampler_times) {
            return Err(Error::invalid(format!(
                "--frame-sampler-times must be a share in [0, 1], got {}",
                opts.frame_sampler_times
            )));
        }
        if opts.trajectory_updates2 == 0 {
            return Err(Error::invalid("--trajectory-updates2 must be at least 1"));
        }
        if opts.stage2_sequences == 0 {
            return Err(Error::invalid("--stage2-sequences must be at least 1"));
        }
        let rates = [
            ("--lr0", opts.lr[0]),
            ("--lr1", opts.lr[1]),
            ("--lr2", opts.lr[2]),
            ("--geometry-refine-lr", opts.geometry_refine_lr),
            ("--frame-refine-lr", opts.frame_refine_lr),
        ];
        if let Some((flag, lr)) = rates.iter().find(|(_, lr)| !(lr.is_finite() && *lr > 0.0)) {
            return Err(Error::invalid(format!(
                "{flag} {lr}: a learning rate must be positive and finite"
            )));
        }
        if let Some(d) = opts.ema_decays.iter().find(|d| !(0.0..1.0).contains(*d)) {
            return Err(Error::invalid(format!(
                "--ema-decay {d}: each decay must be in [0, 1)"
            )));
        }
        let arch = match static_encoder {
            Some(arch) => arch,
            None => preset_static_encoder(&opts.preset)?,
        };
        dcae_config(&arch)?;
        let patch = opts
            .static_token_patch
            .unwrap_or_else(|| preset_token_patch(&opts.preset, &arch));
        let mut config = WorldModelConfig::preset_with_token_patch(
            &opts.preset,
            &arch,
            patch,
            "static_encoder",
            Some(unidwm_sim::FRONT_CAMERA),
        )?;
        if config.rgb_decoder.kind != RgbDecoderKind::Dcae {
            return Err(Error::invalid("training needs the DC-AE RGB decoder"));
        }
        config.seed = Some(opts.seed);
        let static_params = Params::init(
            Rng::for_name(opts.seed, "static_encoder").next_u64(),
            device,
            |vb| arch.build(vb).map(|_| ()),
        )?;
        let mut world = Vec::new();
        for component in Component::WORLD {
            let seed = Rng::for_name(opts.seed, component.name()).next_u64();
            let cfg = &config;
            let p = Params::init(seed, device, |vb| build_check(component, cfg, vb))?;
            if component.is_dit() {
                p.zero_where(|t| {
                    t.contains("adaLN_modulation") || t.starts_with("final_layer.linear")
                })?;
            }
            world.push((component, p));
        }
        Ok(Self {
            opts,
            config,
            arch,
            device: device.clone(),
            static_params,
            world,
            averages: Vec::new(),
            reports: Vec::new(),
            part_seconds: BTreeMap::new(),
        })
    }

    fn params(&self, component: Component) -> &Params {
        &self
            .world
            .iter()
            .find(|(c, _)| *c == component)
            .expect("every world component has parameters")
            .1
    }

    fn checkpoint_dir(&self) -> PathBuf {
        self.opts.out.join("checkpoint")
    }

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

    fn load_checkpoint(&mut self, state: TrainState) -> Result<()> {
        let dir = self.checkpoint_dir();
        self.static_params = Params::load(&dir.join("static_encoder.safetensors"), &self.device)?;
        // Written with every checkpoint (before stage 1 with the scaling factor still 1);
        // earlier runs wrote it from stage 1 on.
        if state.stage >= 1 || dir.join("static_config.json").is_file() {
            self.load_static_config()?;
        }
        for (c, p) in &mut self.world {
            // Components not trained yet keep their fresh initialisation.
            if started(*c, state) {
                let path = dir.join(format!("{}.safetensors", c.name()));
                let loaded = Params::load(&path, &self.device)?;
                same_shapes(&loaded, p).map_err(|e| {
                    Error::config(
                        &path,
                        format!(
                            "{e}: the checkpoint was trained with other options (resume with \
                             the same preset, --static-encoder-config and --static-token-patch)"
                        ),
                    )
                })?;
                *p = loaded;
            }
        }
        if state.stage == 2 && state.step > 0 {
            self.averages = self.build_averages(|decay, c, _| {
                let path = self.average_path(decay, c);
                if !path.is_file() {
                    return Err(Error::config(
                        &path,
                        format!(
                            "the checkpoint keeps no average of decay {decay} (resume with the \
                             --ema-decay the run started with)"
                        ),
                    ));
                }
                Params::load(&path, &self.device)
            })?;
        }
        Ok(())
    }

    fn dits(&self) -> impl Iterator<Item = (Component, &Params)> {
        self.world
            .iter()
            .filter(|(c, _)| c.is_dit())
            .map(|(c, p)| (*c, p))
    }

    /// One moving average per decay of `opts.ema_decays` and DiT, each made by `average`
    /// from the decay, the DiT and its weights: loaded on resume, copied when stage 2 starts.
    fn build_averages(
        &self,
        average: impl Fn(f64, Component, &Params) -> Result<Params>,
    ) -> Result<Vec<Vec<(Component, Params)>>> {
        self.opts
            .ema_decays
            .iter()
            .map(|&decay| {
                self.dits()
                    .map(|(c, p)| Ok((c, average(decay, c, p)?)))
                    .collect::<Result<Vec<_>>>()
            })
            .collect()
    }

    /// Where the checkpoint keeps component `c`'s moving average of decay `decay`.
    fn average_path(&self, decay: f64, c: Component) -> PathBuf {
        self.checkpoint_dir()
            .join(format!("ema-{decay}"))
            .join(format!("{}.safetensors", c.name()))
    }

    /// One update of the moving averages of the DiTs that `objective` trains, after stage-2
    /// step `step` (the first step starts them from the weights as they are).
    fn update_averages(&mut self, step: usize, objective: Objective) -> Result<()> {
        if self.averages.len() != self.opts.ema_decays.len() {
            self.averages = self.build_averages(|_, _, weights| weights.deep_copy())?;
        }
        for (decay, averages) in self.opts.ema_decays.iter().zip(&self.averages) {
            let d = params::ema_decay_at(*decay, step);
            for (c, avg) in averages.iter().filter(|(c, _)| objective.trains(*c)) {
                avg.average_towards(self.params(*c), d)?;
            }
        }
        Ok(())
    }

    /// The optimisers of `stage`: one over its trainable components, except in stage 2, where
    /// each DiT has its own (the trajectory DiT takes more updates, each with its own step count
    /// for Adam's bias correction and its own gradient clipping).
    fn optimizers(&self, stage: usize) -> Result<Vec<AdamW>> {
        let cfg = AdamWConfig {
            lr: self.opts.lr[stage],
            ..AdamWConfig::default()
        };
        if stage == 0 {
            return Ok(vec![AdamW::new(
                cfg,
                &[("static_encoder", &self.static_params)],
            )?]);
        }
        let trainable: Vec<(&str, &Params)> = self
            .world
            .iter()
            .filter(|(c, _)| first_stage(*c) == stage)
            .map(|(c, p)| (c.name(), p))
            .collect();
        if stage == 2 {
            return trainable
                .iter()
                .map(|component| AdamW::new(cfg, std::slice::from_ref(component)))
                .collect();
        }
        Ok(vec![AdamW::new(cfg, &trainable)?])
    }

    /// The optimisers of `objective`: a refinement's holds its one component alone.
    fn optimizers_for(&self, objective: Objective) -> Result<Vec<AdamW>> {
        let Some(component) = objective.refined_component() else {
            return self.optimizers(objective.stage());
        };
        let cfg = AdamWConfig {
            lr: self.refine_lr(objective),
            ..AdamWConfig::default()
        };
        Ok(vec![AdamW::new(
            cfg,
            &[(component.name(), self.params(component))],
        )?])
    }

    /// The steps of refinement `objective` (after its stage's joint ones).
    fn refine_steps(&self, objective: Objective) -> usize {
        match objective {
            Objective::GeometryRefinement => self.opts.geometry_refine_steps,
            Objective::FrameRefinement => self.opts.frame_refine_steps,
            _ => 0,
        }
    }

    /// The peak learning rate of refinement `objective`.
    fn refine_lr(&self, objective: Objective) -> f64 {
        match objective {
            Objective::FrameRefinement => self.opts.frame_refine_lr,
            _ => self.opts.geometry_refine_lr,
        }
    }

    /// The frame refinement fine-tunes the weights the model would ship: the frame DiT's first
    /// moving average (nothing to do when no average is kept).
    fn restart_frame_dit_from_average(&self) -> Result<()> {
        let Some(averages) = self.averages.first() else {
            return Ok(());
        };
        let component = Component::FrameDit;
        let average = averages
            .iter()
            .find(|(c, _)| *c == component)
            .map(|(_, avg)| avg)
            .ok_or_else(|| Error::internal("stage 2 keeps no average of the frame DiT"))?;
        self.params(component).assign(average)
    }

    /// Where optimiser `index` of `stage` keeps its state mid-stage.
    fn optimizer_path(&self, stage: usize, index: usize) -> PathBuf {
        let suffix = if index == 0 {
            String::new()
        } else {
            format!(".{index}")
        };
        self.checkpoint_dir()
            .join(format!("optimizer_stage{stage}{suffix}.safetensors"))
    }

    fn save_checkpoint(&self, state: TrainState, opts: &[AdamW]) -> Result<()> {
        let dir = self.checkpoint_dir();
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        self.static_params
            .save(&dir.join("static_encoder.safetensors"))?;
        for (c, p) in &self.world {
            if started(*c, state) {
                p.save(&dir.join(format!("{}.safetensors", c.name())))?;
            }
        }
        // Mid-stage only: a stage that finished (the state is the next stage's step 0) needs no
        // optimiser state to resume.
        let mid_stage = state.step > 0;
        let stage = if mid_stage {
            state.stage
        } else {
            state.stage.saturating_sub(1)
        };
        for (index, opt) in opts.iter().enumerate() {
            let opt_path = self.optimizer_path(stage, index);
            if mid_stage {
                opt.save(&opt_path)?;
            } else if opt_path.exists() {
                std::fs::remove_file(&opt_path).map_err(|e| Error::io(&opt_path, e))?;
            }
        }
        for (decay, averages) in self.opts.ema_decays.iter().zip(&self.averages) {
            for (c, avg) in averages {
                let path = self.average_path(*decay, *c);
                let parent = path.parent().expect("a checkpoint file has a directory");
                std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
                avg.save(&path)?;
            }
        }
        write_json(&dir.join("static_config.json"), &self.arch.hf_config())?;
        // Written last: a checkpoint is complete once its state says so.
        let file = StateFile {
            at: state,
            seconds: self.part_seconds.clone(),
        };
        write_json(&dir.join("state.json"), &file)
    }

    fn run_stage(&mut self, stage: usize, first_step: usize) -> Result<()> {
        // Stages 1 and 2 end with their refinements, counted in the stage's steps.
        let refine_from = self.opts.steps[stage];
        let refinement = Objective::refinement_of(stage);
        let total = refine_from + refinement.map_or(0, |r| self.refine_steps(r));
        let objective_at = |step: usize| match refinement {
            Some(r) if step >= refine_from => r,
            _ => Objective::of_stage(stage),
        };
        let mut opts = self.optimizers_for(objective_at(first_step))?;
        // The refinement starts its own optimiser; a checkpoint taken just before it holds
        // the joint one's state.
        let starts_refinement = refinement.is_some() && first_step == refine_from;
        if first_step > 0 && !starts_refinement {
            for (index, opt) in opts.iter_mut().enumerate() {
                opt.load(&self.optimizer_path(stage, index))?;
            }
        }
        let bar = if self.opts.progress {
            let bar = ProgressBar::new(total as u64);
            bar.set_style(
                ProgressStyle::with_template(
                    "stage {prefix} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}",
                )
                .map_err(|e| Error::internal(e.to_string()))?
                .progress_chars("=> "),
            );
            bar.set_prefix(stage.to_string());
            bar.set_position(first_step as u64);
            bar
        } else {
            ProgressBar::hidden()
        };
        let started = Instant::now();
        let world = if stage == 2 && first_step < total {
            Some(self.stage2_world(&bar)?)
        } else {
            None
        };
        let part_steps = |objective: Objective| {
            if Some(objective) == refinement {
                total - refine_from
            } else {
                refine_from
            }
        };
        let first_objective = objective_at(first_step);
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
            part_steps(first_objective),
            started,
            earlier(first_objective),
        );
        for step in first_step..total {
            let objective = objective_at(step);
            if objective != losses.objective {
                let next = LossWindows::new(
                    objective,
                    part_steps(objective),
                    Instant::now(),
                    earlier(objective),
                );
                self.reports
                    .push(std::mem::replace(&mut losses, next).report(stage));
            }
            if Some(objective) == refinement && step == refine_from {
                if objective == Objective::FrameRefinement {
                    self.restart_frame_dit_from_average()?;
                }
                if step > first_step {
                    opts = self.optimizers_for(objective)?;
                }
                eprintln!("stage {stage}: {}", objective.describe());
            }
            // The refinement has its own warm-up and decay.
            let lr = if Some(objective) == refinement {
                learning_rate(
                    self.refine_lr(objective),
                    step - refine_from,
                    total - refine_from,
                )
            } else {
                learning_rate(self.opts.lr[stage], step, refine_from)
            };
            let step_seed =
                Rng::for_name(self.opts.seed, &format!("step{stage}/{step}")).next_u64();
            let (value, parts) = match &world {
                Some(world) => {
                    let out = self.stage2_step(&mut opts, world, objective, lr, step_seed)?;
                    self.update_averages(step, objective)?;
                    out
                }
                None => {
                    let batch_size = self.opts.batch_size[stage];
                    let seeds = batch_seeds(self.opts.seed, stage, step, batch_size);
                    let (h, w) = (self.config.input.height, self.config.input.width);
                    let batch = data::batch(&seeds, h, w, &self.device)?;
                    self.optimise(&mut opts, &batch, objective, lr, step_seed)?
                }
            };
            losses.push(value);
            let msg: Vec<String> = parts.iter().map(|(k, v)| format!("{k} {v:.4}")).collect();
            bar.set_message(format!("loss {value:.4} ({})", msg.join(", ")));
            bar.inc(1);
            if !self.opts.progress && (step % 50 == 0 || step + 1 == total) {
                eprintln!(
                    "stage {stage} step {}/{total} loss {value:.4} ({}) {:.1}s",
                    step + 1,
                    msg.join(", "),
                    started.elapsed().as_secs_f64()
                );
            }
            let done = step + 1 == total;
            if done || (step + 1) % self.opts.checkpoint_every.max(1) == 0 {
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
                self.save_checkpoint(next, &opts)?;
            }
        }
        bar.finish();
        // A stage resumed at its end ran no step and has nothing to report.
        if losses.steps > 0 {
            self.reports.push(losses.report(stage));
        }
        Ok(())
    }

    /// One stage-2 step of `objective`. Of the joint steps: an update of both DiTs (Eq. 9),
    /// then the trajectory DiT's further updates, each on its own batch; of the frame
    /// refinement: an update of the frame DiT alone. Returns the first update's loss and parts.
    fn stage2_step(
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

    /// One optimiser step of `objective` on `batch`; returns the loss and its parts.
    fn optimise(
        &self,
        opts: &mut [AdamW],
        batch: &Batch,
        objective: Objective,
        lr: f64,
        seed: u64,
    ) -> Result<(f32, Vec<(&'static str, f32)>)> {
        self.optimise_with(opts, objective.stage(), lr, || match objective {
            Objective::Autoencoder => self.autoencoder_loss(batch),
            _ => self.world_loss(batch, objective, seed),
        })
    }

    /// One step of each optimiser in `opts` on the loss `loss` computes (each updates the
    /// parameters it holds).
    fn optimise_with(
        &self,
        opts: &mut [AdamW],
        stage: usize,
        lr: f64,
        loss: impl FnOnce() -> Result<(Tensor, Vec<(&'static str, f32)>)>,
    ) -> Result<(f32, Vec<(&'static str, f32)>)> {
        let (loss, parts) = loss()?;
        let value = loss.to_scalar::<f32>()?;
        if !value.is_finite() {
            return Err(Error::internal(format!(
                "stage {stage} step {}: the loss is not finite ({parts:?})",
                opts.first().map_or(0, |o| o.step) + 1
            )));
        }
        let grads = loss.backward()?;
        for opt in opts {
            opt.step(&grads, lr)?;
        }
        Ok((value, parts))
    }

    /// `steps` optimiser steps of `stage` on one fixed batch (with fixed noise, and the
    /// training schedule's warm-up); returns the losses of each. For tests: fitting one batch
    /// must lower its loss.
    pub fn fit_batch(
        &mut self,
        batch: &Batch,
        stage: usize,
        steps: usize,
        lr: f64,
    ) -> Result<Vec<StepLosses>> {
        let mut opts = self.optimizers(stage)?;
        (0..steps)
            .map(|k| {
                let lr = learning_rate(lr, k, steps);
                let (total, parts) =
                    self.optimise(&mut opts, batch, Objective::of_stage(stage), lr, 0)?;
                Ok(StepLosses { total, parts })
            })
            .collect()
    }

    /// Stage 0: reconstruct every frame of the batch through the autoencoder.
    fn autoencoder_loss(&self, batch: &Batch) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let (b, f, c, h, w) = batch.rgb.dims5()?;
        let images = batch.rgb.reshape((b * f, c, h, w))?;
        let (ae, _) = DcAe::new(dcae_config(&self.arch)?, self.static_params.var_builder())?;
        let recon = ae.decode(&ae.encode(&images)?)?;
        let loss = losses::image_l1_with_edges(&recon, &images)?;
        let v = loss.to_scalar::<f32>()?;
        Ok((loss, vec![("rgb", v)]))
    }

    /// Sets the latent scaling factor so that scaled latents have unit variance, as diffusers
    /// does for its autoencoders (measured on a fresh batch).
    pub fn calibrate_scaling_factor(&mut self) -> Result<()> {
        let (h, w) = (self.config.input.height, self.config.input.width);
        // Seeds past every step of stage 0.
        let seeds = batch_seeds(self.opts.seed, 0, self.opts.steps[0] + 1, 8);
        let batch = data::batch(&seeds, h, w, &self.device)?;
        let (b, f, c, _, _) = batch.rgb.dims5()?;
        let ae = self.frozen_autoencoder(false)?;
        let latent = ae.encode(&batch.rgb.reshape((b * f, c, h, w))?)?;
        let std = latent.flatten_all()?.var(0)?.sqrt()?.to_scalar::<f32>()?;
        let StaticEncoderArch::DcAe(cfg) = &mut self.arch else {
            return Err(Error::invalid("not a DC-AE"));
        };
        cfg.scaling_factor = (1.0 / f64::from(std.max(1e-6)) * 1e4).round() / 1e4;
        eprintln!("latent std {std:.4}: scaling factor {}", cfg.scaling_factor);
        Ok(())
    }

    /// Adopts the calibrated static encoder config of the checkpoint, which must be the
    /// architecture this trainer was built with (the world components are sized for it).
    fn load_static_config(&mut self) -> Result<()> {
        let path = self.checkpoint_dir().join("static_config.json");
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| Error::config(&path, e.to_string()))?;
        let saved = StaticEncoderArch::from_json(value).map_err(|e| Error::config(&path, e))?;
        let layout = |arch: &StaticEncoderArch| {
            let mut v = arch.hf_config();
            v["scaling_factor"] = serde_json::Value::Null;
            v
        };
        if layout(&saved) != layout(&self.arch) {
            return Err(Error::config(
                &path,
                "the checkpoint's static encoder differs from this run's (resume with the same \
                 --static-encoder-config)",
            ));
        }
        self.arch = saved;
        Ok(())
    }

    /// The frozen autoencoder; `as_shipped`: its weights rounded as `unidwm pack` stores them.
    fn frozen_autoencoder(&self, as_shipped: bool) -> Result<DcAe> {
        let vb = if as_shipped {
            self.static_params
                .frozen_var_builder_rounded(unidwm_models::weights::SHIPPED_DTYPE)?
        } else {
            self.static_params.frozen_var_builder()?
        };
        Ok(DcAe::new(dcae_config(&self.arch)?, vb)?.0)
    }

    /// Stages 1 and 2 (Eq. 9), by `objective`: stage 1's losses (geometry, RGB, ego, SIGReg),
    /// its geometry-only refinement, or stage 2's two flow-matching losses.
    fn world_loss(
        &self,
        batch: &Batch,
        objective: Objective,
        seed: u64,
    ) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let cfg = &self.config;
        let (b, frames, ch, h, w) = batch.rgb.dims5()?;
        let n = frames - 1;
        let (gh, gw) = cfg.grid();
        let l = gh * gw;
        // The refinement trains the geometry decoder on the z the packed model computes: the
        // frozen autoencoder and encoder rounded as `unidwm pack` stores them (as stage 2).
        let shipped = unidwm_models::weights::SHIPPED_DTYPE;
        let refining = objective == Objective::GeometryRefinement;
        let ae = self.frozen_autoencoder(refining)?;
        // Frozen static tokens of the history and the next frame: [B, n + 1, l, c].
        let latent = ae.encode(&batch.rgb.reshape((b * frames, ch, h, w))?)?;
        let patch = cfg.static_encoder.token_patch;
        let c = cfg.static_encoder.channels;
        let tokens = ae
            .latent_to_tokens(&latent, patch)?
            .reshape((b, frames, l, c))?
            .contiguous()?;
        // Stage 2 trains the DiTs on a fixed z: with the flow losses' gradients reaching the
        // encoder (Eq. 9 trained jointly), depth AbsRel went from 0.29 to 0.70 within 75 steps
        // here, so the encoder and decoders stay as stage 1 left them (a stop-gradient).
        let dyn_params = self.params(Component::DynamicEncoder);
        let dyn_vb = match objective {
            Objective::World => dyn_params.var_builder(),
            Objective::GeometryRefinement => dyn_params.frozen_var_builder_rounded(shipped)?,
            Objective::Flows => dyn_params.frozen_var_builder()?,
            Objective::Autoencoder => {
                return Err(Error::internal("stage 0 trains no world component"))
            }
            Objective::FrameRefinement => {
                return Err(Error::internal(
                    "the frame refinement trains on stage 2's rendered set",
                ))
            }
        };
        let dynamic = DynamicEncoder::new(&cfg.dynamic_encoder, dyn_vb)?;
        // The encoder is causal in time, so the history's z equals that of encoding it alone.
        let z = dynamic.forward(&dynamic.tokens(&tokens, &batch.ego)?)?;
        let zh = z.narrow(1, 0, n)?;
        if objective == Objective::Flows {
            let items = FlowItems::new(z, &batch.ego, batch.command.clone(), batch.future.clone())?;
            let parts = vec![
                ("frame_flow", self.frame_flow_loss(&items, seed)?),
                ("traj_flow", self.trajectory_flow_loss(&items, seed)?),
            ];
            return total_of(parts);
        }
        let mut parts = self.geometry_loss(&zh, batch)?;
        if refining {
            return total_of(parts);
        }

        // z's patch tokens stay in the latent space the frozen DC-AE decoder reads, for every
        // frame; and RGB L1 through that decoder on the last history frame (gradients reach z).
        let last = zh
            .narrow(1, n - 1, 1)?
            .narrow(2, 0, l)?
            .reshape((b, l, c))?;
        let decoder = DcAe::new(dcae_config(&self.arch)?, self.static_params.var_builder())?.0;
        let image = decoder.decode(&decoder.tokens_to_latent(&last, (gh, gw), patch)?)?;
        let target = batch.rgb.narrow(1, n - 1, 1)?.squeeze(1)?;
        let rgb_loss = (losses::mse(&z.narrow(2, 0, l)?, &tokens)?
            + losses::image_l1_with_edges(&image, &target)?)?;
        parts.push(("rgb", rgb_loss));

        // Ego poses in EGO_LOSS_UNIT, of the history window and of the window shifted by one
        // frame (history frames 1..n and the next frame, origin at the next frame): `predict`
        // decodes a generated frame's pose in the shifted window, whose world states carry the
        // encoder's frame positions 1..n. Trained on the history window alone, the decoder
        // was 0.27 m off on history poses and 0.90 m on the true next frame's.
        let unit = Tensor::new(&EGO_LOSS_UNIT, &self.device)?;
        let ego = EgoDecoder::new(
            &cfg.ego_decoder,
            self.params(Component::EgoDecoder).var_builder(),
        )?;
        let pose_loss = |z: &Tensor, truth: &Tensor| -> Result<Tensor> {
            losses::mse(
                &ego.forward(z)?.broadcast_div(&unit)?,
                &truth.broadcast_div(&unit)?,
            )
        };
        let ego_loss = ((pose_loss(&zh, &batch.history_poses)?
            + pose_loss(&z.narrow(1, 1, n)?, &batch.next_window_poses)?)?
            * 0.5)?;
        parts.push(("ego", ego_loss));

        let t = z.dim(2)?;
        let sig = sigreg::sigreg(&z.reshape((b * frames * t, c))?, SIGREG_DIRECTIONS, seed)?;
        parts.push(("sigreg", (sig * SIGREG_LAMBDA)?));

        total_of(parts)
    }

    /// VGGT's depth and point losses on the world states `zh` `[B, n, T, c]` of the history.
    fn geometry_loss(&self, zh: &Tensor, batch: &Batch) -> Result<Vec<(&'static str, Tensor)>> {
        let (b, _, _, h, w) = batch.rgb.dims5()?;
        let n = zh.dim(1)?;
        let (gh, gw) = self.config.grid();
        let mut parts = Vec::new();
        // Geometry is supervised on the most recent frames only (the decoder is shared across
        // frames, and its full-resolution head dominates the step time).
        let m = n.min(GEOMETRY_FRAMES);
        let zg = zh.narrow(1, n - m, m)?;

        // Geometry: VGGT's losses on depth and points.
        let geo = GeometryDecoder::new(
            &self.config.geometry_decoder,
            self.params(Component::GeometryDecoder).var_builder(),
        )?;
        let raw = geo.forward_raw(&zg, (gh, gw), (h, w))?; // [B m, H, W, 6]
        let recent = |t: &Tensor| t.narrow(1, n - m, m);
        let valid = recent(&batch.valid)?.reshape((b * m, h, w))?;
        let unit = GEOMETRY_UNIT_M;
        let log_depth = raw.narrow(3, 0, 1)?;
        let depth = log_depth.exp()?;
        let depth_conf = losses::expp1(&raw.narrow(3, 1, 1)?.squeeze(3)?)?;
        let gt_depth = recent(&batch.depth)?.reshape((b * m, h, w, 1))?;
        let depth_diff = ((depth - &gt_depth)? / unit)?;
        let depth_loss = (losses::confidence_weighted(
            &depth_diff.abs()?.squeeze(3)?,
            &depth_conf,
            &valid,
            CONF_ALPHA,
        )? + losses::gradient_term(&depth_diff, &depth_conf, &valid)?)?;
        // The head predicts log-depth, so an L1 on it is the relative error that AbsRel
        // measures; VGGT's metric-unit terms alone under-weight near surfaces.
        let gt_log = (gt_depth.clamp(1e-3, f64::MAX)?.log()? * &valid.unsqueeze(3)?)?;
        let log_err = (log_depth - gt_log)?.abs()?.squeeze(3)?;
        let depth_loss = (depth_loss + losses::masked_mean(&log_err, &valid)?)?;
        parts.push(("depth", depth_loss));
        let points = losses::inv_log(&raw.narrow(3, 2, 3)?)?;
        let points_conf = losses::expp1(&raw.narrow(3, 5, 1)?.squeeze(3)?)?;
        let gt_points = recent(&batch.points)?.reshape((b * m, h, w, 3))?;
        let point_diff = ((points - gt_points)? / unit)?;
        let point_err = (point_diff.sqr()?.sum(D::Minus1)? + 1e-8)?.sqrt()?;
        let point_loss =
            (losses::confidence_weighted(&point_err, &points_conf, &valid, CONF_ALPHA)?
                + losses::gradient_term(&point_diff, &points_conf, &valid)?)?;
        parts.push(("points", point_loss));
        Ok(parts)
    }

    /// Stage 2's data: the static tokens of `stage2_sequences` rendered sequences (built once,
    /// then read from the checkpoint directory) and their world states under the stage-1 encoder,
    /// both as the packed model computes them.
    fn stage2_world(&self, bar: &ProgressBar) -> Result<FlowItems> {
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

    /// The frame DiT's rectified-flow loss (Eq. 9) on a fixed z: the next frame's z from noise,
    /// given the history, with `frame_draws2` noisy frames per sequence, each at its own
    /// diffusion time. With several draws the history runs once, through the sampler's own
    /// cached path ([`FrameDit::context`], [`FrameDit::velocity`]), and every draw attends to
    /// it; with one, the joint form computes the same loss.
    fn frame_flow_loss(&self, items: &FlowItems, seed: u64) -> Result<Tensor> {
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

    /// The trajectory DiT's rectified-flow loss (Eq. 9): the normalised future poses from noise,
    /// given the current frame's z, with a diffusion time drawn per sequence.
    fn trajectory_flow_loss(&self, items: &FlowItems, seed: u64) -> Result<Tensor> {
        let cfg = &self.config;
        let n = items.z.dim(1)? - 1;
        let traj_dit = TrajectoryDit::new(
            &cfg.trajectory_dit,
            self.params(Component::TrajectoryDit).var_builder(),
        )?;
        let ctx = traj_dit.context(&items.z.narrow(1, n - 1, 1)?.squeeze(1)?, &items.ego)?;
        let pose_scale = Tensor::new(&cfg.trajectory.pose_scale, &self.device)?;
        let future = items.future.broadcast_div(&pose_scale)?;
        let taus = diffusion_times(seed ^ 0x7472_616a, future.dim(0)?);
        let (x, velocity) = interpolate(&future, &taus, seed ^ 0x706f_7365)?;
        let v = traj_dit.velocity(&x, &taus, &items.command, &ctx)?;
        losses::mse(&v, &velocity)
    }

    /// Writes the static encoder as a diffusers `AutoencoderDC` folder where the model
    /// directory keeps it (`OUT/static_encoder`).
    fn write_static_encoder(&self) -> Result<()> {
        let enc_dir = self.config.static_encoder_dir(&self.opts.out);
        std::fs::create_dir_all(&enc_dir).map_err(|e| Error::io(&enc_dir, e))?;
        write_json(&enc_dir.join("config.json"), &self.arch.hf_config())?;
        self.static_params
            .save(&enc_dir.join(self.arch.weights_name()))
    }

    /// Writes the trained model directory: `config.json` (marked trained), the component
    /// safetensors and the static encoder as a diffusers `AutoencoderDC` folder.
    pub fn write_model(&self) -> Result<()> {
        let dir = &self.opts.out;
        self.write_static_encoder()?;
        let averaged = self.averages.first();
        for (c, p) in &self.world {
            let p = averaged
                .and_then(|a| a.iter().find(|(ac, _)| ac == c))
                .map_or(p, |(_, avg)| avg);
            p.save(&dir.join(format!("{}.safetensors", c.name())))?;
        }
        let mut config = self.config.clone();
        config.trained = true;
        write_json(&dir.join("config.json"), &config)?;
        // The model must load as served.
        unidwm_models::world_model::WorldModel::load(dir, &self.device, Compute::F32)?;
        Ok(())
    }
}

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
struct FlowItems {
    z: Tensor,
    ego: Tensor,
    command: Tensor,
    future: Tensor,
}

impl FlowItems {
    /// The items of sequences with world states `z` and ego status `ego` `[B, n + 1, 8]` of
    /// every frame, the next one included (the planner reads the history's only).
    fn new(z: Tensor, ego: &Tensor, command: Tensor, future: Tensor) -> Result<Self> {
        let history = ego.dim(1)? - 1;
        Ok(FlowItems {
            z,
            ego: ego.narrow(1, 0, history)?.contiguous()?,
            command,
            future,
        })
    }

    /// A batch of `size` sequences drawn uniformly (with replacement) by `seed`.
    fn draw(&self, size: usize, seed: u64) -> Result<FlowItems> {
        let count = self.z.dim(0)?;
        let mut rng = Rng::new(seed ^ 0x6472_6177);
        let picks: Vec<u32> = (0..size)
            .map(|_| (rng.next_u64() % count as u64) as u32)
            .collect();
        let index = Tensor::new(picks.as_slice(), self.z.device())?;
        Ok(FlowItems {
            z: self.z.index_select(&index, 0)?,
            ego: self.ego.index_select(&index, 0)?,
            command: self.command.index_select(&index, 0)?,
            future: self.future.index_select(&index, 0)?,
        })
    }
}

/// What a training step optimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Objective {
    /// Stage 0: the static autoencoder's reconstruction.
    Autoencoder,
    /// Stage 1: the dynamic encoder and decoders.
    World,
    /// Stage 1's last `geometry_refine_steps`: the geometry decoder alone, on the z of the
    /// frozen encoder (z does not change, so stage 2 is the same with or without it).
    GeometryRefinement,
    /// Stage 2: the DiTs' flow losses on the frozen z.
    Flows,
    /// Stage 2's last `frame_refine_steps`: the frame DiT alone, from its moving average.
    FrameRefinement,
}

impl Objective {
    /// The objective of `stage`'s steps (stage 1's refinement aside).
    fn of_stage(stage: usize) -> Self {
        match stage {
            0 => Objective::Autoencoder,
            1 => Objective::World,
            _ => Objective::Flows,
        }
    }

    fn stage(self) -> usize {
        match self {
            Objective::Autoencoder => 0,
            Objective::World | Objective::GeometryRefinement => 1,
            Objective::Flows | Objective::FrameRefinement => 2,
        }
    }

    /// The refinement that ends `stage`, if it has one.
    fn refinement_of(stage: usize) -> Option<Self> {
        match stage {
            1 => Some(Objective::GeometryRefinement),
            2 => Some(Objective::FrameRefinement),
            _ => None,
        }
    }

    /// The one component a refinement trains.
    fn refined_component(self) -> Option<Component> {
        match self {
            Objective::GeometryRefinement => Some(Component::GeometryDecoder),
            Objective::FrameRefinement => Some(Component::FrameDit),
            _ => None,
        }
    }

    /// Whether this objective's steps train `component` (for the DiTs' moving averages).
    fn trains(self, component: Component) -> bool {
        match self.refined_component() {
            Some(refined) => refined == component,
            None => first_stage(component) == self.stage(),
        }
    }

    /// The name reports give this objective's steps.
    fn name(self) -> &'static str {
        match self {
            Objective::Autoencoder => "autoencoder",
            Objective::World => "world",
            Objective::GeometryRefinement => "geometry_refinement",
            Objective::Flows => "flows",
            Objective::FrameRefinement => "frame_refinement",
        }
    }

    fn describe(self) -> &'static str {
        match self {
            Objective::GeometryRefinement => "refining the geometry decoder on the frozen z",
            Objective::FrameRefinement => "refining the frame DiT from its moving average",
            Objective::Autoencoder => "the static autoencoder",
            Objective::World => "the dynamic encoder and decoders",
            Objective::Flows => "the DiTs' flow losses",
        }
    }
}

/// The first stage that trains component `name` (stage 1: encoder and decoders, 2: DiTs).
fn first_stage(component: Component) -> usize {
    if component.is_dit() {
        2
    } else {
        1
    }
}

/// Whether training of `name` has begun at `state` (so its checkpoint holds trained values).
fn started(component: Component, state: TrainState) -> bool {
    let first = first_stage(component);
    state.stage > first || (state.stage == first && state.step > 0)
}

/// The total of the named losses, with their values.
fn total_of(parts: Vec<(&'static str, Tensor)>) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
    let device = parts
        .first()
        .map_or(Device::Cpu, |(_, t)| t.device().clone());
    let mut total = Tensor::zeros((), candle_core::DType::F32, &device)?;
    let mut values = Vec::with_capacity(parts.len());
    for (name, t) in &parts {
        total = total.broadcast_add(t)?;
        values.push((*name, t.to_scalar::<f32>()?));
    }
    Ok((total, values))
}

/// Whether `loaded` has exactly the tensors of `built`, shape for shape.
fn same_shapes(loaded: &Params, built: &Params) -> std::result::Result<(), String> {
    let shapes = |p: &Params| -> std::collections::BTreeMap<String, Vec<usize>> {
        p.vars()
            .map(|(name, v)| (name.clone(), v.as_tensor().dims().to_vec()))
            .collect()
    };
    let (loaded, built) = (shapes(loaded), shapes(built));
    for (name, dims) in &built {
        match loaded.get(name) {
            None => return Err(format!("`{name}` is missing")),
            Some(d) if d != dims => {
                return Err(format!(
                    "`{name}` has shape {d:?}, this run builds {dims:?}"
                ))
            }
            Some(_) => {}
        }
    }
    match loaded.keys().find(|k| !built.contains_key(*k)) {
        Some(extra) => Err(format!("`{extra}` is not part of this run's model")),
        None => Ok(()),
    }
}

/// Builds component `name` from `vb` (to create its parameters).
fn build_check(
    component: Component,
    cfg: &WorldModelConfig,
    vb: unidwm_models::vars::Vars,
) -> Result<()> {
    match component {
        Component::DynamicEncoder => DynamicEncoder::new(&cfg.dynamic_encoder, vb).map(|_| ()),
        Component::GeometryDecoder => GeometryDecoder::new(&cfg.geometry_decoder, vb).map(|_| ()),
        Component::EgoDecoder => EgoDecoder::new(&cfg.ego_decoder, vb).map(|_| ()),
        Component::FrameDit => FrameDit::new(&cfg.frame_dit, vb).map(|_| ()),
        Component::TrajectoryDit => TrajectoryDit::new(&cfg.trajectory_dit, vb).map(|_| ()),
        Component::StaticEncoder | Component::RgbDecoder => Err(Error::internal(format!(
            "{} is not trained with the world components",
            component.name()
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
