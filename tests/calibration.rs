//! Calibration from the data on simulated drives whose truth is known: the IMU's mount
//! (offline over a drive, and live in a session opened with `mount: auto`), the onboard
//! delay behind the IMU, and the GNSS reset of a session that refuses good fixes.

use std::path::Path;

use nalgebra::{Rotation3, Vector3};

use driftless::calibration::{DelayEstimator, MountEstimator};
use driftless::drive::Drive;
use driftless::eval::{LearnedOptions, open_spec};
use driftless::sensors::Sample;
use driftless::session::{Feed, FeedLimits, HEALTHY_AFTER, RESET_AFTER, Session};
use driftless::velocity::registry::SourceRegistry;

fn fixture(name: &str) -> Drive {
    Drive::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/drives")
            .join(name),
    )
    .expect("fixture drive")
}

/// The drive's true mount (sensor to vehicle).
fn mount_of(drive: &Drive) -> Rotation3<f64> {
    let rpy = drive
        .meta
        .mounts
        .imu
        .as_ref()
        .and_then(|m| m.rpy_rad)
        .expect("a mount");
    Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2])
}

/// The drive as an IMU turned by `extra` would have recorded it: every reading in the
/// new sensor frame, and the true mount that goes with it.
fn remounted(mut drive: Drive, extra: &Rotation3<f64>) -> (Drive, Rotation3<f64>) {
    let mount = mount_of(&drive) * extra;
    for s in drive.imu.as_mut().expect("imu") {
        s.accel = extra.inverse() * s.accel;
        s.gyro = extra.inverse() * s.gyro;
    }
    (drive, mount)
}

/// Random mounts from a fixed seed: a phone in any orientation (a full turn in yaw,
/// upside down or not) and a few degrees off.
fn mounts() -> Vec<Rotation3<f64>> {
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..3)
        .map(|k| {
            let flip = if k == 1 { std::f64::consts::PI } else { 0.0 };
            Rotation3::from_euler_angles(
                flip + (next() - 0.5) * 0.2,
                (next() - 0.5) * 0.2,
                (next() - 0.5) * 2.0 * std::f64::consts::PI,
            )
        })
        .collect()
}

const DEG: f64 = std::f64::consts::PI / 180.0;

#[test]
fn the_mount_of_a_drive_is_found_within_0_3_deg() {
    for name in ["sim-s21-000", "sim-s21-001"] {
        for extra in mounts() {
            let (drive, truth) = remounted(fixture(name), &extra);
            let heights: Vec<(f64, f64)> = drive
                .gnss
                .as_deref()
                .unwrap_or(&[])
                .iter()
                .map(|g| (g.t, g.position.z))
                .collect();
            let mut est = MountEstimator::new();
            est.run(
                drive.imu.as_deref().expect("imu"),
                drive.onboard.as_deref().expect("osd"),
                &heights,
            );
            let e = est.estimate().expect("an estimate");
            let err = (e.rotation * truth.inverse()).angle();
            eprintln!(
                "{name}: error {:.3} deg, sigma {:.3} {:.3} {:.3} deg",
                err / DEG,
                e.sigma[0] / DEG,
                e.sigma[1] / DEG,
                e.sigma[2] / DEG
            );
            assert!(err < 0.3 * DEG, "{name}: {:.3} deg off", err / DEG);
        }
    }
}

/// A session for the drive's vehicle with `method`, opened as the server opens one;
/// `auto_mount`: with `mount: auto` and a wrong mount given (it must not matter).
fn session(drive: &Drive, method: &str, auto_mount: bool) -> Session {
    let mut spec = open_spec(&drive.meta, "car", method);
    if auto_mount {
        spec.mount_auto = Some(true);
        spec.imu_rpy = [0.0; 3];
    }
    let registry = SourceRegistry::new(LearnedOptions::default());
    Session::new(
        spec.config(),
        registry.make(method, &spec.geometry).expect("source"),
    )
}

/// The velocities the session's filter refused at its gate.
fn gated_velocities(s: &Session) -> u64 {
    let f = s.filter().expect("filter");
    f.rejections().gated.get("velocity").copied().unwrap_or(0)
}

fn feed(session: &mut Session, samples: impl IntoIterator<Item = Sample>) {
    let mut f = Feed::default();
    for s in samples {
        f.take(session, [s], &FeedLimits::default());
    }
}

