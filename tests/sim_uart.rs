//! stu-sim over a UART pty: what a daemon reads from the pty (through `--link`) decodes with
//! the protocol crate's UART decoder and agrees with the emulator's truth CSV; the port
//! survives its peer closing and reopening, and the reopen fault re-points the link.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;

use std::time::Duration;

use sim_support::*;
use stu_protocols::uart::UartDecoder;
use stu_protocols::{TelemetryDecoder, TelemetryEvent};

fn decode(bytes: &[u8]) -> (Vec<stu_protocols::Exposure>, u64) {
    let mut d = UartDecoder::new();
    let mut ev = Vec::new();
    d.push_bytes(bytes, &mut ev);
    let mut exps = Vec::new();
    let mut bad = 0;
    for e in ev {
        match e {
            TelemetryEvent::Exposure(x) => exps.push(x),
            TelemetryEvent::BadFrame(_) => bad += 1,
            TelemetryEvent::Message { .. } => bad += 1,
        }
    }
    (exps, bad)
}

#[test]
fn uart_pty_stream_decodes_and_agrees_with_truth() {
    let dir = scratch("uart");
    let link = dir.join("stu0");
    let truth = dir.join("truth.csv");
    let sim = Sim::spawn(&[
        "--uart",
        "pty",
        "--link",
        link.to_str().unwrap(),
        "--rate",
        "50",
        "--exposures",
        "100",
        "--slew-rate",
        "2",
        "--seed",
        "11",
        "--truth",
        truth.to_str().unwrap(),
    ]);
    let pty = sim.wait_line("stu-sim: uart pty", Duration::from_secs(20));
    let linked = sim.wait_line("stu-sim: link", Duration::from_secs(5));
    assert!(linked.ends_with(&pty), "{linked} vs {pty}");
    assert_eq!(std::fs::read_link(&link).unwrap().to_str().unwrap(), pty);
    // Open the symlink as a daemon would open a USB-serial adapter's device node.
    let rx = reader(open_tty(&link));
    let bytes = read_all(&rx, Duration::from_secs(30));
    assert!(sim.wait(Duration::from_secs(30)));
    assert!(!link.exists(), "the link is removed at the end");

    let (exps, bad) = decode(&bytes);
    assert_eq!(bad, 0, "a clean stream has no bad frames");
    assert!(exps.len() >= 20, "only {} exposures decoded", exps.len());
    let (header, rows) = read_truth(&truth);
    // protocols/csv-formats.md §5, in order, then the emulator's extra columns.
    let spec = [
        "exposure",
        "time_us",
        "hip",
        "x_true_px",
        "y_true_px",
        "x_dist_px",
        "y_dist_px",
        "x_meas_px",
        "y_meas_px",
        "b_v",
        "ccd_temp_c",
        "optics_temp_c",
        "q_stu_icrs_w",
        "q_stu_icrs_x",
        "q_stu_icrs_y",
        "q_stu_icrs_z",
    ];
    assert_eq!(&header[..spec.len()], &spec);
    let truth = by_exposure(&rows);
    let mut delivered_in_truth = truth
        .values()
        .filter(|r| r[0].s("delivered") == "1")
        .count();
    for e in &exps {
        if e.stars.is_empty() {
            delivered_in_truth += 1; // no truth rows for an empty field
            continue;
        }
        let rows = &truth[&u64::from(e.counter)];
        assert_eq!(rows[0].s("delivered"), "1");
        assert_eq!(rows[0].s("fault"), "none");
        assert_matches_truth(e, rows);
        let att = e.attitude.expect("tracker attitude present by default");
        assert!(att.valid == (e.stars.len() >= 3));
        // 5 arcsec cross-boresight, 40 arcsec roll, 1 sigma: 200 arcsec is far outside.
        assert!(attitude_error_arcsec(att.q_stu_icrs, &rows[0]) < 200.0);
    }
    assert_eq!(
        exps.len(),
        delivered_in_truth,
        "every delivered exposure was read"
    );
    // Counters increase by one while the reader is attached.
    for w in exps.windows(2) {
        assert_eq!(w[1].counter, w[0].counter + 1);
    }
    // The truth distortion stays within the paper amplitude plus the small thermal terms.
    for r in &rows {
        let dx = r.f("x_dist_px") - r.f("x_true_px");
        let dy = r.f("y_dist_px") - r.f("y_true_px");
        assert!(dx.abs() < 0.2 && dy.abs() < 0.2, "{dx} {dy}");
    }
}

