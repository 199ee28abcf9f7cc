//! Leaves that import nothing else of the crate.
//!
//! - [`csvio`]: CSV reading and writing with precise errors.
//! - [`atomic_file`]: atomic writes (temporary file, fsync, rename).
//! - [`rng`]: seeded randomness with independent substreams.
//! - [`budget`]: cancellation and time limits that long loops check themselves.
//! - [`figures`]: PNG/SVG maps of distortion, estimate and residual.
//! - [`polynomial`]: Legendre polynomials.

pub mod atomic_file;
pub mod budget;
pub mod csvio;
pub mod figures;
pub mod polynomial;
pub mod rng;
