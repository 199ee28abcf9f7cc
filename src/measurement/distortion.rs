//! Truth distortion fields `F(x, y, p)` of eq 12-13, the covariate vector `p` (eq 22), and the
//! distortion grid file of docs/design.md ("File formats every tool shares").
//!
//! All lengths are pixels in the pixel frame of docs/design.md. A field returns `d = (F1, F2)`,
//! what the tracker adds at a true position: `measured = true + d + noise`.

use crate::measurement::covariates::Covariates;
use crate::measurement::detector::Detector;
use crate::support::csvio::{CsvError, CsvTable, CsvWriter};
use crate::support::polynomial::legendre;
use crate::support::rng::SimRng;
use std::f64::consts::PI;
use std::path::Path;

/// A distortion field over the detector.
pub trait DistortionField {
    /// `(F1, F2)` in pixels at the true position `(x_px, y_px)` with covariates `p`.
    fn offset_px(&self, x_px: f64, y_px: f64, p: &Covariates) -> [f64; 2];
}

/// Built-in smooth distortion shapes (no covariate dependence), each scaled so that the largest
/// `max(|F1|, |F2|)` over the detector is `amplitude_px`.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// The pinned reproduction pattern (docs/reproduce.md): `F1 = A sin(pi u) cos(pi v / 2)`,
    /// `F2 = A sin(pi v) cos(pi u / 2)`, `u = x_px / half`, `v = y_px / half`.
    Paper,
    /// An oscillating radial polynomial, `dr = c (r^3 - 1.6 r^5 + 0.55 r^7)` along the radius
    /// with `r` the radius over the half side: barrel near the centre, pincushion at the edge.
    Radial,
    /// Random low-order 2-D Legendre terms (total degree 1..=4) with the given seed.
    Legendre(u64),
}

impl Shape {
    /// Parse `paper`, `radial` or `legendre[:SEED]`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "paper" => Some(Self::Paper),
            "radial" => Some(Self::Radial),
            "legendre" => Some(Self::Legendre(1)),
            _ => text
                .strip_prefix("legendre:")
                .and_then(|s| s.parse().ok())
                .map(Self::Legendre),
        }
    }

    /// The name `parse` accepts.
    pub fn name(&self) -> String {
        match self {
            Self::Paper => "paper".into(),
            Self::Radial => "radial".into(),
            Self::Legendre(seed) => format!("legendre:{seed}"),
        }
    }
}

/// A built-in shape on a given detector with a given worst-case amplitude.
#[derive(Debug, Clone)]
pub struct ShapeField {
    shape: Shape,
    half_px: f64,
    scale: f64,
    legendre_coefficients: Vec<(usize, usize, f64, f64)>,
}

impl ShapeField {
    /// The field of `shape` on `detector`, scaled to a worst case of `amplitude_px`.
    pub fn new(shape: Shape, detector: &Detector, amplitude_px: f64) -> Self {
        let legendre_coefficients = match shape {
            Shape::Legendre(seed) => {
                let mut rng = SimRng::substream(seed, 0x1E6E);
                let mut terms = Vec::new();
                for degree in 1..=4 {
                    for i in 0..=degree {
                        let j = degree - i;
                        terms.push((i, j, rng.normal(), rng.normal()));
                    }
                }
                terms
            }
            _ => Vec::new(),
        };
        let mut field = Self {
            shape,
            half_px: detector.half_extent_px(),
            scale: 1.0,
            legendre_coefficients,
        };
        // Normalise on a fine grid (201 x 201) so the worst case is the stated amplitude.
        let mut worst: f64 = 0.0;
        let steps = 200;
        for iy in 0..=steps {
            for ix in 0..=steps {
                let u = -1.0 + 2.0 * ix as f64 / steps as f64;
                let v = -1.0 + 2.0 * iy as f64 / steps as f64;
                let [a, b] = field.unit_shape(u, v);
                worst = worst.max(a.abs()).max(b.abs());
            }
        }
        field.scale = if worst > 0.0 {
            amplitude_px / worst
        } else {
            0.0
        };
        field
    }

    /// The shape this field was built from.
    pub fn shape(&self) -> &Shape {
        &self.shape
    }

