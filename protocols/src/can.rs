//! The exposure message over classic CAN: 29-bit identifiers, 8-byte frames, reassembly.
//!
//! Implements `protocols/icd-can.md` (ICD-CAN). One exposure is sent as HEADER, TIME, TEMPS,
//! optionally ATT_A and ATT_B, then STAR_A and STAR_B for every star slot (§3). Every frame
//! starts with the low 8 bits of the exposure counter; the header carries the star count, so the
//! [`CanReassembler`] knows exactly which frames to expect and completes an exposure on its
//! last frame (§4).

use crate::bad_frame::BadFrameReason;
use crate::decoder::{BadFrame, DecoderStats, TelemetryEvent};
use crate::telemetry::{
    put_be, sign_extend, EncodeError, Exposure, RawExposure, RawStar, Reader, ATT_PRESENT,
    MAX_STARS, VERSION,
};

/// Identifier of the HEADER frame (ICD-CAN §3.1).
pub const ID_HEADER: u32 = 0x1B7_0010;
/// Identifier of the TIME frame (ICD-CAN §3.2).
pub const ID_TIME: u32 = 0x1B7_0011;
/// Identifier of the TEMPS frame (ICD-CAN §3.3).
pub const ID_TEMPS: u32 = 0x1B7_0012;
/// Identifier of the ATT_A frame: q_w, q_x (ICD-CAN §3.4).
pub const ID_ATT_A: u32 = 0x1B7_0013;
/// Identifier of the ATT_B frame: q_y, q_z (ICD-CAN §3.4).
pub const ID_ATT_B: u32 = 0x1B7_0014;
/// Identifier of the STAR_A frame: slot, HIP, magnitude (ICD-CAN §3.5).
pub const ID_STAR_A: u32 = 0x1B7_0020;
/// Identifier of the STAR_B frame: slot, x, y (ICD-CAN §3.5).
pub const ID_STAR_B: u32 = 0x1B7_0021;
/// Largest 29-bit identifier.
pub const MAX_EXTENDED_ID: u32 = 0x1FFF_FFFF;
/// Largest 11-bit identifier.
pub const MAX_STANDARD_ID: u32 = 0x7FF;
/// Default reassembly timeout, measured from the HEADER frame (ICD-CAN §4).
pub const DEFAULT_TIMEOUT_US: u64 = 500_000;
/// Frames of the longest exposure.
pub const MAX_FRAMES_PER_EXPOSURE: usize = 5 + 2 * MAX_STARS;

/// Why a [`CanFrame`] cannot be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CanFrameError {
    /// The identifier does not fit its width.
    #[error("CAN identifier {id:#x} does not fit {bits} bits")]
    IdOutOfRange {
        /// Identifier given.
        id: u32,
        /// Identifier width, 11 or 29.
        bits: u8,
    },
    /// More than 8 data bytes.
    #[error("{len} data bytes, a classic CAN frame holds at most 8")]
    TooLong {
        /// Length given.
        len: usize,
    },
}

