//! Recorded drives (format `driftless-drive/1`, see `docs/drive-format.md`):
//! the strict reader and exact writer, the inspect summary and the
//! importers of real data. An adapter over [`crate::sensors`]: it reads and writes
//! those samples, and only the CLI and the evaluation use it.

pub mod can;
pub mod checks;
pub mod comma2k19;
mod csv;
pub mod error;
pub mod format;
pub mod inspect;
pub mod meta;
pub mod npy;
pub mod revsted;
pub mod stats;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

pub use error::{DriveError, ValueProblem};
pub use format::{Column, FORMAT, FileKind, Record, TruthSample};
pub use meta::{AltRef, DriveMeta, ImuGrade, Mount, Mounts, Origin, Source, SourceKind, Vehicle};

use crate::sensors::{
    ExternalVelocitySample, GnssSample, ImuSample, OnboardSample, Sample, in_order,
};

/// The name of the metadata file in a drive folder.
pub const META_FILE: &str = "drive.json";

/// One recorded drive: its metadata and every CSV file present.
#[derive(Debug, Clone, PartialEq)]
pub struct Drive {
    /// `drive.json`.
    pub meta: DriveMeta,
    /// `imu.csv`, sensor frame.
    pub imu: Option<Vec<ImuSample>>,
    /// The onboard (CAN) stream, `osd.csv`.
    pub onboard: Option<Vec<OnboardSample>>,
    /// `gnss.csv`, antenna position ENU.
    pub gnss: Option<Vec<GnssSample>>,
    /// The external velocity stream, `correvit.csv`: optical velocity at the CoG.
    pub external_velocity: Option<Vec<ExternalVelocitySample>>,
    /// `truth.csv`, reference state of the CoG.
    pub truth: Option<Vec<TruthSample>>,
}

fn load_if<R: Record>(dir: &Path, present: &[FileKind]) -> Result<Option<Vec<R>>, DriveError> {
    if present.contains(&R::KIND) {
        csv::read_file::<R>(dir).map(Some)
    } else {
        Ok(None)
    }
}

/// Checks what the reader would check, before writing.
fn check_samples<R: Record>(samples: &[R]) -> Result<(), DriveError> {
    let kind = R::KIND;
    if samples.is_empty() {
        return Err(DriveError::NoRows {
            file: kind.file_name().into(),
        });
    }
    let mut values = Vec::new();
    let mut previous = f64::NEG_INFINITY;
    for (i, s) in samples.iter().enumerate() {
        let row = i as u64 + 1;
        let bad = |reason: String| DriveError::InvalidSample {
            file: kind.file_name().into(),
            row,
            reason,
        };
        values.clear();
        s.values(&mut values);
        if let Some(j) = values.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "column `{}` is {}",
                kind.columns()[j].name,
                values[j]
            )));
        }
        if values[0] <= previous {
            return Err(bad(format!(
                "t = {} does not increase (previous {previous})",
                values[0]
            )));
        }
        previous = values[0];
        if kind == FileKind::Truth {
            let norm = values[4..8].iter().map(|q| q * q).sum::<f64>().sqrt();
            if (norm - 1.0).abs() > format::QUATERNION_NORM_TOLERANCE {
                return Err(bad(format!("quaternion norm {norm} is not 1 within 1e-6")));
            }
        }
    }
    Ok(())
}

fn write_opt<R: Record>(dir: &Path, samples: &Option<Vec<R>>) -> Result<(), DriveError> {
    match samples {
        Some(samples) => csv::write_file(dir, samples),
        None => Ok(()),
    }
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> DriveError + '_ {
    move |source| DriveError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A fresh, empty sibling folder of `target` (same parent, so a rename
/// moves it into place), named after it with `tag`.
fn sibling_dir(target: &Path, tag: &str) -> Result<PathBuf, DriveError> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let absolute = std::path::absolute(target).map_err(io_error(target))?;
    let (Some(parent), Some(name)) = (absolute.parent(), absolute.file_name()) else {
        return Err(DriveError::Io {
            path: target.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "not a folder that can be replaced (no parent or no name)",
            ),
        });
    };
    std::fs::create_dir_all(parent).map_err(io_error(parent))?;
    loop {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let path = parent.join(format!(
            ".{}.{tag}-{}-{n}",
            name.to_string_lossy(),
            std::process::id()
        ));
        match std::fs::create_dir(&path) {
            Ok(()) => return Ok(path),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(source) => return Err(DriveError::Io { path, source }),
        }
    }
}

