//! Offline calibration (`stu-hil calibrate`): fit a GRNN to a samples CSV, export the learned
//! error profile as a distortion grid, and correct query points.
//!
//! Samples: `x_meas_px,y_meas_px,x_ref_px,y_ref_px` with optional `b_v,ccd_temp_c,optics_temp_c`
//! (`protocols/csv-formats.md`); `Y = meas - ref` (eq 25-26). Exported `dx,dy` is `E[Y | X]` at
//! the listed measured position: what the tracker adds there, what the correction subtracts
//! (eq 27-28). Nothing is written unless the whole run succeeds, and every file is replaced
//! atomically.
//!
//! Gross outliers (a misidentified star, a bad reference) are removed before the fit, robustly
//! and on residuals, never on raw offsets (that would remove real large distortion at the
//! edges): first against a coarse leave-one-out fit (eq 20-21 at
//! [`COARSE_SIGMA_PX`](crate::offline::calibrate_options::COARSE_SIGMA_PX) without the sample
//! itself), worst first in rounds, then once more on the leave-one-out residuals at the sigma
//! chosen; a residual beyond [`OUTLIER_MADS`](crate::offline::calibrate_options::OUTLIER_MADS)
//! robust sigmas (1.4826 times the median absolute deviation, per axis) is dropped. The report says
//! how many rows went.

use crate::estimators::covariate_scales::ChosenScales;
use crate::estimators::gp::GaussianProcess;
use crate::estimators::grnn::exact::ExactGrnn;
use crate::estimators::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
use crate::estimators::grnn::sigma::{cross_validate, CvResult};
use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::InputScale;
use crate::estimators::interface::Sample;
use crate::estimators::lattice_gp::LatticeGp;
use crate::estimators::local_linear::LocalLinearGrnn;
use crate::estimators::select::{self, gp_parameters, Candidate, Selection};
use crate::measurement::distortion::DistortionGrid;
use crate::offline::calibrate_options::{
    CalibrateError, CalibrateOptions, CalibrateReport, EstimatorKind, SigmaChoice,
};
use crate::offline::calibrate_scale;
use crate::offline::samples::{
    gate_coarse, gate_once, median_covariates, read_query, Query, SamplesFile, COVARIATE_COLUMNS,
};
use std::path::PathBuf;

/// Run a calibration: fit, then write the requested outputs.
pub fn run(
    options: &CalibrateOptions,
    mut warn: impl FnMut(&str),
) -> Result<CalibrateReport, CalibrateError> {
    let options = &crate::offline::calibrate_options::keep_gp_variance(options);
    if options.query.is_some() != options.predictions.is_some() {
        return Err(CalibrateError::QueryWithoutPredictions);
    }
    let files = calibrate_scale::sample_inputs(options)?;
    if calibrate_scale::streams(options, &files) {
        return calibrate_scale::run_streaming(options, &files, warn);
    }
    let inputs = read_inputs(options, &files, &mut warn)?;
    if let SigmaChoice::Fixed(s) = options.sigma {
        if !(s.is_finite() && s > 0.0) {
            return Err(CalibrateError::Sigma(s));
        }
    }
    let scale = inputs.scale;
    let gated = gate_and_choose_sigma(options, inputs.samples, scale)?;
    // `--s-curve`: the phase term by backfitting at this sigma; the smooth fit below then sees
    // the samples with it taken out.
    let (s_curve, samples) = match options.s_curve_harmonics {
        Some(h) => {
            let (fit, adjusted) = crate::estimators::phase::backfit_samples(
                &gated.samples,
                scale,
                gated.sigma_px,
                h,
                &options.detector,
            )
            .map_err(|e| CalibrateError::SCurve(e.to_string()))?;
            (Some(fit), adjusted)
        }
        None => (None, gated.samples),
    };
    let fit = fit_estimator(
        options,
        &samples,
        scale,
        (gated.sigma_px, gated.cv),
        !inputs.covariates_used.is_empty(),
        &mut warn,
    )?;
    let estimator = fit.estimator;
    let model_file = calibrate_scale::small_model_bytes(options, &samples, fit.sigma_px)?;
    // Build every output in memory first: nothing is written unless all of it succeeds.
    // A grid is a 2-D map: with covariates it is drawn at their medians over the samples.
    let grid_covariates = median_covariates(&samples, &inputs.present);
    let grid = options.export_grid.as_ref().map(|path| {
        let grid = DistortionGrid::sample(&options.detector, options.grid_step_px, |x, y| {
            estimator
                .estimate(x, y, &grid_covariates)
                .unwrap_or([0.0, 0.0])
        });
        let attach = crate::estimators::uncertainty::attach;
        (
            path,
            attach(grid, estimator.as_ref(), &samples, scale, &grid_covariates),
        )
    });
    let predictions = match (&inputs.query, &options.predictions) {
        (Some(query), Some(out)) => Some((
            out,
            calibrate_scale::query_predictions(query, estimator.as_ref(), s_curve.as_ref()),
        )),
        _ => None,
    };
    let mut report = CalibrateReport {
        samples: samples.len(),
        rows_dropped: gated.rows_dropped,
        sigma_px: fit.sigma_px,
        cv: fit.cv,
        covariates_used: inputs.covariates_used,
        covariate_scales: inputs.covariate_scales,
        ignored_columns: inputs.ignored_columns,
        grid_nodes: None,
        grid_covariates,
        predictions_written: None,
        selection: fit.selection,
        selection_file: None,
        s_curve,
        stream: None,
    };
    calibrate_scale::write_outputs(options, &mut report, grid, predictions, model_file)?;
    Ok(report)
}

