//! What opens a session: the vehicle (mounts, geometry, origin, gravity), the velocity
//! source and the output, checked once, and the one conversion into the session's
//! configuration that the server and the evaluation share.

use crate::filter::ImuGrade;
use crate::geo::Geodetic;
use crate::units;
use crate::velocity::registry::Geometry;

use super::{ManagerError, SessionConfig};

/// What opens a session.
#[derive(Debug, Clone)]
pub struct OpenSpec {
    /// The vehicle; one live session per vehicle (a second open resumes it).
    pub vehicle_id: String,
    /// Velocity source name; empty: the manager's default.
    pub source: String,
    /// Bundle folder name under the models folder for a learned source; empty: the
    /// source's own (`evc-mamba`, `transformer`).
    pub model: String,
    /// IMU position (m, vehicle frame from the CoG); absent from a request: at the CoG.
    pub imu_position: [f64; 3],
    /// IMU mounting rotation (rad, roll pitch yaw); absent: aligned with the vehicle.
    pub imu_rpy: [f64; 3],
    /// `mount: auto`: the session estimates the IMU's rotation from the data (and starts
    /// the filter once it knows it); `imu_rpy` is ignored. Absent: the server's default.
    pub mount_auto: Option<bool>,
    /// The IMU's class; absent: the server's default.
    pub imu_grade: Option<ImuGrade>,
    /// GNSS antenna lever arm (m, vehicle frame from the CoG); absent: at the CoG.
    pub antenna: [f64; 3],
    /// Vehicle geometry (for the kinematic source).
    pub geometry: Geometry,
    /// ENU origin, if known: WGS84 output and the latitude of the Earth rate. Without
    /// one the Earth rate is taken at the equator (latitude 0).
    pub origin: Option<Geodetic>,
    /// Gravity magnitude (m/s²); [`units::G`] unless the vehicle says otherwise.
    pub gravity: f64,
    /// Poses per second in answers; 0: one per batch.
    pub output_rate_hz: f64,
    /// A snapshot to continue from (empty: start fresh).
    pub snapshot: Vec<u8>,
    /// Start without the vehicle's stored calibration (its tyres or sensors changed).
    pub fresh_calibration: bool,
    /// Replace the vehicle's live session (closed, its calibration kept) instead of
    /// resuming it: a vehicle whose clock restarted.
    pub fresh: bool,
}

/// What a server assumes of a vehicle whose open request does not say, and what it
/// holds every session's poses to.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SessionDefaults {
    /// The IMU grade.
    pub imu_grade: ImuGrade,
    /// Estimate the IMU's mount (`auto`) instead of taking it as aligned.
    pub imu_mount_auto: bool,
    /// The integrity risk and alert limit of the protection levels.
    pub integrity: super::Integrity,
    /// The sources a session falls back to, in order, when its own is suspended (after
    /// them: no correction); a session's own source and those its vehicle cannot run
    /// (no geometry for `kinematic`) are left out.
    pub fallback: Vec<String>,
}

impl Default for SessionDefaults {
    fn default() -> Self {
        SessionDefaults {
            imu_grade: ImuGrade::default(),
            imu_mount_auto: false,
            integrity: super::Integrity::default(),
            fallback: DEFAULT_FALLBACK.iter().map(|s| s.to_string()).collect(),
        }
    }
}

/// The default fallback chain after a session's own source: `evc-mamba -> kinematic ->
/// none`.
pub const DEFAULT_FALLBACK: [&str; 1] = ["kinematic"];

/// The chain of fallbacks for a session of `source`: `fallback` without `source`, `none`
/// (which is what is left at the end of any chain) or repeats; none for a session
/// without correction.
pub fn fallback_chain(source: &str, fallback: &[String]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    if source == "none" {
        return out; // no correction is where every chain ends
    }
    for f in fallback {
        if f != source && f != "none" && !out.contains(f) {
            out.push(f.clone());
        }
    }
    out
}

/// The most characters of a vehicle id.
pub const MAX_VEHICLE_ID: usize = 128;

