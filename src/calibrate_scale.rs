//! `calibrate` at scale: a year of flight data, many files, more rows than memory.
//!
//! Above [`ScaleOptions::stream_above`] rows (default [`STREAM_ABOVE_ROWS`]) the samples are
//! never held in memory; they are read twice as a stream:
//! 1. **Pass 1** validates every row (errors name `file:line`, as the in-memory reader does),
//!    counts them and keeps a uniform random reservoir of [`RESERVOIR`] samples. The reservoir
//!    is gated by the in-memory rules ([`crate::calibrate`]: coarse rounds at 40 px, then the
//!    leave-one-out cut at the chosen sigma), and the kernel candidates of `--estimator auto`
//!    (exact GRNN, local-linear, GP, [`crate::estimator_select`]) are fitted on a random
//!    [`KERNEL_SUBSAMPLE`] of it, the GP's exact solve on at most [`GP_EXACT_AT_SCALE`] with
//!    hyperparameters from [`GP_HYPERFIT_AT_SCALE`].
//! 2. **Pass 2** gates every row against a reference (the bounded model of the gated reservoir
//!    at the GRNN's leave-one-out sigma): a residual beyond [`OUTLIER_MADS`] robust sigmas of
//!    the reservoir's leave-one-out residuals (per axis) drops the row, counted. Every kept row
//!    is learned by the bounded model ([`OnlineGrnn`], Specht's clustered GRNN) on a lattice
//!    whose step follows the bandwidth rate, `4 px (10^5 / n)^(1/6)` within 2..8 px
//!    ([`lattice_step_for`]), so the sigma floor of 1.5 lattice steps falls as `n` grows.
//!
//! The bounded model is the candidate that uses all the data (`online` in the table). Its
//! sigma is chosen by an **exact** leave-one-out over the sigma grid of `--sigma auto`
//! (eq 20-21 on the lattice, the sample's own contribution subtracted from the node sums it
//! was splatted into): a sample with bilinear weights `w_a` at the corners `c_a` of its cell
//! adds `w_a e` to their numerators and `w_a` to their denominators, and the lattice sums read
//! back at its position through the same weights, so its own term in the estimate's numerator
//! is `s e` and in the denominator `s`, with `s = sum_ab w_a w_b K(c_a - c_b)`. Removing them
//! is the leave-one-out estimate, O(1) per sample. The error is averaged over a uniform random
//! subsample of at most [`LOO_EVAL_MAX`] of the kept rows (all of them below that), so memory
//! stays bounded.
//!
//! The ranking (`GRID.estimator.csv`, column `loo_rms_px`) scores every candidate on the same
//! [`VALIDATION_ROWS`] rows, drawn uniformly from the kept rows outside the reservoir: for the
//! kernel candidates they are held out (never fitted on, so their error there is what leave-one-
//! out estimates), for the bounded model each is left out of the node sums as above. Scores on
//! different rows would differ by the noise of the rows themselves (0.02 px / sqrt(2 k)), more
//! than the estimators differ; on the same rows that noise is common. Each candidate's own
//! leave-one-out RMS (on the reservoir, or on all rows) is kept in its `parameters`. The table
//! thus ranks the estimators actually delivered: the kernel ones fitted on the reservoir, the
//! bounded one on all `n` rows. The kernel candidates are fitted on a second thread while
//! pass 2 reads.
//!
//! Covariates are not used at this size (the bounded model is position only here, as
//! `--estimator online` is); a warning says so. `--save-model` writes the bounded model in the
//! checkpoint format; models of the same layout merge exactly ([`merge_models`]): the
//! accumulators are sums over samples.

use crate::atomic_file::write_atomic;
use crate::calibrate::{
    gate_coarse, gate_once, loo_residuals, predict_query, read_query, read_samples, robust_spread,
    selection_path, CalibrateError, CalibrateOptions, CalibrateReport, EstimatorKind, SamplesFile,
    SigmaChoice, OUTLIER_MADS,
};
use crate::csvio::{CsvError, CsvStream};
use crate::detector::Detector;
use crate::distortion::{Covariates, DistortionField, DistortionGrid};
use crate::estimator_select::{self, gp_parameters, Candidate, Fitted, Selection};
use crate::grnn::exact::ExactGrnn;
use crate::grnn::gp::{GaussianProcess, GpOptions};
use crate::grnn::local_linear::{cross_validate_local_linear, LocalLinearGrnn};
use crate::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
use crate::grnn::sigma::{cross_validate, cv_grid, CvPoint, CvResult};
use crate::grnn::{ErrorEstimator, InputScale, Sample};
use crate::rng::SimRng;
use std::io::{IsTerminal as _, Write as _};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use thiserror::Error;

/// Rows above which `calibrate` streams (the in-memory leave-one-out search is O(n^2): 50 000
/// rows took 16 s on the 2-core reference machine).
pub const STREAM_ABOVE_ROWS: usize = 50_000;
/// Samples of the pass-1 reservoir (the kernel candidates and the gate's reference).
pub const RESERVOIR: usize = 6_000;
/// Samples of the gated reservoir the kernel candidates are fitted on (a random subset: the
/// local-linear leave-one-out search is the costliest part, O(n^2)).
pub const KERNEL_SUBSAMPLE: usize = 3_000;
/// Most samples of the GP's exact solve at scale.
pub const GP_EXACT_AT_SCALE: usize = 2_000;
/// Most samples of the GP's hyperparameter search at scale.
pub const GP_HYPERFIT_AT_SCALE: usize = 600;
/// Most rows the bounded model's leave-one-out error is averaged over.
pub const LOO_EVAL_MAX: usize = 1_000_000;
/// Rows outside the reservoir on which every candidate is scored (the ranking).
pub const VALIDATION_ROWS: usize = 20_000;
/// Kernel tails below `exp(-45)` of the peak are left out of the lattice sums (as the bounded
/// model's refresh does).
const KERNEL_CUTOFF_EXPONENT: f64 = 45.0;
/// Lattice denominators below this count as "no data within reach".
const TINY_DENOMINATOR: f64 = 1e-250;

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
    /// Lattice step of the bounded model, px; `None`: [`lattice_step_for`] the row count when
    /// streaming, 8 px (the daemon's default) otherwise. Models to be merged need the same.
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
    #[error("--estimator {0} is not available above --stream-above (it needs every sample in memory); raise --stream-above, or use auto, online, exact, local-linear or gp")]
    NotStreamed(&'static str),
}

