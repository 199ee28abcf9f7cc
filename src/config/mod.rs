//! Configuration of `stu-hil run`: a TOML file (every key optional, defaults below), every key
//! also a command-line flag that overrides it, validated into [`Settings`] before anything runs.
//! Errors name the key (`input.baud: ...`).
//!
//! - this module: the whole file ([`ConfigFile`]), its parsing, and its validation, which checks
//!   the sections in the file's order; the serial port checks the input and the inline output
//!   share.
//! - one file per section, each with the checks of its own keys: [`input`], [`detector`] (with
//!   `[mounting]`), [`model`], [`learning`], [`output`], [`checkpoint`], [`status`],
//!   [`telecommand`].
//! - [`settings`]: the validated [`settings::Settings`] the daemon runs from.
//! - [`error`]: [`error::ConfigError`] and the checks that name the key.

pub mod checkpoint;
pub mod detector;
pub mod error;
pub mod input;
pub mod learning;
pub mod model;
pub mod output;
pub mod serial;
pub mod settings;
pub mod status;
pub mod telecommand;

use crate::config::checkpoint::CheckpointFile;
use crate::config::detector::{DetectorFile, MountingFile};
use crate::config::error::ConfigError;
use crate::config::input::InputFile;
use crate::config::learning::LearningFile;
use crate::config::model::ModelFile;
use crate::config::output::OutputFile;
use crate::config::settings::Settings;
use crate::config::status::StatusFile;
use crate::config::telecommand::TelecommandFile;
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

impl ConfigFile {
    /// Check every value and resolve it into [`Settings`]: each section in the file's order,
    /// so the first bad key named is the first in the file.
    pub fn validate(&self) -> Result<Settings, ConfigError> {
        let input = self.input.validate()?;
        let detector = self.detector.validate()?;
        let q_stu_body = self.mounting.validate()?;
        let model = self.model.validate(detector)?;
        let l = &self.learning;
        let learning = l.validate()?;
        let output = self.output.validate(&input)?;
        let checkpoint = self.checkpoint.validate()?;
        let metrics_listen = self.status.validate()?;
        Ok(Settings {
            input,
            reopen_max_backoff_ms: self.input.reopen_max_backoff_ms.max(10),
            detector,
            q_stu_body,
            model: model.model,
            model_file: self.model.clone(),
            sigma: model.sigma,
            s_curve_harmonics: model.s_curve_harmonics,
            estimator: model.estimator,
            learning: learning.learning,
            gauge: learning.gauge,
            bootstrap: learning.bootstrap,
            self_reference: learning.self_reference,
            reference_listen: learning.reference_listen,
            reference_wait_ms: l.reference_wait_ms,
            reference_check: learning.reference_check,
            start_frozen: l.frozen,
            noise: learning.noise,
            gate: learning.gate,
            max_learn_error_px: l.max_learn_error_px,
            epoch_jyear: l.epoch_jyear,
            udp: output.udp,
            udp_broadcast: self.output.udp_broadcast,
            inline: output.inline,
            log_dir: self.output.log_dir.clone(),
            attitude_packets: output.attitude_packets,
            checkpoint,
            checkpoint_every_s: self.checkpoint.every_s,
            status_every_s: self.status.every_s,
            metrics_listen,
            telecommand: self.telecommand.validate()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::model::SigmaMode;
    use crate::config::settings::InputSource;
    use crate::estimators::grnn::gauge::Gauge;
    use crate::pipeline::bootstrap::{Positions, PriorSource};
    use crate::pipeline::loo_reference::{ReferenceWeights, SelfReferenceSettings};
    use crate::pipeline::LearningSource;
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
    use crate::config::model::SigmaMode;
    use crate::config::settings::{InlineOutput, InputSource};
    use crate::estimators::grnn::online::{EstimatorMode, LiveEstimator};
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
    use crate::config::model::check_sigma_px;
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
