//! A Prometheus text-format status endpoint (`status.metrics_listen`, loopback by default
//! nowhere: off unless configured). The event loop renders a snapshot every tick; this task
//! only serves it, so a slow or broken scraper never touches the pipeline.

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// The latest rendered metrics, shared with the server task.
pub type Snapshot = Arc<Mutex<String>>;

/// Counters to render.
#[derive(Debug, Clone, Default)]
pub struct Metrics<'a> {
    pub link_up: bool,
    pub exposures_in: u64,
    pub exposures_out: u64,
    pub bad_frames: Vec<(&'a str, u64)>,
    pub stars_dropped: Vec<(&'static str, u64)>,
    pub samples_learned: u64,
    pub frozen: bool,
    pub sigma_px: f64,
    pub references: u64,
    pub unmatched: u64,
    pub checkpoints: u64,
    pub checkpoint_failures: u64,
    /// Telecommands by outcome: `accepted`, a rejection reason, or a `dropped_*` case.
    pub telecommands: Vec<(&'a str, u64)>,
}

/// Render in the Prometheus text exposition format.
pub fn render(m: &Metrics<'_>) -> String {
    let mut s = String::new();
    let mut gauge = |name: &str, help: &str, kind: &str, value: String| {
        let _ = writeln!(
            s,
            "# HELP stu_hil_{name} {help}\n# TYPE stu_hil_{name} {kind}\nstu_hil_{name} {value}"
        );
    };
    gauge(
        "link_up",
        "1 while the input link is open",
        "gauge",
        u8::from(m.link_up).to_string(),
    );
    gauge(
        "exposures_in_total",
        "exposures decoded",
        "counter",
        m.exposures_in.to_string(),
    );
    gauge(
        "exposures_out_total",
        "exposures corrected and forwarded",
        "counter",
        m.exposures_out.to_string(),
    );
    gauge(
        "samples_learned",
        "samples learned by the model",
        "gauge",
        m.samples_learned.to_string(),
    );
    gauge(
        "learning_frozen",
        "1 while learning is frozen",
        "gauge",
        u8::from(m.frozen).to_string(),
    );
    gauge(
        "sigma_px",
        "kernel width of the current estimate, px",
        "gauge",
        format!("{}", m.sigma_px),
    );
    gauge(
        "references_total",
        "reference attitudes received",
        "counter",
        m.references.to_string(),
    );
    gauge(
        "unmatched_exposures_total",
        "exposures whose reference never came",
        "counter",
        m.unmatched.to_string(),
    );
    gauge(
        "checkpoints_total",
        "checkpoints written",
        "counter",
        m.checkpoints.to_string(),
    );
    gauge(
        "checkpoint_failures_total",
        "checkpoints that failed",
        "counter",
        m.checkpoint_failures.to_string(),
    );
    let _ = writeln!(s, "# HELP stu_hil_bad_frames_total frames rejected by the decoder, by reason\n# TYPE stu_hil_bad_frames_total counter");
    for (reason, n) in &m.bad_frames {
        let _ = writeln!(s, "stu_hil_bad_frames_total{{reason=\"{reason}\"}} {n}");
    }
    let _ = writeln!(s, "# HELP stu_hil_telecommands_total telecommands received, by outcome (accepted, a rejection reason, dropped_*)\n# TYPE stu_hil_telecommands_total counter");
    for (outcome, n) in &m.telecommands {
        let _ = writeln!(s, "stu_hil_telecommands_total{{outcome=\"{outcome}\"}} {n}");
    }
    let _ = writeln!(s, "# HELP stu_hil_stars_dropped_total stars dropped from exposures, by reason\n# TYPE stu_hil_stars_dropped_total counter");
    for (reason, n) in &m.stars_dropped {
        let _ = writeln!(s, "stu_hil_stars_dropped_total{{reason=\"{reason}\"}} {n}");
    }
    s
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
            ..Metrics::default()
        });
        assert!(text
            .contains("# TYPE stu_hil_exposures_in_total counter\nstu_hil_exposures_in_total 7\n"));
        assert!(text.contains("stu_hil_bad_frames_total{reason=\"bad_crc\"} 2\n"));
        assert!(text.contains("stu_hil_link_up 1\n") && text.contains("stu_hil_sigma_px 14.5\n"));
    }
}
