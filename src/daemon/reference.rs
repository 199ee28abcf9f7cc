//! The reference feed of `external` learning: who may send it, and whether each reference is
//! believed before anything is learned from it.
//!
//! Receiving: [`reference_task`] hears only the sources of `learning.reference_allow` (an
//! address, on any port or on one); every other datagram is dropped and counted, with one log
//! line per interval, not per datagram.
//!
//! Believing: [`ReferenceCheck::judge`] compares each reference with the exposure's own
//! solution from its raw (uncorrected) centroids. Their disagreement `d` (the rotation vector of
//! `q_ref q_raw^-1`, STU frame: rotations about x and y across the boresight, about z the roll;
//! for a mounting misalignment `theta` of eq 5-6 alone, `theta`) holds the rigid part the map is
//! meant to absorb (the misalignment and the distortion's own rigid part) plus the errors of
//! both. The rigid part learned so far, `m`, follows `d` at most `learning.max_rigid_step_arcsec`
//! per reference and never beyond `learning.max_rigid_arcsec` on any axis. A reference is learned
//! from only when `(d - m)^T (P_raw + s_ref^2 I)^-1 (d - m)` is within the chi-square quantile
//! of 3 degrees of freedom at [`REFERENCE_ALPHA`] (`disagrees` otherwise: random noise, jumps),
//! and while `m` is inside its bound (`rigid_bound` otherwise: learning pauses and says so).
//! Before the first reference is learned `m` settles: [`SETTLE_REFERENCES`] references in a row
//! that agree with their running mean (`settling`, not learned; one that breaks the run is
//! `disagrees` and the run starts again from it). When the raw solution is not valid the
//! exposure's corrected solution, if valid, is the check instead (it already carries the rigid
//! part the map holds; counted `checked_corrected`); when neither is, nothing vouches for the
//! reference and it is not learned (`unverified`).

use crate::config::learning::AllowedSource;

use crate::config::learning::ReferenceCheckSettings;
use crate::measurement::attitude::{
    chi_square_quantile, error_vector, solve_validated, Observation,
};
use crate::measurement::geometry::{quat_from_wxyz, unproject};
use crate::pipeline::corrected_exposure::CorrectedExposure;
use crate::pipeline::Pipeline;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use std::time::{Duration, Instant};
use stu_protocols::ccsds::{decode_packet, Packet};
use tokio::sync::mpsc;

/// A reference attitude as received: exposure counter, its time tag, `q_stu_icrs`.
pub(super) type Reference = (u32, u64, UnitQuaternion<f64>);

/// How far a reference quaternion's norm may be from 1 and still be normalised and used: a
/// zero or garbage quaternion is rejected, not turned into some attitude.
const REFERENCE_NORM_TOLERANCE: f64 = 1e-3;

/// Significance of the consistency test: a clean feed of 10^5 references loses about 0.1.
pub const REFERENCE_ALPHA: f64 = 1e-6;

/// References in a row that must agree before the first one is learned.
pub const SETTLE_REFERENCES: u32 = 10;

/// Least gain of the learned rigid part on each reference (before the step bound): a running
/// mean over the references since it settled, then over about the last 100.
const RIGID_MIN_GAIN: f64 = 0.01;

/// Seconds between two summaries of refused sources.
const REFUSAL_SUMMARY_S: u64 = 10;

const ARCSEC: f64 = std::f64::consts::PI / 180.0 / 3600.0;

/// A reference datagram as usable, or why it is not (the reason names the status counter).
pub(super) fn parse_reference(datagram: &[u8]) -> Result<Reference, &'static str> {
    match decode_packet(datagram) {
        Ok((Packet::Reference(r), _)) => {
            if !r.valid {
                return Err("flagged_invalid");
            }
            let norm = r.q_stu_icrs.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !(norm.is_finite() && (norm - 1.0).abs() <= REFERENCE_NORM_TOLERANCE) {
                return Err("bad_quaternion");
            }
            Ok((r.counter, r.time_us, quat_from_wxyz(r.q_stu_icrs)))
        }
        Ok(_) => Err("not_reference"),
        Err(_) => Err("undecodable"),
    }
}

