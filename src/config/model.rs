//! `[model]`: the bounded GRNN and what it serves.

use crate::config::error::{key_error, positive, ConfigError};
use crate::estimators::covariate_scales::{AutoScales, ScaleValue};
use crate::estimators::grnn::online::{
    CovariateAxis, EstimatorMode, LiveEstimator, OnlineConfigError, OnlineGrnnConfig,
};
use crate::estimators::interface::InputScale;
use crate::measurement::detector::Detector;
use serde::Deserialize;
use std::path::PathBuf;

/// How sigma evolves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SigmaMode {
    Fixed(f64),
    Schedule,
    Auto,
}

/// The kernel widths (px) any sigma setting may take: below 0.1 px the kernel resolves nothing a
/// centroid can, above 10 000 px (20 detector widths at 512 px) it is one global mean, and far
/// outside both the kernel arithmetic under- or overflows.
pub const SIGMA_RANGE_PX: std::ops::RangeInclusive<f64> = 0.1..=10_000.0;

/// The default `model.job_budget_s`: well above a normal job (a lattice GP hyperparameter fit
/// takes one to three seconds unloaded, more on a loaded machine), well below a systemd stop
/// timeout.
pub const DEFAULT_JOB_BUDGET_S: f64 = 60.0;

/// `[model]`: the bounded GRNN.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ModelFile {
    /// A number of pixels, `schedule` (eq 19) or `auto` (leave-one-out on a reservoir of recent
    /// samples, scaled to the samples learned). TOML takes `sigma = 20.0` or `sigma = "20"`.
    pub sigma: SigmaValue,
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
    /// Longest a background job (lattice refresh, sigma and estimator search, covariate-scale
    /// search) or a refresh on the event loop may run, s: past it the job is cancelled and
    /// counted, and what was served before keeps serving.
    pub job_budget_s: f64,
    /// A distortion grid CSV to start from (a ground calibration or `stu-hil calibrate` output).
    pub prior_grid: Option<PathBuf>,
    /// Weight of the prior map in equivalent samples per grid node.
    pub prior_weight: f64,
    /// A prior map with an offset beyond this (either axis, px) is refused at start.
    pub prior_max_offset_px: f64,
    /// Covariate nodes of the bounded model (eq 22): star colour B-V (mag).
    pub b_v_axis: AxisFile,
    /// CCD temperature nodes (deg C).
    pub ccd_temp_axis: AxisFile,
    /// Optics temperature nodes (deg C).
    pub optics_temp_axis: AxisFile,
    /// Covariate scales (eq 16): px per magnitude of B-V and px per deg C, or `"auto"`
    /// (chosen by leave-one-out on the reservoir, starting from the default;
    /// [`crate::estimators::covariate_scales`]).
    pub b_v_px_per_mag: ScaleValue,
    pub ccd_px_per_c: ScaleValue,
    pub optics_px_per_c: ScaleValue,
    /// Covariates that enter as a term linear in the covariate, with a sensitivity affine
    /// across the detector (`"b_v"`, `"ccd_temp"`, `"optics_temp"`;
    /// [`crate::estimators::grnn::online::linear_covariates`]), instead of an axis of nodes.
    pub linear_covariates: Vec<String>,
    /// Learn and correct the pixel-phase (S-curve) error after the smooth map
    /// ([`crate::estimators::phase`]).
    pub s_curve: bool,
    /// Harmonics per axis of the S-curve series (1 ..= 8).
    pub s_curve_harmonics: usize,
    /// Which estimate the live model serves: `auto` (the default: the GRNN until the reservoir
    /// ranks the candidates by their cross-validated errors, then a better one where the
    /// evidence reaches `estimator_switch_z` and `estimator_margin`), or a fixed `grnn`,
    /// `local-linear` or `lattice-gp` (the GP posterior mean on the model lattice).
    pub estimator: String,
    /// `auto` switches estimator only when another's paired gain in cross-validated squared
    /// error over the current one is at least this many standard errors (hysteresis:
    /// the daemon's `ranking` module).
    pub estimator_switch_z: f64,
    /// ... and its cross-validated RMS is also lower by this fraction (0: the `z` rule alone).
    pub estimator_margin: f64,
    /// A fixed shrinkage scale: the live local-linear correction is shrunk toward the prior map
    /// (or zero) where the effective sample count falls below about this many samples; 0
    /// switches it off ([`crate::estimators::grnn::online::OnlineGrnn::set_shrink_n_eff`]). Not
    /// used while `shrink_auto` acts (a prior map configured).
    pub shrink_n_eff: f64,
    /// Apply the fixed scale `shrink_n_eff` to the GRNN's correction too (off: toward zero it
    /// is not a robust gain, docs/estimators.md "Shrinkage").
    pub shrink_grnn: bool,
    /// The empirical-Bayes shrinkage toward the prior map `model.prior_grid`
    /// ([`crate::estimators::grnn::online::OnlineGrnn::set_shrink_auto`]; on by default, acting
    /// only when a prior map is configured, and then in place of `shrink_n_eff`; docs/estimators.md).
    pub shrink_auto: bool,
    /// The lattice GP's hyperparameters, known from a ground run (the daemon's log line
    /// `lattice GP: hyperparameters fitted ...`): the RBF length scale (px), and per axis the
    /// signal and noise variances (px^2). All three or none; unset, the model fits its own
    /// ([`crate::estimators::grnn::online::OnlineGrnn::set_gp_hyper`]).
    pub gp_length_px: Option<f64>,
    pub gp_signal_var_px2: Option<[f64; 2]>,
    pub gp_noise_var_px2: Option<[f64; 2]>,
}

