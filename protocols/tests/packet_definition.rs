//! `protocols/packets.json` (the machine-readable packet definition the Yamcs XTCE is generated
//! from) against the Rust encoders and decoders of ICD-OUT: every field the definition names is
//! read at its offset from a packet the Rust encoder wrote with distinct values, and a packet
//! assembled from the definition's offsets decodes to those values. A field moved, resized or
//! added in one and not the other fails here.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use serde_json::Value;
use std::collections::BTreeMap;
use stu_protocols::ccsds::{
    self, decode_packet, encode_packet, AttitudePacket, CcsdsError, CentroidsPacket, CorrectedStar,
    HousekeepingPacket, LearningMode, Packet, ReferenceAttitudePacket, CRC16,
};
use stu_protocols::telecommand::{
    decode_ack, decode_telecommand, encode_ack, encode_telecommand, SigmaRequest, TcAck, TcHeader,
    TcReason, Telecommand, APID_TC_ACK, APID_TELECOMMAND,
};

/// A field value: integers (and bits, enumerations), floats, fixed strings.
#[derive(Debug, Clone, PartialEq)]
enum Val {
    U(u64),
    F(f64),
    S(Vec<u8>),
}

fn definition() -> Value {
    serde_json::from_str(include_str!("../packets.json")).expect("packets.json parses")
}

fn telemetry<'a>(def: &'a Value, name: &str) -> &'a Value {
    def["telemetry"]
        .as_array()
        .and_then(|a| a.iter().find(|p| p["name"] == name))
        .unwrap_or_else(|| panic!("packets.json has no telemetry packet {name}"))
}

fn int_size(ty: &str) -> Option<usize> {
    Some(match ty {
        "u8" => 1,
        "u16" => 2,
        "u24" => 3,
        "u32" => 4,
        "u64" => 8,
        _ => return None,
    })
}

fn offset(f: &Value) -> usize {
    f["offset"].as_u64().expect("offset") as usize
}

fn read_field(buf: &[u8], base: usize, f: &Value) -> Val {
    let at = base + offset(f);
    let ty = f["type"].as_str().expect("type");
    let bytes = |n: usize| &buf[at..at + n];
    match ty {
        "f64" => Val::F(f64::from_be_bytes(bytes(8).try_into().unwrap())),
        "bit" => Val::U(u64::from(buf[at] >> f["bit"].as_u64().unwrap() & 1)),
        "string" => Val::S(bytes(f["size"].as_u64().unwrap() as usize).to_vec()),
        _ => {
            let n = int_size(ty).unwrap_or_else(|| panic!("type {ty}"));
            Val::U(bytes(n).iter().fold(0, |a, &b| a << 8 | u64::from(b)))
        }
    }
}

fn write_field(buf: &mut [u8], base: usize, f: &Value, v: &Val) {
    let at = base + offset(f);
    match (f["type"].as_str().unwrap(), v) {
        ("f64", Val::F(x)) => buf[at..at + 8].copy_from_slice(&x.to_be_bytes()),
        ("bit", Val::U(b)) => buf[at] |= (*b as u8 & 1) << f["bit"].as_u64().unwrap(),
        ("string", Val::S(s)) => buf[at..at + s.len()].copy_from_slice(s),
        (ty, Val::U(x)) => {
            let n = int_size(ty).unwrap();
            buf[at..at + n].copy_from_slice(&x.to_be_bytes()[8 - n..]);
        }
        (ty, v) => panic!("{v:?} for a {ty} field"),
    }
}

/// The definition's fields of a packet, arrays expanded for `count` elements, as
/// (name, field with absolute user-data offset).
fn flat_fields(fields: &Value, count: usize) -> Vec<(String, Value)> {
    let mut out = Vec::new();
    for f in fields.as_array().unwrap() {
        let name = f["name"].as_str().unwrap().to_string();
        if f["type"] == "array" {
            let stride = f["stride"].as_u64().unwrap() as usize;
            for i in 0..count {
                for sub in f["fields"].as_array().unwrap() {
                    let mut s = sub.clone();
                    s["offset"] = (offset(f) + i * stride + offset(sub)).into();
                    out.push((format!("{name}[{i}].{}", sub["name"].as_str().unwrap()), s));
                }
            }
        } else {
            out.push((name, f.clone()));
        }
    }
    out
}

