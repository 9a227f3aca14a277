//! Measurement models and their Jacobians with respect to the error state.
//!
//! Each model gives the predicted measurement `h(x)` and `H = ∂h/∂δx` at the
//! nominal state; `tests` check every `H` against finite differences of `h`
//! through [`Nominal::inject`].

use nalgebra::{Matrix2, Matrix3, SMatrix, SVector, Vector2, Vector3};

use super::so3::skew;
use super::state::{ErrorIndex, N, Nominal};

/// A measurement with its noise covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Measurement {
    /// CoG velocity `[v_x, v_y]` in the horizontal vehicle frame (m/s) with its covariance,
    /// and the body-frame non-holonomic `v_z = 0` with its variance. The source's `v_x`
    /// is taken as `(1 + s)` times the true one (the scale state).
    HorizontalVelocity {
        /// `[v_x, v_y]`, horizontal frame.
        z: Vector2<f64>,
        /// Covariance of `z` (m²/s²).
        cov: Matrix2<f64>,
        /// Variance of the body-frame vertical velocity constraint (m²/s²).
        vz_var: f64,
    },
    /// CoG velocity `[v_x, v_y]` in the body frame (m/s) with its covariance, and the
    /// body-frame `v_z = 0` with its variance (wheel-based sources); `v_x` scaled as above.
    BodyVelocity {
        /// `[v_x, v_y]`, body frame.
        z: Vector2<f64>,
        /// Covariance of `z` (m²/s²).
        cov: Matrix2<f64>,
        /// Variance of the body-frame vertical velocity constraint (m²/s²).
        vz_var: f64,
    },
    /// GNSS antenna position (m, ENU) at `lever` (m, vehicle frame, from the CoG).
    Gnss {
        /// Antenna position.
        z: Vector3<f64>,
        /// Covariance (m²).
        cov: Matrix3<f64>,
        /// Antenna lever arm.
        lever: Vector3<f64>,
    },
    /// The vehicle stood still (its wheels said so) and its velocity is what it gained
    /// since: `moved` (ENU, m/s), zero while it stands, the move-off the IMU sensed while
    /// late wheel speeds still read zero.
    ZeroVelocity {
        /// Variance per axis (m²/s²).
        var: f64,
        /// The ENU velocity gained since the wheels stood (m/s).
        moved: Vector3<f64>,
    },
}

impl Measurement {
    /// A name for counters and logs.
    pub fn kind(&self) -> &'static str {
        match self {
            Measurement::HorizontalVelocity { .. } | Measurement::BodyVelocity { .. } => "velocity",
            Measurement::Gnss { .. } => "gnss",
            Measurement::ZeroVelocity { .. } => "zero_velocity",
        }
    }
}

/// `h(x)`, `H` and `R` of one measurement, as dynamically sized pieces (m ≤ 3).
pub(crate) struct Linearized<const M: usize> {
    pub residual: SVector<f64, M>,
    pub h: SMatrix<f64, M, N>,
    pub r: SMatrix<f64, M, M>,
}

/// Heading of the body x axis projected on the horizontal plane.
pub fn heading(x: &Nominal) -> f64 {
    let xb = x.q * Vector3::x();
    xb.y.atan2(xb.x)
}

/// `[v_x, v_y]` of the ENU velocity in the horizontal vehicle frame.
pub fn horizontal_velocity(x: &Nominal) -> Vector2<f64> {
    let (s, c) = heading(x).sin_cos();
    Vector2::new(c * x.v.x + s * x.v.y, -s * x.v.x + c * x.v.y)
}

/// `∂[v_x, v_y]/∂δx` of [`horizontal_velocity`]: the true horizontal velocity's Jacobian
/// (no source's scale, mounting angle or correlated error), for its variance `H P Hᵀ`.
pub fn horizontal_velocity_jacobian(x: &Nominal) -> SMatrix<f64, 2, N> {
    let bare = Nominal {
        s: 0.0,
        m: 0.0,
        c: Vector2::zeros(),
        ..*x
    };
    let lin = velocity(&bare, &Vector2::zeros(), &Matrix2::identity(), 1.0);
    let mut h = lin.h.fixed_rows::<2>(0).into_owned();
    for k in [
        ErrorIndex::SCALE,
        ErrorIndex::C,
        ErrorIndex::C + 1,
        ErrorIndex::BORESIGHT,
    ] {
        h.column_mut(k).fill(0.0);
    }
    h
}

