//! The truth model of stu-sim checked against its formulas evaluated directly from the truth
//! CSV's own columns: the temperature terms, the S-curve, the magnitude-dependent NEA (paper
//! eq 12-13), and the misalignment seen by the nominal reference feed (eq 5-6).

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod sim_support;

use std::f64::consts::TAU;
use std::net::UdpSocket;
use std::time::Duration;

use sim_support::*;
use stu_protocols::ccsds::{decode_packet, Packet};

fn run(name: &str, extra: &[&str]) -> Vec<Row> {
    let dir = scratch(name);
    let truth = dir.join("truth.csv");
    let mut args = vec!["--truth", truth.to_str().unwrap(), "--rate", "0"];
    args.extend_from_slice(extra);
    assert!(Sim::spawn(&args).wait(Duration::from_secs(60)));
    read_truth(&truth).1
}

#[test]
fn temperature_terms_follow_the_orbital_cycle() {
    let (k, s) = (1000e-6, [0.01, -0.02]);
    let rows = run(
        "thermal",
        &[
            "--distortion",
            "none",
            "--nea-px",
            "0",
            "--exposures",
            "100",
            "--exposure-interval",
            "0.5",
            "--orbit-period-s",
            "40",
            "--plate-scale-ppm-per-c",
            "1000",
            "--ccd-shift-px-per-c",
            "0.01,-0.02",
            "--ccd-temp-c",
            "-5",
            "--ccd-temp-amp-c",
            "3",
            "--optics-temp-c",
            "20",
            "--optics-temp-amp-c",
            "4",
            "--optics-lag-s",
            "5",
        ],
    );
    let mut spread = (f64::MAX, f64::MIN);
    for r in &rows {
        let t = r.f("time_us") * 1e-6;
        let ccd = -5.0 + 3.0 * (TAU * t / 40.0).sin();
        let opt = 20.0 + 4.0 * (TAU * (t - 5.0) / 40.0).sin();
        assert!(
            (r.f("ccd_temp_c") - ccd).abs() < 0.001 && (r.f("optics_temp_c") - opt).abs() < 0.001
        );
        let (x, y) = (r.f("x_true_px"), r.f("y_true_px"));
        let dx = k * (opt - 20.0) * x + s[0] * (ccd + 5.0);
        let dy = k * (opt - 20.0) * y + s[1] * (ccd + 5.0);
        assert!((r.f("x_dist_px") - x - dx).abs() < 2e-6, "{r:?}");
        assert!((r.f("y_dist_px") - y - dy).abs() < 2e-6, "{r:?}");
        spread = (spread.0.min(opt), spread.1.max(opt));
    }
    assert!(
        spread.1 - spread.0 > 6.0,
        "the cycle was sampled: {spread:?}"
    );
}

#[test]
fn s_curve_is_a_pixel_phase_error() {
    let rows = run(
        "scurve",
        &[
            "--distortion",
            "none",
            "--nea-px",
            "0",
            "--exposures",
            "30",
            "--s-curve-px",
            "0.03",
            "--plate-scale-ppm-per-c",
            "0",
            "--ccd-shift-px-per-c",
            "0,0",
        ],
    );
    for r in &rows {
        let x = r.f("x_true_px");
        let phase = x - (x.floor() + 0.5);
        let want = 0.03 * (TAU * phase).sin();
        assert!((r.f("x_dist_px") - x - want).abs() < 2e-6);
    }
}

#[test]
fn centroid_noise_grows_with_magnitude_as_the_nea_model_says() {
    let rows = run(
        "nea",
        &[
            "--profile",
            "random",
            "--exposures",
            "2000",
            "--nea-px",
            "0.05",
            "--nea-ref-mag",
            "5",
        ],
    );
    // Normalised residuals (measured - distorted) / sigma(V) must have unit variance.
    let (mut sum2, mut n) = (0.0, 0.0);
    for r in &rows {
        let sigma = 0.05 * 10f64.powf(0.2 * (r.f("vmag") - 5.0));
        for a in ["x", "y"] {
            let e = r.f(&format!("{a}_meas_px")) - r.f(&format!("{a}_dist_px"));
            sum2 += (e / sigma).powi(2);
            n += 1.0;
        }
    }
    let var = sum2 / n;
    assert!(
        (var - 1.0).abs() < 0.05,
        "normalised variance {var} over {n} samples"
    );
}

#[test]
fn nominal_reference_differs_from_truth_by_the_misalignment() {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let port = sock.local_addr().unwrap().port().to_string();
    let dir = scratch("misalign");
    let truth = dir.join("truth.csv");
    let sim = Sim::spawn(&[
        "--ref-udp",
        &port,
        "--ref-attitude",
        "nominal",
        "--truth",
        truth.to_str().unwrap(),
        "--rate",
        "100",
        "--exposures",
        "10",
        "--misalign-arcsec",
        "30,-20,60",
    ]);
    let mut packets = Vec::new();
    let mut buf = [0u8; 2048];
    while packets.len() < 10 {
        let n = sock.recv(&mut buf).expect("reference packet");
        if let Ok((Packet::Reference(p), _)) = decode_packet(&buf[..n]) {
            packets.push(p);
        }
    }
    assert!(sim.wait(Duration::from_secs(30)));
    let truth = by_exposure(&read_truth(&truth).1);
    let theta = (30f64.powi(2) + 20f64.powi(2) + 60f64.powi(2)).sqrt();
    for p in &packets {
        let err = attitude_error_arcsec(p.q_stu_icrs, &truth[&u64::from(p.counter)][0]);
        assert!(
            (err - theta).abs() < 0.5,
            "nominal vs true: {err} arcsec, |theta| = {theta}"
        );
    }
}
