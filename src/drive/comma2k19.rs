//! The comma2k19 importer: one segment folder of the data set (NumPy arrays on the
//! EON's boot clock) and the car's DBC into a drive.
//!
//! What the data taught (numbers in `docs/real-drives.md`):
//! * the onboard channels are decoded from the raw CAN frames through the DBC; each
//!   message is read from the bus that carries most of its frames (an id can mean
//!   something else on another bus: 548 is a brake message on bus 0, a radar track on
//!   bus 1). One onboard row per wheel-speed frame, the other channels held from their
//!   latest frame;
//! * the IMU is a phone in its holder, close to forward-right-down: its mount is
//!   estimated from the drive ([`crate::calibration::MountEstimator`]);
//! * the u-blox fixes are logged about 0.2 s after their epoch: each is stamped at its
//!   epoch, from its UTC time and the tie of GPS time to the boot clock that the raw
//!   u-blox measurements give;
//! * the reference pose is the camera's (comma's fusion of this very IMU and raw GNSS):
//!   written as `truth.csv`, with the vehicle's attitude as the camera's turned by the
//!   estimated mount, and the caveats recorded in `drive.json`.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, Rotation3, UnitQuaternion, Vector2, Vector3};
use serde_json::{Map, Value, json};

use super::can::{self, Database, DbcError};
use super::checks::{self, CheckStatus};
use super::inspect::nominal_rate;
use super::meta::{DriveMeta, ImuGrade, Mount, Mounts, Origin, Source, SourceKind, Vehicle};
use super::npy::{self, NpyError};
use super::{Drive, FORMAT, FileKind, TruthSample};
use crate::calibration::{DelayEstimator, MountEstimate, MountEstimator};
use crate::geo::{EnuFrame, Geodetic};
use crate::sensors::{GnssSample, ImuSample, OnboardSample};
use crate::units;

/// Why an import failed.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// An array could not be read.
    #[error(transparent)]
    Npy(#[from] NpyError),
    /// The DBC could not be used.
    #[error(transparent)]
    Dbc(#[from] DbcError),
    /// The segment lacks something or contradicts itself.
    #[error("{0}")]
    Invalid(String),
    /// A sign-convention check failed (see `driftless drive inspect`).
    #[error("convention check {name} failed: {detail} (--skip-checks imports anyway)")]
    Check {
        /// The check.
        name: String,
        /// Its evidence.
        detail: String,
    },
}

/// What an import may be told.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Drive name.
    pub name: String,
    /// The DBC: a file, or a folder holding one of the DBC files of a known car.
    pub dbc: PathBuf,
    /// 1-sigma of a fix (m): horizontal, vertical. The live u-blox messages of the data
    /// set carry no accuracy; `None`: the fixes' own scatter about their local track
    /// ([`fix_scatter`]).
    pub gnss_sigma_m: Option<[f64; 2]>,
    /// Pascal per count of the brake-pressure signal, if known; without it the channel
    /// is written as 0 (the DBC gives it no physical scale).
    pub brake_pa_per_count: Option<f64>,
    /// Geometry overrides.
    pub wheelbase_m: Option<f64>,
    /// See `wheelbase_m`.
    pub track_m: Option<f64>,
    /// See `wheelbase_m`.
    pub steering_ratio: Option<f64>,
    /// Import even when a convention check fails (the failure is recorded).
    pub skip_checks: bool,
}

/// The smallest per-fix sigma the importer gives (m): below it the scatter is the
/// receiver's smoothing and the messages' rounding, not its accuracy.
pub const MIN_FIX_SIGMA_M: f64 = 0.1;

