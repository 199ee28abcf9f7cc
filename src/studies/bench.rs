//! `stu-hil bench`: the daemon's latency and throughput, measured separately so queueing in one
//! does not spoil the other.
//!
//! - Latency: a writer thread plays the tracker on a pty pair at a fixed rate; the daemon (in
//!   this process, through its real serial adapter) reads the other side. Latency is from the
//!   moment the write of an exposure's last byte returns to the receipt of its corrected
//!   attitude packet on a 127.0.0.1 UDP listener.
//! - Throughput: a recorded stream of 15-star exposures replayed as fast as possible.

use crate::cli::bench::BenchArgs;
use crate::config::ConfigFile;
use crate::daemon;
use crate::measurement::catalog::Catalog;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::DistortionField;
use crate::measurement::distortion::Shape;
use crate::measurement::distortion::ShapeField;
use crate::measurement::geometry::attitude_from_boresight;
use crate::support::rng::SimRng;
use serialport::SerialPort;
use std::collections::HashMap;
use std::io::Write;
use std::net::UdpSocket;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use stu_protocols::ccsds::{decode_packet, Packet};
use stu_protocols::{Exposure, Star};

/// Exposures of real catalogue stars (15 each, the paper's count) at boresights uniform on the
/// sky, with the paper distortion and `noise_px` of white centroid noise per axis: the scenes of
/// this command and of `benches/case2.rs`.
pub fn fifteen_star_exposures(
    catalog: &Catalog,
    count: u32,
    seed: u64,
    noise_px: f64,
) -> Vec<Exposure> {
    let detector = Detector::default();
    let field = ShapeField::new(Shape::Paper, &detector, 0.1);
    let mut rng = SimRng::new(seed);
    let mut out = Vec::with_capacity(count as usize);
    while out.len() < count as usize {
        let q = attitude_from_boresight(
            rng.uniform_in(0.0, std::f64::consts::TAU),
            rng.uniform_in(-1.0, 1.0).asin(),
            rng.uniform_in(0.0, std::f64::consts::TAU),
        );
        let view = catalog.stars_in_view(&q, &detector, 7.0, 2026.0);
        if view.len() < 15 {
            continue;
        }
        let stars = view
            .iter()
            .take(15)
            .map(|s| {
                let f = field.offset_px(s.x_px, s.y_px, &Covariates::default());
                Star {
                    hip: s.star.hip,
                    x_px: s.x_px + f[0] + noise_px * rng.normal(),
                    y_px: s.y_px + f[1] + noise_px * rng.normal(),
                    mag: s.star.vmag,
                }
            })
            .collect();
        let k = out.len() as u32;
        out.push(Exposure {
            counter: k,
            time_us: u64::from(k) * 10_000,
            ccd_temp_c: 20.0,
            optics_temp_c: 20.0,
            attitude: None,
            stars,
        });
    }
    out
}

fn settings(overrides: &[(&str, String)]) -> Result<crate::config::settings::Settings, String> {
    let overrides: Vec<(String, String)> = overrides
        .iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect();
    ConfigFile::parse_with_overrides(Path::new("(bench)"), "", &overrides)
        .and_then(|f| f.validate())
        .map_err(|e| e.to_string())
}

fn runtime() -> Result<tokio::runtime::Runtime, String> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())
}