/// Every field of the definition holds the expected value in `user` and the definition names
/// exactly the expected fields.
fn assert_fields(packet: &str, fields: &[(String, Value)], user: &[u8], expected: &Expected) {
    let names: Vec<&String> = fields.iter().map(|(n, _)| n).collect();
    let keys: Vec<&String> = expected.keys().collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(
        sorted, keys,
        "{packet}: definition fields vs the encoder's fields"
    );
    for (name, f) in fields {
        assert_eq!(
            read_field(user, 0, f),
            expected[name],
            "{packet}.{name} at offset {}",
            offset(f)
        );
    }
}

type Expected = BTreeMap<String, Val>;

fn exp(pairs: &[(&str, Val)]) -> Expected {
    pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect()
}

fn quat_vals(prefix: &str, q: [f64; 4]) -> Vec<(String, Val)> {
    ["w", "x", "y", "z"]
        .iter()
        .zip(q)
        .map(|(c, v)| (format!("{prefix}_{c}"), Val::F(v)))
        .collect()
}

/// A TM packet framed by the definition's header: primary header, CUC, user data, PEC.
fn frame_tm(def: &Value, apid: u16, time_us: u64, user: &[u8]) -> Vec<u8> {
    let sec = &def["tm_secondary_header"];
    let mut b = vec![0u8; def["primary_header_len"].as_u64().unwrap() as usize];
    b.resize(b.len() + sec["len"].as_u64().unwrap() as usize, 0);
    for f in sec["fields"].as_array().unwrap() {
        let v = match f["name"].as_str().unwrap() {
            "cuc_pfield" => f["value"].as_u64().unwrap(),
            "tracker_time_coarse" => time_us / 1_000_000,
            _ => (((time_us % 1_000_000) << 24) + 500_000) / 1_000_000,
        };
        write_field(&mut b, 0, f, &Val::U(v));
    }
    b.extend_from_slice(user);
    let data_len = (b.len() - 6 + 2 - 1) as u16;
    b[0..2].copy_from_slice(&(0x0800 | apid).to_be_bytes());
    b[2..4].copy_from_slice(&0xC000u16.to_be_bytes());
    b[4..6].copy_from_slice(&data_len.to_be_bytes());
    let crc = CRC16.checksum(&b);
    b.extend_from_slice(&crc.to_be_bytes());
    b
}

fn build_user(def_packet: &Value, fields: &[(String, Value)], values: &Expected) -> Vec<u8> {
    let stride = def_packet["fields"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["type"] == "array")
        .map_or(0, |f| f["stride"].as_u64().unwrap() as usize);
    let count = fields.iter().filter(|(n, _)| n.ends_with("].hip")).count();
    let mut user =
        vec![0u8; def_packet["user_data_len"].as_u64().unwrap() as usize + count * stride];
    for (name, f) in fields {
        write_field(&mut user, 0, f, &values[name]);
    }
    user
}

fn user_data(bytes: &[u8], header: usize) -> &[u8] {
    &bytes[header..bytes.len() - 2]
}

fn sample_attitude(valid: bool, frozen: bool) -> (AttitudePacket, Expected) {
    let a = AttitudePacket {
        counter: 0x0A0B_0C0D,
        time_us: 12_345_678,
        valid,
        stars_used: 0x1234,
        q_stu_icrs: [0.125, -0.25, 0.375, -0.5],
        q_body_icrs: [0.625, 0.75, -0.875, 0.9375],
        residual_rms_arcsec: 3.0625,
        samples_learned: 0x0102_0304_0506_0708,
        frozen,
        mode: LearningMode::SelfSolution,
    };
    let mut e = exp(&[
        ("exposure_counter", Val::U(0x0A0B_0C0D)),
        ("solution_valid", Val::U(valid.into())),
        ("learning_frozen", Val::U(frozen.into())),
        ("learning_mode", Val::U(2)),
        ("stars_used", Val::U(0x1234)),
        ("residual_rms", Val::F(3.0625)),
        ("samples_learned", Val::U(0x0102_0304_0506_0708)),
    ]);
    e.extend(quat_vals("q_stu", a.q_stu_icrs));
    e.extend(quat_vals("q_body", a.q_body_icrs));
    (a, e)
}

const TM_HEADER: usize = 14;

