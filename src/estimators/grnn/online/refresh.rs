//! The refresh of [`OnlineGrnn`] in three steps, so that its expensive part can run off the
//! daemon's event loop: [`OnlineGrnn::refresh_job`] takes a snapshot of the node statistics
//! and of the settings the lattices depend on (a [`RefreshJob`], `Send`, owning everything it
//! reads); [`RefreshJob::run`] builds the lattices from it on any thread; and
//! [`OnlineGrnn::install`] puts them in place unless the model's geometry, estimator or gauge
//! changed meanwhile (then the result is discarded and counted). A result for an earlier sigma
//! is installed (the lattices record the sigma they were built at) and a refresh at the current
//! sigma stays requested: a sigma that moves every few seconds while a job takes longer must not
//! keep every result from serving. The lattices already installed keep serving until then. [`OnlineGrnn::refresh`] is the same three steps in a row,
//! so a background refresh equals a synchronous one bit for bit.
//!
//! # The live lattice GP ([`LiveEstimator::LatticeGp`])
//! The job also solves the Gaussian-process posterior mean at every node of every covariate bin
//! ([`crate::estimators::lattice_gp`], Rasmussen and Williams 2006 eq 2.25 with the heteroscedastic
//! noise `sigma_n^2 / c_n` of a node's pseudo-observation), with each bin's own statistics:
//! count `c = S0`, sum `s = E` (and `Q` for the noise). Hyperparameters come from
//! [`OnlineGrnn::set_gp_hyper`] when set; otherwise the model fits its own with
//! [`fit_hyper`] (approximate marginal likelihood, R&W eq 2.30) with the noise from the
//! within-node spread ([`noise_from_spread`]), on the statistics summed over the covariate
//! bins, first once [`GP_MIN_FIT_SAMPLES`] are learned (the GRNN serves until then) and again
//! whenever the samples learned have grown by [`GP_REFIT_FACTOR`] since the last fit (not every
//! refresh). CG starts from the previous
//! solution's representer weights (warm start). In the rigid-free gauge (section 3.2 of the
//! paper) the rigid motion of the node means, fitted with equal weight over the nodes with data
//! in reach, is subtracted from them, as [`crate::estimators::grnn::gauge`] does for the GRNN
//! lattice.
//!
//! Every refresh runs under the model's [`RefreshLimit`] (a cancellation flag and a time
//! budget, [`crate::support::budget`]): the lattice GP's solves and hyperparameter fit check it at
//! every iteration, and a stopped GP part is reported ([`Lattices::stopped`], counted in
//! [`RefreshCounters::gp_stopped`]), never taken for a solution.
//!
//! A solve that fails or does not converge is counted and logged ([`RefreshCounters`]); the
//! last good GP lattice keeps serving, or, before there is one, the GRNN lattice of the same
//! refresh (and [`OnlineGrnn::lattice_estimator`] says so). The GRNN sums (`moments`, eq 20-21)
//! are always built: they give the effective sample count, the standard error, the mass that
//! blends covariate bins, and the fallback where no data are in reach.

use crate::estimators::grnn::gauge::{project_lattice, Gauge, RigidFit, RigidMotion};
use crate::estimators::grnn::online::linear_covariates::{
    self, CovariateMoments, CovariateRange, Geometry, LinearTerm,
};
use crate::estimators::grnn::online::node_stats::NodeStats;
use crate::estimators::grnn::online::refresh_status::{RefreshCounters, RefreshLimit};
use crate::estimators::grnn::online::{
    convolve, moment_inputs, node_position, plane_fit, rigid_part_of_planes, LiveEstimator,
    OnlineGrnn, Taps, KERNEL_CUTOFF_EXPONENT, LL_CHANNELS, LL_TERMS, MOMENT_CHANNELS, MOMENT_TERMS,
    TINY_DENOMINATOR,
};
use crate::estimators::lattice_gp::{
    fit_hyper, noise_from_spread, posterior_mean_on_lattice, LatticeGpError, LatticeGpHyper,
    DEFAULT_TOLERANCE,
};
use crate::support::budget::{Budget, Stop};

/// The model refits its own GP hyperparameters when the samples learned have grown by this
/// factor since the last fit (and at the first GP solve).
pub const GP_REFIT_FACTOR: u64 = 2;

/// Samples learned before the model fits its own GP hyperparameters the first time (until then,
/// without hyperparameters handed in, the GRNN lattice serves and says so): below this a fit on
/// sparse counts took seconds in the daemon (CG on nearly empty nodes) and chose poorly.
pub const GP_MIN_FIT_SAMPLES: u64 = 1_000;

/// Most nodes per side of the lattice the model fits its own GP hyperparameters on.
pub const FIT_SIDE: usize = 17;

/// Why a refresh has no GP lattice to install.
#[derive(Debug, Clone, PartialEq)]
enum GpFailure {
    /// The refresh's budget stopped the solve or the fit.
    Stopped(Stop),
    /// The fit or a solve failed (the message).
    Failed(String),
}

impl std::fmt::Display for GpFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Stopped(stop) => write!(f, "stopped: {stop}"),
            Self::Failed(why) => f.write_str(why),
        }
    }
}

/// What a refresh's lattices depend on besides the statistics: a job whose key no longer
/// matches the model's but in sigma is stale.
#[derive(Debug, Clone, Copy, PartialEq)]
struct RefreshKey {
    side: usize,
    origin_px: f64,
    step_px: f64,
    bins: usize,
    sigma_px: f64,
    estimator: LiveEstimator,
    gauge: Gauge,
}

