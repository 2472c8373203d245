//! DC-AE (deep compression autoencoder), loading diffusers' `AutoencoderDC` layout as saved on
//! the Hugging Face hub (`config.json` with `_class_name: AutoencoderDC` +
//! `diffusion_pytorch_model.safetensors`, keys `encoder.*` / `decoder.*`).
//!
//! The encoder is a static encoder (`encode(x).latent`, unscaled); the decoder turns latents back
//! into images in [-1, 1] space (`decode(z).sample`, unclipped). Public methods take and return
//! NCHW tensors as diffusers does; inside, activations are channel-last (`[N, H, W, C]`) so that
//! every 1x1 convolution and attention projection is a plain GEMM, the depthwise convolutions
//! vectorise over channels and the norms (over channels) run over contiguous rows.
//!
//! Layers: [`config`] (diffusers' config, resolved per stage), `blocks` (the encoder, the
//! decoder and their blocks) and, here, the model; the attention kernel is
//! [`crate::ops::sana_attention`].

mod blocks;
mod config;

pub use config::{DcAeConfig, PerStage};

use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::error::{Error, Result};
use blocks::{Decoder, Encoder};

/// diffusers' `AutoencoderDC`: encoder and decoder.
#[derive(Debug, Clone)]
pub struct DcAe {
    cfg: DcAeConfig,
    encoder: Encoder,
    decoder: Decoder,
}

impl DcAe {
    /// Builds the model; returns it with the checkpoint tensors it reads but does not need
    /// (BatchNorm step counters), for [`crate::checkpoint::Checkpoint::finish`].
    pub fn new(cfg: &DcAeConfig, vb: VarBuilder) -> Result<(Self, Vec<String>)> {
        let resolved = cfg.resolve().map_err(Error::invalid)?;
        let mut ignored = Vec::new();
        let encoder = Encoder::new(cfg, &resolved, vb.pp("encoder"), &mut ignored)?;
        let decoder = Decoder::new(cfg, &resolved, vb.pp("decoder"), &mut ignored)?;
        Ok((
            Self {
                cfg: cfg.clone(),
                encoder,
                decoder,
            },
            ignored,
        ))
    }

    pub fn config(&self) -> &DcAeConfig {
        &self.cfg
    }

    /// The latent scale used by diffusion models (`z * scaling_factor`); not applied by
    /// [`DcAe::encode`] / [`DcAe::decode`].
    pub fn scaling_factor(&self) -> f64 {
        self.cfg.scaling_factor
    }

    /// Latents `[N, c, h, w]` to the tokens a diffusion model reads: `[N, h * w, c]`, row-major
    /// over the grid, times the scaling factor.
    pub fn latent_to_tokens(&self, latent: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = latent.dims4()?;
        Ok((latent.reshape((n, c, h * w))?.transpose(1, 2)? * self.scaling_factor())?)
    }

    /// The inverse of [`DcAe::latent_to_tokens`]: tokens `[N, h * w, c]` on a `(h, w)` grid to
    /// contiguous latents `[N, c, h, w]`.
    pub fn tokens_to_latent(&self, tokens: &Tensor, (h, w): (usize, usize)) -> Result<Tensor> {
        let (n, _, c) = tokens.dims3()?;
        let latent = (tokens.transpose(1, 2)?.reshape((n, c, h, w))? / self.scaling_factor())?;
        Ok(latent.contiguous()?)
    }

    pub fn check_input_size(&self, height: usize, width: usize) -> Result<()> {
        let f = self.cfg.spatial_compression();
        if height == 0 || width == 0 || !height.is_multiple_of(f) || !width.is_multiple_of(f) {
            return Err(Error::invalid(format!(
                "{height}x{width} is not a multiple of the encoder's downsampling factor {f}"
            )));
        }
        Ok(())
    }

    /// `encode(x).latent`: images `[N, C, H, W]` in [-1, 1] -> `[N, latent, H/f, W/f]`.
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        if c != self.cfg.in_channels {
            return Err(Error::internal(format!(
                "input has {c} channels, the encoder expects {}",
                self.cfg.in_channels
            )));
        }
        self.check_input_size(h, w)?;
        let x = x.permute((0, 2, 3, 1))?.contiguous()?;
        let z = self.encoder.forward(&x)?;
        Ok(z.permute((0, 3, 1, 2))?.contiguous()?)
    }

    /// `decode(z).sample`: latents `[N, latent, h, w]` -> images `[N, C, H, W]` (unclipped).
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        let (_, c, _, _) = z.dims4()?;
        if c != self.cfg.latent_channels {
            return Err(Error::internal(format!(
                "latent has {c} channels, the decoder expects {}",
                self.cfg.latent_channels
            )));
        }
        let z = z.permute((0, 2, 3, 1))?.contiguous()?;
        let x = self.decoder.forward(&z)?;
        Ok(x.permute((0, 3, 1, 2))?.contiguous()?)
    }
}
