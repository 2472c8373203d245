//! Closed-loop scores over many episodes, per planner: the mean of every term, how often an
//! episode ended on an at-fault collision or off the road, and beside them the open-loop PDM
//! score of the same planner's first plan (at t = 0 the planner has seen exactly the seed's
//! open-loop history, so that plan is the seed's open-loop plan, scored as `unidwm eval` does).

use std::collections::BTreeMap;

use serde::Serialize;

use super::{CollisionKind, EpisodeEnd, EpisodeRecord, PLAN_INTERVAL_S};
use crate::pdm::score_plan;
use unidwm_core::error::{Error, Result};
use unidwm_sim::Truth;

/// The means of one planner over its episodes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClosedLoopRow {
    pub planner: String,
    pub episodes: usize,
    pub composite: f64,
    pub no_at_fault_collisions: f64,
    pub drivable_area_compliance: f64,
    pub driving_direction_compliance: f64,
    pub making_progress: f64,
    pub ego_progress: f64,
    pub time_to_collision: f64,
    pub speed_limit_compliance: f64,
    pub comfort: f64,
    /// Shares of episodes that ended on an at-fault collision, and off the drivable area.
    pub collision_rate: f64,
    pub off_road_rate: f64,
    /// The open-loop PDM score of the planner's first plan of each episode.
    pub open_loop_pdms: f64,
    /// Episodes that ended on an at-fault collision, by its kind.
    pub collisions_by_kind: BTreeMap<CollisionKind, usize>,
}

/// Sums of one planner's episodes.
#[derive(Debug, Clone, Default)]
pub struct ClosedLoopAccumulator {
    planner: String,
    sums: [f64; 12],
    episodes: usize,
    collisions: BTreeMap<CollisionKind, usize>,
}

impl ClosedLoopAccumulator {
    pub fn new(planner: &str) -> Self {
        Self {
            planner: planner.to_string(),
            ..Self::default()
        }
    }

    /// Adds an episode of this planner.
    pub fn add(&mut self, record: &EpisodeRecord) -> Result<()> {
        if record.planner != self.planner {
            return Err(Error::internal(format!(
                "closed loop: an episode of {} in the {} row",
                record.planner, self.planner
            )));
        }
        let s = &record.scores;
        let values = [
            s.composite,
            s.no_at_fault_collisions,
            s.drivable_area_compliance,
            s.driving_direction_compliance,
            s.making_progress,
            s.ego_progress,
            s.time_to_collision,
            s.speed_limit_compliance,
            s.comfort,
            f64::from(u8::from(record.end == EpisodeEnd::AtFaultCollision)),
            f64::from(u8::from(record.end == EpisodeEnd::OffRoad)),
            open_loop_pdms(record)?,
        ];
        for (sum, v) in self.sums.iter_mut().zip(values) {
            *sum += v;
        }
        if let Some(c) = &record.collision {
            *self.collisions.entry(c.kind).or_default() += 1;
        }
        self.episodes += 1;
        Ok(())
    }

    pub fn row(&self) -> ClosedLoopRow {
        let m = |i: usize| self.sums[i] / self.episodes.max(1) as f64;
        ClosedLoopRow {
            planner: self.planner.clone(),
            episodes: self.episodes,
            composite: m(0),
            no_at_fault_collisions: m(1),
            drivable_area_compliance: m(2),
            driving_direction_compliance: m(3),
            making_progress: m(4),
            ego_progress: m(5),
            time_to_collision: m(6),
            speed_limit_compliance: m(7),
            comfort: m(8),
            collision_rate: m(9),
            off_road_rate: m(10),
            open_loop_pdms: m(11),
            collisions_by_kind: self.collisions.clone(),
        }
    }
}

/// The open-loop PDM score of an episode's first plan, in the seed's open-loop world.
pub fn open_loop_pdms(record: &EpisodeRecord) -> Result<f64> {
    let first = record
        .steps
        .first()
        .ok_or_else(|| Error::internal("closed loop: an episode without a plan"))?;
    let truth = Truth::new(record.seed, None)?;
    Ok(f64::from(
        score_plan(&truth, &first.plan, PLAN_INTERVAL_S)?.pdms,
    ))
}

/// The rows as a Markdown table.
pub fn markdown_table(rows: &[ClosedLoopRow]) -> String {
    let mut out = String::from(
        "| planner | episodes | composite | NC | DAC | DDC | MP | EP | TTC | SL | C | \
         collisions | off road | open-loop PDMS |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} \
             | {:.0}% | {:.0}% | {:.3} |\n",
            r.planner,
            r.episodes,
            r.composite,
            r.no_at_fault_collisions,
            r.drivable_area_compliance,
            r.driving_direction_compliance,
            r.making_progress,
            r.ego_progress,
            r.time_to_collision,
            r.speed_limit_compliance,
            r.comfort,
            100.0 * r.collision_rate,
            100.0 * r.off_road_rate,
            r.open_loop_pdms
        ));
    }
    out
}

/// The at-fault collisions of each row by kind ([`CollisionKind`]), as shares of its episodes,
/// as a Markdown table.
pub fn collision_table(rows: &[ClosedLoopRow]) -> String {
    let mut out = String::from("| planner | collisions |");
    for kind in CollisionKind::ALL {
        out.push_str(&format!(" {} |", kind.name()));
    }
    out.push_str(&format!(
        "\n|---|---|{}\n",
        "---|".repeat(CollisionKind::ALL.len())
    ));
    for r in rows {
        let share = |n: usize| 100.0 * n as f64 / r.episodes.max(1) as f64;
        let total: usize = r.collisions_by_kind.values().sum();
        out.push_str(&format!("| {} | {:.0}% |", r.planner, share(total)));
        for kind in CollisionKind::ALL {
            let n = r.collisions_by_kind.get(&kind).copied().unwrap_or(0);
            out.push_str(&format!(" {:.0}% |", share(n)));
        }
        out.push('\n');
    }
    out
}
