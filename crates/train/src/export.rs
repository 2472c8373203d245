//! Writing the trained model: the model directory as served, or after stage 0 or 1 the static
//! encoder folder alone.

use unidwm_core::error::{Error, Result};
use unidwm_kernels::precision::Compute;
use unidwm_models::world_model::write_json;

use crate::trainer::Trainer;

impl Trainer {
    /// Writes the static encoder as a diffusers `AutoencoderDC` folder where the model
    /// directory keeps it (`OUT/static_encoder`).
    pub(crate) fn write_static_encoder(&self) -> Result<()> {
        let enc_dir = self.config.static_encoder_dir(&self.opts.out);
        std::fs::create_dir_all(&enc_dir).map_err(|e| Error::io(&enc_dir, e))?;
        write_json(&enc_dir.join("config.json"), &self.arch.hf_config())?;
        self.static_params
            .save(&enc_dir.join(self.arch.weights_name()))
    }

    /// Writes the trained model directory: `config.json` (marked trained), the component
    /// safetensors and the static encoder as a diffusers `AutoencoderDC` folder.
    pub fn write_model(&self) -> Result<()> {
        let dir = &self.opts.out;
        self.write_static_encoder()?;
        let averaged = self.averages.first();
        for (c, p) in &self.world {
            let p = averaged
                .and_then(|a| a.iter().find(|(ac, _)| ac == c))
                .map_or(p, |(_, avg)| avg);
            p.save(&dir.join(format!("{}.safetensors", c.name())))?;
        }
        let mut config = self.config.clone();
        config.trained = true;
        write_json(&dir.join("config.json"), &config)?;
        // The model must load as served.
        unidwm_models::world_model::WorldModel::load(dir, &self.device, Compute::F32)?;
        Ok(())
    }
}
