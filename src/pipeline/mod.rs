//! The per-exposure pipeline of docs/design.md "Data flow": catalog lookup, covariates, live
//! correction with the bounded GRNN (eq 27-28), Wahba attitude from the corrected stars with
//! outlier removal and the validity tests of `protocols/icd-output.md` section 3.1 (each star
//! weighted by its expected noise, [`NoiseModel`]), and learning from a reference attitude
//! (eq 8, 23-26); `self` learning uses valid solutions only.
//!
//! Pure and synchronous: the daemon's tasks feed it decoded exposures and reference attitudes
//! and forward what it returns; tests drive it in-process. Nothing here does I/O.
//!
//! - this module: [`Pipeline`] (correct, solve, learn) and its settings and counters.
//! - [`corrected_exposure`]: an exposure after correction and attitude determination.
//! - [`bootstrap`]: the paper's Case 2 learning reference (section 3.2, the N0 bootstrap).
//! - [`loo_reference`]: the `self` learning reference, each star predicted from the others.

pub mod bootstrap;
pub mod corrected_exposure;
pub mod loo_reference;

use crate::estimators::grnn::online::{LearnOutcome, OnlineGrnn};
use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::Sample;
use crate::estimators::phase::PhaseModel;
use crate::measurement::attitude::{
    solve_validated, AttitudeSolution, Gate, Observation, Reason, Verdict,
};
use crate::measurement::catalog::Catalog;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::geometry::{project, unproject};
use crate::pipeline::bootstrap::{Bootstrap, BootstrapCounters, BootstrapSettings};
use crate::pipeline::corrected_exposure::{CorrectedExposure, CorrectedStar};
use crate::pipeline::loo_reference::{
    leave_out_predictions, ReferenceWeights, SelfReferenceSettings, SolvedStar,
};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use std::sync::Arc;
use stu_protocols::Exposure;

/// Where the reference attitude for learning comes from (docs/design.md "Reference attitude").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LearningSource {
    /// No learning: correct with what the model holds.
    Off,
    /// An external attitude feed (reference-attitude packets): the paper's Case 1.
    External,
    /// The daemon's own multi-star solution: Case 1 with many stars per frame.
    SelfSolution,
    /// The paper's Case 2 (section 3.2): the N0 bootstrap of [`crate::pipeline::bootstrap`].
    Bootstrap,
}

impl LearningSource {
    /// The name used in the config file and the corrected log.
    pub fn name(self) -> &'static str {
        match self {
            Self::Off => "off",
            Self::External => "external",
            Self::SelfSolution => "self",
            Self::Bootstrap => "bootstrap",
        }
    }

    /// Parse `off`, `external`, `self` or `bootstrap`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "off" => Some(Self::Off),
            "external" => Some(Self::External),
            "self" => Some(Self::SelfSolution),
            "bootstrap" => Some(Self::Bootstrap),
            _ => None,
        }
    }
}

/// Fixed settings of the pipeline.
#[derive(Debug, Clone)]
pub struct PipelineSettings {
    pub detector: Detector,
    /// Nominal mounting `T_bar` as `q_stu_body` (eq 5).
    pub q_stu_body: UnitQuaternion<f64>,
    /// Julian year at tracker time tag 0, for proper motion.
    pub epoch_jyear: f64,
    /// Expected centroid noise: the residual test and the attitude weights.
    pub noise: NoiseModel,
    pub gate: Gate,
    /// Learning samples whose error exceeds this (px) are outliers (a wrong match), not learned.
    pub max_learn_error_px: f64,
    /// Refresh the model's lattice after this many new samples.
    pub refresh_every_samples: u64,
}

/// Expected one-axis centroid error of a star (`icd-output.md` section 3.1, "Validity"): the
/// tracker's noise-equivalent angle, which grows as `10^(0.2 (m - m_ref))` with the reported
/// magnitude `m` (photon noise), and in quadrature a term for what the distortion model does
/// not know yet, `model_px / sqrt(1 + n / model_samples)` after `n` samples learned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseModel {
    /// Noise at `ref_mag`, px.
    pub nea_px: f64,
    /// Magnitude at which the noise is `nea_px`.
    pub ref_mag: f64,
    /// The model's own uncertainty before it has learned anything, px.
    pub model_px: f64,
    /// Samples learned over which the model term falls by `sqrt(2)`.
    pub model_samples: f64,
    /// Ceiling of the magnitude term, px (faint or unreported magnitudes).
    pub max_nea_px: f64,
}

