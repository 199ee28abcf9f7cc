//! Checkpoints of the bounded model: versioned, checksummed, crash-safe, with the previous good
//! one kept beside the current one and the path locked against a second daemon.
//!
//! File layout (little-endian throughout):
//! ```text
//! magic "STUHILCK" | format version u32 | payload length u64 | payload | CRC-32C (u32) of all before
//! payload, version 2: pixels u32, fov_deg f64, max_grid_step_px f64, scales 3 x f64,
//!          axes 3 x (min f64, max f64, nodes u32), sigma_px f64, samples_learned u64,
//!          frozen u8, node count u64, nodes count x 14 x f64 (NodeStats::to_array order:
//!          s0, s1 x 2, s2 x 3, e x 2, ex x 4, q x 2),
//!          section count u32, sections count x (tag [u8; 4], length u64, bytes)
//! payload, version 1: pixels u32, fov_deg f64, max_grid_step_px f64, scales 3 x f64,
//!          axes 3 x (min f64, max f64, nodes u32), sigma_px f64, samples_learned u64,
//!          frozen u8, accumulator count u64, accumulators count x 3 x f64 (A1, A2, B)
//! ```
//! The CRC is the `crc` crate's `CRC_32_ISCSI` (CRC-32C, check value 0xE3069283).
//!
//! Sections ([`Section`]) let other parts of the daemon persist state without another version
//! bump. Known tags: `PHAS` (S-curve state), `CSCL` (chosen covariate scales), `ESEL` (the live
//! estimator choice), `LINC` (the linear covariates of the model's layout and their moments,
//! [`crate::estimators::grnn::online::linear_covariates`]: which covariates 3 x u8, their learned
//! range 3 x (min f64, max f64), moment count u64, moments count x 26 x f64 in
//! `CovariateMoments::to_array` order; written by [`encode_with`] whenever the model has one, read
//! by [`decode_with`] into the model and not returned with the other sections). A file without
//! `LINC` (any older one) has no linear covariates; [`load_compatible`] lets a configuration add
//! them to it (what it learned counts as taken at the reference covariates). A section with a tag
//! this build does not know is kept in [`Loaded::sections`] and logged, never dropped silently.
//!
//! Versions: [`FORMAT_VERSION`] is written; every version from 1 up to it is read, each by its
//! own payload parser ([`decode`]), so a checkpoint written by an older build always loads. A
//! change to the payload adds a version and a parser for it, never edits an old one.
//! A version-1 file holds only the GRNN's `[A1, A2, B]` per centre; it is **migrated** on load
//! ([`NodeStats::from_grnn_accumulators`]: the samples taken at their centre, so no first or
//! second position moments, and squared outputs `A^2 / B`, no spread within a centre), and the
//! log says so. `tests/fixtures/checkpoint-v1/` and `tests/fixtures/checkpoint-v2/` hold files
//! written by the builds that defined those versions.
//!
//! Crash safety ([`save`]): the newest good checkpoint exists under its own name at every
//! instant. The current file is hard-linked (copied where links are not supported) to
//! `PATH.prev`, the new one is written to `PATH.PID.tmp`, fsynced and renamed over `PATH`, then
//! the directory is fsynced. A kill at any point leaves `PATH` either the old or the new file,
//! whole; [`remove_stale_temps`] clears the temporary files of killed writers at the next start.
//! [`load`] tries `PATH`, then `PATH.prev`, and says why it passed over one.
//!
//! Ownership ([`CheckpointLock`]): a daemon holds an exclusive `flock` on `PATH.lock` (never
//! renamed, holding its pid) for as long as it runs, so two daemons never share a path.

use crate::estimators::grnn::online::linear_covariates::{
    CovariateMoments, CovariateRange, MOMENT_VALUES,
};
use crate::estimators::grnn::online::node_stats::NodeStats;
use crate::estimators::grnn::online::CovariateAxis;
use crate::estimators::grnn::online::OnlineConfigError;
use crate::estimators::grnn::online::OnlineGrnn;
use crate::estimators::grnn::online::OnlineGrnnConfig;
use crate::estimators::interface::InputScale;
use crate::measurement::detector::Detector;
use crate::support::atomic_file::{self, write_atomic};
use crc::{Crc, CRC_32_ISCSI};
use std::path::{Path, PathBuf};
use thiserror::Error;

