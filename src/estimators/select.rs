//! `calibrate --estimator auto`: every candidate estimator is fitted and ranked by the same
//! leave-one-out error, the RMS over samples and both axes of `Y_i - Y_hat_(-i)(X_i)`
//! (`protocols/csv-formats.md`, "Estimator selection"):
//! - the exact GRNN (eq 20-21) at the sigma its own leave-one-out search picks (the `j = i`
//!   term left out of eq 20-21's sums: exact),
//! - the local-linear variant at its own leave-one-out sigma (the same, for the weighted plane),
//! - the exact Gaussian process ([`crate::estimators::gp`]) with marginal-likelihood
//!   hyperparameters, its leave-one-out residuals in closed form (Rasmussen and Williams eq 5.12),
//! - the same GP with a Legendre trend as its mean function (universal kriging, `gp-trend`),
//!   the trend's degree by PRESS, its leave-one-out residuals in closed form (Dubrule 1983).
//!
//! The candidate with the lowest leave-one-out RMS is used.
//!
//! [`paired_gain`] compares two candidates sample by sample on the same data, with a standard
//! error (the daemon's `model.estimator = auto` switches on it: [`crate::daemon`]).

use crate::estimators::gp::{GaussianProcess, GpError, GpHyper, GpOptions};
use crate::estimators::grnn::exact::ExactGrnn;
use crate::estimators::grnn::sigma::{cross_validate, CvResult};
use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::Sample;
use crate::estimators::local_linear::{cross_validate_local_linear, LocalLinearGrnn};

/// One ranked candidate.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// `exact`, `local-linear`, `gp` or `gp-trend` (the `--estimator` names).
    pub name: &'static str,
    /// Leave-one-out RMS, px.
    pub loo_rms_px: f64,
    /// The parameters it was fitted with, `key=value` pairs separated by `;`.
    pub parameters: String,
}

/// Every candidate and the one picked.
#[derive(Debug, Clone, PartialEq)]
pub struct Selection {
    pub candidates: Vec<Candidate>,
    /// Index into `candidates` of the lowest leave-one-out RMS.
    pub chosen: usize,
}

impl Selection {
    /// The picked candidate.
    pub fn chosen(&self) -> &Candidate {
        &self.candidates[self.chosen]
    }

    /// The selection as the CSV of `protocols/csv-formats.md` ("Estimator selection").
    pub fn to_csv(&self) -> String {
        let mut text = String::from("estimator,loo_rms_px,chosen,parameters\n");
        for (k, c) in self.candidates.iter().enumerate() {
            text.push_str(&format!(
                "{},{:.8},{},{}\n",
                c.name,
                c.loo_rms_px,
                u8::from(k == self.chosen),
                c.parameters
            ));
        }
        text
    }
}

/// The parameters of a fitted GP as `key=value;...`.
pub fn gp_parameters(gp: &GaussianProcess) -> String {
    let mut parts = Vec::new();
    for (axis, name) in ["x", "y"].iter().enumerate() {
        let h = gp.hyper(axis);
        parts.push(format!(
            "length_{name}_px={:.3};signal_sd_{name}_px={:.5};noise_sd_{name}_px={:.5}",
            h.length_px,
            h.signal_var_px2.sqrt(),
            h.noise_var_px2.sqrt()
        ));
    }
    if let Some(t) = gp.trend() {
        parts.push(format!("trend_degree={}", t.degree()));
    }
    parts.push(format!(
        "n_exact={};n_hyperfit={}",
        gp.len(),
        gp.fit_subsample_used()
    ));
    parts.join(";")
}

/// A fitted estimator that can be shared across threads.
pub type Fitted = Box<dyn ErrorEstimator + Send + Sync>;

/// What [`select`] gives: the picked estimator, the ranking, and the GRNN's own sigma search.
pub struct Outcome {
    pub fitted: Fitted,
    pub selection: Selection,
    pub grnn_cv: CvResult,
}

