//! Covariates chosen, not guessed: the scales of eq 16 and 22 (px per magnitude of
//! B-V, px per degree C of CCD and optics temperature) chosen by leave-one-out when set to
//! `auto`.
//!
//! The criterion is the exact GRNN's leave-one-out RMS (eq 20-21 without the sample's own term),
//! with sigma re-chosen jointly at every trial scale
//! ([`crate::estimators::grnn::sigma::cross_validate`] over the same sigma range as the fit). The
//! search is coordinate descent: for each `auto` covariate in turn, every value of a log grid is
//! tried with the others held, the best kept; sweeps repeat until one changes nothing (at most
//! [`MAX_SWEEPS`]). The grid is set by the data: 0 (the covariate left out) and the scales at which
//! the covariate's standard deviation spans [`SPREAD_GRID_PX`] pixels, plus the starting value. It
//! runs on a seeded random subsample of at most [`MAX_SEARCH_SAMPLES`] samples: a smaller sample
//! widens the best bandwidth in every input dimension alike, so the scales (ratios of covariate to
//! position units) carry over to the full set, whose own sigma the fit then chooses as usual.
//!
//! The chosen values persist in checkpoint section `CSCL` ([`ChosenScales::to_bytes`]).
//!
//! Live ([`LiveScaleSearch`]), the same search runs in the background on the daemon's reservoir
//! of learned samples, on one thread, every `model.cv_every_samples`. A changed scale takes
//! effect at once and loses nothing: the bounded model's accumulators are binned by covariate
//! *value* (its covariate axes are in degrees C and magnitudes), so they do not depend on the
//! scale, which enters only the kernel distance along the covariate axes when the lattice is
//! read ([`crate::estimators::grnn::online`]); the model is rebuilt from its accumulators with the
//! new scale in its layout and its estimate refreshed. Each search runs under
//! [`LiveScaleSearch::limit`] ([`crate::support::budget`]), checked before every trial: a stopped
//! search changes nothing and is counted.

use crate::estimators::grnn::exact::ExactGrnn;
use crate::estimators::grnn::online::refresh_status::RefreshLimit;
use crate::estimators::grnn::online::OnlineGrnn;
use crate::estimators::grnn::sigma::cross_validate_on;
use crate::estimators::interface::InputScale;
use crate::estimators::interface::Sample;
use crate::support::budget::{self, Budget, Stop};
use crate::support::rng::SimRng;

/// Most samples the search uses (a seeded random subsample above).
pub const MAX_SEARCH_SAMPLES: usize = 1500;
/// Sweeps of the coordinate descent at most.
pub const MAX_SWEEPS: usize = 3;
/// The covariate's standard deviation in pixels at the trial scales (0 is tried too).
pub const SPREAD_GRID_PX: [f64; 9] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0];
/// Version byte of the `CSCL` section.
const CSCL_VERSION: u8 = 1;

/// Which covariate scales are chosen by leave-one-out (`[b_v, ccd, optics]`).
pub type AutoScales = [bool; 3];

/// Scales chosen by leave-one-out, with the criterion before and after.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChosenScales {
    /// The scales (the fixed ones as given).
    pub scale: InputScale,
    /// Which of them were chosen.
    pub auto: AutoScales,
    /// Leave-one-out RMS at the starting scales, px (on the search samples).
    pub start_loo_rms_px: f64,
    /// Leave-one-out RMS at the chosen scales, px.
    pub loo_rms_px: f64,
    /// The sigma that goes with them on the search samples, px.
    pub sigma_px: f64,
    /// Samples the search used.
    pub samples_used: usize,
    /// Trial scales evaluated.
    pub evaluations: usize,
}

