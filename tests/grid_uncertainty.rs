//! Every path that writes a distortion grid CSV gives each node `n_eff,se_x_px,se_y_px`
//! (protocols/csv-formats.md §3, docs/estimators.md "Uncertainty"), checked against
//! oracles independent of the code under test: the Kish count of eq 21's weights computed by
//! brute force from the samples, the known noise of the samples (`se^2 n_eff` is the local
//! noise variance), and the truth (posterior standard errors that cover it).

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;

use std::path::{Path, PathBuf};
use std::process::Command;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::DistortionGrid;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::support::rng::SimRng;

const NOISE_PX: f64 = 0.02;

/// Samples of the paper shape (0.1 px) with white noise of `NOISE_PX` per axis, uniform over
/// the detector, written as a samples CSV (§4); returns their positions.
fn write_samples(path: &Path, n: usize, seed: u64) -> Vec<(f64, f64)> {
    let field = ShapeField::new(Shape::Paper, &Detector::default(), 0.1);
    let mut rng = SimRng::new(seed);
    let p = Covariates::default();
    let mut text = String::from("x_meas_px,y_meas_px,x_ref_px,y_ref_px\n");
    let mut at = Vec::with_capacity(n);
    for _ in 0..n {
        let (x, y) = (rng.uniform_in(-255.0, 255.0), rng.uniform_in(-255.0, 255.0));
        let f = field.offset_px(x, y, &p);
        let (ex, ey) = (
            f[0] + NOISE_PX * rng.normal(),
            f[1] + NOISE_PX * rng.normal(),
        );
        text += &format!("{:.6},{:.6},{:.6},{:.6}\n", x, y, x - ex, y - ey);
        at.push((x, y));
    }
    std::fs::write(path, text).unwrap();
    at
}

fn hil(args: &[&str], paths: &[&Path]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(args)
        .args(paths)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{args:?}: {stderr}");
    stderr
}

/// The grid read back with its uncertainty (the reader checks the columns come together).
fn read(
    path: &Path,
) -> (
    DistortionGrid,
    Vec<stu_hil::measurement::distortion::Uncertainty>,
) {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(
        text.starts_with("x_px,y_px,dx_px,dy_px,n_eff,se_x_px,se_y_px\n"),
        "{}: {}",
        path.display(),
        text.lines().next().unwrap_or("")
    );
    let grid = DistortionGrid::read_csv(path).unwrap();
    let u = grid.uncertainty().unwrap().to_vec();
    (grid, u)
}

/// Kish count `(sum k)^2 / sum k^2` of eq 21's Gaussian weights at a point, by brute force.
fn kish(samples: &[(f64, f64)], q: (f64, f64), sigma: f64) -> f64 {
    let (mut s1, mut s2) = (0.0, 0.0);
    for (x, y) in samples {
        let k = (-((x - q.0).powi(2) + (y - q.1).powi(2)) / (2.0 * sigma * sigma)).exp();
        s1 += k;
        s2 += k * k;
    }
    s1 * s1 / s2
}

/// The bounded model's grid against the samples: n_eff within `tol` of the brute-force Kish
/// count of the exact GRNN at the model's sigma, and
/// `se^2 n_eff` (the local noise variance it estimates) within `noise_band` of the known noise,
/// over interior nodes (30 px inside the edges).
fn check_bounded(
    name: &str,
    grid: &Path,
    model: &Path,
    samples: &[(f64, f64)],
    tol: f64,
    noise_band: (f64, f64),
) {
    let bytes = std::fs::read(model).unwrap();
    let m = stu_hil::estimators::checkpoint::decode(model, &bytes).unwrap();
    let sigma = m.lattice_sigma_px();
    let (g, u) = read(grid);
    let (mut worst_n, mut noise) = (0.0f64, Vec::new());
    for ((x, y, _), u) in g.nodes().zip(&u) {
        if x.abs() > 226.0 || y.abs() > 226.0 || (x as i64 % 64 != 0) || (y as i64 % 64 != 0) {
            continue;
        }
        let want = kish(samples, (x, y), sigma);
        worst_n = worst_n.max((u.n_eff / want - 1.0).abs());
        for se in u.se_px {
            noise.push(se * u.n_eff.sqrt() / NOISE_PX);
        }
    }
    let mean = noise.iter().sum::<f64>() / noise.len() as f64;
    eprintln!(
        "{name}: sigma {sigma:.2} px; n_eff within {:.1}% of the brute-force Kish count; se sqrt(n_eff) / noise {mean:.3} (mean over {} node axes)",
        100.0 * worst_n,
        noise.len()
    );
    assert!(worst_n < tol, "{name}: n_eff off by {worst_n}");
    assert!(
        (noise_band.0..noise_band.1).contains(&mean),
        "{name}: se sqrt(n_eff) / noise {mean}"
    );
}

