//! The measurement model: what a star tracker sees and how it errs.
//!
//! - [`geometry`]: frames, rotations, the measurement model of paper section 2 (eq 1-11).
//! - [`detector`]: pixel frame <-> unit-focal-length coordinates.
//! - [`catalog`]: the shipped Hipparcos catalog, proper motion, field-of-view queries.
//! - [`attitude`]: Wahba's problem with covariance and outlier gating.
//! - [`covariates`]: the covariate vector `p` (eq 22).
//! - [`distortion`]: truth distortion fields `F(x, y, p)` (eq 12-13) and the distortion grid file.

pub mod attitude;
pub mod catalog;
pub mod covariates;
pub mod detector;
pub mod distortion;
pub mod geometry;
