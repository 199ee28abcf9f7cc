//! The links the emulator drives: a pseudo-terminal, a serial device, SocketCAN and the
//! out-file, behind the [`ByteLink`] trait for the serial kinds.
//!
//! A pty is created with `posix_openpt`; its slave side is set to raw mode once (the setting
//! lives with the pair, so every later opener starts raw) and then closed, so that a daemon can
//! open it exclusively. The master reports `POLLHUP` while no process has the slave open:
//! the emulator writes only while a peer is there, exactly like a serial line whose far end is
//! unplugged (bytes are lost instead of piling up as stale data for the next opener). `EIO` on
//! the master after the peer closes is normal and not an error.

use std::fs::{File, OpenOptions};
use std::io::{self, ErrorKind, Read, Write};
use std::os::fd::AsFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use nix::errno::Errno;
use nix::fcntl::{fcntl, FcntlArg, OFlag};
use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
use nix::pty::{grantpt, posix_openpt, ptsname_r, unlockpt, PtyMaster};
use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};
use serialport::SerialPort;

use crate::error::SimError;

/// How long a write may wait for a peer that is not reading before the rest of the frame is
/// dropped (so a stalled reader cannot stall the emulator).
const WRITE_STALL: Duration = Duration::from_secs(1);
/// Longest single wait inside [`ByteLink::receive`], so stop requests are seen promptly.
const MAX_WAIT: Duration = Duration::from_millis(20);

/// A serial-like byte link to the daemon.
pub trait ByteLink {
    /// Whether a peer has the port open (a device counts as present while it is open).
    fn peer_present(&mut self) -> bool;
    /// Write `bytes` if a peer is present; returns whether all of them went out.
    fn send(&mut self, bytes: &[u8]) -> bool;
    /// Wait up to `timeout` for bytes from the peer and append them to `input`.
    fn receive(&mut self, timeout: Duration, input: &mut Vec<u8>);
    /// Close the port (a reopen fault); sends are dropped until [`ByteLink::reopen`].
    fn close(&mut self);
    /// Open the port again (a pty: a brand-new pair, with its path printed and --link
    /// re-pointed).
    fn reopen(&mut self) -> Result<(), SimError>;
    /// Tidy up at the end of a run (a pty removes its --link if it still points at it).
    fn finish(&mut self) {}
}

fn poll_timeout(d: Duration) -> PollTimeout {
    PollTimeout::try_from(d.min(MAX_WAIT)).unwrap_or(PollTimeout::ZERO)
}

/// Place a symlink at `link` pointing to `target`, atomically: symlink to a temporary name in
/// the same directory, then rename over `link`.
pub fn point_link(link: &Path, target: &str) -> Result<(), SimError> {
    let mut tmp = link.as_os_str().to_os_string();
    tmp.push(format!(".stu-sim-{}.tmp", std::process::id()));
    let tmp = PathBuf::from(tmp);
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp).map_err(|e| SimError::io("symlink", &tmp, e))?;
    if let Err(e) = std::fs::rename(&tmp, link) {
        let _ = std::fs::remove_file(&tmp);
        return Err(SimError::io("--link", link, e));
    }
    Ok(())
}

/// The emulator's end of a pty pair.
pub struct PtyLink {
    label: &'static str,
    link: Option<PathBuf>,
    master: Option<PtyMaster>,
    path: String,
    connected: bool,
    /// The pair prepared by a close fault, published on reopen.
    next: Option<(PtyMaster, String)>,
}

