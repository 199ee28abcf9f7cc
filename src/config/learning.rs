//! `[learning]`: what the model learns from, and the checks on references.

use crate::config::error::{address, key_error, positive, ConfigError};
use crate::estimators::grnn::gauge::Gauge;
use crate::measurement::attitude::Gate;
use crate::pipeline::bootstrap::{BootstrapSettings, Positions, PriorSource};
use crate::pipeline::loo_reference::{ReferenceWeights, SelfReferenceSettings};
use crate::pipeline::{LearningSource, NoiseModel};
use serde::Deserialize;
use std::net::SocketAddr;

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
    /// `self`: stars nearer than this to a learned star are left out of its reference with it,
    /// px (0: plain leave-one-out).
    pub self_exclusion_px: f64,
    /// `self`: weights of a reference's stars, `map-count` (noise weight times the map's
    /// effective sample count at the star) or `noise`.
    pub self_reference_weights: String,
    /// Where reference-attitude packets arrive (UDP), for `external`.
    pub reference_listen: String,
    /// How long an exposure waits for its reference before it is counted unmatched, ms.
    pub reference_wait_ms: u64,
    /// Sources whose reference datagrams are heard, `"IP"` (any port) or `"IP:PORT"`; others
    /// are dropped and counted. Loopback is shared by every program on the machine.
    pub reference_allow: Vec<String>,
    /// One-axis 1-sigma error of a reference attitude, arcsec (its share of the consistency
    /// test against the exposure's own raw solution).
    pub reference_sigma_arcsec: f64,
    /// Bound on the rigid part (each of the two rotations across the boresight and the roll,
    /// arcsec) learning may absorb from the reference: the expected mounting misalignment.
    /// Beyond it learning from the reference pauses.
    pub max_rigid_arcsec: f64,
    /// Most the learned rigid part moves per reference, arcsec on each axis.
    pub max_rigid_step_arcsec: f64,
    /// Start with learning frozen.
    pub frozen: bool,
    /// One-axis centroid noise of a star of magnitude `centroid_sigma_ref_mag`, px; it grows
    /// as 10^(0.2 (m - ref)) with the reported magnitude m (icd-output.md section 3.1).
    pub centroid_sigma_px: f64,
    /// Magnitude at which the centroid noise is `centroid_sigma_px`.
    pub centroid_sigma_ref_mag: f64,
    /// The distortion model's own uncertainty before it has learned anything, px, added in
    /// quadrature to the noise; it falls as 1 / sqrt(1 + n / model_sigma_samples) with the
    /// samples n learned.
    pub model_sigma_px: f64,
    /// Samples over which the model term falls by sqrt(2).
    pub model_sigma_samples: f64,
    /// Outlier gate: a star whose residual exceeds this many of its own sigmas is removed
    /// (worst first); the inter-star angle check uses the same multiple.
    pub gate_sigma: f64,
    /// Fewest stars a valid attitude keeps (2 allows roll-ambiguous pairs, checked only by
    /// `max_sigma_arcsec`; 3 lets a mirrored 3-star field through).
    pub min_stars: usize,
    /// Significance of the residual chi-square test.
    pub residual_alpha: f64,
    /// Largest reported 1-sigma attitude error about any axis of a valid attitude, arcsec.
    pub max_sigma_arcsec: f64,
    /// Fewest kept stars of a valid attitude, as a fraction of the stars offered.
    pub min_kept_fraction: f64,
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
            n0_radius_px: crate::pipeline::bootstrap::DEFAULT_N0_RADIUS_PX,
            bootstrap_prior: "solution".into(),
            bootstrap_positions: "corrected".into(),
            self_exclusion_px: crate::pipeline::loo_reference::DEFAULT_SELF_EXCLUSION_PX,
            self_reference_weights: "map-count".into(),
            reference_listen: "127.0.0.1:10016".into(),
            reference_wait_ms: 500,
            reference_allow: vec!["127.0.0.1".into(), "::1".into()],
            reference_sigma_arcsec: 1.0,
            max_rigid_arcsec: 300.0,
            max_rigid_step_arcsec: 0.5,
            frozen: false,
            centroid_sigma_px: 0.05,
            centroid_sigma_ref_mag: 5.0,
            model_sigma_px: 0.05,
            model_sigma_samples: 500.0,
            gate_sigma: 5.0,
            min_stars: 4,
            residual_alpha: 1e-3,
            max_sigma_arcsec: 100.0,
            min_kept_fraction: 0.25,
            max_learn_error_px: 2.0,
            epoch_jyear: 2026.0,
        }
    }
}

