//! The paper's section 5 behaviour (docs/reproduce.md): the reproduction's GRNN at the paper's
//! two sigmas against the GRNN of eq 14 evaluated here by brute force on the same samples, and
//! the paper's claims about them (smoothing bias that more data does not remove, the smaller
//! sigma better, the leave-one-out sigma better than the paper's best).

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use stu_hil::estimators::grnn::exact::ExactGrnn;
use stu_hil::estimators::interface::InputScale;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::studies::reproduce::{self, names, ReproduceConfig};
use stu_hil::studies::scoring::{score, ScoreGrid};

#[test]
fn reproduction_matches_eq_14_and_the_papers_claims() {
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
    // Band: no correction is the 0.1 px pattern itself.
    assert!((mean(worst(names::NONE)) - 0.1).abs() < 1e-9);
    // The paper's sigmas: every seed's worst case equals eq 14 evaluated by brute force, and
    // the smaller sigma is the better one (the paper's 0.051 / 0.034 px are about two thirds of
    // these: it fitted a pattern about two thirds as strong as the pinned one).
    for (k, (name, sigma_rad)) in [(names::GRNN_042, 0.042), (names::GRNN_021, 0.021)]
        .into_iter()
        .enumerate()
    {
        for (seed, got) in config.seeds.iter().zip(worst(name)) {
            let want = brute_force_worst(&config, *seed, sigma_rad);
            assert!(
                (got - want).abs() <= 1e-6 * want,
                "{name}, seed {seed}: {got} vs eq 14 by brute force {want} (sigma #{k})"
            );
        }
    }
    let w042 = mean(worst(names::GRNN_042));
    let w021 = mean(worst(names::GRNN_021));
    assert!(w021 < w042, "sigma 0.021: {w021} vs 0.042: {w042}");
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

/// Worst case over the edge-to-edge grid of eq 14's estimate, `Y_hat(x') = sum_i Y_i K_i /
/// sum_i K_i` with `K_i = exp(-|x' - x'_i|^2 / (2 sigma^2))`, written out here: at each grid
/// point's true position `x` the tracker measures `x' = x + F(x)`, and what is left is
/// `F(x) - Y_hat(x')`. The samples are the reproduction's own (its generator, same seed).
fn brute_force_worst(config: &ReproduceConfig, seed: u64, sigma_rad: f64) -> f64 {
    use stu_hil::measurement::distortion::DistortionField;
    let detector = config.detector;
    let field = ShapeField::new(config.shape.clone(), &detector, config.amplitude_px);
    let n = config.exposures * config.stars_per_exposure;
    let samples = reproduce::generate_samples(&field, &detector, n, 0.02, seed);
    let sigma = detector.length_to_px(sigma_rad);
    let p = Covariates::default();
    let axis = ScoreGrid::EDGE_TO_EDGE.axis(&detector);
    let mut worst: f64 = 0.0;
    for &y in &axis {
        for &x in &axis {
            let f = field.offset_px(x, y, &p);
            let (qx, qy) = (x + f[0], y + f[1]);
            let (mut den, mut num) = (0.0, [0.0, 0.0]);
            for s in &samples {
                let d2 = (s.x_meas_px - qx).powi(2) + (s.y_meas_px - qy).powi(2);
                let k = (-d2 / (2.0 * sigma * sigma)).exp();
                den += k;
                num[0] += k * s.error_px[0];
                num[1] += k * s.error_px[1];
            }
            worst = worst
                .max((f[0] - num[0] / den).abs())
                .max((f[1] - num[1] / den).abs());
        }
    }
    worst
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
