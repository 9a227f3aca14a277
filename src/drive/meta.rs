//! `drive.json`: what the CSV files of a drive are.
//!
//! Parsing (serde) and validation are separate steps: the structure is
//! checked when the JSON is read, the rules that depend on which CSV files
//! are present (rates, units, mounts) by [`DriveMeta::validate`].

use std::collections::BTreeMap;
use std::str::FromStr;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::error::DriveError;
use super::format::{FORMAT, FileKind};
use crate::geo::Geodetic;

/// The contents of `drive.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveMeta {
    /// Always [`FORMAT`].
    pub format: String,
    /// Non-empty identifier of the drive.
    pub name: String,
    /// Where the drive came from.
    pub source: Source,
    /// Vehicle geometry.
    pub vehicle: Vehicle,
    /// Sensor mounting, vehicle frame, relative to the CoG.
    pub mounts: Mounts,
    /// Nominal rate (Hz) of every CSV file present, keyed by file stem.
    pub rates_hz: BTreeMap<String, f64>,
    /// Grade of the IMU.
    pub imu_grade: ImuGrade,
    /// Geodetic origin of the ENU frame, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<Origin>,
    /// Unit of every column of every CSV file present, keyed by file name.
    pub units: BTreeMap<String, BTreeMap<String, String>>,
    /// Unknown top-level keys: allowed by the format, kept for a round trip.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// `origin`: the geodetic origin of the ENU frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Origin {
    /// Latitude, degrees north (WGS84).
    pub lat_deg: f64,
    /// Longitude, degrees east (WGS84).
    pub lon_deg: f64,
    /// Height (m): WGS84 ellipsoidal unless [`Origin::alt_ref`] says otherwise.
    pub alt_m: f64,
    /// What `alt_m` is measured from; absent: the WGS84 ellipsoid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alt_ref: Option<AltRef>,
}

impl Origin {
    /// The origin at `g`, whose `alt_m` is measured from `alt_ref` (`None`:
    /// the WGS84 ellipsoid).
    pub fn new(g: Geodetic, alt_ref: Option<AltRef>) -> Origin {
        Origin {
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            alt_m: g.alt_m,
            alt_ref,
        }
    }

    /// The origin as a geodetic position (its `alt_m` taken as ellipsoidal
    /// height, whatever [`Origin::alt_ref`] says).
    pub fn geodetic(&self) -> Geodetic {
        Geodetic {
            lat_deg: self.lat_deg,
            lon_deg: self.lon_deg,
            alt_m: self.alt_m,
        }
    }
}

/// `origin.alt_ref`: the reference of a height other than the WGS84
/// ellipsoid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AltRef {
    /// Height above mean sea level (the source knew no geoid undulation).
    Msl,
}

/// `source`: who made the drive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Source {
    /// Simulator or importer.
    pub kind: SourceKind,
    /// Everything else: a simulator's `seed` and settings, an importer's
    /// `importer` and `file`, and whatever else the producer records.
    #[serde(flatten)]
    pub details: Map<String, Value>,
}

/// `source.kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    /// Made by the simulator in `lab/`.
    Simulator,
    /// Converted from recorded data.
    Import,
}

impl std::fmt::Display for SourceKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SourceKind::Simulator => "simulator",
            SourceKind::Import => "import",
        })
    }
}

