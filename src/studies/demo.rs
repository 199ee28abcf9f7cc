//! `stu-hil demo`: no hardware, no config. Starts the `stu-sim` emulator on a real pty (so the
//! daemon's real serial adapter reads it) with a reference-attitude feed, runs the daemon
//! learning from that feed, then scores the run against the emulator's truth CSV: centroid and
//! attitude error, uncorrected vs corrected, and maps of the true and learned distortion.

use crate::cli::demo::DemoArgs;
use crate::config::ConfigFile;
use crate::daemon::{self, Progress};
use crate::estimators::interface::ErrorEstimator;
use crate::measurement::attitude::{solve_wahba, Observation};
use crate::measurement::catalog::Catalog;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::DistortionField;
use crate::measurement::distortion::Shape;
use crate::measurement::distortion::ShapeField;
use crate::measurement::geometry::{quat_from_wxyz, unproject};
use crate::studies::scoring::ScoreGrid;
use crate::support::csvio::CsvTable;
use crate::support::figures::Map;
use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The `stu-sim` binary beside this one; built with cargo first when running under `cargo run`
/// (which builds only the binary it runs).
fn emulator_binary() -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("cannot locate this executable: {e}"))?;
    let sim = exe.with_file_name("stu-sim");
    if sim.exists() {
        return Ok(sim);
    }
    if let (Ok(cargo), Ok(dir)) = (std::env::var("CARGO"), std::env::var("CARGO_MANIFEST_DIR")) {
        eprintln!("demo: building the stu-sim emulator first ...");
        let release = exe
            .parent()
            .and_then(|p| p.file_name())
            .is_some_and(|n| n == "release");
        let mut build = Command::new(cargo);
        build
            .current_dir(dir)
            .args(["build", "--quiet", "--bin", "stu-sim"]);
        if release {
            build.arg("--release");
        }
        let status = build
            .status()
            .map_err(|e| format!("cannot run cargo: {e}"))?;
        if status.success() && sim.exists() {
            return Ok(sim);
        }
    }
    Err(format!(
        "{} not found: build it with `cargo build --release --bins`",
        sim.display()
    ))
}

fn free_udp_port() -> Result<u16, String> {
    let socket =
        std::net::UdpSocket::bind("127.0.0.1:0").map_err(|e| format!("no free UDP port: {e}"))?;
    socket
        .local_addr()
        .map(|a| a.port())
        .map_err(|e| e.to_string())
}

struct Emulator {
    child: Child,
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Start the emulator and wait (bounded) until its pty link is in place.
fn start_emulator(
    args: &DemoArgs,
    link: &Path,
    truth: &Path,
    ref_port: u16,
) -> Result<Emulator, String> {
    let mut child = Command::new(emulator_binary()?)
        .args(["--uart", "pty", "--link"])
        .arg(link)
        // `--flag=value`, so a negative number reaches stu-sim's own check as a value.
        .arg(format!("--rate={}", args.rate))
        .arg("--exposure-interval=0.1")
        .arg(format!("--exposures={}", args.exposures))
        .arg(format!("--seed={}", args.seed))
        .arg(format!("--distortion={}", args.shape))
        .arg(format!("--amplitude-px={}", args.amplitude))
        // The demo's model has no covariates: keep the truth free of thermal terms.
        .args([
            "--plate-scale-ppm-per-c",
            "0",
            "--ccd-shift-px-per-c",
            "0,0",
        ])
        .args(["--ref-udp", &ref_port.to_string(), "--truth"])
        .arg(truth)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("cannot start stu-sim: {e}"))?;
    let stdout = child.stdout.take().ok_or("stu-sim has no stdout")?;
    let stderr = child.stderr.take().ok_or("stu-sim has no stderr")?;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if line.starts_with("stu-sim: link ") {
                let _ = tx.send(());
            }
        }
    });
    // The emulator's own messages (an argument it refuses, a warning) are the user's to read:
    // kept for the error below and passed through to our stderr.
    let said = Arc::new(std::sync::Mutex::new(String::new()));
    {
        let said = said.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("{line}");
                if let Ok(mut s) = said.lock() {
                    s.push_str(&line);
                    s.push('\n');
                }
            }
        });
    }
    let mut emulator = Emulator { child };
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        if rx.recv_timeout(Duration::from_millis(50)).is_ok() {
            return Ok(emulator);
        }
        let exited = emulator.child.try_wait().ok().flatten();
        if exited.is_some() || Instant::now() >= deadline {
            // Let the stderr reader catch the last lines.
            std::thread::sleep(Duration::from_millis(100));
            let text = said
                .lock()
                .map(|s| s.trim().to_string())
                .unwrap_or_default();
            let why = if text.is_empty() {
                "it printed nothing on stderr".to_string()
            } else {
                text
            };
            return Err(match exited {
                Some(status) => {
                    format!("stu-sim exited ({status}) before its pty link was up: {why}")
                }
                None => format!("stu-sim did not report its pty link within 20 s: {why}"),
            });
        }
    }
}

