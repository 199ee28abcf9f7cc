//! The emulator loop: per exposure, scene -> truth measurement -> telemetry -> faults -> links,
//! plus the truth CSV and the reference feed; in between, the links are serviced (slcan
//! commands answered, peers noticed) until the next exposure is due.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use nalgebra::{UnitQuaternion, Vector3};
use stu_hil::measurement::attitude::{solve_validated, Gate, Observation};
use stu_hil::measurement::catalog::{Catalog, StarInView};
use stu_hil::measurement::covariates::Covariates;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::geometry::{quat_to_wxyz, unproject};
use stu_hil::support::rng::SimRng;
use stu_protocols::can::{self, CanFrame};
use stu_protocols::telemetry::{Exposure, Star, TrackerAttitude};
use stu_protocols::uart;

use crate::cli::{Config, SerialTarget, TrackerAttitudeModel, WireProtocol};
use crate::error::SimError;
use crate::faults::{Faults, FrameFaults};
use crate::reference::ReferenceFeed;
use crate::scene::{Pointing, Scene};
use crate::slcan_adapter::{encode_lines, AdapterEmulation};
use crate::transport::{ByteLink, CanLink, DeviceLink, OutFile, PtyLink};
use crate::truth::{Temperatures, TruthField};
use crate::truth_csv::{TruthCsv, TruthExposure, TruthRow};

/// Fewest stars for which the tracker flags its own attitude solution valid.
const MIN_STARS_VALID: usize = 3;
/// The tracker's own residual gate, in sigmas of each star's NEA: wide enough that an unlearned
/// 0.1 px distortion on a bright star (NEA 0.0125 px) is kept, while a misidentified star
/// (pixels off) is not. A tracker that knows nothing of its own distortion cannot apply the
/// daemon's residual test (ICD-OUT §3.1): no chi-square test (alpha at its floor), no
/// conditioning or kept-fraction bound; outlier removal and at least 3 stars are its validity.
const OWN_GATE: Gate = Gate {
    sigma_multiple: 20.0,
    min_stars: MIN_STARS_VALID,
    alpha: 1e-300,
    max_sigma_rad: f64::INFINITY,
    min_kept_fraction: 0.0,
};
/// Smallest NEA the tracker assumes in its weights, px.
const MIN_OWN_NEA_PX: f64 = 0.01;
/// Roll noise of the tracker's solution relative to its cross-boresight noise.
const ROLL_NOISE_FACTOR: f64 = 8.0;
/// How long a pty stays open after the last exposure while its reader is still there.
const END_LINGER: Duration = Duration::from_millis(500);

/// What a run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Summary {
    /// Exposures simulated.
    pub exposures: u64,
    /// Exposures written to the live link (or the out-file when it is the only one).
    pub delivered: u64,
}

/// The serial link and, for slcan, the adapter in front of it.
struct Serial {
    link: Box<dyn ByteLink>,
    pty: bool,
    adapter: Option<AdapterEmulation>,
    input: Vec<u8>,
    reply: Vec<u8>,
}

impl Serial {
    fn open(target: &SerialTarget, label: &'static str, config: &Config) -> Result<Self, SimError> {
        let (link, pty): (Box<dyn ByteLink>, bool) = match target {
            SerialTarget::Pty => (Box::new(PtyLink::open(label, config.link.clone())?), true),
            SerialTarget::Device(p) => (
                Box::new(DeviceLink::open(label, p.clone(), config.baud)?),
                false,
            ),
        };
        Ok(Self {
            link,
            pty,
            adapter: (label == "slcan").then(AdapterEmulation::new),
            input: Vec::new(),
            reply: Vec::new(),
        })
    }

    /// Wait up to `timeout` for host bytes and answer slcan commands.
    fn service(&mut self, timeout: Duration) {
        self.input.clear();
        self.link.receive(timeout, &mut self.input);
        if let Some(a) = &mut self.adapter {
            if !self.input.is_empty() {
                self.reply.clear();
                a.push(&self.input, &mut self.reply);
                if !self.reply.is_empty() {
                    self.link.send(&self.reply);
                }
            }
        } else {
            // A UART tracker ignores what the host sends (no command set is emulated).
        }
    }
}

/// Everything the loop writes to.
struct Links {
    serial: Option<Serial>,
    can: Option<CanLink>,
    out: Option<OutFile>,
    reference: Option<ReferenceFeed>,
    truth: Option<TruthCsv>,
}

