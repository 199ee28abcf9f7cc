//! `[detector]` and `[mounting]`: the tracker's detector and how it sits on the body.

use serde::Deserialize;

/// `[detector]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorFile {
    pub pixels: u32,
    pub fov_deg: f64,
}

impl Default for DetectorFile {
    fn default() -> Self {
        Self {
            pixels: 512,
            fov_deg: 8.0,
        }
    }
}

/// `[mounting]`: nominal body -> STU rotation `T_bar` (eq 5) as 1-2-3 Euler angles.
#[derive(Debug, Clone, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct MountingFile {
    pub euler123_deg: [f64; 3],
}