/// The sample files named by `--samples` (files, or directories of `*.csv` in name order).
pub fn sample_inputs(options: &CalibrateOptions) -> Result<Vec<PathBuf>, CalibrateError> {
    let mut files = Vec::new();
    for path in std::iter::once(&options.samples).chain(&options.large.extra_samples) {
        if path.is_dir() {
            let list = std::fs::read_dir(path).map_err(|source| ScaleError::List {
                path: path.clone(),
                source,
            })?;
            let mut csv: Vec<PathBuf> = list
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "csv"))
                .collect();
            if csv.is_empty() {
                return Err(ScaleError::EmptyDirectory(path.clone()).into());
            }
            csv.sort();
            files.extend(csv);
        } else {
            files.push(path.clone());
        }
    }
    Ok(files)
}

/// Data lines in the files, counted without parsing (blank lines included: an upper bound
/// used only to choose the path). A file that cannot be read counts 0: the reader reports it.
pub fn count_lines(files: &[PathBuf]) -> usize {
    use std::io::Read as _;
    let mut lines = 0usize;
    let mut buffer = vec![0u8; 1 << 20];
    for path in files {
        let Ok(mut file) = std::fs::File::open(path) else {
            continue;
        };
        let mut file_lines = 0usize;
        let mut last = b'\n';
        while let Ok(n) = file.read(&mut buffer) {
            if n == 0 {
                break;
            }
            file_lines += buffer[..n].iter().filter(|b| **b == b'\n').count();
            last = buffer[n - 1];
        }
        if last != b'\n' {
            file_lines += 1;
        }
        // Less the header.
        lines += file_lines.saturating_sub(1);
    }
    lines
}

/// Whether these inputs take the streaming path.
pub fn streams(options: &CalibrateOptions, files: &[PathBuf]) -> bool {
    count_lines(files) > options.large.stream_above
}

/// Read every file into memory and concatenate them (the path below the streaming threshold).
/// One file reads exactly as [`read_samples`]; several must carry the same covariate columns.
pub fn read_all(files: &[PathBuf], detector: &Detector) -> Result<SamplesFile, CalibrateError> {
    let mut all: Option<SamplesFile> = None;
    for path in files {
        let file = read_samples(path, detector)?;
        match &mut all {
            None => all = Some(file),
            Some(first) => {
                if first.covariates_present != file.covariates_present {
                    let names = |p: &[bool; 3]| covariate_names(p).join(",");
                    return Err(ScaleError::CovariateMismatch {
                        first: files[0].clone(),
                        other: path.clone(),
                        first_cols: names(&first.covariates_present),
                        other_cols: names(&file.covariates_present),
                    }
                    .into());
                }
                first.samples.extend(file.samples);
                for c in file.ignored_columns {
                    if !first.ignored_columns.contains(&c) {
                        first.ignored_columns.push(c);
                    }
                }
            }
        }
    }
    all.ok_or(CalibrateError::TooFewSamples(0))
}

fn covariate_names(present: &[bool; 3]) -> Vec<&'static str> {
    ["b_v", "ccd_temp_c", "optics_temp_c"]
        .into_iter()
        .zip(present)
        .filter(|(_, p)| **p)
        .map(|(c, _)| c)
        .collect()
}

/// The lattice step for `n` rows: `4 px (10^5 / n)^(1/6)` within 2..8 px. The GRNN's best
/// bandwidth falls as `n^(-1/(d+4))` with `d = 2`; the step follows so that the sigma floor of
/// 1.5 steps stays below it.
pub fn lattice_step_for(n: usize) -> f64 {
    (4.0 * (1e5 / n.max(1) as f64).powf(1.0 / 6.0)).clamp(2.0, 8.0)
}

/// The bounded model's layout for a lattice step (position only).
pub fn model_config(detector: Detector, step_px: f64) -> OnlineGrnnConfig {
    let mut config = OnlineGrnnConfig::new(detector);
    config.max_grid_step_px = step_px;
    config
}

/// A progress bar on stderr, drawn at most 10 times a second, or nothing.
pub struct Progress {
    enabled: bool,
    started: Instant,
    last_draw: Option<Instant>,
}

impl Progress {
    /// A bar per `mode` (`auto`: only when stderr is a terminal).
    pub fn new(mode: ProgressMode) -> Self {
        let enabled = match mode {
            ProgressMode::Auto => std::io::stderr().is_terminal(),
            ProgressMode::Always => true,
            ProgressMode::Never => false,
        };
        Self {
            enabled,
            started: Instant::now(),
            last_draw: None,
        }
    }

