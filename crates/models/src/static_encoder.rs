//! Frozen static encoders loaded from unmodified Hugging Face model folders. The kind of model
//! is read from the folder's `config.json`.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use image::RgbImage;

use crate::checkpoint::Checkpoint;
use crate::dcae::{DcAe, DcAeConfig};
use crate::dinov3::{Dinov3, Dinov3Config};
use crate::image_input::{frames_to_tensor, images_to_tensor, ModelFrame, PixelNorm};
use crate::vars::Vars;
use unidwm_core::error::{Error, Result};
use unidwm_kernels::precision::Compute;
use unidwm_kernels::selection::GemmShape;

/// A loaded static encoder.
pub enum StaticEncoder {
    Dinov3(Box<Dinov3>),
    /// diffusers `AutoencoderDC`; its decoder is the RGB decoder.
    DcAe(Box<DcAe>),
}

/// What an encoder produced for a batch of images.
pub struct Encoded {
    /// DINOv3: `last_hidden_state` `[N, 1 + R + P, D]`. DC-AE: the unscaled latent
    /// `[N, C, H/f, W/f]` (diffusers' `encode(x).latent`).
    pub features: Tensor,
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::config(path, format!("invalid JSON ({e})")))
}

/// The safetensors files of a Hugging Face folder: `name` itself, or the shards listed by
/// `name.index.json`.
pub fn weight_files(dir: &Path, name: &str) -> Result<Vec<PathBuf>> {
    let single = dir.join(name);
    if single.is_file() {
        return Ok(vec![single]);
    }
    let index_path = dir.join(format!("{name}.index.json"));
    if index_path.is_file() {
        let index = read_json(&index_path)?;
        let map = index
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| Error::config(&index_path, "no `weight_map` object"))?;
        let mut files: Vec<PathBuf> = map
            .values()
            .filter_map(|v| v.as_str())
            .map(|f| dir.join(f))
            .collect();
        files.sort();
        files.dedup();
        return Ok(files);
    }
    Err(Error::config(
        dir,
        format!("no `{name}` (or `{name}.index.json`) in the model folder"),
    ))
}

/// The GEMMs of the linear layers of the encoder in `dir` on `images` images of `height x
/// width`, what `--precision auto` should time for it: DINOv3's; `None` for DC-AE (mostly
/// convolutions) or a folder whose config cannot be read.
pub fn gemm_shapes(
    dir: &Path,
    images: usize,
    (height, width): (usize, usize),
) -> Option<Vec<GemmShape>> {
    let config = read_json(&dir.join("config.json")).ok()?;
    if config.get("model_type").and_then(|v| v.as_str()) != Some("dinov3_vit") {
        return None;
    }
    let cfg: Dinov3Config = serde_json::from_value(config).ok()?;
    Some(cfg.gemm_shapes(images, height, width))
}

impl StaticEncoder {
    /// Loads the encoder in `dir`, an unmodified Hugging Face folder, to run at `compute`.
    pub fn load(dir: &Path, device: &Device, compute: Compute) -> Result<Self> {
        if !dir.is_dir() {
            return Err(Error::config(dir, "model folder not found"));
        }
        let config_path = dir.join("config.json");
        let config = read_json(&config_path)?;
        // diffusers models name their class instead of a model_type.
        if config.get("_class_name").and_then(|v| v.as_str()) == Some("AutoencoderDC") {
            return Self::load_dcae(dir, &config_path, config, device, compute);
        }
        let model_type = config.get("model_type").and_then(|v| v.as_str());
        match model_type {
            Some("dinov3_vit") => {
                let cfg: Dinov3Config = serde_json::from_value(config.clone())
                    .map_err(|e| Error::config(&config_path, e.to_string()))?;
                cfg.validate().map_err(|e| Error::config(&config_path, e))?;
                let files = weight_files(dir, "model.safetensors")?;
                let mut ckpt = Checkpoint::open(&files, &files[0])?;
                let model = Dinov3::new(
                    &cfg,
                    Vars::new(ckpt.var_builder(DType::F32, device), compute),
                )?;
                ckpt.finish(Dinov3::TRAINING_ONLY_TENSORS)?;
                Ok(StaticEncoder::Dinov3(Box::new(model)))
            }
            Some(other) => Err(Error::config(
                &config_path,
                format!(
                    "unsupported model_type `{other}` (supported: dinov3_vit, diffusers \
                     AutoencoderDC)"
                ),
            )),
            None => Err(Error::config(
                &config_path,
                "no `model_type` or `_class_name`: not a supported static encoder (supported: \
                 dinov3_vit, diffusers AutoencoderDC)",
            )),
        }
    }

