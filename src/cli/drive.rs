//! `unidwm drive`: one closed-loop episode of one planner, written to `DIR/episode.json`
//! (every pose, plan and score); see `docs/closed_loop.md`.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;

use super::drive_planners::{PlannerKind, PlannerSet, PlannerSetup};
use unidwm::{Error, Result};
use unidwm_eval::closed_loop::{run_episode, write_animation, EpisodeOptions};
use unidwm_eval::{EvalOptions, EGO_MLP_STEPS};
use unidwm_kernels::precision::Compute;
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
    Ok(())
}

pub fn run(args: DriveArgs, compute: Compute) -> Result<()> {
    let kind: PlannerKind = args.planner.parse()?;
    check_args(&args, kind)?;
    std::fs::create_dir_all(&args.out).map_err(|e| Error::io(&args.out, e))?;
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
    let episode = Episode::new(args.seed, None)?;
    let opts = EpisodeOptions {
        steps: args.steps,
        ..EpisodeOptions::default()
    };
    let start = Instant::now();
    let record = {
        let mut planner = planners.planner(kind, &episode)?;
        run_episode(&episode, planner.as_mut(), &opts)?
    };
    let wall_s = start.elapsed().as_secs_f64();
    let path = args.out.join("episode.json");
    let mut json = serde_json::to_value(&record)
        .map_err(|e| Error::internal(format!("drive: cannot serialise the episode ({e})")))?;
    json["wall_s"] = wall_s.into();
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
    });
    println!("{summary}");
    Ok(())
}
