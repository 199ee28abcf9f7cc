//! Configuration of `stu-hil run`: a TOML file (every key optional, defaults below), every key
//! also a command-line flag that overrides it, validated into [`Settings`] before anything runs.
//! Errors name the key (`input.baud: ...`).

use crate::attitude::Gate;
use crate::bootstrap::{BootstrapSettings, Positions, PriorSource};
use crate::detector::Detector;
use crate::geometry::euler123;
use crate::grnn::gauge::Gauge;
use crate::grnn::online::OnlineGrnnConfig;
use crate::pipeline::LearningSource;
use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;
use thiserror::Error;

/// A configuration that cannot be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{key}: {message}")]
    Key { key: &'static str, message: String },
}

fn key_error(key: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError::Key {
        key,
        message: message.into(),
    }
}

/// `[input]`: where telemetry comes from.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct InputFile {
    /// `uart`, `slcan`, `can` or `replay`.
    pub kind: String,
    /// Serial device (uart, slcan), e.g. `/dev/ttyUSB0` or the emulator's `./stu0`.
    pub device: Option<String>,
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
            can_bitrate: 1_000_000,
            reopen_max_backoff_ms: 2_000,
        }
    }
}

/// `[detector]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorFile {
    pub pixels: u32,
    pub fov_deg: f64,
}

impl Default for DetectorFile {
    fn default() -> Self {
        Self {
            pixels: 512,
            fov_deg: 8.0,
        }
    }
}

/// `[mounting]`: nominal body -> STU rotation `T_bar` (eq 5) as 1-2-3 Euler angles.
#[derive(Debug, Clone, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct MountingFile {
    pub euler123_deg: [f64; 3],
}

/// `[model]`: the bounded GRNN.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ModelFile {
    /// A number of pixels, `schedule` (eq 19) or `auto` (leave-one-out on a reservoir of recent
    /// samples, scaled to the samples learned).
    pub sigma: String,
    /// Sigma before enough samples for `auto`, and `sigma_0` of `schedule`, px.
    pub sigma_initial_px: f64,
    /// `n_0` of the eq 19 schedule.
    pub schedule_n0: f64,
    /// `q` of the eq 19 schedule.
    pub schedule_q: f64,
    /// Sigma never goes below this many grid steps (the grid cannot resolve less).
    pub sigma_floor_steps: f64,
    pub grid_step_px: f64,
    pub refresh_every_samples: u64,
    /// Samples between two leave-one-out sigma searches (`auto`).
    pub cv_every_samples: u64,
    /// A distortion grid CSV to start from (a ground calibration or `stu-hil calibrate` output).
    pub prior_grid: Option<PathBuf>,
    /// Weight of the prior map in equivalent samples per grid node.
    pub prior_weight: f64,
    /// Covariate nodes of the bounded model (eq 22): star colour B-V (mag).
    pub b_v_axis: AxisFile,
    /// CCD temperature nodes (deg C).
    pub ccd_temp_axis: AxisFile,
    /// Optics temperature nodes (deg C).
    pub optics_temp_axis: AxisFile,
    /// Covariate scales (eq 16): px per magnitude of B-V and px per deg C.
    pub b_v_px_per_mag: f64,
    pub ccd_px_per_c: f64,
    pub optics_px_per_c: f64,
}

/// Nodes along one covariate; `nodes = 1` (the default) leaves the covariate out. Keep the node
/// spacing times the scale at or below sigma, e.g. 2 deg C at 10 px/deg C for sigma 20 px.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AxisFile {
    pub min: f64,
    pub max: f64,
    pub nodes: usize,
}

impl Default for AxisFile {
    fn default() -> Self {
        Self {
            min: 0.0,
            max: 0.0,
            nodes: 1,
        }
    }
}

