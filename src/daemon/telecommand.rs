//! Telecommands from the ground (`protocols/icd-output.md` §5): a UDP receiver
//! (`telecommand.listen`, off unless configured) with a source allowlist and a rate limit, the
//! execution of each command on the event loop, and its acknowledgement (APID 0x120) to every
//! `output.udp` destination -- not to the sender, whose ephemeral port no TM link listens on.
//!
//! The receiving task ([`receiver`]) only filters, decodes and limits; the event loop executes,
//! so a command never races the pipeline. The writes `CHECKPOINT_NOW` and `RESET_MODEL` ask
//! for run off the loop ([`writes`]) and are acknowledged when they are over. Every datagram
//! has a counted outcome: dropped (a source not on the allowlist, a datagram too short to carry
//! a header), rejected with one of the reasons of §5.3 (acknowledged up to a budget, counted
//! beyond it), or accepted.

mod receiver;
mod writes;

pub(super) use receiver::Received;
pub(super) use writes::{WriteEvent, Writes};

use crate::config::model::check_sigma_px;

use crate::config::settings::Settings;

use crate::config::model::SigmaMode;

use crate::config::telecommand::TelecommandSettings;

use crate::config::model::SIGMA_RANGE_PX;
use crate::daemon::error::DaemonError;
use crate::daemon::sigma_tuner::SigmaTuner;
use crate::estimators::checkpoint;
use crate::estimators::grnn::online::OnlineGrnn;
use crate::pipeline::Pipeline;
use std::collections::BTreeMap;
use std::net::{Ipv4Addr, SocketAddr};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use stu_protocols::telecommand::{encode_ack, SigmaRequest, TcAck, TcReason, Telecommand};
use tokio::sync::mpsc;
use writes::{Done, Kind, Waiter};

/// What a command may touch on the event loop.
pub(super) struct Target<'a> {
    pub pipeline: &'a mut Pipeline,
    pub tuner: &'a mut SigmaTuner,
    pub settings: &'a Settings,
    /// The writes commands asked for (the loop collects them in its own arm).
    pub writes: &'a mut Writes,
    pub checkpoints_written: &'a mut u64,
    pub checkpoint_failures: &'a mut u64,
    /// Checkpoint sections kept from the file the run resumed from (written back at a save).
    pub kept_sections: &'a [checkpoint::Section],
    /// Time tag of the last exposure forwarded, the acknowledgement's CUC time.
    pub last_time_us: u64,
}

/// The telecommand receiver and acknowledgement sender of a running daemon.
pub(super) struct Telecommands {
    rx: mpsc::Receiver<Received>,
    task: tokio::task::JoinHandle<()>,
    task_counters: Arc<receiver::TaskCounters>,
    socket: tokio::net::UdpSocket,
    destinations: Vec<SocketAddr>,
    seq_count: u16,
    buffer: Vec<u8>,
    /// Commands executed.
    pub accepted: u64,
    /// Valid commands rejected when executed, by reason (the receiving task counts the rest).
    pub rejected: BTreeMap<&'static str, u64>,
    /// Write requests answered by a write queued for an earlier one.
    pub coalesced: u64,
    /// Acknowledgements that could not be sent.
    pub ack_send_errors: u64,
}

/// What executing a command came to.
enum Executed {
    /// Done (or refused): acknowledge now.
    Now(Result<(), TcReason>),
    /// A write was queued: acknowledged when it is over.
    Queued,
}

impl Telecommands {
    /// Bind `telecommand.listen` and the acknowledgement socket.
    pub(super) async fn start(
        config: &TelecommandSettings,
        destinations: Vec<SocketAddr>,
    ) -> Result<Self, DaemonError> {
        let io = |what: String| move |source| DaemonError::Io { what, source };
        let socket = tokio::net::UdpSocket::bind(config.listen)
            .await
            .map_err(io(format!("telecommand.listen {}", config.listen)))?;
        // Like the telemetry socket: on loopback unless a destination is not.
        let local = destinations.iter().all(|d| d.ip().is_loopback());
        let ip = if local {
            Ipv4Addr::LOCALHOST
        } else {
            Ipv4Addr::UNSPECIFIED
        };
        let ack_socket = tokio::net::UdpSocket::bind(SocketAddr::new(ip.into(), 0))
            .await
            .map_err(io("telecommand acknowledgement socket".into()))?;
        let (tx, rx) = mpsc::channel(64);
        let task_counters = Arc::new(receiver::TaskCounters::default());
        let task = tokio::spawn(receiver::receive(
            socket,
            receiver::Config {
                allow: config.allow.clone(),
                max_per_s: config.max_per_s,
            },
            task_counters.clone(),
            tx,
        ));
        tracing::info!(
            "telecommands on udp://{} (allowed sources: {:?}, at most {}/s)",
            config.listen,
            config.allow,
            config.max_per_s
        );
        Ok(Self {
            rx,
            task,
            task_counters,
            socket: ack_socket,
            destinations,
            seq_count: 0,
            buffer: Vec::with_capacity(32),
            accepted: 0,
            rejected: BTreeMap::new(),
            coalesced: 0,
            ack_send_errors: 0,
        })
    }

