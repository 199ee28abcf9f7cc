//! The `stu-hil` command line: argument parsing and a call into the library; exit codes are
//! decided here and nowhere else.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use stu_hil::estimators::gp::GpOptions;
use stu_hil::estimators::interface::InputScale;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::Shape;
use stu_hil::measurement::distortion::ShapeField;
use stu_hil::offline::calibrate;
use stu_hil::offline::calibrate_options::CalibrateOptions;
use stu_hil::offline::calibrate_options::EstimatorKind;
use stu_hil::offline::calibrate_options::SigmaChoice;
use stu_hil::studies::reproduce::{self, ReproduceConfig};

#[derive(Parser)]
#[command(
    name = "stu-hil",
    version,
    about = "Star tracker hardware-in-the-loop: learn and correct focal-plane distortion with a GRNN"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Reproduce the paper's section 5 example: a table over seeds and noise levels, and figures.
    Reproduce(ReproduceArgs),
    /// Fit a GRNN to a samples CSV; export the learned map as a distortion grid; correct queries.
    Calibrate(CalibrateArgs),
    /// Write a samples CSV like the paper's example (known attitude) for a chosen distortion.
    SimulateSamples(SimulateArgs),
    /// The live daemon: read a tracker, learn and correct its distortion, forward attitude.
    Run(Box<RunArgs>),
    /// Inspect, export or merge learned models (checkpoint files).
    #[command(subcommand)]
    Model(ModelCommand),
    /// No hardware, no config: the emulator on a real pty and the daemon learning from it,
    /// then a before/after table and the true and learned maps.
    Demo(stu_hil::studies::demo::DemoArgs),
    /// Measure the daemon: latency at 100 Hz over a pty, and replay throughput.
    Bench(stu_hil::studies::bench::BenchArgs),
    /// Learn a map from a recorded raw telemetry stream (no truth needed): external (with a
    /// reference CSV), bootstrap or self; export it as a grid or a checkpoint.
    CalibrateRecord(stu_hil::offline::calibrate_record::CalibrateRecordArgs),
    /// Calibration without a reference attitude: Case 1 (external) vs Case 2 (bootstrap, self)
    /// on the same emulator recordings; tables and residual maps.
    Case2(stu_hil::studies::case2_study::Case2Args),
}