    /// Draw `stage` at `done` of `total` (units named by `unit`).
    pub fn update(&mut self, stage: &str, done: u64, total: u64, unit: &str) {
        if !self.enabled {
            return;
        }
        let now = Instant::now();
        if self
            .last_draw
            .is_some_and(|t| now - t < Duration::from_millis(100))
            && done < total
        {
            return;
        }
        self.last_draw = Some(now);
        let fraction = if total > 0 {
            (done as f64 / total as f64).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let filled = (fraction * 30.0).round() as usize;
        let bar: String = "#".repeat(filled) + &"-".repeat(30 - filled);
        let mut err = std::io::stderr().lock();
        let _ = write!(
            err,
            "\r\x1b[2Kcalibrate: {stage:<28} [{bar}] {:>3}% {done}/{total} {unit} {:.0} s",
            (fraction * 100.0).round(),
            self.started.elapsed().as_secs_f64()
        );
        let _ = err.flush();
    }

    /// End the bar's line.
    pub fn finish(&mut self) {
        if self.enabled && self.last_draw.is_some() {
            let _ = writeln!(std::io::stderr());
            self.last_draw = None;
        }
    }
}

/// Where a row came from, for messages.
#[derive(Debug, Clone)]
struct RowPlace {
    file: usize,
    line: usize,
}

/// Read every row of every file as a stream, calling `f` with each sample (covariates left at
/// zero: the streaming path is position only). Returns the columns that were not used.
fn for_each_sample(
    files: &[PathBuf],
    detector: &Detector,
    progress: &mut Progress,
    stage: &str,
    mut f: impl FnMut(Sample, RowPlace),
) -> Result<Vec<String>, CalibrateError> {
    let total: u64 = files
        .iter()
        .map(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
        .sum();
    let mut done_before = 0u64;
    let mut unused: Vec<String> = Vec::new();
    let limit = detector.half_extent_px() + 1.0;
    for (index, path) in files.iter().enumerate() {
        let mut stream = CsvStream::open(path)?;
        let [xm, ym, xr, yr] =
            ["x_meas_px", "y_meas_px", "x_ref_px", "y_ref_px"].map(|c| stream.require_column(c));
        let (xm, ym, xr, yr) = (xm?, ym?, xr?, yr?);
        for c in stream.unknown_columns(&["x_meas_px", "y_meas_px", "x_ref_px", "y_ref_px"]) {
            if !unused.contains(&c) {
                unused.push(c);
            }
        }
        let mut rows = 0usize;
        while stream.next_row()? {
            let meas = (stream.number(xm)?, stream.number(ym)?);
            let reference = (stream.number(xr)?, stream.number(yr)?);
            if meas.0.abs() > limit || meas.1.abs() > limit {
                return Err(stream
                    .invalid(crate::calibrate::off_detector_message(
                        detector, meas.0, meas.1,
                    ))
                    .into());
            }
            rows += 1;
            f(
                Sample::from_positions(meas, reference, Covariates::default()),
                RowPlace {
                    file: index,
                    line: stream.line(),
                },
            );
            if rows % 65_536 == 0 {
                progress.update(stage, done_before + stream.bytes_read(), total, "bytes");
            }
        }
        if rows == 0 {
            return Err(CsvError::NoRows { path: path.clone() }.into());
        }
        done_before += stream.bytes_read();
        progress.update(stage, done_before, total, "bytes");
    }
    progress.finish();
    Ok(unused)
}

/// A uniform random subsample of a stream of unknown length (Vitter's algorithm R).
struct Reservoir<T> {
    items: Vec<T>,
    capacity: usize,
    seen: u64,
    rng: SimRng,
}

impl<T> Reservoir<T> {
    fn new(capacity: usize, seed: u64) -> Self {
        Self {
            items: Vec::with_capacity(capacity.min(1 << 20)),
            capacity,
            seen: 0,
            rng: SimRng::new(seed),
        }
    }

    fn offer(&mut self, item: T) {
        self.seen += 1;
        if self.items.len() < self.capacity {
            self.items.push(item);
        } else {
            let j = self.rng.below(self.seen) as usize;
            if j < self.capacity {
                self.items[j] = item;
            }
        }
    }
}

/// The bounded model's lattice read back for leave-one-out: kernel sums at the nodes from its
/// accumulators (the separable convolution of the model's refresh, with the exact exponential).
pub struct LatticeLoo {
    accumulators: Vec<[f64; 3]>,
    side: usize,
    origin_px: f64,
    step_px: f64,
}

impl LatticeLoo {
    /// The lattice of a position-only model; `None` with covariate bins.
    pub fn new(model: &OnlineGrnn) -> Option<Self> {
        let accumulators = model.accumulators();
        let side = (accumulators.len() as f64).sqrt().round() as usize;
        if side < 2 || side * side != accumulators.len() {
            return None;
        }
        let half = model.config().detector.half_extent_px();
        Some(Self {
            accumulators,
            side,
            origin_px: -half,
            step_px: model.grid_step_px(),
        })
    }

    /// Kernel sums `[sum K A1, sum K A2, sum K B]` at every node for `sigma_px`.
    fn sums(&self, sigma_px: f64) -> Vec<[f64; 3]> {
        let side = self.side;
        let reach =
            ((2.0 * KERNEL_CUTOFF_EXPONENT).sqrt() * sigma_px / self.step_px).ceil() as usize;
        let width = reach.min(side - 1);
        let taps: Vec<f64> = (0..=width)
            .map(|d| {
                let dist = d as f64 * self.step_px;
                (-dist * dist / (2.0 * sigma_px * sigma_px)).exp()
            })
            .collect();
        let convolve = |input: &[[f64; 3]], stride: usize, step: usize| {
            // Along one axis: `stride` between lines, `step` between nodes of a line.
            let mut out = vec![[0.0; 3]; side * side];
            for line in 0..side {
                for q in 0..side {
                    let (lo, hi) = (q.saturating_sub(width), (q + width).min(side - 1));
                    let mut s = [0.0; 3];
                    for i in lo..=hi {
                        let a = input[line * stride + i * step];
                        let w = taps[i.abs_diff(q)];
                        s[0] += w * a[0];
                        s[1] += w * a[1];
                        s[2] += w * a[2];
                    }
                    out[line * stride + q * step] = s;
                }
            }
            out
        };
        let along_x = convolve(&self.accumulators, side, 1);
        convolve(&along_x, 1, side)
    }

    /// Cell and bilinear fraction along one axis (as the model splats).
    fn locate(&self, value_px: f64) -> (usize, f64) {
        let g = ((value_px - self.origin_px) / self.step_px).clamp(0.0, (self.side - 1) as f64);
        let lower = (g.floor() as usize).min(self.side - 2);
        (lower, g - lower as f64)
    }

    /// The estimate at a learned sample's position without the sample's own contribution;
    /// `None` where no other data is within the kernel's reach.
    fn leave_one_out_at(
        &self,
        lattice: &[[f64; 3]],
        k1: f64,
        sample: &[f64; 4],
    ) -> Option<[f64; 2]> {
        let (ix, tx) = self.locate(sample[0]);
        let (iy, ty) = self.locate(sample[1]);
        let base = iy * self.side + ix;
        // Corners (dx, dy) with their bilinear weights.
        let corners = [
            (0usize, 0usize, (1.0 - tx) * (1.0 - ty)),
            (1, 0, tx * (1.0 - ty)),
            (0, 1, (1.0 - tx) * ty),
            (1, 1, tx * ty),
        ];
        let mut sums = [0.0; 3];
        for &(dx, dy, w) in &corners {
            let l = lattice[base + dy * self.side + dx];
            sums[0] += w * l[0];
            sums[1] += w * l[1];
            sums[2] += w * l[2];
        }
        // The sample's own weight: sum over corner pairs of w_a w_b K(c_a - c_b), where the
        // kernel between corners one step apart is k1 and diagonal ones k1^2.
        let mut own = 0.0;
        for &(ax, ay, wa) in &corners {
            for &(bx, by, wb) in &corners {
                let steps = ax.abs_diff(bx) + ay.abs_diff(by);
                own += wa * wb * k1.powi(steps as i32);
            }
        }
        let e = [sample[2], sample[3]];
        // What is left once the sample's own weight is removed; a remainder at rounding level
        // means no other sample is within reach.
        let left = sums[2] - own;
        if !(sums[2] > TINY_DENOMINATOR && left > 1e-12 * sums[2]) {
            return None;
        }
        Some([(sums[0] - own * e[0]) / left, (sums[1] - own * e[1]) / left])
    }

    /// Leave-one-out estimates `Y_hat_(-i)(X_i)` at `sigma_px` for samples `[x, y, e1, e2]`
    /// that the model learned; `None` for a sample with no other data within reach.
    pub fn leave_one_out(&self, sigma_px: f64, samples: &[[f64; 4]]) -> Vec<Option<[f64; 2]>> {
        let lattice = self.sums(sigma_px);
        let k1 = (-self.step_px * self.step_px / (2.0 * sigma_px * sigma_px)).exp();
        samples
            .iter()
            .map(|s| self.leave_one_out_at(&lattice, k1, s))
            .collect()
    }

    /// Leave-one-out RMS over samples and both axes (samples without other data in reach are
    /// left out, as they carry no evidence); `None` if none is left.
    pub fn loo_rms(&self, sigma_px: f64, samples: &[[f64; 4]]) -> Option<f64> {
        let (mut sum, mut count) = (0.0, 0usize);
        for (s, loo) in samples.iter().zip(self.leave_one_out(sigma_px, samples)) {
            if let Some(l) = loo {
                sum += (s[2] - l[0]).powi(2) + (s[3] - l[1]).powi(2);
                count += 2;
            }
        }
        (count > 0).then(|| (sum / count as f64).sqrt())
    }
}

/// The bounded model's sigma by exact leave-one-out over `grid` (values below 1.5 lattice
/// steps left out, at least the largest kept).
fn online_cv(model: &OnlineGrnn, grid: &[f64], eval: &[[f64; 4]]) -> Option<CvResult> {
    let lattice = LatticeLoo::new(model)?;
    let floor = 1.5 * model.grid_step_px();
    let mut curve = Vec::new();
    for (k, &sigma_px) in grid.iter().enumerate() {
        if sigma_px < floor && k > 0 {
            break;
        }
        if let Some(loo_rms_px) = lattice.loo_rms(sigma_px, eval) {
            curve.push(CvPoint {
                sigma_px,
                loo_rms_px,
            });
        }
    }
    let best = *curve
        .iter()
        .min_by(|a, b| a.loo_rms_px.total_cmp(&b.loo_rms_px))?;
    Some(CvResult { curve, best })
}

/// RMS over rows and both axes of `Y - Y_hat(X)` on rows the estimator was not fitted on.
fn held_out_rms(estimator: &dyn ErrorEstimator, rows: &[[f64; 4]]) -> Option<f64> {
    let p = Covariates::default();
    let (mut sum, mut count) = (0.0, 0usize);
    for r in rows {
        if let Some(e) = estimator.estimate(r[0], r[1], &p) {
            sum += (r[2] - e[0]).powi(2) + (r[3] - e[1]).powi(2);
            count += 2;
        }
    }
    (count > 0).then(|| (sum / count as f64).sqrt())
}

/// Serialise the bounded model for `--save-model` (the checkpoint format).
fn model_bytes(model: &OnlineGrnn) -> Vec<u8> {
    crate::checkpoint::encode(model)
}

/// `--save-model` below the streaming threshold: the gated samples learned by the bounded
/// model on the lattice of `--lattice-step` (8 px by default) at `sigma_px` (at least 1.5
/// steps). Returns the bytes to write, built before anything is written.
pub fn small_model_bytes(
    options: &CalibrateOptions,
    samples: &[Sample],
    sigma_px: f64,
) -> Result<Option<Vec<u8>>, CalibrateError> {
    if options.large.save_model.is_none() {
        return Ok(None);
    }
    let step = checked_step(options, 8.0)?;
    let mut model = OnlineGrnn::new(
        model_config(options.detector, step),
        sigma_px.max(1.5 * step),
    )?;
    for s in samples {
        model.learn(&Sample {
            covariates: Covariates::default(),
            ..*s
        });
    }
    model.refresh();
    Ok(Some(model_bytes(&model)))
}

/// Write the bytes of [`small_model_bytes`].
pub fn write_model(
    options: &CalibrateOptions,
    bytes: Option<Vec<u8>>,
) -> Result<(), CalibrateError> {
    if let (Some(path), Some(bytes)) = (&options.large.save_model, bytes) {
        write_atomic(path, &bytes).map_err(|source| CalibrateError::Write {
            path: path.clone(),
            source,
        })?;
    }
    Ok(())
}

fn checked_step(options: &CalibrateOptions, default_px: f64) -> Result<f64, CalibrateError> {
    let step = options.large.lattice_step_px.unwrap_or(default_px);
    if !(step.is_finite() && step >= 0.5 && step <= f64::from(options.detector.pixels)) {
        return Err(ScaleError::LatticeStep(step).into());
    }
    Ok(step)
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
}

/// The streaming calibration (module docs): two passes, the candidates ranked, outputs written.
pub fn run_streaming(
    options: &CalibrateOptions,
    files: &[PathBuf],
    mut warn: impl FnMut(&str),
) -> Result<CalibrateReport, CalibrateError> {
    if options.estimator == EstimatorKind::LatticeGp {
        return Err(ScaleError::NotStreamed("lattice-gp").into());
    }
    let mut progress = Progress::new(options.large.progress);
    let query = match &options.query {
        Some(path) => Some(read_query(path, &options.detector, &[false; 3])?),
        None => None,
    };
    if let SigmaChoice::Fixed(s) = options.sigma {
        if !(s.is_finite() && s > 0.0) {
            return Err(CalibrateError::Sigma(s));
        }
    }
    // Pass 1: validate, count, reservoir.
    let mut reservoir = Reservoir::new(RESERVOIR, 0x5CA1E);
    let unused = for_each_sample(
        files,
        &options.detector,
        &mut progress,
        "pass 1/2: read, check",
        |s, _| reservoir.offer((reservoir.seen, s)),
    )?;
    let rows = reservoir.seen;
    let mut in_reservoir: Vec<u64> = reservoir.items.iter().map(|(i, _)| *i).collect();
    in_reservoir.sort_unstable();
    let reservoir_samples: Vec<Sample> = reservoir.items.into_iter().map(|(_, s)| s).collect();
    let covariates: Vec<&String> = unused
        .iter()
        .filter(|c| ["b_v", "ccd_temp_c", "optics_temp_c"].contains(&c.as_str()))
        .collect();
    if !covariates.is_empty() {
        warn(&format!(
            "{rows} rows: above {} rows calibrate streams and fits position only; the covariate columns {} are not used",
            options.large.stream_above,
            covariates.iter().map(|c| c.as_str()).collect::<Vec<_>>().join(",")
        ));
    }
    let others: Vec<&str> = unused
        .iter()
        .map(String::as_str)
        .filter(|c| !["b_v", "ccd_temp_c", "optics_temp_c"].contains(c))
        .collect();
    if !others.is_empty() {
        warn(&format!("ignoring columns {}", others.join(",")));
    }
    let scale = InputScale::POSITION_ONLY;
    let (min_px, max_px) = match options.sigma {
        SigmaChoice::Fixed(s) => (s, s),
        SigmaChoice::Auto { min_px, max_px } => (min_px, max_px),
    };
    // The reservoir, gated as the in-memory path gates.
    let sample_count = reservoir_samples.len();
    let gated = gate_coarse(reservoir_samples, scale);
    let first = ExactGrnn::from_samples(&gated, scale, 1.0);
    let reference_cv =
        cross_validate(&first, min_px, max_px).ok_or(CalibrateError::TooFewSamples(gated.len()))?;
    let gated = gate_once(gated, scale, reference_cv.best.sigma_px);
    let reservoir_dropped = sample_count - gated.len();
    let reference_sigma = reference_cv.best.sigma_px;
    let spread = robust_spread(&loo_residuals(&gated, scale, reference_sigma));
    let step = checked_step(options, lattice_step_for(rows as usize))?;
    let config = model_config(options.detector, step);
    let mut reference = OnlineGrnn::new(config, reference_sigma.max(1.5 * step))?;
    for s in &gated {
        reference.learn(s);
    }
    reference.refresh();
    // Pass 2: gate every row against the reference, learn the kept ones, while a second
    // thread fits the kernel candidates on the gated reservoir.
    let mut subset = gated.clone();
    let mut shuffle = SimRng::new(0x5B5E7);
    for i in (1..subset.len()).rev() {
        subset.swap(i, shuffle.below(i as u64 + 1) as usize);
    }
    subset.truncate(KERNEL_SUBSAMPLE);
    let (kernel, pass2) = std::thread::scope(|scope| {
        let kernel = scope.spawn(|| {
            kernel_candidates(
                options.estimator,
                &subset,
                (min_px, max_px),
                reference_cv.best,
                &options.gp,
            )
        });
        let pass2 = pass_two(
            files,
            options,
            &mut progress,
            config,
            reference_sigma.max(1.5 * step),
            &reference,
            spread,
            &in_reservoir,
        )
        .and_then(|mut pass| {
            // The bounded model's sigma by exact leave-one-out on all the kept rows (or a
            // uniform subsample of them).
            progress.update("sigma: bounded model", 0, 1, "");
            let grid = cv_grid(min_px, max_px);
            let online = online_cv(&pass.model, &grid, &pass.eval)
                .ok_or(CalibrateError::TooFewSamples(pass.eval.len()))?;
            pass.model.set_sigma_px(online.best.sigma_px);
            pass.model.refresh();
            progress.update("candidates on the reservoir", 0, 1, "");
            Ok((pass, online))
        });
        (kernel.join(), pass2)
    });
    let (
        PassTwo {
            model,
            eval,
            validation,
            dropped,
            first_dropped,
        },
        online,
    ) = pass2?;
    let (mut candidates, mut fitted) = kernel.map_err(|_| ScaleError::CandidateThread)??;
    if model.samples_learned() == 0 {
        return Err(ScaleError::NothingKept.into());
    }
    if dropped > 0 {
        let places: Vec<String> = first_dropped
            .iter()
            .map(|p| format!("{}:{}", files[p.file].display(), p.line))
            .collect();
        warn(&format!(
            "the outlier gate dropped {dropped} of {rows} rows (residual beyond {OUTLIER_MADS} robust sigmas of the reference fit; first: {})",
            places.join(", ")
        ));
    }
    let online_candidate = Candidate {
        name: "online",
        loo_rms_px: online.best.loo_rms_px,
        parameters: format!(
            "sigma_px={:.3};step_px={:.3};n={};n_loo={}",
            online.best.sigma_px,
            model.grid_step_px(),
            model.samples_learned(),
            eval.len()
        ),
    };
    progress.finish();
    // The ranking: every candidate scored on the same rows, which the kernel candidates never
    // saw (held out of the reservoir) and from which the bounded model leaves each row out.
    let held_out = &validation;
    for (c, f) in candidates.iter_mut().zip(&fitted) {
        let own = c.loo_rms_px;
        c.loo_rms_px = held_out_rms(f.as_ref(), held_out).unwrap_or(f64::INFINITY);
        c.parameters = format!(
            "{};loo_on_subsample_px={own:.6};scored_on={}",
            c.parameters,
            held_out.len()
        );
    }
    let online_scored = LatticeLoo::new(&model)
        .and_then(|l| l.loo_rms(online.best.sigma_px, held_out))
        .unwrap_or(f64::INFINITY);
    let online_candidate = Candidate {
        loo_rms_px: online_scored,
        parameters: format!(
            "{};loo_on_all_px={:.6};scored_on={}",
            online_candidate.parameters,
            online.best.loo_rms_px,
            held_out.len()
        ),
        ..online_candidate
    };
    candidates.push(online_candidate);
    let model_file = options
        .large
        .save_model
        .as_ref()
        .map(|_| model_bytes(&model));
    fitted.push(Box::new(model));
    let chosen = candidates
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.loo_rms_px.total_cmp(&b.1.loo_rms_px))
        .map_or(0, |(k, _)| k);
    let selection = Selection { candidates, chosen };
    let estimator = fitted.swap_remove(chosen);
    let sigma_px = if selection.chosen().name == "online" {
        online.best.sigma_px
    } else {
        reference_sigma
    };
    // Every output built first, then written.
    let grid = options.export_grid.as_ref().map(|path| {
        let p = Covariates::default();
        let grid = DistortionGrid::sample(&options.detector, options.grid_step_px, |x, y| {
            estimator.estimate(x, y, &p).unwrap_or([0.0, 0.0])
        });
        // Each node's uncertainty: the bounded model's from its own sums (all the rows), a
        // kernel candidate's from the reservoir subsample it was fitted on.
        let grid = match (estimator.as_ref() as &dyn std::any::Any).downcast_ref::<OnlineGrnn>() {
            Some(bounded) => {
                crate::uncertainty::attach_bounded(&grid, bounded, &p, true).unwrap_or(grid)
            }
            None => crate::uncertainty::attach(grid, estimator.as_ref(), &subset, scale, &p),
        };
        (path, grid)
    });
    let predictions = match (&query, &options.predictions) {
        (Some(query), Some(out)) => Some((
            out,
            predict_query(query, |x, y, p| estimator.estimate(x, y, p)),
        )),
        _ => None,
    };
    let write = |path: &Path, bytes: &[u8]| {
        write_atomic(path, bytes).map_err(|source| CalibrateError::Write {
            path: path.to_path_buf(),
            source,
        })
    };
    let mut report = CalibrateReport {
        samples: rows as usize - dropped as usize,
        rows_dropped: (dropped as usize, 0),
        sigma_px,
        cv: matches!(options.sigma, SigmaChoice::Auto { .. }).then_some(online),
        covariates_used: Vec::new(),
        ignored_columns: unused,
        grid_nodes: None,
        grid_covariates: Covariates::default(),
        predictions_written: None,
        selection: Some(selection),
        selection_file: None,
        covariate_scales: None,
        s_curve: None,
        stream: Some(StreamSummary {
            rows,
            dropped,
            reservoir: sample_count,
            reservoir_dropped,
            lattice_step_px: step,
            loo_rows: eval.len(),
        }),
    };
    if let Some((path, grid)) = grid {
        write(path, grid.to_csv().as_bytes())?;
        if let Some(selection) = &report.selection {
            let side = selection_path(path);
            write(&side, selection.to_csv().as_bytes())?;
            report.selection_file = Some(side);
        }
        let (nx, ny) = grid.dimensions();
        report.grid_nodes = Some(nx * ny);
    }
    if let Some((path, (text, written))) = predictions {
        write(path, text.as_bytes())?;
        report.predictions_written = Some(written);
    }
    if let (Some(path), Some(bytes)) = (&options.large.save_model, model_file) {
        write(path, &bytes)?;
    }
    Ok(report)
}

/// What pass 2 gives: the bounded model of the kept rows, the rows its leave-one-out runs over,
/// the held-out rows every candidate is scored on, and the gate's count.
struct PassTwo {
    model: OnlineGrnn,
    eval: Vec<[f64; 4]>,
    validation: Vec<[f64; 4]>,
    dropped: u64,
    first_dropped: Vec<RowPlace>,
}

/// Pass 2 (module docs): every row gated against `reference` (residual median and robust sigma
/// per axis in `spread`), the kept ones learned.
#[allow(clippy::too_many_arguments)]
fn pass_two(
    files: &[PathBuf],
    options: &CalibrateOptions,
    progress: &mut Progress,
    config: OnlineGrnnConfig,
    sigma_px: f64,
    reference: &OnlineGrnn,
    spread: [(f64, f64); 2],
    in_reservoir: &[u64],
) -> Result<PassTwo, CalibrateError> {
    let mut model = OnlineGrnn::new(config, sigma_px)?;
    let mut eval = Reservoir::new(LOO_EVAL_MAX, 0xE7A1);
    let mut validation = Reservoir::new(VALIDATION_ROWS, 0x7A11D);
    let mut row = 0u64;
    let mut dropped = 0u64;
    let mut first_dropped: Vec<RowPlace> = Vec::new();
    for_each_sample(
        files,
        &options.detector,
        progress,
        "pass 2/2: gate, accumulate",
        |s, place| {
            let fit = reference
                .estimate(s.x_meas_px, s.y_meas_px, &s.covariates)
                .unwrap_or([0.0, 0.0]);
            let out = (0..2).any(|k| {
                let (median, sigma) = spread[k];
                sigma > 0.0 && ((s.error_px[k] - fit[k]) - median).abs() > OUTLIER_MADS * sigma
            });
            if out {
                dropped += 1;
                if first_dropped.len() < 5 {
                    first_dropped.push(place);
                }
            } else {
                model.learn(&s);
                let point = [s.x_meas_px, s.y_meas_px, s.error_px[0], s.error_px[1]];
                eval.offer(point);
                if in_reservoir.binary_search(&row).is_err() {
                    validation.offer(point);
                }
            }
            row += 1;
        },
    )?;
    Ok(PassTwo {
        model,
        eval: eval.items,
        validation: validation.items,
        dropped,
        first_dropped,
    })
}

/// The kernel candidates fitted on the gated reservoir (all of them for `auto`, the one asked
/// for otherwise, none for `online`), each with its leave-one-out RMS on the reservoir.
fn kernel_candidates(
    estimator: EstimatorKind,
    gated: &[Sample],
    (min_px, max_px): (f64, f64),
    reference_cv: CvPoint,
    gp: &GpOptions,
) -> Result<(Vec<Candidate>, Vec<Fitted>), CalibrateError> {
    let scale = InputScale::POSITION_ONLY;
    let gp_options = GpOptions {
        fit_subsample: gp.fit_subsample.min(GP_HYPERFIT_AT_SCALE),
        max_exact: gp.max_exact.min(GP_EXACT_AT_SCALE),
        ..gp.clone()
    };
    let mut exact = ExactGrnn::from_samples(gated, scale, 1.0);
    let subsample = |c: Candidate| Candidate {
        parameters: format!("{};n_subsample={}", c.parameters, gated.len()),
        ..c
    };
    let kernel = match estimator {
        EstimatorKind::Auto => {
            let all = estimator_select::fit_candidates(&exact, gated, min_px, max_px, &gp_options)?
                .ok_or(CalibrateError::TooFewSamples(gated.len()))?;
            (
                all.selection
                    .candidates
                    .into_iter()
                    .map(subsample)
                    .collect(),
                all.fitted,
            )
        }
        EstimatorKind::Exact => {
            exact.set_sigma_px(reference_cv.sigma_px);
            let c = Candidate {
                name: "exact",
                loo_rms_px: reference_cv.loo_rms_px,
                parameters: format!("sigma_px={:.3}", reference_cv.sigma_px),
            };
            (vec![subsample(c)], vec![Box::new(exact) as Fitted])
        }
        EstimatorKind::LocalLinear => {
            let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
            let cv = cross_validate_local_linear(&exact, min_px, max_px, threads)
                .ok_or(CalibrateError::TooFewSamples(gated.len()))?;
            exact.set_sigma_px(cv.best.sigma_px);
            let c = Candidate {
                name: "local-linear",
                loo_rms_px: cv.best.loo_rms_px,
                parameters: format!("sigma_px={:.3}", cv.best.sigma_px),
            };
            (
                vec![subsample(c)],
                vec![Box::new(LocalLinearGrnn::new(exact)) as Fitted],
            )
        }
        EstimatorKind::Gp | EstimatorKind::GpTrend => {
            let (name, gp_options) = match estimator {
                EstimatorKind::GpTrend => ("gp-trend", gp_options.with_trend()),
                _ => ("gp", gp_options),
            };
            let gp = GaussianProcess::fit(gated, scale, &gp_options)?;
            let c = Candidate {
                name,
                loo_rms_px: gp.loo_rms_px(),
                parameters: gp_parameters(&gp),
            };
            (vec![subsample(c)], vec![Box::new(gp) as Fitted])
        }
        EstimatorKind::Online => (Vec::new(), Vec::new()),
        EstimatorKind::LatticeGp => return Err(ScaleError::NotStreamed("lattice-gp").into()),
    };
    Ok(kernel)
}

/// How `model merge` sets the merged model's sigma.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MergeSigma {
    /// The sigma of the input with the most samples, scaled by the bandwidth rate
    /// `(n_total / n_input)^(-1/(d+4))`, `d = 2` (eq 19's form).
    Rate,
    /// A fixed sigma, px.
    Fixed(f64),
}

