//! One lattice-GP refresh (`stu_hil::estimators::lattice_gp::posterior_mean_on_lattice`, both axes)
//! on the full 129 x 129 lattice of a 1024 px detector (8 px step, 16 641 nodes) after 10^5,
//! 10^6 and 10^8 samples learned: cold, and warm-started from the refresh 1% of the samples
//! earlier. Data: the paper shape (0.1 px) plus 0.02 px noise, stars uniform over the
//! detector, binned exactly as the bounded model bins them (every sample drawn and binned; the
//! 10^8 set takes a while to build). Hyperparameters fixed at the exact GP's values on this
//! shape scaled to the larger detector: length 340 px, signal 4e-3 px^2, noise 4e-4 px^2.
//! Tolerance: [`DEFAULT_TOLERANCE`] (relative residual 1e-8).
//!
//! Run: `cargo bench --bench lattice_gp`. The budget is 50 ms per refresh at 10^8
//! (docs/benchmarks.md).

// Measurement code, not the product: unwrap and expect allowed.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)]

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use stu_hil::estimators::interface::Sample;
use stu_hil::estimators::lattice_gp::{
    posterior_mean_on_lattice, LatticeGpHyper, LatticeGpSolution, LatticeStats, DEFAULT_TOLERANCE,
};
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

/// The node statistics after `n` samples and after 99% of them.
fn binned(n: u64) -> (LatticeStats, LatticeStats) {
    let detector = Detector::new(1024, 16.0).expect("detector");
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let mut stats = LatticeStats::new(&detector, 8.0).expect("lattice");
    let mut positions = SimRng::substream(n, 1);
    let mut noise = SimRng::substream(n, 2);
    let h = detector.half_extent_px();
    let p = Covariates::default();
    let mut earlier = None;
    for k in 0..n {
        if k == n - n / 100 {
            earlier = Some(stats.clone());
        }
        let (x, y) = (positions.uniform_in(-h, h), positions.uniform_in(-h, h));
        let f = field.offset_px(x, y, &p);
        let e = [f[0] + 0.02 * noise.normal(), f[1] + 0.02 * noise.normal()];
        stats.add(&Sample {
            x_meas_px: x + e[0],
            y_meas_px: y + e[1],
            covariates: p,
            error_px: e,
        });
    }
    (earlier.expect("n >= 100"), stats)
}

fn solve(stats: &LatticeStats, warm: Option<&LatticeGpSolution>) -> LatticeGpSolution {
    posterior_mean_on_lattice(
        stats.side,
        stats.step_px,
        &stats.counts,
        &stats.sums,
        &HYPER,
        DEFAULT_TOLERANCE,
        warm.map(|w| w.weights.as_slice()),
    )
    .expect("valid statistics")
}

fn lattice_gp(c: &mut Criterion) {
    let mut group = c.benchmark_group("lattice_gp");
    group.sample_size(10);
    for (n, label) in [
        (100_000u64, "1e5"),
        (1_000_000, "1e6"),
        (100_000_000, "1e8"),
    ] {
        let (earlier, stats) = binned(n);
        let previous = solve(&earlier, None);
        let cold = solve(&stats, None);
        let warm = solve(&stats, Some(&previous));
        let tight = posterior_mean_on_lattice(
            stats.side,
            stats.step_px,
            &stats.counts,
            &stats.sums,
            &HYPER,
            1e-12,
            None,
        )
        .expect("valid statistics");
        let diff = cold
            .mean_px
            .iter()
            .zip(&tight.mean_px)
            .flat_map(|(a, b)| [(a[0] - b[0]).abs(), (a[1] - b[1]).abs()])
            .fold(0.0, f64::max);
        eprintln!(
            "n = {label}: cold CG {:?} residual {:.1e} {:.1e}; warm CG {:?} residual {:.1e} {:.1e}; \
             max |mean - mean at 1e-12| {diff:.1e} px",
            cold.iterations,
            cold.residual[0],
            cold.residual[1],
            warm.iterations,
            warm.residual[0],
            warm.residual[1],
        );
        assert!(cold.is_converged() && warm.is_converged());
        group.bench_function(format!("refresh 129x129, n = {label}, cold"), |b| {
            b.iter(|| solve(black_box(&stats), None))
        });
        group.bench_function(format!("refresh 129x129, n = {label}, warm"), |b| {
            b.iter(|| solve(black_box(&stats), Some(&previous)))
        });
    }
    group.finish();
}

criterion_group!(benches, lattice_gp);
criterion_main!(benches);