/// The fixes' scatter (m, horizontal per axis and vertical): the RMS residual of each
/// fix about a quadratic through its neighbours within one second (itself left out),
/// scaled for the fit's own variance. It measures the fix-to-fix noise a filter takes
/// the fixes to have; the receiver's slowly varying error (of the order of its
/// datasheet's 2.5 m CEP for a u-blox M8) is common to neighbouring fixes and not in it.
pub fn fix_scatter(fixes: &[GnssSample]) -> Option<[f64; 2]> {
    let mut sq = [0.0f64; 3];
    let mut n = 0usize;
    for (i, f) in fixes.iter().enumerate() {
        let near: Vec<&GnssSample> = fixes
            .iter()
            .enumerate()
            .filter(|(j, g)| *j != i && (g.t - f.t).abs() <= 1.0)
            .map(|(_, g)| g)
            .collect();
        if near.len() < 6 {
            continue;
        }
        // least squares p = a + b dt + c dt² per axis, predicted at dt = 0
        let mut m = nalgebra::Matrix3::<f64>::zeros();
        let mut rhs = nalgebra::Matrix3::<f64>::zeros();
        for g in &near {
            let dt = g.t - f.t;
            let phi = Vector3::new(1.0, dt, dt * dt);
            m += phi * phi.transpose();
            rhs += phi * g.position.transpose();
        }
        let Some(inv) = m.try_inverse() else { continue };
        let coef = inv * rhs; // rows: a, b, c; columns: x, y, z
        // the prediction's own variance, in units of the noise: e0ᵀ M⁻¹ e0
        let own = inv[(0, 0)];
        for k in 0..3 {
            sq[k] += (f.position[k] - coef[(0, k)]).powi(2) / (1.0 + own);
        }
        n += 1;
    }
    if n < 10 {
        return None;
    }
    let nf = n as f64;
    let h = ((sq[0] + sq[1]) / (2.0 * nf)).sqrt();
    let v = (sq[2] / nf).sqrt();
    Some([h.max(MIN_FIX_SIGMA_M), v.max(MIN_FIX_SIGMA_M)])
}

impl ImportOptions {
    /// Defaults for a drive called `name` with the DBC at `dbc`.
    pub fn new(name: impl Into<String>, dbc: impl Into<PathBuf>) -> ImportOptions {
        ImportOptions {
            name: name.into(),
            dbc: dbc.into(),
            gnss_sigma_m: None,
            brake_pa_per_count: None,
            wheelbase_m: None,
            track_m: None,
            steering_ratio: None,
            skip_checks: false,
        }
    }
}

/// One onboard channel: the sum of some signals of one message, times a factor.
#[derive(Debug, Clone, Copy)]
struct Channel {
    message: &'static str,
    signals: &'static [&'static str],
    /// Onto the SI value with the ISO 8855 sign.
    factor: f64,
}

/// How a car's DBC names what the service needs, with the signs and units established
/// on recorded drives of that car (`docs/real-drives.md`), and its published geometry.
#[derive(Debug, Clone, Copy)]
pub struct CarProfile {
    /// The car.
    pub car: &'static str,
    /// The DBC file its messages are in.
    pub dbc_file: &'static str,
    wheel_speeds: [Channel; 4],
    speedometer: Channel,
    steering_wheel_angle: Channel,
    yaw_rate: Channel,
    lateral_acceleration: Channel,
    brake_pressure: Channel,
    /// Wheelbase, track (m) and steering ratio.
    pub geometry: (f64, f64, f64),
}

const fn wheel(signal: &'static [&'static str]) -> Channel {
    Channel {
        message: "WHEEL_SPEEDS",
        signals: signal,
        factor: units::KMH_TO_MPS,
    }
}

/// The 2018 Toyota RAV4 (XA40) of comma2k19, opendbc's `toyota_new_mc_pt.dbc`.
/// Wheel speeds and the speedometer in km/h; the steering angle (deg) is the sum of
/// `STEER_ANGLE` and `STEER_FRACTION` and positive to the left, as the ESC yaw rate
/// (deg/s); `ACCEL_Y` is positive to the *right* (its correlation with speed times the
/// gyro's yaw rate is -0.63). Wheelbase 2.66 m and track 1.56 m are Toyota's published
/// figures; the steering ratio is the middle of the 14 to 16 quoted for the model.
pub const TOYOTA_RAV4_2018: CarProfile = CarProfile {
    car: "Toyota RAV4 2018 (XA40)",
    dbc_file: "toyota_new_mc_pt.dbc",
    wheel_speeds: [
        wheel(&["WHEEL_SPEED_FL"]),
        wheel(&["WHEEL_SPEED_FR"]),
        wheel(&["WHEEL_SPEED_RL"]),
        wheel(&["WHEEL_SPEED_RR"]),
    ],
    speedometer: Channel {
        message: "SPEED",
        signals: &["SPEED"],
        factor: units::KMH_TO_MPS,
    },
    steering_wheel_angle: Channel {
        message: "STEER_ANGLE_SENSOR",
        signals: &["STEER_ANGLE", "STEER_FRACTION"],
        factor: units::DEG_TO_RAD,
    },
    yaw_rate: Channel {
        message: "KINEMATICS",
        signals: &["YAW_RATE"],
        factor: units::DEG_TO_RAD,
    },
    lateral_acceleration: Channel {
        message: "KINEMATICS",
        signals: &["ACCEL_Y"],
        factor: -1.0,
    },
    brake_pressure: Channel {
        message: "BRAKE_MODULE",
        signals: &["BRAKE_PRESSURE"],
        factor: 1.0,
    },
    geometry: (2.66, 1.56, 15.0),
};

