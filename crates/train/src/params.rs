//! Trainable parameters of one component and the AdamW optimiser that updates them.
//!
//! Models are built from a [`VarBuilder`] over [`Var`]s for every step (construction is cheap and
//! re-derives any prepared weight layout from the current values, so gradients reach the Vars).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use unidwm_models::vars::Vars;

use unidwm_core::error::{Error, Result};
use unidwm_models::weights::WeightRecorder;

/// Named variables of one component, in checkpoint names.
#[derive(Clone)]
pub struct Params {
    vars: BTreeMap<String, Var>,
    device: Device,
}

struct VarBackend {
    vars: BTreeMap<String, Var>,
}

impl SimpleBackend for VarBackend {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        _h: candle_nn::Init,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let var = self.get_unchecked(name, DType::F32, &Device::Cpu)?;
        if var.dims() != s.dims() {
            candle_core::bail!(
                "parameter `{name}` has shape {:?}, the model asks for {:?}",
                var.dims(),
                s.dims()
            );
        }
        Ok(var)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        match self.vars.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("no parameter `{name}`"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars.contains_key(name)
    }
}

impl Params {
    /// Seeded initial values: the tensors `build` asks for, created as
    /// [`WeightRecorder::random`] creates them (the same values `unidwm init` writes).
    pub fn init<T>(
        seed: u64,
        device: &Device,
        build: impl FnOnce(Vars) -> Result<T>,
    ) -> Result<Self> {
        let rec = WeightRecorder::random(seed);
        build(Vars::f32(rec.var_builder(device)))?;
        Self::from_tensors(rec.tensors(), device)
    }

    /// Every tensor becomes a variable of the same name.
    pub(crate) fn from_tensors(
        tensors: impl IntoIterator<Item = (String, Tensor)>,
        device: &Device,
    ) -> Result<Self> {
        let vars = tensors
            .into_iter()
            .map(|(k, t)| Ok((k, Var::from_tensor(&t)?)))
            .collect::<Result<_>>()?;
        Ok(Self {
            vars,
            device: device.clone(),
        })
    }

    /// Sets the variables whose names match to zero (DiT's adaLN-Zero initialisation: every
    /// block starts as the identity and the output at zero).
    pub fn zero_where(&self, matches: impl Fn(&str) -> bool) -> Result<()> {
        for (name, var) in &self.vars {
            if matches(name) {
                var.set(&var.zeros_like()?)?;
            }
        }
        Ok(())
    }

    /// The values of a safetensors file (every tensor becomes a variable).
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        Self::from_tensors(load_tensors(path, device)?, device)
    }

    /// A builder whose tensors are these variables (training runs in f32).
    pub fn var_builder(&self) -> Vars<'static> {
        let backend: Box<dyn SimpleBackend> = Box::new(VarBackend {
            vars: self.vars.clone(),
        });
        Vars::f32(VarBuilder::from_backend(
            backend,
            DType::F32,
            self.device.clone(),
        ))
    }

    /// A builder over detached copies: the component is frozen (no gradients flow into it, and
    /// it runs on the fast inference kernels).
    pub fn frozen_var_builder(&self) -> Result<Vars<'static>> {
        self.frozen_through(|t| Ok(t.clone()))
    }

    /// [`Params::frozen_var_builder`] over the values rounded through `dtype` (the component
    /// as a model packed in `dtype` serves it).
    pub fn frozen_var_builder_rounded(&self, dtype: DType) -> Result<Vars<'static>> {
        self.frozen_through(|t| Ok(t.to_dtype(dtype)?.to_dtype(DType::F32)?))
    }

    /// A builder over `value` of every tensor (values that are not variables: frozen).
    fn frozen_through(&self, value: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Vars<'static>> {
        let tensors = self
            .vars
            .iter()
            // Detached whatever `value` does: a value computed from a variable would carry its
            // graph, so every output of the component would keep its activations for a
            // backward pass (a stage-2 render of 64 sequences held 12 GiB, and grew).
            .map(|(k, v)| Ok((k.clone(), value(v.as_tensor())?.detach())))
            .collect::<Result<HashMap<String, Tensor>>>()?;
        Ok(Vars::f32(VarBuilder::from_tensors(
            tensors,
            DType::F32,
            &self.device,
        )))
    }

    pub fn vars(&self) -> impl Iterator<Item = (&String, &Var)> {
        self.vars.iter()
    }

    /// Independent variables holding the current values (a clone shares the variables).
    pub fn deep_copy(&self) -> Result<Self> {
        let tensors = self
            .vars
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
            .collect::<Result<Vec<_>>>()?;
        Self::from_tensors(tensors, &self.device)
    }

    /// One step of an exponential moving average towards `current`:
    /// `self <- decay * self + (1 - decay) * current`, tensor by tensor.
    pub fn average_towards(&self, current: &Params, decay: f64) -> Result<()> {
        for (name, avg) in &self.vars {
            let Some(now) = current.vars.get(name) else {
                return Err(Error::internal(format!(
                    "the moving average has `{name}`, the component has not"
                )));
            };
            avg.set(&((avg.as_tensor() * decay)? + (now.as_tensor() * (1.0 - decay))?)?)?;
        }
        Ok(())
    }

    /// Sets every variable to `from`'s value (an average of decay 0 is exactly its target).
    pub fn assign(&self, from: &Params) -> Result<()> {
        self.average_towards(from, 0.0)
    }

    pub fn parameter_count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        save_tensors(
            self.vars
                .iter()
                .map(|(k, v)| (k.clone(), v.as_tensor().clone())),
            path,
        )
    }
}

