//! Checkpoints of the bounded model: versioned, checksummed, written atomically, with the
//! previous good one kept beside the current one.
//!
//! File layout (little-endian throughout):
//! ```text
//! magic "STUHILCK" | format version u32 | payload length u64 | payload | CRC-32C (u32) of all before
//! payload: pixels u32, fov_deg f64, max_grid_step_px f64, scales 3 x f64,
//!          axes 3 x (min f64, max f64, nodes u32), sigma_px f64, samples_learned u64,
//!          frozen u8, accumulator count u64, accumulators count x 3 x f64
//! ```
//! The CRC is the `crc` crate's `CRC_32_ISCSI` (CRC-32C, check value 0xE3069283).
//! [`save`] writes `PATH` through a temporary file (fsync, rename) after moving the last good
//! file to `PATH.prev`; [`load`] tries `PATH`, then `PATH.prev`, and says why it passed over one.

use crate::atomic_file::write_atomic;
use crate::detector::Detector;
use crate::grnn::online::{CovariateAxis, OnlineConfigError, OnlineGrnn, OnlineGrnnConfig};
use crate::grnn::InputScale;
use crc::{Crc, CRC_32_ISCSI};
use std::path::{Path, PathBuf};
use thiserror::Error;

const MAGIC: &[u8; 8] = b"STUHILCK";
/// Format version written by this build.
pub const FORMAT_VERSION: u32 = 1;
const CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);
/// Largest checkpoint accepted (bounded by the model size limit plus headers).
const MAX_FILE_BYTES: u64 = (crate::grnn::online::MAX_MODEL_BYTES as u64) + 4096;

/// Why a checkpoint could not be used.
#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot write: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a stu-hil checkpoint (bad magic)")]
    Magic { path: PathBuf },
    #[error(
        "{path}: checkpoint format version {found}, this build reads version {FORMAT_VERSION}"
    )]
    Version { path: PathBuf, found: u32 },
    #[error("{path}: checksum mismatch (file is corrupt or truncated)")]
    Checksum { path: PathBuf },
    #[error("{path}: truncated or malformed payload")]
    Malformed { path: PathBuf },
    #[error("{path}: the checkpoint's model layout differs from the configured one ({detail}); move it away or configure the same layout")]
    Incompatible { path: PathBuf, detail: String },
    #[error("{path}: {source}")]
    Layout {
        path: PathBuf,
        #[source]
        source: OnlineConfigError,
    },
}

/// Serialise a model.
pub fn encode(model: &OnlineGrnn) -> Vec<u8> {
    let c = model.config();
    let mut p = Vec::with_capacity(128 + model.accumulators().len() * 24);
    p.extend(c.detector.pixels.to_le_bytes());
    p.extend(c.detector.fov_deg.to_le_bytes());
    p.extend(c.max_grid_step_px.to_le_bytes());
    for s in c.scale.as_array() {
        p.extend(s.to_le_bytes());
    }
    for a in &c.covariate_axes {
        p.extend(a.min.to_le_bytes());
        p.extend(a.max.to_le_bytes());
        p.extend((a.nodes as u32).to_le_bytes());
    }
    p.extend(model.sigma_px().to_le_bytes());
    p.extend(model.samples_learned().to_le_bytes());
    p.push(u8::from(model.is_frozen()));
    p.extend((model.accumulators().len() as u64).to_le_bytes());
    for acc in model.accumulators() {
        for v in acc {
            p.extend(v.to_le_bytes());
        }
    }
    let mut out = Vec::with_capacity(p.len() + 24);
    out.extend(MAGIC);
    out.extend(FORMAT_VERSION.to_le_bytes());
    out.extend((p.len() as u64).to_le_bytes());
    out.extend(p);
    let crc = CRC32C.checksum(&out);
    out.extend(crc.to_le_bytes());
    out
}

struct Reader<'a> {
    bytes: &'a [u8],
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> Option<[u8; N]> {
        let (head, rest) = self.bytes.split_first_chunk::<N>()?;
        self.bytes = rest;
        Some(*head)
    }
    fn f64(&mut self) -> Option<f64> {
        self.take::<8>().map(f64::from_le_bytes)
    }
    fn u64(&mut self) -> Option<u64> {
        self.take::<8>().map(u64::from_le_bytes)
    }
    fn u32(&mut self) -> Option<u32> {
        self.take::<4>().map(u32::from_le_bytes)
    }
}

/// Whether bytes are a whole checkpoint of this format version (magic, version, checksum),
/// without building the model.
pub fn verify(bytes: &[u8]) -> bool {
    if bytes.len() < 24 || &bytes[..8] != MAGIC || bytes[8..12] != FORMAT_VERSION.to_le_bytes() {
        return false;
    }
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    CRC32C.checksum(body).to_le_bytes() == crc
}

