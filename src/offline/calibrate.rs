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
//! edges): first against a coarse leave-one-out fit (eq 20-21 at [`COARSE_SIGMA_PX`] without the
//! sample itself), worst first in rounds, then once more on the leave-one-out residuals at the
//! sigma chosen; a residual beyond [`OUTLIER_MADS`] robust sigmas (1.4826 times the median
//! absolute deviation, per axis) is dropped. The report says how many rows went.

use crate::estimators::gp::{GaussianProcess, GpError, GpOptions};
use crate::estimators::grnn::exact::ExactGrnn;
use crate::estimators::grnn::online::{OnlineConfigError, OnlineGrnn, OnlineGrnnConfig};
use crate::estimators::grnn::sigma::{cross_validate, CvResult};
use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::InputScale;
use crate::estimators::interface::Sample;
use crate::estimators::lattice_gp::{LatticeGp, LatticeGpError};
use crate::estimators::local_linear::LocalLinearGrnn;
use crate::estimators::select::{self, gp_parameters, Candidate, Selection};
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::DistortionGrid;
use crate::offline::calibrate_scale::{self, ScaleError, ScaleOptions, StreamSummary};
use crate::support::atomic_file::write_atomic;
use crate::support::csvio::{CsvError, CsvTable};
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
    /// The same GP with a Legendre trend as its mean function (universal kriging).
    GpTrend,
    /// Every candidate ranked by leave-one-out error, the best used ([`crate::estimators::select`]).
    Auto,
    /// The GP on the bounded model's lattice (`grnn::lattice_gp`), any n.
    LatticeGp,
}

impl EstimatorKind {
    /// Parse `exact`, `online`, `local-linear`, `gp`, `gp-trend`, `auto` or `lattice-gp`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "exact" => Some(Self::Exact),
            "online" => Some(Self::Online),
            "local-linear" => Some(Self::LocalLinear),
            "gp" => Some(Self::Gp),
            "gp-trend" => Some(Self::GpTrend),
            "auto" => Some(Self::Auto),
            "lattice-gp" => Some(Self::LatticeGp),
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
    /// Which covariate scales are chosen by leave-one-out (`crate::estimators::covariate_scales`).
    pub scale_auto: [bool; 3],
    pub export_grid: Option<PathBuf>,
    pub grid_step_px: f64,
    pub query: Option<PathBuf>,
    pub predictions: Option<PathBuf>,
    /// How `gp` (and the GP candidate of `auto`) is fitted.
    pub gp: GpOptions,
    /// `--s-curve`: fit the pixel-phase term with this many harmonics, jointly with the smooth
    /// map by backfitting ([`crate::estimators::phase`]).
    pub s_curve_harmonics: Option<usize>,
    /// More inputs, `--save-model`, streaming ([`calibrate_scale`]).
    pub large: ScaleOptions,
}

/// Kernel width of the coarse fit the first outlier pass measures residuals against, px: wide
/// enough that one gross outlier moves its neighbours' fit by far less than the cut.
pub const COARSE_SIGMA_PX: f64 = 40.0;
/// Residuals beyond this many robust sigmas (per axis) are outliers.
pub const OUTLIER_MADS: f64 = 6.0;
/// Most rounds of the coarse pass.
const MAX_GATE_ROUNDS: usize = 12;

