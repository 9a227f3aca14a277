//! The IMU's rotation into the vehicle frame, from what the car does.
//!
//! Over short windows the vehicle's own specific force is known from the onboard data:
//! longitudinally the wheel-speed derivative, laterally speed times yaw rate, vertically
//! what is left of gravity (ISO 8855: z up, `+g` at rest). The IMU measures the same
//! vector in its own frame. Two steps find the rotation between them:
//! * **tilt** (roll and pitch): Wahba's problem, solved in closed form by the SVD
//!   (Kabsch / Markley), over the windows where the car barely accelerates, so that
//!   gravity dominates. In turns a banked road and the body's roll scale the lateral
//!   specific force by tens of percent; over a drive with more turns one way than the
//!   other that would tilt the estimate by a degree;
//! * **yaw**: the angle between the levelled horizontal specific force and the car's own
//!   horizontal acceleration (a 2-D Procrustes fit) over the windows without much lateral
//!   acceleration: the same bank, roll and tyre slip bias the lateral term in turns by
//!   more than its excitation is worth. Yaw needs longitudinal excitation (starting,
//!   braking): the estimate reports its standard deviation per axis from the fit's
//!   residuals and the excitation seen so far.
//!
//! The yaw rate comes from the gyro itself, projected on the sensed vertical, so that a
//! vehicle without a CAN yaw rate calibrates too. A road's grade puts `g sin(grade)` on
//! the longitudinal specific force that the wheel-speed derivative does not have (a
//! car on cruise control slows uphill while its accelerometer reads the same): when GNSS
//! heights are given ([`MountEstimator::on_gnss`]) the grade of each window is taken from
//! the climb rate and put back. A road's bank stays indistinguishable from a mount roll;
//! over a drive it averages out only as far as the road does (`docs/real-drives.md`).

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::sensors::{ImuSample, OnboardSample};

/// Length of one window (s).
const WINDOW: f64 = 0.5;
/// Below this speed (m/s) a moving window is skipped: wheel speeds carry no sign, and
/// a car reversing slowly would be read as driving forward.
const MIN_SPEED: f64 = 1.0;
/// Windows with more than this yaw rate (rad/s) are skipped: the IMU's lever arm and
/// the tyres' slip make the lateral term less certain than the rest.
const MAX_YAW_RATE: f64 = 0.5;
/// Horizontal acceleration (m/s²) below which a window levels the tilt.
const LEVEL_ACCEL: f64 = 0.3;

/// An estimate of the mount.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MountEstimate {
    /// Sensor to vehicle frame.
    pub rotation: Rotation3<f64>,
    /// Roll, pitch, yaw (rad) of `rotation`, `R = Rz(yaw) Ry(pitch) Rx(roll)`.
    pub rpy: [f64; 3],
    /// 1-sigma of roll, pitch and yaw (rad) from the fit's residuals.
    pub sigma: [f64; 3],
    /// Windows used.
    pub windows: u32,
}

/// The window being collected.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Window {
    start: Option<(f64, f64)>, // time, speed
    sum_f: [f64; 3],
    sum_w: [f64; 3],
    n_imu: u32,
    sum_v: f64,
    n_osd: u32,
    last: Option<(f64, f64)>,
}

/// Collects windows and solves for the mount whenever asked.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct MountEstimator {
    window: Window,
    /// Low-dynamics windows: `Σ f_v f_sᵀ` (row-major), `Σ |f_v|² + |f_s|²`, their number.
    b: [f64; 9],
    sum_sq: f64,
    level_windows: u32,
    /// The same over every window, for a drive that never stops accelerating.
    #[serde(default)]
    b_all: [f64; 9],
    #[serde(default)]
    sum_sq_all: f64,
    /// Every window: `Σ e f_sᵀ` of the horizontal expectation `e` (2x3, row-major),
    /// `Σ |e|²`, `Σ |f_s|²` and `Σ f_s f_sᵀ` (3x3), for the yaw and its residual.
    bh: [f64; 6],
    sum_e2: f64,
    fs_outer: [f64; 9],
    /// `Σ f_s`: the sensed vertical, for the yaw rate.
    sum_fs: [f64; 3],
    windows: u32,
    yaw_windows: u32,
    /// Recent GNSS heights `(t, up)`, for the grade.
    heights: std::collections::VecDeque<(f64, f64)>,
}

