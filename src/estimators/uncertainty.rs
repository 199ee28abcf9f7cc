//! Uncertainty that a user can see: at each node of an exported map, the effective
//! sample count `n_eff` and an estimated standard error per axis of the estimate
//! ([`Uncertainty`]; grid columns `n_eff,se_x_px,se_y_px`, `protocols/csv-formats.md` §3).
//!
//! - **Kernel estimators** (the exact GRNN of eq 20-21 and its local-linear variant) are linear
//!   smoothers: the estimate at `X` is `sum_i h_i(X) Y^i` with equivalent weights `h_i`: the
//!   `gamma_i` of eq 21 for the GRNN, `e1^T M^-1 u_i w_i` for the weighted plane
//!   (`M = sum w u u^T`, `u = [1, dx / sigma, dy / sigma]`, the same ridge as the estimator).
//!   Then `n_eff = (sum h)^2 / sum h^2` (Kish) and, for independent noise of local variance
//!   `s^2(X)`, `se = s(X) sqrt(sum h^2)` per axis. The local residual variance `s^2(X)` is the
//!   kernel-weighted mean (weights of eq 21 at the estimator's sigma) of the squared
//!   leave-one-out residuals `r_i = Y^i - Y_hat_(-i)(X^i)` of the same estimator, each divided by
//!   `1 + sum_j h_ij^2` (the leave-one-out estimate's own share: `E[r_i^2] = s^2 (1 + sum h^2)`
//!   where the bias is small). The residuals are taken at up to [`MAX_RESIDUAL_PROBES`] samples
//!   (all of them below that; a seeded random subset above). The standard error is the noise
//!   part of the error only: it does not contain the smoother's bias.
//! - **The Gaussian process** ([`crate::estimators::gp`]): `se^2` is the posterior variance of the
//!   latent error profile (Rasmussen and Williams eq 2.26), `s (1 - r^T A^-1 r)`, computed for
//!   many nodes at once as `|L^-1 R|^2` by matrix products; `n_eff = w / se^2` (the white noise
//!   variance over it, averaged over the axes): the number of noise-level observations that
//!   would give that variance. With a trend (`gp-trend`, universal kriging) the variance adds
//!   the trend's share of R&W eq 2.42 ([`GaussianProcess::trend_variance_share`]).
//! - **The bounded model** ([`crate::estimators::grnn::online`]): `n_eff = (sum_k K_k B_k)^2 /
//!   sum_k K_k^2 B_k` over its centres (counts `B_k`, kernel `K_k` of eq 21 at the centre): each
//!   sample's weight in the estimate is a bilinear mix of its centres' kernel values, so by
//!   Jensen this is a lower bound of the Kish count of the samples' weights in the bounded
//!   estimate (and close to the exact GRNN's at the same sigma). The standard error comes
//!   either from samples (offline, as for the kernel estimators at the model's sigma) or, for a
//!   checkpoint, from per-centre sums of squared outputs `Q_k = sum w e^2` when the model keeps
//!   them: `s^2(X) = sum_k K_k (Q_k - A_k^2 / B_k) / sum_k K_k B_k` (the spread within the
//!   centres). [`attach_bounded`] gives a bounded model's grid its columns from these sums
//!   alone (`model export-grid`, `calibrate-record`, the streaming `calibrate`).

use crate::estimators::gp::GaussianProcess;
use crate::estimators::grnn::exact::ExactGrnn;
use crate::estimators::grnn::fastexp::exp_nonpositive;
use crate::estimators::grnn::online::OnlineGrnn;
use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::InputScale;
use crate::estimators::interface::Sample;
use crate::estimators::local_linear::LocalLinearGrnn;
use crate::measurement::covariates::Covariates;
use crate::measurement::distortion::DistortionGrid;
use crate::measurement::distortion::Uncertainty;
use crate::support::rng::SimRng;
use nalgebra::{DMatrix, DMatrixView, Matrix3, Vector3};
use std::any::Any;

