//! Leave-one-out learning references for the `self` source (paper section 3.2).
//!
//! In `self` the reference attitude of an exposure is its own Wahba solution, and each star's
//! learning target is its error against that reference (eq 8 `z_hat = T A v`, eq 23-24
//! projection, eq 25-26 `Y = x' - x_hat`). A solution that used star `i` has been pulled toward
//! star `i`'s own error (leverage about `3 / (2 n)` for `n` stars), so part of that error, noise
//! and distortion, is missing from its target. The leave-one-out reference of star `i` is the
//! attitude solved from the *other* stars of the exposure, which does not see star `i` at all.
//!
//! It is computed to first order in one pass, without re-solving Wahba per star: with the
//! solution `A` (predictions `p_j = A r_j`, measured `b_j`, weights `w_j = 1 / sigma_j^2`), the
//! gradient `g = sum_j w_j b_j x p_j` and the Fisher matrix `N = sum_j w_j (I - b_j b_j^T)` of
//! the small-angle model `b_j = p_j + p_j x delta` (eq 4 applied to the estimate; the same step
//! `crate::measurement::attitude::solve_wahba` refines with), the solution without star `i` is one
//! Gauss-Newton step from `A`: `delta_-i = (N - w_i (I - b_i b_i^T))^-1 (g - w_i b_i x p_i)`,
//! `A_-i = R(-delta_-i) A`. `A` being optimal, `g` is zero up to round-off; it is kept so that
//! weights recomputed after the solve still give the exact step. The step is exact to first
//! order in the attitude error (a few microradians), which the unit test checks against
//! re-solving Wahba without each star.
//!
//! Two refinements make the reference independent of the map's error near the star, the error
//! `self` would otherwise feed back into the map (docs/case2.md): the stars within
//! `learning.self_exclusion_px` of the learned star are left out of its reference along with
//! it (their map residual is correlated with its own), and with `learning.self_reference_weights
//! = map-count` each remaining star is weighted by the effective sample count of the map where
//! it lies, so that stars on ground the map has not learned yet (whose residual is the whole
//! distortion) hardly pull the reference. The same one-step form removes any set of stars.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// Default `learning.self_exclusion_px`: the best of 0, 60, 120, 200 and 300 px on the 512 px
/// detector (in-process replay, docs/case2.md).
pub const DEFAULT_SELF_EXCLUSION_PX: f64 = 120.0;

/// How the stars of a `self` reference are weighted (`learning.self_reference_weights`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReferenceWeights {
    /// The solution's own weights (centroid noise model).
    Noise,
    /// The noise weights times the map's effective sample count at the star.
    MapCount,
}

impl ReferenceWeights {
    /// The configuration name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Noise => "noise",
            Self::MapCount => "map-count",
        }
    }

    /// The weighting of a configuration name, if it is one.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "noise" => Some(Self::Noise),
            "map-count" => Some(Self::MapCount),
            _ => None,
        }
    }
}

/// How `self` builds each star's reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelfReferenceSettings {
    /// Stars nearer than this to the learned star (px, on the detector) are left out with it.
    pub exclusion_px: f64,
    /// Weights of the stars that remain.
    pub weights: ReferenceWeights,
}

impl Default for SelfReferenceSettings {
    fn default() -> Self {
        Self {
            exclusion_px: DEFAULT_SELF_EXCLUSION_PX,
            weights: ReferenceWeights::MapCount,
        }
    }
}

/// One star of a solution: measured STU direction, catalogue ICRS direction, Wahba weight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolvedStar {
    /// Measured direction in the STU frame (unit vector).
    pub stu: Vector3<f64>,
    /// Catalogue direction (ICRS, unit vector).
    pub icrs: Vector3<f64>,
    /// `1 / sigma^2` (rad^-2), as the solution weighted the star.
    pub weight: f64,
}

/// For each star, its predicted STU direction under the attitude solved from the other stars
/// (`A_-i r_i`), given the solution `q_stu_icrs` from all of them. `None` for a star whose
/// removal leaves the attitude undetermined (fewer than two other stars, or collinear ones).
pub fn leave_one_out_predictions(
    q_stu_icrs: &UnitQuaternion<f64>,
    stars: &[SolvedStar],
) -> Vec<Option<Vector3<f64>>> {
    leave_out_predictions(q_stu_icrs, stars, 0.0)
}

