//! `model.estimator = auto`: the live estimator chosen on the daemon's reservoir of learned
//! samples, and the rule that switches it.
//!
//! Every candidate is scored by its cross-validated squared error at each reservoir sample: the
//! GRNN (eq 20-21) and the local-linear variant by exact leave-one-out, each at its own best
//! sigma, and the lattice GP by 10-fold cross-validation on the model's lattice
//! ([`crate::estimators::lattice_gp::cross_validated_errors`]). The targets carry centroid noise
//! far larger than any estimator's own error (0.075 px against 0.005-0.009 px on the emulator's pty
//! runs), so two scores differ by a fraction of a percent even where one estimator is 40% closer to
//! the truth; but the noise is common to both scores of a sample, and the paired difference
//! `|e_current|^2 - |e_candidate|^2` cancels its variance. A candidate replaces the current
//! estimator when the mean of that difference is at least `model.estimator_switch_z` of its
//! standard errors ([`crate::estimators::select::paired_gain`], clustered by the exposure a sample
//! came from and by an 8 x 8 block of the detector) and its score is lower by
//! `model.estimator_margin` (a fraction, default 0). A tie keeps the current estimator, and leaving
//! again takes as strong evidence the other way: that is the hysteresis.

use std::sync::Arc;

use crate::estimators::grnn::exact::ExactGrnn;
use crate::estimators::grnn::online::LiveEstimator;
use crate::estimators::grnn::sigma::{cross_validate_on, loo_sample_errors, CvPoint, CvResult};
use crate::estimators::interface::InputScale;
use crate::estimators::interface::Sample;
use crate::estimators::lattice_gp::{
    cross_validated_errors, LatticeGpError, LatticeGpHyper, CV_FOLDS,
};
use crate::estimators::local_linear::{
    cross_validate_local_linear, loo_sample_errors_local_linear,
};
use crate::estimators::select::{paired_gain, PairedGain};
use crate::measurement::detector::Detector;

/// Blocks per side of the detector for the spatial clustering of the paired standard error
/// (64 blocks: enough clusters for the variance, each wider than a kernel).
const BLOCKS_PER_SIDE: f64 = 8.0;

/// How `auto` switches (`model.estimator_switch_z`, `model.estimator_margin`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SwitchRule {
    /// The paired gain a candidate needs, in standard errors.
    pub z: f64,
    /// The fraction by which its score must also be lower.
    pub margin: f64,
}

/// One candidate's score on the reservoir.
#[derive(Debug, Clone)]
pub(crate) struct Scored {
    /// Its best point: the sigma (NaN for the lattice GP, which has its own length scale) and
    /// the RMS over samples and both axes.
    pub point: CvPoint,
    /// Each reservoir sample's cross-validated squared error, both axes summed, px^2.
    pub errors: Arc<Vec<f64>>,
}

impl Scored {
    fn new(sigma_px: f64, errors: Vec<f64>) -> Option<Self> {
        let finite: Vec<f64> = errors.iter().copied().filter(|e| e.is_finite()).collect();
        if finite.is_empty() {
            return None;
        }
        let rms = (finite.iter().sum::<f64>() / (2 * finite.len()) as f64).sqrt();
        Some(Self {
            point: CvPoint {
                sigma_px,
                loo_rms_px: rms,
            },
            errors: Arc::new(errors),
        })
    }
}

/// The reservoir the candidates are scored on: the samples, and for each the exposure it came
/// from (a clustering of the paired standard error).
#[derive(Debug, Clone)]
pub(crate) struct Reservoir {
    pub samples: Vec<Sample>,
    pub exposures: Vec<u64>,
}

/// Each candidate's score on one reservoir (`None`: not scored yet, not wanted, too few samples,
/// or its scoring failed).
#[derive(Debug, Clone, Default)]
pub(crate) struct Ranking {
    pub grnn: Option<Scored>,
    pub local_linear: Option<Scored>,
    pub lattice_gp: Option<Scored>,
    /// The clusterings of the reservoir samples: exposure, detector block.
    clusters: Arc<[Vec<u64>; 2]>,
    /// Samples in the reservoir ranked.
    pub samples: usize,
}

/// The candidates in ranking order.
pub(crate) const CANDIDATES: [LiveEstimator; 3] = [
    LiveEstimator::Grnn,
    LiveEstimator::LocalLinear,
    LiveEstimator::LatticeGp,
];

