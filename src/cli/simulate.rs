//! `stu-hil simulate-samples`: a samples CSV like the paper's example.

use crate::cli::detector::DetectorArgs;
use crate::cli::reproduce::parse_shape;
use crate::measurement::distortion::Shape;
use crate::measurement::distortion::ShapeField;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct SimulateArgs {
    /// Output samples CSV.
    #[arg(long)]
    out: PathBuf,
    /// Number of samples (the paper: 4500).
    #[arg(long, default_value_t = 4500)]
    count: usize,
    /// Per-axis centroid noise, px.
    #[arg(long, default_value_t = 0.02)]
    noise: f64,
    /// Truth distortion: paper, radial, legendre[:SEED].
    #[arg(long, default_value = "paper", value_parser = parse_shape)]
    shape: Shape,
    /// Worst-case amplitude of the truth distortion, px.
    #[arg(long, default_value_t = 0.1)]
    amplitude: f64,
    /// Pixel-phase (S-curve) error added to each measured axis, px: A sin(2 pi phase) of the
    /// true position, phase = x - floor(x) - 1/2 (as stu-sim's --s-curve-px).
    #[arg(long, default_value_t = 0.0)]
    s_curve_px: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[command(flatten)]
    detector: DetectorArgs,
}

pub fn run_simulate(args: SimulateArgs) -> Result<(), String> {
    if !(args.noise.is_finite() && args.noise >= 0.0) || args.count == 0 {
        return Err("--noise must be non-negative and --count positive".into());
    }
    if !(args.s_curve_px.is_finite() && args.s_curve_px >= 0.0) {
        return Err("--s-curve-px must be non-negative".into());
    }
    let detector = args.detector.detector()?;
    let field = ShapeField::new(args.shape, &detector, args.amplitude);
    // Streamed: constant memory whatever the count.
    let samples = crate::offline::calibrate_scale::SimulatedSamples::new(
        &field, &detector, args.count, args.noise, args.seed,
    );
    // The S-curve is a function of the true position's phase, as stu-sim injects it.
    let s_curve_px = args.s_curve_px;
    let samples = samples.map(move |mut s| {
        if s_curve_px > 0.0 {
            let truth = [s.x_meas_px - s.error_px[0], s.y_meas_px - s.error_px[1]];
            let add = truth.map(|v| {
                s_curve_px
                    * (std::f64::consts::TAU * crate::estimators::phase::pixel_phase(v)).sin()
            });
            (s.x_meas_px, s.y_meas_px) = (s.x_meas_px + add[0], s.y_meas_px + add[1]);
            s.error_px = [s.error_px[0] + add[0], s.error_px[1] + add[1]];
        }
        s
    });
    let rows = crate::offline::calibrate_scale::write_samples_csv(&args.out, samples)
        .map_err(|e| format!("{}: cannot write: {e}", args.out.display()))?;
    eprintln!(
        "simulate-samples: wrote {rows} samples to {}",
        args.out.display()
    );
    Ok(())
}
