//! The CSV side of `driftless-drive/1`: which files exist, their columns
//! and units (the table in `docs/drive-format.md`, kept here once), and the
//! typed samples they hold.

use nalgebra::{Quaternion, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// The format string every `drive.json` carries.
pub const FORMAT: &str = "driftless-drive/1";

/// Maximum deviation of a truth quaternion's norm from 1.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-6;

/// One column of a drive CSV file: its name and its unit, spelled exactly
/// as `drive.json`'s `units` must spell it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Column {
    /// Header name.
    pub name: &'static str,
    /// Unit (`s`, `m`, `m/s`, `m/s^2`, `rad`, `rad/s`, `Pa`, `1`).
    pub unit: &'static str,
}

const fn col(name: &'static str, unit: &'static str) -> Column {
    Column { name, unit }
}

const IMU_COLUMNS: &[Column] = &[
    col("t", "s"),
    col("ax", "m/s^2"),
    col("ay", "m/s^2"),
    col("az", "m/s^2"),
    col("wx", "rad/s"),
    col("wy", "rad/s"),
    col("wz", "rad/s"),
];

const OSD_COLUMNS: &[Column] = &[
    col("t", "s"),
    col("speedometer", "m/s"),
    col("steering_wheel_angle", "rad"),
    col("yaw_rate", "rad/s"),
    col("lateral_acceleration", "m/s^2"),
    col("brake_pressure", "Pa"),
    col("wheel_speed_fl", "m/s"),
    col("wheel_speed_fr", "m/s"),
    col("wheel_speed_rl", "m/s"),
    col("wheel_speed_rr", "m/s"),
];

const GNSS_COLUMNS: &[Column] = &[
    col("t", "s"),
    col("x", "m"),
    col("y", "m"),
    col("z", "m"),
    col("sx", "m"),
    col("sy", "m"),
    col("sz", "m"),
];

const CORREVIT_COLUMNS: &[Column] = &[col("t", "s"), col("vx", "m/s"), col("vy", "m/s")];

const TRUTH_COLUMNS: &[Column] = &[
    col("t", "s"),
    col("x", "m"),
    col("y", "m"),
    col("z", "m"),
    col("qw", "1"),
    col("qx", "1"),
    col("qy", "1"),
    col("qz", "1"),
    col("vx", "m/s"),
    col("vy", "m/s"),
    col("vz", "m/s"),
    col("vx_h", "m/s"),
    col("vy_h", "m/s"),
];

/// The CSV files a drive may hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FileKind {
    /// `imu.csv`
    Imu,
    /// `osd.csv`
    Osd,
    /// `gnss.csv`
    Gnss,
    /// `correvit.csv`
    Correvit,
    /// `truth.csv`
    Truth,
}

impl FileKind {
    /// Every kind, in the order of the spec.
    pub const ALL: [FileKind; 5] = [
        FileKind::Imu,
        FileKind::Osd,
        FileKind::Gnss,
        FileKind::Correvit,
        FileKind::Truth,
    ];

    /// File stem, the key in `rates_hz`.
    pub fn stem(self) -> &'static str {
        match self {
            FileKind::Imu => "imu",
            FileKind::Osd => "osd",
            FileKind::Gnss => "gnss",
            FileKind::Correvit => "correvit",
            FileKind::Truth => "truth",
        }
    }

    /// File name, the key in `units`.
    pub fn file_name(self) -> &'static str {
        match self {
            FileKind::Imu => "imu.csv",
            FileKind::Osd => "osd.csv",
            FileKind::Gnss => "gnss.csv",
            FileKind::Correvit => "correvit.csv",
            FileKind::Truth => "truth.csv",
        }
    }

    /// Columns in the spec's (canonical) order; `t` is always first.
    pub fn columns(self) -> &'static [Column] {
        match self {
            FileKind::Imu => IMU_COLUMNS,
            FileKind::Osd => OSD_COLUMNS,
            FileKind::Gnss => GNSS_COLUMNS,
            FileKind::Correvit => CORREVIT_COLUMNS,
            FileKind::Truth => TRUTH_COLUMNS,
        }
    }

    /// The kind whose stem is `stem`.
    pub fn from_stem(stem: &str) -> Option<FileKind> {
        FileKind::ALL.into_iter().find(|k| k.stem() == stem)
    }

    /// The kind whose file name is `name`.
    pub fn from_file_name(name: &str) -> Option<FileKind> {
        FileKind::ALL.into_iter().find(|k| k.file_name() == name)
    }
}

impl std::fmt::Display for FileKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.file_name())
    }
}

/// A typed row of one drive file.
///
/// `from_values`/`values` use the canonical column order of
/// [`FileKind::columns`]; the reader maps the header onto it, so the order
/// in a file is free.
pub trait Record: Sized {
    /// Which file holds this record.
    const KIND: FileKind;
    /// Builds the record from finite values in canonical column order.
    fn from_values(v: &[f64]) -> Self;
    /// Appends the values in canonical column order.
    fn values(&self, out: &mut Vec<f64>);
    /// Time stamp (s).
    fn t(&self) -> f64;
}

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

impl Record for ImuSample {
    const KIND: FileKind = FileKind::Imu;
    fn from_values(v: &[f64]) -> Self {
        ImuSample {
            t: v[0],
            accel: Vector3::new(v[1], v[2], v[3]),
            gyro: Vector3::new(v[4], v[5], v[6]),
        }
    }
    fn values(&self, out: &mut Vec<f64>) {
        out.push(self.t);
        out.extend(self.accel.iter());
        out.extend(self.gyro.iter());
    }
    fn t(&self) -> f64 {
        self.t
    }
}