/// A source allowed to send reference datagrams: an address, on any port or on one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AllowedSource {
    pub ip: std::net::IpAddr,
    pub port: Option<u16>,
}

impl AllowedSource {
    /// Whether a datagram from `from` is heard.
    pub fn admits(&self, from: SocketAddr) -> bool {
        self.ip == from.ip() && self.port.is_none_or(|p| p == from.port())
    }
}

/// The validated reference keys of `[learning]`: who may send and how far a reference is
/// believed (`crate::daemon` checks each one against the exposure's own stars).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceCheckSettings {
    pub allow: Vec<AllowedSource>,
    pub sigma_arcsec: f64,
    pub max_rigid_arcsec: f64,
    pub max_rigid_step_arcsec: f64,
}

/// The validated `[learning]` section, apart from what passes through unchanged.
pub(crate) struct LearningSettings {
    pub learning: LearningSource,
    pub gauge: Gauge,
    pub bootstrap: BootstrapSettings,
    pub self_reference: SelfReferenceSettings,
    pub reference_listen: Option<SocketAddr>,
    pub reference_check: ReferenceCheckSettings,
    pub noise: NoiseModel,
    pub gate: Gate,
}

impl LearningFile {
    /// Check `[learning]` and resolve what the model learns from and how it is gated.
    pub(crate) fn validate(&self) -> Result<LearningSettings, ConfigError> {
        let (learning, gauge) = self.source_and_gauge()?;
        let bootstrap = self.bootstrap()?;
        let self_reference = self.self_reference()?;
        let reference_listen = match learning {
            LearningSource::External => Some(address(
                "learning.reference_listen",
                &self.reference_listen,
            )?),
            _ => None,
        };
        let reference_check = self.reference_check()?;
        let noise = self.noise()?;
        let gate = self.gate()?;
        positive("learning.max_learn_error_px", self.max_learn_error_px)?;
        if !self.epoch_jyear.is_finite() || !(1900.0..2200.0).contains(&self.epoch_jyear) {
            return Err(key_error(
                "learning.epoch_jyear",
                format!("{} is not a plausible Julian year", self.epoch_jyear),
            ));
        }
        Ok(LearningSettings {
            learning,
            gauge,
            bootstrap,
            self_reference,
            reference_listen,
            reference_check,
            noise,
            gate,
        })
    }

