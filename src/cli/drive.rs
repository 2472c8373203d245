//! `unidwm drive`: one closed-loop episode of one planner, written to `DIR/episode.json`
//! (every pose, plan and score); see `docs/closed_loop.md`.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;

use super::drive_planners::{PlannerKind, PlannerSet, PlannerSetup};
use candle_core::Device;
use unidwm::{Error, Result};

use unidwm::drive::{ImaginedStep, ImaginingPlanner, InProcessModel};
use unidwm::embedded::load_model;
use unidwm_eval::closed_loop::{
    run_episode, write_animation, EpisodeOptions, EpisodeRecord, PLAN_STEP_S,
};
use unidwm_eval::{EvalOptions, EGO_MLP_STEPS};
use unidwm_kernels::precision::Compute;
use unidwm_runtime::pipeline::Pipeline;
use unidwm_sim::Episode;

#[derive(Args)]
pub struct DriveArgs {
    /// The episode's seed: its route, traffic and start (choices on CLOSED_LOOP_DEV_SEEDS,
    /// 12000000..12001000; figures on CLOSED_LOOP_TEST_SEEDS, 13000000..13001000).
    #[arg(long)]
    seed: u64,
    /// model, constant-velocity, ego-mlp, reference or expert (both privileged: they see the
    /// truth).
    #[arg(long, default_value = "model")]
    planner: String,
    /// Output directory: `episode.json`.
    #[arg(long)]
    out: PathBuf,
    /// Plan on a running server instead of in this process, the model planner only: through
    /// its HTTP session API (`http://host:port`) or its gRPC Drive stream (`grpc://host:port`,
    /// the server's gRPC port).
    #[arg(long, value_name = "URL")]
    server: Option<String>,
    /// The server's API key, when it asks for one.
    #[arg(long, env = "UNIDWM_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Plans of 0.5 s each (40 is 20 s).
    #[arg(long, default_value_t = 40)]
    steps: usize,
    /// A model directory; the embedded default model when absent.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Also write the episode as an animated PNG here (2 frames per second of sim time, played
    /// in real time): the front camera with the plan, beside a bird's-eye view.
    #[arg(long, value_name = "FILE.png")]
    animation: Option<PathBuf>,
    /// Training steps of the Ego-MLP (trained on the open-loop eval's training seeds).
    #[arg(long, default_value_t = EGO_MLP_STEPS)]
    ego_mlp_steps: usize,
    /// The world model as the simulator (the model planner, in process): after the first
    /// real frame the model plans on frames it imagines at the poses the car reaches; each
    /// step records the imagined frame's PSNR against the sim's render and how far its plan
    /// is from the plan on the render (`imagination` in episode.json).
    #[arg(long)]
    imagine: bool,
}

impl DriveArgs {
    pub fn model_dir(&self) -> Option<&std::path::Path> {
        self.model.as_deref()
    }
}

/// Refuses flags that do not go together, before anything is loaded.
fn check_args(args: &DriveArgs, kind: PlannerKind) -> Result<()> {
    let most = EpisodeOptions::default().steps;
    if args.steps == 0 || args.steps > most {
        return Err(Error::invalid(format!(
            "--steps {}: an episode is 1 to {most} plans of 0.5 s",
            args.steps
        )));
    }
    if args.server.is_some() && kind != PlannerKind::Model {
        return Err(Error::invalid(format!(
            "--server: only the model plans on a server, not {}",
            kind.name()
        )));
    }
    if args.imagine && (kind != PlannerKind::Model || args.server.is_some()) {
        return Err(Error::invalid(
            "--imagine: only the model imagines, in this process (no --server)",
        ));
    }
    Ok(())
}

/// `DIR/imagined-KK.png` for each imagined step K: the imagined frame above the sim's render.
fn write_imagined_frames(dir: &std::path::Path, frames: &[[image::RgbImage; 2]]) -> Result<()> {
    for (k, [imagined, real]) in frames.iter().enumerate() {
        let (w, h) = imagined.dimensions();
        let mut both = image::RgbImage::new(w, 2 * h);
        image::imageops::replace(&mut both, imagined, 0, 0);
        image::imageops::replace(&mut both, real, 0, i64::from(h));
        let path = dir.join(format!("imagined-{:02}.png", k + 1));
        both.save(&path)
            .map_err(|e| Error::invalid(format!("{}: {e}", path.display())))?;
    }
    Ok(())
}

