//! An exact Gaussian process (kriging) estimator of the error profile: beyond the paper, the
//! strongest smoother this project has, kept beside the GRNN of eq 20-21.
//!
//! Each output axis `Y1`, `Y2` (eq 25-26) is modelled on its own as a constant (the sample mean)
//! plus a zero-mean GP with the kernel
//! `k(a, b) = s exp(-|a - b|^2 / 2 l^2) + w [a = b]` (RBF plus white noise: signal variance
//! `s`, length scale `l`, noise variance `w`), over the same scaled inputs as the GRNN (eq 16,
//! 22). With `K` the kernel matrix of the samples and `alpha = K^-1 (y - mean)`
//! (Rasmussen and Williams 2006, eq 2.25-2.26, 2.30):
//! - posterior mean `m(x) = mean + k(x)^T alpha`,
//! - posterior variance of the latent function `s - k(x)^T K^-1 k(x)`,
//! - log marginal likelihood `-y^T alpha / 2 - sum log L_ii - n log(2 pi) / 2`, `K = L L^T`,
//! - leave-one-out residual in closed form (R&W eq 5.12):
//!   `y_i - m_(-i)(x_i) = alpha_i / [K^-1]_ii`.
//!
//! With [`GpOptions::trend_max_degree`] the constant becomes a mean function: universal kriging
//! with a 2-D Legendre polynomial trend ([`Trend`], R&W section 2.7, eq 2.42 with a vague prior
//! on its coefficients), its degree chosen by PRESS, the hyperparameters fitted on the residuals
//! of the trend's least-squares fit, the coefficients by generalised least squares, and the
//! leave-one-out residuals in closed form (Dubrule 1983): `[P y]_i / P_ii`,
//! `P = K^-1 - K^-1 Phi (Phi^T K^-1 Phi)^-1 Phi^T K^-1`. The polynomial carries what grows
//! steeply into the corners and past the last samples; the GP what the polynomial leaves.
//!
//! Hyperparameters are chosen by maximising the marginal likelihood (R&W section 5.4.1). The
//! signal variance has a closed-form optimum given the other two (`s = y^T A^-1 y / n` with
//! `K = s A`), so the search runs over `(log l, log w/s)` with analytic gradients (R&W eq 5.9):
//! BFGS with a backtracking line search, restarted from three length scales, best kept. Each
//! step needs `K^-1` in full, so it runs on a random subsample of at most
//! [`GpOptions::fit_subsample`] samples; the final solve uses every sample up to
//! [`GpOptions::max_exact`] (above that, a stated random subsample of that size).
//!
//! The dense linear algebra is blocked so that almost all of the `O(n^3)` work is matrix
//! products (nalgebra's, which call `matrixmultiply`): a right-looking Cholesky and an in-place
//! triangular inverse (the LAPACK `potrf`/`trtri` algorithms). The two axes are fitted on two
//! threads. Memory is one `n x n` matrix per axis (160 MB at n = 4 500; 800 MB at 10^4).

use crate::estimators::interface::ErrorEstimator;

use crate::estimators::interface::InputScale;

use crate::estimators::interface::Sample;
use crate::measurement::covariates::Covariates;
use crate::support::polynomial::legendre;
use crate::support::rng::SimRng;
use nalgebra::{DMatrixView, DMatrixViewMut};
use thiserror::Error;

/// Kernel hyperparameters of one output axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpHyper {
    /// Signal variance `s`, px^2.
    pub signal_var_px2: f64,
    /// Length scale `l` of the RBF kernel in scaled input space, px.
    pub length_px: f64,
    /// White noise variance `w`, px^2.
    pub noise_var_px2: f64,
}

impl GpHyper {
    fn is_valid(&self) -> bool {
        [self.signal_var_px2, self.length_px, self.noise_var_px2]
            .iter()
            .all(|v| v.is_finite() && *v > 0.0)
    }
}

/// How the GP is fitted.
#[derive(Debug, Clone, PartialEq)]
pub struct GpOptions {
    /// Fixed hyperparameters per axis, or `None` to maximise the marginal likelihood.
    pub hyper: Option<[GpHyper; 2]>,
    /// Most samples the hyperparameter search uses (a random subsample above it).
    pub fit_subsample: usize,
    /// Most samples of the final exact solve (a random subsample above it).
    pub max_exact: usize,
    /// Keep the inverse Cholesky factor for [`GaussianProcess::posterior_variance`]
    /// (one more `n x n` matrix per axis).
    pub keep_variance: bool,
    /// Seed of the subsample draws.
    pub seed: u64,
    /// Mean function: `None` for the constant sample mean (the model scikit-learn fits), or
    /// `Some(D)` for universal kriging with a 2-D Legendre trend of total degree at most `D`,
    /// its degree chosen by PRESS (see [`Trend`]).
    pub trend_max_degree: Option<usize>,
}

impl Default for GpOptions {
    /// Fitted hyperparameters on up to 1 500 samples, exact solve up to 10 000, no variance,
    /// constant mean.
    fn default() -> Self {
        Self {
            hyper: None,
            fit_subsample: 1500,
            max_exact: 10_000,
            keep_variance: false,
            seed: 1,
            trend_max_degree: None,
        }
    }
}

/// Largest trend degree `gp-trend` searches (66 terms): enough for the smooth optical
/// distortions of the test shapes; PRESS picks lower ones when they predict better.
pub const DEFAULT_TREND_MAX_DEGREE: usize = 10;

impl GpOptions {
    /// These options with the constant mean (the model scikit-learn fits).
    pub fn without_trend(&self) -> Self {
        Self {
            trend_max_degree: None,
            ..self.clone()
        }
    }

    /// These options with a Legendre trend (their own maximum degree, else
    /// [`DEFAULT_TREND_MAX_DEGREE`]).
    pub fn with_trend(&self) -> Self {
        Self {
            trend_max_degree: Some(self.trend_max_degree.unwrap_or(DEFAULT_TREND_MAX_DEGREE)),
            ..self.clone()
        }
    }
}

/// A GP that could not be fitted.
#[derive(Debug, Error, PartialEq)]
pub enum GpError {
    #[error("a Gaussian process needs at least 3 samples, have {0}")]
    TooFewSamples(usize),
    #[error("GP hyperparameters must be positive and finite: {0:?}")]
    Hyper(GpHyper),
    #[error("the GP kernel matrix is not positive definite (column {0})")]
    NotPositiveDefinite(usize),
    #[error("no starting point of the marginal-likelihood search gave a finite value")]
    NoOptimum,
    #[error("the generalised least-squares system of the GP trend is singular")]
    TrendSingular,
}

/// One fitted output axis.
#[derive(Debug, Clone)]
struct AxisFit {
    hyper: GpHyper,
    mean: f64,
    /// `K^-1 (y - mean)` (px^-1 scaled back to px by the kernel: `m = mean + k^T coef`).
    coef: Vec<f64>,
    /// Closed-form leave-one-out residuals `y_i - m_(-i)(x_i)` (eq 5.12).
    loo: Vec<f64>,
    log_marginal_likelihood: f64,
    /// `L^-1` of `A = K / s` (column-major, lower), when variance is kept.
    inverse_factor: Option<Vec<f64>>,
    /// Marginal-likelihood evaluations the hyperparameter search made (0 when fixed).
    evaluations: usize,
    /// The trend coefficients (universal kriging), `None` for the constant mean.
    trend: Option<AxisTrend>,
}

