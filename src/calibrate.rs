//! Offline calibration (`stu-hil calibrate`): fit a GRNN to a samples CSV, export the learned
//! error profile as a distortion grid, and correct query points.
//!
//! Samples: `x_meas_px,y_meas_px,x_ref_px,y_ref_px` with optional `b_v,ccd_temp_c,optics_temp_c`
//! (`protocols/csv-formats.md`); `Y = meas - ref` (eq 25-26). Exported `dx,dy` is `E[Y | X]` at
//! the listed measured position: what the tracker adds there, what the correction subtracts
//! (eq 27-28). Nothing is written unless the whole run succeeds, and every file is replaced
//! atomically.

use crate::atomic_file::write_atomic;
use crate::csvio::{CsvError, CsvTable};
use crate::detector::Detector;
use crate::distortion::{Covariates, DistortionGrid};
use crate::estimator_select::{self, gp_parameters, Candidate, Selection};
use crate::grnn::exact::ExactGrnn;
use crate::grnn::gp::{GaussianProcess, GpError, GpOptions};
use crate::grnn::local_linear::LocalLinearGrnn;
use crate::grnn::online::{OnlineConfigError, OnlineGrnn, OnlineGrnnConfig};
use crate::grnn::sigma::{cross_validate, CvResult};
use crate::grnn::{ErrorEstimator, InputScale, Sample};
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Which estimator `calibrate` fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimatorKind {
    /// The exact GRNN of eq 20-21 (the default reference).
    Exact,
    /// The bounded online model of the daemon.
    Online,
    /// The local-linear variant (beyond the paper; less edge bias).
    LocalLinear,
    /// The exact Gaussian process (beyond the paper), hyperparameters by marginal likelihood.
    Gp,
    /// Every candidate ranked by leave-one-out error, the best used (`estimator_select`).
    Auto,
}

impl EstimatorKind {
    /// Parse `exact`, `online`, `local-linear`, `gp` or `auto`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "exact" => Some(Self::Exact),
            "online" => Some(Self::Online),
            "local-linear" => Some(Self::LocalLinear),
            "gp" => Some(Self::Gp),
            "auto" => Some(Self::Auto),
            _ => None,
        }
    }
}

/// How sigma is set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SigmaChoice {
    Fixed(f64),
    /// Leave-one-out over the grid spanning `min..max` px.
    Auto {
        min_px: f64,
        max_px: f64,
    },
}

/// Everything `calibrate` needs.
#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    pub samples: PathBuf,
    pub sigma: SigmaChoice,
    pub estimator: EstimatorKind,
    pub detector: Detector,
    pub scale: InputScale,
    pub export_grid: Option<PathBuf>,
    pub grid_step_px: f64,
    pub query: Option<PathBuf>,
    pub predictions: Option<PathBuf>,
    /// How `gp` (and the GP candidate of `auto`) is fitted.
    pub gp: GpOptions,
}

/// What a calibration run did.
#[derive(Debug, Clone)]
pub struct CalibrateReport {
    pub samples: usize,
    pub sigma_px: f64,
    pub cv: Option<CvResult>,
    pub covariates_used: Vec<&'static str>,
    pub ignored_columns: Vec<String>,
    pub grid_nodes: Option<usize>,
    /// Covariates the exported grid was evaluated at (medians of the samples').
    pub grid_covariates: Covariates,
    pub predictions_written: Option<usize>,
    /// The candidates and their leave-one-out errors (`auto`; `gp` alone for `gp`).
    pub selection: Option<Selection>,
    /// Where the selection was written (beside the grid, [`selection_path`]).
    pub selection_file: Option<PathBuf>,
}