    fn unit_shape(&self, u: f64, v: f64) -> [f64; 2] {
        match self.shape {
            Shape::Paper => [
                (PI * u).sin() * (PI * v / 2.0).cos(),
                (PI * v).sin() * (PI * u / 2.0).cos(),
            ],
            Shape::Radial => {
                let r2 = u * u + v * v;
                // dr / r as a polynomial in r^2, so the field is smooth at the centre.
                let k = r2 - 1.6 * r2 * r2 + 0.55 * r2 * r2 * r2;
                [k * u, k * v]
            }
            Shape::Legendre(_) => {
                let (mut f1, mut f2) = (0.0, 0.0);
                for &(i, j, c1, c2) in &self.legendre_coefficients {
                    let basis = legendre(i, u) * legendre(j, v);
                    f1 += c1 * basis;
                    f2 += c2 * basis;
                }
                [f1, f2]
            }
        }
    }
}

impl DistortionField for ShapeField {
    fn offset_px(&self, x_px: f64, y_px: f64, _p: &Covariates) -> [f64; 2] {
        let [a, b] = self.unit_shape(x_px / self.half_px, y_px / self.half_px);
        [self.scale * a, self.scale * b]
    }
}

/// Effective sample count and standard error per axis at a point: what an estimator reports
/// beside its estimate, and what the distortion grid file carries per node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Uncertainty {
    pub n_eff: f64,
    pub se_px: [f64; 2],
}

/// A distortion map on a regular grid (`x_px,y_px,dx_px,dy_px`), interpolated bicubically
/// (Catmull-Rom) between nodes and held at the edge value outside the grid; optionally with each
/// node's effective sample count and standard error (`n_eff,se_x_px,se_y_px`,
/// `protocols/csv-formats.md` §3).
#[derive(Debug, Clone, PartialEq)]
pub struct DistortionGrid {
    x0: f64,
    y0: f64,
    step: f64,
    nx: usize,
    ny: usize,
    /// Row-major (`iy * nx + ix`) offsets.
    values: Vec<[f64; 2]>,
    /// Per node, same order as `values`, when the grid carries it.
    uncertainty: Option<Vec<Uncertainty>>,
}

/// The optional uncertainty columns of a grid (`protocols/csv-formats.md` §3).
pub const UNCERTAINTY_COLUMNS: [&str; 3] = ["n_eff", "se_x_px", "se_y_px"];

impl DistortionGrid {
    /// A grid with nodes at `x0 + ix * step`, `y0 + iy * step`; `values` row-major.
    pub fn new(x0: f64, y0: f64, step: f64, nx: usize, ny: usize, values: Vec<[f64; 2]>) -> Self {
        Self {
            x0,
            y0,
            step,
            nx,
            ny,
            values,
            uncertainty: None,
        }
    }

    /// The same grid carrying one [`Uncertainty`] per node (row-major, as [`Self::nodes`]);
    /// `None` when the count does not match or a value is negative or not finite.
    pub fn with_uncertainty(mut self, per_node: Vec<Uncertainty>) -> Option<Self> {
        let valid = |u: &Uncertainty| {
            u.n_eff.is_finite()
                && u.n_eff >= 0.0
                && u.se_px.iter().all(|s| s.is_finite() && *s >= 0.0)
        };
        if per_node.len() != self.values.len() || !per_node.iter().all(valid) {
            return None;
        }
        self.uncertainty = Some(per_node);
        Some(self)
    }

    /// Each node's effective sample count and standard error, when the grid carries them.
    pub fn uncertainty(&self) -> Option<&[Uncertainty]> {
        self.uncertainty.as_deref()
    }

    /// Sample a field at the nodes of a grid covering the whole detector with a step of at most
    /// `max_step_px` (nodes at both edges).
    pub fn sample(
        detector: &Detector,
        max_step_px: f64,
        mut f: impl FnMut(f64, f64) -> [f64; 2],
    ) -> Self {
        let half = detector.half_extent_px();
        let intervals = ((2.0 * half) / max_step_px).ceil().max(1.0) as usize;
        let step = 2.0 * half / intervals as f64;
        let n = intervals + 1;
        let mut values = Vec::with_capacity(n * n);
        for iy in 0..n {
            for ix in 0..n {
                values.push(f(-half + ix as f64 * step, -half + iy as f64 * step));
            }
        }
        Self::new(-half, -half, step, n, n, values)
    }

