//! Helpers shared by the daemon's end-to-end tests: a `stu-hil run` child process (and a
//! builder for one), an emulator on a UART pty with its reference feed, a recording, free
//! loopback ports, and collecting CCSDS attitude packets on a 127.0.0.1 listener.
#![allow(dead_code)]

pub mod score;

use crate::sim_support::Sim;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use stu_protocols::ccsds::{decode_packet, AttitudePacket, Packet};

/// A free UDP port on 127.0.0.1 (bound and released).
pub fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A running `stu-hil run`; killed when dropped.
pub struct Daemon(pub Child);

/// `s("--flag")`: an argument as the daemon's argument lists take it.
pub fn s(v: &str) -> String {
    v.to_string()
}

/// A path as an argument.
pub fn path(p: &Path) -> String {
    p.display().to_string()
}

/// A `stu-hil run` to start: its arguments, its log (a file at a level, else the test's stderr
/// at `warn`) and its working directory.
#[derive(Default)]
pub struct DaemonBuilder {
    args: Vec<String>,
    log: Option<(PathBuf, String)>,
    cwd: Option<PathBuf>,
}

impl DaemonBuilder {
    /// Append arguments.
    pub fn args<S: AsRef<str>>(mut self, args: &[S]) -> Self {
        self.args
            .extend(args.iter().map(|a| a.as_ref().to_string()));
        self
    }

    /// Append `flag PATH`.
    pub fn path_arg(mut self, flag: &str, p: &Path) -> Self {
        self.args.extend([s(flag), path(p)]);
        self
    }

    /// The log to `file` at `level`.
    pub fn log(mut self, file: &Path, level: &str) -> Self {
        self.log = Some((file.to_path_buf(), level.to_string()));
        self
    }

    /// Run in `dir`.
    pub fn cwd(mut self, dir: &Path) -> Self {
        self.cwd = Some(dir.to_path_buf());
        self
    }

    /// The command, for a caller that sets more on it before spawning (the log file is
    /// created now).
    pub fn command(&self) -> Command {
        let (stderr, level) = match &self.log {
            Some((p, level)) => (
                Stdio::from(std::fs::File::create(p).unwrap()),
                level.as_str(),
            ),
            None => (Stdio::inherit(), "warn"),
        };
        let mut command = Command::new(env!("CARGO_BIN_EXE_stu-hil"));
        command.arg("run").args(&self.args);
        if let Some(dir) = &self.cwd {
            command.current_dir(dir);
        }
        command
            .env("STU_HIL_LOG", level)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr);
        command
    }

    /// Start it.
    pub fn spawn(&self) -> Daemon {
        Daemon(self.command().spawn().unwrap())
    }
}

impl Daemon {
    /// `stu-hil run ARGS`; its log goes to `log` (at info level) or to the test's stderr (warn).
    pub fn run(args: &[String], log: Option<&Path>) -> Daemon {
        let builder = DaemonBuilder::default().args(args);
        match log {
            Some(p) => builder.log(p, "info"),
            None => builder,
        }
        .spawn()
    }