/// The fitted trend of one axis: `beta` and, when variance is kept, what the trend's share of
/// the posterior variance needs.
#[derive(Debug, Clone)]
struct AxisTrend {
    /// Generalised least-squares coefficients, one per [`Trend`] term.
    beta: Vec<f64>,
    /// `A^-1 Phi` (column-major `n x m`) and `(Phi^T A^-1 Phi)^-1` (`m x m`), `A = K / s`.
    variance_terms: Option<(Vec<f64>, Vec<f64>)>,
}

/// Outputs within this of their mean (px) make a constant axis: the GP is its mean, with zero
/// variance and zero leave-one-out residuals (no likelihood to maximise).
const CONSTANT_AXIS_PX: f64 = 1e-12;

impl AxisFit {
    fn constant(mean: f64, n: usize) -> Self {
        Self {
            hyper: GpHyper {
                signal_var_px2: 0.0,
                length_px: 1.0,
                noise_var_px2: 0.0,
            },
            mean,
            coef: vec![0.0; n],
            loo: vec![0.0; n],
            log_marginal_likelihood: f64::INFINITY,
            inverse_factor: None,
            evaluations: 0,
            trend: None,
        }
    }
}

/// The exact GP estimator, both axes.
#[derive(Debug, Clone)]
pub struct GaussianProcess {
    scale: InputScale,
    dims: usize,
    /// Training inputs, row by row, `dims` values each.
    inputs: Vec<f64>,
    axes: [AxisFit; 2],
    /// The mean function's basis (universal kriging), `None` for the constant mean.
    trend: Option<Trend>,
    samples_given: usize,
    fit_subsample_used: usize,
}

impl GaussianProcess {
    /// Fit both axes to the samples (on two threads).
    pub fn fit(
        samples: &[Sample],
        scale: InputScale,
        options: &GpOptions,
    ) -> Result<Self, GpError> {
        let n_all = samples.len();
        if n_all < 3 {
            return Err(GpError::TooFewSamples(n_all));
        }
        if let Some(h) = options.hyper.iter().flatten().find(|h| !h.is_valid()) {
            return Err(GpError::Hyper(*h));
        }
        let dims = if scale.uses_covariates() { 5 } else { 2 };
        let row = |s: &Sample| -> [f64; 5] {
            let c = scale.scaled_covariates(&s.covariates);
            [s.x_meas_px, s.y_meas_px, c[0], c[1], c[2]]
        };
        let mut rng = SimRng::new(options.seed);
        let exact_set = subsample(n_all, options.max_exact.max(3), &mut rng);
        let fit_set: Vec<usize> =
            subsample(exact_set.len(), options.fit_subsample.max(3), &mut rng)
                .into_iter()
                .map(|k| exact_set[k])
                .collect();
        let gather = |set: &[usize]| -> Vec<f64> {
            set.iter()
                .flat_map(|&i| row(&samples[i])[..dims].to_vec())
                .collect()
        };
        let inputs = gather(&exact_set);
        let fit_inputs = gather(&fit_set);
        let outputs = |set: &[usize], axis: usize| -> Vec<f64> {
            set.iter().map(|&i| samples[i].error_px[axis]).collect()
        };
        // The trend's degree by PRESS on both axes, and its ordinary least-squares coefficients
        // (whose residuals the hyperparameter search sees).
        let trend = options.trend_max_degree.and_then(|max_degree| {
            let half_px = inputs
                .chunks_exact(dims)
                .fold(1.0f64, |m, r| m.max(r[0].abs()).max(r[1].abs()));
            let ys = [outputs(&exact_set, 0), outputs(&exact_set, 1)];
            choose_trend(&inputs, dims, [&ys[0], &ys[1]], max_degree, half_px)
        });
        let design = trend.as_ref().map(|(t, _)| t.design(&inputs, dims));
        let fit_axis = |axis: usize| -> Result<AxisFit, GpError> {
            let y = outputs(&exact_set, axis);
            let mean = y.iter().sum::<f64>() / y.len() as f64;
            let centred: Vec<f64> = y.iter().map(|v| v - mean).collect();
            if centred.iter().all(|v| v.abs() <= CONSTANT_AXIS_PX) {
                return Ok(AxisFit::constant(mean, centred.len()));
            }
            let (hyper, evaluations) = match options.hyper {
                Some(h) => (h[axis], 0),
                None => {
                    let yf: Vec<f64> = match &trend {
                        None => outputs(&fit_set, axis).iter().map(|v| v - mean).collect(),
                        Some((t, ols)) => outputs(&fit_set, axis)
                            .iter()
                            .zip(fit_inputs.chunks_exact(dims))
                            .map(|(v, r)| v - dot(&t.basis(r[0], r[1]), &ols[axis]))
                            .collect(),
                    };
                    maximise_marginal_likelihood(&fit_inputs, dims, &yf)?
                }
            };
            // Fitted hyperparameters: the signal variance is re-profiled on the full set at the
            // chosen l and w/s.
            let (target, trend_design) = match (&trend, &design) {
                (Some((t, _)), Some(phi)) => (y.clone(), Some((t.terms.len(), phi.as_slice()))),
                _ => (centred, None),
            };
            solve_axis(
                &inputs,
                dims,
                &target,
                hyper,
                options.hyper.is_none(),
                options.keep_variance,
                trend_design,
            )
            .map(|mut fit| {
                fit.mean = if trend_design.is_some() { 0.0 } else { mean };
                fit.evaluations = evaluations;
                fit
            })
        };
        let (a0, a1) = std::thread::scope(|scope| {
            let h = scope.spawn(|| fit_axis(1));
            let a0 = fit_axis(0);
            let a1 = h.join().unwrap_or(Err(GpError::NoOptimum));
            (a0, a1)
        });
        Ok(Self {
            scale,
            dims,
            inputs,
            axes: [a0?, a1?],
            trend: trend.map(|(t, _)| t),
            samples_given: n_all,
            fit_subsample_used: fit_set.len(),
        })
    }

    /// The hyperparameters of axis 0 (`Y1`) or 1 (`Y2`).
    pub fn hyper(&self, axis: usize) -> GpHyper {
        self.axes[axis].hyper
    }

    /// The log marginal likelihood of axis `axis` at its hyperparameters, over the samples of the
    /// exact solve (with the constant mean subtracted); infinite for a constant axis.
    pub fn log_marginal_likelihood(&self, axis: usize) -> f64 {
        self.axes[axis].log_marginal_likelihood
    }

    /// The closed-form leave-one-out residuals of axis `axis` (eq 5.12), px.
    pub fn loo_residuals(&self, axis: usize) -> &[f64] {
        &self.axes[axis].loo
    }

    /// RMS over samples and both axes of the leave-one-out residuals, px (the measure of
    /// [`crate::estimators::grnn::sigma::CvPoint::loo_rms_px`]).
    pub fn loo_rms_px(&self) -> f64 {
        let sum: f64 = self
            .axes
            .iter()
            .flat_map(|a| a.loo.iter())
            .map(|r| r * r)
            .sum();
        (sum / (2 * self.axes[0].loo.len()) as f64).sqrt()
    }

    /// Samples in the exact solve (all of them up to [`GpOptions::max_exact`]).
    pub fn len(&self) -> usize {
        self.axes[0].coef.len()
    }

    /// Whether the model holds no sample (never true for a fitted model).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Samples given to [`Self::fit`].
    pub fn samples_given(&self) -> usize {
        self.samples_given
    }

