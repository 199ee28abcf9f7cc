//! The truth CSV: one row per star per exposure, everything needed to score a daemon.
//!
//! Columns follow `protocols/csv-formats.md` §5 exactly and in order:
//! `exposure,time_us,hip,x_true_px,y_true_px,x_dist_px,y_dist_px,x_meas_px,y_meas_px,b_v,
//! ccd_temp_c,optics_temp_c,q_stu_icrs_w,q_stu_icrs_x,q_stu_icrs_y,q_stu_icrs_z`; then extra
//! columns (readers ignore unknown columns, §2): `hip_reported` (the id on the wire; differs
//! from `hip` for a misidentified star), `vmag`, `mag_reported`, `q_body_icrs_w..z` (true body
//! attitude), `fault` (`none` or e.g. `garbage+corrupted`) and `delivered` (1 if the frame was
//! written to the live link). `x_dist = x_true + F(x_true, y_true, p)` (eq 12-13 before noise).
//! The file is flushed after every exposure, so a reader can follow it while the emulator runs.
//!
//! Beside it, [`exposures_path`] (`truth.csv` -> `truth.exposures.csv`) holds one row per
//! exposure, stars or not: [`EXPOSURE_COLUMNS`], so an exposure with no star on the detector
//! still has its time, temperatures, attitude, `fault` and `delivered`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::SimError;

/// The header line's columns.
pub const COLUMNS: [&str; 25] = [
    "exposure",
    "time_us",
    "hip",
    "x_true_px",
    "y_true_px",
    "x_dist_px",
    "y_dist_px",
    "x_meas_px",
    "y_meas_px",
    "b_v",
    "ccd_temp_c",
    "optics_temp_c",
    "q_stu_icrs_w",
    "q_stu_icrs_x",
    "q_stu_icrs_y",
    "q_stu_icrs_z",
    "hip_reported",
    "vmag",
    "mag_reported",
    "q_body_icrs_w",
    "q_body_icrs_x",
    "q_body_icrs_y",
    "q_body_icrs_z",
    "fault",
    "delivered",
];

/// The per-exposure file's columns.
pub const EXPOSURE_COLUMNS: [&str; 15] = [
    "exposure",
    "time_us",
    "ccd_temp_c",
    "optics_temp_c",
    "q_stu_icrs_w",
    "q_stu_icrs_x",
    "q_stu_icrs_y",
    "q_stu_icrs_z",
    "q_body_icrs_w",
    "q_body_icrs_x",
    "q_body_icrs_y",
    "q_body_icrs_z",
    "stars",
    "fault",
    "delivered",
];

/// The per-exposure truth file beside the truth CSV at `path`: its extension (if any) replaced
/// by `exposures.csv`.
pub fn exposures_path(path: &Path) -> PathBuf {
    path.with_extension("exposures.csv")
}

/// One star of one exposure.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthRow {
    pub hip: u32,
    pub hip_reported: u32,
    pub vmag: f64,
    pub b_v: f64,
    pub true_px: [f64; 2],
    pub dist_px: [f64; 2],
    pub meas_px: [f64; 2],
    pub mag_reported: f64,
}

/// Exposure-level fields shared by its rows.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthExposure {
    pub counter: u32,
    pub time_us: u64,
    pub ccd_temp_c: f64,
    pub optics_temp_c: f64,
    pub q_stu_icrs: [f64; 4],
    pub q_body_icrs: [f64; 4],
    pub fault: String,
    pub delivered: bool,
}

/// Writer of the truth CSV.
pub struct TruthCsv {
    path: PathBuf,
    out: BufWriter<File>,
    exposures: BufWriter<File>,
    failed: bool,
}

impl TruthCsv {
    /// Create the file and write the header.
    pub fn create(path: &Path) -> Result<Self, SimError> {
        let open = |path: &Path, columns: &[&str]| -> Result<BufWriter<File>, SimError> {
            let file = File::create(path).map_err(|e| SimError::io("--truth", path, e))?;
            let mut out = BufWriter::new(file);
            writeln!(out, "{}", columns.join(","))
                .and_then(|()| out.flush())
                .map_err(|e| SimError::io("--truth", path, e))?;
            Ok(out)
        };
        Ok(Self {
            path: path.to_path_buf(),
            out: open(path, &COLUMNS)?,
            exposures: open(&exposures_path(path), &EXPOSURE_COLUMNS)?,
            failed: false,
        })
    }

    /// Append the rows of one exposure and flush. A write error (disk full) is reported once
    /// and the truth file is abandoned; the emulator keeps running.
    pub fn write(&mut self, e: &TruthExposure, rows: &[TruthRow]) {
        if self.failed {
            return;
        }
        let [sw, sx, sy, sz] = e.q_stu_icrs;
        let [bw, bx, by, bz] = e.q_body_icrs;
        let mut text = String::new();
        for r in rows {
            text.push_str(&format!(
                "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.3},{:.3},{:.3},\
                 {sw:.12},{sx:.12},{sy:.12},{sz:.12},{},{:.3},{:.3},\
                 {bw:.12},{bx:.12},{by:.12},{bz:.12},{},{}\n",
                e.counter,
                e.time_us,
                r.hip,
                r.true_px[0],
                r.true_px[1],
                r.dist_px[0],
                r.dist_px[1],
                r.meas_px[0],
                r.meas_px[1],
                r.b_v,
                e.ccd_temp_c,
                e.optics_temp_c,
                r.hip_reported,
                r.vmag,
                r.mag_reported,
                e.fault,
                u8::from(e.delivered),
            ));
        }
        let exposure_row = format!(
            "{},{},{:.3},{:.3},{sw:.12},{sx:.12},{sy:.12},{sz:.12},\
             {bw:.12},{bx:.12},{by:.12},{bz:.12},{},{},{}\n",
            e.counter,
            e.time_us,
            e.ccd_temp_c,
            e.optics_temp_c,
            rows.len(),
            e.fault,
            u8::from(e.delivered),
        );
        if let Err(err) = self
            .out
            .write_all(text.as_bytes())
            .and_then(|()| self.out.flush())
            .and_then(|()| self.exposures.write_all(exposure_row.as_bytes()))
            .and_then(|()| self.exposures.flush())
        {
            eprintln!(
                "stu-sim: --truth {}: {err}; no longer written",
                self.path.display()
            );
            self.failed = true;
        }
    }
}
