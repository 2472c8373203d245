//! Evaluation of a world model on the procedural driving world ([`unidwm_sim`]): planning
//! (ADE / FDE over 4 s and NAVSIM's PDM score, [`pdm`]), depth (AbsRel, delta1) and point maps
//! (Chamfer) of the last history frame, next-frame prediction (PSNR, SSIM, sharpness and
//! colourfulness against the true frame, the decoded ego pose against the true one) and the
//! static autoencoder's reconstruction alone, next to baselines (constant velocity, an Ego-MLP
//! trained on ego status only, copying the last frame) and, for the PDM score, the privileged
//! reference planner.
//!
//! [`run`] is the library entry point of `unidwm eval`; its [`EvalReport`] serialises to the
//! JSON the command prints.

pub mod baselines;
pub mod closed_loop;
mod comfort;
pub mod edges;
mod footprints;
pub mod image_quality;
pub mod metrics;
pub mod pdm;
pub mod pictures;
pub mod states;

use std::ops::Range;
use std::path::PathBuf;
use std::time::Instant;

use candle_core::Device;
use image::RgbImage;
use serde::Serialize;

use baselines::{constant_velocity, EgoMlp, EgoSample, HISTORY};
use image_quality::{ImageQuality, ImageQualityAccumulator};
use metrics::{
    chamfer, depth_valid, points_at, Chamfer, ChamferAccumulator, DepthAccumulator,
    PoseErrorAccumulator, PsnrAccumulator, RgbView, MAX_DEPTH,
};
use pdm::{PdmScores, PlannerAccumulator, PlannerScores};
use unidwm_core::domain::{EgoInput, EgoStatus, ORIGIN};
use unidwm_core::error::{Error, Result};
use unidwm_models::image_input::resize_rgb;
use unidwm_models::static_encoder::StaticEncoder;
use unidwm_runtime::pipeline::{to_rgb, Pipeline, RgbFrame};
use unidwm_runtime::request::{FrameRender, History, PredictRequest, Sampling};
use unidwm_sim::{self as sim, Sequence};
pub use unidwm_sim::{TEST_SEEDS, TRAIN_SEEDS, VALIDATION_SEEDS};

/// Seeds of the Ego-MLP baseline's training data (inside [`TRAIN_SEEDS`]).
pub const EGO_MLP_TRAIN_SEEDS: Range<u64> = 0..20_000;
/// Training steps of the Ego-MLP baseline.
pub const EGO_MLP_STEPS: usize = 4000;
/// Seed of the Ego-MLP baseline's initialisation and batches.
pub const EGO_MLP_SEED: u64 = 0;

/// The longest rollout scored: the sim's truth reaches 4 s on ([`sim::LAST_FRAME`]).
pub const MAX_EVAL_HORIZON: usize = sim::FUTURE_POSES;

