//! The cost of the Case 2 learning sources (issue 9): learning from one 15-star exposure with
//! `self` (its own solution as the reference) and with `bootstrap` (the N0 two-axis update and
//! roll fit of paper section 3.2 first), on the same corrected exposures; and the bootstrap's
//! reference alone. The difference of the first two is what the bootstrap adds per exposure.
//!
//! Run: `cargo bench --bench case2`.

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::sync::Arc;
use stu_hil::attitude::Gate;
use stu_hil::bootstrap::{Bootstrap, BootstrapSettings};
use stu_hil::catalog::Catalog;
use stu_hil::detector::Detector;
use stu_hil::distortion::{Covariates, DistortionField, Shape, ShapeField};
use stu_hil::geometry::attitude_from_boresight;
use stu_hil::grnn::gauge::Gauge;
use stu_hil::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
use stu_hil::pipeline::{
    CorrectedExposure, LearningSource, NoiseModel, Pipeline, PipelineSettings,
};
use stu_hil::rng::SimRng;
use stu_protocols::{Exposure, Star};

/// Exposures of 15 real catalogue stars each (the paper's count), paper distortion, 0.05 px noise.
fn exposures(catalog: &Catalog, count: usize) -> Vec<Exposure> {
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let mut rng = SimRng::new(5);
    let mut out = Vec::with_capacity(count);
    while out.len() < count {
        let q = attitude_from_boresight(
            rng.uniform_in(0.0, std::f64::consts::TAU),
            rng.uniform_in(-1.2, 1.2),
            rng.uniform_in(0.0, std::f64::consts::TAU),
        );
        let view = catalog.stars_in_view(&q, &detector, 7.0, 2026.0);
        if view.len() < 15 {
            continue;
        }
        let stars = view
            .iter()
            .take(15)
            .map(|s| {
                let d = field.offset_px(s.x_px, s.y_px, &Covariates::default());
                Star {
                    hip: s.star.hip,
                    x_px: s.x_px + d[0] + 0.05 * rng.normal(),
                    y_px: s.y_px + d[1] + 0.05 * rng.normal(),
                    mag: s.star.vmag,
                }
            })
            .collect();
        out.push(Exposure {
            counter: out.len() as u32,
            time_us: out.len() as u64 * 10_000,
            ccd_temp_c: 20.0,
            optics_temp_c: 20.0,
            attitude: None,
            stars,
        });
    }
    out
}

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
    let raw = exposures(&catalog, 1_000);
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
}

criterion_group!(benches, learning);
criterion_main!(benches);
