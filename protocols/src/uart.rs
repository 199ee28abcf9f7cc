//! RS-422 / UART framing: SLIP-style byte stuffing with a CRC-32C trailer.
//!
//! Implements `protocols/icd-uart.md` (ICD-UART). A frame on the wire is
//! `FEND, stuff(body ++ crc32c(body) as 4 big-endian bytes), FEND` (§2, §3); the body is a
//! message of ICD-TM. [`UartDecoder`] is a streaming, bounded decoder that resynchronises on the
//! next FEND after any bad frame (§4).

use crc::{Crc, Table, CRC_32_ISCSI};

use crate::bad_frame::BadFrameReason;
use crate::decoder::{BadFrame, DecoderStats, TelemetryDecoder, TelemetryEncoder, TelemetryEvent};
use crate::telemetry::{EncodeError, Exposure, MSG_EXPOSURE};

/// Frame delimiter (ICD-UART §2).
pub const FEND: u8 = 0xC0;
/// Frame escape (ICD-UART §2).
pub const FESC: u8 = 0xDB;
/// Escaped FEND: `FESC TFEND` stands for a 0xC0 data byte (ICD-UART §2).
pub const TFEND: u8 = 0xDC;
/// Escaped FESC: `FESC TFESC` stands for a 0xDB data byte (ICD-UART §2).
pub const TFESC: u8 = 0xDD;
/// Length of the CRC trailer (ICD-UART §3).
pub const CRC_LEN: usize = 4;
/// Default maximum frame length: body plus CRC, before stuffing (ICD-UART §2).
pub const MAX_FRAME_LEN: usize = 1024;
/// Smallest frame a decoder accepts: a one-byte body plus the CRC.
pub const MIN_FRAME_LEN: usize = 1 + CRC_LEN;

/// CRC-32C (`crc` catalogue name `CRC_32_ISCSI`, check value 0xE3069283), ICD-UART §3.
pub const CRC32C: Crc<u32, Table<16>> = Crc::<u32, Table<16>>::new(&CRC_32_ISCSI);

/// Append `data` to `out` with FEND/FESC stuffed (ICD-UART §2).
fn stuff(data: &[u8], out: &mut Vec<u8>) {
    let mut rest = data;
    while let Some(i) = rest.iter().position(|&b| b == FEND || b == FESC) {
        let Some((run, tail)) = rest.split_at_checked(i) else {
            break;
        };
        out.extend_from_slice(run);
        let Some((&special, tail)) = tail.split_first() else {
            break;
        };
        out.push(FESC);
        out.push(if special == FEND { TFEND } else { TFESC });
        rest = tail;
    }
    out.extend_from_slice(rest);
}

/// Frame a message body: FEND, stuffed body and CRC, FEND (ICD-UART §2-3).
///
/// The caller keeps `body.len() + CRC_LEN <= MAX_FRAME_LEN` for receivers with the default
/// limit; every exposure does.
pub fn encode_frame(body: &[u8], out: &mut Vec<u8>) {
    out.reserve(body.len() + body.len() / 16 + 2 * CRC_LEN + 2);
    out.push(FEND);
    stuff(body, out);
    stuff(&CRC32C.checksum(body).to_be_bytes(), out);
    out.push(FEND);
}

/// Encode one exposure as one UART frame appended to `out` (ICD-UART §2, ICD-TM §3).
pub fn encode_exposure(exposure: &Exposure, out: &mut Vec<u8>) -> Result<(), EncodeError> {
    let mut body = Vec::with_capacity(crate::telemetry::MAX_MESSAGE_LEN);
    exposure.encode_message(&mut body)?;
    encode_frame(&body, out);
    Ok(())
}

/// [`TelemetryEncoder`] for the UART link.
#[derive(Debug, Default, Clone)]
pub struct UartEncoder {
    body: Vec<u8>,
}

impl UartEncoder {
    /// A new encoder.
    pub fn new() -> Self {
        Self::default()
    }
}

