//! `stu-hil demo`: its options.

use std::path::PathBuf;

/// Options of the demo (all have defaults: `stu-hil demo` alone is the intended use).
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Exposures to simulate (at 10 Hz simulated time: 600 = one minute).
    #[arg(long, default_value_t = 600)]
    pub exposures: u64,
    /// Wall-clock exposure rate of the emulator, Hz (faster than real time is fine).
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Truth distortion of the emulator: `paper`, `radial` or `legendre[:SEED]`.
    #[arg(long, default_value = "paper")]
    pub shape: String,
    /// Worst-case truth distortion, px.
    #[arg(long, default_value_t = 0.1)]
    pub amplitude: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Directory for the logs, truth, checkpoint and maps.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
}
