//! The pixel-phase (S-curve) error: the part of the centroid error that a smooth kernel cannot
//! see, a short Fourier series on the phase circle of each axis.
//!
//! Centroiding a sampled point-spread function leaves an error that is periodic in the
//! sub-pixel phase of the centroid (Wei et al. 2013, "S-curve error" of a centre-of-mass
//! centroid: 0.048 px, 0.027 px after their correction). Its period is one pixel, so the GRNN of
//! eq 20-21 with a kernel of ~15 px (and the bounded model of eq 27-28 on its 8 px lattice)
//! averages it to nothing: it has to be modelled on the phase circle.
//!
//! # Model
//! With the phase of a coordinate `v` (px) taken as in the emulator's truth model,
//! `phi(v) = v - (floor(v) + 1/2)` in `[-1/2, 1/2)` (zero at pixel centres, `sim/truth.rs`),
//! each axis has its own series in its own phase:
//!
//! ```text
//! s_x(phi) = sum_{k=1..H} a_k sin(2 pi k phi) + b_k cos(2 pi k phi)     (and s_y likewise)
//! ```
//!
//! No constant term: an offset is the smooth map's, and leaving it out keeps the two parts of
//! the model identifiable. The full correction is
//!
//! ```text
//! x_s   = x' - E[Y1 | X]            (eq 27, the smooth map: eq 20-21 offline, 27-28 live)
//! x_hat = x_s - s_x(phi(x_s))       (y likewise)
//! ```
//!
//! The error is a function of the *true* position's phase, and the phase is taken at the best
//! estimate of the true position available:
//! - learning: the reference position `x' - e` (eq 23-24: the reference attitude's prediction);
//! - live correction: the position that the exposure's own attitude solution predicts for the
//!   star (the daemon then solves the attitude again with the S-curve removed); only without a
//!   solution, the smooth-corrected position `x_s`.
//!
//! Not the raw `x'`: the smooth distortion (up to 0.2 px on the paper's field) shifts its phase
//! by up to a fifth of a cycle. And not the centroid's own phase where anything better exists:
//! a star measured with noise `sigma` has its phase blurred, and a correction at that phase
//! removes only `exp(-(2 pi sigma)^2)` of the harmonic (measured in the daemon at the emulator's
//! magnitude-dependent noise: half of a 0.03 px S-curve was left at the centroid's phase, see
//! tests/s_curve.rs and docs/estimators.md).
//!
//! # Learning (O(1) per sample, closed-form fit)
//! The phase term learns the smooth map's residual `r = e - E[Y | X]` (eq 25-26 minus the
//! estimate) by least squares: with the basis `f(phi) = [sin 2 pi phi, cos 2 pi phi, ...]` each
//! sample adds `f f^T` to a normal matrix `N` and `r f` to a right-hand side `b` (2H x 2H and
//! 2H numbers per axis, whatever the samples learned), and the coefficients are
//! `c = N^{-1} b` by Cholesky, refitted when the smooth lattice is refreshed. The smooth map, in
//! turn, learns `e - s(phi)`: in the daemon both are updated per sample (one Gauss-Seidel sweep
//! over the stream); offline, [`backfit`] alternates the two fits to convergence (backfitting of
//! an additive model, Hastie and Tibshirani 1990).
//!
//! Each harmonic is then shrunk by its significance (`Axis::fit`): the empirical Wiener factor
//! `max(0, 1 - 2 / z^2)`, so that a harmonic that is only noise costs little (measured: with no
//! S-curve the term cost 3% of the residual without it, 0.2% with it; docs/estimators.md).
//!
//! # Harmonics
//! A centre-of-mass centroid of a Gaussian PSF is dominated by the first harmonic when the
//! window is wide; a window that truncates the PSF adds a sawtooth with harmonics falling as
//! `1/k` (the unit test `a_truncated_window_s_curve_is_fitted_by_its_quadrature_coefficients`:
//! one harmonic leaves 0.66 of it, three 0.44). Each harmonic costs two coefficients per axis,
//! whose noise is `sigma sqrt(2 / n)` (0.0004 px at 0.06 px noise and 40 000 samples):
//! [`DEFAULT_HARMONICS`] = 3, chosen by measurement (docs/estimators.md, "Pixel phase":
//! with no S-curve 1, 3 and 8 harmonics cost 0.04%, 0.18% and 1.1% of the residual).
//!
//! The smooth part cites the paper: eq 20-21 (exact GRNN, offline), eq 27-28 (correction with
//! the bounded model, live); the S-curve: Wei et al. 2013.

use std::f64::consts::TAU;

/// Harmonics per axis unless configured (`model.s_curve_harmonics`).
pub const DEFAULT_HARMONICS: usize = 3;
/// Most harmonics per axis accepted.
pub const MAX_HARMONICS: usize = 8;
/// Samples per coefficient before the fit is applied: below, the term is zero.
const MIN_SAMPLES_PER_COEFFICIENT: u64 = 25;
/// Version byte of [`PhaseModel::to_bytes`].
const BYTES_VERSION: u8 = 1;

/// The phase of a coordinate (px) on the pixel circle: `v - (floor(v) + 1/2)`, in `[-1/2, 1/2)`.
pub fn pixel_phase(v: f64) -> f64 {
    v - (v.floor() + 0.5)
}

/// An invalid number of harmonics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{0} harmonics: expected 1 ..= {MAX_HARMONICS}")]
pub struct HarmonicsError(pub usize);

/// Check a harmonic count (`model.s_curve_harmonics`).
pub fn check_harmonics(harmonics: usize) -> Result<usize, HarmonicsError> {
    if (1..=MAX_HARMONICS).contains(&harmonics) {
        Ok(harmonics)
    } else {
        Err(HarmonicsError(harmonics))
    }
}

