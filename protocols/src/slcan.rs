//! slcan, the Lawicel ASCII protocol of USB-CAN adapters: CAN frames over a serial line.
//!
//! Implements `protocols/icd-can.md` §5 (ICD-CAN §5). Both ends are covered: the host side
//! (the daemon talking to an adapter: [`encode_command`], [`HostDecoder`], and the
//! [`SlcanCanDecoder`] that turns the adapter's byte stream into exposures) and the adapter side
//! (the emulator pretending to be an adapter: [`SlcanAdapter`]). Lines are split by a bounded
//! [`LineSplitter`]; a line that does not parse is reported, never fatal.

use crate::bad_frame::BadFrameReason;
use crate::can::{CanFrame, CanReassembler, DEFAULT_TIMEOUT_US};
use crate::decoder::{BadFrame, DecoderStats, TelemetryDecoder, TelemetryEncoder, TelemetryEvent};
use crate::telemetry::{EncodeError, Exposure};

/// Line terminator and OK reply (ICD-CAN §5.1).
pub const CR: u8 = b'\r';
/// Error reply, ASCII BEL (ICD-CAN §5.1).
pub const BELL: u8 = 0x07;
/// Longest line accepted, terminator excluded: `T` + 8 id + 1 dlc + 16 data + 4 timestamp.
pub const MAX_LINE_LEN: usize = 30;

/// CAN bit rates selectable with `S0`..`S8` (ICD-CAN §5.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Bitrate {
    /// `S0`: 10 kbit/s.
    K10,
    /// `S1`: 20 kbit/s.
    K20,
    /// `S2`: 50 kbit/s.
    K50,
    /// `S3`: 100 kbit/s.
    K100,
    /// `S4`: 125 kbit/s.
    K125,
    /// `S5`: 250 kbit/s.
    K250,
    /// `S6`: 500 kbit/s.
    K500,
    /// `S7`: 800 kbit/s.
    K800,
    /// `S8`: 1 Mbit/s.
    M1,
}

impl Bitrate {
    const ALL: [Bitrate; 9] = [
        Self::K10,
        Self::K20,
        Self::K50,
        Self::K100,
        Self::K125,
        Self::K250,
        Self::K500,
        Self::K800,
        Self::M1,
    ];

    /// The digit after `S`.
    pub fn code(self) -> u8 {
        Self::ALL.iter().position(|&b| b == self).unwrap_or(0) as u8
    }

    /// The rate for an `S` digit 0..=8.
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.get(usize::from(code)).copied()
    }

    /// Bits per second.
    pub fn bits_per_second(self) -> u32 {
        match self {
            Self::K10 => 10_000,
            Self::K20 => 20_000,
            Self::K50 => 50_000,
            Self::K100 => 100_000,
            Self::K125 => 125_000,
            Self::K250 => 250_000,
            Self::K500 => 500_000,
            Self::K800 => 800_000,
            Self::M1 => 1_000_000,
        }
    }
}

/// A host -> adapter command (ICD-CAN §5.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// `O`: open the channel.
    Open,
    /// `C`: close the channel.
    Close,
    /// `Sn`: set the bit rate (channel closed).
    SetBitrate(Bitrate),
    /// `V`: hardware and software version.
    Version,
    /// `v`: firmware version.
    FirmwareVersion,
    /// `N`: serial number.
    SerialNumber,
    /// `t`, `T`, `r`, `R`: transmit a frame (channel open).
    Transmit(CanFrame),
}

/// What an adapter -> host line means (ICD-CAN §5.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostEvent {
    /// A received CAN frame, with the adapter's millisecond timestamp if it sends one.
    Frame {
        /// The frame.
        frame: CanFrame,
        /// Timestamp in ms (0..=59999) when timestamps are on.
        timestamp_ms: Option<u16>,
    },
    /// `\r`: the last command succeeded.
    Ok,
    /// `z\r` / `Z\r`: a transmit command succeeded.
    TransmitOk,
    /// BEL: the last command failed.
    Error,
    /// `Vhhss` or `vhhss` reply: four version characters.
    Version([u8; 4]),
    /// `Nxxxx` reply: four serial-number characters.
    SerialNumber([u8; 4]),
}

