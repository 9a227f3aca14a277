//! The `driftless` binary: `drive import revsted`, `drive inspect` and `replay`
//! exit codes and messages.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_driftless"))
}

fn sample(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/revsted")
        .join(name)
}

fn run(cmd: &mut Command) -> (Output, String, String) {
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    (out, stdout, stderr)
}

fn import_samples(out: &Path) {
    let (o, stdout, stderr) = run(bin()
        .args(["drive", "import", "revsted"])
        .arg(sample("OBD_Sample.csv"))
        .arg(sample("ADMA_data_sample.csv"))
        .arg("--out")
        .arg(out)
        .args(["--correvit-lever-arm", "-1.9,0,-0.1", "--wheelbase", "2.8"]));
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("truth.csv (100 Hz)"), "{stdout}");
}

#[test]
fn import_then_inspect() {
    let dir = tempfile::tempdir().unwrap();
    let drive = dir.path().join("revsted-sample");
    import_samples(&drive);

    let (o, stdout, stderr) = run(bin().args(["drive", "inspect"]).arg(&drive));
    assert!(o.status.success(), "{stderr}");
    for needle in [
        "revsted-sample (import)",
        "imu.csv",
        "osd.csv",
        "gnss.csv",
        "correvit.csv",
        "truth.csv",
        "distance",
    ] {
        assert!(stdout.contains(needle), "{needle:?} not in\n{stdout}");
    }

    let (o, stdout, _) = run(bin().args(["drive", "inspect", "--json"]).arg(&drive));
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["name"], "revsted-sample");
    assert_eq!(v["files"].as_array().unwrap().len(), 5);

    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(drive.join("drive.json")).unwrap()).unwrap();
    assert_eq!(meta["vehicle"]["wheelbase_m"], 2.8);
    assert_eq!(
        meta["mounts"]["correvit"]["position_m"],
        serde_json::json!([-1.9, 0.0, -0.1])
    );

    // Importing again into the same folder needs --force.
    let (o, _, stderr) = run(bin()
        .args(["drive", "import", "revsted"])
        .arg(sample("OBD_Sample.csv"))
        .arg("--out")
        .arg(&drive));
    assert!(!o.status.success());
    assert!(stderr.contains("is not empty"), "{stderr}");
    let (o, _, stderr) = run(bin()
        .args(["drive", "import", "revsted", "--force"])
        .arg(sample("OBD_Sample.csv"))
        .arg("--out")
        .arg(&drive));
    assert!(o.status.success(), "{stderr}");
    assert!(!drive.join("imu.csv").exists(), "stale files are removed");
    let (o, _, stderr) = run(bin().args(["drive", "inspect"]).arg(&drive));
    assert!(o.status.success(), "{stderr}");
}

#[test]
fn inspect_corrupted_drive_fails_naming_file_row_column() {
    let dir = tempfile::tempdir().unwrap();
    let drive = dir.path().join("d");
    import_samples(&drive);
    let imu = drive.join("imu.csv");
    let text = std::fs::read_to_string(&imu).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    // Data row 5 is line index 5 (the header is row 0); column ay is field 2.
    let mut fields: Vec<String> = lines[5].split(',').map(str::to_owned).collect();
    fields[2] = "n/a".into();
    lines[5] = fields.join(",");
    std::fs::write(&imu, lines.join("\n") + "\n").unwrap();

    let (o, stdout, stderr) = run(bin().args(["drive", "inspect"]).arg(&drive));
    assert!(!o.status.success(), "{stdout}");
    assert!(stdout.is_empty());
    assert!(
        stderr.contains("imu.csv: row 5, column `ay`: non-numeric value \"n/a\""),
        "{stderr}"
    );

    // A unit mismatch in drive.json names drive.json, the file and the column.
    std::fs::write(&imu, text).unwrap();
    let meta_path = drive.join("drive.json");
    let meta = std::fs::read_to_string(&meta_path).unwrap();
    std::fs::write(
        &meta_path,
        meta.replacen("\"ax\": \"m/s^2\"", "\"ax\": \"g\"", 1),
    )
    .unwrap();
    let (o, _, stderr) = run(bin().args(["drive", "inspect"]).arg(&drive));
    assert!(!o.status.success());
    assert!(
        stderr.contains("drive.json: units of imu.csv: column `ax` has unit \"g\""),
        "{stderr}"
    );
}