/// Every candidate fitted, in the order of [`Selection::candidates`].
pub struct AllCandidates {
    pub fitted: Vec<Fitted>,
    pub selection: Selection,
    pub grnn_cv: CvResult,
    /// The hyperparameters per axis the `gp` and the `gp-trend` candidate used.
    pub gp_hyper: [[GpHyper; 2]; 2],
}

/// Fit every candidate on `model`'s samples and rank them by leave-one-out RMS. The sigma
/// range `min_px..max_px` is searched by the GRNN and by the local-linear variant, each for its own
/// sigma (`min_px == max_px` for a fixed sigma). `None` with fewer than 4 samples (the
/// local-linear search needs them).
pub fn fit_candidates(
    model: &ExactGrnn,
    samples: &[Sample],
    min_px: f64,
    max_px: f64,
    gp_options: &GpOptions,
) -> Result<Option<AllCandidates>, GpError> {
    fit_candidates_with(
        model,
        samples,
        min_px,
        max_px,
        &gp_options.without_trend(),
        &gp_options.with_trend(),
    )
}

/// [`fit_candidates`] with the options of the `gp` and the `gp-trend` candidate given apart
/// (for example each with its own fixed hyperparameters).
pub fn fit_candidates_with(
    model: &ExactGrnn,
    samples: &[Sample],
    min_px: f64,
    max_px: f64,
    gp_options: &GpOptions,
    gp_trend_options: &GpOptions,
) -> Result<Option<AllCandidates>, GpError> {
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    let Some(grnn_cv) = cross_validate(model, min_px, max_px) else {
        return Ok(None);
    };
    let Some(ll_cv) = cross_validate_local_linear(model, min_px, max_px, threads) else {
        return Ok(None);
    };
    let gp = GaussianProcess::fit(samples, model.scale(), gp_options)?;
    let gp_trend = GaussianProcess::fit(samples, model.scale(), gp_trend_options)?;
    let gp_hyper = [
        [gp.hyper(0), gp.hyper(1)],
        [gp_trend.hyper(0), gp_trend.hyper(1)],
    ];
    let candidates = vec![
        Candidate {
            name: "exact",
            loo_rms_px: grnn_cv.best.loo_rms_px,
            parameters: format!("sigma_px={:.3}", grnn_cv.best.sigma_px),
        },
        Candidate {
            name: "local-linear",
            loo_rms_px: ll_cv.best.loo_rms_px,
            parameters: format!("sigma_px={:.3}", ll_cv.best.sigma_px),
        },
        Candidate {
            name: "gp",
            loo_rms_px: gp.loo_rms_px(),
            parameters: gp_parameters(&gp),
        },
        Candidate {
            name: "gp-trend",
            loo_rms_px: gp_trend.loo_rms_px(),
            parameters: gp_parameters(&gp_trend),
        },
    ];
    let chosen = candidates
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.loo_rms_px.total_cmp(&b.1.loo_rms_px))
        .map_or(0, |(k, _)| k);
    let mut grnn = model.clone();
    grnn.set_sigma_px(grnn_cv.best.sigma_px);
    let mut ll = model.clone();
    ll.set_sigma_px(ll_cv.best.sigma_px);
    Ok(Some(AllCandidates {
        fitted: vec![
            Box::new(grnn),
            Box::new(LocalLinearGrnn::new(ll)),
            Box::new(gp),
            Box::new(gp_trend),
        ],
        selection: Selection { candidates, chosen },
        grnn_cv,
        gp_hyper,
    }))
}

/// [`fit_candidates`], keeping only the best by leave-one-out RMS.
pub fn select(
    model: &ExactGrnn,
    samples: &[Sample],
    min_px: f64,
    max_px: f64,
    gp_options: &GpOptions,
) -> Result<Option<Outcome>, GpError> {
    let Some(all) = fit_candidates(model, samples, min_px, max_px, gp_options)? else {
        return Ok(None);
    };
    let chosen = all.selection.chosen;
    let fitted = all
        .fitted
        .into_iter()
        .nth(chosen)
        .ok_or(GpError::NoOptimum)?;
    Ok(Some(Outcome {
        fitted,
        selection: all.selection,
        grnn_cv: all.grnn_cv,
    }))
}

