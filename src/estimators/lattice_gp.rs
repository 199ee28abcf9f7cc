//! A Gaussian process on the bounded model's lattice: the GP posterior mean at every node of
//! the regular `side x side` lattice, computed from the data binned to that lattice, at a cost
//! that does not depend on how many samples were learned.
//!
//! # The binned model
//! Each output axis is modelled on its own (as in [`crate::estimators::gp`]): `e = mu + f(x) +
//! eps`, `f` a zero-mean GP with the RBF kernel `k(a, b) = s exp(-|a - b|^2 / 2 l^2)` (signal
//! variance `s`, length scale `l`, px), `eps ~ N(0, sigma^2)` white noise, `mu` a constant (the
//! weighted mean of the outputs, as [`crate::estimators::gp`] takes the sample mean). A sample at
//! `x_i` is shared between its four neighbouring nodes `z_n` with the bilinear weights `w_in` of
//! the bounded model ([`crate::estimators::grnn::online`]; `sum_n w_in = 1`), and its likelihood is
//! approximated by the weighted product `prod_n N(e_i; mu + f(z_n), sigma^2)^(w_in)`: each share of
//! a sample is taken to be an observation at its node. The log likelihood is then, up to a term
//! without `f`, `-1/(2 sigma^2) sum_n (c_n f_n^2 - 2 (s_n - mu c_n) f_n)` with the node statistics
//! `c_n = sum_i w_in` (count) and `s_n = sum_i w_in e_i` (sum), so `(c_n, s_n)` are sufficient: the
//! model is a GP observed at the non-empty nodes by pseudo-observations `ybar_n = s_n / c_n` with
//! noise variance `sigma^2 / c_n` (an empty node carries no observation: infinite noise). When
//! every sample sits exactly on a node (`w_in` = 0 or 1) this is exact: `k` samples at one point
//! are, for the posterior, one observation of their mean with variance `sigma^2 / k` (the test
//! `binned_model_equals_the_exact_gp_on_samples_at_the_nodes`). Off the nodes the binning moves
//! each share of a sample by up to one step (8 px); the error this leaves is second order in the
//! step for a smooth map (bilinear weights), and is measured against the truth in the module's
//! accuracy figures (docs/estimators.md, "The lattice GP").
//!
//! # The solve
//! With `K` the kernel matrix of all `N = side^2` nodes, `C = diag(c)`, the posterior mean at the
//! nodes (Rasmussen and Williams 2006, eq 2.25 with heteroscedastic noise) is
//! `m = mu + K_NS (K_SS + sigma^2 C_S^-1)^-1 (ybar_S - mu)` over the non-empty nodes `S`. That
//! form needs `C^-1` and a subset; multiplying through by `C_S^(1/2)` gives a form over every
//! node that stays well defined for empty nodes and whose matrix is bounded below by the noise:
//! `(C^(1/2) K0 C^(1/2) + g I) b = C^(-1/2) (s - mu c)`, `m = mu + K0 C^(1/2) b`,
//! with `K0 = K / s` (unit signal variance) and `g = sigma^2 / s`. The right side is
//! `sqrt(c_n) (ybar_n - mu)`, zero on an empty node, so there `b_n = 0` and the node takes no
//! part; on `S` the two forms agree because
//! `C_S^(1/2) (C_S^(1/2) K_SS C_S^(1/2) + sigma^2 I)^-1 C_S^(1/2) = (K_SS + sigma^2 C_S^-1)^-1`
//! and `C_S^(-1/2) (s - mu c) = C_S^(1/2) (ybar - mu)` (the test `matches_a_dense_cholesky_of_the_textbook_form` checks the result against
//! the textbook form solved densely). The matrix is symmetric with eigenvalues in
//! `[g, g + c_max lambda_max(K0)]`, so conjugate gradients apply.
//!
//! On a regular lattice the RBF kernel is a Kronecker product `K0 = K1 (x) K1` of the 1-D kernel
//! matrix along one axis (Saatci 2011, ch. 5; with the data already on the grid this is the
//! structured kernel interpolation of Wilson and Nickisch 2015 with an identity interpolation),
//! so `K0 v` is two `side x side` matrix products, `O(N side)`, never an `N x N` matrix.
//!
//! Preconditioner: when the counts are separable, `sqrt(c_n) = dx_ix dy_iy` (uniform coverage,
//! including the half and quarter counts of the edge and corner nodes), the matrix is
//! `(Dx K1 Dx) (x) (Dy K1 Dy) + g I` and is inverted exactly through the eigendecompositions of
//! the two `side x side` factors (Saatci 2011). The preconditioner is that matrix for the best
//! separable (rank-one, power iteration) fit of `sqrt(c)`; what is left is the non-separable part
//! of the counts (the Poisson scatter between nodes), which shrinks as samples accumulate, so the
//! worst-conditioned case of plain CG (10^8 samples, noise tiny beside the kernel) is the one the
//! preconditioner fits best. A warm start takes the previous refresh's representer weights
//! `w = C^(1/2) b` (`m = mu + K0 w`; they converge to `K0^-1 (f - mu)` as counts grow, so they
//! stay a good start when the counts change).
//!
//! CG stops at a relative residual `|r| / |rhs|` below the tolerance, checked on the true
//! residual `rhs - A b` (recomputed, not the recursion's), restarting from it if the two drifted
//! apart, and gives up after [`MAX_ITERATIONS`] (restarts count) or at a breakdown (an
//! indefinite or degenerate system); the outcome is returned per axis, never hidden. Every
//! iteration checks the thread's [`crate::support::budget`]: a cancelled or spent budget ends the
//! solve and the hyperparameter search with [`LatticeGpError::Stopped`].
//!
//! # Hyperparameters
//! [`noise_from_spread`] estimates `sigma^2` from the within-node spread
//! `q_n - s_n^2 / c_n = sum_i w_in (e_i - ybar_n)^2` (`q_n = sum_i w_in e_i^2`), whose
//! expectation is `sigma^2 (c_n - sum_i w_in^2 / c_n)`; with positions uniform within a cell a
//! bilinear weight has `E[w^2] / E[w] = 4/9`, so `sigma^2 = sum (q_n - s_n^2 / c_n) /
//! sum (c_n - 4/9)` over nodes with at least [`SPREAD_MIN_COUNT`]. Limits: the map's own
//! variation across the 2-step footprint of a node adds to the spread (for a 0.1 px map of
//! 512 px wavelength, about 1e-5 px^2 against 4e-4 px^2 of 0.02 px noise), and too few
//! populated nodes leave no estimate (`None`: the likelihood then chooses the noise too).
//!
//! [`fit_hyper`] maximises an approximate marginal likelihood of the pseudo-observations
//! (R&W eq 2.30 with `K_SS + sigma^2 C_S^-1`) on a grid of length scales (shared by both axes)
//! and noise-to-signal ratios `g` (per axis), then on a finer grid around the best; the signal
//! variance is profiled out in closed form (`s = quad / |S|`) or, with the noise known, follows
//! from `g`. The quadratic term `ybar^T (K0_SS + g C_S^-1)^-1 ybar = rhs^T b` is exact (one CG
//! solve); the log determinant
//! `log|K0_SS + g C_S^-1| = log|C^(1/2) K0 C^(1/2) + g I| - (N - |S|) log g - sum_S log c_n`
//! takes the first term from the separable preconditioner's eigenvalues, which is exact for
//! separable counts and an approximation otherwise (sparse data: a few samples per node). The
//! likelihood also ignores that one sample's shares at four nodes carry the same noise. For a
//! few thousand samples the exact GP's hyperparameters ([`crate::estimators::gp`]) are the better
//! choice.

use crate::estimators::interface::ErrorEstimator;

use crate::estimators::interface::Sample;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::support::budget::{self, Stop};
use nalgebra::{DMatrix, SymmetricEigen};
use thiserror::Error;

/// Most CG iterations per axis (restarts included) before the solve gives up and says so.
pub const MAX_ITERATIONS: usize = 2000;
/// Relative residual the estimator wrapper and the hyperparameter search solve to.
pub const DEFAULT_TOLERANCE: f64 = 1e-8;
/// Relative residual of the solves inside [`fit_hyper`] (the quadratic term needs no more).
const LIKELIHOOD_TOLERANCE: f64 = 1e-5;
/// Nodes with at least this count take part in [`noise_from_spread`].
pub const SPREAD_MIN_COUNT: f64 = 10.0;
/// [`noise_from_spread`] needs at least this many such nodes.
pub const SPREAD_MIN_NODES: usize = 50;
/// `E[w^2] / E[w]` of a bilinear weight with the position uniform within the cell.
const BILINEAR_SQUARE_RATIO: f64 = 4.0 / 9.0;

/// Kernel hyperparameters of the lattice GP: one length scale, per-axis signal and
/// noise variances (the noise is per sample, before binning).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatticeGpHyper {
    pub length_px: f64,
    pub signal_var_px2: [f64; 2],
    pub noise_var_px2: [f64; 2],
}

impl LatticeGpHyper {
    /// Whether every value is positive and finite.
    pub fn is_valid(&self) -> bool {
        self.length_px.is_finite()
            && self.length_px > 0.0
            && self
                .signal_var_px2
                .iter()
                .chain(&self.noise_var_px2)
                .all(|v| v.is_finite() && *v > 0.0)
    }
}