/// Centroid-error statistics (px) pooled over both axes.
#[derive(Debug, Clone, Copy, Default)]
struct ErrorStats {
    worst: f64,
    sum_sq: f64,
    n: usize,
}

impl ErrorStats {
    fn add(&mut self, e: [f64; 2]) {
        self.worst = self.worst.max(e[0].abs()).max(e[1].abs());
        self.sum_sq += e[0] * e[0] + e[1] * e[1];
        self.n += 2;
    }
    fn rms(&self) -> f64 {
        (self.sum_sq / self.n.max(1) as f64).sqrt()
    }
}

/// The demo's before/after numbers.
#[derive(Debug, Clone, Default)]
pub struct DemoScore {
    pub exposures_scored: usize,
    pub stars_scored: usize,
    pub centroid_uncorrected: (f64, f64),
    pub centroid_corrected: (f64, f64),
    pub distortion_rms: f64,
    pub residual_rms: f64,
    /// RMS cross-boresight and roll errors (arcsec).
    pub attitude_uncorrected_arcsec: (f64, f64),
    pub attitude_corrected_arcsec: (f64, f64),
}

/// Cross-boresight and roll (about STU +z) parts of an attitude error, arcsec.
fn error_parts(
    est: &nalgebra::UnitQuaternion<f64>,
    truth: &nalgebra::UnitQuaternion<f64>,
) -> (f64, f64) {
    let e = crate::measurement::attitude::error_vector(est, truth).map(|v| v.to_degrees() * 3600.0);
    (e.x.hypot(e.y), e.z.abs())
}

fn column(t: &CsvTable, name: &str) -> Result<usize, String> {
    t.require_column(name).map_err(|e| e.to_string())
}

/// Score the last third of the run from the truth and corrected logs.
pub fn score_run(
    truth: &Path,
    corrected: &Path,
    attitude: &Path,
    catalog: &Catalog,
    detector: &Detector,
    epoch_jyear: f64,
) -> Result<DemoScore, String> {
    let t = CsvTable::read(truth).map_err(|e| e.to_string())?;
    let c = CsvTable::read(corrected).map_err(|e| e.to_string())?;
    let a = CsvTable::read(attitude).map_err(|e| e.to_string())?;
    let truth = TruthLog::read(&t)?;
    let from = truth.last_exposure * 2 / 3;
    let centroids = CentroidScore::read(&c, &truth, from)?;
    let unc_att = uncorrected_attitudes(&centroids, &truth, catalog, detector, epoch_jyear);
    let cor_att = corrected_attitudes(&a, &centroids, &truth, from)?;
    let rms = |v: &[(f64, f64)]| {
        let n = v.len().max(1) as f64;
        (
            (v.iter().map(|x| x.0 * x.0).sum::<f64>() / n).sqrt(),
            (v.iter().map(|x| x.1 * x.1).sum::<f64>() / n).sqrt(),
        )
    };
    Ok(DemoScore {
        exposures_scored: centroids.per_exposure.len(),
        stars_scored: centroids.stars,
        centroid_uncorrected: (centroids.unc.worst, centroids.unc.rms()),
        centroid_corrected: (centroids.cor.worst, centroids.cor.rms()),
        distortion_rms: centroids.dist.rms(),
        residual_rms: centroids.resid.rms(),
        attitude_uncorrected_arcsec: rms(&unc_att),
        attitude_corrected_arcsec: rms(&cor_att),
    })
}

/// A number of a CSV table, the error as text.
fn number(table: &CsvTable, row: usize, col: usize) -> Result<f64, String> {
    table.number(row, col).map_err(|e| e.to_string())
}

/// The truth log, keyed for scoring.
struct TruthLog {
    /// True and distorted position `[x_true, y_true, x_dist, y_dist]` per (exposure, id as
    /// reported on the wire), and whether the star is misidentified.
    rows: HashMap<(u64, u64), ([f64; 4], bool)>,
    /// True attitude (w, x, y, z) and time tag per exposure.
    q: HashMap<u64, ([f64; 4], u64)>,
    last_exposure: u64,
}

