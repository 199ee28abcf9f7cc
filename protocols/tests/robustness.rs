//! Robustness of every decoder under hostile input (docs/running.md, "What it survives"): for each
//! of the UART decoder (ICD-UART §4), the slcan host decoder with CAN reassembly (ICD-CAN §5), the
//! CAN reassembler (ICD-CAN §4) and the CCSDS packet decoder that reads reference attitudes
//! (ICD-OUT §3.3), at least 10^6 random and mutated inputs (bit flips, truncations, splices of two
//! valid encodings, random bytes or frames) with valid encodings spliced in between them.
//!
//! Held: no panic; no buffer past its bound; every valid encoding spliced in at a frame boundary
//! comes out, in order, equal to the value it was made from. The oracle is that list of values:
//! random exposures and reference packets on the wire grid, encoded by the encoders the golden
//! vectors verify, and the clean cases of `protocols/vectors/*.json` (written by the independent
//! Python generator) with the values their JSON states.
//!
//! A frame boundary is where the link's framing lets a receiver start afresh: any point of a
//! UART stream (every frame opens with FEND); after a CR for slcan, which has no start
//! delimiter (a line cut short runs into the next one, as on a real line); for CAN, between
//! exposures, since ICD-CAN §4 drops an exposure that foreign frames interleave. Every stream
//! is seeded, so a failure reproduces exactly.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod common;

use common::{expected_events, hex, load, quat, u};
use std::collections::VecDeque;
use stu_protocols::can::{self, CanFrame, CanReassembler};
use stu_protocols::ccsds::{self, Packet, ReferenceAttitudePacket};
use stu_protocols::slcan::{SlcanCanDecoder, SlcanCanEncoder, CR};
use stu_protocols::telemetry::{MAX_STARS, MAX_TIME_US};
use stu_protocols::uart::{self, UartDecoder, FEND};
use stu_protocols::{
    Exposure, Star, TelemetryDecoder, TelemetryEncoder, TelemetryEvent, TrackerAttitude,
};

/// Mutated or random inputs per decoder.
const INPUTS: usize = 1_000_000;
/// One valid encoding is spliced in after this many inputs on average.
const VALID_EVERY: u64 = 8;

/// SplitMix64 (Steele, Lea and Flood 2014): a small seeded generator for the test streams.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n > 0`).
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    fn range(&mut self, lo: i64, hi: i64) -> i64 {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as i64
    }

    fn one_in(&mut self, n: u64) -> bool {
        self.next_u64() % n == 0
    }

    fn bytes(&mut self, n: usize, out: &mut Vec<u8>) {
        out.extend((0..n).map(|_| self.next_u64() as u8));
    }
}

/// An exposure whose every value lies on the wire grid (ICD-TM §3), so decoding gives it back
/// exactly. Mostly small, sometimes the full 64 stars.
fn random_exposure(rng: &mut Rng, counter: u32) -> Exposure {
    let n = if rng.one_in(50) {
        MAX_STARS
    } else {
        rng.below(17)
    };
    let q = 67_108_864.0;
    let attitude = (!rng.one_in(4)).then(|| TrackerAttitude {
        q_stu_icrs: [0; 4].map(|_| rng.range(-(1 << 26), 1 << 26) as f64 / q),
        valid: rng.one_in(2),
    });
    Exposure {
        counter,
        time_us: rng.next_u64() % (MAX_TIME_US + 1),
        ccd_temp_c: rng.range(-32_768, 32_767) as f64 / 100.0,
        optics_temp_c: rng.range(-32_768, 32_767) as f64 / 100.0,
        attitude,
        stars: (0..n)
            .map(|_| Star {
                hip: rng.next_u64() as u32,
                x_px: rng.range(-(1 << 23), (1 << 23) - 1) as f64 / 8192.0,
                y_px: rng.range(-(1 << 23), (1 << 23) - 1) as f64 / 8192.0,
                mag: rng.range(-32_768, 32_767) as f64 / 1000.0,
            })
            .collect(),
    }
}