fn open_pty() -> Result<(PtyMaster, String), SimError> {
    let master = posix_openpt(OFlag::O_RDWR | OFlag::O_NOCTTY).map_err(SimError::Pty)?;
    grantpt(&master).map_err(SimError::Pty)?;
    unlockpt(&master).map_err(SimError::Pty)?;
    let path = ptsname_r(&master).map_err(SimError::Pty)?;
    // Raw mode on the slave once; it stays with the pair for every later opener.
    let slave = OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK)
        .open(&path)
        .map_err(|e| SimError::io("pty slave", &path, e))?;
    let mut t = tcgetattr(&slave).map_err(SimError::Pty)?;
    cfmakeraw(&mut t);
    tcsetattr(&slave, SetArg::TCSANOW, &t).map_err(SimError::Pty)?;
    drop(slave);
    let flags = fcntl(&master, FcntlArg::F_GETFL).map_err(SimError::Pty)?;
    let flags = OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK;
    fcntl(&master, FcntlArg::F_SETFL(flags)).map_err(SimError::Pty)?;
    Ok((master, path))
}

impl PtyLink {
    /// Create a pty pair, print `stu-sim: LABEL pty PATH` and point `link` at it.
    pub fn open(label: &'static str, link: Option<PathBuf>) -> Result<Self, SimError> {
        let mut me = Self {
            label,
            link,
            master: None,
            path: String::new(),
            connected: false,
            next: None,
        };
        me.reopen()?;
        Ok(me)
    }

    fn hung_up(&self) -> bool {
        let Some(m) = &self.master else {
            return true;
        };
        let mut fds = [PollFd::new(m.as_fd(), PollFlags::empty())];
        match poll(&mut fds, PollTimeout::ZERO) {
            Ok(_) => fds[0]
                .revents()
                .is_some_and(|r| r.intersects(PollFlags::POLLHUP | PollFlags::POLLERR)),
            Err(_) => true,
        }
    }

    fn note_peer(&mut self, present: bool) {
        if present != self.connected {
            self.connected = present;
            eprintln!(
                "stu-sim: {} peer {} {}",
                self.label,
                if present { "opened" } else { "closed" },
                self.path
            );
        }
    }
}

impl ByteLink for PtyLink {
    fn peer_present(&mut self) -> bool {
        let present = !self.hung_up();
        self.note_peer(present);
        present
    }

    fn send(&mut self, bytes: &[u8]) -> bool {
        if !self.peer_present() {
            return false;
        }
        let Some(m) = &mut self.master else {
            return false;
        };
        let mut rest = bytes;
        let started = Instant::now();
        while !rest.is_empty() {
            match m.write(rest) {
                Ok(0) => return false,
                Ok(n) => rest = rest.get(n..).unwrap_or(&[]),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    if started.elapsed() > WRITE_STALL {
                        eprintln!(
                            "stu-sim: {} peer is not reading; dropped {} bytes",
                            self.label,
                            rest.len()
                        );
                        return false;
                    }
                    let mut fds = [PollFd::new(m.as_fd(), PollFlags::POLLOUT)];
                    let _ = poll(&mut fds, PollTimeout::from(10u16));
                }
                // EIO: the peer closed between the check and the write.
                Err(_) => return false,
            }
        }
        true
    }

    fn receive(&mut self, timeout: Duration, input: &mut Vec<u8>) {
        let wait = poll_timeout(timeout);
        let present = !self.hung_up();
        self.note_peer(present);
        let Some(m) = &mut self.master else {
            std::thread::sleep(timeout.min(MAX_WAIT));
            return;
        };
        if !present {
            // poll returns at once on a hung-up master: sleep instead of spinning.
            std::thread::sleep(timeout.min(MAX_WAIT));
            return;
        }
        let mut fds = [PollFd::new(m.as_fd(), PollFlags::POLLIN)];
        match poll(&mut fds, wait) {
            Ok(n) if n > 0 => {}
            Ok(_) | Err(Errno::EINTR) => return,
            Err(_) => return,
        }
        let mut buf = [0u8; 512];
        loop {
            match m.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => input.extend_from_slice(buf.get(..n).unwrap_or(&[])),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                // WouldBlock: drained; EIO: the peer closed.
                Err(_) => break,
            }
        }
    }

    fn close(&mut self) {
        // Create the next pair before dropping this one, so the kernel cannot hand out the
        // same /dev/pts number again: the reopened port has a visibly new path.
        self.next = open_pty().ok();
        self.master = None;
        self.note_peer(false);
        // The freed /dev/pts number may go to another process during the gap: a --link left
        // pointing at it would lead a daemon into someone else's pty. Absent until reopen.
        self.finish();
        eprintln!("stu-sim: {} pty {} closed (fault)", self.label, self.path);
    }

    fn finish(&mut self) {
        if let Some(link) = &self.link {
            if std::fs::read_link(link).is_ok_and(|t| t == Path::new(&self.path)) {
                let _ = std::fs::remove_file(link);
            }
        }
    }

    fn reopen(&mut self) -> Result<(), SimError> {
        let (master, path) = match self.next.take() {
            Some(next) => next,
            None => open_pty()?,
        };
        self.master = Some(master);
        self.path = path;
        self.connected = false;
        println!("stu-sim: {} pty {}", self.label, self.path);
        if let Some(link) = &self.link {
            point_link(link, &self.path)?;
            println!("stu-sim: link {} -> {}", link.display(), self.path);
        }
        Ok(())
    }
}

