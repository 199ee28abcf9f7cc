//! Stars per exposure against the catalogue density figures of /work/shared/data/README.md
//! (square 8x8 deg field, V <= 6.5: mean 13.7 over random boresights), the scene against an
//! independent evaluation of the catalogue at the truth attitude, and the paper's mode.

mod sim_support;

use std::time::Duration;

use sim_support::*;
use stu_hil::catalog::Catalog;
use stu_hil::detector::Detector;
use stu_hil::geometry::quat_from_wxyz;

fn run(dir: &std::path::Path, extra: &[&str]) -> Vec<Row> {
    let truth = dir.join("truth.csv");
    let mut args = vec!["--truth", truth.to_str().unwrap(), "--rate", "0"];
    args.extend_from_slice(extra);
    let sim = Sim::spawn(&args);
    assert!(sim.wait(Duration::from_secs(120)));
    read_truth(&truth).1
}

#[test]
fn stars_per_exposure_match_the_catalogue_density() {
    let n = 3000;
    let rows = run(
        &scratch("density"),
        &[
            "--profile",
            "random",
            "--exposures",
            &n.to_string(),
            "--seed",
            "8",
        ],
    );
    let mean = rows.len() as f64 / n as f64;
    // README: 13.7 (20 000 boresights). Per-field sd is about 6, so the standard error over
    // 3000 fields is about 0.11; 0.5 is over 4 standard errors.
    assert!((mean - 13.7).abs() < 0.5, "mean stars per exposure {mean}");
    assert!(rows.iter().all(|r| r.f("vmag") <= 6.5));
}

#[test]
fn scene_agrees_with_the_catalogue_at_the_truth_attitude() {
    let rows = run(
        &scratch("scene"),
        &[
            "--exposures",
            "20",
            "--slew-rate",
            "3",
            "--exposure-interval",
            "0.5",
            "--nea-px",
            "0",
        ],
    );
    let catalog = Catalog::hipparcos().unwrap();
    let det = Detector::default();
    for (k, rows) in by_exposure(&rows) {
        let r = &rows[0];
        let q = quat_from_wxyz([
            r.f("q_stu_icrs_w"),
            r.f("q_stu_icrs_x"),
            r.f("q_stu_icrs_y"),
            r.f("q_stu_icrs_z"),
        ]);
        let epoch = 2026.0 + r.f("time_us") * 1e-6 / (365.25 * 86400.0);
        let mut view = catalog.stars_in_view(&q, &det, 6.5, epoch);
        view.sort_by_key(|s| s.star.hip);
        let mut got: Vec<&Row> = rows.iter().collect();
        got.sort_by_key(|r| r.u("hip"));
        assert_eq!(view.len(), got.len(), "exposure {k}");
        for (s, r) in view.iter().zip(got) {
            assert_eq!(u64::from(s.star.hip), r.u("hip"));
            assert!(
                (s.x_px - r.f("x_true_px")).abs() < 1e-4
                    && (s.y_px - r.f("y_true_px")).abs() < 1e-4
            );
            // No noise: measured = distorted.
            assert!((r.f("x_meas_px") - r.f("x_dist_px")).abs() < 1e-9);
        }
    }
}

#[test]
fn paper_mode_gives_a_fixed_number_of_uniformly_spread_real_stars() {
    let n = 300;
    let rows = run(
        &scratch("paper"),
        &[
            "--paper-stars",
            "15",
            "--exposures",
            &n.to_string(),
            "--seed",
            "4",
        ],
    );
    let groups = by_exposure(&rows);
    assert_eq!(groups.len(), n);
    assert!(groups.values().all(|g| g.len() == 15));
    // Quadrants: 4500 stars, 1125 expected each; 10% is about 3.4 standard deviations.
    let mut quad = [0usize; 4];
    for r in &rows {
        let i = usize::from(r.f("x_true_px") > 0.0) + 2 * usize::from(r.f("y_true_px") > 0.0);
        quad[i] += 1;
    }
    for q in quad {
        assert!((q as f64 - 1125.0).abs() < 112.5, "{quad:?}");
    }
    let catalog = Catalog::hipparcos().unwrap();
    assert!(rows
        .iter()
        .all(|r| catalog.get(r.u("hip") as u32).is_some()));
}
