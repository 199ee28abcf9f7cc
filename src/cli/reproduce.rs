//! `stu-hil reproduce`: the paper's section 5 example from the command line.

use crate::measurement::detector::Detector;
use crate::measurement::distortion::Shape;
use crate::studies::reproduce::{self, ReproduceConfig};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ReproduceArgs {
    /// Exposures per data set (the paper: 300).
    #[arg(long, default_value_t = 300)]
    exposures: usize,
    /// Stars per exposure at uniformly random positions (the paper: 15).
    #[arg(long, default_value_t = 15)]
    stars: usize,
    /// Per-axis centroid noise levels to table, px, comma separated.
    #[arg(long, value_delimiter = ',', default_values_t = [0.02, 0.05, 0.1])]
    noise: Vec<f64>,
    /// Number of seeds (data sets) per noise level.
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// First seed; the others follow it.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Truth distortion: paper, radial, legendre[:SEED].
    #[arg(long, default_value = "paper", value_parser = parse_shape)]
    shape: Shape,
    /// Worst-case amplitude of the truth distortion, px.
    #[arg(long, default_value_t = 0.1)]
    amplitude: f64,
    /// Grid step of the bounded online model, px.
    #[arg(long, default_value_t = 8.0)]
    grid_step: f64,
    /// Directory for the figures (SVG + PNG); none when omitted.
    #[arg(long, default_value = "out/reproduce")]
    figures: PathBuf,
    /// Do not write figures.
    #[arg(long)]
    no_figures: bool,
}

pub fn parse_shape(text: &str) -> Result<Shape, String> {
    Shape::parse(text).ok_or_else(|| {
        format!("unknown shape `{text}` (expected paper, radial or legendre[:SEED])")
    })
}

pub fn run_reproduce(args: ReproduceArgs) -> Result<(), String> {
    if args.noise.iter().any(|n| !(n.is_finite() && *n >= 0.0)) {
        return Err("--noise values must be finite and non-negative".into());
    }
    if args.exposures == 0 || args.stars == 0 || args.seeds == 0 {
        return Err("--exposures, --stars and --seeds must be positive".into());
    }
    let config = ReproduceConfig {
        detector: Detector::default(),
        exposures: args.exposures,
        stars_per_exposure: args.stars,
        noise_levels_px: args.noise,
        seeds: (args.seed..args.seed + args.seeds).collect(),
        shape: args.shape,
        amplitude_px: args.amplitude,
        online_grid_step_px: args.grid_step,
        figures_dir: (!args.no_figures).then_some(args.figures.clone()),
        ..ReproduceConfig::default()
    };
    let tables = reproduce::run(&config).map_err(|e| e.to_string())?;
    print!("{}", reproduce::format_tables(&config, &tables));
    if !args.no_figures {
        println!(
            "\nfigures 1-7 (SVG and PNG) written to {}",
            args.figures.display()
        );
    }
    Ok(())
}
