//! The live model at start and in checkpoints: fresh, seeded by a prior map or resumed, configured
//! from the settings, and the daemon's own checkpoint sections (estimator, S-curve, covariate
//! scales).

use crate::config::settings::Settings;
use crate::daemon::error::DaemonError;
use crate::daemon::sigma_tuner::SigmaTuner;
use crate::estimators::checkpoint::{self};
use crate::estimators::covariate_scales::ChosenScales;
use crate::estimators::grnn::online::EstimatorMode;
use crate::estimators::grnn::online::LiveEstimator;
use crate::estimators::grnn::online::OnlineGrnn;
use crate::estimators::interface::Sample;
use crate::estimators::phase::{s_curve_path, PhaseModel};
use crate::measurement::covariates::Covariates;
use crate::measurement::distortion::DistortionGrid;
use crate::pipeline::Pipeline;

/// Load the model: the last good checkpoint, else a fresh model (seeded by the prior map).
/// Also returns the checkpoint's sections other than `ESEL` (kept and written back at every
/// save; the estimator choice in `ESEL` is applied here).
pub(super) fn initial_model(
    settings: &Settings,
    tuner: &SigmaTuner,
) -> Result<(OnlineGrnn, Vec<checkpoint::Section>), DaemonError> {
    if let Some(path) = &settings.checkpoint {
        let free_scales = settings.model_file.auto_scales();
        if let Some(loaded) = checkpoint::load_compatible(path, &settings.model, free_scales)? {
            if let Some(why) = &loaded.skipped {
                tracing::error!("passed over a checkpoint: {why}");
            }
            tracing::info!(
                "resumed from {} ({} samples learned, sigma {:.1} px)",
                loaded.from.display(),
                loaded.model.samples_learned(),
                loaded.model.sigma_px()
            );
            let mut model = loaded.model;
            model.set_refresh_limit(tuner.jobs.clone());
            configure_live_model(settings, &mut model)?;
            let (choice, kept): (Vec<_>, Vec<_>) = loaded
                .sections
                .into_iter()
                .partition(|s| s.tag == ESTIMATOR_SECTION);
            if settings.estimator == EstimatorMode::Auto {
                match choice.first().map(|s| LiveEstimator::from_bytes(&s.bytes)) {
                    Some(Some(e)) => {
                        tracing::info!("estimator {} (chosen before, from the checkpoint)", e.name());
                        model.set_estimator(e);
                    }
                    Some(None) => tracing::warn!(
                        "the checkpoint's estimator choice is not one this build knows; starting with grnn"
                    ),
                    None => {}
                }
            }
            return Ok((model, kept));
        }
    }
    Ok((fresh_model(settings, tuner)?, Vec::new()))
}

/// The section that persists the live estimator choice.
pub(super) const ESTIMATOR_SECTION: [u8; 4] = *b"ESEL";

/// The estimator and shrinkage the configuration asks for (`model.estimator`: a fixed choice,
/// or the GRNN until the reservoir ranks the candidates; `model.gp_length_px` etc.: the lattice
/// GP's hyperparameters, if known; with a prior map `model.prior_grid`, the empirical-Bayes
/// shrinkage toward it (`model.shrink_auto`, the default), else `model.shrink_n_eff` toward the
/// prior map or zero).
pub(super) fn configure_live_model(
    settings: &Settings,
    model: &mut OnlineGrnn,
) -> Result<(), DaemonError> {
    model.set_estimator(match settings.estimator {
        EstimatorMode::Fixed(e) => e,
        EstimatorMode::Auto => LiveEstimator::Grnn,
    });
    let m = &settings.model_file;
    model.set_gp_hyper(m.gp_hyper());
    model.set_shrink_n_eff(m.shrink_n_eff);
    model.set_shrink_grnn(m.shrink_grnn);
    match &m.prior_grid {
        Some(path) if m.shrink_n_eff > 0.0 || m.shrink_auto => {
            let grid = DistortionGrid::read_csv(path)?;
            model.set_shrink_target(Some(&|x, y| grid.interpolate(x, y)));
        }
        _ => model.set_shrink_target(None),
    }
    model.set_shrink_auto(m.shrink_auto && m.prior_grid.is_some());
    Ok(())
}

/// The sections that persist state beside the model: the S-curve term (`model.s_curve`) and
/// the covariate scales chosen on the reservoir (`auto`).
pub(super) const PHASE_SECTION: [u8; 4] = *b"PHAS";
pub(super) const SCALES_SECTION: [u8; 4] = *b"CSCL";

/// The sections a checkpoint carries: the estimator choice, the S-curve term and the chosen
/// scales as they are now, and whatever else was kept from the checkpoint the run resumed from
/// (a kept `PHAS` or `CSCL` only while this run has none of its own, so switching a feature off
/// does not throw its learned state away).
pub(super) fn sections_to_save(
    pipeline: &Pipeline,
    tuner: &SigmaTuner,
    kept: &[checkpoint::Section],
) -> Vec<checkpoint::Section> {
    let mut sections = vec![checkpoint::Section {
        tag: ESTIMATOR_SECTION,
        bytes: pipeline.model().estimator().to_bytes(),
    }];
    if let Some(phase) = pipeline.phase() {
        sections.push(checkpoint::Section {
            tag: PHASE_SECTION,
            bytes: phase.to_bytes(),
        });
    }
    if let Some(chosen) = &tuner.scales.chosen {
        sections.push(checkpoint::Section {
            tag: SCALES_SECTION,
            bytes: chosen.to_bytes(),
        });
    }
    sections.extend(
        kept.iter()
            .filter(|k| !sections.iter().any(|s| s.tag == k.tag))
            .cloned()
            .collect::<Vec<_>>(),
    );
    sections
}