/// A classic CAN frame (data or remote), independent of any CAN driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: u32,
    extended: bool,
    remote: bool,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    fn build(id: u32, extended: bool, remote: bool, data: &[u8]) -> Result<Self, CanFrameError> {
        let max = if extended {
            MAX_EXTENDED_ID
        } else {
            MAX_STANDARD_ID
        };
        if id > max {
            return Err(CanFrameError::IdOutOfRange {
                id,
                bits: if extended { 29 } else { 11 },
            });
        }
        let mut buf = [0u8; 8];
        let dst = buf
            .get_mut(..data.len())
            .ok_or(CanFrameError::TooLong { len: data.len() })?;
        dst.copy_from_slice(data);
        Ok(Self {
            id,
            extended,
            remote,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// A data frame with a 29-bit identifier.
    pub fn new_extended(id: u32, data: &[u8]) -> Result<Self, CanFrameError> {
        Self::build(id, true, false, data)
    }

    /// A data frame with an 11-bit identifier.
    pub fn new_standard(id: u32, data: &[u8]) -> Result<Self, CanFrameError> {
        Self::build(id, false, false, data)
    }

    /// A remote (RTR) frame requesting `len` bytes (0..=8).
    pub fn new_remote(id: u32, extended: bool, len: u8) -> Result<Self, CanFrameError> {
        let mut f = Self::build(id, extended, true, &[])?;
        if len > 8 {
            return Err(CanFrameError::TooLong { len: len.into() });
        }
        f.len = len;
        Ok(f)
    }

    /// Identifier (11 or 29 bits, see [`Self::is_extended`]).
    pub fn id(&self) -> u32 {
        self.id
    }

    /// Whether the identifier is 29-bit.
    pub fn is_extended(&self) -> bool {
        self.extended
    }

    /// Whether this is a remote (RTR) frame.
    pub fn is_remote(&self) -> bool {
        self.remote
    }

    /// Data length code, 0..=8.
    pub fn len(&self) -> u8 {
        self.len
    }

    /// Whether the frame carries no data bytes.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Data bytes (empty for remote frames).
    pub fn data(&self) -> &[u8] {
        if self.remote {
            return &[];
        }
        self.data.get(..usize::from(self.len)).unwrap_or(&[])
    }
}

fn frame8(id: u32, data: [u8; 8]) -> CanFrame {
    CanFrame {
        id,
        extended: true,
        remote: false,
        len: 8,
        data,
    }
}

fn to8(v: &[u8]) -> [u8; 8] {
    let mut d = [0u8; 8];
    for (dst, &src) in d.iter_mut().zip(v) {
        *dst = src;
    }
    d
}

/// Two i28 values packed into 56 bits after the counter byte (ICD-CAN §3.4).
fn pack_i28_pair(ctr: u8, a: i32, b: i32) -> [u8; 8] {
    let mask = (1u64 << 28) - 1;
    let v = ((a as u64 & mask) << 28) | (b as u64 & mask);
    let mut d = Vec::with_capacity(8);
    d.push(ctr);
    put_be(&mut d, v, 7);
    to8(&d)
}

/// Append the frames of one exposure to `out`, in the order of ICD-CAN §3.
pub fn encode_exposure_into(e: &Exposure, out: &mut Vec<CanFrame>) -> Result<(), EncodeError> {
    let raw = RawExposure::from_exposure(e)?;
    let ctr = (raw.counter & 0xFF) as u8;
    let n = raw.stars.len() as u8;
    out.reserve(5 + 2 * raw.stars.len());
    let c = raw.counter.to_be_bytes();
    out.push(frame8(
        ID_HEADER,
        [ctr, VERSION, n, raw.att_flags, c[0], c[1], c[2], c[3]],
    ));
    let mut t = vec![ctr];
    put_be(&mut t, raw.time_us, 7);
    out.push(frame8(ID_TIME, to8(&t)));
    let a = raw.ccd_temp.to_be_bytes();
    let b = raw.optics_temp.to_be_bytes();
    out.push(frame8(ID_TEMPS, [ctr, a[0], a[1], b[0], b[1], 0, 0, 0]));
    if raw.att_flags & ATT_PRESENT != 0 {
        let [w, x, y, z] = raw.quat;
        out.push(frame8(ID_ATT_A, pack_i28_pair(ctr, w, x)));
        out.push(frame8(ID_ATT_B, pack_i28_pair(ctr, y, z)));
    }
    for (slot, s) in raw.stars.iter().enumerate() {
        let slot = slot as u8;
        let h = s.hip.to_be_bytes();
        let m = s.mag.to_be_bytes();
        out.push(frame8(
            ID_STAR_A,
            [ctr, slot, h[0], h[1], h[2], h[3], m[0], m[1]],
        ));
        let mut d = vec![ctr, slot];
        put_be(&mut d, s.x as u64, 3);
        put_be(&mut d, s.y as u64, 3);
        out.push(frame8(ID_STAR_B, to8(&d)));
    }
    Ok(())
}

/// The frames of one exposure, in the order of ICD-CAN §3.
pub fn encode_exposure(e: &Exposure) -> Result<Vec<CanFrame>, EncodeError> {
    let mut v = Vec::new();
    encode_exposure_into(e, &mut v)?;
    Ok(v)
}

/// Whether `id` (29-bit) is one of this protocol's tracker -> host identifiers.
pub fn is_protocol_id(id: u32) -> bool {
    matches!(
        id,
        ID_HEADER | ID_TIME | ID_TEMPS | ID_ATT_A | ID_ATT_B | ID_STAR_A | ID_STAR_B
    )
}

/// Counters of the reassembler beyond [`DecoderStats`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CanStats {
    /// Frames pushed.
    pub frames: u64,
    /// Frames of other identifiers (other nodes on the bus, remote frames, 11-bit frames).
    pub foreign: u64,
    /// Frames of an exposure already reported bad, dropped silently.
    pub discarded: u64,
}

#[derive(Debug, Clone)]
struct Partial {
    ctr: u8,
    raw: RawExposure,
    n_stars: usize,
    att: bool,
    next: usize,
    total: usize,
    frames: usize,
    started_us: u64,
}

impl Partial {
    fn first_star_index(&self) -> usize {
        if self.att {
            5
        } else {
            3
        }
    }

    /// Position of a frame in the expected sequence (ICD-CAN §4), if it has one.
    fn index_of(&self, id: u32, slot: u8) -> Option<usize> {
        let s0 = self.first_star_index();
        let slot = usize::from(slot);
        match id {
            ID_TIME => Some(1),
            ID_TEMPS => Some(2),
            ID_ATT_A if self.att => Some(3),
            ID_ATT_B if self.att => Some(4),
            ID_STAR_A if slot < self.n_stars => Some(s0 + 2 * slot),
            ID_STAR_B if slot < self.n_stars => Some(s0 + 2 * slot + 1),
            _ => None,
        }
    }

    /// Store the fields of frame `data` (already known to be the expected next frame).
    fn fill(&mut self, id: u32, data: &[u8]) -> Option<()> {
        let mut r = Reader::new(data.get(1..)?);
        match id {
            ID_TIME => self.raw.time_us = r.uint(7)?,
            ID_TEMPS => {
                self.raw.ccd_temp = r.int(2)? as i16;
                self.raw.optics_temp = r.int(2)? as i16;
            }
            ID_ATT_A | ID_ATT_B => {
                let v = r.uint(7)?;
                let hi = sign_extend(v >> 28, 28) as i32;
                let lo = sign_extend(v & ((1 << 28) - 1), 28) as i32;
                let base = if id == ID_ATT_A { 0 } else { 2 };
                *self.raw.quat.get_mut(base)? = hi;
                *self.raw.quat.get_mut(base + 1)? = lo;
            }
            ID_STAR_A => {
                let slot = usize::from(r.u8()?);
                let hip = r.uint(4)? as u32;
                let mag = r.int(2)? as i16;
                let s = self.raw.stars.get_mut(slot)?;
                s.hip = hip;
                s.mag = mag;
            }
            ID_STAR_B => {
                let slot = usize::from(r.u8()?);
                let x = r.int(3)? as i32;
                let y = r.int(3)? as i32;
                let s = self.raw.stars.get_mut(slot)?;
                s.x = x;
                s.y = y;
            }
            _ => return None,
        }
        Some(())
    }
}

/// Sans-IO reassembly of exposures from CAN frames (ICD-CAN §4).
///
/// Holds at most one exposure in progress (at most [`MAX_FRAMES_PER_EXPOSURE`] frames' worth of
/// fields), so its memory is bounded whatever arrives.
#[derive(Debug, Clone)]
pub struct CanReassembler {
    timeout_us: u64,
    cur: Option<Partial>,
    /// Counter byte whose remaining frames are dropped silently (already reported).
    skip: Option<u8>,
    stats: DecoderStats,
    can_stats: CanStats,
}

impl Default for CanReassembler {
    fn default() -> Self {
        Self::new(DEFAULT_TIMEOUT_US)
    }
}

impl CanReassembler {
    /// A reassembler that drops exposures still incomplete `timeout_us` after their HEADER.
    pub fn new(timeout_us: u64) -> Self {
        Self {
            timeout_us,
            cur: None,
            skip: None,
            stats: DecoderStats::default(),
            can_stats: CanStats::default(),
        }
    }

    /// Exposure and bad-frame counters.
    pub fn stats(&self) -> &DecoderStats {
        &self.stats
    }

    /// Frame-level counters.
    pub fn can_stats(&self) -> &CanStats {
        &self.can_stats
    }

    /// Count a bad frame found by a layer below (e.g. an slcan line that does not parse).
    pub(crate) fn note_bad(&mut self, reason: BadFrameReason) {
        self.stats.count_bad(reason);
    }

    /// Whether an exposure is in progress.
    pub fn in_progress(&self) -> bool {
        self.cur.is_some()
    }

    fn emit(&mut self, ev: TelemetryEvent, out: &mut Vec<TelemetryEvent>) {
        self.stats.record(&ev);
        out.push(ev);
    }

    fn bad(
        &mut self,
        reason: BadFrameReason,
        len: usize,
        counter: Option<u32>,
        out: &mut Vec<TelemetryEvent>,
    ) {
        self.emit(
            TelemetryEvent::BadFrame(BadFrame {
                reason,
                len,
                counter,
            }),
            out,
        );
    }

    /// Drop the exposure in progress, reporting `reason`; its later frames are dropped silently.
    fn abandon(&mut self, reason: BadFrameReason, out: &mut Vec<TelemetryEvent>) {
        if let Some(p) = self.cur.take() {
            self.skip = Some(p.ctr);
            self.bad(reason, p.frames, Some(p.raw.counter), out);
        }
    }

    /// Report an exposure that has not completed within the timeout (ICD-CAN §4).
    pub fn poll_timeouts(&mut self, now_us: u64, out: &mut Vec<TelemetryEvent>) {
        let expired = self
            .cur
            .as_ref()
            .is_some_and(|p| now_us.saturating_sub(p.started_us) > self.timeout_us);
        if expired {
            self.abandon(BadFrameReason::CanTimeout, out);
        }
    }

    /// Feed one received frame at time `now_us` (ICD-CAN §4).
    pub fn push(&mut self, frame: &CanFrame, now_us: u64, out: &mut Vec<TelemetryEvent>) {
        self.can_stats.frames += 1;
        if !frame.is_extended() || frame.is_remote() || !is_protocol_id(frame.id()) {
            self.can_stats.foreign += 1;
            return;
        }
        self.poll_timeouts(now_us, out);
        if frame.len() != 8 {
            self.bad(BadFrameReason::CanBadLength, 1, None, out);
            return;
        }
        let data = frame.data();
        let Some(&ctr) = data.first() else {
            return;
        };
        if frame.id() == ID_HEADER {
            self.start(ctr, data, now_us, out);
            return;
        }
        let slot = data.get(1).copied().unwrap_or(0);
        let (matches, index, expected) = match &self.cur {
            Some(p) if p.ctr == ctr => (true, p.index_of(frame.id(), slot), p.next),
            _ => (false, None, 0),
        };
        if !matches {
            if self.skip == Some(ctr) {
                self.can_stats.discarded += 1;
            } else {
                self.skip = Some(ctr);
                self.bad(BadFrameReason::CanCounterMismatch, 1, None, out);
            }
            return;
        }
        if index != Some(expected) {
            self.abandon(BadFrameReason::CanMissingFrame, out);
            return;
        }
        let filled = self.cur.as_mut().and_then(|p| {
            p.frames += 1;
            p.next += 1;
            p.fill(frame.id(), data)
        });
        if filled.is_none() {
            self.abandon(BadFrameReason::InvalidField, out);
            return;
        }
        if self.cur.as_ref().is_some_and(|p| p.next == p.total) {
            if let Some(p) = self.cur.take() {
                match p.raw.to_exposure() {
                    Ok(e) => self.emit(TelemetryEvent::Exposure(e), out),
                    Err(reason) => {
                        self.skip = Some(p.ctr);
                        self.bad(reason, p.frames, Some(p.raw.counter), out);
                    }
                }
            }
        }
    }

    fn start(&mut self, ctr: u8, data: &[u8], now_us: u64, out: &mut Vec<TelemetryEvent>) {
        self.abandon(BadFrameReason::CanMissingFrame, out);
        self.skip = None;
        let mut r = Reader::new(data.get(1..).unwrap_or(&[]));
        let version = r.u8().unwrap_or(0);
        let n = usize::from(r.u8().unwrap_or(0));
        let att_flags = r.u8().unwrap_or(0);
        let counter = r.uint(4).unwrap_or(0) as u32;
        let reason = if version != VERSION {
            Some(BadFrameReason::UnsupportedVersion)
        } else if n > MAX_STARS || (counter & 0xFF) as u8 != ctr {
            Some(BadFrameReason::InvalidField)
        } else {
            None
        };
        if let Some(reason) = reason {
            self.skip = Some(ctr);
            self.bad(reason, 1, Some(counter), out);
            return;
        }
        let att = att_flags & ATT_PRESENT != 0;
        let total = 3 + if att { 2 } else { 0 } + 2 * n;
        self.cur = Some(Partial {
            ctr,
            raw: RawExposure {
                counter,
                time_us: 0,
                ccd_temp: 0,
                optics_temp: 0,
                att_flags,
                quat: [0; 4],
                stars: vec![
                    RawStar {
                        hip: 0,
                        x: 0,
                        y: 0,
                        mag: 0
                    };
                    n
                ],
            },
            n_stars: n,
            att,
            next: 1,
            total,
            frames: 1,
            started_us: now_us,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn i28_pair_packs_big_endian() {
        let d = pack_i28_pair(7, -1, 1);
        assert_eq!(d, [7, 0xFF, 0xFF, 0xFF, 0xF0, 0x00, 0x00, 0x01]);
    }

    #[test]
    fn frame_limits() {
        assert!(CanFrame::new_extended(0x2000_0000, &[]).is_err());
        assert!(CanFrame::new_standard(0x800, &[]).is_err());
        assert!(CanFrame::new_standard(0x7FF, &[0; 9]).is_err());
        assert_eq!(
            CanFrame::new_remote(1, false, 4).map(|f| f.data().len()),
            Ok(0)
        );
    }
}