    /// Grid spacing in pixels.
    pub fn step_px(&self) -> f64 {
        self.step
    }

    /// Nodes along x and y.
    pub fn dimensions(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    /// Node positions and values, row-major.
    pub fn nodes(&self) -> impl Iterator<Item = (f64, f64, [f64; 2])> + '_ {
        self.values.iter().enumerate().map(|(k, v)| {
            let (ix, iy) = (k % self.nx, k / self.nx);
            (
                self.x0 + ix as f64 * self.step,
                self.y0 + iy as f64 * self.step,
                *v,
            )
        })
    }

    fn node(&self, ix: isize, iy: isize) -> [f64; 2] {
        let ix = ix.clamp(0, self.nx as isize - 1) as usize;
        let iy = iy.clamp(0, self.ny as isize - 1) as usize;
        self.values[iy * self.nx + ix]
    }

    /// Interpolated offset at `(x_px, y_px)`.
    pub fn interpolate(&self, x_px: f64, y_px: f64) -> [f64; 2] {
        let max_x = (self.nx - 1) as f64;
        let max_y = (self.ny - 1) as f64;
        let gx = ((x_px - self.x0) / self.step).clamp(0.0, max_x);
        let gy = ((y_px - self.y0) / self.step).clamp(0.0, max_y);
        let (fx, fy) = (
            gx.floor().min(max_x - 1.0).max(0.0),
            gy.floor().min(max_y - 1.0).max(0.0),
        );
        let (tx, ty) = (gx - fx, gy - fy);
        let (ix, iy) = (fx as isize, fy as isize);
        let wx = catmull_rom_weights(tx);
        let wy = catmull_rom_weights(ty);
        let mut out = [0.0; 2];
        for (j, wyj) in wy.iter().enumerate() {
            for (i, wxi) in wx.iter().enumerate() {
                let v = self.node(ix + i as isize - 1, iy + j as isize - 1);
                out[0] += wyj * wxi * v[0];
                out[1] += wyj * wxi * v[1];
            }
        }
        out
    }

    /// Read a grid CSV (docs/design.md format); the nodes must form a complete regular grid.
    pub fn read_csv(path: &Path) -> Result<Self, CsvError> {
        let table = CsvTable::read(path)?;
        Self::from_table(&table)
    }

