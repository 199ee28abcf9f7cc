//! Attitude from star vectors: Wahba's problem solved by SVD (Markley 1988), with the attitude
//! error covariance, rejection of misidentified stars, and the validity tests of
//! `protocols/icd-output.md` section 3.1 ("Validity"): star count, identification (inter-star
//! angles against the catalogue), a chi-square residual test against each star's expected
//! noise, and conditioning; a failing solution comes back with its [`Reason`].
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
    /// Sum over the stars used of the squared normalised residuals `d_i = |r_i|^2 / sigma_i^2`.
    pub chi_square: f64,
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

    /// Correlation coefficients of the covariance: xy, xz, yz (0 where a variance is 0).
    pub fn correlations(&self) -> [f64; 3] {
        let s = self.sigma_rad();
        [(0, 1), (0, 2), (1, 2)].map(|(i, j)| {
            let d = s[i] * s[j];
            if d > 0.0 {
                (self.covariance[(i, j)] / d).clamp(-1.0, 1.0)
            } else {
                0.0
            }
        })
    }

    /// Degrees of freedom of the residuals: two per star less the three of the attitude.
    pub fn dof(&self) -> usize {
        (2 * self.stars_used()).saturating_sub(3)
    }

    /// Residual test statistic: `chi_square / dof` (0 without degrees of freedom).
    pub fn statistic(&self) -> f64 {
        match self.dof() {
            0 => 0.0,
            dof => self.chi_square / dof as f64,
        }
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

/// What makes a solution valid (`protocols/icd-output.md` section 3.1, "Validity").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gate {
    /// A star whose normalised residual `|r_i| / sigma_i` exceeds this is an outlier: removed,
    /// worst first, one at a time. The same multiple bounds the inter-star angle check.
    pub sigma_multiple: f64,
    /// Fewest stars a valid solution keeps. 2-star solutions fix the roll by one pair only and
    /// cannot check their identification; 3 stars leave 3 degrees of freedom, and a mirrored
    /// field of 3 stars often fits a wrong attitude (217 of 1500 such exposures did): 4 by
    /// default.
    pub min_stars: usize,
    /// Significance of the residual test: the solution fails when `sum d_i` exceeds the
    /// chi-square quantile of `2 n - 3` degrees of freedom at `1 - alpha`.
    pub alpha: f64,
    /// Largest 1-sigma attitude error about any STU axis (rad) a valid solution may report.
    pub max_sigma_rad: f64,
    /// Fewest kept stars as a fraction of the stars offered: a small self-consistent subset of
    /// a large field is a coincidence, not an identification.
    pub min_kept_fraction: f64,
}

impl Default for Gate {
    /// 5 sigma, at least 4 stars, alpha 0.001, 1-sigma below 100 arcsec, a quarter kept.
    fn default() -> Self {
        Self {
            sigma_multiple: 5.0,
            min_stars: 4,
            alpha: 1e-3,
            max_sigma_rad: (100.0f64 / 3600.0).to_radians(),
            min_kept_fraction: 0.25,
        }
    }
}

/// Why a solution is not valid; the wire codes of `icd-output.md` section 3.1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Reason {
    /// 0: every test passed.
    Valid,
    /// 1: fewer stars offered (or kept, when at most that many were offered) than
    /// [`Gate::min_stars`].
    TooFewStars,
    /// 2: the residuals of the kept stars are larger than their expected noise allows.
    ResidualTestFailed,
    /// 3: the offered stars do not form one consistent identification (inter-star angles
    /// disagree with the catalogue, or only a small subset agrees).
    InconsistentIdentification,
    /// 4: no solution: the solver failed or the geometry is degenerate.
    NoSolution,
    /// 5: a reported 1-sigma is above [`Gate::max_sigma_rad`].
    PoorlyConditioned,
}

impl Reason {
    /// Wire code (ICD-OUT section 3.1).
    pub fn code(self) -> u8 {
        match self {
            Self::Valid => 0,
            Self::TooFewStars => 1,
            Self::ResidualTestFailed => 2,
            Self::InconsistentIdentification => 3,
            Self::NoSolution => 4,
            Self::PoorlyConditioned => 5,
        }
    }