/// Which mutation made an input (for the report).
#[derive(Debug, Clone, Copy)]
enum Mutation {
    Random,
    BitFlips,
    Truncation,
    Splice,
}

/// Append one mutated sequence of `T` (bytes or CAN frames) made from `pool` of valid
/// encodings; `random_item` draws one random item and `flip` flips one random bit of an item.
fn mutate<T: Clone + PartialEq>(
    rng: &mut Rng,
    pool: &[Vec<T>],
    out: &mut Vec<T>,
    mut random_item: impl FnMut(&mut Rng) -> T,
    mut flip: impl FnMut(&mut Rng, &mut T),
) -> Mutation {
    let a = &pool[rng.below(pool.len())];
    match rng.below(4) {
        0 => {
            let n = rng.below(200);
            out.extend((0..n).map(|_| random_item(rng)));
            Mutation::Random
        }
        1 => {
            let start = out.len();
            // Flips that cancel out would leave `a` itself: draw again.
            while out.len() == start || out[start..] == a[..] {
                out.truncate(start);
                out.extend_from_slice(a);
                for _ in 0..1 + rng.below(8) {
                    let i = start + rng.below(a.len());
                    flip(rng, &mut out[i]);
                }
            }
            Mutation::BitFlips
        }
        2 => {
            // At least the last item is lost (for UART, the closing FEND and a CRC byte).
            out.extend_from_slice(&a[..rng.below(a.len() - 1)]);
            Mutation::Truncation
        }
        _ => {
            let b = &pool[rng.below(pool.len())];
            let start = out.len();
            loop {
                out.truncate(start);
                out.extend_from_slice(&a[..1 + rng.below(a.len() - 1)]);
                out.extend_from_slice(&b[1 + rng.below(b.len() - 1)..]);
                // Cut after a common prefix, or keeping only the end of `b`, a splice would
                // be `b` or `a` itself.
                if out[start..] != b[..] && out[start..] != a[..] {
                    break;
                }
            }
            Mutation::Splice
        }
    }
}

/// Match the decoded values against the oracle in order, popping each one found; returns how
/// many decoded values were not the oracle's next (values a mutation happened to leave valid).
/// A lost value stays at the oracle's front, which the caller finds non-empty at the end.
fn check_recovered<T: PartialEq>(
    decoded: impl IntoIterator<Item = T>,
    oracle: &mut VecDeque<T>,
    recovered: &mut usize,
) -> usize {
    let mut extra = 0;
    for d in decoded {
        if oracle.front() == Some(&d) {
            oracle.pop_front();
            *recovered += 1;
        } else {
            // A mutated input that decoded; the oracle's next value must still come (checked
            // when the stream ends), so a lost one cannot hide behind it.
            extra += 1;
        }
    }
    extra
}

fn exposures_of(events: &mut Vec<TelemetryEvent>) -> Vec<Exposure> {
    events
        .drain(..)
        .filter_map(|e| match e {
            TelemetryEvent::Exposure(x) => Some(x),
            _ => None,
        })
        .collect()
}

/// The exposures of the clean cases of a golden-vector file: (encoding, exposures it holds).
fn clean_cases<T>(
    cases: &[serde_json::Value],
    encoding: impl Fn(&serde_json::Value) -> T,
) -> Vec<(T, Vec<Exposure>)> {
    cases
        .iter()
        .filter_map(|case| {
            let events = expected_events(&case["events"]);
            let exposures: Vec<Exposure> = events
                .iter()
                .filter_map(|e| match e {
                    TelemetryEvent::Exposure(x) => Some(x.clone()),
                    _ => None,
                })
                .collect();
            (!exposures.is_empty() && exposures.len() == events.len())
                .then(|| (encoding(case), exposures))
        })
        .collect()
}

