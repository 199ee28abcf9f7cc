//! The daemon's output and reference-attitude input as CCSDS Space Packets.
//!
//! Implements `protocols/icd-output.md` (ICD-OUT). Every packet is a telemetry Space Packet of
//! CCSDS 133.0-B-2 with its primary header built by the `spacepackets` crate, a CUC time code as
//! secondary header (§2.2), a big-endian user data field per APID (§3) and a CRC-16 Packet Error
//! Control trailer (§2.3). One packet travels in one UDP datagram.

use crc::{Crc, CRC_16_IBM_3740};
use spacepackets::{PacketId, PacketSequenceControl, SpHeader};

use crate::telemetry::{EncodeError, Reader};

/// APID of the corrected-attitude packet (ICD-OUT §3.1).
pub const APID_ATTITUDE: u16 = 0x100;
/// APID of the versioned corrected-attitude packet with validity statistics (ICD-OUT §3.4).
pub const APID_ATTITUDE_V2: u16 = 0x102;
/// APID of the corrected-centroids packet (ICD-OUT §3.2).
pub const APID_CENTROIDS: u16 = 0x101;
/// APID of the reference-attitude packet, the daemon's input (ICD-OUT §3.3).
pub const APID_REFERENCE: u16 = 0x110;
/// APID of the once-a-second housekeeping packet (ICD-OUT §3.5).
pub const APID_HOUSEKEEPING: u16 = 0x130;
/// Primary header length.
pub const PRIMARY_HEADER_LEN: usize = 6;
/// Secondary header (CUC) length: P-field, 4 coarse and 3 fine octets (ICD-OUT §2.2).
pub const SECONDARY_HEADER_LEN: usize = 8;
/// CUC P-field: no extension, agency-defined epoch (level 2), 4 coarse, 3 fine octets.
pub const CUC_PFIELD: u8 = 0x2F;
/// Packet Error Control length (ICD-OUT §2.3).
pub const PEC_LEN: usize = 2;
/// Most corrected stars in one centroids packet (ICD-OUT §3.2).
pub const MAX_CENTROIDS: usize = 1024;
/// Sequence counts wrap at 2^14 (CCSDS 133.0-B-2 §4.1.3.4).
pub const SEQ_COUNT_MODULO: u16 = 1 << 14;

/// CRC-16/IBM-3740 (also called CRC-16/CCITT-FALSE; `crc` catalogue name `CRC_16_IBM_3740`,
/// check value 0x29B1), the ECSS Packet Error Control (ICD-OUT §2.3).
pub const CRC16: Crc<u16> = Crc::<u16>::new(&CRC_16_IBM_3740);

const ATTITUDE_LEN: usize = 88;
const ATTITUDE_V2_LEN: usize = 148;
const CENTROID_LEN: usize = 36;
const REFERENCE_LEN: usize = 37;
const HOUSEKEEPING_LEN: usize = 68;

/// How the daemon currently learns (ICD-OUT §3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LearningMode {
    /// 0: not learning (no reference).
    Off,
    /// 1: from an external reference attitude.
    External,
    /// 2: from the daemon's own multi-star solution.
    SelfSolution,
    /// 3: bootstrap (undistorted neighbourhood, paper section 3.2).
    Bootstrap,
}

impl LearningMode {
    /// Wire code.
    pub fn code(self) -> u8 {
        match self {
            Self::Off => 0,
            Self::External => 1,
            Self::SelfSolution => 2,
            Self::Bootstrap => 3,
        }
    }

    /// From a wire code.
    pub fn from_code(c: u8) -> Option<Self> {
        Some(match c {
            0 => Self::Off,
            1 => Self::External,
            2 => Self::SelfSolution,
            3 => Self::Bootstrap,
            _ => return None,
        })
    }
}

