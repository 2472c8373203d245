//! SIGReg (Sketched Isotropic Gaussian Regularisation, LeJEPA: Balestriero & LeCun 2025,
//! arXiv:2511.08544) as a differentiable Candle loss: it pushes the distribution of embeddings
//! towards an isotropic standard Gaussian.
//!
//! Follows the reference implementation, rbalestr-lab/lejepa: `lejepa/univariate/epps_pulley.py`
//! (`EppsPulley`, trapezoid integration), `lejepa/multivariate/slicing.py`
//! (`SlicingUnivariateTest`) and the `SIGReg` module of `MINIMAL.md`:
//!
//! 1. `A` = `K` directions drawn from N(0, I_D) and normalised to unit length (columns), drawn
//!    afresh on every call (here from `seed`, with [`unidwm_core::rng::Rng`]);
//! 2. the projections `x A` (`[N, K]`) are used **as they are: neither centred nor
//!    standardised** (the reference does not standardise; that is what makes SIGReg pull the
//!    scale to 1 and the mean to 0, and what penalises collapse);
//! 3. Epps–Pulley per slice: `T = N * ∫ |ECF(t) - exp(-t²/2)|² exp(-t²/2) dt` over `[-3, 3]`,
//!    with `|ECF - φ|² = (mean cos(t x) - φ(t))² + (mean sin(t x))²` and the trapezoid rule on
//!    17 knots of `[0, 3]` with doubled weights for the symmetric half (`dt` at both ends,
//!    `2 dt` inside);
//! 4. the mean of `T` over the `K` slices.
//!
//! Under the null hypothesis (`x` i.i.d. N(0, I)), `E[T] = Σ_i w_i (1 - exp(-t_i²))` ≈ 1.05 for
//! any `N` (see [`expected_null_statistic`]); for fully collapsed embeddings it grows as `N`.

use candle_core::{DType, Result, Tensor};

use unidwm_core::rng::Rng;

/// Upper end of the integration interval of t.
pub const T_MAX: f32 = 3.0;
/// Trapezoid knots on `[0, T_MAX]`.
pub const KNOTS: usize = 17;

/// The knots `t_i` and the integration weights `w_i` (trapezoid on `[0, T_MAX]` doubled for
/// the negative half, times the window `exp(-t²/2)`).
fn knots_and_weights() -> (Vec<f32>, Vec<f32>) {
    let dt = T_MAX / (KNOTS - 1) as f32;
    let t: Vec<f32> = (0..KNOTS).map(|i| i as f32 * dt).collect();
    let w = t
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            let trapezoid = if i == 0 || i == KNOTS - 1 {
                dt
            } else {
                2.0 * dt
            };
            trapezoid * (-0.5 * t * t).exp()
        })
        .collect();
    (t, w)
}

/// `E[T]` of one slice for standard Gaussian samples: `Σ_i w_i (1 - exp(-t_i²))` (the ECF's
/// variance `(1 - φ(t)²) / N`, times `N`), about 1.05.
pub fn expected_null_statistic() -> f32 {
    let (t, w) = knots_and_weights();
    t.iter()
        .zip(&w)
        .map(|(t, w)| w * (1.0 - (-t * t).exp()))
        .sum()
}

/// `directions` unit vectors in `dim` dimensions as the columns of a row-major `[dim,
/// directions]` matrix (Gaussian, then normalised), seeded.
pub fn random_directions(dim: usize, directions: usize, seed: u64) -> Vec<f32> {
    let mut a = Rng::for_name(seed, "sigreg.directions").normals(dim * directions);
    for j in 0..directions {
        let norm = (0..dim)
            .map(|i| a[i * directions + j].powi(2))
            .sum::<f32>()
            .sqrt()
            .max(f32::MIN_POSITIVE);
        for i in 0..dim {
            a[i * directions + j] /= norm;
        }
    }
    a
}

/// SIGReg of embeddings `x` `[N, D]` on `directions` random unit directions drawn from `seed`
/// (pass a new seed every step, e.g. the step number, as the reference does): a scalar tensor
/// of `x`'s dtype, differentiable with respect to `x`.
pub fn sigreg(x: &Tensor, directions: usize, seed: u64) -> Result<Tensor> {
    let (n, d) = x.dims2()?;
    if n == 0 || directions == 0 {
        candle_core::bail!("sigreg: needs at least one sample and one direction");
    }
    let device = x.device();
    let dtype = x.dtype();
    let a = Tensor::from_vec(
        random_directions(d, directions, seed),
        (d, directions),
        device,
    )?
    .to_dtype(dtype)?;
    let (t, w) = knots_and_weights();
    let phi: Vec<f32> = t.iter().map(|t| (-0.5 * t * t).exp()).collect();
    let t = Tensor::from_vec(t, (1, 1, KNOTS), device)?.to_dtype(dtype)?;
    let phi = Tensor::from_vec(phi, (1, KNOTS), device)?.to_dtype(dtype)?;
    let w = Tensor::from_vec(w, (KNOTS, 1), device)?.to_dtype(dtype)?;

    let proj = x.contiguous()?.matmul(&a)?; // [N, K]
    let xt = proj.unsqueeze(2)?.broadcast_mul(&t)?; // [N, K, P]
    let cos_mean = xt.cos()?.mean(0)?; // [K, P]
    let sin_mean = xt.sin()?.mean(0)?;
    let err = (cos_mean.broadcast_sub(&phi)?.sqr()? + sin_mean.sqr()?)?;
    let per_slice = (err.matmul(&w)? * n as f64)?; // [K, 1]
    per_slice.mean_all()
}

