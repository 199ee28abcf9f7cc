//! What bounds a refresh of the bounded model and how its refreshes went: the two pieces of
//! refresh state the model itself holds.

use crate::estimators::lattice_gp::LatticeGpHyper;
use crate::support::budget::Cancel;
use std::time::Duration;

/// What bounds a refresh: the flag that cancels it and its time budget (none by default).
#[derive(Debug, Clone)]
pub struct RefreshLimit {
    pub cancel: Cancel,
    pub time: Duration,
}

impl Default for RefreshLimit {
    fn default() -> Self {
        Self {
            cancel: Cancel::new(),
            time: Duration::MAX,
        }
    }
}

/// How the model's refreshes went (status line, metrics).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RefreshCounters {
    /// Refreshes installed.
    pub installed: u64,
    /// Results discarded as stale
    /// ([`StaleRefresh`](crate::estimators::grnn::online::refresh::StaleRefresh)).
    pub discarded: u64,
    /// Results installed although built for an earlier sigma (a refresh at the current one
    /// was then still requested).
    pub installed_for_old_sigma: u64,
    /// GP lattices solved and installed.
    pub gp_solves: u64,
    /// GP solves that failed or did not converge (the last good lattice kept serving).
    pub gp_failures: u64,
    /// GP solves or fits the refresh's budget stopped (the last good lattice kept serving).
    pub gp_stopped: u64,
    /// GP hyperparameter fits by the model itself.
    pub gp_refits: u64,
    /// CG iterations of the last installed GP solve (most over the bins), per axis.
    pub gp_last_iterations: [usize; 2],
    /// The hyperparameters of the GP lattice now served.
    pub gp_hyper: Option<LatticeGpHyper>,
}
