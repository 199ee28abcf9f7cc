//! The live model and what keeps it between two events: learning, the lattice refreshes (in step
//! on a replay, in a background thread on a live link), the periodic checkpoint written off the
//! loop, and the model's part of the way out (a last bounded refresh, the final checkpoint).

use crate::config::model::SigmaMode;
use crate::config::settings::{InputSource, Settings};
use crate::daemon::background_refresh::BackgroundRefresh;
use crate::daemon::error::DaemonError;
use crate::daemon::model::{initial_model, phase_model, resume_sections, sections_to_save};
use crate::daemon::sigma_tuner::SigmaTuner;
use crate::daemon::telecommand::{self, Writes};
use crate::estimators::checkpoint::{self, CheckpointError};
use crate::estimators::grnn::online::refresh_status::RefreshLimit;
use crate::estimators::interface::Sample;
use crate::measurement::catalog::Catalog;
use crate::pipeline::corrected_exposure::CorrectedExposure;
use crate::pipeline::{LearningSource, Pipeline, PipelineSettings};
use crate::support::budget::Cancel;
use nalgebra::UnitQuaternion;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::task::JoinHandle;

/// How long shutdown waits for a cancelled background job to end (its loops check the flag
/// at every iteration; one still running then is left behind).
const SHUTDOWN_JOB_WAIT: Duration = Duration::from_millis(500);

/// The bound of the refresh on the way out (after it the GP part keeps its last lattice).
const FINAL_REFRESH_BUDGET: Duration = Duration::from_secs(1);

/// A checkpoint being written off the event loop.
type CheckpointJob = JoinHandle<Result<(), CheckpointError>>;

/// `model.job_budget_s` as a duration (one too long to represent: no limit).
fn job_budget(settings: &Settings) -> Duration {
    Duration::try_from_secs_f64(settings.model_file.job_budget_s).unwrap_or(Duration::MAX)
}

/// The outcome of the checkpoint being written, or never when none is.
pub(super) async fn checkpoint_done(job: &mut Option<CheckpointJob>) -> Result<(), String> {
    match job {
        Some(job) => match job.await {
            Ok(result) => result.map_err(|e| e.to_string()),
            Err(e) => Err(format!("checkpoint task failed: {e}")),
        },
        None => std::future::pending().await,
    }
}

/// The live model and what keeps it: the pipeline that serves and learns it, the sigma tuner,
/// the lattice refreshes, the checkpoints and the writes telecommands ask for.
pub(super) struct LiveModel {
    pub(super) pipeline: Pipeline,
    pub(super) tuner: SigmaTuner,
    /// Checkpoint sections kept from the file the run resumed from (written back at a save).
    kept_sections: Vec<checkpoint::Section>,
    /// Where learning comes from (`learning.source`).
    pub(super) source: LearningSource,
    pub(super) refresh: Refresh,
    pub(super) checkpoints: Checkpoints,
    /// The writes telecommands ask for (started and collected in their own arm).
    pub(super) writes: Writes,
    /// The samples the last exposure learned from (the buffer is reused).
    learned_now: Vec<Sample>,
    /// Time tag of the last exposure corrected.
    pub(super) last_time_us: u64,
}

/// Lattice refreshes: in step on a replay (its output must not depend on thread timing), in a
/// background thread on a live link (the loop keeps serving the last lattices meanwhile).
pub(super) struct Refresh {
    pub(super) refresher: BackgroundRefresh,
    /// When the run started, for the background refresher's summary.
    since: Instant,
    pub(super) is_replay: bool,
    /// `model.refresh_every_samples`.
    every: u64,
    /// When a refresh last left no sample pending.
    last: Instant,
    /// The model's installs counter when last looked at, and when the served lattices were
    /// installed (on the loop or by a job).
    installs_seen: u64,
    pub(super) installed_at: Instant,
}

/// The periodic checkpoint, written off the loop from a snapshot, and the checkpoint counts
/// (telecommand writes included).
pub(super) struct Checkpoints {
    pub(super) job: Option<CheckpointJob>,
    /// Samples learned in the model the running job writes.
    job_samples: u64,
    /// `checkpoint.every_s` (a period beyond ten years means never again in this run; capped so
    /// no deadline overflows), and when the next save is due.
    every: Duration,
    pub(super) next: tokio::time::Instant,
    pub(super) written: u64,
    pub(super) failures: u64,
}