impl Default for NoiseModel {
    /// 0.05 px at magnitude 5; a model term of 0.05 px falling over 500 samples; at most 2 px.
    fn default() -> Self {
        Self {
            nea_px: 0.05,
            ref_mag: 5.0,
            model_px: 0.05,
            model_samples: 500.0,
            max_nea_px: 2.0,
        }
    }
}

impl NoiseModel {
    /// The model term after `samples_learned` samples, px.
    pub fn model_term_px(&self, samples_learned: u64) -> f64 {
        self.model_px / (1.0 + samples_learned as f64 / self.model_samples).sqrt()
    }

    /// Expected one-axis error of a star of reported magnitude `mag`, px, with model term
    /// `model_term_px`.
    pub fn sigma_px(&self, mag: f64, model_term_px: f64) -> f64 {
        let nea = if mag.is_finite() {
            (self.nea_px * 10f64.powf(0.2 * (mag - self.ref_mag))).min(self.max_nea_px)
        } else {
            self.max_nea_px
        };
        nea.hypot(model_term_px)
    }

    /// The part of the model's uncertainty common to every star of an exposure, as attitude
    /// covariance (rad², `focal_px` the focal length), after `samples_learned` samples: what
    /// the map does not know yet includes a rigid motion of the whole field (a mounting
    /// misalignment, the distortion's own rigid part), which moves every star alike and so does
    /// not average down over the stars. Its 1-sigma is `model_px` before anything is learned
    /// and falls as `1 / (1 + n / model_samples)`: the rigid part is one mean over every sample
    /// learned, so it is known sooner than the map at any one place.
    pub fn common_covariance(&self, samples_learned: u64, focal_px: f64) -> Matrix3<f64> {
        let sigma_px = self.model_px / (1.0 + samples_learned as f64 / self.model_samples);
        Matrix3::identity() * (sigma_px / focal_px).powi(2)
    }
}

/// Counters of everything the pipeline dropped, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PipelineCounters {
    pub exposures: u64,
    pub stars_in: u64,
    pub stars_unknown_id: u64,
    pub stars_non_finite: u64,
    pub stars_off_detector: u64,
    pub stars_gated_out: u64,
    pub attitude_failures: u64,
    /// Exposures whose solution failed a validity test, by reason code 1-5 (index = code).
    pub attitudes_invalid: [u64; 6],
    pub samples_learned: u64,
    pub samples_outlier: u64,
    pub samples_frozen_out: u64,
    /// Stars dropped because the model's correction of them was not finite.
    pub corrections_non_finite: u64,
    /// Solutions with a non-finite attitude, covariance or residual, sent as no solution
    /// (reason 4).
    pub attitudes_non_finite: u64,
}

/// The pipeline: catalogue, model and counters.
#[derive(Debug, Clone)]
pub struct Pipeline {
    catalog: Arc<Catalog>,
    settings: PipelineSettings,
    model: OnlineGrnn,
    source: LearningSource,
    counters: PipelineCounters,
    bootstrap: Bootstrap,
    /// The pixel-phase (S-curve) term after the smooth map (`model.s_curve`), if on.
    phase: Option<PhaseModel>,
    /// How `self` builds each star's reference ([`crate::pipeline::loo_reference`]).
    self_reference: SelfReferenceSettings,
    /// When true a due refresh is left to the caller (the daemon refreshes in a background
    /// thread, [`crate::daemon`]); when false `learn` refreshes the model itself.
    defer_refresh: bool,
}

impl Pipeline {
    /// A pipeline around a model (fresh, resumed from a checkpoint, or seeded by a prior map).
    pub fn new(
        catalog: Arc<Catalog>,
        settings: PipelineSettings,
        model: OnlineGrnn,
        source: LearningSource,
    ) -> Self {
        Self {
            catalog,
            settings,
            model,
            source,
            counters: PipelineCounters::default(),
            bootstrap: Bootstrap::new(BootstrapSettings::default()),
            phase: None,
            self_reference: SelfReferenceSettings::default(),
            defer_refresh: false,
        }
    }

    /// How `self` builds each star's reference (`learning.self_exclusion_px`,
    /// `learning.self_reference_weights`).
    pub fn with_self_reference(mut self, settings: SelfReferenceSettings) -> Self {
        self.self_reference = settings;
        self
    }

