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
    if steps == 0 {
        return Err(Error::internal("sampling steps must be at least 1"));
    }
    let dt = 1.0 / steps as f64;
    let mut x = x0;
    for tau in euler_times(steps) {
        let v = velocity(&x, tau)?;
        x = (x + (v * dt)?)?;
    }
    Ok(x)
}

/// Standard normal noise of `shape`, determined by `seed` alone.
pub fn seeded_noise(shape: impl Into<Shape>, seed: u64, device: &Device) -> Result<Tensor> {
    let shape = shape.into();
    let values = Rng::new(seed).normals(shape.elem_count());
    Ok(Tensor::from_vec(values, shape, device)?)
}