/// Most samples whose leave-one-out residuals make the local residual variance.
pub const MAX_RESIDUAL_PROBES: usize = 5000;
/// Kernel weights below `exp(-REACH_EXPONENT)` of the nearest sample's are left out.
const REACH_EXPONENT: f64 = 40.0;

/// The grid with each node's uncertainty attached, for the estimators this module knows (the
/// exact GRNN, local-linear, the GP fitted with its variance kept, the bounded model); other
/// estimators leave the grid as it is. `samples` and `scale` are those the estimator was
/// fitted with and `p` the covariates the grid is drawn at.
pub fn attach(
    grid: DistortionGrid,
    estimator: &dyn ErrorEstimator,
    samples: &[Sample],
    scale: InputScale,
    p: &Covariates,
) -> DistortionGrid {
    let points: Vec<(f64, f64)> = grid.nodes().map(|(x, y, _)| (x, y)).collect();
    match at_points(estimator, samples, scale, &points, p) {
        Some(u) => grid.clone().with_uncertainty(u).unwrap_or(grid),
        None => grid,
    }
}

/// The uncertainty at each point for the estimators this module knows; `None` for others.
pub fn at_points(
    estimator: &dyn ErrorEstimator,
    samples: &[Sample],
    scale: InputScale,
    points: &[(f64, f64)],
    p: &Covariates,
) -> Option<Vec<Uncertainty>> {
    let any = estimator as &dyn Any;
    if let Some(m) = any.downcast_ref::<ExactGrnn>() {
        let k = KernelSmoother::new(m, m.sigma_px(), false);
        return Some(k.uncertainty(points, p));
    }
    if let Some(m) = any.downcast_ref::<LocalLinearGrnn>() {
        let k = KernelSmoother::new(m.base(), m.base().sigma_px(), true);
        return Some(k.uncertainty(points, p));
    }
    if let Some(gp) = any.downcast_ref::<GaussianProcess>() {
        return gp_uncertainty(gp, scale, points, p);
    }
    if let Some(m) = any.downcast_ref::<OnlineGrnn>() {
        let exact = ExactGrnn::from_samples(samples, m.config().scale, m.lattice_sigma_px());
        let smoother = KernelSmoother::new(&exact, exact.sigma_px(), false);
        let variance = smoother.residual_variance(points, p);
        let sums = bounded_sums(m, points, p, None);
        return Some(
            sums.iter()
                .zip(variance)
                .map(|(s, v)| {
                    let (n_eff, h2) = kish(s[0], s[1]);
                    Uncertainty {
                        n_eff,
                        se_px: [(v[0] * h2).sqrt(), (v[1] * h2).sqrt()],
                    }
                })
                .collect(),
        );
    }
    None
}

/// `f` over `items` on the available cores, order kept.
fn parallel_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    if threads <= 1 || items.len() < 64 {
        return items.iter().map(&f).collect();
    }
    let chunk = items.len().div_ceil(threads);
    std::thread::scope(|scope| {
        let handles: Vec<_> = items
            .chunks(chunk)
            .map(|part| {
                let f = &f;
                scope.spawn(move || part.iter().map(f).collect::<Vec<R>>())
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_default())
            .collect()
    })
}

/// Cells over the focal plane holding the indices of the points inside them, for finding the
/// samples within a kernel's reach.
struct CellIndex {
    origin: [f64; 2],
    cell_px: f64,
    side: [usize; 2],
    cells: Vec<Vec<u32>>,
}

