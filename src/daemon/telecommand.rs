//! Telecommands from the ground (`protocols/icd-output.md` §5): a UDP receiver
//! (`telecommand.listen`, off unless configured) with a source allowlist and a rate limit, the
//! execution of each command on the event loop, and its acknowledgement (APID 0x120) to every
//! `output.udp` destination -- not to the sender, whose ephemeral port no TM link listens on.
//!
//! The receiving task only filters and decodes; the event loop executes, so a command never
//! races the pipeline. Every datagram has a counted and logged outcome: dropped (a source not on
//! the allowlist, or a datagram too short to carry a header), or acknowledged as accepted or
//! rejected with one of the reasons of §5.3.

use super::{fresh_model, DaemonError, SigmaTuner};
use crate::checkpoint::{self, CheckpointError};
use crate::config::{Settings, SigmaMode, TelecommandSettings};
use crate::pipeline::Pipeline;
use std::collections::BTreeMap;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Instant, SystemTime, UNIX_EPOCH};
use stu_protocols::telecommand::{
    decode_telecommand, encode_ack, SigmaRequest, TcAck, TcHeader, TcReason, TcRejected,
    Telecommand,
};
use tokio::sync::mpsc;

/// One telecommand as the receiving task saw it.
#[derive(Debug)]
pub(super) struct Received {
    from: SocketAddr,
    decoded: Result<(Telecommand, TcHeader), TcRejected>,
}

/// Token bucket: `rate` per second, bursts of `rate` (at least one).
struct RateLimit {
    rate: f64,
    tokens: f64,
    at: Instant,
}

impl RateLimit {
    fn new(rate: f64) -> Self {
        Self {
            rate,
            tokens: rate.max(1.0),
            at: Instant::now(),
        }
    }

    fn admit(&mut self, now: Instant) -> bool {
        let elapsed = now.duration_since(self.at).as_secs_f64();
        self.at = now;
        self.tokens = (self.tokens + elapsed * self.rate).min(self.rate.max(1.0));
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// Counts the receiving task keeps (it runs beside the loop).
#[derive(Debug, Default)]
struct TaskCounters {
    not_allowed: AtomicU64,
    unreadable: AtomicU64,
    overflow: AtomicU64,
}

async fn receive(
    socket: tokio::net::UdpSocket,
    allow: Vec<IpAddr>,
    max_per_s: f64,
    counters: Arc<TaskCounters>,
    tx: mpsc::Sender<Received>,
) {
    let mut buf = vec![0u8; 2048];
    let mut limit = RateLimit::new(max_per_s);
    loop {
        let Ok((n, from)) = socket.recv_from(&mut buf).await else {
            // A socket error (e.g. out of descriptors): wait instead of spinning.
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            continue;
        };
        if !allow.contains(&from.ip()) {
            counters.not_allowed.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("telecommand from {from} dropped: not in telecommand.allow");
            continue;
        }
        let mut decoded = decode_telecommand(buf.get(..n).unwrap_or(&[]));
        if !limit.admit(Instant::now()) {
            decoded = Err(TcRejected {
                header: match &decoded {
                    Ok((_, h)) => Some(*h),
                    Err(e) => e.header,
                },
                command_code: match &decoded {
                    Ok((c, _)) => c.code(),
                    Err(e) => e.command_code,
                },
                reason: TcReason::RateLimited,
            });
        }
        if matches!(&decoded, Err(e) if e.header.is_none()) {
            counters.unreadable.fetch_add(1, Ordering::Relaxed);
            tracing::warn!("telecommand from {from} dropped: {n} bytes, no header to acknowledge");
            continue;
        }
        match tx.try_send(Received { from, decoded }) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                counters.overflow.fetch_add(1, Ordering::Relaxed);
            }
            Err(mpsc::error::TrySendError::Closed(_)) => return,
        }
    }
}

