//! stu-sim's out-file (the raw byte stream for replay) with faults on demand, and the UDP
//! reference-attitude feed: checked with the protocol crate's decoders against the truth CSV.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;

use std::collections::BTreeMap;
use std::net::UdpSocket;
use std::time::Duration;

use sim_support::*;
use stu_protocols::ccsds::{decode_packet, Packet};
use stu_protocols::uart::UartDecoder;
use stu_protocols::{TelemetryDecoder, TelemetryEvent};

#[test]
fn faults_hit_exactly_the_frames_the_truth_says() {
    let dir = scratch("faults");
    let out = dir.join("stream.bin");
    let truth = dir.join("truth.csv");
    let sim = Sim::spawn(&[
        "--out-file",
        out.to_str().unwrap(),
        "--truth",
        truth.to_str().unwrap(),
        "--rate",
        "0",
        "--exposures",
        "400",
        "--seed",
        "3",
        "--profile",
        "random",
        "--corrupt-rate",
        "0.0005",
        "--drop-rate",
        "0.05",
        "--garbage-rate",
        "0.05",
        "--truncate-rate",
        "0.05",
        "--misid-rate",
        "0.1",
    ]);
    assert!(sim.wait(Duration::from_secs(60)));
    let bytes = std::fs::read(&out).unwrap();
    let mut d = UartDecoder::new();
    let mut ev = Vec::new();
    d.push_bytes(&bytes, &mut ev);
    let decoded: BTreeMap<u64, stu_protocols::Exposure> = ev
        .into_iter()
        .filter_map(|e| match e {
            TelemetryEvent::Exposure(x) => Some((u64::from(x.counter), x)),
            _ => None,
        })
        .collect();
    let (_, rows) = read_truth(&truth);
    let truth = by_exposure(&rows);
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    let (mut misid, mut stars) = (0, 0);
    for (k, rows) in &truth {
        let fault = rows[0].s("fault").to_string();
        *seen.entry(fault.clone()).or_default() += 1;
        match decoded.get(k) {
            Some(e) => {
                assert!(
                    fault == "none" || fault == "garbage",
                    "exposure {k} ({fault}) decoded"
                );
                assert_matches_truth(e, rows);
            }
            None => assert_ne!(fault, "none", "clean exposure {k} lost"),
        }
        for r in rows {
            stars += 1;
            misid += usize::from(r.u("hip") != r.u("hip_reported"));
        }
    }
    for kind in ["none", "dropped", "truncated", "corrupted", "garbage"] {
        assert!(
            seen.keys().any(|k| k.split('+').any(|p| p == kind)),
            "no {kind} exposure in {seen:?}"
        );
    }
    assert!(d.stats().total_bad() > 0);
    let share = misid as f64 / stars as f64;
    assert!((0.07..0.13).contains(&share), "misidentified share {share}");
}

#[test]
fn reference_feed_carries_the_true_attitude() {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let port = sock.local_addr().unwrap().port().to_string();
    let dir = scratch("reference");
    let truth = dir.join("truth.csv");
    let sim = Sim::spawn(&[
        "--ref-udp",
        &port,
        "--truth",
        truth.to_str().unwrap(),
        "--rate",
        "100",
        "--exposures",
        "30",
        "--misalign-arcsec",
        "30,-20,60",
    ]);
    let mut packets = Vec::new();
    let mut buf = [0u8; 2048];
    while packets.len() < 30 {
        let n = sock.recv(&mut buf).expect("reference packet");
        match decode_packet(&buf[..n]) {
            Ok((Packet::Reference(p), _)) => packets.push(p),
            other => panic!("unexpected {other:?}"),
        }
    }
    assert!(sim.wait(Duration::from_secs(30)));
    let (_, rows) = read_truth(&truth);
    let truth = by_exposure(&rows);
    for p in &packets {
        let rows = &truth[&u64::from(p.counter)];
        assert!(p.valid);
        assert_eq!(p.time_us, rows[0].u("time_us"));
        assert!(attitude_error_arcsec(p.q_stu_icrs, &rows[0]) < 0.01);
    }
}
