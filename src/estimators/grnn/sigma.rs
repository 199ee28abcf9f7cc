//! The smoothing parameter sigma (pixels): fixed, the schedule of eq 17-19, or chosen by
//! leave-one-out cross-validation.
//!
//! Leave-one-out is cheap for a kernel estimator: the prediction at sample `i` without sample
//! `i` is eq 20-21 with the `j = i` term left out of both sums, so no refit is needed. One pass
//! over all pairs serves every sigma of the grid at once: the sigmas are
//! `sigma_k = sigma_max / sqrt(m_k)` with `m = 1, 2, 3, 4, 6, 8, 12, ...`, so each kernel value is
//! a power of `e = exp(-d^2 / 2 sigma_max^2)`: `e^(m_k) = (e^(m_(k-2)))^2`. A pair costs one `exp`
//! and one multiply per sigma.

use crate::estimators::grnn::exact::{lanes, Columns, ExactGrnn, LANES};
use crate::estimators::grnn::fastexp::exp_nonpositive;

/// How the model's sigma is set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SigmaRule {
    /// A fixed sigma in pixels.
    Fixed(f64),
    /// Eq 17-19 in the form `sigma_n = sigma_0 (n / n_0)^(-1 / (d + q))`, with `d` the input
    /// dimension: shrinks as samples accumulate so the estimate stays consistent (eq 17-18).
    Schedule { sigma0_px: f64, n0: f64, q: f64 },
    /// Chosen from the data by leave-one-out cross-validation over a sigma grid.
    CrossValidated { min_px: f64, max_px: f64 },
}

impl SigmaRule {
    /// The default search range of `--sigma auto`: 4 px to 200 px.
    pub const AUTO: Self = Self::CrossValidated {
        min_px: 4.0,
        max_px: 200.0,
    };
}

/// Eq 19 as a schedule: `sigma_0 (n / n_0)^(-1/(d+q))`; `sigma_0` below `n_0` samples.
pub fn scheduled_sigma(sigma0_px: f64, n0: f64, q: f64, dimension: usize, n: u64) -> f64 {
    let n = n as f64;
    if n <= n0 || n0 <= 0.0 {
        return sigma0_px;
    }
    sigma0_px * (n / n0).powf(-1.0 / (dimension as f64 + q))
}

/// Most sigma values one cross-validation pass evaluates.
pub const MAX_GRID: usize = 40;

/// The sigma grid `sigma_max / sqrt(m)`, `m = 1, 2, 3, 4, 6, 8, ...`, from `max_px` down to the
/// first value at or below `min_px` (so the grid spans the whole range), largest first.
pub fn cv_grid(min_px: f64, max_px: f64) -> Vec<f64> {
    let mut grid = Vec::new();
    let mut multipliers: Vec<f64> = vec![1.0, 2.0, 3.0];
    while grid.len() < MAX_GRID {
        let k = grid.len();
        if k >= multipliers.len() {
            let m = 2.0 * multipliers[k - 2];
            multipliers.push(m);
        }
        let sigma = max_px / multipliers[k].sqrt();
        grid.push(sigma);
        if sigma <= min_px {
            break;
        }
    }
    grid
}

/// Leave-one-out score of one sigma.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CvPoint {
    pub sigma_px: f64,
    /// RMS over samples and both axes of `Y_i - Y_hat_(-i)(X_i)`, pixels.
    pub loo_rms_px: f64,
}

/// The outcome of a cross-validated sigma search.
#[derive(Debug, Clone, PartialEq)]
pub struct CvResult {
    /// Every sigma tried, largest first, with its score.
    pub curve: Vec<CvPoint>,
    /// The sigma with the lowest leave-one-out error.
    pub best: CvPoint,
}

/// Leave-one-out cross-validation of the exact GRNN over `cv_grid(min_px, max_px)`.
/// Returns `None` with fewer than 2 samples. Runs on all available cores.
pub fn cross_validate(model: &ExactGrnn, min_px: f64, max_px: f64) -> Option<CvResult> {
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    cross_validate_on(model, min_px, max_px, threads)
}

