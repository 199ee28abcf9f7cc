//! `calibrate --estimator auto`: every candidate estimator is fitted and ranked by the same
//! leave-one-out error, the RMS over samples and both axes of `Y_i - Y_hat_(-i)(X_i)`
//! (`protocols/csv-formats.md`, "Estimator selection"):
//! - the exact GRNN (eq 20-21) at the sigma its own leave-one-out search picks (the `j = i`
//!   term left out of eq 20-21's sums: exact),
//! - the local-linear variant at its own leave-one-out sigma (the same, for the weighted plane),
//! - the exact Gaussian process ([`crate::grnn::gp`]) with marginal-likelihood hyperparameters,
//!   its leave-one-out residuals in closed form (Rasmussen and Williams eq 5.12),
//! - the same GP with a Legendre trend as its mean function (universal kriging, `gp-trend`),
//!   the trend's degree by PRESS, its leave-one-out residuals in closed form (Dubrule 1983).
//!
//! The candidate with the lowest leave-one-out RMS is used.

use crate::grnn::exact::ExactGrnn;
use crate::grnn::gp::{GaussianProcess, GpError, GpOptions};
use crate::grnn::local_linear::{cross_validate_local_linear, LocalLinearGrnn};
use crate::grnn::sigma::{cross_validate, CvResult};
use crate::grnn::{ErrorEstimator, Sample};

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
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    let Some(grnn_cv) = cross_validate(model, min_px, max_px) else {
        return Ok(None);
    };
    let Some(ll_cv) = cross_validate_local_linear(model, min_px, max_px, threads) else {
        return Ok(None);
    };
    let gp = GaussianProcess::fit(samples, model.scale(), &gp_options.without_trend())?;
    let gp_trend = GaussianProcess::fit(samples, model.scale(), &gp_options.with_trend())?;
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