    /// Send a signal.
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.0.id() as i32, sig);
        }
    }

    /// Wait (bounded) for the process to end; whether it exited successfully in time.
    pub fn wait(&mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.0.try_wait() {
                return status.success();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// An emulator on a UART pty (`DIR/stu0`) feeding reference attitudes to a free loopback port,
/// and a ground listener on 127.0.0.1 for a daemon's attitude packets.
pub struct UartRig {
    pub sim: Sim,
    pub link: PathBuf,
    pub ref_port: String,
    pub ground: UdpSocket,
}

impl UartRig {
    /// `stu-sim --uart pty --link DIR/stu0 --ref-udp PORT --truth TRUTH ARGS`, once its link is
    /// up (bounded wait).
    pub fn start(dir: &Path, truth: &Path, args: &[&str]) -> UartRig {
        let link = dir.join("stu0");
        let ref_port = free_port().to_string();
        let mut all = vec![
            "--uart",
            "pty",
            "--link",
            link.to_str().unwrap(),
            "--ref-udp",
            &ref_port,
            "--truth",
            truth.to_str().unwrap(),
        ];
        all.extend(args);
        let sim = Sim::spawn(&all);
        sim.wait_line("stu-sim: link", Duration::from_secs(20));
        let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
        UartRig {
            sim,
            link,
            ref_port,
            ground,
        }
    }

    /// A daemon on this link: `--device LINK --reference-listen 127.0.0.1:PORT --udp GROUND`.
    pub fn daemon(&self) -> DaemonBuilder {
        DaemonBuilder::default().args(&[
            s("--device"),
            path(&self.link),
            s("--reference-listen"),
            format!("127.0.0.1:{}", self.ref_port),
            s("--udp"),
            self.ground.local_addr().unwrap().to_string(),
        ])
    }
}

/// Record an emulator run to `file` (`stu-sim --out-file FILE --rate 0 ARGS`), waiting (bounded)
/// for it to finish.
pub fn record(file: &Path, args: &[&str]) {
    let mut all = vec!["--out-file", file.to_str().unwrap(), "--rate", "0"];
    all.extend(args);
    assert!(Sim::spawn(&all).wait(Duration::from_secs(60)));
}

/// Collect CCSDS attitude packets on a listener until `done` says stop (bounded by `timeout`).
/// Version-2 packets (APID 0x102, the default) are read as their version-1 part, which they
/// carry unchanged (ICD-OUT section 3.4).
pub fn collect_attitude(
    socket: &UdpSocket,
    timeout: Duration,
    mut done: impl FnMut(&[AttitudePacket]) -> bool,
) -> Vec<AttitudePacket> {
    socket
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let deadline = Instant::now() + timeout;
    let mut packets = Vec::new();
    let mut buf = [0u8; 4096];
    while Instant::now() < deadline && !done(&packets) {
        if let Ok(n) = socket.recv(&mut buf) {
            match decode_packet(&buf[..n]) {
                Ok((Packet::Attitude(a), _)) => packets.push(a),
                Ok((Packet::AttitudeV2(a), _)) => packets.push(a.v1()),
                _ => {}
            }
        }
    }
    packets
}

/// One star of the daemon's corrected log joined to its truth row: the distortion `d` (distorted
/// before noise minus true) and the residual distortion `r = corrected - measured + d`.
pub struct StarResidual {
    pub exposure: u64,
    pub hip: u32,
    pub x_meas_px: f64,
    pub y_meas_px: f64,
    pub d: [f64; 2],
    pub r: [f64; 2],
}

/// Every correctly identified star of `corrected` (a `corrected.csv`) in an exposure `keep`
/// accepts, joined to the emulator's truth rows by exposure and reported HIP id.
pub fn star_residuals(
    truth: &[crate::sim_support::Row],
    corrected: &Path,
    keep: impl Fn(u64) -> bool,
) -> Vec<StarResidual> {
    let by_key: std::collections::HashMap<(u64, u64), &crate::sim_support::Row> = truth
        .iter()
        .map(|r| ((r.u("exposure"), r.u("hip_reported")), r))
        .collect();
    let (_, corr) = crate::sim_support::read_truth(corrected);
    corr.iter()
        .filter(|c| keep(c.u("exposure")))
        .filter_map(|c| {
            let t = by_key.get(&(c.u("exposure"), c.u("hip")))?;
            if t.u("hip") != t.u("hip_reported") {
                return None; // a misidentified star has no distortion to score
            }
            let d = [
                t.f("x_dist_px") - t.f("x_true_px"),
                t.f("y_dist_px") - t.f("y_true_px"),
            ];
            Some(StarResidual {
                exposure: c.u("exposure"),
                hip: c.u("hip") as u32,
                x_meas_px: c.f("x_meas_px"),
                y_meas_px: c.f("y_meas_px"),
                d,
                r: [
                    c.f("x_corr_px") - c.f("x_meas_px") + d[0],
                    c.f("y_corr_px") - c.f("y_meas_px") + d[1],
                ],
            })
        })
        .collect()
}

/// Per-star RMS of 2-vectors (over stars, both axes summed).
pub fn rms(values: impl Iterator<Item = [f64; 2]>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| {
        (s + v[0] * v[0] + v[1] * v[1], n + 1)
    });
    (sum / n.max(1) as f64).sqrt()
}
