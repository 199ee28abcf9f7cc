//! Why the daemon could not start: the one error `run` returns.

use crate::estimators::checkpoint::CheckpointError;
use crate::estimators::grnn::online::OnlineConfigError;
use thiserror::Error;

/// Why the daemon could not start (fatal; runtime faults are counted, not returned).
#[derive(Debug, Error)]
pub enum DaemonError {
    #[error("checkpoint: {0}")]
    Checkpoint(#[from] CheckpointError),
    #[error("model: {0}")]
    Model(#[from] OnlineConfigError),
    #[error("prior map: {0}")]
    Prior(#[from] crate::support::csvio::CsvError),
    #[error("prior map {path}: node ({x_px}, {y_px}) px has offset ({dx_px}, {dy_px}) px, beyond the bound of {bound_px} px (model.prior_max_offset_px); a distortion map of this tracker should not move a star that far")]
    PriorBound {
        path: std::path::PathBuf,
        x_px: f64,
        y_px: f64,
        dx_px: f64,
        dy_px: f64,
        bound_px: f64,
    },
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
}

pub(super) fn io_error(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> DaemonError {
    let what = what.into();
    move |source| DaemonError::Io { what, source }
}
