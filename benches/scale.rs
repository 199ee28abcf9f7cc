//! The scale benchmark (docs/benchmarks.md, "Calibrate at scale"): `calibrate` end to end on 10^5,
//! 10^6 and 10^7 samples.
//!
//! For each size it streams a samples CSV to a temporary directory with `stu-hil
//! simulate-samples` (the paper shape, 0.1 px, 0.02 px noise), then times `stu-hil calibrate`
//! with the default `--estimator auto` and `--sigma auto`, and reports the wall time, the CPU
//! time and the peak resident set of the calibrate process (`getrusage(RUSAGE_CHILDREN)` of a
//! wrapper that runs only that process), and the accuracy against the truth field: worst case
//! and RMS of `F(x) - E[Y | x + F(x)]` on the 101 x 101 grid inset 6 px (as
//! tests/calibrate_cli.rs scores).
//!
//! ```text
//! cargo bench --bench scale                          # 10^5, 10^6, 10^7
//! cargo bench --bench scale -- --sizes 100000,1000000
//! cargo bench --bench scale -- --sizes 0 --thermal 1000000   # the covariate run alone
//! ```
//!
//! `--thermal N` adds a covariate run (eq 22) of N rows: stu-sim's thermal terms (CCD shift
//! 0.004 / -0.003 px per C, 10 ppm per C plate scale, 10 C orbital swings with the optics
//! lagging a ninth of the orbit; the paper shape 0.1 px, 0.02 px noise) with the CCD and optics
//! temperature columns, generated here, calibrated with the defaults (covariate scales
//! 10 px/C) and scored against the truth on a 41 x 41 grid (inset 6 px) at 8 orbital phases.
//! Not run in CI (minutes); tests/calibrate_scale.rs exercises the same path at a small size.

// Measurement code, not the product: unwrap and expect allowed.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)]

use nix::sys::resource::{getrusage, UsageWho};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::Instant;
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::DistortionField;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::studies::scoring::ScoreGrid;

/// Set in the environment of the wrapper process that runs one measured command.
const CHILD_ENV: &str = "STU_HIL_BENCH_MEASURE";

/// What one measured command used.
struct Usage {
    wall_s: f64,
    cpu_s: f64,
    peak_rss_mb: f64,
}

/// Wrapper mode: run the command in argv, then print the child's CPU time and peak RSS.
fn measure_child(args: &[String]) -> ExitCode {
    let Some((program, rest)) = args.split_first() else {
        return ExitCode::FAILURE;
    };
    let status = match Command::new(program).args(rest).status() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("bench: cannot run {program}: {e}");
            return ExitCode::FAILURE;
        }
    };
    let Ok(usage) = getrusage(UsageWho::RUSAGE_CHILDREN) else {
        return ExitCode::FAILURE;
    };
    let seconds = |t: nix::sys::time::TimeVal| t.tv_sec() as f64 + t.tv_usec() as f64 * 1e-6;
    // ru_maxrss is in kilobytes on Linux.
    println!(
        "usage cpu_s={} maxrss_kb={}",
        seconds(usage.user_time()) + seconds(usage.system_time()),
        usage.max_rss()
    );
    if status.success() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

