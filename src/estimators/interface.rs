//! What every estimator takes and gives: the learning [`Sample`], the covariate
//! [`InputScale`] that maps `p` into the kernel's pixel space (eq 16), and the [`ErrorEstimator`]
//! trait (eq 27-28).

use crate::measurement::covariates::Covariates;

/// Scale of each covariate dimension in pixels per unit, mapping `p` into the space where one
/// sigma fits all dimensions (eq 16). A scale of 0 leaves that covariate out of the model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputScale {
    /// Pixels per magnitude of B-V colour (`p1`).
    pub b_v_px_per_mag: f64,
    /// Pixels per degree C of CCD temperature (`p2`).
    pub ccd_px_per_c: f64,
    /// Pixels per degree C of optics temperature (`p3`).
    pub optics_px_per_c: f64,
}

impl InputScale {
    /// Documented defaults: 50 px per magnitude of B-V (one 30 px sigma spans 0.6 mag) and
    /// 10 px per degree C for both temperatures (one 30 px sigma spans 3 deg C, a fraction of an
    /// orbital thermal swing).
    pub const DEFAULT: Self = Self {
        b_v_px_per_mag: 50.0,
        ccd_px_per_c: 10.0,
        optics_px_per_c: 10.0,
    };

    /// Position only: every covariate left out (the paper's section 5 example).
    pub const POSITION_ONLY: Self = Self {
        b_v_px_per_mag: 0.0,
        ccd_px_per_c: 0.0,
        optics_px_per_c: 0.0,
    };

    /// The scales as `[s1, s2, s3]`.
    pub fn as_array(&self) -> [f64; 3] {
        [self.b_v_px_per_mag, self.ccd_px_per_c, self.optics_px_per_c]
    }

    /// Whether any covariate takes part.
    pub fn uses_covariates(&self) -> bool {
        self.as_array().iter().any(|s| *s != 0.0)
    }

    /// Input dimension `d` of the model: 2 plus the covariates that take part.
    pub fn dimension(&self) -> usize {
        2 + self.as_array().iter().filter(|s| **s != 0.0).count()
    }

    /// The scaled covariate coordinates `[s1 p1, s2 p2, s3 p3]` (pixels).
    pub fn scaled_covariates(&self, p: &Covariates) -> [f64; 3] {
        let s = self.as_array();
        let v = p.as_array();
        [s[0] * v[0], s[1] * v[1], s[2] * v[2]]
    }

    /// Whether every scale is finite and non-negative.
    pub fn is_valid(&self) -> bool {
        self.as_array().iter().all(|s| s.is_finite() && *s >= 0.0)
    }
}

/// One learning sample: the measured centroid and covariates (GRNN input, eq 22) and the error
/// profile (GRNN output, eq 25-26), all lengths in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub x_meas_px: f64,
    pub y_meas_px: f64,
    pub covariates: Covariates,
    /// `(Y1, Y2) = (x' - x_hat, y' - y_hat)`.
    pub error_px: [f64; 2],
}

impl Sample {
    /// A sample from a measured and a reference (predicted, eq 23-24) position.
    pub fn from_positions(meas: (f64, f64), reference: (f64, f64), covariates: Covariates) -> Self {
        Self {
            x_meas_px: meas.0,
            y_meas_px: meas.1,
            covariates,
            error_px: [meas.0 - reference.0, meas.1 - reference.1],
        }
    }

    /// Whether every field is a finite number.
    pub fn is_finite(&self) -> bool {
        self.x_meas_px.is_finite()
            && self.y_meas_px.is_finite()
            && self.covariates.is_finite()
            && self.error_px.iter().all(|v| v.is_finite())
    }
}

/// Anything that estimates the error profile `E[Y | X]` at a measured centroid. `Any` is a
/// supertrait so that a boxed estimator can be recognised again
/// ([`crate::estimators::uncertainty`]).
pub trait ErrorEstimator: std::any::Any {
    /// `E[Y | X]` (px) at a measured position with covariates; `None` before any sample.
    fn estimate(&self, x_meas_px: f64, y_meas_px: f64, p: &Covariates) -> Option<[f64; 2]>;

    /// The corrected centroid of eq 27-28: `x_hat = x' - E[Y1 | X]`, `y_hat = y' - E[Y2 | X]`.
    /// Without any learned sample the measurement is returned unchanged.
    fn correct(&self, x_meas_px: f64, y_meas_px: f64, p: &Covariates) -> (f64, f64) {
        match self.estimate(x_meas_px, y_meas_px, p) {
            Some([e1, e2]) => (x_meas_px - e1, y_meas_px - e2),
            None => (x_meas_px, y_meas_px),
        }
    }
}