    /// Samples the hyperparameter search used.
    pub fn fit_subsample_used(&self) -> usize {
        self.fit_subsample_used
    }

    /// The mean function (universal kriging), `None` for the constant mean.
    pub fn trend(&self) -> Option<&Trend> {
        self.trend.as_ref()
    }

    /// Marginal-likelihood evaluations of the hyperparameter search, per axis.
    pub fn evaluations(&self) -> [usize; 2] {
        [self.axes[0].evaluations, self.axes[1].evaluations]
    }

    /// For batched posterior variances ([`crate::estimators::uncertainty`]): the training inputs
    /// (row-major, `dims` values each), `dims`, and axis `axis`'s `L^-1` (column-major `n x n`,
    /// lower) when the model was fitted with [`GpOptions::keep_variance`].
    pub fn variance_parts(&self, axis: usize) -> (&[f64], usize, Option<&[f64]>) {
        let factor = self.axes[axis].inverse_factor.as_deref();
        (&self.inputs, self.dims, factor)
    }

    /// The trend's share of axis `axis`'s posterior variance at a query, in units of the signal
    /// variance (R&W eq 2.42: `R^T (Phi^T A^-1 Phi)^-1 R`, `R = phi(x) - (A^-1 Phi)^T r`), for
    /// the kernel vector `r` between the query and the training inputs; 0 without a trend,
    /// `None` when a trend was fitted without its variance kept. For batched variances
    /// ([`crate::estimators::uncertainty`]), which add it to `1 - |L^-1 r|^2` as
    /// [`Self::posterior_variance`] does.
    pub fn trend_variance_share(
        &self,
        axis: usize,
        x_px: f64,
        y_px: f64,
        r: &[f64],
    ) -> Option<f64> {
        match (&self.trend, &self.axes[axis].trend) {
            (None, _) | (_, None) => Some(0.0),
            (
                Some(t),
                Some(AxisTrend {
                    variance_terms: Some((w, minv)),
                    ..
                }),
            ) => {
                let (m, n) = (t.terms.len(), r.len());
                let phi = t.basis(x_px, y_px);
                let rr: Vec<f64> = (0..m)
                    .map(|a| phi[a] - dot(&w[a * n..(a + 1) * n], r))
                    .collect();
                Some(
                    (0..m)
                        .map(|a| rr[a] * (0..m).map(|b| minv[a + b * m] * rr[b]).sum::<f64>())
                        .sum(),
                )
            }
            _ => None,
        }
    }

    fn query_row(&self, x_px: f64, y_px: f64, p: &Covariates) -> [f64; 5] {
        let c = self.scale.scaled_covariates(p);
        [x_px, y_px, c[0], c[1], c[2]]
    }

    /// Squared distances from a query to every training input.
    fn distances(&self, q: &[f64; 5]) -> Vec<f64> {
        self.inputs
            .chunks_exact(self.dims)
            .map(|r| r.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum())
            .collect()
    }

    /// Posterior variance of the latent error profile per axis at a query (px^2), `None` unless
    /// the model was fitted with [`GpOptions::keep_variance`]. Add the noise variance for the
    /// predictive variance of a new observation.
    pub fn posterior_variance(&self, x_px: f64, y_px: f64, p: &Covariates) -> Option<[f64; 2]> {
        let d2 = self.distances(&self.query_row(x_px, y_px, p));
        let n = d2.len();
        let mut out = [0.0; 2];
        for (slot, axis) in out.iter_mut().zip(&self.axes) {
            if axis.hyper.signal_var_px2 == 0.0 {
                continue;
            }
            let x = axis.inverse_factor.as_ref()?;
            let inv = 1.0 / (2.0 * axis.hyper.length_px * axis.hyper.length_px);
            let r: Vec<f64> = d2.iter().map(|d| (-d * inv).exp()).collect();
            // |L^-1 r|^2, L^-1 lower triangular, column-major: accumulate column by column.
            let mut v = vec![0.0; n];
            for (j, rj) in r.iter().enumerate() {
                if *rj == 0.0 {
                    continue;
                }
                let col = &x[j * n..(j + 1) * n];
                for i in j..n {
                    v[i] += col[i] * rj;
                }
            }
            let q: f64 = v.iter().map(|t| t * t).sum();
            // The trend's share (R&W eq 2.42): s R^T (Phi^T A^-1 Phi)^-1 R with
            // R = phi(x) - (A^-1 Phi)^T r.
            let trend_part = match (&self.trend, &axis.trend) {
                (None, None) => 0.0,
                (
                    Some(t),
                    Some(AxisTrend {
                        variance_terms: Some((w, minv)),
                        ..
                    }),
                ) => {
                    let m = t.terms.len();
                    let phi = t.basis(x_px, y_px);
                    let rr: Vec<f64> = (0..m)
                        .map(|a| phi[a] - dot(&w[a * n..(a + 1) * n], &r))
                        .collect();
                    (0..m)
                        .map(|a| rr[a] * (0..m).map(|b| minv[a + b * m] * rr[b]).sum::<f64>())
                        .sum()
                }
                _ => return None,
            };
            *slot = (axis.hyper.signal_var_px2 * (1.0 - q + trend_part)).max(0.0);
        }
        Some(out)
    }
}

impl ErrorEstimator for GaussianProcess {
    fn estimate(&self, x_meas_px: f64, y_meas_px: f64, p: &Covariates) -> Option<[f64; 2]> {
        let d2 = self.distances(&self.query_row(x_meas_px, y_meas_px, p));
        let phi = self.trend.as_ref().map(|t| t.basis(x_meas_px, y_meas_px));
        let mut out = [0.0; 2];
        for (slot, axis) in out.iter_mut().zip(&self.axes) {
            let base = match (&phi, &axis.trend) {
                (Some(phi), Some(t)) => dot(phi, &t.beta),
                _ => axis.mean,
            };
            let inv = 1.0 / (2.0 * axis.hyper.length_px * axis.hyper.length_px);
            let s = axis.hyper.signal_var_px2;
            let dot: f64 = d2
                .iter()
                .zip(&axis.coef)
                .map(|(d, c)| (-d * inv).exp() * c)
                .sum();
            *slot = base + s * dot;
        }
        out.iter().all(|v| v.is_finite()).then_some(out)
    }
}

/// `count` distinct indices of `0..n` drawn at random, in increasing order (all of them when
/// `count >= n`).
fn subsample(n: usize, count: usize, rng: &mut SimRng) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    if count >= n {
        return idx;
    }
    for k in 0..count {
        let j = k + rng.below((n - k) as u64) as usize;
        idx.swap(k, j);
    }
    idx.truncate(count);
    idx.sort_unstable();
    idx
}

/// Pairwise squared distances, column-major `n x n` (symmetric).
fn pairwise_distances(inputs: &[f64], dims: usize) -> Vec<f64> {
    let n = inputs.len() / dims;
    let mut d2 = vec![0.0; n * n];
    for j in 0..n {
        let b = &inputs[j * dims..(j + 1) * dims];
        for i in j..n {
            let a = &inputs[i * dims..(i + 1) * dims];
            let v: f64 = a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum();
            d2[i + j * n] = v;
            d2[j + i * n] = v;
        }
    }
    d2
}

/// `A = R + g I` with `R_ij = exp(-d_ij^2 / 2 l^2)`: the kernel matrix divided by `s`, lower
/// triangle (the upper one is zero).
fn scaled_kernel(d2: &[f64], n: usize, length_px: f64, g: f64) -> Vec<f64> {
    let inv = 1.0 / (2.0 * length_px * length_px);
    let mut a = vec![0.0; n * n];
    for j in 0..n {
        for i in j..n {
            a[i + j * n] = (-d2[i + j * n] * inv).exp();
        }
        a[j + j * n] += g;
    }
    a
}