/// A merge that cannot be done.
#[derive(Debug, Error)]
pub enum MergeError {
    #[error("model merge needs at least one input model")]
    NoInputs,
    #[error("{path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("{path} cannot be merged with {first}: {detail}; fit every file with the same layout (calibrate --lattice-step, the same detector)")]
    Layout {
        path: PathBuf,
        first: PathBuf,
        detail: String,
    },
}

/// What differs between two layouts, in words.
fn layout_difference(a: &OnlineGrnnConfig, b: &OnlineGrnnConfig) -> String {
    let mut parts = Vec::new();
    if a.detector != b.detector {
        parts.push(format!(
            "detector {} px {} deg vs {} px {} deg",
            a.detector.pixels, a.detector.fov_deg, b.detector.pixels, b.detector.fov_deg
        ));
    }
    if a.max_grid_step_px != b.max_grid_step_px {
        parts.push(format!(
            "lattice step {} px vs {} px",
            a.max_grid_step_px, b.max_grid_step_px
        ));
    }
    if a.scale != b.scale {
        parts.push("covariate scales differ".to_string());
    }
    if a.covariate_axes != b.covariate_axes {
        parts.push("covariate axes differ".to_string());
    }
    if parts.is_empty() {
        parts.push("layouts differ".to_string());
    }
    parts.join(", ")
}

