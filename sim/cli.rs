//! Command-line arguments of `stu-sim` and their validation into a [`Config`].
//!
//! clap parses the raw [`Args`]; [`Args::into_config`] checks every value and resolves the
//! defaults that depend on other options, so nothing downstream sees an unchecked number.

use std::net::{SocketAddr, SocketAddrV4};
use std::path::PathBuf;

use clap::Parser;
use nalgebra::Vector3;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::distortion::Shape;

use crate::error::SimError;

/// stu-sim: a star tracker emulator that speaks the tracker's real wire protocols.
///
/// It images the shipped Hipparcos catalogue through a configurable attitude profile, adds a
/// truth distortion F(x, y, p) (paper eq 12-13) with temperature dependence and centroid noise,
/// and sends one exposure message per frame over a pseudo-terminal, a serial device, an slcan
/// adapter emulation, SocketCAN or a file. A truth CSV records everything needed to score a
/// daemon afterwards. Deterministic for a given --seed.
///
/// Machine-readable lines on stdout (one per event, flushed):
///   `stu-sim: uart pty /dev/pts/N` / `stu-sim: slcan pty /dev/pts/N`  the path a daemon opens
///   `stu-sim: link PATH -> /dev/pts/N`                                 after (re-)pointing --link
///   `stu-sim: done exposures=N delivered=M`                           at the end
///
/// Example: `stu-sim --uart pty --link ./stu0` is a 10 Hz tracker on ./stu0.
#[derive(Debug, Parser)]
#[command(name = "stu-sim", version, verbatim_doc_comment)]
pub struct Args {
    // ---------------------------------------------------------------- transports
    /// UART link (ICD-UART framing): `pty` creates a pseudo-terminal pair and prints the path a
    /// daemon opens; any other value is a serial device to open (e.g. /dev/ttyUSB0).
    #[arg(long, value_name = "pty|DEVICE", help_heading = "Transports")]
    pub uart: Option<String>,

    /// Emulated USB-CAN adapter in slcan (Lawicel) mode on a pty or serial device: answers
    /// `O/L/C/S<n>/s/V/v/N/F/Z/X/M/m/W/Q/t/T/r/R`, sends the exposure as CAN frames only while
    /// the channel is open.
    #[arg(long, value_name = "pty|DEVICE", help_heading = "Transports")]
    pub slcan: Option<String>,

    /// SocketCAN interface (e.g. vcan0, can0) for ICD-CAN frames.
    #[arg(long, value_name = "IFACE", help_heading = "Transports")]
    pub can: Option<String>,

    /// Write the raw byte stream (faults included) to this file for replay: UART frames, or
    /// slcan lines with --slcan/--can (see --out-protocol).
    #[arg(long, value_name = "PATH", help_heading = "Transports")]
    pub out_file: Option<PathBuf>,

    /// Byte format of --out-file when no --uart/--slcan/--can decides it.
    #[arg(long, value_name = "uart|slcan", help_heading = "Transports")]
    pub out_protocol: Option<String>,

    /// Place a symlink to the pty at PATH (re-pointed atomically on every reopen).
    #[arg(long, value_name = "PATH", help_heading = "Transports")]
    pub link: Option<PathBuf>,

    /// Baud rate for a serial DEVICE (ignored for pty).
    #[arg(long, default_value_t = 115_200, help_heading = "Transports")]
    pub baud: u32,

    /// Send the reference (truth) attitude as CCSDS reference-attitude packets (ICD-OUT §3.3)
    /// over UDP to this address: `PORT` (127.0.0.1) or `HOST:PORT`.
    #[arg(long, value_name = "[HOST:]PORT", help_heading = "Transports")]
    pub ref_udp: Option<String>,

