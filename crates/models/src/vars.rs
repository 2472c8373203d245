//! The weights a model is built from, together with the precision it will run at.
//!
//! Candle's [`VarBuilder`] names and shapes the tensors; [`Vars`] adds the [`Compute`] that the
//! layers keep (for their bf16 packing and their kernels), so that the choice travels with the
//! model that was built for it instead of living in the process. mistral.rs wraps its var
//! builder for the same reason (its shard and device mapping).

use candle_core::{Device, Shape, Tensor};
use candle_nn::VarBuilder;
use unidwm_kernels::precision::Compute;

#[derive(Clone)]
pub struct Vars<'a> {
    vb: VarBuilder<'a>,
    compute: Compute,
}

impl<'a> Vars<'a> {
    pub fn new(vb: VarBuilder<'a>, compute: Compute) -> Self {
        Self { vb, compute }
    }

    /// The reference precision: f32 everywhere (training, parity checks).
    pub fn f32(vb: VarBuilder<'a>) -> Self {
        Self::new(vb, Compute::F32)
    }

    /// The same weights under the name prefix `s` (`blocks.0`, `attn`, ...).
    pub fn pp(&self, s: impl ToString) -> Self {
        Self::new(self.vb.pp(s), self.compute)
    }

    pub fn get<S: Into<Shape>>(&self, shape: S, name: &str) -> candle_core::Result<Tensor> {
        self.vb.get(shape, name)
    }

    pub fn device(&self) -> &Device {
        self.vb.device()
    }

    pub fn prefix(&self) -> String {
        self.vb.prefix()
    }

    /// The precision the layers built from these weights run at.
    pub fn compute(&self) -> Compute {
        self.compute
    }
}