/// Kish count of each sample's weight in the bounded estimate at `q`: the kernel values of
/// eq 21 at the sample's four lattice centres (step `step`, from -256 px), mixed by its
/// bilinear weights.
fn splat_kish(samples: &[(f64, f64)], q: (f64, f64), sigma: f64, step: f64) -> f64 {
    let last = (512.0 / step).round() as usize;
    let cell = |v: f64| {
        let t = ((v + 256.0) / step).clamp(0.0, last as f64);
        let lo = (t.floor() as usize).min(last - 1);
        (lo, t - lo as f64)
    };
    let k = |ix: usize, iy: usize| {
        let (cx, cy) = (-256.0 + step * ix as f64, -256.0 + step * iy as f64);
        (-((q.0 - cx).powi(2) + (q.1 - cy).powi(2)) / (2.0 * sigma * sigma)).exp()
    };
    let (mut s1, mut s2) = (0.0, 0.0);
    for (x, y) in samples {
        let ((ix, tx), (iy, ty)) = (cell(*x), cell(*y));
        let w = (1.0 - tx) * (1.0 - ty) * k(ix, iy)
            + tx * (1.0 - ty) * k(ix + 1, iy)
            + (1.0 - tx) * ty * k(ix, iy + 1)
            + tx * ty * k(ix + 1, iy + 1);
        s1 += w;
        s2 += w * w;
    }
    s1 * s1 / s2
}

fn scratch(name: &str) -> PathBuf {
    sim_support::scratch(name)
}