impl TruthLog {
    /// Read the emulator's truth table.
    fn read(t: &CsvTable) -> Result<Self, String> {
        let hip_col = t
            .column("hip_reported")
            .map_or_else(|| column(t, "hip"), Ok)?;
        let cols: Vec<usize> = [
            "exposure",
            "x_true_px",
            "y_true_px",
            "x_dist_px",
            "y_dist_px",
            "time_us",
        ]
        .iter()
        .map(|n| column(t, n))
        .collect::<Result<_, _>>()?;
        let qcols: Vec<usize> = [
            "q_stu_icrs_w",
            "q_stu_icrs_x",
            "q_stu_icrs_y",
            "q_stu_icrs_z",
        ]
        .iter()
        .map(|n| column(t, n))
        .collect::<Result<_, _>>()?;
        let misid = t
            .column("hip")
            .filter(|_| t.column("hip_reported").is_some());
        let mut log = Self {
            rows: HashMap::new(),
            q: HashMap::new(),
            last_exposure: 0,
        };
        for row in 0..t.len() {
            let exposure = number(t, row, cols[0])? as u64;
            let hip = number(t, row, hip_col)? as u64;
            let wrong_id = misid.is_some_and(|m| t.text(row, m) != t.text(row, hip_col));
            let v = [
                number(t, row, cols[1])?,
                number(t, row, cols[2])?,
                number(t, row, cols[3])?,
                number(t, row, cols[4])?,
            ];
            log.rows.insert((exposure, hip), (v, wrong_id));
            let q = [
                number(t, row, qcols[0])?,
                number(t, row, qcols[1])?,
                number(t, row, qcols[2])?,
                number(t, row, qcols[3])?,
            ];
            log.q.insert(exposure, (q, number(t, row, cols[5])? as u64));
            log.last_exposure = log.last_exposure.max(exposure);
        }
        Ok(log)
    }
}

/// The centroid errors of the correctly identified stars from exposure `from` on.
struct CentroidScore {
    /// Measured minus true.
    unc: ErrorStats,
    /// Corrected minus true.
    cor: ErrorStats,
    /// The distortion itself.
    dist: ErrorStats,
    /// The distortion minus the correction applied.
    resid: ErrorStats,
    /// The measured stars `(hip, x, y)` per exposure.
    per_exposure: HashMap<u64, Vec<(u32, f64, f64)>>,
    stars: usize,
}

impl CentroidScore {
    /// Score the daemon's `corrected.csv` against the truth.
    fn read(c: &CsvTable, truth: &TruthLog, from: u64) -> Result<Self, String> {
        let cc: Vec<usize> = [
            "exposure",
            "hip",
            "x_meas_px",
            "y_meas_px",
            "x_corr_px",
            "y_corr_px",
        ]
        .iter()
        .map(|n| column(c, n))
        .collect::<Result<_, _>>()?;
        let mut score = Self {
            unc: ErrorStats::default(),
            cor: ErrorStats::default(),
            dist: ErrorStats::default(),
            resid: ErrorStats::default(),
            per_exposure: HashMap::new(),
            stars: 0,
        };
        for row in 0..c.len() {
            let exposure = number(c, row, cc[0])? as u64;
            if exposure < from {
                continue;
            }
            let hip = number(c, row, cc[1])? as u64;
            let Some(&(tv, wrong_id)) = truth.rows.get(&(exposure, hip)) else {
                continue;
            };
            if wrong_id {
                continue;
            }
            let (xm, ym, xc, yc) = (
                number(c, row, cc[2])?,
                number(c, row, cc[3])?,
                number(c, row, cc[4])?,
                number(c, row, cc[5])?,
            );
            score.unc.add([xm - tv[0], ym - tv[1]]);
            score.cor.add([xc - tv[0], yc - tv[1]]);
            let d = [tv[2] - tv[0], tv[3] - tv[1]];
            score.dist.add(d);
            score.resid.add([d[0] - (xm - xc), d[1] - (ym - yc)]);
            score
                .per_exposure
                .entry(exposure)
                .or_default()
                .push((hip as u32, xm, ym));
            score.stars += 1;
        }
        Ok(score)
    }
}

