//! `unidwm eval`: the world model and the baselines on held-out sequences of the procedural
//! driving world; prints one JSON object (see `unidwm_eval::EvalReport`).

use std::path::PathBuf;

use candle_core::Device;
use clap::Args;

use super::closed_loop_eval::{self, ClosedLoopRun};
use super::drive_planners::{parse_planners, PlannerSetup};
use crate::{parse_size, Size};
use unidwm::embedded::load_model;
use unidwm::{Error, Result};
use unidwm_eval::{self as eval, EgoStatusInput, EvalOptions, EGO_MLP_STEPS};
use unidwm_kernels::precision::Compute;
use unidwm_models::static_encoder::StaticEncoder;
use unidwm_models::world_model::StaticEncoderArch;
use unidwm_runtime::pipeline::Pipeline;
use unidwm_runtime::request::FrameRender;

#[derive(Args)]
pub struct EvalArgs {
    /// A model directory; the embedded default model when absent.
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, help = seeds_help())]
    seeds: String,
    /// Euler steps of the frame DiT (default: the model's).
    #[arg(long)]
    frame_steps: Option<usize>,
    /// Euler steps of the trajectory DiT (default: the model's).
    #[arg(long)]
    trajectory_steps: Option<usize>,
    /// Seed of the diffusion noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frames each predict rolls out, each scored beside copy-last (`next_frame.steps`), up to
    /// 8 (4 s, where the sim's truth ends).
    #[arg(long, default_value_t = 1)]
    horizon: usize,
    /// How each predict draws its frames: `reprojected` (the newest frame carried to the
    /// predicted pose through the predicted depth) or `decoded` (the RGB decoder's frame).
    #[arg(long, default_value = "reprojected", value_parser = parse_render)]
    render: FrameRender,
    /// The ego status the model is given: `recorded`, or `steady` (a probe: every history
    /// frame at the current velocity with no acceleration, so the plan's braking and turning
    /// must come from the frames). The baselines read the recorded status either way.
    #[arg(long, default_value = "recorded", value_parser = parse_ego_status)]
    ego_status: EgoStatusInput,
    /// Sampling temperature of the frame DiT (default: the model's).
    #[arg(long)]
    frame_temperature: Option<f32>,
    /// Sampling temperature of the trajectory DiT (default: the model's).
    #[arg(long)]
    trajectory_temperature: Option<f32>,
    /// Time shift of the frame DiT's Euler steps (default: the model's; 1 is equal steps).
    #[arg(long)]
    frame_time_shift: Option<f32>,
    /// Training seeds `A..B` of the Ego-MLP baseline, inside 0..1000000 (default 0..20000);
    /// e.g. a model's own stage-2 sequences, to compare planners trained on the same data.
    #[arg(long)]
    ego_mlp_seeds: Option<String>,
    /// Training steps of the Ego-MLP baseline.
    #[arg(long, default_value_t = EGO_MLP_STEPS)]
    ego_mlp_steps: usize,
    /// Evaluate on training seeds too (with a warning) instead of refusing.
    #[arg(long)]
    allow_train_seeds: bool,
    /// Write DIR/seed-SEED.png per sequence: the last frame, the true next frame, the
    /// predicted next frame and the autoencoder's reconstruction of the true one, side by side.
    #[arg(long, value_name = "DIR")]
    pictures: Option<PathBuf>,
    /// The closed loop instead (docs/closed_loop.md): each planner drives the episode of
    /// every seed (inside CLOSED_LOOP_DEV_SEEDS or CLOSED_LOOP_TEST_SEEDS) for 20 s; prints a
    /// Markdown table per planner.
    #[arg(long)]
    closed_loop: bool,
    /// With --closed-loop: the planners, comma-separated.
    #[arg(long, default_value = "model,constant-velocity,ego-mlp,reference")]
    planners: String,
    /// With --closed-loop: the model plans on this running server (`http://host:port` for its
    /// session API, `grpc://host:port` for its gRPC Drive stream).
    #[arg(long, value_name = "URL")]
    server: Option<String>,
    /// The server's API key, when it asks for one.
    #[arg(long, env = "UNIDWM_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// With --closed-loop: also write the table's rows as JSON to this file.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

impl EvalArgs {
    /// The model directory evaluated; `None` for the embedded default.
    pub fn model_dir(&self) -> Option<&std::path::Path> {
        self.model.as_deref()
    }
}

/// The `--seeds` help, spelled from the seed ranges themselves.
fn seeds_help() -> String {
    use unidwm_sim::{TEST_SEEDS, TRAIN_SEEDS, VALIDATION_SEEDS};
    format!(
        "Sequence seeds `A..B` (end exclusive), outside the training seeds {}..{}: the \
         validation seeds {}..{} for every choice, the test seeds {}..{} once",
        TRAIN_SEEDS.start,
        TRAIN_SEEDS.end,
        VALIDATION_SEEDS.start,
        VALIDATION_SEEDS.end,
        TEST_SEEDS.start,
        TEST_SEEDS.end
    )
}

