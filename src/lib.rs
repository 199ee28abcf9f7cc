//! stu-hil: a hardware-in-the-loop daemon that learns a star tracker's focal-plane distortion
//! in flight with a General Regression Neural Network (Bayard, "Adaptive neural star tracker
//! calibration"; Specht 1991) and corrects every centroid live.
//!
//! # Layout
//! The folders read as the architecture, each importing only from the ones below it:
//! - [`cli`]: the command line (every clap type), flags to configuration overrides, logging.
//! - [`studies`]: the paper's numerical example, the Case 2 study, the demo and the bench.
//! - [`offline`]: offline calibration from a samples CSV (in memory or streamed, many files,
//!   saved and merged models) and from a recorded stream.
//! - [`daemon`]: the live daemon: input adapters -> decoders -> pipeline -> outputs.
//! - [`config`]: the daemon's configuration file and its validation.
//! - [`pipeline`]: per exposure: correct, solve, learn; the Case 2 learning references.
//! - [`estimators`]: the GRNN (exact and bounded online), the GP, the lattice GP, local-linear,
//!   the S-curve, the Legendre baseline, selection, covariate scales, uncertainty, checkpoints.
//! - [`measurement`]: frames and the measurement model, the detector, the catalog, attitude,
//!   truth distortion fields and the covariates.
//! - [`support`]: leaves: CSV with precise errors, atomic writes, seeded randomness, budgets,
//!   figures, polynomials.

pub mod cli;
pub mod config;
pub mod daemon;
pub mod estimators;
pub mod measurement;
pub mod offline;
pub mod pipeline;
pub mod studies;
pub mod support;
