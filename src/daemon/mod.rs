//! The live daemon behind `stu-hil run`: input adapter -> decoder -> pipeline -> forwarders,
//! with learning from a reference attitude, sigma selection, checkpoints and status.
//!
//! - [`input`]: serial (UART or slcan), SocketCAN and replay adapters, reopened with backoff.
//! - [`output`]: CCSDS over UDP, inline re-emission, corrected CSV log.
//! - `telecommand`: CCSDS telecommands from the ground and their acknowledgements.
//! - this module: the event loop that owns the [`Pipeline`] and the model.
//!
//! The loop never waits for a reference before forwarding: an exposure is corrected and sent at
//! once, then waits (bounded by `learning.reference_wait_ms`) for its reference attitude to be
//! learned from; one that waits too long is counted unmatched. Learning can be frozen with
//! SIGUSR1 and unfrozen with SIGUSR2; the state is in every attitude packet ([`signals`]).
//!
//! Checkpoints: the path is locked and its directory created before the model is loaded; a save
//! starts `checkpoint.every_s` after the previous one started, or when it finished if that is
//! later, off the event loop; every failure is logged and counted (status line, metrics), and a
//! failed final checkpoint is reported in the [`RunSummary`] for a non-zero exit.

mod background_refresh;
pub mod input;
pub mod metrics;
pub mod output;
pub(crate) mod ranking;
mod reference;
pub mod signals;
mod telecommand;

use crate::config::{InlineOutput, InputSource, Settings, SigmaMode};
use crate::estimators::checkpoint::{self, CheckpointError};
use crate::estimators::covariate_scales::{ChosenScales, LiveScaleSearch};
use crate::estimators::grnn::online::refresh_status::RefreshLimit;
use crate::estimators::grnn::online::EstimatorMode;
use crate::estimators::grnn::online::LiveEstimator;
use crate::estimators::grnn::online::OnlineConfigError;
use crate::estimators::grnn::online::OnlineGrnn;
use crate::estimators::grnn::sigma::{scheduled_sigma, CvPoint};
use crate::estimators::interface::Sample;
use crate::estimators::phase::{s_curve_path, PhaseModel};
use crate::measurement::catalog::Catalog;
use crate::measurement::covariates::Covariates;
use crate::measurement::distortion::DistortionGrid;
use crate::pipeline::corrected_exposure::CorrectedExposure;
use crate::pipeline::LearningSource;
use crate::pipeline::Pipeline;
use crate::pipeline::PipelineCounters;
use crate::pipeline::PipelineSettings;
use crate::support::budget::{self, Budget, Cancel, Stop};
use crate::support::rng::SimRng;
use input::InputEvent;
use nalgebra::UnitQuaternion;
use output::{
    attitude_packet, attitude_v2_packet, centroids_packet, corrected_exposure_message,
    CorrectedLog, InlineItem, LearningState, RelayCounters, UdpForwarder,
};
use ranking::{Ranking, SwitchRule, CANDIDATES};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};
use stu_protocols::ccsds::Packet;
use thiserror::Error;
use tokio::sync::{mpsc, watch};

