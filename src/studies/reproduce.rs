//! The paper's section 5 numerical example, reproduced and extended.
//!
//! 8 deg field, 512 x 512 detector, 15 stars per exposure at uniformly random positions, 300
//! exposures (n = 4500), attitude known perfectly, so the reference position of eq 23-24 is the
//! true position. The truth distortion is the pinned pattern of [`Shape::Paper`] (the paper's
//! figure 1 is not in its text). Each estimator learns `Y = x' - x_hat` (eq 25-26) and is
//! scored by [`crate::studies::scoring`] on a 101 x 101 grid edge to edge.

use crate::estimators::grnn::exact::ExactGrnn;
use crate::estimators::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
use crate::estimators::grnn::sigma::cross_validate;
use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::InputScale;
use crate::estimators::interface::Sample;
use crate::estimators::legendre::LegendreFit;
use crate::estimators::local_linear::LocalLinearGrnn;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::DistortionField;
use crate::measurement::distortion::Shape;
use crate::measurement::distortion::ShapeField;
use crate::studies::scoring::{residual_field, summarize, Score, ScoreGrid};
use crate::support::figures::{FigureError, Map};
use crate::support::rng::SimRng;
use std::fmt::Write as _;
use std::path::PathBuf;

/// The paper's two sigma values in unit-focal-length coordinates (the paper's "rad").
pub const PAPER_SIGMAS: [f64; 2] = [0.042, 0.021];

/// Settings of a reproduction run.
#[derive(Debug, Clone)]
pub struct ReproduceConfig {
    pub detector: Detector,
    pub exposures: usize,
    pub stars_per_exposure: usize,
    /// Per-axis centroid noise levels to table (px, one sigma).
    pub noise_levels_px: Vec<f64>,
    pub seeds: Vec<u64>,
    pub shape: Shape,
    pub amplitude_px: f64,
    /// Cross-validation range (px).
    pub cv_min_px: f64,
    pub cv_max_px: f64,
    /// Grid step of the bounded model (px).
    pub online_grid_step_px: f64,
    pub legendre_max_degree: usize,
    /// Where to write the figures (for the first seed and noise level); `None` for none.
    pub figures_dir: Option<PathBuf>,
}

impl Default for ReproduceConfig {
    fn default() -> Self {
        Self {
            detector: Detector::default(),
            exposures: 300,
            stars_per_exposure: 15,
            noise_levels_px: vec![0.02, 0.05, 0.1],
            seeds: (1..=5).collect(),
            shape: Shape::Paper,
            amplitude_px: 0.1,
            cv_min_px: 4.0,
            cv_max_px: 200.0,
            online_grid_step_px: 8.0,
            legendre_max_degree: 10,
            figures_dir: None,
        }
    }
}

/// One estimator's results over the seeds.
#[derive(Debug, Clone)]
pub struct MethodResult {
    pub name: String,
    /// Sigma used per seed (px), where the method has one.
    pub sigma_px: Vec<f64>,
    /// Extra per-seed detail (e.g. the Legendre degree).
    pub detail: Vec<String>,
    pub scores: Vec<Score>,
}

/// All estimators at one noise level.
#[derive(Debug, Clone)]
pub struct NoiseTable {
    pub noise_px: f64,
    pub methods: Vec<MethodResult>,
}

impl NoiseTable {
    /// The results of the method with this name.
    pub fn method(&self, name: &str) -> Option<&MethodResult> {
        self.methods.iter().find(|m| m.name == name)
    }
}

/// Method names as they appear in the table.
pub mod names {
    pub const NONE: &str = "no correction";
    pub const GRNN_042: &str = "GRNN sigma=0.042";
    pub const GRNN_021: &str = "GRNN sigma=0.021";
    pub const GRNN_CV: &str = "GRNN sigma=LOO-CV";
    pub const ONLINE_CV: &str = "bounded GRNN (CV sigma)";
    pub const LOCAL_LINEAR: &str = "local-linear GRNN (own CV)";
    pub const LEGENDRE: &str = "Legendre LSQ (PRESS degree)";
}

/// The paper's data: stars uniform over the detector, `x' = x + F(x) + noise` (eq 12-13), the
/// reference position equal to the true one (attitude known).
pub fn generate_samples(
    field: &dyn DistortionField,
    detector: &Detector,
    count: usize,
    noise_px: f64,
    seed: u64,
) -> Vec<Sample> {
    let mut positions = SimRng::substream(seed, 1);
    let mut noise = SimRng::substream(seed, 2);
    let h = detector.half_extent_px();
    let p = Covariates::default();
    (0..count)
        .map(|_| {
            let (x, y) = (positions.uniform_in(-h, h), positions.uniform_in(-h, h));
            let f = field.offset_px(x, y, &p);
            let meas = (
                x + f[0] + noise_px * noise.normal(),
                y + f[1] + noise_px * noise.normal(),
            );
            Sample::from_positions(meas, (x, y), p)
        })
        .collect()
}