/// Why an slcan line does not parse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SlcanError {
    /// Empty line where a command was required.
    #[error("empty slcan line")]
    Empty,
    /// First character not a known command.
    #[error("unknown slcan command {0:#04x}")]
    UnknownCommand(u8),
    /// A character that should be a hex digit is not.
    #[error("bad hex digit {0:#04x} in slcan line")]
    BadHex(u8),
    /// The line length does not match its command or data length code.
    #[error("slcan line has the wrong length")]
    BadLength,
    /// A data length code above 8.
    #[error("slcan data length code {0} above 8")]
    BadDlc(u8),
    /// An identifier too large for its width.
    #[error("slcan identifier out of range")]
    BadId,
}

fn hex_val(c: u8) -> Result<u8, SlcanError> {
    match c {
        b'0'..=b'9' => Ok(c - b'0'),
        b'A'..=b'F' => Ok(c - b'A' + 10),
        b'a'..=b'f' => Ok(c - b'a' + 10),
        _ => Err(SlcanError::BadHex(c)),
    }
}

fn hex_num(digits: &[u8]) -> Result<u32, SlcanError> {
    digits
        .iter()
        .try_fold(0u32, |acc, &c| Ok((acc << 4) | u32::from(hex_val(c)?)))
}

const HEX: &[u8; 16] = b"0123456789ABCDEF";

fn push_hex(out: &mut Vec<u8>, v: u32, digits: u32) {
    for i in (0..digits).rev() {
        let nib = (v >> (4 * i)) & 0xF;
        out.push(HEX.get(nib as usize).copied().unwrap_or(b'0'));
    }
}

/// Append a frame as a `t`/`T`/`r`/`R` line with its `\r` (ICD-CAN §5.3). Hex is upper case.
pub fn encode_frame(frame: &CanFrame, out: &mut Vec<u8>) {
    let (c, digits) = match (frame.is_extended(), frame.is_remote()) {
        (false, false) => (b't', 3),
        (true, false) => (b'T', 8),
        (false, true) => (b'r', 3),
        (true, true) => (b'R', 8),
    };
    out.push(c);
    push_hex(out, frame.id(), digits);
    out.push(b'0' + frame.len());
    for &b in frame.data() {
        push_hex(out, u32::from(b), 2);
    }
    out.push(CR);
}

/// Parse a `t`/`T`/`r`/`R` line (without `\r`); returns the frame and an optional 4-digit
/// timestamp (ICD-CAN §5.3).
pub fn parse_frame(line: &[u8]) -> Result<(CanFrame, Option<u16>), SlcanError> {
    let (&kind, rest) = line.split_first().ok_or(SlcanError::Empty)?;
    let (extended, remote) = match kind {
        b't' => (false, false),
        b'T' => (true, false),
        b'r' => (false, true),
        b'R' => (true, true),
        other => return Err(SlcanError::UnknownCommand(other)),
    };
    let id_digits = if extended { 8 } else { 3 };
    let (id_hex, rest) = rest
        .split_at_checked(id_digits)
        .ok_or(SlcanError::BadLength)?;
    let id = hex_num(id_hex)?;
    let (&dlc_c, rest) = rest.split_first().ok_or(SlcanError::BadLength)?;
    let dlc = match dlc_c {
        b'0'..=b'8' => dlc_c - b'0',
        b'9' => return Err(SlcanError::BadDlc(9)),
        other => return Err(SlcanError::BadHex(other)),
    };
    let data_digits = if remote { 0 } else { 2 * usize::from(dlc) };
    let (data_hex, rest) = rest
        .split_at_checked(data_digits)
        .ok_or(SlcanError::BadLength)?;
    let timestamp_ms = match rest.len() {
        0 => None,
        4 => Some(hex_num(rest)? as u16),
        _ => return Err(SlcanError::BadLength),
    };
    let mut data = [0u8; 8];
    for (dst, pair) in data.iter_mut().zip(data_hex.chunks_exact(2)) {
        *dst = (hex_num(pair)? & 0xFF) as u8;
    }
    let frame = if remote {
        CanFrame::new_remote(id, extended, dlc)
    } else {
        let d = data.get(..usize::from(dlc)).unwrap_or(&[]);
        if extended {
            CanFrame::new_extended(id, d)
        } else {
            CanFrame::new_standard(id, d)
        }
    }
    .map_err(|_| SlcanError::BadId)?;
    Ok((frame, timestamp_ms))
}

