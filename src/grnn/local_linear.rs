//! A local-linear variant of the GRNN: beyond the paper, kept beside it for comparison.
//!
//! The GRNN of eq 20-21 is a locally *constant* fit: at each query it returns the kernel-weighted
//! mean of the outputs. Near the edge of the field the kernel sees samples on one side only, so
//! the estimate is pulled toward the interior values: a bias of order `sigma * |grad F|` that more
//! data does not remove. Fitting a plane instead, `Y ~ a + b . (X_i - X)` by weighted least
//! squares with the same weights `gamma_i` of eq 21, cancels that first-order term; `a` is the
//! estimate. The weights, the sigma and the input scaling are the GRNN's own.

use super::exact::ExactGrnn;
use super::fastexp::exp_nonpositive;
use super::ErrorEstimator;
use crate::distortion::Covariates;
use nalgebra::{Matrix3, Vector3};

/// Local-linear regression with the GRNN kernel over the samples of an [`ExactGrnn`].
#[derive(Debug, Clone)]
pub struct LocalLinearGrnn {
    base: ExactGrnn,
}

impl LocalLinearGrnn {
    /// Wrap the samples (and sigma) of an exact GRNN.
    pub fn new(base: ExactGrnn) -> Self {
        Self { base }
    }

    /// The underlying sample store.
    pub fn base(&self) -> &ExactGrnn {
        &self.base
    }

    /// Local-linear estimate at a given sigma; falls back to the GRNN value (eq 20-21) where the
    /// plane is not determined (fewer than three well-spread samples within reach).
    pub fn estimate_with_sigma(
        &self,
        x_px: f64,
        y_px: f64,
        p: &Covariates,
        sigma_px: f64,
    ) -> Option<[f64; 2]> {
        let cols = self.base.columns();
        let n = cols.len();
        if n == 0 {
            return None;
        }
        let scale = self.base.scale();
        let qc = scale.scaled_covariates(p);
        let query = [x_px, y_px, qc[0], qc[1], qc[2]];
        let dims = if scale.uses_covariates() { 5 } else { 2 };
        let d2 = |i: usize| {
            (0..dims)
                .map(|d| (query[d] - cols.inputs[d][i]).powi(2))
                .sum::<f64>()
        };
        let d2_min = (0..n).map(d2).fold(f64::INFINITY, f64::min);
        let inv = 1.0 / (2.0 * sigma_px * sigma_px);
        let mut m = Matrix3::<f64>::zeros();
        let mut rhs = [Vector3::<f64>::zeros(); 2];
        for i in 0..n {
            let w = exp_nonpositive(-(d2(i) - d2_min) * inv);
            if w == 0.0 {
                continue;
            }
            // Offsets in units of sigma keep the 3x3 system well scaled.
            let u = Vector3::new(
                1.0,
                (cols.inputs[0][i] - x_px) / sigma_px,
                (cols.inputs[1][i] - y_px) / sigma_px,
            );
            m += w * u * u.transpose();
            for (r, out) in rhs.iter_mut().zip(&cols.outputs) {
                *r += w * out[i] * u;
            }
        }
        let nadaraya_watson = [rhs[0][0] / m[(0, 0)], rhs[1][0] / m[(0, 0)]];
        // A small ridge on the slope terms: a plane is only trusted where the data span it.
        let ridge = 1e-9 * m[(0, 0)];
        m[(1, 1)] += ridge;
        m[(2, 2)] += ridge;
        let Some(inverse) = m.try_inverse() else {
            return Some(nadaraya_watson);
        };
        let a = [(inverse * rhs[0])[0], (inverse * rhs[1])[0]];
        if a.iter().all(|v| v.is_finite()) {
            Some(a)
        } else {
            Some(nadaraya_watson)
        }
    }
}

impl ErrorEstimator for LocalLinearGrnn {
    fn estimate(&self, x_meas_px: f64, y_meas_px: f64, p: &Covariates) -> Option<[f64; 2]> {
        self.estimate_with_sigma(x_meas_px, y_meas_px, p, self.base.sigma_px())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grnn::{InputScale, Sample};
    use crate::rng::SimRng;

    #[test]
    fn reproduces_a_plane_exactly_even_at_the_edge_where_the_grnn_is_biased() {
        let mut rng = SimRng::new(4);
        let plane = |x: f64, y: f64| [1e-3 * x - 2e-4 * y + 0.01, 5e-4 * y];
        let samples: Vec<Sample> = (0..2000)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: plane(x, y),
                }
            })
            .collect();
        let exact = ExactGrnn::from_samples(&samples, InputScale::POSITION_ONLY, 40.0);
        let ll = LocalLinearGrnn::new(exact.clone());
        let p = Covariates::default();
        let (x, y) = (255.0, -255.0);
        let want = plane(x, y);
        let got = ll.estimate(x, y, &p).unwrap();
        let grnn = exact.estimate(x, y, &p).unwrap();
        assert!((got[0] - want[0]).abs() < 1e-4, "{got:?} vs {want:?}");
        // The GRNN's edge bias here is about sigma * slope = 0.04 px.
        assert!((grnn[0] - want[0]).abs() > 0.02, "{grnn:?}");
    }
}
