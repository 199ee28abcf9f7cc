//! Shrinkage of the live correction where the samples are few (docs/estimators.md, "Shrinkage where
//! the samples are few"): an emulator run whose corner is obscured (`stu-sim --obscured-corner-px`,
//! 3-4 stars left there), learned through the daemon's pipeline (`stu-hil calibrate-record`,
//! external references from the truth CSV) into the bounded model, then scored in that corner
//! against the truth CSV of another emulator run that sees the corner fully, with and without the
//! empirical-Bayes shrinkage (`model.shrink_auto`); and a run that sees everything, scored over the
//! whole detector, for what it costs where data are dense.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;

use sim_support::{read_truth, scratch};
use std::path::Path;
use std::process::Command;
use stu_hil::estimators::grnn::online::{LiveEstimator, OnlineGrnn};
use stu_hil::estimators::interface::ErrorEstimator;
use stu_hil::estimators::interface::Sample;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;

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
    stu_hil::estimators::checkpoint::decode(&ckpt, &bytes).unwrap()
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

/// A copy of a learned model serving `estimator`, with the empirical-Bayes shrinkage on or off
/// toward `prior` (or zero), rebuilt.
fn configured(
    base: &OnlineGrnn,
    estimator: LiveEstimator,
    auto: bool,
    prior: Option<&ShapeField>,
) -> OnlineGrnn {
    let mut m = base.clone();
    m.set_estimator(estimator);
    let p = Covariates::default();
    match prior {
        Some(f) => m.set_shrink_target(Some(&|x, y| f.offset_px(x, y, &p))),
        None => m.set_shrink_target(None),
    }
    m.set_shrink_auto(auto);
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
            let sample = Sample {
                x_meas_px: x,
                y_meas_px: y,
                covariates: p,
                error_px: prior.offset_px(x, y, &p),
            };
            m.learn_prior(&sample, weight);
        }
    }
    m
}

