//! Covariate scales `auto` (`src/estimators/covariate_scales.rs`) on a thermal run: the
//! emulator's thermal model (stu-sim: focal-plane shift with CCD temperature, plate scale with
//! optics temperature, both on an orbital cycle with the optics lagging) simulated in-process
//! with star colours that do not matter, learned by `calibrate` once with the hand-set scales
//! (the documented defaults, 50 px/mag, 10 px/C, 10 px/C) and once with `auto`, both scored
//! against the truth field at query points over the detector and the orbit.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use std::path::Path;
use stu_hil::estimators::gp::GpOptions;
use stu_hil::estimators::interface::InputScale;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::offline::calibrate;
use stu_hil::offline::calibrate_options::CalibrateOptions;
use stu_hil::offline::calibrate_options::EstimatorKind;
use stu_hil::offline::calibrate_options::SigmaChoice;
use stu_hil::support::rng::SimRng;

/// stu-sim's thermal terms at its default coefficients (`--ccd-shift-px-per-c 0.004,-0.003`,
/// `--plate-scale-ppm-per-c 10`) over larger swings than its defaults (10 deg C on both), on top
/// of the paper shape (0.1 px).
struct Thermal {
    base: ShapeField,
}

const CCD_MEAN_C: f64 = -5.0;
const OPTICS_MEAN_C: f64 = 20.0;
const SWING_C: f64 = 10.0;

impl Thermal {
    fn offset(&self, x: f64, y: f64, p: &Covariates) -> [f64; 2] {
        let b = self.base.offset_px(x, y, p);
        let dt = p.ccd_temp_c - CCD_MEAN_C;
        let k = 10e-6 * (p.optics_temp_c - OPTICS_MEAN_C);
        [b[0] + 0.004 * dt + k * x, b[1] - 0.003 * dt + k * y]
    }

    /// The covariates at an orbital phase (optics lagging by a ninth of the orbit) and colour.
    fn state(phase: f64, b_v: f64) -> Covariates {
        let tau = std::f64::consts::TAU;
        Covariates {
            b_v,
            ccd_temp_c: CCD_MEAN_C + SWING_C * (tau * phase).sin(),
            optics_temp_c: OPTICS_MEAN_C + SWING_C * (tau * (phase - 1.0 / 9.0)).sin(),
        }
    }
}

fn write_samples(path: &Path, field: &Thermal, n: usize, seed: u64) {
    let mut rng = SimRng::new(seed);
    let mut text =
        String::from("x_meas_px,y_meas_px,x_ref_px,y_ref_px,b_v,ccd_temp_c,optics_temp_c\n");
    for _ in 0..n {
        let p = Thermal::state(rng.uniform(), rng.uniform_in(-0.3, 2.0));
        let (x, y) = (rng.uniform_in(-255.0, 255.0), rng.uniform_in(-255.0, 255.0));
        let f = field.offset(x, y, &p);
        let (xm, ym) = (
            x + f[0] + 0.02 * rng.normal(),
            y + f[1] + 0.02 * rng.normal(),
        );
        text.push_str(&format!(
            "{xm:.6},{ym:.6},{x:.6},{y:.6},{:.4},{:.4},{:.4}\n",
            p.b_v, p.ccd_temp_c, p.optics_temp_c
        ));
    }
    std::fs::write(path, text).unwrap();
}

/// Query points: positions on a 15 x 15 grid (inset 24 px) at 8 orbital phases, random colour;
/// returns the truth at each.
fn write_query(path: &Path, field: &Thermal) -> Vec<[f64; 2]> {
    let mut rng = SimRng::new(99);
    let mut text = String::from("x_meas_px,y_meas_px,b_v,ccd_temp_c,optics_temp_c\n");
    let mut truth = Vec::new();
    for phase in 0..8 {
        for iy in 0..15 {
            for ix in 0..15 {
                let p = Thermal::state(phase as f64 / 8.0 + 0.03, rng.uniform_in(-0.3, 2.0));
                let (x, y) = (
                    -232.0 + 33.0 * ix as f64 + 1.0,
                    -232.0 + 33.0 * iy as f64 + 1.0,
                );
                let f = field.offset(x, y, &p);
                text.push_str(&format!(
                    "{:.9},{:.9},{},{},{}\n",
                    x + f[0],
                    y + f[1],
                    p.b_v,
                    p.ccd_temp_c,
                    p.optics_temp_c
                ));
                truth.push(f);
            }
        }
    }
    std::fs::write(path, text).unwrap();
    truth
}