/// Run every method at every noise level and seed.
pub fn run(config: &ReproduceConfig) -> Result<Vec<NoiseTable>, FigureError> {
    let detector = config.detector;
    let field = ShapeField::new(config.shape.clone(), &detector, config.amplitude_px);
    let grid = ScoreGrid::EDGE_TO_EDGE;
    let p = Covariates::default();
    let n = config.exposures * config.stars_per_exposure;
    let mut tables = Vec::new();
    for (noise_index, &noise_px) in config.noise_levels_px.iter().enumerate() {
        let mut methods: Vec<MethodResult> = [
            names::NONE,
            names::GRNN_042,
            names::GRNN_021,
            names::GRNN_CV,
            names::ONLINE_CV,
            names::LOCAL_LINEAR,
            names::LEGENDRE,
        ]
        .iter()
        .map(|name| MethodResult {
            name: name.to_string(),
            sigma_px: Vec::new(),
            detail: Vec::new(),
            scores: Vec::new(),
        })
        .collect();
        for (seed_index, &seed) in config.seeds.iter().enumerate() {
            let samples = generate_samples(&field, &detector, n, noise_px, seed);
            let mut exact = ExactGrnn::from_samples(&samples, InputScale::POSITION_ONLY, 1.0);
            let cv = cross_validate(&exact, config.cv_min_px, config.cv_max_px);
            let cv_sigma = cv.as_ref().map_or(config.cv_max_px, |c| c.best.sigma_px);
            let figures = if noise_index == 0 && seed_index == 0 {
                config.figures_dir.clone()
            } else {
                None
            };
            let mut record = |index: usize,
                              estimator: Option<&dyn ErrorEstimator>,
                              sigma: Option<f64>,
                              detail: String|
             -> Score {
                let s = summarize(&residual_field(&field, estimator, &detector, &grid, &p));
                let m = &mut methods[index];
                m.scores.push(s);
                if let Some(sigma) = sigma {
                    m.sigma_px.push(sigma);
                }
                m.detail.push(detail);
                s
            };
            record(0, None, None, String::new());
            for (k, sigma_rad) in PAPER_SIGMAS.iter().enumerate() {
                let sigma_px = detector.length_to_px(*sigma_rad);
                exact.set_sigma_px(sigma_px);
                record(1 + k, Some(&exact), Some(sigma_px), String::new());
                if let Some(dir) = &figures {
                    let tag = if k == 0 { (2, 3) } else { (4, 5) };
                    write_estimate_figures(
                        dir, &field, &exact, &detector, sigma_px, *sigma_rad, tag,
                    )?;
                }
            }
            exact.set_sigma_px(cv_sigma);
            let loo = cv.as_ref().map_or(f64::NAN, |c| c.best.loo_rms_px);
            record(3, Some(&exact), Some(cv_sigma), format!("LOO {loo:.4} px"));
            let mut online = OnlineGrnnConfig::new(detector);
            online.max_grid_step_px = config.online_grid_step_px;
            if let Ok(mut model) = OnlineGrnn::new(online, cv_sigma) {
                samples.iter().for_each(|s| {
                    model.learn(s);
                });
                model.refresh();
                record(
                    4,
                    Some(&model),
                    Some(cv_sigma),
                    format!("grid {:.1} px", model.grid_step_px()),
                );
            }
            // The local-linear variant gets its own leave-one-out sigma (a plane wants a wider kernel).
            let ll_cv = crate::estimators::local_linear::cross_validate_local_linear(
                &exact,
                config.cv_min_px,
                config.cv_max_px,
                threads(),
            );
            let ll_sigma = ll_cv.as_ref().map_or(cv_sigma, |c| c.best.sigma_px);
            let mut ll_base = exact.clone();
            ll_base.set_sigma_px(ll_sigma);
            let local_linear = LocalLinearGrnn::new(ll_base);
            let ll_loo = ll_cv.as_ref().map_or(f64::NAN, |c| c.best.loo_rms_px);
            record(
                5,
                Some(&local_linear),
                Some(ll_sigma),
                format!("LOO {ll_loo:.4} px"),
            );
            if let Some(fit) =
                LegendreFit::fit_best(&samples, &detector, config.legendre_max_degree)
            {
                record(6, Some(&fit), None, format!("degree {}", fit.degree()));
            }
            if let Some(dir) = &figures {
                write_truth_figure(dir, &field, &detector)?;
                write_estimate_figures(
                    dir,
                    &field,
                    &exact,
                    &detector,
                    cv_sigma,
                    cv_sigma / detector.focal_px(),
                    (6, 7),
                )?;
            }
        }
        tables.push(NoiseTable { noise_px, methods });
    }
    Ok(tables)
}

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |t| t.get())
}

fn map_of(detector: &Detector, title: String, mut value: impl FnMut(f64, f64) -> f64) -> Map {
    let axis = ScoreGrid::EDGE_TO_EDGE.axis(detector);
    let mut values = Vec::with_capacity(axis.len() * axis.len());
    for &y in &axis {
        for &x in &axis {
            values.push(value(x, y));
        }
    }
    Map {
        title,
        values,
        side: axis.len(),
        half_extent_px: detector.half_extent_px(),
        limit: 0.1,
        unit: "px".into(),
    }
}