/// Receive reference datagrams from the allowed sources; the others are counted
/// `not_allowed` (sent on as that reason) and summarised in the log once per interval.
pub(super) async fn reference_task(
    socket: tokio::net::UdpSocket,
    allow: Vec<AllowedSource>,
    tx: mpsc::Sender<Result<Reference, &'static str>>,
) {
    let mut buf = vec![0u8; 2048];
    let (mut refused, mut last_refused) = (0u64, None::<std::net::SocketAddr>);
    let mut summary_due = Instant::now();
    loop {
        let Ok((n, from)) = socket.recv_from(&mut buf).await else {
            // A socket error (e.g. out of descriptors): wait instead of spinning.
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        let item = if allow.iter().any(|a| a.admits(from)) {
            parse_reference(&buf[..n])
        } else {
            refused += 1;
            last_refused = Some(from);
            Err("not_allowed")
        };
        if refused > 0 && Instant::now() >= summary_due {
            if let Some(from) = last_refused {
                tracing::warn!(
                    "reference: {refused} datagrams dropped from sources outside learning.reference_allow (latest {from})"
                );
            }
            refused = 0;
            summary_due = Instant::now() + Duration::from_secs(REFUSAL_SUMMARY_S);
        }
        if tx.send(item).await.is_err() {
            return;
        }
    }
}

/// What to do with one matched reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Verdict {
    /// Learn from it.
    Learn,
    /// Not learned, and counted among the rejected references under this reason.
    Reject(&'static str),
    /// Not learned, not judged bad: the rigid part is still settling, or nothing vouches for it.
    Hold,
}

/// The rigid part learned from the reference and the counts of what was done with each one.
#[derive(Debug, Clone)]
pub(super) struct ReferenceCheck {
    settings: ReferenceCheckSettings,
    enabled: bool,
    /// Learned rigid part, rad (STU rotation vector: x, y across the boresight, z roll).
    rigid: Vector3<f64>,
    /// References in the current settling run (0: none yet) and their mean disagreement (not
    /// bounded); settled once the run is long enough.
    settle_run: u32,
    settle_mean: Vector3<f64>,
    settled: bool,
    /// References judged since it settled (the running mean's count).
    since_settled: u32,
    paused: bool,
    pub checked_corrected: u64,
    pub settling: u64,
    pub unverified: u64,
    pub pauses: u64,
}

impl ReferenceCheck {
    /// A check for a daemon that learns from the reference when `enabled` (else its status
    /// and metrics are empty).
    pub fn new(settings: ReferenceCheckSettings, enabled: bool) -> Self {
        Self {
            settings,
            enabled,
            rigid: Vector3::zeros(),
            settle_run: 0,
            settle_mean: Vector3::zeros(),
            settled: false,
            since_settled: SETTLE_REFERENCES,
            paused: false,
            checked_corrected: 0,
            settling: 0,
            unverified: 0,
            pauses: 0,
        }
    }

    /// Whether references are judged (external learning).
    pub fn active(&self) -> bool {
        self.enabled
    }

    /// Whether learning from the reference is paused at `learning.max_rigid_arcsec`.
    pub fn paused(&self) -> bool {
        self.paused
    }

    /// The learned rigid part, arcsec: rotation about x, about y, roll.
    pub fn rigid_arcsec(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.rigid[i] / ARCSEC)
    }

    /// Whether to learn from the reference `q_ref` of `exposure`; a rejection is counted in
    /// `rejected` under its reason.
    pub fn admit(
        &mut self,
        pipeline: &Pipeline,
        exposure: &CorrectedExposure,
        q_ref: &UnitQuaternion<f64>,
        rejected: &mut std::collections::BTreeMap<&'static str, u64>,
    ) -> bool {
        match self.judge(pipeline, exposure, q_ref) {
            Verdict::Learn => true,
            Verdict::Reject(reason) => {
                *rejected.entry(reason).or_default() += 1;
                false
            }
            Verdict::Hold => false,
        }
    }

    /// Judge the reference `q_ref` of `exposure` (see the module documentation).
    pub fn judge(
        &mut self,
        pipeline: &Pipeline,
        exposure: &CorrectedExposure,
        q_ref: &UnitQuaternion<f64>,
    ) -> Verdict {
        let p_ref = Matrix3::identity() * (self.settings.sigma_arcsec * ARCSEC).powi(2);
        let limit = chi_square_quantile(3.0, REFERENCE_ALPHA);
        if let Some((q_raw, p_raw)) = raw_solution(pipeline, exposure) {
            let d = error_vector(q_ref, &q_raw);
            return self.judge_disagreement(d, p_raw + p_ref, limit);
        }
        match exposure.attitude.as_ref().filter(|_| exposure.is_valid()) {
            Some(a) if self.settled => {
                self.checked_corrected += 1;
                if self.paused {
                    return Verdict::Reject("rigid_bound");
                }
                // The map already holds the rigid part: what is left should be noise.
                let e = error_vector(q_ref, &a.q_stu_icrs);
                match mahalanobis(&e, &(a.covariance + p_ref)) {
                    Some(m) if m <= limit => Verdict::Learn,
                    _ => Verdict::Reject("disagrees"),
                }
            }
            _ => {
                self.unverified += 1;
                Verdict::Hold
            }
        }
    }

    fn judge_disagreement(&mut self, d: Vector3<f64>, p: Matrix3<f64>, limit: f64) -> Verdict {
        if !self.settled {
            let agrees = mahalanobis(&(d - self.settle_mean), &p).is_some_and(|m| m <= limit);
            let broke = self.settle_run > 0 && !agrees;
            if self.settle_run == 0 || broke {
                self.settle_mean = d;
                self.settle_run = 1;
            } else {
                self.settle_run += 1;
                self.settle_mean += (d - self.settle_mean) / f64::from(self.settle_run);
            }
            self.rigid = self.settle_mean;
            self.bound();
            self.settled = self.settle_run >= SETTLE_REFERENCES;
            if self.settled {
                tracing::info!(
                    "reference: settled after {} agreeing references, rigid part {}",
                    self.settle_run,
                    self.describe()
                );
            }
            if broke {
                return Verdict::Reject("disagrees");
            }
            self.settling += 1;
            return Verdict::Hold;
        }
        let agrees = mahalanobis(&(d - self.rigid), &p).is_some_and(|m| m <= limit);
        let step = self.settings.max_rigid_step_arcsec * ARCSEC;
        self.since_settled = self.since_settled.saturating_add(1);
        let gain = (1.0 / f64::from(self.since_settled)).max(RIGID_MIN_GAIN);
        for i in 0..3 {
            self.rigid[i] += (gain * (d[i] - self.rigid[i])).clamp(-step, step);
        }
        self.bound();
        if self.paused {
            Verdict::Reject("rigid_bound")
        } else if agrees {
            Verdict::Learn
        } else {
            Verdict::Reject("disagrees")
        }
    }

    /// Hold the rigid part inside its bound; pause (and say so) once it presses on it, and
    /// resume once it is back two steps inside (so a noisy axis at the bound does not flap).
    fn bound(&mut self) {
        let max = self.settings.max_rigid_arcsec * ARCSEC;
        let resume = max - 2.0 * self.settings.max_rigid_step_arcsec * ARCSEC;
        let pressing = if self.paused {
            self.rigid.iter().any(|v| v.abs() > resume)
        } else {
            self.rigid.iter().any(|v| v.abs() >= max)
        };
        for v in self.rigid.iter_mut() {
            *v = v.clamp(-max, max);
        }
        if pressing && !self.paused {
            self.pauses += 1;
            tracing::warn!(
                "reference: the rigid part reached learning.max_rigid_arcsec = {}\" ({}): learning from the reference pauses",
                self.settings.max_rigid_arcsec,
                self.describe()
            );
        } else if !pressing && self.paused {
            tracing::info!(
                "reference: the rigid part is back inside its bound ({}): learning resumes",
                self.describe()
            );
        }
        self.paused = pressing;
    }

    fn describe(&self) -> String {
        let [x, y, z] = self.rigid_arcsec();
        format!("x {x:.1}\" y {y:.1}\" roll {z:.1}\"")
    }

    /// The status-line group: the rigid part, the pause, and the counts that are not zero.
    pub fn status(&self) -> String {
        if !self.enabled {
            return String::new();
        }
        let counts: Vec<String> = [
            ("settling", self.settling),
            ("unverified", self.unverified),
            ("checked corrected", self.checked_corrected),
            ("pauses", self.pauses),
        ]
        .iter()
        .filter(|(_, n)| *n > 0)
        .map(|(k, n)| format!("{k} {n}"))
        .collect();
        format!(
            " | rigid {}{}{}",
            self.describe(),
            if self.paused { " PAUSED at bound" } else { "" },
            if counts.is_empty() {
                String::new()
            } else {
                format!(" ({})", counts.join(", "))
            }
        )
    }

    /// Prometheus lines: `(name, help, type, value)`.
    pub fn metrics(&self) -> Vec<(&'static str, &'static str, &'static str, String)> {
        if !self.enabled {
            return Vec::new();
        }
        let [x, y, z] = self.rigid_arcsec();
        vec![
            (
                "reference_rigid_x_arcsec",
                "learned rigid part: rotation about STU x, arcsec",
                "gauge",
                x.to_string(),
            ),
            (
                "reference_rigid_y_arcsec",
                "learned rigid part: rotation about STU y, arcsec",
                "gauge",
                y.to_string(),
            ),
            (
                "reference_rigid_roll_arcsec",
                "learned rigid part: roll about the boresight, arcsec",
                "gauge",
                z.to_string(),
            ),
            (
                "reference_learning_paused",
                "1 while learning from the reference is paused at learning.max_rigid_arcsec",
                "gauge",
                u8::from(self.paused).to_string(),
            ),
            (
                "reference_pauses_total",
                "times learning from the reference paused at its bound",
                "counter",
                self.pauses.to_string(),
            ),
            (
                "references_settling_total",
                "references not learned while the rigid part settled",
                "counter",
                self.settling.to_string(),
            ),
            (
                "references_unverified_total",
                "references not learned: neither the raw nor the corrected solution was valid",
                "counter",
                self.unverified.to_string(),
            ),
        ]
    }
}