fn rms_against_truth(predictions: &Path, truth: &[[f64; 2]]) -> f64 {
    let text = std::fs::read_to_string(predictions).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let (cx, cy) = (
        header.iter().position(|h| *h == "dx_px").unwrap(),
        header.iter().position(|h| *h == "dy_px").unwrap(),
    );
    let mut sum = 0.0;
    for (line, f) in lines.zip(truth) {
        let v: Vec<f64> = line.split(',').map(|t| t.parse().unwrap()).collect();
        sum += (v[cx] - f[0]).powi(2) + (v[cy] - f[1]).powi(2);
    }
    (sum / (2 * truth.len()) as f64).sqrt()
}

#[test]
fn auto_scales_match_or_beat_the_hand_set_scales_on_a_thermal_run() {
    let dir = std::env::temp_dir().join(format!("stu-hil-covariate-scales-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let detector = Detector::default();
    let field = Thermal {
        base: ShapeField::new(Shape::Paper, &detector, 0.1),
    };
    let (samples, query) = (dir.join("thermal.csv"), dir.join("query.csv"));
    write_samples(&samples, &field, 4500, 3);
    let truth = write_query(&query, &field);
    let run = |auto: [bool; 3], name: &str| {
        let predictions = dir.join(format!("{name}.pred.csv"));
        let options = CalibrateOptions {
            samples: samples.clone(),
            sigma: SigmaChoice::Auto {
                min_px: 4.0,
                max_px: 200.0,
            },
            estimator: EstimatorKind::Exact,
            detector,
            scale: InputScale::DEFAULT,
            scale_auto: auto,
            export_grid: None,
            grid_step_px: 8.0,
            query: Some(query.clone()),
            predictions: Some(predictions.clone()),
            gp: GpOptions::default(),
            s_curve_harmonics: None,
            large: Default::default(),
        };
        let report = calibrate::run(&options, |_| {}).unwrap();
        (report, rms_against_truth(&predictions, &truth))
    };
    let (fixed, fixed_rms) = run([false; 3], "fixed");
    let (auto, auto_rms) = run([true; 3], "auto");
    let chosen = auto.covariate_scales.expect("auto reports its choice");
    assert!(fixed.covariate_scales.is_none());
    eprintln!(
        "hand-set 50 px/mag, 10 px/C, 10 px/C: sigma {:.2} px, RMS vs truth {fixed_rms:.5} px",
        fixed.sigma_px
    );
    eprintln!(
        "{}",
        stu_hil::estimators::covariate_scales::describe(&chosen)
    );
    eprintln!(
        "auto: sigma {:.2} px, RMS vs truth {auto_rms:.5} px",
        auto.sigma_px
    );
    // Against the truth: the map the chosen scales give is at most 10% above the documented
    // 0.00640 px (docs/estimators.md, "Covariate scales") and at least 10% closer to the truth
    // than the hand-set scales' map (measured 16%: 0.00640 vs 0.00762 px).
    assert!(
        auto_rms <= 1.1 * 0.00640,
        "auto {auto_rms} px vs the documented 0.00640 px"
    );
    assert!(
        auto_rms <= 0.9 * fixed_rms,
        "auto {auto_rms} vs hand-set {fixed_rms}"
    );
    // Star colour does nothing here and the temperatures do: in pixels, colour's spread (2.3 mag
    // wide) weighs at most a quarter of either temperature's (20 deg C wide), where the
    // hand-set scales gave it 115 px against 200 px.
    let s = chosen.scale;
    let temperatures = (20.0 * s.ccd_px_per_c).min(20.0 * s.optics_px_per_c);
    assert!(
        temperatures > 0.0 && 2.3 * s.b_v_px_per_mag <= 0.25 * temperatures,
        "{s:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