    /// Which attitude the reference feed carries: `true` = the true q_stu_icrs (misalignment
    /// included), `nominal` = T_bar A_k from the body attitude and the nominal mounting.
    #[arg(
        long,
        default_value = "true",
        value_name = "true|nominal",
        help_heading = "Transports"
    )]
    pub ref_attitude: String,

    // ---------------------------------------------------------------- timing
    /// Exposures per second of wall-clock time; 0 = as fast as possible.
    #[arg(long, default_value_t = 10.0, help_heading = "Timing")]
    pub rate: f64,

    /// Simulated time between exposures, s [default: 1/--rate, or 0.1 with --rate 0].
    #[arg(long, value_name = "S", help_heading = "Timing")]
    pub exposure_interval: Option<f64>,

    /// Stop after N exposures.
    #[arg(long, value_name = "N", help_heading = "Timing")]
    pub exposures: Option<u64>,

    /// Stop after this much simulated time, s.
    #[arg(long, value_name = "S", help_heading = "Timing")]
    pub duration: Option<f64>,

    /// Seed of every random stream (scene, noise, faults).
    #[arg(long, default_value_t = 1, help_heading = "Timing")]
    pub seed: u64,

    /// Observation epoch of the first exposure, Julian year (proper motion is carried to it).
    #[arg(long, default_value_t = 2026.0, help_heading = "Timing")]
    pub epoch: f64,

    // ---------------------------------------------------------------- scene
    /// Attitude profile: `slew` (constant rate), `hold` (inertial hold with jitter),
    /// `script` (quaternions from --script), `random` (a uniformly random attitude per exposure).
    #[arg(long, default_value = "slew", help_heading = "Scene")]
    pub profile: String,

    /// Nominal boresight right ascension at t = 0, deg.
    #[arg(
        long,
        default_value_t = 83.8,
        allow_negative_numbers = true,
        help_heading = "Scene"
    )]
    pub ra: f64,

    /// Nominal boresight declination at t = 0, deg.
    #[arg(long, default_value_t = -5.4, allow_negative_numbers = true, help_heading = "Scene")]
    pub dec: f64,

    /// Roll about the boresight at t = 0, deg.
    #[arg(
        long,
        default_value_t = 0.0,
        allow_negative_numbers = true,
        help_heading = "Scene"
    )]
    pub roll: f64,

    /// Slew rate, deg/s (profile slew).
    #[arg(
        long,
        default_value_t = 0.2,
        allow_negative_numbers = true,
        help_heading = "Scene"
    )]
    pub slew_rate: f64,

    /// Slew axis in the STU frame, `X,Y,Z` (normalised; profile slew). The default turns about
    /// STU +y, so stars sweep along x.
    #[arg(
        long,
        default_value = "0,1,0",
        allow_hyphen_values = true,
        help_heading = "Scene"
    )]
    pub slew_axis: String,

    /// Attitude jitter per axis, 1 sigma, arcsec (profile hold).
    #[arg(long, default_value_t = 2.0, help_heading = "Scene")]
    pub jitter_arcsec: f64,

    /// Quaternion script for profile script: CSV `t_s,q_w,q_x,q_y,q_z` of q_body_icrs,
    /// interpolated (slerp) in time and held after the last row.
    #[arg(long, value_name = "PATH", help_heading = "Scene")]
    pub script: Option<PathBuf>,

    /// Nominal mounting T_bar (body -> STU) as 1-2-3 Euler angles, `A,B,C` deg (eq 5).
    #[arg(
        long,
        default_value = "0,0,0",
        allow_hyphen_values = true,
        help_heading = "Scene"
    )]
    pub mount_deg: String,

    /// Mounting misalignment theta, `A,B,C` arcsec, 1-2-3 Euler: T = dT(theta) T_bar (eq 5-6).
    #[arg(
        long,
        default_value = "0,0,0",
        allow_hyphen_values = true,
        help_heading = "Scene"
    )]
    pub misalign_arcsec: String,

    /// Faintest star reported, V magnitude.
    #[arg(
        long,
        default_value_t = 6.5,
        allow_negative_numbers = true,
        help_heading = "Scene"
    )]
    pub vmag_max: f64,

    /// Full field of view along each detector side, deg.
    #[arg(long, default_value_t = 8.0, help_heading = "Scene")]
    pub fov_deg: f64,

    /// Detector pixels along each side.
    #[arg(long, default_value_t = 512, help_heading = "Scene")]
    pub pixels: u32,

    /// The paper's mode (section 5): exactly N stars per exposure, spread uniformly. Each
    /// exposure takes a uniformly random attitude and N real catalogue stars (V <= 7) chosen at
    /// random among those that fall on the detector, so HIP ids, positions and the reference
    /// attitude stay consistent. Ignores --profile and --vmag-max.
    #[arg(long, value_name = "N", help_heading = "Scene")]
    pub paper_stars: Option<usize>,

    /// An obscured (vignetted) corner: stars whose true centroid lies within this many px of
    /// the +x, +y corner along both axes are reported only with probability --obscured-keep,
    /// so the corner stays nearly empty of samples whatever the slew. 0 switches it off.
    #[arg(long, value_name = "PX", default_value_t = 0.0, help_heading = "Scene")]
    pub obscured_corner_px: f64,

    /// Probability that a star in the obscured corner is reported anyway (0..=1).
    #[arg(long, value_name = "P", default_value_t = 0.0, help_heading = "Scene")]
    pub obscured_keep: f64,

    // ---------------------------------------------------------------- truth distortion
    /// Built-in truth distortion: `paper`, `radial`, `legendre[:SEED]` or `none`.
    #[arg(long, default_value = "paper", help_heading = "Distortion and noise")]
    pub distortion: String,

    /// Truth distortion from a grid CSV (x_px,y_px,dx_px,dy_px; bicubic); overrides
    /// --distortion.
    #[arg(long, value_name = "PATH", help_heading = "Distortion and noise")]
    pub distortion_grid: Option<PathBuf>,

    /// Worst-case amplitude of the built-in distortion, px.
    #[arg(long, default_value_t = 0.1, help_heading = "Distortion and noise")]
    pub amplitude_px: f64,

    /// Plate-scale change with optics temperature, ppm per degC away from its mean: adds
    /// k (T_opt - mean) (x, y).
    #[arg(
        long,
        default_value_t = 10.0,
        allow_negative_numbers = true,
        help_heading = "Distortion and noise"
    )]
    pub plate_scale_ppm_per_c: f64,

    /// Focal-plane shift with CCD temperature, `X,Y` px per degC away from its mean.
    #[arg(
        long,
        default_value = "0.004,-0.003",
        allow_hyphen_values = true,
        help_heading = "Distortion and noise"
    )]
    pub ccd_shift_px_per_c: String,

    /// Mean CCD temperature, degC.
    #[arg(long, default_value_t = -5.0, allow_negative_numbers = true, help_heading = "Distortion and noise")]
    pub ccd_temp_c: f64,

    /// Orbital swing of the CCD temperature (amplitude), degC.
    #[arg(long, default_value_t = 2.0, help_heading = "Distortion and noise")]
    pub ccd_temp_amp_c: f64,

    /// Mean optics temperature, degC.
    #[arg(
        long,
        default_value_t = 20.0,
        allow_negative_numbers = true,
        help_heading = "Distortion and noise"
    )]
    pub optics_temp_c: f64,

    /// Orbital swing of the optics temperature (amplitude), degC.
    #[arg(long, default_value_t = 4.0, help_heading = "Distortion and noise")]
    pub optics_temp_amp_c: f64,

    /// Orbital period of the thermal cycle, s.
    #[arg(long, default_value_t = 5400.0, help_heading = "Distortion and noise")]
    pub orbit_period_s: f64,

    /// Lag of the optics temperature behind the CCD temperature, s.
    #[arg(long, default_value_t = 600.0, help_heading = "Distortion and noise")]
    pub optics_lag_s: f64,

    /// Centroid noise (NEA) per axis, 1 sigma, px, for a star of --nea-ref-mag; it scales as
    /// 10^(0.2 (V - ref)) (photon noise). 0 = no noise.
    #[arg(long, default_value_t = 0.05, help_heading = "Distortion and noise")]
    pub nea_px: f64,

    /// Magnitude at which the NEA is --nea-px.
    #[arg(
        long,
        default_value_t = 5.0,
        allow_negative_numbers = true,
        help_heading = "Distortion and noise"
    )]
    pub nea_ref_mag: f64,

    /// High-frequency pixel-phase (S-curve) error amplitude, px: A sin(2 pi phase) per axis.
    #[arg(long, default_value_t = 0.0, help_heading = "Distortion and noise")]
    pub s_curve_px: f64,

    /// Noise of the reported instrument magnitude, 1 sigma, mag.
    #[arg(long, default_value_t = 0.03, help_heading = "Distortion and noise")]
    pub mag_noise: f64,

    /// How the tracker computes the attitude it reports: `solve` (default) = a Wahba solution
    /// on the stars it reports (its distorted, noisy centroids, weighted by their NEA), as a
    /// real tracker's own solution is, so it carries the distortion; `truth-noise` = the true
    /// attitude plus white noise of --attitude-noise-arcsec (the old, optimistic behaviour).
    #[arg(
        long,
        default_value = "solve",
        value_name = "solve|truth-noise",
        help_heading = "Distortion and noise"
    )]
    pub tracker_attitude: String,

    /// Noise on the tracker's own attitude, 1 sigma cross-boresight, arcsec; roll noise is 8
    /// times larger. With --tracker-attitude solve it is extra noise added on top of the
    /// solution (e.g. the tracker's filter or quantisation; default 0: the solution's own error
    /// comes from the centroids). With truth-noise it is the whole error (default 5).
    #[arg(long, value_name = "ARCSEC", help_heading = "Distortion and noise")]
    pub attitude_noise_arcsec: Option<f64>,

    /// Do not include the tracker's own attitude solution in the telemetry.
    #[arg(long, help_heading = "Distortion and noise")]
    pub no_tracker_attitude: bool,

    /// Truth CSV output: one row per star per exposure, columns of protocols/csv-formats.md §5
    /// followed by hip_reported, vmag, mag_reported, q_body_icrs_*, fault, delivered.
    #[arg(long, value_name = "PATH", help_heading = "Distortion and noise")]
    pub truth: Option<PathBuf>,

    // ---------------------------------------------------------------- faults
    /// Probability per transmitted byte (per CAN data byte) of one flipped bit.
    #[arg(long, default_value_t = 0.0, help_heading = "Faults")]
    pub corrupt_rate: f64,

    /// Probability per exposure that its frame is not sent.
    #[arg(long, default_value_t = 0.0, help_heading = "Faults")]
    pub drop_rate: f64,

    /// Probability per exposure of a burst of random bytes (random CAN frames) before it.
    #[arg(long, default_value_t = 0.0, help_heading = "Faults")]
    pub garbage_rate: f64,

    /// Longest garbage burst, bytes (CAN: frames).
    #[arg(long, default_value_t = 64, help_heading = "Faults")]
    pub garbage_max: usize,

    /// Probability per exposure that its frame is cut short at a random point.
    #[arg(long, default_value_t = 0.0, help_heading = "Faults")]
    pub truncate_rate: f64,

    /// Probability per star of a wrong HIP id (a random other catalogue star).
    #[arg(long, default_value_t = 0.0, help_heading = "Faults")]
    pub misid_rate: f64,

    /// Report every star with the id of the star N places later in the exposure's own list
    /// (wrapping): a whole field misidentified with ids of stars that are in view. 0 = off.
    #[arg(long, value_name = "N", default_value_t = 0, help_heading = "Faults")]
    pub id_shift: usize,

    /// Send every centroid with its x_px sign flipped (a mirrored field: ids right, geometry
    /// reflected). The truth CSV keeps the true, unflipped positions.
    #[arg(long, help_heading = "Faults")]
    pub mirror_x: bool,

    /// Close the port every S seconds of wall-clock time and open a new one (a new pty; --link
    /// is re-pointed) after --reopen-gap.
    #[arg(long, value_name = "S", help_heading = "Faults")]
    pub reopen_every: Option<f64>,

    /// How long the port stays closed on a reopen fault, s.
    #[arg(long, default_value_t = 0.5, help_heading = "Faults")]
    pub reopen_gap: f64,
}