/// Where the GP hyperparameters of a job come from.
#[derive(Debug, Clone, Copy, PartialEq)]
enum HyperSource {
    /// Handed in with [`OnlineGrnn::set_gp_hyper`].
    Given(LatticeGpHyper),
    /// The model's own earlier fit, still current.
    Kept(LatticeGpHyper),
    /// Fit anew; the previous fit (if any) serves if the new one fails.
    Refit(Option<LatticeGpHyper>),
}

#[derive(Debug, Clone, PartialEq)]
struct GpInputs {
    hyper: HyperSource,
    /// Per covariate bin, the previous solution's representer weights (empty: none).
    warm: Vec<Vec<[f64; 2]>>,
}

/// A snapshot of everything a refresh reads ([`OnlineGrnn::refresh_job`]); runs anywhere.
#[derive(Debug, Clone)]
pub struct RefreshJob {
    key: RefreshKey,
    stats: Vec<NodeStats>,
    samples_learned: u64,
    gp: Option<GpInputs>,
    linear: Option<LinearInputs>,
    limit: RefreshLimit,
}

/// What the linear covariate term's fit reads
/// ([`crate::estimators::grnn::online::linear_covariates`]).
#[derive(Debug, Clone, PartialEq)]
struct LinearInputs {
    active: [bool; 3],
    moments: Vec<CovariateMoments>,
    range: CovariateRange,
    geometry: Geometry,
}

/// The GP part of a refresh's result.
#[derive(Debug, Clone, PartialEq)]
struct GpLattice {
    /// Posterior mean per node (gauge applied), indexed as the statistics.
    mean: Vec<[f64; 2]>,
    /// Per bin, the representer weights (the next warm start; empty for a bin without data).
    weights: Vec<Vec<[f64; 2]>>,
    /// Per bin, the rigid motion the gauge removed from the means.
    removed: Vec<RigidMotion>,
    /// The hyperparameters used, and the sample count to store as the model's fit (a refit).
    fitted: Option<(LatticeGpHyper, u64)>,
    hyper: LatticeGpHyper,
    /// Most CG iterations over the bins, per axis.
    iterations: [usize; 2],
}

/// The lattices a [`RefreshJob`] built, to [`OnlineGrnn::install`].
#[derive(Debug, Clone, PartialEq)]
pub struct Lattices {
    key: RefreshKey,
    lattice: Vec<[f64; 3]>,
    moments: Vec<[f64; 6]>,
    plane: Vec<[f64; 7]>,
    gauge_removed: Vec<RigidMotion>,
    samples_learned: u64,
    has_data: bool,
    gp: Option<Result<GpLattice, GpFailure>>,
    /// The linear covariate term fitted, if the model has one.
    linear: Option<LinearTerm>,
}

impl Lattices {
    /// The GP solve's failure, if this refresh had one (the message).
    pub fn gp_failure(&self) -> Option<String> {
        match &self.gp {
            Some(Err(e)) => Some(e.to_string()),
            _ => None,
        }
    }

    /// Why the refresh's budget stopped its GP part, if it did.
    pub fn stopped(&self) -> Option<Stop> {
        match &self.gp {
            Some(Err(GpFailure::Stopped(stop))) => Some(*stop),
            _ => None,
        }
    }
}

impl RefreshKey {
    /// Whether lattices built for `self` can serve a model whose key is `now`: everything but
    /// the sigma agrees.
    fn serves(&self, now: &RefreshKey) -> bool {
        RefreshKey {
            sigma_px: now.sigma_px,
            ..*self
        } == *now
    }
}

/// A refresh result built for settings the model no longer has (discarded, counted).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the refresh was built for another geometry, estimator or gauge: discarded")]
pub struct StaleRefresh;

impl RefreshJob {
    /// Build the lattices (the expensive part of a refresh): the GRNN and uncertainty sums of
    /// eq 20-21 by separable convolution, the local-linear planes or the lattice GP when that
    /// estimator is chosen; under the model's [`RefreshLimit`], from now.
    pub fn run(self) -> Lattices {
        Budget::new(&self.limit.cancel, self.limit.time).run(|| self.build())
    }

    /// With linear covariates: fit their term, then build the position map's lattices from
    /// the statistics with the term taken out
    /// ([`crate::estimators::grnn::online::linear_covariates`]).
    fn build(&self) -> Lattices {
        let Some(linear) = &self.linear else {
            return self.build_position_map();
        };
        let term = linear_covariates::fit(
            &self.stats,
            &linear.moments,
            linear.active,
            linear.range,
            linear.geometry,
            self.key.gauge == Gauge::RigidFree,
            |stats| self.pilot_map(stats),
        );
        let mut lattices = match &term {
            Some(term) => {
                let mut detrended = RefreshJob {
                    key: self.key,
                    stats: self.stats.clone(),
                    samples_learned: self.samples_learned,
                    gp: self.gp.clone(),
                    linear: None,
                    limit: self.limit.clone(),
                };
                linear_covariates::detrend(
                    &mut detrended.stats,
                    &linear.moments,
                    term,
                    linear.geometry,
                );
                detrended.build_position_map()
            }
            None => self.build_position_map(),
        };
        lattices.linear = term;
        lattices
    }

    /// The kernel taps at the job's sigma.
    fn taps(&self) -> Taps {
        let sigma = self.key.sigma_px.max(1e-9);
        let reach = ((2.0 * KERNEL_CUTOFF_EXPONENT).sqrt() * sigma / self.key.step_px).ceil();
        Taps::new(
            sigma,
            self.key.step_px,
            (reach as usize).min(self.key.side - 1),
        )
    }