/// The body-frame vertical velocity.
pub fn body_vertical_velocity(x: &Nominal) -> f64 {
    (x.q.inverse() * x.v).z
}

/// Predicted antenna position.
pub fn antenna_position(x: &Nominal, lever: &Vector3<f64>) -> Vector3<f64> {
    x.p + x.q * lever
}

/// What the state predicts a GNSS fix reads: the antenna's position and the receiver's
/// correlated error.
pub fn fix(x: &Nominal, lever: &Vector3<f64>) -> Vector3<f64> {
    antenna_position(x, lever) + x.gnss
}

pub(crate) fn velocity(
    x: &Nominal,
    z: &Vector2<f64>,
    cov: &Matrix2<f64>,
    vz_var: f64,
) -> Linearized<3> {
    let (s, c) = heading(x).sin_cos();
    let r = x.q.to_rotation_matrix().into_inner();
    let mut h = SMatrix::<f64, 3, N>::zeros();
    // rows 0, 1: horizontal frame, d/dv and d/dθ (through the heading)
    h[(0, ErrorIndex::V)] = c;
    h[(0, ErrorIndex::V + 1)] = s;
    h[(1, ErrorIndex::V)] = -s;
    h[(1, ErrorIndex::V + 1)] = c;
    let xb = r * Vector3::x();
    let d_xb = -r * skew(&Vector3::x()); // ∂(R Exp(δθ) e1)/∂δθ
    let h2 = xb.x * xb.x + xb.y * xb.y;
    let d_heading = (xb.x * d_xb.row(1) - xb.y * d_xb.row(0)) / h2;
    let dz_dpsi = Vector2::new(-s * x.v.x + c * x.v.y, -c * x.v.x - s * x.v.y);
    let h_theta = dz_dpsi * d_heading;
    h.fixed_view_mut::<2, 3>(0, ErrorIndex::THETA)
        .copy_from(&h_theta);
    // row 2: body-frame v_z = e3ᵀ Rᵀ v
    let v_body = r.transpose() * x.v;
    h.fixed_view_mut::<1, 3>(2, ErrorIndex::V)
        .copy_from(&r.transpose().row(2));
    h.fixed_view_mut::<1, 3>(2, ErrorIndex::THETA)
        .copy_from(&skew(&v_body).row(2));
    let pred = horizontal_velocity(x);
    scale_row_x(&mut h, x.s, pred.x);
    boresight_rows(&mut h, x, &pred);
    correlated_columns(&mut h);
    let m = measured(x, &pred);
    let residual = SVector::<f64, 3>::new(z.x - m.x, z.y - m.y, -v_body.z);
    let mut rm = SMatrix::<f64, 3, 3>::zeros();
    rm.fixed_view_mut::<2, 2>(0, 0).copy_from(cov);
    rm[(2, 2)] = vz_var;
    Linearized { residual, h, r: rm }
}

/// The CoG velocity in the body frame.
pub fn body_velocity(x: &Nominal) -> Vector3<f64> {
    x.q.inverse() * x.v
}

/// Row 0 (`v_x`) of a velocity Jacobian for the measured `(1 + s) v_x`: the unscaled
/// row times `1 + s`, and `v_x` in the scale column.
fn scale_row_x(h: &mut SMatrix<f64, 3, N>, s: f64, v_x: f64) {
    for j in 0..N {
        h[(0, j)] *= 1.0 + s;
    }
    h[(0, ErrorIndex::SCALE)] = v_x;
}

