//! Forwarders: CCSDS Space Packets over UDP (ICD-OUT, the once-a-second housekeeping packet
//! included), inline re-emission of corrected exposures in the tracker's own protocol on a
//! second serial port, and the corrected CSV log (`protocols/csv-formats.md` section 6).
//!
//! Every UDP destination is checked when the daemon starts (address family, broadcast only
//! with `output.udp_broadcast`, reachable from the bound socket), and every later send error is
//! counted. The inline UART output relays non-exposure messages in both directions unchanged
//! (ICD-UART section 5, ICD-TM section 1).

use super::metrics::Metrics;
use super::reference::ReferenceCheck;
use crate::config::settings::SerialSettings;
use crate::measurement::attitude::Reason;
use crate::measurement::geometry::quat_to_wxyz;
use crate::pipeline::corrected_exposure::CorrectedExposure;
use crate::pipeline::LearningSource;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::net::{IpAddr, SocketAddr};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use stu_protocols::ccsds::{
    self, AttitudePacket, AttitudeV2Packet, CcsdsEncoder, CentroidsPacket, HousekeepingPacket,
    LearningMode, Packet, ValidityReason,
};
use stu_protocols::slcan::SlcanCanEncoder;
use stu_protocols::uart::UartEncoder;
use stu_protocols::{Exposure, Star, TelemetryEncoder, TrackerAttitude};
use tokio::io::AsyncWriteExt;
use tokio::sync::mpsc;
use tokio_serial::SerialPortBuilderExt;

/// Learning state reported in every attitude packet.
#[derive(Debug, Clone, Copy)]
pub struct LearningState {
    pub samples_learned: u64,
    pub frozen: bool,
    pub source: LearningSource,
}

fn wire_mode(source: LearningSource) -> LearningMode {
    match source {
        LearningSource::Off => LearningMode::Off,
        LearningSource::External => LearningMode::External,
        LearningSource::SelfSolution => LearningMode::SelfSolution,
        LearningSource::Bootstrap => LearningMode::Bootstrap,
    }
}

fn wire_reason(reason: Reason) -> ValidityReason {
    match reason {
        Reason::Valid => ValidityReason::Valid,
        Reason::TooFewStars => ValidityReason::TooFewStars,
        Reason::ResidualTestFailed => ValidityReason::ResidualTestFailed,
        Reason::InconsistentIdentification => ValidityReason::InconsistentIdentification,
        Reason::NoSolution => ValidityReason::NoSolution,
        Reason::PoorlyConditioned => ValidityReason::PoorlyConditioned,
    }
}

const ARCSEC_PER_RAD: f64 = 180.0 * 3600.0 / std::f64::consts::PI;

/// The versioned attitude packet (ICD-OUT section 3.4) of a corrected exposure. When a solution
/// was computed but failed a test it is carried with valid = 0 and its statistics; when none
/// exists the quaternions are identity and every statistic 0 (ICD-OUT section 3.1, "Validity").
pub fn attitude_v2_packet(e: &CorrectedExposure, state: &LearningState) -> AttitudeV2Packet {
    // A solution without a body attitude cannot happen (both come from the same solve); treat
    // it as no solution rather than invent one.
    let solved = e.attitude.as_ref().zip(e.q_body_icrs.as_ref());
    let reason = match solved {
        Some(_) => e.reason,
        None if e.reason == Reason::Valid => Reason::NoSolution,
        None => e.reason,
    };
    let mut packet = AttitudeV2Packet {
        counter: e.counter,
        time_us: e.time_us,
        frozen: state.frozen,
        mode: wire_mode(state.source),
        stars_used: 0,
        q_stu_icrs: [1.0, 0.0, 0.0, 0.0],
        q_body_icrs: [1.0, 0.0, 0.0, 0.0],
        residual_rms_arcsec: 0.0,
        samples_learned: state.samples_learned,
        reason: wire_reason(reason),
        stars_offered: u16::try_from(e.stars_offered).unwrap_or(u16::MAX),
        sigma_arcsec: [0.0; 3],
        correlations: [0.0; 3],
        statistic: 0.0,
    };
    if let Some((a, b)) = solved {
        packet.stars_used = u16::try_from(a.stars_used()).unwrap_or(u16::MAX);
        packet.q_stu_icrs = quat_to_wxyz(&a.q_stu_icrs);
        packet.q_body_icrs = quat_to_wxyz(b);
        packet.residual_rms_arcsec = a.residual_rms_rad * ARCSEC_PER_RAD;
        packet.sigma_arcsec = a.sigma_rad().map(|s| s * ARCSEC_PER_RAD);
        packet.correlations = a.correlations();
        packet.statistic = a.statistic();
    }
    packet
}