fn report(
    what: &str,
    inputs: usize,
    spliced: usize,
    recovered: usize,
    extra: usize,
    kinds: &[usize; 4],
) {
    println!(
        "{what}: {inputs} mutated inputs (random {}, bit flips {}, truncations {}, splices {}), \
         0 panics, {spliced} valid encodings spliced in ({recovered} values), all recovered, \
         {extra} mutated inputs still decoded",
        kinds[0], kinds[1], kinds[2], kinds[3]
    );
}

#[test]
fn uart_decoder_survives_a_million_mutated_frames() {
    let mut rng = Rng(0x0A27_0001);
    let vectors = load("uart.json");
    let mut golden = clean_cases(vectors["cases"].as_array().expect("cases"), |c| {
        hex(&c["hex"])
    });
    // Only frames that open with FEND start afresh after garbage (ICD-UART §4).
    golden.retain(|(bytes, _)| bytes.first() == Some(&FEND));
    assert!(golden.len() > 40, "clean UART vectors: {}", golden.len());
    let pool: Vec<Vec<u8>> = (0..256)
        .map(|i| {
            let mut w = Vec::new();
            uart::encode_exposure(&random_exposure(&mut rng, i), &mut w).expect("encodable");
            w
        })
        .collect();

    let mut dec = UartDecoder::new();
    let (mut stream, mut events) = (Vec::new(), Vec::new());
    let mut oracle = VecDeque::new();
    let (mut recovered, mut extra, mut kinds, mut spliced) = (0, 0, [0usize; 4], 0usize);
    let mut counter = 1u32 << 31;
    for i in 0..INPUTS {
        if rng.one_in(VALID_EVERY) {
            spliced += 1;
            if rng.one_in(4) {
                let (bytes, exposures) = &golden[rng.below(golden.len())];
                stream.extend_from_slice(bytes);
                oracle.extend(exposures.iter().cloned());
            } else {
                let e = random_exposure(&mut rng, counter);
                counter = counter.wrapping_add(1);
                uart::encode_exposure(&e, &mut stream).expect("encodable");
                oracle.push_back(e);
            }
        }
        let kind = mutate(
            &mut rng,
            &pool,
            &mut stream,
            |r| r.next_u64() as u8,
            |r, b| *b ^= 1 << r.below(8),
        );
        kinds[kind as usize] += 1;
        if stream.len() > 1 << 16 || i + 1 == INPUTS {
            if i + 1 == INPUTS {
                stream.push(FEND);
            }
            let mut rest = &stream[..];
            while !rest.is_empty() {
                let (chunk, tail) = rest.split_at(rest.len().min(1 + rng.below(600)));
                dec.push(chunk, 0, &mut events);
                assert!(dec.buffered() <= dec.max_buffered());
                rest = tail;
            }
            stream.clear();
            extra += check_recovered(exposures_of(&mut events), &mut oracle, &mut recovered);
        }
    }
    assert!(
        oracle.is_empty(),
        "{} spliced UART frames not recovered, next {:?}",
        oracle.len(),
        oracle.front()
    );
    assert!(
        recovered >= spliced && spliced > 100_000,
        "recovered {recovered} of {spliced} splices"
    );
    // CRC-32C lets a mutated frame through with probability 2^-32: none in a million.
    assert_eq!(extra, 0, "mutated UART frames that decoded");
    assert!(
        dec.stats().total_bad() > INPUTS as u64 / 2,
        "bad frames {:?}",
        dec.stats()
    );
    report("UART", INPUTS, spliced, recovered, extra, &kinds);
}

/// Random slcan bytes, biased towards what an adapter sends so the line parser's paths are hit.
fn random_slcan_byte(rng: &mut Rng) -> u8 {
    const ALPHABET: &[u8] = b"0123456789ABCDEFabcdeftTrRzZ\r\x07\nV";
    if rng.one_in(4) {
        rng.next_u64() as u8
    } else {
        ALPHABET[rng.below(ALPHABET.len())]
    }
}

