//! Checkpoints and resuming: `checkpoint/` holds the weights, the optimisers' moments mid-stage,
//! the DiTs' moving averages and where training stands, so an interrupted run resumes where it
//! stopped.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use unidwm_core::error::{Error, Result};
use unidwm_models::world_model::{write_json, Component, StaticEncoderArch};

use crate::objective::{first_stage, Objective};
use crate::params::{AdamW, Params};
use crate::schedule::StagePlan;
use crate::trainer::Trainer;

/// Where training stands, in `checkpoint/state.json`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub(crate) struct TrainState {
    pub(crate) stage: usize,
    pub(crate) step: usize,
}

/// `checkpoint/state.json`: where training stands, and how long each part of a stage has run
/// up to there over every invocation of the run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct StateFile {
    #[serde(flatten)]
    pub(crate) at: TrainState,
    /// Seconds per part (`"stage/objective"`, see [`part_key`]); checkpoints written before it
    /// was kept have none.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub(crate) seconds: BTreeMap<String, f64>,
}

/// The key of a part of a stage in [`StateFile::seconds`].
pub(crate) fn part_key(stage: usize, objective: Objective) -> String {
    format!("{stage}/{}", objective.name())
}

pub(crate) fn read_state(dir: &Path) -> Result<Option<StateFile>> {
    let path = dir.join("checkpoint").join("state.json");
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| Error::config(&path, format!("invalid training state ({e})")))
}

/// Whether training of `name` has begun at `state` (so its checkpoint holds trained values).
fn started(component: Component, state: TrainState) -> bool {
    let first = first_stage(component);
    state.stage > first || (state.stage == first && state.step > 0)
}

/// Whether `loaded` has exactly the tensors of `built`, shape for shape.
fn same_shapes(loaded: &Params, built: &Params) -> std::result::Result<(), String> {
    let shapes = |p: &Params| -> std::collections::BTreeMap<String, Vec<usize>> {
        p.vars()
            .map(|(name, v)| (name.clone(), v.as_tensor().dims().to_vec()))
            .collect()
    };
    let (loaded, built) = (shapes(loaded), shapes(built));
    for (name, dims) in &built {
        match loaded.get(name) {
            None => return Err(format!("`{name}` is missing")),
            Some(d) if d != dims => {
                return Err(format!(
                    "`{name}` has shape {d:?}, this run builds {dims:?}"
                ))
            }
            Some(_) => {}
        }
    }
    match loaded.keys().find(|k| !built.contains_key(*k)) {
        Some(extra) => Err(format!("`{extra}` is not part of this run's model")),
        None => Ok(()),
    }
}

impl Trainer {
    pub(crate) fn checkpoint_dir(&self) -> PathBuf {
        self.opts.out.join("checkpoint")
    }

    pub(crate) fn load_checkpoint(&mut self, state: TrainState) -> Result<()> {
        let dir = self.checkpoint_dir();
        self.static_params = Params::load(&dir.join("static_encoder.safetensors"), &self.device)?;
        // Written with every checkpoint (before stage 1 with the scaling factor still 1);
        // earlier runs wrote it from stage 1 on.
        if state.stage >= 1 || dir.join("static_config.json").is_file() {
            self.load_static_config()?;
        }
        for (c, p) in &mut self.world {
            // Components not trained yet keep their fresh initialisation.
            if started(*c, state) {
                let path = dir.join(format!("{}.safetensors", c.name()));
                let loaded = Params::load(&path, &self.device)?;
                same_shapes(&loaded, p).map_err(|e| {
                    Error::config(
                        &path,
                        format!(
                            "{e}: the checkpoint was trained with other options (resume with \
                             the same preset, --static-encoder-config and --static-token-patch)"
                        ),
                    )
                })?;
                *p = loaded;
            }
        }
        if state.stage == 2 && state.step > 0 {
            self.averages = self.build_averages(|decay, c, _| {
                let path = self.average_path(decay, c);
                if !path.is_file() {
                    return Err(Error::config(
                        &path,
                        format!(
                            "the checkpoint keeps no average of decay {decay} (resume with the \
                             --ema-decay the run started with)"
                        ),
                    ));
                }
                Params::load(&path, &self.device)
            })?;
        }
        Ok(())
    }