    /// The next telecommand (pending forever when telecommands are off).
    pub(super) async fn recv(this: &mut Option<Self>) -> Option<Received> {
        match this {
            Some(t) => t.rx.recv().await,
            None => std::future::pending().await,
        }
    }

    /// Datagrams dropped without an acknowledgement: (not allowed, unreadable, queue full).
    pub(super) fn dropped(&self) -> (u64, u64, u64) {
        let c = &self.task_counters;
        (
            c.not_allowed.load(Ordering::Relaxed),
            c.unreadable.load(Ordering::Relaxed),
            c.overflow.load(Ordering::Relaxed),
        )
    }

    /// Rejections by reason: the receiving task's and the loop's.
    fn rejections(&self) -> BTreeMap<&'static str, u64> {
        let mut all = self.rejected.clone();
        for (reason, n) in self.task_counters.rejected() {
            *all.entry(reason).or_default() += n;
        }
        all
    }

    /// Rejections not acknowledged (beyond the acknowledgement budget).
    fn unacknowledged(&self) -> u64 {
        self.task_counters.unacknowledged.load(Ordering::Relaxed)
    }

    /// Outcome counts for the metrics endpoint.
    pub(super) fn metrics(&self) -> Vec<(&'static str, u64)> {
        let (not_allowed, unreadable, overflow) = self.dropped();
        let mut out = vec![("accepted", self.accepted)];
        out.extend(self.rejections());
        out.extend([
            ("dropped_not_allowed", not_allowed),
            ("dropped_unreadable", unreadable),
            ("dropped_queue_full", overflow),
            ("rejected_unacknowledged", self.unacknowledged()),
            ("writes_coalesced", self.coalesced),
        ]);
        out
    }

    /// For the status line.
    pub(super) fn status(&self) -> String {
        let (not_allowed, unreadable, overflow) = self.dropped();
        let rejected: Vec<String> = self
            .rejections()
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        format!(
            " | telecommands ok {} rejected [{}] not acked {} dropped {} ack send errors {}",
            self.accepted,
            rejected.join(", "),
            self.unacknowledged(),
            not_allowed + unreadable + overflow,
            self.ack_send_errors
        )
    }

    /// Execute (or reject) one telecommand and acknowledge it, or queue the write it asks for.
    pub(super) async fn handle(&mut self, received: Received, mut target: Target<'_>) {
        let time_us = target.last_time_us;
        match received.decoded {
            Ok((command, header)) => {
                let waiter = Waiter {
                    from: received.from,
                    header,
                    code: command.code(),
                };
                match self.execute(&command, waiter, &mut target) {
                    Executed::Now(result) => {
                        self.acknowledge(waiter, command_name(&command), result, time_us)
                            .await
                    }
                    Executed::Queued => {}
                }
            }
            // Counted and logged by the receiving task.
            Err(e) => {
                if let Some(header) = e.header {
                    self.send_ack(header, e.command_code, Some(e.reason), time_us)
                        .await;
                }
            }
        }
    }

    /// Start the next queued write, or take the outcome of the one that finished and
    /// acknowledge the commands it covered.
    pub(super) async fn on_write(&mut self, event: WriteEvent, target: &mut Target<'_>) {
        let done = match event {
            WriteEvent::Start => {
                let sections = crate::daemon::model::sections_to_save(
                    target.pipeline,
                    target.tuner,
                    target.kept_sections,
                );
                let mode = target.tuner.mode;
                let model = target.pipeline.model_mut();
                match target.writes.start(model, sections, target.settings, mode) {
                    Ok(()) => return,
                    Err(done) => done,
                }
            }
            WriteEvent::Finished(outcome) => {
                let Some(done) = target.writes.finish(outcome, target.pipeline, target.tuner)
                else {
                    return;
                };
                match done.result {
                    Ok(()) => *target.checkpoints_written += 1,
                    Err(_) => *target.checkpoint_failures += 1,
                }
                done
            }
        };
        self.answer(done, target.last_time_us).await;
    }

    /// At shutdown: the write in flight is waited for and acknowledged; requests not started
    /// are refused (the final checkpoint follows).
    pub(super) async fn finish_writes(&mut self, target: &mut Target<'_>) {
        if target.writes.busy() {
            let event = target.writes.next().await;
            self.on_write(event, target).await;
        }
        self.refuse_queued(target.writes, target.last_time_us).await;
    }

    async fn refuse_queued(&mut self, writes: &mut Writes, time_us: u64) {
        for (kind, waiters) in writes.drain_queued() {
            tracing::warn!(
                "{}: not started, the daemon is stopping ({} commands)",
                kind.name(),
                waiters.len()
            );
            self.answer(
                Done {
                    kind,
                    waiters,
                    result: Err(TcReason::ExecutionFailed),
                },
                time_us,
            )
            .await;
        }
    }

    /// Acknowledge every command a write covered.
    async fn answer(&mut self, done: Done, time_us: u64) {
        for waiter in done.waiters {
            self.acknowledge(waiter, done.kind.name(), done.result, time_us)
                .await;
        }
    }

    /// Count, log and acknowledge the outcome of a command the loop executed.
    async fn acknowledge(
        &mut self,
        waiter: Waiter,
        name: &str,
        result: Result<(), TcReason>,
        time_us: u64,
    ) {
        let header = waiter.header;
        match result {
            Ok(()) => {
                self.accepted += 1;
                tracing::info!(
                    "{name} (seq {}) from {}: accepted",
                    header.seq_count,
                    waiter.from
                );
            }
            Err(reason) => {
                *self.rejected.entry(reason.as_str()).or_default() += 1;
                tracing::warn!(
                    "{name} (APID {:#05x}, seq {}) from {}: rejected, {reason}",
                    header.apid,
                    header.seq_count,
                    waiter.from
                );
            }
        }
        self.send_ack(header, waiter.code, result.err(), time_us)
            .await;
    }

    async fn send_ack(
        &mut self,
        tc: stu_protocols::telecommand::TcHeader,
        command_code: u8,
        rejected: Option<TcReason>,
        time_us: u64,
    ) {
        let ack = TcAck {
            time_us,
            tc,
            command_code,
            rejected,
        };
        let seq = self.seq_count;
        self.seq_count = (seq + 1) % stu_protocols::ccsds::SEQ_COUNT_MODULO;
        if encode_ack(&ack, seq, &mut self.buffer).is_err() {
            self.ack_send_errors += 1;
            return;
        }
        for d in &self.destinations {
            if self.socket.send_to(&self.buffer, d).await.is_err() {
                self.ack_send_errors += 1;
            }
        }
    }

    fn execute(
        &mut self,
        command: &Telecommand,
        waiter: Waiter,
        target: &mut Target<'_>,
    ) -> Executed {
        match command {
            Telecommand::Freeze | Telecommand::Unfreeze => {
                let frozen = matches!(command, Telecommand::Freeze);
                let what = if frozen { "frozen" } else { "unfrozen" };
                if target
                    .writes
                    .set_frozen(target.pipeline.model_mut(), frozen)
                {
                    tracing::info!(
                        "learning {what} (telecommand) once the reset's backup is written"
                    );
                } else {
                    tracing::info!("learning {what} (telecommand)");
                }
                Executed::Now(Ok(()))
            }
            Telecommand::CheckpointNow | Telecommand::ResetModel => {
                if target.settings.checkpoint.is_none() {
                    return Executed::Now(Err(TcReason::NoCheckpoint));
                }
                let kind = match command {
                    Telecommand::ResetModel => Kind::Reset,
                    _ => Kind::Checkpoint,
                };
                if target.writes.request(kind, waiter) {
                    self.coalesced += 1;
                }
                Executed::Queued
            }
            Telecommand::SetSigma(request) => Executed::Now(set_sigma(
                *request,
                target.pipeline.model_mut(),
                target.tuner,
            )),
        }
    }
}

