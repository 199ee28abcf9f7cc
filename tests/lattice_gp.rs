//! `stu-hil calibrate --estimator lattice-gp` end to end: samples CSV in, predictions out,
//! scored against the truth field that made the samples (as tests/calibrate_cli.rs scores:
//! 101 x 101 grid inset 6 px, `r = F(x) - E[Y | x + F(x)]`).

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod calibrate_support;

use calibrate_support::{score_predictions, stu_hil, write_truth_query};
use std::path::PathBuf;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::{Shape, ShapeField};

/// n = 4 500, 0.02 px noise, the paper shape: the lattice GP with its hyperparameters from the
/// lattice likelihood meets the offline estimators' RMS bar (0.0022 px) and a worst case of
/// 0.015 px (the marginal-likelihood GP of scikit-learn gives 0.0111 px on this shape; the
/// bounded GRNN at its leave-one-out sigma 0.019 px worst, 0.0036 px RMS).
#[test]
fn lattice_gp_calibrates_the_paper_shape() {
    let detector = Detector::default();
    let dir: PathBuf =
        std::env::temp_dir().join(format!("stu-hil-lattice-gp-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let samples = dir.join("paper.samples.csv");
    let status = stu_hil()
        .args(["simulate-samples", "--shape", "paper", "--noise", "0.02"])
        .args(["--count", "4500", "--seed", "11", "--out"])
        .arg(&samples)
        .status()
        .unwrap();
    assert!(status.success());
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let query_path = dir.join("query.csv");
    let truth = write_truth_query(&query_path, &field, &detector);
    let predictions = dir.join("pred.csv");
    let out = stu_hil()
        .args(["calibrate", "--estimator", "lattice-gp", "--sigma", "10"])
        .arg("--samples")
        .arg(&samples)
        .arg("--query")
        .arg(&query_path)
        .arg("--predictions")
        .arg(&predictions)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let (worst, rms) = score_predictions(&predictions, &truth);
    eprintln!("lattice-gp paper: worst {worst:.4} px, RMS {rms:.4} px (inset 6 px)");
    assert!(
        worst < 0.015 && rms < 0.0022,
        "worst {worst:.4} px, RMS {rms:.4} px"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_unknown_estimator_names_lattice_gp_among_the_choices() {
    let out = stu_hil()
        .args([
            "calibrate",
            "--estimator",
            "lattice",
            "--samples",
            "/nonexistent.csv",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("lattice-gp"), "{stderr}");
}
