//! diffusers' `AutoencoderDC` config: its fields with diffusers' defaults, checked and resolved
//! per stage.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use unidwm_kernels::ops::Unary;

/// A config field that is either one value for every stage or a list with one per stage.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PerStage<T> {
    One(T),
    Each(Vec<T>),
}

impl<T: Clone> PerStage<T> {
    pub(super) fn resolve(
        &self,
        stages: usize,
        field: &str,
    ) -> std::result::Result<Vec<T>, String> {
        match self {
            PerStage::One(v) => Ok(vec![v.clone(); stages]),
            PerStage::Each(v) if v.len() == stages => Ok(v.clone()),
            PerStage::Each(v) => Err(format!(
                "`{field}` has {} entries, expected one per stage ({stages})",
                v.len()
            )),
        }
    }
}

/// The fields of diffusers' `AutoencoderDC` config. Defaults are diffusers' own, so a
/// `config.json` that omits a field means the same thing here.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DcAeConfig {
    #[serde(default = "d::in_channels")]
    pub in_channels: usize,
    #[serde(default = "d::latent_channels")]
    pub latent_channels: usize,
    #[serde(default = "d::attention_head_dim")]
    pub attention_head_dim: usize,
    #[serde(default = "d::block_types")]
    pub encoder_block_types: PerStage<String>,
    #[serde(default = "d::block_types")]
    pub decoder_block_types: PerStage<String>,
    #[serde(default = "d::block_out_channels")]
    pub encoder_block_out_channels: Vec<usize>,
    #[serde(default = "d::block_out_channels")]
    pub decoder_block_out_channels: Vec<usize>,
    #[serde(default = "d::encoder_layers_per_block")]
    pub encoder_layers_per_block: Vec<usize>,
    #[serde(default = "d::decoder_layers_per_block")]
    pub decoder_layers_per_block: Vec<usize>,
    #[serde(default = "d::qkv_multiscales")]
    pub encoder_qkv_multiscales: Vec<Vec<usize>>,
    #[serde(default = "d::qkv_multiscales")]
    pub decoder_qkv_multiscales: Vec<Vec<usize>>,
    #[serde(default = "d::upsample_block_type")]
    pub upsample_block_type: String,
    #[serde(default = "d::downsample_block_type")]
    pub downsample_block_type: String,
    #[serde(default = "d::norm_types")]
    pub decoder_norm_types: PerStage<String>,
    #[serde(default = "d::act_fns")]
    pub decoder_act_fns: PerStage<String>,
    #[serde(default = "d::yes")]
    pub encoder_out_shortcut: bool,
    #[serde(default = "d::yes")]
    pub decoder_in_shortcut: bool,
    #[serde(default = "d::conv_act_fn")]
    pub decoder_conv_act_fn: String,
    #[serde(default = "d::scaling_factor")]
    pub scaling_factor: f64,
}

