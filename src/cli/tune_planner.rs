//! `unidwm tune-planner`: the planner's closed-loop training, DAgger-style, on training seeds.
//! Each round, the model of the round before drives one closed-loop episode per seed of its
//! share of `--seeds` ([`unidwm::drive::dagger`]), the states it reached are added to those of
//! the rounds before, and the base model's trajectory DiT is tuned on all of them
//! ([`unidwm_train::tune_planner`]). Rounds are kept under `--out`, so a run resumes.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::Device;
use clap::Args;

use unidwm::drive::DaggerPlanner;
use unidwm::embedded::{embedded_model_dir, load_model};
use unidwm::{Error, Result};
use unidwm_eval::closed_loop::{run_episode, EpisodeOptions, ExpertPlanner};
use unidwm_eval::{parse_seed_range, EgoStatusInput};
use unidwm_kernels::precision::Compute;
use unidwm_runtime::pipeline::Pipeline;
use unidwm_sim::{Episode, TRAIN_SEEDS};
use unidwm_train::{tune_planner, PlannerItems, PlannerTuning};

#[derive(Args)]
pub struct TunePlannerArgs {
    /// The model to start from; the embedded default when absent.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Episode seeds `A..B`, inside the training seeds 0..1000000, shared out between rounds.
    #[arg(long)]
    seeds: String,
    /// DAgger rounds: each drives with the model the round before tuned.
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// Share of the first round's steps driven by the expert instead of the model (DAgger's
    /// beta); it halves each round after, as the model needs the teacher less.
    #[arg(long, default_value_t = 0.5)]
    teacher_share: f64,
    /// Sim sequences of the training seeds from 700000 on (the open-loop data, at the expert's
    /// own states with the sim's futures), half of every batch beside the closed-loop states, so
    /// the planner keeps what it knew; 0: closed-loop states only.
    #[arg(long, default_value_t = 3000)]
    expert_sequences: u64,
    /// The open-loop sequences once more, beside them in their share of every batch, with a
    /// steady ego status (every history frame at the current velocity, no acceleration): at these states
    /// the status no longer shows the expert braking or turning, so the planner must read it
    /// from the camera, as in the loop, where the status is the car's own.
    #[arg(long)]
    steady_status: bool,
    /// Share of every batch from the open-loop sequences (split evenly between the recorded
    /// and the steady status with `--steady-status`); the rest are closed-loop states.
    #[arg(long, default_value_t = 0.5)]
    expert_share: f64,
    /// Optimiser steps of each round's tuning.
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Items per step.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// Output directory: each round's states (`round-K/items.safetensors`) and tuned model
    /// (`round-K/model/`, f32; `unidwm pack` it to ship).
    #[arg(long)]
    out: PathBuf,
}

/// The seeds of each round: `seeds` cut into `rounds` consecutive parts.
fn round_seeds(seeds: &Range<u64>, rounds: usize) -> Vec<Range<u64>> {
    let total = seeds.end - seeds.start;
    (0..rounds as u64)
        .map(|r| {
            let at = |k: u64| seeds.start + total * k / rounds as u64;
            at(r)..at(r + 1)
        })
        .collect()
}

fn check_args(args: &TunePlannerArgs, seeds: &Range<u64>) -> Result<()> {
    if !(TRAIN_SEEDS.contains(&seeds.start) && seeds.end <= TRAIN_SEEDS.end) {
        return Err(Error::invalid(format!(
            "--seeds {}..{}: the planner is tuned on training seeds only, inside {}..{}",
            seeds.start, seeds.end, TRAIN_SEEDS.start, TRAIN_SEEDS.end
        )));
    }
    if seeds.end > EXPERT_SEEDS_START {
        return Err(Error::invalid(format!(
            "--seeds {}..{}: the closed-loop seeds end before {EXPERT_SEEDS_START}, where the \
             open-loop sequences mixed in begin",
            seeds.start, seeds.end
        )));
    }
    if !(args.expert_share > 0.0 && args.expert_share < 1.0) {
        return Err(Error::invalid(format!(
            "--expert-share {}: a share of the batch strictly between 0 and 1",
            args.expert_share
        )));
    }
    if args.rounds == 0 || (seeds.end - seeds.start) < args.rounds as u64 {
        return Err(Error::invalid(format!(
            "--rounds {}: at least one round, and at least one seed per round",
            args.rounds
        )));
    }
    Ok(())
}

/// The items of one round's episodes, driven by the model of `model_dir`.
fn collect(model_dir: &Path, seeds: Range<u64>, teacher_share: f64) -> Result<PlannerItems> {
    let pipeline = Pipeline::new(load_model(Some(model_dir), &Device::Cpu, Compute::F32)?);
    let opts = EpisodeOptions::default();
    let mut parts = Vec::new();
    let (start, total) = (Instant::now(), seeds.end - seeds.start);
    for (i, seed) in seeds.enumerate() {
        let episode = Episode::new(seed, None)?;
        let mut planner =
            DaggerPlanner::new(&pipeline, ExpertPlanner::new(&episode), teacher_share, seed)?;
        let record = run_episode(&episode, &mut planner, &opts)?;
        parts.extend(planner.items()?);
        if (i + 1) % 25 == 0 || i as u64 + 1 == total {
            eprintln!(
                "tune-planner: {} / {total} episodes ({:?} last), {} states, {:.0} s",
                i + 1,
                record.end,
                parts.iter().map(PlannerItems::len).sum::<usize>(),
                start.elapsed().as_secs_f64()
            );
        }
    }
    PlannerItems::cat(&parts.iter().collect::<Vec<_>>())
}