/// What the phase term did, for the status line.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PhaseCounters {
    /// Samples added to the normal equations.
    pub learned: u64,
    /// Samples refused (a non-finite position or residual).
    pub rejected: u64,
    /// Fits whose normal equations were not positive definite (the last good fit is kept).
    pub fit_failures: u64,
}

/// One axis: normal equations of the series (`N`, `b`, the weighted sum of squared targets and
/// the total weight), the least-squares coefficients `[a_1, b_1, a_2, b_2, ...]` and the applied
/// (shrunk) ones.
#[derive(Debug, Clone, PartialEq)]
struct Axis {
    normal: Vec<f64>,
    rhs: Vec<f64>,
    sum_squares: f64,
    weight: f64,
    least_squares: Vec<f64>,
    coefficients: Vec<f64>,
}

impl Axis {
    fn new(m: usize) -> Self {
        Self {
            normal: vec![0.0; m * m],
            rhs: vec![0.0; m],
            sum_squares: 0.0,
            weight: 0.0,
            least_squares: vec![0.0; m],
            coefficients: vec![0.0; m],
        }
    }

    fn add(&mut self, basis: &[f64], target: f64, weight: f64) {
        let m = basis.len();
        for i in 0..m {
            self.rhs[i] += weight * basis[i] * target;
            for j in 0..m {
                self.normal[i * m + j] += weight * basis[i] * basis[j];
            }
        }
        self.sum_squares += weight * target * target;
        self.weight += weight;
    }

    /// Least squares `c = N^{-1} b`, then each harmonic shrunk by the empirical Wiener factor
    /// `max(0, 1 - 2 / z^2)`, `z^2 = c_k^T Cov_k^{-1} c_k` its squared significance over its
    /// 2 x 2 covariance block `Cov = sigma^2 N^{-1}`, `sigma^2 = (sum r^2 - c^T b) / (n - 2H)`:
    /// the factor `theta^2 / (theta^2 + se^2)` with `theta^2` estimated by `|c|^2 - 2 se^2`.
    /// A harmonic that is pure noise is mostly zeroed (its expected squared error falls from
    /// `2 se^2` to `0.44 se^2`); one well above its noise is kept as fitted.
    fn fit(&mut self) -> bool {
        let m = self.rhs.len();
        let Some(c) = solve_spd(&self.normal, &self.rhs) else {
            return false;
        };
        let fitted: f64 = c.iter().zip(&self.rhs).map(|(c, b)| c * b).sum();
        let dof = (self.weight - m as f64).max(1.0);
        let sigma2 = ((self.sum_squares - fitted) / dof).max(0.0);
        let mut inverse = vec![0.0; m * m];
        for i in 0..m {
            let mut unit = vec![0.0; m];
            unit[i] = 1.0;
            let Some(col) = solve_spd(&self.normal, &unit) else {
                return false;
            };
            for (j, v) in col.iter().enumerate() {
                inverse[j * m + i] = *v;
            }
        }
        let mut applied = c.clone();
        for k in 0..m / 2 {
            let (i, j) = (2 * k, 2 * k + 1);
            let (p, q, r) = (
                sigma2 * inverse[i * m + i],
                sigma2 * inverse[i * m + j],
                sigma2 * inverse[j * m + j],
            );
            let det = p * r - q * q;
            let factor = if det > 0.0 {
                let z2 = (r * c[i] * c[i] - 2.0 * q * c[i] * c[j] + p * c[j] * c[j]) / det;
                if z2 > 2.0 {
                    1.0 - 2.0 / z2
                } else {
                    0.0
                }
            } else {
                1.0 // no noise left: the fit is exact
            };
            applied[i] *= factor;
            applied[j] *= factor;
        }
        self.least_squares = c;
        self.coefficients = applied;
        true
    }

    fn value(&self, basis: &[f64]) -> f64 {
        self.coefficients
            .iter()
            .zip(basis)
            .map(|(c, f)| c * f)
            .sum()
    }
}

/// Floats per axis in [`PhaseModel::to_bytes`] for `m = 2H` coefficients.
fn axis_floats(m: usize) -> usize {
    m * m + 3 * m + 2
}

/// The basis `[sin 2 pi phi, cos 2 pi phi, ..., sin 2 pi H phi, cos 2 pi H phi]` at `v`'s phase.
fn basis(v: f64, harmonics: usize, out: &mut [f64; 2 * MAX_HARMONICS]) -> &[f64] {
    let phi = pixel_phase(v);
    for k in 0..harmonics {
        let (s, c) = (TAU * (k + 1) as f64 * phi).sin_cos();
        out[2 * k] = s;
        out[2 * k + 1] = c;
    }
    &out[..2 * harmonics]
}

/// Solve `N c = b` (symmetric positive definite, `m x m`) by Cholesky; `None` if not positive
/// definite relative to its own scale.
fn solve_spd(normal: &[f64], rhs: &[f64]) -> Option<Vec<f64>> {
    let m = rhs.len();
    let scale = (0..m).map(|i| normal[i * m + i]).fold(0.0, f64::max);
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let mut l = vec![0.0; m * m];
    for i in 0..m {
        for j in 0..=i {
            let mut sum = normal[i * m + j];
            for k in 0..j {
                sum -= l[i * m + k] * l[j * m + k];
            }
            if i == j {
                if sum <= 1e-9 * scale {
                    return None;
                }
                l[i * m + i] = sum.sqrt();
            } else {
                l[i * m + j] = sum / l[j * m + j];
            }
        }
    }
    let mut z = vec![0.0; m];
    for i in 0..m {
        let s: f64 = (0..i).map(|k| l[i * m + k] * z[k]).sum();
        z[i] = (rhs[i] - s) / l[i * m + i];
    }
    let mut c = vec![0.0; m];
    for i in (0..m).rev() {
        let s: f64 = (i + 1..m).map(|k| l[k * m + i] * c[k]).sum();
        c[i] = (z[i] - s) / l[i * m + i];
    }
    c.iter().all(|v| v.is_finite()).then_some(c)
}

