//! The bounded online GRNN for the live daemon: Specht's clustered form (Specht 1991, section
//! on clustering) with the cluster centres on a fixed grid, serving either the GRNN of eq 20-21
//! or its local-linear extension from the same per-centre statistics.
//!
//! Each centre `c` keeps, over the samples assigned to it (weight `w`, offset `d = x - c`,
//! output `e`), the statistics of [`NodeStats`]: `S0 = sum w`, `S1 = sum w d`,
//! `S2 = sum w d d^T`, `E = sum w e`, `EX = sum w e d^T` and `Q = sum w e^2`. `E` and `S0` are
//! the classic accumulators `A` and `B`, and the GRNN estimate is `sum_c E_c K(X - c) /
//! sum_c S0_c K(X - c)` with the Gaussian kernel of eq 21. Centres lie on a regular grid over
//! the focal plane (and, when enabled, on coarse nodes along each covariate). A sample is shared
//! between its neighbouring centres with linear (bilinear) weights, which keeps the binning
//! error second order in the grid step instead of first.
//!
//! Local-linear (beyond the paper; [`crate::estimators::local_linear`] is the exact version): at a
//! node `q` fit `e ~ a + b . (x - q)` by least squares with the weights `K(c - q) w` of eq 21 (the
//! kernel taken at each sample's centre, as the clustered GRNN does). The normal equations need `M
//! = sum K w [1, v, v v^T]` and `R = sum K w e [1, v]` with `v = x - q = u + d`, `u = c - q`.
//! Expanding, e.g. `sum K w v_x v_y = sum_c K(u) (S0 u_x u_y + S1_x u_y + S1_y u_x + S2_xy)`, every
//! entry is a sum over centres of a statistic times `u^k K(u)` (k <= 2), and since the Gaussian
//! factorises, `u_x^i u_y^j K(u) = (u_x^i k(u_x)) (u_y^j k(u_y))`: each entry is a separable
//! convolution of the lattice of statistics (`LL_TERMS` in the source lists all 25 terms). At
//! refresh the 3x3 system is solved at every node (`plane_fit`); an estimate between nodes
//! evaluates the four surrounding nodes' planes at the query and blends them with the bilinear
//! weights times each node's kernel mass, so at a node it is that node's fit exactly.
//!
//! Costs do not grow with the number of samples learned:
//! - learning is O(1): 4 statistics updates (times 2 per enabled covariate axis);
//! - [`OnlineGrnn::refresh`] convolves the statistics with the kernel shapes separably into
//!   lattices of kernel sums at the grid nodes (cost grid^2 x kernel width per channel: 6
//!   channels for the GRNN and the uncertainty, 18 more while the local-linear fit is served);
//! - a GRNN estimate interpolates its lattice bilinearly (bilinear weights are non-negative, so
//!   the estimate stays a convex combination of the learned outputs, as eq 20-21 is); a
//!   local-linear estimate blends four node planes.
//!
//! The lattice GP ([`LiveEstimator::LatticeGp`], beyond the paper): the Gaussian-process
//! posterior mean at every node from the same statistics (count `S0`, sum `E`, squares `Q`),
//! solved by conjugate gradients on the Kronecker-structured kernel
//! ([`crate::estimators::lattice_gp`]; the live solve in [`refresh`]); an estimate interpolates the
//! node means bilinearly.
//!
//! Covariates listed in `OnlineGrnnConfig::linear_covariates` enter instead as a term linear in
//! the covariate with a sensitivity affine across the detector ([`linear_covariates`]): the
//! refresh fits it from per-node covariate moments, the estimators above serve the map of the
//! outputs with it taken out, and an estimate adds it back.
//!
//! A refresh can run off the caller's thread: [`OnlineGrnn::refresh_job`] snapshots what it
//! reads, [`refresh::RefreshJob::run`] builds the lattices, [`OnlineGrnn::install`] puts them in
//! place.
//!
//! [`OnlineGrnn::uncertainty`] gives the effective sample count and a standard error at any
//! point, and [`OnlineGrnn::set_shrink_n_eff`] shrinks the correction where the
//! first is small.
//!
//! The estimate reflects the samples learned up to the last refresh; the daemon refreshes on a
//! schedule (every so many samples), and [`OnlineGrnn::pending_samples`] says how stale it is.
//! Two models with the same layout merge by adding statistics: the result equals one model
//! that learned both sample sets.

use crate::estimators::grnn::fastexp::exp_nonpositive;
use crate::estimators::grnn::gauge::{Gauge, RigidFit, RigidMotion};
use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::InputScale;
use crate::estimators::interface::Sample;
use crate::estimators::lattice_gp::LatticeGpHyper;
use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::measurement::distortion::Uncertainty;
use thiserror::Error;

pub mod linear_covariates;
pub mod node_stats;
pub mod refresh;
pub mod refresh_status;
use linear_covariates::{CovariateMoments, CovariateRange, LinearTerm, EMPTY_RANGE};
use node_stats::NodeStats;
use refresh_status::{RefreshCounters, RefreshLimit};

/// The default fixed shrinkage scale in effective samples (`model.shrink_n_eff`; see
/// [`OnlineGrnn::set_shrink_n_eff`]): off. Once the local-linear plane is guarded where the
/// data do not span it ([`crate::estimators::local_linear`]), a fixed scale toward zero cost 6-62%
/// on three of four nearly-empty-corner runs of `tests/shrink.rs` (0.93x on the fourth). The
/// daemon's default with a prior map is the empirical-Bayes scale of
/// [`OnlineGrnn::set_shrink_auto`].
pub const DEFAULT_SHRINK_N_EFF: f64 = 0.0;

/// Nodes holding at least this many samples (weight) estimate the noise and the signal of the
/// empirical-Bayes shrinkage ([`OnlineGrnn::set_shrink_auto`]).
const SHRINK_DENSE_NODE: f64 = 4.0;
/// Lattice nodes whose GRNN estimate rests on at least this many effective samples estimate the
/// learned map's scatter about the shrinkage target ([`OnlineGrnn::set_shrink_auto`]).
const SHRINK_DENSE_N_EFF: f64 = 20.0;
/// Largest `n0` the empirical-Bayes shrinkage uses (where the learned map is indistinguishable
/// from its target).
const SHRINK_MAX_N0: f64 = 1000.0;

/// Kernel tails below `exp(-45)` (3e-20) of the peak are left out of the lattice sums.
const KERNEL_CUTOFF_EXPONENT: f64 = 45.0;
/// Denominators below this are treated as "no data within reach" and answered exactly.
const TINY_DENOMINATOR: f64 = 1e-250;

/// Nodes along one covariate (degrees C or magnitudes). One node switches the covariate off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CovariateAxis {
    pub min: f64,
    pub max: f64,
    pub nodes: usize,
}

impl CovariateAxis {
    /// A single node: the covariate does not take part.
    pub const OFF: Self = Self {
        min: 0.0,
        max: 0.0,
        nodes: 1,
    };

    fn step(&self) -> f64 {
        if self.nodes > 1 {
            (self.max - self.min) / (self.nodes - 1) as f64
        } else {
            0.0
        }
    }

    /// Node index and linear weight of the upper node for a value (clamped into the range).
    fn locate(&self, value: f64) -> (usize, f64) {
        if self.nodes <= 1 {
            return (0, 0.0);
        }
        let g = ((value - self.min) / self.step()).clamp(0.0, (self.nodes - 1) as f64);
        let lower = (g.floor() as usize).min(self.nodes - 2);
        (lower, g - lower as f64)
    }
}

/// Layout of a bounded model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OnlineGrnnConfig {
    /// The detector the grid covers edge to edge.
    pub detector: Detector,
    /// Largest spacing of the centre grid (px); the actual step divides the detector evenly.
    pub max_grid_step_px: f64,
    /// Covariate scales (px per unit), eq 16.
    pub scale: InputScale,
    /// Covariate nodes `[B-V, CCD temperature, optics temperature]`.
    pub covariate_axes: [CovariateAxis; 3],
    /// Covariates that enter as a term linear in the covariate instead
    /// ([`linear_covariates`]; `model.linear_covariates`), same order.
    pub linear_covariates: [bool; 3],
}

impl OnlineGrnnConfig {
    /// The default layout: an 8 px grid over the detector, covariates off.
    pub fn new(detector: Detector) -> Self {
        Self {
            detector,
            max_grid_step_px: 8.0,
            scale: InputScale::POSITION_ONLY,
            covariate_axes: [CovariateAxis::OFF; 3],
            linear_covariates: [false; 3],
        }
    }

    fn nodes_per_side(&self) -> usize {
        let side = f64::from(self.detector.pixels);
        (side / self.max_grid_step_px).ceil().max(1.0) as usize + 1
    }

    /// Bytes of accumulator and lattice storage this layout needs.
    pub fn memory_bytes(&self) -> usize {
        let g = self.nodes_per_side();
        let bins: usize = self.covariate_axes.iter().map(|a| a.nodes.max(1)).product();
        // Node statistics plus the three lattices (kernel sums, moment sums, local-linear sums),
        // and the linear covariates' moments when there are any.
        let linear = if self.linear_covariates.contains(&true) {
            std::mem::size_of::<CovariateMoments>()
        } else {
            0
        };
        bins * g * g * (BYTES_PER_NODE + linear)
    }

    /// Check the layout, naming the first setting that is wrong.
    pub fn validate(&self) -> Result<(), OnlineConfigError> {
        if !(self.max_grid_step_px >= 0.5
            && self.max_grid_step_px <= f64::from(self.detector.pixels))
        {
            return Err(OnlineConfigError::GridStep(self.max_grid_step_px));
        }
        if !self.scale.is_valid() {
            return Err(OnlineConfigError::Scale);
        }
        for (axis, name) in self
            .covariate_axes
            .iter()
            .zip(["b_v", "ccd_temp", "optics_temp"])
        {
            if axis.nodes == 0
                || axis.nodes > 64
                || (axis.nodes > 1
                    && axis.max.partial_cmp(&axis.min) != Some(std::cmp::Ordering::Greater))
            {
                return Err(OnlineConfigError::Axis(name));
            }
        }
        for ((axis, linear), name) in self.covariate_axes.iter().zip(self.linear_covariates).zip([
            "b_v",
            "ccd_temp",
            "optics_temp",
        ]) {
            if linear && axis.nodes > 1 {
                return Err(OnlineConfigError::LinearAndBinned(name));
            }
        }
        let bytes = self.memory_bytes();
        if bytes > MAX_MODEL_BYTES {
            return Err(OnlineConfigError::TooLarge(bytes));
        }
        Ok(())
    }
}

/// Storage per centre: its [`NodeStats`] and the three lattices built from them at refresh.
const BYTES_PER_NODE: usize = std::mem::size_of::<NodeStats>()
    + std::mem::size_of::<[f64; 3]>()
    + std::mem::size_of::<[f64; 6]>()
    + std::mem::size_of::<[f64; 7]>();

/// Largest model the daemon agrees to build (512 MiB).
pub const MAX_MODEL_BYTES: usize = 512 << 20;

/// A model layout that cannot be built.
#[derive(Debug, Error, PartialEq)]
pub enum OnlineConfigError {
    #[error("grid step {0} px is out of range (0.5 px up to the detector size)")]
    GridStep(f64),
    #[error("covariate scales must be finite and non-negative")]
    Scale,
    #[error("covariate axis {0}: nodes must be 1..=64 and, with 2 or more, max > min")]
    Axis(&'static str),
    #[error("covariate {0} is both linear and binned on an axis: choose one")]
    LinearAndBinned(&'static str),
    #[error("the model would need {0} bytes, more than the 512 MiB limit: use fewer covariate nodes or a coarser grid")]
    TooLarge(usize),
    #[error("models with different layouts cannot be merged")]
    LayoutMismatch,
}

/// What happened to a sample offered to [`OnlineGrnn::learn`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LearnOutcome {
    Learned,
    /// Learning is frozen; the sample was counted and dropped.
    Frozen,
    /// A non-finite field; the sample was counted and dropped.
    Rejected,
}

/// Which estimate the bounded model serves from its lattices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LiveEstimator {
    /// The clustered GRNN, eq 20-21 (a locally constant fit).
    Grnn,
    /// The local-linear fit with the same kernel weights ([`crate::estimators::local_linear`]).
    LocalLinear,
    /// The Gaussian-process posterior mean on the model's own lattice
    /// ([`crate::estimators::lattice_gp`]), interpolated bilinearly.
    LatticeGp,
}

