//! Property tests: round trips of random valid messages over every link, arbitrary input never
//! panics and never grows a buffer past its bound, and chunking never changes what is decoded.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use proptest::prelude::*;
use stu_protocols::can::{self, CanFrame, CanReassembler};
use stu_protocols::ccsds::{self, CorrectedStar, LearningMode, Packet};
use stu_protocols::slcan::{self, SlcanAdapter, SlcanCanDecoder, SlcanCanEncoder};
use stu_protocols::telemetry::{MAX_STARS, MAX_TIME_US};
use stu_protocols::uart::{self, UartDecoder};
use stu_protocols::{
    Exposure, Star, TelemetryDecoder, TelemetryEncoder, TelemetryEvent, TrackerAttitude,
};

const Q: f64 = 67_108_864.0;

/// Exposures whose values lie on the wire grid, so a round trip is exact.
fn on_grid_exposure() -> impl Strategy<Value = Exposure> {
    let star = (
        any::<u32>(),
        -(1i32 << 23)..(1 << 23),
        -(1i32 << 23)..(1 << 23),
        any::<i16>(),
    )
        .prop_map(|(hip, x, y, m)| Star {
            hip,
            x_px: f64::from(x) / 8192.0,
            y_px: f64::from(y) / 8192.0,
            mag: f64::from(m) / 1000.0,
        });
    let q = -(1i32 << 26)..=(1 << 26);
    let att = proptest::option::of(
        ([q.clone(), q.clone(), q.clone(), q], any::<bool>()).prop_map(|(q, valid)| {
            TrackerAttitude {
                q_stu_icrs: q.map(|c| f64::from(c) / Q),
                valid,
            }
        }),
    );
    (
        any::<u32>(),
        0..=MAX_TIME_US,
        any::<i16>(),
        any::<i16>(),
        att,
        proptest::collection::vec(star, 0..=MAX_STARS),
    )
        .prop_map(|(counter, time_us, a, b, attitude, stars)| Exposure {
            counter,
            time_us,
            ccd_temp_c: f64::from(a) / 100.0,
            optics_temp_c: f64::from(b) / 100.0,
            attitude,
            stars,
        })
}

fn exposures_only(events: &[TelemetryEvent]) -> Vec<Exposure> {
    events
        .iter()
        .filter_map(|e| match e {
            TelemetryEvent::Exposure(x) => Some(x.clone()),
            _ => None,
        })
        .collect()
}

