//! The sigma tuner: sigma (fixed, the eq 19 schedule or leave-one-out) and, with
//! `model.estimator = auto`, the served estimator, chosen on a reservoir of learned samples.

use crate::config::settings::InputSource;

use crate::config::settings::Settings;

use crate::config::model::SigmaMode;
use crate::daemon::ranking::{Ranking, SwitchRule, CANDIDATES};
use crate::estimators::covariate_scales::LiveScaleSearch;
use crate::estimators::grnn::online::refresh_status::RefreshLimit;
use crate::estimators::grnn::online::EstimatorMode;
use crate::estimators::grnn::online::LiveEstimator;
use crate::estimators::grnn::online::OnlineGrnn;
use crate::estimators::grnn::sigma::{scheduled_sigma, CvPoint};
use crate::estimators::interface::Sample;
use crate::support::budget::{self, Budget, Stop};
use crate::support::rng::SimRng;

/// Chooses sigma as samples accumulate: fixed, the eq 19 schedule, or leave-one-out on a
/// reservoir of learned samples, scaled to the number learned; and, with `model.estimator =
/// auto`, the estimator the live model serves, ranked on the same reservoir ([`ranking`]).
pub(super) struct SigmaTuner {
    pub(super) mode: SigmaMode,
    pub(super) estimator_mode: EstimatorMode,
    /// When `auto` switches estimator (`model.estimator_switch_z`, `model.estimator_margin`).
    pub(super) rule: SwitchRule,
    pub(super) reservoir: Vec<Sample>,
    /// The exposure each reservoir sample came from (counted by [`SigmaTuner::observe`]).
    pub(super) reservoir_exposures: Vec<u64>,
    pub(super) seen: u64,
    pub(super) exposures_seen: u64,
    pub(super) rng: SimRng,
    pub(super) next_search_at: u64,
    pub(super) every: u64,
    pub(super) search: Option<std::thread::JoinHandle<(Ranking, Option<Stop>)>>,
    /// The running search's ranking so far, sent after each candidate is scored: the served
    /// estimator's sigma source first, so the sigma follows as soon as with a fixed estimator,
    /// then the cheapest (the lattice GP), so a switch does not wait for the dearest (the
    /// local-linear search).
    pub(super) partial: Option<std::sync::mpsc::Receiver<Ranking>>,
    /// The reservoir point the sigma last followed from the running search's partial rankings.
    pub(super) followed: Option<CvPoint>,
    pub(super) floor_px: f64,
    pub(super) sigma0_px: f64,
    pub(super) n0: f64,
    pub(super) q: f64,
    /// `auto` covariate scales, chosen on the reservoir ([`crate::estimators::covariate_scales`]).
    pub(super) scales: crate::estimators::covariate_scales::LiveScaleSearch,
    /// A replay rebuilds the model's estimate in step when sigma or the estimator changes (its
    /// output does not depend on thread timing); a live link asks the background refresh for
    /// it, so the event loop never runs a refresh (a switch to the lattice GP fits its
    /// hyperparameters: one to three seconds).
    pub(super) refresh_in_step: bool,
    /// What bounds each search ([`crate::support::budget`]); the daemon's cancellation flag stops
    /// them.
    pub(super) jobs: RefreshLimit,
    /// Searches stopped by their budget or cancelled (their rankings were not used).
    pub(super) cancelled_searches: u64,
}

/// What the tuner wants changed on the model.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Change {
    pub(super) sigma_px: Option<f64>,
    pub(super) estimator: Option<LiveEstimator>,
}

pub(super) const RESERVOIR: usize = 4_000;

impl SigmaTuner {
    pub(super) fn new(settings: &Settings, grid_step_px: f64) -> Self {
        let m = &settings.model_file;
        Self {
            mode: settings.sigma,
            estimator_mode: settings.estimator,
            rule: SwitchRule {
                z: m.estimator_switch_z,
                margin: m.estimator_margin,
            },
            reservoir: Vec::with_capacity(RESERVOIR),
            reservoir_exposures: Vec::with_capacity(RESERVOIR),
            seen: 0,
            exposures_seen: 0,
            rng: SimRng::new(0x5167),
            next_search_at: m.cv_every_samples.min(1_500),
            every: m.cv_every_samples,
            search: None,
            partial: None,
            followed: None,
            floor_px: m.sigma_floor_steps * grid_step_px,
            sigma0_px: m.sigma_initial_px,
            n0: m.schedule_n0,
            q: m.schedule_q,
            scales: LiveScaleSearch::new(m.auto_scales(), m.cv_every_samples),
            refresh_in_step: matches!(settings.input, InputSource::Replay { .. }),
            jobs: RefreshLimit::default(),
            cancelled_searches: 0,
        }
    }

    /// After resuming a model that has learned `samples_learned` samples: its sigma, estimator
    /// and scales were chosen on far more samples than a reservoir just started holds, so the
    /// next searches wait for `model.cv_every_samples` new ones (not the first 200).
    pub(super) fn resumed(&mut self, samples_learned: u64) {
        if samples_learned > 0 {
            self.next_search_at = samples_learned.saturating_add(self.every);
            self.scales.resumed(samples_learned);
        }
    }