/// For each star `i`, its predicted STU direction under the attitude solved from the stars
/// farther than `exclusion_rad` from it (measured directions; star `i` itself is always left
/// out): [`leave_one_out_predictions`] for `exclusion_rad = 0`. `None` where fewer than two
/// stars would remain or the rest leave the attitude undetermined (collinear).
pub fn leave_out_predictions(
    q_stu_icrs: &UnitQuaternion<f64>,
    stars: &[SolvedStar],
    exclusion_rad: f64,
) -> Vec<Option<Vector3<f64>>> {
    let mut fisher = Matrix3::zeros();
    let mut gradient = Vector3::zeros();
    let terms: Vec<StarTerm> = stars
        .iter()
        .map(|s| {
            let (b, p) = (s.stu.normalize(), q_stu_icrs * s.icrs.normalize());
            let t = StarTerm {
                gradient: s.weight * b.cross(&p),
                fisher: s.weight * (Matrix3::identity() - b * b.transpose()),
                b,
                p,
            };
            fisher += t.fisher;
            gradient += t.gradient;
            t
        })
        .collect();
    let cos_limit = exclusion_rad.cos();
    terms
        .iter()
        .enumerate()
        .map(|(i, star)| {
            let (mut f_out, mut g_out, mut left) = (Matrix3::zeros(), Vector3::zeros(), 0usize);
            for (j, other) in terms.iter().enumerate() {
                if j == i || (exclusion_rad > 0.0 && star.b.dot(&other.b) >= cos_limit) {
                    f_out += other.fisher;
                    g_out += other.gradient;
                } else {
                    left += 1;
                }
            }
            if left < 2 || stars.len() < 3 {
                return None;
            }
            let inverse = (fisher - f_out).try_inverse()?;
            let delta = inverse * (gradient - g_out);
            // A_-i r_i = R(-delta) p_i, to first order p_i - delta x p_i.
            Some(UnitQuaternion::from_scaled_axis(-delta) * star.p)
        })
        .collect()
}

/// One star's share of the small-angle solve: measured direction `b`, prediction `p`, and its
/// terms of the gradient and the Fisher matrix.
struct StarTerm {
    b: Vector3<f64>,
    p: Vector3<f64>,
    gradient: Vector3<f64>,
    fisher: Matrix3<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::attitude::{solve_wahba, Observation};
    use crate::measurement::detector::Detector;
    use crate::measurement::geometry::{attitude_from_boresight, project, unproject};
    use crate::support::rng::SimRng;

    #[test]
    fn matches_re_solving_wahba_without_each_star() {
        // 15 stars over the field, 0.05 px noise and a 0.1 px distortion-like bias, weights
        // spread over a factor 4: the one-step leave-one-out prediction of each star must agree
        // with the brute-force Wahba solution of the other 14 to far below the noise.
        let detector = Detector::default();
        let f = detector.focal_px();
        let h = detector.half_extent_px();
        let mut rng = SimRng::new(11);
        let q_true = attitude_from_boresight(1.1, -0.4, 0.3);
        let mut worst_px: f64 = 0.0;
        let mut worst_shift_px: f64 = 0.0;
        for _trial in 0..20 {
            let mut obs = Vec::new();
            for _ in 0..15 {
                let (x, y) = (rng.uniform_in(-h, h), rng.uniform_in(-h, h));
                let icrs = q_true.inverse() * unproject(x / f, y / f);
                let bias = 0.1 * (x / h).powi(3);
                let (mx, my) = (
                    x + bias + 0.05 * rng.normal(),
                    y - 0.5 * bias + 0.05 * rng.normal(),
                );
                let sigma_px = 0.05 * rng.uniform_in(1.0, 2.0);
                obs.push(Observation {
                    stu: unproject(mx / f, my / f),
                    icrs,
                    sigma_rad: sigma_px / f,
                });
            }
            let all = solve_wahba(&obs, None).expect("15 stars solve");
            let stars: Vec<SolvedStar> = obs
                .iter()
                .map(|o| SolvedStar {
                    stu: o.stu,
                    icrs: o.icrs,
                    weight: o.sigma_rad.powi(-2),
                })
                .collect();
            let loo = leave_one_out_predictions(&all.q_stu_icrs, &stars);
            for (i, predicted) in loo.iter().enumerate() {
                let mask: Vec<bool> = (0..obs.len()).map(|j| j != i).collect();
                let without = solve_wahba(&obs, Some(&mask)).expect("14 stars solve");
                let (xo, yo) = project(&(without.q_stu_icrs * obs[i].icrs)).unwrap();
                let (xl, yl) = project(&predicted.expect("determined")).unwrap();
                let (xa, ya) = project(&(all.q_stu_icrs * obs[i].icrs)).unwrap();
                worst_px = worst_px.max(f * (xo - xl).hypot(yo - yl));
                worst_shift_px = worst_shift_px.max(f * (xo - xa).hypot(yo - ya));
            }
        }
        // The reference does move (the star's leverage), and the one-step form follows it.
        assert!(worst_shift_px > 0.005, "LOO moved only {worst_shift_px} px");
        assert!(worst_px < 1e-4, "one-step LOO off by {worst_px} px");
    }

