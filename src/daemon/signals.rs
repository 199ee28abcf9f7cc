//! The signals `stu-hil run` acts on: SIGTERM, SIGINT and SIGHUP stop it cleanly (final
//! checkpoint, exit status from it), SIGUSR1 freezes learning and SIGUSR2 unfreezes it; SIGXFSZ
//! is ignored (a write over the file-size limit then fails, and is reported, instead of killing
//! the process).
//!
//! [`install`] is the first thing `stu-hil run` does, before argument parsing, configuration,
//! the catalogue or the runtime: from then on none of these signals can kill the daemon. The
//! one handler writes the signal's number as one byte to a non-blocking pipe, so a signal that
//! comes while the daemon is still starting waits there, in order, and the event loop acts on it
//! as soon as it runs ([`Events`]). A stop request is also kept in a flag, so it survives even a
//! full pipe, and is noted in [`crate::support::budget`], so a long computation running when it
//! comes (on the event loop or in a background job) stops at its next iteration. The handled
//! signals are unblocked too, so one a parent blocked (and sent while the process was still
//! loading) is delivered then. (A signal that is not blocked and arrives before the process reaches
//! `main`, in the dynamic loader, takes its default action: no program can catch it there.)

use std::io;
use std::os::fd::{FromRawFd, OwnedFd};
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::Mutex;
use tokio::io::AsyncReadExt;

/// The signals handled, with their names.
const HANDLED: [(libc::c_int, &str); 5] = [
    (libc::SIGTERM, "SIGTERM"),
    (libc::SIGINT, "SIGINT"),
    (libc::SIGHUP, "SIGHUP"),
    (libc::SIGUSR1, "SIGUSR1"),
    (libc::SIGUSR2, "SIGUSR2"),
];

/// The pipe's write end, for the handler (-1 before [`install`]).
static WRITE_FD: AtomicI32 = AtomicI32::new(-1);
/// The first stop signal received (0: none).
static STOP: AtomicI32 = AtomicI32::new(0);
/// The pipe's read end, until [`Events::take`] takes it.
static READ_END: Mutex<Option<OwnedFd>> = Mutex::new(None);

/// What a signal asks of the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// Checkpoint and stop (the signal's name).
    Stop(&'static str),
    /// SIGUSR1.
    Freeze,
    /// SIGUSR2.
    Unfreeze,
}

impl Signal {
    fn from_number(sig: libc::c_int) -> Option<Self> {
        match sig {
            libc::SIGUSR1 => Some(Self::Freeze),
            libc::SIGUSR2 => Some(Self::Unfreeze),
            _ => HANDLED
                .iter()
                .find(|(n, _)| *n == sig)
                .map(|(_, name)| Self::Stop(name)),
        }
    }
}

extern "C" fn on_signal(sig: libc::c_int) {
    // Only async-signal-safe work: atomics and write(2), with errno preserved for the code the
    // signal interrupted.
    // SAFETY: __errno_location returns this thread's errno slot.
    let errno = unsafe { *libc::__errno_location() };
    if matches!(sig, libc::SIGTERM | libc::SIGINT | libc::SIGHUP) {
        let _ = STOP.compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst);
        // Any solve running now, on the event loop too, stops at its next iteration.
        crate::support::budget::note_stop_signal();
    }
    let fd = WRITE_FD.load(Ordering::SeqCst);
    if fd >= 0 {
        let byte = sig as u8;
        // SAFETY: one byte from a live stack variable to our own non-blocking pipe; a full
        // pipe (EAGAIN) loses the byte, not the stop flag above.
        unsafe {
            libc::write(fd, (&byte as *const u8).cast(), 1);
        }
    }
    // SAFETY: as above.
    unsafe { *libc::__errno_location() = errno };
}