    /// The GRNN (eq 20-21) at every node of `stats` at the job's sigma, `None` where no data
    /// are in reach: the position map of the linear term's backfitting.
    fn pilot_map(&self, stats: &[NodeStats]) -> Vec<Option<[f64; 2]>> {
        let area = self.key.side * self.key.side;
        let taps = self.taps();
        let mut sums = vec![[0.0; 6]; stats.len()];
        for (bin_stats, bin_sums) in stats.chunks(area).zip(sums.chunks_mut(area)) {
            convolve(
                bin_stats,
                self.key.side,
                &taps,
                moment_inputs,
                &MOMENT_CHANNELS,
                &MOMENT_TERMS,
                bin_sums,
            );
        }
        sums.iter()
            .map(|m| (m[0] > TINY_DENOMINATOR).then(|| [m[1] / m[0], m[2] / m[0]]))
            .collect()
    }

    fn build_position_map(&self) -> Lattices {
        let RefreshKey {
            side,
            origin_px,
            step_px,
            bins,
            sigma_px,
            estimator,
            gauge,
        } = self.key;
        let n = self.stats.len();
        let sigma = sigma_px.max(1e-9);
        let taps = self.taps();
        let area = side * side;
        let local_linear = estimator == LiveEstimator::LocalLinear;
        let mut sums = if local_linear {
            vec![[0.0; 12]; area]
        } else {
            Vec::new()
        };
        let mut lattice = vec![[0.0; 3]; n];
        let mut moments = vec![[0.0; 6]; n];
        let mut plane = if local_linear {
            vec![[0.0; 7]; n]
        } else {
            Vec::new()
        };
        let mut gauge_removed = vec![RigidMotion::default(); bins];
        let geometry = (side, origin_px, step_px);
        for (bin, bin_removed) in gauge_removed.iter_mut().enumerate() {
            let range = bin * area..(bin + 1) * area;
            let stats = &self.stats[range.clone()];
            let moments = &mut moments[range.clone()];
            convolve(
                stats,
                side,
                &taps,
                moment_inputs,
                &MOMENT_CHANNELS,
                &MOMENT_TERMS,
                moments,
            );
            let out = &mut lattice[range.clone()];
            for (l, m) in out.iter_mut().zip(moments.iter()) {
                *l = [m[1], m[2], m[0]];
            }
            let removed = if local_linear {
                convolve(
                    stats,
                    side,
                    &taps,
                    crate::estimators::grnn::online::ll_inputs,
                    &LL_CHANNELS,
                    &LL_TERMS,
                    &mut sums,
                );
                let fits: Vec<Option<[f64; 6]>> = sums
                    .iter()
                    .map(|m| (m[0] > TINY_DENOMINATOR).then(|| plane_fit(m, sigma)))
                    .collect();
                let removed = match gauge {
                    Gauge::Free => None,
                    Gauge::RigidFree => rigid_part_of_planes(&fits, geometry),
                };
                for (k, (slot, fit)) in plane[range].iter_mut().zip(&fits).enumerate() {
                    *slot = match fit {
                        Some(f) => {
                            let mut f = *f;
                            if let Some(g) = removed {
                                // g is linear: the plane of e - g is the plane of e minus g.
                                let (x, y) = node_position(k, geometry);
                                let at = g.at(x, y);
                                f[0] -= at[0];
                                f[2] += g.roll_rad;
                                f[3] -= at[1];
                                f[4] -= g.roll_rad;
                            }
                            let d = sums[k][0];
                            [
                                d,
                                d * f[0],
                                d * f[1],
                                d * f[2],
                                d * f[3],
                                d * f[4],
                                d * f[5],
                            ]
                        }
                        None => [0.0; 7],
                    };
                }
                removed
            } else {
                match gauge {
                    Gauge::Free => None,
                    // The Shuster-Lopes constraint (section 3.2): the map carries no rotation.
                    Gauge::RigidFree => {
                        project_lattice(out, side, origin_px, step_px, TINY_DENOMINATOR)
                    }
                }
            };
            *bin_removed = removed.unwrap_or_default();
        }
        let has_data = self.stats.iter().any(|a| a.s0 > 0.0);
        let gp = self
            .gp
            .as_ref()
            .filter(|_| has_data)
            .map(|inputs| self.solve_gp(inputs, &moments));
        Lattices {
            key: self.key,
            lattice,
            moments,
            plane,
            gauge_removed,
            samples_learned: self.samples_learned,
            has_data,
            gp,
            linear: None,
        }
    }

