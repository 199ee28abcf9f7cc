//! Calibration without a reference attitude (paper section 3.2, docs/case2.md), end to end.
//!
//! - The honest emulator: the tracker's own attitude is a Wahba solution on its distorted
//!   centroids, so a known rigid shift of the whole field shows up in it exactly.
//! - Case 1 vs Case 2 over a pty: stu-sim and `stu-hil run` as separate processes, built-in
//!   `paper` and `radial` 0.1 px distortions, slew 0.2 deg/s, 3 000 exposures at 100 Hz, default
//!   noise, `--no-tracker-attitude`. Learning off, `external`, `bootstrap` and `self` each run
//!   against their own emulator with the same seed (the emulator is deterministic, so the four
//!   see the same exposures), concurrently. Scored on the emulator's truth CSV with the
//!   gauge-free residual of `stu_hil::studies::case2`.
//! - A reference-free replay of 10^5 exposures: the map's global rigid component stays below
//!   0.005 px at every checkpoint the daemon writes.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::{free_port, Daemon};
use nalgebra::UnitQuaternion;
use sim_support::*;
use std::collections::HashMap;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use stu_hil::estimators::grnn::gauge::Gauge;
use stu_hil::estimators::grnn::online::OnlineGrnnConfig;
use stu_hil::estimators::interface::ErrorEstimator;
use stu_hil::measurement::attitude::error_vector;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::geometry::quat_from_wxyz;
use stu_hil::studies::case2::{attitude_stats, gauge_free_rms, AttitudeStats, StarVector};
use stu_protocols::uart::UartDecoder;
use stu_protocols::{TelemetryDecoder, TelemetryEvent};

const EXPOSURES: u64 = 3_000;

fn truth_quat(r: &Row) -> UnitQuaternion<f64> {
    quat_from_wxyz([
        r.f("q_stu_icrs_w"),
        r.f("q_stu_icrs_x"),
        r.f("q_stu_icrs_y"),
        r.f("q_stu_icrs_z"),
    ])
}