/// Options of [`run`].
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// Euler steps of the frame DiT (the model's default when `None`).
    pub frame_steps: Option<usize>,
    /// Euler steps of the trajectory DiT (the model's default when `None`).
    pub trajectory_steps: Option<usize>,
    /// Seed of the diffusion noise.
    pub sampling_seed: u64,
    /// Frames each predict rolls out (1 to [`MAX_EVAL_HORIZON`]), each scored.
    pub horizon: usize,
    /// How the predicts draw their frames.
    pub render: FrameRender,
    /// The ego status the model is given (the baselines always read the recorded one).
    pub ego_status: EgoStatusInput,
    /// Training data and steps of the Ego-MLP baseline.
    pub ego_mlp_train_seeds: Range<u64>,
    pub ego_mlp_steps: usize,
    /// Evaluate on seeds inside [`TRAIN_SEEDS`] (with a warning) instead of refusing.
    pub allow_train_seeds: bool,
    /// Write one PNG per sequence here ([`pictures`]).
    pub pictures: Option<PathBuf>,
    /// Print progress to stderr.
    pub progress: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            frame_steps: None,
            trajectory_steps: None,
            sampling_seed: 0,
            horizon: 1,
            render: FrameRender::default(),
            ego_status: EgoStatusInput::default(),
            ego_mlp_train_seeds: EGO_MLP_TRAIN_SEEDS,
            ego_mlp_steps: EGO_MLP_STEPS,
            allow_train_seeds: false,
            pictures: None,
            progress: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanningBaselines {
    pub constant_velocity: PlannerScores,
    pub ego_mlp: PlannerScores,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanningReport {
    /// The ego status the model was given: `recorded` or `steady` ([`EgoStatusInput`]).
    pub ego_status: &'static str,
    /// Mean over sequences of the mean (ADE) / final (FDE) (x, y) error over 4 s, metres.
    pub ade: f32,
    pub fde: f32,
    /// Means over sequences of NAVSIM's PDM score and its sub-scores ([`pdm`]).
    #[serde(flatten)]
    pub pdm: PdmScores,
    pub baselines: PlanningBaselines,
    /// The privileged reference planner (the sim's own drive from the true state): the upper
    /// bound, and the progress yardstick of every EP.
    pub reference: PlannerScores,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DepthReport {
    /// Pixel-weighted over the data set, ground truth in (0, 80] m.
    pub abs_rel: f32,
    pub delta1: f32,
}

/// The next frames as `predict` gives them, against the true frames, at the camera's
/// resolution (the size the frames were sent at, as a client reads the answer).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NextFrameReport {
    /// `[height, width]` every frame is scored at: the camera's.
    pub resolution: [usize; 2],
    /// How `predict` drew the frames (its `render` option): `reprojected` or `decoded`.
    pub render: &'static str,
    /// PSNR (dB), SSIM, the sharpness and colourfulness ratios ([`metrics`]) and the edge F1
    /// ([`edges`]) of the first predicted frame, 0.5 s on.
    #[serde(flatten)]
    pub quality: ImageQuality,
    /// A copy of the last history frame against the same truth.
    pub copy_last: ImageQuality,
    /// PSNR of the last history frame decoded from its own world state: what decoding z alone
    /// costs, a ceiling for any predicted frame.
    pub reconstruction_psnr: f32,
    /// Mean `(x, y)` distance (metres) between the ego pose of the first predicted frame
    /// (`predict`'s `ego_pose`, the pose the frame shows: the plan's for a reprojected frame,
    /// the decoded one for a decoded frame) and the true pose 0.5 s on, both in the current
    /// ego frame.
    pub ego_pose_error_m: f32,
    /// Each frame of the rollout (`horizon` of them, the first included), beside copy-last.
    pub steps: Vec<RolloutStep>,
}

/// One frame of a rollout, `step` frames (`seconds`) after the last history frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RolloutStep {
    pub step: usize,
    pub seconds: f32,
    pub predicted: ImageQuality,
    pub copy_last: ImageQuality,
}

/// The static autoencoder alone on the true next frame (encoded, then decoded; NaN for a
/// static encoder without a decoder): the ceiling of every frame decoded through it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReconstructionReport {
    #[serde(flatten)]
    pub quality: ImageQuality,
}

/// What `unidwm eval` prints (NaN values serialise as `null`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// `[A, B]`: the seeds `A..B` (end exclusive).
    pub seeds: [u64; 2],
    pub sequences: usize,
    pub planning: PlanningReport,
    pub depth: DepthReport,
    /// Mean of per-sequence Chamfer distances (metres) between the predicted and the true
    /// points of the last history frame, at pixels with valid ground truth.
    pub points: Chamfer,
    pub next_frame: NextFrameReport,
    pub reconstruction: ReconstructionReport,
}

