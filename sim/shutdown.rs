//! Orderly shutdown on SIGINT, SIGTERM and SIGHUP without unsafe code: the signals are blocked
//! in the main thread before any other thread exists, and one thread waits for them with
//! `sigwait` and raises a flag the emulator loop polls.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use nix::sys::signal::{SigSet, Signal};

/// A stop flag set by a termination signal.
pub fn install() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let mut set = SigSet::empty();
    for s in [Signal::SIGINT, Signal::SIGTERM, Signal::SIGHUP] {
        set.add(s);
    }
    if set.thread_block().is_err() {
        // Without blocking, the default action (exit) applies; the truth CSV is flushed per
        // exposure, so little is lost.
        return stop;
    }
    let flag = Arc::clone(&stop);
    let spawned = std::thread::Builder::new()
        .name("stu-sim-signals".into())
        .spawn(move || {
            if set.wait().is_ok() {
                flag.store(true, Ordering::SeqCst);
            }
        });
    if spawned.is_err() {
        let _ = set.thread_unblock();
    }
    stop
}
