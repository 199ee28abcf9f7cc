//! Two-dimensional Legendre polynomial least squares: the parametric calibration users would
//! otherwise pick, kept as the baseline the GRNN is compared with.
//!
//! The error profile is fitted as `Y_k = sum c_ij P_i(u) P_j(v)` over total degree `i + j <= D`,
//! with `u = x' / half`, `v = y' / half` the measured position scaled to [-1, 1]. The degree is
//! chosen by the PRESS statistic (the exact leave-one-out error of a linear least-squares fit,
//! `e_i / (1 - h_ii)`), so the comparison with the cross-validated GRNN is fair.

use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::Sample;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::support::polynomial::legendre;
use nalgebra::{DMatrix, DVector};

/// A fitted 2-D Legendre model.
#[derive(Debug, Clone)]
pub struct LegendreFit {
    degree: usize,
    half_px: f64,
    terms: Vec<(usize, usize)>,
    coefficients: [DVector<f64>; 2],
    /// Leave-one-out RMS (both axes) of this degree, px.
    pub press_rms_px: f64,
}

fn terms_of_degree(degree: usize) -> Vec<(usize, usize)> {
    (0..=degree)
        .flat_map(|total| (0..=total).map(move |i| (i, total - i)))
        .collect()
}

impl LegendreFit {
    /// Fit at one total degree; `None` if there are fewer samples than terms or the fit is singular.
    pub fn fit(samples: &[Sample], detector: &Detector, degree: usize) -> Option<Self> {
        let half_px = detector.half_extent_px();
        let terms = terms_of_degree(degree);
        let (n, m) = (samples.len(), terms.len());
        if n <= m {
            return None;
        }
        let design = DMatrix::from_fn(n, m, |r, c| {
            let (i, j) = terms[c];
            legendre(i, samples[r].x_meas_px / half_px)
                * legendre(j, samples[r].y_meas_px / half_px)
        });
        let qr = design.clone().qr();
        let q = qr.q();
        let r = qr.r();
        let mut coefficients = [DVector::zeros(m), DVector::zeros(m)];
        let mut press = 0.0;
        let leverage: Vec<f64> = (0..n).map(|row| q.row(row).norm_squared()).collect();
        for (axis, coefficient) in coefficients.iter_mut().enumerate() {
            let y = DVector::from_iterator(n, samples.iter().map(|s| s.error_px[axis]));
            let qty = q.transpose() * &y;
            *coefficient = r.solve_upper_triangular(&qty)?;
            let fitted = &design * &*coefficient;
            for row in 0..n {
                let h = leverage[row];
                if h >= 1.0 - 1e-12 {
                    return None;
                }
                press += ((y[row] - fitted[row]) / (1.0 - h)).powi(2);
            }
        }
        Some(Self {
            degree,
            half_px,
            terms,
            coefficients,
            press_rms_px: (press / (2 * n) as f64).sqrt(),
        })
    }

    /// Fit every degree from 1 to `max_degree` and keep the one with the lowest PRESS.
    pub fn fit_best(samples: &[Sample], detector: &Detector, max_degree: usize) -> Option<Self> {
        (1..=max_degree)
            .filter_map(|d| Self::fit(samples, detector, d))
            .min_by(|a, b| a.press_rms_px.total_cmp(&b.press_rms_px))
    }

    /// The total degree chosen.
    pub fn degree(&self) -> usize {
        self.degree
    }
}

impl ErrorEstimator for LegendreFit {
    fn estimate(&self, x_meas_px: f64, y_meas_px: f64, _p: &Covariates) -> Option<[f64; 2]> {
        let (u, v) = (x_meas_px / self.half_px, y_meas_px / self.half_px);
        let mut out = [0.0; 2];
        for (c, &(i, j)) in self.terms.iter().enumerate() {
            let basis = legendre(i, u) * legendre(j, v);
            out[0] += self.coefficients[0][c] * basis;
            out[1] += self.coefficients[1][c] * basis;
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::support::rng::SimRng;

    #[test]
    fn recurrence_matches_closed_forms() {
        for x in [-1.0, -0.3, 0.0, 0.7, 1.0] {
            assert!((legendre(2, x) - 0.5 * (3.0 * x * x - 1.0)).abs() < 1e-15);
            assert!((legendre(3, x) - 0.5 * (5.0 * x * x * x - 3.0 * x)).abs() < 1e-15);
            let p5 = (63.0 * x.powi(5) - 70.0 * x.powi(3) + 15.0 * x) / 8.0;
            assert!((legendre(5, x) - p5).abs() < 1e-14);
        }
    }

    #[test]
    fn recovers_a_polynomial_field_and_picks_its_degree() {
        let d = Detector::default();
        let mut rng = SimRng::new(3);
        let f = |u: f64, v: f64| [0.05 * u * u * v - 0.02 * v, 0.03 * u * v];
        let samples: Vec<Sample> = (0..600)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                let e = f(x / 256.0, y / 256.0);
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: [e[0] + 1e-4 * rng.normal(), e[1] + 1e-4 * rng.normal()],
                }
            })
            .collect();
        let fit = LegendreFit::fit_best(&samples, &d, 8).unwrap();
        assert!(fit.degree() >= 3);
        let got = fit.estimate(100.0, -200.0, &Covariates::default()).unwrap();
        let want = f(100.0 / 256.0, -200.0 / 256.0);
        assert!((got[0] - want[0]).abs() < 1e-4 && (got[1] - want[1]).abs() < 1e-4);
    }
}