impl LiveEstimator {
    /// The name used in configuration, logs and metrics.
    pub fn name(self) -> &'static str {
        match self {
            Self::Grnn => "grnn",
            Self::LocalLinear => "local-linear",
            Self::LatticeGp => "lattice-gp",
        }
    }

    /// The estimator of a name, if it is one.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "grnn" => Some(Self::Grnn),
            "local-linear" => Some(Self::LocalLinear),
            "lattice-gp" => Some(Self::LatticeGp),
            _ => None,
        }
    }

    /// The checkpoint section `ESEL` ([`crate::estimators::checkpoint`]): the name in UTF-8.
    pub fn to_bytes(self) -> Vec<u8> {
        self.name().as_bytes().to_vec()
    }

    /// The inverse of [`Self::to_bytes`]; `None` for anything else.
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        std::str::from_utf8(bytes).ok().and_then(Self::parse)
    }
}

/// How the daemon chooses the live estimator (`model.estimator`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimatorMode {
    /// Ranked by leave-one-out error on the reservoir, with hysteresis.
    Auto,
    /// Always this one.
    Fixed(LiveEstimator),
}

/// The default evidence `model.estimator = auto` needs to switch: a candidate's paired gain in
/// cross-validated squared error over the current estimator of at least 3 standard errors
/// (`crate::daemon::ranking`). A null difference passes it once in about 700 rankings, and
/// leaving again needs as much evidence the other way, so a tie does not alternate; on the pty
/// runs the lattice GP's gain over the GRNN is 3-5 standard errors on the 4 000-sample
/// reservoir.
pub const DEFAULT_ESTIMATOR_SWITCH_Z: f64 = 3.0;

/// The default extra margin of `model.estimator = auto`: none. A fractional margin on the
/// scores cannot tell a real gain from noise (on the pty runs the lattice GP's 40% lower error
/// against the truth is 0.3-0.45% of score, inside the 1% this was); the paired `z` rule does.
pub const DEFAULT_ESTIMATOR_MARGIN: f64 = 0.0;

/// The bounded online GRNN.
#[derive(Debug, Clone)]
pub struct OnlineGrnn {
    config: OnlineGrnnConfig,
    side: usize,
    origin_px: f64,
    step_px: f64,
    bins: usize,
    /// Per centre: index `bin * side^2 + iy * side + ix`.
    stats: Vec<NodeStats>,
    samples_learned: u64,
    samples_frozen_out: u64,
    samples_rejected: u64,
    frozen: bool,
    sigma_px: f64,
    /// GRNN kernel sums `[N1, N2, D]` at the nodes for `lattice_sigma_px` (gauge applied), same
    /// indexing as `stats`.
    lattice: Vec<[f64; 3]>,
    /// Raw kernel sums `[D, N1, N2, Q1, Q2, D2]` (no gauge): `D2` is the sum with the squared
    /// kernel, for the effective sample count ([`OnlineGrnn::uncertainty`]).
    moments: Vec<[f64; 6]>,
    /// The local-linear plane at every node, weighted by its kernel mass:
    /// `[M00, M00 a1, M00 b1x, M00 b1y, M00 a2, M00 b2x, M00 b2y]` ([`plane_fit`]), built only
    /// while that estimator is served.
    plane: Vec<[f64; 7]>,
    lattice_sigma_px: f64,
    learned_at_refresh: u64,
    /// Whether the lattice was built from any data (learned samples or a prior).
    lattice_has_data: bool,
    /// Which rigid component the estimate keeps (section 3.2; [`crate::estimators::grnn::gauge`]).
    gauge: Gauge,
    /// Per covariate bin, the rigid motion the last refresh removed (zero when free).
    gauge_removed: Vec<RigidMotion>,
    /// The estimator the next refresh builds, and the one the current lattices serve.
    estimator: LiveEstimator,
    lattice_estimator: LiveEstimator,
    /// Shrinkage scale in effective samples (0 = off): see [`OnlineGrnn::set_shrink_n_eff`].
    shrink_n_eff: f64,
    /// What the estimate is shrunk toward: the prior map sampled at the lattice nodes (`[dx, dy]`
    /// per node of one covariate bin, indexed `iy * side + ix`), empty for zero
    /// ([`OnlineGrnn::set_shrink_target`]).
    shrink_target: Vec<[f64; 2]>,
    /// Whether the GRNN (a weighted mean) is shrunk too ([`OnlineGrnn::set_shrink_grnn`]).
    shrink_grnn: bool,
    /// Whether the empirical-Bayes shrinkage of [`OnlineGrnn::set_shrink_auto`] is on, and the
    /// scale `n0 = s^2 / tau^2` the last refresh estimated for it (0 before one).
    shrink_auto: bool,
    shrink_auto_n0: f64,
    /// Hyperparameters handed to the lattice GP ([`OnlineGrnn::set_gp_hyper`]); `None`: the
    /// model fits its own.
    gp_hyper: Option<LatticeGpHyper>,
    /// The lattice GP's posterior mean per node (gauge applied) while it serves, else empty.
    gp_mean: Vec<[f64; 2]>,
    /// Per covariate bin, the last GP solution's representer weights (the warm start).
    gp_weights: Vec<Vec<[f64; 2]>>,
    /// The model's own GP hyperparameter fit and the samples learned when it was made.
    gp_fitted: Option<(LatticeGpHyper, u64)>,
    /// Set by [`OnlineGrnn::request_refresh`], cleared by an installed refresh.
    refresh_requested: bool,
    refresh_counters: RefreshCounters,
    /// What bounds each refresh, on the loop or in a job ([`OnlineGrnn::set_refresh_limit`]).
    refresh_limit: RefreshLimit,
    /// Per centre, the moments of the linear covariate term ([`linear_covariates`]); empty
    /// when no covariate is linear.
    linear_moments: Vec<CovariateMoments>,
    /// The range the learned samples' linear covariates spanned.
    linear_range: CovariateRange,
    /// The linear term the last refresh fitted (added to every estimate).
    linear_term: Option<LinearTerm>,
    /// Samples learned when the term was last logged (it is logged as they double).
    linear_logged_at: u64,
}

/// Kernel shapes along one axis, as functions of the signed offset `u = node - query` (px).
const K_PLAIN: usize = 0;
const K_FIRST: usize = 1;
const K_SECOND: usize = 2;
const K_SQUARED: usize = 3;

/// Kernel taps of the four shapes for offsets `-width..=width` lattice steps.
struct Taps {
    width: usize,
    values: [Vec<f64>; 4],
}

impl Taps {
    fn new(sigma: f64, step: f64, width: usize) -> Self {
        let shape = |kind: usize| -> Vec<f64> {
            (0..=2 * width)
                .map(|i| {
                    let u = (i as f64 - width as f64) * step;
                    let k = exp_nonpositive(-u * u / (2.0 * sigma * sigma));
                    match kind {
                        K_PLAIN => k,
                        K_FIRST => u * k,
                        K_SECOND => u * u * k,
                        _ => k * k,
                    }
                })
                .collect()
        };
        Self {
            width,
            values: [shape(0), shape(1), shape(2), shape(3)],
        }
    }
}

/// The GRNN and uncertainty sums `[D, N1, N2, Q1, Q2, D2]`: channel -> (statistic, x shape),
/// and each output is that channel with the same shape along y.
const MOMENT_CHANNELS: [usize; 6] = [K_PLAIN, K_PLAIN, K_PLAIN, K_PLAIN, K_PLAIN, K_SQUARED];

fn moment_inputs(n: &NodeStats) -> [f64; 6] {
    [n.s0, n.e[0], n.e[1], n.q[0], n.q[1], n.s0]
}

const MOMENT_TERMS: [(usize, usize, usize, f64); 6] = [
    (0, 0, K_PLAIN, 1.0),
    (1, 1, K_PLAIN, 1.0),
    (2, 2, K_PLAIN, 1.0),
    (3, 3, K_PLAIN, 1.0),
    (4, 4, K_PLAIN, 1.0),
    (5, 5, K_SQUARED, 1.0),
];

/// Local-linear sums at a node `q`, with `v = x - q` the full offset of a sample from the node
/// (`v = u + d`: node-to-node offset `u = c - q` plus the offset `d` within its centre) and `K`
/// the kernel at the sample's centre:
/// `[M00, M0x, M0y, Mxx, Mxy, Myy] = sum K w [1, vx, vy, vx^2, vx vy, vy^2]` and, per axis,
/// `[R0, Rx, Ry] = sum K w e [1, vx, vy]` (outputs 6..9 and 9..12). Expanding `v = u + d` turns
/// each into convolutions of the node statistics with `k`, `u k` and `u^2 k` per axis; the x pass
/// makes the 18 channels below and the y pass combines them ([`LL_TERMS`]).
const LL_CHANNELS: [usize; 18] = [
    K_PLAIN, K_FIRST, K_SECOND, // S0
    K_PLAIN, K_FIRST, // S1x
    K_PLAIN, K_FIRST, // S1y
    K_PLAIN, K_PLAIN, K_PLAIN, // S2 xx, xy, yy
    K_PLAIN, K_FIRST, K_PLAIN, K_PLAIN, // E1, E1, EX1x, EX1y
    K_PLAIN, K_FIRST, K_PLAIN, K_PLAIN, // E2, E2, EX2x, EX2y
];

fn ll_inputs(n: &NodeStats) -> [f64; 18] {
    [
        n.s0, n.s0, n.s0, n.s1[0], n.s1[0], n.s1[1], n.s1[1], n.s2[0], n.s2[1], n.s2[2], n.e[0],
        n.e[0], n.ex[0][0], n.ex[0][1], n.e[1], n.e[1], n.ex[1][0], n.ex[1][1],
    ]
}

/// `(output, x channel, y shape, coefficient)`.
const LL_TERMS: [(usize, usize, usize, f64); 25] = [
    (0, 0, K_PLAIN, 1.0), // M00 = S0 k k
    (1, 1, K_PLAIN, 1.0), // M0x = S0 ux + S1x
    (1, 3, K_PLAIN, 1.0),
    (2, 0, K_FIRST, 1.0), // M0y = S0 uy + S1y
    (2, 5, K_PLAIN, 1.0),
    (3, 2, K_PLAIN, 1.0), // Mxx = S0 ux^2 + 2 S1x ux + S2xx
    (3, 4, K_PLAIN, 2.0),
    (3, 7, K_PLAIN, 1.0),
    (4, 1, K_FIRST, 1.0), // Mxy = S0 ux uy + S1x uy + S1y ux + S2xy
    (4, 3, K_FIRST, 1.0),
    (4, 6, K_PLAIN, 1.0),
    (4, 8, K_PLAIN, 1.0),
    (5, 0, K_SECOND, 1.0), // Myy = S0 uy^2 + 2 S1y uy + S2yy
    (5, 5, K_FIRST, 2.0),
    (5, 9, K_PLAIN, 1.0),
    (6, 10, K_PLAIN, 1.0), // R0 = E
    (7, 11, K_PLAIN, 1.0), // Rx = E ux + EXx
    (7, 12, K_PLAIN, 1.0),
    (8, 10, K_FIRST, 1.0), // Ry = E uy + EXy
    (8, 13, K_PLAIN, 1.0),
    (9, 14, K_PLAIN, 1.0), // the same for axis 2
    (10, 15, K_PLAIN, 1.0),
    (10, 16, K_PLAIN, 1.0),
    (11, 14, K_FIRST, 1.0),
    (11, 17, K_PLAIN, 1.0),
];

