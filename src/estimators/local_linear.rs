//! A local-linear variant of the GRNN: beyond the paper, kept beside it for comparison.
//!
//! The GRNN of eq 20-21 is a locally *constant* fit: at each query it returns the kernel-weighted
//! mean of the outputs. Near the edge of the field the kernel sees samples on one side only, so
//! the estimate is pulled toward the interior values: a bias of order `sigma * |grad F|` that more
//! data does not remove. Fitting a plane instead, `Y ~ a + b . (X_i - X)` by weighted least
//! squares with the same weights `gamma_i` of eq 21, cancels that first-order term; `a` is the
//! estimate. The weights, the sigma and the input scaling are the GRNN's own.
//!
//! Where the data do not span a plane the fit is guarded (local-linear variance is unbounded
//! in sparse designs: Seifert and Gasser 1996). A ridge `eps^2 M00 C^-1` on the slope terms,
//! with `C` the weighted covariance of the offsets and `eps` = [`SPREAD_FLOOR`] (both in units
//! of sigma^2), shrinks the slope along an eigendirection of spread `lambda` by
//! `lambda^2 / (lambda^2 + eps^2)`: nothing where the samples spread over the kernel (at a
//! corner of the field `lambda` is about 0.36, a shrink below 0.1%), all along one star's
//! track (`lambda` about 1e-4). And where the intercept is an extrapolation, its leverage
//! `h = M00 (M^-1)_00 = 1 + vbar^T C^-1 vbar` (`vbar` the weighted mean offset) above
//! [`MAX_LEVERAGE`], the plane is blended toward the GRNN's value with weight
//! `MAX_LEVERAGE / h` ([`plane_trust`]); inside the data `h` is about 1, at a straight edge of
//! the field about 3. Measured on the live model of a pty run whose slew left thin strips,
//! the unguarded planes corrected stars by up to 60 px ([`slope_ridge`]).

use crate::estimators::grnn::exact::{lanes, ExactGrnn, LANES};
use crate::estimators::grnn::fastexp::exp_nonpositive;
use crate::estimators::grnn::sigma::{
    loo_search, per_sample, power_chain, square_floored, times, CvResult, LooSetup, PaddedColumns,
};
use crate::estimators::interface::ErrorEstimator;
use crate::measurement::covariates::Covariates;
use nalgebra::{Matrix3, Vector3};

/// The spread (in units of sigma^2) below which a direction gets no slope (module doc).
pub const SPREAD_FLOOR: f64 = 1e-2;

/// The ridge `eps^2 M00 C^-1` to add to the slope block `[xx, xy, yy]` of the normal equations
/// from the weighted moments `[M00, M0x, M0y, Mxx, Mxy, Myy]` (offsets in any unit; `unit_sq`
/// is sigma^2 in that unit, so `eps = SPREAD_FLOOR unit_sq`). A design with no spread at all
/// gets a ridge that zeroes both slopes (`1e300`).
pub fn slope_ridge(m: [f64; 6], unit_sq: f64) -> [f64; 3] {
    let eps = SPREAD_FLOOR * unit_sq;
    let (mx, my) = (m[1] / m[0], m[2] / m[0]);
    let (cxx, cxy, cyy) = (
        m[3] / m[0] - mx * mx,
        m[4] / m[0] - mx * my,
        m[5] / m[0] - my * my,
    );
    let det = cxx * cyy - cxy * cxy;
    let scale = eps * eps * m[0];
    if !(det > 0.0 && det.is_finite()) || scale / det > 1e300 {
        return [1e300 * m[0], 0.0, 1e300 * m[0]];
    }
    [scale * cyy / det, -scale * cxy / det, scale * cxx / det]
}

/// Add [`slope_ridge`] (unit sigma^2 = 1) to the slope block of the normal matrix `m` of a
/// plane in offsets scaled by sigma.
pub fn add_slope_ridge(m: &mut Matrix3<f64>) {
    let ridge = slope_ridge(
        [
            m[(0, 0)],
            m[(0, 1)],
            m[(0, 2)],
            m[(1, 1)],
            m[(1, 2)],
            m[(2, 2)],
        ],
        1.0,
    );
    m[(1, 1)] += ridge[0];
    m[(1, 2)] += ridge[1];
    m[(2, 1)] += ridge[1];
    m[(2, 2)] += ridge[2];
}

/// The leverage of the plane's intercept above which it is blended toward the GRNN's value
/// (module doc).
pub const MAX_LEVERAGE: f64 = 8.0;

