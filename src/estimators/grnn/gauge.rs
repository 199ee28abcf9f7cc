//! The gauge of a map learned without an outside attitude (paper section 3.2).
//!
//! A rigid rotation of the whole field -- two shifts (rotations about the STU x and y axes,
//! which move every star by the same amount on a narrow field) and a roll about the boresight --
//! cannot be told from an attitude error: the misalignment `dT(theta)` of eq 5-6 and the
//! attitude error `dA(phi_k)` enter eq 7 only as their sum `theta + T_bar phi_k`. Shuster and
//! Lopes (the paper's reference 7) resolve this by parametrising `F1, F2` so that they carry no
//! rotation. This module does the same for the bounded GRNN: it fits the rigid motion
//! `g(x, y) = (t_x - w y, t_y + w x)` (pixels; `w` in rad) to the map over its lattice nodes and
//! subtracts it, so the map stays free of the one direction the data cannot fix and the
//! forwarded attitude takes it up instead (Shuster and Lopes' "absorbed into the attitude
//! estimation error").

use nalgebra::{Matrix3, Vector3};

/// Which rigid component the bounded model keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Gauge {
    /// Keep what the data say (Case 1: the alignment error is part of the distortion, paper
    /// section 3.1).
    #[default]
    Free,
    /// Project the global rigid component out of the map at every refresh (Case 2, the
    /// Shuster-Lopes constraint of section 3.2).
    RigidFree,
}

impl Gauge {
    /// The name used in the config file.
    pub fn name(self) -> &'static str {
        match self {
            Self::Free => "free",
            Self::RigidFree => "rigid-free",
        }
    }

    /// Parse `free` or `rigid-free`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "free" => Some(Self::Free),
            "rigid-free" => Some(Self::RigidFree),
            _ => None,
        }
    }
}

/// A rigid motion of the focal plane: shift `(t_x, t_y)` px and roll `w` rad about the centre.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RigidMotion {
    pub shift_px: [f64; 2],
    pub roll_rad: f64,
}

impl RigidMotion {
    /// The displacement this motion gives the point `(x, y)` (px), to first order in the roll.
    pub fn at(&self, x_px: f64, y_px: f64) -> [f64; 2] {
        [
            self.shift_px[0] - self.roll_rad * y_px,
            self.shift_px[1] + self.roll_rad * x_px,
        ]
    }

    /// RMS of the displacement over a square detector of half side `half_px` (px): the mean of
    /// `x^2 + y^2` over the square is `2 h^2 / 3`.
    pub fn rms_over_square_px(&self, half_px: f64) -> f64 {
        let [tx, ty] = self.shift_px;
        (tx * tx + ty * ty + self.roll_rad * self.roll_rad * 2.0 * half_px * half_px / 3.0).sqrt()
    }
}

/// Weighted least-squares fit of a [`RigidMotion`] to displacements: minimises
/// `sum w |d_i - g(x_i, y_i)|^2` through the 3 x 3 normal equations.
#[derive(Debug, Clone, Copy, Default)]
pub struct RigidFit {
    normal: Matrix3<f64>,
    rhs: Vector3<f64>,
    count: usize,
}

impl RigidFit {
    /// An empty fit.
    pub fn new() -> Self {
        Self::default()
    }

    /// Add a displacement `d` at `(x, y)` px with weight `w`.
    pub fn add(&mut self, x_px: f64, y_px: f64, d: [f64; 2], weight: f64) {
        // Rows of the design matrix: d_x = [1, 0, -y] . (t_x, t_y, w), d_y = [0, 1, x] . (...).
        let (x, y) = (x_px, y_px);
        self.normal += weight * Matrix3::new(1.0, 0.0, -y, 0.0, 1.0, x, -y, x, x * x + y * y);
        self.rhs += weight * Vector3::new(d[0], d[1], -y * d[0] + x * d[1]);
        self.count += 1;
    }

    /// Points added.
    pub fn count(&self) -> usize {
        self.count
    }