/// What a calibration run did.
#[derive(Debug, Clone)]
pub struct CalibrateReport {
    /// Samples fitted (after the outlier gate).
    pub samples: usize,
    /// Rows the outlier gate dropped: (coarse pass, leave-one-out pass at the chosen sigma).
    pub rows_dropped: (usize, usize),
    pub sigma_px: f64,
    pub cv: Option<CvResult>,
    pub covariates_used: Vec<&'static str>,
    /// The covariate scales chosen by leave-one-out, when any was `auto`.
    pub covariate_scales: Option<crate::estimators::covariate_scales::ChosenScales>,
    pub ignored_columns: Vec<String>,
    pub grid_nodes: Option<usize>,
    /// Covariates the exported grid was evaluated at (medians of the samples').
    pub grid_covariates: Covariates,
    pub predictions_written: Option<usize>,
    /// The candidates and their leave-one-out errors (`auto`; `gp` alone for `gp`).
    pub selection: Option<Selection>,
    /// Where the selection was written (beside the grid, [`selection_path`]).
    pub selection_file: Option<PathBuf>,
    /// The S-curve backfit (`--s-curve`), written beside the grid as
    /// [`crate::estimators::phase::s_curve_path`].
    pub s_curve: Option<crate::estimators::phase::Backfit>,
    /// What the streaming path did (above the threshold of [`calibrate_scale`]).
    pub stream: Option<StreamSummary>,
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
    #[error("--s-curve: {0}")]
    SCurve(String),
    #[error("lattice GP: {0}")]
    LatticeGp(#[from] LatticeGpError),
    #[error(transparent)]
    Scale(#[from] ScaleError),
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

/// The message for a measured position off the detector.
pub(crate) fn off_detector_message(detector: &Detector, x: f64, y: f64) -> String {
    format!(
        "measured position ({x}, {y}) px is off the {} px detector (|x|, |y| <= {})",
        detector.pixels,
        detector.half_extent_px()
    )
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
        return Err(table.invalid(row, off_detector_message(detector, x, y)));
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
    let options = &crate::estimators::uncertainty::keep_gp_variance(options);
    if options.query.is_some() != options.predictions.is_some() {
        return Err(CalibrateError::QueryWithoutPredictions);
    }
    let files = calibrate_scale::sample_inputs(options)?;
    if calibrate_scale::streams(options, &files) {
        return calibrate_scale::run_streaming(options, &files, warn);
    }
    let SamplesFile {
        samples,
        covariates_present: present,
        ignored_columns,
    } = calibrate_scale::read_all(&files, &options.detector)?;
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
    let choose_scales = crate::estimators::covariate_scales::choose_for_calibrate;
    let covariate_scales = choose_scales(&samples, scale, options.scale_auto, options.sigma);
    let scale = covariate_scales.map_or(scale, |c| c.scale);
    // Every input is checked before the fit: a bad query file fails in seconds, not after it.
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
    if let SigmaChoice::Fixed(s) = options.sigma {
        if !(s.is_finite() && s > 0.0) {
            return Err(CalibrateError::Sigma(s));
        }
    }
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
    // Sigma is chosen again only when the second pass changed the samples.
    // (`auto` below replaces both by what its own candidates chose.)
    let (mut sigma_px, mut cv) = if rows_dropped.1 > 0 {
        choose(&samples)?
    } else {
        (first_sigma_px, first_cv)
    };
    // `--s-curve`: the phase term by backfitting at this sigma; the smooth fit below then sees
    // the samples with it taken out.
    let (s_curve, samples) = match options.s_curve_harmonics {
        Some(h) => {
            let (fit, adjusted) = crate::estimators::phase::backfit_samples(
                &samples,
                scale,
                sigma_px,
                h,
                &options.detector,
            )
            .map_err(|e| CalibrateError::SCurve(e.to_string()))?;
            (Some(fit), adjusted)
        }
        None => (None, samples),
    };
    let mut exact = ExactGrnn::from_samples(&samples, scale, 1.0);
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
            let gp = GaussianProcess::fit(&samples, scale, &gp_options)?;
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
            let outcome = select::select(&exact, &samples, min_px, max_px, &options.gp)?
                .ok_or(CalibrateError::TooFewSamples(samples.len()))?;
            sigma_px = outcome.grnn_cv.best.sigma_px;
            if matches!(options.sigma, SigmaChoice::Auto { .. }) {
                cv = Some(outcome.grnn_cv);
            }
            selection = Some(outcome.selection);
            outcome.fitted
        }
        EstimatorKind::LatticeGp => {
            if !covariates_used.is_empty() {
                warn("--estimator lattice-gp models position only; the covariate columns are not used");
            }
            let step = options.grid_step_px.min(8.0);
            Box::new(LatticeGp::from_samples(&samples, &options.detector, step)?)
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
    let model_file = calibrate_scale::small_model_bytes(options, &samples, sigma_px)?;
    // Build every output in memory first: nothing is written unless all of it succeeds.
    // A grid is a 2-D map: with covariates it is drawn at their medians over the samples.
    let grid_covariates = median_covariates(&samples, &present);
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
    let predictions = match (&query, &options.predictions) {
        (Some(query), Some(out)) => Some((
            out,
            match &s_curve {
                Some(fit) => predict_query(query, |x, y, p| {
                    crate::estimators::phase::estimate_with_smooth(
                        estimator.as_ref(),
                        &fit.model,
                        x,
                        y,
                        p,
                    )
                }),
                None => predict_query(query, |x, y, p| estimator.estimate(x, y, p)),
            },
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
        rows_dropped,
        sigma_px,
        cv,
        covariates_used,
        covariate_scales,
        ignored_columns,
        grid_nodes: None,
        grid_covariates,
        predictions_written: None,
        selection,
        selection_file: None,
        s_curve,
        stream: None,
    };
    if let Some((path, grid)) = grid {
        write(path, &grid.to_csv())?;
        if let Some(selection) = &report.selection {
            let side = selection_path(path);
            write(&side, &selection.to_csv())?;
            report.selection_file = Some(side);
        }
        if let Some(fit) = &report.s_curve {
            write(
                &crate::estimators::phase::s_curve_path(path),
                &fit.model.to_csv(),
            )?;
        }
        let (nx, ny) = grid.dimensions();
        report.grid_nodes = Some(nx * ny);
    }
    if let Some((path, (text, rows))) = predictions {
        write(path, &text)?;
        report.predictions_written = Some(rows);
    }
    calibrate_scale::write_model(options, model_file)?;
    Ok(report)
}

/// Leave-one-out residuals `Y_i - Y_hat_(-i)(X_i)` of eq 20-21 at `sigma_px` (the sample's own
/// term left out of both sums), in the scaled input space of eq 16.
pub(crate) fn loo_residuals(samples: &[Sample], scale: InputScale, sigma_px: f64) -> Vec<[f64; 2]> {
    let inputs: Vec<[f64; 5]> = samples
        .iter()
        .map(|s| {
            let c = scale.scaled_covariates(&s.covariates);
            [s.x_meas_px, s.y_meas_px, c[0], c[1], c[2]]
        })
        .collect();
    let inv = 1.0 / (2.0 * sigma_px * sigma_px);
    inputs
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let (mut n1, mut n2, mut den) = (0.0, 0.0, 0.0);
            for (j, b) in inputs.iter().enumerate() {
                if i == j {
                    continue;
                }
                let d2: f64 = a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum();
                let w = (-d2 * inv).exp();
                n1 += w * samples[j].error_px[0];
                n2 += w * samples[j].error_px[1];
                den += w;
            }
            let e = samples[i].error_px;
            if den > 0.0 {
                [e[0] - n1 / den, e[1] - n2 / den]
            } else {
                // Nothing near: no evidence against the sample.
                [0.0, 0.0]
            }
        })
        .collect()
}

/// Per axis: the median of the residuals and the robust sigma, 1.4826 MAD.
pub(crate) fn robust_spread(residuals: &[[f64; 2]]) -> [(f64, f64); 2] {
    let median = |mut v: Vec<f64>| -> f64 {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    [0, 1].map(|k| {
        let m = median(residuals.iter().map(|r| r[k]).collect());
        let mad = median(residuals.iter().map(|r| (r[k] - m).abs()).collect());
        (m, 1.4826 * mad)
    })
}

/// How far out each residual is, in robust sigmas (the larger axis).
fn outlyingness(residuals: &[[f64; 2]]) -> Vec<f64> {
    let spread = robust_spread(residuals);
    residuals
        .iter()
        .map(|r| {
            [0, 1]
                .map(|k| {
                    let (m, s) = spread[k];
                    if s > 0.0 {
                        (r[k] - m).abs() / s
                    } else {
                        0.0
                    }
                })
                .iter()
                .fold(0.0, |a: f64, b| a.max(*b))
        })
        .collect()
}

/// The coarse pass: rounds of leave-one-out residuals at [`COARSE_SIGMA_PX`]; each round drops
/// the outliers beyond the cut that are also within a factor 2 of the round's worst, so a
/// gross outlier's neighbours (whose fit it drags) are judged again once it has gone.
pub(crate) fn gate_coarse(mut samples: Vec<Sample>, scale: InputScale) -> Vec<Sample> {
    for _ in 0..MAX_GATE_ROUNDS {
        if samples.len() < 10 {
            break;
        }
        let z = outlyingness(&loo_residuals(&samples, scale, COARSE_SIGMA_PX));
        let worst = z.iter().fold(0.0f64, |a, b| a.max(*b));
        if worst <= OUTLIER_MADS {
            break;
        }
        let cut = OUTLIER_MADS.max(worst / 2.0);
        let mut keep = z.iter().map(|v| *v <= cut);
        samples.retain(|_| keep.next().unwrap_or(true));
    }
    samples
}

/// The second pass: one cut on the leave-one-out residuals at the chosen sigma.
pub(crate) fn gate_once(mut samples: Vec<Sample>, scale: InputScale, sigma_px: f64) -> Vec<Sample> {
    if samples.len() < 10 {
        return samples;
    }
    let z = outlyingness(&loo_residuals(&samples, scale, sigma_px));
    let mut keep = z.iter().map(|v| *v <= OUTLIER_MADS);
    samples.retain(|_| keep.next().unwrap_or(true));
    samples
}

/// Where the estimator selection of a grid is written: `GRID.estimator.csv` beside `GRID.csv`
/// (`protocols/csv-formats.md` §7).
pub fn selection_path(grid: &Path) -> PathBuf {
    grid.with_extension("estimator.csv")
}

/// Per-covariate medians over the samples for the covariates present (0 for absent ones).
pub(crate) fn median_covariates(samples: &[Sample], present: &[bool; 3]) -> Covariates {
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

/// A query file, read and checked: its table and each row's position and covariates.
pub(crate) struct Query {
    table: CsvTable,
    points: Vec<(f64, f64, Covariates)>,
}

/// Read and check a query CSV (`protocols/csv-formats.md`): `x_meas_px,y_meas_px` on the
/// detector, and the covariates the model uses.
pub(crate) fn read_query(
    path: &Path,
    detector: &Detector,
    covariates_in_model: &[bool; 3],
) -> Result<Query, CsvError> {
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
    let mut points = Vec::with_capacity(table.len());
    for row in 0..table.len() {
        let (x, y) = (table.number(row, xm)?, table.number(row, ym)?);
        check_on_detector(&table, row, detector, x, y)?;
        points.push((x, y, read_covariates(&table, row, &cov)?));
    }
    Ok(Query { table, points })
}

/// The query rows with `dx_px,dy_px,x_corr_px,y_corr_px` appended.
pub(crate) fn predict_query(
    query: &Query,
    estimate: impl Fn(f64, f64, &Covariates) -> Option<[f64; 2]>,
) -> (String, usize) {
    let table = &query.table;
    let mut text = table.header().join(",");
    text.push_str(",dx_px,dy_px,x_corr_px,y_corr_px\n");
    for (row, (x, y, p)) in query.points.iter().enumerate() {
        let d = estimate(*x, *y, p).unwrap_or([0.0, 0.0]);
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
    (text, table.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::distortion::{DistortionField, Shape, ShapeField};
    use crate::support::rng::SimRng;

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
