//! A bundle's inputs for one vehicle: onboard channels, and quantities derived from them
//! and the vehicle's geometry.
//!
//! A model that reads only the onboard channels must learn one car's wheelbase, steering
//! ratio and track from its training drives, and carries them to every other car. The
//! derived channels put the geometry into the inputs (the path curvature of the steering,
//! the yaw rate of the rear wheels, the lateral velocity of a car without slip), so that
//! one bundle serves vehicles of other sizes. The lab computes the same channels for
//! training (`lab/driftless_lab/model/data.py`, `DERIVED`).

use crate::sensors::OnboardSample;
use crate::velocity::registry::Geometry;

/// One onboard channel (the OSD columns of the drive format, SI units).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Onboard {
    /// `speedometer` (m/s).
    Speedometer,
    /// `steering_wheel_angle` (rad).
    SteeringWheelAngle,
    /// `yaw_rate` (rad/s).
    YawRate,
    /// `lateral_acceleration` (m/s²).
    LateralAcceleration,
    /// `brake_pressure` (Pa).
    BrakePressure,
    /// `wheel_speed_fl` (m/s).
    WheelSpeedFl,
    /// `wheel_speed_fr` (m/s).
    WheelSpeedFr,
    /// `wheel_speed_rl` (m/s).
    WheelSpeedRl,
    /// `wheel_speed_rr` (m/s).
    WheelSpeedRr,
}

impl Onboard {
    /// The channel of a column name.
    pub fn from_name(name: &str) -> Option<Onboard> {
        Some(match name {
            "speedometer" => Onboard::Speedometer,
            "steering_wheel_angle" => Onboard::SteeringWheelAngle,
            "yaw_rate" => Onboard::YawRate,
            "lateral_acceleration" => Onboard::LateralAcceleration,
            "brake_pressure" => Onboard::BrakePressure,
            "wheel_speed_fl" => Onboard::WheelSpeedFl,
            "wheel_speed_fr" => Onboard::WheelSpeedFr,
            "wheel_speed_rl" => Onboard::WheelSpeedRl,
            "wheel_speed_rr" => Onboard::WheelSpeedRr,
            _ => return None,
        })
    }

    /// Its value in a sample.
    pub fn of(self, s: &OnboardSample) -> f64 {
        match self {
            Onboard::Speedometer => s.speedometer,
            Onboard::SteeringWheelAngle => s.steering_wheel_angle,
            Onboard::YawRate => s.yaw_rate,
            Onboard::LateralAcceleration => s.lateral_acceleration,
            Onboard::BrakePressure => s.brake_pressure,
            Onboard::WheelSpeedFl => s.wheel_speed_fl,
            Onboard::WheelSpeedFr => s.wheel_speed_fr,
            Onboard::WheelSpeedRl => s.wheel_speed_rl,
            Onboard::WheelSpeedRr => s.wheel_speed_rr,
        }
    }
}

/// A channel derived from the onboard channels and the vehicle's geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Derived {
    /// `steer_curvature` (1/m): tan(δ_sw / ratio) / wheelbase, the path curvature of a
    /// car without slip.
    SteerCurvature,
    /// `wheel_yaw_rate` (rad/s): (v_rr − v_rl) / rear track, the yaw rate the rear
    /// wheels see.
    WheelYawRate,
    /// `kinematic_vy` (m/s): yaw rate × (wheelbase − CoG to front axle), the CoG's
    /// lateral velocity of a car without slip.
    KinematicVy,
}

impl Derived {
    /// Every derived channel: name and SI unit.
    pub const ALL: [(Derived, &'static str, &'static str); 3] = [
        (Derived::SteerCurvature, "steer_curvature", "1/m"),
        (Derived::WheelYawRate, "wheel_yaw_rate", "rad/s"),
        (Derived::KinematicVy, "kinematic_vy", "m/s"),
    ];

    /// The channel of a name.
    pub fn from_name(name: &str) -> Option<Derived> {
        Self::ALL
            .iter()
            .find(|(_, n, _)| *n == name)
            .map(|(d, ..)| *d)
    }
}

/// A model input: what the bundle's `inputs.channels` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// An onboard column.
    Onboard(Onboard),
    /// A quantity of the onboard columns and the vehicle.
    Derived(Derived),
}

impl Channel {
    /// The input of a name, onboard or derived.
    pub fn from_name(name: &str) -> Option<Channel> {
        Onboard::from_name(name)
            .map(Channel::Onboard)
            .or_else(|| Derived::from_name(name).map(Channel::Derived))
    }
}

/// One input resolved for a vehicle: its geometry folded in.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Resolved {
    Onboard(Onboard),
    SteerCurvature { ratio: f64, wheelbase_m: f64 },
    WheelYawRate { track_rear_m: f64 },
    KinematicVy { cog_to_rear_axle_m: f64 },
}

/// The inputs of a bundle for one vehicle, in the bundle's order.
#[derive(Debug, Clone, PartialEq)]
pub struct InputMap(Vec<Resolved>);