#[test]
fn import_errors_exit_non_zero() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "foo,bar\n1,2\n").unwrap();
    let (o, _, stderr) = run(bin()
        .args(["drive", "import", "revsted"])
        .arg(&bad)
        .arg("--out")
        .arg(dir.path().join("out")));
    assert!(!o.status.success());
    assert!(
        stderr.contains("bad.csv: none of the ReV-StED columns"),
        "{stderr}"
    );

    let (o, _, stderr) = run(bin()
        .args(["drive", "inspect"])
        .arg(dir.path().join("missing")));
    assert!(!o.status.success());
    assert!(stderr.contains("drive.json"), "{stderr}");
}

#[test]
fn a_replay_with_nothing_to_stream_is_an_error_before_any_connection() {
    let drive = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives/sim-s21-000");
    // --seconds counts from the drive's start, so this window is empty; nothing listens
    // on the port, and the error must come first
    let (o, _, stderr) = run(bin()
        .args(["replay", "--server", "http://127.0.0.1:9", "--drive"])
        .arg(&drive)
        .args(["--from", "55", "--seconds", "50"]));
    assert!(!o.status.success());
    assert!(
        stderr.contains("nothing to stream") && stderr.contains("--from 55 s to --seconds 50 s"),
        "{stderr}"
    );
}

#[test]
fn a_replays_flags_out_of_range_are_refused_by_name_not_by_a_panic() {
    let drive = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives/sim-s21-000");
    for (flag, value) in [
        ("--batch-ms", "0.0001"),
        ("--speed", "1e-300"),
        ("--speed", "NaN"),
        ("--reconnect-timeout-s", "-1"),
        ("--stagger-s", "1e300"),
        ("--seconds", "NaN"),
        ("--resend-buffer-s", "-5"),
    ] {
        let (o, _, stderr) = run(bin()
            .args(["replay", "--server", "http://127.0.0.1:9", "--drive"])
            .arg(&drive)
            .arg(format!("{flag}={value}")));
        assert!(!o.status.success(), "{flag} {value}");
        assert!(
            stderr.contains(flag) && !stderr.contains("panicked"),
            "{flag} {value}: {stderr}"
        );
    }
}

// ---- Every flag of `driftless drive import revsted`, and its effect. ----

use driftless::drive::Drive;
use serde_json::{Value, json};

/// Runs `driftless drive import revsted FILES --out OUT ARGS`.
fn import_cmd(files: &[PathBuf], out: &Path, args: &[&str]) -> (Output, String, String) {
    run(bin()
        .args(["drive", "import", "revsted"])
        .args(files)
        .arg("--out")
        .arg(out)
        .args(args))
}

/// Imports and loads the drive (the import must succeed).
fn import_ok(files: &[PathBuf], out: &Path, args: &[&str]) -> (Drive, Value, String) {
    let (o, stdout, stderr) = import_cmd(files, out, args);
    assert!(o.status.success(), "{args:?}\n{stdout}\n{stderr}");
    let drive = Drive::load(out).unwrap_or_else(|e| panic!("{args:?}: {e}"));
    (drive, read_meta(out), stderr)
}

fn read_meta(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("drive.json")).unwrap()).unwrap()
}

fn defaults(meta: &Value) -> Vec<String> {
    meta["source"]["defaults"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_owned())
        .collect()
}

fn adma() -> Vec<PathBuf> {
    vec![sample("ADMA_data_sample.csv")]
}

fn obd() -> Vec<PathBuf> {
    vec![sample("OBD_Sample.csv")]
}