const MAGIC: &[u8; 8] = b"STUHILCK";
/// Format version written by this build; every version from 1 up to it is read.
pub const FORMAT_VERSION: u32 = 2;
const CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);
/// Largest checkpoint accepted (bounded by the model size limit plus headers).
const MAX_FILE_BYTES: u64 = (crate::estimators::grnn::online::MAX_MODEL_BYTES as u64) + 4096;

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
        "{path}: checkpoint format version {found}; this build reads versions 1 to {FORMAT_VERSION} (a higher one is from a newer stu-hil)"
    )]
    Version { path: PathBuf, found: u32 },
    #[error("{path}: cannot create the checkpoint directory: {source}")]
    Directory {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{lock}: cannot lock: {source}")]
    Lock {
        lock: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is in use by another stu-hil (pid {holder}, holding {lock}); stop it or configure another checkpoint.path")]
    Locked {
        path: PathBuf,
        lock: PathBuf,
        holder: String,
    },
    #[error("{path}: checksum mismatch (file is corrupt or truncated)")]
    Checksum { path: PathBuf },
    /// Neither the checkpoint nor the previous one it keeps could be loaded.
    #[error("{checkpoint}; and the previous checkpoint: {previous}")]
    NeitherLoads {
        checkpoint: Box<CheckpointError>,
        previous: Box<CheckpointError>,
    },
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

/// A tagged block of state persisted beside the model (module docs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Section {
    pub tag: [u8; 4],
    pub bytes: Vec<u8>,
}

/// Section tags this build knows (module docs); others are kept and logged.
pub const KNOWN_TAGS: [[u8; 4]; 4] = [*b"PHAS", *b"CSCL", *b"ESEL", LINEAR_TAG];

/// The section of the model's linear covariates (module docs).
const LINEAR_TAG: [u8; 4] = *b"LINC";

/// The `LINC` section of a model with linear covariates (module docs).
fn linear_section(model: &OnlineGrnn) -> Option<Section> {
    let (moments, range) = model.linear_state()?;
    Some(linear_section_of(
        model.config().linear_covariates,
        moments,
        range,
    ))
}

/// The `LINC` section of these linear covariates, moments and range (module docs).
fn linear_section_of(
    covariates: [bool; 3],
    moments: &[CovariateMoments],
    range: CovariateRange,
) -> Section {
    let mut bytes = Vec::with_capacity(60 + moments.len() * 8 * MOMENT_VALUES);
    bytes.extend(covariates.map(u8::from));
    for [lo, hi] in range {
        bytes.extend(lo.to_le_bytes());
        bytes.extend(hi.to_le_bytes());
    }
    bytes.extend((moments.len() as u64).to_le_bytes());
    for m in moments {
        for v in m.to_array() {
            bytes.extend(v.to_le_bytes());
        }
    }
    Section {
        tag: LINEAR_TAG,
        bytes,
    }
}

/// Parse a `LINC` section; `None` when it is truncated or malformed.
fn parse_linear_section(
    bytes: &[u8],
) -> Option<([bool; 3], CovariateRange, Vec<CovariateMoments>)> {
    let mut r = Reader { bytes };
    let flags = r.take::<3>()?;
    if flags.iter().any(|&f| f > 1) {
        return None;
    }
    let mut range = [[0.0; 2]; 3];
    for slot in &mut range {
        *slot = [r.f64()?, r.f64()?];
    }
    let count = r.u64()?;
    if count.checked_mul(8 * MOMENT_VALUES as u64) != Some(r.bytes.len() as u64) {
        return None;
    }
    let mut moments = Vec::with_capacity(count as usize);
    for _ in 0..count {
        let mut v = [0.0; MOMENT_VALUES];
        for x in &mut v {
            *x = r.f64()?;
        }
        moments.push(CovariateMoments::from_array(v));
    }
    Some((flags.map(|f| f == 1), range, moments))
}

/// Serialise a model (no sections).
pub fn encode(model: &OnlineGrnn) -> Vec<u8> {
    encode_with(model, &[])
}

/// Serialise a model and sections in the current format (module docs).
pub fn encode_with(model: &OnlineGrnn, sections: &[Section]) -> Vec<u8> {
    encode_parts(&Fields {
        config: model.config(),
        sigma_px: model.sigma_px(),
        samples_learned: model.samples_learned(),
        frozen: model.is_frozen(),
        nodes: model.node_stats(),
        linear: linear_section(model),
        sections,
    })
}

/// What a checkpoint holds, copied out of a model: the node statistics and the linear
/// covariates' moments, not the lattices the model serves from, so taking one costs a copy of
/// about the checkpoint's size and its encoding and writing can run on another thread.
#[derive(Debug, Clone)]
pub struct Snapshot {
    config: OnlineGrnnConfig,
    sigma_px: f64,
    samples_learned: u64,
    frozen: bool,
    nodes: Vec<NodeStats>,
    linear: Option<(Vec<CovariateMoments>, CovariateRange)>,
    sections: Vec<Section>,
}

impl Snapshot {
    /// The state of `model` and `sections` now.
    pub fn of(model: &OnlineGrnn, sections: Vec<Section>) -> Self {
        Self {
            config: *model.config(),
            sigma_px: model.sigma_px(),
            samples_learned: model.samples_learned(),
            frozen: model.is_frozen(),
            nodes: model.node_stats().to_vec(),
            linear: model.linear_state().map(|(m, r)| (m.to_vec(), r)),
            sections,
        }
    }

    /// Samples learned by the model this was taken of.
    pub fn samples_learned(&self) -> u64 {
        self.samples_learned
    }

    /// The checkpoint's bytes, exactly as [`encode_with`] writes the model it was taken of.
    pub fn encode(&self) -> Vec<u8> {
        encode_parts(&Fields {
            config: &self.config,
            sigma_px: self.sigma_px,
            samples_learned: self.samples_learned,
            frozen: self.frozen,
            nodes: &self.nodes,
            linear: self
                .linear
                .as_ref()
                .map(|(m, r)| linear_section_of(self.config.linear_covariates, m, *r)),
            sections: &self.sections,
        })
    }
}

/// The fields of a checkpoint, borrowed from a model or a [`Snapshot`].
struct Fields<'a> {
    config: &'a OnlineGrnnConfig,
    sigma_px: f64,
    samples_learned: u64,
    frozen: bool,
    nodes: &'a [NodeStats],
    linear: Option<Section>,
    sections: &'a [Section],
}