impl LiveModel {
    /// The model at start (resumed, seeded by the prior map, or fresh) in its pipeline, with
    /// the configured gauge, freeze and fixed sigma applied; every refresh and search is
    /// bounded by the job budget and stopped by `jobs_cancel`.
    pub(super) fn start(
        settings: &Settings,
        catalog: Arc<Catalog>,
        jobs_cancel: &Cancel,
    ) -> Result<Self, DaemonError> {
        let mut tuner = SigmaTuner::new(settings, 0.0);
        tuner.set_limit(RefreshLimit {
            cancel: jobs_cancel.clone(),
            time: job_budget(settings),
        });
        let (mut model, kept_sections) = initial_model(settings, &tuner)?;
        tuner.floor_px = settings.model_file.sigma_floor_steps * model.grid_step_px();
        tuner.resumed(model.samples_learned());
        model.set_gauge(settings.gauge);
        model.refresh();
        if settings.start_frozen {
            model.set_frozen(true);
        } else if model.is_frozen() {
            tracing::info!(
                "the checkpoint was saved with learning frozen: it stays frozen (SIGUSR2 unfreezes)"
            );
        }
        if let SigmaMode::Fixed(sigma) = settings.sigma {
            // A fixed sigma in the configuration wins over the one a checkpoint carries.
            if (model.sigma_px() - sigma).abs() > 1e-12 {
                tracing::info!(
                    "sigma {:.2} px from the checkpoint -> {sigma:.2} px (model.sigma)",
                    model.sigma_px()
                );
                model.set_sigma_px(sigma);
                model.refresh();
            }
        }
        let source = settings.learning;
        let mut pipeline = Pipeline::new(catalog, PipelineSettings::from(settings), model, source)
            .with_bootstrap(settings.bootstrap)
            .with_self_reference(settings.self_reference)
            .with_phase(phase_model(settings)?);
        resume_sections(&mut pipeline, &mut tuner, &kept_sections);
        let is_replay = matches!(settings.input, InputSource::Replay { .. });
        pipeline.set_defer_refresh(!is_replay);
        let now = Instant::now();
        let refresh = Refresh {
            refresher: BackgroundRefresh::default(),
            since: now,
            is_replay,
            every: settings.model_file.refresh_every_samples,
            last: now,
            installs_seen: pipeline.model().refresh_counters().installed,
            installed_at: now,
        };
        Ok(Self {
            pipeline,
            tuner,
            kept_sections,
            source,
            refresh,
            checkpoints: Checkpoints::new(settings),
            writes: Writes::default(),
            learned_now: Vec::new(),
            last_time_us: 0,
        })
    }

    /// What a telecommand may touch.
    pub(super) fn target<'a>(&'a mut self, settings: &'a Settings) -> telecommand::Target<'a> {
        telecommand::Target {
            pipeline: &mut self.pipeline,
            tuner: &mut self.tuner,
            settings,
            writes: &mut self.writes,
            checkpoints_written: &mut self.checkpoints.written,
            checkpoint_failures: &mut self.checkpoints.failures,
            kept_sections: &self.kept_sections,
            last_time_us: self.last_time_us,
        }
    }

    /// Learn from `exposure` with the reference `q` (or from its own solution without one),
    /// show the tuner what was learned, apply its choice, and start a due background refresh.
    pub(super) fn learn(&mut self, exposure: &CorrectedExposure, q: Option<&UnitQuaternion<f64>>) {
        self.learned_now.clear();
        match q {
            Some(q) => self.pipeline.learn(exposure, q, &mut self.learned_now),
            None => self
                .pipeline
                .learn_autonomous(exposure, &mut self.learned_now),
        };
        self.tuner.observe(&self.learned_now);
        self.tuner.apply(self.pipeline.model_mut());
        let refresh = &mut self.refresh;
        if !refresh.is_replay {
            let model = self.pipeline.model_mut();
            refresh.refresher.step(model, refresh.every, Instant::now());
        }
    }

    /// The tick's upkeep at `now`: the tuner's choice applied, a finished background refresh
    /// installed and a due one started, samples that waited a second folded in.
    pub(super) fn upkeep(&mut self, now: Instant) {
        self.tuner.apply(self.pipeline.model_mut());
        let refresh = &mut self.refresh;
        if !refresh.is_replay {
            refresh
                .refresher
                .step(self.pipeline.model_mut(), refresh.every, now);
        }
        // Samples that have waited a second since the last refresh are folded in on a quiet
        // link too (the clock restarts at each refresh installed, so on a steady link this asks
        // for at most one job a second, not one every tick).
        let since = refresh
            .refresher
            .installed_at()
            .map_or(refresh.last, |at| at.max(refresh.last));
        if self.pipeline.model().pending_samples() > 0
            && now.duration_since(since) >= Duration::from_secs(1)
        {
            if refresh.is_replay {
                self.pipeline.model_mut().refresh();
            } else {
                refresh.refresher.start(self.pipeline.model_mut(), now);
            }
        }
        if self.pipeline.model().pending_samples() == 0 {
            refresh.last = now;
        }
        let installs = self.pipeline.model().refresh_counters().installed;
        if installs != refresh.installs_seen {
            refresh.installs_seen = installs;
            refresh.installed_at = refresh
                .refresher
                .installed_at()
                .filter(|_| !refresh.is_replay)
                .unwrap_or(now);
        }
    }