/// The version-1 attitude packet (ICD-OUT section 3.1): the first 88 bytes of version 2, with
/// the same valid flag.
pub fn attitude_packet(v2: &AttitudeV2Packet) -> AttitudePacket {
    AttitudePacket {
        counter: v2.counter,
        time_us: v2.time_us,
        valid: v2.valid(),
        stars_used: v2.stars_used,
        q_stu_icrs: v2.q_stu_icrs,
        q_body_icrs: v2.q_body_icrs,
        residual_rms_arcsec: v2.residual_rms_arcsec,
        samples_learned: v2.samples_learned,
        frozen: v2.frozen,
        mode: v2.mode,
    }
}

/// The housekeeping packet (ICD-OUT section 3.5): the rigid part and pause of `reference` (0 and
/// clear when the reference check is not active), and the counts of the metrics view `m`, with
/// the time tag `time_us` of the last exposure forwarded.
pub(super) fn housekeeping_packet(
    m: &Metrics<'_>,
    reference: &ReferenceCheck,
    source: LearningSource,
    time_us: u64,
) -> HousekeepingPacket {
    let active = reference.active();
    HousekeepingPacket {
        time_us,
        reference_check: active,
        reference_paused: active && reference.paused(),
        mode: wire_mode(source),
        rigid_arcsec: if active {
            reference.rigid_arcsec()
        } else {
            [0.0; 3]
        },
        references_received: m.references,
        references_rejected: m.references_rejected.iter().map(|(_, n)| n).sum(),
        lattice_age_s: m.lattice_age_s.unwrap_or(0.0),
        lattice_installs: m.lattice_installs,
        jobs_cancelled: m.jobs_cancelled.iter().map(|(_, n)| n).sum(),
    }
}

/// When the housekeeping packet is due: on the first call at or after each full second since
/// `start` (ICD-OUT section 3.5); seconds missed while the loop was busy are not made up.
pub struct EverySecond {
    next: Instant,
}

impl EverySecond {
    /// The first packet is due one second after `start`.
    pub fn new(start: Instant) -> Self {
        Self {
            next: start + Duration::from_secs(1),
        }
    }

    /// Whether a packet is due at `now` (then the next one is the next full second).
    pub fn due(&mut self, now: Instant) -> bool {
        if now < self.next {
            return false;
        }
        while self.next <= now {
            self.next += Duration::from_secs(1);
        }
        true
    }
}

/// The centroids packet (ICD-OUT section 3.2) of a corrected exposure.
pub fn centroids_packet(e: &CorrectedExposure) -> CentroidsPacket {
    CentroidsPacket {
        counter: e.counter,
        time_us: e.time_us,
        stars: e
            .stars
            .iter()
            .take(ccsds::MAX_CENTROIDS)
            .map(|s| ccsds::CorrectedStar {
                hip: s.hip,
                x_meas_px: s.x_meas_px,
                y_meas_px: s.y_meas_px,
                x_corr_px: s.x_corr_px,
                y_corr_px: s.y_corr_px,
            })
            .collect(),
    }
}

/// A UDP destination that cannot be used, found at start.
#[derive(Debug)]
pub struct DestinationError {
    /// The key and destination, e.g. `output.udp 255.255.255.255:10015`.
    pub what: String,
    pub source: std::io::Error,
}

/// One destination and whether its last send failed (so a run of failures is logged once).
struct Destination {
    addr: SocketAddr,
    failing: bool,
}