/// Parses `A..B` (end exclusive, `A < B`).
pub fn parse_seed_range(flag: &str, s: &str) -> Result<Range<u64>> {
    let bad = |why: &str| {
        Error::invalid(format!(
            "{flag} `{s}`: {why} (expected A..B, e.g. 2000000..2001000)"
        ))
    };
    let (a, b) = s.split_once("..").ok_or_else(|| bad("no `..`"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<u64>()
            .map_err(|_| bad(&format!("`{}` is not a non-negative integer", v.trim())))
    };
    let (a, b) = (parse(a)?, parse(b)?);
    if a >= b {
        return Err(bad("the range is empty (A must be less than B)"));
    }
    Ok(a..b)
}

fn overlaps(a: &Range<u64>, b: &Range<u64>) -> bool {
    a.start < b.end && b.start < a.end
}

/// The ego status of the last [`HISTORY`] frames of a sequence as baseline input.
fn ego_history(seq: &Sequence) -> Result<[[f32; 4]; HISTORY]> {
    let n = seq.ego.len();
    if n < HISTORY {
        return Err(Error::invalid(format!(
            "sequence {}: {n} history frames, the baselines need {HISTORY}",
            seq.seed
        )));
    }
    let mut out = [[0.0; 4]; HISTORY];
    for (o, e) in out.iter_mut().zip(&seq.ego[n - HISTORY..]) {
        *o = [
            e.velocity[0],
            e.velocity[1],
            e.acceleration[0],
            e.acceleration[1],
        ];
    }
    Ok(out)
}

/// Ego-only training samples for the Ego-MLP from [`sim::generate_motion`] of `seeds`.
pub fn ego_samples(seeds: Range<u64>) -> Result<Vec<EgoSample>> {
    use rayon::prelude::*;
    seeds
        .into_par_iter()
        .map(|seed| {
            let m = sim::generate_motion(seed);
            let n = m.ego.len();
            if n < HISTORY {
                return Err(Error::invalid(format!(
                    "motion {seed}: {n} history frames, the Ego-MLP needs {HISTORY}"
                )));
            }
            let ego = std::array::from_fn(|i| {
                let e = &m.ego[n - HISTORY + i];
                [
                    e.velocity[0],
                    e.velocity[1],
                    e.acceleration[0],
                    e.acceleration[1],
                ]
            });
            Ok(EgoSample {
                ego,
                command: m.command,
                future: m.future_poses,
            })
        })
        .collect()
}

/// Refuses an empty seed range, one inside the training seeds (unless allowed, with a
/// warning), and Ego-MLP seeds outside them.
fn check_seeds(seeds: &Range<u64>, opts: &EvalOptions) -> Result<()> {
    check_held_out(seeds, opts.allow_train_seeds)?;
    let mlp_seeds = &opts.ego_mlp_train_seeds;
    if mlp_seeds.is_empty()
        || !TRAIN_SEEDS.contains(&mlp_seeds.start)
        || mlp_seeds.end > TRAIN_SEEDS.end
    {
        return Err(Error::invalid(format!(
            "eval: the Ego-MLP's training seeds {}..{} must be a non-empty range inside the \
             training seeds {}..{}",
            mlp_seeds.start, mlp_seeds.end, TRAIN_SEEDS.start, TRAIN_SEEDS.end
        )));
    }
    Ok(())
}

/// Refuses an empty seed range and one inside the training seeds (unless allowed, with a
/// warning); warns on the test seeds.
fn check_held_out(seeds: &Range<u64>, allow_train_seeds: bool) -> Result<()> {
    if seeds.is_empty() {
        return Err(Error::invalid("eval: the seed range is empty"));
    }
    if overlaps(seeds, &TRAIN_SEEDS) {
        let msg = format!(
            "eval: seeds {}..{} overlap the training seeds {}..{}",
            seeds.start, seeds.end, TRAIN_SEEDS.start, TRAIN_SEEDS.end
        );
        if !allow_train_seeds {
            return Err(Error::invalid(format!(
                "{msg}; evaluate on seeds from {} on",
                TRAIN_SEEDS.end
            )));
        }
        eprintln!("warning: {msg}; the figures are not held-out");
    }
    if overlaps(seeds, &TEST_SEEDS) {
        eprintln!(
            "warning: eval: seeds {}..{} overlap the test seeds {}..{}, which are evaluated \
             once, for the final figures; make every choice on the validation seeds {}..{}",
            seeds.start,
            seeds.end,
            TEST_SEEDS.start,
            TEST_SEEDS.end,
            VALIDATION_SEEDS.start,
            VALIDATION_SEEDS.end
        );
    }
    Ok(())
}

/// The Ego-MLP baseline, trained on ego status only.
pub fn train_ego_mlp(opts: &EvalOptions, log: &dyn Fn(String)) -> Result<EgoMlp> {
    let start = Instant::now();
    let samples = ego_samples(opts.ego_mlp_train_seeds.clone())?;
    log(format!(
        "eval: {} Ego-MLP training samples in {:.1} s",
        samples.len(),
        start.elapsed().as_secs_f64()
    ));
    let t = Instant::now();
    let ego_mlp = EgoMlp::train(&samples, EGO_MLP_SEED, opts.ego_mlp_steps)?;
    log(format!(
        "eval: Ego-MLP trained ({} steps) in {:.1} s, final loss {:?}",
        opts.ego_mlp_steps,
        t.elapsed().as_secs_f64(),
        ego_mlp.loss_curve.last()
    ));
    Ok(ego_mlp)
}

/// One rollout step's figures: the predicted frame, and a copy of the last history frame.
#[derive(Default)]
struct StepScores {
    predicted: ImageQualityAccumulator,
    copy_last: ImageQualityAccumulator,
}

/// The figures accumulated over sequences.
#[derive(Default)]
struct Scores {
    plan: PlannerAccumulator,
    constant_velocity: PlannerAccumulator,
    ego_mlp: PlannerAccumulator,
    reference: PlannerAccumulator,
    depth: DepthAccumulator,
    points: ChamferAccumulator,
    /// `[horizon]`.
    rollout: Vec<StepScores>,
    /// `(height, width)` of the camera frames, once one was scored.
    camera: (usize, usize),
    render: FrameRender,
    ego_input: EgoStatusInput,
    recon_psnr: PsnrAccumulator,
    ego_pose: PoseErrorAccumulator,
    autoencoder: ImageQualityAccumulator,
}

/// The ego status a sequence is evaluated with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EgoStatusInput {
    /// As recorded, frame by frame.
    #[default]
    Recorded,
    /// A probe of what the planner reads: every frame given the current frame's velocity and
    /// no acceleration, as if the car had driven steadily through the history. A planner that
    /// reads its braking and turning from the camera plans as before; one that extrapolates
    /// the recorded status does not.
    Steady,
}