/// `stu-hil run`: every config key is also a flag. The named flags below cover the common
/// ones; `--set section.key=value` reaches any key of the file (see examples/*.toml).
#[derive(clap::Args)]
struct RunArgs {
    /// Configuration file (TOML); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// input.kind: uart, slcan, can or replay.
    #[arg(long)]
    input: Option<String>,
    /// input.device: serial device of the tracker (or an slcan adapter).
    #[arg(long)]
    device: Option<String>,
    /// input.baud: line rate, bit/s [default: 115200] (ICD-UART section 1).
    #[arg(long)]
    baud: Option<u32>,
    /// input.parity: none, even or odd.
    #[arg(long)]
    parity: Option<String>,
    /// input.stop_bits: 1 or 2.
    #[arg(long)]
    stop_bits: Option<u8>,
    /// input.interface: SocketCAN interface (with --input can).
    #[arg(long)]
    can_interface: Option<String>,
    /// input.file: a recorded raw stream to replay (with --input replay); streamed, so a FIFO
    /// or device works too. A missing or unreadable file stops the start.
    #[arg(long)]
    replay: Option<PathBuf>,
    /// input.replay_pace: recorded or fast [default: fast]. At recorded pace a time-tag step
    /// above input.replay_max_gap_s (default 10 s) re-anchors the pace clock (logged).
    #[arg(long)]
    replay_pace: Option<String>,
    /// learning.mode: external, self, bootstrap or off.
    #[arg(long)]
    learning: Option<String>,
    /// learning.reference_listen: UDP address for reference-attitude packets.
    #[arg(long)]
    reference_listen: Option<String>,
    /// learning.frozen: start with learning frozen (SIGUSR1 freezes, SIGUSR2 unfreezes).
    #[arg(long)]
    frozen: bool,
    /// model.sigma: px (0.1 to 10000), `auto` or `schedule` [default: auto].
    #[arg(long)]
    sigma: Option<String>,
    /// model.prior_grid: a distortion grid CSV to start from.
    #[arg(long)]
    prior_grid: Option<PathBuf>,
    /// output.udp: CCSDS destination IP:PORT, IPv4 or IPv6 such as [::1]:10015 (repeatable;
    /// replaces the file's list) [default: 127.0.0.1:10015]. Checked at start; a broadcast
    /// address needs `--set output.udp_broadcast=true`.
    #[arg(long)]
    udp: Vec<String>,
    /// output.inline_kind: uart or slcan re-emission on --inline-device, or can on
    /// `--set output.inline_interface="can1"`.
    #[arg(long)]
    inline_kind: Option<String>,
    /// output.inline_device: second serial port that receives the corrected exposures. Without
    /// --inline-kind the kind is the input's (uart or slcan); with a SocketCAN input it must be
    /// given.
    #[arg(long)]
    inline_device: Option<String>,
    /// output.log_dir: write corrected.csv and corrected_attitude.csv here.
    #[arg(long)]
    log_dir: Option<PathBuf>,
    /// checkpoint.path [default: stu-hil-model.ckpt, in the working directory].
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// checkpoint.every_s.
    #[arg(long)]
    checkpoint_every: Option<f64>,
    /// No checkpoints (checkpoint.path = ""): nothing learned survives a restart.
    #[arg(long, conflicts_with = "checkpoint")]
    no_checkpoint: bool,
    /// status.every_s: seconds between status lines.
    #[arg(long)]
    status_every: Option<f64>,
    /// Any key: `section.key=value` (TOML value syntax), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

#[derive(Subcommand)]
enum ModelCommand {
    /// Print a model's layout and learning state.
    Inspect {
        /// Checkpoint file.
        checkpoint: PathBuf,
        /// Also draw the learned map beside its coverage (n_eff) and standard errors into this
        /// directory (model_maps.svg and .png).
        #[arg(long)]
        figures: Option<PathBuf>,
    },
    /// Export a model's map as a distortion grid CSV (x_px,y_px,dx_px,dy_px).
    ExportGrid {
        checkpoint: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Largest grid spacing, px.
        #[arg(long, default_value_t = 8.0)]
        grid_step: f64,
    },
    /// Merge N models of the same layout (accumulators add exactly) into a new checkpoint:
    /// `model merge OUT IN...` (OUT must not exist yet) or `model merge --out OUT IN...`.
    Merge {
        /// OUT then the inputs, or only the inputs with --out.
        #[arg(required = true, num_args = 1..)]
        paths: Vec<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
        /// Sigma of the merged model, px, or `rate`: the sigma of the input with the most
        /// samples scaled by (n_total / n_input)^(-1/(d+4)).
        #[arg(long, default_value = "rate")]
        sigma: String,
    },
}

/// The detector, shared by several subcommands.
#[derive(clap::Args, Clone, Copy)]
struct DetectorArgs {
    /// Detector pixels per side.
    #[arg(long, default_value_t = 512)]
    pixels: u32,
    /// Full field of view per side, degrees.
    #[arg(long, default_value_t = 8.0)]
    fov_deg: f64,
}

impl DetectorArgs {
    fn detector(&self) -> Result<Detector, String> {
        Detector::new(self.pixels, self.fov_deg).map_err(|e| e.to_string())
    }
}

#[derive(clap::Args)]
struct CalibrateArgs {
    /// Samples CSV: x_meas_px,y_meas_px,x_ref_px,y_ref_px[,b_v,ccd_temp_c,optics_temp_c]; several
    /// files (repeat the flag or list them) or directories of *.csv are merged.
    #[arg(long, required = true, num_args = 1..)]
    samples: Vec<PathBuf>,
    /// Write the bounded model (checkpoint format) for `model merge` or the daemon.
    #[arg(long)]
    save_model: Option<PathBuf>,
    /// Lattice step of the bounded model, px (default: from the row count when streaming, 8
    /// otherwise); models to be merged need the same step.
    #[arg(long)]
    lattice_step: Option<f64>,
    /// Progress bar on stderr: auto (when stderr is a terminal), always or never.
    #[arg(long, default_value = "auto")]
    progress: String,
    /// Stream the inputs (two passes, bounded memory) above this many rows; covariates (with
    /// fixed or auto scales), --s-curve and every estimator work there too, the lattice GP
    /// and the bounded model (with covariate bins) on all the rows.
    #[arg(long, default_value_t = stu_hil::offline::calibrate_options::STREAM_ABOVE_ROWS)]
    stream_above: usize,
    /// Kernel width in px (0.1 to 10000), or `auto`: leave-one-out over 23 values from 200 px
    /// down to 3.6 px.
    #[arg(long, default_value = "auto")]
    sigma: String,
    /// auto (every candidate ranked by leave-one-out error, the best used), exact (eq 20-21,
    /// the reference), local-linear, gp (Gaussian process), gp-trend (the GP with a Legendre
    /// trend), online (the daemon's model) or lattice-gp (a Gaussian process on the daemon's
    /// 8 px lattice, any n; position only). Above --stream-above, auto also ranks online and
    /// lattice-gp, fitted on all the rows, on the same held-out rows.
    #[arg(long, default_value = "auto")]
    estimator: String,
    /// gp/auto: most samples the GP hyperparameter search uses (a random subsample above).
    #[arg(long, default_value_t = GpOptions::default().fit_subsample)]
    gp_hyperfit_samples: usize,
    /// gp/auto: most samples of the exact GP solve (a random subsample above; memory
    /// 8 n^2 bytes per axis).
    #[arg(long, default_value_t = GpOptions::default().max_exact)]
    gp_max_exact: usize,
    /// Write the learned error profile as a distortion grid CSV (x_px,y_px,dx_px,dy_px).
    #[arg(long)]
    export_grid: Option<PathBuf>,
    /// Largest spacing of the exported grid, px.
    #[arg(long, default_value_t = 8.0)]
    grid_step: f64,
    /// Points to correct: a CSV with a header row and columns x_meas_px,y_meas_px (measured
    /// centroids, px, on the detector), plus b_v,ccd_temp_c,optics_temp_c when the samples
    /// carry them; other columns are copied through (protocols/csv-formats.md).
    #[arg(long, requires = "predictions")]
    query: Option<PathBuf>,
    /// Where to write the query rows with dx_px,dy_px,x_corr_px,y_corr_px added.
    #[arg(long, requires = "query")]
    predictions: Option<PathBuf>,
    /// Covariate scale: px per magnitude of B-V (eq 16), or `auto` (leave-one-out).
    #[arg(long, default_value_t = InputScale::DEFAULT.b_v_px_per_mag.to_string())]
    b_v_scale: String,
    /// Covariate scale: px per degree C of CCD temperature, or `auto`.
    #[arg(long, default_value_t = InputScale::DEFAULT.ccd_px_per_c.to_string())]
    ccd_scale: String,
    /// Covariate scale: px per degree C of optics temperature, or `auto`.
    #[arg(long, default_value_t = InputScale::DEFAULT.optics_px_per_c.to_string())]
    optics_scale: String,
    /// `auto`: every covariate scale chosen by leave-one-out, starting from the values given;
    /// `fixed`: as given (a per-scale `auto` still applies).
    #[arg(long, default_value = "fixed")]
    covariate_scales: String,
    /// Also fit the pixel-phase (S-curve) error, a Fourier series of H harmonics (default 3,
    /// at most 8) in each axis' sub-pixel phase, jointly with the smooth map by backfitting;
    /// its coefficients go beside the grid as GRID.s-curve.csv (protocols/csv-formats.md) and
    /// the predictions include it.
    #[arg(long, value_name = "H", num_args = 0..=1)]
    s_curve: Option<Option<usize>>,
    #[command(flatten)]
    detector: DetectorArgs,
}

#[derive(clap::Args)]
struct SimulateArgs {
    /// Output samples CSV.
    #[arg(long)]
    out: PathBuf,
    /// Number of samples (the paper: 4500).
    #[arg(long, default_value_t = 4500)]
    count: usize,
    /// Per-axis centroid noise, px.
    #[arg(long, default_value_t = 0.02)]
    noise: f64,
    /// Truth distortion: paper, radial, legendre[:SEED].
    #[arg(long, default_value = "paper", value_parser = parse_shape)]
    shape: Shape,
    /// Worst-case amplitude of the truth distortion, px.
    #[arg(long, default_value_t = 0.1)]
    amplitude: f64,
    /// Pixel-phase (S-curve) error added to each measured axis, px: A sin(2 pi phase) of the
    /// true position, phase = x - floor(x) - 1/2 (as stu-sim's --s-curve-px).
    #[arg(long, default_value_t = 0.0)]
    s_curve_px: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[command(flatten)]
    detector: DetectorArgs,
}

#[derive(clap::Args)]
struct ReproduceArgs {
    /// Exposures per data set (the paper: 300).
    #[arg(long, default_value_t = 300)]
    exposures: usize,
    /// Stars per exposure at uniformly random positions (the paper: 15).
    #[arg(long, default_value_t = 15)]
    stars: usize,
    /// Per-axis centroid noise levels to table, px, comma separated.
    #[arg(long, value_delimiter = ',', default_values_t = [0.02, 0.05, 0.1])]
    noise: Vec<f64>,
    /// Number of seeds (data sets) per noise level.
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    /// First seed; the others follow it.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Truth distortion: paper, radial, legendre[:SEED].
    #[arg(long, default_value = "paper", value_parser = parse_shape)]
    shape: Shape,
    /// Worst-case amplitude of the truth distortion, px.
    #[arg(long, default_value_t = 0.1)]
    amplitude: f64,
    /// Grid step of the bounded online model, px.
    #[arg(long, default_value_t = 8.0)]
    grid_step: f64,
    /// Directory for the figures (SVG + PNG); none when omitted.
    #[arg(long, default_value = "out/reproduce")]
    figures: PathBuf,
    /// Do not write figures.
    #[arg(long)]
    no_figures: bool,
}

fn parse_shape(text: &str) -> Result<Shape, String> {
    Shape::parse(text).ok_or_else(|| {
        format!("unknown shape `{text}` (expected paper, radial or legendre[:SEED])")
    })
}

fn run_reproduce(args: ReproduceArgs) -> Result<(), String> {
    if args.noise.iter().any(|n| !(n.is_finite() && *n >= 0.0)) {
        return Err("--noise values must be finite and non-negative".into());
    }
    if args.exposures == 0 || args.stars == 0 || args.seeds == 0 {
        return Err("--exposures, --stars and --seeds must be positive".into());
    }
    let config = ReproduceConfig {
        detector: Detector::default(),
        exposures: args.exposures,
        stars_per_exposure: args.stars,
        noise_levels_px: args.noise,
        seeds: (args.seed..args.seed + args.seeds).collect(),
        shape: args.shape,
        amplitude_px: args.amplitude,
        online_grid_step_px: args.grid_step,
        figures_dir: (!args.no_figures).then_some(args.figures.clone()),
        ..ReproduceConfig::default()
    };
    let tables = reproduce::run(&config).map_err(|e| e.to_string())?;
    print!("{}", reproduce::format_tables(&config, &tables));
    if !args.no_figures {
        println!(
            "\nfigures 1-7 (SVG and PNG) written to {}",
            args.figures.display()
        );
    }
    Ok(())
}

/// The leave-one-out range of `calibrate --sigma auto` (the grid runs from the top down to the
/// first value at or below the bottom: 200 px down to 3.6 px).
const CALIBRATE_SIGMA_AUTO_PX: (f64, f64) = (4.0, 200.0);

/// A path as the file system resolves it, for comparing an output with an input: the
/// canonical parent directory and the file name (the output need not exist yet).
fn resolved(path: &std::path::Path) -> Option<PathBuf> {
    if let Ok(p) = path.canonicalize() {
        return Some(p);
    }
    let name = path.file_name()?;
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.canonicalize().ok()?,
        _ => std::env::current_dir().ok()?,
    };
    Some(parent.join(name))
}

