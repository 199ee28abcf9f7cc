//! Output a flight computer can trust (issue 8): no attitude is flagged valid that its own
//! covariance does not vouch for, and honest exposures stay valid. Scored against the
//! emulator's truth CSV: the error `e` of each attitude against the true `q_stu_icrs`, and its
//! Mahalanobis distance `e^T P^-1 e` under the covariance `P` the daemon reported in its
//! corrected log (`csv-formats.md` section 6; `icd-output.md` section 3.1 "Validity").
//!
//! The misidentification runs and the clean run go over a pty with external learning, as on the
//! bench (the scenes: `--exposure-interval 0.02` as at its 50 Hz, here sent at 250 Hz);
//! the clean run also holds the UDP packets to the log. The shifted-id and mirrored fields are
//! recorded with `stu-sim --out-file` and replayed through `stu-hil run --replay ... fast`
//! (replay has no reference feed, so those learn nothing: no attitude may be valid anyway).

mod daemon_support;
mod sim_support;

use daemon_support::{free_port, Daemon};
use nalgebra::Matrix3;
use sim_support::*;
use std::collections::{BTreeMap, HashMap};
use std::net::UdpSocket;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use stu_hil::attitude::error_vector;
use stu_hil::geometry::quat_from_wxyz;
use stu_protocols::ccsds::{decode_packet, AttitudeV2Packet, Packet};

const ARCSEC: f64 = std::f64::consts::PI / 180.0 / 3600.0;

/// What one run's attitudes amount to against the truth.
#[derive(Debug, Default)]
struct Score {
    /// Exposures in both the log and the truth.
    exposures: usize,
    valid: usize,
    /// Valid attitudes whose error exceeds 120 arcsec (the count).
    valid_beyond_120_arcsec: usize,
    /// Valid attitudes with `e^T P^-1 e > 25`.
    valid_mahalanobis_over_25: usize,
    /// Exposures with at least 5 correctly identified stars, and how many of them are valid.
    five_good: usize,
    five_good_valid: usize,
    /// Mean `e^T P^-1 e` over the valid attitudes.
    mean_mahalanobis: f64,
    reasons: BTreeMap<String, usize>,
}

/// `P` from the log's sigmas (arcsec) and correlations.
fn covariance(r: &Row) -> Matrix3<f64> {
    let s = ["x", "y", "z"].map(|a| r.f(&format!("sigma_{a}_arcsec")) * ARCSEC);
    let (xy, xz, yz) = (r.f("corr_xy"), r.f("corr_xz"), r.f("corr_yz"));
    Matrix3::new(
        s[0] * s[0],
        xy * s[0] * s[1],
        xz * s[0] * s[2],
        xy * s[0] * s[1],
        s[1] * s[1],
        yz * s[1] * s[2],
        xz * s[0] * s[2],
        yz * s[1] * s[2],
        s[2] * s[2],
    )
}

fn score(truth: &Path, attitude_log: &Path) -> Score {
    let (_, truth_rows) = read_truth(truth);
    let mut q_true = HashMap::new();
    let mut good: HashMap<u64, usize> = HashMap::new();
    for r in &truth_rows {
        let k = r.u("exposure");
        q_true.insert(
            k,
            quat_from_wxyz(["w", "x", "y", "z"].map(|c| r.f(&format!("q_stu_icrs_{c}")))),
        );
        *good.entry(k).or_default() += usize::from(r.u("hip") == r.u("hip_reported"));
    }
    let (_, log) = read_truth(attitude_log);
    let mut s = Score::default();
    let mut sum_mahalanobis = 0.0;
    for r in &log {
        let k = r.u("exposure");
        let Some(truth_q) = q_true.get(&k) else {
            continue;
        };
        s.exposures += 1;
        *s.reasons.entry(r.s("reason").to_string()).or_default() += 1;
        let valid = r.u("valid") == 1;
        assert_eq!(valid, r.s("reason") == "valid", "exposure {k}");
        let five = good.get(&k).copied().unwrap_or(0) >= 5;
        s.five_good += usize::from(five);
        if !valid {
            continue;
        }
        s.valid += 1;
        s.five_good_valid += usize::from(five);
        let q = quat_from_wxyz(["w", "x", "y", "z"].map(|c| r.f(&format!("q_stu_icrs_{c}"))));
        let e = error_vector(&q, truth_q);
        if e.norm() > 120.0 * ARCSEC {
            s.valid_beyond_120_arcsec += 1;
        }
        let p_inv = covariance(r)
            .try_inverse()
            .unwrap_or_else(|| panic!("exposure {k}: a valid attitude with a singular P"));
        let m = (e.transpose() * p_inv * e)[0];
        sum_mahalanobis += m;
        s.valid_mahalanobis_over_25 += usize::from(m > 25.0);
    }
    s.mean_mahalanobis = sum_mahalanobis / s.valid.max(1) as f64;
    s
}