/// `vehicle`: geometry in metres, optional parts where known.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Vehicle {
    /// Wheelbase (m).
    pub wheelbase_m: f64,
    /// Front track width (m).
    pub track_front_m: f64,
    /// Rear track width (m).
    pub track_rear_m: f64,
    /// Longitudinal distance from the CoG to the front axle (m).
    pub cog_to_front_axle_m: f64,
    /// Steering wheel angle / road wheel angle.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steering_ratio: Option<f64>,
    /// Mass (kg).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass_kg: Option<f64>,
    /// Nominal wheel rolling radius (m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wheel_radius_m: Option<f64>,
    /// Other keys, kept for a round trip.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// `mounts`: where the sensors are.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Mounts {
    /// The IMU (its sensor frame is the frame of `imu.csv`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imu: Option<Mount>,
    /// The optical velocity sensor (its readings are already moved to the CoG).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub correvit: Option<Mount>,
    /// The GNSS antenna (`gnss.csv` is the antenna's position).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gnss_antenna: Option<Mount>,
    /// Other keys, kept for a round trip.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// Position and mounting rotation of one sensor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Mount {
    /// Position in the vehicle frame relative to the CoG (m).
    pub position_m: [f64; 3],
    /// Roll, pitch, yaw (rad); `R = Rz(yaw) Ry(pitch) Rx(roll)` rotates
    /// sensor-frame vectors into the vehicle frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rpy_rad: Option<[f64; 3]>,
}

/// `imu_grade`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImuGrade {
    /// Navigation grade (fibre-optic / ring-laser, bias << 1 deg/h).
    Navigation,
    /// Tactical grade (about 1 to 10 deg/h).
    Tactical,
    /// Automotive MEMS (an ESC or airbag-class inertial sensor).
    Mems,
    /// Consumer MEMS: a phone's IMU.
    Consumer,
    /// Not known.
    Unknown,
}

impl ImuGrade {
    /// The spelling in `drive.json`.
    pub fn as_str(self) -> &'static str {
        match self {
            ImuGrade::Navigation => "navigation",
            ImuGrade::Tactical => "tactical",
            ImuGrade::Mems => "mems",
            ImuGrade::Consumer => "consumer",
            ImuGrade::Unknown => "unknown",
        }
    }
}

impl std::fmt::Display for ImuGrade {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ImuGrade {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        [
            ImuGrade::Navigation,
            ImuGrade::Tactical,
            ImuGrade::Mems,
            ImuGrade::Consumer,
            ImuGrade::Unknown,
        ]
        .into_iter()
        .find(|g| g.as_str() == s)
        .ok_or_else(|| {
            format!("unknown IMU grade {s:?} (navigation, tactical, mems, consumer, unknown)")
        })
    }
}

/// Top-level keys every `drive.json` must have.
const REQUIRED_KEYS: [&str; 8] = [
    "format",
    "name",
    "source",
    "vehicle",
    "mounts",
    "rates_hz",
    "imu_grade",
    "units",
];

/// Keys of `vehicle` that must be present.
const REQUIRED_VEHICLE_KEYS: [&str; 4] = [
    "wheelbase_m",
    "track_front_m",
    "track_rear_m",
    "cog_to_front_axle_m",
];

fn invalid(key: impl Into<String>, reason: impl Into<String>) -> DriveError {
    DriveError::InvalidMeta {
        key: key.into(),
        reason: reason.into(),
    }
}

/// Deserializes one top-level key, naming it in the error.
fn take<T: DeserializeOwned>(obj: &mut Map<String, Value>, key: &str) -> Result<T, DriveError> {
    let value = obj
        .remove(key)
        .ok_or_else(|| DriveError::MissingKey { key: key.into() })?;
    serde_json::from_value(value).map_err(|e| invalid(key, e.to_string()))
}

fn check_positive(key: &str, v: f64) -> Result<(), DriveError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            key,
            format!("must be a finite number > 0, found {v}"),
        ))
    }
}

fn check_finite(key: &str, v: &[f64]) -> Result<(), DriveError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(invalid(key, format!("must be finite, found {v:?}")))
    }
}

/// `origin`, with `alt_ref` checked by name: only `"msl"` or absent.
fn parse_origin(v: Value) -> Result<Origin, DriveError> {
    if let Some(alt_ref) = v.get("alt_ref")
        && alt_ref != "msl"
    {
        return Err(invalid(
            "origin.alt_ref",
            format!("must be \"msl\" or absent (WGS84 ellipsoidal height), found {alt_ref}"),
        ));
    }
    serde_json::from_value(v).map_err(|e| invalid("origin", e.to_string()))
}

