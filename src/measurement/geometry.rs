//! Frames, rotations and the STU measurement model of paper section 2.
//!
//! Conventions (docs/design.md "Units and frames", written down once in
//! `protocols/csv-formats.md`): quaternions are Hamilton, scalar first `[w, x, y, z]`; `q_a_b`
//! rotates vectors from frame b into frame a. The STU attitude is `q_stu_icrs`, the matrix `T A` of
//! eq 2. STU +z is the boresight. Small error rotations use the paper's 1-2-3 Euler sequence (eq
//! 3-6).

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

/// Cross-product matrix `v^x` of eq 1: `cross_matrix(v) * u == v.cross(u)`.
pub fn cross_matrix(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Frame (passive) rotation about axis 1, 2 or 3 by `angle` rad: the matrix that re-expresses a
/// vector in a frame rotated by `angle` about that axis. To first order it is `I - angle e^x`.
fn frame_rotation(axis: usize, angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    match axis {
        1 => Matrix3::new(1.0, 0.0, 0.0, 0.0, c, s, 0.0, -s, c),
        2 => Matrix3::new(c, 0.0, -s, 0.0, 1.0, 0.0, s, 0.0, c),
        _ => Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0),
    }
}

/// Exact error rotation `dA(phi)` (or `dT(theta)`) for the 1-2-3 Euler sequence of eq 3 and 5:
/// rotate about 1 by `phi[0]`, then about 2 by `phi[1]`, then about 3 by `phi[2]`.
pub fn euler123(angles: &Vector3<f64>) -> Matrix3<f64> {
    frame_rotation(3, angles.z) * frame_rotation(2, angles.y) * frame_rotation(1, angles.x)
}

/// First-order error rotation of eq 4 and 6: `I - phi^x`.
pub fn small_rotation(angles: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::identity() - cross_matrix(angles)
}

/// Predicted STU direction `z_hat = T_bar A_bar v` (eq 8).
pub fn predicted_direction(
    t_bar: &Matrix3<f64>,
    a_bar: &Matrix3<f64>,
    v_inertial: &Vector3<f64>,
) -> Vector3<f64> {
    t_bar * a_bar * v_inertial
}

/// First-order measurement equation eq 7: `z = z_hat + z_hat^x (theta + T_bar phi)`, with the
/// misalignment `theta` (eq 5-6) and attitude error `phi` (eq 3-4).
pub fn linearised_direction(
    z_hat: &Vector3<f64>,
    t_bar: &Matrix3<f64>,
    theta: &Vector3<f64>,
    phi: &Vector3<f64>,
) -> Vector3<f64> {
    z_hat + cross_matrix(z_hat) * (theta + t_bar * phi)
}

/// Exact form of eq 29: `z = dT(theta) T_bar dA(phi) A_bar v`, beside the linearised eq 7.
pub fn exact_direction(
    t_bar: &Matrix3<f64>,
    theta: &Vector3<f64>,
    a_bar: &Matrix3<f64>,
    phi: &Vector3<f64>,
    v_inertial: &Vector3<f64>,
) -> Vector3<f64> {
    euler123(theta) * t_bar * euler123(phi) * a_bar * v_inertial
}

/// Projection onto the unit-focal-length image plane, eq 10-11 (and eq 23-24 for `z_hat`).
/// `None` when the direction is not in front of the STU (`z3 <= 0`).
pub fn project(z: &Vector3<f64>) -> Option<(f64, f64)> {
    if z.z > 0.0 {
        Some((z.x / z.z, z.y / z.z))
    } else {
        None
    }
}

/// Unit STU direction of an image-plane point at unit focal length (inverse of [`project`]).
pub fn unproject(x: f64, y: f64) -> Vector3<f64> {
    Vector3::new(x, y, 1.0).normalize()
}

/// A quaternion from the `[w, x, y, z]` order used on every wire and file.
pub fn quat_from_wxyz(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// The `[w, x, y, z]` components of a quaternion, sign chosen so that `w >= 0`.
pub fn quat_to_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    let c = q.quaternion().coords; // nalgebra stores [x, y, z, w]
    let sign = if c.w < 0.0 { -1.0 } else { 1.0 };
    [sign * c.w, sign * c.x, sign * c.y, sign * c.z]
}

/// Angle (rad) of the rotation taking `a` to `b`.
pub fn rotation_angle_between(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b)
}

