//! The samples every part of driftless speaks: IMU, onboard (CAN), GNSS and external
//! velocity readings, and the one order in which a session applies them.
//!
//! These are the estimator's own types (as PX4's `imuSample`/`gnssSample` are EKF2's):
//! the filter, the velocity sources, the session and the transports use them; recorded
//! drives (`crate::drive`) read and write them. Units are SI, frames as documented on
//! each field; nothing here does I/O. Each stream has one name, the same in code, in
//! `proto/driftless/v1` and in the REST API: `imu`, `onboard`, `gnss`,
//! `external_velocity` ([`Sample::stream`]).

use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// The largest delay of the onboard channels behind the IMU (s) that a session measures
/// and compensates (`calibration::DelayEstimator`); a learned bundle's training delay is
/// within it.
pub const MAX_ONBOARD_DELAY: f64 = 0.3;

/// The highest rate (Hz) a session's histories are sized for: a buffer that keeps
/// seconds of a stream keeps at most this many samples a second of them, whatever a
/// client sends (far above a car's sensors: IMUs at 100-1000 Hz, CAN messages at 100 Hz).
pub const MAX_BUFFERED_RATE_HZ: f64 = 2000.0;

/// One IMU reading in the IMU's own sensor frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImuSample {
    /// Time (s).
    pub t: f64,
    /// Specific force (m/s^2), gravity included: at rest and level `az` is about +9.81.
    pub accel: Vector3<f64>,
    /// Angular rate (rad/s).
    pub gyro: Vector3<f64>,
}

/// One sample of the nine onboard (CAN) channels, SI units, ISO 8855 signs.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct OnboardSample {
    /// CAN receive time (s).
    pub t: f64,
    /// Dashboard speed (m/s).
    pub speedometer: f64,
    /// Steering *wheel* angle (rad), positive to the left.
    pub steering_wheel_angle: f64,
    /// ESC yaw rate (rad/s), positive to the left.
    pub yaw_rate: f64,
    /// ESC lateral acceleration (m/s^2), positive to the left.
    pub lateral_acceleration: f64,
    /// Master cylinder brake pressure, gauge (Pa).
    pub brake_pressure: f64,
    /// Front-left wheel speed (m/s).
    pub wheel_speed_fl: f64,
    /// Front-right wheel speed (m/s).
    pub wheel_speed_fr: f64,
    /// Rear-left wheel speed (m/s).
    pub wheel_speed_rl: f64,
    /// Rear-right wheel speed (m/s).
    pub wheel_speed_rr: f64,
}

impl OnboardSample {
    /// A sample with all four wheels at `speed` (m/s), for tests of the consumers.
    #[cfg(test)]
    pub(crate) fn rolling(
        speed: f64,
        steering_wheel_angle: f64,
        lateral_acceleration: f64,
    ) -> OnboardSample {
        OnboardSample {
            t: 0.0,
            speedometer: speed,
            steering_wheel_angle,
            yaw_rate: 0.0,
            lateral_acceleration,
            brake_pressure: 0.0,
            wheel_speed_fl: speed,
            wheel_speed_fr: speed,
            wheel_speed_rl: speed,
            wheel_speed_rr: speed,
        }
    }

    /// Mean of the four wheel speeds (m/s).
    pub fn mean_wheel_speed(&self) -> f64 {
        0.25 * (self.wheel_speed_fl
            + self.wheel_speed_fr
            + self.wheel_speed_rl
            + self.wheel_speed_rr)
    }
}

/// One GNSS fix of the antenna.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GnssSample {
    /// Time of fix (s).
    pub t: f64,
    /// Antenna position, ENU (m).
    pub position: Vector3<f64>,
    /// 1-sigma of each position component as reported by the receiver (m).
    pub sigma: Vector3<f64>,
}

/// One reading of an external optical velocity sensor, already at the CoG.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExternalVelocitySample {
    /// Time (s).
    pub t: f64,
    /// CoG velocity in the horizontal vehicle frame (m/s).
    pub velocity: Vector2<f64>,
}

