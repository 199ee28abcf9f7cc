//! stu-sim on SocketCAN. This machine's kernel has no SocketCAN, so the test checks at run time
//! whether a vcan interface can be opened and prints why it skips when it cannot; where one
//! exists, the frames read back from the bus reassemble into exposures that agree with the truth.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;
mod skip_support;

use std::time::{Duration, Instant};

use sim_support::*;
use socketcan::{EmbeddedFrame, Socket};
use stu_protocols::can::{CanFrame, CanReassembler};
use stu_protocols::TelemetryEvent;

const IFACE: &str = "vcan0";

#[test]
fn can_frames_on_vcan_agree_with_truth_or_skip() {
    let bus = match socketcan::CanSocket::open(IFACE) {
        Ok(s) => s,
        Err(e) => {
            skip_support::impossible(
                "sim_can::can_frames_on_vcan_agree_with_truth_or_skip",
                &format!(
                    "cannot open SocketCAN interface {IFACE}: {e} (this kernel has no \
                     SocketCAN/vcan; `ip link add dev vcan0 type vcan && ip link set up vcan0` \
                     where it does)"
                ),
            );
            // The emulator must fail cleanly, with a message naming the interface.
            let out = std::process::Command::new(env!("CARGO_BIN_EXE_stu-sim"))
                .args(["--can", IFACE, "--exposures", "1"])
                .output()
                .unwrap();
            assert!(!out.status.success());
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(
                err.contains("CAN interface") && err.contains(IFACE),
                "{err}"
            );
            return;
        }
    };
    bus.set_read_timeout(Duration::from_millis(200)).unwrap();
    let dir = scratch("can");
    let truth = dir.join("truth.csv");
    let sim = Sim::spawn(&[
        "--can",
        IFACE,
        "--rate",
        "50",
        "--exposures",
        "50",
        "--truth",
        truth.to_str().unwrap(),
    ]);
    sim.wait_line("stu-sim: can", Duration::from_secs(20));
    let mut reasm = CanReassembler::default();
    let mut ev = Vec::new();
    let start = Instant::now();
    let deadline = start + Duration::from_secs(20);
    let mut exposures = Vec::new();
    while exposures.len() < 20 && Instant::now() < deadline {
        let Ok(f) = bus.read_frame() else { continue };
        let id = match f.id() {
            socketcan::Id::Extended(id) => id.as_raw(),
            socketcan::Id::Standard(id) => u32::from(id.as_raw()),
        };
        if let Ok(frame) = CanFrame::new_extended(id, f.data()) {
            let now = start.elapsed().as_micros() as u64;
            reasm.push(&frame, now, &mut ev);
        }
        for e in ev.drain(..) {
            if let TelemetryEvent::Exposure(x) = e {
                exposures.push(x);
            }
        }
    }
    assert!(sim.wait(Duration::from_secs(30)));
    assert!(
        exposures.len() >= 20,
        "{} exposures from {IFACE}",
        exposures.len()
    );
    let (_, rows) = read_truth(&truth);
    let truth = by_exposure(&rows);
    // Every decoded exposure is compared, except one with no star on the detector, which has
    // no truth rows (sim/README.md, truth CSV).
    let mut compared = 0;
    for e in &exposures {
        if let Some(rows) = truth.get(&u64::from(e.counter)) {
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
        compared >= 20,
        "{compared} of {} exposures compared",
        exposures.len()
    );
}