#[test]
fn slcan_decoder_survives_a_million_mutated_exposures() {
    let mut rng = Rng(0x51CA_0002);
    let vectors = load("slcan.json");
    let stream_case = &vectors["decoder_stream"];
    let golden_stream = hex(&stream_case["hex"]);
    let golden_exposures: Vec<Exposure> = expected_events(&stream_case["events"])
        .into_iter()
        .filter_map(|e| match e {
            TelemetryEvent::Exposure(x) => Some(x),
            _ => None,
        })
        .collect();
    assert_eq!(golden_exposures.len(), 2);
    let mut enc = SlcanCanEncoder::new();
    let pool: Vec<Vec<u8>> = (0..256)
        .map(|i| {
            let mut w = Vec::new();
            enc.encode(&random_exposure(&mut rng, i), &mut w)
                .expect("encodable");
            w
        })
        .collect();

    let mut dec = SlcanCanDecoder::new(1_000_000);
    let (mut stream, mut events) = (Vec::new(), Vec::new());
    let mut oracle = VecDeque::new();
    let (mut recovered, mut extra, mut kinds, mut spliced) = (0, 0, [0usize; 4], 0usize);
    let mut now = 0u64;
    let mut counter = 1u32 << 31;
    for i in 0..INPUTS {
        if rng.one_in(VALID_EVERY) {
            spliced += 1;
            // The frame boundary: a line terminator ends whatever line the mutation left open.
            if stream.last() != Some(&CR) {
                stream.push(CR);
            }
            if rng.one_in(8) {
                stream.extend_from_slice(&golden_stream);
                oracle.extend(golden_exposures.iter().cloned());
            } else {
                let e = random_exposure(&mut rng, counter);
                counter = counter.wrapping_add(1);
                enc.encode(&e, &mut stream).expect("encodable");
                oracle.push_back(e);
            }
        }
        let kind = mutate(&mut rng, &pool, &mut stream, random_slcan_byte, |r, b| {
            *b ^= 1 << r.below(8)
        });
        kinds[kind as usize] += 1;
        if stream.len() > 1 << 16 || i + 1 == INPUTS {
            let mut rest = &stream[..];
            while !rest.is_empty() {
                let (chunk, tail) = rest.split_at(rest.len().min(1 + rng.below(600)));
                now += 50;
                dec.push(chunk, now, &mut events);
                assert!(dec.buffered() <= dec.max_buffered());
                rest = tail;
            }
            stream.clear();
            extra += check_recovered(exposures_of(&mut events), &mut oracle, &mut recovered);
        }
    }
    dec.poll_timeouts(u64::MAX, &mut events);
    extra += check_recovered(exposures_of(&mut events), &mut oracle, &mut recovered);
    assert!(
        oracle.is_empty(),
        "{} spliced slcan exposures not recovered, next {:?}",
        oracle.len(),
        oracle.front()
    );
    assert!(
        recovered >= spliced && spliced > 100_000,
        "recovered {recovered} of {spliced} splices"
    );
    assert!(
        dec.stats().total_bad() > INPUTS as u64 / 4,
        "bad frames {:?}",
        dec.stats()
    );
    report("slcan", INPUTS, spliced, recovered, extra, &kinds);
}

fn frame_of(step: &serde_json::Value) -> CanFrame {
    let (id, data) = (u(&step["id"]) as u32, hex(&step["data"]));
    let f = if step["extended"].as_bool().expect("extended") {
        CanFrame::new_extended(id, &data)
    } else {
        CanFrame::new_standard(id, &data)
    };
    f.expect("golden frame")
}

/// A random CAN frame: mostly this protocol's identifiers, sometimes standard, remote or short.
fn random_frame(rng: &mut Rng) -> CanFrame {
    const IDS: [u32; 7] = [
        can::ID_HEADER,
        can::ID_TIME,
        can::ID_TEMPS,
        can::ID_ATT_A,
        can::ID_ATT_B,
        can::ID_STAR_A,
        can::ID_STAR_B,
    ];
    let len = if rng.one_in(4) { rng.below(9) } else { 8 };
    let mut data = Vec::new();
    rng.bytes(len, &mut data);
    let frame = match rng.below(8) {
        0 => CanFrame::new_standard(rng.next_u64() as u32 & can::MAX_STANDARD_ID, &data),
        1 => CanFrame::new_remote(
            rng.next_u64() as u32 & can::MAX_EXTENDED_ID,
            true,
            len as u8,
        ),
        2 => CanFrame::new_extended(rng.next_u64() as u32 & can::MAX_EXTENDED_ID, &data),
        _ => CanFrame::new_extended(IDS[rng.below(IDS.len())], &data),
    };
    frame.expect("valid by construction")
}

