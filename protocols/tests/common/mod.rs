//! Helpers shared by the integration tests: reading the golden vectors of `protocols/vectors/`
//! and comparing decoded values with their JSON.
#![allow(dead_code)]

use serde_json::Value;
use stu_protocols::{BadFrame, Exposure, Star, TelemetryEvent, TrackerAttitude};

pub fn load(name: &str) -> Value {
    let path = format!("{}/vectors/{name}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("read {path}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("parse {path}: {e}"))
}

pub fn hex(s: &Value) -> Vec<u8> {
    let s = s.as_str().expect("hex string");
    assert!(s.len() % 2 == 0, "odd hex length");
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex digit"))
        .collect()
}

pub fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

pub fn u(v: &Value) -> u64 {
    v.as_u64()
        .unwrap_or_else(|| panic!("not an unsigned integer: {v}"))
}

pub fn quat(v: &Value) -> [f64; 4] {
    let a = v.as_array().expect("quaternion array");
    assert_eq!(a.len(), 4);
    [f(&a[0]), f(&a[1]), f(&a[2]), f(&a[3])]
}

pub fn exposure(v: &Value) -> Exposure {
    Exposure {
        counter: u(&v["counter"]) as u32,
        time_us: u(&v["time_us"]),
        ccd_temp_c: f(&v["ccd_temp_c"]),
        optics_temp_c: f(&v["optics_temp_c"]),
        attitude: if v["attitude"].is_null() {
            None
        } else {
            Some(TrackerAttitude {
                q_stu_icrs: quat(&v["attitude"]["q_stu_icrs"]),
                valid: v["attitude"]["valid"].as_bool().expect("valid flag"),
            })
        },
        stars: v["stars"]
            .as_array()
            .expect("stars")
            .iter()
            .map(|s| Star {
                hip: u(&s["hip"]) as u32,
                x_px: f(&s["x_px"]),
                y_px: f(&s["y_px"]),
                mag: f(&s["mag"]),
            })
            .collect(),
    }
}

/// The JSON event a decoder event must equal.
pub fn expected_event(v: &Value) -> TelemetryEvent {
    match v["type"].as_str().expect("event type") {
        "exposure" => TelemetryEvent::Exposure(exposure(&v["exposure"])),
        "message" => {
            let body = hex(&v["body"]);
            TelemetryEvent::Message {
                msg_id: u(&v["msg_id"]) as u8,
                body,
            }
        }
        "bad_frame" => {
            let name = v["reason"].as_str().expect("reason");
            let reason = stu_protocols::BadFrameReason::ALL
                .into_iter()
                .find(|r| r.as_str() == name)
                .unwrap_or_else(|| panic!("unknown reason {name}"));
            TelemetryEvent::BadFrame(BadFrame {
                reason,
                len: u(&v["len"]) as usize,
                counter: v["counter"].as_u64().map(|c| c as u32),
            })
        }
        other => panic!("unknown event type {other}"),
    }
}

pub fn expected_events(v: &Value) -> Vec<TelemetryEvent> {
    v.as_array()
        .expect("events")
        .iter()
        .map(expected_event)
        .collect()
}