/// diffusers' defaults for `AutoencoderDC.__init__`.
pub(super) mod d {
    use super::PerStage;
    pub fn in_channels() -> usize {
        3
    }
    pub fn latent_channels() -> usize {
        32
    }
    pub fn attention_head_dim() -> usize {
        32
    }
    pub fn block_types() -> PerStage<String> {
        PerStage::One("ResBlock".into())
    }
    pub fn block_out_channels() -> Vec<usize> {
        vec![128, 256, 512, 512, 1024, 1024]
    }
    pub fn encoder_layers_per_block() -> Vec<usize> {
        vec![2, 2, 2, 3, 3, 3]
    }
    pub fn decoder_layers_per_block() -> Vec<usize> {
        vec![3, 3, 3, 3, 3, 3]
    }
    pub fn qkv_multiscales() -> Vec<Vec<usize>> {
        vec![vec![], vec![], vec![], vec![5], vec![5], vec![5]]
    }
    pub fn upsample_block_type() -> String {
        "pixel_shuffle".into()
    }
    pub fn downsample_block_type() -> String {
        "pixel_unshuffle".into()
    }
    pub fn norm_types() -> PerStage<String> {
        PerStage::One("rms_norm".into())
    }
    pub fn act_fns() -> PerStage<String> {
        PerStage::One("silu".into())
    }
    pub fn yes() -> bool {
        true
    }
    pub fn conv_act_fn() -> String {
        "relu".into()
    }
    pub fn scaling_factor() -> f64 {
        1.0
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum BlockType {
    Res,
    EfficientVit,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum NormType {
    Rms,
    Batch,
}

/// One stage of the encoder or decoder, with every per-stage field resolved.
#[derive(Debug, Clone)]
pub(super) struct Stage {
    pub(super) block: BlockType,
    pub(super) channels: usize,
    pub(super) layers: usize,
    pub(super) multiscales: Vec<usize>,
    pub(super) norm: NormType,
    pub(super) act: Act,
}

/// The config with every field checked and resolved per stage.
#[derive(Debug, Clone)]
pub(super) struct Resolved {
    pub(super) encoder: Vec<Stage>,
    pub(super) decoder: Vec<Stage>,
    /// `downsample_block_type == "pixel_unshuffle"` (else strided conv).
    pub(super) unshuffle: bool,
    /// `upsample_block_type == "interpolate"` (else pixel shuffle).
    pub(super) interpolate: bool,
    pub(super) conv_act: Act,
}

/// Activations as diffusers' `get_activation` names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Act {
    Fast(Unary),
    Mish,
}

impl Act {
    pub(super) fn from_name(field: &str, name: &str) -> std::result::Result<Self, String> {
        Ok(match name {
            "silu" | "swish" => Act::Fast(Unary::Silu),
            "relu" => Act::Fast(Unary::Relu),
            // nn.GELU(): the exact erf form.
            "gelu" => Act::Fast(Unary::GeluErf),
            "mish" => Act::Mish,
            other => {
                return Err(format!(
                    "`{field}`: unsupported activation `{other}` (supported: silu, swish, relu, \
                     gelu, mish)"
                ))
            }
        })
    }

    pub(super) fn forward(self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Act::Fast(u) => u.forward(x),
            // x * tanh(softplus(x)), as torch's mish.
            Act::Mish => x.mul(&(x.exp()? + 1.0)?.log()?.tanh()?),
        }
    }
}

impl DcAeConfig {
    // One argument per config field that is resolved per stage.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn stages(
        &self,
        side: &str,
        channels: &[usize],
        layers: &[usize],
        block_types: &PerStage<String>,
        multiscales: &[Vec<usize>],
        norms: Option<&PerStage<String>>,
        acts: Option<&PerStage<String>>,
    ) -> std::result::Result<Vec<Stage>, String> {
        let n = channels.len();
        if n == 0 {
            return Err(format!("`{side}_block_out_channels` is empty"));
        }
        if layers.len() != n {
            return Err(format!(
                "`{side}_layers_per_block` has {} entries, expected one per stage ({n})",
                layers.len()
            ));
        }
        if multiscales.len() != n {
            return Err(format!(
                "`{side}_qkv_multiscales` has {} entries, expected one per stage ({n})",
                multiscales.len()
            ));
        }
        let blocks = block_types.resolve(n, &format!("{side}_block_types"))?;
        // The encoder always uses rms_norm + silu; the decoder's are configurable.
        let norms = match norms {
            Some(v) => v.resolve(n, "decoder_norm_types")?,
            None => vec!["rms_norm".to_string(); n],
        };
        let acts = match acts {
            Some(v) => v.resolve(n, "decoder_act_fns")?,
            None => vec!["silu".to_string(); n],
        };
        let mut stages = Vec::with_capacity(n);
        for i in 0..n {
            let block = match blocks[i].as_str() {
                "ResBlock" => BlockType::Res,
                "EfficientViTBlock" => BlockType::EfficientVit,
                other => {
                    return Err(format!(
                        "`{side}_block_types[{i}]`: unsupported block type `{other}` \
                         (supported: ResBlock, EfficientViTBlock)"
                    ))
                }
            };
            let norm = match norms[i].as_str() {
                "rms_norm" => NormType::Rms,
                "batch_norm" => NormType::Batch,
                other => {
                    return Err(format!(
                        "`decoder_norm_types[{i}]`: unsupported norm type `{other}` \
                         (supported: rms_norm, batch_norm)"
                    ))
                }
            };
            let act = Act::from_name(&format!("{side}_act_fns[{i}]"), &acts[i])?;
            if channels[i] == 0 {
                return Err(format!("`{side}_block_out_channels[{i}]` is 0"));
            }
            if i > 0 && layers[i] == 0 {
                return Err(format!(
                    "`{side}_layers_per_block[{i}]` is 0: only the first stage may have no layers"
                ));
            }
            if i == 0 && layers[0] == 0 && n < 2 {
                return Err(format!(
                    "`{side}_layers_per_block[0]` is 0 but there is no second stage"
                ));
            }
            if block == BlockType::EfficientVit && layers[i] > 0 {
                if channels[i] < self.attention_head_dim {
                    return Err(format!(
                        "`{side}_block_out_channels[{i}]` = {} is smaller than \
                         `attention_head_dim` = {}: an EfficientViTBlock needs at least one head",
                        channels[i], self.attention_head_dim
                    ));
                }
                if let Some(k) = multiscales[i].iter().find(|k| **k % 2 == 0) {
                    return Err(format!(
                        "`{side}_qkv_multiscales[{i}]`: kernel size {k} is not odd"
                    ));
                }
            }
            stages.push(Stage {
                block,
                channels: channels[i],
                layers: layers[i],
                multiscales: multiscales[i].clone(),
                norm,
                act,
            });
        }
        Ok(stages)
    }

