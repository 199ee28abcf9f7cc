//! `[output]`: where corrected attitude and centroids go.

use serde::Deserialize;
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
