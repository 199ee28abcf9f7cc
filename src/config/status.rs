//! `[status]`: the status line and the metrics endpoint.

use crate::config::error::{address, key_error, ConfigError};
use serde::Deserialize;
use std::net::SocketAddr;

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

impl StatusFile {
    /// Check `[status]` and resolve the metrics endpoint's address (`None`: off).
    pub(crate) fn validate(&self) -> Result<Option<SocketAddr>, ConfigError> {
        if !(self.every_s.is_finite() && self.every_s >= 0.0) {
            return Err(key_error("status.every_s", "must be a non-negative number"));
        }
        self.metrics_listen
            .as_deref()
            .map(|a| address("status.metrics_listen", a))
            .transpose()
    }
}
