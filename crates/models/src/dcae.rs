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
//! [`unidwm_kernels::ops::sana_attention`].

mod blocks;
mod config;

pub use config::{DcAeConfig, PerStage};

use crate::vars::Vars;
use candle_core::Tensor;

use blocks::{Decoder, Encoder};
use unidwm_core::error::{Error, Result};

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
    pub fn new(cfg: &DcAeConfig, vb: Vars) -> Result<(Self, Vec<String>)> {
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

    /// Latents `[N, c, h, w]` to the tokens a diffusion model reads: `[N, (h / p) (w / p),
    /// c p^2]` for tokens of `p` x `p` latent cells (channels in pixel-unshuffle order: `c`,
    /// then the cell's row and column), row-major over the grid, times the scaling factor.
    pub fn latent_to_tokens(&self, latent: &Tensor, patch: usize) -> Result<Tensor> {
        let (n, c, h, w) = latent.dims4()?;
        let (gh, gw) = grid_of(h, w, patch)?;
        let tokens = latent
            .reshape((n, c, gh, patch, gw, patch))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((n, gh * gw, c * patch * patch))?;
        Ok((tokens * self.scaling_factor())?)
    }

    /// The inverse of [`DcAe::latent_to_tokens`]: tokens `[N, gh * gw, c p^2]` on a `(gh, gw)`
    /// grid to contiguous latents `[N, c, gh p, gw p]`.
    pub fn tokens_to_latent(
        &self,
        tokens: &Tensor,
        (gh, gw): (usize, usize),
        patch: usize,
    ) -> Result<Tensor> {
        let (n, _, cp) = tokens.dims3()?;
        let c = cp / (patch * patch);
        let latent = tokens
            .reshape((n, gh, gw, c, patch, patch))?
            .permute((0, 3, 1, 4, 2, 5))?
            .reshape((n, c, gh * patch, gw * patch))?;
        Ok((latent / self.scaling_factor())?.contiguous()?)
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

/// The token grid of an `h x w` latent in `patch x patch` tokens.
fn grid_of(h: usize, w: usize, patch: usize) -> Result<(usize, usize)> {
    if patch == 0 || !h.is_multiple_of(patch) || !w.is_multiple_of(patch) {
        return Err(Error::invalid(format!(
            "a {h}x{w} latent does not divide into tokens of {patch}x{patch} cells"
        )));
    }
    Ok((h / patch, w / patch))
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};
    use candle_nn::VarBuilder;

    use crate::vars::Vars;

    use super::DcAe;
    use crate::world_model::{preset_static_encoder, StaticEncoderArch};

    fn sim_autoencoder() -> DcAe {
        let StaticEncoderArch::DcAe(cfg) = preset_static_encoder("sim").unwrap() else {
            panic!("the sim preset's encoder is a DC-AE")
        };
        DcAe::new(&cfg, Vars::f32(VarBuilder::zeros(DType::F32, &Device::Cpu)))
            .unwrap()
            .0
    }

    #[test]
    fn tokens_of_2x2_cells_are_pixel_unshuffled_and_invert_exactly() {
        let ae = sim_autoencoder();
        let s = ae.scaling_factor() as f32;
        let (n, c, h, w) = (2, 3, 4, 6);
        let latent = Tensor::arange(0f32, (n * c * h * w) as f32, &Device::Cpu)
            .unwrap()
            .reshape((n, c, h, w))
            .unwrap();
        let tokens = ae.latent_to_tokens(&latent, 2).unwrap();
        assert_eq!(tokens.dims(), &[n, 2 * 3, c * 4]);
        let t = tokens.to_vec3::<f32>().unwrap();
        let at =
            |b: usize, ch: usize, y: usize, xx: usize| (((b * c + ch) * h + y) * w + xx) as f32;
        for (b, tokens_b) in t.iter().enumerate() {
            for (token, values) in tokens_b.iter().enumerate() {
                let (ty, tx) = (token / 3, token % 3);
                for (k, v) in values.iter().enumerate() {
                    // Channel k = ch * 4 + dy * 2 + dx, as torch's pixel_unshuffle orders them.
                    let (ch, dy, dx) = (k / 4, (k / 2) % 2, k % 2);
                    assert_eq!(
                        *v,
                        at(b, ch, 2 * ty + dy, 2 * tx + dx) * s,
                        "{b} {token} {k}"
                    );
                }
            }
        }
        let back = ae.tokens_to_latent(&tokens, (2, 3), 2).unwrap();
        let diff = unidwm_kernels::testing::max_abs_diff(&back, &latent);
        // x * s / s is exact to an ulp or so of the largest value.
        assert!(diff <= 1e-4, "{diff}");
        // One cell per token is the plain transpose of the grid.
        let plain = ae.latent_to_tokens(&latent, 1).unwrap();
        let expected = (latent
            .reshape((n, c, h * w))
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            * ae.scaling_factor())
        .unwrap();
        assert_eq!(
            plain.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            expected.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        assert!(
            ae.latent_to_tokens(&latent, 4).is_err(),
            "6 is not a multiple of 4"
        );
    }
}