/// The posterior mean on the lattice and how the solve went, per axis.
#[derive(Debug, Clone, PartialEq)]
pub struct LatticeGpSolution {
    /// `E[Y | node]` per node (index `iy * side + ix`), px.
    pub mean_px: Vec<[f64; 2]>,
    /// Representer weights `w = C^(1/2) b` (`m = mu + K0 w`): the warm start of the next solve.
    pub weights: Vec<[f64; 2]>,
    /// The constant prior mean `mu` (weighted mean of the outputs), px.
    pub prior_mean_px: [f64; 2],
    /// CG iterations per axis.
    pub iterations: [usize; 2],
    /// Final relative residual `|rhs - A b| / |rhs|` per axis (recomputed, not recursive).
    pub residual: [f64; 2],
    /// Whether each axis reached the tolerance within [`MAX_ITERATIONS`].
    pub converged: [bool; 2],
}

impl LatticeGpSolution {
    /// Whether both axes converged.
    pub fn is_converged(&self) -> bool {
        self.converged[0] && self.converged[1]
    }
}

/// Input the lattice GP cannot use.
#[derive(Debug, Error, PartialEq)]
pub enum LatticeGpError {
    #[error("a lattice needs at least 2 nodes per side and a positive finite step, got side {side}, step {step_px} px")]
    Geometry { side: usize, step_px: f64 },
    #[error("node statistics: expected {expected} values, got {found}")]
    Length { expected: usize, found: usize },
    #[error("node statistics must be finite with non-negative counts (node {0})")]
    BadStatistic(usize),
    #[error("lattice GP hyperparameters must be positive and finite: {0:?}")]
    Hyper(LatticeGpHyper),
    #[error("CG tolerance {0} must be in (0, 1)")]
    Tolerance(f64),
    #[error("the eigendecomposition of the 1-D kernel did not converge or was not finite")]
    Eigen,
    #[error("no sample on the lattice")]
    NoData,
    #[error("conjugate gradients did not converge: {iterations:?} iterations, relative residual {residual:?}")]
    NotConverged {
        iterations: [usize; 2],
        residual: [f64; 2],
    },
    /// The thread's budget ended the computation ([`crate::support::budget`]).
    #[error("stopped: {0}")]
    Stopped(Stop),
}

/// Unit-variance RBF kernel matrix between the nodes of one lattice axis.
fn axis_kernel(side: usize, step_px: f64, length_px: f64) -> DMatrix<f64> {
    let inv = 1.0 / (2.0 * length_px * length_px);
    DMatrix::from_fn(side, side, |i, j| {
        let d = (i as f64 - j as f64) * step_px;
        (-d * d * inv).exp()
    })
}

/// Best rank-one fit `dx dy^T` (least squares) of the non-negative `side x side` matrix `m`
/// (column-major, entry `(ix, iy)`), by power iteration.
fn separable_fit(m: &DMatrix<f64>) -> (Vec<f64>, Vec<f64>) {
    let side = m.nrows();
    let mut dy: Vec<f64> = (0..side).map(|j| m.column(j).sum() / side as f64).collect();
    let mut dx = vec![0.0; side];
    for _ in 0..30 {
        let ny: f64 = dy.iter().map(|v| v * v).sum();
        if ny == 0.0 {
            break;
        }
        for (i, x) in dx.iter_mut().enumerate() {
            *x = (0..side).map(|j| m[(i, j)] * dy[j]).sum::<f64>() / ny;
        }
        let nx: f64 = dx.iter().map(|v| v * v).sum();
        if nx == 0.0 {
            break;
        }
        for (j, y) in dy.iter_mut().enumerate() {
            *y = (0..side).map(|i| m[(i, j)] * dx[i]).sum::<f64>() / nx;
        }
    }
    // Rows and columns the data leave empty converge to zero only geometrically: flush what is
    // left of them (below 1e-12 of the largest), or the eigensolver of the preconditioner meets
    // entries 90 decades apart (seen: NaN eigenvectors from a few stars that repeat at the same
    // pixels).
    for d in [&mut dx, &mut dy] {
        let largest = d.iter().fold(0.0f64, |a, v| a.max(*v));
        d.iter_mut()
            .filter(|v| **v < SEPARABLE_FLUSH * largest)
            .for_each(|v| *v = 0.0);
    }
    (dx, dy)
}

/// Entries of the separable fit below this fraction of its largest are set to zero.
const SEPARABLE_FLUSH: f64 = 1e-12;

/// `(Dx K1 Dx) (x) (Dy K1 Dy) + g I` through the eigendecompositions of its two factors.
struct Preconditioner {
    qx: DMatrix<f64>,
    qx_t: DMatrix<f64>,
    qy: DMatrix<f64>,
    qy_t: DMatrix<f64>,
    lx: Vec<f64>,
    ly: Vec<f64>,
}

impl Preconditioner {
    fn new(kernel: &DMatrix<f64>, dx: &[f64], dy: &[f64]) -> Result<Self, LatticeGpError> {
        let factor = |d: &[f64]| -> Result<(DMatrix<f64>, Vec<f64>), LatticeGpError> {
            let side = d.len();
            let b = DMatrix::from_fn(side, side, |i, j| d[i] * kernel[(i, j)] * d[j]);
            let eig = SymmetricEigen::try_new(b, 1e-15, 100_000).ok_or(LatticeGpError::Eigen)?;
            // A decomposition that is not finite would turn every residual into NaN.
            if !(eig.eigenvectors.iter().chain(eig.eigenvalues.iter())).all(|v| v.is_finite()) {
                return Err(LatticeGpError::Eigen);
            }
            let values = eig.eigenvalues.iter().map(|v| v.max(0.0)).collect();
            Ok((eig.eigenvectors, values))
        };
        let (qx, lx) = factor(dx)?;
        let (qy, ly) = factor(dy)?;
        Ok(Self {
            qx_t: qx.transpose(),
            qy_t: qy.transpose(),
            qx,
            qy,
            lx,
            ly,
        })
    }

    /// `sum_ij log(lx_i ly_j + g)`: the log determinant of the preconditioner.
    fn log_det(&self, g: f64) -> f64 {
        self.lx
            .iter()
            .map(|a| self.ly.iter().map(|b| (a * b + g).ln()).sum::<f64>())
            .sum()
    }
}

/// The lattice system of one length scale: kernel, `sqrt(c)`, preconditioner, work space.
struct LatticeSystem {
    side: usize,
    kernel: DMatrix<f64>,
    root_counts: DMatrix<f64>,
    /// The separable fit of the counts, `(dx_ix dy_iy)^2`.
    separable_counts: DMatrix<f64>,
    precond: Preconditioner,
    tmp: DMatrix<f64>,
    tmp2: DMatrix<f64>,
}

/// One axis' CG outcome.
struct CgOutcome {
    solution: DMatrix<f64>,
    iterations: usize,
    residual: f64,
    converged: bool,
    /// Why the thread's budget ended the solve early, if it did.
    stopped: Option<Stop>,
}

fn dot(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    a.as_slice()
        .iter()
        .zip(b.as_slice())
        .map(|(x, y)| x * y)
        .sum()
}

/// `y = a x + b y`, elementwise.
fn axpy(y: &mut DMatrix<f64>, a: f64, x: &DMatrix<f64>, b: f64) {
    for (v, u) in y.as_mut_slice().iter_mut().zip(x.as_slice()) {
        *v = a * u + b * *v;
    }
}

impl LatticeSystem {
    fn new(
        side: usize,
        step_px: f64,
        length_px: f64,
        counts: &[f64],
    ) -> Result<Self, LatticeGpError> {
        let kernel = axis_kernel(side, step_px, length_px);
        let root_counts = DMatrix::from_iterator(side, side, counts.iter().map(|c| c.sqrt()));
        let (dx, dy) = separable_fit(&root_counts);
        let precond = Preconditioner::new(&kernel, &dx, &dy)?;
        let separable_counts = DMatrix::from_fn(side, side, |i, j| (dx[i] * dy[j]).powi(2));
        Ok(Self {
            side,
            kernel,
            root_counts,
            separable_counts,
            precond,
            tmp: DMatrix::zeros(side, side),
            tmp2: DMatrix::zeros(side, side),
        })
    }

    /// `out = K0 v = K1 V K1` (V the field as a `side x side` matrix, entry `(ix, iy)`).
    fn apply_kernel(&mut self, v: &DMatrix<f64>, out: &mut DMatrix<f64>) {
        self.kernel.mul_to(v, &mut self.tmp);
        self.tmp.mul_to(&self.kernel, out);
    }

    /// `out = (C^(1/2) K0 C^(1/2) + g I) v`.
    fn apply_system(&mut self, v: &DMatrix<f64>, g: f64, out: &mut DMatrix<f64>) {
        let scaled = v.component_mul(&self.root_counts);
        self.apply_kernel(&scaled, out);
        for ((o, d), x) in out
            .as_mut_slice()
            .iter_mut()
            .zip(self.root_counts.as_slice())
            .zip(v.as_slice())
        {
            *o = *o * d + g * x;
        }
    }

    /// `out = P^-1 v` with `P = R M R`, M the separable preconditioner and `R` the diagonal
    /// that makes the diagonals of `P` and of the system agree.
    fn apply_preconditioner(&mut self, v: &DMatrix<f64>, g: f64, out: &mut DMatrix<f64>) {
        let inv_r: Vec<f64> = self
            .root_counts
            .as_slice()
            .iter()
            .zip(self.separable_counts.as_slice())
            .map(|(d, s)| ((s + g) / (d * d + g)).sqrt())
            .collect();
        let scaled = DMatrix::from_iterator(
            self.side,
            self.side,
            v.as_slice().iter().zip(&inv_r).map(|(x, r)| x * r),
        );
        let p = &self.precond;
        p.qx_t.mul_to(&scaled, &mut self.tmp);
        self.tmp.mul_to(&p.qy, &mut self.tmp2);
        for j in 0..self.side {
            for i in 0..self.side {
                self.tmp2[(i, j)] /= p.lx[i] * p.ly[j] + g;
            }
        }
        p.qx.mul_to(&self.tmp2, &mut self.tmp);
        self.tmp.mul_to(&p.qy_t, out);
        for (o, r) in out.as_mut_slice().iter_mut().zip(&inv_r) {
            *o *= r;
        }
    }