impl Links {
    fn service_until(&mut self, deadline: Instant, stop: &AtomicBool) {
        loop {
            let now = Instant::now();
            let left = deadline.saturating_duration_since(now);
            if let Some(s) = &mut self.serial {
                s.service(left);
            } else if !left.is_zero() {
                std::thread::sleep(left.min(Duration::from_millis(20)));
            }
            if left.is_zero() || stop.load(Ordering::SeqCst) || Instant::now() >= deadline {
                return;
            }
        }
    }

    fn close_for_fault(&mut self) {
        if let Some(s) = &mut self.serial {
            s.link.close();
        }
        if let Some(c) = &mut self.can {
            c.close();
        }
    }

    fn reopen_after_fault(&mut self) -> Result<(), SimError> {
        if let Some(s) = &mut self.serial {
            s.link.reopen()?;
            if s.adapter.is_some() && s.pty {
                // A new pty is a newly plugged adapter: closed, no bit rate.
                s.adapter = Some(AdapterEmulation::new());
            }
        }
        if let Some(c) = &mut self.can {
            c.reopen();
        }
        Ok(())
    }
}

/// The small random rotation of the tracker's own solution (STU axes).
fn attitude_error(rng: &mut SimRng, sigma: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(Vector3::new(
        sigma * rng.normal(),
        sigma * rng.normal(),
        ROLL_NOISE_FACTOR * sigma * rng.normal(),
    ))
}

/// The tracker's own attitude, as a real tracker computes it: Wahba on the stars it reports
/// (the ids on the wire, their distorted and noisy centroids), each weighted by its NEA, with
/// residual gating of misidentified stars. Valid with at least [`MIN_STARS_VALID`] stars kept.
fn own_solution(
    catalog: &Catalog,
    stars: &[Star],
    epoch_jyear: f64,
    detector: &Detector,
    truth: &TruthField,
) -> Option<UnitQuaternion<f64>> {
    let f = detector.focal_px();
    let observations: Vec<Observation> = stars
        .iter()
        .filter_map(|s| {
            let entry = catalog.get(s.hip)?;
            Some(Observation {
                stu: unproject(s.x_px / f, s.y_px / f),
                icrs: entry.unit_vector_at(epoch_jyear),
                sigma_rad: truth.nea_px(s.mag).max(MIN_OWN_NEA_PX) / f,
            })
        })
        .collect();
    let verdict = solve_validated(&observations, &OWN_GATE);
    if !verdict.is_valid() {
        return None;
    }
    verdict
        .solution
        .filter(|solution| solution.stars_used() >= MIN_STARS_VALID)
        .map(|solution| solution.q_stu_icrs)
}

/// Run until the configured number of exposures, or until `stop` is raised.
pub fn run(config: Config, stop: &AtomicBool) -> Result<Summary, SimError> {
    let mut emulator = Emulator::new(&config)?;
    let start = Instant::now();
    emulator.last_open = start;
    let mut summary = Summary::default();
    let mut k: u64 = 0;
    while config.max_exposures.is_none_or(|n| k < n) && !stop.load(Ordering::SeqCst) {
        if config.wall_period_s > 0.0 {
            let due = start + Duration::from_secs_f64(k as f64 * config.wall_period_s);
            emulator.links.service_until(due, stop);
        } else if let Some(s) = &mut emulator.links.serial {
            s.service(Duration::ZERO);
        }
        if stop.load(Ordering::SeqCst) {
            break;
        }
        emulator.port_closed_fault()?;
        let delivered = emulator.exposure(k)?;
        summary.exposures += 1;
        summary.delivered += u64::from(delivered);
        k += 1;
    }
    emulator.finish();
    Ok(summary)
}

/// The emulator's state between exposures: the scene, the truth model, the faults and their
/// random streams, the links, and the buffers every exposure is encoded into.
struct Emulator<'a> {
    config: &'a Config,
    detector: Detector,
    scene: Scene,
    truth: TruthField,
    faults: Faults,
    /// Centroid and magnitude noise.
    noise: SimRng,
    /// The tracker's own attitude noise.
    att_noise: SimRng,
    links: Links,
    /// Whether a live transport (serial or CAN) is open, beside any out-file.
    live: bool,
    /// When the links were last (re)opened, for the port-closed fault.
    last_open: Instant,
    /// When the links closed by the port-closed fault reopen.
    reopen_at: Option<Instant>,
    frame: Vec<u8>,
    wire: Vec<u8>,
    can_wire: Vec<CanFrame>,
}

