//! Sans-IO codecs for the star tracker wire protocols specified beside this crate in `protocols/`.
//!
//! Nothing here touches a port, a socket, a clock or a thread: decoders take bytes (or CAN frames)
//! and the current time as arguments and hand back decoded values; encoders append bytes to a
//! caller's buffer. The daemon and the emulator wire these codecs to real links.
//!
//! Every multi-byte integer on every wire defined here is **big-endian** (README.md §2).
//!
//! # Layout
//! - [`telemetry`]: the transport-independent exposure message (ICD-TM): [`Exposure`],
//!   [`Star`], [`TrackerAttitude`], limits, fixed-point quantisation and the binary message body.
//! - [`uart`]: SLIP-style framing with CRC-32C for RS-422/UART (ICD-UART), a streaming
//!   [`uart::UartDecoder`].
//! - [`can`]: the exposure as classic CAN frames with 29-bit identifiers (ICD-CAN) and the
//!   [`can::CanReassembler`].
//! - [`slcan`]: the Lawicel ASCII protocol that carries CAN frames over a serial line (ICD-CAN §5).
//! - [`ccsds`]: the daemon's output and reference-attitude input as CCSDS Space Packets (ICD-OUT).
//! - [`telecommand`]: telecommands to the daemon and their acknowledgements (ICD-OUT §5).
//! - [`decoder`]: the [`decoder::TelemetryDecoder`] / [`decoder::TelemetryEncoder`] traits through
//!   which the daemon meets any tracker protocol.
//! - [`bad_frame`]: why a frame was discarded, the vocabulary every decoder shares.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod bad_frame;
pub mod can;
pub mod ccsds;
pub mod decoder;
pub mod slcan;
pub mod telecommand;
pub mod telemetry;
pub mod uart;

pub use bad_frame::BadFrameReason;
pub use decoder::{BadFrame, DecoderStats, TelemetryDecoder, TelemetryEncoder, TelemetryEvent};
pub use telemetry::{EncodeError, Exposure, Star, TrackerAttitude};
