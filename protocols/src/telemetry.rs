//! The transport-independent exposure message: what a star tracker reports once per exposure.
//!
//! Implements `protocols/icd-telemetry.md` (ICD-TM). The same [`Exposure`] value travels over
//! UART (ICD-UART, the message body framed as-is) and CAN (ICD-CAN, the fields spread over
//! frames); both use the fixed-point quantisation of ICD-TM §3, so a value decoded from either
//! link is identical.

use crate::bad_frame::BadFrameReason;

/// Message identifier of the exposure message (ICD-TM §2).
pub const MSG_EXPOSURE: u8 = 0x01;
/// First message identifier reserved for host -> tracker commands (ICD-TM §2).
pub const MSG_FIRST_COMMAND: u8 = 0x80;
/// Version of the exposure message this crate writes and reads (ICD-TM §2).
pub const VERSION: u8 = 1;
/// Maximum number of stars in one exposure (ICD-TM §3).
pub const MAX_STARS: usize = 64;
/// Length of the exposure message without its star records (ICD-TM §3).
pub const HEADER_LEN: usize = 35;
/// Length of one star record (ICD-TM §3.1).
pub const STAR_LEN: usize = 12;
/// Length of the longest exposure message: [`MAX_STARS`] stars.
pub const MAX_MESSAGE_LEN: usize = HEADER_LEN + MAX_STARS * STAR_LEN;

/// Centroid resolution: 1/8192 px (ICD-TM §3.1).
pub const PX_PER_LSB: f64 = 1.0 / 8192.0;
/// Quaternion component resolution: 2^-26 (ICD-TM §3).
pub const QUAT_PER_LSB: f64 = 1.0 / 67_108_864.0;
/// Temperature resolution: 0.01 degC (ICD-TM §3).
pub const TEMP_C_PER_LSB: f64 = 0.01;
/// Magnitude resolution: 0.001 mag (ICD-TM §3.1).
pub const MAG_PER_LSB: f64 = 0.001;
/// Largest time tag: the field is 56 bits wide (ICD-TM §3).
pub const MAX_TIME_US: u64 = (1 << 56) - 1;

/// Attitude flag bit: a quaternion is present (ICD-TM §3).
pub const ATT_PRESENT: u8 = 0x01;
/// Attitude flag bit: the tracker marks its solution valid (ICD-TM §3).
pub const ATT_VALID: u8 = 0x02;

const LSB_PER_PX: f64 = 8192.0;
const LSB_PER_QUAT: f64 = 67_108_864.0;
const PX_RAW_MIN: i64 = -(1 << 23);
const PX_RAW_MAX: i64 = (1 << 23) - 1;
const QUAT_RAW_LIMIT: i64 = 1 << 26;

/// The tracker's own attitude solution, as it reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerAttitude {
    /// `q_stu_icrs` as `[w, x, y, z]`, Hamilton, scalar first: rotates ICRS vectors into the
    /// STU frame (csv-formats.md §1). Each component lies in `[-1, 1]`.
    pub q_stu_icrs: [f64; 4],
    /// Whether the tracker flags this solution valid.
    pub valid: bool,
}

/// One identified star of an exposure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Star {
    /// Hipparcos catalogue number.
    pub hip: u32,
    /// Measured centroid column coordinate in the pixel frame (csv-formats.md §1), px.
    pub x_px: f64,
    /// Measured centroid row coordinate in the pixel frame, px.
    pub y_px: f64,
    /// Instrument magnitude.
    pub mag: f64,
}

/// Everything a tracker reports for one exposure (ICD-TM §3).
#[derive(Debug, Clone, PartialEq)]
pub struct Exposure {
    /// Exposure counter; increments by one per exposure and wraps.
    pub counter: u32,
    /// Time tag: microseconds on the tracker clock since the tracker's epoch (ICD-TM §3.2).
    pub time_us: u64,
    /// Detector (CCD) temperature, degC.
    pub ccd_temp_c: f64,
    /// Optics temperature, degC.
    pub optics_temp_c: f64,
    /// The tracker's attitude solution, if it sent one.
    pub attitude: Option<TrackerAttitude>,
    /// Identified stars, at most [`MAX_STARS`].
    pub stars: Vec<Star>,
}

