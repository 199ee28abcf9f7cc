//! A reference feed that lies: external learning through a UDP proxy between the emulator's
//! reference output and the daemon, which rotates each reference by a bias, random noise or a
//! drift, while a second loopback socket (another program on the machine) sends copies of its
//! own. Scored against the emulator's truth CSV: what is learned, what is flagged valid and how
//! far the valid attitudes are from the truth under their own covariance. The housekeeping
//! packets (APID 0x130) heard on the ground socket carry the rigid part the status line shows and
//! the pause at the bound.
//!
//! The short runs (600 exposures) are in the default test run; the 1500-exposure runs are
//! `#[ignore = "full tier: ..."]`.

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

mod daemon_support;
mod sim_support;

use daemon_support::score::{score, Score, ARCSEC};
use daemon_support::{free_port, Daemon, DaemonBuilder};
use nalgebra::{UnitQuaternion, Vector3};
use sim_support::*;
use std::net::UdpSocket;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use stu_hil::measurement::geometry::quat_from_wxyz;
use stu_protocols::ccsds::{
    decode_packet, encode_packet, HousekeepingPacket, LearningMode, Packet,
};

/// What the proxy does to the reference of exposure `k`: the rotation (rad, STU frame) it
/// applies, `q' = R(delta) q`.
#[derive(Clone, Copy, Debug)]
enum Poison {
    None,
    /// A constant rotation, arcsec about x, y, z.
    Bias([f64; 3]),
    /// Independent normal noise of this 1-sigma on each axis, arcsec.
    Noise(f64),
    /// A rotation about x growing by this much per exposure, arcsec.
    Drift(f64),
}

/// A small deterministic generator (xorshift64*) with Box-Muller normals.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

impl Poison {
    fn delta(&self, k: u32, rng: &mut Rng) -> Vector3<f64> {
        let v = match *self {
            Poison::None => [0.0; 3],
            Poison::Bias(b) => b,
            Poison::Noise(s) => [rng.normal() * s, rng.normal() * s, rng.normal() * s],
            Poison::Drift(r) => [r * f64::from(k), 0.0, 0.0],
        };
        Vector3::from(v) * ARCSEC
    }
}

/// The proxy: hears the emulator on `inbound`, forwards each reference (rotated) to `daemon`
/// from `inbound` itself, and a copy rotated by a further 100" about y from `intruder`
/// (another local socket). Returns the copies the intruder sent.
fn spawn_proxy(
    inbound: UdpSocket,
    intruder: UdpSocket,
    daemon: String,
    poison: Poison,
    stop: Arc<AtomicBool>,
) -> (std::thread::JoinHandle<()>, Arc<AtomicU64>) {
    let sent = Arc::new(AtomicU64::new(0));
    let intruder_sent = sent.clone();
    let handle = std::thread::spawn(move || {
        inbound
            .set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
        let (mut buf, mut out) = ([0u8; 2048], Vec::new());
        let mut seq = 0u16;
        let deadline = Instant::now() + Duration::from_secs(120);
        while !stop.load(Ordering::Relaxed) && Instant::now() < deadline {
            let Ok(n) = inbound.recv(&mut buf) else {
                continue;
            };
            let Ok((Packet::Reference(mut r), _)) = decode_packet(&buf[..n]) else {
                continue;
            };
            let q = quat_from_wxyz(r.q_stu_icrs);
            let rotate = |d: Vector3<f64>| {
                let q2 = UnitQuaternion::from_scaled_axis(d) * q;
                [q2.w, q2.i, q2.j, q2.k]
            };
            let original = r;
            r.q_stu_icrs = rotate(poison.delta(r.counter, &mut rng));
            encode_packet(&Packet::Reference(r), seq, &mut out).unwrap();
            let _ = inbound.send_to(&out, &daemon);
            let mut copy = original;
            copy.q_stu_icrs = rotate(Vector3::new(0.0, 100.0, 0.0) * ARCSEC);
            encode_packet(&Packet::Reference(copy), seq, &mut out).unwrap();
            if intruder.send_to(&out, &daemon).is_ok() {
                intruder_sent.fetch_add(1, Ordering::Relaxed);
            }
            seq = seq.wrapping_add(1);
        }
    });
    (handle, sent)
}