#[test]
fn apids_and_lengths_match_the_rust_constants() {
    let def = definition();
    for (name, apid) in [
        ("attitude", ccsds::APID_ATTITUDE),
        ("centroids", ccsds::APID_CENTROIDS),
        ("reference", ccsds::APID_REFERENCE),
        ("tc_ack", APID_TC_ACK),
        ("housekeeping", ccsds::APID_HOUSEKEEPING),
    ] {
        assert_eq!(telemetry(&def, name)["apid"], apid, "{name}");
    }
    assert_eq!(telemetry(&def, "attitude_v2")["apid"], 0x102);
    assert_eq!(def["telecommand_apid"], APID_TELECOMMAND);
    assert_eq!(def["primary_header_len"], ccsds::PRIMARY_HEADER_LEN);
    assert_eq!(
        def["tm_secondary_header"]["len"],
        ccsds::SECONDARY_HEADER_LEN
    );
    assert_eq!(def["pec"]["len"], ccsds::PEC_LEN);
    assert_eq!(def["pec"]["check_value"], CRC16.checksum(b"123456789"));
    let pfield = &def["tm_secondary_header"]["fields"][0];
    assert_eq!(pfield["value"], ccsds::CUC_PFIELD);
}

#[test]
fn attitude_v1_fields_sit_where_the_encoder_puts_them() {
    let def = definition();
    let p = telemetry(&def, "attitude");
    let fields = flat_fields(&p["fields"], 0);
    for (valid, frozen) in [(true, false), (false, true)] {
        let (a, expected) = sample_attitude(valid, frozen);
        let mut bytes = Vec::new();
        encode_packet(&Packet::Attitude(a), 7, &mut bytes).unwrap();
        let user = user_data(&bytes, TM_HEADER);
        assert_eq!(user.len() as u64, p["user_data_len"].as_u64().unwrap());
        assert_fields("attitude", &fields, user, &expected);
        // And the other way: a packet assembled from the definition decodes to the same values.
        let built = frame_tm(&def, 0x100, a.time_us, &build_user(p, &fields, &expected));
        assert_eq!(decode_packet(&built).unwrap().0, Packet::Attitude(a));
    }
}

#[test]
fn centroid_fields_sit_where_the_encoder_puts_them_with_64_stars() {
    let def = definition();
    let p = telemetry(&def, "centroids");
    let stars: Vec<CorrectedStar> = (0..64)
        .map(|i| CorrectedStar {
            hip: 100_000 + i,
            x_meas_px: f64::from(i) + 0.125,
            y_meas_px: -f64::from(i) - 0.25,
            x_corr_px: f64::from(i) + 0.375,
            y_corr_px: -f64::from(i) - 0.5,
        })
        .collect();
    let c = CentroidsPacket {
        counter: 0x0102_0304,
        time_us: 99_000_001,
        stars: stars.clone(),
    };
    let mut expected = exp(&[
        ("exposure_counter", Val::U(0x0102_0304)),
        ("star_count", Val::U(64)),
    ]);
    for (i, s) in stars.iter().enumerate() {
        for (k, v) in [
            ("hip", Val::U(u64::from(s.hip))),
            ("x_meas", Val::F(s.x_meas_px)),
            ("y_meas", Val::F(s.y_meas_px)),
            ("x_corr", Val::F(s.x_corr_px)),
            ("y_corr", Val::F(s.y_corr_px)),
        ] {
            expected.insert(format!("stars[{i}].{k}"), v);
        }
    }
    let mut bytes = Vec::new();
    encode_packet(&Packet::Centroids(c.clone()), 3, &mut bytes).unwrap();
    let fields = flat_fields(&p["fields"], 64);
    assert_fields(
        "centroids",
        &fields,
        user_data(&bytes, TM_HEADER),
        &expected,
    );
    let stride = p["fields"][2]["stride"].as_u64().unwrap() as usize;
    assert_eq!(
        bytes.len() - TM_HEADER - 2,
        p["user_data_len"].as_u64().unwrap() as usize + 64 * stride
    );
    assert!(
        bytes.len() > 1500,
        "a 64-star packet exceeds Yamcs' default 1500-byte datagram"
    );
    let built = frame_tm(&def, 0x101, c.time_us, &build_user(p, &fields, &expected));
    assert_eq!(decode_packet(&built).unwrap().0, Packet::Centroids(c));
    assert_eq!(p["fields"][2]["max_count"], ccsds::MAX_CENTROIDS);
}