/// Parse a host -> adapter command line (without `\r`), ICD-CAN §5.2.
pub fn parse_command(line: &[u8]) -> Result<Command, SlcanError> {
    let (&c, rest) = line.split_first().ok_or(SlcanError::Empty)?;
    let bare = |cmd: Command| {
        if rest.is_empty() {
            Ok(cmd)
        } else {
            Err(SlcanError::BadLength)
        }
    };
    match c {
        b'O' => bare(Command::Open),
        b'C' => bare(Command::Close),
        b'V' => bare(Command::Version),
        b'v' => bare(Command::FirmwareVersion),
        b'N' => bare(Command::SerialNumber),
        b'S' => match rest {
            [d @ b'0'..=b'8'] => Bitrate::from_code(d - b'0')
                .map(Command::SetBitrate)
                .ok_or(SlcanError::BadLength),
            _ => Err(SlcanError::BadLength),
        },
        b't' | b'T' | b'r' | b'R' => match parse_frame(line)? {
            (frame, None) => Ok(Command::Transmit(frame)),
            (_, Some(_)) => Err(SlcanError::BadLength),
        },
        other => Err(SlcanError::UnknownCommand(other)),
    }
}

/// Append a command line with its `\r` (ICD-CAN §5.2).
pub fn encode_command(cmd: &Command, out: &mut Vec<u8>) {
    match cmd {
        Command::Open => out.push(b'O'),
        Command::Close => out.push(b'C'),
        Command::SetBitrate(b) => {
            out.push(b'S');
            out.push(b'0' + b.code());
        }
        Command::Version => out.push(b'V'),
        Command::FirmwareVersion => out.push(b'v'),
        Command::SerialNumber => out.push(b'N'),
        Command::Transmit(f) => return encode_frame(f, out),
    }
    out.push(CR);
}

/// Parse an adapter -> host line (without `\r`), ICD-CAN §5.3. An empty line is the OK reply.
pub fn parse_host_line(line: &[u8]) -> Result<HostEvent, SlcanError> {
    let four = |rest: &[u8]| -> Result<[u8; 4], SlcanError> {
        let a: [u8; 4] = rest.try_into().map_err(|_| SlcanError::BadLength)?;
        if a.iter().all(|c| c.is_ascii_alphanumeric()) {
            Ok(a)
        } else {
            Err(SlcanError::BadLength)
        }
    };
    match line.split_first() {
        None => Ok(HostEvent::Ok),
        Some((b'z' | b'Z', [])) => Ok(HostEvent::TransmitOk),
        Some((b'V' | b'v', rest)) => four(rest).map(HostEvent::Version),
        Some((b'N', rest)) => four(rest).map(HostEvent::SerialNumber),
        Some(_) => parse_frame(line).map(|(frame, timestamp_ms)| HostEvent::Frame {
            frame,
            timestamp_ms,
        }),
    }
}

/// One item cut from an slcan byte stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineItem<'a> {
    /// A line, terminator excluded (may be empty: a bare `\r`).
    Line(&'a [u8]),
    /// A BEL byte: the error reply, which has no `\r`.
    Bell,
    /// A line longer than [`MAX_LINE_LEN`] was dropped; `len` bytes were discarded.
    Overlong {
        /// Bytes discarded.
        len: usize,
    },
}

/// Bounded splitter of an slcan byte stream into lines (ICD-CAN §5.1). `\n` is ignored so a
/// terminal's CR LF works.
#[derive(Debug, Clone, Default)]
pub struct LineSplitter {
    buf: Vec<u8>,
    discarding: Option<usize>,
}

impl LineSplitter {
    /// A splitter holding at most [`MAX_LINE_LEN`] bytes.
    pub fn new() -> Self {
        Self {
            buf: Vec::with_capacity(MAX_LINE_LEN),
            discarding: None,
        }
    }

    /// Bytes held.
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }

    /// Feed bytes; `f` is called for every item in stream order.
    pub fn push(&mut self, bytes: &[u8], mut f: impl FnMut(LineItem<'_>)) {
        for &b in bytes {
            match b {
                CR => {
                    if let Some(len) = self.discarding.take() {
                        f(LineItem::Overlong { len });
                    } else {
                        f(LineItem::Line(&self.buf));
                    }
                    self.buf.clear();
                }
                BELL => f(LineItem::Bell),
                b'\n' => {}
                _ => {
                    if let Some(len) = self.discarding.as_mut() {
                        *len += 1;
                    } else if self.buf.len() < MAX_LINE_LEN {
                        self.buf.push(b);
                    } else {
                        self.discarding = Some(self.buf.len() + 1);
                        self.buf.clear();
                    }
                }
            }
        }
    }
}

