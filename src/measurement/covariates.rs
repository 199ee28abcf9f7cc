//! The covariate vector `p = [star colour, CCD temperature, optics temperature]` of eq 12-13 and
//! 22: what the distortion depends on besides the position, and what every estimator takes beside
//! the measured centroid.

/// The covariates `p = [star colour, CCD temperature, optics temperature]` of eq 12-13 and 22.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Covariates {
    /// Star colour, Johnson B-V (mag): the paper's `p1` ("temperature or colour of the star").
    pub b_v: f64,
    /// CCD temperature at the exposure (deg C): `p2`.
    pub ccd_temp_c: f64,
    /// Optics temperature at the exposure (deg C): `p3`.
    pub optics_temp_c: f64,
}

impl Covariates {
    /// The covariates as the array `[p1, p2, p3]`.
    pub fn as_array(&self) -> [f64; 3] {
        [self.b_v, self.ccd_temp_c, self.optics_temp_c]
    }

    /// Whether every covariate is a finite number.
    pub fn is_finite(&self) -> bool {
        self.as_array().iter().all(|v| v.is_finite())
    }
}