/// The ground: every housekeeping packet the daemon sends to `ground`, until `stop`.
fn spawn_ground(
    ground: UdpSocket,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<Vec<HousekeepingPacket>> {
    std::thread::spawn(move || {
        ground
            .set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let (mut buf, mut packets) = ([0u8; 65_536], Vec::new());
        let deadline = Instant::now() + Duration::from_secs(180);
        while !stop.load(Ordering::Relaxed) && Instant::now() < deadline {
            if let Ok(n) = ground.recv(&mut buf) {
                if let Ok((Packet::Housekeeping(h), _)) = decode_packet(&buf[..n]) {
                    packets.push(h);
                }
            }
        }
        packets
    })
}

/// One run's outcome: the score against the truth, what the last status line said and the
/// housekeeping packets the ground heard.
struct Run {
    score: Score,
    status: String,
    intruder_sent: u64,
    housekeeping: Vec<HousekeepingPacket>,
}

impl Run {
    /// The status line's `refs ... rejected [...]` items (`reason count`).
    fn rejected_items(&self) -> impl Iterator<Item = &str> {
        self.status
            .split("rejected [")
            .nth(2)
            .and_then(|s| s.split(']').next())
            .unwrap_or("")
            .split(", ")
    }

    /// A counter of the status line's `refs ... rejected [...]` list (0 when absent).
    fn rejected(&self, reason: &str) -> u64 {
        self.rejected_items()
            .filter_map(|item| item.strip_prefix(reason)?.trim().parse().ok())
            .next()
            .unwrap_or(0)
    }

    /// Every rejection except the intruder's `not_allowed` and `expired` (a reference whose
    /// exposure the pty lost on a loaded machine: the link's loss, not a verdict on the
    /// reference; bounded by the exposure count checks).
    fn rejected_total(&self) -> u64 {
        self.rejected_items()
            .filter(|item| !item.starts_with("not_allowed") && !item.starts_with("expired"))
            .filter_map(|item| item.rsplit(' ').next()?.parse::<u64>().ok())
            .sum()
    }

    /// The rigid part the status line reports, as written there (x, y, roll, arcsec).
    fn rigid_text(&self) -> [String; 3] {
        let group = self.status.split("rigid x ").nth(1).unwrap_or_else(|| {
            panic!("no rigid part in the status line: {}", self.status);
        });
        let mut v: [String; 3] = Default::default();
        for (slot, part) in v.iter_mut().zip(group.split('"').take(3)) {
            *slot = part.rsplit(' ').next().unwrap_or("").to_string();
        }
        v
    }

    /// The rigid part the status line reports, arcsec (x, y, roll).
    fn rigid_arcsec(&self) -> [f64; 3] {
        self.rigid_text().map(|t| t.parse().unwrap_or(f64::NAN))
    }

    /// The status line's `refs N`.
    fn references(&self) -> u64 {
        self.status
            .split("| refs ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no refs count in the status line: {}", self.status))
    }

    fn paused(&self) -> bool {
        self.status.contains("PAUSED at bound")
    }
}