/// `SET_SIGMA`: a fixed sigma within the range `model.sigma` takes ([`check_sigma_px`]), its
/// estimate rebuilt like a sigma the tuner chose (by the background refresh on a live link, in
/// step in a replay); or automatic selection again.
fn set_sigma(
    request: SigmaRequest,
    model: &mut OnlineGrnn,
    tuner: &mut SigmaTuner,
) -> Result<(), TcReason> {
    match request {
        SigmaRequest::Fixed(sigma) => {
            if check_sigma_px(sigma).is_err() {
                tracing::warn!(
                    "SET_SIGMA fixed {sigma:e} px refused: outside {} ..= {} px, the range of model.sigma",
                    SIGMA_RANGE_PX.start(),
                    SIGMA_RANGE_PX.end()
                );
                return Err(TcReason::InvalidArgument);
            }
            tuner.mode = SigmaMode::Fixed(sigma);
            tracing::info!(
                "sigma {:.2} -> {sigma:.2} px, fixed (telecommand)",
                model.sigma_px()
            );
            model.set_sigma_px(sigma);
            if tuner.refresh_in_step {
                model.refresh();
            } else {
                model.request_refresh();
            }
        }
        SigmaRequest::Auto => {
            tuner.mode = SigmaMode::Auto;
            // Search again from the samples seen so far.
            tuner.next_search_at = model.samples_learned();
            tracing::info!("sigma automatic again (telecommand)");
        }
    }
    Ok(())
}

