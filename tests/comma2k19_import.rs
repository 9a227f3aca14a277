//! The comma2k19 importer on the first ten seconds of the real segment
//! (`tests/data/comma2k19/segment-first10s`, cut by `scripts/trim-comma2k19`): the CAN
//! channels decoded through the DBC agree with comma's own decoding, the fixes are
//! stamped at their epoch, the phone's mount comes out forward-right-down.

use std::path::{Path, PathBuf};

use driftless::drive::can::Database;
use driftless::drive::comma2k19::{self, ImportOptions, RawCan, TOYOTA_RAV4_2018};
use driftless::drive::npy;
use driftless::units::KMH_TO_MPS;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/comma2k19")
}

fn segment() -> PathBuf {
    data().join("segment-first10s")
}

fn dbc() -> Database {
    Database::load(&data().join("dbc").join(TOYOTA_RAV4_2018.dbc_file)).expect("the DBC")
}

/// comma's decoded channel `name`: times and values (`cols` per row).
fn comma(name: &str, cols: usize) -> (Vec<f64>, Vec<f64>) {
    let dir = segment().join("processed_log/CAN").join(name);
    (
        npy::f64_rows(&dir.join("t"), 0).expect("t"),
        npy::f64_rows(&dir.join("value"), cols).expect("value"),
    )
}

#[test]
fn the_dbc_and_its_imports_are_read() {
    let db = dbc();
    // toyota_new_mc_pt.dbc defines 3 messages and imports the 49 + 5 of the others
    assert_eq!(db.files.len(), 3, "{:?}", db.files);
    assert_eq!(db.len(), 57);
    assert!(db.signal("KINEMATICS", "YAW_RATE").is_ok());
    assert!(db.signal("BRAKE_MODULE", "BRAKE_PRESSURE").is_ok());
    let e = db.signal("KINEMATICS", "NO_SUCH").unwrap_err().to_string();
    assert!(e.contains("NO_SUCH"), "{e}");
}

#[test]
fn wheel_speeds_and_steering_agree_exactly_with_commas_decoding() {
    let db = dbc();
    let can = RawCan::load(&segment()).expect("raw CAN");
    let (t, ws) = comma("wheel_speed", 4);
    assert!(t.len() > 800, "ten seconds of 83 Hz frames");
    for (k, wheel) in ["FL", "FR", "RL", "RR"].iter().enumerate() {
        let ours = comma2k19::decode(
            &db,
            &can,
            "WHEEL_SPEEDS",
            &[&format!("WHEEL_SPEED_{wheel}")],
        )
        .expect("decoded");
        assert_eq!(ours.len(), t.len());
        for (i, (ti, v)) in ours.iter().enumerate() {
            assert_eq!(*ti, t[i], "the same frames");
            assert_eq!(
                v * KMH_TO_MPS,
                ws[4 * i + k],
                "wheel {wheel} frame {i}: bit for bit"
            );
        }
    }
    let (t, steer) = comma("steering_angle", 0);
    let ours = comma2k19::decode(
        &db,
        &can,
        "STEER_ANGLE_SENSOR",
        &["STEER_ANGLE", "STEER_FRACTION"],
    )
    .expect("decoded");
    assert_eq!(ours.len(), t.len());
    for (i, (ti, v)) in ours.iter().enumerate() {
        assert_eq!((*ti, *v), (t[i], steer[i]), "steering frame {i}");
    }
    // comma's `speed` is the mean of the four wheel speeds (not the SPEED message); no
    // order of the four-term sum reproduces its last bits, so it agrees within the sum's
    // own rounding: 3 additions and a division, 2 ulp of the result
    let (t, speed) = comma("speed", 1);
    let wheels: Vec<Vec<(f64, f64)>> = ["FL", "FR", "RL", "RR"]
        .iter()
        .map(|w| {
            comma2k19::decode(&db, &can, "WHEEL_SPEEDS", &[&format!("WHEEL_SPEED_{w}")])
                .expect("decoded")
        })
        .collect();
    for i in 0..t.len() {
        let mean = wheels.iter().map(|w| w[i].1 * KMH_TO_MPS).sum::<f64>() / 4.0;
        let ulp = f64::EPSILON * speed[i].abs();
        assert!(
            (mean - speed[i]).abs() <= 2.0 * ulp,
            "speed frame {i}: {mean} vs {}",
            speed[i]
        );
    }
}