/// A vehicle id: 1 to [`MAX_VEHICLE_ID`] characters, none of them a control character
/// (NUL, newlines, escapes) or an invisible formatting one (bidirectional overrides and
/// isolates, zero-width characters, the byte-order mark), which would let one id pass
/// for another in logs, metrics and the operators' views.
pub fn check_vehicle_id(id: &str) -> Result<(), ManagerError> {
    let invalid = |reason: String| ManagerError::Invalid {
        field: "vehicle_id".into(),
        reason,
    };
    let n = id.chars().count();
    if n == 0 || n > MAX_VEHICLE_ID {
        return Err(invalid(format!(
            "must be 1 to {MAX_VEHICLE_ID} characters, not {n}"
        )));
    }
    let invisible = |c: char| matches!(c, '\u{200b}'..='\u{200f}' | '\u{202a}'..='\u{202e}' | '\u{2060}'..='\u{2069}' | '\u{feff}');
    if let Some((i, c)) = id
        .chars()
        .enumerate()
        .find(|&(_, c)| c.is_control() || invisible(c))
    {
        return Err(invalid(format!(
            "character {i} is U+{:04X}, a control or invisible formatting character",
            c as u32
        )));
    }
    Ok(())
}

impl OpenSpec {
    /// This request with what it leaves open taken from `defaults`.
    pub fn with_defaults(mut self, defaults: &SessionDefaults) -> OpenSpec {
        self.imu_grade.get_or_insert(defaults.imu_grade);
        self.mount_auto.get_or_insert(defaults.imu_mount_auto);
        self
    }

    /// A vehicle at the defaults: IMU and antenna at the CoG, unrotated, no geometry, no
    /// origin, standard gravity, one pose per batch.
    pub fn new(vehicle_id: &str, source: &str) -> OpenSpec {
        OpenSpec {
            vehicle_id: vehicle_id.into(),
            source: source.into(),
            model: String::new(),
            imu_position: [0.0; 3],
            imu_rpy: [0.0; 3],
            mount_auto: None,
            imu_grade: None,
            antenna: [0.0; 3],
            geometry: Geometry::default(),
            origin: None,
            gravity: units::G,
            output_rate_hz: 0.0,
            snapshot: Vec::new(),
            fresh_calibration: false,
            fresh: false,
        }
    }

    /// The session's configuration for this vehicle, with the filter's standard settings
    /// ([`SessionConfig::vehicle`]) and the IMU grade's noise.
    pub fn config(&self) -> SessionConfig {
        SessionConfig {
            mount_auto: self.mount_auto.unwrap_or(false),
            ..SessionConfig::vehicle(
                self.imu_position,
                self.imu_rpy,
                self.antenna,
                self.origin.map_or(0.0, |o| o.lat_deg.to_radians()),
                self.gravity,
                self.imu_grade.unwrap_or_default(),
            )
        }
    }