fn not_a_folder(dir: &Path) -> DriveError {
    DriveError::Io {
        path: dir.to_path_buf(),
        source: std::io::Error::new(
            std::io::ErrorKind::AlreadyExists,
            "exists and is not a folder",
        ),
    }
}

/// Moves the finished folder `tmp` to `dir`, replacing what is there.
fn replace_dir(tmp: &Path, dir: &Path) -> Result<(), DriveError> {
    if !dir.exists() {
        return std::fs::rename(tmp, dir).map_err(io_error(dir));
    }
    if !dir.is_dir() {
        return Err(not_a_folder(dir));
    }
    // Move the old folder aside (to a fresh name), put the new one in its
    // place, and only then delete the old one.
    let old = sibling_dir(dir, "old")?;
    std::fs::remove_dir(&old).map_err(io_error(&old))?;
    std::fs::rename(dir, &old).map_err(io_error(dir))?;
    if let Err(source) = std::fs::rename(tmp, dir) {
        // Put the old drive back; the error is the failed rename.
        let _ = std::fs::rename(&old, dir);
        return Err(DriveError::Io {
            path: dir.to_path_buf(),
            source,
        });
    }
    if let Err(e) = std::fs::remove_dir_all(&old) {
        // The new drive is in place; only the old copy is left over.
        tracing::warn!("cannot remove the replaced drive {}: {e}", old.display());
    }
    Ok(())
}