#[test]
fn model_export_grid_and_calibrate_record_carry_uncertainty() {
    let dir = scratch("grid-uncertainty-model");
    let (samples, ckpt, grid) = (dir.join("s.csv"), dir.join("m.ckpt"), dir.join("g.csv"));
    let at = write_samples(&samples, 6000, 3);
    // `calibrate --save-model` writes the checkpoint `model export-grid` reads.
    hil(
        &[
            "calibrate",
            "--estimator",
            "online",
            "--sigma",
            "20",
            "--samples",
        ],
        &[&samples, Path::new("--save-model"), &ckpt],
    );
    let said = hil(
        &["model", "export-grid"],
        &[&ckpt, Path::new("--out"), &grid],
    );
    assert!(said.contains("with n_eff,se_x_px,se_y_px"), "{said}");
    check_bounded("model export-grid", &grid, &ckpt, &at, 0.05, (0.7, 1.1));
    // A format-1 checkpoint keeps no output spread: the grid goes without the columns, said so.
    let old = dir.join("old.csv");
    let said = hil(
        &[
            "model",
            "export-grid",
            "tests/fixtures/checkpoint-v1/model-v1.ckpt",
            "--out",
        ],
        &[&old],
    );
    assert!(said.contains("no uncertainty columns"), "{said}");
    assert!(std::fs::read_to_string(&old)
        .unwrap()
        .starts_with("x_px,y_px,dx_px,dy_px\n"));
    // calibrate-record: an emulator recording learned through the pipeline (external
    // references, the true attitudes); its samples are the truth CSV's measured positions.
    let (raw, truth) = (dir.join("raw.bin"), dir.join("truth.csv"));
    let sim = Command::new(env!("CARGO_BIN_EXE_stu-sim"))
        .args([
            "--rate",
            "0",
            "--exposure-interval",
            "0.01",
            "--exposures",
            "1500",
        ])
        .args(["--no-tracker-attitude", "--plate-scale-ppm-per-c", "0"])
        .args(["--ccd-shift-px-per-c", "0,0", "--seed", "6", "--out-file"])
        .arg(&raw)
        .arg("--truth")
        .arg(&truth)
        .output()
        .unwrap();
    assert!(sim.status.success());
    let (rec_grid, rec_ckpt) = (dir.join("rec.csv"), dir.join("rec.ckpt"));
    hil(
        &["calibrate-record", "--learning", "external", "--record"],
        &[
            &raw,
            Path::new("--references"),
            &truth,
            Path::new("--export-grid"),
            &rec_grid,
            Path::new("--checkpoint"),
            &rec_ckpt,
        ],
    );
    let (_, rows) = sim_support::read_truth(&truth);
    let stars: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.f("x_meas_px"), r.f("y_meas_px")))
        .collect();
    let bytes = std::fs::read(&rec_ckpt).unwrap();
    let m = stu_hil::estimators::checkpoint::decode(&rec_ckpt, &bytes).unwrap();
    let sigma = m.lattice_sigma_px();
    let (g, u) = read(&rec_grid);
    // The realised centroid noise of the learned stars (measured - distorted, truth CSV).
    let noise = (rows
        .iter()
        .map(|r| {
            (r.f("x_meas_px") - r.f("x_dist_px")).powi(2)
                + (r.f("y_meas_px") - r.f("y_dist_px")).powi(2)
        })
        .sum::<f64>()
        / (2 * rows.len()) as f64)
        .sqrt();
    let (mut lowest, mut ratios): (f64, Vec<f64>) = (1.0, Vec::new());
    for ((x, y, _), u) in g.nodes().zip(&u) {
        if x.abs() > 200.0 || y.abs() > 200.0 || (x as i64 % 64 != 0) || (y as i64 % 64 != 0) {
            continue;
        }
        // The slew lays the stars along lines of constant y. The oracle of n_eff is the Kish
        // count of the weights each sample has in the bounded estimate (its centres' kernel
        // values mixed by its bilinear weights), which n_eff bounds from below
        // (src/estimators/uncertainty.rs); on such lines the bound is loose.
        let want = splat_kish(&stars, (x, y), sigma, m.grid_step_px());
        assert!(u.n_eff <= want * 1.001, "({x}, {y}): {} vs {want}", u.n_eff);
        lowest = lowest.min(u.n_eff / want);
        ratios.extend(u.se_px.map(|s| s * u.n_eff.sqrt() / noise));
    }
    ratios.sort_by(f64::total_cmp);
    let median = ratios[ratios.len() / 2];
    eprintln!(
        "calibrate-record: {} samples, n_eff at least {:.2} of the brute-force Kish count of the bounded weights; se sqrt(n_eff) / realised noise ({noise:.4} px) median {median:.3}",
        stars.len(),
        lowest
    );
    assert!(
        lowest > 0.3,
        "calibrate-record: n_eff {lowest} of the bound"
    );
    assert!((0.6..1.3).contains(&median), "calibrate-record: {median}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn streaming_calibrate_carries_uncertainty_for_the_bounded_and_the_kernel_candidates() {
    let dir = scratch("grid-uncertainty-stream");
    let samples = dir.join("s.csv");
    let at = write_samples(&samples, 8000, 5);
    for estimator in ["online", "exact", "local-linear"] {
        let (grid, ckpt) = (dir.join(format!("{estimator}.csv")), dir.join("m.ckpt"));
        let said = hil(
            &[
                "calibrate",
                "--stream-above",
                "1000",
                "--progress",
                "never",
                "--estimator",
                estimator,
                "--samples",
            ],
            &[
                &samples,
                Path::new("--export-grid"),
                &grid,
                Path::new("--save-model"),
                &ckpt,
            ],
        );
        assert!(said.contains("grid nodes"), "{said}");
        if estimator == "online" {
            check_bounded("streaming online", &grid, &ckpt, &at, 0.05, (0.7, 1.1));
        } else {
            // Fitted on the reservoir subsample: se^2 n_eff is the local noise variance.
            let (_, u) = read(&grid);
            let interior: Vec<f64> = u
                .iter()
                .flat_map(|u| u.se_px.map(|s| s * u.n_eff.sqrt() / NOISE_PX))
                .collect();
            let mut sorted = interior.clone();
            sorted.sort_by(f64::total_cmp);
            let median = sorted[sorted.len() / 2];
            eprintln!("streaming {estimator}: median se sqrt(n_eff) / noise {median:.3}");
            assert!((0.7..1.2).contains(&median), "{estimator}: {median}");
            assert!(u.iter().all(|u| u.n_eff > 0.0 && u.n_eff <= 3000.0));
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn gp_trend_standard_errors_include_the_trend_and_cover_the_truth() {
    use stu_hil::estimators::gp::{GaussianProcess, GpOptions};
    use stu_hil::estimators::interface::InputScale;
    use stu_hil::estimators::interface::Sample;
    let dir = scratch("grid-uncertainty-gp-trend");
    let (samples, grid) = (dir.join("s.csv"), dir.join("g.csv"));
    write_samples(&samples, 1200, 8);
    // The batched variances of the exported grid against the GP's own per-point posterior
    // variance (R&W eq 2.26 plus the trend's share, eq 2.42), on a GP with a trend.
    let table = stu_hil::support::csvio::CsvTable::read(&samples).unwrap();
    let col = |name: &str| table.require_column(name).unwrap();
    let (xm, ym, xr, yr) = (
        col("x_meas_px"),
        col("y_meas_px"),
        col("x_ref_px"),
        col("y_ref_px"),
    );
    let data: Vec<Sample> = (0..600)
        .map(|r| {
            let v = |c: usize| table.number(r, c).unwrap();
            Sample {
                x_meas_px: v(xm),
                y_meas_px: v(ym),
                covariates: Covariates::default(),
                error_px: [v(xm) - v(xr), v(ym) - v(yr)],
            }
        })
        .collect();
    let options = GpOptions {
        keep_variance: true,
        ..GpOptions::default()
    }
    .with_trend();
    let gp = GaussianProcess::fit(&data, InputScale::POSITION_ONLY, &options).unwrap();
    assert!(gp.trend().is_some());
    let points: Vec<(f64, f64)> = (0..30)
        .map(|i| (-250.0 + 17.0 * i as f64, 240.0 - 16.0 * i as f64))
        .collect();
    let p = Covariates::default();
    let batched = stu_hil::estimators::uncertainty::at_points(
        &gp,
        &data,
        InputScale::POSITION_ONLY,
        &points,
        &p,
    )
    .unwrap();
    for (q, u) in points.iter().zip(&batched) {
        let v = gp.posterior_variance(q.0, q.1, &p).unwrap();
        for (se, var) in u.se_px.iter().zip(v) {
            let want = var.sqrt();
            assert!(
                (se - want).abs() <= 1e-9 + 1e-6 * want,
                "{q:?}: {se} vs {want}"
            );
        }
    }
    // `calibrate --estimator gp-trend --export-grid`: the posterior sd covers the truth.
    hil(
        &[
            "calibrate",
            "--estimator",
            "gp-trend",
            "--gp-hyperfit-samples",
            "600",
            "--samples",
        ],
        &[&samples, Path::new("--export-grid"), &grid],
    );
    let (g, u) = read(&grid);
    let truth = ShapeField::new(Shape::Paper, &Detector::default(), 0.1);
    let (mut within, mut total) = (0, 0);
    for ((x, y, d), u) in g.nodes().zip(&u) {
        let t = truth.offset_px(x, y, &p);
        for k in 0..2 {
            total += 1;
            within += usize::from((d[k] - t[k]).abs() <= 2.0 * u.se_px[k]);
        }
    }
    let frac = within as f64 / total as f64;
    eprintln!(
        "gp-trend: {:.1}% of node axes (edge to edge) within 2 posterior sd of the truth",
        100.0 * frac
    );
    // Measured 87.8% (the truth's departures from the posterior include the smoother's bias
    // at the detector edges, which no variance holds).
    assert!((0.85..=0.995).contains(&frac), "{frac}");
    let _ = std::fs::remove_dir_all(&dir);
}
