//! `stu-hil calibrate`: its flags, and the flags turned into [`CalibrateOptions`].

use crate::cli::detector::DetectorArgs;
use crate::cli::outputs::{check_outputs_are_not_inputs, resolved};
use crate::estimators::covariate_scales::AutoScales;
use crate::estimators::gp::GpOptions;
use crate::estimators::interface::InputScale;
use crate::offline::calibrate;
use crate::offline::calibrate_options::CalibrateOptions;
use crate::offline::calibrate_options::CalibrateReport;
use crate::offline::calibrate_options::EstimatorKind;
use crate::offline::calibrate_options::SigmaChoice;
use std::path::PathBuf;

/// The leave-one-out range of `calibrate --sigma auto` (the grid runs from the top down to the
/// first value at or below the bottom: 200 px down to 3.6 px).
const CALIBRATE_SIGMA_AUTO_PX: (f64, f64) = (4.0, 200.0);

#[derive(clap::Args)]
pub struct CalibrateArgs {
    /// Samples CSV: x_meas_px,y_meas_px,x_ref_px,y_ref_px[,b_v,ccd_temp_c,optics_temp_c]; several
    /// files (repeat the flag or list them) or directories of *.csv are merged.
    #[arg(long, required = true, num_args = 1..)]
    samples: Vec<PathBuf>,
    /// Write the bounded model (checkpoint format) for `model merge` or the daemon.
    #[arg(long)]
    save_model: Option<PathBuf>,
    /// Lattice step of the bounded model, px (default: from the row count when streaming, 8
    /// otherwise); models to be merged need the same step.
    #[arg(long)]
    lattice_step: Option<f64>,
    /// Progress bar on stderr: auto (when stderr is a terminal), always or never.
    #[arg(long, default_value = "auto")]
    progress: String,
    /// Stream the inputs (two passes, bounded memory) above this many rows; covariates (with
    /// fixed or auto scales), --s-curve and every estimator work there too, the lattice GP
    /// and the bounded model (with covariate bins) on all the rows.
    #[arg(long, default_value_t = crate::offline::calibrate_options::STREAM_ABOVE_ROWS)]
    stream_above: usize,
    /// Kernel width in px (0.1 to 10000), or `auto`: leave-one-out over 23 values from 200 px
    /// down to 3.6 px.
    #[arg(long, default_value = "auto")]
    sigma: String,
    /// auto (every candidate ranked by leave-one-out error, the best used), exact (eq 20-21,
    /// the reference), local-linear, gp (Gaussian process), gp-trend (the GP with a Legendre
    /// trend), online (the daemon's model) or lattice-gp (a Gaussian process on the daemon's
    /// 8 px lattice, any n; position only). Above --stream-above, auto also ranks online and
    /// lattice-gp, fitted on all the rows, on the same held-out rows.
    #[arg(long, default_value = "auto")]
    estimator: String,
    /// gp/auto: most samples the GP hyperparameter search uses (a random subsample above).
    #[arg(long, default_value_t = GpOptions::default().fit_subsample)]
    gp_hyperfit_samples: usize,
    /// gp/auto: most samples of the exact GP solve (a random subsample above; memory
    /// 8 n^2 bytes per axis).
    #[arg(long, default_value_t = GpOptions::default().max_exact)]
    gp_max_exact: usize,
    /// Write the learned error profile as a distortion grid CSV (x_px,y_px,dx_px,dy_px).
    #[arg(long)]
    export_grid: Option<PathBuf>,
    /// Largest spacing of the exported grid, px.
    #[arg(long, default_value_t = 8.0)]
    grid_step: f64,
    /// Points to correct: a CSV with a header row and columns x_meas_px,y_meas_px (measured
    /// centroids, px, on the detector), plus b_v,ccd_temp_c,optics_temp_c when the samples
    /// carry them; other columns are copied through (protocols/csv-formats.md).
    #[arg(long, requires = "predictions")]
    query: Option<PathBuf>,
    /// Where to write the query rows with dx_px,dy_px,x_corr_px,y_corr_px added.
    #[arg(long, requires = "query")]
    predictions: Option<PathBuf>,
    /// Covariate scale: px per magnitude of B-V (eq 16), or `auto` (leave-one-out).
    #[arg(long, default_value_t = InputScale::DEFAULT.b_v_px_per_mag.to_string())]
    b_v_scale: String,
    /// Covariate scale: px per degree C of CCD temperature, or `auto`.
    #[arg(long, default_value_t = InputScale::DEFAULT.ccd_px_per_c.to_string())]
    ccd_scale: String,
    /// Covariate scale: px per degree C of optics temperature, or `auto`.
    #[arg(long, default_value_t = InputScale::DEFAULT.optics_px_per_c.to_string())]
    optics_scale: String,
    /// `auto`: every covariate scale chosen by leave-one-out, starting from the values given;
    /// `fixed`: as given (a per-scale `auto` still applies).
    #[arg(long, default_value = "fixed")]
    covariate_scales: String,
    /// Also fit the pixel-phase (S-curve) error, a Fourier series of H harmonics (default 3,
    /// at most 8) in each axis' sub-pixel phase, jointly with the smooth map by backfitting;
    /// its coefficients go beside the grid as GRID.s-curve.csv (protocols/csv-formats.md) and
    /// the predictions include it.
    #[arg(long, value_name = "H", num_args = 0..=1)]
    s_curve: Option<Option<usize>>,
    #[command(flatten)]
    detector: DetectorArgs,
}