impl TelemetryEncoder for UartEncoder {
    fn encode(&mut self, exposure: &Exposure, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        self.body.clear();
        exposure.encode_message(&mut self.body)?;
        encode_frame(&self.body, out);
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    /// Collecting a frame body.
    Collect,
    /// The previous byte was FESC.
    Escape,
    /// Throwing bytes away until the next FEND, then reporting `reason`.
    Discard(BadFrameReason),
}

/// Streaming UART frame decoder (ICD-UART §4).
///
/// Holds at most `max_frame_len` bytes; feeds of any size and split anywhere give the same
/// events. Bytes before the first FEND are treated as a frame (a decoder that starts mid-frame
/// reports one bad frame, then locks on).
#[derive(Debug, Clone)]
pub struct UartDecoder {
    buf: Vec<u8>,
    max_frame_len: usize,
    /// Wire bytes of the current frame so far (stuffing included, delimiters excluded).
    wire_len: usize,
    state: State,
    stats: DecoderStats,
}

impl Default for UartDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl UartDecoder {
    /// A decoder with the default maximum frame length [`MAX_FRAME_LEN`].
    pub fn new() -> Self {
        Self::with_max_frame_len(MAX_FRAME_LEN)
    }

    /// A decoder accepting frames of up to `max_frame_len` bytes (body plus CRC, unstuffed);
    /// values below [`MIN_FRAME_LEN`] are raised to it.
    pub fn with_max_frame_len(max_frame_len: usize) -> Self {
        let max_frame_len = max_frame_len.max(MIN_FRAME_LEN);
        Self {
            buf: Vec::with_capacity(max_frame_len),
            max_frame_len,
            wire_len: 0,
            state: State::Collect,
            stats: DecoderStats::default(),
        }
    }

    /// Feed bytes; events are appended to `out`. Same as [`TelemetryDecoder::push`] without a
    /// clock, which this framing does not need.
    pub fn push_bytes(&mut self, mut bytes: &[u8], out: &mut Vec<TelemetryEvent>) {
        while !bytes.is_empty() {
            match self.state {
                State::Discard(reason) => match bytes.iter().position(|&b| b == FEND) {
                    Some(i) => {
                        self.wire_len = self.wire_len.saturating_add(i);
                        bytes = bytes.get(i + 1..).unwrap_or(&[]);
                        self.emit_bad(reason, out);
                    }
                    None => {
                        self.wire_len = self.wire_len.saturating_add(bytes.len());
                        return;
                    }
                },
                State::Escape => {
                    let Some((&b, rest)) = bytes.split_first() else {
                        return;
                    };
                    bytes = rest;
                    if b == FEND {
                        // A frame may not end inside an escape sequence.
                        self.emit_bad(BadFrameReason::BadEscape, out);
                        continue;
                    }
                    self.wire_len += 1;
                    match b {
                        TFEND => self.push_data(&[FEND]),
                        TFESC => self.push_data(&[FESC]),
                        _ => self.state = State::Discard(BadFrameReason::BadEscape),
                    }
                }
                State::Collect => {
                    let i = bytes
                        .iter()
                        .position(|&b| b == FEND || b == FESC)
                        .unwrap_or(bytes.len());
                    let Some((run, rest)) = bytes.split_at_checked(i) else {
                        return;
                    };
                    self.wire_len += run.len();
                    self.push_data(run);
                    let Some((&special, rest)) = rest.split_first() else {
                        return;
                    };
                    bytes = rest;
                    if special == FEND {
                        match self.state {
                            State::Discard(reason) => self.emit_bad(reason, out),
                            _ => self.end_frame(out),
                        }
                    } else {
                        self.wire_len += 1;
                        if self.state == State::Collect {
                            self.state = State::Escape;
                        }
                    }
                }
            }
        }
    }

