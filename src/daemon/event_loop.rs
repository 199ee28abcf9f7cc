//! The event loop of a running daemon: [`EventLoop`] owns everything a run changes, grouped by
//! what it serves (the live model and its upkeep, the event sources, the outputs, the input
//! counters, reference matching, status), and [`EventLoop::run`] hands each event to one method.
//!
//! An exposure is corrected and forwarded at once, then learned from: with its reference when
//! that came first, else after it waits (bounded by `learning.reference_wait_ms`) for the
//! reference. A tick every 100 ms gives up on what waited too long, keeps the lattices fresh
//! and renders the metrics, the status line and the housekeeping packet when they are due.
//! Checkpoints and the writes telecommands ask for run off the loop, which only starts them and
//! collects their outcome. [`EventLoop::finish`] is the way out: background jobs cancelled, the
//! writes in flight waited for, a last bounded refresh, the final checkpoint.
//!
//! - `live_model`: the model's part (learning, refreshes, checkpoints).
//! - `matching`: exposures and their reference attitudes paired for external learning.
//! - this module: the loop, its event sources, outputs, counters and status.

mod live_model;
mod matching;

use super::error::{io_error, DaemonError};
use super::input::{self, InputEvent};
use super::metrics;
use super::output::{
    self, attitude_packet, attitude_v2_packet, centroids_packet, corrected_exposure_message,
    CorrectedLog, EverySecond, InlineItem, LearningState, RelayCounters, UdpForwarder,
};
use super::reference;
use super::signals;
use super::summary::{Progress, RunSummary};
use super::telecommand::{Received, Telecommands, WriteEvent};
use crate::config::settings::{AttitudePackets, InlineOutput, InputSource, Settings};
use crate::measurement::catalog::Catalog;
use crate::pipeline::corrected_exposure::CorrectedExposure;
use crate::pipeline::{LearningSource, PipelineCounters};
use crate::support::budget::Cancel;
use live_model::{checkpoint_done, LiveModel};
use matching::{ReferenceOutcome, References};
use std::collections::BTreeMap;
use std::future::Future;
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use stu_protocols::ccsds::{AttitudeV2Packet, Packet};
use stu_protocols::Exposure;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;

/// Latencies and residuals kept for one status interval at the most (a real-time link at 10 Hz
/// fills 100 per 10 s status line; a fast replay would fill megabytes).
const INTERVAL_STATS_CAP: usize = 10_000;

