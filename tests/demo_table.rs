//! `stu-hil demo`'s before/after table (README, "What the demo does"), run with 300 exposures:
//! the corrected column beats the uncorrected one by stated margins, and the table's
//! distortion figures agree with a re-scoring of the demo's own logs against the emulator's
//! truth CSV by the test support (an independent join of `corrected.csv` and `truth.csv`).
//!
//! Margins (the README's 600-exposure run measures 6.7x, 19%, 32% and 21%; 300 exposures learn
//! less: 30% and 16% measured on the attitude): distortion left cut at least 3x; centroid RMS
//! and cross-boresight attitude at least 8% lower; worst centroid lower; roll, which the
//! README says falls by a fifth, at least 8% lower.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::{rms, star_residuals};
use sim_support::{read_truth, scratch};
use std::process::{Command, Stdio};

/// The (uncorrected, corrected) pair of the table row whose label starts with `label`.
fn row(table: &str, label: &str) -> (f64, f64) {
    let line = table
        .lines()
        .find(|l| l.trim_start().starts_with(label))
        .unwrap_or_else(|| panic!("no row {label:?} in\n{table}"));
    let v: Vec<f64> = line
        .split_whitespace()
        .rev()
        .take(2)
        .map(|x| x.parse().unwrap_or_else(|_| panic!("row {line:?}")))
        .collect();
    (v[1], v[0])
}

#[test]
fn the_demo_table_shows_the_correction_working() {
    let dir = scratch("demo-table");
    let out = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["demo", "--exposures", "300", "--rate", "150", "--out"])
        .arg(&dir)
        .env("STU_HIL_LOG", "warn")
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&out.stdout).to_string();
    let progress = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "demo failed:\n{table}\n{progress}");
    println!("{table}");
    // stderr is not a terminal here: progress comes as plain lines, a few per run, no bar
    // redrawn with carriage returns.
    assert!(!progress.contains('\r'), "{progress:?}");
    assert!(progress.lines().count() <= 20, "{progress}");

    let worst = row(&table, "centroid error vs truth, worst");
    let centroid = row(&table, "centroid error vs truth, RMS");
    let left = row(&table, "distortion left, RMS");
    let cross = row(&table, "attitude error, cross-boresight");
    let roll = row(&table, "attitude error, roll");
    assert!(left.1 <= left.0 / 3.0, "distortion left {left:?}");
    assert!(centroid.1 <= 0.92 * centroid.0, "centroid RMS {centroid:?}");
    assert!(worst.1 < worst.0, "worst centroid {worst:?}");
    assert!(cross.1 <= 0.92 * cross.0, "cross-boresight {cross:?}");
    assert!(roll.1 <= 0.92 * roll.0, "roll {roll:?}");

    // Re-score the last third from the logs: the distortion the tracker added (truth) and what
    // is left of it after the daemon's correction.
    let (_, truth) = read_truth(&dir.join("truth.csv"));
    let last = truth
        .iter()
        .map(|r| r.u("exposure"))
        .max()
        .expect("truth rows");
    let stars = star_residuals(&truth, &dir.join("corrected.csv"), |e| e >= last * 2 / 3);
    assert!(stars.len() > 1_000, "{} stars re-scored", stars.len());
    // The table's RMS is pooled over both axes; the support's is per star (both axes summed).
    let per_axis = std::f64::consts::FRAC_1_SQRT_2;
    let (d, r) = (
        per_axis * rms(stars.iter().map(|s| s.d)),
        per_axis * rms(stars.iter().map(|s| s.r)),
    );
    println!("re-scored: distortion {d:.4} px, left after correction {r:.4} px");
    assert!(
        (d - left.0).abs() <= 0.03 * left.0,
        "table {left:?} vs re-scored {d:.4}"
    );
    assert!(
        (r - left.1).abs() <= 0.05 * left.1 + 1e-4,
        "table {left:?} vs re-scored {r:.4}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