    /// Start the periodic checkpoint to `path`: a snapshot (a copy of the node statistics)
    /// written off the loop.
    pub(super) fn start_checkpoint(&mut self, path: &Path) {
        let checkpoints = &mut self.checkpoints;
        checkpoints.next = tokio::time::Instant::now() + checkpoints.every;
        let path = path.to_path_buf();
        let sections = sections_to_save(&self.pipeline, &self.tuner, &self.kept_sections);
        let snapshot = checkpoint::Snapshot::of(self.pipeline.model(), sections);
        checkpoints.job_samples = snapshot.samples_learned();
        checkpoints.job = Some(tokio::task::spawn_blocking(move || {
            checkpoint::save_snapshot(&path, &snapshot)
        }));
    }

    /// At shutdown: a job still running (already cancelled) is waited for a bounded time, then
    /// a last refresh folds in every sample learned within its own bound (the checkpoint holds
    /// the statistics, not the lattices, so nothing learned depends on it).
    pub(super) fn final_refresh(&mut self) {
        let refresh = &mut self.refresh;
        refresh
            .refresher
            .finish(self.pipeline.model_mut(), SHUTDOWN_JOB_WAIT);
        if !refresh.is_replay {
            tracing::info!("{}", refresh.refresher.summary(refresh.since.elapsed()));
        }
        let model = self.pipeline.model_mut();
        model.set_refresh_limit(RefreshLimit {
            cancel: Cancel::new(),
            time: FINAL_REFRESH_BUDGET,
        });
        model.refresh();
        let c = model.refresh_counters();
        let refresher = &refresh.refresher;
        if c.discarded + c.gp_failures + c.gp_stopped + refresher.failures + refresher.abandoned > 0
        {
            tracing::info!(
                "refreshes: {} installed, {} discarded as stale, {} lattice GP solves failed, {} stopped by their budget or cancelled, {} background jobs failed, {} left behind at shutdown",
                c.installed,
                c.discarded,
                c.gp_failures,
                c.gp_stopped,
                refresher.failures,
                refresher.abandoned
            );
        }
    }

    /// The checkpoint on the way out, to `path`; why it failed, if it did.
    pub(super) fn final_checkpoint(&mut self, path: &Path) -> Result<(), String> {
        let sections = sections_to_save(&self.pipeline, &self.tuner, &self.kept_sections);
        match checkpoint::save_with(path, self.pipeline.model(), &sections) {
            Ok(()) => {
                self.checkpoints.written += 1;
                tracing::info!(
                    "checkpoint written to {} ({} samples learned)",
                    path.display(),
                    self.pipeline.model().samples_learned()
                );
                Ok(())
            }
            Err(e) => {
                self.checkpoints.failures += 1;
                tracing::error!("final checkpoint failed: {e}");
                Err(e.to_string())
            }
        }
    }
}

impl Checkpoints {
    /// No checkpoint yet; the first is due one period from now.
    fn new(settings: &Settings) -> Self {
        let every = Duration::try_from_secs_f64(settings.checkpoint_every_s)
            .unwrap_or(Duration::MAX)
            .min(Duration::from_secs(10 * 365 * 86_400));
        Self {
            job: None,
            job_samples: 0,
            every,
            next: tokio::time::Instant::now() + every,
            written: 0,
            failures: 0,
        }
    }

    /// The periodic checkpoint's outcome, counted and logged.
    pub(super) fn finished(&mut self, outcome: Result<(), String>) {
        self.job = None;
        match outcome {
            Ok(()) => {
                self.written += 1;
                tracing::debug!(
                    "checkpoint {} written ({} samples learned)",
                    self.written,
                    self.job_samples
                );
            }
            Err(e) => {
                self.failures += 1;
                tracing::error!("checkpoint failed ({} so far): {e}", self.failures);
            }
        }
    }

    /// At shutdown: let a checkpoint in flight finish before the final one replaces it.
    pub(super) async fn wait_in_flight(&mut self) {
        if self.job.is_some() {
            match checkpoint_done(&mut self.job).await {
                Ok(()) => self.written += 1,
                Err(e) => {
                    self.failures += 1;
                    tracing::error!("checkpoint failed: {e}");
                }
            }
        }
    }
}
