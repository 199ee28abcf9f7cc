//! Helpers shared by the stu-sim integration tests: spawning the binary, waiting for its
//! machine-readable stdout lines, reading a pty slave as a daemon would, and the truth CSV.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError};
use std::thread;
use std::time::{Duration, Instant};

/// A running stu-sim with its stdout lines on a channel.
pub struct Sim {
    pub child: Child,
    pub lines: Receiver<String>,
}

impl Sim {
    pub fn spawn(args: &[&str]) -> Sim {
        let mut child = Command::new(env!("CARGO_BIN_EXE_stu-sim"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn stu-sim");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = channel();
        thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Sim { child, lines: rx }
    }

    /// The rest of the first stdout line starting with `prefix`.
    pub fn wait_line(&self, prefix: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    if let Some(rest) = l.strip_prefix(prefix) {
                        return rest.trim().to_string();
                    }
                }
                Err(RecvTimeoutError::Timeout) => panic!("no line {prefix:?} within {timeout:?}"),
                Err(RecvTimeoutError::Disconnected) => panic!("stu-sim exited before {prefix:?}"),
            }
        }
    }

    /// Wait for the process to end (bounded) and return its success.
    pub fn wait(mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                return status.success();
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!("stu-sim did not finish within {timeout:?}");
            }
            thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Open a pty slave (or its symlink) as a daemon would: read/write, no controlling tty.
pub fn open_tty(path: &Path) -> File {
    OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOCTTY)
        .open(path)
        .expect("open pty slave")
}

/// Read a file (pty slave) on a thread; chunks arrive on the channel until EOF or an error
/// (EIO when the emulator closes its master).
pub fn reader(mut f: File) -> Receiver<Vec<u8>> {
    let (tx, rx) = channel();
    thread::spawn(move || {
        let mut buf = [0u8; 4096];
        loop {
            match f.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if tx.send(buf[..n].to_vec()).is_err() {
                        break;
                    }
                }
            }
        }
    });
    rx
}

/// Everything from `rx` until it closes, bounded by `timeout`.
pub fn read_all(rx: &Receiver<Vec<u8>>, timeout: Duration) -> Vec<u8> {
    let deadline = Instant::now() + timeout;
    let mut all = Vec::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(chunk) => all.extend_from_slice(&chunk),
            Err(RecvTimeoutError::Disconnected) => return all,
            Err(RecvTimeoutError::Timeout) => panic!("reader did not finish within {timeout:?}"),
        }
    }
}

/// A fresh scratch directory under the system temp dir.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stu-sim-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

/// One truth CSV row by column name.
#[derive(Debug, Clone)]
pub struct Row(pub BTreeMap<String, String>);

impl Row {
    pub fn f(&self, c: &str) -> f64 {
        self.0[c].parse().unwrap_or_else(|_| panic!("column {c}"))
    }
    pub fn u(&self, c: &str) -> u64 {
        self.0[c].parse().unwrap_or_else(|_| panic!("column {c}"))
    }
    pub fn s(&self, c: &str) -> &str {
        &self.0[c]
    }
}

pub fn read_truth(path: &Path) -> (Vec<String>, Vec<Row>) {
    let text = std::fs::read_to_string(path).expect("truth csv");
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .expect("header")
        .split(',')
        .map(String::from)
        .collect();
    let rows = lines
        .filter(|l| !l.is_empty())
        .map(|l| {
            let fields: Vec<&str> = l.split(',').collect();
            assert_eq!(fields.len(), header.len(), "row {l}");
            Row(header
                .iter()
                .cloned()
                .zip(fields.iter().map(|s| s.to_string()))
                .collect())
        })
        .collect();
    (header, rows)
}

/// Truth rows grouped by exposure counter.
pub fn by_exposure(rows: &[Row]) -> BTreeMap<u64, Vec<Row>> {
    let mut m: BTreeMap<u64, Vec<Row>> = BTreeMap::new();
    for r in rows {
        m.entry(r.u("exposure")).or_default().push(r.clone());
    }
    m
}

/// Compare one decoded exposure with its truth rows (wire quantisation: 1/8192 px, 0.01 C).
pub fn assert_matches_truth(e: &stu_protocols::Exposure, rows: &[Row]) {
    assert_eq!(
        e.stars.len(),
        rows.len(),
        "exposure {} star count",
        e.counter
    );
    for (s, r) in e.stars.iter().zip(rows) {
        assert_eq!(
            u64::from(s.hip),
            r.u("hip_reported"),
            "exposure {}",
            e.counter
        );
        assert!(
            (s.x_px - r.f("x_meas_px")).abs() <= 0.5 / 8192.0 + 2e-6,
            "x {s:?}"
        );
        assert!(
            (s.y_px - r.f("y_meas_px")).abs() <= 0.5 / 8192.0 + 2e-6,
            "y {s:?}"
        );
        assert!((s.mag - r.f("mag_reported")).abs() <= 0.0011);
    }
    let r = &rows[0];
    assert_eq!(e.time_us, r.u("time_us"));
    assert!((e.ccd_temp_c - r.f("ccd_temp_c")).abs() <= 0.0051);
    assert!((e.optics_temp_c - r.f("optics_temp_c")).abs() <= 0.0051);
}

/// Angle between the reported attitude and the truth quaternion, arcsec.
pub fn attitude_error_arcsec(q: [f64; 4], r: &Row) -> f64 {
    let t = [
        r.f("q_stu_icrs_w"),
        r.f("q_stu_icrs_x"),
        r.f("q_stu_icrs_y"),
        r.f("q_stu_icrs_z"),
    ];
    // Chord form, stable for tiny angles: angle = 4 asin(|q - t| / 2) for the nearer sign.
    let dot: f64 = q.iter().zip(t.iter()).map(|(a, b)| a * b).sum();
    let sign = if dot < 0.0 { -1.0 } else { 1.0 };
    let chord = q
        .iter()
        .zip(t.iter())
        .map(|(a, b)| (a - sign * b).powi(2))
        .sum::<f64>()
        .sqrt();
    4.0 * (chord / 2.0).min(1.0).asin().to_degrees() * 3600.0
}
