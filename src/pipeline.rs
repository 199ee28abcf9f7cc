//! The per-exposure pipeline of DESIGN.md "Data flow": catalog lookup, covariates, live
//! correction with the bounded GRNN (eq 27-28), Wahba attitude from the corrected stars with
//! outlier gating, and learning from a reference attitude (eq 8, 23-26).
//!
//! Pure and synchronous: the daemon's tasks feed it decoded exposures and reference attitudes
//! and forward what it returns; tests drive it in-process. Nothing here does I/O.

use crate::attitude::{solve_gated, AttitudeSolution, Gate, Observation};
use crate::bootstrap::{Bootstrap, BootstrapCounters, BootstrapSettings};
use crate::catalog::Catalog;
use crate::detector::Detector;
use crate::distortion::Covariates;
use crate::geometry::{project, unproject};
use crate::grnn::online::{LearnOutcome, OnlineGrnn};
use crate::grnn::{ErrorEstimator, Sample};
use nalgebra::{UnitQuaternion, Vector3};
use std::sync::Arc;
use stu_protocols::Exposure;

/// Where the reference attitude for learning comes from (DESIGN.md "Reference attitude").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LearningSource {
    /// No learning: correct with what the model holds.
    Off,
    /// An external attitude feed (reference-attitude packets): the paper's Case 1.
    External,
    /// The daemon's own multi-star solution: Case 1 with many stars per frame.
    SelfSolution,
    /// The paper's Case 2 (section 3.2): the N0 bootstrap of [`crate::bootstrap`].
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
    /// One-axis centroid noise assumed for attitude weights (px).
    pub centroid_sigma_px: f64,
    pub gate: Gate,
    /// Learning samples whose error exceeds this (px) are outliers (a wrong match), not learned.
    pub max_learn_error_px: f64,
    /// Refresh the model's lattice after this many new samples.
    pub refresh_every_samples: u64,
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
    pub samples_learned: u64,
    pub samples_outlier: u64,
    pub samples_frozen_out: u64,
}

/// One star after correction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorrectedStar {
    pub hip: u32,
    pub x_meas_px: f64,
    pub y_meas_px: f64,
    pub x_corr_px: f64,
    pub y_corr_px: f64,
    pub mag: f64,
    pub covariates: Covariates,
    /// ICRS direction at the exposure epoch.
    pub icrs: Vector3<f64>,
    /// Whether the attitude solution kept this star (false: gated out as an outlier).
    pub used: bool,
}

/// An exposure after correction and attitude determination.
#[derive(Debug, Clone, PartialEq)]
pub struct CorrectedExposure {
    pub counter: u32,
    pub time_us: u64,
    pub ccd_temp_c: f64,
    pub optics_temp_c: f64,
    /// The stars kept (known id, finite, on the detector), in input order.
    pub stars: Vec<CorrectedStar>,
    /// The corrected attitude, when at least two stars allowed one.
    pub attitude: Option<AttitudeSolution>,
    /// `q_body_icrs` through the configured mounting.
    pub q_body_icrs: Option<UnitQuaternion<f64>>,
    /// The tracker's own attitude from the telemetry, when it carries one flagged valid.
    pub tracker_attitude: Option<UnitQuaternion<f64>>,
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
        }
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
        let sigma_rad = self.settings.centroid_sigma_px / f;
        let observations: Vec<Observation> = stars
            .iter()
            .map(|s| Observation {
                stu: unproject(s.x_corr_px / f, s.y_corr_px / f),
                icrs: s.icrs,
                sigma_rad,
            })
            .collect();
        let attitude = match solve_gated(&observations, &self.settings.gate) {
            Ok(solution) => {
                for (star, used) in stars.iter_mut().zip(&solution.used) {
                    star.used = *used;
                }
                self.counters.stars_gated_out +=
                    solution.used.iter().filter(|u| !**u).count() as u64;
                Some(solution)
            }
            Err(_) => {
                self.counters.attitude_failures += 1;
                None
            }
        };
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
            q_body_icrs,
            tracker_attitude: exposure
                .attitude
                .filter(|a| a.valid && a.q_stu_icrs.iter().all(|v| v.is_finite()))
                .map(|a| crate::geometry::quat_from_wxyz(a.q_stu_icrs)),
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
        let f = self.settings.detector.focal_px();
        let mut learned = 0;
        for star in exposure.stars.iter().filter(|s| s.used || !only_gated_in) {
            let z_hat = q_ref_stu_icrs * star.icrs;
            let Some((x, y)) = project(&z_hat) else {
                self.counters.samples_outlier += 1;
                continue;
            };
            let sample = Sample::from_positions(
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
            self.model.refresh();
        }
        learned
    }

    /// Learn from the exposure's own corrected solution (the `self` source): only the stars that
    /// solution kept, since a star it rejected would otherwise teach its own error.
    pub fn learn_from_own_solution(
        &mut self,
        exposure: &CorrectedExposure,
        learned_samples: &mut Vec<Sample>,
    ) -> usize {
        match valid_solution(exposure) {
            Some(a) => {
                let q = a.q_stu_icrs;
                self.learn_stars(exposure, &q, true, learned_samples)
            }
            None => 0,
        }
    }

    /// Learn from the N0 bootstrap (the `bootstrap` source, paper section 3.2): the exposure's
    /// reference is the bootstrapped attitude of [`crate::bootstrap`]; only exposures with a
    /// valid solution are considered, and only the stars it kept are learned.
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

/// The solution an autonomous source may learn from: the rule both `self` and `bootstrap` use.
/// Fewer than 4 stars leave the solution too dependent on each star to teach anything.
fn valid_solution(exposure: &CorrectedExposure) -> Option<&AttitudeSolution> {
    exposure.attitude.as_ref().filter(|a| a.stars_used() >= 4)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::distortion::{DistortionField, Shape, ShapeField};
    use crate::geometry::attitude_from_boresight;
    use crate::grnn::online::OnlineGrnnConfig;
    use crate::rng::SimRng;
    use stu_protocols::Star;

    fn settings() -> PipelineSettings {
        PipelineSettings {
            detector: Detector::default(),
            q_stu_body: UnitQuaternion::identity(),
            epoch_jyear: 2026.0,
            centroid_sigma_px: 0.05,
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
        // Distortion up to 0.1 px = 5.6 arcsec on single stars; the solution is within a few arcsec.
        assert!(a.q_stu_icrs.angle_to(&q).to_degrees() * 3600.0 < 5.0);
    }

    #[test]
    fn body_attitude_goes_through_the_mounting() {
        // T_bar: the STU boresight along body +x (a 90 deg turn about body y, eq 5).
        let t_bar = crate::geometry::euler123(&nalgebra::Vector3::new(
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
