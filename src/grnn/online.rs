//! The bounded online GRNN for the live daemon: Specht's clustered form (Specht 1991, section
//! on clustering) with the cluster centres on a fixed grid.
//!
//! Each centre `c_i` holds accumulators `A_i = sum Y` (both axes) and `B_i = sum 1` of the
//! samples assigned to it, and the estimate is `sum A_i K(X - c_i) / sum B_i K(X - c_i)` with
//! the Gaussian kernel of eq 21. Centres lie on a regular grid over the focal plane (and, when
//! enabled, on coarse nodes along each covariate). A sample is shared between its neighbouring
//! centres with linear (bilinear) weights, which keeps the binning error second order in the
//! grid step instead of first.
//!
//! Costs do not grow with the number of samples learned:
//! - learning is O(1): 4 accumulator updates (times 2 per enabled covariate axis);
//! - [`OnlineGrnn::refresh`] convolves the accumulators with the kernel once, separably, into a
//!   lattice of numerator and denominator sums at the grid nodes (cost grid^2 x kernel width);
//! - an estimate interpolates that lattice bilinearly. Bilinear weights are non-negative, so the
//!   estimate stays a convex combination of the learned outputs, as eq 20-21 is.
//!
//! The estimate reflects the samples learned up to the last refresh; the daemon refreshes on a
//! schedule (every so many samples), and [`OnlineGrnn::pending_samples`] says how stale it is.
//! Two models with the same layout merge by adding accumulators: the result equals one model
//! that learned both sample sets.

use super::fastexp::exp_nonpositive;
use super::gauge::{project_lattice, Gauge, RigidMotion};
use super::{ErrorEstimator, InputScale, Sample};
use crate::detector::Detector;
use crate::distortion::Covariates;
use thiserror::Error;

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
}

impl OnlineGrnnConfig {
    /// The default layout: an 8 px grid over the detector, covariates off.
    pub fn new(detector: Detector) -> Self {
        Self {
            detector,
            max_grid_step_px: 8.0,
            scale: InputScale::POSITION_ONLY,
            covariate_axes: [CovariateAxis::OFF; 3],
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
        2 * bins * g * g * std::mem::size_of::<[f64; 3]>()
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
        let bytes = self.memory_bytes();
        if bytes > MAX_MODEL_BYTES {
            return Err(OnlineConfigError::TooLarge(bytes));
        }
        Ok(())
    }
}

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

/// The bounded online GRNN.
#[derive(Debug, Clone)]
pub struct OnlineGrnn {
    config: OnlineGrnnConfig,
    side: usize,
    origin_px: f64,
    step_px: f64,
    bins: usize,
    /// `[A1, A2, B]` per centre: index `bin * side^2 + iy * side + ix`.
    accumulators: Vec<[f64; 3]>,
    samples_learned: u64,
    samples_frozen_out: u64,
    samples_rejected: u64,
    frozen: bool,
    sigma_px: f64,
    /// Kernel sums at the nodes for `lattice_sigma_px`, same indexing as `accumulators`.
    lattice: Vec<[f64; 3]>,
    lattice_sigma_px: f64,
    learned_at_refresh: u64,
    /// Whether the lattice was built from any data (learned samples or a prior).
    lattice_has_data: bool,
    /// Which rigid component the estimate keeps (section 3.2; [`super::gauge`]).
    gauge: Gauge,
    /// Per covariate bin, the rigid motion the last refresh removed (zero when free).
    gauge_removed: Vec<RigidMotion>,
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
            accumulators: vec![[0.0; 3]; bins * side * side],
            samples_learned: 0,
            samples_frozen_out: 0,
            samples_rejected: 0,
            frozen: false,
            sigma_px,
            lattice: vec![[0.0; 3]; bins * side * side],
            lattice_sigma_px: sigma_px,
            learned_at_refresh: 0,
            lattice_has_data: false,
            gauge: Gauge::Free,
            gauge_removed: vec![RigidMotion::default(); bins],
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