/// The episode of the model driving on its imagined frames, the seconds it took (loading
/// aside), and what each step recorded.
fn imagined_episode(
    args: &DriveArgs,
    compute: Compute,
    episode: &Episode,
    opts: &EpisodeOptions,
) -> Result<(EpisodeRecord, f64, serde_json::Value)> {
    let model = InProcessModel::load(args.model.as_deref(), compute)?;
    let pipeline = Pipeline::new(load_model(args.model.as_deref(), &Device::Cpu, compute)?);
    let mut planner = ImaginingPlanner::new(&model, &pipeline)?;
    let start = Instant::now();
    let record = run_episode(episode, &mut planner, opts)?;
    let wall_s = start.elapsed().as_secs_f64();
    write_imagined_frames(&args.out, planner.frames())?;
    let steps = planner.steps();
    let per_second: Vec<serde_json::Value> = (1..=(opts.steps as f64 * PLAN_STEP_S).ceil() as u32)
        .filter_map(|second| {
            let within: Vec<&ImaginedStep> = steps
                .iter()
                .filter(|s| s.t > f64::from(second - 1) && s.t <= f64::from(second))
                .collect();
            let mean = |f: &dyn Fn(&ImaginedStep) -> f64| {
                within.iter().map(|s| f(s)).sum::<f64>() / within.len() as f64
            };
            (!within.is_empty()).then(|| {
                serde_json::json!({
                    "second": second,
                    "psnr_db": mean(&|s| f64::from(s.psnr_db)),
                    "plan_divergence_m": mean(&|s| s.plan_divergence_m),
                })
            })
        })
        .collect();
    let imagination = serde_json::json!({"steps": steps, "per_second": per_second});
    Ok((record, wall_s, imagination))
}

pub fn run(args: DriveArgs, compute: Compute) -> Result<()> {
    let kind: PlannerKind = args.planner.parse()?;
    check_args(&args, kind)?;
    std::fs::create_dir_all(&args.out).map_err(|e| Error::io(&args.out, e))?;
    let episode = Episode::new(args.seed, None)?;
    let opts = EpisodeOptions {
        steps: args.steps,
        ..EpisodeOptions::default()
    };
    let (record, wall_s, imagination) = if args.imagine {
        let (record, wall_s, imagination) = imagined_episode(&args, compute, &episode, &opts)?;
        (record, wall_s, Some(imagination))
    } else {
        let planners = PlannerSet::build(&PlannerSetup {
            kinds: &[kind],
            model_dir: args.model.as_deref(),
            server: args.server.as_deref(),
            api_key: args.api_key.as_deref(),
            compute,
            ego_mlp: EvalOptions {
                ego_mlp_steps: args.ego_mlp_steps,
                ..EvalOptions::default()
            },
        })?;
        let mut planner = planners.planner(kind, &episode)?;
        let start = Instant::now();
        let record = run_episode(&episode, planner.as_mut(), &opts)?;
        (record, start.elapsed().as_secs_f64(), None)
    };
    let path = args.out.join("episode.json");
    let mut json = serde_json::to_value(&record)
        .map_err(|e| Error::internal(format!("drive: cannot serialise the episode ({e})")))?;
    json["wall_s"] = wall_s.into();
    if let Some(imagination) = &imagination {
        json["imagination"] = imagination.clone();
    }
    let text = serde_json::to_string(&json)
        .map_err(|e| Error::internal(format!("drive: cannot serialise the episode ({e})")))?;
    std::fs::write(&path, text).map_err(|e| Error::io(&path, e))?;
    if let Some(animation) = &args.animation {
        write_animation(animation, &episode, &record)?;
    }
    let summary = serde_json::json!({
        "seed": record.seed,
        "planner": record.planner,
        "end": record.end,
        "duration_s": record.duration_s,
        "composite": record.scores.composite,
        "wall_s": wall_s,
        "episode": path.display().to_string(),
        "animation": args.animation.as_ref().map(|p| p.display().to_string()),
        "imagination": imagination.as_ref().map(|i| i["per_second"].clone()),
    });
    println!("{summary}");
    Ok(())
}