/// Host side: adapter bytes in, [`HostEvent`]s (or parse errors) out.
#[derive(Debug, Clone, Default)]
pub struct HostDecoder {
    lines: LineSplitter,
}

impl HostDecoder {
    /// A new decoder.
    pub fn new() -> Self {
        Self {
            lines: LineSplitter::new(),
        }
    }

    /// Bytes held.
    pub fn buffered(&self) -> usize {
        self.lines.buffered()
    }

    /// Feed bytes; `f` gets every parsed line in order.
    pub fn push(&mut self, bytes: &[u8], mut f: impl FnMut(Result<HostEvent, SlcanError>)) {
        self.lines.push(bytes, |item| match item {
            LineItem::Line(l) => f(parse_host_line(l)),
            LineItem::Bell => f(Ok(HostEvent::Error)),
            LineItem::Overlong { .. } => f(Err(SlcanError::BadLength)),
        });
    }
}

/// Adapter side of slcan: the state of an emulated USB-CAN adapter (ICD-CAN §5.2).
///
/// The emulator feeds it the host's bytes; it writes the replies and hands back the commands it
/// accepted, so the emulator can act on them (e.g. put a transmitted frame on its bus).
#[derive(Debug, Clone)]
pub struct SlcanAdapter {
    lines: LineSplitter,
    bitrate: Option<Bitrate>,
    open: bool,
    version: [u8; 4],
    serial: [u8; 4],
}

impl Default for SlcanAdapter {
    fn default() -> Self {
        Self::new(*b"1013", *b"STU1")
    }
}

impl SlcanAdapter {
    /// A closed adapter with no bit rate, answering `V`/`v` with `version` and `N` with
    /// `serial`.
    pub fn new(version: [u8; 4], serial: [u8; 4]) -> Self {
        Self {
            lines: LineSplitter::new(),
            bitrate: None,
            open: false,
            version,
            serial,
        }
    }

    /// Whether the channel is open.
    pub fn is_open(&self) -> bool {
        self.open
    }

    /// The configured bit rate.
    pub fn bitrate(&self) -> Option<Bitrate> {
        self.bitrate
    }

    /// Apply one command, append its reply to `reply`; returns whether it was accepted.
    pub fn handle(&mut self, cmd: &Command, reply: &mut Vec<u8>) -> bool {
        let ok = match cmd {
            Command::Open if !self.open && self.bitrate.is_some() => {
                self.open = true;
                true
            }
            Command::Close if self.open => {
                self.open = false;
                true
            }
            Command::SetBitrate(b) if !self.open => {
                self.bitrate = Some(*b);
                true
            }
            Command::Version | Command::FirmwareVersion | Command::SerialNumber => {
                reply.push(match cmd {
                    Command::Version => b'V',
                    Command::FirmwareVersion => b'v',
                    _ => b'N',
                });
                reply.extend_from_slice(if matches!(cmd, Command::SerialNumber) {
                    &self.serial
                } else {
                    &self.version
                });
                true
            }
            Command::Transmit(f) if self.open => {
                reply.push(if f.is_extended() { b'Z' } else { b'z' });
                true
            }
            _ => false,
        };
        reply.push(if ok { CR } else { BELL });
        ok
    }

    /// Feed host bytes: replies are appended to `reply`, accepted commands to `accepted`.
    /// A line that does not parse gets the BEL reply.
    pub fn push(&mut self, bytes: &[u8], reply: &mut Vec<u8>, accepted: &mut Vec<Command>) {
        let mut cmds: Vec<Result<Command, SlcanError>> = Vec::new();
        self.lines.push(bytes, |item| match item {
            // A bare CR is a no-op the adapter acknowledges; it is mapped to None below.
            LineItem::Line([]) => cmds.push(Err(SlcanError::Empty)),
            LineItem::Line(l) => cmds.push(parse_command(l)),
            LineItem::Bell | LineItem::Overlong { .. } => cmds.push(Err(SlcanError::BadLength)),
        });
        for c in cmds {
            match c {
                Ok(cmd) => {
                    if self.handle(&cmd, reply) {
                        accepted.push(cmd);
                    }
                }
                Err(SlcanError::Empty) => reply.push(CR),
                Err(_) => reply.push(BELL),
            }
        }
    }
}

