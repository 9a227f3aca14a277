//! Nominal and error state.

use nalgebra::{SMatrix, SVector, UnitQuaternion, Vector2, Vector3};

use super::so3::exp_q;

/// Error-state dimension: `[δp, δv, δθ, δb_a, δb_w, δs, δc, δr]`.
pub const N: usize = 22;
/// An error-state vector.
pub type ErrorVec = SVector<f64, N>;
/// An error-state covariance (or any N x N matrix).
pub type Cov = SMatrix<f64, N, N>;

/// Offsets of the error-state blocks.
#[derive(Debug, Clone, Copy)]
pub struct ErrorIndex;

impl ErrorIndex {
    /// Position, ENU (m).
    pub const P: usize = 0;
    /// Velocity, ENU (m/s).
    pub const V: usize = 3;
    /// Attitude, local (body) rotation vector (rad): `R = R̂ Exp(δθ)`.
    pub const THETA: usize = 6;
    /// Accelerometer bias, sensor axes at the CoG (m/s^2).
    pub const BA: usize = 9;
    /// Gyro bias (rad/s).
    pub const BW: usize = 12;
    /// Velocity-source scale factor (1).
    pub const SCALE: usize = 15;
    /// The velocity source's time-correlated error `[c_x, c_y]` (m/s, the source's frame):
    /// two first-order Gauss-Markov states (`docs/filter.md`).
    pub const C: usize = 16;
    /// The GNSS receiver's time-correlated position error (m, ENU): three first-order
    /// Gauss-Markov states (multipath, atmosphere; `docs/filter.md`).
    pub const GNSS: usize = 18;
    /// The velocity source's mounting angle about the vertical (rad): it reads its
    /// velocity turned by it (an optical sensor on its bracket).
    pub const BORESIGHT: usize = 21;
    /// The navigation states (p, v, θ, b_a, b_w), the block the wire reports.
    pub const NAVIGATION: usize = 15;
}

/// The variances of the error state when a filter starts, per block and axis (the
/// covariance is diagonal then): what an initialisation knows and how well.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prior {
    /// Position, ENU (m²).
    pub position: Vector3<f64>,
    /// Velocity, ENU (m²/s²).
    pub velocity: Vector3<f64>,
    /// Attitude about the body axes (rad²): roll, pitch, yaw.
    pub attitude: Vector3<f64>,
    /// Accelerometer bias ((m/s²)²).
    pub accel_bias: Vector3<f64>,
    /// Gyro bias ((rad/s)²).
    pub gyro_bias: Vector3<f64>,
    /// The velocity source's scale factor (1); 0 holds it fixed.
    pub scale: f64,
    /// The source's correlated error (m²/s²); 0 holds it fixed (a white source).
    pub correlated: Vector2<f64>,
    /// The GNSS receiver's correlated error (m²); 0 holds it fixed.
    pub gnss: Vector3<f64>,
    /// The velocity source's mounting angle (rad²); 0 holds it fixed.
    pub boresight: f64,
}

impl Prior {
    /// The diagonal error-state covariance.
    pub fn covariance(&self) -> Cov {
        let mut p = Cov::zeros();
        for (block, var) in [
            (ErrorIndex::P, &self.position),
            (ErrorIndex::V, &self.velocity),
            (ErrorIndex::THETA, &self.attitude),
            (ErrorIndex::BA, &self.accel_bias),
            (ErrorIndex::BW, &self.gyro_bias),
        ] {
            for k in 0..3 {
                p[(block + k, block + k)] = var[k];
            }
        }
        p[(ErrorIndex::SCALE, ErrorIndex::SCALE)] = self.scale;
        for k in 0..2 {
            p[(ErrorIndex::C + k, ErrorIndex::C + k)] = self.correlated[k];
        }
        for k in 0..3 {
            p[(ErrorIndex::GNSS + k, ErrorIndex::GNSS + k)] = self.gnss[k];
        }
        p[(ErrorIndex::BORESIGHT, ErrorIndex::BORESIGHT)] = self.boresight;
        p
    }
}

/// The nominal state: CoG position and velocity in ENU, body-to-ENU attitude, IMU biases.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Nominal {
    /// Position (m), ENU.
    pub p: Vector3<f64>,
    /// Velocity (m/s), ENU.
    pub v: Vector3<f64>,
    /// Attitude, vehicle to ENU.
    pub q: UnitQuaternion<f64>,
    /// Accelerometer bias (m/s^2), vehicle frame.
    pub b_a: Vector3<f64>,
    /// Gyro bias (rad/s), vehicle frame.
    pub b_w: Vector3<f64>,
    /// Scale factor of the velocity source's `v_x`: it reads `(1 + s)` times the true
    /// one (a tyre-radius error in wheel speeds, and in what a model learned from them).
    #[serde(default)]
    pub s: f64,
    /// The source's correlated velocity error (m/s): it reads `(1 + s) v_x + c_x` and
    /// `v_y + c_y` (plus white noise).
    #[serde(default = "Vector2::zeros")]
    pub c: Vector2<f64>,
    /// The GNSS receiver's correlated position error (m, ENU): a fix reads the antenna's
    /// position plus it (plus white noise).
    #[serde(default = "Vector3::zeros")]
    pub gnss: Vector3<f64>,
    /// The velocity source's mounting angle about the vertical (rad): it reads the
    /// velocity in its frame turned by it, `R(m) [(1 + s) v_x, v_y] + c`.
    #[serde(default)]
    pub m: f64,
}

