//! The exact Gaussian process (`calibrate --estimator gp`) and `--estimator auto` against
//! independent oracles: scikit-learn's GP on the same data (golden vectors written by
//! `scripts/gen_gp_vectors.py`, committed, so this test needs no Python), and the truth field
//! that made the samples.

use serde_json::Value;
use stu_hil::distortion::Covariates;
use stu_hil::grnn::gp::{GaussianProcess, GpHyper, GpOptions};
use stu_hil::grnn::{ErrorEstimator, InputScale, Sample};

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