/// The S-curve model of both axes: accumulators, coefficients and counters.
#[derive(Debug, Clone, PartialEq)]
pub struct PhaseModel {
    harmonics: usize,
    axes: [Axis; 2],
    /// Whether `coefficients` come from a successful fit (else they are zero).
    fitted: bool,
    counters: PhaseCounters,
}

impl PhaseModel {
    /// An empty model of `harmonics` harmonics per axis.
    pub fn new(harmonics: usize) -> Result<Self, HarmonicsError> {
        let h = check_harmonics(harmonics)?;
        Ok(Self {
            harmonics: h,
            axes: [Axis::new(2 * h), Axis::new(2 * h)],
            fitted: false,
            counters: PhaseCounters::default(),
        })
    }

    /// Harmonics per axis.
    pub fn harmonics(&self) -> usize {
        self.harmonics
    }

    /// What was learned and refused.
    pub fn counters(&self) -> &PhaseCounters {
        &self.counters
    }

    /// Whether the correction is applied: a fit on enough samples succeeded.
    pub fn is_fitted(&self) -> bool {
        self.fitted
    }

    /// Applied coefficients `[a_1, b_1, ..., a_H, b_H]` (px) of axis 0 (x) or 1 (y): least
    /// squares, each harmonic shrunk by its significance.
    pub fn coefficients(&self, axis: usize) -> &[f64] {
        &self.axes[axis.min(1)].coefficients
    }

    /// Least-squares coefficients before the shrinkage (px).
    pub fn least_squares_coefficients(&self, axis: usize) -> &[f64] {
        &self.axes[axis.min(1)].least_squares
    }

    /// Amplitude `hypot(a_k, b_k)` (px) of harmonic `k` (1-based) on each axis.
    pub fn amplitude_px(&self, k: usize) -> [f64; 2] {
        let i = 2 * (k.clamp(1, self.harmonics) - 1);
        self.axes
            .each_ref()
            .map(|a| a.coefficients[i].hypot(a.coefficients[i + 1]))
    }

    /// `s(phi)` (px) at a smooth-corrected position; zero until fitted.
    pub fn estimate(&self, x_px: f64, y_px: f64) -> [f64; 2] {
        if !self.fitted || !x_px.is_finite() || !y_px.is_finite() {
            return [0.0, 0.0];
        }
        let mut buf = [0.0; 2 * MAX_HARMONICS];
        let sx = self.axes[0].value(basis(x_px, self.harmonics, &mut buf));
        let sy = self.axes[1].value(basis(y_px, self.harmonics, &mut buf));
        [sx, sy]
    }

    /// `x_hat = x_s - s_x(phi(x_s))` (and y) from the smooth-corrected position `x_s`.
    pub fn correct(&self, x_px: f64, y_px: f64) -> (f64, f64) {
        let [sx, sy] = self.estimate(x_px, y_px);
        (x_px - sx, y_px - sy)
    }

    /// Learn one sample: `residual` is the smooth map's residual `e - E[Y | X]` (px) at the
    /// smooth-corrected position. O(H^2). A non-finite input is refused and counted.
    pub fn learn(&mut self, x_px: f64, y_px: f64, residual: [f64; 2]) -> bool {
        self.add(x_px, y_px, residual, 1.0)
    }

    fn add(&mut self, x_px: f64, y_px: f64, residual: [f64; 2], weight: f64) -> bool {
        if !(x_px.is_finite() && y_px.is_finite() && residual.iter().all(|r| r.is_finite())) {
            self.counters.rejected += 1;
            return false;
        }
        let mut buf = [0.0; 2 * MAX_HARMONICS];
        let h = self.harmonics;
        self.axes[0].add(basis(x_px, h, &mut buf), residual[0], weight);
        self.axes[1].add(basis(y_px, h, &mut buf), residual[1], weight);
        self.counters.learned += 1;
        true
    }

    /// Seed the normal equations with prior coefficients worth `weight` samples spread evenly
    /// over the phase circle (each basis function has mean square 1/2 there, so the prior
    /// adds `weight / 2` on the diagonal and `weight / 2 c` to the right-hand side), then refit.
    pub fn add_prior(&mut self, coefficients: [&[f64]; 2], weight: f64) -> bool {
        let m = 2 * self.harmonics;
        if !(weight.is_finite() && weight > 0.0)
            || coefficients
                .iter()
                .any(|c| c.len() != m || c.iter().any(|v| !v.is_finite()))
        {
            return false;
        }
        for (axis, c) in self.axes.iter_mut().zip(coefficients) {
            for (i, ci) in c.iter().enumerate() {
                axis.normal[i * m + i] += 0.5 * weight;
                axis.rhs[i] += 0.5 * weight * ci;
            }
            axis.sum_squares += 0.5 * weight * c.iter().map(|v| v * v).sum::<f64>();
            axis.weight += weight;
        }
        self.refit()
    }

    /// Solve the normal equations once enough samples are in (closed form, O(H^3)). A failed
    /// solve keeps the previous coefficients and is counted. Returns whether the model is fitted.
    pub fn refit(&mut self) -> bool {
        let m = 2 * self.harmonics;
        if self.axes[0].weight < (MIN_SAMPLES_PER_COEFFICIENT * m as u64) as f64 {
            return self.fitted;
        }
        let mut next = self.axes.clone();
        if next.iter_mut().all(Axis::fit) {
            self.axes = next;
            self.fitted = true;
        } else {
            self.counters.fit_failures += 1;
        }
        self.fitted
    }