/// The weight of the plane against the GRNN's value for an intercept of leverage
/// `h = M00 (M^-1)_00`: 1 up to [`MAX_LEVERAGE`], `MAX_LEVERAGE / h` above (0 for a leverage
/// that is not finite).
pub fn plane_trust(leverage: f64) -> f64 {
    if leverage.is_finite() && leverage > 0.0 {
        (MAX_LEVERAGE / leverage).min(1.0)
    } else {
        0.0
    }
}

/// Local-linear regression with the GRNN kernel over the samples of an [`ExactGrnn`].
#[derive(Debug, Clone)]
pub struct LocalLinearGrnn {
    base: ExactGrnn,
}

impl LocalLinearGrnn {
    /// Wrap the samples (and sigma) of an exact GRNN.
    pub fn new(base: ExactGrnn) -> Self {
        Self { base }
    }

    /// The underlying sample store.
    pub fn base(&self) -> &ExactGrnn {
        &self.base
    }

    /// Local-linear estimate at a given sigma; falls back to the GRNN value (eq 20-21) where the
    /// plane is not determined (fewer than three well-spread samples within reach).
    pub fn estimate_with_sigma(
        &self,
        x_px: f64,
        y_px: f64,
        p: &Covariates,
        sigma_px: f64,
    ) -> Option<[f64; 2]> {
        let cols = self.base.columns();
        let n = cols.len();
        if n == 0 {
            return None;
        }
        let scale = self.base.scale();
        let qc = scale.scaled_covariates(p);
        let query = [x_px, y_px, qc[0], qc[1], qc[2]];
        let dims = if scale.uses_covariates() { 5 } else { 2 };
        let d2 = |i: usize| {
            (0..dims)
                .map(|d| (query[d] - cols.inputs[d][i]).powi(2))
                .sum::<f64>()
        };
        let d2_min = (0..n).map(d2).fold(f64::INFINITY, f64::min);
        let inv = 1.0 / (2.0 * sigma_px * sigma_px);
        let mut m = Matrix3::<f64>::zeros();
        let mut rhs = [Vector3::<f64>::zeros(); 2];
        for i in 0..n {
            let w = exp_nonpositive(-(d2(i) - d2_min) * inv);
            if w == 0.0 {
                continue;
            }
            // Offsets in units of sigma keep the 3x3 system well scaled.
            let u = Vector3::new(
                1.0,
                (cols.inputs[0][i] - x_px) / sigma_px,
                (cols.inputs[1][i] - y_px) / sigma_px,
            );
            m += w * u * u.transpose();
            for (r, out) in rhs.iter_mut().zip(&cols.outputs) {
                *r += w * out[i] * u;
            }
        }
        let nadaraya_watson = [rhs[0][0] / m[(0, 0)], rhs[1][0] / m[(0, 0)]];
        // The ridge on the slope terms: a plane is only trusted where the data span it.
        add_slope_ridge(&mut m);
        let Some(inverse) = m.try_inverse() else {
            return Some(nadaraya_watson);
        };
        let t = plane_trust(m[(0, 0)] * inverse[(0, 0)]);
        let a = [0, 1].map(|k| t * (inverse * rhs[k])[0] + (1.0 - t) * nadaraya_watson[k]);
        if a.iter().all(|v| v.is_finite()) {
            Some(a)
        } else {
            Some(nadaraya_watson)
        }
    }
}