/// The cars the importer knows.
pub const CARS: [CarProfile; 1] = [TOYOTA_RAV4_2018];

/// The profile and DBC file for `--dbc` (a file or a folder).
fn profile(dbc: &Path) -> Result<(CarProfile, PathBuf), ImportError> {
    if dbc.is_file() {
        let name = dbc.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let p = CARS.iter().find(|c| c.dbc_file == name).ok_or_else(|| {
            ImportError::Invalid(format!(
                "{}: no channel mapping for this DBC (known: {})",
                dbc.display(),
                known()
            ))
        })?;
        return Ok((*p, dbc.to_path_buf()));
    }
    let found: Vec<&CarProfile> = CARS
        .iter()
        .filter(|c| dbc.join(c.dbc_file).is_file())
        .collect();
    match found.as_slice() {
        [p] => Ok((**p, dbc.join(p.dbc_file))),
        [] => Err(ImportError::Invalid(format!(
            "{}: holds none of the known DBC files ({})",
            dbc.display(),
            known()
        ))),
        _ => Err(ImportError::Invalid(format!(
            "{}: holds the DBC files of several cars: name the file",
            dbc.display()
        ))),
    }
}

fn known() -> String {
    CARS.iter()
        .map(|c| format!("{} for the {}", c.dbc_file, c.car))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Every raw CAN frame of a segment.
#[derive(Debug, Clone)]
pub struct RawCan {
    /// Receive time (s, boot clock).
    pub t: Vec<f64>,
    /// Arbitration id.
    pub address: Vec<i64>,
    /// Bus.
    pub bus: Vec<i64>,
    /// Payload, padded to 8 bytes.
    pub data: Vec<[u8; 8]>,
}

impl RawCan {
    /// `processed_log/CAN/raw_can` of a segment.
    pub fn load(segment: &Path) -> Result<RawCan, ImportError> {
        let dir = segment.join("processed_log/CAN/raw_can");
        let can = RawCan {
            t: npy::f64_rows(&dir.join("t"), 0)?,
            address: npy::i64s(&dir.join("address"))?,
            bus: npy::i64s(&dir.join("src"))?,
            data: npy::byte_strings::<8>(&dir.join("data"))?,
        };
        let n = can.t.len();
        if can.address.len() != n || can.bus.len() != n || can.data.len() != n {
            return Err(ImportError::Invalid(format!(
                "{}: t, address, src and data differ in length",
                dir.display()
            )));
        }
        Ok(can)
    }

    /// The frames of `id` on the bus that carries most of them: `(t, payload)`.
    pub fn frames(&self, id: u32) -> Vec<(f64, [u8; 8])> {
        let mut per_bus: HashMap<i64, usize> = HashMap::new();
        for (a, b) in self.address.iter().zip(&self.bus) {
            if *a == i64::from(id) {
                *per_bus.entry(*b).or_default() += 1;
            }
        }
        let Some(bus) = per_bus
            .into_iter()
            .max_by_key(|(b, n)| (*n, std::cmp::Reverse(*b)))
            .map(|(b, _)| b)
        else {
            return Vec::new();
        };
        (0..self.t.len())
            .filter(|&i| self.address[i] == i64::from(id) && self.bus[i] == bus)
            .map(|i| (self.t[i], self.data[i]))
            .collect()
    }
}

/// One decoded channel: `(t, value)` in the DBC's unit (before the profile's factor).
pub fn decode(
    db: &Database,
    can: &RawCan,
    message: &str,
    signals: &[&str],
) -> Result<Vec<(f64, f64)>, ImportError> {
    let mut defs = Vec::new();
    for s in signals {
        defs.push(db.signal(message, s)?);
    }
    let Some(first) = defs.first() else {
        return Ok(Vec::new());
    };
    let frames = can.frames(first.id);
    let mut out = Vec::with_capacity(frames.len());
    for (t, data) in frames {
        let mut sum = 0.0;
        for d in &defs {
            sum += can::value(d.signal, &data[..d.size]).ok_or_else(|| {
                ImportError::Invalid(format!(
                    "{message}.{}: beyond the message's {} bytes",
                    d.signal.name, d.size
                ))
            })?;
        }
        out.push((t, sum));
    }
    Ok(out)
}

/// A channel held at its latest value: a cursor through its samples.
struct Held<'a> {
    samples: &'a [(f64, f64)],
    next: usize,
    factor: f64,
}

