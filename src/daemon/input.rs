//! Input adapters: the tracker's byte stream or CAN frames, decoded into exposures.
//!
//! Each adapter runs as a task that owns its link and its decoder (`stu_protocols`, behind the
//! `TelemetryDecoder` trait) and sends [`InputEvent`]s to the pipeline. A device that vanishes
//! or errors is reopened with exponential backoff; the pipeline and its learned state carry on
//! meanwhile, and the link state is reported as an event.
//!
//! On a UART link the adapter also carries the inline relay's other direction: host commands
//! from the flight computer (ICD-TM section 1, msg_id 0x80-0xFF) are framed (ICD-UART section 2)
//! and written to the tracker unchanged (ICD-UART section 5).
//!
//! A replay streams its file in fixed chunks (memory stays bounded whatever the file, even an
//! endless one such as `/dev/zero`); at `recorded` pace a time-tag jump re-anchors the pace clock
//! instead of sleeping for it.

use crate::config::serial::slcan_bitrate;

use crate::config::settings::InputSource;

use crate::config::settings::SerialSettings;
use std::time::{Duration, Instant};
use stu_protocols::bad_frame::BadFrameReason;
use stu_protocols::slcan::SlcanCanDecoder;
use stu_protocols::uart::UartDecoder;
use stu_protocols::{Exposure, TelemetryDecoder, TelemetryEvent};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_serial::SerialPortBuilderExt;

/// What an input adapter reports.
#[derive(Debug)]
pub enum InputEvent {
    /// A decoded exposure and when its last byte was read.
    Exposure {
        exposure: Exposure,
        received: Instant,
    },
    /// A well-framed message from the tracker that is not an exposure (ICD-TM section 2): its
    /// whole body, msg_id first, CRC excluded, for the inline relay.
    Message(Vec<u8>),
    /// A frame the decoder rejected.
    Bad(BadFrameReason),
    /// The link came up or went down (with the reason).
    Link { up: bool, detail: String },
    /// A host command for the tracker was written to its link (true) or dropped because the
    /// link was down (false).
    CommandRelayed(bool),
    /// Bytes of the replayed file read so far (sent every MiB and at the end).
    ReplayRead(u64),
    /// More bytes that belong to no frame: a run longer than any frame can be with no frame
    /// decoded, no bad frame reported (e.g. a line stuck at zero, or `/dev/zero`: the UART
    /// decoder reports an oversize frame only at the next delimiter, which never comes).
    Garbage(u64),
    /// The replayed file has ended: at its end (`None`) or because it could not be read.
    Ended { error: Option<String> },
}

/// Counts bytes that belong to no frame: a run of bytes with no decoder event that is longer
/// than the longest frame on the wire. The decoder reports a frame only at its end; without
/// this an endless undelimited stream would be rejected without a trace.
#[derive(Debug, Clone)]
pub struct GarbageMeter {
    longest_frame: u64,
    run: u64,
    reported: u64,
}

impl GarbageMeter {
    /// A meter for a link whose frames are at most `longest_frame` bytes on the wire.
    pub fn new(longest_frame: u64) -> Self {
        Self {
            longest_frame,
            run: 0,
            reported: 0,
        }
    }

    /// Account for `n` bytes after which the decoder had made `progress` (events, or link units
    /// such as slcan lines: [`TelemetryDecoder::link_units`]); the bytes newly known to be
    /// garbage.
    pub fn push(&mut self, n: usize, progress: usize) -> u64 {
        if progress > 0 {
            self.run = 0;
            self.reported = 0;
            return 0;
        }
        self.run += n as u64;
        let garbage = self.run.saturating_sub(self.longest_frame);
        let new = garbage - self.reported.min(garbage);
        self.reported = garbage;
        new
    }
}

/// The longest frame a decoder can see on the wire: stuffing at most doubles a UART frame,
/// plus its two delimiters.
fn longest_wire_frame(decoder: &dyn TelemetryDecoder) -> u64 {
    2 * decoder.max_buffered() as u64 + 2
}

/// Microseconds since `start`, the decoders' clock.
fn micros_since(start: Instant) -> u64 {
    start.elapsed().as_micros().min(u128::from(u64::MAX)) as u64
}

