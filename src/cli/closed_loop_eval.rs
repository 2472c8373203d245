//! `unidwm eval --closed-loop`: every chosen planner drives the episode of every seed; prints
//! one Markdown table (the mean of each term per planner, collision and off-road rates, and
//! the open-loop PDM score of the same planners' first plans) and writes every row as JSON
//! with `--json`.

use std::ops::Range;
use std::path::Path;
use std::time::Instant;

use super::drive_planners::{PlannerKind, PlannerSet, PlannerSetup};
use unidwm::{Error, Result};
use unidwm_eval::closed_loop::{
    collision_table, markdown_table, run_episode, ClosedLoopAccumulator, ClosedLoopRow,
    EpisodeOptions,
};
use unidwm_sim::{Episode, CLOSED_LOOP_DEV_SEEDS, CLOSED_LOOP_TEST_SEEDS};

/// What a closed-loop evaluation runs.
pub struct ClosedLoopRun<'a> {
    pub seeds: Range<u64>,
    pub planners: &'a [PlannerKind],
    pub setup: PlannerSetup<'a>,
    pub json: Option<&'a Path>,
}

/// The seeds must lie in one closed-loop range: development seeds for choices, test seeds for
/// the figures; no other seeds (training and open-loop seeds have other uses).
fn check_seeds(seeds: &Range<u64>) -> Result<()> {
    let inside = |r: &Range<u64>| seeds.start >= r.start && seeds.end <= r.end;
    if seeds.is_empty() || !(inside(&CLOSED_LOOP_DEV_SEEDS) || inside(&CLOSED_LOOP_TEST_SEEDS)) {
        return Err(Error::invalid(format!(
            "--seeds {}..{}: a closed-loop evaluation takes seeds inside the development range \
             {}..{} (for choices) or the test range {}..{} (for the figures, once)",
            seeds.start,
            seeds.end,
            CLOSED_LOOP_DEV_SEEDS.start,
            CLOSED_LOOP_DEV_SEEDS.end,
            CLOSED_LOOP_TEST_SEEDS.start,
            CLOSED_LOOP_TEST_SEEDS.end
        )));
    }
    Ok(())
}

pub fn run(run: ClosedLoopRun<'_>) -> Result<()> {
    check_seeds(&run.seeds)?;
    let start = Instant::now();
    let planners = PlannerSet::build(&run.setup)?;
    let opts = EpisodeOptions::default();
    let mut rows: Vec<ClosedLoopAccumulator> = run
        .planners
        .iter()
        .map(|k| ClosedLoopAccumulator::new(k.name()))
        .collect();
    let total = run.seeds.end - run.seeds.start;
    for (i, seed) in run.seeds.clone().enumerate() {
        let episode = Episode::new(seed, None)?;
        let mut line = format!("closed loop: seed {seed} ({}/{total})", i + 1);
        for (kind, row) in run.planners.iter().zip(&mut rows) {
            let t = Instant::now();
            let record = {
                let mut planner = planners.planner(*kind, &episode)?;
                run_episode(&episode, planner.as_mut(), &opts)?
            };
            row.add(&record)?;
            line += &format!(
                ", {} {:.3} {:?} {:.1} s",
                kind.name(),
                record.scores.composite,
                record.end,
                t.elapsed().as_secs_f64()
            );
        }
        eprintln!("{line}");
    }
    let rows: Vec<ClosedLoopRow> = rows.iter().map(ClosedLoopAccumulator::row).collect();
    eprintln!(
        "closed loop: {total} seeds in {:.1} s",
        start.elapsed().as_secs_f64()
    );
    println!(
        "seeds {}..{}, {} plans of 0.5 s\n",
        run.seeds.start, run.seeds.end, opts.steps
    );
    print!("{}", markdown_table(&rows));
    println!("\nAt-fault collisions by what was hit (shares of the episodes):\n");
    print!("{}", collision_table(&rows));
    if let Some(path) = run.json {
        let json = serde_json::json!({"seeds": [run.seeds.start, run.seeds.end], "rows": rows});
        std::fs::write(path, json.to_string()).map_err(|e| Error::io(path, e))?;
    }
    Ok(())
}
