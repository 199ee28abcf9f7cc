//! The model's lattice refresh off the daemon's event loop: the expensive part (the separable
//! convolutions of eq 20-21, the local-linear planes, the lattice GP's conjugate gradients) runs
//! in one background thread on a snapshot of the node statistics ([`OnlineGrnn::refresh_job`]),
//! and its result is installed on the loop when ready ([`OnlineGrnn::install`]); the installed
//! lattices keep serving meanwhile. At most one job runs at a time. A result whose geometry,
//! estimator or gauge no longer matches the model is discarded (counted by the model) and a new
//! job is asked for; one built for an earlier sigma is installed and a job at the current sigma
//! follows at once. Samples learned while a job runs stay in the statistics (they are
//! the model's state, and what checkpoints hold) and go into the next job.
//!
//! Jobs are throttled to a duty cycle: after a job that took `t`, the next one starts no sooner
//! than [`IDLE_PER_BUSY`] x `t` after it ended (so refreshes take at most a tenth of one core),
//! but never later than [`MAX_IDLE`] after it, so a sample waits at most that plus two jobs
//! before it serves. A requested refresh (sigma or the estimator changed, or the last result was
//! stale) is not held back: the lattices serving are then for other settings. On a steady link
//! the lattice GP's job (20-50 ms) would otherwise run on every turn of the loop.
//!
//! Every job runs under the model's
//! [`RefreshLimit`](crate::estimators::grnn::online::refresh_status::RefreshLimit): its lattice GP
//! stops at the time budget (`model.job_budget_s`) or when the daemon cancels it. A stopped job is
//! counted ([`BackgroundRefresh::cancelled`]) and logged, its GRNN part is installed and the last
//! good GP lattice keeps serving; the throttle then holds the next job back for the full duty
//! cycle, so a job that keeps running over budget still takes at most a tenth of a core. At
//! shutdown [`BackgroundRefresh::finish`] waits a bounded time for the cancelled job and leaves it
//! behind if it has not ended.

use crate::estimators::grnn::online::refresh::Lattices;

use crate::estimators::grnn::online::OnlineGrnn;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Idle time asked after each job, per unit of the job's own run time: jobs take at most
/// `1 / (1 + IDLE_PER_BUSY)` of one core (a tenth).
pub const IDLE_PER_BUSY: u32 = 9;

/// The longest idle time between two jobs, whatever the last one took (a lattice GP job that
/// fits its hyperparameters takes one to three seconds here).
pub const MAX_IDLE: Duration = Duration::from_millis(500);

/// A job on its thread, and when it was started.
#[derive(Debug)]
struct Running {
    handle: JoinHandle<(Lattices, Duration)>,
    started: Instant,
}

/// The one background refresh job and what became of the jobs so far.
#[derive(Debug, Default)]
pub struct BackgroundRefresh {
    running: Option<Running>,
    /// Not before this instant may the next job start (the duty-cycle throttle).
    next_start: Option<Instant>,
    /// Whether a due job is being held back by the throttle now.
    holding: bool,
    /// When lattices were last installed.
    installed_at: Option<Instant>,
    /// Jobs whose thread could not be started (the refresh then ran on the loop) or panicked.
    pub failures: u64,
    /// Jobs that ran to the end (installed or not).
    pub jobs: u64,
    /// Jobs whose lattices were installed.
    pub installs: u64,
    /// Jobs whose GP part was stopped by the budget or cancelled.
    pub cancelled: u64,
    /// Jobs still running when shutdown stopped waiting for them (left behind).
    pub abandoned: u64,
    /// Their summed run time in the background thread.
    pub busy: Duration,
    /// The longest of them.
    pub longest: Duration,
    /// Jobs that were due and held back by the throttle (each counted once, however long held).
    pub throttled: u64,
}

impl BackgroundRefresh {
    /// Install a finished job's lattices (never blocks), then start a new job if one is due:
    /// `due_every` samples pending, or a refresh was requested ([`OnlineGrnn::request_refresh`]),
    /// and the throttle allows it at `now`. Returns whether lattices were installed.
    pub fn step(&mut self, model: &mut OnlineGrnn, due_every: u64, now: Instant) -> bool {
        let installed = self.collect_finished(model);
        let due = model.pending_samples() >= due_every.max(1) || model.refresh_requested();
        if due {
            self.start(model, now);
        }
        installed
    }

    /// Install a finished job's lattices, if one finished (never blocks). Returns whether
    /// lattices were installed.
    fn collect_finished(&mut self, model: &mut OnlineGrnn) -> bool {
        if self
            .running
            .as_ref()
            .is_some_and(|r| r.handle.is_finished())
        {
            self.collect(model)
        } else {
            false
        }
    }