/// The inputs of an in-memory calibration, all read and checked before the fit.
struct Inputs {
    samples: Vec<Sample>,
    /// Which of the covariate columns the samples carry.
    present: [bool; 3],
    ignored_columns: Vec<String>,
    /// The covariate scales: only covariates the samples carry take part.
    scale: InputScale,
    /// The `auto` covariate scales chosen, if any.
    covariate_scales: Option<ChosenScales>,
    query: Option<Query>,
    covariates_used: Vec<&'static str>,
}

/// Read every sample and the query file, and choose the covariate scales. Every input is
/// checked before the fit: a bad query file fails in seconds, not after it.
fn read_inputs(
    options: &CalibrateOptions,
    files: &[PathBuf],
    warn: &mut impl FnMut(&str),
) -> Result<Inputs, CalibrateError> {
    let SamplesFile {
        samples,
        covariates_present: present,
        ignored_columns,
    } = calibrate_scale::read_all(files, &options.detector)?;
    if !ignored_columns.is_empty() {
        warn(&format!(
            "{}: ignoring columns {}",
            options.samples.display(),
            ignored_columns.join(",")
        ));
    }
    // Covariates take part only where the samples carry them.
    let full = options.scale.as_array();
    let scale = InputScale {
        b_v_px_per_mag: if present[0] { full[0] } else { 0.0 },
        ccd_px_per_c: if present[1] { full[1] } else { 0.0 },
        optics_px_per_c: if present[2] { full[2] } else { 0.0 },
    };
    let choose_scales = crate::offline::samples::choose_for_calibrate;
    let covariate_scales = choose_scales(&samples, scale, options.scale_auto, options.sigma);
    let scale = covariate_scales.map_or(scale, |c| c.scale);
    let query = match &options.query {
        Some(path) => Some(read_query(path, &options.detector, &present)?),
        None => None,
    };
    let covariates_used: Vec<&'static str> = COVARIATE_COLUMNS
        .iter()
        .zip(present)
        .filter(|(_, p)| *p)
        .map(|(c, _)| *c)
        .collect();
    Ok(Inputs {
        samples,
        present,
        ignored_columns,
        scale,
        covariate_scales,
        query,
        covariates_used,
    })
}

/// The samples the outlier gate keeps, with the sigma (and its search) chosen on them.
struct Gated {
    samples: Vec<Sample>,
    /// Rows dropped by the coarse rounds and by the cut at the chosen sigma.
    rows_dropped: (usize, usize),
    sigma_px: f64,
    cv: Option<CvResult>,
}