/// Uncorrected attitude errors (cross-boresight, roll; arcsec): Wahba from the measured
/// centroids of the scored stars.
fn uncorrected_attitudes(
    centroids: &CentroidScore,
    truth: &TruthLog,
    catalog: &Catalog,
    detector: &Detector,
    epoch_jyear: f64,
) -> Vec<(f64, f64)> {
    let f = detector.focal_px();
    let mut unc_att = Vec::new();
    for (exposure, stars) in &centroids.per_exposure {
        let Some((q, time_us)) = truth.q.get(exposure) else {
            continue;
        };
        let epoch = epoch_jyear + *time_us as f64 * 1e-6 / (365.25 * 86_400.0);
        let obs: Vec<Observation> = stars
            .iter()
            .filter_map(|(hip, x, y)| {
                catalog.get(*hip).map(|s| Observation {
                    stu: unproject(x / f, y / f),
                    icrs: s.unit_vector_at(epoch),
                    sigma_rad: 0.05 / f,
                })
            })
            .collect();
        let gated = crate::measurement::attitude::solve_validated(
            &obs,
            &crate::measurement::attitude::Gate::default(),
        )
        .solution;
        if let Some(sol) = gated.or_else(|| solve_wahba(&obs, None).ok()) {
            unc_att.push(error_parts(&sol.q_stu_icrs, &quat_from_wxyz(*q)));
        }
    }
    unc_att
}

/// Corrected attitude errors (cross-boresight, roll; arcsec): the daemon's valid attitudes of
/// the scored exposures, from `corrected_attitude.csv`.
fn corrected_attitudes(
    a: &CsvTable,
    centroids: &CentroidScore,
    truth: &TruthLog,
    from: u64,
) -> Result<Vec<(f64, f64)>, String> {
    let ac: Vec<usize> = [
        "exposure",
        "valid",
        "q_stu_icrs_w",
        "q_stu_icrs_x",
        "q_stu_icrs_y",
        "q_stu_icrs_z",
    ]
    .iter()
    .map(|n| column(a, n))
    .collect::<Result<_, _>>()?;
    let mut cor_att = Vec::new();
    for row in 0..a.len() {
        let exposure = number(a, row, ac[0])? as u64;
        if exposure < from
            || number(a, row, ac[1])? < 0.5
            || !centroids.per_exposure.contains_key(&exposure)
        {
            continue;
        }
        let Some((q, _)) = truth.q.get(&exposure) else {
            continue;
        };
        let est = quat_from_wxyz([
            number(a, row, ac[2])?,
            number(a, row, ac[3])?,
            number(a, row, ac[4])?,
            number(a, row, ac[5])?,
        ]);
        cor_att.push(error_parts(&est, &quat_from_wxyz(*q)));
    }
    Ok(cor_att)
}

fn write_maps(
    dir: &Path,
    detector: &Detector,
    truth: &ShapeField,
    learned: &dyn ErrorEstimator,
) -> Result<(), String> {
    let axis = ScoreGrid::EDGE_TO_EDGE.axis(detector);
    let p = Covariates::default();
    let limit = truth.offset_px(0.0, 0.0, &p)[0].abs().max(0.1);
    for (k, name) in ["x", "y"].iter().enumerate() {
        let mut true_values = Vec::new();
        let mut learned_values = Vec::new();
        let mut residual = Vec::new();
        for &y in &axis {
            for &x in &axis {
                let f = truth.offset_px(x, y, &p);
                let e = learned
                    .estimate(x + f[0], y + f[1], &p)
                    .unwrap_or([0.0, 0.0]);
                true_values.push(f[k]);
                learned_values.push(e[k]);
                residual.push(f[k] - e[k]);
            }
        }
        for (stem, title, values) in [
            (
                format!("true_distortion_{name}"),
                format!("True {name} distortion (px)"),
                true_values,
            ),
            (
                format!("learned_distortion_{name}"),
                format!("Learned {name} distortion (px), bounded GRNN"),
                learned_values,
            ),
            (
                format!("residual_{name}"),
                format!("Residual {name} distortion after correction (px)"),
                residual,
            ),
        ] {
            Map {
                title,
                values,
                side: axis.len(),
                half_extent_px: detector.half_extent_px(),
                limit,
                unit: "px".into(),
            }
            .write(dir, &stem)
            .map_err(|e| e.to_string())?;
        }
    }
    Ok(())
}

/// Progress on stderr: a bar redrawn in place on a terminal; elsewhere (a log file, a pipe)
/// one plain line per tenth of the run, so no carriage returns pile up.
struct ProgressReport {
    terminal: bool,
    tenths_shown: u64,
}