/// One sample of any stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
// serialized under the stream names; the aliases read snapshots of servers that named
// the variants `Osd` and `External`
#[serde(rename_all = "snake_case")]
pub enum Sample {
    /// Onboard (CAN) channels.
    #[serde(alias = "Osd")]
    Onboard(OnboardSample),
    /// External velocity sensor (a Correvit-class optical sensor).
    #[serde(alias = "External")]
    ExternalVelocity(ExternalVelocitySample),
    /// GNSS antenna fix.
    #[serde(alias = "Gnss")]
    Gnss(GnssSample),
    /// IMU interval mean: the filter advances on these.
    #[serde(alias = "Imu")]
    Imu(ImuSample),
}

impl Sample {
    /// Its timestamp (s).
    pub fn t(&self) -> f64 {
        match self {
            Sample::Onboard(s) => s.t,
            Sample::ExternalVelocity(s) => s.t,
            Sample::Gnss(s) => s.t,
            Sample::Imu(s) => s.t,
        }
    }

    /// Rank at equal time: everything stamped at or before an IMU sample is applied
    /// before it, onboard first (its velocity), then external, then GNSS.
    fn rank(&self) -> u8 {
        match self {
            Sample::Onboard(_) => 0,
            Sample::ExternalVelocity(_) => 1,
            Sample::Gnss(_) => 2,
            Sample::Imu(_) => 3,
        }
    }

    /// The application order key.
    pub fn key(&self) -> (f64, u8) {
        (self.t(), self.rank())
    }

    /// The least time (s) between two samples of its stream: a closer one is no sensor's
    /// and is refused (a client's samples 1e-300 s apart turn every rate the session
    /// derives from them infinite, and would crowd its histories). Far below any real
    /// sensor's period: an IMU at 10 kHz, a GNSS receiver at 200 Hz; onboard rows and an
    /// external sensor's samples at 1 MHz, as a logger stamps CAN frames as they arrive
    /// (5 µs apart within one poll of comma2k19's).
    pub fn min_interval(&self) -> f64 {
        match self {
            Sample::Onboard(_) | Sample::ExternalVelocity(_) => 1e-6,
            Sample::Gnss(_) => 5e-3,
            Sample::Imu(_) => 1e-4,
        }
    }

    /// The stream's name, for messages.
    pub fn stream(&self) -> &'static str {
        match self {
            Sample::Onboard(_) => "onboard",
            Sample::ExternalVelocity(_) => "external_velocity",
            Sample::Gnss(_) => "gnss",
            Sample::Imu(_) => "imu",
        }
    }

    /// The first non-finite, impossible or physically absurd field, as `(field,
    /// reason)`. The bounds ([`LIMITS`]) are far beyond any road vehicle and its sensors:
    /// they keep a hostile or broken client's numbers out of the filter's arithmetic,
    /// where a finite 1e200 turns into a non-finite covariance.
    pub fn problem(&self) -> Option<(&'static str, &'static str)> {
        const NOT_FINITE: &str = "not a finite number";
        let t = self.t();
        if !t.is_finite() {
            return Some(("t", NOT_FINITE));
        }
        if t.abs() > MAX_TIME_S {
            return Some(("t", LIMITS.time));
        }
        let check = |fields: &[(&'static str, f64, f64, &'static str)]| {
            fields.iter().find_map(|&(f, v, max, why)| {
                if !v.is_finite() {
                    Some((f, NOT_FINITE))
                } else if v.abs() > max {
                    Some((f, why))
                } else {
                    None
                }
            })
        };
        let l = &LIMITS;
        match self {
            Sample::Imu(s) => check(&[
                ("accel.x", s.accel.x, l.accel, l.accel_why),
                ("accel.y", s.accel.y, l.accel, l.accel_why),
                ("accel.z", s.accel.z, l.accel, l.accel_why),
                ("gyro.x", s.gyro.x, l.gyro, l.gyro_why),
                ("gyro.y", s.gyro.y, l.gyro, l.gyro_why),
                ("gyro.z", s.gyro.z, l.gyro, l.gyro_why),
            ]),
            Sample::Onboard(s) => check(&[
                ("speedometer", s.speedometer, l.speed, l.speed_why),
                (
                    "steering_wheel_angle",
                    s.steering_wheel_angle,
                    l.steering,
                    l.steering_why,
                ),
                ("yaw_rate", s.yaw_rate, l.gyro, l.gyro_why),
                (
                    "lateral_acceleration",
                    s.lateral_acceleration,
                    l.accel,
                    l.accel_why,
                ),
                (
                    "brake_pressure",
                    s.brake_pressure,
                    l.pressure,
                    l.pressure_why,
                ),
                ("wheel_speed_fl", s.wheel_speed_fl, l.speed, l.speed_why),
                ("wheel_speed_fr", s.wheel_speed_fr, l.speed, l.speed_why),
                ("wheel_speed_rl", s.wheel_speed_rl, l.speed, l.speed_why),
                ("wheel_speed_rr", s.wheel_speed_rr, l.speed, l.speed_why),
            ]),
            Sample::ExternalVelocity(s) => check(&[
                ("vx", s.velocity.x, l.speed, l.speed_why),
                ("vy", s.velocity.y, l.speed, l.speed_why),
            ]),
            Sample::Gnss(s) => check(&[
                ("position.x", s.position.x, l.position, l.position_why),
                ("position.y", s.position.y, l.position, l.position_why),
                ("position.z", s.position.z, l.position, l.position_why),
                ("sigma.x", s.sigma.x, l.sigma, l.sigma_why),
                ("sigma.y", s.sigma.y, l.sigma, l.sigma_why),
                ("sigma.z", s.sigma.z, l.sigma, l.sigma_why),
            ])
            .or_else(|| {
                (s.sigma.iter().any(|v| *v < l.min_sigma)).then_some(("sigma", l.min_sigma_why))
            }),
        }
    }
}