/// One flipped bit in a frame's identifier (within this protocol's block) or data.
fn flip_frame(rng: &mut Rng, f: &mut CanFrame) {
    let mut data = f.data().to_vec();
    let mut id = f.id();
    if data.is_empty() || rng.one_in(4) {
        id ^= 1 << rng.below(6);
    } else {
        let i = rng.below(data.len());
        data[i] ^= 1 << rng.below(8);
    }
    if let Ok(g) = CanFrame::new_extended(id, &data) {
        *f = g;
    }
}

#[test]
fn can_reassembler_survives_a_million_mutated_exposures() {
    let mut rng = Rng(0x0CA4_0003);
    let vectors = load("can.json");
    let cases: Vec<serde_json::Value> = vectors["cases"]
        .as_array()
        .expect("cases")
        .iter()
        .filter(|c| {
            c["steps"]
                .as_array()
                .expect("steps")
                .iter()
                .all(|s| s.get("id").is_some())
        })
        .cloned()
        .collect();
    let golden = clean_cases(&cases, |c| {
        c["steps"]
            .as_array()
            .expect("steps")
            .iter()
            .map(frame_of)
            .collect::<Vec<_>>()
    });
    assert!(golden.len() >= 5, "clean CAN vectors: {}", golden.len());
    let pool: Vec<Vec<CanFrame>> = (0..256)
        .map(|i| can::encode_exposure(&random_exposure(&mut rng, i)).expect("encodable"))
        .collect();

    let mut r = CanReassembler::new(1_000_000);
    let (mut frames, mut events) = (Vec::new(), Vec::new());
    let mut oracle = VecDeque::new();
    let (mut recovered, mut extra, mut kinds, mut spliced) = (0, 0, [0usize; 4], 0usize);
    let mut now = 0u64;
    let mut counter = 1u32 << 31;
    for i in 0..INPUTS {
        if rng.one_in(VALID_EVERY) {
            spliced += 1;
            if rng.one_in(4) {
                let (fs, exposures) = &golden[rng.below(golden.len())];
                frames.extend_from_slice(fs);
                oracle.extend(exposures.iter().cloned());
            } else {
                let e = random_exposure(&mut rng, counter);
                counter = counter.wrapping_add(1);
                can::encode_exposure_into(&e, &mut frames).expect("encodable");
                oracle.push_back(e);
            }
        }
        let kind = mutate(&mut rng, &pool, &mut frames, random_frame, flip_frame);
        kinds[kind as usize] += 1;
        if frames.len() > 1 << 14 || i + 1 == INPUTS {
            for f in frames.drain(..) {
                now += 20;
                r.push(&f, now, &mut events);
            }
            extra += check_recovered(exposures_of(&mut events), &mut oracle, &mut recovered);
        }
    }
    r.poll_timeouts(u64::MAX, &mut events);
    extra += check_recovered(exposures_of(&mut events), &mut oracle, &mut recovered);
    assert!(!r.in_progress());
    assert!(
        oracle.is_empty(),
        "{} spliced CAN exposures not recovered, next {:?}",
        oracle.len(),
        oracle.front()
    );
    assert!(
        recovered >= spliced && spliced > 100_000,
        "recovered {recovered} of {spliced} splices"
    );
    assert!(
        r.stats().total_bad() > INPUTS as u64 / 4,
        "bad {:?}",
        r.stats()
    );
    report("CAN reassembly", INPUTS, spliced, recovered, extra, &kinds);
}

