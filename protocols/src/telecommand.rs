//! Telecommands to the daemon and their acknowledgements as CCSDS Space Packets.
//!
//! Implements `protocols/icd-output.md` §5 (ICD-OUT): a telecommand is a CCSDS 133.0-B-2
//! telecommand packet (type 1) of APID [`APID_TELECOMMAND`] whose one-byte secondary header is
//! the command code (§5.2), followed by the command's arguments and closed by the same CRC-16
//! Packet Error Control as the telemetry (§2.3). The daemon answers every telecommand it can attribute (one whose primary
//! header it could read) with a telemetry packet of APID [`APID_TC_ACK`] (§5.4), accepted or
//! rejected with a reason; §5.3 gives the receiver checks in order.

use crate::ccsds::{
    decode_tm_frame, encode_tm, CcsdsError, PacketInfo, CRC16, PEC_LEN, PRIMARY_HEADER_LEN,
    SEQ_COUNT_MODULO,
};
use crate::telemetry::{EncodeError, Reader};

/// APID of every telecommand to the daemon (ICD-OUT §5.1).
pub const APID_TELECOMMAND: u16 = 0x180;
/// APID of the telecommand acknowledgement, daemon -> ground (ICD-OUT §5.4).
pub const APID_TC_ACK: u16 = 0x120;
/// The confirmation argument `RESET_MODEL` must carry (ICD-OUT §5.2).
pub const RESET_CONFIRMATION: [u8; 5] = *b"RESET";
/// User data length of the acknowledgement (ICD-OUT §5.4).
pub const TC_ACK_LEN: usize = 8;
/// Shortest telecommand: primary header, command code, PEC.
pub const MIN_TC_LEN: usize = PRIMARY_HEADER_LEN + 1 + PEC_LEN;

/// What `SET_SIGMA` asks for (ICD-OUT §5.2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SigmaRequest {
    /// Back to the automatic (leave-one-out) choice.
    Auto,
    /// This kernel width, px, until set back to auto.
    Fixed(f64),
}

/// A telecommand (ICD-OUT §5.2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Telecommand {
    /// Code 1: stop learning (the model keeps correcting).
    Freeze,
    /// Code 2: resume learning.
    Unfreeze,
    /// Code 3: write a checkpoint now.
    CheckpointNow,
    /// Code 4: replace the model by a fresh one, keeping the old one as a checkpoint backup.
    ResetModel,
    /// Code 5: fix sigma or return it to automatic.
    SetSigma(SigmaRequest),
}

impl Telecommand {
    /// Command code on the wire.
    pub fn code(&self) -> u8 {
        match self {
            Self::Freeze => 1,
            Self::Unfreeze => 2,
            Self::CheckpointNow => 3,
            Self::ResetModel => 4,
            Self::SetSigma(_) => 5,
        }
    }

    /// Length of the packet data field before the PEC (command code and arguments) of the
    /// command with this code, if the code is defined.
    pub fn user_data_len(code: u8) -> Option<usize> {
        match code {
            1..=3 => Some(1),
            4 => Some(1 + RESET_CONFIRMATION.len()),
            5 => Some(10),
            _ => None,
        }
    }
}

/// Why a telecommand was rejected: the reason code of the acknowledgement (ICD-OUT §5.3, §5.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, thiserror::Error)]
pub enum TcReason {
    /// 1: fewer bytes than the header, its length field or the shortest command need.
    #[error("too_short")]
    TooShort,
    /// 2: bytes after the end of the packet.
    #[error("trailing_bytes")]
    TrailingBytes,
    /// 3: not version 000, type TC, secondary header flag 1, unsegmented.
    #[error("bad_primary_header")]
    BadPrimaryHeader,
    /// 4: the PEC does not match.
    #[error("bad_crc")]
    BadCrc,
    /// 5: an APID other than [`APID_TELECOMMAND`].
    #[error("unknown_apid")]
    UnknownApid,
    /// 6: a command code §5.2 does not define.
    #[error("unknown_command")]
    UnknownCommand,
    /// 7: user data length other than the command's.
    #[error("length_mismatch")]
    LengthMismatch,
    /// 8: an argument the command does not allow.
    #[error("invalid_argument")]
    InvalidArgument,
    /// 9: more telecommands than `telecommand.max_per_s` allows.
    #[error("rate_limited")]
    RateLimited,
    /// 10: the command was valid but executing it failed (e.g. the checkpoint write).
    #[error("execution_failed")]
    ExecutionFailed,
    /// 11: the command needs checkpoints and `checkpoint.path` is off.
    #[error("no_checkpoint")]
    NoCheckpoint,
}

impl TcReason {
    /// Every reason, in code order.
    pub const ALL: [TcReason; 11] = [
        Self::TooShort,
        Self::TrailingBytes,
        Self::BadPrimaryHeader,
        Self::BadCrc,
        Self::UnknownApid,
        Self::UnknownCommand,
        Self::LengthMismatch,
        Self::InvalidArgument,
        Self::RateLimited,
        Self::ExecutionFailed,
        Self::NoCheckpoint,
    ];

