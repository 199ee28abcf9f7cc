//! Bounds on long computations: a cancellation flag and a wall-clock limit that the iterative
//! loops check themselves (a Rust thread cannot be stopped from outside, and one left spinning
//! would take a core from the event loop).
//!
//! A [`Budget`] is installed for the calling thread with [`Budget::run`]; inside it, any loop
//! calls [`check`] once per iteration (an atomic load and a clock read) and ends early with the
//! [`Stop`] it returns. The loops that do: the lattice GP's conjugate gradients and its
//! hyperparameter search ([`crate::estimators::lattice_gp`]), the daemon's estimator ranking
//! between candidates and the covariate-scale search between trials (each leave-one-out sweep
//! inside them is a fixed, bounded pass over the reservoir). Without a budget installed [`check`]
//! never stops a loop (offline calibration runs each loop to its own iteration limit).
//!
//! A stop signal (SIGTERM, SIGINT, SIGHUP to `stu-hil run`) calls [`note_stop_signal`] from the
//! signal handler: every budget made before it stops at its next check, even while the event
//! loop itself is inside a solve; a budget made after it (the bounded final refresh of a
//! shutdown) runs to its own limit.

use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Stop signals received by the process so far ([`note_stop_signal`]).
static STOP_SIGNALS: AtomicU64 = AtomicU64::new(0);

/// Record a stop signal: every budget made before now stops. Async-signal-safe (one atomic add).
pub fn note_stop_signal() {
    STOP_SIGNALS.fetch_add(1, Ordering::SeqCst);
}

/// Why a computation was stopped before its end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Stop {
    /// Its [`Cancel`] flag was raised, or a stop signal came.
    #[error("cancelled")]
    Cancelled,
    /// It ran past its wall-clock limit.
    #[error("over its time budget of {:.1} s", .0.as_secs_f64())]
    OverBudget(Duration),
}

/// A cancellation flag shared by the computations it may stop (cloning shares it).
#[derive(Debug, Clone, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    /// A flag not raised.
    pub fn new() -> Self {
        Self::default()
    }

    /// Raise the flag: every budget made from it stops at its next check.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether [`Self::cancel`] was called.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// A computation's bound: a cancellation flag and a deadline.
#[derive(Debug, Clone)]
pub struct Budget {
    cancel: Cancel,
    limit: Duration,
    deadline: Option<Instant>,
    /// [`STOP_SIGNALS`] when the budget was made.
    signals: u64,
}

impl Budget {
    /// A budget of `limit` from now, stopped early by `cancel` or a stop signal.
    pub fn new(cancel: &Cancel, limit: Duration) -> Self {
        Self {
            cancel: cancel.clone(),
            limit,
            deadline: Instant::now().checked_add(limit),
            signals: STOP_SIGNALS.load(Ordering::SeqCst),
        }
    }

    /// Whether the computation under this budget must stop now, and why.
    pub fn check(&self) -> Result<(), Stop> {
        if self.cancel.is_cancelled() || STOP_SIGNALS.load(Ordering::Relaxed) != self.signals {
            return Err(Stop::Cancelled);
        }
        match self.deadline {
            Some(at) if Instant::now() >= at => Err(Stop::OverBudget(self.limit)),
            _ => Ok(()),
        }
    }

    /// Run `f` with this budget as the calling thread's ([`check`] answers for it), then put back
    /// the budget that was there before (also when `f` panics).
    pub fn run<R>(&self, f: impl FnOnce() -> R) -> R {
        struct Restore(Option<Budget>);
        impl Drop for Restore {
            fn drop(&mut self) {
                let previous = self.0.take();
                CURRENT.with(|c| *c.borrow_mut() = previous);
            }
        }
        let _restore = Restore(CURRENT.with(|c| c.borrow_mut().replace(self.clone())));
        f()
    }
}

thread_local! {
    static CURRENT: RefCell<Option<Budget>> = const { RefCell::new(None) };
}

/// Whether the computation on this thread must stop now: its installed [`Budget`] is cancelled
/// or spent (`Ok` without one).
pub fn check() -> Result<(), Stop> {
    CURRENT.with(|c| c.borrow().as_ref().map_or(Ok(()), Budget::check))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_budget_stops_on_its_flag_and_its_deadline_and_only_where_installed() {
        let cancel = Cancel::new();
        let budget = Budget::new(&cancel, Duration::from_secs(3600));
        assert_eq!(check(), Ok(()));
        assert_eq!(budget.run(check), Ok(()));
        cancel.cancel();
        assert_eq!(budget.run(check), Err(Stop::Cancelled));
        // Put back on exit: the thread has no budget again.
        assert_eq!(check(), Ok(()));
        let spent = Budget::new(&Cancel::new(), Duration::ZERO);
        assert_eq!(
            spent.run(check),
            Err(Stop::OverBudget(Duration::ZERO)),
            "a zero budget is spent at once"
        );
        // Nested: the inner budget answers inside, the outer one again after it.
        let outer = Budget::new(&Cancel::new(), Duration::from_secs(3600));
        let inside = outer.run(|| (spent.run(check), check()));
        assert_eq!(inside, (Err(Stop::OverBudget(Duration::ZERO)), Ok(())));
    }

    #[test]
    fn a_budget_is_put_back_after_a_panic() {
        let spent = Budget::new(&Cancel::new(), Duration::ZERO);
        let caught = std::panic::catch_unwind(|| spent.run(|| panic!("inside")));
        assert!(caught.is_err());
        assert_eq!(check(), Ok(()));
    }
}
