//! `[telecommand]`: the telecommand listener and who may send.

use crate::config::error::{address, key_error, positive, ConfigError};
use serde::Deserialize;
use std::net::SocketAddr;

/// `[telecommand]`: CCSDS telecommands from the ground (`protocols/icd-output.md` §5).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TelecommandFile {
    /// UDP address to receive telecommands on, `"IP:PORT"` or a bare port (on 127.0.0.1); off
    /// when absent.
    pub listen: Option<ListenAddress>,
    /// Source addresses whose telecommands are accepted; others are dropped and counted.
    pub allow: Vec<String>,
    /// Most telecommands per second (a burst of this many); more are rejected `rate_limited`.
    pub max_per_s: f64,
}

impl Default for TelecommandFile {
    fn default() -> Self {
        Self {
            listen: None,
            allow: vec!["127.0.0.1".into(), "::1".into()],
            max_per_s: 5.0,
        }
    }
}

/// `"IP:PORT"`, or a port number alone (then on 127.0.0.1).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum ListenAddress {
    Port(u16),
    Address(String),
}

/// A validated `[telecommand]` section.
#[derive(Debug, Clone, PartialEq)]
pub struct TelecommandSettings {
    pub listen: SocketAddr,
    pub allow: Vec<std::net::IpAddr>,
    pub max_per_s: f64,
}

impl TelecommandFile {
    pub(crate) fn validate(&self) -> Result<Option<TelecommandSettings>, ConfigError> {
        let Some(listen) = &self.listen else {
            return Ok(None);
        };
        let listen = match listen {
            ListenAddress::Port(port) => SocketAddr::from(([127, 0, 0, 1], *port)),
            ListenAddress::Address(text) => match text.parse::<u16>() {
                Ok(port) => SocketAddr::from(([127, 0, 0, 1], port)),
                Err(_) => address("telecommand.listen", text)?,
            },
        };
        let allow = self
            .allow
            .iter()
            .map(|a| {
                a.parse().map_err(|_| {
                    key_error("telecommand.allow", format!("`{a}` is not an IP address"))
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Some(TelecommandSettings {
            listen,
            allow,
            max_per_s: positive("telecommand.max_per_s", self.max_per_s)?,
        }))
    }
}