/// What the byte stream carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WireProtocol {
    /// ICD-UART frames.
    Uart,
    /// slcan lines of ICD-CAN frames.
    Slcan,
}

/// A serial endpoint: a new pseudo-terminal or an existing device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SerialTarget {
    /// A pty pair created by the emulator.
    Pty,
    /// A device node to open.
    Device(PathBuf),
}

/// Attitude profile of the body.
#[derive(Debug, Clone, PartialEq)]
pub enum ProfileKind {
    /// Inertial hold with white jitter of this sigma, rad.
    Hold { jitter_rad: f64 },
    /// Constant rate about an STU-frame axis: `rate_stu` is the angular velocity, rad/s.
    Slew { rate_stu: Vector3<f64> },
    /// Scripted body quaternions.
    Script(PathBuf),
    /// A uniformly random attitude per exposure.
    Random,
}

/// Where the truth distortion comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum DistortionSource {
    /// No base distortion (temperature terms and S-curve may still apply).
    None,
    /// A built-in shape with a worst-case amplitude, px.
    Shape(Shape, f64),
    /// A grid CSV.
    Grid(PathBuf),
}

/// Fault rates (see the Faults options).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultConfig {
    pub corrupt_rate: f64,
    pub drop_rate: f64,
    pub garbage_rate: f64,
    pub garbage_max: usize,
    pub truncate_rate: f64,
    pub misid_rate: f64,
    pub id_shift: usize,
    pub mirror_x: bool,
    pub reopen_every_s: Option<f64>,
    pub reopen_gap_s: f64,
}

