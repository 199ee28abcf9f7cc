//! `[detector]` and `[mounting]`: the tracker's detector and how it sits on the body.

use crate::config::error::{key_error, ConfigError};
use crate::measurement::detector::Detector;
use crate::measurement::geometry::euler123;
use nalgebra::{Rotation3, UnitQuaternion, Vector3};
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

impl DetectorFile {
    /// Check `[detector]` and build the detector it describes.
    pub(crate) fn validate(&self) -> Result<Detector, ConfigError> {
        Detector::new(self.pixels, self.fov_deg).map_err(|e| key_error("detector", e.to_string()))
    }
}

/// `[mounting]`: nominal body -> STU rotation `T_bar` (eq 5) as 1-2-3 Euler angles.
#[derive(Debug, Clone, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct MountingFile {
    pub euler123_deg: [f64; 3],
}

impl MountingFile {
    /// Check `[mounting]` and resolve it into the body -> STU rotation.
    pub(crate) fn validate(&self) -> Result<UnitQuaternion<f64>, ConfigError> {
        let angles = self.euler123_deg;
        if angles.iter().any(|a| !a.is_finite()) {
            return Err(key_error("mounting.euler123_deg", "angles must be finite"));
        }
        let t_bar = euler123(&Vector3::new(angles[0], angles[1], angles[2]).map(f64::to_radians));
        Ok(UnitQuaternion::from_rotation_matrix(
            &Rotation3::from_matrix_unchecked(t_bar),
        ))
    }
}