impl ProgressReport {
    fn new() -> Self {
        use std::io::IsTerminal;
        Self {
            terminal: std::io::stderr().is_terminal(),
            tenths_shown: 0,
        }
    }

    fn show(&mut self, done: u64, total: u64, learned: u64) {
        let fraction = done.min(total) as f64 / total.max(1) as f64;
        if self.terminal {
            let width = 40;
            let filled = (fraction * width as f64) as usize;
            eprint!(
                "\r[{}{}] {done}/{total} exposures, {learned} samples learned",
                "#".repeat(filled),
                ".".repeat(width - filled)
            );
            let _ = std::io::stderr().flush();
        } else {
            let tenths = (fraction * 10.0) as u64;
            if tenths > self.tenths_shown {
                self.tenths_shown = tenths;
                eprintln!("{done}/{total} exposures, {learned} samples learned");
            }
        }
    }
}

/// Run the demo.
pub fn run_demo(args: DemoArgs) -> Result<(), String> {
    let shape =
        Shape::parse(&args.shape).ok_or_else(|| format!("unknown shape `{}`", args.shape))?;
    if args.exposures < 30 || !args.rate.is_finite() || args.rate <= 0.0 {
        return Err("--exposures must be at least 30 and --rate positive".into());
    }
    std::fs::create_dir_all(&args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    let link = args.out.join("stu0");
    let truth = args.out.join("truth.csv");
    let checkpoint = args.out.join("model.ckpt");
    // A demo starts from nothing: remove what an earlier demo learned.
    for stale in [
        checkpoint.clone(),
        crate::estimators::checkpoint::previous_path(&checkpoint),
        args.out.join("corrected.csv"),
        args.out.join("corrected_attitude.csv"),
    ] {
        let _ = std::fs::remove_file(stale);
    }
    let ref_port = free_udp_port()?;
    let ground = Ground::listen()?;
    eprintln!("demo: stu-sim on a pty at {} ({} exposures at {} Hz, {} distortion {} px), daemon learning from its reference feed", link.display(), args.exposures, args.rate, args.shape, args.amplitude);
    let emulator = start_emulator(&args, &link, &truth, ref_port)?;
    let overrides: Vec<(String, String)> = vec![
        (
            "input.device".into(),
            format!("{:?}", link.display().to_string()),
        ),
        (
            "learning.reference_listen".into(),
            format!("\"127.0.0.1:{ref_port}\""),
        ),
        ("output.udp".into(), format!("[\"{}\"]", ground.address)),
        (
            "output.log_dir".into(),
            format!("{:?}", args.out.display().to_string()),
        ),
        (
            "checkpoint.path".into(),
            format!("{:?}", checkpoint.display().to_string()),
        ),
        ("status.every_s".into(), "0".into()),
    ];
    let settings = ConfigFile::parse_with_overrides(Path::new("(demo)"), "", &overrides)
        .and_then(|f| f.validate())
        .map_err(|e| e.to_string())?;
    let detector = settings.detector;
    let epoch = settings.epoch_jyear;
    let catalog = Arc::new(Catalog::hipparcos().map_err(|e| e.to_string())?);
    let started = Instant::now();
    let summary = run_daemon(settings, catalog.clone(), emulator, args.exposures)?;
    std::thread::sleep(Duration::from_millis(100));
    let packets = ground.stop();
    let elapsed = started.elapsed().as_secs_f64();
    let score = score_run(
        &truth,
        &args.out.join("corrected.csv"),
        &args.out.join("corrected_attitude.csv"),
        &catalog,
        &detector,
        epoch,
    )?;
    let field = ShapeField::new(shape, &detector, args.amplitude);
    write_maps(&args.out, &detector, &field, &summary.model)?;
    let squares: Vec<[f64; 2]> = summary.model.node_stats().iter().map(|n| n.q).collect();
    crate::estimators::uncertainty::draw_bounded_maps(
        &args.out,
        "coverage",
        &summary.model,
        &Covariates::default(),
        Some(&squares),
    )
    .map_err(|e| e.to_string())?;
    println!("stu-hil demo: {} exposures in {:.1} s over a real pty, {} samples learned (sigma {:.1} px), {} CCSDS packets received on {}",
        summary.exposures_out, elapsed, summary.model.samples_learned(), summary.model.lattice_sigma_px(), packets, ground.address);
    println!(
        "scored on the last third of the run: {} exposures, {} stars (truth: {})",
        score.exposures_scored,
        score.stars_scored,
        truth.display()
    );
    print_score_table(&score);
    println!(
        "maps (SVG + PNG) of the true, learned and residual distortion, the learned map beside its coverage (coverage.svg), logs and checkpoint: {}",
        args.out.display()
    );
    Ok(())
}

/// The ground segment: a listener on a thread of its own that counts the CCSDS packets that
/// arrive.
struct Ground {
    address: std::net::SocketAddr,
    counter: Arc<std::sync::atomic::AtomicU64>,
    done: Arc<std::sync::atomic::AtomicBool>,
}

impl Ground {
    /// Bind a loopback port and start counting.
    fn listen() -> Result<Self, String> {
        let socket = std::net::UdpSocket::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
        let address = socket.local_addr().map_err(|e| e.to_string())?;
        socket
            .set_read_timeout(Some(Duration::from_millis(200)))
            .map_err(|e| e.to_string())?;
        let ground = Self {
            address,
            counter: Arc::new(std::sync::atomic::AtomicU64::new(0)),
            done: Arc::new(std::sync::atomic::AtomicBool::new(false)),
        };
        let (counter, done) = (ground.counter.clone(), ground.done.clone());
        std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                if let Ok(n) = socket.recv(&mut buf) {
                    if stu_protocols::ccsds::decode_packet(&buf[..n]).is_ok() {
                        counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            }
        });
        Ok(ground)
    }

    /// Stop the listener; the packets counted.
    fn stop(&self) -> u64 {
        self.done.store(true, std::sync::atomic::Ordering::Relaxed);
        self.counter.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// Run the daemon on its own runtime until every one of `total` exposures is through (or the
/// emulator has finished and the link gone quiet), showing progress; the emulator is stopped
/// after.
fn run_daemon(
    settings: crate::config::settings::Settings,
    catalog: Arc<Catalog>,
    mut emulator: Emulator,
    total: u64,
) -> Result<daemon::RunSummary, String> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    let (progress_tx, mut progress_rx) = tokio::sync::watch::channel(Progress::default());
    let summary = runtime.block_on(async {
        let stop = async {
            let mut quiet_since = Instant::now();
            let mut last = Progress::default();
            let mut report = ProgressReport::new();
            loop {
                tokio::time::sleep(Duration::from_millis(100)).await;
                let p = *progress_rx.borrow_and_update();
                report.show(p.exposures_out, total, p.samples_learned);
                if p != last {
                    last = p;
                    quiet_since = Instant::now();
                }
                let emulator_done = emulator.child.try_wait().ok().flatten().is_some();
                // Done when every exposure is through, or the emulator has finished and the
                // link has been quiet for a second (exposures lost on the way are not waited for).
                if p.exposures_out >= total
                    || (emulator_done && quiet_since.elapsed() > Duration::from_secs(1))
                {
                    // Give the last references a moment to arrive.
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    break;
                }
                if quiet_since.elapsed() > Duration::from_secs(30) {
                    break;
                }
            }
        };
        daemon::run(settings, catalog, stop, Some(progress_tx)).await
    });
    eprintln!();
    let summary = summary.map_err(|e| e.to_string())?;
    drop(emulator);
    Ok(summary)
}

/// The demo's table: centroid, distortion and attitude errors, uncorrected and corrected.
fn print_score_table(score: &DemoScore) {
    println!();
    println!("  {:<44} {:>12} {:>12}", "", "uncorrected", "corrected");
    println!(
        "  {:<44} {:>12.4} {:>12.4}",
        "centroid error vs truth, worst (px)",
        score.centroid_uncorrected.0,
        score.centroid_corrected.0
    );
    println!(
        "  {:<44} {:>12.4} {:>12.4}",
        "centroid error vs truth, RMS (px)",
        score.centroid_uncorrected.1,
        score.centroid_corrected.1
    );
    println!(
        "  {:<44} {:>12.4} {:>12.4}",
        "distortion left, RMS (px, noise excluded)", score.distortion_rms, score.residual_rms
    );
    println!(
        "  {:<44} {:>12.2} {:>12.2}",
        "attitude error, cross-boresight RMS (arcsec)",
        score.attitude_uncorrected_arcsec.0,
        score.attitude_corrected_arcsec.0
    );
    println!(
        "  {:<44} {:>12.2} {:>12.2}",
        "attitude error, roll RMS (arcsec)",
        score.attitude_uncorrected_arcsec.1,
        score.attitude_corrected_arcsec.1
    );
    println!();
}