    /// Checks every field against what the architecture supports and resolves the per-stage
    /// lists. Errors name the field.
    pub(super) fn resolve(&self) -> std::result::Result<Resolved, String> {
        if self.in_channels == 0 || self.latent_channels == 0 {
            return Err("`in_channels` and `latent_channels` must be positive".into());
        }
        if self.attention_head_dim == 0 {
            return Err("`attention_head_dim` must be positive".into());
        }
        let unshuffle = match self.downsample_block_type.as_str() {
            "pixel_unshuffle" => true,
            "conv" => false,
            other => {
                return Err(format!(
                    "`downsample_block_type`: unsupported `{other}` (supported: pixel_unshuffle, \
                     conv)"
                ))
            }
        };
        let interpolate = match self.upsample_block_type.as_str() {
            "pixel_shuffle" => false,
            "interpolate" => true,
            other => {
                return Err(format!(
                    "`upsample_block_type`: unsupported `{other}` (supported: pixel_shuffle, \
                     interpolate)"
                ))
            }
        };
        let encoder = self.stages(
            "encoder",
            &self.encoder_block_out_channels,
            &self.encoder_layers_per_block,
            &self.encoder_block_types,
            &self.encoder_qkv_multiscales,
            None,
            None,
        )?;
        let decoder = self.stages(
            "decoder",
            &self.decoder_block_out_channels,
            &self.decoder_layers_per_block,
            &self.decoder_block_types,
            &self.decoder_qkv_multiscales,
            Some(&self.decoder_norm_types),
            Some(&self.decoder_act_fns),
        )?;
        // Channel arithmetic of the down / up blocks and shortcuts (diffusers would fail on a
        // shape mismatch at run time).
        for (i, pair) in encoder.windows(2).enumerate() {
            let (cin, cout) = (pair[0].channels, pair[1].channels);
            if pair[0].layers > 0 && (unshuffle && cout % 4 != 0 || (cin * 4) % cout != 0) {
                return Err(format!(
                    "`encoder_block_out_channels`: no pixel-unshuffle shortcut from {cin} to \
                     {cout} channels (stage {i})"
                ));
            }
        }
        if encoder[0].layers == 0 && unshuffle && encoder[1].channels % 4 != 0 {
            return Err(format!(
                "`encoder_block_out_channels[1]` = {} is not divisible by 4 (conv_in downsamples \
                 by pixel unshuffle)",
                encoder[1].channels
            ));
        }
        for (i, pair) in decoder.windows(2).enumerate() {
            let (cout, cin) = (pair[0].channels, pair[1].channels);
            if pair[0].layers > 0 && (cout * 4) % cin != 0 {
                return Err(format!(
                    "`decoder_block_out_channels`: no pixel-shuffle shortcut from {cin} to \
                     {cout} channels (stage {i})"
                ));
            }
        }
        let enc_last = encoder[encoder.len() - 1].channels;
        if self.encoder_out_shortcut && enc_last % self.latent_channels != 0 {
            return Err(format!(
                "`encoder_out_shortcut`: {enc_last} channels do not average into {} latent channels",
                self.latent_channels
            ));
        }
        let dec_last = decoder[decoder.len() - 1].channels;
        if self.decoder_in_shortcut && dec_last % self.latent_channels != 0 {
            return Err(format!(
                "`decoder_in_shortcut`: {} latent channels do not repeat into {dec_last}",
                self.latent_channels
            ));
        }
        let conv_act = Act::from_name("decoder_conv_act_fn", &self.decoder_conv_act_fn)?;
        Ok(Resolved {
            encoder,
            decoder,
            unshuffle,
            interpolate,
            conv_act,
        })
    }

    /// Checks the invariants the architecture relies on.
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.resolve().map(|_| ())
    }

    /// Spatial downsampling factor of the encoder.
    pub fn spatial_compression(&self) -> usize {
        1 << self.encoder_block_out_channels.len().saturating_sub(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_errors_name_the_field() {
        let cfg: DcAeConfig = serde_json::from_value(serde_json::json!({
            "encoder_block_types": ["ResBlock", "ResBlock", "ResBlock", "Bogus", "ResBlock", "ResBlock"]
        }))
        .unwrap();
        let err = cfg.validate().unwrap_err();
        assert!(
            err.contains("encoder_block_types[3]") && err.contains("`Bogus`"),
            "{err}"
        );
        let cfg: DcAeConfig =
            serde_json::from_value(serde_json::json!({"downsample_block_type": "avgpool"}))
                .unwrap();
        assert!(cfg
            .validate()
            .unwrap_err()
            .contains("downsample_block_type"));
        let cfg: DcAeConfig =
            serde_json::from_value(serde_json::json!({"decoder_norm_types": "layer_norm"}))
                .unwrap();
        assert!(cfg
            .validate()
            .unwrap_err()
            .contains("decoder_norm_types[0]"));
        let cfg: DcAeConfig = serde_json::from_value(serde_json::json!({})).unwrap();
        assert!(cfg.validate().is_ok());
    }
}
