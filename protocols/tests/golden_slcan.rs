//! Golden vectors of slcan, ICD-CAN §5 (`protocols/vectors/slcan.json`).

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod common;

use common::{expected_events, hex, load, u};
use stu_protocols::slcan::{
    encode_frame, parse_command, parse_host_line, Command, HostDecoder, HostEvent, SlcanAdapter,
    SlcanCanDecoder,
};
use stu_protocols::TelemetryDecoder;

fn strip_cr(line: &str) -> &[u8] {
    line.strip_suffix('\r').expect("line ends in CR").as_bytes()
}

#[test]
fn frame_lines_parse_and_encode() {
    let v = load("slcan.json");
    for case in v["frame_lines"].as_array().expect("frame_lines") {
        let line = case["line"].as_str().expect("line");
        let (frame, ts) = stu_protocols::slcan::parse_frame(strip_cr(line)).expect(line);
        let want = &case["frame"];
        assert_eq!(u64::from(frame.id()), u(&want["id"]), "{line}");
        assert_eq!(
            frame.is_extended(),
            want["extended"].as_bool().expect("ext")
        );
        assert_eq!(frame.is_remote(), want["remote"].as_bool().expect("rtr"));
        assert_eq!(u64::from(frame.len()), u(&want["len"]));
        assert_eq!(frame.data(), hex(&want["data"]).as_slice());
        assert_eq!(ts.map(u64::from), case["timestamp_ms"].as_u64());
        let canonical = ts.is_none()
            && !line
                .bytes()
                .any(|b| b.is_ascii_lowercase() && b > b'a' && b != b't' && b != b'r');
        if canonical && line.bytes().skip(1).all(|b| !b.is_ascii_lowercase()) {
            let mut out = Vec::new();
            encode_frame(&frame, &mut out);
            assert_eq!(out, line.as_bytes(), "encode {line}");
        }
        assert_eq!(parse_command(strip_cr(line)).is_ok(), ts.is_none());
    }
}

#[test]
fn bad_lines_are_rejected_on_both_sides() {
    let v = load("slcan.json");
    for line in v["bad_lines"].as_array().expect("bad_lines") {
        let line = line.as_str().expect("line");
        assert!(parse_host_line(strip_cr(line)).is_err(), "{line:?}");
        assert!(parse_command(strip_cr(line)).is_err(), "{line:?}");
    }
}

#[test]
fn host_replies_decode() {
    let v = load("slcan.json");
    for case in v["host_lines"].as_array().expect("host_lines") {
        let mut dec = HostDecoder::new();
        let mut got = Vec::new();
        dec.push(&hex(&case["bytes"]), |e| got.push(e));
        assert_eq!(got.len(), 1);
        let ev = got.remove(0).expect("parses");
        let want = &case["event"];
        let ok = match (want["type"].as_str().expect("type"), ev) {
            ("ok", HostEvent::Ok) | ("transmit_ok", HostEvent::TransmitOk) => true,
            ("error", HostEvent::Error) => true,
            ("version", HostEvent::Version(v)) | ("serial_number", HostEvent::SerialNumber(v)) => {
                v == want["value"].as_str().expect("value").as_bytes()
            }
            _ => false,
        };
        assert!(ok, "{case} gave {ev:?}");
    }
}

fn command_name(c: &Command) -> String {
    match c {
        Command::Open => "open".into(),
        Command::Close => "close".into(),
        Command::SetBitrate(b) => format!("set_bitrate_{}", b.code()),
        Command::Version => "version".into(),
        Command::FirmwareVersion => "firmware_version".into(),
        Command::SerialNumber => "serial_number".into(),
        Command::Transmit(_) => "transmit".into(),
    }
}

#[test]
fn adapter_sessions_reply_as_specified() {
    let v = load("slcan.json");
    for case in v["adapter_sessions"].as_array().expect("sessions") {
        let input = case["input"].as_str().expect("input").as_bytes();
        for chunk in [input.len(), 1, 3] {
            let mut adapter = SlcanAdapter::new(*b"1013", *b"STU1");
            let mut reply = Vec::new();
            let mut accepted = Vec::new();
            for c in input.chunks(chunk) {
                adapter.push(c, &mut reply, &mut accepted);
            }
            assert_eq!(reply, hex(&case["replies"]), "{}", case["name"]);
            let names: Vec<String> = accepted.iter().map(command_name).collect();
            let want: Vec<String> = case["accepted"]
                .as_array()
                .expect("accepted")
                .iter()
                .map(|s| s.as_str().expect("name").to_string())
                .collect();
            assert_eq!(names, want, "{}", case["name"]);
        }
    }
}

#[test]
fn slcan_stream_decodes_to_exposures() {
    let v = load("slcan.json");
    let stream = &v["decoder_stream"];
    let bytes = hex(&stream["hex"]);
    let want = expected_events(&stream["events"]);
    for chunk in [bytes.len(), 1, 5, 29] {
        let mut dec = SlcanCanDecoder::default();
        let mut out = Vec::new();
        for (i, c) in bytes.chunks(chunk).enumerate() {
            dec.push(c, i as u64, &mut out);
            assert!(dec.buffered() <= dec.max_buffered());
        }
        assert_eq!(out, want, "chunk {chunk}");
        assert_eq!(dec.slcan_stats().ok, 2);
        assert_eq!(dec.slcan_stats().errors, 1);
        assert_eq!(dec.stats().exposures, 2);
        assert_eq!(dec.stats().total_bad(), 1);
    }
}