/// The largest time a sample may carry, either side of zero (s): 1e10 s holds a Unix
/// clock for centuries at a resolution (2 µs) far below the IMU's period; nanosecond
/// clocks must be scaled. (A recording's first fix may be stamped just before zero.)
pub const MAX_TIME_S: f64 = 1e10;

/// The bounds of [`Sample::problem`] and the reasons it gives.
pub struct Limits {
    /// Why a time is refused.
    pub time: &'static str,
    /// Specific force, lateral acceleration (m/s²).
    pub accel: f64,
    /// See `accel`.
    pub accel_why: &'static str,
    /// Angular rates, yaw rate (rad/s).
    pub gyro: f64,
    /// See `gyro`.
    pub gyro_why: &'static str,
    /// Speeds (m/s).
    pub speed: f64,
    /// See `speed`.
    pub speed_why: &'static str,
    /// Steering-wheel angle (rad).
    pub steering: f64,
    /// See `steering`.
    pub steering_why: &'static str,
    /// Brake pressure (Pa).
    pub pressure: f64,
    /// See `pressure`.
    pub pressure_why: &'static str,
    /// ENU position of a fix (m).
    pub position: f64,
    /// See `position`.
    pub position_why: &'static str,
    /// A fix's sigma (m), at most.
    pub sigma: f64,
    /// See `sigma`.
    pub sigma_why: &'static str,
    /// A fix's sigma (m), at least.
    pub min_sigma: f64,
    /// See `min_sigma`.
    pub min_sigma_why: &'static str,
}

/// What no road vehicle's sensor reads: a crash sensor's 100 g, a MEMS gyro's 2000 deg/s
/// range with margin, 150 m/s, twenty radians of steering wheel (three turns lock to
/// lock is 9.4), 100 MPa of brake line, a fix beyond 10 000 km of the ENU origin.
pub const LIMITS: Limits = Limits {
    time: "must be within -1e10 .. 1e10 s (a nanosecond clock must be scaled to seconds)",
    accel: 1000.0,
    accel_why: "beyond 1000 m/s², more than any vehicle or IMU gives",
    gyro: 50.0,
    gyro_why: "beyond 50 rad/s, more than any vehicle or gyro gives",
    speed: 150.0,
    speed_why: "beyond 150 m/s, more than any road vehicle drives",
    steering: 20.0,
    steering_why: "beyond 20 rad, more than any steering wheel turns",
    pressure: 1e8,
    pressure_why: "beyond 1e8 Pa, more than any brake line holds",
    position: 1e7,
    position_why: "beyond 1e7 m of the ENU origin",
    sigma: 1e4,
    sigma_why: "beyond 1e4 m: no fix at all",
    min_sigma: 1e-3,
    min_sigma_why: "must be at least 1 mm (no receiver is surer)",
};