/// A calibration that could not be done.
#[derive(Debug, Error)]
pub enum CalibrateError {
    #[error(transparent)]
    Csv(#[from] CsvError),
    #[error("{path}: cannot write: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("--query and --predictions go together")]
    QueryWithoutPredictions,
    #[error("sigma {0} px must be a positive finite number")]
    Sigma(f64),
    #[error("need at least 2 samples to choose sigma, have {0}")]
    TooFewSamples(usize),
    #[error("bounded model: {0}")]
    Online(#[from] OnlineConfigError),
    #[error("Gaussian process: {0}")]
    Gp(#[from] GpError),
}

const COVARIATE_COLUMNS: [&str; 3] = ["b_v", "ccd_temp_c", "optics_temp_c"];

/// Column indices of the covariates present in a table.
fn covariate_columns(table: &CsvTable) -> [Option<usize>; 3] {
    COVARIATE_COLUMNS.map(|c| table.column(c))
}

fn read_covariates(
    table: &CsvTable,
    row: usize,
    cols: &[Option<usize>; 3],
) -> Result<Covariates, CsvError> {
    let mut v = [0.0; 3];
    for (slot, col) in v.iter_mut().zip(cols) {
        if let Some(c) = col {
            *slot = table.number(row, *c)?;
        }
    }
    Ok(Covariates {
        b_v: v[0],
        ccd_temp_c: v[1],
        optics_temp_c: v[2],
    })
}

fn check_on_detector(
    table: &CsvTable,
    row: usize,
    detector: &Detector,
    x: f64,
    y: f64,
) -> Result<(), CsvError> {
    // Centroids are on the detector; allow 1 px of slack for distortion at the very edge.
    let limit = detector.half_extent_px() + 1.0;
    if x.abs() > limit || y.abs() > limit {
        return Err(table.invalid(
            row,
            format!(
                "measured position ({x}, {y}) px is off the {} px detector (|x|, |y| <= {})",
                detector.pixels,
                detector.half_extent_px()
            ),
        ));
    }
    Ok(())
}

/// A samples file as read.
#[derive(Debug, Clone)]
pub struct SamplesFile {
    pub samples: Vec<Sample>,
    /// Which of `b_v, ccd_temp_c, optics_temp_c` the file carries.
    pub covariates_present: [bool; 3],
    /// Columns the file has that calibration does not use.
    pub ignored_columns: Vec<String>,
}

/// Read a samples CSV (columns in `protocols/csv-formats.md`).
pub fn read_samples(path: &Path, detector: &Detector) -> Result<SamplesFile, CsvError> {
    let table = CsvTable::read(path)?;
    table.require_rows()?;
    let [xm, ym, xr, yr] =
        ["x_meas_px", "y_meas_px", "x_ref_px", "y_ref_px"].map(|c| table.require_column(c));
    let (xm, ym, xr, yr) = (xm?, ym?, xr?, yr?);
    let cov = covariate_columns(&table);
    let mut known: Vec<&str> = vec!["x_meas_px", "y_meas_px", "x_ref_px", "y_ref_px"];
    known.extend(COVARIATE_COLUMNS);
    let ignored = table.unknown_columns(&known);
    let mut samples = Vec::with_capacity(table.len());
    for row in 0..table.len() {
        let meas = (table.number(row, xm)?, table.number(row, ym)?);
        let reference = (table.number(row, xr)?, table.number(row, yr)?);
        check_on_detector(&table, row, detector, meas.0, meas.1)?;
        samples.push(Sample::from_positions(
            meas,
            reference,
            read_covariates(&table, row, &cov)?,
        ));
    }
    Ok(SamplesFile {
        samples,
        covariates_present: cov.map(|c| c.is_some()),
        ignored_columns: ignored,
    })
}

/// Run a calibration: fit, then write the requested outputs.
pub fn run(
    options: &CalibrateOptions,
    mut warn: impl FnMut(&str),
) -> Result<CalibrateReport, CalibrateError> {
    if options.query.is_some() != options.predictions.is_some() {
        return Err(CalibrateError::QueryWithoutPredictions);
    }
    let SamplesFile {
        samples,
        covariates_present: present,
        ignored_columns,
    } = read_samples(&options.samples, &options.detector)?;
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
    let covariates_used: Vec<&'static str> = COVARIATE_COLUMNS
        .iter()
        .zip(present)
        .filter(|(_, p)| *p)
        .map(|(c, _)| *c)
        .collect();
    let mut exact = ExactGrnn::from_samples(&samples, scale, 1.0);
    let (mut sigma_px, mut cv) = match options.sigma {
        SigmaChoice::Fixed(s) if s.is_finite() && s > 0.0 => (s, None),
        SigmaChoice::Fixed(s) => return Err(CalibrateError::Sigma(s)),
        // The GP has no sigma; `auto` searches the GRNN's and local-linear's own below.
        SigmaChoice::Auto { .. }
            if matches!(options.estimator, EstimatorKind::Gp | EstimatorKind::Auto) =>
        {
            (0.0, None)
        }
        SigmaChoice::Auto { min_px, max_px } => {
            let cv = cross_validate(&exact, min_px, max_px)
                .ok_or(CalibrateError::TooFewSamples(samples.len()))?;
            (cv.best.sigma_px, Some(cv))
        }
    };
    exact.set_sigma_px(sigma_px);
    let mut selection = None;
    let estimator: Box<dyn ErrorEstimator> = match options.estimator {
        EstimatorKind::Exact => Box::new(exact),
        EstimatorKind::LocalLinear => Box::new(LocalLinearGrnn::new(exact)),
        EstimatorKind::Gp => {
            let gp = GaussianProcess::fit(&samples, scale, &options.gp)?;
            selection = Some(Selection {
                candidates: vec![Candidate {
                    name: "gp",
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
            let outcome = estimator_select::select(&exact, &samples, min_px, max_px, &options.gp)?
                .ok_or(CalibrateError::TooFewSamples(samples.len()))?;
            sigma_px = outcome.grnn_cv.best.sigma_px;
            if matches!(options.sigma, SigmaChoice::Auto { .. }) {
                cv = Some(outcome.grnn_cv);
            }
            selection = Some(outcome.selection);
            outcome.fitted
        }
        EstimatorKind::Online => {
            if !covariates_used.is_empty() {
                warn("--estimator online builds the bounded model on position only here (its covariate axes are daemon settings); the covariate columns are not used");
            }
            let mut config = OnlineGrnnConfig::new(options.detector);
            config.max_grid_step_px = options.grid_step_px.min(8.0);
            let mut model = OnlineGrnn::new(config, sigma_px)?;
            for s in &samples {
                model.learn(s);
            }
            model.refresh();
            Box::new(model)
        }
    };
    // Build every output in memory first: nothing is written unless all of it succeeds.
    // A grid is a 2-D map: with covariates it is drawn at their medians over the samples.
    let grid_covariates = median_covariates(&samples, &present);
    let grid = options.export_grid.as_ref().map(|path| {
        let grid = DistortionGrid::sample(&options.detector, options.grid_step_px, |x, y| {
            estimator
                .estimate(x, y, &grid_covariates)
                .unwrap_or([0.0, 0.0])
        });
        (path, grid)
    });
    let predictions = match (&options.query, &options.predictions) {
        (Some(query), Some(out)) => Some((
            out,
            predict_query(query, estimator.as_ref(), &options.detector, &present)?,
        )),
        _ => None,
    };
    let write = |path: &Path, text: &str| {
        write_atomic(path, text.as_bytes()).map_err(|source| CalibrateError::Write {
            path: path.to_path_buf(),
            source,
        })
    };
    let mut report = CalibrateReport {
        samples: samples.len(),
        sigma_px,
        cv,
        covariates_used,
        ignored_columns,
        grid_nodes: None,
        grid_covariates,
        predictions_written: None,
        selection,
        selection_file: None,
    };
    if let Some((path, grid)) = grid {
        write(path, &grid.to_csv())?;
        if let Some(selection) = &report.selection {
            let side = selection_path(path);
            write(&side, &selection.to_csv())?;
            report.selection_file = Some(side);
        }
        let (nx, ny) = grid.dimensions();
        report.grid_nodes = Some(nx * ny);
    }
    if let Some((path, (text, rows))) = predictions {
        write(path, &text)?;
        report.predictions_written = Some(rows);
    }
    Ok(report)
}

/// Where the estimator selection of a grid is written: `GRID.estimator.csv` beside `GRID.csv`
/// (`protocols/csv-formats.md` §7).
pub fn selection_path(grid: &Path) -> PathBuf {
    grid.with_extension("estimator.csv")
}

/// Per-covariate medians over the samples for the covariates present (0 for absent ones).
fn median_covariates(samples: &[Sample], present: &[bool; 3]) -> Covariates {
    let median = |k: usize| -> f64 {
        if !present[k] || samples.is_empty() {
            return 0.0;
        }
        let mut v: Vec<f64> = samples.iter().map(|s| s.covariates.as_array()[k]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    Covariates {
        b_v: median(0),
        ccd_temp_c: median(1),
        optics_temp_c: median(2),
    }
}

/// The query rows with `dx_px,dy_px,x_corr_px,y_corr_px` appended.
fn predict_query(
    path: &Path,
    estimator: &dyn ErrorEstimator,
    detector: &Detector,
    covariates_in_model: &[bool; 3],
) -> Result<(String, usize), CsvError> {
    let table = CsvTable::read(path)?;
    let (xm, ym) = (
        table.require_column("x_meas_px")?,
        table.require_column("y_meas_px")?,
    );
    let cov = covariate_columns(&table);
    for (k, needed) in covariates_in_model.iter().enumerate() {
        if *needed && cov[k].is_none() {
            table.require_column(COVARIATE_COLUMNS[k])?;
        }
    }
    let mut text = table.header().join(",");
    text.push_str(",dx_px,dy_px,x_corr_px,y_corr_px\n");
    for row in 0..table.len() {
        let (x, y) = (table.number(row, xm)?, table.number(row, ym)?);
        check_on_detector(&table, row, detector, x, y)?;
        let p = read_covariates(&table, row, &cov)?;
        let d = estimator.estimate(x, y, &p).unwrap_or([0.0, 0.0]);
        let fields: Vec<&str> = (0..table.header().len())
            .map(|c| table.text(row, c))
            .collect();
        text.push_str(&fields.join(","));
        text.push_str(&format!(
            ",{:.6},{:.6},{:.6},{:.6}\n",
            d[0],
            d[1],
            x - d[0],
            y - d[1]
        ));
    }
    Ok((text, table.len()))
}