impl ModelFile {
    /// Which of `model.b_v_px_per_mag`, `model.ccd_px_per_c`, `model.optics_px_per_c` are `auto`.
    pub fn auto_scales(&self) -> AutoScales {
        [
            &self.b_v_px_per_mag,
            &self.ccd_px_per_c,
            &self.optics_px_per_c,
        ]
        .map(ScaleValue::is_auto)
    }

    /// The lattice GP hyperparameters `gp_length_px`, `gp_signal_var_px2` and
    /// `gp_noise_var_px2` give (`None` unless all three are set; validation refuses one or two).
    pub fn gp_hyper(&self) -> Option<crate::estimators::lattice_gp::LatticeGpHyper> {
        match (
            self.gp_length_px,
            self.gp_signal_var_px2,
            self.gp_noise_var_px2,
        ) {
            (Some(length_px), Some(signal_var_px2), Some(noise_var_px2)) => {
                Some(crate::estimators::lattice_gp::LatticeGpHyper {
                    length_px,
                    signal_var_px2,
                    noise_var_px2,
                })
            }
            _ => None,
        }
    }
}

/// The validated `[model]` section, apart from what passes through unchanged.
pub(crate) struct ModelSettings {
    pub model: OnlineGrnnConfig,
    pub sigma: SigmaMode,
    pub s_curve_harmonics: Option<usize>,
    pub estimator: EstimatorMode,
}

/// Check a sigma against [`SIGMA_RANGE_PX`], naming `key` in the error.
fn sigma_px(key: &'static str, v: f64) -> Result<f64, ConfigError> {
    check_sigma_px(v).map_err(|m| key_error(key, m))
}

impl ModelFile {
    /// Check `[model]` and resolve it into the live model's layout on `detector`.
    pub(crate) fn validate(&self, detector: Detector) -> Result<ModelSettings, ConfigError> {
        let sigma = self.sigma_mode()?;
        self.check_sigma_and_schedule()?;
        let s_curve_harmonics = crate::estimators::phase::check_harmonics(self.s_curve_harmonics)
            .map_err(|e| key_error("model.s_curve_harmonics", e.to_string()))?;
        let estimator = self.estimator_mode()?;
        self.check_gp_and_shrinkage()?;
        Ok(ModelSettings {
            model: self.online_config(detector)?,
            sigma,
            s_curve_harmonics: self.s_curve.then_some(s_curve_harmonics),
            estimator,
        })
    }

