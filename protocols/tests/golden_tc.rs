//! Golden vectors of ICD-OUT §5 (`protocols/vectors/tc.json`, from the independent
//! `gen_tc_vectors.py`): every telecommand decodes to its command or is rejected with its
//! reason and header, every good one re-encodes byte for byte; every acknowledgement encodes and
//! decodes to its fields, every malformed one is rejected.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod common;

use common::{f, hex, load, u};
use serde_json::Value;
use stu_protocols::ccsds::CcsdsError;
use stu_protocols::telecommand::{
    decode_ack, decode_telecommand, encode_ack, encode_telecommand, SigmaRequest, TcAck, TcHeader,
    TcReason, Telecommand,
};

fn command(v: &Value) -> Telecommand {
    match v["type"].as_str().expect("type") {
        "freeze" => Telecommand::Freeze,
        "unfreeze" => Telecommand::Unfreeze,
        "checkpoint_now" => Telecommand::CheckpointNow,
        "reset_model" => Telecommand::ResetModel,
        "set_sigma" => Telecommand::SetSigma(match v["mode"].as_str().expect("mode") {
            "auto" => SigmaRequest::Auto,
            _ => SigmaRequest::Fixed(f(&v["sigma_px"])),
        }),
        other => panic!("command {other}"),
    }
}

fn header(v: &Value) -> Option<TcHeader> {
    (!v.is_null()).then(|| TcHeader {
        apid: u(&v["apid"]) as u16,
        seq_count: u(&v["seq_count"]) as u16,
    })
}

fn reason(name: &str) -> TcReason {
    TcReason::ALL
        .into_iter()
        .find(|r| r.as_str() == name)
        .unwrap_or_else(|| panic!("reason {name}"))
}

#[test]
fn telecommands_decode_and_encode_as_the_vectors_say() {
    let v = load("tc.json");
    let cases = v["telecommands"].as_array().expect("cases");
    assert!(cases.len() >= 25);
    for c in cases {
        let name = c["name"].as_str().expect("name");
        let bytes = hex(&c["hex"]);
        let got = decode_telecommand(&bytes);
        match c["decision"].as_str().expect("decision") {
            "accept" => {
                let cmd = command(&c["command"]);
                let h = header(&c["header"]).expect("header");
                assert_eq!(got, Ok((cmd, h)), "{name}");
                let mut out = Vec::new();
                encode_telecommand(&cmd, h.seq_count, &mut out);
                assert_eq!(out, bytes, "{name}: re-encoded");
            }
            _ => {
                let e = got.expect_err(name);
                assert_eq!(
                    e.reason,
                    reason(c["reason"].as_str().expect("reason")),
                    "{name}"
                );
                assert_eq!(e.header, header(&c["header"]), "{name}: header");
                assert_eq!(
                    u64::from(e.command_code),
                    u(&c["command_code"]),
                    "{name}: code"
                );
            }
        }
    }
    // Every rejection reason the receiver itself decides has a vector.
    for r in &TcReason::ALL[..8] {
        assert!(
            cases.iter().any(|c| c["reason"] == r.as_str()),
            "no vector for {r}"
        );
    }
}

#[test]
fn acknowledgements_encode_and_decode_as_the_vectors_say() {
    let v = load("tc.json");
    for c in v["acks"].as_array().expect("acks") {
        let name = c["name"].as_str().expect("name");
        let bytes = hex(&c["hex"]);
        if c["decision"] == "reject" {
            assert!(
                matches!(decode_ack(&bytes), Err(CcsdsError::InvalidField(_))),
                "{name}: {:?}",
                decode_ack(&bytes)
            );
            continue;
        }
        let a = &c["ack"];
        let ack = TcAck {
            time_us: u(&a["time_us"]),
            tc: TcHeader {
                apid: u(&a["tc_apid"]) as u16,
                seq_count: u(&a["tc_seq_count"]) as u16,
            },
            command_code: u(&a["command_code"]) as u8,
            rejected: a["rejected"].as_str().map(reason),
        };
        let (decoded, info) = decode_ack(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(decoded, ack, "{name}");
        assert_eq!(u64::from(info.seq_count), u(&c["seq_count"]), "{name}: seq");
        let mut out = Vec::new();
        encode_ack(&ack, info.seq_count, &mut out).expect("encodes");
        assert_eq!(out, bytes, "{name}: re-encoded");
    }
}

#[test]
fn a_time_tag_beyond_the_cuc_range_is_not_encoded() {
    let v = load("tc.json");
    for c in v["encode_errors"].as_array().expect("encode_errors") {
        let ack = |time_us| TcAck {
            time_us,
            tc: TcHeader {
                apid: 0x180,
                seq_count: 0,
            },
            command_code: 1,
            rejected: None,
        };
        let mut out = Vec::new();
        assert!(matches!(
            encode_ack(&ack(u(&c["time_us"])), 0, &mut out),
            Err(stu_protocols::EncodeError::TimeOutOfRange { .. })
        ));
        encode_ack(&ack(u(&c["largest_time_us"])), 0, &mut out).expect("the largest fits");
    }
}
