//! The moving averages of the DiTs' weights kept through stage 2: the model is written with the
//! first one's, and the frame refinement restarts from it.

use unidwm_core::error::{Error, Result};
use unidwm_models::world_model::Component;

use crate::objective::Objective;
use crate::params::{self, Params};
use crate::trainer::Trainer;

impl Trainer {
    /// One moving average per decay of `opts.ema_decays` and DiT, each made by `average`
    /// from the decay, the DiT and its weights: loaded on resume, copied when stage 2 starts.
    pub(crate) fn build_averages(
        &self,
        average: impl Fn(f64, Component, &Params) -> Result<Params>,
    ) -> Result<Vec<Vec<(Component, Params)>>> {
        self.opts
            .ema_decays
            .iter()
            .map(|&decay| {
                self.dits()
                    .map(|(c, p)| Ok((c, average(decay, c, p)?)))
                    .collect::<Result<Vec<_>>>()
            })
            .collect()
    }

    /// One update of the moving averages of the DiTs that `objective` trains, after stage-2
    /// step `step` (the first step starts them from the weights as they are).
    pub(crate) fn update_averages(&mut self, step: usize, objective: Objective) -> Result<()> {
        if self.averages.len() != self.opts.ema_decays.len() {
            self.averages = self.build_averages(|_, _, weights| weights.deep_copy())?;
        }
        for (decay, averages) in self.opts.ema_decays.iter().zip(&self.averages) {
            let d = params::ema_decay_at(*decay, step);
            for (c, avg) in averages.iter().filter(|(c, _)| objective.trains(*c)) {
                avg.average_towards(self.params(*c), d)?;
            }
        }
        Ok(())
    }

    /// The frame refinement fine-tunes the weights the model would ship: the frame DiT's first
    /// moving average (nothing to do when no average is kept).
    pub(crate) fn restart_frame_dit_from_average(&self) -> Result<()> {
        let Some(averages) = self.averages.first() else {
            return Ok(());
        };
        let component = Component::FrameDit;
        let average = averages
            .iter()
            .find(|(c, _)| *c == component)
            .map(|(_, avg)| avg)
            .ok_or_else(|| Error::internal("stage 2 keeps no average of the frame DiT"))?;
        self.params(component).assign(average)
    }
}