/// Refuse an output that would overwrite one of the inputs.
fn check_outputs_are_not_inputs(
    inputs: &[(&str, &std::path::Path)],
    outputs: &[(&str, Option<&std::path::Path>)],
) -> Result<(), String> {
    for (out_flag, out) in outputs {
        let Some(out) = out else { continue };
        let Some(out_resolved) = resolved(out) else {
            continue;
        };
        for (in_flag, input) in inputs {
            if resolved(input).as_ref() == Some(&out_resolved) {
                return Err(format!(
                    "{out_flag} {} is the same file as {in_flag} {}: it would overwrite the input; choose another path",
                    out.display(),
                    input.display()
                ));
            }
        }
    }
    Ok(())
}

fn run_calibrate(args: CalibrateArgs) -> Result<(), String> {
    let sigma = if args.sigma == "auto" {
        SigmaChoice::Auto {
            min_px: CALIBRATE_SIGMA_AUTO_PX.0,
            max_px: CALIBRATE_SIGMA_AUTO_PX.1,
        }
    } else {
        let value: f64 = args.sigma.trim().parse().map_err(|_| {
            format!(
                "--sigma `{}` is neither a number of pixels nor `auto`",
                args.sigma
            )
        })?;
        SigmaChoice::Fixed(
            stu_hil::config::check_sigma_px(value).map_err(|m| format!("--sigma: {m}"))?,
        )
    };
    let mut inputs: Vec<(&str, &std::path::Path)> = args
        .samples
        .iter()
        .map(|p| ("--samples", p.as_path()))
        .collect();
    if let Some(q) = &args.query {
        inputs.push(("--query", q.as_path()));
    }
    check_outputs_are_not_inputs(
        &inputs,
        &[
            ("--export-grid", args.export_grid.as_deref()),
            ("--predictions", args.predictions.as_deref()),
            ("--save-model", args.save_model.as_deref()),
        ],
    )?;
    let progress = stu_hil::offline::calibrate_options::ProgressMode::parse(&args.progress)
        .ok_or_else(|| {
            format!(
                "--progress `{}`: expected auto, always or never",
                args.progress
            )
        })?;
    if let (Some(grid), Some(predictions)) = (&args.export_grid, &args.predictions) {
        if resolved(grid).is_some() && resolved(grid) == resolved(predictions) {
            return Err(format!(
                "--export-grid and --predictions are the same file {}",
                grid.display()
            ));
        }
    }
    let estimator = EstimatorKind::parse(&args.estimator).ok_or_else(|| {
        format!(
            "--estimator `{}`: expected auto, exact, local-linear, gp, gp-trend, online or lattice-gp",
            args.estimator
        )
    })?;
    if !(args.grid_step.is_finite() && args.grid_step >= 0.5) {
        return Err(format!(
            "--grid-step {} px must be at least 0.5",
            args.grid_step
        ));
    }
    use stu_hil::estimators::covariate_scales::{parse_scale, resolve};
    let parsed = [&args.b_v_scale, &args.ccd_scale, &args.optics_scale].map(|t| parse_scale(t));
    let mut values = [None; 3];
    for ((slot, p), flag) in values.iter_mut().zip(parsed).zip(["b-v", "ccd", "optics"]) {
        *slot = p.map_err(|m| format!("--{flag}-scale {m}"))?;
    }
    let (scale, mut scale_auto) = resolve(values, InputScale::DEFAULT);
    match args.covariate_scales.as_str() {
        "auto" => scale_auto = [true; 3],
        "fixed" => {}
        other => {
            return Err(format!(
                "--covariate-scales `{other}`: expected auto or fixed"
            ))
        }
    }
    let mut samples = args.samples.into_iter();
    let options = CalibrateOptions {
        samples: samples.next().ok_or("--samples: give at least one file")?,
        sigma,
        estimator,
        detector: args.detector.detector()?,
        scale,
        scale_auto,
        export_grid: args.export_grid.clone(),
        grid_step_px: args.grid_step,
        query: args.query,
        predictions: args.predictions.clone(),
        gp: GpOptions {
            fit_subsample: args.gp_hyperfit_samples,
            max_exact: args.gp_max_exact,
            ..GpOptions::default()
        },
        s_curve_harmonics: args
            .s_curve
            .map(|h| {
                stu_hil::estimators::phase::check_harmonics(
                    h.unwrap_or(stu_hil::estimators::phase::DEFAULT_HARMONICS),
                )
            })
            .transpose()
            .map_err(|e| format!("--s-curve: {e}"))?,
        large: stu_hil::offline::calibrate_options::ScaleOptions {
            extra_samples: samples.collect(),
            save_model: args.save_model.clone(),
            lattice_step_px: args.lattice_step,
            progress,
            stream_above: args.stream_above,
        },
    };
    if !options.scale.is_valid() {
        return Err("covariate scales must be finite and non-negative".into());
    }
    let report = calibrate::run(&options, |w| eprintln!("stu-hil: warning: {w}"))
        .map_err(|e| e.to_string())?;
    let sigma = if report.sigma_px > 0.0 {
        format!(
            ", GRNN sigma = {:.2} px ({:.5} at unit focal length){}",
            report.sigma_px,
            report.sigma_px / options.detector.focal_px(),
            match &report.cv {
                Some(cv) => format!(
                    ", chosen by leave-one-out over {} values, LOO RMS {:.4} px",
                    cv.curve.len(),
                    cv.best.loo_rms_px
                ),
                None => String::new(),
            }
        )
    } else {
        String::new()
    };
    eprintln!(
        "calibrate: n = {}, outlier rows dropped: {} (coarse fit) + {} (leave-one-out), {} fitted, covariates: {}{}{sigma}",
        report.samples + report.rows_dropped.0 + report.rows_dropped.1,
        report.rows_dropped.0,
        report.rows_dropped.1,
        report.samples,
        if report.covariates_used.is_empty() {
            "none".to_string()
        } else {
            report.covariates_used.join(",")
        },
        match &report.selection {
            Some(s) => format!(", estimator {}", s.chosen().name),
            None => String::new(),
        },
    );
    if let Some(c) = &report.covariate_scales {
        eprintln!(
            "calibrate: {}",
            stu_hil::estimators::covariate_scales::describe(c)
        );
    }
    if let Some(fit) = &report.s_curve {
        eprintln!("{}", stu_hil::estimators::phase::describe_backfit(fit));
    }
    if let Some(s) = &report.stream {
        eprintln!(
            "calibrate: streamed {} rows in two passes; gate dropped {} (reservoir of {}: {} dropped); bounded model lattice {:.3} px{}, leave-one-out over {} rows{}",
            s.rows,
            s.dropped,
            s.reservoir,
            s.reservoir_dropped,
            s.lattice_step_px,
            if s.covariate_nodes.iter().any(|n| *n > 1) {
                format!(
                    " x covariate nodes b_v {} ccd {} optics {}",
                    s.covariate_nodes[0], s.covariate_nodes[1], s.covariate_nodes[2]
                )
            } else {
                String::new()
            },
            s.loo_rows,
            if report.s_curve.is_some() {
                "; s-curve: backfitted on the reservoir, then learned from every kept row"
            } else {
                ""
            }
        );
    }
    if let Some(path) = &args.save_model {
        eprintln!("calibrate: wrote the bounded model to {}", path.display());
    }
    if let Some(selection) = &report.selection {
        for (k, c) in selection.candidates.iter().enumerate() {
            eprintln!(
                "calibrate: estimator {:<12} leave-one-out RMS {:.5} px ({}){}",
                c.name,
                c.loo_rms_px,
                c.parameters,
                if k == selection.chosen {
                    "  <- chosen"
                } else {
                    ""
                }
            );
        }
        if let Some(path) = &report.selection_file {
            eprintln!(
                "calibrate: wrote the estimator selection to {}",
                path.display()
            );
        }
    }
    if let (Some(nodes), Some(path)) = (report.grid_nodes, &args.export_grid) {
        let c = report.grid_covariates;
        let at = if report.covariates_used.is_empty() {
            String::new()
        } else {
            format!(
                " (at the median covariates: b_v {:.3}, ccd {:.2} C, optics {:.2} C)",
                c.b_v, c.ccd_temp_c, c.optics_temp_c
            )
        };
        eprintln!(
            "calibrate: wrote {nodes} grid nodes to {}{at}",
            path.display()
        );
    }
    if let (Some(rows), Some(path)) = (report.predictions_written, &args.predictions) {
        eprintln!(
            "calibrate: wrote {rows} corrected rows to {}",
            path.display()
        );
    }
    Ok(())
}