impl EgoStatusInput {
    pub fn parse(text: &str) -> Result<Self> {
        match text {
            "recorded" => Ok(Self::Recorded),
            "steady" => Ok(Self::Steady),
            _ => Err(Error::invalid(format!(
                "--ego-status {text}: expected recorded or steady"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Recorded => "recorded",
            Self::Steady => "steady",
        }
    }

    /// `ego` (oldest first) as this input gives it.
    pub fn applied(self, ego: Vec<EgoStatus>) -> Vec<EgoStatus> {
        match (self, ego.last()) {
            (Self::Steady, Some(current)) => {
                let steady = EgoStatus {
                    velocity: current.velocity,
                    acceleration: [0.0, 0.0],
                    command: None,
                };
                vec![steady; ego.len()]
            }
            _ => ego,
        }
    }
}

/// A sample's last `history_frames` frames with their ego status and command, as a client
/// would send them (the frames at twice the input size, resized by the pipeline).
pub fn served_history(sample: &sim::Sample, pipeline: &Pipeline) -> Result<History> {
    served_history_with(sample, pipeline, EgoStatusInput::Recorded)
}

/// [`served_history`] with the ego status as `ego_input` gives it.
fn served_history_with(
    sample: &sim::Sample,
    pipeline: &Pipeline,
    ego_input: EgoStatusInput,
) -> Result<History> {
    let seq = &sample.sequence;
    let n = seq.history.len();
    if n == 0 || n != seq.ego.len() || sample.images.len() < n {
        return Err(Error::internal(format!(
            "sequence {}: {n} frames, {} ego states and {} images",
            seq.seed,
            seq.ego.len(),
            sample.images.len()
        )));
    }
    let first = n.saturating_sub(pipeline.config().history_frames);
    let ego: Vec<EgoStatus> = seq.ego[first..]
        .iter()
        .map(|e| EgoStatus {
            velocity: e.velocity,
            acceleration: e.acceleration,
            command: None,
        })
        .collect();
    Ok(History::from_images(
        &sample.images[first..n],
        EgoInput::PerFrame(ego_input.applied(ego)),
        seq.command,
        &pipeline.limits(),
    )?)
}

/// What one sequence is evaluated with.
struct Evaluator<'a> {
    pipeline: &'a Pipeline,
    ego_mlp: &'a EgoMlp,
    plan_sampling: Sampling,
    frame_sampling: Sampling,
    render: FrameRender,
    ego_input: EgoStatusInput,
    pictures: Option<PathBuf>,
}

impl Evaluator<'_> {
    /// Scores the sequence of `seed`; returns the seconds of each stage.
    fn sequence(&self, seed: u64, scores: &mut Scores) -> Result<Vec<(&'static str, f64)>> {
        let (pipeline, cfg) = (self.pipeline, self.pipeline.config());
        let t = Instant::now();
        // The serving path: frames rendered at twice the input size, resized by the pipeline
        // (as `unidwm sim` output is served); geometry exact at the input size.
        let sample = sim::sample(seed, cfg.input.height, cfg.input.width)?;
        let seq = &sample.sequence;
        let mut stages = vec![("sim", t.elapsed().as_secs_f64())];
        let mut lap = |name: &'static str| {
            let total: f64 = stages.iter().map(|s| s.1).sum();
            stages.push((name, t.elapsed().as_secs_f64() - total));
        };
        let n = seq.history.len();
        let history = served_history_with(&sample, pipeline, self.ego_input)?;
        let encoded = pipeline.encode(&history)?;
        lap("encode");

        // Planning: the trajectory DiT as `plan` runs it.
        let poses = pipeline.trajectory(&encoded, &self.plan_sampling)?.poses;
        if poses.len() != seq.future_poses.len() {
            return Err(Error::internal(format!(
                "the model plans {} poses, the data has {}",
                poses.len(),
                seq.future_poses.len()
            )));
        }
        lap("plan");
        let truth = unidwm_sim::Truth::new(seed, None)?;
        let refs = pdm::reference_states(&truth)?;
        let gt = &seq.future_poses;
        scores.plan.add(&truth, &refs, &poses, gt)?;
        let ego_hist = ego_history(seq)?;
        let cv = constant_velocity(&ego_hist);
        scores.constant_velocity.add(&truth, &refs, &cv, gt)?;
        let mlp = self.ego_mlp.predict(&ego_hist, seq.command)?;
        scores.ego_mlp.add(&truth, &refs, &mlp, gt)?;
        scores.reference.add_reference(&truth, &refs, gt)?;
        lap("pdm");

        // Geometry of the last history frame, as `reconstruct` gives it: the geometry decoder
        // decodes each frame on its own (crates/models/src/geometry_decoder.rs), so decoding the last
        // frame alone gives the same output at a quarter of the cost. The points of every frame
        // are in the last frame's camera frame (the last frame at the ego origin), so for the
        // last frame they compare with its own camera-frame points.
        let frames_in = encoded.latent.dim(1)?;
        let last_z = encoded.latent.narrow(1, frames_in - 1, 1)?;
        score_last_frame_geometry(pipeline, &last_z, &seq.history[n - 1], scores)?;
        lap("geometry");

        // The next frames, as `predict` gives them at the camera's size (the rollout's plan,
        // sampled with the model's default steps, is not scored; the one above is).
        let horizon = scores.rollout.len();
        let request =
            PredictRequest::new(history, horizon, self.frame_sampling)?.rendered(self.render);
        let predicted = pipeline.predict_encoded(&encoded, &request)?;
        let first = predicted
            .frames
            .first()
            .ok_or_else(|| Error::internal("predict returned no frames"))?;
        scores.ego_pose.add(first.ego_pose, seq.future_poses[0]);
        let mut truths = vec![sample.images[n].clone()];
        truths.extend(sim::pictures(
            seed,
            cfg.input.height,
            cfg.input.width,
            n + 1..n + horizon,
        )?);
        let last_gt = &sample.images[n - 1];
        let camera = (last_gt.height() as usize, last_gt.width() as usize);
        scores.camera = camera;
        let view = |data| RgbView::new(data, camera.0, camera.1);
        for ((frame, truth), step) in predicted
            .frames
            .iter()
            .zip(&truths)
            .zip(&mut scores.rollout)
        {
            if (frame.image.height, frame.image.width) != camera {
                return Err(Error::internal(format!(
                    "the predicted frame is {}x{}, the camera's {}x{}",
                    frame.image.height, frame.image.width, camera.0, camera.1
                )));
            }
            step.predicted
                .add(view(&frame.image.data), view(truth.as_raw()));
            step.copy_last
                .add(view(last_gt.as_raw()), view(truth.as_raw()));
        }
        let recon = to_rgb(&pipeline.rgb(&last_z)?.get(0)?.get(0)?)?.resampled(camera);
        scores.recon_psnr.add(&recon.data, last_gt.as_raw());
        lap("next frame");

        let model = pipeline.model();
        let (h, w) = (cfg.input.height, cfg.input.width);
        let autoencoded = autoencode(
            &model.static_encoder,
            &sample.images[n],
            &resize_rgb(&sample.images[n], h, w),
            (h, w),
            &model.device,
            &mut scores.autoencoder,
        )?;
        lap("autoencoder");
        if let Some(dir) = &self.pictures {
            let panels = [
                RgbFrame::of(last_gt),
                RgbFrame::of(&truths[0]),
                first.image.clone(),
                autoencoded
                    .map_or_else(|| RgbFrame::black(camera), |frame| frame.resampled(camera)),
            ];
            pictures::write(&dir.join(format!("seed-{seed}.png")), &panels)?;
        }
        Ok(stages)
    }
}