impl ChosenScales {
    /// The `CSCL` checkpoint section: version 1, the auto flags (bit k = covariate k), the three
    /// scales, the two leave-one-out RMS and sigma (`f64` little-endian), samples and
    /// evaluations (`u64` little-endian): 66 bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = vec![CSCL_VERSION];
        let flags = self
            .auto
            .iter()
            .enumerate()
            .fold(0u8, |f, (k, a)| f | (u8::from(*a) << k));
        out.push(flags);
        for v in self.scale.as_array() {
            out.extend(v.to_le_bytes());
        }
        for v in [self.start_loo_rms_px, self.loo_rms_px, self.sigma_px] {
            out.extend(v.to_le_bytes());
        }
        out.extend((self.samples_used as u64).to_le_bytes());
        out.extend((self.evaluations as u64).to_le_bytes());
        out
    }

    /// Read a `CSCL` section; `None` for any other length, version, flag bits, or a value that
    /// is negative or not finite.
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != 66 || bytes[0] != CSCL_VERSION || bytes[1] > 7 {
            return None;
        }
        let f = |k: usize| -> f64 {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[2 + 8 * k..10 + 8 * k]);
            f64::from_le_bytes(b)
        };
        let u = |k: usize| -> Option<usize> {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[50 + 8 * k..58 + 8 * k]);
            usize::try_from(u64::from_le_bytes(b)).ok()
        };
        let values: Vec<f64> = (0..6).map(f).collect();
        if !values.iter().all(|v| v.is_finite() && *v >= 0.0) {
            return None;
        }
        Some(Self {
            scale: InputScale {
                b_v_px_per_mag: values[0],
                ccd_px_per_c: values[1],
                optics_px_per_c: values[2],
            },
            auto: [0, 1, 2].map(|k| bytes[1] & (1 << k) != 0),
            start_loo_rms_px: values[3],
            loo_rms_px: values[4],
            sigma_px: values[5],
            samples_used: u(0)?,
            evaluations: u(1)?,
        })
    }
}

/// A covariate scale key as written in the configuration: a number (px per unit) or `"auto"`.
#[derive(Debug, Clone, serde::Deserialize, PartialEq)]
#[serde(untagged)]
pub enum ScaleValue {
    Px(f64),
    Text(String),
}

impl ScaleValue {
    /// The scale, `None` for `auto`, or what is wrong with it.
    pub fn value(&self) -> Result<Option<f64>, String> {
        match self {
            Self::Px(v) => parse_scale(&v.to_string()),
            Self::Text(t) => parse_scale(t),
        }
    }

    /// Whether it is `auto`.
    pub fn is_auto(&self) -> bool {
        matches!(self.value(), Ok(None))
    }
}

/// Parse a covariate scale flag or key: a number of px per unit, or `auto` (`None`).
pub fn parse_scale(text: &str) -> Result<Option<f64>, String> {
    let text = text.trim();
    if text == "auto" {
        return Ok(None);
    }
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(Some(v)),
        _ => Err(format!(
            "`{text}` is neither a non-negative number of px per unit nor `auto`"
        )),
    }
}

/// The scales as three values, `auto` ones replaced by `start`'s, and which were `auto`.
pub fn resolve(values: [Option<f64>; 3], start: InputScale) -> (InputScale, AutoScales) {
    let s = start.as_array();
    let v = [0, 1, 2].map(|k| values[k].unwrap_or(s[k]));
    (
        InputScale {
            b_v_px_per_mag: v[0],
            ccd_px_per_c: v[1],
            optics_px_per_c: v[2],
        },
        values.map(|v| v.is_none()),
    )
}

fn with(scale: InputScale, k: usize, value: f64) -> InputScale {
    let mut s = scale;
    match k {
        0 => s.b_v_px_per_mag = value,
        1 => s.ccd_px_per_c = value,
        _ => s.optics_px_per_c = value,
    }
    s
}

