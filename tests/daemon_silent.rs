//! Failures that must not be silent, and documentation that must agree with behaviour: each
//! test here fails on code that hides the failure or contradicts the docs. UDP destinations
//! checked at start, CCSDS encode failures not counted as sent, replay of missing, endless and
//! time-jumping streams, references rejected by reason, the inline relay in both directions
//! over ptys, calibrate refusing to overwrite its input, log colour, the demo passing stu-sim's
//! error through, and the defaults the docs, `--help` and the code state.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::{free_port, path, s, Daemon, UartRig};
use sim_support::scratch;
use std::fs::File;
use std::io::{Read, Write};
use std::net::UdpSocket;
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::time::{Duration, Instant};
use stu_protocols::ccsds::{decode_packet, CcsdsEncoder, Packet, ReferenceAttitudePacket};
use stu_protocols::Exposure;

/// `stu-hil ARGS` to completion (bounded by the commands themselves: each fails at start or
/// replays a short file).
fn stu_hil(args: &[String]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stu-hil"))
        .args(args)
        .env("STU_HIL_LOG", "info")
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// An exposure with no stars (enough for the daemon to forward an invalid attitude).
fn exposure(counter: u32, time_us: u64) -> Exposure {
    Exposure {
        counter,
        time_us,
        ccd_temp_c: 20.0,
        optics_temp_c: 20.0,
        attitude: None,
        stars: Vec::new(),
    }
}

/// A recorded UART stream of these exposures (ICD-UART frames).
fn write_replay(file: &Path, exposures: &[Exposure]) {
    let mut bytes = Vec::new();
    for e in exposures {
        stu_protocols::uart::encode_exposure(e, &mut bytes).unwrap();
    }
    std::fs::write(file, bytes).unwrap();
}

/// Every attitude packet that arrives until the socket has been quiet for `quiet`.
fn drain_attitude(socket: &UdpSocket, quiet: Duration) -> Vec<u32> {
    socket.set_read_timeout(Some(quiet)).unwrap();
    let mut counters = Vec::new();
    let mut buf = [0u8; 4096];
    while let Ok(n) = socket.recv(&mut buf) {
        match decode_packet(&buf[..n]) {
            Ok((Packet::Attitude(a), _)) => counters.push(a.counter),
            Ok((Packet::AttitudeV2(a), _)) => counters.push(a.counter),
            _ => {}
        }
    }
    counters
}

/// The replay arguments common to the short runs here.
fn replay_args(file: &Path, udp: &str) -> Vec<String> {
    vec![
        s("run"),
        s("--input"),
        s("replay"),
        s("--replay"),
        path(file),
        s("--learning"),
        s("off"),
        s("--no-checkpoint"),
        s("--status-every"),
        s("0"),
        s("--udp"),
        s(udp),
    ]
}

#[test]
fn udp_destinations_are_checked_at_start() {
    let dir = scratch("silent-udp");
    let file = dir.join("r.bin");
    let exposures: Vec<Exposure> = (0..12)
        .map(|k| exposure(k, 1_000 + 100_000 * k as u64))
        .collect();
    write_replay(&file, &exposures);
    // Broadcast needs its key; port 0 and the unspecified address are no destinations.
    for (dest, expect) in [
        ("255.255.255.255:9", "output.udp_broadcast = true"),
        ("127.0.0.1:0", "port 0"),
        ("0.0.0.0:4000", "unspecified address"),
    ] {
        let out = stu_hil(&replay_args(&file, dest));
        let err = stderr(&out);
        assert!(!out.status.success(), "{dest} accepted: {err}");
        assert!(
            err.contains(&format!("output.udp {dest}")) && err.contains(expect),
            "{dest}: {err}"
        );
    }
    // An IPv6 destination is sent to from an IPv6 socket; a host without IPv6 refuses it at
    // start instead of dropping every packet.
    match UdpSocket::bind("[::1]:0") {
        Ok(ground) => {
            let dest = ground.local_addr().unwrap().to_string();
            let out = stu_hil(&replay_args(&file, &dest));
            assert!(out.status.success(), "{}", stderr(&out));
            let got = drain_attitude(&ground, Duration::from_millis(500));
            assert_eq!(got, (0..12).collect::<Vec<u32>>(), "{}", stderr(&out));
            assert!(
                stderr(&out).contains("0 UDP send errors"),
                "{}",
                stderr(&out)
            );
        }
        Err(e) => {
            eprintln!("no IPv6 loopback here ({e}): checking that [::1] is refused at start");
            let out = stu_hil(&replay_args(&file, "[::1]:10015"));
            assert!(!out.status.success());
            assert!(
                stderr(&out).contains("output.udp [::1]:10015"),
                "{}",
                stderr(&out)
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_exposure_whose_time_tag_cannot_be_ccsds_encoded_is_not_counted_out() {
    let dir = scratch("silent-encode");
    let file = dir.join("r.bin");
    // CUC coarse time is a u32 of seconds (ICD-OUT section 2.2): 2^32 s and later cannot be
    // encoded, though the tracker's u56 time tag carries them.
    let beyond = (1u64 << 32) * 1_000_000;
    let mut exposures: Vec<Exposure> = (0..10).map(|k| exposure(k, 50_000 * k as u64)).collect();
    exposures.extend((10..15).map(|k| exposure(k, beyond + 50_000 * k as u64)));
    write_replay(&file, &exposures);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let out = stu_hil(&replay_args(
        &file,
        &ground.local_addr().unwrap().to_string(),
    ));
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert_eq!(
        drain_attitude(&ground, Duration::from_millis(500)),
        (0..10).collect::<Vec<u32>>()
    );
    assert!(
        err.contains("15 exposures in, 10 out (5 not CCSDS-encodable, 0 UDP send errors"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_of_a_missing_file_or_a_directory_fails_the_start() {
    let dir = scratch("silent-missing");
    for (file, why) in [
        (dir.join("absent.bin"), "No such file"),
        (dir.clone(), "is a directory"),
    ] {
        let out = stu_hil(&replay_args(&file, "127.0.0.1:10015"));
        let err = stderr(&out);
        assert!(!out.status.success(), "{}: {err}", file.display());
        assert!(
            err.contains(&format!("input.file {}", file.display())) && err.contains(why),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `VmRSS` and `VmHWM` of a process, bytes.
fn memory_of(pid: u32) -> (u64, u64) {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        text.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
            .map_or(0, |kb| kb * 1024)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// The last status line in a log file.
fn last_status(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    text.lines()
        .rev()
        .find(|l| l.contains("status:"))
        .unwrap_or_default()
        .to_string()
}

/// The MiB of replay read that a status line reports.
fn replay_mib(status: &str) -> f64 {
    status
        .split("replay ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0)
}

#[test]
fn replay_of_an_endless_stream_runs_in_bounded_memory_and_counts_the_garbage() {
    let dir = scratch("silent-zero");
    let log = dir.join("daemon.log");
    let mut args = replay_args(Path::new("/dev/zero"), "127.0.0.1:10015");
    args.remove(0);
    let status_at = args.iter().position(|a| a == "--status-every").unwrap();
    args[status_at + 1] = s("0.2");
    let mut daemon = Daemon::run(&args, Some(&log));
    let pid = daemon.0.id();
    // A bounded read of an endless stream: watch it pass 32 MiB, then 256 MiB, and stop it.
    // (Reading the whole file first, as before, would never get there: guard the machine.)
    let deadline = Instant::now() + Duration::from_secs(90);
    let mut rss_at_32 = None;
    let mut mib = 0.0;
    while Instant::now() < deadline && mib < 256.0 {
        std::thread::sleep(Duration::from_millis(100));
        let (rss, _) = memory_of(pid);
        assert!(
            rss < 1 << 30,
            "daemon RSS {rss} bytes: the stream is being held in memory"
        );
        mib = replay_mib(&last_status(&log));
        if mib >= 32.0 && rss_at_32.is_none() {
            rss_at_32 = Some(rss);
        }
    }
    assert!(mib >= 256.0, "only {mib} MiB read: {}", last_status(&log));
    let (rss, hwm) = memory_of(pid);
    let rss_at_32 = rss_at_32.unwrap();
    daemon.signal(libc::SIGTERM);
    assert!(
        daemon.wait(Duration::from_secs(10)),
        "daemon did not stop on SIGTERM"
    );
    // Bounded: no growth between 32 and 256+ MiB read, and peak far below what was read.
    assert!(
        rss < rss_at_32 + (8 << 20),
        "RSS grew from {rss_at_32} to {rss} bytes"
    );
    assert!(hwm < 128 << 20, "peak RSS {hwm} bytes");
    // The garbage was counted and rejected, nothing came out of it.
    let status = last_status(&log);
    let garbage: u64 = status
        .split("garbage bytes ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    assert!(garbage >= 255 << 20, "{status}");
    assert!(status.contains("exposures in 0 out 0"), "{status}");
    eprintln!(
        "/dev/zero replay: {mib:.0} MiB read, RSS {} MiB at 32 MiB read and {} MiB at the end, peak {} MiB",
        rss_at_32 >> 20,
        rss >> 20,
        hwm >> 20
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_time_tag_jump_reanchors_the_recorded_pace_and_the_exposure_is_delivered() {
    let dir = scratch("silent-jump");
    let (file, log) = (dir.join("r.bin"), dir.join("daemon.log"));
    // 10 exposures 50 ms apart, then a jump of 10^12 us (11.6 days), then 10 more.
    let mut exposures: Vec<Exposure> = (0..10)
        .map(|k| exposure(k, 1_000 + 50_000 * k as u64))
        .collect();
    let jumped = 1_000 + 9 * 50_000 + 1_000_000_000_000;
    exposures.extend((10..20).map(|k| exposure(k, jumped + 50_000 * (k as u64 - 10))));
    write_replay(&file, &exposures);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut args = replay_args(&file, &ground.local_addr().unwrap().to_string());
    args.remove(0);
    args.extend([s("--replay-pace"), s("recorded")]);
    let mut daemon = Daemon::run(&args, Some(&log));
    // The replay ends by itself (1 s of recorded time); before, it slept for 11.6 days.
    assert!(
        daemon.wait(Duration::from_secs(60)),
        "the replay did not end: {}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    assert_eq!(
        drain_attitude(&ground, Duration::from_millis(500)),
        (0..20).collect::<Vec<u32>>()
    );
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(
        text.contains(&format!(
            "time tag jumped from 451000 us to {jumped} us (exposure 10); recorded pace re-anchored"
        )),
        "{text}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// GET /metrics from the daemon's endpoint.
fn scrape(port: u16) -> String {
    let Ok(mut stream) = std::net::TcpStream::connect(("127.0.0.1", port)) else {
        return String::new();
    };
    let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
    let _ = stream.write_all(b"GET /metrics HTTP/1.0\r\n\r\n");
    let mut text = String::new();
    let _ = stream.read_to_string(&mut text);
    text
}

#[test]
fn references_are_counted_by_why_they_were_rejected() {
    let dir = scratch("silent-refs");
    let log = dir.join("daemon.log");
    let (ref_port, metrics_port) = (free_port(), free_port());
    // No tracker (the device does not exist): the references alone are under test.
    let mut daemon = Daemon::run(
        &[
            s("--device"),
            path(&dir.join("no-such-tty")),
            s("--reference-listen"),
            format!("127.0.0.1:{ref_port}"),
            s("--no-checkpoint"),
            s("--status-every"),
            s("0.2"),
            s("--set"),
            format!("status.metrics_listen=\"127.0.0.1:{metrics_port}\""),
        ],
        Some(&log),
    );
    let sender = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut encoder = CcsdsEncoder::new();
    let mut send = |packet: Packet| {
        let mut bytes = Vec::new();
        encoder.encode(&packet, &mut bytes).unwrap();
        sender.send_to(&bytes, ("127.0.0.1", ref_port)).unwrap();
    };
    let reference = |counter: u32, valid: bool, q: [f64; 4]| {
        Packet::Reference(ReferenceAttitudePacket {
            counter,
            time_us: 1_000 * counter as u64,
            valid,
            q_stu_icrs: q,
        })
    };
    // Wait until the daemon listens (its metrics endpoint answers once it is running).
    let deadline = Instant::now() + Duration::from_secs(20);
    while scrape(metrics_port).is_empty() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    for k in 0..20 {
        send(reference(k, true, [0.0; 4])); // a zero quaternion
    }
    for k in 20..25 {
        send(reference(k, false, [1.0, 0.0, 0.0, 0.0])); // flagged invalid
    }
    for k in 25..28 {
        send(reference(k, true, [2.0, 0.0, 0.0, 0.0])); // not a unit quaternion
    }
    for k in 28..30 {
        send(Packet::Attitude(stu_protocols::ccsds::AttitudePacket {
            counter: k,
            time_us: 0,
            valid: true,
            stars_used: 3,
            q_stu_icrs: [1.0, 0.0, 0.0, 0.0],
            q_body_icrs: [1.0, 0.0, 0.0, 0.0],
            residual_rms_arcsec: 1.0,
            samples_learned: 0,
            frozen: false,
            mode: stu_protocols::ccsds::LearningMode::Off,
        }));
    }
    for _ in 0..3 {
        sender
            .send_to(b"not a packet", ("127.0.0.1", ref_port))
            .unwrap();
    }
    let expected = [
        ("bad_quaternion", 23),
        ("flagged_invalid", 5),
        ("not_reference", 2),
        ("undecodable", 3),
    ];
    let wanted = |text: &str| {
        expected.iter().all(|(reason, n)| {
            text.contains(&format!(
                "stu_hil_references_rejected_total{{reason=\"{reason}\"}} {n}\n"
            ))
        })
    };
    let mut metrics = String::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    while !wanted(&metrics) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
        metrics = scrape(metrics_port);
    }
    assert!(wanted(&metrics), "{metrics}");
    // None of them was taken as a reference, so none can be "matched".
    assert!(
        metrics.contains("stu_hil_references_total 0\n"),
        "{metrics}"
    );
    std::thread::sleep(Duration::from_millis(400));
    daemon.signal(libc::SIGTERM);
    assert!(daemon.wait(Duration::from_secs(10)));
    let status = last_status(&log);
    assert!(
        status.contains(
            "refs 0 rejected [bad_quaternion 23, flagged_invalid 5, not_reference 2, undecodable 3]"
        ) && status.contains("samples rejected [learning_gate 0, frozen 0]")
            // Failure counters appear only when not zero.
            && !status.contains("udp send errors")
            && !status.contains("inline dropped"),
        "{status}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A pseudo-terminal: the master kept by the test, the slave's path for the daemon, and a
/// slave descriptor held open so the master never sees a hang-up between openers.
struct Pty {
    master: File,
    slave_path: PathBuf,
    _slave: File,
}

fn pty() -> Pty {
    use nix::fcntl::OFlag;
    use nix::pty::{grantpt, posix_openpt, ptsname_r, unlockpt};
    use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};
    let master = posix_openpt(OFlag::O_RDWR | OFlag::O_NOCTTY).unwrap();
    grantpt(&master).unwrap();
    unlockpt(&master).unwrap();
    let slave_path = PathBuf::from(ptsname_r(&master).unwrap());
    let slave = sim_support::open_tty(&slave_path);
    let mut t = tcgetattr(&slave).unwrap();
    cfmakeraw(&mut t);
    tcsetattr(&slave, SetArg::TCSANOW, &t).unwrap();
    let master = File::from(master.as_fd().try_clone_to_owned().unwrap());
    Pty {
        master,
        slave_path,
        _slave: slave,
    }
}

/// An ICD-UART frame built here from the ICD's rules (CRC-32C over the body, most significant
/// byte first, then FEND/FESC stuffing), independently of the codec under test.
fn uart_frame(body: &[u8]) -> Vec<u8> {
    let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI).checksum(body);
    let mut out = vec![0xC0];
    for &b in body.iter().chain(crc.to_be_bytes().iter()) {
        match b {
            0xC0 => out.extend([0xDB, 0xDC]),
            0xDB => out.extend([0xDB, 0xDD]),
            b => out.push(b),
        }
    }
    out.push(0xC0);
    out
}

/// Bytes arriving from the daemon on one pty, kept so frames of several kinds can be looked at.
struct Seen {
    rx: Receiver<Vec<u8>>,
    bytes: Vec<u8>,
}

impl Seen {
    /// The complete frames so far (stuffed contents between FENDs) whose first body byte is
    /// `msg_id`, waiting (bounded by `timeout`) until there are `count`.
    fn frames(&mut self, msg_id: u8, count: usize, timeout: Duration) -> Vec<Vec<u8>> {
        let deadline = Instant::now() + timeout;
        loop {
            // Only frames closed by a FEND are complete.
            let end = self.bytes.iter().rposition(|&b| b == 0xC0).unwrap_or(0);
            let frames: Vec<Vec<u8>> = self.bytes[..end]
                .split(|&b| b == 0xC0)
                .filter(|f| f.first() == Some(&msg_id))
                .map(|f| f.to_vec())
                .collect();
            if frames.len() >= count || Instant::now() >= deadline {
                return frames;
            }
            if let Ok(chunk) = self.rx.recv_timeout(Duration::from_millis(100)) {
                self.bytes.extend(chunk);
            }
        }
    }
}

#[test]
fn inline_mode_relays_non_exposure_messages_in_both_directions_over_ptys() {
    let dir = scratch("silent-relay");
    let log = dir.join("daemon.log");
    let (tracker, fc) = (pty(), pty());
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut daemon = Daemon::run(
        &[
            s("--device"),
            path(&tracker.slave_path),
            s("--inline-kind"),
            s("uart"),
            s("--inline-device"),
            path(&fc.slave_path),
            s("--learning"),
            s("off"),
            s("--no-checkpoint"),
            s("--status-every"),
            s("0.2"),
            s("--udp"),
            ground.local_addr().unwrap().to_string(),
        ],
        Some(&log),
    );
    let deadline = Instant::now() + Duration::from_secs(20);
    let ready =
        |t: &str| t.contains("link up") && t.contains("inline output") && t.contains(" open\n");
    while !ready(&std::fs::read_to_string(&log).unwrap_or_default()) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(ready(&std::fs::read_to_string(&log).unwrap_or_default()));
    let from_daemon = |master: &File| {
        let (tx, rx) = channel::<Vec<u8>>();
        let mut reader = master.try_clone().unwrap();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = reader.read(&mut buf) {
                if n == 0 || tx.send(buf[..n].to_vec()).is_err() {
                    break;
                }
            }
        });
        Seen {
            rx,
            bytes: Vec::new(),
        }
    };
    let (mut at_fc, mut at_tracker) = (from_daemon(&fc.master), from_daemon(&tracker.master));
    // Tracker -> flight computer: 20 tracker messages (msg_id 0x02), with exposures between
    // them; the bodies hold FEND and FESC bytes so stuffing is exercised.
    let mut tracker_side = tracker.master.try_clone().unwrap();
    let mut sent_to_fc = Vec::new();
    for k in 0..20u8 {
        let frame = uart_frame(&[0x02, 0x01, k, 0xC0, 0xDB, 0x55, k ^ 0xFF]);
        tracker_side.write_all(&frame).unwrap();
        sent_to_fc.push(frame[1..frame.len() - 1].to_vec());
        if k % 5 == 0 {
            let mut e = Vec::new();
            stu_protocols::uart::encode_exposure(&exposure(k as u32, 1_000 * k as u64), &mut e)
                .unwrap();
            tracker_side.write_all(&e).unwrap();
        }
    }
    let relayed_to_fc = at_fc.frames(0x02, 20, Duration::from_secs(20));
    assert_eq!(
        relayed_to_fc, sent_to_fc,
        "tracker messages not relayed unchanged"
    );
    // The exposures still went through, corrected, as exposures (msg_id 0x01).
    assert_eq!(at_fc.frames(0x01, 4, Duration::from_secs(10)).len(), 4);
    // Flight computer -> tracker: 20 host commands (msg_id 0x80).
    let mut fc_side = fc.master.try_clone().unwrap();
    let mut sent_to_tracker = Vec::new();
    for k in 0..20u8 {
        let frame = uart_frame(&[0x80, 0x01, k, 0xDB, 0xC0, 0x00]);
        fc_side.write_all(&frame).unwrap();
        sent_to_tracker.push(frame[1..frame.len() - 1].to_vec());
    }
    let relayed_to_tracker = at_tracker.frames(0x80, 20, Duration::from_secs(20));
    assert_eq!(
        relayed_to_tracker, sent_to_tracker,
        "host commands not relayed unchanged"
    );
    // And the status line counts both directions.
    let want = "relay: tracker messages 20 to fc 20 dropped 0, fc commands 20 to tracker 20 dropped 0, fc frames rejected 0";
    let deadline = Instant::now() + Duration::from_secs(10);
    while !last_status(&log).contains(want) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(last_status(&log).contains(want), "{}", last_status(&log));
    daemon.signal(libc::SIGTERM);
    assert!(daemon.wait(Duration::from_secs(10)));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn calibrate_refuses_to_overwrite_its_input_and_checks_the_query_before_the_fit() {
    let dir = scratch("silent-calibrate");
    let samples = dir.join("samples.csv");
    let original =
        "x_meas_px,y_meas_px,x_ref_px,y_ref_px\n1.0,2.0,0.99,2.01\n-30.0,40.0,-30.02,40.01\n";
    std::fs::write(&samples, original).unwrap();
    // The same file under another spelling.
    let other_spelling = dir.join(".").join("samples.csv");
    for flags in [
        vec![s("--export-grid"), path(&other_spelling)],
        vec![
            s("--query"),
            path(&samples),
            s("--predictions"),
            path(&other_spelling),
        ],
    ] {
        let mut args = vec![
            s("calibrate"),
            s("--samples"),
            path(&samples),
            s("--sigma"),
            s("10"),
        ];
        args.extend(flags.clone());
        let out = stu_hil(&args);
        let err = stderr(&out);
        assert!(!out.status.success(), "{flags:?}: {err}");
        assert!(err.contains("would overwrite the input"), "{err}");
        assert_eq!(std::fs::read_to_string(&samples).unwrap(), original);
    }
    // A query without its columns is reported before the fit: with one sample `--sigma auto`
    // cannot even start, yet the error is about the query.
    let one = dir.join("one.csv");
    std::fs::write(
        &one,
        "x_meas_px,y_meas_px,x_ref_px,y_ref_px\n1.0,2.0,0.99,2.01\n",
    )
    .unwrap();
    let query = dir.join("points.csv");
    std::fs::write(&query, "x_px,y_px\n1.0,2.0\n").unwrap();
    let out = stu_hil(&[
        s("calibrate"),
        s("--samples"),
        path(&one),
        s("--sigma"),
        s("auto"),
        s("--query"),
        path(&query),
        s("--predictions"),
        path(&dir.join("out.csv")),
    ]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(
        err.contains("points.csv") && err.contains("x_meas_px"),
        "{err}"
    );
    assert!(!dir.join("out.csv").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn absurd_sigmas_are_refused_naming_the_flag_and_the_range() {
    for sigma in ["1e300", "1e-300", "NaN", "-5"] {
        let out = stu_hil(&[
            s("calibrate"),
            s("--samples"),
            s("unused.csv"),
            format!("--sigma={sigma}"),
        ]);
        let err = stderr(&out);
        assert!(!out.status.success());
        assert!(
            err.contains("--sigma: ") && err.contains("outside the allowed range 0.1 ..= 10000 px"),
            "{sigma}: {err}"
        );
        let out = stu_hil(&[
            s("run"),
            s("--device"),
            s("unused"),
            format!("--sigma={sigma}"),
        ]);
        let err = stderr(&out);
        assert!(!out.status.success());
        assert!(
            err.contains("model.sigma: ")
                && err.contains("outside the allowed range 0.1 ..= 10000 px"),
            "{sigma}: {err}"
        );
    }
}

#[test]
fn log_lines_carry_no_colour_codes_when_not_on_a_terminal() {
    let dir = scratch("silent-colour");
    let file = dir.join("r.bin");
    write_replay(&file, &[exposure(0, 0), exposure(1, 100_000)]);
    let out = stu_hil(&replay_args(&file, "127.0.0.1:10015"));
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("INFO") && err.contains("link up"), "{err}");
    assert!(
        !err.contains('\u{1b}'),
        "escape codes in a piped log: {err:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn demo_passes_the_emulators_own_argument_error_through() {
    let dir = scratch("silent-demo");
    let out = stu_hil(&[s("demo"), s("--amplitude=-1"), s("--out"), path(&dir)]);
    let err = stderr(&out);
    assert!(!out.status.success(), "{err}");
    // stu-sim's own message, not a missing pty link.
    assert!(
        err.contains("stu-sim: --amplitude-px \"-1\": must be a finite number >= 0"),
        "{err}"
    );
    assert!(err.contains("stu-sim exited"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn help(binary: &str, args: &[&str]) -> String {
    let out = Command::new(binary).args(args).output().unwrap();
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn repo_file(name: &str) -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(name)).unwrap()
}

#[test]
fn docs_help_and_code_agree_on_baud_checkpoint_path_and_sigma_range() {
    // Baud: one default everywhere (ICD-UART section 1).
    let code = stu_hil::config::input::InputFile::default().baud;
    assert_eq!(code, 115_200);
    assert_eq!(
        stu_hil::config::output::OutputFile::default().inline_baud,
        code
    );
    let icd = repo_file("protocols/icd-uart.md");
    let physical = icd.split("## 2.").next().unwrap();
    assert!(
        physical.contains("is 115 200 bit/s") && !physical.contains("is 921 600"),
        "{physical}"
    );
    let run_help = help(env!("CARGO_BIN_EXE_stu-hil"), &["run", "--help"]);
    assert!(run_help.contains("[default: 115200]"), "{run_help}");
    let sim_help = help(env!("CARGO_BIN_EXE_stu-sim"), &["--help"]);
    let sim_baud = sim_help.split("--baud").nth(1).unwrap_or_default();
    assert!(
        sim_baud
            .split("--")
            .next()
            .unwrap_or_default()
            .contains("[default: 115200]"),
        "{sim_help}"
    );
    // The default checkpoint path: code, --help and docs/running.md.
    let default_ckpt = stu_hil::config::checkpoint::CheckpointFile::default()
        .path
        .unwrap();
    let name = default_ckpt.display().to_string();
    assert!(
        run_help.contains(&format!("[default: {name}")),
        "{run_help}"
    );
    assert!(repo_file("docs/running.md").contains(&format!("`{name}`")));
    // The calibrate --sigma auto range: what the search tries, --help and docs/calibrate.md.
    let grid = stu_hil::estimators::grnn::sigma::cv_grid(4.0, 200.0);
    let (top, bottom) = (grid[0], *grid.last().unwrap());
    let phrase = format!(
        "{} values from {top:.0} px down to {bottom:.1} px",
        grid.len()
    );
    assert_eq!(phrase, "23 values from 200 px down to 3.6 px");
    let calibrate_help = help(env!("CARGO_BIN_EXE_stu-hil"), &["calibrate", "--help"]);
    assert!(
        calibrate_help
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ")
            .contains(&phrase),
        "{calibrate_help}"
    );
    assert!(repo_file("docs/calibrate.md").contains(&phrase));
    // The query file's format is documented where docs/calibrate.md shows --query.
    let csv = repo_file("protocols/csv-formats.md");
    assert!(
        csv.contains("calibrate --query"),
        "csv-formats.md does not describe the query file"
    );
}

/// The count after `label ` in a status line.
fn count_after(status: &str, label: &str) -> u64 {
    status
        .split(label)
        .nth(1)
        .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(u64::MAX)
}

#[test]
fn samples_the_learning_gate_rejects_are_shown_and_match_the_misidentified_stars() {
    let dir = scratch("silent-gate");
    let (truth, log) = (dir.join("truth.csv"), dir.join("daemon.log"));
    let rig = UartRig::start(
        &dir,
        &truth,
        &[
            "--rate",
            "100",
            "--exposure-interval",
            "0.1",
            "--exposures",
            "200",
            "--seed",
            "5",
            "--misid-rate",
            "0.1",
        ],
    );
    let mut daemon = rig
        .daemon()
        .args(&["--no-checkpoint", "--status-every", "0.2"])
        .log(&log, "info")
        .spawn();
    let packets = daemon_support::collect_attitude(&rig.ground, Duration::from_secs(60), |p| {
        p.last().is_some_and(|a| a.counter >= 199)
    });
    assert!(rig.sim.wait(Duration::from_secs(30)));
    // Let the last references arrive and a status line report them.
    std::thread::sleep(Duration::from_millis(1_200));
    daemon.signal(libc::SIGTERM);
    assert!(daemon.wait(Duration::from_secs(10)));
    assert!(packets.len() > 150, "{} attitude packets", packets.len());
    // Truth: the misidentified stars (reported under another catalogue star's id) each teach an
    // error of many pixels, which the learning gate must reject; the correctly identified ones
    // (0.1 px distortion) pass it.
    let (_, rows) = sim_support::read_truth(&truth);
    let misidentified = rows
        .iter()
        .filter(|r| r.u("hip") != r.u("hip_reported"))
        .count() as u64;
    let correct = rows.len() as u64 - misidentified;
    let status = last_status(&log);
    let (rejected, learned, unmatched) = (
        count_after(&status, "samples rejected [learning_gate "),
        count_after(&status, "| learned "),
        count_after(&status, "unmatched "),
    );
    assert!(
        misidentified > 100,
        "only {misidentified} misidentified stars"
    );
    // Every exposure but a few unmatched ones was learned from.
    assert!(unmatched <= 20, "{status}");
    assert!(
        rejected <= misidentified && rejected * 100 >= misidentified * 90,
        "gate rejected {rejected}, truth has {misidentified} misidentified: {status}"
    );
    assert!(
        learned <= correct && learned * 100 >= correct * 90,
        "learned {learned}, truth has {correct} correct: {status}"
    );
    eprintln!("learning gate: {rejected} rejected of {misidentified} misidentified; {learned} learned of {correct} correct");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_inline_device_without_a_kind_is_used_and_its_losses_are_counted() {
    let dir = scratch("silent-inline-kind");
    let file = dir.join("r.bin");
    let missing = dir.join("no-such-fc-tty");
    // 40 exposures 20 ms apart, at the recorded pace (0.8 s).
    let exposures: Vec<Exposure> = (0..40).map(|k| exposure(k, 20_000 * k as u64)).collect();
    write_replay(&file, &exposures);
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut args = replay_args(&file, &ground.local_addr().unwrap().to_string());
    args.extend([
        s("--replay-pace"),
        s("recorded"),
        s("--inline-device"),
        path(&missing),
    ]);
    let out = stu_hil(&args);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    // The inline output was set up (its kind taken from the input) and its failure is loud.
    assert!(
        err.contains(&format!("inline output {}: cannot open", missing.display())),
        "{err}"
    );
    // Every exposure went out over UDP; those the inline port lost are counted.
    assert_eq!(
        drain_attitude(&ground, Duration::from_millis(500)).len(),
        40
    );
    let summary = err
        .lines()
        .find(|l| l.contains("stopped after"))
        .unwrap_or_default();
    let inline_dropped = summary
        .split(" inline dropped")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(0);
    assert!(inline_dropped > 0, "{summary}");
    eprintln!("{summary}");
    assert!(summary.contains("40 exposures in, 40 out"), "{summary}");
    let _ = std::fs::remove_dir_all(&dir);
}