/// Parse a checkpoint's bytes into its layout and model, checking magic, version and checksum.
pub fn decode(path: &Path, bytes: &[u8]) -> Result<OnlineGrnn, CheckpointError> {
    let path_buf = || path.to_path_buf();
    if bytes.len() < 24 || &bytes[..8] != MAGIC {
        return Err(CheckpointError::Magic { path: path_buf() });
    }
    let (body, crc_bytes) = bytes.split_at(bytes.len() - 4);
    let version = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
    if version != FORMAT_VERSION {
        return Err(CheckpointError::Version {
            path: path_buf(),
            found: version,
        });
    }
    let stored = u32::from_le_bytes([crc_bytes[0], crc_bytes[1], crc_bytes[2], crc_bytes[3]]);
    if CRC32C.checksum(body) != stored {
        return Err(CheckpointError::Checksum { path: path_buf() });
    }
    let malformed = || CheckpointError::Malformed { path: path_buf() };
    let mut r = Reader { bytes: &body[12..] };
    let payload_len = r.u64().ok_or_else(malformed)?;
    if payload_len != r.bytes.len() as u64 {
        return Err(malformed());
    }
    let pixels = r.u32().ok_or_else(malformed)?;
    let fov_deg = r.f64().ok_or_else(malformed)?;
    let detector = Detector::new(pixels, fov_deg).map_err(|_| malformed())?;
    let max_grid_step_px = r.f64().ok_or_else(malformed)?;
    let scale = InputScale {
        b_v_px_per_mag: r.f64().ok_or_else(malformed)?,
        ccd_px_per_c: r.f64().ok_or_else(malformed)?,
        optics_px_per_c: r.f64().ok_or_else(malformed)?,
    };
    let mut axes = [CovariateAxis::OFF; 3];
    for axis in &mut axes {
        *axis = CovariateAxis {
            min: r.f64().ok_or_else(malformed)?,
            max: r.f64().ok_or_else(malformed)?,
            nodes: r.u32().ok_or_else(malformed)? as usize,
        };
    }
    let config = OnlineGrnnConfig {
        detector,
        max_grid_step_px,
        scale,
        covariate_axes: axes,
    };
    let sigma_px = r
        .f64()
        .filter(|s| s.is_finite() && *s > 0.0)
        .ok_or_else(malformed)?;
    let samples_learned = r.u64().ok_or_else(malformed)?;
    let frozen = r.take::<1>().ok_or_else(malformed)?[0] != 0;
    let count = r.u64().ok_or_else(malformed)?;
    if count.checked_mul(24) != Some(r.bytes.len() as u64) {
        return Err(malformed());
    }
    let mut accumulators = Vec::with_capacity(count as usize);
    for _ in 0..count {
        accumulators.push([
            r.f64().ok_or_else(malformed)?,
            r.f64().ok_or_else(malformed)?,
            r.f64().ok_or_else(malformed)?,
        ]);
    }
    OnlineGrnn::from_parts(config, sigma_px, accumulators, samples_learned, frozen)
        .map_err(|source| CheckpointError::Layout {
            path: path_buf(),
            source,
        })?
        .ok_or_else(malformed)
}

/// The path of the previous good checkpoint beside `path`.
pub fn previous_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_os_string();
    name.push(".prev");
    PathBuf::from(name)
}

/// Write a checkpoint atomically, keeping the last good one as `PATH.prev`.
pub fn save(path: &Path, model: &OnlineGrnn) -> Result<(), CheckpointError> {
    let write_err = |source| CheckpointError::Write {
        path: path.to_path_buf(),
        source,
    };
    if path.exists() {
        // Only a checkpoint that is whole (magic, version, checksum) is worth keeping as the
        // fallback; a corrupt one is never promoted over a good `.prev`.
        if let Ok(bytes) = std::fs::read(path) {
            if verify(&bytes) {
                std::fs::rename(path, previous_path(path)).map_err(write_err)?;
            }
        }
    }
    write_atomic(path, &encode(model)).map_err(write_err)
}

fn load_one(path: &Path) -> Result<OnlineGrnn, CheckpointError> {
    let read_err = |source| CheckpointError::Read {
        path: path.to_path_buf(),
        source,
    };
    let len = std::fs::metadata(path).map_err(read_err)?.len();
    if len > MAX_FILE_BYTES {
        return Err(CheckpointError::Malformed {
            path: path.to_path_buf(),
        });
    }
    decode(path, &std::fs::read(path).map_err(read_err)?)
}

/// What [`load`] found.
#[derive(Debug)]
pub struct Loaded {
    pub model: OnlineGrnn,
    pub from: PathBuf,
    /// Why a newer file was passed over, if one was.
    pub skipped: Option<CheckpointError>,
}