impl InputMap {
    /// The inputs named by `channels` for a vehicle of `geometry`. A derived channel
    /// needs the geometry it is made of; the error names the missing field.
    pub fn new(channels: &[Channel], geometry: &Geometry) -> Result<InputMap, &'static str> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let wheelbase = || {
            Some(geometry.wheelbase_m)
                .filter(|v| positive(*v))
                .ok_or("wheelbase_m")
        };
        channels
            .iter()
            .map(|c| {
                Ok(match *c {
                    Channel::Onboard(o) => Resolved::Onboard(o),
                    Channel::Derived(Derived::SteerCurvature) => Resolved::SteerCurvature {
                        ratio: geometry
                            .steering_ratio
                            .filter(|v| positive(*v))
                            .ok_or("steering_ratio")?,
                        wheelbase_m: wheelbase()?,
                    },
                    Channel::Derived(Derived::WheelYawRate) => Resolved::WheelYawRate {
                        track_rear_m: geometry
                            .track_rear_m
                            .filter(|v| positive(*v))
                            .ok_or("track_rear_m")?,
                    },
                    Channel::Derived(Derived::KinematicVy) => {
                        let rear = wheelbase()? - geometry.cog_to_front_axle_m;
                        if !(geometry.cog_to_front_axle_m.is_finite() && rear.is_finite()) {
                            return Err("cog_to_front_axle_m");
                        }
                        Resolved::KinematicVy {
                            cog_to_rear_axle_m: rear,
                        }
                    }
                })
            })
            .collect::<Result<_, _>>()
            .map(InputMap)
    }

    /// How many inputs.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The inputs of a sample as the graphs take them (f32, raw SI; normalized inside).
    /// Computed in f64 and rounded once, as the lab does.
    pub fn values(&self, s: &OnboardSample) -> Vec<f32> {
        self.0
            .iter()
            .map(|r| {
                (match *r {
                    Resolved::Onboard(o) => o.of(s),
                    Resolved::SteerCurvature { ratio, wheelbase_m } => {
                        (s.steering_wheel_angle / ratio).tan() / wheelbase_m
                    }
                    Resolved::WheelYawRate { track_rear_m } => {
                        (s.wheel_speed_rr - s.wheel_speed_rl) / track_rear_m
                    }
                    Resolved::KinematicVy { cog_to_rear_axle_m } => s.yaw_rate * cog_to_rear_axle_m,
                }) as f32
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry() -> Geometry {
        Geometry {
            wheelbase_m: 2.6,
            cog_to_front_axle_m: 1.1,
            steering_ratio: Some(15.0),
            track_rear_m: Some(1.5),
        }
    }

    fn sample() -> OnboardSample {
        OnboardSample {
            t: 1.0,
            speedometer: 20.0,
            steering_wheel_angle: 0.3,
            yaw_rate: 0.2,
            lateral_acceleration: 4.0,
            brake_pressure: 0.0,
            wheel_speed_fl: 20.1,
            wheel_speed_fr: 20.5,
            wheel_speed_rl: 19.9,
            wheel_speed_rr: 20.2,
        }
    }

    #[test]
    fn the_derived_channels_are_the_geometry_formulas() {
        let names = [
            "yaw_rate",
            "steer_curvature",
            "wheel_yaw_rate",
            "kinematic_vy",
        ];
        let channels: Vec<Channel> = names
            .iter()
            .map(|n| Channel::from_name(n).expect("known"))
            .collect();
        let v = InputMap::new(&channels, &geometry())
            .expect("geometry is complete")
            .values(&sample());
        let expect = [
            0.2,
            (0.3f64 / 15.0).tan() / 2.6,
            (20.2 - 19.9) / 1.5,
            0.2 * (2.6 - 1.1),
        ];
        for (got, want) in v.iter().zip(expect) {
            assert_eq!(*got, want as f32);
        }
    }

    #[test]
    fn a_derived_channel_names_the_geometry_it_lacks() {
        let need = |name: &str, g: Geometry| {
            InputMap::new(&[Channel::from_name(name).expect("known")], &g).expect_err("lacks")
        };
        let mut g = geometry();
        g.steering_ratio = None;
        assert_eq!(need("steer_curvature", g), "steering_ratio");
        let mut g = geometry();
        g.track_rear_m = Some(f64::NAN);
        assert_eq!(need("wheel_yaw_rate", g), "track_rear_m");
        let mut g = geometry();
        g.wheelbase_m = 0.0;
        assert_eq!(need("kinematic_vy", g), "wheelbase_m");
        // onboard channels need nothing of the vehicle
        let map = InputMap::new(
            &[Channel::from_name("speedometer").expect("known")],
            &Geometry::default(),
        )
        .expect("no geometry needed");
        assert_eq!(map.values(&sample()), [20.0]);
        assert!(Channel::from_name("warp_drive").is_none());
    }
}