impl Default for ModelFile {
    fn default() -> Self {
        Self {
            sigma: "auto".into(),
            sigma_initial_px: 40.0,
            schedule_n0: 1_000.0,
            schedule_q: 2.0,
            sigma_floor_steps: 1.5,
            grid_step_px: 8.0,
            refresh_every_samples: 300,
            cv_every_samples: 3_000,
            prior_grid: None,
            prior_weight: 1.0,
            b_v_axis: AxisFile::default(),
            ccd_temp_axis: AxisFile::default(),
            optics_temp_axis: AxisFile::default(),
            b_v_px_per_mag: crate::grnn::InputScale::DEFAULT.b_v_px_per_mag,
            ccd_px_per_c: crate::grnn::InputScale::DEFAULT.ccd_px_per_c,
            optics_px_per_c: crate::grnn::InputScale::DEFAULT.optics_px_per_c,
        }
    }
}

/// `[learning]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LearningFile {
    /// `external`, `self`, `bootstrap` or `off`.
    pub mode: String,
    /// Which rigid component the map keeps (section 3.2): `free`, `rigid-free` (projected out
    /// at every refresh), or `auto` = rigid-free for `self` and `bootstrap`, free otherwise.
    pub gauge: String,
    /// `bootstrap`: radius gamma of the undistorted neighbourhood N0 of the centre, px.
    pub n0_radius_px: f64,
    /// `bootstrap`: the prior attitude, `solution`, `tracker` or `propagated`.
    pub bootstrap_prior: String,
    /// `bootstrap`: centroids the updates fit, `raw` (as the paper writes it) or `corrected`.
    pub bootstrap_positions: String,
    /// Where reference-attitude packets arrive (UDP), for `external`.
    pub reference_listen: String,
    /// How long an exposure waits for its reference before it is counted unmatched, ms.
    pub reference_wait_ms: u64,
    /// Start with learning frozen.
    pub frozen: bool,
    /// One-axis centroid noise assumed for attitude weights, px.
    pub centroid_sigma_px: f64,
    /// Attitude residual gate, in sigmas of `centroid_sigma_px`: the default 20 x 0.05 px = 1 px
    /// keeps stars whose distortion is not yet learned and rejects misidentified ones (which are
    /// many pixels off).
    pub gate_sigma: f64,
    /// Learning errors beyond this are treated as misidentified stars, px.
    pub max_learn_error_px: f64,
    /// Julian year at tracker time tag 0 (proper motion epoch).
    pub epoch_jyear: f64,
}

impl Default for LearningFile {
    fn default() -> Self {
        Self {
            mode: "external".into(),
            gauge: "auto".into(),
            n0_radius_px: crate::bootstrap::DEFAULT_N0_RADIUS_PX,
            bootstrap_prior: "solution".into(),
            bootstrap_positions: "corrected".into(),
            reference_listen: "127.0.0.1:10016".into(),
            reference_wait_ms: 500,
            frozen: false,
            centroid_sigma_px: 0.05,
            gate_sigma: 20.0,
            max_learn_error_px: 2.0,
            epoch_jyear: 2026.0,
        }
    }
}

/// `[output]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OutputFile {
    /// CCSDS packet destinations, `HOST:PORT`.
    pub udp: Vec<String>,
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
}

impl Default for OutputFile {
    fn default() -> Self {
        Self {
            udp: vec!["127.0.0.1:10015".into()],
            inline_kind: None,
            inline_device: None,
            inline_interface: None,
            inline_baud: 115_200,
            inline_parity: "none".into(),
            inline_stop_bits: 1,
            inline_can_bitrate: 1_000_000,
            log_dir: None,
        }
    }
}

/// `[checkpoint]`. An empty `path` switches checkpoints off.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointFile {
    pub path: Option<PathBuf>,
    pub every_s: f64,
}

impl Default for CheckpointFile {
    fn default() -> Self {
        Self {
            path: Some(PathBuf::from("stu-hil-model.ckpt")),
            every_s: 10.0,
        }
    }
}

/// `[status]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StatusFile {
    /// Seconds between status lines (0: none).
    pub every_s: f64,
    /// Prometheus text endpoint, e.g. `127.0.0.1:9464` (off when absent).
    pub metrics_listen: Option<String>,
}