fn arb_frame() -> impl Strategy<Value = CanFrame> {
    let ids = prop_oneof![
        Just(can::ID_HEADER),
        Just(can::ID_TIME),
        Just(can::ID_TEMPS),
        Just(can::ID_ATT_A),
        Just(can::ID_ATT_B),
        Just(can::ID_STAR_A),
        Just(can::ID_STAR_B),
        0u32..=can::MAX_EXTENDED_ID,
    ];
    (
        ids,
        proptest::collection::vec(any::<u8>(), 0..=8),
        any::<bool>(),
    )
        .prop_map(|(id, data, ext)| {
            let f = if ext {
                CanFrame::new_extended(id, &data)
            } else {
                CanFrame::new_standard(id & 0x7FF, &data)
            };
            f.unwrap_or_else(|_| unreachable!("valid by construction"))
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn uart_round_trip(es in proptest::collection::vec(on_grid_exposure(), 1..4)) {
        let mut wire = Vec::new();
        let mut enc = uart::UartEncoder::new();
        for e in &es {
            enc.encode(e, &mut wire).unwrap();
        }
        let mut dec = UartDecoder::new();
        let mut out = Vec::new();
        dec.push(&wire, 0, &mut out);
        prop_assert_eq!(exposures_only(&out), es);
        prop_assert_eq!(dec.stats().total_bad(), 0);
    }

    #[test]
    fn can_round_trip(es in proptest::collection::vec(on_grid_exposure(), 1..4)) {
        let mut r = CanReassembler::default();
        let mut out = Vec::new();
        for (i, e) in es.iter().enumerate() {
            for f in can::encode_exposure(e).unwrap() {
                r.push(&f, i as u64 * 1000, &mut out);
            }
        }
        prop_assert_eq!(exposures_only(&out), es);
        prop_assert_eq!(out.len(), exposures_only(&out).len());
    }

    #[test]
    fn slcan_round_trip(es in proptest::collection::vec(on_grid_exposure(), 1..3)) {
        let mut wire = Vec::new();
        let mut enc = SlcanCanEncoder::new();
        for e in &es {
            enc.encode(e, &mut wire).unwrap();
        }
        let mut dec = SlcanCanDecoder::default();
        let mut out = Vec::new();
        dec.push(&wire, 0, &mut out);
        prop_assert_eq!(exposures_only(&out), es);
    }

    #[test]
    fn off_grid_values_round_to_nearest(x in -1000.0f64..1000.0, t in -300.0f64..300.0,
                                        q in -1.0f64..1.0) {
        let e = Exposure {
            counter: 1, time_us: 0, ccd_temp_c: t, optics_temp_c: -t,
            attitude: Some(TrackerAttitude { q_stu_icrs: [q, -q, 0.0, 1.0], valid: true }),
            stars: vec![Star { hip: 1, x_px: x, y_px: -x, mag: t / 10.0 }],
        };
        let mut msg = Vec::new();
        e.encode_message(&mut msg).unwrap();
        let d = Exposure::decode_message(&msg).unwrap();
        prop_assert!((d.stars[0].x_px - x).abs() <= 0.5 / 8192.0);
        prop_assert!((d.ccd_temp_c - t).abs() <= 0.005 + 1e-12);
        let dq = d.attitude.unwrap().q_stu_icrs;
        prop_assert!((dq[0] - q).abs() <= 0.5 / Q);
    }

    #[test]
    fn ccsds_round_trip(counter in any::<u32>(), time_us in 0u64..4_294_967_295_000_000,
                        seq in any::<u16>(), qs in proptest::array::uniform8(-1.0f64..1.0),
                        rms in 0.0f64..1e4, n in any::<u64>(), used in any::<u16>(),
                        flags in 0u8..4, mode in 0u8..4, nstars in 0usize..40) {
        let mode = LearningMode::from_code(mode).unwrap();
        let packets = [
            Packet::Attitude(ccsds::AttitudePacket {
                counter, time_us, valid: flags & 1 != 0, stars_used: used,
                q_stu_icrs: [qs[0], qs[1], qs[2], qs[3]],
                q_body_icrs: [qs[4], qs[5], qs[6], qs[7]],
                residual_rms_arcsec: rms, samples_learned: n, frozen: flags & 2 != 0, mode,
            }),
            Packet::Centroids(ccsds::CentroidsPacket {
                counter, time_us,
                stars: (0..nstars).map(|i| CorrectedStar {
                    hip: i as u32, x_meas_px: qs[i % 8] * 256.0, y_meas_px: rms,
                    x_corr_px: -rms, y_corr_px: qs[(i + 1) % 8],
                }).collect(),
            }),
            Packet::Reference(ccsds::ReferenceAttitudePacket {
                counter, time_us, valid: flags & 1 != 0, q_stu_icrs: [qs[0], qs[1], qs[2], qs[3]],
            }),
            Packet::Housekeeping(ccsds::HousekeepingPacket {
                time_us, reference_check: flags != 0, reference_paused: flags == 3, mode,
                rigid_arcsec: [qs[0] * 300.0, qs[1] * 300.0, qs[2] * 300.0],
                references_received: n, references_rejected: n / 3, lattice_age_s: rms,
                lattice_installs: u64::from(counter), jobs_cancelled: u64::from(used),
            }),
        ];
        for p in packets {
            let mut out = Vec::new();
            ccsds::encode_packet(&p, seq, &mut out).unwrap();
            let (d, info) = ccsds::decode_packet(&out).unwrap();
            prop_assert_eq!(d, p);
            prop_assert_eq!(info.seq_count, seq % ccsds::SEQ_COUNT_MODULO);
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic_and_stay_bounded(
        chunks in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..600), 0..8)
    ) {
        let mut u = UartDecoder::new();
        let mut s = SlcanCanDecoder::default();
        let mut a = SlcanAdapter::default();
        let mut out = Vec::new();
        let (mut reply, mut acc) = (Vec::new(), Vec::new());
        for (i, c) in chunks.iter().enumerate() {
            u.push(c, i as u64, &mut out);
            s.push(c, i as u64 * 100_000, &mut out);
            a.push(c, &mut reply, &mut acc);
            prop_assert!(u.buffered() <= u.max_buffered());
            prop_assert!(s.buffered() <= s.max_buffered());
            let _ = ccsds::decode_packet(c);
            let _ = Exposure::decode_message(c);
            let _ = slcan::parse_host_line(c);
            let _ = slcan::parse_command(c);
        }
        // Every byte gets at most one reply line from the adapter.
        prop_assert!(reply.len() <= 6 * chunks.iter().map(Vec::len).sum::<usize>());
    }

    #[test]
    fn arbitrary_can_frames_never_panic(frames in proptest::collection::vec(arb_frame(), 0..300),
                                        e in on_grid_exposure()) {
        let mut r = CanReassembler::new(10_000);
        let mut out = Vec::new();
        for (i, f) in frames.iter().enumerate() {
            r.push(f, i as u64 * 50, &mut out);
        }
        r.poll_timeouts(u64::MAX, &mut out);
        prop_assert!(!r.in_progress());
        // Whatever came before, a complete exposure afterwards is decoded.
        out.clear();
        for f in can::encode_exposure(&e).unwrap() {
            r.push(&f, u64::MAX, &mut out);
        }
        prop_assert_eq!(exposures_only(&out), vec![e]);
    }

    #[test]
    fn garbage_never_costs_the_next_good_frame(
        garbage in proptest::collection::vec(any::<u8>(), 0..2000), e in on_grid_exposure()
    ) {
        let mut wire = garbage;
        uart::encode_exposure(&e, &mut wire).unwrap();
        let mut dec = UartDecoder::new();
        let mut out = Vec::new();
        dec.push(&wire, 0, &mut out);
        prop_assert_eq!(out.last(), Some(&TelemetryEvent::Exposure(e)));
    }

    #[test]
    fn split_anywhere_gives_the_same_events(
        es in proptest::collection::vec(on_grid_exposure(), 1..3),
        garbage in proptest::collection::vec(any::<u8>(), 0..40),
    ) {
        let mut wire = Vec::new();
        for e in &es {
            uart::encode_exposure(e, &mut wire).unwrap();
            wire.extend_from_slice(&garbage);
        }
        let whole = {
            let mut d = UartDecoder::new();
            let mut out = Vec::new();
            d.push(&wire, 0, &mut out);
            out
        };
        for cut in 0..=wire.len() {
            let mut d = UartDecoder::new();
            let mut out = Vec::new();
            d.push(&wire[..cut], 0, &mut out);
            d.push(&wire[cut..], 0, &mut out);
            prop_assert_eq!(&out, &whole, "cut at {}", cut);
        }
        // The same for slcan lines.
        let mut lines = Vec::new();
        let mut enc = SlcanCanEncoder::new();
        enc.encode(&es[0], &mut lines).unwrap();
        lines.extend_from_slice(&garbage);
        let whole = {
            let mut d = SlcanCanDecoder::default();
            let mut out = Vec::new();
            d.push(&lines, 0, &mut out);
            out
        };
        for cut in (0..=lines.len()).step_by(7) {
            let mut d = SlcanCanDecoder::default();
            let mut out = Vec::new();
            d.push(&lines[..cut], 0, &mut out);
            d.push(&lines[cut..], 0, &mut out);
            prop_assert_eq!(&out, &whole, "slcan cut at {}", cut);
        }
    }
}