    fn load_dcae(
        dir: &Path,
        config_path: &Path,
        config: serde_json::Value,
        device: &Device,
        compute: Compute,
    ) -> Result<Self> {
        let cfg: DcAeConfig = serde_json::from_value(config)
            .map_err(|e| Error::config(config_path, e.to_string()))?;
        cfg.validate().map_err(|e| Error::config(config_path, e))?;
        let files = weight_files(dir, "diffusion_pytorch_model.safetensors")?;
        let mut ckpt = Checkpoint::open(&files, &files[0])?;
        let vb = Vars::new(ckpt.var_builder(DType::F32, device), compute);
        let (model, unused_ok) = DcAe::new(&cfg, vb)?;
        let unused_ok: Vec<&str> = unused_ok.iter().map(String::as_str).collect();
        ckpt.finish(&unused_ok)?;
        Ok(StaticEncoder::DcAe(Box::new(model)))
    }

    pub fn pixel_norm(&self) -> PixelNorm {
        match self {
            StaticEncoder::Dinov3(_) => PixelNorm::imagenet(),
            StaticEncoder::DcAe(_) => PixelNorm::SignedUnit,
        }
    }

    pub fn check_input_size(&self, height: usize, width: usize) -> Result<()> {
        match self {
            StaticEncoder::Dinov3(m) => m.check_input_size(height, width),
            StaticEncoder::DcAe(m) => m.check_input_size(height, width),
        }
    }

    /// The name of [`Encoded::features`] in output files.
    pub fn output_name(&self) -> &'static str {
        match self {
            StaticEncoder::Dinov3(_) => "features",
            StaticEncoder::DcAe(_) => "latent",
        }
    }

    /// Whether [`StaticEncoder::decode`] is available (DC-AE only).
    pub fn can_decode(&self) -> bool {
        matches!(self, StaticEncoder::DcAe(_))
    }

    /// Decodes encoder outputs back to images in [-1, 1] space (`[N, 3, H, W]`, unclipped).
    pub fn decode(&self, latent: &Tensor) -> Result<Tensor> {
        match self {
            StaticEncoder::DcAe(m) => m.decode(latent),
            StaticEncoder::Dinov3(_) => Err(Error::invalid(
                "decoding needs a DC-AE (AutoencoderDC) folder; DINOv3 has no decoder",
            )),
        }
    }

    /// Encodes normalised pixel values `[N, 3, H, W]`.
    pub fn encode_pixels(&self, pixel_values: &Tensor) -> Result<Encoded> {
        match self {
            StaticEncoder::Dinov3(m) => Ok(Encoded {
                features: m.forward(pixel_values)?,
            }),
            StaticEncoder::DcAe(m) => Ok(Encoded {
                features: m.encode(pixel_values)?,
            }),
        }
    }

    /// Resizes, normalises and encodes decoded RGB images.
    pub fn encode_images(
        &self,
        images: &[RgbImage],
        height: usize,
        width: usize,
        device: &Device,
    ) -> Result<Encoded> {
        self.check_input_size(height, width)?;
        let pixels = images_to_tensor(images, height, width, self.pixel_norm(), device)?;
        self.encode_pixels(&pixels)
    }

    /// Normalises and encodes frames already at the model's input size.
    pub fn encode_frames(&self, frames: &[&ModelFrame], device: &Device) -> Result<Encoded> {
        if let Some(f) = frames.first() {
            let (height, width) = f.size();
            self.check_input_size(height, width)?;
        }
        let pixels = frames_to_tensor(frames, self.pixel_norm(), device)?;
        self.encode_pixels(&pixels)
    }
}
