//! The daemon under faults and through its control and model tooling, with stu-sim and stu-hil
//! as separate processes: corrupted, truncated, dropped and garbage frames, misidentified
//! stars, a port that vanishes and comes back as a new pty; freeze/unfreeze by signal; replay
//! of a recorded stream; a prior map; `stu-hil model inspect|export-grid|merge`.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::{collect_attitude, path, record, rms, s, star_residuals, Daemon, UartRig};

use sim_support::*;
use std::io::Read;
use std::net::UdpSocket;
use std::process::Command;
use std::time::{Duration, Instant};

#[test]
fn faults_and_a_vanishing_port_are_survived_counted_and_nothing_learned_is_lost() {
    let dir = scratch("robust-faults");
    let (truth, log) = (dir.join("truth.csv"), dir.join("daemon.log"));
    let rig = UartRig::start(
        &dir,
        &truth,
        &[
            "--rate",
            "100",
            "--exposure-interval",
            "0.1",
            "--exposures",
            "700",
            "--slew-rate",
            "0.5",
            "--seed",
            "9",
            "--plate-scale-ppm-per-c",
            "0",
            "--ccd-shift-px-per-c",
            "0,0",
            "--corrupt-rate",
            "0.0005",
            "--garbage-rate",
            "0.05",
            "--truncate-rate",
            "0.02",
            "--drop-rate",
            "0.02",
            "--misid-rate",
            "0.03",
            "--reopen-every",
            "2.5",
            "--reopen-gap",
            "0.3",
        ],
    );
    let checkpoint = dir.join("model.ckpt");
    let mut daemon = rig
        .daemon()
        .path_arg("--checkpoint", &checkpoint)
        .args(&["--checkpoint-every", "1", "--status-every", "1"])
        .path_arg("--log-dir", &dir)
        .log(&log, "info")
        .spawn();
    let packets = collect_attitude(&rig.ground, Duration::from_secs(60), |p| {
        p.last().is_some_and(|a| a.counter >= 690)
    });
    assert!(rig.sim.wait(Duration::from_secs(30)));
    daemon.signal(libc::SIGTERM);
    assert!(
        daemon.wait(Duration::from_secs(10)),
        "daemon did not stop cleanly"
    );
    // Packets kept coming across every reopen, and learning never went backwards.
    let last = packets.last().unwrap();
    assert!(last.counter >= 600, "last counter {}", last.counter);
    assert!(packets
        .windows(2)
        .all(|w| w[1].samples_learned >= w[0].samples_learned));
    assert!(last.samples_learned > 4_000, "{}", last.samples_learned);
    let saved =
        stu_hil::estimators::checkpoint::decode(&checkpoint, &std::fs::read(&checkpoint).unwrap())
            .unwrap();
    assert!(saved.samples_learned() >= last.samples_learned);
    // Bad frames are counted by reason in the status line; the link going down is logged.
    let mut text = String::new();
    std::fs::File::open(&log)
        .unwrap()
        .read_to_string(&mut text)
        .unwrap();
    let status = text
        .lines()
        .rev()
        .find(|l| l.contains("status:"))
        .unwrap_or_default();
    assert!(
        status.contains("bad frames [") && !status.contains("bad frames []"),
        "{status}"
    );
    assert!(
        text.contains("link down") && text.contains("link up"),
        "reopen not seen in the log"
    );
    // Misidentified stars were gated out of the solutions.
    let gated: u64 = status
        .split("gated ")
        .nth(1)
        .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(gated > 50, "gated {gated}: {status}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sigusr1_freezes_and_sigusr2_unfreezes_learning() {
    let dir = scratch("robust-freeze");
    let rig = UartRig::start(
        &dir,
        &dir.join("truth.csv"),
        &["--rate", "50", "--exposures", "600"],
    );
    let ground = &rig.ground;
    let mut daemon = rig
        .daemon()
        .path_arg("--checkpoint", &dir.join("m.ckpt"))
        .spawn();
    let warm = collect_attitude(ground, Duration::from_secs(20), |p| {
        p.last().is_some_and(|a| a.samples_learned > 500)
    });
    assert!(!warm.last().unwrap().frozen);
    daemon.signal(libc::SIGUSR1);
    let frozen = collect_attitude(ground, Duration::from_secs(20), |p| {
        p.iter().filter(|a| a.frozen).count() > 40
    });
    let frozen: Vec<_> = frozen.into_iter().filter(|a| a.frozen).collect();
    assert!(frozen.len() > 40);
    let first = frozen[0].samples_learned;
    assert!(
        frozen.iter().all(|a| a.samples_learned == first),
        "learning went on while frozen"
    );
    daemon.signal(libc::SIGUSR2);
    let thawed = collect_attitude(ground, Duration::from_secs(20), |p| {
        p.last()
            .is_some_and(|a| !a.frozen && a.samples_learned > first + 200)
    });
    assert!(thawed
        .last()
        .is_some_and(|a| !a.frozen && a.samples_learned > first));
    daemon.signal(libc::SIGTERM);
    assert!(daemon.wait(Duration::from_secs(10)));
    drop(rig);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Replay a recorded stream, then inspect, export and merge the model it left.
#[test]
fn replay_then_model_inspect_export_and_merge() {
    let dir = scratch("robust-replay");
    let (file, truth) = (dir.join("capture.bin"), dir.join("truth.csv"));
    record(
        &file,
        &[
            "--exposures",
            "1500",
            "--truth",
            truth.to_str().unwrap(),
            "--seed",
            "4",
        ],
    );
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let checkpoint = dir.join("replay.ckpt");
    let mut daemon = Daemon::run(
        &[
            s("--input"),
            s("replay"),
            s("--replay"),
            path(&file),
            s("--learning"),
            s("self"),
            s("--udp"),
            ground.local_addr().unwrap().to_string(),
            s("--checkpoint"),
            path(&checkpoint),
            s("--log-dir"),
            path(&dir),
        ],
        None,
    );
    // As fast as possible, 3 000 datagrams can outrun a loaded test thread's socket buffer:
    // the lossless count is the log's; UDP only has to be flowing.
    let packets = collect_attitude(&ground, Duration::from_secs(60), |p| {
        p.len() >= 1500 || p.last().is_some_and(|a| a.counter >= 1499)
    });
    assert!(
        daemon.wait(Duration::from_secs(30)),
        "replay did not end by itself"
    );
    assert!(!packets.is_empty());
    let (_, attitude_rows) = read_truth(&dir.join("corrected_attitude.csv"));
    assert_eq!(attitude_rows.len(), 1500);
    let inspect = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["model", "inspect"])
        .arg(&checkpoint)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&inspect.stdout).to_string();
    // The last packet reports what was learned before its own exposure; the checkpoint has all.
    let learned =
        stu_hil::estimators::checkpoint::decode(&checkpoint, &std::fs::read(&checkpoint).unwrap())
            .unwrap()
            .samples_learned();
    assert!(learned >= packets.last().unwrap().samples_learned);
    assert!(
        inspect.status.success() && text.contains("samples learned"),
        "{text}"
    );
    assert!(
        learned > 10_000 && text.contains(&learned.to_string()),
        "{learned}: {text}"
    );
    let grid = dir.join("grid.csv");
    let export = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["model", "export-grid"])
        .arg(&checkpoint)
        .arg("--out")
        .arg(&grid)
        .status()
        .unwrap();
    assert!(export.success());
    let rows = std::fs::read_to_string(&grid).unwrap().lines().count();
    assert_eq!(rows, 1 + 65 * 65);
    let merged = dir.join("merged.ckpt");
    let merge = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["model", "merge"])
        .arg(&checkpoint)
        .arg(&checkpoint)
        .arg("--out")
        .arg(&merged)
        .status()
        .unwrap();
    assert!(merge.success());
    let m =
        stu_hil::estimators::checkpoint::decode(&merged, &std::fs::read(&merged).unwrap()).unwrap();
    assert_eq!(m.samples_learned(), 2 * learned);
    // A corrupt checkpoint is refused with a clear message.
    let mut bytes = std::fs::read(&checkpoint).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 1;
    let bad = dir.join("bad.ckpt");
    std::fs::write(&bad, bytes).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["model", "inspect"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(
        !out.status.success() && String::from_utf8_lossy(&out.stderr).contains("checksum mismatch")
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Replay at the recorded pace follows the exposures' time tags.
#[test]
fn replay_at_the_recorded_pace_follows_the_time_tags() {
    let dir = scratch("robust-paced");
    let file = dir.join("capture.bin");
    // 60 exposures 25 ms apart in tracker time: 1.475 s from the first to the last.
    record(
        &file,
        &["--exposure-interval", "0.025", "--exposures", "60"],
    );
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let start = Instant::now();
    let mut daemon = Daemon::run(
        &[
            s("--input"),
            s("replay"),
            s("--replay"),
            path(&file),
            s("--replay-pace"),
            s("recorded"),
            s("--learning"),
            s("off"),
            s("--udp"),
            ground.local_addr().unwrap().to_string(),
            s("--no-checkpoint"),
        ],
        None,
    );
    let packets = collect_attitude(&ground, Duration::from_secs(20), |p| p.len() >= 60);
    let elapsed = start.elapsed().as_secs_f64();
    assert!(daemon.wait(Duration::from_secs(10)));
    assert_eq!(packets.len(), 60);
    assert!(
        elapsed >= 1.45,
        "replayed in {elapsed:.2} s, faster than recorded"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A prior map (here the emulator's truth sampled on a grid, as a ground calibration would give)
/// corrects from the first exposure, with learning off.
#[test]
fn a_prior_map_corrects_from_the_first_exposure() {
    use stu_hil::measurement::covariates::Covariates;
    use stu_hil::measurement::distortion::DistortionField;
    use stu_hil::measurement::distortion::DistortionGrid;
    use stu_hil::measurement::distortion::Shape;
    use stu_hil::measurement::distortion::ShapeField;
    let dir = scratch("robust-prior");
    let detector = stu_hil::measurement::detector::Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let prior = dir.join("prior.csv");
    let grid = DistortionGrid::sample(&detector, 8.0, |x, y| {
        field.offset_px(x, y, &Covariates::default())
    });
    std::fs::write(&prior, grid.to_csv()).unwrap();
    let (file, truth) = (dir.join("capture.bin"), dir.join("truth.csv"));
    record(
        &file,
        &[
            "--exposures",
            "50",
            "--truth",
            truth.to_str().unwrap(),
            "--plate-scale-ppm-per-c",
            "0",
            "--ccd-shift-px-per-c",
            "0,0",
        ],
    );
    let mut daemon = Daemon::run(
        &[
            s("--input"),
            s("replay"),
            s("--replay"),
            path(&file),
            s("--learning"),
            s("off"),
            s("--sigma"),
            s("10"),
            s("--prior-grid"),
            path(&prior),
            s("--log-dir"),
            path(&dir),
            s("--no-checkpoint"),
        ],
        None,
    );
    assert!(daemon.wait(Duration::from_secs(30)));
    let (_, rows) = read_truth(&truth);
    let stars = star_residuals(&rows, &dir.join("corrected.csv"), |e| e < 10);
    let n = stars.len();
    assert!(n > 50, "{n}");
    let (rms_d, rms_r) = (
        rms(stars.iter().map(|s| s.d)),
        rms(stars.iter().map(|s| s.r)),
    );
    assert!(
        rms_r < rms_d / 4.0,
        "prior map: residual {rms_r:.4} vs distortion {rms_d:.4} px"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