    /// Leave due refreshes to the caller (true: the daemon's background refresher) or refresh
    /// the model in `learn` (false, the default).
    pub fn set_defer_refresh(&mut self, defer: bool) {
        self.defer_refresh = defer;
    }

    /// Correct and learn the pixel-phase (S-curve) term after the smooth map
    /// ([`crate::estimators::phase`]; `None`: off).
    pub fn with_phase(mut self, phase: Option<PhaseModel>) -> Self {
        self.set_phase(phase);
        self
    }

    /// Replace the S-curve term (a model reset, a checkpoint's `PHAS` section).
    pub fn set_phase(&mut self, phase: Option<PhaseModel>) {
        self.phase = phase;
    }

    /// The S-curve term, when on (for its counters and the checkpoint section `PHAS`).
    pub fn phase(&self) -> Option<&PhaseModel> {
        self.phase.as_ref()
    }

    /// Set the bootstrap's `gamma` and prior source (for [`LearningSource::Bootstrap`]).
    pub fn with_bootstrap(mut self, settings: BootstrapSettings) -> Self {
        self.bootstrap = Bootstrap::new(settings);
        self
    }

    /// What the bootstrap did (zero unless the source is bootstrap).
    pub fn bootstrap_counters(&self) -> &BootstrapCounters {
        self.bootstrap.counters()
    }

    /// The model.
    pub fn model(&self) -> &OnlineGrnn {
        &self.model
    }

    /// The model, for freezing, sigma changes and checkpoints.
    pub fn model_mut(&mut self) -> &mut OnlineGrnn {
        &mut self.model
    }

    /// Drop/learn counters.
    pub fn counters(&self) -> &PipelineCounters {
        &self.counters
    }

    /// Where learning references come from.
    pub fn source(&self) -> LearningSource {
        self.source
    }

    /// The settings.
    pub fn settings(&self) -> &PipelineSettings {
        &self.settings
    }

    fn epoch_of(&self, time_us: u64) -> f64 {
        self.settings.epoch_jyear + time_us as f64 * 1e-6 / (365.25 * 86_400.0)
    }

    /// Correct one exposure and solve its attitude. Bad stars are dropped and counted; the
    /// exposure always comes out.
    pub fn correct(&mut self, exposure: &Exposure) -> CorrectedExposure {
        self.counters.exposures += 1;
        let epoch = self.epoch_of(exposure.time_us);
        let temps_ok = exposure.ccd_temp_c.is_finite() && exposure.optics_temp_c.is_finite();
        let mut stars = Vec::with_capacity(exposure.stars.len());
        for star in &exposure.stars {
            self.counters.stars_in += 1;
            let Some(entry) = self.catalog.get(star.hip) else {
                self.counters.stars_unknown_id += 1;
                continue;
            };
            if !(star.x_px.is_finite() && star.y_px.is_finite() && temps_ok) {
                self.counters.stars_non_finite += 1;
                continue;
            }
            if !self.settings.detector.contains(star.x_px, star.y_px) {
                self.counters.stars_off_detector += 1;
                continue;
            }
            let covariates = Covariates {
                b_v: entry.b_v,
                ccd_temp_c: exposure.ccd_temp_c,
                optics_temp_c: exposure.optics_temp_c,
            };
            let (x_corr_px, y_corr_px) = self.model.correct(star.x_px, star.y_px, &covariates);
            if !(x_corr_px.is_finite() && y_corr_px.is_finite()) {
                // A last line: whatever the model's state, no non-finite centroid goes out.
                self.counters.corrections_non_finite += 1;
                continue;
            }
            stars.push(CorrectedStar {
                hip: star.hip,
                x_meas_px: star.x_px,
                y_meas_px: star.y_px,
                x_corr_px,
                y_corr_px,
                mag: star.mag,
                covariates,
                icrs: entry.unit_vector_at(epoch),
                used: false,
            });
        }
        let f = self.settings.detector.focal_px();
        let model_term_px = self
            .settings
            .noise
            .model_term_px(self.model.samples_learned());
        let observe = |stars: &[CorrectedStar]| -> Vec<Observation> {
            stars
                .iter()
                .map(|s| Observation {
                    stu: unproject(s.x_corr_px / f, s.y_corr_px / f),
                    icrs: s.icrs,
                    sigma_rad: self.settings.noise.sigma_px(s.mag, model_term_px) / f,
                })
                .collect()
        };
        let mut verdict = solve_validated(&observe(&stars), &self.settings.gate);
        if let Some(phase) = &self.phase {
            // The S-curve at the phase of each star's position predicted by this attitude
            // (the noisy centroid's own phase would blur it), then the attitude again.
            let q = verdict.solution.as_ref().map(|a| a.q_stu_icrs);
            apply_phase(phase, &mut stars, q.as_ref(), f);
            if q.is_some() {
                verdict = solve_validated(&observe(&stars), &self.settings.gate);
            }
        }
        let mut verdict = finite_verdict(verdict, &mut self.counters);
        if let Some(solution) = &mut verdict.solution {
            solution.covariance += self
                .settings
                .noise
                .common_covariance(self.model.samples_learned(), f);
            for (star, used) in stars.iter_mut().zip(&solution.used) {
                star.used = *used;
            }
            self.counters.stars_gated_out += solution.used.iter().filter(|u| !**u).count() as u64;
        }
        if verdict.solution.is_none() {
            self.counters.attitude_failures += 1;
        }
        if let Some(slot) = self
            .counters
            .attitudes_invalid
            .get_mut(usize::from(verdict.reason.code()))
        {
            *slot += u64::from(verdict.reason != Reason::Valid);
        }
        let attitude = verdict.solution;
        let q_body_icrs = attitude
            .as_ref()
            .map(|a| self.settings.q_stu_body.inverse() * a.q_stu_icrs);
        CorrectedExposure {
            counter: exposure.counter,
            time_us: exposure.time_us,
            ccd_temp_c: exposure.ccd_temp_c,
            optics_temp_c: exposure.optics_temp_c,
            stars,
            attitude,
            reason: verdict.reason,
            stars_offered: verdict.offered,
            q_body_icrs,
            tracker_attitude: exposure
                .attitude
                .filter(|a| a.valid && a.q_stu_icrs.iter().all(|v| v.is_finite()))
                .map(|a| crate::measurement::geometry::quat_from_wxyz(a.q_stu_icrs)),
        }
    }

