//! What `stu-hil calibrate` is asked and what it answers: its options (in memory and at scale),
//! its report and its errors, shared by the in-memory path ([`crate::offline::calibrate`]) and the
//! streaming one ([`crate::offline::calibrate_scale`]).

use crate::estimators::gp::{GpError, GpOptions};
use crate::estimators::grnn::online::OnlineConfigError;
use crate::estimators::grnn::sigma::CvResult;
use crate::estimators::interface::InputScale;
use crate::estimators::lattice_gp::LatticeGpError;
use crate::estimators::select::Selection;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::support::csvio::CsvError;
use std::path::PathBuf;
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
    /// Every candidate ranked by leave-one-out error, the best used
    /// ([`crate::estimators::select`]).
    Auto,
    /// The GP on the bounded model's lattice (`estimators::lattice_gp`), any n.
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
    /// Which covariate scales are chosen by leave-one-out
    /// ([`crate::estimators::covariate_scales`]).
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
    /// More inputs, `--save-model`, streaming ([`crate::offline::calibrate_scale`]).
    pub large: ScaleOptions,
}

/// Kernel width of the coarse fit the first outlier pass measures residuals against, px: wide
/// enough that one gross outlier moves its neighbours' fit by far less than the cut.
pub const COARSE_SIGMA_PX: f64 = 40.0;
/// Residuals beyond this many robust sigmas (per axis) are outliers.
pub const OUTLIER_MADS: f64 = 6.0;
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
    /// Where the selection was written (beside the grid,
    /// [`selection_path`](crate::offline::samples::selection_path)).
    pub selection_file: Option<PathBuf>,
    /// The S-curve backfit (`--s-curve`), written beside the grid as
    /// [`crate::estimators::phase::s_curve_path`].
    pub s_curve: Option<crate::estimators::phase::Backfit>,
    /// What the streaming path did (above the threshold of [`crate::offline::calibrate_scale`]).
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

/// The options with the GP's variance factor kept whenever a grid is exported (the grid's
/// standard errors need it).
pub fn keep_gp_variance(options: &CalibrateOptions) -> CalibrateOptions {
    let mut options = options.clone();
    options.gp.keep_variance |= options.export_grid.is_some();
    options
}

/// Rows above which `calibrate` streams (the in-memory leave-one-out search is O(n^2): 50 000
/// rows took 16 s on the 2-core reference machine).
pub const STREAM_ABOVE_ROWS: usize = 50_000;

/// When the progress bar is drawn on stderr.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ProgressMode {
    /// Only when stderr is a terminal.
    #[default]
    Auto,
    Always,
    Never,
}

impl ProgressMode {
    /// Parse `auto`, `always` or `never`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "auto" => Some(Self::Auto),
            "always" => Some(Self::Always),
            "never" => Some(Self::Never),
            _ => None,
        }
    }
}

/// What `calibrate` adds for scale: more inputs, the saved model, the streaming threshold.
#[derive(Debug, Clone)]
pub struct ScaleOptions {
    /// Further sample files or directories (of `*.csv`), merged with `CalibrateOptions::samples`.
    pub extra_samples: Vec<PathBuf>,
    /// Write the bounded model here (checkpoint format).
    pub save_model: Option<PathBuf>,
    /// Lattice step of the bounded model, px; `None`:
    /// [`crate::offline::calibrate_scale::lattice_step_for`] the row count when streaming, 8 px
    /// (the daemon's default) otherwise. Models to be merged need the same.
    pub lattice_step_px: Option<f64>,
    pub progress: ProgressMode,
    /// Stream above this many rows.
    pub stream_above: usize,
}

impl Default for ScaleOptions {
    fn default() -> Self {
        Self {
            extra_samples: Vec::new(),
            save_model: None,
            lattice_step_px: None,
            progress: ProgressMode::Auto,
            stream_above: STREAM_ABOVE_ROWS,
        }
    }
}

/// What went wrong at scale.
#[derive(Debug, Error)]
pub enum ScaleError {
    #[error("{0}: the directory holds no *.csv files")]
    EmptyDirectory(PathBuf),
    #[error("{path}: cannot list: {source}")]
    List {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{first} and {other} carry different covariate columns ({first_cols} vs {other_cols}); merge files of one kind")]
    CovariateMismatch {
        first: PathBuf,
        other: PathBuf,
        first_cols: String,
        other_cols: String,
    },
    #[error("--lattice-step {0} px must be between 0.5 px and the detector size")]
    LatticeStep(f64),
    #[error("every sample was dropped by the outlier gate")]
    NothingKept,
    #[error("the candidate fitting thread failed")]
    CandidateThread,
}

/// What the streaming path reports beyond [`CalibrateReport`].
#[derive(Debug, Clone, PartialEq)]
pub struct StreamSummary {
    /// Rows read (before the gate).
    pub rows: u64,
    /// Rows the gate of pass 2 dropped.
    pub dropped: u64,
    /// Reservoir size and the rows its in-memory gate dropped.
    pub reservoir: usize,
    pub reservoir_dropped: usize,
    /// The bounded model's lattice step, px, and the rows its leave-one-out averaged over.
    pub lattice_step_px: f64,
    pub loo_rows: usize,
    /// Nodes of the bounded model along each covariate `[b_v, ccd, optics]` (1: not used).
    pub covariate_nodes: [usize; 3],
}