impl CellIndex {
    fn new(points: &[[f64; 5]], cell_px: f64) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        if points.is_empty() {
            lo = [0.0; 2];
            hi = [0.0; 2];
        }
        let cell_px = cell_px.max(1e-6);
        // Bounded: at most 1024 cells per side, whatever sigma.
        let cell_px = cell_px.max((hi[0] - lo[0]).max(hi[1] - lo[1]) / 1024.0);
        let side = [0, 1].map(|k| ((hi[k] - lo[k]) / cell_px).floor() as usize + 1);
        let mut cells = vec![Vec::new(); side[0] * side[1]];
        for (i, p) in points.iter().enumerate() {
            let c = [0, 1].map(|k| (((p[k] - lo[k]) / cell_px) as usize).min(side[k] - 1));
            cells[c[1] * side[0] + c[0]].push(i as u32);
        }
        Self {
            origin: lo,
            cell_px,
            side,
            cells,
        }
    }

    /// Indices of the points in the cells that meet the square of half side `r` around `q`.
    fn near(&self, q: [f64; 2], r: f64, out: &mut Vec<u32>) {
        out.clear();
        let range = |k: usize| {
            let a = ((q[k] - r - self.origin[k]) / self.cell_px).floor();
            let b = ((q[k] + r - self.origin[k]) / self.cell_px).floor();
            let max = (self.side[k] - 1) as f64;
            if b < 0.0 || a > max {
                None
            } else {
                Some((a.max(0.0) as usize, b.min(max) as usize))
            }
        };
        let (Some((x0, x1)), Some((y0, y1))) = (range(0), range(1)) else {
            return;
        };
        for cy in y0..=y1 {
            for cx in x0..=x1 {
                out.extend_from_slice(&self.cells[cy * self.side[0] + cx]);
            }
        }
    }
}

/// The samples of a kernel estimator, its sigma and kind, with a cell index for reach queries.
struct KernelSmoother {
    inputs: Vec<[f64; 5]>,
    outputs: Vec<[f64; 2]>,
    scale: InputScale,
    dims: usize,
    sigma_px: f64,
    local_linear: bool,
    index: CellIndex,
    reach_px: f64,
}

impl KernelSmoother {
    fn new(model: &ExactGrnn, sigma_px: f64, local_linear: bool) -> Self {
        let cols = model.columns();
        let n = cols.len();
        let inputs: Vec<[f64; 5]> = (0..n)
            .map(|i| [0, 1, 2, 3, 4].map(|d| cols.inputs[d][i]))
            .collect();
        let outputs = (0..n)
            .map(|i| [cols.outputs[0][i], cols.outputs[1][i]])
            .collect();
        let reach_px = (2.0 * REACH_EXPONENT).sqrt() * sigma_px;
        let index = CellIndex::new(&inputs, reach_px);
        let scale = model.scale();
        Self {
            inputs,
            outputs,
            scale,
            dims: if scale.uses_covariates() { 5 } else { 2 },
            sigma_px,
            local_linear,
            index,
            reach_px,
        }
    }

    fn query(&self, x: f64, y: f64, p: &Covariates) -> [f64; 5] {
        let c = self.scale.scaled_covariates(p);
        [x, y, c[0], c[1], c[2]]
    }

    fn distance2(&self, q: &[f64; 5], i: usize) -> f64 {
        let a = &self.inputs[i];
        (0..self.dims).map(|d| (q[d] - a[d]).powi(2)).sum()
    }

    /// The samples (other than `exclude`) that carry weight at `q`, with their squared
    /// distances, and the smallest of these.
    fn candidates(&self, q: &[f64; 5], exclude: Option<usize>) -> (Vec<(u32, f64)>, f64) {
        let collect = |ids: &mut dyn Iterator<Item = u32>| -> Vec<(u32, f64)> {
            ids.filter(|i| Some(*i as usize) != exclude)
                .map(|i| (i, self.distance2(q, i as usize)))
                .collect()
        };
        let min = |c: &[(u32, f64)]| c.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
        // With covariates, the nearest sample in the full distance may lie outside the
        // position square: every sample is a candidate.
        if self.dims > 2 {
            let all = collect(&mut (0..self.inputs.len() as u32));
            let d = min(&all);
            return (all, d);
        }
        let mut ids = Vec::new();
        self.index.near([q[0], q[1]], self.reach_px, &mut ids);
        let first = collect(&mut ids.iter().copied());
        let d2_min = min(&first);
        if !d2_min.is_finite() {
            let all = collect(&mut (0..self.inputs.len() as u32));
            let d = min(&all);
            return (all, d);
        }
        // Everything within reach of the nearest sample's weight.
        let r = (d2_min + self.reach_px * self.reach_px).sqrt();
        if r > self.reach_px * (1.0 + 1e-12) {
            self.index.near([q[0], q[1]], r, &mut ids);
            let wider = collect(&mut ids.iter().copied());
            return (wider, d2_min);
        }
        (first, d2_min)
    }

