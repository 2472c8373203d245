//! `unidwm train`: the training recipe of the shipped default, resumable.

use std::path::PathBuf;

use candle_core::Device;
use clap::Args;

use unidwm_core::Result;
use unidwm_models::world_model::StaticEncoderArch;
use unidwm_train::{TrainOptions, Trainer};

#[derive(Args)]
pub struct TrainArgs {
    /// Output model directory (also holds `checkpoint/` while training).
    #[arg(long)]
    out: PathBuf,
    /// Architecture preset (the shipped default is `sim`).
    #[arg(long, default_value = "sim")]
    preset: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Sequences per batch in stage 0 (it trains on all 5 frames of each).
    #[arg(long, default_value_t = 2)]
    batch_size0: usize,
    /// Sequences per batch in stage 1.
    #[arg(long, default_value_t = 4)]
    batch_size1: usize,
    /// Sequences per batch in stage 2 (the flow losses only), drawn from its rendered set.
    #[arg(long, default_value_t = 32)]
    batch_size2: usize,
    /// Sequences per trajectory-DiT batch in stage 2.
    #[arg(long, default_value_t = 64)]
    trajectory_batch2: usize,
    /// Trajectory-DiT updates per stage-2 step (the first joint with the frame DiT's).
    #[arg(long, default_value_t = 4)]
    trajectory_updates2: usize,
    /// Noisy next frames drawn per sequence of a stage-2 frame-DiT batch, each with its own
    /// noise and diffusion time; they share one pass of the history through the DiT.
    #[arg(long, default_value_t = 2)]
    frame_draws2: usize,
    /// Share (0 to 1) of the frame DiT's diffusion times drawn at the times its sampler
    /// evaluates it (`sampling.frame_steps` on the `sampling.frame_time_shift` grid); the
    /// rest are uniform.
    #[arg(long, default_value_t = 0.0)]
    frame_sampler_times: f64,
    /// Sequences rendered once for stage 2 (the DiTs see each many times, with new noise).
    #[arg(long, default_value_t = 16000)]
    stage2_sequences: usize,
    /// Steps of stage 0 (static autoencoder).
    #[arg(long, default_value_t = 1000)]
    stage0_steps: usize,
    /// Steps of stage 1 (dynamic encoder and decoders).
    #[arg(long, default_value_t = 1000)]
    stage1_steps: usize,
    /// Steps at the end of stage 1 (after --stage1-steps) that train the geometry decoder alone
    /// on the frozen encoder's z, with their own optimiser and schedule.
    #[arg(long, default_value_t = 600)]
    geometry_refine_steps: usize,
    /// Peak learning rate of the geometry refinement.
    #[arg(long, default_value_t = 1e-4)]
    geometry_refine_lr: f64,
    /// Steps of stage 2 (the frame and trajectory DiTs).
    #[arg(long, default_value_t = 2000)]
    stage2_steps: usize,
    /// Steps at the end of stage 2 (after --stage2-steps) that train the frame DiT alone, from
    /// its moving average, with their own optimiser and schedule.
    #[arg(long, default_value_t = 1600)]
    frame_refine_steps: usize,
    /// Peak learning rate of the frame refinement.
    #[arg(long, default_value_t = 4e-4)]
    frame_refine_lr: f64,
    /// Peak learning rate of stage 0.
    #[arg(long, default_value_t = 2e-3)]
    lr0: f64,
    /// Peak learning rate of stage 1.
    #[arg(long, default_value_t = 7e-4)]
    lr1: f64,
    /// Peak learning rate of stage 2.
    #[arg(long, default_value_t = 1e-3)]
    lr2: f64,
    /// Moving averages of the DiTs' weights kept through stage 2 (decays, comma-separated; one
    /// update per step). The model gets the first one's; all are kept in `OUT/checkpoint/ema-D/`
    /// beside the raw weights. `--ema-decay 0`: the raw weights (an average of decay 0 is them).
    #[arg(long, value_delimiter = ',', default_value = "0.99")]
    ema_decay: Vec<f64>,
    /// Write a checkpoint every this many steps.
    #[arg(long, default_value_t = 100)]
    checkpoint_every: usize,
    /// A diffusers `AutoencoderDC` config.json to train as the static encoder instead of the
    /// preset's (e.g. more latent channels, or one stage fewer for f8); the other components
    /// are sized for its stride and channels. Pass it again with --resume.
    #[arg(long, value_name = "FILE")]
    static_encoder_config: Option<PathBuf>,
    /// Each static token is an N x N square of the autoencoder's latent cells (channels x N^2
    /// per token), so a finer autoencoder grid (f8) gives as few tokens as f16 does. Default:
    /// the preset's (`sim`: tokens at stride 16, so 2 for its f8 autoencoder). Pass it again
    /// with --resume.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..=8))]
    static_token_patch: Option<u64>,
    /// Stop after this stage (0, 1 or 2). Before stage 2 only `OUT/static_encoder` is
    /// written; --resume later goes on with the next stage.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(0..=2))]
    last_stage: u8,
    /// Continue from the checkpoint in `--out`.
    #[arg(long)]
    resume: bool,
    /// Log lines instead of progress bars.
    #[arg(long)]
    no_progress: bool,
}

pub fn run(args: TrainArgs) -> Result<()> {
    let opts = TrainOptions {
        out: args.out.clone(),
        preset: args.preset,
        static_token_patch: args.static_token_patch.map(|n| n as usize),
        seed: args.seed,
        batch_size: [args.batch_size0, args.batch_size1, args.batch_size2],
        steps: [args.stage0_steps, args.stage1_steps, args.stage2_steps],
        geometry_refine_steps: args.geometry_refine_steps,
        geometry_refine_lr: args.geometry_refine_lr,
        frame_refine_steps: args.frame_refine_steps,
        frame_refine_lr: args.frame_refine_lr,
        lr: [args.lr0, args.lr1, args.lr2],
        stage2_sequences: args.stage2_sequences,
        trajectory_batch2: args.trajectory_batch2,
        trajectory_updates2: args.trajectory_updates2,
        frame_draws2: args.frame_draws2,
        frame_sampler_times: args.frame_sampler_times,
        ema_decays: args.ema_decay,
        checkpoint_every: args.checkpoint_every,
        resume: args.resume,
        progress: !args.no_progress,
    };
    let static_encoder = match &args.static_encoder_config {
        Some(path) => Some(StaticEncoderArch::read_config(path)?),
        None => None,
    };
    let mut trainer = Trainer::with_static_encoder(opts, static_encoder, &Device::Cpu)?;
    trainer.run_until(usize::from(args.last_stage))?;
    let report = serde_json::json!({ "model": args.out, "stages": trainer.reports });
    println!("{report}");
    Ok(())
}
