//! The scene: body attitude over time, the tracker mounting, and the stars on the detector.
//!
//! Paper eq 2 and 5: `z = T A_k v` with `T = dT(theta) T_bar`, so the true STU attitude is
//! `q_stu_icrs = dT(theta) T_bar A_k`. `--ra/--dec/--roll` give the *nominal* pointing
//! `T_bar A_0` at t = 0; a non-zero misalignment `theta` then moves the real field slightly,
//! which is what a daemon that knows only `T_bar` and the body attitude has to absorb.
//!
//! Stars come from the shipped catalogue with proper motion carried to the exposure epoch
//! ([`Catalog::stars_in_view`]); true centroids are eq 10-11 in pixels.

use std::path::Path;

use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use stu_hil::measurement::catalog::{Catalog, StarInView};
use stu_hil::measurement::geometry::{attitude_from_boresight, euler123, quat_from_wxyz};
use stu_hil::support::csvio::CsvTable;
use stu_hil::support::rng::SimRng;

use crate::cli::{ProfileKind, SceneConfig};
use crate::error::SimError;

/// Faintest magnitude used in paper mode (the whole shipped catalogue).
const PAPER_VMAG_MAX: f64 = 7.0;
/// Attempts at a random attitude with enough stars in paper mode before giving up on a frame.
const PAPER_MAX_TRIES: usize = 200;

/// The attitudes of one exposure.
#[derive(Debug, Clone, Copy)]
pub struct Pointing {
    /// True body attitude `A_k` (ICRS -> body).
    pub q_body_icrs: UnitQuaternion<f64>,
    /// True STU attitude `dT(theta) T_bar A_k`.
    pub q_stu_icrs: UnitQuaternion<f64>,
    /// What a bench computes from the body attitude and the nominal mounting: `T_bar A_k`.
    pub q_stu_nominal: UnitQuaternion<f64>,
}

/// Scripted body attitudes, interpolated by time.
#[derive(Debug, Clone)]
struct Script {
    times: Vec<f64>,
    quats: Vec<UnitQuaternion<f64>>,
}

impl Script {
    fn read(path: &Path) -> Result<Self, SimError> {
        let table = CsvTable::read(path)?;
        table.require_rows()?;
        let cols = ["t_s", "q_w", "q_x", "q_y", "q_z"].map(|c| table.require_column(c));
        let [t, w, x, y, z] = cols;
        let (t, w, x, y, z) = (t?, w?, x?, y?, z?);
        let mut times = Vec::with_capacity(table.len());
        let mut quats = Vec::with_capacity(table.len());
        for row in 0..table.len() {
            let time = table.number(row, t)?;
            let q = [
                table.number(row, w)?,
                table.number(row, x)?,
                table.number(row, y)?,
                table.number(row, z)?,
            ];
            let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
            if !(norm > 0.5 && norm < 1.5) {
                return Err(SimError::Script {
                    path: path.into(),
                    line: table.line_of(row),
                    reason: format!("quaternion norm {norm:.6} is not close to 1"),
                });
            }
            if times.last().is_some_and(|&last| time <= last) {
                return Err(SimError::Script {
                    path: path.into(),
                    line: table.line_of(row),
                    reason: "t_s must increase from row to row".into(),
                });
            }
            times.push(time);
            quats.push(quat_from_wxyz(q));
        }
        Ok(Self { times, quats })
    }

    /// Slerp between the rows around `t`; held before the first and after the last row.
    fn at(&self, t: f64) -> UnitQuaternion<f64> {
        let i = self.times.partition_point(|&x| x <= t);
        let last = self.quats.len() - 1;
        if i == 0 {
            return self.quats[0];
        }
        if i > last {
            return self.quats[last];
        }
        let (t0, t1) = (self.times[i - 1], self.times[i]);
        let s = (t - t0) / (t1 - t0);
        let (a, b) = (self.quats[i - 1], self.quats[i]);
        a.try_slerp(&b, s, 1e-12).unwrap_or(a)
    }
}

#[derive(Debug, Clone)]
enum Profile {
    Hold {
        q0: UnitQuaternion<f64>,
        jitter_rad: f64,
    },
    Slew {
        q0: UnitQuaternion<f64>,
        omega_body: Vector3<f64>,
    },
    Script(Script),
    Random,
}

/// The attitude profile, the mounting and the star field.
pub struct Scene {
    catalog: Catalog,
    config: SceneConfig,
    /// Nominal mounting `T_bar` as a quaternion (body -> STU).
    q_stu_body_nominal: UnitQuaternion<f64>,
    /// Misalignment `dT(theta)`.
    q_misalign: UnitQuaternion<f64>,
    profile: Profile,
    attitude_rng: SimRng,
    /// Draws which stars of the obscured corner are reported (its own stream, so switching
    /// the corner on does not change the attitudes).
    obscured_rng: SimRng,
}

/// A matrix from [`euler123`] as a unit quaternion.
fn quat_of_euler123(angles: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(euler123(angles)))
}

/// A uniformly distributed random rotation (normalised 4-D Gaussian).
pub fn random_attitude(rng: &mut SimRng) -> UnitQuaternion<f64> {
    loop {
        let q = nalgebra::Quaternion::new(rng.normal(), rng.normal(), rng.normal(), rng.normal());
        if q.norm() > 1e-6 {
            return UnitQuaternion::from_quaternion(q);
        }
    }
}

