//! IMU grades: the process noise and the bias priors of a class of sensor, from a
//! representative datasheet of the class. A session picks one (the drive's
//! `imu_grade` or the open request's), so that a phone is not filtered as if it were a
//! fibre-optic INS: an overconfident filter refuses the GNSS fixes that should correct it.

use std::f64::consts::PI;

use super::ImuNoise;
use crate::units::G;

const DEG: f64 = PI / 180.0;
/// 1 micro-g (m/s²).
const UG: f64 = 1e-6 * G;
/// 1 deg/h (rad/s).
const DEG_PER_H: f64 = DEG / 3600.0;

/// A class of IMU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImuGrade {
    /// Navigation grade (fibre-optic or ring-laser gyros): the simulator's ADMA-class
    /// preset and the filter's historic figures.
    #[default]
    Navigation,
    /// Tactical grade MEMS/FOG (1 to 10 deg/h).
    Tactical,
    /// Automotive MEMS (an ESC or ADAS inertial sensor).
    Automotive,
    /// Consumer MEMS: a phone's IMU.
    Consumer,
}

/// What a grade sets: the process noise and the 1-sigma prior of the biases.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GradeSpec {
    /// Process noise densities.
    pub noise: ImuNoise,
    /// Prior 1-sigma of each accelerometer bias (m/s²) when nothing measured it.
    pub accel_bias: f64,
    /// Prior 1-sigma of each gyro bias (rad/s) when nothing measured it.
    pub gyro_bias: f64,
    /// Where the figures come from.
    pub datasheet: &'static str,
    /// In a car the sensor's noise is not its datasheet's: the session measures it and
    /// takes the excess as process noise (`Eskf::set_measured_noise`). True for the MEMS
    /// grades, whose datasheet figure is measured at rest: a phone in its holder showed 15
    /// to 35 times it, and with the datasheet figures alone the filter was sure of an
    /// attitude the vibration had moved (`docs/real-drives.md`). False for navigation
    /// and tactical units, mounted on isolators: there the rapid changes between samples
    /// are the car's own motion, which the sensor resolves (on the simulated drives,
    /// counting them as noise doubled the drift of a 10-minute outage).
    pub vibration: bool,
}

impl ImuGrade {
    /// Every grade, for messages and tests.
    pub const ALL: [ImuGrade; 4] = [
        ImuGrade::Navigation,
        ImuGrade::Tactical,
        ImuGrade::Automotive,
        ImuGrade::Consumer,
    ];

    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            ImuGrade::Navigation => "navigation",
            ImuGrade::Tactical => "tactical",
            ImuGrade::Automotive => "automotive",
            ImuGrade::Consumer => "consumer",
        }
    }

    /// The grade's figures.
    pub fn spec(self) -> GradeSpec {
        match self {
            // the simulator's ADMA-class preset (lab/driftless_lab/sim/imu.py): ARW 0.01
            // deg/sqrt(h), accel 30 ug/sqrt(Hz), turn-on biases 0.5 deg/h and 300 ug
            ImuGrade::Navigation => GradeSpec {
                noise: ImuNoise::NAVIGATION,
                accel_bias: 300.0 * UG,
                gyro_bias: 0.5 * DEG_PER_H,
                datasheet: "GeneSys ADMA-class FOG/servo IMU",
                vibration: false,
            },
            // Honeywell HG4930 datasheet: ARW 0.04 deg/sqrt(h), gyro bias in-run 0.25
            // deg/h (repeatability 7 deg/h), VRW 0.03 m/s/sqrt(h), accel bias 1.7 mg
            ImuGrade::Tactical => GradeSpec {
                noise: ImuNoise {
                    accel_white: 0.03 / 60.0,
                    gyro_white: 0.04 * DEG / 60.0,
                    accel_bias_walk: 2e-5,
                    gyro_bias_walk: 0.25 * DEG_PER_H / 10.0,
                },
                accel_bias: 1.7e-3 * G,
                gyro_bias: 7.0 * DEG_PER_H,
                datasheet: "Honeywell HG4930",
                vibration: false,
            },
            // ST ASM330LHH datasheet (automotive): gyro rate noise 5 mdps/sqrt(Hz),
            // zero-rate level +-0.5 dps; accel noise 60 ug/sqrt(Hz), zero-g +-20 mg
            // (taken as 3 sigma)
            ImuGrade::Automotive => GradeSpec {
                noise: ImuNoise {
                    accel_white: 60.0 * UG,
                    gyro_white: 5e-3 * DEG,
                    accel_bias_walk: 1e-4,
                    gyro_bias_walk: 1e-5,
                },
                accel_bias: 20e-3 * G / 3.0,
                gyro_bias: 0.5 * DEG / 3.0,
                datasheet: "ST ASM330LHH",
                vibration: true,
            },
            // Bosch BMI160 datasheet (phones): gyro noise 0.007 dps/sqrt(Hz), zero-rate
            // offset +-3 dps before the phone's own calibration (its calibrated output
            // keeps a fraction: 0.3 dps taken as 3 sigma); accel noise 180 ug/sqrt(Hz),
            // zero-g offset +-40 mg (3 sigma)
            ImuGrade::Consumer => GradeSpec {
                noise: ImuNoise {
                    accel_white: 180.0 * UG,
                    gyro_white: 0.007 * DEG,
                    accel_bias_walk: 3e-4,
                    gyro_bias_walk: 3e-5,
                },
                accel_bias: 40e-3 * G / 3.0,
                gyro_bias: 0.3 * DEG / 3.0,
                datasheet: "Bosch BMI160",
                vibration: true,
            },
        }
    }
}

impl std::fmt::Display for ImuGrade {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ImuGrade {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ImuGrade::ALL
            .into_iter()
            .find(|g| g.name() == s)
            .ok_or_else(|| {
                format!("unknown IMU grade {s:?} (navigation, tactical, automotive, consumer)")
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grades_get_noisier_down_the_line() {
        for w in ImuGrade::ALL.windows(2) {
            let (a, b) = (w[0].spec(), w[1].spec());
            assert!(a.noise.gyro_white < b.noise.gyro_white, "{} {}", w[0], w[1]);
            assert!(
                a.noise.accel_white < b.noise.accel_white,
                "{} {}",
                w[0],
                w[1]
            );
            // the bias priors depend on calibration (a phone calibrates its gyro): positive
            assert!(a.gyro_bias > 0.0 && a.accel_bias > 0.0);
        }
        for g in ImuGrade::ALL {
            assert_eq!(g.name().parse::<ImuGrade>(), Ok(g));
        }
    }
}