/// Fills a temporary sibling folder of `dir` with `fill` and renames it to
/// `dir` (replacing an existing folder) only when `fill` succeeded.
fn write_atomically(
    dir: &Path,
    fill: impl FnOnce(&Path) -> Result<(), DriveError>,
) -> Result<(), DriveError> {
    if dir.exists() && !dir.is_dir() {
        return Err(not_a_folder(dir));
    }
    let tmp = sibling_dir(dir, "tmp")?;
    let written = fill(&tmp).and_then(|()| replace_dir(&tmp, dir));
    if written.is_err() {
        // Best effort: the error that matters is the one returned.
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written
}

impl Drive {
    /// Loads and validates the drive in `dir`: `drive.json` first (so that a
    /// unit mismatch is reported before any CSV is read), then every CSV
    /// file present.
    pub fn load(dir: &Path) -> Result<Drive, DriveError> {
        let meta_path = dir.join(META_FILE);
        let text = std::fs::read_to_string(&meta_path).map_err(|source| DriveError::Io {
            path: meta_path.clone(),
            source,
        })?;
        let meta = DriveMeta::from_json(&text)?;
        let present: Vec<FileKind> = FileKind::ALL
            .into_iter()
            .filter(|k| dir.join(k.file_name()).is_file())
            .collect();
        if present.is_empty() {
            return Err(DriveError::NoFiles {
                dir: dir.to_path_buf(),
            });
        }
        meta.validate(&present)?;
        Ok(Drive {
            imu: load_if(dir, &present)?,
            onboard: load_if(dir, &present)?,
            gnss: load_if(dir, &present)?,
            external_velocity: load_if(dir, &present)?,
            truth: load_if(dir, &present)?,
            meta,
        })
    }

    /// Every sample of the drive's streams, in the order a session applies them
    /// ([`crate::sensors::in_order`]): what a vehicle would have sent.
    pub fn samples(&self) -> Vec<Sample> {
        let mut v: Vec<Sample> = Vec::new();
        v.extend(self.onboard.iter().flatten().copied().map(Sample::Onboard));
        v.extend(
            self.external_velocity
                .iter()
                .flatten()
                .copied()
                .map(Sample::ExternalVelocity),
        );
        v.extend(self.gnss.iter().flatten().copied().map(Sample::Gnss));
        v.extend(self.imu.iter().flatten().copied().map(Sample::Imu));
        in_order(&mut v);
        v
    }

    /// The CSV files this drive holds, in spec order.
    pub fn present(&self) -> Vec<FileKind> {
        let has = [
            self.imu.is_some(),
            self.onboard.is_some(),
            self.gnss.is_some(),
            self.external_velocity.is_some(),
            self.truth.is_some(),
        ];
        FileKind::ALL
            .into_iter()
            .zip(has)
            .filter(|(_, h)| *h)
            .map(|(k, _)| k)
            .collect()
    }

    /// Validates the drive as [`Drive::load`] would and writes it to `dir`:
    /// `drive.json` and one CSV per present file in the spec's column order
    /// with full `f64` precision.
    ///
    /// The files are written into a temporary sibling folder that is then
    /// renamed to `dir`; an existing `dir` is replaced as a whole (with
    /// everything in it) only after every file has been written, so a
    /// failed write leaves it as it was and never a mix of old and new.
    pub fn write(&self, dir: &Path) -> Result<(), DriveError> {
        let present = self.present();
        if present.is_empty() {
            return Err(DriveError::NoFiles {
                dir: dir.to_path_buf(),
            });
        }
        self.meta.validate(&present)?;
        macro_rules! check_all {
            ($($field:ident),*) => {$(
                if let Some(samples) = &self.$field {
                    check_samples(samples)?;
                }
            )*};
        }
        check_all!(imu, onboard, gnss, external_velocity, truth);
        let json = self.meta.to_json()?;
        write_atomically(dir, |tmp| {
            let meta_path = tmp.join(META_FILE);
            std::fs::write(&meta_path, json).map_err(io_error(&meta_path))?;
            write_opt(tmp, &self.imu)?;
            write_opt(tmp, &self.onboard)?;
            write_opt(tmp, &self.gnss)?;
            write_opt(tmp, &self.external_velocity)?;
            write_opt(tmp, &self.truth)
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector2, Vector3};
    use serde_json::{Value, json};
    use std::collections::BTreeMap;
    use std::fs;

    /// A small valid drive with every file, 2 s at 10 Hz.
    pub(crate) fn sample_drive() -> Drive {
        let n = 20;
        let t = |i: usize| 100.0 + i as f64 * 0.1;
        let imu = (0..n)
            .map(|i| ImuSample {
                t: t(i),
                accel: Vector3::new(0.01 * i as f64, -0.02, 9.81),
                gyro: Vector3::new(0.0, 0.001, 0.1 / 3.0),
            })
            .collect();
        let osd = (0..n)
            .map(|i| OnboardSample {
                t: t(i) + 0.003,
                speedometer: 1.0,
                steering_wheel_angle: 0.1,
                yaw_rate: 0.05,
                lateral_acceleration: 0.05,
                brake_pressure: 1909.0,
                wheel_speed_fl: 0.95,
                wheel_speed_fr: 1.05,
                wheel_speed_rl: 0.96,
                wheel_speed_rr: 1.04,
            })
            .collect();
        let gnss = (0..n / 2)
            .map(|i| GnssSample {
                t: t(2 * i),
                position: Vector3::new(i as f64, 0.5, 0.25),
                sigma: Vector3::new(0.01, 0.01, 0.02),
            })
            .collect();
        let correvit = (0..n)
            .map(|i| ExternalVelocitySample {
                t: t(i),
                velocity: Vector2::new(1.0, -0.01),
            })
            .collect();
        let truth = (0..n)
            .map(|i| TruthSample {
                t: t(i),
                position: Vector3::new(0.1 * i as f64, 0.0, 0.0),
                orientation: UnitQuaternion::from_euler_angles(0.01, -0.02, 0.3),
                velocity: Vector3::new(1.0, 0.0, 0.0),
                velocity_h: Vector2::new(1.0, 0.0),
            })
            .collect();
        let mount = |p: [f64; 3]| Mount {
            position_m: p,
            rpy_rad: Some([0.0; 3]),
        };
        let mut details = serde_json::Map::new();
        details.insert("importer".into(), json!("test"));
        details.insert("file".into(), json!("none"));
        let units = FileKind::ALL
            .into_iter()
            .map(|k| (k.file_name().to_owned(), DriveMeta::spec_units(k)))
            .collect();
        let rates_hz: BTreeMap<String, f64> = FileKind::ALL
            .into_iter()
            .map(|k| {
                (
                    k.stem().to_owned(),
                    if k == FileKind::Gnss { 5.0 } else { 10.0 },
                )
            })
            .collect();
        Drive {
            meta: DriveMeta {
                format: FORMAT.into(),
                name: "unit-test".into(),
                source: Source {
                    kind: SourceKind::Import,
                    details,
                },
                vehicle: Vehicle {
                    wheelbase_m: 2.7,
                    track_front_m: 1.55,
                    track_rear_m: 1.55,
                    cog_to_front_axle_m: 1.2,
                    steering_ratio: Some(15.5),
                    mass_kg: None,
                    wheel_radius_m: None,
                    extra: Default::default(),
                },
                mounts: Mounts {
                    imu: Some(mount([0.35, -0.12, 0.18])),
                    correvit: Some(mount([-1.9, 0.0, -0.1])),
                    gnss_antenna: Some(Mount {
                        position_m: [-0.3, 0.0, 1.05],
                        rpy_rad: None,
                    }),
                    extra: Default::default(),
                },
                rates_hz,
                imu_grade: ImuGrade::Tactical,
                origin: Some(Origin {
                    lat_deg: 48.78,
                    lon_deg: 11.47,
                    // Not exactly representable: serde_json must round-trip it (float_roundtrip).
                    alt_m: 373.030_000_000_000_03 + 46.300_000_000_000_004,
                    alt_ref: None,
                }),
                units,
                extra: Default::default(),
            },
            imu: Some(imu),
            onboard: Some(osd),
            gnss: Some(gnss),
            external_velocity: Some(correvit),
            truth: Some(truth),
        }
    }

    fn written() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        sample_drive().write(dir.path()).unwrap();
        dir
    }

    fn edit_meta(dir: &Path, f: impl FnOnce(&mut Value)) {
        let path = dir.join(META_FILE);
        let mut v: Value = serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
        f(&mut v);
        fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    }

    fn load_err(dir: &Path) -> String {
        Drive::load(dir).unwrap_err().to_string()
    }

    #[test]
    fn round_trip_write_load() {
        let dir = written();
        let back = Drive::load(dir.path()).unwrap();
        assert_eq!(back, sample_drive());
        // And writing what was read gives the same bytes.
        let again = tempfile::tempdir().unwrap();
        back.write(again.path()).unwrap();
        for name in [
            "drive.json",
            "imu.csv",
            "osd.csv",
            "gnss.csv",
            "correvit.csv",
            "truth.csv",
        ] {
            assert_eq!(
                fs::read(dir.path().join(name)).unwrap(),
                fs::read(again.path().join(name)).unwrap(),
                "{name}"
            );
        }
    }

    #[test]
    fn origin_alt_ref_survives_load_and_write() {
        let mut d = sample_drive();
        d.meta.origin.as_mut().unwrap().alt_ref = Some(AltRef::Msl);
        let dir = tempfile::tempdir().unwrap();
        d.write(dir.path()).unwrap();
        let text = fs::read_to_string(dir.path().join(META_FILE)).unwrap();
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["origin"]["alt_ref"], json!("msl"), "{text}");
        let back = Drive::load(dir.path()).unwrap();
        assert_eq!(back.meta.origin.unwrap().alt_ref, Some(AltRef::Msl));
        assert_eq!(back, d);
        // Absent means ellipsoidal, and stays absent.
        let dir = written();
        let text = fs::read_to_string(dir.path().join(META_FILE)).unwrap();
        assert!(!text.contains("alt_ref"), "{text}");
        let back = Drive::load(dir.path()).unwrap();
        assert_eq!(back.meta.origin.unwrap().alt_ref, None);
    }

    #[test]
    fn unknown_top_level_keys_survive() {
        let dir = written();
        edit_meta(dir.path(), |v| v["future"] = json!({"a": 1}));
        let d = Drive::load(dir.path()).unwrap();
        assert_eq!(d.meta.extra["future"], json!({"a": 1}));
    }

    #[test]
    fn only_some_files() {
        let mut d = sample_drive();
        d.onboard = None;
        d.truth = None;
        d.meta.rates_hz.retain(|k, _| k != "osd" && k != "truth");
        d.meta
            .units
            .retain(|k, _| k != "osd.csv" && k != "truth.csv");
        let dir = written();
        d.write(dir.path()).unwrap();
        assert!(!dir.path().join("osd.csv").exists(), "stale file removed");
        let back = Drive::load(dir.path()).unwrap();
        assert_eq!(
            back.present(),
            vec![FileKind::Imu, FileKind::Gnss, FileKind::ExternalVelocity]
        );
    }

    #[test]
    fn write_replaces_the_folder_as_a_whole_and_leaves_no_temporaries() {
        let parent = tempfile::tempdir().unwrap();
        let dir = parent.path().join("drive");
        sample_drive().write(&dir).unwrap();
        fs::write(dir.join("notes.txt"), "old").unwrap();
        let mut d = sample_drive();
        d.meta.name = "second".into();
        d.truth = None;
        d.meta.rates_hz.remove("truth");
        d.meta.units.remove("truth.csv");
        d.write(&dir).unwrap();
        assert_eq!(Drive::load(&dir).unwrap(), d);
        assert!(!dir.join("notes.txt").exists(), "old folder replaced");
        assert!(!dir.join("truth.csv").exists());
        let entries: Vec<_> = fs::read_dir(parent.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(entries, vec![std::ffi::OsString::from("drive")]);
    }

    #[test]
    fn failed_write_leaves_the_old_drive_intact() {
        let parent = tempfile::tempdir().unwrap();
        let dir = parent.path().join("drive");
        sample_drive().write(&dir).unwrap();
        let before: Vec<_> = FileKind::ALL
            .iter()
            .map(|k| fs::read(dir.join(k.file_name())).unwrap())
            .collect();
        let meta_before = fs::read(dir.join(META_FILE)).unwrap();
        // A write that fails half-way (drive.json and one CSV written) ...
        let err = write_atomically(&dir, |tmp| {
            fs::write(tmp.join(META_FILE), "{}").unwrap();
            fs::write(tmp.join("imu.csv"), "t\n").unwrap();
            Err(DriveError::NoRows {
                file: "osd.csv".into(),
            })
        })
        .unwrap_err();
        assert!(matches!(err, DriveError::NoRows { .. }), "{err}");
        // ... a target that is a file, or below one ...
        let blocked = parent.path().join("file");
        fs::write(&blocked, "x").unwrap();
        assert!(sample_drive().write(&blocked.join("drive")).is_err());
        assert!(sample_drive().write(&blocked).is_err());
        assert_eq!(fs::read(&blocked).unwrap(), b"x");
        // ... or an invalid sample: nothing of the old drive changes.
        let mut d = sample_drive();
        d.imu.as_mut().unwrap()[3].accel.y = f64::NAN;
        assert!(d.write(&dir).is_err());
        let after: Vec<_> = FileKind::ALL
            .iter()
            .map(|k| fs::read(dir.join(k.file_name())).unwrap())
            .collect();
        assert!(before == after, "CSV files changed");
        assert_eq!(fs::read(dir.join(META_FILE)).unwrap(), meta_before);
        let entries = fs::read_dir(parent.path()).unwrap().count();
        assert_eq!(entries, 2, "no temporary folder left");
    }

    #[test]
    fn no_csv_files() {
        let dir = written();
        for k in FileKind::ALL {
            fs::remove_file(dir.path().join(k.file_name())).unwrap();
        }
        assert!(load_err(dir.path()).contains("no drive CSV file"));
    }

    #[test]
    fn missing_drive_json() {
        let dir = written();
        fs::remove_file(dir.path().join(META_FILE)).unwrap();
        assert!(matches!(
            Drive::load(dir.path()),
            Err(DriveError::Io { .. })
        ));
    }

    #[test]
    fn malformed_json() {
        let dir = written();
        fs::write(
            dir.path().join(META_FILE),
            "{\"format\": \"driftless-drive/1\",",
        )
        .unwrap();
        let err = Drive::load(dir.path()).unwrap_err();
        assert!(matches!(err, DriveError::Json { .. }));
        assert!(err.to_string().starts_with("drive.json"));
    }

    #[test]
    fn meta_errors() {
        type Edit = fn(&mut Value);
        let cases: &[(Edit, &str)] = &[
            (
                |v| v["format"] = json!("driftless-drive/2"),
                "drive.json: `format`: expected \"driftless-drive/1\"",
            ),
            (|v| v["name"] = json!(""), "`name`: must not be empty"),
            (
                |v| _ = v.as_object_mut().unwrap().remove("rates_hz"),
                "drive.json: missing key `rates_hz`",
            ),
            (
                |v| _ = v["vehicle"].as_object_mut().unwrap().remove("track_rear_m"),
                "missing key `vehicle.track_rear_m`",
            ),
            (
                |v| v["vehicle"]["wheelbase_m"] = json!(0.0),
                "`vehicle.wheelbase_m`: must be a finite number > 0",
            ),
            (
                |v| v["vehicle"]["mass_kg"] = json!(-1.0),
                "`vehicle.mass_kg`",
            ),
            (
                |v| v["vehicle"]["cog_to_front_axle_m"] = json!("1.2"),
                "`vehicle`: invalid type",
            ),
            (
                |v| v["imu_grade"] = json!("phone"),
                "`imu_grade`: unknown variant `phone`",
            ),
            (
                |v| v["source"]["kind"] = json!("recorded"),
                "`source`: unknown variant `recorded`",
            ),
            (
                |v| _ = v["source"].as_object_mut().unwrap().remove("importer"),
                "missing key `source.importer`",
            ),
            (
                |v| _ = v["source"].as_object_mut().unwrap().remove("kind"),
                "missing key `source.kind`",
            ),
            (
                |v| _ = v["mounts"].as_object_mut().unwrap().remove("imu"),
                "missing key `mounts.imu`",
            ),
            (
                |v| {
                    _ = v["mounts"]["correvit"]
                        .as_object_mut()
                        .unwrap()
                        .remove("rpy_rad")
                },
                "missing key `mounts.correvit.rpy_rad`",
            ),
            (
                |v| v["mounts"]["imu"]["position_m"] = json!([1.0, 2.0]),
                "`mounts`: invalid length 2",
            ),
            (
                |v| _ = v["rates_hz"].as_object_mut().unwrap().remove("gnss"),
                "missing key `rates_hz.gnss`",
            ),
            (
                |v| v["rates_hz"]["wheel"] = json!(50),
                "`rates_hz.wheel`: no such drive file",
            ),
            (
                |v| v["rates_hz"]["imu"] = json!(0),
                "`rates_hz.imu`: must be a finite number > 0",
            ),
            (|v| v["origin"]["lat_deg"] = json!(91.0), "`origin.lat_deg`"),
            (
                |v| v["origin"]["alt_ref"] = json!("ellipsoid"),
                "`origin.alt_ref`: must be \"msl\" or absent",
            ),
            (
                |v| v["origin"]["alt_ref"] = json!(null),
                "`origin.alt_ref`: must be \"msl\" or absent",
            ),
            (
                |v| v["origin"]["alt_ref"] = json!("MSL"),
                "`origin.alt_ref`: must be \"msl\" or absent",
            ),
            (
                |v| _ = v["units"].as_object_mut().unwrap().remove("truth.csv"),
                "missing key `units.truth.csv`",
            ),
            (
                |v| v["units"]["imu.csv"]["ax"] = json!("g"),
                "drive.json: units of imu.csv: column `ax` has unit \"g\", expected \"m/s^2\"",
            ),
            (
                |v| v["units"]["osd.csv"]["brake_pressure"] = json!("pa"),
                "units of osd.csv: column `brake_pressure` has unit \"pa\"",
            ),
            (
                |v| _ = v["units"]["gnss.csv"].as_object_mut().unwrap().remove("sz"),
                "units of gnss.csv: no unit for column `sz`",
            ),
            (
                |v| v["units"]["gnss.csv"]["sw"] = json!("m"),
                "`units.gnss.csv.sw`: gnss.csv has no column `sw`",
            ),
            (
                |v| v["units"]["wheels.csv"] = json!({}),
                "`units.wheels.csv`: no such drive file",
            ),
        ];
        for (edit, expected) in cases {
            let dir = written();
            edit_meta(dir.path(), *edit);
            let msg = load_err(dir.path());
            assert!(msg.contains(expected), "expected {expected:?} in {msg:?}");
            assert!(msg.starts_with("drive.json"), "{msg}");
        }
    }

    #[test]
    fn rate_or_units_without_file() {
        let dir = written();
        fs::remove_file(dir.path().join("correvit.csv")).unwrap();
        assert!(load_err(dir.path()).contains("`rates_hz.correvit`: a rate without its file"));
        edit_meta(dir.path(), |v| {
            v["rates_hz"].as_object_mut().unwrap().remove("correvit");
        });
        assert!(load_err(dir.path()).contains("units for correvit.csv, which is not in the drive"));
    }

    #[test]
    fn simulator_needs_seed() {
        let dir = written();
        edit_meta(dir.path(), |v| {
            v["source"] = json!({"kind": "simulator", "generator": "x"})
        });
        assert!(load_err(dir.path()).contains("missing key `source.seed`"));
        edit_meta(dir.path(), |v| v["source"]["seed"] = json!(1));
        Drive::load(dir.path()).unwrap();
    }

    #[test]
    fn csv_errors_surface_through_load() {
        let dir = written();
        let path = dir.path().join("osd.csv");
        let text = fs::read_to_string(&path).unwrap();
        let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
        lines[3] = lines[3].replacen("1909", "1.9k", 1);
        fs::write(&path, lines.join("\n")).unwrap();
        assert_eq!(
            load_err(dir.path()),
            "osd.csv: row 3, column `brake_pressure`: non-numeric value \"1.9k\""
        );
    }

    #[test]
    fn writer_refuses_invalid_samples() {
        let dir = tempfile::tempdir().unwrap();
        let mut d = sample_drive();
        d.imu.as_mut().unwrap()[3].accel.y = f64::NAN;
        let err = d.write(dir.path()).unwrap_err().to_string();
        assert_eq!(err, "imu.csv: sample 4: column `ay` is NaN");
        let mut d = sample_drive();
        d.gnss.as_mut().unwrap()[2].t = 0.0;
        assert!(
            d.write(dir.path())
                .unwrap_err()
                .to_string()
                .contains("gnss.csv: sample 3")
        );
        let mut d = sample_drive();
        d.meta
            .units
            .get_mut("imu.csv")
            .unwrap()
            .insert("az".into(), "g".into());
        assert!(
            d.write(dir.path())
                .unwrap_err()
                .to_string()
                .contains("column `az` has unit \"g\"")
        );
    }
}