#[test]
fn a_session_with_mount_auto_finds_the_mount_and_tracks() {
    let extra = mounts()[1];
    let (drive, truth) = remounted(fixture("sim-s21-000"), &extra);
    let mut s = session(&drive, "kinematic", true);
    feed(&mut s, drive.samples());
    let fit = s.calibration().mount().expect("an estimated mount");
    let est = Rotation3::from_euler_angles(fit.rpy[0], fit.rpy[1], fit.rpy[2]);
    let err = (est * truth.inverse()).angle();
    assert!(err < 0.3 * DEG, "{:.3} deg off", err / DEG);
    // and the filter ran on it: the pose is where the truth is at the end
    let pose = s.pose().expect("initialised");
    let truth_end = drive
        .truth
        .as_ref()
        .expect("truth")
        .last()
        .expect("truth")
        .position;
    let e = (pose.state.p - truth_end).xy().norm();
    assert!(e < 1.0, "{e} m off at the end");
}

#[test]
fn the_onboard_delay_is_the_simulated_yaw_rate_latency() {
    // the simulator sends the yaw rate 16 ms late; its IMU rows are means over the 10 ms
    // before their stamp, 5 ms late on average: the yaw rate lags them by 11 ms
    let drive = fixture("sim-s21-001");
    let mount = mount_of(&drive);
    let mut est = DelayEstimator::new();
    for s in drive.samples() {
        match s {
            Sample::Imu(i) => est.on_gyro(i.t, (mount * i.gyro).z),
            Sample::Onboard(o) => est.on_onboard(o.t, o.yaw_rate),
            _ => {}
        }
    }
    let e = est.estimate().expect("the drive turns enough");
    assert!((e.delay - 0.011).abs() < 0.004, "{e:?}");
}

#[test]
fn a_session_reset_to_gnss_after_refusing_consistent_fixes_recovers() {
    let drive = fixture("sim-s21-000");
    let mut s = session(&drive, "kinematic", false);
    // from 60 s on every fix is 40 m east: the receiver's datum jumped, and the filter,
    // sure of where it is, refuses them
    let jump = 60.0;
    let shifted = drive.samples().into_iter().map(|x| match x {
        Sample::Gnss(mut g) if g.t >= jump => {
            g.position += Vector3::new(40.0, 0.0, 0.0);
            Sample::Gnss(g)
        }
        other => other,
    });
    let mut f = Feed::default();
    let mut reset_at = None;
    let mut healthy_again = None;
    let mut max_since_gnss: f64 = 0.0;
    for x in shifted {
        let t = x.t();
        f.take(&mut s, [x], &FeedLimits::default());
        if s.filter().is_none() {
            continue;
        }
        if reset_at.is_none() && s.gnss().resets() == 1 {
            reset_at = Some(t);
        }
        if reset_at.is_some() && healthy_again.is_none() && !s.gnss().recovering() {
            healthy_again = Some(t);
        }
        if let Some(last) = s.gnss().last_accepted()
            && t > jump
        {
            max_since_gnss = max_since_gnss.max(t - last);
        }
    }
    let reset_at = reset_at.expect("a reset");
    // refused for RESET_AFTER seconds of fixes, then reset to them
    assert!(
        reset_at - jump >= RESET_AFTER - 0.2 && reset_at - jump < RESET_AFTER + 0.5,
        "reset at {reset_at}"
    );
    // the time since the last accepted fix grew while they were refused
    assert!(max_since_gnss > RESET_AFTER - 0.2, "{max_since_gnss}");
    let healthy = healthy_again.expect("healthy again");
    // HEALTHY_AFTER fixes at the drive's GNSS rate after the reset
    assert!(
        healthy - reset_at < f64::from(HEALTHY_AFTER) + 1.0,
        "healthy at {healthy}"
    );
    assert_eq!(s.gnss().resets(), 1, "one reset, then the fixes are taken");
    // the pose is on the new fixes
    let last_fix = drive
        .gnss
        .as_ref()
        .expect("gnss")
        .last()
        .expect("fix")
        .position
        + Vector3::new(40.0, 0.0, 0.0);
    assert!((s.pose().expect("pose").state.p - last_fix).xy().norm() < 2.0);
}