    /// Build a grid from a parsed CSV table.
    pub fn from_table(table: &CsvTable) -> Result<Self, CsvError> {
        table.require_rows()?;
        let cols = ["x_px", "y_px", "dx_px", "dy_px"].map(|c| table.require_column(c));
        let [cx, cy, cdx, cdy] =
            [&cols[0], &cols[1], &cols[2], &cols[3]].map(|c| c.as_ref().ok().copied());
        let (Some(cx), Some(cy), Some(cdx), Some(cdy)) = (cx, cy, cdx, cdy) else {
            for c in cols {
                c?;
            }
            return Err(table.invalid(0, "missing columns"));
        };
        // The uncertainty columns are optional, but all three or none.
        let extra = UNCERTAINTY_COLUMNS.map(|c| table.column(c));
        let extra = if extra.iter().any(Option::is_some) {
            let mut cols = [0; 3];
            for (slot, name) in cols.iter_mut().zip(UNCERTAINTY_COLUMNS) {
                *slot = table.require_column(name)?;
            }
            Some(cols)
        } else {
            None
        };
        let mut points = Vec::with_capacity(table.len());
        for row in 0..table.len() {
            let uncertainty = match extra {
                Some([cn, csx, csy]) => {
                    let u = Uncertainty {
                        n_eff: table.number(row, cn)?,
                        se_px: [table.number(row, csx)?, table.number(row, csy)?],
                    };
                    if u.n_eff < 0.0 || u.se_px.iter().any(|s| *s < 0.0) {
                        return Err(
                            table.invalid(row, "n_eff, se_x_px and se_y_px must not be negative")
                        );
                    }
                    Some(u)
                }
                None => None,
            };
            points.push((
                table.number(row, cx)?,
                table.number(row, cy)?,
                [table.number(row, cdx)?, table.number(row, cdy)?],
                row,
                uncertainty,
            ));
        }
        let mut xs: Vec<f64> = points.iter().map(|p| p.0).collect();
        let mut ys: Vec<f64> = points.iter().map(|p| p.1).collect();
        for v in [&mut xs, &mut ys] {
            v.sort_by(f64::total_cmp);
            v.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
        }
        let (nx, ny) = (xs.len(), ys.len());
        if nx < 2 || ny < 2 {
            return Err(table.invalid(
                0,
                "a distortion grid needs at least 2 distinct x and 2 distinct y values",
            ));
        }
        let step = xs[1] - xs[0];
        let regular = |v: &[f64]| {
            v.windows(2)
                .all(|w| ((w[1] - w[0]) - step).abs() < 1e-6 * step.max(1.0))
        };
        if !regular(&xs) || !regular(&ys) {
            return Err(table.invalid(
                0,
                format!("grid nodes are not evenly spaced with one step (first x step {step} px)"),
            ));
        }
        if points.len() != nx * ny {
            return Err(table.invalid(
                0,
                format!(
                    "{} rows but a complete {nx} x {ny} grid has {}",
                    points.len(),
                    nx * ny
                ),
            ));
        }
        let mut values = vec![[f64::NAN; 2]; nx * ny];
        let blank = Uncertainty {
            n_eff: 0.0,
            se_px: [0.0; 2],
        };
        let mut uncertainty = extra.map(|_| vec![blank; nx * ny]);
        for (x, y, d, row, u) in points {
            let ix = ((x - xs[0]) / step).round() as usize;
            let iy = ((y - ys[0]) / step).round() as usize;
            let slot = &mut values[iy * nx + ix];
            if !slot[0].is_nan() {
                return Err(table.invalid(row, format!("node ({x}, {y}) appears twice")));
            }
            *slot = d;
            if let (Some(all), Some(u)) = (uncertainty.as_mut(), u) {
                all[iy * nx + ix] = u;
            }
        }
        let mut grid = Self::new(xs[0], ys[0], step, nx, ny, values);
        grid.uncertainty = uncertainty;
        Ok(grid)
    }

    /// The grid as CSV text, with the uncertainty columns when the grid carries them
    /// (`n_eff` to 3 decimals, standard errors to 8).
    pub fn to_csv(&self) -> String {
        let mut header = vec!["x_px", "y_px", "dx_px", "dy_px"];
        if self.uncertainty.is_some() {
            header.extend(UNCERTAINTY_COLUMNS);
        }
        let mut w = CsvWriter::with_header(&header);
        for (k, (x, y, d)) in self.nodes().enumerate() {
            let mut fields = vec![
                format!("{x:.6}"),
                format!("{y:.6}"),
                format!("{:.6}", d[0]),
                format!("{:.6}", d[1]),
            ];
            if let Some(u) = self.uncertainty.as_ref().and_then(|u| u.get(k)) {
                fields.push(format!("{:.3}", u.n_eff));
                fields.push(format!("{:.8}", u.se_px[0]));
                fields.push(format!("{:.8}", u.se_px[1]));
            }
            w.raw_row(&fields);
        }
        w.finish()
    }
}

/// Catmull-Rom weights for the four nodes around a fraction `t` in [0, 1].
fn catmull_rom_weights(t: f64) -> [f64; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ]
}