/// Rows 0 and 1 of a velocity Jacobian for the source's reading turned by its mounting
/// angle `m`: the rows turned alike, and `∂R(m)/∂m` of the scaled velocity in the
/// mounting angle's column (`v` the true `[v_x, v_y]` in the source's frame).
fn boresight_rows(h: &mut SMatrix<f64, 3, N>, x: &Nominal, v: &Vector2<f64>) {
    let (sin, cos) = x.m.sin_cos();
    for j in 0..N {
        let (a, b) = (h[(0, j)], h[(1, j)]);
        h[(0, j)] = cos * a - sin * b;
        h[(1, j)] = sin * a + cos * b;
    }
    let u = measured_vx(x, v.x);
    h[(0, ErrorIndex::BORESIGHT)] = -sin * u - cos * v.y;
    h[(1, ErrorIndex::BORESIGHT)] = cos * u - sin * v.y;
}

/// Rows 0 and 1 of a velocity Jacobian: the source reads its correlated error on top.
fn correlated_columns(h: &mut SMatrix<f64, 3, N>) {
    h[(0, ErrorIndex::C)] = 1.0;
    h[(1, ErrorIndex::C + 1)] = 1.0;
}

/// The source's `v_x` as the state predicts it: `(1 + s)` times the body's.
pub fn measured_vx(x: &Nominal, true_vx: f64) -> f64 {
    (1.0 + x.s) * true_vx
}

/// What the state predicts the source reads for the true `[v_x, v_y]` (in the source's
/// frame): the scaled `v_x`, turned by the source's mounting angle, and the correlated
/// error on both axes.
pub fn measured(x: &Nominal, v: &Vector2<f64>) -> Vector2<f64> {
    let (sin, cos) = x.m.sin_cos();
    let u = measured_vx(x, v.x);
    Vector2::new(cos * u - sin * v.y, sin * u + cos * v.y) + x.c
}

pub(crate) fn velocity_body(
    x: &Nominal,
    z: &Vector2<f64>,
    cov: &Matrix2<f64>,
    vz_var: f64,
) -> Linearized<3> {
    // z = Rᵀ v: d/dv = Rᵀ, d/dθ = [Rᵀ v]x (R = R̂ Exp(δθ))
    let r = x.q.to_rotation_matrix().into_inner();
    let v_body = r.transpose() * x.v;
    let mut h = SMatrix::<f64, 3, N>::zeros();
    h.fixed_view_mut::<3, 3>(0, ErrorIndex::V)
        .copy_from(&r.transpose());
    h.fixed_view_mut::<3, 3>(0, ErrorIndex::THETA)
        .copy_from(&skew(&v_body));
    scale_row_x(&mut h, x.s, v_body.x);
    boresight_rows(&mut h, x, &v_body.xy());
    correlated_columns(&mut h);
    let m = measured(x, &v_body.xy());
    let residual = SVector::<f64, 3>::new(z.x - m.x, z.y - m.y, -v_body.z);
    let mut rm = SMatrix::<f64, 3, 3>::zeros();
    rm.fixed_view_mut::<2, 2>(0, 0).copy_from(cov);
    rm[(2, 2)] = vz_var;
    Linearized { residual, h, r: rm }
}

pub(crate) fn gnss(
    x: &Nominal,
    z: &Vector3<f64>,
    cov: &Matrix3<f64>,
    lever: &Vector3<f64>,
) -> Linearized<3> {
    let r = x.q.to_rotation_matrix().into_inner();
    let mut h = SMatrix::<f64, 3, N>::zeros();
    h.fixed_view_mut::<3, 3>(0, ErrorIndex::P)
        .copy_from(&Matrix3::identity());
    h.fixed_view_mut::<3, 3>(0, ErrorIndex::THETA)
        .copy_from(&(-r * skew(lever)));
    h.fixed_view_mut::<3, 3>(0, ErrorIndex::GNSS)
        .copy_from(&Matrix3::identity());
    Linearized {
        residual: z - fix(x, lever),
        h,
        r: *cov,
    }
}