    /// Bytes held by the model's storage.
    pub fn memory_bytes(&self) -> usize {
        (self.accumulators.capacity() + self.lattice.capacity()) * std::mem::size_of::<[f64; 3]>()
    }

    /// The accumulators `[A1, A2, B]`, for checkpoints.
    pub fn accumulators(&self) -> &[[f64; 3]] {
        &self.accumulators
    }

    /// Rebuild a model from checkpointed state; `None` if the accumulator count does not fit.
    pub fn from_parts(
        config: OnlineGrnnConfig,
        sigma_px: f64,
        accumulators: Vec<[f64; 3]>,
        samples_learned: u64,
        frozen: bool,
    ) -> Result<Option<Self>, OnlineConfigError> {
        let mut model = Self::new(config, sigma_px)?;
        if accumulators.len() != model.accumulators.len()
            || accumulators.iter().flatten().any(|v| !v.is_finite())
        {
            return Ok(None);
        }
        model.accumulators = accumulators;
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
        self.splat(sample, 1.0);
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
        self.splat(sample, weight);
    }

    /// Share `weight` of a sample between its neighbouring centres (bilinear in position, linear
    /// along each enabled covariate axis) and add it to their accumulators.
    fn splat(&mut self, sample: &Sample, weight: f64) {
        let (ix, tx) = self.spatial_locate(sample.x_meas_px);
        let (iy, ty) = self.spatial_locate(sample.y_meas_px);
        let (corners, count) = self.covariate_corners(&sample.covariates);
        let area = self.side * self.side;
        let [y1, y2] = sample.error_px;
        for &(bin, wc) in &corners[..count] {
            let base = bin * area + iy * self.side + ix;
            for (offset, w) in [
                (0, (1.0 - tx) * (1.0 - ty)),
                (1, tx * (1.0 - ty)),
                (self.side, (1.0 - tx) * ty),
                (self.side + 1, tx * ty),
            ] {
                let w = w * wc * weight;
                let acc = &mut self.accumulators[base + offset];
                acc[0] += w * y1;
                acc[1] += w * y2;
                acc[2] += w;
            }
        }
    }

    /// Add another model's accumulators to this one (same layout required).
    pub fn merge(&mut self, other: &OnlineGrnn) -> Result<(), OnlineConfigError> {
        if self.config != other.config {
            return Err(OnlineConfigError::LayoutMismatch);
        }
        for (a, b) in self.accumulators.iter_mut().zip(&other.accumulators) {
            for k in 0..3 {
                a[k] += b[k];
            }
        }
        self.samples_learned = self.samples_learned.saturating_add(other.samples_learned);
        self.refresh();
        Ok(())
    }

