//! Fuzz target: arbitrary CAN frames (10 input bytes each: 4 id, 1 flags/len, up to 8 data
//! truncated to the length, time step) into the reassembler (ICD-CAN §4).
#![no_main]

use libfuzzer_sys::fuzz_target;
use stu_protocols::can::{CanFrame, CanReassembler, ID_HEADER};

fuzz_target!(|data: &[u8]| {
    let mut r = CanReassembler::new(5_000);
    let mut out = Vec::new();
    let mut now = 0u64;
    for rec in data.chunks(14) {
        let [a, b, c, d, flags, dt, payload @ ..] = rec else {
            continue;
        };
        // Bias identifiers towards the protocol's so the reassembly paths are reached.
        let id = (ID_HEADER & !0x3F) | (u32::from_be_bytes([*a, *b, *c, *d]) & 0x3F);
        let id = if flags & 0x80 != 0 {
            u32::from_be_bytes([*a, *b, *c, *d]) & 0x1FFF_FFFF
        } else {
            id
        };
        let len = usize::from(flags & 0x0F).min(8).min(payload.len());
        now += u64::from(*dt) * 100;
        if let Ok(f) = CanFrame::new_extended(id, &payload[..len]) {
            r.push(&f, now, &mut out);
        }
    }
    r.poll_timeouts(now + 1_000_000, &mut out);
    assert!(!r.in_progress());
});
