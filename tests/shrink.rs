//! Shrinkage of the live correction where the samples are few (issue 11, "Uncertainty that a user
//! can see"): an emulator run whose corner is obscured (`stu-sim --obscured-corner-px`), learned
//! through the daemon's pipeline (`stu-hil calibrate-record`, external references from the
//! truth CSV) into the bounded model, then scored in that corner against the truth CSV of a
//! second emulator run that sees the corner fully, with and without `model.shrink_n_eff`.

mod sim_support;

use sim_support::{read_truth, scratch};
use std::path::Path;
use std::process::Command;
use stu_hil::detector::Detector;
use stu_hil::distortion::{Covariates, DistortionField, Shape, ShapeField};
use stu_hil::grnn::online::{LiveEstimator, OnlineGrnn};
use stu_hil::grnn::{ErrorEstimator, Sample};

/// Run the emulator to a recording and its truth CSV.
fn emulate(dir: &Path, name: &str, distortion: &str, seed: u64, exposures: u64, extra: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_stu-sim"))
        .arg("--out-file")
        .arg(dir.join(format!("{name}.bin")))
        .arg("--truth")
        .arg(dir.join(format!("{name}.csv")))
        .args([
            "--rate",
            "0",
            "--exposure-interval",
            "0.01",
            "--no-tracker-attitude",
        ])
        .args([
            "--plate-scale-ppm-per-c",
            "0",
            "--ccd-shift-px-per-c",
            "0,0",
        ])
        .args(["--distortion", distortion, "--seed", &seed.to_string()])
        .args(["--exposures", &exposures.to_string()])
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Learn a recording through the pipeline (external references) into a checkpoint.
fn learn(dir: &Path, name: &str, sigma: f64) -> OnlineGrnn {
    let ckpt = dir.join(format!("{name}.ckpt"));
    let out = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .arg("calibrate-record")
        .arg("--record")
        .arg(dir.join(format!("{name}.bin")))
        .args(["--learning", "external", "--references"])
        .arg(dir.join(format!("{name}.csv")))
        .args(["--sigma", &sigma.to_string()])
        .arg("--checkpoint")
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&ckpt).unwrap();
    stu_hil::checkpoint::decode(&ckpt, &bytes).unwrap()
}

/// RMS over both axes of the correction's error at the stars of a truth CSV inside the corner
/// `x, y > edge` (true distortion `dist - true` against the estimate at the measured position).
fn corner_rms(model: &OnlineGrnn, truth: &[(f64, f64, [f64; 2])], edge: f64) -> (f64, usize) {
    let p = Covariates::default();
    let (mut s, mut n) = (0.0, 0);
    for (x, y, d) in truth.iter().filter(|(x, y, _)| *x > edge && *y > edge) {
        let e = model.estimate(*x, *y, &p).unwrap_or([0.0; 2]);
        s += (e[0] - d[0]).powi(2) + (e[1] - d[1]).powi(2);
        n += 1;
    }
    ((s / (2 * n.max(1)) as f64).sqrt(), n)
}

fn truth_points(path: &Path) -> Vec<(f64, f64, [f64; 2])> {
    let (_, rows) = read_truth(path);
    rows.iter()
        .map(|r| {
            (
                r.f("x_meas_px"),
                r.f("y_meas_px"),
                [
                    r.f("x_dist_px") - r.f("x_true_px"),
                    r.f("y_dist_px") - r.f("y_true_px"),
                ],
            )
        })
        .collect()
}

/// The shrinkage's settings on a copy of a learned model, rebuilt.
fn configured(
    base: &OnlineGrnn,
    estimator: LiveEstimator,
    n0: f64,
    grnn: bool,
    prior: Option<&ShapeField>,
) -> OnlineGrnn {
    let mut m = base.clone();
    m.set_estimator(estimator);
    m.set_shrink_n_eff(n0);
    m.set_shrink_grnn(grnn);
    match prior {
        Some(f) => {
            let p = Covariates::default();
            m.set_shrink_target(Some(&|x, y| f.offset_px(x, y, &p)));
        }
        None => m.set_shrink_target(None),
    }
    m.refresh();
    m
}

