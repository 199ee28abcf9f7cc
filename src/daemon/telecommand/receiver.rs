//! The telecommand receiving task (`protocols/icd-output.md` §5.1, §5.3): it filters by source,
//! decodes, charges the rate limit for valid commands only, and passes on what the event loop
//! executes or acknowledges. What it refuses it counts by reason and logs as one line per
//! reason per interval, so a flood of junk neither starves the real commands nor floods the
//! log, the acknowledgement link or the loop.

use std::collections::BTreeMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use stu_protocols::telecommand::{decode_telecommand, TcHeader, TcReason, TcRejected, Telecommand};
use tokio::sync::mpsc;

/// One telecommand as the receiving task passes it on: a valid command within the rate limit,
/// or a rejection to acknowledge.
#[derive(Debug)]
pub(in crate::daemon) struct Received {
    pub from: SocketAddr,
    pub decoded: Result<(Telecommand, TcHeader), TcRejected>,
}

/// Token bucket: `rate` per second, bursts of `rate` (at least one).
pub(super) struct RateLimit {
    rate: f64,
    tokens: f64,
    at: Instant,
}

impl RateLimit {
    pub(super) fn new(rate: f64, now: Instant) -> Self {
        Self {
            rate,
            tokens: rate.max(1.0),
            at: now,
        }
    }