/// Truth-model parameters (see the Distortion and noise options).
#[derive(Debug, Clone, PartialEq)]
pub struct TruthConfig {
    pub distortion: DistortionSource,
    pub plate_scale_per_c: f64,
    pub ccd_shift_px_per_c: [f64; 2],
    pub ccd_temp_c: f64,
    pub ccd_temp_amp_c: f64,
    pub optics_temp_c: f64,
    pub optics_temp_amp_c: f64,
    pub orbit_period_s: f64,
    pub optics_lag_s: f64,
    pub nea_px: f64,
    pub nea_ref_mag: f64,
    pub s_curve_px: f64,
    pub mag_noise: f64,
    /// The tracker's own attitude in the telemetry; `None` when it reports none.
    pub tracker_attitude: Option<TrackerAttitudeModel>,
}

/// How the emulated tracker's own attitude is made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TrackerAttitudeModel {
    /// A Wahba solution on the reported centroids, plus optional extra white noise (rad,
    /// cross-boresight 1 sigma).
    Solve { extra_noise_rad: f64 },
    /// The true attitude plus white noise (rad, cross-boresight 1 sigma).
    TruthPlusNoise { noise_rad: f64 },
}

/// Scene parameters (see the Scene options).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig {
    pub detector: Detector,
    pub profile: ProfileKind,
    pub ra_rad: f64,
    pub dec_rad: f64,
    pub roll_rad: f64,
    pub mount_rad: Vector3<f64>,
    pub misalign_rad: Vector3<f64>,
    pub vmag_max: f64,
    pub paper_stars: Option<usize>,
    pub epoch_jyear: f64,
    /// `--obscured-corner-px` and `--obscured-keep`: `(corner size px, report probability)`,
    /// `None` when off.
    pub obscured_corner: Option<(f64, f64)>,
}