/// Separable convolution of one covariate bin's node statistics: along x with each channel's
/// shape, then along y, each output a sum of `terms` over the x channels.
fn convolve<const I: usize, const O: usize>(
    stats: &[NodeStats],
    side: usize,
    taps: &Taps,
    inputs: impl Fn(&NodeStats) -> [f64; I],
    channels: &[usize; I],
    terms: &[(usize, usize, usize, f64)],
    out: &mut [[f64; O]],
) {
    let w = taps.width;
    let picked: Vec<[f64; I]> = stats.iter().map(&inputs).collect();
    let mut along_x = vec![[0.0; I]; side * side];
    for iy in 0..side {
        let row = &picked[iy * side..(iy + 1) * side];
        for qx in 0..side {
            let (lo, hi) = (qx.saturating_sub(w), (qx + w).min(side - 1));
            let mut s = [0.0; I];
            for (ix, a) in row.iter().enumerate().take(hi + 1).skip(lo) {
                let t = ix + w - qx;
                for c in 0..I {
                    s[c] += taps.values[channels[c]][t] * a[c];
                }
            }
            along_x[iy * side + qx] = s;
        }
    }
    for qy in 0..side {
        let (lo, hi) = (qy.saturating_sub(w), (qy + w).min(side - 1));
        for qx in 0..side {
            let mut s = [0.0; O];
            for iy in lo..=hi {
                let t = iy + w - qy;
                let a = &along_x[iy * side + qx];
                for &(o, c, kind, coeff) in terms {
                    s[o] += coeff * taps.values[kind][t] * a[c];
                }
            }
            out[qy * side + qx] = s;
        }
    }
}

/// The local-linear fit at a node from its kernel sums ([`LL_TERMS`]): the weighted
/// least-squares plane `e ~ a + b . v` over the samples in reach, whose normal equations are
/// `[[M00, M0x, M0y], [M0x, Mxx, Mxy], [M0y, Mxy, Myy]] [a, b] = [R0, Rx, Ry]` per output axis
/// (eq 21's weights; offsets in units of sigma, with the ridge and the leverage guard of
/// [`crate::estimators::local_linear`]), solved by the cofactor inverse. Returns `[a1, b1x, b1y,
/// a2, b2x, b2y]` (slopes per px). Where the plane is not determined (determinant below `1e-12
/// M00^3`: fewer than three well-spread centres in reach) the slopes are 0 and `a = R0 / M00`, the
/// GRNN's value.
fn plane_fit(m: &[f64; 12], sigma: f64) -> [f64; 6] {
    let s = 1.0 / sigma;
    let (m00, m01, m02) = (m[0], m[1] * s, m[2] * s);
    let (m11, m12, m22) = (m[3] * s * s, m[4] * s * s, m[5] * s * s);
    let ridge = crate::estimators::local_linear::slope_ridge([m00, m01, m02, m11, m12, m22], 1.0);
    let (m11, m12, m22) = (m11 + ridge[0], m12 + ridge[1], m22 + ridge[2]);
    // Cofactors of the symmetric matrix (its inverse times the determinant).
    let c00 = m11 * m22 - m12 * m12;
    let c01 = m02 * m12 - m01 * m22;
    let c02 = m01 * m12 - m11 * m02;
    let c11 = m00 * m22 - m02 * m02;
    let c12 = m01 * m02 - m00 * m12;
    let c22 = m00 * m11 - m01 * m01;
    let det = m00 * c00 + m01 * c01 + m02 * c02;
    let mut out = [m[6] / m00, 0.0, 0.0, m[9] / m00, 0.0, 0.0];
    if det > 1e-12 * m00 * m00 * m00 && det.is_finite() {
        for (a, r) in [6, 9].into_iter().enumerate() {
            let (r0, r1, r2) = (m[r], m[r + 1] * s, m[r + 2] * s);
            let fit = [
                (c00 * r0 + c01 * r1 + c02 * r2) / det,
                (c01 * r0 + c11 * r1 + c12 * r2) / det * s,
                (c02 * r0 + c12 * r1 + c22 * r2) / det * s,
            ];
            if fit.iter().all(|v| v.is_finite()) {
                out[3 * a..3 * a + 3].copy_from_slice(&fit);
            }
        }
        // The guards of [`crate::estimators::local_linear`]: an extrapolated intercept leans on the
        // GRNN.
        let t = crate::estimators::local_linear::plane_trust(m00 * c00 / det);
        for a in 0..2 {
            out[3 * a] = t * out[3 * a] + (1.0 - t) * m[6 + 3 * a] / m00;
            out[3 * a + 1] *= t;
            out[3 * a + 2] *= t;
        }
    }
    out
}

impl OnlineGrnn {
    /// An empty model with the given layout and sigma (px).
    pub fn new(config: OnlineGrnnConfig, sigma_px: f64) -> Result<Self, OnlineConfigError> {
        config.validate()?;
        let side = config.nodes_per_side();
        let half = config.detector.half_extent_px();
        let bins = config.covariate_axes.iter().map(|a| a.nodes).product();
        Ok(Self {
            config,
            side,
            origin_px: -half,
            step_px: 2.0 * half / (side - 1) as f64,
            bins,
            stats: vec![NodeStats::default(); bins * side * side],
            samples_learned: 0,
            samples_frozen_out: 0,
            samples_rejected: 0,
            frozen: false,
            sigma_px,
            lattice: vec![[0.0; 3]; bins * side * side],
            moments: vec![[0.0; 6]; bins * side * side],
            plane: Vec::new(),
            lattice_sigma_px: sigma_px,
            learned_at_refresh: 0,
            lattice_has_data: false,
            gauge: Gauge::Free,
            gauge_removed: vec![RigidMotion::default(); bins],
            estimator: LiveEstimator::Grnn,
            lattice_estimator: LiveEstimator::Grnn,
            shrink_n_eff: 0.0,
            shrink_target: Vec::new(),
            shrink_grnn: false,
            shrink_auto: false,
            shrink_auto_n0: 0.0,
            gp_hyper: None,
            gp_mean: Vec::new(),
            gp_weights: Vec::new(),
            gp_fitted: None,
            refresh_requested: false,
            refresh_limit: RefreshLimit::default(),
            refresh_counters: RefreshCounters::default(),
            linear_moments: if config.linear_covariates.contains(&true) {
                vec![CovariateMoments::default(); bins * side * side]
            } else {
                Vec::new()
            },
            linear_range: EMPTY_RANGE,
            linear_term: None,
            linear_logged_at: 0,
        })
    }

    /// The layout.
    pub fn config(&self) -> &OnlineGrnnConfig {
        &self.config
    }

    /// Actual grid step (px).
    pub fn grid_step_px(&self) -> f64 {
        self.step_px
    }

    /// The lattice: `(nodes per side, origin px, step px, covariate bins)`; node `(ix, iy)` of
    /// bin `b` sits at `origin + (ix, iy) step` and is entry `b side^2 + iy side + ix` of
    /// [`Self::node_stats`].
    pub fn lattice_geometry(&self) -> (usize, f64, f64, usize) {
        (self.side, self.origin_px, self.step_px, self.bins)
    }

    /// The statistics of every centre ([`NodeStats`]), indexed as [`Self::lattice_geometry`] says.
    pub fn node_stats(&self) -> &[NodeStats] {
        &self.stats
    }

    /// Samples learned so far.
    pub fn samples_learned(&self) -> u64 {
        self.samples_learned
    }

    /// Samples dropped because learning was frozen.
    pub fn samples_frozen_out(&self) -> u64 {
        self.samples_frozen_out
    }

    /// Samples dropped for non-finite values.
    pub fn samples_rejected(&self) -> u64 {
        self.samples_rejected
    }

    /// Samples learned since the last refresh (not yet in the estimate).
    pub fn pending_samples(&self) -> u64 {
        self.samples_learned - self.learned_at_refresh
    }

    /// Whether learning is frozen (section 4.2: "at any point in time the learning can be frozen").
    pub fn is_frozen(&self) -> bool {
        self.frozen
    }

    /// Freeze or unfreeze learning; estimates are unaffected.
    pub fn set_frozen(&mut self, frozen: bool) {
        self.frozen = frozen;
    }

    /// The sigma the next refresh uses (px).
    pub fn sigma_px(&self) -> f64 {
        self.sigma_px
    }

    /// The sigma the current estimate was built with (px).
    pub fn lattice_sigma_px(&self) -> f64 {
        self.lattice_sigma_px
    }

    /// Set the sigma for the next refresh (px).
    pub fn set_sigma_px(&mut self, sigma_px: f64) {
        self.sigma_px = sigma_px;
    }

    /// The estimator the next refresh builds.
    pub fn estimator(&self) -> LiveEstimator {
        self.estimator
    }

    /// The estimator the current estimate comes from.
    pub fn lattice_estimator(&self) -> LiveEstimator {
        self.lattice_estimator
    }

    /// Choose the estimator for the next refresh (like sigma, it takes effect there).
    pub fn set_estimator(&mut self, estimator: LiveEstimator) {
        self.estimator = estimator;
    }

    /// The shrinkage scale in effective samples (0 = off).
    pub fn shrink_n_eff(&self) -> f64 {
        self.shrink_n_eff
    }

    /// Shrink the local-linear estimate `e` (and the GRNN's, with [`Self::set_shrink_grnn`])
    /// toward the target `t` (the prior map of [`Self::set_shrink_target`], else zero):
    /// `t + keep (e - t)` with `keep = n^2 / (n^2 + n0^2)`, `n = min(n_eff, 2 sum K)` at the
    /// query (the effective sample count of [`Self::uncertainty`], capped by twice the kernel
    /// mass in reach, which unlike `n_eff` falls inside an empty region) and `n0` this scale: a factor near 1 where many samples are in reach,
    /// falling smoothly to 0 where almost none are. The local-linear plane fitted to a few
    /// samples, or extrapolated from a corner's edge into it, was what went wild before its guard;
    /// the GRNN is a weighted mean that never leaves the range of its samples, and shrinking it
    /// toward zero with a fixed scale measured worse than not on corners holding 7 stars, so it
    /// is left alone by default (with 3-5 stars it carries a lone star's noisy value across the
    /// corner: [`Self::set_shrink_auto`], docs/estimators.md "Shrinkage"). A prior seeded with
    /// [`Self::learn_prior`] counts toward `n` with its weight (it is part of what the estimate
    /// rests on): a prior of a few samples' weight per node keeps the factor near 1 and is
    /// itself the shrinkage, while a light prior leaves the factor small where no stars were
    /// seen and the estimate goes to the prior's value, not to zero. `0` (or any value not above
    /// 0) switches it off.
    pub fn set_shrink_n_eff(&mut self, n0: f64) {
        self.shrink_n_eff = if n0.is_finite() && n0 > 0.0 { n0 } else { 0.0 };
    }

    /// Whether the shrinkage of [`Self::set_shrink_n_eff`] applies to the GRNN too (off by
    /// default: see there).
    pub fn set_shrink_grnn(&mut self, on: bool) {
        self.shrink_grnn = on;
    }

    /// The empirical-Bayes shrinkage (`model.shrink_auto`), for the GRNN and the local-linear
    /// estimate (not the lattice GP, whose posterior mean already reverts to its prior mean
    /// with hyperparameters fitted by marginal likelihood). The estimate `e` at a query rests
    /// on about `n` noisy samples (`n = min(n_eff, 2 sum K)`, as [`Self::set_shrink_n_eff`]
    /// counts it); with per-sample noise variance `s^2` and the truth scattered about the
    /// target `t` (the prior map of [`Self::set_shrink_target`], else zero) with variance
    /// `tau^2`, the posterior mean of a mean of `n` samples is `t + n / (n + n0) (e - t)` with
    /// `n0 = s^2 / tau^2`. Both variances are estimated at every refresh
    /// ([`Self::shrink_auto_n0`]); the factor applied is `n^2 / (n^2 + n0^2)`, equal to the
    /// posterior's at `n = n0` and closer to 1 where `n` is well above `n0` (the exact
    /// posterior weight cost up to 7% where the data are dense on `tests/shrink.rs`'s
    /// `legendre:7` runs, `n0` near 27, since the GRNN's error there is not the noise of `n`
    /// independent samples). Where a corner holds a few stars, the correction near each is
    /// pulled toward the target by its noise, and away from them it goes to the target instead
    /// of carrying a lone star's value across the empty region. Overrides the fixed scale while
    /// on.
    pub fn set_shrink_auto(&mut self, on: bool) {
        self.shrink_auto = on;
        self.update_shrink_auto_n0();
    }

