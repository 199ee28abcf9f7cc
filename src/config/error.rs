//! Why a configuration cannot be used, and the checks that name the key in their errors.

use std::net::SocketAddr;
use std::path::PathBuf;
use thiserror::Error;

/// A configuration that cannot be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{key}: {message}")]
    Key { key: &'static str, message: String },
}

pub(crate) fn key_error(key: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError::Key {
        key,
        message: message.into(),
    }
}

pub(crate) fn positive(key: &'static str, v: f64) -> Result<f64, ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(key_error(key, format!("{v} must be a positive number")))
    }
}

/// Parse an address that must be given as `HOST:PORT` with a numeric host.
pub(crate) fn address(key: &'static str, text: &str) -> Result<SocketAddr, ConfigError> {
    text.parse().map_err(|_| {
        key_error(
            key,
            format!("`{text}` is not an IP:PORT address (e.g. 127.0.0.1:10015)"),
        )
    })
}
