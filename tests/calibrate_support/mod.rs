//! Helpers shared by the `stu-hil calibrate` integration tests: the binary, a column of a CSV
//! it wrote, the query of truth positions on the scoring grid, and the score of its predictions
//! against that truth (the 101 x 101 grid inset 6 px, `r = F(x) - E[Y | x + F(x)]`).
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::studies::scoring::ScoreGrid;

/// The `stu-hil` binary under test.
pub fn stu_hil() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stu-hil"))
}

/// The values of column `name` of a CSV with a header row.
pub fn read_column(path: &Path, name: &str) -> Vec<f64> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect()
}

/// Write to `path` a `--query` file of the measured positions `x + F(x)` of the 101 x 101 grid
/// inset 6 px (rows in y, then x), and return the truth offsets `F(x)` in the same order.
pub fn write_truth_query(
    path: &Path,
    field: &dyn DistortionField,
    detector: &Detector,
) -> Vec<[f64; 2]> {
    let axis = ScoreGrid::INSET_6.axis(detector);
    let mut query = String::from("x_meas_px,y_meas_px\n");
    let mut truth = Vec::new();
    for &y in &axis {
        for &x in &axis {
            let f = field.offset_px(x, y, &Covariates::default());
            query.push_str(&format!("{:.9},{:.9}\n", x + f[0], y + f[1]));
            truth.push(f);
        }
    }
    std::fs::write(path, query).unwrap();
    truth
}

/// Worst per-axis residual and RMS over both axes (px) of the `dx_px,dy_px` predictions against
/// the truth offsets.
pub fn score_predictions(predictions: &Path, truth: &[[f64; 2]]) -> (f64, f64) {
    let (dx, dy) = (
        read_column(predictions, "dx_px"),
        read_column(predictions, "dy_px"),
    );
    assert_eq!(dx.len(), truth.len(), "one prediction per query row");
    let mut worst: f64 = 0.0;
    let mut sum_sq = 0.0;
    for (k, f) in truth.iter().enumerate() {
        let r = [f[0] - dx[k], f[1] - dy[k]];
        worst = worst.max(r[0].abs()).max(r[1].abs());
        sum_sq += r[0] * r[0] + r[1] * r[1];
    }
    (worst, (sum_sq / (2 * truth.len()) as f64).sqrt())
}