    /// Start a job now unless one is running or the throttle holds it back at `now` (also the
    /// quiet-link refresh).
    pub fn start(&mut self, model: &mut OnlineGrnn, now: Instant) {
        if self.running.is_some() {
            return;
        }
        if self.next_start.is_some_and(|at| now < at) && !model.refresh_requested() {
            if !self.holding {
                self.holding = true;
                self.throttled += 1;
            }
            return;
        }
        self.holding = false;
        let job = model.refresh_job();
        match std::thread::Builder::new()
            .name("lattice-refresh".into())
            .spawn(move || {
                let started = Instant::now();
                let lattices = job.run();
                (lattices, started.elapsed())
            }) {
            Ok(handle) => {
                self.running = Some(Running {
                    handle,
                    started: now,
                })
            }
            Err(e) => {
                self.failures += 1;
                tracing::warn!("background refresh: no thread ({e}); refreshing on the loop");
                model.refresh();
            }
        }
    }

    /// The earliest instant the next job may start (`None` before the first job ended).
    #[cfg(test)]
    fn next_start(&self) -> Option<Instant> {
        self.next_start
    }

    /// When a job's lattices were last installed (`None` before the first).
    pub fn installed_at(&self) -> Option<Instant> {
        self.installed_at
    }

    /// One line on the jobs so far over a run of `over`: how many, how often, and the share of
    /// one core they took (the shutdown log).
    pub fn summary(&self, over: Duration) -> String {
        let secs = over.as_secs_f64().max(1e-9);
        let mean_ms = self.busy.as_secs_f64() * 1e3 / self.jobs.max(1) as f64;
        format!(
            "background refresh: {} jobs in {secs:.1} s ({:.2}/s), {mean_ms:.1} ms mean, {:.1} ms longest, {:.1}% of a core; {} held back by the throttle",
            self.jobs,
            self.jobs as f64 / secs,
            self.longest.as_secs_f64() * 1e3,
            100.0 * self.busy.as_secs_f64() / secs,
            self.throttled,
        )
    }

