//! `stu-hil case2`: the measured comparison of Case 1 (`external`) with the two Case 2 modes
//! (`bootstrap`, `self`) behind the tables of docs/case2.md.
//!
//! Each scenario is recorded once by the real emulator (`stu-sim --out-file --truth`, honest
//! tracker, `--no-tracker-attitude` unless the tracker prior is measured), then every learning
//! mode replays the same recording through the pure [`Pipeline`] in process (no pty: the
//! acceptance tests in `tests/case2.rs` confirm a subset over a pty). Scoring is
//! [`crate::studies::case2`]: the gauge-free residual of the map on a 101 x 101 grid of true
//! positions (positions not learned from, so a hold profile is scored where it did not look), the
//! gauge-free residual per exposure on the stars of the last third (slew), and the forwarded
//! attitude against truth with and without one constant rotation removed.

use crate::cli::case2::Case2Args;
use crate::estimators::grnn::gauge::Gauge;
use crate::estimators::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
use crate::estimators::interface::ErrorEstimator;
use crate::measurement::catalog::Catalog;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::DistortionField;
use crate::measurement::distortion::DistortionGrid;
use crate::measurement::distortion::Shape;
use crate::measurement::distortion::ShapeField;
use crate::measurement::geometry::quat_from_wxyz;
use crate::pipeline::bootstrap::{BootstrapSettings, Positions, PriorSource, DEFAULT_N0_RADIUS_PX};
use crate::pipeline::loo_reference::{ReferenceWeights, SelfReferenceSettings};
use crate::pipeline::{LearningSource, Pipeline, PipelineSettings};
use crate::studies::case2::{
    attitude_stats, gauge_free_rms, grid_gauge_free, AttitudeStats, StarVector,
};
use crate::support::csvio::CsvTable;
use crate::support::figures::Map;
use nalgebra::{UnitQuaternion, Vector3};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use stu_protocols::uart::UartDecoder;
use stu_protocols::{Exposure, TelemetryDecoder, TelemetryEvent};

/// Exposures between two grid scores of the map.
const SCORE_EVERY: u64 = 100;
/// Grid points per side for the gauge-free map score.
const GRID_POINTS: usize = 101;
/// Worst-case amplitude of every truth distortion, px.
const AMPLITUDE_PX: f64 = 0.1;

/// The truth distortion of a scenario.
#[derive(Debug, Clone)]
enum Truth {
    Shape(Shape),
    /// A grid file (sampled from a Legendre field, not zero at the centre).
    Grid(PathBuf),
}

#[derive(Debug, Clone)]
struct Scenario {
    truth: Truth,
    label: String,
    nea_px: f64,
    hold: bool,
    tracker_attitude: bool,
}

impl Scenario {
    fn name(&self) -> String {
        format!(
            "{} / NEA {} px / {}",
            self.label,
            self.nea_px,
            if self.hold { "hold" } else { "slew" }
        )
    }
}

/// One recording: the decoded exposures and the truth.
struct Recording {
    exposures: Vec<Exposure>,
    /// True `q_stu_icrs` per exposure counter.
    truth_q: HashMap<u32, UnitQuaternion<f64>>,
    /// Distortion `d` (distorted minus true, px) per (exposure, reported HIP), correctly
    /// identified stars only.
    distortion: HashMap<(u32, u32), [f64; 2]>,
    field: Box<dyn DistortionField>,
}

/// One learning configuration to replay.
#[derive(Debug, Clone, Copy)]
struct ModeSpec {
    source: LearningSource,
    bootstrap: BootstrapSettings,
}

impl ModeSpec {
    fn plain(source: LearningSource) -> Self {
        Self {
            source,
            bootstrap: BootstrapSettings::default(),
        }
    }
}