#[test]
fn the_trackers_own_attitude_carries_a_rigid_shift_of_its_centroids() {
    // A truth grid that shifts every centroid by +0.5 px in x, no noise: the tracker's Wahba
    // solution on those centroids is off by a rotation of 0.5 / f rad about STU +y (a star at
    // the centre moves to x = f phi_y, eq 7 and 10). With --tracker-attitude truth-noise and no noise it is
    // the truth itself.
    let dir = scratch("case2-tracker");
    let grid = dir.join("shift.csv");
    let mut text = String::from("x_px,y_px,dx_px,dy_px\n");
    for iy in 0..=8 {
        for ix in 0..=8 {
            let (x, y) = (-256.0 + 64.0 * ix as f64, -256.0 + 64.0 * iy as f64);
            text.push_str(&format!("{x},{y},0.5,0\n"));
        }
    }
    std::fs::write(&grid, text).unwrap();
    let f = Detector::default().focal_px();
    for (mode, expected_y) in [("solve", 0.5 / f), ("truth-noise", 0.0)] {
        let (raw, truth) = (
            dir.join(format!("{mode}.bin")),
            dir.join(format!("{mode}.csv")),
        );
        let sim = Sim::spawn(&[
            "--out-file",
            raw.to_str().unwrap(),
            "--truth",
            truth.to_str().unwrap(),
            "--rate",
            "0",
            "--exposures",
            "50",
            "--nea-px",
            "0",
            "--plate-scale-ppm-per-c",
            "0",
            "--ccd-shift-px-per-c",
            "0,0",
            "--distortion-grid",
            grid.to_str().unwrap(),
            "--tracker-attitude",
            mode,
            "--attitude-noise-arcsec",
            "0",
        ]);
        assert!(sim.wait(Duration::from_secs(30)));
        let (_, rows) = read_truth(&truth);
        let truth_q: HashMap<u64, UnitQuaternion<f64>> = rows
            .iter()
            .map(|r| (r.u("exposure"), truth_quat(r)))
            .collect();
        let mut decoder = UartDecoder::new();
        let mut events = Vec::new();
        decoder.push(&std::fs::read(&raw).unwrap(), 0, &mut events);
        let mut checked = 0;
        for e in events.iter().filter_map(|e| match e {
            TelemetryEvent::Exposure(x) => Some(x),
            _ => None,
        }) {
            let a = e.attitude.expect("tracker attitude in the telemetry");
            assert!(a.valid);
            let err = error_vector(
                &quat_from_wxyz(a.q_stu_icrs),
                &truth_q[&u64::from(e.counter)],
            );
            // A uniform shift is a rotation only to first order in the field angle: off-centre
            // stars move by phi f (1 + x^2 / f^2) under the gnomonic projection (eq 10-11), so the
            // rotation that explains the shift is up to 0.5% smaller and picks up a small roll.
            let arcsec = (1.0f64 / 3600.0).to_radians();
            assert!(
                err.x.abs() < 0.01 * arcsec
                    && (err.y - expected_y).abs() <= 0.005 * expected_y + 0.01 * arcsec
                    && err.z.abs() < 0.5 * arcsec,
                "{mode}: error {err:?} rad, expected y {expected_y}"
            );
            checked += 1;
        }
        assert_eq!(checked, 50);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// One emulator + daemon pair over a pty, learning in `mode`.
struct PtyRun {
    dir: PathBuf,
}

/// What a run measured on its last third.
#[derive(Debug, Clone, Copy)]
struct Scored {
    residual_px: f64,
    distortion_px: f64,
    attitude: AttitudeStats,
}

fn start_pair(
    distortion: &str,
    label: &str,
    mode: &str,
    extra: &[&str],
) -> (Sim, Daemon, UdpSocket, PtyRun) {
    let dir = scratch(&format!("case2-{distortion}-{label}"));
    let (link, truth) = (dir.join("stu0"), dir.join("truth.csv"));
    let ref_port = free_port().to_string();
    let exposures = EXPOSURES.to_string();
    let sim = Sim::spawn(&[
        "--uart",
        "pty",
        "--link",
        link.to_str().unwrap(),
        "--rate",
        "100",
        "--exposures",
        &exposures,
        "--slew-rate",
        "0.2",
        "--distortion",
        distortion,
        "--amplitude-px",
        "0.1",
        "--no-tracker-attitude",
        "--seed",
        "3",
        "--ref-udp",
        &ref_port,
        "--truth",
        truth.to_str().unwrap(),
    ]);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut args: Vec<String> = [
        "--input",
        "uart",
        "--device",
        link.to_str().unwrap(),
        "--learning",
        mode,
        "--reference-listen",
        &format!("127.0.0.1:{ref_port}"),
        "--udp",
        &ground.local_addr().unwrap().to_string(),
        "--log-dir",
        dir.to_str().unwrap(),
        "--checkpoint",
        dir.join("model.ckpt").to_str().unwrap(),
        // One fixed sigma for every mode: the modes compare on the same kernel, and the run does
        // not depend on when the background sigma search happens to finish.
        "--set",
        "model.sigma=\"10\"",
        // The estimator pinned, so that a change of `model.estimator`'s default cannot move
        // these figures (measured with the GRNN).
        "--set",
        "model.estimator=\"grnn\"",
        // The map's refresh cadence pinned for every mode: the background refresh installs a
        // new map every this many samples, and `self` (whose references are solved from the
        // corrected stars) is sensitive to when that lands relative to the exposures. On an
        // idle machine the default 300 measured self 0.131 of the distortion, external 0.105
        // (1.24x), the same run beside a build 0.120 / 0.106; at 100, self 0.119 and external
        // 0.104-0.105 both idle and beside a build (1.13-1.14x); at 1 000, 1.15x; at 3 000,
        // 1.16x.
        "--set",
        "model.refresh_every_samples=100",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(extra.iter().map(|s| s.to_string()));
    let daemon = Daemon::run(&args, None);
    (sim, daemon, ground, PtyRun { dir })
}

/// Score a finished run on its last third: gauge-free residual `r = corrected - measured + d`
/// and distortion `d` per exposure on the truth CSV, and the forwarded attitude (the lossless
/// log) against the true attitude.
fn score(run: &PtyRun) -> Scored {
    let (_, truth) = read_truth(&run.dir.join("truth.csv"));
    let from = EXPOSURES * 2 / 3;
    let stars =
        daemon_support::star_residuals(&truth, &run.dir.join("corrected.csv"), |e| e >= from);
    let vectors = |pick: fn(&daemon_support::StarResidual) -> [f64; 2]| -> Vec<StarVector> {
        stars
            .iter()
            .map(|s| StarVector {
                exposure: s.exposure,
                x_px: s.x_meas_px,
                y_px: s.y_meas_px,
                v: pick(s),
            })
            .collect()
    };
    let (residual_px, n) = gauge_free_rms(&vectors(|s| s.r));
    let (distortion_px, _) = gauge_free_rms(&vectors(|s| s.d));
    assert!(n > 10_000, "only {n} stars scored");
    let truth_q: HashMap<u64, UnitQuaternion<f64>> = truth
        .iter()
        .map(|r| (r.u("exposure"), truth_quat(r)))
        .collect();
    let (_, attitude_rows) = read_truth(&run.dir.join("corrected_attitude.csv"));
    let errors: Vec<_> = attitude_rows
        .iter()
        .filter(|a| a.u("valid") == 1 && a.u("exposure") >= from)
        .filter_map(|a| {
            let q = truth_q.get(&a.u("exposure"))?;
            Some(error_vector(&truth_quat(a), q))
        })
        .collect();
    assert!(errors.len() > 800, "{} attitudes scored", errors.len());
    Scored {
        residual_px,
        distortion_px,
        attitude: attitude_stats(&errors),
    }
}

/// Off, external, bootstrap (default and raw) and self on one distortion, concurrently; each
/// scored.
/// Held by each pty comparison and by the 100k-exposure replay, so that the pty runs, whose
/// `self` figures depend on the daemon getting its CPU in time, never share the 2 cores with
/// the replay (measured: `self` / external 1.17 alone, 1.26 beside the replay in a CI run).
static CPU_HEAVY: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn compare_modes(distortion: &str) -> HashMap<&'static str, Scored> {
    let _alone = CPU_HEAVY.lock().unwrap_or_else(|e| e.into_inner());
    let modes: [(&str, &str, &[&str]); 5] = [
        ("off", "off", &[]),
        ("external", "external", &[]),
        ("bootstrap", "bootstrap", &[]),
        (
            "bootstrap-raw",
            "bootstrap",
            &["--set", "learning.bootstrap_positions=raw"],
        ),
        ("self", "self", &[]),
    ];
    let mut running = Vec::new();
    for (label, mode, extra) in modes {
        running.push((label, start_pair(distortion, label, mode, extra)));
    }
    let mut out = HashMap::new();
    for (mode, (sim, mut daemon, ground, run)) in running {
        assert!(sim.wait(Duration::from_secs(90)), "{mode}: stu-sim failed");
        // The daemon has read everything once the pty is gone; let it log the last exposures.
        let deadline = Instant::now() + Duration::from_secs(10);
        let log = run.dir.join("corrected_attitude.csv");
        let mut last_len = 0;
        while Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(300));
            let len = std::fs::metadata(&log).map(|m| m.len()).unwrap_or(0);
            if len == last_len && len > 0 {
                break;
            }
            last_len = len;
        }
        daemon.signal(libc::SIGTERM);
        assert!(
            daemon.wait(Duration::from_secs(10)),
            "{mode}: daemon did not stop cleanly"
        );
        drop(ground);
        let s = score(&run);
        eprintln!(
            "{distortion} {mode}: gauge-free residual {:.4} px of {:.4} px ({:.3}); attitude cross {:.3}\" roll {:.2}\"",
            s.residual_px,
            s.distortion_px,
            s.residual_px / s.distortion_px,
            s.attitude.cross_rms_arcsec,
            s.attitude.roll_rms_arcsec
        );
        let _ = std::fs::remove_dir_all(&run.dir);
        out.insert(mode, s);
    }
    out
}