    /// The GP posterior mean on every bin's lattice (module doc), or why there is none.
    fn solve_gp(&self, inputs: &GpInputs, moments: &[[f64; 6]]) -> Result<GpLattice, GpFailure> {
        let RefreshKey {
            side,
            origin_px,
            step_px,
            bins,
            gauge,
            ..
        } = self.key;
        let area = side * side;
        let (hyper, fitted) = match inputs.hyper {
            HyperSource::Given(h) | HyperSource::Kept(h) => (h, None),
            HyperSource::Refit(previous) => {
                match self.fit_own_hyper() {
                    Ok(h) => (h, Some((h, self.samples_learned))),
                    Err(LatticeGpError::Stopped(stop)) => return Err(GpFailure::Stopped(stop)),
                    Err(e) => match previous {
                        Some(h) => {
                            tracing::warn!("lattice GP: hyperparameter fit failed ({e}); the previous fit serves");
                            (h, Some((h, self.samples_learned)))
                        }
                        None => return Err(GpFailure::Failed(format!("hyperparameter fit: {e}"))),
                    },
                }
            }
        };
        let mut mean = vec![[0.0; 2]; self.stats.len()];
        let mut weights = Vec::with_capacity(bins);
        let mut removed = vec![RigidMotion::default(); bins];
        let mut iterations = [0; 2];
        for (bin, bin_removed) in removed.iter_mut().enumerate() {
            let range = bin * area..(bin + 1) * area;
            let stats = &self.stats[range.clone()];
            if !stats.iter().any(|a| a.s0 > 0.0) {
                // No data in this bin: no mass either, so it takes no part in an estimate.
                weights.push(Vec::new());
                continue;
            }
            let counts: Vec<f64> = stats.iter().map(|a| a.s0).collect();
            let sums: Vec<[f64; 2]> = stats.iter().map(|a| a.e).collect();
            let warm = inputs.warm.get(bin).map(Vec::as_slice);
            let solution = posterior_mean_on_lattice(
                side,
                step_px,
                &counts,
                &sums,
                &hyper,
                DEFAULT_TOLERANCE,
                warm,
            )
            .map_err(|e| match e {
                LatticeGpError::Stopped(stop) => GpFailure::Stopped(stop),
                e => GpFailure::Failed(format!("bin {bin}: {e}")),
            })?;
            if !solution.is_converged() {
                return Err(GpFailure::Failed(format!(
                    "bin {bin}: conjugate gradients did not converge ({:?} iterations, relative residual {:?})",
                    solution.iterations, solution.residual
                )));
            }
            for (most, now) in iterations.iter_mut().zip(solution.iterations) {
                *most = (*most).max(now);
            }
            let out = &mut mean[range.clone()];
            out.copy_from_slice(&solution.mean_px);
            if gauge == Gauge::RigidFree {
                *bin_removed = project_means(out, &moments[range], (side, origin_px, step_px))
                    .unwrap_or_default();
            }
            weights.push(solution.weights);
        }
        Ok(GpLattice {
            mean,
            weights,
            removed,
            fitted,
            hyper,
            iterations,
        })
    }

    /// The model's own hyperparameters: [`fit_hyper`] on the statistics summed over the
    /// covariate bins and pooled onto a coarser lattice of at most [`FIT_SIDE`] nodes per side
    /// (each node's statistics go to the nearest coarse node), with the noise from
    /// [`noise_from_spread`] on the full lattice where enough nodes are well populated, else
    /// chosen by the coarse likelihood. The coarse lattice makes a fit about `(side / FIT_SIDE)^3`
    /// times cheaper (at 8 px on 512 px, a fit on the full lattice took tens of seconds with
    /// scattered counts) and better populated; it moves each share of a sample by up to half a
    /// coarse step, which adds the map's own variation there to the apparent noise (the fitted
    /// noise errs large, the mean then smooths a little more). Length scales much longer than
    /// the coarse step (the regime the lattice GP is for) are unaffected.
    fn fit_own_hyper(&self) -> Result<LatticeGpHyper, LatticeGpError> {
        let side = self.key.side;
        let area = side * side;
        let mut counts = vec![0.0; area];
        let mut sums = vec![[0.0; 2]; area];
        let mut squares = vec![[0.0; 2]; area];
        for (k, a) in self.stats.iter().enumerate() {
            let i = k % area;
            counts[i] += a.s0;
            for axis in 0..2 {
                sums[i][axis] += a.e[axis];
                squares[i][axis] += a.q[axis];
            }
        }
        let noise = noise_from_spread(&counts, &sums, &squares);
        let factor = (side - 1).div_ceil(FIT_SIDE - 1).max(1);
        let coarse_side = (side - 1).div_ceil(factor) + 1;
        let coarse_step = self.key.step_px * factor as f64;
        let nearest = |i: usize| ((i + factor / 2) / factor).min(coarse_side - 1);
        let mut coarse_counts = vec![0.0; coarse_side * coarse_side];
        let mut coarse_sums = vec![[0.0; 2]; coarse_side * coarse_side];
        for k in 0..area {
            let c = nearest(k / side) * coarse_side + nearest(k % side);
            coarse_counts[c] += counts[k];
            coarse_sums[c][0] += sums[k][0];
            coarse_sums[c][1] += sums[k][1];
        }
        fit_hyper(
            coarse_side,
            coarse_step,
            &coarse_counts,
            &coarse_sums,
            noise,
        )
        .map(|f| f.hyper)
    }
}

/// Subtract the rigid motion of the node means (equal weight per node with kernel mass in
/// reach, as [`project_lattice`] fits the GRNN lattice) from every node; the motion removed.
fn project_means(
    mean: &mut [[f64; 2]],
    moments: &[[f64; 6]],
    geometry: (usize, f64, f64),
) -> Option<RigidMotion> {
    let mut fit = RigidFit::new();
    for (k, (m, mass)) in mean.iter().zip(moments).enumerate() {
        if mass[0] > TINY_DENOMINATOR {
            let (x, y) = node_position(k, geometry);
            fit.add(x, y, *m, 1.0);
        }
    }
    let motion = fit.solve()?;
    for (k, m) in mean.iter_mut().enumerate() {
        let (x, y) = node_position(k, geometry);
        let g = motion.at(x, y);
        m[0] -= g[0];
        m[1] -= g[1];
    }
    Some(motion)
}

impl OnlineGrnn {
    fn refresh_key(&self) -> RefreshKey {
        RefreshKey {
            side: self.side,
            origin_px: self.origin_px,
            step_px: self.step_px,
            bins: self.bins,
            sigma_px: self.sigma_px,
            estimator: self.estimator,
            gauge: self.gauge,
        }
    }