impl MountEstimator {
    /// An estimator with nothing seen.
    pub fn new() -> MountEstimator {
        MountEstimator::default()
    }

    /// Windows collected so far.
    pub fn windows(&self) -> u32 {
        self.windows
    }

    /// The vertical (up) axis in the sensor frame as sensed so far, if any.
    fn up(&self, fallback: &Vector3<f64>) -> Vector3<f64> {
        let s = Vector3::from(self.sum_fs);
        if s.norm() > 0.0 {
            s.normalize()
        } else if fallback.norm() > 0.0 {
            fallback.normalize()
        } else {
            Vector3::z()
        }
    }

    /// One GNSS fix's height (m, up) at `t`: the road's grade per window.
    pub fn on_gnss(&mut self, t: f64, up: f64) {
        self.heights.push_back((t, up));
        while self
            .heights
            .front()
            .is_some_and(|(t0, _)| t - t0 > 4.0 * WINDOW)
        {
            self.heights.pop_front();
        }
    }

    /// The climb rate (m/s) over `[t0, t1]` from the heights inside it, if they span
    /// most of it.
    fn climb(&self, t0: f64, t1: f64) -> Option<f64> {
        let inside = || self.heights.iter().filter(|(t, _)| *t >= t0 && *t <= t1);
        let a = inside().next()?;
        let b = self
            .heights
            .iter()
            .rev()
            .find(|(t, _)| *t >= t0 && *t <= t1)?;
        (b.0 - a.0 >= 0.6 * (t1 - t0)).then(|| (b.1 - a.1) / (b.0 - a.0))
    }

    /// One IMU sample (sensor frame).
    pub fn on_imu(&mut self, s: &ImuSample) {
        if self.window.start.is_none() {
            return; // windows open on an onboard sample
        }
        for k in 0..3 {
            self.window.sum_f[k] += s.accel[k];
            self.window.sum_w[k] += s.gyro[k];
        }
        self.window.n_imu += 1;
    }

    /// One onboard sample: its mean wheel speed times the window.
    pub fn on_onboard(&mut self, s: &OnboardSample) {
        let v = s.mean_wheel_speed();
        let Some((t0, v0)) = self.window.start else {
            self.window = Window {
                start: Some((s.t, v)),
                ..Window::default()
            };
            return;
        };
        self.window.sum_v += v;
        self.window.n_osd += 1;
        self.window.last = Some((s.t, v));
        if s.t - t0 < WINDOW {
            return;
        }
        let w = std::mem::take(&mut self.window);
        self.window.start = Some((s.t, v));
        let dt = s.t - t0;
        if w.n_imu < 3 || w.n_osd == 0 || !(dt > 0.0 && dt < 4.0 * WINDOW) {
            return;
        }
        let n = f64::from(w.n_imu);
        let f_s = Vector3::from(w.sum_f) / n;
        let omega = Vector3::from(w.sum_w) / n;
        let mean_v = w.sum_v / f64::from(w.n_osd);
        let standing = v0 == 0.0 && v == 0.0;
        if !standing && mean_v.min(v0).min(v) < MIN_SPEED {
            return;
        }
        let yaw_rate = omega.dot(&self.up(&f_s));
        if yaw_rate.abs() > MAX_YAW_RATE {
            return;
        }
        let (ax, ay) = if standing {
            (0.0, 0.0)
        } else {
            // on a grade the accelerometer senses g sin(grade) along the car as well
            let grade = self
                .climb(t0, s.t)
                .map_or(0.0, |c| (c / mean_v).clamp(-0.3, 0.3));
            ((v - v0) / dt + f_s.norm() * grade, mean_v * yaw_rate)
        };
        let az2 = f_s.norm_squared() - ax * ax - ay * ay;
        if az2 <= 0.0 {
            return;
        }
        let f_v = Vector3::new(ax, ay, az2.sqrt());
        let m = f_v * f_s.transpose();
        for (k, b) in self.b_all.iter_mut().enumerate() {
            *b += m[(k / 3, k % 3)];
        }
        self.sum_sq_all += f_v.norm_squared() + f_s.norm_squared();
        if ax.hypot(ay) < LEVEL_ACCEL {
            for (k, b) in self.b.iter_mut().enumerate() {
                *b += m[(k / 3, k % 3)];
            }
            self.sum_sq += f_v.norm_squared() + f_s.norm_squared();
            self.level_windows += 1;
        }
        for k in 0..3 {
            self.sum_fs[k] += f_s[k];
        }
        self.windows += 1;
        if ay.abs() > LEVEL_ACCEL {
            // in turns the lateral term is the least certain: a banked road, the body's
            // roll and the tyres' slip scale and shift it; yaw comes from the rest
            return;
        }
        self.yaw_windows += 1;
        let e = [ax, ay];
        for (k, b) in self.bh.iter_mut().enumerate() {
            *b += e[k / 3] * f_s[k % 3];
        }
        self.sum_e2 += ax * ax + ay * ay;
        let o = f_s * f_s.transpose();
        for (k, b) in self.fs_outer.iter_mut().enumerate() {
            *b += o[(k / 3, k % 3)];
        }
    }