fn encode_parts(parts: &Fields<'_>) -> Vec<u8> {
    let kept = parts.sections.iter().filter(|s| s.tag != LINEAR_TAG);
    let sections: Vec<&Section> = parts.linear.iter().chain(kept).collect();
    let c = parts.config;
    let nodes = parts.nodes;
    let mut p = Vec::with_capacity(
        160 + nodes.len() * 112 + sections.iter().map(|s| 12 + s.bytes.len()).sum::<usize>(),
    );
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
    p.extend(parts.sigma_px.to_le_bytes());
    p.extend(parts.samples_learned.to_le_bytes());
    p.push(u8::from(parts.frozen));
    p.extend((nodes.len() as u64).to_le_bytes());
    for node in nodes {
        for v in node.to_array() {
            p.extend(v.to_le_bytes());
        }
    }
    p.extend((sections.len() as u32).to_le_bytes());
    for section in &sections {
        p.extend(section.tag);
        p.extend((section.bytes.len() as u64).to_le_bytes());
        p.extend(&section.bytes);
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

/// The format version in a checkpoint's header, if the bytes start like a checkpoint.
pub fn header_version(bytes: &[u8]) -> Option<u32> {
    if bytes.len() < 24 || &bytes[..8] != MAGIC {
        return None;
    }
    Some(u32::from_le_bytes([
        bytes[8], bytes[9], bytes[10], bytes[11],
    ]))
}

fn readable_version(version: u32) -> bool {
    (1..=FORMAT_VERSION).contains(&version)
}

/// Whether bytes are a whole checkpoint of a version this build reads (magic, version,
/// checksum), without building the model.
pub fn verify(bytes: &[u8]) -> bool {
    if !header_version(bytes).is_some_and(readable_version) {
        return false;
    }
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    CRC32C.checksum(body).to_le_bytes() == crc
}

/// Parse a checkpoint's bytes into its layout and model, checking magic, version and checksum,
/// with the payload parser of the file's own format version (sections: [`decode_with`]).
pub fn decode(path: &Path, bytes: &[u8]) -> Result<OnlineGrnn, CheckpointError> {
    decode_with(path, bytes).map(|(model, _)| model)
}

/// [`decode`], also returning the file's sections (none from a version-1 file). A version-1
/// file is migrated (module docs) and the log says so; unknown section tags are logged.
pub fn decode_with(
    path: &Path,
    bytes: &[u8],
) -> Result<(OnlineGrnn, Vec<Section>), CheckpointError> {
    let path_buf = || path.to_path_buf();
    let version =
        header_version(bytes).ok_or_else(|| CheckpointError::Magic { path: path_buf() })?;
    if !readable_version(version) {
        return Err(CheckpointError::Version {
            path: path_buf(),
            found: version,
        });
    }
    let (body, crc_bytes) = bytes.split_at(bytes.len() - 4);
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
    let parts = match version {
        1 => payload_v1(&mut r),
        2 => payload_v2(&mut r),
        // `readable_version` admits only the versions matched above.
        _ => None,
    }
    .ok_or_else(malformed)?;
    if version == 1 {
        tracing::info!(
            "{}: format-1 checkpoint migrated to format {FORMAT_VERSION} ({} centres: samples \
             taken at their centre, no within-centre spread); the next save writes format \
             {FORMAT_VERSION}",
            path.display(),
            parts.nodes.len()
        );
    }
    for section in &parts.sections {
        if !KNOWN_TAGS.contains(&section.tag) {
            tracing::warn!(
                "{}: section {:?} ({} bytes) is not known to this build; kept",
                path.display(),
                String::from_utf8_lossy(&section.tag),
                section.bytes.len()
            );
        }
    }
    let model = OnlineGrnn::from_parts(
        parts.config,
        parts.sigma_px,
        parts.nodes,
        parts.samples_learned,
        parts.frozen,
    )
    .map_err(|source| CheckpointError::Layout {
        path: path_buf(),
        source,
    })?
    .ok_or_else(malformed)?;
    let (linear, sections): (Vec<Section>, Vec<Section>) = parts
        .sections
        .into_iter()
        .partition(|s| s.tag == LINEAR_TAG);
    let mut model = model;
    if let Some(section) = linear.first() {
        let (flags, range, moments) = parse_linear_section(&section.bytes).ok_or_else(malformed)?;
        model
            .add_linear_covariates(flags)
            .map_err(|source| CheckpointError::Layout {
                path: path_buf(),
                source,
            })?;
        if !model.restore_linear_state(moments, range) {
            return Err(malformed());
        }
    }
    Ok((model, sections))
}

/// What a payload holds, whatever its version.
struct Parts {
    config: OnlineGrnnConfig,
    sigma_px: f64,
    samples_learned: u64,
    frozen: bool,
    nodes: Vec<NodeStats>,
    sections: Vec<Section>,
}

/// The header shared by versions 1 and 2: layout, sigma, samples learned, frozen.
struct Head {
    config: OnlineGrnnConfig,
    sigma_px: f64,
    samples_learned: u64,
    frozen: bool,
}

fn payload_head(r: &mut Reader) -> Option<Head> {
    let pixels = r.u32()?;
    let fov_deg = r.f64()?;
    let detector = Detector::new(pixels, fov_deg).ok()?;
    let max_grid_step_px = r.f64()?;
    let scale = InputScale {
        b_v_px_per_mag: r.f64()?,
        ccd_px_per_c: r.f64()?,
        optics_px_per_c: r.f64()?,
    };
    let mut axes = [CovariateAxis::OFF; 3];
    for axis in &mut axes {
        *axis = CovariateAxis {
            min: r.f64()?,
            max: r.f64()?,
            nodes: r.u32()? as usize,
        };
    }
    let config = OnlineGrnnConfig {
        detector,
        max_grid_step_px,
        scale,
        covariate_axes: axes,
        // Written in the `LINC` section when on (module docs).
        linear_covariates: [false; 3],
    };
    let sigma_px = r.f64().filter(|s| s.is_finite() && *s > 0.0)?;
    let samples_learned = r.u64()?;
    let frozen = r.take::<1>()?[0] != 0;
    Some(Head {
        config,
        sigma_px,
        samples_learned,
        frozen,
    })
}

/// The version-1 payload (module docs), migrated to node statistics. `None` when it is
/// truncated, malformed or has bytes left over.
fn payload_v1(r: &mut Reader) -> Option<Parts> {
    let head = payload_head(r)?;
    let count = r.u64()?;
    if count.checked_mul(24) != Some(r.bytes.len() as u64) {
        return None;
    }
    let mut nodes = Vec::with_capacity(count as usize);
    for _ in 0..count {
        nodes.push(NodeStats::from_grnn_accumulators([
            r.f64()?,
            r.f64()?,
            r.f64()?,
        ]));
    }
    Some(Parts {
        config: head.config,
        sigma_px: head.sigma_px,
        samples_learned: head.samples_learned,
        frozen: head.frozen,
        nodes,
        sections: Vec::new(),
    })
}

/// The version-2 payload (module docs). `None` when it is truncated, malformed or has bytes
/// left over.
fn payload_v2(r: &mut Reader) -> Option<Parts> {
    let head = payload_head(r)?;
    let count = r.u64()?;
    if count.checked_mul(112)? > r.bytes.len() as u64 {
        return None;
    }
    let mut nodes = Vec::with_capacity(count as usize);
    for _ in 0..count {
        let mut v = [0.0; 14];
        for x in &mut v {
            *x = r.f64()?;
        }
        nodes.push(NodeStats::from_array(v));
    }
    let section_count = r.u32()?;
    let mut sections = Vec::new();
    for _ in 0..section_count {
        let tag = r.take::<4>()?;
        let len = r.u64()?;
        if len > r.bytes.len() as u64 {
            return None;
        }
        let (bytes, rest) = r.bytes.split_at(len as usize);
        r.bytes = rest;
        sections.push(Section {
            tag,
            bytes: bytes.to_vec(),
        });
    }
    if !r.bytes.is_empty() {
        return None;
    }
    Some(Parts {
        config: head.config,
        sigma_px: head.sigma_px,
        samples_learned: head.samples_learned,
        frozen: head.frozen,
        nodes,
        sections,
    })
}

/// The path of the previous good checkpoint beside `path`.
pub fn previous_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_os_string();
    name.push(".prev");
    PathBuf::from(name)
}

/// Write a checkpoint crash-safely (module docs), keeping the last good one as `PATH.prev`.
pub fn save(path: &Path, model: &OnlineGrnn) -> Result<(), CheckpointError> {
    save_with(path, model, &[])
}

/// [`save`] with sections.
pub fn save_with(
    path: &Path,
    model: &OnlineGrnn,
    sections: &[Section],
) -> Result<(), CheckpointError> {
    let write_err = |source| CheckpointError::Write {
        path: path.to_path_buf(),
        source,
    };
    keep_as_previous(path).map_err(write_err)?;
    write_atomic(path, &encode_with(model, sections)).map_err(write_err)
}

/// [`save_with`] from a [`Snapshot`] (for a writer off the event loop).
pub fn save_snapshot(path: &Path, snapshot: &Snapshot) -> Result<(), CheckpointError> {
    let write_err = |source| CheckpointError::Write {
        path: path.to_path_buf(),
        source,
    };
    keep_as_previous(path).map_err(write_err)?;
    write_atomic(path, &snapshot.encode()).map_err(write_err)
}

/// Write a [`Snapshot`] to a new file `BASE-N`, the first `N` from 1 whose name is free,
/// created exclusively and whole ([`atomic_file::write_new`]): an existing file is never
/// replaced. Returns the path written.
pub fn save_new(base: &Path, snapshot: &Snapshot) -> Result<PathBuf, CheckpointError> {
    let bytes = snapshot.encode();
    let mut last = None;
    for n in 1..=MAX_NEW_NAMES {
        let mut name = base.as_os_str().to_os_string();
        name.push(format!("-{n}"));
        let path = PathBuf::from(name);
        match atomic_file::write_new(&path, &bytes) {
            Ok(()) => return Ok(path),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => last = Some((path, e)),
            Err(source) => return Err(CheckpointError::Write { path, source }),
        }
    }
    let (path, source) = last.unwrap_or_else(|| {
        let e = std::io::Error::from(std::io::ErrorKind::AlreadyExists);
        (base.to_path_buf(), e)
    });
    Err(CheckpointError::Write { path, source })
}

/// How many names [`save_new`] tries before it gives up.
const MAX_NEW_NAMES: u32 = 1_000;

/// Make `PATH.prev` the current `PATH` without touching `PATH`: a hard link put in place by
/// rename (a copy where the filesystem has no hard links). Only a checkpoint that is whole
/// (magic, version, checksum) is kept; a corrupt one is never promoted over a good `.prev`.
fn keep_as_previous(path: &Path) -> std::io::Result<()> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e),
    };
    if !verify(&bytes) {
        return Ok(());
    }
    let prev = previous_path(path);
    let link = atomic_file::temp_path(&prev)?;
    let _ = std::fs::remove_file(&link);
    if std::fs::hard_link(path, &link).is_err() {
        // The directory fsync that makes this durable is the one after the new file's rename.
        return write_atomic(&prev, &bytes);
    }
    std::fs::rename(&link, &prev).inspect_err(|_| {
        let _ = std::fs::remove_file(&link);
    })
}

