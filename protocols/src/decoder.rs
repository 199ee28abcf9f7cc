//! The seam between a tracker link and the daemon: decoder/encoder traits and bad-frame reports.
//!
//! Implements the plug-in contract of `protocols/README.md` §4. The daemon never names a
//! concrete protocol: it feeds received bytes into a [`TelemetryDecoder`] and re-emits corrected
//! exposures through a [`TelemetryEncoder`]. This crate ships two of each
//! ([`crate::uart::UartDecoder`] / [`crate::uart::UartEncoder`], and
//! [`crate::slcan::SlcanCanDecoder`] / [`crate::slcan::SlcanCanEncoder`]); a vendor's ICD plugs
//! in as one more implementation.
//!
//! A bad frame is data, not an error (STYLE.md): it comes out as
//! [`TelemetryEvent::BadFrame`] with a [`BadFrameReason`] and is counted in [`DecoderStats`];
//! the decoder carries on with the next frame.

use crate::bad_frame::BadFrameReason;
use crate::telemetry::{EncodeError, Exposure};

/// A discarded frame, reported as data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BadFrame {
    /// Why it was discarded.
    pub reason: BadFrameReason,
    /// How much was discarded: bytes for byte-stream framings, CAN frames for CAN.
    pub len: usize,
    /// The exposure counter it belonged to, when known.
    pub counter: Option<u32>,
}

/// What a decoder hands back.
#[derive(Debug, Clone, PartialEq)]
pub enum TelemetryEvent {
    /// A complete, checked exposure.
    Exposure(Exposure),
    /// A well-framed message with a good CRC that is not an exposure (another message
    /// identifier of ICD-TM §2, e.g. a host -> tracker command seen on an inline link), passed on
    /// whole so an inline forwarder can relay it unchanged.
    Message {
        /// Message identifier (first byte).
        msg_id: u8,
        /// The whole message body, identifier included, CRC excluded.
        body: Vec<u8>,
    },
    /// A discarded frame.
    BadFrame(BadFrame),
}

/// Running counters of a decoder.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Exposures decoded.
    pub exposures: u64,
    /// Non-exposure messages passed on.
    pub messages: u64,
    /// Frames (or CAN exposures) discarded, per reason in the order of [`BadFrameReason::ALL`].
    pub bad: [u64; BadFrameReason::ALL.len()],
}

impl DecoderStats {
    /// Discarded count for one reason.
    pub fn bad(&self, reason: BadFrameReason) -> u64 {
        self.bad.get(reason.index()).copied().unwrap_or(0)
    }

    /// Discarded count over all reasons.
    pub fn total_bad(&self) -> u64 {
        self.bad.iter().sum()
    }

    pub(crate) fn count_bad(&mut self, reason: BadFrameReason) {
        if let Some(c) = self.bad.get_mut(reason.index()) {
            *c = c.saturating_add(1);
        }
    }

    /// Count an event as it is emitted.
    pub(crate) fn record(&mut self, ev: &TelemetryEvent) {
        match ev {
            TelemetryEvent::Exposure(_) => self.exposures += 1,
            TelemetryEvent::Message { .. } => self.messages += 1,
            TelemetryEvent::BadFrame(b) => self.count_bad(b.reason),
        }
    }
}

/// Bytes from a tracker link in, exposures and bad-frame reports out (README.md §4).
///
/// Implementations are sans-IO: they keep a bounded buffer, never block, and take the time as
/// an argument. `now_us` is any monotonic microsecond clock of the caller's choosing.
pub trait TelemetryDecoder {
    /// Feed bytes as they arrive, in any chunking; decoded events are appended to `out`.
    fn push(&mut self, bytes: &[u8], now_us: u64, out: &mut Vec<TelemetryEvent>);

    /// Let time pass with no new bytes, so incomplete messages can time out. Decoders without
    /// timeouts do nothing.
    fn poll_timeouts(&mut self, now_us: u64, out: &mut Vec<TelemetryEvent>) {
        let _ = (now_us, out);
    }

    /// Counters since creation.
    fn stats(&self) -> &DecoderStats;

    /// Bytes currently held in internal buffers; never more than [`Self::max_buffered`].
    fn buffered(&self) -> usize;

    /// The bound on [`Self::buffered`].
    fn max_buffered(&self) -> usize;

    /// Link-level units decoded so far that need not end in an event: the slcan lines of an
    /// exposure still being reassembled (ICD-CAN §5.3). A caller that meters bytes between
    /// events counts these as progress. Decoders whose every unit is an event report 0.
    fn link_units(&self) -> u64 {
        0
    }
}

/// Exposures in, bytes for the same tracker link out: the inline re-emission path.
pub trait TelemetryEncoder {
    /// Append the encoding of one exposure to `out`. On error nothing is appended.
    fn encode(&mut self, exposure: &Exposure, out: &mut Vec<u8>) -> Result<(), EncodeError>;
}