/// Sorts samples into the application order (stable: equal keys keep their order).
pub fn in_order(samples: &mut [Sample]) {
    samples.sort_by(|a, b| {
        let (ka, kb) = (a.key(), b.key());
        ka.0.total_cmp(&kb.0).then(ka.1.cmp(&kb.1))
    });
}

/// Samples for the tests of the consumers.
#[cfg(test)]
pub(crate) mod samples {
    use super::*;

    /// An IMU at rest and level at `t`.
    pub fn imu(t: f64) -> Sample {
        Sample::Imu(ImuSample {
            t,
            accel: Vector3::new(0.0, 0.0, 9.81),
            gyro: Vector3::zeros(),
        })
    }

    /// A standing car's onboard sample at `t`.
    pub fn osd(t: f64) -> Sample {
        Sample::Onboard(OnboardSample {
            t,
            ..OnboardSample::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use super::samples::{imu, osd};

    #[test]
    fn absurd_values_are_refused_with_their_field() {
        let mut s = imu(1.0);
        assert_eq!(s.problem(), None);
        if let Sample::Imu(x) = &mut s {
            x.accel.y = 1e200;
        }
        assert_eq!(s.problem().map(|p| p.0), Some("accel.y"));
        for t in [-2e10, 1e300, MAX_TIME_S * 1.01] {
            let mut s = osd(t);
            assert_eq!(s.problem().map(|p| p.0), Some("t"), "{t}");
            if let Sample::Onboard(o) = &mut s {
                o.t = 1.7e9; // a Unix clock is fine
                o.wheel_speed_rr = -200.0;
            }
            assert_eq!(s.problem().map(|p| p.0), Some("wheel_speed_rr"));
        }
        let fix = |sigma: f64| {
            Sample::Gnss(GnssSample {
                t: 1.0,
                position: Vector3::new(1e3, -2e3, 50.0),
                sigma: Vector3::new(0.02, sigma, 0.05),
            })
        };
        assert_eq!(fix(0.01).problem(), None);
        assert_eq!(fix(1e-300).problem().map(|p| p.0), Some("sigma"));
        assert_eq!(fix(1e5).problem().map(|p| p.0), Some("sigma.y"));
    }

    #[test]
    fn the_application_order_puts_onboard_external_gnss_before_imu_at_one_time() {
        let mut v = vec![imu(2.0), osd(2.0), imu(1.0), osd(1.5)];
        in_order(&mut v);
        let keys: Vec<(f64, u8)> = v.iter().map(Sample::key).collect();
        assert_eq!(keys, vec![(1.0, 3), (1.5, 0), (2.0, 0), (2.0, 3)]);
    }

    #[test]
    fn samples_serialize_under_the_stream_names_and_read_the_old_ones() {
        let s = osd(1.5);
        let json = serde_json::to_value(s).expect("serialize");
        assert!(json.get("onboard").is_some(), "{json}");
        assert_eq!(
            Sample::Onboard(OnboardSample::default()).stream(),
            "onboard"
        );
        let old = serde_json::json!({"Osd": json["onboard"].clone()});
        assert_eq!(serde_json::from_value::<Sample>(old).expect("old name"), s);
        let ext = Sample::ExternalVelocity(ExternalVelocitySample {
            t: 2.0,
            velocity: Vector2::new(10.0, 0.1),
        });
        let json = serde_json::to_value(ext).expect("serialize");
        assert_eq!(ext.stream(), "external_velocity");
        let old = serde_json::json!({"External": json["external_velocity"].clone()});
        assert_eq!(
            serde_json::from_value::<Sample>(old).expect("old name"),
            ext
        );
    }
}