    /// The state as bytes (checkpoint section `PHAS`): version 1, harmonics `H`, fitted flag
    /// (u8 each), counters learned, rejected, fit_failures (u64 LE), then per axis (f64 LE) the
    /// `2H x 2H` normal matrix, the `2H` right-hand side, the sum of squared targets, the total
    /// weight, the `2H` least-squares and the `2H` applied coefficients.
    pub fn to_bytes(&self) -> Vec<u8> {
        let m = 2 * self.harmonics;
        let mut out = Vec::with_capacity(27 + 2 * 8 * axis_floats(m));
        out.push(BYTES_VERSION);
        out.push(self.harmonics as u8);
        out.push(u8::from(self.fitted));
        for c in [
            self.counters.learned,
            self.counters.rejected,
            self.counters.fit_failures,
        ] {
            out.extend_from_slice(&c.to_le_bytes());
        }
        for a in &self.axes {
            for v in a
                .normal
                .iter()
                .chain(&a.rhs)
                .chain([&a.sum_squares, &a.weight])
                .chain(&a.least_squares)
                .chain(&a.coefficients)
            {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }

    /// Read [`PhaseModel::to_bytes`]; `None` for anything else (wrong version, harmonics out of
    /// range, wrong length, a non-finite number, a fitted flag other than 0 or 1).
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        let (&version, rest) = bytes.split_first()?;
        let (&harmonics, rest) = rest.split_first()?;
        let (&fitted, rest) = rest.split_first()?;
        if version != BYTES_VERSION || fitted > 1 {
            return None;
        }
        let mut model = Self::new(usize::from(harmonics)).ok()?;
        let m = 2 * model.harmonics;
        if rest.len() != 3 * 8 + 2 * 8 * axis_floats(m) {
            return None;
        }
        let (counts, mut floats) = rest.split_at(24);
        let count =
            |i: usize| u64::from_le_bytes(counts[8 * i..8 * i + 8].try_into().unwrap_or([0; 8]));
        model.counters = PhaseCounters {
            learned: count(0),
            rejected: count(1),
            fit_failures: count(2),
        };
        model.fitted = fitted == 1;
        for a in &mut model.axes {
            for v in a
                .normal
                .iter_mut()
                .chain(a.rhs.iter_mut())
                .chain([&mut a.sum_squares, &mut a.weight])
                .chain(a.least_squares.iter_mut())
                .chain(a.coefficients.iter_mut())
            {
                let (head, tail) = floats.split_at(8);
                *v = f64::from_le_bytes(head.try_into().ok()?);
                if !v.is_finite() {
                    return None;
                }
                floats = tail;
            }
        }
        Some(model)
    }

    /// The coefficients as CSV (`protocols/csv-formats.md`, "S-curve coefficients"):
    /// `axis,harmonic,sin_px,cos_px`, one row per axis and harmonic.
    pub fn to_csv(&self) -> String {
        let mut text = String::from("axis,harmonic,sin_px,cos_px\n");
        for (name, a) in ["x", "y"].iter().zip(&self.axes) {
            for k in 0..self.harmonics {
                text.push_str(&format!(
                    "{name},{},{:.9},{:.9}\n",
                    k + 1,
                    a.coefficients[2 * k],
                    a.coefficients[2 * k + 1]
                ));
            }
        }
        text
    }

    /// Coefficients read from [`PhaseModel::to_csv`]'s format: `[x, y]`, each
    /// `[a_1, b_1, ..., a_H, b_H]` with `H` the largest harmonic listed (a harmonic not listed
    /// is zero).
    pub fn coefficients_from_csv(
        table: &crate::support::csvio::CsvTable,
    ) -> Result<[Vec<f64>; 2], crate::support::csvio::CsvError> {
        table.require_rows()?;
        let [axis, harmonic, sin, cos] =
            ["axis", "harmonic", "sin_px", "cos_px"].map(|c| table.require_column(c));
        let (axis, harmonic, sin, cos) = (axis?, harmonic?, sin?, cos?);
        let mut rows = Vec::with_capacity(table.len());
        for row in 0..table.len() {
            let a = match table.text(row, axis) {
                "x" => 0,
                "y" => 1,
                other => return Err(table.invalid(row, format!("axis `{other}`: expected x or y"))),
            };
            let k = table.number(row, harmonic)?;
            if !(k.fract() == 0.0 && (1.0..=MAX_HARMONICS as f64).contains(&k)) {
                return Err(table.invalid(
                    row,
                    format!("harmonic {k}: expected an integer 1 ..= {MAX_HARMONICS}"),
                ));
            }
            rows.push((
                a,
                k as usize,
                table.number(row, sin)?,
                table.number(row, cos)?,
            ));
        }
        let h = rows.iter().map(|r| r.1).max().unwrap_or(1);
        let mut out = [vec![0.0; 2 * h], vec![0.0; 2 * h]];
        for (a, k, s, c) in rows {
            out[a][2 * (k - 1)] = s;
            out[a][2 * (k - 1) + 1] = c;
        }
        Ok(out)
    }
}

/// Where the S-curve coefficients of a distortion grid are written and looked for:
/// `GRID.s-curve.csv` beside `GRID.csv` (`protocols/csv-formats.md`, "S-curve coefficients").
pub fn s_curve_path(grid: &std::path::Path) -> std::path::PathBuf {
    grid.with_extension("s-curve.csv")
}

impl PhaseModel {
    /// A model of `harmonics` harmonics seeded with the coefficients of an S-curve CSV worth
    /// `weight` samples ([`PhaseModel::add_prior`]); harmonics beyond `harmonics` in the file
    /// are left out, missing ones are zero.
    pub fn seeded_from_csv(
        harmonics: usize,
        path: &std::path::Path,
        weight: f64,
    ) -> Result<Self, crate::support::csvio::CsvError> {
        let table = crate::support::csvio::CsvTable::read(path)?;
        let read = Self::coefficients_from_csv(&table)?;
        let mut model = Self::new(harmonics.clamp(1, MAX_HARMONICS))
            .map_err(|e| table.invalid(0, e.to_string()))?;
        let m = 2 * model.harmonics;
        let c = read.map(|mut v| {
            v.resize(m, 0.0);
            v
        });
        model.add_prior([&c[0], &c[1]], weight);
        Ok(model)
    }
}

/// What [`backfit`] found.
#[derive(Debug, Clone)]
pub struct Backfit {
    /// The phase term fitted on the last smooth residuals.
    pub model: PhaseModel,
    /// The smooth map's targets `e_i - s(phi_i)` (px) of the last sweep, for its final fit
    /// (empty from the streaming calibrate, which never holds the rows).
    pub smooth_targets: Vec<[f64; 2]>,
    /// Sweeps run.
    pub sweeps: usize,
    /// Whether the coefficients moved by less than the tolerance on the last sweep.
    pub converged: bool,
}

/// Offline backfitting of the additive model `e = m(X) + s(phi) + noise`: alternate the smooth
/// fit on `e - s(phi)` (`smooth` returns its fitted values `m(X_i)` at every sample for the given
/// targets: eq 20-21 evaluated at the samples) and the phase fit on `e - m(X)`, until no
/// coefficient moves by more than `tolerance_px` (or `max_sweeps`). `positions` are where the
/// phase is taken (the reference positions `x' - e`), `errors` the error profile `e`
/// (eq 25-26).
pub fn backfit(
    positions: &[(f64, f64)],
    errors: &[[f64; 2]],
    harmonics: usize,
    mut smooth: impl FnMut(&[[f64; 2]]) -> Vec<[f64; 2]>,
    tolerance_px: f64,
    max_sweeps: usize,
) -> Result<Backfit, HarmonicsError> {
    let mut model = PhaseModel::new(harmonics)?;
    let mut targets: Vec<[f64; 2]> = errors.to_vec();
    let mut sweeps = 0;
    let mut converged = false;
    while sweeps < max_sweeps.max(1) {
        sweeps += 1;
        let fitted = smooth(&targets);
        let mut next = PhaseModel::new(harmonics)?;
        for ((&(x, y), e), m) in positions.iter().zip(errors).zip(&fitted) {
            next.learn(x, y, [e[0] - m[0], e[1] - m[1]]);
        }
        next.refit();
        let moved = (0..2)
            .flat_map(|a| {
                model
                    .coefficients(a)
                    .iter()
                    .zip(next.coefficients(a))
                    .map(|(p, q)| (p - q).abs())
                    .collect::<Vec<_>>()
            })
            .fold(0.0, f64::max);
        targets = positions
            .iter()
            .zip(errors)
            .map(|(&(x, y), e)| {
                let s = next.estimate(x, y);
                [e[0] - s[0], e[1] - s[1]]
            })
            .collect();
        model = next;
        if moved < tolerance_px {
            converged = true;
            break;
        }
    }
    Ok(Backfit {
        model,
        smooth_targets: targets,
        sweeps,
        converged,
    })
}

/// Samples above which the offline backfit's smooth part is the bounded model (O(n) per
/// sweep, position only) instead of the exact GRNN (O(n^2) per sweep, every covariate).
pub const BACKFIT_EXACT_MAX_SAMPLES: usize = 20_000;
/// Offline backfit tolerance on the coefficients, px, and most sweeps.
pub const BACKFIT_TOLERANCE_PX: f64 = 1e-6;
/// Most sweeps of the offline backfit.
pub const BACKFIT_MAX_SWEEPS: usize = 30;

/// `calibrate --s-curve`: [`backfit`] with the GRNN of eq 20-21 at `sigma_px` as the smooth
/// part (the bounded model of eq 27-28 above [`BACKFIT_EXACT_MAX_SAMPLES`]). Returns the fit and
/// the samples with the S-curve taken out of their error profile, `e - s(phi)`, for the final
/// smooth estimator to fit.
pub fn backfit_samples(
    samples: &[crate::estimators::interface::Sample],
    scale: crate::estimators::interface::InputScale,
    sigma_px: f64,
    harmonics: usize,
    detector: &crate::measurement::detector::Detector,
) -> Result<(Backfit, Vec<crate::estimators::interface::Sample>), HarmonicsError> {
    use crate::estimators::interface::ErrorEstimator;
    let positions: Vec<(f64, f64)> = samples
        .iter()
        .map(|s| (s.x_meas_px - s.error_px[0], s.y_meas_px - s.error_px[1]))
        .collect();
    let errors: Vec<[f64; 2]> = samples.iter().map(|s| s.error_px).collect();
    let with_targets = |targets: &[[f64; 2]]| -> Vec<crate::estimators::interface::Sample> {
        samples
            .iter()
            .zip(targets)
            .map(|(s, t)| crate::estimators::interface::Sample { error_px: *t, ..*s })
            .collect()
    };
    let smooth = |targets: &[[f64; 2]]| -> Vec<[f64; 2]> {
        let adjusted = with_targets(targets);
        let estimator: Box<dyn ErrorEstimator> = if samples.len() <= BACKFIT_EXACT_MAX_SAMPLES {
            Box::new(crate::estimators::grnn::exact::ExactGrnn::from_samples(
                &adjusted, scale, sigma_px,
            ))
        } else {
            let config = crate::estimators::grnn::online::OnlineGrnnConfig::new(*detector);
            match crate::estimators::grnn::online::OnlineGrnn::new(config, sigma_px) {
                Ok(mut model) => {
                    for s in &adjusted {
                        model.learn(s);
                    }
                    model.refresh();
                    Box::new(model)
                }
                Err(_) => Box::new(crate::estimators::grnn::exact::ExactGrnn::from_samples(
                    &adjusted, scale, sigma_px,
                )),
            }
        };
        samples
            .iter()
            .map(|s| {
                estimator
                    .estimate(s.x_meas_px, s.y_meas_px, &s.covariates)
                    .unwrap_or([0.0, 0.0])
            })
            .collect()
    };
    let fit = backfit(
        &positions,
        &errors,
        harmonics,
        smooth,
        BACKFIT_TOLERANCE_PX,
        BACKFIT_MAX_SWEEPS,
    )?;
    let adjusted = with_targets(&fit.smooth_targets);
    Ok((fit, adjusted))
}

/// One line for the calibrate report: the fitted first harmonic per axis and the sweeps.
pub fn describe_backfit(fit: &Backfit) -> String {
    let a = fit.model.amplitude_px(1);
    format!(
        "calibrate: s-curve ({} harmonics): first harmonic {:.5} px (x), {:.5} px (y); backfitting {} after {} sweeps",
        fit.model.harmonics(),
        a[0],
        a[1],
        if fit.converged { "converged" } else { "stopped without converging" },
        fit.sweeps
    )
}

/// A smooth estimator followed by the phase term: `E[Y | X] + s(phi(x' - E[Y | X]))`, the whole
/// offset that the correction `x_hat = x' - E[Y | X] - s(phi)` removes, for points with no
/// reference or attitude to predict their true position (`calibrate --query`): the phase is the
/// smooth-corrected position's.
pub fn estimate_with_smooth(
    smooth: &dyn crate::estimators::interface::ErrorEstimator,
    phase: &PhaseModel,
    x_meas_px: f64,
    y_meas_px: f64,
    p: &crate::measurement::covariates::Covariates,
) -> Option<[f64; 2]> {
    let m = smooth.estimate(x_meas_px, y_meas_px, p)?;
    let s = phase.estimate(x_meas_px - m[0], y_meas_px - m[1]);
    Some([m[0] + s[0], m[1] + s[1]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::support::rng::SimRng;

    #[test]
    fn pixel_phase_is_zero_at_centres_as_in_the_emulator() {
        assert!(pixel_phase(0.5).abs() < 1e-12);
        assert!(pixel_phase(-255.5).abs() < 1e-12);
        assert!((pixel_phase(1.0) + 0.5).abs() < 1e-12);
        assert!((pixel_phase(3.75) - 0.25).abs() < 1e-12);
    }

    /// Noisy samples of a known series at random positions: the closed-form fit recovers the
    /// coefficients within their standard error `sigma sqrt(2 / n)`.
    #[test]
    fn the_fit_recovers_a_known_series() {
        let truth_x = [0.03, -0.01, 0.0, 0.004, -0.002, 0.0];
        let truth_y = [-0.02, 0.0, 0.005, 0.0, 0.0, 0.001];
        let eval = |c: &[f64], v: f64| -> f64 {
            let phi = pixel_phase(v);
            (0..3)
                .map(|k| {
                    let w = TAU * (k + 1) as f64 * phi;
                    c[2 * k] * w.sin() + c[2 * k + 1] * w.cos()
                })
                .sum()
        };
        let mut rng = SimRng::new(7);
        let mut m = PhaseModel::new(3).unwrap();
        let (n, sigma) = (20_000, 0.05);
        for _ in 0..n {
            let (x, y) = (rng.uniform_in(-512.0, 512.0), rng.uniform_in(-512.0, 512.0));
            let r = [
                eval(&truth_x, x) + sigma * rng.normal(),
                eval(&truth_y, y) + sigma * rng.normal(),
            ];
            assert!(m.learn(x, y, r));
        }
        assert!(m.refit());
        let se = sigma * (2.0 / n as f64).sqrt();
        for (axis, truth) in [truth_x, truth_y].iter().enumerate() {
            for (c, t) in m.coefficients(axis).iter().zip(truth) {
                assert!(
                    (c - t).abs() < 4.0 * se,
                    "axis {axis}: {c} vs {t} (se {se})"
                );
            }
        }
        // Applying it: at x = 2.25 (phase -0.25) the x term is -0.03 + cos terms.
        let s = m.estimate(2.25, 0.5);
        assert!((s[0] - eval(&truth_x, 2.25)).abs() < 5e-3);
    }

    /// The S-curve of a centre-of-mass centroid over a 3-pixel window (Gaussian PSF, sigma 0.7
    /// px, pixel `i` covering `[i, i + 1)`) at noiseless, evenly spread phases: the least-squares
    /// series matches the Fourier coefficients computed by direct quadrature, an independent
    /// oracle, and three harmonics leave less of the curve than one (the window truncation adds
    /// a sawtooth of slowly falling harmonics).
    #[test]
    fn a_truncated_window_s_curve_is_fitted_by_its_quadrature_coefficients() {
        let erf = |x: f64| -> f64 {
            // Abramowitz-Stegun 7.1.26 is too coarse here; integrate the Gaussian instead.
            let n = 2000;
            let h = x / n as f64;
            let f = |t: f64| (-t * t).exp();
            let mut s = f(0.0) + f(x);
            for k in 1..n {
                s += if k % 2 == 1 { 4.0 } else { 2.0 } * f(k as f64 * h);
            }
            s * h / 3.0 * 2.0 / std::f64::consts::PI.sqrt()
        };
        let psf = 0.7;
        let cdf = |t: f64| 0.5 * (1.0 + erf(t / (psf * std::f64::consts::SQRT_2)));
        // Centroid error of a star at x0 (pixel centres at i + 1/2).
        let s_curve = |x0: f64| -> f64 {
            let c = x0.floor();
            let (mut num, mut den) = (0.0, 0.0);
            for i in [c - 1.0, c, c + 1.0] {
                let f = cdf(i + 1.0 - x0) - cdf(i - x0);
                num += (i + 0.5) * f;
                den += f;
            }
            num / den - x0
        };
        let n = 400;
        let xs: Vec<f64> = (0..n).map(|k| 7.0 + (k as f64 + 0.5) / n as f64).collect();
        let values: Vec<f64> = xs.iter().map(|&x| s_curve(x)).collect();
        let quadrature = |k: usize| -> (f64, f64) {
            let (mut a, mut b) = (0.0, 0.0);
            for (x, v) in xs.iter().zip(&values) {
                let w = TAU * k as f64 * pixel_phase(*x);
                a += 2.0 * v * w.sin() / n as f64;
                b += 2.0 * v * w.cos() / n as f64;
            }
            (a, b)
        };
        let rms_left = |h: usize| -> f64 {
            let mut m = PhaseModel::new(h).unwrap();
            for (x, v) in xs.iter().zip(&values) {
                m.learn(*x, *x, [*v, 0.0]);
            }
            assert!(m.refit());
            for k in 1..=h {
                let (a, b) = quadrature(k);
                let c = m.least_squares_coefficients(0);
                assert!((c[2 * (k - 1)] - a).abs() < 1e-9 && (c[2 * k - 1] - b).abs() < 1e-9);
            }
            let sum: f64 = xs
                .iter()
                .zip(&values)
                .map(|(x, v)| (v - m.estimate(*x, 0.0)[0]).powi(2))
                .sum();
            (sum / n as f64).sqrt()
        };
        let total = (values.iter().map(|v| v * v).sum::<f64>() / n as f64).sqrt();
        let (one, three) = (rms_left(1), rms_left(3));
        eprintln!(
            "truncated-window S-curve {total:.4} px RMS: {:.2} left by one harmonic, {:.2} by three",
            one / total,
            three / total
        );
        assert!(total > 0.02, "an S-curve of {total} px");
        assert!(
            three < 0.8 * one && one < total,
            "{total} -> {one} (H=1) -> {three} (H=3)"
        );
    }

    /// The shrinkage against an oracle of known truth: over 200 noise-only data sets the
    /// applied coefficients' mean squared error is well below the least-squares one (expected
    /// 0.22 of it), while a harmonic 20 standard errors strong is kept within 1%.
    #[test]
    fn noise_only_harmonics_are_shrunk_and_real_ones_kept() {
        let mut rng = SimRng::new(5);
        let (mut mse_ls, mut mse_applied) = (0.0, 0.0);
        for _ in 0..200 {
            let mut m = PhaseModel::new(2).unwrap();
            for _ in 0..400 {
                let (x, y) = (rng.uniform_in(-50.0, 50.0), rng.uniform_in(-50.0, 50.0));
                m.learn(x, y, [0.05 * rng.normal(), 0.05 * rng.normal()]);
            }
            assert!(m.refit());
            for axis in 0..2 {
                mse_ls += m
                    .least_squares_coefficients(axis)
                    .iter()
                    .map(|c| c * c)
                    .sum::<f64>();
                mse_applied += m.coefficients(axis).iter().map(|c| c * c).sum::<f64>();
            }
        }
        assert!(mse_applied < 0.4 * mse_ls, "{mse_applied} vs {mse_ls}");
        let mut m = PhaseModel::new(1).unwrap();
        let (n, sigma) = (5000, 0.05);
        let amplitude = 20.0 * sigma * (2.0 / n as f64).sqrt();
        for _ in 0..n {
            let x = rng.uniform_in(-50.0, 50.0);
            let r = amplitude * (TAU * pixel_phase(x)).sin() + sigma * rng.normal();
            m.learn(x, x, [r, sigma * rng.normal()]);
        }
        assert!(m.refit());
        let (ls, applied) = (m.least_squares_coefficients(0)[0], m.coefficients(0)[0]);
        assert!(applied < ls && applied > 0.99 * ls, "{applied} vs {ls}");
    }

    #[test]
    fn too_few_samples_or_degenerate_phases_do_not_fit() {
        let mut m = PhaseModel::new(2).unwrap();
        for _ in 0..10 {
            m.learn(0.5, 0.5, [0.01, 0.01]);
        }
        assert!(!m.refit());
        assert_eq!(m.estimate(0.3, 0.3), [0.0, 0.0]);
        // Every sample at the same phase: the normal equations are singular.
        for k in 0..1000 {
            m.learn(f64::from(k) + 0.25, f64::from(k) + 0.25, [0.01, 0.01]);
        }
        assert!(!m.refit());
        assert_eq!(m.counters().fit_failures, 1);
        assert!(!m.learn(f64::NAN, 0.0, [0.0, 0.0]));
        assert!(!m.learn(0.0, 0.0, [f64::INFINITY, 0.0]));
        assert_eq!(m.counters().rejected, 2);
        assert!(PhaseModel::new(0).is_err() && PhaseModel::new(MAX_HARMONICS + 1).is_err());
    }

    fn trained() -> PhaseModel {
        let mut rng = SimRng::new(3);
        let mut m = PhaseModel::new(2).unwrap();
        for _ in 0..2000 {
            let x = rng.uniform_in(-100.0, 100.0);
            let y = rng.uniform_in(-100.0, 100.0);
            let r = [
                0.03 * (TAU * pixel_phase(x)).sin() + 0.01 * rng.normal(),
                0.01 * rng.normal(),
            ];
            m.learn(x, y, r);
        }
        m.learn(f64::NAN, 0.0, [0.0; 2]);
        assert!(m.refit());
        m
    }

    #[test]
    fn bytes_round_trip_and_learning_continues_identically() {
        let mut a = trained();
        let mut b = PhaseModel::from_bytes(&a.to_bytes()).unwrap();
        assert_eq!(a, b);
        for k in 0..100 {
            let v = f64::from(k) * 0.37;
            a.learn(v, -v, [0.001, 0.002]);
            b.learn(v, -v, [0.001, 0.002]);
        }
        a.refit();
        b.refit();
        assert_eq!(a.to_bytes(), b.to_bytes());
    }

    #[test]
    fn corrupted_bytes_are_refused() {
        let good = trained().to_bytes();
        assert!(PhaseModel::from_bytes(&[]).is_none());
        assert!(PhaseModel::from_bytes(&good[..good.len() - 1]).is_none());
        let mut longer = good.clone();
        longer.push(0);
        assert!(PhaseModel::from_bytes(&longer).is_none());
        for (index, value) in [(0, 2u8), (1, 0), (1, 9), (2, 7)] {
            let mut bad = good.clone();
            bad[index] = value;
            assert!(
                PhaseModel::from_bytes(&bad).is_none(),
                "byte {index} = {value}"
            );
        }
        // A NaN coefficient.
        let mut bad = good.clone();
        let at = good.len() - 8;
        bad[at..].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(PhaseModel::from_bytes(&bad).is_none());
        // Harmonics changed with a consistent length for the new count is still refused
        // unless the length matches exactly.
        let mut bad = good;
        bad[1] = 3;
        assert!(PhaseModel::from_bytes(&bad).is_none());
    }

    #[test]
    fn csv_round_trip_and_prior() {
        let a = trained();
        let path = std::path::Path::new("s-curve.csv");
        let table = crate::support::csvio::CsvTable::parse(path, &a.to_csv()).unwrap();
        let c = PhaseModel::coefficients_from_csv(&table).unwrap();
        for (axis, read) in c.iter().enumerate() {
            for (p, q) in read.iter().zip(a.coefficients(axis)) {
                assert!((p - q).abs() < 1e-8);
            }
        }
        let mut seeded = PhaseModel::new(2).unwrap();
        assert!(seeded.add_prior([&c[0], &c[1]], 1000.0));
        let s = seeded.estimate(2.25, 0.0);
        let t = a.estimate(2.25, 0.0);
        assert!((s[0] - t[0]).abs() < 1e-8, "{s:?} vs {t:?}");
        let bad =
            crate::support::csvio::CsvTable::parse(path, "axis,harmonic,sin_px,cos_px\nz,1,0,0\n")
                .unwrap();
        assert!(PhaseModel::coefficients_from_csv(&bad).is_err());
        let bad = crate::support::csvio::CsvTable::parse(
            path,
            "axis,harmonic,sin_px,cos_px\nx,0.5,0,0\n",
        )
        .unwrap();
        assert!(PhaseModel::coefficients_from_csv(&bad).is_err());
    }

    /// Backfitting an additive model with a smooth part (a plane) and an S-curve: a plane fit
    /// as the smoother, and both parts come back.
    #[test]
    fn backfitting_separates_a_smooth_field_from_the_s_curve() {
        let mut rng = SimRng::new(11);
        let n = 5000;
        let pos: Vec<(f64, f64)> = (0..n)
            .map(|_| (rng.uniform_in(-500.0, 500.0), rng.uniform_in(-500.0, 500.0)))
            .collect();
        // e = m + s(phi(x_true)) + noise at true (reference) positions.
        let errors: Vec<[f64; 2]> = pos
            .iter()
            .map(|&(x, y)| {
                let m = [1e-4 * x + 0.05, -2e-4 * y];
                let s = [0.03 * (TAU * pixel_phase(x)).sin(), 0.0];
                [
                    m[0] + s[0] + 0.01 * rng.normal(),
                    m[1] + s[1] + 0.01 * rng.normal(),
                ]
            })
            .collect();
        // The smoother: least-squares plane per axis (an independent, exact fit of the smooth
        // part's family).
        let p2 = pos.clone();
        let plane = move |t: &[[f64; 2]]| -> Vec<[f64; 2]> {
            let mut out = vec![[0.0; 2]; t.len()];
            for a in 0..2 {
                let mut nm = [0.0; 9];
                let mut r = [0.0; 3];
                for (&(x, y), v) in p2.iter().zip(t) {
                    let f = [1.0, x, y];
                    for i in 0..3 {
                        r[i] += f[i] * v[a];
                        for j in 0..3 {
                            nm[3 * i + j] += f[i] * f[j];
                        }
                    }
                }
                let c = solve_spd(&nm, &r).unwrap();
                for (o, &(x, y)) in out.iter_mut().zip(&p2) {
                    o[a] = c[0] + c[1] * x + c[2] * y;
                }
            }
            out
        };
        let fit = backfit(&pos, &errors, 2, plane, 1e-7, 20).unwrap();
        assert!(fit.converged, "{} sweeps", fit.sweeps);
        let c = fit.model.coefficients(0);
        assert!((c[0] - 0.03).abs() < 1e-3, "{c:?}");
        assert!(fit.model.amplitude_px(1)[1] < 1e-3);
    }
}
