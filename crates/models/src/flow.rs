//! Rectified flow sampling (paper Eq. 8). Time runs from `tau = 0` (pure noise) to `tau = 1`
//! (data); the network predicts the velocity `v = x - noise` of the straight path
//! `x_tau = tau x + (1 - tau) noise`, and the Euler sampler integrates it:
//! `x <- x + dtau * v(x, tau)`, in equal steps or on a shifted time grid.

use candle_core::{Device, Shape, Tensor};

use unidwm_core::error::{Error, Result};
use unidwm_core::rng::Rng;

/// The `steps + 1` diffusion times bounding the steps of an Euler sampler, from 0 to 1: the
/// equal grid `k / steps` warped by `tau' = tau / (tau + shift (1 - tau))` (SD3's time shift,
/// written for time running from noise to data). `shift` 1 keeps equal steps; below 1 the
/// later evaluations move towards the data, above 1 towards the noise.
pub fn euler_times(steps: usize, shift: f32) -> Vec<f64> {
    let shift = f64::from(shift);
    (0..=steps)
        .map(|k| {
            let tau = k as f64 / steps as f64;
            tau / (tau + shift * (1.0 - tau))
        })
        .collect()
}

/// Integrates `velocity(x, tau)` from `tau = 0` to `1` in `steps` Euler steps from `x0`, on
/// the time grid [`euler_times`] warps by `shift` (1: equal steps).
pub fn euler_sample(
    x0: Tensor,
    steps: usize,
    shift: f32,
    mut velocity: impl FnMut(&Tensor, f32) -> Result<Tensor>,
) -> Result<Tensor> {
    let mut euler = Euler::shifted(x0, steps, shift)?;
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
    /// The steps' bounds, `steps + 1` times from 0 to 1.
    times: Vec<f64>,
    step: usize,
}

impl Euler {
    /// `steps` equal steps from `x0`.
    pub fn new(x0: Tensor, steps: usize) -> Result<Self> {
        Self::shifted(x0, steps, 1.0)
    }

    /// `steps` steps from `x0` on the time grid [`euler_times`] warps by `shift`.
    pub fn shifted(x0: Tensor, steps: usize, shift: f32) -> Result<Self> {
        if steps == 0 {
            return Err(Error::internal("sampling steps must be at least 1"));
        }
        if !(shift.is_finite() && shift > 0.0) {
            return Err(Error::internal(format!(
                "the sampler's time shift must be finite and positive, not {shift}"
            )));
        }
        Ok(Self {
            x: x0,
            times: euler_times(steps, shift),
            step: 0,
        })
    }

    pub fn x(&self) -> &Tensor {
        &self.x
    }

    pub fn into_x(self) -> Tensor {
        self.x
    }

    fn steps(&self) -> usize {
        self.times.len() - 1
    }

    pub fn done(&self) -> bool {
        self.step == self.steps()
    }

    pub fn steps_left(&self) -> usize {
        self.steps() - self.step
    }

    /// The diffusion time of the next step (the last one's once done).
    pub fn tau(&self) -> f32 {
        self.times[self.step.min(self.steps() - 1)] as f32
    }

    /// `x <- x + dtau * v`, `dtau` the length of this step.
    pub fn advance(&mut self, velocity: &Tensor) -> Result<()> {
        let dt = self.times[self.step + 1] - self.times[self.step];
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