/// A validated configuration: everything [`crate::emulator::run`] needs.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub uart: Option<SerialTarget>,
    pub slcan: Option<SerialTarget>,
    pub can: Option<String>,
    pub out_file: Option<PathBuf>,
    /// Byte format of the stream (live serial link and out-file).
    pub protocol: WireProtocol,
    pub link: Option<PathBuf>,
    pub baud: u32,
    pub ref_udp: Option<SocketAddr>,
    pub ref_nominal: bool,
    /// Wall-clock period between exposures, s; 0 = as fast as possible.
    pub wall_period_s: f64,
    /// Simulated time between exposures, s.
    pub exposure_interval_s: f64,
    pub max_exposures: Option<u64>,
    pub seed: u64,
    pub scene: SceneConfig,
    pub truth: TruthConfig,
    pub truth_csv: Option<PathBuf>,
    pub faults: FaultConfig,
}

fn invalid(option: &'static str, value: impl std::fmt::Display, reason: &str) -> SimError {
    SimError::InvalidOption {
        option,
        value: value.to_string(),
        reason: reason.to_string(),
    }
}

/// Parse `A,B,C` into three finite numbers.
pub fn parse_vec3(option: &'static str, text: &str) -> Result<Vector3<f64>, SimError> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let values: Option<Vec<f64>> = parts
        .iter()
        .map(|p| p.parse::<f64>().ok().filter(|v| v.is_finite()))
        .collect();
    match values.as_deref() {
        Some(&[a, b, c]) => Ok(Vector3::new(a, b, c)),
        _ => Err(invalid(option, text, "expected three numbers A,B,C")),
    }
}

fn parse_target(text: &str) -> SerialTarget {
    if text == "pty" {
        SerialTarget::Pty
    } else {
        SerialTarget::Device(PathBuf::from(text))
    }
}

fn check_rate(option: &'static str, p: f64) -> Result<f64, SimError> {
    if (0.0..=1.0).contains(&p) {
        Ok(p)
    } else {
        Err(invalid(option, p, "a probability must lie in [0, 1]"))
    }
}

fn check_finite(option: &'static str, v: f64) -> Result<f64, SimError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(option, v, "must be a finite number"))
    }
}