/// `q_stu_icrs` for a boresight at right ascension / declination (rad) and a roll (rad) about it.
///
/// At zero roll the STU +y axis points toward the north celestial pole as seen on the sky
/// (for boresights away from the poles); roll turns the detector about +z.
pub fn attitude_from_boresight(ra: f64, dec: f64, roll: f64) -> UnitQuaternion<f64> {
    let boresight = radec_to_unit(ra, dec);
    let north = Vector3::z();
    let mut east = north.cross(&boresight);
    if east.norm() < 1e-9 {
        east = Vector3::y();
    }
    let east = east.normalize();
    let up = boresight.cross(&east);
    // STU axes in ICRS before roll: x = east, y = up (north), z = boresight.
    let (s, c) = roll.sin_cos();
    let x_axis = east * c + up * s;
    let y_axis = -east * s + up * c;
    // Rows of the ICRS -> STU matrix are the STU axes expressed in ICRS.
    let m = Matrix3::from_rows(&[
        x_axis.transpose(),
        y_axis.transpose(),
        boresight.transpose(),
    ]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// Unit vector of right ascension and declination (rad), `(cos d cos a, cos d sin a, sin d)`.
pub fn radec_to_unit(ra: f64, dec: f64) -> Vector3<f64> {
    let (sd, cd) = dec.sin_cos();
    let (sa, ca) = ra.sin_cos();
    Vector3::new(cd * ca, cd * sa, sd)
}

/// Right ascension in [0, 2 pi) and declination of a unit vector.
pub fn unit_to_radec(v: &Vector3<f64>) -> (f64, f64) {
    let ra = v.y.atan2(v.x).rem_euclid(std::f64::consts::TAU);
    let dec = v.z.clamp(-1.0, 1.0).asin();
    (ra, dec)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_rotation() -> Matrix3<f64> {
        *attitude_from_boresight(1.1, -0.4, 0.3)
            .to_rotation_matrix()
            .matrix()
    }

    #[test]
    fn cross_matrix_is_the_cross_product() {
        let v = Vector3::new(0.3, -1.2, 2.5);
        let u = Vector3::new(-0.7, 0.1, 0.9);
        assert!((cross_matrix(&v) * u - v.cross(&u)).norm() < 1e-15);
    }

    #[test]
    fn identity_a1_holds() {
        // Identity A.1 (eq 35): R u^x R^T = (R u)^x.
        let r = sample_rotation();
        let u = Vector3::new(0.2, 0.5, -0.1);
        let lhs = r * cross_matrix(&u) * r.transpose();
        let rhs = cross_matrix(&(r * u));
        assert!((lhs - rhs).norm() < 1e-14);
    }

    #[test]
    fn euler123_agrees_with_first_order_form() {
        for scale in [1e-3, 1e-4] {
            let phi = Vector3::new(0.7, -0.4, 1.0) * scale;
            let err = (euler123(&phi) - small_rotation(&phi)).norm();
            assert!(err < 2.0 * phi.norm_squared(), "scale {scale}: {err}");
        }
    }

    #[test]
    fn eq7_agrees_with_exact_rotation_to_second_order() {
        // The remainder of eq 7 must shrink with the square of the error angles: halving the
        // angles must quarter it, and it must stay under |angles|^2.
        let t_bar = *attitude_from_boresight(0.2, 0.3, -0.5)
            .to_rotation_matrix()
            .matrix();
        let a_bar = sample_rotation();
        let v = radec_to_unit(1.0, -0.35);
        let mut previous = None;
        for step in 0..4 {
            let scale = 1e-3 / f64::from(1 << step);
            let theta = Vector3::new(0.4, -0.9, 0.6) * scale;
            let phi = Vector3::new(-0.8, 0.3, 0.5) * scale;
            let z_hat = predicted_direction(&t_bar, &a_bar, &v);
            let remainder = (exact_direction(&t_bar, &theta, &a_bar, &phi, &v)
                - linearised_direction(&z_hat, &t_bar, &theta, &phi))
            .norm();
            let bound = (theta.norm() + phi.norm()).powi(2);
            assert!(remainder < bound, "remainder {remainder} bound {bound}");
            if let Some(prev) = previous {
                let ratio: f64 = prev / remainder;
                assert!((ratio - 4.0).abs() < 0.2, "ratio {ratio}");
            }
            previous = Some(remainder);
        }
    }

    #[test]
    fn boresight_attitude_points_z_at_the_star_and_roll_turns_about_it() {
        let (ra, dec) = (2.0, 0.5);
        let q = attitude_from_boresight(ra, dec, 0.0);
        let z = q * radec_to_unit(ra, dec);
        assert!((z - Vector3::z()).norm() < 1e-14);
        // A star north of the boresight lands on +y at zero roll.
        let north = q * radec_to_unit(ra, dec + 0.01);
        let (x, y) = project(&north).unwrap();
        assert!(x.abs() < 1e-12 && y > 0.0);
        // Rolling the detector frame by +90 deg about +z moves that star to +x.
        let rolled = attitude_from_boresight(ra, dec, std::f64::consts::FRAC_PI_2);
        let (x, y) = project(&(rolled * radec_to_unit(ra, dec + 0.01))).unwrap();
        assert!(y.abs() < 1e-12 && x > 0.0, "{x} {y}");
    }

    #[test]
    fn quaternion_wire_order_round_trips() {
        let q = attitude_from_boresight(0.3, 0.2, 0.1);
        let wxyz = quat_to_wxyz(&q);
        assert!(wxyz[0] >= 0.0);
        assert!(quat_from_wxyz(wxyz).angle_to(&q) < 1e-15);
        // The rotation [cos a/2, 0, 0, sin a/2] turns x toward y (active, Hamilton).
        let a: f64 = 0.5;
        let qz = quat_from_wxyz([(a / 2.0).cos(), 0.0, 0.0, (a / 2.0).sin()]);
        let v = qz * Vector3::x();
        assert!((v - Vector3::new(a.cos(), a.sin(), 0.0)).norm() < 1e-15);
        let (ra, dec) = unit_to_radec(&radec_to_unit(5.0, -0.3));
        assert!((ra - 5.0).abs() < 1e-14 && (dec + 0.3).abs() < 1e-14);
    }
}
