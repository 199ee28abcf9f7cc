//! `[checkpoint]`: where and how often the learned state is saved.

use crate::config::error::{positive, ConfigError};
use serde::Deserialize;
use std::path::PathBuf;

/// `[checkpoint]`. An empty `path` switches checkpoints off.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointFile {
    pub path: Option<PathBuf>,
    pub every_s: f64,
}

impl Default for CheckpointFile {
    fn default() -> Self {
        Self {
            path: Some(PathBuf::from("stu-hil-model.ckpt")),
            every_s: 10.0,
        }
    }
}

impl CheckpointFile {
    /// Check `[checkpoint]` and resolve where checkpoints go (`None`: off, an empty path).
    pub(crate) fn validate(&self) -> Result<Option<PathBuf>, ConfigError> {
        if self.path.is_some() {
            positive("checkpoint.every_s", self.every_s)?;
        }
        Ok(self.path.clone().filter(|p| !p.as_os_str().is_empty()))
    }
}