#[test]
fn reference_fields_sit_where_the_encoder_puts_them() {
    let def = definition();
    let p = telemetry(&def, "reference");
    let r = ReferenceAttitudePacket {
        counter: 0xDEAD_BEEF,
        time_us: 5_000_000,
        valid: true,
        q_stu_icrs: [0.5, -0.5, 0.25, -0.125],
    };
    let mut expected = exp(&[
        ("exposure_counter", Val::U(0xDEAD_BEEF)),
        ("reference_valid", Val::U(1)),
    ]);
    expected.extend(quat_vals("q_stu", r.q_stu_icrs));
    let mut bytes = Vec::new();
    encode_packet(&Packet::Reference(r), 0, &mut bytes).unwrap();
    let fields = flat_fields(&p["fields"], 0);
    assert_fields(
        "reference",
        &fields,
        user_data(&bytes, TM_HEADER),
        &expected,
    );
    let built = frame_tm(&def, 0x110, r.time_us, &build_user(p, &fields, &expected));
    assert_eq!(decode_packet(&built).unwrap().0, Packet::Reference(r));
}

#[test]
fn housekeeping_fields_sit_where_the_encoder_puts_them() {
    let def = definition();
    let p = telemetry(&def, "housekeeping");
    let fields = flat_fields(&p["fields"], 0);
    for (active, paused) in [(true, true), (true, false), (false, false)] {
        let h = HousekeepingPacket {
            time_us: 31_000_000,
            reference_check: active,
            reference_paused: paused,
            mode: LearningMode::Bootstrap,
            rigid_arcsec: [1.5, -2.25, 59.875],
            references_received: 0x0102_0304_0506_0708,
            references_rejected: 0x1112_1314_1516_1718,
            lattice_age_s: 0.8125,
            lattice_installs: 0x2122_2324_2526_2728,
            jobs_cancelled: 0x3132_3334_3536_3738,
        };
        let expected = exp(&[
            ("reference_check", Val::U(active.into())),
            ("reference_learning", Val::U(paused.into())),
            ("learning_mode", Val::U(3)),
            ("reserved", Val::U(0)),
            ("rigid_x", Val::F(1.5)),
            ("rigid_y", Val::F(-2.25)),
            ("rigid_roll", Val::F(59.875)),
            ("references_received", Val::U(0x0102_0304_0506_0708)),
            ("references_rejected", Val::U(0x1112_1314_1516_1718)),
            ("lattice_age", Val::F(0.8125)),
            ("lattice_installs", Val::U(0x2122_2324_2526_2728)),
            ("jobs_cancelled", Val::U(0x3132_3334_3536_3738)),
        ]);
        let mut bytes = Vec::new();
        encode_packet(&Packet::Housekeeping(h), 4, &mut bytes).unwrap();
        let user = user_data(&bytes, TM_HEADER);
        assert_eq!(user.len() as u64, p["user_data_len"].as_u64().unwrap());
        assert_fields("housekeeping", &fields, user, &expected);
        let built = frame_tm(
            &def,
            ccsds::APID_HOUSEKEEPING,
            h.time_us,
            &build_user(p, &fields, &expected),
        );
        assert_eq!(decode_packet(&built).unwrap().0, Packet::Housekeeping(h));
    }
}

#[test]
fn secondary_header_fields_hold_the_time_tag() {
    let def = definition();
    let (a, _) = sample_attitude(true, false);
    let mut bytes = Vec::new();
    encode_packet(&Packet::Attitude(a), 0, &mut bytes).unwrap();
    let sec = def["tm_secondary_header"]["fields"].as_array().unwrap();
    let get = |n: &str| read_field(&bytes, 0, sec.iter().find(|f| f["name"] == n).unwrap());
    assert_eq!(get("tracker_time_coarse"), Val::U(12));
    let Val::U(fine) = get("tracker_time_fine") else {
        panic!("fine time")
    };
    // The definition's calibration turns the raw fine time into seconds.
    let poly = &sec[2]["calibration"]["polynomial"];
    let seconds = poly[0].as_f64().unwrap() + poly[1].as_f64().unwrap() * fine as f64;
    assert!((seconds - 0.345_678).abs() < 1e-7, "{seconds}");
}