/// What one replay measured.
struct ModeResult {
    /// `(exposures, gauge-free grid residual px)` every [`SCORE_EVERY`] exposures.
    curve: Vec<(u64, f64)>,
    /// Attitude statistics per checkpoint window.
    windows: Vec<AttitudeStats>,
    /// Gauge-free residual per exposure on the stars of the last third.
    stars_last_third_px: f64,
    /// Exposures with a bootstrapped reference / with no N0 star.
    bootstrap_refs: u64,
    no_n0: u64,
    model: OnlineGrnn,
}

impl ModeResult {
    fn at(&self, n: u64) -> f64 {
        self.curve
            .iter()
            .rev()
            .find(|(k, _)| *k <= n)
            .map_or(f64::NAN, |(_, r)| *r)
    }
}

/// The estimator of a tracker with learning off: no estimate anywhere.
struct NoCorrection;

impl ErrorEstimator for NoCorrection {
    fn estimate(&self, _: f64, _: f64, _: &Covariates) -> Option<[f64; 2]> {
        None
    }
}

fn emulator_binary() -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("cannot locate this executable: {e}"))?;
    let sim = exe.with_file_name("stu-sim");
    if sim.exists() {
        Ok(sim)
    } else {
        Err(format!(
            "{} not found: build it with `cargo build --release --bins`",
            sim.display()
        ))
    }
}

/// Record a scenario with the emulator and read it back.
fn record(
    sim: &Path,
    dir: &Path,
    s: &Scenario,
    exposures: u64,
    seed: u64,
    detector: &Detector,
) -> Result<Recording, String> {
    let (raw, truth) = (dir.join("raw.bin"), dir.join("truth.csv"));
    let mut cmd = Command::new(sim);
    cmd.args(["--rate", "0", "--exposure-interval", "0.01"])
        .args(["--exposures", &exposures.to_string()])
        .args(["--seed", &seed.to_string()])
        .args(["--nea-px", &s.nea_px.to_string()])
        .args([
            "--plate-scale-ppm-per-c",
            "0",
            "--ccd-shift-px-per-c",
            "0,0",
        ])
        .args(["--amplitude-px", &AMPLITUDE_PX.to_string()])
        .arg("--out-file")
        .arg(&raw)
        .arg("--truth")
        .arg(&truth);
    if s.hold {
        cmd.args(["--profile", "hold", "--jitter-arcsec", "2"]);
    } else {
        cmd.args(["--profile", "slew", "--slew-rate", "0.2"]);
    }
    if !s.tracker_attitude {
        cmd.arg("--no-tracker-attitude");
    }
    let field: Box<dyn DistortionField> = match &s.truth {
        Truth::Shape(shape) => {
            cmd.args(["--distortion", &shape.name()]);
            Box::new(ShapeField::new(shape.clone(), detector, AMPLITUDE_PX))
        }
        Truth::Grid(path) => {
            cmd.arg("--distortion-grid").arg(path);
            Box::new(DistortionGrid::read_csv(path).map_err(|e| e.to_string())?)
        }
    };
    let out = cmd
        .stdout(std::process::Stdio::null())
        .status()
        .map_err(|e| format!("cannot run {}: {e}", sim.display()))?;
    if !out.success() {
        return Err(format!("stu-sim failed on {}", s.name()));
    }
    let bytes = std::fs::read(&raw).map_err(|e| format!("{}: {e}", raw.display()))?;
    let mut decoder = UartDecoder::new();
    let mut events = Vec::new();
    decoder.push(&bytes, 0, &mut events);
    let exposures: Vec<Exposure> = events
        .into_iter()
        .filter_map(|e| match e {
            TelemetryEvent::Exposure(x) => Some(x),
            _ => None,
        })
        .collect();
    let table = CsvTable::read(&truth).map_err(|e| e.to_string())?;
    let col = |name: &str| table.require_column(name).map_err(|e| e.to_string());
    let c = [
        "exposure",
        "hip",
        "hip_reported",
        "x_true_px",
        "y_true_px",
        "x_dist_px",
        "y_dist_px",
        "q_stu_icrs_w",
        "q_stu_icrs_x",
        "q_stu_icrs_y",
        "q_stu_icrs_z",
    ]
    .map(col);
    let mut idx = [0usize; 11];
    for (slot, c) in idx.iter_mut().zip(c) {
        *slot = c?;
    }
    let mut truth_q = HashMap::new();
    let mut distortion = HashMap::new();
    for row in 0..table.len() {
        let v = |k: usize| table.number(row, idx[k]).map_err(|e| e.to_string());
        let exposure = v(0)? as u32;
        let (hip, reported) = (v(1)? as u32, v(2)? as u32);
        if hip == reported {
            distortion.insert((exposure, reported), [v(5)? - v(3)?, v(6)? - v(4)?]);
        }
        truth_q
            .entry(exposure)
            .or_insert(quat_from_wxyz([v(7)?, v(8)?, v(9)?, v(10)?]));
    }
    let _ = std::fs::remove_file(&truth);
    let _ = std::fs::remove_file(&raw);
    Ok(Recording {
        exposures,
        truth_q,
        distortion,
        field,
    })
}

