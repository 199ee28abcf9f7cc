//! `calibrate` at scale, end to end as a user runs it (issue 11, "Scale"): the streaming path
//! at a small size (forced with `--stream-above`), several files and a directory, outlier
//! gating on the stream, errors naming `file:line`, the progress bar, `--save-model` and
//! `model merge` of N models against the all-at-once fit.

mod calibrate_support;

use calibrate_support::{stu_hil, write_truth_query};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use stu_hil::detector::Detector;
use stu_hil::distortion::{Covariates, Shape, ShapeField};
use stu_hil::grnn::ErrorEstimator;
use stu_hil::rng::SimRng;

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

fn load(path: &Path) -> stu_hil::grnn::online::OnlineGrnn {
    stu_hil::checkpoint::decode(path, &std::fs::read(path).unwrap()).unwrap()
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
        ["exact", "local-linear", "gp", "gp-trend", "online"],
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
    // Issue 2's bars at n = 4 500 are worst 0.025 px and RMS 0.005 px; 13x the data does
    // better than both by a margin.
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