#[test]
fn name_vehicle_and_grade_flags_reach_drive_json() {
    let dir = tempfile::tempdir().unwrap();
    let both = [sample("OBD_Sample.csv"), sample("ADMA_data_sample.csv")];

    // Without the flags: the documented defaults, each listed as a default.
    let (_, meta, _) = import_ok(&both, &dir.path().join("plain"), &[]);
    assert_eq!(meta["name"], "plain", "name from the --out folder");
    assert_eq!(meta["imu_grade"], "navigation");
    assert_eq!(
        meta["vehicle"],
        json!({"wheelbase_m": 2.7, "track_front_m": 1.55, "track_rear_m": 1.55, "cog_to_front_axle_m": 1.215})
    );
    let d = defaults(&meta);
    for key in [
        "vehicle.wheelbase_m",
        "vehicle.track_front_m",
        "vehicle.track_rear_m",
        "vehicle.cog_to_front_axle_m",
        "mounts.imu.position_m",
        "mounts.correvit.position_m",
        "mounts.gnss_antenna.position_m",
    ] {
        assert!(d.contains(&key.to_owned()), "{key} not in {d:?}");
    }

    let (drive, meta, _) = import_ok(
        &both,
        &dir.path().join("flags"),
        &[
            "--name",
            "my-drive",
            "--wheelbase",
            "2.9",
            "--track-front",
            "1.61",
            "--track-rear",
            "1.58",
            "--cog-to-front-axle",
            "1.3",
            "--steering-ratio",
            "15.2",
            "--mass",
            "1650",
            "--wheel-radius",
            "0.33",
            "--imu-grade",
            "mems",
            "--imu-lever-arm",
            "0.5,-0.1,0.2",
            "--correvit-lever-arm",
            "-1.9,0,-0.1",
            "--antenna-lever-arm",
            "-0.3,0,1.05",
        ],
    );
    assert_eq!(drive.meta.name, "my-drive");
    assert_eq!(meta["name"], "my-drive");
    assert_eq!(meta["imu_grade"], "mems");
    assert_eq!(
        meta["vehicle"],
        json!({
            "wheelbase_m": 2.9, "track_front_m": 1.61, "track_rear_m": 1.58,
            "cog_to_front_axle_m": 1.3, "steering_ratio": 15.2, "mass_kg": 1650.0,
            "wheel_radius_m": 0.33
        })
    );
    assert_eq!(meta["mounts"]["imu"]["position_m"], json!([0.5, -0.1, 0.2]));
    assert_eq!(
        meta["mounts"]["correvit"]["position_m"],
        json!([-1.9, 0.0, -0.1])
    );
    assert_eq!(
        meta["mounts"]["gnss_antenna"]["position_m"],
        json!([-0.3, 0.0, 1.05])
    );
    let d = defaults(&meta);
    assert!(
        d.iter()
            .all(|k| k.starts_with("mounts.") && k.ends_with(".rpy_rad")),
        "only the mounting rotations are defaults: {d:?}"
    );

    // A bad value is refused by the parser.
    let (o, _, stderr) = import_cmd(&obd(), &dir.path().join("bad"), &["--wheelbase", "0"]);
    assert!(!o.status.success());
    assert!(stderr.contains("--wheelbase"), "{stderr}");
    let (o, _, stderr) = import_cmd(&obd(), &dir.path().join("bad"), &["--imu-grade", "phone"]);
    assert!(!o.status.success());
    assert!(stderr.contains("unknown IMU grade"), "{stderr}");
}

/// The yaw rate (rad/s) of the IMU row at each truth row (same times in the
/// ADMA sample): close to `rate_hor_z`, which the importer uses.
fn gyro_z(d: &Drive) -> Vec<f64> {
    let imu = d.imu.as_ref().unwrap();
    let truth = d.truth.as_ref().unwrap();
    assert_eq!(imu.len(), truth.len());
    imu.iter()
        .zip(truth)
        .map(|(i, t)| {
            assert_eq!(i.t, t.t);
            i.gyro.z
        })
        .collect()
}

#[test]
fn imu_lever_arm_moves_truth_position_and_velocity_to_the_cog() {
    let dir = tempfile::tempdir().unwrap();
    let (plain, _, _) = import_ok(&adma(), &dir.path().join("plain"), &[]);
    let (armed, meta, _) = import_ok(
        &adma(),
        &dir.path().join("armed"),
        &["--imu-lever-arm", "1.5,0.4,-0.2"],
    );
    assert_eq!(meta["mounts"]["imu"]["position_m"], json!([1.5, 0.4, -0.2]));
    let r = nalgebra::Vector3::new(1.5, 0.4, -0.2);
    let w = gyro_z(&plain);
    let (a, b) = (plain.truth.as_ref().unwrap(), armed.truth.as_ref().unwrap());
    let mut max_dvy: f64 = 0.0;
    for ((p, q), w) in a.iter().zip(b).zip(&w) {
        assert_eq!(p.orientation, q.orientation);
        // CoG = ADMA point - R r.
        let shift = p.position - q.position;
        assert!((shift - q.orientation * r).norm() < 1e-6, "{shift}");
        // v_cog = v - w x r (planar, roll and pitch below 1 deg).
        let dv = q.velocity_h - p.velocity_h;
        assert!((dv.x - w * r.y).abs() < 2e-3, "{dv} at w = {w}");
        assert!((dv.y + w * r.x).abs() < 2e-3, "{dv} at w = {w}");
        max_dvy = max_dvy.max(dv.y.abs());
        // The ENU velocity is the same horizontal-frame velocity rotated.
        assert!(((q.velocity - p.velocity).xy().norm() - dv.norm()).abs() < 1e-9);
    }
    assert!(max_dvy > 0.01, "the yaw rate must show: {max_dvy}");
    // IMU and GNSS are not moved.
    assert!(plain.imu == armed.imu);
    assert!(plain.gnss == armed.gnss);
}