#[test]
fn empirical_bayes_shrinkage_toward_a_prior_fixes_a_corner_seen_by_three_stars_and_spares_dense_data(
) {
    let dir = scratch("shrink");
    let edge = 100.0; // the obscured corner: x, y > 256 - 156 px
    let sigma = 10.0;
    for distortion in ["paper", "legendre:7"] {
        let shape = match distortion {
            "paper" => Shape::Paper,
            _ => Shape::parse(distortion).unwrap(),
        };
        // A prior map 80% of the truth (a ground calibration that is off by a fifth).
        let prior = ShapeField::new(shape, &Detector::default(), 0.08);
        for seed in [5, 6] {
            // The learning run: the default slew, the corner reported at 0.13% (3-4 stars); a
            // run that sees everything for the cost where data are dense; a third, other seed,
            // whose truth CSV scores.
            let obscured = ["--obscured-corner-px", "156", "--obscured-keep", "0.0013"];
            emulate(&dir, "learn", distortion, seed, 3000, &obscured);
            emulate(&dir, "dense", distortion, seed, 3000, &[]);
            emulate(&dir, "score", distortion, seed + 100, 1500, &[]);
            let seen = truth_points(&dir.join("learn.csv"))
                .iter()
                .filter(|(x, y, _)| *x > edge && *y > edge)
                .count();
            assert!((1..=6).contains(&seen), "{distortion} {seed}: {seen} stars");
            let truth = truth_points(&dir.join("score.csv"));
            let (base, dense) = (learn(&dir, "learn", sigma), learn(&dir, "dense", sigma));
            let corner = |m: &OnlineGrnn| corner_rms(m, &truth, edge).0;
            let whole = |m: &OnlineGrnn| corner_rms(m, &truth, -256.0).0;
            for estimator in [LiveEstimator::Grnn, LiveEstimator::LocalLinear] {
                let name = estimator.name();
                let off = corner(&configured(&base, estimator, false, None));
                let shrunk = configured(&base, estimator, true, Some(&prior));
                let on = corner(&shrunk);
                let zero = configured(&base, estimator, true, None);
                let to_zero = corner(&zero);
                let dense_off = whole(&configured(&dense, estimator, false, None));
                let dense_prior = whole(&configured(&dense, estimator, true, Some(&prior)));
                let dense_zero = whole(&configured(&dense, estimator, true, None));
                eprintln!(
                    "{distortion} seed {seed}, {seen} stars in the corner, {name}: corner {off:.4} -> \
                     {on:.4} px toward the prior (n0 {:.1}, {:.2}x), {to_zero:.4} px toward zero \
                     (n0 {:.1}, {:.2}x); dense run {dense_off:.5} -> {dense_prior:.5} (prior, \
                     {:.4}x) / {dense_zero:.5} px (zero, {:.4}x)",
                    shrunk.shrink_auto_n0(),
                    on / off,
                    zero.shrink_auto_n0(),
                    to_zero / off,
                    dense_prior / dense_off,
                    dense_zero / dense_off,
                );
                // Bars from the measured runs (docs/estimators.md, "Shrinkage where the samples
                // are few"): toward the prior the corner's error measured 0.10-0.24x unshrunk;
                // the dense runs 0.997-1.000x.
                // Toward zero (no prior) it measured 0.41-0.90x here but 1.03-1.28x on seed 4,
                // so it is shown, not held, and not the default.
                assert!(on < 0.5 * off, "{distortion} {seed} {name}: {on} vs {off}");
                assert!(
                    dense_prior <= 1.02 * dense_off && dense_zero <= 1.02 * dense_off,
                    "{distortion} {seed} {name}: dense {dense_prior} / {dense_zero} vs {dense_off}"
                );
            }
            // As the daemon does it: the prior also seeded as pseudo-samples (`model.prior_weight`
            // 1 per node, the default, and a light 0.01).
            for (weight, bar) in [(1.0, 0.95), (0.01, 0.8)] {
                let seeded = with_prior(&base, &prior, weight);
                let g = LiveEstimator::Grnn;
                let off = corner(&configured(&seeded, g, false, None));
                let shrunk = configured(&seeded, g, true, Some(&prior));
                let on = corner(&shrunk);
                let dense_seeded = with_prior(&dense, &prior, weight);
                let dense_off = whole(&configured(&dense_seeded, g, false, None));
                let dense_on = whole(&configured(&dense_seeded, g, true, Some(&prior)));
                eprintln!(
                    "  prior seeded at {weight} per node, grnn: corner {off:.4} -> {on:.4} px (n0 {:.1}, \
                     {:.2}x); dense run {dense_off:.5} -> {dense_on:.5} px ({:.4}x)",
                    shrunk.shrink_auto_n0(),
                    on / off,
                    dense_on / dense_off
                );
                // Measured 0.72-0.92x at 1 per node, 0.55-0.68x at 0.01.
                assert!(
                    on < bar * off,
                    "{distortion} {seed} seeded {weight}: {on} vs {off}"
                );
                assert!(
                    dense_on <= 1.02 * dense_off,
                    "{distortion} {seed} seeded {weight}: dense {dense_on} vs {dense_off}"
                );
            }
            // The lattice GP's posterior mean already reverts to its mean where no stars are:
            // the shrinkage leaves it alone (where its solve failed, the GRNN serves, shrunk).
            let gp_off = configured(&base, LiveEstimator::LatticeGp, false, None);
            let gp_on = configured(&base, LiveEstimator::LatticeGp, true, Some(&prior));
            eprintln!(
                "  lattice GP (serving {}): corner {:.4} px unshrunk, {:.4} px with the shrinkage on",
                gp_on.lattice_estimator().name(),
                corner(&gp_off),
                corner(&gp_on)
            );
            if gp_on.lattice_estimator() == LiveEstimator::LatticeGp {
                assert_eq!(corner(&gp_on), corner(&gp_off));
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