#[test]
fn survives_the_peer_closing_and_reopening() {
    let sim = Sim::spawn(&[
        "--uart",
        "pty",
        "--rate",
        "50",
        "--exposures",
        "200",
        "--seed",
        "5",
    ]);
    let pty = sim.wait_line("stu-sim: uart pty", Duration::from_secs(20));
    for round in 0..3 {
        let f = open_tty(std::path::Path::new(&pty));
        let rx = reader(f.try_clone().unwrap());
        let mut d = UartDecoder::new();
        let mut got = 0;
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while got < 3 {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let chunk = rx.recv_timeout(left).expect("frames after reopen");
            let mut ev = Vec::new();
            d.push_bytes(&chunk, &mut ev);
            got += ev
                .iter()
                .filter(|e| matches!(e, TelemetryEvent::Exposure(_)))
                .count();
        }
        // The first frame after an open is whole: the emulator writes only to a present peer.
        assert_eq!(d.stats().total_bad(), 0, "round {round}");
        drop(f); // the reader thread's clone keeps it open until we drop both
        drop(rx);
    }
    // Still alive after three opens and closes.
    assert!(sim.wait(Duration::from_secs(30)));
}

#[test]
fn reopen_fault_creates_a_new_pty_and_repoints_the_link() {
    let dir = scratch("reopen");
    let link = dir.join("stu0");
    let sim = Sim::spawn(&[
        "--uart",
        "pty",
        "--link",
        link.to_str().unwrap(),
        "--rate",
        "50",
        "--exposures",
        "120",
        "--reopen-every",
        "0.6",
        "--reopen-gap",
        "0.2",
    ]);
    let first = sim.wait_line("stu-sim: uart pty", Duration::from_secs(20));
    sim.wait_line("stu-sim: link", Duration::from_secs(5));
    let second = sim.wait_line("stu-sim: uart pty", Duration::from_secs(10));
    let linked = sim.wait_line("stu-sim: link", Duration::from_secs(5));
    assert_ne!(first, second, "a reopen is a brand-new pty");
    assert!(linked.ends_with(&second));
    // The link points at the new pty, and it delivers frames.
    let target = std::fs::read_link(&link).unwrap();
    assert_eq!(target.to_str().unwrap(), second);
    let rx = reader(open_tty(&link));
    let chunk = rx
        .recv_timeout(Duration::from_secs(10))
        .expect("frames on the new pty");
    assert!(!chunk.is_empty());
    drop(rx);
    assert!(sim.wait(Duration::from_secs(30)));
}

#[test]
fn uart_device_path_is_opened_like_a_usb_serial_adapter() {
    // A pty pair made by the test stands in for a USB-serial adapter: stu-sim opens the slave
    // path as a DEVICE, the test reads the master.
    use std::io::Read;
    let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
    let path = serialport::SerialPort::name(&slave).expect("slave name");
    drop(slave);
    let sim = Sim::spawn(&["--uart", &path, "--rate", "50", "--exposures", "40"]);
    sim.wait_line("stu-sim: uart device", Duration::from_secs(20));
    serialport::SerialPort::set_timeout(&mut master, Duration::from_millis(200)).unwrap();
    let mut d = UartDecoder::new();
    let mut got = 0;
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let mut buf = [0u8; 4096];
    while got < 10 && std::time::Instant::now() < deadline {
        if let Ok(n) = master.read(&mut buf) {
            let mut ev = Vec::new();
            d.push_bytes(&buf[..n], &mut ev);
            got += ev
                .iter()
                .filter(|e| matches!(e, TelemetryEvent::Exposure(_)))
                .count();
        }
    }
    assert!(got >= 10, "{got} exposures through the device path");
    assert!(sim.wait(Duration::from_secs(30)));
}
