//! `[checkpoint]`: where and how often the learned state is saved.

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