/// Record a run with `stu-sim --out-file` and replay it through the daemon as fast as it goes.
fn replay_run(name: &str, sim_args: &[&str]) -> Score {
    let dir = scratch(&format!("trust-{name}"));
    let (stream, truth) = (dir.join("stream.bin"), dir.join("truth.csv"));
    let status = Command::new(env!("CARGO_BIN_EXE_stu-sim"))
        .args(["--rate", "0", "--exposure-interval", "0.02"])
        .args(["--exposures", "1500"])
        .arg("--out-file")
        .arg(&stream)
        .arg("--truth")
        .arg(&truth)
        .args(sim_args)
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "{name}: stu-sim failed");
    let args: Vec<String> = [
        "--input",
        "replay",
        "--replay",
        stream.to_str().unwrap(),
        "--replay-pace",
        "fast",
        "--learning",
        "off",
        "--no-checkpoint",
        "--status-every",
        "0",
        "--udp",
        "127.0.0.1:9",
        "--log-dir",
        dir.to_str().unwrap(),
    ]
    .map(String::from)
    .to_vec();
    let mut daemon = Daemon::run(&args, None);
    assert!(
        daemon.wait(Duration::from_secs(60)),
        "{name}: replay did not end cleanly"
    );
    let s = score(&truth, &dir.join("corrected_attitude.csv"));
    eprintln!("{name}: {s:?}");
    let _ = std::fs::remove_dir_all(&dir);
    s
}

#[test]
fn misidentified_stars_never_make_a_wrong_attitude_valid() {
    for seed in ["1", "11"] {
        for rate in ["0.05", "0.4"] {
            let name = format!("misid-{rate}-seed-{seed}");
            let sim = [
                "--rate",
                "250",
                "--exposure-interval",
                "0.02",
                "--seed",
                seed,
                "--misid-rate",
                rate,
                "--vmag-max",
                "5.0",
            ];
            let (s, _) = pty_run(&name, &sim, 1500);
            assert!(
                s.exposures >= 1350,
                "{name}: {} exposures scored",
                s.exposures
            );
            assert_eq!(s.valid_mahalanobis_over_25, 0, "{name}: {s:?}");
            assert!(s.five_good >= 800, "{name}: {s:?}");
            assert!(
                s.five_good_valid * 10 >= s.five_good * 9,
                "{name}: {} of {} exposures with 5+ correct stars valid",
                s.five_good_valid,
                s.five_good
            );
        }
    }
}

#[test]
fn a_shifted_id_field_and_a_mirrored_field_are_never_valid() {
    for (name, args) in [
        ("shifted", vec!["--id-shift", "1"]),
        (
            "shifted-bright",
            vec!["--id-shift", "1", "--vmag-max", "5.0"],
        ),
        ("mirrored", vec!["--mirror-x"]),
        ("mirrored-bright", vec!["--mirror-x", "--vmag-max", "5.0"]),
    ] {
        let s = replay_run(name, &args);
        assert!(
            s.exposures >= 1400,
            "{name}: {} exposures scored",
            s.exposures
        );
        assert_eq!(s.valid, 0, "{name}: {s:?}");
        // The wrong fields are caught by the identification checks (shifted ids: all of them).
        let named = s.reasons.get("inconsistent_identification").copied();
        assert!(named.unwrap_or(0) > 0, "{name}: {s:?}");
    }
}

