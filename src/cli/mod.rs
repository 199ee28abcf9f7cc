//! The command line of `stu-hil`: every clap type, each command's flags turned into the library's
//! options or configuration overrides, and logging. `main.rs` parses and dispatches.
//!
//! - [`run`]: `run`, the daemon (flags to configuration overrides).
//! - [`calibrate`]: `calibrate`; [`calibrate_record`]: `calibrate-record`.
//! - [`model`]: `model inspect | export-grid | merge`.
//! - [`simulate`]: `simulate-samples`; [`reproduce`]: `reproduce`.
//! - [`demo`], [`bench`](mod@bench), [`case2`]: the studies' options.
//! - [`detector`]: the detector flags; [`outputs`]: outputs that would overwrite an input.
//! - [`logging`]: `tracing` on stderr.

pub mod bench;
pub mod calibrate;
pub mod calibrate_record;
pub mod case2;
pub mod demo;
pub mod detector;
pub mod logging;
pub mod model;
pub mod outputs;
pub mod reproduce;
pub mod run;
pub mod simulate;

use crate::cli::calibrate::CalibrateArgs;
use crate::cli::model::ModelCommand;
use crate::cli::reproduce::ReproduceArgs;
use crate::cli::run::RunArgs;
use crate::cli::simulate::SimulateArgs;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "stu-hil",
    version,
    about = "Star tracker hardware-in-the-loop: learn and correct focal-plane distortion with a GRNN"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Reproduce the paper's section 5 example: a table over seeds and noise levels, and figures.
    Reproduce(ReproduceArgs),
    /// Fit a GRNN to a samples CSV; export the learned map as a distortion grid; correct queries.
    Calibrate(CalibrateArgs),
    /// Write a samples CSV like the paper's example (known attitude) for a chosen distortion.
    SimulateSamples(SimulateArgs),
    /// The live daemon: read a tracker, learn and correct its distortion, forward attitude.
    Run(Box<RunArgs>),
    /// Inspect, export or merge learned models (checkpoint files).
    #[command(subcommand)]
    Model(ModelCommand),
    /// No hardware, no config: the emulator on a real pty and the daemon learning from it,
    /// then a before/after table and the true and learned maps.
    Demo(crate::cli::demo::DemoArgs),
    /// Measure the daemon: latency at 100 Hz over a pty, and replay throughput.
    Bench(crate::cli::bench::BenchArgs),
    /// Learn a map from a recorded raw telemetry stream (no truth needed): external (with a
    /// reference CSV), bootstrap or self; export it as a grid or a checkpoint.
    CalibrateRecord(crate::cli::calibrate_record::CalibrateRecordArgs),
    /// Calibration without a reference attitude: Case 1 (external) vs Case 2 (bootstrap, self)
    /// on the same emulator recordings; tables and residual maps.
    Case2(crate::cli::case2::Case2Args),
}
