//! The exact GRNN, eq 20-21: every sample kept; the reference every faster model is checked
//! against.
//!
//! `Y_hat(X) = sum_i gamma_i(X) Y^i` with `gamma_i = exp(-|X - X^i|^2 / 2 sigma^2) / sum(...)`.
//! Exponents are shifted by the smallest squared distance before `exp`, which leaves eq 21
//! unchanged but keeps the largest weight at 1: a query far from every sample (or a tiny sigma)
//! returns the nearest samples' value instead of 0/0. The sums are computed with SIMD on x86_64
//! CPUs that have AVX-512 or AVX2 with FMA, chosen at run time (portable code elsewhere).

use crate::estimators::grnn::fastexp::exp_nonpositive;
use crate::estimators::interface::ErrorEstimator;
use crate::estimators::interface::InputScale;
use crate::estimators::interface::Sample;
use crate::measurement::covariates::Covariates;

/// Lanes of the hand-unrolled loops; 8 `f64` fill one AVX-512 or two AVX2 registers.
pub(crate) const LANES: usize = 8;

/// Sample columns (structure of arrays) in scaled input space.
#[derive(Debug, Clone, Default)]
pub(crate) struct Columns {
    /// `x'`, `y'`, then the scaled covariates `s1 p1, s2 p2, s3 p3` (eq 16, 22).
    pub(crate) inputs: [Vec<f64>; 5],
    /// `Y1`, `Y2` (eq 25-26).
    pub(crate) outputs: [Vec<f64>; 2],
}

impl Columns {
    pub(crate) fn len(&self) -> usize {
        self.outputs[0].len()
    }

    fn push(&mut self, input: [f64; 5], output: [f64; 2]) {
        for (column, value) in self.inputs.iter_mut().zip(input) {
            column.push(value);
        }
        for (column, value) in self.outputs.iter_mut().zip(output) {
            column.push(value);
        }
    }
}

/// The exact GRNN of eq 20-21 with a vector output (eq 25-26).
#[derive(Debug, Clone)]
pub struct ExactGrnn {
    scale: InputScale,
    sigma_px: f64,
    columns: Columns,
}

impl ExactGrnn {
    /// An empty model; `sigma_px` is the kernel width in scaled input space (eq 16).
    pub fn new(scale: InputScale, sigma_px: f64) -> Self {
        Self {
            scale,
            sigma_px,
            columns: Columns::default(),
        }
    }

    /// A model holding every sample given.
    pub fn from_samples(samples: &[Sample], scale: InputScale, sigma_px: f64) -> Self {
        let mut model = Self::new(scale, sigma_px);
        for s in samples {
            model.learn(s);
        }
        model
    }

    /// Keep one more sample (O(1); prediction cost grows with every sample).
    pub fn learn(&mut self, sample: &Sample) {
        let input = self.scaled_input(sample.x_meas_px, sample.y_meas_px, &sample.covariates);
        self.columns.push(input, sample.error_px);
    }

    /// Number of samples held.
    pub fn len(&self) -> usize {
        self.columns.len()
    }

    /// Whether no sample is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The kernel width (px).
    pub fn sigma_px(&self) -> f64 {
        self.sigma_px
    }

    /// Change the kernel width (px).
    pub fn set_sigma_px(&mut self, sigma_px: f64) {
        self.sigma_px = sigma_px;
    }

    /// The covariate scales.
    pub fn scale(&self) -> InputScale {
        self.scale
    }

    pub(crate) fn columns(&self) -> &Columns {
        &self.columns
    }

    fn scaled_input(&self, x_px: f64, y_px: f64, p: &Covariates) -> [f64; 5] {
        let c = self.scale.scaled_covariates(p);
        [x_px, y_px, c[0], c[1], c[2]]
    }

    /// `E[Y | X]` at the given sigma (eq 20-21), `None` when the model is empty.
    pub fn estimate_with_sigma(
        &self,
        x_meas_px: f64,
        y_meas_px: f64,
        p: &Covariates,
        sigma_px: f64,
    ) -> Option<[f64; 2]> {
        if self.is_empty() {
            return None;
        }
        let query = self.scaled_input(x_meas_px, y_meas_px, p);
        let inv_two_sigma_sq = 1.0 / (2.0 * sigma_px * sigma_px);
        let [num1, num2, den] = if self.scale.uses_covariates() {
            weighted_sums::<5>(&self.columns, &query, inv_two_sigma_sq)
        } else {
            weighted_sums::<2>(&self.columns, &query, inv_two_sigma_sq)
        };
        // den >= 1 (the nearest sample has weight exp(0)) unless the query is so far out that
        // squared distances overflow; such a query has no meaningful estimate.
        let estimate = [num1 / den, num2 / den];
        estimate.iter().all(|v| v.is_finite()).then_some(estimate)
    }
}

