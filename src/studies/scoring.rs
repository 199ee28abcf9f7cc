//! Scoring a correction: the residual distortion after correction on a dense grid of true
//! positions, `r = F(x) - E[Y | x + F(x)]`, the one score every figure of the docs uses.
//!
//! The worst case is the largest `max(|r1|, |r2|)` over the grid; the RMS pools both axes.
//! Noise is left out: it is what no estimator can remove.

use crate::estimators::interface::ErrorEstimator;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::DistortionField;

/// Worst case and RMS of a residual field (px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    pub worst_px: f64,
    pub rms_px: f64,
}

/// The grid of true positions scored: `points` per side, from `-half + inset` to `half - inset`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreGrid {
    pub points: usize,
    pub inset_px: f64,
}

impl ScoreGrid {
    /// 101 x 101 points edge to edge (as `reproduce` scores).
    pub const EDGE_TO_EDGE: Self = Self {
        points: 101,
        inset_px: 0.0,
    };
    /// 101 x 101 points inset 6 px from the detector edge (the calibrate acceptance grid).
    pub const INSET_6: Self = Self {
        points: 101,
        inset_px: 6.0,
    };

    /// The grid coordinates along one axis.
    pub fn axis(&self, detector: &Detector) -> Vec<f64> {
        let h = detector.half_extent_px() - self.inset_px;
        let n = self.points.max(2);
        (0..n)
            .map(|i| -h + 2.0 * h * i as f64 / (n - 1) as f64)
            .collect()
    }
}

/// The residual field `r` at every grid point, row-major (y outer), with no correction when
/// `estimator` is `None`.
pub fn residual_field(
    truth: &dyn DistortionField,
    estimator: Option<&dyn ErrorEstimator>,
    detector: &Detector,
    grid: &ScoreGrid,
    p: &Covariates,
) -> Vec<[f64; 2]> {
    let axis = grid.axis(detector);
    let mut out = Vec::with_capacity(axis.len() * axis.len());
    for &y in &axis {
        for &x in &axis {
            let f = truth.offset_px(x, y, p);
            let e = estimator
                .and_then(|est| est.estimate(x + f[0], y + f[1], p))
                .unwrap_or([0.0, 0.0]);
            out.push([f[0] - e[0], f[1] - e[1]]);
        }
    }
    out
}

/// Worst case and pooled RMS of a residual field.
pub fn summarize(residuals: &[[f64; 2]]) -> Score {
    let worst_px = residuals
        .iter()
        .flat_map(|r| [r[0].abs(), r[1].abs()])
        .fold(0.0, f64::max);
    let sum_sq: f64 = residuals.iter().map(|r| r[0] * r[0] + r[1] * r[1]).sum();
    Score {
        worst_px,
        rms_px: (sum_sq / (2 * residuals.len().max(1)) as f64).sqrt(),
    }
}

/// Score an estimator (or no correction) against a truth field.
pub fn score(
    truth: &dyn DistortionField,
    estimator: Option<&dyn ErrorEstimator>,
    detector: &Detector,
    grid: &ScoreGrid,
    p: &Covariates,
) -> Score {
    summarize(&residual_field(truth, estimator, detector, grid, p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::distortion::{Shape, ShapeField};

    #[test]
    fn uncorrected_paper_pattern_scores_its_amplitude() {
        let d = Detector::default();
        let f = ShapeField::new(Shape::Paper, &d, 0.1);
        let s = score(
            &f,
            None,
            &d,
            &ScoreGrid::EDGE_TO_EDGE,
            &Covariates::default(),
        );
        // The 101-point grid hits u = +-0.5 exactly, where sin(pi u) cos(0) = 1.
        assert!((s.worst_px - 0.1).abs() < 1e-12, "{s:?}");
        // RMS of sin(pi u) cos(pi v / 2) over the square: sqrt(1/2 * 1/2) = 0.5 (continuum).
        assert!((s.rms_px - 0.05).abs() < 0.002, "{s:?}");
        let axis = ScoreGrid::INSET_6.axis(&d);
        assert_eq!((axis[0], axis[100]), (-250.0, 250.0));
    }
}
