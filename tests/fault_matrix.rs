//! The daemon's invariants across a matrix of scenes and live estimators: the emulator on a
//! pty with its reference feed (external learning), seeds 1 and 11, misidentification 0.05 and
//! 0.4, stars to V 5 and V 6.5, and each of `grnn`, `local-linear`, `lattice-gp` and `auto`.
//! In every run:
//! - the daemon exits, successfully, within 5 s of SIGTERM (a test bound on a shared machine;
//!   the daemon's own shutdown waits at most 0.5 s for a job and 1 s for its final refresh);
//! - lattices keep being installed while the link carries exposures: no status line (every
//!   second) shows a served lattice older than [`MAX_LATTICE_AGE_S`];
//! - no output holds a non-finite value: every number of `corrected.csv` and
//!   `corrected_attitude.csv`, and of every attitude and centroid packet on the ground port.
//!
//! Each run plays 1 500 exposures at 100/s (the hang this guards against began near exposure
//! 760). The default `cargo test` runs two corners of the matrix; the whole matrix (32 runs, one
//! at a time, about 10 minutes) is the full tier:
//! `cargo test --release --test fault_matrix -- --ignored`.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::{s, UartRig};
use sim_support::scratch;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use stu_protocols::ccsds::{decode_packet, Packet};

/// The oldest a served lattice may be while exposures flow, s: a job is at most a few seconds
/// (a hyperparameter fit, loaded), the throttle adds at most half a second.
const MAX_LATTICE_AGE_S: f64 = 10.0;

/// A stopped daemon must be gone this soon after SIGTERM.
const STOP_BOUND: Duration = Duration::from_secs(5);

#[derive(Debug, Clone, Copy)]
struct Case {
    seed: u64,
    misid_rate: f64,
    vmag_max: f64,
    estimator: &'static str,
}

/// What one run showed.
#[derive(Debug, Default)]
struct Outcome {
    stopped_in: Option<Duration>,
    exit_ok: bool,
    /// Status lines while exposures flowed, and the oldest lattice age among them.
    flowing_status_lines: usize,
    oldest_lattice_s: f64,
    installs: (u64, u64),
    /// Numbers read from the logs and packets, and how many were not finite.
    numbers: usize,
    non_finite: Vec<String>,
    packets: usize,
    /// The run's files (removed once its invariants hold).
    dir: std::path::PathBuf,
}

/// The count after `label` in a status line.
fn after(line: &str, label: &str) -> Option<f64> {
    line.split(label)
        .nth(1)?
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .next()?
        .parse()
        .ok()
}

/// Every field of a CSV file that is meant to be a number (not a header or a word) must be
/// finite.
fn check_csv(path: &Path, out: &mut Outcome) {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    for (row, line) in text.lines().enumerate().skip(1) {
        for field in line.split(',') {
            let lower = field.to_ascii_lowercase();
            if lower.contains("nan") || lower.contains("inf") {
                out.non_finite
                    .push(format!("{}:{}: {line}", path.display(), row + 1));
            } else if field.parse::<f64>().is_ok() {
                out.numbers += 1;
            }
        }
    }
}

/// Every number of an attitude, centroid or housekeeping packet must be finite.
fn check_packet(bytes: &[u8], out: &mut Outcome) {
    let numbers: Vec<f64> = match decode_packet(bytes) {
        Ok((Packet::AttitudeV2(a), _)) => a
            .q_stu_icrs
            .iter()
            .chain(&a.q_body_icrs)
            .chain(&a.sigma_arcsec)
            .chain(&a.correlations)
            .copied()
            .chain([a.residual_rms_arcsec, a.statistic])
            .collect(),
        Ok((Packet::Attitude(a), _)) => a
            .q_stu_icrs
            .iter()
            .chain(&a.q_body_icrs)
            .copied()
            .chain([a.residual_rms_arcsec])
            .collect(),
        Ok((Packet::Housekeeping(h), _)) => h
            .rigid_arcsec
            .iter()
            .copied()
            .chain([h.lattice_age_s])
            .collect(),
        Ok((Packet::Centroids(c), _)) => c
            .stars
            .iter()
            .flat_map(|s| [s.x_meas_px, s.y_meas_px, s.x_corr_px, s.y_corr_px])
            .collect(),
        _ => return,
    };
    out.packets += 1;
    out.numbers += numbers.len();
    if numbers.iter().any(|v| !v.is_finite()) {
        out.non_finite.push(format!("packet {numbers:?}"));
    }
}