impl Drop for Telecommands {
    fn drop(&mut self) {
        self.task.abort();
    }
}

fn command_name(command: &Telecommand) -> &'static str {
    match command {
        Telecommand::Freeze => "FREEZE",
        Telecommand::Unfreeze => "UNFREEZE",
        Telecommand::CheckpointNow => "CHECKPOINT_NOW",
        Telecommand::ResetModel => "RESET_MODEL",
        Telecommand::SetSigma(_) => "SET_SIGMA",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::interface::Sample;

    fn settings(input: &str) -> Settings {
        let text = format!("[input]\n{input}\n");
        crate::config::ConfigFile::parse(std::path::Path::new("c.toml"), &text)
            .unwrap()
            .validate()
            .unwrap()
    }

    fn learned(settings: &Settings) -> OnlineGrnn {
        let mut model = OnlineGrnn::new(settings.model, 20.0).unwrap();
        for i in 0..500 {
            model.learn(&Sample {
                x_meas_px: (i % 41) as f64 * 12.0 - 240.0,
                y_meas_px: (i % 37) as f64 * 13.0 - 240.0,
                covariates: Default::default(),
                error_px: [0.01, -0.02],
            });
        }
        model.refresh();
        model
    }

    #[test]
    fn set_sigma_takes_only_the_configured_range_and_asks_the_background_refresh() {
        let live = settings("device = \"x\"");
        let mut tuner = SigmaTuner::new(&live, 0.0);
        let mut model = learned(&live);
        // Outside `SIGMA_RANGE_PX` (0.1 ..= 10 000 px, `model.sigma`): refused, nothing changed.
        for sigma in [1e-300, 5e-324, 0.0999, 10_000.01, 1e308] {
            let refused = set_sigma(SigmaRequest::Fixed(sigma), &mut model, &mut tuner);
            assert_eq!(refused, Err(TcReason::InvalidArgument), "{sigma:e}");
            assert_eq!((model.sigma_px(), tuner.mode), (20.0, SigmaMode::Auto));
        }
        // Within it, on a live link: the estimate is rebuilt by the background refresh, not on
        // the event loop (the lattice still serves the old sigma until that refresh).
        assert_eq!(
            set_sigma(SigmaRequest::Fixed(0.1), &mut model, &mut tuner),
            Ok(())
        );
        assert_eq!((model.sigma_px(), tuner.mode), (0.1, SigmaMode::Fixed(0.1)));
        assert!(model.refresh_requested());
        assert_eq!(model.lattice_sigma_px(), 20.0);
        // A replay rebuilds in step.
        let replay = settings("kind = \"replay\"\nfile = \"x.bin\"");
        let mut tuner = SigmaTuner::new(&replay, 0.0);
        let mut model = learned(&replay);
        assert_eq!(
            set_sigma(SigmaRequest::Fixed(10_000.0), &mut model, &mut tuner),
            Ok(())
        );
        assert_eq!(model.lattice_sigma_px(), 10_000.0);
    }
}