/// What the name of a backup beside a checkpoint continues with: `PATH.before-reset-...`.
pub const BACKUP_INFIX: &str = ".before-reset-";

/// Remove the temporary files of `path`, of `PATH.prev` and of its backups
/// (`PATH.before-reset-...`) left by writers that were killed
/// (see [`atomic_file::remove_stale_temps`]). Call it holding the [`CheckpointLock`].
pub fn remove_stale_temps(path: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let write_err = |source| CheckpointError::Write {
        path: path.to_path_buf(),
        source,
    };
    let mut removed = atomic_file::remove_stale_temps(path).map_err(write_err)?;
    removed.extend(atomic_file::remove_stale_temps(&previous_path(path)).map_err(write_err)?);
    if let Some(name) = path.file_name().and_then(|n| n.to_str()) {
        // The files `save_new` writes beside it: the backups of a reset.
        let prefix = format!("{name}{BACKUP_INFIX}");
        removed.extend(atomic_file::remove_stale_temps_of(path, &prefix).map_err(write_err)?);
    }
    Ok(removed)
}

/// The lock file beside a checkpoint: `PATH.lock`.
pub fn lock_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_os_string();
    name.push(".lock");
    PathBuf::from(name)
}

/// An exclusive claim on a checkpoint path, held until dropped (or the process ends, however it
/// ends: the kernel releases a `flock` with the last descriptor). The lock file holds the pid.
#[derive(Debug)]
pub struct CheckpointLock {
    _file: nix::fcntl::Flock<std::fs::File>,
}