/// Corrected attitude of one exposure (ICD-OUT §3.1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudePacket {
    /// Exposure counter from the tracker.
    pub counter: u32,
    /// Exposure time tag, tracker clock, us.
    pub time_us: u64,
    /// Whether the corrected solution is valid.
    pub valid: bool,
    /// Stars used in the solution.
    pub stars_used: u16,
    /// STU attitude `q_stu_icrs`, `[w, x, y, z]`.
    pub q_stu_icrs: [f64; 4],
    /// Body attitude `q_body_icrs` through the configured mounting, `[w, x, y, z]`.
    pub q_body_icrs: [f64; 4],
    /// RMS of the solution's star residuals, arcsec.
    pub residual_rms_arcsec: f64,
    /// Samples learned so far.
    pub samples_learned: u64,
    /// Whether learning is frozen.
    pub frozen: bool,
    /// Learning mode.
    pub mode: LearningMode,
}

/// Why an attitude is or is not valid: the reason code of ICD-OUT §3.4 (semantics in §3.1,
/// "Validity").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ValidityReason {
    /// 0: valid.
    Valid,
    /// 1: too few stars.
    TooFewStars,
    /// 2: residual test failed.
    ResidualTestFailed,
    /// 3: inconsistent identification.
    InconsistentIdentification,
    /// 4: no solution (solver failed, degenerate geometry).
    NoSolution,
    /// 5: poorly conditioned (a 1-sigma above the configured bound).
    PoorlyConditioned,
}

impl ValidityReason {
    /// Wire code.
    pub fn code(self) -> u8 {
        match self {
            Self::Valid => 0,
            Self::TooFewStars => 1,
            Self::ResidualTestFailed => 2,
            Self::InconsistentIdentification => 3,
            Self::NoSolution => 4,
            Self::PoorlyConditioned => 5,
        }
    }

    /// From a wire code; `None` above 5 (ICD-OUT §4: `invalid_field`).
    pub fn from_code(c: u8) -> Option<Self> {
        Some(match c {
            0 => Self::Valid,
            1 => Self::TooFewStars,
            2 => Self::ResidualTestFailed,
            3 => Self::InconsistentIdentification,
            4 => Self::NoSolution,
            5 => Self::PoorlyConditioned,
            _ => return None,
        })
    }
}

/// Corrected attitude of one exposure, version 2, with its validity statistics (ICD-OUT §3.4).
/// The valid flag on the wire is derived from `reason`, so the two always agree.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeV2Packet {
    /// Exposure counter from the tracker.
    pub counter: u32,
    /// Exposure time tag, tracker clock, us.
    pub time_us: u64,
    /// Whether learning is frozen.
    pub frozen: bool,
    /// Learning mode.
    pub mode: LearningMode,
    /// Stars kept in the solution after gating.
    pub stars_used: u16,
    /// STU attitude `q_stu_icrs`, `[w, x, y, z]` (identity when no solution exists).
    pub q_stu_icrs: [f64; 4],
    /// Body attitude `q_body_icrs`, `[w, x, y, z]` (identity when no solution exists).
    pub q_body_icrs: [f64; 4],
    /// RMS of the kept stars' residuals, arcsec.
    pub residual_rms_arcsec: f64,
    /// Samples learned so far.
    pub samples_learned: u64,
    /// Valid, or why not.
    pub reason: ValidityReason,
    /// Stars offered to the solver (identified, finite, on the detector; before gating).
    pub stars_offered: u16,
    /// 1-sigma attitude error about STU x, y, z from the reported covariance, arcsec.
    pub sigma_arcsec: [f64; 3],
    /// Correlation coefficients of the covariance: xy, xz, yz.
    pub correlations: [f64; 3],
    /// Sum of squared normalised residuals over degrees of freedom.
    pub statistic: f64,
}

impl AttitudeV2Packet {
    /// Whether the solution is valid (flags bit 0).
    pub fn valid(&self) -> bool {
        self.reason == ValidityReason::Valid
    }

    /// The version-1 packet it carries unchanged in its first 88 octets (ICD-OUT §3.4: offsets
    /// 0-87 as §3.1), the valid flag derived from `reason`.
    pub fn v1(&self) -> AttitudePacket {
        AttitudePacket {
            counter: self.counter,
            time_us: self.time_us,
            valid: self.valid(),
            stars_used: self.stars_used,
            q_stu_icrs: self.q_stu_icrs,
            q_body_icrs: self.q_body_icrs,
            residual_rms_arcsec: self.residual_rms_arcsec,
            samples_learned: self.samples_learned,
            frozen: self.frozen,
            mode: self.mode,
        }
    }
}

