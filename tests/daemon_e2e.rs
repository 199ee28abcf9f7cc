//! stu-sim and stu-hil as separate processes, as on the bench: the emulator on a pty (UART
//! frames, or an slcan adapter), the daemon learning from the reference feed and forwarding
//! CCSDS packets to a UDP listener on 127.0.0.1. Scored against the emulator's truth CSV.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;
mod skip_support;

use daemon_support::{collect_attitude, free_port, rms, star_residuals, Daemon};

use serialport::SerialPort;
use sim_support::*;
use socketcan::Socket;
use std::collections::HashMap;
use std::net::UdpSocket;
use std::path::Path;

use std::time::{Duration, Instant};
use stu_hil::measurement::attitude::{error_vector, solve_wahba, Observation};
use stu_hil::measurement::catalog::Catalog;
use stu_hil::measurement::geometry::{quat_from_wxyz, unproject};
use stu_protocols::ccsds::AttitudePacket;
use stu_protocols::{TelemetryDecoder, TelemetryEvent};

fn common_sim_args<'a>(
    link: &'a str,
    truth: &'a str,
    ref_port: &'a str,
    exposures: &'a str,
) -> Vec<&'a str> {
    vec![
        "--link",
        link,
        "--rate",
        "150",
        "--exposure-interval",
        "0.1",
        "--exposures",
        exposures,
        "--slew-rate",
        "0.5",
        "--seed",
        "5",
        "--ref-udp",
        ref_port,
        "--truth",
        truth,
        "--plate-scale-ppm-per-c",
        "0",
        "--ccd-shift-px-per-c",
        "0,0",
    ]
}

/// Score the later exposures: residual distortion per star `r = corrected - measured + d`
/// (d = distorted-before-noise minus true, from the truth CSV) against `d` itself, and the
/// corrected attitude (from the UDP packets) against an uncorrected Wahba solution.
fn score(
    truth: &Path,
    corrected: &Path,
    packets: &[AttitudePacket],
    from_exposure: u64,
) -> (f64, f64, f64, f64) {
    let (_, rows) = read_truth(truth);
    let truth_q: HashMap<u64, &Row> = rows.iter().map(|r| (r.u("exposure"), r)).collect();
    let stars = star_residuals(&rows, corrected, |e| e >= from_exposure);
    let n = stars.len();
    let mut measured: HashMap<u64, Vec<(u32, f64, f64)>> = HashMap::new();
    for s in &stars {
        measured
            .entry(s.exposure)
            .or_default()
            .push((s.hip, s.x_meas_px, s.y_meas_px));
    }
    assert!(n > 1000, "only {n} stars scored");
    let catalog = Catalog::hipparcos().unwrap();
    let f = stu_hil::measurement::detector::Detector::default().focal_px();
    let cross = |q_est: &nalgebra::UnitQuaternion<f64>, t: &Row| {
        let q_true = quat_from_wxyz([
            t.f("q_stu_icrs_w"),
            t.f("q_stu_icrs_x"),
            t.f("q_stu_icrs_y"),
            t.f("q_stu_icrs_z"),
        ]);
        let e = error_vector(q_est, &q_true);
        e.x.hypot(e.y).to_degrees() * 3600.0
    };
    let (mut unc, mut cor, mut m) = (0.0, 0.0, 0usize);
    for p in packets
        .iter()
        .filter(|p| p.valid && u64::from(p.counter) >= from_exposure)
    {
        let (Some(t), Some(stars)) = (
            truth_q.get(&u64::from(p.counter)),
            measured.get(&u64::from(p.counter)),
        ) else {
            continue;
        };
        let epoch = 2026.0 + p.time_us as f64 * 1e-6 / (365.25 * 86_400.0);
        let obs: Vec<Observation> = stars
            .iter()
            .filter_map(|(hip, x, y)| {
                catalog.get(*hip).map(|s| Observation {
                    stu: unproject(x / f, y / f),
                    icrs: s.unit_vector_at(epoch),
                    sigma_rad: 0.05 / f,
                })
            })
            .collect();
        let Ok(plain) = solve_wahba(&obs, None) else {
            continue;
        };
        unc += cross(&plain.q_stu_icrs, t).powi(2);
        cor += cross(&quat_from_wxyz(p.q_stu_icrs), t).powi(2);
        m += 1;
    }
    assert!(m > 50, "only {m} attitudes scored");
    (
        rms(stars.iter().map(|s| s.d)),
        rms(stars.iter().map(|s| s.r)),
        (unc / m as f64).sqrt(),
        (cor / m as f64).sqrt(),
    )
}