/// [`scaled_kernel`] straight from the inputs (no distance matrix: one `n x n` matrix in memory).
fn kernel_from_inputs(inputs: &[f64], dims: usize, length_px: f64, g: f64) -> Vec<f64> {
    let n = inputs.len() / dims;
    let inv = 1.0 / (2.0 * length_px * length_px);
    let mut a = vec![0.0; n * n];
    for j in 0..n {
        let b = &inputs[j * dims..(j + 1) * dims];
        for i in j..n {
            let p = &inputs[i * dims..(i + 1) * dims];
            let d2: f64 = p.iter().zip(b).map(|(u, v)| (u - v) * (u - v)).sum();
            a[i + j * n] = (-d2 * inv).exp();
        }
        a[j + j * n] += g;
    }
    a
}

/// What one factorisation of `A = R + g I` gives.
struct Factored {
    /// `L^-1` in place (column-major, lower, upper zero).
    inverse_factor: Vec<f64>,
    /// `A^-1 y`.
    alpha: Vec<f64>,
    /// `sum log L_ii`.
    half_log_det: f64,
}

fn factor_and_solve(mut a: Vec<f64>, n: usize, y: &[f64]) -> Result<Factored, GpError> {
    cholesky_in_place(&mut a, n).map_err(GpError::NotPositiveDefinite)?;
    let half_log_det = (0..n).map(|i| a[i + i * n].ln()).sum();
    invert_lower_in_place(&mut a, n);
    // alpha = L^-T L^-1 y.
    let mut z = vec![0.0; n];
    for (j, yj) in y.iter().enumerate() {
        let col = &a[j * n..(j + 1) * n];
        for i in j..n {
            z[i] += col[i] * yj;
        }
    }
    let alpha: Vec<f64> = (0..n)
        .map(|j| {
            let col = &a[j * n..(j + 1) * n];
            (j..n).map(|i| col[i] * z[i]).sum()
        })
        .collect();
    Ok(Factored {
        inverse_factor: a,
        alpha,
        half_log_det,
    })
}

/// The final exact solve of one axis at the given hyperparameters; with `profile_signal` the
/// signal (and noise) variance is re-scaled to its closed-form optimum on these samples at the
/// given noise-to-signal ratio.
fn solve_axis(
    inputs: &[f64],
    dims: usize,
    y: &[f64],
    hyper: GpHyper,
    profile_signal: bool,
    keep_variance: bool,
    trend: Option<(usize, &[f64])>,
) -> Result<AxisFit, GpError> {
    let n = y.len();
    let g = hyper.noise_var_px2 / hyper.signal_var_px2;
    let f = factor_and_solve(kernel_from_inputs(inputs, dims, hyper.length_px, g), n, y)?;
    // `A^-1 (y - Phi beta)`, `(y - Phi beta)^T A^-1 (y - Phi beta)`, the degrees of freedom left
    // and the closed-form leave-one-out residuals (eq 5.12; for the trend, Dubrule's).
    let (coef_a, quad, dof, loo, axis_trend) = match trend {
        None => {
            let quad: f64 = y.iter().zip(&f.alpha).map(|(a, b)| a * b).sum();
            // [A^-1]_ii = |column i of L^-1|^2; K^-1 = A^-1 / s, alpha_K = alpha_A / s: s cancels.
            let loo: Vec<f64> = (0..n)
                .map(|i| f.alpha[i] / inverse_diagonal(&f.inverse_factor, n, i))
                .collect();
            (f.alpha.clone(), quad, n, loo, None)
        }
        Some((m, phi)) => {
            let u = universal_kriging(&f, n, y, m, phi, keep_variance)?;
            (
                u.coef_a,
                u.quad,
                n.saturating_sub(m).max(1),
                u.loo,
                Some(u.trend),
            )
        }
    };
    let s = if profile_signal {
        quad / dof as f64
    } else {
        hyper.signal_var_px2
    };
    let hyper = GpHyper {
        signal_var_px2: s,
        length_px: hyper.length_px,
        noise_var_px2: g * s,
    };
    let nf = n as f64;
    let log_marginal_likelihood = -0.5 * quad / s
        - f.half_log_det
        - 0.5 * nf * s.ln()
        - 0.5 * nf * (2.0 * std::f64::consts::PI).ln();
    // m(x) = mean + k^T K^-1 y = mean + s r^T (A^-1 y / s): keep A^-1 y / s so that the
    // prediction multiplies by s (the kernel's own scale).
    let coef: Vec<f64> = coef_a.iter().map(|a| a / s).collect();
    Ok(AxisFit {
        hyper,
        mean: 0.0,
        coef,
        loo,
        log_marginal_likelihood,
        inverse_factor: keep_variance.then_some(f.inverse_factor),
        evaluations: 0,
        trend: axis_trend,
    })
}

/// `[A^-1]_ii = |column i of L^-1|^2` (the factor lower triangular, column-major).
fn inverse_diagonal(inverse_factor: &[f64], n: usize, i: usize) -> f64 {
    inverse_factor[i * n + i..(i + 1) * n]
        .iter()
        .map(|v| v * v)
        .sum()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(p, q)| p * q).sum()
}

/// What the universal-kriging solve gives.
struct Universal {
    coef_a: Vec<f64>,
    quad: f64,
    loo: Vec<f64>,
    trend: AxisTrend,
}

/// Universal kriging from one factorisation of `A`: `beta = (Phi^T A^-1 Phi)^-1 Phi^T A^-1 y`
/// (R&W eq 2.42 with a vague prior), `A^-1 (y - Phi beta)`, and the leave-one-out residuals in
/// closed form (Dubrule 1983): `[P y]_i / P_ii` with
/// `P = A^-1 - A^-1 Phi (Phi^T A^-1 Phi)^-1 Phi^T A^-1`, where `P y = A^-1 (y - Phi beta)`.
/// `phi` is the column-major `n x m` design.
fn universal_kriging(
    f: &Factored,
    n: usize,
    y: &[f64],
    m: usize,
    phi: &[f64],
    keep_variance: bool,
) -> Result<Universal, GpError> {
    let x = &f.inverse_factor;
    // Z = L^-1 Phi; Phi^T A^-1 Phi = Z^T Z; W = A^-1 Phi = L^-T Z.
    let mut z = vec![0.0; n * m];
    gemm(
        &mut z,
        0,
        n,
        (x, 0, n, n, 1, n),
        (phi, 0, n, m, 1, n),
        1.0,
        0.0,
    );
    let mut w = vec![0.0; n * m];
    gemm(
        &mut w,
        0,
        n,
        (x, 0, n, n, n, 1),
        (&z, 0, n, m, 1, n),
        1.0,
        0.0,
    );
    let gram = nalgebra::DMatrix::from_fn(m, m, |a, b| {
        dot(&z[a * n..(a + 1) * n], &z[b * n..(b + 1) * n])
    });
    let rhs = nalgebra::DVector::from_fn(m, |a, _| dot(&phi[a * n..(a + 1) * n], &f.alpha));
    let chol = gram.cholesky().ok_or(GpError::TrendSingular)?;
    let beta = chol.solve(&rhs);
    let minv = chol.inverse();
    let mut coef_a = f.alpha.clone();
    for (a, b) in beta.iter().enumerate() {
        for (c, wv) in coef_a.iter_mut().zip(&w[a * n..(a + 1) * n]) {
            *c -= wv * b;
        }
    }
    let mut quad = 0.0;
    let mut loo = Vec::with_capacity(n);
    let mut wi = vec![0.0; m];
    for i in 0..n {
        let fitted: f64 = (0..m).map(|a| phi[i + a * n] * beta[a]).sum();
        quad += (y[i] - fitted) * coef_a[i];
        for (a, v) in wi.iter_mut().enumerate() {
            *v = w[i + a * n];
        }
        let trend_part: f64 = (0..m)
            .map(|a| wi[a] * (0..m).map(|b| minv[(a, b)] * wi[b]).sum::<f64>())
            .sum();
        let p_ii = inverse_diagonal(x, n, i) - trend_part;
        loo.push(coef_a[i] / p_ii);
    }
    Ok(Universal {
        coef_a,
        quad,
        loo,
        trend: AxisTrend {
            beta: beta.iter().copied().collect(),
            variance_terms: keep_variance.then(|| (w, minv.iter().copied().collect())),
        },
    })
}