impl ErrorEstimator for LocalLinearGrnn {
    fn estimate(&self, x_meas_px: f64, y_meas_px: f64, p: &Covariates) -> Option<[f64; 2]> {
        self.estimate_with_sigma(x_meas_px, y_meas_px, p, self.base.sigma_px())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::interface::InputScale;
    use crate::estimators::interface::Sample;
    use crate::support::rng::SimRng;

    #[test]
    fn reproduces_a_plane_exactly_even_at_the_edge_where_the_grnn_is_biased() {
        let mut rng = SimRng::new(4);
        let plane = |x: f64, y: f64| [1e-3 * x - 2e-4 * y + 0.01, 5e-4 * y];
        let samples: Vec<Sample> = (0..2000)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: plane(x, y),
                }
            })
            .collect();
        let exact = ExactGrnn::from_samples(&samples, InputScale::POSITION_ONLY, 40.0);
        let ll = LocalLinearGrnn::new(exact.clone());
        let p = Covariates::default();
        let (x, y) = (255.0, -255.0);
        let want = plane(x, y);
        let got = ll.estimate(x, y, &p).unwrap();
        let grnn = exact.estimate(x, y, &p).unwrap();
        assert!((got[0] - want[0]).abs() < 1e-4, "{got:?} vs {want:?}");
        // The GRNN's edge bias here is about sigma * slope = 0.04 px.
        assert!((grnn[0] - want[0]).abs() > 0.02, "{grnn:?}");
    }

    #[test]
    fn leave_one_out_matches_refitting_without_each_sample() {
        let mut rng = SimRng::new(31);
        let samples: Vec<Sample> = (0..121)
            .map(|_| {
                let (x, y) = (rng.uniform_in(-256.0, 256.0), rng.uniform_in(-256.0, 256.0));
                Sample {
                    x_meas_px: x,
                    y_meas_px: y,
                    covariates: Covariates::default(),
                    error_px: [
                        0.1 * (x / 70.0).sin() + 0.02 * rng.normal(),
                        1e-4 * y + 0.02 * rng.normal(),
                    ],
                }
            })
            .collect();
        let model = ExactGrnn::from_samples(&samples, InputScale::POSITION_ONLY, 1.0);
        let result = cross_validate_local_linear(&model, 20.0, 200.0, 2).unwrap();
        for point in &result.curve {
            let mut total = 0.0;
            let per_sample = loo_sample_errors_local_linear(&model, point.sigma_px, 2).unwrap();
            for (i, got) in per_sample.iter().enumerate() {
                let mut others = samples.clone();
                let out = others.remove(i);
                let ll = LocalLinearGrnn::new(ExactGrnn::from_samples(
                    &others,
                    InputScale::POSITION_ONLY,
                    point.sigma_px,
                ));
                let y = ll
                    .estimate(out.x_meas_px, out.y_meas_px, &out.covariates)
                    .unwrap();
                let own = (out.error_px[0] - y[0]).powi(2) + (out.error_px[1] - y[1]).powi(2);
                assert!(
                    (got - own).abs() <= 1e-6 * own.max(1e-10),
                    "sigma {} sample {i}: {} vs {own}",
                    point.sigma_px,
                    *got
                );
                total += own;
            }
            let want = (total / (2 * samples.len()) as f64).sqrt();
            assert!(
                (point.loo_rms_px - want).abs() < 1e-7 * want,
                "sigma {}: {} vs {want}",
                point.sigma_px,
                point.loo_rms_px
            );
        }
    }
}

/// Leave-one-out search of the local-linear variant's own sigma, over the same grid as the
/// GRNN's ([`crate::estimators::grnn::sigma::cv_grid`]) and with the same one-`exp`-per-pair power
/// chain: a plane needs a wider kernel than a constant, so reusing the GRNN's sigma would not be
/// fair to it. Runs on up to `threads` threads.
pub fn cross_validate_local_linear(
    model: &ExactGrnn,
    min_px: f64,
    max_px: f64,
    threads: usize,
) -> Option<CvResult> {
    // A plane needs at least 3 other samples.
    let LooSetup {
        cols,
        n,
        grid,
        dims,
    } = LooSetup::new(model, min_px, max_px, 4)?;
    let padded = PaddedColumns::new(cols, dims);
    let inv = 1.0 / (2.0 * max_px * max_px);
    let k = grid.len();
    loo_search(n, &grid, threads, |rows| {
        ll_loo_rows(&padded, dims, inv, k, &grid, rows)
    })
}

/// Each sample's own leave-one-out squared error of the local-linear variant at one sigma,
/// summed over both axes, in the model's sample order, on up to `threads` threads (the
/// per-sample form of [`cross_validate_local_linear`]'s score, for a paired comparison of two
/// estimators on the same data). `None` with fewer than 4 samples or a sigma that is not
/// positive.
pub fn loo_sample_errors_local_linear(
    model: &ExactGrnn,
    sigma_px: f64,
    threads: usize,
) -> Option<Vec<f64>> {
    let LooSetup { cols, n, dims, .. } = LooSetup::new(model, sigma_px, sigma_px, 4)?;
    let padded = PaddedColumns::new(cols, dims);
    let inv = 1.0 / (2.0 * sigma_px * sigma_px);
    per_sample(n, threads, |i| {
        ll_loo_rows(&padded, dims, inv, 1, &[sigma_px], i..i + 1)[0]
    })
}

