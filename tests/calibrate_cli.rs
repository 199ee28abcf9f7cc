//! `stu-hil calibrate` end to end, as a user runs it: samples CSV in, corrected queries and a
//! distortion grid out, scored against the truth field that made the samples.

use std::path::{Path, PathBuf};
use std::process::Command;
use stu_hil::detector::Detector;
use stu_hil::distortion::{Covariates, DistortionField, Shape, ShapeField};
use stu_hil::scoring::ScoreGrid;

fn stu_hil() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stu-hil"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stu-hil-calibrate-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn read_column(path: &Path, name: &str) -> Vec<f64> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect()
}

/// Issue 2 "done when": `--sigma auto` on data like the reproduction's (n = 4500, noise 0.02 px,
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
        let axis = ScoreGrid::INSET_6.axis(&detector);
        let mut query = String::from("x_meas_px,y_meas_px\n");
        let mut truth = Vec::new();
        for &y in &axis {
            for &x in &axis {
                let f = field.offset_px(x, y, &Covariates::default());
                query.push_str(&format!("{:.9},{:.9}\n", x + f[0], y + f[1]));
                truth.push(f);
            }
        }
        let query_path = dir.join(format!("{shape}.query.csv"));
        std::fs::write(&query_path, query).unwrap();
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
        let (dx, dy) = (
            read_column(&predictions, "dx_px"),
            read_column(&predictions, "dy_px"),
        );
        let mut worst: f64 = 0.0;
        let mut sum_sq = 0.0;
        for (k, f) in truth.iter().enumerate() {
            let r = [f[0] - dx[k], f[1] - dy[k]];
            worst = worst.max(r[0].abs()).max(r[1].abs());
            sum_sq += r[0] * r[0] + r[1] * r[1];
        }
        let rms = (sum_sq / (2 * truth.len()) as f64).sqrt();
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
