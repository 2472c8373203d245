//! Stage 2's data: a fixed set of rendered sequences, kept as the frozen static encoder's tokens.
//!
//! Stage 2 holds the encoder fixed, so a sequence's world state z never changes while the DiTs
//! train. Rendering is most of the cost of a sequence; rendering each one once and drawing
//! batches from the set lets the DiTs see every sequence many times, with fresh noise and
//! diffusion times each time. The static tokens are written in chunks under the checkpoint
//! directory, so an interrupted run re-renders nothing, and they depend only on stage 0, so the
//! same files serve any stage-1 encoder.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use indicatif::ProgressBar;

use unidwm_core::error::{Error, Result};
use unidwm_models::dcae::DcAe;
use unidwm_models::dynamic_encoder::DynamicEncoder;

use super::data;
use super::params::{load_tensors, save_tensors};

/// Sequences rendered and encoded together (one chunk file each).
const CHUNK: usize = 64;

/// Rendered sequences as static tokens, with what the flow losses need.
pub struct LatentSet {
    /// `[N, n + 1, l, c]`: the scaled static tokens of the history frames and the next frame.
    pub tokens: Tensor,
    /// `[N, n + 1, 8]`: ego status per frame.
    pub ego: Tensor,
    /// `[N, 4]`: the driving command, one-hot.
    pub command: Tensor,
    /// `[N, 8, 3]`: the future poses.
    pub future: Tensor,
}

/// The file of chunk `index` (64 sequences) in a latent-cache directory.
pub fn chunk_path(dir: &Path, index: usize) -> PathBuf {
    dir.join(format!("chunk-{index:05}.safetensors"))
}

fn load_chunk(path: &Path, device: &Device) -> Result<[Tensor; 4]> {
    let mut map = load_tensors(path, device)?;
    let mut take = |name: &str| {
        map.remove(name)
            .ok_or_else(|| Error::config(path, format!("latent chunk is missing tensor `{name}`")))
    };
    Ok([
        take("tokens")?,
        take("ego")?,
        take("command")?,
        take("future")?,
    ])
}

/// Frames the autoencoder encodes at once: its activations, not the chunk's size, set the
/// peak memory (370 MiB resident, sampled during a render of 8000 sequences).
const ENCODE_FRAMES: usize = 32;

/// `autoencoder.encode` of `rgb` `[N, 3, H, W]`, `ENCODE_FRAMES` frames at a time.
fn encode_in_parts(autoencoder: &DcAe, rgb: &Tensor) -> Result<Tensor> {
    let frames = rgb.dim(0)?;
    let parts = (0..frames)
        .step_by(ENCODE_FRAMES)
        .map(|start| {
            autoencoder.encode(&rgb.narrow(0, start, ENCODE_FRAMES.min(frames - start))?)
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    Ok(Tensor::cat(&parts, 0)?)
}

impl LatentSet {
    /// The static tokens of `seeds` (rendered at the model's `height` x `width` input, through
    /// the serving path as in stage 1, in tokens of `token_patch` x `token_patch` latent cells),
    /// reusing the chunks already in `dir`.
    pub fn build_or_load(
        dir: &Path,
        seeds: &[u64],
        (height, width): (usize, usize),
        autoencoder: &DcAe,
        token_patch: usize,
        device: &Device,
        bar: &ProgressBar,
    ) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let mut parts: Vec<[Tensor; 4]> = Vec::new();
        for (index, chunk) in seeds.chunks(CHUNK).enumerate() {
            let path = chunk_path(dir, index);
            let part = if path.is_file() {
                load_chunk(&path, device)?
            } else {
                let batch = data::batch(chunk, height, width, device)?;
                let (b, frames, ch, h, w) = batch.rgb.dims5()?;
                let rgb = batch.rgb.reshape((b * frames, ch, h, w))?;
                let latent = encode_in_parts(autoencoder, &rgb)?;
                let tokens = autoencoder.latent_to_tokens(&latent, token_patch)?;
                let (_, l, c) = tokens.dims3()?;
                let tokens = tokens.reshape((b, frames, l, c))?.contiguous()?;
                let part = [tokens, batch.ego, batch.command, batch.future];
                // Written under a temporary name first: a chunk file is complete once present.
                let tmp = path.with_extension("tmp");
                let names = ["tokens", "ego", "command", "future"];
                save_tensors(
                    names
                        .iter()
                        .zip(&part)
                        .map(|(n, t)| (n.to_string(), t.clone())),
                    &tmp,
                )?;
                std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
                part
            };
            if part[0].dim(0)? != chunk.len() {
                return Err(Error::config(
                    &path,
                    format!(
                        "latent chunk holds {} sequences, expected {} (delete {} to re-render)",
                        part[0].dim(0)?,
                        chunk.len(),
                        dir.display()
                    ),
                ));
            }
            bar.inc(chunk.len() as u64);
            parts.push(part);
        }
        let cat = |k: usize| -> Result<Tensor> {
            let list: Vec<&Tensor> = parts.iter().map(|p| &p[k]).collect();
            Ok(Tensor::cat(&list, 0)?)
        };
        Ok(Self {
            tokens: cat(0)?,
            ego: cat(1)?,
            command: cat(2)?,
            future: cat(3)?,
        })
    }

    pub fn len(&self) -> usize {
        self.tokens.dim(0).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The world states z `[N, n + 1, T, c]` of every sequence under the (frozen) `encoder`.
    pub fn world_states(&self, encoder: &DynamicEncoder) -> Result<Tensor> {
        let mut out = Vec::new();
        let mut start = 0;
        while start < self.len() {
            let m = CHUNK.min(self.len() - start);
            let tokens = self.tokens.narrow(0, start, m)?;
            let ego = self.ego.narrow(0, start, m)?;
            out.push(encoder.forward(&encoder.tokens(&tokens, &ego)?)?.detach());
            start += m;
        }
        Ok(Tensor::cat(&out, 0)?)
    }
}