    /// The scale `n0 = s^2 / tau^2` of [`Self::set_shrink_auto`] as the last refresh estimated
    /// it (0 while off or before any data).
    pub fn shrink_auto_n0(&self) -> f64 {
        if self.shrink_auto {
            self.shrink_auto_n0
        } else {
            0.0
        }
    }

    /// Estimate `n0 = s^2 / tau^2` for [`Self::set_shrink_auto`]: `s^2 = sum (Q - E^2 / S0) /
    /// sum (S0 - 1)`, the spread within the nodes holding at least [`SHRINK_DENSE_NODE`]
    /// samples, pooled over both axes (it includes the signal's variation across a node, small
    /// at the lattice step); `tau^2` the mean over the lattice nodes whose GRNN estimate `g`
    /// rests on at least [`SHRINK_DENSE_N_EFF`] effective samples of `(g - t)^2 - s^2 / n_eff`
    /// (the learned map's scatter about the target less its noise), floored at
    /// `s^2 / SHRINK_MAX_N0`. One pass over the nodes, at every installed refresh.
    fn update_shrink_auto_n0(&mut self) {
        if !self.shrink_auto {
            return;
        }
        let area = self.side * self.side;
        let dense = || {
            self.stats
                .iter()
                .enumerate()
                .filter(|(_, n)| n.s0 >= SHRINK_DENSE_NODE)
        };
        let (mut spread, mut dof) = (0.0, 0.0);
        for (_, n) in dense() {
            for a in 0..2 {
                spread += (n.q[a] - n.e[a] * n.e[a] / n.s0).max(0.0);
            }
            dof += 2.0 * (n.s0 - 1.0);
        }
        if dof <= 0.0 {
            self.shrink_auto_n0 = 0.0;
            return;
        }
        let s2 = spread / dof;
        let (mut scatter, mut nodes) = (0.0, 0.0);
        for (k, (l, m)) in self.lattice.iter().zip(&self.moments).enumerate() {
            let n_eff = if m[5] > 0.0 { m[0] * m[0] / m[5] } else { 0.0 };
            if n_eff < SHRINK_DENSE_N_EFF || l[2] <= TINY_DENOMINATOR {
                continue;
            }
            let t = self
                .shrink_target
                .get(k % area)
                .copied()
                .unwrap_or([0.0; 2]);
            for (a, ta) in t.iter().enumerate() {
                scatter += (l[a] / l[2] - ta).powi(2) - s2 / n_eff;
            }
            nodes += 2.0;
        }
        if nodes == 0.0 {
            self.shrink_auto_n0 = 0.0;
            return;
        }
        let tau2 = (scatter / nodes).max(s2 / SHRINK_MAX_N0);
        self.shrink_auto_n0 = if s2 > 0.0 { s2 / tau2 } else { 0.0 };
    }

    /// What [`Self::set_shrink_n_eff`] shrinks toward: `Some(prior)` samples the prior map (a
    /// function of the focal-plane position, px, as the daemon's `model.prior_grid` gives) at
    /// the lattice nodes and shrinks toward its bilinear interpolation; `None` shrinks toward
    /// zero. A non-finite value of the prior counts as 0.
    pub fn set_shrink_target(&mut self, prior: Option<&dyn Fn(f64, f64) -> [f64; 2]>) {
        self.shrink_target = match prior {
            Some(f) => (0..self.side * self.side)
                .map(|k| {
                    let (x, y) = node_position(k, (self.side, self.origin_px, self.step_px));
                    f(x, y).map(|v| if v.is_finite() { v } else { 0.0 })
                })
                .collect(),
            None => Vec::new(),
        };
        self.update_shrink_auto_n0();
    }

    /// The shrinkage target at a query: the prior map's bilinear interpolation on the lattice,
    /// or zero.
    fn shrink_target_at(&self, x_px: f64, y_px: f64) -> [f64; 2] {
        if self.shrink_target.is_empty() {
            return [0.0; 2];
        }
        let (ix, tx) = self.spatial_locate(x_px);
        let (iy, ty) = self.spatial_locate(y_px);
        let (side, t) = (self.side, &self.shrink_target);
        let base = iy * side + ix;
        let mut out = [0.0; 2];
        for (k, slot) in out.iter_mut().enumerate() {
            *slot = (1.0 - ty) * ((1.0 - tx) * t[base][k] + tx * t[base + 1][k])
                + ty * ((1.0 - tx) * t[base + side][k] + tx * t[base + side + 1][k]);
        }
        out
    }

    /// Hyperparameters the lattice GP uses from now on (`None`: the model chooses its own with
    /// [`crate::estimators::lattice_gp::fit_hyper`] on its node statistics). Takes effect at the
    /// next GP solve; hyperparameters that are not positive and finite are refused (`None` kept).
    /// The daemon sets them from `model.gp_length_px`, `model.gp_signal_var_px2` and
    /// `model.gp_noise_var_px2`: known from a ground run, they let the GP serve from the first
    /// refresh and spare the live model its refits.
    pub fn set_gp_hyper(&mut self, hyper: Option<LatticeGpHyper>) {
        self.gp_hyper = hyper.filter(LatticeGpHyper::is_valid);
    }

    /// The hyperparameters handed in with [`Self::set_gp_hyper`], if any.
    pub fn gp_hyper(&self) -> Option<LatticeGpHyper> {
        self.gp_hyper
    }

    /// The gauge the estimate is built in.
    pub fn gauge(&self) -> Gauge {
        self.gauge
    }

    /// Choose the gauge for the next refresh. The accumulators are untouched (they hold what was
    /// learned), so the choice can change at any time and a checkpoint does not carry it.
    pub fn set_gauge(&mut self, gauge: Gauge) {
        self.gauge = gauge;
    }

    /// The rigid motion the last refresh removed from covariate bin 0 (zero in the free gauge):
    /// what the learned data say about the rigid component before the projection.
    pub fn gauge_removed(&self) -> RigidMotion {
        self.gauge_removed.first().copied().unwrap_or_default()
    }

    /// The linear covariate term the last refresh fitted ([`linear_covariates`]), if any.
    pub fn linear_term(&self) -> Option<&LinearTerm> {
        self.linear_term.as_ref()
    }

    /// `base` with each linear covariate set to the fitted term's reference value (where the
    /// term is zero, so an estimate there is the position map alone).
    pub fn reference_covariates(&self, base: Covariates) -> Covariates {
        let Some(term) = &self.linear_term else {
            return base;
        };
        let mut values = base.as_array();
        for k in (0..3).filter(|&k| term.active[k]) {
            values[k] = term.c_ref[k];
        }
        Covariates {
            b_v: values[0],
            ccd_temp_c: values[1],
            optics_temp_c: values[2],
        }
    }

    /// A sample with the fitted linear covariate term taken out of its output (what the
    /// position map has to explain); unchanged without one.
    pub fn without_linear_term(&self, sample: &Sample) -> Sample {
        let mut out = *sample;
        if let Some(term) = &self.linear_term {
            let t = term.at(
                sample.x_meas_px,
                sample.y_meas_px,
                sample.covariates.as_array(),
            );
            out.error_px = [out.error_px[0] - t[0], out.error_px[1] - t[1]];
        }
        out
    }

    /// The linear covariates' moments per centre and the range they spanned (checkpoints);
    /// `None` when no covariate is linear.
    pub fn linear_state(&self) -> Option<(&[CovariateMoments], CovariateRange)> {
        (!self.linear_moments.is_empty()).then_some((&self.linear_moments[..], self.linear_range))
    }

    /// Put checkpointed linear-covariate moments back (same layout as the node statistics) and
    /// refresh; `false` (nothing changed) when the count does not fit or a value is not finite.
    pub fn restore_linear_state(
        &mut self,
        moments: Vec<CovariateMoments>,
        range: CovariateRange,
    ) -> bool {
        let finite = moments
            .iter()
            .all(|m| m.to_array().iter().all(|v| v.is_finite()));
        if moments.len() != self.linear_moments.len() || !finite {
            return false;
        }
        self.linear_moments = moments;
        self.linear_range = range;
        self.refresh();
        true
    }

    /// Make more covariates linear ([`linear_covariates`]) on a model that learned without
    /// them (an older checkpoint): what it learned counts as taken at the reference covariates,
    /// as a prior does. Turning one off is refused ([`OnlineConfigError::LayoutMismatch`]):
    /// its slopes would be thrown away.
    pub fn add_linear_covariates(&mut self, linear: [bool; 3]) -> Result<(), OnlineConfigError> {
        let current = self.config.linear_covariates;
        if (0..3).any(|k| current[k] && !linear[k]) {
            return Err(OnlineConfigError::LayoutMismatch);
        }
        if current == linear {
            return Ok(());
        }
        let mut config = self.config;
        config.linear_covariates = linear;
        config.validate()?;
        self.config = config;
        if self.linear_moments.is_empty() {
            self.linear_moments = vec![CovariateMoments::default(); self.stats.len()];
        }
        self.refresh();
        Ok(())
    }

    /// Bytes held by the model's storage.
    pub fn memory_bytes(&self) -> usize {
        self.stats.capacity() * std::mem::size_of::<NodeStats>()
            + self.lattice.capacity() * std::mem::size_of::<[f64; 3]>()
            + self.moments.capacity() * std::mem::size_of::<[f64; 6]>()
            + self.plane.capacity() * std::mem::size_of::<[f64; 7]>()
            + self.linear_moments.capacity() * std::mem::size_of::<CovariateMoments>()
            + self.gp_mean.capacity() * std::mem::size_of::<[f64; 2]>()
            + self
                .gp_weights
                .iter()
                .map(|w| w.capacity() * std::mem::size_of::<[f64; 2]>())
                .sum::<usize>()
    }

    /// The GRNN's accumulators `[A1, A2, B]` of every centre (`[e[0], e[1], s0]`).
    pub fn accumulators(&self) -> Vec<[f64; 3]> {
        self.stats.iter().map(|n| [n.e[0], n.e[1], n.s0]).collect()
    }

    /// Rebuild a model from checkpointed state; `None` if the node count does not fit or a
    /// value is not finite.
    pub fn from_parts(
        config: OnlineGrnnConfig,
        sigma_px: f64,
        stats: Vec<NodeStats>,
        samples_learned: u64,
        frozen: bool,
    ) -> Result<Option<Self>, OnlineConfigError> {
        let mut model = Self::new(config, sigma_px)?;
        if stats.len() != model.stats.len()
            || stats
                .iter()
                .any(|n| n.to_array().iter().any(|v| !v.is_finite()))
        {
            return Ok(None);
        }
        model.stats = stats;
        model.samples_learned = samples_learned;
        model.frozen = frozen;
        model.refresh();
        Ok(Some(model))
    }

    fn spatial_locate(&self, value_px: f64) -> (usize, f64) {
        let g = ((value_px - self.origin_px) / self.step_px).clamp(0.0, (self.side - 1) as f64);
        let lower = (g.floor() as usize).min(self.side - 2);
        (lower, g - lower as f64)
    }

    /// Covariate bins touching `p` with their linear weights (up to 8).
    fn covariate_corners(&self, p: &Covariates) -> ([(usize, f64); 8], usize) {
        let values = p.as_array();
        let mut corners = [(0usize, 1.0f64); 8];
        let mut count = 1;
        let mut stride = self.bins;
        for (axis, value) in self.config.covariate_axes.iter().zip(values) {
            stride /= axis.nodes;
            if axis.nodes <= 1 {
                continue;
            }
            let (lower, t) = axis.locate(value);
            for c in 0..count {
                let (bin, w) = corners[c];
                corners[c] = (bin + lower * stride, w * (1.0 - t));
                corners[c + count] = (bin + (lower + 1) * stride, w * t);
            }
            count *= 2;
        }
        (corners, count)
    }