/// `stu-hil calibrate`: check the arguments, run the calibration, report what it did.
pub fn run_calibrate(args: CalibrateArgs) -> Result<(), String> {
    let options = calibrate_options(args)?;
    let report = calibrate::run(&options, |w| eprintln!("stu-hil: warning: {w}"))
        .map_err(|e| e.to_string())?;
    print_fit(&options, &report);
    print_written(&options, &report);
    Ok(())
}

/// `--sigma`: `auto` (the leave-one-out search) or a number of px in range.
fn sigma_choice(text: &str) -> Result<SigmaChoice, String> {
    if text == "auto" {
        return Ok(SigmaChoice::Auto {
            min_px: CALIBRATE_SIGMA_AUTO_PX.0,
            max_px: CALIBRATE_SIGMA_AUTO_PX.1,
        });
    }
    let value: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("--sigma `{text}` is neither a number of pixels nor `auto`"))?;
    Ok(SigmaChoice::Fixed(
        crate::config::model::check_sigma_px(value).map_err(|m| format!("--sigma: {m}"))?,
    ))
}

/// No output may overwrite an input, and the grid and the predictions are different files.
fn check_paths(args: &CalibrateArgs) -> Result<(), String> {
    let mut inputs: Vec<(&str, &std::path::Path)> = args
        .samples
        .iter()
        .map(|p| ("--samples", p.as_path()))
        .collect();
    if let Some(q) = &args.query {
        inputs.push(("--query", q.as_path()));
    }
    check_outputs_are_not_inputs(
        &inputs,
        &[
            ("--export-grid", args.export_grid.as_deref()),
            ("--predictions", args.predictions.as_deref()),
            ("--save-model", args.save_model.as_deref()),
        ],
    )
}

/// The covariate scales of `--b-v-scale`, `--ccd-scale`, `--optics-scale` and which are
/// searched (`auto`, or all with `--covariate-scales auto`).
fn covariate_scales(args: &CalibrateArgs) -> Result<(InputScale, AutoScales), String> {
    use crate::estimators::covariate_scales::{parse_scale, resolve};
    let parsed = [&args.b_v_scale, &args.ccd_scale, &args.optics_scale].map(|t| parse_scale(t));
    let mut values = [None; 3];
    for ((slot, p), flag) in values.iter_mut().zip(parsed).zip(["b-v", "ccd", "optics"]) {
        *slot = p.map_err(|m| format!("--{flag}-scale {m}"))?;
    }
    let (scale, mut scale_auto) = resolve(values, InputScale::DEFAULT);
    match args.covariate_scales.as_str() {
        "auto" => scale_auto = [true; 3],
        "fixed" => {}
        other => {
            return Err(format!(
                "--covariate-scales `{other}`: expected auto or fixed"
            ))
        }
    }
    Ok((scale, scale_auto))
}

/// Check every argument and gather them into the calibration's options.
fn calibrate_options(args: CalibrateArgs) -> Result<CalibrateOptions, String> {
    let sigma = sigma_choice(&args.sigma)?;
    check_paths(&args)?;
    let progress = crate::offline::calibrate_options::ProgressMode::parse(&args.progress)
        .ok_or_else(|| {
            format!(
                "--progress `{}`: expected auto, always or never",
                args.progress
            )
        })?;
    if let (Some(grid), Some(predictions)) = (&args.export_grid, &args.predictions) {
        if resolved(grid).is_some() && resolved(grid) == resolved(predictions) {
            return Err(format!(
                "--export-grid and --predictions are the same file {}",
                grid.display()
            ));
        }
    }
    let estimator = EstimatorKind::parse(&args.estimator).ok_or_else(|| {
        format!(
            "--estimator `{}`: expected auto, exact, local-linear, gp, gp-trend, online or lattice-gp",
            args.estimator
        )
    })?;
    if !(args.grid_step.is_finite() && args.grid_step >= 0.5) {
        return Err(format!(
            "--grid-step {} px must be at least 0.5",
            args.grid_step
        ));
    }
    let (scale, scale_auto) = covariate_scales(&args)?;
    let mut samples = args.samples.into_iter();
    let options = CalibrateOptions {
        samples: samples.next().ok_or("--samples: give at least one file")?,
        sigma,
        estimator,
        detector: args.detector.detector()?,
        scale,
        scale_auto,
        export_grid: args.export_grid,
        grid_step_px: args.grid_step,
        query: args.query,
        predictions: args.predictions,
        gp: GpOptions {
            fit_subsample: args.gp_hyperfit_samples,
            max_exact: args.gp_max_exact,
            ..GpOptions::default()
        },
        s_curve_harmonics: args
            .s_curve
            .map(|h| {
                crate::estimators::phase::check_harmonics(
                    h.unwrap_or(crate::estimators::phase::DEFAULT_HARMONICS),
                )
            })
            .transpose()
            .map_err(|e| format!("--s-curve: {e}"))?,
        large: crate::offline::calibrate_options::ScaleOptions {
            extra_samples: samples.collect(),
            save_model: args.save_model,
            lattice_step_px: args.lattice_step,
            progress,
            stream_above: args.stream_above,
        },
    };
    if !options.scale.is_valid() {
        return Err("covariate scales must be finite and non-negative".into());
    }
    Ok(options)
}

