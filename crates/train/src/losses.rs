//! Training losses, composed from differentiable Candle ops.

use candle_core::{Tensor, D};

use unidwm_core::error::Result;

/// VGGT's aleatoric regression loss: `mean(conf * err - alpha * log(conf))` over valid pixels,
/// where `err` is the per-pixel error (`[..]`, same shape as `conf` and `valid`).
pub fn confidence_weighted(
    err: &Tensor,
    conf: &Tensor,
    valid: &Tensor,
    alpha: f64,
) -> Result<Tensor> {
    let per_pixel = ((err * conf)? - (conf.log()? * alpha)?)?;
    masked_mean(&per_pixel, valid)
}

/// Mean of `x` where `valid` is 1 (0 when nothing is valid).
pub fn masked_mean(x: &Tensor, valid: &Tensor) -> Result<Tensor> {
    let count = valid.sum_all()?.to_scalar::<f32>()?.max(1.0);
    Ok(((x * valid)?.sum_all()? / f64::from(count))?)
}

/// VGGT's gradient term: the confidence-weighted L1 of the horizontal and vertical finite
/// differences of the error field `pred - gt` (`[N, H, W, C]`), over pairs of valid pixels, so
/// that surfaces get the right slope and not only the right mean.
pub fn gradient_term(diff: &Tensor, conf: &Tensor, valid: &Tensor) -> Result<Tensor> {
    let (_, h, w, _) = diff.dims4()?;
    let mut total = Tensor::zeros((), diff.dtype(), diff.device())?;
    for (dim, len) in [(1, h), (2, w)] {
        if len < 2 {
            continue;
        }
        let a = |t: &Tensor| t.narrow(dim, 1, len - 1);
        let b = |t: &Tensor| t.narrow(dim, 0, len - 1);
        let d = (a(diff)? - b(diff)?)?
            .abs()?
            .sum_keepdim(D::Minus1)?
            .squeeze(D::Minus1)?;
        let pair_valid = (a(valid)? * b(valid)?)?;
        let pair_conf = ((a(conf)? + b(conf)?)? * 0.5)?;
        total = (total + masked_mean(&(d * pair_conf)?, &pair_valid)?)?;
    }
    Ok(total)
}

/// `sign(x) (exp|x| - 1)`, VGGT's point activation.
pub fn inv_log(x: &Tensor) -> Result<Tensor> {
    let magnitude = (x.abs()?.exp()? - 1.0)?;
    Ok((x.sign()? * magnitude)?)
}

/// `1 + exp(x)`, VGGT's confidence activation.
pub fn expp1(x: &Tensor) -> Result<Tensor> {
    Ok((x.exp()? + 1.0)?)
}

/// L1 between images plus the L1 of their spatial gradients (`[N, C, H, W]`). The gradient term
/// stands in for LPIPS / GAN losses, whose pretrained weights cannot be used here: it penalises
/// the blurred edges a plain L1 optimum settles for.
pub fn image_l1_with_edges(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let l1 = (pred - target)?.abs()?.mean_all()?;
    let (_, _, h, w) = pred.dims4()?;
    let mut edges = Tensor::zeros((), pred.dtype(), pred.device())?;
    for (dim, len) in [(2, h), (3, w)] {
        let g = |t: &Tensor| -> candle_core::Result<Tensor> {
            t.narrow(dim, 1, len - 1)? - t.narrow(dim, 0, len - 1)?
        };
        edges = (edges + (g(pred)? - g(target)?)?.abs()?.mean_all()?)?;
    }
    Ok((l1 + edges)?)
}

/// Mean squared error.
pub fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    Ok((a - b)?.sqr()?.mean_all()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn confidence_weighted_loss_has_its_minimum_at_conf_alpha_over_err() {
        let dev = Device::Cpu;
        let err = Tensor::new(&[0.5f32, 0.5], &dev).unwrap();
        let valid = Tensor::new(&[1f32, 1.0], &dev).unwrap();
        let at = |c: f32| {
            let conf = Tensor::new(&[c, c], &dev).unwrap();
            confidence_weighted(&err, &conf, &valid, 0.2)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        // d/dc (c e - a log c) = 0 at c = a / e = 0.4.
        assert!(at(0.4) < at(0.3) && at(0.4) < at(0.5));
        assert!((at(0.4) - (0.2 - 0.2 * 0.4f32.ln())).abs() < 1e-6);
    }

    #[test]
    fn gradient_term_ignores_constant_offsets_and_sees_slopes() {
        let dev = Device::Cpu;
        let ones = Tensor::ones((1, 3, 4), candle_core::DType::F32, &dev).unwrap();
        let offset =
            (Tensor::ones((1, 3, 4, 1), candle_core::DType::F32, &dev).unwrap() * 2.0).unwrap();
        let g = gradient_term(&offset, &ones, &ones).unwrap();
        assert_eq!(g.to_scalar::<f32>().unwrap(), 0.0);
        let ramp = Tensor::arange(0f32, 4.0, &dev)
            .unwrap()
            .reshape((1, 1, 4, 1))
            .unwrap()
            .broadcast_as((1, 3, 4, 1))
            .unwrap()
            .contiguous()
            .unwrap();
        let g = gradient_term(&ramp, &ones, &ones).unwrap();
        assert!((g.to_scalar::<f32>().unwrap() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn activations_match_their_scalar_forms() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[-1.5f32, 0.0, 2.0], &dev).unwrap();
        let y = inv_log(&x).unwrap().to_vec1::<f32>().unwrap();
        for (v, want) in y.iter().zip([-(1.5f32.exp() - 1.0), 0.0, 2f32.exp() - 1.0]) {
            assert!((v - want).abs() < 1e-5);
        }
        let c = expp1(&x).unwrap().to_vec1::<f32>().unwrap();
        assert!((c[1] - 2.0).abs() < 1e-6);
    }
}