    /// Append unstuffed data, switching to discard when the frame outgrows the limit.
    fn push_data(&mut self, data: &[u8]) {
        if self.state == State::Escape {
            self.state = State::Collect;
        }
        if self.buf.len() + data.len() > self.max_frame_len {
            self.buf.clear();
            self.state = State::Discard(BadFrameReason::Oversize);
        } else {
            self.buf.extend_from_slice(data);
        }
    }

    fn emit_bad(&mut self, reason: BadFrameReason, out: &mut Vec<TelemetryEvent>) {
        let ev = TelemetryEvent::BadFrame(BadFrame {
            reason,
            len: self.wire_len,
            counter: None,
        });
        self.reset();
        self.stats.record(&ev);
        out.push(ev);
    }

    fn reset(&mut self) {
        self.buf.clear();
        self.wire_len = 0;
        self.state = State::Collect;
    }

    /// A FEND closed the frame in `buf` (ICD-UART §4).
    fn end_frame(&mut self, out: &mut Vec<TelemetryEvent>) {
        if self.wire_len == 0 {
            // Back-to-back FENDs: inter-frame fill, not a frame.
            return;
        }
        let ev = match self.check_frame() {
            Ok(ev) => ev,
            Err(reason) => TelemetryEvent::BadFrame(BadFrame {
                reason,
                len: self.wire_len,
                counter: None,
            }),
        };
        self.reset();
        self.stats.record(&ev);
        out.push(ev);
    }

    fn check_frame(&self) -> Result<TelemetryEvent, BadFrameReason> {
        if self.buf.len() < MIN_FRAME_LEN {
            return Err(BadFrameReason::TooShort);
        }
        let (body, crc) = self
            .buf
            .split_at_checked(self.buf.len() - CRC_LEN)
            .ok_or(BadFrameReason::TooShort)?;
        let crc: [u8; CRC_LEN] = crc.try_into().map_err(|_| BadFrameReason::TooShort)?;
        if CRC32C.checksum(body) != u32::from_be_bytes(crc) {
            return Err(BadFrameReason::BadCrc);
        }
        match body.first() {
            Some(&MSG_EXPOSURE) => Exposure::decode_message(body).map(TelemetryEvent::Exposure),
            Some(&msg_id) => Ok(TelemetryEvent::Message {
                msg_id,
                body: body.to_vec(),
            }),
            None => Err(BadFrameReason::TooShort),
        }
    }
}

impl TelemetryDecoder for UartDecoder {
    fn push(&mut self, bytes: &[u8], _now_us: u64, out: &mut Vec<TelemetryEvent>) {
        self.push_bytes(bytes, out);
    }

    fn stats(&self) -> &DecoderStats {
        &self.stats
    }

    fn buffered(&self) -> usize {
        self.buf.len()
    }

    fn max_buffered(&self) -> usize {
        self.max_frame_len
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_check_value() {
        assert_eq!(CRC32C.checksum(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn stuffing_round_trip_of_specials() {
        let mut out = Vec::new();
        stuff(&[1, FEND, 2, FESC, FESC], &mut out);
        assert_eq!(out, [1, FESC, TFEND, 2, FESC, TFESC, FESC, TFESC]);
    }

    #[test]
    fn oversize_frame_is_reported_and_next_frame_survives() {
        let mut dec = UartDecoder::with_max_frame_len(8);
        let mut wire = vec![FEND];
        wire.extend_from_slice(&[0x55; 20]);
        encode_frame(&[0x90, 1, 2], &mut wire);
        let mut out = Vec::new();
        dec.push_bytes(&wire, &mut out);
        assert_eq!(out.len(), 2);
        assert!(matches!(
            out.first(),
            Some(TelemetryEvent::BadFrame(BadFrame {
                reason: BadFrameReason::Oversize,
                len: 20,
                ..
            }))
        ));
        assert!(matches!(
            out.get(1),
            Some(TelemetryEvent::Message { msg_id: 0x90, .. })
        ));
        assert!(dec.buffered() <= 8);
    }
}
