//! The source monitor under injected faults, on a simulated fixture drive with a GNSS
//! outage: the faulty source is suspended, the status names it, the session falls back
//! along its chain, and the outage drifts at most 10 % more than with the fallback
//! alone.

use std::path::PathBuf;

use driftless::drive::Drive;
use driftless::eval::{LearnedOptions, track_session, truth_position_at};
use driftless::session::SourceState;

const OUTAGE: (f64, f64) = (70.0, 100.0);
/// A fault from here on: ten seconds before the outage, with GNSS to tell.
const BEFORE: f64 = 60.0;
/// A fault from inside the outage, where only the IMU can tell.
const INSIDE: f64 = 72.0;

fn fixture() -> Drive {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives/sim-s21-000");
    Drive::load(&dir).expect("fixture drive")
}

/// The maximum horizontal error in the outage, and the session's monitors at its end.
fn run(
    drive: &Drive,
    method: &str,
    fallback: &[&str],
) -> (f64, Vec<(String, SourceState, u32)>, String) {
    let fallback: Vec<String> = fallback.iter().map(|s| s.to_string()).collect();
    let (poses, session) = track_session(
        drive,
        method,
        &fallback,
        &LearnedOptions::default(),
        f64::NEG_INFINITY,
        Some(OUTAGE),
    )
    .expect("track");
    let truth = drive.truth.as_deref().expect("truth");
    let drift = poses
        .iter()
        .filter(|p| p.t >= OUTAGE.0 && p.t < OUTAGE.1)
        .map(|p| (p.state.p.xy() - truth_position_at(truth, p.t)).norm())
        .fold(0.0, f64::max);
    let monitors = session
        .monitors()
        .map(|(n, m)| (n.to_string(), m.state(), m.suspensions()))
        .collect();
    (drift, monitors, session.source_in_use().to_string())
}

fn suspended(monitors: &[(String, SourceState, u32)], name: &str) -> bool {
    monitors.iter().any(|(n, _, k)| n == name && *k > 0)
}

/// The fixture with its optical sensor frozen at its reading at `at`.
fn frozen_optical(at: f64) -> Drive {
    let mut drive = fixture();
    let ext = drive.external_velocity.as_mut().expect("correvit stream");
    let frozen = ext
        .iter()
        .find(|s| s.t >= at)
        .map(|s| s.velocity)
        .expect("a reading at the fault");
    for s in ext.iter_mut().filter(|s| s.t >= at) {
        s.velocity = frozen;
    }
    drive
}

#[test]
fn a_frozen_optical_sensor_is_suspended_and_the_kinematic_fallback_takes_over() {
    let drive = frozen_optical(BEFORE);
    let (chain, monitors, in_use) = run(&drive, "correvit", &["kinematic"]);
    let (alone, _, _) = run(&drive, "kinematic", &[]);
    let (faulty, _, _) = run(&drive, "correvit", &[]);
    assert!(suspended(&monitors, "correvit"), "{monitors:?}");
    assert_eq!(in_use, "kinematic", "{monitors:?}");
    assert!(
        chain <= 1.1 * alone,
        "with the fallback {chain:.2} m, kinematic alone {alone:.2} m"
    );
    // without a fallback the suspended sensor leaves no correction, which does worse
    assert!(
        faulty > chain,
        "the frozen sensor without a fallback {faulty:.2} m, with the chain {chain:.2} m"
    );
}

#[test]
fn a_fault_inside_an_outage_is_caught_by_the_imu_alone() {
    // no GNSS to compare with: the suspension comes from the IMU's disagreement, about
    // two seconds in; what the frozen sensor did until then stays in the drift
    // (measured: 1.19 m against 0.71 m for kinematic alone, 1.55 m without a fallback)
    let drive = frozen_optical(INSIDE);
    let (chain, monitors, in_use) = run(&drive, "correvit", &["kinematic"]);
    let (faulty, _, _) = run(&drive, "correvit", &[]);
    assert!(suspended(&monitors, "correvit"), "{monitors:?}");
    assert_eq!(in_use, "kinematic", "{monitors:?}");
    assert!(
        faulty > chain,
        "the frozen sensor without a fallback {faulty:.2} m, with the chain {chain:.2} m"
    );
}

#[test]
fn frozen_wheel_speeds_suspend_every_onboard_source_down_to_no_correction() {
    // the CAN gateway freezes: every wheel and the speedometer hold their last value
    let mut drive = fixture();
    let osd = drive.onboard.as_mut().expect("onboard stream");
    let last = *osd
        .iter()
        .find(|s| s.t >= BEFORE)
        .expect("a sample at the fault");
    for s in osd.iter_mut().filter(|s| s.t >= BEFORE) {
        s.wheel_speed_fl = last.wheel_speed_fl;
        s.wheel_speed_fr = last.wheel_speed_fr;
        s.wheel_speed_rl = last.wheel_speed_rl;
        s.wheel_speed_rr = last.wheel_speed_rr;
        s.speedometer = last.speedometer;
    }
    let (chain, monitors, in_use) = run(&drive, "evc-mamba", &["kinematic"]);
    let (none, _, _) = run(&drive, "none", &[]);
    // measured: 0.14 m against 0.20 m; 0.43 m when the innovation monitor alone had to
    // find the fault, seconds after the frozen readings had moved the filter
    assert!(suspended(&monitors, "evc-mamba"), "{monitors:?}");
    assert!(suspended(&monitors, "kinematic"), "{monitors:?}");
    assert_eq!(in_use, "none", "{monitors:?}");
    assert!(
        chain <= 1.1 * none,
        "with the chain {chain:.2} m, no correction {none:.2} m"
    );
}