    /// Learn one sample (eq 22 input, eq 25-26 output) in O(1).
    pub fn learn(&mut self, sample: &Sample) -> LearnOutcome {
        if self.frozen {
            self.samples_frozen_out += 1;
            return LearnOutcome::Frozen;
        }
        if !sample.is_finite() {
            self.samples_rejected += 1;
            return LearnOutcome::Rejected;
        }
        self.splat(sample, 1.0, true);
        self.samples_learned += 1;
        LearnOutcome::Learned
    }

    /// Seed the accumulators with a prior sample (for example a node of a ground-calibration
    /// map) of the given weight in equivalent samples. Priors are not counted as learned.
    pub fn learn_prior(&mut self, sample: &Sample, weight: f64) {
        if !(sample.is_finite() && weight.is_finite() && weight > 0.0) {
            self.samples_rejected += 1;
            return;
        }
        self.splat(sample, weight, false);
    }

    /// Share `weight` of a sample between its neighbouring centres (bilinear in position, linear
    /// along each enabled covariate axis) and add it to their statistics; a learned sample
    /// (`with_moments`) also to the moments of the linear covariates, a prior counts as taken
    /// at the reference covariates ([`linear_covariates`]).
    fn splat(&mut self, sample: &Sample, weight: f64, with_moments: bool) {
        let linear = with_moments && !self.linear_moments.is_empty();
        let mut c = [0.0; 3];
        if linear {
            let values = sample.covariates.as_array();
            for k in (0..3).filter(|&k| self.config.linear_covariates[k]) {
                c[k] = values[k];
                let r = &mut self.linear_range[k];
                r[0] = r[0].min(values[k]);
                r[1] = r[1].max(values[k]);
            }
        }
        let (ix, tx) = self.spatial_locate(sample.x_meas_px);
        let (iy, ty) = self.spatial_locate(sample.y_meas_px);
        let (corners, count) = self.covariate_corners(&sample.covariates);
        let area = self.side * self.side;
        let cx = self.origin_px + ix as f64 * self.step_px;
        let cy = self.origin_px + iy as f64 * self.step_px;
        let (dx, dy) = (sample.x_meas_px - cx, sample.y_meas_px - cy);
        let step = self.step_px;
        for &(bin, wc) in &corners[..count] {
            let base = bin * area + iy * self.side + ix;
            for (offset, w, d) in [
                (0, (1.0 - tx) * (1.0 - ty), [dx, dy]),
                (1, tx * (1.0 - ty), [dx - step, dy]),
                (self.side, (1.0 - tx) * ty, [dx, dy - step]),
                (self.side + 1, tx * ty, [dx - step, dy - step]),
            ] {
                self.stats[base + offset].add(w * wc * weight, d, sample.error_px);
                if linear {
                    self.linear_moments[base + offset].add(w * wc * weight, d, sample.error_px, c);
                }
            }
        }
    }

    /// Add another model's statistics to this one (same layout required).
    pub fn merge(&mut self, other: &OnlineGrnn) -> Result<(), OnlineConfigError> {
        if self.config != other.config {
            return Err(OnlineConfigError::LayoutMismatch);
        }
        for (a, b) in self.stats.iter_mut().zip(&other.stats) {
            a.absorb(b);
        }
        for (a, b) in self.linear_moments.iter_mut().zip(&other.linear_moments) {
            a.absorb(b);
        }
        for (a, b) in self.linear_range.iter_mut().zip(&other.linear_range) {
            *a = [a[0].min(b[0]), a[1].max(b[1])];
        }
        self.samples_learned = self.samples_learned.saturating_add(other.samples_learned);
        self.refresh();
        Ok(())
    }

    /// Covariate kernel weight of bin `bin` for a query (Gaussian in scaled covariate space).
    fn covariate_weight(&self, bin: usize, p: &Covariates, sigma: f64) -> f64 {
        let scales = self.config.scale.as_array();
        let values = p.as_array();
        let mut stride = self.bins;
        let mut exponent = 0.0;
        for k in 0..3 {
            let axis = &self.config.covariate_axes[k];
            stride /= axis.nodes;
            if axis.nodes <= 1 {
                continue;
            }
            let node = (bin / stride) % axis.nodes;
            let centre = axis.min + node as f64 * axis.step();
            let d = (values[k] - centre) * scales[k];
            exponent += d * d;
        }
        exp_nonpositive(-exponent / (2.0 * sigma * sigma))
    }

    /// The weight of covariate bin `bin` at a query: 1 when the covariates are off (one bin),
    /// else [`Self::covariate_weight`] at the lattice's sigma.
    fn bin_weight(&self, bin: usize, p: &Covariates) -> f64 {
        if self.bins == 1 {
            1.0
        } else {
            self.covariate_weight(bin, p, self.lattice_sigma_px)
        }
    }

    /// Bilinear interpolation of a lattice at a query, summed over the covariate bins with
    /// their kernel weights.
    fn interpolate<const N: usize>(
        &self,
        lattice: &[[f64; N]],
        x_px: f64,
        y_px: f64,
        p: &Covariates,
    ) -> [f64; N] {
        let (ix, tx) = self.spatial_locate(x_px);
        let (iy, ty) = self.spatial_locate(y_px);
        let side = self.side;
        let area = side * side;
        let mut total = [0.0; N];
        for bin in 0..self.bins {
            let wc = self.bin_weight(bin, p);
            let base = bin * area + iy * side + ix;
            let l = lattice;
            for k in 0..N {
                let v = (1.0 - ty) * ((1.0 - tx) * l[base][k] + tx * l[base + 1][k])
                    + ty * ((1.0 - tx) * l[base + side][k] + tx * l[base + side + 1][k]);
                total[k] += wc * v;
            }
        }
        total
    }

    /// The local-linear estimate at a query: the planes of the four surrounding nodes evaluated
    /// at the query and blended with the bilinear weights times each node's kernel mass (so
    /// at a node it is that node's fit, and an empty node takes no part). `None` when no mass
    /// is in reach.
    fn plane_estimate(&self, x_px: f64, y_px: f64, p: &Covariates) -> Option<[f64; 2]> {
        let (ix, tx) = self.spatial_locate(x_px);
        let (iy, ty) = self.spatial_locate(y_px);
        let side = self.side;
        let area = side * side;
        let dx = x_px - (self.origin_px + ix as f64 * self.step_px);
        let dy = y_px - (self.origin_px + iy as f64 * self.step_px);
        let step = self.step_px;
        let mut total = [0.0; 3];
        for bin in 0..self.bins {
            let wc = self.bin_weight(bin, p);
            let base = bin * area + iy * side + ix;
            for (offset, w, ox, oy) in [
                (0, (1.0 - tx) * (1.0 - ty), dx, dy),
                (1, tx * (1.0 - ty), dx - step, dy),
                (side, (1.0 - tx) * ty, dx, dy - step),
                (side + 1, tx * ty, dx - step, dy - step),
            ] {
                let n = &self.plane[base + offset];
                let w = w * wc;
                total[0] += w * (n[1] + n[2] * ox + n[3] * oy);
                total[1] += w * (n[4] + n[5] * ox + n[6] * oy);
                total[2] += w * n[0];
            }
        }
        (total[2] > TINY_DENOMINATOR).then(|| [total[0] / total[2], total[1] / total[2]])
    }

    /// The estimate before shrinkage, and whether the lattice GP gave it (the GRNN's exact
    /// slow path answers where the GP's lattice has no mass in reach).
    fn raw_estimate(&self, x_px: f64, y_px: f64, p: &Covariates) -> Option<([f64; 2], bool)> {
        let fallback = || self.direct_estimate(x_px, y_px, p).map(|e| (e, false));
        match self.lattice_estimator {
            LiveEstimator::LocalLinear if !self.plane.is_empty() => self
                .plane_estimate(x_px, y_px, p)
                .map(|e| (e, false))
                .or_else(fallback),
            LiveEstimator::LatticeGp if !self.gp_mean.is_empty() => self
                .gp_estimate(x_px, y_px, p)
                .map(|e| (e, true))
                .or_else(fallback),
            _ => {
                let [n1, n2, d] = self.interpolate(&self.lattice, x_px, y_px, p);
                if d > TINY_DENOMINATOR {
                    Some(([n1 / d, n2 / d], false))
                } else {
                    fallback()
                }
            }
        }
    }

    /// Effective sample count and standard error per axis at a query, from the
    /// current lattices. With the kernel weights `K_i` of eq 21 the estimate is a weighted mean
    /// whose effective count is `n_eff = (sum K_i)^2 / sum K_i^2` (each centre's samples taken
    /// at its position, so `sum K_i^2 = sum_c K(c)^2 S0_c`); the local residual variance per
    /// axis is `s^2 = sum K Q / sum K S0 - (sum K E / sum K S0)^2` (the spread of the outputs
    /// about the local mean, which includes the signal's own variation across the kernel, so it
    /// errs on the large side), and `se = s / sqrt(n_eff)`. `None` where no data are in reach.
    pub fn uncertainty(&self, x_px: f64, y_px: f64, p: &Covariates) -> Option<Uncertainty> {
        if !self.lattice_has_data || !x_px.is_finite() || !y_px.is_finite() {
            return None;
        }
        let [d, n1, n2, q1, q2, _] = self.interpolate(&self.moments, x_px, y_px, p);
        let n_eff = self.effective_count(x_px, y_px, p)?;
        let se = |n: f64, q: f64| ((q / d - (n / d).powi(2)).max(0.0) / n_eff).sqrt();
        Some(Uncertainty {
            n_eff,
            se_px: [se(n1, q1), se(n2, q2)],
        })
    }

    /// `n_eff = (sum K)^2 / sum K^2` at a query ([`Self::uncertainty`]); `None` without data in
    /// reach.
    fn effective_count(&self, x_px: f64, y_px: f64, p: &Covariates) -> Option<f64> {
        let (d, d2) = self.kernel_mass(x_px, y_px, p);
        (d > TINY_DENOMINATOR && d2 > 0.0).then(|| d * d / d2)
    }

    /// `(sum K, sum K^2)` over the samples at a query, from the lattice: one pass over the two
    /// channels they need (the correction's shrinkage calls it).
    fn kernel_mass(&self, x_px: f64, y_px: f64, p: &Covariates) -> (f64, f64) {
        let (ix, tx) = self.spatial_locate(x_px);
        let (iy, ty) = self.spatial_locate(y_px);
        let side = self.side;
        let area = side * side;
        let (mut d, mut d2) = (0.0, 0.0);
        let corners = [
            (0, (1.0 - tx) * (1.0 - ty)),
            (1, tx * (1.0 - ty)),
            (side, (1.0 - tx) * ty),
            (side + 1, tx * ty),
        ];
        for bin in 0..self.bins {
            let wc = self.bin_weight(bin, p);
            let base = bin * area + iy * side + ix;
            for (offset, w) in corners {
                let m = &self.moments[base + offset];
                d += w * wc * m[0];
                d2 += w * wc * wc * m[5];
            }
        }
        (d, d2)
    }

    /// The count the shrinkage uses at a query: `min(n_eff, 2 sum K)`, the Kish count of
    /// [`Self::effective_count`] capped by twice the kernel mass in reach (`sum K` over the
    /// samples with eq 21's kernel, 1 at the query). The Kish count measures how evenly the
    /// weight is shared, not how much of it there is: some way into an empty corner the
    /// estimate rests on the many samples along its edge with small, similar weights, and
    /// `n_eff` stays large while the estimate is already an extrapolation (the emulator runs
    /// of `tests/shrink.rs` measured it). The kernel mass falls with the distance; on data of uniform
    /// density it is half the Kish count (`2 pi sigma^2` against `4 pi sigma^2` per unit
    /// density), hence the factor 2, so where the data are dense the cap does not bind.
    fn shrink_count(&self, x_px: f64, y_px: f64, p: &Covariates) -> f64 {
        let (d, d2) = self.kernel_mass(x_px, y_px, p);
        if d > TINY_DENOMINATOR && d2 > 0.0 {
            (d * d / d2).min(2.0 * d)
        } else {
            0.0
        }
    }