/// One star's measured and corrected centroid (ICD-OUT §3.2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectedStar {
    /// Hipparcos number.
    pub hip: u32,
    /// Measured x, px.
    pub x_meas_px: f64,
    /// Measured y, px.
    pub y_meas_px: f64,
    /// Corrected x, px.
    pub x_corr_px: f64,
    /// Corrected y, px.
    pub y_corr_px: f64,
}

/// Corrected centroids of one exposure (ICD-OUT §3.2).
#[derive(Debug, Clone, PartialEq)]
pub struct CentroidsPacket {
    /// Exposure counter.
    pub counter: u32,
    /// Exposure time tag, us.
    pub time_us: u64,
    /// Stars, at most [`MAX_CENTROIDS`].
    pub stars: Vec<CorrectedStar>,
}

/// An externally known attitude for one exposure: the daemon's learning input (ICD-OUT §3.3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceAttitudePacket {
    /// Exposure counter it belongs to.
    pub counter: u32,
    /// Exposure time tag, us.
    pub time_us: u64,
    /// Whether the reference is valid.
    pub valid: bool,
    /// True STU attitude `q_stu_icrs`, `[w, x, y, z]`.
    pub q_stu_icrs: [f64; 4],
}

/// The daemon's state once a second: the rigid part learned from the reference, the reference
/// counts and the served lattices (ICD-OUT §3.5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HousekeepingPacket {
    /// Time tag of the last exposure forwarded (0 before the first), us.
    pub time_us: u64,
    /// Whether the reference check is active (external learning): flags bit 0.
    pub reference_check: bool,
    /// Whether learning from the reference is paused at its bound: flags bit 1 (only with
    /// `reference_check`).
    pub reference_paused: bool,
    /// Learning mode.
    pub mode: LearningMode,
    /// Learned rigid part, arcsec: rotation about STU x, about y, roll (0 when inactive).
    pub rigid_arcsec: [f64; 3],
    /// Reference attitudes received and readable since start.
    pub references_received: u64,
    /// References rejected since start, every reason.
    pub references_rejected: u64,
    /// Time since the served lattices were last installed, s.
    pub lattice_age_s: f64,
    /// Lattice installs since start.
    pub lattice_installs: u64,
    /// Background jobs stopped by their budget or cancelled since start, every kind.
    pub jobs_cancelled: u64,
}

/// Any packet of ICD-OUT.
#[derive(Debug, Clone, PartialEq)]
pub enum Packet {
    /// APID [`APID_ATTITUDE`].
    Attitude(AttitudePacket),
    /// APID [`APID_ATTITUDE_V2`].
    AttitudeV2(AttitudeV2Packet),
    /// APID [`APID_CENTROIDS`].
    Centroids(CentroidsPacket),
    /// APID [`APID_REFERENCE`].
    Reference(ReferenceAttitudePacket),
    /// APID [`APID_HOUSEKEEPING`].
    Housekeeping(HousekeepingPacket),
}

impl Packet {
    /// The packet's APID.
    pub fn apid(&self) -> u16 {
        match self {
            Self::Attitude(_) => APID_ATTITUDE,
            Self::AttitudeV2(_) => APID_ATTITUDE_V2,
            Self::Centroids(_) => APID_CENTROIDS,
            Self::Reference(_) => APID_REFERENCE,
            Self::Housekeeping(_) => APID_HOUSEKEEPING,
        }
    }

    fn time_us(&self) -> u64 {
        match self {
            Self::Attitude(p) => p.time_us,
            Self::AttitudeV2(p) => p.time_us,
            Self::Centroids(p) => p.time_us,
            Self::Reference(p) => p.time_us,
            Self::Housekeeping(p) => p.time_us,
        }
    }
}

/// Header fields of a decoded packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PacketInfo {
    /// APID.
    pub apid: u16,
    /// 14-bit sequence count.
    pub seq_count: u16,
    /// Whole packet length, bytes.
    pub len: usize,
}