    /// Reason code on the wire (1..=11; 0 means accepted).
    pub fn code(self) -> u8 {
        Self::ALL
            .iter()
            .position(|r| *r == self)
            .map_or(0, |i| i as u8 + 1)
    }

    /// From a nonzero wire code.
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.get(usize::from(code).checked_sub(1)?).copied()
    }

    /// The name used in logs, metrics and the ICD.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::TooShort => "too_short",
            Self::TrailingBytes => "trailing_bytes",
            Self::BadPrimaryHeader => "bad_primary_header",
            Self::BadCrc => "bad_crc",
            Self::UnknownApid => "unknown_apid",
            Self::UnknownCommand => "unknown_command",
            Self::LengthMismatch => "length_mismatch",
            Self::InvalidArgument => "invalid_argument",
            Self::RateLimited => "rate_limited",
            Self::ExecutionFailed => "execution_failed",
            Self::NoCheckpoint => "no_checkpoint",
        }
    }
}

/// Primary-header fields of a telecommand, echoed in its acknowledgement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TcHeader {
    /// APID (11 bits).
    pub apid: u16,
    /// Sequence count (14 bits), set by the ground.
    pub seq_count: u16,
}

/// A telecommand that failed the checks of ICD-OUT §5.3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("telecommand rejected: {reason}")]
pub struct TcRejected {
    /// The header, when at least the 6 header bytes were there (then it is acknowledged).
    pub header: Option<TcHeader>,
    /// Command code, 0 when it could not be read or the PEC failed.
    pub command_code: u8,
    /// Why.
    pub reason: TcReason,
}

fn be16(bytes: &[u8], at: usize) -> u16 {
    u16::from_be_bytes([
        bytes.get(at).copied().unwrap_or(0),
        bytes.get(at + 1).copied().unwrap_or(0),
    ])
}

/// Decode one telecommand occupying all of `bytes` (one UDP datagram), checks in the order of
/// ICD-OUT §5.3.
pub fn decode_telecommand(bytes: &[u8]) -> Result<(Telecommand, TcHeader), TcRejected> {
    let reject = |header, command_code, reason| TcRejected {
        header,
        command_code,
        reason,
    };
    if bytes.len() < PRIMARY_HEADER_LEN {
        return Err(reject(None, 0, TcReason::TooShort));
    }
    let first = be16(bytes, 0);
    let psc = be16(bytes, 2);
    let tc_header = TcHeader {
        apid: first & 0x7FF,
        seq_count: psc & 0x3FFF,
    };
    let header = Some(tc_header);
    let len = PRIMARY_HEADER_LEN + usize::from(be16(bytes, 4)) + 1;
    if bytes.len() < len.max(MIN_TC_LEN) {
        return Err(reject(header, 0, TcReason::TooShort));
    }
    if bytes.len() > len {
        return Err(reject(header, 0, TcReason::TrailingBytes));
    }
    // Version 000, type TC (1), secondary header flag 1; sequence flags 11 (unsegmented).
    if first & 0xF800 != 0x1800 || psc & 0xC000 != 0xC000 {
        return Err(reject(header, 0, TcReason::BadPrimaryHeader));
    }
    let (body, _) = bytes.split_at(len - PEC_LEN);
    if be16(bytes, len - PEC_LEN) != CRC16.checksum(body) {
        return Err(reject(header, 0, TcReason::BadCrc));
    }
    if first & 0x7FF != APID_TELECOMMAND {
        return Err(reject(header, 0, TcReason::UnknownApid));
    }
    let user = body.get(PRIMARY_HEADER_LEN..).unwrap_or(&[]);
    let mut r = Reader::new(user);
    let code = r.u8().unwrap_or(0);
    let expected = Telecommand::user_data_len(code)
        .ok_or_else(|| reject(header, code, TcReason::UnknownCommand))?;
    if user.len() != expected {
        return Err(reject(header, code, TcReason::LengthMismatch));
    }
    let invalid = || reject(header, code, TcReason::InvalidArgument);
    let command = match code {
        1 => Telecommand::Freeze,
        2 => Telecommand::Unfreeze,
        3 => Telecommand::CheckpointNow,
        4 => {
            if r.take(RESET_CONFIRMATION.len()) != Some(&RESET_CONFIRMATION[..]) {
                return Err(invalid());
            }
            Telecommand::ResetModel
        }
        _ => {
            let mode = r.u8().ok_or_else(invalid)?;
            let sigma = r.f64().ok_or_else(invalid)?;
            Telecommand::SetSigma(match mode {
                0 if sigma.to_bits() == 0 => SigmaRequest::Auto,
                1 if sigma.is_finite() && sigma > 0.0 => SigmaRequest::Fixed(sigma),
                _ => return Err(invalid()),
            })
        }
    };
    Ok((command, tc_header))
}