#[test]
fn a_healthy_drive_keeps_every_source_trusted() {
    let drive = fixture();
    for method in ["kinematic", "correvit", "evc-mamba"] {
        let (_, monitors, in_use) = run(&drive, method, &["kinematic"]);
        assert_eq!(in_use, method, "{monitors:?}");
        assert!(
            monitors.iter().all(|(_, _, k)| *k == 0),
            "{method}: {monitors:?}"
        );
    }
}

/// The fixture with `fault` applied to its onboard samples.
fn onboard_fault(fault: impl Fn(&mut driftless::sensors::OnboardSample)) -> Drive {
    let mut drive = fixture();
    for s in drive.onboard.as_mut().expect("onboard stream") {
        fault(s);
    }
    drive
}

/// The learned source with the kinematic fallback under an onboard fault: never more
/// than 10 % above the fallback alone under the same fault.
fn within_the_fallback(drive: &Drive, what: &str) -> Vec<(String, SourceState, u32)> {
    let (chain, monitors, _) = run(drive, "evc-mamba", &["kinematic"]);
    let (alone, _, _) = run(drive, "kinematic", &[]);
    assert!(
        chain <= 1.1 * alone,
        "{what}: with the chain {chain:.2} m, kinematic alone {alone:.2} m ({monitors:?})"
    );
    monitors
}

#[test]
fn one_frozen_wheel_speed_steering_offset_and_tyre_scale_stay_within_the_fallback() {
    // the rear left wheel speed holds its value from 60 s on (measured: chain 1.49 m,
    // kinematic alone 6.04 m; the learned source was suspended once and re-admitted)
    let hold = fixture()
        .onboard
        .as_deref()
        .and_then(|o| o.iter().find(|s| s.t >= BEFORE).copied())
        .expect("a sample at the fault");
    let frozen = onboard_fault(|s| {
        if s.t >= BEFORE {
            s.wheel_speed_rl = hold.wheel_speed_rl;
        }
    });
    let monitors = within_the_fallback(&frozen, "frozen rear-left wheel");
    assert!(suspended(&monitors, "evc-mamba"), "{monitors:?}");
    // a 5 deg offset of the steering wheel angle, and 5 % on every wheel and the
    // speedometer (the scale state takes the latter in while GNSS is there)
    within_the_fallback(
        &onboard_fault(|s| s.steering_wheel_angle += 5f64.to_radians()),
        "steering offset",
    );
    within_the_fallback(
        &onboard_fault(|s| {
            for w in [
                &mut s.wheel_speed_fl,
                &mut s.wheel_speed_fr,
                &mut s.wheel_speed_rl,
                &mut s.wheel_speed_rr,
                &mut s.speedometer,
            ] {
                *w *= 1.05;
            }
        }),
        "5 % wheel scale",
    );
}

#[test]
fn a_vehicle_of_other_geometry_under_the_learned_model_stays_within_the_fallback() {
    // the learned model was trained on one car; this one steers through a 30 % longer
    // ratio (its drive.json says so, which the kinematic source reads and the model
    // does not): the same path, a steering wheel turned 1.3 times as far. Measured:
    // 0.40 m with the chain, the learned source never suspended (its yaw rate and
    // lateral acceleration carry it), 0.71 m on the kinematic source alone
    let mut drive = onboard_fault(|s| s.steering_wheel_angle *= 1.3);
    let ratio = drive.meta.vehicle.steering_ratio.expect("a steering ratio");
    drive.meta.vehicle.steering_ratio = Some(1.3 * ratio);
    within_the_fallback(&drive, "steering ratio x1.3");
}

#[test]
fn an_onboard_stream_300_ms_late_costs_no_correction_and_the_kinematic_source_nothing() {
    // every onboard channel stamped 0.3 s late (a CAN gateway that buffers): the session
    // measures the delay and carries the onboard velocities forward by it, and until it
    // has measured it takes them as late by up to 0.3 s. Measured: no correction 0.19 m
    // (0.20 m on time; 20 m before the standstill means left out the move-off that late
    // wheel speeds still call standstill), kinematic 0.65 m (0.71 m on time), the learned
    // source with the kinematic fallback 0.31 m, never suspended (0.79 m and suspended
    // when the move-off's velocities, 0.3 s late before the delay was measured, had put
    // their error into the scale state)
    let late = onboard_fault(|s| s.t += 0.3);
    let on_time = fixture();
    let (none, _, _) = run(&late, "none", &[]);
    let (none_on_time, _, _) = run(&on_time, "none", &[]);
    assert!(
        none <= 1.1 * none_on_time,
        "no correction: {none:.2} m late, {none_on_time:.2} m on time"
    );
    let (kinematic, _, _) = run(&late, "kinematic", &[]);
    let (kinematic_on_time, _, _) = run(&on_time, "kinematic", &[]);
    assert!(
        kinematic <= 1.1 * kinematic_on_time,
        "kinematic: {kinematic:.2} m late, {kinematic_on_time:.2} m on time"
    );
    let (chain, monitors, _) = run(&late, "evc-mamba", &["kinematic"]);
    assert!(
        chain <= 1.1 * kinematic,
        "with the chain {chain:.2} m, kinematic alone {kinematic:.2} m ({monitors:?})"
    );
}