/// Why bytes are not a packet of ICD-OUT.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CcsdsError {
    /// Fewer bytes than the header or its length field call for.
    #[error("{found} bytes, the packet needs {expected}")]
    TooShort {
        /// Bytes given.
        found: usize,
        /// Bytes needed.
        expected: usize,
    },
    /// Bytes left over after the packet (one packet per datagram, ICD-OUT §2).
    #[error("{extra} bytes after the end of the packet")]
    TrailingBytes {
        /// Extra bytes.
        extra: usize,
    },
    /// Not a version-1 (`000`) telemetry packet with a secondary header, unsegmented.
    #[error("primary header {0:#06x} is not an unsegmented TM packet with secondary header")]
    BadPrimaryHeader(u16),
    /// The Packet Error Control does not match.
    #[error("packet CRC {found:#06x}, computed {computed:#06x}")]
    BadCrc {
        /// CRC in the packet.
        found: u16,
        /// CRC computed.
        computed: u16,
    },
    /// A CUC P-field other than [`CUC_PFIELD`].
    #[error("CUC P-field {0:#04x}, expected 0x2f")]
    BadTimeCode(u8),
    /// An APID this crate does not define.
    #[error("unknown APID {0:#05x}")]
    UnknownApid(u16),
    /// The user data length does not match the APID's layout.
    #[error("user data of {found} bytes, APID layout needs {expected}")]
    LengthMismatch {
        /// Bytes present.
        found: usize,
        /// Bytes the layout needs.
        expected: usize,
    },
    /// A field holds a value the ICD forbids.
    #[error("invalid field {0}")]
    InvalidField(&'static str),
}

/// CUC fields for a time tag: (coarse seconds, fine in units of 2^-24 s), ICD-OUT §2.2.
fn cuc_from_us(time_us: u64) -> Result<(u32, u32), EncodeError> {
    let secs = time_us / 1_000_000;
    let frac = time_us % 1_000_000;
    let coarse = u32::try_from(secs).map_err(|_| EncodeError::TimeOutOfRange {
        time_us,
        max: u64::from(u32::MAX) * 1_000_000 + 999_999,
    })?;
    let fine = ((frac << 24) + 500_000) / 1_000_000;
    Ok((coarse, fine as u32))
}

fn us_from_cuc(coarse: u32, fine: u32) -> u64 {
    u64::from(coarse) * 1_000_000 + ((u64::from(fine) * 1_000_000 + (1 << 23)) >> 24)
}

fn put_f64s(out: &mut Vec<u8>, v: &[f64]) {
    for x in v {
        out.extend_from_slice(&x.to_be_bytes());
    }
}

/// The user data of APID 0x100 (ICD-OUT §3.1), 88 octets; also the first 88 of APID 0x102.
fn put_attitude(out: &mut Vec<u8>, a: &AttitudePacket) {
    out.extend_from_slice(&a.counter.to_be_bytes());
    out.push(u8::from(a.valid) | (u8::from(a.frozen) << 1));
    out.push(a.mode.code());
    out.extend_from_slice(&a.stars_used.to_be_bytes());
    put_f64s(out, &a.q_stu_icrs);
    put_f64s(out, &a.q_body_icrs);
    put_f64s(out, &[a.residual_rms_arcsec]);
    out.extend_from_slice(&a.samples_learned.to_be_bytes());
}