/// The daemon's default pipeline settings (config.rs defaults).
fn pipeline_settings(detector: Detector) -> PipelineSettings {
    PipelineSettings {
        detector,
        q_stu_body: UnitQuaternion::identity(),
        epoch_jyear: 2026.0,
        noise: crate::pipeline::NoiseModel::default(),
        gate: crate::measurement::attitude::Gate::default(),
        max_learn_error_px: 2.0,
        refresh_every_samples: 300,
    }
}

/// Replay a recording through one learning mode.
fn replay(
    rec: &Recording,
    catalog: &Arc<Catalog>,
    spec: ModeSpec,
    study: &Study,
    checkpoints: &[u64],
) -> Result<ModeResult, String> {
    let sigma_px = study.sigma_px;
    let detector = Detector::default();
    let mut model =
        OnlineGrnn::new(OnlineGrnnConfig::new(detector), sigma_px).map_err(|e| e.to_string())?;
    model.set_gauge(match spec.source {
        LearningSource::SelfSolution | LearningSource::Bootstrap => study.case2_gauge,
        LearningSource::External | LearningSource::Off => Gauge::Free,
    });
    let mut pipeline = Pipeline::new(
        catalog.clone(),
        pipeline_settings(detector),
        model,
        spec.source,
    )
    .with_bootstrap(spec.bootstrap)
    .with_self_reference(study.self_reference);
    let total = rec.exposures.len() as u64;
    let p = Covariates::default();
    let mut curve = Vec::new();
    let mut windows = Vec::new();
    let mut errors: Vec<Vector3<f64>> = Vec::new();
    let mut stars = Vec::new();
    let mut next_checkpoint = 0;
    let mut scratch = Vec::new();
    for (k, exposure) in rec.exposures.iter().enumerate() {
        let k = k as u64 + 1;
        let out = pipeline.correct(exposure);
        let truth = rec.truth_q.get(&exposure.counter);
        if let (Some(a), Some(q_true)) = (&out.attitude, truth) {
            errors.push(crate::measurement::attitude::error_vector(
                &a.q_stu_icrs,
                q_true,
            ));
        }
        if 3 * k > 2 * total {
            for s in out.stars.iter() {
                if let Some(d) = rec.distortion.get(&(exposure.counter, s.hip)) {
                    let dhat = [s.x_meas_px - s.x_corr_px, s.y_meas_px - s.y_corr_px];
                    stars.push(StarVector {
                        exposure: u64::from(exposure.counter),
                        x_px: s.x_meas_px,
                        y_px: s.y_meas_px,
                        v: [d[0] - dhat[0], d[1] - dhat[1]],
                    });
                }
            }
        }
        scratch.clear();
        match spec.source {
            LearningSource::External => {
                if let Some(q) = truth {
                    pipeline.learn(&out, q, &mut scratch);
                }
            }
            _ => {
                pipeline.learn_autonomous(&out, &mut scratch);
            }
        }
        if k % SCORE_EVERY == 0 || k == total {
            pipeline.model_mut().refresh();
            let (r, _) = grid_gauge_free(
                rec.field.as_ref(),
                pipeline.model() as &dyn ErrorEstimator,
                &detector,
                GRID_POINTS,
                &p,
            );
            curve.push((k, r));
        }
        if next_checkpoint < checkpoints.len() && k == checkpoints[next_checkpoint] {
            windows.push(attitude_stats(&errors));
            errors.clear();
            next_checkpoint += 1;
        }
    }
    let c = *pipeline.bootstrap_counters();
    Ok(ModeResult {
        curve,
        windows,
        stars_last_third_px: gauge_free_rms(&stars).0,
        bootstrap_refs: c.references,
        no_n0: c.no_n0_star,
        model: pipeline.model().clone(),
    })
}

