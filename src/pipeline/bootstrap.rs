//! The paper's Case 2 (section 3.2): a learning reference bootstrapped from the exposure itself.
//!
//! Per exposure `k`, from a prior attitude `A_bar_k` (eq 8: `z_hat = T_bar A_bar_k v`):
//! 1. the stars whose *predicted* position falls in `N0 = {x^2 + y^2 <= gamma^2}` are taken as
//!    undistorted (`F1 = F2 = 0` there); their discrepancies between predicted and measured
//!    position are pure attitude error and give a two-axis update of `A_bar_k` (rotations about
//!    the STU x and y axes; the boresight stays "largely unresolved");
//! 2. every star of the field, predicted through the updated attitude, then gives a pure
//!    boresight (roll) rotation, fitted by least squares;
//! 3. after that last update, the remaining error of every star is its learning target
//!    (eq 23-26, done by the pipeline with the returned attitude).
//!
//! An exposure with no star in `N0` is not learned from (counted). The positions the two updates
//! fit are chosen by [`Positions`]: the raw centroids `x'` as the paper writes it (its gauge is
//! then the paper's: zero distortion at the centre for the two shifts, zero mean roll of the
//! distortion over each exposure's stars), or, by default, the centroids corrected by the map
//! learned so far (the bootstrap iterated; the gauge is the map's rigid-free one). Measured on
//! the emulator, the raw form is biased wherever `F` is not zero inside `N0` (the paper's own
//! pattern has a plate-scale-like slope at the centre): the N0 stars, matched exactly by step 1,
//! teach the map `F = 0` there, and more data do not remove a bias.
//!
//! The prior comes from a named source ([`PriorSource`]): the exposure's own multi-star
//! solution, the tracker's own attitude from the telemetry, or the previous solution propagated
//! at the rate estimated from the last two solutions. To first order the updates replace all
//! three axes of the prior, so the prior only decides which stars are predicted inside `N0`.

use crate::measurement::geometry::{project, unproject};
use crate::pipeline::corrected_exposure::CorrectedExposure;
use nalgebra::{Matrix2, UnitQuaternion, Vector2, Vector3};

/// Where the prior attitude `A_bar_k` comes from (`learning.bootstrap_prior`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PriorSource {
    /// `solution`: the exposure's own multi-star corrected solution (always there when the
    /// exposure is learned from at all).
    #[default]
    Solution,
    /// `tracker`: the tracker's own attitude in the telemetry, when it carries a valid one;
    /// exposures without one are counted and not learned from.
    Tracker,
    /// `propagated`: the previous exposure's solution carried forward at the angular rate
    /// estimated from the last two solutions (a prior that does not use exposure k's stars).
    Propagated,
}

impl PriorSource {
    /// The name used in the config file.
    pub fn name(self) -> &'static str {
        match self {
            Self::Solution => "solution",
            Self::Tracker => "tracker",
            Self::Propagated => "propagated",
        }
    }

    /// Parse `solution`, `tracker` or `propagated`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "solution" => Some(Self::Solution),
            "tracker" => Some(Self::Tracker),
            "propagated" => Some(Self::Propagated),
            _ => None,
        }
    }
}

/// Which centroids the two updates fit (`learning.bootstrap_positions`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Positions {
    /// `raw`: the measured centroids `x'`, with `F = 0` in `N0` assumed, as section 3.2 is
    /// written. The references never depend on the map. Biased wherever `F` is not zero in
    /// `N0`: the N0 stars then teach the map `F = 0` there.
    Raw,
    /// `corrected`: the centroids corrected by the map learned so far: the bootstrap iterated,
    /// the assumption `F = 0` in `N0` replaced by the current estimate of `F` there. The shifts
    /// and the roll are then fixed by the map's gauge ([`crate::estimators::grnn::gauge`]) instead.
    /// The first pass (nothing learned yet) is the paper's as written. The default.
    #[default]
    Corrected,
}