    /// Equivalent weights `h_i` of the estimate at `q` (samples other than `exclude`).
    fn equivalent_weights(&self, q: &[f64; 5], exclude: Option<usize>) -> Vec<(u32, f64)> {
        let (cands, d2_min) = self.candidates(q, exclude);
        let inv = 1.0 / (2.0 * self.sigma_px * self.sigma_px);
        let mut w: Vec<(u32, f64)> = cands
            .into_iter()
            .map(|(i, d2)| (i, exp_nonpositive(-(d2 - d2_min) * inv)))
            .filter(|(_, w)| *w > 0.0)
            .collect();
        let total: f64 = w.iter().map(|(_, v)| v).sum();
        if total <= 0.0 {
            return Vec::new();
        }
        if self.local_linear {
            if let Some(h) = self.plane_weights(q, &w) {
                return h;
            }
        }
        for (_, v) in w.iter_mut() {
            *v /= total;
        }
        w
    }

    /// The weighted plane's equivalent weights (as [`LocalLinearGrnn`] solves it, ridge
    /// included); `None` where the plane is not determined (the estimator's GRNN fallback).
    fn plane_weights(&self, q: &[f64; 5], w: &[(u32, f64)]) -> Option<Vec<(u32, f64)>> {
        let s = self.sigma_px;
        let u = |i: u32| {
            let a = &self.inputs[i as usize];
            Vector3::new(1.0, (a[0] - q[0]) / s, (a[1] - q[1]) / s)
        };
        let mut m = Matrix3::<f64>::zeros();
        for &(i, wi) in w {
            let ui = u(i);
            m += wi * ui * ui.transpose();
        }
        crate::estimators::local_linear::add_slope_ridge(&mut m);
        let inverse = m.try_inverse()?;
        let row = inverse.row(0).transpose();
        // The estimator's leverage guard: the plane's weights blended with the GRNN's.
        let t = crate::estimators::local_linear::plane_trust(m[(0, 0)] * inverse[(0, 0)]);
        let total: f64 = w.iter().map(|&(_, wi)| wi).sum();
        let h: Vec<(u32, f64)> = w
            .iter()
            .map(|&(i, wi)| (i, t * wi * row.dot(&u(i)) + (1.0 - t) * wi / total))
            .collect();
        h.iter().all(|(_, v)| v.is_finite()).then_some(h)
    }

    /// Per probe sample: its input and its squared leave-one-out residual per axis divided by
    /// `1 + sum h^2` (a noise-variance estimate).
    fn probes(&self) -> Vec<([f64; 5], [f64; 2])> {
        let n = self.inputs.len();
        let chosen: Vec<usize> = if n <= MAX_RESIDUAL_PROBES {
            (0..n).collect()
        } else {
            let mut rng = SimRng::new(0x5e);
            let mut idx: Vec<usize> = (0..n).collect();
            for k in 0..MAX_RESIDUAL_PROBES {
                let j = k + rng.below((n - k) as u64) as usize;
                idx.swap(k, j);
            }
            idx.truncate(MAX_RESIDUAL_PROBES);
            idx
        };
        parallel_map(&chosen, |&i| {
            let h = self.equivalent_weights(&self.inputs[i], Some(i));
            let mut fit = [0.0; 2];
            let mut h2 = 0.0;
            for &(j, v) in &h {
                fit[0] += v * self.outputs[j as usize][0];
                fit[1] += v * self.outputs[j as usize][1];
                h2 += v * v;
            }
            if h.is_empty() {
                // No other sample: no evidence about the noise here.
                return (self.inputs[i], [0.0; 2]);
            }
            let y = self.outputs[i];
            let r = [y[0] - fit[0], y[1] - fit[1]];
            (
                self.inputs[i],
                [r[0] * r[0] / (1.0 + h2), r[1] * r[1] / (1.0 + h2)],
            )
        })
    }