/// Why the daemon could not start (fatal; runtime faults are counted, not returned).
#[derive(Debug, Error)]
pub enum DaemonError {
    #[error("checkpoint: {0}")]
    Checkpoint(#[from] CheckpointError),
    #[error("model: {0}")]
    Model(#[from] OnlineConfigError),
    #[error("prior map: {0}")]
    Prior(#[from] crate::support::csvio::CsvError),
    #[error("prior map {path}: node ({x_px}, {y_px}) px has offset ({dx_px}, {dy_px}) px, beyond the bound of {bound_px} px (model.prior_max_offset_px); a distortion map of this tracker should not move a star that far")]
    PriorBound {
        path: std::path::PathBuf,
        x_px: f64,
        y_px: f64,
        dx_px: f64,
        dy_px: f64,
        bound_px: f64,
    },
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
}

fn io_error(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> DaemonError {
    let what = what.into();
    move |source| DaemonError::Io { what, source }
}

/// Live progress, for the demo's progress bar and for tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    pub exposures_out: u64,
    pub samples_learned: u64,
}

/// What a run did, returned when it stops.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub pipeline: PipelineCounters,
    pub exposures_out: u64,
    pub bad_frames: BTreeMap<&'static str, u64>,
    pub references_received: u64,
    /// Reference datagrams that were not usable references, by reason (`undecodable`,
    /// `not_reference`, `flagged_invalid`, `bad_quaternion`, `time_mismatch`, `expired`).
    pub references_rejected: BTreeMap<&'static str, u64>,
    pub unmatched_exposures: u64,
    pub inline_dropped: u64,
    pub udp_send_errors: u64,
    /// Exposures whose CCSDS packets could not be encoded (sent nowhere over UDP).
    pub encode_failures: u64,
    /// Non-exposure messages from the tracker (relayed inline on a UART link).
    pub messages_in: u64,
    /// Host commands written to the tracker / dropped (link down, or no UART tracker).
    pub commands_to_tracker: u64,
    pub commands_dropped: u64,
    /// Why the input stopped, when it failed (a replay that could not be read): the run is a
    /// failure.
    pub input_error: Option<String>,
    pub checkpoints_written: u64,
    pub checkpoint_failures: u64,
    /// Why the checkpoint on the way out failed, if it did (the learned state since the last
    /// good checkpoint is lost: the caller exits non-zero).
    pub final_checkpoint_error: Option<String>,
    pub model: OnlineGrnn,
}

/// Chooses sigma as samples accumulate: fixed, the eq 19 schedule, or leave-one-out on a
/// reservoir of learned samples, scaled to the number learned; and, with `model.estimator =
/// auto`, the estimator the live model serves, ranked on the same reservoir ([`ranking`]).
struct SigmaTuner {
    mode: SigmaMode,
    estimator_mode: EstimatorMode,
    /// When `auto` switches estimator (`model.estimator_switch_z`, `model.estimator_margin`).
    rule: SwitchRule,
    reservoir: Vec<Sample>,
    /// The exposure each reservoir sample came from (counted by [`SigmaTuner::observe`]).
    reservoir_exposures: Vec<u64>,
    seen: u64,
    exposures_seen: u64,
    rng: SimRng,
    next_search_at: u64,
    every: u64,
    search: Option<std::thread::JoinHandle<(Ranking, Option<Stop>)>>,
    /// The running search's ranking so far, sent after each candidate is scored: the served
    /// estimator's sigma source first, so the sigma follows as soon as with a fixed estimator,
    /// then the cheapest (the lattice GP), so a switch does not wait for the dearest (the
    /// local-linear search).
    partial: Option<std::sync::mpsc::Receiver<Ranking>>,
    /// The reservoir point the sigma last followed from the running search's partial rankings.
    followed: Option<CvPoint>,
    floor_px: f64,
    sigma0_px: f64,
    n0: f64,
    q: f64,
    /// `auto` covariate scales, chosen on the reservoir ([`crate::estimators::covariate_scales`]).
    scales: crate::estimators::covariate_scales::LiveScaleSearch,
    /// A replay rebuilds the model's estimate in step when sigma or the estimator changes (its
    /// output does not depend on thread timing); a live link asks the background refresh for
    /// it, so the event loop never runs a refresh (a switch to the lattice GP fits its
    /// hyperparameters: one to three seconds).
    refresh_in_step: bool,
    /// What bounds each search ([`crate::support::budget`]); the daemon's cancellation flag stops them.
    jobs: RefreshLimit,
    /// Searches stopped by their budget or cancelled (their rankings were not used).
    cancelled_searches: u64,
}

/// What the tuner wants changed on the model.
#[derive(Debug, Clone, Copy, Default)]
struct Change {
    sigma_px: Option<f64>,
    estimator: Option<LiveEstimator>,
}

const RESERVOIR: usize = 4_000;

impl SigmaTuner {
    fn new(settings: &Settings, grid_step_px: f64) -> Self {
        let m = &settings.model_file;
        Self {
            mode: settings.sigma,
            estimator_mode: settings.estimator,
            rule: SwitchRule {
                z: m.estimator_switch_z,
                margin: m.estimator_margin,
            },
            reservoir: Vec::with_capacity(RESERVOIR),
            reservoir_exposures: Vec::with_capacity(RESERVOIR),
            seen: 0,
            exposures_seen: 0,
            rng: SimRng::new(0x5167),
            next_search_at: m.cv_every_samples.min(1_500),
            every: m.cv_every_samples,
            search: None,
            partial: None,
            followed: None,
            floor_px: m.sigma_floor_steps * grid_step_px,
            sigma0_px: m.sigma_initial_px,
            n0: m.schedule_n0,
            q: m.schedule_q,
            scales: LiveScaleSearch::new(m.auto_scales(), m.cv_every_samples),
            refresh_in_step: matches!(settings.input, InputSource::Replay { .. }),
            jobs: RefreshLimit::default(),
            cancelled_searches: 0,
        }
    }

    /// After resuming a model that has learned `samples_learned` samples: its sigma, estimator
    /// and scales were chosen on far more samples than a reservoir just started holds, so the
    /// next searches wait for `model.cv_every_samples` new ones (not the first 200).
    fn resumed(&mut self, samples_learned: u64) {
        if samples_learned > 0 {
            self.next_search_at = samples_learned.saturating_add(self.every);
            self.scales.resumed(samples_learned);
        }
    }

    /// Bound every search from now on (the sigma and estimator search, the covariate scales).
    fn set_limit(&mut self, limit: RefreshLimit) {
        self.scales.limit = limit.clone();
        self.jobs = limit;
    }

    fn initial(&self, samples_learned: u64, dimension: usize) -> f64 {
        match self.mode {
            SigmaMode::Fixed(s) => s,
            SigmaMode::Schedule => {
                scheduled_sigma(self.sigma0_px, self.n0, self.q, dimension, samples_learned)
                    .max(self.floor_px)
            }
            SigmaMode::Auto => self.sigma0_px,
        }
    }

    /// Reservoir sampling (Vitter's algorithm R) of every learned sample; `samples` are one
    /// exposure's.
    fn observe(&mut self, samples: &[Sample]) {
        if samples.is_empty() {
            return;
        }
        let exposure = self.exposures_seen;
        self.exposures_seen += 1;
        for s in samples {
            self.seen += 1;
            if self.reservoir.len() < RESERVOIR {
                self.reservoir.push(*s);
                self.reservoir_exposures.push(exposure);
            } else {
                let j = self.rng.below(self.seen) as usize;
                if let (Some(slot), Some(e)) = (
                    self.reservoir.get_mut(j),
                    self.reservoir_exposures.get_mut(j),
                ) {
                    *slot = *s;
                    *e = exposure;
                }
            }
        }
    }

    /// Move the model to the sigma and estimator the rules want now, if they changed, and
    /// rebuild its estimate (in step in a replay, else by the background refresh).
    fn apply(&mut self, model: &mut OnlineGrnn) {
        self.scales.poll(model, &self.reservoir, self.floor_px);
        let change = self.update(model);
        if let Some(sigma) = change.sigma_px {
            match self.mode {
                SigmaMode::Auto => tracing::info!(
                    "sigma {:.2} -> {sigma:.2} px (leave-one-out on {} reservoir samples)",
                    model.sigma_px(),
                    self.reservoir.len()
                ),
                _ => tracing::debug!(
                    "sigma {:.2} -> {sigma:.2} px (eq 19 schedule)",
                    model.sigma_px()
                ),
            }
            model.set_sigma_px(sigma);
        }
        if let Some(estimator) = change.estimator {
            model.set_estimator(estimator);
        }
        if change.sigma_px.is_some() || change.estimator.is_some() {
            if self.refresh_in_step {
                model.refresh();
            } else {
                model.request_refresh();
            }
        }
    }

    /// Whether a background leave-one-out search is wanted at all.
    fn searches(&self) -> bool {
        self.mode == SigmaMode::Auto || self.estimator_mode == EstimatorMode::Auto
    }

    /// Take a ranking (partial while the search runs, `finished` at its end) into `change`:
    /// under `auto` the estimator it chooses (logged when it switches, and at the end of every
    /// search), and the sigma of the estimator then served (from a partial ranking only when
    /// its point is new).
    fn consider(
        &mut self,
        ranking: &Ranking,
        finished: bool,
        model: &OnlineGrnn,
        change: &mut Change,
    ) {
        let current = change.estimator.unwrap_or(model.estimator());
        let chosen = match self.estimator_mode {
            EstimatorMode::Fixed(e) => e,
            // A partial ranking decides only once the current estimator is scored in it.
            EstimatorMode::Auto if finished || ranking.of(current).is_some() => {
                ranking.choose(current, self.rule)
            }
            EstimatorMode::Auto => current,
        };
        if self.estimator_mode == EstimatorMode::Auto && (finished || chosen != current) {
            let verdict = if chosen == current {
                "keeps"
            } else {
                "switches to"
            };
            tracing::info!(
                "estimator: cross-validated on {} reservoir samples: {}; {verdict} {} (switch at z >= {:.1}, margin {:.0}%)",
                ranking.samples,
                ranking.describe(current),
                chosen.name(),
                self.rule.z,
                100.0 * self.rule.margin
            );
        }
        if chosen != model.estimator() {
            change.estimator = Some(chosen);
        } else {
            change.estimator = None;
        }
        let point = ranking.sigma_point(chosen);
        if finished || point != self.followed {
            self.followed = if finished { None } else { point };
            if let Some(s) = point.and_then(|best| self.sigma_for(best, model)) {
                change.sigma_px = Some(s);
            }
        }
    }

    /// The sigma and estimator to use now, where they changed.
    fn update(&mut self, model: &OnlineGrnn) -> Change {
        let n = model.samples_learned();
        let dimension = model.config().scale.dimension();
        let mut change = Change::default();
        if self.mode == SigmaMode::Schedule {
            let s = self.initial(n, dimension);
            change.sigma_px = ((s - model.sigma_px()).abs() > 1e-9).then_some(s);
        }
        if !self.searches() {
            return change;
        }
        let partial: Vec<Ranking> = self
            .partial
            .as_ref()
            .map(|rx| rx.try_iter().collect())
            .unwrap_or_default();
        for ranking in &partial {
            self.consider(ranking, false, model, &mut change);
        }
        if let Some(handle) = &self.search {
            if !handle.is_finished() {
                return change;
            }
        }
        if let Some(handle) = self.search.take() {
            self.partial = None;
            self.followed = None;
            // Finished: joining does not block.
            match handle.join() {
                Ok((_, Some(stop))) => {
                    self.cancelled_searches += 1;
                    tracing::warn!(
                        "sigma and estimator search {stop}: the served sigma and estimator are kept ({} searches stopped)",
                        self.cancelled_searches
                    );
                    return change;
                }
                Ok((ranking, None)) => {
                    self.consider(&ranking, true, model, &mut change);
                    return change;
                }
                Err(_) => tracing::error!("sigma and estimator search: the thread panicked"),
            }
        }
        if n >= self.next_search_at && self.reservoir.len() >= 200 {
            self.next_search_at = n + self.every;
            // Ranked on what the position map has to explain: the linear covariate term (if
            // any) taken out.
            let reservoir = ranking::Reservoir {
                samples: self
                    .reservoir
                    .iter()
                    .map(|s| model.without_linear_term(s))
                    .collect(),
                exposures: self.reservoir_exposures.clone(),
            };
            let scale = model.config().scale;
            let floor = self.floor_px.max(2.0);
            // Which candidates need a search: every one under `auto`, else the configured one
            // (the GRNN for the lattice GP's sigma).
            let wanted = |e: LiveEstimator| match self.estimator_mode {
                EstimatorMode::Auto => true,
                EstimatorMode::Fixed(LiveEstimator::LatticeGp) => e == LiveEstimator::Grnn,
                EstimatorMode::Fixed(fixed) => e == fixed,
            };
            // The one the served estimator's sigma follows first, then the lattice GP (cheap),
            // then the rest.
            let sigma_source = match model.estimator() {
                LiveEstimator::LatticeGp => LiveEstimator::Grnn,
                e => e,
            };
            let mut order = vec![sigma_source];
            for e in [LiveEstimator::LatticeGp].into_iter().chain(CANDIDATES) {
                if !order.contains(&e) {
                    order.push(e);
                }
            }
            order.retain(|e| wanted(*e));
            let geometry = (model.config().detector, model.grid_step_px());
            let gp_hyper = model.gp_hyper();
            let (tx, rx) = std::sync::mpsc::channel();
            let budget = Budget::new(&self.jobs.cancel, self.jobs.time);
            let spawned = std::thread::Builder::new()
                .name("sigma-search".into())
                .spawn(move || {
                    lower_thread_priority();
                    budget.run(|| {
                        let mut ranking = Ranking::of_reservoir(&reservoir, &geometry.0);
                        for (k, e) in order.iter().enumerate() {
                            ranking.score(
                                *e,
                                &reservoir.samples,
                                scale,
                                floor,
                                1,
                                geometry,
                                gp_hyper,
                            );
                            // A stopped search is not ranked (a candidate it cut short would
                            // lose unfairly).
                            if let Err(stop) = budget::check() {
                                return (ranking, Some(stop));
                            }
                            if k + 1 < order.len() {
                                // The receiver is gone only if the daemon stopped.
                                let _ = tx.send(ranking.clone());
                            }
                        }
                        (ranking, None)
                    })
                });
            match spawned {
                Ok(handle) => {
                    self.search = Some(handle);
                    self.partial = Some(rx);
                }
                Err(e) => tracing::warn!("sigma search not started: {e}"),
            }
        }
        change
    }
}

impl SigmaTuner {
    /// Under `sigma = auto`, the model's sigma for a candidate's best reservoir point, scaled
    /// to the number learned; `None` when it is the sigma already in use (or not `auto`).
    fn sigma_for(&self, best: CvPoint, model: &OnlineGrnn) -> Option<f64> {
        if self.mode != SigmaMode::Auto {
            return None;
        }
        let dimension = model.config().scale.dimension();
        // Asymptotically optimal kernel width shrinks as n^(-1/(d+4)).
        let ratio = (model.samples_learned() as f64 / self.reservoir.len().max(1) as f64).max(1.0);
        let s = (best.sigma_px * ratio.powf(-1.0 / (dimension as f64 + 4.0))).max(self.floor_px);
        ((s - model.sigma_px()).abs() > 1e-9).then_some(s)
    }
}

/// Give the calling thread the lowest CPU priority (nice 19), so a background sigma search
/// never delays an exposure on a machine with few cores. Best effort.
fn lower_thread_priority() {
    // SAFETY: gettid has no preconditions; setpriority on our own thread id only changes its
    // nice value (Linux keeps one per thread).
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, 19);
    }
}

