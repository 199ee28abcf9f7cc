//! Covariates that enter linearly (beyond the paper; `model.linear_covariates`): the error
//! modelled as `e(x, c) = m(x) + sum_k (c_k - c_ref_k) B_k(x)`, a position map `m` served by
//! the model's estimator plus, per covariate `k` (B-V, CCD or optics temperature), a
//! sensitivity field `B_k(x)` that is affine across the detector:
//! `B_k(x) = t_k + J_k (x - x_0) / h` (`x_0` the detector centre, `h` half its width).
//!
//! Why: eq 22 lets a covariate into the GRNN's kernel distance, which the bounded model
//! realises as coarse covariate bins ([`crate::estimators::grnn::online::CovariateAxis`]). Each bin
//! then estimates the map from its own share of the samples, and a Nadaraya-Watson mean along the
//! covariate is biased wherever the data stop (at the extremes of an orbit's temperature swing,
//! where a sinusoid spends most of its time). The thermal terms of a star tracker (a focal-plane
//! shift, a plate-scale change, a roll) are linear in temperature and affine across the field, so a
//! linear term pools every sample into `3 x 2` numbers per covariate while `m` keeps the full
//! resolution of the lattice.
//!
//! State: beside each node's [`crate::estimators::grnn::online::node_stats::NodeStats`] a
//! [`CovariateMoments`] of the samples that carry covariates (`M0 = sum w`, `S1m = sum w d`, `Em =
//! sum w e`, `C = sum w c`, `CC = sum w c c^T`, `EC = sum w e c^T`, `CD = sum w c d^T`; `w` the
//! splat weight, `d` the offset from the node, as in
//! [`crate::estimators::grnn::online::node_stats::NodeStats`]). A prior sample (or one learned by a
//! checkpoint written before this term existed) has none and counts as taken at `c_ref`: it informs
//! `m` and not the slopes. Moments add exactly, so models merge.
//!
//! Fit (every refresh, [`fit`]): `c_ref` is the mean covariate of the samples with moments;
//! then backfitting of the additive model (Hastie and Tibshirani 1990, ch. 4): `m` is the GRNN
//! of eq 20-21 at the model's sigma on the outputs minus the current linear term (from the
//! node moments, [`detrend`]), and the slopes are the weighted least-squares fit of what `m`
//! leaves, `e - m(q)`, on `(c - c_ref) [1, x, y]`, both taken at each node; four passes. In
//! the rigid-free gauge (paper section 3.2) each slope field's rigid part (its shift and the
//! antisymmetric part of `J_k`, a roll about the centre) is projected out, as the gauge does
//! for the map. The model's estimator then runs on the detrended statistics
//! ([`detrend`]: `E`, `EX` and `Q` of `e - (c - c_ref) B(q)`), and an estimate adds the term.
//! `B` is taken at the node for the samples shared to it: its change across one node (8 px of
//! a field that is affine over the detector) is left out.
//!
//! A query's covariate is clamped into the range the learned samples spanned, so a missing or
//! wild temperature does not extrapolate the line.

use crate::estimators::grnn::online::node_stats::NodeStats;
use nalgebra::{DMatrix, DVector};

/// Backfitting passes per refresh (the coupling between `m` and the slopes is weak when the
/// covariate is not tied to position, and the passes are cheap: one GRNN convolution each).
pub const BACKFIT_PASSES: usize = 4;

/// The covariate moments one node keeps (module docs); covariates not modelled linearly are
/// stored as zero.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CovariateMoments {
    /// `M0 = sum w` over the samples with moments.
    pub m0: f64,
    /// `S1m = sum w d`, `[x, y]`.
    pub s1m: [f64; 2],
    /// `Em = sum w e`, per output axis.
    pub em: [f64; 2],
    /// `C = sum w c`, per covariate `[B-V, CCD, optics]`.
    pub c: [f64; 3],
    /// `CC = sum w c c^T` as `[00, 01, 02, 11, 12, 22]`.
    pub cc: [f64; 6],
    /// `EC[a][k] = sum w e_a c_k`.
    pub ec: [[f64; 3]; 2],
    /// `CD[i][k] = sum w d_i c_k`: offset component `i`, covariate `k`.
    pub cd: [[f64; 3]; 2],
}

