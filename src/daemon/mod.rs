//! The live daemon behind `stu-hil run`: input adapter -> decoder -> pipeline -> forwarders,
//! with learning from a reference attitude, sigma selection, checkpoints and status.
//!
//! - [`input`]: serial (UART or slcan), SocketCAN and replay adapters, reopened with backoff.
//! - [`output`]: CCSDS over UDP, inline re-emission, corrected CSV log.
//! - `telecommand`: CCSDS telecommands from the ground and their acknowledgements.
//! - `sigma_tuner`: sigma and, with `model.estimator = auto`, the served estimator, chosen live.
//! - `model`: the live model at start (fresh, prior, resumed) and the daemon's checkpoint sections.
//! - [`error`]: why the daemon could not start.
//! - `summary`: the live [`Progress`] and the [`RunSummary`] a run returns.
//! - `event_loop`: the event loop that owns the [`Pipeline`](crate::pipeline::Pipeline) and the
//!   model, one method per event.
//! - this module: a run from start to stop, and what it did ([`RunSummary`]).
//!
//! The loop never waits for a reference before forwarding: an exposure is corrected and sent at
//! once, then waits (bounded by `learning.reference_wait_ms`) for its reference attitude to be
//! learned from; one that waits too long is counted unmatched. Learning can be frozen with
//! SIGUSR1 and unfrozen with SIGUSR2; the state is in every attitude packet ([`signals`]).
//!
//! Checkpoints: the path is locked and its directory created before the model is loaded; a save
//! starts `checkpoint.every_s` after the previous one started, or when it finished if that is
//! later, off the event loop; every failure is logged and counted (status line, metrics), and a
//! failed final checkpoint is reported in the [`RunSummary`] for a non-zero exit.

mod background_refresh;
pub mod error;
mod event_loop;
pub mod input;
pub mod metrics;
mod model;
pub mod output;
pub(crate) mod ranking;
mod reference;
mod sigma_tuner;
pub mod signals;
pub mod summary;
mod telecommand;

use crate::config::settings::Settings;
use crate::daemon::error::DaemonError;
use crate::estimators::checkpoint;
use crate::measurement::catalog::Catalog;
use crate::pipeline::PipelineSettings;
use event_loop::EventLoop;
use std::future::Future;
use std::sync::Arc;
use tokio::sync::watch;

pub use summary::{Progress, RunSummary};

/// Claim the checkpoint path (directory created, `PATH.lock` held) and clear the temporary
/// files a killed writer left.
fn claim_checkpoint(path: &std::path::Path) -> Result<checkpoint::CheckpointLock, DaemonError> {
    let lock = checkpoint::CheckpointLock::acquire(path)?;
    for stale in checkpoint::remove_stale_temps(path)? {
        tracing::warn!(
            "removed {}, left by a checkpoint writer that was killed",
            stale.display()
        );
    }
    Ok(lock)
}

/// Run the daemon until `shutdown` resolves (or a replay ends), with no signal handling: for
/// callers inside another program (the demo, benchmarks). See [`run_with_signals`].
pub async fn run(
    settings: Settings,
    catalog: Arc<Catalog>,
    shutdown: impl Future<Output = ()>,
    progress: Option<watch::Sender<Progress>>,
) -> Result<RunSummary, DaemonError> {
    run_with_signals(settings, catalog, shutdown, None, progress).await
}

impl From<&Settings> for PipelineSettings {
    /// The pipeline's part of the daemon's settings.
    fn from(settings: &Settings) -> Self {
        Self {
            detector: settings.detector,
            q_stu_body: settings.q_stu_body,
            epoch_jyear: settings.epoch_jyear,
            noise: settings.noise,
            gate: settings.gate,
            max_learn_error_px: settings.max_learn_error_px,
            refresh_every_samples: settings.model_file.refresh_every_samples,
        }
    }
}