/// One sample of the nine onboard (CAN) channels, SI units, ISO 8855 signs.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct OsdSample {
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

impl OsdSample {
    /// A sample with all four wheels at `speed` (m/s), for tests of the consumers.
    #[cfg(test)]
    pub(crate) fn rolling(
        speed: f64,
        steering_wheel_angle: f64,
        lateral_acceleration: f64,
    ) -> OsdSample {
        OsdSample {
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

impl Record for OsdSample {
    const KIND: FileKind = FileKind::Osd;
    fn from_values(v: &[f64]) -> Self {
        OsdSample {
            t: v[0],
            speedometer: v[1],
            steering_wheel_angle: v[2],
            yaw_rate: v[3],
            lateral_acceleration: v[4],
            brake_pressure: v[5],
            wheel_speed_fl: v[6],
            wheel_speed_fr: v[7],
            wheel_speed_rl: v[8],
            wheel_speed_rr: v[9],
        }
    }
    fn values(&self, out: &mut Vec<f64>) {
        out.extend([
            self.t,
            self.speedometer,
            self.steering_wheel_angle,
            self.yaw_rate,
            self.lateral_acceleration,
            self.brake_pressure,
            self.wheel_speed_fl,
            self.wheel_speed_fr,
            self.wheel_speed_rl,
            self.wheel_speed_rr,
        ]);
    }
    fn t(&self) -> f64 {
        self.t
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

impl Record for GnssSample {
    const KIND: FileKind = FileKind::Gnss;
    fn from_values(v: &[f64]) -> Self {
        GnssSample {
            t: v[0],
            position: Vector3::new(v[1], v[2], v[3]),
            sigma: Vector3::new(v[4], v[5], v[6]),
        }
    }
    fn values(&self, out: &mut Vec<f64>) {
        out.push(self.t);
        out.extend(self.position.iter());
        out.extend(self.sigma.iter());
    }
    fn t(&self) -> f64 {
        self.t
    }
}

/// One reading of an external optical velocity sensor, already at the CoG.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CorrevitSample {
    /// Time (s).
    pub t: f64,
    /// CoG velocity in the horizontal vehicle frame (m/s).
    pub velocity: Vector2<f64>,
}

impl Record for CorrevitSample {
    const KIND: FileKind = FileKind::Correvit;
    fn from_values(v: &[f64]) -> Self {
        CorrevitSample {
            t: v[0],
            velocity: Vector2::new(v[1], v[2]),
        }
    }
    fn values(&self, out: &mut Vec<f64>) {
        out.push(self.t);
        out.extend(self.velocity.iter());
    }
    fn t(&self) -> f64 {
        self.t
    }
}

/// The reference state of the CoG.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    /// Time (s).
    pub t: f64,
    /// CoG position, ENU (m).
    pub position: Vector3<f64>,
    /// Vehicle-to-ENU orientation. Stored as read (norm within
    /// [`QUATERNION_NORM_TOLERANCE`] of 1, not renormalized) so that a
    /// load/write round trip reproduces the file.
    pub orientation: UnitQuaternion<f64>,
    /// CoG velocity, ENU (m/s).
    pub velocity: Vector3<f64>,
    /// CoG velocity in the horizontal vehicle frame (m/s): the learning
    /// target of the virtual velocity sensor.
    pub velocity_h: Vector2<f64>,
}

impl Record for TruthSample {
    const KIND: FileKind = FileKind::Truth;
    fn from_values(v: &[f64]) -> Self {
        TruthSample {
            t: v[0],
            position: Vector3::new(v[1], v[2], v[3]),
            orientation: UnitQuaternion::new_unchecked(Quaternion::new(v[4], v[5], v[6], v[7])),
            velocity: Vector3::new(v[8], v[9], v[10]),
            velocity_h: Vector2::new(v[11], v[12]),
        }
    }
    fn values(&self, out: &mut Vec<f64>) {
        let q = self.orientation.quaternion();
        out.extend([self.t, self.position.x, self.position.y, self.position.z]);
        out.extend([q.w, q.i, q.j, q.k]);
        out.extend(self.velocity.iter());
        out.extend(self.velocity_h.iter());
    }
    fn t(&self) -> f64 {
        self.t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_file_starts_with_t_in_seconds() {
        for kind in FileKind::ALL {
            assert_eq!(kind.columns()[0], col("t", "s"), "{kind}");
            assert_eq!(FileKind::from_stem(kind.stem()), Some(kind));
            assert_eq!(FileKind::from_file_name(kind.file_name()), Some(kind));
        }
    }

    fn round_trip<R: Record + PartialEq + std::fmt::Debug>() {
        let n = R::KIND.columns().len();
        let v: Vec<f64> = (0..n).map(|i| i as f64 * 0.5 + 0.25).collect();
        let r = R::from_values(&v);
        let mut out = Vec::new();
        r.values(&mut out);
        assert_eq!(out, v, "{}", R::KIND);
        assert_eq!(r.t(), v[0]);
    }

    #[test]
    fn records_keep_canonical_order() {
        round_trip::<ImuSample>();
        round_trip::<OsdSample>();
        round_trip::<GnssSample>();
        round_trip::<CorrevitSample>();
        round_trip::<TruthSample>();
    }
}