impl Default for StatusFile {
    fn default() -> Self {
        Self {
            every_s: 5.0,
            metrics_listen: None,
        }
    }
}

/// The whole file.
#[derive(Debug, Clone, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ConfigFile {
    pub input: InputFile,
    pub detector: DetectorFile,
    pub mounting: MountingFile,
    pub model: ModelFile,
    pub learning: LearningFile,
    pub output: OutputFile,
    pub checkpoint: CheckpointFile,
    pub status: StatusFile,
}

impl ConfigFile {
    /// Parse TOML text; `origin` names the file in errors.
    pub fn parse(origin: &std::path::Path, text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// Parse TOML text with `section.key = value` overrides applied on top (values in TOML
    /// syntax; anything that does not parse as TOML is taken as a string).
    pub fn parse_with_overrides(
        origin: &std::path::Path,
        text: &str,
        overrides: &[(String, String)],
    ) -> Result<Self, ConfigError> {
        let parse_error = |message: String| ConfigError::Parse {
            path: origin.to_path_buf(),
            message,
        };
        let mut table: toml::Table =
            toml::from_str(text).map_err(|e| parse_error(e.to_string()))?;
        for (key, value) in overrides {
            let Some((section, name)) = key.split_once('.') else {
                return Err(parse_error(format!(
                    "override `{key}`: expected section.key"
                )));
            };
            let value = toml::from_str::<toml::Table>(&format!("v = {value}"))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(value.clone()));
            let entry = table
                .entry(section.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            match entry {
                toml::Value::Table(t) => {
                    t.insert(name.to_string(), value);
                }
                _ => {
                    return Err(parse_error(format!(
                        "override `{key}`: `{section}` is not a section"
                    )))
                }
            }
        }
        toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| parse_error(e.to_string()))
    }

    /// Read and parse a TOML file.
    pub fn read(path: &std::path::Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(path, &text)
    }
}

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

/// How sigma evolves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SigmaMode {
    Fixed(f64),
    Schedule,
    Auto,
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
    pub learning: LearningSource,
    /// The map's gauge (section 3.2), resolved from `learning.gauge`.
    pub gauge: Gauge,
    /// `gamma` and the prior of the bootstrap.
    pub bootstrap: BootstrapSettings,
    pub reference_listen: Option<SocketAddr>,
    pub reference_wait_ms: u64,
    pub start_frozen: bool,
    pub centroid_sigma_px: f64,
    pub gate: Gate,
    pub max_learn_error_px: f64,
    pub epoch_jyear: f64,
    pub udp: Vec<SocketAddr>,
    /// Inline re-emission of corrected exposures in the input protocol.
    pub inline: Option<InlineOutput>,
    pub log_dir: Option<PathBuf>,
    pub checkpoint: Option<PathBuf>,
    pub checkpoint_every_s: f64,
    pub status_every_s: f64,
    pub metrics_listen: Option<SocketAddr>,
}

fn positive(key: &'static str, v: f64) -> Result<f64, ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(key_error(key, format!("{v} must be a positive number")))
    }
}

/// The config keys of one serial port's settings, for error messages.
struct SerialKeys {
    device: &'static str,
    baud: &'static str,
    parity: &'static str,
    stop_bits: &'static str,
}

const INPUT_KEYS: SerialKeys = SerialKeys {
    device: "input.device",
    baud: "input.baud",
    parity: "input.parity",
    stop_bits: "input.stop_bits",
};

const INLINE_KEYS: SerialKeys = SerialKeys {
    device: "output.inline_device",
    baud: "output.inline_baud",
    parity: "output.inline_parity",
    stop_bits: "output.inline_stop_bits",
};

