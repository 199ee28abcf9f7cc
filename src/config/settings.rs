//! The validated settings `stu-hil run` works from (what
//! [`ConfigFile::validate`](crate::config::ConfigFile::validate) returns).

use crate::config::learning::ReferenceCheckSettings;
use crate::config::model::{ModelFile, SigmaMode};
use crate::config::telecommand::TelecommandSettings;
use crate::estimators::grnn::gauge::Gauge;
use crate::estimators::grnn::online::{EstimatorMode, OnlineGrnnConfig};
use crate::measurement::attitude::Gate;
use crate::measurement::detector::Detector;
use crate::pipeline::bootstrap::BootstrapSettings;
use crate::pipeline::loo_reference::SelfReferenceSettings;
use crate::pipeline::{LearningSource, NoiseModel};
use nalgebra::UnitQuaternion;
use std::net::SocketAddr;
use std::path::PathBuf;

/// Where telemetry comes from, validated.
#[derive(Debug, Clone, PartialEq)]
pub enum InputSource {
    Uart(SerialSettings),
    Slcan {
        serial: SerialSettings,
        bitrate: u32,
    },
    Can {
        interface: String,
    },
    Replay {
        file: PathBuf,
        slcan: bool,
        paced: bool,
        /// `recorded` pace: the largest time-tag step slept for; beyond it (or backwards) the
        /// pace clock is re-anchored, µs.
        max_gap_us: u64,
    },
}

/// Where corrected exposures are re-emitted for the flight computer under test.
#[derive(Debug, Clone, PartialEq)]
pub enum InlineOutput {
    /// A second serial port: UART frames, or slcan (the adapter is opened at `slcan`'s rate).
    Serial {
        slcan: Option<stu_protocols::slcan::Bitrate>,
        serial: SerialSettings,
    },
    /// A SocketCAN interface: ICD-CAN frames.
    Can { interface: String },
}

/// A serial port's line settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialSettings {
    pub device: String,
    pub baud: u32,
    pub parity: tokio_serial::Parity,
    pub stop_bits: tokio_serial::StopBits,
}

/// Which attitude packets the daemon sends (`output.attitude_packet`, ICD-OUT section 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttitudePackets {
    /// APID 0x100, 88 bytes.
    pub v1: bool,
    /// APID 0x102, 148 bytes, with the reason code and covariance.
    pub v2: bool,
}

/// A validated configuration.
#[derive(Debug, Clone)]
pub struct Settings {
    pub input: InputSource,
    pub reopen_max_backoff_ms: u64,
    pub detector: Detector,
    pub q_stu_body: UnitQuaternion<f64>,
    pub model: OnlineGrnnConfig,
    pub model_file: ModelFile,
    pub sigma: SigmaMode,
    /// Harmonics of the S-curve term when `model.s_curve` is on, else `None`.
    pub s_curve_harmonics: Option<usize>,
    /// `model.estimator`.
    pub estimator: EstimatorMode,
    pub learning: LearningSource,
    /// The map's gauge (section 3.2), resolved from `learning.gauge`.
    pub gauge: Gauge,
    /// `gamma` and the prior of the bootstrap.
    pub bootstrap: BootstrapSettings,
    /// How `self` builds each star's reference.
    pub self_reference: SelfReferenceSettings,
    pub reference_listen: Option<SocketAddr>,
    pub reference_wait_ms: u64,
    /// Who may send references and how far they are believed.
    pub reference_check: ReferenceCheckSettings,
    pub start_frozen: bool,
    pub noise: NoiseModel,
    pub gate: Gate,
    pub max_learn_error_px: f64,
    pub epoch_jyear: f64,
    pub udp: Vec<SocketAddr>,
    /// Broadcast destinations allowed (`output.udp_broadcast`).
    pub udp_broadcast: bool,
    /// Inline re-emission of corrected exposures in the input protocol.
    pub inline: Option<InlineOutput>,
    pub log_dir: Option<PathBuf>,
    pub attitude_packets: AttitudePackets,
    pub checkpoint: Option<PathBuf>,
    pub checkpoint_every_s: f64,
    pub status_every_s: f64,
    pub metrics_listen: Option<SocketAddr>,
    /// Telecommands from the ground (off when `None`).
    pub telecommand: Option<TelecommandSettings>,
}