/// `self_bar`: the largest ratio of `self`'s residual to `external`'s the run must meet (1.2;
/// the call sites say what is measured).
fn assert_case2_bars(distortion: &str, self_bar: f64) -> HashMap<&'static str, Scored> {
    let s = compare_modes(distortion);
    let (off, ext, boot, own) = (s["off"], s["external"], s["bootstrap"], s["self"]);
    eprintln!(
        "{distortion}: self / external {:.3}",
        own.residual_px / ext.residual_px
    );
    assert!(
        boot.residual_px <= 0.2 * boot.distortion_px,
        "{distortion}: bootstrap leaves {:.4} px of {:.4} px",
        boot.residual_px,
        boot.distortion_px
    );
    assert!(
        own.residual_px <= self_bar * ext.residual_px,
        "{distortion}: self {:.4} px vs external {:.4} px",
        own.residual_px,
        ext.residual_px
    );
    // Required: cross-boresight and roll no worse than learning off on the
    // same run (roll measured 8-9% below off with the `self` defaults).
    for (mode, m) in [("bootstrap", boot), ("self", own)] {
        assert!(
            m.attitude.cross_rms_arcsec <= off.attitude.cross_rms_arcsec
                && m.attitude.roll_rms_arcsec <= off.attitude.roll_rms_arcsec,
            "{distortion} {mode}: attitude {:?} vs learning off {:?}",
            m.attitude,
            off.attitude
        );
    }
    s
}

