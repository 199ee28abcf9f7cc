//! Estimators of the error profile `E[Y | X]` (eq 25-26) and what surrounds them.
//!
//! - [`interface`]: the shared types: [`interface::Sample`], [`interface::InputScale`],
//!   [`interface::ErrorEstimator`].
//! - [`grnn`]: the GRNN (eq 14-28): exact, bounded online, sigma selection, the gauge.
//! - [`local_linear`]: a local-linear variant that removes the GRNN's bias at the field edges.
//! - [`gp`]: an exact Gaussian process (kriging), hyperparameters by marginal likelihood.
//! - [`lattice_gp`]: a Gaussian process on the bounded model's lattice from its binned statistics.
//! - [`phase`]: the pixel-phase (S-curve) term, a Fourier series on the phase circle per axis.
//! - [`legendre`]: the parametric baseline, a 2-D Legendre least-squares fit.
//! - [`select`]: candidates ranked by leave-one-out error (`--estimator auto`, the daemon's
//!   ranking).
//! - [`covariate_scales`]: eq 16's covariate scales chosen by leave-one-out (`auto`), offline and
//!   live.
//! - [`uncertainty`]: effective sample count and standard error of a learned map.
//! - [`checkpoint`]: the bounded model's checkpoint file.

pub mod checkpoint;
pub mod covariate_scales;
pub mod gp;
pub mod grnn;
pub mod interface;
pub mod lattice_gp;
pub mod legendre;
pub mod local_linear;
pub mod phase;
pub mod select;
pub mod uncertainty;
