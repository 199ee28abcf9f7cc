//! The samples CSV of `stu-hil calibrate` and what is done to it before a fit: reading (with
//! precise errors), the outlier gate on leave-one-out residuals, the covariate scales chosen on
//! it, and the query file whose points are corrected.

use crate::estimators::covariate_scales::{self, AutoScales, ChosenScales};
use crate::estimators::interface::{InputScale, Sample};
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::offline::calibrate_options::{SigmaChoice, COARSE_SIGMA_PX, OUTLIER_MADS};
use crate::support::csvio::{CsvError, CsvTable};
use std::path::{Path, PathBuf};

pub(crate) const COVARIATE_COLUMNS: [&str; 3] = ["b_v", "ccd_temp_c", "optics_temp_c"];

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

/// Most rounds of the coarse pass.
const MAX_GATE_ROUNDS: usize = 12;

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

/// [`covariate_scales::choose`] for `calibrate`: the sigma range is its `--sigma` (a fixed sigma is
/// kept).
pub fn choose_for_calibrate(
    samples: &[Sample],
    start: InputScale,
    auto: AutoScales,
    sigma: SigmaChoice,
) -> Option<ChosenScales> {
    let (min_px, max_px) = match sigma {
        SigmaChoice::Fixed(s) => (s, s),
        SigmaChoice::Auto { min_px, max_px } => (min_px, max_px),
    };
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    covariate_scales::choose(samples, start, auto, (min_px, max_px), threads)
}
