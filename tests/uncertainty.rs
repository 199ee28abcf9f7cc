//! The uncertainty of a learned map (`src/estimators/uncertainty.rs`) against independent
//! oracles: `n_eff` and the standard errors against a brute-force computation written out here
//! from the definitions (eq 20-21 weights, the weighted plane solved by nalgebra, the GP
//! posterior variance from nalgebra's own Cholesky), and the standard errors' calibration on
//! simulated samples with known (heteroscedastic) noise: the fraction of nodes whose estimate is
//! within 2 se of the truth is near 95% where the bias is small.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use std::ops::AddAssign;
use stu_hil::estimators::gp::{GaussianProcess, GpHyper, GpOptions};
use stu_hil::estimators::grnn::exact::ExactGrnn;
use stu_hil::estimators::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
use stu_hil::estimators::interface::ErrorEstimator;
use stu_hil::estimators::interface::InputScale;
use stu_hil::estimators::interface::Sample;
use stu_hil::estimators::local_linear::LocalLinearGrnn;
use stu_hil::estimators::uncertainty;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::measurement::distortion::Uncertainty;
use stu_hil::support::rng::SimRng;

const P: Covariates = Covariates {
    b_v: 0.0,
    ccd_temp_c: 0.0,
    optics_temp_c: 0.0,
};

/// Samples of the paper shape (0.1 px) at uniform true positions; per-axis noise sd
/// `noise(x_true)`.
fn samples(n: usize, seed: u64, noise: impl Fn(f64) -> f64) -> (Vec<Sample>, ShapeField) {
    let field = ShapeField::new(Shape::Paper, &Detector::default(), 0.1);
    let mut rng = SimRng::new(seed);
    let s = (0..n)
        .map(|_| {
            let (x, y) = (rng.uniform_in(-255.0, 255.0), rng.uniform_in(-255.0, 255.0));
            let f = field.offset_px(x, y, &P);
            let sd = noise(x);
            let meas = (x + f[0] + sd * rng.normal(), y + f[1] + sd * rng.normal());
            Sample::from_positions(meas, (x, y), P)
        })
        .collect();
    (s, field)
}

/// The true `E[Y | X = x']`: the field at the true position `x = x' - F(x)`.
fn truth_at_measured(field: &ShapeField, x: f64, y: f64) -> [f64; 2] {
    let mut f = field.offset_px(x, y, &P);
    for _ in 0..4 {
        f = field.offset_px(x - f[0], y - f[1], &P);
    }
    f
}