/// Add N models of one layout (`stu-hil model merge`): accumulators add exactly, so the result
/// is the model of all their samples. Refuses, naming the difference, models whose layout
/// differs from the first's.
pub fn merge_models(inputs: &[PathBuf], sigma: MergeSigma) -> Result<OnlineGrnn, MergeError> {
    let read = |path: &PathBuf| -> Result<OnlineGrnn, MergeError> {
        let bytes = std::fs::read(path).map_err(|e| MergeError::Read {
            path: path.clone(),
            message: format!("cannot read: {e}"),
        })?;
        crate::checkpoint::decode(path, &bytes).map_err(|e| MergeError::Read {
            path: path.clone(),
            message: e.to_string(),
        })
    };
    let first_path = inputs.first().ok_or(MergeError::NoInputs)?;
    let mut merged = read(first_path)?;
    let mut largest = (merged.samples_learned(), merged.sigma_px());
    for path in &inputs[1..] {
        let model = read(path)?;
        if model.config() != merged.config() {
            return Err(MergeError::Layout {
                path: path.clone(),
                first: first_path.clone(),
                detail: layout_difference(merged.config(), model.config()),
            });
        }
        if model.samples_learned() > largest.0 {
            largest = (model.samples_learned(), model.sigma_px());
        }
        merged.merge(&model).map_err(|e| MergeError::Layout {
            path: path.clone(),
            first: first_path.clone(),
            detail: e.to_string(),
        })?;
    }
    let sigma_px = match sigma {
        MergeSigma::Fixed(s) => s,
        MergeSigma::Rate => {
            let ratio = merged.samples_learned() as f64 / largest.0.max(1) as f64;
            let d = merged.config().scale.dimension() as f64;
            (largest.1 * ratio.max(1.0).powf(-1.0 / (d + 4.0))).max(1.5 * merged.grid_step_px())
        }
    };
    merged.set_sigma_px(sigma_px);
    merged.refresh();
    Ok(merged)
}

