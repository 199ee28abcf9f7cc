//! The `stu-hil` command line: argument parsing and a call into the library; exit codes are
//! decided here and nowhere else.

use clap::Parser;
use std::process::ExitCode;
use stu_hil::cli::{Cli, Command};

fn main() -> ExitCode {
    // The daemon's signal handlers go in before anything else, argument parsing included, so a
    // signal sent while it starts is acted on once it runs instead of killing it.
    if std::env::args_os().nth(1).is_some_and(|a| a == "run") {
        if let Err(e) = stu_hil::daemon::signals::install() {
            eprintln!("stu-hil: cannot install the signal handlers: {e}");
            return ExitCode::FAILURE;
        }
    }
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Reproduce(args) => stu_hil::cli::reproduce::run_reproduce(args),
        Command::Calibrate(args) => stu_hil::cli::calibrate::run_calibrate(args),
        Command::SimulateSamples(args) => stu_hil::cli::simulate::run_simulate(args),
        Command::Run(args) => stu_hil::cli::run::run_daemon(*args),
        Command::Model(command) => stu_hil::cli::model::run_model(command),
        Command::Demo(args) => stu_hil::studies::demo::run_demo(args),
        Command::Bench(args) => stu_hil::studies::bench::run_bench(args),
        Command::Case2(args) => stu_hil::studies::case2_study::run_case2(args),
        Command::CalibrateRecord(args) => {
            stu_hil::offline::calibrate_record::run_calibrate_record(args)
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("stu-hil: {message}");
            ExitCode::FAILURE
        }
    }
}
