//! Golden vectors of ICD-CAN frames and reassembly (`protocols/vectors/can.json`).

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod common;

use common::{expected_events, hex, load, u};
use stu_protocols::can::{encode_exposure, CanFrame, CanReassembler};

fn frame_of(step: &serde_json::Value) -> CanFrame {
    let id = u(&step["id"]) as u32;
    let data = hex(&step["data"]);
    if step["extended"].as_bool().expect("extended") {
        CanFrame::new_extended(id, &data).expect("frame")
    } else {
        CanFrame::new_standard(id, &data).expect("frame")
    }
}

#[test]
fn every_can_vector_reassembles_to_its_json() {
    let v = load("can.json");
    let cases = v["cases"].as_array().expect("cases");
    assert!(cases.len() >= 15);
    for case in cases {
        let name = case["name"].as_str().unwrap_or("?");
        let mut r = CanReassembler::new(u(&case["timeout_us"]));
        let mut out = Vec::new();
        for step in case["steps"].as_array().expect("steps") {
            if let Some(t) = step["poll_us"].as_u64() {
                r.poll_timeouts(t, &mut out);
            } else {
                r.push(&frame_of(step), u(&step["t_us"]), &mut out);
            }
        }
        assert_eq!(out, expected_events(&case["events"]), "case {name}");
    }
}

#[test]
fn encoder_reproduces_clean_exposure_vectors() {
    let v = load("can.json");
    let mut checked = 0;
    for case in v["cases"].as_array().expect("cases") {
        let events = case["events"].as_array().expect("events");
        let steps = case["steps"].as_array().expect("steps");
        if events.len() != 1 || events[0]["type"] != "exposure" || steps.len() > 133 {
            continue;
        }
        if steps.iter().any(|s| s.get("dbc").is_none()) {
            continue;
        }
        let e = common::exposure(&events[0]["exposure"]);
        let want: Vec<CanFrame> = steps.iter().map(frame_of).collect();
        assert_eq!(
            encode_exposure(&e).expect("encodable"),
            want,
            "{}",
            case["name"]
        );
        checked += 1;
    }
    assert_eq!(checked, 4);
}