/// Choose the `auto` scales by leave-one-out (module doc), starting from `start`; sigma is
/// searched over `min_px..max_px` at each trial, on up to `threads` threads. `None` with fewer
/// than 10 samples or when no scale is `auto`.
pub fn choose(
    samples: &[Sample],
    start: InputScale,
    auto: AutoScales,
    (min_px, max_px): (f64, f64),
    threads: usize,
) -> Option<ChosenScales> {
    if samples.len() < 10 || !auto.iter().any(|a| *a) {
        return None;
    }
    let search: Vec<Sample> = if samples.len() <= MAX_SEARCH_SAMPLES {
        samples.to_vec()
    } else {
        let mut rng = SimRng::new(0xc5c1);
        let mut idx: Vec<usize> = (0..samples.len()).collect();
        for k in 0..MAX_SEARCH_SAMPLES {
            let j = k + rng.below((idx.len() - k) as u64) as usize;
            idx.swap(k, j);
        }
        idx[..MAX_SEARCH_SAMPLES]
            .iter()
            .map(|&i| samples[i])
            .collect()
    };
    let mut evaluations = 0;
    let mut eval = |scale: InputScale| -> Option<(f64, f64)> {
        // A stopped budget ends the search at its next trial.
        budget::check().ok()?;
        evaluations += 1;
        let model = ExactGrnn::from_samples(&search, scale, 1.0);
        cross_validate_on(&model, min_px, max_px, threads)
            .map(|cv| (cv.best.loo_rms_px, cv.best.sigma_px))
    };
    let spread = |k: usize| -> f64 {
        let v: Vec<f64> = search.iter().map(|s| s.covariates.as_array()[k]).collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    };
    let (start_loo, start_sigma) = eval(start)?;
    let (mut current, mut best, mut sigma) = (start, start_loo, start_sigma);
    for _ in 0..MAX_SWEEPS {
        let mut changed = false;
        for k in (0..3).filter(|&k| auto[k]) {
            let sd = spread(k);
            let mut trials = vec![0.0, start.as_array()[k]];
            if sd > 0.0 {
                trials.extend(SPREAD_GRID_PX.iter().map(|px| px / sd));
            }
            for value in trials {
                if value == current.as_array()[k] {
                    continue;
                }
                let trial = with(current, k, value);
                if let Some((loo, s)) = eval(trial) {
                    // A strict improvement only: ties keep the simpler (earlier) setting.
                    if loo < best * (1.0 - 1e-9) {
                        (current, best, sigma) = (trial, loo, s);
                        changed = true;
                    }
                }
            }
        }
        if !changed {
            break;
        }
    }
    Some(ChosenScales {
        scale: current,
        auto,
        start_loo_rms_px: start_loo,
        loo_rms_px: best,
        sigma_px: sigma,
        samples_used: search.len(),
        evaluations,
    })
}

/// The bounded model with another covariate scale in its layout, rebuilt from its
/// accumulators (which do not depend on the scale; module doc), gauge and sigma kept; `None`
/// when the scale is the same or invalid.
pub fn rescaled(model: &OnlineGrnn, scale: InputScale) -> Option<OnlineGrnn> {
    let mut config = *model.config();
    // A covariate without nodes stays out, whatever its scale.
    let s = scale.as_array();
    let on = |k: usize| config.covariate_axes[k].nodes > 1;
    config.scale = InputScale {
        b_v_px_per_mag: if on(0) { s[0] } else { 0.0 },
        ccd_px_per_c: if on(1) { s[1] } else { 0.0 },
        optics_px_per_c: if on(2) { s[2] } else { 0.0 },
    };
    if config.scale == model.config().scale {
        return None;
    }
    let rebuilt = OnlineGrnn::from_parts(
        config,
        model.sigma_px(),
        model.node_stats().to_vec(),
        model.samples_learned(),
        model.is_frozen(),
    );
    let mut rebuilt = rebuilt.ok().flatten()?;
    rebuilt.set_gauge(model.gauge());
    rebuilt.set_refresh_limit(model.refresh_limit().clone());
    rebuilt.refresh();
    Some(rebuilt)
}

/// The daemon's background choice of the `auto` scales on its reservoir (module doc).
#[derive(Debug)]
pub struct LiveScaleSearch {
    auto: AutoScales,
    every: u64,
    next_at: u64,
    search: Option<std::thread::JoinHandle<(Option<ChosenScales>, Option<Stop>)>>,
    /// The last choice (for checkpoint section `CSCL`).
    pub chosen: Option<ChosenScales>,
    /// What bounds each search ([`crate::support::budget`]; none by default).
    pub limit: RefreshLimit,
    /// Searches stopped by their budget or cancelled (nothing changed).
    pub cancelled: u64,
}

impl LiveScaleSearch {
    /// A search for the `auto` scales every `every` samples learned (none when nothing is auto).
    pub fn new(auto: AutoScales, every: u64) -> Self {
        Self {
            auto,
            every: every.max(1),
            next_at: every.clamp(1, 1_500),
            search: None,
            chosen: None,
            limit: RefreshLimit::default(),
            cancelled: 0,
        }
    }