    /// Bound every search from now on (the sigma and estimator search, the covariate scales).
    pub(super) fn set_limit(&mut self, limit: RefreshLimit) {
        self.scales.limit = limit.clone();
        self.jobs = limit;
    }

    pub(super) fn initial(&self, samples_learned: u64, dimension: usize) -> f64 {
        match self.mode {
            SigmaMode::Fixed(s) => s,
            SigmaMode::Schedule => {
                scheduled_sigma(self.sigma0_px, self.n0, self.q, dimension, samples_learned)
                    .max(self.floor_px)
            }
            SigmaMode::Auto => self.sigma0_px,
        }
    }

    /// Reservoir sampling (Vitter's algorithm R) of every learned sample; `samples` are one
    /// exposure's.
    pub(super) fn observe(&mut self, samples: &[Sample]) {
        if samples.is_empty() {
            return;
        }
        let exposure = self.exposures_seen;
        self.exposures_seen += 1;
        for s in samples {
            self.seen += 1;
            if self.reservoir.len() < RESERVOIR {
                self.reservoir.push(*s);
                self.reservoir_exposures.push(exposure);
            } else {
                let j = self.rng.below(self.seen) as usize;
                if let (Some(slot), Some(e)) = (
                    self.reservoir.get_mut(j),
                    self.reservoir_exposures.get_mut(j),
                ) {
                    *slot = *s;
                    *e = exposure;
                }
            }
        }
    }

    /// Move the model to the sigma and estimator the rules want now, if they changed, and
    /// rebuild its estimate (in step in a replay, else by the background refresh).
    pub(super) fn apply(&mut self, model: &mut OnlineGrnn) {
        self.scales.poll(model, &self.reservoir, self.floor_px);
        let change = self.update(model);
        if let Some(sigma) = change.sigma_px {
            match self.mode {
                SigmaMode::Auto => tracing::info!(
                    "sigma {:.2} -> {sigma:.2} px (leave-one-out on {} reservoir samples)",
                    model.sigma_px(),
                    self.reservoir.len()
                ),
                _ => tracing::debug!(
                    "sigma {:.2} -> {sigma:.2} px (eq 19 schedule)",
                    model.sigma_px()
                ),
            }
            model.set_sigma_px(sigma);
        }
        if let Some(estimator) = change.estimator {
            model.set_estimator(estimator);
        }
        if change.sigma_px.is_some() || change.estimator.is_some() {
            if self.refresh_in_step {
                model.refresh();
            } else {
                model.request_refresh();
            }
        }
    }

    /// Whether a background leave-one-out search is wanted at all.
    pub(super) fn searches(&self) -> bool {
        self.mode == SigmaMode::Auto || self.estimator_mode == EstimatorMode::Auto
    }

    /// Take a ranking (partial while the search runs, `finished` at its end) into `change`:
    /// under `auto` the estimator it chooses (logged when it switches, and at the end of every
    /// search), and the sigma of the estimator then served (from a partial ranking only when
    /// its point is new).
    pub(super) fn consider(
        &mut self,
        ranking: &Ranking,
        finished: bool,
        model: &OnlineGrnn,
        change: &mut Change,
    ) {
        let current = change.estimator.unwrap_or(model.estimator());
        let chosen = match self.estimator_mode {
            EstimatorMode::Fixed(e) => e,
            // A partial ranking decides only once the current estimator is scored in it.
            EstimatorMode::Auto if finished || ranking.of(current).is_some() => {
                ranking.choose(current, self.rule)
            }
            EstimatorMode::Auto => current,
        };
        if self.estimator_mode == EstimatorMode::Auto && (finished || chosen != current) {
            let verdict = if chosen == current {
                "keeps"
            } else {
                "switches to"
            };
            tracing::info!(
                "estimator: cross-validated on {} reservoir samples: {}; {verdict} {} (switch at z >= {:.1}, margin {:.0}%)",
                ranking.samples,
                ranking.describe(current),
                chosen.name(),
                self.rule.z,
                100.0 * self.rule.margin
            );
        }
        if chosen != model.estimator() {
            change.estimator = Some(chosen);
        } else {
            change.estimator = None;
        }
        let point = ranking.sigma_point(chosen);
        if finished || point != self.followed {
            self.followed = if finished { None } else { point };
            if let Some(s) = point.and_then(|best| self.sigma_for(best, model)) {
                change.sigma_px = Some(s);
            }
        }
    }