    /// `model.sigma`: `auto`, `schedule` or a fixed width.
    fn sigma_mode(&self) -> Result<SigmaMode, ConfigError> {
        Ok(match &self.sigma {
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
        })
    }

    /// The initial sigma, the schedule, the prior map's weight and bound, the job budget, the
    /// sigma floor and the sample counts between refreshes and searches.
    fn check_sigma_and_schedule(&self) -> Result<(), ConfigError> {
        sigma_px("model.sigma_initial_px", self.sigma_initial_px)?;
        positive("model.schedule_n0", self.schedule_n0)?;
        positive("model.schedule_q", self.schedule_q)?;
        positive("model.prior_weight", self.prior_weight)?;
        positive("model.prior_max_offset_px", self.prior_max_offset_px)?;
        positive("model.job_budget_s", self.job_budget_s)?;
        if !(self.sigma_floor_steps.is_finite() && self.sigma_floor_steps >= 0.0) {
            return Err(key_error(
                "model.sigma_floor_steps",
                "must be a non-negative number",
            ));
        }
        if self.refresh_every_samples == 0 || self.cv_every_samples == 0 {
            return Err(key_error(
                "model.refresh_every_samples",
                "sample counts must be positive",
            ));
        }
        Ok(())
    }

    /// `model.estimator`, and the margin and evidence `auto` switches on.
    fn estimator_mode(&self) -> Result<EstimatorMode, ConfigError> {
        let estimator = match self.estimator.as_str() {
            "auto" => EstimatorMode::Auto,
            other => EstimatorMode::Fixed(LiveEstimator::parse(other).ok_or_else(|| {
                key_error(
                    "model.estimator",
                    format!("`{other}`: expected auto, grnn, local-linear or lattice-gp"),
                )
            })?),
        };
        if !(self.estimator_margin.is_finite() && (0.0..1.0).contains(&self.estimator_margin)) {
            return Err(key_error(
                "model.estimator_margin",
                format!(
                    "{} must be a fraction at least 0 and below 1",
                    self.estimator_margin
                ),
            ));
        }
        if !(self.estimator_switch_z.is_finite() && self.estimator_switch_z >= 0.0) {
            return Err(key_error(
                "model.estimator_switch_z",
                format!(
                    "{} must be a non-negative number of standard errors",
                    self.estimator_switch_z
                ),
            ));
        }
        Ok(estimator)
    }

