//! Helpers shared by the daemon's end-to-end tests: a `stu-hil run` child process, free
//! loopback ports, and collecting CCSDS attitude packets on a 127.0.0.1 listener.
#![allow(dead_code)]

use std::net::UdpSocket;
use std::path::Path;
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

impl Daemon {
    /// `stu-hil run ARGS`; its log goes to `log` (at info level) or to the test's stderr (warn).
    pub fn run(args: &[String], log: Option<&Path>) -> Daemon {
        let (stderr, level) = match log {
            Some(p) => (Stdio::from(std::fs::File::create(p).unwrap()), "info"),
            None => (Stdio::inherit(), "warn"),
        };
        let child = Command::new(env!("CARGO_BIN_EXE_stu-hil"))
            .arg("run")
            .args(args)
            .env("STU_HIL_LOG", level)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .unwrap();
        Daemon(child)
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

/// Collect CCSDS attitude packets on a listener until `done` says stop (bounded by `timeout`).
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
            if let Ok((Packet::Attitude(a), _)) = decode_packet(&buf[..n]) {
                packets.push(a);
            }
        }
    }
    packets
}