impl Held<'_> {
    /// The latest value at or before `t`, scaled.
    fn at(&mut self, t: f64) -> Option<f64> {
        while self.next < self.samples.len() && self.samples[self.next].0 <= t {
            self.next += 1;
        }
        (self.next > 0).then(|| self.samples[self.next - 1].1 * self.factor)
    }
}

/// GPS time minus UTC (s) at a UTC time (s since 1970): the leap seconds since 1980.
fn gps_minus_utc(utc_s: f64) -> f64 {
    // (UTC instant from which it holds, GPS - UTC)
    const TABLE: [(f64, f64); 5] = [
        (1_341_100_800.0, 16.0), // 2012-07-01
        (1_435_708_800.0, 17.0), // 2015-07-01
        (1_483_228_800.0, 18.0), // 2017-01-01
        (f64::INFINITY, 0.0),
        (f64::INFINITY, 0.0),
    ];
    TABLE
        .iter()
        .rev()
        .find(|(from, _)| utc_s >= *from)
        .map_or(15.0, |(_, d)| *d)
}

/// GPS epoch, 1980-01-06, in seconds since 1970.
const GPS_EPOCH_UNIX_S: f64 = 315_964_800.0;
const WEEK_S: f64 = 604_800.0;

/// GPS time (s since the GPS epoch) minus boot time, from the raw u-blox measurements:
/// each is logged with its receiver epoch (GPS week and time of week), and in the data
/// set their boot time is that epoch on the boot clock (the difference is constant to
/// the microsecond). `global_pose/frame_gps_times` is not used: tied by it, the fixes
/// fall 2 m behind the reference along the track (`docs/real-drives.md`).
fn gps_boot_offset(log: &Path) -> Result<f64, ImportError> {
    let dir = log.join("GNSS/raw_gnss_ublox");
    let t = npy::f64_rows(&dir.join("t"), 0)?;
    let v = npy::f64_rows(&dir.join("value"), 10)?;
    if v.len() != 10 * t.len() || t.is_empty() {
        return Err(ImportError::Invalid(
            "GNSS/raw_gnss_ublox: t and value differ in length, or no measurement".into(),
        ));
    }
    let mut d: Vec<f64> = t
        .iter()
        .enumerate()
        .map(|(i, t)| v[10 * i + 1] * WEEK_S + v[10 * i + 2] - t)
        .collect();
    d.sort_by(f64::total_cmp);
    let spread = d[d.len() - 1] - d[0];
    if spread.is_nan() || spread >= 1e-3 {
        return Err(ImportError::Invalid(format!(
            "GNSS/raw_gnss_ublox: the receiver epochs drift against the boot clock by {spread:.4} s"
        )));
    }
    Ok(d[d.len() / 2])
}

/// What the importer found out beside the drive.
#[derive(Debug, Clone)]
pub struct Findings {
    /// The mount estimate.
    pub mount: MountEstimate,
    /// The onboard delay behind the IMU (s), if the drive turned enough to tell.
    pub onboard_delay_s: Option<f64>,
    /// The fixes' mean latency from epoch to logging (s).
    pub gnss_latency_s: f64,
}