    /// Exact clustered-GRNN estimate at a query with shifted exponents (the slow path, used when
    /// no learned data lies within the kernel's reach of the query).
    fn direct_estimate(&self, x_px: f64, y_px: f64, p: &Covariates) -> Option<[f64; 2]> {
        let side = self.side;
        let area = side * side;
        let sigma = self.lattice_sigma_px;
        let qc = self.config.scale.scaled_covariates(p);
        let node_distance = |k: usize| {
            let (bin, cell) = (k / area, k % area);
            let cx = self.origin_px + (cell % side) as f64 * self.step_px;
            let cy = self.origin_px + (cell / side) as f64 * self.step_px;
            let mut d2 = (x_px - cx).powi(2) + (y_px - cy).powi(2);
            let mut stride = self.bins;
            let scales = self.config.scale.as_array();
            for (axis_index, axis) in self.config.covariate_axes.iter().enumerate() {
                stride /= axis.nodes;
                if axis.nodes > 1 {
                    let node = (bin / stride) % axis.nodes;
                    let centre = (axis.min + node as f64 * axis.step()) * scales[axis_index];
                    d2 += (qc[axis_index] - centre).powi(2);
                }
            }
            d2
        };
        let occupied = || (0..self.stats.len()).filter(|&k| self.stats[k].s0 > 0.0);
        let d2_min = occupied().map(node_distance).fold(f64::INFINITY, f64::min);
        if !d2_min.is_finite() {
            return None;
        }
        let mut sums = [0.0; 3];
        for k in occupied() {
            let w = exp_nonpositive(-(node_distance(k) - d2_min) / (2.0 * sigma * sigma));
            let a = &self.stats[k];
            // The same gauge as the lattice: each bin's removed rigid motion, weighted by count.
            let g = self.gauge_removed[k / area].at(x_px, y_px);
            sums[0] += w * (a.e[0] - a.s0 * g[0]);
            sums[1] += w * (a.e[1] - a.s0 * g[1]);
            sums[2] += w * a.s0;
        }
        Some([sums[0] / sums[2], sums[1] / sums[2]])
    }
}

/// Position of lattice node `k` of a bin, for `(side, origin px, step px)`.
fn node_position(k: usize, (side, origin_px, step_px): (usize, f64, f64)) -> (f64, f64) {
    (
        origin_px + (k % side) as f64 * step_px,
        origin_px + (k / side) as f64 * step_px,
    )
}

/// The rigid motion of the local-linear node estimates of one covariate bin (the Shuster-Lopes
/// constraint, section 3.2), fitted with equal weight per node with data as
/// [`project_lattice`] does for the GRNN. The motion `g` is linear in position, so the plane
/// fitted to `e - g` is the plane of `e` minus `g` (intercept `g(node)`, slopes its Jacobian):
/// the caller subtracts it from every node's plane.
fn rigid_part_of_planes(
    fits: &[Option<[f64; 6]>],
    geometry: (usize, f64, f64),
) -> Option<RigidMotion> {
    let mut fit = RigidFit::new();
    for (k, f) in fits.iter().enumerate() {
        if let Some(f) = f {
            let (x, y) = node_position(k, geometry);
            fit.add(x, y, [f[0], f[3]], 1.0);
        }
    }
    fit.solve()
}

impl ErrorEstimator for OnlineGrnn {
    fn estimate(&self, x_meas_px: f64, y_meas_px: f64, p: &Covariates) -> Option<[f64; 2]> {
        if !self.lattice_has_data || !x_meas_px.is_finite() || !y_meas_px.is_finite() {
            return None;
        }
        let position = self.position_estimate(x_meas_px, y_meas_px, p)?;
        Some(match &self.linear_term {
            Some(term) => {
                let t = term.at(x_meas_px, y_meas_px, p.as_array());
                [position[0] + t[0], position[1] + t[1]]
            }
            None => position,
        })
    }
}

impl OnlineGrnn {
    /// The estimate of the position map (shrunk as configured), without the linear covariate
    /// term.
    fn position_estimate(
        &self,
        x_meas_px: f64,
        y_meas_px: f64,
        p: &Covariates,
    ) -> Option<[f64; 2]> {
        let (e, from_gp) = self.raw_estimate(x_meas_px, y_meas_px, p)?;
        if self.shrink_auto {
            // The GP's posterior mean reverts to its mean by itself; its fallback does not.
            if from_gp || self.shrink_auto_n0 <= 0.0 {
                return Some(e);
            }
            let n = self.shrink_count(x_meas_px, y_meas_px, p);
            let n0 = self.shrink_auto_n0;
            let keep = n * n / (n * n + n0 * n0);
            let t = self.shrink_target_at(x_meas_px, y_meas_px);
            return Some([t[0] + keep * (e[0] - t[0]), t[1] + keep * (e[1] - t[1])]);
        }
        let shrunk = self.lattice_estimator == LiveEstimator::LocalLinear || self.shrink_grnn;
        if self.shrink_n_eff > 0.0 && shrunk {
            let n = self.shrink_count(x_meas_px, y_meas_px, p);
            let n0 = self.shrink_n_eff;
            let keep = n * n / (n * n + n0 * n0);
            let t = self.shrink_target_at(x_meas_px, y_meas_px);
            return Some([t[0] + keep * (e[0] - t[0]), t[1] + keep * (e[1] - t[1])]);
        }
        Some(e)
    }
}

