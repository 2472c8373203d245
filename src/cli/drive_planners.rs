//! The planners `unidwm drive` and `unidwm eval --closed-loop` put in the loop, by name, and
//! what they need built once for many episodes (the model, the trained Ego-MLP).

use std::path::Path;
use std::str::FromStr;

use unidwm::drive::{GrpcPlanner, InProcessModel, ServerPlanner, ServerUrl};
use unidwm::{Error, Result};
use unidwm_eval::baselines::EgoMlp;
use unidwm_eval::closed_loop::{
    ConstantVelocityPlanner, EgoMlpPlanner, ExpertPlanner, Planner, ReferencePlanner,
};
use unidwm_eval::{train_ego_mlp, EvalOptions};
use unidwm_kernels::precision::Compute;
use unidwm_sim::Episode;

/// A planner by its name on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlannerKind {
    Model,
    ConstantVelocity,
    EgoMlp,
    Reference,
    Expert,
}

pub const ALL_PLANNERS: [PlannerKind; 5] = [
    PlannerKind::Model,
    PlannerKind::ConstantVelocity,
    PlannerKind::EgoMlp,
    PlannerKind::Reference,
    PlannerKind::Expert,
];

impl PlannerKind {
    pub fn name(self) -> &'static str {
        match self {
            PlannerKind::Model => "model",
            PlannerKind::ConstantVelocity => "constant-velocity",
            PlannerKind::EgoMlp => "ego-mlp",
            PlannerKind::Reference => "reference",
            PlannerKind::Expert => "expert",
        }
    }
}

impl FromStr for PlannerKind {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        ALL_PLANNERS
            .into_iter()
            .find(|p| p.name() == s.trim())
            .ok_or_else(|| {
                Error::invalid(format!(
                    "--planner {s}: unknown planner (expected model, constant-velocity, \
                     ego-mlp, reference or expert)"
                ))
            })
    }
}

/// A comma-separated list of planners, each once.
pub fn parse_planners(s: &str) -> Result<Vec<PlannerKind>> {
    let mut kinds = Vec::new();
    for name in s.split(',') {
        let kind: PlannerKind = name.parse()?;
        if kinds.contains(&kind) {
            return Err(Error::invalid(format!(
                "--planners {s}: {} is named twice",
                kind.name()
            )));
        }
        kinds.push(kind);
    }
    Ok(kinds)
}

/// Where the model plans.
pub enum ModelSource {
    InProcess(Box<InProcessModel>),
    Server {
        url: ServerUrl,
        api_key: Option<String>,
    },
}

/// What the planners of a run need, built once: the model (when it plans) and the Ego-MLP
/// (when it plans, trained on the open-loop eval's training seeds, never on closed-loop ones).
pub struct PlannerSet {
    model: Option<ModelSource>,
    ego_mlp: Option<EgoMlp>,
}

/// How to build a [`PlannerSet`].
pub struct PlannerSetup<'a> {
    pub kinds: &'a [PlannerKind],
    pub model_dir: Option<&'a Path>,
    pub server: Option<&'a str>,
    pub api_key: Option<&'a str>,
    pub compute: Compute,
    pub ego_mlp: EvalOptions,
}

impl PlannerSet {
    pub fn build(setup: &PlannerSetup<'_>) -> Result<Self> {
        let model = if !setup.kinds.contains(&PlannerKind::Model) {
            None
        } else if let Some(url) = setup.server {
            Some(ModelSource::Server {
                url: ServerUrl::parse(url)?,
                api_key: setup.api_key.map(str::to_string),
            })
        } else {
            let model = InProcessModel::load(setup.model_dir, setup.compute)?;
            Some(ModelSource::InProcess(Box::new(model)))
        };
        let ego_mlp = if setup.kinds.contains(&PlannerKind::EgoMlp) {
            Some(train_ego_mlp(&setup.ego_mlp, &|m: String| {
                eprintln!("{m}")
            })?)
        } else {
            None
        };
        Ok(Self { model, ego_mlp })
    }

    /// A fresh planner of `kind` for one episode of `episode`.
    pub fn planner<'a>(
        &'a self,
        kind: PlannerKind,
        episode: &'a Episode,
    ) -> Result<Box<dyn Planner + 'a>> {
        let missing = || Error::internal(format!("the {} planner was not built", kind.name()));
        Ok(match kind {
            PlannerKind::ConstantVelocity => Box::new(ConstantVelocityPlanner),
            PlannerKind::Reference => Box::new(ReferencePlanner::new(episode)),
            PlannerKind::Expert => Box::new(ExpertPlanner::new(episode)),
            PlannerKind::EgoMlp => Box::new(EgoMlpPlanner::new(
                self.ego_mlp.as_ref().ok_or_else(missing)?,
            )),
            PlannerKind::Model => match self.model.as_ref().ok_or_else(missing)? {
                ModelSource::InProcess(model) => Box::new(model.planner()?),
                ModelSource::Server {
                    url: ServerUrl::Http(base),
                    api_key,
                } => Box::new(ServerPlanner::connect(base, api_key.as_deref())?),
                ModelSource::Server {
                    url: ServerUrl::Grpc(endpoint),
                    api_key,
                } => Box::new(GrpcPlanner::connect(endpoint, api_key.as_deref())?),
            },
        })
    }
}