    /// After resuming a model that has learned `samples_learned` samples: the next search
    /// waits for a full interval of new ones.
    pub fn resumed(&mut self, samples_learned: u64) {
        self.next_at = samples_learned.saturating_add(self.every);
    }

    /// Apply a finished search to the model, start a due one; never blocks. `floor_px` bounds
    /// the sigma searched from below.
    pub fn poll(&mut self, model: &mut OnlineGrnn, reservoir: &[Sample], floor_px: f64) {
        if !self.auto.iter().any(|a| *a) {
            return;
        }
        if self.search.as_ref().is_some_and(|h| !h.is_finished()) {
            return;
        }
        if let Some(handle) = self.search.take() {
            match handle.join() {
                Ok((_, Some(stop))) => {
                    self.cancelled += 1;
                    tracing::warn!("covariate scale search {stop}: the scales are kept");
                }
                Ok((Some(chosen), None)) => {
                    tracing::info!("{} (reservoir)", describe(&chosen));
                    if let Some(rebuilt) = rescaled(model, chosen.scale) {
                        *model = rebuilt;
                    }
                    self.chosen = Some(chosen);
                }
                Ok((None, None)) | Err(_) => {}
            }
        }
        let n = model.samples_learned();
        // Only covariates the model has nodes for can take part.
        let axes = model.config().covariate_axes;
        let auto = [0, 1, 2].map(|k| self.auto[k] && axes[k].nodes > 1);
        if n >= self.next_at && reservoir.len() >= 200 && auto.iter().any(|a| *a) {
            self.next_at = n + self.every;
            let (samples, start) = (reservoir.to_vec(), model.config().scale);
            let range = (floor_px.max(2.0), 200.0);
            let budget = Budget::new(&self.limit.cancel, self.limit.time);
            let spawned = std::thread::Builder::new()
                .name("scale-search".into())
                .spawn(move || {
                    budget.run(|| {
                        let chosen = choose(&samples, start, auto, range, 1);
                        (chosen, budget::check().err())
                    })
                });
            match spawned {
                Ok(handle) => self.search = Some(handle),
                Err(e) => tracing::warn!("covariate scale search not started: {e}"),
            }
        }
    }
}