fn user_data(p: &Packet, out: &mut Vec<u8>) -> Result<(), EncodeError> {
    match p {
        Packet::Attitude(a) => put_attitude(out, a),
        Packet::AttitudeV2(a) => {
            // ICD-OUT §3.4, offsets 0-87 as §3.1, then the validity fields from 88.
            put_attitude(out, &a.v1());
            out.push(a.reason.code());
            out.push(0); // reserved
            out.extend_from_slice(&a.stars_offered.to_be_bytes());
            put_f64s(out, &a.sigma_arcsec);
            put_f64s(out, &a.correlations);
            put_f64s(out, &[a.statistic]);
        }
        Packet::Centroids(c) => {
            if c.stars.len() > MAX_CENTROIDS {
                return Err(EncodeError::TooManyStars {
                    count: c.stars.len(),
                    max: MAX_CENTROIDS,
                });
            }
            out.extend_from_slice(&c.counter.to_be_bytes());
            out.extend_from_slice(&(c.stars.len() as u16).to_be_bytes());
            for s in &c.stars {
                out.extend_from_slice(&s.hip.to_be_bytes());
                put_f64s(out, &[s.x_meas_px, s.y_meas_px, s.x_corr_px, s.y_corr_px]);
            }
        }
        Packet::Reference(r) => {
            out.extend_from_slice(&r.counter.to_be_bytes());
            out.push(u8::from(r.valid));
            put_f64s(out, &r.q_stu_icrs);
        }
        Packet::Housekeeping(h) => {
            // ICD-OUT §3.5.
            out.push(u8::from(h.reference_check) | (u8::from(h.reference_paused) << 1));
            out.push(h.mode.code());
            out.extend_from_slice(&0u16.to_be_bytes()); // reserved
            put_f64s(out, &h.rigid_arcsec);
            out.extend_from_slice(&h.references_received.to_be_bytes());
            out.extend_from_slice(&h.references_rejected.to_be_bytes());
            put_f64s(out, &[h.lattice_age_s]);
            out.extend_from_slice(&h.lattice_installs.to_be_bytes());
            out.extend_from_slice(&h.jobs_cancelled.to_be_bytes());
        }
    }
    Ok(())
}

/// Encode `packet` with sequence count `seq_count` (taken modulo 2^14) into `out`, which is
/// cleared first; one call, one datagram (ICD-OUT §2).
pub fn encode_packet(
    packet: &Packet,
    seq_count: u16,
    out: &mut Vec<u8>,
) -> Result<(), EncodeError> {
    encode_tm(packet.apid(), packet.time_us(), seq_count, out, |out| {
        user_data(packet, out)
    })
}

/// Frame the user data that `body` appends as a telemetry packet of `apid` (ICD-OUT §2): primary
/// header, CUC time of `time_us`, the user data, PEC. `out` is cleared first.
pub(crate) fn encode_tm(
    apid: u16,
    time_us: u64,
    seq_count: u16,
    out: &mut Vec<u8>,
    body: impl FnOnce(&mut Vec<u8>) -> Result<(), EncodeError>,
) -> Result<(), EncodeError> {
    out.clear();
    let (coarse, fine) = cuc_from_us(time_us)?;
    out.resize(PRIMARY_HEADER_LEN, 0);
    out.push(CUC_PFIELD);
    out.extend_from_slice(&coarse.to_be_bytes());
    out.extend_from_slice(fine.to_be_bytes().get(1..).unwrap_or(&[0; 3]));
    body(out)?;
    // Data length field: octets in the packet data field minus one (CCSDS 133.0-B-2 §4.1.3.5).
    let data_field_len = out.len() - PRIMARY_HEADER_LEN + PEC_LEN;
    let data_len = u16::try_from(data_field_len - 1).map_err(|_| EncodeError::TooManyStars {
        count: data_field_len,
        max: usize::from(u16::MAX),
    })?;
    let id = PacketId::from(0x0800 | (apid & 0x7FF)); // TM, secondary header present
    let psc = PacketSequenceControl::from(0xC000 | (seq_count % SEQ_COUNT_MODULO)); // unsegmented
    let header = SpHeader::new(id, psc, data_len);
    if let Some(h) = out.get_mut(..PRIMARY_HEADER_LEN) {
        // Cannot fail: the slice has exactly the header length.
        let _ = header.write_to_slice(h);
    }
    let crc = CRC16.checksum(out);
    out.extend_from_slice(&crc.to_be_bytes());
    Ok(())
}

/// Keeps one 14-bit sequence counter per APID and encodes packets with it (ICD-OUT §2.1).
#[derive(Debug, Clone, Default)]
pub struct CcsdsEncoder {
    attitude: u16,
    attitude_v2: u16,
    centroids: u16,
    reference: u16,
    housekeeping: u16,
}