    /// Learn from a corrected exposure given an external reference `q_stu_icrs` (eq 8:
    /// `z_hat = T A v`, eq 23-24 projection, eq 25-26 errors). Every kept star is learned whose
    /// error against the reference is within `max_learn_error_px` (a misidentified star is many
    /// pixels off); the daemon's own attitude gate is not consulted, so stars with large
    /// distortion, which that gate may reject before learning, are learned too. Returns the
    /// number of samples learned; each is also pushed to `learned_samples` (the daemon keeps a
    /// reservoir of them for sigma selection).
    pub fn learn(
        &mut self,
        exposure: &CorrectedExposure,
        q_ref_stu_icrs: &UnitQuaternion<f64>,
        learned_samples: &mut Vec<Sample>,
    ) -> usize {
        self.learn_stars(exposure, q_ref_stu_icrs, false, learned_samples)
    }

    fn learn_stars(
        &mut self,
        exposure: &CorrectedExposure,
        q_ref_stu_icrs: &UnitQuaternion<f64>,
        only_gated_in: bool,
        learned_samples: &mut Vec<Sample>,
    ) -> usize {
        let targets: Vec<(&CorrectedStar, Vector3<f64>)> = exposure
            .stars
            .iter()
            .filter(|s| s.used || !only_gated_in)
            .map(|s| (s, q_ref_stu_icrs * s.icrs))
            .collect();
        self.learn_targets(&targets, learned_samples)
    }

    /// Learn each star against its own predicted STU direction `z_hat` (eq 8), projected (eq
    /// 23-24) into the error sample (eq 25-26).
    fn learn_targets(
        &mut self,
        targets: &[(&CorrectedStar, Vector3<f64>)],
        learned_samples: &mut Vec<Sample>,
    ) -> usize {
        let f = self.settings.detector.focal_px();
        let mut learned = 0;
        for (star, z_hat) in targets {
            let Some((x, y)) = project(z_hat) else {
                self.counters.samples_outlier += 1;
                continue;
            };
            let mut sample = Sample::from_positions(
                (star.x_meas_px, star.y_meas_px),
                (x * f, y * f),
                star.covariates,
            );
            if sample
                .error_px
                .iter()
                .any(|e| e.is_nan() || e.abs() > self.settings.max_learn_error_px)
            {
                self.counters.samples_outlier += 1;
                continue;
            }
            if let Some(phase) = self.phase.as_mut().filter(|_| !self.model.is_frozen()) {
                sample.error_px = learn_phase(phase, &self.model, &sample);
            }
            match self.model.learn(&sample) {
                LearnOutcome::Learned => {
                    learned += 1;
                    learned_samples.push(sample);
                    self.counters.samples_learned += 1;
                }
                LearnOutcome::Frozen => self.counters.samples_frozen_out += 1,
                LearnOutcome::Rejected => self.counters.samples_outlier += 1,
            }
        }
        if self.model.pending_samples() >= self.settings.refresh_every_samples {
            if !self.defer_refresh {
                self.model.refresh();
            }
            if let Some(phase) = &mut self.phase {
                phase.refit();
            }
        }
        learned
    }