    /// Preconditioned CG on `A b = rhs` from `start`, to a true relative residual `tolerance`.
    /// The system is solved for `rhs` scaled by a power of two to unit size (exact: the answer
    /// is the same to the bit, and data of any magnitude neither underflows nor overflows the
    /// recursion). Every path counts: each iteration, and each restart from the true residual,
    /// moves toward [`MAX_ITERATIONS`]; a breakdown (`p^T A p <= 0` or `r^T z` not positive and
    /// finite: an indefinite or degenerate system) ends the solve with `converged` false, as does
    /// a stop of the thread's budget ([`budget::check`], once per iteration).
    fn solve(
        &mut self,
        rhs: &DMatrix<f64>,
        g: f64,
        tolerance: f64,
        start: DMatrix<f64>,
    ) -> CgOutcome {
        let side = self.side;
        let norm_rhs = dot(rhs, rhs).sqrt();
        if norm_rhs == 0.0 || !norm_rhs.is_finite() {
            let converged = norm_rhs == 0.0;
            return CgOutcome {
                solution: DMatrix::zeros(side, side),
                iterations: 0,
                residual: if converged { 0.0 } else { f64::NAN },
                converged,
                stopped: None,
            };
        }
        let exponent = norm_rhs.log2().round() as i32;
        let (scale, unscale) = (2f64.powi(exponent), 2f64.powi(-exponent));
        let rhs = rhs * unscale;
        let norm_rhs = norm_rhs * unscale;
        let mut ap = DMatrix::zeros(side, side);
        let mut x = start * unscale;
        let mut r = rhs.clone();
        if x.iter().any(|v| *v != 0.0) {
            self.apply_system(&x, g, &mut ap);
            r -= &ap;
            // A warm start worse than none (or not finite) is dropped.
            let warm = dot(&r, &r).sqrt();
            if warm > norm_rhs || !warm.is_finite() {
                x.fill(0.0);
                r.copy_from(&rhs);
            }
        }
        let mut z = DMatrix::zeros(side, side);
        let mut iterations = 0;
        let mut stopped = None;
        loop {
            // One CG run from the current x and its true residual r.
            let round_start = iterations;
            let mut breakdown = false;
            self.apply_preconditioner(&r, g, &mut z);
            let mut p = z.clone();
            let mut rz = dot(&r, &z);
            while dot(&r, &r).sqrt() > tolerance * norm_rhs && iterations < MAX_ITERATIONS {
                if let Err(stop) = budget::check() {
                    stopped = Some(stop);
                    break;
                }
                iterations += 1;
                self.apply_system(&p, g, &mut ap);
                let pap = dot(&p, &ap);
                if !(pap > 0.0 && pap.is_finite() && rz > 0.0 && rz.is_finite()) {
                    breakdown = true;
                    break;
                }
                let alpha = rz / pap;
                axpy(&mut x, alpha, &p, 1.0);
                axpy(&mut r, -alpha, &ap, 1.0);
                self.apply_preconditioner(&r, g, &mut z);
                let rz_new = dot(&r, &z);
                let beta = rz_new / rz;
                rz = rz_new;
                axpy(&mut p, 1.0, &z, beta);
            }
            // The true residual decides; restart from it if the recursion drifted.
            self.apply_system(&x, g, &mut ap);
            r = &rhs - &ap;
            let residual = dot(&r, &r).sqrt() / norm_rhs;
            let converged = residual <= tolerance;
            let ended = converged
                || breakdown
                || stopped.is_some()
                || iterations >= MAX_ITERATIONS
                || iterations == round_start
                || !residual.is_finite();
            if ended {
                return CgOutcome {
                    solution: x * scale,
                    iterations,
                    residual,
                    converged,
                    stopped,
                };
            }
            // A restart is an iteration too: no round can repeat without end.
            iterations += 1;
        }
    }
}

/// Checked inputs: `(prior mean, right sides, pseudo-observation count |S|)`.
type CheckedInputs = ([f64; 2], [DMatrix<f64>; 2], usize);
/// `(value of -2 log p, g, signal variance)` per axis at one length scale.
type AxisBest = [(f64, f64, f64); 2];
/// `(total of -2 log p, length, per-axis best)`.
type Best = Option<(f64, f64, AxisBest)>;

/// Check the node statistics; the prior mean and the right sides per axis.
fn check_inputs(
    side: usize,
    step_px: f64,
    counts: &[f64],
    sums: &[[f64; 2]],
) -> Result<CheckedInputs, LatticeGpError> {
    if side < 2 || !(step_px.is_finite() && step_px > 0.0) {
        return Err(LatticeGpError::Geometry { side, step_px });
    }
    let n = side * side;
    for found in [counts.len(), sums.len()] {
        if found != n {
            return Err(LatticeGpError::Length { expected: n, found });
        }
    }
    if let Some(bad) = counts
        .iter()
        .zip(sums)
        .position(|(c, s)| !(c.is_finite() && *c >= 0.0 && s[0].is_finite() && s[1].is_finite()))
    {
        return Err(LatticeGpError::BadStatistic(bad));
    }
    let total: f64 = counts.iter().sum();
    let occupied = counts.iter().filter(|c| **c > 0.0).count();
    if !(total > 0.0 && total.is_finite()) {
        return Err(LatticeGpError::NoData);
    }
    let mut mu = [0.0; 2];
    for (a, m) in mu.iter_mut().enumerate() {
        *m = sums.iter().map(|s| s[a]).sum::<f64>() / total;
    }
    let rhs = [0, 1].map(|a| {
        DMatrix::from_iterator(
            side,
            side,
            counts.iter().zip(sums).map(|(c, s)| {
                if *c > 0.0 {
                    (s[a] - mu[a] * c) / c.sqrt()
                } else {
                    0.0
                }
            }),
        )
    });
    Ok((mu, rhs, occupied))
}

/// The GP posterior mean at every lattice node from the binned statistics.
///
/// `counts[n]` and `sums[n]` are the node's `sum w` and `sum w e` (index `iy * side + ix`, nodes
/// `step_px` apart), `hyper` the kernel, `tolerance` the relative residual CG stops at, and
/// `warm_start` the previous solution's [`LatticeGpSolution::weights`] (ignored when its length
/// does not match). An axis that does not converge within [`MAX_ITERATIONS`] is returned with
/// `converged` false: the caller decides (count it, keep the previous map).
pub fn posterior_mean_on_lattice(
    side: usize,
    step_px: f64,
    counts: &[f64],
    sums: &[[f64; 2]],
    hyper: &LatticeGpHyper,
    tolerance: f64,
    warm_start: Option<&[[f64; 2]]>,
) -> Result<LatticeGpSolution, LatticeGpError> {
    if !hyper.is_valid() {
        return Err(LatticeGpError::Hyper(*hyper));
    }
    if !(tolerance > 0.0 && tolerance < 1.0) {
        return Err(LatticeGpError::Tolerance(tolerance));
    }
    let (mu, rhs, _) = check_inputs(side, step_px, counts, sums)?;
    let mut system = LatticeSystem::new(side, step_px, hyper.length_px, counts)?;
    solve_system(&mut system, mu, &rhs, hyper, tolerance, warm_start)
}

/// Both axes' solves on a prepared system, and the mean from their weights; an error only when
/// the thread's budget stopped a solve.
fn solve_system(
    system: &mut LatticeSystem,
    mu: [f64; 2],
    rhs: &[DMatrix<f64>; 2],
    hyper: &LatticeGpHyper,
    tolerance: f64,
    warm_start: Option<&[[f64; 2]]>,
) -> Result<LatticeGpSolution, LatticeGpError> {
    let side = system.side;
    let n = side * side;
    let warm = warm_start.filter(|w| w.len() == n && w.iter().flatten().all(|v| v.is_finite()));
    let mut out = LatticeGpSolution {
        mean_px: vec![[0.0; 2]; n],
        weights: vec![[0.0; 2]; n],
        prior_mean_px: mu,
        iterations: [0; 2],
        residual: [0.0; 2],
        converged: [false; 2],
    };
    let mut mean = DMatrix::zeros(side, side);
    for axis in 0..2 {
        let g = hyper.noise_var_px2[axis] / hyper.signal_var_px2[axis];
        let start = match warm {
            Some(w) => DMatrix::from_iterator(
                side,
                side,
                w.iter().zip(system.root_counts.as_slice()).map(|(w, d)| {
                    if *d > 0.0 {
                        w[axis] / d
                    } else {
                        0.0
                    }
                }),
            ),
            None => DMatrix::zeros(side, side),
        };
        let cg = system.solve(&rhs[axis], g, tolerance, start);
        if let Some(stop) = cg.stopped {
            return Err(LatticeGpError::Stopped(stop));
        }
        let weights = cg.solution.component_mul(&system.root_counts);
        system.apply_kernel(&weights, &mut mean);
        for (k, (m, w)) in mean.as_slice().iter().zip(weights.as_slice()).enumerate() {
            out.mean_px[k][axis] = mu[axis] + m;
            out.weights[k][axis] = *w;
        }
        out.iterations[axis] = cg.iterations;
        out.residual[axis] = cg.residual;
        out.converged[axis] = cg.converged;
    }
    Ok(out)
}