/// The rows of `simulate-samples`, generated one at a time: the same draws, in the same order,
/// as [`crate::reproduce::generate_samples`] (positions from substream 1, noise from 2).
pub struct SimulatedSamples<'a> {
    field: &'a dyn DistortionField,
    half_px: f64,
    noise_px: f64,
    positions: SimRng,
    noise: SimRng,
    left: usize,
}

impl<'a> SimulatedSamples<'a> {
    pub fn new(
        field: &'a dyn DistortionField,
        detector: &Detector,
        count: usize,
        noise_px: f64,
        seed: u64,
    ) -> Self {
        Self {
            field,
            half_px: detector.half_extent_px(),
            noise_px,
            positions: SimRng::substream(seed, 1),
            noise: SimRng::substream(seed, 2),
            left: count,
        }
    }
}

impl Iterator for SimulatedSamples<'_> {
    type Item = Sample;

    fn next(&mut self) -> Option<Sample> {
        if self.left == 0 {
            return None;
        }
        self.left -= 1;
        let h = self.half_px;
        let p = Covariates::default();
        let (x, y) = (
            self.positions.uniform_in(-h, h),
            self.positions.uniform_in(-h, h),
        );
        let f = self.field.offset_px(x, y, &p);
        let meas = (
            x + f[0] + self.noise_px * self.noise.normal(),
            y + f[1] + self.noise_px * self.noise.normal(),
        );
        Some(Sample::from_positions(meas, (x, y), p))
    }
}