/// What a command may touch on the event loop.
pub(super) struct Target<'a> {
    pub pipeline: &'a mut Pipeline,
    pub tuner: &'a mut SigmaTuner,
    pub settings: &'a Settings,
    /// The periodic checkpoint in flight, awaited before a command writes one.
    pub checkpoint_job: &'a mut Option<tokio::task::JoinHandle<Result<(), CheckpointError>>>,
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
    task_counters: Arc<TaskCounters>,
    socket: tokio::net::UdpSocket,
    destinations: Vec<SocketAddr>,
    seq_count: u16,
    buffer: Vec<u8>,
    /// Commands executed.
    pub accepted: u64,
    /// Commands rejected, by reason.
    pub rejected: BTreeMap<&'static str, u64>,
    /// Acknowledgements that could not be sent.
    pub ack_send_errors: u64,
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
        let task_counters = Arc::new(TaskCounters::default());
        let task = tokio::spawn(receive(
            socket,
            config.allow.clone(),
            config.max_per_s,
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

    /// Outcome counts for the metrics endpoint.
    pub(super) fn metrics(&self) -> Vec<(&'static str, u64)> {
        let (not_allowed, unreadable, overflow) = self.dropped();
        let mut out = vec![("accepted", self.accepted)];
        out.extend(self.rejected.iter().map(|(k, v)| (*k, *v)));
        out.extend([
            ("dropped_not_allowed", not_allowed),
            ("dropped_unreadable", unreadable),
            ("dropped_queue_full", overflow),
        ]);
        out
    }

    /// For the status line.
    pub(super) fn status(&self) -> String {
        let (not_allowed, unreadable, overflow) = self.dropped();
        let rejected: Vec<String> = self
            .rejected
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        format!(
            " | telecommands ok {} rejected [{}] dropped {} ack send errors {}",
            self.accepted,
            rejected.join(", "),
            not_allowed + unreadable + overflow,
            self.ack_send_errors
        )
    }

    /// Execute (or reject) one telecommand and acknowledge it.
    pub(super) async fn handle(&mut self, received: Received, target: Target<'_>) {
        let time_us = target.last_time_us;
        let (header, code, outcome, name) = match received.decoded {
            Ok((command, header)) => {
                let outcome = execute(&command, target).await;
                (header, command.code(), outcome, command_name(&command))
            }
            Err(e) => (
                e.header.unwrap_or(TcHeader {
                    apid: 0,
                    seq_count: 0,
                }),
                e.command_code,
                Err(e.reason),
                "telecommand",
            ),
        };
        match outcome {
            Ok(()) => {
                self.accepted += 1;
                tracing::info!(
                    "{name} (seq {}) from {}: accepted",
                    header.seq_count,
                    received.from
                );
            }
            Err(reason) => {
                *self.rejected.entry(reason.as_str()).or_default() += 1;
                tracing::warn!(
                    "{name} (APID {:#05x}, seq {}) from {}: rejected, {reason}",
                    header.apid,
                    header.seq_count,
                    received.from
                );
            }
        }
        let ack = TcAck {
            time_us,
            tc: header,
            command_code: code,
            rejected: outcome.err(),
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

/// Where `RESET_MODEL` keeps the model it replaces: beside the checkpoint, named by the time.
fn reset_backup_path(path: &Path) -> PathBuf {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let mut name = path.as_os_str().to_os_string();
    name.push(format!(".before-reset-{secs}"));
    PathBuf::from(name)
}

/// Write `model` to `path` off the event loop, after the periodic checkpoint in flight.
async fn save(target: &mut Target<'_>, path: PathBuf) -> Result<(), TcReason> {
    if let Some(job) = target.checkpoint_job.take() {
        match job.await {
            Ok(Ok(())) => *target.checkpoints_written += 1,
            _ => *target.checkpoint_failures += 1,
        }
    }
    let model = target.pipeline.model().clone();
    let sections = super::sections_to_save(target.pipeline, target.tuner, target.kept_sections);
    let shown = path.display().to_string();
    match tokio::task::spawn_blocking(move || checkpoint::save_with(&path, &model, &sections)).await
    {
        Ok(Ok(())) => {
            *target.checkpoints_written += 1;
            tracing::info!("checkpoint written to {shown} (telecommand)");
            Ok(())
        }
        Ok(Err(e)) => {
            *target.checkpoint_failures += 1;
            tracing::error!("checkpoint (telecommand) failed: {e}");
            Err(TcReason::ExecutionFailed)
        }
        Err(e) => {
            *target.checkpoint_failures += 1;
            tracing::error!("checkpoint task (telecommand) failed: {e}");
            Err(TcReason::ExecutionFailed)
        }
    }
}

async fn execute(command: &Telecommand, mut target: Target<'_>) -> Result<(), TcReason> {
    match command {
        Telecommand::Freeze | Telecommand::Unfreeze => {
            let frozen = matches!(command, Telecommand::Freeze);
            target.pipeline.model_mut().set_frozen(frozen);
            tracing::info!(
                "learning {} (telecommand)",
                if frozen { "frozen" } else { "unfrozen" }
            );
            Ok(())
        }
        Telecommand::CheckpointNow => {
            let path = target.settings.checkpoint.clone();
            save(&mut target, path.ok_or(TcReason::NoCheckpoint)?).await
        }
        Telecommand::ResetModel => {
            let path = target.settings.checkpoint.clone();
            let backup = reset_backup_path(&path.ok_or(TcReason::NoCheckpoint)?);
            // Nothing learned is lost: the old model is on disk before it is replaced.
            save(&mut target, backup.clone()).await?;
            let mode = target.tuner.mode;
            let mut tuner = SigmaTuner::new(target.settings, 0.0);
            tuner.mode = mode;
            let mut model = fresh_model(target.settings, &tuner).map_err(|e| {
                tracing::error!("reset: a fresh model could not be made: {e}");
                TcReason::ExecutionFailed
            })?;
            let phase = super::phase_model(target.settings).map_err(|e| {
                tracing::error!("reset: a fresh S-curve term could not be made: {e}");
                TcReason::ExecutionFailed
            })?;
            tuner.floor_px = target.settings.model_file.sigma_floor_steps * model.grid_step_px();
            model.set_frozen(target.pipeline.model().is_frozen());
            let old = target.pipeline.model().samples_learned();
            *target.pipeline.model_mut() = model;
            target.pipeline.set_phase(phase);
            *target.tuner = tuner;
            tracing::warn!(
                "model reset (telecommand): {old} samples learned kept in {}",
                backup.display()
            );
            Ok(())
        }
        Telecommand::SetSigma(request) => {
            let model = target.pipeline.model_mut();
            match *request {
                SigmaRequest::Fixed(sigma) => {
                    target.tuner.mode = SigmaMode::Fixed(sigma);
                    tracing::info!(
                        "sigma {:.2} -> {sigma:.2} px, fixed (telecommand)",
                        model.sigma_px()
                    );
                    model.set_sigma_px(sigma);
                    model.refresh();
                }
                SigmaRequest::Auto => {
                    target.tuner.mode = SigmaMode::Auto;
                    // Search again from the samples seen so far.
                    target.tuner.next_search_at = model.samples_learned();
                    tracing::info!("sigma automatic again (telecommand)");
                }
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn rate_limit_admits_bursts_of_the_rate_then_refills() {
        let t0 = Instant::now();
        let mut limit = RateLimit::new(3.0);
        limit.at = t0;
        let admitted = (0..5).filter(|_| limit.admit(t0)).count();
        assert_eq!(admitted, 3);
        assert!(!limit.admit(t0 + Duration::from_millis(100)));
        assert!(limit.admit(t0 + Duration::from_millis(400)));
    }
}
