//! The pixel-phase (S-curve) term (`model.s_curve`, `calibrate --s-curve`), scored
//! against the emulator's truth: the S-curve harmonic left in the residual is fitted here by an
//! independent least-squares fit on the truth CSV (the first harmonic of the true position's
//! pixel phase, `sim/truth.rs`), not by the module under test.
//!
//! - acceptance: stu-sim `--s-curve-px 0.03` on the paper distortion over a pty, external
//!   learning, 3 000 exposures, the daemon with `model.s_curve` on and off;
//! - harmless: with no S-curve, `model.s_curve = true` leaves no more than 2% more (in-process,
//!   deterministic: the same exposures for both models);
//! - offline: `simulate-samples --s-curve-px` then `calibrate --s-curve` recovers the amplitude.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::{collect_attitude, free_port, Daemon};
use sim_support::*;
use std::collections::HashMap;
use std::f64::consts::TAU;
use std::net::UdpSocket;
use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::time::Duration;
use stu_hil::estimators::grnn::online::{LiveEstimator, OnlineGrnn, OnlineGrnnConfig};
use stu_hil::estimators::phase::PhaseModel;
use stu_hil::measurement::attitude::Gate;
use stu_hil::measurement::catalog::Catalog;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::measurement::geometry::attitude_from_boresight;
use stu_hil::pipeline::{LearningSource, NoiseModel, Pipeline, PipelineSettings};
use stu_hil::support::rng::SimRng;
use stu_protocols::{Exposure, Star};

/// Injected S-curve amplitude, px (docs/estimators.md, "Pixel phase").
const S_CURVE_PX: f64 = 0.03;

/// The emulator's pixel phase, restated from `sim/truth.rs` (zero at pixel centres).
fn phase(v: f64) -> f64 {
    v - (v.floor() + 0.5)
}

/// Least-squares fit of `r = c + a sin(2 pi phi) + b cos(2 pi phi)`: the amplitude
/// `hypot(a, b)` of the first harmonic in `phi` (a 3 x 3 normal-equation solve by nalgebra).
fn first_harmonic(points: &[(f64, f64)]) -> f64 {
    let mut n = nalgebra::Matrix3::<f64>::zeros();
    let mut b = nalgebra::Vector3::<f64>::zeros();
    for &(phi, r) in points {
        let f = nalgebra::Vector3::new(1.0, (TAU * phi).sin(), (TAU * phi).cos());
        n += f * f.transpose();
        b += f * r;
    }
    let c = n.lu().solve(&b).expect("phases spread over the circle");
    c[1].hypot(c[2])
}

/// What a scored run left: distortion and residual RMS per star (px, both axes), and the first
/// S-curve harmonic of the residual per axis (px).
#[derive(Debug, Clone, Copy)]
struct Scored {
    rms_d: f64,
    rms_r: f64,
    harmonic_px: [f64; 2],
    stars: usize,
}

/// One scored star: true position (px), distortion `d` and residual `r = d - d_hat` (px).
type StarRow = (f64, f64, [f64; 2], [f64; 2]);

/// A true centroid and its distortion (px).
type TrueStar = (f64, f64, [f64; 2]);

/// Score residuals with their true positions.
fn score(rows: &[StarRow]) -> Scored {
    let n = rows.len().max(1) as f64;
    let rms = |f: &dyn Fn(&StarRow) -> [f64; 2]| {
        (rows
            .iter()
            .map(|r| {
                let v = f(r);
                v[0] * v[0] + v[1] * v[1]
            })
            .sum::<f64>()
            / n)
            .sqrt()
    };
    let fx: Vec<(f64, f64)> = rows.iter().map(|r| (phase(r.0), r.3[0])).collect();
    let fy: Vec<(f64, f64)> = rows.iter().map(|r| (phase(r.1), r.3[1])).collect();
    Scored {
        rms_d: rms(&|r| r.2),
        rms_r: rms(&|r| r.3),
        harmonic_px: [first_harmonic(&fx), first_harmonic(&fy)],
        stars: rows.len(),
    }
}