/// A real serial device (USB-serial adapter and the like).
pub struct DeviceLink {
    label: &'static str,
    device: PathBuf,
    baud: u32,
    port: Option<serialport::TTYPort>,
    closed_by_fault: bool,
    next_retry: Instant,
}

impl DeviceLink {
    /// Open `device` at `baud`; failing here is fatal (a wrong path is a configuration error).
    pub fn open(label: &'static str, device: PathBuf, baud: u32) -> Result<Self, SimError> {
        let port = Self::try_open(&device, baud).map_err(|source| SimError::Serial {
            path: device.clone(),
            source,
        })?;
        println!("stu-sim: {} device {}", label, device.display());
        Ok(Self {
            label,
            device,
            baud,
            port: Some(port),
            closed_by_fault: false,
            next_retry: Instant::now(),
        })
    }

    fn try_open(device: &Path, baud: u32) -> serialport::Result<serialport::TTYPort> {
        let name = device.to_string_lossy();
        serialport::new(name, baud)
            .timeout(Duration::from_millis(10))
            .open_native()
    }

    /// While running, a vanished device is retried once a second.
    fn ensure_open(&mut self) {
        if self.port.is_some() || self.closed_by_fault || Instant::now() < self.next_retry {
            return;
        }
        match Self::try_open(&self.device, self.baud) {
            Ok(p) => {
                eprintln!(
                    "stu-sim: {} device {} reopened",
                    self.label,
                    self.device.display()
                );
                self.port = Some(p);
            }
            Err(_) => self.next_retry = Instant::now() + Duration::from_secs(1),
        }
    }

    fn lost(&mut self, e: &io::Error) {
        eprintln!(
            "stu-sim: {} device {}: {e}; retrying",
            self.label,
            self.device.display()
        );
        self.port = None;
        self.next_retry = Instant::now() + Duration::from_secs(1);
    }
}

impl ByteLink for DeviceLink {
    fn peer_present(&mut self) -> bool {
        self.ensure_open();
        self.port.is_some()
    }

    fn send(&mut self, bytes: &[u8]) -> bool {
        self.ensure_open();
        let Some(p) = &mut self.port else {
            return false;
        };
        match p.write_all(bytes) {
            Ok(()) => true,
            Err(e) if e.kind() == ErrorKind::TimedOut => false,
            Err(e) => {
                self.lost(&e);
                false
            }
        }
    }

    fn receive(&mut self, timeout: Duration, input: &mut Vec<u8>) {
        self.ensure_open();
        let Some(p) = &mut self.port else {
            std::thread::sleep(timeout.min(MAX_WAIT));
            return;
        };
        let _ = p.set_timeout(timeout.min(MAX_WAIT));
        let mut buf = [0u8; 512];
        match p.read(&mut buf) {
            Ok(n) => input.extend_from_slice(buf.get(..n).unwrap_or(&[])),
            Err(e) if matches!(e.kind(), ErrorKind::TimedOut | ErrorKind::WouldBlock) => {}
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => self.lost(&e),
        }
    }