/// Why an exposure (or an output packet) cannot be encoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EncodeError {
    /// More stars than the format holds.
    #[error("{count} stars in one exposure, the format holds at most {max}: drop the faintest")]
    TooManyStars {
        /// Stars given.
        count: usize,
        /// Maximum the format holds.
        max: usize,
    },
    /// A value is not finite or falls outside its field's range.
    #[error("{field} = {value} is outside [{min}, {max}] or not finite")]
    OutOfRange {
        /// Field name as in the ICD.
        field: &'static str,
        /// Offending value.
        value: f64,
        /// Smallest encodable value.
        min: f64,
        /// Largest encodable value.
        max: f64,
    },
    /// The time tag does not fit its field.
    #[error("time tag {time_us} us does not fit the field (max {max} us)")]
    TimeOutOfRange {
        /// Offending time tag.
        time_us: u64,
        /// Largest encodable time tag.
        max: u64,
    },
}

/// Round half away from zero to an integer in `[min, max]` (ICD-TM §3: quantisation rule).
pub(crate) fn quantize(
    value: f64,
    lsb_per_unit: f64,
    min: i64,
    max: i64,
    field: &'static str,
) -> Result<i64, EncodeError> {
    let err = || EncodeError::OutOfRange {
        field,
        value,
        min: min as f64 / lsb_per_unit,
        max: max as f64 / lsb_per_unit,
    };
    if !value.is_finite() {
        return Err(err());
    }
    let raw = (value * lsb_per_unit).round();
    if raw < min as f64 || raw > max as f64 {
        return Err(err());
    }
    Ok(raw as i64)
}

/// The raw (integer) form of an exposure, as it stands in the message fields of ICD-TM §3.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct RawExposure {
    pub counter: u32,
    pub time_us: u64,
    pub ccd_temp: i16,
    pub optics_temp: i16,
    pub att_flags: u8,
    pub quat: [i32; 4],
    pub stars: Vec<RawStar>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct RawStar {
    pub hip: u32,
    pub x: i32,
    pub y: i32,
    pub mag: i16,
}

impl RawStar {
    fn to_star(self) -> Star {
        Star {
            hip: self.hip,
            x_px: f64::from(self.x) * PX_PER_LSB,
            y_px: f64::from(self.y) * PX_PER_LSB,
            mag: f64::from(self.mag) / 1000.0,
        }
    }
}

fn temp_raw(value: f64, field: &'static str) -> Result<i16, EncodeError> {
    let raw = quantize(value, 100.0, i16::MIN.into(), i16::MAX.into(), field)?;
    Ok(i16::try_from(raw).unwrap_or_default())
}

impl RawExposure {
    /// Quantise and range-check an exposure (ICD-TM §3).
    pub(crate) fn from_exposure(e: &Exposure) -> Result<Self, EncodeError> {
        if e.stars.len() > MAX_STARS {
            return Err(EncodeError::TooManyStars {
                count: e.stars.len(),
                max: MAX_STARS,
            });
        }
        if e.time_us > MAX_TIME_US {
            return Err(EncodeError::TimeOutOfRange {
                time_us: e.time_us,
                max: MAX_TIME_US,
            });
        }
        let (att_flags, quat) = match &e.attitude {
            None => (0, [0; 4]),
            Some(a) => {
                let mut q = [0i32; 4];
                for (raw, (&v, name)) in q
                    .iter_mut()
                    .zip(a.q_stu_icrs.iter().zip(["q_w", "q_x", "q_y", "q_z"]))
                {
                    let r = quantize(v, LSB_PER_QUAT, -QUAT_RAW_LIMIT, QUAT_RAW_LIMIT, name)?;
                    *raw = i32::try_from(r).unwrap_or_default();
                }
                let flags = ATT_PRESENT | if a.valid { ATT_VALID } else { 0 };
                (flags, q)
            }
        };
        let mut stars = Vec::with_capacity(e.stars.len());
        for s in &e.stars {
            let x = quantize(s.x_px, LSB_PER_PX, PX_RAW_MIN, PX_RAW_MAX, "x_px")?;
            let y = quantize(s.y_px, LSB_PER_PX, PX_RAW_MIN, PX_RAW_MAX, "y_px")?;
            let mag = quantize(s.mag, 1000.0, i16::MIN.into(), i16::MAX.into(), "mag")?;
            stars.push(RawStar {
                hip: s.hip,
                x: i32::try_from(x).unwrap_or_default(),
                y: i32::try_from(y).unwrap_or_default(),
                mag: i16::try_from(mag).unwrap_or_default(),
            });
        }
        Ok(Self {
            counter: e.counter,
            time_us: e.time_us,
            ccd_temp: temp_raw(e.ccd_temp_c, "ccd_temp_c")?,
            optics_temp: temp_raw(e.optics_temp_c, "optics_temp_c")?,
            att_flags,
            quat,
            stars,
        })
    }