/// The `p` quantile (0 to 1) of sorted durations, zero for none.
fn percentile(sorted: &[Duration], p: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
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

/// A relay counter's value.
fn load(counter: &AtomicU64) -> u64 {
    counter.load(Ordering::Relaxed)
}

/// The next signal, or never without a signal stream.
async fn next_signal(events: &mut Option<signals::Events>) -> signals::Signal {
    match events {
        Some(events) => events.recv().await,
        None => std::future::pending().await,
    }
}

/// The next reference datagram's outcome, or never without a reference socket.
async fn next_reference(
    rx: &mut Option<mpsc::Receiver<ReferenceOutcome>>,
) -> Option<ReferenceOutcome> {
    match rx {
        Some(rx) => rx.recv().await,
        None => std::future::pending().await,
    }
}

/// The daemon between start and stop: every event source and the state the events change.
pub(super) struct EventLoop {
    settings: Settings,
    model: LiveModel,
    links: Links,
    outputs: Outputs,
    counters: Counters,
    references: References,
    status: Status,
    /// The telecommand receiver (`None` unless `telecommand.listen` is configured).
    telecommands: Option<Telecommands>,
    /// Raised at shutdown: every refresh and background job stops at its next check.
    jobs_cancel: Cancel,
}

/// Where the loop's events come from, and the tasks that feed them.
struct Links {
    input: mpsc::Receiver<InputEvent>,
    input_task: JoinHandle<()>,
    /// The reference datagrams and their task (`None` unless `learning.reference_listen` is
    /// configured).
    references: Option<mpsc::Receiver<ReferenceOutcome>>,
    reference_task: Option<JoinHandle<()>>,
    signals: Option<signals::Events>,
    /// Every 100 ms; ticks missed while the loop was busy are skipped.
    tick: tokio::time::Interval,
}

/// Where corrected exposures go: UDP destinations, the inline port, the corrected log, the
/// progress watch.
struct Outputs {
    udp: UdpForwarder,
    inline: Option<mpsc::Sender<InlineItem>>,
    /// Whether tracker messages are relayed on the inline port (only between two UART links,
    /// ICD-UART section 5).
    relays_messages: bool,
    relay: Arc<RelayCounters>,
    /// Exposures and messages the inline port's queue could not take.
    inline_dropped: u64,
    log: Option<CorrectedLog>,
    progress: Option<watch::Sender<Progress>>,
}

/// What came in over the input link and what became of it, for the status line, the metrics
/// and the summary.
#[derive(Default)]
struct Counters {
    /// Exposures delivered to at least one output.
    exposures_out: u64,
    bad_frames: BTreeMap<&'static str, u64>,
    garbage_bytes: u64,
    replay_bytes: Option<u64>,
    /// Non-exposure messages from the tracker, and those not relayed.
    messages_in: u64,
    messages_dropped: u64,
    /// Host commands written to the tracker and dropped.
    commands_to_tracker: u64,
    commands_dropped: u64,
    /// Why the input stopped, when it failed.
    input_error: Option<String>,
}

/// The status line, the metrics endpoint and the housekeeping packet, and the statistics of
/// the status interval behind them.
struct Status {
    latencies: Vec<Duration>,
    residuals_arcsec: Vec<f64>,
    /// When the last status line was written (the run's start before the first), and the
    /// exposures out then.
    last: Instant,
    exposures_at_last: u64,
    housekeeping_due: EverySecond,
    link_up: bool,
    /// Whether the current outage has been warned about.
    down_reported: bool,
    metrics_snapshot: metrics::Snapshot,
    /// The metrics server (`None` unless `status.metrics_listen` is configured).
    metrics_task: Option<JoinHandle<()>>,
}

impl EventLoop {
    /// Load the model and open every link, in this order (the first failure is the error): the
    /// model (from its checkpoint, if any), the UDP destinations, the replay file, the input,
    /// the reference socket, the inline port, the corrected log, the metrics endpoint, the
    /// telecommand port.
    pub(super) async fn start(
        settings: Settings,
        catalog: Arc<Catalog>,
        signals: Option<signals::Events>,
        progress: Option<watch::Sender<Progress>>,
    ) -> Result<Self, DaemonError> {
        let jobs_cancel = Cancel::new();
        let model = LiveModel::start(&settings, catalog, &jobs_cancel)?;
        // Every output destination and the input file are checked before any link is opened.
        let udp = UdpForwarder::bind(settings.udp.clone(), settings.udp_broadcast)
            .await
            .map_err(|e| DaemonError::Io {
                what: e.what,
                source: e.source,
            })?;
        if let InputSource::Replay { file, .. } = &settings.input {
            input::check_replay_file(file)
                .map_err(io_error(format!("input.file {}", file.display())))?;
        }
        // Host commands the flight computer sends on the inline port, for a UART tracker.
        let (command_tx, command_rx) = mpsc::channel(64);
        let links = Links::open(&settings, command_rx, signals).await?;
        let outputs = Outputs::open(&settings, udp, command_tx, progress)?;
        let status = Status::start(&settings).await?;
        let telecommands = match &settings.telecommand {
            Some(config) => Some(Telecommands::start(config, settings.udp.clone()).await?),
            None => None,
        };
        let references = References::new(&settings);
        Ok(Self {
            settings,
            model,
            links,
            outputs,
            counters: Counters::default(),
            references,
            status,
            telecommands,
            jobs_cancel,
        })
    }

    /// Serve events until `shutdown` resolves, a stop signal comes, or the input ends.
    pub(super) async fn run(&mut self, shutdown: impl Future<Output = ()>) {
        tokio::pin!(shutdown);
        loop {
            let flow = tokio::select! {
                _ = &mut shutdown => ControlFlow::Break(()),
                Some(event) = self.links.input.recv() => self.on_input(event).await,
                Some(reference) = next_reference(&mut self.links.references) => {
                    self.on_reference(reference);
                    ControlFlow::Continue(())
                }
                _ = self.links.tick.tick() => {
                    self.on_tick().await;
                    ControlFlow::Continue(())
                }
                Some(received) = Telecommands::recv(&mut self.telecommands) => {
                    self.on_telecommand(received).await;
                    ControlFlow::Continue(())
                }
                // The writes telecommands ask for: started and collected here, never awaited.
                event = self.model.writes.next(), if self.model.checkpoints.job.is_none() => {
                    self.on_write(event).await;
                    ControlFlow::Continue(())
                }
                _ = tokio::time::sleep_until(self.model.checkpoints.next),
                    if self.model.checkpoints.job.is_none()
                        && !self.model.writes.busy()
                        && self.settings.checkpoint.is_some() =>
                {
                    if let Some(path) = &self.settings.checkpoint {
                        self.model.start_checkpoint(path);
                    }
                    ControlFlow::Continue(())
                }
                outcome = checkpoint_done(&mut self.model.checkpoints.job) => {
                    self.model.checkpoints.finished(outcome);
                    ControlFlow::Continue(())
                }
                signal = next_signal(&mut self.links.signals) => self.on_signal(signal),
            };
            if flow.is_break() {
                break;
            }
        }
    }

    /// An event from the input adapter; the input ending (a replay) stops the loop.
    async fn on_input(&mut self, event: InputEvent) -> ControlFlow<()> {
        match event {
            InputEvent::Exposure { exposure, received } => {
                self.on_exposure(&exposure, received).await;
            }
            InputEvent::Message(body) => {
                self.counters.messages_in += 1;
                if !self.outputs.relay_message(body) {
                    self.counters.messages_dropped += 1;
                }
            }
            InputEvent::CommandRelayed(written) => {
                if written {
                    self.counters.commands_to_tracker += 1;
                } else {
                    self.counters.commands_dropped += 1;
                }
            }
            InputEvent::ReplayRead(bytes) => self.counters.replay_bytes = Some(bytes),
            InputEvent::Garbage(bytes) => {
                if self.counters.garbage_bytes == 0 {
                    tracing::warn!("input: more bytes than any frame with no frame in them: counting them as garbage");
                }
                self.counters.garbage_bytes += bytes;
            }
            InputEvent::Bad(reason) => {
                *self.counters.bad_frames.entry(reason.as_str()).or_default() += 1;
                tracing::debug!("bad frame: {}", reason.as_str());
            }
            InputEvent::Link { up, detail } => {
                self.status.link(up, &detail, self.model.refresh.is_replay);
            }
            InputEvent::Ended { error } => {
                if let Some(e) = &error {
                    tracing::error!("input failed: {e}");
                }
                self.counters.input_error = error;
                return ControlFlow::Break(());
            }
        }
        ControlFlow::Continue(())
    }

    /// An exposure: corrected and forwarded at once, then learned from (with its reference if
    /// that came first, else left waiting for it).
    async fn on_exposure(&mut self, exposure: &Exposure, received: Instant) {
        let corrected = self.model.pipeline.correct(exposure);
        self.model.last_time_us = corrected.time_us;
        let source = self.model.source;
        let state = LearningState {
            samples_learned: self.model.pipeline.model().samples_learned(),
            frozen: self.model.pipeline.model().is_frozen(),
            source,
        };
        let attitude = attitude_v2_packet(&corrected, &state);
        let delivered = self
            .outputs
            .forward(&corrected, attitude, &self.settings.attitude_packets)
            .await;
        self.status.observe(received, &corrected);
        self.outputs.log(&corrected, &attitude, source);
        self.counters.exposures_out += u64::from(delivered);
        match source {
            LearningSource::External => {
                let pipeline = &self.model.pipeline;
                if let Some((exposure, q)) = self.references.exposure_in(pipeline, corrected) {
                    self.model.learn(&exposure, Some(&q));
                }
            }
            LearningSource::SelfSolution | LearningSource::Bootstrap => {
                self.model.learn(&corrected, None);
            }
            LearningSource::Off => {}
        }
        if let Some(p) = &self.outputs.progress {
            let _ = p.send(Progress {
                exposures_out: self.counters.exposures_out,
                samples_learned: self.model.pipeline.model().samples_learned(),
            });
        }
    }

    /// A reference datagram: learned from with the exposure it belongs to when that is waiting
    /// and the check admits it.
    fn on_reference(&mut self, reference: ReferenceOutcome) {
        let pipeline = &self.model.pipeline;
        if let Some((exposure, q)) = self.references.reference_in(pipeline, reference) {
            self.model.learn(&exposure, Some(&q));
        }
    }

    /// A tick: exposures and references that waited too long given up on, the model's upkeep,
    /// then the metrics snapshot, the status line and the housekeeping packet when due.
    async fn on_tick(&mut self) {
        let now = Instant::now();
        self.references.expire(now);
        self.model.upkeep(now);
        let every_s = self.settings.status_every_s;
        if every_s <= 0.0 || self.status.latencies.len() > INTERVAL_STATS_CAP {
            // Nobody reads the interval statistics, or a fast replay fills them between two
            // status lines: keep them small so memory stays flat in every mode.
            self.status.clear_interval();
        }
        let status_due =
            every_s > 0.0 && now.duration_since(self.status.last).as_secs_f64() >= every_s;
        let housekeeping = self.status.housekeeping_due.due(now);
        if self.status.metrics_task.is_some() || status_due || housekeeping {
            let view = self.metrics_view(now);
            if self.status.metrics_task.is_some() {
                if let Ok(mut guard) = self.status.metrics_snapshot.lock() {
                    *guard = metrics::render(&view);
                }
            }
            if status_due {
                tracing::info!("status: {}", metrics::status_line(&view));
            }
            if housekeeping {
                let packet = output::housekeeping_packet(
                    &view,
                    &self.references.check,
                    self.model.source,
                    self.model.last_time_us,
                );
                self.outputs.udp.send(&Packet::Housekeeping(packet)).await;
            }
        }
        if status_due {
            self.end_status_interval(now);
        }
    }

    /// Every counter as the metrics view at `now` (the interval's latencies sorted).
    fn metrics_view(&mut self, now: Instant) -> metrics::Metrics<'static> {
        let pipeline = &self.model.pipeline;
        let c = pipeline.counters();
        let interval = now.duration_since(self.status.last).as_secs_f64();
        let latencies = &mut self.status.latencies;
        latencies.sort_unstable();
        let residuals = &self.status.residuals_arcsec;
        let rms = (!residuals.is_empty()).then(|| {
            (residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len() as f64).sqrt()
        });
        let refreshes = pipeline.model().refresh_counters();
        let (refresh, tuner) = (&self.model.refresh, &self.model.tuner);
        let (counters, outputs, references) = (&self.counters, &self.outputs, &self.references);
        let relay = &outputs.relay;
        let telecommands = self.telecommands.as_ref();
        metrics::Metrics {
            link_up: self.status.link_up,
            exposures_in: c.exposures,
            exposures_out: counters.exposures_out,
            exposures_out_per_s: (counters.exposures_out - self.status.exposures_at_last) as f64
                / interval.max(1e-9),
            encode_failures: outputs.udp.encode_failures,
            udp_send_errors: outputs.udp.send_errors,
            inline_dropped: outputs.inline_dropped(),
            bad_frames: counters.bad_frames.iter().map(|(k, v)| (*k, *v)).collect(),
            garbage_bytes: counters.garbage_bytes,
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
            lattice_age_s: Some(now.duration_since(refresh.installed_at).as_secs_f64()),
            jobs_cancelled: vec![
                ("refresh", refreshes.gp_stopped),
                ("search", tuner.cancelled_searches),
                ("scales", tuner.scales.cancelled),
            ],
            jobs_abandoned: refresh.refresher.abandoned,
            refresh_jobs: refresh.refresher.jobs,
            refresh_busy_s: refresh.refresher.busy.as_secs_f64(),
            refresh_throttled: refresh.refresher.throttled,
            references: references.received,
            references_rejected: references.rejected.iter().map(|(k, v)| (*k, *v)).collect(),
            unmatched: references.unmatched,
            relay: metrics::Relay {
                messages_in: counters.messages_in,
                messages_dropped: counters.messages_dropped,
                to_fc_written: load(&relay.to_fc_written),
                commands_from_fc: load(&relay.from_fc_commands),
                commands_to_tracker: counters.commands_to_tracker,
                commands_dropped: counters.commands_dropped + load(&relay.from_fc_dropped),
                from_fc_rejected: load(&relay.from_fc_rejected),
                adapter_errors: load(&relay.adapter_errors),
            },
            replay_bytes: counters.replay_bytes,
            checkpoints: self.model.checkpoints.written,
            checkpoint_failures: self.model.checkpoints.failures,
            attitudes_invalid: invalid_attitudes(c),
            telecommands: telecommands.map(|t| t.metrics()).unwrap_or_default(),
            telecommand_status: telecommands.map(|t| t.status()).unwrap_or_default(),
            non_finite_estimates: vec![
                ("corrections", c.corrections_non_finite),
                ("attitudes", c.attitudes_non_finite),
            ],
            reference_status: references.check.status(),
            reference_metrics: references.check.metrics(),
            residual_rms_arcsec: rms,
            latency_p50_us: percentile(latencies, 0.5).as_micros() as u64,
            latency_p99_us: percentile(latencies, 0.99).as_micros() as u64,
        }
    }

    /// After a status line: the bootstrap and S-curve lines, the corrected log flushed, and a
    /// new status interval from `now`.
    fn end_status_interval(&mut self, now: Instant) {
        self.status.last = now;
        let pipeline = &self.model.pipeline;
        if self.model.source == LearningSource::Bootstrap {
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
        self.status.exposures_at_last = self.counters.exposures_out;
        self.status.clear_interval();
        if let Some(l) = &mut self.outputs.log {
            let _ = l.flush();
        }
    }

    /// A telecommand from the ground: executed (or rejected) and acknowledged, or its write
    /// queued.
    async fn on_telecommand(&mut self, received: Received) {
        if let Some(tc) = &mut self.telecommands {
            tc.handle(received, self.model.target(&self.settings)).await;
        }
    }

    /// A queued write to start, or the outcome of the one that finished.
    async fn on_write(&mut self, event: WriteEvent) {
        if let Some(tc) = &mut self.telecommands {
            tc.on_write(event, &mut self.model.target(&self.settings))
                .await;
        }
    }

    /// A signal: stop (the loop ends), freeze or unfreeze learning.
    fn on_signal(&mut self, signal: signals::Signal) -> ControlFlow<()> {
        let model = self.model.pipeline.model_mut();
        match signal {
            signals::Signal::Stop(name) => {
                tracing::info!("{name}: stopping (final checkpoint)");
                return ControlFlow::Break(());
            }
            signals::Signal::Freeze => {
                self.model.writes.set_frozen(model, true);
                tracing::info!("learning frozen (SIGUSR1)");
            }
            signals::Signal::Unfreeze => {
                self.model.writes.set_frozen(model, false);
                tracing::info!("learning unfrozen (SIGUSR2)");
            }
        }
        ControlFlow::Continue(())
    }

    /// Stop: background jobs cancelled, the checkpoint and the telecommand write in flight
    /// waited for, every task stopped, the corrected log flushed, a last bounded refresh, the
    /// final checkpoint; then what the run did.
    pub(super) async fn finish(mut self) -> RunSummary {
        // Stop every background job and refresh now: their loops check the flag.
        self.jobs_cancel.cancel();
        self.links.input_task.abort();
        self.model.checkpoints.wait_in_flight().await;
        if let Some(tc) = &mut self.telecommands {
            tc.finish_writes(&mut self.model.target(&self.settings))
                .await;
        }
        if let Some(h) = self.status.metrics_task.take() {
            h.abort();
        }
        if let Some(h) = self.links.reference_task.take() {
            h.abort();
        }
        if let Some(l) = &mut self.outputs.log {
            if let Err(e) = l.flush() {
                tracing::error!("corrected log: flush failed: {e}");
            }
        }
        self.model.final_refresh();
        let final_checkpoint_error = match &self.settings.checkpoint {
            Some(path) => self.model.final_checkpoint(path).err(),
            None => None,
        };
        let (counters, outputs, references) = (self.counters, self.outputs, self.references);
        let pipeline = &self.model.pipeline;
        RunSummary {
            pipeline: *pipeline.counters(),
            exposures_out: counters.exposures_out,
            bad_frames: counters.bad_frames,
            references_received: references.received,
            references_rejected: references.rejected,
            unmatched_exposures: references.unmatched,
            inline_dropped: outputs.inline_dropped(),
            udp_send_errors: outputs.udp.send_errors,
            encode_failures: outputs.udp.encode_failures,
            messages_in: counters.messages_in,
            commands_to_tracker: counters.commands_to_tracker,
            commands_dropped: counters.commands_dropped + load(&outputs.relay.from_fc_dropped),
            input_error: counters.input_error,
            checkpoints_written: self.model.checkpoints.written,
            checkpoint_failures: self.model.checkpoints.failures,
            final_checkpoint_error,
            model: pipeline.model().clone(),
        }
    }
}

impl Links {
    /// Spawn the input adapter (with the host commands `commands` for a UART tracker), bind
    /// `learning.reference_listen` and spawn its task, and start the tick.
    async fn open(
        settings: &Settings,
        commands: mpsc::Receiver<Vec<u8>>,
        signals: Option<signals::Events>,
    ) -> Result<Self, DaemonError> {
        let (input_tx, input) = mpsc::channel(1024);
        let input_task = tokio::spawn(input::run_input(
            settings.input.clone(),
            settings.reopen_max_backoff_ms,
            input_tx,
            commands,
        ));
        let (mut references, mut reference_task) = (None, None);
        if let Some(addr) = settings.reference_listen {
            let socket = tokio::net::UdpSocket::bind(addr)
                .await
                .map_err(io_error(format!("learning.reference_listen {addr}")))?;
            let (ref_tx, ref_rx) = mpsc::channel(1024);
            references = Some(ref_rx);
            reference_task = Some(tokio::spawn(reference::reference_task(
                socket,
                settings.reference_check.allow.clone(),
                ref_tx,
            )));
        }
        let mut tick = tokio::time::interval(Duration::from_millis(100));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        Ok(Self {
            input,
            input_task,
            references,
            reference_task,
            signals,
            tick,
        })
    }
}

impl Outputs {
    /// The outputs around the bound UDP forwarder `udp`: the inline port spawned (a UART one
    /// relays the flight computer's host commands to `command_tx`), the corrected log created.
    fn open(
        settings: &Settings,
        udp: UdpForwarder,
        command_tx: mpsc::Sender<Vec<u8>>,
        progress: Option<watch::Sender<Progress>>,
    ) -> Result<Self, DaemonError> {
        let relay = Arc::new(RelayCounters::default());
        let (inline, relays_messages) = spawn_inline(settings, command_tx, &relay);
        let log = match &settings.log_dir {
            Some(dir) => Some(
                CorrectedLog::create(dir)
                    .map_err(io_error(format!("output.log_dir {}", dir.display())))?,
            ),
            None => None,
        };
        Ok(Self {
            udp,
            inline,
            relays_messages,
            relay,
            inline_dropped: 0,
            log,
            progress,
        })
    }

    /// Send a corrected exposure's packets to the UDP destinations and its message to the
    /// inline port; whether it was delivered to at least one of them (a UDP destination, or
    /// queued for the inline port).
    async fn forward(
        &mut self,
        corrected: &CorrectedExposure,
        attitude: AttitudeV2Packet,
        packets: &AttitudePackets,
    ) -> bool {
        let mut delivered = false;
        let mut encodable = true;
        if packets.v2 {
            match self.udp.send(&Packet::AttitudeV2(attitude)).await {
                Some(reached) => delivered |= reached > 0,
                None => encodable = false,
            }
        }
        if packets.v1 && encodable {
            match self
                .udp
                .send(&Packet::Attitude(attitude_packet(&attitude)))
                .await
            {
                Some(reached) => delivered |= reached > 0,
                None => encodable = false,
            }
        }
        if encodable {
            self.udp
                .send(&Packet::Centroids(centroids_packet(corrected)))
                .await;
        }
        if let Some(tx) = &self.inline {
            let message = InlineItem::Exposure(corrected_exposure_message(corrected));
            if tx.try_send(message).is_ok() {
                delivered = true;
            } else {
                self.inline_dropped += 1;
            }
        }
        delivered
    }

    /// Write a corrected exposure to the corrected log; a failed write stops the log.
    fn log(
        &mut self,
        corrected: &CorrectedExposure,
        attitude: &AttitudeV2Packet,
        source: LearningSource,
    ) {
        if let Some(l) = &mut self.log {
            if let Err(e) = l.write(corrected, attitude, source) {
                tracing::error!("corrected log: write failed: {e}; logging stops");
                self.log = None;
            }
        }
    }

    /// Relay a tracker message on the inline port; whether it was.
    fn relay_message(&self, body: Vec<u8>) -> bool {
        self.relays_messages
            && self
                .inline
                .as_ref()
                .is_some_and(|tx| tx.try_send(InlineItem::Message(body)).is_ok())
    }

    /// Exposures and messages the inline port could not take or lost.
    fn inline_dropped(&self) -> u64 {
        self.inline_dropped + load(&self.relay.lost)
    }
}

/// The inline port of `output.inline`, if any, and whether it relays tracker messages.
fn spawn_inline(
    settings: &Settings,
    command_tx: mpsc::Sender<Vec<u8>>,
    relay: &Arc<RelayCounters>,
) -> (Option<mpsc::Sender<InlineItem>>, bool) {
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
    (inline, relays_messages)
}

impl Status {
    /// Bind `status.metrics_listen` and spawn its server; the first status interval starts now.
    async fn start(settings: &Settings) -> Result<Self, DaemonError> {
        let metrics_snapshot = metrics::Snapshot::default();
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
        let now = Instant::now();
        Ok(Self {
            latencies: Vec::new(),
            residuals_arcsec: Vec::new(),
            last: now,
            exposures_at_last: 0,
            housekeeping_due: EverySecond::new(now),
            link_up: false,
            down_reported: false,
            metrics_snapshot,
            metrics_task,
        })
    }

    /// An exposure forwarded: its latency since `received`, and its residual when its attitude
    /// is valid.
    fn observe(&mut self, received: Instant, corrected: &CorrectedExposure) {
        self.latencies.push(received.elapsed());
        if let Some(a) = corrected.attitude.as_ref().filter(|_| corrected.is_valid()) {
            self.residuals_arcsec
                .push(a.residual_rms_rad.to_degrees() * 3600.0);
        }
    }

    /// The link came up or went down: one warning per outage (the first failed open included;
    /// every one on a replay), retries at debug level.
    fn link(&mut self, up: bool, detail: &str, is_replay: bool) {
        if up {
            tracing::info!("link up: {detail}");
            self.down_reported = false;
        } else if !self.down_reported || is_replay {
            tracing::warn!("link down: {detail}");
            self.down_reported = true;
        } else {
            tracing::debug!("link still down: {detail}");
        }
        self.link_up = up;
    }

    /// Forget the interval's latencies and residuals.
    fn clear_interval(&mut self) {
        self.latencies.clear();
        self.residuals_arcsec.clear();
    }
}
