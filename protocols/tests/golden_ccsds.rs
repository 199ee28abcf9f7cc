//! Golden vectors of ICD-OUT (`protocols/vectors/ccsds.json`): decode every packet to its JSON,
//! reject every malformed one with the listed error, re-encode every good one byte for byte.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod common;

use common::{f, hex, load, quat, u};
use serde_json::Value;
use stu_protocols::ccsds::{
    decode_packet, encode_packet, AttitudePacket, AttitudeV2Packet, CcsdsError, CentroidsPacket,
    CorrectedStar, HousekeepingPacket, LearningMode, Packet, ReferenceAttitudePacket,
    ValidityReason,
};

fn mode(s: &str) -> LearningMode {
    match s {
        "off" => LearningMode::Off,
        "external" => LearningMode::External,
        "self_solution" => LearningMode::SelfSolution,
        "bootstrap" => LearningMode::Bootstrap,
        other => panic!("mode {other}"),
    }
}

/// Reason codes by name (ICD-OUT §3.4).
fn reason(s: &str) -> ValidityReason {
    match s {
        "valid" => ValidityReason::Valid,
        "too_few_stars" => ValidityReason::TooFewStars,
        "residual_test_failed" => ValidityReason::ResidualTestFailed,
        "inconsistent_identification" => ValidityReason::InconsistentIdentification,
        "no_solution" => ValidityReason::NoSolution,
        "poorly_conditioned" => ValidityReason::PoorlyConditioned,
        other => panic!("reason {other}"),
    }
}

fn f3(v: &Value) -> [f64; 3] {
    let a = v.as_array().expect("array of 3");
    assert_eq!(a.len(), 3);
    [f(&a[0]), f(&a[1]), f(&a[2])]
}

fn packet(v: &Value) -> Packet {
    let b = |k: &str| v[k].as_bool().expect("bool");
    match v["type"].as_str().expect("type") {
        "attitude" => Packet::Attitude(AttitudePacket {
            counter: u(&v["counter"]) as u32,
            time_us: u(&v["time_us"]),
            valid: b("valid"),
            stars_used: u(&v["stars_used"]) as u16,
            q_stu_icrs: quat(&v["q_stu_icrs"]),
            q_body_icrs: quat(&v["q_body_icrs"]),
            residual_rms_arcsec: f(&v["residual_rms_arcsec"]),
            samples_learned: u(&v["samples_learned"]),
            frozen: b("frozen"),
            mode: mode(v["mode"].as_str().expect("mode")),
        }),
        "attitude_v2" => Packet::AttitudeV2(AttitudeV2Packet {
            counter: u(&v["counter"]) as u32,
            time_us: u(&v["time_us"]),
            frozen: b("frozen"),
            mode: mode(v["mode"].as_str().expect("mode")),
            stars_used: u(&v["stars_used"]) as u16,
            q_stu_icrs: quat(&v["q_stu_icrs"]),
            q_body_icrs: quat(&v["q_body_icrs"]),
            residual_rms_arcsec: f(&v["residual_rms_arcsec"]),
            samples_learned: u(&v["samples_learned"]),
            reason: reason(v["reason"].as_str().expect("reason")),
            stars_offered: u(&v["stars_offered"]) as u16,
            sigma_arcsec: f3(&v["sigma_arcsec"]),
            correlations: f3(&v["correlations"]),
            statistic: f(&v["statistic"]),
        }),
        "centroids" => Packet::Centroids(CentroidsPacket {
            counter: u(&v["counter"]) as u32,
            time_us: u(&v["time_us"]),
            stars: v["stars"]
                .as_array()
                .expect("stars")
                .iter()
                .map(|s| CorrectedStar {
                    hip: u(&s["hip"]) as u32,
                    x_meas_px: f(&s["x_meas_px"]),
                    y_meas_px: f(&s["y_meas_px"]),
                    x_corr_px: f(&s["x_corr_px"]),
                    y_corr_px: f(&s["y_corr_px"]),
                })
                .collect(),
        }),
        "reference" => Packet::Reference(ReferenceAttitudePacket {
            counter: u(&v["counter"]) as u32,
            time_us: u(&v["time_us"]),
            valid: b("valid"),
            q_stu_icrs: quat(&v["q_stu_icrs"]),
        }),
        "housekeeping" => Packet::Housekeeping(HousekeepingPacket {
            time_us: u(&v["time_us"]),
            reference_check: b("reference_check"),
            reference_paused: b("reference_paused"),
            mode: mode(v["mode"].as_str().expect("mode")),
            rigid_arcsec: f3(&v["rigid_arcsec"]),
            references_received: u(&v["references_received"]),
            references_rejected: u(&v["references_rejected"]),
            lattice_age_s: f(&v["lattice_age_s"]),
            lattice_installs: u(&v["lattice_installs"]),
            jobs_cancelled: u(&v["jobs_cancelled"]),
        }),
        other => panic!("type {other}"),
    }
}