/// Index of `(j, k)` in [`CovariateMoments::cc`].
const fn cc_index(j: usize, k: usize) -> usize {
    let (a, b) = if j <= k { (j, k) } else { (k, j) };
    match (a, b) {
        (0, 0) => 0,
        (0, 1) => 1,
        (0, 2) => 2,
        (1, 1) => 3,
        (1, 2) => 4,
        _ => 5,
    }
}

/// Values per node in [`CovariateMoments::to_array`].
pub const MOMENT_VALUES: usize = 26;

impl CovariateMoments {
    /// Add one (piece of a) sample with covariates `c` (inactive ones zero).
    pub fn add(&mut self, w: f64, d: [f64; 2], e: [f64; 2], c: [f64; 3]) {
        self.m0 += w;
        for i in 0..2 {
            self.s1m[i] += w * d[i];
            self.em[i] += w * e[i];
        }
        for j in 0..3 {
            self.c[j] += w * c[j];
            for k in j..3 {
                self.cc[cc_index(j, k)] += w * c[j] * c[k];
            }
            for a in 0..2 {
                self.ec[a][j] += w * e[a] * c[j];
                self.cd[a][j] += w * c[j] * d[a];
            }
        }
    }

    /// Add another node's moments (a merge).
    pub fn absorb(&mut self, o: &CovariateMoments) {
        let (mut a, b) = (self.to_array(), o.to_array());
        for (x, y) in a.iter_mut().zip(b) {
            *x += y;
        }
        *self = Self::from_array(a);
    }

    /// The values in a fixed order (checkpoints): `m0, s1m, em, c, cc, ec[0], ec[1], cd[0],
    /// cd[1]`.
    pub fn to_array(&self) -> [f64; MOMENT_VALUES] {
        let mut v = [0.0; MOMENT_VALUES];
        v[0] = self.m0;
        v[1..3].copy_from_slice(&self.s1m);
        v[3..5].copy_from_slice(&self.em);
        v[5..8].copy_from_slice(&self.c);
        v[8..14].copy_from_slice(&self.cc);
        v[14..17].copy_from_slice(&self.ec[0]);
        v[17..20].copy_from_slice(&self.ec[1]);
        v[20..23].copy_from_slice(&self.cd[0]);
        v[23..26].copy_from_slice(&self.cd[1]);
        v
    }

    /// The inverse of [`Self::to_array`].
    pub fn from_array(v: [f64; MOMENT_VALUES]) -> Self {
        let take3 = |at: usize| [v[at], v[at + 1], v[at + 2]];
        Self {
            m0: v[0],
            s1m: [v[1], v[2]],
            em: [v[3], v[4]],
            c: take3(5),
            cc: [v[8], v[9], v[10], v[11], v[12], v[13]],
            ec: [take3(14), take3(17)],
            cd: [take3(20), take3(23)],
        }
    }

    /// `sum w (c_k - r_k)` over the samples with moments.
    fn centred_c(&self, r: &[f64; 3], k: usize) -> f64 {
        self.c[k] - r[k] * self.m0
    }

    /// `sum w (c_j - r_j)(c_k - r_k)`.
    fn centred_cc(&self, r: &[f64; 3], j: usize, k: usize) -> f64 {
        self.cc[cc_index(j, k)] - r[j] * self.c[k] - r[k] * self.c[j] + r[j] * r[k] * self.m0
    }

    /// `sum w e_a (c_k - r_k)`.
    fn centred_ec(&self, r: &[f64; 3], a: usize, k: usize) -> f64 {
        self.ec[a][k] - r[k] * self.em[a]
    }

    /// `sum w (c_k - r_k) d_i`.
    fn centred_cd(&self, r: &[f64; 3], i: usize, k: usize) -> f64 {
        self.cd[i][k] - r[k] * self.s1m[i]
    }
}