/// Scores the geometry decoder's depth and points of the last history frame (`last_z`)
/// against the true frame `gt`.
fn score_last_frame_geometry(
    pipeline: &Pipeline,
    last_z: &candle_core::Tensor,
    gt: &sim::Frame,
    scores: &mut Scores,
) -> Result<()> {
    let geometry = pipeline.geometry(last_z, &[ORIGIN])?;
    let pred = geometry
        .first()
        .ok_or_else(|| Error::internal("the geometry decoder returned no frames"))?;
    if (pred.height, pred.width) != (gt.height, gt.width) {
        return Err(Error::internal(format!(
            "geometry is {}x{}, the frames are {}x{}",
            pred.height, pred.width, gt.height, gt.width
        )));
    }
    scores.depth.add(&pred.depth, &gt.depth, MAX_DEPTH);
    let valid: Vec<bool> = gt
        .depth
        .iter()
        .map(|&d| depth_valid(d, MAX_DEPTH))
        .collect();
    scores.points.add(chamfer(
        &points_at(&pred.points, &valid),
        &points_at(&gt.points, &valid),
    ));
    Ok(())
}

impl Scores {
    fn report(&self, seeds: &Range<u64>) -> EvalReport {
        let model = self.plan.mean();
        EvalReport {
            seeds: [seeds.start, seeds.end],
            sequences: self.plan.count(),
            planning: PlanningReport {
                ego_status: self.ego_input.name(),
                ade: model.ade,
                fde: model.fde,
                pdm: model.pdm,
                baselines: PlanningBaselines {
                    constant_velocity: self.constant_velocity.mean(),
                    ego_mlp: self.ego_mlp.mean(),
                },
                reference: self.reference.mean(),
            },
            depth: DepthReport {
                abs_rel: self.depth.abs_rel(),
                delta1: self.depth.delta1(),
            },
            points: self.points.mean(),
            next_frame: NextFrameReport {
                resolution: [self.camera.0, self.camera.1],
                render: self.render.name(),
                quality: self.rollout[0].predicted.mean(),
                copy_last: self.rollout[0].copy_last.mean(),
                reconstruction_psnr: self.recon_psnr.mean(),
                ego_pose_error_m: self.ego_pose.mean(),
                steps: self
                    .rollout
                    .iter()
                    .enumerate()
                    .map(|(k, step)| RolloutStep {
                        step: k + 1,
                        seconds: (k + 1) as f32 / sim::FPS_HZ,
                        predicted: step.predicted.mean(),
                        copy_last: step.copy_last.mean(),
                    })
                    .collect(),
            },
            reconstruction: ReconstructionReport {
                quality: self.autoencoder.mean(),
            },
        }
    }
}