/// Brute force: equivalent weights of the GRNN (eq 21) or of the weighted plane at `q`, over
/// the samples other than `skip`.
fn weights(
    samples: &[Sample],
    q: (f64, f64),
    sigma: f64,
    plane: bool,
    skip: Option<usize>,
) -> Vec<f64> {
    let w: Vec<f64> = samples
        .iter()
        .enumerate()
        .map(|(i, s)| {
            if Some(i) == skip {
                return 0.0;
            }
            let d2 = (s.x_meas_px - q.0).powi(2) + (s.y_meas_px - q.1).powi(2);
            (-d2 / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let total: f64 = w.iter().sum();
    if !plane {
        return w.iter().map(|v| v / total).collect();
    }
    // h = e1^T (U^T W U)^-1 U^T W, offsets in units of sigma.
    let u = |s: &Sample| {
        Vector3::new(
            1.0,
            (s.x_meas_px - q.0) / sigma,
            (s.y_meas_px - q.1) / sigma,
        )
    };
    let mut m = Matrix3::zeros();
    for (s, wi) in samples.iter().zip(&w) {
        m += *wi * u(s) * u(s).transpose();
    }
    // The estimator's guards (src/estimators/local_linear.rs module doc), written out: the ridge
    // 0.01^2 M00 C^-1 on the slopes (C the weighted covariance of the offsets), and the blend
    // toward the weighted mean with weight 8 / h where the leverage h = M00 (M^-1)_00 exceeds 8.
    let m00 = m[(0, 0)];
    let mean = nalgebra::Vector2::new(m[(0, 1)] / m00, m[(0, 2)] / m00);
    let c = nalgebra::Matrix2::new(m[(1, 1)], m[(1, 2)], m[(2, 1)], m[(2, 2)]) / m00
        - mean * mean.transpose();
    let ridge = 1e-4 * m00 * c.try_inverse().unwrap();
    m.fixed_view_mut::<2, 2>(1, 1).add_assign(&ridge);
    let inv = m.try_inverse().unwrap();
    let t = (8.0 / (m00 * inv[(0, 0)])).min(1.0);
    samples
        .iter()
        .zip(&w)
        .map(|(s, wi)| t * wi * (inv * u(s))[0] + (1.0 - t) * wi / total)
        .collect()
}

/// Brute force of the module's definitions for a kernel estimator (see its doc).
fn brute_force_kernel(
    samples: &[Sample],
    points: &[(f64, f64)],
    sigma: f64,
    plane: bool,
) -> Vec<Uncertainty> {
    // Noise estimates at every sample: squared leave-one-out residual over 1 + sum h^2.
    let noise: Vec<[f64; 2]> = (0..samples.len())
        .map(|i| {
            let s = &samples[i];
            let h = weights(samples, (s.x_meas_px, s.y_meas_px), sigma, plane, Some(i));
            let fit = [0, 1].map(|k| {
                h.iter()
                    .zip(samples)
                    .map(|(w, t)| w * t.error_px[k])
                    .sum::<f64>()
            });
            let h2: f64 = h.iter().map(|v| v * v).sum();
            [0, 1].map(|k| (s.error_px[k] - fit[k]).powi(2) / (1.0 + h2))
        })
        .collect();
    points
        .iter()
        .map(|&q| {
            let h = weights(samples, q, sigma, plane, None);
            let s1: f64 = h.iter().sum();
            let s2: f64 = h.iter().map(|v| v * v).sum();
            let w = weights(samples, q, sigma, false, None);
            let var = [0, 1].map(|k| w.iter().zip(&noise).map(|(a, b)| a * b[k]).sum::<f64>());
            Uncertainty {
                n_eff: s1 * s1 / s2,
                se_px: [(var[0] * s2).sqrt(), (var[1] * s2).sqrt()],
            }
        })
        .collect()
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * b.abs().max(1e-12)
}

#[test]
fn n_eff_and_standard_errors_equal_a_brute_force_computation() {
    let (data, _) = samples(400, 7, |_| 0.02);
    let points: Vec<(f64, f64)> = [
        (0.0, 0.0),
        (-250.0, 250.0),
        (100.5, -37.25),
        (255.0, 3.0),
        (-60.0, -200.0),
    ]
    .to_vec();
    for (plane, sigma) in [(false, 25.0), (true, 45.0)] {
        let exact = ExactGrnn::from_samples(&data, InputScale::POSITION_ONLY, sigma);
        let got = if plane {
            uncertainty::at_points(
                &LocalLinearGrnn::new(exact),
                &data,
                InputScale::POSITION_ONLY,
                &points,
                &P,
            )
        } else {
            uncertainty::at_points(&exact, &data, InputScale::POSITION_ONLY, &points, &P)
        }
        .unwrap();
        let want = brute_force_kernel(&data, &points, sigma, plane);
        for (g, w) in got.iter().zip(&want) {
            eprintln!("plane {plane}: got {g:?} want {w:?}");
            assert!(close(g.n_eff, w.n_eff, 1e-6), "{g:?} vs {w:?}");
            for k in 0..2 {
                assert!(close(g.se_px[k], w.se_px[k], 1e-6), "{g:?} vs {w:?}");
            }
        }
    }
    // The GP: the posterior variance s (1 - r^T A^-1 r) from nalgebra's Cholesky of A = R + g I.
    let hyper = GpHyper {
        signal_var_px2: 0.05f64.powi(2),
        length_px: 80.0,
        noise_var_px2: 0.02f64.powi(2),
    };
    let gp = GaussianProcess::fit(
        &data,
        InputScale::POSITION_ONLY,
        &GpOptions {
            hyper: Some([hyper; 2]),
            keep_variance: true,
            ..GpOptions::default()
        },
    )
    .unwrap();
    let got = uncertainty::at_points(&gp, &data, InputScale::POSITION_ONLY, &points, &P).unwrap();
    let n = data.len();
    let k = |a: (f64, f64), b: (f64, f64)| {
        (-((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)) / (2.0 * 80.0 * 80.0)).exp()
    };
    let pos: Vec<(f64, f64)> = data.iter().map(|s| (s.x_meas_px, s.y_meas_px)).collect();
    let g = hyper.noise_var_px2 / hyper.signal_var_px2;
    let a = DMatrix::from_fn(n, n, |i, j| {
        k(pos[i], pos[j]) + if i == j { g } else { 0.0 }
    });
    let chol = a.cholesky().unwrap();
    for (q, u) in points.iter().zip(&got) {
        let r = DVector::from_fn(n, |j, _| k(*q, pos[j]));
        let var = hyper.signal_var_px2 * (1.0 - r.dot(&chol.solve(&r)));
        eprintln!("gp: got {u:?}, want se {}", var.sqrt());
        for s in u.se_px {
            assert!(close(s, var.sqrt(), 1e-6), "{u:?} vs {}", var.sqrt());
        }
        assert!(close(u.n_eff, hyper.noise_var_px2 / var, 1e-6));
    }
    // Without the kept variance factor there is nothing to report.
    let plain = GaussianProcess::fit(
        &data,
        InputScale::POSITION_ONLY,
        &GpOptions {
            hyper: Some([hyper; 2]),
            ..GpOptions::default()
        },
    )
    .unwrap();
    assert!(
        uncertainty::at_points(&plain, &data, InputScale::POSITION_ONLY, &points, &P).is_none()
    );
}

/// The fraction of (node, axis) pairs within 2 se of the truth, over interior nodes.
fn coverage(
    estimator: &dyn ErrorEstimator,
    data: &[Sample],
    field: &ShapeField,
    inset_px: f64,
) -> (f64, Vec<(f64, f64)>, Vec<Uncertainty>) {
    let axis: Vec<f64> = (0..=64)
        .map(|i| -256.0 + 8.0 * i as f64)
        .filter(|v| v.abs() <= 256.0 - inset_px)
        .collect();
    let points: Vec<(f64, f64)> = axis
        .iter()
        .flat_map(|&y| axis.iter().map(move |&x| (x, y)))
        .collect();
    let u =
        uncertainty::at_points(estimator, data, InputScale::POSITION_ONLY, &points, &P).unwrap();
    let mut inside = 0usize;
    for (q, u) in points.iter().zip(&u) {
        let est = estimator.estimate(q.0, q.1, &P).unwrap();
        let truth = truth_at_measured(field, q.0, q.1);
        for k in 0..2 {
            if (est[k] - truth[k]).abs() <= 2.0 * u.se_px[k] {
                inside += 1;
            }
        }
    }
    (inside as f64 / (2 * points.len()) as f64, points, u)
}

#[test]
fn standard_errors_are_calibrated_on_samples_with_known_noise() {
    // Noise sd grows from 0.01 px at the left edge to 0.03 px at the right: the se must follow.
    let noise = |x: f64| 0.01 + 0.02 * (x + 256.0) / 512.0;
    let mut fractions = Vec::new();
    for seed in [11, 12] {
        let (data, field) = samples(4500, seed, noise);
        // Small sigmas, where the kernels' bias is well below the noise (the se leaves it out).
        let grnn = ExactGrnn::from_samples(&data, InputScale::POSITION_ONLY, 10.0);
        let ll = LocalLinearGrnn::new(ExactGrnn::from_samples(
            &data,
            InputScale::POSITION_ONLY,
            16.0,
        ));
        for (name, est) in [
            ("exact", &grnn as &dyn ErrorEstimator),
            ("local-linear", &ll),
        ] {
            let (frac, points, u) = coverage(est, &data, &field, 24.0);
            // Mean se over the left and the right fifth against the noise ratio there.
            let mean_se = |lo: f64, hi: f64| {
                let v: Vec<f64> = points
                    .iter()
                    .zip(&u)
                    .filter(|(q, _)| q.0 >= lo && q.0 <= hi)
                    .map(|(_, u)| u.se_px[0])
                    .collect();
                v.iter().sum::<f64>() / v.len() as f64
            };
            let ratio = mean_se(140.0, 232.0) / mean_se(-232.0, -140.0);
            let want = noise(186.0) / noise(-186.0);
            eprintln!("{name} seed {seed}: {:.1}% of nodes within 2 se of the truth; se right/left {ratio:.2} (noise ratio {want:.2}); median n_eff {:.1}", 100.0 * frac, {
                let mut n: Vec<f64> = u.iter().map(|u| u.n_eff).collect();
                n.sort_by(f64::total_cmp);
                n[n.len() / 2]
            });
            assert!(
                (ratio / want - 1.0).abs() < 0.2,
                "{name}: se ratio {ratio} vs {want}"
            );
            fractions.push((name, frac));
        }
    }
    for name in ["exact", "local-linear"] {
        let f: Vec<f64> = fractions
            .iter()
            .filter(|(n, _)| *n == name)
            .map(|(_, f)| *f)
            .collect();
        let mean = f.iter().sum::<f64>() / f.len() as f64;
        assert!(
            (0.91..=0.985).contains(&mean),
            "{name}: {:.1}% within 2 se",
            100.0 * mean
        );
    }
}

#[test]
fn gp_posterior_standard_error_is_calibrated() {
    let (data, field) = samples(2000, 21, |_| 0.02);
    let gp = GaussianProcess::fit(
        &data,
        InputScale::POSITION_ONLY,
        &GpOptions {
            fit_subsample: 1000,
            keep_variance: true,
            ..GpOptions::default()
        },
    )
    .unwrap();
    let (frac, _, u) = coverage(&gp, &data, &field, 0.0);
    let mut n: Vec<f64> = u.iter().map(|u| u.n_eff).collect();
    n.sort_by(f64::total_cmp);
    eprintln!("gp: {:.1}% of nodes (edge to edge) within 2 posterior sd of the truth; n_eff median {:.1}, min {:.1}", 100.0 * frac, n[n.len() / 2], n[0]);
    assert!((0.9..=0.995).contains(&frac), "{frac}");
}

#[test]
fn bounded_model_n_eff_is_a_close_lower_bound_of_the_samples_kish_count() {
    let (data, _) = samples(3000, 5, |_| 0.02);
    let sigma = 20.0;
    let mut model = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), sigma).unwrap();
    for s in &data {
        model.learn(s);
    }
    model.refresh();
    let points: Vec<(f64, f64)> = (0..40)
        .map(|i| (-256.0 + 13.0 * i as f64, 200.0 - 11.0 * i as f64))
        .collect();
    let got = uncertainty::bounded_n_eff(&model, &points, &P);
    // Bilinear weights of a sample on the model's 8 px centres (65 per side).
    let side = 65;
    let splat = |s: &Sample| {
        let g = |v: f64| {
            let t = ((v + 256.0) / 8.0).clamp(0.0, 64.0);
            let lo = (t.floor() as usize).min(63);
            (lo, t - lo as f64)
        };
        let ((ix, tx), (iy, ty)) = (g(s.x_meas_px), g(s.y_meas_px));
        [
            (iy * side + ix, (1.0 - tx) * (1.0 - ty)),
            (iy * side + ix + 1, tx * (1.0 - ty)),
            ((iy + 1) * side + ix, (1.0 - tx) * ty),
            ((iy + 1) * side + ix + 1, tx * ty),
        ]
    };
    for (q, n) in points.iter().zip(&got) {
        // Each sample's weight in the clustered estimate: its centres' kernel values (eq 21),
        // mixed by its bilinear weights; their Kish count bounds n_eff from above.
        let kernel = |k: usize| {
            let (cx, cy) = (
                -256.0 + 8.0 * (k % side) as f64,
                -256.0 + 8.0 * (k / side) as f64,
            );
            (-((q.0 - cx).powi(2) + (q.1 - cy).powi(2)) / (2.0 * sigma * sigma)).exp()
        };
        let w: Vec<f64> = data
            .iter()
            .map(|s| splat(s).iter().map(|(k, b)| b * kernel(*k)).sum())
            .collect();
        let kish = w.iter().sum::<f64>().powi(2) / w.iter().map(|v| v * v).sum::<f64>();
        // And the exact GRNN's count at the same sigma, which the bounded model approximates.
        let h = weights(&data, *q, sigma, false, None);
        let exact = 1.0 / h.iter().map(|v| v * v).sum::<f64>();
        assert!(
            *n <= kish * (1.0 + 1e-9) && *n >= 0.95 * kish,
            "{q:?}: {n} vs {kish}"
        );
        assert!(
            (n / exact - 1.0).abs() < 0.05,
            "{q:?}: {n} vs exact {exact}"
        );
    }
    // The offline path: se from the samples at the model's sigma.
    let u = uncertainty::at_points(&model, &data, InputScale::POSITION_ONLY, &points, &P).unwrap();
    assert!(u
        .iter()
        .all(|u| u.se_px.iter().all(|s| *s > 0.0 && *s < 0.02)));
    // With per-centre sums of squared outputs, se from the spread within centres; without, none.
    let b = uncertainty::bounded_uncertainty(&model, &points, &P, None);
    assert!(b.iter().all(|(_, se)| se.is_none()));
    // Q_k = sum w e^2 per centre, with the same bilinear weights.
    let mut q = vec![[0.0f64; 2]; side * side];
    for s in &data {
        for (k, w) in splat(s) {
            q[k][0] += w * s.error_px[0].powi(2);
            q[k][1] += w * s.error_px[1].powi(2);
        }
    }
    let with_q = uncertainty::bounded_uncertainty(&model, &points, &P, Some(&q));
    for ((n, se), v) in with_q.iter().zip(&u) {
        let se = se.unwrap();
        assert!((n - v.n_eff).abs() < 1e-9 * n);
        for k in 0..2 {
            // The spread within 8 px centres holds most of the noise variance (weighted by
            // bilinear weights: a little less), against the leave-one-out estimate.
            let r = se[k] / v.se_px[k];
            assert!((0.6..1.15).contains(&r), "{se:?} vs {:?}", v.se_px);
        }
    }
}

fn column(text: &str, name: &str) -> Vec<f64> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let c = header.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').nth(c).unwrap().parse().unwrap())
        .collect()
}

