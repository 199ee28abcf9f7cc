//! Attitude from star vectors: Wahba's problem solved by SVD (Markley 1988), with the attitude
//! error covariance and rejection of misidentified stars by residual gating.
//!
//! Observations pair a measured STU-frame unit vector `b_i` (from a corrected centroid, eq 10-11
//! inverted) with the catalogue ICRS vector `r_i`; the solution is `q_stu_icrs`, the rotation `A`
//! minimising `sum w_i |b_i - A r_i|^2` with `w_i = 1 / sigma_i^2`. Under the QUEST measurement
//! model the error angle covariance (STU frame, rad^2) is `P = (sum w_i (I - b_i b_i^T))^-1`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use thiserror::Error;

/// One star: where it was seen and where the catalogue says it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Measured direction in the STU frame (unit vector).
    pub stu: Vector3<f64>,
    /// Catalogue direction in ICRS (unit vector) at the exposure epoch.
    pub icrs: Vector3<f64>,
    /// One-axis measurement noise (rad).
    pub sigma_rad: f64,
}

/// A solved attitude.
#[derive(Debug, Clone, PartialEq)]
pub struct AttitudeSolution {
    /// `q_stu_icrs`.
    pub q_stu_icrs: UnitQuaternion<f64>,
    /// Error-angle covariance in the STU frame (rad^2).
    pub covariance: Matrix3<f64>,
    /// RMS of the angular residuals of the stars used (rad).
    pub residual_rms_rad: f64,
    /// Per observation: whether it was used (false = rejected by the gate).
    pub used: Vec<bool>,
}

impl AttitudeSolution {
    /// Number of stars in the solution.
    pub fn stars_used(&self) -> usize {
        self.used.iter().filter(|u| **u).count()
    }

    /// One-sigma cross-boresight and roll errors (rad), from the covariance diagonal.
    pub fn sigma_rad(&self) -> [f64; 3] {
        [0, 1, 2].map(|k| self.covariance[(k, k)].max(0.0).sqrt())
    }
}

/// Why no attitude could be solved.
#[derive(Debug, Error, PartialEq)]
pub enum AttitudeError {
    #[error("{0} usable stars; an attitude needs at least 2")]
    TooFewStars(usize),
    #[error("the star directions are collinear or degenerate")]
    Degenerate,
}

/// Residual gate: a star whose residual exceeds `sigma_multiple` times its sigma is rejected,
/// worst first, one at a time, while at least `min_stars` remain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gate {
    pub sigma_multiple: f64,
    pub min_stars: usize,
}

impl Default for Gate {
    /// 5 sigma, keep at least 3 stars.
    fn default() -> Self {
        Self {
            sigma_multiple: 5.0,
            min_stars: 3,
        }
    }
}

/// Wahba's problem over the observations where `mask` is true (all when `None`).
pub fn solve_wahba(
    obs: &[Observation],
    mask: Option<&[bool]>,
) -> Result<AttitudeSolution, AttitudeError> {
    let chosen = |i: usize| mask.is_none_or(|m| m.get(i).copied().unwrap_or(false));
    let used: Vec<bool> = (0..obs.len())
        .map(|i| {
            chosen(i)
                && obs[i]
                    .stu
                    .iter()
                    .chain(obs[i].icrs.iter())
                    .all(|v| v.is_finite())
                && obs[i].sigma_rad > 0.0
        })
        .collect();
    let count = used.iter().filter(|u| **u).count();
    if count < 2 {
        return Err(AttitudeError::TooFewStars(count));
    }
    let mut b = Matrix3::zeros();
    let mut fisher = Matrix3::zeros();
    for (o, _) in obs.iter().zip(&used).filter(|(_, u)| **u) {
        let w = 1.0 / (o.sigma_rad * o.sigma_rad);
        let (s, r) = (o.stu.normalize(), o.icrs.normalize());
        b += w * s * r.transpose();
        fisher += w * (Matrix3::identity() - s * s.transpose());
    }
    let svd = b.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(AttitudeError::Degenerate);
    };
    let d = u.determinant() * v_t.determinant();
    let a = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
    // Two singular values near zero: the stars do not fix all three axes.
    let s = svd.singular_values;
    if s[1] + s[2].abs() <= 1e-12 * s[0] {
        return Err(AttitudeError::Degenerate);
    }
    let covariance = fisher.try_inverse().ok_or(AttitudeError::Degenerate)?;
    let mut q_stu_icrs = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(a));
    // Two Gauss-Newton steps on the small-angle form `b_i = a_i + a_i x delta` (eq 4 applied to
    // the estimate): the SVD's roll about a narrow field's boresight rests on its smallest singular
    // values and loses digits; the step recovers them from the residuals themselves.
    for _ in 0..2 {
        let mut gradient = Vector3::zeros();
        for (o, _) in obs.iter().zip(&used).filter(|(_, u)| **u) {
            let w = 1.0 / (o.sigma_rad * o.sigma_rad);
            let predicted = q_stu_icrs * o.icrs.normalize();
            gradient += w * o.stu.normalize().cross(&predicted);
        }
        let delta = covariance * gradient;
        q_stu_icrs = UnitQuaternion::from_scaled_axis(-delta) * q_stu_icrs;
    }
    let mut sum_sq = 0.0;
    for (o, _) in obs.iter().zip(&used).filter(|(_, u)| **u) {
        sum_sq += (q_stu_icrs * o.icrs.normalize())
            .angle(&o.stu.normalize())
            .powi(2);
    }
    Ok(AttitudeSolution {
        q_stu_icrs,
        covariance,
        residual_rms_rad: (sum_sq / count as f64).sqrt(),
        used,
    })
}