/// [`cross_validate`] on at most `threads` threads (the live daemon uses one, so a search
/// never takes the core its exposures need).
pub fn cross_validate_on(
    model: &ExactGrnn,
    min_px: f64,
    max_px: f64,
    threads: usize,
) -> Option<CvResult> {
    let LooSetup {
        cols,
        n,
        grid,
        dims,
    } = LooSetup::new(model, min_px, max_px, 2)?;
    let inv_two_sigma_max_sq = 1.0 / (2.0 * max_px * max_px);
    let k = grid.len();
    let padded = PaddedColumns::new(cols, dims);
    loo_search(n, &grid, threads, |rows| {
        loo_squared_errors(&padded, dims, inv_two_sigma_max_sq, k, rows)
    })
}

/// Each sample's own leave-one-out squared error of the exact GRNN at one sigma, summed over
/// both axes: `|Y_i - Y_hat_(-i)(X_i)|^2` (eq 20-21 without the `j = i` term), in the model's
/// sample order, on up to `threads` threads. Their mean over samples and axes is the square of
/// the [`cross_validate`] curve's point at `sigma_px`; one by one they let two estimators be
/// compared sample by sample on the same data (paired). `None` with fewer than 2 samples or a
/// sigma that is not positive.
pub fn loo_sample_errors(model: &ExactGrnn, sigma_px: f64, threads: usize) -> Option<Vec<f64>> {
    let LooSetup { cols, n, dims, .. } = LooSetup::new(model, sigma_px, sigma_px, 2)?;
    let padded = PaddedColumns::new(cols, dims);
    let inv = 1.0 / (2.0 * sigma_px * sigma_px);
    per_sample(n, threads, |i| {
        loo_squared_errors(&padded, dims, inv, 1, i..i + 1)[0]
    })
}

/// `error(i)` for every sample `i < n`, split across up to `threads` threads, in order.
pub(crate) fn per_sample(
    n: usize,
    threads: usize,
    error: impl Fn(usize) -> f64 + Sync,
) -> Option<Vec<f64>> {
    let threads = threads.clamp(1, n.max(1));
    let chunk = n.div_ceil(threads);
    let error = &error;
    let parts: Vec<Vec<f64>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let rows = (t * chunk)..((t + 1) * chunk).min(n);
                scope.spawn(move || rows.map(error).collect::<Vec<f64>>())
            })
            .collect();
        handles.into_iter().filter_map(|h| h.join().ok()).collect()
    });
    (parts.len() == threads).then(|| parts.concat())
}

/// What every leave-one-out search starts from: the samples, the sigma grid and the input
/// dimension (2, or 5 with covariates).
pub(crate) struct LooSetup<'a> {
    pub(crate) cols: &'a Columns,
    pub(crate) n: usize,
    pub(crate) grid: Vec<f64>,
    pub(crate) dims: usize,
}

impl<'a> LooSetup<'a> {
    /// `None` with fewer than `min_samples` samples or a range that is not `0 < min <= max`.
    pub(crate) fn new(
        model: &'a ExactGrnn,
        min_px: f64,
        max_px: f64,
        min_samples: usize,
    ) -> Option<Self> {
        let cols = model.columns();
        let n = cols.len();
        if n < min_samples || !(min_px > 0.0 && max_px >= min_px) {
            return None;
        }
        let dims = if model.scale().uses_covariates() {
            5
        } else {
            2
        };
        Some(Self {
            cols,
            n,
            grid: cv_grid(min_px, max_px),
            dims,
        })
    }
}