/// Forward decoder events; false when the pipeline has gone away.
async fn forward(events: &mut Vec<TelemetryEvent>, tx: &mpsc::Sender<InputEvent>) -> bool {
    for event in events.drain(..) {
        let out = match event {
            TelemetryEvent::Exposure(exposure) => InputEvent::Exposure {
                exposure,
                received: Instant::now(),
            },
            TelemetryEvent::BadFrame(bad) => InputEvent::Bad(bad.reason),
            // Another message with a good CRC: nothing to correct, relayed by the inline output.
            TelemetryEvent::Message { body, .. } => InputEvent::Message(body),
        };
        if tx.send(out).await.is_err() {
            return false;
        }
    }
    true
}

/// Run the adapter for `source` until the pipeline closes the channel (or a replay ends).
/// `commands` carries host-command bodies for the tracker; only a UART link writes them (the
/// daemon sends none to the others).
pub async fn run_input(
    source: InputSource,
    max_backoff_ms: u64,
    tx: mpsc::Sender<InputEvent>,
    commands: mpsc::Receiver<Vec<u8>>,
) {
    match source {
        InputSource::Uart(serial) => serial_loop(serial, None, max_backoff_ms, tx, commands).await,
        InputSource::Slcan { serial, bitrate } => {
            serial_loop(serial, Some(bitrate), max_backoff_ms, tx, commands).await
        }
        InputSource::Can { interface } => can_loop(interface, max_backoff_ms, tx).await,
        InputSource::Replay {
            file,
            slcan,
            paced,
            max_gap_us,
        } => replay(&file, slcan, paced.then_some(max_gap_us), tx).await,
    }
}

/// Check at start that a replay file can be read: a missing file, a directory or an unreadable
/// one stops the start instead of ending the run at once.
pub fn check_replay_file(file: &std::path::Path) -> std::io::Result<()> {
    let f = std::fs::File::open(file)?;
    if f.metadata()?.is_dir() {
        return Err(std::io::Error::other(
            "is a directory, not a recorded stream",
        ));
    }
    Ok(())
}

/// Report a failed open, wait, and double the backoff (up to the maximum); false when the
/// pipeline has gone away.
async fn open_failed(
    tx: &mpsc::Sender<InputEvent>,
    what: String,
    backoff_ms: &mut u64,
    max_backoff_ms: u64,
) -> bool {
    let detail = format!("{what}; retrying in {backoff_ms} ms");
    if tx
        .send(InputEvent::Link { up: false, detail })
        .await
        .is_err()
    {
        return false;
    }
    tokio::time::sleep(Duration::from_millis(*backoff_ms)).await;
    *backoff_ms = (*backoff_ms * 2).min(max_backoff_ms);
    true
}

fn decoder_for(slcan: bool) -> Box<dyn TelemetryDecoder + Send> {
    if slcan {
        Box::new(SlcanCanDecoder::default())
    } else {
        Box::new(UartDecoder::new())
    }
}