impl CheckpointLock {
    /// Create the checkpoint's directory if needed and lock `PATH.lock`; an error naming the
    /// holder's pid when another process holds it.
    pub fn acquire(path: &Path) -> Result<Self, CheckpointError> {
        use nix::fcntl::{Flock, FlockArg};
        use std::io::{Read, Seek, Write};
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| CheckpointError::Directory {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        let lock = lock_path(path);
        let lock_err = |source| CheckpointError::Lock {
            lock: lock.clone(),
            source,
        };
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&lock)
            .map_err(lock_err)?;
        let mut file = match Flock::lock(file, FlockArg::LockExclusiveNonblock) {
            Ok(locked) => locked,
            Err((mut file, nix::errno::Errno::EWOULDBLOCK)) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                return Err(CheckpointError::Locked {
                    path: path.to_path_buf(),
                    lock,
                    holder: if holder.is_empty() {
                        "not yet written".into()
                    } else {
                        holder.to_string()
                    },
                });
            }
            Err((_, errno)) => return Err(lock_err(errno.into())),
        };
        (|| {
            file.set_len(0)?;
            file.rewind()?;
            writeln!(file, "{}", std::process::id())?;
            file.flush()
        })()
        .map_err(lock_err)?;
        Ok(Self { _file: file })
    }
}