fn run_simulate(args: SimulateArgs) -> Result<(), String> {
    if !(args.noise.is_finite() && args.noise >= 0.0) || args.count == 0 {
        return Err("--noise must be non-negative and --count positive".into());
    }
    if !(args.s_curve_px.is_finite() && args.s_curve_px >= 0.0) {
        return Err("--s-curve-px must be non-negative".into());
    }
    let detector = args.detector.detector()?;
    let field = ShapeField::new(args.shape, &detector, args.amplitude);
    // Streamed: constant memory whatever the count.
    let samples = stu_hil::offline::calibrate_scale::SimulatedSamples::new(
        &field, &detector, args.count, args.noise, args.seed,
    );
    // The S-curve is a function of the true position's phase, as stu-sim injects it.
    let s_curve_px = args.s_curve_px;
    let samples = samples.map(move |mut s| {
        if s_curve_px > 0.0 {
            let truth = [s.x_meas_px - s.error_px[0], s.y_meas_px - s.error_px[1]];
            let add = truth.map(|v| {
                s_curve_px
                    * (std::f64::consts::TAU * stu_hil::estimators::phase::pixel_phase(v)).sin()
            });
            (s.x_meas_px, s.y_meas_px) = (s.x_meas_px + add[0], s.y_meas_px + add[1]);
            s.error_px = [s.error_px[0] + add[0], s.error_px[1] + add[1]];
        }
        s
    });
    let rows = stu_hil::offline::calibrate_scale::write_samples_csv(&args.out, samples)
        .map_err(|e| format!("{}: cannot write: {e}", args.out.display()))?;
    eprintln!(
        "simulate-samples: wrote {rows} samples to {}",
        args.out.display()
    );
    Ok(())
}