/// The per-sample noise variance per axis from the within-node spread (module doc), or `None`
/// when fewer than [`SPREAD_MIN_NODES`] nodes hold a count of [`SPREAD_MIN_COUNT`] or more.
pub fn noise_from_spread(
    counts: &[f64],
    sums: &[[f64; 2]],
    sum_squares: &[[f64; 2]],
) -> Option<[f64; 2]> {
    let mut spread = [0.0; 2];
    let mut dof = 0.0;
    let mut nodes = 0;
    for ((c, s), q) in counts.iter().zip(sums).zip(sum_squares) {
        if !(*c >= SPREAD_MIN_COUNT && c.is_finite()) {
            continue;
        }
        for a in 0..2 {
            spread[a] += (q[a] - s[a] * s[a] / c).max(0.0);
        }
        dof += c - BILINEAR_SQUARE_RATIO;
        nodes += 1;
    }
    let out = spread.map(|v| v / dof);
    (nodes >= SPREAD_MIN_NODES && out.iter().all(|v| v.is_finite() && *v > 0.0)).then_some(out)
}

/// The hyperparameters [`fit_hyper`] chose and the likelihood they reached.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HyperFit {
    pub hyper: LatticeGpHyper,
    /// The approximate log marginal likelihood per axis (constant terms left out).
    pub log_likelihood: [f64; 2],
    /// Whether the noise was given (from the spread) rather than chosen by the likelihood.
    pub noise_given: bool,
    /// Likelihood evaluations (one CG solve each).
    pub evaluations: usize,
}

/// Choose the hyperparameters by the approximate marginal likelihood on the lattice (module
/// doc). With `noise_var_px2` given (for example from [`noise_from_spread`]), the likelihood
/// chooses the length scale and the signal variances; without it, the noise as well.
pub fn fit_hyper(
    side: usize,
    step_px: f64,
    counts: &[f64],
    sums: &[[f64; 2]],
    noise_var_px2: Option<[f64; 2]>,
) -> Result<HyperFit, LatticeGpError> {
    let (_, rhs, occupied) = check_inputs(side, step_px, counts, sums)?;
    if let Some(noise) = noise_var_px2 {
        if !noise.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(LatticeGpError::Hyper(LatticeGpHyper {
                length_px: 1.0,
                signal_var_px2: [1.0; 2],
                noise_var_px2: noise,
            }));
        }
    }
    let n = side * side;
    let s_count = occupied as f64;
    let log_counts: f64 = counts.iter().filter(|c| **c > 0.0).map(|c| c.ln()).sum();
    let mut evaluations = 0;
    // -2 log p (constants dropped) and the signal variance of one axis at (l, g).
    let mut objective = |system: &mut LatticeSystem,
                         axis: usize,
                         g: f64,
                         start: &mut DMatrix<f64>|
     -> Result<Option<(f64, f64)>, LatticeGpError> {
        evaluations += 1;
        let cg = system.solve(&rhs[axis], g, LIKELIHOOD_TOLERANCE, start.clone());
        if let Some(stop) = cg.stopped {
            return Err(LatticeGpError::Stopped(stop));
        }
        if !cg.converged {
            return Ok(None);
        }
        start.copy_from(&cg.solution);
        let quad = dot(&rhs[axis], &cg.solution);
        let log_det = system.precond.log_det(g) - (n - occupied) as f64 * g.ln() - log_counts;
        let (value, signal) = match noise_var_px2 {
            None => {
                let s = quad / s_count;
                (s_count * s.ln() + s_count + log_det, s)
            }
            Some(noise) => {
                let s = noise[axis] / g;
                (quad / s + s_count * s.ln() + log_det, s)
            }
        };
        Ok((value.is_finite() && signal > 0.0).then_some((value, signal)))
    };
    // Best (value, g, s) per axis at one length scale over a set of g.
    let mut at_length =
        |length: f64, gs: &[[f64; 2]]| -> Result<Option<AxisBest>, LatticeGpError> {
            let mut system = LatticeSystem::new(side, step_px, length, counts)?;
            let mut best: [Option<(f64, f64, f64)>; 2] = [None; 2];
            // Each solve starts from the previous g's solution (g descends: easiest first).
            let mut starts = [DMatrix::zeros(side, side), DMatrix::zeros(side, side)];
            for g in gs {
                for (axis, start) in starts.iter_mut().enumerate() {
                    if let Some((v, s)) = objective(&mut system, axis, g[axis], start)? {
                        if best[axis].is_none_or(|b| v < b.0) {
                            best[axis] = Some((v, g[axis], s));
                        }
                    }
                }
            }
            Ok(match best {
                [Some(a), Some(b)] => Some([a, b]),
                _ => None,
            })
        };
    let width = (side - 1) as f64 * step_px;
    // Length scales from 2 steps to the lattice width, g from 1e-4 to 10 (half decades).
    let coarse_l: Vec<f64> = (0..8)
        .map(|k| 2.0 * step_px * (width / (2.0 * step_px)).powf(k as f64 / 7.0))
        .collect();
    let coarse_g: Vec<[f64; 2]> = (-8..=2)
        .rev()
        .map(|k| [10f64.powf(k as f64 * 0.5); 2])
        .collect();
    let mut best: Best = None;
    let consider = |l: f64, r: AxisBest, best: &mut Best| {
        let total = r[0].0 + r[1].0;
        if best.is_none_or(|b| total < b.0) {
            *best = Some((total, l, r));
        }
    };
    for &l in &coarse_l {
        if let Some(r) = at_length(l, &coarse_g)? {
            consider(l, r, &mut best);
        }
    }
    // A finer grid around the best: l by 2^(1/4), g by 10^(1/8).
    if let Some((_, l0, r0)) = best {
        for kl in -2..=2 {
            let l = l0 * 2f64.powf(kl as f64 / 4.0);
            let gs: Vec<[f64; 2]> = (-3..=3)
                .rev()
                .map(|kg| {
                    let f = 10f64.powf(kg as f64 / 8.0);
                    [r0[0].1 * f, r0[1].1 * f]
                })
                .collect();
            if let Some(r) = at_length(l, &gs)? {
                consider(l, r, &mut best);
            }
        }
    }
    let (_, length_px, r) = best.ok_or(LatticeGpError::NoData)?;
    let hyper = LatticeGpHyper {
        length_px,
        signal_var_px2: [r[0].2, r[1].2],
        noise_var_px2: [r[0].1 * r[0].2, r[1].1 * r[1].2],
    };
    Ok(HyperFit {
        hyper,
        log_likelihood: [-0.5 * r[0].0, -0.5 * r[1].0],
        noise_given: noise_var_px2.is_some(),
        evaluations,
    })
}

/// Node statistics of samples binned onto the bounded model's lattice (the same geometry and
/// bilinear weights as [`crate::estimators::grnn::online::OnlineGrnn`]): counts, sums and sums of
/// squares.
#[derive(Debug, Clone, PartialEq)]
pub struct LatticeStats {
    pub side: usize,
    pub origin_px: f64,
    pub step_px: f64,
    pub counts: Vec<f64>,
    pub sums: Vec<[f64; 2]>,
    pub sum_squares: Vec<[f64; 2]>,
    /// Samples binned.
    pub samples: usize,
    /// Samples refused for a non-finite field.
    pub rejected: usize,
}

impl LatticeStats {
    /// An empty lattice over `detector` edge to edge with a step of at most `max_step_px` that
    /// divides it evenly (as the bounded model lays out its grid).
    pub fn new(detector: &Detector, max_step_px: f64) -> Result<Self, LatticeGpError> {
        let pixels = f64::from(detector.pixels);
        if !(max_step_px.is_finite() && max_step_px >= 0.5 && max_step_px <= pixels) {
            return Err(LatticeGpError::Geometry {
                side: 0,
                step_px: max_step_px,
            });
        }
        let side = (pixels / max_step_px).ceil().max(1.0) as usize + 1;
        let half = detector.half_extent_px();
        let n = side * side;
        Ok(Self {
            side,
            origin_px: -half,
            step_px: 2.0 * half / (side - 1) as f64,
            counts: vec![0.0; n],
            sums: vec![[0.0; 2]; n],
            sum_squares: vec![[0.0; 2]; n],
            samples: 0,
            rejected: 0,
        })
    }

    /// Lower node index and the weight of the upper node along one axis (clamped).
    fn locate(&self, value_px: f64) -> (usize, f64) {
        let g = ((value_px - self.origin_px) / self.step_px).clamp(0.0, (self.side - 1) as f64);
        let lower = (g.floor() as usize).min(self.side - 2);
        (lower, g - lower as f64)
    }

    /// Bin one sample (position only); a non-finite sample is counted in `rejected`.
    pub fn add(&mut self, sample: &Sample) {
        if !sample.is_finite() {
            self.rejected += 1;
            return;
        }
        let (ix, tx) = self.locate(sample.x_meas_px);
        let (iy, ty) = self.locate(sample.y_meas_px);
        let base = iy * self.side + ix;
        let e = sample.error_px;
        for (offset, w) in [
            (0, (1.0 - tx) * (1.0 - ty)),
            (1, tx * (1.0 - ty)),
            (self.side, (1.0 - tx) * ty),
            (self.side + 1, tx * ty),
        ] {
            let k = base + offset;
            self.counts[k] += w;
            for (a, v) in e.iter().enumerate() {
                self.sums[k][a] += w * v;
                self.sum_squares[k][a] += w * v * v;
            }
        }
        self.samples += 1;
    }

