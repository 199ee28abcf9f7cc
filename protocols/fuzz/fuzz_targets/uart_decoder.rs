//! Fuzz target: arbitrary bytes through the UART decoder (ICD-UART §4) in arbitrary chunks;
//! the buffer stays bounded and a good frame after the noise is always decoded.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stu_protocols::uart::{encode_exposure, UartDecoder};
use stu_protocols::{Exposure, TelemetryDecoder, TelemetryEvent};

fuzz_target!(|data: &[u8]| {
    let (split, rest) = data
        .split_first()
        .map_or((1, data), |(s, r)| (usize::from(*s).max(1), r));
    let mut dec = UartDecoder::new();
    let mut out = Vec::new();
    for c in rest.chunks(split) {
        dec.push(c, 0, &mut out);
        assert!(dec.buffered() <= dec.max_buffered());
    }
    let e = Exposure {
        counter: 7,
        time_us: 1,
        ccd_temp_c: 1.0,
        optics_temp_c: 2.0,
        attitude: None,
        stars: Vec::new(),
    };
    let mut wire = Vec::new();
    encode_exposure(&e, &mut wire).expect("encodable");
    out.clear();
    dec.push(&wire, 0, &mut out);
    assert_eq!(out.last(), Some(&TelemetryEvent::Exposure(e)));
});