    /// Check the fields a decoder must check (ICD-TM §3.3) and convert to engineering units.
    pub(crate) fn to_exposure(&self) -> Result<Exposure, BadFrameReason> {
        if self.att_flags & !(ATT_PRESENT | ATT_VALID) != 0 {
            return Err(BadFrameReason::InvalidField);
        }
        let present = self.att_flags & ATT_PRESENT != 0;
        let valid = self.att_flags & ATT_VALID != 0;
        if valid && !present {
            return Err(BadFrameReason::InvalidField);
        }
        if self.stars.len() > MAX_STARS || self.time_us > MAX_TIME_US {
            return Err(BadFrameReason::InvalidField);
        }
        let attitude = if present {
            let mut q = [0.0; 4];
            for (out, &raw) in q.iter_mut().zip(self.quat.iter()) {
                if i64::from(raw).abs() > QUAT_RAW_LIMIT {
                    return Err(BadFrameReason::InvalidField);
                }
                *out = f64::from(raw) * QUAT_PER_LSB;
            }
            Some(TrackerAttitude {
                q_stu_icrs: q,
                valid,
            })
        } else {
            if self.quat != [0; 4] {
                return Err(BadFrameReason::InvalidField);
            }
            None
        };
        for s in &self.stars {
            if i64::from(s.x) < PX_RAW_MIN
                || i64::from(s.x) > PX_RAW_MAX
                || i64::from(s.y) < PX_RAW_MIN
                || i64::from(s.y) > PX_RAW_MAX
            {
                return Err(BadFrameReason::InvalidField);
            }
        }
        Ok(Exposure {
            counter: self.counter,
            time_us: self.time_us,
            ccd_temp_c: f64::from(self.ccd_temp) / 100.0,
            optics_temp_c: f64::from(self.optics_temp) / 100.0,
            attitude,
            stars: self.stars.iter().map(|s| s.to_star()).collect(),
        })
    }
}

/// Append `bytes` big-endian bytes of `v` (the low `n` bytes) to `out`.
pub(crate) fn put_be(out: &mut Vec<u8>, v: u64, n: usize) {
    let b = v.to_be_bytes();
    out.extend_from_slice(b.get(8 - n..).unwrap_or(&[]));
}

/// A bounds-checked big-endian reader over a byte slice; every read returns `None` past the end.
pub(crate) struct Reader<'a> {
    buf: &'a [u8],
}

impl<'a> Reader<'a> {
    pub(crate) fn new(buf: &'a [u8]) -> Self {
        Self { buf }
    }
    pub(crate) fn remaining(&self) -> usize {
        self.buf.len()
    }
    pub(crate) fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if self.buf.len() < n {
            return None;
        }
        let (head, tail) = self.buf.split_at(n);
        self.buf = tail;
        Some(head)
    }
    /// Unsigned big-endian integer of `n <= 8` bytes.
    pub(crate) fn uint(&mut self, n: usize) -> Option<u64> {
        let b = self.take(n)?;
        Some(b.iter().fold(0u64, |acc, &x| (acc << 8) | u64::from(x)))
    }
    /// Two's-complement big-endian integer of `n` bytes (1..=8).
    pub(crate) fn int(&mut self, n: usize) -> Option<i64> {
        let v = self.uint(n)?;
        Some(sign_extend(v, 8 * n as u32))
    }
    pub(crate) fn u8(&mut self) -> Option<u8> {
        Some(*self.take(1)?.first()?)
    }
    pub(crate) fn f64(&mut self) -> Option<f64> {
        self.uint(8).map(f64::from_bits)
    }
}

/// Sign-extend the low `bits` bits of `v`.
pub(crate) fn sign_extend(v: u64, bits: u32) -> i64 {
    if bits == 0 || bits >= 64 {
        return v as i64;
    }
    let shift = 64 - bits;
    ((v << shift) as i64) >> shift
}

impl Exposure {
    /// Check that this exposure fits the wire format (ICD-TM §3), without encoding it.
    pub fn validate(&self) -> Result<(), EncodeError> {
        RawExposure::from_exposure(self).map(|_| ())
    }

