//! Calibration-core benchmarks (docs/benchmarks.md): correcting a 15-star exposure and learning a
//! sample with the exact GRNN (n = 4 500 and 100 000) and the bounded model (after 10^6 samples),
//! the bounded model's refresh and memory, the same for its local-linear estimate (with and without
//! shrinkage), and leave-one-out sigma selection at n = 4 500.
//!
//! Run: `cargo bench --bench calibration` (one core is used except by the CV benchmark, which
//! uses every core, as `calibrate` does).

// Measurement code, not the product: unwrap and expect allowed.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)]

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use std::hint::black_box;
use stu_hil::estimators::grnn::exact::ExactGrnn;
use stu_hil::estimators::grnn::online::{
    LiveEstimator, OnlineGrnn, OnlineGrnnConfig, DEFAULT_SHRINK_N_EFF,
};
use stu_hil::estimators::grnn::sigma::cross_validate;
use stu_hil::estimators::interface::ErrorEstimator;
use stu_hil::estimators::interface::InputScale;
use stu_hil::estimators::interface::Sample;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::studies::reproduce::generate_samples;
use stu_hil::support::rng::SimRng;

/// The reproduction's cross-validated sigma at 0.02 px noise (`stu-hil reproduce`: 14.4 px).
const CV_SIGMA_PX: f64 = 14.43;

fn samples(n: usize) -> Vec<Sample> {
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    generate_samples(&field, &detector, n, 0.02, 1)
}

fn exposure() -> Vec<(f64, f64)> {
    let mut rng = SimRng::new(77);
    (0..15)
        .map(|_| (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0)))
        .collect()
}

fn correct_all(model: &dyn ErrorEstimator, stars: &[(f64, f64)]) -> f64 {
    let p = Covariates::default();
    stars.iter().map(|&(x, y)| model.correct(x, y, &p).0).sum()
}

fn exact(c: &mut Criterion) {
    let stars = exposure();
    for n in [4_500, 100_000] {
        let model = ExactGrnn::from_samples(&samples(n), InputScale::POSITION_ONLY, CV_SIGMA_PX);
        c.bench_function(
            &format!("exact GRNN: correct 15-star exposure, n = {n}"),
            |b| b.iter(|| correct_all(black_box(&model), black_box(&stars))),
        );
    }
    let extra = samples(1)[0];
    c.bench_function("exact GRNN: learn one sample (n = 4500)", |b| {
        b.iter_batched_ref(
            || ExactGrnn::from_samples(&samples(4_500), InputScale::POSITION_ONLY, CV_SIGMA_PX),
            |m| m.learn(black_box(&extra)),
            BatchSize::LargeInput,
        )
    });
}

fn bounded(c: &mut Criterion) {
    let stars = exposure();
    let mut model = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), CV_SIGMA_PX)
        .expect("valid layout");
    let data = samples(1_000_000);
    for s in &data {
        model.learn(s);
    }
    model.refresh();
    eprintln!(
        "bounded model: {} samples learned, grid step {} px, memory {} bytes",
        model.samples_learned(),
        model.grid_step_px(),
        model.memory_bytes()
    );
    c.bench_function("bounded GRNN: correct 15-star exposure, 1e6 learned", |b| {
        b.iter(|| correct_all(black_box(&model), black_box(&stars)))
    });
    let mut k = 0usize;
    c.bench_function("bounded GRNN: learn one sample, 1e6 learned", |b| {
        b.iter(|| {
            k = (k + 1) % data.len();
            model.learn(black_box(&data[k]))
        })
    });
    c.bench_function("bounded GRNN: refresh lattice at CV sigma", |b| {
        b.iter(|| model.refresh())
    });
    // The same model serving the local-linear fit from its moment lattices (budget: within 3x
    // of the bounded GRNN's correction, still independent of the samples learned).
    model.set_estimator(LiveEstimator::LocalLinear);
    model.refresh();
    c.bench_function(
        "bounded local-linear: correct 15-star exposure, 1e6 learned",
        |b| b.iter(|| correct_all(black_box(&model), black_box(&stars))),
    );
    c.bench_function("bounded local-linear: refresh lattices at CV sigma", |b| {
        b.iter(|| model.refresh())
    });
    // And the correction with shrinkage toward zero on (the effective-count lattice read too).
    model.set_shrink_n_eff(DEFAULT_SHRINK_N_EFF);
    c.bench_function(
        "bounded local-linear + shrinkage: correct 15-star exposure, 1e6 learned",
        |b| b.iter(|| correct_all(black_box(&model), black_box(&stars))),
    );
}

fn sigma_selection(c: &mut Criterion) {
    let model = ExactGrnn::from_samples(&samples(4_500), InputScale::POSITION_ONLY, 1.0);
    let mut group = c.benchmark_group("sigma");
    group.sample_size(10);
    group.bench_function("LOO-CV over 23 sigmas (4-200 px), n = 4500", |b| {
        b.iter(|| cross_validate(black_box(&model), 4.0, 200.0))
    });
    group.finish();
}

criterion_group!(benches, exact, bounded, sigma_selection);
criterion_main!(benches);
