//! `stu-hil calibrate-record`: offline calibration from a truth-free recording of a tracker.
//!
//! Input is what a real tracker gives: its raw telemetry stream as recorded (UART frames or
//! slcan lines, e.g. `stu-sim --out-file` or a capture of the serial line), the shipped
//! catalogue, and the epoch of tracker time 0 (for proper motion). The recording is replayed
//! through the daemon's own [`Pipeline`] in one of the three learning sources:
//! - `external`: the paper's Case 1, with reference attitudes from a CSV (`exposure` and
//!   `q_stu_icrs_w,x,y,z` by name: an emulator truth CSV or a bench attitude log);
//! - `bootstrap`: the paper's Case 2 (section 3.2, [`crate::pipeline::bootstrap`]), no reference at
//!   all;
//! - `self`: the exposure's own solution, no reference at all.
//!
//! Case 2 sources use the rigid-free gauge ([`crate::estimators::grnn::gauge`]). The learned map is
//! written as a distortion grid (a prior map for `stu-hil run`) and, optionally, as a checkpoint
//! the daemon resumes from.

use crate::cli::calibrate_record::CalibrateRecordArgs;
use crate::estimators::grnn::gauge::Gauge;
use crate::estimators::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
use crate::estimators::interface::ErrorEstimator;
use crate::measurement::catalog::Catalog;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::DistortionGrid;
use crate::measurement::geometry::quat_from_wxyz;
use crate::pipeline::bootstrap::{BootstrapSettings, Positions, PriorSource};
use crate::pipeline::{LearningSource, Pipeline, PipelineSettings};
use crate::support::csvio::CsvTable;
use nalgebra::UnitQuaternion;
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use stu_protocols::slcan::SlcanCanDecoder;
use stu_protocols::uart::UartDecoder;
use stu_protocols::{TelemetryDecoder, TelemetryEvent};

/// Reference attitudes by exposure counter from a CSV.
fn read_references(path: &Path) -> Result<HashMap<u32, UnitQuaternion<f64>>, String> {
    let table = CsvTable::read(path).map_err(|e| e.to_string())?;
    table.require_rows().map_err(|e| e.to_string())?;
    let mut cols = [0usize; 5];
    for (slot, name) in cols.iter_mut().zip([
        "exposure",
        "q_stu_icrs_w",
        "q_stu_icrs_x",
        "q_stu_icrs_y",
        "q_stu_icrs_z",
    ]) {
        *slot = table.require_column(name).map_err(|e| e.to_string())?;
    }
    let mut out = HashMap::new();
    for row in 0..table.len() {
        let v = |k: usize| table.number(row, cols[k]).map_err(|e| e.to_string());
        let exposure = v(0)?;
        if !(exposure >= 0.0 && exposure <= f64::from(u32::MAX) && exposure.fract() == 0.0) {
            return Err(table
                .invalid(row, format!("exposure {exposure} is not a counter"))
                .to_string());
        }
        let q = [v(1)?, v(2)?, v(3)?, v(4)?];
        let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
        if !(0.5..1.5).contains(&norm) {
            return Err(table
                .invalid(row, format!("quaternion norm {norm:.6} is not close to 1"))
                .to_string());
        }
        out.entry(exposure as u32)
            .or_insert_with(|| quat_from_wxyz(q));
    }
    Ok(out)
}