impl Nominal {
    /// What makes the state impossible, if anything: a non-finite value, an attitude that
    /// is no rotation (a quaternion off unit length), or values beyond what any road
    /// vehicle and IMU reach (the samples' own bounds, `sensors::LIMITS`: 1e7 m, 150 m/s;
    /// biases of 10 m/s² and 1 rad/s, a hundred times a consumer IMU's). A state from
    /// outside (a snapshot) is checked with it before it is taken.
    pub fn problem(&self) -> Option<String> {
        let q = self.q.quaternion();
        let fields: [(&str, &[f64], f64); 9] = [
            ("p", self.p.as_slice(), 1e7),
            ("v", self.v.as_slice(), 150.0),
            ("q", q.coords.as_slice(), 1.0 + 1e-6),
            ("b_a", self.b_a.as_slice(), 10.0),
            ("b_w", self.b_w.as_slice(), 1.0),
            ("s", std::slice::from_ref(&self.s), 0.5),
            ("c", self.c.as_slice(), 150.0),
            ("gnss", self.gnss.as_slice(), 1e4),
            ("m", std::slice::from_ref(&self.m), std::f64::consts::PI),
        ];
        for (name, values, max) in fields {
            if let Some(v) = values.iter().find(|v| !v.is_finite() || v.abs() > max) {
                return Some(format!("{name}: {v} is not finite or beyond {max}"));
            }
        }
        let norm = q.norm();
        ((norm - 1.0).abs() > 1e-6).then(|| format!("q: norm {norm}, not a unit quaternion"))
    }

    /// At rest at the origin, level, facing east, no bias.
    pub fn identity() -> Self {
        Nominal {
            p: Vector3::zeros(),
            v: Vector3::zeros(),
            q: UnitQuaternion::identity(),
            b_a: Vector3::zeros(),
            b_w: Vector3::zeros(),
            s: 0.0,
            c: Vector2::zeros(),
            gnss: Vector3::zeros(),
            m: 0.0,
        }
    }

    /// `x ⊕ δx`: additive for position, velocity and biases, `q Exp(δθ)` for attitude.
    pub fn inject(&self, dx: &ErrorVec) -> Nominal {
        let b = |i: usize| Vector3::new(dx[i], dx[i + 1], dx[i + 2]);
        Nominal {
            p: self.p + b(ErrorIndex::P),
            v: self.v + b(ErrorIndex::V),
            q: self.q * exp_q(&b(ErrorIndex::THETA)),
            b_a: self.b_a + b(ErrorIndex::BA),
            b_w: self.b_w + b(ErrorIndex::BW),
            s: self.s + dx[ErrorIndex::SCALE],
            c: self.c + Vector2::new(dx[ErrorIndex::C], dx[ErrorIndex::C + 1]),
            gnss: self.gnss + b(ErrorIndex::GNSS),
            m: self.m + dx[ErrorIndex::BORESIGHT],
        }
    }

    /// `x ⊖ y`: the error state that takes `y` to `x` (inverse of [`Nominal::inject`]).
    pub fn difference(&self, y: &Nominal) -> ErrorVec {
        let mut d = ErrorVec::zeros();
        d.fixed_rows_mut::<3>(ErrorIndex::P)
            .copy_from(&(self.p - y.p));
        d.fixed_rows_mut::<3>(ErrorIndex::V)
            .copy_from(&(self.v - y.v));
        d.fixed_rows_mut::<3>(ErrorIndex::THETA)
            .copy_from(&(y.q.inverse() * self.q).scaled_axis());
        d.fixed_rows_mut::<3>(ErrorIndex::BA)
            .copy_from(&(self.b_a - y.b_a));
        d.fixed_rows_mut::<3>(ErrorIndex::BW)
            .copy_from(&(self.b_w - y.b_w));
        d[ErrorIndex::SCALE] = self.s - y.s;
        d.fixed_rows_mut::<2>(ErrorIndex::C)
            .copy_from(&(self.c - y.c));
        d.fixed_rows_mut::<3>(ErrorIndex::GNSS)
            .copy_from(&(self.gnss - y.gnss));
        d[ErrorIndex::BORESIGHT] = self.m - y.m;
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inject_and_difference_invert() {
        let x = Nominal {
            p: Vector3::new(1.0, 2.0, 3.0),
            v: Vector3::new(4.0, -1.0, 0.1),
            q: UnitQuaternion::from_euler_angles(0.1, -0.05, 2.0),
            b_a: Vector3::new(1e-3, -2e-3, 3e-3),
            b_w: Vector3::new(1e-5, 2e-5, -3e-5),
            s: 0.012,
            c: Vector2::new(0.03, -0.02),
            gnss: Vector3::new(0.01, -0.008, 0.02),
            m: -0.004,
        };
        let dx =
            ErrorVec::from_fn(|i, _| 0.01 * (i as f64 + 1.0) * if i % 2 == 0 { 1.0 } else { -1.0 });
        let y = x.inject(&dx);
        assert!((y.difference(&x) - dx).norm() < 1e-12);
    }
}
