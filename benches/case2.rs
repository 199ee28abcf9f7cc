//! The cost of the Case 2 learning sources (docs/benchmarks.md): learning from one 15-star exposure with
//! `self` (its own solution as the reference) and with `bootstrap` (the N0 two-axis update and
//! roll fit of paper section 3.2 first), on the same corrected exposures; and the bootstrap's
//! reference alone; and the references `self` learns against (`stu_hil::pipeline::loo_reference`:
//! each
//! star without itself and its neighbours) alone. The difference of the first two is what the
//! bootstrap adds per exposure.
//!
//! Run: `cargo bench --bench case2 -- --warm-up-time 1 --measurement-time 3`.

// Measurement code, not the product: unwrap and expect allowed.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)]

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::sync::Arc;
use stu_hil::estimators::grnn::gauge::Gauge;
use stu_hil::estimators::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
use stu_hil::measurement::attitude::Gate;
use stu_hil::measurement::catalog::Catalog;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::geometry::unproject;
use stu_hil::pipeline::bootstrap::{Bootstrap, BootstrapSettings};
use stu_hil::pipeline::corrected_exposure::CorrectedExposure;
use stu_hil::pipeline::loo_reference::{
    leave_out_predictions, SolvedStar, DEFAULT_SELF_EXCLUSION_PX,
};
use stu_hil::pipeline::LearningSource;
use stu_hil::pipeline::NoiseModel;
use stu_hil::pipeline::Pipeline;
use stu_hil::pipeline::PipelineSettings;
use stu_hil::studies::bench::fifteen_star_exposures;

fn pipeline(catalog: &Arc<Catalog>, source: LearningSource) -> Pipeline {
    let detector = Detector::default();
    let mut model = OnlineGrnn::new(OnlineGrnnConfig::new(detector), 20.0).unwrap();
    model.set_gauge(Gauge::RigidFree);
    let settings = PipelineSettings {
        detector,
        q_stu_body: nalgebra::UnitQuaternion::identity(),
        epoch_jyear: 2026.0,
        noise: NoiseModel::default(),
        gate: Gate::default(),
        max_learn_error_px: 2.0,
        refresh_every_samples: 300,
    };
    // gamma = the whole detector, so every exposure goes through both updates (the worst case).
    Pipeline::new(catalog.clone(), settings, model, source).with_bootstrap(BootstrapSettings {
        n0_radius_px: 400.0,
        ..BootstrapSettings::default()
    })
}

fn learning(c: &mut Criterion) {
    let catalog = Arc::new(Catalog::hipparcos().unwrap());
    let raw = fifteen_star_exposures(&catalog, 1_000, 5, 0.05);
    let mut corrector = pipeline(&catalog, LearningSource::Off);
    let corrected: Vec<CorrectedExposure> = raw.iter().map(|e| corrector.correct(e)).collect();
    for (name, source) in [
        (
            "learn one 15-star exposure, self",
            LearningSource::SelfSolution,
        ),
        (
            "learn one 15-star exposure, bootstrap",
            LearningSource::Bootstrap,
        ),
    ] {
        let mut p = pipeline(&catalog, source);
        let mut learned = Vec::new();
        let mut k = 0;
        c.bench_function(name, |b| {
            b.iter(|| {
                learned.clear();
                k = (k + 1) % corrected.len();
                black_box(p.learn_autonomous(&corrected[k], &mut learned))
            })
        });
    }
    let mut bootstrap = Bootstrap::new(BootstrapSettings {
        n0_radius_px: 400.0,
        ..BootstrapSettings::default()
    });
    let f = Detector::default().focal_px();
    let mut k = 0;
    c.bench_function("bootstrap reference alone, 15 stars", |b| {
        b.iter(|| {
            k = (k + 1) % corrected.len();
            let e = &corrected[k];
            let q = e
                .attitude
                .as_ref()
                .map(|a| a.q_stu_icrs)
                .unwrap_or_default();
            black_box(bootstrap.reference(e, &q, f))
        })
    });
    // What `self` computes per exposure for its references: the gated-in stars as the solution
    // weighted them (without the map-count factor), then one step per star without the star and
    // its neighbours.
    let noise = NoiseModel::default();
    let solved: Vec<(nalgebra::UnitQuaternion<f64>, Vec<SolvedStar>)> = corrected
        .iter()
        .filter_map(|e| {
            let q = e.attitude.as_ref()?.q_stu_icrs;
            let stars = e
                .stars
                .iter()
                .filter(|s| s.used)
                .map(|s| SolvedStar {
                    stu: unproject(s.x_corr_px / f, s.y_corr_px / f),
                    icrs: s.icrs,
                    weight: (noise.sigma_px(s.mag, noise.model_term_px(0)) / f).powi(-2),
                })
                .collect();
            Some((q, stars))
        })
        .collect();
    let mut k = 0;
    let exclusion_rad = DEFAULT_SELF_EXCLUSION_PX / f;
    c.bench_function(
        "self references alone (neighbours left out), 15 stars",
        |b| {
            b.iter(|| {
                k = (k + 1) % solved.len();
                let (q, stars) = &solved[k];
                black_box(leave_out_predictions(q, stars, exclusion_rad))
            })
        },
    );
}

criterion_group!(benches, learning);
criterion_main!(benches);
