//! Fuzz target: arbitrary datagrams into the CCSDS packet decoder (ICD-OUT); whatever decodes
//! must re-encode, and the re-encoding must be a fixed point (decode, encode gives it again).
#![no_main]

use libfuzzer_sys::fuzz_target;
use stu_protocols::ccsds::{decode_packet, encode_packet};
use stu_protocols::Exposure;

fuzz_target!(|data: &[u8]| {
    if let Ok((p, info)) = decode_packet(data) {
        let mut once = Vec::new();
        encode_packet(&p, info.seq_count, &mut once).expect("decoded packets re-encode");
        let (p2, info2) = decode_packet(&once).expect("re-encoded packet decodes");
        let mut twice = Vec::new();
        encode_packet(&p2, info2.seq_count, &mut twice).expect("re-encodes");
        // Compared as bytes: floats (NaN included) are carried bit for bit.
        assert_eq!(once, twice);
    }
    let _ = Exposure::decode_message(data);
});
