//! What a run reports: each step's losses on a progress bar or in the log, and each part of a
//! stage's first and last losses and its time.

use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use unidwm_core::error::{Error, Result};

use crate::objective::Objective;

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
pub(crate) struct LossWindows {
    pub(crate) objective: Objective,
    window: usize,
    pub(crate) steps: usize,
    first: Vec<f32>,
    last: std::collections::VecDeque<f32>,
    started: Instant,
    /// Seconds earlier invocations ran of the part.
    earlier_seconds: f64,
}

impl LossWindows {
    /// `started`: when the part's time begins (a stage's first part counts its data's set-up).
    pub(crate) fn new(
        objective: Objective,
        steps: usize,
        started: Instant,
        earlier_seconds: f64,
    ) -> Self {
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

    pub(crate) fn total_seconds(&self) -> f64 {
        self.earlier_seconds + self.started.elapsed().as_secs_f64()
    }

    pub(crate) fn push(&mut self, loss: f32) {
        self.steps += 1;
        if self.first.len() < self.window {
            self.first.push(loss);
        }
        self.last.push_back(loss);
        if self.last.len() > self.window {
            self.last.pop_front();
        }
    }

    pub(crate) fn report(self, stage: usize) -> StageReport {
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

/// How a stage's steps are shown: on a progress bar, or (without one) in a log line every 50
/// steps and at the last.
pub(crate) struct StageProgress {
    pub(crate) bar: ProgressBar,
    /// Whether steps are logged (no progress bar is shown).
    log: bool,
    stage: usize,
    total: usize,
    /// When the stage began in this invocation.
    pub(crate) started: Instant,
}

impl StageProgress {
    /// The display of `stage`'s `total` steps, resumed at `first_step`; `progress`: show a
    /// bar, else log.
    pub(crate) fn new(
        progress: bool,
        stage: usize,
        total: usize,
        first_step: usize,
    ) -> Result<Self> {
        let bar = if progress {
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
        Ok(Self {
            bar,
            log: !progress,
            stage,
            total,
            started: Instant::now(),
        })
    }

    /// Shows that `step` ended with loss `value` and its `parts`.
    pub(crate) fn step_done(&self, step: usize, value: f32, parts: &[(&'static str, f32)]) {
        let (stage, total) = (self.stage, self.total);
        let msg: Vec<String> = parts.iter().map(|(k, v)| format!("{k} {v:.4}")).collect();
        self.bar
            .set_message(format!("loss {value:.4} ({})", msg.join(", ")));
        self.bar.inc(1);
        if self.log && (step.is_multiple_of(50) || step + 1 == total) {
            eprintln!(
                "stage {stage} step {}/{total} loss {value:.4} ({}) {:.1}s",
                step + 1,
                msg.join(", "),
                self.started.elapsed().as_secs_f64()
            );
        }
    }
}