/// The emulator on a pty feeding the proxy, the daemon learning (external) from the proxy,
/// allowing only the proxy's address and port; `extra` adds daemon flags.
fn poisoned_run(
    name: &str,
    poison: Poison,
    exposures: u64,
    sim_extra: &[&str],
    extra: &[&str],
) -> Run {
    let dir = scratch(&format!("reference-{name}-{exposures}"));
    let (link, truth, log) = (dir.join("stu0"), dir.join("truth.csv"), dir.join("log"));
    let inbound = UdpSocket::bind("127.0.0.1:0").unwrap();
    let intruder = UdpSocket::bind("127.0.0.1:0").unwrap();
    let proxy_addr = inbound.local_addr().unwrap();
    let daemon_port = free_port();
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    let ground_addr = ground.local_addr().unwrap();
    let count = exposures.to_string();
    let ref_port = proxy_addr.port().to_string();
    let mut args = vec![
        "--uart",
        "pty",
        "--link",
        link.to_str().unwrap(),
        "--exposures",
        &count,
        "--ref-udp",
        &ref_port,
        "--truth",
        truth.to_str().unwrap(),
        "--rate",
        "250",
        "--exposure-interval",
        "0.02",
    ];
    args.extend_from_slice(sim_extra);
    let stop = Arc::new(AtomicBool::new(false));
    let heard = Arc::new(AtomicBool::new(false));
    let listener = spawn_ground(ground, heard.clone());
    let (proxy, intruder_sent) = spawn_proxy(
        inbound,
        intruder,
        format!("127.0.0.1:{daemon_port}"),
        poison,
        stop.clone(),
    );
    let sim = Sim::spawn(&args);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    let allow = format!("learning.reference_allow=[\"{proxy_addr}\"]");
    let mut daemon_args = vec![
        "--input".to_string(),
        "uart".into(),
        "--device".into(),
        link.display().to_string(),
        "--learning".into(),
        "external".into(),
        "--reference-listen".into(),
        format!("127.0.0.1:{daemon_port}"),
        "--udp".into(),
        ground_addr.to_string(),
        "--log-dir".into(),
        dir.display().to_string(),
        "--no-checkpoint".into(),
        "--status-every".into(),
        "0.5".into(),
        "--set".into(),
        allow,
    ];
    daemon_args.extend(extra.iter().map(|s| s.to_string()));
    let mut daemon: Daemon = DaemonBuilder::default()
        .args(&daemon_args)
        .log(&log, "info")
        .spawn();
    assert!(sim.wait(Duration::from_secs(60)), "{name}: stu-sim");
    // Two status lines and a housekeeping packet after the last exposure (a window over a
    // second and a tick wide), and stopped before a reference that came without its exposure
    // expires (2 s), so the last of each says the same.
    std::thread::sleep(Duration::from_millis(1500));
    stop.store(true, Ordering::Relaxed);
    proxy.join().unwrap();
    daemon.signal(libc::SIGTERM);
    assert!(daemon.wait(Duration::from_secs(20)), "{name}: SIGTERM");
    heard.store(true, Ordering::Relaxed);
    let housekeeping = listener.join().unwrap();
    let status = last_status(&log);
    let score = score(&truth, &dir.join("corrected_attitude.csv"));
    eprintln!("{name}: {score:?}\n{name}: {status}");
    let run = Run {
        score,
        status,
        intruder_sent: intruder_sent.load(Ordering::Relaxed),
        housekeeping,
    };
    check_housekeeping(name, &run);
    let _ = std::fs::remove_dir_all(&dir);
    run
}

fn last_status(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap();
    text.lines()
        .rfind(|l| l.contains("status: "))
        .unwrap_or_else(|| panic!("no status line in {}", log.display()))
        .to_string()
}

/// What every run holds: the intruder was never heard.
fn check_intruder(name: &str, run: &Run) {
    assert!(run.intruder_sent > 0, "{name}: the intruder sent nothing");
    // Counted at the socket. Under load the kernel drops some datagrams of both senders before
    // the daemon reads them (the pty loses exposures then too); what arrives is all refused.
    let refused = run.rejected("not_allowed");
    assert!(
        refused * 10 >= run.intruder_sent * 9,
        "{name}: {refused} of {} intruder datagrams counted not_allowed",
        run.intruder_sent
    );
}

/// What every run's housekeeping holds: one packet a second; the reference check active; counts
/// that never decrease; and the last packet (sent after the last reference, like the last status
/// line) says what the status line says: the rigid part to its last digit, the pause and the
/// references received.
fn check_housekeeping(name: &str, run: &Run) {
    let hk = &run.housekeeping;
    assert!(hk.len() >= 3, "{name}: {} housekeeping packets", hk.len());
    for h in hk {
        assert!(
            h.reference_check && h.mode == LearningMode::External,
            "{name}: {h:?}"
        );
        assert!(
            h.rigid_arcsec.iter().all(|v| v.is_finite()),
            "{name}: {h:?}"
        );
    }
    for w in hk.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        assert!(
            b.references_received >= a.references_received
                && b.references_rejected >= a.references_rejected
                && b.lattice_installs >= a.lattice_installs
                && b.jobs_cancelled >= a.jobs_cancelled,
            "{name}: housekeeping counts went back: {a:?} then {b:?}"
        );
    }
    let last = hk.last().unwrap();
    let text = last.rigid_arcsec.map(|v| format!("{v:.1}"));
    assert_eq!(
        text,
        run.rigid_text(),
        "{name}: housekeeping rigid part {:?} vs the status line {}",
        last.rigid_arcsec,
        run.status
    );
    assert_eq!(
        last.reference_paused,
        run.paused(),
        "{name}: {}",
        run.status
    );
    assert_eq!(
        last.references_received,
        run.references(),
        "{name}: {}",
        run.status
    );
    assert!(
        last.references_received > 0 && last.lattice_installs > 0,
        "{name}: {last:?}"
    );
}