/// Settings shared by every replay of a study.
struct Study {
    sigma_px: f64,
    case2_gauge: Gauge,
    self_reference: SelfReferenceSettings,
}

/// The first checkpoint from which `mode` stays within 1.2x of `reference`.
fn within(mode: &ModeResult, reference: &ModeResult) -> Option<u64> {
    let mut first = None;
    for ((n, r), (_, r1)) in mode.curve.iter().zip(&reference.curve) {
        if *r <= 1.2 * r1 {
            first.get_or_insert(*n);
        } else {
            first = None;
        }
    }
    first
}

/// Residual magnitude map of a model (one rigid motion over the grid removed).
fn residual_map(truth: &dyn DistortionField, model: &OnlineGrnn, title: String) -> Map {
    let detector = Detector::default();
    let h = detector.half_extent_px();
    let n = GRID_POINTS;
    let p = Covariates::default();
    let mut points = Vec::with_capacity(n * n);
    for iy in 0..n {
        for ix in 0..n {
            let x = -h + 2.0 * h * ix as f64 / (n - 1) as f64;
            let y = -h + 2.0 * h * iy as f64 / (n - 1) as f64;
            let d = truth.offset_px(x, y, &p);
            let e = model.estimate(x + d[0], y + d[1], &p).unwrap_or([0.0; 2]);
            points.push((x, y, [d[0] - e[0], d[1] - e[1]]));
        }
    }
    let mut fit = crate::estimators::grnn::gauge::RigidFit::new();
    for (x, y, r) in &points {
        fit.add(*x, *y, *r, 1.0);
    }
    let motion = fit.solve().unwrap_or_default();
    let values = points
        .iter()
        .map(|(x, y, r)| {
            let g = motion.at(*x, *y);
            (r[0] - g[0]).hypot(r[1] - g[1])
        })
        .collect();
    Map {
        title,
        values,
        side: n,
        half_extent_px: h,
        limit: AMPLITUDE_PX / 2.0,
        unit: "px".into(),
    }
}

fn mode_name(spec: &ModeSpec) -> &'static str {
    match (spec.source, spec.bootstrap.positions) {
        (LearningSource::Bootstrap, Positions::Raw) => "bootstrap-raw",
        (source, _) => source.name(),
    }
}