    pub(super) fn admit(&mut self, now: Instant) -> bool {
        let elapsed = now.saturating_duration_since(self.at).as_secs_f64();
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

/// Rejections acknowledged per second, as a multiple of `telecommand.max_per_s` (§5.1): enough
/// for an operator's mistakes to be answered one by one, few enough that junk cannot flood the
/// telemetry link.
pub(super) const ACK_REJECTIONS_PER_COMMAND: f64 = 4.0;

/// The interval of the refusal summaries in the log.
const SUMMARY_EVERY: Duration = Duration::from_secs(10);

/// Counts the receiving task keeps (it runs beside the loop).
#[derive(Debug, Default)]
pub(super) struct TaskCounters {
    pub not_allowed: AtomicU64,
    pub unreadable: AtomicU64,
    pub overflow: AtomicU64,
    /// Rejections by reason code (index = code, §5.3).
    pub rejected: [AtomicU64; 12],
    /// Rejections not acknowledged (beyond the acknowledgement budget).
    pub unacknowledged: AtomicU64,
}

impl TaskCounters {
    /// Rejections by reason, those with a count only.
    pub(super) fn rejected(&self) -> Vec<(&'static str, u64)> {
        TcReason::ALL
            .iter()
            .filter_map(|r| {
                let n = self
                    .rejected
                    .get(usize::from(r.code()))?
                    .load(Ordering::Relaxed);
                (n > 0).then_some((r.as_str(), n))
            })
            .collect()
    }
}

/// The log of refusals: the first of a reason is logged at once, further ones of that reason
/// as one summary at the end of the interval; a reason quiet for a whole interval is logged at
/// once again.
struct RefusalLog {
    since: Instant,
    /// Per reason: refusals since the last line about it, and the source of the last one.
    pending: BTreeMap<&'static str, (u64, SocketAddr)>,
}

impl RefusalLog {
    fn new(now: Instant) -> Self {
        Self {
            since: now,
            pending: BTreeMap::new(),
        }
    }

    fn note(&mut self, reason: &'static str, from: SocketAddr, detail: impl FnOnce() -> String) {
        match self.pending.get_mut(reason) {
            Some(entry) => *entry = (entry.0 + 1, from),
            None => {
                tracing::warn!(
                    "telecommand from {from} refused ({reason}): {}; further ones are summarised every {} s",
                    detail(),
                    SUMMARY_EVERY.as_secs()
                );
                self.pending.insert(reason, (0, from));
            }
        }
    }

    /// At the end of an interval, one line per reason refused again within it.
    fn flush(&mut self, now: Instant) {
        if now.saturating_duration_since(self.since) < SUMMARY_EVERY {
            return;
        }
        self.since = now;
        self.pending.retain(|reason, (n, last)| {
            if *n == 0 {
                return false;
            }
            tracing::warn!(
                "{n} more telecommands refused ({reason}) in the last {} s, the last from {last}",
                SUMMARY_EVERY.as_secs()
            );
            *n = 0;
            true
        });
    }
}

/// What the task was configured with.
pub(super) struct Config {
    pub allow: Vec<IpAddr>,
    pub max_per_s: f64,
}

/// The receiving task: filter, decode, limit, pass on (module docs).
pub(super) async fn receive(
    socket: tokio::net::UdpSocket,
    config: Config,
    counters: Arc<TaskCounters>,
    tx: mpsc::Sender<Received>,
) {
    let mut buf = vec![0u8; 2048];
    let now = Instant::now();
    let mut commands = RateLimit::new(config.max_per_s, now);
    let mut acks = RateLimit::new(config.max_per_s * ACK_REJECTIONS_PER_COMMAND, now);
    let mut log = RefusalLog::new(now);
    let mut summary = tokio::time::interval(SUMMARY_EVERY);
    loop {
        let (n, from) = tokio::select! {
            received = socket.recv_from(&mut buf) => match received {
                Ok(received) => received,
                Err(_) => {
                    // A socket error (e.g. out of descriptors): wait instead of spinning.
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = summary.tick() => {
                log.flush(Instant::now());
                continue;
            }
        };
        let now = Instant::now();
        log.flush(now);
        if !config.allow.contains(&from.ip()) {
            counters.not_allowed.fetch_add(1, Ordering::Relaxed);
            log.note("not_allowed", from, || "not in telecommand.allow".into());
            continue;
        }
        let decoded = match decode_telecommand(buf.get(..n).unwrap_or(&[])) {
            Ok((command, header)) if !commands.admit(now) => Err(TcRejected {
                header: Some(header),
                command_code: command.code(),
                reason: TcReason::RateLimited,
            }),
            decoded => decoded,
        };
        if let Err(e) = &decoded {
            let Some(header) = e.header else {
                counters.unreadable.fetch_add(1, Ordering::Relaxed);
                log.note("unreadable", from, || {
                    format!("{n} bytes, no header to acknowledge")
                });
                continue;
            };
            if let Some(c) = counters.rejected.get(usize::from(e.reason.code())) {
                c.fetch_add(1, Ordering::Relaxed);
            }
            log.note(e.reason.as_str(), from, || {
                format!("APID {:#05x}, seq {}", header.apid, header.seq_count)
            });
            if !acks.admit(now) {
                counters.unacknowledged.fetch_add(1, Ordering::Relaxed);
                continue;
            }
        }
        match tx.try_send(Received { from, decoded }) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                counters.overflow.fetch_add(1, Ordering::Relaxed);
                log.note("queue_full", from, || "the event loop is behind".into());
            }
            Err(mpsc::error::TrySendError::Closed(_)) => return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A telecommand of `protocols/vectors/tc.json` (from the independent generator).
    fn golden(name: &str) -> Vec<u8> {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/protocols/vectors/tc.json");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let hex = v["telecommands"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["name"] == name)
            .unwrap()["hex"]
            .as_str()
            .unwrap()
            .to_string();
        (0..hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
            .collect()
    }

    #[test]
    fn junk_takes_no_rate_token_and_its_rejections_are_acknowledged_within_a_budget() {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        runtime.block_on(async {
            let socket = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
            let to = socket.local_addr().unwrap();
            let counters = Arc::new(TaskCounters::default());
            let (tx, mut rx) = mpsc::channel(1024);
            let config = Config {
                allow: vec![IpAddr::from([127, 0, 0, 1])],
                max_per_s: 2.0,
            };
            let task = tokio::spawn(receive(socket, config, counters.clone(), tx));
            let sender = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
            let junk = golden("bad_crc");
            for _ in 0..10 {
                for _ in 0..30 {
                    sender.send_to(&junk, to).unwrap();
                }
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
            for _ in 0..2 {
                sender.send_to(&golden("unfreeze"), to).unwrap();
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
            let (mut commands, mut rejections) = (0, 0);
            while let Ok(r) = rx.try_recv() {
                match r.decoded {
                    Ok((Telecommand::Unfreeze, _)) => commands += 1,
                    Ok(other) => panic!("{other:?}"),
                    Err(e) => {
                        assert_eq!(e.reason, TcReason::BadCrc);
                        rejections += 1;
                    }
                }
            }
            // Both real commands pass (the bucket holds 2); the 300 rejections are all counted
            // and acknowledged only within the budget of 4 x 2 per second.
            assert_eq!(commands, 2);
            let bad_crc = usize::from(TcReason::BadCrc.code());
            assert_eq!(counters.rejected[bad_crc].load(Ordering::Relaxed), 300);
            assert!((8..=12).contains(&rejections), "{rejections}");
            let unacked = counters.unacknowledged.load(Ordering::Relaxed);
            assert_eq!(unacked, 300 - rejections);
            task.abort();
        });
    }

    #[test]
    fn rate_limit_admits_bursts_of_the_rate_then_refills() {
        let t0 = Instant::now();
        let mut limit = RateLimit::new(3.0, t0);
        let admitted = (0..5).filter(|_| limit.admit(t0)).count();
        assert_eq!(admitted, 3);
        assert!(!limit.admit(t0 + Duration::from_millis(100)));
        assert!(limit.admit(t0 + Duration::from_millis(400)));
    }
}