#[test]
#[ignore = "full tier: five daemon and emulator pairs over ptys, about 45 s"]
fn case2_over_a_pty_paper_distortion() {
    // The bar: `self` within 1.2x of `external`. With each star's reference solved from the
    // stars outside 120 px of it, weighted by the map's sample count there (the `self`
    // defaults), and the refresh cadence pinned (see `start_pair`), `self` measured 1.13-1.14x
    // external over the pty (self 0.118-0.119 of the distortion, external 0.104-0.105), idle
    // and beside a build; 1.28-1.41x with plain leave-one-out references.
    let s = assert_case2_bars("paper", 1.2);
    // The paper's pattern slopes at the centre (a 0.12% plate scale), so the scheme as written
    // (raw centroids, F = 0 assumed in N0) teaches the map F = 0 there: biased well beyond the
    // iterated default.
    let (raw, boot) = (s["bootstrap-raw"], s["bootstrap"]);
    assert!(
        raw.residual_px > 2.0 * boot.residual_px,
        "bootstrap as written {:.4} px vs default {:.4} px",
        raw.residual_px,
        boot.residual_px
    );
}

#[test]
#[ignore = "full tier: five daemon and emulator pairs over ptys, about 45 s"]
fn case2_over_a_pty_radial_distortion() {
    // The same bar: `self` measured 1.071-1.089x external over the pty (self 0.164-0.166,
    // external 0.151-0.154 of the distortion; 1.085x idle with the pinned refresh cadence);
    // 1.15-1.27x with plain leave-one-out references.
    let s = assert_case2_bars("radial", 1.2);
    // Radial is flat at the centre (F ~ r^3): the N0 assumption nearly holds and the scheme as
    // written comes close to the same bar (0.21-0.23 measured).
    let raw = s["bootstrap-raw"];
    assert!(
        raw.residual_px <= 0.25 * raw.distortion_px,
        "radial: bootstrap as written leaves {:.4} px of {:.4} px",
        raw.residual_px,
        raw.distortion_px
    );
}

/// The rigid part of a map, fitted here independently of the daemon's own gauge code: the
/// map's correction sampled on a 65 x 65 grid, 8 px apart, symmetric about the detector centre,
/// and the least-squares shift `(t_x, t_y)` and small roll `w` of `d = t + w (-y, x)` (on a grid
/// symmetric about the origin the normal equations are diagonal: `t` is the mean displacement,
/// `w = sum(x d_y - y d_x) / sum(x^2 + y^2)`); `rms_px` is that motion's RMS over the grid.
struct Rigid {
    shift_px: [f64; 2],
    roll_rad: f64,
    rms_px: f64,
}

fn least_squares_rigid(m: &stu_hil::estimators::grnn::online::OnlineGrnn, p: &Covariates) -> Rigid {
    let points: Vec<(f64, f64, [f64; 2])> = (-32..=32)
        .flat_map(|j| (-32..=32).map(move |i| (8.0 * f64::from(i), 8.0 * f64::from(j))))
        .map(|(x, y)| {
            let d = m
                .estimate(x, y, p)
                .expect("the map answers on the whole detector");
            (x, y, d)
        })
        .collect();
    let n = points.len() as f64;
    let t = [
        points.iter().map(|q| q.2[0]).sum::<f64>() / n,
        points.iter().map(|q| q.2[1]).sum::<f64>() / n,
    ];
    let w = points
        .iter()
        .map(|(x, y, d)| x * d[1] - y * d[0])
        .sum::<f64>()
        / points.iter().map(|(x, y, _)| x * x + y * y).sum::<f64>();
    let ms = points
        .iter()
        .map(|(x, y, _)| (t[0] - w * y).powi(2) + (t[1] + w * x).powi(2))
        .sum::<f64>()
        / n;
    Rigid {
        shift_px: t,
        roll_rad: w,
        rms_px: ms.sqrt(),
    }
}