/// A reference-attitude packet (ICD-OUT §3.3) with arbitrary values: doubles go on the wire bit
/// for bit, so any finite value comes back exactly.
fn random_reference(rng: &mut Rng, counter: u32) -> ReferenceAttitudePacket {
    ReferenceAttitudePacket {
        counter,
        time_us: rng.next_u64() % 4_294_967_296_000_000,
        valid: rng.one_in(2),
        q_stu_icrs: [0; 4].map(|_| rng.range(-1 << 40, 1 << 40) as f64 / (1u64 << 40) as f64),
    }
}

#[test]
fn ccsds_decoder_survives_a_million_mutated_datagrams() {
    let mut rng = Rng(0xCC5D_0004);
    let vectors = load("ccsds.json");
    let cases = vectors["cases"].as_array().expect("cases");
    // Every good vector is a mutation source; the reference ones (what the daemon reads) are
    // spliced in with the values their JSON states.
    let mut pool: Vec<Vec<u8>> = Vec::new();
    let mut golden_refs = Vec::new();
    for case in cases.iter().filter(|c| c.get("packet").is_some()) {
        let bytes = hex(&case["hex"]);
        let p = &case["packet"];
        if p["type"] == "reference" {
            let want = ReferenceAttitudePacket {
                counter: u(&p["counter"]) as u32,
                time_us: u(&p["time_us"]),
                valid: p["valid"].as_bool().expect("valid"),
                q_stu_icrs: quat(&p["q_stu_icrs"]),
            };
            golden_refs.push((bytes.clone(), want, u(&case["seq_count"]) as u16));
        }
        pool.push(bytes);
    }
    assert!(!golden_refs.is_empty() && pool.len() >= 5);
    for i in 0..64 {
        let mut w = Vec::new();
        let p = Packet::Reference(random_reference(&mut rng, i));
        ccsds::encode_packet(&p, i as u16, &mut w).expect("encodable");
        pool.push(w);
    }

    let (mut recovered, mut extra, mut kinds, mut spliced) = (0usize, 0usize, [0usize; 4], 0usize);
    let mut datagram = Vec::new();
    let mut counter = 1u32 << 31;
    for _ in 0..INPUTS {
        if rng.one_in(VALID_EVERY) {
            spliced += 1;
            let (bytes, want, seq) = if rng.one_in(4) {
                let (b, w, s) = &golden_refs[rng.below(golden_refs.len())];
                (b.clone(), *w, *s)
            } else {
                let want = random_reference(&mut rng, counter);
                counter = counter.wrapping_add(1);
                let seq = rng.below(ccsds::SEQ_COUNT_MODULO as usize) as u16;
                let mut b = Vec::new();
                ccsds::encode_packet(&Packet::Reference(want), seq, &mut b).expect("encodable");
                (b, want, seq)
            };
            match ccsds::decode_packet(&bytes) {
                Ok((Packet::Reference(got), info)) if got == want && info.seq_count == seq => {
                    recovered += 1
                }
                other => panic!("valid reference packet {want:?} decoded as {other:?}"),
            }
        }
        datagram.clear();
        let kind = mutate(
            &mut rng,
            &pool,
            &mut datagram,
            |r| r.next_u64() as u8,
            |r, b| *b ^= 1 << r.below(8),
        );
        kinds[kind as usize] += 1;
        if let Ok((p, _)) = ccsds::decode_packet(&datagram) {
            // A mutation the CRC-16 let through must still be a well-formed packet.
            let mut again = Vec::new();
            ccsds::encode_packet(&p, 0, &mut again).expect("a decoded packet re-encodes");
            extra += 1;
        }
        let _ = Exposure::decode_message(&datagram);
    }
    assert!(
        recovered == spliced && spliced > 100_000,
        "recovered {recovered} of {spliced}"
    );
    // Well under the 2^-16 a CRC-16 alone would pass: the length checks catch the rest.
    assert!(extra < INPUTS / 10_000, "{extra} mutated datagrams decoded");
    report("CCSDS", INPUTS, spliced, recovered, extra, &kinds);
}
