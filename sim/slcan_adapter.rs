//! An emulated USB-CAN adapter in slcan (Lawicel) mode, on top of the protocol crate's
//! [`SlcanAdapter`] (ICD-CAN §5.2), which handles `O`, `C`, `S0`-`S8`, `V`, `v`, `N` and the
//! transmit commands.
//!
//! This layer adds what real adapters also answer so that common host software gets through
//! its start-up: `L` (listen-only open), `s` (BTR registers; accepted as a bit rate),
//! `F` (status flags, always `F00`), `Z0`/`Z1` (millisecond timestamps on received frames),
//! `X`, `W`, `Q`, `M`, `m` (acknowledged, no effect); `P`/`A` (polling) get BEL since the
//! adapter always forwards frames as they arrive. `\n` is ignored so `\r\n` hosts work.

use stu_protocols::can::CanFrame;
use stu_protocols::slcan::{self, SlcanAdapter, BELL, CR, MAX_LINE_LEN};

/// The adapter's state.
pub struct AdapterEmulation {
    inner: SlcanAdapter,
    line: Vec<u8>,
    overlong: bool,
    timestamps: bool,
    listen_only: bool,
}

impl Default for AdapterEmulation {
    fn default() -> Self {
        Self::new()
    }
}

impl AdapterEmulation {
    /// A closed adapter without a bit rate (as after plugging in).
    pub fn new() -> Self {
        Self {
            inner: SlcanAdapter::default(),
            line: Vec::new(),
            overlong: false,
            timestamps: false,
            listen_only: false,
        }
    }

    /// Whether the channel is open: frames are forwarded to the host only then.
    pub fn is_open(&self) -> bool {
        self.inner.is_open()
    }

    /// Feed bytes from the host; replies are appended to `reply`.
    pub fn push(&mut self, bytes: &[u8], reply: &mut Vec<u8>) {
        for &b in bytes {
            match b {
                CR => {
                    if self.overlong {
                        reply.push(BELL);
                    } else {
                        let line = std::mem::take(&mut self.line);
                        self.command(&line, reply);
                    }
                    self.line.clear();
                    self.overlong = false;
                }
                b'\n' => {}
                _ if self.line.len() >= MAX_LINE_LEN => self.overlong = true,
                _ => self.line.push(b),
            }
        }
    }

    fn forward(&mut self, line: &[u8], reply: &mut Vec<u8>) -> bool {
        let mut bytes = line.to_vec();
        bytes.push(CR);
        let mut accepted = Vec::new();
        self.inner.push(&bytes, reply, &mut accepted);
        !accepted.is_empty()
    }

    fn command(&mut self, line: &[u8], reply: &mut Vec<u8>) {
        let Some((&c, args)) = line.split_first() else {
            reply.push(CR);
            return;
        };
        match c {
            b'O' => {
                if self.forward(line, reply) {
                    self.listen_only = false;
                }
            }
            b'L' => {
                let was_open = self.inner.is_open();
                let mut ignored = Vec::new();
                if !was_open && self.forward(b"O", &mut ignored) {
                    self.listen_only = true;
                    reply.push(CR);
                } else {
                    reply.push(BELL);
                }
            }
            b'C' => {
                if self.forward(line, reply) {
                    self.listen_only = false;
                }
            }
            b's' => {
                let ok = args.len() == 4 && args.iter().all(u8::is_ascii_hexdigit);
                let mut ignored = Vec::new();
                if ok && !self.inner.is_open() && self.forward(b"S6", &mut ignored) {
                    reply.push(CR);
                } else {
                    reply.push(BELL);
                }
            }
            b'F' if args.is_empty() => {
                if self.inner.is_open() {
                    reply.extend_from_slice(b"F00\r");
                } else {
                    reply.push(BELL);
                }
            }
            b'Z' => match args {
                [b'0'] => {
                    self.timestamps = false;
                    reply.push(CR);
                }
                [b'1'] => {
                    self.timestamps = true;
                    reply.push(CR);
                }
                _ => reply.push(BELL),
            },
            b'X' | b'W' | b'Q' | b'M' | b'm' => reply.push(CR),
            b't' | b'T' | b'r' | b'R' if self.listen_only => reply.push(BELL),
            b'P' | b'A' => reply.push(BELL),
            _ => {
                self.forward(line, reply);
            }
        }
    }

    /// Append `frames` as the lines the adapter sends to its host, with a millisecond
    /// timestamp (0..=59999) when `Z1` is on.
    pub fn encode_frames(&self, frames: &[CanFrame], time_ms: u64, out: &mut Vec<u8>) {
        encode_lines(frames, self.timestamps.then_some(time_ms), out);
    }
}

/// slcan lines for `frames`, optionally with the 4-digit timestamp before each `\r`.
pub fn encode_lines(frames: &[CanFrame], time_ms: Option<u64>, out: &mut Vec<u8>) {
    for f in frames {
        slcan::encode_frame(f, out);
        if let Some(ms) = time_ms {
            if out.last() == Some(&CR) {
                out.pop();
                out.extend_from_slice(format!("{:04X}", ms % 60_000).as_bytes());
                out.push(CR);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn talk(a: &mut AdapterEmulation, host: &[u8]) -> Vec<u8> {
        let mut r = Vec::new();
        a.push(host, &mut r);
        r
    }

    #[test]
    fn handshake_like_a_lawicel_adapter() {
        let mut a = AdapterEmulation::new();
        assert_eq!(talk(&mut a, b"O\r"), [BELL]); // no bit rate yet
        assert_eq!(talk(&mut a, b"C\r"), [BELL]); // already closed
        assert_eq!(talk(&mut a, b"S6\r"), [CR]);
        assert_eq!(talk(&mut a, b"V\r"), b"V1013\r");
        assert_eq!(talk(&mut a, b"F\r"), [BELL]);
        assert_eq!(talk(&mut a, b"O\r"), [CR]);
        assert!(a.is_open());
        assert_eq!(talk(&mut a, b"F\r"), b"F00\r");
        assert_eq!(talk(&mut a, b"S4\r"), [BELL]); // bit rate only while closed
        assert_eq!(talk(&mut a, b"C\r\n"), [CR]);
        assert!(!a.is_open());
        assert_eq!(talk(&mut a, b"Z1\r"), [CR]);
        assert_eq!(talk(&mut a, b"L\r"), [CR]);
        assert_eq!(talk(&mut a, b"T1B700100\r"), [BELL]); // listen-only
        assert_eq!(talk(&mut a, b"?\r"), [BELL]);
        assert_eq!(talk(&mut a, b"\r"), [CR]);
    }
}