/// `calibrate --export-grid` writes the columns; the emulator (`--distortion-grid`) and the grid
/// reader the daemon's prior uses take such a grid; `model inspect --figures` draws the learned
/// map beside its coverage.
#[test]
fn exported_grids_carry_uncertainty_and_are_read_everywhere() {
    let dir = std::env::temp_dir().join(format!("stu-hil-uncertainty-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (samples, grid) = (dir.join("s.csv"), dir.join("g.csv"));
    let hil = env!("CARGO_BIN_EXE_stu-hil");
    let ok = std::process::Command::new(hil)
        .args([
            "simulate-samples",
            "--count",
            "1500",
            "--seed",
            "4",
            "--out",
        ])
        .arg(&samples)
        .status()
        .unwrap();
    assert!(ok.success());
    for estimator in ["exact", "local-linear", "online"] {
        let out = std::process::Command::new(hil)
            .args(["calibrate", "--sigma", "20", "--estimator", estimator])
            .arg("--samples")
            .arg(&samples)
            .arg("--export-grid")
            .arg(&grid)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = std::fs::read_to_string(&grid).unwrap();
        assert!(text.starts_with("x_px,y_px,dx_px,dy_px,n_eff,se_x_px,se_y_px\n"));
        let (n, se) = (column(&text, "n_eff"), column(&text, "se_x_px"));
        assert_eq!(n.len(), 65 * 65);
        // 1 500 samples, sigma 20 px: about 4 pi sigma^2 density = 29 samples in the middle.
        let mid = n[32 * 65 + 32];
        assert!((10.0..60.0).contains(&mid), "{estimator}: n_eff {mid}");
        assert!(se.iter().all(|s| *s > 0.0 && *s < 0.05), "{estimator}");
        let read = stu_hil::measurement::distortion::DistortionGrid::read_csv(&grid).unwrap();
        assert_eq!(read.uncertainty().unwrap().len(), 65 * 65);
    }
    let truth = dir.join("truth.csv");
    let sim = std::process::Command::new(env!("CARGO_BIN_EXE_stu-sim"))
        .args(["--rate", "0", "--exposures", "5", "--out-file"])
        .arg(dir.join("raw.bin"))
        .arg("--truth")
        .arg(&truth)
        .arg("--distortion-grid")
        .arg(&grid)
        .output()
        .unwrap();
    assert!(
        sim.status.success(),
        "{}",
        String::from_utf8_lossy(&sim.stderr)
    );
    assert!(std::fs::read_to_string(&truth).unwrap().lines().count() > 5);
    let maps = dir.join("maps");
    let inspect = std::process::Command::new(hil)
        .args([
            "model",
            "inspect",
            "tests/fixtures/checkpoint-v1/model-v1.ckpt",
            "--figures",
        ])
        .arg(&maps)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&inspect.stdout);
    assert!(inspect.status.success(), "{stdout}");
    assert!(
        stdout.contains("Coverage: effective samples n_eff"),
        "{stdout}"
    );
    let svg = std::fs::read_to_string(maps.join("model_maps.svg")).unwrap();
    assert!(svg.contains("Learned x distortion") && svg.contains("n_eff"));
    assert!(maps.join("model_maps.png").exists());
    let _ = std::fs::remove_dir_all(&dir);
}