impl<'a> Emulator<'a> {
    /// Load the catalogue, build the scene, truth and faults, and open every link configured.
    fn new(config: &'a Config) -> Result<Self, SimError> {
        let catalog = Catalog::hipparcos()?;
        let detector = config.scene.detector;
        let scene = Scene::new(catalog, config.scene.clone(), config.seed)?;
        let truth = TruthField::new(&config.truth, &detector)?;
        let faults = Faults::new(config.faults.clone(), config.seed);
        let noise = SimRng::substream(config.seed, 0x401E);
        let att_noise = SimRng::substream(config.seed, 0xA7A7);
        let serial = match (&config.uart, &config.slcan) {
            (Some(t), _) => Some(Serial::open(t, "uart", config)?),
            (None, Some(t)) => Some(Serial::open(t, "slcan", config)?),
            (None, None) => None,
        };
        let links = Links {
            serial,
            can: config.can.as_deref().map(CanLink::open).transpose()?,
            out: config
                .out_file
                .as_deref()
                .map(OutFile::create)
                .transpose()?,
            reference: config.ref_udp.map(ReferenceFeed::new).transpose()?,
            truth: config
                .truth_csv
                .as_deref()
                .map(TruthCsv::create)
                .transpose()?,
        };
        let live = links.serial.is_some() || links.can.is_some();
        Ok(Self {
            config,
            detector,
            scene,
            truth,
            faults,
            noise,
            att_noise,
            links,
            live,
            last_open: Instant::now(),
            reopen_at: None,
            frame: Vec::new(),
            wire: Vec::new(),
            can_wire: Vec::new(),
        })
    }

    /// The port-closed fault: close the links every `reopen_every_s`, reopen them
    /// `reopen_gap_s` later.
    fn port_closed_fault(&mut self) -> Result<(), SimError> {
        let now = Instant::now();
        if let Some(at) = self.reopen_at {
            if now >= at {
                self.links.reopen_after_fault()?;
                self.reopen_at = None;
                self.last_open = now;
            }
        } else if let Some(every) = self.config.faults.reopen_every_s {
            if now.duration_since(self.last_open).as_secs_f64() >= every {
                self.links.close_for_fault();
                self.reopen_at =
                    Some(now + Duration::from_secs_f64(self.config.faults.reopen_gap_s));
            }
        }
        Ok(())
    }

    /// Exposure `k`: scene and truth, telemetry encoded and sent through the faults, then the
    /// reference feed and the truth CSV. Returns whether it is delivered.
    fn exposure(&mut self, k: u64) -> Result<bool, SimError> {
        let t_s = k as f64 * self.config.exposure_interval_s;
        let counter = k as u32; // the wire counter wraps (ICD-TM §3)
        let time_us = (t_s * 1e6).round() as u64;
        let (pointing, in_view) = self.scene.exposure(t_s);
        let temps = self.truth.temperatures(t_s);
        let (stars, rows) = self.measure(&in_view, &temps);
        let attitude = self.tracker_attitude(&pointing, &stars, t_s);
        let exposure = Exposure {
            counter,
            time_us,
            ccd_temp_c: temps.ccd_c,
            optics_temp_c: temps.optics_c,
            attitude,
            stars,
        };
        let (ff, delivered) = self.send(&exposure)?;
        if let Some(r) = &mut self.links.reference {
            let q = if self.config.ref_nominal {
                pointing.q_stu_nominal
            } else {
                pointing.q_stu_icrs
            };
            r.send(counter, time_us, quat_to_wxyz(&q));
        }
        if let Some(t) = &mut self.links.truth {
            let e = TruthExposure {
                counter,
                time_us,
                ccd_temp_c: temps.ccd_c,
                optics_temp_c: temps.optics_c,
                q_stu_icrs: quat_to_wxyz(&pointing.q_stu_icrs),
                q_body_icrs: quat_to_wxyz(&pointing.q_body_icrs),
                fault: ff.label(),
                delivered,
            };
            t.write(&e, &rows);
        }
        Ok(delivered)
    }

    /// The stars in view measured through the truth model (distortion, noise, a misidentified
    /// id now and then, the field faults): the stars reported, and the truth rows with them.
    fn measure(
        &mut self,
        in_view: &[StarInView],
        temps: &Temperatures,
    ) -> (Vec<Star>, Vec<TruthRow>) {
        let mut rows = Vec::with_capacity(in_view.len());
        let mut stars = Vec::with_capacity(in_view.len());
        for s in in_view {
            let p = Covariates {
                b_v: s.star.b_v,
                ccd_temp_c: temps.ccd_c,
                optics_temp_c: temps.optics_c,
            };
            let (dist, meas) = self
                .truth
                .measure(s.x_px, s.y_px, s.star.vmag, &p, &mut self.noise);
            let mag = s.star.vmag + self.truth.mag_noise() * self.noise.normal();
            let catalog = self.scene.catalog();
            let hip_reported = self
                .faults
                .misidentify(catalog.len())
                .and_then(|i| catalog.stars().get(i))
                .map(|c| c.hip)
                .filter(|&h| h != s.star.hip)
                .unwrap_or(s.star.hip);
            stars.push(Star {
                hip: hip_reported,
                x_px: meas[0],
                y_px: meas[1],
                mag,
            });
            rows.push(TruthRow {
                hip: s.star.hip,
                hip_reported,
                vmag: s.star.vmag,
                b_v: s.star.b_v,
                true_px: [s.x_px, s.y_px],
                dist_px: dist,
                meas_px: meas,
                mag_reported: mag,
            });
        }
        self.faults.apply_field(&mut stars);
        for (row, star) in rows.iter_mut().zip(&stars) {
            row.hip_reported = star.hip;
        }
        (stars, rows)
    }

