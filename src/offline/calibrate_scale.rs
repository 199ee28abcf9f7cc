//! `calibrate` at scale: a year of flight data, many files, more rows than memory.
//!
//! Above
//! [`ScaleOptions::stream_above`](crate::offline::calibrate_options::ScaleOptions::stream_above)
//! rows (default [`STREAM_ABOVE_ROWS`](crate::offline::calibrate_options::STREAM_ABOVE_ROWS)) the
//! samples are never held in memory; they are read twice as a stream:
//! 1. **Pass 1** validates every row (errors name `file:line`, as the in-memory reader does),
//!    counts them and keeps a uniform random reservoir of [`RESERVOIR`] samples. The reservoir
//!    is gated by the in-memory rules ([`crate::offline::calibrate`]: coarse rounds at 40 px, then
//!    the leave-one-out cut at the chosen sigma), and the kernel candidates of `--estimator auto`
//!    (exact GRNN, local-linear, GP, [`crate::estimators::select`]) are fitted on a random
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
//! **Lattice GP** (`lattice-gp`, with `auto` and `--estimator lattice-gp`; beyond the paper,
//! [`crate::estimators::lattice_gp`]): the GP posterior mean on the bounded model's own lattice
//! from its node statistics (count, sums, squares, summed over any covariate bins: position only),
//! with hyperparameters from the marginal likelihood on the kept rows binned at 8 px
//! ([`GP_HYPER_STEP_PX`]). The statistics are sums, so the held-out rows are subtracted from both
//! exactly and the GP is scored on them as the kernel candidates are; the one delivered is solved
//! on all the rows. Its cost is a few solves on a fixed lattice, whatever `n`.
//!
//! **Covariates** (eq 22: B-V, CCD and optics temperature as further inputs, scaled to px by
//! eq 16): the files' covariate columns are read on both passes (all files must carry the
//! same). A scale set to `auto` is chosen on the reservoir
//! ([`crate::estimators::covariate_scales`], as the in-memory path chooses it on its samples); the
//! kernel candidates use the scales; the bounded model carries covariate bins as the daemon's live
//! model does: nodes over the reservoir's range of each covariate with a positive scale, spaced by
//! the lattice step in scaled units (the kernel of eq 16 is isotropic there; [`streaming_layout`]).
//! The step follows the bandwidth rate in `d = 2 + covariates` dimensions, `4 px (10^5 /
//! n)^(1/(d+4))` ([`lattice_step_for_dimension`]); where the bins would take more than
//! [`COVARIATE_MODEL_BYTES`], step and spacing grow together until they fit, so memory stays
//! bounded (the sigma floor of 1.5 steps then rises). The exact leave-one-out above extends to the
//! bins ([`LatticeLoo`]). The exported grid is drawn at the covariates' medians over the gated
//! reservoir (a uniform sample of the rows; the in-memory path takes the medians of all its
//! samples).
//!
//! **S-curve** (`--s-curve`, [`crate::estimators::phase`]): the gated reservoir is backfitted as in
//! memory (phase term and smooth map alternated to convergence). Pass 2 then takes that phase
//! term `s0` out of every row (the smooth targets `e - s0(phi)` that the gate and the bounded
//! model see) and learns the phase term anew from every kept row's smooth residual against the
//! reference `e - m_ref(X)` (O(1) normal-equation accumulators), at the reference position's
//! phase: one more backfitting sweep, over all the rows. The smooth map cannot see a 1 px
//! period, so the two parts are nearly orthogonal and one sweep suffices (measured in
//! tests/calibrate_scale.rs against the injected series).
//!
//! `--save-model` writes the bounded model in the checkpoint format (with its covariate axes);
//! models of the same layout merge exactly ([`merge_models`]): the accumulators are sums over
//! samples.

use crate::estimators::covariate_scales::ChosenScales;
use crate::estimators::gp::{GaussianProcess, GpOptions};
use crate::estimators::grnn::exact::ExactGrnn;
use crate::estimators::grnn::online::{CovariateAxis, OnlineGrnn, OnlineGrnnConfig};
use crate::estimators::grnn::sigma::{cross_validate, cv_grid, CvPoint, CvResult};
use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::InputScale;
use crate::estimators::interface::Sample;
use crate::estimators::lattice_gp::{
    fit_hyper, noise_from_spread, LatticeGp, LatticeGpError, LatticeStats,
};
use crate::estimators::local_linear::{cross_validate_local_linear, LocalLinearGrnn};
use crate::estimators::phase::PhaseModel;
use crate::estimators::select::{self, gp_parameters, Candidate, Fitted, Selection};
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::DistortionField;
use crate::measurement::distortion::DistortionGrid;
use crate::offline::calibrate_options::{
    CalibrateError, CalibrateOptions, CalibrateReport, EstimatorKind, ProgressMode, ScaleError,
    SigmaChoice, StreamSummary, OUTLIER_MADS,
};
use crate::offline::samples::{
    gate_coarse, gate_once, loo_residuals, predict_query, read_query, read_samples, robust_spread,
    selection_path, SamplesFile,
};
use crate::support::atomic_file::write_atomic;
use crate::support::csvio::{CsvError, CsvStream};
use crate::support::rng::SimRng;
use std::io::{IsTerminal as _, Write as _};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use thiserror::Error;

/// Samples of the pass-1 reservoir (the kernel candidates and the gate's reference).
pub const RESERVOIR: usize = 6_000;
/// Samples of the gated reservoir the kernel candidates are fitted on (a random subset: the
/// local-linear leave-one-out search is the costliest part, O(n^2)).
pub const KERNEL_SUBSAMPLE: usize = 3_000;
/// Most samples of the GP's exact solve at scale.
pub const GP_EXACT_AT_SCALE: usize = 2_000;
/// Most samples of the GP's hyperparameter search at scale.
pub const GP_HYPERFIT_AT_SCALE: usize = 600;
/// Most rows the bounded model's leave-one-out error is averaged over (a uniform subsample:
/// every sigma is scored on the same rows, so their noise is common to the comparison; the
/// RMS itself is known to 0.1% there).
pub const LOO_EVAL_MAX: usize = 250_000;
/// The same with covariate bins (each row's leave-one-out then reads every bin).
pub const LOO_EVAL_MAX_COVARIATES: usize = 100_000;
/// Rows outside the reservoir on which every candidate is scored (the ranking).
pub const VALIDATION_ROWS: usize = 20_000;
/// Kernel tails below `exp(-45)` of the peak are left out of the lattice sums (as the bounded
/// model's refresh does).
const KERNEL_CUTOFF_EXPONENT: f64 = 45.0;
/// Lattice denominators below this count as "no data within reach".
const TINY_DENOMINATOR: f64 = 1e-250;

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
    COVARIATE_COLUMNS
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
    lattice_step_for_dimension(n, 2)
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

