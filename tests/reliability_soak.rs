//! A simulated day (docs/running.md, "What it survives"): 24 h of 10 Hz exposures (864 000)
//! recorded by `stu-sim --out-file`, replayed as fast as it goes through a `stu-hil run` child
//! process learning from its own solution (the full tier); the fast tier replays 3 h.
//!
//! Held: the daemon process's resident set (`VmRSS` of `/proc/<child pid>/status`) at the end
//! is at most 10% above what it was after the first simulated hour; every exposure comes out; the
//! samples learned and sigma are sane. Progress is read from the daemon's own metrics endpoint
//! (`status.metrics_listen`, rendered every 100 ms) while `/proc` is sampled, so each resident
//! set reading is tied to a simulated time. The resident set and its peak (`VmHWM`) are also
//! reported against the size of the recording: a replay that holds the whole file in memory
//! shows a ratio above 1 after the first hour and at the peak.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::Daemon;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Exposures in a simulated hour at 10 Hz.
const FIRST_HOUR: u64 = 36_000;

/// `VmRSS` (or another `Vm*` line) of a process, in kB.
fn proc_status_kb(pid: u32, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = text.lines().find(|l| l.starts_with(key))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// One scrape of the daemon's metrics endpoint: the value of each `stu_hil_*` sample line.
fn scrape(port: u16) -> Option<std::collections::HashMap<String, f64>> {
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_millis(200)).ok()?;
    s.set_read_timeout(Some(Duration::from_millis(500))).ok()?;
    s.write_all(b"GET /metrics HTTP/1.0\r\n\r\n").ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    let body = text.split("\r\n\r\n").nth(1)?;
    Some(
        body.lines()
            .filter(|l| !l.starts_with('#'))
            .filter_map(|l| {
                let (k, v) = l.rsplit_once(' ')?;
                Some((k.to_string(), v.parse().ok()?))
            })
            .collect(),
    )
}

fn free_tcp_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A reading: exposures decoded (from the metrics), samples learned, sigma, and RSS in kB.
#[derive(Debug, Clone, Copy)]
struct Reading {
    exposures: u64,
    samples: u64,
    sigma_px: f64,
    rss_kb: u64,
    peak_kb: u64,
}

#[test]
#[ignore = "full tier: 864 000 exposures, about 2 minutes"]
fn a_simulated_day_at_10_hz_keeps_memory_flat() {
    soak(24);
}

#[test]
fn three_simulated_hours_at_10_hz_keep_memory_flat() {
    soak(3);
}

