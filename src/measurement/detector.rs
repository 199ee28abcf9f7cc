//! The detector: pixel frame <-> normalised focal-plane coordinates (eq 10-11).
//!
//! Pixel frame (docs/design.md "Units and frames"): `x_px` grows with column index, `y_px` with row
//! index, 0 at the detector centre (the optical axis); pixel centres at +-0.5 ... +-255.5 for 512
//! px. The estimator works at unit focal length, `x = x_px / f_px` with `f_px = (N/2) / tan(FOV/2)`
//! (3660.97 px for the default 8 deg, 512 px detector).

use thiserror::Error;

/// A square detector behind an ideal pinhole of the given full field of view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detector {
    /// Pixels along each side.
    pub pixels: u32,
    /// Full field of view along each side, degrees.
    pub fov_deg: f64,
}

/// A detector description that cannot be used.
#[derive(Debug, Error, PartialEq)]
pub enum DetectorError {
    #[error("detector pixel count {0} is out of range (2..=65536)")]
    Pixels(u32),
    #[error("detector field of view {0} deg is out of range (0 < fov < 120)")]
    FieldOfView(f64),
}

impl Default for Detector {
    /// The paper's section 5 tracker: 8 deg field of view, 512 x 512 pixels.
    fn default() -> Self {
        Self {
            pixels: 512,
            fov_deg: 8.0,
        }
    }
}

impl Detector {
    /// A checked detector.
    pub fn new(pixels: u32, fov_deg: f64) -> Result<Self, DetectorError> {
        if !(2..=65536).contains(&pixels) {
            return Err(DetectorError::Pixels(pixels));
        }
        if !(fov_deg > 0.0 && fov_deg < 120.0) {
            return Err(DetectorError::FieldOfView(fov_deg));
        }
        Ok(Self { pixels, fov_deg })
    }

    /// Half the side in pixels: the detector spans `[-half, half]` on both axes.
    pub fn half_extent_px(&self) -> f64 {
        f64::from(self.pixels) / 2.0
    }

    /// Focal length in pixels, `f_px = (N/2) / tan(FOV/2)`.
    pub fn focal_px(&self) -> f64 {
        self.half_extent_px() / (self.fov_deg.to_radians() / 2.0).tan()
    }

    /// Pixel -> unit-focal-length coordinates.
    pub fn to_normalised(&self, x_px: f64, y_px: f64) -> (f64, f64) {
        let f = self.focal_px();
        (x_px / f, y_px / f)
    }

    /// Unit-focal-length -> pixel coordinates.
    pub fn to_pixels(&self, x: f64, y: f64) -> (f64, f64) {
        let f = self.focal_px();
        (x * f, y * f)
    }

    /// A length at unit focal length (the paper's "rad") in pixels.
    pub fn length_to_px(&self, normalised: f64) -> f64 {
        normalised * self.focal_px()
    }

    /// Whether a finite pixel position lies on the detector (edges included).
    pub fn contains(&self, x_px: f64, y_px: f64) -> bool {
        let h = self.half_extent_px();
        x_px.is_finite() && y_px.is_finite() && x_px.abs() <= h && y_px.abs() <= h
    }

    /// Angle (rad) from the boresight to the detector corner: the cone a field query must cover.
    pub fn corner_half_angle(&self) -> f64 {
        (std::f64::consts::SQRT_2 * (self.fov_deg.to_radians() / 2.0).tan()).atan()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_focal_length_matches_design() {
        let d = Detector::default();
        // docs/design.md: f_px = 256 / tan(4 deg) = 3660.97 px; the paper's sigma 0.042 = 153.8 px.
        assert!((d.focal_px() - 3660.97).abs() < 0.01, "{}", d.focal_px());
        assert!((d.length_to_px(0.042) - 153.8).abs() < 0.05);
        let (x, y) = d.to_normalised(256.0, -128.0);
        assert!((x - (4.0f64).to_radians().tan()).abs() < 1e-15);
        assert!((d.to_pixels(x, y).1 + 128.0).abs() < 1e-12);
        assert!(
            d.contains(256.0, -256.0) && !d.contains(256.01, 0.0) && !d.contains(f64::NAN, 0.0)
        );
        assert_eq!(Detector::new(1, 8.0), Err(DetectorError::Pixels(1)));
        assert!(Detector::new(512, f64::NAN).is_err());
    }
}
