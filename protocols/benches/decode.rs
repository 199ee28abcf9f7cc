//! Decode throughput (README.md §6): UART frames in MB/s and exposures/s on one core, CAN
//! reassembly in frames/s. Run with `cargo bench -p stu-protocols`.

// Measurement code, not the product: unwrap and expect allowed.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)]

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use std::hint::black_box;
use stu_protocols::can::{self, CanReassembler};
use stu_protocols::uart::{self, UartDecoder};
use stu_protocols::{Exposure, Star, TelemetryDecoder, TrackerAttitude};

/// A deterministic exposure with `n` stars spread over the detector.
fn exposure(counter: u32, n: usize) -> Exposure {
    let mut s = u64::from(counter).wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    Exposure {
        counter,
        time_us: 1_000_000 + u64::from(counter) * 100_000,
        ccd_temp_c: 21.5,
        optics_temp_c: 18.25,
        attitude: Some(TrackerAttitude {
            q_stu_icrs: [0.5, -0.5, 0.5, 0.5],
            valid: true,
        }),
        stars: (0..n)
            .map(|i| Star {
                hip: 1000 + i as u32,
                x_px: next() * 511.0 - 255.5,
                y_px: next() * 511.0 - 255.5,
                mag: next() * 7.0,
            })
            .collect(),
    }
}

fn bench(c: &mut Criterion) {
    // 1000 exposures of 32 stars each: realistic frames, escapes included.
    let exposures: Vec<Exposure> = (0..1000).map(|i| exposure(i, 32)).collect();
    let mut wire = Vec::new();
    for e in &exposures {
        uart::encode_exposure(e, &mut wire).expect("encodable");
    }
    let mut g = c.benchmark_group("uart_decode");
    g.throughput(Throughput::Bytes(wire.len() as u64));
    g.bench_function("bytes_1000x32stars", |b| {
        let mut out = Vec::with_capacity(1000);
        b.iter(|| {
            let mut dec = UartDecoder::new();
            out.clear();
            for chunk in wire.chunks(4096) {
                dec.push(black_box(chunk), 0, &mut out);
            }
            assert_eq!(out.len(), 1000);
        })
    });
    g.throughput(Throughput::Elements(exposures.len() as u64));
    g.bench_function("exposures_1000x32stars", |b| {
        let mut out = Vec::with_capacity(1000);
        b.iter(|| {
            let mut dec = UartDecoder::new();
            out.clear();
            dec.push(black_box(&wire), 0, &mut out);
            assert_eq!(out.len(), 1000);
        })
    });
    g.finish();

    let mut frames = Vec::new();
    for e in exposures.iter().take(200) {
        can::encode_exposure_into(e, &mut frames).expect("encodable");
    }
    let mut g = c.benchmark_group("can_reassembly");
    g.throughput(Throughput::Elements(frames.len() as u64));
    g.bench_function("frames_200x32stars", |b| {
        let mut out = Vec::with_capacity(200);
        b.iter(|| {
            let mut r = CanReassembler::default();
            out.clear();
            for (i, f) in frames.iter().enumerate() {
                r.push(black_box(f), i as u64, &mut out);
            }
            assert_eq!(out.len(), 200);
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