/// Claim the checkpoint path (directory created, `PATH.lock` held) and clear the temporary
/// files a killed writer left.
fn claim_checkpoint(path: &std::path::Path) -> Result<checkpoint::CheckpointLock, DaemonError> {
    let lock = checkpoint::CheckpointLock::acquire(path)?;
    for stale in checkpoint::remove_stale_temps(path)? {
        tracing::warn!(
            "removed {}, left by a checkpoint writer that was killed",
            stale.display()
        );
    }
    Ok(lock)
}

/// The next signal, or never without a signal stream.
async fn next_signal(events: &mut Option<signals::Events>) -> signals::Signal {
    match events {
        Some(events) => events.recv().await,
        None => std::future::pending().await,
    }
}

type CheckpointJob = tokio::task::JoinHandle<Result<(), CheckpointError>>;

/// The outcome of the checkpoint being written, or never when none is.
async fn checkpoint_done(job: &mut Option<CheckpointJob>) -> Result<(), String> {
    match job {
        Some(job) => match job.await {
            Ok(result) => result.map_err(|e| e.to_string()),
            Err(e) => Err(format!("checkpoint task failed: {e}")),
        },
        None => std::future::pending().await,
    }
}

/// Load the model: the last good checkpoint, else a fresh model (seeded by the prior map).
/// Also returns the checkpoint's sections other than `ESEL` (kept and written back at every
/// save; the estimator choice in `ESEL` is applied here).
fn initial_model(
    settings: &Settings,
    tuner: &SigmaTuner,
) -> Result<(OnlineGrnn, Vec<checkpoint::Section>), DaemonError> {
    if let Some(path) = &settings.checkpoint {
        let free_scales = settings.model_file.auto_scales();
        if let Some(loaded) = checkpoint::load_compatible(path, &settings.model, free_scales)? {
            if let Some(why) = &loaded.skipped {
                tracing::error!("passed over a checkpoint: {why}");
            }
            tracing::info!(
                "resumed from {} ({} samples learned, sigma {:.1} px)",
                loaded.from.display(),
                loaded.model.samples_learned(),
                loaded.model.sigma_px()
            );
            let mut model = loaded.model;
            model.set_refresh_limit(tuner.jobs.clone());
            configure_live_model(settings, &mut model)?;
            let (choice, kept): (Vec<_>, Vec<_>) = loaded
                .sections
                .into_iter()
                .partition(|s| s.tag == ESTIMATOR_SECTION);
            if settings.estimator == EstimatorMode::Auto {
                match choice.first().map(|s| LiveEstimator::from_bytes(&s.bytes)) {
                    Some(Some(e)) => {
                        tracing::info!("estimator {} (chosen before, from the checkpoint)", e.name());
                        model.set_estimator(e);
                    }
                    Some(None) => tracing::warn!(
                        "the checkpoint's estimator choice is not one this build knows; starting with grnn"
                    ),
                    None => {}
                }
            }
            return Ok((model, kept));
        }
    }
    Ok((fresh_model(settings, tuner)?, Vec::new()))
}

/// The section that persists the live estimator choice.
const ESTIMATOR_SECTION: [u8; 4] = *b"ESEL";

/// The estimator and shrinkage the configuration asks for (`model.estimator`: a fixed choice,
/// or the GRNN until the reservoir ranks the candidates; `model.gp_length_px` etc.: the lattice
/// GP's hyperparameters, if known; with a prior map `model.prior_grid`, the empirical-Bayes
/// shrinkage toward it (`model.shrink_auto`, the default), else `model.shrink_n_eff` toward the
/// prior map or zero).
fn configure_live_model(settings: &Settings, model: &mut OnlineGrnn) -> Result<(), DaemonError> {
    model.set_estimator(match settings.estimator {
        EstimatorMode::Fixed(e) => e,
        EstimatorMode::Auto => LiveEstimator::Grnn,
    });
    let m = &settings.model_file;
    model.set_gp_hyper(m.gp_hyper());
    model.set_shrink_n_eff(m.shrink_n_eff);
    model.set_shrink_grnn(m.shrink_grnn);
    match &m.prior_grid {
        Some(path) if m.shrink_n_eff > 0.0 || m.shrink_auto => {
            let grid = DistortionGrid::read_csv(path)?;
            model.set_shrink_target(Some(&|x, y| grid.interpolate(x, y)));
        }
        _ => model.set_shrink_target(None),
    }
    model.set_shrink_auto(m.shrink_auto && m.prior_grid.is_some());
    Ok(())
}

/// The sections that persist state beside the model: the S-curve term (`model.s_curve`) and
/// the covariate scales chosen on the reservoir (`auto`).
const PHASE_SECTION: [u8; 4] = *b"PHAS";
const SCALES_SECTION: [u8; 4] = *b"CSCL";

/// The sections a checkpoint carries: the estimator choice, the S-curve term and the chosen
/// scales as they are now, and whatever else was kept from the checkpoint the run resumed from
/// (a kept `PHAS` or `CSCL` only while this run has none of its own, so switching a feature off
/// does not throw its learned state away).
fn sections_to_save(
    pipeline: &Pipeline,
    tuner: &SigmaTuner,
    kept: &[checkpoint::Section],
) -> Vec<checkpoint::Section> {
    let mut sections = vec![checkpoint::Section {
        tag: ESTIMATOR_SECTION,
        bytes: pipeline.model().estimator().to_bytes(),
    }];
    if let Some(phase) = pipeline.phase() {
        sections.push(checkpoint::Section {
            tag: PHASE_SECTION,
            bytes: phase.to_bytes(),
        });
    }
    if let Some(chosen) = &tuner.scales.chosen {
        sections.push(checkpoint::Section {
            tag: SCALES_SECTION,
            bytes: chosen.to_bytes(),
        });
    }
    sections.extend(
        kept.iter()
            .filter(|k| !sections.iter().any(|s| s.tag == k.tag))
            .cloned()
            .collect::<Vec<_>>(),
    );
    sections
}