#[test]
fn on_a_clean_drive_every_source_stays_healthy_after_initialisation() {
    let drive = fixture("sim-s21-000");
    for method in ["none", "kinematic", "correvit", "evc-mamba"] {
        let mut s = session(&drive, method, false);
        let mut f = Feed::default();
        for x in drive.samples() {
            f.take(&mut s, [x], &FeedLimits::default());
            if s.filter().is_some() {
                assert_eq!(s.gnss().resets(), 0, "{method}: reset at {} s", x.t());
                assert_eq!(
                    s.gnss().inflations(),
                    0,
                    "{method}: opened up at {} s",
                    x.t()
                );
            }
        }
        let since = s.pose().expect("pose").t - s.gnss().last_accepted().expect("fixes taken");
        assert!(
            since < 0.2,
            "{method}: {since} s since the last accepted fix"
        );
        // and the filter takes its source's velocities: the v_z = 0 that comes with them
        // allows the body's pitch against its velocity
        let gated = gated_velocities(&s);
        eprintln!("{method}: {gated} velocities gated");
        assert!(gated < 20, "{method}: {gated} velocities gated");
    }
}

/// 90 s of a simulated highway drive (cut from `data/sim/sim-s1-018`, seed 1): a session
/// joins at speed. The body pitches against its velocity on its suspension; a `v_z = 0`
/// that did not allow for it refused every velocity and the filter dead-reckoned on the
/// IMU, kilometres in a 10-minute outage.
#[test]
fn at_highway_speed_the_filter_keeps_taking_its_velocities() {
    let drive = Drive::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives-highway/sim-s1-018-highway"),
    )
    .expect("fixture drive");
    let truth = drive.truth.as_deref().expect("truth");
    for method in ["kinematic", "correvit"] {
        let mut s = session(&drive, method, false);
        let mut f = Feed::default();
        let (off, mut worst) = (100.0, 0.0f64);
        for x in drive.samples() {
            if matches!(x, Sample::Gnss(g) if g.t >= off) {
                continue; // a 40 s outage to the end
            }
            let t = x.t();
            f.take(&mut s, [x], &FeedLimits::default());
            if let (true, Some(p)) = (t >= off, s.pose()) {
                let i = truth.partition_point(|r| r.t < p.t).min(truth.len() - 1);
                worst = worst.max((p.state.p - truth[i].position).xy().norm());
            }
        }
        let gated = gated_velocities(&s);
        eprintln!("{method}: {gated} velocities gated, {worst:.2} m in the outage");
        assert!(gated < 50, "{method}: {gated} velocities gated");
        assert!(worst < 3.0, "{method}: {worst} m in a 40 s outage");
    }
}

/// A stored vehicle calibration moves where the next session's filter starts, and one
/// beyond three prior sigmas (a session gone astray, a forged one) is not taken.
#[test]
fn a_vehicle_calibration_centres_the_next_sessions_scale_within_its_prior() {
    use driftless::session::{SourceCalibration, VehicleCalibration};
    let drive = fixture("sim-s21-000");
    let calibration = |scale: f64| VehicleCalibration {
        sources: [(
            "kinematic".to_string(),
            SourceCalibration {
                scale,
                scale_std: 0.001,
                boresight_rad: 0.0,
                boresight_std_rad: 0.0,
                bias_mps: [0.0; 2],
                bias_std_mps: [0.01; 2],
                noise_ratio: [0.5; 2],
                seconds: 100.0,
            },
        )]
        .into(),
    };
    // the filter as it starts
    let start = |c: Option<VehicleCalibration>| {
        let mut s = session(&drive, "kinematic", false);
        if let Some(c) = &c {
            s.start_calibrated(c);
        }
        let mut f = Feed::default();
        for x in drive.samples() {
            f.take(&mut s, [x], &FeedLimits::default());
            if s.filter().is_some() {
                break;
            }
        }
        let f = s.filter().expect("started");
        (f.nominal().s, f.scale_std(), s.started_calibrated())
    };
    let (s0, std0, c0) = start(None);
    assert_eq!((s0, c0), (0.0, false));
    let (s1, std1, c1) = start(Some(calibration(0.012)));
    assert!(c1 && s1 == 0.012, "{s1}");
    // its sigma: the stored one grown by a day of the walk, below the prior
    assert!(std1 < std0 && std1 > 0.001, "{std1} vs {std0}");
    // 0.5 is 25 prior sigmas (2 %) out: not the vehicle's
    let (s2, _, c2) = start(Some(calibration(0.5)));
    assert!(c2 && s2 == 0.0, "{s2}");
}