/// Copy the newest checkpoint (written atomically by rename) and load it.
fn snapshot(path: &Path, copy: &Path) -> Option<stu_hil::estimators::grnn::online::OnlineGrnn> {
    std::fs::copy(path, copy).ok()?;
    let layout = OnlineGrnnConfig::new(Detector::default());
    let _ = std::fs::remove_file(copy.with_extension("ckpt.prev"));
    stu_hil::estimators::checkpoint::load(copy, &layout)
        .ok()
        .flatten()
        .map(|l| l.model)
}

#[test]
#[ignore = "full tier: two 100 000-exposure replays, about 1.5 minutes"]
fn reference_free_replay_of_100k_exposures_keeps_the_map_rigid_free() {
    reference_free_replay(100_000);
}

#[test]
fn reference_free_replay_of_15k_exposures_keeps_the_map_rigid_free() {
    reference_free_replay(15_000);
}

/// `exposures` at 100 Hz (`legendre:5`, a misalignment of 20", -10", 60") replayed with `self`
/// and `bootstrap` learning, the checkpoints read as they are written: the served map's rigid
/// component stays below 0.005 px at every one; the data `self` learned carry a rigid component
/// below 0.0075 px from 50 000 samples on and, after a full 10^5 exposures (1.2 x 10^6 samples),
/// below 0.002 px at the end.
fn reference_free_replay(exposures: u64) {
    let _alone = CPU_HEAVY.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch(&format!("case2-replay-{exposures}"));
    let count = exposures.to_string();
    let raw = dir.join("raw.bin");
    let sim = Sim::spawn(&[
        "--out-file",
        raw.to_str().unwrap(),
        "--rate",
        "0",
        "--exposure-interval",
        "0.01",
        "--exposures",
        &count,
        "--no-tracker-attitude",
        "--distortion",
        "legendre:5",
        "--misalign-arcsec",
        "20,-10,60",
        "--seed",
        "9",
    ]);
    assert!(sim.wait(Duration::from_secs(120)));
    let p = Covariates::default();
    for mode in ["self", "bootstrap"] {
        let ckpt = dir.join(format!("{mode}.ckpt"));
        let port = free_port();
        let args: Vec<String> = [
            "--input",
            "replay",
            "--replay",
            raw.to_str().unwrap(),
            "--replay-pace",
            "fast",
            "--learning",
            mode,
            "--udp",
            &format!("127.0.0.1:{port}"),
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--set",
            "checkpoint.every_s=0.05",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let mut daemon = Daemon::run(&args, None);
        let copy = dir.join("snapshot.ckpt");
        let mut seen: Vec<u64> = Vec::new();
        // The served map (rigid-free gauge) for both modes; for `self` also the learned data
        // themselves (free gauge): its references are then not feeding a rotation back into the
        // map. `bootstrap` data hold the N0 gauge instead (the distortion at the centre).
        let mut worst: f64 = 0.0;
        let mut worst_data: f64 = 0.0;
        let mut last_data: f64 = 0.0;
        let mut check = |model: stu_hil::estimators::grnn::online::OnlineGrnn,
                         seen: &mut Vec<u64>| {
            if seen.last() == Some(&model.samples_learned()) || model.samples_learned() == 0 {
                return;
            }
            seen.push(model.samples_learned());
            // As the daemon serves it (rigid-free gauge), and as the learned data hold it.
            for gauge in [Gauge::RigidFree, Gauge::Free] {
                let mut m = model.clone();
                m.set_gauge(gauge);
                m.refresh();
                let rigid = least_squares_rigid(&m, &p);
                let rms = rigid.rms_px;
                match gauge {
                    Gauge::RigidFree => worst = worst.max(rms),
                    // Held once the map has settled (the first few thousand samples are noisy).
                    Gauge::Free if m.samples_learned() >= 50_000 => {
                        worst_data = worst_data.max(rms);
                        last_data = rms;
                    }
                    Gauge::Free => {}
                }
                eprintln!(
                    "{mode}: {} samples, {} gauge: rigid component {rms:.5} px (shift {:.4}, {:.4} px, roll {:.2}\")",
                    m.samples_learned(),
                    gauge.name(),
                    rigid.shift_px[0],
                    rigid.shift_px[1],
                    rigid.roll_rad.to_degrees() * 3600.0
                );
            }
        };
        // A bound on a hang, not a speed target: under `auto` the lattice GP serves and a replay
        // refreshes in step (36 s per mode alone here, over 60 s beside another test).
        let deadline = Instant::now() + Duration::from_secs(240);
        let ended = loop {
            if let Ok(Some(status)) = daemon.0.try_wait() {
                break status.success();
            }
            if Instant::now() > deadline {
                panic!("{mode}: replay did not finish");
            }
            if let Some(model) = snapshot(&ckpt, &copy) {
                check(model, &mut seen);
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        assert!(ended, "{mode}: the daemon failed");
        if let Some(model) = snapshot(&ckpt, &copy) {
            check(model, &mut seen);
        }
        eprintln!(
            "{mode}: {} checkpoints, rigid component at most {worst:.6} px served, {worst_data:.5} px in the data",
            seen.len()
        );
        assert!(
            seen.len() >= 5,
            "{mode}: only {} checkpoints seen",
            seen.len()
        );
        assert!(
            *seen.last().unwrap() > 5 * exposures,
            "{mode}: {} samples learned",
            seen.last().unwrap()
        );
        assert!(worst < 0.005, "{mode}: rigid component up to {worst:.5} px");
        if mode == "self" {
            // Measured: a transient that peaks at 0.0051 px near 10^5 samples, then decays to
            // 0.0007 px by 1.2 x 10^6 (no drift along the gauge direction).
            assert!(
                worst_data < 0.0075,
                "self: the learned data carry a rigid component up to {worst_data:.5} px"
            );
            assert!(
                exposures < 100_000 || last_data < 0.002,
                "self: the learned data end with a rigid component of {last_data:.5} px"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn calibrate_record_learns_from_a_truth_free_recording() {
    // The raw stream of a tracker (paper 0.1 px, thermal terms off so the truth is the shape),
    // learned offline by each source; the exported grid scored gauge-free on a grid of true
    // positions against the shape itself (eq 12-13 evaluated directly).
    use stu_hil::measurement::distortion::{DistortionGrid, Shape, ShapeField};
    use stu_hil::studies::case2::grid_gauge_free;
    let dir = scratch("case2-record");
    let (raw, truth) = (dir.join("raw.bin"), dir.join("truth.csv"));
    let sim = Sim::spawn(&[
        "--out-file",
        raw.to_str().unwrap(),
        "--truth",
        truth.to_str().unwrap(),
        "--rate",
        "0",
        "--exposure-interval",
        "0.01",
        "--exposures",
        "3000",
        "--no-tracker-attitude",
        "--plate-scale-ppm-per-c",
        "0",
        "--ccd-shift-px-per-c",
        "0,0",
        "--seed",
        "4",
    ]);
    assert!(sim.wait(Duration::from_secs(60)));
    let detector = Detector::default();
    let shape = ShapeField::new(Shape::Paper, &detector, 0.1);
    let p = Covariates::default();
    for (mode, extra) in [
        ("external", vec!["--references", truth.to_str().unwrap()]),
        ("bootstrap", vec![]),
        ("self", vec![]),
    ] {
        let grid = dir.join(format!("{mode}.csv"));
        let status = std::process::Command::new(env!("CARGO_BIN_EXE_stu-hil"))
            .args(["calibrate-record", "--record", raw.to_str().unwrap()])
            .args(["--learning", mode, "--export-grid", grid.to_str().unwrap()])
            .args(&extra)
            .status()
            .unwrap();
        assert!(status.success(), "{mode}: calibrate-record failed");
        let learned = DistortionGrid::read_csv(&grid).unwrap();
        let (r, d) = grid_gauge_free(&shape, &GridEstimator(learned), &detector, 101, &p);
        eprintln!("calibrate-record {mode}: gauge-free residual {r:.4} px of {d:.4} px");
        assert!(r < 0.3 * d, "{mode}: {r:.4} px left of {d:.4} px");
    }
    // A source that needs what is not given is refused, with a non-zero exit.
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["calibrate-record", "--record", raw.to_str().unwrap()])
        .args(["--learning", "external"])
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(!status.success());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A distortion grid read back, as an estimator of what the tracker adds at a measured position.
struct GridEstimator(stu_hil::measurement::distortion::DistortionGrid);

impl stu_hil::estimators::interface::ErrorEstimator for GridEstimator {
    fn estimate(&self, x: f64, y: f64, _: &Covariates) -> Option<[f64; 2]> {
        Some(self.0.interpolate(x, y))
    }
}