/// The covariate range the learned samples spanned, per covariate `[min, max]` (empty:
/// `min > max`); mergeable by min and max.
pub type CovariateRange = [[f64; 2]; 3];

/// The empty range.
pub const EMPTY_RANGE: CovariateRange = [[f64::INFINITY, f64::NEG_INFINITY]; 3];

/// The fitted linear term (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearTerm {
    /// Which covariates take part `[B-V, CCD, optics]`.
    pub active: [bool; 3],
    /// `c_ref` per covariate.
    pub c_ref: [f64; 3],
    /// The range the query's covariates are clamped into.
    pub range: CovariateRange,
    /// Detector centre and half width (px) of the normalised position `(x - x_0) / h`.
    pub centre_px: f64,
    pub half_px: f64,
    /// `coef[a][k] = [t, Jx, Jy]`: output axis `a`, covariate `k`, px per unit of `c_k`.
    pub coef: [[[f64; 3]; 3]; 2],
}

impl LinearTerm {
    /// The sensitivity `B_k(x)` per output axis at a position (px per unit of covariate `k`).
    pub fn slope_at(&self, x_px: f64, y_px: f64, k: usize) -> [f64; 2] {
        let (u, v) = (
            (x_px - self.centre_px) / self.half_px,
            (y_px - self.centre_px) / self.half_px,
        );
        let f = |c: &[f64; 3]| c[0] + c[1] * u + c[2] * v;
        [f(&self.coef[0][k]), f(&self.coef[1][k])]
    }

    /// The term at a query, `sum_k (c_k - c_ref_k) B_k(x)` with `c_k` clamped into the learned
    /// range (a non-finite covariate counts as `c_ref`).
    pub fn at(&self, x_px: f64, y_px: f64, covariates: [f64; 3]) -> [f64; 2] {
        let mut out = [0.0; 2];
        for k in (0..3).filter(|&k| self.active[k]) {
            let [lo, hi] = self.range[k];
            let c = covariates[k];
            let c = if c.is_finite() && lo <= hi {
                c.clamp(lo, hi)
            } else {
                self.c_ref[k]
            };
            let b = self.slope_at(x_px, y_px, k);
            out[0] += (c - self.c_ref[k]) * b[0];
            out[1] += (c - self.c_ref[k]) * b[1];
        }
        out
    }

    /// One line for the log: per covariate, the sensitivity at the detector centre and its
    /// change to the edge, the reference and the range learned.
    pub fn describe(&self) -> String {
        let names = ["b_v (px/mag)", "ccd_temp (px/C)", "optics_temp (px/C)"];
        let parts: Vec<String> = (0..3)
            .filter(|&k| self.active[k])
            .map(|k| {
                let c = |a: usize| self.coef[a][k];
                format!(
                    "{}: {:+.5}/{:+.5} at the centre, x slope {:+.5}/{:+.5}, y slope {:+.5}/{:+.5} to the edge, about {:.2} (learned {:.2} to {:.2})",
                    names[k],
                    c(0)[0],
                    c(1)[0],
                    c(0)[1],
                    c(1)[1],
                    c(0)[2],
                    c(1)[2],
                    self.c_ref[k],
                    self.range[k][0],
                    self.range[k][1]
                )
            })
            .collect();
        format!("linear covariates: {}", parts.join("; "))
    }

    /// The term at a node for the samples shared to it: per axis `sum_k B_k(q) (c_k - c_ref)`
    /// summed over them is `sum_k B_k(q) Cc_k`.
    fn node_slopes(&self, x_px: f64, y_px: f64) -> [[f64; 3]; 2] {
        let mut b = [[0.0; 3]; 2];
        for k in (0..3).filter(|&k| self.active[k]) {
            let s = self.slope_at(x_px, y_px, k);
            b[0][k] = s[0];
            b[1][k] = s[1];
        }
        b
    }
}

