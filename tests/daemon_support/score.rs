//! Scoring a daemon's corrected attitude log against the emulator's truth CSV: the error `e`
//! of each attitude against the true `q_stu_icrs`, and its Mahalanobis distance `e^T P^-1 e`
//! under the covariance `P` the daemon reported (`csv-formats.md` section 6).

use crate::sim_support::{read_truth, Row};
use nalgebra::{Matrix3, Vector3};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use stu_hil::measurement::attitude::error_vector;
use stu_hil::measurement::geometry::quat_from_wxyz;

pub const ARCSEC: f64 = std::f64::consts::PI / 180.0 / 3600.0;

/// What one run's attitudes amount to against the truth.
#[derive(Default)]
pub struct Score {
    /// Exposures in both the log and the truth.
    pub exposures: usize,
    pub valid: usize,
    /// Valid attitudes whose error exceeds 120 arcsec.
    pub valid_beyond_120_arcsec: usize,
    /// Valid attitudes with `e^T P^-1 e > 25`.
    pub valid_mahalanobis_over_25: usize,
    /// Exposures with at least 5 correctly identified stars, and how many of them are valid.
    pub five_good: usize,
    pub five_good_valid: usize,
    /// Mean `e^T P^-1 e` over the valid attitudes.
    pub mean_mahalanobis: f64,
    pub reasons: BTreeMap<String, usize>,
    /// Each valid attitude's error (rad, STU frame) and reported covariance (rad^2).
    pub valid_errors: Vec<(Vector3<f64>, Matrix3<f64>)>,
}

impl std::fmt::Debug for Score {
    /// Every count; the per-attitude errors are left out.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Score")
            .field("exposures", &self.exposures)
            .field("valid", &self.valid)
            .field("valid_beyond_120_arcsec", &self.valid_beyond_120_arcsec)
            .field("valid_mahalanobis_over_25", &self.valid_mahalanobis_over_25)
            .field("five_good", &self.five_good)
            .field("five_good_valid", &self.five_good_valid)
            .field("mean_mahalanobis", &self.mean_mahalanobis)
            .field("reasons", &self.reasons)
            .finish()
    }
}

/// `P` from the log's sigmas (arcsec) and correlations.
pub fn covariance(r: &Row) -> Matrix3<f64> {
    let s = ["x", "y", "z"].map(|a| r.f(&format!("sigma_{a}_arcsec")) * ARCSEC);
    let (xy, xz, yz) = (r.f("corr_xy"), r.f("corr_xz"), r.f("corr_yz"));
    Matrix3::new(
        s[0] * s[0],
        xy * s[0] * s[1],
        xz * s[0] * s[2],
        xy * s[0] * s[1],
        s[1] * s[1],
        yz * s[1] * s[2],
        xz * s[0] * s[2],
        yz * s[1] * s[2],
        s[2] * s[2],
    )
}

pub fn score(truth: &Path, attitude_log: &Path) -> Score {
    let (_, truth_rows) = read_truth(truth);
    let mut q_true = HashMap::new();
    let mut good: HashMap<u64, usize> = HashMap::new();
    for r in &truth_rows {
        let k = r.u("exposure");
        q_true.insert(
            k,
            quat_from_wxyz(["w", "x", "y", "z"].map(|c| r.f(&format!("q_stu_icrs_{c}")))),
        );
        *good.entry(k).or_default() += usize::from(r.u("hip") == r.u("hip_reported"));
    }
    let (_, log) = read_truth(attitude_log);
    let mut s = Score::default();
    let mut sum_mahalanobis = 0.0;
    for r in &log {
        let k = r.u("exposure");
        let Some(truth_q) = q_true.get(&k) else {
            continue;
        };
        s.exposures += 1;
        *s.reasons.entry(r.s("reason").to_string()).or_default() += 1;
        let valid = r.u("valid") == 1;
        assert_eq!(valid, r.s("reason") == "valid", "exposure {k}");
        let five = good.get(&k).copied().unwrap_or(0) >= 5;
        s.five_good += usize::from(five);
        if !valid {
            continue;
        }
        s.valid += 1;
        s.five_good_valid += usize::from(five);
        let q = quat_from_wxyz(["w", "x", "y", "z"].map(|c| r.f(&format!("q_stu_icrs_{c}"))));
        let e = error_vector(&q, truth_q);
        if e.norm() > 120.0 * ARCSEC {
            s.valid_beyond_120_arcsec += 1;
        }
        s.valid_errors.push((e, covariance(r)));
        let p_inv = covariance(r)
            .try_inverse()
            .unwrap_or_else(|| panic!("exposure {k}: a valid attitude with a singular P"));
        let m = (e.transpose() * p_inv * e)[0];
        sum_mahalanobis += m;
        s.valid_mahalanobis_over_25 += usize::from(m > 25.0);
    }
    s.mean_mahalanobis = sum_mahalanobis / s.valid.max(1) as f64;
    s
}
