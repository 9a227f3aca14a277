//! Initialisation: roll and pitch from gravity and the gyro bias from the standstill
//! means, heading, position and velocity from GNSS once the car drives straight.

use nalgebra::{UnitQuaternion, Vector3};

use crate::filter::{Eskf, Nominal, Prior};
use crate::sensors::{GnssSample, OnboardSample};

/// Speed over ground (m/s) from which the GNSS course is trusted as the heading.
const MIN_SPEED: f64 = 3.0;
/// Yaw rate (rad/s) below which the course is taken as the current heading.
const MAX_YAW_RATE: f64 = 0.02;
/// Longitudinal acceleration (m/s²) below which the 1 s GNSS velocity is the current one.
const MAX_ACCEL: f64 = 0.5;

/// Collects what initialisation needs; yields the first state and its prior.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Initializer {
    antenna: Vector3<f64>,
    earth: Vector3<f64>,
    standstill: bool,
    sum_f: Vector3<f64>,
    sum_w: Vector3<f64>,
    n: u32,
    fixes: Vec<GnssSample>,
    course: Option<(f64, Vector3<f64>, Vector3<f64>)>, // heading, antenna position, velocity
}

impl Initializer {
    /// For an antenna at `antenna` (vehicle frame) at latitude `latitude` (rad).
    pub fn new(antenna: Vector3<f64>, latitude: f64) -> Initializer {
        Initializer {
            antenna,
            earth: Eskf::earth_rate_enu(latitude),
            standstill: false,
            sum_f: Vector3::zeros(),
            sum_w: Vector3::zeros(),
            n: 0,
            fixes: Vec::new(),
            course: None,
        }
    }

    pub(crate) fn on_onboard(&mut self, s: &OnboardSample) {
        self.standstill = s.mean_wheel_speed() == 0.0;
    }

    pub(crate) fn on_gnss(&mut self, s: &GnssSample) {
        self.fixes.push(*s);
        // a course over the last second
        let Some(first) = self.fixes.iter().rev().find(|f| s.t - f.t >= 1.0) else {
            return;
        };
        let d = s.position - first.position;
        let v = d / (s.t - first.t);
        if v.xy().norm() >= MIN_SPEED {
            self.course = Some((v.y.atan2(v.x), s.position, v));
        } else {
            self.course = None;
        }
        let keep = s.t - 2.0;
        self.fixes.retain(|f| f.t >= keep);
    }

    /// One IMU sample at the CoG, vehicle frame. Returns the initial state when ready.
    pub(crate) fn on_imu(
        &mut self,
        _t: f64,
        accel: &Vector3<f64>,
        gyro: &Vector3<f64>,
    ) -> Option<(Nominal, Prior)> {
        if self.standstill {
            self.sum_f += accel;
            self.sum_w += gyro;
            self.n += 1;
            return None;
        }
        let (heading, antenna_pos, velocity) = self.course?;
        // straight and steady: the GNSS course is the heading, its 1 s velocity the velocity
        if gyro.z.abs() > MAX_YAW_RATE || accel.x.abs() > MAX_ACCEL {
            return None;
        }
        let (roll, pitch, gyro_mean) = if self.n > 0 {
            let f = self.sum_f / f64::from(self.n);
            let roll = f.y.atan2(f.z);
            let pitch = (-f.x).atan2((f.y * f.y + f.z * f.z).sqrt());
            (roll, pitch, Some(self.sum_w / f64::from(self.n)))
        } else {
            (0.0, 0.0, None)
        };
        let q = UnitQuaternion::from_euler_angles(roll, pitch, heading);
        // at standstill the gyro senses its bias and the Earth's rotation
        let b_w = gyro_mean.map_or_else(Vector3::zeros, |w| w - q.inverse() * self.earth);
        let x = Nominal {
            p: antenna_pos - q * self.antenna,
            v: Vector3::new(velocity.x, velocity.y, 0.0),
            q,
            b_a: Vector3::zeros(),
            b_w,
            s: 0.0,
        };
        let prior = Prior {
            position: Vector3::repeat(0.05f64.powi(2)),
            velocity: Vector3::repeat(0.5f64.powi(2)),
            // heading from the GNSS course
            attitude: Vector3::new(2e-3f64.powi(2), 2e-3f64.powi(2), 0.03f64.powi(2)),
            accel_bias: Vector3::repeat(2e-3f64.powi(2)),
            gyro_bias: Vector3::repeat(if gyro_mean.is_some() { 1e-11 } else { 1e-8 }),
            // the wheel-speed prior; the session puts its source's in its place
            scale: crate::velocity::WHEEL_SCALE_STD.powi(2),
        };
        Some((x, prior))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensors::OnboardSample;

    fn osd(speed: f64) -> OnboardSample {
        OnboardSample::rolling(speed, 0.0, 0.0)
    }

    #[test]
    fn levels_from_standstill_and_heads_along_the_gnss_course() {
        let lat = 48.0f64.to_radians();
        let mut init = Initializer::new(Vector3::new(0.0, 0.0, 1.0), lat);
        // standing, pitched 2 deg nose up (ISO: negative pitch), gyro bias 1e-4 on x
        let pitch: f64 = -2.0f64.to_radians();
        let tilt = UnitQuaternion::from_euler_angles(0.0, pitch, 0.0);
        let heading = 0.7;
        let q = UnitQuaternion::from_euler_angles(0.0, pitch, heading);
        let f = tilt.inverse() * Vector3::new(0.0, 0.0, 9.81);
        let w = Vector3::new(1e-4, 0.0, 0.0) + q.inverse() * Eskf::earth_rate_enu(lat);
        init.on_onboard(&osd(0.0));
        for _ in 0..100 {
            assert!(init.on_imu(0.0, &f, &w).is_none());
        }
        init.on_onboard(&osd(5.0));
        let dir = Vector3::new(heading.cos(), heading.sin(), 0.0);
        for k in 0..20 {
            let t = f64::from(k) * 0.1;
            init.on_gnss(&GnssSample {
                t,
                position: dir * 5.0 * t,
                sigma: Vector3::repeat(0.01),
            });
        }
        let (x, prior) = init
            .on_imu(2.0, &f, &Vector3::zeros())
            .expect("initialised");
        let p = prior.covariance();
        let (r, pch, y) = x.q.euler_angles();
        assert!(r.abs() < 1e-9 && (pch - pitch).abs() < 1e-9 && (y - heading).abs() < 1e-9);
        assert!((x.b_w - Vector3::new(1e-4, 0.0, 0.0)).norm() < 1e-9);
        assert!((x.v.xy().norm() - 5.0).abs() < 1e-9);
        assert!(p.cholesky().is_some());
    }

    #[test]
    fn waits_while_turning_or_accelerating() {
        let mut init = Initializer::new(Vector3::zeros(), 0.8);
        init.on_onboard(&osd(5.0));
        for k in 0..20 {
            let t = f64::from(k) * 0.1;
            init.on_gnss(&GnssSample {
                t,
                position: Vector3::new(5.0 * t, 0.0, 0.0),
                sigma: Vector3::repeat(0.01),
            });
        }
        let g = Vector3::new(0.0, 0.0, 9.81);
        assert!(init.on_imu(2.0, &g, &Vector3::new(0.0, 0.0, 0.3)).is_none());
        assert!(
            init.on_imu(2.0, &(g + Vector3::new(2.0, 0.0, 0.0)), &Vector3::zeros())
                .is_none()
        );
        assert!(init.on_imu(2.0, &g, &Vector3::zeros()).is_some());
    }
}
