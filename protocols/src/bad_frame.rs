//! Why a frame was discarded: the one type the decoders and the message codec share.

/// Why a frame (or a run of bytes, or an incomplete CAN exposure) was discarded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum BadFrameReason {
    /// The frame's CRC does not match its contents (ICD-UART §3).
    BadCrc,
    /// The frame is shorter than the smallest valid one: truncated, or garbage between
    /// delimiters (ICD-UART §4, ICD-TM §3.3).
    TooShort,
    /// The frame grew past the maximum frame length before its end delimiter (ICD-UART §2).
    Oversize,
    /// An escape byte was followed by something other than TFEND or TFESC (ICD-UART §2).
    BadEscape,
    /// The CRC is good but the message length disagrees with its star count (ICD-TM §3.3).
    LengthMismatch,
    /// The message version is not one this decoder reads (ICD-TM §2).
    UnsupportedVersion,
    /// A message identifier this decoder does not know (ICD-TM §2).
    UnknownMessage,
    /// A field holds a value the ICD forbids, e.g. reserved flag bits (ICD-TM §3.3).
    InvalidField,
    /// A CAN exposure lost a frame: a gap in its frame sequence or a new header before it was
    /// complete (ICD-CAN §4).
    CanMissingFrame,
    /// A CAN frame whose exposure counter does not belong to the exposure in progress
    /// (ICD-CAN §4).
    CanCounterMismatch,
    /// A CAN exposure did not complete within the reassembly timeout (ICD-CAN §4).
    CanTimeout,
    /// A CAN frame of this protocol with a data length other than 8 (ICD-CAN §2).
    CanBadLength,
    /// An slcan line that does not parse (ICD-CAN §5).
    SlcanBadLine,
}

impl BadFrameReason {
    /// Every reason, in the order of [`DecoderStats::bad`](crate::decoder::DecoderStats::bad).
    pub const ALL: [BadFrameReason; 13] = [
        Self::BadCrc,
        Self::TooShort,
        Self::Oversize,
        Self::BadEscape,
        Self::LengthMismatch,
        Self::UnsupportedVersion,
        Self::UnknownMessage,
        Self::InvalidField,
        Self::CanMissingFrame,
        Self::CanCounterMismatch,
        Self::CanTimeout,
        Self::CanBadLength,
        Self::SlcanBadLine,
    ];

    /// The snake_case name used in the golden vectors and in logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::BadCrc => "bad_crc",
            Self::TooShort => "too_short",
            Self::Oversize => "oversize",
            Self::BadEscape => "bad_escape",
            Self::LengthMismatch => "length_mismatch",
            Self::UnsupportedVersion => "unsupported_version",
            Self::UnknownMessage => "unknown_message",
            Self::InvalidField => "invalid_field",
            Self::CanMissingFrame => "can_missing_frame",
            Self::CanCounterMismatch => "can_counter_mismatch",
            Self::CanTimeout => "can_timeout",
            Self::CanBadLength => "can_bad_length",
            Self::SlcanBadLine => "slcan_bad_line",
        }
    }

    /// The reason's position in [`Self::ALL`].
    pub(crate) fn index(self) -> usize {
        Self::ALL.iter().position(|&r| r == self).unwrap_or(0)
    }
}

impl core::fmt::Display for BadFrameReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.as_str())
    }
}