fn write_truth_figure(
    dir: &std::path::Path,
    field: &ShapeField,
    detector: &Detector,
) -> Result<(), FigureError> {
    let p = Covariates::default();
    map_of(
        detector,
        "Figure 1: true x-axis distortion F1 (px)".into(),
        |x, y| field.offset_px(x, y, &p)[0],
    )
    .write(dir, "fig1_true_distortion_x")
}

fn write_estimate_figures(
    dir: &std::path::Path,
    field: &ShapeField,
    exact: &ExactGrnn,
    detector: &Detector,
    sigma_px: f64,
    sigma_rad: f64,
    (estimate_fig, residual_fig): (usize, usize),
) -> Result<(), FigureError> {
    let p = Covariates::default();
    let label = format!(
        "n = {}, sigma = {sigma_rad:.3} ({sigma_px:.1} px)",
        exact.len()
    );
    map_of(
        detector,
        format!("Figure {estimate_fig}: GRNN estimate of x distortion; {label}"),
        |x, y| {
            exact
                .estimate_with_sigma(x, y, &p, sigma_px)
                .map_or(0.0, |e| e[0])
        },
    )
    .write(
        dir,
        &format!("fig{estimate_fig}_estimate_x_sigma{sigma_px:.0}px"),
    )?;
    map_of(
        detector,
        format!("Figure {residual_fig}: residual x distortion after correction; {label}"),
        |x, y| {
            let f = field.offset_px(x, y, &p);
            f[0] - exact
                .estimate_with_sigma(x + f[0], y + f[1], &p, sigma_px)
                .map_or(0.0, |e| e[0])
        },
    )
    .write(
        dir,
        &format!("fig{residual_fig}_residual_x_sigma{sigma_px:.0}px"),
    )
}

fn mean_sd(values: &[f64]) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, var.sqrt())
}

/// The results as a plain-text table, one block per noise level.
pub fn format_tables(config: &ReproduceConfig, tables: &[NoiseTable]) -> String {
    let mut out = String::new();
    let f = config.detector.focal_px();
    let _ = writeln!(
        out,
        "Paper section 5: {} deg FOV, {} px, {} stars x {} exposures (n = {}), shape {} ({} px), {} seeds, scored on 101x101 edge to edge",
        config.detector.fov_deg,
        config.detector.pixels,
        config.stars_per_exposure,
        config.exposures,
        config.stars_per_exposure * config.exposures,
        config.shape.name(),
        config.amplitude_px,
        config.seeds.len()
    );
    for table in tables {
        let _ = writeln!(out, "\nnoise {:.3} px per axis", table.noise_px);
        let _ = writeln!(
            out,
            "  {:<30} {:>22} {:>17} {:>17}  detail",
            "method", "sigma px (rad)", "worst px", "RMS px"
        );
        for m in &table.methods {
            let worst: Vec<f64> = m.scores.iter().map(|s| s.worst_px).collect();
            let rms: Vec<f64> = m.scores.iter().map(|s| s.rms_px).collect();
            let (wm, ws) = mean_sd(&worst);
            let (rm, rs) = mean_sd(&rms);
            let sigma = if m.sigma_px.is_empty() {
                "-".to_string()
            } else {
                let (sm, ss) = mean_sd(&m.sigma_px);
                if ss > 1e-9 {
                    format!("{sm:.1}+-{ss:.1} ({:.4})", sm / f)
                } else {
                    format!("{sm:.1} ({:.4})", sm / f)
                }
            };
            let mut detail: Vec<String> =
                m.detail.iter().filter(|d| !d.is_empty()).cloned().collect();
            detail.dedup();
            let detail = if detail.len() > 3 {
                format!("{} .. {}", detail[0], detail[detail.len() - 1])
            } else {
                detail.join("; ")
            };
            let _ = writeln!(
                out,
                "  {:<30} {:>22} {:>8.4} +-{:.4} {:>8.4} +-{:.4}  {}",
                m.name, sigma, wm, ws, rm, rs, detail
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_follow_eq_12_13_with_known_attitude() {
        let d = Detector::default();
        let field = ShapeField::new(Shape::Paper, &d, 0.1);
        let noiseless = generate_samples(&field, &d, 500, 0.0, 4);
        for s in &noiseless {
            let x = s.x_meas_px - s.error_px[0];
            let y = s.y_meas_px - s.error_px[1];
            let f = field.offset_px(x, y, &Covariates::default());
            assert!((s.error_px[0] - f[0]).abs() < 1e-12 && (s.error_px[1] - f[1]).abs() < 1e-12);
            assert!(d.contains(x, y));
        }
        let noisy = generate_samples(&field, &d, 20_000, 0.05, 4);
        let excess: Vec<f64> = noisy
            .iter()
            .map(|s| {
                let f = field.offset_px(
                    s.x_meas_px - s.error_px[0],
                    s.y_meas_px - s.error_px[1],
                    &Covariates::default(),
                );
                s.error_px[0] - f[0]
            })
            .collect();
        let sd = (excess.iter().map(|e| e * e).sum::<f64>() / excess.len() as f64).sqrt();
        assert!((sd - 0.05).abs() < 0.002, "{sd}");
    }
}