fn check_nonneg(option: &'static str, v: f64) -> Result<f64, SimError> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(invalid(option, v, "must be a finite number >= 0"))
    }
}

/// `PORT` or `HOST:PORT` (host defaults to 127.0.0.1).
pub fn parse_udp_addr(text: &str) -> Result<SocketAddr, SimError> {
    if let Ok(port) = text.parse::<u16>() {
        return Ok(SocketAddr::V4(SocketAddrV4::new(
            std::net::Ipv4Addr::LOCALHOST,
            port,
        )));
    }
    text.parse::<SocketAddr>().map_err(|_| {
        invalid(
            "--ref-udp",
            text,
            "expected PORT or HOST:PORT, e.g. 127.0.0.1:7100",
        )
    })
}

impl Args {
    /// The tracker-attitude model from --tracker-attitude, --attitude-noise-arcsec and
    /// --no-tracker-attitude.
    fn tracker_attitude_model(&self) -> Result<Option<TrackerAttitudeModel>, SimError> {
        let noise = |default: f64| -> Result<f64, SimError> {
            let arcsec = check_nonneg(
                "--attitude-noise-arcsec",
                self.attitude_noise_arcsec.unwrap_or(default),
            )?;
            Ok(arcsec.to_radians() / 3600.0)
        };
        let model = match self.tracker_attitude.as_str() {
            "solve" => TrackerAttitudeModel::Solve {
                extra_noise_rad: noise(0.0)?,
            },
            "truth-noise" => TrackerAttitudeModel::TruthPlusNoise {
                noise_rad: noise(5.0)?,
            },
            other => {
                return Err(invalid(
                    "--tracker-attitude",
                    other,
                    "expected solve or truth-noise",
                ))
            }
        };
        Ok((!self.no_tracker_attitude).then_some(model))
    }

    /// Check every value and resolve dependent defaults.
    pub fn into_config(self) -> Result<Config, SimError> {
        let tracker_attitude = self.tracker_attitude_model()?;
        let detector = Detector::new(self.pixels, self.fov_deg)
            .map_err(|e| invalid("--pixels/--fov-deg", self.pixels, &e.to_string()))?;
        if self.pixels > 2040 {
            // The wire holds centroids within +-1024 px (ICD-TM §3.1).
            return Err(invalid(
                "--pixels",
                self.pixels,
                "at most 2040 (the wire holds +-1024 px)",
            ));
        }
        let protocol = self.wire_protocol()?;
        let uart = self.uart.as_deref().map(parse_target);
        let slcan = self.slcan.as_deref().map(parse_target);
        if self.link.is_some()
            && uart != Some(SerialTarget::Pty)
            && slcan != Some(SerialTarget::Pty)
        {
            return Err(invalid(
                "--link",
                "given",
                "--link needs --uart pty or --slcan pty",
            ));
        }
        if self.baud == 0 {
            return Err(invalid("--baud", self.baud, "must be positive"));
        }
        let ref_udp = self.ref_udp.as_deref().map(parse_udp_addr).transpose()?;
        let ref_nominal = match self.ref_attitude.as_str() {
            "true" => false,
            "nominal" => true,
            other => return Err(invalid("--ref-attitude", other, "expected true or nominal")),
        };
        let pace = self.pace()?;
        let profile = self.profile()?;
        if let Some(n) = self.paper_stars {
            if n == 0 || n > stu_protocols::telemetry::MAX_STARS {
                return Err(invalid("--paper-stars", n, "must lie in 1..=64"));
            }
        }
        let truth = self.truth_config(tracker_attitude)?;
        let scene = self.scene_config(detector, profile)?;
        let faults = self.fault_config()?;
        Ok(Config {
            uart,
            slcan,
            can: self.can,
            out_file: self.out_file,
            protocol,
            link: self.link,
            baud: self.baud,
            ref_udp,
            ref_nominal,
            wall_period_s: pace.wall_period_s,
            exposure_interval_s: pace.exposure_interval_s,
            max_exposures: pace.max_exposures,
            seed: self.seed,
            scene,
            truth,
            truth_csv: self.truth,
            faults,
        })
    }

