//! Golden vectors of ICD-UART (`protocols/vectors/uart.json`, written by the independent Python
//! generator): the decoder must produce exactly the listed events, whatever the chunking, and
//! the encoder must reproduce every single-frame vector byte for byte.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod common;

use common::{expected_events, hex, load};
use stu_protocols::uart::{encode_exposure, UartDecoder, FEND};
use stu_protocols::{TelemetryDecoder, TelemetryEvent};

fn decode_all(bytes: &[u8], chunk: usize) -> Vec<TelemetryEvent> {
    let mut dec = UartDecoder::new();
    let mut out = Vec::new();
    for c in bytes.chunks(chunk.max(1)) {
        dec.push(c, 0, &mut out);
        assert!(dec.buffered() <= dec.max_buffered());
    }
    out
}

#[test]
fn every_uart_vector_decodes_to_its_json() {
    let v = load("uart.json");
    let cases = v["cases"].as_array().expect("cases");
    assert!(cases.len() > 40);
    for case in cases {
        let name = case["name"].as_str().unwrap_or("?");
        let bytes = hex(&case["hex"]);
        let want = expected_events(&case["events"]);
        for chunk in [bytes.len().max(1), 1, 7, 64] {
            assert_eq!(
                decode_all(&bytes, chunk),
                want,
                "case {name}, chunk {chunk}"
            );
        }
    }
}

#[test]
fn decoder_counters_match_events() {
    let v = load("uart.json");
    for case in v["cases"].as_array().expect("cases") {
        let bytes = hex(&case["hex"]);
        let mut dec = UartDecoder::new();
        let mut out = Vec::new();
        dec.push(&bytes, 0, &mut out);
        let bad = out
            .iter()
            .filter(|e| matches!(e, TelemetryEvent::BadFrame(_)))
            .count() as u64;
        let exp = out
            .iter()
            .filter(|e| matches!(e, TelemetryEvent::Exposure(_)))
            .count() as u64;
        assert_eq!(dec.stats().total_bad(), bad);
        assert_eq!(dec.stats().exposures, exp);
    }
}

#[test]
fn encoder_reproduces_single_frame_vectors() {
    let v = load("uart.json");
    let mut checked = 0;
    for case in v["cases"].as_array().expect("cases") {
        let bytes = hex(&case["hex"]);
        let events = case["events"].as_array().expect("events");
        let single = events.len() == 1
            && events[0]["type"] == "exposure"
            && bytes.iter().filter(|&&b| b == FEND).count() == 2
            && bytes.first() == Some(&FEND)
            && bytes.last() == Some(&FEND);
        if !single {
            continue;
        }
        let e = common::exposure(&events[0]["exposure"]);
        let mut out = Vec::new();
        encode_exposure(&e, &mut out).expect("encodable");
        assert_eq!(out, bytes, "case {}", case["name"]);
        checked += 1;
    }
    assert!(checked > 60, "only {checked} single-frame vectors");
}