/// Run `calibrate-record`: replay, learn, report, export.
pub fn run_calibrate_record(args: CalibrateRecordArgs) -> Result<(), String> {
    let source = learning_source(&args)?;
    let references = match (source, &args.references) {
        (LearningSource::External, Some(path)) => Some(read_references(path)?),
        (LearningSource::External, None) => {
            return Err("--learning external needs --references CSV".into())
        }
        _ => None,
    };
    check_numbers(&args)?;
    let bootstrap = bootstrap_settings(&args)?;
    let events = decode_record(&args)?;
    let detector = Detector::default();
    let mut model =
        OnlineGrnn::new(OnlineGrnnConfig::new(detector), args.sigma).map_err(|e| e.to_string())?;
    model.set_gauge(match source {
        LearningSource::External => Gauge::Free,
        _ => Gauge::RigidFree,
    });
    let catalog = Arc::new(Catalog::hipparcos().map_err(|e| e.to_string())?);
    let settings = PipelineSettings {
        detector,
        q_stu_body: UnitQuaternion::identity(),
        epoch_jyear: args.epoch,
        noise: crate::pipeline::NoiseModel::default(),
        gate: crate::measurement::attitude::Gate::default(),
        max_learn_error_px: 2.0,
        refresh_every_samples: 300,
    };
    let mut pipeline = Pipeline::new(catalog, settings, model, source).with_bootstrap(bootstrap);
    let counts = replay(&mut pipeline, &events, references.as_ref());
    if counts.exposures == 0 {
        return Err(format!(
            "{}: no exposure decoded ({} bad frames): is --protocol right?",
            args.record.display(),
            counts.bad
        ));
    }
    pipeline.model_mut().refresh();
    report(
        &args,
        &pipeline,
        source,
        &counts,
        &bootstrap,
        references.is_some(),
    );
    export(&args, pipeline.model(), &detector)
}

/// `--learning`: one of the sources that learn (`off` is refused).
fn learning_source(args: &CalibrateRecordArgs) -> Result<LearningSource, String> {
    match LearningSource::parse(&args.learning) {
        Some(
            s @ (LearningSource::External
            | LearningSource::Bootstrap
            | LearningSource::SelfSolution),
        ) => Ok(s),
        _ => Err(format!(
            "--learning {}: expected external, bootstrap or self",
            args.learning
        )),
    }
}

/// `--sigma`, `--n0-radius-px` and `--epoch`, each in its range.
fn check_numbers(args: &CalibrateRecordArgs) -> Result<(), String> {
    if !(args.sigma.is_finite() && args.sigma > 0.0) {
        return Err(format!(
            "--sigma {}: must be a positive number of px",
            args.sigma
        ));
    }
    if !(args.n0_radius_px.is_finite() && args.n0_radius_px > 0.0) {
        return Err(format!(
            "--n0-radius-px {}: must be positive",
            args.n0_radius_px
        ));
    }
    if !(args.epoch.is_finite() && (1900.0..2200.0).contains(&args.epoch)) {
        return Err(format!(
            "--epoch {}: not a plausible Julian year",
            args.epoch
        ));
    }
    Ok(())
}

/// The bootstrap's radius, prior and positions from the command line.
fn bootstrap_settings(args: &CalibrateRecordArgs) -> Result<BootstrapSettings, String> {
    Ok(BootstrapSettings {
        n0_radius_px: args.n0_radius_px,
        prior: PriorSource::parse(&args.bootstrap_prior).ok_or_else(|| {
            format!(
                "--bootstrap-prior {}: expected solution, tracker or propagated",
                args.bootstrap_prior
            )
        })?,
        positions: Positions::parse(&args.bootstrap_positions).ok_or_else(|| {
            format!(
                "--bootstrap-positions {}: expected corrected or raw",
                args.bootstrap_positions
            )
        })?,
    })
}

/// Read the recording and decode it whole with the decoder `--protocol` names.
fn decode_record(args: &CalibrateRecordArgs) -> Result<Vec<TelemetryEvent>, String> {
    let mut decoder: Box<dyn TelemetryDecoder> = match args.protocol.as_str() {
        "uart" => Box::new(UartDecoder::new()),
        "slcan" => Box::new(SlcanCanDecoder::default()),
        other => return Err(format!("--protocol {other}: expected uart or slcan")),
    };
    let bytes =
        std::fs::read(&args.record).map_err(|e| format!("{}: {e}", args.record.display()))?;
    let mut events = Vec::new();
    decoder.push(&bytes, 0, &mut events);
    decoder.poll_timeouts(u64::MAX, &mut events);
    Ok(events)
}

