//! `stu-hil run`: the daemon's flags, turned into configuration overrides, and its start.

use std::path::PathBuf;

/// `stu-hil run`: every config key is also a flag. The named flags below cover the common
/// ones; `--set section.key=value` reaches any key of the file (see examples/*.toml).
#[derive(clap::Args)]
pub struct RunArgs {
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

pub fn toml_string(text: &str) -> String {
    format!("{:?}", text)
}

pub fn run_daemon(args: RunArgs) -> Result<(), String> {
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
    let settings = crate::config::ConfigFile::parse_with_overrides(&origin, &text, &overrides)
        .and_then(|f| f.validate())
        .map_err(|e| format!("configuration: {e}"))?;
    crate::cli::logging::init_logging();
    let catalog = std::sync::Arc::new(
        crate::measurement::catalog::Catalog::hipparcos().map_err(|e| e.to_string())?,
    );
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the runtime: {e}"))?;
    let summary = runtime
        .block_on(async {
            let signals = crate::daemon::signals::Events::take().map_err(|e| {
                crate::daemon::error::DaemonError::Io {
                    what: "signal handlers".into(),
                    source: e,
                }
            })?;
            crate::daemon::run_with_signals(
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