    /// `learning.mode`, and the gauge (`auto`: rigid-free when learning from the tracker's own
    /// solutions).
    fn source_and_gauge(&self) -> Result<(LearningSource, Gauge), ConfigError> {
        let learning = LearningSource::parse(&self.mode).ok_or_else(|| {
            key_error(
                "learning.mode",
                format!("`{}`: expected external, self, bootstrap or off", self.mode),
            )
        })?;
        let gauge = match self.gauge.as_str() {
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
        Ok((learning, gauge))
    }

    /// The `bootstrap` keys: the radius of N0, the prior and the positions fitted.
    fn bootstrap(&self) -> Result<BootstrapSettings, ConfigError> {
        positive("learning.n0_radius_px", self.n0_radius_px)?;
        Ok(BootstrapSettings {
            n0_radius_px: self.n0_radius_px,
            prior: PriorSource::parse(&self.bootstrap_prior).ok_or_else(|| {
                key_error(
                    "learning.bootstrap_prior",
                    format!(
                        "`{}`: expected solution, tracker or propagated",
                        self.bootstrap_prior
                    ),
                )
            })?,
            positions: Positions::parse(&self.bootstrap_positions).ok_or_else(|| {
                key_error(
                    "learning.bootstrap_positions",
                    format!("`{}`: expected raw or corrected", self.bootstrap_positions),
                )
            })?,
        })
    }

    /// The `self` keys: the exclusion radius and the reference's weights.
    fn self_reference(&self) -> Result<SelfReferenceSettings, ConfigError> {
        if !(self.self_exclusion_px.is_finite() && self.self_exclusion_px >= 0.0) {
            return Err(key_error(
                "learning.self_exclusion_px",
                format!("{}: expected a length >= 0 px", self.self_exclusion_px),
            ));
        }
        Ok(SelfReferenceSettings {
            exclusion_px: self.self_exclusion_px,
            weights: ReferenceWeights::parse(&self.self_reference_weights).ok_or_else(|| {
                key_error(
                    "learning.self_reference_weights",
                    format!(
                        "`{}`: expected map-count or noise",
                        self.self_reference_weights
                    ),
                )
            })?,
        })
    }

    /// The centroid noise model (with the gate's sigma multiple checked in the keys' order).
    fn noise(&self) -> Result<NoiseModel, ConfigError> {
        positive("learning.centroid_sigma_px", self.centroid_sigma_px)?;
        positive("learning.gate_sigma", self.gate_sigma)?;
        if !(self.model_sigma_px.is_finite() && self.model_sigma_px >= 0.0) {
            return Err(key_error(
                "learning.model_sigma_px",
                "must be a non-negative number",
            ));
        }
        positive("learning.model_sigma_samples", self.model_sigma_samples)?;
        if !self.centroid_sigma_ref_mag.is_finite() {
            return Err(key_error(
                "learning.centroid_sigma_ref_mag",
                "must be finite",
            ));
        }
        Ok(NoiseModel {
            nea_px: self.centroid_sigma_px,
            ref_mag: self.centroid_sigma_ref_mag,
            model_px: self.model_sigma_px,
            model_samples: self.model_sigma_samples,
            ..NoiseModel::default()
        })
    }

    /// The attitude gate: stars, residual test, sigma bound and kept fraction.
    fn gate(&self) -> Result<Gate, ConfigError> {
        if self.min_stars < 2 {
            return Err(key_error(
                "learning.min_stars",
                format!("{}: an attitude needs at least 2 stars", self.min_stars),
            ));
        }
        if !(self.residual_alpha > 0.0 && self.residual_alpha < 0.5) {
            return Err(key_error(
                "learning.residual_alpha",
                format!("{} must lie in (0, 0.5)", self.residual_alpha),
            ));
        }
        positive("learning.max_sigma_arcsec", self.max_sigma_arcsec)?;
        if !(0.0..=1.0).contains(&self.min_kept_fraction) {
            return Err(key_error(
                "learning.min_kept_fraction",
                format!("{} must lie in [0, 1]", self.min_kept_fraction),
            ));
        }
        Ok(Gate {
            sigma_multiple: self.gate_sigma,
            min_stars: self.min_stars,
            alpha: self.residual_alpha,
            max_sigma_rad: (self.max_sigma_arcsec / 3600.0).to_radians(),
            min_kept_fraction: self.min_kept_fraction,
        })
    }

    /// The reference keys: who may send reference datagrams and how far one is believed.
    pub(crate) fn reference_check(&self) -> Result<ReferenceCheckSettings, ConfigError> {
        let allow = self
            .reference_allow
            .iter()
            .map(
                |a| match (a.parse::<SocketAddr>(), a.parse::<std::net::IpAddr>()) {
                    (Ok(s), _) => Ok(AllowedSource {
                        ip: s.ip(),
                        port: Some(s.port()),
                    }),
                    (_, Ok(ip)) => Ok(AllowedSource { ip, port: None }),
                    _ => Err(key_error(
                        "learning.reference_allow",
                        format!("`{a}` is not an IP address or IP:PORT"),
                    )),
                },
            )
            .collect::<Result<Vec<_>, _>>()?;
        if !(self.reference_sigma_arcsec.is_finite() && self.reference_sigma_arcsec >= 0.0) {
            return Err(key_error(
                "learning.reference_sigma_arcsec",
                format!("{}: expected an angle >= 0", self.reference_sigma_arcsec),
            ));
        }
        Ok(ReferenceCheckSettings {
            allow,
            sigma_arcsec: self.reference_sigma_arcsec,
            max_rigid_arcsec: positive("learning.max_rigid_arcsec", self.max_rigid_arcsec)?,
            max_rigid_step_arcsec: positive(
                "learning.max_rigid_step_arcsec",
                self.max_rigid_step_arcsec,
            )?,
        })
    }
}