async fn serial_loop(
    serial: SerialSettings,
    slcan_rate: Option<u32>,
    max_backoff_ms: u64,
    tx: mpsc::Sender<InputEvent>,
    mut commands: mpsc::Receiver<Vec<u8>>,
) {
    let start = Instant::now();
    let mut backoff_ms = 50;
    let mut buf = vec![0u8; 4096];
    let mut events = Vec::new();
    loop {
        let opened = tokio_serial::new(&serial.device, serial.baud)
            .parity(serial.parity)
            .stop_bits(serial.stop_bits)
            .data_bits(tokio_serial::DataBits::Eight)
            .flow_control(tokio_serial::FlowControl::None)
            .open_native_async();
        let mut port = match opened {
            Ok(port) => port,
            Err(e) => {
                let what = format!("{}: cannot open: {e}", serial.device);
                if !drop_queued_commands(&mut commands, &tx).await
                    || !open_failed(&tx, what, &mut backoff_ms, max_backoff_ms).await
                {
                    return;
                }
                continue;
            }
        };
        // Commands queued while the link was down are stale: the flight computer has had no
        // answer to them. They are dropped (and counted), not sent late.
        if !drop_queued_commands(&mut commands, &tx).await {
            return;
        }
        let mut decoder = decoder_for(slcan_rate.is_some());
        let mut garbage = GarbageMeter::new(longest_wire_frame(decoder.as_ref()));
        if let Some(rate) = slcan_rate.and_then(slcan_bitrate) {
            // Bring the adapter up: close, set the bit rate, open (ICD-CAN section 5).
            if let Err(e) =
                AsyncWriteExt::write_all(&mut port, &SlcanCanDecoder::open_sequence(rate)).await
            {
                let detail = format!("{}: slcan open sequence failed: {e}", serial.device);
                let _ = tx.send(InputEvent::Link { up: false, detail }).await;
                tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
                continue;
            }
        }
        let detail = format!("{} open at {} baud", serial.device, serial.baud);
        if tx
            .send(InputEvent::Link { up: true, detail })
            .await
            .is_err()
        {
            return;
        }
        backoff_ms = 50;
        let mut framed = Vec::with_capacity(2 * stu_protocols::uart::MAX_FRAME_LEN + 2);
        loop {
            // A read timeout lets CAN reassembly time out incomplete exposures on a quiet link.
            let read = tokio::select! {
                read = tokio::time::timeout(
                    Duration::from_millis(100),
                    AsyncReadExt::read(&mut port, &mut buf),
                ) => read,
                Some(body) = commands.recv() => {
                    // Only a UART link is sent commands (ICD-UART section 5).
                    framed.clear();
                    stu_protocols::uart::encode_frame(&body, &mut framed);
                    let written = AsyncWriteExt::write_all(&mut port, &framed).await;
                    if tx.send(InputEvent::CommandRelayed(written.is_ok())).await.is_err() {
                        return;
                    }
                    if let Err(e) = written {
                        let _ = tx
                            .send(InputEvent::Link {
                                up: false,
                                detail: format!("{}: write failed: {e}", serial.device),
                            })
                            .await;
                        break;
                    }
                    continue;
                }
            };
            match read {
                Ok(Ok(0)) => {
                    let _ = tx
                        .send(InputEvent::Link {
                            up: false,
                            detail: format!("{}: end of stream", serial.device),
                        })
                        .await;
                    break;
                }
                Ok(Ok(n)) => {
                    let units = decoder.link_units();
                    decoder.push(&buf[..n], micros_since(start), &mut events);
                    let progress =
                        events.len() + decoder.link_units().saturating_sub(units) as usize;
                    let bytes = garbage.push(n, progress);
                    if bytes > 0 && tx.send(InputEvent::Garbage(bytes)).await.is_err() {
                        return;
                    }
                }
                Ok(Err(e)) => {
                    let _ = tx
                        .send(InputEvent::Link {
                            up: false,
                            detail: format!("{}: read failed: {e}", serial.device),
                        })
                        .await;
                    break;
                }
                Err(_) => decoder.poll_timeouts(micros_since(start), &mut events),
            }
            if !forward(&mut events, &tx).await {
                return;
            }
        }
        tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
    }
}

