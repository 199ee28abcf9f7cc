//! `stu-sim`: the star tracker emulator. Argument parsing and a call; the emulator
//! lives in the modules below. See sim/README.md for the truth CSV and how to connect.
//!
//! # Layout
//! - [`cli`]: clap arguments, validated into a `Config`.
//! - [`scene`]: attitude profiles, mounting (eq 2, 5-6), stars on the detector, paper mode.
//! - [`truth`]: the truth field `F(x, y, p)` with temperature terms and S-curve, noise (eq 12-13).
//! - [`faults`]: corrupted, dropped, truncated frames, garbage, misidentified stars.
//! - [`transport`]: pty, serial device, SocketCAN, out-file.
//! - [`slcan_adapter`]: the emulated USB-CAN adapter in slcan mode.
//! - [`reference`](mod@reference): the CCSDS reference-attitude feed over UDP.
//! - [`truth_csv`]: the truth CSV writer.
//! - [`shutdown`]: SIGINT/SIGTERM/SIGHUP to an orderly stop.
//! - [`emulator`]: the loop tying them together.

mod cli;
mod emulator;
mod error;
mod faults;
mod reference;
mod scene;
mod shutdown;
mod slcan_adapter;
mod transport;
mod truth;
mod truth_csv;

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let stop = shutdown::install();
    let config = match cli::Args::parse().into_config() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("stu-sim: {e}");
            return ExitCode::from(2);
        }
    };
    match emulator::run(config, &stop) {
        Ok(s) => {
            println!(
                "stu-sim: done exposures={} delivered={}",
                s.exposures, s.delivered
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("stu-sim: {e}");
            ExitCode::FAILURE
        }
    }
}
