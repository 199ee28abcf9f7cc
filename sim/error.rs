//! The emulator's error type: what failed, with which value, and what to do.
//!
//! Only configuration and start-up problems are errors; a peer that closes or vanishes while the
//! emulator runs is an event it handles (and reports on stderr), never a [`SimError`].

use std::io;
use std::path::PathBuf;

/// Why `stu-sim` cannot start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A command-line value is out of range or malformed.
    #[error("{option} {value:?}: {reason}")]
    InvalidOption {
        /// The option, e.g. `--rate`.
        option: &'static str,
        /// The value given.
        value: String,
        /// What is wrong and what is expected.
        reason: String,
    },
    /// The catalogue would not load.
    #[error("catalogue: {0}")]
    Catalog(#[from] stu_hil::measurement::catalog::CatalogError),
    /// A CSV input (distortion grid) would not read.
    #[error("{0}")]
    Csv(#[from] stu_hil::support::csvio::CsvError),
    /// The attitude script would not read.
    #[error("attitude script {path}: line {line}: {reason}")]
    Script {
        /// The script file.
        path: PathBuf,
        /// 1-based line number (0 for the whole file).
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// A file or port could not be opened or written.
    #[error("{what} {path}: {source}")]
    Io {
        /// What the path is for.
        what: &'static str,
        /// The path or device.
        path: PathBuf,
        /// The cause.
        #[source]
        source: io::Error,
    },
    /// A pseudo-terminal could not be created.
    #[error("cannot create a pseudo-terminal: {0}")]
    Pty(#[source] nix::Error),
    /// A serial device could not be opened.
    #[error("serial device {path}: {source}")]
    Serial {
        /// The device.
        path: PathBuf,
        /// The cause.
        #[source]
        source: serialport::Error,
    },
    /// An exposure could not be encoded (a bug or an absurd configuration).
    #[error("exposure {counter}: {source}")]
    Encode {
        /// Exposure counter.
        counter: u32,
        /// The cause.
        #[source]
        source: stu_protocols::EncodeError,
    },
}

impl SimError {
    /// An [`SimError::Io`] for `path`.
    pub fn io(what: &'static str, path: impl Into<PathBuf>, source: io::Error) -> Self {
        Self::Io {
            what,
            path: path.into(),
            source,
        }
    }
}