    #[test]
    fn an_exclusion_radius_matches_re_solving_without_the_neighbours() {
        // 15 stars with a distortion-like bias: the prediction of each star with the stars
        // within 100 px left out must agree with Wahba re-solved from the stars outside that
        // radius, and differ from plain leave-one-out where a neighbour was left out.
        let detector = Detector::default();
        let f = detector.focal_px();
        let h = detector.half_extent_px();
        let mut rng = SimRng::new(5);
        let q_true = attitude_from_boresight(0.3, 0.9, -1.2);
        let radius_px = 100.0;
        let (mut worst_px, mut moved_px): (f64, f64) = (0.0, 0.0);
        for _trial in 0..10 {
            let mut obs = Vec::new();
            let mut pos = Vec::new();
            for _ in 0..15 {
                let (x, y) = (rng.uniform_in(-h, h), rng.uniform_in(-h, h));
                let icrs = q_true.inverse() * unproject(x / f, y / f);
                let bias = 0.1 * (y / h).powi(2);
                let (mx, my) = (x - bias + 0.05 * rng.normal(), y + bias);
                pos.push((mx, my));
                obs.push(Observation {
                    stu: unproject(mx / f, my / f),
                    icrs,
                    sigma_rad: 0.05 / f,
                });
            }
            let all = solve_wahba(&obs, None).expect("15 stars solve");
            let stars: Vec<SolvedStar> = obs
                .iter()
                .map(|o| SolvedStar {
                    stu: o.stu,
                    icrs: o.icrs,
                    weight: o.sigma_rad.powi(-2),
                })
                .collect();
            let out = leave_out_predictions(&all.q_stu_icrs, &stars, radius_px / f);
            let one = leave_one_out_predictions(&all.q_stu_icrs, &stars);
            for i in 0..obs.len() {
                let mask: Vec<bool> = pos
                    .iter()
                    .map(|p| (p.0 - pos[i].0).hypot(p.1 - pos[i].1) > radius_px)
                    .collect();
                if mask.iter().filter(|&&m| m).count() < 3 {
                    continue;
                }
                let without = solve_wahba(&obs, Some(&mask)).expect("the rest solve");
                let (xo, yo) = project(&(without.q_stu_icrs * obs[i].icrs)).unwrap();
                let (xl, yl) = project(&out[i].expect("determined")).unwrap();
                let (x1, y1) = project(&one[i].expect("determined")).unwrap();
                worst_px = worst_px.max(f * (xo - xl).hypot(yo - yl));
                moved_px = moved_px.max(f * (xl - x1).hypot(yl - y1));
            }
        }
        assert!(
            moved_px > 0.002,
            "the exclusion moved nothing ({moved_px} px)"
        );
        assert!(worst_px < 1e-4, "one-step exclusion off by {worst_px} px");
    }

    #[test]
    fn two_stars_leave_nothing_to_solve_from() {
        let q = attitude_from_boresight(0.2, 0.1, 0.0);
        let star = |x: f64| SolvedStar {
            stu: q * Vector3::new(x, 0.01, 1.0).normalize(),
            icrs: Vector3::new(x, 0.01, 1.0).normalize(),
            weight: 1.0,
        };
        let out = leave_one_out_predictions(&q, &[star(0.0), star(0.02)]);
        assert!(out.iter().all(Option::is_none));
    }
}