    /// The local residual variance per axis at each point (px^2).
    fn residual_variance(&self, points: &[(f64, f64)], p: &Covariates) -> Vec<[f64; 2]> {
        let probes = self.probes();
        let inputs: Vec<[f64; 5]> = probes.iter().map(|p| p.0).collect();
        let index = CellIndex::new(&inputs, self.reach_px);
        let inv = 1.0 / (2.0 * self.sigma_px * self.sigma_px);
        parallel_map(points, |&(x, y)| {
            let q = self.query(x, y, p);
            let d2 =
                |i: usize| -> f64 { (0..self.dims).map(|d| (q[d] - inputs[i][d]).powi(2)).sum() };
            let mut ids = Vec::new();
            if self.dims == 2 {
                index.near([x, y], self.reach_px, &mut ids);
            }
            if ids.is_empty() {
                ids = (0..inputs.len() as u32).collect();
            }
            let d_min = ids
                .iter()
                .map(|&i| d2(i as usize))
                .fold(f64::INFINITY, f64::min);
            if self.dims == 2 && d_min > 0.0 {
                index.near([x, y], (d_min + self.reach_px.powi(2)).sqrt(), &mut ids);
            }
            let (mut sum, mut total) = ([0.0; 2], 0.0);
            for &i in &ids {
                let w = exp_nonpositive(-(d2(i as usize) - d_min) * inv);
                let v = probes[i as usize].1;
                sum[0] += w * v[0];
                sum[1] += w * v[1];
                total += w;
            }
            if total > 0.0 {
                [sum[0] / total, sum[1] / total]
            } else {
                [0.0; 2]
            }
        })
    }

    /// `n_eff` and standard errors at each point.
    fn uncertainty(&self, points: &[(f64, f64)], p: &Covariates) -> Vec<Uncertainty> {
        let variance = self.residual_variance(points, p);
        let sums = parallel_map(points, |&(x, y)| {
            let h = self.equivalent_weights(&self.query(x, y, p), None);
            let s1: f64 = h.iter().map(|(_, v)| v).sum();
            let s2: f64 = h.iter().map(|(_, v)| v * v).sum();
            (s1, s2)
        });
        sums.iter()
            .zip(variance)
            .map(|(&(s1, s2), v)| Uncertainty {
                n_eff: if s2 > 0.0 { s1 * s1 / s2 } else { 0.0 },
                se_px: [(v[0] * s2).sqrt(), (v[1] * s2).sqrt()],
            })
            .collect()
    }
}

/// Queries per block of the batched GP variance.
const GP_QUERY_BLOCK: usize = 256;
/// Rows of `L^-1` per block product.
const GP_ROW_BLOCK: usize = 512;

