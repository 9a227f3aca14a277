//! Imports the public ReV-StED samples, loads the result with the strict
//! reader and checks converted values against numbers computed by hand from
//! the first rows of the CSV files.

use std::path::{Path, PathBuf};

use driftless::drive::inspect::Summary;
use driftless::drive::revsted::{ImportOptions, import};
use driftless::drive::{Drive, FileKind};

fn sample(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/revsted")
        .join(name)
}

/// Imports, writes to a temporary folder and loads back with `Drive::load`.
fn import_and_load(files: &[&str]) -> (tempfile::TempDir, Drive) {
    let files: Vec<PathBuf> = files.iter().map(|f| sample(f)).collect();
    let drive = import(&files, &ImportOptions::new("revsted-test")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    drive.write(dir.path()).unwrap();
    let loaded = Drive::load(dir.path()).unwrap();
    // (Not assert_eq: the Debug output of a whole drive is megabytes.)
    assert!(
        loaded.meta == drive.meta,
        "drive.json round trip: {:?} != {:?}",
        loaded.meta,
        drive.meta
    );
    assert!(loaded == drive, "CSV write/load round trip differs");
    (dir, loaded)
}

fn close(a: f64, b: f64, tol: f64) {
    assert!((a - b).abs() <= tol, "{a} != {b} (tolerance {tol})");
}

const G: f64 = 9.80665;
const D2R: f64 = std::f64::consts::PI / 180.0;

#[test]
fn obd_sample() {
    let (_dir, d) = import_and_load(&["OBD_Sample.csv"]);
    assert_eq!(d.present(), vec![FileKind::Onboard]);
    let osd = d.onboard.as_ref().unwrap();
    assert_eq!(osd.len(), 999);
    // 1716990839.85,-0.675,1.909,20.875,54.863,19.950,19.550,19.650,19.450,6.400,...
    let s = osd[0];
    assert_eq!(s.t, 1716990839.85);
    close(s.speedometer, 5.798611, 1e-6);
    close(s.speedometer, 20.875 / 3.6, 1e-12);
    close(s.steering_wheel_angle, 54.863 * D2R, 1e-12);
    close(s.steering_wheel_angle, 0.957540, 1e-6);
    close(s.yaw_rate, 6.4 * D2R, 1e-12);
    // LatAcc_obd is positive to the right: negated to ISO 8855.
    assert_eq!(s.lateral_acceleration, 0.675);
    assert_eq!(s.brake_pressure, 1909.0);
    close(s.wheel_speed_fl, 19.550 / 3.6, 1e-12);
    close(s.wheel_speed_fr, 19.950 / 3.6, 1e-12);
    close(s.wheel_speed_rl, 19.450 / 3.6, 1e-12);
    close(s.wheel_speed_rr, 19.650 / 3.6, 1e-12);
    assert_eq!(d.meta.rates_hz["osd"], 50.0);
    assert_eq!(d.meta.source.details["file"], "OBD_Sample.csv");
    assert!(d.meta.origin.is_none());
    assert!(d.meta.mounts.imu.is_none());
}

#[test]
fn adma_sample() {
    let (_dir, d) = import_and_load(&["ADMA_data_sample.csv"]);
    assert_eq!(
        d.present(),
        vec![
            FileKind::Imu,
            FileKind::Gnss,
            FileKind::ExternalVelocity,
            FileKind::Truth
        ]
    );
    for stem in ["imu", "correvit", "truth"] {
        assert_eq!(d.meta.rates_hz[stem], 100.0, "{stem}");
    }
    assert_eq!(d.meta.rates_hz["gnss"], 20.0);

    // Time: GPS week 2316, 309352410 ms -> 315964800 + 2316 * 604800 + 309352.41.
    let t0 = 1716990952.41;
    let imu = d.imu.as_ref().unwrap();
    assert_eq!(imu.len(), 999);
    let s = imu[0];
    assert_eq!(s.t, t0);
    // acc_body_hr 0.0128, -0.0064, 1.0107000000000002 g; rate_body_hr 0.5726, 0.1199, -0.8334 deg/s.
    close(s.accel.x, 0.0128 * G, 1e-12);
    close(s.accel.x, 0.125525, 1e-6);
    close(s.accel.y, -0.0064 * G, 1e-12);
    close(s.accel.z, 1.0107 * G, 1e-9);
    close(s.gyro.x, 0.5726 * D2R, 1e-12);
    close(s.gyro.y, 0.1199 * D2R, 1e-12);
    close(s.gyro.z, -0.8334 * D2R, 1e-12);
    close(imu[1].t - t0, 0.01, 1e-6);

    // GNSS: one row per fix (every 5th row), at the fix's own time; the
    // first fix is the ENU origin. sx = stddev_long, sy = stddev_lat.
    let gnss = d.gnss.as_ref().unwrap();
    assert_eq!(gnss.len(), 201);
    assert_eq!(gnss[0].t, 1716990952.35);
    assert_eq!(gnss[0].position.norm(), 0.0);
    assert_eq!(
        (gnss[0].sigma.x, gnss[0].sigma.y),
        (0.009000000000000001, 0.01)
    );
    close(gnss[0].sigma.z, 0.018, 1e-12);
    assert_eq!(gnss[1].t, 1716990952.4);
    // Second fix 48.7841783, 11.4724478, 373.02 m: an independent WGS84
    // implementation gives this ENU offset.
    close(gnss[1].position.x, -0.5511918199053533, 1e-6);
    close(gnss[1].position.y, -0.3447598784787963, 1e-6);
    close(gnss[1].position.z, -0.010000031122403108, 1e-6);
    let origin = d.meta.origin.unwrap();
    assert_eq!(
        (origin.lat_deg, origin.lon_deg),
        (48.784181399999994, 11.4724553)
    );
    // gnss_height (MSL) + undulation.
    close(origin.alt_m, 373.03 + 46.3, 1e-9);
    assert_eq!(origin.alt_ref, None, "ellipsoidal");

    // Correvit: ext_vel_x_corrected 12.77, ext_vel_y_corrected 0 (lever arm 0).
    let c = d.external_velocity.as_ref().unwrap()[0];
    assert_eq!((c.t, c.velocity.x, c.velocity.y), (t0, 12.77, 0.0));

    // Truth: ins_lat/long 48.7841787, 11.4724512, ins_height 372.13 m.
    let tr = d.truth.as_ref().unwrap()[0];
    assert_eq!(tr.t, t0);
    close(tr.position.x, -0.30131815065162154, 1e-6);
    close(tr.position.y, -0.30027470695212444, 1e-6);
    close(tr.position.z, -0.9, 1e-6);
    // ins_roll 0.32, ins_pitch 0.06, ins_yaw 123.15 deg (counter-clockwise
    // from north): ENU yaw 213.15 deg; q = Rz Ry Rx computed by hand.
    let q = tr.orientation.quaternion();
    close(q.w, -0.28526764031135976, 1e-9);
    close(q.i, -0.001298463284287116, 1e-9);
    close(q.j, 0.002527118943019507, 1e-9);
    close(q.k, 0.9584436869499093, 1e-9);
    // ins_vel_hor 13.0, -0.185, -0.015.
    assert_eq!((tr.velocity_h.x, tr.velocity_h.y), (13.0, -0.185));
    // ENU velocity Rz(yaw) v_h, and it agrees with the ADMA's own NED
    // velocity ins_vel_frame (N -6.955, E -10.985, D 0.015).
    close(tr.velocity.x, -10.985307907977923, 1e-9);
    close(tr.velocity.y, -6.9539366668756575, 1e-9);
    close(tr.velocity.z, -0.015, 1e-12);
    close(tr.velocity.x, -10.985, 0.01);
    close(tr.velocity.y, -6.955, 0.01);

    let notes = d.meta.source.details["notes"].to_string();
    assert!(
        notes.contains("ext_vel_y_corrected) is exactly 0"),
        "{notes}"
    );
}

#[test]
fn both_samples_give_every_file() {
    let (_dir, d) = import_and_load(&["OBD_Sample.csv", "ADMA_data_sample.csv"]);
    assert_eq!(d.present(), FileKind::ALL.to_vec());
    let s = Summary::of(&d);
    let failed: Vec<_> = s
        .checks
        .iter()
        .filter(|c| c.status != driftless::drive::checks::CheckStatus::Pass)
        .collect();
    assert!(failed.is_empty(), "{failed:?}");
    let speed = s.speed.unwrap();
    assert!(speed.min > 11.0 && speed.max < 13.1, "{speed:?}");
    // ~12 m/s for 10 s.
    let dist = s.truth_distance_m.unwrap();
    assert!((110.0..130.0).contains(&dist), "{dist}");
}

#[test]
fn merged_layout_with_every_file() {
    // A synthetic file in the 65-column layout's names, 2 s at 100 Hz,
    // driving north-east at 10 m/s (heading 45 deg, ins_yaw = -45 deg
    // counter-clockwise from north).
    let dir = tempfile::tempdir().unwrap();
    let header = "INS_time_sec,acc_body_hr_x,acc_body_hr_y,acc_body_hr_z,rate_body_hr_x,rate_body_hr_y,rate_body_hr_z,\
rate_hor_z,gnss_lat_abs,gnss_long_abs,gnss_height,gnss_stddev_lat,gnss_stddev_long,gnss_stddev_height,\
ins_lat_abs,ins_long_abs,ins_height,ins_roll,ins_pitch,ins_yaw,INS_velCOG_hor_x,INS_velCOG_hor_y,INS_velCOG_hor_z,\
LatAcc_obd,brake_pressure_obd,speedo_obd,SW_pos_obd,VelFR_obd,VelFL_obd,VelRR_obd,VelRL_obd,Yawrate_obd,\
Correvit_Vel_COG_x,Correvit_Vel_COG_y,gnss_sats_used";
    let mut text = format!("{header}\n");
    let (lat0, lon0) = (48.78_f64, 11.47_f64);
    let m_per_deg_lat = 111_200.0;
    let m_per_deg_lon = 111_320.0 * lat0.to_radians().cos();
    for i in 0..200 {
        let t = 1_700_000_000.0 + i as f64 * 0.01;
        let d = 10.0 * i as f64 * 0.01 / 2f64.sqrt();
        let (lat, lon) = (lat0 + d / m_per_deg_lat, lon0 + d / m_per_deg_lon);
        // GNSS at 20 Hz: the value is held for 5 rows.
        let k = i - i % 5;
        let dg = 10.0 * k as f64 * 0.01 / 2f64.sqrt();
        let (glat, glon) = (lat0 + dg / m_per_deg_lat, lon0 + dg / m_per_deg_lon);
        text += &format!(
            "{t},0.01,0,1,0,0,0,0,{glat},{glon},400,0.02,0.01,0.03,{lat},{lon},399,0,0,-45,10,0,0,\
0,0,36,0,36,36,36,36,0,9.9,0.1,12\n"
        );
    }
    let path = dir.path().join("merged.csv");
    std::fs::write(&path, text).unwrap();
    let mut opts = ImportOptions::new("merged");
    opts.geoid_undulation_m = Some(46.3);
    opts.vehicle.wheelbase_m = Some(2.9);
    let d = import(&[path], &opts).unwrap();
    assert_eq!(d.present(), FileKind::ALL.to_vec());
    assert_eq!(
        d.gnss.as_ref().unwrap().len(),
        40,
        "held GNSS values are one fix"
    );
    assert_eq!(d.meta.rates_hz["gnss"], 20.0);
    close(d.meta.origin.unwrap().alt_m, 446.3, 1e-9);
    assert_eq!(d.meta.origin.unwrap().alt_ref, None, "ellipsoidal");
    let tr = d.truth.as_ref().unwrap().last().copied().unwrap();
    // 10 m/s to the north-east.
    close(tr.velocity.x, 10.0 / 2f64.sqrt(), 1e-9);
    close(tr.velocity.y, 10.0 / 2f64.sqrt(), 1e-9);
    let osd = d.onboard.as_ref().unwrap()[0];
    assert_eq!((osd.speedometer, osd.wheel_speed_fl), (10.0, 10.0));
    let c = d.external_velocity.as_ref().unwrap()[0];
    assert_eq!((c.velocity.x, c.velocity.y), (9.9, 0.1));
    let out = tempfile::tempdir().unwrap();
    d.write(out.path()).unwrap();
    Drive::load(out.path()).unwrap();
}
