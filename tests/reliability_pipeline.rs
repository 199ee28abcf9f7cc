//! The daemon's whole path in process under hostile input (docs/running.md, "What it survives"): a
//! recorded UART stream of 10^6 mutated frames (bit flips, truncations, splices of two valid
//! frames, random bytes) with valid exposures of real catalogue stars spliced in between them,
//! replayed through `daemon::run` (decoder, pipeline with learning from its own solution, CSV
//! log) as fast as it goes.
//!
//! Held: no panic; the log holds exactly the spliced exposures, in order (the oracle is the
//! list of exposures the test built and encoded with the golden-vector-verified encoder); the
//! pipeline's counters agree with what was spliced in (stars in, stars with an unknown id and
//! stars off the detector that the test planted); every logged attitude is a finite unit
//! quaternion; the model learned and its sigma is finite and positive.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use std::collections::HashSet;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::sync::Arc;
use stu_hil::config::ConfigFile;
use stu_hil::measurement::catalog::Catalog;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::geometry::attitude_from_boresight;
use stu_hil::support::rng::SimRng;
use stu_protocols::uart;
use stu_protocols::{Exposure, Star};

/// One valid exposure is spliced in after this many mutated frames on average.
const VALID_EVERY: u64 = 10;
/// An id the shipped catalogue (V <= 7) does not hold.
const UNKNOWN_HIP: u32 = 999_999;

/// Valid exposures of 5-15 real stars at random attitudes; one in eight also carries a star with
/// an unknown id and one in eight a star off the detector, both of which the pipeline must drop
/// and count while the exposure still goes out.
fn pool(catalog: &Catalog, rng: &mut SimRng) -> Vec<Exposure> {
    let detector = Detector::default();
    let mut out = Vec::new();
    while out.len() < 400 {
        let q = attitude_from_boresight(
            rng.uniform_in(0.0, std::f64::consts::TAU),
            rng.uniform_in(-1.0, 1.0).asin(),
            rng.uniform_in(0.0, std::f64::consts::TAU),
        );
        // Stars 6 px inside the edge, so centroid noise never takes one off the detector.
        let mut view = catalog.stars_in_view(&q, &detector, 7.0, 2026.0);
        view.retain(|s| s.x_px.abs() < 250.0 && s.y_px.abs() < 250.0);
        if view.len() < 5 {
            continue;
        }
        let n = view.len().min(5 + rng.below(11) as usize);
        let mut stars: Vec<Star> = view
            .iter()
            .take(n)
            .map(|s| Star {
                hip: s.star.hip,
                x_px: s.x_px + 0.02 * rng.normal(),
                y_px: s.y_px + 0.02 * rng.normal(),
                mag: s.star.vmag,
            })
            .collect();
        if rng.chance(0.125) {
            stars.push(Star {
                hip: UNKNOWN_HIP,
                x_px: 10.0,
                y_px: -10.0,
                mag: 5.0,
            });
        }
        if rng.chance(0.125) {
            let hip = stars[0].hip;
            stars.push(Star {
                hip,
                x_px: 1000.0,
                y_px: -900.0,
                mag: 5.0,
            });
        }
        let k = out.len() as u32;
        out.push(Exposure {
            counter: k,
            time_us: u64::from(k) * 100_000,
            ccd_temp_c: 20.0,
            optics_temp_c: 18.0,
            attitude: None,
            stars,
        });
    }
    out
}

/// One mutated frame made from the encodings in `frames`: random bytes, bit flips, a
/// truncation that loses at least the closing FEND and a CRC byte, or a splice of two frames;
/// never a copy of a valid frame.
fn mutated(rng: &mut SimRng, frames: &[Vec<u8>], out: &mut Vec<u8>) {
    let pick = |rng: &mut SimRng| &frames[rng.below(frames.len() as u64) as usize];
    let a = pick(rng);
    let start = out.len();
    match rng.below(4) {
        0 => out.extend((0..rng.below(120)).map(|_| rng.next_u64() as u8)),
        1 => {
            while out.len() == start || out[start..] == a[..] {
                out.truncate(start);
                out.extend_from_slice(a);
                for _ in 0..1 + rng.below(8) {
                    let i = start + rng.below(a.len() as u64) as usize;
                    out[i] ^= 1 << rng.below(8);
                }
            }
        }
        2 => out.extend_from_slice(&a[..rng.below(a.len() as u64 - 1) as usize]),
        _ => {
            let b = pick(rng);
            loop {
                out.truncate(start);
                out.extend_from_slice(&a[..1 + rng.below(a.len() as u64 - 1) as usize]);
                out.extend_from_slice(&b[1 + rng.below(b.len() as u64 - 1) as usize..]);
                if out[start..] != a[..] && out[start..] != b[..] {
                    break;
                }
            }
        }
    }
}

fn column(header: &str, name: &str) -> usize {
    header
        .split(',')
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("no column {name} in {header}"))
}

#[test]
#[ignore = "full tier: 10^6 mutated frames, about 30 s"]
fn a_million_mutated_frames_through_the_daemon_in_process() {
    mutated_frames_through_the_daemon(1_000_000);
}

#[test]
fn two_hundred_thousand_mutated_frames_through_the_daemon_in_process() {
    mutated_frames_through_the_daemon(200_000);
}