/// Wahba's problem with iterative residual gating against misidentified stars.
pub fn solve_gated(obs: &[Observation], gate: &Gate) -> Result<AttitudeSolution, AttitudeError> {
    let mut mask = vec![true; obs.len()];
    loop {
        let solution = solve_wahba(obs, Some(&mask))?;
        if solution.stars_used() <= gate.min_stars.max(2) {
            return Ok(solution);
        }
        let worst = obs
            .iter()
            .enumerate()
            .filter(|(i, _)| solution.used[*i])
            .map(|(i, o)| {
                let residual = (solution.q_stu_icrs * o.icrs.normalize()).angle(&o.stu.normalize());
                (i, residual / o.sigma_rad)
            })
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            Some((i, ratio)) if ratio > gate.sigma_multiple => mask[i] = false,
            _ => return Ok(solution),
        }
    }
}

/// Rotation vector (rad, STU frame) of the error `q_est q_true^-1`.
pub fn error_vector(q_est: &UnitQuaternion<f64>, q_true: &UnitQuaternion<f64>) -> Vector3<f64> {
    (q_est * q_true.inverse()).scaled_axis()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{attitude_from_boresight, radec_to_unit};
    use crate::rng::SimRng;

    fn scene(rng: &mut SimRng, q: &UnitQuaternion<f64>, n: usize, sigma: f64) -> Vec<Observation> {
        let boresight = q.inverse() * Vector3::z();
        (0..n)
            .map(|_| {
                // A star within about 4 deg of the boresight.
                let offset = Vector3::new(
                    rng.uniform_in(-0.07, 0.07),
                    rng.uniform_in(-0.07, 0.07),
                    0.0,
                );
                let icrs = (boresight + q.inverse() * offset).normalize();
                let noise = Vector3::new(rng.normal() * sigma, rng.normal() * sigma, 0.0);
                let stu = (q * icrs + noise).normalize();
                Observation {
                    stu,
                    icrs,
                    sigma_rad: sigma,
                }
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_rotation_without_noise() {
        let mut rng = SimRng::new(1);
        let q = attitude_from_boresight(1.3, -0.7, 2.1);
        let obs = scene(&mut rng, &q, 12, 1e-9).into_iter().map(|mut o| {
            o.stu = q * o.icrs;
            o
        });
        let obs: Vec<_> = obs.collect();
        let s = solve_wahba(&obs, None).unwrap();
        assert!(
            s.q_stu_icrs.angle_to(&q) < 1e-12,
            "{}",
            s.q_stu_icrs.angle_to(&q)
        );
    }

    #[test]
    fn errors_are_consistent_with_the_covariance() {
        // Mean of the Mahalanobis statistic e^T P^-1 e over many trials is chi-square(3): 3.
        let mut rng = SimRng::new(2);
        let trials = 800;
        let mut total = 0.0;
        for t in 0..trials {
            let q = attitude_from_boresight(0.01 * t as f64, 0.3, 0.5);
            let obs = scene(&mut rng, &q, 10, 2.7e-4 / 10.0);
            let s = solve_wahba(&obs, None).unwrap();
            let e = error_vector(&s.q_stu_icrs, &q);
            total += (e.transpose() * s.covariance.try_inverse().unwrap() * e)[0];
        }
        let mean = total / trials as f64;
        // Standard error of the mean of chi2(3) over 800 trials: sqrt(6/800) = 0.087.
        assert!((mean - 3.0).abs() < 0.35, "mean Mahalanobis {mean}");
    }

    #[test]
    fn gate_rejects_a_misidentified_star() {
        let mut rng = SimRng::new(3);
        let q = attitude_from_boresight(4.0, 0.9, -1.0);
        let sigma = 5e-6;
        let mut obs = scene(&mut rng, &q, 12, sigma);
        // Star 4 was matched to the wrong catalogue entry, 0.3 deg away.
        obs[4].icrs = (obs[4].icrs + radec_to_unit(0.0, 0.0) * 0.005).normalize();
        let plain = solve_wahba(&obs, None).unwrap();
        let gated = solve_gated(&obs, &Gate::default()).unwrap();
        assert!(
            !gated.used[4] && gated.stars_used() == 11,
            "{:?}",
            gated.used
        );
        // The remaining error is within its covariance (chi-square(3) 99.9% point: 16.3).
        let e = error_vector(&gated.q_stu_icrs, &q);
        let mahalanobis = (e.transpose() * gated.covariance.try_inverse().unwrap() * e)[0];
        assert!(mahalanobis < 16.3, "{mahalanobis}");
        assert!(plain.q_stu_icrs.angle_to(&q) > 10.0 * gated.q_stu_icrs.angle_to(&q));
        assert_eq!(
            solve_wahba(&obs[..1], None).unwrap_err(),
            AttitudeError::TooFewStars(1)
        );
    }
}
