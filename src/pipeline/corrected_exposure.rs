//! An exposure after correction and attitude determination: what the pipeline hands the
//! outputs, the reference checks and the Case 2 bootstrap.

use crate::measurement::attitude::{AttitudeSolution, Reason};
use crate::measurement::covariates::Covariates;
use nalgebra::{UnitQuaternion, Vector3};

/// One star after correction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectedStar {
    pub hip: u32,
    pub x_meas_px: f64,
    pub y_meas_px: f64,
    pub x_corr_px: f64,
    pub y_corr_px: f64,
    pub mag: f64,
    pub covariates: Covariates,
    /// ICRS direction at the exposure epoch.
    pub icrs: Vector3<f64>,
    /// Whether the attitude solution kept this star (false: gated out as an outlier).
    pub used: bool,
}

/// An exposure after correction and attitude determination.
#[derive(Debug, Clone, PartialEq)]
pub struct CorrectedExposure {
    pub counter: u32,
    pub time_us: u64,
    pub ccd_temp_c: f64,
    pub optics_temp_c: f64,
    /// The stars kept (known id, finite, on the detector), in input order.
    pub stars: Vec<CorrectedStar>,
    /// The attitude solution, when one could be computed: valid or not (see `reason`).
    pub attitude: Option<AttitudeSolution>,
    /// [`Reason::Valid`], or why the solution is not valid.
    pub reason: Reason,
    /// Stars offered to the solver (known id, finite, on the detector).
    pub stars_offered: usize,
    /// `q_body_icrs` through the configured mounting.
    pub q_body_icrs: Option<UnitQuaternion<f64>>,
    /// The tracker's own attitude from the telemetry, when it carries one flagged valid.
    pub tracker_attitude: Option<UnitQuaternion<f64>>,
}

impl CorrectedExposure {
    /// Whether the attitude is valid: a solution that passed every test of `solve_validated`.
    pub fn is_valid(&self) -> bool {
        self.attitude.is_some() && self.reason == Reason::Valid
    }
}