/// `inputs` mutated frames with valid exposures spliced in, replayed through `daemon::run`.
fn mutated_frames_through_the_daemon(inputs: usize) {
    let catalog = Arc::new(Catalog::hipparcos().expect("shipped catalogue"));
    let mut rng = SimRng::new(0xD1E5_0008);
    let exposures = pool(&catalog, &mut rng);
    let frames: Vec<Vec<u8>> = exposures
        .iter()
        .map(|e| {
            let mut w = Vec::new();
            uart::encode_exposure(e, &mut w).expect("encodable");
            w
        })
        .collect();

    let dir = std::env::temp_dir().join(format!(
        "stu-hil-reliab-pipe-{inputs}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("hostile.bin");
    let mut oracle: Vec<u32> = Vec::new();
    let (mut stars_in, mut unknown, mut off) = (0u64, 0u64, 0u64);
    {
        let mut w = BufWriter::new(std::fs::File::create(&file).unwrap());
        let mut buf = Vec::new();
        for _ in 0..inputs {
            buf.clear();
            if rng.below(VALID_EVERY) == 0 {
                let k = rng.below(exposures.len() as u64) as usize;
                let e = &exposures[k];
                buf.extend_from_slice(&frames[k]);
                oracle.push(e.counter);
                stars_in += e.stars.len() as u64;
                unknown += e.stars.iter().filter(|s| s.hip == UNKNOWN_HIP).count() as u64;
                off += e.stars.iter().filter(|s| s.x_px == 1000.0).count() as u64;
            }
            mutated(&mut rng, &frames, &mut buf);
            w.write_all(&buf).unwrap();
        }
        w.write_all(&[uart::FEND]).unwrap();
        w.flush().unwrap();
    }
    assert!(
        oracle.len() > inputs * 9 / 100
            && unknown > inputs as u64 / 200
            && off > inputs as u64 / 200
    );

    let log_dir = dir.join("log");
    // A loopback sink that never reads: datagrams beyond its buffer are dropped by the kernel,
    // after the daemon has sent them.
    let sink = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let q = |p: &Path| format!("{:?}", p.display().to_string());
    let overrides: Vec<(String, String)> = [
        ("input.kind", "\"replay\"".to_string()),
        ("input.file", q(&file)),
        ("input.replay_pace", "\"fast\"".into()),
        ("learning.mode", "\"self\"".into()),
        (
            "output.udp",
            format!("[\"{}\"]", sink.local_addr().unwrap()),
        ),
        ("output.log_dir", q(&log_dir)),
        ("checkpoint.path", "\"\"".into()),
        ("status.every_s", "0".into()),
    ]
    .iter()
    .map(|(k, v)| (k.to_string(), v.clone()))
    .collect();
    let settings = ConfigFile::parse_with_overrides(Path::new("(test)"), "", &overrides)
        .and_then(|f| f.validate())
        .expect("settings");
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let summary = rt
        .block_on(stu_hil::daemon::run(
            settings,
            catalog,
            std::future::pending::<()>(),
            None,
        ))
        .expect("daemon run");

    let bad: u64 = summary.bad_frames.values().sum();
    println!(
        "pipeline: {inputs} mutated frames, {} valid exposures spliced in, {} out, bad frames {bad} \
         {:?}, samples learned {}, sigma {:.1} px",
        oracle.len(),
        summary.exposures_out,
        summary.bad_frames,
        summary.model.samples_learned(),
        summary.model.sigma_px()
    );
    assert_eq!(summary.exposures_out, oracle.len() as u64);
    assert_eq!(summary.pipeline.exposures, oracle.len() as u64);
    assert_eq!(summary.pipeline.stars_in, stars_in);
    assert_eq!(summary.pipeline.stars_unknown_id, unknown);
    assert_eq!(summary.pipeline.stars_off_detector, off);
    assert!(bad >= inputs as u64 / 2, "bad frames {bad}");
    assert!(summary.model.samples_learned() > oracle.len() as u64);
    let sigma = summary.model.sigma_px();
    assert!(sigma.is_finite() && sigma > 0.0, "sigma {sigma}");

    // The log: exactly the spliced exposures, in order, each with a finite unit quaternion.
    let text = std::fs::read_to_string(log_dir.join("corrected_attitude.csv")).unwrap();
    let mut lines = text.lines();
    let header = lines.next().expect("header");
    let (c_exp, c_w) = (column(header, "exposure"), column(header, "q_stu_icrs_w"));
    let mut logged = Vec::with_capacity(oracle.len());
    let mut valid = 0usize;
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        logged.push(f[c_exp].parse::<u32>().unwrap());
        let q: Vec<f64> = f[c_w..c_w + 4].iter().map(|v| v.parse().unwrap()).collect();
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-9, "quaternion {q:?} in {line}");
        valid += usize::from(f[column(header, "valid")] == "1");
    }
    assert!(
        logged == oracle,
        "the log is not the list of spliced exposures"
    );
    let distinct: HashSet<u32> = logged.iter().copied().collect();
    assert!(distinct.len() > 300);
    // Clean 5-15 star fields solve: all but a few are valid.
    assert!(
        valid * 100 >= logged.len() * 95,
        "{valid} of {} valid",
        logged.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
