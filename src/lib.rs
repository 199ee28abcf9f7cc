//! stu-hil: a hardware-in-the-loop daemon that learns a star tracker's focal-plane distortion
//! in flight with a General Regression Neural Network (Bayard, "Adaptive neural star tracker
//! calibration"; Specht 1991) and corrects every centroid live.
//!
//! # Layout
//! - [`geometry`]: frames, rotations, the measurement model of paper section 2 (eq 1-11).
//! - [`detector`]: pixel frame <-> unit-focal-length coordinates.
//! - [`distortion`]: truth distortion fields `F(x, y, p)` (eq 12-13) and the distortion grid file.
//! - [`catalog`]: the shipped Hipparcos catalog, proper motion, field-of-view queries.
//! - [`grnn`]: the GRNN (eq 14-28): exact, bounded online, local-linear, sigma selection.
//! - [`legendre`]: the parametric baseline, a 2-D Legendre least-squares fit.
//! - [`attitude`]: Wahba's problem with covariance and outlier gating.
//! - [`bootstrap`]: the paper's Case 2 learning reference (section 3.2, the N0 bootstrap).
//! - [`scoring`]: residual distortion after correction on a dense grid (worst case, RMS).
//! - [`case2`]: gauge-free scoring of calibration without a reference attitude (Case 2).
//! - [`case2_study`]: `stu-hil case2`, the measured comparison of Case 1 with Case 2.
//! - [`reproduce`]: the paper's section 5 numerical example.
//! - [`calibrate`]: offline calibration from a samples CSV.
//! - [`calibrate_scale`]: `calibrate` at scale: streamed inputs, many files, saved and merged models.
//! - [`calibrate_record`]: offline calibration from a truth-free recorded stream (Case 1 or 2).
//! - [`estimator_select`]: `calibrate --estimator auto`, candidates ranked by leave-one-out error.
//! - [`figures`]: PNG/SVG maps of distortion, estimate and residual.
//! - [`covariate_scales`]: eq 16's covariate scales chosen by leave-one-out (`auto`).
//! - [`uncertainty`]: effective sample count and standard error of a learned map.
//! - [`budget`]: cancellation and time limits that long loops check themselves.
//! - [`csvio`], [`atomic_file`], [`rng`]: CSV with precise errors, atomic writes, seeded randomness.

pub mod atomic_file;
pub mod attitude;
pub mod bench;
pub mod bootstrap;
pub mod budget;
pub mod calibrate;
pub mod calibrate_record;
pub mod calibrate_scale;
pub mod case2;
pub mod case2_study;
pub mod catalog;
pub mod checkpoint;
pub mod config;
pub mod covariate_scales;
pub mod csvio;
pub mod daemon;
pub mod demo;
pub mod detector;
pub mod distortion;
pub mod estimator_select;
pub mod figures;
pub mod geometry;
pub mod grnn;
pub mod legendre;
pub mod loo_reference;
pub mod pipeline;
pub mod reproduce;
pub mod rng;
pub mod scoring;
pub mod uncertainty;