    /// Take out a sample that [`Self::add`] binned (the statistics are sums, so this is exact
    /// up to rounding): the streaming calibrate's held-out rows. A non-finite sample is ignored.
    pub fn subtract(&mut self, sample: &Sample) {
        if !sample.is_finite() {
            return;
        }
        let (ix, tx) = self.locate(sample.x_meas_px);
        let (iy, ty) = self.locate(sample.y_meas_px);
        let base = iy * self.side + ix;
        let e = sample.error_px;
        for (offset, w) in [
            (0, (1.0 - tx) * (1.0 - ty)),
            (1, tx * (1.0 - ty)),
            (self.side, (1.0 - tx) * ty),
            (self.side + 1, tx * ty),
        ] {
            let k = base + offset;
            self.counts[k] = (self.counts[k] - w).max(0.0);
            for (a, v) in e.iter().enumerate() {
                self.sums[k][a] -= w * v;
                self.sum_squares[k][a] = (self.sum_squares[k][a] - w * v * v).max(0.0);
            }
        }
        self.samples = self.samples.saturating_sub(1);
    }

    /// Bin every sample.
    pub fn from_samples(
        detector: &Detector,
        max_step_px: f64,
        samples: &[Sample],
    ) -> Result<Self, LatticeGpError> {
        let mut stats = Self::new(detector, max_step_px)?;
        for s in samples {
            stats.add(s);
        }
        Ok(stats)
    }
}

/// The lattice GP as an estimator: the posterior mean on the lattice, interpolated bilinearly
/// (covariates are not modelled: position only).
#[derive(Debug, Clone)]
pub struct LatticeGp {
    side: usize,
    origin_px: f64,
    step_px: f64,
    hyper: LatticeGpHyper,
    noise_given: bool,
    solution: LatticeGpSolution,
}

impl LatticeGp {
    /// Fit to binned statistics: the given hyperparameters, or [`fit_hyper`] with the noise from
    /// [`noise_from_spread`] where the data allow it. An unconverged solve is an error.
    pub fn fit(
        stats: &LatticeStats,
        hyper: Option<LatticeGpHyper>,
    ) -> Result<Self, LatticeGpError> {
        let (hyper, noise_given) = match hyper {
            Some(h) => (h, false),
            None => {
                let noise = noise_from_spread(&stats.counts, &stats.sums, &stats.sum_squares);
                let fit = fit_hyper(stats.side, stats.step_px, &stats.counts, &stats.sums, noise)?;
                (fit.hyper, fit.noise_given)
            }
        };
        let solution = posterior_mean_on_lattice(
            stats.side,
            stats.step_px,
            &stats.counts,
            &stats.sums,
            &hyper,
            DEFAULT_TOLERANCE,
            None,
        )?;
        if !solution.is_converged() {
            return Err(LatticeGpError::NotConverged {
                iterations: solution.iterations,
                residual: solution.residual,
            });
        }
        Ok(Self {
            side: stats.side,
            origin_px: stats.origin_px,
            step_px: stats.step_px,
            hyper,
            noise_given,
            solution,
        })
    }

    /// Bin `samples` onto the lattice over `detector` (step at most `max_step_px`) and fit with
    /// hyperparameters chosen from the data (`calibrate --estimator lattice-gp`). Covariates are
    /// not modelled; non-finite samples are left out.
    pub fn from_samples(
        samples: &[Sample],
        detector: &Detector,
        max_step_px: f64,
    ) -> Result<Self, LatticeGpError> {
        Self::fit(
            &LatticeStats::from_samples(detector, max_step_px, samples)?,
            None,
        )
    }

    /// The hyperparameters used.
    pub fn hyper(&self) -> LatticeGpHyper {
        self.hyper
    }

    /// Whether the noise came from the within-node spread.
    pub fn noise_from_spread(&self) -> bool {
        self.noise_given
    }

    /// The lattice solution (mean per node, CG outcome).
    pub fn solution(&self) -> &LatticeGpSolution {
        &self.solution
    }
}

impl ErrorEstimator for LatticeGp {
    fn estimate(&self, x_meas_px: f64, y_meas_px: f64, _p: &Covariates) -> Option<[f64; 2]> {
        let locate = |v: f64| {
            let g = ((v - self.origin_px) / self.step_px).clamp(0.0, (self.side - 1) as f64);
            let lower = (g.floor() as usize).min(self.side - 2);
            (lower, g - lower as f64)
        };
        if !(x_meas_px.is_finite() && y_meas_px.is_finite()) {
            return None;
        }
        let (ix, tx) = locate(x_meas_px);
        let (iy, ty) = locate(y_meas_px);
        let m = &self.solution.mean_px;
        let k = iy * self.side + ix;
        let s = self.side;
        let mut out = [0.0; 2];
        for (a, o) in out.iter_mut().enumerate() {
            *o = (1.0 - ty) * ((1.0 - tx) * m[k][a] + tx * m[k + 1][a])
                + ty * ((1.0 - tx) * m[k + s][a] + tx * m[k + s + 1][a]);
        }
        Some(out)
    }
}

/// Folds of [`cross_validated_rms`] (the daemon's reservoir ranking).
pub const CV_FOLDS: usize = 10;

/// Nodes per side of the coarse lattice [`cross_validated_rms`] fits the hyperparameters on.
const CV_FIT_SIDE: u32 = 17;

/// The lattice GP's cross-validated error on `samples`, in the units of the kernel estimators'
/// leave-one-out score (`sigma::CvPoint::loo_rms_px`: RMS over samples and both axes), so the
/// daemon can rank it beside them on its reservoir. The hyperparameters come from [`fit_hyper`]
/// on all the samples binned to a coarse lattice of 17 nodes per side (a few
/// samples per node where the model's 8 px lattice would hold about one; the noise from
/// [`noise_from_spread`] there), then for each of `folds` folds (sample index modulo `folds`)
/// the posterior mean on the `max_step_px` lattice (R&W eq 2.25, [`posterior_mean_on_lattice`])
/// is solved from the other folds and interpolated bilinearly at the held-out samples. Each
/// prediction rests on `(folds - 1) / folds` of the data where leave-one-out rests on all but
/// one, so the score errs slightly against the GP: a switch to it is earned. Non-finite samples
/// are left out. Returns the score and the hyperparameters used.
pub fn cross_validated_rms(
    samples: &[Sample],
    detector: &Detector,
    max_step_px: f64,
    folds: usize,
) -> Result<(f64, LatticeGpHyper), LatticeGpError> {
    let (errors, hyper) = cross_validated_errors(samples, detector, max_step_px, folds, None)?;
    let finite: Vec<f64> = errors.into_iter().filter(|e| e.is_finite()).collect();
    Ok((
        (finite.iter().sum::<f64>() / (2 * finite.len()) as f64).sqrt(),
        hyper,
    ))
}

