//! `stu-hil calibrate-record`: its options.

use std::path::PathBuf;

/// Options of `stu-hil calibrate-record`.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateRecordArgs {
    /// The recorded raw telemetry stream (as `stu-sim --out-file` writes it).
    #[arg(long)]
    pub record: PathBuf,
    /// Byte format of the recording: `uart` (ICD-UART frames) or `slcan` (slcan lines of ICD-CAN
    /// frames).
    #[arg(long, default_value = "uart")]
    pub protocol: String,
    /// Learning source: `external` (needs --references), `bootstrap` or `self`.
    #[arg(long, default_value = "bootstrap")]
    pub learning: String,
    /// Reference attitudes for `external`: a CSV with `exposure` and `q_stu_icrs_w,x,y,z`
    /// columns (other columns ignored; repeated exposures take the first row).
    #[arg(long)]
    pub references: Option<PathBuf>,
    /// Julian year at tracker time tag 0 (proper motion epoch).
    #[arg(long, default_value_t = 2026.0)]
    pub epoch: f64,
    /// Kernel width of the bounded model, px.
    #[arg(long, default_value_t = 15.0)]
    pub sigma: f64,
    /// `bootstrap`: radius gamma of N0, px.
    #[arg(long, default_value_t = crate::pipeline::bootstrap::DEFAULT_N0_RADIUS_PX)]
    pub n0_radius_px: f64,
    /// `bootstrap`: prior attitude, `solution`, `tracker` or `propagated`.
    #[arg(long, default_value = "solution")]
    pub bootstrap_prior: String,
    /// `bootstrap`: centroids the updates fit, `corrected` or `raw` (as the paper writes it).
    #[arg(long, default_value = "corrected")]
    pub bootstrap_positions: String,
    /// Write the learned map as a distortion grid CSV
    /// (x_px,y_px,dx_px,dy_px,n_eff,se_x_px,se_y_px).
    #[arg(long)]
    pub export_grid: Option<PathBuf>,
    /// Largest spacing of the exported grid, px.
    #[arg(long, default_value_t = 8.0)]
    pub grid_step: f64,
    /// Also save the model as a checkpoint (`stu-hil run --checkpoint` resumes from it).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
}
