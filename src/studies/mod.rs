//! Studies and measurements apart from the product.
//!
//! - [`reproduce`]: the paper's section 5 numerical example.
//! - [`scoring`]: residual distortion after correction on a dense grid (worst case, RMS).
//! - [`case2`]: gauge-free scoring of calibration without a reference attitude (Case 2).
//! - [`case2_study`]: `stu-hil case2`, the measured comparison of Case 1 with Case 2.
//! - [`demo`]: `stu-hil demo`, the daemon against the emulator end to end in one process.
//! - [`bench`](mod@bench): `stu-hil bench`, the daemon's throughput and latency.

pub mod bench;
pub mod case2;
pub mod case2_study;
pub mod demo;
pub mod reproduce;
pub mod scoring;