    /// Wait at most `wait` for the running job, if any (shutdown: the daemon has cancelled it,
    /// and its loops stop at their next check), and install it; one still running then is left
    /// behind, counted and logged (the process exits without it).
    pub fn finish(&mut self, model: &mut OnlineGrnn, wait: Duration) {
        let Some(running) = &self.running else {
            return;
        };
        let until = Instant::now() + wait;
        while !running.handle.is_finished() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(2));
        }
        if running.handle.is_finished() {
            self.collect(model);
        } else {
            self.abandoned += 1;
            tracing::error!(
                "background refresh: the job did not stop within {:.1} s of its cancellation; left behind (the last installed lattices are kept)",
                wait.as_secs_f64()
            );
            self.running = None;
        }
    }

    fn collect(&mut self, model: &mut OnlineGrnn) -> bool {
        let Some(Running { handle, started }) = self.running.take() else {
            return false;
        };
        match handle.join() {
            Ok((lattices, took)) => {
                self.jobs += 1;
                self.busy += took;
                self.longest = self.longest.max(took);
                let idle = took * IDLE_PER_BUSY;
                // A stopped job (the model logs it at install) waits out the full duty cycle,
                // so jobs that keep running over budget still take a tenth of a core.
                let idle = if lattices.stopped().is_some() {
                    self.cancelled += 1;
                    idle
                } else {
                    idle.min(MAX_IDLE)
                };
                self.next_start = Some(started + took + idle);
                tracing::debug!(
                    "background refresh: job {} took {:.1} ms",
                    self.jobs,
                    took.as_secs_f64() * 1e3
                );
                match model.install(lattices) {
                    Ok(()) => {
                        self.installs += 1;
                        self.installed_at = Some(Instant::now());
                        true
                    }
                    Err(stale) => {
                        tracing::debug!("background refresh: {stale}");
                        model.request_refresh();
                        false
                    }
                }
            }
            Err(_) => {
                self.failures += 1;
                tracing::error!(
                    "background refresh: the job panicked; the last lattices keep serving"
                );
                model.request_refresh();
                false
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::grnn::online::OnlineGrnnConfig;
    use crate::estimators::interface::Sample;
    use crate::measurement::covariates::Covariates;
    use crate::measurement::detector::Detector;

    fn model() -> OnlineGrnn {
        let config = OnlineGrnnConfig {
            max_grid_step_px: 32.0,
            ..OnlineGrnnConfig::new(Detector::default())
        };
        OnlineGrnn::new(config, 40.0).unwrap()
    }

    fn learn(m: &mut OnlineGrnn, n: usize) {
        for i in 0..n {
            m.learn(&Sample {
                x_meas_px: 100.0 + 7.0 * i as f64,
                y_meas_px: 300.0,
                covariates: Covariates::default(),
                error_px: [0.01, -0.02],
            });
        }
    }

    /// Run the started job to its end and install it (bounded wait: a coarse GRNN refresh).
    fn finish_started(r: &mut BackgroundRefresh, m: &mut OnlineGrnn) {
        assert!(r.running.is_some(), "no job was started");
        r.finish(m, Duration::from_secs(600));
        assert!(r.installed_at().is_some());
    }

    #[test]
    fn a_due_job_waits_out_the_duty_cycle_and_is_counted_once() {
        let (mut m, mut r) = (model(), BackgroundRefresh::default());
        learn(&mut m, 10);
        let t0 = Instant::now();
        r.step(&mut m, 5, t0);
        finish_started(&mut r, &mut m);
        assert_eq!(m.pending_samples(), 0);
        let next = r.next_start().expect("a job ended");
        // Idle at least 9x the job's run time after it (or MAX_IDLE): refreshes take at most a
        // tenth of a core.
        let cycle = next.duration_since(t0);
        assert!(
            r.busy.as_secs_f64() <= 0.1 * cycle.as_secs_f64() + 1e-9 || cycle >= MAX_IDLE,
            "busy {:?} in a cycle of {cycle:?}",
            r.busy
        );
        learn(&mut m, 10);
        let early = next - Duration::from_nanos(1);
        r.step(&mut m, 5, early);
        r.step(&mut m, 5, early);
        assert!(r.running.is_none(), "started inside the idle time");
        assert_eq!(r.throttled, 1, "one held job, counted once");
        r.step(&mut m, 5, next);
        finish_started(&mut r, &mut m);
        assert_eq!((r.jobs, r.throttled, m.pending_samples()), (2, 1, 0));
    }

    #[test]
    fn a_requested_refresh_is_not_held_back() {
        let (mut m, mut r) = (model(), BackgroundRefresh::default());
        learn(&mut m, 10);
        let t0 = Instant::now();
        r.step(&mut m, 5, t0);
        finish_started(&mut r, &mut m);
        let next = r.next_start().expect("a job ended");
        m.set_sigma_px(25.0);
        m.request_refresh();
        r.step(&mut m, u64::MAX, next - Duration::from_nanos(1));
        finish_started(&mut r, &mut m);
        assert_eq!((r.jobs, r.throttled), (2, 0));
        assert!(!m.refresh_requested());
        assert!((m.lattice_sigma_px() - 25.0).abs() < 1e-12);
    }

    /// A job whose budget is spent (or whose flag is raised) stops its lattice GP: counted, its
    /// GRNN part installed and the last good GP lattice still serving.
    #[test]
    fn a_job_over_its_budget_is_cancelled_counted_and_the_last_gp_lattice_serves() {
        use crate::estimators::grnn::online::refresh_status::RefreshLimit;
        use crate::estimators::grnn::online::LiveEstimator;
        use crate::estimators::interface::ErrorEstimator;
        use crate::estimators::lattice_gp::LatticeGpHyper;
        use crate::support::budget::Cancel;
        let (mut m, mut r) = (model(), BackgroundRefresh::default());
        m.set_estimator(LiveEstimator::LatticeGp);
        m.set_gp_hyper(Some(LatticeGpHyper {
            length_px: 60.0,
            signal_var_px2: [1e-3; 2],
            noise_var_px2: [1e-4; 2],
        }));
        learn(&mut m, 40);
        r.step(&mut m, 5, Instant::now());
        finish_started(&mut r, &mut m);
        assert_eq!(m.lattice_estimator(), LiveEstimator::LatticeGp);
        let served = m.estimate(300.0, 300.0, &Covariates::default());
        for (limit, stop) in [
            (
                RefreshLimit {
                    cancel: Cancel::new(),
                    time: Duration::ZERO,
                },
                "over budget",
            ),
            (
                RefreshLimit {
                    cancel: {
                        let c = Cancel::new();
                        c.cancel();
                        c
                    },
                    time: Duration::from_secs(3600),
                },
                "cancelled",
            ),
        ] {
            m.set_refresh_limit(limit);
            learn(&mut m, 40);
            m.request_refresh();
            let before = r.cancelled;
            r.step(&mut m, 5, Instant::now());
            finish_started(&mut r, &mut m);
            assert_eq!(r.cancelled, before + 1, "{stop}");
            assert_eq!(m.lattice_estimator(), LiveEstimator::LatticeGp, "{stop}");
            assert_eq!(
                m.estimate(300.0, 300.0, &Covariates::default()),
                served,
                "{stop}"
            );
            assert_eq!(
                m.pending_samples(),
                0,
                "{stop}: the GRNN part was installed"
            );
        }
        assert_eq!(m.refresh_counters().gp_stopped, 2);
        assert_eq!(m.refresh_counters().gp_failures, 0);
    }
}
