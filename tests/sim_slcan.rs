//! stu-sim as a USB-CAN adapter in slcan mode on a pty: the host handshake (version, serial
//! number, bit rate, open) is answered as ICD-CAN §5 says, frames flow only while the channel
//! is open, and the frames decode with the protocol crate's slcan/CAN decoder and agree with
//! the truth CSV.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;

use std::io::Write;
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use sim_support::*;
use stu_protocols::slcan::SlcanCanDecoder;
use stu_protocols::{TelemetryDecoder, TelemetryEvent};

/// Adapter output split into items: lines without their CR, and BEL as `"\x07"`.
struct Lines {
    rx: Receiver<Vec<u8>>,
    partial: Vec<u8>,
    raw: Vec<u8>,
}

impl Lines {
    fn next(&mut self, timeout: Duration) -> Option<Vec<u8>> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(i) = self.partial.iter().position(|&b| b == b'\r' || b == 0x07) {
                let mut item: Vec<u8> = self.partial.drain(..=i).collect();
                if item.last() == Some(&b'\r') {
                    item.pop();
                }
                return Some(item);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            let chunk = self.rx.recv_timeout(left).ok()?;
            self.raw.extend_from_slice(&chunk);
            self.partial.extend_from_slice(&chunk);
        }
    }

    /// Items up to and including the first that is not a frame line; returns (frames, reply).
    fn reply(&mut self) -> (usize, Vec<u8>) {
        let mut frames = 0;
        loop {
            let item = self.next(Duration::from_secs(10)).expect("a reply");
            if matches!(item.first(), Some(b'T' | b't' | b'R' | b'r')) {
                frames += 1;
            } else {
                return (frames, item);
            }
        }
    }
}

#[test]
fn slcan_pty_handshake_frames_only_while_open_and_truth_agreement() {
    let dir = scratch("slcan");
    let truth = dir.join("truth.csv");
    let sim = Sim::spawn(&[
        "--slcan",
        "pty",
        "--rate",
        "50",
        "--exposures",
        "150",
        "--seed",
        "21",
        "--slew-rate",
        "1",
        "--truth",
        truth.to_str().unwrap(),
    ]);
    let pty = sim.wait_line("stu-sim: slcan pty", Duration::from_secs(20));
    let mut port = open_tty(std::path::Path::new(&pty));
    let mut lines = Lines {
        rx: reader(port.try_clone().unwrap()),
        partial: Vec::new(),
        raw: Vec::new(),
    };
    let mut cmd = |c: &[u8]| port.write_all(c).unwrap();

    // Closed adapter: version, serial number, open without a bit rate fails, close fails.
    cmd(b"V\r");
    assert_eq!(lines.reply(), (0, b"V1013".to_vec()));
    cmd(b"N\r");
    assert_eq!(lines.reply(), (0, b"NSTU1".to_vec()));
    cmd(b"O\r");
    assert_eq!(lines.reply(), (0, vec![0x07]));
    // The host start-up sequence of ICD-CAN §5.4: C (BEL, already closed), S6, O.
    cmd(&SlcanCanDecoder::open_sequence(
        stu_protocols::slcan::Bitrate::K500,
    ));
    assert_eq!(lines.reply(), (0, vec![0x07]));
    assert_eq!(lines.reply(), (0, vec![]));
    assert_eq!(lines.reply(), (0, vec![]));
    let opened_at = lines.raw.len();
    // Frames now flow; wait for the HEADER frames (ICD-CAN ID_HEADER) of 10 exposures.
    let mut headers = 0;
    while headers < 10 {
        let item = lines
            .next(Duration::from_secs(10))
            .expect("frames while open");
        assert!(matches!(item.first(), Some(b'T')), "{item:?}");
        headers += usize::from(item.starts_with(b"T01B70010"));
    }
    cmd(b"C\r");
    let (_, reply) = lines.reply();
    assert_eq!(reply, Vec::<u8>::new(), "close acknowledged");
    let closed_at = lines.raw.len() - lines.partial.len();
    // After the close reply nothing but replies may come: ask for the version as a marker.
    cmd(b"V\r");
    assert_eq!(
        lines.reply(),
        (0, b"V1013".to_vec()),
        "no frames after close"
    );
    drop(port);
    drop(lines.rx);
    assert!(sim.wait(Duration::from_secs(30)));

    // Decode the open window with the protocol crate and compare with the truth.
    let window = &lines.raw[opened_at..closed_at];
    let mut dec = SlcanCanDecoder::default();
    let mut ev = Vec::new();
    dec.push(window, 0, &mut ev);
    let exps: Vec<_> = ev
        .into_iter()
        .filter_map(|e| match e {
            TelemetryEvent::Exposure(x) => Some(x),
            _ => None,
        })
        .collect();
    assert!(exps.len() >= 8, "{} exposures", exps.len());
    let (_, rows) = read_truth(&truth);
    let truth = by_exposure(&rows);
    // Every decoded exposure is compared, except one with no star on the detector, which has
    // no truth rows (sim/README.md, truth CSV).
    let mut compared = 0;
    for e in &exps {
        if let Some(rows) = truth.get(&u64::from(e.counter)) {
            assert_eq!(rows[0].s("delivered"), "1");
            assert_matches_truth(e, rows);
            compared += 1;
        } else {
            assert!(
                e.stars.is_empty(),
                "exposure {} has no truth rows",
                e.counter
            );
        }
    }
    assert!(
        compared >= 8,
        "{compared} of {} exposures compared",
        exps.len()
    );
    // Exposures before the open were not delivered (the adapter was closed). The one just
    // before the first decoded exposure may straddle the open: its later frames go out (the
    // emulator counts it delivered) but without its header frame no decoder keeps it.
    let first = u64::from(exps[0].counter);
    assert!(first > 0);
    for (k, rows) in truth.range(..first - 1) {
        assert_eq!(
            rows[0].s("delivered"),
            "0",
            "exposure {k} sent while closed"
        );
    }
}