async fn can_loop(interface: String, max_backoff_ms: u64, tx: mpsc::Sender<InputEvent>) {
    use socketcan::{EmbeddedFrame, Frame};
    let start = Instant::now();
    let mut backoff_ms = 50;
    let mut events = Vec::new();
    loop {
        let socket = match socketcan::tokio::CanSocket::open(&interface) {
            Ok(s) => s,
            Err(e) => {
                let what = format!("CAN {interface}: cannot open: {e}");
                if !open_failed(&tx, what, &mut backoff_ms, max_backoff_ms).await {
                    return;
                }
                continue;
            }
        };
        if tx
            .send(InputEvent::Link {
                up: true,
                detail: format!("CAN {interface} open"),
            })
            .await
            .is_err()
        {
            return;
        }
        backoff_ms = 50;
        let mut reassembler =
            stu_protocols::can::CanReassembler::new(stu_protocols::can::DEFAULT_TIMEOUT_US);
        loop {
            match tokio::time::timeout(Duration::from_millis(100), socket.read_frame()).await {
                Ok(Ok(frame)) => {
                    let ours = if frame.is_remote_frame() {
                        stu_protocols::can::CanFrame::new_remote(
                            frame.raw_id(),
                            frame.is_extended(),
                            frame.dlc() as u8,
                        )
                    } else if frame.is_extended() {
                        stu_protocols::can::CanFrame::new_extended(frame.raw_id(), frame.data())
                    } else {
                        stu_protocols::can::CanFrame::new_standard(frame.raw_id(), frame.data())
                    };
                    if let Ok(ours) = ours {
                        reassembler.push(&ours, micros_since(start), &mut events);
                    }
                }
                Ok(Err(e)) => {
                    let _ = tx
                        .send(InputEvent::Link {
                            up: false,
                            detail: format!("CAN {interface}: read failed: {e}"),
                        })
                        .await;
                    break;
                }
                Err(_) => reassembler.poll_timeouts(micros_since(start), &mut events),
            }
            if !forward(&mut events, &tx).await {
                return;
            }
        }
        tokio::time::sleep(Duration::from_millis(backoff_ms)).await;
    }
}

/// Release times of replayed exposures at their recorded pace (`input.replay_pace = recorded`).
///
/// Each exposure is due at its time tag's offset from the anchor exposure. A step between
/// consecutive time tags beyond `max_gap_us`, or backwards (a tracker reboot in the recording),
/// re-anchors the clock at that exposure, which is then due at once.
#[derive(Debug, Clone)]
pub struct PaceClock {
    max_gap_us: u64,
    anchor: Option<(u64, Instant)>,
    last_us: u64,
}

/// What [`PaceClock::due`] decided for one exposure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pace {
    /// Release at this instant.
    At(Instant),
    /// The time tag jumped from `from_us` to `to_us`: re-anchored, release now.
    Reanchored { from_us: u64, to_us: u64 },
    /// The first exposure: release now.
    First,
}

impl PaceClock {
    /// A clock that sleeps for steps of at most `max_gap_us`.
    pub fn new(max_gap_us: u64) -> Self {
        Self {
            max_gap_us,
            anchor: None,
            last_us: 0,
        }
    }

    /// When the exposure with `time_us` is due, seen at `now`.
    pub fn due(&mut self, time_us: u64, now: Instant) -> Pace {
        let last = std::mem::replace(&mut self.last_us, time_us);
        match self.anchor {
            None => {
                self.anchor = Some((time_us, now));
                Pace::First
            }
            Some(_) if time_us < last || time_us - last > self.max_gap_us => {
                self.anchor = Some((time_us, now));
                Pace::Reanchored {
                    from_us: last,
                    to_us: time_us,
                }
            }
            Some((t0, at)) => Pace::At(at + Duration::from_micros(time_us - t0)),
        }
    }
}

/// Read chunk of a replay: the only buffer a replay holds besides the decoder's own.
const REPLAY_CHUNK: usize = 64 * 1024;

/// Replay `file` (streamed; `pace_gap_us` is `Some(max gap)` at recorded pace, `None` fast).
async fn replay(
    file: &std::path::Path,
    slcan: bool,
    pace_gap_us: Option<u64>,
    tx: mpsc::Sender<InputEvent>,
) {
    let opened = tokio::fs::File::open(file).await;
    let error = match opened {
        Ok(f) => {
            let _ = tx
                .send(InputEvent::Link {
                    up: true,
                    detail: format!("replaying {}", file.display()),
                })
                .await;
            replay_stream(f, slcan, pace_gap_us, &tx)
                .await
                .map(|e| format!("{}: {e}", file.display()))
        }
        Err(e) => Some(format!("{}: cannot read: {e}", file.display())),
    };
    let _ = tx.send(InputEvent::Ended { error }).await;
}