/// How much better a candidate estimator predicts than the current one on the same samples:
/// the paired difference of their cross-validated squared errors. Two scores on the same noisy
/// targets share the noise, so their difference is far better determined than either score
/// (the noise variance cancels in `e_a^2 - e_b^2` but not in `e_a^2`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairedGain {
    /// Mean over samples of `|e_current|^2 - |e_candidate|^2` (both axes summed), px^2:
    /// positive where the candidate predicts the held-out targets better.
    pub mean_px2: f64,
    /// The mean's standard error, px^2, robust to correlation within each cluster of every
    /// clustering given (multiway clustering, Cameron, Gelbach and Miller 2011).
    pub se_px2: f64,
    /// Samples paired (both errors finite).
    pub samples: usize,
}

impl PairedGain {
    /// The gain in standard errors; with a standard error of 0 (errors that differ by a
    /// constant), infinite of the gain's sign, or 0 for identical errors.
    pub fn z(&self) -> f64 {
        if self.se_px2 > 0.0 {
            self.mean_px2 / self.se_px2
        } else if self.mean_px2 == 0.0 {
            0.0
        } else {
            f64::INFINITY.copysign(self.mean_px2)
        }
    }
}

/// The paired gain of `candidate` over `current` (per-sample squared errors, same samples in
/// the same order), with a standard error that allows any correlation inside a cluster of each
/// clustering in `clusterings` (one key per sample each, e.g. the exposure a sample came from and
/// the detector block it lies in: errors of one exposure share its reference attitude's error, and
/// cross-validated errors of neighbouring samples share the noise of the samples both predictions
/// rest on). Without clusterings the samples are taken as independent. The variance is the
/// inclusion-exclusion over the clusterings of the one-way cluster-robust variances (clusters by
/// the tuple of keys of each subset of the clusterings), each with the small-sample factor
/// `G / (G - 1)`; where that sum is not positive, the largest one-way variance. `None` with fewer
/// than 2 paired samples.
pub fn paired_gain(
    current: &[f64],
    candidate: &[f64],
    clusterings: &[&[u64]],
) -> Option<PairedGain> {
    let paired: Vec<usize> = (0..current.len().min(candidate.len()))
        .filter(|&i| current[i].is_finite() && candidate[i].is_finite())
        .collect();
    let n = paired.len();
    if n < 2 {
        return None;
    }
    let d: Vec<f64> = paired.iter().map(|&i| current[i] - candidate[i]).collect();
    let mean = d.iter().sum::<f64>() / n as f64;
    // The variance of the mean with clusters keyed by `key(k)` (k indexes `paired`).
    let clustered = |key: &dyn Fn(usize) -> Vec<u64>| -> f64 {
        let mut sums: std::collections::HashMap<Vec<u64>, f64> = std::collections::HashMap::new();
        for (k, dk) in d.iter().enumerate() {
            *sums.entry(key(k)).or_insert(0.0) += dk - mean;
        }
        let g = sums.len() as f64;
        if g < 2.0 {
            return f64::NAN;
        }
        g / (g - 1.0) * sums.values().map(|s| s * s).sum::<f64>() / (n * n) as f64
    };
    let ways = clusterings.len().min(16);
    let variance = if ways == 0 {
        clustered(&|k| vec![k as u64])
    } else {
        let mut total = 0.0;
        let mut one_way_max = f64::NAN;
        for subset in 1u32..(1 << ways) {
            let members: Vec<usize> = (0..ways).filter(|w| subset & (1 << w) != 0).collect();
            let v = clustered(&|k| {
                members
                    .iter()
                    .map(|&w| clusterings[w].get(paired[k]).copied().unwrap_or(u64::MAX))
                    .collect()
            });
            if members.len() == 1 {
                one_way_max = one_way_max.max(v);
            }
            total += if members.len() % 2 == 1 { v } else { -v };
        }
        if total > 0.0 {
            total
        } else {
            one_way_max
        }
    };
    Some(PairedGain {
        mean_px2: mean,
        se_px2: variance.max(0.0).sqrt(),
        samples: n,
    })
}