/// Imports the segment folder `segment`.
pub fn import(segment: &Path, opts: &ImportOptions) -> Result<(Drive, Findings), ImportError> {
    let (car, dbc_path) = profile(&opts.dbc)?;
    let db = Database::load(&dbc_path)?;
    let log = segment.join("processed_log");
    if !log.is_dir() {
        return Err(ImportError::Invalid(format!(
            "{}: not a comma2k19 segment (no processed_log/)",
            segment.display()
        )));
    }

    // IMU: the phone's accelerometer and (bias-corrected) gyro share their time stamps
    let imu_dir = log.join("IMU");
    let at = npy::f64_rows(&imu_dir.join("accelerometer/t"), 0)?;
    let av = npy::f64_rows(&imu_dir.join("accelerometer/value"), 3)?;
    let gt = npy::f64_rows(&imu_dir.join("gyro/t"), 0)?;
    let gv = npy::f64_rows(&imu_dir.join("gyro/value"), 3)?;
    if at.len() * 3 != av.len() || gt.len() * 3 != gv.len() || at.is_empty() {
        return Err(ImportError::Invalid(
            "IMU: t and value differ in length".into(),
        ));
    }
    let gyro_at = |t: f64| -> Option<Vector3<f64>> {
        let i = gt.partition_point(|x| *x < t);
        if i < gt.len() && gt[i] == t {
            return Some(Vector3::new(gv[3 * i], gv[3 * i + 1], gv[3 * i + 2]));
        }
        if i == 0 || i >= gt.len() {
            return None;
        }
        let w = (t - gt[i - 1]) / (gt[i] - gt[i - 1]);
        let a = Vector3::new(gv[3 * i - 3], gv[3 * i - 2], gv[3 * i - 1]);
        let b = Vector3::new(gv[3 * i], gv[3 * i + 1], gv[3 * i + 2]);
        Some(a + (b - a) * w)
    };
    let t0 = (at[0] * 1000.0).floor() / 1000.0;
    let mut imu = Vec::with_capacity(at.len());
    for (i, &t) in at.iter().enumerate() {
        let Some(gyro) = gyro_at(t) else { continue };
        if imu.last().is_some_and(|s: &ImuSample| t - t0 <= s.t) {
            continue;
        }
        imu.push(ImuSample {
            t: t - t0,
            accel: Vector3::new(av[3 * i], av[3 * i + 1], av[3 * i + 2]),
            gyro,
        });
    }

    // onboard channels through the DBC
    let can = RawCan::load(segment)?;
    let get = |c: &Channel| decode(&db, &can, c.message, c.signals);
    let wheels: Vec<Vec<(f64, f64)>> =
        car.wheel_speeds.iter().map(get).collect::<Result<_, _>>()?;
    let rows = &wheels[0];
    if rows.is_empty() || wheels.iter().any(|w| w.len() != rows.len()) {
        return Err(ImportError::Invalid(
            "CAN: no wheel-speed frames, or wheels of different frames".into(),
        ));
    }
    let speed = get(&car.speedometer)?;
    let steer = get(&car.steering_wheel_angle)?;
    let yaw = get(&car.yaw_rate)?;
    let lat = get(&car.lateral_acceleration)?;
    let brake = get(&car.brake_pressure)?;
    let brake_factor = opts.brake_pa_per_count.unwrap_or(0.0);
    let mut held = [
        (&speed, car.speedometer.factor),
        (&steer, car.steering_wheel_angle.factor),
        (&yaw, car.yaw_rate.factor),
        (&lat, car.lateral_acceleration.factor),
        (&brake, brake_factor),
    ]
    .map(|(s, factor)| Held {
        samples: s,
        next: 0,
        factor,
    });
    let mut onboard = Vec::with_capacity(rows.len());
    for (i, &(t, _)) in rows.iter().enumerate() {
        let w = |k: usize| wheels[k][i].1 * car.wheel_speeds[k].factor;
        let values: Vec<Option<f64>> = held.iter_mut().map(|h| h.at(t)).collect();
        let (Some(v), Some(sw), Some(r), Some(ay), Some(bp)) =
            (values[0], values[1], values[2], values[3], values[4])
        else {
            continue; // until every channel has been seen once
        };
        onboard.push(OnboardSample {
            t: t - t0,
            speedometer: v,
            steering_wheel_angle: sw,
            yaw_rate: r,
            lateral_acceleration: ay,
            brake_pressure: bp,
            wheel_speed_fl: w(0),
            wheel_speed_fr: w(1),
            wheel_speed_rl: w(2),
            wheel_speed_rr: w(3),
        });
    }
    if onboard.is_empty() {
        return Err(ImportError::Invalid(
            "CAN: the channels never all appear".into(),
        ));
    }

    // GNSS at its epoch
    let offset = gps_boot_offset(&log)?;
    let gdir = log.join("GNSS/live_gnss_ublox");
    let g_t = npy::f64_rows(&gdir.join("t"), 0)?;
    let g_v = npy::f64_rows(&gdir.join("value"), 6)?;
    if g_t.len() * 6 != g_v.len() || g_t.is_empty() {
        return Err(ImportError::Invalid(
            "GNSS: t and value differ in length, or no fix".into(),
        ));
    }
    let first = Geodetic {
        lat_deg: g_v[0],
        lon_deg: g_v[1],
        alt_m: g_v[4],
    };
    // the frame of every other array: a NaN here would make each rotation NaN (and
    // nalgebra's re-orthogonalisation of a NaN matrix never ends)
    if !(first.lat_deg.abs() <= 90.0 && first.lon_deg.abs() <= 180.0 && first.alt_m.is_finite()) {
        return Err(ImportError::Invalid(format!(
            "GNSS: the first fix ({}, {}, {}) is not a place on Earth",
            first.lat_deg, first.lon_deg, first.alt_m
        )));
    }
    let frame = EnuFrame::new(first);
    let mut gnss: Vec<GnssSample> = Vec::with_capacity(g_t.len());
    let mut latency = Vec::new();
    for (i, &logged) in g_t.iter().enumerate() {
        let row = &g_v[6 * i..6 * i + 6];
        let utc_s = row[3] / 1000.0;
        let gps_s = utc_s - GPS_EPOCH_UNIX_S + gps_minus_utc(utc_s);
        let epoch = gps_s - offset;
        let g = Geodetic {
            lat_deg: row[0],
            lon_deg: row[1],
            alt_m: row[4],
        };
        if !(g.lat_deg.abs() <= 90.0 && g.lon_deg.abs() <= 180.0 && g.alt_m.is_finite()) {
            continue;
        }
        if gnss.last().is_some_and(|s| epoch - t0 <= s.t) {
            continue; // a repeated epoch
        }
        latency.push(logged - epoch);
        gnss.push(GnssSample {
            t: epoch - t0,
            position: frame.to_enu(&g),
            sigma: Vector3::zeros(),
        });
    }
    let [h, v] = match opts.gnss_sigma_m {
        Some(s) => s,
        None => fix_scatter(&gnss).ok_or_else(|| {
            ImportError::Invalid(
                "GNSS: too few fixes to measure their scatter (--gnss-sigma sets it)".into(),
            )
        })?,
    };
    for g in &mut gnss {
        g.sigma = Vector3::new(h, h, v);
    }
    let gnss_latency_s = latency.iter().sum::<f64>() / latency.len().max(1) as f64;
    if !(0.0..2.0).contains(&gnss_latency_s) {
        return Err(ImportError::Invalid(format!(
            "GNSS: the fixes would be logged {gnss_latency_s:.3} s after their epoch: the time tie is wrong"
        )));
    }

    // the mount, from the drive
    let mut est = MountEstimator::new();
    let heights: Vec<(f64, f64)> = gnss.iter().map(|g| (g.t, g.position.z)).collect();
    est.run(&imu, &onboard, &heights);
    let mount = est.estimate().ok_or_else(|| {
        ImportError::Invalid("the drive is too short to estimate the IMU's mount".into())
    })?;
    let mut delay = DelayEstimator::new();
    {
        let (mut i, mut j) = (0, 0);
        while i < imu.len() || j < onboard.len() {
            if j >= onboard.len() || (i < imu.len() && imu[i].t <= onboard[j].t) {
                delay.on_gyro(imu[i].t, (mount.rotation * imu[i].gyro).z);
                i += 1;
            } else {
                delay.on_onboard(onboard[j].t, onboard[j].yaw_rate);
                j += 1;
            }
        }
    }
    let onboard_delay_s = delay.estimate().map(|e| e.delay);

    let truth = reference(segment, &frame, t0, &mount.rotation)?;

    let (wheelbase, track, ratio) = car.geometry;
    let vehicle = Vehicle {
        wheelbase_m: opts.wheelbase_m.unwrap_or(wheelbase),
        track_front_m: opts.track_m.unwrap_or(track),
        track_rear_m: opts.track_m.unwrap_or(track),
        cog_to_front_axle_m: 0.5 * opts.wheelbase_m.unwrap_or(wheelbase),
        steering_ratio: Some(opts.steering_ratio.unwrap_or(ratio)),
        mass_kg: None,
        wheel_radius_m: None,
        extra: Map::new(),
    };
    let mounts = Mounts {
        imu: Some(Mount {
            position_m: [0.0; 3],
            rpy_rad: Some(mount.rpy),
        }),
        correvit: None,
        gnss_antenna: Some(Mount {
            position_m: [0.0; 3],
            rpy_rad: None,
        }),
        extra: Map::new(),
    };
    let mut rates_hz = BTreeMap::new();
    let mut unit_map = BTreeMap::new();
    let mut add = |kind: FileKind, t: Vec<f64>| {
        let rate = nominal_rate(&t);
        rates_hz.insert(kind.stem().to_owned(), rate);
        unit_map.insert(kind.file_name().to_owned(), DriveMeta::spec_units(kind));
    };
    add(FileKind::Imu, imu.iter().map(|s| s.t).collect());
    add(FileKind::Onboard, onboard.iter().map(|s| s.t).collect());
    add(FileKind::Gnss, gnss.iter().map(|s| s.t).collect());
    add(FileKind::Truth, truth.iter().map(|s| s.t).collect());

    let deg = |r: f64| (r.to_degrees() * 1000.0).round() / 1000.0;
    let mut details = Map::new();
    details.insert(
        "importer".into(),
        json!(format!(
            "driftless drive import comma2k19 {}",
            env!("CARGO_PKG_VERSION")
        )),
    );
    details.insert(
        "file".into(),
        json!(segment.file_name().and_then(|n| n.to_str()).unwrap_or("")),
    );
    details.insert("car".into(), json!(car.car));
    details.insert(
        "dbc".into(),
        json!(
            db.files
                .iter()
                .map(|f| f
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or("")
                    .to_owned())
                .collect::<Vec<_>>()
        ),
    );
    details.insert("time_origin_boot_s".into(), json!(t0));
    details.insert(
        "time".into(),
        json!("seconds on the EON's boot clock from time_origin_boot_s; onboard rows at CAN receive time (one per WHEEL_SPEEDS frame, other channels held); GNSS at the fix's epoch (UTC time to GPS time, tied to the boot clock by the raw u-blox measurements' epochs)"),
    );
    details.insert(
        "mount_estimate".into(),
        json!({
            "rpy_deg": mount.rpy.map(deg),
            "sigma_deg": mount.sigma.map(deg),
            "windows": mount.windows,
            "method": "Wahba/SVD over 0.5 s windows: wheel-speed derivative with the GNSS grade, speed x gyro yaw rate, gravity",
        }),
    );
    details.insert(
        "onboard_delay_s".into(),
        onboard_delay_s.map_or(Value::Null, |d| json!((d * 1e4).round() / 1e4)),
    );
    details.insert(
        "gnss_latency_s".into(),
        json!((gnss_latency_s * 1e4).round() / 1e4),
    );
    details.insert(
        "gnss_sigma_m".into(),
        json!({
            "horizontal": (h * 1e4).round() / 1e4,
            "vertical": (v * 1e4).round() / 1e4,
            "from": if opts.gnss_sigma_m.is_some() { "--gnss-sigma" } else { "the fixes' scatter about a local quadratic (fix-to-fix noise; the receiver's slowly varying error, 2.5 m CEP on the u-blox M8 datasheet, is not in it)" },
        }),
    );
    let mut notes = vec![
        "truth.csv is comma's reference pose of the camera (its fusion of this IMU and raw GNSS of the same drive): a good reference, not an independent one; its position is the camera's, the service's the antenna's (lever arms unknown, taken as zero)".to_owned(),
        "truth.csv orientation: the camera's attitude turned by the estimated IMU mount (the phone's sensor frame taken as the camera's device frame)".to_owned(),
        "onboard yaw_rate keeps the ESC's own zero offset".to_owned(),
    ];
    if opts.brake_pa_per_count.is_none() {
        notes.push("brake_pressure: the DBC gives BRAKE_PRESSURE no physical scale; written as 0 (--brake-pa-per-count sets one)".into());
    }
    details.insert("notes".into(), json!(notes));
    let meta = DriveMeta {
        format: FORMAT.into(),
        name: opts.name.clone(),
        source: Source {
            kind: SourceKind::Import,
            details,
        },
        vehicle,
        mounts,
        rates_hz,
        imu_grade: ImuGrade::Consumer,
        origin: Some(Origin::new(first, None)), // u-blox heights are ellipsoidal
        units: unit_map,
        extra: Map::new(),
    };
    let drive = Drive {
        meta,
        imu: Some(imu),
        onboard: Some(onboard),
        gnss: Some(gnss),
        external_velocity: None,
        truth: Some(truth),
    };
    for c in checks::run(&drive) {
        if c.status == CheckStatus::Fail && !opts.skip_checks {
            return Err(ImportError::Check {
                name: c.name.into(),
                detail: c.detail,
            });
        }
    }
    Ok((
        drive,
        Findings {
            mount,
            onboard_delay_s,
            gnss_latency_s,
        },
    ))
}