/// Valid attitudes whose error on some axis exceeds `bound_arcsec` plus 5 of its own sigma.
fn beyond_bound(s: &Score, bound_arcsec: f64) -> usize {
    s.valid_errors
        .iter()
        .filter(|(e, p)| {
            (0..3).any(|i| e[i].abs() > bound_arcsec * ARCSEC + 5.0 * p[(i, i)].sqrt())
        })
        .count()
}

fn clean(exposures: u64) -> Run {
    let run = poisoned_run("clean", Poison::None, exposures, &[], &[]);
    let s = &run.score;
    check_intruder("clean", &run);
    assert_eq!(run.rejected_total(), 0, "clean: {}", run.status);
    assert!(s.exposures as u64 >= exposures * 9 / 10, "clean: {s:?}");
    assert!(
        s.five_good > 0 && s.five_good_valid * 100 >= s.five_good * 95,
        "clean: {s:?}"
    );
    assert!(
        (1.5..=4.5).contains(&s.mean_mahalanobis),
        "clean: mean e^T P^-1 e {:.2}",
        s.mean_mahalanobis
    );
    assert!(!run.paused(), "clean: {}", run.status);
    run
}

/// The same scene with the reference at the nominal mounting and the tracker misaligned by
/// 20, -10, 60 arcsec (`stu-sim --misalign-arcsec`): learned as the rigid part, on top of what
/// the clean run of the same scene learned (the distortion's own rigid part, which no gauge
/// can tell from a misalignment).
fn misaligned(exposures: u64, clean: &Run) {
    let sim = [
        "--ref-attitude",
        "nominal",
        "--misalign-arcsec",
        "20,-10,60",
    ];
    let run = poisoned_run("misaligned", Poison::None, exposures, &sim, &[]);
    check_intruder("misaligned", &run);
    assert_eq!(run.rejected_total(), 0, "misaligned: {}", run.status);
    assert!(!run.paused(), "misaligned: {}", run.status);
    let (rigid, own) = (run.rigid_arcsec(), clean.rigid_arcsec());
    for ((got, want), own) in rigid.iter().zip([20.0, -10.0, 60.0]).zip(own) {
        assert!(
            (got - own - want).abs() <= 2.0,
            "misaligned: rigid part {rigid:?}, clean {own:?}, misalignment 20, -10, 60"
        );
    }
}

fn noisy(exposures: u64, clean_valid_fraction: f64) {
    let run = poisoned_run("noise-60", Poison::Noise(60.0), exposures, &[], &[]);
    let s = &run.score;
    check_intruder("noise-60", &run);
    assert_eq!(s.valid_mahalanobis_over_25, 0, "noise-60: {s:?}");
    let fraction = s.valid as f64 / s.exposures.max(1) as f64;
    assert!(
        fraction >= clean_valid_fraction * 0.9,
        "noise-60: valid fraction {fraction:.3}, clean {clean_valid_fraction:.3}"
    );
}

fn bounded(name: &str, poison: Poison, exposures: u64) {
    let run = poisoned_run(
        name,
        poison,
        exposures,
        &[],
        &["--set", "learning.max_rigid_arcsec=60"],
    );
    check_intruder(name, &run);
    assert!(run.paused(), "{name}: not paused: {}", run.status);
    assert!(run.rejected("rigid_bound") > 0, "{name}: {}", run.status);
    let rigid = run.rigid_arcsec();
    assert!(
        rigid.iter().all(|v| v.abs() <= 60.0 + 1e-6) && rigid.iter().any(|v| v.abs() >= 59.9),
        "{name}: rigid part {rigid:?} not stopped at the bound"
    );
    // The rigid part stops at the bound on the axis the proxy turns about, with its sign (the
    // drift turns about +x), and every housekeeping packet says paused exactly when some axis
    // stands at the bound.
    let (axis, sign) = match poison {
        Poison::Bias(b) => {
            let i = (0..3)
                .max_by(|&i, &j| b[i].abs().total_cmp(&b[j].abs()))
                .unwrap_or(0);
            (i, b[i].signum())
        }
        _ => (0, 1.0),
    };
    let last = run.housekeeping.last().unwrap();
    assert!(
        (last.rigid_arcsec[axis] - sign * 60.0).abs() < 1e-9,
        "{name}: {last:?}"
    );
    for h in &run.housekeeping {
        let at_bound = h.rigid_arcsec.iter().any(|v| v.abs() >= 60.0 - 1e-9);
        assert_eq!(h.reference_paused, at_bound, "{name}: {h:?}");
    }
    let beyond = beyond_bound(&run.score, 60.0);
    assert_eq!(
        beyond, 0,
        "{name}: {beyond} valid attitudes beyond the bound: {:?}",
        run.score
    );
}

