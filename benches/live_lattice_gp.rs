//! The live model's refresh job ([`OnlineGrnn::refresh_job`] + [`RefreshJob::run`], what the
//! daemon's background thread does) on a 1024 px detector at 8 px (129 x 129 nodes) after 10^8
//! samples learned, where the lattice GP's conjugate gradients are worst conditioned: the
//! lattice GP (warm-started from the refresh 1% of the samples earlier, hyperparameters handed
//! in), the plain GRNN and the local-linear refresh of the same statistics in the same run, and
//! once the job that also refits the model's own GP hyperparameters (done when the samples
//! learned double). Data: the paper shape (0.1 px) plus 0.02 px noise, stars uniform over the
//! detector, every sample learned by the model. Hyperparameters: those of `benches/lattice_gp.rs`.
//!
//! Run: `cargo bench --bench live_lattice_gp`. The budget is 50 ms per refresh
//! (docs/benchmarks.md).

// Measurement code, not the product: unwrap and expect allowed.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)]

use criterion::{criterion_group, criterion_main, Criterion};
use stu_hil::estimators::grnn::online::refresh::RefreshJob;
use stu_hil::estimators::grnn::online::LiveEstimator;
use stu_hil::estimators::grnn::online::OnlineGrnn;
use stu_hil::estimators::grnn::online::OnlineGrnnConfig;
use stu_hil::estimators::interface::Sample;
use stu_hil::estimators::lattice_gp::LatticeGpHyper;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::support::rng::SimRng;

const HYPER: LatticeGpHyper = LatticeGpHyper {
    length_px: 340.0,
    signal_var_px2: [4e-3; 2],
    noise_var_px2: [4e-4; 2],
};
const SAMPLES: u64 = 100_000_000;

/// A model that learned `SAMPLES` samples, its lattice GP solved at 99% of them.
fn model() -> OnlineGrnn {
    let detector = Detector::new(1024, 16.0).expect("detector");
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let config = OnlineGrnnConfig::new(detector);
    let mut model = OnlineGrnn::new(config, 20.0).expect("layout");
    model.set_estimator(LiveEstimator::LatticeGp);
    model.set_gp_hyper(Some(HYPER));
    let mut positions = SimRng::substream(SAMPLES, 1);
    let mut noise = SimRng::substream(SAMPLES, 2);
    let h = detector.half_extent_px();
    let p = Covariates::default();
    for k in 0..SAMPLES {
        if k == SAMPLES - SAMPLES / 100 {
            model.refresh();
        }
        let (x, y) = (positions.uniform_in(-h, h), positions.uniform_in(-h, h));
        let f = field.offset_px(x, y, &p);
        let e = [f[0] + 0.02 * noise.normal(), f[1] + 0.02 * noise.normal()];
        model.learn(&Sample {
            x_meas_px: x + e[0],
            y_meas_px: y + e[1],
            covariates: p,
            error_px: e,
        });
    }
    model
}

fn with_estimator(model: &OnlineGrnn, estimator: LiveEstimator) -> RefreshJob {
    let mut m = model.clone();
    m.set_estimator(estimator);
    m.refresh_job()
}

fn live_lattice_gp(c: &mut Criterion) {
    let model = model();
    let gp = model.refresh_job();
    let grnn = with_estimator(&model, LiveEstimator::Grnn);
    let local_linear = with_estimator(&model, LiveEstimator::LocalLinear);
    let mut own = model.clone();
    own.set_gp_hyper(None);
    let refit = own.refresh_job();
    let mut check = model.clone();
    check.install(gp.clone().run()).expect("current job");
    let counters = check.refresh_counters();
    eprintln!(
        "n = 1e8: lattice GP warm CG iterations {:?}, failures {}",
        counters.gp_last_iterations, counters.gp_failures
    );
    assert_eq!(counters.gp_failures, 0);
    let mut group = c.benchmark_group("live_refresh_129x129_1e8");
    group.sample_size(10);
    group.bench_function("lattice-gp, warm", |b| b.iter(|| gp.clone().run()));
    group.bench_function("grnn", |b| b.iter(|| grnn.clone().run()));
    group.bench_function("local-linear", |b| b.iter(|| local_linear.clone().run()));
    group.bench_function("lattice-gp, refitting its hyperparameters", |b| {
        b.iter(|| refit.clone().run())
    });
    group.finish();
}

criterion_group!(benches, live_lattice_gp);
criterion_main!(benches);