fn toml_string(text: &str) -> String {
    format!("{:?}", text)
}

fn run_daemon(args: RunArgs) -> Result<(), String> {
    let mut overrides: Vec<(String, String)> = Vec::new();
    let mut put = |key: &str, value: String| overrides.push((key.to_string(), value));
    if let Some(v) = &args.input {
        put("input.kind", toml_string(v));
    }
    if let Some(v) = &args.device {
        put("input.device", toml_string(v));
    }
    if let Some(v) = args.baud {
        put("input.baud", v.to_string());
    }
    if let Some(v) = &args.parity {
        put("input.parity", toml_string(v));
    }
    if let Some(v) = args.stop_bits {
        put("input.stop_bits", v.to_string());
    }
    if let Some(v) = &args.can_interface {
        put("input.interface", toml_string(v));
    }
    if let Some(v) = &args.replay {
        put("input.file", toml_string(&v.display().to_string()));
    }
    if let Some(v) = &args.replay_pace {
        put("input.replay_pace", toml_string(v));
    }
    if let Some(v) = &args.learning {
        put("learning.mode", toml_string(v));
    }
    if let Some(v) = &args.reference_listen {
        put("learning.reference_listen", toml_string(v));
    }
    if args.frozen {
        put("learning.frozen", "true".into());
    }
    if let Some(v) = &args.sigma {
        put("model.sigma", toml_string(v));
    }
    if let Some(v) = &args.prior_grid {
        put("model.prior_grid", toml_string(&v.display().to_string()));
    }
    if !args.udp.is_empty() {
        let list: Vec<String> = args.udp.iter().map(|u| toml_string(u)).collect();
        put("output.udp", format!("[{}]", list.join(",")));
    }
    if let Some(v) = &args.inline_kind {
        put("output.inline_kind", toml_string(v));
    }
    if let Some(v) = &args.inline_device {
        put("output.inline_device", toml_string(v));
    }
    if let Some(v) = &args.log_dir {
        put("output.log_dir", toml_string(&v.display().to_string()));
    }
    if let Some(v) = &args.checkpoint {
        put("checkpoint.path", toml_string(&v.display().to_string()));
    }
    if args.no_checkpoint {
        put("checkpoint.path", "\"\"".into());
    }
    if let Some(v) = args.checkpoint_every {
        put("checkpoint.every_s", v.to_string());
    }
    if let Some(v) = args.status_every {
        put("status.every_s", v.to_string());
    }
    for item in &args.set {
        let (key, value) = item
            .split_once('=')
            .ok_or_else(|| format!("--set `{item}`: expected section.key=value"))?;
        put(key.trim(), value.trim().to_string());
    }
    let (origin, text) = match &args.config {
        Some(path) => (
            path.clone(),
            std::fs::read_to_string(path)
                .map_err(|e| format!("{}: cannot read: {e}", path.display()))?,
        ),
        None => (PathBuf::from("(no config file)"), String::new()),
    };
    let settings = stu_hil::config::ConfigFile::parse_with_overrides(&origin, &text, &overrides)
        .and_then(|f| f.validate())
        .map_err(|e| format!("configuration: {e}"))?;
    stu_hil::studies::demo::init_logging();
    let catalog = std::sync::Arc::new(
        stu_hil::measurement::catalog::Catalog::hipparcos().map_err(|e| e.to_string())?,
    );
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the runtime: {e}"))?;
    let summary = runtime
        .block_on(async {
            let signals = stu_hil::daemon::signals::Events::take().map_err(|e| {
                stu_hil::daemon::error::DaemonError::Io {
                    what: "signal handlers".into(),
                    source: e,
                }
            })?;
            stu_hil::daemon::run_with_signals(
                settings,
                catalog,
                std::future::pending::<()>(),
                Some(signals),
                None,
            )
            .await
        })
        .map_err(|e| e.to_string())?;
    eprintln!(
        "stu-hil: stopped after {} exposures in, {} out ({} not CCSDS-encodable, {} UDP send errors, {} inline dropped), {} samples learned, {} checkpoints written, {} failed",
        summary.pipeline.exposures,
        summary.exposures_out,
        summary.encode_failures,
        summary.udp_send_errors,
        summary.inline_dropped,
        summary.model.samples_learned(),
        summary.checkpoints_written,
        summary.checkpoint_failures
    );
    if let Some(e) = summary.input_error {
        return Err(format!("input failed: {e}"));
    }
    match summary.final_checkpoint_error {
        Some(e) => Err(format!(
            "the final checkpoint failed, what was learned since the last good one is lost: {e}"
        )),
        None => Ok(()),
    }
}

