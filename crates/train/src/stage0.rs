//! Stage 0: the static encoder, a DC-AE-layout autoencoder trained on rendered frames, then
//! frozen (as the paper freezes its pretrained static encoder) with its latent scaling factor
//! calibrated.

use candle_core::Tensor;

use unidwm_core::error::{Error, Result};
use unidwm_models::dcae::DcAe;
use unidwm_models::world_model::StaticEncoderArch;

use crate::data::{self, Batch};
use crate::losses;
use crate::schedule::batch_seeds;
use crate::trainer::{dcae_config, Trainer};

impl Trainer {
    /// Stage 0: reconstruct every frame of the batch through the autoencoder.
    pub(crate) fn autoencoder_loss(
        &self,
        batch: &Batch,
    ) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        let (b, f, c, h, w) = batch.rgb.dims5()?;
        let images = batch.rgb.reshape((b * f, c, h, w))?;
        let (ae, _) = DcAe::new(dcae_config(&self.arch)?, self.static_params.var_builder())?;
        let recon = ae.decode(&ae.encode(&images)?)?;
        let loss = losses::image_l1_with_edges(&recon, &images)?;
        let v = loss.to_scalar::<f32>()?;
        Ok((loss, vec![("rgb", v)]))
    }

    /// Sets the latent scaling factor so that scaled latents have unit variance, as diffusers
    /// does for its autoencoders (measured on a fresh batch).
    pub fn calibrate_scaling_factor(&mut self) -> Result<()> {
        let (h, w) = (self.config.input.height, self.config.input.width);
        // Seeds past every step of stage 0.
        let seeds = batch_seeds(self.opts.seed, 0, self.opts.steps[0] + 1, 8);
        let batch = data::batch(&seeds, h, w, &self.device)?;
        let (b, f, c, _, _) = batch.rgb.dims5()?;
        let ae = self.frozen_autoencoder(false)?;
        let latent = ae.encode(&batch.rgb.reshape((b * f, c, h, w))?)?;
        let std = latent.flatten_all()?.var(0)?.sqrt()?.to_scalar::<f32>()?;
        let StaticEncoderArch::DcAe(cfg) = &mut self.arch else {
            return Err(Error::invalid("not a DC-AE"));
        };
        cfg.scaling_factor = (1.0 / f64::from(std.max(1e-6)) * 1e4).round() / 1e4;
        eprintln!("latent std {std:.4}: scaling factor {}", cfg.scaling_factor);
        Ok(())
    }

    /// The frozen autoencoder; `as_shipped`: its weights rounded as `unidwm pack` stores them.
    pub(crate) fn frozen_autoencoder(&self, as_shipped: bool) -> Result<DcAe> {
        let vb = if as_shipped {
            self.static_params
                .frozen_var_builder_rounded(unidwm_models::weights::SHIPPED_DTYPE)?
        } else {
            self.static_params.frozen_var_builder()?
        };
        Ok(DcAe::new(dcae_config(&self.arch)?, vb)?.0)
    }
}
