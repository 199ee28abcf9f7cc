//! Output a flight computer can trust: no attitude is flagged valid that its own
//! covariance does not vouch for, and honest exposures stay valid. Scored against the
//! emulator's truth CSV: the error `e` of each attitude against the true `q_stu_icrs`, and its
//! Mahalanobis distance `e^T P^-1 e` under the covariance `P` the daemon reported in its
//! corrected log (`csv-formats.md` section 6; `icd-output.md` section 3.1 "Validity").
//!
//! The misidentification runs and the clean run go over a pty with external learning, as on the
//! bench (a 50 Hz tracker's scenes: `--exposure-interval 0.02`, here sent at 250 Hz);
//! the clean run also holds the UDP packets to the log. The shifted-id and mirrored fields are
//! recorded with `stu-sim --out-file` and replayed through `stu-hil run --replay ... fast`
//! (replay has no reference feed, so those learn nothing: no attitude may be valid anyway).

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::score::{score, Score};
use daemon_support::{free_port, Daemon};
use sim_support::*;
use std::collections::HashMap;
use std::net::UdpSocket;
use std::process::Command;
use std::time::{Duration, Instant};
use stu_protocols::ccsds::{decode_packet, AttitudeV2Packet, Packet};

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