    /// Learn from the exposure's own corrected solution (the `self` source): only a valid
    /// solution, and only the stars it kept, since a star it rejected would otherwise teach its
    /// own error. Each star's reference is the solution of the *other* stars outside its
    /// neighbourhood (`learning.self_exclusion_px`; [`crate::pipeline::loo_reference`], paper
    /// section 3.2): eq 8 with that attitude, eq 23-26 as for an external reference. The weights
    /// are the solution's (the noise model at the current sample count), times the map's effective
    /// sample count at each star with `learning.self_reference_weights = map-count`.
    pub fn learn_from_own_solution(
        &mut self,
        exposure: &CorrectedExposure,
        learned_samples: &mut Vec<Sample>,
    ) -> usize {
        let Some(q) = valid_solution(exposure).map(|a| a.q_stu_icrs) else {
            return 0;
        };
        let f = self.settings.detector.focal_px();
        let model_term_px = self
            .settings
            .noise
            .model_term_px(self.model.samples_learned());
        let used: Vec<&CorrectedStar> = exposure.stars.iter().filter(|s| s.used).collect();
        let solved: Vec<SolvedStar> = used
            .iter()
            .map(|s| SolvedStar {
                stu: unproject(s.x_corr_px / f, s.y_corr_px / f),
                icrs: s.icrs,
                weight: (self.settings.noise.sigma_px(s.mag, model_term_px) / f).powi(-2)
                    * match self.self_reference.weights {
                        ReferenceWeights::Noise => 1.0,
                        // Less than one effective sample counts as one, so that a map with no
                        // data anywhere yet weights every star alike.
                        ReferenceWeights::MapCount => self
                            .model
                            .uncertainty(s.x_meas_px, s.y_meas_px, &s.covariates)
                            .map_or(1.0, |u| u.n_eff.max(1.0)),
                    },
            })
            .collect();
        let exclusion_rad = self.self_reference.exclusion_px / f;
        let mut predictions = leave_out_predictions(&q, &solved, exclusion_rad);
        if exclusion_rad > 0.0 && predictions.iter().any(Option::is_none) {
            // Too few stars outside a star's neighbourhood: that star falls back to the plain
            // leave-one-out reference.
            let one_out = leave_out_predictions(&q, &solved, 0.0);
            for (p, fallback) in predictions.iter_mut().zip(one_out) {
                *p = p.or(fallback);
            }
        }
        let targets: Vec<(&CorrectedStar, Vector3<f64>)> = used
            .iter()
            .zip(predictions)
            .map(|(s, z)| (*s, z.unwrap_or_else(|| q * s.icrs)))
            .collect();
        self.learn_targets(&targets, learned_samples)
    }

    /// Learn from the N0 bootstrap (the `bootstrap` source, paper section 3.2): the exposure's
    /// reference is the bootstrapped attitude of [`crate::pipeline::bootstrap`]; only exposures
    /// with a valid solution are considered, and only the stars it kept are learned.
    pub fn learn_bootstrapped(
        &mut self,
        exposure: &CorrectedExposure,
        learned_samples: &mut Vec<Sample>,
    ) -> usize {
        let Some(solution) = valid_solution(exposure).map(|a| a.q_stu_icrs) else {
            return 0;
        };
        let f = self.settings.detector.focal_px();
        match self.bootstrap.reference(exposure, &solution, f) {
            Some(r) => self.learn_stars(exposure, &r.q_stu_icrs, true, learned_samples),
            None => 0,
        }
    }

    /// Learn with whichever source is configured and needs no outside reference (`self` or
    /// `bootstrap`); `off` and `external` learn nothing here.
    pub fn learn_autonomous(
        &mut self,
        exposure: &CorrectedExposure,
        learned_samples: &mut Vec<Sample>,
    ) -> usize {
        match self.source {
            LearningSource::SelfSolution => self.learn_from_own_solution(exposure, learned_samples),
            LearningSource::Bootstrap => self.learn_bootstrapped(exposure, learned_samples),
            LearningSource::Off | LearningSource::External => 0,
        }
    }
}