/// Run a leave-one-out kernel (`rows -> summed squared errors per sigma`) over all `n` rows split
/// across up to `threads` threads, and turn the totals into the curve and its best point.
pub(crate) fn loo_search(
    n: usize,
    grid: &[f64],
    threads: usize,
    kernel: impl Fn(std::ops::Range<usize>) -> Vec<f64> + Sync,
) -> Option<CvResult> {
    let threads = threads.clamp(1, n.max(1));
    let chunk = n.div_ceil(threads);
    let kernel = &kernel;
    let partial_sums: Vec<Vec<f64>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let rows = (t * chunk)..((t + 1) * chunk).min(n);
                scope.spawn(move || kernel(rows))
            })
            .collect();
        handles.into_iter().filter_map(|h| h.join().ok()).collect()
    });
    if partial_sums.len() != threads {
        return None;
    }
    let curve: Vec<CvPoint> = grid
        .iter()
        .enumerate()
        .map(|(k, &sigma_px)| {
            let total: f64 = partial_sums.iter().filter_map(|p| p.get(k)).sum();
            CvPoint {
                sigma_px,
                loo_rms_px: (total / (2 * n) as f64).sqrt(),
            }
        })
        .collect();
    let best = *curve
        .iter()
        .min_by(|a, b| a.loo_rms_px.total_cmp(&b.loo_rms_px))?;
    Some(CvResult { curve, best })
}

/// Powers below this are set to 0 before squaring, so no product is ever subnormal (slow).
const POWER_FLOOR: f64 = 1e-150;

/// Sum over `rows` of the squared leave-one-out errors (both axes) for each of the `k` sigmas.
fn loo_squared_errors(
    padded: &PaddedColumns,
    dims: usize,
    inv_two_sigma_max_sq: f64,
    k: usize,
    rows: std::ops::Range<usize>,
) -> Vec<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the features the function is compiled for.
            return unsafe {
                if dims == 2 {
                    loo_avx512::<2>(padded, inv_two_sigma_max_sq, k, rows)
                } else {
                    loo_avx512::<5>(padded, inv_two_sigma_max_sq, k, rows)
                }
            };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features the function is compiled for.
            return unsafe {
                if dims == 2 {
                    loo_avx2::<2>(padded, inv_two_sigma_max_sq, k, rows)
                } else {
                    loo_avx2::<5>(padded, inv_two_sigma_max_sq, k, rows)
                }
            };
        }
    }
    if dims == 2 {
        loo_portable::<2>(padded, inv_two_sigma_max_sq, k, rows)
    } else {
        loo_portable::<5>(padded, inv_two_sigma_max_sq, k, rows)
    }
}

/// Columns padded to a whole number of lanes; padding samples sit infinitely far away.
pub(crate) struct PaddedColumns {
    pub(crate) inputs: Vec<Vec<f64>>,
    pub(crate) y1: Vec<f64>,
    pub(crate) y2: Vec<f64>,
    pub(crate) padded_len: usize,
}