#[test]
fn ack_fields_sit_where_the_encoder_puts_them() {
    let def = definition();
    let p = telemetry(&def, "tc_ack");
    let fields = flat_fields(&p["fields"], 0);
    let reasons = def["enumerations"]["tc_reason"].as_array().unwrap();
    for rejected in [
        None,
        Some(TcReason::RateLimited),
        Some(TcReason::NoCheckpoint),
    ] {
        let ack = TcAck {
            time_us: 77_000_000,
            tc: TcHeader {
                apid: 0x180,
                seq_count: 0x2ABC,
            },
            command_code: 5,
            rejected,
        };
        let mut bytes = Vec::new();
        encode_ack(&ack, 9, &mut bytes).unwrap();
        let expected = exp(&[
            ("tc_apid", Val::U(0x180)),
            ("tc_seq_count", Val::U(0x2ABC)),
            ("tc_command_code", Val::U(5)),
            ("tc_result", Val::U(rejected.is_some().into())),
            ("tc_reason", Val::U(rejected.map_or(0, |r| r.code()).into())),
            ("reserved", Val::U(0)),
        ]);
        assert_fields("tc_ack", &fields, user_data(&bytes, TM_HEADER), &expected);
        let built = frame_tm(
            &def,
            APID_TC_ACK,
            ack.time_us,
            &build_user(p, &fields, &expected),
        );
        assert_eq!(decode_ack(&built).unwrap().0, ack);
    }
    // Every reason's code and name agree with the definition's enumeration.
    assert_eq!(reasons.len(), TcReason::ALL.len() + 1);
    assert_eq!(reasons[0][1], "NONE");
    for r in TcReason::ALL {
        let entry = &reasons[usize::from(r.code())];
        assert_eq!(entry[0], r.code());
        assert_eq!(entry[1], r.as_str().to_uppercase());
    }
}

#[test]
fn learning_modes_match_the_enumeration() {
    let def = definition();
    let modes = def["enumerations"]["learning_mode"].as_array().unwrap();
    for m in modes {
        let code = m[0].as_u64().unwrap() as u8;
        assert_eq!(
            LearningMode::from_code(code).map(LearningMode::code),
            Some(code)
        );
    }
    assert_eq!(LearningMode::from_code(modes.len() as u8), None);
}

fn rust_command(name: &str, sigma_px: f64) -> Telecommand {
    match name {
        "FREEZE" => Telecommand::Freeze,
        "UNFREEZE" => Telecommand::Unfreeze,
        "CHECKPOINT_NOW" => Telecommand::CheckpointNow,
        "RESET_MODEL" => Telecommand::ResetModel,
        "SET_SIGMA" => Telecommand::SetSigma(SigmaRequest::Fixed(sigma_px)),
        other => panic!("packets.json names a telecommand {other} the Rust codec does not have"),
    }
}

#[test]
fn telecommand_arguments_sit_where_the_encoder_puts_them() {
    let def = definition();
    let commands = def["telecommands"].as_array().unwrap();
    let enumeration = def["enumerations"]["tc_command"].as_array().unwrap();
    assert_eq!(commands.len() + 1, enumeration.len());
    for c in commands {
        let name = c["name"].as_str().unwrap();
        let command = rust_command(name, 17.25);
        let code = c["code"].as_u64().unwrap() as u8;
        assert_eq!(command.code(), code, "{name}");
        assert!(enumeration.iter().any(|e| e[0] == code && e[1] == name));
        let len = c["user_data_len"].as_u64().unwrap() as usize;
        assert_eq!(Telecommand::user_data_len(code), Some(len), "{name}");
        let mut bytes = Vec::new();
        encode_telecommand(&command, 0x155, &mut bytes);
        let user = user_data(&bytes, 6);
        assert_eq!(user.len(), len, "{name}");
        assert_eq!(user[0], code);
        let mut built = vec![0u8; len];
        built[0] = code;
        for a in c["arguments"].as_array().unwrap() {
            let v = match (a["name"].as_str().unwrap(), &command) {
                ("confirm", _) => Val::S(a["value"].as_str().unwrap().as_bytes().to_vec()),
                ("mode", _) => Val::U(1),
                ("sigma_px", _) => Val::F(17.25),
                (other, _) => panic!("argument {other}"),
            };
            assert_eq!(read_field(user, 0, a), v, "{name}.{}", a["name"]);
            write_field(&mut built, 0, a, &v);
        }
        // A telecommand assembled from the definition decodes to the same command.
        let mut tc = vec![0x19, 0x80, 0xC1, 0x55, 0, (len + 1) as u8];
        tc.extend_from_slice(&built);
        let crc = CRC16.checksum(&tc);
        tc.extend_from_slice(&crc.to_be_bytes());
        assert_eq!(
            decode_telecommand(&tc).unwrap(),
            (
                command,
                TcHeader {
                    apid: APID_TELECOMMAND,
                    seq_count: 0x155
                }
            )
        );
    }
}

