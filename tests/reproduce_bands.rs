//! The paper's section 5 behaviour, checked against the bands the README states.

// Test code: unwrap and expect allowed.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

use stu_hil::estimators::grnn::exact::ExactGrnn;
use stu_hil::estimators::interface::InputScale;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::studies::reproduce::{self, names, ReproduceConfig};
use stu_hil::studies::scoring::{score, ScoreGrid};

#[test]
fn reproduction_falls_inside_the_readme_bands() {
    let config = ReproduceConfig {
        noise_levels_px: vec![0.02],
        seeds: vec![1, 2, 3],
        ..ReproduceConfig::default()
    };
    let tables = reproduce::run(&config).unwrap();
    let t = &tables[0];
    let worst = |name: &str| -> Vec<f64> {
        t.method(name)
            .unwrap()
            .scores
            .iter()
            .map(|s| s.worst_px)
            .collect()
    };
    let rms = |name: &str| -> Vec<f64> {
        t.method(name)
            .unwrap()
            .scores
            .iter()
            .map(|s| s.rms_px)
            .collect()
    };
    let mean = |v: Vec<f64>| v.iter().sum::<f64>() / v.len() as f64;
    eprintln!("{}", reproduce::format_tables(&config, &tables));
    // One score per seed for every method compared below: a model that failed to build must
    // not leave an empty list that the comparisons then pass over.
    for name in [
        names::NONE,
        names::GRNN_042,
        names::GRNN_021,
        names::GRNN_CV,
        names::ONLINE_CV,
    ] {
        assert_eq!(
            worst(name).len(),
            config.seeds.len(),
            "{name}: worst-case scores"
        );
        assert_eq!(rms(name).len(), config.seeds.len(), "{name}: RMS scores");
    }
    // README band: no correction is the 0.1 px pattern itself.
    assert!((mean(worst(names::NONE)) - 0.1).abs() < 1e-9);
    // README bands for the paper's sigmas with the pinned pattern.
    let w042 = mean(worst(names::GRNN_042));
    let w021 = mean(worst(names::GRNN_021));
    assert!((0.07..=0.08).contains(&w042), "sigma 0.042: {w042}");
    assert!((0.05..=0.055).contains(&w021), "sigma 0.021: {w021}");
    // Cross-validated sigma beats the paper's best 0.034 px worst case, on every seed.
    for w in worst(names::GRNN_CV) {
        assert!(w < 0.034, "CV worst {w}");
    }
    // The bounded model is within 10% of the exact GRNN at the same sigma, on every seed.
    let mut compared = 0;
    for (a, b) in worst(names::ONLINE_CV).iter().zip(worst(names::GRNN_CV)) {
        assert!((a - b).abs() <= 0.1 * b, "bounded worst {a} vs exact {b}");
        compared += 1;
    }
    for (a, b) in rms(names::ONLINE_CV).iter().zip(rms(names::GRNN_CV)) {
        assert!((a - b).abs() <= 0.1 * b, "bounded RMS {a} vs exact {b}");
        compared += 1;
    }
    assert_eq!(
        compared,
        2 * config.seeds.len(),
        "bounded-model scores compared"
    );
}

/// "Heavy smoothing bias that more data does not remove": at sigma = 0.042 the worst case with
/// four times the data (and no noise at all) stays where it was.
#[test]
fn the_paper_sigma_bias_does_not_shrink_with_more_data() {
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let sigma = detector.length_to_px(0.042);
    let worst_at = |n: usize, noise: f64| {
        let samples = reproduce::generate_samples(&field, &detector, n, noise, 7);
        let model = ExactGrnn::from_samples(&samples, InputScale::POSITION_ONLY, sigma);
        score(
            &field,
            Some(&model),
            &detector,
            &ScoreGrid::EDGE_TO_EDGE,
            &Covariates::default(),
        )
        .worst_px
    };
    let (small, large) = (worst_at(4500, 0.02), worst_at(18_000, 0.0));
    assert!(
        large > 0.07 && (large - small).abs() < 0.005,
        "n=4500: {small}, n=18000 noiseless: {large}"
    );
}