impl CcsdsEncoder {
    /// Counters start at 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Encode `packet` into `out` (cleared first) with its APID's next sequence count, which is
    /// returned.
    pub fn encode(&mut self, packet: &Packet, out: &mut Vec<u8>) -> Result<u16, EncodeError> {
        let ctr = match packet {
            Packet::Attitude(_) => &mut self.attitude,
            Packet::AttitudeV2(_) => &mut self.attitude_v2,
            Packet::Centroids(_) => &mut self.centroids,
            Packet::Reference(_) => &mut self.reference,
            Packet::Housekeeping(_) => &mut self.housekeeping,
        };
        let seq = *ctr;
        encode_packet(packet, seq, out)?;
        *ctr = (seq + 1) % SEQ_COUNT_MODULO;
        Ok(seq)
    }
}

fn f64x4(r: &mut Reader<'_>) -> Option<[f64; 4]> {
    Some([r.f64()?, r.f64()?, r.f64()?, r.f64()?])
}

fn f64x3(r: &mut Reader<'_>) -> Option<[f64; 3]> {
    Some([r.f64()?, r.f64()?, r.f64()?])
}

/// User data of APID 0x100 (ICD-OUT §3.1), also the first 88 octets of APID 0x102 (§3.4),
/// with the receiver checks of §4 on the flags and the learning mode. `short` is the error for
/// running out of bytes.
fn read_attitude(
    r: &mut Reader<'_>,
    time_us: u64,
    short: CcsdsError,
) -> Result<AttitudePacket, CcsdsError> {
    let counter = r.uint(4).ok_or(short)? as u32;
    let flags = r.u8().ok_or(short)?;
    if flags & !0b11 != 0 {
        return Err(CcsdsError::InvalidField("attitude flags"));
    }
    let mode = LearningMode::from_code(r.u8().ok_or(short)?)
        .ok_or(CcsdsError::InvalidField("learning mode"))?;
    let stars_used = r.uint(2).ok_or(short)? as u16;
    let q_stu_icrs = f64x4(r).ok_or(short)?;
    let q_body_icrs = f64x4(r).ok_or(short)?;
    let residual_rms_arcsec = r.f64().ok_or(short)?;
    let samples_learned = r.uint(8).ok_or(short)?;
    Ok(AttitudePacket {
        counter,
        time_us,
        valid: flags & 1 != 0,
        stars_used,
        q_stu_icrs,
        q_body_icrs,
        residual_rms_arcsec,
        samples_learned,
        frozen: flags & 2 != 0,
        mode,
    })
}

/// User data of APID 0x102 (ICD-OUT §3.4) with the receiver checks of §4.
fn decode_attitude_v2(r: &mut Reader<'_>, time_us: u64) -> Result<AttitudeV2Packet, CcsdsError> {
    let short = CcsdsError::TooShort {
        found: r.remaining(),
        expected: ATTITUDE_V2_LEN,
    };
    let head = read_attitude(r, time_us, short)?;
    let reason = ValidityReason::from_code(r.u8().ok_or(short)?)
        .ok_or(CcsdsError::InvalidField("reason code"))?;
    if r.u8().ok_or(short)? != 0 {
        return Err(CcsdsError::InvalidField("reserved byte"));
    }
    if head.valid != (reason == ValidityReason::Valid) {
        return Err(CcsdsError::InvalidField(
            "valid flag disagrees with reason code",
        ));
    }
    let stars_offered = r.uint(2).ok_or(short)? as u16;
    let sigma_arcsec = f64x3(r).ok_or(short)?;
    let correlations = f64x3(r).ok_or(short)?;
    let statistic = r.f64().ok_or(short)?;
    Ok(AttitudeV2Packet {
        counter: head.counter,
        time_us,
        frozen: head.frozen,
        mode: head.mode,
        stars_used: head.stars_used,
        q_stu_icrs: head.q_stu_icrs,
        q_body_icrs: head.q_body_icrs,
        residual_rms_arcsec: head.residual_rms_arcsec,
        samples_learned: head.samples_learned,
        reason,
        stars_offered,
        sigma_arcsec,
        correlations,
        statistic,
    })
}

