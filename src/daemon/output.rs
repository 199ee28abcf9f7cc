//! Forwarders: CCSDS Space Packets over UDP (ICD-OUT), inline re-emission of corrected
//! exposures in the tracker's own protocol on a second serial port, and the corrected CSV log
//! (`protocols/csv-formats.md` section 6).

use crate::config::SerialSettings;
use crate::geometry::quat_to_wxyz;
use crate::pipeline::{CorrectedExposure, LearningSource};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;
use stu_protocols::ccsds::{
    self, AttitudePacket, CcsdsEncoder, CentroidsPacket, LearningMode, Packet,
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

/// The attitude packet (ICD-OUT section 3.1) of a corrected exposure.
pub fn attitude_packet(e: &CorrectedExposure, state: &LearningState) -> AttitudePacket {
    let (valid, stars_used, q_stu, q_body, rms) = match (&e.attitude, &e.q_body_icrs) {
        (Some(a), Some(b)) => (
            true,
            a.stars_used() as u16,
            quat_to_wxyz(&a.q_stu_icrs),
            quat_to_wxyz(b),
            a.residual_rms_rad.to_degrees() * 3600.0,
        ),
        _ => (false, 0, [1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], 0.0),
    };
    AttitudePacket {
        counter: e.counter,
        time_us: e.time_us,
        valid,
        stars_used,
        q_stu_icrs: q_stu,
        q_body_icrs: q_body,
        residual_rms_arcsec: rms,
        samples_learned: state.samples_learned,
        frozen: state.frozen,
        mode: wire_mode(state.source),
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

/// Sends the packets of each exposure to every destination, one packet per datagram.
pub struct UdpForwarder {
    socket: tokio::net::UdpSocket,
    destinations: Vec<SocketAddr>,
    encoder: CcsdsEncoder,
    buffer: Vec<u8>,
    /// Datagrams that could not be sent.
    pub send_errors: u64,
}

impl UdpForwarder {
    /// Bind a sending socket: on loopback when every destination is local, so nothing listens
    /// on a public address unless a public destination is configured.
    pub async fn bind(destinations: Vec<SocketAddr>) -> std::io::Result<Self> {
        let local = destinations.iter().all(|d| d.ip().is_loopback());
        let bind: SocketAddr = if local { "127.0.0.1:0" } else { "0.0.0.0:0" }
            .parse()
            .map_err(|_| std::io::Error::other("bad bind address"))?;
        Ok(Self {
            socket: tokio::net::UdpSocket::bind(bind).await?,
            destinations,
            encoder: CcsdsEncoder::new(),
            buffer: Vec::with_capacity(2048),
            send_errors: 0,
        })
    }

    /// Send one packet to every destination.
    pub async fn send(&mut self, packet: &Packet) {
        self.buffer.clear();
        if self.encoder.encode(packet, &mut self.buffer).is_err() {
            self.send_errors += 1;
            return;
        }
        for d in &self.destinations {
            if self.socket.send_to(&self.buffer, d).await.is_err() {
                self.send_errors += 1;
            }
        }
    }
}

/// The corrected exposure as the tracker's own message, for inline re-emission: same counter,
/// time and temperatures, corrected centroids, and the corrected attitude in place of the
/// tracker's own solution.
pub fn corrected_exposure_message(e: &CorrectedExposure) -> Exposure {
    Exposure {
        counter: e.counter,
        time_us: e.time_us,
        ccd_temp_c: e.ccd_temp_c,
        optics_temp_c: e.optics_temp_c,
        attitude: e.attitude.as_ref().map(|a| TrackerAttitude {
            q_stu_icrs: quat_to_wxyz(&a.q_stu_icrs),
            valid: true,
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

/// Spawn the inline writer: exposures sent to the returned channel are encoded in the input
/// protocol and written to the second port as soon as they arrive. The port is reopened with
/// backoff; exposures arriving while it is down are dropped (counted by the caller through
/// `try_send` failures).
pub fn spawn_inline(
    slcan: Option<stu_protocols::slcan::Bitrate>,
    serial: SerialSettings,
    max_backoff_ms: u64,
) -> mpsc::Sender<Exposure> {
    let (tx, mut rx) = mpsc::channel::<Exposure>(64);
    tokio::spawn(async move {
        let mut encoder: Box<dyn TelemetryEncoder + Send> = if slcan.is_some() {
            Box::new(SlcanCanEncoder::new())
        } else {
            Box::new(UartEncoder::new())
        };
        let mut backoff_ms = 50;
        let mut bytes = Vec::with_capacity(1024);
        'reopen: loop {
            let opened = tokio_serial::new(&serial.device, serial.baud)
                .parity(serial.parity)
                .stop_bits(serial.stop_bits)
                .open_native_async();
            let port = match opened {
                Ok(p) => p,
                Err(e) => {
                    tracing::warn!(
                        "inline output {}: cannot open: {e}; retrying in {backoff_ms} ms",
                        serial.device
                    );
                    // Drain what queued meanwhile so the flight computer never gets stale data.
                    while rx.try_recv().is_ok() {}
                    if rx.is_closed() {
                        return;
                    }
                    tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                    backoff_ms = (backoff_ms * 2).min(max_backoff_ms);
                    continue;
                }
            };
            backoff_ms = 50;
            // Whatever the peer sends back (an slcan adapter's replies) is read and dropped, so
            // its input buffer never fills.
            let (mut reader, mut port) = tokio::io::split(port);
            let drain = tokio::spawn(async move {
                let mut sink = [0u8; 512];
                while matches!(tokio::io::AsyncReadExt::read(&mut reader, &mut sink).await, Ok(n) if n > 0)
                {
                }
            });
            if let Some(rate) = slcan {
                // Bring the adapter up before asking it to transmit (ICD-CAN section 5).
                let open = stu_protocols::slcan::SlcanCanDecoder::open_sequence(rate);
                if AsyncWriteExt::write_all(&mut port, &open).await.is_err() {
                    drain.abort();
                    tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                    continue 'reopen;
                }
            }
            while let Some(exposure) = rx.recv().await {
                bytes.clear();
                if encoder.encode(&exposure, &mut bytes).is_err() {
                    continue;
                }
                if let Err(e) = AsyncWriteExt::write_all(&mut port, &bytes).await {
                    drain.abort();
                    tracing::warn!(
                        "inline output {}: write failed: {e}; reopening",
                        serial.device
                    );
                    tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                    continue 'reopen;
                }
            }
            drain.abort();
            return;
        }
    });
    tx
}

/// Spawn the inline writer for a SocketCAN interface: each corrected exposure goes out as its
/// ICD-CAN frames (29-bit identifiers). The socket is reopened with backoff; exposures arriving
/// while it is down are dropped.
pub fn spawn_inline_can(interface: String, max_backoff_ms: u64) -> mpsc::Sender<Exposure> {
    use socketcan::EmbeddedFrame;
    let (tx, mut rx) = mpsc::channel::<Exposure>(64);
    tokio::spawn(async move {
        let mut backoff_ms = 50;
        'reopen: loop {
            let socket = match socketcan::tokio::CanSocket::open(&interface) {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!("inline output CAN {interface}: cannot open: {e}; retrying in {backoff_ms} ms");
                    while rx.try_recv().is_ok() {}
                    if rx.is_closed() {
                        return;
                    }
                    tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                    backoff_ms = (backoff_ms * 2).min(max_backoff_ms);
                    continue;
                }
            };
            backoff_ms = 50;
            while let Some(exposure) = rx.recv().await {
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
q_body_icrs_w,q_body_icrs_x,q_body_icrs_y,q_body_icrs_z,residual_rms_arcsec,samples_learned,frozen,learning_mode";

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

    /// Append one exposure.
    pub fn write(
        &mut self,
        e: &CorrectedExposure,
        packet: &AttitudePacket,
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
        writeln!(
            self.attitude,
            "{},{},{},{},{:.12},{:.12},{:.12},{:.12},{:.12},{:.12},{:.12},{:.12},{:.4},{},{},{}",
            e.counter,
            e.time_us,
            u8::from(packet.valid),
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
            source.name()
        )
    }

    /// Push buffered rows to the files.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.stars.flush()?;
        self.attitude.flush()
    }
}