/// Weighted moments of one sigma, lane by lane: `[S0, Sx, Sy, Sxx, Sxy, Syy]` and, per output,
/// `[T0, Tx, Ty]` (offsets `dx = x_j - x_i`).
#[derive(Clone, Copy)]
struct Moments {
    m: [[f64; LANES]; 12],
}

fn ll_loo_rows(
    cols: &PaddedColumns,
    dims: usize,
    inv: f64,
    k: usize,
    grid: &[f64],
    rows: std::ops::Range<usize>,
) -> Vec<f64> {
    let mut errors = vec![0.0; k];
    let mut sums = vec![
        Moments {
            m: [[0.0; LANES]; 12]
        };
        k
    ];
    for i in rows {
        let query: Vec<f64> = (0..dims).map(|d| cols.inputs[d][i]).collect();
        sums.iter_mut().for_each(|s| {
            *s = Moments {
                m: [[0.0; LANES]; 12],
            }
        });
        for base in (0..cols.padded_len).step_by(LANES) {
            let mut d2 = [0.0; LANES];
            for (d, q) in query.iter().enumerate() {
                let c = lanes(&cols.inputs[d], base);
                for lane in 0..LANES {
                    let diff = q - c[lane];
                    d2[lane] += diff * diff;
                }
            }
            if (base..base + LANES).contains(&i) {
                d2[i - base] = f64::INFINITY;
            }
            let (x, y) = (lanes(&cols.inputs[0], base), lanes(&cols.inputs[1], base));
            let (y1, y2) = (lanes(&cols.y1, base), lanes(&cols.y2, base));
            let mut terms = [[0.0; LANES]; 12];
            let mut e = [0.0; LANES];
            for lane in 0..LANES {
                // Padding samples sit at infinity: give them zero weight and finite offsets.
                let finite = d2[lane].is_finite();
                e[lane] = if finite {
                    exp_nonpositive(-d2[lane] * inv)
                } else {
                    0.0
                };
                let dx = if finite { x[lane] - query[0] } else { 0.0 };
                let dy = if finite { y[lane] - query[1] } else { 0.0 };
                terms[0][lane] = 1.0;
                terms[1][lane] = dx;
                terms[2][lane] = dy;
                terms[3][lane] = dx * dx;
                terms[4][lane] = dx * dy;
                terms[5][lane] = dy * dy;
                terms[6][lane] = y1[lane];
                terms[7][lane] = dx * y1[lane];
                terms[8][lane] = dy * y1[lane];
                terms[9][lane] = y2[lane];
                terms[10][lane] = dx * y2[lane];
                terms[11][lane] = dy * y2[lane];
            }
            power_chain!(e, k, |s, power| {
                let slot = &mut sums[s].m;
                for t in 0..12 {
                    for lane in 0..LANES {
                        slot[t][lane] += power[lane] * terms[t][lane];
                    }
                }
            });
        }
        for (s, total) in errors.iter_mut().enumerate() {
            let m: Vec<f64> = sums[s].m.iter().map(|l| l.iter().sum()).collect();
            let prediction = solve_plane(&m, grid[s]);
            let [p1, p2] = prediction.unwrap_or([0.0, 0.0]);
            *total += (cols.y1[i] - p1).powi(2) + (cols.y2[i] - p2).powi(2);
        }
    }
    errors
}

/// The intercepts of the weighted planes from the moments, with the estimator's own ridge;
/// the GRNN value where the plane is undetermined; `None` without weight.
fn solve_plane(m: &[f64], sigma_px: f64) -> Option<[f64; 2]> {
    if m[0] <= 0.0 {
        return None;
    }
    let ridge = slope_ridge([m[0], m[1], m[2], m[3], m[4], m[5]], sigma_px * sigma_px);
    let a = Matrix3::new(
        m[0],
        m[1],
        m[2],
        m[1],
        m[3] + ridge[0],
        m[4] + ridge[1],
        m[2],
        m[4] + ridge[1],
        m[5] + ridge[2],
    );
    let nw = [m[6] / m[0], m[9] / m[0]];
    let Some(inverse) = a.try_inverse() else {
        return Some(nw);
    };
    let t = plane_trust(m[0] * inverse[(0, 0)]);
    let p1 = t * (inverse * Vector3::new(m[6], m[7], m[8]))[0] + (1.0 - t) * nw[0];
    let p2 = t * (inverse * Vector3::new(m[9], m[10], m[11]))[0] + (1.0 - t) * nw[1];
    if p1.is_finite() && p2.is_finite() {
        Some([p1, p2])
    } else {
        Some(nw)
    }
}