fn run_model(command: ModelCommand) -> Result<(), String> {
    use stu_hil::estimators::checkpoint;
    let read_versioned = |path: &PathBuf| -> Result<
        (stu_hil::estimators::grnn::online::OnlineGrnn, Option<u32>),
        String,
    > {
        let bytes =
            std::fs::read(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        let model = checkpoint::decode(path, &bytes).map_err(|e| e.to_string())?;
        Ok((model, checkpoint::header_version(&bytes)))
    };
    match command {
        ModelCommand::Inspect {
            checkpoint: path,
            figures,
        } => {
            let (m, version) = read_versioned(&path)?;
            let c = m.config();
            let occupied = m.accumulators().iter().filter(|a| a[2] > 0.0).count();
            let total_weight: f64 = m.accumulators().iter().map(|a| a[2]).sum();
            println!("checkpoint       {}", path.display());
            if let Some(v) = version {
                println!("format           {v}");
            }
            println!(
                "detector         {} px, {} deg",
                c.detector.pixels, c.detector.fov_deg
            );
            println!(
                "grid             step {:.2} px, {} centres, {} with data",
                m.grid_step_px(),
                m.accumulators().len(),
                occupied
            );
            println!(
                "covariate scales b_v {} px/mag, ccd {} px/C, optics {} px/C",
                c.scale.b_v_px_per_mag, c.scale.ccd_px_per_c, c.scale.optics_px_per_c
            );
            if let Some(term) = m.linear_term() {
                println!("{}", term.describe());
            }
            println!("sigma            {:.2} px", m.sigma_px());
            println!(
                "samples learned  {} (accumulated weight {:.1}, priors included)",
                m.samples_learned(),
                total_weight
            );
            println!(
                "learning         {}",
                if m.is_frozen() { "frozen" } else { "active" }
            );
            println!("memory           {} bytes", m.memory_bytes());
            if let Some(dir) = figures {
                let p =
                    m.reference_covariates(stu_hil::measurement::covariates::Covariates::default());
                // A format-1 checkpoint kept no squared outputs (its migrated ones carry no
                // spread), so its map shows the coverage without standard errors.
                let squares: Option<Vec<[f64; 2]>> =
                    (version >= Some(2)).then(|| m.node_stats().iter().map(|n| n.q).collect());
                let drawn = stu_hil::estimators::uncertainty::draw_bounded_maps(
                    &dir,
                    "model_maps",
                    &m,
                    &p,
                    squares.as_deref(),
                )
                .map_err(|e| e.to_string())?;
                println!(
                    "maps             {} in {}",
                    drawn.join(" | "),
                    dir.display()
                );
            }
            Ok(())
        }
        ModelCommand::ExportGrid {
            checkpoint: path,
            out,
            grid_step,
        } => {
            use stu_hil::estimators::interface::ErrorEstimator;
            let (m, version) = read_versioned(&path)?;
            if !(grid_step.is_finite() && grid_step >= 0.5) {
                return Err(format!("--grid-step {grid_step} px must be at least 0.5"));
            }
            // A linear covariate at its reference value: the grid is the position map.
            let p = m.reference_covariates(stu_hil::measurement::covariates::Covariates::default());
            let grid = stu_hil::measurement::distortion::DistortionGrid::sample(
                &m.config().detector,
                grid_step,
                |x, y| m.estimate(x, y, &p).unwrap_or([0.0, 0.0]),
            );
            // n_eff and standard errors from the accumulators (format 2 keeps the squared
            // outputs they need; a format-1 checkpoint has none, so its grid goes without).
            let with =
                stu_hil::estimators::uncertainty::attach_bounded(&grid, &m, &p, version >= Some(2));
            let columns = if with.is_some() {
                " with n_eff,se_x_px,se_y_px"
            } else {
                " (a format-1 checkpoint keeps no output spread: no uncertainty columns)"
            };
            let grid = with.unwrap_or(grid);
            stu_hil::support::atomic_file::write_atomic(&out, grid.to_csv().as_bytes())
                .map_err(|e| format!("{}: cannot write: {e}", out.display()))?;
            eprintln!(
                "model: wrote {} nodes to {}{columns}",
                grid.nodes().count(),
                out.display()
            );
            Ok(())
        }
        ModelCommand::Merge { paths, out, sigma } => {
            use stu_hil::offline::calibrate_scale::{merge_models, MergeSigma};
            let (out, inputs) = match out {
                Some(out) => (out, paths),
                None => {
                    let mut paths = paths.into_iter();
                    let out = paths.next().ok_or("model merge: give OUT and the inputs")?;
                    if out.exists() {
                        return Err(format!(
                            "model merge: {} exists; the first path is the output (OUT IN...): use --out to overwrite",
                            out.display()
                        ));
                    }
                    (out, paths.collect())
                }
            };
            if inputs.is_empty() {
                return Err("model merge: no input models".into());
            }
            let sigma = if sigma == "rate" {
                MergeSigma::Rate
            } else {
                let value: f64 = sigma.trim().parse().map_err(|_| {
                    format!("--sigma `{sigma}` is neither a number of pixels nor `rate`")
                })?;
                MergeSigma::Fixed(
                    stu_hil::config::check_sigma_px(value).map_err(|m| format!("--sigma: {m}"))?,
                )
            };
            let input_refs: Vec<(&str, &std::path::Path)> =
                inputs.iter().map(|p| ("input", p.as_path())).collect();
            check_outputs_are_not_inputs(&input_refs, &[("--out", Some(out.as_path()))])?;
            let merged = merge_models(&inputs, sigma).map_err(|e| e.to_string())?;
            stu_hil::support::atomic_file::write_atomic(&out, &checkpoint::encode(&merged))
                .map_err(|e| format!("{}: cannot write: {e}", out.display()))?;
            eprintln!(
                "model: merged {} models, {} samples, sigma {:.2} px, into {}",
                inputs.len(),
                merged.samples_learned(),
                merged.sigma_px(),
                out.display()
            );
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    // The daemon's signal handlers go in before anything else, argument parsing included, so a
    // signal sent while it starts is acted on once it runs instead of killing it.
    if std::env::args_os().nth(1).is_some_and(|a| a == "run") {
        if let Err(e) = stu_hil::daemon::signals::install() {
            eprintln!("stu-hil: cannot install the signal handlers: {e}");
            return ExitCode::FAILURE;
        }
    }
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Reproduce(args) => run_reproduce(args),
        Command::Calibrate(args) => run_calibrate(args),
        Command::SimulateSamples(args) => run_simulate(args),
        Command::Run(args) => run_daemon(*args),
        Command::Model(command) => run_model(command),
        Command::Demo(args) => stu_hil::studies::demo::run_demo(args),
        Command::Bench(args) => stu_hil::studies::bench::run_bench(args),
        Command::Case2(args) => stu_hil::studies::case2_study::run_case2(args),
        Command::CalibrateRecord(args) => {
            stu_hil::offline::calibrate_record::run_calibrate_record(args)
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("stu-hil: {message}");
            ExitCode::FAILURE
        }
    }
}