#[test]
fn correvit_and_antenna_lever_arms() {
    let dir = tempfile::tempdir().unwrap();
    let (plain, _, _) = import_ok(&adma(), &dir.path().join("plain"), &[]);
    let (armed, meta, _) = import_ok(
        &adma(),
        &dir.path().join("armed"),
        &[
            "--correvit-lever-arm",
            "-1.9,0.5,-0.1",
            "--antenna-lever-arm",
            "-0.3,0.1,1.05",
        ],
    );
    assert_eq!(
        meta["mounts"]["correvit"]["position_m"],
        json!([-1.9, 0.5, -0.1])
    );
    assert_eq!(
        meta["mounts"]["gnss_antenna"]["position_m"],
        json!([-0.3, 0.1, 1.05])
    );
    let w = gyro_z(&plain);
    let (a, b) = (
        plain.external_velocity.as_ref().unwrap(),
        armed.external_velocity.as_ref().unwrap(),
    );
    let mut max_dvy: f64 = 0.0;
    for ((p, q), w) in a.iter().zip(b).zip(&w) {
        // The sample's raw vy is 0: vy is the lever-arm term -w x r alone.
        assert_eq!(p.velocity.y, 0.0);
        let dv = q.velocity - p.velocity;
        // v_cog = v_poi - w x r: dvx = w r_y, dvy = -w r_x, with the
        // importer's w (rate_hor_z) close to the IMU's raw yaw rate.
        let w_used = dv.y / 1.9;
        assert!((dv.x - 0.5 * w_used).abs() < 1e-12, "{dv}");
        assert!((w_used - w).abs() < 5e-3, "{dv} at w = {w}");
        max_dvy = max_dvy.max(dv.y.abs());
    }
    assert!(max_dvy > 0.01, "{max_dvy}");
    // gnss.csv is the antenna's position: the antenna lever arm is only
    // recorded, nothing is moved.
    assert!(plain.gnss == armed.gnss);
    assert!(plain.truth == armed.truth);
}

#[test]
fn wrong_yaw_convention_fails_the_heading_check_unless_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cw");
    let (o, stdout, stderr) = import_cmd(&adma(), &out, &["--yaw-convention", "cw-from-north"]);
    assert!(!o.status.success(), "{stdout}");
    // The CheckFailed message: check, evidence, what to do.
    assert!(
        stderr.contains(
            "error: ReV-StED import failed: convention check truth.heading failed: median |course(position track) - course(velocity)| = "
        ),
        "{stderr}"
    );
    assert!(
        stderr.contains(
            " samples; ins_yaw may follow the other convention: try --yaw-convention cw-from-north (or ccw-from-north); --skip-checks imports anyway"
        ),
        "{stderr}"
    );
    let residual: f64 = stderr
        .split("= ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{stderr}"));
    assert!(residual > 100.0, "{residual}");
    assert!(!out.exists(), "nothing written");

    // --skip-checks imports, warns and records the failure.
    let (drive, meta, stderr) = import_ok(
        &adma(),
        &out,
        &["--yaw-convention", "cw-from-north", "--skip-checks"],
    );
    assert!(
        stderr.contains("convention check truth.heading failed")
            && stderr.contains("imported anyway: --skip-checks"),
        "{stderr}"
    );
    assert_eq!(meta["source"]["conventions"]["ins_yaw"], "cw-from-north");
    let heading = meta["source"]["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "truth.heading")
        .unwrap();
    assert_eq!(heading["status"], "fail");
    // The two conventions give different orientations.
    let (right, _, _) = import_ok(&adma(), &dir.path().join("ccw"), &[]);
    let (a, b) = (
        drive.truth.as_ref().unwrap()[0],
        right.truth.as_ref().unwrap()[0],
    );
    assert!(a.orientation.angle_to(&b.orientation) > 1.0);
    let meta = read_meta(&dir.path().join("ccw"));
    assert_eq!(meta["source"]["conventions"]["ins_yaw"], "ccw-from-north");
}

