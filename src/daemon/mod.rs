//! The live daemon behind `stu-hil run`: input adapter -> decoder -> pipeline -> forwarders,
//! with learning from a reference attitude, sigma selection, checkpoints and status.
//!
//! - [`input`]: serial (UART or slcan), SocketCAN and replay adapters, reopened with backoff.
//! - [`output`]: CCSDS over UDP, inline re-emission, corrected CSV log.
//! - `telecommand`: CCSDS telecommands from the ground and their acknowledgements.
//! - `sigma_tuner`: sigma and, with `model.estimator = auto`, the served estimator, chosen live.
//! - `model`: the live model at start (fresh, prior, resumed) and the daemon's checkpoint sections.
//! - [`error`]: why the daemon could not start.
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
pub mod error;
pub mod input;
pub mod metrics;
mod model;
pub mod output;
pub(crate) mod ranking;
mod reference;
mod sigma_tuner;
pub mod signals;
mod telecommand;

use crate::config::settings::InlineOutput;

use crate::config::settings::InputSource;

use crate::config::settings::Settings;

use crate::config::settings::SigmaMode;
use crate::daemon::error::{io_error, DaemonError};
use crate::daemon::model::{initial_model, phase_model, resume_sections, sections_to_save};
use crate::daemon::sigma_tuner::SigmaTuner;
use crate::estimators::checkpoint::{self, CheckpointError};
use crate::estimators::grnn::online::refresh_status::RefreshLimit;
use crate::estimators::grnn::online::OnlineGrnn;
use crate::estimators::interface::Sample;
use crate::measurement::catalog::Catalog;
use crate::pipeline::corrected_exposure::CorrectedExposure;
use crate::pipeline::LearningSource;
use crate::pipeline::Pipeline;
use crate::pipeline::PipelineCounters;
use crate::pipeline::PipelineSettings;
use crate::support::budget::Cancel;
use input::InputEvent;
use nalgebra::UnitQuaternion;
use output::{
    attitude_packet, attitude_v2_packet, centroids_packet, corrected_exposure_message,
    CorrectedLog, InlineItem, LearningState, RelayCounters, UdpForwarder,
};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};
use stu_protocols::ccsds::Packet;
use tokio::sync::{mpsc, watch};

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
    use crate::daemon::model::{check_prior_bound, configure_live_model};
    use crate::estimators::grnn::online::LiveEstimator;
    use crate::measurement::covariates::Covariates;
    use crate::measurement::distortion::DistortionGrid;
    use crate::support::rng::SimRng;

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