/// [`cross_validated_rms`] sample by sample: each sample's held-out squared error summed over
/// both axes, in the order of `samples` (NaN for a sample that is not finite, which is left
/// out of the fit), for a paired comparison with the kernel estimators' leave-one-out errors
/// on the same samples. The folds are the finite samples' indices modulo `folds`. With `fixed`
/// hyperparameters (the live model's `model.gp_length_px` etc.) they are used as given, so the
/// GP scored is the one that would serve; otherwise they are fitted to the samples.
pub fn cross_validated_errors(
    samples: &[Sample],
    detector: &Detector,
    max_step_px: f64,
    folds: usize,
    fixed: Option<LatticeGpHyper>,
) -> Result<(Vec<f64>, LatticeGpHyper), LatticeGpError> {
    let finite: Vec<(usize, &Sample)> = samples
        .iter()
        .enumerate()
        .filter(|(_, s)| s.is_finite())
        .collect();
    if folds < 2 || finite.len() < folds {
        return Err(LatticeGpError::NoData);
    }
    let hyper = match fixed {
        Some(hyper) => hyper,
        None => {
            let coarse_step = f64::from(detector.pixels) / f64::from(CV_FIT_SIDE - 1);
            let mut coarse = LatticeStats::new(detector, coarse_step)?;
            finite.iter().for_each(|(_, s)| coarse.add(s));
            let noise = noise_from_spread(&coarse.counts, &coarse.sums, &coarse.sum_squares);
            fit_hyper(
                coarse.side,
                coarse.step_px,
                &coarse.counts,
                &coarse.sums,
                noise,
            )?
            .hyper
        }
    };
    let mut warm: Option<Vec<[f64; 2]>> = None;
    let mut errors = vec![f64::NAN; samples.len()];
    for fold in 0..folds {
        let mut train = LatticeStats::new(detector, max_step_px)?;
        for (i, (_, s)) in finite.iter().enumerate() {
            if i % folds != fold {
                train.add(s);
            }
        }
        let solution = posterior_mean_on_lattice(
            train.side,
            train.step_px,
            &train.counts,
            &train.sums,
            &hyper,
            DEFAULT_TOLERANCE,
            warm.as_deref(),
        )?;
        if !solution.is_converged() {
            return Err(LatticeGpError::NotConverged {
                iterations: solution.iterations,
                residual: solution.residual,
            });
        }
        for (k, s) in finite.iter().skip(fold).step_by(folds) {
            let (ix, tx) = train.locate(s.x_meas_px);
            let (iy, ty) = train.locate(s.y_meas_px);
            let (base, side, m) = (iy * train.side + ix, train.side, &solution.mean_px);
            let mut squared = 0.0;
            for (a, e) in s.error_px.iter().enumerate() {
                let predicted = (1.0 - ty) * ((1.0 - tx) * m[base][a] + tx * m[base + 1][a])
                    + ty * ((1.0 - tx) * m[base + side][a] + tx * m[base + side + 1][a]);
                squared += (e - predicted).powi(2);
            }
            errors[*k] = squared;
        }
        warm = Some(solution.weights);
    }
    Ok((errors, hyper))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::gp::{GaussianProcess, GpHyper, GpOptions};
    use crate::estimators::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
    use crate::estimators::interface::InputScale;
    use crate::support::rng::SimRng;
    use nalgebra::DVector;

    const SIDE: usize = 17;
    const STEP: f64 = 8.0;

    fn hyper() -> LatticeGpHyper {
        LatticeGpHyper {
            length_px: 30.0,
            signal_var_px2: [3e-3, 5e-3],
            noise_var_px2: [4e-4, 1e-3],
        }
    }

    /// Counts with empty, fractional and large nodes around `scale`, and sums of a smooth map
    /// plus noise.
    fn statistics(seed: u64, scale: f64, empty_fraction: f64) -> (Vec<f64>, Vec<[f64; 2]>) {
        let mut rng = SimRng::new(seed);
        let mut counts = Vec::new();
        let mut sums = Vec::new();
        for iy in 0..SIDE {
            for ix in 0..SIDE {
                let c = if rng.uniform() < empty_fraction {
                    0.0
                } else {
                    scale * rng.uniform_in(0.05, 2.0)
                };
                let (x, y) = (ix as f64 * STEP, iy as f64 * STEP);
                let f = [0.05 * (x / 40.0).sin() + 0.01, 0.04 * (y / 30.0).cos()];
                counts.push(c);
                sums.push([
                    c * (f[0] + 0.02 * rng.normal() / c.max(1e-9).sqrt()),
                    c * (f[1] + 0.02 * rng.normal() / c.max(1e-9).sqrt()),
                ]);
            }
        }
        (counts, sums)
    }

    /// R&W eq 2.25 over the non-empty nodes with noise `sigma^2 / c_n`, written out densely and
    /// solved by nalgebra's Cholesky: `m = mu + K_NS (K_SS + sigma^2 C_S^-1)^-1 (ybar_S - mu)`.
    fn dense_posterior_mean(
        counts: &[f64],
        sums: &[[f64; 2]],
        h: &LatticeGpHyper,
    ) -> Vec<[f64; 2]> {
        dense_posterior_mean_on(SIDE, STEP, counts, sums, h)
    }

    /// [`dense_posterior_mean`] on a lattice of `side` nodes per side `step` px apart.
    fn dense_posterior_mean_on(
        side: usize,
        step: f64,
        counts: &[f64],
        sums: &[[f64; 2]],
        h: &LatticeGpHyper,
    ) -> Vec<[f64; 2]> {
        let n = counts.len();
        let pos = |k: usize| ((k % side) as f64 * step, (k / side) as f64 * step);
        let occupied: Vec<usize> = (0..n).filter(|&k| counts[k] > 0.0).collect();
        let total: f64 = counts.iter().sum();
        let mut out = vec![[0.0; 2]; n];
        for axis in 0..2 {
            let s = h.signal_var_px2[axis];
            let kern = |a: usize, b: usize| {
                let (pa, pb) = (pos(a), pos(b));
                let d2 = (pa.0 - pb.0).powi(2) + (pa.1 - pb.1).powi(2);
                s * (-d2 / (2.0 * h.length_px * h.length_px)).exp()
            };
            let mu = sums.iter().map(|v| v[axis]).sum::<f64>() / total;
            let m = occupied.len();
            let kss = DMatrix::from_fn(m, m, |i, j| {
                kern(occupied[i], occupied[j])
                    + if i == j {
                        h.noise_var_px2[axis] / counts[occupied[i]]
                    } else {
                        0.0
                    }
            });
            let y = DVector::from_fn(m, |i, _| sums[occupied[i]][axis] / counts[occupied[i]] - mu);
            let alpha = kss.cholesky().expect("positive definite").solve(&y);
            for (k, o) in out.iter_mut().enumerate() {
                let dot: f64 = (0..m).map(|i| kern(k, occupied[i]) * alpha[i]).sum();
                o[axis] = mu + dot;
            }
        }
        out
    }

    fn relative_error(got: &[[f64; 2]], want: &[[f64; 2]], mu: [f64; 2]) -> f64 {
        let mut err: f64 = 0.0;
        let mut size: f64 = 0.0;
        for (g, w) in got.iter().zip(want) {
            for a in 0..2 {
                err = err.max((g[a] - w[a]).abs());
                size = size.max((w[a] - mu[a]).abs());
            }
        }
        err / size
    }

    /// Oracle (a): the Kronecker CG solve against the textbook form solved densely, with empty,
    /// sparse and very full nodes (10^8-like counts, the worst-conditioned case).
    #[test]
    fn matches_a_dense_cholesky_of_the_textbook_form() {
        for (seed, scale, empty) in [
            (1, 1.0, 0.3),
            (2, 0.2, 0.7),
            (3, 6000.0, 0.0),
            (4, 6000.0, 0.1),
        ] {
            let (counts, sums) = statistics(seed, scale, empty);
            let got = posterior_mean_on_lattice(SIDE, STEP, &counts, &sums, &hyper(), 1e-12, None)
                .unwrap();
            assert!(
                got.is_converged(),
                "seed {seed} {:?} {:?}",
                got.iterations,
                got.residual
            );
            let want = dense_posterior_mean(&counts, &sums, &hyper());
            let rel = relative_error(&got.mean_px, &want, got.prior_mean_px);
            eprintln!(
                "seed {seed} scale {scale}: CG iterations {:?}, residual {:?}, relative error {rel:.2e}",
                got.iterations, got.residual
            );
            assert!(rel < 1e-8, "seed {seed}: relative error {rel:e}");
        }
    }

    /// Oracle (b): samples placed exactly on nodes (several per node, some nodes empty) make the
    /// binned model the exact GP; the exact GP of `gp.rs` on the raw samples at the same
    /// hyperparameters gives the same map at every node, empty ones included.
    /// The exact GP ([`crate::estimators::gp`]) with the lattice GP's hyperparameters, per axis.
    fn exact_gp_options(h: &LatticeGpHyper) -> GpOptions {
        let per_axis = |a: usize| GpHyper {
            signal_var_px2: h.signal_var_px2[a],
            length_px: h.length_px,
            noise_var_px2: h.noise_var_px2[a],
        };
        GpOptions {
            hyper: Some([per_axis(0), per_axis(1)]),
            ..GpOptions::default()
        }
    }

    #[test]
    fn binned_model_equals_the_exact_gp_on_samples_at_the_nodes() {
        let detector = Detector::new(128, 8.0).unwrap();
        let mut rng = SimRng::new(7);
        let mut samples = Vec::new();
        for iy in 0..SIDE {
            for ix in 0..SIDE {
                let copies = (rng.uniform() * 4.0) as usize;
                let (x, y) = (-64.0 + STEP * ix as f64, -64.0 + STEP * iy as f64);
                for _ in 0..copies {
                    samples.push(Sample {
                        x_meas_px: x,
                        y_meas_px: y,
                        covariates: Covariates::default(),
                        error_px: [
                            0.05 * (x / 40.0).sin() + 0.02 * rng.normal(),
                            0.03 * (y / 25.0).cos() + 0.02 * rng.normal(),
                        ],
                    });
                }
            }
        }
        let h = hyper();
        let stats = LatticeStats::from_samples(&detector, 8.0, &samples).unwrap();
        assert_eq!((stats.side, stats.step_px), (SIDE, STEP));
        assert!(stats.counts.contains(&0.0));
        let lattice = LatticeGp::fit(&stats, Some(h)).unwrap();
        let options = exact_gp_options(&h);
        let exact = GaussianProcess::fit(&samples, InputScale::POSITION_ONLY, &options).unwrap();
        let p = Covariates::default();
        let mut want = Vec::new();
        let mut got = Vec::new();
        for iy in 0..SIDE {
            for ix in 0..SIDE {
                let (x, y) = (-64.0 + STEP * ix as f64, -64.0 + STEP * iy as f64);
                want.push(exact.estimate(x, y, &p).unwrap());
                got.push(lattice.estimate(x, y, &p).unwrap());
            }
        }
        let rel = relative_error(&got, &want, lattice.solution().prior_mean_px);
        assert!(rel < 1e-7, "relative error {rel:e}");
    }

    /// Oracle: with every sample on a node (binning exact), each fold of
    /// [`cross_validated_rms`] is the exact GP ([`crate::estimators::gp`]) fitted on the other
    /// folds with the same hyperparameters, so the score equals that computed by brute force.
    #[test]
    fn cross_validated_rms_equals_k_fold_of_the_exact_gp() {
        let detector = Detector::new(128, 8.0).unwrap();
        let mut rng = SimRng::new(11);
        let mut samples = Vec::new();
        for _ in 0..600 {
            let (ix, iy) = (rng.below(SIDE as u64), rng.below(SIDE as u64));
            let (x, y) = (-64.0 + STEP * ix as f64, -64.0 + STEP * iy as f64);
            samples.push(Sample {
                x_meas_px: x,
                y_meas_px: y,
                covariates: Covariates::default(),
                error_px: [
                    0.05 * (x / 40.0).sin() + 0.02 * rng.normal(),
                    0.03 * (y / 25.0).cos() + 0.02 * rng.normal(),
                ],
            });
        }
        let folds = 5;
        let (score, h) = cross_validated_rms(&samples, &detector, 8.0, folds).unwrap();
        let p = Covariates::default();
        // Each sample's held-out squared error of the exact GP with hyperparameters `hyper`.
        let brute_force = |hyper: &LatticeGpHyper| -> Vec<f64> {
            let options = exact_gp_options(hyper);
            let mut own = vec![0.0; samples.len()];
            for fold in 0..folds {
                let train: Vec<Sample> = samples
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| i % folds != fold)
                    .map(|(_, s)| *s)
                    .collect();
                let exact =
                    GaussianProcess::fit(&train, InputScale::POSITION_ONLY, &options).unwrap();
                for (i, s) in samples.iter().enumerate().skip(fold).step_by(folds) {
                    let e = exact.estimate(s.x_meas_px, s.y_meas_px, &p).unwrap();
                    own[i] = (s.error_px[0] - e[0]).powi(2) + (s.error_px[1] - e[1]).powi(2);
                }
            }
            own
        };
        // Hyperparameters fitted, and given (a length scale twice the fitted one).
        let given = LatticeGpHyper {
            length_px: 2.0 * h.length_px,
            ..h
        };
        for fixed in [None, Some(given)] {
            let (per_sample, used) =
                cross_validated_errors(&samples, &detector, 8.0, folds, fixed).unwrap();
            assert_eq!(used, fixed.unwrap_or(h));
            let own = brute_force(&used);
            for (i, (a, b)) in per_sample.iter().zip(&own).enumerate() {
                assert!((a - b).abs() < 1e-6 * b.max(1e-8), "sample {i}: {a} vs {b}");
            }
        }
        let squared: f64 = brute_force(&h).iter().sum();
        let want = (squared / (2 * samples.len()) as f64).sqrt();
        assert!((score - want).abs() < 1e-6 * want, "{score} vs {want}");
        // Noise 0.02 px: the held-out error cannot be below it, and a sane fit is near it.
        assert!(score > 0.019 && score < 0.03, "{score}");
    }

    /// Oracle (c): the reported residual is the true one (recomputed densely here), an
    /// unreachable tolerance ends at the cap with `converged` false, and a warm start from a
    /// nearby solution saves iterations and lands on the same answer.
    #[test]
    fn cg_reports_its_outcome_and_warm_starts() {
        let (counts, sums) = statistics(5, 3000.0, 0.05);
        let h = hyper();
        let cold = posterior_mean_on_lattice(SIDE, STEP, &counts, &sums, &h, 1e-10, None).unwrap();
        assert!(cold.is_converged() && cold.iterations[0] > 0);
        // The true relative residual of axis 0 from the returned weights, densely.
        let n = counts.len();
        let g = h.noise_var_px2[0] / h.signal_var_px2[0];
        let k1 = axis_kernel(SIDE, STEP, h.length_px);
        let b: Vec<f64> = (0..n)
            .map(|k| {
                if counts[k] > 0.0 {
                    cold.weights[k][0] / counts[k].sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        let mu = cold.prior_mean_px[0];
        let mut res2 = 0.0;
        let mut rhs2 = 0.0;
        for i in 0..n {
            let mut av = g * b[i];
            for j in 0..n {
                let kij = k1[(i % SIDE, j % SIDE)] * k1[(i / SIDE, j / SIDE)];
                av += counts[i].sqrt() * kij * counts[j].sqrt() * b[j];
            }
            let rhs = if counts[i] > 0.0 {
                (sums[i][0] - mu * counts[i]) / counts[i].sqrt()
            } else {
                0.0
            };
            res2 += (rhs - av).powi(2);
            rhs2 += rhs * rhs;
        }
        let residual = (res2 / rhs2).sqrt();
        assert!(
            (residual - cold.residual[0]).abs() < 1e-3 * residual + 1e-14,
            "reported {} vs dense {residual}",
            cold.residual[0]
        );
        let capped =
            posterior_mean_on_lattice(SIDE, STEP, &counts, &sums, &h, 1e-300, None).unwrap();
        assert!(!capped.is_converged());
        assert_eq!(capped.iterations, [MAX_ITERATIONS; 2]);
        assert!(capped.residual.iter().all(|r| *r > 1e-300));
        // 2% more data everywhere: warm from the previous weights.
        let more: Vec<f64> = counts.iter().map(|c| 1.02 * c).collect();
        let more_sums: Vec<[f64; 2]> = sums
            .iter()
            .map(|s| [1.02 * s[0], 1.02 * s[1] + 1e-4])
            .collect();
        let from_cold =
            posterior_mean_on_lattice(SIDE, STEP, &more, &more_sums, &h, 1e-10, None).unwrap();
        let warm = posterior_mean_on_lattice(
            SIDE,
            STEP,
            &more,
            &more_sums,
            &h,
            1e-10,
            Some(&cold.weights),
        )
        .unwrap();
        assert!(warm.is_converged());
        assert!(
            warm.iterations[0] < from_cold.iterations[0],
            "warm {:?} cold {:?}",
            warm.iterations,
            from_cold.iterations
        );
        assert!(relative_error(&warm.mean_px, &from_cold.mean_px, warm.prior_mean_px) < 1e-8);
    }

    /// The log determinant the likelihood uses is exact for separable counts: against the dense
    /// `log|K0_SS + g C_S^-1|` from nalgebra's Cholesky.
    #[test]
    fn separable_log_determinant_is_exact_for_separable_counts() {
        let edge = |i: usize| if i == 0 || i == SIDE - 1 { 0.5 } else { 1.0 };
        let counts: Vec<f64> = (0..SIDE * SIDE)
            .map(|k| {
                40.0 * edge(k % SIDE)
                    * edge(k / SIDE)
                    * (1.0 + 0.3 * ((k % SIDE) as f64 / 5.0).sin())
            })
            .collect();
        let system = LatticeSystem::new(SIDE, STEP, 30.0, &counts).unwrap();
        let k1 = axis_kernel(SIDE, STEP, 30.0);
        for g in [1e-3, 0.1, 3.0] {
            let n = counts.len();
            let dense = DMatrix::from_fn(n, n, |i, j| {
                k1[(i % SIDE, j % SIDE)] * k1[(i / SIDE, j / SIDE)]
                    + if i == j { g / counts[i] } else { 0.0 }
            });
            let l = dense.cholesky().unwrap();
            let want: f64 = 2.0 * l.l().diagonal().iter().map(|v| v.ln()).sum::<f64>();
            let got = system.precond.log_det(g) - counts.iter().map(|c| c.ln()).sum::<f64>();
            assert!(
                (got - want).abs() < 1e-6 * want.abs().max(1.0),
                "g {g}: {got} vs {want}"
            );
        }
    }

    /// The binning against the bounded model's own accumulators (an independent implementation
    /// of the same bilinear weights).
    #[test]
    fn binning_matches_the_bounded_model() {
        let detector = Detector::default();
        let mut rng = SimRng::new(3);
        let samples: Vec<Sample> = (0..3000)
            .map(|_| Sample {
                x_meas_px: rng.uniform_in(-260.0, 260.0),
                y_meas_px: rng.uniform_in(-260.0, 260.0),
                covariates: Covariates::default(),
                error_px: [rng.normal(), rng.normal()],
            })
            .collect();
        let stats = LatticeStats::from_samples(&detector, 8.0, &samples).unwrap();
        let mut model = OnlineGrnn::new(OnlineGrnnConfig::new(detector), 10.0).unwrap();
        for s in &samples {
            model.learn(s);
        }
        assert_eq!(model.accumulators().len(), stats.counts.len());
        for (k, a) in model.accumulators().iter().enumerate() {
            assert!((a[2] - stats.counts[k]).abs() < 1e-12);
            assert!((a[0] - stats.sums[k][0]).abs() < 1e-12);
            assert!((a[1] - stats.sums[k][1]).abs() < 1e-12);
        }
        assert_eq!(stats.samples, 3000);
    }

    /// The within-node spread recovers the noise of a flat map (0.02 px and 0.05 px).
    #[test]
    fn noise_from_spread_recovers_the_noise() {
        let detector = Detector::new(128, 8.0).unwrap();
        let mut rng = SimRng::new(11);
        let mut stats = LatticeStats::new(&detector, 8.0).unwrap();
        for _ in 0..100_000 {
            stats.add(&Sample {
                x_meas_px: rng.uniform_in(-64.0, 64.0),
                y_meas_px: rng.uniform_in(-64.0, 64.0),
                covariates: Covariates::default(),
                error_px: [0.01 + 0.02 * rng.normal(), -0.03 + 0.05 * rng.normal()],
            });
        }
        let noise = noise_from_spread(&stats.counts, &stats.sums, &stats.sum_squares).unwrap();
        assert!((noise[0] / 4e-4 - 1.0).abs() < 0.03, "{noise:?}");
        assert!((noise[1] / 2.5e-3 - 1.0).abs() < 0.03, "{noise:?}");
        // Too little data: no estimate.
        let sparse = LatticeStats::from_samples(&detector, 8.0, &[]).unwrap();
        assert_eq!(
            noise_from_spread(&sparse.counts, &sparse.sums, &sparse.sum_squares),
            None
        );
    }

    /// Bad input is refused by name, never a panic.
    #[test]
    fn bad_input_is_refused() {
        let (counts, sums) = statistics(1, 1.0, 0.2);
        let h = hyper();
        let run = |c: &[f64], s: &[[f64; 2]], h: &LatticeGpHyper, tol: f64| {
            posterior_mean_on_lattice(SIDE, STEP, c, s, h, tol, None).err()
        };
        assert_eq!(
            run(&counts[1..], &sums, &h, 1e-8),
            Some(LatticeGpError::Length {
                expected: 289,
                found: 288
            })
        );
        let mut bad = counts.clone();
        bad[5] = -1.0;
        assert_eq!(
            run(&bad, &sums, &h, 1e-8),
            Some(LatticeGpError::BadStatistic(5))
        );
        let mut nan = sums.clone();
        nan[7][1] = f64::NAN;
        assert_eq!(
            run(&counts, &nan, &h, 1e-8),
            Some(LatticeGpError::BadStatistic(7))
        );
        assert_eq!(
            run(&vec![0.0; 289], &vec![[0.0; 2]; 289], &h, 1e-8),
            Some(LatticeGpError::NoData)
        );
        let zero = LatticeGpHyper {
            length_px: 0.0,
            ..h
        };
        assert_eq!(
            run(&counts, &sums, &zero, 1e-8),
            Some(LatticeGpError::Hyper(zero))
        );
        assert_eq!(
            run(&counts, &sums, &h, 0.0),
            Some(LatticeGpError::Tolerance(0.0))
        );
        assert!(matches!(
            posterior_mean_on_lattice(1, STEP, &[1.0], &[[0.0; 2]], &h, 1e-8, None),
            Err(LatticeGpError::Geometry { .. })
        ));
        // A warm start of the wrong length is ignored (the answer is the cold one).
        let cold = posterior_mean_on_lattice(SIDE, STEP, &counts, &sums, &h, 1e-10, None).unwrap();
        let odd =
            posterior_mean_on_lattice(SIDE, STEP, &counts, &sums, &h, 1e-10, Some(&[[1.0; 2]; 3]))
                .unwrap();
        assert_eq!(cold, odd);
    }

    /// Run `f` on its own thread and wait at most `limit` for its answer: a solve that does not
    /// return in time fails the test (its thread is left behind, spinning).
    fn within<R: Send + 'static>(
        limit: std::time::Duration,
        f: impl FnOnce() -> R + Send + 'static,
    ) -> R {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(f());
        });
        rx.recv_timeout(limit)
            .expect("the solve did not return within its limit")
    }

    const LIMIT: std::time::Duration = std::time::Duration::from_secs(30);

    /// A preconditioner that maps every residual to zero: no direction to search along. The
    /// solve ends, unconverged, within its iteration cap.
    #[test]
    fn a_zero_preconditioned_residual_ends_the_solve() {
        let (counts, sums) = statistics(7, 50.0, 0.1);
        let (converged, iterations) = within(LIMIT, move || {
            let (_, rhs, _) = check_inputs(SIDE, STEP, &counts, &sums).unwrap();
            let mut system = LatticeSystem::new(SIDE, STEP, 30.0, &counts).unwrap();
            system.precond.lx = vec![f64::INFINITY; SIDE];
            system.precond.ly = vec![f64::INFINITY; SIDE];
            let cg = system.solve(&rhs[0], 0.1, 1e-8, DMatrix::zeros(SIDE, SIDE));
            (cg.converged, cg.iterations)
        });
        assert!(!converged);
        assert!((1..=MAX_ITERATIONS).contains(&iterations), "{iterations}");
    }

    /// An indefinite operator (a negative noise ratio: eigenvalues on both sides of zero), on
    /// which CG has no guarantee: the solve ends within its cap, and does not claim to have
    /// converged unless its true residual says so.
    #[test]
    fn an_indefinite_operator_ends_the_solve() {
        for g in [-1.0, -1e-3, -50.0] {
            let (counts, sums) = statistics(8, 20.0, 0.2);
            let (converged, iterations, residual) = within(LIMIT, move || {
                let (_, rhs, _) = check_inputs(SIDE, STEP, &counts, &sums).unwrap();
                let mut system = LatticeSystem::new(SIDE, STEP, 30.0, &counts).unwrap();
                let cg = system.solve(&rhs[1], g, 1e-10, DMatrix::zeros(SIDE, SIDE));
                (cg.converged, cg.iterations, cg.residual)
            });
            assert!(iterations <= MAX_ITERATIONS, "g {g}: {iterations}");
            assert!(!converged || residual <= 1e-10, "g {g}: {residual}");
        }
    }

    /// A right side holding NaN: refused at the public entry, and the solver itself returns at
    /// once, unconverged.
    #[test]
    fn nan_data_is_refused_and_never_iterated_on() {
        let (counts, mut sums) = statistics(9, 50.0, 0.1);
        sums[40][0] = f64::NAN;
        assert_eq!(
            posterior_mean_on_lattice(SIDE, STEP, &counts, &sums, &hyper(), 1e-8, None),
            Err(LatticeGpError::BadStatistic(40))
        );
        let (converged, iterations) = within(LIMIT, move || {
            let mut system = LatticeSystem::new(SIDE, STEP, 30.0, &counts).unwrap();
            let mut rhs = DMatrix::from_element(SIDE, SIDE, 1e-3);
            rhs[(3, 4)] = f64::NAN;
            let cg = system.solve(&rhs, 0.1, 1e-8, DMatrix::zeros(SIDE, SIDE));
            (cg.converged, cg.iterations)
        });
        assert!(!converged);
        assert_eq!(iterations, 0);
    }

    /// The posterior mean is linear in the data (at given hyperparameters it depends on them
    /// only through the length scale and `g`): sums scaled by `k` give the mean scaled by `k`.
    /// At `k` = 1e-160 the squared residuals are below the smallest normal number, where an
    /// unscaled recursion breaks down; at 1e150 they overflow.
    #[test]
    fn data_of_any_magnitude_gives_the_scaled_mean() {
        let (counts, sums) = statistics(10, 30.0, 0.1);
        let h = hyper();
        let unit = posterior_mean_on_lattice(SIDE, STEP, &counts, &sums, &h, 1e-8, None).unwrap();
        assert!(unit.is_converged());
        for k in [1e-160, 1e-100, 1e100, 1e150] {
            let (counts, sums) = (counts.clone(), sums.clone());
            let scaled = within(LIMIT, move || {
                let sums: Vec<[f64; 2]> = sums.iter().map(|s| [s[0] * k, s[1] * k]).collect();
                posterior_mean_on_lattice(SIDE, STEP, &counts, &sums, &h, 1e-8, None)
            });
            let scaled = scaled.unwrap_or_else(|e| panic!("k {k}: {e}"));
            assert!(scaled.is_converged(), "k {k}: {:?}", scaled.residual);
            let back: Vec<[f64; 2]> = scaled
                .mean_px
                .iter()
                .map(|m| [m[0] / k, m[1] / k])
                .collect();
            let err = relative_error(&back, &unit.mean_px, unit.prior_mean_px);
            assert!(err < 1e-6, "k {k}: relative error {err}");
        }
    }

    /// A solve or a hyperparameter search under a spent or cancelled budget stops and says so.
    #[test]
    fn a_stopped_budget_ends_solves_and_searches_with_its_reason() {
        use crate::support::budget::{Budget, Cancel};
        let (counts, sums) = statistics(11, 30.0, 0.1);
        let spent = Budget::new(&Cancel::new(), std::time::Duration::ZERO);
        let solved = spent
            .run(|| posterior_mean_on_lattice(SIDE, STEP, &counts, &sums, &hyper(), 1e-8, None));
        assert_eq!(
            solved,
            Err(LatticeGpError::Stopped(Stop::OverBudget(
                std::time::Duration::ZERO
            )))
        );
        let cancel = Cancel::new();
        cancel.cancel();
        let cancelled = Budget::new(&cancel, std::time::Duration::from_secs(3600));
        let fitted = cancelled.run(|| fit_hyper(SIDE, STEP, &counts, &sums, None));
        assert_eq!(
            fitted.map(|f| f.hyper),
            Err(LatticeGpError::Stopped(Stop::Cancelled))
        );
        // Outside the budget the same calls succeed.
        assert!(fit_hyper(SIDE, STEP, &counts, &sums, None).is_ok());
    }

    /// Real node statistics where a few bright stars repeat at the same pixels (the fixture's
    /// header): the separable fit of the counts leaves rows 47 decades below the rest, on which
    /// the preconditioner's eigensolver returned NaN and CG broke down at its first step. The
    /// solve converges and matches the textbook form (R&W eq 2.25) solved densely.
    #[test]
    fn repeated_stars_solve_and_match_the_dense_textbook_form() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/lattice-gp-repeated-stars.csv"
        );
        let (side, step) = (65, 8.0);
        let mut counts = vec![0.0; side * side];
        let mut sums = vec![[0.0; 2]; side * side];
        for line in std::fs::read_to_string(path).unwrap().lines().skip(4) {
            let v: Vec<f64> = line.split(',').map(|f| f.parse().unwrap()).collect();
            counts[v[0] as usize] = v[1];
            sums[v[0] as usize] = [v[2], v[3]];
        }
        let h = LatticeGpHyper {
            length_px: 131.2,
            signal_var_px2: [2.49e-3, 2.52e-3],
            noise_var_px2: [1.40e-3, 1.42e-3],
        };
        let got = within(LIMIT, {
            let (counts, sums) = (counts.clone(), sums.clone());
            move || posterior_mean_on_lattice(side, step, &counts, &sums, &h, 1e-10, None)
        })
        .unwrap();
        assert!(
            got.is_converged(),
            "{:?} {:?}",
            got.iterations,
            got.residual
        );
        let want = dense_posterior_mean_on(side, step, &counts, &sums, &h);
        let rel = relative_error(&got.mean_px, &want, got.prior_mean_px);
        assert!(rel < 1e-7, "relative error {rel:e}");
    }
}