impl Positions {
    /// The name used in the config file.
    pub fn name(self) -> &'static str {
        match self {
            Self::Raw => "raw",
            Self::Corrected => "corrected",
        }
    }

    /// Parse `raw` or `corrected`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "raw" => Some(Self::Raw),
            "corrected" => Some(Self::Corrected),
            _ => None,
        }
    }
}

/// Settings of the bootstrap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BootstrapSettings {
    /// `gamma`, the radius of `N0` around the detector centre (px).
    pub n0_radius_px: f64,
    pub prior: PriorSource,
    pub positions: Positions,
}

impl Default for BootstrapSettings {
    /// `gamma` = 100 px, the exposure's own solution as the prior, corrected centroids (see
    /// docs/case2.md for the measurements behind each choice).
    fn default() -> Self {
        Self {
            n0_radius_px: DEFAULT_N0_RADIUS_PX,
            prior: PriorSource::Solution,
            positions: Positions::Corrected,
        }
    }
}

/// Default `gamma` (px).
pub const DEFAULT_N0_RADIUS_PX: f64 = 100.0;

/// What the bootstrap did, by outcome.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BootstrapCounters {
    /// Exposures that gave a bootstrapped reference.
    pub references: u64,
    /// Exposures with no star predicted inside `N0` (not learned from).
    pub no_n0_star: u64,
    /// Exposures without a usable prior (no valid tracker attitude; no history to propagate).
    pub no_prior: u64,
    /// Stars inside `N0` over all references.
    pub n0_stars: u64,
}

/// A bootstrapped attitude and how it was reached.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BootstrapReference {
    /// The updated attitude `q_stu_icrs` after the two-axis and the roll update.
    pub q_stu_icrs: UnitQuaternion<f64>,
    /// Stars inside `N0`.
    pub n0_stars: usize,
    /// The two-axis update (rad, about STU x and y).
    pub two_axis_rad: [f64; 2],
    /// The roll update (rad, about STU z).
    pub roll_rad: f64,
}

/// The bootstrap: settings, counters and the solution history for the propagated prior.
#[derive(Debug, Clone)]
pub struct Bootstrap {
    settings: BootstrapSettings,
    counters: BootstrapCounters,
    /// The last two valid solutions `(time_us, q_stu_icrs)`, oldest first.
    history: [Option<(u64, UnitQuaternion<f64>)>; 2],
}

/// One star as the bootstrap sees it: measured direction (raw centroid) and catalogue direction.
struct Pair {
    measured: Vector3<f64>,
    icrs: Vector3<f64>,
}

impl Bootstrap {
    /// A bootstrap with the given settings.
    pub fn new(settings: BootstrapSettings) -> Self {
        Self {
            settings,
            counters: BootstrapCounters::default(),
            history: [None, None],
        }
    }

    /// The settings.
    pub fn settings(&self) -> &BootstrapSettings {
        &self.settings
    }

    /// The counters.
    pub fn counters(&self) -> &BootstrapCounters {
        &self.counters
    }

    /// The prior for an exposure, from the configured source.
    fn prior(
        &self,
        exposure: &CorrectedExposure,
        solution: &UnitQuaternion<f64>,
    ) -> Option<UnitQuaternion<f64>> {
        match self.settings.prior {
            PriorSource::Solution => Some(*solution),
            PriorSource::Tracker => exposure.tracker_attitude,
            PriorSource::Propagated => {
                let [Some((t0, q0)), Some((t1, q1))] = self.history else {
                    return None;
                };
                let dt = t1.checked_sub(t0)? as f64 * 1e-6;
                let ahead = exposure.time_us.checked_sub(t1)? as f64 * 1e-6;
                // A gap of more than a few seconds (a lost link) makes the rate meaningless.
                if !(dt > 0.0 && dt < 5.0 && ahead < 5.0) {
                    return None;
                }
                // q(t) = exp(omega (t - t1)) q1, omega from q1 q0^-1 over dt (STU frame).
                let omega = (q1 * q0.inverse()).scaled_axis() / dt;
                Some(UnitQuaternion::from_scaled_axis(omega * ahead) * q1)
            }
        }
    }