/// One joint step of the additive model `e = E[Y | X] + s(phi)` ([`crate::estimators::phase`]): the
/// phase term learns the smooth map's residual `e - E[Y | X]` at the phase of the reference
/// position `x' - e` (the true position up to the reference's error), and the smooth map is
/// given `e - s(phi)` to learn (returned). Before the smooth map has a lattice the phase term
/// learns nothing (its residual would be the whole distortion).
fn learn_phase(phase: &mut PhaseModel, model: &OnlineGrnn, sample: &Sample) -> [f64; 2] {
    let e = sample.error_px;
    let Some(m) = model.estimate(sample.x_meas_px, sample.y_meas_px, &sample.covariates) else {
        return e;
    };
    let (xr, yr) = (sample.x_meas_px - e[0], sample.y_meas_px - e[1]);
    phase.learn(xr, yr, [e[0] - m[0], e[1] - m[1]]);
    let s = phase.estimate(xr, yr);
    [e[0] - s[0], e[1] - s[1]]
}

/// Subtract the S-curve from every smooth-corrected star: at the phase of the position the
/// attitude `q_stu_icrs` predicts for it (eq 2, 10-11), or, without an attitude, at the
/// smooth-corrected position itself.
fn apply_phase(
    phase: &PhaseModel,
    stars: &mut [CorrectedStar],
    q_stu_icrs: Option<&UnitQuaternion<f64>>,
    focal_px: f64,
) {
    for star in stars {
        let at = q_stu_icrs
            .and_then(|q| project(&(q * star.icrs)))
            .map_or((star.x_corr_px, star.y_corr_px), |(x, y)| {
                (x * focal_px, y * focal_px)
            });
        let s = phase.estimate(at.0, at.1);
        star.x_corr_px -= s[0];
        star.y_corr_px -= s[1];
    }
}

/// The solution an autonomous source may learn from: the rule both `self` and `bootstrap` use.
/// Only a solution flagged valid (ICD-OUT §3.1 "Validity"), and never one of fewer than 4 stars
/// (whatever `learning.min_stars` allows): they leave the solution too dependent on each star to
/// teach anything.
fn valid_solution(exposure: &CorrectedExposure) -> Option<&AttitudeSolution> {
    exposure
        .attitude
        .as_ref()
        .filter(|a| exposure.is_valid() && a.stars_used() >= 4)
}