pub(crate) fn zero_velocity(x: &Nominal, var: f64, moved: &Vector3<f64>) -> Linearized<3> {
    let mut h = SMatrix::<f64, 3, N>::zeros();
    h.fixed_view_mut::<3, 3>(0, ErrorIndex::V)
        .copy_from(&Matrix3::identity());
    Linearized {
        residual: moved - x.v,
        h,
        r: Matrix3::identity() * var,
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, UnitQuaternion};

    use super::*;
    use crate::filter::state::ErrorVec;

    fn state() -> Nominal {
        Nominal {
            p: Vector3::new(10.0, -4.0, 1.5),
            v: Vector3::new(8.0, 5.0, 0.4),
            q: UnitQuaternion::from_euler_angles(0.05, -0.08, 0.7),
            b_a: Vector3::new(0.01, -0.02, 0.03),
            b_w: Vector3::new(1e-4, -2e-4, 3e-4),
            s: -0.015,
            c: Vector2::new(0.04, -0.03),
            gnss: Vector3::new(0.01, 0.02, -0.01),
            m: 0.006,
        }
    }

    /// Central differences of `f(x ⊕ δx)` with respect to δx.
    fn numeric(f: impl Fn(&Nominal) -> Vec<f64>, x: &Nominal) -> DMatrix<f64> {
        let m = f(x).len();
        let mut j = DMatrix::zeros(m, N);
        let eps = 1e-6;
        for i in 0..N {
            let mut d = ErrorVec::zeros();
            d[i] = eps;
            let plus = f(&x.inject(&d));
            d[i] = -eps;
            let minus = f(&x.inject(&d));
            for r in 0..m {
                j[(r, i)] = (plus[r] - minus[r]) / (2.0 * eps);
            }
        }
        j
    }

    fn assert_close(analytic: &DMatrix<f64>, numeric: &DMatrix<f64>) {
        let err = (analytic - numeric).abs().max();
        assert!(err < 1e-6, "max |H - H_fd| = {err}\n{analytic}\n{numeric}");
    }

    #[test]
    fn velocity_jacobian_matches_finite_differences() {
        let x = state();
        let lin = velocity(&x, &Vector2::zeros(), &Matrix2::identity(), 1.0);
        let fd = numeric(
            |y| {
                let h = measured(y, &horizontal_velocity(y));
                vec![h.x, h.y, body_vertical_velocity(y)]
            },
            &x,
        );
        assert_close(&DMatrix::from_column_slice(3, N, lin.h.as_slice()), &fd);
    }

    #[test]
    fn horizontal_velocity_jacobian_matches_finite_differences() {
        let x = state();
        let h = horizontal_velocity_jacobian(&x);
        let fd = numeric(|y| horizontal_velocity(y).as_slice().to_vec(), &x);
        assert_close(&DMatrix::from_column_slice(2, N, h.as_slice()), &fd);
    }

    #[test]
    fn body_velocity_jacobian_matches_finite_differences() {
        let x = state();
        let lin = velocity_body(&x, &Vector2::zeros(), &Matrix2::identity(), 1.0);
        let fd = numeric(
            |y| {
                let b = body_velocity(y);
                let m = measured(y, &b.xy());
                vec![m.x, m.y, b.z]
            },
            &x,
        );
        assert_close(&DMatrix::from_column_slice(3, N, lin.h.as_slice()), &fd);
    }

    #[test]
    fn gnss_jacobian_matches_finite_differences() {
        let x = state();
        let lever = Vector3::new(-0.4, 0.1, 0.95);
        let lin = gnss(&x, &Vector3::zeros(), &Matrix3::identity(), &lever);
        let fd = numeric(|y| fix(y, &lever).as_slice().to_vec(), &x);
        assert_close(&DMatrix::from_column_slice(3, N, lin.h.as_slice()), &fd);
    }

    #[test]
    fn zero_velocity_jacobian_matches_finite_differences() {
        let x = state();
        let lin = zero_velocity(&x, 1.0, &Vector3::new(0.1, 0.2, 0.0));
        let fd = numeric(|y| y.v.as_slice().to_vec(), &x);
        assert_close(&DMatrix::from_column_slice(3, N, lin.h.as_slice()), &fd);
    }

    #[test]
    fn horizontal_velocity_is_the_levelled_body_velocity() {
        // level and heading north: v_h = (v_north, -v_east)
        let x = Nominal {
            q: UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
            v: Vector3::new(1.0, 3.0, 0.0),
            ..state()
        };
        let h = horizontal_velocity(&x);
        assert!((h - Vector2::new(3.0, -1.0)).norm() < 1e-12);
    }
}
