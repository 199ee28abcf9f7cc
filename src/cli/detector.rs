//! `--detector-*` flags shared by `calibrate` and `simulate-samples`.

use crate::measurement::detector::Detector;

/// The detector, shared by several subcommands.
#[derive(clap::Args, Clone, Copy)]
pub struct DetectorArgs {
    /// Detector pixels per side.
    #[arg(long, default_value_t = 512)]
    pixels: u32,
    /// Full field of view per side, degrees.
    #[arg(long, default_value_t = 8.0)]
    fov_deg: f64,
}

impl DetectorArgs {
    /// The detector these flags describe, or what is wrong with them.
    pub fn detector(&self) -> Result<Detector, String> {
        Detector::new(self.pixels, self.fov_deg).map_err(|e| e.to_string())
    }
}