/// The rigid component of a model's estimate at covariates `p`, fitted with equal weight at
/// points `step` px apart over the detector, edge to edge, through the public estimate (the
/// measure the Case 2 acceptance holds below 0.005 px). `None` before anything is learned.
pub fn rigid_component(model: &OnlineGrnn, p: &Covariates, step_px: f64) -> Option<RigidMotion> {
    let half = model.config().detector.half_extent_px();
    let n = (2.0 * half / step_px.max(1.0)).round().max(1.0) as usize;
    let mut fit = RigidFit::new();
    for iy in 0..=n {
        for ix in 0..=n {
            let x = -half + 2.0 * half * ix as f64 / n as f64;
            let y = -half + 2.0 * half * iy as f64 / n as f64;
            fit.add(x, y, model.estimate(x, y, p)?, 1.0);
        }
    }
    fit.solve()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::grnn::exact::ExactGrnn;
    use crate::estimators::local_linear::LocalLinearGrnn;
    use crate::support::rng::SimRng;

    fn samples(n: usize, seed: u64) -> Vec<Sample> {
        let mut rng = SimRng::new(seed);
        (0..n)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: [
                        0.1 * (x / 90.0).sin() * (y / 150.0).cos(),
                        0.05 * (y / 70.0).sin(),
                    ],
                }
            })
            .collect()
    }

    #[test]
    fn estimator_names_and_esel_bytes_round_trip() {
        for (e, name) in [
            (LiveEstimator::Grnn, "grnn"),
            (LiveEstimator::LocalLinear, "local-linear"),
            (LiveEstimator::LatticeGp, "lattice-gp"),
        ] {
            assert_eq!(e.name(), name);
            assert_eq!(LiveEstimator::parse(name), Some(e));
            assert_eq!(e.to_bytes(), name.as_bytes());
            assert_eq!(LiveEstimator::from_bytes(name.as_bytes()), Some(e));
        }
        assert_eq!(LiveEstimator::from_bytes(b"lattice_gp"), None);
        assert_eq!(LiveEstimator::from_bytes(&[0xff, 0x00]), None);
    }

    #[test]
    fn gp_hyper_is_kept_and_invalid_values_are_refused() {
        let mut m = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 20.0).unwrap();
        assert_eq!(m.gp_hyper(), None);
        let h = LatticeGpHyper {
            length_px: 120.0,
            signal_var_px2: [1e-3, 2e-3],
            noise_var_px2: [4e-4, 4e-4],
        };
        m.set_gp_hyper(Some(h));
        assert_eq!(m.gp_hyper(), Some(h));
        m.set_gp_hyper(Some(LatticeGpHyper {
            length_px: f64::NAN,
            ..h
        }));
        assert_eq!(m.gp_hyper(), None);
        m.set_gp_hyper(Some(h));
        m.set_gp_hyper(None);
        assert_eq!(m.gp_hyper(), None);
    }

    #[test]
    fn matches_exact_grnn_on_the_same_data() {
        let data = samples(4500, 2);
        let sigma = 25.0;
        let exact = ExactGrnn::from_samples(&data, InputScale::POSITION_ONLY, sigma);
        let mut online =
            OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), sigma).unwrap();
        for s in &data {
            assert_eq!(online.learn(s), LearnOutcome::Learned);
        }
        online.refresh();
        let p = Covariates::default();
        let mut worst: f64 = 0.0;
        for i in 0..=50 {
            for j in 0..=50 {
                let (x, y) = (-250.0 + 10.0 * i as f64, -250.0 + 10.0 * j as f64);
                let a = exact.estimate(x, y, &p).unwrap();
                let b = online.estimate(x, y, &p).unwrap();
                worst = worst.max((a[0] - b[0]).abs()).max((a[1] - b[1]).abs());
            }
        }
        // Stated tolerance: 2% of the 0.1 px signal, edge to edge, at an 8 px grid and sigma 25 px.
        assert!(worst < 2e-3, "worst difference {worst}");
    }

    fn local_linear_model(data: &[Sample], sigma: f64, step: f64) -> OnlineGrnn {
        let config = OnlineGrnnConfig {
            max_grid_step_px: step,
            ..OnlineGrnnConfig::new(Detector::default())
        };
        let mut m = OnlineGrnn::new(config, sigma).unwrap();
        m.set_estimator(LiveEstimator::LocalLinear);
        for s in data {
            m.learn(s);
        }
        m.refresh();
        assert_eq!(m.lattice_estimator(), LiveEstimator::LocalLinear);
        m
    }

    #[test]
    fn local_linear_at_the_nodes_equals_the_exact_fit_of_samples_on_the_nodes() {
        // Samples placed on lattice nodes (what the clustering makes of them when they carry no
        // offset): the bounded local-linear at a node is the exact one of local_linear.rs.
        let mut rng = SimRng::new(21);
        let step = 32.0;
        let data: Vec<Sample> = (0..300)
            .map(|_| {
                let (i, j) = (rng.below(17) as f64, rng.below(17) as f64);
                let (x, y) = (-256.0 + step * i, -256.0 + step * j);
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: [
                        0.1 * (x / 90.0).sin() + 0.02 * rng.normal(),
                        1e-4 * y + 0.02 * rng.normal(),
                    ],
                }
            })
            .collect();
        let sigma = 40.0;
        let bounded = local_linear_model(&data, sigma, step);
        let exact = LocalLinearGrnn::new(ExactGrnn::from_samples(
            &data,
            InputScale::POSITION_ONLY,
            sigma,
        ));
        let p = Covariates::default();
        let mut worst: f64 = 0.0;
        for i in 0..17 {
            for j in 0..17 {
                let (x, y) = (-256.0 + step * i as f64, -256.0 + step * j as f64);
                let (a, b) = (
                    exact.estimate(x, y, &p).unwrap(),
                    bounded.estimate(x, y, &p).unwrap(),
                );
                worst = worst.max((a[0] - b[0]).abs()).max((a[1] - b[1]).abs());
            }
        }
        assert!(worst < 1e-12, "worst difference {worst}");
    }

    #[test]
    fn local_linear_at_the_nodes_equals_a_brute_force_fit_of_the_shared_samples() {
        // Off-node samples: each is shared bilinearly between four centres, its kernel weight
        // taken at the centre and its offset kept. The weighted least-squares plane over those
        // pieces, solved directly, is what the moment lattices must give at every node.
        let data = samples(200, 8);
        let (sigma, step) = (30.0, 32.0);
        let bounded = local_linear_model(&data, sigma, step);
        let p = Covariates::default();
        let node = |k: usize| -256.0 + step * k as f64;
        let mut worst: f64 = 0.0;
        for (qi, qj) in [(0, 0), (3, 5), (8, 8), (16, 2), (16, 16), (9, 12)] {
            let (qx, qy) = (node(qi), node(qj));
            let mut m = nalgebra::Matrix3::<f64>::zeros();
            let mut r = [nalgebra::Vector3::<f64>::zeros(); 2];
            for s in &data {
                let gx = (s.x_meas_px + 256.0) / step;
                let gy = (s.y_meas_px + 256.0) / step;
                let (ix, iy) = (gx.floor() as usize, gy.floor() as usize);
                for (jx, jy) in [(ix, iy), (ix + 1, iy), (ix, iy + 1), (ix + 1, iy + 1)] {
                    let share = (1.0 - (gx - jx as f64).abs()) * (1.0 - (gy - jy as f64).abs());
                    let d2 = (node(jx) - qx).powi(2) + (node(jy) - qy).powi(2);
                    let w = share * (-d2 / (2.0 * sigma * sigma)).exp();
                    let u = nalgebra::Vector3::new(
                        1.0,
                        (s.x_meas_px - qx) / sigma,
                        (s.y_meas_px - qy) / sigma,
                    );
                    m += w * u * u.transpose();
                    for (ra, ea) in r.iter_mut().zip(s.error_px) {
                        *ra += w * ea * u;
                    }
                }
            }
            // The estimator's guards as documented in local_linear.rs: the slope ridge, and
            // the blend toward the weighted mean above the leverage bound.
            crate::estimators::local_linear::add_slope_ridge(&mut m);
            let inv = m.try_inverse().unwrap();
            let h = m[(0, 0)] * inv[(0, 0)];
            let t = if h > 8.0 { 8.0 / h } else { 1.0 };
            let got = bounded.estimate(qx, qy, &p).unwrap();
            for a in 0..2 {
                let want = t * (inv * r[a])[0] + (1.0 - t) * r[a][0] / m[(0, 0)];
                worst = worst.max((want - got[a]).abs());
            }
        }
        // fp tolerance: the fast exp leaves ~1e-10 px at the corner nodes, where the plane is
        // least determined.
        assert!(worst < 1e-9, "worst difference {worst}");
    }

    #[test]
    fn local_linear_on_real_positions_is_close_to_the_exact_one() {
        let data = samples(4500, 2);
        let sigma = 25.0;
        let bounded = local_linear_model(&data, sigma, 8.0);
        let exact = LocalLinearGrnn::new(ExactGrnn::from_samples(
            &data,
            InputScale::POSITION_ONLY,
            sigma,
        ));
        let grnn = ExactGrnn::from_samples(&data, InputScale::POSITION_ONLY, sigma);
        let p = Covariates::default();
        let (mut worst, mut worst_grnn): (f64, f64) = (0.0, 0.0);
        for i in 0..=50 {
            for j in 0..=50 {
                let (x, y) = (-250.0 + 10.0 * i as f64, -250.0 + 10.0 * j as f64);
                let a = exact.estimate(x, y, &p).unwrap();
                let b = bounded.estimate(x, y, &p).unwrap();
                let g = grnn.estimate(x, y, &p).unwrap();
                worst = worst.max((a[0] - b[0]).abs()).max((a[1] - b[1]).abs());
                worst_grnn = worst_grnn.max((a[0] - g[0]).abs()).max((a[1] - g[1]).abs());
            }
        }
        // The same 2%-of-signal tolerance as the bounded GRNN against the exact GRNN, and the
        // bounded fit is much closer to the exact local-linear than the GRNN is (so the test
        // sees the estimator, not just a smooth field).
        assert!(worst < 2e-3, "worst difference {worst}");
        assert!(worst_grnn > 5.0 * worst, "{worst_grnn} vs {worst}");
    }

    #[test]
    fn merge_equals_learning_the_union_and_freeze_stops_learning() {
        let config = OnlineGrnnConfig::new(Detector::default());
        let (a_data, b_data) = (samples(700, 4), samples(500, 5));
        let mut a = OnlineGrnn::new(config, 30.0).unwrap();
        let mut b = OnlineGrnn::new(config, 30.0).unwrap();
        let mut union = OnlineGrnn::new(config, 30.0).unwrap();
        a_data.iter().for_each(|s| {
            a.learn(s);
            union.learn(s);
        });
        b_data.iter().for_each(|s| {
            b.learn(s);
            union.learn(s);
        });
        a.merge(&b).unwrap();
        union.refresh();
        assert_eq!(a.samples_learned(), 1200);
        for (x, y) in a.accumulators().iter().zip(union.accumulators()) {
            for k in 0..3 {
                assert!((x[k] - y[k]).abs() <= 1e-12 * (1.0 + y[k].abs()));
            }
        }
        let p = Covariates::default();
        let before = a.estimate(10.0, 20.0, &p).unwrap();
        a.set_frozen(true);
        assert_eq!(a.learn(&b_data[0]), LearnOutcome::Frozen);
        a.refresh();
        assert_eq!(a.estimate(10.0, 20.0, &p).unwrap(), before);
        assert_eq!((a.samples_learned(), a.samples_frozen_out()), (1200, 1));
        a.set_frozen(false);
        let mut bad = b_data[0];
        bad.error_px[0] = f64::NAN;
        assert_eq!(a.learn(&bad), LearnOutcome::Rejected);
        let other = OnlineGrnnConfig {
            max_grid_step_px: 16.0,
            ..config
        };
        assert_eq!(
            a.merge(&OnlineGrnn::new(other, 30.0).unwrap()),
            Err(OnlineConfigError::LayoutMismatch)
        );
    }

    #[test]
    fn far_queries_and_small_sigma_stay_finite_and_convex() {
        let config = OnlineGrnnConfig::new(Detector::default());
        let mut m = OnlineGrnn::new(config, 2.0).unwrap();
        let p = Covariates::default();
        assert!(m.estimate(0.0, 0.0, &p).is_none());
        // Two samples in one corner; a query in the opposite corner is far beyond the kernel.
        for (x, v) in [(-250.0, 0.3), (-240.0, 0.1)] {
            m.learn(&Sample {
                x_meas_px: x,
                y_meas_px: -250.0,
                covariates: p,
                error_px: [v, -v],
            });
        }
        m.refresh();
        let far = m.estimate(250.0, 250.0, &p).unwrap();
        assert!(
            far[0].is_finite() && (0.1..=0.3).contains(&far[0]),
            "{far:?}"
        );
        assert!((far[0] - 0.1).abs() < 1e-9, "nearest centre wins: {far:?}");
        assert!(OnlineGrnn::new(
            OnlineGrnnConfig {
                max_grid_step_px: 0.0,
                ..config
            },
            2.0
        )
        .is_err());
    }

    #[test]
    fn rigid_free_gauge_is_blind_to_a_rigid_motion_in_the_data() {
        // The same smooth field learned twice, once with a rigid motion added to every sample
        // (what an attitude error common to the whole field looks like). In the rigid-free gauge
        // the two estimates agree and carry no rigid component; in the free gauge they differ by
        // that motion. Compared away from the edges, where a kernel average of a linear field is
        // biased inward (the GRNN's first-order edge bias, not a rigid motion).
        use crate::estimators::grnn::gauge::RigidMotion;
        use crate::estimators::grnn::online::rigid_component;
        let motion = RigidMotion {
            shift_px: [0.04, -0.03],
            roll_rad: 2e-4,
        };
        let config = OnlineGrnnConfig::new(Detector::default());
        let build = |gauge: Gauge, with_motion: bool| {
            let mut m = OnlineGrnn::new(config, 25.0).unwrap();
            m.set_gauge(gauge);
            for mut s in samples(6000, 11) {
                if with_motion {
                    let g = motion.at(s.x_meas_px, s.y_meas_px);
                    s.error_px = [s.error_px[0] + g[0], s.error_px[1] + g[1]];
                }
                m.learn(&s);
            }
            m.refresh();
            m
        };
        let p = Covariates::default();
        let (a, b) = (
            build(Gauge::RigidFree, false),
            build(Gauge::RigidFree, true),
        );
        let (fa, fb) = (build(Gauge::Free, false), build(Gauge::Free, true));
        let mut worst: f64 = 0.0;
        let mut worst_free: f64 = 0.0;
        for i in 0..=20 {
            for j in 0..=20 {
                let (x, y) = (-200.0 + 20.0 * i as f64, -200.0 + 20.0 * j as f64);
                let (ea, eb) = (a.estimate(x, y, &p).unwrap(), b.estimate(x, y, &p).unwrap());
                worst = worst.max((ea[0] - eb[0]).abs()).max((ea[1] - eb[1]).abs());
                let (ga, gb) = (
                    fa.estimate(x, y, &p).unwrap(),
                    fb.estimate(x, y, &p).unwrap(),
                );
                let g = motion.at(x, y);
                worst_free = worst_free
                    .max((gb[0] - ga[0] - g[0]).abs())
                    .max((gb[1] - ga[1] - g[1]).abs());
            }
        }
        // The motion reaches 0.1 px at the corners: agreement to 3% of it.
        assert!(worst < 3e-3, "rigid-free estimates differ by {worst} px");
        assert!(
            worst_free < 3e-3,
            "free gauge lost the motion: {worst_free} px"
        );
        for m in [&a, &b] {
            let r = rigid_component(m, &p, 8.0)
                .unwrap()
                .rms_over_square_px(256.0);
            assert!(r < 1e-3, "rigid component {r} px left");
        }
        let removed = b.gauge_removed();
        assert!((removed.roll_rad - a.gauge_removed().roll_rad - 2e-4).abs() < 1e-5);
    }

    #[test]
    fn local_linear_in_the_rigid_free_gauge_is_blind_to_a_rigid_motion_edge_to_edge() {
        // A plane fit reproduces a linear motion exactly, so unlike the GRNN the agreement holds
        // up to the detector edges.
        use crate::estimators::grnn::gauge::RigidMotion;
        let motion = RigidMotion {
            shift_px: [0.04, -0.03],
            roll_rad: 2e-4,
        };
        let build = |with_motion: bool| {
            let data: Vec<Sample> = samples(6000, 11)
                .into_iter()
                .map(|mut s| {
                    if with_motion {
                        let g = motion.at(s.x_meas_px, s.y_meas_px);
                        s.error_px = [s.error_px[0] + g[0], s.error_px[1] + g[1]];
                    }
                    s
                })
                .collect();
            let config = OnlineGrnnConfig::new(Detector::default());
            let mut m = OnlineGrnn::new(config, 25.0).unwrap();
            m.set_estimator(LiveEstimator::LocalLinear);
            m.set_gauge(Gauge::RigidFree);
            data.iter().for_each(|s| {
                m.learn(s);
            });
            m.refresh();
            m
        };
        let (a, b) = (build(false), build(true));
        let p = Covariates::default();
        let mut worst: f64 = 0.0;
        for i in 0..=25 {
            for j in 0..=25 {
                let (x, y) = (-250.0 + 20.0 * i as f64, -250.0 + 20.0 * j as f64);
                let (ea, eb) = (a.estimate(x, y, &p).unwrap(), b.estimate(x, y, &p).unwrap());
                worst = worst.max((ea[0] - eb[0]).abs()).max((ea[1] - eb[1]).abs());
            }
        }
        // Exact but for the slope ridge of local_linear.rs, which shrinks a slope by under 0.1%
        // at the corners (measured 2.3e-6 px of this 0.05 px motion).
        assert!(
            worst < 1e-5,
            "rigid-free local-linear estimates differ by {worst} px"
        );
        let removed = b.gauge_removed().roll_rad - a.gauge_removed().roll_rad;
        assert!((removed - 2e-4).abs() < 1e-8, "{removed}");
    }

    /// RMS over both axes of `estimate - truth` at points `step` px apart in the square
    /// `[lo, hi]^2`.
    fn rms_against_truth(
        m: &OnlineGrnn,
        truth: &dyn crate::measurement::distortion::DistortionField,
        lo: f64,
        hi: f64,
    ) -> f64 {
        let p = Covariates::default();
        let (mut sum, mut count) = (0.0, 0);
        let n = 20;
        for i in 0..=n {
            for j in 0..=n {
                let x = lo + (hi - lo) * i as f64 / n as f64;
                let y = lo + (hi - lo) * j as f64 / n as f64;
                let (e, t) = (m.estimate(x, y, &p).unwrap(), truth.offset_px(x, y, &p));
                sum += (e[0] - t[0]).powi(2) + (e[1] - t[1]).powi(2);
                count += 2;
            }
        }
        (sum / count as f64).sqrt()
    }

    /// Samples of the paper shape (0.1 px) with 0.05 px noise, none in the square
    /// `x, y > corner_px` except `in_corner` of them.
    fn field_samples(
        shape: crate::measurement::distortion::Shape,
        n: usize,
        corner_px: f64,
        in_corner: usize,
        seed: u64,
    ) -> Vec<Sample> {
        use crate::measurement::distortion::{DistortionField, ShapeField};
        let field = ShapeField::new(shape, &Detector::default(), 0.1);
        let mut rng = SimRng::new(seed);
        let p = Covariates::default();
        let mut out = Vec::new();
        let mut corner = 0;
        while out.len() < n {
            let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
            if x > corner_px && y > corner_px {
                if corner == in_corner {
                    continue;
                }
                corner += 1;
            }
            let f = field.offset_px(x, y, &p);
            out.push(Sample {
                x_meas_px: x,
                y_meas_px: y,
                covariates: p,
                error_px: [f[0] + 0.05 * rng.normal(), f[1] + 0.05 * rng.normal()],
            });
        }
        out
    }

    #[test]
    fn empirical_bayes_scale_is_the_known_noise_over_the_known_signal_variance() {
        // Samples of a smooth field with Gaussian noise of known variance: n0 = s^2 / tau^2,
        // tau^2 the field's mean square over the detector (target zero) or the mean square of
        // its difference from a prior that is 80% of it.
        use crate::measurement::distortion::{DistortionField, Shape, ShapeField};
        let field = ShapeField::new(Shape::Paper, &Detector::default(), 0.1);
        let p = Covariates::default();
        let noise = 0.05;
        let mut rng = SimRng::new(3);
        let mut m = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 10.0).unwrap();
        for _ in 0..200_000 {
            let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
            let f = field.offset_px(x, y, &p);
            m.learn(&Sample {
                x_meas_px: x,
                y_meas_px: y,
                covariates: p,
                error_px: [f[0] + noise * rng.normal(), f[1] + noise * rng.normal()],
            });
        }
        m.refresh();
        assert_eq!(m.shrink_auto_n0(), 0.0, "off by default");
        let mean_square = |scale: f64| {
            let (mut s, mut n) = (0.0, 0.0);
            for i in 0..=64 {
                for j in 0..=64 {
                    let (x, y) = (-256.0 + 8.0 * i as f64, -256.0 + 8.0 * j as f64);
                    let f = field.offset_px(x, y, &p);
                    s += (scale * f[0]).powi(2) + (scale * f[1]).powi(2);
                    n += 2.0;
                }
            }
            s / n
        };
        m.set_shrink_auto(true);
        let want = noise * noise / mean_square(1.0);
        let got = m.shrink_auto_n0();
        assert!(
            (got / want - 1.0).abs() < 0.05,
            "toward zero: {got} vs {want}"
        );
        m.set_shrink_target(Some(&|x, y| field.offset_px(x, y, &p).map(|v| 0.8 * v)));
        let want = noise * noise / mean_square(0.2);
        let got = m.shrink_auto_n0();
        assert!(
            (got / want - 1.0).abs() < 0.1,
            "toward the prior: {got} vs {want}"
        );
        // The lattice GP is not shrunk (its posterior mean reverts to its own mean).
        m.set_shrink_target(None);
        m.set_estimator(LiveEstimator::LatticeGp);
        m.refresh();
        if m.lattice_estimator() == LiveEstimator::LatticeGp {
            let mut off = m.clone();
            off.set_shrink_auto(false);
            assert_eq!(m.estimate(10.0, 20.0, &p), off.estimate(10.0, 20.0, &p));
        }
    }

    #[test]
    fn under_the_lattice_gp_the_fallback_beyond_its_reach_is_shrunk_to_the_prior() {
        use crate::measurement::distortion::{DistortionField, Shape, ShapeField};
        let field = ShapeField::new(Shape::Radial, &Detector::default(), 0.1);
        let p = Covariates::default();
        let mut rng = SimRng::new(4);
        let mut m = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), 10.0).unwrap();
        // Data on the left half only: the right edge is out of every kernel's reach.
        for _ in 0..100_000 {
            let (x, y) = (rng.uniform_in(-256.0, -20.0), rng.uniform_in(-256.0, 256.0));
            let f = field.offset_px(x, y, &p);
            m.learn(&Sample {
                x_meas_px: x,
                y_meas_px: y,
                covariates: p,
                error_px: [f[0] + 0.05 * rng.normal(), f[1] + 0.05 * rng.normal()],
            });
        }
        let prior = |x: f64, y: f64| field.offset_px(x, y, &p).map(|v| 0.8 * v);
        m.set_shrink_target(Some(&prior));
        m.set_shrink_auto(true);
        m.set_estimator(LiveEstimator::LatticeGp);
        m.set_gp_hyper(Some(LatticeGpHyper {
            length_px: 20.0,
            signal_var_px2: [2e-3; 2],
            noise_var_px2: [2.5e-3; 2],
        }));
        m.refresh();
        assert_eq!(m.lattice_estimator(), LiveEstimator::LatticeGp);
        assert!(m.shrink_auto_n0() > 0.0);
        // A lattice node, where the shrinkage target (the prior sampled at the nodes) is exact.
        let (far_x, far_y) = (248.0, 16.0);
        assert_eq!(
            m.gp_estimate(far_x, far_y, &p),
            None,
            "beyond the GP's reach"
        );
        // There the GRNN's slow path answers, and with no mass in reach it is shrunk all the
        // way to the prior.
        let e = m.estimate(far_x, far_y, &p).unwrap();
        let t = prior(far_x, far_y);
        assert!(
            (e[0] - t[0]).abs() < 1e-9 && (e[1] - t[1]).abs() < 1e-9,
            "{e:?} vs {t:?}"
        );
        // Among the data the GP's own mean serves, unshrunk.
        let mut off = m.clone();
        off.set_shrink_auto(false);
        assert_eq!(m.estimate(-100.0, 20.0, &p), off.estimate(-100.0, 20.0, &p));
    }

    #[test]
    fn shrinkage_goes_to_the_prior_deep_in_an_empty_corner_and_leaves_dense_data_alone() {
        use crate::measurement::distortion::{Shape, ShapeField};
        let sigma = 15.0;
        let p = Covariates::default();
        let prior = |x: f64, y: f64| [0.02 + 1e-4 * x, -0.01 + 5e-5 * y];
        let sparse = field_samples(Shape::Radial, 4000, 100.0, 0, 5);
        let build = |target: bool, estimator: LiveEstimator, grnn: bool| {
            let mut m = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), sigma).unwrap();
            m.set_estimator(estimator);
            m.set_shrink_n_eff(1.0);
            m.set_shrink_grnn(grnn);
            if target {
                m.set_shrink_target(Some(&|x, y| prior(x, y)));
            }
            sparse.iter().for_each(|s| {
                m.learn(s);
            });
            m.refresh();
            m
        };
        // Deep in the empty corner (130 px from the nearest sample, 8.7 sigma) the kernel mass
        // in reach is ~exp(-38) of a sample: nothing. The estimate is then the prior's value
        // there (or zero without a prior).
        let (x, y) = (230.0, 235.0);
        let to_prior = build(true, LiveEstimator::LocalLinear, false);
        let want = prior(x, y);
        let got = to_prior.estimate(x, y, &p).unwrap();
        assert!(
            (got[0] - want[0]).abs() < 1e-4 && (got[1] - want[1]).abs() < 1e-4,
            "{got:?}"
        );
        let to_zero = build(false, LiveEstimator::LocalLinear, false);
        assert!(to_zero
            .estimate(x, y, &p)
            .unwrap()
            .iter()
            .all(|v| v.abs() < 1e-4));
        // The GRNN is left alone unless asked: its estimate there is the flat extrapolation of
        // the corner's edge, equal with and without a shrinkage scale.
        let grnn = build(true, LiveEstimator::Grnn, false);
        let mut plain = grnn.clone();
        plain.set_shrink_n_eff(0.0);
        assert_eq!(grnn.estimate(x, y, &p), plain.estimate(x, y, &p));
        let shrunk = build(true, LiveEstimator::Grnn, true);
        let g = shrunk.estimate(x, y, &p).unwrap();
        assert!((g[0] - want[0]).abs() < 1e-4 && (g[1] - want[1]).abs() < 1e-4);
        // Where the data are dense (about 21 samples of kernel mass in reach) the factor is
        // 1 - 1 / 42^2: the estimate moves by less than 1e-4 px.
        let truth = ShapeField::new(Shape::Radial, &Detector::default(), 0.1);
        let inside = to_prior.estimate(-50.0, 20.0, &p).unwrap();
        let mut off = to_prior.clone();
        off.set_shrink_n_eff(0.0);
        let raw = off.estimate(-50.0, 20.0, &p).unwrap();
        for k in 0..2 {
            assert!((inside[k] - raw[k]).abs() < 1e-4, "{inside:?} vs {raw:?}");
        }
        assert!(rms_against_truth(&to_prior, &truth, -200.0, 0.0) < 0.01);
    }

    #[test]
    fn uncertainty_counts_the_samples_in_reach_and_their_spread() {
        // Constant outputs with known noise on a uniform cloud: n_eff matches the kernel's
        // effective count of a uniform density, (density 4 pi sigma^2), and se = noise / sqrt(n_eff).
        let mut rng = SimRng::new(3);
        let sigma = 20.0;
        let mut m = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), sigma).unwrap();
        let n = 40_000;
        for _ in 0..n {
            m.learn(&Sample {
                x_meas_px: rng.uniform_in(-256.0, 256.0),
                y_meas_px: rng.uniform_in(-256.0, 256.0),
                covariates: Covariates::default(),
                error_px: [0.1 + 0.05 * rng.normal(), -0.02 + 0.01 * rng.normal()],
            });
        }
        m.refresh();
        let p = Covariates::default();
        let u = m.uncertainty(3.0, -7.0, &p).unwrap();
        let want = n as f64 / (512.0 * 512.0) * 4.0 * std::f64::consts::PI * sigma * sigma;
        assert!((u.n_eff / want - 1.0).abs() < 0.1, "{} vs {want}", u.n_eff);
        for (se, noise) in u.se_px.iter().zip([0.05, 0.01]) {
            let want = noise / u.n_eff.sqrt();
            assert!((se / want - 1.0).abs() < 0.1, "{se} vs {want}");
        }
        // Far from every sample there is nothing in reach; before learning, nothing at all.
        let empty = OnlineGrnn::new(OnlineGrnnConfig::new(Detector::default()), sigma).unwrap();
        assert!(empty.uncertainty(0.0, 0.0, &p).is_none());
    }

    #[test]
    fn covariate_axes_separate_conditions() {
        // Two thermal states with opposite distortion: the model must tell them apart.
        let mut config = OnlineGrnnConfig::new(Detector::default());
        config.scale = InputScale::DEFAULT;
        config.covariate_axes[1] = CovariateAxis {
            min: 0.0,
            max: 30.0,
            nodes: 4,
        };
        let mut m = OnlineGrnn::new(config, 30.0).unwrap();
        let mut rng = SimRng::new(9);
        for _ in 0..4000 {
            let hot = rng.chance(0.5);
            let p = Covariates {
                ccd_temp_c: if hot { 30.0 } else { 0.0 },
                ..Covariates::default()
            };
            m.learn(&Sample {
                x_meas_px: rng.uniform_in(-256.0, 256.0),
                y_meas_px: rng.uniform_in(-256.0, 256.0),
                covariates: p,
                error_px: [if hot { 0.05 } else { -0.05 }, 0.0],
            });
        }
        m.refresh();
        let at = |t: f64| {
            m.estimate(
                5.0,
                5.0,
                &Covariates {
                    ccd_temp_c: t,
                    ..Covariates::default()
                },
            )
            .unwrap()[0]
        };
        assert!((at(30.0) - 0.05).abs() < 1e-3 && (at(0.0) + 0.05).abs() < 1e-3);
        assert!(at(15.0).abs() < 0.01);
    }
}
