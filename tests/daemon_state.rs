//! Learned state that is never lost, with stu-hil (and stu-sim) as separate processes: the
//! shipped example configurations' checkpoints, SIGHUP, signals from the first instant, two
//! daemons on one checkpoint path, a checkpoint that cannot be written (a missing directory, a
//! file-size limit), 100 `kill -9` while the
//! daemon saves back to back, a format-1 checkpoint written by an older build, and the S-curve
//! term that a restart resumes from its checkpoint section.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::{collect_attitude, path, record, s, Daemon, DaemonBuilder};
use sim_support::{reader, scratch, Sim};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// `stu-hil run ARGS` in `cwd`, its log (at `level`) to `log`.
fn spawn_daemon(args: &[String], cwd: &Path, level: &str, log: &Path) -> Daemon {
    DaemonBuilder::default()
        .args(args)
        .cwd(cwd)
        .log(log, level)
        .spawn()
}

/// The log so far, without colour codes.
fn log_text(log: &Path) -> String {
    let raw = String::from_utf8_lossy(&std::fs::read(log).unwrap_or_default()).into_owned();
    let mut out = String::with_capacity(raw.len());
    let mut chars = raw.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Wait (bounded) until the log contains `needle`; the log then.
fn wait_for_log(log: &Path, needle: &str, timeout: Duration) -> String {
    let deadline = Instant::now() + timeout;
    loop {
        let text = log_text(log);
        if text.contains(needle) {
            return text;
        }
        assert!(
            Instant::now() < deadline,
            "no {needle:?} in the log within {timeout:?}:\n{text}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The number after `prefix` in `line`.
fn number_after(line: &str, prefix: &str) -> Option<u64> {
    let rest = &line[line.find(prefix)? + prefix.len()..];
    let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
    digits.parse().ok()
}

/// What `stu-hil model inspect PATH` says: samples learned and whether frozen; an error when
/// it fails.
fn inspect(checkpoint: &Path) -> Result<(u64, bool), String> {
    let out = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["model", "inspect"])
        .arg(checkpoint)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into_owned());
    }
    let samples = text
        .lines()
        .find_map(|l| number_after(l, "samples learned  "))
        .ok_or_else(|| format!("no sample count in {text}"))?;
    Ok((samples, text.contains("learning         frozen")))
}

/// A recording of `exposures` exposures `interval_s` apart (stu-sim `--out-file`).
fn recording(dir: &Path, exposures: u32, interval_s: f64, seed: u32) -> PathBuf {
    let file = dir.join("capture.bin");
    record(
        &file,
        &[
            "--exposures",
            &exposures.to_string(),
            "--exposure-interval",
            &interval_s.to_string(),
            "--seed",
            &seed.to_string(),
        ],
    );
    file
}

/// Replay `file` at its recorded pace with self-learning and a fixed sigma (no background
/// search), attitude to `ground`, checkpoints to `checkpoint`.
fn replay_args(file: &Path, ground: &UdpSocket, checkpoint: &Path, every_s: &str) -> Vec<String> {
    vec![
        s("--input"),
        s("replay"),
        s("--replay"),
        path(file),
        s("--replay-pace"),
        s("recorded"),
        s("--learning"),
        s("self"),
        s("--sigma"),
        s("25"),
        s("--udp"),
        ground.local_addr().unwrap().to_string(),
        s("--checkpoint"),
        path(checkpoint),
        s("--checkpoint-every"),
        s(every_s),
    ]
}

/// A pty pair for an inline output: the slave's path, and the master drained on a thread.
fn inline_pty() -> (PathBuf, std::sync::mpsc::Receiver<Vec<u8>>) {
    let pty = nix::pty::openpty(None, None).unwrap();
    let slave = std::fs::read_link(format!("/proc/self/fd/{}", {
        use std::os::fd::AsRawFd;
        pty.slave.as_raw_fd()
    }))
    .unwrap();
    // The slave stays open here too (the daemon opens it by path), so the master never
    // reports a hang-up between the daemon's opens.
    std::mem::forget(pty.slave);
    (slave, reader(std::fs::File::from(pty.master)))
}

/// The shipped examples, as written, apart from the device (and the inline port, and the
/// loopback ports, which other tests may use): their `state/` directory is created, the final
/// checkpoint is written, `model inspect` reads it and a restart resumes from it.
#[test]
fn the_example_configurations_keep_what_they_learn() {
    let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    for (example, transport, learns_from_reference) in [
        ("uart-tracker.toml", "--uart", true),
        ("can-tracker.toml", "--slcan", false),
    ] {
        let dir = scratch(&format!("state-example-{example}"));
        let link = dir.join("tracker");
        let ref_port = daemon_support::free_port().to_string();
        let sim = Sim::spawn(&[
            transport,
            "pty",
            "--link",
            link.to_str().unwrap(),
            "--rate",
            "20",
            "--exposures",
            "100000",
            "--seed",
            "3",
            "--ref-udp",
            &ref_port,
        ]);
        sim.wait_line("stu-sim: link", Duration::from_secs(20));
        let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
        let (inline, _drain) = inline_pty();
        let mut args = vec![
            s("--config"),
            path(&examples.join(example)),
            s("--device"),
            path(&link),
            s("--udp"),
            ground.local_addr().unwrap().to_string(),
        ];
        if learns_from_reference {
            args.extend([
                s("--reference-listen"),
                format!("127.0.0.1:{ref_port}"),
                s("--inline-device"),
                path(&inline),
            ]);
        }
        let log = dir.join("daemon.log");
        let mut daemon = spawn_daemon(&args, &dir, "info", &log);
        // Learning has happened once an attitude packet says so.
        let packets = collect_attitude(&ground, Duration::from_secs(30), |p| {
            p.last().is_some_and(|a| a.samples_learned > 0)
        });
        let learned = packets.last().map_or(0, |a| a.samples_learned);
        assert!(learned > 0, "{example}: nothing learned");
        daemon.signal(libc::SIGTERM);
        assert!(
            daemon.wait(Duration::from_secs(20)),
            "{example}: no clean stop:\n{}",
            log_text(&log)
        );
        let checkpoint = dir.join("state/stu-hil-model.ckpt");
        let (saved, _) =
            inspect(&checkpoint).unwrap_or_else(|e| panic!("{example}: {e}\n{}", log_text(&log)));
        assert!(saved >= learned, "{example}: {saved} < {learned}");
        // A restart with the same configuration resumes from it.
        let log2 = dir.join("daemon2.log");
        let mut again = spawn_daemon(&args, &dir, "info", &log2);
        let text = wait_for_log(&log2, "resumed from", Duration::from_secs(20));
        let line = text.lines().find(|l| l.contains("resumed from")).unwrap();
        assert!(line.contains("state/stu-hil-model.ckpt ("), "{line}");
        assert_eq!(number_after(line, " ("), Some(saved), "{line}");
        again.signal(libc::SIGTERM);
        assert!(again.wait(Duration::from_secs(20)), "{}", log_text(&log2));
        drop(sim);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// SIGHUP (an ssh session that drops) stops the daemon as SIGTERM does: final checkpoint, exit 0.
#[test]
fn sighup_writes_the_final_checkpoint_and_exits_cleanly() {
    let dir = scratch("state-sighup");
    let file = recording(&dir, 3000, 0.01, 5);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let checkpoint = dir.join("model.ckpt");
    let log = dir.join("daemon.log");
    // No periodic checkpoint within the test: the only one is the final.
    let mut daemon = spawn_daemon(
        &replay_args(&file, &ground, &checkpoint, "100000"),
        &dir,
        "info",
        &log,
    );
    let packets = collect_attitude(&ground, Duration::from_secs(20), |p| {
        p.last().is_some_and(|a| a.samples_learned > 200)
    });
    let learned = packets.last().map_or(0, |a| a.samples_learned);
    assert!(learned > 200, "{learned}");
    assert!(!checkpoint.exists());
    daemon.signal(libc::SIGHUP);
    assert!(
        daemon.wait(Duration::from_secs(10)),
        "no clean exit on SIGHUP:\n{}",
        log_text(&log)
    );
    let (saved, _) = inspect(&checkpoint).unwrap();
    assert!(saved >= learned, "{saved} < {learned}");
    assert!(log_text(&log).contains("SIGHUP: stopping"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGUSR1 from the instant after spawn, many times over while the daemon starts (options,
/// catalogue, checkpoint, input): it is never killed, and the freeze it asks for holds. Before
/// the process reaches `main` (the dynamic loader) no program can catch a signal, so the child
/// starts with SIGUSR1 blocked, as a supervisor may start it; the daemon unblocks it once its
/// handler is in, and the signals sent before are delivered then.
#[test]
fn signals_sent_while_it_starts_are_acted_on_not_fatal() {
    use std::os::unix::process::CommandExt;
    let dir = scratch("state-early-signals");
    let file = recording(&dir, 3000, 0.01, 6);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    for round in 0..20 {
        let checkpoint = dir.join(format!("model-{round}.ckpt"));
        let log = dir.join(format!("daemon-{round}.log"));
        let mut command = DaemonBuilder::default()
            .args(&replay_args(&file, &ground, &checkpoint, "100000"))
            .log(&log, "info")
            .command();
        // SAFETY: between fork and exec only sigprocmask, which is async-signal-safe.
        unsafe {
            command.pre_exec(|| {
                let mut set: libc::sigset_t = std::mem::zeroed();
                libc::sigemptyset(&mut set);
                libc::sigaddset(&mut set, libc::SIGUSR1);
                libc::sigprocmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
                Ok(())
            });
        }
        let mut daemon = Daemon(command.spawn().unwrap());
        // At once, then every 100 us for the first 20 ms of its life.
        let started = Instant::now();
        while started.elapsed() < Duration::from_millis(20) {
            daemon.signal(libc::SIGUSR1);
            assert!(
                daemon.0.try_wait().unwrap().is_none(),
                "round {round}: killed by a SIGUSR1 {:?} after spawn:\n{}",
                started.elapsed(),
                log_text(&log)
            );
            std::thread::sleep(Duration::from_micros(100));
        }
        wait_for_log(&log, "learning frozen (SIGUSR1)", Duration::from_secs(10));
        daemon.signal(libc::SIGTERM);
        assert!(daemon.wait(Duration::from_secs(10)), "{}", log_text(&log));
        let (_, frozen) = inspect(&checkpoint).unwrap();
        assert!(frozen, "round {round}: the SIGUSR1 freeze was lost");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A second daemon on a checkpoint path in use stops at once, naming the holder; the first is
/// undisturbed and its state is what survives.
#[test]
fn a_second_daemon_on_the_same_checkpoint_is_refused() {
    let dir = scratch("state-two-daemons");
    let file = recording(&dir, 3000, 0.01, 7);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let checkpoint = dir.join("shared.ckpt");
    let log = dir.join("first.log");
    let mut first = spawn_daemon(
        &replay_args(&file, &ground, &checkpoint, "0.2"),
        &dir,
        "info",
        &log,
    );
    collect_attitude(&ground, Duration::from_secs(20), |p| {
        p.last().is_some_and(|a| a.samples_learned > 0)
    });
    wait_for_log(&log, "link up", Duration::from_secs(10));
    let second_ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let second = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .arg("run")
        .args(replay_args(&file, &second_ground, &checkpoint, "0.2"))
        .current_dir(&dir)
        .output()
        .unwrap();
    let message = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "the second daemon ran: {message}");
    assert!(
        message.contains(&format!("in use by another stu-hil (pid {},", first.0.id())),
        "{message}"
    );
    // The first keeps running and learning; its final checkpoint holds all it learned.
    let packets = collect_attitude(&ground, Duration::from_secs(5), |p| p.len() >= 20);
    let learned = packets.last().unwrap().samples_learned;
    first.signal(libc::SIGTERM);
    assert!(first.wait(Duration::from_secs(10)), "{}", log_text(&log));
    let (saved, _) = inspect(&checkpoint).unwrap();
    assert!(saved >= learned, "{saved} < {learned}");
    // The lock is released with the process: a daemon can take the path over now.
    let log3 = dir.join("third.log");
    let mut third = spawn_daemon(
        &replay_args(&file, &ground, &checkpoint, "0.2"),
        &dir,
        "info",
        &log3,
    );
    let text = wait_for_log(&log3, "resumed from", Duration::from_secs(10));
    assert!(
        text.contains(&format!("({saved} samples learned")),
        "{text}"
    );
    third.signal(libc::SIGTERM);
    assert!(third.wait(Duration::from_secs(10)));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A checkpoint that cannot be written is an error in the log each time, counted in the status
/// line, and a failed final checkpoint makes the exit status non-zero.
#[test]
fn a_checkpoint_that_cannot_be_written_is_loud_and_fails_the_exit() {
    let dir = scratch("state-unwritable");
    let file = recording(&dir, 3000, 0.01, 8);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let state = dir.join("state");
    let checkpoint = state.join("model.ckpt");
    let log = dir.join("daemon.log");
    let mut args = replay_args(&file, &ground, &checkpoint, "0.2");
    args.extend([s("--status-every"), s("0.5")]);
    let mut daemon = spawn_daemon(&args, &dir, "info", &log);
    wait_for_log(&log, "link up", Duration::from_secs(10));
    assert!(state.is_dir(), "the checkpoint directory was not created");
    // The directory goes away under the running daemon: every save now fails.
    // (Retried: a save may create its temporary file while the directory is being emptied.)
    let deadline = Instant::now() + Duration::from_secs(5);
    while let Err(e) = std::fs::remove_dir_all(&state) {
        assert!(Instant::now() < deadline, "{e}");
    }
    let text = wait_for_log(
        &log,
        "checkpoint failed (1 so far)",
        Duration::from_secs(10),
    );
    assert!(text.contains("No such file or directory"), "{text}");
    let deadline = Instant::now() + Duration::from_secs(10);
    while !log_text(&log)
        .lines()
        .any(|l| l.contains("status:") && checkpoint_failures_shown(l) > 0)
    {
        assert!(Instant::now() < deadline, "{}", log_text(&log));
        std::thread::sleep(Duration::from_millis(50));
    }
    let status = stop(&mut daemon);
    let text = log_text(&log);
    assert!(
        !status.success(),
        "exit 0 after a failed final checkpoint:\n{text}"
    );
    assert!(text.contains("final checkpoint failed"), "{text}");
    // A checkpoint directory that cannot be created stops the start.
    std::fs::write(dir.join("plain-file"), b"x").unwrap();
    let start = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .arg("run")
        .args(replay_args(
            &file,
            &ground,
            &dir.join("plain-file/model.ckpt"),
            "1",
        ))
        .output()
        .unwrap();
    assert!(!start.status.success());
    let message = String::from_utf8_lossy(&start.stderr);
    assert!(
        message.contains("cannot create the checkpoint directory"),
        "{message}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Under a file-size limit below the checkpoint's size (`ulimit -f 300`: 300 KiB), a write past
/// it is an error the daemon reports (SIGXFSZ, whose default action kills the process with
/// nothing logged, is ignored): every save fails loudly, no temporary file stays, the daemon
/// runs on and the failed final save fails the exit.
#[test]
fn a_file_size_limit_fails_the_checkpoints_loudly_instead_of_killing_the_daemon() {
    use std::os::unix::process::CommandExt;
    let dir = scratch("state-fsize");
    let file = recording(&dir, 3000, 0.01, 9);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let checkpoint = dir.join("model.ckpt");
    let log = dir.join("daemon.log");
    let mut args = replay_args(&file, &ground, &checkpoint, "0.5");
    args.extend([s("--status-every"), s("0.5")]);
    let mut command = DaemonBuilder::default()
        .args(&args)
        .cwd(&dir)
        .log(&log, "info")
        .command();
    // SAFETY: setrlimit is async-signal-safe; it only lowers this child's own limit.
    unsafe {
        command.pre_exec(|| {
            let limit = libc::rlimit {
                rlim_cur: 300 * 1024,
                rlim_max: 300 * 1024,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &limit) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
    let mut daemon = Daemon(command.spawn().unwrap());
    let text = wait_for_log(
        &log,
        "checkpoint failed (1 so far)",
        Duration::from_secs(20),
    );
    assert!(text.contains("File too large"), "{text}");
    // Still running after the failed save, and saying so in its status line.
    wait_for_log(
        &log,
        "checkpoint failed (2 so far)",
        Duration::from_secs(20),
    );
    assert!(daemon.0.try_wait().unwrap().is_none(), "the daemon died");
    assert!(
        temporaries(&checkpoint).is_empty(),
        "{:?}",
        temporaries(&checkpoint)
    );
    let status = stop(&mut daemon);
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(status.signal(), None, "killed by a signal: {status:?}");
    assert!(!status.success(), "exit 0 after a failed final checkpoint");
    assert!(log_text(&log).contains("final checkpoint failed"));
    assert!(temporaries(&checkpoint).is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

/// SIGTERM, then the exit status (bounded wait).
fn stop(daemon: &mut Daemon) -> std::process::ExitStatus {
    daemon.signal(libc::SIGTERM);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(status) = daemon.0.try_wait().unwrap() {
            return status;
        }
        assert!(Instant::now() < deadline, "no exit");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Temporary files a killed writer left beside `checkpoint`.
fn temporaries(checkpoint: &Path) -> Vec<String> {
    let name = checkpoint
        .file_name()
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    std::fs::read_dir(checkpoint.parent().unwrap())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&name) && n.ends_with(".tmp"))
        .collect()
}

/// 100 `kill -9` at random points while the daemon saves back to back (`checkpoint.every_s`
/// far below the time a save takes). After each: `model inspect` reads the checkpoint under
/// its own name and it holds at least the samples of the last save the daemon had logged as
/// complete; the restart resumes from that file (never `.prev`) with at least those samples,
/// and removes the temporary files the killed writer left.
#[test]
fn kill_9_while_saving_never_loses_the_checkpoint() {
    const KILLS: usize = 100;
    let dir = scratch("state-kill9");
    let file = recording(&dir, 400, 0.005, 9);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let checkpoint = dir.join("model.ckpt");
    let args = replay_args(&file, &ground, &checkpoint, "0.0001");
    // Deterministic kill delays, 0-150 ms after the input is up (a 64-bit LCG).
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut delay_us = || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (state >> 33) % 150_000
    };
    let mut failures: Vec<String> = Vec::new();
    let (mut resumed, mut with_temporary) = (0usize, 0usize);
    // Samples of the last save logged complete before the latest kill.
    let mut last_completed: Option<u64> = None;
    let mut had_temporaries = false;
    for kill in 0..=KILLS {
        let log = dir.join(format!("daemon-{kill}.log"));
        let mut daemon = spawn_daemon(&args, &dir, "debug", &log);
        let text = wait_for_log(&log, "link up", Duration::from_secs(10));
        let resume = text.lines().find(|l| l.contains("resumed from"));
        match (kill, last_completed, resume) {
            (0, _, _) => {}
            (_, None, _) => failures.push(format!("kill {}: no save logged", kill - 1)),
            (_, Some(expected), Some(line)) => {
                let samples = number_after(line, " (").unwrap_or(0);
                if !line.contains(&format!("resumed from {} (", checkpoint.display())) {
                    failures.push(format!("restart {kill}: {line}"));
                } else if samples < expected {
                    failures.push(format!("restart {kill}: {samples} < {expected} samples"));
                } else {
                    resumed += 1;
                }
            }
            (_, Some(_), None) => failures.push(format!("restart {kill}: no resume:\n{text}")),
        }
        if had_temporaries && !text.contains("left by a checkpoint writer that was killed") {
            failures.push(format!("restart {kill}: stale temporaries not removed"));
        }
        if kill == KILLS {
            daemon.signal(libc::SIGTERM);
            assert!(daemon.wait(Duration::from_secs(10)), "{}", log_text(&log));
            break;
        }
        if kill == 0 {
            // The first run saves once before it is killed, so every restart has a checkpoint
            // to resume from.
            wait_for_log(&log, "checkpoint 1 written", Duration::from_secs(10));
        }
        std::thread::sleep(Duration::from_micros(delay_us()));
        let completed = log_text(&log)
            .lines()
            .rev()
            .filter(|l| l.contains("checkpoint ") && l.contains(" written ("))
            .find_map(|l| number_after(l, " written ("));
        daemon.signal(libc::SIGKILL);
        let _ = daemon.0.wait();
        last_completed = completed.or(last_completed);
        had_temporaries = !temporaries(&checkpoint).is_empty();
        with_temporary += usize::from(had_temporaries);
        match (inspect(&checkpoint), last_completed) {
            (Ok((samples, _)), Some(expected)) if samples < expected => {
                failures.push(format!(
                    "kill {kill}: {samples} < {expected} samples on disk"
                ));
            }
            (Err(e), Some(_)) => failures.push(format!("kill {kill}: unreadable: {e}")),
            // Or killed before its first save: nothing to keep yet.
            _ => {}
        }
    }
    eprintln!(
        "{KILLS} kill -9: {resumed} resumed with at least the last completed checkpoint, {} \
         failures, {with_temporary} with a save's temporary file on disk",
        failures.len()
    );
    assert!(failures.is_empty(), "{failures:#?}");
    assert_eq!(resumed, KILLS);
    // The kills land inside saves, not only between them.
    assert!(with_temporary >= 5, "{with_temporary}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A checkpoint written by the build that defined format 1 (tests/fixtures/checkpoint-v1)
/// loads in this one and means the same: `model inspect` and `model export-grid` say what that
/// build said, and a daemon of the same layout resumes from it.
#[test]
fn a_format_1_checkpoint_from_an_older_build_still_loads() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/checkpoint-v1");
    let dir = scratch("state-format-1");
    let ckpt = dir.join("model-v1.ckpt");
    std::fs::copy(fixtures.join("model-v1.ckpt"), &ckpt).unwrap();
    let inspect_out = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["model", "inspect"])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(inspect_out.status.success());
    let then = std::fs::read_to_string(fixtures.join("inspect.txt")).unwrap();
    let now = String::from_utf8_lossy(&inspect_out.stdout).into_owned();
    // The first line names the file, which is elsewhere now; the memory line grew with format 2
    // (node statistics and their lattices), which is the migration, not a change of meaning; the
    // format line is newer than the record of what the old build said.
    let meaning = |text: &str| -> Vec<String> {
        text.lines()
            .skip(1)
            .filter(|l| !l.starts_with("memory") && !l.starts_with("format"))
            .map(str::to_string)
            .collect()
    };
    assert_eq!(meaning(&now), meaning(&then));
    let grid = dir.join("grid.csv");
    let export = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(["model", "export-grid"])
        .arg(&ckpt)
        .arg("--out")
        .arg(&grid)
        .args(["--grid-step", "64"])
        .output()
        .unwrap();
    assert!(export.status.success());
    let parse = |text: &str| -> Vec<Vec<f64>> {
        text.lines()
            .skip(1)
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect()
    };
    let (then, now) = (
        parse(&std::fs::read_to_string(fixtures.join("grid-64px.csv")).unwrap()),
        parse(&std::fs::read_to_string(&grid).unwrap()),
    );
    assert_eq!(then.len(), 81);
    assert_eq!(then.len(), now.len());
    for (a, b) in then.iter().zip(&now) {
        assert_eq!(a.len(), 4);
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= 1e-6, "{a:?} vs {b:?}");
        }
    }
    // The daemon resumes from it (same layout as when it was written).
    let file = recording(&dir, 50, 0.01, 10);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let log = dir.join("daemon.log");
    let mut args = replay_args(&file, &ground, &ckpt, "100");
    args.extend([s("--set"), s("model.grid_step_px=32")]);
    let mut daemon = spawn_daemon(&args, &dir, "info", &log);
    assert!(daemon.wait(Duration::from_secs(20)), "{}", log_text(&log));
    let text = log_text(&log);
    assert!(text.contains("(9817 samples learned, sigma"), "{text}");
    let (saved, _) = inspect(&ckpt).unwrap();
    assert!(saved > 9817, "{saved}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// M of the status line's `| checkpoints N failed M` field (0 when the field is absent).
fn checkpoint_failures_shown(status_line: &str) -> u64 {
    status_line
        .split(" | ")
        .find_map(|field| field.strip_prefix("checkpoints "))
        .and_then(|rest| rest.split_whitespace().nth(2))
        .and_then(|m| m.parse().ok())
        .unwrap_or(0)
}

/// The S-curve term (`model.s_curve`, checkpoint section `PHAS`) is state like the map: a
/// restart resumes it from the checkpoint instead of learning it again from nothing.
#[test]
fn a_restart_resumes_the_s_curve_term_from_the_checkpoint() {
    let dir = scratch("state-s-curve");
    let file = dir.join("capture.bin");
    record(
        &file,
        &[
            "--exposures",
            "1500",
            "--exposure-interval",
            "0.01",
            "--seed",
            "8",
            "--s-curve-px",
            "0.03",
        ],
    );
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let checkpoint = dir.join("model.ckpt");
    let mut args = replay_args(&file, &ground, &checkpoint, "100000");
    args.extend([s("--set"), s("model.s_curve=true")]);
    let first_log = dir.join("first.log");
    let mut first = spawn_daemon(&args, &dir, "info", &first_log);
    let packets = collect_attitude(&ground, Duration::from_secs(30), |p| {
        p.last().is_some_and(|a| a.samples_learned > 5_000)
    });
    assert!(packets.last().map_or(0, |a| a.samples_learned) > 5_000);
    first.signal(libc::SIGTERM);
    assert!(
        first.wait(Duration::from_secs(10)),
        "{}",
        log_text(&first_log)
    );
    assert!(checkpoint.exists(), "{}", log_text(&first_log));
    let second_log = dir.join("second.log");
    let mut second = spawn_daemon(&args, &dir, "info", &second_log);
    let text = wait_for_log(
        &second_log,
        "S-curve term resumed from the checkpoint",
        Duration::from_secs(20),
    );
    second.signal(libc::SIGTERM);
    assert!(second.wait(Duration::from_secs(10)));
    // The resumed term carries what the first run learned: a first harmonic near the 0.03 px
    // the emulator injected, not the zero of a fresh term.
    let line = text
        .lines()
        .find(|l| l.contains("S-curve term resumed"))
        .unwrap_or_default();
    let amplitudes: Vec<f64> = line
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .filter_map(|t| t.parse().ok())
        .filter(|v: &f64| *v < 1.0)
        .collect();
    assert!(
        amplitudes.len() >= 2 && amplitudes.iter().all(|a| *a > 0.01),
        "{line}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