fn load_one(path: &Path) -> Result<(OnlineGrnn, Vec<Section>), CheckpointError> {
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
    decode_with(path, &std::fs::read(path).map_err(read_err)?)
}

/// What [`load`] found.
#[derive(Debug)]
pub struct Loaded {
    pub model: OnlineGrnn,
    pub from: PathBuf,
    /// The file's sections, unknown tags included (module docs).
    pub sections: Vec<Section>,
    /// Why a newer file was passed over, if one was.
    pub skipped: Option<CheckpointError>,
}

/// Resume: the newest good checkpoint compatible with `expected` (`PATH`, else `PATH.prev`).
/// `Ok(None)` when there is none at all; an error when files exist but none is usable, so the
/// caller does not overwrite learned state it could not read.
pub fn load(path: &Path, expected: &OnlineGrnnConfig) -> Result<Option<Loaded>, CheckpointError> {
    load_compatible(path, expected, [false; 3])
}

/// [`load`], with the covariate scales marked in `free_scales` (B-V, CCD, optics; the ones
/// configured `auto`, which the daemon chose on its reservoir and saved in the model's layout)
/// allowed to differ from `expected`'s.
pub fn load_compatible(
    path: &Path,
    expected: &OnlineGrnnConfig,
    free_scales: [bool; 3],
) -> Result<Option<Loaded>, CheckpointError> {
    let prev = previous_path(path);
    let compatible = |found: &OnlineGrnnConfig| {
        let (mut scale, wanted) = (found.scale.as_array(), expected.scale.as_array());
        for k in 0..3 {
            if free_scales[k] {
                scale[k] = wanted[k];
            }
        }
        let mut found = *found;
        found.scale = InputScale {
            b_v_px_per_mag: scale[0],
            ccd_px_per_c: scale[1],
            optics_px_per_c: scale[2],
        };
        found == *expected
    };
    let check = |p: &Path| -> Result<(OnlineGrnn, Vec<Section>), CheckpointError> {
        let (mut model, sections) = load_one(p)?;
        // A configuration may make covariates linear that the file learned without.
        let (found, wanted) = (model.config().linear_covariates, expected.linear_covariates);
        let added = (0..3).all(|k| wanted[k] || !found[k]);
        let mut same_linear = *model.config();
        same_linear.linear_covariates = wanted;
        if !(added && compatible(&same_linear)) {
            return Err(CheckpointError::Incompatible {
                path: p.to_path_buf(),
                detail: format!("file {:?}, configured {:?}", model.config(), expected),
            });
        }
        if found != wanted {
            model
                .add_linear_covariates(wanted)
                .map_err(|source| CheckpointError::Layout {
                    path: p.to_path_buf(),
                    source,
                })?;
            tracing::info!(
                "{}: linear covariates {wanted:?} added to a model learned with {found:?}: its \
                 samples count as taken at the reference covariates",
                p.display()
            );
        }
        Ok((model, sections))
    };
    if !path.exists() && !prev.exists() {
        return Ok(None);
    }
    let first_error = match path.exists().then(|| check(path)) {
        Some(Ok((model, sections))) => {
            return Ok(Some(Loaded {
                model,
                from: path.to_path_buf(),
                sections,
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
            Ok((model, sections)) => {
                return Ok(Some(Loaded {
                    model,
                    from: prev,
                    sections,
                    skipped: first_error,
                }))
            }
            Err(e) => {
                return Err(match first_error {
                    Some(first) => CheckpointError::NeitherLoads {
                        checkpoint: Box::new(first),
                        previous: Box::new(e),
                    },
                    None => e,
                })
            }
        }
    }
    Err(first_error.unwrap_or(CheckpointError::Malformed {
        path: path.to_path_buf(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::interface::ErrorEstimator;
    use crate::estimators::interface::Sample;
    use crate::measurement::covariates::Covariates;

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
    fn scales_chosen_live_load_only_where_the_configuration_says_auto() {
        let dir = std::env::temp_dir().join(format!("stu-ckpt-scales-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("model.ckpt");
        let configured = OnlineGrnnConfig::new(Detector::default());
        let mut chosen = configured;
        chosen.scale.ccd_px_per_c = configured.scale.ccd_px_per_c * 0.9 + 1.0;
        let saved = OnlineGrnn::new(chosen, 25.0).unwrap();
        save(&path, &saved).unwrap();
        // `ccd` auto: the saved (chosen) scale is accepted and kept.
        let loaded = load_compatible(&path, &configured, [false, true, false])
            .unwrap()
            .unwrap();
        assert_eq!(loaded.model.config().scale, chosen.scale);
        // Fixed scales, or another one auto: the layout differs, and the load says so.
        for free in [[false; 3], [true, false, true]] {
            assert!(matches!(
                load_compatible(&path, &configured, free),
                Err(CheckpointError::Incompatible { .. })
            ));
        }
        let _ = std::fs::remove_dir_all(&dir);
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
            load_one(&previous_path(&path)).unwrap().0.samples_learned(),
            100
        );
        // Both corrupt: the error names both files and why each failed.
        for p in [path.clone(), previous_path(&path)] {
            let mut bytes = std::fs::read(&p).unwrap();
            let mid = bytes.len() / 2;
            bytes[mid] ^= 0x40;
            std::fs::write(&p, &bytes).unwrap();
        }
        let both = load(&path, &expected).unwrap_err().to_string();
        let (current, previous) = (path.display().to_string(), previous_path(&path));
        assert!(
            both.contains(&format!("{current}: checksum mismatch"))
                && both.contains(&format!("{}: checksum mismatch", previous.display())),
            "{both}"
        );
        save(&path, &model(400)).unwrap();
        // Truncation, wrong version, other layout: clear errors.
        std::fs::write(&path, &encode(&model(5))[..40]).unwrap();
        assert!(matches!(
            load_one(&path),
            Err(CheckpointError::Checksum { .. })
        ));
        let mut v3 = encode(&model(5));
        v3[8] = 3;
        assert!(matches!(
            decode(&path, &v3),
            Err(CheckpointError::Version { found: 3, .. })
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

    /// A file with the given format version in its header and a valid checksum.
    fn with_version(bytes: &[u8], version: u32) -> Vec<u8> {
        let mut out = bytes[..bytes.len() - 4].to_vec();
        out[8..12].copy_from_slice(&version.to_le_bytes());
        let crc = CRC32C.checksum(&out);
        out.extend(crc.to_le_bytes());
        out
    }

    #[test]
    fn only_versions_this_build_knows_are_read() {
        let path = Path::new("v.ckpt");
        let bytes = encode(&model(50));
        assert_eq!(header_version(&bytes), Some(FORMAT_VERSION));
        assert_eq!(decode(path, &bytes).unwrap().samples_learned(), 50);
        for version in [0, FORMAT_VERSION + 1, u32::MAX] {
            let other = with_version(&bytes, version);
            assert!(!verify(&other), "{version}");
            let err = decode(path, &other).unwrap_err();
            assert!(
                matches!(err, CheckpointError::Version { found, .. } if found == version),
                "{err}"
            );
            assert!(err.to_string().contains("reads versions 1 to"), "{err}");
        }
        // Bytes left over after the payload are malformed, not silently cut.
        let mut long = bytes[..bytes.len() - 4].to_vec();
        long.push(0);
        let len = u64::from_le_bytes(long[12..20].try_into().unwrap()) + 1;
        long[12..20].copy_from_slice(&len.to_le_bytes());
        let crc = CRC32C.checksum(&long);
        long.extend(crc.to_le_bytes());
        assert!(matches!(
            decode(path, &long),
            Err(CheckpointError::Malformed { .. })
        ));
    }

    #[test]
    fn sections_round_trip_and_unknown_tags_are_kept() {
        let path = Path::new("s.ckpt");
        let m = model(200);
        let sections = vec![
            Section {
                tag: *b"ESEL",
                bytes: vec![1, 2, 3],
            },
            Section {
                tag: *b"ZZZZ",
                bytes: vec![],
            },
            Section {
                tag: *b"PHAS",
                bytes: (0..=255).collect(),
            },
        ];
        let bytes = encode_with(&m, &sections);
        let (back, got) = decode_with(path, &bytes).unwrap();
        assert_eq!(got, sections);
        assert_eq!(back.node_stats(), m.node_stats());
        assert_eq!(back.samples_learned(), 200);
        // `encode` is `encode_with` no sections.
        assert_eq!(decode_with(path, &encode(&m)).unwrap().1, vec![]);
        // A section running past the end, or a section count too high: malformed, not a panic.
        let body = &bytes[..bytes.len() - 4];
        let tail = body.len() - 256 - 12;
        for (at, value) in [(tail + 4, 0xFFu8), (tail - 12 - 15 - 4, 9)] {
            let mut bad = body.to_vec();
            bad[at] = value;
            let crc = CRC32C.checksum(&bad);
            bad.extend(crc.to_le_bytes());
            assert!(
                matches!(decode(path, &bad), Err(CheckpointError::Malformed { .. })),
                "{at}"
            );
        }
    }

    #[test]
    fn the_path_is_locked_for_one_holder_whose_pid_is_named() {
        let dir = std::env::temp_dir().join(format!("stu-ckpt-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // The directory (two levels) is created.
        let path = dir.join("state/deeper/model.ckpt");
        let held = CheckpointLock::acquire(&path).unwrap();
        let pid = std::process::id().to_string();
        assert_eq!(
            std::fs::read_to_string(lock_path(&path)).unwrap().trim(),
            pid
        );
        // A second claim (another open file, as another process's would be) is refused.
        match CheckpointLock::acquire(&path) {
            Err(CheckpointError::Locked { holder, .. }) => assert_eq!(holder, pid),
            other => panic!("{other:?}"),
        }
        drop(held);
        let again = CheckpointLock::acquire(&path).unwrap();
        drop(again);
        // A directory that cannot be created is a clear error.
        std::fs::write(dir.join("file"), b"x").unwrap();
        assert!(matches!(
            CheckpointLock::acquire(&dir.join("file/model.ckpt")),
            Err(CheckpointError::Directory { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn new_files_from_snapshots_take_the_next_free_name_and_never_replace_one() {
        let dir = std::env::temp_dir().join(format!("stu-ckpt-new-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let base = dir.join("model.ckpt.before-reset-100");
        let first = save_new(&base, &Snapshot::of(&model(10), Vec::new())).unwrap();
        let second = save_new(&base, &Snapshot::of(&model(20), Vec::new())).unwrap();
        assert_eq!(first, dir.join("model.ckpt.before-reset-100-1"));
        assert_eq!(second, dir.join("model.ckpt.before-reset-100-2"));
        let read = |p: &Path| {
            decode(p, &std::fs::read(p).unwrap())
                .unwrap()
                .samples_learned()
        };
        assert_eq!((read(&first), read(&second)), (10, 20));
        // A snapshot writes the same bytes as the model it was taken of.
        let sections = vec![Section {
            tag: *b"ESEL",
            bytes: vec![1, 2, 3],
        }];
        let mut config = OnlineGrnnConfig::new(Detector::default());
        config.linear_covariates = [false, true, false];
        let mut linear = OnlineGrnn::new(config, 25.0).unwrap();
        for i in 0..200 {
            linear.learn(&Sample {
                x_meas_px: (i % 50) as f64 * 9.0 - 220.0,
                y_meas_px: (i % 23) as f64 * 19.0 - 210.0,
                covariates: Covariates {
                    ccd_temp_c: (i % 11) as f64 - 5.0,
                    ..Covariates::default()
                },
                error_px: [0.01, -0.02],
            });
        }
        assert!(linear.linear_state().is_some());
        for m in [model(30), linear] {
            assert_eq!(
                Snapshot::of(&m, sections.clone()).encode(),
                encode_with(&m, &sections)
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn save_keeps_the_previous_file_and_clears_stale_temporaries() {
        let dir = std::env::temp_dir().join(format!("stu-ckpt-prev-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("model.ckpt");
        save(&path, &model(10)).unwrap();
        assert!(!previous_path(&path).exists());
        save(&path, &model(20)).unwrap();
        save(&path, &model(30)).unwrap();
        let read = |p: &Path| {
            decode(p, &std::fs::read(p).unwrap())
                .unwrap()
                .samples_learned()
        };
        assert_eq!((read(&path), read(&previous_path(&path))), (30, 20));
        // Temporaries of a writer that no longer runs, for both names, are removed.
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        let stale = [
            dir.join(format!("model.ckpt.{dead}.tmp")),
            dir.join(format!("model.ckpt.before-reset-100-1.{dead}.tmp")),
            dir.join(format!("model.ckpt.prev.{dead}.tmp")),
        ];
        for f in &stale {
            std::fs::write(f, b"half").unwrap();
        }
        let mut removed = remove_stale_temps(&path).unwrap();
        removed.sort();
        assert_eq!(removed, stale.to_vec());
        let left: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(left.len(), 2, "{left:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