/// Sends the packets of each exposure to every destination, one packet per datagram, from one
/// socket per address family in use.
pub struct UdpForwarder {
    v4: Option<tokio::net::UdpSocket>,
    v6: Option<tokio::net::UdpSocket>,
    destinations: Vec<Destination>,
    encoder: CcsdsEncoder,
    buffer: Vec<u8>,
    /// Datagrams the socket refused.
    pub send_errors: u64,
    /// Packets that could not be encoded (e.g. a time tag beyond the CUC range, ICD-OUT
    /// section 2.2) and so were sent nowhere.
    pub encode_failures: u64,
}

/// The address a sending socket of `v6`'s family binds: loopback when every destination of that
/// family is local, so nothing listens on a public address unless a public destination is
/// configured.
fn bind_address(destinations: &[SocketAddr], v6: bool) -> SocketAddr {
    let local = destinations
        .iter()
        .filter(|d| d.is_ipv6() == v6)
        .all(|d| d.ip().is_loopback());
    let ip: IpAddr = match (v6, local) {
        (false, true) => std::net::Ipv4Addr::LOCALHOST.into(),
        (false, false) => std::net::Ipv4Addr::UNSPECIFIED.into(),
        (true, true) => std::net::Ipv6Addr::LOCALHOST.into(),
        (true, false) => std::net::Ipv6Addr::UNSPECIFIED.into(),
    };
    SocketAddr::new(ip, 0)
}

/// Check one destination: a usable address, broadcast only when allowed, and reachable from a
/// socket bound as the forwarder's is (a UDP connect checks the route and the broadcast
/// permission without sending anything).
fn check_destination(
    d: SocketAddr,
    bind: SocketAddr,
    broadcast: bool,
) -> Result<(), DestinationError> {
    let fail = |source: std::io::Error| DestinationError {
        what: format!("output.udp {d}"),
        source,
    };
    if d.port() == 0 {
        return Err(fail(std::io::Error::other("port 0 is not a destination")));
    }
    if d.ip().is_unspecified() {
        return Err(fail(std::io::Error::other(
            "the unspecified address is not a destination (use 127.0.0.1 or a host's address)",
        )));
    }
    if let IpAddr::V4(ip) = d.ip() {
        if ip.is_broadcast() && !broadcast {
            return Err(fail(std::io::Error::other(
                "a broadcast address: set output.udp_broadcast = true to send to it",
            )));
        }
    }
    let probe = std::net::UdpSocket::bind(bind).map_err(|e| {
        fail(std::io::Error::new(
            e.kind(),
            format!("cannot bind a sending socket on {bind}: {e}"),
        ))
    })?;
    if d.is_ipv4() {
        probe.set_broadcast(broadcast).map_err(fail)?;
    }
    probe.connect(d).map_err(|e| {
        let hint = if e.kind() == std::io::ErrorKind::PermissionDenied && !broadcast {
            " (a broadcast address? set output.udp_broadcast = true)"
        } else {
            ""
        };
        fail(std::io::Error::new(
            e.kind(),
            format!("not reachable from {bind}: {e}{hint}"),
        ))
    })
}

impl UdpForwarder {
    /// Check every destination and bind the sending sockets; a destination that cannot be used
    /// is a start error naming it.
    pub async fn bind(
        destinations: Vec<SocketAddr>,
        broadcast: bool,
    ) -> Result<Self, DestinationError> {
        let mut sockets = [None, None];
        for (slot, v6) in sockets.iter_mut().zip([false, true]) {
            if !destinations.iter().any(|d| d.is_ipv6() == v6) {
                continue;
            }
            let bind = bind_address(&destinations, v6);
            for d in destinations.iter().filter(|d| d.is_ipv6() == v6) {
                check_destination(*d, bind, broadcast)?;
            }
            let what = format!("output.udp: sending socket on {bind}");
            let socket =
                tokio::net::UdpSocket::bind(bind)
                    .await
                    .map_err(|source| DestinationError {
                        what: what.clone(),
                        source,
                    })?;
            if !v6 {
                socket
                    .set_broadcast(broadcast)
                    .map_err(|source| DestinationError { what, source })?;
            }
            *slot = Some(socket);
        }
        let [v4, v6] = sockets;
        Ok(Self {
            v4,
            v6,
            destinations: destinations
                .into_iter()
                .map(|addr| Destination {
                    addr,
                    failing: false,
                })
                .collect(),
            encoder: CcsdsEncoder::new(),
            buffer: Vec::with_capacity(2048),
            send_errors: 0,
            encode_failures: 0,
        })
    }