#[test]
fn lat_acc_positive_flag() {
    let dir = tempfile::tempdir().unwrap();
    // Default (right): LatAcc_obd -0.675 is negated to ISO 8855.
    let (d, meta, _) = import_ok(&obd(), &dir.path().join("right"), &[]);
    assert_eq!(d.onboard.as_ref().unwrap()[0].lateral_acceleration, 0.675);
    assert_eq!(
        meta["source"]["conventions"]["LatAcc_obd_positive"],
        "right"
    );
    let (d, _, _) = import_ok(
        &obd(),
        &dir.path().join("right2"),
        &["--lat-acc-positive", "right"],
    );
    assert_eq!(d.onboard.as_ref().unwrap()[0].lateral_acceleration, 0.675);

    // left keeps the sign, which contradicts the sample's physics: the
    // sign check fails the import ...
    let out = dir.path().join("left");
    let (o, _, stderr) = import_cmd(&obd(), &out, &["--lat-acc-positive", "left"]);
    assert!(!o.status.success());
    assert!(
        stderr.contains("convention check osd.lateral_acceleration_sign failed: r(")
            && stderr.contains("LatAcc_obd may be positive to the other side: try --lat-acc-positive left (or right)"),
        "{stderr}"
    );
    // ... unless skipped.
    let (d, meta, stderr) = import_ok(
        &obd(),
        &out,
        &["--lat-acc-positive", "left", "--skip-checks"],
    );
    assert!(
        stderr.contains("imported anyway: --skip-checks"),
        "{stderr}"
    );
    assert_eq!(d.onboard.as_ref().unwrap()[0].lateral_acceleration, -0.675);
    assert_eq!(meta["source"]["conventions"]["LatAcc_obd_positive"], "left");
}

