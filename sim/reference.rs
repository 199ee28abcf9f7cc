//! The reference-attitude feed: one CCSDS reference-attitude packet (ICD-OUT §3.3, APID 0x110)
//! per exposure in one UDP datagram, for a daemon learning with a known attitude (paper
//! section 3.1, Case 1). Nobody listening is normal: send errors are ignored.

use std::net::{Ipv4Addr, SocketAddr, UdpSocket};

use stu_protocols::ccsds::{CcsdsEncoder, Packet, ReferenceAttitudePacket};

use crate::error::SimError;

/// The UDP sender.
pub struct ReferenceFeed {
    socket: UdpSocket,
    target: SocketAddr,
    encoder: CcsdsEncoder,
    buf: Vec<u8>,
}

impl ReferenceFeed {
    /// Bind an ephemeral local port (loopback for a loopback target).
    pub fn new(target: SocketAddr) -> Result<Self, SimError> {
        let local = if target.ip().is_loopback() {
            SocketAddr::from((Ipv4Addr::LOCALHOST, 0))
        } else {
            SocketAddr::from((Ipv4Addr::UNSPECIFIED, 0))
        };
        let socket =
            UdpSocket::bind(local).map_err(|e| SimError::io("--ref-udp", local.to_string(), e))?;
        println!("stu-sim: ref-udp {target}");
        Ok(Self {
            socket,
            target,
            encoder: CcsdsEncoder::new(),
            buf: Vec::new(),
        })
    }

    /// Send the reference attitude of one exposure.
    pub fn send(&mut self, counter: u32, time_us: u64, q_stu_icrs: [f64; 4]) {
        let packet = Packet::Reference(ReferenceAttitudePacket {
            counter,
            time_us,
            valid: true,
            q_stu_icrs,
        });
        if self.encoder.encode(&packet, &mut self.buf).is_ok() {
            let _ = self.socket.send_to(&self.buf, self.target);
        }
    }
}