    /// Append the exposure message body (ICD-TM §3) to `out`.
    pub fn encode_message(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let raw = RawExposure::from_exposure(self)?;
        raw.write(out);
        Ok(())
    }

    /// Decode an exposure message body (ICD-TM §3). The slice must hold exactly one message.
    pub fn decode_message(msg: &[u8]) -> Result<Exposure, BadFrameReason> {
        RawExposure::read(msg)?.to_exposure()
    }
}

impl RawExposure {
    pub(crate) fn write(&self, out: &mut Vec<u8>) {
        out.reserve(HEADER_LEN + STAR_LEN * self.stars.len());
        out.push(MSG_EXPOSURE);
        out.push(VERSION);
        put_be(out, u64::from(self.counter), 4);
        put_be(out, self.time_us, 7);
        out.extend_from_slice(&self.ccd_temp.to_be_bytes());
        out.extend_from_slice(&self.optics_temp.to_be_bytes());
        out.push(self.att_flags);
        for q in self.quat {
            out.extend_from_slice(&q.to_be_bytes());
        }
        out.push(u8::try_from(self.stars.len()).unwrap_or(u8::MAX));
        for s in &self.stars {
            out.extend_from_slice(&s.hip.to_be_bytes());
            put_be(out, s.x as u64, 3);
            put_be(out, s.y as u64, 3);
            out.extend_from_slice(&s.mag.to_be_bytes());
        }
    }

    pub(crate) fn read(msg: &[u8]) -> Result<Self, BadFrameReason> {
        let mut r = Reader::new(msg);
        let short = BadFrameReason::TooShort;
        let id = r.u8().ok_or(short)?;
        if id != MSG_EXPOSURE {
            return Err(BadFrameReason::UnknownMessage);
        }
        let version = r.u8().ok_or(short)?;
        if version != VERSION {
            return Err(BadFrameReason::UnsupportedVersion);
        }
        if msg.len() < HEADER_LEN {
            return Err(short);
        }
        let counter = r.uint(4).ok_or(short)? as u32;
        let time_us = r.uint(7).ok_or(short)?;
        let ccd_temp = r.int(2).ok_or(short)? as i16;
        let optics_temp = r.int(2).ok_or(short)? as i16;
        let att_flags = r.u8().ok_or(short)?;
        let mut quat = [0i32; 4];
        for q in &mut quat {
            *q = r.int(4).ok_or(short)? as i32;
        }
        let n = usize::from(r.u8().ok_or(short)?);
        if n > MAX_STARS {
            return Err(BadFrameReason::InvalidField);
        }
        if r.remaining() != n * STAR_LEN {
            return Err(BadFrameReason::LengthMismatch);
        }
        let mut stars = Vec::with_capacity(n);
        for _ in 0..n {
            stars.push(RawStar {
                hip: r.uint(4).ok_or(short)? as u32,
                x: r.int(3).ok_or(short)? as i32,
                y: r.int(3).ok_or(short)? as i32,
                mag: r.int(2).ok_or(short)? as i16,
            });
        }
        Ok(Self {
            counter,
            time_us,
            ccd_temp,
            optics_temp,
            att_flags,
            quat,
            stars,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sign_extension() {
        assert_eq!(sign_extend(0xFF_FFFF, 24), -1);
        assert_eq!(sign_extend(0x80_0000, 24), -(1 << 23));
        assert_eq!(sign_extend(0x7F_FFFF, 24), (1 << 23) - 1);
        assert_eq!(sign_extend(0x800_0000, 28), -(1 << 27));
    }

    #[test]
    fn quantize_rounds_half_away_from_zero() {
        assert_eq!(quantize(0.005, 100.0, -100, 100, "t"), Ok(1));
        assert_eq!(quantize(-1.5 / 8192.0, LSB_PER_PX, -10, 10, "x"), Ok(-2));
        assert!(quantize(f64::NAN, 1.0, -1, 1, "x").is_err());
        assert!(quantize(1024.0, LSB_PER_PX, PX_RAW_MIN, PX_RAW_MAX, "x").is_err());
        assert_eq!(
            quantize(-1024.0, LSB_PER_PX, PX_RAW_MIN, PX_RAW_MAX, "x"),
            Ok(PX_RAW_MIN)
        );
    }
}