    fn gp_inputs(&self) -> Option<GpInputs> {
        let waiting = self.gp_hyper.is_none()
            && self.gp_fitted.is_none()
            && self.samples_learned < GP_MIN_FIT_SAMPLES;
        (self.estimator == LiveEstimator::LatticeGp && !waiting).then(|| {
            let hyper = match (self.gp_hyper, self.gp_fitted) {
                (Some(h), _) => HyperSource::Given(h),
                (None, Some((h, at)))
                    if self.samples_learned < at.max(1).saturating_mul(GP_REFIT_FACTOR) =>
                {
                    HyperSource::Kept(h)
                }
                (None, fitted) => HyperSource::Refit(fitted.map(|f| f.0)),
            };
            GpInputs {
                hyper,
                warm: self.gp_weights.clone(),
            }
        })
    }

    /// A snapshot of the statistics and settings for a refresh ([`RefreshJob::run`] builds the
    /// lattices anywhere, [`Self::install`] puts them in place).
    pub fn refresh_job(&self) -> RefreshJob {
        RefreshJob {
            key: self.refresh_key(),
            stats: self.stats.clone(),
            samples_learned: self.samples_learned,
            gp: self.gp_inputs(),
            linear: self.linear_inputs(),
            limit: self.refresh_limit.clone(),
        }
    }

    /// Bound every refresh from now on, on the caller's thread or in a job: `cancel` stops it
    /// early, and it may take `time` (its GP part is then stopped: [`Lattices::stopped`]).
    pub fn set_refresh_limit(&mut self, limit: RefreshLimit) {
        self.refresh_limit = limit;
    }

    /// The bound every refresh runs under.
    pub fn refresh_limit(&self) -> &RefreshLimit {
        &self.refresh_limit
    }

    fn linear_inputs(&self) -> Option<LinearInputs> {
        (!self.linear_moments.is_empty()).then(|| LinearInputs {
            active: self.config.linear_covariates,
            moments: self.linear_moments.clone(),
            range: self.linear_range,
            geometry: Geometry {
                side: self.side,
                origin_px: self.origin_px,
                step_px: self.step_px,
                centre_px: 0.0,
                half_px: self.config.detector.half_extent_px(),
            },
        })
    }

    /// Rebuild the lattices from the node statistics at the current sigma, for the current
    /// estimator, now: [`Self::refresh_job`], [`RefreshJob::run`] and [`Self::install`] in a
    /// row (without copying the statistics). The GRNN and uncertainty sums always (separable
    /// Gaussian convolutions along x, then y, per covariate bin); the local-linear sums (about
    /// four times the work) or the lattice GP while that estimator is chosen.
    pub fn refresh(&mut self) {
        let job = RefreshJob {
            key: self.refresh_key(),
            stats: std::mem::take(&mut self.stats),
            samples_learned: self.samples_learned,
            gp: self.gp_inputs(),
            linear: self.linear_inputs(),
            limit: self.refresh_limit.clone(),
        };
        let lattices = Budget::new(&job.limit.cancel, job.limit.time).run(|| job.build());
        self.stats = job.stats;
        // Built from the model as it is: it cannot be stale.
        let installed = self.install(lattices);
        debug_assert!(installed.is_ok());
    }

    /// Put a refresh's lattices in place, unless they were built for another geometry,
    /// estimator or gauge ([`StaleRefresh`], counted); lattices for an earlier sigma are put in
    /// place and a refresh at the current one stays requested. A failed GP solve is counted and logged
    /// and the last good GP lattice keeps serving (before the first, the GRNN lattice of this
    /// refresh serves, and [`Self::lattice_estimator`] says `grnn`).
    pub fn install(&mut self, lattices: Lattices) -> Result<(), StaleRefresh> {
        let now = self.refresh_key();
        if !lattices.key.serves(&now) || lattices.lattice.len() != self.stats.len() {
            self.refresh_counters.discarded += 1;
            return Err(StaleRefresh);
        }
        let key = lattices.key;
        let for_old_sigma = key.sigma_px != now.sigma_px;
        self.refresh_counters.installed_for_old_sigma += u64::from(for_old_sigma);
        let Lattices {
            lattice,
            moments,
            plane,
            gauge_removed,
            samples_learned,
            has_data,
            gp,
            linear,
            ..
        } = lattices;
        if let Some(term) = &linear {
            if samples_learned >= self.linear_logged_at.max(1).saturating_mul(2) {
                self.linear_logged_at = samples_learned;
                tracing::info!("{} (at {samples_learned} samples)", term.describe());
            }
        }
        let previous_linear = std::mem::replace(&mut self.linear_term, linear);
        self.lattice = lattice;
        self.moments = moments;
        self.plane = plane;
        self.lattice_sigma_px = key.sigma_px;
        self.learned_at_refresh = samples_learned;
        self.lattice_has_data = has_data;
        // Still wanted after lattices for an earlier sigma: those at the current one.
        self.refresh_requested = for_old_sigma;
        self.refresh_counters.installed += 1;
        self.update_shrink_auto_n0();
        match gp {
            None => {
                self.gp_mean = Vec::new();
                self.gauge_removed = gauge_removed;
                // The lattice GP waiting for its first hyperparameter fit: the GRNN serves.
                self.lattice_estimator = match key.estimator {
                    LiveEstimator::LatticeGp => LiveEstimator::Grnn,
                    e => e,
                };
                self.refresh_counters.gp_hyper = None;
            }
            Some(Ok(gp)) => {
                self.gp_mean = gp.mean;
                self.gp_weights = gp.weights;
                self.gauge_removed = gp.removed;
                if let Some(fitted) = gp.fitted {
                    self.gp_fitted = Some(fitted);
                    self.refresh_counters.gp_refits += 1;
                    tracing::info!(
                        "lattice GP: hyperparameters fitted at {} samples: length {:.1} px, signal {:.2e}/{:.2e} px^2, noise {:.2e}/{:.2e} px^2 (to fix them: [model] gp_length_px = {:.1}, gp_signal_var_px2 = [{:.3e}, {:.3e}], gp_noise_var_px2 = [{:.3e}, {:.3e}])",
                        fitted.1,
                        fitted.0.length_px,
                        fitted.0.signal_var_px2[0],
                        fitted.0.signal_var_px2[1],
                        fitted.0.noise_var_px2[0],
                        fitted.0.noise_var_px2[1],
                        fitted.0.length_px,
                        fitted.0.signal_var_px2[0],
                        fitted.0.signal_var_px2[1],
                        fitted.0.noise_var_px2[0],
                        fitted.0.noise_var_px2[1]
                    );
                }
                self.lattice_estimator = LiveEstimator::LatticeGp;
                self.refresh_counters.gp_solves += 1;
                self.refresh_counters.gp_last_iterations = gp.iterations;
                self.refresh_counters.gp_hyper = Some(gp.hyper);
            }
            Some(Err(e)) => {
                match e {
                    GpFailure::Stopped(_) => self.refresh_counters.gp_stopped += 1,
                    GpFailure::Failed(_) => self.refresh_counters.gp_failures += 1,
                }
                let keep = self.lattice_estimator == LiveEstimator::LatticeGp
                    && self.gp_mean.len() == self.stats.len();
                let serves = if keep {
                    "the last good GP lattice keeps serving"
                } else {
                    "the GRNN lattice serves until a GP solve succeeds"
                };
                match e {
                    GpFailure::Stopped(stop) => tracing::warn!(
                        "lattice GP {stop} ({} stopped so far): {serves}",
                        self.refresh_counters.gp_stopped
                    ),
                    GpFailure::Failed(why) => {
                        tracing::warn!("lattice GP solve failed ({why}): {serves}")
                    }
                }
                if keep {
                    // The kept GP lattice was solved with the outputs less the term of its
                    // own refresh: that term stays with it.
                    self.linear_term = previous_linear;
                } else {
                    self.gp_mean = Vec::new();
                    self.gauge_removed = gauge_removed;
                    self.lattice_estimator = LiveEstimator::Grnn;
                    self.refresh_counters.gp_hyper = None;
                }
            }
        }
        Ok(())
    }

