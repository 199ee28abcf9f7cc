//! Offline calibration: a distortion map from recorded data, without the daemon.
//!
//! - [`calibrate_options`]: what `calibrate` is asked and answers: options, report, errors.
//! - [`samples`]: the samples CSV, the outlier gate, the query file.
//! - [`calibrate`]: `stu-hil calibrate` from a samples CSV, in memory.
//! - [`calibrate_scale`]: `calibrate` at scale: streamed inputs, many files, saved and merged
//!   models.
//! - [`calibrate_record`]: calibration from a truth-free recorded stream (Case 1 or 2).

pub mod calibrate;
pub mod calibrate_options;
pub mod calibrate_record;
pub mod calibrate_scale;
pub mod samples;