/// Counters of the slcan layer.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SlcanStats {
    /// Frames received.
    pub frames: u64,
    /// OK and transmit-OK replies.
    pub ok: u64,
    /// Error (BEL) replies.
    pub errors: u64,
}

/// [`TelemetryDecoder`] for a tracker behind an slcan adapter: adapter bytes in, exposures out.
#[derive(Debug, Clone)]
pub struct SlcanCanDecoder {
    host: HostDecoder,
    reasm: CanReassembler,
    slcan_stats: SlcanStats,
}

impl Default for SlcanCanDecoder {
    fn default() -> Self {
        Self::new(DEFAULT_TIMEOUT_US)
    }
}

impl SlcanCanDecoder {
    /// A decoder whose CAN reassembly times out after `timeout_us`.
    pub fn new(timeout_us: u64) -> Self {
        Self {
            host: HostDecoder::new(),
            reasm: CanReassembler::new(timeout_us),
            slcan_stats: SlcanStats::default(),
        }
    }

    /// The CAN reassembler inside, for its frame counters.
    pub fn reassembler(&self) -> &CanReassembler {
        &self.reasm
    }

    /// slcan reply counters.
    pub fn slcan_stats(&self) -> &SlcanStats {
        &self.slcan_stats
    }

    /// The commands a host sends to bring an adapter up at `bitrate`: `C`, `S<n>`, `O`.
    /// (`C` first so a channel left open is closed; its BEL reply when closed is harmless.)
    pub fn open_sequence(bitrate: Bitrate) -> Vec<u8> {
        let mut v = Vec::new();
        for c in [Command::Close, Command::SetBitrate(bitrate), Command::Open] {
            encode_command(&c, &mut v);
        }
        v
    }
}

impl TelemetryDecoder for SlcanCanDecoder {
    fn push(&mut self, bytes: &[u8], now_us: u64, out: &mut Vec<TelemetryEvent>) {
        let Self {
            host,
            reasm,
            slcan_stats,
        } = self;
        host.push(bytes, |ev| match ev {
            Ok(HostEvent::Frame { frame, .. }) => {
                slcan_stats.frames += 1;
                reasm.push(&frame, now_us, out);
            }
            Ok(HostEvent::Ok | HostEvent::TransmitOk) => slcan_stats.ok += 1,
            Ok(HostEvent::Error) => slcan_stats.errors += 1,
            Ok(HostEvent::Version(_) | HostEvent::SerialNumber(_)) => {}
            Err(_) => {
                reasm.note_bad(BadFrameReason::SlcanBadLine);
                out.push(TelemetryEvent::BadFrame(BadFrame {
                    reason: BadFrameReason::SlcanBadLine,
                    len: 1,
                    counter: None,
                }));
            }
        });
    }

    fn poll_timeouts(&mut self, now_us: u64, out: &mut Vec<TelemetryEvent>) {
        self.reasm.poll_timeouts(now_us, out);
    }

    fn stats(&self) -> &DecoderStats {
        self.reasm.stats()
    }

    fn buffered(&self) -> usize {
        self.host.buffered()
    }

    fn max_buffered(&self) -> usize {
        MAX_LINE_LEN
    }

    /// Every well-formed adapter line: frames and replies.
    fn link_units(&self) -> u64 {
        let s = &self.slcan_stats;
        s.frames + s.ok + s.errors
    }
}

/// [`TelemetryEncoder`] for CAN over slcan: an exposure becomes `T` lines (ICD-CAN §3, §5.3).
///
/// The same lines serve an emulated adapter reporting received frames to its host and a host
/// asking its adapter to transmit them.
#[derive(Debug, Clone, Default)]
pub struct SlcanCanEncoder {
    frames: Vec<CanFrame>,
}

impl SlcanCanEncoder {
    /// A new encoder.
    pub fn new() -> Self {
        Self::default()
    }
}

impl TelemetryEncoder for SlcanCanEncoder {
    fn encode(&mut self, exposure: &Exposure, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        self.frames.clear();
        crate::can::encode_exposure_into(exposure, &mut self.frames)?;
        for f in &self.frames {
            encode_frame(f, out);
        }
        Ok(())
    }
}