/// The lattice a fit works on: nodes per side, origin and step (px), and the detector's centre
/// and half width (px) that normalise the slope fields' positions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geometry {
    pub side: usize,
    pub origin_px: f64,
    pub step_px: f64,
    pub centre_px: f64,
    pub half_px: f64,
}

impl Geometry {
    fn node(&self, index: usize) -> (f64, f64) {
        let cell = index % (self.side * self.side);
        (
            self.origin_px + (cell % self.side) as f64 * self.step_px,
            self.origin_px + (cell / self.side) as f64 * self.step_px,
        )
    }
}

/// Subtract the term from the node statistics (module docs): per node, with `B = B(q)`,
/// `E_a -= sum_k B_ak Cc_k`, `EX_ai -= sum_k B_ak CDc_ki` and
/// `Q_a = Q_a - 2 sum_k B_ak ECc_ak + sum_jk B_aj B_ak CCc_jk` (kept at least `E_a^2 / S0`, the
/// least a sum of squares can be, against rounding).
pub fn detrend(
    stats: &mut [NodeStats],
    moments: &[CovariateMoments],
    term: &LinearTerm,
    geometry: Geometry,
) {
    let r = &term.c_ref;
    for (index, (s, m)) in stats.iter_mut().zip(moments).enumerate() {
        if m.m0 == 0.0 {
            continue;
        }
        let (x, y) = geometry.node(index);
        for (a, b) in term.node_slopes(x, y).iter().enumerate() {
            let mut shift = 0.0;
            let mut q = s.q[a];
            for k in (0..3).filter(|&k| term.active[k]) {
                shift += b[k] * m.centred_c(r, k);
                s.ex[a][0] -= b[k] * m.centred_cd(r, 0, k);
                s.ex[a][1] -= b[k] * m.centred_cd(r, 1, k);
                q -= 2.0 * b[k] * m.centred_ec(r, a, k);
                for j in (0..3).filter(|&j| term.active[j]) {
                    q += b[j] * b[k] * m.centred_cc(r, j, k);
                }
            }
            s.e[a] -= shift;
            let floor = if s.s0 > 0.0 {
                s.e[a] * s.e[a] / s.s0
            } else {
                0.0
            };
            s.q[a] = q.max(floor);
        }
    }
}

/// The reference covariates (the mean over the samples with moments) and whether there are
/// any.
fn reference(moments: &[CovariateMoments], active: [bool; 3]) -> Option<[f64; 3]> {
    let m0: f64 = moments.iter().map(|m| m.m0).sum();
    if m0 <= 0.0 {
        return None;
    }
    let mut r = [0.0; 3];
    for k in (0..3).filter(|&k| active[k]) {
        r[k] = moments.iter().map(|m| m.c[k]).sum::<f64>() / m0;
    }
    Some(r)
}