/// The tensors of a safetensors file, or an error naming it.
pub(crate) fn load_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, device)
        .map_err(|e| Error::io(path, std::io::Error::other(e.to_string())))
}

pub(crate) fn save_tensors(
    tensors: impl Iterator<Item = (String, Tensor)>,
    path: &Path,
) -> Result<()> {
    let map: HashMap<String, Tensor> = tensors.collect();
    candle_core::safetensors::save(&map, path)
        .map_err(|e| Error::io(path, std::io::Error::other(e.to_string())))
}

/// The decay of a weight average at its `updates`-th update: `decay`, or less while few
/// updates are in it (`(1 + t) / (10 + t)`), so the untrained first weights fade out quickly.
pub fn ema_decay_at(decay: f64, updates: usize) -> f64 {
    let t = updates as f64;
    decay.min((1.0 + t) / (10.0 + t))
}

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Gradients are scaled down to this global L2 norm when larger.
    pub clip_norm: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-8,
            weight_decay: 0.01,
            clip_norm: 1.0,
        }
    }
}

/// AdamW (decoupled weight decay, bias-corrected moments) over a set of components, with its
/// moments saved alongside the weights so training resumes exactly.
pub struct AdamW {
    cfg: AdamWConfig,
    /// `(name, var, m, v)`; names are `component/tensor`.
    slots: Vec<(String, Var, Tensor, Tensor)>,
    pub step: usize,
}

impl AdamW {
    pub fn new(cfg: AdamWConfig, components: &[(&str, &Params)]) -> Result<Self> {
        let mut slots = Vec::new();
        for (component, params) in components {
            for (name, var) in params.vars() {
                let zeros = var.zeros_like()?;
                slots.push((
                    format!("{component}/{name}"),
                    var.clone(),
                    zeros.clone(),
                    zeros,
                ));
            }
        }
        Ok(Self {
            cfg,
            slots,
            step: 0,
        })
    }

