//! Fuzz target: arbitrary bytes through the slcan host decoder with CAN reassembly and through
//! the emulated adapter (ICD-CAN §5).
#![no_main]

use libfuzzer_sys::fuzz_target;
use stu_protocols::slcan::{SlcanAdapter, SlcanCanDecoder};
use stu_protocols::TelemetryDecoder;

fuzz_target!(|data: &[u8]| {
    let mut dec = SlcanCanDecoder::new(1_000);
    let mut out = Vec::new();
    for (i, c) in data.chunks(13).enumerate() {
        dec.push(c, i as u64 * 300, &mut out);
        assert!(dec.buffered() <= dec.max_buffered());
    }
    dec.poll_timeouts(u64::MAX, &mut out);
    let mut adapter = SlcanAdapter::default();
    let (mut reply, mut accepted) = (Vec::new(), Vec::new());
    adapter.push(data, &mut reply, &mut accepted);
});