/// Decode a byte stream to its end; the read error that stopped it, if any. Returns early
/// (as if ended) when the pipeline has gone away.
async fn replay_stream(
    mut reader: impl AsyncRead + Unpin,
    slcan: bool,
    pace_gap_us: Option<u64>,
    tx: &mpsc::Sender<InputEvent>,
) -> Option<String> {
    let start = Instant::now();
    let mut decoder = decoder_for(slcan);
    let mut garbage = GarbageMeter::new(longest_wire_frame(decoder.as_ref()));
    let mut events = Vec::new();
    let mut clock = pace_gap_us.map(PaceClock::new);
    let mut buf = vec![0u8; REPLAY_CHUNK];
    let (mut total, mut reported) = (0u64, 0u64);
    loop {
        let n = match reader.read(&mut buf).await {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) => return Some(format!("read failed after {total} bytes: {e}")),
        };
        total += n as u64;
        let units = decoder.link_units();
        decoder.push(&buf[..n], micros_since(start), &mut events);
        let progress = events.len() + decoder.link_units().saturating_sub(units) as usize;
        let bytes = garbage.push(n, progress);
        if bytes > 0 && tx.send(InputEvent::Garbage(bytes)).await.is_err() {
            return None;
        }
        if let Some(clock) = &mut clock {
            for event in events.drain(..) {
                if let TelemetryEvent::Exposure(e) = &event {
                    match clock.due(e.time_us, Instant::now()) {
                        Pace::At(due) => tokio::time::sleep_until(due.into()).await,
                        Pace::Reanchored { from_us, to_us } => tracing::warn!(
                            "replay: time tag jumped from {from_us} us to {to_us} us (exposure {}); recorded pace re-anchored there",
                            e.counter
                        ),
                        Pace::First => {}
                    }
                }
                let mut one = vec![event];
                if !forward(&mut one, tx).await {
                    return None;
                }
            }
        } else if !forward(&mut events, tx).await {
            return None;
        }
        if total - reported >= 1 << 20 {
            reported = total;
            if tx.send(InputEvent::ReplayRead(total)).await.is_err() {
                return None;
            }
        }
    }
    decoder.poll_timeouts(u64::MAX, &mut events);
    let _ = forward(&mut events, tx).await;
    let _ = tx.send(InputEvent::ReplayRead(total)).await;
    None
}

/// Drop (and count) host commands queued for the tracker; false when the pipeline has gone away.
async fn drop_queued_commands(
    commands: &mut mpsc::Receiver<Vec<u8>>,
    tx: &mpsc::Sender<InputEvent>,
) -> bool {
    while commands.try_recv().is_ok() {
        if tx.send(InputEvent::CommandRelayed(false)).await.is_err() {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn garbage_is_counted_only_beyond_the_longest_frame_and_reset_by_a_frame() {
        let mut m = GarbageMeter::new(2050);
        assert_eq!(m.push(2000, 0), 0);
        assert_eq!(m.push(100, 0), 50);
        assert_eq!(m.push(4096, 0), 4096);
        // A decoded frame (or a bad-frame report) ends the run.
        assert_eq!(m.push(10, 1), 0);
        assert_eq!(m.push(2050, 0), 0);
        assert_eq!(m.push(1, 0), 1);
    }

    #[test]
    fn pace_clock_sleeps_for_small_steps_and_reanchors_on_jumps() {
        let t = Instant::now();
        let mut clock = PaceClock::new(10_000_000);
        assert_eq!(clock.due(5_000, t), Pace::First);
        assert_eq!(
            clock.due(105_000, t),
            Pace::At(t + Duration::from_millis(100))
        );
        // 10^12 us (11.6 days) later: re-anchored, not slept for.
        let later = t + Duration::from_millis(1);
        assert_eq!(
            clock.due(1_000_000_105_000, later),
            Pace::Reanchored {
                from_us: 105_000,
                to_us: 1_000_000_105_000
            }
        );
        assert_eq!(
            clock.due(1_000_000_205_000, later),
            Pace::At(later + Duration::from_millis(100))
        );
        // Backwards (a reboot in the recording): re-anchored too.
        assert!(matches!(clock.due(7, later), Pace::Reanchored { .. }));
        // A step of exactly the bound is still slept for.
        assert_eq!(
            clock.due(10_000_007, later),
            Pace::At(later + Duration::from_secs(10))
        );
    }
}
