//! The model's lattice refresh off the daemon's event loop: the expensive part (the separable
//! convolutions of eq 20-21, the local-linear planes, the lattice GP's conjugate gradients) runs
//! in one background thread on a snapshot of the node statistics ([`OnlineGrnn::refresh_job`]),
//! and its result is installed on the loop when ready ([`OnlineGrnn::install`]); the installed
//! lattices keep serving meanwhile. At most one job runs at a time. A result whose geometry,
//! sigma, estimator or gauge no longer matches the model is discarded (counted by the model) and
//! a new job is asked for. Samples learned while a job runs stay in the statistics (they are
//! the model's state, and what checkpoints hold) and go into the next job.

use crate::grnn::online::{Lattices, OnlineGrnn};
use std::thread::JoinHandle;

/// The one background refresh job and what became of the jobs so far.
#[derive(Debug, Default)]
pub struct BackgroundRefresh {
    running: Option<JoinHandle<Lattices>>,
    /// Jobs whose thread could not be started (the refresh then ran on the loop) or panicked.
    pub failures: u64,
}

impl BackgroundRefresh {
    /// Install a finished job's lattices (never blocks), then start a new job if one is due:
    /// `due_every` samples pending, or a refresh was requested ([`OnlineGrnn::request_refresh`]).
    /// Returns whether lattices were installed.
    pub fn step(&mut self, model: &mut OnlineGrnn, due_every: u64) -> bool {
        let installed = if self.running.as_ref().is_some_and(JoinHandle::is_finished) {
            self.collect(model)
        } else {
            false
        };
        let due = model.pending_samples() >= due_every.max(1) || model.refresh_requested();
        if due && self.running.is_none() {
            self.start(model);
        }
        installed
    }

    /// Start a job now unless one is running (the quiet-link refresh).
    pub fn start(&mut self, model: &mut OnlineGrnn) {
        if self.running.is_some() {
            return;
        }
        let job = model.refresh_job();
        match std::thread::Builder::new()
            .name("lattice-refresh".into())
            .spawn(move || job.run())
        {
            Ok(handle) => self.running = Some(handle),
            Err(e) => {
                self.failures += 1;
                tracing::warn!("background refresh: no thread ({e}); refreshing on the loop");
                model.refresh();
            }
        }
    }

    /// Wait for the running job, if any, and install it (shutdown; a job is tens of ms).
    pub fn finish(&mut self, model: &mut OnlineGrnn) {
        if self.running.is_some() {
            self.collect(model);
        }
    }

    fn collect(&mut self, model: &mut OnlineGrnn) -> bool {
        let Some(handle) = self.running.take() else {
            return false;
        };
        match handle.join() {
            Ok(lattices) => match model.install(lattices) {
                Ok(()) => true,
                Err(stale) => {
                    tracing::debug!("background refresh: {stale}");
                    model.request_refresh();
                    false
                }
            },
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