/// Install the handler for SIGTERM, SIGINT, SIGHUP, SIGUSR1 and SIGUSR2 and unblock them (once;
/// later calls do nothing).
pub fn install() -> io::Result<()> {
    let mut read_end = READ_END.lock().unwrap_or_else(|e| e.into_inner());
    if WRITE_FD.load(Ordering::SeqCst) >= 0 {
        return Ok(());
    }
    let mut fds = [0 as libc::c_int; 2];
    // SAFETY: pipe2 fills two descriptors into the array it is given.
    if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_NONBLOCK | libc::O_CLOEXEC) } != 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: pipe2 succeeded: fds[0] is a new descriptor nothing else owns. The write end
    // stays open for the life of the process (the handler may run at any time).
    *read_end = Some(unsafe { OwnedFd::from_raw_fd(fds[0]) });
    WRITE_FD.store(fds[1], Ordering::SeqCst);
    for (sig, _) in HANDLED {
        // SAFETY: a zeroed sigaction is valid; the handler only does async-signal-safe work;
        // every handled signal is blocked while it runs so handlers never nest.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            action.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut action.sa_mask);
            for (other, _) in HANDLED {
                libc::sigaddset(&mut action.sa_mask, other);
            }
            if libc::sigaction(sig, &action, std::ptr::null_mut()) != 0 {
                return Err(io::Error::last_os_error());
            }
        }
    }
    // A write past the file-size limit (`ulimit -f`) would kill the process by SIGXFSZ with
    // nothing logged and a temporary file left; ignored, the write fails with EFBIG and the
    // checkpoint's error path reports it.
    // SAFETY: setting a signal's disposition to SIG_IGN has no preconditions.
    if unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) } == libc::SIG_ERR {
        return Err(io::Error::last_os_error());
    }
    // A parent may have started us with some of them blocked (the mask survives exec): the
    // daemon's controls must work whatever it inherited. One that came while blocked is
    // delivered now, to the handler.
    // SAFETY: a sigset built with sigemptyset/sigaddset; unblocking only the handled signals.
    let unblocked = unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for (sig, _) in HANDLED {
            libc::sigaddset(&mut set, sig);
        }
        libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut())
    };
    if unblocked != 0 {
        return Err(io::Error::from_raw_os_error(unblocked));
    }
    Ok(())
}

/// The signals received, in order, for the event loop.
pub struct Events {
    pipe: tokio::net::unix::pipe::Receiver,
    queued: std::collections::VecDeque<Signal>,
    stop_seen: bool,
}

impl Events {
    /// Install the handlers if not yet done and take the stream of signals (inside a tokio
    /// runtime; one taker per process: a second call is an error).
    pub fn take() -> io::Result<Self> {
        install()?;
        let fd = READ_END
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
            .ok_or_else(|| io::Error::other("the signal stream was already taken"))?;
        Ok(Self {
            pipe: tokio::net::unix::pipe::Receiver::from_owned_fd(fd)?,
            queued: Default::default(),
            stop_seen: false,
        })
    }

    /// The next signal (cancel-safe: nothing is lost when the future is dropped).
    pub async fn recv(&mut self) -> Signal {
        loop {
            if let Some(signal) = self.queued.pop_front() {
                self.stop_seen |= matches!(signal, Signal::Stop(_));
                return signal;
            }
            let mut buf = [0u8; 64];
            match self.pipe.read(&mut buf).await {
                Ok(n) if n > 0 => self.queued.extend(
                    buf[..n]
                        .iter()
                        .filter_map(|b| Signal::from_number(libc::c_int::from(*b))),
                ),
                // The write end never closes and reads of a pipe do not fail; should one, the
                // stop flag is still looked at below, at a slow pace.
                _ => tokio::time::sleep(std::time::Duration::from_millis(100)).await,
            }
            let stop = STOP.load(Ordering::SeqCst);
            if !self.stop_seen
                && stop != 0
                && !self.queued.iter().any(|s| matches!(s, Signal::Stop(_)))
            {
                self.queued.extend(Signal::from_number(stop));
            }
        }
    }
}