/// Run the daemon until `shutdown` resolves, a stop signal comes through `signals` (which also
/// freezes and unfreezes learning), or a replay ends. The model is checkpointed periodically and
/// once more on the way out.
pub async fn run_with_signals(
    settings: Settings,
    catalog: Arc<Catalog>,
    shutdown: impl Future<Output = ()>,
    signals: Option<signals::Events>,
    progress: Option<watch::Sender<Progress>>,
) -> Result<RunSummary, DaemonError> {
    // Held until the final checkpoint is written: no second daemon shares the path.
    let _checkpoint_lock = match &settings.checkpoint {
        Some(path) => Some(claim_checkpoint(path)?),
        None => None,
    };
    let mut event_loop = EventLoop::start(settings, catalog, signals, progress).await?;
    event_loop.run(shutdown).await;
    Ok(event_loop.finish().await)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daemon::model::{check_prior_bound, configure_live_model, initial_model};
    use crate::daemon::sigma_tuner::SigmaTuner;
    use crate::estimators::grnn::online::{LiveEstimator, OnlineGrnn};
    use crate::estimators::interface::Sample;
    use crate::measurement::covariates::Covariates;
    use crate::measurement::distortion::DistortionGrid;
    use crate::support::rng::SimRng;

    /// `n` samples of `field` (px) uniform over the detector with Gaussian noise of `noise_px`
    /// per axis.
    fn field_samples(
        field: &dyn crate::measurement::distortion::DistortionField,
        n: usize,
        noise_px: f64,
        seed: u64,
    ) -> Vec<Sample> {
        let mut rng = SimRng::new(seed);
        let p = Covariates::default();
        (0..n)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                let d = field.offset_px(x, y, &p);
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: p,
                    error_px: [
                        d[0] + noise_px * rng.normal(),
                        d[1] + noise_px * rng.normal(),
                    ],
                }
            })
            .collect()
    }

    #[test]
    fn a_prior_map_turns_the_empirical_bayes_shrinkage_on_unless_switched_off() {
        // `model.shrink_auto` (default on) acts with `model.prior_grid`, not without one.
        let dir = std::env::temp_dir().join(format!("stu-hil-shrink-auto-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let grid = dir.join("prior.csv");
        let nodes = vec![[0.01, -0.02]; 9];
        std::fs::write(
            &grid,
            DistortionGrid::new(-256.0, -256.0, 256.0, 3, 3, nodes).to_csv(),
        )
        .unwrap();
        let field = crate::measurement::distortion::ShapeField::new(
            crate::measurement::distortion::Shape::Paper,
            &crate::measurement::detector::Detector::default(),
            0.1,
        );
        let samples = field_samples(&field, 20_000, 0.05, 2);
        let n0 = |model_lines: &str| {
            let text = format!("[input]\ndevice = \"x\"\n[model]\n{model_lines}");
            let settings = crate::config::ConfigFile::parse(std::path::Path::new("c.toml"), &text)
                .unwrap()
                .validate()
                .unwrap();
            let mut model = OnlineGrnn::new(settings.model, 10.0).unwrap();
            configure_live_model(&settings, &mut model).unwrap();
            samples.iter().for_each(|s| {
                model.learn(s);
            });
            model.refresh();
            model.shrink_auto_n0()
        };
        let prior = format!("prior_grid = \"{}\"\n", grid.display());
        assert!(n0(&prior) > 0.0);
        assert_eq!(n0(&format!("{prior}shrink_auto = false\n")), 0.0);
        assert_eq!(n0(""), 0.0);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A resumed model keeps the sigma it was tuned to until `model.cv_every_samples` new
    /// samples are in the reservoir: no search on the first few hundred.
    #[test]
    fn a_resumed_model_is_not_retuned_on_a_few_hundred_samples() {
        let text = "[input]\ndevice = \"x\"\n";
        let settings = crate::config::ConfigFile::parse(std::path::Path::new("c.toml"), text)
            .unwrap()
            .validate()
            .unwrap();
        let field = crate::measurement::distortion::ShapeField::new(
            crate::measurement::distortion::Shape::Paper,
            &crate::measurement::detector::Detector::default(),
            0.1,
        );
        let samples = field_samples(&field, 4_000, 0.05, 7);
        let mut model = OnlineGrnn::new(settings.model, 14.0).unwrap();
        for s in &samples {
            model.learn(s);
        }
        let mut tuner = SigmaTuner::new(&settings, 0.0);
        tuner.resumed(model.samples_learned());
        for chunk in samples.chunks(40).take(6) {
            tuner.observe(chunk);
        }
        assert!(tuner.reservoir.len() >= 200);
        tuner.update(&model);
        assert!(
            tuner.search.is_none(),
            "a search on {} samples",
            tuner.reservoir.len()
        );
        // A fresh model searches as soon as 200 samples are in.
        let mut fresh = SigmaTuner::new(&settings, 0.0);
        for chunk in samples.chunks(40).take(6) {
            fresh.observe(chunk);
        }
        fresh.update(&model);
        assert!(fresh.search.is_some());
    }

    #[test]
    fn a_prior_beyond_the_bound_is_refused_naming_file_and_node() {
        let mut values = vec![[0.1, -0.2]; 9];
        let grid = DistortionGrid::new(-256.0, -256.0, 256.0, 3, 3, values.clone());
        let path = std::path::Path::new("ground-cal.csv");
        assert!(check_prior_bound(&grid, path, 5.0).is_ok());
        values[5] = [0.0, -500.0];
        let grid = DistortionGrid::new(-256.0, -256.0, 256.0, 3, 3, values);
        let err = check_prior_bound(&grid, path, 5.0).unwrap_err().to_string();
        assert!(err.contains("ground-cal.csv"), "{err}");
        // Node 5 row-major in a 3 x 3 grid: ix 2, iy 1 -> (256, 0).
        assert!(
            err.contains("node (256, 0) px") && err.contains("-500"),
            "{err}"
        );
        assert!(check_prior_bound(&grid, path, 600.0).is_ok());
    }

    /// `model.gp_length_px`, `model.gp_signal_var_px2` and `model.gp_noise_var_px2` reach the
    /// live model, fresh or resumed: its GP solves with them from the first refresh, before the
    /// 1 000 samples its own fit would wait for, and it never refits.
    #[test]
    fn configured_lattice_gp_hyperparameters_serve_from_the_first_refresh() {
        let dir = std::env::temp_dir().join(format!("stu-hil-gp-keys-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ckpt = dir.join("model.ckpt");
        let keys = "gp_length_px = 120.0\ngp_signal_var_px2 = [3e-3, 4e-3]\ngp_noise_var_px2 = [4e-4, 5e-4]\n";
        let settings = |with_keys: bool| {
            let text = format!(
                "[checkpoint]\npath = {:?}\n[input]\ndevice = \"x\"\n[model]\nestimator = \"lattice-gp\"\n{}",
                ckpt.display().to_string(),
                if with_keys { keys } else { "" }
            );
            crate::config::ConfigFile::parse(std::path::Path::new("c.toml"), &text)
                .unwrap()
                .validate()
                .unwrap()
        };
        let detector = crate::measurement::detector::Detector::default();
        let field = crate::measurement::distortion::ShapeField::new(
            crate::measurement::distortion::Shape::Radial,
            &detector,
            0.1,
        );
        let samples = field_samples(&field, 300, 0.02, 3);
        let served = |settings: &Settings, learn: bool| {
            let tuner = SigmaTuner::new(settings, 0.0);
            let (mut model, _) = initial_model(settings, &tuner).unwrap();
            if learn {
                for s in &samples {
                    model.learn(s);
                }
            }
            model.refresh();
            (model.lattice_estimator(), model.refresh_counters(), model)
        };
        let given = settings(true);
        let want = given.model_file.gp_hyper().unwrap();
        let (estimator, counters, model) = served(&given, true);
        assert_eq!(estimator, LiveEstimator::LatticeGp);
        assert_eq!(counters.gp_hyper, Some(want));
        assert_eq!(counters.gp_refits, 0);
        checkpoint::save_with(&ckpt, &model, &[]).unwrap();
        // Resumed from that checkpoint: the keys apply again (hyperparameters are settings).
        let (estimator, counters, _) = served(&given, false);
        assert_eq!(estimator, LiveEstimator::LatticeGp);
        assert_eq!(counters.gp_hyper, Some(want));
        std::fs::remove_file(&ckpt).unwrap();
        // Without the keys the same 300 samples are too few for the model's own fit.
        let (estimator, counters, _) = served(&settings(false), true);
        assert_eq!(estimator, LiveEstimator::Grnn);
        assert_eq!(counters.gp_hyper, None);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
