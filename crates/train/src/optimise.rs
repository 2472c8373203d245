//! Optimisation: the optimisers of each stage and refinement, and one optimiser step on a loss.

use candle_core::{Device, Tensor};

use unidwm_core::error::{Error, Result};

use crate::data::Batch;
use crate::objective::{first_stage, Objective};
use crate::params::{AdamW, AdamWConfig, Params};
use crate::progress::StepLosses;
use crate::schedule::learning_rate;
use crate::trainer::Trainer;

/// The total of the named losses, with their values.
pub(crate) fn total_of(
    parts: Vec<(&'static str, Tensor)>,
) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
    let device = parts
        .first()
        .map_or(Device::Cpu, |(_, t)| t.device().clone());
    let mut total = Tensor::zeros((), candle_core::DType::F32, &device)?;
    let mut values = Vec::with_capacity(parts.len());
    for (name, t) in &parts {
        total = total.broadcast_add(t)?;
        values.push((*name, t.to_scalar::<f32>()?));
    }
    Ok((total, values))
}

impl Trainer {
    /// The optimisers of `stage`: one over its trainable components, except in stage 2, where
    /// each DiT has its own (the trajectory DiT takes more updates, each with its own step count
    /// for Adam's bias correction and its own gradient clipping).
    pub(crate) fn optimizers(&self, stage: usize) -> Result<Vec<AdamW>> {
        let cfg = AdamWConfig {
            lr: self.opts.lr[stage],
            ..AdamWConfig::default()
        };
        if stage == 0 {
            return Ok(vec![AdamW::new(
                cfg,
                &[("static_encoder", &self.static_params)],
            )?]);
        }
        let trainable: Vec<(&str, &Params)> = self
            .world
            .iter()
            .filter(|(c, _)| first_stage(*c) == stage)
            .map(|(c, p)| (c.name(), p))
            .collect();
        if stage == 2 {
            return trainable
                .iter()
                .map(|component| AdamW::new(cfg, std::slice::from_ref(component)))
                .collect();
        }
        Ok(vec![AdamW::new(cfg, &trainable)?])
    }

    /// The optimisers of `objective`: a refinement's holds its one component alone.
    pub(crate) fn optimizers_for(&self, objective: Objective) -> Result<Vec<AdamW>> {
        let Some(component) = objective.refined_component() else {
            return self.optimizers(objective.stage());
        };
        let cfg = AdamWConfig {
            lr: self.refine_lr(objective),
            ..AdamWConfig::default()
        };
        Ok(vec![AdamW::new(
            cfg,
            &[(component.name(), self.params(component))],
        )?])
    }

    /// One optimiser step of `objective` on `batch`; returns the loss and its parts.
    pub(crate) fn optimise(
        &self,
        opts: &mut [AdamW],
        batch: &Batch,
        objective: Objective,
        lr: f64,
        seed: u64,
    ) -> Result<(f32, Vec<(&'static str, f32)>)> {
        self.optimise_with(opts, objective.stage(), lr, || match objective {
            Objective::Autoencoder => self.autoencoder_loss(batch),
            _ => self.world_loss(batch, objective, seed),
        })
    }

    /// One step of each optimiser in `opts` on the loss `loss` computes (each updates the
    /// parameters it holds).
    pub(crate) fn optimise_with(
        &self,
        opts: &mut [AdamW],
        stage: usize,
        lr: f64,
        loss: impl FnOnce() -> Result<(Tensor, Vec<(&'static str, f32)>)>,
    ) -> Result<(f32, Vec<(&'static str, f32)>)> {
        let (loss, parts) = loss()?;
        let value = loss.to_scalar::<f32>()?;
        if !value.is_finite() {
            return Err(Error::internal(format!(
                "stage {stage} step {}: the loss is not finite ({parts:?})",
                opts.first().map_or(0, |o| o.step) + 1
            )));
        }
        let grads = loss.backward()?;
        for opt in opts {
            opt.step(&grads, lr)?;
        }
        Ok((value, parts))
    }

    /// `steps` optimiser steps of `stage` on one fixed batch (with fixed noise, and the
    /// training schedule's warm-up); returns the losses of each. For tests: fitting one batch
    /// must lower its loss.
    pub fn fit_batch(
        &mut self,
        batch: &Batch,
        stage: usize,
        steps: usize,
        lr: f64,
    ) -> Result<Vec<StepLosses>> {
        let mut opts = self.optimizers(stage)?;
        (0..steps)
            .map(|k| {
                let lr = learning_rate(lr, k, steps);
                let (total, parts) =
                    self.optimise(&mut opts, batch, Objective::of_stage(stage), lr, 0)?;
                Ok(StepLosses { total, parts })
            })
            .collect()
    }
}