/// Run a command through the wrapper; its stderr is passed through.
fn measured(program: &Path, args: &[String]) -> Result<Usage, String> {
    let me = std::env::current_exe().map_err(|e| e.to_string())?;
    let started = Instant::now();
    let out = Command::new(me)
        .env(CHILD_ENV, "1")
        .arg(program)
        .args(args)
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(|e| e.to_string())?;
    let wall_s = started.elapsed().as_secs_f64();
    if !out.status.success() {
        return Err(format!("{} {} failed", program.display(), args.join(" ")));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let field = |key: &str| -> Option<f64> {
        text.split_whitespace()
            .find_map(|w| w.strip_prefix(key))
            .and_then(|v| v.parse().ok())
    };
    Ok(Usage {
        wall_s,
        cpu_s: field("cpu_s=").ok_or("no usage line")?,
        peak_rss_mb: field("maxrss_kb=").ok_or("no usage line")? / 1024.0,
    })
}

/// The query points (true position plus the truth field) and the truth there.
fn query(detector: &Detector, field: &ShapeField) -> (String, Vec<[f64; 2]>) {
    let axis = ScoreGrid::INSET_6.axis(detector);
    let mut text = String::from("x_meas_px,y_meas_px\n");
    let mut truth = Vec::new();
    for &y in &axis {
        for &x in &axis {
            let f = field.offset_px(x, y, &Covariates::default());
            text.push_str(&format!("{:.9},{:.9}\n", x + f[0], y + f[1]));
            truth.push(f);
        }
    }
    (text, truth)
}

/// Worst case and RMS of the residual `truth - predicted` (px).
fn score(predictions: &Path, truth: &[[f64; 2]]) -> Result<(f64, f64), String> {
    let text = std::fs::read_to_string(predictions).map_err(|e| e.to_string())?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .ok_or("empty predictions")?
        .split(',')
        .collect();
    let col = |name: &str| header.iter().position(|h| *h == name).ok_or("no column");
    let (dx, dy) = (col("dx_px")?, col("dy_px")?);
    let (mut worst, mut sum, mut n) = (0.0f64, 0.0, 0usize);
    for (line, t) in lines.zip(truth) {
        let f: Vec<&str> = line.split(',').collect();
        let d = [
            f[dx].parse::<f64>().map_err(|e| e.to_string())?,
            f[dy].parse::<f64>().map_err(|e| e.to_string())?,
        ];
        let r = ((t[0] - d[0]).powi(2) + (t[1] - d[1]).powi(2)).sqrt();
        worst = worst.max(r);
        sum += r * r;
        n += 1;
    }
    Ok((worst, (sum / n.max(1) as f64).sqrt()))
}

/// The thermal truth of `--thermal`: stu-sim's terms on the paper shape.
struct Thermal {
    base: ShapeField,
}

impl Thermal {
    const CCD_MEAN_C: f64 = -5.0;
    const OPTICS_MEAN_C: f64 = 20.0;
    const SWING_C: f64 = 10.0;

    fn offset(&self, x: f64, y: f64, p: &Covariates) -> [f64; 2] {
        let b = self.base.offset_px(x, y, p);
        let dt = p.ccd_temp_c - Self::CCD_MEAN_C;
        let k = 10e-6 * (p.optics_temp_c - Self::OPTICS_MEAN_C);
        [b[0] + 0.004 * dt + k * x, b[1] - 0.003 * dt + k * y]
    }

    fn state(phase: f64) -> Covariates {
        let tau = std::f64::consts::TAU;
        Covariates {
            b_v: 0.0,
            ccd_temp_c: Self::CCD_MEAN_C + Self::SWING_C * (tau * phase).sin(),
            optics_temp_c: Self::OPTICS_MEAN_C + Self::SWING_C * (tau * (phase - 1.0 / 9.0)).sin(),
        }
    }

    /// `n` rows at random positions and orbital phases, streamed to `path`.
    fn write_samples(&self, path: &Path, n: usize) -> std::io::Result<()> {
        use std::io::Write as _;
        let mut rng = stu_hil::support::rng::SimRng::new(23);
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(
            out,
            "x_meas_px,y_meas_px,x_ref_px,y_ref_px,ccd_temp_c,optics_temp_c"
        )?;
        for _ in 0..n {
            let p = Self::state(rng.uniform());
            let (x, y) = (rng.uniform_in(-255.0, 255.0), rng.uniform_in(-255.0, 255.0));
            let f = self.offset(x, y, &p);
            let (xm, ym) = (
                x + f[0] + 0.02 * rng.normal(),
                y + f[1] + 0.02 * rng.normal(),
            );
            writeln!(
                out,
                "{xm:.6},{ym:.6},{x:.6},{y:.6},{:.4},{:.4}",
                p.ccd_temp_c, p.optics_temp_c
            )?;
        }
        out.flush()
    }

    /// Query points over the detector at 8 orbital phases and the truth at each.
    fn query(&self, detector: &Detector) -> (String, Vec<[f64; 2]>) {
        let axis: Vec<f64> = ScoreGrid::INSET_6
            .axis(detector)
            .into_iter()
            .step_by(5)
            .collect();
        let mut text = String::from("x_meas_px,y_meas_px,ccd_temp_c,optics_temp_c\n");
        let mut truth = Vec::new();
        for phase in 0..8 {
            let p = Self::state(phase as f64 / 8.0 + 0.03);
            for &y in &axis {
                for &x in &axis {
                    let f = self.offset(x, y, &p);
                    text.push_str(&format!(
                        "{:.9},{:.9},{:.4},{:.4}\n",
                        x + f[0],
                        y + f[1],
                        p.ccd_temp_c,
                        p.optics_temp_c
                    ));
                    truth.push(f);
                }
            }
        }
        (text, truth)
    }
}

/// One measured `calibrate` run with the defaults: usage, worst and RMS against `truth`, and
/// the estimator chosen.
fn calibrate_run(
    bin: &Path,
    dir: &Path,
    name: &str,
    samples: &Path,
    query_path: &Path,
    truth: &[[f64; 2]],
) -> Result<(Usage, f64, f64, String), String> {
    let s = |p: &Path| p.display().to_string();
    let predictions = dir.join(format!("pred-{name}.csv"));
    let calibrate = measured(
        bin,
        &[
            "calibrate".into(),
            "--samples".into(),
            s(samples),
            "--export-grid".into(),
            s(&dir.join(format!("grid-{name}.csv"))),
            "--query".into(),
            s(query_path),
            "--predictions".into(),
            s(&predictions),
            "--progress".into(),
            "never".into(),
        ],
    )?;
    let (worst, rms) = score(&predictions, truth)?;
    let chosen = std::fs::read_to_string(dir.join(format!("grid-{name}.estimator.csv")))
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.split(',').nth(2) == Some("1"))
                .and_then(|l| l.split(',').next().map(str::to_string))
        })
        .unwrap_or_else(|| "?".into());
    Ok((calibrate, worst, rms, chosen))
}