    /// The bootstrapped reference of a corrected exposure whose own solution `solution` is valid
    /// (the caller decides validity), or `None` (counted) when it has no prior or no star in
    /// `N0`. Uses the stars the solution kept. Also records the solution for the propagated
    /// prior of the next exposure.
    pub fn reference(
        &mut self,
        exposure: &CorrectedExposure,
        solution: &UnitQuaternion<f64>,
        focal_px: f64,
    ) -> Option<BootstrapReference> {
        let prior = self.prior(exposure, solution);
        self.history = [self.history[1], Some((exposure.time_us, *solution))];
        let Some(prior) = prior else {
            self.counters.no_prior += 1;
            return None;
        };
        let pairs: Vec<Pair> = exposure
            .stars
            .iter()
            .filter(|s| s.used)
            .map(|s| {
                let (x, y) = match self.settings.positions {
                    Positions::Raw => (s.x_meas_px, s.y_meas_px),
                    Positions::Corrected => (s.x_corr_px, s.y_corr_px),
                };
                Pair {
                    measured: unproject(x / focal_px, y / focal_px),
                    icrs: s.icrs,
                }
            })
            .collect();
        let reference = bootstrap_attitude(&pairs, &prior, self.settings.n0_radius_px / focal_px);
        match reference {
            Some(r) => {
                self.counters.references += 1;
                self.counters.n0_stars += r.n0_stars as u64;
            }
            None => self.counters.no_n0_star += 1,
        }
        reference
    }
}