/// The GP's posterior standard error and `n_eff` at each point; `None` unless it was fitted
/// with its variance kept.
fn gp_uncertainty(
    gp: &GaussianProcess,
    scale: InputScale,
    points: &[(f64, f64)],
    p: &Covariates,
) -> Option<Vec<Uncertainty>> {
    let mut variance = vec![[0.0f64; 2]; points.len()];
    let mut noise = [0.0; 2];
    let mut live_axes = [false; 2];
    for axis in 0..2 {
        let h = gp.hyper(axis);
        if h.signal_var_px2 == 0.0 {
            continue; // a constant axis: no variance
        }
        let (inputs, dims, factor) = gp.variance_parts(axis);
        let factor = factor?;
        noise[axis] = h.noise_var_px2;
        live_axes[axis] = true;
        let n = inputs.len() / dims;
        let scale = if dims == 2 {
            InputScale::POSITION_ONLY
        } else {
            scale
        };
        let inv = 1.0 / (2.0 * h.length_px * h.length_px);
        let l_inv = DMatrixView::from_slice(factor, n, n);
        let blocks: Vec<&[(f64, f64)]> = points.chunks(GP_QUERY_BLOCK).collect();
        let parts = parallel_map(&blocks, |block| {
            let c = scale.scaled_covariates(p);
            let r = DMatrix::from_fn(n, block.len(), |j, k| {
                let q = [block[k].0, block[k].1, c[0], c[1], c[2]];
                let a = &inputs[j * dims..(j + 1) * dims];
                let d2: f64 = a.iter().zip(&q).map(|(u, v)| (u - v) * (u - v)).sum();
                (-d2 * inv).exp()
            });
            let mut q = vec![0.0; block.len()];
            // L^-1 is lower triangular: rows i0..i1 need columns 0..i1 only.
            for i0 in (0..n).step_by(GP_ROW_BLOCK) {
                let i1 = (i0 + GP_ROW_BLOCK).min(n);
                let v = l_inv.view((i0, 0), (i1 - i0, i1)) * r.rows(0, i1);
                for (k, slot) in q.iter_mut().enumerate() {
                    *slot += v.column(k).norm_squared();
                }
            }
            // With a trend (gp-trend, universal kriging) its coefficients' uncertainty adds
            // to the variance (R&W eq 2.42).
            q.into_iter()
                .enumerate()
                .map(|(k, q)| {
                    let (x, y) = block[k];
                    let trend = gp.trend_variance_share(axis, x, y, r.column(k).as_slice());
                    trend.map(|t| (h.signal_var_px2 * (1.0 - q + t)).max(0.0))
                })
                .collect::<Option<Vec<f64>>>()
        });
        let parts: Vec<Vec<f64>> = parts.into_iter().collect::<Option<_>>()?;
        for (slot, v) in variance.iter_mut().zip(parts.into_iter().flatten()) {
            slot[axis] = v;
        }
    }
    Some(
        variance
            .iter()
            .map(|v| {
                let counts: Vec<f64> = (0..2)
                    .filter(|&a| live_axes[a])
                    .map(|a| {
                        if v[a] > 0.0 {
                            noise[a] / v[a]
                        } else {
                            gp.len() as f64
                        }
                    })
                    .collect();
                let n_eff = if counts.is_empty() {
                    gp.len() as f64
                } else {
                    (counts.iter().sum::<f64>() / counts.len() as f64).min(gp.len() as f64)
                };
                Uncertainty {
                    n_eff,
                    se_px: [v[0].sqrt(), v[1].sqrt()],
                }
            })
            .collect(),
    )
}

/// `(n_eff, sum h^2)` from `sum w` and `sum w^2` of non-negative weights.
fn kish(s1: f64, s2: f64) -> (f64, f64) {
    if s1 > 0.0 && s2 > 0.0 {
        (s1 * s1 / s2, s2 / (s1 * s1))
    } else {
        (0.0, 0.0)
    }
}

