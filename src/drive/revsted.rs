//! Importer of the public ReV-StED data set (Real-world Vehicle State
//! Estimation Dataset, THI / CARISSMA) into `driftless-drive/1`.
//!
//! Two layouts are understood (see `docs/revsted.md` for every convention
//! and the evidence for it):
//!
//! * the data set's **merged** CSV (65 named columns, `INS_time_sec` in
//!   seconds) and subsets of it such as `OBD_Sample.csv`;
//! * the **ROS-bag export** of the ADMA topic (`ADMA_data_sample.csv`):
//!   vector columns as a name followed by `x,y,z`, every data row quoted as
//!   a single CSV field.
//!
//! Each input file contributes whichever drive files its columns allow;
//! several inputs are concatenated per drive file in the order given (they
//! may hold different sensors, or consecutive pieces of one recording).
//! Units are converted here, once, with [`crate::units`]; signs are brought
//! to ISO 8855 and checked afterwards with [`super::checks`].

mod columns;
mod error;
mod options;
mod reader;

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde_json::{Map, Value, json};

pub use columns::{KNOWN_EXTRA_COLUMNS, Layout, MERGED_COLUMNS};
pub use error::{ImportError, TimeColumn};
pub use options::{
    DEFAULT_COG_TO_FRONT_AXLE_M, DEFAULT_TRACK_FRONT_M, DEFAULT_TRACK_REAR_M, DEFAULT_WHEELBASE_M,
    ImportOptions, LateralSign, VehicleOptions, YawConvention,
};
use reader::{Context, Heights, Produced, read_input};
pub use reader::{GPS_EPOCH_UNIX_S, gps_time_s};

use super::Drive;
use super::checks::{self, CheckStatus};
use super::format::{FORMAT, FileKind, Record};
use super::inspect;
use super::meta::{AltRef, DriveMeta, Mount, Mounts, Origin, Source, SourceKind, Vehicle};
use crate::sensors::OnboardSample;

/// Concatenates one drive file's pieces from all inputs, in input order.
fn assemble<T: Record>(
    pieces: Vec<(&str, Produced<T>)>,
    omitted: &mut BTreeMap<String, String>,
) -> Result<Option<Vec<T>>, ImportError> {
    let kind = T::KIND;
    let mut out: Vec<T> = Vec::new();
    let mut any = false;
    for (file, piece) in pieces {
        match piece {
            Produced::Absent => {}
            Produced::Omitted(reason) => {
                let reason = if reason.starts_with(file) {
                    reason
                } else {
                    format!("{file}: {reason}")
                };
                tracing::warn!("{kind} left out: {reason}");
                omitted.insert(kind.file_name().into(), reason);
                return Ok(None);
            }
            Produced::Samples {
                first_row,
                time,
                samples,
            } => {
                any = true;
                if let (Some(last), Some(first)) = (out.last(), samples.first())
                    && first.t() <= last.t()
                {
                    return Err(ImportError::TimeNotIncreasing {
                        file: file.into(),
                        row: first_row,
                        column: time,
                        t: first.t(),
                        previous: last.t(),
                    });
                }
                out.extend(samples);
            }
        }
    }
    if !any {
        return Ok(None);
    }
    if out.len() < 2 {
        omitted.insert(
            kind.file_name().into(),
            format!("{} sample(s): no rate can be measured", out.len()),
        );
        return Ok(None);
    }
    Ok(Some(out))
}

/// The samples' nominal rate ([`inspect::nominal_rate`]).
fn nominal_rate<T: Record>(samples: &[T]) -> f64 {
    let t: Vec<f64> = samples.iter().map(Record::t).collect();
    inspect::nominal_rate(&t)
}