    /// Ask for a refresh without doing it: the daemon's background refresher starts one at its
    /// next turn ([`Self::refresh_requested`]); any installed refresh clears the request. For a
    /// caller on the event loop that changed sigma or the estimator.
    pub fn request_refresh(&mut self) {
        self.refresh_requested = true;
    }

    /// Whether [`Self::request_refresh`] was called since the last installed refresh.
    pub fn refresh_requested(&self) -> bool {
        self.refresh_requested
    }

    /// How the refreshes went.
    pub fn refresh_counters(&self) -> RefreshCounters {
        self.refresh_counters
    }

    /// The GP posterior mean at a query: per covariate bin the bilinear interpolation of the
    /// node means, blended across bins by the covariate weight times the bin's kernel mass at
    /// the query (the GRNN denominator of eq 20, interpolated the same way). `None` where no
    /// mass is in reach.
    pub(super) fn gp_estimate(
        &self,
        x_px: f64,
        y_px: f64,
        p: &crate::measurement::covariates::Covariates,
    ) -> Option<[f64; 2]> {
        let (ix, tx) = self.spatial_locate(x_px);
        let (iy, ty) = self.spatial_locate(y_px);
        let side = self.side;
        let area = side * side;
        let corners = [
            (0, (1.0 - tx) * (1.0 - ty)),
            (1, tx * (1.0 - ty)),
            (side, (1.0 - tx) * ty),
            (side + 1, tx * ty),
        ];
        let mut total = [0.0; 2];
        let mut weight = 0.0;
        for bin in 0..self.bins {
            let base = bin * area + iy * side + ix;
            let (mut m, mut mass) = ([0.0; 2], 0.0);
            for (offset, w) in corners {
                let node = &self.gp_mean[base + offset];
                m[0] += w * node[0];
                m[1] += w * node[1];
                mass += w * self.moments[base + offset][0];
            }
            if self.bins == 1 {
                return (mass > TINY_DENOMINATOR).then_some(m);
            }
            let wc = self.bin_weight(bin, p) * mass;
            total[0] += wc * m[0];
            total[1] += wc * m[1];
            weight += wc;
        }
        (weight > TINY_DENOMINATOR).then(|| [total[0] / weight, total[1] / weight])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::grnn::online::{LearnOutcome, OnlineGrnnConfig};
    use crate::estimators::interface::ErrorEstimator;
    use crate::estimators::interface::Sample;
    use crate::measurement::covariates::Covariates;
    use crate::measurement::detector::Detector;
    use crate::support::rng::SimRng;
    use nalgebra::{DMatrix, DVector};

    fn coarse_model(estimator: LiveEstimator) -> OnlineGrnn {
        let config = OnlineGrnnConfig {
            max_grid_step_px: 32.0,
            ..OnlineGrnnConfig::new(Detector::default())
        };
        let mut m = OnlineGrnn::new(config, 40.0).unwrap();
        m.set_estimator(estimator);
        m
    }

    fn truth(x: f64, y: f64) -> [f64; 2] {
        [
            0.1 * (x / 90.0).sin() * (y / 150.0).cos(),
            0.05 * (y / 70.0).sin() + 0.02,
        ]
    }

    /// Noisy samples of `truth`, each exactly at a random node of `m`'s lattice.
    fn samples_at_nodes(m: &OnlineGrnn, n: usize, seed: u64) -> Vec<Sample> {
        let (side, origin, step, _) = m.lattice_geometry();
        let mut rng = SimRng::new(seed);
        (0..n)
            .map(|_| {
                let ix = rng.below(side as u64) as f64;
                let iy = rng.below(side as u64) as f64;
                let (x, y) = (origin + ix * step, origin + iy * step);
                let t = truth(x, y);
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: [
                        t[0] + 0.02 * rng.uniform_in(-1.7, 1.7),
                        t[1] + 0.02 * rng.uniform_in(-1.7, 1.7),
                    ],
                }
            })
            .collect()
    }