/// stu-sim on a pty (UART), the paper distortion with `--s-curve-px s_curve_px`, 3 000
/// exposures at 150 a second; `stu-hil run` learning from the reference feed with a fixed 15 px
/// sigma and the GRNN pinned (so the comparison does not depend on when a background sigma
/// search or estimator ranking finishes) and `model.s_curve = s_curve_on`. Scored on the second
/// half of the exposures.
fn pty_run(name: &str, s_curve_px: f64, s_curve_on: bool) -> Scored {
    let exposures: u64 = 3000;
    let dir = scratch(&format!("s-curve-{name}"));
    let (link, truth) = (dir.join("stu0"), dir.join("truth.csv"));
    let ref_port = free_port().to_string();
    let (l, t, e, a) = (
        link.to_str().unwrap(),
        truth.to_str().unwrap(),
        exposures.to_string(),
        s_curve_px.to_string(),
    );
    let sim = Sim::spawn(&[
        "--uart",
        "pty",
        "--link",
        l,
        "--rate",
        "150",
        "--exposure-interval",
        "0.1",
        "--exposures",
        &e,
        "--slew-rate",
        "0.5",
        "--seed",
        "5",
        "--ref-udp",
        &ref_port,
        "--truth",
        t,
        "--plate-scale-ppm-per-c",
        "0",
        "--ccd-shift-px-per-c",
        "0,0",
        "--distortion",
        "paper",
        "--s-curve-px",
        &a,
    ]);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let args: Vec<String> = [
        "--input",
        "uart",
        "--device",
        l,
        "--reference-listen",
        &format!("127.0.0.1:{ref_port}"),
        "--udp",
        &ground.local_addr().unwrap().to_string(),
        "--log-dir",
        &dir.display().to_string(),
        "--checkpoint",
        &dir.join("model.ckpt").display().to_string(),
        "--sigma",
        "15",
        "--set",
        "model.estimator=\"grnn\"",
        "--set",
        &format!("model.s_curve={s_curve_on}"),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut daemon = Daemon::run(&args, None);
    let packets = collect_attitude(&ground, Duration::from_secs(90), |p| {
        p.last()
            .is_some_and(|a| u64::from(a.counter) + 1 >= exposures)
    });
    assert!(sim.wait(Duration::from_secs(60)));
    daemon.signal(libc::SIGTERM);
    assert!(
        daemon.wait(Duration::from_secs(10)),
        "{name}: no clean stop"
    );
    assert!(
        packets.len() as u64 >= exposures * 9 / 10,
        "{name}: {} attitude packets for {exposures} exposures",
        packets.len()
    );
    let (_, truth_rows) = read_truth(&truth);
    let by_key: HashMap<(u64, u64), &Row> = truth_rows
        .iter()
        .map(|r| ((r.u("exposure"), r.u("hip_reported")), r))
        .collect();
    let (_, corrected) = read_truth(&dir.join("corrected.csv"));
    let rows: Vec<_> = corrected
        .iter()
        .filter(|c| c.u("exposure") >= exposures / 2)
        .filter_map(|c| {
            let t = by_key.get(&(c.u("exposure"), c.u("hip")))?;
            if t.u("hip") != t.u("hip_reported") {
                return None;
            }
            let (xt, yt) = (t.f("x_true_px"), t.f("y_true_px"));
            let d = [t.f("x_dist_px") - xt, t.f("y_dist_px") - yt];
            let r = [
                c.f("x_corr_px") - c.f("x_meas_px") + d[0],
                c.f("y_corr_px") - c.f("y_meas_px") + d[1],
            ];
            Some((xt, yt, d, r))
        })
        .collect();
    let scored = score(&rows);
    assert!(
        scored.stars > 10_000,
        "{name}: only {} stars scored",
        scored.stars
    );
    let _ = std::fs::remove_dir_all(&dir);
    scored
}

#[test]
fn the_daemon_learns_the_s_curve_that_the_smooth_map_cannot_see() {
    let (smooth, with_phase) = std::thread::scope(|s| {
        let a = s.spawn(|| pty_run("smooth-only", S_CURVE_PX, false));
        let b = s.spawn(|| pty_run("with-phase", S_CURVE_PX, true));
        (a.join().unwrap(), b.join().unwrap())
    });
    eprintln!(
        "s-curve {S_CURVE_PX} px, paper distortion RMS {:.4} px: smooth map alone leaves {:.4} px RMS, first harmonic {:.4}, {:.4} px; with model.s_curve {:.4} px RMS, first harmonic {:.4}, {:.4} px ({} and {} stars)",
        smooth.rms_d,
        smooth.rms_r,
        smooth.harmonic_px[0],
        smooth.harmonic_px[1],
        with_phase.rms_r,
        with_phase.harmonic_px[0],
        with_phase.harmonic_px[1],
        smooth.stars,
        with_phase.stars,
    );
    // The smooth map cannot see it: most of the injected harmonic is left (so the bar below
    // measures the phase term, not the kernel).
    for a in smooth.harmonic_px {
        assert!(a > 0.7 * S_CURVE_PX, "smooth map alone: {a} px left");
    }
    // The bar: at most 0.2 of the injected amplitude left, on each axis.
    for a in with_phase.harmonic_px {
        assert!(a <= 0.2 * S_CURVE_PX, "with model.s_curve: {a} px left");
    }
    assert!(
        with_phase.rms_r < smooth.rms_r,
        "total left: {:.4} px with the phase term vs {:.4} px without",
        with_phase.rms_r,
        smooth.rms_r
    );
}

/// Exposures of real catalogue stars along a slew through `field`, with the emulator's
/// magnitude-dependent noise (0.05 px at V = 5, as `10^(0.2 (V - 5))`), plus an optional
/// S-curve of the true position's phase. Returns the exposure, its true attitude and the true
/// centroids with their distortion.
fn exposure(
    catalog: &Catalog,
    k: u32,
    rng: &mut SimRng,
    field: &ShapeField,
    s_curve_px: f64,
) -> (Exposure, nalgebra::UnitQuaternion<f64>, Vec<TrueStar>) {
    let q = attitude_from_boresight(0.3 + 0.002 * f64::from(k), 0.4, 0.2 + 0.01 * f64::from(k));
    let d = Detector::default();
    let mut truth = Vec::new();
    let stars = catalog
        .stars_in_view(&q, &d, 7.0, 2026.0)
        .iter()
        .map(|s| {
            let f = field.offset_px(s.x_px, s.y_px, &Covariates::default());
            let dist = [
                f[0] + s_curve_px * (TAU * phase(s.x_px)).sin(),
                f[1] + s_curve_px * (TAU * phase(s.y_px)).sin(),
            ];
            truth.push((s.x_px, s.y_px, dist));
            let sigma = (0.05 * 10f64.powf(0.2 * (s.star.vmag - 5.0))).min(2.0);
            Star {
                hip: s.star.hip,
                x_px: s.x_px + dist[0] + sigma * rng.normal(),
                y_px: s.y_px + dist[1] + sigma * rng.normal(),
                mag: s.star.vmag,
            }
        })
        .collect();
    let e = Exposure {
        counter: k,
        time_us: 0,
        ccd_temp_c: 20.0,
        optics_temp_c: 20.0,
        attitude: None,
        stars,
    };
    (e, q, truth)
}

/// The pipeline in process: learn from the true attitude on 1 500 exposures, then score 300
/// fresh ones (the same seeds for every model, so models differ only in what they learned).
fn in_process(s_curve_px: f64, phase: Option<PhaseModel>) -> Scored {
    in_process_with(s_curve_px, phase, LiveEstimator::Grnn)
}

/// [`in_process`] with the live model serving `estimator`.
fn in_process_with(s_curve_px: f64, phase: Option<PhaseModel>, estimator: LiveEstimator) -> Scored {
    let catalog = Arc::new(Catalog::hipparcos().unwrap());
    let d = Detector::default();
    let settings = PipelineSettings {
        detector: d,
        q_stu_body: nalgebra::UnitQuaternion::identity(),
        epoch_jyear: 2026.0,
        noise: NoiseModel::default(),
        gate: Gate::default(),
        max_learn_error_px: 2.0,
        refresh_every_samples: 300,
    };
    let mut model = OnlineGrnn::new(OnlineGrnnConfig::new(d), 15.0).unwrap();
    model.set_estimator(estimator);
    let mut p =
        Pipeline::new(catalog.clone(), settings, model, LearningSource::External).with_phase(phase);
    let field = ShapeField::new(Shape::Paper, &d, 0.1);
    let mut rng = SimRng::new(2);
    for k in 0..1500 {
        let (e, q, _) = exposure(&catalog, k, &mut rng, &field, s_curve_px);
        let out = p.correct(&e);
        p.learn(&out, &q, &mut Vec::new());
    }
    p.model_mut().refresh();
    let mut rows = Vec::new();
    for k in 2000..2300 {
        let (e, _, truth) = exposure(&catalog, k, &mut rng, &field, s_curve_px);
        let out = p.correct(&e);
        for s in &out.stars {
            let Some(&(xt, yt, dist)) = e
                .stars
                .iter()
                .position(|m| m.hip == s.hip)
                .map(|i| &truth[i])
            else {
                continue;
            };
            let dhat = [s.x_meas_px - s.x_corr_px, s.y_meas_px - s.y_corr_px];
            rows.push((xt, yt, dist, [dist[0] - dhat[0], dist[1] - dhat[1]]));
        }
    }
    score(&rows)
}

#[test]
fn the_phase_term_is_harmless_without_an_s_curve() {
    let off = in_process(0.0, None);
    let on = in_process(0.0, Some(PhaseModel::new(3).unwrap()));
    eprintln!(
        "no S-curve, paper distortion RMS {:.4} px: left {:.5} px (s_curve off), {:.5} px (on); harmonic {:.5}/{:.5} vs {:.5}/{:.5} px",
        off.rms_d, off.rms_r, on.rms_r, off.harmonic_px[0], off.harmonic_px[1], on.harmonic_px[0], on.harmonic_px[1]
    );
    assert!(off.stars > 2000);
    assert!(
        on.rms_r <= 1.02 * off.rms_r,
        "{:.5} px with the phase term vs {:.5} px without",
        on.rms_r,
        off.rms_r
    );
    // And in the same setup with an S-curve, it is what removes it.
    let scurve_off = in_process(S_CURVE_PX, None);
    let scurve_on = in_process(S_CURVE_PX, Some(PhaseModel::new(3).unwrap()));
    eprintln!(
        "S-curve {S_CURVE_PX} px in process: left {:.5} px (off), {:.5} px (on); harmonic {:.5}/{:.5} vs {:.5}/{:.5} px",
        scurve_off.rms_r, scurve_on.rms_r, scurve_off.harmonic_px[0], scurve_off.harmonic_px[1], scurve_on.harmonic_px[0], scurve_on.harmonic_px[1]
    );
    for a in scurve_on.harmonic_px {
        assert!(a <= 0.2 * S_CURVE_PX, "{a} px left");
    }
}

/// The phase term learned jointly with the live lattice GP: it still removes the
/// S-curve, and the smooth map it leaves is no worse than the GRNN's.
#[test]
fn the_phase_term_works_with_the_live_lattice_gp() {
    let grnn = in_process(S_CURVE_PX, Some(PhaseModel::new(3).unwrap()));
    let gp = in_process_with(
        S_CURVE_PX,
        Some(PhaseModel::new(3).unwrap()),
        LiveEstimator::LatticeGp,
    );
    eprintln!(
        "S-curve {S_CURVE_PX} px with the lattice GP: left {:.5} px (GRNN {:.5} px); harmonic {:.5}/{:.5} px",
        gp.rms_r, grnn.rms_r, gp.harmonic_px[0], gp.harmonic_px[1]
    );
    for a in gp.harmonic_px {
        assert!(a <= 0.2 * S_CURVE_PX, "{a} px left");
    }
    assert!(
        gp.rms_r <= grnn.rms_r,
        "{:.5} px vs {:.5} px",
        gp.rms_r,
        grnn.rms_r
    );
}

fn stu_hil(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(args)
        .output()
        .expect("run stu-hil")
}

/// `[x, y]` coefficient rows `(harmonic, sin, cos)` of an S-curve CSV, read here by hand.
fn read_coefficients(path: &Path) -> [Vec<(u32, f64, f64)>; 2] {
    let text = std::fs::read_to_string(path).expect("s-curve csv");
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("axis,harmonic,sin_px,cos_px"));
    let mut out = [Vec::new(), Vec::new()];
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        let axis = usize::from(f[0] == "y");
        out[axis].push((
            f[1].parse().unwrap(),
            f[2].parse().unwrap(),
            f[3].parse().unwrap(),
        ));
    }
    out
}

