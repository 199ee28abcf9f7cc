//! Telecommands to a running daemon (ICD-OUT §5), without Yamcs: the emulator on a pty, the
//! daemon learning from its reference feed, and the golden telecommands of
//! `protocols/vectors/tc.json` (from the independent `gen_tc_vectors.py`) sent over UDP from
//! 127.0.0.1. Each is checked by its acknowledgement on the `output.udp` listener and by its
//! effect: the frozen flag and samples learned of the attitude packets, the checkpoint files, the
//! sigma on the metrics endpoint. A source off the allowlist gets no acknowledgement; a burst
//! above `telecommand.max_per_s` is rejected `rate_limited`; signals keep working.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::{free_port, s, Daemon};
use serde_json::Value;
use sim_support::{scratch, Sim};
use std::io::{Read, Write};
use std::net::{TcpStream, UdpSocket};
use std::path::Path;
use std::time::{Duration, Instant};
use stu_protocols::ccsds::{decode_packet, Packet, CRC16};
use stu_protocols::telecommand::{decode_ack, TcAck, TcReason};

fn vectors() -> Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/protocols/vectors/tc.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn golden(v: &Value, name: &str) -> Vec<u8> {
    let hex = v["telecommands"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("tc.json has no {name}"))["hex"]
        .as_str()
        .unwrap()
        .to_string();
    (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
        .collect()
}

/// Frozen flag and samples learned of one attitude packet.
#[derive(Debug, Clone, Copy)]
struct Attitude {
    frozen: bool,
    samples_learned: u64,
}

/// An attitude packet of either version: v1 (APID 0x100) through the Rust decoder; v2 (APID
/// 0x102, where the daemon sends it) shares v1's first 88 user-data bytes (icd-output.md §3.4),
/// read at those offsets once its length and PEC check.
fn attitude(bytes: &[u8]) -> Option<Attitude> {
    if let Ok((Packet::Attitude(a), _)) = decode_packet(bytes) {
        return Some(Attitude {
            frozen: a.frozen,
            samples_learned: a.samples_learned,
        });
    }
    let apid = u16::from_be_bytes([*bytes.first()?, *bytes.get(1)?]) & 0x7FF;
    if apid != 0x102 || bytes.len() != 14 + 148 + 2 {
        return None;
    }
    let (body, pec) = bytes.split_at(bytes.len() - 2);
    if CRC16.checksum(body) != u16::from_be_bytes([pec[0], pec[1]]) {
        return None;
    }
    let user = &body[14..];
    Some(Attitude {
        frozen: user[4] & 2 != 0,
        samples_learned: u64::from_be_bytes(user[80..88].try_into().ok()?),
    })
}

/// What arrives on the ground listener.
#[derive(Default)]
struct Ground {
    attitude: Vec<Attitude>,
    acks: Vec<TcAck>,
}

impl Ground {
    /// Read until `done` (bounded by `timeout`); whether `done` became true.
    fn until(
        &mut self,
        socket: &UdpSocket,
        timeout: Duration,
        mut done: impl FnMut(&Ground) -> bool,
    ) -> bool {
        socket
            .set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let deadline = Instant::now() + timeout;
        let mut buf = [0u8; 65_536];
        while Instant::now() < deadline {
            if done(self) {
                return true;
            }
            if let Ok(n) = socket.recv(&mut buf) {
                if let Some(a) = attitude(&buf[..n]) {
                    self.attitude.push(a);
                } else if let Ok((ack, _)) = decode_ack(&buf[..n]) {
                    self.acks.push(ack);
                }
            }
        }
        done(self)
    }

    fn ack_for(&self, seq: u16) -> Option<&TcAck> {
        self.acks.iter().find(|a| a.tc.seq_count == seq)
    }

    fn samples(&self) -> u64 {
        self.attitude.last().map_or(0, |a| a.samples_learned)
    }
}

fn scrape(port: u16) -> String {
    let mut stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    stream.write_all(b"GET /metrics HTTP/1.0\r\n\r\n").unwrap();
    let mut text = String::new();
    let _ = stream.read_to_string(&mut text);
    text
}

/// Scrape until `done` holds of the text (the endpoint renders every 100 ms), at most `within`;
/// the last text either way, for the assertion that follows to show.
fn scrape_until(port: u16, within: Duration, done: impl Fn(&str) -> bool) -> String {
    let deadline = Instant::now() + within;
    loop {
        let text = scrape(port);
        if done(&text) || Instant::now() > deadline {
            return text;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.trim().parse().ok())
}

/// (p50, p99) exposure latency, us, of every status line in a daemon log.
fn latencies(log: &Path) -> Vec<(u64, u64)> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    text.lines()
        .filter_map(|l| {
            let rest = l.split("latency p50 ").nth(1)?;
            let mut words = rest.split_whitespace();
            let p50 = words.next()?.parse().ok()?;
            let p99 = words.nth(2)?.parse().ok()?;
            Some((p50, p99))
        })
        .collect()
}

fn samples_in(checkpoint: &Path) -> u64 {
    let bytes = std::fs::read(checkpoint).unwrap();
    stu_hil::estimators::checkpoint::decode(checkpoint, &bytes)
        .unwrap()
        .samples_learned()
}

#[test]
fn telecommands_freeze_checkpoint_set_sigma_reset_and_are_acknowledged() {
    let v = vectors();
    let dir = scratch("daemon-telecommand");
    let (link, truth) = (dir.join("stu0"), dir.join("truth.csv"));
    let ref_port = free_port().to_string();
    let sim = Sim::spawn(&[
        "--uart",
        "pty",
        "--link",
        link.to_str().unwrap(),
        "--rate",
        "50",
        "--exposures",
        "4000",
        "--ref-udp",
        &ref_port,
        "--truth",
        truth.to_str().unwrap(),
    ]);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let (tc_port, metrics_port) = (free_port(), free_port());
    let checkpoint = dir.join("m.ckpt");
    let mut daemon = Daemon::run(
        &[
            "--device".into(),
            link.display().to_string(),
            "--reference-listen".into(),
            format!("127.0.0.1:{ref_port}"),
            "--udp".into(),
            ground.local_addr().unwrap().to_string(),
            "--checkpoint".into(),
            checkpoint.display().to_string(),
            "--checkpoint-every".into(),
            "3600".into(),
            "--set".into(),
            format!("telecommand.listen=\"127.0.0.1:{tc_port}\""),
            "--set".into(),
            "telecommand.max_per_s=3".into(),
            "--set".into(),
            format!("status.metrics_listen=\"127.0.0.1:{metrics_port}\""),
        ],
        None,
    );
    let ops = UdpSocket::bind("127.0.0.1:0").unwrap();
    let send = |name: &str| {
        ops.send_to(&golden(&v, name), ("127.0.0.1", tc_port))
            .unwrap();
    };
    let mut g = Ground::default();
    let wait = Duration::from_secs(20);
    assert!(g.until(&ground, wait, |g| g.samples() > 300), "no learning");

    // FREEZE (seq 0): acknowledged, frozen within 3 attitude packets, samples stop growing.
    send("freeze");
    assert!(g.until(&ground, wait, |g| g.ack_for(0).is_some()), "no ack");
    let ack = *g.ack_for(0).unwrap();
    assert_eq!((ack.command_code, ack.rejected), (1, None));
    let at_ack = g.attitude.len();
    assert!(g.until(&ground, wait, |g| g.attitude.len() > at_ack + 40));
    let after = &g.attitude[at_ack..];
    assert!(
        after[2..].iter().all(|a| a.frozen),
        "not frozen after 3 packets"
    );
    let frozen_at = after[2].samples_learned;
    assert!(after[2..].iter().all(|a| a.samples_learned == frozen_at));

    // SIGUSR2 still unfreezes; FREEZE's counterpart UNFREEZE (seq 1) is acknowledged too.
    daemon.signal(libc::SIGUSR2);
    assert!(g.until(&ground, wait, |g| g.samples() > frozen_at + 100));
    send("unfreeze");
    assert!(g.until(&ground, wait, |g| g.ack_for(1).is_some()));
    assert_eq!(g.ack_for(1).unwrap().rejected, None);

    // CHECKPOINT_NOW (seq 2): acknowledged once written.
    let before = g.samples();
    send("checkpoint_now");
    assert!(g.until(&ground, wait, |g| g.ack_for(2).is_some()));
    assert_eq!(g.ack_for(2).unwrap().rejected, None);
    assert!(samples_in(&checkpoint) >= before);

    // SET_SIGMA fixed 12.5 px (seq 4).
    send("set_sigma_fixed");
    assert!(g.until(&ground, wait, |g| g.ack_for(4).is_some()));
    assert_eq!(g.ack_for(4).unwrap().rejected, None);
    let text = scrape_until(metrics_port, wait, |t| {
        metric(t, "stu_hil_sigma_px") == Some(12.5)
    });
    assert_eq!(metric(&text, "stu_hil_sigma_px"), Some(12.5), "{text}");

    // RESET_MODEL (seq 3): the old model survives as a backup, the new one starts from zero.
    // The rate limit is a token bucket: waiting for it to refill is waiting for time itself.
    std::thread::sleep(Duration::from_millis(400));
    let before = g.samples();
    send("reset_model");
    assert!(g.until(&ground, wait, |g| g.ack_for(3).is_some()));
    assert_eq!(g.ack_for(3).unwrap().rejected, None);
    let n = g.attitude.len();
    assert!(g.until(&ground, wait, |g| g.attitude.len() > n + 5));
    assert!(g.attitude[n + 2].samples_learned < before / 2);
    let backup = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .find(|e| e.file_name().to_string_lossy().contains(".before-reset-"))
        .expect("a backup of the reset model")
        .path();
    assert!(samples_in(&backup) >= before);

    // A bad PEC (seq 9) is acknowledged as rejected with its reason (after the rate limit's
    // bucket refills: time itself).
    std::thread::sleep(Duration::from_millis(700));
    send("bad_crc");
    assert!(g.until(&ground, wait, |g| g.ack_for(9).is_some()));
    assert_eq!(g.ack_for(9).unwrap().rejected, Some(TcReason::BadCrc));

    // A source off the allowlist (loopback 127.0.0.2) gets nothing; it is counted.
    let stranger = UdpSocket::bind("127.0.0.2:0").unwrap();
    stranger
        .send_to(&golden(&v, "freeze_last_seq"), ("127.0.0.1", tc_port))
        .unwrap();
    assert!(!g.until(&ground, Duration::from_secs(1), |g| g
        .ack_for(16383)
        .is_some()));

    // A burst above 3/s from a full bucket (a second's refill): at least three of eight are
    // rate_limited.
    std::thread::sleep(Duration::from_millis(1100));
    for _ in 0..8 {
        send("set_sigma_auto");
    }
    let limited = |g: &Ground| {
        g.acks
            .iter()
            .filter(|a| a.rejected == Some(TcReason::RateLimited))
            .count()
    };
    assert!(g.until(&ground, wait, |g| g.acks.len() >= 12 && limited(g) >= 3));
    let dropped = "stu_hil_telecommands_total{outcome=\"dropped_not_allowed\"}";
    let rate_limited = "stu_hil_telecommands_total{outcome=\"rate_limited\"}";
    let accepted = "stu_hil_telecommands_total{outcome=\"accepted\"}";
    let text = scrape_until(metrics_port, wait, |t| {
        metric(t, dropped) == Some(1.0)
            && metric(t, rate_limited) >= Some(3.0)
            && metric(t, accepted) >= Some(6.0)
    });
    assert_eq!(metric(&text, dropped), Some(1.0), "{text}");
    assert!(metric(&text, rate_limited) >= Some(3.0), "{text}");
    assert!(metric(&text, accepted) >= Some(6.0), "{text}");

    daemon.signal(libc::SIGTERM);
    assert!(daemon.wait(Duration::from_secs(10)));
    drop(sim);
    let _ = std::fs::remove_dir_all(&dir);
}

/// An emulator on a pty at `rate` Hz and a daemon learning from it, with telecommands on a free
/// port, metrics on another and its log at info level in `DIR/daemon.log`.
struct Bench {
    dir: std::path::PathBuf,
    _sim: Sim,
    daemon: Daemon,
    ground: UdpSocket,
    tc_port: u16,
    metrics_port: u16,
}

impl Bench {
    fn start(name: &str, rate: &str, extra: &[String]) -> Bench {
        let dir = scratch(name);
        let (link, truth) = (dir.join("stu0"), dir.join("truth.csv"));
        let ref_port = free_port().to_string();
        let sim = Sim::spawn(&[
            "--uart",
            "pty",
            "--link",
            link.to_str().unwrap(),
            "--rate",
            rate,
            "--exposures",
            "100000",
            "--ref-udp",
            &ref_port,
            "--truth",
            truth.to_str().unwrap(),
        ]);
        sim.wait_line("stu-sim: link", Duration::from_secs(20));
        let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
        let (tc_port, metrics_port) = (free_port(), free_port());
        let mut args = vec![
            "--device".into(),
            link.display().to_string(),
            "--reference-listen".into(),
            format!("127.0.0.1:{ref_port}"),
            "--udp".into(),
            ground.local_addr().unwrap().to_string(),
            "--checkpoint".into(),
            dir.join("m.ckpt").display().to_string(),
            "--checkpoint-every".into(),
            "3600".into(),
            "--set".into(),
            format!("telecommand.listen=\"127.0.0.1:{tc_port}\""),
            "--set".into(),
            format!("status.metrics_listen=\"127.0.0.1:{metrics_port}\""),
        ];
        args.extend_from_slice(extra);
        let daemon = Daemon::run(&args, Some(&dir.join("daemon.log")));
        Bench {
            dir,
            _sim: sim,
            daemon,
            ground,
            tc_port,
            metrics_port,
        }
    }

    fn stop(mut self) {
        self.daemon.signal(libc::SIGTERM);
        assert!(self.daemon.wait(Duration::from_secs(20)), "no exit");
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// The golden `set_sigma_fixed` with another sigma (ICD-OUT §5.2: f64 big-endian at offset 2 of
/// the command, §2.3's CRC-16 over every byte before the PEC) and sequence count.
fn set_sigma_fixed(v: &Value, sigma_px: f64, seq: u16) -> Vec<u8> {
    let mut p = golden(v, "set_sigma_fixed");
    p[2..4].copy_from_slice(&(0xC000 | seq).to_be_bytes());
    p[8..16].copy_from_slice(&sigma_px.to_be_bytes());
    let n = p.len();
    let pec = CRC16.checksum(&p[..n - 2]);
    p[n - 2..].copy_from_slice(&pec.to_be_bytes());
    p
}

#[test]
fn three_resets_within_a_second_each_keep_their_own_loadable_backup() {
    let v = vectors();
    let bench = Bench::start("tc-resets", "50", &[]);
    let ops = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut g = Ground::default();
    let wait = Duration::from_secs(20);
    assert!(
        g.until(&bench.ground, wait, |g| g.samples() > 500),
        "no learning"
    );
    let before = g.samples();
    for _ in 0..3 {
        ops.send_to(&golden(&v, "reset_model"), ("127.0.0.1", bench.tc_port))
            .unwrap();
        std::thread::sleep(Duration::from_millis(150));
    }
    let resets = |g: &Ground| g.acks.iter().filter(|a| a.command_code == 4).count();
    assert!(
        g.until(&bench.ground, wait, |g| resets(g) == 3),
        "not 3 acks"
    );
    let accepted = g
        .acks
        .iter()
        .filter(|a| a.command_code == 4 && a.rejected.is_none())
        .count();
    assert_eq!(accepted, 3, "{:?}", g.acks);
    // Every reset kept its own backup, none overwritten, each loads with `model inspect`.
    let backups: Vec<_> = std::fs::read_dir(&bench.dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            name.contains(".before-reset-") && !name.ends_with(".tmp")
        })
        .collect();
    assert_eq!(backups.len(), 3, "{backups:?}");
    let most = backups.iter().map(|b| samples_in(b)).max().unwrap();
    assert!(
        most >= before,
        "the model learned before the resets is lost"
    );
    for b in &backups {
        let inspect = std::process::Command::new(env!("CARGO_BIN_EXE_stu-hil"))
            .args(["model", "inspect"])
            .arg(b)
            .output()
            .unwrap();
        assert!(inspect.status.success(), "model inspect {}", b.display());
    }
    bench.stop();
}

#[test]
fn set_sigma_outside_the_configured_range_is_rejected_and_sigma_kept() {
    let v = vectors();
    let bench = Bench::start("tc-sigma-range", "20", &[s("--sigma"), s("12.5")]);
    let ops = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut g = Ground::default();
    let wait = Duration::from_secs(20);
    assert!(
        g.until(&bench.ground, wait, |g| g.samples() > 100),
        "no learning"
    );
    // The configuration's range (`model.sigma`: 0.1 to 10 000 px) bounds the telecommand too.
    let cases = [
        (1e-9, false),
        (1e-300, false),
        (5e-324, false),
        (0.099, false),
        (10_000.5, false),
        (1e9, false),
        (1e308, false),
        (10_000.0, true),
        (0.1, true),
    ];
    for (i, (sigma, _)) in cases.iter().enumerate() {
        let seq = 100 + i as u16;
        ops.send_to(
            &set_sigma_fixed(&v, *sigma, seq),
            ("127.0.0.1", bench.tc_port),
        )
        .unwrap();
        assert!(g.until(&bench.ground, wait, |g| g.ack_for(seq).is_some()));
        std::thread::sleep(Duration::from_millis(250));
    }
    for (i, (sigma, ok)) in cases.iter().enumerate() {
        let ack = g.ack_for(100 + i as u16).unwrap();
        let want = (!ok).then_some(TcReason::InvalidArgument);
        assert_eq!(ack.rejected, want, "sigma {sigma:e} px");
    }
    let text = scrape_until(bench.metrics_port, wait, |t| {
        metric(t, "stu_hil_sigma_px") == Some(0.1)
    });
    assert_eq!(metric(&text, "stu_hil_sigma_px"), Some(0.1), "{text}");
    bench.stop();
}

#[test]
fn a_flood_of_bad_telecommands_starves_no_real_one_and_floods_neither_acks_nor_log() {
    let v = vectors();
    let bench = Bench::start("tc-flood", "20", &[]);
    let mut g = Ground::default();
    let wait = Duration::from_secs(20);
    assert!(
        g.until(&bench.ground, wait, |g| !g.attitude.is_empty()),
        "no output"
    );
    let tc_port = bench.tc_port;
    let flood = |from: &'static str, total: usize| {
        let junk = golden(&v, "bad_crc");
        std::thread::spawn(move || {
            let socket = UdpSocket::bind(from).unwrap();
            for i in 0..total {
                let _ = socket.send_to(&junk, ("127.0.0.1", tc_port));
                // About 5 000 a second: within what the receiver drains on a loaded machine
                // (the kernel drops what a full socket buffer cannot hold, real or not).
                if i % 125 == 124 {
                    std::thread::sleep(Duration::from_millis(25));
                }
            }
        })
    };
    let allowed = flood("127.0.0.1:0", 12_500);
    let stranger = flood("127.0.0.2:0", 5_000);
    let unfreeze = golden(&v, "unfreeze");
    let real = std::thread::spawn(move || {
        let ops = UdpSocket::bind("127.0.0.1:0").unwrap();
        for _ in 0..8 {
            std::thread::sleep(Duration::from_millis(300));
            ops.send_to(&unfreeze, ("127.0.0.1", tc_port)).unwrap();
        }
    });
    let executed = |g: &Ground| {
        g.acks
            .iter()
            .filter(|a| a.command_code == 2 && a.rejected.is_none())
            .count()
    };
    g.until(&bench.ground, Duration::from_secs(8), |g| executed(g) == 8);
    real.join().unwrap();
    allowed.join().unwrap();
    stranger.join().unwrap();
    assert_eq!(executed(&g), 8, "real commands starved by junk");
    // Rejections are acknowledged a few per second, not one per datagram.
    let rejections = g.acks.iter().filter(|a| a.rejected.is_some()).count();
    assert!(rejections <= 200, "{rejections} rejection acknowledgements");
    let bad_crc_name = "stu_hil_telecommands_total{outcome=\"bad_crc\"}";
    let text = scrape_until(bench.metrics_port, wait, |t| {
        metric(t, bad_crc_name) > Some(5_000.0)
    });
    let bad_crc = metric(&text, bad_crc_name);
    assert!(bad_crc > Some(5_000.0), "junk not counted: {text}");
    let log = std::fs::read_to_string(bench.dir.join("daemon.log")).unwrap();
    let lines = log.lines().filter(|l| l.contains("telecommand")).count();
    eprintln!(
        "{} real commands executed; {rejections} rejection acknowledgements; {bad_crc:?} bad_crc counted; {lines} log lines, log {} bytes",
        executed(&g),
        log.len()
    );
    assert!(lines <= 100, "{lines} log lines about telecommands");
    bench.stop();
}

#[test]
fn checkpoint_now_at_the_rate_limit_does_not_stall_the_attitude_stream() {
    let v = vectors();
    // A model of 11 x 64 x 64 nodes: a checkpoint of about 5 MB, requested at 5/s (the limit).
    let bench = Bench::start(
        "tc-checkpoint-stall",
        "50",
        &[
            s("--set"),
            s("model.grid_step_px=8.0"),
            s("--set"),
            s("model.ccd_temp_axis={ min = -10.0, max = 10.0, nodes = 11 }"),
            s("--set"),
            s("model.ccd_px_per_c=10.0"),
            s("--status-every"),
            s("1"),
        ],
    );
    let log = bench.dir.join("daemon.log");
    let ops = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut g = Ground::default();
    let wait = Duration::from_secs(20);
    assert!(
        g.until(&bench.ground, wait, |g| g.attitude.len() > 20),
        "no output"
    );
    bench
        .ground
        .set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut arrivals = Vec::new();
    let mut buf = [0u8; 65_536];
    let status_before = latencies(&log).len();
    let start = Instant::now();
    let mut sent = 0;
    while start.elapsed() < Duration::from_secs(5) {
        if start.elapsed() >= Duration::from_millis(200 * sent) {
            ops.send_to(&golden(&v, "checkpoint_now"), ("127.0.0.1", bench.tc_port))
                .unwrap();
            sent += 1;
        }
        if let Ok(n) = bench.ground.recv(&mut buf) {
            if attitude(&buf[..n]).is_some() {
                arrivals.push(Instant::now());
            } else if let Ok((ack, _)) = decode_ack(&buf[..n]) {
                g.acks.push(ack);
            }
        }
    }
    let gaps: Vec<Duration> = arrivals.windows(2).map(|w| w[1] - w[0]).collect();
    let worst = gaps.iter().max().copied().unwrap_or_default();
    // The status lines of whole seconds within the requests (the first may have begun before).
    let during: Vec<(u64, u64)> = latencies(&log)
        .into_iter()
        .skip(status_before + 1)
        .collect();
    let size = std::fs::metadata(bench.dir.join("m.ckpt")).map_or(0, |m| m.len());
    eprintln!(
        "checkpoint {size} bytes; worst attitude gap {worst:?}; latency p50/p99 us {during:?}"
    );
    assert!(during.len() >= 3, "{during:?}");
    let mut p99: Vec<u64> = during.iter().map(|l| l.1).collect();
    p99.sort_unstable();
    // An exposure goes out within a millisecond on an idle loop, and a 5 MB write awaited on
    // it takes tens of ms; generous for a loaded machine (the 2 cores shared with other work).
    assert!(
        p99[p99.len() / 2] < 25_000,
        "exposure latency p99 {p99:?} us"
    );
    // 50 Hz: 20 ms apart.
    assert!(worst < Duration::from_millis(150), "attitude gap {worst:?}");
    let done = |g: &Ground| g.acks.iter().filter(|a| a.command_code == 3).count();
    assert!(g.until(&bench.ground, wait, |g| done(g) as u64 == sent));
    assert!(g.acks.iter().all(|a| a.rejected.is_none()), "{:?}", g.acks);
    assert!(samples_in(&bench.dir.join("m.ckpt")) > 0);
    bench.stop();
}