/// A kernel estimator's leave-one-out sigma search over `min..max` px on `threads`.
type KernelSearch = fn(&ExactGrnn, f64, f64, usize) -> Option<CvResult>;
/// A kernel estimator's leave-one-out errors per sample at a sigma.
type KernelErrors = fn(&ExactGrnn, f64, usize) -> Option<Vec<f64>>;

impl Ranking {
    /// An empty ranking of `reservoir` (on `detector`), to be filled by [`Ranking::score`].
    pub fn of_reservoir(reservoir: &Reservoir, detector: &Detector) -> Self {
        let h = detector.half_extent_px();
        let block_px = 2.0 * h / BLOCKS_PER_SIDE;
        let index = |v: f64| {
            ((v + h) / block_px)
                .floor()
                .clamp(0.0, BLOCKS_PER_SIDE - 1.0) as u64
        };
        let blocks = reservoir
            .samples
            .iter()
            .map(|s| index(s.x_meas_px) * BLOCKS_PER_SIDE as u64 + index(s.y_meas_px))
            .collect();
        Self {
            clusters: Arc::new([reservoir.exposures.clone(), blocks]),
            samples: reservoir.samples.len(),
            ..Self::default()
        }
    }

    /// Score `estimator` on `samples` (the reservoir this ranking was made for): a kernel
    /// estimator at its own leave-one-out sigma between `floor_px` and 200 px, on `threads`
    /// threads, then its per-sample errors at that sigma; the lattice GP by 10-fold
    /// cross-validation on the model's lattice (`detector`, `step_px`), with the live model's
    /// configured hyperparameters `gp_hyper` if it has them (else fitted to the samples).
    #[allow(clippy::too_many_arguments)]
    pub fn score(
        &mut self,
        estimator: LiveEstimator,
        samples: &[Sample],
        scale: InputScale,
        floor_px: f64,
        threads: usize,
        (detector, step_px): (Detector, f64),
        gp_hyper: Option<LatticeGpHyper>,
    ) {
        // A kernel estimator: its sigma by the leave-one-out search, then its per-sample errors
        // at that sigma.
        let kernel_scored = |search: KernelSearch, errors: KernelErrors| {
            let exact = ExactGrnn::from_samples(samples, scale, 1.0);
            let sigma = search(&exact, floor_px, 200.0, threads)?.best.sigma_px;
            Scored::new(sigma, errors(&exact, sigma, threads)?)
        };
        match estimator {
            LiveEstimator::Grnn => {
                self.grnn = kernel_scored(cross_validate_on, loo_sample_errors);
            }
            LiveEstimator::LocalLinear => {
                self.local_linear =
                    kernel_scored(cross_validate_local_linear, loo_sample_errors_local_linear);
            }
            LiveEstimator::LatticeGp => {
                self.lattice_gp =
                    match cross_validated_errors(samples, &detector, step_px, CV_FOLDS, gp_hyper) {
                        Ok((errors, _)) => Scored::new(f64::NAN, errors),
                        // The search's budget stopped it: the search reports that.
                        Err(LatticeGpError::Stopped(_)) => None,
                        Err(e) => {
                            tracing::warn!("lattice-gp not ranked on the reservoir: {e}");
                            None
                        }
                    };
            }
        }
    }

    /// A candidate's score.
    pub fn of(&self, estimator: LiveEstimator) -> Option<&Scored> {
        match estimator {
            LiveEstimator::Grnn => self.grnn.as_ref(),
            LiveEstimator::LocalLinear => self.local_linear.as_ref(),
            LiveEstimator::LatticeGp => self.lattice_gp.as_ref(),
        }
    }

    /// The reservoir point the model's sigma follows when `estimator` serves: its own, or the
    /// GRNN's for the lattice GP (whose GRNN sums still give n_eff, the uncertainty and the
    /// fallback where the GP has not been solved yet).
    pub fn sigma_point(&self, estimator: LiveEstimator) -> Option<CvPoint> {
        match estimator {
            LiveEstimator::LatticeGp => self.grnn.as_ref().map(|s| s.point),
            e => self.of(e).map(|s| s.point),
        }
    }