    /// Send one packet to every destination: how many took it, or `None` when it could not be
    /// encoded (counted in `encode_failures`, sent nowhere).
    pub async fn send(&mut self, packet: &Packet) -> Option<usize> {
        self.buffer.clear();
        if let Err(e) = self.encoder.encode(packet, &mut self.buffer) {
            self.encode_failures += 1;
            if self.encode_failures == 1 {
                tracing::warn!(
                    "CCSDS packet (APID {:#05x}) not encodable: {e}; not sent (further ones counted in the status line)",
                    packet.apid()
                );
            }
            return None;
        }
        let mut sent = 0;
        for d in &mut self.destinations {
            let socket = if d.addr.is_ipv6() { &self.v6 } else { &self.v4 };
            let result = match socket {
                Some(s) => s.send_to(&self.buffer, d.addr).await.map(|_| ()),
                None => Err(std::io::Error::other("no socket of this address family")),
            };
            match result {
                Ok(()) => {
                    if d.failing {
                        tracing::info!("UDP to {}: sending again", d.addr);
                    }
                    d.failing = false;
                    sent += 1;
                }
                Err(e) => {
                    self.send_errors += 1;
                    if !d.failing {
                        tracing::warn!(
                            "UDP to {}: send failed: {e} (counted in the status line until it recovers)",
                            d.addr
                        );
                    }
                    d.failing = true;
                }
            }
        }
        Some(sent)
    }

    /// Whether any destination is configured.
    pub fn has_destinations(&self) -> bool {
        !self.destinations.is_empty()
    }
}

/// The corrected exposure as the tracker's own message, for inline re-emission: same counter,
/// time and temperatures, corrected centroids, and the corrected attitude in place of the
/// tracker's own solution. Its flags follow the validity rule of ICD-OUT section 3.1: present
/// when a solution was computed, valid only when it passed every test (ICD-TM section 3.3:
/// `0b01` present and invalid, `0b11` present and valid, `0b00` no solution).
pub fn corrected_exposure_message(e: &CorrectedExposure) -> Exposure {
    Exposure {
        counter: e.counter,
        time_us: e.time_us,
        ccd_temp_c: e.ccd_temp_c,
        optics_temp_c: e.optics_temp_c,
        attitude: e.attitude.as_ref().map(|a| TrackerAttitude {
            q_stu_icrs: quat_to_wxyz(&a.q_stu_icrs),
            valid: e.is_valid(),
        }),
        stars: e
            .stars
            .iter()
            .map(|s| Star {
                hip: s.hip,
                x_px: s.x_corr_px,
                y_px: s.y_corr_px,
                mag: s.mag,
            })
            .collect(),
    }
}

/// What the daemon hands the inline writer.
#[derive(Debug, Clone)]
pub enum InlineItem {
    /// A corrected exposure, encoded in the inline protocol.
    Exposure(Exposure),
    /// A tracker message that is not an exposure (body, msg_id first, CRC excluded), relayed
    /// unchanged on a UART inline link (ICD-UART section 5).
    Message(Vec<u8>),
}

/// Counters of the inline relay, shared with the writer task.
#[derive(Debug, Default)]
pub struct RelayCounters {
    /// Tracker messages written to the flight computer.
    pub to_fc_written: AtomicU64,
    /// Host commands from the flight computer handed to the tracker link.
    pub from_fc_commands: AtomicU64,
    /// Host commands that could not be relayed: the input is not a UART tracker (replay, slcan,
    /// CAN) or its queue was full.
    pub from_fc_dropped: AtomicU64,
    /// Frames from the flight computer that were bad, or exposures (never relayed back).
    pub from_fc_rejected: AtomicU64,
    /// Error replies (BEL) of an slcan inline adapter.
    pub adapter_errors: AtomicU64,
    /// Items the writer lost: queued while the port was down (drained so the flight computer
    /// never gets stale data), or in a write that failed.
    pub lost: AtomicU64,
}