/// Imports ReV-StED CSV files into a drive (not yet written).
pub fn import(files: &[PathBuf], opts: &ImportOptions) -> Result<Drive, ImportError> {
    if files.is_empty() {
        return Err(ImportError::NoInput);
    }
    let mut ctx = Context {
        opts,
        frame: None,
        height_notes: Vec::new(),
        heights_used: false,
    };
    let mut outputs = Vec::new();
    for path in files {
        outputs.push(read_input(path, &mut ctx)?);
    }
    // One drive has one height reference: ellipsoidal and MSL heights
    // cannot be mixed (nothing is silently repaired).
    let (msl, ellipsoidal): (Vec<_>, Vec<_>) = outputs
        .iter()
        .filter_map(|o| o.heights.map(|h| (o.name.as_str(), h)))
        .partition(|(_, h)| *h == Heights::Msl);
    if !msl.is_empty() && !ellipsoidal.is_empty() {
        let names =
            |v: &[(&str, Heights)]| v.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ");
        return Err(ImportError::MixedHeights {
            with: names(&ellipsoidal),
            without: names(&msl),
        });
    }
    let alt_ref = (!msl.is_empty()).then_some(AltRef::Msl);

    let mut notes: Vec<String> = Vec::new();
    let mut layouts = Map::new();
    let mut osd_pieces = Vec::new();
    let mut imu_pieces = Vec::new();
    let mut gnss_pieces = Vec::new();
    let mut correvit_pieces = Vec::new();
    let mut truth_pieces = Vec::new();
    let mut correvit_vy_zero = Vec::new();
    let names: Vec<String> = outputs.iter().map(|o| o.name.clone()).collect();
    for (o, name) in outputs.into_iter().zip(&names) {
        layouts.insert(o.name.clone(), json!(o.layout.as_str()));
        notes.extend(o.notes);
        if o.correvit_vy_all_zero {
            correvit_vy_zero.push(name.clone());
        }
        osd_pieces.push((name.as_str(), o.onboard));
        imu_pieces.push((name.as_str(), o.imu));
        gnss_pieces.push((name.as_str(), o.gnss));
        correvit_pieces.push((name.as_str(), o.external_velocity));
        truth_pieces.push((name.as_str(), o.truth));
    }
    let mut omitted = BTreeMap::new();
    let osd = assemble(osd_pieces, &mut omitted)?;
    let imu = assemble(imu_pieces, &mut omitted)?;
    let gnss = assemble(gnss_pieces, &mut omitted)?;
    let correvit = assemble(correvit_pieces, &mut omitted)?;
    let truth = assemble(truth_pieces, &mut omitted)?;
    if [
        osd.is_some(),
        imu.is_some(),
        gnss.is_some(),
        correvit.is_some(),
        truth.is_some(),
    ]
    .iter()
    .all(|p| !p)
    {
        let reasons = if omitted.is_empty() {
            "no drive file's columns are present".to_owned()
        } else {
            omitted
                .iter()
                .map(|(k, v)| format!("{k}: {v}"))
                .collect::<Vec<_>>()
                .join("; ")
        };
        return Err(ImportError::Nothing { reasons });
    }
    if correvit.is_some() && !correvit_vy_zero.is_empty() {
        let msg = format!(
            "{}: the Correvit lateral velocity (ext_vel_y_corrected) is exactly 0 in every row: correvit.csv vy is not a measurement (only the lever-arm term)",
            correvit_vy_zero.join(", ")
        );
        tracing::warn!("{msg}");
        notes.push(msg);
    }
    if let Some(osd) = &osd {
        let changes = osd
            .windows(2)
            .filter(|w| OnboardSample { t: 0.0, ..w[0] } != OnboardSample { t: 0.0, ..w[1] })
            .count();
        let duration = osd[osd.len() - 1].t - osd[0].t;
        notes.push(format!(
            "osd.csv: {} rows at {} Hz; the values change {:.1} times per second (repeated CAN values are kept, not dropped)",
            osd.len(),
            nominal_rate(osd),
            changes as f64 / duration
        ));
    }

    let mut defaults = Vec::new();
    let mut vehicle_value = |key: &str, v: Option<f64>, default: f64| {
        v.unwrap_or_else(|| {
            defaults.push(format!("vehicle.{key}"));
            default
        })
    };
    let vo = &opts.vehicle;
    let vehicle = Vehicle {
        wheelbase_m: vehicle_value("wheelbase_m", vo.wheelbase_m, DEFAULT_WHEELBASE_M),
        track_front_m: vehicle_value("track_front_m", vo.track_front_m, DEFAULT_TRACK_FRONT_M),
        track_rear_m: vehicle_value("track_rear_m", vo.track_rear_m, DEFAULT_TRACK_REAR_M),
        cog_to_front_axle_m: vehicle_value(
            "cog_to_front_axle_m",
            vo.cog_to_front_axle_m,
            DEFAULT_COG_TO_FRONT_AXLE_M,
        ),
        steering_ratio: vo.steering_ratio,
        mass_kg: vo.mass_kg,
        wheel_radius_m: vo.wheel_radius_m,
        extra: Map::new(),
    };
    let mut mount = |key: &str, arm: Option<[f64; 3]>, rpy: bool| {
        if arm.is_none() {
            defaults.push(format!("mounts.{key}.position_m"));
        }
        if rpy {
            defaults.push(format!("mounts.{key}.rpy_rad"));
        }
        Mount {
            position_m: arm.unwrap_or([0.0; 3]),
            rpy_rad: rpy.then_some([0.0; 3]),
        }
    };
    let mounts = Mounts {
        imu: (imu.is_some() || truth.is_some()).then(|| mount("imu", opts.imu_lever_arm_m, true)),
        correvit: correvit
            .is_some()
            .then(|| mount("correvit", opts.correvit_lever_arm_m, true)),
        gnss_antenna: gnss
            .is_some()
            .then(|| mount("gnss_antenna", opts.antenna_lever_arm_m, false)),
        extra: Map::new(),
    };

    let mut rates_hz = BTreeMap::new();
    let mut units = BTreeMap::new();
    let mut add = |kind: FileKind, rate: f64| {
        rates_hz.insert(kind.stem().to_owned(), rate);
        units.insert(kind.file_name().to_owned(), DriveMeta::spec_units(kind));
    };
    if let Some(s) = &imu {
        add(FileKind::Imu, nominal_rate(s));
    }
    if let Some(s) = &osd {
        add(FileKind::Onboard, nominal_rate(s));
    }
    if let Some(s) = &gnss {
        add(FileKind::Gnss, nominal_rate(s));
    }
    if let Some(s) = &correvit {
        add(FileKind::ExternalVelocity, nominal_rate(s));
    }
    if let Some(s) = &truth {
        add(FileKind::Truth, nominal_rate(s));
    }

    let mut details = Map::new();
    details.insert(
        "importer".into(),
        json!(format!(
            "driftless drive import revsted {}",
            env!("CARGO_PKG_VERSION")
        )),
    );
    details.insert(
        "file".into(),
        if names.len() == 1 {
            json!(names[0])
        } else {
            json!(names)
        },
    );
    details.insert("layouts".into(), Value::Object(layouts));
    details.insert(
        "time".into(),
        json!("merged: INS_time_sec as given; ros-bag: GPS time of the INS solution (ins_time_week, ins_time_msec) in seconds since 1970-01-01 without leap seconds (the recording PC's clock); gnss.csv t of a ros-bag is the fix's own GPS time (gnss_time_week, gnss_time_msec)"),
    );
    details.insert(
        "conventions".into(),
        json!({
            "ins_yaw": opts.yaw_convention.as_str(),
            "LatAcc_obd_positive": opts.lat_acc_positive.as_str(),
            "heights": ctx.height_notes,
        }),
    );
    details.insert("defaults".into(), json!(defaults));
    if !omitted.is_empty() {
        details.insert("omitted".into(), json!(omitted));
    }
    details.insert("notes".into(), json!(notes));

    let mut drive = Drive {
        meta: DriveMeta {
            format: FORMAT.into(),
            name: opts.name.clone(),
            source: Source {
                kind: SourceKind::Import,
                details,
            },
            vehicle,
            mounts,
            rates_hz,
            imu_grade: opts.imu_grade,
            origin: ctx.frame.as_ref().map(|f| Origin::new(f.origin(), alt_ref)),
            units,
            extra: Map::new(),
        },
        imu,
        onboard: osd,
        gnss,
        external_velocity: correvit,
        truth,
    };

    let results = checks::run(&drive);
    if let Some(failed) = results.iter().find(|c| c.status == CheckStatus::Fail) {
        if !opts.skip_checks {
            return Err(ImportError::CheckFailed {
                check: failed.name,
                detail: failed.detail.clone(),
                hint: match failed.name {
                    "truth.heading" | "truth.slip_angle" => {
                        "ins_yaw may follow the other convention: try --yaw-convention cw-from-north (or ccw-from-north); --skip-checks imports anyway"
                    }
                    "osd.lateral_acceleration_sign" => {
                        "LatAcc_obd may be positive to the other side: try --lat-acc-positive left (or right); --skip-checks imports anyway"
                    }
                    _ => {
                        "the data contradict the ISO 8855 convention assumed in docs/revsted.md; --skip-checks imports anyway"
                    }
                },
            });
        }
        tracing::warn!(
            "convention check {} failed: {} (imported anyway: --skip-checks)",
            failed.name,
            failed.detail
        );
    }
    drive.meta.source.details.insert(
        "checks".into(),
        serde_json::to_value(&results).unwrap_or(Value::Null),
    );
    Ok(drive)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};
    use std::fs;
    use std::path::Path;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        fs::write(&p, text).unwrap();
        p
    }

    const OBD_HEADER: &str = "INS_time_sec,LatAcc_obd,brake_pressure_obd,speedo_obd,SW_pos_obd,VelFR_obd,VelFL_obd,VelRR_obd,VelRL_obd,yaw_rate";

    fn obd_rows_from(start: f64, n: usize) -> String {
        let mut s = format!("{OBD_HEADER}\n");
        for i in 0..n {
            s += &format!(
                "{},-0.675,1.909,20.875,54.863,19.950,19.550,19.650,19.450,6.400\n",
                start + i as f64 * 0.02
            );
        }
        s
    }

    fn obd_rows(n: usize) -> String {
        obd_rows_from(100.0, n)
    }

    #[test]
    fn gps_time_is_exact() {
        assert_eq!(gps_time_s(2316.0, 309_352_410.0), 1_716_990_952.41);
        assert_eq!(gps_time_s(0.0, 0.0), GPS_EPOCH_UNIX_S);
    }

    #[test]
    fn yaw_conventions() {
        let ccw = YawConvention::CcwFromNorth.enu_yaw(123.15);
        assert!((ccw.to_degrees() - 213.15).abs() < 1e-9);
        let cw = YawConvention::CwFromNorth.enu_yaw(236.85);
        assert!((cw.to_degrees() - -146.85).abs() < 1e-9);
        // The same physical heading either way.
        assert!(((ccw - cw).rem_euclid(std::f64::consts::TAU)).abs() < 1e-9);
    }

    #[test]
    fn euler_composition_is_rz_ry_rx() {
        let (r, p, y) = (0.1, -0.2, 0.3);
        let q = UnitQuaternion::from_euler_angles(r, p, y);
        let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), y);
        let ry = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), p);
        let rx = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), r);
        assert!((q.quaternion() - (rz * ry * rx).quaternion()).norm() < 1e-12);
    }

    #[test]
    fn merged_osd_only() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "obd.csv", &obd_rows(10));
        let d = import(&[p], &ImportOptions::new("x")).unwrap();
        assert_eq!(d.present(), vec![FileKind::Onboard]);
        let s = d.onboard.as_ref().unwrap()[0];
        assert!((s.speedometer - 5.798_611_111_111_111).abs() < 1e-12);
        assert_eq!(s.lateral_acceleration, 0.675);
        assert!(d.meta.mounts.imu.is_none());
        assert_eq!(d.meta.rates_hz["osd"], 50.0);
    }

    #[test]
    fn time_going_back_names_the_row() {
        let dir = tempfile::tempdir().unwrap();
        let mut text = obd_rows(5);
        text += "100.04,-0.675,1.909,20.875,54.863,19.950,19.550,19.650,19.450,6.400\n";
        let p = write(dir.path(), "obd.csv", &text);
        let err = import(&[p], &ImportOptions::new("x"))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("obd.csv: row 6, column `INS_time_sec`: time 100.04 does not increase"),
            "{err}"
        );
    }

    #[test]
    fn unknown_layout_and_bad_values() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "other.csv", "a,b\n1,2\n");
        assert!(matches!(
            import(&[p], &ImportOptions::new("x")),
            Err(ImportError::UnknownLayout { .. })
        ));
        let p = write(
            dir.path(),
            "bad.csv",
            &obd_rows(3).replacen("20.875", "fast", 1),
        );
        let err = import(&[p], &ImportOptions::new("x"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "bad.csv: row 1, column `speedo_obd`: non-numeric value \"fast\""
        );
        let p = write(dir.path(), "notime.csv", "speedo_obd\n1\n");
        assert!(matches!(
            import(&[p], &ImportOptions::new("x")),
            Err(ImportError::MissingTime { .. })
        ));
    }

    #[test]
    fn empty_cell_leaves_the_file_out() {
        let dir = tempfile::tempdir().unwrap();
        let text = obd_rows(4).replacen(",6.400\n", ",\n", 2);
        let p = write(dir.path(), "obd.csv", &text);
        let err = import(&[p], &ImportOptions::new("x"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("nothing to import") && err.contains("empty `yaw_rate` at row 1"),
            "{err}"
        );
    }

    #[test]
    fn incomplete_columns_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            "part.csv",
            "INS_time_sec,speedo_obd\n1,2\n2,3\n",
        );
        let err = import(&[p], &ImportOptions::new("x"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("osd.csv: part.csv: missing column(s) SW_pos_obd"),
            "{err}"
        );
    }

    #[test]
    fn files_concatenate_in_time_order() {
        let dir = tempfile::tempdir().unwrap();
        let a = write(dir.path(), "a.csv", &obd_rows(5));
        let b = write(dir.path(), "b.csv", &obd_rows_from(200.0, 5));
        let d = import(&[a.clone(), b.clone()], &ImportOptions::new("x")).unwrap();
        assert_eq!(d.onboard.as_ref().unwrap().len(), 10);
        let err = import(&[b, a], &ImportOptions::new("x"))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("a.csv: row 1, column `INS_time_sec`: time 100 does not increase"),
            "{err}"
        );
    }

    const BAG_HEADER: &str = "rosbagTimestamp,ins_time_week,ins_time_msec,gnss_lat_abs,gnss_long_abs,gnss_height,gnss_stddev_lat,gnss_stddev_long,gnss_stddev_height,undulation";

    /// A ROS-bag style file with GNSS only, one new fix per row at 10 Hz.
    fn bag_rows(n: usize, undulation: &str) -> String {
        let mut s = format!("{BAG_HEADER}\n");
        for i in 0..n {
            s += &format!(
                "0,2316,{},{},11.47,373.0,0.01,0.01,0.02,{undulation}\n",
                309_352_000 + 100 * i,
                48.78 + 1e-5 * i as f64
            );
        }
        s
    }

    /// A merged file with GNSS only (no undulation column), starting at `t0`.
    fn merged_gnss_rows(t0: f64, n: usize) -> String {
        let mut s = "INS_time_sec,gnss_lat_abs,gnss_long_abs,gnss_height,gnss_stddev_lat,gnss_stddev_long,gnss_stddev_height\n".to_owned();
        for i in 0..n {
            s += &format!(
                "{},{},11.47,400.0,0.01,0.01,0.02\n",
                t0 + 0.1 * i as f64,
                48.78 + 1e-5 * i as f64
            );
        }
        s
    }

    #[test]
    fn default_imu_grade_is_navigation() {
        assert_eq!(
            ImportOptions::new("x").imu_grade,
            crate::drive::ImuGrade::Navigation
        );
    }

    #[test]
    fn empty_or_nan_undulation_is_missing_not_zero() {
        let dir = tempfile::tempdir().unwrap();
        for bad in ["", "NaN"] {
            let mut text = bag_rows(4, "46.3");
            let lines: Vec<&str> = text.lines().collect();
            let row2 = lines[2].replacen(",46.3", &format!(",{bad}"), 1);
            text = text.replacen(lines[2], &row2, 1);
            let p = write(dir.path(), "bag.csv", &text);
            let mut opts = ImportOptions::new("x");
            // Not even the option fills an empty cell of the file's own column.
            opts.geoid_undulation_m = Some(40.0);
            let err = import(&[p], &opts).unwrap_err().to_string();
            assert!(
                err.contains("nothing to import")
                    && err.contains("gnss.csv: bag.csv: empty `undulation` at row 2"),
                "{bad:?}: {err}"
            );
        }
        let p = write(dir.path(), "bag.csv", &bag_rows(4, "46.3"));
        let d = import(&[p], &ImportOptions::new("x")).unwrap();
        let origin = d.meta.origin.unwrap();
        assert_eq!((origin.alt_m, origin.alt_ref), (373.0 + 46.3, None));
    }

    #[test]
    fn heights_msl_or_ellipsoidal_never_mixed() {
        let dir = tempfile::tempdir().unwrap();
        let bag = write(dir.path(), "bag.csv", &bag_rows(4, "46.3"));
        let t_after = gps_time_s(2316.0, 309_352_000.0) + 10.0;
        let merged = write(dir.path(), "merged.csv", &merged_gnss_rows(t_after, 4));
        let obd = write(dir.path(), "obd.csv", &obd_rows(5));

        // Merged alone, no undulation known: MSL, and drive.json says so.
        let d = import(std::slice::from_ref(&merged), &ImportOptions::new("x")).unwrap();
        let origin = d.meta.origin.unwrap();
        assert_eq!((origin.alt_m, origin.alt_ref), (400.0, Some(AltRef::Msl)));
        let heights = d.meta.source.details["conventions"]["heights"].to_string();
        assert!(
            heights.contains("merged.csv: heights are MSL as given"),
            "{heights}"
        );

        // With and without undulation: an error naming the files.
        let err = import(&[bag.clone(), merged.clone()], &ImportOptions::new("x")).unwrap_err();
        assert!(matches!(err, ImportError::MixedHeights { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.starts_with("heights: bag.csv give(s) a geoid undulation")
                && msg.contains("merged.csv do(es) not (MSL heights)")
                && msg.contains("--geoid-undulation"),
            "{msg}"
        );

        // --geoid-undulation makes the merged heights ellipsoidal too.
        let mut opts = ImportOptions::new("x");
        opts.geoid_undulation_m = Some(46.3);
        let d = import(&[bag.clone(), merged.clone()], &opts).unwrap();
        let origin = d.meta.origin.unwrap();
        assert_eq!(origin.alt_ref, None);
        let gnss = d.gnss.as_ref().unwrap();
        assert_eq!(gnss.len(), 8);
        // Merged fix at 400 + 46.3 against the origin at 373 + 46.3, 300 m
        // north: 27 m up, less the curvature drop (~7 mm).
        assert!(
            (gnss[4].position.z - 27.0).abs() < 0.02,
            "{}",
            gnss[4].position
        );

        // A file without heights (OBD) mixes with either.
        let d = import(&[obd, bag], &ImportOptions::new("x")).unwrap();
        assert_eq!(d.meta.origin.unwrap().alt_ref, None);
    }

    #[test]
    fn time_errors_name_the_right_columns() {
        let dir = tempfile::tempdir().unwrap();
        let base = bag_rows(4, "46.3");
        let lines: Vec<&str> = base.lines().collect();
        let cases = [
            (
                lines[2].replacen(",2316,", ",,", 1),
                "bag.csv: row 2, column `ins_time_week`: empty time",
            ),
            (
                lines[2].replacen(",309352100,", ",NaN,", 1),
                "bag.csv: row 2, column `ins_time_msec`: non-finite value \"NaN\"",
            ),
            (
                lines[2].replacen(",2316,", ",NaN,", 1),
                "bag.csv: row 2, column `ins_time_week`: non-finite value \"NaN\"",
            ),
            (
                lines[2].replacen(",2316,", ",2315,", 1),
                "bag.csv: row 2, columns `ins_time_week`, `ins_time_msec`: time ",
            ),
        ];
        for (row2, expected) in cases {
            let p = write(dir.path(), "bag.csv", &base.replacen(lines[2], &row2, 1));
            let err = import(&[p], &ImportOptions::new("x"))
                .unwrap_err()
                .to_string();
            assert!(err.starts_with(expected), "{expected:?} in {err:?}");
        }
        let p = write(
            dir.path(),
            "obd.csv",
            &obd_rows(3).replacen("100.02,", "NaN,", 1),
        );
        let err = import(&[p], &ImportOptions::new("x"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "obd.csv: row 2, column `INS_time_sec`: non-finite value \"NaN\""
        );
        // Across files of a ROS-bag export: the GPS time columns.
        let a = write(dir.path(), "a.csv", &base);
        let b = write(dir.path(), "b.csv", &base);
        let err = import(&[a, b], &ImportOptions::new("x"))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("b.csv: row 1, columns `ins_time_week`, `ins_time_msec`: time "),
            "{err}"
        );
    }

    #[test]
    fn gnss_fix_time_errors_name_the_fix_time_columns() {
        let dir = tempfile::tempdir().unwrap();
        let header = BAG_HEADER.replace(",undulation", ",undulation,gnss_time_week,gnss_time_msec");
        let mut text = format!("{header}\n");
        for (i, fix_ms) in [309_352_000, 309_352_100, 309_351_900].iter().enumerate() {
            text += &format!(
                "0,2316,{},{},11.47,373.0,0.01,0.01,0.02,46.3,2316,{fix_ms}\n",
                309_352_000 + 100 * i,
                48.78 + 1e-5 * i as f64
            );
        }
        let p = write(dir.path(), "bag.csv", &text);
        let err = import(&[p], &ImportOptions::new("x"))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("bag.csv: row 3, columns `gnss_time_week`, `gnss_time_msec`: time "),
            "{err}"
        );
    }

    #[test]
    fn blank_lines_are_short_rows() {
        let dir = tempfile::tempdir().unwrap();
        let text = obd_rows(4);
        let lines: Vec<&str> = text.lines().collect();
        let cases = [
            (
                format!("{}\n\n{}\n", lines[..3].join("\n"), lines[3..].join("\n")),
                3,
            ),
            (format!("{}\n\n", lines.join("\n")), 5),
            (
                format!(
                    "{}\r\n\r\n{}\r\n",
                    lines[..2].join("\r\n"),
                    lines[2..].join("\r\n")
                ),
                2,
            ),
        ];
        for (text, row) in cases {
            let p = write(dir.path(), "obd.csv", &text);
            let err = import(&[p], &ImportOptions::new("x"))
                .unwrap_err()
                .to_string();
            assert_eq!(
                err,
                format!("obd.csv: row {row}: 0 fields, the header has 10 (short row)"),
                "{text:?}"
            );
        }
        let p = write(dir.path(), "obd.csv", &format!("\n{text}"));
        assert!(matches!(
            import(&[p], &ImportOptions::new("x")),
            Err(ImportError::NoHeader { .. })
        ));
    }
}