/// User data of APID 0x130 (ICD-OUT §3.5) with the receiver checks of §4.
fn decode_housekeeping(r: &mut Reader<'_>, time_us: u64) -> Result<HousekeepingPacket, CcsdsError> {
    let short = CcsdsError::TooShort {
        found: r.remaining(),
        expected: HOUSEKEEPING_LEN,
    };
    let flags = r.u8().ok_or(short)?;
    if flags & !0b11 != 0 {
        return Err(CcsdsError::InvalidField("housekeeping flags"));
    }
    if flags == 0b10 {
        return Err(CcsdsError::InvalidField(
            "reference paused without the reference check",
        ));
    }
    let mode = LearningMode::from_code(r.u8().ok_or(short)?)
        .ok_or(CcsdsError::InvalidField("learning mode"))?;
    if r.uint(2).ok_or(short)? != 0 {
        return Err(CcsdsError::InvalidField("reserved bytes"));
    }
    let rigid_arcsec = f64x3(r).ok_or(short)?;
    let references_received = r.uint(8).ok_or(short)?;
    let references_rejected = r.uint(8).ok_or(short)?;
    let lattice_age_s = r.f64().ok_or(short)?;
    let lattice_installs = r.uint(8).ok_or(short)?;
    let jobs_cancelled = r.uint(8).ok_or(short)?;
    Ok(HousekeepingPacket {
        time_us,
        reference_check: flags & 1 != 0,
        reference_paused: flags & 2 != 0,
        mode,
        rigid_arcsec,
        references_received,
        references_rejected,
        lattice_age_s,
        lattice_installs,
        jobs_cancelled,
    })
}

/// A telemetry packet whose framing checked out (ICD-OUT §4 up to the APID): its header
/// fields, time tag and a reader over its user data.
pub(crate) struct TmFrame<'a> {
    pub(crate) info: PacketInfo,
    pub(crate) time_us: u64,
    pub(crate) user_data: Reader<'a>,
}

/// The checks of ICD-OUT §4 that every telemetry packet passes: length, trailing bytes, primary
/// header, PEC and CUC P-field.
pub(crate) fn decode_tm_frame(bytes: &[u8]) -> Result<TmFrame<'_>, CcsdsError> {
    let min = PRIMARY_HEADER_LEN + SECONDARY_HEADER_LEN + PEC_LEN;
    let (header, _) = SpHeader::from_be_bytes(bytes).map_err(|_| CcsdsError::TooShort {
        found: bytes.len(),
        expected: min,
    })?;
    let len = header.packet_len();
    if bytes.len() < len.max(min) {
        return Err(CcsdsError::TooShort {
            found: bytes.len(),
            expected: len.max(min),
        });
    }
    if bytes.len() > len {
        return Err(CcsdsError::TrailingBytes {
            extra: bytes.len() - len,
        });
    }
    let first = u16::from_be_bytes([
        bytes.first().copied().unwrap_or(0),
        bytes.get(1).copied().unwrap_or(0),
    ]);
    let psc = header.psc.raw();
    // Version 000, type TM (0), secondary header flag 1; sequence flags 11 (unsegmented).
    if first & 0xF800 != 0x0800 || psc & 0xC000 != 0xC000 {
        return Err(CcsdsError::BadPrimaryHeader(first));
    }
    let (body, pec) = bytes
        .split_at_checked(len - PEC_LEN)
        .ok_or(CcsdsError::TooShort {
            found: bytes.len(),
            expected: min,
        })?;
    let found = u16::from_be_bytes([
        pec.first().copied().unwrap_or(0),
        pec.get(1).copied().unwrap_or(0),
    ]);
    let computed = CRC16.checksum(body);
    if found != computed {
        return Err(CcsdsError::BadCrc { found, computed });
    }
    let mut r = Reader::new(body.get(PRIMARY_HEADER_LEN..).unwrap_or(&[]));
    let short = CcsdsError::TooShort {
        found: bytes.len(),
        expected: min,
    };
    let pfield = r.u8().ok_or(short)?;
    if pfield != CUC_PFIELD {
        return Err(CcsdsError::BadTimeCode(pfield));
    }
    let coarse = r.uint(4).ok_or(short)? as u32;
    let fine = r.uint(3).ok_or(short)? as u32;
    Ok(TmFrame {
        info: PacketInfo {
            apid: header.packet_id.raw() & 0x7FF,
            seq_count: psc & 0x3FFF,
            len,
        },
        time_us: us_from_cuc(coarse, fine),
        user_data: r,
    })
}