/// Per point, `[sum_k K_k B_k, sum_k K_k^2 B_k, sum_k K_k (Q_k - A_k^2 / B_k) per axis]` over the
/// bounded model's centres at its lattice sigma, exponents shifted by the nearest occupied
/// centre (ratios are unchanged).
fn bounded_sums(
    model: &OnlineGrnn,
    points: &[(f64, f64)],
    p: &Covariates,
    squares: Option<&[[f64; 2]]>,
) -> Vec<[f64; 4]> {
    let config = model.config();
    let acc = model.accumulators();
    let step = model.grid_step_px();
    let half = config.detector.half_extent_px();
    let side = ((2.0 * half / step).round() as usize) + 1;
    let area = side * side;
    let bins = acc.len() / area.max(1);
    let sigma = model.lattice_sigma_px().max(1e-9);
    let inv = 1.0 / (2.0 * sigma * sigma);
    // Squared scaled covariate distance from p to each bin's centre.
    let scales = config.scale.as_array();
    let values = p.as_array();
    let bin_d2: Vec<f64> = (0..bins)
        .map(|bin| {
            let mut stride = bins;
            let mut d2 = 0.0;
            for (k, axis) in config.covariate_axes.iter().enumerate() {
                stride /= axis.nodes.max(1);
                if axis.nodes > 1 {
                    let node = (bin / stride) % axis.nodes;
                    let centre =
                        axis.min + node as f64 * (axis.max - axis.min) / (axis.nodes - 1) as f64;
                    d2 += ((values[k] - centre) * scales[k]).powi(2);
                }
            }
            d2
        })
        .collect();
    let occupied: Vec<usize> = (0..acc.len()).filter(|&k| acc[k][2] > 0.0).collect();
    parallel_map(points, |&(x, y)| {
        let d2 = |k: usize| {
            let cell = k % area;
            let cx = -half + (cell % side) as f64 * step;
            let cy = -half + (cell / side) as f64 * step;
            (x - cx).powi(2) + (y - cy).powi(2) + bin_d2[k / area]
        };
        let d_min = occupied
            .iter()
            .map(|&k| d2(k))
            .fold(f64::INFINITY, f64::min);
        let mut out = [0.0; 4];
        if !d_min.is_finite() {
            return out;
        }
        for &k in &occupied {
            let w = exp_nonpositive(-(d2(k) - d_min) * inv);
            if w == 0.0 {
                continue;
            }
            let b = acc[k][2];
            out[0] += w * b;
            out[1] += w * w * b;
            if let Some(q) = squares {
                out[2] += w * (q[k][0] - acc[k][0] * acc[k][0] / b).max(0.0);
                out[3] += w * (q[k][1] - acc[k][1] * acc[k][1] / b).max(0.0);
            }
        }
        out
    })
}

/// The bounded model's effective sample count at each point, from its accumulators (a lower
/// bound of the samples' Kish count; module doc).
pub fn bounded_n_eff(model: &OnlineGrnn, points: &[(f64, f64)], p: &Covariates) -> Vec<f64> {
    bounded_sums(model, points, p, None)
        .iter()
        .map(|s| kish(s[0], s[1]).0)
        .collect()
}

/// The bounded model's uncertainty at each point from its accumulators alone: `n_eff` always;
/// the standard errors when the per-centre sums of squared outputs `Q_k = sum w e^2` (same
/// indexing as the accumulators) are given, `None` otherwise (a checkpoint without them).
pub fn bounded_uncertainty(
    model: &OnlineGrnn,
    points: &[(f64, f64)],
    p: &Covariates,
    sum_squares: Option<&[[f64; 2]]>,
) -> Vec<(f64, Option<[f64; 2]>)> {
    let squares = sum_squares.filter(|q| q.len() == model.accumulators().len());
    bounded_sums(model, points, p, squares)
        .iter()
        .map(|s| {
            let (n_eff, h2) = kish(s[0], s[1]);
            let se = squares.map(|_| {
                if s[0] > 0.0 {
                    [(s[2] / s[0] * h2).sqrt(), (s[3] / s[0] * h2).sqrt()]
                } else {
                    [0.0; 2]
                }
            });
            (n_eff, se)
        })
        .collect()
}

/// A bounded model's grid with each node's uncertainty from the model alone
/// ([`bounded_uncertainty`] with its per-centre sums of squared outputs `Q`): what `model
/// export-grid` and `calibrate-record` write, and the streaming `calibrate` for its bounded
/// candidate, which hold no samples. `None` when `has_spread` is false (a model migrated from a
/// format-1 checkpoint: its `Q` carry no spread, so there is no standard error to give and the
/// grid goes without the columns, as the format allows).
pub fn attach_bounded(
    grid: &DistortionGrid,
    model: &OnlineGrnn,
    p: &Covariates,
    has_spread: bool,
) -> Option<DistortionGrid> {
    if !has_spread {
        return None;
    }
    let points: Vec<(f64, f64)> = grid.nodes().map(|(x, y, _)| (x, y)).collect();
    let squares: Vec<[f64; 2]> = model.node_stats().iter().map(|n| n.q).collect();
    let per_node = bounded_uncertainty(model, &points, p, Some(&squares))
        .into_iter()
        .map(|(n_eff, se)| se.map(|se_px| Uncertainty { n_eff, se_px }))
        .collect::<Option<Vec<_>>>()?;
    grid.clone().with_uncertainty(per_node)
}