impl Scene {
    /// Build the scene; reads the attitude script if the profile needs one.
    pub fn new(catalog: Catalog, config: SceneConfig, seed: u64) -> Result<Self, SimError> {
        let q_stu_body_nominal = quat_of_euler123(&config.mount_rad);
        let q_misalign = quat_of_euler123(&config.misalign_rad);
        let q_stu0 = attitude_from_boresight(config.ra_rad, config.dec_rad, config.roll_rad);
        let q_body0 = q_stu_body_nominal.inverse() * q_stu0;
        let profile = match &config.profile {
            ProfileKind::Hold { jitter_rad } => Profile::Hold {
                q0: q_body0,
                jitter_rad: *jitter_rad,
            },
            ProfileKind::Slew { rate_stu } => Profile::Slew {
                q0: q_body0,
                omega_body: q_stu_body_nominal.inverse() * rate_stu,
            },
            ProfileKind::Script(path) => Profile::Script(Script::read(path)?),
            ProfileKind::Random => Profile::Random,
        };
        Ok(Self {
            catalog,
            config,
            q_stu_body_nominal,
            q_misalign,
            profile,
            attitude_rng: SimRng::substream(seed, 0xA771),
            obscured_rng: SimRng::substream(seed, 0x0B5C),
        })
    }

    /// The catalogue in use.
    pub fn catalog(&self) -> &Catalog {
        &self.catalog
    }

    /// Epoch (Julian year) of an exposure at simulated time `t_s`.
    pub fn epoch_at(&self, t_s: f64) -> f64 {
        self.config.epoch_jyear + t_s / (365.25 * 86_400.0)
    }

    fn pointing_from_body(&self, q_body_icrs: UnitQuaternion<f64>) -> Pointing {
        let q_stu_nominal = self.q_stu_body_nominal * q_body_icrs;
        Pointing {
            q_body_icrs,
            q_stu_icrs: self.q_misalign * q_stu_nominal,
            q_stu_nominal,
        }
    }

    /// The attitude of the exposure at simulated time `t_s` (profile, not paper mode).
    fn pointing(&mut self, t_s: f64) -> Pointing {
        let q_body = match &self.profile {
            Profile::Hold { q0, jitter_rad } => {
                let rng = &mut self.attitude_rng;
                let j = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * *jitter_rad;
                UnitQuaternion::from_scaled_axis(j) * q0
            }
            // A body turning at omega (body axes): A(t) = exp(-[omega t x]) A_0.
            Profile::Slew { q0, omega_body } => {
                UnitQuaternion::from_scaled_axis(-omega_body * t_s) * q0
            }
            Profile::Script(s) => s.at(t_s),
            Profile::Random => random_attitude(&mut self.attitude_rng),
        };
        self.pointing_from_body(q_body)
    }

    /// Drop the stars of the obscured corner (`--obscured-corner-px`) that are not reported:
    /// each one whose true centroid lies within the corner's size of the +x, +y corner along
    /// both axes stays with probability `--obscured-keep`.
    fn obscure(&mut self, stars: &mut Vec<StarInView>) {
        let Some((size_px, keep)) = self.config.obscured_corner else {
            return;
        };
        let edge = self.config.detector.half_extent_px() - size_px;
        let rng = &mut self.obscured_rng;
        stars.retain(|s| !(s.x_px > edge && s.y_px > edge) || rng.chance(keep));
    }

    /// The pointing and the stars on the detector for the exposure at `t_s`, brightest first.
    pub fn exposure(&mut self, t_s: f64) -> (Pointing, Vec<StarInView>) {
        let epoch = self.epoch_at(t_s);
        let detector = self.config.detector;
        if let Some(n) = self.config.paper_stars {
            let mut best: Option<(Pointing, Vec<StarInView>)> = None;
            for _ in 0..PAPER_MAX_TRIES {
                let q = random_attitude(&mut self.attitude_rng);
                let p = self.pointing_from_body(q);
                let mut stars =
                    self.catalog
                        .stars_in_view(&p.q_stu_icrs, &detector, PAPER_VMAG_MAX, epoch);
                self.obscure(&mut stars);
                let enough = stars.len() >= n;
                if best.as_ref().is_none_or(|(_, b)| stars.len() > b.len()) {
                    best = Some((p, stars));
                }
                if enough {
                    break;
                }
            }
            let Some((p, mut stars)) = best else {
                return (self.pointing(t_s), Vec::new());
            };
            // A random subset of n: partial Fisher-Yates.
            let rng = &mut self.attitude_rng;
            let take = n.min(stars.len());
            for i in 0..take {
                let j = i + rng.below((stars.len() - i) as u64) as usize;
                stars.swap(i, j);
            }
            stars.truncate(take);
            sort_brightest_first(&mut stars);
            return (p, stars);
        }
        let p = self.pointing(t_s);
        let mut stars =
            self.catalog
                .stars_in_view(&p.q_stu_icrs, &detector, self.config.vmag_max, epoch);
        self.obscure(&mut stars);
        sort_brightest_first(&mut stars);
        stars.truncate(stu_protocols::telemetry::MAX_STARS);
        (p, stars)
    }
}

fn sort_brightest_first(stars: &mut [StarInView]) {
    stars.sort_by(|a, b| {
        a.star
            .vmag
            .total_cmp(&b.star.vmag)
            .then(a.star.hip.cmp(&b.star.hip))
    });
}