impl RelayCounters {
    fn add(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }

    /// Drop (and count as lost) everything queued for a port that is down.
    fn drain(&self, rx: &mut mpsc::Receiver<InlineItem>) {
        while rx.try_recv().is_ok() {
            Self::add(&self.lost);
        }
    }
}

/// Read what the flight computer side sends on the inline port until it closes. On a UART link
/// every good non-exposure frame goes to the tracker (`to_tracker`, `None` when the input
/// cannot take it); on an slcan link the adapter's replies are consumed here.
async fn inline_reader(
    mut reader: impl tokio::io::AsyncRead + Unpin,
    slcan: bool,
    to_tracker: Option<mpsc::Sender<Vec<u8>>>,
    counters: Arc<RelayCounters>,
) {
    use stu_protocols::TelemetryDecoder;
    use stu_protocols::TelemetryEvent;
    let mut buf = [0u8; 512];
    let mut uart = stu_protocols::uart::UartDecoder::new();
    let mut adapter = stu_protocols::slcan::HostDecoder::new();
    let mut events = Vec::new();
    loop {
        let n = match tokio::io::AsyncReadExt::read(&mut reader, &mut buf).await {
            Ok(n) if n > 0 => n,
            _ => return,
        };
        if slcan {
            adapter.push(&buf[..n], |reply| {
                if matches!(reply, Ok(stu_protocols::slcan::HostEvent::Error) | Err(_)) {
                    RelayCounters::add(&counters.adapter_errors);
                }
            });
            continue;
        }
        uart.push(&buf[..n], 0, &mut events);
        for event in events.drain(..) {
            match event {
                TelemetryEvent::Message { body, .. } => {
                    let queued = to_tracker
                        .as_ref()
                        .is_some_and(|t| t.try_send(body).is_ok());
                    RelayCounters::add(if queued {
                        &counters.from_fc_commands
                    } else {
                        &counters.from_fc_dropped
                    });
                }
                TelemetryEvent::Exposure(_) | TelemetryEvent::BadFrame(_) => {
                    RelayCounters::add(&counters.from_fc_rejected)
                }
            }
        }
    }
}

/// Spawn the inline writer: items sent to the returned channel are written to the second port
/// as soon as they arrive, exposures encoded in the inline protocol, tracker messages framed
/// unchanged. The port is reopened with backoff; items arriving while it is down are dropped
/// (counted by the caller through `try_send` failures). Host commands the flight computer sends
/// back go to `to_tracker`.
pub fn spawn_inline(
    slcan: Option<stu_protocols::slcan::Bitrate>,
    serial: SerialSettings,
    max_backoff_ms: u64,
    to_tracker: Option<mpsc::Sender<Vec<u8>>>,
    counters: Arc<RelayCounters>,
) -> mpsc::Sender<InlineItem> {
    let (tx, mut rx) = mpsc::channel::<InlineItem>(64);
    tokio::spawn(async move {
        let mut encoder: Box<dyn TelemetryEncoder + Send> = if slcan.is_some() {
            Box::new(SlcanCanEncoder::new())
        } else {
            Box::new(UartEncoder::new())
        };
        let mut backoff_ms = 50;
        let mut bytes = Vec::with_capacity(1024);
        let mut reported_down = false;
        'reopen: loop {
            let opened = tokio_serial::new(&serial.device, serial.baud)
                .parity(serial.parity)
                .stop_bits(serial.stop_bits)
                .open_native_async();
            let port = match opened {
                Ok(p) => p,
                Err(e) => {
                    if !reported_down {
                        tracing::warn!(
                            "inline output {}: cannot open: {e}; retrying with backoff up to {max_backoff_ms} ms",
                            serial.device
                        );
                        reported_down = true;
                    }
                    // Drain what queued meanwhile so the flight computer never gets stale data.
                    counters.drain(&mut rx);
                    if rx.is_closed() {
                        return;
                    }
                    tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                    backoff_ms = (backoff_ms * 2).min(max_backoff_ms);
                    continue;
                }
            };
            tracing::info!("inline output {} open", serial.device);
            reported_down = false;
            backoff_ms = 50;
            let (reader, mut port) = tokio::io::split(port);
            let reader_task = tokio::spawn(inline_reader(
                reader,
                slcan.is_some(),
                to_tracker.clone(),
                counters.clone(),
            ));
            if let Some(rate) = slcan {
                // Bring the adapter up before asking it to transmit (ICD-CAN section 5).
                let open = stu_protocols::slcan::SlcanCanDecoder::open_sequence(rate);
                if AsyncWriteExt::write_all(&mut port, &open).await.is_err() {
                    reader_task.abort();
                    tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                    continue 'reopen;
                }
            }
            while let Some(item) = rx.recv().await {
                bytes.clear();
                let message = match &item {
                    InlineItem::Exposure(exposure) => {
                        if encoder.encode(exposure, &mut bytes).is_err() {
                            continue;
                        }
                        false
                    }
                    InlineItem::Message(body) => {
                        stu_protocols::uart::encode_frame(body, &mut bytes);
                        true
                    }
                };
                if let Err(e) = AsyncWriteExt::write_all(&mut port, &bytes).await {
                    RelayCounters::add(&counters.lost);
                    reader_task.abort();
                    tracing::warn!(
                        "inline output {}: write failed: {e}; reopening",
                        serial.device
                    );
                    tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                    continue 'reopen;
                }
                if message {
                    RelayCounters::add(&counters.to_fc_written);
                }
            }
            reader_task.abort();
            return;
        }
    });
    tx
}