/// Resume the S-curve term and the chosen scales from the checkpoint's sections. A section
/// that does not fit this run (unreadable, or another number of harmonics) is logged and the
/// run starts that part afresh; the section itself is kept (see [`sections_to_save`]).
fn resume_sections(pipeline: &mut Pipeline, tuner: &mut SigmaTuner, kept: &[checkpoint::Section]) {
    for section in kept {
        match section.tag {
            PHASE_SECTION => {
                let Some(configured) = pipeline.phase().map(PhaseModel::harmonics) else {
                    tracing::info!("the checkpoint holds an S-curve term; model.s_curve is off, so it is kept but not used");
                    continue;
                };
                match PhaseModel::from_bytes(&section.bytes) {
                    Some(phase) if phase.harmonics() == configured => {
                        tracing::info!(
                            "S-curve term resumed from the checkpoint (first harmonic {:.4}, {:.4} px)",
                            phase.amplitude_px(1)[0],
                            phase.amplitude_px(1)[1]
                        );
                        pipeline.set_phase(Some(phase));
                    }
                    Some(phase) => tracing::warn!(
                        "the checkpoint's S-curve term has {} harmonics, model.s_curve_harmonics is {configured}: starting a fresh term",
                        phase.harmonics()
                    ),
                    None => tracing::error!(
                        "the checkpoint's S-curve section is unreadable: starting a fresh term"
                    ),
                }
            }
            SCALES_SECTION => match ChosenScales::from_bytes(&section.bytes) {
                Some(chosen) => {
                    tracing::info!("{} (from the checkpoint)", crate::estimators::covariate_scales::describe(&chosen));
                    tuner.scales.chosen = Some(chosen);
                }
                None => tracing::error!(
                    "the checkpoint's covariate-scale section is unreadable; the model keeps the scales it was saved with"
                ),
            },
            _ => {}
        }
    }
}

/// A model that has learned nothing (seeded by the prior map, if one is configured).
fn fresh_model(settings: &Settings, tuner: &SigmaTuner) -> Result<OnlineGrnn, DaemonError> {
    let dimension = settings.model.scale.dimension();
    let mut model = OnlineGrnn::new(settings.model, tuner.initial(0, dimension))?;
    // Bounded like the tuner's jobs from its first refresh (the prior map's).
    model.set_refresh_limit(tuner.jobs.clone());
    configure_live_model(settings, &mut model)?;
    if let Some(prior) = &settings.model_file.prior_grid {
        let grid = DistortionGrid::read_csv(prior)?;
        check_prior_bound(&grid, prior, settings.model_file.prior_max_offset_px)?;
        let weight = settings.model_file.prior_weight;
        let limit = settings.detector.half_extent_px() + 1.0;
        let off = grid
            .nodes()
            .filter(|(x, y, _)| x.abs() > limit || y.abs() > limit)
            .count();
        if off > 0 {
            tracing::warn!(
                "prior map {}: {off} nodes lie off the detector and are left out",
                prior.display()
            );
        }
        for (x, y, d) in grid
            .nodes()
            .filter(|(x, y, _)| x.abs() <= limit && y.abs() <= limit)
        {
            model.learn_prior(
                &Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: d,
                },
                weight,
            );
        }
        model.refresh();
        tracing::info!(
            "seeded the model with the prior map {} ({} nodes)",
            prior.display(),
            grid.nodes().count()
        );
    }
    Ok(model)
}

/// The S-curve term (`model.s_curve`), seeded by the coefficients `calibrate --s-curve` wrote
/// beside the prior map when there are some (as much weight as the whole prior map).
fn phase_model(settings: &Settings) -> Result<Option<PhaseModel>, DaemonError> {
    let Some(harmonics) = settings.s_curve_harmonics else {
        return Ok(None);
    };
    let beside = settings.model_file.prior_grid.as_deref().map(s_curve_path);
    if let Some(path) = beside.filter(|p| p.exists()) {
        let grid = settings
            .model_file
            .prior_grid
            .as_deref()
            .map(DistortionGrid::read_csv);
        let nodes = grid.transpose()?.map_or(1, |g| g.nodes().count());
        let weight = settings.model_file.prior_weight * nodes as f64;
        let model = PhaseModel::seeded_from_csv(harmonics, &path, weight)?;
        tracing::info!(
            "S-curve term seeded from {} (first harmonic {:.4}, {:.4} px)",
            path.display(),
            model.amplitude_px(1)[0],
            model.amplitude_px(1)[1]
        );
        return Ok(Some(model));
    }
    Ok(PhaseModel::new(harmonics).ok())
}

/// Refuse a prior map with an offset (either axis, or not finite) beyond `bound_px`: taken at
/// face value it would move corrected centroids off the detector while the attitude still
/// looked fine. The error names the file and the first such node.
fn check_prior_bound(
    grid: &DistortionGrid,
    path: &std::path::Path,
    bound_px: f64,
) -> Result<(), DaemonError> {
    match grid
        .nodes()
        .find(|(_, _, d)| d.iter().any(|v| v.is_nan() || v.abs() > bound_px))
    {
        Some((x_px, y_px, [dx_px, dy_px])) => Err(DaemonError::PriorBound {
            path: path.to_path_buf(),
            x_px,
            y_px,
            dx_px,
            dy_px,
            bound_px,
        }),
        None => Ok(()),
    }
}

/// Invalid attitudes so far by reason, for the status line: `too_few_stars 3, ...`.
fn invalid_attitudes(c: &PipelineCounters) -> Vec<(&'static str, u64)> {
    use crate::measurement::attitude::Reason;
    [
        Reason::TooFewStars,
        Reason::ResidualTestFailed,
        Reason::InconsistentIdentification,
        Reason::NoSolution,
        Reason::PoorlyConditioned,
    ]
    .iter()
    .map(|r| {
        let n = c
            .attitudes_invalid
            .get(usize::from(r.code()))
            .copied()
            .unwrap_or(0);
        (r.name(), n)
    })
    .collect()
}

/// Most exposures kept waiting for their reference.
const MAX_PENDING: usize = 4096;
/// Most references kept waiting for their exposure.
const MAX_EARLY_REFERENCES: usize = 1024;