    const HYPER: LatticeGpHyper = LatticeGpHyper {
        length_px: 90.0,
        signal_var_px2: [4e-3, 2e-3],
        noise_var_px2: [4e-4, 3e-4],
    };

    /// The oracle: the exact GP posterior mean (R&W eq 2.25) on the raw samples by a dense
    /// Cholesky, with the constant prior mean the lattice GP takes (the sample mean).
    fn dense_gp(samples: &[Sample], hyper: &LatticeGpHyper, x: f64, y: f64) -> [f64; 2] {
        let n = samples.len();
        let k = |a: (f64, f64), b: (f64, f64), s: f64| {
            s * (-((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2))
                / (2.0 * hyper.length_px * hyper.length_px))
                .exp()
        };
        let at = |i: usize| (samples[i].x_meas_px, samples[i].y_meas_px);
        [0, 1].map(|axis| {
            let s = hyper.signal_var_px2[axis];
            let mut a = DMatrix::from_fn(n, n, |i, j| k(at(i), at(j), s));
            for i in 0..n {
                a[(i, i)] += hyper.noise_var_px2[axis];
            }
            let mu = samples.iter().map(|p| p.error_px[axis]).sum::<f64>() / n as f64;
            let r = DVector::from_fn(n, |i, _| samples[i].error_px[axis] - mu);
            let alpha = a.cholesky().unwrap().solve(&r);
            mu + (0..n).map(|i| k((x, y), at(i), s) * alpha[i]).sum::<f64>()
        })
    }

    #[test]
    fn live_gp_at_the_nodes_equals_the_dense_exact_gp_on_samples_at_the_nodes() {
        let mut m = coarse_model(LiveEstimator::LatticeGp);
        let data = samples_at_nodes(&m, 400, 7);
        for s in &data {
            assert_eq!(m.learn(s), LearnOutcome::Learned);
        }
        m.set_gp_hyper(Some(HYPER));
        m.refresh();
        assert_eq!(m.lattice_estimator(), LiveEstimator::LatticeGp);
        assert_eq!(m.refresh_counters().gp_solves, 1);
        let (side, origin, step, _) = m.lattice_geometry();
        let p = Covariates::default();
        let mut worst: f64 = 0.0;
        for iy in 0..side {
            for ix in 0..side {
                let (x, y) = (origin + ix as f64 * step, origin + iy as f64 * step);
                let want = dense_gp(&data, &HYPER, x, y);
                let got = m.estimate(x, y, &p).unwrap();
                worst = worst.max((want[0] - got[0]).abs().max((want[1] - got[1]).abs()));
            }
        }
        // CG to a relative residual of 1e-8 on a 0.1 px map.
        assert!(worst < 1e-6, "worst difference {worst} px");
        // Between nodes: the bilinear interpolation of the four node means.
        let (x, y) = (origin + 2.25 * step, origin + 5.5 * step);
        let corner = |i: f64, j: f64| dense_gp(&data, &HYPER, origin + i * step, origin + j * step);
        let (a, b, c, d) = (
            corner(2.0, 5.0),
            corner(3.0, 5.0),
            corner(2.0, 6.0),
            corner(3.0, 6.0),
        );
        let got = m.estimate(x, y, &p).unwrap();
        for k in 0..2 {
            let want = 0.5 * (0.75 * a[k] + 0.25 * b[k]) + 0.5 * (0.75 * c[k] + 0.25 * d[k]);
            assert!(
                (got[k] - want).abs() < 1e-6,
                "axis {k}: {} vs {want}",
                got[k]
            );
        }
    }