/// Decode one packet occupying all of `bytes` (one UDP datagram), ICD-OUT §2-3.
pub fn decode_packet(bytes: &[u8]) -> Result<(Packet, PacketInfo), CcsdsError> {
    let TmFrame {
        info,
        time_us,
        user_data: mut r,
    } = decode_tm_frame(bytes)?;
    let short = CcsdsError::TooShort {
        found: bytes.len(),
        expected: PRIMARY_HEADER_LEN + SECONDARY_HEADER_LEN + PEC_LEN,
    };
    let apid = info.apid;
    let n = r.remaining();
    let mismatch = |expected: usize| CcsdsError::LengthMismatch { found: n, expected };
    let packet = match apid {
        APID_ATTITUDE => {
            if n != ATTITUDE_LEN {
                return Err(mismatch(ATTITUDE_LEN));
            }
            Packet::Attitude(read_attitude(&mut r, time_us, short)?)
        }
        APID_ATTITUDE_V2 => {
            if n != ATTITUDE_V2_LEN {
                return Err(mismatch(ATTITUDE_V2_LEN));
            }
            Packet::AttitudeV2(decode_attitude_v2(&mut r, time_us)?)
        }
        APID_CENTROIDS => {
            let counter = r.uint(4).ok_or(short)? as u32;
            let count = r.uint(2).ok_or(short)? as usize;
            if count > MAX_CENTROIDS {
                return Err(CcsdsError::InvalidField("star count"));
            }
            if n != 6 + count * CENTROID_LEN {
                return Err(mismatch(6 + count * CENTROID_LEN));
            }
            let mut stars = Vec::with_capacity(count);
            for _ in 0..count {
                let hip = r.uint(4).ok_or(short)? as u32;
                let [x_meas_px, y_meas_px, x_corr_px, y_corr_px] = f64x4(&mut r).ok_or(short)?;
                stars.push(CorrectedStar {
                    hip,
                    x_meas_px,
                    y_meas_px,
                    x_corr_px,
                    y_corr_px,
                });
            }
            Packet::Centroids(CentroidsPacket {
                counter,
                time_us,
                stars,
            })
        }
        APID_REFERENCE => {
            if n != REFERENCE_LEN {
                return Err(mismatch(REFERENCE_LEN));
            }
            let counter = r.uint(4).ok_or(short)? as u32;
            let flags = r.u8().ok_or(short)?;
            if flags & !1 != 0 {
                return Err(CcsdsError::InvalidField("reference flags"));
            }
            let q_stu_icrs = f64x4(&mut r).ok_or(short)?;
            Packet::Reference(ReferenceAttitudePacket {
                counter,
                time_us,
                valid: flags & 1 != 0,
                q_stu_icrs,
            })
        }
        APID_HOUSEKEEPING => {
            if n != HOUSEKEEPING_LEN {
                return Err(mismatch(HOUSEKEEPING_LEN));
            }
            Packet::Housekeeping(decode_housekeeping(&mut r, time_us)?)
        }
        other => return Err(CcsdsError::UnknownApid(other)),
    };
    Ok((packet, info))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc16_check_value() {
        assert_eq!(CRC16.checksum(b"123456789"), 0x29B1);
    }

    #[test]
    fn cuc_round_trips_every_microsecond_of_a_second() {
        for us in 0..1_000_000u64 {
            let t = 86_400_000_000 + us;
            let (c, f) = cuc_from_us(t).unwrap_or((0, 0));
            assert!(f < 1 << 24);
            assert_eq!(us_from_cuc(c, f), t);
        }
    }
}
