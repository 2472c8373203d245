//! What to render, and the check of a forced command.

use unidwm_core::domain::DrivingCommand;
use unidwm_core::error::{Error, Result};

/// What to render.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOptions {
    pub height: usize,
    pub width: usize,
    /// RGB anti-aliasing: the mean of supersample x supersample sub-pixel samples.
    pub supersample: usize,
    /// Forces an intersection scenario with this turn (left, straight or right).
    pub command: Option<DrivingCommand>,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            height: 64,
            width: 112,
            supersample: 2,
            command: None,
        }
    }
}

impl SimOptions {
    pub fn validate(&self) -> Result<()> {
        if self.height == 0 || self.width == 0 {
            return Err(Error::invalid(format!(
                "sim: image size {}x{} must be positive",
                self.height, self.width
            )));
        }
        if self.height > 4096 || self.width > 4096 {
            return Err(Error::invalid(format!(
                "sim: image size {}x{} is larger than 4096x4096",
                self.height, self.width
            )));
        }
        if !(1..=8).contains(&self.supersample) {
            return Err(Error::invalid(format!(
                "sim: supersample {} must be 1 to 8",
                self.supersample
            )));
        }
        check_command(self.command)
    }
}

pub(crate) fn check_command(command: Option<DrivingCommand>) -> Result<()> {
    if command == Some(DrivingCommand::Unknown) {
        return Err(Error::invalid(
            "sim: a forced command must be left, straight or right",
        ));
    }
    Ok(())
}