/// The mean function of universal kriging (Rasmussen and Williams section 2.7): 2-D Legendre
/// polynomials `P_i(u) P_j(v)`, `i + j <= degree`, of the measured position scaled by the
/// largest coordinate of the samples (`u = x' / half`), as `crate::estimators::legendre` fits them
/// alone. The posterior mean is `phi(x)^T beta + k(x)^T K^-1 (y - Phi beta)` with `beta` the
/// generalised least-squares coefficients: the GP models what the polynomial leaves, which matters
/// where the distortion grows steeply into the corners and past the last samples.
#[derive(Debug, Clone, PartialEq)]
pub struct Trend {
    degree: usize,
    half_px: f64,
    terms: Vec<(usize, usize)>,
}

impl Trend {
    fn new(degree: usize, half_px: f64) -> Self {
        let terms = (0..=degree)
            .flat_map(|total| (0..=total).map(move |i| (i, total - i)))
            .collect();
        Self {
            degree,
            half_px,
            terms,
        }
    }

    /// The total degree chosen by PRESS.
    pub fn degree(&self) -> usize {
        self.degree
    }

    /// The basis at a measured position, one value per term.
    fn basis(&self, x_px: f64, y_px: f64) -> Vec<f64> {
        let (u, v) = (x_px / self.half_px, y_px / self.half_px);
        let pu: Vec<f64> = (0..=self.degree).map(|k| legendre(k, u)).collect();
        let pv: Vec<f64> = (0..=self.degree).map(|k| legendre(k, v)).collect();
        self.terms.iter().map(|&(i, j)| pu[i] * pv[j]).collect()
    }

    /// The design matrix of the inputs (rows of `dims`, position first), column-major `n x m`.
    fn design(&self, inputs: &[f64], dims: usize) -> Vec<f64> {
        let n = inputs.len() / dims;
        let m = self.terms.len();
        let mut phi = vec![0.0; n * m];
        for (i, r) in inputs.chunks_exact(dims).enumerate() {
            for (a, b) in self.basis(r[0], r[1]).into_iter().enumerate() {
                phi[i + a * n] = b;
            }
        }
        phi
    }
}

/// The trend degree `0..=max_degree` with the lowest PRESS (the exact leave-one-out error of the
/// ordinary least-squares fit, `e_i / (1 - h_ii)`, both axes), and its least-squares
/// coefficients per axis; `None` if no degree has fewer terms than samples.
fn choose_trend(
    inputs: &[f64],
    dims: usize,
    ys: [&[f64]; 2],
    max_degree: usize,
    half_px: f64,
) -> Option<(Trend, [Vec<f64>; 2])> {
    let n = inputs.len() / dims;
    let mut best: Option<(f64, Trend, [Vec<f64>; 2])> = None;
    for degree in 0..=max_degree {
        let trend = Trend::new(degree, half_px);
        let m = trend.terms.len();
        if m + 1 >= n {
            break;
        }
        let phi = trend.design(inputs, dims);
        let col = |a: usize| &phi[a * n..(a + 1) * n];
        let gram = nalgebra::DMatrix::from_fn(m, m, |a, b| dot(col(a), col(b)));
        let Some(chol) = gram.cholesky() else {
            continue;
        };
        let ginv = chol.inverse();
        let betas = ys.map(|y| {
            let rhs = nalgebra::DVector::from_fn(m, |a, _| dot(col(a), y));
            chol.solve(&rhs).iter().copied().collect::<Vec<f64>>()
        });
        let mut press = 0.0;
        let mut row = vec![0.0; m];
        let mut singular = false;
        for i in 0..n {
            for (a, v) in row.iter_mut().enumerate() {
                *v = phi[i + a * n];
            }
            let h: f64 = (0..m)
                .map(|a| row[a] * (0..m).map(|b| ginv[(a, b)] * row[b]).sum::<f64>())
                .sum();
            if h >= 1.0 - 1e-12 {
                singular = true;
                break;
            }
            for (y, beta) in ys.iter().zip(&betas) {
                press += ((y[i] - dot(&row, beta)) / (1.0 - h)).powi(2);
            }
        }
        if singular {
            continue;
        }
        if best.as_ref().is_none_or(|(p, _, _)| press < *p) {
            best = Some((press, trend, betas));
        }
    }
    best.map(|(_, t, b)| (t, b))
}

/// Bounds of the search in log space: length scale (px) and noise-to-signal ratio.
const LOG_LENGTH_BOUNDS: (f64, f64) = (0.0, 11.0); // 1 px .. 60 000 px
const LOG_RATIO_BOUNDS: (f64, f64) = (-18.4, 4.6); // 1e-8 .. 100

/// The negative profiled log marginal likelihood at `theta = (log l, log g)` and its gradient.
fn profiled_objective(d2: &[f64], n: usize, y: &[f64], theta: [f64; 2]) -> Option<(f64, [f64; 2])> {
    let (l, g) = (theta[0].exp(), theta[1].exp());
    let a = scaled_kernel(d2, n, l, g);
    let f = factor_and_solve(a, n, y).ok()?;
    let nf = n as f64;
    let quad: f64 = y.iter().zip(&f.alpha).map(|(a, b)| a * b).sum();
    if quad.is_nan() || quad <= 0.0 {
        return None;
    }
    let value = 0.5 * nf * (quad / nf).ln()
        + f.half_log_det
        + 0.5 * nf * (1.0 + (2.0 * std::f64::consts::PI).ln());
    let ainv = inverse_from_factor(&f.inverse_factor, n);
    let inv = 1.0 / (2.0 * l * l);
    let mut trace_inv = 0.0;
    let mut length_term = 0.0;
    for j in 0..n {
        trace_inv += ainv[j + j * n];
        for i in j + 1..n {
            let d = d2[i + j * n];
            let dk = (-d * inv).exp() * d / (l * l);
            let w = nf * f.alpha[i] * f.alpha[j] / quad - ainv[i + j * n];
            length_term += 2.0 * w * dk;
        }
    }
    let alpha_sq: f64 = f.alpha.iter().map(|a| a * a).sum();
    // dL/dlog l = 1/2 sum (n a a^T / q - A^-1) o dA; dL/dlog g = g/2 (n |a|^2 / q - tr A^-1).
    let grad_l = 0.5 * length_term;
    let grad_g = 0.5 * g * (nf * alpha_sq / quad - trace_inv);
    let out = (value, [-grad_l, -grad_g]);
    (value.is_finite() && out.1.iter().all(|v| v.is_finite())).then_some(out)
}