/// The value at the `q` quantile of `values` (0 when empty).
fn quantile(values: &[f64], q: f64) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Draw a bounded model's learned map beside its coverage and uncertainty as one figure,
/// `<stem>.svg` and `<stem>.png` in `dir`: learned x and y, `n_eff` and, when the per-centre sums
/// of squared outputs are given ([`bounded_uncertainty`]), the standard errors; on an 8 px grid
/// edge to edge at covariates `p`. Returns the panel titles.
pub fn draw_bounded_maps(
    dir: &std::path::Path,
    stem: &str,
    model: &OnlineGrnn,
    p: &Covariates,
    sum_squares: Option<&[[f64; 2]]>,
) -> Result<Vec<String>, crate::support::figures::FigureError> {
    use crate::support::figures::{write_panels, Map, Palette};
    let half = model.config().detector.half_extent_px();
    let side = ((2.0 * half / 8.0).ceil() as usize).max(1) + 1;
    let step = 2.0 * half / (side - 1) as f64;
    let points: Vec<(f64, f64)> = (0..side * side)
        .map(|k| {
            (
                -half + (k % side) as f64 * step,
                -half + (k / side) as f64 * step,
            )
        })
        .collect();
    let learned: Vec<[f64; 2]> = points
        .iter()
        .map(|&(x, y)| model.estimate(x, y, p).unwrap_or([0.0; 2]))
        .collect();
    let u = bounded_uncertainty(model, &points, p, sum_squares);
    let limit = learned
        .iter()
        .flat_map(|v| v.iter().map(|c| c.abs()))
        .fold(0.0, f64::max)
        .max(1e-6);
    let map = |title: String, values: Vec<f64>, limit: f64, unit: &str| Map {
        title,
        values,
        side,
        half_extent_px: half,
        limit,
        unit: unit.into(),
    };
    let mut maps = Vec::new();
    for (k, axis) in ["x", "y"].iter().enumerate() {
        let values = learned.iter().map(|v| v[k]).collect();
        let title = format!("Learned {axis} distortion (px)");
        maps.push((map(title, values, limit, "px"), Palette::Diverging));
    }
    let n_eff: Vec<f64> = u.iter().map(|(n, _)| *n).collect();
    let cap = quantile(&n_eff, 0.99).max(1.0);
    let title = format!(
        "Coverage: effective samples n_eff; median {:.1}, min {:.1}",
        quantile(&n_eff, 0.5),
        quantile(&n_eff, 0.0)
    );
    maps.push((map(title, n_eff, cap, ""), Palette::Sequential));
    if u.iter().all(|(_, se)| se.is_some()) {
        for (k, axis) in ["x", "y"].iter().enumerate() {
            let se: Vec<f64> = u.iter().map(|(_, s)| s.map_or(0.0, |s| s[k])).collect();
            let cap = quantile(&se, 0.99).max(1e-6);
            let title = format!(
                "Standard error {axis} (px); median {:.4}, worst {:.4}",
                quantile(&se, 0.5),
                quantile(&se, 1.0)
            );
            maps.push((map(title, se, cap, "px"), Palette::Sequential));
        }
    }
    let panels: Vec<(&Map, Palette)> = maps.iter().map(|(m, p)| (m, *p)).collect();
    write_panels(dir, stem, &panels)?;
    Ok(maps.into_iter().map(|(m, _)| m.title).collect())
}