/// The fit's summary lines: rows, outliers, covariates, sigma and estimator, the covariate
/// scales, the S-curve and the streaming passes.
fn print_fit(options: &CalibrateOptions, report: &CalibrateReport) {
    let sigma = if report.sigma_px > 0.0 {
        format!(
            ", GRNN sigma = {:.2} px ({:.5} at unit focal length){}",
            report.sigma_px,
            report.sigma_px / options.detector.focal_px(),
            match &report.cv {
                Some(cv) => format!(
                    ", chosen by leave-one-out over {} values, LOO RMS {:.4} px",
                    cv.curve.len(),
                    cv.best.loo_rms_px
                ),
                None => String::new(),
            }
        )
    } else {
        String::new()
    };
    eprintln!(
        "calibrate: n = {}, outlier rows dropped: {} (coarse fit) + {} (leave-one-out), {} fitted, covariates: {}{}{sigma}",
        report.samples + report.rows_dropped.0 + report.rows_dropped.1,
        report.rows_dropped.0,
        report.rows_dropped.1,
        report.samples,
        if report.covariates_used.is_empty() {
            "none".to_string()
        } else {
            report.covariates_used.join(",")
        },
        match &report.selection {
            Some(s) => format!(", estimator {}", s.chosen().name),
            None => String::new(),
        },
    );
    if let Some(c) = &report.covariate_scales {
        eprintln!(
            "calibrate: {}",
            crate::estimators::covariate_scales::describe(c)
        );
    }
    if let Some(fit) = &report.s_curve {
        eprintln!("{}", crate::estimators::phase::describe_backfit(fit));
    }
    if let Some(s) = &report.stream {
        eprintln!(
            "calibrate: streamed {} rows in two passes; gate dropped {} (reservoir of {}: {} dropped); bounded model lattice {:.3} px{}, leave-one-out over {} rows{}",
            s.rows,
            s.dropped,
            s.reservoir,
            s.reservoir_dropped,
            s.lattice_step_px,
            if s.covariate_nodes.iter().any(|n| *n > 1) {
                format!(
                    " x covariate nodes b_v {} ccd {} optics {}",
                    s.covariate_nodes[0], s.covariate_nodes[1], s.covariate_nodes[2]
                )
            } else {
                String::new()
            },
            s.loo_rows,
            if report.s_curve.is_some() {
                "; s-curve: backfitted on the reservoir, then learned from every kept row"
            } else {
                ""
            }
        );
    }
}

/// The lines naming what it wrote: the model, the estimator table, the grid, the
/// predictions.
fn print_written(options: &CalibrateOptions, report: &CalibrateReport) {
    if let Some(path) = &options.large.save_model {
        eprintln!("calibrate: wrote the bounded model to {}", path.display());
    }
    if let Some(selection) = &report.selection {
        for (k, c) in selection.candidates.iter().enumerate() {
            eprintln!(
                "calibrate: estimator {:<12} leave-one-out RMS {:.5} px ({}){}",
                c.name,
                c.loo_rms_px,
                c.parameters,
                if k == selection.chosen {
                    "  <- chosen"
                } else {
                    ""
                }
            );
        }
        if let Some(path) = &report.selection_file {
            eprintln!(
                "calibrate: wrote the estimator selection to {}",
                path.display()
            );
        }
    }
    if let (Some(nodes), Some(path)) = (report.grid_nodes, &options.export_grid) {
        let c = report.grid_covariates;
        let at = if report.covariates_used.is_empty() {
            String::new()
        } else {
            format!(
                " (at the median covariates: b_v {:.3}, ccd {:.2} C, optics {:.2} C)",
                c.b_v, c.ccd_temp_c, c.optics_temp_c
            )
        };
        eprintln!(
            "calibrate: wrote {nodes} grid nodes to {}{at}",
            path.display()
        );
    }
    if let (Some(rows), Some(path)) = (report.predictions_written, &options.predictions) {
        eprintln!(
            "calibrate: wrote {rows} corrected rows to {}",
            path.display()
        );
    }
}
