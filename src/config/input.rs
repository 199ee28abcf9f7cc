//! `[input]`: where telemetry comes from.

use serde::Deserialize;
use std::path::PathBuf;

/// `[input]`: where telemetry comes from.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct InputFile {
    /// `uart`, `slcan`, `can` or `replay`.
    pub kind: String,
    /// Serial device (uart, slcan), e.g. `/dev/ttyUSB0` or the emulator's `./stu0`.
    pub device: Option<String>,
    /// Line rate, bit/s (default 115 200, ICD-UART section 1).
    pub baud: u32,
    /// `none`, `even` or `odd`.
    pub parity: String,
    pub stop_bits: u8,
    /// SocketCAN interface (can).
    pub interface: Option<String>,
    /// Recorded raw stream (replay).
    pub file: Option<PathBuf>,
    /// Byte format of the replay file: `uart` or `slcan`.
    pub replay_protocol: String,
    /// `recorded` (paced by the exposures' time tags) or `fast`.
    pub replay_pace: String,
    /// `recorded` pace: a time-tag step larger than this (or backwards) re-anchors the pace
    /// clock at that exposure instead of sleeping for it, s.
    pub replay_max_gap_s: f64,
    /// slcan bit rate setting `S0`..`S8` as bit/s (10000 .. 1000000).
    pub can_bitrate: u32,
    /// Longest wait between reopen attempts of a vanished device, ms.
    pub reopen_max_backoff_ms: u64,
}

impl Default for InputFile {
    fn default() -> Self {
        Self {
            kind: "uart".into(),
            device: None,
            baud: 115_200,
            parity: "none".into(),
            stop_bits: 1,
            interface: None,
            file: None,
            replay_protocol: "uart".into(),
            replay_pace: "fast".into(),
            replay_max_gap_s: 10.0,
            can_bitrate: 1_000_000,
            reopen_max_backoff_ms: 2_000,
        }
    }
}