    /// The lattice GP hyperparameters (all three or none) and the fixed shrinkage scale.
    fn check_gp_and_shrinkage(&self) -> Result<(), ConfigError> {
        let gp_keys = [
            self.gp_length_px.is_some(),
            self.gp_signal_var_px2.is_some(),
            self.gp_noise_var_px2.is_some(),
        ];
        if gp_keys.contains(&true) {
            match self.gp_hyper() {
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
        if !(self.shrink_n_eff.is_finite() && self.shrink_n_eff >= 0.0) {
            return Err(key_error(
                "model.shrink_n_eff",
                format!(
                    "{} must be a non-negative number of samples (0 = off)",
                    self.shrink_n_eff
                ),
            ));
        }
        Ok(())
    }

    /// The live model's layout: grid step, covariate scales and axes, linear covariates.
    fn online_config(&self, detector: Detector) -> Result<OnlineGrnnConfig, ConfigError> {
        let mut model = OnlineGrnnConfig::new(detector);
        model.max_grid_step_px = self.grid_step_px;
        // A covariate takes part where it has at least two nodes and a positive scale.
        let axes = [self.b_v_axis, self.ccd_temp_axis, self.optics_temp_axis];
        let scales = self.covariate_scales()?;
        let active = |k: usize| axes[k].nodes > 1 && scales[k] > 0.0;
        model.scale = InputScale {
            b_v_px_per_mag: if active(0) { scales[0] } else { 0.0 },
            ccd_px_per_c: if active(1) { scales[1] } else { 0.0 },
            optics_px_per_c: if active(2) { scales[2] } else { 0.0 },
        };
        for (k, (slot, a)) in model.covariate_axes.iter_mut().zip(axes).enumerate() {
            *slot = if active(k) {
                CovariateAxis {
                    min: a.min,
                    max: a.max,
                    nodes: a.nodes,
                }
            } else {
                CovariateAxis::OFF
            };
        }
        for name in &self.linear_covariates {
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
            let key = match &e {
                OnlineConfigError::LinearAndBinned(_) => "model.linear_covariates",
                OnlineConfigError::Axis("b_v") => "model.b_v_axis",
                OnlineConfigError::Axis("ccd_temp") => "model.ccd_temp_axis",
                OnlineConfigError::Axis(_) => "model.optics_temp_axis",
                OnlineConfigError::TooLarge(_) => "model (covariate axes x grid)",
                _ => "model.grid_step_px",
            };
            key_error(key, e.to_string())
        })?;
        Ok(model)
    }

    /// The covariate scales as written (B-V, CCD, optics); `auto` starts from the documented
    /// default.
    fn covariate_scales(&self) -> Result<[f64; 3], ConfigError> {
        let names = [
            "model.b_v_px_per_mag",
            "model.ccd_px_per_c",
            "model.optics_px_per_c",
        ];
        let written = [
            &self.b_v_px_per_mag,
            &self.ccd_px_per_c,
            &self.optics_px_per_c,
        ];
        let mut scales = InputScale::DEFAULT.as_array();
        for ((slot, value), name) in scales.iter_mut().zip(written).zip(names) {
            if let Some(v) = value.value().map_err(|msg| key_error(name, msg))? {
                *slot = v;
            }
        }
        Ok(scales)
    }
}

/// `model.sigma` as written: a number, or text (`auto`, `schedule`, or a number in quotes, as
/// `--sigma` passes it).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum SigmaValue {
    Px(f64),
    Text(String),
}

/// Check a sigma against [`SIGMA_RANGE_PX`]; callers put the key or flag in front of the message.
pub fn check_sigma_px(sigma_px: f64) -> Result<f64, String> {
    if SIGMA_RANGE_PX.contains(&sigma_px) {
        Ok(sigma_px)
    } else {
        Err(format!(
            "{sigma_px} px is outside the allowed range {} ..= {} px",
            SIGMA_RANGE_PX.start(),
            SIGMA_RANGE_PX.end()
        ))
    }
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
            sigma: SigmaValue::Text("auto".into()),
            sigma_initial_px: 40.0,
            schedule_n0: 1_000.0,
            schedule_q: 2.0,
            sigma_floor_steps: 1.5,
            grid_step_px: 8.0,
            refresh_every_samples: 300,
            cv_every_samples: 3_000,
            job_budget_s: DEFAULT_JOB_BUDGET_S,
            prior_grid: None,
            prior_weight: 1.0,
            prior_max_offset_px: 5.0,
            b_v_axis: AxisFile::default(),
            ccd_temp_axis: AxisFile::default(),
            optics_temp_axis: AxisFile::default(),
            b_v_px_per_mag: ScaleValue::Px(
                crate::estimators::interface::InputScale::DEFAULT.b_v_px_per_mag,
            ),
            ccd_px_per_c: ScaleValue::Px(
                crate::estimators::interface::InputScale::DEFAULT.ccd_px_per_c,
            ),
            optics_px_per_c: ScaleValue::Px(
                crate::estimators::interface::InputScale::DEFAULT.optics_px_per_c,
            ),
            linear_covariates: Vec::new(),
            s_curve: false,
            s_curve_harmonics: crate::estimators::phase::DEFAULT_HARMONICS,
            estimator: "auto".into(),
            estimator_switch_z: crate::estimators::grnn::online::DEFAULT_ESTIMATOR_SWITCH_Z,
            estimator_margin: crate::estimators::grnn::online::DEFAULT_ESTIMATOR_MARGIN,
            shrink_n_eff: crate::estimators::grnn::online::DEFAULT_SHRINK_N_EFF,
            shrink_grnn: false,
            shrink_auto: true,
            gp_length_px: None,
            gp_signal_var_px2: None,
            gp_noise_var_px2: None,
        }
    }
}