#[test]
fn the_import_stamps_fixes_at_their_epoch_and_finds_the_phone_mount() {
    let opts = ImportOptions::new("first10s", data().join("dbc"));
    let (drive, found) = comma2k19::import(&segment(), &opts).expect("import");
    let imu = drive.imu.as_ref().expect("imu");
    let osd = drive.onboard.as_ref().expect("osd");
    let gnss = drive.gnss.as_ref().expect("gnss");
    assert!(imu.len() > 1000 && osd.len() > 800 && gnss.len() > 90);
    // u-blox fixes are logged 55 to 115 ms after their epoch in this segment
    assert!(
        (0.05..0.12).contains(&found.gnss_latency_s),
        "latency {}",
        found.gnss_latency_s
    );
    // the phone lies forward-right-down: roll about 180 deg, pitch and yaw a few deg
    let [roll, pitch, yaw] = found.mount.rpy.map(f64::to_degrees);
    assert!(roll.abs() > 170.0, "roll {roll}");
    assert!(
        pitch.abs() < 10.0 && yaw.abs() < 10.0,
        "pitch {pitch} yaw {yaw}"
    );
    // the onboard rows carry comma's wheel speeds (m/s), the steering angle in rad
    let (t, ws) = comma("wheel_speed", 4);
    let t0 = drive.meta.source.details["time_origin_boot_s"]
        .as_f64()
        .expect("t0");
    let first = osd[0];
    let i = t
        .iter()
        .position(|ti| ti - t0 == first.t)
        .expect("the same frame");
    assert_eq!(first.wheel_speed_fl, ws[4 * i]);
    assert_eq!(first.wheel_speed_rr, ws[4 * i + 3]);
    // the lateral acceleration is turned to ISO 8855 (positive to the left)
    assert!(drive.meta.source.details["notes"].is_array());
    assert_eq!(drive.meta.imu_grade.as_str(), "consumer");
}

#[test]
fn a_dbc_folder_without_a_known_car_is_refused_by_name() {
    let dir = tempfile::tempdir().expect("tmp");
    let opts = ImportOptions::new("x", dir.path());
    let e = comma2k19::import(&segment(), &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("toyota_new_mc_pt.dbc"), "{e}");
    let opts = ImportOptions::new("x", data().join("dbc"));
    let e = comma2k19::import(dir.path(), &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a comma2k19 segment"), "{e}");
}

/// A copy of `from` (a folder tree) under `to`.
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for entry in std::fs::read_dir(from).expect("read_dir") {
        let entry = entry.expect("entry");
        let target = to.join(entry.file_name());
        if entry.file_type().expect("type").is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).expect("copy");
        }
    }
}

/// A `.npy` of float64 rows of `cols` columns.
fn write_rows(path: &Path, values: &[f64], cols: usize) {
    let header = format!(
        "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, {cols}), }}",
        values.len() / cols
    );
    let mut h = header.into_bytes();
    while !(10 + h.len() + 1).is_multiple_of(64) {
        h.push(b' ');
    }
    h.push(b'\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend(u16::try_from(h.len()).expect("short header").to_le_bytes());
    out.extend(h);
    for v in values {
        out.extend(v.to_le_bytes());
    }
    std::fs::write(path, out).expect("write");
}

#[test]
fn a_reference_pose_that_is_not_one_is_refused_by_row() {
    let dir = tempfile::tempdir().expect("tmp");
    let seg = dir.path().join("segment");
    copy_tree(&segment(), &seg);
    let path = seg.join("global_pose/frame_orientations");
    let mut q = npy::f64_rows(&path, 4).expect("orientations");
    // a zero quaternion (and, below, a NaN): nalgebra's rotation of it never converged
    q[4..8].fill(0.0);
    write_rows(&path, &q, 4);
    let opts = ImportOptions::new("x", data().join("dbc"));
    let e = comma2k19::import(&seg, &opts).unwrap_err().to_string();
    assert!(e.contains("global_pose: row 1"), "{e}");
    q[4..8].copy_from_slice(&[f64::NAN, 0.0, 0.0, 1.0]);
    write_rows(&path, &q, 4);
    let e = comma2k19::import(&seg, &opts).unwrap_err().to_string();
    assert!(e.contains("global_pose: row 1"), "{e}");
}