/// The outlier gate (module docs): coarse rounds, sigma chosen, one cut at that sigma, and
/// sigma chosen again only when the cut changed the samples.
fn gate_and_choose_sigma(
    options: &CalibrateOptions,
    samples: Vec<Sample>,
    scale: InputScale,
) -> Result<Gated, CalibrateError> {
    let choose = |samples: &[Sample]| -> Result<(f64, Option<CvResult>), CalibrateError> {
        match options.sigma {
            SigmaChoice::Fixed(s) => Ok((s, None)),
            SigmaChoice::Auto { min_px, max_px } => {
                let exact = ExactGrnn::from_samples(samples, scale, 1.0);
                let cv = cross_validate(&exact, min_px, max_px)
                    .ok_or(CalibrateError::TooFewSamples(samples.len()))?;
                Ok((cv.best.sigma_px, Some(cv)))
            }
        }
    };
    let total = samples.len();
    let samples = gate_coarse(samples, scale);
    let after_coarse = samples.len();
    let (first_sigma_px, first_cv) = choose(&samples)?;
    let samples = gate_once(samples, scale, first_sigma_px);
    let rows_dropped = (total - after_coarse, after_coarse - samples.len());
    // (`auto` in `fit_estimator` replaces both by what its own candidates chose.)
    let (sigma_px, cv) = if rows_dropped.1 > 0 {
        choose(&samples)?
    } else {
        (first_sigma_px, first_cv)
    };
    Ok(Gated {
        samples,
        rows_dropped,
        sigma_px,
        cv,
    })
}

/// The estimator fitted, with the candidates' table where there is one, and the sigma and its
/// search as reported.
struct Fit {
    estimator: Box<dyn ErrorEstimator>,
    selection: Option<Selection>,
    sigma_px: f64,
    cv: Option<CvResult>,
}