fn run(case: Case, rate: u32, exposures: u32) -> Outcome {
    let name = format!(
        "matrix-{}-{}-{}-{}",
        case.seed, case.misid_rate, case.vmag_max, case.estimator
    );
    let dir = scratch(&name);
    let (truth, log, logs) = (
        dir.join("truth.csv"),
        dir.join("daemon.log"),
        dir.join("logs"),
    );
    let (rate_s, n_s, seed_s) = (
        rate.to_string(),
        exposures.to_string(),
        case.seed.to_string(),
    );
    let (misid_s, vmag_s) = (case.misid_rate.to_string(), case.vmag_max.to_string());
    let rig = UartRig::start(
        &dir,
        &truth,
        &[
            "--rate",
            &rate_s,
            "--exposures",
            &n_s,
            "--seed",
            &seed_s,
            "--misid-rate",
            &misid_s,
            "--vmag-max",
            &vmag_s,
        ],
    );
    let ground = rig.ground.try_clone().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let listener = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            ground
                .set_read_timeout(Some(Duration::from_millis(100)))
                .unwrap();
            let mut out = Outcome::default();
            let mut buf = [0u8; 4096];
            // Bounded: the test stops it, and it stops by itself after 10 minutes.
            let deadline = Instant::now() + Duration::from_secs(600);
            while !stop.load(Ordering::SeqCst) && Instant::now() < deadline {
                if let Ok(n) = ground.recv(&mut buf) {
                    check_packet(&buf[..n], &mut out);
                }
            }
            out
        })
    };
    let mut daemon = rig
        .daemon()
        .args(&[
            s("--learning"),
            s("external"),
            s("--no-checkpoint"),
            s("--status-every"),
            s("1"),
            s("--set"),
            format!("model.estimator=\"{}\"", case.estimator),
        ])
        .path_arg("--log-dir", &logs)
        .log(&log, "info")
        .spawn();
    let play =
        Duration::from_secs_f64(f64::from(exposures) / f64::from(rate)) + Duration::from_secs(60);
    assert!(rig.sim.wait(play), "{name}: the emulator failed");
    // One more status line after the link went quiet, then stop.
    std::thread::sleep(Duration::from_millis(1500));
    daemon.signal(libc::SIGTERM);
    let t0 = Instant::now();
    let exit_ok = daemon.wait(Duration::from_secs(60));
    let stopped_in = t0.elapsed();
    stop.store(true, Ordering::SeqCst);
    let mut out = listener.join().unwrap();
    out.exit_ok = exit_ok;
    out.stopped_in = Some(stopped_in);
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let mut first_installs = None;
    for line in text.lines().filter(|l| l.contains("status:")) {
        let installs = after(line, "lattice installs ").unwrap_or(0.0) as u64;
        first_installs.get_or_insert(installs);
        out.installs = (first_installs.unwrap_or(0), installs);
        // `exposures in N out M (R/s)`: the first parenthesis holds the rate.
        let flowing = line.contains("link up") && after(line, " (").is_some_and(|r| r > 0.0);
        if flowing && after(line, "learned ").unwrap_or(0.0) > 0.0 {
            out.flowing_status_lines += 1;
            if let Some(age) = after(line, " age ") {
                out.oldest_lattice_s = out.oldest_lattice_s.max(age);
            }
        }
    }
    check_csv(&logs.join("corrected.csv"), &mut out);
    check_csv(&logs.join("corrected_attitude.csv"), &mut out);
    eprintln!(
        "{name}: stopped in {:.2} s (ok {}), {} status lines while flowing, oldest lattice {:.1} s, installs {} -> {}, {} numbers and {} packets checked, {} non-finite",
        stopped_in.as_secs_f64(),
        out.exit_ok,
        out.flowing_status_lines,
        out.oldest_lattice_s,
        out.installs.0,
        out.installs.1,
        out.numbers,
        out.packets,
        out.non_finite.len()
    );
    out.dir = dir;
    out
}

/// Hold one run's invariants.
fn hold(case: Case, out: &Outcome) {
    let stopped = out.stopped_in.unwrap_or(Duration::MAX);
    assert!(
        out.exit_ok && stopped <= STOP_BOUND,
        "{case:?}: exit ok {}, {:.2} s after SIGTERM",
        out.exit_ok,
        stopped.as_secs_f64()
    );
    assert!(out.flowing_status_lines >= 5, "{case:?}: {out:?}");
    assert!(
        out.oldest_lattice_s <= MAX_LATTICE_AGE_S,
        "{case:?}: a lattice {:.1} s old served while exposures flowed",
        out.oldest_lattice_s
    );
    assert!(
        out.installs.1 > out.installs.0,
        "{case:?}: no install: {out:?}"
    );
    assert!(out.numbers > 1000 && out.packets > 100, "{case:?}: {out:?}");
    assert!(
        out.non_finite.is_empty(),
        "{case:?}: non-finite output: {:?}",
        &out.non_finite[..out.non_finite.len().min(5)]
    );
    let _ = std::fs::remove_dir_all(&out.dir);
}

#[test]
fn two_corners_of_the_fault_matrix_stop_promptly_keep_refreshing_and_emit_only_finite_values() {
    for case in [
        Case {
            seed: 11,
            misid_rate: 0.4,
            vmag_max: 5.0,
            estimator: "auto",
        },
        Case {
            seed: 1,
            misid_rate: 0.05,
            vmag_max: 6.5,
            estimator: "lattice-gp",
        },
    ] {
        hold(case, &run(case, 100, 1500));
    }
}

#[test]
#[ignore = "full tier: 32 runs of 1 500 exposures at 100/s, about 10 minutes"]
fn the_whole_fault_matrix_stops_promptly_keeps_refreshing_and_emits_only_finite_values() {
    let mut cases = Vec::new();
    for seed in [1, 11] {
        for misid_rate in [0.05, 0.4] {
            for vmag_max in [5.0, 6.5] {
                for estimator in ["grnn", "local-linear", "lattice-gp", "auto"] {
                    cases.push(Case {
                        seed,
                        misid_rate,
                        vmag_max,
                        estimator,
                    });
                }
            }
        }
    }
    // One at a time: a lattice GP fit takes most of a core, and the lattice age is held.
    let outcomes: Vec<(Case, Outcome)> = cases.iter().map(|c| (*c, run(*c, 100, 1500))).collect();
    for (case, out) in &outcomes {
        hold(*case, out);
    }
    let slowest = outcomes
        .iter()
        .filter_map(|(_, o)| o.stopped_in)
        .max()
        .unwrap_or_default();
    eprintln!(
        "{} runs: slowest stop {:.2} s after SIGTERM",
        outcomes.len(),
        slowest.as_secs_f64()
    );
}