/// What a learning run measured: distortion and residual RMS (px), uncorrected and corrected
/// cross-boresight attitude RMS (arcsec).
struct Learned {
    rms_d: f64,
    rms_r: f64,
    att_unc: f64,
    att_cor: f64,
}

/// The emulator on a pty (UART or slcan) and the daemon learning from its reference feed for
/// `exposures`, scored on the second half. `sim_extra` and `daemon_extra` add options.
fn learn_over_pty(
    name: &str,
    slcan: bool,
    exposures: u64,
    sim_extra: &[&str],
    daemon_extra: &[String],
    wait_for_log: Option<&str>,
) -> Learned {
    let dir = scratch(&format!("daemon-{name}"));
    let (link, truth) = (dir.join("stu0"), dir.join("truth.csv"));
    let ref_port = free_port().to_string();
    let (l, t, e) = (
        link.to_str().unwrap(),
        truth.to_str().unwrap(),
        exposures.to_string(),
    );
    let mut args = vec![if slcan { "--slcan" } else { "--uart" }, "pty"];
    let mut common = common_sim_args(l, t, &ref_port, &e);
    // An option given in `sim_extra` replaces the common one (each takes one value).
    for flag in sim_extra.iter().filter(|a| a.starts_with("--")) {
        if let Some(i) = common.iter().position(|c| c == flag) {
            common.drain(i..i + 2);
        }
    }
    args.extend(common);
    args.extend(sim_extra);
    let sim = Sim::spawn(&args);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut daemon_args: Vec<String> = vec![
        "--input".into(),
        if slcan { "slcan" } else { "uart" }.into(),
        "--device".into(),
        l.into(),
        "--reference-listen".into(),
        format!("127.0.0.1:{ref_port}"),
        "--udp".into(),
        ground.local_addr().unwrap().to_string(),
        "--log-dir".into(),
        dir.display().to_string(),
        "--checkpoint".into(),
        dir.join("model.ckpt").display().to_string(),
    ];
    daemon_args.extend(daemon_extra.iter().cloned());
    let log = dir.join("daemon.log");
    let mut daemon = Daemon::run(&daemon_args, Some(&log));
    let packets = collect_attitude(&ground, Duration::from_secs(60), |p| {
        p.last()
            .is_some_and(|a| u64::from(a.counter) + 1 >= exposures)
    });
    assert!(sim.wait(Duration::from_secs(30)));
    if let Some(event) = wait_for_log {
        // Background work that ends when it ends: wait for its log line (bounded), not a sleep.
        let deadline = Instant::now() + Duration::from_secs(60);
        while !std::fs::read_to_string(&log).is_ok_and(|t| t.contains(event)) {
            assert!(
                Instant::now() < deadline,
                "{name}: no `{event}` in the daemon's log within 60 s"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    daemon.signal(libc::SIGTERM);
    assert!(
        daemon.wait(Duration::from_secs(10)),
        "daemon did not stop cleanly on SIGTERM"
    );
    assert!(
        packets.len() as u64 >= exposures * 9 / 10,
        "{} attitude packets for {exposures} exposures",
        packets.len()
    );
    let learned = packets.last().map_or(0, |p| p.samples_learned);
    assert!(learned > 5_000, "{learned} samples learned");
    let (rms_d, rms_r, att_unc, att_cor) =
        score(&truth, &dir.join("corrected.csv"), &packets, exposures / 2);
    eprintln!("{name}: distortion RMS {rms_d:.4} px -> residual {rms_r:.4} px; cross-boresight attitude {att_unc:.3}\" -> {att_cor:.3}\"");
    // Which estimator `auto` chose, and on what evidence (the daemon's log).
    let log_text = std::fs::read_to_string(&log).unwrap_or_default();
    for line in log_text.lines().filter(|l| l.contains("estimator:")) {
        eprintln!("{name}: {}", line.split("INFO ").nth(1).unwrap_or(line));
    }
    // A clean link carries no garbage (an slcan exposure spans many adapter lines, each of
    // them progress although only the last completes an exposure).
    assert!(
        !log_text.contains("counting them as garbage") && !log_text.contains("garbage bytes"),
        "{name}: garbage on a clean link"
    );
    let _ = std::fs::remove_dir_all(&dir);
    Learned {
        rms_d,
        rms_r,
        att_unc,
        att_cor,
    }
}

/// The emulator's pace for the runs whose bar depends on background work finishing in time:
/// exposures per second, of 0.1 s of simulated time each (a 10 Hz tracker played 4x fast).
/// The lattice GP's first hyperparameter fit (at about 1 400 samples learned, the 95th
/// exposure) and the `auto` ranking are one to three seconds each of a nice-19 thread; at the
/// 150/s of the other runs the scored second half started 3 s into the run, before they had
/// finished on a busy machine (measured: the fit ended 3.5 s in, 0.0136 px left).
const LEARNING_RATE: &str = "40";

fn run_learning_scenario(name: &str, slcan: bool) {
    // Under the default `model.estimator = auto`: the GRNN until a reservoir ranking finds the
    // lattice GP better by the paired-gain rule (z >= 3.0). On this run z sits near the rule's
    // threshold (2.1 on the first ranking, ~1 500 samples; 3.0-3.1 on the later ones), so
    // whether and when in the run it switches depends on the data and on when the nice-19
    // ranking gets its CPU. The run waits for a ranking to have finished (the event auto
    // decides on), and the residual is held to what holds whichever estimator serves the scored
    // half: no worse than the GRNN alone (0.0087-0.0088 px of 0.0712 px measured; the lattice GP
    // alone leaves 0.0049-0.0053 px, held to 0.7 of the GRNN by the pinned runs below), with a
    // 10% margin.
    let r = learn_over_pty(
        name,
        slcan,
        900,
        &["--rate", LEARNING_RATE],
        &[],
        Some("estimator: cross-validated on"),
    );
    assert!(
        r.rms_r <= 1.1 * (0.0088 / 0.0712) * r.rms_d,
        "{name}: residual {:.4} px vs distortion {:.4} px",
        r.rms_r,
        r.rms_d
    );
    // Measured here: 2.133" uncorrected, 1.812-1.816" corrected (15% lower); held to 8%.
    assert!(
        r.att_cor <= 0.92 * r.att_unc,
        "{name}: corrected attitude {:.3}\" vs uncorrected {:.3}\"",
        r.att_cor,
        r.att_unc
    );
}

/// `value` within `margin` (a fraction) of the `stated` figure of docs/estimators.md: for a
/// property of the emulated input, which is neither better nor worse when it moves.
fn assert_near_stated(what: &str, value: f64, stated: f64, margin: f64) {
    assert!(
        (value - stated).abs() <= margin * stated,
        "{what}: {value:.4} measured, docs/estimators.md states {stated} (+-{:.0}%)",
        margin * 100.0
    );
}

/// `value` (an error left, lower is better) no more than `margin` (a fraction) above the
/// `stated` figure of docs/estimators.md: a better result never fails.
fn assert_within_stated(what: &str, value: f64, stated: f64, margin: f64) {
    assert!(
        value <= (1.0 + margin) * stated,
        "{what}: {value:.4} measured, docs/estimators.md states {stated} (at most +{:.0}%)",
        margin * 100.0
    );
}

/// A focal-plane shift that follows the CCD temperature over a (short) orbit: a position-only
/// model can only learn its average; with a CCD-temperature covariate axis (eq 22) the daemon
/// follows it, and with the temperature as a linear term it follows it more closely.
#[test]
fn a_ccd_temperature_covariate_follows_a_thermal_shift() {
    let thermal = [
        "--ccd-shift-px-per-c",
        "0.02,-0.015",
        "--ccd-temp-c",
        "-5",
        "--ccd-temp-amp-c",
        "4",
        "--orbit-period-s",
        "40",
        "--distortion",
        "radial",
    ];
    // A fixed sigma (the 12 px floor that `auto` reaches on this run when the machine is idle)
    // and the GRNN pinned: with `auto` either the figures depend on when a background search
    // or the estimator ranking finishes, i.e. on load. Each run: those and the given `--set`
    // overrides.
    let run = |name: &str, sets: &[&str]| {
        let mut extra = vec![
            "--sigma".to_string(),
            "12".to_string(),
            "--set".to_string(),
            "model.estimator=\"grnn\"".to_string(),
        ];
        for set in sets {
            extra.extend(["--set".to_string(), set.to_string()]);
        }
        learn_over_pty(name, false, 1200, &thermal, &extra, None)
    };
    let plain = run("thermal-plain", &[]);
    let with_axis = run(
        "thermal-covariate",
        &["model.ccd_temp_axis={ min = -10.0, max = 0.0, nodes = 6 }"],
    );
    // The figures of docs/estimators.md ("Covariate axes"): the distortion to +-2% (a property
    // of the seeded emulator), what is left at most 10% above the figure. Sigma and estimator
    // fixed, what varies between runs is only which frames and references the pty and UDP
    // timing let through (measured, idle and beside a build on 2 cores: 0.0767-0.0768 px,
    // 0.0284-0.0292 px; attitude 4.433-4.443", 1.863-1.902").
    assert_near_stated("distortion RMS, px", plain.rms_d, 0.0827, 0.02);
    assert_near_stated(
        "distortion RMS (covariate run), px",
        with_axis.rms_d,
        0.0827,
        0.02,
    );
    assert_within_stated(
        "left by a position-only model, px",
        plain.rms_r,
        0.0767,
        0.10,
    );
    assert_within_stated(
        "left with a CCD-temperature axis, px",
        with_axis.rms_r,
        0.0284,
        0.10,
    );
    // The same temperature as a linear term (`model.linear_covariates`, src/grnn/online/
    // linear_covariates.rs): every sample informs the slope instead of one temperature bin's
    // share. Measured here: 0.0120-0.0124 px, 1.653-1.655"; held to at most 10% above that and
    // to at most 0.7 of the 0.0273 px the binned axis left when the linear term was added.
    let linear = run(
        "thermal-linear",
        &["model.linear_covariates=[\"ccd_temp\"]"],
    );
    assert_within_stated(
        "left with a linear CCD term, px",
        linear.rms_r,
        0.0121,
        0.10,
    );
    assert!(
        linear.rms_r <= 0.7 * 0.0273,
        "linear CCD term {:.4} px vs the bar {:.4} px",
        linear.rms_r,
        0.7 * 0.0273
    );
    assert_within_stated(
        "cross-boresight, linear CCD term, arcsec",
        linear.att_cor,
        1.654,
        0.10,
    );
    assert_within_stated(
        "cross-boresight, position only, arcsec",
        plain.att_cor,
        4.43,
        0.10,
    );
    assert_within_stated(
        "cross-boresight, CCD axis, arcsec",
        with_axis.att_cor,
        1.86,
        0.10,
    );
    assert!(
        with_axis.rms_r <= 0.5 * plain.rms_r,
        "with the CCD axis {:.4} px vs position only {:.4} px",
        with_axis.rms_r,
        plain.rms_r
    );
    // Against the same exposures solved without correction (4.42" here): at least 40% lower.
    assert!(
        with_axis.att_cor <= 0.6 * with_axis.att_unc,
        "corrected attitude {:.3}\" vs uncorrected {:.3}\"",
        with_axis.att_cor,
        with_axis.att_unc
    );
}

#[test]
fn uart_pty_learning_removes_the_distortion() {
    run_learning_scenario("uart", false);
}

#[test]
fn slcan_pty_learning_removes_the_distortion() {
    run_learning_scenario("slcan", true);
}

/// The same run served by the live lattice GP (`model.estimator = "lattice-gp"`), held to at
/// most 0.7 of the GRNN's residual above (0.7 x 0.0087 px = 0.0061 px at 0.0712 px of
/// distortion; docs/estimators.md, "The lattice GP live").
fn run_lattice_gp_scenario(name: &str, slcan: bool) {
    let extra = [
        "--set".to_string(),
        "model.estimator=\"lattice-gp\"".to_string(),
    ];
    let r = learn_over_pty(name, slcan, 900, &["--rate", LEARNING_RATE], &extra, None);
    // Measured here (uart and slcan): 0.0712 px of distortion, 0.0049-0.0053 px left (13-14.5x);
    // 1.563-1.564" attitude (2.134" uncorrected).
    assert!(
        r.rms_r <= 0.7 * (0.0087 / 0.0712) * r.rms_d,
        "{name}: residual {:.4} px vs distortion {:.4} px",
        r.rms_r,
        r.rms_d
    );
    assert!(
        r.att_cor <= 0.92 * r.att_unc,
        "{name}: corrected attitude {:.3}\" vs uncorrected {:.3}\"",
        r.att_cor,
        r.att_unc
    );
}

#[test]
fn uart_pty_learning_with_the_lattice_gp() {
    run_lattice_gp_scenario("uart-lattice-gp", false);
}

#[test]
fn slcan_pty_learning_with_the_lattice_gp() {
    run_lattice_gp_scenario("slcan-lattice-gp", true);
}

#[test]
fn inline_forwarding_re_emits_corrected_exposures_in_the_input_protocol() {
    let dir = scratch("daemon-inline");
    let (link, truth) = (dir.join("stu0"), dir.join("truth.csv"));
    let ref_port = free_port().to_string();
    let (l, t) = (link.to_str().unwrap(), truth.to_str().unwrap());
    let mut args = vec!["--uart", "pty"];
    args.extend(common_sim_args(l, t, &ref_port, "300"));
    // The flight computer's side: a pty pair made here; the daemon writes to its slave.
    let (master, slave) = serialport::TTYPort::pair().unwrap();
    let slave_path = slave.name().unwrap();
    let sim = Sim::spawn(&args);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut daemon = Daemon::run(
        &[
            "--device".into(),
            l.into(),
            "--reference-listen".into(),
            format!("127.0.0.1:{ref_port}"),
            "--udp".into(),
            ground.local_addr().unwrap().to_string(),
            "--inline-kind".into(),
            "uart".into(),
            "--inline-device".into(),
            slave_path,
            "--log-dir".into(),
            dir.display().to_string(),
            "--checkpoint".into(),
            dir.join("model.ckpt").display().to_string(),
        ],
        None,
    );
    let reader = master;
    let rx = {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            let mut r = reader;
            r.set_timeout(Duration::from_millis(200)).ok();
            let deadline = Instant::now() + Duration::from_secs(40);
            while Instant::now() < deadline {
                match std::io::Read::read(&mut r, &mut buf) {
                    Ok(n) if n > 0 && tx.send(buf[..n].to_vec()).is_err() => break,
                    _ => {}
                }
            }
        });
        rx
    };
    let packets = collect_attitude(&ground, Duration::from_secs(40), |p| {
        p.last().is_some_and(|a| a.counter + 1 >= 300)
    });
    assert!(sim.wait(Duration::from_secs(30)));
    daemon.signal(libc::SIGTERM);
    assert!(daemon.wait(Duration::from_secs(10)));
    assert!(packets.len() > 250);
    let mut bytes = Vec::new();
    while let Ok(chunk) = rx.recv_timeout(Duration::from_millis(500)) {
        bytes.extend(chunk);
    }
    let mut decoder = stu_protocols::uart::UartDecoder::new();
    let mut events = Vec::new();
    decoder.push(&bytes, 0, &mut events);
    let exposures: Vec<_> = events
        .into_iter()
        .filter_map(|e| {
            if let TelemetryEvent::Exposure(x) = e {
                Some(x)
            } else {
                None
            }
        })
        .collect();
    assert!(
        exposures.len() > 250,
        "{} corrected exposures decoded inline",
        exposures.len()
    );
    // The inline centroids are the corrected ones of the log, to wire resolution (2^-13 px).
    let (_, corr) = read_truth(&dir.join("corrected.csv"));
    let logged: HashMap<(u64, u64), (f64, f64)> = corr
        .iter()
        .map(|c| {
            (
                (c.u("exposure"), c.u("hip")),
                (c.f("x_corr_px"), c.f("y_corr_px")),
            )
        })
        .collect();
    // The valid flag travels as the daemon set it on the ground link (ICD-OUT 3.4): the
    // residual test has a 1e-3 false-alarm rate per exposure (`learning.residual_alpha`), so
    // over 300 exposures one invalid attitude is an ordinary outcome (4 of 8 runs of this file
    // had one here), and what must hold is that inline says what the ground packet says.
    let valid_on_ground: HashMap<u32, bool> =
        packets.iter().map(|a| (a.counter, a.valid)).collect();
    let (mut compared, mut flags_compared, mut invalid) = (0, 0, 0);
    for e in &exposures {
        for s in &e.stars {
            if let Some((x, y)) = logged.get(&(u64::from(e.counter), u64::from(s.hip))) {
                assert!((s.x_px - x).abs() < 2e-4 && (s.y_px - y).abs() < 2e-4);
                compared += 1;
            }
        }
        let inline = e.attitude.expect("the corrected attitude travels inline");
        if let Some(ground) = valid_on_ground.get(&e.counter) {
            assert_eq!(
                inline.valid, *ground,
                "exposure {}: inline valid flag vs the ground packet's",
                e.counter
            );
            flags_compared += 1;
        }
        invalid += usize::from(!inline.valid);
    }
    assert!(compared > 2000, "{compared}");
    assert!(flags_compared > 250, "{flags_compared}");
    // Expected 0.3 false alarms in 300; more than 3 would say the noise model is off.
    assert!(invalid <= 3, "{invalid} inline attitudes invalid");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn restart_after_sigkill_resumes_from_the_last_checkpoint() {
    let dir = scratch("daemon-restart");
    let (link, truth) = (dir.join("stu0"), dir.join("truth.csv"));
    let ref_port = free_port().to_string();
    let (l, t) = (link.to_str().unwrap(), truth.to_str().unwrap());
    let mut args = vec!["--uart", "pty", "--rate", "40"];
    let mut rest = common_sim_args(l, t, &ref_port, "2000");
    rest.drain(2..4); // the scenario's own --rate above
    args.extend(rest);
    let sim = Sim::spawn(&args);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let checkpoint = dir.join("model.ckpt");
    let daemon_args: Vec<String> = vec![
        "--device".into(),
        l.into(),
        "--reference-listen".into(),
        format!("127.0.0.1:{ref_port}"),
        "--udp".into(),
        ground.local_addr().unwrap().to_string(),
        "--checkpoint".into(),
        checkpoint.display().to_string(),
        "--checkpoint-every".into(),
        "0.5".into(),
    ];
    let mut first = Daemon::run(&daemon_args, None);
    // Learn until a few checkpoints are down, then kill without warning.
    let before = collect_attitude(&ground, Duration::from_secs(30), |p| {
        p.last().is_some_and(|a| a.samples_learned > 3_000)
    });
    assert!(!before.is_empty());
    std::thread::sleep(Duration::from_millis(700));
    first.signal(libc::SIGKILL);
    let _ = first.wait(Duration::from_secs(5));
    let saved =
        stu_hil::estimators::checkpoint::decode(&checkpoint, &std::fs::read(&checkpoint).unwrap())
            .unwrap();
    assert!(saved.samples_learned() > 0);
    // Drop what the first daemon sent before it died, so the next packet is the new one's.
    ground.set_nonblocking(true).unwrap();
    let mut sink = [0u8; 4096];
    while ground.recv(&mut sink).is_ok() {}
    ground.set_nonblocking(false).unwrap();
    let mut second = Daemon::run(&daemon_args, None);
    let after = collect_attitude(&ground, Duration::from_secs(20), |p| !p.is_empty());
    let resumed = after.first().map(|a| a.samples_learned).unwrap_or(0);
    eprintln!(
        "checkpoint before kill: {} samples; first packet after restart: {resumed}",
        saved.samples_learned()
    );
    assert!(
        resumed >= saved.samples_learned(),
        "resumed with {resumed} < {}",
        saved.samples_learned()
    );
    second.signal(libc::SIGTERM);
    assert!(second.wait(Duration::from_secs(10)));
    drop(sim);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn socketcan_input_runs_where_the_kernel_has_vcan() {
    match socketcan::CanSocket::open("vcan0") {
        Err(e) => {
            skip_support::impossible(
                "daemon_e2e::socketcan_input_runs_where_the_kernel_has_vcan",
                &format!(
                    "cannot open vcan0 ({e}); this kernel has no SocketCAN/vcan (create one \
                     with `ip link add dev vcan0 type vcan && ip link set up vcan0`)"
                ),
            );
        }
        Ok(_) => {
            let dir = scratch("daemon-vcan");
            let truth = dir.join("truth.csv");
            let ref_port = free_port().to_string();
            let sim = Sim::spawn(&[
                "--can",
                "vcan0",
                "--rate",
                "100",
                "--exposures",
                "400",
                "--ref-udp",
                &ref_port,
                "--truth",
                truth.to_str().unwrap(),
            ]);
            sim.wait_line("stu-sim: can", Duration::from_secs(20));
            let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
            let mut daemon = Daemon::run(
                &[
                    "--input".into(),
                    "can".into(),
                    "--can-interface".into(),
                    "vcan0".into(),
                    "--reference-listen".into(),
                    format!("127.0.0.1:{ref_port}"),
                    "--udp".into(),
                    ground.local_addr().unwrap().to_string(),
                    "--checkpoint".into(),
                    dir.join("model.ckpt").display().to_string(),
                ],
                None,
            );
            let packets = collect_attitude(&ground, Duration::from_secs(30), |p| p.len() >= 300);
            assert!(packets.len() >= 300, "{} packets over vcan", packets.len());
            daemon.signal(libc::SIGTERM);
            assert!(daemon.wait(Duration::from_secs(10)));
            assert!(sim.wait(Duration::from_secs(30)));
        }
    }
}