/// Whether a reference's time tag belongs to an exposure's (within 1 ms).
fn same_time(reference_us: u64, exposure_us: u64) -> bool {
    reference_us.abs_diff(exposure_us) <= 1_000
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Run the daemon until `shutdown` resolves (or a replay ends), with no signal handling: for
/// callers inside another program (the demo, benchmarks). See [`run_with_signals`].
pub async fn run(
    settings: Settings,
    catalog: Arc<Catalog>,
    shutdown: impl Future<Output = ()>,
    progress: Option<watch::Sender<Progress>>,
) -> Result<RunSummary, DaemonError> {
    run_with_signals(settings, catalog, shutdown, None, progress).await
}

impl From<&Settings> for PipelineSettings {
    /// The pipeline's part of the daemon's settings.
    fn from(settings: &Settings) -> Self {
        Self {
            detector: settings.detector,
            q_stu_body: settings.q_stu_body,
            epoch_jyear: settings.epoch_jyear,
            noise: settings.noise,
            gate: settings.gate,
            max_learn_error_px: settings.max_learn_error_px,
            refresh_every_samples: settings.model_file.refresh_every_samples,
        }
    }
}

/// How long shutdown waits for a cancelled background job to end (its loops check the flag
/// at every iteration; one still running then is left behind).
const SHUTDOWN_JOB_WAIT: Duration = Duration::from_millis(500);

/// The bound of the refresh on the way out (after it the GP part keeps its last lattice).
const FINAL_REFRESH_BUDGET: Duration = Duration::from_secs(1);

/// `model.job_budget_s` as a duration (one too long to represent: no limit).
fn job_budget(settings: &Settings) -> Duration {
    Duration::try_from_secs_f64(settings.model_file.job_budget_s).unwrap_or(Duration::MAX)
}

/// Latencies and residuals kept for one status interval at the most (a real-time link at 10 Hz
/// fills 100 per 10 s status line; a fast replay would fill megabytes).
const INTERVAL_STATS_CAP: usize = 10_000;

/// Run the daemon until `shutdown` resolves, a stop signal comes through `signals` (which also
/// freezes and unfreezes learning), or a replay ends. The model is checkpointed periodically and
/// once more on the way out.
pub async fn run_with_signals(
    settings: Settings,
    catalog: Arc<Catalog>,
    shutdown: impl Future<Output = ()>,
    mut signals: Option<signals::Events>,
    progress: Option<watch::Sender<Progress>>,
) -> Result<RunSummary, DaemonError> {
    // Held until the final checkpoint is written: no second daemon shares the path.
    let _checkpoint_lock = match &settings.checkpoint {
        Some(path) => Some(claim_checkpoint(path)?),
        None => None,
    };
    // Every refresh and background job is bounded by the job budget; shutdown cancels them.
    let jobs_cancel = Cancel::new();
    let mut tuner = SigmaTuner::new(&settings, 0.0);
    tuner.set_limit(RefreshLimit {
        cancel: jobs_cancel.clone(),
        time: job_budget(&settings),
    });
    let (mut model, kept_sections) = initial_model(&settings, &tuner)?;
    tuner.floor_px = settings.model_file.sigma_floor_steps * model.grid_step_px();
    tuner.resumed(model.samples_learned());
    model.set_gauge(settings.gauge);
    model.refresh();
    if settings.start_frozen {
        model.set_frozen(true);
    } else if model.is_frozen() {
        tracing::info!(
            "the checkpoint was saved with learning frozen: it stays frozen (SIGUSR2 unfreezes)"
        );
    }
    if let SigmaMode::Fixed(sigma) = settings.sigma {
        // A fixed sigma in the configuration wins over the one a checkpoint carries.
        if (model.sigma_px() - sigma).abs() > 1e-12 {
            tracing::info!(
                "sigma {:.2} px from the checkpoint -> {sigma:.2} px (model.sigma)",
                model.sigma_px()
            );
            model.set_sigma_px(sigma);
            model.refresh();
        }
    }
    let pipeline_settings = PipelineSettings::from(&settings);
    let source = settings.learning;
    let mut pipeline = Pipeline::new(catalog, pipeline_settings, model, source)
        .with_bootstrap(settings.bootstrap)
        .with_self_reference(settings.self_reference)
        .with_phase(phase_model(&settings)?);
    resume_sections(&mut pipeline, &mut tuner, &kept_sections);
    // Live links refresh the lattices in a background thread (the loop keeps serving the last
    // ones); a replay refreshes in step, so its output does not depend on thread timing.
    let is_replay = matches!(settings.input, InputSource::Replay { .. });
    pipeline.set_defer_refresh(!is_replay);
    let mut refresher = background_refresh::BackgroundRefresh::default();
    let refresher_since = Instant::now();
    let refresh_every = settings.model_file.refresh_every_samples;

    // Every output destination and the input file are checked before any link is opened.
    let mut udp = UdpForwarder::bind(settings.udp.clone(), settings.udp_broadcast)
        .await
        .map_err(|e| DaemonError::Io {
            what: e.what,
            source: e.source,
        })?;
    if let InputSource::Replay { file, .. } = &settings.input {
        input::check_replay_file(file)
            .map_err(io_error(format!("input.file {}", file.display())))?;
    }
    let (input_tx, mut input_rx) = mpsc::channel(1024);
    // Host commands the flight computer sends on the inline port, for a UART tracker.
    let (command_tx, command_rx) = mpsc::channel(64);
    let input_task = tokio::spawn(input::run_input(
        settings.input.clone(),
        settings.reopen_max_backoff_ms,
        input_tx,
        command_rx,
    ));
    let (ref_tx, mut ref_rx) = mpsc::channel(1024);
    let mut reference_task_handle = None;
    if let Some(addr) = settings.reference_listen {
        let socket = tokio::net::UdpSocket::bind(addr)
            .await
            .map_err(io_error(format!("learning.reference_listen {addr}")))?;
        reference_task_handle = Some(tokio::spawn(reference::reference_task(
            socket,
            settings.reference_check.allow.clone(),
            ref_tx,
        )));
    }
    let relay = Arc::new(RelayCounters::default());
    // Messages are relayed unchanged only between two UART links (ICD-UART section 5).
    let uart_input = matches!(settings.input, InputSource::Uart(_));
    let mut relays_messages = false;
    let inline = settings.inline.clone().map(|inline| match inline {
        InlineOutput::Serial { slcan, serial } => {
            relays_messages = slcan.is_none()
                && matches!(
                    settings.input,
                    InputSource::Uart(_) | InputSource::Replay { slcan: false, .. }
                );
            output::spawn_inline(
                slcan,
                serial,
                settings.reopen_max_backoff_ms,
                (uart_input && slcan.is_none()).then(|| command_tx.clone()),
                relay.clone(),
            )
        }
        InlineOutput::Can { interface } => {
            output::spawn_inline_can(interface, settings.reopen_max_backoff_ms, relay.clone())
        }
    });
    drop(command_tx);
    let mut log = match &settings.log_dir {
        Some(dir) => Some(
            CorrectedLog::create(dir)
                .map_err(io_error(format!("output.log_dir {}", dir.display())))?,
        ),
        None => None,
    };
    let metrics_snapshot: metrics::Snapshot = Default::default();
    let mut metrics_task = None;
    if let Some(addr) = settings.metrics_listen {
        let listener = metrics::bind(addr)
            .await
            .map_err(io_error(format!("status.metrics_listen {addr}")))?;
        tracing::info!("metrics on http://{addr}/metrics");
        metrics_task = Some(tokio::spawn(metrics::serve(
            listener,
            metrics_snapshot.clone(),
        )));
    }
    let mut telecommands = match &settings.telecommand {
        Some(config) => Some(telecommand::Telecommands::start(config, settings.udp.clone()).await?),
        None => None,
    };
    let mut last_time_us = 0u64;
    let mut tc_writes = telecommand::Writes::default();

    let mut summary_bad: BTreeMap<&'static str, u64> = BTreeMap::new();
    let (mut exposures_out, mut references_received, mut unmatched, mut inline_dropped) =
        (0u64, 0u64, 0u64, 0u64);
    let mut references_rejected: BTreeMap<&'static str, u64> = BTreeMap::new();
    let mut reference_check = reference::ReferenceCheck::new(
        settings.reference_check.clone(),
        source == LearningSource::External,
    );
    let (mut messages_in, mut messages_dropped) = (0u64, 0u64);
    let (mut commands_to_tracker, mut commands_dropped) = (0u64, 0u64);
    let mut replay_bytes: Option<u64> = None;
    let mut garbage_bytes = 0u64;
    let mut input_error: Option<String> = None;
    let (mut checkpoints_written, mut checkpoint_failures) = (0u64, 0u64);
    let wait = Duration::from_millis(settings.reference_wait_ms);
    let mut pending: VecDeque<(CorrectedExposure, Instant)> = VecDeque::new();
    // References that came before their exposure: counter -> (time tag, attitude, arrival).
    let mut early_refs: HashMap<u32, (u64, UnitQuaternion<f64>, Instant)> = HashMap::new();
    let mut checkpoint_job: Option<CheckpointJob> = None;
    // Samples learned in the model the running checkpoint job writes.
    let mut checkpoint_job_samples = 0u64;
    // (A period beyond ten years means never again in this run; capped so no deadline overflows.)
    let checkpoint_every = Duration::try_from_secs_f64(settings.checkpoint_every_s)
        .unwrap_or(Duration::MAX)
        .min(Duration::from_secs(10 * 365 * 86_400));
    let mut next_checkpoint = tokio::time::Instant::now() + checkpoint_every;
    let mut early_order: VecDeque<u32> = VecDeque::new();
    let mut learned_now: Vec<Sample> = Vec::new();
    let mut latencies: Vec<Duration> = Vec::new();
    let mut residuals_arcsec: Vec<f64> = Vec::new();
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut housekeeping_due = output::EverySecond::new(Instant::now());
    let mut last_status = Instant::now();
    let mut last_refresh = Instant::now();
    // When the served lattices were last installed, on the loop or by a job (the installs
    // counter moved).
    let mut installs_seen = pipeline.model().refresh_counters().installed;
    let mut installed_at = Instant::now();
    let mut exposures_at_status = 0u64;
    let mut link_up = false;
    let mut down_reported = false;
    tokio::pin!(shutdown);
    // What a telecommand may touch, borrowed afresh in each arm that executes one.
    macro_rules! tc_target {
        () => {
            telecommand::Target {
                pipeline: &mut pipeline,
                tuner: &mut tuner,
                settings: &settings,
                writes: &mut tc_writes,
                checkpoints_written: &mut checkpoints_written,
                checkpoint_failures: &mut checkpoint_failures,
                kept_sections: &kept_sections,
                last_time_us,
            }
        };
    }

    let learn = |pipeline: &mut Pipeline,
                 exposure: &CorrectedExposure,
                 q: Option<&UnitQuaternion<f64>>,
                 tuner: &mut SigmaTuner,
                 learned_now: &mut Vec<Sample>,
                 refresher: &mut background_refresh::BackgroundRefresh| {
        learned_now.clear();
        match q {
            Some(q) => pipeline.learn(exposure, q, learned_now),
            None => pipeline.learn_autonomous(exposure, learned_now),
        };
        tuner.observe(learned_now);
        tuner.apply(pipeline.model_mut());
        if !is_replay {
            refresher.step(pipeline.model_mut(), refresh_every, Instant::now());
        }
    };

    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            Some(event) = input_rx.recv() => match event {
                InputEvent::Exposure { exposure, received } => {
                    let corrected = pipeline.correct(&exposure);
                    last_time_us = corrected.time_us;
                    let state = LearningState {
                        samples_learned: pipeline.model().samples_learned(),
                        frozen: pipeline.model().is_frozen(),
                        source,
                    };
                    let attitude = attitude_v2_packet(&corrected, &state);
                    // Out means delivered: to a UDP destination, or queued for the inline port.
                    let mut delivered = false;
                    let mut encodable = true;
                    if settings.attitude_packets.v2 {
                        match udp.send(&Packet::AttitudeV2(attitude)).await {
                            Some(reached) => delivered |= reached > 0,
                            None => encodable = false,
                        }
                    }
                    if settings.attitude_packets.v1 && encodable {
                        match udp.send(&Packet::Attitude(attitude_packet(&attitude))).await {
                            Some(reached) => delivered |= reached > 0,
                            None => encodable = false,
                        }
                    }
                    if encodable {
                        udp.send(&Packet::Centroids(centroids_packet(&corrected))).await;
                    }
                    if let Some(tx) = &inline {
                        if tx.try_send(InlineItem::Exposure(corrected_exposure_message(&corrected))).is_ok() {
                            delivered = true;
                        } else {
                            inline_dropped += 1;
                        }
                    }
                    latencies.push(received.elapsed());
                    if let Some(a) = corrected.attitude.as_ref().filter(|_| corrected.is_valid()) {
                        residuals_arcsec.push(a.residual_rms_rad.to_degrees() * 3600.0);
                    }
                    if let Some(l) = &mut log {
                        if let Err(e) = l.write(&corrected, &attitude, source) {
                            tracing::error!("corrected log: write failed: {e}; logging stops");
                            log = None;
                        }
                    }
                    exposures_out += u64::from(delivered);
                    match source {
                        LearningSource::External => {
                            match early_refs.remove(&corrected.counter) {
                                Some((time_us, q, _)) if same_time(time_us, corrected.time_us) => {
                                    if reference_check.admit(&pipeline, &corrected, &q, &mut references_rejected) {
                                        learn(&mut pipeline, &corrected, Some(&q), &mut tuner, &mut learned_now, &mut refresher);
                                    }
                                }
                                Some(_) => *references_rejected.entry("time_mismatch").or_default() += 1,
                                None => {
                                    pending.push_back((corrected, Instant::now() + wait));
                                    // Bounded: a reference feed that stopped must not grow memory.
                                    while pending.len() > MAX_PENDING {
                                        pending.pop_front();
                                        unmatched += 1;
                                    }
                                }
                            }
                        }
                        LearningSource::SelfSolution | LearningSource::Bootstrap => learn(&mut pipeline, &corrected, None, &mut tuner, &mut learned_now, &mut refresher),
                        LearningSource::Off => {}
                    }
                    if let Some(p) = &progress {
                        let _ = p.send(Progress { exposures_out, samples_learned: pipeline.model().samples_learned() });
                    }
                }
                InputEvent::Message(body) => {
                    messages_in += 1;
                    let relayed = relays_messages
                        && inline.as_ref().is_some_and(|tx| tx.try_send(InlineItem::Message(body)).is_ok());
                    if !relayed {
                        messages_dropped += 1;
                    }
                }
                InputEvent::CommandRelayed(written) => {
                    if written { commands_to_tracker += 1 } else { commands_dropped += 1 }
                }
                InputEvent::ReplayRead(bytes) => replay_bytes = Some(bytes),
                InputEvent::Garbage(bytes) => {
                    if garbage_bytes == 0 {
                        tracing::warn!("input: more bytes than any frame with no frame in them: counting them as garbage");
                    }
                    garbage_bytes += bytes;
                }
                InputEvent::Bad(reason) => {
                    *summary_bad.entry(reason.as_str()).or_default() += 1;
                    tracing::debug!("bad frame: {}", reason.as_str());
                }
                InputEvent::Link { up, detail } => {
                    // One warning per outage (the first failed open included); retries are debug.
                    if up {
                        tracing::info!("link up: {detail}");
                        down_reported = false;
                    } else if !down_reported || is_replay {
                        tracing::warn!("link down: {detail}");
                        down_reported = true;
                    } else {
                        tracing::debug!("link still down: {detail}");
                    }
                    link_up = up;
                }
                InputEvent::Ended { error } => {
                    if let Some(e) = &error {
                        tracing::error!("input failed: {e}");
                    }
                    input_error = error;
                    break;
                }
            },
            Some(reference) = ref_rx.recv() => {
                let (counter, time_us, q) = match reference {
                    Ok(r) => r,
                    Err(reason) => {
                        *references_rejected.entry(reason).or_default() += 1;
                        continue;
                    }
                };
                references_received += 1;
                if let Some(index) = pending.iter().position(|(e, _)| e.counter == counter) {
                    if let Some((exposure, _)) = pending.remove(index) {
                        // Counter and time tag must both agree (a tracker reboot reuses counters).
                        if !same_time(time_us, exposure.time_us) {
                            *references_rejected.entry("time_mismatch").or_default() += 1;
                        } else if reference_check.admit(&pipeline, &exposure, &q, &mut references_rejected) {
                            learn(&mut pipeline, &exposure, Some(&q), &mut tuner, &mut learned_now, &mut refresher);
                        }
                    }
                } else {
                    // The reference came first: keep it (bounded, aged) until its exposure arrives.
                    if early_refs.insert(counter, (time_us, q, Instant::now())).is_none() {
                        early_order.push_back(counter);
                    }
                    while early_order.len() > MAX_EARLY_REFERENCES {
                        if let Some(old) = early_order.pop_front() {
                            if early_refs.remove(&old).is_some() {
                                *references_rejected.entry("expired").or_default() += 1;
                            }
                        }
                    }
                }
            }
            _ = tick.tick() => {
                let now = Instant::now();
                while pending.front().is_some_and(|(_, deadline)| *deadline <= now) {
                    pending.pop_front();
                    unmatched += 1;
                }
                let max_age = wait * 2 + Duration::from_secs(1);
                let before = early_refs.len();
                early_refs.retain(|_, (_, _, arrived)| now.duration_since(*arrived) <= max_age);
                if early_refs.len() < before {
                    // A reference whose exposure never came (or came and was given up on).
                    *references_rejected.entry("expired").or_default() += (before - early_refs.len()) as u64;
                }
                early_order.retain(|c| early_refs.contains_key(c));
                tuner.apply(pipeline.model_mut());
                if !is_replay {
                    refresher.step(pipeline.model_mut(), refresh_every, now);
                }
                // Samples that have waited a second since the last refresh are folded in on a
                // quiet link too (the clock restarts at each refresh installed, so on a steady
                // link this asks for at most one job a second, not one every tick).
                let since = refresher.installed_at().map_or(last_refresh, |at| at.max(last_refresh));
                if pipeline.model().pending_samples() > 0 && now.duration_since(since) >= Duration::from_secs(1) {
                    if is_replay {
                        pipeline.model_mut().refresh();
                    } else {
                        refresher.start(pipeline.model_mut(), now);
                    }
                }
                if pipeline.model().pending_samples() == 0 {
                    last_refresh = now;
                }
                let installs = pipeline.model().refresh_counters().installed;
                if installs != installs_seen {
                    installs_seen = installs;
                    installed_at = refresher.installed_at().filter(|_| !is_replay).unwrap_or(now);
                }
                if settings.status_every_s <= 0.0 || latencies.len() > INTERVAL_STATS_CAP {
                    // Nobody reads the interval statistics, or a fast replay fills them between two
                    // status lines: keep them small so memory stays flat in every mode.
                    latencies.clear();
                    residuals_arcsec.clear();
                }
                let status_due = settings.status_every_s > 0.0
                    && now.duration_since(last_status).as_secs_f64() >= settings.status_every_s;
                let housekeeping = housekeeping_due.due(now);
                if metrics_task.is_some() || status_due || housekeeping {
                    let c = pipeline.counters();
                    let interval = now.duration_since(last_status).as_secs_f64();
                    latencies.sort_unstable();
                    let rms = (!residuals_arcsec.is_empty()).then(|| {
                        (residuals_arcsec.iter().map(|r| r * r).sum::<f64>() / residuals_arcsec.len() as f64).sqrt()
                    });
                    let refreshes = pipeline.model().refresh_counters();
                    let load = |counter: &std::sync::atomic::AtomicU64| counter.load(std::sync::atomic::Ordering::Relaxed);
                    let view = metrics::Metrics {
                        link_up,
                        exposures_in: c.exposures,
                        exposures_out,
                        exposures_out_per_s: (exposures_out - exposures_at_status) as f64 / interval.max(1e-9),
                        encode_failures: udp.encode_failures,
                        udp_send_errors: udp.send_errors,
                        inline_dropped: inline_dropped + load(&relay.lost),
                        bad_frames: summary_bad.iter().map(|(k, v)| (*k, *v)).collect(),
                        garbage_bytes,
                        stars_dropped: vec![
                            ("unknown_id", c.stars_unknown_id),
                            ("non_finite", c.stars_non_finite),
                            ("off_detector", c.stars_off_detector),
                            ("gated", c.stars_gated_out),
                        ],
                        samples_learned: pipeline.model().samples_learned(),
                        samples_rejected: vec![
                            ("learning_gate", c.samples_outlier),
                            ("frozen", c.samples_frozen_out),
                        ],
                        frozen: pipeline.model().is_frozen(),
                        sigma_px: pipeline.model().lattice_sigma_px(),
                        estimator: pipeline.model().lattice_estimator().name(),
                        gp_failures: refreshes.gp_failures,
                        lattice_installs: refreshes.installed,
                        lattice_age_s: Some(now.duration_since(installed_at).as_secs_f64()),
                        jobs_cancelled: vec![
                            ("refresh", refreshes.gp_stopped),
                            ("search", tuner.cancelled_searches),
                            ("scales", tuner.scales.cancelled),
                        ],
                        jobs_abandoned: refresher.abandoned,
                        refresh_jobs: refresher.jobs,
                        refresh_busy_s: refresher.busy.as_secs_f64(),
                        refresh_throttled: refresher.throttled,
                        references: references_received,
                        references_rejected: references_rejected.iter().map(|(k, v)| (*k, *v)).collect(),
                        unmatched,
                        relay: metrics::Relay {
                            messages_in,
                            messages_dropped,
                            to_fc_written: load(&relay.to_fc_written),
                            commands_from_fc: load(&relay.from_fc_commands),
                            commands_to_tracker,
                            commands_dropped: commands_dropped + load(&relay.from_fc_dropped),
                            from_fc_rejected: load(&relay.from_fc_rejected),
                            adapter_errors: load(&relay.adapter_errors),
                        },
                        replay_bytes,
                        checkpoints: checkpoints_written,
                        checkpoint_failures,
                        attitudes_invalid: invalid_attitudes(pipeline.counters()),
                        telecommands: telecommands.as_ref().map(|t| t.metrics()).unwrap_or_default(),
                        telecommand_status: telecommands.as_ref().map(|t| t.status()).unwrap_or_default(),
                        non_finite_estimates: vec![("corrections", c.corrections_non_finite), ("attitudes", c.attitudes_non_finite)],
                        reference_status: reference_check.status(),
                        reference_metrics: reference_check.metrics(),
                        residual_rms_arcsec: rms,
                        latency_p50_us: percentile(&latencies, 0.5).as_micros() as u64,
                        latency_p99_us: percentile(&latencies, 0.99).as_micros() as u64,
                    };
                    if metrics_task.is_some() {
                        if let Ok(mut guard) = metrics_snapshot.lock() {
                            *guard = metrics::render(&view);
                        }
                    }
                    if status_due {
                        tracing::info!("status: {}", metrics::status_line(&view));
                    }
                    if housekeeping {
                        let packet = output::housekeeping_packet(&view, &reference_check, source, last_time_us);
                        udp.send(&Packet::Housekeeping(packet)).await;
                    }
                }
                if status_due {
                    last_status = now;
                    if source == LearningSource::Bootstrap {
                        let b = pipeline.bootstrap_counters();
                        tracing::info!(
                            "bootstrap: {} references ({} N0 stars), {} exposures with no N0 star, {} without a prior (not learned from)",
                            b.references, b.n0_stars, b.no_n0_star, b.no_prior
                        );
                    }
                    if let Some(phase) = pipeline.phase() {
                        let (c, a) = (phase.counters(), phase.amplitude_px(1));
                        tracing::info!(
                            "s-curve: {} (first harmonic {:.4}, {:.4} px), {} samples learned, {} rejected (non-finite), {} failed fits",
                            if phase.is_fitted() { "applied" } else { "not yet fitted" },
                            a[0], a[1], c.learned, c.rejected, c.fit_failures
                        );
                    }
                    exposures_at_status = exposures_out;
                    latencies.clear();
                    residuals_arcsec.clear();
                    if let Some(l) = &mut log {
                        let _ = l.flush();
                    }
                }
            }
            Some(received) = telecommand::Telecommands::recv(&mut telecommands) => {
                if let Some(tc) = &mut telecommands {
                    tc.handle(received, tc_target!()).await;
                }
            }
            // The writes telecommands ask for: started and collected here, never awaited.
            event = tc_writes.next(), if checkpoint_job.is_none() => {
                if let Some(tc) = &mut telecommands {
                    tc.on_write(event, &mut tc_target!()).await;
                }
            }
            // Checkpoints are written off the event loop; the loop only starts them (from a
            // snapshot: a copy of the node statistics) and collects the outcome.
            _ = tokio::time::sleep_until(next_checkpoint), if checkpoint_job.is_none() && !tc_writes.busy() && settings.checkpoint.is_some() => {
                if let Some(path) = &settings.checkpoint {
                    next_checkpoint = tokio::time::Instant::now() + checkpoint_every;
                    let path = path.clone();
                    let sections = sections_to_save(&pipeline, &tuner, &kept_sections);
                    let snapshot = checkpoint::Snapshot::of(pipeline.model(), sections);
                    checkpoint_job_samples = snapshot.samples_learned();
                    checkpoint_job = Some(tokio::task::spawn_blocking(move || checkpoint::save_snapshot(&path, &snapshot)));
                }
            }
            outcome = checkpoint_done(&mut checkpoint_job) => {
                checkpoint_job = None;
                match outcome {
                    Ok(()) => {
                        checkpoints_written += 1;
                        tracing::debug!("checkpoint {checkpoints_written} written ({checkpoint_job_samples} samples learned)");
                    }
                    Err(e) => {
                        checkpoint_failures += 1;
                        tracing::error!("checkpoint failed ({checkpoint_failures} so far): {e}");
                    }
                }
            }
            signal = next_signal(&mut signals) => match signal {
                signals::Signal::Stop(name) => {
                    tracing::info!("{name}: stopping (final checkpoint)");
                    break;
                }
                signals::Signal::Freeze => {
                    tc_writes.set_frozen(pipeline.model_mut(), true);
                    tracing::info!("learning frozen (SIGUSR1)");
                }
                signals::Signal::Unfreeze => {
                    tc_writes.set_frozen(pipeline.model_mut(), false);
                    tracing::info!("learning unfrozen (SIGUSR2)");
                }
            },
        }
    }
    // Stop every background job and refresh now: their loops check the flag.
    jobs_cancel.cancel();
    input_task.abort();
    if checkpoint_job.is_some() {
        // Let an in-flight checkpoint finish before the final one replaces it.
        match checkpoint_done(&mut checkpoint_job).await {
            Ok(()) => checkpoints_written += 1,
            Err(e) => {
                checkpoint_failures += 1;
                tracing::error!("checkpoint failed: {e}");
            }
        }
    }
    if let Some(tc) = &mut telecommands {
        tc.finish_writes(&mut tc_target!()).await;
    }
    if let Some(h) = metrics_task {
        h.abort();
    }
    if let Some(h) = reference_task_handle {
        h.abort();
    }
    if let Some(l) = &mut log {
        if let Err(e) = l.flush() {
            tracing::error!("corrected log: flush failed: {e}");
        }
    }
    // A job still running has been cancelled and is waited for a bounded time; the final
    // refresh then folds in every sample learned within its own bound (the checkpoint holds
    // the statistics, not the lattices, so nothing learned depends on it).
    refresher.finish(pipeline.model_mut(), SHUTDOWN_JOB_WAIT);
    if !is_replay {
        tracing::info!("{}", refresher.summary(refresher_since.elapsed()));
    }
    pipeline.model_mut().set_refresh_limit(RefreshLimit {
        cancel: Cancel::new(),
        time: FINAL_REFRESH_BUDGET,
    });
    pipeline.model_mut().refresh();
    let c = pipeline.model().refresh_counters();
    if c.discarded + c.gp_failures + c.gp_stopped + refresher.failures + refresher.abandoned > 0 {
        tracing::info!(
            "refreshes: {} installed, {} discarded as stale, {} lattice GP solves failed, {} stopped by their budget or cancelled, {} background jobs failed, {} left behind at shutdown",
            c.installed,
            c.discarded,
            c.gp_failures,
            c.gp_stopped,
            refresher.failures,
            refresher.abandoned
        );
    }
    let mut final_checkpoint_error = None;
    if let Some(path) = &settings.checkpoint {
        let sections = sections_to_save(&pipeline, &tuner, &kept_sections);
        match checkpoint::save_with(path, pipeline.model(), &sections) {
            Ok(()) => {
                checkpoints_written += 1;
                tracing::info!(
                    "checkpoint written to {} ({} samples learned)",
                    path.display(),
                    pipeline.model().samples_learned()
                );
            }
            Err(e) => {
                checkpoint_failures += 1;
                tracing::error!("final checkpoint failed: {e}");
                final_checkpoint_error = Some(e.to_string());
            }
        }
    }
    Ok(RunSummary {
        pipeline: *pipeline.counters(),
        exposures_out,
        bad_frames: summary_bad,
        references_received,
        references_rejected,
        unmatched_exposures: unmatched,
        inline_dropped: inline_dropped + relay.lost.load(std::sync::atomic::Ordering::Relaxed),
        udp_send_errors: udp.send_errors,
        encode_failures: udp.encode_failures,
        messages_in,
        commands_to_tracker,
        commands_dropped: commands_dropped
            + relay
                .from_fc_dropped
                .load(std::sync::atomic::Ordering::Relaxed),
        input_error,
        checkpoints_written,
        checkpoint_failures,
        final_checkpoint_error,
        model: pipeline.model().clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` samples of `field` (px) uniform over the detector with Gaussian noise of `noise_px`
    /// per axis.
    fn field_samples(
        field: &dyn crate::measurement::distortion::DistortionField,
        n: usize,
        noise_px: f64,
        seed: u64,
    ) -> Vec<Sample> {
        let mut rng = SimRng::new(seed);
        let p = Covariates::default();
        (0..n)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                let d = field.offset_px(x, y, &p);
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: p,
                    error_px: [
                        d[0] + noise_px * rng.normal(),
                        d[1] + noise_px * rng.normal(),
                    ],
                }
            })
            .collect()
    }

    #[test]
    fn a_prior_map_turns_the_empirical_bayes_shrinkage_on_unless_switched_off() {
        // `model.shrink_auto` (default on) acts with `model.prior_grid`, not without one.
        let dir = std::env::temp_dir().join(format!("stu-hil-shrink-auto-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let grid = dir.join("prior.csv");
        let nodes = vec![[0.01, -0.02]; 9];
        std::fs::write(
            &grid,
            DistortionGrid::new(-256.0, -256.0, 256.0, 3, 3, nodes).to_csv(),
        )
        .unwrap();
        let field = crate::measurement::distortion::ShapeField::new(
            crate::measurement::distortion::Shape::Paper,
            &crate::measurement::detector::Detector::default(),
            0.1,
        );
        let samples = field_samples(&field, 20_000, 0.05, 2);
        let n0 = |model_lines: &str| {
            let text = format!("[input]\ndevice = \"x\"\n[model]\n{model_lines}");
            let settings = crate::config::ConfigFile::parse(std::path::Path::new("c.toml"), &text)
                .unwrap()
                .validate()
                .unwrap();
            let mut model = OnlineGrnn::new(settings.model, 10.0).unwrap();
            configure_live_model(&settings, &mut model).unwrap();
            samples.iter().for_each(|s| {
                model.learn(s);
            });
            model.refresh();
            model.shrink_auto_n0()
        };
        let prior = format!("prior_grid = \"{}\"\n", grid.display());
        assert!(n0(&prior) > 0.0);
        assert_eq!(n0(&format!("{prior}shrink_auto = false\n")), 0.0);
        assert_eq!(n0(""), 0.0);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A resumed model keeps the sigma it was tuned to until `model.cv_every_samples` new
    /// samples are in the reservoir: no search on the first few hundred.
    #[test]
    fn a_resumed_model_is_not_retuned_on_a_few_hundred_samples() {
        let text = "[input]\ndevice = \"x\"\n";
        let settings = crate::config::ConfigFile::parse(std::path::Path::new("c.toml"), text)
            .unwrap()
            .validate()
            .unwrap();
        let field = crate::measurement::distortion::ShapeField::new(
            crate::measurement::distortion::Shape::Paper,
            &crate::measurement::detector::Detector::default(),
            0.1,
        );
        let samples = field_samples(&field, 4_000, 0.05, 7);
        let mut model = OnlineGrnn::new(settings.model, 14.0).unwrap();
        for s in &samples {
            model.learn(s);
        }
        let mut tuner = SigmaTuner::new(&settings, 0.0);
        tuner.resumed(model.samples_learned());
        for chunk in samples.chunks(40).take(6) {
            tuner.observe(chunk);
        }
        assert!(tuner.reservoir.len() >= 200);
        tuner.update(&model);
        assert!(
            tuner.search.is_none(),
            "a search on {} samples",
            tuner.reservoir.len()
        );
        // A fresh model searches as soon as 200 samples are in.
        let mut fresh = SigmaTuner::new(&settings, 0.0);
        for chunk in samples.chunks(40).take(6) {
            fresh.observe(chunk);
        }
        fresh.update(&model);
        assert!(fresh.search.is_some());
    }

    #[test]
    fn a_prior_beyond_the_bound_is_refused_naming_file_and_node() {
        let mut values = vec![[0.1, -0.2]; 9];
        let grid = DistortionGrid::new(-256.0, -256.0, 256.0, 3, 3, values.clone());
        let path = std::path::Path::new("ground-cal.csv");
        assert!(check_prior_bound(&grid, path, 5.0).is_ok());
        values[5] = [0.0, -500.0];
        let grid = DistortionGrid::new(-256.0, -256.0, 256.0, 3, 3, values);
        let err = check_prior_bound(&grid, path, 5.0).unwrap_err().to_string();
        assert!(err.contains("ground-cal.csv"), "{err}");
        // Node 5 row-major in a 3 x 3 grid: ix 2, iy 1 -> (256, 0).
        assert!(
            err.contains("node (256, 0) px") && err.contains("-500"),
            "{err}"
        );
        assert!(check_prior_bound(&grid, path, 600.0).is_ok());
    }

    /// `model.gp_length_px`, `model.gp_signal_var_px2` and `model.gp_noise_var_px2` reach the
    /// live model, fresh or resumed: its GP solves with them from the first refresh, before the
    /// 1 000 samples its own fit would wait for, and it never refits.
    #[test]
    fn configured_lattice_gp_hyperparameters_serve_from_the_first_refresh() {
        let dir = std::env::temp_dir().join(format!("stu-hil-gp-keys-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ckpt = dir.join("model.ckpt");
        let keys = "gp_length_px = 120.0\ngp_signal_var_px2 = [3e-3, 4e-3]\ngp_noise_var_px2 = [4e-4, 5e-4]\n";
        let settings = |with_keys: bool| {
            let text = format!(
                "[checkpoint]\npath = {:?}\n[input]\ndevice = \"x\"\n[model]\nestimator = \"lattice-gp\"\n{}",
                ckpt.display().to_string(),
                if with_keys { keys } else { "" }
            );
            crate::config::ConfigFile::parse(std::path::Path::new("c.toml"), &text)
                .unwrap()
                .validate()
                .unwrap()
        };
        let detector = crate::measurement::detector::Detector::default();
        let field = crate::measurement::distortion::ShapeField::new(
            crate::measurement::distortion::Shape::Radial,
            &detector,
            0.1,
        );
        let samples = field_samples(&field, 300, 0.02, 3);
        let served = |settings: &Settings, learn: bool| {
            let tuner = SigmaTuner::new(settings, 0.0);
            let (mut model, _) = initial_model(settings, &tuner).unwrap();
            if learn {
                for s in &samples {
                    model.learn(s);
                }
            }
            model.refresh();
            (model.lattice_estimator(), model.refresh_counters(), model)
        };
        let given = settings(true);
        let want = given.model_file.gp_hyper().unwrap();
        let (estimator, counters, model) = served(&given, true);
        assert_eq!(estimator, LiveEstimator::LatticeGp);
        assert_eq!(counters.gp_hyper, Some(want));
        assert_eq!(counters.gp_refits, 0);
        checkpoint::save_with(&ckpt, &model, &[]).unwrap();
        // Resumed from that checkpoint: the keys apply again (hyperparameters are settings).
        let (estimator, counters, _) = served(&given, false);
        assert_eq!(estimator, LiveEstimator::LatticeGp);
        assert_eq!(counters.gp_hyper, Some(want));
        std::fs::remove_file(&ckpt).unwrap();
        // Without the keys the same 300 samples are too few for the model's own fit.
        let (estimator, counters, _) = served(&settings(false), true);
        assert_eq!(estimator, LiveEstimator::Grnn);
        assert_eq!(counters.gp_hyper, None);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