/// Run the study and write `out/case2/tables.md` and the residual maps.
pub fn run_case2(args: Case2Args) -> Result<(), String> {
    let sim = emulator_binary()?;
    let study = study_settings(&args)?;
    std::fs::create_dir_all(&args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    let detector = Detector::default();
    let catalog = Arc::new(Catalog::hipparcos().map_err(|e| e.to_string())?);
    let grid_path = write_grid_truth(&args.out, &detector)?;
    let n = args.exposures.max(10);
    let checkpoints: Vec<u64> = [300, 1_000, 3_000, n]
        .into_iter()
        .filter(|&c| c <= n)
        .collect();
    let heads: Vec<String> = checkpoints.iter().map(|c| c.to_string()).collect();
    let run = Case2Run {
        args: &args,
        sim,
        study,
        catalog,
        detector,
        n,
        checkpoints,
        heads: heads.join(" / "),
    };
    let (residual_table, attitude_table) = run.mode_tables(truths(args.quick, &grid_path))?;
    // Sensitivity to gamma, on a centre-zero shape and on the grid (not zero at the centre),
    // and to the prior source (with the tracker's own attitude in the telemetry).
    let gamma_table = run.gamma_table(truths(args.quick, &grid_path))?;
    let text = format!(
        "## Case 1 vs Case 2: residual distortion\n\n{residual_table}\n## Attitude error against truth\n\n{attitude_table}\n## Bootstrap: gamma and prior\n\n{gamma_table}"
    );
    let path = args.out.join("tables.md");
    crate::support::atomic_file::write_atomic(&path, text.as_bytes())
        .map_err(|e| format!("{}: {e}", path.display()))?;
    println!("{text}");
    eprintln!(
        "case2: tables in {}, maps residual-*.svg/png",
        path.display()
    );
    Ok(())
}

/// The replay settings the command line gives, checked.
fn study_settings(args: &Case2Args) -> Result<Study, String> {
    let study = Study {
        sigma_px: args.sigma_px,
        case2_gauge: Gauge::parse(&args.case2_gauge).ok_or_else(|| {
            format!(
                "--case2-gauge {}: expected free or rigid-free",
                args.case2_gauge
            )
        })?,
        self_reference: SelfReferenceSettings {
            exclusion_px: args.self_exclusion_px,
            weights: ReferenceWeights::parse(&args.self_reference_weights).ok_or_else(|| {
                format!(
                    "--self-reference-weights {}: expected map-count or noise",
                    args.self_reference_weights
                )
            })?,
        },
    };
    if !(args.self_exclusion_px.is_finite() && args.self_exclusion_px >= 0.0) {
        return Err(format!(
            "--self-exclusion-px {}: expected a length >= 0 px",
            args.self_exclusion_px
        ));
    }
    Ok(study)
}

/// Write the grid truth into `out`: a Legendre field sampled on an 8 px grid (not zero at the
/// centre). Returns its path.
fn write_grid_truth(out: &Path, detector: &Detector) -> Result<PathBuf, String> {
    let grid_path = out.join("truth-grid-legendre5.csv");
    let legendre = ShapeField::new(Shape::Legendre(5), detector, AMPLITUDE_PX);
    let grid = DistortionGrid::sample(detector, 8.0, |x, y| {
        legendre.offset_px(x, y, &Covariates::default())
    });
    crate::support::atomic_file::write_atomic(&grid_path, grid.to_csv().as_bytes())
        .map_err(|e| format!("{}: {e}", grid_path.display()))?;
    Ok(grid_path)
}

/// The truths a table covers, with their labels: the paper's shape alone with `--quick`, else
/// also the radial shape and the grid at `grid_path`.
fn truths(quick: bool, grid_path: &Path) -> Vec<(Truth, String)> {
    if quick {
        vec![(Truth::Shape(Shape::Paper), "paper".to_string())]
    } else {
        vec![
            (Truth::Shape(Shape::Paper), "paper".to_string()),
            (Truth::Shape(Shape::Radial), "radial".to_string()),
            (
                Truth::Grid(grid_path.to_path_buf()),
                "grid (legendre:5)".to_string(),
            ),
        ]
    }
}

/// What every table of the study shares: the emulator, the catalogue, the replay settings, and
/// the exposures recorded with the checkpoints they are scored at.
struct Case2Run<'a> {
    args: &'a Case2Args,
    /// The `stu-sim` binary.
    sim: PathBuf,
    study: Study,
    catalog: Arc<Catalog>,
    detector: Detector,
    /// Exposures per recording.
    n: u64,
    checkpoints: Vec<u64>,
    /// The checkpoints as a table heading, `300 / 1000 / ...`.
    heads: String,
}