/// A solution with a non-finite attitude, covariance or residual is no solution (reason 4
/// `no_solution`, ICD-OUT §3.1), counted: no non-finite attitude goes out, valid or not.
fn finite_verdict(verdict: Verdict, counters: &mut PipelineCounters) -> Verdict {
    let finite = |a: &AttitudeSolution| {
        a.q_stu_icrs.coords.iter().all(|v| v.is_finite())
            && a.covariance.iter().all(|v| v.is_finite())
            && a.residual_rms_rad.is_finite()
            && a.chi_square.is_finite()
    };
    match &verdict.solution {
        Some(a) if !finite(a) => {
            counters.attitudes_non_finite += 1;
            Verdict {
                solution: None,
                reason: Reason::NoSolution,
                ..verdict
            }
        }
        _ => verdict,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::grnn::online::OnlineGrnnConfig;
    use crate::measurement::distortion::{DistortionField, Shape, ShapeField};
    use crate::measurement::geometry::attitude_from_boresight;
    use crate::support::rng::SimRng;
    use stu_protocols::Star;

    fn settings() -> PipelineSettings {
        PipelineSettings {
            detector: Detector::default(),
            q_stu_body: UnitQuaternion::identity(),
            epoch_jyear: 2026.0,
            noise: NoiseModel::default(),
            gate: Gate::default(),
            max_learn_error_px: 2.0,
            refresh_every_samples: 200,
        }
    }

    /// Exposures of real catalogue stars along a slew, distorted by the paper pattern.
    fn exposure(
        catalog: &Catalog,
        k: u32,
        rng: &mut SimRng,
        field: &ShapeField,
    ) -> (Exposure, UnitQuaternion<f64>) {
        let q = attitude_from_boresight(0.3 + 0.002 * k as f64, 0.4, 0.2 + 0.01 * k as f64);
        let d = Detector::default();
        let stars = catalog
            .stars_in_view(&q, &d, 7.0, 2026.0)
            .iter()
            .map(|s| {
                let f = field.offset_px(s.x_px, s.y_px, &Covariates::default());
                Star {
                    hip: s.star.hip,
                    x_px: s.x_px + f[0] + 0.01 * rng.normal(),
                    y_px: s.y_px + f[1] + 0.01 * rng.normal(),
                    mag: s.star.vmag,
                }
            })
            .collect();
        let e = Exposure {
            counter: k,
            time_us: 0,
            ccd_temp_c: 20.0,
            optics_temp_c: 20.0,
            attitude: None,
            stars,
        };
        (e, q)
    }

    #[test]
    fn bad_stars_are_dropped_and_counted_and_the_exposure_still_comes_out() {
        let catalog = Arc::new(Catalog::hipparcos().unwrap());
        let model = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 20.0).unwrap();
        let mut p = Pipeline::new(catalog.clone(), settings(), model, LearningSource::External);
        let field = ShapeField::new(Shape::Paper, &Detector::default(), 0.1);
        let mut rng = SimRng::new(1);
        let (mut e, q) = exposure(&catalog, 0, &mut rng, &field);
        let good = e.stars.len();
        e.stars.push(Star {
            hip: 1,
            x_px: 0.0,
            y_px: 0.0,
            mag: 5.0,
        });
        e.stars.push(Star {
            hip: e.stars[0].hip,
            x_px: f64::NAN,
            y_px: 0.0,
            mag: 5.0,
        });
        e.stars.push(Star {
            hip: e.stars[0].hip,
            x_px: 300.0,
            y_px: 0.0,
            mag: 5.0,
        });
        let out = p.correct(&e);
        assert_eq!(out.stars.len(), good);
        let c = p.counters();
        assert_eq!(
            (c.stars_unknown_id, c.stars_non_finite, c.stars_off_detector),
            (1, 1, 1)
        );
        let a = out.attitude.unwrap();
        // Distortion up to 0.1 px = 5.6 arcsec on single stars: the boresight is within a few
        // arcsec, and the whole error (roll included) within the reported covariance.
        assert_eq!(out.reason, Reason::Valid);
        let e = crate::measurement::attitude::error_vector(&a.q_stu_icrs, &q);
        let cross_boresight = e.x.hypot(e.y).to_degrees() * 3600.0;
        assert!(cross_boresight < 5.0, "{cross_boresight} arcsec");
        let mahalanobis = (e.transpose() * a.covariance.try_inverse().unwrap() * e)[0];
        assert!(mahalanobis < 16.3, "{mahalanobis}");
    }

    #[test]
    fn a_model_at_a_degenerate_sigma_emits_no_non_finite_centroid_or_attitude() {
        let catalog = Arc::new(Catalog::hipparcos().unwrap());
        let d = Detector::default();
        let model = OnlineGrnn::new(OnlineGrnnConfig::new(d), 20.0).unwrap();
        let mut p = Pipeline::new(catalog.clone(), settings(), model, LearningSource::External);
        let field = ShapeField::new(Shape::Paper, &d, 0.1);
        let mut rng = SimRng::new(4);
        for k in 0..200 {
            let (e, q) = exposure(&catalog, k, &mut rng, &field);
            let out = p.correct(&e);
            p.learn(&out, &q, &mut Vec::new());
        }
        // Far below any sigma a configuration or telecommand may set: the kernel underflows.
        p.model_mut().set_sigma_px(1e-300);
        p.model_mut().refresh();
        let mut stars_in = 0;
        for k in 300..340 {
            let (e, _) = exposure(&catalog, k, &mut rng, &field);
            stars_in += e.stars.len() as u64;
            let out = p.correct(&e);
            for s in &out.stars {
                assert!(s.x_corr_px.is_finite() && s.y_corr_px.is_finite(), "{s:?}");
            }
            if let Some(a) = &out.attitude {
                assert!(a.q_stu_icrs.coords.iter().all(|v| v.is_finite()), "{a:?}");
            }
        }
        let c = p.counters();
        assert!(c.corrections_non_finite > 0, "{c:?}");
        assert!(c.corrections_non_finite <= stars_in);
    }

    #[test]
    fn a_non_finite_solution_goes_out_as_no_solution_and_is_counted() {
        let solution = AttitudeSolution {
            q_stu_icrs: UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
                f64::NAN,
                0.0,
                0.0,
                0.0,
            )),
            covariance: nalgebra::Matrix3::identity(),
            residual_rms_rad: 0.0,
            used: vec![true; 5],
            chi_square: 1.0,
        };
        let mut counters = PipelineCounters::default();
        let verdict = finite_verdict(
            Verdict {
                solution: Some(solution.clone()),
                offered: 5,
                reason: Reason::Valid,
            },
            &mut counters,
        );
        assert_eq!(
            (verdict.solution, verdict.reason),
            (None, Reason::NoSolution)
        );
        assert_eq!(counters.attitudes_non_finite, 1);
        let good = AttitudeSolution {
            q_stu_icrs: UnitQuaternion::identity(),
            ..solution
        };
        let verdict = finite_verdict(
            Verdict {
                solution: Some(good),
                offered: 5,
                reason: Reason::Valid,
            },
            &mut counters,
        );
        assert_eq!(verdict.reason, Reason::Valid);
        assert_eq!(counters.attitudes_non_finite, 1);
    }

    #[test]
    fn body_attitude_goes_through_the_mounting() {
        // T_bar: the STU boresight along body +x (a 90 deg turn about body y, eq 5).
        let t_bar = crate::measurement::geometry::euler123(&nalgebra::Vector3::new(
            0.0,
            std::f64::consts::FRAC_PI_2,
            0.0,
        ));
        let q_stu_body = UnitQuaternion::from_rotation_matrix(
            &nalgebra::Rotation3::from_matrix_unchecked(t_bar),
        );
        let catalog = Arc::new(Catalog::hipparcos().unwrap());
        let model = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 20.0).unwrap();
        let mut p = Pipeline::new(
            catalog.clone(),
            PipelineSettings {
                q_stu_body,
                ..settings()
            },
            model,
            LearningSource::Off,
        );
        let field = ShapeField::new(Shape::Paper, &Detector::default(), 0.0);
        let (e, q_stu_icrs) = exposure(&catalog, 3, &mut SimRng::new(3), &field);
        let out = p.correct(&e);
        let q_body = out.q_body_icrs.unwrap();
        // Oracle: a star's ICRS direction taken into the body frame, then by T_bar into the STU
        // frame, lands where the STU attitude puts it (eq 2: z = T A v).
        let v = out.stars[0].icrs;
        let via_body = t_bar * (q_body * v);
        let direct = q_stu_icrs * v;
        assert!(
            (via_body - direct).norm() < 1e-5,
            "{via_body:?} vs {direct:?}"
        );
    }

    #[test]
    fn learning_with_the_true_attitude_removes_most_of_the_distortion() {
        let catalog = Arc::new(Catalog::hipparcos().unwrap());
        let d = Detector::default();
        let model = OnlineGrnn::new(OnlineGrnnConfig::new(d), 30.0).unwrap();
        let mut p = Pipeline::new(catalog.clone(), settings(), model, LearningSource::External);
        let field = ShapeField::new(Shape::Paper, &d, 0.1);
        let mut rng = SimRng::new(2);
        for k in 0..1500 {
            let (e, q) = exposure(&catalog, k, &mut rng, &field);
            let out = p.correct(&e);
            p.learn(&out, &q, &mut Vec::new());
        }
        p.model_mut().refresh();
        assert!(p.counters().samples_learned > 10_000, "{:?}", p.counters());
        // Residual distortion r = d - d_hat on fresh exposures (no noise in the oracle).
        let (mut sum_d, mut sum_r, mut n) = (0.0, 0.0, 0);
        for k in 2000..2100 {
            let (e, _) = exposure(&catalog, k, &mut rng, &field);
            let out = p.correct(&e);
            for s in &out.stars {
                let dhat = [s.x_meas_px - s.x_corr_px, s.y_meas_px - s.y_corr_px];
                // The true position is the measured one less distortion and the 0.01 px noise.
                let f = field.offset_px(s.x_meas_px, s.y_meas_px, &Covariates::default());
                sum_d += f[0] * f[0] + f[1] * f[1];
                sum_r += (f[0] - dhat[0]).powi(2) + (f[1] - dhat[1]).powi(2);
                n += 1;
            }
        }
        let (rms_d, rms_r) = ((sum_d / n as f64).sqrt(), (sum_r / n as f64).sqrt());
        assert!(
            rms_r < rms_d / 3.0,
            "residual {rms_r:.4} px vs distortion {rms_d:.4} px"
        );
    }
}