/// `e^T P^-1 e`, or `None` for a singular `P`.
fn mahalanobis(e: &Vector3<f64>, p: &Matrix3<f64>) -> Option<f64> {
    let m = (e.transpose() * p.try_inverse()? * e)[0];
    m.is_finite().then_some(m)
}

/// The exposure's attitude from its raw centroids, with its covariance, when valid: the
/// same noise model and tests as the corrected one, with the model term of an empty map
/// (nothing of the distortion is taken out).
fn raw_solution(
    pipeline: &Pipeline,
    exposure: &CorrectedExposure,
) -> Option<(UnitQuaternion<f64>, Matrix3<f64>)> {
    let s = pipeline.settings();
    let f = s.detector.focal_px();
    let model_term_px = s.noise.model_term_px(0);
    let observations: Vec<Observation> = exposure
        .stars
        .iter()
        .map(|star| Observation {
            stu: unproject(star.x_meas_px / f, star.y_meas_px / f),
            icrs: star.icrs,
            sigma_rad: s.noise.sigma_px(star.mag, model_term_px) / f,
        })
        .collect();
    let verdict = solve_validated(&observations, &s.gate);
    let valid = verdict.is_valid();
    verdict.solution.filter(|_| valid).map(|a| {
        let common = s.noise.common_covariance(0, f);
        (a.q_stu_icrs, a.covariance + common)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(max_rigid_arcsec: f64) -> ReferenceCheck {
        ReferenceCheck::new(
            ReferenceCheckSettings {
                allow: Vec::new(),
                sigma_arcsec: 1.0,
                max_rigid_arcsec,
                max_rigid_step_arcsec: 0.5,
            },
            true,
        )
    }

    /// The raw solution's covariance of a typical field: 1" across the boresight, 10" in roll.
    fn p() -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 100.0)) * ARCSEC * ARCSEC
    }

    fn arcsec(v: [f64; 3]) -> Vector3<f64> {
        Vector3::from(v) * ARCSEC
    }

    fn judge(c: &mut ReferenceCheck, d: [f64; 3]) -> Verdict {
        let limit = chi_square_quantile(3.0, REFERENCE_ALPHA);
        c.judge_disagreement(arcsec(d), p(), limit)
    }

    #[test]
    fn a_steady_offset_settles_then_is_learned_as_the_rigid_part() {
        let mut c = check(300.0);
        for k in 0..SETTLE_REFERENCES {
            let d = [20.0 + 0.3 * f64::from(k % 3), -10.0, 60.0];
            assert_eq!(judge(&mut c, d), Verdict::Hold, "reference {k}");
        }
        assert!(c.settled && c.settling == u64::from(SETTLE_REFERENCES));
        for _ in 0..50 {
            assert_eq!(judge(&mut c, [20.0, -10.0, 60.0]), Verdict::Learn);
        }
        let r = c.rigid_arcsec();
        assert!(
            (r[0] - 20.0).abs() < 0.5 && (r[1] + 10.0).abs() < 0.1 && (r[2] - 60.0).abs() < 0.1
        );
        assert_eq!(c.pauses, 0);
    }

    #[test]
    fn a_jump_is_rejected_and_the_rigid_part_moves_at_most_its_step() {
        let mut c = check(300.0);
        for _ in 0..SETTLE_REFERENCES {
            judge(&mut c, [0.0; 3]);
        }
        for k in 0..20 {
            assert_eq!(
                judge(&mut c, [30.0, 0.0, 0.0]),
                Verdict::Reject("disagrees")
            );
            let moved = c.rigid_arcsec()[0];
            assert!(
                moved <= 0.5 * f64::from(k + 1) + 1e-9,
                "{moved}\" after {k}"
            );
        }
    }

    #[test]
    fn references_that_disagree_with_each_other_never_settle() {
        let mut c = check(300.0);
        let mut rejected = 0;
        for k in 0..200 {
            let s = if k % 2 == 0 { 40.0 } else { -40.0 };
            match judge(&mut c, [s, -s, 0.0]) {
                Verdict::Learn => panic!("learned at {k}"),
                Verdict::Reject(_) => rejected += 1,
                Verdict::Hold => {}
            }
        }
        assert!(!c.settled && rejected >= 199);
    }

    #[test]
    fn a_rigid_part_beyond_its_bound_pauses_learning_at_the_bound() {
        let mut c = check(60.0);
        for _ in 0..SETTLE_REFERENCES {
            judge(&mut c, [0.0, 0.0, 100.0]);
        }
        assert_eq!(c.rigid_arcsec()[2], 60.0);
        assert!(c.paused && c.pauses == 1);
        for _ in 0..100 {
            assert_eq!(
                judge(&mut c, [0.0, 0.0, 100.0]),
                Verdict::Reject("rigid_bound")
            );
        }
        assert_eq!(c.rigid_arcsec()[2], 60.0);
        // The feed comes back inside the bound: the rigid part follows it, learning resumes.
        let mut learned = false;
        for _ in 0..400 {
            learned |= judge(&mut c, [0.0, 0.0, 40.0]) == Verdict::Learn;
        }
        assert!(learned && !c.paused && c.pauses == 1);
        assert!(c.status().contains("pauses 1") && !c.status().contains("PAUSED"));
    }

    #[test]
    fn only_an_allowed_source_is_admitted() {
        let any_port = AllowedSource {
            ip: "127.0.0.1".parse().unwrap(),
            port: None,
        };
        let one_port = AllowedSource {
            ip: "127.0.0.1".parse().unwrap(),
            port: Some(4000),
        };
        let from = |s: &str| s.parse::<std::net::SocketAddr>().unwrap();
        assert!(any_port.admits(from("127.0.0.1:5")));
        assert!(!any_port.admits(from("127.0.0.2:5")));
        assert!(one_port.admits(from("127.0.0.1:4000")));
        assert!(!one_port.admits(from("127.0.0.1:4001")));
    }
}