/// Resume: the newest good checkpoint compatible with `expected` (`PATH`, else `PATH.prev`).
/// `Ok(None)` when there is none at all; an error when files exist but none is usable, so the
/// caller does not overwrite learned state it could not read.
pub fn load(path: &Path, expected: &OnlineGrnnConfig) -> Result<Option<Loaded>, CheckpointError> {
    let prev = previous_path(path);
    let check = |p: &Path| -> Result<OnlineGrnn, CheckpointError> {
        let model = load_one(p)?;
        if model.config() != expected {
            return Err(CheckpointError::Incompatible {
                path: p.to_path_buf(),
                detail: format!("file {:?}, configured {:?}", model.config(), expected),
            });
        }
        Ok(model)
    };
    if !path.exists() && !prev.exists() {
        return Ok(None);
    }
    let first_error = match path.exists().then(|| check(path)) {
        Some(Ok(model)) => {
            return Ok(Some(Loaded {
                model,
                from: path.to_path_buf(),
                skipped: None,
            }))
        }
        // A readable checkpoint of another layout or version holds the newest learned state:
        // stop, rather than resume from an older file and overwrite it at the next save.
        Some(Err(
            e @ (CheckpointError::Incompatible { .. }
            | CheckpointError::Version { .. }
            | CheckpointError::Layout { .. }),
        )) => return Err(e),
        Some(Err(e)) => Some(e),
        None => None,
    };
    if prev.exists() {
        match check(&prev) {
            Ok(model) => {
                return Ok(Some(Loaded {
                    model,
                    from: prev,
                    skipped: first_error,
                }))
            }
            Err(e) => return Err(first_error.unwrap_or(e)),
        }
    }
    Err(first_error.unwrap_or(CheckpointError::Malformed {
        path: path.to_path_buf(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::distortion::Covariates;
    use crate::grnn::{ErrorEstimator, Sample};

    fn model(samples: usize) -> OnlineGrnn {
        let mut m = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 25.0).unwrap();
        for i in 0..samples {
            let x = -250.0 + (i % 500) as f64;
            m.learn(&Sample {
                x_meas_px: x,
                y_meas_px: (i % 37) as f64 * 13.0 - 240.0,
                covariates: Covariates::default(),
                error_px: [1e-4 * x, -0.02],
            });
        }
        m.refresh();
        m
    }

    #[test]
    fn round_trip_and_fallback_to_the_previous_good_file() {
        let dir = std::env::temp_dir().join(format!("stu-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("model.ckpt");
        let expected = OnlineGrnnConfig::new(Detector::default());
        assert!(load(&path, &expected).unwrap().is_none());
        save(&path, &model(100)).unwrap();
        save(&path, &model(300)).unwrap();
        let loaded = load(&path, &expected).unwrap().unwrap();
        assert_eq!(loaded.model.samples_learned(), 300);
        let p = Covariates::default();
        assert_eq!(
            loaded.model.estimate(10.0, 5.0, &p),
            model(300).estimate(10.0, 5.0, &p)
        );
        // Corrupt the current file: the previous good one (100 samples) is used, with the reason.
        let mut bytes = std::fs::read(&path).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x40;
        std::fs::write(&path, &bytes).unwrap();
        let loaded = load(&path, &expected).unwrap().unwrap();
        assert_eq!(loaded.model.samples_learned(), 100);
        assert!(matches!(
            loaded.skipped,
            Some(CheckpointError::Checksum { .. })
        ));
        // A corrupt file is never promoted to .prev.
        save(&path, &model(400)).unwrap();
        assert_eq!(
            load_one(&previous_path(&path)).unwrap().samples_learned(),
            100
        );
        // Truncation, wrong version, other layout: clear errors.
        std::fs::write(&path, &encode(&model(5))[..40]).unwrap();
        assert!(matches!(
            load_one(&path),
            Err(CheckpointError::Checksum { .. })
        ));
        let mut v2 = encode(&model(5));
        v2[8] = 2;
        assert!(matches!(
            decode(&path, &v2),
            Err(CheckpointError::Version { found: 2, .. })
        ));
        let other = OnlineGrnnConfig {
            max_grid_step_px: 16.0,
            ..expected
        };
        std::fs::remove_file(previous_path(&path)).unwrap();
        save(&path, &model(5)).unwrap();
        let err = load(&path, &other).unwrap_err().to_string();
        assert!(err.contains("layout differs"), "{err}");
        // ... even when a compatible `.prev` exists: the newest state is not passed over.
        save(&path, &model(6)).unwrap();
        assert!(previous_path(&path).exists());
        assert!(matches!(
            load(&path, &other),
            Err(CheckpointError::Incompatible { .. })
        ));
        assert!(matches!(
            decode(&path, b"garbage garbage garbage!"),
            Err(CheckpointError::Magic { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