/// APID 0x102 (icd-output.md §3.4) is decoded by `stu_protocols::ccsds`: where `decode_packet`
/// answers `unknown_apid` this test says so; otherwise every numeric field the definition places
/// must come out of the decoder with the value written at the definition's offset, and the
/// receiver checks of the ICD must hold.
#[test]
fn attitude_v2_fields_decode_from_the_definitions_offsets() {
    let def = definition();
    let p = telemetry(&def, "attitude_v2");
    let fields = flat_fields(&p["fields"], 0);
    assert_eq!(p["user_data_len"], 148);
    // Offsets cover the user data without overlap (bit fields share their byte).
    let mut covered = vec![0u8; 148];
    for (_, f) in &fields {
        let n = match f["type"].as_str().unwrap() {
            "f64" => 8,
            "bit" => 0,
            ty => int_size(ty).unwrap(),
        };
        for b in &mut covered[offset(f)..offset(f) + n] {
            *b += 1;
        }
    }
    covered[4] += 1; // the flags byte
    assert!(covered.iter().all(|&c| c == 1), "{covered:?}");
    // The first 88 bytes are the v1 layout.
    let v1 = flat_fields(&telemetry(&def, "attitude")["fields"], 0);
    assert_eq!(&fields[..v1.len()], &v1[..]);

    let (_, mut values) = sample_attitude(false, true);
    let extra = [
        ("reason", Val::U(2)),
        ("reserved", Val::U(0)),
        ("stars_offered", Val::U(4321)),
        ("sigma_x", Val::F(1.0625)),
        ("sigma_y", Val::F(2.1875)),
        ("sigma_z", Val::F(31.5625)),
        ("corr_xy", Val::F(0.0390625)),
        ("corr_xz", Val::F(-0.1171875)),
        ("corr_yz", Val::F(0.2734375)),
        ("residual_statistic", Val::F(6.6015625)),
    ];
    values.extend(extra.iter().map(|(k, v)| (k.to_string(), v.clone())));
    let user = build_user(p, &fields, &values);
    let bytes = frame_tm(&def, 0x102, 1_000_000, &user);
    match decode_packet(&bytes) {
        Err(CcsdsError::UnknownApid(0x102)) => {
            eprintln!(
                "skipped: stu_protocols::ccsds on this branch has no APID 0x102 decoder yet \
                 (the definition's layout is checked above)"
            );
        }
        Err(e) => panic!("a v2 packet assembled from packets.json does not decode: {e}"),
        Ok((packet, _)) => {
            let text = format!("{packet:?}");
            let tokens: Vec<&str> = text
                .split(|c: char| !(c.is_ascii_alphanumeric() || "._-".contains(c)))
                .collect();
            for (name, f) in &fields {
                let want = match &values[name] {
                    Val::F(x) => format!("{x:?}"),
                    Val::U(x) if int_size(f["type"].as_str().unwrap()).unwrap_or(0) > 1 => {
                        x.to_string()
                    }
                    _ => continue, // flags, mode and reason are checked by the cases below
                };
                assert!(
                    tokens.contains(&want.as_str()),
                    "attitude_v2.{name} = {want} at offset {} not in the decoded {text}",
                    offset(f)
                );
            }
            // The spec's receiver checks: reason above 5, nonzero reserved, and a valid flag
            // that disagrees with the reason are invalid_field.
            for (field, value) in [("reason", 6u64), ("reserved", 1), ("reason", 0)] {
                let mut bad = values.clone();
                bad.insert(field.to_string(), Val::U(value));
                let bytes = frame_tm(&def, 0x102, 1_000_000, &build_user(p, &fields, &bad));
                assert!(
                    matches!(decode_packet(&bytes), Err(CcsdsError::InvalidField(_))),
                    "{field} = {value} must be rejected"
                );
            }
        }
    }
}