impl DistortionField for DistortionGrid {
    fn offset_px(&self, x_px: f64, y_px: f64, _p: &Covariates) -> [f64; 2] {
        self.interpolate(x_px, y_px)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_shape_matches_the_pinned_formula() {
        let d = Detector::default();
        let f = ShapeField::new(Shape::Paper, &d, 0.1);
        let p = Covariates::default();
        for (x, y) in [(128.0, 0.0), (-200.0, 50.0), (13.0, -77.0)] {
            let (u, v) = (x / 256.0, y / 256.0);
            let want = [
                0.1 * (PI * u).sin() * (PI * v / 2.0).cos(),
                0.1 * (PI * v).sin() * (PI * u / 2.0).cos(),
            ];
            let got = f.offset_px(x, y, &p);
            assert!((got[0] - want[0]).abs() < 1e-15 && (got[1] - want[1]).abs() < 1e-15);
        }
        for shape in [Shape::Radial, Shape::Legendre(3)] {
            let f = ShapeField::new(shape, &d, 0.1);
            let mut worst: f64 = 0.0;
            for i in 0..=100 {
                for j in 0..=100 {
                    let o = f.offset_px(-256.0 + 5.12 * i as f64, -256.0 + 5.12 * j as f64, &p);
                    worst = worst.max(o[0].abs()).max(o[1].abs());
                }
            }
            assert!((worst - 0.1).abs() < 0.002, "{worst}");
        }
        assert_eq!(Shape::parse("legendre:9"), Some(Shape::Legendre(9)));
        assert_eq!(Shape::parse("nope"), None);
    }

    #[test]
    fn grid_reproduces_smooth_fields_and_round_trips_through_csv() {
        let d = Detector::default();
        // Catmull-Rom reproduces polynomials of degree 2 in each variable exactly.
        let cubic = |x: f64, y: f64| {
            [
                1e-7 * x * x * y - 1e-4 * x,
                3e-6 * y * y + 1e-9 * x * x * y * y,
            ]
        };
        let grid = DistortionGrid::sample(&d, 8.0, cubic);
        assert_eq!(grid.dimensions(), (65, 65));
        for (x, y) in [(3.3, -7.1), (100.25, 60.5), (-200.0, 199.9)] {
            let got = grid.interpolate(x, y);
            let want = cubic(x, y);
            assert!(
                (got[0] - want[0]).abs() < 1e-9 && (got[1] - want[1]).abs() < 1e-9,
                "{got:?} {want:?}"
            );
        }
        let table = CsvTable::parse(Path::new("g.csv"), &grid.to_csv()).unwrap();
        let back = DistortionGrid::from_table(&table).unwrap();
        assert_eq!(back.dimensions(), grid.dimensions());
        assert!((back.interpolate(10.0, 10.0)[0] - grid.interpolate(10.0, 10.0)[0]).abs() < 1e-6);
        // The optional uncertainty columns: written, read back, all three or none.
        let per_node: Vec<Uncertainty> = (0..65 * 65)
            .map(|k| Uncertainty {
                n_eff: k as f64 / 7.0,
                se_px: [1e-4 * (k % 13) as f64, 2.5e-3],
            })
            .collect();
        let with = grid.clone().with_uncertainty(per_node.clone()).unwrap();
        let text = with.to_csv();
        assert!(text.starts_with("x_px,y_px,dx_px,dy_px,n_eff,se_x_px,se_y_px\n"));
        let back = DistortionGrid::from_table(&CsvTable::parse(Path::new("u.csv"), &text).unwrap())
            .unwrap();
        for (a, b) in back.uncertainty().unwrap().iter().zip(&per_node) {
            assert!((a.n_eff - b.n_eff).abs() < 1e-3 && (a.se_px[0] - b.se_px[0]).abs() < 1e-8);
        }
        let (u, v) = (back.interpolate(10.0, 10.0), with.interpolate(10.0, 10.0));
        assert!((u[0] - v[0]).abs() < 1e-6 && (u[1] - v[1]).abs() < 1e-6);
        assert!(grid
            .clone()
            .with_uncertainty(per_node[1..].to_vec())
            .is_none());
        let partial = "x_px,y_px,dx_px,dy_px,n_eff\n0,0,0,0,1\n1,0,0,0,1\n0,1,0,0,1\n1,1,0,0,1\n";
        let e = DistortionGrid::from_table(&CsvTable::parse(Path::new("p.csv"), partial).unwrap());
        assert!(e.unwrap_err().to_string().contains("se_x_px"));
        let negative = "x_px,y_px,dx_px,dy_px,n_eff,se_x_px,se_y_px\n0,0,0,0,1,0,0\n1,0,0,0,1,0,0\n0,1,0,0,1,-1,0\n1,1,0,0,1,0,0\n";
        let e = DistortionGrid::from_table(&CsvTable::parse(Path::new("n.csv"), negative).unwrap());
        assert!(e.unwrap_err().to_string().contains("must not be negative"));
        let holey = "x_px,y_px,dx_px,dy_px\n0,0,0,0\n1,0,0,0\n0,1,0,0\n";
        let e = DistortionGrid::from_table(&CsvTable::parse(Path::new("h.csv"), holey).unwrap());
        assert!(e.unwrap_err().to_string().contains("complete 2 x 2 grid"));
    }
}