    fn close(&mut self) {
        self.port = None;
        self.closed_by_fault = true;
        eprintln!(
            "stu-sim: {} device {} closed (fault)",
            self.label,
            self.device.display()
        );
    }

    fn reopen(&mut self) -> Result<(), SimError> {
        self.closed_by_fault = false;
        self.next_retry = Instant::now();
        self.ensure_open();
        Ok(())
    }
}

/// A SocketCAN interface.
pub struct CanLink {
    iface: String,
    socket: Option<socketcan::CanSocket>,
    closed_by_fault: bool,
}

impl CanLink {
    /// Open the interface; failing here is fatal (no such interface or no SocketCAN).
    pub fn open(iface: &str) -> Result<Self, SimError> {
        let socket = Self::try_open(iface).map_err(|e| SimError::io("CAN interface", iface, e))?;
        println!("stu-sim: can {iface}");
        Ok(Self {
            iface: iface.to_string(),
            socket: Some(socket),
            closed_by_fault: false,
        })
    }

    fn try_open(iface: &str) -> io::Result<socketcan::CanSocket> {
        use socketcan::Socket;
        socketcan::CanSocket::open(iface)
    }

    /// Send the frames; returns whether all went out. A full transmit queue is waited on
    /// briefly (ENOBUFS), any other error drops the rest of the exposure.
    pub fn send(&mut self, frames: &[stu_protocols::can::CanFrame]) -> bool {
        use socketcan::{EmbeddedFrame, ExtendedId, Socket, StandardId};
        if self.socket.is_none() && !self.closed_by_fault {
            self.socket = Self::try_open(&self.iface).ok();
        }
        let Some(s) = &self.socket else {
            return false;
        };
        for f in frames {
            let frame = if f.is_extended() {
                ExtendedId::new(f.id()).and_then(|id| socketcan::CanFrame::new(id, f.data()))
            } else {
                StandardId::new(f.id() as u16).and_then(|id| socketcan::CanFrame::new(id, f.data()))
            };
            let Some(frame) = frame else {
                continue;
            };
            let mut tries = 0;
            loop {
                match s.write_frame(&frame) {
                    Ok(()) => break,
                    Err(e) if e.raw_os_error() == Some(libc::ENOBUFS) && tries < 200 => {
                        tries += 1;
                        std::thread::sleep(Duration::from_millis(1));
                    }
                    Err(e) => {
                        eprintln!("stu-sim: can {}: {e}", self.iface);
                        self.socket = None;
                        return false;
                    }
                }
            }
        }
        true
    }

    /// Close the socket (reopen fault).
    pub fn close(&mut self) {
        self.socket = None;
        self.closed_by_fault = true;
    }

    /// Open the socket again.
    pub fn reopen(&mut self) {
        self.closed_by_fault = false;
        self.socket = Self::try_open(&self.iface).ok();
    }
}

/// The out-file: the raw byte stream for replay, flushed after every exposure.
pub struct OutFile {
    path: PathBuf,
    file: io::BufWriter<File>,
    failed: bool,
}

impl OutFile {
    /// Create (truncate) the file.
    pub fn create(path: &Path) -> Result<Self, SimError> {
        let file = File::create(path).map_err(|e| SimError::io("--out-file", path, e))?;
        println!("stu-sim: out-file {}", path.display());
        Ok(Self {
            path: path.to_path_buf(),
            file: io::BufWriter::new(file),
            failed: false,
        })
    }

    /// Append bytes; a write error is reported once and the file is abandoned.
    pub fn write(&mut self, bytes: &[u8]) -> bool {
        if self.failed {
            return false;
        }
        match self.file.write_all(bytes).and_then(|()| self.file.flush()) {
            Ok(()) => true,
            Err(e) => {
                eprintln!(
                    "stu-sim: --out-file {}: {e}; no longer written",
                    self.path.display()
                );
                self.failed = true;
                false
            }
        }
    }
}
