//! Exposures and reference attitudes matched by counter and time tag (external learning): an
//! exposure waits for its reference (bounded by `learning.reference_wait_ms`), a reference that
//! came first waits for its exposure, and a pair is learned from only when both time tags agree
//! and the reference check admits it.

use crate::config::settings::Settings;
use crate::daemon::reference::{Reference, ReferenceCheck};
use crate::pipeline::corrected_exposure::CorrectedExposure;
use crate::pipeline::{LearningSource, Pipeline};
use nalgebra::UnitQuaternion;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::time::{Duration, Instant};

/// Most exposures kept waiting for their reference.
const MAX_PENDING: usize = 4096;
/// Most references kept waiting for their exposure.
const MAX_EARLY_REFERENCES: usize = 1024;

/// What the reference task hands the loop: a usable reference, or why a datagram was not one.
pub(super) type ReferenceOutcome = Result<Reference, &'static str>;

/// Whether a reference's time tag belongs to an exposure's (within 1 ms).
fn same_time(reference_us: u64, exposure_us: u64) -> bool {
    reference_us.abs_diff(exposure_us) <= 1_000
}

/// Exposures and reference attitudes matched by counter and time tag (external learning), the
/// check a reference passes before it is learned from, and the reference counts.
pub(super) struct References {
    pub(super) check: ReferenceCheck,
    /// `learning.reference_wait_ms`.
    wait: Duration,
    /// Exposures waiting for their reference, with the deadline of each.
    pending: VecDeque<(CorrectedExposure, Instant)>,
    /// References that came before their exposure: counter -> (time tag, attitude, arrival),
    /// and the counters in arrival order.
    early: HashMap<u32, (u64, UnitQuaternion<f64>, Instant)>,
    early_order: VecDeque<u32>,
    pub(super) received: u64,
    /// Reference datagrams not used, by reason.
    pub(super) rejected: BTreeMap<&'static str, u64>,
    /// Exposures whose reference never came.
    pub(super) unmatched: u64,
}

impl References {
    /// Nothing matched yet; the check judges references only when learning is external.
    pub(super) fn new(settings: &Settings) -> Self {
        Self {
            check: ReferenceCheck::new(
                settings.reference_check.clone(),
                settings.learning == LearningSource::External,
            ),
            wait: Duration::from_millis(settings.reference_wait_ms),
            pending: VecDeque::new(),
            early: HashMap::new(),
            early_order: VecDeque::new(),
            received: 0,
            rejected: BTreeMap::new(),
            unmatched: 0,
        }
    }

    /// A reference rejected for `reason`, counted.
    fn reject(&mut self, reason: &'static str) {
        *self.rejected.entry(reason).or_default() += 1;
    }

    /// An exposure corrected: with its reference, when that came first, agrees in time and is
    /// admitted by the check, to learn from; else left waiting for its reference (bounded: a
    /// reference feed that stopped must not grow memory).
    pub(super) fn exposure_in(
        &mut self,
        pipeline: &Pipeline,
        corrected: CorrectedExposure,
    ) -> Option<(CorrectedExposure, UnitQuaternion<f64>)> {
        match self.early.remove(&corrected.counter) {
            Some((time_us, q, _)) if same_time(time_us, corrected.time_us) => self
                .check
                .admit(pipeline, &corrected, &q, &mut self.rejected)
                .then_some((corrected, q)),
            Some(_) => {
                self.reject("time_mismatch");
                None
            }
            None => {
                self.pending
                    .push_back((corrected, Instant::now() + self.wait));
                while self.pending.len() > MAX_PENDING {
                    self.pending.pop_front();
                    self.unmatched += 1;
                }
                None
            }
        }
    }

    /// A reference datagram: with the exposure it belongs to, when that is waiting, agrees in
    /// time and the check admits it, to learn from; kept (bounded, aged) until its exposure
    /// arrives when it came first.
    pub(super) fn reference_in(
        &mut self,
        pipeline: &Pipeline,
        reference: ReferenceOutcome,
    ) -> Option<(CorrectedExposure, UnitQuaternion<f64>)> {
        let (counter, time_us, q) = match reference {
            Ok(r) => r,
            Err(reason) => {
                self.reject(reason);
                return None;
            }
        };
        self.received += 1;
        let Some(index) = self.pending.iter().position(|(e, _)| e.counter == counter) else {
            if self
                .early
                .insert(counter, (time_us, q, Instant::now()))
                .is_none()
            {
                self.early_order.push_back(counter);
            }
            while self.early_order.len() > MAX_EARLY_REFERENCES {
                if let Some(old) = self.early_order.pop_front() {
                    if self.early.remove(&old).is_some() {
                        self.reject("expired");
                    }
                }
            }
            return None;
        };
        let (exposure, _) = self.pending.remove(index)?;
        // Counter and time tag must both agree (a tracker reboot reuses counters).
        if !same_time(time_us, exposure.time_us) {
            self.reject("time_mismatch");
            return None;
        }
        self.check
            .admit(pipeline, &exposure, &q, &mut self.rejected)
            .then_some((exposure, q))
    }

    /// At `now`: exposures past their deadline counted unmatched, references older than twice
    /// the wait and a second (their exposure never came, or came and was given up on) counted
    /// expired.
    pub(super) fn expire(&mut self, now: Instant) {
        while self
            .pending
            .front()
            .is_some_and(|(_, deadline)| *deadline <= now)
        {
            self.pending.pop_front();
            self.unmatched += 1;
        }
        let max_age = self.wait * 2 + Duration::from_secs(1);
        let before = self.early.len();
        self.early
            .retain(|_, (_, _, arrived)| now.duration_since(*arrived) <= max_age);
        if self.early.len() < before {
            *self.rejected.entry("expired").or_default() += (before - self.early.len()) as u64;
        }
        let early = &self.early;
        self.early_order.retain(|c| early.contains_key(c));
    }
}