/// The first training seed of the open-loop sequences mixed into the tuning (past any
/// `--seeds` range one would drive).
const EXPERT_SEEDS_START: u64 = 700_000;

/// The open-loop sequences' items under the base model, one set per ego-status input of
/// `inputs`, each rendered once into `out`.
fn expert_sets(
    base: &Path,
    out: &Path,
    count: u64,
    inputs: &[EgoStatusInput],
) -> Result<Vec<PlannerItems>> {
    if count == 0 {
        return Ok(Vec::new());
    }
    let path = |input: EgoStatusInput| match input {
        EgoStatusInput::Recorded => out.join("expert-items.safetensors"),
        other => out.join(format!("expert-items-{}.safetensors", other.name())),
    };
    let missing: Vec<EgoStatusInput> = inputs
        .iter()
        .copied()
        .filter(|&input| !path(input).is_file())
        .collect();
    if !missing.is_empty() {
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        let t = Instant::now();
        let pipeline = Pipeline::new(load_model(Some(base), &Device::Cpu, Compute::F32)?);
        let seeds = EXPERT_SEEDS_START..EXPERT_SEEDS_START + count;
        let sets = unidwm::drive::dagger::expert_items(&pipeline, seeds, &missing)?;
        for (input, items) in missing.iter().zip(&sets) {
            items.save(&path(*input))?;
        }
        eprintln!(
            "tune-planner: {count} open-loop sequences encoded in {:.0} s",
            t.elapsed().as_secs_f64()
        );
    }
    inputs
        .iter()
        .map(|&input| PlannerItems::load(&path(input), &Device::Cpu))
        .collect()
}

/// The closed-loop states and the open-loop sets, weighted so that the open-loop sets together
/// make `expert_share` of a batch (the closed-loop states all of it without them).
fn weighted_sets<'a>(
    closed_loop: &'a PlannerItems,
    expert: &'a [PlannerItems],
    expert_share: f64,
) -> Vec<(&'a PlannerItems, f64)> {
    if expert.is_empty() {
        return vec![(closed_loop, 1.0)];
    }
    let each = expert_share / expert.len() as f64;
    std::iter::once((closed_loop, 1.0 - expert_share))
        .chain(expert.iter().map(|set| (set, each)))
        .collect()
}

pub fn run(args: TunePlannerArgs) -> Result<()> {
    let seeds = parse_seed_range("--seeds", &args.seeds)?;
    check_args(&args, &seeds)?;
    let base = match &args.model {
        Some(dir) => dir.clone(),
        None => embedded_model_dir()?,
    };
    let tuning = PlannerTuning {
        steps: args.steps,
        batch: args.batch,
        lr: args.lr,
        seed: 0x7475_6e65,
    };
    let mut inputs = vec![EgoStatusInput::Recorded];
    if args.steady_status {
        inputs.push(EgoStatusInput::Steady);
    }
    let expert = expert_sets(&base, &args.out, args.expert_sequences, &inputs)?;
    let mut driver = base.clone();
    let mut all: Vec<PlannerItems> = Vec::new();
    for (round, seeds) in round_seeds(&seeds, args.rounds).into_iter().enumerate() {
        let dir = args.out.join(format!("round-{round}"));
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        let items_path = dir.join("items.safetensors");
        let items = if items_path.is_file() {
            PlannerItems::load(&items_path, &Device::Cpu)?
        } else {
            let share = args.teacher_share * 0.5f64.powi(round as i32);
            let items = collect(&driver, seeds, share)?;
            items.save(&items_path)?;
            items
        };
        all.push(items);
        let model = dir.join("model");
        if !model.join("config.json").is_file() {
            let items = PlannerItems::cat(&all.iter().collect::<Vec<_>>())?;
            let sets = weighted_sets(&items, &expert, args.expert_share);
            let t = Instant::now();
            let losses = tune_planner(&base, &model, &sets, &tuning, &Device::Cpu)?;
            let mean = |s: &[f32]| s.iter().sum::<f32>() / s.len().max(1) as f32;
            let tenth = (losses.len() / 10).max(1);
            eprintln!(
                "tune-planner: round {round} tuned on {} closed-loop states and {} sequences in \
                 {:.0} s, loss {:.4} -> {:.4}",
                items.len(),
                expert.iter().map(PlannerItems::len).sum::<usize>(),
                t.elapsed().as_secs_f64(),
                mean(&losses[..tenth]),
                mean(&losses[losses.len() - tenth..])
            );
        }
        driver = model;
    }
    println!("{}", serde_json::json!({ "model": driver }));
    Ok(())
}