/// The covariate columns of a samples file, in the order of [`Covariates::as_array`].
const COVARIATE_COLUMNS: [&str; 3] = ["b_v", "ccd_temp_c", "optics_temp_c"];

/// What the streamed files carry besides the required columns.
#[derive(Debug, Clone, PartialEq, Default)]
struct Columns {
    /// Which of `b_v, ccd_temp_c, optics_temp_c` the files carry (all files alike).
    covariates: [bool; 3],
    /// Columns that calibration does not use.
    unused: Vec<String>,
}

/// Read every row of every file as a stream, calling `f` with each sample (with the covariates
/// the files carry; every file must carry the same ones, as [`read_all`] requires).
fn for_each_sample(
    files: &[PathBuf],
    detector: &Detector,
    progress: &mut Progress,
    stage: &str,
    mut f: impl FnMut(Sample, RowPlace),
) -> Result<Columns, CalibrateError> {
    let total: u64 = files
        .iter()
        .map(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
        .sum();
    let mut done_before = 0u64;
    let mut columns: Option<Columns> = None;
    let limit = detector.half_extent_px() + 1.0;
    for (index, path) in files.iter().enumerate() {
        let mut stream = CsvStream::open(path)?;
        let [xm, ym, xr, yr] =
            ["x_meas_px", "y_meas_px", "x_ref_px", "y_ref_px"].map(|c| stream.require_column(c));
        let (xm, ym, xr, yr) = (xm?, ym?, xr?, yr?);
        let cov = COVARIATE_COLUMNS.map(|c| stream.column(c));
        let present = cov.map(|c| c.is_some());
        let mut known = vec!["x_meas_px", "y_meas_px", "x_ref_px", "y_ref_px"];
        known.extend(COVARIATE_COLUMNS);
        let seen = columns.get_or_insert_with(|| Columns {
            covariates: present,
            unused: Vec::new(),
        });
        if seen.covariates != present {
            let names = |p: &[bool; 3]| covariate_names(p).join(",");
            return Err(ScaleError::CovariateMismatch {
                first: files[0].clone(),
                other: path.clone(),
                first_cols: names(&seen.covariates),
                other_cols: names(&present),
            }
            .into());
        }
        for c in stream.unknown_columns(&known) {
            if !seen.unused.contains(&c) {
                seen.unused.push(c);
            }
        }
        let mut rows = 0usize;
        while stream.next_row()? {
            let meas = (stream.number(xm)?, stream.number(ym)?);
            let reference = (stream.number(xr)?, stream.number(yr)?);
            if meas.0.abs() > limit || meas.1.abs() > limit {
                return Err(stream
                    .invalid(crate::offline::samples::off_detector_message(
                        detector, meas.0, meas.1,
                    ))
                    .into());
            }
            let mut p = [0.0; 3];
            for (slot, c) in p.iter_mut().zip(cov) {
                if let Some(c) = c {
                    *slot = stream.number(c)?;
                }
            }
            let covariates = Covariates {
                b_v: p[0],
                ccd_temp_c: p[1],
                optics_temp_c: p[2],
            };
            rows += 1;
            f(
                Sample::from_positions(meas, reference, covariates),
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
    Ok(columns.unwrap_or_default())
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
/// accumulators (the separable convolution of the model's refresh, with the exact exponential),
/// one spatial lattice per covariate bin.
///
/// With covariate bins (eq 22) a sample is also shared linearly between the bins `b` around
/// its covariates (weights `v_b`), and an estimate at covariates `p` sums the bins' lattices
/// weighted by the Gaussian of the scaled distance from `p` to each bin's centre, `G_b(p)`.
/// The sample's own term in the estimate at its own position and covariates is therefore
/// `s g e` in the numerator and `s g` in the denominator, with `s` the spatial factor of the
/// module docs and `g = sum_b v_b G_b(p)`; removing them is again exact and O(bins) per sample.
pub struct LatticeLoo {
    accumulators: Vec<[f64; 3]>,
    side: usize,
    origin_px: f64,
    step_px: f64,
    /// The model's covariate axes and scales (px per unit), for the bins' centres and weights.
    axes: [CovariateAxis; 3],
    scale: [f64; 3],
    bins: usize,
}

impl LatticeLoo {
    /// The lattice of a bounded model (with or without covariate bins).
    pub fn new(model: &OnlineGrnn) -> Option<Self> {
        let accumulators = model.accumulators();
        let (side, origin_px, step_px, bins) = model.lattice_geometry();
        if side < 2 || bins == 0 || bins * side * side != accumulators.len() {
            return None;
        }
        Some(Self {
            accumulators,
            side,
            origin_px,
            step_px,
            axes: model.config().covariate_axes,
            scale: model.config().scale.as_array(),
            bins,
        })
    }

    /// Kernel sums `[sum K A1, sum K A2, sum K B]` at every node of every bin for `sigma_px`.
    fn sums(&self, sigma_px: f64) -> Vec<[f64; 3]> {
        let side = self.side;
        let area = side * side;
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
            let mut out = vec![[0.0; 3]; area];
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
        let mut all = Vec::with_capacity(self.accumulators.len());
        for bin in self.accumulators.chunks(area) {
            let along_x = convolve(bin, side, 1);
            all.extend(convolve(&along_x, 1, side));
        }
        all
    }

    /// Cell and bilinear fraction along one axis (as the model splats).
    fn locate(&self, value_px: f64) -> (usize, f64) {
        let g = ((value_px - self.origin_px) / self.step_px).clamp(0.0, (self.side - 1) as f64);
        let lower = (g.floor() as usize).min(self.side - 2);
        (lower, g - lower as f64)
    }

    /// The kernel weight `G_b(p)` of every bin for covariates `p` at `sigma_px` (1 without bins).
    fn bin_weights(&self, p: &Covariates, sigma_px: f64, out: &mut Vec<f64>) {
        out.clear();
        if self.bins == 1 {
            out.push(1.0);
            return;
        }
        let values = p.as_array();
        for bin in 0..self.bins {
            let mut stride = self.bins;
            let mut exponent = 0.0;
            for (k, axis) in self.axes.iter().enumerate() {
                stride /= axis.nodes;
                if axis.nodes <= 1 {
                    continue;
                }
                let node = (bin / stride) % axis.nodes;
                let step = (axis.max - axis.min) / (axis.nodes - 1) as f64;
                let d = (values[k] - (axis.min + node as f64 * step)) * self.scale[k];
                exponent += d * d;
            }
            out.push((-exponent / (2.0 * sigma_px * sigma_px)).exp());
        }
    }

    /// The bins a sample is shared between and its linear weights there (as the model splats).
    fn sample_bins(&self, p: &Covariates) -> Vec<(usize, f64)> {
        let mut corners = vec![(0usize, 1.0f64)];
        let mut stride = self.bins;
        for (axis, value) in self.axes.iter().zip(p.as_array()) {
            stride /= axis.nodes;
            if axis.nodes <= 1 {
                continue;
            }
            let step = (axis.max - axis.min) / (axis.nodes - 1) as f64;
            let g = ((value - axis.min) / step).clamp(0.0, (axis.nodes - 1) as f64);
            let lower = (g.floor() as usize).min(axis.nodes - 2);
            let t = g - lower as f64;
            corners = corners
                .iter()
                .flat_map(|&(bin, w)| {
                    [
                        (bin + lower * stride, w * (1.0 - t)),
                        (bin + (lower + 1) * stride, w * t),
                    ]
                })
                .collect();
        }
        corners
    }

    /// The estimate at a learned sample's position and covariates without the sample's own
    /// contribution; `None` where no other data is within the kernel's reach.
    fn leave_one_out_at(
        &self,
        lattice: &[[f64; 3]],
        (sigma_px, k1): (f64, f64),
        sample: &Sample,
        weights: &mut Vec<f64>,
    ) -> Option<[f64; 2]> {
        let (ix, tx) = self.locate(sample.x_meas_px);
        let (iy, ty) = self.locate(sample.y_meas_px);
        let area = self.side * self.side;
        let base = iy * self.side + ix;
        // Corners (dx, dy) with their bilinear weights.
        let corners = [
            (0usize, 0usize, (1.0 - tx) * (1.0 - ty)),
            (1, 0, tx * (1.0 - ty)),
            (0, 1, (1.0 - tx) * ty),
            (1, 1, tx * ty),
        ];
        self.bin_weights(&sample.covariates, sigma_px, weights);
        let mut sums = [0.0; 3];
        for (bin, &g) in weights.iter().enumerate() {
            if g == 0.0 {
                continue;
            }
            for &(dx, dy, w) in &corners {
                let l = lattice[bin * area + base + dy * self.side + dx];
                sums[0] += g * w * l[0];
                sums[1] += g * w * l[1];
                sums[2] += g * w * l[2];
            }
        }
        // The sample's own weight: sum over corner pairs of w_a w_b K(c_a - c_b), where the
        // kernel between corners one step apart is k1 and diagonal ones k1^2, times its
        // bins' covariate weights.
        let mut spatial = 0.0;
        for &(ax, ay, wa) in &corners {
            for &(bx, by, wb) in &corners {
                let steps = ax.abs_diff(bx) + ay.abs_diff(by);
                spatial += wa * wb * k1.powi(steps as i32);
            }
        }
        let covariate: f64 = if self.bins == 1 {
            1.0
        } else {
            self.sample_bins(&sample.covariates)
                .iter()
                .map(|&(bin, v)| v * weights[bin])
                .sum()
        };
        let own = spatial * covariate;
        let e = sample.error_px;
        // What is left once the sample's own weight is removed; a remainder at rounding level
        // means no other sample is within reach.
        let left = sums[2] - own;
        if !(sums[2] > TINY_DENOMINATOR && left > 1e-12 * sums[2]) {
            return None;
        }
        Some([(sums[0] - own * e[0]) / left, (sums[1] - own * e[1]) / left])
    }

    /// Leave-one-out estimates `Y_hat_(-i)(X_i)` at `sigma_px` for samples that the model
    /// learned; `None` for a sample with no other data within reach.
    pub fn leave_one_out(&self, sigma_px: f64, samples: &[Sample]) -> Vec<Option<[f64; 2]>> {
        let lattice = self.sums(sigma_px);
        let k1 = (-self.step_px * self.step_px / (2.0 * sigma_px * sigma_px)).exp();
        let mut weights = Vec::with_capacity(self.bins);
        samples
            .iter()
            .map(|s| self.leave_one_out_at(&lattice, (sigma_px, k1), s, &mut weights))
            .collect()
    }

    /// Leave-one-out RMS over samples and both axes (samples without other data in reach are
    /// left out, as they carry no evidence); `None` if none is left.
    pub fn loo_rms(&self, sigma_px: f64, samples: &[Sample]) -> Option<f64> {
        let (mut sum, mut count) = (0.0, 0usize);
        for (s, loo) in samples.iter().zip(self.leave_one_out(sigma_px, samples)) {
            if let Some(l) = loo {
                sum += (s.error_px[0] - l[0]).powi(2) + (s.error_px[1] - l[1]).powi(2);
                count += 2;
            }
        }
        (count > 0).then(|| (sum / count as f64).sqrt())
    }
}

/// The bounded model's sigma by exact leave-one-out over `grid` (values below 1.5 lattice
/// steps left out, at least the largest kept).
fn online_cv(model: &OnlineGrnn, grid: &[f64], eval: &[Sample]) -> Option<CvResult> {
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
fn held_out_rms(estimator: &dyn ErrorEstimator, rows: &[Sample]) -> Option<f64> {
    let (mut sum, mut count) = (0.0, 0usize);
    for r in rows {
        if let Some(e) = estimator.estimate(r.x_meas_px, r.y_meas_px, &r.covariates) {
            sum += (r.error_px[0] - e[0]).powi(2) + (r.error_px[1] - e[1]).powi(2);
            count += 2;
        }
    }
    (count > 0).then(|| (sum / count as f64).sqrt())
}

/// Serialise the bounded model for `--save-model` (the checkpoint format).
fn model_bytes(model: &OnlineGrnn) -> Vec<u8> {
    crate::estimators::checkpoint::encode(model)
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

/// Most bytes of the bounded model's storage when it carries covariate bins (the memory bound
/// of [`streaming_layout`]).
pub const COVARIATE_MODEL_BYTES: usize = 128 << 20;
/// Most nodes along one covariate (the bounded model's limit).
const MAX_COVARIATE_NODES: usize = 64;
/// Lattice step of the node statistics the lattice GP's hyperparameters are fitted on, px (the
/// daemon's lattice: a few samples per node already at 10^5 rows).
pub const GP_HYPER_STEP_PX: f64 = 8.0;

/// The lattice step for `n` rows in `d` input dimensions (2 plus the covariates used):
/// `4 px (10^5 / n)^(1/(d+4))` within 2..8 px, the bandwidth rate of eq 19's form.
pub fn lattice_step_for_dimension(n: usize, d: usize) -> f64 {
    (4.0 * (1e5 / n.max(1) as f64).powf(1.0 / (d as f64 + 4.0))).clamp(2.0, 8.0)
}

/// The bounded model's layout on the streaming path: `step_px` on the focal plane and, along
/// each covariate with a positive scale and a spread (`ranges`: min and max of its values),
/// nodes over the range spaced by the same step in scaled units (eq 16: the kernel is
/// isotropic there), at most 64. Where that would take more than [`COVARIATE_MODEL_BYTES`],
/// step and spacing grow together (10% at a time) until it fits. Position only when no
/// covariate takes part.
pub fn streaming_layout(
    detector: Detector,
    step_px: f64,
    scale: InputScale,
    ranges: [(f64, f64); 3],
) -> OnlineGrnnConfig {
    let scales = scale.as_array();
    let active: [bool; 3] = std::array::from_fn(|k| scales[k] > 0.0 && ranges[k].1 > ranges[k].0);
    let mut step = step_px;
    loop {
        let mut config = model_config(detector, step);
        config.scale = InputScale {
            b_v_px_per_mag: if active[0] { scales[0] } else { 0.0 },
            ccd_px_per_c: if active[1] { scales[1] } else { 0.0 },
            optics_px_per_c: if active[2] { scales[2] } else { 0.0 },
        };
        for k in (0..3).filter(|&k| active[k]) {
            let (min, max) = ranges[k];
            let span_px = (max - min) * scales[k];
            let nodes = ((span_px / step).ceil() as usize + 1).clamp(2, MAX_COVARIATE_NODES);
            config.covariate_axes[k] = CovariateAxis { min, max, nodes };
        }
        if config.memory_bytes() <= COVARIATE_MODEL_BYTES
            || step >= f64::from(detector.pixels) / 2.0
        {
            return config;
        }
        step *= 1.1;
    }
}

/// Min and max of each covariate over samples (`(0, 0)` for one that is absent).
fn covariate_ranges(samples: &[Sample], present: &[bool; 3]) -> [(f64, f64); 3] {
    std::array::from_fn(|k| {
        if !present[k] {
            return (0.0, 0.0);
        }
        let values = samples.iter().map(|s| s.covariates.as_array()[k]);
        let min = values.clone().fold(f64::INFINITY, f64::min);
        let max = values.fold(f64::NEG_INFINITY, f64::max);
        if min.is_finite() && max.is_finite() {
            (min, max)
        } else {
            (0.0, 0.0)
        }
    })
}

/// The streaming calibration (module docs): two passes, the candidates ranked, outputs written.
pub fn run_streaming(
    options: &CalibrateOptions,
    files: &[PathBuf],
    mut warn: impl FnMut(&str),
) -> Result<CalibrateReport, CalibrateError> {
    let mut stream = Stream {
        options,
        files,
        progress: Progress::new(options.large.progress),
        sigma_range: match options.sigma {
            SigmaChoice::Fixed(s) => (s, s),
            SigmaChoice::Auto { min_px, max_px } => (min_px, max_px),
        },
    };
    if let SigmaChoice::Fixed(s) = options.sigma {
        if !(s.is_finite() && s > 0.0) {
            return Err(CalibrateError::Sigma(s));
        }
    }
    let pass_one = stream.pass_one()?;
    if !pass_one.columns.unused.is_empty() {
        warn(&format!(
            "ignoring columns {}",
            pass_one.columns.unused.join(",")
        ));
    }
    let present = pass_one.columns.covariates;
    let covariates_used = covariate_names(&present);
    let (scale, covariate_scales) = reservoir_scales(options, &present, &pass_one.reservoir);
    if options.estimator == EstimatorKind::LatticeGp && scale.uses_covariates() {
        warn(
            "--estimator lattice-gp models position only; the covariate columns are not used by it",
        );
    }
    let sample_count = pass_one.reservoir.len();
    let reference = stream.reference(pass_one.reservoir, scale, &present, pass_one.rows)?;
    let config = reference.config;
    let step = config.max_grid_step_px;
    let subset = kernel_subset(&reference.gated);
    let setup = pass_two_setup(options, &reference, &pass_one.in_reservoir);
    let (pass, online, candidates, fitted) =
        stream.pass_two_and_kernels(&setup, &subset, scale, reference.best)?;
    let rows = pass_one.rows;
    if pass.dropped > 0 {
        let places: Vec<String> = pass
            .first_dropped
            .iter()
            .map(|p| format!("{}:{}", files[p.file].display(), p.line))
            .collect();
        warn(&format!(
            "the outlier gate dropped {} of {rows} rows (residual beyond {OUTLIER_MADS} robust sigmas of the reference fit; first: {})",
            pass.dropped,
            places.join(", ")
        ));
    }
    stream.progress.finish();
    let dropped = pass.dropped;
    let eval_rows = pass.eval.len();
    let covariate_nodes = config.covariate_axes.map(|a| a.nodes);
    let ranked = stream.rank(
        pass.model,
        &pass.validation,
        eval_rows,
        pass.gp_hyper_stats,
        &online,
        (candidates, fitted),
    )?;
    let s_curve = full_backfit(pass.phase, reference.phase);
    let sigma_px = if ranked.selection.chosen().name == "online" {
        online.best.sigma_px
    } else {
        reference.sigma_px
    };
    // Every output built first, then written. A grid is a 2-D map: with covariates it is
    // drawn at their medians over the (gated) reservoir, a uniform sample of the rows.
    let grid_covariates = crate::offline::samples::median_covariates(&reference.gated, &present);
    let grid = options.export_grid.as_ref().map(|path| {
        (
            path,
            export_grid(
                options,
                ranked.estimator.as_ref(),
                &subset,
                scale,
                &grid_covariates,
            ),
        )
    });
    let predictions = match (&pass_one.query, &options.predictions) {
        (Some(query), Some(out)) => Some((
            out,
            query_predictions(query, ranked.estimator.as_ref(), s_curve.as_ref()),
        )),
        _ => None,
    };
    let mut report = CalibrateReport {
        samples: rows as usize - dropped as usize,
        rows_dropped: (dropped as usize, 0),
        sigma_px,
        cv: matches!(options.sigma, SigmaChoice::Auto { .. }).then_some(online),
        covariates_used,
        ignored_columns: pass_one.columns.unused,
        grid_nodes: None,
        grid_covariates,
        predictions_written: None,
        selection: Some(ranked.selection),
        selection_file: None,
        covariate_scales,
        s_curve,
        stream: Some(StreamSummary {
            rows,
            dropped,
            reservoir: sample_count,
            reservoir_dropped: reference.reservoir_dropped,
            lattice_step_px: step,
            loo_rows: eval_rows,
            covariate_nodes,
        }),
    };
    write_outputs(options, &mut report, grid, predictions, ranked.model_file)?;
    Ok(report)
}

/// What every step of the streaming calibration reads: the options, the files, the progress
/// line, and the sigma range searched.
struct Stream<'a> {
    options: &'a CalibrateOptions,
    files: &'a [PathBuf],
    progress: Progress,
    /// Least and most sigma of the leave-one-out search (one value for a fixed sigma), px.
    sigma_range: (f64, f64),
}

/// What pass 1 keeps: the row count, a uniform reservoir of the samples with their row
/// indices (sorted), the columns the files carry, and the query file read up front.
struct PassOne {
    rows: u64,
    in_reservoir: Vec<u64>,
    reservoir: Vec<Sample>,
    columns: Columns,
    query: Option<crate::offline::samples::Query>,
}

/// The gated reservoir and what pass 2 is gated against and laid out by.
struct Reference {
    /// The gated reservoir (its phase term taken out with `--s-curve`).
    gated: Vec<Sample>,
    /// Reservoir samples the gate dropped.
    reservoir_dropped: usize,
    /// The exact GRNN's leave-one-out optimum on the gated reservoir.
    best: CvPoint,
    /// Its sigma, px.
    sigma_px: f64,
    /// The reservoir's backfitted phase term (`--s-curve`).
    phase: Option<crate::estimators::phase::Backfit>,
    /// Residual median and robust sigma per axis of the reservoir's leave-one-out residuals.
    spread: [(f64, f64); 2],
    /// The bounded model's layout.
    config: OnlineGrnnConfig,
    /// The gate's reference model, learned on the gated reservoir.
    model: OnlineGrnn,
}

/// The ranked candidates: the table, the estimator chosen, and the bounded model's bytes when
/// `--save-model` asks for them.
struct Ranked {
    selection: Selection,
    estimator: Fitted,
    model_file: Option<Vec<u8>>,
}

impl Stream<'_> {
    /// Pass 1 (module docs): every row checked and counted, a uniform reservoir kept. Every
    /// input is checked before the fit: a bad query file fails in seconds.
    fn pass_one(&mut self) -> Result<PassOne, CalibrateError> {
        let mut reservoir = Reservoir::new(RESERVOIR, 0x5CA1E);
        let columns = for_each_sample(
            self.files,
            &self.options.detector,
            &mut self.progress,
            "pass 1/2: read, check",
            |s, _| reservoir.offer((reservoir.seen, s)),
        )?;
        let query = match &self.options.query {
            Some(path) => Some(read_query(
                path,
                &self.options.detector,
                &columns.covariates,
            )?),
            None => None,
        };
        let rows = reservoir.seen;
        let mut in_reservoir: Vec<u64> = reservoir.items.iter().map(|(i, _)| *i).collect();
        in_reservoir.sort_unstable();
        let reservoir = reservoir.items.into_iter().map(|(_, s)| s).collect();
        Ok(PassOne {
            rows,
            in_reservoir,
            reservoir,
            columns,
            query,
        })
    }

    /// The reservoir gated as the in-memory path gates, its `--s-curve` backfit, the bounded
    /// model's layout for `rows` rows, and the gate's reference model.
    fn reference(
        &self,
        reservoir: Vec<Sample>,
        scale: InputScale,
        present: &[bool; 3],
        rows: u64,
    ) -> Result<Reference, CalibrateError> {
        let options = self.options;
        let (min_px, max_px) = self.sigma_range;
        let sample_count = reservoir.len();
        let gated = gate_coarse(reservoir, scale);
        let first = ExactGrnn::from_samples(&gated, scale, 1.0);
        let reference_cv = cross_validate(&first, min_px, max_px)
            .ok_or(CalibrateError::TooFewSamples(gated.len()))?;
        let gated = gate_once(gated, scale, reference_cv.best.sigma_px);
        let reservoir_dropped = sample_count - gated.len();
        let reference_sigma = reference_cv.best.sigma_px;
        // `--s-curve`: backfit on the reservoir first (as in memory); pass 2 then takes the
        // reservoir's phase term out of every row for the smooth map and learns the phase term
        // anew from every row's smooth residual (module docs).
        let (phase, gated) = match options.s_curve_harmonics {
            Some(h) => {
                let (fit, adjusted) = crate::estimators::phase::backfit_samples(
                    &gated,
                    scale,
                    reference_sigma,
                    h,
                    &options.detector,
                )
                .map_err(|e| CalibrateError::SCurve(e.to_string()))?;
                (Some(fit), adjusted)
            }
            None => (None, gated),
        };
        let spread = robust_spread(&loo_residuals(&gated, scale, reference_sigma));
        let ranges = covariate_ranges(&gated, present);
        let step = checked_step(
            options,
            lattice_step_for_dimension(rows as usize, scale.dimension()),
        )?;
        let config = streaming_layout(options.detector, step, scale, ranges);
        let step = config.max_grid_step_px;
        // The gate's reference: the same layout, or with covariate bins one whose step is its
        // own sigma's floor (it only gates, at the reservoir's sigma; fewer bins to read per
        // row).
        let reference_config = if scale.uses_covariates() {
            let coarse = step.max(8.0).max(reference_sigma / 1.5);
            streaming_layout(options.detector, coarse, scale, ranges)
        } else {
            config
        };
        let mut model = OnlineGrnn::new(
            reference_config,
            reference_sigma.max(1.5 * reference_config.max_grid_step_px),
        )?;
        for s in &gated {
            model.learn(s);
        }
        model.refresh();
        Ok(Reference {
            gated,
            reservoir_dropped,
            best: reference_cv.best,
            sigma_px: reference_sigma,
            phase,
            spread,
            config,
            model,
        })
    }

    /// Pass 2 (every row gated against the reference, the kept ones learned, then the bounded
    /// model's sigma by exact leave-one-out), while a second thread fits the kernel candidates
    /// on `subset` of the gated reservoir.
    fn pass_two_and_kernels(
        &mut self,
        setup: &PassTwoSetup,
        subset: &[Sample],
        scale: InputScale,
        reference_best: CvPoint,
    ) -> Result<(PassTwo, CvResult, Vec<Candidate>, Vec<Fitted>), CalibrateError> {
        let Self {
            options,
            files,
            progress,
            sigma_range: (min_px, max_px),
        } = self;
        let (min_px, max_px) = (*min_px, *max_px);
        let (kernel, pass2) = std::thread::scope(|scope| {
            let kernel = scope.spawn(|| {
                kernel_candidates(
                    options.estimator,
                    subset,
                    scale,
                    (min_px, max_px),
                    reference_best,
                    &options.gp,
                )
            });
            let pass2 = pass_two(files, options, progress, setup).and_then(|mut pass| {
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
        let (pass, online) = pass2?;
        let (candidates, fitted) = kernel.map_err(|_| ScaleError::CandidateThread)??;
        if pass.model.samples_learned() == 0 {
            return Err(ScaleError::NothingKept.into());
        }
        Ok((pass, online, candidates, fitted))
    }

    /// The ranking: every candidate scored on the same rows, which the kernel candidates never
    /// saw (held out of the reservoir) and from which the bounded model leaves each row out;
    /// the lattice GP on the bounded model's node statistics joins them, and the best is
    /// chosen.
    fn rank(
        &mut self,
        model: OnlineGrnn,
        held_out: &[Sample],
        eval_rows: usize,
        gp_hyper_stats: Option<LatticeStats>,
        online: &CvResult,
        (mut candidates, mut fitted): (Vec<Candidate>, Vec<Fitted>),
    ) -> Result<Ranked, CalibrateError> {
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
        let covariate_nodes = model.config().covariate_axes.map(|a| a.nodes);
        let online_candidate = Candidate {
            name: "online",
            loo_rms_px: online_scored,
            parameters: format!(
                "sigma_px={:.3};step_px={:.3};n={};n_loo={};covariate_nodes={}x{}x{};loo_on_all_px={:.6};scored_on={}",
                online.best.sigma_px,
                model.grid_step_px(),
                model.samples_learned(),
                eval_rows,
                covariate_nodes[0],
                covariate_nodes[1],
                covariate_nodes[2],
                online.best.loo_rms_px,
                held_out.len()
            ),
        };
        // The lattice GP on the bounded model's node statistics (all kept rows), scored on the
        // same rows held out of its statistics (subtracted exactly: they are sums).
        if let Some(coarse) = &gp_hyper_stats {
            self.progress.update("lattice GP", 0, 1, "");
            let (candidate, gp) =
                lattice_gp_candidate(&model, coarse, held_out, &self.options.detector)?;
            candidates.push(candidate);
            fitted.push(Box::new(gp));
        }
        candidates.push(online_candidate);
        let model_file = self
            .options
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
        let estimator = fitted.swap_remove(chosen);
        Ok(Ranked {
            selection: Selection { candidates, chosen },
            estimator,
            model_file,
        })
    }
}

/// The covariate scales: only covariates the samples carry take part, and `auto` scales are
/// chosen on the reservoir, as the in-memory path chooses them on all its samples.
fn reservoir_scales(
    options: &CalibrateOptions,
    present: &[bool; 3],
    reservoir: &[Sample],
) -> (InputScale, Option<ChosenScales>) {
    let full = options.scale.as_array();
    let scale = InputScale {
        b_v_px_per_mag: if present[0] { full[0] } else { 0.0 },
        ccd_px_per_c: if present[1] { full[1] } else { 0.0 },
        optics_px_per_c: if present[2] { full[2] } else { 0.0 },
    };
    let covariate_scales = crate::offline::samples::choose_for_calibrate(
        reservoir,
        scale,
        options.scale_auto,
        options.sigma,
    );
    (
        covariate_scales.map_or(scale, |c| c.scale),
        covariate_scales,
    )
}

/// A uniform random subset of at most [`KERNEL_SUBSAMPLE`] of the gated reservoir, for the
/// kernel candidates.
fn kernel_subset(gated: &[Sample]) -> Vec<Sample> {
    let mut subset = gated.to_vec();
    let mut shuffle = SimRng::new(0x5B5E7);
    for i in (1..subset.len()).rev() {
        subset.swap(i, shuffle.below(i as u64 + 1) as usize);
    }
    subset.truncate(KERNEL_SUBSAMPLE);
    subset
}

/// What pass 2 reads by: the bounded model's layout and sigma, the reference and its residual
/// spread, the reservoir's rows and phase term, and what to collect on the way.
fn pass_two_setup<'a>(
    options: &CalibrateOptions,
    reference: &'a Reference,
    in_reservoir: &'a [u64],
) -> PassTwoSetup<'a> {
    let config = reference.config;
    PassTwoSetup {
        config,
        sigma_px: reference.sigma_px.max(1.5 * config.max_grid_step_px),
        reference: &reference.model,
        spread: reference.spread,
        in_reservoir,
        reservoir_phase: reference.phase.as_ref().map(|f| &f.model),
        harmonics: options.s_curve_harmonics,
        gp_hyper_stats: matches!(
            options.estimator,
            EstimatorKind::Auto | EstimatorKind::LatticeGp
        ),
        eval_max: if config.covariate_axes.iter().any(|a| a.nodes > 1) {
            LOO_EVAL_MAX_COVARIATES
        } else {
            LOO_EVAL_MAX
        },
    }
}

/// The phase term from every kept row, reported as the in-memory backfit is (one sweep more
/// than the reservoir's).
fn full_backfit(
    phase: Option<PhaseModel>,
    reservoir_phase: Option<crate::estimators::phase::Backfit>,
) -> Option<crate::estimators::phase::Backfit> {
    match (phase, reservoir_phase) {
        (Some(mut model), Some(first)) => {
            model.refit();
            Some(crate::estimators::phase::Backfit {
                model,
                smooth_targets: Vec::new(),
                sweeps: first.sweeps + 1,
                converged: first.converged,
            })
        }
        _ => None,
    }
}

/// The exported grid of `estimator` at the covariates `p`, with each node's uncertainty: the
/// bounded model's from its own sums (all the rows), a kernel candidate's from the reservoir
/// `subset` it is fitted on.
fn export_grid(
    options: &CalibrateOptions,
    estimator: &(dyn ErrorEstimator + Send + Sync),
    subset: &[Sample],
    scale: InputScale,
    p: &Covariates,
) -> DistortionGrid {
    let grid = DistortionGrid::sample(&options.detector, options.grid_step_px, |x, y| {
        estimator.estimate(x, y, p).unwrap_or([0.0, 0.0])
    });
    match (estimator as &dyn std::any::Any).downcast_ref::<OnlineGrnn>() {
        Some(bounded) => {
            crate::estimators::uncertainty::attach_bounded(&grid, bounded, p, true).unwrap_or(grid)
        }
        None => crate::estimators::uncertainty::attach(grid, estimator, subset, scale, p),
    }
}

/// The query file's predictions (text and rows written), with the phase term added when one
/// is learned.
pub(crate) fn query_predictions(
    query: &crate::offline::samples::Query,
    estimator: &dyn ErrorEstimator,
    s_curve: Option<&crate::estimators::phase::Backfit>,
) -> (String, usize) {
    match s_curve {
        Some(fit) => predict_query(query, |x, y, p| {
            crate::estimators::phase::estimate_with_smooth(estimator, &fit.model, x, y, p)
        }),
        None => predict_query(query, |x, y, p| estimator.estimate(x, y, p)),
    }
}

/// Write the outputs asked for (grid with its selection table and S-curve, predictions, the
/// bounded model) and note in `report` what is written.
pub(crate) fn write_outputs(
    options: &CalibrateOptions,
    report: &mut CalibrateReport,
    grid: Option<(&PathBuf, DistortionGrid)>,
    predictions: Option<(&PathBuf, (String, usize))>,
    model_file: Option<Vec<u8>>,
) -> Result<(), CalibrateError> {
    let write = |path: &Path, bytes: &[u8]| {
        write_atomic(path, bytes).map_err(|source| CalibrateError::Write {
            path: path.to_path_buf(),
            source,
        })
    };
    if let Some((path, grid)) = grid {
        write(path, grid.to_csv().as_bytes())?;
        if let Some(selection) = &report.selection {
            let side = selection_path(path);
            write(&side, selection.to_csv().as_bytes())?;
            report.selection_file = Some(side);
        }
        if let Some(fit) = &report.s_curve {
            write(
                &crate::estimators::phase::s_curve_path(path),
                fit.model.to_csv().as_bytes(),
            )?;
        }
        let (nx, ny) = grid.dimensions();
        report.grid_nodes = Some(nx * ny);
    }
    if let Some((path, (text, written))) = predictions {
        write(path, text.as_bytes())?;
        report.predictions_written = Some(written);
    }
    write_model(options, model_file)
}

/// The lattice GP candidate ([`LatticeGp`], beyond the paper): hyperparameters from the
/// marginal likelihood on `coarse` (the kept rows binned at [`GP_HYPER_STEP_PX`], the noise
/// from the within-node spread), the posterior mean solved on the bounded model's own lattice
/// from its node statistics summed over the covariate bins (position only). Scored on
/// `held_out` with those rows subtracted from both sets of statistics; the GP delivered is then
/// solved on all of them. Cost: a few solves on a fixed lattice, whatever the rows.
fn lattice_gp_candidate(
    model: &OnlineGrnn,
    coarse: &LatticeStats,
    held_out: &[Sample],
    detector: &Detector,
) -> Result<(Candidate, LatticeGp), CalibrateError> {
    let (side, _, _, bins) = model.lattice_geometry();
    let mut all = LatticeStats::new(detector, model.config().max_grid_step_px)?;
    let area = side * side;
    if all.side != side {
        return Err(LatticeGpError::Geometry {
            side: all.side,
            step_px: all.step_px,
        }
        .into());
    }
    let stats = model.node_stats();
    for bin in 0..bins {
        for k in 0..area {
            let n = &stats[bin * area + k];
            all.counts[k] += n.s0;
            for a in 0..2 {
                all.sums[k][a] += n.e[a];
                all.sum_squares[k][a] += n.q[a];
            }
        }
    }
    all.samples = model.samples_learned() as usize;
    let (mut coarse_rest, mut rest) = (coarse.clone(), all.clone());
    for s in held_out {
        coarse_rest.subtract(s);
        rest.subtract(s);
    }
    let noise = noise_from_spread(
        &coarse_rest.counts,
        &coarse_rest.sums,
        &coarse_rest.sum_squares,
    );
    let hyper = fit_hyper(
        coarse_rest.side,
        coarse_rest.step_px,
        &coarse_rest.counts,
        &coarse_rest.sums,
        noise,
    )?
    .hyper;
    let scored = held_out_rms(&LatticeGp::fit(&rest, Some(hyper))?, held_out);
    let gp = LatticeGp::fit(&all, Some(hyper))?;
    let h = gp.hyper();
    let candidate = Candidate {
        name: "lattice-gp",
        loo_rms_px: scored.unwrap_or(f64::INFINITY),
        parameters: format!(
            "length_px={:.3};signal_sd_x_px={:.5};signal_sd_y_px={:.5};noise_sd_x_px={:.5};noise_sd_y_px={:.5};step_px={:.3};hyper_step_px={:.3};noise_from_spread={};n={};scored_on={}",
            h.length_px,
            h.signal_var_px2[0].sqrt(),
            h.signal_var_px2[1].sqrt(),
            h.noise_var_px2[0].sqrt(),
            h.noise_var_px2[1].sqrt(),
            all.step_px,
            coarse.step_px,
            noise.is_some(),
            all.samples,
            held_out.len()
        ),
    };
    Ok((candidate, gp))
}

/// What pass 2 needs: the model's layout and starting sigma, the gate (reference and residual
/// spread), which rows are in the reservoir, the reservoir's phase term (`--s-curve`) and
/// what else to accumulate.
struct PassTwoSetup<'a> {
    config: OnlineGrnnConfig,
    sigma_px: f64,
    reference: &'a OnlineGrnn,
    /// Residual median and robust sigma per axis.
    spread: [(f64, f64); 2],
    in_reservoir: &'a [u64],
    /// The reservoir's backfitted phase term, taken out of every row for the smooth map.
    reservoir_phase: Option<&'a PhaseModel>,
    /// `--s-curve` harmonics: the phase term learned from every row's smooth residual.
    harmonics: Option<usize>,
    /// Whether to bin the kept rows at [`GP_HYPER_STEP_PX`] for the lattice GP.
    gp_hyper_stats: bool,
    /// Most rows of the bounded model's leave-one-out.
    eval_max: usize,
}

/// What pass 2 gives: the bounded model of the kept rows, the rows its leave-one-out runs over,
/// the held-out rows every candidate is scored on, the gate's count, and the phase term and
/// lattice-GP statistics when asked for.
struct PassTwo {
    model: OnlineGrnn,
    eval: Vec<Sample>,
    validation: Vec<Sample>,
    dropped: u64,
    first_dropped: Vec<RowPlace>,
    phase: Option<PhaseModel>,
    gp_hyper_stats: Option<LatticeStats>,
}

/// Pass 2 (module docs): every row gated against the reference, the kept ones learned. With a
/// reservoir phase term `s0`, a row's smooth target is `e - s0(phi(x_ref))` (what the gate and
/// the smooth model see) and the phase term learns `e - m_ref(X)`, the reference's smooth
/// residual, at the reference position's phase.
fn pass_two(
    files: &[PathBuf],
    options: &CalibrateOptions,
    progress: &mut Progress,
    setup: &PassTwoSetup,
) -> Result<PassTwo, CalibrateError> {
    let mut model = OnlineGrnn::new(setup.config, setup.sigma_px)?;
    let mut phase = setup
        .harmonics
        .map(PhaseModel::new)
        .transpose()
        .map_err(|e| CalibrateError::SCurve(e.to_string()))?;
    let mut gp_hyper_stats = if setup.gp_hyper_stats {
        Some(LatticeStats::new(&options.detector, GP_HYPER_STEP_PX)?)
    } else {
        None
    };
    let mut eval = Reservoir::new(setup.eval_max, 0xE7A1);
    let mut validation = Reservoir::new(VALIDATION_ROWS, 0x7A11D);
    let mut row = 0u64;
    let mut dropped = 0u64;
    let mut first_dropped: Vec<RowPlace> = Vec::new();
    for_each_sample(
        files,
        &options.detector,
        progress,
        "pass 2/2: gate, accumulate",
        |mut s, place| {
            let raw = s.error_px;
            let truth_side = (s.x_meas_px - raw[0], s.y_meas_px - raw[1]);
            if let Some(s0) = setup.reservoir_phase {
                let c = s0.estimate(truth_side.0, truth_side.1);
                s.error_px = [raw[0] - c[0], raw[1] - c[1]];
            }
            let fit = setup
                .reference
                .estimate(s.x_meas_px, s.y_meas_px, &s.covariates)
                .unwrap_or([0.0, 0.0]);
            let out = (0..2).any(|k| {
                let (median, sigma) = setup.spread[k];
                sigma > 0.0 && ((s.error_px[k] - fit[k]) - median).abs() > OUTLIER_MADS * sigma
            });
            if out {
                dropped += 1;
                if first_dropped.len() < 5 {
                    first_dropped.push(place);
                }
            } else {
                model.learn(&s);
                if let Some(phase) = &mut phase {
                    phase.learn(
                        truth_side.0,
                        truth_side.1,
                        [raw[0] - fit[0], raw[1] - fit[1]],
                    );
                }
                if let Some(stats) = &mut gp_hyper_stats {
                    stats.add(&s);
                }
                eval.offer(s);
                if setup.in_reservoir.binary_search(&row).is_err() {
                    validation.offer(s);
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
        phase,
        gp_hyper_stats,
    })
}

/// The kernel candidates fitted on the gated reservoir (all of them for `auto`, the one asked
/// for otherwise, none for `online` and `lattice-gp`), each with its leave-one-out RMS on the
/// reservoir, in the input space of `scale` (eq 16, 22).
fn kernel_candidates(
    estimator: EstimatorKind,
    gated: &[Sample],
    scale: InputScale,
    (min_px, max_px): (f64, f64),
    reference_cv: CvPoint,
    gp: &GpOptions,
) -> Result<(Vec<Candidate>, Vec<Fitted>), CalibrateError> {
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
            let all = select::fit_candidates(&exact, gated, min_px, max_px, &gp_options)?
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
        EstimatorKind::Online | EstimatorKind::LatticeGp => (Vec::new(), Vec::new()),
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
        crate::estimators::checkpoint::decode(path, &bytes).map_err(|e| MergeError::Read {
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
/// as [`crate::studies::reproduce::generate_samples`] (positions from substream 1, noise from 2).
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
    let tmp = crate::support::atomic_file::temp_path(path)?;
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
    use crate::measurement::distortion::{Shape, ShapeField};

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
        let loo = lattice.leave_one_out(sigma, &samples);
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
    fn lattice_leave_one_out_with_covariate_bins_equals_refitting_without_the_sample() {
        // Oracle: the bounded model with CCD-temperature bins rebuilt without sample i, asked
        // at X_i and its own temperature.
        let d = Detector::default();
        let field = ShapeField::new(Shape::Paper, &d, 0.1);
        let mut rng = SimRng::new(17);
        let samples: Vec<Sample> = SimulatedSamples::new(&field, &d, 500, 0.02, 6)
            .map(|mut s| {
                s.covariates.ccd_temp_c = rng.uniform_in(-15.0, 5.0);
                s.error_px[0] += 0.004 * (s.covariates.ccd_temp_c + 5.0);
                s
            })
            .collect();
        let ranges = covariate_ranges(&samples, &[false, true, false]);
        let scale = InputScale {
            ccd_px_per_c: 10.0,
            ..InputScale::POSITION_ONLY
        };
        let config = streaming_layout(d, 16.0, scale, ranges);
        assert!(config.covariate_axes[1].nodes > 2, "{config:?}");
        let sigma = 25.0;
        let fit = |data: &[Sample]| {
            let mut m = OnlineGrnn::new(config, sigma).unwrap();
            data.iter().for_each(|s| {
                m.learn(s);
            });
            m.refresh();
            m
        };
        let lattice = LatticeLoo::new(&fit(&samples)).unwrap();
        let loo = lattice.leave_one_out(sigma, &samples);
        let mut worst: f64 = 0.0;
        for i in (0..samples.len()).step_by(41) {
            let mut rest = samples.clone();
            let s = rest.remove(i);
            let want = fit(&rest)
                .estimate(s.x_meas_px, s.y_meas_px, &s.covariates)
                .unwrap();
            let got = loo[i].unwrap();
            worst = worst
                .max((want[0] - got[0]).abs())
                .max((want[1] - got[1]).abs());
        }
        assert!(
            worst < 1e-10,
            "leave-one-out differs from refitting by {worst} px"
        );
    }

    #[test]
    fn the_covariate_layout_stays_within_its_memory_bound() {
        // Two temperatures over 40 C at 10 px/C on a 2 px lattice would need 2.6 GB; the step
        // grows until the model fits the bound.
        let scale = InputScale {
            ccd_px_per_c: 10.0,
            optics_px_per_c: 10.0,
            ..InputScale::POSITION_ONLY
        };
        let ranges = [(0.0, 0.0), (-25.0, 15.0), (0.0, 40.0)];
        let config = streaming_layout(Detector::default(), 2.0, scale, ranges);
        assert!(config.memory_bytes() <= COVARIATE_MODEL_BYTES);
        assert!(config.max_grid_step_px > 2.0);
        let nodes = config.covariate_axes.map(|a| a.nodes);
        assert_eq!(nodes[0], 1);
        // The covariate spacing in px (scaled) is at most the spatial step.
        let spacing = 400.0 / (nodes[1] - 1) as f64;
        assert!(spacing <= config.max_grid_step_px + 1e-9, "{config:?}");
        // Position only: the plain layout.
        let plain = streaming_layout(Detector::default(), 2.0, InputScale::POSITION_ONLY, ranges);
        assert_eq!(plain, model_config(Detector::default(), 2.0));
    }

    #[test]
    fn subtracting_held_out_rows_equals_binning_without_them() {
        let d = Detector::default();
        let field = ShapeField::new(Shape::Radial, &d, 0.1);
        let samples: Vec<Sample> = SimulatedSamples::new(&field, &d, 3_000, 0.02, 8).collect();
        let mut all = LatticeStats::from_samples(&d, 8.0, &samples).unwrap();
        let kept = LatticeStats::from_samples(&d, 8.0, &samples[1_000..]).unwrap();
        samples[..1_000].iter().for_each(|s| all.subtract(s));
        assert_eq!(all.samples, kept.samples);
        for k in 0..kept.counts.len() {
            assert!((all.counts[k] - kept.counts[k]).abs() < 1e-9);
            for a in 0..2 {
                assert!((all.sums[k][a] - kept.sums[k][a]).abs() < 1e-9);
                assert!((all.sum_squares[k][a] - kept.sum_squares[k][a]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn simulated_stream_equals_the_in_memory_generator() {
        let d = Detector::default();
        let field = ShapeField::new(Shape::Radial, &d, 0.1);
        let want = crate::studies::reproduce::generate_samples(&field, &d, 500, 0.02, 9);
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
