//! The daemon's counters as the status line and as a Prometheus text-format endpoint
//! (`status.metrics_listen`, off unless configured). Both render the same [`Metrics`], so every
//! failure the status line shows is also a metric. The event loop renders a snapshot every
//! tick; the server task only serves it, so a slow or broken scraper never touches the pipeline.

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// The latest rendered metrics, shared with the server task.
pub type Snapshot = Arc<Mutex<String>>;

/// The inline relay's counters (ICD-UART section 5).
#[derive(Debug, Clone, Copy, Default)]
pub struct Relay {
    /// Non-exposure messages from the tracker, and those not relayed (no UART inline link,
    /// or its queue full).
    pub messages_in: u64,
    pub messages_dropped: u64,
    /// Tracker messages written to the flight computer.
    pub to_fc_written: u64,
    /// Host commands read from the flight computer, written to the tracker, and dropped.
    pub commands_from_fc: u64,
    pub commands_to_tracker: u64,
    pub commands_dropped: u64,
    /// Bad frames and exposures from the flight computer (never relayed).
    pub from_fc_rejected: u64,
    /// Error replies of an slcan inline adapter.
    pub adapter_errors: u64,
}

/// Counters to render.
#[derive(Debug, Clone, Default)]
pub struct Metrics<'a> {
    pub link_up: bool,
    pub exposures_in: u64,
    /// Exposures delivered to at least one output (a UDP destination or the inline port).
    pub exposures_out: u64,
    /// Over the last status interval (status line only).
    pub exposures_out_per_s: f64,
    /// Exposures whose CCSDS packets could not be encoded (sent nowhere over UDP).
    pub encode_failures: u64,
    pub udp_send_errors: u64,
    /// Exposures and messages the inline port could not take or lost (port down, write failed).
    pub inline_dropped: u64,
    pub bad_frames: Vec<(&'a str, u64)>,
    /// Bytes in runs longer than any frame with no frame in them.
    pub garbage_bytes: u64,
    pub stars_dropped: Vec<(&'static str, u64)>,
    pub samples_learned: u64,
    /// Samples not learned, by reason (the learning gate, learning frozen).
    pub samples_rejected: Vec<(&'static str, u64)>,
    pub frozen: bool,
    pub sigma_px: f64,
    /// The estimator the live correction comes from (`grnn`, `local-linear`, `lattice-gp`).
    pub estimator: &'static str,
    /// Lattice GP solves that failed or did not converge (the last good lattice kept serving).
    pub gp_failures: u64,
    /// Lattices installed (refreshes on the loop and background jobs), and the seconds since
    /// the last one (`None` before the first).
    pub lattice_installs: u64,
    pub lattice_age_s: Option<f64>,
    /// Background work stopped by its time budget or cancelled, by kind (`refresh`: the lattice
    /// GP of a refresh; `search`: the sigma and estimator search; `scales`: the covariate
    /// scale search).
    pub jobs_cancelled: Vec<(&'static str, u64)>,
    /// Background jobs still running when shutdown stopped waiting for them.
    pub jobs_abandoned: u64,
    /// Background lattice refresh jobs run, their summed run time (s), and jobs the duty-cycle
    /// throttle held back (the daemon's `background_refresh` module).
    pub refresh_jobs: u64,
    pub refresh_busy_s: f64,
    pub refresh_throttled: u64,
    /// Attitudes sent with valid = 0, by reason code name (ICD-OUT §3.4).
    pub attitudes_invalid: Vec<(&'static str, u64)>,
    pub references: u64,
    pub references_rejected: Vec<(&'static str, u64)>,
    pub unmatched: u64,
    pub relay: Relay,
    /// Bytes of a replay read so far.
    pub replay_bytes: Option<u64>,
    pub checkpoints: u64,
    pub checkpoint_failures: u64,
    /// Over the last status interval (status line only; `None` without a valid attitude).
    pub residual_rms_arcsec: Option<f64>,
    pub latency_p50_us: u64,
    pub latency_p99_us: u64,
    /// Telecommands by outcome: `accepted`, a rejection reason, or a `dropped_*` case.
    pub telecommands: Vec<(&'a str, u64)>,
    /// The telecommand part of the status line (empty without a telecommand port).
    pub telecommand_status: String,
    /// Estimates not emitted because they were not finite, by kind: `corrections` (the star
    /// dropped) and `attitudes` (sent as no solution).
    pub non_finite_estimates: Vec<(&'static str, u64)>,
    /// The reference check's part of the status line and its metrics `(name, help, type,
    /// value)` (empty unless learning is external).
    pub reference_status: String,
    pub reference_metrics: Vec<(&'static str, &'static str, &'static str, String)>,
}

fn reasons(list: &[(&str, u64)]) -> String {
    let items: Vec<String> = list.iter().map(|(k, v)| format!("{k} {v}")).collect();
    items.join(", ")
}

/// The status line (without its `status: ` prefix): the state, then every failure counter
/// that is not zero (a counter that is zero is left out, so the line stays readable; the
/// metrics endpoint has them all).
pub fn status_line(m: &Metrics<'_>) -> String {
    let mut line = format!(
        "link {} | exposures in {} out {} ({:.1}/s) | attitudes invalid [{}] | learned {}{} | samples rejected [{}] | sigma {} px | estimator {} | lattice installs {} age {} | refresh jobs {} throttled {} | refs {} rejected [{}] unmatched {}{} | checkpoints {} failed {}{} | residual RMS {} | latency p50 {} us p99 {} us",
        if m.link_up { "up" } else { "down" },
        m.exposures_in,
        m.exposures_out,
        m.exposures_out_per_s,
        reasons(&m.attitudes_invalid),
        m.samples_learned,
        if m.frozen { " (frozen)" } else { "" },
        reasons(&m.samples_rejected),
        short(m.sigma_px),
        m.estimator,
        m.lattice_installs,
        m.lattice_age_s
            .map_or("-".to_string(), |a| format!("{a:.1} s")),
        m.refresh_jobs,
        m.refresh_throttled,
        m.references,
        reasons(&m.references_rejected),
        m.unmatched,
        m.reference_status,
        m.checkpoints,
        m.checkpoint_failures,
        match m.replay_bytes {
            Some(b) => format!(" | replay {:.1} MiB read", b as f64 / 1048576.0),
            None => String::new(),
        },
        m.residual_rms_arcsec.map_or(
            "- (no valid attitude)".to_string(),
            |r| format!("{r:.2}\" (valid)")
        ),
        m.latency_p50_us,
        m.latency_p99_us,
    );
    let r = &m.relay;
    let relayed = [
        r.messages_in,
        r.to_fc_written,
        r.messages_dropped,
        r.commands_from_fc,
        r.commands_to_tracker,
        r.commands_dropped,
        r.from_fc_rejected,
        r.adapter_errors,
    ];
    if relayed.iter().any(|v| *v > 0) {
        let _ = write!(
            line,
            " | relay: tracker messages {} to fc {} dropped {}, fc commands {} to tracker {} dropped {}, fc frames rejected {}, adapter errors {}",
            r.messages_in,
            r.to_fc_written,
            r.messages_dropped,
            r.commands_from_fc,
            r.commands_to_tracker,
            r.commands_dropped,
            r.from_fc_rejected,
            r.adapter_errors
        );
    }
    let faults = faults(m);
    if !faults.is_empty() {
        let _ = write!(line, " | faults: {}", faults.join(", "));
    }
    line.push_str(&m.telecommand_status);
    line
}

/// Every failure counter that is not zero, as `name value` (or `name [reason value, ...]`); the
/// inline relay's are in its own group, shown while it relays anything.
fn faults(m: &Metrics<'_>) -> Vec<String> {
    let mut out: Vec<String> = [
        ("encode failures", m.encode_failures),
        ("udp send errors", m.udp_send_errors),
        ("inline dropped", m.inline_dropped),
        ("garbage bytes", m.garbage_bytes),
        ("lattice GP failures", m.gp_failures),
        ("background jobs abandoned", m.jobs_abandoned),
    ]
    .into_iter()
    .filter(|(_, v)| *v > 0)
    .map(|(k, v)| format!("{k} {v}"))
    .collect();
    for (name, list) in [
        ("bad frames", &m.bad_frames),
        ("stars dropped", &m.stars_dropped),
        ("background jobs cancelled", &m.jobs_cancelled),
        ("non-finite estimates", &m.non_finite_estimates),
    ] {
        let nonzero: Vec<(&str, u64)> = list.iter().copied().filter(|(_, v)| *v > 0).collect();
        if !nonzero.is_empty() {
            out.push(format!("{name} [{}]", reasons(&nonzero)));
        }
    }
    out
}

/// A value to a precision a reader can take in: 4 significant digits, scientific beyond 1e6
/// or below 1e-3.
fn short(v: f64) -> String {
    if v != 0.0 && !(1e-3..1e6).contains(&v.abs()) {
        format!("{v:.3e}")
    } else {
        format!("{v:.1}")
    }
}

/// A labelled counter family: name (after `stu_hil_`), help text, label name, values by label.
type LabelledFamily<'a> = (&'a str, &'a str, &'a str, &'a [(&'a str, u64)]);

/// One metric: its `HELP` and `TYPE` lines and its value.
fn metric(s: &mut String, name: &str, help: &str, kind: &str, value: impl std::fmt::Display) {
    let _ = writeln!(
        s,
        "# HELP stu_hil_{name} {help}\n# TYPE stu_hil_{name} {kind}\nstu_hil_{name} {value}"
    );
}

/// Counters without labels: name (after `stu_hil_`), help text, value.
fn counters(s: &mut String, list: &[(&str, &str, u64)]) {
    for (name, help, value) in list {
        metric(s, name, help, "counter", value);
    }
}

/// Render in the Prometheus text exposition format.
pub fn render(m: &Metrics<'_>) -> String {
    let mut s = String::new();
    render_link(&mut s, m);
    for (name, help, kind, value) in &m.reference_metrics {
        metric(&mut s, name, help, kind, value);
    }
    render_relay(&mut s, &m.relay);
    if let Some(b) = m.replay_bytes {
        metric(
            &mut s,
            "replay_bytes_total",
            "bytes of the replayed file read",
            "counter",
            b,
        );
    }
    render_learning(&mut s, m);
    render_lattice(&mut s, m);
    render_by_reason(&mut s, m);
    s
}

/// The input link and the delivery of exposures to the outputs.
fn render_link(s: &mut String, m: &Metrics<'_>) {
    metric(
        s,
        "link_up",
        "1 while the input link is open",
        "gauge",
        u8::from(m.link_up),
    );
    counters(
        s,
        &[
            ("exposures_in_total", "exposures decoded", m.exposures_in),
            (
                "exposures_out_total",
                "exposures delivered to at least one output",
                m.exposures_out,
            ),
            (
                "encode_failures_total",
                "exposures whose CCSDS packets could not be encoded (sent nowhere over UDP)",
                m.encode_failures,
            ),
            (
                "udp_send_errors_total",
                "datagrams a UDP destination refused",
                m.udp_send_errors,
            ),
            (
                "inline_dropped_total",
                "exposures and messages the inline port could not take or lost",
                m.inline_dropped,
            ),
            (
                "garbage_bytes_total",
                "bytes in runs longer than any frame with no frame in them",
                m.garbage_bytes,
            ),
        ],
    );
}

/// The inline relay's counters (ICD-UART section 5).
fn render_relay(s: &mut String, r: &Relay) {
    counters(
        s,
        &[
            (
                "relay_tracker_messages_total",
                "non-exposure messages from the tracker",
                r.messages_in,
            ),
            (
                "relay_to_fc_total",
                "tracker messages written to the flight computer",
                r.to_fc_written,
            ),
            (
                "relay_tracker_messages_dropped_total",
                "tracker messages not relayed",
                r.messages_dropped,
            ),
            (
                "relay_fc_commands_total",
                "host commands read from the flight computer",
                r.commands_from_fc,
            ),
            (
                "relay_to_tracker_total",
                "host commands written to the tracker",
                r.commands_to_tracker,
            ),
            (
                "relay_fc_commands_dropped_total",
                "host commands not relayed",
                r.commands_dropped,
            ),
            (
                "relay_fc_rejected_total",
                "bad frames and exposures from the flight computer",
                r.from_fc_rejected,
            ),
            (
                "inline_adapter_errors_total",
                "error replies of an slcan inline adapter",
                r.adapter_errors,
            ),
        ],
    );
}

/// The model's learning state and the references it learns from.
fn render_learning(s: &mut String, m: &Metrics<'_>) {
    metric(
        s,
        "samples_learned",
        "samples learned by the model",
        "gauge",
        m.samples_learned,
    );
    metric(
        s,
        "learning_frozen",
        "1 while learning is frozen",
        "gauge",
        u8::from(m.frozen),
    );
    metric(
        s,
        "sigma_px",
        "kernel width of the current estimate, px",
        "gauge",
        m.sigma_px,
    );
    counters(
        s,
        &[
            (
                "references_total",
                "reference attitudes received",
                m.references,
            ),
            (
                "unmatched_exposures_total",
                "exposures whose reference never came",
                m.unmatched,
            ),
        ],
    );
}

/// The served lattice, the background jobs that refresh it, and the checkpoints.
fn render_lattice(s: &mut String, m: &Metrics<'_>) {
    counters(
        s,
        &[
            (
                "lattice_gp_failures_total",
                "lattice GP solves that failed or did not converge (the last good lattice kept serving)",
                m.gp_failures,
            ),
            (
                "lattice_installs_total",
                "lattices installed (refreshes on the event loop and background jobs)",
                m.lattice_installs,
            ),
        ],
    );
    if let Some(age) = m.lattice_age_s {
        metric(
            s,
            "lattice_age_seconds",
            "seconds since the served lattice was installed",
            "gauge",
            format!("{age:.3}"),
        );
    }
    counters(
        s,
        &[
            (
                "background_jobs_abandoned_total",
                "background jobs still running when shutdown stopped waiting for them",
                m.jobs_abandoned,
            ),
            (
                "refresh_jobs_total",
                "background lattice refresh jobs run",
                m.refresh_jobs,
            ),
        ],
    );
    metric(
        s,
        "refresh_busy_seconds_total",
        "time the background refresh jobs ran (its rate is their share of one core)",
        "counter",
        m.refresh_busy_s,
    );
    counters(
        s,
        &[
            (
                "refresh_throttled_total",
                "refresh jobs held back by the duty-cycle throttle",
                m.refresh_throttled,
            ),
            ("checkpoints_total", "checkpoints written", m.checkpoints),
            (
                "checkpoint_failures_total",
                "checkpoints that failed",
                m.checkpoint_failures,
            ),
        ],
    );
}

/// The labelled counter families (counts by reason, kind or outcome), then the estimator in
/// use.
fn render_by_reason(s: &mut String, m: &Metrics<'_>) {
    let families: [LabelledFamily<'_>; 8] = [
        (
            "background_jobs_cancelled_total",
            "background work stopped by its time budget or cancelled, by kind",
            "kind",
            &m.jobs_cancelled,
        ),
        (
            "bad_frames_total",
            "frames rejected by the decoder, by reason",
            "reason",
            &m.bad_frames,
        ),
        (
            "references_rejected_total",
            "reference datagrams not used, by reason",
            "reason",
            &m.references_rejected,
        ),
        (
            "samples_rejected_total",
            "samples not learned, by reason",
            "reason",
            &m.samples_rejected,
        ),
        (
            "attitudes_invalid_total",
            "attitudes sent with valid = 0, by reason",
            "reason",
            &m.attitudes_invalid,
        ),
        (
            "telecommands_total",
            "telecommands received, by outcome (accepted, a rejection reason, dropped_*)",
            "outcome",
            &m.telecommands,
        ),
        (
            "stars_dropped_total",
            "stars dropped from exposures, by reason",
            "reason",
            &m.stars_dropped,
        ),
        (
            "non_finite_estimates_total",
            "estimates not emitted because they were not finite, by kind",
            "kind",
            &m.non_finite_estimates,
        ),
    ];
    for (name, help, label, values) in families {
        let _ = writeln!(
            s,
            "# HELP stu_hil_{name} {help}\n# TYPE stu_hil_{name} counter"
        );
        for (key, n) in values {
            let _ = writeln!(s, "stu_hil_{name}{{{label}=\"{key}\"}} {n}");
        }
    }
    let _ = writeln!(
        s,
        "# HELP stu_hil_estimator the estimator the live correction comes from (1 for the one in use)\n# TYPE stu_hil_estimator gauge\nstu_hil_estimator{{estimator=\"{}\"}} 1",
        m.estimator
    );
}

/// Serve the snapshot over HTTP/1.0 on `addr` until the task is aborted.
pub async fn serve(listener: tokio::net::TcpListener, snapshot: Snapshot) {
    loop {
        let Ok((mut stream, _)) = listener.accept().await else {
            // Out of descriptors or similar: wait instead of spinning.
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        let body = snapshot.lock().map(|s| s.clone()).unwrap_or_default();
        tokio::spawn(async move {
            // Read (a bounded part of) the request, then answer whatever it was.
            let mut request = [0u8; 1024];
            let _ = tokio::time::timeout(Duration::from_secs(1), stream.read(&mut request)).await;
            let head = format!(
                "HTTP/1.0 200 OK\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                body.len()
            );
            let _ = tokio::time::timeout(Duration::from_secs(2), async {
                let _ = stream.write_all(head.as_bytes()).await;
                let _ = stream.write_all(body.as_bytes()).await;
                let _ = stream.shutdown().await;
            })
            .await;
        });
    }
}

/// Bind the endpoint.
pub async fn bind(addr: SocketAddr) -> std::io::Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_prometheus_text() {
        let text = render(&Metrics {
            link_up: true,
            exposures_in: 7,
            bad_frames: vec![("bad_crc", 2)],
            stars_dropped: vec![("unknown_id", 1)],
            sigma_px: 14.5,
            estimator: "local-linear",
            ..Metrics::default()
        });
        assert!(text
            .contains("# TYPE stu_hil_exposures_in_total counter\nstu_hil_exposures_in_total 7\n"));
        assert!(text.contains("stu_hil_bad_frames_total{reason=\"bad_crc\"} 2\n"));
        assert!(text.contains("stu_hil_link_up 1\n") && text.contains("stu_hil_sigma_px 14.5\n"));
        assert!(text.contains("stu_hil_estimator{estimator=\"local-linear\"} 1\n"));
        assert!(status_line(&Metrics {
            estimator: "grnn",
            ..Metrics::default()
        })
        .contains("| estimator grnn |"));
        let refresh = Metrics {
            refresh_jobs: 12,
            refresh_busy_s: 0.25,
            refresh_throttled: 5,
            ..Metrics::default()
        };
        let text = render(&refresh);
        assert!(text.contains("stu_hil_refresh_jobs_total 12\n"));
        assert!(text.contains("stu_hil_refresh_busy_seconds_total 0.25\n"));
        assert!(text.contains("stu_hil_refresh_throttled_total 5\n"));
        assert!(status_line(&refresh).contains("| refresh jobs 12 throttled 5 |"));
    }

    #[test]
    fn non_finite_estimates_are_in_the_status_line_and_the_metrics() {
        let m = Metrics {
            non_finite_estimates: vec![("corrections", 375), ("attitudes", 2)],
            ..Metrics::default()
        };
        let line = status_line(&m);
        assert!(
            line.contains("| faults: non-finite estimates [corrections 375, attitudes 2]"),
            "{line}"
        );
        let text = render(&m);
        assert!(text.contains("stu_hil_non_finite_estimates_total{kind=\"corrections\"} 375\n"));
        assert!(text.contains("stu_hil_non_finite_estimates_total{kind=\"attitudes\"} 2\n"));
    }

    #[test]
    fn the_status_line_shows_lattice_age_and_only_the_failures_that_happened() {
        let quiet = status_line(&Metrics {
            estimator: "grnn",
            sigma_px: 12.25,
            stars_dropped: vec![("unknown_id", 0), ("gated", 0)],
            ..Metrics::default()
        });
        assert!(!quiet.contains("faults"), "{quiet}");
        assert!(quiet.contains("| lattice installs 0 age - |"), "{quiet}");
        assert!(
            quiet.contains("residual RMS - (no valid attitude)"),
            "{quiet}"
        );
        assert!(quiet.contains("| sigma 12.2 px |") || quiet.contains("| sigma 12.3 px |"));
        let busy = Metrics {
            lattice_installs: 40,
            lattice_age_s: Some(0.75),
            residual_rms_arcsec: Some(5.5),
            udp_send_errors: 3,
            jobs_cancelled: vec![("refresh", 2), ("search", 0)],
            sigma_px: 1e308,
            ..Metrics::default()
        };
        let line = status_line(&busy);
        assert!(line.contains("| lattice installs 40 age 0.8 s |"), "{line}");
        assert!(line.contains("residual RMS 5.50\" (valid)"), "{line}");
        assert!(
            line.contains("| faults: udp send errors 3, background jobs cancelled [refresh 2]"),
            "{line}"
        );
        assert!(line.contains("| sigma 1.000e308 px |"), "{line}");
        let text = render(&busy);
        assert!(text.contains("stu_hil_lattice_installs_total 40\n"));
        assert!(text.contains("stu_hil_lattice_age_seconds 0.750\n"));
        assert!(text.contains("stu_hil_background_jobs_cancelled_total{kind=\"refresh\"} 2\n"));
        assert!(text.contains("stu_hil_background_jobs_cancelled_total{kind=\"search\"} 0\n"));
    }
}
