//! The General Regression Neural Network of paper section 4 (Specht 1991).
//!
//! - [`exact`]: every sample kept, eq 20-21, the reference the others are measured against.
//! - [`online`]: the bounded model for the live daemon, Specht's clustered form on a fixed grid,
//!   serving the GRNN or the local-linear fit from lattices of per-node moments.
//! - [`sigma`]: the smoothing parameter: fixed, the schedule of eq 17-19, or leave-one-out.
//! - [`gauge`]: the rigid component a map learned without an outside attitude must not carry
//!   (section 3.2).
//!
//! Its relatives (local-linear, the GPs, the S-curve) are beside it in [`crate::estimators`].
//!
//! Inputs are `X = [x', y', p1, p2, p3]` (eq 22) in pixels: the measured centroid and the
//! covariates times a scale per dimension (px per unit), so that one sigma in pixels fits every
//! dimension (eq 16). Outputs are the error profile `Y = (x' - x_hat, y' - y_hat)` (eq 25-26).
//! Correction subtracts the estimate (eq 27-28).

pub mod exact;
pub mod fastexp;
pub mod gauge;
pub mod online;
pub mod sigma;