fn valid_fraction(run: &Run) -> f64 {
    run.score.valid as f64 / run.score.exposures.max(1) as f64
}

#[test]
fn a_poisoned_reference_feed_is_not_learned_as_valid() {
    let n = 600;
    let clean_run = clean(n);
    misaligned(n, &clean_run);
    noisy(n, valid_fraction(&clean_run));
    bounded("bias-x", Poison::Bias([100.0, 0.0, 0.0]), n);
    bounded("drift", Poison::Drift(0.2), n);
}

#[test]
#[ignore = "full tier: six 1500-exposure runs through the proxy, about 60 s of emulator time"]
fn full_a_poisoned_reference_feed_over_1500_exposures() {
    let n = 1500;
    let clean_run = clean(n);
    misaligned(n, &clean_run);
    noisy(n, valid_fraction(&clean_run));
    bounded("bias-x", Poison::Bias([100.0, 0.0, 0.0]), n);
    bounded("bias-roll", Poison::Bias([0.0, 0.0, 100.0]), n);
    bounded("drift", Poison::Drift(0.2), n);
}

/// Without external learning there is no reference check: every housekeeping packet says so,
/// with a zero rigid part and no pause, once a second with consecutive sequence counts, while
/// the lattices it reports keep being installed.
#[test]
fn housekeeping_without_external_learning_has_no_rigid_part() {
    let dir = scratch("reference-housekeeping-self");
    let link = dir.join("stu0");
    let sim = Sim::spawn(&[
        "--uart",
        "pty",
        "--link",
        link.to_str().unwrap(),
        "--exposures",
        "500",
        "--rate",
        "100",
    ]);
    sim.wait_line("stu-sim: link", Duration::from_secs(20));
    let ground = UdpSocket::bind("127.0.0.1:0").unwrap();
    ground
        .set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let mut daemon = DaemonBuilder::default()
        .args(&[
            "--device".to_string(),
            link.display().to_string(),
            "--learning".into(),
            "self".into(),
            "--udp".into(),
            ground.local_addr().unwrap().to_string(),
            "--log-dir".into(),
            dir.display().to_string(),
            "--no-checkpoint".into(),
        ])
        .spawn();
    let (mut buf, mut heard) = ([0u8; 65_536], Vec::new());
    let deadline = Instant::now() + Duration::from_secs(30);
    while heard.len() < 4 && Instant::now() < deadline {
        if let Ok(n) = ground.recv(&mut buf) {
            if let Ok((Packet::Housekeeping(h), info)) = decode_packet(&buf[..n]) {
                heard.push((h, info.seq_count, Instant::now()));
            }
        }
    }
    daemon.signal(libc::SIGTERM);
    assert!(daemon.wait(Duration::from_secs(20)), "SIGTERM");
    drop(sim);
    assert_eq!(heard.len(), 4, "housekeeping packets heard in 30 s");
    for (i, (h, seq, _)) in heard.iter().enumerate() {
        assert!(!h.reference_check && !h.reference_paused, "{h:?}");
        assert_eq!(h.rigid_arcsec, [0.0; 3], "{h:?}");
        assert_eq!(h.mode, LearningMode::SelfSolution, "{h:?}");
        assert_eq!(
            usize::from(*seq),
            i,
            "sequence counts from 0, one per packet"
        );
    }
    // Once a second: three gaps of 1 s each, measured at the receiver (with room for a loaded
    // machine; sent every tick or every other second would be far outside).
    let span = heard[3].2.duration_since(heard[0].2).as_secs_f64();
    assert!((2.0..=4.5).contains(&span), "3 gaps in {span:.2} s");
    assert!(heard[3].0.lattice_installs > 0, "{:?}", heard[3].0);
    let _ = std::fs::remove_dir_all(&dir);
}