    /// Where the checkpoint keeps component `c`'s moving average of decay `decay`.
    fn average_path(&self, decay: f64, c: Component) -> PathBuf {
        self.checkpoint_dir()
            .join(format!("ema-{decay}"))
            .join(format!("{}.safetensors", c.name()))
    }

    /// Where optimiser `index` of `stage` keeps its state mid-stage.
    fn optimizer_path(&self, stage: usize, index: usize) -> PathBuf {
        let suffix = if index == 0 {
            String::new()
        } else {
            format!(".{index}")
        };
        self.checkpoint_dir()
            .join(format!("optimizer_stage{stage}{suffix}.safetensors"))
    }

    pub(crate) fn save_checkpoint(&self, state: TrainState, opts: &[AdamW]) -> Result<()> {
        let dir = self.checkpoint_dir();
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        self.static_params
            .save(&dir.join("static_encoder.safetensors"))?;
        for (c, p) in &self.world {
            if started(*c, state) {
                p.save(&dir.join(format!("{}.safetensors", c.name())))?;
            }
        }
        // Mid-stage only: a stage that finished (the state is the next stage's step 0) needs no
        // optimiser state to resume.
        let mid_stage = state.step > 0;
        let stage = if mid_stage {
            state.stage
        } else {
            state.stage.saturating_sub(1)
        };
        for (index, opt) in opts.iter().enumerate() {
            let opt_path = self.optimizer_path(stage, index);
            if mid_stage {
                opt.save(&opt_path)?;
            } else if opt_path.exists() {
                std::fs::remove_file(&opt_path).map_err(|e| Error::io(&opt_path, e))?;
            }
        }
        for (decay, averages) in self.opts.ema_decays.iter().zip(&self.averages) {
            for (c, avg) in averages {
                let path = self.average_path(*decay, *c);
                let parent = path.parent().expect("a checkpoint file has a directory");
                std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
                avg.save(&path)?;
            }
        }
        write_json(&dir.join("static_config.json"), &self.arch.hf_config())?;
        // Written last: a checkpoint is complete once its state says so.
        let file = StateFile {
            at: state,
            seconds: self.part_seconds.clone(),
        };
        write_json(&dir.join("state.json"), &file)
    }

    /// Adopts the calibrated static encoder config of the checkpoint, which must be the
    /// architecture this trainer was built with (the world components are sized for it).
    fn load_static_config(&mut self) -> Result<()> {
        let path = self.checkpoint_dir().join("static_config.json");
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| Error::config(&path, e.to_string()))?;
        let saved = StaticEncoderArch::from_json(value).map_err(|e| Error::config(&path, e))?;
        let layout = |arch: &StaticEncoderArch| {
            let mut v = arch.hf_config();
            v["scaling_factor"] = serde_json::Value::Null;
            v
        };
        if layout(&saved) != layout(&self.arch) {
            return Err(Error::config(
                &path,
                "the checkpoint's static encoder differs from this run's (resume with the same \
                 --static-encoder-config)",
            ));
        }
        self.arch = saved;
        Ok(())
    }

    /// The optimisers `plan`'s stage starts at `first_step` with: at a resumed stage's step,
    /// those of the checkpoint.
    pub(crate) fn resumed_optimizers(
        &self,
        plan: &StagePlan,
        first_step: usize,
    ) -> Result<Vec<AdamW>> {
        let mut opts = self.optimizers_for(plan.objective_at(first_step))?;
        // The refinement starts its own optimiser; a checkpoint taken just before it holds
        // the joint one's state.
        let starts_refinement = plan.starts_refinement(first_step);
        if first_step > 0 && !starts_refinement {
            for (index, opt) in opts.iter_mut().enumerate() {
                opt.load(&self.optimizer_path(plan.stage, index))?;
            }
        }
        Ok(opts)
    }
}