    /// The protocol on the wire: at most one live transport, something to send to, and
    /// `--out-protocol` agreeing with the live transport's (UART when neither says).
    fn wire_protocol(&self) -> Result<WireProtocol, SimError> {
        let live_count = [
            self.uart.is_some(),
            self.slcan.is_some(),
            self.can.is_some(),
        ]
        .iter()
        .filter(|&&b| b)
        .count();
        if live_count > 1 {
            return Err(invalid(
                "--uart/--slcan/--can",
                "several",
                "give at most one live transport (add --out-file to record the stream)",
            ));
        }
        if live_count == 0 && self.out_file.is_none() && self.truth.is_none() {
            return Err(invalid(
                "--uart/--slcan/--can/--out-file",
                "none",
                "nothing to send to: give a transport (e.g. --uart pty) or --truth",
            ));
        }
        let out_protocol = match self.out_protocol.as_deref() {
            None => None,
            Some("uart") => Some(WireProtocol::Uart),
            Some("slcan") => Some(WireProtocol::Slcan),
            Some(other) => return Err(invalid("--out-protocol", other, "expected uart or slcan")),
        };
        let live_protocol = if self.uart.is_some() {
            Some(WireProtocol::Uart)
        } else if self.slcan.is_some() || self.can.is_some() {
            Some(WireProtocol::Slcan)
        } else {
            None
        };
        if let (Some(a), Some(b)) = (live_protocol, out_protocol) {
            if a != b {
                return Err(invalid(
                    "--out-protocol",
                    format!("{b:?}"),
                    "must match the live transport's protocol",
                ));
            }
        }
        Ok(live_protocol.or(out_protocol).unwrap_or(WireProtocol::Uart))
    }

    /// The wall-clock pace, the exposure interval and how many exposures to send, from
    /// `--rate`, `--exposure-interval`, `--exposures` and `--duration`.
    fn pace(&self) -> Result<Pace, SimError> {
        let rate = check_nonneg("--rate", self.rate)?;
        let wall_period_s = if rate > 0.0 { 1.0 / rate } else { 0.0 };
        let exposure_interval_s = match self.exposure_interval {
            Some(v) if v.is_finite() && v > 0.0 => v,
            Some(v) => return Err(invalid("--exposure-interval", v, "must be > 0")),
            None if rate > 0.0 => 1.0 / rate,
            None => 0.1,
        };
        let by_duration = match self.duration {
            Some(d) if d.is_finite() && d >= 0.0 => {
                Some((d / exposure_interval_s - 1e-9).ceil().max(0.0) as u64)
            }
            Some(d) => return Err(invalid("--duration", d, "must be >= 0")),
            None => None,
        };
        let max_exposures = match (self.exposures, by_duration) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        Ok(Pace {
            wall_period_s,
            exposure_interval_s,
            max_exposures,
        })
    }

    /// The attitude profile `--profile` names, with its own options.
    fn profile(&self) -> Result<ProfileKind, SimError> {
        Ok(match self.profile.as_str() {
            "hold" => ProfileKind::Hold {
                jitter_rad: check_nonneg("--jitter-arcsec", self.jitter_arcsec)?.to_radians()
                    / 3600.0,
            },
            "slew" => {
                let axis = parse_vec3("--slew-axis", &self.slew_axis)?;
                if axis.norm() < 1e-12 {
                    return Err(invalid(
                        "--slew-axis",
                        &self.slew_axis,
                        "axis must be non-zero",
                    ));
                }
                let rate = check_finite("--slew-rate", self.slew_rate)?.to_radians();
                ProfileKind::Slew {
                    rate_stu: axis.normalize() * rate,
                }
            }
            "script" => match &self.script {
                Some(p) => ProfileKind::Script(p.clone()),
                None => return Err(invalid("--profile", "script", "needs --script PATH")),
            },
            "random" => ProfileKind::Random,
            other => {
                return Err(invalid(
                    "--profile",
                    other,
                    "expected slew, hold, script or random",
                ))
            }
        })
    }

