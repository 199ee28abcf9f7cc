//! `stu-hil calibrate` end to end, as a user runs it: samples CSV in, corrected queries and a
//! distortion grid out, scored against the truth field that made the samples.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod calibrate_support;

use calibrate_support::{read_column, score_predictions, stu_hil, write_truth_query};
use std::path::PathBuf;
use stu_hil::estimators::gp::{GpHyper, GpOptions};
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::studies::scoring::ScoreGrid;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stu-hil-calibrate-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `--sigma auto` on data like the reproduction's (n = 4500, noise 0.02 px,
/// smooth 0.1 px shapes) leaves worst < 0.025 px and RMS < 0.005 px on the 101x101 grid inset
/// 6 px from the edge. The residual is `r = F(x) - E[Y | x + F(x)]`, F the truth field.
#[test]
fn auto_sigma_meets_the_accuracy_targets_on_several_shapes() {
    let detector = Detector::default();
    let dir = scratch("shapes");
    for (shape, seed) in [
        ("paper", 11),
        ("radial", 12),
        ("legendre:1", 13),
        ("legendre:2", 14),
    ] {
        let samples = dir.join(format!("{shape}.samples.csv"));
        let status = stu_hil()
            .args([
                "simulate-samples",
                "--shape",
                shape,
                "--noise",
                "0.02",
                "--count",
                "4500",
            ])
            .args(["--seed", &seed.to_string(), "--out"])
            .arg(&samples)
            .status()
            .unwrap();
        assert!(status.success());
        let field = ShapeField::new(Shape::parse(shape).unwrap(), &detector, 0.1);
        let query_path = dir.join(format!("{shape}.query.csv"));
        let truth = write_truth_query(&query_path, &field, &detector);
        let predictions = dir.join(format!("{shape}.pred.csv"));
        let grid = dir.join(format!("{shape}.grid.csv"));
        let out = stu_hil()
            .args([
                "calibrate",
                "--estimator",
                "exact",
                "--sigma",
                "auto",
                "--samples",
            ])
            .arg(&samples)
            .arg("--query")
            .arg(&query_path)
            .arg("--predictions")
            .arg(&predictions)
            .arg("--export-grid")
            .arg(&grid)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{stderr}");
        assert!(
            stderr.contains("n = 4500") && stderr.contains("leave-one-out"),
            "{stderr}"
        );
        let (worst, rms) = score_predictions(&predictions, &truth);
        eprintln!("{shape}: worst {worst:.4} px, RMS {rms:.4} px (inset 6 px)");
        assert!(
            worst < 0.025 && rms < 0.005,
            "{shape}: worst {worst:.4} px, RMS {rms:.4} px"
        );
        // The grid covers the detector edge to edge with a step of at most 8 px.
        let gx = read_column(&grid, "x_px");
        assert_eq!(gx.len(), 65 * 65);
        assert_eq!((gx[0], gx[64]), (-256.0, 256.0));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_is_named_precisely_and_writes_nothing() {
    let dir = scratch("bad");
    let grid = dir.join("grid.csv");
    let cases = [
        (
            "missing.csv",
            "x_meas_px,y_meas_px,x_ref_px\n1,2,3\n",
            "no column `y_ref_px`",
        ),
        (
            "nan.csv",
            "x_meas_px,y_meas_px,x_ref_px,y_ref_px\n1,2,1,2\n3,NaN,3,4\n",
            "nan.csv:3: column `y_meas_px` holds `NaN`",
        ),
        (
            "text.csv",
            "x_meas_px,y_meas_px,x_ref_px,y_ref_px\n1,2,1,abc\n",
            "text.csv:2: column `y_ref_px` holds `abc`",
        ),
        ("empty.csv", "", "empty"),
        (
            "header.csv",
            "x_meas_px,y_meas_px,x_ref_px,y_ref_px\n",
            "no data rows",
        ),
        (
            "off.csv",
            "x_meas_px,y_meas_px,x_ref_px,y_ref_px\n900,0,900,0\n1,1,1,1\n",
            "off.csv:2: measured position (900, 0) px is off",
        ),
    ];
    for (name, text, expected) in cases {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let out = stu_hil()
            .args(["calibrate", "--samples"])
            .arg(&path)
            .arg("--export-grid")
            .arg(&grid)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name} accepted");
        assert!(
            stderr.contains(expected) && stderr.contains(name),
            "{name}: {stderr}"
        );
        assert!(!grid.exists(), "{name}: output written");
    }
    // Extra columns are ignored with one warning.
    let path = dir.join("extra.csv");
    let mut text = String::from("x_meas_px,y_meas_px,x_ref_px,y_ref_px,note\n");
    for i in 0..50 {
        let x = -200.0 + 8.0 * i as f64;
        text.push_str(&format!("{x},{},{},{},{i}\n", -x, x - 0.05, -x + 0.02));
    }
    std::fs::write(&path, text).unwrap();
    let out = stu_hil()
        .args(["calibrate", "--sigma", "30", "--samples"])
        .arg(&path)
        .arg("--export-grid")
        .arg(&grid)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert_eq!(
        stderr.matches("ignoring columns note").count(),
        1,
        "{stderr}"
    );
    // Every sample has Y = (0.05, -0.02): the map is that constant everywhere (convex combination).
    let dx = read_column(&grid, "dx_px");
    assert!(dx.iter().all(|v| (v - 0.05).abs() < 1e-6));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Per shape of the six-shape `auto` test below: the seed of its samples and the hyperparameters
/// per axis that `calibrate`'s marginal-likelihood searches found for the `gp` and the `gp-trend`
/// candidate on them (printed by the full tier's searched run).
type ShapeHyper = (&'static str, u64, [[GpHyper; 2]; 2]);

const fn hyper(length_px: f64, signal_var_px2: f64, noise_var_px2: f64) -> GpHyper {
    GpHyper {
        signal_var_px2,
        length_px,
        noise_var_px2,
    }
}

const SEARCHED_HYPER: [ShapeHyper; 6] = [
    (
        "paper",
        11,
        [
            [
                hyper(
                    165.09007189281547,
                    0.004062222362920392,
                    0.0003957647223826531,
                ),
                hyper(
                    172.378184051533,
                    0.004642519588373304,
                    0.0003921079248513615,
                ),
            ],
            [
                hyper(
                    1896.2043048533951,
                    3.969675960554599e-6,
                    0.0003949204962560104,
                ),
                hyper(
                    9.187304471976402,
                    1.9626167734101773e-5,
                    0.00037737178035763164,
                ),
            ],
        ],
    ),
    (
        "radial",
        12,
        [
            [
                hyper(
                    92.41928922364322,
                    0.003540991151226532,
                    0.0004115514297104058,
                ),
                hyper(
                    93.09707258571939,
                    0.004213247187921433,
                    0.0004156854510174378,
                ),
            ],
            [
                hyper(
                    1891.9005090777644,
                    4.075135939890906e-6,
                    0.00040541211012789537,
                ),
                hyper(
                    386.6626090826207,
                    4.089777309472294e-6,
                    0.0004068686967607603,
                ),
            ],
        ],
    ),
    (
        "legendre:1",
        13,
        [
            [
                hyper(
                    224.9699243233616,
                    0.018440136539471293,
                    0.0004007791177136541,
                ),
                hyper(
                    240.34084830122464,
                    0.06737361253197177,
                    0.00040303801837169407,
                ),
            ],
            [
                hyper(
                    211.09429338889794,
                    4.021066488845989e-6,
                    0.00040003304779355676,
                ),
                hyper(
                    1578.8730721245527,
                    4.027611197064716e-6,
                    0.0004006841436117729,
                ),
            ],
        ],
    ),
    (
        "legendre:2",
        14,
        [
            [
                hyper(
                    200.04183463419852,
                    0.003719020611301038,
                    0.00038896841377833127,
                ),
                hyper(
                    178.75148856125662,
                    0.0018904359230946719,
                    0.00041327049674045203,
                ),
            ],
            [
                hyper(
                    1598.6335899624257,
                    3.905293261418059e-6,
                    0.00038851542749323117,
                ),
                hyper(
                    51.60383451874296,
                    4.122432800109163e-6,
                    0.0004101174058987209,
                ),
            ],
        ],
    ),
    (
        "legendre:4242",
        15,
        [
            [
                hyper(
                    159.44188094913952,
                    0.00509906824188141,
                    0.00040632327445224586,
                ),
                hyper(
                    223.38788256124488,
                    0.014578988466328442,
                    0.0003963913290985925,
                ),
            ],
            [
                hyper(
                    13.872599714807123,
                    4.052984936900687e-6,
                    0.00040320843275463096,
                ),
                hyper(
                    1452.5244737116082,
                    3.972467469892836e-6,
                    0.000395198207652133,
                ),
            ],
        ],
    ),
    (
        "legendre:5077",
        16,
        [
            [
                hyper(
                    231.59559530406707,
                    0.007532738080152312,
                    0.0004026006671386911,
                ),
                hyper(
                    200.3779270348364,
                    0.004619987422077271,
                    0.00040441400917153795,
                ),
            ],
            [
                hyper(
                    3209.6547336012663,
                    4.020727121777366e-6,
                    0.0003999992860929834,
                ),
                hyper(
                    2118.0727543077583,
                    4.0592945920900685e-6,
                    0.0004038361444830832,
                ),
            ],
        ],
    ),
];

/// The estimator chosen by the data: n = 4 500, 0.02 px noise, the four built-in 0.1 px
/// shapes and two random ones (legendre:4242 and legendre:5077, seeds fixed before any tuning),
/// scored against the truth field on the 101 x 101 grid inset 6 px and edge to edge. What `auto`
/// picks (every candidate fitted and ranked by leave-one-out RMS, as `calibrate` does, at its
/// default options) leaves worst <= 0.010 px and RMS <= 0.0022 px inset 6 px (no shape measured
/// against scikit-learn's result instead), edge to edge worst <= 0.02 px, and is never more than 5%
/// worse than the best single candidate, in worst case and in RMS.
///
/// The full tier runs the GP candidates' marginal-likelihood searches on all six shapes (80% of
/// the time: about 75 s of CPU per shape here). The fast tier runs one random shape with the GP
/// hyperparameters given ([`SEARCHED_HYPER`], what those searches found): the fits, the
/// leave-one-out ranking and the scores against the truth are then those of `calibrate`'s
/// defaults, and the search itself is tested on the paper shape in `tests/calibrate_gp.rs`
/// (against scikit-learn's likelihood, and `auto` end to end).
#[test]
#[ignore = "full tier: six shapes with the GP searches, about 6 minutes"]
fn auto_estimator_meets_the_accuracy_bars_on_six_shapes_searched() {
    auto_estimator_on_shapes(true, &SEARCHED_HYPER);
}

#[test]
fn auto_estimator_meets_the_accuracy_bars_on_a_random_shape_at_given_hyperparameters() {
    let one: Vec<ShapeHyper> = SEARCHED_HYPER
        .into_iter()
        .filter(|(shape, _, _)| *shape == "legendre:5077")
        .collect();
    assert_eq!(one.len(), 1);
    auto_estimator_on_shapes(false, &one);
}

/// Fit every candidate on each shape (with the GP searches when `search`, else at the given
/// hyperparameters) and hold what `auto` picks to the bars above.
fn auto_estimator_on_shapes(search: bool, shapes: &[ShapeHyper]) {
    use stu_hil::estimators::grnn::exact::ExactGrnn;
    use stu_hil::estimators::interface::InputScale;
    use stu_hil::estimators::select::fit_candidates_with;
    use stu_hil::studies::scoring::{residual_field, summarize};

    let detector = Detector::default();
    let p = Covariates::default();
    let dir = scratch(if search { "six-shapes" } else { "two-shapes" });
    for &(shape, seed, searched) in shapes {
        let path = dir.join(format!("{}.samples.csv", shape.replace(':', "-")));
        let status = stu_hil()
            .args(["simulate-samples", "--shape", shape, "--noise", "0.02"])
            .args(["--count", "4500", "--seed", &seed.to_string(), "--out"])
            .arg(&path)
            .status()
            .unwrap();
        assert!(status.success());
        let samples = stu_hil::offline::samples::read_samples(&path, &detector)
            .unwrap()
            .samples;
        let field = ShapeField::new(Shape::parse(shape).unwrap(), &detector, 0.1);
        let model = ExactGrnn::from_samples(&samples, InputScale::POSITION_ONLY, 1.0);
        // calibrate's default sigma search range.
        let fixed = |hyper: [GpHyper; 2]| GpOptions {
            hyper: (!search).then_some(hyper),
            ..GpOptions::default()
        };
        let all = fit_candidates_with(
            &model,
            &samples,
            4.0,
            200.0,
            &fixed(searched[0]).without_trend(),
            &fixed(searched[1]).with_trend(),
        )
        .unwrap()
        .unwrap();
        eprintln!("{shape}: GP hyperparameters {:?}", all.gp_hyper);
        let scores: Vec<(f64, f64, f64)> = all
            .fitted
            .iter()
            .map(|e| {
                let inset = summarize(&residual_field(
                    &field,
                    Some(e.as_ref()),
                    &detector,
                    &ScoreGrid::INSET_6,
                    &p,
                ));
                let edge = summarize(&residual_field(
                    &field,
                    Some(e.as_ref()),
                    &detector,
                    &ScoreGrid::EDGE_TO_EDGE,
                    &p,
                ));
                (inset.worst_px, inset.rms_px, edge.worst_px)
            })
            .collect();
        for (c, s) in all.selection.candidates.iter().zip(&scores) {
            eprintln!(
                "{shape}: {:<12} LOO {:.5} worst {:.5} RMS {:.5} edge worst {:.5} px",
                c.name, c.loo_rms_px, s.0, s.1, s.2
            );
        }
        let chosen = all.selection.chosen;
        let auto = scores[chosen];
        let name = all.selection.chosen().name;
        assert!(
            auto.0 <= 0.010 && auto.1 <= 0.0022,
            "{shape}: auto ({name}) worst {:.5} RMS {:.5} px",
            auto.0,
            auto.1
        );
        assert!(
            auto.2 <= 0.02,
            "{shape}: auto ({name}) edge worst {:.5} px",
            auto.2
        );
        let best_worst = scores.iter().map(|s| s.0).fold(f64::INFINITY, f64::min);
        let best_rms = scores.iter().map(|s| s.1).fold(f64::INFINITY, f64::min);
        assert!(
            auto.0 <= 1.05 * best_worst && auto.1 <= 1.05 * best_rms,
            "{shape}: auto ({name}) {auto:?}, best worst {best_worst:.5} RMS {best_rms:.5}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