/// The static autoencoder's reconstruction of `image` at `height x width` (resized as the
/// server resizes), scored against `truth` (the same frame at that size) into `scores`; `None`
/// for a static encoder without a decoder.
fn autoencode(
    encoder: &StaticEncoder,
    image: &RgbImage,
    truth: &[u8],
    (height, width): (usize, usize),
    device: &Device,
    scores: &mut ImageQualityAccumulator,
) -> Result<Option<RgbFrame>> {
    if !encoder.can_decode() {
        return Ok(None);
    }
    let latent = encoder.encode_images(std::slice::from_ref(image), height, width, device)?;
    let decoded = to_rgb(&encoder.decode(&latent.features)?.get(0)?)?;
    scores.add(
        RgbView::new(&decoded.data, height, width),
        RgbView::new(truth, height, width),
    );
    Ok(Some(decoded))
}

/// What `unidwm eval-autoencoder` prints: the static autoencoder alone, scored as [`run`]
/// scores `reconstruction`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AutoencoderReport {
    /// `[A, B]`: the seeds `A..B` (end exclusive).
    pub seeds: [u64; 2],
    pub sequences: usize,
    pub reconstruction: ReconstructionReport,
}

/// The static autoencoder alone on the next frame of each sequence of `seeds` at `size`: the
/// `reconstruction` figures of [`run`] without a world model, for choosing a stage-0
/// autoencoder before stages 1 and 2 exist.
pub fn run_autoencoder(
    encoder: &StaticEncoder,
    size: (usize, usize),
    seeds: Range<u64>,
    allow_train_seeds: bool,
) -> Result<AutoencoderReport> {
    check_held_out(&seeds, allow_train_seeds)?;
    if !encoder.can_decode() {
        return Err(Error::invalid(
            "eval-autoencoder: the static encoder has no decoder (DC-AE only)",
        ));
    }
    encoder.check_input_size(size.0, size.1)?;
    use rayon::prelude::*;
    let mut scores = ImageQualityAccumulator::default();
    let all: Vec<u64> = seeds.clone().collect();
    // Rendering dominates and is single-threaded per sequence: render a chunk in parallel.
    for chunk in all.chunks(16) {
        let frames: Vec<RgbImage> = chunk
            .par_iter()
            .map(|&seed| {
                let mut images = sim::sample(seed, size.0, size.1)?.images;
                images
                    .pop()
                    .ok_or_else(|| Error::internal(format!("sequence {seed} has no frames")))
            })
            .collect::<Result<_>>()?;
        for next in &frames {
            let truth = resize_rgb(next, size.0, size.1);
            autoencode(encoder, next, &truth, size, &Device::Cpu, &mut scores)?;
        }
    }
    Ok(AutoencoderReport {
        seeds: [seeds.start, seeds.end],
        sequences: (seeds.end - seeds.start) as usize,
        reconstruction: ReconstructionReport {
            quality: scores.mean(),
        },
    })
}

