//! Rectified flow sampling (paper Eq. 8). Time runs from `tau = 0` (pure noise) to `tau = 1`
//! (data); the network predicts the velocity `v = x - noise` of the straight path
//! `x_tau = tau x + (1 - tau) noise`, and the Euler sampler integrates it in equal steps:
//! `x <- x + dtau * v(x, tau)`.

use candle_core::{Device, Shape, Tensor};

use crate::error::{Error, Result};
use crate::rng::Rng;

/// The diffusion times at which an Euler sampler of `steps` steps evaluates the velocity.
pub fn euler_times(steps: usize) -> Vec<f32> {
    (0..steps).map(|k| k as f32 / steps as f32).collect()
}

/// Integrates `velocity(x, tau)` from `tau = 0` to `1` in `steps` Euler steps from `x0`.
pub fn euler_sample(
    x0: Tensor,
    steps: usize,
    mut velocity: impl FnMut(&Tensor, f32) -> Result<Tensor>,
) -> Result<Tensor> {
    let mut euler = Euler::new(x0, steps)?;
    while !euler.done() {
        let v = velocity(euler.x(), euler.tau())?;
        euler.advance(&v)?;
    }
    Ok(euler.into_x())
}

/// [`euler_sample`] one step at a time, so the server can interleave and batch the steps of
/// many requests.
pub struct Euler {
    x: Tensor,
    times: Vec<f32>,
    step: usize,
}

impl Euler {
    pub fn new(x0: Tensor, steps: usize) -> Result<Self> {
        if steps == 0 {
            return Err(Error::internal("sampling steps must be at least 1"));
        }
        Ok(Self {
            x: x0,
            times: euler_times(steps),
            step: 0,
        })
    }

    pub fn x(&self) -> &Tensor {
        &self.x
    }

    pub fn into_x(self) -> Tensor {
        self.x
    }

    pub fn done(&self) -> bool {
        self.step == self.times.len()
    }

    pub fn steps_left(&self) -> usize {
        self.times.len() - self.step
    }

    /// The diffusion time of the next step (the last one once done).
    pub fn tau(&self) -> f32 {
        self.times[self.step.min(self.times.len() - 1)]
    }

    /// `x <- x + dtau * v`.
    pub fn advance(&mut self, velocity: &Tensor) -> Result<()> {
        let dt = 1.0 / self.times.len() as f64;
        self.x = (&self.x + (velocity * dt)?)?;
        self.step += 1;
        Ok(())
    }
}

/// Standard normal noise of `shape`, determined by `seed` alone.
pub fn seeded_noise(shape: impl Into<Shape>, seed: u64, device: &Device) -> Result<Tensor> {
    let shape = shape.into();
    let values = Rng::new(seed).normals(shape.elem_count());
    Ok(Tensor::from_vec(values, shape, device)?)
}