fn clamp_theta(t: [f64; 2]) -> [f64; 2] {
    [
        t[0].clamp(LOG_LENGTH_BOUNDS.0, LOG_LENGTH_BOUNDS.1),
        t[1].clamp(LOG_RATIO_BOUNDS.0, LOG_RATIO_BOUNDS.1),
    ]
}

/// BFGS on the profiled objective from `start`; returns the best point, its value and the
/// number of evaluations.
fn bfgs(
    objective: &mut impl FnMut([f64; 2]) -> Option<(f64, [f64; 2])>,
    start: [f64; 2],
) -> Option<([f64; 2], f64, usize)> {
    let mut evals = 1;
    let mut x = clamp_theta(start);
    let (mut f, mut g) = objective(x)?;
    let mut h = [[1.0, 0.0], [0.0, 1.0]];
    for _ in 0..40 {
        let mut p = [
            -(h[0][0] * g[0] + h[0][1] * g[1]),
            -(h[1][0] * g[0] + h[1][1] * g[1]),
        ];
        if p[0] * g[0] + p[1] * g[1] >= 0.0 {
            h = [[1.0, 0.0], [0.0, 1.0]];
            p = [-g[0], -g[1]];
        }
        // At most one e-fold per parameter and step.
        let norm = p[0].abs().max(p[1].abs());
        if norm > 1.0 {
            p = [p[0] / norm, p[1] / norm];
        }
        let mut t = 1.0;
        let mut accepted = None;
        for _ in 0..20 {
            let xn = clamp_theta([x[0] + t * p[0], x[1] + t * p[1]]);
            let step = [xn[0] - x[0], xn[1] - x[1]];
            if step[0].abs() + step[1].abs() < 1e-9 {
                break;
            }
            evals += 1;
            if let Some((fnew, gnew)) = objective(xn) {
                if fnew <= f + 1e-4 * (g[0] * step[0] + g[1] * step[1]) {
                    accepted = Some((xn, fnew, gnew, step));
                    break;
                }
            }
            t *= 0.5;
        }
        let Some((xn, fnew, gnew, s)) = accepted else {
            break;
        };
        let yv = [gnew[0] - g[0], gnew[1] - g[1]];
        let sy = s[0] * yv[0] + s[1] * yv[1];
        if sy > 1e-12 {
            // Inverse-Hessian update: H = (I - rho s y^T) H (I - rho y s^T) + rho s s^T.
            let rho = 1.0 / sy;
            let mut m = [[0.0; 2]; 2];
            for (r, row) in m.iter_mut().enumerate() {
                for (c, v) in row.iter_mut().enumerate() {
                    *v = if r == c { 1.0 } else { 0.0 } - rho * s[r] * yv[c];
                }
            }
            let mut mh = [[0.0; 2]; 2];
            for r in 0..2 {
                for c in 0..2 {
                    mh[r][c] = m[r][0] * h[0][c] + m[r][1] * h[1][c];
                }
            }
            for r in 0..2 {
                for c in 0..2 {
                    h[r][c] = mh[r][0] * m[c][0] + mh[r][1] * m[c][1] + rho * s[r] * s[c];
                }
            }
        }
        let decrease = f - fnew;
        x = xn;
        f = fnew;
        g = gnew;
        if decrease < 1e-8 * (1.0 + f.abs()) || (s[0].abs() + s[1].abs()) < 1e-6 {
            break;
        }
    }
    Some((x, f, evals))
}

/// Maximise the marginal likelihood of one axis over `(l, w/s)` (with `s` at its closed-form
/// optimum); three restarts in log length scale, the best kept.
fn maximise_marginal_likelihood(
    inputs: &[f64],
    dims: usize,
    y: &[f64],
) -> Result<(GpHyper, usize), GpError> {
    let n = y.len();
    let d2 = pairwise_distances(inputs, dims);
    let extent = d2.iter().fold(0.0f64, |m, v| m.max(*v)).sqrt().max(1.0);
    let mut objective = |t: [f64; 2]| profiled_objective(&d2, n, y, t);
    let mut best: Option<([f64; 2], f64)> = None;
    let mut evals = 0;
    for fraction in [0.08, 0.25, 0.8] {
        let start = [(extent * fraction).ln(), (0.05f64).ln()];
        if let Some((x, f, e)) = bfgs(&mut objective, start) {
            evals += e;
            if best.is_none_or(|(_, bf)| f < bf) {
                best = Some((x, f));
            }
        }
    }
    let (theta, _) = best.ok_or(GpError::NoOptimum)?;
    let (l, g) = (theta[0].exp(), theta[1].exp());
    // The signal variance at its optimum for this (l, g): solve once more.
    let a = scaled_kernel(&d2, n, l, g);
    let f = factor_and_solve(a, n, y)?;
    let quad: f64 = y.iter().zip(&f.alpha).map(|(a, b)| a * b).sum();
    let s = quad / n as f64;
    Ok((
        GpHyper {
            signal_var_px2: s,
            length_px: l,
            noise_var_px2: g * s,
        },
        evals + 1,
    ))
}

/// Block size of the blocked factorisations.
const NB: usize = 96;

/// `C = alpha A B + beta C` on strided column-major views: `(data, offset, rows, cols,
/// row stride, column stride)`.
type View<'a> = (&'a [f64], usize, usize, usize, usize, usize);