fn error_name(e: &CcsdsError) -> &'static str {
    match e {
        CcsdsError::TooShort { .. } => "too_short",
        CcsdsError::TrailingBytes { .. } => "trailing_bytes",
        CcsdsError::BadPrimaryHeader(_) => "bad_primary_header",
        CcsdsError::BadCrc { .. } => "bad_crc",
        CcsdsError::BadTimeCode(_) => "bad_time_code",
        CcsdsError::UnknownApid(_) => "unknown_apid",
        CcsdsError::LengthMismatch { .. } => "length_mismatch",
        CcsdsError::InvalidField(_) => "invalid_field",
    }
}

#[test]
fn every_ccsds_vector() {
    let v = load("ccsds.json");
    let cases = v["cases"].as_array().expect("cases");
    assert!(cases.len() >= 28);
    // Every reason code and every receiver check of §4 for APID 0x102 has a case.
    let v2: Vec<&Value> = cases
        .iter()
        .filter(|c| c["packet"]["type"] == "attitude_v2")
        .collect();
    let mut codes: Vec<u8> = v2
        .iter()
        .map(|c| reason(c["packet"]["reason"].as_str().unwrap_or("?")).code())
        .collect();
    codes.sort_unstable();
    codes.dedup();
    assert_eq!(codes, [0, 1, 2, 3, 4, 5]);
    let v2_rejections = cases
        .iter()
        .filter(|c| {
            c["name"]
                .as_str()
                .is_some_and(|n| n.starts_with("attitude_v2_"))
        })
        .filter(|c| c.get("error").is_some())
        .count();
    assert!(
        v2_rejections >= 6,
        "{v2_rejections} rejection cases for APID 0x102"
    );
    // APID 0x130 (§3.5): active, paused and inactive packets, and each receiver check.
    let named = |prefix: &str, error: bool| {
        cases
            .iter()
            .filter(|c| c["name"].as_str().is_some_and(|n| n.starts_with(prefix)))
            .filter(|c| c.get("error").is_some() == error)
            .count()
    };
    assert!(named("housekeeping", false) >= 3 && named("housekeeping", true) >= 5);
    let flags: Vec<(bool, bool)> = cases
        .iter()
        .filter(|c| c["packet"]["type"] == "housekeeping")
        .map(|c| {
            let p = &c["packet"];
            (p["reference_check"] == true, p["reference_paused"] == true)
        })
        .collect();
    for want in [(true, false), (true, true), (false, false)] {
        assert!(
            flags.contains(&want),
            "no housekeeping case with flags {want:?}"
        );
    }
    for case in cases {
        let name = case["name"].as_str().unwrap_or("?");
        let bytes = hex(&case["hex"]);
        match decode_packet(&bytes) {
            Ok((p, info)) => {
                assert!(case.get("error").is_none(), "{name} decoded: {p:?}");
                assert_eq!(u64::from(info.apid), u(&case["apid"]), "{name}");
                assert_eq!(u64::from(info.seq_count), u(&case["seq_count"]), "{name}");
                assert_eq!(info.len, bytes.len());
                assert_eq!(p, packet(&case["packet"]), "{name}");
                if let Packet::AttitudeV2(a) = &p {
                    assert_eq!(info.len, 6 + 8 + 148 + 2, "{name}");
                    assert_eq!(bytes[14 + 4] & 1 == 1, a.valid(), "{name}: flag vs reason");
                }
                if let Packet::Housekeeping(h) = &p {
                    assert_eq!(info.len, 6 + 8 + 68 + 2, "{name}");
                    assert_eq!(bytes[14] & 0b10 != 0, h.reference_paused, "{name}: flags");
                }
                let mut out = Vec::new();
                encode_packet(&p, info.seq_count, &mut out).expect("encodable");
                assert_eq!(out, bytes, "{name} re-encoded");
            }
            Err(e) => {
                assert_eq!(Some(error_name(&e)), case["error"].as_str(), "{name}: {e}");
            }
        }
    }
}