/// The reference pose as truth: the camera's ECEF position and velocity in the drive's
/// ENU frame; the vehicle's attitude as the camera's (device frame: forward, right,
/// down; the quaternion `w, x, y, z` turns it into ECEF) turned by the IMU's mount.
fn reference(
    segment: &Path,
    frame: &EnuFrame,
    t0: f64,
    mount: &Rotation3<f64>,
) -> Result<Vec<TruthSample>, ImportError> {
    let dir = segment.join("global_pose");
    let t = npy::f64_rows(&dir.join("frame_times"), 0)?;
    let p = npy::f64_rows(&dir.join("frame_positions"), 3)?;
    let v = npy::f64_rows(&dir.join("frame_velocities"), 3)?;
    let q = npy::f64_rows(&dir.join("frame_orientations"), 4)?;
    let n = t.len();
    if p.len() != 3 * n || v.len() != 3 * n || q.len() != 4 * n {
        return Err(ImportError::Invalid(
            "global_pose: the frame arrays differ in length".into(),
        ));
    }
    let ecef_to_enu = frame.ecef_to_enu();
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let row = [
            &p[3 * i..3 * i + 3],
            &v[3 * i..3 * i + 3],
            &q[4 * i..4 * i + 4],
        ];
        let norm = row[2].iter().map(|x| x * x).sum::<f64>().sqrt();
        if row.iter().any(|r| r.iter().any(|x| !x.is_finite())) || norm <= 1e-6 {
            return Err(ImportError::Invalid(format!(
                "global_pose: row {i} is not a pose (a number not finite, or a zero \
                 orientation quaternion)"
            )));
        }
        let pos = frame.ecef_to_enu_point(&Vector3::new(p[3 * i], p[3 * i + 1], p[3 * i + 2]));
        let vel = ecef_to_enu * Vector3::new(v[3 * i], v[3 * i + 1], v[3 * i + 2]);
        let qd = UnitQuaternion::from_quaternion(Quaternion::new(
            q[4 * i],
            q[4 * i + 1],
            q[4 * i + 2],
            q[4 * i + 3],
        ));
        // sensor (= device, forward-right-down) to ENU, then the mount back out
        let vehicle =
            ecef_to_enu * qd.to_rotation_matrix().into_inner() * mount.inverse().into_inner();
        let rot = Rotation3::from_matrix(&vehicle);
        let orientation = UnitQuaternion::from_rotation_matrix(&rot);
        let vh = orientation.inverse() * vel;
        if t[i] - t0 < 0.0 || out.last().is_some_and(|s: &TruthSample| t[i] - t0 <= s.t) {
            continue;
        }
        out.push(TruthSample {
            t: t[i] - t0,
            position: pos,
            orientation,
            velocity: vel,
            velocity_h: Vector2::new(vh.x, vh.y),
        });
    }
    if out.is_empty() {
        return Err(ImportError::Invalid("global_pose: no frame".into()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leap_seconds_of_the_data_set_years() {
        // 2018-08-02: 18 s
        assert_eq!(gps_minus_utc(1_533_226_488.3), 18.0);
        assert_eq!(gps_minus_utc(1_400_000_000.0), 16.0);
    }
}