fn serial(
    keys: &SerialKeys,
    device: &Option<String>,
    baud: u32,
    parity: &str,
    stop_bits: u8,
) -> Result<SerialSettings, ConfigError> {
    let device = device
        .clone()
        .filter(|d| !d.is_empty())
        .ok_or_else(|| key_error(keys.device, "a serial device path is required"))?;
    if !(50..=20_000_000).contains(&baud) {
        return Err(key_error(
            keys.baud,
            format!("{baud} is out of range (50..=20000000)"),
        ));
    }
    let parity = match parity {
        "none" => tokio_serial::Parity::None,
        "even" => tokio_serial::Parity::Even,
        "odd" => tokio_serial::Parity::Odd,
        other => {
            return Err(key_error(
                keys.parity,
                format!("`{other}`: expected none, even or odd"),
            ))
        }
    };
    let stop_bits = match stop_bits {
        1 => tokio_serial::StopBits::One,
        2 => tokio_serial::StopBits::Two,
        other => {
            return Err(key_error(
                keys.stop_bits,
                format!("{other}: expected 1 or 2"),
            ))
        }
    };
    Ok(SerialSettings {
        device,
        baud,
        parity,
        stop_bits,
    })
}

/// The slcan `S<n>` setting for a bit rate, if it is one of S0..S8.
pub fn slcan_bitrate(bits_per_second: u32) -> Option<stu_protocols::slcan::Bitrate> {
    (0..=8)
        .filter_map(stu_protocols::slcan::Bitrate::from_code)
        .find(|b| b.bits_per_second() == bits_per_second)
}

/// Parse an address that must be given as `HOST:PORT` with a numeric host.
fn address(key: &'static str, text: &str) -> Result<SocketAddr, ConfigError> {
    text.parse().map_err(|_| {
        key_error(
            key,
            format!("`{text}` is not an IP:PORT address (e.g. 127.0.0.1:10015)"),
        )
    })
}

