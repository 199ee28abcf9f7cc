//! The truth measurement model: eq 12-13, `x' = x + F(x, y, p) + eta`.
//!
//! `F` is the sum of
//! - a base field: a built-in [`Shape`](stu_hil::measurement::distortion::Shape) or a distortion grid CSV
//!   (the library's [`ShapeField`] / [`DistortionGrid`]),
//! - a plate-scale term in the optics temperature, `k (T_opt - mean) (x, y)`,
//! - a shift with the CCD temperature, `s (T_ccd - mean)`,
//! - an optional high-frequency pixel-phase (S-curve) error `A sin(2 pi phase)` per axis, with
//!   `phase = x - (floor(x) + 1/2)` so it is zero at pixel centres and at pixel edges.
//!
//! The temperatures follow an orbital cycle (sinusoid; optics lag behind the CCD). The noise
//! `eta` is white with a noise-equivalent angle that grows as `10^(0.2 (V - ref))` (photon
//! noise: sigma ~ 1/sqrt(flux)).

use std::f64::consts::TAU;

use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::DistortionGrid;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::support::rng::SimRng;

use crate::cli::{DistortionSource, TrackerAttitudeModel, TruthConfig};
use crate::error::SimError;

/// Largest centroid noise sigma, px: faint stars are not allowed to wander off wholesale.
const MAX_NEA_PX: f64 = 2.0;

/// Temperatures of one exposure, degC.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Temperatures {
    /// CCD temperature.
    pub ccd_c: f64,
    /// Optics temperature.
    pub optics_c: f64,
}

enum Base {
    None,
    Shape(ShapeField),
    Grid(DistortionGrid),
}

/// The full truth field `F(x, y, p)` of this emulator; usable by scoring code as any
/// [`DistortionField`].
pub struct TruthField {
    base: Base,
    config: TruthConfig,
}

impl TruthField {
    /// Build the field; reads the grid CSV if one is configured.
    pub fn new(config: &TruthConfig, detector: &Detector) -> Result<Self, SimError> {
        let base = match &config.distortion {
            DistortionSource::None => Base::None,
            DistortionSource::Shape(shape, amp) => {
                Base::Shape(ShapeField::new(shape.clone(), detector, *amp))
            }
            DistortionSource::Grid(path) => Base::Grid(DistortionGrid::read_csv(path)?),
        };
        Ok(Self {
            base,
            config: config.clone(),
        })
    }

    /// Temperatures at simulated time `t_s` on the orbital cycle.
    pub fn temperatures(&self, t_s: f64) -> Temperatures {
        let c = &self.config;
        let w = TAU / c.orbit_period_s;
        Temperatures {
            ccd_c: c.ccd_temp_c + c.ccd_temp_amp_c * (w * t_s).sin(),
            optics_c: c.optics_temp_c + c.optics_temp_amp_c * (w * (t_s - c.optics_lag_s)).sin(),
        }
    }

    /// Centroid noise sigma per axis for a star of magnitude `vmag`, px.
    pub fn nea_px(&self, vmag: f64) -> f64 {
        let c = &self.config;
        (c.nea_px * 10f64.powf(0.2 * (vmag - c.nea_ref_mag))).min(MAX_NEA_PX)
    }

    /// Noise of the reported magnitude, mag.
    pub fn mag_noise(&self) -> f64 {
        self.config.mag_noise
    }

    /// How the tracker's own attitude is made, if it reports one.
    pub fn tracker_attitude(&self) -> Option<TrackerAttitudeModel> {
        self.config.tracker_attitude
    }

    /// One measurement, eq 12-13: `(distorted, measured)` centroids for a true centroid.
    pub fn measure(
        &self,
        x_px: f64,
        y_px: f64,
        vmag: f64,
        p: &Covariates,
        rng: &mut SimRng,
    ) -> ([f64; 2], [f64; 2]) {
        let [dx, dy] = self.offset_px(x_px, y_px, p);
        let dist = [x_px + dx, y_px + dy];
        let sigma = self.nea_px(vmag);
        let meas = [
            dist[0] + sigma * rng.normal(),
            dist[1] + sigma * rng.normal(),
        ];
        (dist, meas)
    }
}

fn pixel_phase(v: f64) -> f64 {
    v - (v.floor() + 0.5)
}

impl DistortionField for TruthField {
    fn offset_px(&self, x_px: f64, y_px: f64, p: &Covariates) -> [f64; 2] {
        let c = &self.config;
        let [mut dx, mut dy] = match &self.base {
            Base::None => [0.0, 0.0],
            Base::Shape(f) => f.offset_px(x_px, y_px, p),
            Base::Grid(g) => g.offset_px(x_px, y_px, p),
        };
        let scale = c.plate_scale_per_c * (p.optics_temp_c - c.optics_temp_c);
        dx += scale * x_px;
        dy += scale * y_px;
        let dt_ccd = p.ccd_temp_c - c.ccd_temp_c;
        dx += c.ccd_shift_px_per_c[0] * dt_ccd;
        dy += c.ccd_shift_px_per_c[1] * dt_ccd;
        if c.s_curve_px > 0.0 {
            dx += c.s_curve_px * (TAU * pixel_phase(x_px)).sin();
            dy += c.s_curve_px * (TAU * pixel_phase(y_px)).sin();
        }
        [dx, dy]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_phase_is_zero_at_centres() {
        assert!(pixel_phase(0.5).abs() < 1e-12);
        assert!(pixel_phase(-255.5).abs() < 1e-12);
        assert!((pixel_phase(1.0) + 0.5).abs() < 1e-12);
    }
}