impl Case2Run<'_> {
    /// The residual and attitude tables: every learning mode replayed on every scenario
    /// (truth, noise, slew or hold), and the residual maps of the paper's slew at 0.05 px.
    fn mode_tables(&self, truths: Vec<(Truth, String)>) -> Result<(String, String), String> {
        let quick = self.args.quick;
        let noises: &[f64] = if quick { &[0.05] } else { &[0.02, 0.05] };
        let holds: &[bool] = if quick { &[false] } else { &[false, true] };
        let modes = [
            ModeSpec::plain(LearningSource::Off),
            ModeSpec::plain(LearningSource::External),
            ModeSpec::plain(LearningSource::Bootstrap),
            ModeSpec {
                source: LearningSource::Bootstrap,
                bootstrap: BootstrapSettings {
                    positions: Positions::Raw,
                    ..BootstrapSettings::default()
                },
            },
            ModeSpec::plain(LearningSource::SelfSolution),
        ];
        let mut residual_table = String::new();
        let mut attitude_table = String::new();
        let _ = writeln!(
            residual_table,
            "| scenario | distortion d(0) px / gauge-free RMS px | mode | residual at {} (px, grid, gauge-free) | stars, last third | within 1.2x of external from |",
            self.heads
        );
        let _ = writeln!(residual_table, "| --- | --- | --- | --- | --- | --- |");
        let _ = writeln!(
            attitude_table,
            "| scenario | mode | cross / roll RMS (\") in windows ending {} | same, one constant rotation removed |",
            self.heads
        );
        let _ = writeln!(attitude_table, "| --- | --- | --- | --- |");
        for (truth, label) in &truths {
            for &nea in noises {
                for &hold in holds {
                    let s = Scenario {
                        truth: truth.clone(),
                        label: label.clone(),
                        nea_px: nea,
                        hold,
                        tracker_attitude: false,
                    };
                    eprintln!("case2: {}", s.name());
                    let rec = record(
                        &self.sim,
                        &self.args.out,
                        &s,
                        self.n,
                        self.args.seed,
                        &self.detector,
                    )?;
                    let results: Vec<ModeResult> = modes
                        .iter()
                        .map(|m| replay(&rec, &self.catalog, *m, &self.study, &self.checkpoints))
                        .collect::<Result<_, _>>()?;
                    self.scenario_rows(
                        &s,
                        &rec,
                        &modes,
                        &results,
                        &mut residual_table,
                        &mut attitude_table,
                    );
                    if matches!(truth, Truth::Shape(Shape::Paper)) && nea == 0.05 && !hold {
                        self.write_residual_maps(&rec, &modes, &results)?;
                    }
                }
            }
        }
        Ok((residual_table, attitude_table))
    }

    /// One scenario's rows of the residual and attitude tables, a row per mode.
    fn scenario_rows(
        &self,
        s: &Scenario,
        rec: &Recording,
        modes: &[ModeSpec],
        results: &[ModeResult],
        residual_table: &mut String,
        attitude_table: &mut String,
    ) {
        let p0 = Covariates::default();
        let d0 = rec.field.offset_px(0.0, 0.0, &p0);
        let (_, d_rms) = grid_gauge_free(
            rec.field.as_ref(),
            &NoCorrection,
            &self.detector,
            GRID_POINTS,
            &p0,
        );
        let external = &results[1];
        for (spec, r) in modes.iter().zip(results) {
            let res: Vec<String> = self
                .checkpoints
                .iter()
                .map(|&c| format!("{:.4}", r.at(c)))
                .collect();
            let reach = match spec.source {
                LearningSource::Bootstrap | LearningSource::SelfSolution => {
                    match within(r, external) {
                        Some(k) => k.to_string(),
                        None => format!("not reached by {}", self.n),
                    }
                }
                _ => "-".into(),
            };
            let stars = if s.hold {
                "-".to_string()
            } else {
                format!("{:.4}", r.stars_last_third_px)
            };
            let _ = writeln!(
                residual_table,
                "| {} | {:.3} / {:.4} | {} | {} | {} | {} |",
                s.name(),
                d0[0].hypot(d0[1]),
                d_rms,
                mode_name(spec),
                res.join(" / "),
                stars,
                reach
            );
            let raw: Vec<String> = r
                .windows
                .iter()
                .map(|w| format!("{:.2} / {:.1}", w.cross_rms_arcsec, w.roll_rms_arcsec))
                .collect();
            let aligned: Vec<String> = r
                .windows
                .iter()
                .map(|w| {
                    format!(
                        "{:.2} / {:.1}",
                        w.cross_rms_aligned_arcsec, w.roll_rms_aligned_arcsec
                    )
                })
                .collect();
            let _ = writeln!(
                attitude_table,
                "| {} | {} | {} | {} |",
                s.name(),
                mode_name(spec),
                raw.join(" ; "),
                aligned.join(" ; ")
            );
        }
    }

    /// The residual maps of every learning mode (all but `off`) on one recording.
    fn write_residual_maps(
        &self,
        rec: &Recording,
        modes: &[ModeSpec],
        results: &[ModeResult],
    ) -> Result<(), String> {
        for (spec, r) in modes.iter().zip(results).skip(1) {
            let map = residual_map(
                rec.field.as_ref(),
                &r.model,
                format!(
                    "residual |d - d_hat| after {} exposures, {} (paper 0.1 px, slew, NEA 0.05 px; one rigid motion removed)",
                    self.n,
                    mode_name(spec)
                ),
            );
            map.write(&self.args.out, &format!("residual-{}", mode_name(spec)))
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    }

    /// The bootstrap's sensitivity table: gamma and the prior source, raw and corrected
    /// positions, on slews with the tracker's own attitude in the telemetry.
    fn gamma_table(&self, truths: Vec<(Truth, String)>) -> Result<String, String> {
        let mut gamma_table = String::new();
        let _ = writeln!(
            gamma_table,
            "| distortion (slew, NEA 0.05 px) | prior | positions | gamma px | exposures with an N0 star | residual at {} (px, grid) | stars, last third | cross / roll RMS (\"), last window |",
            self.heads
        );
        let _ = writeln!(
            gamma_table,
            "| --- | --- | --- | --- | --- | --- | --- | --- |"
        );
        let mut specs = Vec::new();
        for positions in [Positions::Raw, Positions::Corrected] {
            for gamma in [25.0, 50.0, 100.0, 150.0, 256.0] {
                specs.push((PriorSource::Solution, gamma, positions));
            }
        }
        for positions in [Positions::Raw, Positions::Corrected] {
            specs.push((PriorSource::Tracker, DEFAULT_N0_RADIUS_PX, positions));
            specs.push((PriorSource::Propagated, DEFAULT_N0_RADIUS_PX, positions));
        }
        for (truth, label) in truths {
            let s = Scenario {
                truth,
                label,
                nea_px: 0.05,
                hold: false,
                tracker_attitude: true,
            };
            eprintln!("case2: gamma and prior, {}", s.name());
            let rec = record(
                &self.sim,
                &self.args.out,
                &s,
                self.n,
                self.args.seed,
                &self.detector,
            )?;
            for &(prior, gamma, positions) in &specs {
                let spec = ModeSpec {
                    source: LearningSource::Bootstrap,
                    bootstrap: BootstrapSettings {
                        n0_radius_px: gamma,
                        prior,
                        positions,
                    },
                };
                let r = replay(&rec, &self.catalog, spec, &self.study, &self.checkpoints)?;
                let res: Vec<String> = self
                    .checkpoints
                    .iter()
                    .map(|&c| format!("{:.4}", r.at(c)))
                    .collect();
                let last = r.windows.last().copied().unwrap_or_default();
                let _ = writeln!(
                    gamma_table,
                    "| {} | {} | {} | {gamma} | {:.1}% | {} | {:.4} | {:.2} / {:.1} |",
                    s.label,
                    prior.name(),
                    positions.name(),
                    100.0 * r.bootstrap_refs as f64 / (r.bootstrap_refs + r.no_n0).max(1) as f64,
                    res.join(" / "),
                    r.stars_last_third_px,
                    last.cross_rms_arcsec,
                    last.roll_rms_arcsec
                );
            }
        }
        Ok(gamma_table)
    }
}