impl DriveMeta {
    /// Parses the text of a `drive.json` (structure and types only; see
    /// [`DriveMeta::validate`] for the rest).
    pub fn from_json(text: &str) -> Result<DriveMeta, DriveError> {
        let value: Value =
            serde_json::from_str(text).map_err(|source| DriveError::Json { source })?;
        let Value::Object(mut obj) = value else {
            return Err(invalid("(top level)", "must be a JSON object"));
        };
        for key in REQUIRED_KEYS {
            if !obj.contains_key(key) {
                return Err(DriveError::MissingKey { key: key.into() });
            }
        }
        if let Some(Value::Object(source)) = obj.get("source")
            && !source.contains_key("kind")
        {
            return Err(DriveError::MissingKey {
                key: "source.kind".into(),
            });
        }
        if let Some(Value::Object(vehicle)) = obj.get("vehicle")
            && let Some(key) = REQUIRED_VEHICLE_KEYS
                .iter()
                .find(|k| !vehicle.contains_key(**k))
        {
            return Err(DriveError::MissingKey {
                key: format!("vehicle.{key}"),
            });
        }
        Ok(DriveMeta {
            format: take(&mut obj, "format")?,
            name: take(&mut obj, "name")?,
            source: take(&mut obj, "source")?,
            vehicle: take(&mut obj, "vehicle")?,
            mounts: take(&mut obj, "mounts")?,
            rates_hz: take(&mut obj, "rates_hz")?,
            imu_grade: take(&mut obj, "imu_grade")?,
            origin: match obj.remove("origin") {
                None => None,
                Some(v) => Some(parse_origin(v)?),
            },
            units: take(&mut obj, "units")?,
            extra: obj,
        })
    }

    /// The `units` entry the spec demands for `kind`.
    pub fn spec_units(kind: FileKind) -> BTreeMap<String, String> {
        kind.columns()
            .iter()
            .map(|c| (c.name.to_owned(), c.unit.to_owned()))
            .collect()
    }

    /// Checks every rule of the format given the CSV files present.
    pub fn validate(&self, present: &[FileKind]) -> Result<(), DriveError> {
        if self.format != FORMAT {
            return Err(invalid(
                "format",
                format!("expected {FORMAT:?}, found {:?}", self.format),
            ));
        }
        if self.name.trim().is_empty() {
            return Err(invalid("name", "must not be empty"));
        }
        let required: &[&str] = match self.source.kind {
            SourceKind::Simulator => &["seed"],
            SourceKind::Import => &["importer", "file"],
        };
        for key in required {
            if !self.source.details.contains_key(*key) {
                return Err(DriveError::MissingKey {
                    key: format!("source.{key}"),
                });
            }
        }
        self.validate_vehicle()?;
        self.validate_mounts(present)?;
        self.validate_rates(present)?;
        if let Some(o) = &self.origin {
            check_finite("origin", &[o.lat_deg, o.lon_deg, o.alt_m])?;
            if !(-90.0..=90.0).contains(&o.lat_deg) {
                return Err(invalid(
                    "origin.lat_deg",
                    format!("{} is not in [-90, 90]", o.lat_deg),
                ));
            }
            if !(-180.0..=180.0).contains(&o.lon_deg) {
                return Err(invalid(
                    "origin.lon_deg",
                    format!("{} is not in [-180, 180]", o.lon_deg),
                ));
            }
        }
        self.validate_units(present)
    }

    fn validate_vehicle(&self) -> Result<(), DriveError> {
        let v = &self.vehicle;
        check_positive("vehicle.wheelbase_m", v.wheelbase_m)?;
        check_positive("vehicle.track_front_m", v.track_front_m)?;
        check_positive("vehicle.track_rear_m", v.track_rear_m)?;
        check_positive("vehicle.cog_to_front_axle_m", v.cog_to_front_axle_m)?;
        for (key, value) in [
            ("vehicle.steering_ratio", v.steering_ratio),
            ("vehicle.mass_kg", v.mass_kg),
            ("vehicle.wheel_radius_m", v.wheel_radius_m),
        ] {
            if let Some(value) = value {
                check_positive(key, value)?;
            }
        }
        Ok(())
    }

