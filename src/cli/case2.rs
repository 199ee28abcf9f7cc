//! `stu-hil case2`: its options.

use std::path::PathBuf;

/// Options of `stu-hil case2`.
#[derive(Debug, Clone, clap::Args)]
pub struct Case2Args {
    /// Output directory: tables (markdown) and residual maps.
    #[arg(long, default_value = "out/case2")]
    pub out: PathBuf,
    /// Exposures per recording (checkpoints at 300, 1 000, 3 000 and this).
    #[arg(long, default_value_t = 10_000)]
    pub exposures: u64,
    /// Only the paper distortion, one noise level and the slew (a quick look).
    #[arg(long)]
    pub quick: bool,
    /// Fixed sigma of every mode's model, px (one value for all, so the modes compare).
    #[arg(long, default_value_t = 20.0)]
    pub sigma_px: f64,
    /// Emulator seed.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Gauge of the self and bootstrap models: `rigid-free` (their default) or `free` (the map
    /// keeps whatever rigid component the loop gives it).
    #[arg(long, default_value = "rigid-free")]
    pub case2_gauge: String,
    /// `self`: stars this near the learned star are left out of its reference, px
    /// (`learning.self_exclusion_px`; 0: plain leave-one-out).
    #[arg(long, default_value_t = crate::pipeline::loo_reference::DEFAULT_SELF_EXCLUSION_PX)]
    pub self_exclusion_px: f64,
    /// `self`: weights of the reference's stars, `map-count` or `noise`
    /// (`learning.self_reference_weights`).
    #[arg(long, default_value = "map-count")]
    pub self_reference_weights: String,
}