fn percentile_us(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Latency at a fixed exposure rate over a pty pair; returns sorted latencies in microseconds.
pub fn latency(catalog: Arc<Catalog>, count: u32, rate_hz: f64) -> Result<Vec<f64>, String> {
    let (mut master, slave) =
        serialport::TTYPort::pair().map_err(|e| format!("no pty pair: {e}"))?;
    let slave_path = slave.name().ok_or("pty has no name")?;
    let listener = UdpSocket::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    listener
        .set_read_timeout(Some(Duration::from_millis(200)))
        .map_err(|e| e.to_string())?;
    let destination = listener.local_addr().map_err(|e| e.to_string())?;
    let s = settings(&[
        ("input.device", format!("{slave_path:?}")),
        ("learning.mode", "\"self\"".into()),
        ("output.udp", format!("[\"{destination}\"]")),
        ("checkpoint.path", "\"\"".into()),
        ("status.every_s", "0".into()),
    ])?;
    let frames: Vec<Vec<u8>> = fifteen_star_exposures(&catalog, count, 7, 0.02)
        .iter()
        .map(|e| {
            let mut bytes = Vec::new();
            stu_protocols::uart::encode_exposure(e, &mut bytes).map(|_| bytes)
        })
        .collect::<Result<_, _>>()
        .map_err(|e| e.to_string())?;
    let written: Arc<Mutex<HashMap<u32, Instant>>> = Arc::new(Mutex::new(HashMap::new()));
    let received: Arc<Mutex<HashMap<u32, Instant>>> = Arc::new(Mutex::new(HashMap::new()));
    let rt = runtime()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    // The daemon on its own thread, as its own process would have it.
    let daemon = std::thread::spawn(move || {
        rt.block_on(daemon::run(
            s,
            catalog,
            async {
                let _ = stop_rx.await;
            },
            None,
        ))
    });
    // The receiver: attitude packets by counter.
    let recv_map = received.clone();
    let receiver = std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        let deadline = Instant::now() + Duration::from_secs(120);
        while Instant::now() < deadline {
            if let Ok(n) = listener.recv(&mut buf) {
                let at = Instant::now();
                let counter = match decode_packet(&buf[..n]) {
                    Ok((Packet::Attitude(a), _)) => Some(a.counter),
                    Ok((Packet::AttitudeV2(a), _)) => Some(a.counter),
                    _ => None,
                };
                if let Some(counter) = counter {
                    let mut m = recv_map.lock().unwrap_or_else(|p| p.into_inner());
                    m.insert(counter, at);
                    if counter + 1 >= count {
                        return;
                    }
                }
            }
        }
    });
    // Let the daemon open the port, then play the tracker at the rate asked for.
    std::thread::sleep(Duration::from_millis(500));
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let start = Instant::now();
    for (k, frame) in frames.iter().enumerate() {
        let due = start + period * k as u32;
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        // Stamped before the write: the daemon may answer before write_all returns.
        written
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(k as u32, Instant::now());
        master
            .write_all(frame)
            .map_err(|e| format!("pty write: {e}"))?;
    }
    let _ = receiver.join();
    let _ = stop_tx.send(());
    let _ = daemon.join();
    drop(slave);
    let w = written.lock().unwrap_or_else(|p| p.into_inner());
    let r = received.lock().unwrap_or_else(|p| p.into_inner());
    let mut lat: Vec<f64> = Vec::with_capacity(r.len());
    for (k, t0) in w.iter() {
        if let Some(t1) = r.get(k) {
            // An answer before its question would be a broken clock, never a figure.
            let Some(took) = t1.checked_duration_since(*t0) else {
                return Err(format!(
                    "exposure {k}: its attitude was received before its frame was written; no latency reported"
                ));
            };
            lat.push(took.as_secs_f64() * 1e6);
        }
    }
    lat.sort_by(f64::total_cmp);
    Ok(lat)
}

/// Throughput of a replayed file as fast as possible: (exposures processed, seconds).
pub fn throughput(catalog: Arc<Catalog>, count: u32, learning: &str) -> Result<(u64, f64), String> {
    let dir = std::env::temp_dir().join(format!("stu-hil-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let file = dir.join("replay.bin");
    let mut bytes = Vec::new();
    for e in fifteen_star_exposures(&catalog, count, 9, 0.02) {
        stu_protocols::uart::encode_exposure(&e, &mut bytes).map_err(|e| e.to_string())?;
    }
    std::fs::write(&file, &bytes).map_err(|e| e.to_string())?;
    let sink = UdpSocket::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    let s = settings(&[
        ("input.kind", "\"replay\"".into()),
        ("input.file", format!("{:?}", file.display().to_string())),
        ("input.replay_pace", "\"fast\"".into()),
        ("learning.mode", format!("{learning:?}")),
        (
            "output.udp",
            format!("[\"{}\"]", sink.local_addr().map_err(|e| e.to_string())?),
        ),
        ("checkpoint.path", "\"\"".into()),
        ("status.every_s", "0".into()),
    ])?;
    let rt = runtime()?;
    let start = Instant::now();
    let summary = rt
        .block_on(daemon::run(s, catalog, std::future::pending::<()>(), None))
        .map_err(|e| e.to_string())?;
    let seconds = start.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    Ok((summary.exposures_out, seconds))
}

/// Run both measurements and print them.
pub fn run_bench(args: BenchArgs) -> Result<(), String> {
    if !(args.rate.is_finite() && args.rate > 0.0)
        || args.latency_exposures == 0
        || args.replay_exposures == 0
    {
        return Err("--rate, --latency-exposures and --replay-exposures must be positive".into());
    }
    let catalog = Arc::new(Catalog::hipparcos().map_err(|e| e.to_string())?);
    let lat = latency(catalog.clone(), args.latency_exposures, args.rate)?;
    println!(
        "latency, pty -> daemon -> UDP, {} exposures of 15 stars at {} Hz: p50 {:.0} us, p99 {:.0} us, max {:.0} us ({} of {} packets received)",
        lat.len(),
        args.rate,
        percentile_us(&lat, 0.5),
        percentile_us(&lat, 0.99),
        lat.last().copied().unwrap_or(f64::NAN),
        lat.len(),
        args.latency_exposures
    );
    for learning in ["off", "self"] {
        let (n, seconds) = throughput(catalog.clone(), args.replay_exposures, learning)?;
        println!(
            "throughput, replay as fast as possible, learning {learning}: {n} exposures of 15 stars in {seconds:.2} s = {:.0} exposures/s",
            n as f64 / seconds
        );
    }
    let _ = std::io::stdout().flush();
    Ok(())
}
