//! `[output]`: where corrected attitude and centroids go.

use crate::config::error::{address, key_error, ConfigError};
use crate::config::serial::{serial, slcan_bitrate, SerialKeys};
use crate::config::settings::{AttitudePackets, InlineOutput, InputSource};
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;

/// `[output]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OutputFile {
    /// CCSDS packet destinations, `IP:PORT` (IPv4 or IPv6, e.g. `[::1]:10015`).
    pub udp: Vec<String>,
    /// Allow broadcast destinations in `udp` (e.g. `255.255.255.255:10015`); without it a
    /// broadcast destination stops the start.
    pub udp_broadcast: bool,
    /// Inline re-emission: `uart` or `slcan` on `inline_device`, or `can` on `inline_interface`.
    pub inline_kind: Option<String>,
    pub inline_device: Option<String>,
    /// SocketCAN interface for `inline_kind = "can"`.
    pub inline_interface: Option<String>,
    pub inline_baud: u32,
    /// `none`, `even` or `odd`.
    pub inline_parity: String,
    pub inline_stop_bits: u8,
    /// Bit rate an slcan inline adapter is opened at (S0..S8 as bit/s).
    pub inline_can_bitrate: u32,
    /// Directory for `corrected.csv` and `corrected_attitude.csv`.
    pub log_dir: Option<PathBuf>,
    /// Attitude packet version sent: `v2` (APID 0x102), `v1` (APID 0x100) or `both`.
    pub attitude_packet: String,
}

impl Default for OutputFile {
    fn default() -> Self {
        Self {
            udp: vec!["127.0.0.1:10015".into()],
            udp_broadcast: false,
            inline_kind: None,
            inline_device: None,
            inline_interface: None,
            inline_baud: 115_200,
            inline_parity: "none".into(),
            inline_stop_bits: 1,
            inline_can_bitrate: 1_000_000,
            log_dir: None,
            attitude_packet: "v2".into(),
        }
    }
}

/// The config keys of the inline serial port, for error messages.
const INLINE_KEYS: SerialKeys = SerialKeys {
    device: "output.inline_device",
    baud: "output.inline_baud",
    parity: "output.inline_parity",
    stop_bits: "output.inline_stop_bits",
};

/// The validated `[output]` section, apart from what passes through unchanged.
pub(crate) struct OutputSettings {
    pub udp: Vec<SocketAddr>,
    pub inline: Option<InlineOutput>,
    pub attitude_packets: AttitudePackets,
}

impl OutputFile {
    /// Check `[output]`; the inline kind may be inferred from the `input` it follows.
    pub(crate) fn validate(&self, input: &InputSource) -> Result<OutputSettings, ConfigError> {
        let udp = self
            .udp
            .iter()
            .map(|a| address("output.udp", a))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(OutputSettings {
            udp,
            inline: self.inline(input)?,
            attitude_packets: self.attitude_packets()?,
        })
    }

    /// Where corrected exposures are re-emitted, if anywhere.
    fn inline(&self, input: &InputSource) -> Result<Option<InlineOutput>, ConfigError> {
        match self.inline_kind(input)? {
            None => Ok(None),
            Some("can") => Ok(Some(InlineOutput::Can {
                interface: self
                    .inline_interface
                    .clone()
                    .filter(|i| !i.is_empty())
                    .ok_or_else(|| {
                        key_error(
                            "output.inline_interface",
                            "a CAN interface name is required (e.g. can1)",
                        )
                    })?,
            })),
            Some(kind @ ("uart" | "slcan")) => Ok(Some(InlineOutput::Serial {
                slcan: if kind == "slcan" {
                    Some(slcan_bitrate(self.inline_can_bitrate).ok_or_else(|| {
                        key_error(
                            "output.inline_can_bitrate",
                            format!(
                                "{} bit/s is not one of the slcan rates S0..S8",
                                self.inline_can_bitrate
                            ),
                        )
                    })?)
                } else {
                    None
                },
                serial: serial(
                    &INLINE_KEYS,
                    &self.inline_device,
                    self.inline_baud,
                    &self.inline_parity,
                    self.inline_stop_bits,
                )?,
            })),
            Some(other) => Err(key_error(
                "output.inline_kind",
                format!("`{other}`: expected uart, slcan or can"),
            )),
        }
    }

    /// The inline kind: as configured, or inferred when only the device or interface is given
    /// (the input's own protocol on a serial device, `can` on an interface). A device with a
    /// SocketCAN input cannot be inferred and is refused rather than ignored.
    fn inline_kind(&self, input: &InputSource) -> Result<Option<&str>, ConfigError> {
        let device = self.inline_device.as_deref().is_some_and(|d| !d.is_empty());
        let interface = self
            .inline_interface
            .as_deref()
            .is_some_and(|d| !d.is_empty());
        if let Some(kind) = self.inline_kind.as_deref() {
            return Ok(Some(kind));
        }
        match (device, interface) {
            (false, false) => Ok(None),
            (true, true) => Err(key_error(
                "output.inline_kind",
                "both output.inline_device and output.inline_interface are set: name the kind (uart, slcan or can)",
            )),
            (false, true) => Ok(Some("can")),
            (true, false) => match input {
                InputSource::Uart(_) | InputSource::Replay { slcan: false, .. } => {
                    Ok(Some("uart"))
                }
                InputSource::Slcan { .. } | InputSource::Replay { slcan: true, .. } => {
                    Ok(Some("slcan"))
                }
                InputSource::Can { .. } => Err(key_error(
                    "output.inline_kind",
                    "output.inline_device is set but the input is SocketCAN, so the serial protocol cannot be inferred: set --inline-kind uart or slcan",
                )),
            },
        }
    }

    /// Which attitude packet versions are sent.
    fn attitude_packets(&self) -> Result<AttitudePackets, ConfigError> {
        match self.attitude_packet.as_str() {
            "v2" => Ok(AttitudePackets {
                v1: false,
                v2: true,
            }),
            "v1" => Ok(AttitudePackets {
                v1: true,
                v2: false,
            }),
            "both" => Ok(AttitudePackets { v1: true, v2: true }),
            other => Err(key_error(
                "output.attitude_packet",
                format!("`{other}`: expected v2, v1 or both"),
            )),
        }
    }
}
