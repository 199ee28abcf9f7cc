//! The exact Gaussian process (`calibrate --estimator gp`) and `--estimator auto` against
//! independent oracles: scikit-learn's GP on the same data (golden vectors written by
//! `scripts/gen_gp_vectors.py`, committed, so this test needs no Python), and the truth field
//! that made the samples.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod calibrate_support;

use calibrate_support::{read_column, stu_hil};
use serde_json::Value;
use stu_hil::estimators::gp::{GaussianProcess, GpHyper, GpOptions};
use stu_hil::estimators::interface::ErrorEstimator;
use stu_hil::estimators::interface::InputScale;
use stu_hil::estimators::interface::Sample;
use stu_hil::measurement::covariates::Covariates;

fn vectors() -> Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/vectors/gp_sklearn.json");
    let text = std::fs::read_to_string(path).expect("tests/vectors/gp_sklearn.json");
    serde_json::from_str(&text).expect("valid JSON")
}

fn pairs(v: &Value) -> Vec<[f64; 2]> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|p| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()])
        .collect()
}

fn numbers(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn hyper(v: &Value) -> GpHyper {
    GpHyper {
        signal_var_px2: v["signal_var_px2"].as_f64().unwrap(),
        length_px: v["length_px"].as_f64().unwrap(),
        noise_var_px2: v["noise_var_px2"].as_f64().unwrap(),
    }
}

fn samples(v: &Value) -> Vec<Sample> {
    pairs(&v["inputs_px"])
        .iter()
        .zip(pairs(&v["outputs_px"]))
        .map(|(x, y)| Sample {
            x_meas_px: x[0],
            y_meas_px: x[1],
            covariates: Covariates::default(),
            error_px: y,
        })
        .collect()
}

/// At scikit-learn's hyperparameters the posterior mean, the predictive standard deviation and
/// the log marginal likelihood equal scikit-learn's (mean and sd to 1e-6 px).
#[test]
fn prediction_equals_scikit_learn_at_fixed_hyperparameters() {
    let v = vectors();
    let axes = v["axes"].as_array().unwrap();
    let options = GpOptions {
        hyper: Some([hyper(&axes[0]["fixed"]), hyper(&axes[1]["fixed"])]),
        keep_variance: true,
        ..GpOptions::default()
    };
    let gp = GaussianProcess::fit(&samples(&v), InputScale::POSITION_ONLY, &options).unwrap();
    let p = Covariates::default();
    let queries = pairs(&v["queries_px"]);
    for (axis, a) in axes.iter().enumerate() {
        let want_lml = a["log_marginal_likelihood"].as_f64().unwrap();
        let lml = gp.log_marginal_likelihood(axis);
        assert!(
            (lml - want_lml).abs() < 1e-6 * want_lml.abs().max(1.0),
            "axis {axis}: log marginal likelihood {lml} vs sklearn {want_lml}"
        );
        let (mean, sd) = (
            numbers(&a["predicted_mean_px"]),
            numbers(&a["predicted_sd_px"]),
        );
        let noise = gp.hyper(axis).noise_var_px2;
        for (k, q) in queries.iter().enumerate() {
            let m = gp.estimate(q[0], q[1], &p).unwrap()[axis];
            assert!(
                (m - mean[k]).abs() < 1e-6,
                "axis {axis} query {q:?}: mean {m} vs sklearn {}",
                mean[k]
            );
            // sklearn's std is that of a new observation: latent variance plus the white noise.
            let s = (gp.posterior_variance(q[0], q[1], &p).unwrap()[axis] + noise).sqrt();
            assert!(
                (s - sd[k]).abs() < 1e-6,
                "axis {axis} query {q:?}: sd {s} vs sklearn {}",
                sd[k]
            );
        }
    }
}

/// The marginal-likelihood search finds an optimum at least as good as scikit-learn's
/// (L-BFGS-B over all three hyperparameters, 5 restarts), at nearly the same hyperparameters.
#[test]
fn fitted_hyperparameters_reach_scikit_learns_marginal_likelihood() {
    let v = vectors();
    let gp = GaussianProcess::fit(
        &samples(&v),
        InputScale::POSITION_ONLY,
        &GpOptions::default(),
    )
    .unwrap();
    assert_eq!(gp.fit_subsample_used(), 300);
    for (axis, a) in v["axes"].as_array().unwrap().iter().enumerate() {
        let want = &a["fitted"];
        let want_lml = want["log_marginal_likelihood"].as_f64().unwrap();
        let (h, lml) = (gp.hyper(axis), gp.log_marginal_likelihood(axis));
        eprintln!("axis {axis}: {h:?}, log ML {lml} (sklearn {want_lml})");
        assert!(
            lml >= want_lml - 1e-4,
            "axis {axis}: log ML {lml} below sklearn's {want_lml}"
        );
        let w = hyper(want);
        for (got, want) in [
            (h.length_px, w.length_px),
            (h.signal_var_px2, w.signal_var_px2),
            (h.noise_var_px2, w.noise_var_px2),
        ] {
            assert!(
                (got / want - 1.0).abs() < 0.02,
                "axis {axis}: {h:?} vs sklearn {w:?}"
            );
        }
    }
}

/// The estimator chosen by the data on the paper shape (seed 1, n = 4 500, 0.02 px noise, 101 x 101
/// grid inset 6 px), scored against the truth field: the default `calibrate` (`--estimator auto`)
/// ranks the four candidates, writes the ranking beside the grid, and what it picks is within 10%
/// of the scikit-learn GP's 0.0111 px worst case on these samples (the reference for this shape)
/// with RMS <= 0.0022 px, and no more than 5% worse than the best single candidate, each of which
/// is re-scored here at the parameters the ranking file states.
#[test]
#[ignore = "full tier: calibrate's default end to end with its GP searches, about 1.5 minutes"]
fn auto_picks_the_gp_on_the_paper_shape_and_meets_the_targets() {
    use stu_hil::estimators::grnn::exact::ExactGrnn;
    use stu_hil::estimators::local_linear::LocalLinearGrnn;
    use stu_hil::measurement::detector::Detector;
    use stu_hil::measurement::distortion::{DistortionField, Shape, ShapeField};
    use stu_hil::studies::scoring::ScoreGrid;

    let dir = std::env::temp_dir().join(format!("stu-hil-calibrate-gp-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let samples = dir.join("paper.samples.csv");
    let status = stu_hil()
        .args(["simulate-samples", "--shape", "paper", "--noise", "0.02"])
        .args(["--count", "4500", "--seed", "1", "--out"])
        .arg(&samples)
        .status()
        .unwrap();
    assert!(status.success());
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let axis = ScoreGrid::INSET_6.axis(&detector);
    let p = Covariates::default();
    let mut query = String::from("x_meas_px,y_meas_px\n");
    let mut points = Vec::new();
    for &y in &axis {
        for &x in &axis {
            let f = field.offset_px(x, y, &p);
            query.push_str(&format!("{:.9},{:.9}\n", x + f[0], y + f[1]));
            points.push(([x + f[0], y + f[1]], f));
        }
    }
    let query_path = dir.join("query.csv");
    std::fs::write(&query_path, query).unwrap();
    let (predictions, grid) = (dir.join("pred.csv"), dir.join("map.csv"));
    let out = stu_hil()
        .arg("calibrate")
        .arg("--samples")
        .arg(&samples)
        .arg("--query")
        .arg(&query_path)
        .arg("--predictions")
        .arg(&predictions)
        .arg("--export-grid")
        .arg(&grid)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("<- chosen"), "{stderr}");
    // The ranking beside the grid: four candidates, the lowest leave-one-out RMS chosen.
    let ranking = std::fs::read_to_string(dir.join("map.estimator.csv")).unwrap();
    let rows: Vec<Vec<&str>> = ranking
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(
        rows.iter().map(|r| r[0]).collect::<Vec<_>>(),
        ["exact", "local-linear", "gp", "gp-trend"],
        "{ranking}"
    );
    let loo: Vec<f64> = rows.iter().map(|r| r[1].parse().unwrap()).collect();
    let chosen = rows.iter().position(|r| r[2] == "1").unwrap();
    assert!(loo.iter().all(|l| *l >= loo[chosen]), "{ranking}");
    let sigma =
        |row: &[&str]| -> f64 { row[3].strip_prefix("sigma_px=").unwrap().parse().unwrap() };
    // Score what calibrate wrote, and the kernel candidates at their stated sigmas.
    let score = |estimate: &dyn Fn(usize, [f64; 2]) -> [f64; 2]| {
        let (mut worst, mut sum_sq) = (0.0f64, 0.0);
        for (k, (q, f)) in points.iter().enumerate() {
            let e = estimate(k, *q);
            let r = [f[0] - e[0], f[1] - e[1]];
            worst = worst.max(r[0].abs()).max(r[1].abs());
            sum_sq += r[0] * r[0] + r[1] * r[1];
        }
        (worst, (sum_sq / (2 * points.len()) as f64).sqrt())
    };
    let (dx, dy) = (
        read_column(&predictions, "dx_px"),
        read_column(&predictions, "dy_px"),
    );
    let auto = score(&|k, _| [dx[k], dy[k]]);
    let sample_rows = stu_hil::offline::samples::read_samples(&samples, &detector).unwrap();
    let grnn = ExactGrnn::from_samples(
        &sample_rows.samples,
        InputScale::POSITION_ONLY,
        sigma(&rows[0]),
    );
    let mut ll_base = grnn.clone();
    ll_base.set_sigma_px(sigma(&rows[1]));
    let ll = LocalLinearGrnn::new(ll_base);
    let grnn_score = score(&|_, q| grnn.estimate(q[0], q[1], &p).unwrap());
    let ll_score = score(&|_, q| ll.estimate(q[0], q[1], &p).unwrap());
    eprintln!(
        "paper: auto ({}) worst {:.4} RMS {:.4}; GRNN {:.4} {:.4}; local-linear {:.4} {:.4} px",
        rows[chosen][0], auto.0, auto.1, grnn_score.0, grnn_score.1, ll_score.0, ll_score.1
    );
    assert!(rows[chosen][0].starts_with("gp"), "{ranking}");
    assert!(auto.0 <= 1.1 * 0.0111 && auto.1 <= 0.0022, "auto {auto:?}");
    for other in [grnn_score, ll_score] {
        assert!(
            auto.0 <= 1.05 * other.0 && auto.1 <= 1.05 * other.1,
            "auto {auto:?} vs {other:?}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