/// The weighted least-squares slopes of what the position map leaves: `pilot[n]` is the map
/// at node `n` (`None` where it has no data in reach). Unknowns per axis: `[t, Jx, Jy]` per
/// active covariate. `None` when the covariates did not vary (a singular system).
fn solve_slopes(
    moments: &[CovariateMoments],
    pilot: &[Option<[f64; 2]>],
    term: &LinearTerm,
    geometry: Geometry,
) -> Option<[[[f64; 3]; 3]; 2]> {
    let ks: Vec<usize> = (0..3).filter(|&k| term.active[k]).collect();
    let dim = 3 * ks.len();
    let mut g = DMatrix::<f64>::zeros(dim, dim);
    let mut rhs = [DVector::<f64>::zeros(dim), DVector::<f64>::zeros(dim)];
    let r = &term.c_ref;
    for (index, (m, p)) in moments.iter().zip(pilot).enumerate() {
        let Some(p) = p else { continue };
        if m.m0 == 0.0 {
            continue;
        }
        let (x, y) = geometry.node(index);
        let phi = [
            1.0,
            (x - term.centre_px) / term.half_px,
            (y - term.centre_px) / term.half_px,
        ];
        for (bj, &j) in ks.iter().enumerate() {
            for (bk, &k) in ks.iter().enumerate() {
                let cc = m.centred_cc(r, j, k);
                for u in 0..3 {
                    for v in 0..3 {
                        g[(3 * bj + u, 3 * bk + v)] += phi[u] * phi[v] * cc;
                    }
                }
            }
            for a in 0..2 {
                let left = m.centred_ec(r, a, j) - p[a] * m.centred_c(r, j);
                for u in 0..3 {
                    rhs[a][3 * bj + u] += phi[u] * left;
                }
            }
        }
    }
    let trace = g.trace();
    if !(trace.is_finite() && trace > 0.0) {
        return None;
    }
    // A ridge of 1e-9 of the mean diagonal: a covariate that never varied gives a zero slope,
    // not a failed solve.
    let ridge = 1e-9 * trace / dim as f64;
    for i in 0..dim {
        g[(i, i)] += ridge;
    }
    let chol = g.cholesky()?;
    let mut coef = [[[0.0; 3]; 3]; 2];
    for a in 0..2 {
        let theta = chol.solve(&rhs[a]);
        for (bk, &k) in ks.iter().enumerate() {
            for u in 0..3 {
                coef[a][k][u] = theta[3 * bk + u];
            }
        }
    }
    coef.iter()
        .flatten()
        .flatten()
        .all(|c| c.is_finite())
        .then_some(coef)
}