    /// The truth model: the distortion, its thermal terms, the noise, and the tracker's own
    /// attitude.
    fn truth_config(
        &self,
        tracker_attitude: Option<TrackerAttitudeModel>,
    ) -> Result<TruthConfig, SimError> {
        let distortion = match &self.distortion_grid {
            Some(p) => DistortionSource::Grid(p.clone()),
            None if self.distortion == "none" => DistortionSource::None,
            None => match Shape::parse(&self.distortion) {
                Some(s) => {
                    DistortionSource::Shape(s, check_nonneg("--amplitude-px", self.amplitude_px)?)
                }
                None => {
                    return Err(invalid(
                        "--distortion",
                        &self.distortion,
                        "expected paper, radial, legendre[:SEED] or none (or --distortion-grid)",
                    ))
                }
            },
        };
        let shift = parse_vec3(
            "--ccd-shift-px-per-c",
            &format!("{},0", self.ccd_shift_px_per_c),
        )
        .map_err(|_| {
            invalid(
                "--ccd-shift-px-per-c",
                &self.ccd_shift_px_per_c,
                "expected X,Y",
            )
        })?;
        let period = check_nonneg("--orbit-period-s", self.orbit_period_s)?;
        if period == 0.0 {
            return Err(invalid("--orbit-period-s", period, "must be > 0"));
        }
        Ok(TruthConfig {
            distortion,
            plate_scale_per_c: check_finite("--plate-scale-ppm-per-c", self.plate_scale_ppm_per_c)?
                * 1e-6,
            ccd_shift_px_per_c: [shift.x, shift.y],
            ccd_temp_c: check_finite("--ccd-temp-c", self.ccd_temp_c)?,
            ccd_temp_amp_c: check_nonneg("--ccd-temp-amp-c", self.ccd_temp_amp_c)?,
            optics_temp_c: check_finite("--optics-temp-c", self.optics_temp_c)?,
            optics_temp_amp_c: check_nonneg("--optics-temp-amp-c", self.optics_temp_amp_c)?,
            orbit_period_s: period,
            optics_lag_s: check_finite("--optics-lag-s", self.optics_lag_s)?,
            nea_px: check_nonneg("--nea-px", self.nea_px)?,
            nea_ref_mag: check_finite("--nea-ref-mag", self.nea_ref_mag)?,
            s_curve_px: check_nonneg("--s-curve-px", self.s_curve_px)?,
            mag_noise: check_nonneg("--mag-noise", self.mag_noise)?,
            tracker_attitude,
        })
    }

    /// The scene: the detector, the attitude profile and pointing, the mounting, the stars
    /// shown and the obscured corner.
    fn scene_config(
        &self,
        detector: Detector,
        profile: ProfileKind,
    ) -> Result<SceneConfig, SimError> {
        Ok(SceneConfig {
            detector,
            profile,
            ra_rad: check_finite("--ra", self.ra)?.to_radians(),
            dec_rad: check_finite("--dec", self.dec)?.to_radians(),
            roll_rad: check_finite("--roll", self.roll)?.to_radians(),
            mount_rad: parse_vec3("--mount-deg", &self.mount_deg)?.map(f64::to_radians),
            misalign_rad: parse_vec3("--misalign-arcsec", &self.misalign_arcsec)?
                .map(|a| a.to_radians() / 3600.0),
            vmag_max: check_finite("--vmag-max", self.vmag_max)?,
            paper_stars: self.paper_stars,
            epoch_jyear: check_finite("--epoch", self.epoch)?,
            obscured_corner: {
                let size = check_nonneg("--obscured-corner-px", self.obscured_corner_px)?;
                let keep = check_rate("--obscured-keep", self.obscured_keep)?;
                (size > 0.0).then_some((size, keep))
            },
        })
    }

    /// The faults injected into the stream.
    fn fault_config(&self) -> Result<FaultConfig, SimError> {
        Ok(FaultConfig {
            corrupt_rate: check_rate("--corrupt-rate", self.corrupt_rate)?,
            drop_rate: check_rate("--drop-rate", self.drop_rate)?,
            garbage_rate: check_rate("--garbage-rate", self.garbage_rate)?,
            garbage_max: self.garbage_max.max(1),
            truncate_rate: check_rate("--truncate-rate", self.truncate_rate)?,
            misid_rate: check_rate("--misid-rate", self.misid_rate)?,
            id_shift: self.id_shift,
            mirror_x: self.mirror_x,
            reopen_every_s: match self.reopen_every {
                Some(v) if v.is_finite() && v > 0.0 => Some(v),
                Some(v) => return Err(invalid("--reopen-every", v, "must be > 0")),
                None => None,
            },
            reopen_gap_s: check_nonneg("--reopen-gap", self.reopen_gap)?,
        })
    }
}

/// The pace of a run: wall-clock period between exposures (0: as fast as possible), the
/// exposure interval in tracker time, and the exposures to send (`None`: until stopped).
struct Pace {
    wall_period_s: f64,
    exposure_interval_s: f64,
    max_exposures: Option<u64>,
}
