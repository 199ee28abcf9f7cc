//! The statistics one centre of the bounded model keeps: its whole state, from which every
//! lattice is a kernel sum.

/// The statistics one centre keeps of the samples assigned to it, each sample
/// entering with its bilinear weight `w` and its offset `d = x - x_node` from the centre (px).
/// Everything an estimate needs is a kernel sum of these, so they are the model's state.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NodeStats {
    /// `S0 = sum w` (the GRNN's `B`).
    pub s0: f64,
    /// `S1 = sum w d`, `[x, y]`.
    pub s1: [f64; 2],
    /// `S2 = sum w d d^T` as `[xx, xy, yy]`.
    pub s2: [f64; 3],
    /// `E = sum w e`, one per output axis (the GRNN's `A1, A2`).
    pub e: [f64; 2],
    /// `EX[a][k] = sum w e_a d_k`: output axis `a` times offset component `k`.
    pub ex: [[f64; 2]; 2],
    /// `Q = sum w e^2`, one per output axis.
    pub q: [f64; 2],
}

impl NodeStats {
    /// Add one (piece of a) sample.
    pub(crate) fn add(&mut self, w: f64, d: [f64; 2], e: [f64; 2]) {
        self.s0 += w;
        self.s1[0] += w * d[0];
        self.s1[1] += w * d[1];
        self.s2[0] += w * d[0] * d[0];
        self.s2[1] += w * d[0] * d[1];
        self.s2[2] += w * d[1] * d[1];
        for (a, &ea) in e.iter().enumerate() {
            self.e[a] += w * ea;
            self.ex[a][0] += w * ea * d[0];
            self.ex[a][1] += w * ea * d[1];
            self.q[a] += w * ea * ea;
        }
    }

    /// Add another node's statistics (a merge).
    pub(crate) fn absorb(&mut self, o: &NodeStats) {
        self.s0 += o.s0;
        for k in 0..2 {
            self.s1[k] += o.s1[k];
            self.e[k] += o.e[k];
            self.q[k] += o.q[k];
            self.ex[k][0] += o.ex[k][0];
            self.ex[k][1] += o.ex[k][1];
        }
        for k in 0..3 {
            self.s2[k] += o.s2[k];
        }
    }

    /// The statistics a format-1 checkpoint's `[A1, A2, B]` stand for when every sample sat at
    /// its centre and the outputs had no spread within a centre: first and second
    /// moments zero, `Q = A^2 / B`.
    pub fn from_grnn_accumulators(a: [f64; 3]) -> Self {
        let q = |v: f64| if a[2] > 0.0 { v * v / a[2] } else { 0.0 };
        Self {
            s0: a[2],
            e: [a[0], a[1]],
            q: [q(a[0]), q(a[1])],
            ..Self::default()
        }
    }

    /// The values in a fixed order (checkpoints): `s0, s1, s2, e, ex[0], ex[1], q`.
    pub fn to_array(&self) -> [f64; 14] {
        [
            self.s0,
            self.s1[0],
            self.s1[1],
            self.s2[0],
            self.s2[1],
            self.s2[2],
            self.e[0],
            self.e[1],
            self.ex[0][0],
            self.ex[0][1],
            self.ex[1][0],
            self.ex[1][1],
            self.q[0],
            self.q[1],
        ]
    }

    /// The inverse of [`Self::to_array`].
    pub fn from_array(v: [f64; 14]) -> Self {
        Self {
            s0: v[0],
            s1: [v[1], v[2]],
            s2: [v[3], v[4], v[5]],
            e: [v[6], v[7]],
            ex: [[v[8], v[9]], [v[10], v[11]]],
            q: [v[12], v[13]],
        }
    }
}
