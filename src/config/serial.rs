//! One serial port's settings checked (`[input]` and `[output]` inline), and the slcan bit
//! rates the adapter protocol knows.

use crate::config::error::{key_error, ConfigError};
use crate::config::settings::SerialSettings;

/// The config keys of one serial port's settings, for error messages.
pub(crate) struct SerialKeys {
    pub(crate) device: &'static str,
    pub(crate) baud: &'static str,
    pub(crate) parity: &'static str,
    pub(crate) stop_bits: &'static str,
}

/// Check one serial port's settings, naming its `keys` in errors.
pub(crate) fn serial(
    keys: &SerialKeys,
    device: &Option<String>,
    baud: u32,
    parity: &str,
    stop_bits: u8,
) -> Result<SerialSettings, ConfigError> {
    let device = device
        .clone()
        .filter(|d| !d.is_empty())
        .ok_or_else(|| key_error(keys.device, "a serial device path is required"))?;
    if !(50..=20_000_000).contains(&baud) {
        return Err(key_error(
            keys.baud,
            format!("{baud} is out of range (50..=20000000)"),
        ));
    }
    let parity = match parity {
        "none" => tokio_serial::Parity::None,
        "even" => tokio_serial::Parity::Even,
        "odd" => tokio_serial::Parity::Odd,
        other => {
            return Err(key_error(
                keys.parity,
                format!("`{other}`: expected none, even or odd"),
            ))
        }
    };
    let stop_bits = match stop_bits {
        1 => tokio_serial::StopBits::One,
        2 => tokio_serial::StopBits::Two,
        other => {
            return Err(key_error(
                keys.stop_bits,
                format!("{other}: expected 1 or 2"),
            ))
        }
    };
    Ok(SerialSettings {
        device,
        baud,
        parity,
        stop_bits,
    })
}

/// The slcan `S<n>` setting for a bit rate, if it is one of S0..S8.
pub fn slcan_bitrate(bits_per_second: u32) -> Option<stu_protocols::slcan::Bitrate> {
    (0..=8)
        .filter_map(stu_protocols::slcan::Bitrate::from_code)
        .find(|b| b.bits_per_second() == bits_per_second)
}