impl PaddedColumns {
    pub(crate) fn new(cols: &Columns, dims: usize) -> Self {
        let padded_len = cols.len().div_ceil(LANES) * LANES;
        let pad = |v: &Vec<f64>, fill: f64| {
            let mut p = v.clone();
            p.resize(padded_len, fill);
            p
        };
        Self {
            inputs: (0..dims)
                .map(|d| pad(&cols.inputs[d], f64::INFINITY))
                .collect(),
            y1: pad(&cols.outputs[0], 0.0),
            y2: pad(&cols.outputs[1], 0.0),
            padded_len,
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn loo_avx2<const D: usize>(
    cols: &PaddedColumns,
    inv_two_sigma_max_sq: f64,
    k: usize,
    rows: std::ops::Range<usize>,
) -> Vec<f64> {
    loo_portable::<D>(cols, inv_two_sigma_max_sq, k, rows)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn loo_avx512<const D: usize>(
    cols: &PaddedColumns,
    inv_two_sigma_max_sq: f64,
    k: usize,
    rows: std::ops::Range<usize>,
) -> Vec<f64> {
    loo_portable::<D>(cols, inv_two_sigma_max_sq, k, rows)
}

/// Kernel-weighted sums for one sigma, lane by lane.
#[derive(Clone, Copy)]
struct LaneSums {
    den: [f64; LANES],
    num1: [f64; LANES],
    num2: [f64; LANES],
}

impl LaneSums {
    const ZERO: Self = Self {
        den: [0.0; LANES],
        num1: [0.0; LANES],
        num2: [0.0; LANES],
    };

    #[inline(always)]
    fn add(&mut self, w: &[f64; LANES], y1: &[f64; LANES], y2: &[f64; LANES]) {
        for lane in 0..LANES {
            self.den[lane] += w[lane];
            self.num1[lane] += w[lane] * y1[lane];
            self.num2[lane] += w[lane] * y2[lane];
        }
    }
}

/// Run `body` with `s` bound to 0..k and `power` to `e^(m_s)` for the sigmas of [`cv_grid`]:
/// `m = 1, 2, 3`, then `m_s = 2 m_(s-2)`, each power by one squaring of an earlier one. A macro,
/// not a closure, so the body is compiled inline into the vectorised loop (a closure here cost
/// a factor of 3 in the leave-one-out benchmark).
macro_rules! power_chain {
    ($e:expr, $k:expr, |$s:ident, $power:ident| $body:expr) => {{
        let e: &[f64; LANES] = &$e;
        let k: usize = $k;
        let e2 = times(e, e);
        let e3 = times(&e2, e);
        let (mut older, mut newer) = (e2, e3);
        for $s in 0..k {
            let current = match $s {
                0 => *e,
                1 => e2,
                2 => e3,
                _ => {
                    let p = square_floored(&older);
                    older = newer;
                    newer = p;
                    p
                }
            };
            let $power = &current;
            $body;
        }
    }};
}
pub(crate) use power_chain;

#[inline(always)]
pub(crate) fn square_floored(v: &[f64; LANES]) -> [f64; LANES] {
    let mut out = [0.0; LANES];
    for lane in 0..LANES {
        let b = if v[lane] < POWER_FLOOR { 0.0 } else { v[lane] };
        out[lane] = b * b;
    }
    out
}

#[inline(always)]
pub(crate) fn times(a: &[f64; LANES], b: &[f64; LANES]) -> [f64; LANES] {
    let mut out = [0.0; LANES];
    for lane in 0..LANES {
        out[lane] = a[lane] * b[lane];
    }
    out
}

#[inline(always)]
fn loo_portable<const D: usize>(
    cols: &PaddedColumns,
    inv_two_sigma_max_sq: f64,
    k: usize,
    rows: std::ops::Range<usize>,
) -> Vec<f64> {
    let mut squared_errors = vec![0.0; k];
    let mut sums = [LaneSums::ZERO; MAX_GRID];
    for i in rows {
        let mut query = [0.0; 5];
        for (d, q) in query.iter_mut().enumerate().take(D) {
            *q = cols.inputs[d][i];
        }
        sums.iter_mut().take(k).for_each(|s| *s = LaneSums::ZERO);
        let mut nearest_d2 = [f64::INFINITY; LANES];
        let mut nearest_y = [[0.0; 2]; LANES];
        for base in (0..cols.padded_len).step_by(LANES) {
            let mut d2 = [0.0; LANES];
            for (d, q) in query.iter().enumerate().take(D) {
                let c = lanes(&cols.inputs[d], base);
                for lane in 0..LANES {
                    let diff = q - c[lane];
                    d2[lane] += diff * diff;
                }
            }
            if (base..base + LANES).contains(&i) {
                d2[i - base] = f64::INFINITY; // leave sample i out
            }
            let (y1, y2) = (lanes(&cols.y1, base), lanes(&cols.y2, base));
            let mut e = [0.0; LANES];
            for lane in 0..LANES {
                e[lane] = exp_nonpositive(-d2[lane] * inv_two_sigma_max_sq);
                let closer = d2[lane] < nearest_d2[lane];
                nearest_d2[lane] = if closer { d2[lane] } else { nearest_d2[lane] };
                nearest_y[lane] = if closer {
                    [y1[lane], y2[lane]]
                } else {
                    nearest_y[lane]
                };
            }
            power_chain!(e, k, |s, power| sums[s].add(power, &y1, &y2));
        }
        let (best_lane, _) =
            nearest_d2
                .iter()
                .enumerate()
                .fold(
                    (0, f64::INFINITY),
                    |(bl, bd), (l, d)| if *d < bd { (l, *d) } else { (bl, bd) },
                );
        let fallback = nearest_y[best_lane];
        for (s, total) in sums.iter().take(k).zip(squared_errors.iter_mut()) {
            let d: f64 = s.den.iter().sum();
            let prediction = if d > 0.0 {
                [
                    s.num1.iter().sum::<f64>() / d,
                    s.num2.iter().sum::<f64>() / d,
                ]
            } else {
                // Every other weight underflowed: the sigma -> 0 limit, the nearest sample.
                fallback
            };
            *total += (cols.y1[i] - prediction[0]).powi(2) + (cols.y2[i] - prediction[1]).powi(2);
        }
    }
    squared_errors
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::interface::InputScale;
    use crate::estimators::interface::Sample;
    use crate::measurement::covariates::Covariates;
    use crate::support::rng::SimRng;

    #[test]
    fn grid_spans_the_range_with_enough_values() {
        let g = cv_grid(4.0, 200.0);
        assert!(g.len() >= 20, "{}", g.len());
        assert_eq!(g[0], 200.0);
        assert!(*g.last().unwrap() <= 4.0 && g[g.len() - 2] > 4.0);
        assert!(
            (g[1] - 200.0 / 2f64.sqrt()).abs() < 1e-12
                && (g[2] - 200.0 / 3f64.sqrt()).abs() < 1e-12
        );
        assert!(g.windows(2).all(|w| w[1] < w[0]));
    }

    #[test]
    fn schedule_follows_eq_19() {
        assert_eq!(scheduled_sigma(50.0, 1000.0, 1.0, 2, 500), 50.0);
        let s = scheduled_sigma(50.0, 1000.0, 1.0, 2, 8000);
        assert!((s - 50.0 * 8f64.powf(-1.0 / 3.0)).abs() < 1e-12, "{s}");
    }

    #[test]
    fn loo_matches_brute_force_leave_one_out() {
        let mut rng = SimRng::new(21);
        let samples: Vec<Sample> = (0..157)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: [
                        0.1 * (x / 80.0).sin() + 0.02 * rng.normal(),
                        0.02 * rng.normal(),
                    ],
                }
            })
            .collect();
        let model = ExactGrnn::from_samples(&samples, InputScale::POSITION_ONLY, 1.0);
        let result = cross_validate(&model, 4.0, 200.0).unwrap();
        for point in &result.curve {
            // Brute force: refit without sample i and predict at X_i, eq 20-21 directly.
            let mut total = 0.0;
            let per_sample = loo_sample_errors(&model, point.sigma_px, 2).unwrap();
            for (i, got) in per_sample.iter().enumerate() {
                let mut others = samples.clone();
                let left_out = others.remove(i);
                let m = ExactGrnn::from_samples(&others, InputScale::POSITION_ONLY, point.sigma_px);
                let y = m
                    .estimate_with_sigma(
                        left_out.x_meas_px,
                        left_out.y_meas_px,
                        &left_out.covariates,
                        point.sigma_px,
                    )
                    .unwrap();
                let own =
                    (left_out.error_px[0] - y[0]).powi(2) + (left_out.error_px[1] - y[1]).powi(2);
                assert!(
                    (got - own).abs() <= 1e-9 * own.max(1e-12),
                    "sigma {} sample {i}: {} vs {own}",
                    point.sigma_px,
                    *got
                );
                total += own;
            }
            let want = (total / (2 * samples.len()) as f64).sqrt();
            assert!(
                (point.loo_rms_px - want).abs() < 1e-9 * want,
                "sigma {}: {} vs {want}",
                point.sigma_px,
                point.loo_rms_px
            );
        }
    }
}