/// [`sigreg`] as an `f32` number (for logging and tests).
pub fn sigreg_value(x: &Tensor, directions: usize, seed: u64) -> Result<f32> {
    sigreg(x, directions, seed)?
        .to_dtype(DType::F32)?
        .to_scalar::<f32>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn normal(n: usize, d: usize, seed: u64) -> Tensor {
        Tensor::from_vec(Rng::new(seed).normals(n * d), (n, d), &Device::Cpu).unwrap()
    }

    #[test]
    fn directions_are_unit_and_seeded() {
        let a = random_directions(32, 16, 3);
        for j in 0..16 {
            let norm: f32 = (0..32).map(|i| a[i * 16 + j].powi(2)).sum();
            assert!((norm - 1.0).abs() < 1e-5, "{norm}");
        }
        assert_eq!(a, random_directions(32, 16, 3));
        assert_ne!(a, random_directions(32, 16, 4));
    }

    #[test]
    fn weights_match_the_reference_quadrature() {
        let (t, w) = knots_and_weights();
        assert_eq!(t.len(), 17);
        assert!((t[16] - 3.0).abs() < 1e-6);
        // ∫_{-3}^{3} exp(-t²/2) dt = sqrt(2π) erf(3 / sqrt 2) ≈ 2.49986.
        let integral: f32 = w.iter().sum();
        assert!((integral - 2.49986).abs() < 2e-3, "{integral}");
        let e = expected_null_statistic();
        assert!((e - 1.053).abs() < 0.01, "{e}");
    }

    #[test]
    fn small_on_gaussian_samples() {
        let x = normal(1024, 32, 11);
        let v = sigreg_value(&x, 256, 0).unwrap();
        let e = expected_null_statistic();
        assert!((v - e).abs() < 0.35 * e, "sigreg {v}, null expectation {e}");
        // Still small with another draw of directions, and the same for the same seed.
        let v1 = sigreg_value(&x, 256, 1).unwrap();
        eprintln!("sigreg of N(0, I): {v}, {v1} (null expectation {e})");
        assert!((v1 - e).abs() < 0.35 * e, "{v1}");
        assert_eq!(v, sigreg_value(&x, 256, 0).unwrap());
        assert_ne!(v, v1);
        // Averaged over independent samples it approaches the null expectation.
        let draws = 16;
        let mean = (0..draws)
            .map(|s| sigreg_value(&normal(512, 32, 100 + s), 64, s).unwrap())
            .sum::<f32>()
            / draws as f32;
        eprintln!("sigreg of N(0, I), mean of {draws} draws: {mean}");
        assert!((mean - e).abs() < 0.15 * e, "{mean} vs {e}");
    }

    #[test]
    fn large_on_collapsed_or_mis_scaled_embeddings() {
        let dev = Device::Cpu;
        let n = 1024;
        let e = expected_null_statistic();
        // All rows identical.
        let row = Rng::new(5).normals(32);
        let same = Tensor::from_vec(row.repeat(n), (n, 32), &dev).unwrap();
        let v_same = sigreg_value(&same, 256, 0).unwrap();
        // Rank 1: x = u v^T, u ~ N(0, 1), v a unit vector.
        let u = Tensor::from_vec(Rng::new(6).normals(n), (n, 1), &dev).unwrap();
        let dir = Tensor::from_vec(random_directions(32, 1, 9), (1, 32), &dev).unwrap();
        let rank1 = u.matmul(&dir).unwrap();
        let v_rank1 = sigreg_value(&rank1, 256, 0).unwrap();
        // Gaussian but with scale 3 (not standardised away).
        let wide = (normal(n, 32, 12) * 3.0).unwrap();
        let v_wide = sigreg_value(&wide, 256, 0).unwrap();
        eprintln!("sigreg: identical {v_same}, rank-1 {v_rank1}, scale 3 {v_wide}");
        for (name, v) in [
            ("identical", v_same),
            ("rank-1", v_rank1),
            ("scale 3", v_wide),
        ] {
            assert!(v > 50.0 * e, "{name}: {v}");
        }
    }

    #[test]
    fn gradient_flows_and_reduces_the_loss() {
        let x = Var::from_tensor(&(normal(256, 16, 13) * 2.0).unwrap()).unwrap();
        let loss = sigreg(x.as_tensor(), 64, 7).unwrap();
        let grads = loss.backward().unwrap();
        let g = grads.get(&x).expect("no gradient for x");
        assert_eq!(g.dims(), &[256, 16]);
        let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
        assert!(g.iter().all(|v| v.is_finite()));
        assert!(g.iter().any(|v| *v != 0.0));
        // A small gradient step lowers the loss (the same directions).
        let before = loss.to_scalar::<f32>().unwrap();
        let gt = grads.get(&x).unwrap();
        let step = (x.as_tensor() - (gt * 1e-2).unwrap()).unwrap();
        let after = sigreg_value(&step, 64, 7).unwrap();
        assert!(after < before, "{before} -> {after}");
    }
}