    fn validate_mounts(&self, present: &[FileKind]) -> Result<(), DriveError> {
        let m = &self.mounts;
        for (key, mount, kind, needs_rpy) in [
            ("imu", &m.imu, FileKind::Imu, true),
            ("correvit", &m.correvit, FileKind::ExternalVelocity, true),
            ("gnss_antenna", &m.gnss_antenna, FileKind::Gnss, false),
        ] {
            let key = format!("mounts.{key}");
            match mount {
                None if present.contains(&kind) => return Err(DriveError::MissingKey { key }),
                None => {}
                Some(mount) => {
                    check_finite(&format!("{key}.position_m"), &mount.position_m)?;
                    match mount.rpy_rad {
                        Some(rpy) => check_finite(&format!("{key}.rpy_rad"), &rpy)?,
                        None if needs_rpy => {
                            return Err(DriveError::MissingKey {
                                key: format!("{key}.rpy_rad"),
                            });
                        }
                        None => {}
                    }
                }
            }
        }
        Ok(())
    }

    fn validate_rates(&self, present: &[FileKind]) -> Result<(), DriveError> {
        for (stem, &rate) in &self.rates_hz {
            let key = format!("rates_hz.{stem}");
            match FileKind::from_stem(stem) {
                None => return Err(invalid(key, "no such drive file")),
                Some(kind) if !present.contains(&kind) => {
                    return Err(invalid(
                        key,
                        format!("a rate without its file: {kind} is not in the drive"),
                    ));
                }
                Some(_) => check_positive(&key, rate)?,
            }
        }
        if let Some(kind) = present
            .iter()
            .find(|k| !self.rates_hz.contains_key(k.stem()))
        {
            return Err(DriveError::MissingKey {
                key: format!("rates_hz.{}", kind.stem()),
            });
        }
        Ok(())
    }

    fn validate_units(&self, present: &[FileKind]) -> Result<(), DriveError> {
        for file in self.units.keys() {
            match FileKind::from_file_name(file) {
                None => return Err(invalid(format!("units.{file}"), "no such drive file")),
                Some(kind) if !present.contains(&kind) => {
                    return Err(invalid(
                        format!("units.{file}"),
                        format!("units for {kind}, which is not in the drive"),
                    ));
                }
                Some(_) => {}
            }
        }
        for &kind in present {
            let file = kind.file_name();
            let units = self.units.get(file).ok_or_else(|| DriveError::MissingKey {
                key: format!("units.{file}"),
            })?;
            for column in kind.columns() {
                match units.get(column.name) {
                    None => {
                        return Err(DriveError::MissingUnit {
                            file: file.into(),
                            column: column.name.into(),
                        });
                    }
                    Some(found) if found != column.unit => {
                        return Err(DriveError::UnitMismatch {
                            file: file.into(),
                            column: column.name.into(),
                            expected: column.unit.into(),
                            found: found.clone(),
                        });
                    }
                    Some(_) => {}
                }
            }
            if let Some(extra) = units
                .keys()
                .find(|c| !kind.columns().iter().any(|col| col.name == *c))
            {
                return Err(invalid(
                    format!("units.{file}.{extra}"),
                    format!("{file} has no column `{extra}`"),
                ));
            }
        }
        Ok(())
    }

    /// Serializes as pretty-printed JSON with a final newline.
    pub fn to_json(&self) -> Result<String, DriveError> {
        let mut text = serde_json::to_string_pretty(self)
            .map_err(|source| DriveError::JsonWrite { source })?;
        text.push('\n');
        Ok(text)
    }
}
