//! Scoring calibration without a reference attitude the way a user is affected.
//!
//! Case 2 (paper section 3.2) cannot recover the rigid part of the distortion: a rotation of the
//! whole field (two shifts and a roll) is indistinguishable from an attitude error. So:
//! - distortion left is scored *gauge-free*: per exposure, the best-fit rigid motion of the
//!   residuals `r = d - d_hat` is removed before the RMS ([`gauge_free_rms`]), and on a grid of
//!   true positions one rigid motion over the grid is removed ([`grid_gauge_free`]); Case 1 is
//!   scored the same way so the numbers compare;
//! - attitude error against truth is given as it is and after removing one constant rotation
//!   over the run, the alignment an operator calibrates once ([`attitude_stats`]).
//!
//! RMS values of 2-vectors are per star, `sqrt(mean(r_x^2 + r_y^2))`.

use crate::estimators::grnn::gauge::RigidFit;
use crate::estimators::interface::ErrorEstimator;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::DistortionField;
use nalgebra::Vector3;

/// One star to score: its exposure, where it was seen (px) and a 2-vector (px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StarVector {
    pub exposure: u64,
    pub x_px: f64,
    pub y_px: f64,
    pub v: [f64; 2],
}

/// RMS of the vectors after removing, per exposure, their best-fit rigid motion (equal weight per
/// star). Exposures with fewer than 3 stars fix no rigid motion and are left out. Returns the RMS
/// and the number of stars scored.
pub fn gauge_free_rms(stars: &[StarVector]) -> (f64, usize) {
    let mut sorted: Vec<&StarVector> = stars.iter().collect();
    sorted.sort_by_key(|s| s.exposure);
    let (mut sum, mut n) = (0.0, 0usize);
    for group in sorted.chunk_by(|a, b| a.exposure == b.exposure) {
        if group.len() < 3 {
            continue;
        }
        let mut fit = RigidFit::new();
        for s in group {
            fit.add(s.x_px, s.y_px, s.v, 1.0);
        }
        let Some(motion) = fit.solve() else { continue };
        for s in group {
            let g = motion.at(s.x_px, s.y_px);
            sum += (s.v[0] - g[0]).powi(2) + (s.v[1] - g[1]).powi(2);
            n += 1;
        }
    }
    ((sum / n.max(1) as f64).sqrt(), n)
}

/// Gauge-free residual and distortion RMS (px) of a map on a `points x points` grid of true
/// positions edge to edge: `r(x) = d(x) - d_hat(x + d(x))` with one rigid motion over the grid
/// removed from each field. A map with no estimate yet counts as zero correction.
pub fn grid_gauge_free(
    truth: &dyn DistortionField,
    estimator: &dyn ErrorEstimator,
    detector: &Detector,
    points: usize,
    p: &Covariates,
) -> (f64, f64) {
    let h = detector.half_extent_px();
    let n = points.max(2);
    let mut residual = Vec::with_capacity(n * n);
    let mut distortion = Vec::with_capacity(n * n);
    for iy in 0..n {
        for ix in 0..n {
            let x = -h + 2.0 * h * ix as f64 / (n - 1) as f64;
            let y = -h + 2.0 * h * iy as f64 / (n - 1) as f64;
            let d = truth.offset_px(x, y, p);
            let e = estimator
                .estimate(x + d[0], y + d[1], p)
                .unwrap_or([0.0, 0.0]);
            residual.push(StarVector {
                exposure: 0,
                x_px: x,
                y_px: y,
                v: [d[0] - e[0], d[1] - e[1]],
            });
            distortion.push(StarVector {
                exposure: 0,
                x_px: x,
                y_px: y,
                v: d,
            });
        }
    }
    (gauge_free_rms(&residual).0, gauge_free_rms(&distortion).0)
}

/// Attitude error statistics (arcsec): RMS cross-boresight (`hypot(e_x, e_y)`) and roll
/// (`e_z`), as they are and after removing the mean error vector (the constant rotation that
/// best explains the run, to first order).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AttitudeStats {
    pub cross_rms_arcsec: f64,
    pub roll_rms_arcsec: f64,
    pub cross_rms_aligned_arcsec: f64,
    pub roll_rms_aligned_arcsec: f64,
    pub count: usize,
}

/// Statistics of error rotation vectors `e` (rad, STU frame: `(q_est q_true^-1).scaled_axis()`).
pub fn attitude_stats(errors: &[Vector3<f64>]) -> AttitudeStats {
    let n = errors.len();
    if n == 0 {
        return AttitudeStats::default();
    }
    let mean = errors.iter().sum::<Vector3<f64>>() / n as f64;
    let to_arcsec = 180.0 / std::f64::consts::PI * 3600.0;
    let rms = |f: &dyn Fn(&Vector3<f64>) -> f64| {
        (errors.iter().map(|e| f(e).powi(2)).sum::<f64>() / n as f64).sqrt() * to_arcsec
    };
    AttitudeStats {
        cross_rms_arcsec: rms(&|e| e.x.hypot(e.y)),
        roll_rms_arcsec: rms(&|e| e.z),
        cross_rms_aligned_arcsec: rms(&|e| (e.x - mean.x).hypot(e.y - mean.y)),
        roll_rms_aligned_arcsec: rms(&|e| e.z - mean.z),
        count: n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rigid_motion_per_exposure_scores_zero_and_a_scale_does_not() {
        // Each exposure's residuals are a different rigid motion plus, in exposure 1, a plate
        // scale 1e-4 (x, y) on a symmetric pattern: the scale survives (it is not rigid), whole.
        let mut stars = Vec::new();
        for e in 0..2u64 {
            for (x, y) in [
                (-200.0, -200.0),
                (200.0, -200.0),
                (-200.0, 200.0),
                (200.0, 200.0),
            ] {
                let (tx, ty, w) = (0.1 * e as f64 - 0.05, 0.02, 1e-4 * (e as f64 + 1.0));
                let k = if e == 1 { 1e-4 } else { 0.0 };
                stars.push(StarVector {
                    exposure: e,
                    x_px: x,
                    y_px: y,
                    v: [tx - w * y + k * x, ty + w * x + k * y],
                });
            }
        }
        let (rms, n) = gauge_free_rms(&stars);
        assert_eq!(n, 8);
        // Exposure 1 leaves |k (x, y)| = 1e-4 x 282.8 px at 4 of the 8 stars.
        let expected = (4.0 * (1e-4f64 * 282.842_712).powi(2) / 8.0).sqrt();
        assert!((rms - expected).abs() < 1e-9, "{rms} vs {expected}");
    }

    #[test]
    fn a_constant_rotation_is_removed_by_alignment() {
        let arcsec = (1.0f64 / 3600.0).to_radians();
        // A constant (3, -4, 20)" plus +-1" alternating about x.
        let errors: Vec<Vector3<f64>> = (0..100)
            .map(|i| {
                let wobble = if i % 2 == 0 { 1.0 } else { -1.0 };
                Vector3::new(3.0 + wobble, -4.0, 20.0) * arcsec
            })
            .collect();
        let s = attitude_stats(&errors);
        // Raw cross-boresight: mean of (3 +- 1)^2 + 16 = 26.
        assert!((s.cross_rms_arcsec - 26f64.sqrt()).abs() < 1e-9);
        assert!((s.roll_rms_arcsec - 20.0).abs() < 1e-9);
        assert!((s.cross_rms_aligned_arcsec - 1.0).abs() < 1e-9);
        assert!(s.roll_rms_aligned_arcsec < 1e-9);
    }
}
