//! A scenario's route as the ego drives it: the path and its roads, the junction, the lead
//! vehicle's speed profile, the other movers, the target speed and where the history ends.
//! Sampled by [`super::ego`], driven by the expert's law ([`super::expert`]).

use super::road::{Path, Roads};
use super::scenario::Scenario;
use unidwm_core::domain::DrivingCommand;

#[derive(Debug, Clone, Copy)]
pub(crate) struct Lead {
    pub s0: f64,
    pub v0: f64,
    pub t_brake: f64,
    pub decel: f64,
    pub v_final: f64,
}

impl Lead {
    pub(crate) fn speed(&self, t: f64) -> f64 {
        if t < self.t_brake {
            self.v0
        } else {
            (self.v0 - self.decel * (t - self.t_brake)).max(self.v_final)
        }
    }
}

/// Another moving (or waiting) vehicle, which does not interact with the ego.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Mover {
    /// In the oncoming lane of the ego's route, `s_rel` metres ahead of the ego (along its path)
    /// at the last history frame, driving towards it at `v`.
    OnPath { s_rel: f64, v: f64 },
    /// Along a straight lane line through (x, y) in direction (dx, dy), at `q0` metres along it
    /// at the last history frame, at speed `v`.
    OnLine {
        x: f64,
        y: f64,
        dx: f64,
        dy: f64,
        q0: f64,
        v: f64,
    },
}

#[derive(Debug, Clone, Copy)]
pub(crate) struct JunctionInfo {
    pub entry_s: f64,
    pub exit_s: f64,
    pub turn: DrivingCommand,
}

/// Where the history ends: at an arc length, or at a sub-step.
pub(crate) enum Stop {
    AtS(f64),
    AtStep(usize),
}

pub(crate) struct Route {
    pub path: Path,
    pub roads: Roads,
    pub junction: Option<JunctionInfo>,
    pub lead: Option<Lead>,
    pub movers: Vec<Mover>,
    pub scenario: Scenario,
    pub target_speed: f64,
    pub stop: Stop,
}

impl Route {
    /// The command at arc length `s` of the path: the junction's turn from 40 m before its
    /// entry until its exit, straight elsewhere.
    pub fn command_at(&self, s: f64) -> DrivingCommand {
        match self.junction {
            Some(j)
                if j.turn != DrivingCommand::Straight && s <= j.exit_s && j.entry_s - s <= 40.0 =>
            {
                j.turn
            }
            _ => DrivingCommand::Straight,
        }
    }
}
