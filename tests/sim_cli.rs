//! stu-sim's command line: `--help` documents every option, bad values are refused with a
//! message naming the option, and the default `stu-sim --uart pty` runs as a 10 Hz tracker.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;

use std::process::Command;
use std::time::{Duration, Instant};

use sim_support::*;
use stu_protocols::uart::UartDecoder;
use stu_protocols::TelemetryEvent;

#[test]
fn help_documents_every_option() {
    let out = Command::new(env!("CARGO_BIN_EXE_stu-sim"))
        .arg("--help")
        .output()
        .unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for opt in [
        "--uart",
        "--slcan",
        "--can",
        "--out-file",
        "--out-protocol",
        "--link",
        "--baud",
        "--ref-udp",
        "--ref-attitude",
        "--rate",
        "--exposure-interval",
        "--exposures",
        "--duration",
        "--seed",
        "--epoch",
        "--profile",
        "--ra",
        "--dec",
        "--roll",
        "--slew-rate",
        "--slew-axis",
        "--jitter-arcsec",
        "--script",
        "--mount-deg",
        "--misalign-arcsec",
        "--vmag-max",
        "--fov-deg",
        "--pixels",
        "--paper-stars",
        "--distortion",
        "--distortion-grid",
        "--amplitude-px",
        "--plate-scale-ppm-per-c",
        "--ccd-shift-px-per-c",
        "--ccd-temp-c",
        "--ccd-temp-amp-c",
        "--optics-temp-c",
        "--optics-temp-amp-c",
        "--orbit-period-s",
        "--optics-lag-s",
        "--nea-px",
        "--nea-ref-mag",
        "--s-curve-px",
        "--mag-noise",
        "--attitude-noise-arcsec",
        "--no-tracker-attitude",
        "--truth",
        "--corrupt-rate",
        "--drop-rate",
        "--garbage-rate",
        "--garbage-max",
        "--truncate-rate",
        "--misid-rate",
        "--reopen-every",
        "--reopen-gap",
    ] {
        assert!(help.contains(opt), "--help does not mention {opt}");
    }
}

#[test]
fn bad_values_are_refused_with_the_option_named() {
    for (args, needle) in [
        (vec!["--uart", "pty", "--drop-rate", "1.5"], "--drop-rate"),
        (
            vec!["--uart", "pty", "--slcan", "pty"],
            "at most one live transport",
        ),
        (vec!["--uart", "pty", "--profile", "spin"], "--profile"),
        (
            vec!["--uart", "pty", "--distortion", "wobbly"],
            "--distortion",
        ),
        (vec!["--out-file", "/nonexistent-dir/x.bin"], "--out-file"),
        (
            vec!["--uart", "/nonexistent/ttyUSB9"],
            "/nonexistent/ttyUSB9",
        ),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_stu-sim"))
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn uart_pty_alone_is_a_10_hz_tracker() {
    let sim = Sim::spawn(&["--uart", "pty"]);
    let pty = sim.wait_line("stu-sim: uart pty", Duration::from_secs(20));
    let rx = reader(open_tty(std::path::Path::new(&pty)));
    let mut d = UartDecoder::new();
    let mut times = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(15);
    while times.len() < 12 {
        let left = deadline.saturating_duration_since(Instant::now());
        let chunk = rx
            .recv_timeout(left)
            .expect("exposures at the default rate");
        let mut ev = Vec::new();
        d.push_bytes(&chunk, &mut ev);
        for e in ev {
            if let TelemetryEvent::Exposure(x) = e {
                times.push((Instant::now(), x.time_us));
            }
        }
    }
    // Tracker clock: 100 ms per exposure. On the wall clock the emulator is paced, never ahead
    // of its rate: 10 intervals take at least 0.8 s (a bound below only; a loaded machine may
    // deliver later, which is not the emulator's to promise).
    for w in times.windows(2) {
        assert_eq!(w[1].1 - w[0].1, 100_000);
    }
    let wall = times[11].0.duration_since(times[1].0).as_secs_f64();
    assert!(
        wall >= 0.8,
        "10 intervals took only {wall} s: faster than 10 Hz"
    );
    // sim is killed on drop: a tracker without --exposures runs until stopped.
}

#[test]
fn sigterm_stops_cleanly_and_removes_the_link() {
    let dir = scratch("sigterm");
    let link = dir.join("stu0");
    let sim = Sim::spawn(&["--uart", "pty", "--link", link.to_str().unwrap()]);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    assert!(link.symlink_metadata().is_ok());
    let pid = sim.child.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let done = sim.wait_line("stu-sim: done", Duration::from_secs(10));
    assert!(done.starts_with("exposures="), "{done}");
    assert!(sim.wait(Duration::from_secs(10)));
    assert!(link.symlink_metadata().is_err(), "link removed");
}
