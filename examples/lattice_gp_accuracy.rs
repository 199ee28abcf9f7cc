//! Accuracy of the lattice GP (`stu_hil::estimators::lattice_gp`) on the paper shape, 0.02 px
//! noise, against the truth on the 101 x 101 grid inset 6 px (as tests/calibrate_cli.rs scores),
//! next to the exact GP (marginal likelihood, `estimators::gp`) and the bounded GRNN (the daemon's
//! model at the leave-one-out sigma of a 4 500-sample subsample, scaled by `(n / 4500)^(-1/6)` and
//! floored at 1.5 lattice steps, as the daemon's reservoir rule does), at n = 4 500 and 10^6. The
//! lattice GP is run on the 8 px lattice and on finer ones (4 px, at 10^5 samples and more) to show
//! the part of its error that is binning.
//!
//! `cargo run --release --example lattice_gp_accuracy [-- N ...]`

use std::time::Instant;
use stu_hil::estimators::gp::{GaussianProcess, GpOptions};
use stu_hil::estimators::grnn::exact::ExactGrnn;
use stu_hil::estimators::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
use stu_hil::estimators::grnn::sigma::cross_validate;
use stu_hil::estimators::interface::ErrorEstimator;
use stu_hil::estimators::interface::InputScale;
use stu_hil::estimators::lattice_gp::{fit_hyper, noise_from_spread, LatticeGp, LatticeStats};
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::studies::reproduce::generate_samples;
use stu_hil::studies::scoring::{score, ScoreGrid};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let counts: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse())
        .collect::<Result<_, _>>()?;
    let counts = if counts.is_empty() {
        vec![4500, 1_000_000]
    } else {
        counts
    };
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let p = Covariates::default();
    let grid = ScoreGrid::INSET_6;
    let report = |label: &str, est: &dyn ErrorEstimator, seconds: f64| {
        let s = score(&field, Some(est), &detector, &grid, &p);
        println!(
            "{label:<44} worst {:.5} px  RMS {:.5} px  ({seconds:.1} s)",
            s.worst_px, s.rms_px
        );
    };
    for n in counts {
        println!("paper shape, n = {n}, 0.02 px noise, seed 1, scored inset 6 px:");
        let samples = generate_samples(&field, &detector, n, 0.02, 1);
        // A finer lattice only where the binning could matter beside the noise.
        let steps: &[f64] = if n >= 100_000 { &[8.0, 4.0] } else { &[8.0] };
        for &step in steps {
            let stats = LatticeStats::from_samples(&detector, step, &samples)?;
            let noise = noise_from_spread(&stats.counts, &stats.sums, &stats.sum_squares);
            for (given, tag) in [(noise, "noise from spread"), (None, "noise by likelihood")] {
                if tag == "noise from spread" && given.is_none() {
                    println!("  lattice GP {step} px: too few populated nodes for the spread");
                    continue;
                }
                let t2 = Instant::now();
                let fit = fit_hyper(stats.side, stats.step_px, &stats.counts, &stats.sums, given)?;
                let gp = LatticeGp::fit(&stats, Some(fit.hyper))?;
                let h = fit.hyper;
                report(
                    &format!("  lattice GP {step} px, {tag}"),
                    &gp,
                    t2.elapsed().as_secs_f64(),
                );
                println!(
                    "      l {:.1} px, s {:.2e} {:.2e}, noise {:.2e} {:.2e} px^2, CG {:?}, {} evaluations",
                    h.length_px,
                    h.signal_var_px2[0],
                    h.signal_var_px2[1],
                    h.noise_var_px2[0],
                    h.noise_var_px2[1],
                    gp.solution().iterations,
                    fit.evaluations
                );
            }
        }
        // The exact GP: every sample up to 4 500, a stated subsample above.
        let t = Instant::now();
        let options = GpOptions {
            max_exact: 4500,
            ..GpOptions::default()
        };
        let exact_gp = GaussianProcess::fit(&samples, InputScale::POSITION_ONLY, &options)?;
        let h = exact_gp.hyper(0);
        report(
            &format!("  exact GP ({} samples)", exact_gp.len()),
            &exact_gp,
            t.elapsed().as_secs_f64(),
        );
        println!(
            "      l {:.1} px, s {:.2e}, noise {:.2e} px^2 (axis 0)",
            h.length_px, h.signal_var_px2, h.noise_var_px2
        );
        // The bounded GRNN at the daemon's sigma rule.
        let t = Instant::now();
        let sub = &samples[..samples.len().min(4500)];
        let exact = ExactGrnn::from_samples(sub, InputScale::POSITION_ONLY, 1.0);
        let cv = cross_validate(&exact, 2.0, 200.0).ok_or("too few samples")?;
        let mut model = OnlineGrnn::new(OnlineGrnnConfig::new(detector), 1.0)?;
        let sigma = (cv.best.sigma_px * (n as f64 / sub.len() as f64).powf(-1.0 / 6.0))
            .max(1.5 * model.grid_step_px());
        model.set_sigma_px(sigma);
        for s in &samples {
            model.learn(s);
        }
        model.refresh();
        report(
            &format!("  bounded GRNN 8 px, sigma {sigma:.1} px"),
            &model,
            t.elapsed().as_secs_f64(),
        );
    }
    Ok(())
}