    /// Feeds a whole drive in time order (the heights `(t, up)` of its fixes may be
    /// empty).
    pub fn run(&mut self, imu: &[ImuSample], onboard: &[OnboardSample], heights: &[(f64, f64)]) {
        let (mut i, mut j, mut k) = (0, 0, 0);
        while i < imu.len() || j < onboard.len() {
            let t_imu = imu.get(i).map_or(f64::INFINITY, |s| s.t);
            let t_osd = onboard.get(j).map_or(f64::INFINITY, |s| s.t);
            if let Some(&(t, up)) = heights.get(k)
                && t <= t_imu.min(t_osd)
            {
                self.on_gnss(t, up);
                k += 1;
            } else if t_imu <= t_osd {
                self.on_imu(&imu[i]);
                i += 1;
            } else {
                self.on_onboard(&onboard[j]);
                j += 1;
            }
        }
    }

    /// The best rotation so far and its uncertainty; `None` before three windows.
    pub fn estimate(&self) -> Option<MountEstimate> {
        // tilt: Kabsch over the low-dynamics windows, over all of them while there are
        // fewer than three (a drive that never stops accelerating)
        let (b, sum_sq, n1) = if self.level_windows >= 3 {
            (&self.b, self.sum_sq, self.level_windows)
        } else if self.windows >= 3 {
            (&self.b_all, self.sum_sq_all, self.windows)
        } else {
            return None;
        };
        let b = Matrix3::from_row_slice(b);
        let svd = b.svd(true, true);
        let (u, v_t) = (svd.u?, svd.v_t?);
        let d = (u * v_t).determinant().signum();
        let r1 = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
        // Σ |f_v - R f_s|² = Σ |f_v|² + |f_s|² - 2 tr(Rᵀ B)
        let rss = (sum_sq - 2.0 * (r1.transpose() * b).trace()).max(0.0);
        let n1 = f64::from(n1);
        let var1 = rss / (3.0 * n1 - 3.0).max(1.0);
        let g2 = (Vector3::from(self.sum_fs) / f64::from(self.windows)).norm_squared();
        let tilt = (var1 / (n1 * g2.max(1e-9))).sqrt();
        // yaw: the levelled horizontal specific force f' = R1 f_s against e, over every
        // window; M = Σ e f'ᵀ = (Σ e f_sᵀ) R1ᵀ
        let bh = nalgebra::Matrix2x3::from_row_slice(&self.bh);
        let m = bh * r1.transpose();
        let cross = m[(1, 0)] - m[(0, 1)];
        let dot = m[(0, 0)] + m[(1, 1)];
        let psi = cross.atan2(dot);
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), psi);
        let r = rz.into_inner() * r1;
        // residual of the horizontal fit: Σ |e - P R f_s|² = Σ|e|² - 2 tr(P R Σ f_s eᵀ) + Σ |P R f_s|²
        let p = nalgebra::Matrix2x3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0);
        let pr = p * r;
        let fo = Matrix3::from_row_slice(&self.fs_outer);
        let h_rss = (self.sum_e2 - 2.0 * (pr * bh.transpose()).trace()
            + (pr * fo * pr.transpose()).trace())
        .max(0.0);
        let n = f64::from(self.yaw_windows);
        let var_h = h_rss / (2.0 * n - 1.0).max(1.0);
        let yaw = if self.sum_e2 > 0.0 {
            (var_h / self.sum_e2).sqrt()
        } else {
            f64::INFINITY
        };
        let rotation = Rotation3::from_matrix_unchecked(r);
        let (roll, pitch, yaw_angle) = rotation.euler_angles();
        Some(MountEstimate {
            rotation,
            rpy: [roll, pitch, yaw_angle],
            sigma: [tilt, tilt, yaw],
            windows: self.windows,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A car that accelerates, brakes and turns, seen by an IMU rotated by `mount`
    /// (sensor to vehicle).
    fn drive(mount: &Rotation3<f64>) -> (Vec<ImuSample>, Vec<OnboardSample>) {
        let (mut imu, mut osd) = (Vec::new(), Vec::new());
        let g = 9.81;
        for k in 0..12_000 {
            let t = f64::from(k) * 0.01;
            // speed 10 .. 20 m/s with a 0.02 Hz acceleration cycle, turns at 0.05 Hz
            let v = 15.0 + 5.0 * (0.13 * t).sin();
            let a = 5.0 * 0.13 * (0.13 * t).cos();
            let r = 0.1 * (0.31 * t).sin();
            let f_v = Vector3::new(a, v * r, g);
            let w_v = Vector3::new(0.0, 0.0, r);
            imu.push(ImuSample {
                t,
                accel: mount.inverse() * f_v,
                gyro: mount.inverse() * w_v,
            });
            if k % 2 == 0 {
                osd.push(OnboardSample {
                    t,
                    ..OnboardSample::rolling(v, 0.0, v * r)
                });
            }
        }
        (imu, osd)
    }

    #[test]
    fn finds_a_phone_mount_from_the_drive() {
        // close to forward-right-down, a few degrees off
        let mount = Rotation3::from_euler_angles(std::f64::consts::PI + 0.03, -0.05, 0.08);
        let (imu, osd) = drive(&mount);
        let mut est = MountEstimator::new();
        est.run(&imu, &osd, &[]);
        let e = est.estimate().expect("an estimate");
        let err = (e.rotation * mount.inverse()).angle();
        assert!(err < 1e-3, "rotation error {err} rad");
        assert!(e.sigma.iter().all(|s| s.is_finite()), "{:?}", e.sigma);
    }

    #[test]
    fn yaw_is_unknown_without_horizontal_acceleration() {
        let mount = Rotation3::from_euler_angles(0.0, 0.0, 0.5);
        let mut est = MountEstimator::new();
        for k in 0..1000 {
            let t = f64::from(k) * 0.01;
            est.on_onboard(&OnboardSample {
                t,
                ..OnboardSample::rolling(0.0, 0.0, 0.0)
            });
            est.on_imu(&ImuSample {
                t,
                accel: mount.inverse() * Vector3::new(0.0, 0.0, 9.81),
                gyro: Vector3::zeros(),
            });
        }
        let e = est.estimate().expect("an estimate");
        assert!(e.sigma[2].is_infinite());
        // the tilt is known: the vertical maps onto the vertical
        assert!((e.rotation * (mount.inverse() * Vector3::z()) - Vector3::z()).norm() < 1e-9);
    }
}