/// A merged-layout file with GNSS fixes only (MSL heights, no undulation
/// column), after the ADMA sample in time.
fn merged_gnss(dir: &Path) -> PathBuf {
    let mut text = "INS_time_sec,gnss_lat_abs,gnss_long_abs,gnss_height,gnss_stddev_lat,gnss_stddev_long,gnss_stddev_height\n".to_owned();
    for i in 0..20 {
        text += &format!(
            "{},{},11.4724553,400.5,0.01,0.01,0.02\n",
            1_716_991_000.0 + 0.05 * i as f64,
            48.7841814 + 1e-6 * i as f64
        );
    }
    let path = dir.join("merged_gnss.csv");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn geoid_undulation_flag_and_alt_ref() {
    let dir = tempfile::tempdir().unwrap();
    let merged = vec![merged_gnss(dir.path())];
    // No undulation known: heights stay MSL and origin.alt_ref says so.
    let (d, meta, _) = import_ok(&merged, &dir.path().join("msl"), &[]);
    assert_eq!(meta["origin"]["alt_m"], 400.5);
    assert_eq!(meta["origin"]["alt_ref"], "msl");
    assert_eq!(d.meta.origin.unwrap().alt_m, 400.5);
    // --geoid-undulation makes them ellipsoidal: no alt_ref.
    let (_, meta, _) = import_ok(
        &merged,
        &dir.path().join("ell"),
        &["--geoid-undulation", "46.25"],
    );
    assert_eq!(meta["origin"]["alt_m"], 446.75);
    assert!(
        meta["origin"].get("alt_ref").is_none(),
        "{}",
        meta["origin"]
    );
    let (_, meta, _) = import_ok(
        &merged,
        &dir.path().join("neg"),
        &["--geoid-undulation", "-10.5"],
    );
    assert_eq!(meta["origin"]["alt_m"], 390.0);
    // The ROS-bag export's own undulation column: ellipsoidal, no alt_ref.
    let (_, meta, _) = import_ok(&adma(), &dir.path().join("bag"), &[]);
    assert!(
        meta["origin"].get("alt_ref").is_none(),
        "{}",
        meta["origin"]
    );

    // Mixing the two without --geoid-undulation is an error naming both.
    let mixed = [sample("ADMA_data_sample.csv"), merged[0].clone()];
    let out = dir.path().join("mixed");
    let (o, _, stderr) = import_cmd(&mixed, &out, &[]);
    assert!(!o.status.success());
    assert!(
        stderr.contains("heights: ADMA_data_sample.csv give(s) a geoid undulation")
            && stderr.contains("merged_gnss.csv do(es) not (MSL heights)"),
        "{stderr}"
    );
    assert!(!out.exists());
    // With it, both are ellipsoidal.
    let (d, meta, _) = import_ok(&mixed, &out, &["--geoid-undulation", "46.3"]);
    assert!(meta["origin"].get("alt_ref").is_none());
    let gnss = d.gnss.as_ref().unwrap();
    assert_eq!(gnss.len(), 201 + 20);
    // The merged fixes at 400.5 + 46.3 against the origin at 373.03 + 46.3.
    assert!(
        (gnss[201].position.z - 27.47).abs() < 0.01,
        "{}",
        gnss[201].position
    );
}

#[test]
fn force_replaces_a_drive_and_a_failed_import_keeps_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d");
    import_ok(&adma(), &out, &[]);
    let before = std::fs::read(out.join("drive.json")).unwrap();

    // Without --force: refused, nothing touched.
    let (o, _, stderr) = import_cmd(&obd(), &out, &[]);
    assert!(!o.status.success());
    assert!(
        stderr.contains("is not empty (use --force to overwrite)"),
        "{stderr}"
    );
    assert_eq!(std::fs::read(out.join("drive.json")).unwrap(), before);

    // A failing import under --force leaves the old drive as it was.
    let (o, _, _) = import_cmd(
        &adma(),
        &out,
        &["--force", "--yaw-convention", "cw-from-north"],
    );
    assert!(!o.status.success());
    assert_eq!(std::fs::read(out.join("drive.json")).unwrap(), before);
    assert!(Drive::load(&out).unwrap().truth.is_some());

    // With --force: the folder is replaced as a whole.
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let (d, _, _) = import_ok(&obd(), &out, &["--force"]);
    assert_eq!(d.present(), vec![driftless::drive::FileKind::Onboard]);
    for stale in [
        "imu.csv",
        "gnss.csv",
        "correvit.csv",
        "truth.csv",
        "notes.txt",
    ] {
        assert!(!out.join(stale).exists(), "{stale}");
    }
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, vec![std::ffi::OsString::from("d")], "no temporaries");
}

#[test]
fn skip_checks_alone_changes_nothing_when_checks_pass() {
    let dir = tempfile::tempdir().unwrap();
    let (a, _, _) = import_ok(&adma(), &dir.path().join("a"), &[]);
    let (b, _, stderr) = import_ok(&adma(), &dir.path().join("b"), &["--skip-checks"]);
    assert!(!stderr.contains("imported anyway"), "{stderr}");
    assert!(a.truth == b.truth && a.imu == b.imu);
}

#[cfg(unix)]
#[test]
fn secret_keys_are_the_owners_alone_even_over_a_file_that_was_there() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().expect("tmp");
    let signing = dir.path().join("token-signing.pem");
    std::fs::write(&signing, "old").expect("write");
    std::fs::set_permissions(&signing, std::fs::Permissions::from_mode(0o644)).expect("chmod");
    let (o, _, stderr) = run(bin().args(["keys", "token", "--out"]).arg(dir.path()));
    assert!(o.status.success(), "{stderr}");
    let mode = |p: &Path| std::fs::metadata(p).expect("metadata").permissions().mode() & 0o777;
    assert_eq!(mode(&signing), 0o600);
    assert_ne!(std::fs::read_to_string(&signing).expect("read"), "old");
    let tls = dir.path().join("tls");
    let (o, _, stderr) = run(bin().args(["keys", "tls", "--out"]).arg(&tls));
    assert!(o.status.success(), "{stderr}");
    assert_eq!(mode(&tls.join("server-key.pem")), 0o600);
}