impl ConfigFile {
    /// Check every value and resolve it into [`Settings`].
    pub fn validate(&self) -> Result<Settings, ConfigError> {
        let i = &self.input;
        let input = match i.kind.as_str() {
            "uart" => InputSource::Uart(serial(
                &INPUT_KEYS,
                &i.device,
                i.baud,
                &i.parity,
                i.stop_bits,
            )?),
            "slcan" => {
                if slcan_bitrate(i.can_bitrate).is_none() {
                    return Err(key_error(
                        "input.can_bitrate",
                        format!(
                            "{} bit/s is not one of the slcan rates S0..S8",
                            i.can_bitrate
                        ),
                    ));
                }
                InputSource::Slcan {
                    serial: serial(&INPUT_KEYS, &i.device, i.baud, &i.parity, i.stop_bits)?,
                    bitrate: i.can_bitrate,
                }
            }
            "can" => InputSource::Can {
                interface: i
                    .interface
                    .clone()
                    .filter(|s| !s.is_empty())
                    .ok_or_else(|| {
                        key_error(
                            "input.interface",
                            "a CAN interface name is required (e.g. can0)",
                        )
                    })?,
            },
            "replay" => InputSource::Replay {
                file: i
                    .file
                    .clone()
                    .ok_or_else(|| key_error("input.file", "a recorded stream file is required"))?,
                slcan: match i.replay_protocol.as_str() {
                    "uart" => false,
                    "slcan" => true,
                    other => {
                        return Err(key_error(
                            "input.replay_protocol",
                            format!("`{other}`: expected uart or slcan"),
                        ))
                    }
                },
                paced: match i.replay_pace.as_str() {
                    "recorded" => true,
                    "fast" => false,
                    other => {
                        return Err(key_error(
                            "input.replay_pace",
                            format!("`{other}`: expected recorded or fast"),
                        ))
                    }
                },
            },
            other => {
                return Err(key_error(
                    "input.kind",
                    format!("`{other}`: expected uart, slcan, can or replay"),
                ))
            }
        };
        let detector = Detector::new(self.detector.pixels, self.detector.fov_deg)
            .map_err(|e| key_error("detector", e.to_string()))?;
        let angles = self.mounting.euler123_deg;
        if angles.iter().any(|a| !a.is_finite()) {
            return Err(key_error("mounting.euler123_deg", "angles must be finite"));
        }
        let t_bar = euler123(&Vector3::new(angles[0], angles[1], angles[2]).map(f64::to_radians));
        let q_stu_body =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(t_bar));
        let m = &self.model;
        let sigma = match m.sigma.as_str() {
            "auto" => SigmaMode::Auto,
            "schedule" => SigmaMode::Schedule,
            text => SigmaMode::Fixed(positive(
                "model.sigma",
                text.parse().map_err(|_| {
                    key_error(
                        "model.sigma",
                        format!("`{text}`: expected a number of px, `auto` or `schedule`"),
                    )
                })?,
            )?),
        };
        positive("model.sigma_initial_px", m.sigma_initial_px)?;
        positive("model.schedule_n0", m.schedule_n0)?;
        positive("model.schedule_q", m.schedule_q)?;
        positive("model.prior_weight", m.prior_weight)?;
        if !(m.sigma_floor_steps.is_finite() && m.sigma_floor_steps >= 0.0) {
            return Err(key_error(
                "model.sigma_floor_steps",
                "must be a non-negative number",
            ));
        }
        if m.refresh_every_samples == 0 || m.cv_every_samples == 0 {
            return Err(key_error(
                "model.refresh_every_samples",
                "sample counts must be positive",
            ));
        }
        let mut model = OnlineGrnnConfig::new(detector);
        model.max_grid_step_px = m.grid_step_px;
        // A covariate takes part where it has at least two nodes and a positive scale.
        let axes = [m.b_v_axis, m.ccd_temp_axis, m.optics_temp_axis];
        let scales = [m.b_v_px_per_mag, m.ccd_px_per_c, m.optics_px_per_c];
        let names = [
            "model.b_v_px_per_mag",
            "model.ccd_px_per_c",
            "model.optics_px_per_c",
        ];
        for (scale, name) in scales.iter().zip(names) {
            if !(scale.is_finite() && *scale >= 0.0) {
                return Err(key_error(
                    name,
                    format!("{scale} must be a non-negative number"),
                ));
            }
        }
        let active = |k: usize| axes[k].nodes > 1 && scales[k] > 0.0;
        model.scale = crate::grnn::InputScale {
            b_v_px_per_mag: if active(0) { scales[0] } else { 0.0 },
            ccd_px_per_c: if active(1) { scales[1] } else { 0.0 },
            optics_px_per_c: if active(2) { scales[2] } else { 0.0 },
        };
        for (k, (slot, a)) in model.covariate_axes.iter_mut().zip(axes).enumerate() {
            *slot = if active(k) {
                crate::grnn::online::CovariateAxis {
                    min: a.min,
                    max: a.max,
                    nodes: a.nodes,
                }
            } else {
                crate::grnn::online::CovariateAxis::OFF
            };
        }
        model.validate().map_err(|e| {
            use crate::grnn::online::OnlineConfigError as E;
            let key = match &e {
                E::Axis("b_v") => "model.b_v_axis",
                E::Axis("ccd_temp") => "model.ccd_temp_axis",
                E::Axis(_) => "model.optics_temp_axis",
                E::TooLarge(_) => "model (covariate axes x grid)",
                _ => "model.grid_step_px",
            };
            key_error(key, e.to_string())
        })?;
        let l = &self.learning;
        let learning = LearningSource::parse(&l.mode).ok_or_else(|| {
            key_error(
                "learning.mode",
                format!("`{}`: expected external, self, bootstrap or off", l.mode),
            )
        })?;
        let gauge = match l.gauge.as_str() {
            "auto" => match learning {
                LearningSource::SelfSolution | LearningSource::Bootstrap => Gauge::RigidFree,
                LearningSource::External | LearningSource::Off => Gauge::Free,
            },
            other => Gauge::parse(other).ok_or_else(|| {
                key_error(
                    "learning.gauge",
                    format!("`{other}`: expected auto, free or rigid-free"),
                )
            })?,
        };
        positive("learning.n0_radius_px", l.n0_radius_px)?;
        let bootstrap = BootstrapSettings {
            n0_radius_px: l.n0_radius_px,
            prior: PriorSource::parse(&l.bootstrap_prior).ok_or_else(|| {
                key_error(
                    "learning.bootstrap_prior",
                    format!(
                        "`{}`: expected solution, tracker or propagated",
                        l.bootstrap_prior
                    ),
                )
            })?,
            positions: Positions::parse(&l.bootstrap_positions).ok_or_else(|| {
                key_error(
                    "learning.bootstrap_positions",
                    format!("`{}`: expected raw or corrected", l.bootstrap_positions),
                )
            })?,
        };
        let reference_listen = match learning {
            LearningSource::External => {
                Some(address("learning.reference_listen", &l.reference_listen)?)
            }
            _ => None,
        };
        positive("learning.centroid_sigma_px", l.centroid_sigma_px)?;
        positive("learning.gate_sigma", l.gate_sigma)?;
        positive("learning.max_learn_error_px", l.max_learn_error_px)?;
        if !l.epoch_jyear.is_finite() || !(1900.0..2200.0).contains(&l.epoch_jyear) {
            return Err(key_error(
                "learning.epoch_jyear",
                format!("{} is not a plausible Julian year", l.epoch_jyear),
            ));
        }
        let o = &self.output;
        let udp = o
            .udp
            .iter()
            .map(|a| address("output.udp", a))
            .collect::<Result<Vec<_>, _>>()?;
        let inline = match o.inline_kind.as_deref() {
            None => None,
            Some("can") => Some(InlineOutput::Can {
                interface: o
                    .inline_interface
                    .clone()
                    .filter(|i| !i.is_empty())
                    .ok_or_else(|| {
                        key_error(
                            "output.inline_interface",
                            "a CAN interface name is required (e.g. can1)",
                        )
                    })?,
            }),
            Some(kind @ ("uart" | "slcan")) => Some(InlineOutput::Serial {
                slcan: if kind == "slcan" {
                    Some(slcan_bitrate(o.inline_can_bitrate).ok_or_else(|| {
                        key_error(
                            "output.inline_can_bitrate",
                            format!(
                                "{} bit/s is not one of the slcan rates S0..S8",
                                o.inline_can_bitrate
                            ),
                        )
                    })?)
                } else {
                    None
                },
                serial: serial(
                    &INLINE_KEYS,
                    &o.inline_device,
                    o.inline_baud,
                    &o.inline_parity,
                    o.inline_stop_bits,
                )?,
            }),
            Some(other) => {
                return Err(key_error(
                    "output.inline_kind",
                    format!("`{other}`: expected uart, slcan or can"),
                ))
            }
        };
        let c = &self.checkpoint;
        if c.path.is_some() {
            positive("checkpoint.every_s", c.every_s)?;
        }
        if !(self.status.every_s.is_finite() && self.status.every_s >= 0.0) {
            return Err(key_error("status.every_s", "must be a non-negative number"));
        }
        let metrics_listen = self
            .status
            .metrics_listen
            .as_deref()
            .map(|a| address("status.metrics_listen", a))
            .transpose()?;
        Ok(Settings {
            input,
            reopen_max_backoff_ms: i.reopen_max_backoff_ms.max(10),
            detector,
            q_stu_body,
            model,
            model_file: m.clone(),
            sigma,
            learning,
            gauge,
            bootstrap,
            reference_listen,
            reference_wait_ms: l.reference_wait_ms,
            start_frozen: l.frozen,
            centroid_sigma_px: l.centroid_sigma_px,
            gate: Gate {
                sigma_multiple: l.gate_sigma,
                min_stars: 3,
            },
            max_learn_error_px: l.max_learn_error_px,
            epoch_jyear: l.epoch_jyear,
            udp,
            inline,
            log_dir: o.log_dir.clone(),
            // An empty path switches checkpoints off.
            checkpoint: c.path.clone().filter(|p| !p.as_os_str().is_empty()),
            checkpoint_every_s: c.every_s,
            status_every_s: self.status.every_s,
            metrics_listen,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn defaults_need_only_a_device_and_errors_name_the_key() {
        let f = ConfigFile::parse(Path::new("c.toml"), "[input]\ndevice = \"./stu0\"\n").unwrap();
        let s = f.validate().unwrap();
        assert!(
            matches!(s.input, InputSource::Uart(ref p) if p.device == "./stu0" && p.baud == 115_200)
        );
        assert_eq!(s.sigma, SigmaMode::Auto);
        for (text, key) in [
            ("[input]\nkind = \"uart\"\n", "input.device"),
            ("[input]\ndevice = \"x\"\nbaud = 0\n", "input.baud"),
            (
                "[input]\ndevice = \"x\"\nparity = \"mark\"\n",
                "input.parity",
            ),
            (
                "[input]\ndevice = \"x\"\n[model]\nsigma = \"wide\"\n",
                "model.sigma",
            ),
            (
                "[input]\ndevice = \"x\"\n[learning]\nmode = \"guess\"\n",
                "learning.mode",
            ),
            (
                "[input]\ndevice = \"x\"\n[output]\nudp = [\"localhost\"]\n",
                "output.udp",
            ),
            (
                "[input]\ndevice = \"x\"\n[model]\ngrid_step_px = 0.1\n",
                "model.grid_step_px",
            ),
            (
                "[input]\ndevice = \"x\"\n[output]\ninline_kind = \"can\"\n",
                "output.inline_interface",
            ),
            (
                "[input]\ndevice = \"x\"\n[output]\ninline_kind = \"uart\"\ninline_device = \"y\"\ninline_parity = \"mark\"\n",
                "output.inline_parity",
            ),
        ] {
            let err = ConfigFile::parse(Path::new("c.toml"), text)
                .unwrap()
                .validate()
                .unwrap_err()
                .to_string();
            assert!(err.starts_with(key), "{text}: {err}");
        }
        let err = ConfigFile::parse(Path::new("c.toml"), "[input]\nbaudrate = 9600\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("c.toml") && err.contains("baudrate"), "{err}");
    }

    #[test]
    fn case2_keys_resolve_the_gauge_per_mode_and_name_bad_values() {
        let parse = |text: &str| {
            ConfigFile::parse(Path::new("c.toml"), text)
                .unwrap()
                .validate()
        };
        let s = parse("[input]\ndevice = \"x\"\n[learning]\nmode = \"bootstrap\"\nn0_radius_px = 60\nbootstrap_prior = \"propagated\"\n").unwrap();
        assert_eq!(s.learning, LearningSource::Bootstrap);
        assert_eq!(s.gauge, Gauge::RigidFree);
        assert_eq!(s.bootstrap.n0_radius_px, 60.0);
        assert_eq!(s.bootstrap.prior, PriorSource::Propagated);
        assert_eq!(s.bootstrap.positions, Positions::Corrected);
        let s = parse("[input]\ndevice = \"x\"\n").unwrap();
        assert_eq!(
            s.gauge,
            Gauge::Free,
            "external keeps the alignment in the map"
        );
        let s = parse("[input]\ndevice = \"x\"\n[learning]\nmode = \"self\"\ngauge = \"free\"\n")
            .unwrap();
        assert_eq!(s.gauge, Gauge::Free);
        for (line, key) in [
            ("gauge = \"loose\"", "learning.gauge"),
            ("n0_radius_px = -1", "learning.n0_radius_px"),
            ("bootstrap_prior = \"star\"", "learning.bootstrap_prior"),
            (
                "bootstrap_positions = \"fixed\"",
                "learning.bootstrap_positions",
            ),
        ] {
            let text =
                format!("[input]\ndevice = \"x\"\n[learning]\nmode = \"bootstrap\"\n{line}\n");
            let err = parse(&text).unwrap_err().to_string();
            assert!(err.starts_with(key), "{line}: {err}");
        }
    }
}

#[cfg(test)]
mod example_tests {
    use super::*;

    #[test]
    fn shipped_example_configs_validate() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
        for name in ["uart-tracker.toml", "can-tracker.toml", "emulator.toml"] {
            let file = ConfigFile::read(&dir.join(name)).unwrap();
            let settings = file.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(!settings.udp.is_empty(), "{name}");
        }
    }
}
