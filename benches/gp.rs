//! The exact GP's dense linear algebra: one exact solve at fixed hyperparameters (n = 2 000 and
//! 4 500) (kernel matrix,
//! blocked Cholesky, blocked triangular inverse, closed-form leave-one-out; both axes on two
//! threads) against nalgebra's own (unblocked) Cholesky of one axis' matrix of the same size.
//!
//! Run: `cargo bench --bench gp`.

// Measurement code, not the product: unwrap and expect allowed.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)]

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use stu_hil::estimators::gp::{GaussianProcess, GpHyper, GpOptions};
use stu_hil::estimators::interface::InputScale;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::{Shape, ShapeField};
use stu_hil::studies::reproduce::generate_samples;

const N: usize = 2000;

fn gp(c: &mut Criterion) {
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let samples = generate_samples(&field, &detector, N, 0.02, 1);
    let h = GpHyper {
        signal_var_px2: 4e-3,
        length_px: 170.0,
        noise_var_px2: 4e-4,
    };
    let options = GpOptions {
        hyper: Some([h, h]),
        ..GpOptions::default()
    };
    let mut group = c.benchmark_group("gp");
    group.sample_size(10);
    for n in [N, 4500] {
        let samples = generate_samples(&field, &detector, n, 0.02, 1);
        group.bench_function(format!("exact solve, both axes, n = {n}"), |b| {
            b.iter(|| {
                GaussianProcess::fit(black_box(&samples), InputScale::POSITION_ONLY, &options)
                    .unwrap()
                    .loo_rms_px()
            })
        });
    }
    let kernel = nalgebra::DMatrix::from_fn(N, N, |i, j| {
        let (a, b) = (&samples[i], &samples[j]);
        let d2 = (a.x_meas_px - b.x_meas_px).powi(2) + (a.y_meas_px - b.y_meas_px).powi(2);
        h.signal_var_px2 * (-d2 / (2.0 * h.length_px * h.length_px)).exp()
            + if i == j { h.noise_var_px2 } else { 0.0 }
    });
    group.bench_function("nalgebra cholesky only, one axis, n = 2000", |b| {
        b.iter(|| black_box(kernel.clone()).cholesky().is_some())
    });
    group.finish();
}

criterion_group!(benches, gp);
criterion_main!(benches);