    /// The best-fit motion, or `None` with fewer than two distinct points.
    pub fn solve(&self) -> Option<RigidMotion> {
        if self.count < 2 {
            return None;
        }
        let s = self.normal.cholesky()?.solve(&self.rhs);
        s.iter().all(|v| v.is_finite()).then_some(RigidMotion {
            shift_px: [s[0], s[1]],
            roll_rad: s[2],
        })
    }
}

/// Project the rigid component out of one covariate bin of a lattice of kernel sums
/// `[N1, N2, D]` (row-major, `side x side` nodes at `origin + i step` px): fits the rigid motion
/// `g` to the node estimates `N / D` with equal weight per node that has data, then sets
/// `N <- N - D g(node)`, so that every node's estimate loses `g` exactly and an interpolated
/// estimate loses a convex combination of `g` at the four corners. Returns the motion removed.
pub(crate) fn project_lattice(
    nodes: &mut [[f64; 3]],
    side: usize,
    origin_px: f64,
    step_px: f64,
    tiny_denominator: f64,
) -> Option<RigidMotion> {
    let position = |k: usize| {
        (
            origin_px + (k % side) as f64 * step_px,
            origin_px + (k / side) as f64 * step_px,
        )
    };
    let mut fit = RigidFit::new();
    for (k, n) in nodes.iter().enumerate() {
        if n[2] > tiny_denominator {
            let (x, y) = position(k);
            fit.add(x, y, [n[0] / n[2], n[1] / n[2]], 1.0);
        }
    }
    let motion = fit.solve()?;
    for (k, n) in nodes.iter_mut().enumerate() {
        let (x, y) = position(k);
        let g = motion.at(x, y);
        n[0] -= n[2] * g[0];
        n[1] -= n[2] * g[1];
    }
    Some(motion)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_a_rigid_motion_and_ignores_a_plate_scale() {
        // A rigid motion plus a plate-scale term k (x, y), which is not rigid: on a symmetric
        // grid the scale is orthogonal to the shifts and the roll, so the fit returns the motion.
        let truth = RigidMotion {
            shift_px: [0.03, -0.02],
            roll_rad: 4e-5,
        };
        let mut fit = RigidFit::new();
        for i in -10..=10 {
            for j in -10..=10 {
                let (x, y) = (25.0 * i as f64, 25.0 * j as f64);
                let g = truth.at(x, y);
                fit.add(x, y, [g[0] + 1e-4 * x, g[1] + 1e-4 * y], 1.0);
            }
        }
        let m = fit.solve().unwrap();
        assert!((m.shift_px[0] - 0.03).abs() < 1e-12 && (m.shift_px[1] + 0.02).abs() < 1e-12);
        assert!((m.roll_rad - 4e-5).abs() < 1e-15);
        assert!(RigidFit::new().solve().is_none());
    }

    #[test]
    fn projection_leaves_node_estimates_without_rigid_part() {
        let side = 9;
        let mut nodes: Vec<[f64; 3]> = (0..side * side)
            .map(|k| {
                let (x, y) = (
                    -256.0 + 64.0 * (k % side) as f64,
                    -256.0 + 64.0 * (k / side) as f64,
                );
                let d = 2.0 + (k % 5) as f64; // uneven kernel density
                let e = [0.05 - 1e-4 * y + 0.01 * (x / 90.0).sin(), 0.02 + 1e-4 * x];
                [d * e[0], d * e[1], d]
            })
            .collect();
        let removed = project_lattice(&mut nodes, side, -256.0, 64.0, 1e-250).unwrap();
        assert!(removed.rms_over_square_px(256.0) > 0.01);
        let mut after = RigidFit::new();
        for (k, n) in nodes.iter().enumerate() {
            let (x, y) = (
                -256.0 + 64.0 * (k % side) as f64,
                -256.0 + 64.0 * (k / side) as f64,
            );
            after.add(x, y, [n[0] / n[2], n[1] / n[2]], 1.0);
        }
        assert!(after.solve().unwrap().rms_over_square_px(256.0) < 1e-12);
    }
}