    /// The tracker's own attitude, as the truth model has it: none, the truth plus noise, or
    /// solved from the stars reported.
    fn tracker_attitude(
        &mut self,
        pointing: &Pointing,
        stars: &[Star],
        t_s: f64,
    ) -> Option<TrackerAttitude> {
        match self.truth.tracker_attitude() {
            None => None,
            Some(TrackerAttitudeModel::TruthPlusNoise { noise_rad }) => Some(TrackerAttitude {
                q_stu_icrs: quat_to_wxyz(
                    &(attitude_error(&mut self.att_noise, noise_rad) * pointing.q_stu_icrs),
                ),
                valid: stars.len() >= MIN_STARS_VALID,
            }),
            Some(TrackerAttitudeModel::Solve { extra_noise_rad }) => {
                let epoch = self.scene.epoch_at(t_s);
                let own = own_solution(
                    self.scene.catalog(),
                    stars,
                    epoch,
                    &self.detector,
                    &self.truth,
                );
                Some(match own {
                    Some(q) => TrackerAttitude {
                        q_stu_icrs: quat_to_wxyz(
                            &(attitude_error(&mut self.att_noise, extra_noise_rad) * q),
                        ),
                        valid: true,
                    },
                    // No solution: the tracker reports its last word as invalid (identity).
                    None => TrackerAttitude {
                        q_stu_icrs: [1.0, 0.0, 0.0, 0.0],
                        valid: false,
                    },
                })
            }
        }
    }

    /// Encode the exposure, apply the frame faults and send it on the links (CAN, or the
    /// serial link and the out-file). Returns the faults applied and whether it is delivered.
    fn send(&mut self, exposure: &Exposure) -> Result<(FrameFaults, bool), SimError> {
        self.wire.clear();
        self.can_wire.clear();
        let counter = exposure.counter;
        let encode_err = |source| SimError::Encode { counter, source };
        let time_ms = exposure.time_us / 1000;
        if let Some(c) = &mut self.links.can {
            let frames = can::encode_exposure(exposure).map_err(encode_err)?;
            let ff = self.faults.apply_can(&frames, &mut self.can_wire);
            let sent = c.send(&self.can_wire);
            if let Some(o) = &mut self.links.out {
                encode_lines(&self.can_wire, None, &mut self.wire);
                o.write(&self.wire);
            }
            return Ok((ff, sent && !ff.dropped));
        }
        self.frame.clear();
        let mut adapter_open = true;
        match self.config.protocol {
            WireProtocol::Uart => {
                uart::encode_exposure(exposure, &mut self.frame).map_err(encode_err)?
            }
            WireProtocol::Slcan => {
                let frames = can::encode_exposure(exposure).map_err(encode_err)?;
                match self.links.serial.as_ref().and_then(|s| s.adapter.as_ref()) {
                    Some(a) => {
                        adapter_open = a.is_open();
                        a.encode_frames(&frames, time_ms, &mut self.frame);
                    }
                    None => encode_lines(&frames, None, &mut self.frame),
                }
            }
        }
        let ff = self.faults.apply_bytes(&self.frame, &mut self.wire);
        let mut sent = false;
        if let Some(s) = &mut self.links.serial {
            sent = adapter_open && !self.wire.is_empty() && s.link.send(&self.wire);
        }
        if let Some(o) = &mut self.links.out {
            let ok = self.wire.is_empty() || o.write(&self.wire);
            if !self.live {
                sent = ok;
            }
        }
        Ok((ff, sent && !ff.dropped))
    }

    /// End the run: a pty master that closes takes unread bytes with it, so a connected reader
    /// gets a moment to drain the last frames (it ends early when the reader closes); then
    /// every link is closed.
    fn finish(mut self) {
        if let Some(s) = &mut self.links.serial {
            let until = Instant::now() + END_LINGER;
            while s.pty && Instant::now() < until && s.link.peer_present() {
                s.service(Duration::from_millis(20));
            }
            s.link.finish();
        }
        drop(self.links);
    }
}
