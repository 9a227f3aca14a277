//! Synthetic, exact drives on a level road: a speed and yaw-rate profile integrated at
//! 1 kHz into the IMU's 10 ms interval means (with the Coriolis term the filter takes
//! out and the Earth's rotation), onboard samples at 50 Hz, GNSS fixes at 10 Hz.

use driftless::filter::{Eskf, ImuGrade};
use driftless::sensors::{GnssSample, ImuSample, OnboardSample, Sample, in_order};
use driftless::session::{Session, SessionConfig};
use driftless::velocity::NoCorrection;
use nalgebra::{UnitQuaternion, Vector3};

/// Gravity of the synthetic drives (m/s²).
pub const G: f64 = 9.81;

/// A drive to make.
pub struct Synthetic<'a> {
    /// Speed (m/s), its rate (m/s²) and the yaw rate (rad/s) at `t`.
    pub profile: &'a dyn Fn(f64) -> (f64, f64, f64),
    /// The drive's length (s).
    pub end: f64,
    /// Latitude (rad), for the Earth's rotation.
    pub latitude: f64,
    /// Heading at the start (rad).
    pub heading: f64,
    /// The gyro's bias (rad/s, body axes).
    pub gyro_bias: Vector3<f64>,
    /// Onboard samples are stamped this late (s) against the car's time.
    pub onboard_late: f64,
    /// Whether a fix is taken at `t`.
    pub gnss: &'a dyn Fn(f64) -> bool,
}

/// The true state at an IMU sample.
#[derive(Debug, Clone, Copy)]
pub struct Truth {
    pub t: f64,
    pub p: Vector3<f64>,
    pub heading: f64,
}

/// The drive's samples, in order, and its truth at every IMU sample.
pub fn drive(d: &Synthetic) -> (Vec<Sample>, Vec<Truth>) {
    let earth = Eskf::earth_rate_enu(d.latitude);
    let (mut p, mut heading) = (Vector3::zeros(), d.heading);
    let mut samples = Vec::new();
    let mut truth = Vec::new();
    let step = 0.001;
    let (mut sum_f, mut sum_w) = (Vector3::zeros(), Vector3::zeros());
    for k in 0..=(d.end / step).round() as i64 {
        let t = k as f64 * step;
        let (v, dv, r) = (d.profile)(t - 0.5 * step);
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, heading + 0.5 * r * step);
        let vel = q * Vector3::new(v, 0.0, 0.0);
        if k > 0 {
            let a = q * Vector3::new(dv, v * r, 0.0);
            sum_f += q.inverse() * (a + Vector3::new(0.0, 0.0, G) + 2.0 * earth.cross(&vel));
            sum_w += Vector3::new(0.0, 0.0, r) + q.inverse() * earth + d.gyro_bias;
            p += vel * step;
            heading += r * step;
        }
        let (v, _, r) = (d.profile)(t);
        if k % 10 == 0 && k > 0 {
            samples.push(Sample::Imu(ImuSample {
                t,
                accel: sum_f / 10.0,
                gyro: sum_w / 10.0,
            }));
            truth.push(Truth { t, p, heading });
            (sum_f, sum_w) = (Vector3::zeros(), Vector3::zeros());
        }
        if k % 20 == 0 {
            samples.push(Sample::Onboard(OnboardSample {
                t: t + d.onboard_late,
                speedometer: v,
                steering_wheel_angle: 0.0,
                yaw_rate: r,
                lateral_acceleration: v * r,
                brake_pressure: 0.0,
                wheel_speed_fl: v,
                wheel_speed_fr: v,
                wheel_speed_rl: v,
                wheel_speed_rr: v,
            }));
        }
        if k % 100 == 0 && (d.gnss)(t) {
            samples.push(Sample::Gnss(GnssSample {
                t,
                position: p,
                sigma: Vector3::repeat(0.02),
            }));
        }
    }
    in_order(&mut samples);
    (samples, truth)
}

/// A navigation-grade session at the CoG without a velocity source, at `latitude`.
pub fn session(latitude: f64) -> Session {
    let config = SessionConfig::vehicle(
        [0.0; 3],
        [0.0; 3],
        [0.0; 3],
        latitude,
        G,
        ImuGrade::Navigation,
    );
    Session::new(config, Box::new(NoCorrection))
}