/// Evaluates `pipeline` on the sequences of `seeds` (see the module documentation).
pub fn run(pipeline: &Pipeline, seeds: Range<u64>, opts: &EvalOptions) -> Result<EvalReport> {
    check_seeds(&seeds, opts)?;
    let log = |msg: String| {
        if opts.progress {
            eprintln!("{msg}");
        }
    };
    let start = Instant::now();
    let ego_mlp = train_ego_mlp(opts, &log)?;
    let evaluator = Evaluator {
        pipeline,
        ego_mlp: &ego_mlp,
        plan_sampling: Sampling::new(opts.trajectory_steps, opts.sampling_seed)?,
        frame_sampling: Sampling::new(opts.frame_steps, opts.sampling_seed)?,
        render: opts.render,
        ego_input: opts.ego_status,
        pictures: opts.pictures.clone(),
    };
    if let Some(dir) = &opts.pictures {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    if !(1..=MAX_EVAL_HORIZON).contains(&opts.horizon) {
        return Err(Error::invalid(format!(
            "eval: --horizon {} is not in 1..={MAX_EVAL_HORIZON} (the sim's truth ends 4 s on)",
            opts.horizon
        )));
    }
    let mut scores = Scores {
        rollout: (0..opts.horizon).map(|_| StepScores::default()).collect(),
        render: opts.render,
        ego_input: opts.ego_status,
        ..Scores::default()
    };
    let total = seeds.end - seeds.start;
    for (i, seed) in seeds.clone().enumerate() {
        let t = Instant::now();
        let stages = evaluator.sequence(seed, &mut scores)?;
        log(format!(
            "eval: sequence {}/{total} (seed {seed}) in {:.2} s ({})",
            i + 1,
            t.elapsed().as_secs_f64(),
            stages
                .iter()
                .map(|(name, s)| format!("{name} {s:.2}"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    log(format!(
        "eval: {} sequences in {:.1} s",
        scores.plan.count(),
        start.elapsed().as_secs_f64()
    ));
    Ok(scores.report(&seeds))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_steady_probe_gives_every_frame_the_current_velocity_and_no_acceleration() {
        let status = |v: f32, a: f32| EgoStatus {
            velocity: [v, 0.1 * v],
            acceleration: [a, -a],
            command: None,
        };
        let recorded = vec![status(9.0, -2.0), status(8.0, -2.0), status(7.0, -1.5)];
        assert_eq!(EgoStatusInput::Recorded.applied(recorded.clone()), recorded);
        let steady = EgoStatusInput::Steady.applied(recorded);
        assert_eq!(steady, vec![status(7.0, 0.0); 3]);
        assert!(EgoStatusInput::Steady.applied(Vec::new()).is_empty());
        assert_eq!(EgoStatusInput::parse("steady").unwrap().name(), "steady");
        let e = EgoStatusInput::parse("flat").unwrap_err().to_string();
        assert!(
            e.contains("--ego-status flat") && e.contains("recorded or steady"),
            "{e}"
        );
    }

    #[test]
    fn seed_ranges_parse_or_explain() {
        assert_eq!(
            parse_seed_range("--seeds", "1000000..1000010").unwrap(),
            1_000_000..1_000_010
        );
        assert_eq!(parse_seed_range("--seeds", " 5 .. 7 ").unwrap(), 5..7);
        for bad in ["5", "7..5", "5..5", "a..3", "-1..3", "1..=3", "1..", ""] {
            let e = parse_seed_range("--seeds", bad).unwrap_err().to_string();
            assert!(e.contains("--seeds") && e.contains("A..B"), "{bad}: {e}");
        }
        assert!(overlaps(&(999_999..1_000_001), &TRAIN_SEEDS));
        assert!(!overlaps(&(1_000_000..1_000_001), &TRAIN_SEEDS));
    }
}