fn view(v: View<'_>) -> DMatrixView<'_, f64, nalgebra::Dyn, nalgebra::Dyn> {
    let (data, off, rows, cols, rs, cs) = v;
    let len = (rows - 1) * rs + (cols - 1) * cs + 1;
    DMatrixView::from_slice_with_strides(&data[off..off + len], rows, cols, rs, cs)
}

/// Smallest dimension handed to the matrix product kernel; smaller products run as plain loops
/// (nalgebra's own small-matrix path is not used on strided views).
const KERNEL_MIN_DIM: usize = 8;

fn gemm(c: &mut [f64], c_off: usize, c_ld: usize, a: View<'_>, b: View<'_>, alpha: f64, beta: f64) {
    let (rows, inner, cols) = (a.2, a.3, b.3);
    if rows == 0 || cols == 0 {
        return;
    }
    if rows.min(inner).min(cols) < KERNEL_MIN_DIM {
        let at = |v: &View<'_>, r: usize, k: usize| v.0[v.1 + r * v.4 + k * v.5];
        for j in 0..cols {
            for i in 0..rows {
                let dot: f64 = (0..inner).map(|k| at(&a, i, k) * at(&b, k, j)).sum();
                let dst = &mut c[c_off + i + j * c_ld];
                *dst = if beta == 0.0 { 0.0 } else { beta * *dst } + alpha * dot;
            }
        }
        return;
    }
    let len = (rows - 1) + (cols - 1) * c_ld + 1;
    let mut cv = DMatrixViewMut::from_slice_with_strides_mut(
        &mut c[c_off..c_off + len],
        rows,
        cols,
        1,
        c_ld,
    );
    cv.gemm(alpha, &view(a), &view(b), beta);
}

/// Lower Cholesky factor `A = L L^T` in place (column-major `n x n`; only the lower triangle is
/// read; on return the lower triangle is `L` and the upper one is zero). `Err(j)` when the
/// pivot of column `j` is not positive.
fn cholesky_in_place(a: &mut [f64], n: usize) -> Result<(), usize> {
    let mut k = 0;
    while k < n {
        let b = NB.min(n - k);
        // Factor the panel of columns k..k+b (every row below the diagonal).
        for j in k..k + b {
            let d = a[j + j * n];
            if !(d > 0.0 && d.is_finite()) {
                return Err(j);
            }
            let d = d.sqrt();
            a[j + j * n] = d;
            let inv = 1.0 / d;
            for v in &mut a[j * n + j + 1..(j + 1) * n] {
                *v *= inv;
            }
            for c in j + 1..k + b {
                let (left, right) = a.split_at_mut(c * n);
                let colj = &left[j * n..(j + 1) * n];
                let f = colj[c];
                if f == 0.0 {
                    continue;
                }
                for (dst, src) in right[c..n].iter_mut().zip(&colj[c..n]) {
                    *dst -= f * src;
                }
            }
        }
        // Trailing update A22 -= P P^T (lower part, by column blocks), P = A[k+b.., k..k+b].
        let t0 = k + b;
        if t0 < n {
            let (left, right) = a.split_at_mut(t0 * n);
            let mut j0 = t0;
            while j0 < n {
                let w = NB.min(n - j0);
                let p_rows = (&*left, k * n + j0, n - j0, b, 1, n);
                let p_t = (&*left, k * n + j0, b, w, n, 1);
                gemm(right, (j0 - t0) * n + j0, n, p_rows, p_t, -1.0, 1.0);
                j0 += w;
            }
        }
        k += b;
    }
    for j in 1..n {
        for i in 0..j {
            a[i + j * n] = 0.0;
        }
    }
    Ok(())
}

/// Invert a lower triangular matrix in place (column-major, upper triangle zero), blocked from
/// the last block column to the first (LAPACK `trtri`, lower).
fn invert_lower_in_place(a: &mut [f64], n: usize) {
    let starts: Vec<usize> = (0..n).step_by(NB).collect();
    let mut work = Vec::new();
    for &j in starts.iter().rev() {
        let jb = NB.min(n - j);
        let t0 = j + jb;
        let m = n - t0;
        if m > 0 {
            // work = inv(L22) A21 (inv(L22) already in place, lower triangular).
            work.clear();
            work.resize(m * jb, 0.0);
            let mut c0 = t0;
            while c0 < n {
                let w = NB.min(n - c0);
                let l_block = (&*a, c0 + c0 * n, n - c0, w, 1, n);
                let a21 = (&*a, c0 + j * n, w, jb, 1, n);
                gemm(&mut work, c0 - t0, m, l_block, a21, 1.0, 1.0);
                c0 += w;
            }
            // work := -work inv(L11): solve X L11 = work column by column from the last.
            for c in (0..jb).rev() {
                for l in c + 1..jb {
                    let f = a[(j + l) + (j + c) * n];
                    if f != 0.0 {
                        let (lo, hi) = work.split_at_mut(l * m);
                        for (dst, src) in lo[c * m..(c + 1) * m].iter_mut().zip(&hi[..m]) {
                            *dst -= src * f;
                        }
                    }
                }
                let d = a[(j + c) + (j + c) * n];
                for v in &mut work[c * m..(c + 1) * m] {
                    *v /= d;
                }
            }
            for c in 0..jb {
                let col = &mut a[(j + c) * n + t0..(j + c + 1) * n];
                for (dst, src) in col.iter_mut().zip(&work[c * m..(c + 1) * m]) {
                    *dst = -src;
                }
            }
        }
        // Invert the diagonal block (unblocked, from its last column).
        for c in (0..jb).rev() {
            let jj = j + c;
            a[jj + jj * n] = 1.0 / a[jj + jj * n];
            let ajj = -a[jj + jj * n];
            // x = a[jj+1..j+jb, jj] := inv(L)[jj+1.., jj+1..] x, bottom up, then * ajj.
            for r in (jj + 1..j + jb).rev() {
                let mut sum = 0.0;
                for q in jj + 1..=r {
                    sum += a[r + q * n] * a[q + jj * n];
                }
                a[r + jj * n] = sum * ajj;
            }
        }
    }
}

/// `A^-1 = L^-T L^-1` from `X = L^-1` (lower triangle filled, by blocks).
fn inverse_from_factor(x: &[f64], n: usize) -> Vec<f64> {
    let mut out = vec![0.0; n * n];
    let mut j0 = 0;
    while j0 < n {
        let wj = NB.min(n - j0);
        let mut i0 = j0;
        while i0 < n {
            let wi = NB.min(n - i0);
            // out[I, J] = X[i0.., I]^T X[i0.., J].
            let xt = (x, i0 + i0 * n, wi, n - i0, n, 1);
            let xj = (x, i0 + j0 * n, n - i0, wj, 1, n);
            gemm(&mut out, i0 + j0 * n, n, xt, xj, 1.0, 0.0);
            i0 += wi;
        }
        j0 += wj;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spd(n: usize, seed: u64) -> Vec<f64> {
        let mut rng = SimRng::new(seed);
        let pts: Vec<f64> = (0..2 * n).map(|_| rng.uniform_in(-100.0, 100.0)).collect();
        let d2 = pairwise_distances(&pts, 2);
        let mut a = scaled_kernel(&d2, n, 30.0, 0.01);
        for j in 0..n {
            for i in 0..j {
                a[i + j * n] = a[j + i * n];
            }
        }
        a
    }

    /// The blocked factorisations against the textbook definitions on sizes that straddle the
    /// block size: `L L^T = A` and `L^-1 L = I`, `A^-1 A = I`.
    #[test]
    fn blocked_cholesky_and_inverses_satisfy_their_definitions() {
        for n in [1, 5, 7, NB - 1, NB, NB + 1, 2 * NB + 37] {
            let a = spd(n, n as u64);
            let mut l = a.clone();
            cholesky_in_place(&mut l, n).unwrap();
            let mut x = l.clone();
            invert_lower_in_place(&mut x, n);
            let ainv = inverse_from_factor(&x, n);
            let full_inv = |i: usize, j: usize| {
                if i >= j {
                    ainv[i + j * n]
                } else {
                    ainv[j + i * n]
                }
            };
            for i in 0..n {
                for j in 0..n {
                    let llt: f64 = (0..n).map(|k| l[i + k * n] * l[j + k * n]).sum();
                    assert!((llt - a[i + j * n]).abs() < 1e-10, "n {n} LL^T ({i},{j})");
                    let xl: f64 = (0..n).map(|k| x[i + k * n] * l[k + j * n]).sum();
                    let id = if i == j { 1.0 } else { 0.0 };
                    assert!((xl - id).abs() < 1e-8, "n {n} L^-1 L ({i},{j}) = {xl}");
                    let ia: f64 = (0..n).map(|k| full_inv(i, k) * a[k + j * n]).sum();
                    assert!((ia - id).abs() < 1e-7, "n {n} A^-1 A ({i},{j}) = {ia}");
                }
            }
        }
        let mut not_pd = vec![1.0, 2.0, 2.0, 1.0];
        assert_eq!(cholesky_in_place(&mut not_pd, 2), Err(1));
    }

    /// The analytic gradient of the profiled objective against central differences.
    #[test]
    fn profiled_gradient_matches_finite_differences() {
        let mut rng = SimRng::new(9);
        let n = 150;
        let pts: Vec<f64> = (0..2 * n).map(|_| rng.uniform_in(-256.0, 256.0)).collect();
        let y: Vec<f64> = (0..n)
            .map(|i| 0.05 * (pts[2 * i] / 80.0).sin() + 0.01 * rng.normal())
            .collect();
        let d2 = pairwise_distances(&pts, 2);
        for theta in [[4.0, -3.0], [5.5, -1.0], [3.0, -6.0]] {
            let (_, g) = profiled_objective(&d2, n, &y, theta).unwrap();
            for k in 0..2 {
                let h = 1e-5;
                let mut tp = theta;
                tp[k] += h;
                let mut tm = theta;
                tm[k] -= h;
                let fd = (profiled_objective(&d2, n, &y, tp).unwrap().0
                    - profiled_objective(&d2, n, &y, tm).unwrap().0)
                    / (2.0 * h);
                assert!(
                    (fd - g[k]).abs() < 1e-4 * (1.0 + fd.abs()),
                    "theta {theta:?} k {k}: analytic {} vs {fd}",
                    g[k]
                );
            }
        }
    }

    /// Universal kriging against its definition written out with nalgebra's own Cholesky
    /// (R&W eq 2.42, vague prior): the prediction at new points, and the closed-form
    /// leave-one-out residuals against refitting trend and GP without each sample.
    #[test]
    fn universal_kriging_equals_its_definition_and_refitting() {
        let mut rng = SimRng::new(33);
        let samples: Vec<Sample> = (0..70)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                let e = 0.04 * (x / 256.0).powi(3) + 0.03 * (y / 90.0).sin() + 0.02 * rng.normal();
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: [e, 0.01 * x / 256.0 + 0.01 * rng.normal()],
                }
            })
            .collect();
        let h = GpHyper {
            signal_var_px2: 0.002,
            length_px: 110.0,
            noise_var_px2: 4e-4,
        };
        let options = GpOptions {
            hyper: Some([h, h]),
            trend_max_degree: Some(3),
            keep_variance: true,
            ..GpOptions::default()
        };
        let gp = GaussianProcess::fit(&samples, InputScale::POSITION_ONLY, &options).unwrap();
        let trend = gp.trend().unwrap().clone();
        assert!(trend.degree() <= 3);
        let k = |a: (f64, f64), b: (f64, f64)| {
            let d2 = (a.0 - b.0).powi(2) + (a.1 - b.1).powi(2);
            h.signal_var_px2 * (-d2 / (2.0 * h.length_px * h.length_px)).exp()
        };
        let pos = |s: &Sample| (s.x_meas_px, s.y_meas_px);
        // The oracle: beta by generalised least squares, then the GP on the residual.
        let predict = |train: &[Sample], q: (f64, f64), axis: usize| -> (f64, f64) {
            let m = train.len();
            let kmat = nalgebra::DMatrix::from_fn(m, m, |r, c| {
                k(pos(&train[r]), pos(&train[c])) + if r == c { h.noise_var_px2 } else { 0.0 }
            });
            let terms = trend.terms.len();
            let phi = nalgebra::DMatrix::from_fn(m, terms, |r, c| {
                trend.basis(train[r].x_meas_px, train[r].y_meas_px)[c]
            });
            let y = nalgebra::DVector::from_fn(m, |r, _| train[r].error_px[axis]);
            let chol = kmat.cholesky().unwrap();
            let kinv_phi = chol.solve(&phi);
            let gram = phi.transpose() * &kinv_phi;
            let gram_chol = gram.clone().cholesky().unwrap();
            let beta = gram_chol.solve(&(phi.transpose() * chol.solve(&y)));
            let resid = &y - &phi * &beta;
            let kstar = nalgebra::DVector::from_fn(m, |r, _| k(pos(&train[r]), q));
            let fq = nalgebra::DVector::from_vec(trend.basis(q.0, q.1));
            let mean = fq.dot(&beta) + kstar.dot(&chol.solve(&resid));
            // R&W eq 2.42: V + R^T (Phi^T K^-1 Phi)^-1 R, R = f(x) - Phi^T K^-1 k(x).
            let r = &fq - phi.transpose() * chol.solve(&kstar);
            let var =
                h.signal_var_px2 - kstar.dot(&chol.solve(&kstar)) + r.dot(&gram_chol.solve(&r));
            (mean, var)
        };
        let p = Covariates::default();
        for q in [(0.0, 0.0), (-250.0, 251.0), (255.0, -10.0), (37.5, 120.0)] {
            let got = gp.estimate(q.0, q.1, &p).unwrap();
            let var = gp.posterior_variance(q.0, q.1, &p).unwrap();
            for axis in 0..2 {
                let (mean, want_var) = predict(&samples, q, axis);
                assert!(
                    (got[axis] - mean).abs() < 1e-9,
                    "{q:?} axis {axis}: {} vs {mean}",
                    got[axis]
                );
                assert!(
                    (var[axis] - want_var).abs() < 1e-9,
                    "{q:?} axis {axis}: variance {} vs {want_var}",
                    var[axis]
                );
            }
        }
        for i in (0..samples.len()).step_by(7) {
            let mut others = samples.clone();
            let out = others.remove(i);
            for axis in 0..2 {
                let want = out.error_px[axis] - predict(&others, pos(&out), axis).0;
                let got = gp.loo_residuals(axis)[i];
                assert!(
                    (got - want).abs() < 1e-9,
                    "sample {i} axis {axis}: {got} vs {want}"
                );
            }
        }
    }

    /// Eq 5.12 against refitting without each sample, at fixed hyperparameters.
    #[test]
    fn closed_form_leave_one_out_equals_refitting() {
        let mut rng = SimRng::new(21);
        let samples: Vec<Sample> = (0..60)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: [0.05 * (x / 90.0).cos() + 0.02 * rng.normal(), 1e-4 * y],
                }
            })
            .collect();
        let h = GpHyper {
            signal_var_px2: 0.003,
            length_px: 120.0,
            noise_var_px2: 4e-4,
        };
        let options = GpOptions {
            hyper: Some([h, h]),
            ..GpOptions::default()
        };
        let gp = GaussianProcess::fit(&samples, InputScale::POSITION_ONLY, &options).unwrap();
        // The oracle: the GP posterior mean without sample i written out with nalgebra's own
        // Cholesky, prior mean fixed at the full sample's mean (as the closed form has it).
        let n = samples.len();
        let mean0 = samples.iter().map(|s| s.error_px[0]).sum::<f64>() / n as f64;
        let k = |a: &Sample, b: &Sample| {
            let d2 = (a.x_meas_px - b.x_meas_px).powi(2) + (a.y_meas_px - b.y_meas_px).powi(2);
            h.signal_var_px2 * (-d2 / (2.0 * h.length_px * h.length_px)).exp()
        };
        for i in 0..n {
            let mut others = samples.clone();
            let out = others.remove(i);
            let m = others.len();
            let kmat = nalgebra::DMatrix::from_fn(m, m, |r, c| {
                k(&others[r], &others[c]) + if r == c { h.noise_var_px2 } else { 0.0 }
            });
            let y = nalgebra::DVector::from_fn(m, |r, _| others[r].error_px[0] - mean0);
            let kstar = nalgebra::DVector::from_fn(m, |r, _| k(&others[r], &out));
            let alpha = kmat.cholesky().unwrap().solve(&y);
            let want = out.error_px[0] - (mean0 + kstar.dot(&alpha));
            let got = gp.loo_residuals(0)[i];
            assert!((got - want).abs() < 1e-9, "sample {i}: {got} vs {want}");
        }
    }
}