/// Spawn the inline writer for a SocketCAN interface: each corrected exposure goes out as its
/// ICD-CAN frames (29-bit identifiers). The socket is reopened with backoff; exposures arriving
/// while it is down are dropped.
pub fn spawn_inline_can(
    interface: String,
    max_backoff_ms: u64,
    counters: Arc<RelayCounters>,
) -> mpsc::Sender<InlineItem> {
    use socketcan::EmbeddedFrame;
    let (tx, mut rx) = mpsc::channel::<InlineItem>(64);
    tokio::spawn(async move {
        let mut backoff_ms = 50;
        'reopen: loop {
            let socket = match socketcan::tokio::CanSocket::open(&interface) {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!("inline output CAN {interface}: cannot open: {e}; retrying in {backoff_ms} ms");
                    counters.drain(&mut rx);
                    if rx.is_closed() {
                        return;
                    }
                    tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                    backoff_ms = (backoff_ms * 2).min(max_backoff_ms);
                    continue;
                }
            };
            backoff_ms = 50;
            while let Some(item) = rx.recv().await {
                // Only exposures: the daemon relays no other message onto CAN (ICD-UART
                // section 5).
                let InlineItem::Exposure(exposure) = item else {
                    continue;
                };
                let Ok(frames) = stu_protocols::can::encode_exposure(&exposure) else {
                    continue;
                };
                for f in &frames {
                    let id = if f.is_extended() {
                        socketcan::ExtendedId::new(f.id()).map(socketcan::Id::Extended)
                    } else {
                        socketcan::StandardId::new(f.id() as u16).map(socketcan::Id::Standard)
                    };
                    let Some(frame) = id.and_then(|id| socketcan::CanFrame::new(id, f.data()))
                    else {
                        continue;
                    };
                    if let Err(e) = socket.write_frame(frame).await {
                        RelayCounters::add(&counters.lost);
                        tracing::warn!(
                            "inline output CAN {interface}: write failed: {e}; reopening"
                        );
                        tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                        continue 'reopen;
                    }
                }
            }
            return;
        }
    });
    tx
}

const STAR_HEADER: &str =
    "exposure,time_us,hip,x_meas_px,y_meas_px,x_corr_px,y_corr_px,dx_px,dy_px";
const ATTITUDE_HEADER: &str = "exposure,time_us,valid,stars_used,q_stu_icrs_w,q_stu_icrs_x,q_stu_icrs_y,q_stu_icrs_z,\
q_body_icrs_w,q_body_icrs_x,q_body_icrs_y,q_body_icrs_z,residual_rms_arcsec,samples_learned,frozen,learning_mode,\
reason,stars_offered,sigma_x_arcsec,sigma_y_arcsec,sigma_z_arcsec,corr_xy,corr_xz,corr_yz,statistic";