/// `stu-sim` on a pty with a reference feed, `stu-hil run` learning from it (external), the
/// v2 attitude packets collected on a UDP listener; scored from the corrected log.
fn pty_run(name: &str, sim_args: &[&str], exposures: u64) -> (Score, Vec<AttitudeV2Packet>) {
    let dir = scratch(&format!("trust-{name}"));
    let (link, truth) = (dir.join("stu0"), dir.join("truth.csv"));
    let ref_port = free_port().to_string();
    let count = exposures.to_string();
    let mut args = vec![
        "--uart",
        "pty",
        "--link",
        link.to_str().unwrap(),
        "--exposures",
        &count,
        "--ref-udp",
        &ref_port,
        "--truth",
        truth.to_str().unwrap(),
    ];
    args.extend_from_slice(sim_args);
    let sim = Sim::spawn(&args);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    ground
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let daemon_args: Vec<String> = vec![
        "--input".into(),
        "uart".into(),
        "--device".into(),
        link.display().to_string(),
        "--learning".into(),
        "external".into(),
        "--reference-listen".into(),
        format!("127.0.0.1:{ref_port}"),
        "--udp".into(),
        ground.local_addr().unwrap().to_string(),
        "--log-dir".into(),
        dir.display().to_string(),
        "--no-checkpoint".into(),
    ];
    let mut daemon = Daemon::run(&daemon_args, None);
    let mut packets: Vec<AttitudeV2Packet> = Vec::new();
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + Duration::from_secs(60);
    while Instant::now() < deadline
        && packets
            .last()
            .is_none_or(|p| u64::from(p.counter) + 1 < exposures)
    {
        if let Ok(n) = ground.recv(&mut buf) {
            match decode_packet(&buf[..n]) {
                Ok((Packet::AttitudeV2(p), _)) => packets.push(p),
                Ok((Packet::Attitude(_), _)) => panic!("version-1 packet with the default v2"),
                _ => {}
            }
        }
    }
    assert!(sim.wait(Duration::from_secs(30)), "{name}: stu-sim");
    daemon.signal(libc::SIGTERM);
    assert!(daemon.wait(Duration::from_secs(10)), "{name}: SIGTERM");
    let s = score(&truth, &dir.join("corrected_attitude.csv"));
    eprintln!("{name}: {s:?}");
    // The packets say what the log says: valid flag, reason, and the same covariance.
    let (_, log) = read_truth(&dir.join("corrected_attitude.csv"));
    let by_counter: HashMap<u64, &Row> = log.iter().map(|r| (r.u("exposure"), r)).collect();
    let mut compared = 0;
    for p in &packets {
        let Some(r) = by_counter.get(&u64::from(p.counter)) else {
            continue;
        };
        compared += 1;
        assert_eq!(p.valid(), r.u("valid") == 1, "{name}");
        assert_eq!(u64::from(p.stars_offered), r.u("stars_offered"), "{name}");
        assert!((p.sigma_arcsec[2] - r.f("sigma_z_arcsec")).abs() < 1e-5);
        assert!((p.statistic - r.f("statistic")).abs() < 1e-5);
    }
    assert!(
        compared as u64 >= exposures * 9 / 10,
        "{name}: {compared} packets compared with the log"
    );
    let _ = std::fs::remove_dir_all(&dir);
    (s, packets)
}

#[test]
fn a_clean_pty_run_is_valid_and_its_covariance_honest() {
    let exposures = 1200;
    let (s, packets) = pty_run(
        "clean",
        &["--rate", "150", "--exposure-interval", "0.1"],
        exposures,
    );
    assert!(
        s.exposures as u64 >= exposures * 9 / 10,
        "{} exposures",
        s.exposures
    );
    assert!(s.valid * 100 >= s.exposures * 99, "{s:?}");
    assert_eq!(s.valid_mahalanobis_over_25, 0, "{s:?}");
    assert!(
        (2.5..=3.5).contains(&s.mean_mahalanobis),
        "mean e^T P^-1 e {:.3} over {} valid attitudes",
        s.mean_mahalanobis,
        s.valid
    );
    assert!(packets.iter().all(|p| p.stars_offered >= p.stars_used));
}
