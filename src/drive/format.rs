//! The CSV side of `driftless-drive/1`: which files exist, their columns
//! and units (the table in `docs/drive-format.md`, kept here once), and how the
//! samples of [`crate::sensors`] map onto their rows. The onboard stream lives in
//! `osd.csv` and the external velocity in `correvit.csv`, the file names of the format.

use nalgebra::{Quaternion, UnitQuaternion, Vector2, Vector3};
use serde::Serialize;

use crate::sensors::{ExternalVelocitySample, GnssSample, ImuSample, OnboardSample};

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
    /// `osd.csv`: the onboard stream.
    #[serde(rename = "osd")]
    Onboard,
    /// `gnss.csv`
    Gnss,
    /// `correvit.csv`: the external velocity stream.
    #[serde(rename = "correvit")]
    ExternalVelocity,
    /// `truth.csv`
    Truth,
}

impl FileKind {
    /// Every kind, in the order of the spec.
    pub const ALL: [FileKind; 5] = [
        FileKind::Imu,
        FileKind::Onboard,
        FileKind::Gnss,
        FileKind::ExternalVelocity,
        FileKind::Truth,
    ];

    /// File stem, the key in `rates_hz`.
    pub fn stem(self) -> &'static str {
        match self {
            FileKind::Imu => "imu",
            FileKind::Onboard => "osd",
            FileKind::Gnss => "gnss",
            FileKind::ExternalVelocity => "correvit",
            FileKind::Truth => "truth",
        }
    }

    /// File name, the key in `units`.
    pub fn file_name(self) -> &'static str {
        match self {
            FileKind::Imu => "imu.csv",
            FileKind::Onboard => "osd.csv",
            FileKind::Gnss => "gnss.csv",
            FileKind::ExternalVelocity => "correvit.csv",
            FileKind::Truth => "truth.csv",
        }
    }

    /// Columns in the spec's (canonical) order; `t` is always first.
    pub fn columns(self) -> &'static [Column] {
        match self {
            FileKind::Imu => IMU_COLUMNS,
            FileKind::Onboard => OSD_COLUMNS,
            FileKind::Gnss => GNSS_COLUMNS,
            FileKind::ExternalVelocity => CORREVIT_COLUMNS,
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

impl Record for OnboardSample {
    const KIND: FileKind = FileKind::Onboard;
    fn from_values(v: &[f64]) -> Self {
        OnboardSample {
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

impl Record for ExternalVelocitySample {
    const KIND: FileKind = FileKind::ExternalVelocity;
    fn from_values(v: &[f64]) -> Self {
        ExternalVelocitySample {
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
        round_trip::<OnboardSample>();
        round_trip::<GnssSample>();
        round_trip::<ExternalVelocitySample>();
        round_trip::<TruthSample>();
    }
}