    /// The name used in logs and the corrected CSV.
    pub fn name(self) -> &'static str {
        match self {
            Self::Valid => "valid",
            Self::TooFewStars => "too_few_stars",
            Self::ResidualTestFailed => "residual_test_failed",
            Self::InconsistentIdentification => "inconsistent_identification",
            Self::NoSolution => "no_solution",
            Self::PoorlyConditioned => "poorly_conditioned",
        }
    }
}

/// The outcome of [`solve_validated`]: the solution (when one could be computed, valid or
/// not), how many stars were offered, and the verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    /// The solution the tests were applied to; `None` when none exists.
    pub solution: Option<AttitudeSolution>,
    /// Stars offered: finite, with a positive sigma.
    pub offered: usize,
    /// [`Reason::Valid`] or why not.
    pub reason: Reason,
}

impl Verdict {
    /// Whether the solution passed every test.
    pub fn is_valid(&self) -> bool {
        self.reason == Reason::Valid && self.solution.is_some()
    }
}

/// Upper `1 - alpha` quantile of chi-square with `dof` degrees of freedom: exact for 1 and 2
/// degrees of freedom, Wilson-Hilferty above (within 2% there at alpha 0.001, on the conservative side).
pub fn chi_square_quantile(dof: f64, alpha: f64) -> f64 {
    if dof <= 1.0 {
        return normal_upper_quantile(alpha / 2.0).powi(2);
    }
    if dof <= 2.0 {
        return -2.0 * alpha.clamp(1e-300, 1.0).ln();
    }
    let z = normal_upper_quantile(alpha);
    let c = 2.0 / (9.0 * dof);
    dof * (1.0 - c + z * c.sqrt()).powi(3).max(0.0)
}

