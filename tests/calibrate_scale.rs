//! `calibrate` at scale, end to end as a user runs it (docs/calibrate.md, "Scale"): the streaming
//! path at a small size (forced with `--stream-above`), several files and a directory, outlier
//! gating on the stream, errors naming `file:line`, the progress bar, `--save-model` and `model
//! merge` of N models against the all-at-once fit.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod calibrate_support;

use calibrate_support::{stu_hil, write_truth_query};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use stu_hil::estimators::interface::ErrorEstimator;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::support::rng::SimRng;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stu-hil-scale-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn simulate(path: &Path, count: usize, seed: u64) {
    let out = stu_hil()
        .args(["simulate-samples", "--shape", "paper", "--noise", "0.02"])
        .args(["--count", &count.to_string(), "--seed", &seed.to_string()])
        .arg("--out")
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn run(cmd: &mut Command) -> (Output, String) {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    (out, err)
}

fn load(path: &Path) -> stu_hil::estimators::grnn::online::OnlineGrnn {
    stu_hil::estimators::checkpoint::decode(path, &std::fs::read(path).unwrap()).unwrap()
}

/// Per-file models merged equal the model fitted on all the files at once: the oracle is the
/// all-at-once fit's accumulators, compared value by value, and the corrections they give.
#[test]
fn merging_per_file_models_equals_fitting_all_files_at_once() {
    let dir = scratch("merge");
    let files: Vec<PathBuf> = (0..3).map(|k| dir.join(format!("day{k}.csv"))).collect();
    for (k, f) in files.iter().enumerate() {
        simulate(f, 12_000 + 1_000 * k, 40 + k as u64);
    }
    let fit = |inputs: &[PathBuf], model: &Path, step: &str| {
        let (out, err) = run(stu_hil()
            .args(["calibrate", "--stream-above", "0", "--estimator", "online"])
            .args([
                "--sigma",
                "20",
                "--lattice-step",
                step,
                "--progress",
                "never",
            ])
            .arg("--samples")
            .args(inputs)
            .arg("--save-model")
            .arg(model));
        assert!(out.status.success(), "{err}");
        assert!(err.contains("gate dropped 0"), "{err}");
    };
    let mut parts = Vec::new();
    for (k, f) in files.iter().enumerate() {
        let m = dir.join(format!("day{k}.ckpt"));
        fit(std::slice::from_ref(f), &m, "8");
        parts.push(m);
    }
    let all = dir.join("all.ckpt");
    fit(&files, &all, "8");
    let merged = dir.join("merged.ckpt");
    let (out, err) = run(stu_hil()
        .args(["model", "merge"])
        .arg(&merged)
        .args(&parts)
        .args(["--sigma", "20"]));
    assert!(out.status.success(), "{err}");
    let (a, m) = (load(&all), load(&merged));
    assert_eq!(a.samples_learned(), 39_000);
    assert_eq!(m.samples_learned(), a.samples_learned());
    assert_eq!(a.accumulators().len(), m.accumulators().len());
    let mut worst = 0.0f64;
    for (x, y) in a.accumulators().iter().zip(m.accumulators()) {
        for k in 0..3 {
            worst = worst.max((x[k] - y[k]).abs() / (1.0 + x[k].abs()));
        }
    }
    assert!(worst < 1e-12, "accumulators differ by {worst} (relative)");
    let p = Covariates::default();
    let mut worst_px = 0.0f64;
    for i in 0..=40 {
        for j in 0..=40 {
            let (x, y) = (-255.0 + 12.75 * i as f64, -255.0 + 12.75 * j as f64);
            let (ea, em) = (a.estimate(x, y, &p).unwrap(), m.estimate(x, y, &p).unwrap());
            worst_px = worst_px
                .max((ea[0] - em[0]).abs())
                .max((ea[1] - em[1]).abs());
        }
    }
    assert!(worst_px < 1e-12, "corrections differ by {worst_px} px");
    // The positional form never overwrites an existing file; a model of another layout is
    // refused, naming the difference.
    let (out, err) = run(stu_hil().args(["model", "merge"]).arg(&merged).args(&parts));
    assert!(!out.status.success() && err.contains("exists"), "{err}");
    let coarse = dir.join("coarse.ckpt");
    fit(std::slice::from_ref(&files[0]), &coarse, "16");
    let (out, err) = run(stu_hil()
        .args(["model", "merge", "--out"])
        .arg(dir.join("bad.ckpt"))
        .arg(&parts[0])
        .arg(&coarse));
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("lattice step 8 px vs 16 px"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The streaming path with the default `--estimator auto`: a directory of files with 1% gross
/// outliers, gated on the stream (counted and reported), the candidate table written with the
/// bounded model scored on the same held-out rows as the subsample candidates, and the result
/// scored against the truth field.
#[test]
fn streaming_auto_gates_outliers_and_meets_the_accuracy_bar() {
    let dir = scratch("stream");
    let data = dir.join("data");
    std::fs::create_dir_all(&data).unwrap();
    simulate(&data.join("a.csv"), 30_000, 51);
    simulate(&data.join("b.csv"), 30_000, 52);
    // Gross outliers (a misidentified star): reference off by 5-50 px, appended to b.csv.
    let mut rng = SimRng::new(53);
    let mut bad = std::fs::read_to_string(data.join("b.csv")).unwrap();
    for _ in 0..600 {
        let (x, y) = (rng.uniform_in(-250.0, 250.0), rng.uniform_in(-250.0, 250.0));
        let mut off = || {
            let sign = if rng.chance(0.5) { 1.0 } else { -1.0 };
            sign * rng.uniform_in(5.0, 50.0)
        };
        let (dx, dy) = (off(), off());
        bad.push_str(&format!("{x:.6},{y:.6},{:.6},{:.6}\n", x - dx, y - dy));
    }
    std::fs::write(data.join("b.csv"), bad).unwrap();
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let truth = write_truth_query(&dir.join("query.csv"), &field, &detector);
    let grid = dir.join("grid.csv");
    let (out, err) = run(stu_hil()
        .args(["calibrate", "--progress", "never", "--samples"])
        .arg(&data)
        .arg("--export-grid")
        .arg(&grid)
        .arg("--query")
        .arg(dir.join("query.csv"))
        .arg("--predictions")
        .arg(dir.join("pred.csv")));
    eprintln!("{err}");
    assert!(out.status.success(), "{err}");
    assert!(err.contains("streamed 60600 rows"), "{err}");
    let dropped: u64 = err
        .split("gate dropped ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|t| t.parse().ok())
        .unwrap();
    // Every gross outlier goes (a 5 px offset is 250 noise sigmas); few real rows do.
    assert!((600..=630).contains(&dropped), "dropped {dropped}");
    assert!(
        err.contains("first: ") && err.contains("b.csv:300"),
        "{err}"
    );
    assert!(!err.contains('\r'), "a progress bar was drawn on a pipe");
    let table = std::fs::read_to_string(grid.with_extension("estimator.csv")).unwrap();
    let names: Vec<&str> = table
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "exact",
            "local-linear",
            "gp",
            "gp-trend",
            "lattice-gp",
            "online"
        ],
        "{table}"
    );
    assert!(table.contains("scored_on=20000"), "{table}");
    let text = std::fs::read_to_string(dir.join("pred.csv")).unwrap();
    let mut sum = 0.0;
    let mut worst = 0.0f64;
    for (line, t) in text.lines().skip(1).zip(&truth) {
        let f: Vec<f64> = line.split(',').map(|v| v.parse().unwrap()).collect();
        let r = ((t[0] - f[2]).powi(2) + (t[1] - f[3]).powi(2)).sqrt();
        sum += r * r;
        worst = worst.max(r);
    }
    let rms = (sum / truth.len() as f64).sqrt();
    eprintln!("60 000 rows streamed: worst {worst:.5} px, RMS {rms:.5} px");
    // The in-memory bars at n = 4 500 (tests/calibrate_cli.rs) are worst 0.025 px and RMS
    // 0.005 px; 13x the data does better than both by a margin.
    assert!(worst < 0.015 && rms < 0.003, "worst {worst}, RMS {rms}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A bad row in a streamed file is an error naming the file and line; `--progress always`
/// draws the bar even on a pipe.
#[test]
fn streamed_errors_name_file_and_line_and_progress_can_be_forced() {
    let dir = scratch("errors");
    let good = dir.join("good.csv");
    simulate(&good, 3_000, 61);
    let bad = dir.join("bad.csv");
    std::fs::write(
        &bad,
        "x_meas_px,y_meas_px,x_ref_px,y_ref_px\n1,2,1,2\n\n3,4,3,NaN\n",
    )
    .unwrap();
    let (out, err) = run(stu_hil()
        .args(["calibrate", "--stream-above", "0", "--progress", "always"])
        .arg("--samples")
        .arg(&good)
        .arg(&bad));
    assert!(!out.status.success());
    assert!(
        err.contains("bad.csv:4: column `y_ref_px` holds `NaN`, which is not a finite number"),
        "{err}"
    );
    assert!(err.contains("pass 1/2"), "no progress bar: {err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// stu-sim's thermal terms at its default coefficients (`--ccd-shift-px-per-c 0.004,-0.003`,
/// `--plate-scale-ppm-per-c 10`, `sim/truth.rs`) over 10 deg C orbital swings with the optics
/// lagging by a ninth of the orbit, on top of the paper shape (0.1 px): the truth of the
/// thermal runs (as tests/covariate_scales.rs).
struct Thermal {
    base: ShapeField,
}

impl Thermal {
    const CCD_MEAN_C: f64 = -5.0;
    const OPTICS_MEAN_C: f64 = 20.0;
    const SWING_C: f64 = 10.0;

    fn new() -> Self {
        Self {
            base: ShapeField::new(Shape::Paper, &Detector::default(), 0.1),
        }
    }

    fn offset(&self, x: f64, y: f64, p: &Covariates) -> [f64; 2] {
        let b = self.base.offset_px(x, y, p);
        let dt = p.ccd_temp_c - Self::CCD_MEAN_C;
        let k = 10e-6 * (p.optics_temp_c - Self::OPTICS_MEAN_C);
        [b[0] + 0.004 * dt + k * x, b[1] - 0.003 * dt + k * y]
    }

    /// The temperatures at an orbital phase in [0, 1).
    fn state(phase: f64) -> Covariates {
        let tau = std::f64::consts::TAU;
        Covariates {
            b_v: 0.0,
            ccd_temp_c: Self::CCD_MEAN_C + Self::SWING_C * (tau * phase).sin(),
            optics_temp_c: Self::OPTICS_MEAN_C + Self::SWING_C * (tau * (phase - 1.0 / 9.0)).sin(),
        }
    }

    /// `n` samples at random positions and orbital phases, 0.02 px noise per axis.
    fn write_samples(&self, path: &Path, n: usize, seed: u64) {
        let mut rng = SimRng::new(seed);
        let mut text =
            String::from("x_meas_px,y_meas_px,x_ref_px,y_ref_px,ccd_temp_c,optics_temp_c\n");
        for _ in 0..n {
            let p = Self::state(rng.uniform());
            let (x, y) = (rng.uniform_in(-255.0, 255.0), rng.uniform_in(-255.0, 255.0));
            let f = self.offset(x, y, &p);
            let (xm, ym) = (
                x + f[0] + 0.02 * rng.normal(),
                y + f[1] + 0.02 * rng.normal(),
            );
            text.push_str(&format!(
                "{xm:.6},{ym:.6},{x:.6},{y:.6},{:.4},{:.4}\n",
                p.ccd_temp_c, p.optics_temp_c
            ));
        }
        std::fs::write(path, text).unwrap();
    }

    /// Query points at the measured positions of a 15 x 15 grid (inset 24 px) at 8 orbital
    /// phases; returns the truth offset at each.
    fn write_query(&self, path: &Path) -> Vec<[f64; 2]> {
        let mut text = String::from("x_meas_px,y_meas_px,ccd_temp_c,optics_temp_c\n");
        let mut truth = Vec::new();
        for phase in 0..8 {
            let p = Self::state(phase as f64 / 8.0 + 0.03);
            for iy in 0..15 {
                for ix in 0..15 {
                    let (x, y) = (-231.0 + 33.0 * ix as f64, -231.0 + 33.0 * iy as f64);
                    let f = self.offset(x, y, &p);
                    text.push_str(&format!(
                        "{:.9},{:.9},{:.4},{:.4}\n",
                        x + f[0],
                        y + f[1],
                        p.ccd_temp_c,
                        p.optics_temp_c
                    ));
                    truth.push(f);
                }
            }
        }
        std::fs::write(path, text).unwrap();
        truth
    }
}

/// `calibrate` on `samples` with `args`; returns stderr and the RMS over both axes of the
/// predictions at `query` against `truth`.
fn calibrate_scored(
    dir: &Path,
    name: &str,
    samples: &[PathBuf],
    args: &[&str],
    query: &Path,
    truth: &[[f64; 2]],
) -> (String, f64) {
    let pred = dir.join(format!("{name}-pred.csv"));
    let (out, err) = run(stu_hil()
        .args(["calibrate", "--progress", "never"])
        .args(args)
        .arg("--samples")
        .args(samples)
        .arg("--export-grid")
        .arg(dir.join(format!("{name}-grid.csv")))
        .arg("--query")
        .arg(query)
        .arg("--predictions")
        .arg(&pred));
    assert!(out.status.success(), "{name}: {err}");
    let (_, rms) = calibrate_support::score_predictions(&pred, truth);
    eprintln!("--- {name}: RMS {rms:.5} px against the truth\n{err}");
    (err, rms)
}

/// Two files of the thermal run (`rows` each) and the query with its truth.
fn thermal_run(dir: &Path, rows: usize) -> (Vec<PathBuf>, PathBuf, Vec<[f64; 2]>) {
    let thermal = Thermal::new();
    let files: Vec<PathBuf> = (0..2).map(|k| dir.join(format!("orbit{k}.csv"))).collect();
    for (k, f) in files.iter().enumerate() {
        thermal.write_samples(f, rows, 70 + k as u64);
    }
    let query = dir.join("query.csv");
    let truth = thermal.write_query(&query);
    (files, query, truth)
}

/// Covariates on the streaming path (eq 22), fixed scales (the documented 10 px/C): a thermal
/// run of 2 x `rows` rows (20 000 in the full tier, 10 000 in the fast) streamed with the default `auto` (the bounded model with CCD and optics
/// temperature bins among the candidates), scored against the truth field over the detector
/// and the orbit; the same data in memory (the exact GRNN of eq 20-21 on every row, the
/// reference); and the stream without the covariates (scales 0; the bounded model alone, as
/// every position-only candidate leaves the same thermal part). The oracle is the simulated
/// truth.
#[test]
#[ignore = "full tier: 20 000 rows, the exact GRNN in memory, about 2 minutes"]
fn streamed_thermal_covariates_match_the_in_memory_fit_and_beat_position_only() {
    streamed_thermal_covariates(10_000);
}

#[test]
fn streamed_thermal_covariates_on_10_000_rows() {
    streamed_thermal_covariates(5_000);
}

fn streamed_thermal_covariates(rows: usize) {
    let dir = scratch(&format!("thermal-{rows}"));
    let (files, query, truth) = thermal_run(&dir, rows);
    let saved = dir.join("stream.ckpt");
    let save = saved.display().to_string();
    let (err, stream_rms) = calibrate_scored(
        &dir,
        "stream",
        &files,
        &["--stream-above", "0", "--save-model", &save],
        &query,
        &truth,
    );
    assert!(
        err.contains(&format!("streamed {} rows", 2 * rows)),
        "{err}"
    );
    // `--save-model` keeps the covariate bins (the checkpoint carries the axes): the bounded
    // model alone, read back, corrects at any temperature of the orbit.
    let model = load(&saved);
    let axes = model.config().covariate_axes;
    assert!(
        axes[0].nodes == 1 && axes[1].nodes > 2 && axes[2].nodes > 2,
        "{axes:?}"
    );
    let text = std::fs::read_to_string(&query).unwrap();
    let mut sum = 0.0;
    for (line, t) in text.lines().skip(1).zip(&truth) {
        let f: Vec<f64> = line.split(',').map(|v| v.parse().unwrap()).collect();
        let p = Covariates {
            b_v: 0.0,
            ccd_temp_c: f[2],
            optics_temp_c: f[3],
        };
        let e = model.estimate(f[0], f[1], &p).unwrap();
        sum += (t[0] - e[0]).powi(2) + (t[1] - e[1]).powi(2);
    }
    let saved_rms = (sum / (2 * truth.len()) as f64).sqrt();
    eprintln!("saved bounded model with covariate bins: RMS {saved_rms:.5} px against the truth");
    assert!(
        err.contains("covariates: ccd_temp_c,optics_temp_c"),
        "{err}"
    );
    assert!(!err.contains("position only"), "{err}");
    let table = std::fs::read_to_string(dir.join("stream-grid.estimator.csv")).unwrap();
    let online = table.lines().find(|l| l.starts_with("online,")).unwrap();
    assert!(!online.contains("covariate_nodes=1x1x1"), "{online}");
    let (_, memory_rms) = calibrate_scored(
        &dir,
        "memory",
        &files,
        &["--estimator", "exact"],
        &query,
        &truth,
    );
    let (_, plain_rms) = calibrate_scored(
        &dir,
        "position-only",
        &files,
        &[
            "--stream-above",
            "0",
            "--estimator",
            "online",
            "--ccd-scale",
            "0",
            "--optics-scale",
            "0",
        ],
        &query,
        &truth,
    );
    eprintln!(
        "thermal, 2 x {rows} rows: streamed {stream_rms:.5} px, in memory (exact) {memory_rms:.5} px, streamed position only {plain_rms:.5} px"
    );
    // The stream is within 20% of the in-memory fit (or better: its candidates include the
    // GP), and the covariates take out the thermal part that position alone cannot
    // (0.04 px of CCD shift and 0.026 px of plate scale over the orbit).
    assert!(
        stream_rms <= 1.2 * memory_rms,
        "streamed {stream_rms} vs in memory {memory_rms}"
    );
    assert!(
        stream_rms < 0.25 * plain_rms,
        "streamed {stream_rms} vs position only {plain_rms}"
    );
    assert!(
        saved_rms < 0.25 * plain_rms,
        "saved model {saved_rms} vs position only {plain_rms}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--covariate-scales auto` on the stream: the scales chosen on the reservoir and reported as
/// the in-memory path reports them, against the in-memory choice on the same data (both with
/// the exact GRNN's own sigma, scored against the truth).
#[test]
#[ignore = "full tier: 20 000 rows, two scale searches, about 2 minutes"]
fn streamed_auto_covariate_scales_are_chosen_on_the_reservoir_and_match_in_memory() {
    streamed_auto_covariate_scales(10_000);
}

#[test]
fn streamed_auto_covariate_scales_on_10_000_rows() {
    streamed_auto_covariate_scales(5_000);
}

fn streamed_auto_covariate_scales(rows: usize) {
    let dir = scratch(&format!("thermal-auto-{rows}"));
    let (files, query, truth) = thermal_run(&dir, rows);
    let auto = ["--covariate-scales", "auto", "--estimator", "exact"];
    let streamed: Vec<&str> = ["--stream-above", "0"]
        .iter()
        .chain(&auto)
        .copied()
        .collect();
    let (stream_err, stream_rms) =
        calibrate_scored(&dir, "stream", &files, &streamed, &query, &truth);
    let (memory_err, memory_rms) = calibrate_scored(&dir, "memory", &files, &auto, &query, &truth);
    let scales = |err: &str| -> (f64, f64) {
        let line = err
            .lines()
            .find(|l| l.contains("covariate scales by leave-one-out"))
            .unwrap_or_else(|| panic!("no scales reported: {err}"));
        let value = |key: &str| -> f64 {
            line.split(key)
                .nth(1)
                .unwrap()
                .split_whitespace()
                .next()
                .unwrap()
                .parse()
                .unwrap()
        };
        (value("ccd "), value("optics "))
    };
    let (stream_ccd, stream_optics) = scales(&stream_err);
    let (memory_ccd, memory_optics) = scales(&memory_err);
    eprintln!(
        "auto scales: streamed ccd {stream_ccd} optics {stream_optics} px/C, RMS {stream_rms:.5} px; in memory ccd {memory_ccd} optics {memory_optics} px/C, RMS {memory_rms:.5} px"
    );
    // Both temperatures matter, so both scales are kept (0 would leave 0.027 px).
    assert!(stream_ccd > 0.0 && stream_optics > 0.0);
    assert!(
        stream_rms <= 1.2 * memory_rms,
        "streamed {stream_rms} vs in memory {memory_rms}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The S-curve on the streaming path (`--s-curve`): `simulate-samples --s-curve-px 0.03`
/// injects `0.03 sin(2 pi phi)` per axis at the true position's phase; the streamed fit
/// recovers that amplitude (the oracle: the injected series), writes `GRID.s-curve.csv` and
/// reports it as the in-memory backfit does.
#[test]
fn streamed_s_curve_recovers_the_injected_amplitude() {
    let dir = scratch("s-curve");
    let samples = dir.join("s.csv");
    let out = stu_hil()
        .args(["simulate-samples", "--shape", "paper", "--noise", "0.02"])
        .args(["--count", "40000", "--seed", "81", "--s-curve-px", "0.03"])
        .arg("--out")
        .arg(&samples)
        .output()
        .unwrap();
    assert!(out.status.success());
    let grid = dir.join("grid.csv");
    let (out, err) = run(stu_hil()
        .args(["calibrate", "--progress", "never", "--stream-above", "0"])
        .args(["--estimator", "online", "--s-curve", "--samples"])
        .arg(&samples)
        .arg("--export-grid")
        .arg(&grid));
    eprintln!("{err}");
    assert!(out.status.success(), "{err}");
    assert!(err.contains("streamed 40000 rows"), "{err}");
    assert!(
        err.contains("s-curve (3 harmonics): first harmonic"),
        "{err}"
    );
    let text = std::fs::read_to_string(dir.join("grid.s-curve.csv")).unwrap();
    let coefficient = |axis: &str, harmonic: &str, column: usize| -> f64 {
        text.lines()
            .map(|l| l.split(',').collect::<Vec<_>>())
            .find(|f| f[0] == axis && f[1] == harmonic)
            .map_or(0.0, |f| f[column].parse().unwrap())
    };
    for axis in ["x", "y"] {
        let (sin, cos) = (coefficient(axis, "1", 2), coefficient(axis, "1", 3));
        eprintln!("streamed s-curve {axis}: sin {sin:.5} px, cos {cos:.5} px (injected 0.03, 0)");
        // The coefficients' noise is 0.02 sqrt(2 / 40 000) = 0.00014 px; the bar is 10 of it.
        assert!((sin - 0.03).abs() < 0.0015, "{axis}: sin {sin}");
        assert!(cos.abs() < 0.0015, "{axis}: cos {cos}");
        for h in ["2", "3"] {
            let a = coefficient(axis, h, 2).hypot(coefficient(axis, h, 3));
            assert!(a < 0.0015, "{axis}: harmonic {h} has {a} px");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--estimator lattice-gp` on the streaming path (refused there before): the GP on the
/// bounded model's node statistics of all the rows, ranked beside the bounded GRNN on the same
/// held-out rows, and its correction scored against the truth field.
#[test]
fn streamed_lattice_gp_is_ranked_on_held_out_rows_and_meets_the_truth() {
    let dir = scratch("lattice-gp");
    let samples = dir.join("s.csv");
    simulate(&samples, 30_000, 91);
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let query = dir.join("query.csv");
    let truth = write_truth_query(&query, &field, &detector);
    let (err, rms) = calibrate_scored(
        &dir,
        "lattice-gp",
        std::slice::from_ref(&samples),
        &["--stream-above", "0", "--estimator", "lattice-gp"],
        &query,
        &truth,
    );
    assert!(err.contains("streamed 30000 rows"), "{err}");
    let table = std::fs::read_to_string(dir.join("lattice-gp-grid.estimator.csv")).unwrap();
    let rows: Vec<Vec<&str>> = table
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    let names: Vec<&str> = rows.iter().map(|r| r[0]).collect();
    assert_eq!(names, ["lattice-gp", "online"], "{table}");
    assert!(
        rows.iter().all(|r| r[3].contains("scored_on=20000")),
        "{table}"
    );
    // The chosen one has the lowest held-out score.
    let score = |r: &Vec<&str>| r[1].parse::<f64>().unwrap();
    let chosen = rows.iter().find(|r| r[2] == "1").unwrap();
    assert!(rows.iter().all(|r| score(chosen) <= score(r)), "{table}");
    // The in-memory bar at n = 4 500 is RMS 0.005 px (per axis here); 30 000 rows do far better.
    assert!(rms < 0.0015, "RMS {rms} px against the truth");
    let _ = std::fs::remove_dir_all(&dir);
}