/// Encode `command` as a telecommand with sequence count `seq_count` (modulo 2^14) into `out`,
/// cleared first (ICD-OUT §5.1-5.2). What a ground system sends; the daemon only decodes.
pub fn encode_telecommand(command: &Telecommand, seq_count: u16, out: &mut Vec<u8>) {
    out.clear();
    out.resize(PRIMARY_HEADER_LEN, 0);
    out.push(command.code());
    match command {
        Telecommand::ResetModel => out.extend_from_slice(&RESET_CONFIRMATION),
        Telecommand::SetSigma(request) => {
            let (mode, sigma) = match request {
                SigmaRequest::Auto => (0u8, 0.0f64),
                SigmaRequest::Fixed(s) => (1, *s),
            };
            out.push(mode);
            out.extend_from_slice(&sigma.to_be_bytes());
        }
        _ => {}
    }
    // Packet data length: user data + PEC - 1 (CCSDS 133.0-B-2 §4.1.3.5); at most 11 here.
    let data_len = (out.len() - PRIMARY_HEADER_LEN + PEC_LEN - 1) as u16;
    let first = 0x1800 | (APID_TELECOMMAND & 0x7FF); // TC, secondary header (the command code)
    let psc = 0xC000 | (seq_count % SEQ_COUNT_MODULO);
    for (slot, byte) in out
        .iter_mut()
        .zip([first, psc, data_len].iter().flat_map(|w| w.to_be_bytes()))
    {
        *slot = byte;
    }
    let crc = CRC16.checksum(out);
    out.extend_from_slice(&crc.to_be_bytes());
}

/// The acknowledgement of one telecommand (ICD-OUT §5.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TcAck {
    /// Time tag of the last exposure the daemon handled (tracker clock, us), 0 before the first.
    pub time_us: u64,
    /// The acknowledged telecommand's header.
    pub tc: TcHeader,
    /// Its command code (0 when it could not be read).
    pub command_code: u8,
    /// `None`: accepted and executed; otherwise why it was rejected.
    pub rejected: Option<TcReason>,
}

/// Encode `ack` with sequence count `seq_count` into `out`, cleared first (ICD-OUT §5.4).
pub fn encode_ack(ack: &TcAck, seq_count: u16, out: &mut Vec<u8>) -> Result<(), EncodeError> {
    encode_tm(APID_TC_ACK, ack.time_us, seq_count, out, |out| {
        out.extend_from_slice(&(ack.tc.apid & 0x7FF).to_be_bytes());
        out.extend_from_slice(&(ack.tc.seq_count & 0x3FFF).to_be_bytes());
        out.push(ack.command_code);
        out.push(u8::from(ack.rejected.is_some()));
        out.push(ack.rejected.map_or(0, TcReason::code));
        out.push(0);
        Ok(())
    })
}

/// Decode an acknowledgement occupying all of `bytes`: the telemetry checks of ICD-OUT §4, then
/// §5.4's (length; result 0 or 1; reason 0 exactly when accepted; reserved bits zero).
pub fn decode_ack(bytes: &[u8]) -> Result<(TcAck, PacketInfo), CcsdsError> {
    let frame = decode_tm_frame(bytes)?;
    if frame.info.apid != APID_TC_ACK {
        return Err(CcsdsError::UnknownApid(frame.info.apid));
    }
    let mut r = frame.user_data;
    if r.remaining() != TC_ACK_LEN {
        return Err(CcsdsError::LengthMismatch {
            found: r.remaining(),
            expected: TC_ACK_LEN,
        });
    }
    let field = |v: Option<u64>| v.ok_or(CcsdsError::InvalidField("ack length"));
    let apid = field(r.uint(2))? as u16;
    let seq = field(r.uint(2))? as u16;
    let command_code = field(r.uint(1))? as u8;
    let result = field(r.uint(1))? as u8;
    let reason = field(r.uint(1))? as u8;
    let reserved = field(r.uint(1))?;
    if apid > 0x7FF || seq > 0x3FFF || reserved != 0 {
        return Err(CcsdsError::InvalidField("ack reserved bits"));
    }
    let rejected = match (result, reason) {
        (0, 0) => None,
        (1, code) => Some(TcReason::from_code(code).ok_or(CcsdsError::InvalidField("ack reason"))?),
        _ => return Err(CcsdsError::InvalidField("ack result")),
    };
    Ok((
        TcAck {
            time_us: frame.time_us,
            tc: TcHeader {
                apid,
                seq_count: seq,
            },
            command_code,
            rejected,
        },
        frame.info,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reason_codes_round_trip() {
        for (i, r) in TcReason::ALL.iter().enumerate() {
            assert_eq!(r.code() as usize, i + 1);
            assert_eq!(TcReason::from_code(r.code()), Some(*r));
            assert_eq!(r.to_string(), r.as_str());
        }
        assert_eq!(TcReason::from_code(0), None);
        assert_eq!(TcReason::from_code(12), None);
    }
}