impl ErrorEstimator for ExactGrnn {
    fn estimate(&self, x_meas_px: f64, y_meas_px: f64, p: &Covariates) -> Option<[f64; 2]> {
        self.estimate_with_sigma(x_meas_px, y_meas_px, p, self.sigma_px)
    }
}

/// `[sum w Y1, sum w Y2, sum w]` with `w_i = exp(-(d_i^2 - d_min^2) / 2 sigma^2)` over the first
/// `D` input dimensions.
fn weighted_sums<const D: usize>(
    cols: &Columns,
    query: &[f64; 5],
    inv_two_sigma_sq: f64,
) -> [f64; 3] {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the features the function is compiled for.
            return unsafe { weighted_sums_avx512::<D>(cols, query, inv_two_sigma_sq) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features the function is compiled for.
            return unsafe { weighted_sums_avx2::<D>(cols, query, inv_two_sigma_sq) };
        }
    }
    weighted_sums_portable::<D>(cols, query, inv_two_sigma_sq)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn weighted_sums_avx512<const D: usize>(
    cols: &Columns,
    query: &[f64; 5],
    inv_two_sigma_sq: f64,
) -> [f64; 3] {
    weighted_sums_portable::<D>(cols, query, inv_two_sigma_sq)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn weighted_sums_avx2<const D: usize>(
    cols: &Columns,
    query: &[f64; 5],
    inv_two_sigma_sq: f64,
) -> [f64; 3] {
    weighted_sums_portable::<D>(cols, query, inv_two_sigma_sq)
}

/// The `LANES` values of a column starting at `base`, as an array (one bounds check).
#[inline(always)]
pub(crate) fn lanes(column: &[f64], base: usize) -> [f64; LANES] {
    let mut out = [0.0; LANES];
    out.copy_from_slice(&column[base..base + LANES]);
    out
}

/// Squared distances from `query` to the `LANES` samples starting at `base`.
#[inline(always)]
fn block_distances<const D: usize>(cols: &Columns, query: &[f64; 5], base: usize) -> [f64; LANES] {
    let mut d2 = [0.0; LANES];
    for (dim, q) in query.iter().enumerate().take(D) {
        let c = lanes(&cols.inputs[dim], base);
        for lane in 0..LANES {
            let diff = q - c[lane];
            d2[lane] += diff * diff;
        }
    }
    d2
}

#[inline(always)]
fn single_distance<const D: usize>(cols: &Columns, query: &[f64; 5], i: usize) -> f64 {
    (0..D)
        .map(|dim| (query[dim] - cols.inputs[dim][i]).powi(2))
        .sum()
}

#[inline(always)]
fn weighted_sums_portable<const D: usize>(
    cols: &Columns,
    query: &[f64; 5],
    inv_two_sigma_sq: f64,
) -> [f64; 3] {
    let n = cols.len();
    let full = n - n % LANES;
    // Pass 1: the smallest squared distance, for the exponent shift.
    let mut lane_min = [f64::INFINITY; LANES];
    for base in (0..full).step_by(LANES) {
        let d2 = block_distances::<D>(cols, query, base);
        for lane in 0..LANES {
            lane_min[lane] = if d2[lane] < lane_min[lane] {
                d2[lane]
            } else {
                lane_min[lane]
            };
        }
    }
    let mut d2_min = lane_min.iter().copied().fold(f64::INFINITY, f64::min);
    for i in full..n {
        d2_min = d2_min.min(single_distance::<D>(cols, query, i));
    }
    // Pass 2: shifted weights and the weighted sums of eq 20-21.
    let (mut s1, mut s2, mut sw) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
    for base in (0..full).step_by(LANES) {
        let d2 = block_distances::<D>(cols, query, base);
        let (y1, y2) = (lanes(&cols.outputs[0], base), lanes(&cols.outputs[1], base));
        for lane in 0..LANES {
            let w = exp_nonpositive(-(d2[lane] - d2_min) * inv_two_sigma_sq);
            s1[lane] += w * y1[lane];
            s2[lane] += w * y2[lane];
            sw[lane] += w;
        }
    }
    let mut out = [
        s1.iter().sum::<f64>(),
        s2.iter().sum::<f64>(),
        sw.iter().sum::<f64>(),
    ];
    for i in full..n {
        let w =
            exp_nonpositive(-(single_distance::<D>(cols, query, i) - d2_min) * inv_two_sigma_sq);
        out[0] += w * cols.outputs[0][i];
        out[1] += w * cols.outputs[1][i];
        out[2] += w;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::support::rng::SimRng;

    fn random_samples(n: usize, seed: u64, with_covariates: bool) -> Vec<Sample> {
        let mut rng = SimRng::new(seed);
        (0..n)
            .map(|_| {
                let covariates = if with_covariates {
                    Covariates {
                        b_v: rng.uniform_in(-0.3, 2.0),
                        ccd_temp_c: rng.uniform_in(-10.0, 30.0),
                        optics_temp_c: rng.uniform_in(0.0, 25.0),
                    }
                } else {
                    Covariates::default()
                };
                Sample {
                    x_meas_px: rng.uniform_in(-256.0, 256.0),
                    y_meas_px: rng.uniform_in(-256.0, 256.0),
                    covariates,
                    error_px: [rng.normal() * 0.1, rng.normal() * 0.1 + 0.05],
                }
            })
            .collect()
    }

    /// Eq 20-21 written out literally, with `std` exp and no shift (fine at moderate sigma).
    fn brute_force(
        samples: &[Sample],
        scale: &InputScale,
        q: (f64, f64, Covariates),
        sigma: f64,
    ) -> [f64; 2] {
        let qc = scale.scaled_covariates(&q.2);
        let weights: Vec<f64> = samples
            .iter()
            .map(|s| {
                let c = scale.scaled_covariates(&s.covariates);
                let d2 = (q.0 - s.x_meas_px).powi(2)
                    + (q.1 - s.y_meas_px).powi(2)
                    + (0..3).map(|k| (qc[k] - c[k]).powi(2)).sum::<f64>();
                (-d2 / (2.0 * sigma * sigma)).exp()
            })
            .collect();
        let total: f64 = weights.iter().sum();
        let mut y = [0.0; 2];
        for (w, s) in weights.iter().zip(samples) {
            y[0] += w / total * s.error_px[0];
            y[1] += w / total * s.error_px[1];
        }
        y
    }

    #[test]
    fn equals_brute_force_eq_20_21() {
        for (with_cov, scale) in [
            (false, InputScale::POSITION_ONLY),
            (true, InputScale::DEFAULT),
        ] {
            let samples = random_samples(1003, 11, with_cov);
            let max_y = samples
                .iter()
                .flat_map(|s| s.error_px)
                .fold(0.0f64, |m, v| m.max(v.abs()));
            let model = ExactGrnn::from_samples(&samples, scale, 40.0);
            let mut rng = SimRng::new(5);
            for _ in 0..50 {
                let cov = Covariates {
                    b_v: rng.uniform_in(-0.3, 2.0),
                    ccd_temp_c: rng.uniform_in(-10.0, 30.0),
                    optics_temp_c: rng.uniform_in(0.0, 25.0),
                };
                let q = (
                    rng.uniform_in(-256.0, 256.0),
                    rng.uniform_in(-256.0, 256.0),
                    cov,
                );
                for sigma in [15.0, 40.0, 120.0] {
                    let want = brute_force(&samples, &scale, q, sigma);
                    let got = model.estimate_with_sigma(q.0, q.1, &q.2, sigma).unwrap();
                    for k in 0..2 {
                        assert!(
                            (got[k] - want[k]).abs() <= 1e-12 * max_y,
                            "{got:?} {want:?}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn convex_combination_and_sigma_limits() {
        let samples = random_samples(400, 3, false);
        let p = Covariates::default();
        let model = ExactGrnn::from_samples(&samples, InputScale::POSITION_ONLY, 30.0);
        let (lo, hi) = samples.iter().fold((f64::MAX, f64::MIN), |(lo, hi), s| {
            (lo.min(s.error_px[0]), hi.max(s.error_px[0]))
        });
        let mut rng = SimRng::new(8);
        for _ in 0..200 {
            let y = model
                .estimate(
                    rng.uniform_in(-400.0, 400.0),
                    rng.uniform_in(-400.0, 400.0),
                    &p,
                )
                .unwrap();
            assert!(y[0] >= lo && y[0] <= hi);
        }
        // sigma -> infinity: the sample mean.
        let mean = samples.iter().map(|s| s.error_px[1]).sum::<f64>() / samples.len() as f64;
        let wide = model.estimate_with_sigma(10.0, -20.0, &p, 1e7).unwrap();
        assert!((wide[1] - mean).abs() < 1e-9);
        // sigma -> 0: the nearest sample, even far outside the data, never NaN.
        for q in [(17.0, 5.0), (1e5, -1e5)] {
            let nearest = samples
                .iter()
                .min_by(|a, b| {
                    let da = (a.x_meas_px - q.0).powi(2) + (a.y_meas_px - q.1).powi(2);
                    let db = (b.x_meas_px - q.0).powi(2) + (b.y_meas_px - q.1).powi(2);
                    da.total_cmp(&db)
                })
                .unwrap();
            let tiny = model.estimate_with_sigma(q.0, q.1, &p, 1e-3).unwrap();
            assert_eq!(tiny, nearest.error_px);
        }
        assert!(ExactGrnn::new(InputScale::POSITION_ONLY, 1.0)
            .estimate(0.0, 0.0, &p)
            .is_none());
    }
}