/// Steps 1 and 2 of section 3.2 on unit vectors (`gamma` at unit focal length).
fn bootstrap_attitude(
    pairs: &[Pair],
    prior: &UnitQuaternion<f64>,
    gamma: f64,
) -> Option<BootstrapReference> {
    // Step 1: N0 stars by predicted position; least squares for phi = (phi_x, phi_y, 0) in the
    // small-rotation model b = z + phi x z (eq 4 applied to the prior), whose Jacobian in
    // (phi_x, phi_y) has rows (0, z3), (-z3, 0), (z2, -z1).
    let mut normal = Matrix2::zeros();
    let mut rhs = Vector2::zeros();
    let mut n0_stars = 0;
    for p in pairs {
        let z = prior * p.icrs;
        let Some((x, y)) = project(&z) else { continue };
        if x * x + y * y > gamma * gamma {
            continue;
        }
        n0_stars += 1;
        let r = p.measured - z;
        let rows = [
            (Vector2::new(0.0, z.z), r.x),
            (Vector2::new(-z.z, 0.0), r.y),
            (Vector2::new(z.y, -z.x), r.z),
        ];
        for (j, e) in rows {
            normal += j * j.transpose();
            rhs += j * e;
        }
    }
    if n0_stars == 0 {
        return None;
    }
    let phi = normal.cholesky()?.solve(&rhs);
    let two_axis = UnitQuaternion::from_scaled_axis(Vector3::new(phi.x, phi.y, 0.0)) * prior;
    // Step 2: a pure boresight rotation psi over every star, b = z + psi e3 x z.
    let (mut num, mut den) = (0.0, 0.0);
    for p in pairs {
        let z = two_axis * p.icrs;
        let lever = Vector3::new(-z.y, z.x, 0.0);
        num += lever.dot(&(p.measured - z));
        den += lever.norm_squared();
    }
    let roll = if den > 0.0 { num / den } else { 0.0 };
    Some(BootstrapReference {
        q_stu_icrs: UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, roll)) * two_axis,
        n0_stars,
        two_axis_rad: [phi.x, phi.y],
        roll_rad: roll,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::geometry::attitude_from_boresight;
    use crate::support::rng::SimRng;

    /// Stars at given focal-plane positions (px) seen through `q_true`, measured with a
    /// displacement `d(x, y)` (px) added.
    fn pairs(
        q_true: &UnitQuaternion<f64>,
        positions: &[(f64, f64)],
        f: f64,
        d: impl Fn(f64, f64) -> [f64; 2],
    ) -> Vec<Pair> {
        positions
            .iter()
            .map(|&(x, y)| {
                let icrs = q_true.inverse() * unproject(x / f, y / f);
                let [dx, dy] = d(x, y);
                Pair {
                    measured: unproject((x + dx) / f, (y + dy) / f),
                    icrs,
                }
            })
            .collect()
    }

    #[test]
    fn undistorted_centre_and_rigid_free_field_recover_the_true_attitude() {
        // A distortion that is zero inside N0 and has no mean roll over the stars (a plate-scale
        // term, radial), and a prior off by 20" cross-boresight and 6" in roll: the bootstrap
        // lands on the true attitude (eq 7 with F = 0 in N0). The prior's roll moves the N0 stars
        // (30 px out) by 6" x 30 / f = 0.05" before step 2 removes it: the bound on step 1.
        let f = 3660.97;
        let q_true = attitude_from_boresight(1.0, 0.3, 0.2);
        let mut rng = SimRng::new(4);
        let mut positions = vec![(10.0, -20.0), (-30.0, 25.0)];
        while positions.len() < 17 {
            let (x, y) = (rng.uniform_in(-250.0, 250.0), rng.uniform_in(-250.0, 250.0));
            if x.hypot(y) > 80.0 {
                positions.push((x, y));
            }
        }
        let scale = |x: f64, y: f64| {
            let r = (x * x + y * y).sqrt();
            let k = if r < 60.0 { 0.0 } else { 2e-4 * (r - 60.0) / r };
            [k * x, k * y]
        };
        let p = pairs(&q_true, &positions, f, scale);
        let arcsec = (1.0f64 / 3600.0).to_radians();
        let prior =
            UnitQuaternion::from_scaled_axis(Vector3::new(20.0, -15.0, 6.0) * arcsec) * q_true;
        let r = bootstrap_attitude(&p, &prior, 50.0 / f).unwrap();
        assert_eq!(r.n0_stars, 2);
        let error = (r.q_stu_icrs * q_true.inverse()).scaled_axis() / arcsec;
        assert!(error.xy().norm() < 0.1, "cross-boresight error {error:?}\"");
        assert!(error.z.abs() < 0.5, "roll error {error:?}\"");
        // The updates undo the prior's error: about x and y, and in roll.
        assert!((r.two_axis_rad[0] / arcsec + 20.0).abs() < 0.1);
        assert!((r.roll_rad / arcsec + 6.0).abs() < 0.5);
    }

    #[test]
    fn a_shift_of_the_centre_goes_into_the_attitude_and_no_n0_star_gives_none() {
        // A uniform 0.2 px shift in x: the N0 star sees it, so the bootstrapped attitude takes it
        // up as a rotation about STU y of 0.2 / f rad (b = z + phi x z: dx = phi_y).
        let f = 3660.97;
        let q_true = attitude_from_boresight(0.5, -0.2, 0.0);
        let positions = [(5.0, 5.0), (200.0, 100.0), (-150.0, 220.0), (100.0, -200.0)];
        let p = pairs(&q_true, &positions, f, |_, _| [0.2, 0.0]);
        let r = bootstrap_attitude(&p, &q_true, 30.0 / f).unwrap();
        assert!(
            (r.two_axis_rad[1] - 0.2 / f).abs() < 1e-9,
            "{:?}",
            r.two_axis_rad
        );
        assert!(r.two_axis_rad[0].abs() < 1e-9 && r.roll_rad.abs() < 1e-9);
        assert!(bootstrap_attitude(&p[1..], &q_true, 30.0 / f).is_none());
    }
}