fn run(sizes: &[usize], thermal: &[usize], keep: bool) -> Result<(), String> {
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_stu-hil"));
    let dir = std::env::temp_dir().join(format!("stu-hil-bench-scale-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let (query_text, truth) = query(&detector, &field);
    let query_path = dir.join("query.csv");
    std::fs::write(&query_path, query_text).map_err(|e| e.to_string())?;
    let s = |p: &Path| p.display().to_string();
    let mut rows = Vec::new();
    for &n in sizes.iter().filter(|n| **n > 0) {
        let samples = dir.join(format!("samples-{n}.csv"));
        let simulate = measured(
            &bin,
            &[
                "simulate-samples".into(),
                "--shape".into(),
                "paper".into(),
                "--noise".into(),
                "0.02".into(),
                "--count".into(),
                n.to_string(),
                "--seed".into(),
                "21".into(),
                "--out".into(),
                s(&samples),
            ],
        )?;
        let (calibrate, worst, rms, chosen) =
            calibrate_run(&bin, &dir, &n.to_string(), &samples, &query_path, &truth)?;
        let _ = std::fs::remove_file(&samples);
        rows.push((n, simulate, calibrate, worst, rms, chosen));
    }
    let mut thermal_rows = Vec::new();
    if !thermal.is_empty() {
        let model = Thermal {
            base: ShapeField::new(Shape::Paper, &detector, 0.1),
        };
        let (text, thermal_truth) = model.query(&detector);
        let thermal_query = dir.join("query-thermal.csv");
        std::fs::write(&thermal_query, text).map_err(|e| e.to_string())?;
        for &n in thermal {
            let samples = dir.join(format!("thermal-{n}.csv"));
            model
                .write_samples(&samples, n)
                .map_err(|e| format!("{}: {e}", samples.display()))?;
            let name = format!("thermal-{n}");
            let run = calibrate_run(&bin, &dir, &name, &samples, &thermal_query, &thermal_truth)?;
            let _ = std::fs::remove_file(&samples);
            thermal_rows.push((n, run));
        }
    }
    println!("\nscale benchmark (paper shape 0.1 px, noise 0.02 px, calibrate --estimator auto --sigma auto)");
    println!(
        "{:>10} | {:>12} {:>9} | {:>12} {:>10} {:>13} | {:>12} {:>10} | chosen",
        "samples",
        "simulate s",
        "sim MB",
        "calibrate s",
        "cpu s",
        "peak RSS MB",
        "worst px",
        "RMS px"
    );
    for (n, sim, cal, worst, rms, chosen) in &rows {
        println!(
            "{n:>10} | {:>12.2} {:>9.1} | {:>12.2} {:>10.2} {:>13.1} | {worst:>12.5} {rms:>10.5} | {chosen}",
            sim.wall_s, sim.peak_rss_mb, cal.wall_s, cal.cpu_s, cal.peak_rss_mb
        );
    }
    for (n, (cal, worst, rms, chosen)) in &thermal_rows {
        println!(
            "{:>10} | {:>12} {:>9} | {:>12.2} {:>10.2} {:>13.1} | {worst:>12.5} {rms:>10.5} | {chosen} (thermal, ccd and optics temperature)",
            n, "-", "-", cal.wall_s, cal.cpu_s, cal.peak_rss_mb
        );
    }
    for pair in rows.windows(2) {
        println!(
            "RMS at {} is {:.1}% lower than at {}",
            pair[1].0,
            100.0 * (1.0 - pair[1].4 / pair[0].4),
            pair[0].0
        );
    }
    if let Ok(load) = std::fs::read_to_string("/proc/loadavg") {
        println!("load average at the end: {}", load.trim());
    }
    if keep {
        println!("outputs kept in {}", dir.display());
    } else {
        let _ = std::fs::remove_dir_all(&dir);
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if std::env::var_os(CHILD_ENV).is_some() {
        return measure_child(&args);
    }
    let mut sizes = vec![100_000, 1_000_000, 10_000_000];
    let mut thermal = Vec::new();
    let mut keep = false;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--sizes" => {
                let parsed: Result<Vec<usize>, _> = it
                    .next()
                    .map(String::as_str)
                    .unwrap_or("")
                    .split(',')
                    .map(str::parse)
                    .collect();
                match parsed {
                    Ok(v) if !v.is_empty() => sizes = v,
                    _ => {
                        eprintln!("bench: --sizes takes a comma-separated list of counts");
                        return ExitCode::FAILURE;
                    }
                }
            }
            "--thermal" => {
                let parsed: Result<Vec<usize>, _> = it
                    .next()
                    .map(String::as_str)
                    .unwrap_or("")
                    .split(',')
                    .map(str::parse)
                    .collect();
                match parsed {
                    Ok(v) if !v.is_empty() => thermal = v,
                    _ => {
                        eprintln!("bench: --thermal takes a comma-separated list of counts");
                        return ExitCode::FAILURE;
                    }
                }
            }
            "--keep" => keep = true,
            // `cargo bench` passes --bench; other harness flags are ignored too.
            _ => {}
        }
    }
    match run(&sizes, &thermal, keep) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("bench: {e}");
            ExitCode::FAILURE
        }
    }
}