#[test]
fn calibrate_recovers_the_injected_s_curve_offline() {
    let dir = scratch("s-curve-offline");
    let samples = dir.join("samples.csv");
    let grid = dir.join("grid.csv");
    let s = samples.to_str().unwrap();
    let out = stu_hil(&[
        "simulate-samples",
        "--out",
        s,
        "--count",
        "4500",
        "--noise",
        "0.02",
        "--s-curve-px",
        &S_CURVE_PX.to_string(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = stu_hil(&[
        "calibrate",
        "--samples",
        s,
        "--estimator",
        "exact",
        "--sigma",
        "auto",
        "--s-curve",
        "--export-grid",
        grid.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    eprintln!("{stderr}");
    let c = read_coefficients(&dir.join("grid.s-curve.csv"));
    // The emulator's S-curve is A sin(2 pi phi) per axis: the sine coefficient of the first
    // harmonic is A; everything else is zero. 0.02 px noise on 4 500 samples gives a standard
    // error of 0.0004 px per coefficient.
    for (axis, rows) in c.iter().enumerate() {
        assert_eq!(
            rows.len(),
            stu_hil::estimators::phase::DEFAULT_HARMONICS,
            "{rows:?}"
        );
        let (k, sin, cos) = rows[0];
        assert_eq!(k, 1);
        assert!(
            (sin - S_CURVE_PX).abs() < 0.1 * S_CURVE_PX,
            "axis {axis}: sin {sin} px vs injected {S_CURVE_PX}"
        );
        assert!(cos.abs() < 0.002, "axis {axis}: cos {cos}");
        for &(k, s, c) in &rows[1..] {
            assert!(s.hypot(c) < 0.003, "axis {axis} harmonic {k}: {s}, {c}");
        }
    }
    // Without --s-curve no coefficients are written.
    let plain = dir.join("plain.csv");
    let out = stu_hil(&[
        "calibrate",
        "--samples",
        s,
        "--estimator",
        "exact",
        "--sigma",
        "20",
        "--export-grid",
        plain.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    assert!(!dir.join("plain.s-curve.csv").exists());
    let _ = std::fs::remove_dir_all(&dir);
}