    /// The sigma and estimator to use now, where they changed.
    pub(super) fn update(&mut self, model: &OnlineGrnn) -> Change {
        let n = model.samples_learned();
        let dimension = model.config().scale.dimension();
        let mut change = Change::default();
        if self.mode == SigmaMode::Schedule {
            let s = self.initial(n, dimension);
            change.sigma_px = ((s - model.sigma_px()).abs() > 1e-9).then_some(s);
        }
        if !self.searches() {
            return change;
        }
        let partial: Vec<Ranking> = self
            .partial
            .as_ref()
            .map(|rx| rx.try_iter().collect())
            .unwrap_or_default();
        for ranking in &partial {
            self.consider(ranking, false, model, &mut change);
        }
        if let Some(handle) = &self.search {
            if !handle.is_finished() {
                return change;
            }
        }
        if let Some(handle) = self.search.take() {
            self.partial = None;
            self.followed = None;
            // Finished: joining does not block.
            match handle.join() {
                Ok((_, Some(stop))) => {
                    self.cancelled_searches += 1;
                    tracing::warn!(
                        "sigma and estimator search {stop}: the served sigma and estimator are kept ({} searches stopped)",
                        self.cancelled_searches
                    );
                    return change;
                }
                Ok((ranking, None)) => {
                    self.consider(&ranking, true, model, &mut change);
                    return change;
                }
                Err(_) => tracing::error!("sigma and estimator search: the thread panicked"),
            }
        }
        if n >= self.next_search_at && self.reservoir.len() >= 200 {
            self.next_search_at = n + self.every;
            // Ranked on what the position map has to explain: the linear covariate term (if
            // any) taken out.
            let reservoir = crate::daemon::ranking::Reservoir {
                samples: self
                    .reservoir
                    .iter()
                    .map(|s| model.without_linear_term(s))
                    .collect(),
                exposures: self.reservoir_exposures.clone(),
            };
            let scale = model.config().scale;
            let floor = self.floor_px.max(2.0);
            // Which candidates need a search: every one under `auto`, else the configured one
            // (the GRNN for the lattice GP's sigma).
            let wanted = |e: LiveEstimator| match self.estimator_mode {
                EstimatorMode::Auto => true,
                EstimatorMode::Fixed(LiveEstimator::LatticeGp) => e == LiveEstimator::Grnn,
                EstimatorMode::Fixed(fixed) => e == fixed,
            };
            // The one the served estimator's sigma follows first, then the lattice GP (cheap),
            // then the rest.
            let sigma_source = match model.estimator() {
                LiveEstimator::LatticeGp => LiveEstimator::Grnn,
                e => e,
            };
            let mut order = vec![sigma_source];
            for e in [LiveEstimator::LatticeGp].into_iter().chain(CANDIDATES) {
                if !order.contains(&e) {
                    order.push(e);
                }
            }
            order.retain(|e| wanted(*e));
            let geometry = (model.config().detector, model.grid_step_px());
            let gp_hyper = model.gp_hyper();
            let (tx, rx) = std::sync::mpsc::channel();
            let budget = Budget::new(&self.jobs.cancel, self.jobs.time);
            let spawned = std::thread::Builder::new()
                .name("sigma-search".into())
                .spawn(move || {
                    lower_thread_priority();
                    budget.run(|| {
                        let mut ranking = Ranking::of_reservoir(&reservoir, &geometry.0);
                        for (k, e) in order.iter().enumerate() {
                            ranking.score(
                                *e,
                                &reservoir.samples,
                                scale,
                                floor,
                                1,
                                geometry,
                                gp_hyper,
                            );
                            // A stopped search is not ranked (a candidate it cut short would
                            // lose unfairly).
                            if let Err(stop) = budget::check() {
                                return (ranking, Some(stop));
                            }
                            if k + 1 < order.len() {
                                // The receiver is gone only if the daemon stopped.
                                let _ = tx.send(ranking.clone());
                            }
                        }
                        (ranking, None)
                    })
                });
            match spawned {
                Ok(handle) => {
                    self.search = Some(handle);
                    self.partial = Some(rx);
                }
                Err(e) => tracing::warn!("sigma search not started: {e}"),
            }
        }
        change
    }
}

impl SigmaTuner {
    /// Under `sigma = auto`, the model's sigma for a candidate's best reservoir point, scaled
    /// to the number learned; `None` when it is the sigma already in use (or not `auto`).
    pub(super) fn sigma_for(&self, best: CvPoint, model: &OnlineGrnn) -> Option<f64> {
        if self.mode != SigmaMode::Auto {
            return None;
        }
        let dimension = model.config().scale.dimension();
        // Asymptotically optimal kernel width shrinks as n^(-1/(d+4)).
        let ratio = (model.samples_learned() as f64 / self.reservoir.len().max(1) as f64).max(1.0);
        let s = (best.sigma_px * ratio.powf(-1.0 / (dimension as f64 + 4.0))).max(self.floor_px);
        ((s - model.sigma_px()).abs() > 1e-9).then_some(s)
    }
}

/// Give the calling thread the lowest CPU priority (nice 19), so a background sigma search
/// never delays an exposure on a machine with few cores. Best effort.
fn lower_thread_priority() {
    // SAFETY: gettid has no preconditions; setpriority on our own thread id only changes its
    // nice value (Linux keeps one per thread).
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, 19);
    }
}
