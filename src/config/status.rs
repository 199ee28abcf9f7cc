//! `[status]`: the status line and the metrics endpoint.

use serde::Deserialize;

/// `[status]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StatusFile {
    /// Seconds between status lines (0: none).
    pub every_s: f64,
    /// Prometheus text endpoint, e.g. `127.0.0.1:9464` (off when absent).
    pub metrics_listen: Option<String>,
}

impl Default for StatusFile {
    fn default() -> Self {
        Self {
            every_s: 5.0,
            metrics_listen: None,
        }
    }
}