    /// The paired gain of `candidate` over `current` on this reservoir, if both are scored.
    pub fn gain(&self, current: LiveEstimator, candidate: LiveEstimator) -> Option<PairedGain> {
        let (a, b) = (self.of(current)?, self.of(candidate)?);
        let [exposures, blocks] = &*self.clusters;
        let clusterings: Vec<&[u64]> = [exposures, blocks]
            .into_iter()
            .filter(|c| c.len() == a.errors.len())
            .map(|c| c.as_slice())
            .collect();
        paired_gain(&a.errors, &b.errors, &clusterings)
    }

    /// The estimator to serve: the current one unless another's paired gain over it reaches
    /// `rule.z` standard errors and its score is lower by `rule.margin`; of several such, the
    /// lowest score. A current estimator that is not scored gives way to the lowest score.
    pub fn choose(&self, current: LiveEstimator, rule: SwitchRule) -> LiveEstimator {
        let score = |e: LiveEstimator| self.of(e).map(|s| s.point.loo_rms_px);
        let Some(now) = score(current) else {
            return CANDIDATES
                .into_iter()
                .filter_map(|e| score(e).map(|s| (e, s)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map_or(current, |(e, _)| e);
        };
        CANDIDATES
            .into_iter()
            .filter(|e| *e != current)
            .filter_map(|e| Some((e, score(e)?, self.gain(current, e)?)))
            .filter(|(_, rms, gain)| {
                gain.mean_px2 > 0.0 && gain.z() >= rule.z && *rms < now * (1.0 - rule.margin)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(current, |(e, _, _)| e)
    }

    /// Every score, and each other candidate's paired gain over `current`, for the log.
    pub fn describe(&self, current: LiveEstimator) -> String {
        CANDIDATES
            .into_iter()
            .map(|e| {
                let name = e.name();
                let Some(s) = self.of(e) else {
                    return format!("{name} not ranked");
                };
                let point = if s.point.sigma_px.is_finite() {
                    format!(
                        "{name} {:.4} px at sigma {:.1} px",
                        s.point.loo_rms_px, s.point.sigma_px
                    )
                } else {
                    format!("{name} {:.4} px (10-fold)", s.point.loo_rms_px)
                };
                match self.gain(current, e).filter(|_| e != current) {
                    Some(g) => format!(
                        "{point} (paired gain over {} {:+.2e} px^2, z {:.1})",
                        current.name(),
                        g.mean_px2,
                        g.z()
                    ),
                    None => point,
                }
            })
            .collect::<Vec<_>>()
            .join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::interface::ErrorEstimator;
    use crate::estimators::lattice_gp::{LatticeGp, LatticeStats};
    use crate::estimators::local_linear::LocalLinearGrnn;
    use crate::measurement::covariates::Covariates;
    use crate::measurement::distortion::DistortionField;
    use crate::measurement::distortion::Shape;
    use crate::measurement::distortion::ShapeField;
    use crate::support::rng::SimRng;
    use LiveEstimator as E;

    const DEFAULT: SwitchRule = SwitchRule {
        z: crate::estimators::grnn::online::DEFAULT_ESTIMATOR_SWITCH_Z,
        margin: crate::estimators::grnn::online::DEFAULT_ESTIMATOR_MARGIN,
    };

    /// The daemon's reservoir.
    const RESERVOIR_SIZE: usize = 4_000;

    /// Stars per exposure on the emulator's pty runs (16 386 samples from 898 exposures).
    const STARS_PER_EXPOSURE: usize = 18;

    /// `n` samples of `field` uniform over the detector, with the emulator's centroid noise
    /// (`sim/truth.rs`: `0.05 * 10^(0.2 (V - 5))` px per axis) for magnitudes uniform in 4 ..
    /// 6.5 (0.042-0.094 px, 0.071 px RMS; the pty runs' learned stars: 0.031-0.097 px from 5%
    /// to 95%, 0.075 px RMS), in exposures of 18 stars.
    fn pty_like_reservoir(field: &dyn DistortionField, n: usize, seed: u64) -> Reservoir {
        let mut rng = SimRng::new(seed);
        let p = Covariates::default();
        let samples = (0..n)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                let noise = 0.05 * 10f64.powf(0.2 * (rng.uniform_in(4.0, 6.5) - 5.0));
                let d = field.offset_px(x, y, &p);
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: p,
                    error_px: [d[0] + noise * rng.normal(), d[1] + noise * rng.normal()],
                }
            })
            .collect();
        Reservoir {
            samples,
            exposures: (0..n).map(|i| (i / STARS_PER_EXPOSURE) as u64).collect(),
        }
    }

    fn rank(reservoir: &Reservoir) -> Ranking {
        let detector = Detector::default();
        let mut r = Ranking::of_reservoir(reservoir, &detector);
        for e in CANDIDATES {
            r.score(
                e,
                &reservoir.samples,
                InputScale::POSITION_ONLY,
                12.0,
                2,
                (detector, 8.0),
                None,
            );
        }
        r
    }

    /// Each candidate's RMS against the field itself (the oracle), fitted on all of
    /// `samples` as scored in `r`, over a 41 x 41 grid inset 16 px.
    fn truth_rms(field: &dyn DistortionField, samples: &[Sample], r: &Ranking) -> [f64; 3] {
        let detector = Detector::default();
        let sigma = |e: E| r.of(e).unwrap().point.sigma_px;
        let grnn = ExactGrnn::from_samples(samples, InputScale::POSITION_ONLY, sigma(E::Grnn));
        let ll = LocalLinearGrnn::new(ExactGrnn::from_samples(
            samples,
            InputScale::POSITION_ONLY,
            sigma(E::LocalLinear),
        ));
        let (_, hyper) = cross_validated_errors(samples, &detector, 8.0, CV_FOLDS, None).unwrap();
        let stats = LatticeStats::from_samples(&detector, 8.0, samples).unwrap();
        let gp = LatticeGp::fit(&stats, Some(hyper)).unwrap();
        let p = Covariates::default();
        let estimators: [&dyn ErrorEstimator; 3] = [&grnn, &ll, &gp];
        estimators.map(|est| {
            let mut total = 0.0;
            for iy in 0..41 {
                for ix in 0..41 {
                    let (x, y) = (-240.0 + 12.0 * ix as f64, -240.0 + 12.0 * iy as f64);
                    let e = est.estimate(x, y, &p).unwrap();
                    let d = field.offset_px(x, y, &p);
                    total += (d[0] - e[0]).powi(2) + (d[1] - e[1]).powi(2);
                }
            }
            (total / (2.0 * 41.0 * 41.0)).sqrt()
        })
    }

    /// A ranking of three candidates with the given per-sample errors, at samples uniform over
    /// the detector in exposures of 10.
    fn constructed(errors: [Vec<f64>; 3]) -> Ranking {
        let n = errors[0].len();
        let mut rng = SimRng::new(99);
        let reservoir = Reservoir {
            samples: (0..n)
                .map(|_| Sample {
                    x_meas_px: rng.uniform_in(-256.0, 256.0),
                    y_meas_px: rng.uniform_in(-256.0, 256.0),
                    covariates: Covariates::default(),
                    error_px: [0.0; 2],
                })
                .collect(),
            exposures: (0..n as u64).map(|i| i / 10).collect(),
        };
        let [g, l, p] = errors.map(|e| Scored::new(20.0, e));
        Ranking {
            grnn: g,
            local_linear: l,
            lattice_gp: p,
            ..Ranking::of_reservoir(&reservoir, &Detector::default())
        }
    }

    #[test]
    fn the_switch_needs_the_paired_z_and_the_margin() {
        // Independent per-sample squared errors around 0.01 px^2; a candidate's are the
        // current's minus `gain` plus its own scatter `0.001 * N(0, 1)`, whose mean over 1 000
        // samples has a standard error of 0.001 / sqrt(1000) = 3.2e-5 px^2 (the oracle).
        let mut rng = SimRng::new(3);
        let base: Vec<f64> = (0..1000).map(|_| 0.01 + 0.002 * rng.uniform()).collect();
        let scatters: Vec<Vec<f64>> = (0..3)
            .map(|_| (0..1000).map(|_| 0.001 * rng.normal()).collect())
            .collect();
        let scatter = &scatters[0];
        let shifted_by = |gain: f64, k: usize| -> Vec<f64> {
            base.iter()
                .zip(&scatters[k])
                .map(|(b, s)| b - gain + s)
                .collect()
        };
        let shifted = |gain: f64| shifted_by(gain, 1);
        // Against each other, two candidates shifted from the same scatter differ by a
        // constant: a sure gain.
        let same_scatter = constructed([base.clone(), shifted(0.0), shifted(1e-9)]);
        assert_eq!(
            same_scatter.gain(E::LocalLinear, E::LatticeGp).unwrap().z(),
            f64::INFINITY
        );
        assert_eq!(
            same_scatter
                .gain(E::LocalLinear, E::LocalLinear)
                .unwrap()
                .z(),
            0.0
        );
        let se = 0.001 / 1000f64.sqrt();
        let rule = |z: f64, margin: f64| SwitchRule { z, margin };
        // 4.5 standard errors: a switch at z 3; 1.5: none, either way round.
        let r = constructed([base.clone(), shifted(1.5 * se), shifted_by(4.5 * se, 2)]);
        let g = r.gain(E::Grnn, E::LatticeGp).unwrap();
        // (The clustered standard error is itself an estimate, from 64 detector blocks: about
        // 9% of scatter.)
        assert!((g.se_px2 / se - 1.0).abs() < 0.25, "{g:?} vs {se}");
        assert!((g.z() - 4.5).abs() < 0.7, "{g:?}");
        assert_eq!(r.choose(E::Grnn, rule(3.0, 0.0)), E::LatticeGp);
        assert_eq!(r.choose(E::LatticeGp, rule(3.0, 0.0)), E::LatticeGp);
        assert_eq!(r.choose(E::Grnn, rule(5.0, 0.0)), E::Grnn);
        let tie = constructed([base.clone(), shifted(1.5 * se), shifted_by(0.5 * se, 2)]);
        for e in CANDIDATES {
            assert_eq!(tie.choose(e, rule(3.0, 0.0)), e);
        }
        // The margin on top: the gain is 0.4% of the mean squared error, 0.2% of the RMS.
        assert_eq!(r.choose(E::Grnn, rule(3.0, 0.001)), E::LatticeGp);
        assert_eq!(r.choose(E::Grnn, rule(3.0, 0.01)), E::Grnn);
        // z 0 with no margin: any gain, the lowest score of those with one.
        assert_eq!(r.choose(E::LocalLinear, rule(0.0, 0.0)), E::LatticeGp);
        // Errors shared within exposures: 100 independent values, each repeated for the 10
        // samples of one exposure. Clustered by exposure, the standard error is that of 100
        // values, sqrt(10) times the one that takes the 1 000 samples as independent.
        let blocky: Vec<f64> = (0..1000).map(|i| scatter[i / 10] * 10f64.sqrt()).collect();
        let r = constructed([
            base.clone(),
            base.iter().zip(&blocky).map(|(b, s)| b + s).collect(),
            base.clone(),
        ]);
        let g = r.gain(E::Grnn, E::LocalLinear).unwrap();
        let independent = crate::estimators::select::paired_gain(
            &r.grnn.as_ref().unwrap().errors,
            &r.local_linear.as_ref().unwrap().errors,
            &[],
        )
        .unwrap();
        let ratio = g.se_px2 / independent.se_px2;
        assert!((ratio / 10f64.sqrt() - 1.0).abs() < 0.25, "{ratio}");
        // A candidate not scored is never chosen; an unscored current gives way to the best.
        let only_grnn = Ranking {
            local_linear: None,
            lattice_gp: None,
            ..constructed([base.clone(), base.clone(), base.clone()])
        };
        assert_eq!(only_grnn.choose(E::Grnn, DEFAULT), E::Grnn);
        assert_eq!(only_grnn.choose(E::LatticeGp, DEFAULT), E::Grnn);
        assert_eq!(
            Ranking::default().choose(E::LocalLinear, DEFAULT),
            E::LocalLinear
        );
    }

    /// The emulator's pty runs in miniature: the paper shape at its default 0.1 px under the
    /// emulator's centroid noise, a 4 000-sample reservoir. The truth prefers the lattice GP by
    /// far (40% lower error), but the scores differ by less than 1% (which hid it from the
    /// fractional margin this rule replaces); the paired rule switches to it from either
    /// kernel estimator, on each of three independent reservoirs.
    #[test]
    fn auto_switches_to_the_lattice_gp_where_the_truth_prefers_it_at_the_pty_runs_noise() {
        let field = ShapeField::new(Shape::Paper, &Detector::default(), 0.1);
        for seed in 1..=3 {
            let reservoir = pty_like_reservoir(&field, RESERVOIR_SIZE, seed);
            let r = rank(&reservoir);
            let truth = truth_rms(&field, &reservoir.samples, &r);
            let score = |e: E| r.of(e).unwrap().point.loo_rms_px;
            eprintln!(
                "seed {seed}: {}; against the truth grnn {:.5}, local-linear {:.5}, lattice-gp {:.5} px",
                r.describe(E::Grnn),
                truth[0],
                truth[1],
                truth[2]
            );
            assert!(
                truth[2] < 0.75 * truth[0].min(truth[1]),
                "the oracle: {truth:?}"
            );
            assert!(
                score(E::LatticeGp) > 0.99 * score(E::Grnn),
                "not the hard case"
            );
            assert_eq!(r.choose(E::Grnn, DEFAULT), E::LatticeGp, "seed {seed}");
            assert_eq!(
                r.choose(E::LocalLinear, DEFAULT),
                E::LatticeGp,
                "seed {seed}"
            );
            assert_eq!(r.choose(E::LatticeGp, DEFAULT), E::LatticeGp, "seed {seed}");
        }
    }

    /// The null: a distortion of 0.005 px under the same noise, where every candidate ends
    /// within 0.001 px of the truth of every other (the oracle: nothing material to gain). On
    /// each of four independent reservoirs, from whichever estimator serves, the rule keeps it.
    #[test]
    fn auto_does_not_switch_where_no_candidate_is_materially_better() {
        let field = ShapeField::new(Shape::Paper, &Detector::default(), 0.005);
        for seed in 11..=14 {
            let reservoir = pty_like_reservoir(&field, RESERVOIR_SIZE, seed);
            let r = rank(&reservoir);
            let truth = truth_rms(&field, &reservoir.samples, &r);
            eprintln!(
                "seed {seed}: {}; against the truth grnn {:.5}, local-linear {:.5}, lattice-gp {:.5} px",
                r.describe(E::Grnn),
                truth[0],
                truth[1],
                truth[2]
            );
            let spread = truth.iter().copied().fold(f64::MIN, f64::max)
                - truth.iter().copied().fold(f64::MAX, f64::min);
            assert!(spread < 0.001, "the oracle: {truth:?}");
            for e in CANDIDATES {
                assert_eq!(r.choose(e, DEFAULT), e, "seed {seed}");
            }
        }
    }

    /// Where the truth prefers local-linear (a distortion growing steeply to the edges, little
    /// noise: the GRNN's edge bias dominates), the rule picks it over the GRNN.
    #[test]
    fn auto_picks_local_linear_where_the_truth_prefers_it() {
        let field = ShapeField::new(Shape::Radial, &Detector::default(), 0.3);
        let mut rng = SimRng::new(1);
        let p = Covariates::default();
        let samples: Vec<Sample> = (0..2000)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                let d = field.offset_px(x, y, &p);
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: p,
                    error_px: [d[0] + 0.002 * rng.normal(), d[1] + 0.002 * rng.normal()],
                }
            })
            .collect();
        let reservoir = Reservoir {
            exposures: (0..samples.len() as u64).collect(),
            samples,
        };
        let r = rank(&reservoir);
        let truth = truth_rms(&field, &reservoir.samples, &r);
        eprintln!(
            "steep, low noise: {}; against the truth grnn {:.5}, local-linear {:.5}, lattice-gp {:.5} px",
            r.describe(E::Grnn),
            truth[0],
            truth[1],
            truth[2]
        );
        assert!(truth[1] < 0.8 * truth[0], "the oracle: {truth:?}");
        let ranked_without_the_gp = Ranking {
            lattice_gp: None,
            ..r.clone()
        };
        assert_eq!(
            ranked_without_the_gp.choose(E::Grnn, DEFAULT),
            E::LocalLinear
        );
        // With the GP too, the rule's pick is one the truth prefers to the GRNN.
        let pick = r.choose(E::Grnn, DEFAULT);
        let index = CANDIDATES.iter().position(|e| *e == pick).unwrap();
        assert!(truth[index] < 0.8 * truth[0], "{pick:?}: {truth:?}");
    }
}