/// Resume the S-curve term and the chosen scales from the checkpoint's sections. A section
/// that does not fit this run (unreadable, or another number of harmonics) is logged and the
/// run starts that part afresh; the section itself is kept (see [`sections_to_save`]).
pub(super) fn resume_sections(
    pipeline: &mut Pipeline,
    tuner: &mut SigmaTuner,
    kept: &[checkpoint::Section],
) {
    for section in kept {
        match section.tag {
            PHASE_SECTION => {
                let Some(configured) = pipeline.phase().map(PhaseModel::harmonics) else {
                    tracing::info!("the checkpoint holds an S-curve term; model.s_curve is off, so it is kept but not used");
                    continue;
                };
                match PhaseModel::from_bytes(&section.bytes) {
                    Some(phase) if phase.harmonics() == configured => {
                        tracing::info!(
                            "S-curve term resumed from the checkpoint (first harmonic {:.4}, {:.4} px)",
                            phase.amplitude_px(1)[0],
                            phase.amplitude_px(1)[1]
                        );
                        pipeline.set_phase(Some(phase));
                    }
                    Some(phase) => tracing::warn!(
                        "the checkpoint's S-curve term has {} harmonics, model.s_curve_harmonics is {configured}: starting a fresh term",
                        phase.harmonics()
                    ),
                    None => tracing::error!(
                        "the checkpoint's S-curve section is unreadable: starting a fresh term"
                    ),
                }
            }
            SCALES_SECTION => match ChosenScales::from_bytes(&section.bytes) {
                Some(chosen) => {
                    tracing::info!("{} (from the checkpoint)", crate::estimators::covariate_scales::describe(&chosen));
                    tuner.scales.chosen = Some(chosen);
                }
                None => tracing::error!(
                    "the checkpoint's covariate-scale section is unreadable; the model keeps the scales it was saved with"
                ),
            },
            _ => {}
        }
    }
}

/// A model that has learned nothing (seeded by the prior map, if one is configured).
pub(super) fn fresh_model(
    settings: &Settings,
    tuner: &SigmaTuner,
) -> Result<OnlineGrnn, DaemonError> {
    let dimension = settings.model.scale.dimension();
    let mut model = OnlineGrnn::new(settings.model, tuner.initial(0, dimension))?;
    // Bounded like the tuner's jobs from its first refresh (the prior map's).
    model.set_refresh_limit(tuner.jobs.clone());
    configure_live_model(settings, &mut model)?;
    if let Some(prior) = &settings.model_file.prior_grid {
        let grid = DistortionGrid::read_csv(prior)?;
        check_prior_bound(&grid, prior, settings.model_file.prior_max_offset_px)?;
        let weight = settings.model_file.prior_weight;
        let limit = settings.detector.half_extent_px() + 1.0;
        let off = grid
            .nodes()
            .filter(|(x, y, _)| x.abs() > limit || y.abs() > limit)
            .count();
        if off > 0 {
            tracing::warn!(
                "prior map {}: {off} nodes lie off the detector and are left out",
                prior.display()
            );
        }
        for (x, y, d) in grid
            .nodes()
            .filter(|(x, y, _)| x.abs() <= limit && y.abs() <= limit)
        {
            model.learn_prior(
                &Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: d,
                },
                weight,
            );
        }
        model.refresh();
        tracing::info!(
            "seeded the model with the prior map {} ({} nodes)",
            prior.display(),
            grid.nodes().count()
        );
    }
    Ok(model)
}

/// The S-curve term (`model.s_curve`), seeded by the coefficients `calibrate --s-curve` wrote
/// beside the prior map when there are some (as much weight as the whole prior map).
pub(super) fn phase_model(settings: &Settings) -> Result<Option<PhaseModel>, DaemonError> {
    let Some(harmonics) = settings.s_curve_harmonics else {
        return Ok(None);
    };
    let beside = settings.model_file.prior_grid.as_deref().map(s_curve_path);
    if let Some(path) = beside.filter(|p| p.exists()) {
        let grid = settings
            .model_file
            .prior_grid
            .as_deref()
            .map(DistortionGrid::read_csv);
        let nodes = grid.transpose()?.map_or(1, |g| g.nodes().count());
        let weight = settings.model_file.prior_weight * nodes as f64;
        let model = PhaseModel::seeded_from_csv(harmonics, &path, weight)?;
        tracing::info!(
            "S-curve term seeded from {} (first harmonic {:.4}, {:.4} px)",
            path.display(),
            model.amplitude_px(1)[0],
            model.amplitude_px(1)[1]
        );
        return Ok(Some(model));
    }
    Ok(PhaseModel::new(harmonics).ok())
}

/// Refuse a prior map with an offset (either axis, or not finite) beyond `bound_px`: taken at
/// face value it would move corrected centroids off the detector while the attitude still
/// looked fine. The error names the file and the first such node.
pub(super) fn check_prior_bound(
    grid: &DistortionGrid,
    path: &std::path::Path,
    bound_px: f64,
) -> Result<(), DaemonError> {
    match grid
        .nodes()
        .find(|(_, _, d)| d.iter().any(|v| v.is_nan() || v.abs() > bound_px))
    {
        Some((x_px, y_px, [dx_px, dy_px])) => Err(DaemonError::PriorBound {
            path: path.to_path_buf(),
            x_px,
            y_px,
            dx_px,
            dy_px,
            bound_px,
        }),
        None => Ok(()),
    }
}