/// Seed a model with a prior map on the 8 px lattice, as the daemon does with
/// `model.prior_grid` (`learn_prior` at `model.prior_weight` per node).
fn with_prior(base: &OnlineGrnn, prior: &ShapeField, weight: f64) -> OnlineGrnn {
    let mut m = base.clone();
    let p = Covariates::default();
    for i in 0..=64 {
        for j in 0..=64 {
            let (x, y) = (-256.0 + 8.0 * i as f64, -256.0 + 8.0 * j as f64);
            m.learn_prior(
                &Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: p,
                    error_px: prior.offset_px(x, y, &p),
                },
                weight,
            );
        }
    }
    m
}

#[test]
fn shrinkage_toward_a_prior_beats_zero_in_a_nearly_empty_corner_and_spares_dense_data() {
    let dir = scratch("shrink");
    // The scale studied (the default is off: README "Uncertainty").
    let n0 = 1.0;
    let edge = 100.0; // the obscured corner: x, y > 256 - 156 px
    for distortion in ["paper", "legendre:7"] {
        // The learning run: the default slew, the corner reported at 0.3% (a few stars); a
        // run that sees everything for the cost where data are dense; a third, other seed,
        // whose truth CSV scores the corner.
        let obscured = ["--obscured-corner-px", "156", "--obscured-keep", "0.003"];
        emulate(&dir, "learn", distortion, 4, 3000, &obscured);
        emulate(&dir, "dense", distortion, 4, 3000, &[]);
        emulate(&dir, "score", distortion, 11, 1500, &[]);
        let seen = truth_points(&dir.join("learn.csv"))
            .iter()
            .filter(|(x, y, _)| *x > edge && *y > edge)
            .count();
        let truth = truth_points(&dir.join("score.csv"));
        let shape = match distortion {
            "paper" => Shape::Paper,
            _ => Shape::parse(distortion).unwrap(),
        };
        let prior = ShapeField::new(shape, &Detector::default(), 0.08);
        for sigma in [10.0, 15.0] {
            let (base, dense) = (learn(&dir, "learn", sigma), learn(&dir, "dense", sigma));
            let ll = LiveEstimator::LocalLinear;
            let corner = |m: &OnlineGrnn| corner_rms(m, &truth, edge).0;
            let whole = |m: &OnlineGrnn| corner_rms(m, &truth, -256.0).0;
            let (off, on) = (
                corner(&configured(&base, ll, 0.0, false, None)),
                corner(&configured(&base, ll, n0, false, None)),
            );
            let (dense_off, dense_on) = (
                whole(&configured(&dense, ll, 0.0, false, None)),
                whole(&configured(&dense, ll, n0, false, None)),
            );
            let g = LiveEstimator::Grnn;
            let (g_off, g_on) = (
                corner(&configured(&base, g, n0, false, None)),
                corner(&configured(&base, g, n0, true, None)),
            );
            // A light prior (0.01 samples per 8 px node) that is 80% of the truth: toward it,
            // not toward zero.
            let seeded = with_prior(&base, &prior, 0.01);
            let (p_zero, p_prior) = (
                corner(&configured(&seeded, ll, n0, false, None)),
                corner(&configured(&seeded, ll, n0, false, Some(&prior))),
            );
            let g_prior = corner(&configured(&seeded, g, n0, true, Some(&prior)));
            let g_prior_off = corner(&configured(&seeded, g, 0.0, false, None));
            let p_off = corner(&configured(&seeded, ll, 0.0, false, None));
            eprintln!("  with the prior, unshrunk: local-linear {p_off:.4}, GRNN {g_prior_off:.4}");
            eprintln!(
                "{distortion}, sigma {sigma} px, {seen} samples in the corner: local-linear {off:.4} -> {on:.4} px \
                 (dense run {dense_off:.5} -> {dense_on:.5} px); GRNN {g_off:.4} -> {g_on:.4} px if shrunk; \
                 light prior: local-linear toward zero {p_zero:.4}, toward the prior {p_prior:.4} px, GRNN toward the prior {g_prior:.4} px"
            );
            // Bars from the measured runs (README "Uncertainty"). With the local-linear guard the
            // corner is tame unshrunk, and shrinking toward zero measured 0.93-1.62x unshrunk
            // (so the default is off): what holds is the prior as the target.
            assert!(
                dense_on <= 1.005 * dense_off,
                "{distortion} {sigma}: {dense_on} vs {dense_off}"
            );
            assert!(
                p_prior < 0.8 * p_zero,
                "{distortion} {sigma}: {p_prior} vs {p_zero}"
            );
            assert!(
                p_prior <= 1.02 * p_off,
                "{distortion} {sigma}: toward the prior {p_prior} vs unshrunk {p_off}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
