//! Stars per exposure against the catalogue density figures of /work/shared/data/README.md
//! (square 8x8 deg field, V <= 6.5: mean 13.7 over random boresights), the scene against a
//! brute-force scan of the whole catalogue at the truth attitude, and the paper's mode.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;

use std::time::Duration;

use sim_support::*;
use stu_hil::measurement::catalog::Catalog;
use stu_hil::measurement::geometry::quat_from_wxyz;

/// Catalogue epoch of the positions, Julian year (/work/shared/data/README.md).
const CATALOG_EPOCH: f64 = 1991.25;

/// Every catalogue star with `V <= max_vmag` that lands on the 512 x 512 px detector at
/// attitude `q_stu_icrs` and epoch `epoch`, found by testing each star in turn (no index): its
/// position carried linearly by its proper motion (pmRA is pmRA cos dec, as the data README
/// states), its angular separation from the boresight within the field's corner radius, then the
/// pinhole projection `x = f X / Z` with `f = 256 / tan 4 deg` (docs/design.md conventions).
/// Returns (hip, x_px, y_px, shift of the position by proper motion in px).
fn brute_force_view(
    catalog: &Catalog,
    q_stu_icrs: &nalgebra::UnitQuaternion<f64>,
    max_vmag: f64,
    epoch: f64,
) -> Vec<(u32, f64, f64, f64)> {
    let f = 256.0 / 4f64.to_radians().tan();
    let boresight = q_stu_icrs.inverse() * nalgebra::Vector3::z();
    let corner = (256f64.hypot(256.0) / f).atan();
    let mas = std::f64::consts::PI / (180.0 * 3600.0 * 1000.0);
    let unit = |ra: f64, dec: f64| {
        nalgebra::Vector3::new(dec.cos() * ra.cos(), dec.cos() * ra.sin(), dec.sin())
    };
    let mut out = Vec::new();
    for s in catalog.stars() {
        if s.vmag > max_vmag {
            continue;
        }
        let dt = epoch - CATALOG_EPOCH;
        let dec = s.dec_rad + s.pmdec_mas_yr * mas * dt;
        let ra = s.ra_rad + s.pmra_mas_yr * mas * dt / s.dec_rad.cos();
        let v = unit(ra, dec);
        if v.dot(&boresight).clamp(-1.0, 1.0).acos() > corner {
            continue;
        }
        let z = q_stu_icrs * v;
        let (x, y) = (f * z.x / z.z, f * z.y / z.z);
        if x.abs() > 256.0 || y.abs() > 256.0 {
            continue;
        }
        let z0 = q_stu_icrs * unit(s.ra_rad, s.dec_rad);
        let shift = (f * z0.x / z0.z - x).hypot(f * z0.y / z0.z - y);
        out.push((s.hip, x, y, shift));
    }
    out.sort_by_key(|s| s.0);
    out
}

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
    let (mut compared, mut moved) = (0usize, 0usize);
    for (k, rows) in by_exposure(&rows) {
        let r = &rows[0];
        let q = quat_from_wxyz([
            r.f("q_stu_icrs_w"),
            r.f("q_stu_icrs_x"),
            r.f("q_stu_icrs_y"),
            r.f("q_stu_icrs_z"),
        ]);
        let epoch = 2026.0 + r.f("time_us") * 1e-6 / (365.25 * 86400.0);
        let view = brute_force_view(&catalog, &q, 6.5, epoch);
        let mut got: Vec<&Row> = rows.iter().collect();
        got.sort_by_key(|r| r.u("hip"));
        let want: Vec<u32> = view.iter().map(|s| s.0).collect();
        let have: Vec<u32> = got.iter().map(|r| r.u("hip") as u32).collect();
        assert_eq!(want, have, "exposure {k}: stars on the detector");
        for (&(hip, x, y, shift), r) in view.iter().zip(got) {
            // Linear propagation in (ra, dec) and along the tangent plane differ by well under
            // a thousandth of a pixel over 35 years at these proper motions.
            assert!(
                (x - r.f("x_true_px")).abs() < 2e-3 && (y - r.f("y_true_px")).abs() < 2e-3,
                "exposure {k}, HIP {hip}: ({x:.4}, {y:.4}) vs ({}, {})",
                r.f("x_true_px"),
                r.f("y_true_px")
            );
            // No noise: measured = distorted.
            assert!((r.f("x_meas_px") - r.f("x_dist_px")).abs() < 1e-9);
            compared += 1;
            moved += usize::from(shift > 0.01);
        }
    }
    println!("{compared} stars compared, {moved} moved by proper motion more than 0.01 px");
    assert!(compared > 100, "{compared} stars compared");
    // Proper motion is part of what is checked: some stars moved by more than the tolerance.
    assert!(
        moved > 0,
        "no star moved by proper motion more than 0.01 px"
    );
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