/// What a replay went through: exposures, bad frames, and exposures without a reference.
struct ReplayCounts {
    exposures: u64,
    bad: u64,
    unmatched: u64,
}

/// Replay the events through the pipeline: every exposure corrected, then learned from its
/// reference (`references` given) or from itself.
fn replay(
    pipeline: &mut Pipeline,
    events: &[TelemetryEvent],
    references: Option<&HashMap<u32, UnitQuaternion<f64>>>,
) -> ReplayCounts {
    let mut counts = ReplayCounts {
        exposures: 0,
        bad: 0,
        unmatched: 0,
    };
    let mut learned = Vec::new();
    for event in events {
        match event {
            TelemetryEvent::Exposure(e) => {
                counts.exposures += 1;
                let out = pipeline.correct(e);
                learned.clear();
                match references {
                    Some(refs) => match refs.get(&e.counter) {
                        Some(q) => {
                            pipeline.learn(&out, q, &mut learned);
                        }
                        None => counts.unmatched += 1,
                    },
                    None => {
                        pipeline.learn_autonomous(&out, &mut learned);
                    }
                }
            }
            TelemetryEvent::BadFrame(_) => counts.bad += 1,
            _ => {}
        }
    }
    counts
}

/// Print what it learned: the counts, the bootstrap's and the references' own, and the rigid
/// component the gauge projected out.
fn report(
    args: &CalibrateRecordArgs,
    pipeline: &Pipeline,
    source: LearningSource,
    counts: &ReplayCounts,
    bootstrap: &BootstrapSettings,
    external: bool,
) {
    let c = *pipeline.counters();
    let b = *pipeline.bootstrap_counters();
    println!(
        "calibrate-record: {} exposures ({} bad frames), {} samples learned with {}, {} outliers, {} attitude failures",
        counts.exposures,
        counts.bad,
        c.samples_learned,
        source.name(),
        c.samples_outlier,
        c.attitude_failures
    );
    if source == LearningSource::Bootstrap {
        println!(
            "  bootstrap: {} references, {} exposures with no N0 star, {} without a prior (gamma {} px, prior {}, {} centroids)",
            b.references,
            b.no_n0_star,
            b.no_prior,
            args.n0_radius_px,
            bootstrap.prior.name(),
            bootstrap.positions.name()
        );
    }
    if external {
        println!(
            "  external: {} exposures without a reference",
            counts.unmatched
        );
    }
    let model = pipeline.model();
    let removed = model.gauge_removed();
    if model.gauge() == Gauge::RigidFree {
        println!(
            "  rigid component projected out: shift {:.4}, {:.4} px, roll {:.2}\" (absorbed by the attitude)",
            removed.shift_px[0],
            removed.shift_px[1],
            removed.roll_rad.to_degrees() * 3600.0
        );
    }
}

/// Write the learned map (`--export-grid`) and the checkpoint (`--checkpoint`) asked for.
fn export(
    args: &CalibrateRecordArgs,
    model: &OnlineGrnn,
    detector: &Detector,
) -> Result<(), String> {
    if let Some(path) = &args.export_grid {
        let p = Covariates::default();
        let grid = DistortionGrid::sample(detector, args.grid_step, |x, y| {
            model.estimate(x, y, &p).unwrap_or([0.0, 0.0])
        });
        let grid =
            crate::estimators::uncertainty::attach_bounded(&grid, model, &p, true).unwrap_or(grid);
        crate::support::atomic_file::write_atomic(path, grid.to_csv().as_bytes())
            .map_err(|e| format!("{}: {e}", path.display()))?;
        println!("  learned map: {}", path.display());
    }
    if let Some(path) = &args.checkpoint {
        crate::estimators::checkpoint::save(path, model).map_err(|e| e.to_string())?;
        println!("  checkpoint: {}", path.display());
    }
    Ok(())
}