    fn random_samples(n: usize, seed: u64) -> Vec<Sample> {
        let mut rng = SimRng::new(seed);
        (0..n)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                let t = truth(x, y);
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: [
                        t[0] + 0.02 * rng.uniform_in(-1.7, 1.7),
                        t[1] + 0.02 * rng.uniform_in(-1.7, 1.7),
                    ],
                }
            })
            .collect()
    }

    fn bits_on_a_grid(m: &OnlineGrnn) -> Vec<u64> {
        let p = Covariates::default();
        let mut out = Vec::new();
        for i in 0..=40 {
            for j in 0..=40 {
                let (x, y) = (-255.0 + 12.7 * i as f64, -255.5 + 12.75 * j as f64);
                let e = m.estimate(x, y, &p).unwrap();
                out.extend(e.map(f64::to_bits));
                let u = m.uncertainty(x, y, &p).unwrap();
                out.push(u.n_eff.to_bits());
            }
        }
        out
    }

    #[test]
    fn a_background_refresh_equals_the_synchronous_one_bit_for_bit() {
        for estimator in [
            LiveEstimator::Grnn,
            LiveEstimator::LocalLinear,
            LiveEstimator::LatticeGp,
        ] {
            let mut sync =
                OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 20.0).unwrap();
            sync.set_estimator(estimator);
            sync.set_gauge(Gauge::RigidFree);
            let mut background = sync.clone();
            let data = random_samples(6000, 3);
            // Two rounds: the second GP solve starts warm from the first one's weights.
            for half in data.chunks(3000) {
                for s in half {
                    sync.learn(s);
                    background.learn(s);
                }
                sync.refresh();
                let job = background.refresh_job();
                let lattices = std::thread::spawn(move || job.run()).join().unwrap();
                assert_eq!(lattices.gp_failure(), None);
                background.install(lattices).unwrap();
                assert_eq!(
                    bits_on_a_grid(&sync),
                    bits_on_a_grid(&background),
                    "{estimator:?}"
                );
                assert_eq!(background.pending_samples(), 0);
            }
            assert_eq!(sync.lattice_estimator(), estimator);
            assert_eq!(background.refresh_counters(), sync.refresh_counters());
        }
    }

    #[test]
    fn a_job_for_another_layout_is_discarded_and_one_for_an_earlier_sigma_serves() {
        let mut m = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 20.0).unwrap();
        for s in &random_samples(2000, 4) {
            m.learn(s);
        }
        m.refresh();
        let before = bits_on_a_grid(&m);
        for change in 0..2 {
            let job = m.refresh_job();
            match change {
                0 => m.set_estimator(LiveEstimator::LatticeGp),
                _ => m.set_gauge(Gauge::RigidFree),
            }
            assert_eq!(m.install(job.run()), Err(StaleRefresh));
            assert_eq!(bits_on_a_grid(&m), before);
        }
        assert_eq!(m.refresh_counters().discarded, 2);
        // A job for an earlier sigma serves (it says which sigma), and the refresh at the new
        // sigma is still wanted.
        m.set_gauge(Gauge::Free);
        m.set_estimator(LiveEstimator::Grnn);
        m.refresh();
        let job = m.refresh_job();
        m.set_sigma_px(25.0);
        m.install(job.run()).unwrap();
        assert_eq!(m.lattice_sigma_px(), 20.0);
        assert!(m.refresh_requested());
        assert_eq!(m.refresh_counters().installed_for_old_sigma, 1);
        m.refresh();
        assert_eq!((m.lattice_sigma_px(), m.refresh_requested()), (25.0, false));
        m.set_estimator(LiveEstimator::LatticeGp);
        // Samples learned while a job runs stay pending for the next one.
        let job = m.refresh_job();
        for s in &random_samples(10, 5) {
            m.learn(s);
        }
        m.install(job.run()).unwrap();
        assert_eq!(m.pending_samples(), 10);
        assert_eq!(m.lattice_estimator(), LiveEstimator::LatticeGp);
    }

    #[test]
    fn a_failed_gp_solve_is_counted_and_never_served() {
        let data = random_samples(3000, 6);
        let mut grnn = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 20.0).unwrap();
        for s in &data {
            grnn.learn(s);
        }
        grnn.refresh();
        let mut m = grnn.clone();
        m.set_estimator(LiveEstimator::LatticeGp);
        // A noise-to-signal ratio of 1e-30 on scattered counts: CG cannot reach 1e-8.
        let hopeless = LatticeGpHyper {
            length_px: 200.0,
            signal_var_px2: [1.0; 2],
            noise_var_px2: [1e-30; 2],
        };
        m.set_gp_hyper(Some(hopeless));
        m.refresh();
        assert_eq!(m.refresh_counters().gp_failures, 1);
        // Before any good GP lattice: the GRNN lattice of the same refresh serves, and says so.
        assert_eq!(m.lattice_estimator(), LiveEstimator::Grnn);
        assert_eq!(bits_on_a_grid(&m), bits_on_a_grid(&grnn));
        m.set_gp_hyper(Some(HYPER));
        m.refresh();
        assert_eq!(m.lattice_estimator(), LiveEstimator::LatticeGp);
        let good = bits_on_a_grid(&m);
        assert_ne!(good, bits_on_a_grid(&grnn));
        // After one: the last good GP lattice keeps serving.
        m.set_gp_hyper(Some(hopeless));
        m.refresh();
        assert_eq!(m.refresh_counters().gp_failures, 2);
        assert_eq!(m.lattice_estimator(), LiveEstimator::LatticeGp);
        assert_eq!(bits_on_a_grid(&m), good);
    }

    #[test]
    fn the_model_fits_its_own_hyperparameters_at_start_and_when_the_samples_double() {
        let mut m = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 20.0).unwrap();
        m.set_estimator(LiveEstimator::LatticeGp);
        let data = random_samples(9000, 8);
        for (i, s) in data.iter().enumerate() {
            m.learn(s);
            if (i + 1) % 1000 == 0 {
                m.refresh();
            }
        }
        let c = m.refresh_counters();
        // Fits at 1000, 2000, 4000 and 8000 samples; 9 solves.
        assert_eq!((c.gp_refits, c.gp_solves, c.gp_failures), (4, 9, 0));
        let h = c.gp_hyper.unwrap();
        assert!(h.is_valid() && h.length_px > 16.0, "{h:?}");
        // Against the truth, edge to edge: better than the GRNN of the same statistics.
        let mut grnn = m.clone();
        grnn.set_estimator(LiveEstimator::Grnn);
        grnn.refresh();
        let p = Covariates::default();
        let rms = |model: &OnlineGrnn| {
            let mut sum = 0.0;
            let mut count = 0.0;
            for i in 0..=50 {
                for j in 0..=50 {
                    let (x, y) = (-250.0 + 10.0 * i as f64, -250.0 + 10.0 * j as f64);
                    let (e, t) = (model.estimate(x, y, &p).unwrap(), truth(x, y));
                    sum += (e[0] - t[0]).powi(2) + (e[1] - t[1]).powi(2);
                    count += 2.0;
                }
            }
            (sum / count).sqrt()
        };
        let (gp, kernel) = (rms(&m), rms(&grnn));
        assert!(
            gp < 0.8 * kernel,
            "lattice GP {gp:.5} px vs GRNN {kernel:.5} px"
        );
    }
}