/// `z` with `P(N(0,1) > z) = alpha` (Acklam's rational approximation of the inverse normal
/// CDF, tail branch, relative error below 1.2e-9; `alpha` in (0, 0.5]).
fn normal_upper_quantile(alpha: f64) -> f64 {
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    let p = alpha.clamp(1e-300, 0.5);
    let q = (-2.0 * p.ln()).sqrt();
    let num = ((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5];
    let den = (((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0;
    -(num / den)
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
    let (mut sum_sq, mut chi_square) = (0.0, 0.0);
    for (o, _) in obs.iter().zip(&used).filter(|(_, u)| **u) {
        let angle_sq = residual(&q_stu_icrs, o).powi(2);
        sum_sq += angle_sq;
        chi_square += angle_sq / (o.sigma_rad * o.sigma_rad);
    }
    Ok(AttitudeSolution {
        q_stu_icrs,
        covariance,
        residual_rms_rad: (sum_sq / count as f64).sqrt(),
        used,
        chi_square,
    })
}

/// Angle between where the attitude puts a star and where it was seen (rad).
fn residual(q_stu_icrs: &UnitQuaternion<f64>, o: &Observation) -> f64 {
    (q_stu_icrs * o.icrs.normalize()).angle(&o.stu.normalize())
}

/// Whether an observation can take part at all: finite vectors and a positive finite sigma.
fn usable(o: &Observation) -> bool {
    o.stu.iter().chain(o.icrs.iter()).all(|v| v.is_finite())
        && o.stu.norm() > 0.0
        && o.icrs.norm() > 0.0
        && o.sigma_rad.is_finite()
        && o.sigma_rad > 0.0
}

/// Whether the angle between two stars as seen agrees with the catalogue's within
/// `k` combined sigmas (the identification check of `icd-output.md` section 3.1).
fn pair_consistent(a: &Observation, b: &Observation, k: f64) -> bool {
    let seen = a.stu.normalize().angle(&b.stu.normalize());
    let catalogue = a.icrs.normalize().angle(&b.icrs.normalize());
    (seen - catalogue).abs() <= k * (a.sigma_rad.powi(2) + b.sigma_rad.powi(2)).sqrt()
}

/// Most stars the pair search draws its hypotheses from (the first ones offered).
const MAX_HYPOTHESIS_STARS: usize = 32;
/// A pair-hypothesis predicts the other stars less well than the final fit: its inlier bound
/// is this many times the outlier gate.
const HYPOTHESIS_SLACK: f64 = 3.0;
/// Refit rounds: re-admitting stars the better solution agrees with, dropping the rest.
const REFIT_ROUNDS: usize = 6;

/// The stars within `k` sigmas of a solution. The chord `|A r - b|` stands in for the angle
/// (they differ by a factor below 1 + 1e-8 at these sizes) and needs no arc function.
fn inliers(obs: &[Observation], ok: &[bool], q: &UnitQuaternion<f64>, k: f64) -> Vec<bool> {
    let a = q.to_rotation_matrix();
    obs.iter()
        .zip(ok)
        .map(|(o, ok)| {
            *ok && (a * o.icrs.normalize() - o.stu.normalize()).norm_squared()
                <= (k * o.sigma_rad).powi(2)
        })
        .collect()
}

/// The attitude two stars fix (TRIAD: the first star exactly, the second in its plane), a
/// cheap proposal for the pair search; `None` for (nearly) parallel stars.
fn triad(a: &Observation, b: &Observation) -> Option<UnitQuaternion<f64>> {
    let frame = |u: Vector3<f64>, v: Vector3<f64>| -> Option<Matrix3<f64>> {
        let t1 = u.normalize();
        let t2 = t1.cross(&v.normalize());
        let n = t2.norm();
        (n > 1e-9).then(|| {
            let t2 = t2 / n;
            Matrix3::from_columns(&[t1, t2, t1.cross(&t2)])
        })
    };
    let seen = frame(a.stu, b.stu)?;
    let catalogue = frame(a.icrs, b.icrs)?;
    let rotation = Rotation3::from_matrix_unchecked(seen * catalogue.transpose());
    Some(UnitQuaternion::from_rotation_matrix(&rotation))
}

/// The largest consistent identification: every pair of stars whose inter-star angle matches
/// the catalogue proposes the attitude it fixes; the one most other stars agree with wins (ties:
/// the smaller sum of normalised residuals). `None` when no pair is consistent.
fn best_hypothesis(obs: &[Observation], ok: &[bool], gate: &Gate) -> Option<Vec<bool>> {
    let candidates: Vec<usize> = (0..obs.len())
        .filter(|i| ok[*i])
        .take(MAX_HYPOTHESIS_STARS)
        .collect();
    let k = gate.sigma_multiple * HYPOTHESIS_SLACK;
    let mut best: Option<(usize, f64, Vec<bool>)> = None;
    for (n, &i) in candidates.iter().enumerate() {
        for &j in &candidates[n + 1..] {
            if !pair_consistent(&obs[i], &obs[j], gate.sigma_multiple) {
                continue;
            }
            let Some(q) = triad(&obs[i], &obs[j]) else {
                continue;
            };
            let mask = inliers(obs, ok, &q, k);
            let count = mask.iter().filter(|m| **m).count();
            if count < 3 && best.is_some() {
                continue; // a bare pair: no better than what is already held
            }
            let cost: f64 = obs
                .iter()
                .zip(&mask)
                .filter(|(_, m)| **m)
                .map(|(o, _)| (residual(&q, o) / o.sigma_rad).powi(2))
                .sum();
            let better = match &best {
                None => true,
                Some((c, e, _)) => count > *c || (count == *c && cost < *e),
            };
            if better {
                best = Some((count, cost, mask));
            }
        }
    }
    best.map(|(_, _, mask)| mask)
}

/// Solve on `mask`, then remove the worst star while any kept star is beyond the gate.
fn prune(
    obs: &[Observation],
    mut mask: Vec<bool>,
    gate: &Gate,
) -> Result<AttitudeSolution, AttitudeError> {
    loop {
        let solution = solve_wahba(obs, Some(&mask))?;
        if solution.stars_used() <= 2 {
            return Ok(solution);
        }
        let worst = obs
            .iter()
            .enumerate()
            .filter(|(i, _)| solution.used[*i])
            .map(|(i, o)| (i, residual(&solution.q_stu_icrs, o) / o.sigma_rad))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            Some((i, ratio)) if ratio > gate.sigma_multiple => mask[i] = false,
            _ => return Ok(solution),
        }
    }
}

/// Wahba's problem with outlier removal and the validity tests of `icd-output.md` section
/// 3.1: a robust start from the largest consistent identification, refits that re-admit the
/// stars the solution agrees with, outlier removal against each star's own expected noise
/// down to two stars, then in order: star count and kept fraction, residual test, inter-star
/// angles of the kept stars, conditioning.
///
/// The reported covariance is the QUEST covariance of the kept stars scaled by the residual
/// statistic when that is above 1 (the noise was larger than modelled: the attitude is less
/// certain in proportion).
pub fn solve_validated(obs: &[Observation], gate: &Gate) -> Verdict {
    let ok: Vec<bool> = obs.iter().map(usable).collect();
    let offered = ok.iter().filter(|u| **u).count();
    let verdict = |solution, reason| Verdict {
        solution,
        offered,
        reason,
    };
    if offered < 2 {
        return verdict(None, Reason::TooFewStars);
    }
    // Most exposures are clean: when the plain solution already passes the gate, keep it.
    let all = match prune(obs, ok.clone(), gate) {
        Ok(s) => s,
        Err(_) => return verdict(None, Reason::NoSolution),
    };
    let mut solution = all;
    if solution.stars_used() < offered {
        let Some(mut mask) = best_hypothesis(obs, &ok, gate) else {
            return verdict(Some(scaled(solution)), Reason::InconsistentIdentification);
        };
        let mut refit = None;
        for _ in 0..REFIT_ROUNDS {
            let Ok(s) = prune(obs, mask.clone(), gate) else {
                break;
            };
            let next = inliers(obs, &ok, &s.q_stu_icrs, gate.sigma_multiple);
            let stable = next == s.used;
            mask = next;
            refit = Some(s);
            if stable || mask.iter().filter(|m| **m).count() < 2 {
                break;
            }
        }
        match refit {
            Some(s) if s.stars_used() >= solution.stars_used() => solution = s,
            Some(_) => {}
            None => return verdict(Some(scaled(solution)), Reason::NoSolution),
        }
    }
    let kept = solution.stars_used();
    let solution = scaled(solution);
    if kept < gate.min_stars {
        // Few stars offered: too few. Many offered but only a handful agree: the field is not
        // one consistent identification (shifted ids, a mirrored field, many wrong ids).
        let reason = if offered < gate.min_stars {
            Reason::TooFewStars
        } else {
            Reason::InconsistentIdentification
        };
        return verdict(Some(solution), reason);
    }
    if (kept as f64) < gate.min_kept_fraction * offered as f64 {
        return verdict(Some(solution), Reason::InconsistentIdentification);
    }
    let dof = solution.dof();
    if dof > 0 && solution.chi_square > chi_square_quantile(dof as f64, gate.alpha) {
        return verdict(Some(solution), Reason::ResidualTestFailed);
    }
    // Every kept pair's angle against the catalogue, at the outlier multiple or the
    // Bonferroni bound over all kept pairs, whichever is wider (many pairs, some far out).
    let pairs = kept * (kept - 1) / 2;
    let k_pair = gate.sigma_multiple.max(normal_upper_quantile(
        gate.alpha / (2.0 * pairs.max(1) as f64),
    ));
    let consistent_pairs = (0..obs.len()).filter(|i| solution.used[*i]).all(|i| {
        (i + 1..obs.len())
            .filter(|j| solution.used[*j])
            .all(|j| pair_consistent(&obs[i], &obs[j], k_pair))
    });
    if !consistent_pairs {
        return verdict(Some(solution), Reason::InconsistentIdentification);
    }
    if solution
        .sigma_rad()
        .iter()
        .any(|s| s.is_nan() || *s > gate.max_sigma_rad)
    {
        return verdict(Some(solution), Reason::PoorlyConditioned);
    }
    verdict(Some(solution), Reason::Valid)
}

/// The covariance scaled by the residual statistic when that exceeds 1.
fn scaled(mut solution: AttitudeSolution) -> AttitudeSolution {
    let t = solution.statistic();
    if t > 1.0 {
        solution.covariance *= t;
    }
    solution
}

/// Rotation vector (rad, STU frame) of the error `q_est q_true^-1`.
pub fn error_vector(q_est: &UnitQuaternion<f64>, q_true: &UnitQuaternion<f64>) -> Vector3<f64> {
    (q_est * q_true.inverse()).scaled_axis()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::geometry::{attitude_from_boresight, radec_to_unit};
    use crate::support::rng::SimRng;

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
        let verdict = solve_validated(&obs, &Gate::default());
        assert_eq!(verdict.reason, Reason::Valid);
        let gated = verdict.solution.unwrap();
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

    #[test]
    fn chi_square_quantiles_match_the_tables() {
        // Upper 0.001 points of chi-square (Abramowitz and Stegun table 26.8).
        for (dof, table) in [
            (1.0, 10.828),
            (2.0, 13.816),
            (3.0, 16.266),
            (10.0, 29.588),
            (30.0, 59.703),
        ] {
            let q = chi_square_quantile(dof, 1e-3);
            assert!(
                (q - table).abs() / table < 0.02,
                "dof {dof}: {q} vs {table}"
            );
        }
        assert!((normal_upper_quantile(0.025) - 1.959_964).abs() < 1e-6);
    }

    #[test]
    fn two_stars_are_refused_by_default_and_checked_by_conditioning_when_allowed() {
        let mut rng = SimRng::new(4);
        let q = attitude_from_boresight(0.2, 0.1, 0.3);
        let obs = scene(&mut rng, &q, 2, 2.7e-4 / 10.0);
        let v = solve_validated(&obs, &Gate::default());
        assert_eq!(v.reason, Reason::TooFewStars);
        assert!(v.solution.is_some(), "the rejected solution is carried");
        let loose = Gate {
            min_stars: 2,
            max_sigma_rad: 1e-9,
            ..Gate::default()
        };
        assert_eq!(
            solve_validated(&obs, &loose).reason,
            Reason::PoorlyConditioned
        );
        assert_eq!(
            solve_validated(&obs[..1], &Gate::default()),
            Verdict {
                solution: None,
                offered: 1,
                reason: Reason::TooFewStars
            }
        );
    }

    #[test]
    fn noise_larger_than_modelled_fails_the_residual_test() {
        let mut rng = SimRng::new(5);
        let q = attitude_from_boresight(1.0, -0.4, 0.7);
        let sigma = 1e-5;
        let mut obs = scene(&mut rng, &q, 15, 3.0 * sigma);
        for o in &mut obs {
            o.sigma_rad = sigma;
        }
        let v = solve_validated(&obs, &Gate::default());
        assert_eq!(v.reason, Reason::ResidualTestFailed, "{v:?}");
        // Under the modelled noise the same scene passes.
        let clean = scene(&mut rng, &q, 15, sigma);
        assert_eq!(
            solve_validated(&clean, &Gate::default()).reason,
            Reason::Valid
        );
    }

    /// Observations whose ids are wrong by construction: each star paired with the catalogue
    /// direction of the next one (shifted by one), or seen through a mirror (x flipped).
    #[test]
    fn shifted_ids_and_a_mirrored_field_are_inconsistent_identifications() {
        let mut rng = SimRng::new(6);
        let q = attitude_from_boresight(2.0, 0.5, 1.1);
        let sigma = 1.4e-5;
        let obs = scene(&mut rng, &q, 15, sigma);
        let shifted: Vec<Observation> = (0..obs.len())
            .map(|i| Observation {
                icrs: obs[(i + 1) % obs.len()].icrs,
                ..obs[i]
            })
            .collect();
        let mirrored: Vec<Observation> = obs
            .iter()
            .map(|o| Observation {
                stu: Vector3::new(-o.stu.x, o.stu.y, o.stu.z),
                ..*o
            })
            .collect();
        for (name, field) in [("shifted", &shifted), ("mirrored", &mirrored)] {
            let v = solve_validated(field, &Gate::default());
            assert_eq!(
                v.reason,
                Reason::InconsistentIdentification,
                "{name}: {:?}",
                v.solution.map(|s| s.stars_used())
            );
        }
    }

    #[test]
    fn a_field_with_many_wrong_ids_keeps_the_consistent_stars() {
        // 6 of 14 stars carry directions from elsewhere on the sky (as a 40% misidentification
        // rate gives); the plain solution is dragged far off, the validated one is not.
        let mut rng = SimRng::new(7);
        let q = attitude_from_boresight(3.0, -0.2, 0.4);
        let sigma = 1.4e-5;
        let mut obs = scene(&mut rng, &q, 14, sigma);
        for o in obs.iter_mut().take(6) {
            o.icrs = radec_to_unit(
                rng.uniform_in(0.0, std::f64::consts::TAU),
                rng.uniform_in(-1.5, 1.5),
            );
        }
        let v = solve_validated(&obs, &Gate::default());
        assert_eq!(v.reason, Reason::Valid);
        let s = v.solution.unwrap();
        assert_eq!(s.used, [vec![false; 6], vec![true; 8]].concat());
        let e = error_vector(&s.q_stu_icrs, &q);
        let mahalanobis = (e.transpose() * s.covariance.try_inverse().unwrap() * e)[0];
        assert!(mahalanobis < 16.3, "{mahalanobis}");
    }
}