    /// Checks every field a client controls; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ManagerError> {
        let invalid = |field: &str, reason: &str| ManagerError::Invalid {
            field: field.into(),
            reason: reason.into(),
        };
        check_vehicle_id(&self.vehicle_id)?;
        if self.model.chars().count() > 64 {
            return Err(invalid("model", "at most 64 characters"));
        }
        let finite = |field: &str, v: &[f64]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(invalid(field, "not a finite number"))
            }
        };
        finite("imu.position_m", &self.imu_position)?;
        finite("imu.rpy_rad", &self.imu_rpy)?;
        finite("gnss_antenna.position_m", &self.antenna)?;
        for (field, arm) in [
            ("imu.position_m", &self.imu_position),
            ("gnss_antenna.position_m", &self.antenna),
        ] {
            if arm.iter().any(|v| v.abs() > 20.0) {
                return Err(invalid(field, "a lever arm beyond 20 m is not a car"));
            }
        }
        if self.imu_rpy.iter().any(|a| a.abs() > std::f64::consts::PI) {
            return Err(invalid("imu.rpy_rad", "each angle within ±π rad"));
        }
        self.validate_geometry()?;
        if !(self.gravity > 9.0 && self.gravity < 10.5) {
            return Err(invalid("gravity_mps2", "must be within 9.0 .. 10.5 m/s^2"));
        }
        if !(self.output_rate_hz.is_finite() && (0.0..=1000.0).contains(&self.output_rate_hz)) {
            return Err(invalid("output_rate_hz", "must be within 0 .. 1000"));
        }
        if let Some(o) = self.origin
            && !(o.lat_deg.abs() <= 90.0
                && o.lon_deg.abs() <= 180.0
                && (-1000.0..=10_000.0).contains(&o.alt_m))
        {
            return Err(invalid(
                "origin",
                "latitude within ±90°, longitude within ±180°, altitude within -1000 .. 10000 m",
            ));
        }
        Ok(())
    }

    /// The vehicle's geometry: each part unknown (0 or absent) or a car's.
    fn validate_geometry(&self) -> Result<(), ManagerError> {
        let g = &self.geometry;
        let check = |field: &str, v: Option<f64>, range: std::ops::RangeInclusive<f64>| match v {
            Some(x) if !range.contains(&x) => Err(ManagerError::Invalid {
                field: field.into(),
                reason: format!(
                    "must be within {} .. {} (0 or absent: unknown)",
                    range.start(),
                    range.end()
                ),
            }),
            _ => Ok(()),
        };
        let known = |v: f64| (v != 0.0).then_some(v);
        check("vehicle.wheelbase_m", known(g.wheelbase_m), 0.5..=20.0)?;
        let front = if g.wheelbase_m > 0.0 {
            g.wheelbase_m
        } else {
            20.0
        };
        check(
            "vehicle.cog_to_front_axle_m",
            known(g.cog_to_front_axle_m),
            0.0..=front,
        )?;
        check("vehicle.steering_ratio", g.steering_ratio, 1.0..=50.0)?;
        check("vehicle.track_rear_m", g.track_rear_m, 0.3..=5.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chain_leaves_out_the_source_itself_none_and_repeats() {
        let fb: Vec<String> = ["kinematic", "none", "correvit", "kinematic"]
            .map(String::from)
            .to_vec();
        assert_eq!(fallback_chain("evc-mamba", &fb), ["kinematic", "correvit"]);
        assert_eq!(fallback_chain("kinematic", &fb), ["correvit"]);
        assert!(fallback_chain("none", &fb).is_empty());
    }

    #[test]
    fn the_defaults_pass_and_each_bad_field_is_named() {
        let ok = OpenSpec::new("car-1", "none");
        ok.validate().expect("defaults are valid");
        let field = |spec: OpenSpec| match spec.validate() {
            Err(ManagerError::Invalid { field, .. }) => field,
            other => panic!("expected an invalid field, got {other:?}"),
        };
        for id in [
            String::new(),
            "é".repeat(129),
            "car\0".into(),
            "car\n2".into(),
            "car\u{202e}1-rac".into(),
            "\u{200b}car".into(),
        ] {
            let mut s = ok.clone();
            s.vehicle_id = id.clone();
            assert_eq!(field(s), "vehicle_id", "{id:?}");
        }
        let mut s = ok.clone();
        s.vehicle_id = "é".repeat(128);
        s.validate().expect("128 characters, 256 bytes");
        let mut s = ok.clone();
        s.antenna[2] = 21.0;
        assert_eq!(field(s), "gnss_antenna.position_m");
        let mut s = ok.clone();
        s.imu_rpy[0] = 1e300;
        assert_eq!(field(s), "imu.rpy_rad");
        let mut s = ok.clone();
        s.origin = Some(Geodetic {
            lat_deg: 48.0,
            lon_deg: 11.0,
            alt_m: 1e300,
        });
        assert_eq!(field(s), "origin");
        let mut s = ok.clone();
        s.imu_rpy[1] = f64::NAN;
        assert_eq!(field(s), "imu.rpy_rad");
        let mut s = ok.clone();
        s.gravity = 0.0;
        assert_eq!(field(s), "gravity_mps2");
        let mut s = ok.clone();
        s.origin = Some(Geodetic {
            lat_deg: 91.0,
            lon_deg: 0.0,
            alt_m: 0.0,
        });
        assert_eq!(field(s), "origin");
        let mut s = ok.clone();
        s.geometry.wheelbase_m = f64::NAN;
        assert_eq!(field(s), "vehicle.wheelbase_m");
        let mut s = ok.clone();
        s.geometry.wheelbase_m = 2.7;
        s.geometry.cog_to_front_axle_m = 3.0;
        assert_eq!(field(s), "vehicle.cog_to_front_axle_m");
        let mut s = ok.clone();
        s.geometry.steering_ratio = Some(f64::INFINITY);
        assert_eq!(field(s), "vehicle.steering_ratio");
        let mut s = ok.clone();
        s.geometry.track_rear_m = Some(-1.5);
        assert_eq!(field(s), "vehicle.track_rear_m");
    }
}