/// Fit the estimator `--estimator` names at the chosen sigma (`auto`: every candidate, the
/// best kept, its GRNN sigma reported). `with_covariates`: the samples carry covariate columns,
/// which the position-only estimators warn they do not use.
fn fit_estimator(
    options: &CalibrateOptions,
    samples: &[Sample],
    scale: InputScale,
    (mut sigma_px, mut cv): (f64, Option<CvResult>),
    with_covariates: bool,
    warn: &mut impl FnMut(&str),
) -> Result<Fit, CalibrateError> {
    let mut exact = ExactGrnn::from_samples(samples, scale, 1.0);
    exact.set_sigma_px(sigma_px);
    let mut selection = None;
    let estimator: Box<dyn ErrorEstimator> = match options.estimator {
        EstimatorKind::Exact => Box::new(exact),
        EstimatorKind::LocalLinear => Box::new(LocalLinearGrnn::new(exact)),
        EstimatorKind::Gp | EstimatorKind::GpTrend => {
            let (name, gp_options) = match options.estimator {
                EstimatorKind::GpTrend => ("gp-trend", options.gp.with_trend()),
                _ => ("gp", options.gp.clone()),
            };
            let gp = GaussianProcess::fit(samples, scale, &gp_options)?;
            selection = Some(Selection {
                candidates: vec![Candidate {
                    name,
                    loo_rms_px: gp.loo_rms_px(),
                    parameters: gp_parameters(&gp),
                }],
                chosen: 0,
            });
            Box::new(gp)
        }
        EstimatorKind::Auto => {
            let (min_px, max_px) = match options.sigma {
                SigmaChoice::Fixed(s) => (s, s),
                SigmaChoice::Auto { min_px, max_px } => (min_px, max_px),
            };
            let outcome = select::select(&exact, samples, min_px, max_px, &options.gp)?
                .ok_or(CalibrateError::TooFewSamples(samples.len()))?;
            sigma_px = outcome.grnn_cv.best.sigma_px;
            if matches!(options.sigma, SigmaChoice::Auto { .. }) {
                cv = Some(outcome.grnn_cv);
            }
            selection = Some(outcome.selection);
            outcome.fitted
        }
        EstimatorKind::LatticeGp => {
            if with_covariates {
                warn("--estimator lattice-gp models position only; the covariate columns are not used");
            }
            let step = options.grid_step_px.min(8.0);
            Box::new(LatticeGp::from_samples(samples, &options.detector, step)?)
        }
        EstimatorKind::Online => {
            if with_covariates {
                warn("--estimator online builds the bounded model on position only here (its covariate axes are daemon settings); the covariate columns are not used");
            }
            let mut config = OnlineGrnnConfig::new(options.detector);
            config.max_grid_step_px = options.grid_step_px.min(8.0);
            let mut model = OnlineGrnn::new(config, sigma_px)?;
            for s in samples {
                model.learn(s);
            }
            model.refresh();
            Box::new(model)
        }
    };
    Ok(Fit {
        estimator,
        selection,
        sigma_px,
        cv,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::gp::GpOptions;
    use crate::measurement::covariates::Covariates;
    use crate::measurement::detector::Detector;
    use crate::measurement::distortion::{DistortionField, Shape, ShapeField};
    use crate::offline::calibrate_options::ScaleOptions;
    use crate::support::rng::SimRng;
    use std::path::Path;

    /// A samples CSV of `n` stars at random positions measured through the radial pattern
    /// (1 px at the edge: large real offsets a raw-offset cut would remove), 0.02 px noise.
    fn samples_csv(rng: &mut SimRng, n: usize) -> String {
        let d = Detector::default();
        let field = ShapeField::new(Shape::Radial, &d, 1.0);
        let mut text = String::from("x_meas_px,y_meas_px,x_ref_px,y_ref_px\n");
        for _ in 0..n {
            let (x, y) = (rng.uniform_in(-255.0, 255.0), rng.uniform_in(-255.0, 255.0));
            let f = field.offset_px(x, y, &Covariates::default());
            let (xm, ym) = (
                x + f[0] + 0.02 * rng.normal(),
                y + f[1] + 0.02 * rng.normal(),
            );
            text.push_str(&format!("{xm:.6},{ym:.6},{x:.6},{y:.6}\n"));
        }
        text
    }

    /// Gross outliers: `n` rows at random positions whose reference is off by 5-50 px, random
    /// sign, on each axis.
    fn outlier_rows(rng: &mut SimRng, n: usize) -> String {
        let mut text = String::new();
        for _ in 0..n {
            let (x, y) = (rng.uniform_in(-250.0, 250.0), rng.uniform_in(-250.0, 250.0));
            let mut off = || {
                let sign = if rng.chance(0.5) { 1.0 } else { -1.0 };
                sign * rng.uniform_in(5.0, 50.0)
            };
            let (dx, dy) = (off(), off());
            text.push_str(&format!("{x:.6},{y:.6},{:.6},{:.6}\n", x - dx, y - dy));
        }
        text
    }

    fn fit(dir: &Path, name: &str, text: &str) -> (CalibrateReport, Vec<[f64; 2]>) {
        let samples = dir.join(format!("{name}.csv"));
        let grid = dir.join(format!("{name}-grid.csv"));
        std::fs::write(&samples, text).unwrap();
        let options = CalibrateOptions {
            samples,
            sigma: SigmaChoice::Auto {
                min_px: 4.0,
                max_px: 200.0,
            },
            estimator: EstimatorKind::Exact,
            detector: Detector::default(),
            scale: InputScale::DEFAULT,
            scale_auto: [false; 3],
            export_grid: Some(grid.clone()),
            grid_step_px: 16.0,
            query: None,
            predictions: None,
            gp: GpOptions::default(),
            s_curve_harmonics: None,
            large: ScaleOptions::default(),
        };
        let report = run(&options, |_| {}).unwrap();
        let nodes = DistortionGrid::read_csv(&grid)
            .unwrap()
            .nodes()
            .map(|(_, _, d)| d)
            .collect();
        (report, nodes)
    }

    #[test]
    fn one_percent_gross_outliers_leave_the_fitted_grid_unchanged() {
        let dir = std::env::temp_dir().join(format!("stu-hil-gate-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut rng = SimRng::new(81);
        let clean = samples_csv(&mut rng, 4_500);
        let dirty = format!("{clean}{}", outlier_rows(&mut rng, 45));
        let (clean_report, clean_grid) = fit(&dir, "clean", &clean);
        let (dirty_report, dirty_grid) = fit(&dir, "dirty", &dirty);
        let dropped = |r: &CalibrateReport| r.rows_dropped.0 + r.rows_dropped.1;
        // The gate leaves real (1 px) distortion alone and takes the gross outliers out.
        assert!(
            dropped(&clean_report) <= 9,
            "{:?}",
            clean_report.rows_dropped
        );
        assert!(
            dropped(&dirty_report) >= 45,
            "{:?}",
            dirty_report.rows_dropped
        );
        assert_eq!(clean_grid.len(), dirty_grid.len());
        let rms = (clean_grid
            .iter()
            .zip(&dirty_grid)
            .map(|(a, b)| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2))
            .sum::<f64>()
            / clean_grid.len() as f64)
            .sqrt();
        eprintln!(
            "sigma {:.2} -> {:.2} px, dropped {:?} / {:?}, grid change RMS {rms:.5} px",
            clean_report.sigma_px,
            dirty_report.sigma_px,
            clean_report.rows_dropped,
            dirty_report.rows_dropped
        );
        assert!(rms < 0.005, "grid moved by {rms} px RMS");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