    /// One update at learning rate `lr`; returns the gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<f64> {
        let mut sq = 0f64;
        for (_, var, _, _) in &self.slots {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
            }
        }
        let norm = sq.sqrt();
        if !norm.is_finite() {
            return Err(Error::invalid(format!(
                "non-finite gradient norm at step {}",
                self.step + 1
            )));
        }
        let scale = if norm > self.cfg.clip_norm {
            self.cfg.clip_norm / norm
        } else {
            1.0
        };
        self.step += 1;
        let c = self.cfg;
        let t = self.step as i32;
        let (bc1, bc2) = (1.0 - c.beta1.powi(t), 1.0 - c.beta2.powi(t));
        for (_, var, m, v) in &mut self.slots {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = (g * scale)?;
            *m = ((&*m * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
            *v = ((&*v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let update = ((&*m / bc1)? / ((&*v / bc2)?.sqrt()? + c.eps)?)?;
            let decayed = (var.as_tensor() * (1.0 - lr * c.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?)?;
        }
        Ok(norm)
    }

    /// Saves both moments (`m/...`, `v/...`) and the step count.
    pub fn save(&self, path: &Path) -> Result<()> {
        let step = Tensor::new(&[self.step as u32], &Device::Cpu)?;
        let tensors = self
            .slots
            .iter()
            .flat_map(|(n, _, m, v)| [(format!("m/{n}"), m.clone()), (format!("v/{n}"), v.clone())])
            .chain(std::iter::once(("step".to_string(), step)));
        save_tensors(tensors, path)
    }

    /// Restores moments and step from [`AdamW::save`]; every slot must be present.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let device = self
            .slots
            .first()
            .map(|s| s.1.device().clone())
            .unwrap_or(Device::Cpu);
        let mut tensors = load_tensors(path, &device)?;
        for (name, _, m, v) in &mut self.slots {
            let (Some(tm), Some(tv)) = (
                tensors.remove(&format!("m/{name}")),
                tensors.remove(&format!("v/{name}")),
            ) else {
                return Err(Error::config(
                    path,
                    format!("optimiser state has no moments for `{name}`"),
                ));
            };
            *m = tm;
            *v = tv;
        }
        let step = tensors
            .remove("step")
            .ok_or_else(|| Error::config(path, "optimiser state has no `step`"))?;
        self.step = step.to_vec1::<u32>()?[0] as usize;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one(values: &[f32]) -> Params {
        let t = Tensor::new(values, &Device::Cpu).unwrap();
        Params::from_tensors([("w".to_string(), t)], &Device::Cpu).unwrap()
    }

    fn values(p: &Params) -> Vec<f32> {
        p.vars["w"].as_tensor().to_vec1().unwrap()
    }

    #[test]
    fn a_moving_average_is_its_own_copy_and_moves_by_one_minus_the_decay() {
        let weights = one(&[0.0, 4.0]);
        let average = weights.deep_copy().unwrap();
        weights.vars["w"]
            .set(&Tensor::new(&[2.0f32, 0.0], &Device::Cpu).unwrap())
            .unwrap();
        // The copy kept the old values ...
        assert_eq!(values(&average), [0.0, 4.0]);
        // ... and a step of decay 0.75 moves it a quarter of the way to the weights.
        average.average_towards(&weights, 0.75).unwrap();
        assert_eq!(values(&average), [0.5, 3.0]);
    }

    #[test]
    fn the_decay_is_lower_while_few_updates_are_in_the_average() {
        assert_eq!(ema_decay_at(0.999, 0), 0.1);
        assert_eq!(ema_decay_at(0.999, 10), 11.0 / 20.0);
        assert_eq!(ema_decay_at(0.999, 1_000_000), 0.999);
    }

    #[test]
    fn rounded_weights_are_those_a_packed_model_holds() {
        let p = one(&[1.0 + 1e-4, 3.0]);
        let vb = p.frozen_var_builder_rounded(DType::F16).unwrap();
        let got: Vec<f32> = vb.get(2, "w").unwrap().to_vec1().unwrap();
        // 1 + 1e-4 is not an f16 (its neighbours are 1 and 1 + 2^-10); 3 is.
        assert_eq!(got, [1.0, 3.0]);
    }

    #[test]
    fn frozen_weights_carry_no_graph_to_their_variables() {
        let p = one(&[1.0, 3.0]);
        for vb in [
            p.frozen_var_builder().unwrap(),
            p.frozen_var_builder_rounded(DType::F16).unwrap(),
        ] {
            assert!(!vb.get(2, "w").unwrap().track_op());
        }
        // A variable itself does (the check above can fail).
        assert!(p.vars["w"].as_tensor().track_op());
    }
}