    /// Rebuild the lattice of kernel sums from the accumulators at the current sigma: a separable
    /// Gaussian convolution along x, then along y, for every covariate bin.
    pub fn refresh(&mut self) {
        let side = self.side;
        let sigma = self.sigma_px.max(1e-9);
        let reach = ((2.0 * KERNEL_CUTOFF_EXPONENT).sqrt() * sigma / self.step_px).ceil() as usize;
        let width = reach.min(side - 1);
        let taps: Vec<f64> = (0..=width)
            .map(|d| {
                let dist = d as f64 * self.step_px;
                exp_nonpositive(-dist * dist / (2.0 * sigma * sigma))
            })
            .collect();
        let area = side * side;
        let mut along_x = vec![[0.0; 3]; area];
        for bin in 0..self.bins {
            let acc = &self.accumulators[bin * area..(bin + 1) * area];
            for iy in 0..side {
                let row = &acc[iy * side..(iy + 1) * side];
                for qx in 0..side {
                    let lo = qx.saturating_sub(width);
                    let hi = (qx + width).min(side - 1);
                    let mut s = [0.0; 3];
                    for (ix, a) in row.iter().enumerate().take(hi + 1).skip(lo) {
                        let w = taps[ix.abs_diff(qx)];
                        s[0] += w * a[0];
                        s[1] += w * a[1];
                        s[2] += w * a[2];
                    }
                    along_x[iy * side + qx] = s;
                }
            }
            let out = &mut self.lattice[bin * area..(bin + 1) * area];
            for qy in 0..side {
                let lo = qy.saturating_sub(width);
                let hi = (qy + width).min(side - 1);
                for qx in 0..side {
                    let mut s = [0.0; 3];
                    for iy in lo..=hi {
                        let w = taps[iy.abs_diff(qy)];
                        let a = along_x[iy * side + qx];
                        s[0] += w * a[0];
                        s[1] += w * a[1];
                        s[2] += w * a[2];
                    }
                    out[qy * side + qx] = s;
                }
            }
            self.gauge_removed[bin] = match self.gauge {
                Gauge::Free => RigidMotion::default(),
                // The Shuster-Lopes constraint (section 3.2): the map carries no rotation.
                Gauge::RigidFree => {
                    project_lattice(out, side, self.origin_px, self.step_px, TINY_DENOMINATOR)
                        .unwrap_or_default()
                }
            };
        }
        self.lattice_sigma_px = sigma;
        self.learned_at_refresh = self.samples_learned;
        self.lattice_has_data = self.accumulators.iter().any(|a| a[2] > 0.0);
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

    /// Interpolated lattice sums at a query.
    fn lattice_sums(&self, x_px: f64, y_px: f64, p: &Covariates) -> [f64; 3] {
        let (ix, tx) = self.spatial_locate(x_px);
        let (iy, ty) = self.spatial_locate(y_px);
        let side = self.side;
        let area = side * side;
        let mut total = [0.0; 3];
        for bin in 0..self.bins {
            let wc = if self.bins == 1 {
                1.0
            } else {
                self.covariate_weight(bin, p, self.lattice_sigma_px)
            };
            let base = bin * area + iy * side + ix;
            let l = &self.lattice;
            for k in 0..3 {
                let v = (1.0 - ty) * ((1.0 - tx) * l[base][k] + tx * l[base + 1][k])
                    + ty * ((1.0 - tx) * l[base + side][k] + tx * l[base + side + 1][k]);
                total[k] += wc * v;
            }
        }
        total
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
        let occupied = || (0..self.accumulators.len()).filter(|&k| self.accumulators[k][2] > 0.0);
        let d2_min = occupied().map(node_distance).fold(f64::INFINITY, f64::min);
        if !d2_min.is_finite() {
            return None;
        }
        let mut sums = [0.0; 3];
        for k in occupied() {
            let w = exp_nonpositive(-(node_distance(k) - d2_min) / (2.0 * sigma * sigma));
            let a = self.accumulators[k];
            // The same gauge as the lattice: each bin's removed rigid motion, weighted by count.
            let g = self.gauge_removed[k / area].at(x_px, y_px);
            sums[0] += w * (a[0] - a[2] * g[0]);
            sums[1] += w * (a[1] - a[2] * g[1]);
            sums[2] += w * a[2];
        }
        Some([sums[0] / sums[2], sums[1] / sums[2]])
    }
}

impl ErrorEstimator for OnlineGrnn {
    fn estimate(&self, x_meas_px: f64, y_meas_px: f64, p: &Covariates) -> Option<[f64; 2]> {
        if !self.lattice_has_data || !x_meas_px.is_finite() || !y_meas_px.is_finite() {
            return None;
        }
        let [n1, n2, d] = self.lattice_sums(x_meas_px, y_meas_px, p);
        if d > TINY_DENOMINATOR {
            Some([n1 / d, n2 / d])
        } else {
            self.direct_estimate(x_meas_px, y_meas_px, p)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grnn::exact::ExactGrnn;
    use crate::rng::SimRng;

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
        use crate::grnn::gauge::{rigid_component, RigidMotion};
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
