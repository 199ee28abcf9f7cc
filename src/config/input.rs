//! `[input]`: where telemetry comes from.

use crate::config::error::{key_error, positive, ConfigError};
use crate::config::serial::{serial, slcan_bitrate, SerialKeys};
use crate::config::settings::InputSource;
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

/// The config keys of the input serial port, for error messages.
const INPUT_KEYS: SerialKeys = SerialKeys {
    device: "input.device",
    baud: "input.baud",
    parity: "input.parity",
    stop_bits: "input.stop_bits",
};

impl InputFile {
    /// Check `[input]` and resolve it into the source the daemon reads.
    pub(crate) fn validate(&self) -> Result<InputSource, ConfigError> {
        match self.kind.as_str() {
            "uart" => Ok(InputSource::Uart(self.serial()?)),
            "slcan" => {
                if slcan_bitrate(self.can_bitrate).is_none() {
                    return Err(key_error(
                        "input.can_bitrate",
                        format!(
                            "{} bit/s is not one of the slcan rates S0..S8",
                            self.can_bitrate
                        ),
                    ));
                }
                Ok(InputSource::Slcan {
                    serial: self.serial()?,
                    bitrate: self.can_bitrate,
                })
            }
            "can" => Ok(InputSource::Can {
                interface: self
                    .interface
                    .clone()
                    .filter(|s| !s.is_empty())
                    .ok_or_else(|| {
                        key_error(
                            "input.interface",
                            "a CAN interface name is required (e.g. can0)",
                        )
                    })?,
            }),
            "replay" => self.replay(),
            other => Err(key_error(
                "input.kind",
                format!("`{other}`: expected uart, slcan, can or replay"),
            )),
        }
    }

    /// The serial port settings of a `uart` or `slcan` input.
    fn serial(&self) -> Result<crate::config::settings::SerialSettings, ConfigError> {
        serial(
            &INPUT_KEYS,
            &self.device,
            self.baud,
            &self.parity,
            self.stop_bits,
        )
    }

    /// The recorded stream, its byte format and its pace, of a `replay` input.
    fn replay(&self) -> Result<InputSource, ConfigError> {
        Ok(InputSource::Replay {
            file: self
                .file
                .clone()
                .ok_or_else(|| key_error("input.file", "a recorded stream file is required"))?,
            slcan: match self.replay_protocol.as_str() {
                "uart" => false,
                "slcan" => true,
                other => {
                    return Err(key_error(
                        "input.replay_protocol",
                        format!("`{other}`: expected uart or slcan"),
                    ))
                }
            },
            paced: match self.replay_pace.as_str() {
                "recorded" => true,
                "fast" => false,
                other => {
                    return Err(key_error(
                        "input.replay_pace",
                        format!("`{other}`: expected recorded or fast"),
                    ))
                }
            },
            max_gap_us: (positive("input.replay_max_gap_s", self.replay_max_gap_s)?.min(1e9) * 1e6)
                as u64,
        })
    }
}