/// One line for a report: the chosen scales and the criterion before and after.
pub fn describe(c: &ChosenScales) -> String {
    let s = c.scale;
    format!(
        "covariate scales by leave-one-out: b_v {:.3} px/mag{}, ccd {:.3} px/C{}, optics {:.3} px/C{} (LOO RMS {:.5} -> {:.5} px on {} samples, {} trials)",
        s.b_v_px_per_mag,
        if c.auto[0] { "" } else { " (fixed)" },
        s.ccd_px_per_c,
        if c.auto[1] { "" } else { " (fixed)" },
        s.optics_px_per_c,
        if c.auto[2] { "" } else { " (fixed)" },
        c.start_loo_rms_px,
        c.loo_rms_px,
        c.samples_used,
        c.evaluations
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cscl_round_trips_and_refuses_corrupted_input() {
        let c = ChosenScales {
            scale: InputScale {
                b_v_px_per_mag: 0.0,
                ccd_px_per_c: 12.5,
                optics_px_per_c: 3.25,
            },
            auto: [true, true, false],
            start_loo_rms_px: 0.03,
            loo_rms_px: 0.021,
            sigma_px: 17.0,
            samples_used: 1500,
            evaluations: 31,
        };
        let bytes = c.to_bytes();
        assert_eq!(bytes.len(), 66);
        assert_eq!(ChosenScales::from_bytes(&bytes), Some(c));
        // Every truncation, a wrong version, unknown flag bits, a negative or NaN value.
        for len in 0..bytes.len() {
            assert_eq!(ChosenScales::from_bytes(&bytes[..len]), None);
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert_eq!(ChosenScales::from_bytes(&longer), None);
        for (at, value) in [(0usize, 2u8), (1, 8)] {
            let mut b = bytes.clone();
            b[at] = value;
            assert_eq!(ChosenScales::from_bytes(&b), None);
        }
        for bad in [-1.0f64, f64::NAN, f64::INFINITY] {
            let mut b = bytes.clone();
            b[10..18].copy_from_slice(&bad.to_le_bytes());
            assert_eq!(ChosenScales::from_bytes(&b), None);
        }
    }

    #[test]
    fn config_takes_auto_and_the_live_search_rescales_the_model_without_losing_data() {
        use crate::config::ConfigFile;
        use crate::estimators::grnn::online::CovariateAxis;
        use crate::estimators::interface::ErrorEstimator;
        use crate::measurement::covariates::Covariates;
        use crate::support::rng::SimRng;
        let text = "[model]\nccd_px_per_c = \"auto\"\nb_v_px_per_mag = 0.0\n";
        let parsed =
            ConfigFile::parse_with_overrides(std::path::Path::new("t.toml"), text, &[]).unwrap();
        assert_eq!(parsed.model.auto_scales(), [false, true, false]);
        let bad = "[input]\ndevice = \"/dev/null\"\n[model]\nccd_px_per_c = \"fast\"\n";
        let e = ConfigFile::parse_with_overrides(std::path::Path::new("t.toml"), bad, &[])
            .and_then(|f| f.validate())
            .unwrap_err();
        assert!(e.to_string().contains("model.ccd_px_per_c"), "{e}");
        // A model with a CCD temperature axis learning a temperature-dependent shift.
        let mut config = crate::estimators::grnn::online::OnlineGrnnConfig::new(
            crate::measurement::detector::Detector::default(),
        );
        config.scale = InputScale {
            ccd_px_per_c: 0.5,
            ..InputScale::POSITION_ONLY
        };
        config.covariate_axes[1] = CovariateAxis {
            min: -15.0,
            max: 5.0,
            nodes: 6,
        };
        let mut model = OnlineGrnn::new(config, 30.0).unwrap();
        let mut rng = SimRng::new(3);
        let mut reservoir = Vec::new();
        for _ in 0..1200 {
            let t = rng.uniform_in(-15.0, 5.0);
            let s = Sample {
                x_meas_px: rng.uniform_in(-256.0, 256.0),
                y_meas_px: rng.uniform_in(-256.0, 256.0),
                covariates: Covariates {
                    ccd_temp_c: t,
                    ..Covariates::default()
                },
                error_px: [0.01 * (t + 5.0) + 0.02 * rng.normal(), 0.02 * rng.normal()],
            };
            model.learn(&s);
            reservoir.push(s);
        }
        model.refresh();
        let before = model.accumulators().to_vec();
        let mut search = LiveScaleSearch::new([false, true, false], 1000);
        search.poll(&mut model, &reservoir, 8.0);
        for _ in 0..600 {
            if search.chosen.is_some() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
            search.poll(&mut model, &reservoir, 8.0);
        }
        let chosen = search.chosen.expect("the search finished");
        // 0.5 px/C blurs a 0.2 px swing over 20 C into a fraction of it: a larger scale wins.
        assert!(chosen.scale.ccd_px_per_c > 0.5, "{chosen:?}");
        assert!(chosen.loo_rms_px < chosen.start_loo_rms_px);
        assert_eq!(model.config().scale, chosen.scale);
        assert_eq!(model.accumulators(), &before[..]);
        assert_eq!(model.samples_learned(), 1200);
        let at = |t: f64| {
            let p = Covariates {
                ccd_temp_c: t,
                ..Covariates::default()
            };
            model.estimate(0.0, 0.0, &p).unwrap()[0]
        };
        // The learned swing now shows: 0.01 px per C between -13 and 3 C.
        assert!(
            (at(3.0) - at(-13.0) - 0.16).abs() < 0.04,
            "{} {}",
            at(3.0),
            at(-13.0)
        );
    }

    #[test]
    fn scale_values_parse_as_numbers_or_auto() {
        assert_eq!(parse_scale("auto"), Ok(None));
        assert_eq!(parse_scale(" 12.5 "), Ok(Some(12.5)));
        assert!(parse_scale("-1").is_err() && parse_scale("NaN").is_err());
        let (s, auto) = resolve([Some(1.0), None, Some(0.0)], InputScale::DEFAULT);
        assert_eq!(auto, [false, true, false]);
        assert_eq!(s.as_array(), [1.0, InputScale::DEFAULT.ccd_px_per_c, 0.0]);
    }
}