/// The corrected CSV log: `corrected.csv` (per star) and `corrected_attitude.csv` (per exposure).
pub struct CorrectedLog {
    stars: BufWriter<File>,
    attitude: BufWriter<File>,
}

impl CorrectedLog {
    /// Open both files in `dir` (created if missing) for appending, so a restart after a crash
    /// keeps what was logged; a header is written only into a new or empty file.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let open = |name: &str, header: &str| -> std::io::Result<BufWriter<File>> {
            let file = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(dir.join(name))?;
            let empty = file.metadata()?.len() == 0;
            let mut w = BufWriter::new(file);
            if empty {
                writeln!(w, "{header}")?;
            }
            Ok(w)
        };
        let stars = open("corrected.csv", STAR_HEADER)?;
        let attitude = open("corrected_attitude.csv", ATTITUDE_HEADER)?;
        Ok(Self { stars, attitude })
    }

    /// Append one exposure (`protocols/csv-formats.md` section 6).
    pub fn write(
        &mut self,
        e: &CorrectedExposure,
        packet: &AttitudeV2Packet,
        source: LearningSource,
    ) -> std::io::Result<()> {
        for s in &e.stars {
            writeln!(
                self.stars,
                "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
                e.counter,
                e.time_us,
                s.hip,
                s.x_meas_px,
                s.y_meas_px,
                s.x_corr_px,
                s.y_corr_px,
                s.x_meas_px - s.x_corr_px,
                s.y_meas_px - s.y_corr_px
            )?;
        }
        let q = packet.q_stu_icrs;
        let b = packet.q_body_icrs;
        let s = packet.sigma_arcsec;
        let c = packet.correlations;
        writeln!(
            self.attitude,
            "{},{},{},{},{:.12},{:.12},{:.12},{:.12},{:.12},{:.12},{:.12},{:.12},{:.4},{},{},{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
            e.counter,
            e.time_us,
            u8::from(packet.valid()),
            packet.stars_used,
            q[0],
            q[1],
            q[2],
            q[3],
            b[0],
            b[1],
            b[2],
            b[3],
            packet.residual_rms_arcsec,
            packet.samples_learned,
            u8::from(packet.frozen),
            source.name(),
            e.reason.name(),
            packet.stars_offered,
            s[0],
            s[1],
            s[2],
            c[0],
            c[1],
            c[2],
            packet.statistic
        )
    }

    /// Push buffered rows to the files.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.stars.flush()?;
        self.attitude.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::attitude::{solve_wahba, Observation};
    use crate::measurement::covariates::Covariates;
    use crate::pipeline::corrected_exposure::CorrectedStar;
    use nalgebra::{UnitQuaternion, Vector3};

    fn exposure(reason: Reason, solved: bool) -> CorrectedExposure {
        let obs: Vec<Observation> = [(0.01, 0.0), (0.0, 0.01), (-0.01, -0.005)]
            .iter()
            .map(|(x, y)| {
                let v = Vector3::new(*x, *y, 1.0).normalize();
                Observation {
                    stu: v,
                    icrs: v,
                    sigma_rad: 1e-5,
                }
            })
            .collect();
        let attitude = solved.then(|| solve_wahba(&obs, None).unwrap());
        CorrectedExposure {
            counter: 7,
            time_us: 1_000,
            ccd_temp_c: 0.0,
            optics_temp_c: 0.0,
            stars: vec![CorrectedStar {
                hip: 1,
                x_meas_px: 1.0,
                y_meas_px: 2.0,
                x_corr_px: 1.0,
                y_corr_px: 2.0,
                mag: 4.0,
                covariates: Covariates::default(),
                icrs: Vector3::z(),
                used: solved,
            }],
            q_body_icrs: attitude.as_ref().map(|a| a.q_stu_icrs),
            tracker_attitude: None,
            attitude,
            reason,
            stars_offered: 3,
        }
    }

    const STATE: LearningState = LearningState {
        samples_learned: 5,
        frozen: false,
        source: LearningSource::SelfSolution,
    };

    #[test]
    fn inline_flags_follow_validity() {
        // ICD-TM section 3.3: present and valid, present and invalid, no solution.
        let valid = corrected_exposure_message(&exposure(Reason::Valid, true));
        assert_eq!(valid.attitude.map(|a| a.valid), Some(true));
        let rejected = corrected_exposure_message(&exposure(Reason::ResidualTestFailed, true));
        assert_eq!(rejected.attitude.map(|a| a.valid), Some(false));
        let none = corrected_exposure_message(&exposure(Reason::TooFewStars, false));
        assert!(none.attitude.is_none());
    }

    #[test]
    fn packets_carry_the_reason_and_identity_without_a_solution() {
        let rejected =
            attitude_v2_packet(&exposure(Reason::InconsistentIdentification, true), &STATE);
        assert!(!rejected.valid());
        assert_eq!(rejected.reason, ValidityReason::InconsistentIdentification);
        assert_eq!((rejected.stars_used, rejected.stars_offered), (3, 3));
        assert!(rejected.sigma_arcsec.iter().all(|s| *s > 0.0));
        assert!(!attitude_packet(&rejected).valid);
        let none = attitude_v2_packet(&exposure(Reason::NoSolution, false), &STATE);
        assert_eq!(none.q_stu_icrs, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(none.q_body_icrs, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(
            (none.stars_used, none.residual_rms_arcsec, none.statistic),
            (0, 0.0, 0.0)
        );
        assert_eq!((none.sigma_arcsec, none.correlations), ([0.0; 3], [0.0; 3]));
        // A "valid" reason with no solution cannot be sent as valid.
        let odd = attitude_v2_packet(&exposure(Reason::Valid, false), &STATE);
        assert_eq!(odd.reason, ValidityReason::NoSolution);
        let valid = attitude_v2_packet(&exposure(Reason::Valid, true), &STATE);
        assert!(valid.valid() && attitude_packet(&valid).valid);
        let identity = UnitQuaternion::<f64>::identity();
        assert!(
            crate::measurement::geometry::quat_from_wxyz(valid.q_stu_icrs).angle_to(&identity)
                < 1e-9
        );
    }

    #[test]
    fn housekeeping_sums_the_counts_and_zeroes_an_inactive_reference_check() {
        let settings = crate::config::learning::ReferenceCheckSettings {
            allow: Vec::new(),
            sigma_arcsec: 1.0,
            max_rigid_arcsec: 60.0,
            max_rigid_step_arcsec: 0.5,
        };
        let m = Metrics {
            references: 12,
            references_rejected: vec![("not_allowed", 3), ("disagrees", 4)],
            lattice_age_s: Some(0.25),
            lattice_installs: 9,
            jobs_cancelled: vec![("refresh", 1), ("search", 2), ("scales", 0)],
            ..Default::default()
        };
        for active in [false, true] {
            let check = ReferenceCheck::new(settings.clone(), active);
            let h = housekeeping_packet(&m, &check, LearningSource::External, 77);
            assert_eq!(h.reference_check, active);
            assert!(!h.reference_paused);
            assert_eq!(h.rigid_arcsec, [0.0; 3]);
            assert_eq!((h.references_received, h.references_rejected), (12, 7));
            assert_eq!((h.lattice_installs, h.jobs_cancelled), (9, 3));
            assert_eq!((h.lattice_age_s, h.time_us), (0.25, 77));
            assert_eq!(h.mode, LearningMode::External);
        }
    }

    #[test]
    fn housekeeping_is_due_once_after_each_full_second() {
        let start = Instant::now();
        let mut every = EverySecond::new(start);
        let at = |ms: u64| start + Duration::from_millis(ms);
        let due: Vec<u64> = (0..=35)
            .map(|t| t * 100)
            .filter(|&ms| every.due(at(ms)))
            .collect();
        assert_eq!(due, [1000, 2000, 3000]);
        // A loop stalled for 2.5 s sends one packet, then keeps to the full seconds.
        assert!(every.due(at(6_500)));
        assert!(!every.due(at(6_900)));
        assert!(every.due(at(7_000)));
    }
}