/// Replay `hours` of 10 Hz exposures and hold the resident set flat after the first hour.
fn soak(hours: u64) {
    let exposures = hours * FIRST_HOUR;
    let dir = std::env::temp_dir().join(format!(
        "stu-hil-reliab-soak-{hours}h-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("day.bin");
    let sim = Command::new(env!("CARGO_BIN_EXE_stu-sim"))
        .args(["--out-file", file.to_str().unwrap(), "--rate", "0"])
        .args([
            "--exposure-interval",
            "0.1",
            "--exposures",
            &exposures.to_string(),
        ])
        .args(["--seed", "24"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .output()
        .unwrap();
    assert!(sim.status.success());
    let done = format!("stu-sim: done exposures={exposures}");
    assert!(String::from_utf8_lossy(&sim.stdout).contains(&done));
    let file_kb = std::fs::metadata(&file).unwrap().len() / 1024;

    let port = free_tcp_port();
    // A loopback sink for the CCSDS output that never reads (the kernel drops what overflows).
    let sink = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let log = dir.join("daemon.log");
    let args: Vec<String> = [
        "--input",
        "replay",
        "--replay",
        file.to_str().unwrap(),
        "--replay-pace",
        "fast",
        "--learning",
        "self",
        "--no-checkpoint",
        // A status line every 100 ms tick: the per-interval latency and residual lists then
        // hold what one interval of a real-time run holds (a 10 s interval at 10 Hz is 100
        // exposures), not the 10^5 a 5 s interval of a replay 4 000 times faster would.
        "--status-every",
        "0.1",
        "--set",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([
        format!("status.metrics_listen=\"127.0.0.1:{port}\""),
        // The GRNN pinned: under the default `auto` the ranking picks the lattice GP on this
        // run, and a replay refreshes in step (every 300 samples, 20-40 ms of conjugate
        // gradients each), so the day's 1.5e7 samples would take tens of minutes of refreshes
        // (measured: 577 000 of the 864 000 exposures in the 300 s deadline). Memory is what is held here,
        // and the lattice GP's state is the lattice's size whatever was learned.
        "--set".to_string(),
        "model.estimator=\"grnn\"".to_string(),
        "--udp".to_string(),
        sink.local_addr().unwrap().to_string(),
    ])
    .collect();
    let mut daemon = Daemon::run(&args, Some(&log));
    let pid = daemon.0.id();

    // Sample /proc and the metrics together until the child exits (bounded).
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut readings: Vec<Reading> = Vec::new();
    let mut exited = None;
    while Instant::now() < deadline {
        if let Ok(Some(status)) = daemon.0.try_wait() {
            exited = Some(status);
            break;
        }
        let rss_before = proc_status_kb(pid, "VmRSS:");
        let metrics = scrape(port);
        let rss_after = proc_status_kb(pid, "VmRSS:");
        if let (Some(a), Some(m), Some(b)) = (rss_before, metrics, rss_after) {
            let get = |k: &str| m.get(k).copied().unwrap_or(f64::NAN);
            readings.push(Reading {
                exposures: get("stu_hil_exposures_in_total") as u64,
                samples: get("stu_hil_samples_learned") as u64,
                sigma_px: get("stu_hil_sigma_px"),
                rss_kb: a.max(b),
                peak_kb: proc_status_kb(pid, "VmHWM:").unwrap_or(0),
            });
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let status = exited.expect("the replay finished within 300 s");
    let log_text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.success(), "daemon failed: {log_text}");
    let stopped = format!("stopped after {exposures} exposures");
    assert!(
        log_text.contains(&stopped),
        "not every exposure decoded:\n{log_text}"
    );

    let first_hour = readings
        .iter()
        .find(|r| r.exposures >= FIRST_HOUR)
        .copied()
        .expect("a reading after the first simulated hour");
    let end = readings
        .iter()
        .rev()
        .find(|r| r.exposures > 0)
        .copied()
        .expect("a reading");
    assert!(
        first_hour.exposures < 2 * FIRST_HOUR,
        "the first-hour reading came late: {first_hour:?}"
    );
    assert!(
        end.exposures * 100 >= exposures * 98,
        "the last reading came early: {end:?}"
    );
    let ratio = end.rss_kb as f64 / first_hour.rss_kb as f64;
    println!(
        "{hours} h at 10 Hz ({exposures} exposures, {file_kb} kB recording), {} readings: RSS after \
         hour 1 ({} exposures in) {} kB, at the end ({} in) {} kB, ratio {ratio:.3}; RSS / \
         file size {:.2} then {:.2}, peak (VmHWM) {:.2}; samples learned {}, sigma {:.1} px",
        readings.len(),
        first_hour.exposures,
        first_hour.rss_kb,
        end.exposures,
        end.rss_kb,
        first_hour.rss_kb as f64 / file_kb as f64,
        end.rss_kb as f64 / file_kb as f64,
        end.peak_kb as f64 / file_kb as f64,
        end.samples,
        end.sigma_px,
    );
    // The path over the replay, every two simulated hours, for the report.
    let path: Vec<String> = (1..=hours / 2)
        .filter_map(|h| {
            let at = h * 2 * FIRST_HOUR;
            readings
                .iter()
                .find(|r| r.exposures >= at)
                .map(|r| format!("{}h {} kB", 2 * h, r.rss_kb))
        })
        .collect();
    println!("RSS over the replay: {}", path.join(", "));
    // Growth is what a leak shows. A fall is not one: a replay that reads its whole file frees
    // it when the read ends, before the last exposures leave the channel.
    assert!(
        ratio <= 1.1,
        "RSS {} kB at the end vs {} kB after the first hour",
        end.rss_kb,
        first_hour.rss_kb
    );
    // Samples: the emulator's default field holds about 12 stars at V <= 6.5; learning from the
    // daemon's own solution keeps most of them, never more than the wire's 64 a frame.
    assert!(
        end.samples >= 5 * end.exposures && end.samples <= 64 * end.exposures,
        "samples learned {} after {} exposures",
        end.samples,
        end.exposures
    );
    let monotonic = readings
        .windows(2)
        .all(|w| w[1].samples >= w[0].samples && w[1].exposures >= w[0].exposures);
    assert!(monotonic, "counters went backwards");
    // Sigma: finite, never below the floor of 1.5 grid steps (8 px grid), never above the
    // initial 200 px.
    assert!(
        end.sigma_px.is_finite() && (12.0 - 1e-9..=200.0).contains(&end.sigma_px),
        "sigma {} px",
        end.sigma_px
    );
    let _ = std::fs::remove_dir_all(&dir);
}