/// Write samples as a samples CSV through a buffered temporary file renamed into place (the
/// file appears whole or not at all; memory stays constant). Returns the rows written.
pub fn write_samples_csv(
    path: &Path,
    samples: impl Iterator<Item = Sample>,
) -> std::io::Result<usize> {
    let tmp = crate::atomic_file::temp_path(path)?;
    let result = (|| {
        let file = std::fs::File::create(&tmp)?;
        let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
        writeln!(out, "x_meas_px,y_meas_px,x_ref_px,y_ref_px")?;
        let mut rows = 0;
        for s in samples {
            writeln!(
                out,
                "{:.6},{:.6},{:.6},{:.6}",
                s.x_meas_px,
                s.y_meas_px,
                s.x_meas_px - s.error_px[0],
                s.y_meas_px - s.error_px[1]
            )?;
            rows += 1;
        }
        let file = out.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)?;
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::File::open(dir)?.sync_all()?;
        Ok(rows)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::distortion::{Shape, ShapeField};

    fn model_of(samples: &[Sample], step: f64, sigma: f64) -> OnlineGrnn {
        let mut m = OnlineGrnn::new(model_config(Detector::default(), step), sigma).unwrap();
        for s in samples {
            m.learn(s);
        }
        m.refresh();
        m
    }

    #[test]
    fn lattice_leave_one_out_equals_refitting_without_the_sample() {
        // Oracle: the bounded model rebuilt without sample i, asked at X_i.
        let d = Detector::default();
        let field = ShapeField::new(Shape::Paper, &d, 0.1);
        let samples: Vec<Sample> = SimulatedSamples::new(&field, &d, 600, 0.02, 5).collect();
        let (step, sigma) = (8.0, 14.0);
        let all = model_of(&samples, step, sigma);
        let lattice = LatticeLoo::new(&all).unwrap();
        let points: Vec<[f64; 4]> = samples
            .iter()
            .map(|s| [s.x_meas_px, s.y_meas_px, s.error_px[0], s.error_px[1]])
            .collect();
        let loo = lattice.leave_one_out(sigma, &points);
        let p = Covariates::default();
        let mut worst: f64 = 0.0;
        for i in (0..samples.len()).step_by(37) {
            let rest: Vec<Sample> = samples
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, s)| *s)
                .collect();
            let without = model_of(&rest, step, sigma);
            let want = without
                .estimate(samples[i].x_meas_px, samples[i].y_meas_px, &p)
                .unwrap();
            let got = loo[i].unwrap();
            worst = worst
                .max((want[0] - got[0]).abs())
                .max((want[1] - got[1]).abs());
        }
        // The model's refresh uses a fast exponential (relative error ~1e-13) and another
        // summation order: agreement to 1e-10 px.
        assert!(
            worst < 1e-10,
            "leave-one-out differs from refitting by {worst} px"
        );
    }

    #[test]
    fn simulated_stream_equals_the_in_memory_generator() {
        let d = Detector::default();
        let field = ShapeField::new(Shape::Radial, &d, 0.1);
        let want = crate::reproduce::generate_samples(&field, &d, 500, 0.02, 9);
        let got: Vec<Sample> = SimulatedSamples::new(&field, &d, 500, 0.02, 9).collect();
        assert_eq!(got, want);
    }

    #[test]
    fn reservoir_is_uniform() {
        // Each of 10 000 items lands in a 1 000-slot reservoir with probability 0.1: the
        // first and last thirds of the stream are kept about equally.
        let mut r = Reservoir::new(1000, 3);
        (0..10_000).for_each(|i| r.offer(i));
        let early = r.items.iter().filter(|i| **i < 3333).count();
        let late = r.items.iter().filter(|i| **i >= 6667).count();
        assert_eq!(r.items.len(), 1000);
        assert!(
            (early as i64 - late as i64).abs() < 100,
            "{early} vs {late}"
        );
    }

    #[test]
    fn lattice_step_follows_the_bandwidth_rate() {
        assert_eq!(lattice_step_for(1_000), 8.0);
        assert!((lattice_step_for(100_000) - 4.0).abs() < 1e-12);
        assert!((lattice_step_for(1_000_000) - 4.0 * 10f64.powf(-1.0 / 6.0)).abs() < 1e-12);
        assert_eq!(lattice_step_for(100_000_000), 2.0);
    }
}
