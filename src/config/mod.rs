//! Configuration of `stu-hil run`: a TOML file (every key optional, defaults below), every key
//! also a command-line flag that overrides it, validated into [`Settings`] before anything runs.
//! Errors name the key (`input.baud: ...`).
//!
//! - this module: the whole file ([`ConfigFile`]), its parsing and its validation.
//! - one file per section: [`input`], [`detector`] (with `[mounting]`), [`model`], [`learning`],
//!   [`output`], [`checkpoint`], [`status`], [`telecommand`].
//! - [`settings`]: the validated [`settings::Settings`] the daemon runs from.
//! - [`error`]: [`error::ConfigError`] and the checks that name the key.

pub mod checkpoint;
pub mod detector;
pub mod error;
pub mod input;
pub mod learning;
pub mod model;
pub mod output;
pub mod settings;
pub mod status;
pub mod telecommand;

use crate::config::checkpoint::CheckpointFile;
use crate::config::detector::{DetectorFile, MountingFile};
use crate::config::error::{address, key_error, positive, ConfigError};
use crate::config::input::InputFile;
use crate::config::learning::LearningFile;
use crate::config::model::{check_sigma_px, ModelFile, SigmaValue};
use crate::config::output::OutputFile;
use crate::config::settings::{
    AttitudePackets, InlineOutput, InputSource, SerialSettings, Settings, SigmaMode,
};
use crate::config::status::StatusFile;
use crate::config::telecommand::TelecommandFile;
use crate::estimators::grnn::gauge::Gauge;
use crate::estimators::grnn::online::{EstimatorMode, LiveEstimator, OnlineGrnnConfig};
use crate::measurement::attitude::Gate;
use crate::measurement::detector::Detector;
use crate::measurement::geometry::euler123;
use crate::pipeline::bootstrap::{BootstrapSettings, Positions, PriorSource};
use crate::pipeline::loo_reference::{ReferenceWeights, SelfReferenceSettings};
use crate::pipeline::{LearningSource, NoiseModel};
use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use serde::Deserialize;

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
    pub telecommand: TelecommandFile,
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