pub fn run(args: EvalArgs, compute: Compute) -> Result<()> {
    let seeds = eval::parse_seed_range("--seeds", &args.seeds)?;
    let defaults = EvalOptions::default();
    let ego_mlp_train_seeds = match &args.ego_mlp_seeds {
        Some(s) => eval::parse_seed_range("--ego-mlp-seeds", s)?,
        None => defaults.ego_mlp_train_seeds.clone(),
    };
    if args.closed_loop {
        let planners = parse_planners(&args.planners)?;
        return closed_loop_eval::run(ClosedLoopRun {
            seeds,
            planners: &planners,
            setup: PlannerSetup {
                kinds: &planners,
                model_dir: args.model.as_deref(),
                server: args.server.as_deref(),
                api_key: args.api_key.as_deref(),
                compute,
                ego_mlp: EvalOptions {
                    ego_mlp_steps: args.ego_mlp_steps,
                    ego_mlp_train_seeds,
                    ..defaults
                },
            },
            json: args.json.as_deref(),
        });
    }
    if args.frame_steps == Some(0) || args.trajectory_steps == Some(0) {
        return Err(Error::invalid(
            "--frame-steps / --trajectory-steps must be positive",
        ));
    }
    let mut model = load_model(args.model.as_deref(), &Device::Cpu, compute)?;
    let sampling = &mut model.config.sampling;
    sampling.frame_temperature = args.frame_temperature.unwrap_or(sampling.frame_temperature);
    sampling.trajectory_temperature = args
        .trajectory_temperature
        .unwrap_or(sampling.trajectory_temperature);
    sampling.frame_time_shift = args.frame_time_shift.unwrap_or(sampling.frame_time_shift);
    model.config.validate().map_err(|e| {
        Error::invalid(format!(
            "--frame-temperature / --trajectory-temperature / --frame-time-shift: {e}"
        ))
    })?;
    let pipeline = Pipeline::new(model);
    let opts = EvalOptions {
        frame_steps: args.frame_steps,
        trajectory_steps: args.trajectory_steps,
        sampling_seed: args.seed,
        horizon: args.horizon,
        render: args.render,
        ego_status: args.ego_status,
        ego_mlp_steps: args.ego_mlp_steps,
        ego_mlp_train_seeds,
        allow_train_seeds: args.allow_train_seeds,
        pictures: args.pictures,
        ..defaults
    };
    let report = eval::run(&pipeline, seeds, &opts)?;
    let json = serde_json::to_string_pretty(&report)
        .map_err(|e| Error::invalid(format!("eval: cannot serialise the report ({e})")))?;
    println!("{json}");
    Ok(())
}

#[derive(Args)]
pub struct EvalAutoencoderArgs {
    /// A static encoder folder with a decoder (diffusers `AutoencoderDC`), e.g. the
    /// `static_encoder` folder `unidwm train --last-stage 0` writes.
    #[arg(long)]
    encoder: PathBuf,
    /// Sequence seeds `A..B` (end exclusive), as for `eval`: validation seeds for choices.
    #[arg(long)]
    seeds: String,
    /// Input size as HEIGHTxWIDTH (the `sim` preset's).
    #[arg(long, default_value = "64x112", value_parser = parse_size)]
    size: Size,
    /// Evaluate on training seeds too (with a warning) instead of refusing.
    #[arg(long)]
    allow_train_seeds: bool,
}

/// `unidwm eval-autoencoder`: the `reconstruction` figures of `eval` for a static autoencoder
/// alone, with its latent grid.
pub fn run_autoencoder(args: EvalAutoencoderArgs, compute: Compute) -> Result<()> {
    let seeds = eval::parse_seed_range("--seeds", &args.seeds)?;
    let arch = StaticEncoderArch::read(&args.encoder)?;
    let encoder = StaticEncoder::load(&args.encoder, &Device::Cpu, compute)?;
    let size = (args.size.height, args.size.width);
    let report = eval::run_autoencoder(&encoder, size, seeds, args.allow_train_seeds)?;
    let stride = arch.stride();
    let mut json = serde_json::to_value(&report)
        .map_err(|e| Error::invalid(format!("eval-autoencoder: cannot serialise ({e})")))?;
    json["latent"] = serde_json::json!({
        "channels": arch.channels(),
        "grid": [size.0 / stride, size.1 / stride],
        "tokens_per_frame": (size.0 / stride) * (size.1 / stride),
    });
    let text = serde_json::to_string_pretty(&json)
        .map_err(|e| Error::invalid(format!("eval-autoencoder: cannot serialise ({e})")))?;
    println!("{text}");
    Ok(())
}

/// `--render`, as a predict request's `render` option reads it.
fn parse_render(text: &str) -> Result<FrameRender, String> {
    FrameRender::parse(text).map_err(|e| e.to_string())
}

/// `--ego-status`.
fn parse_ego_status(text: &str) -> Result<EgoStatusInput, String> {
    EgoStatusInput::parse(text).map_err(|e| e.to_string())
}