/// Fit the term (module docs). `pilot_map` gives the position map's value at every node from
/// detrended statistics (the GRNN of eq 20-21 at the model's sigma); `rigid_free` projects the
/// slope fields' rigid part out. `None` without samples that carry moments.
pub fn fit(
    stats: &[NodeStats],
    moments: &[CovariateMoments],
    active: [bool; 3],
    range: CovariateRange,
    geometry: Geometry,
    rigid_free: bool,
    pilot_map: impl Fn(&[NodeStats]) -> Vec<Option<[f64; 2]>>,
) -> Option<LinearTerm> {
    let c_ref = reference(moments, active)?;
    let mut term = LinearTerm {
        active,
        c_ref,
        range,
        centre_px: geometry.centre_px,
        half_px: geometry.half_px.max(1.0),
        coef: [[[0.0; 3]; 3]; 2],
    };
    let mut detrended = stats.to_vec();
    for _ in 0..BACKFIT_PASSES {
        detrended.copy_from_slice(stats);
        detrend(&mut detrended, moments, &term, geometry);
        let pilot = pilot_map(&detrended);
        term.coef = solve_slopes(moments, &pilot, &term, geometry)?;
    }
    if rigid_free {
        for k in 0..3 {
            term.coef[0][k][0] = 0.0;
            term.coef[1][k][0] = 0.0;
            // The roll w moves (x, y) by (-w y, w x): antisymmetric in J.
            let roll = (term.coef[1][k][1] - term.coef[0][k][2]) / 2.0;
            term.coef[1][k][1] -= roll;
            term.coef[0][k][2] += roll;
        }
    }
    Some(term)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::grnn::gauge::Gauge;
    use crate::estimators::grnn::online::{OnlineGrnn, OnlineGrnnConfig};
    use crate::estimators::interface::ErrorEstimator;
    use crate::estimators::interface::Sample;
    use crate::measurement::covariates::Covariates;
    use crate::measurement::detector::Detector;
    use crate::support::rng::SimRng;

    /// The truth's slope fields `[t, Jx, Jy]` per axis (px per deg C), in the normalised
    /// position `x / 256` of the default 512 px detector.
    const TRUE_COEF: [[f64; 3]; 2] = [[0.02, 0.01, -0.004], [-0.015, 0.006, 0.008]];
    const TRUE_REF_C: f64 = -5.0;

    fn truth(x: f64, y: f64, c: f64) -> [f64; 2] {
        let (u, v) = (x / 256.0, y / 256.0);
        let b = |k: &[f64; 3]| k[0] + k[1] * u + k[2] * v;
        [
            0.05 * (x / 150.0).sin() + (c - TRUE_REF_C) * b(&TRUE_COEF[0]),
            0.04 * (y / 170.0).cos() + (c - TRUE_REF_C) * b(&TRUE_COEF[1]),
        ]
    }

    /// Samples uniform over the detector with a CCD temperature uniform in -9..-1 C, drawn
    /// independently of position, and `noise_px` of Gaussian noise per axis.
    fn samples(n: usize, seed: u64, noise_px: f64) -> Vec<Sample> {
        let mut rng = SimRng::new(seed);
        (0..n)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-255.0, 255.0), rng.uniform_in(-255.0, 255.0));
                let c = rng.uniform_in(-9.0, -1.0);
                let t = truth(x, y, c);
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates {
                        ccd_temp_c: c,
                        ..Covariates::default()
                    },
                    error_px: [
                        t[0] + noise_px * rng.normal(),
                        t[1] + noise_px * rng.normal(),
                    ],
                }
            })
            .collect()
    }

    fn model(data: &[Sample], gauge: Gauge) -> OnlineGrnn {
        let mut config = OnlineGrnnConfig::new(Detector::default());
        config.linear_covariates = [false, true, false];
        let mut m = OnlineGrnn::new(config, 16.0).unwrap();
        m.set_gauge(gauge);
        for s in data {
            m.learn(s);
        }
        m.refresh();
        m
    }

    #[test]
    fn the_fit_recovers_affine_slope_fields_and_the_estimate_follows_the_temperature() {
        let data = samples(40_000, 7, 0.0);
        let m = model(&data, Gauge::Free);
        let term = m.linear_term().expect("a fitted term");
        // The reference is the samples' mean temperature; the slopes do not depend on it.
        let mean_c = data.iter().map(|s| s.covariates.ccd_temp_c).sum::<f64>() / 4e4;
        assert!((term.c_ref[1] - mean_c).abs() < 1e-9);
        for (a, want_axis) in TRUE_COEF.iter().enumerate() {
            for (u, want) in want_axis.iter().enumerate() {
                let got = term.coef[a][1][u];
                // Measured: within 7e-6 of the truth.
                assert!(
                    (got - want).abs() < 3e-5,
                    "axis {a} coefficient {u}: {got} vs {want}"
                );
            }
        }
        // Against the truth at random queries: the thermal part alone is up to 0.1 px.
        let mut rng = SimRng::new(99);
        let mut sq = 0.0;
        for _ in 0..2_000 {
            let (x, y) = (rng.uniform_in(-240.0, 240.0), rng.uniform_in(-240.0, 240.0));
            let c = rng.uniform_in(-9.0, -1.0);
            let p = Covariates {
                ccd_temp_c: c,
                ..Covariates::default()
            };
            let e = m.estimate(x, y, &p).unwrap();
            let t = truth(x, y, c);
            sq += (e[0] - t[0]).powi(2) + (e[1] - t[1]).powi(2);
        }
        let rms = (sq / 2_000.0).sqrt();
        // Measured 0.00034 px (the GRNN's bias on the position map).
        assert!(rms < 0.001, "RMS {rms} px against the truth");
        // A temperature outside what was learned is clamped, not extrapolated.
        let hot = Covariates {
            ccd_temp_c: 40.0,
            ..Covariates::default()
        };
        let edge = Covariates {
            ccd_temp_c: term.range[1][1],
            ..Covariates::default()
        };
        assert_eq!(m.estimate(10.0, 20.0, &hot), m.estimate(10.0, 20.0, &edge));
    }

    #[test]
    fn the_rigid_free_gauge_takes_the_shift_and_roll_out_of_the_slopes() {
        let data = samples(40_000, 8, 0.0);
        let term = *model(&data, Gauge::RigidFree).linear_term().unwrap();
        assert_eq!(term.coef[0][1][0], 0.0);
        assert_eq!(term.coef[1][1][0], 0.0);
        // The symmetric part of J stays: (Jxy + Jyx) / 2 = (-0.004 + 0.006) / 2 on both.
        let sym = (TRUE_COEF[0][2] + TRUE_COEF[1][1]) / 2.0;
        assert!((term.coef[0][1][2] - sym).abs() < 2e-4, "{:?}", term.coef);
        assert!((term.coef[1][1][1] - sym).abs() < 2e-4, "{:?}", term.coef);
        assert!((term.coef[0][1][1] - TRUE_COEF[0][1]).abs() < 2e-4);
        assert!((term.coef[1][1][2] - TRUE_COEF[1][2]).abs() < 2e-4);
    }

    #[test]
    fn merged_models_fit_the_term_of_all_their_samples() {
        let data = samples(6_000, 9, 0.02);
        let all = model(&data, Gauge::Free);
        let mut first = model(&data[..2_500], Gauge::Free);
        first.merge(&model(&data[2_500..], Gauge::Free)).unwrap();
        let (a, b) = (all.linear_term().unwrap(), first.linear_term().unwrap());
        assert_eq!(a.range, b.range);
        for (x, y) in a
            .coef
            .iter()
            .flatten()
            .flatten()
            .zip(b.coef.iter().flatten().flatten())
        {
            assert!((x - y).abs() <= 1e-12 * (1.0 + x.abs()), "{x} vs {y}");
        }
    }

    #[test]
    fn priors_inform_the_map_and_not_the_slopes() {
        let data = samples(20_000, 10, 0.0);
        let mut m = model(&data, Gauge::Free);
        let before = *m.linear_term().unwrap();
        // A heavy prior sample at an unrelated temperature (a ground map has none).
        let prior = Sample {
            covariates: Covariates {
                ccd_temp_c: 30.0,
                ..Covariates::default()
            },
            ..data[0]
        };
        m.learn_prior(&prior, 50.0);
        m.refresh();
        let after = m.linear_term().unwrap();
        assert_eq!(before.c_ref, after.c_ref);
        assert_eq!(before.range, after.range);
        for a in 0..2 {
            for u in 0..3 {
                let (b, c) = (before.coef[a][1][u], after.coef[a][1][u]);
                assert!((b - c).abs() < 5e-5, "{b} vs {c}");
            }
        }
    }

    #[test]
    fn centred_moments_equal_brute_force_sums() {
        let mut m = CovariateMoments::default();
        let samples = [
            (0.5, [1.0, -2.0], [0.1, 0.2], [0.3, -5.0, 2.0]),
            (0.25, [-3.0, 0.5], [-0.4, 0.05], [0.7, -1.0, 1.0]),
            (1.0, [2.0, 2.0], [0.0, -0.3], [0.1, -9.0, 4.0]),
        ];
        for (w, d, e, c) in samples {
            m.add(w, d, e, c);
        }
        let r = [0.2, -4.0, 1.5];
        for j in 0..3 {
            let brute_c: f64 = samples.iter().map(|(w, _, _, c)| w * (c[j] - r[j])).sum();
            assert!((m.centred_c(&r, j) - brute_c).abs() < 1e-12);
            for k in 0..3 {
                let brute: f64 = samples
                    .iter()
                    .map(|(w, _, _, c)| w * (c[j] - r[j]) * (c[k] - r[k]))
                    .sum();
                assert!((m.centred_cc(&r, j, k) - brute).abs() < 1e-12);
            }
            for a in 0..2 {
                let brute: f64 = samples
                    .iter()
                    .map(|(w, _, e, c)| w * e[a] * (c[j] - r[j]))
                    .sum();
                assert!((m.centred_ec(&r, a, j) - brute).abs() < 1e-12);
                let brute: f64 = samples
                    .iter()
                    .map(|(w, d, _, c)| w * d[a] * (c[j] - r[j]))
                    .sum();
                assert!((m.centred_cd(&r, a, j) - brute).abs() < 1e-12);
            }
        }
        assert_eq!(CovariateMoments::from_array(m.to_array()), m);
    }
}