/// The inline kind: as configured, or inferred when only the device or interface is given (the
/// input's own protocol on a serial device, `can` on an interface). A device with a SocketCAN
/// input cannot be inferred and is refused rather than ignored.
fn inline_kind<'a>(o: &'a OutputFile, input: &InputSource) -> Result<Option<&'a str>, ConfigError> {
    let device = o.inline_device.as_deref().is_some_and(|d| !d.is_empty());
    let interface = o.inline_interface.as_deref().is_some_and(|d| !d.is_empty());
    if let Some(kind) = o.inline_kind.as_deref() {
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
            InputSource::Uart(_) | InputSource::Replay { slcan: false, .. } => Ok(Some("uart")),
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
                max_gap_us: (positive("input.replay_max_gap_s", i.replay_max_gap_s)?.min(1e9) * 1e6)
                    as u64,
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
        let sigma_px = |key: &'static str, v: f64| check_sigma_px(v).map_err(|m| key_error(key, m));
        let sigma = match &m.sigma {
            SigmaValue::Text(t) if t == "auto" => SigmaMode::Auto,
            SigmaValue::Text(t) if t == "schedule" => SigmaMode::Schedule,
            SigmaValue::Px(v) => SigmaMode::Fixed(sigma_px("model.sigma", *v)?),
            SigmaValue::Text(text) => SigmaMode::Fixed(sigma_px(
                "model.sigma",
                text.trim().parse().map_err(|_| {
                    key_error(
                        "model.sigma",
                        format!("`{text}`: expected a number of px, `auto` or `schedule`"),
                    )
                })?,
            )?),
        };
        sigma_px("model.sigma_initial_px", m.sigma_initial_px)?;
        positive("model.schedule_n0", m.schedule_n0)?;
        positive("model.schedule_q", m.schedule_q)?;
        positive("model.prior_weight", m.prior_weight)?;
        positive("model.prior_max_offset_px", m.prior_max_offset_px)?;
        positive("model.job_budget_s", m.job_budget_s)?;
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
        let s_curve_harmonics = crate::estimators::phase::check_harmonics(m.s_curve_harmonics)
            .map_err(|e| key_error("model.s_curve_harmonics", e.to_string()))?;
        let estimator = match m.estimator.as_str() {
            "auto" => EstimatorMode::Auto,
            other => EstimatorMode::Fixed(LiveEstimator::parse(other).ok_or_else(|| {
                key_error(
                    "model.estimator",
                    format!("`{other}`: expected auto, grnn, local-linear or lattice-gp"),
                )
            })?),
        };
        if !(m.estimator_margin.is_finite() && (0.0..1.0).contains(&m.estimator_margin)) {
            return Err(key_error(
                "model.estimator_margin",
                format!(
                    "{} must be a fraction at least 0 and below 1",
                    m.estimator_margin
                ),
            ));
        }
        if !(m.estimator_switch_z.is_finite() && m.estimator_switch_z >= 0.0) {
            return Err(key_error(
                "model.estimator_switch_z",
                format!(
                    "{} must be a non-negative number of standard errors",
                    m.estimator_switch_z
                ),
            ));
        }
        let gp_keys = [
            m.gp_length_px.is_some(),
            m.gp_signal_var_px2.is_some(),
            m.gp_noise_var_px2.is_some(),
        ];
        if gp_keys.contains(&true) {
            match m.gp_hyper() {
                None => {
                    return Err(key_error(
                        "model.gp_length_px",
                        "gp_length_px, gp_signal_var_px2 and gp_noise_var_px2 go together",
                    ))
                }
                Some(h) if !h.is_valid() => {
                    return Err(key_error(
                        "model.gp_length_px",
                        "the lattice GP hyperparameters must be positive finite numbers",
                    ))
                }
                Some(_) => {}
            }
        }
        if !(m.shrink_n_eff.is_finite() && m.shrink_n_eff >= 0.0) {
            return Err(key_error(
                "model.shrink_n_eff",
                format!(
                    "{} must be a non-negative number of samples (0 = off)",
                    m.shrink_n_eff
                ),
            ));
        }
        let mut model = OnlineGrnnConfig::new(detector);
        model.max_grid_step_px = m.grid_step_px;
        // A covariate takes part where it has at least two nodes and a positive scale.
        let axes = [m.b_v_axis, m.ccd_temp_axis, m.optics_temp_axis];
        let names = [
            "model.b_v_px_per_mag",
            "model.ccd_px_per_c",
            "model.optics_px_per_c",
        ];
        // `auto` starts from the documented default.
        let written = [&m.b_v_px_per_mag, &m.ccd_px_per_c, &m.optics_px_per_c];
        let mut scales = crate::estimators::interface::InputScale::DEFAULT.as_array();
        for ((slot, value), name) in scales.iter_mut().zip(written).zip(names) {
            if let Some(v) = value.value().map_err(|msg| key_error(name, msg))? {
                *slot = v;
            }
        }
        let active = |k: usize| axes[k].nodes > 1 && scales[k] > 0.0;
        model.scale = crate::estimators::interface::InputScale {
            b_v_px_per_mag: if active(0) { scales[0] } else { 0.0 },
            ccd_px_per_c: if active(1) { scales[1] } else { 0.0 },
            optics_px_per_c: if active(2) { scales[2] } else { 0.0 },
        };
        for (k, (slot, a)) in model.covariate_axes.iter_mut().zip(axes).enumerate() {
            *slot = if active(k) {
                crate::estimators::grnn::online::CovariateAxis {
                    min: a.min,
                    max: a.max,
                    nodes: a.nodes,
                }
            } else {
                crate::estimators::grnn::online::CovariateAxis::OFF
            };
        }
        for name in &m.linear_covariates {
            let k = ["b_v", "ccd_temp", "optics_temp"]
                .iter()
                .position(|n| n == name)
                .ok_or_else(|| {
                    key_error(
                        "model.linear_covariates",
                        format!("`{name}`: expected b_v, ccd_temp or optics_temp"),
                    )
                })?;
            model.linear_covariates[k] = true;
        }
        model.validate().map_err(|e| {
            use crate::estimators::grnn::online::OnlineConfigError as E;
            let key = match &e {
                E::LinearAndBinned(_) => "model.linear_covariates",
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
        if !(l.self_exclusion_px.is_finite() && l.self_exclusion_px >= 0.0) {
            return Err(key_error(
                "learning.self_exclusion_px",
                format!("{}: expected a length >= 0 px", l.self_exclusion_px),
            ));
        }
        let self_reference = SelfReferenceSettings {
            exclusion_px: l.self_exclusion_px,
            weights: ReferenceWeights::parse(&l.self_reference_weights).ok_or_else(|| {
                key_error(
                    "learning.self_reference_weights",
                    format!(
                        "`{}`: expected map-count or noise",
                        l.self_reference_weights
                    ),
                )
            })?,
        };
        let reference_listen = match learning {
            LearningSource::External => {
                Some(address("learning.reference_listen", &l.reference_listen)?)
            }
            _ => None,
        };
        let reference_check = l.reference_check()?;
        positive("learning.centroid_sigma_px", l.centroid_sigma_px)?;
        positive("learning.gate_sigma", l.gate_sigma)?;
        if !(l.model_sigma_px.is_finite() && l.model_sigma_px >= 0.0) {
            return Err(key_error(
                "learning.model_sigma_px",
                "must be a non-negative number",
            ));
        }
        positive("learning.model_sigma_samples", l.model_sigma_samples)?;
        if !l.centroid_sigma_ref_mag.is_finite() {
            return Err(key_error(
                "learning.centroid_sigma_ref_mag",
                "must be finite",
            ));
        }
        if l.min_stars < 2 {
            return Err(key_error(
                "learning.min_stars",
                format!("{}: an attitude needs at least 2 stars", l.min_stars),
            ));
        }
        if !(l.residual_alpha > 0.0 && l.residual_alpha < 0.5) {
            return Err(key_error(
                "learning.residual_alpha",
                format!("{} must lie in (0, 0.5)", l.residual_alpha),
            ));
        }
        positive("learning.max_sigma_arcsec", l.max_sigma_arcsec)?;
        if !(0.0..=1.0).contains(&l.min_kept_fraction) {
            return Err(key_error(
                "learning.min_kept_fraction",
                format!("{} must lie in [0, 1]", l.min_kept_fraction),
            ));
        }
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
        let inline_kind = inline_kind(o, &input)?;
        let inline = match inline_kind {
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
        let attitude_packets = match o.attitude_packet.as_str() {
            "v2" => AttitudePackets {
                v1: false,
                v2: true,
            },
            "v1" => AttitudePackets {
                v1: true,
                v2: false,
            },
            "both" => AttitudePackets { v1: true, v2: true },
            other => {
                return Err(key_error(
                    "output.attitude_packet",
                    format!("`{other}`: expected v2, v1 or both"),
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
            s_curve_harmonics: m.s_curve.then_some(s_curve_harmonics),
            estimator,
            learning,
            gauge,
            bootstrap,
            self_reference,
            reference_listen,
            reference_wait_ms: l.reference_wait_ms,
            reference_check,
            start_frozen: l.frozen,
            noise: NoiseModel {
                nea_px: l.centroid_sigma_px,
                ref_mag: l.centroid_sigma_ref_mag,
                model_px: l.model_sigma_px,
                model_samples: l.model_sigma_samples,
                ..NoiseModel::default()
            },
            gate: Gate {
                sigma_multiple: l.gate_sigma,
                min_stars: l.min_stars,
                alpha: l.residual_alpha,
                max_sigma_rad: (l.max_sigma_arcsec / 3600.0).to_radians(),
                min_kept_fraction: l.min_kept_fraction,
            },
            max_learn_error_px: l.max_learn_error_px,
            epoch_jyear: l.epoch_jyear,
            udp,
            udp_broadcast: o.udp_broadcast,
            inline,
            log_dir: o.log_dir.clone(),
            attitude_packets,
            // An empty path switches checkpoints off.
            checkpoint: c.path.clone().filter(|p| !p.as_os_str().is_empty()),
            checkpoint_every_s: c.every_s,
            status_every_s: self.status.every_s,
            metrics_listen,
            telecommand: self.telecommand.validate()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::SocketAddr;
    use std::path::Path;

    #[test]
    fn telecommands_are_off_by_default_and_a_bare_port_is_loopback() {
        let base = "[input]\ndevice = \"x\"\n";
        let parse = |extra: &str| ConfigFile::parse(Path::new("c.toml"), &format!("{base}{extra}"));
        assert_eq!(parse("").unwrap().validate().unwrap().telecommand, None);
        for listen in ["10025", "\"10025\"", "\"127.0.0.1:10025\""] {
            let s = parse(&format!("[telecommand]\nlisten = {listen}\n"))
                .unwrap()
                .validate()
                .unwrap();
            let tc = s.telecommand.unwrap();
            assert_eq!(tc.listen, SocketAddr::from(([127, 0, 0, 1], 10025)));
            assert_eq!(tc.allow.len(), 2);
            assert!(tc.allow.iter().all(|a| a.is_loopback()));
        }
        for (extra, key) in [
            (
                "[telecommand]\nlisten = \"nowhere\"\n",
                "telecommand.listen",
            ),
            (
                "[telecommand]\nlisten = 1\nallow = [\"x\"]\n",
                "telecommand.allow",
            ),
            (
                "[telecommand]\nlisten = 1\nmax_per_s = 0\n",
                "telecommand.max_per_s",
            ),
        ] {
            let e = parse(extra).unwrap().validate().unwrap_err().to_string();
            assert!(e.contains(key), "{e}");
        }
    }

    #[test]
    fn reference_sources_default_to_loopback_and_can_name_one_port() {
        let base = "[input]\ndevice = \"x\"\n[learning]\n";
        let parse = |extra: &str| ConfigFile::parse(Path::new("c.toml"), &format!("{base}{extra}"));
        let s = parse("").unwrap().validate().unwrap().reference_check;
        assert!(s
            .allow
            .iter()
            .all(|a| a.ip.is_loopback() && a.port.is_none()));
        assert_eq!((s.max_rigid_arcsec, s.max_rigid_step_arcsec), (300.0, 0.5));
        let s = parse("reference_allow = [\"10.0.0.7:4000\", \"[::1]:5\"]\n")
            .unwrap()
            .validate()
            .unwrap()
            .reference_check;
        assert_eq!(s.allow[0].port, Some(4000));
        assert!(s.allow[1].ip.is_loopback() && s.allow[1].port == Some(5));
        for (extra, key) in [
            ("reference_allow = [\"x\"]", "learning.reference_allow"),
            (
                "reference_sigma_arcsec = -1",
                "learning.reference_sigma_arcsec",
            ),
            ("max_rigid_arcsec = 0", "learning.max_rigid_arcsec"),
            (
                "max_rigid_step_arcsec = nan",
                "learning.max_rigid_step_arcsec",
            ),
        ] {
            let e = parse(extra).unwrap().validate().unwrap_err().to_string();
            assert!(e.contains(key), "{e}");
        }
    }

    #[test]
    fn linear_covariates_are_named_and_not_also_binned() {
        let base = "[input]\ndevice = \"x\"\n[model]\n";
        let parse = |extra: &str| {
            ConfigFile::parse(Path::new("c.toml"), &format!("{base}{extra}"))
                .unwrap()
                .validate()
        };
        let s = parse("linear_covariates = [\"ccd_temp\", \"b_v\"]\n").unwrap();
        assert_eq!(s.model.linear_covariates, [true, true, false]);
        assert_eq!(parse("").unwrap().model.linear_covariates, [false; 3]);
        for extra in [
            "linear_covariates = [\"ccd\"]\n",
            "linear_covariates = [\"ccd_temp\"]\nccd_temp_axis = { min = -10.0, max = 0.0, nodes = 6 }\n",
        ] {
            let e = parse(extra).unwrap_err().to_string();
            assert!(e.contains("model.linear_covariates"), "{e}");
        }
    }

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
        assert_eq!(s.self_reference, SelfReferenceSettings::default());
        let s = parse("[input]\ndevice = \"x\"\n[learning]\nmode = \"self\"\nself_exclusion_px = 0\nself_reference_weights = \"noise\"\n").unwrap();
        assert_eq!(s.self_reference.exclusion_px, 0.0);
        assert_eq!(s.self_reference.weights, ReferenceWeights::Noise);
        for (line, key) in [
            ("self_exclusion_px = -5", "learning.self_exclusion_px"),
            (
                "self_reference_weights = \"count\"",
                "learning.self_reference_weights",
            ),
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
mod silent_failure_tests {
    //! Values that used to be ignored or misread and are now taken or refused by name.
    use super::*;
    use std::path::Path;

    fn settings(text: &str) -> Result<Settings, String> {
        ConfigFile::parse(Path::new("c.toml"), text)
            .map_err(|e| e.to_string())?
            .validate()
            .map_err(|e| e.to_string())
    }

    #[test]
    fn sigma_is_a_number_or_auto_or_schedule_in_toml() {
        let base = "[input]\ndevice = \"x\"\n[model]\n";
        for (value, expected) in [
            ("20.0", SigmaMode::Fixed(20.0)),
            ("20", SigmaMode::Fixed(20.0)),
            ("\"12.5\"", SigmaMode::Fixed(12.5)),
            ("\"auto\"", SigmaMode::Auto),
            ("\"schedule\"", SigmaMode::Schedule),
        ] {
            let s = settings(&format!("{base}sigma = {value}\n")).unwrap();
            assert_eq!(s.sigma, expected, "sigma = {value}");
        }
    }

    #[test]
    fn lattice_gp_hyperparameters_come_all_three_and_positive() {
        let base = "[input]\ndevice = \"x\"\n[model]\n";
        assert_eq!(settings(base).unwrap().model_file.gp_hyper(), None);
        let keys = "gp_length_px = 131.5\ngp_signal_var_px2 = [2e-3, 2.5e-3]\ngp_noise_var_px2 = [4e-3, 4.5e-3]\n";
        let h = settings(&format!("{base}{keys}"))
            .unwrap()
            .model_file
            .gp_hyper()
            .unwrap();
        assert_eq!(
            (h.length_px, h.signal_var_px2, h.noise_var_px2),
            (131.5, [2e-3, 2.5e-3], [4e-3, 4.5e-3])
        );
        for bad in [
            "gp_length_px = 131.5\n",
            "gp_length_px = 131.5\ngp_signal_var_px2 = [2e-3, 2e-3]\n",
            "gp_length_px = 0\ngp_signal_var_px2 = [2e-3, 2e-3]\ngp_noise_var_px2 = [4e-3, 4e-3]\n",
            "gp_length_px = 100\ngp_signal_var_px2 = [2e-3, -1]\ngp_noise_var_px2 = [4e-3, 4e-3]\n",
            "gp_length_px = 100\ngp_signal_var_px2 = [2e-3, 2e-3]\ngp_noise_var_px2 = [4e-3, nan]\n",
        ] {
            let e = settings(&format!("{base}{bad}")).unwrap_err();
            assert!(e.contains("model.gp_length_px"), "{bad}: {e}");
        }
    }

    #[test]
    fn estimator_keys_resolve_and_bad_values_name_the_key() {
        let base = "[input]\ndevice = \"x\"\n[model]\n";
        let s = settings(base).unwrap();
        assert_eq!(s.estimator, EstimatorMode::Auto);
        let grnn = settings(&format!("{base}estimator = \"grnn\"\n")).unwrap();
        assert_eq!(grnn.estimator, EstimatorMode::Fixed(LiveEstimator::Grnn));
        assert_eq!(
            s.model_file.shrink_n_eff,
            crate::estimators::grnn::online::DEFAULT_SHRINK_N_EFF
        );
        assert!(!s.model_file.shrink_grnn);
        assert!(s.model_file.shrink_auto);
        assert!(
            !settings(&format!("{base}shrink_auto = false\n"))
                .unwrap()
                .model_file
                .shrink_auto
        );
        assert!(
            settings(&format!("{base}shrink_grnn = true\n"))
                .unwrap()
                .model_file
                .shrink_grnn
        );
        for (value, want) in [
            ("grnn", LiveEstimator::Grnn),
            ("local-linear", LiveEstimator::LocalLinear),
            ("lattice-gp", LiveEstimator::LatticeGp),
        ] {
            let s = settings(&format!("{base}estimator = \"{value}\"\n")).unwrap();
            assert_eq!(s.estimator, EstimatorMode::Fixed(want));
        }
        for (line, key) in [
            ("estimator = \"kriging\"", "model.estimator:"),
            ("estimator_margin = 1.0", "model.estimator_margin:"),
            ("estimator_margin = -0.1", "model.estimator_margin:"),
            ("estimator_margin = nan", "model.estimator_margin:"),
            ("estimator_switch_z = -1", "model.estimator_switch_z:"),
            ("estimator_switch_z = inf", "model.estimator_switch_z:"),
            ("shrink_n_eff = -1", "model.shrink_n_eff:"),
            ("shrink_n_eff = inf", "model.shrink_n_eff:"),
        ] {
            let err = settings(&format!("{base}{line}\n")).unwrap_err();
            assert!(err.starts_with(key), "{line}: {err}");
        }
        assert!(settings(&format!("{base}shrink_n_eff = 0\nestimator_margin = 0\n")).is_ok());
        let s = settings(&format!(
            "{base}estimator_switch_z = 0\nestimator_margin = 0.02\n"
        ))
        .unwrap();
        assert_eq!(
            (
                s.model_file.estimator_switch_z,
                s.model_file.estimator_margin
            ),
            (0.0, 0.02)
        );
    }

    #[test]
    fn absurd_sigmas_are_refused_naming_the_key_and_the_range() {
        let base = "[input]\ndevice = \"x\"\n[model]\n";
        for value in [
            "1e300",
            "1e-300",
            "nan",
            "-3.0",
            "0.0",
            "inf",
            "\"1e300\"",
            "\"NaN\"",
        ] {
            let err = settings(&format!("{base}sigma = {value}\n")).unwrap_err();
            assert!(
                err.starts_with("model.sigma:") && err.contains("0.1 ..= 10000 px"),
                "sigma = {value}: {err}"
            );
        }
        let err = settings(&format!("{base}sigma_initial_px = 1e300\n")).unwrap_err();
        assert!(err.starts_with("model.sigma_initial_px:"), "{err}");
        // The ends of the range are allowed.
        assert!(settings(&format!("{base}sigma = 0.1\n")).is_ok());
        assert!(settings(&format!("{base}sigma = 10000\n")).is_ok());
    }

    #[test]
    fn the_s_curve_term_is_off_by_default_and_its_harmonics_are_checked() {
        let base = "[input]\ndevice = \"x\"\n[model]\n";
        assert_eq!(settings(base).unwrap().s_curve_harmonics, None);
        let on = settings(&format!("{base}s_curve = true\n")).unwrap();
        assert_eq!(
            on.s_curve_harmonics,
            Some(crate::estimators::phase::DEFAULT_HARMONICS)
        );
        let five = settings(&format!("{base}s_curve = true\ns_curve_harmonics = 5\n")).unwrap();
        assert_eq!(five.s_curve_harmonics, Some(5));
        for bad in ["0", "9"] {
            let err = settings(&format!("{base}s_curve_harmonics = {bad}\n")).unwrap_err();
            assert!(err.starts_with("model.s_curve_harmonics:"), "{err}");
        }
    }

    #[test]
    fn inline_device_without_kind_takes_the_input_kind_or_is_refused() {
        let uart = settings("[input]\ndevice = \"a\"\n[output]\ninline_device = \"b\"\n").unwrap();
        assert!(
            matches!(&uart.inline, Some(InlineOutput::Serial { slcan: None, serial }) if serial.device == "b"),
            "{:?}",
            uart.inline
        );
        let slcan = settings(
            "[input]\nkind = \"slcan\"\ndevice = \"a\"\n[output]\ninline_device = \"b\"\n",
        )
        .unwrap();
        assert!(matches!(
            slcan.inline,
            Some(InlineOutput::Serial { slcan: Some(_), .. })
        ));
        let replay = settings(
            "[input]\nkind = \"replay\"\nfile = \"r.bin\"\nreplay_protocol = \"slcan\"\n[output]\ninline_device = \"b\"\n",
        )
        .unwrap();
        assert!(matches!(
            replay.inline,
            Some(InlineOutput::Serial { slcan: Some(_), .. })
        ));
        let can_iface =
            settings("[input]\ndevice = \"a\"\n[output]\ninline_interface = \"can1\"\n").unwrap();
        assert_eq!(
            can_iface.inline,
            Some(InlineOutput::Can {
                interface: "can1".into()
            })
        );
        let err = settings(
            "[input]\nkind = \"can\"\ninterface = \"can0\"\n[output]\ninline_device = \"b\"\n",
        )
        .unwrap_err();
        assert!(err.starts_with("output.inline_kind:"), "{err}");
        // Nothing configured: no inline output.
        assert!(settings("[input]\ndevice = \"a\"\n")
            .unwrap()
            .inline
            .is_none());
    }

    #[test]
    fn replay_gap_and_udp_broadcast_keys() {
        let s = settings("[input]\nkind = \"replay\"\nfile = \"r\"\nreplay_pace = \"recorded\"\nreplay_max_gap_s = 2.5\n[output]\nudp_broadcast = true\n").unwrap();
        assert!(matches!(
            s.input,
            InputSource::Replay {
                paced: true,
                max_gap_us: 2_500_000,
                ..
            }
        ));
        assert!(s.udp_broadcast);
        let err = settings("[input]\nkind = \"replay\"\nfile = \"r\"\nreplay_max_gap_s = -1\n")
            .unwrap_err();
        assert!(err.starts_with("input.replay_max_gap_s:"), "{err}");
        // The default is 10 s; broadcast is off.
        let d = settings("[input]\nkind = \"replay\"\nfile = \"r\"\n").unwrap();
        assert!(matches!(
            d.input,
            InputSource::Replay {
                max_gap_us: 10_000_000,
                ..
            }
        ));
        assert!(!d.udp_broadcast);
    }
}

#[cfg(test)]
mod example_tests {
    use super::*;
    use crate::config::model::SIGMA_RANGE_PX;

    #[test]
    fn shipped_example_configs_validate() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
        for name in ["uart-tracker.toml", "can-tracker.toml", "emulator.toml"] {
            let file = ConfigFile::read(&dir.join(name)).unwrap();
            let settings = file.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(!settings.udp.is_empty(), "{name}");
        }
    }

    #[test]
    fn the_ground_segment_bounds_set_sigma_by_the_range_of_model_sigma() {
        // `protocols/packets.json` (from which the Yamcs XTCE is generated): SET_SIGMA's
        // sigma_px goes up to the end of `SIGMA_RANGE_PX`; 0 is AUTO's value, so the daemon
        // checks the lower bound of a FIXED sigma itself.
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/protocols/packets.json");
        let def: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let set_sigma = def["telecommands"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["name"] == "SET_SIGMA")
            .unwrap();
        let sigma = set_sigma["arguments"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["name"] == "sigma_px")
            .unwrap();
        assert_eq!(sigma["maximum"].as_f64(), Some(*SIGMA_RANGE_PX.end()));
        assert_eq!(sigma["minimum"].as_f64(), Some(0.0));
        assert!(check_sigma_px(*SIGMA_RANGE_PX.start()).is_ok());
    }
}
