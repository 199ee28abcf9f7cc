//! Input adapters: the tracker's byte stream or CAN frames, decoded into exposures.
//!
//! Each adapter runs as a task that owns its link and its decoder (`stu_protocols`, behind the
//! `TelemetryDecoder` trait) and sends [`InputEvent`]s to the pipeline. A device that vanishes
//! or errors is reopened with exponential backoff; the pipeline and its learned state carry on
//! meanwhile, and the link state is reported as an event.

use crate::config::{slcan_bitrate, InputSource, SerialSettings};
use std::time::{Duration, Instant};
use stu_protocols::decoder::BadFrameReason;
use stu_protocols::slcan::SlcanCanDecoder;
use stu_protocols::uart::UartDecoder;
use stu_protocols::{Exposure, TelemetryDecoder, TelemetryEvent};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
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
    /// A frame the decoder rejected.
    Bad(BadFrameReason),
    /// The link came up or went down (with the reason).
    Link { up: bool, detail: String },
    /// A replayed file has been read to its end.
    Ended,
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
            // Host-to-tracker or unknown messages with a good CRC: nothing to correct.
            TelemetryEvent::Message { .. } => continue,
        };
        if tx.send(out).await.is_err() {
            return false;
        }
    }
    true
}

/// Run the adapter for `source` until the pipeline closes the channel (or a replay ends).
pub async fn run_input(source: InputSource, max_backoff_ms: u64, tx: mpsc::Sender<InputEvent>) {
    match source {
        InputSource::Uart(serial) => serial_loop(serial, None, max_backoff_ms, tx).await,
        InputSource::Slcan { serial, bitrate } => {
            serial_loop(serial, Some(bitrate), max_backoff_ms, tx).await
        }
        InputSource::Can { interface } => can_loop(interface, max_backoff_ms, tx).await,
        InputSource::Replay { file, slcan, paced } => replay(file, slcan, paced, tx).await,
    }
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
                if !open_failed(&tx, what, &mut backoff_ms, max_backoff_ms).await {
                    return;
                }
                continue;
            }
        };
        let mut decoder = decoder_for(slcan_rate.is_some());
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
        loop {
            // A read timeout lets CAN reassembly time out incomplete exposures on a quiet link.
            match tokio::time::timeout(
                Duration::from_millis(100),
                AsyncReadExt::read(&mut port, &mut buf),
            )
            .await
            {
                Ok(Ok(0)) => {
                    let _ = tx
                        .send(InputEvent::Link {
                            up: false,
                            detail: format!("{}: end of stream", serial.device),
                        })
                        .await;
                    break;
                }
                Ok(Ok(n)) => decoder.push(&buf[..n], micros_since(start), &mut events),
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

async fn replay(file: std::path::PathBuf, slcan: bool, paced: bool, tx: mpsc::Sender<InputEvent>) {
    let bytes = match tokio::fs::read(&file).await {
        Ok(b) => b,
        Err(e) => {
            let _ = tx
                .send(InputEvent::Link {
                    up: false,
                    detail: format!("{}: cannot read: {e}", file.display()),
                })
                .await;
            let _ = tx.send(InputEvent::Ended).await;
            return;
        }
    };
    let _ = tx
        .send(InputEvent::Link {
            up: true,
            detail: format!("replaying {} ({} bytes)", file.display(), bytes.len()),
        })
        .await;
    let start = Instant::now();
    let mut decoder = decoder_for(slcan);
    let mut events = Vec::new();
    let mut first_time_us: Option<u64> = None;
    for chunk in bytes.chunks(4096) {
        decoder.push(chunk, micros_since(start), &mut events);
        if paced {
            // Release each exposure at its recorded offset from the first one.
            for event in events.drain(..) {
                if let TelemetryEvent::Exposure(e) = &event {
                    let t0 = *first_time_us.get_or_insert(e.time_us);
                    let due = start + Duration::from_micros(e.time_us.saturating_sub(t0));
                    tokio::time::sleep_until(due.into()).await;
                }
                let mut one = vec![event];
                if !forward(&mut one, &tx).await {
                    return;
                }
            }
        } else if !forward(&mut events, &tx).await {
            return;
        }
    }
    decoder.poll_timeouts(u64::MAX, &mut events);
    let _ = forward(&mut events, &tx).await;
    let _ = tx.send(InputEvent::Ended).await;
}
