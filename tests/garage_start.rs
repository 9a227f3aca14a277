//! A car that starts in a parking garage: it stands without GNSS, drives a slalom and a
//! quarter turn through the garage, stops again, and meets its first fix at the exit. Before the fix the session levels it,
//! measures its gyro bias standing and dead reckons it in a frame of its own heading;
//! the first course turns that filter into the navigation frame, told again from its
//! start (`docs/filter.md`, "Before the first fix"). Synthetic and exact: a level road, a
//! noise-free IMU with a gyro bias, the Earth's rotation.

use driftless::sensors::Sample;
use driftless::session::Session;
use nalgebra::Vector3;

mod common;
use common::synthetic::{self, Synthetic, Truth};

const LATITUDE: f64 = 0.8;
/// The car moves off here, in the garage.
const MOVE_OFF: f64 = 30.0;
/// The first fix, at the garage's exit.
const EXIT: f64 = 70.0;
/// The exit of a garage that takes longer to leave than a journal spans (120 s).
const LONG_EXIT: f64 = 200.0;
/// GNSS ends this long after the exit; the outage lasts as long, to the drive's end.
const FIXES: f64 = 30.0;
/// Heading at the start (rad): far from the zero of the session's own frame.
const HEADING: f64 = 1.2;
/// The gyro's bias (rad/s, body axes): 0.6 to 0.9 deg/h, within the navigation grade's
/// prior of 0.5 deg/h at two sigmas.
const GYRO_BIAS: [f64; 3] = [3e-6, -4e-6, 2e-6];

/// Speed (m/s), its rate (m/s²) and the yaw rate (rad/s) at `t`, for a garage left at
/// `exit`.
fn profile(t: f64, exit: f64) -> (f64, f64, f64) {
    let outage = exit + FIXES;
    let slalom =
        |t0: f64, amplitude: f64| amplitude * (2.0 * std::f64::consts::PI * (t - t0) / 6.0).sin();
    let start = MOVE_OFF + 10.0;
    match t {
        t if t < MOVE_OFF => (0.0, 0.0, 0.0),
        t if t < start => (0.5 * (t - MOVE_OFF), 0.5, 0.0),
        t if t < start + 12.0 => (5.0, 0.0, slalom(start, 0.2)),
        // a quarter turn, then a stop at that heading, then on to the exit
        t if t < start + 17.0 => (5.0, 0.0, std::f64::consts::PI / 10.0),
        t if t < start + 19.0 => (5.0 - 2.5 * (t - start - 17.0), -2.5, 0.0),
        t if t < start + 23.0 => (0.0, 0.0, 0.0),
        t if t < start + 25.0 => (2.5 * (t - start - 23.0), 2.5, 0.0),
        t if t < exit => (5.0, 0.0, 0.0),
        t if t < exit + 5.0 => (5.0 + (t - exit), 1.0, 0.0),
        t if t < outage => (10.0, 0.0, 0.0),
        _ => (10.0, 0.0, slalom(outage, 0.1)),
    }
}

/// The drive's samples and its truth at every IMU sample, for a garage left at `exit`.
fn drive(exit: f64) -> (Vec<Sample>, Vec<Truth>) {
    synthetic::drive(&Synthetic {
        profile: &|t| profile(t, exit),
        end: exit + 2.0 * FIXES,
        latitude: LATITUDE,
        heading: HEADING,
        gyro_bias: Vector3::from(GYRO_BIAS),
        onboard_late: 0.0,
        gnss: &|t| (exit..exit + FIXES).contains(&t),
    })
}

fn session() -> Session {
    synthetic::session(LATITUDE)
}

/// What a session saw at the moments that matter.
struct Run {
    /// Whether it gave a pose while the car drove through the garage (at 60 s).
    pose_in_garage: bool,
    aligning_since: Option<f64>,
    /// Heading error (rad) and horizontal position error (m) at the outage's start.
    heading_error: f64,
    position_error: f64,
    /// Gyro bias error about x and y at the outage's start (rad/s).
    gyro_error: f64,
    /// Horizontal error at the end of the 30 s outage (m).
    drift: f64,
}

/// A session fed the samples of the drive out of a garage left at `exit` from `from` on.
fn run(from: f64, exit: f64) -> Run {
    let outage = exit + FIXES;
    let (samples, truth) = drive(exit);
    let mut session = session();
    let at = |t: f64| {
        truth
            .iter()
            .find(|x| (x.t - t).abs() < 1e-6)
            .copied()
            .expect("truth")
    };
    let (mut pose_in_garage, mut aligning_since) = (false, None);
    let mut at_outage = None;
    for s in samples.iter().filter(|s| s.t() >= from) {
        session.apply(s);
        if let Sample::Imu(imu) = s {
            if (imu.t - 60.0).abs() < 1e-6 {
                pose_in_garage = session.pose().is_some();
                aligning_since = session.aligning_since();
            }
            if (imu.t - outage).abs() < 1e-6 {
                let pose = session.pose().expect("aligned at the exit");
                let f = session.filter().expect("a filter");
                let truth = at(imu.t);
                let x_axis = pose.state.q * Vector3::x();
                let heading = x_axis.y.atan2(x_axis.x);
                let turn = (heading - truth.heading).rem_euclid(std::f64::consts::TAU);
                at_outage = Some((
                    turn.min(std::f64::consts::TAU - turn),
                    (pose.state.p - truth.p).xy().norm(),
                    (f.nominal().b_w - Vector3::from(GYRO_BIAS)).xy().norm(),
                ));
            }
        }
    }
    let (heading_error, position_error, gyro_error) = at_outage.expect("reached the outage");
    let pose = session.pose().expect("a pose at the end");
    let end = truth.last().copied().expect("truth");
    // a started session keeps none of the samples it started from (its snapshot is
    // written every second to a session store)
    let snapshot = serde_json::to_value(session.snapshot()).expect("a snapshot");
    for kept in ["recent", "held", "fixes", "speeds"] {
        assert!(
            !snapshot["init"][kept].is_null(),
            "init.{kept} in the snapshot"
        );
        let n = snapshot["init"][kept].as_array().map_or_else(
            || snapshot["init"][kept].as_str().map_or(0, str::len),
            Vec::len,
        );
        assert_eq!(n, 0, "init.{kept} kept after the start");
    }
    Run {
        pose_in_garage,
        aligning_since,
        heading_error,
        position_error,
        gyro_error,
        drift: (pose.state.p - end.p).xy().norm(),
    }
}

#[test]
fn a_start_in_a_garage_is_levelled_and_dead_reckoned_before_its_first_fix() {
    let garage = run(0.0, EXIT);
    // no position to give before the first fix, but the session is at work
    assert!(!garage.pose_in_garage, "a pose before the first fix");
    let since = garage.aligning_since.expect("aligning in the garage");
    assert!(
        (MOVE_OFF..MOVE_OFF + 2.0).contains(&since),
        "aligning since {since} s (moved off at {MOVE_OFF} s)"
    );
    // after 30 s of fixes the state is the navigation frame's: heading to the course's
    // 0.1 mrad or so (2 cm fixes over 250 m), position to centimetres
    assert!(
        garage.heading_error < 1e-3,
        "heading {:.2e} rad off",
        garage.heading_error
    );
    assert!(
        garage.position_error < 0.05,
        "{:.3} m",
        garage.position_error
    );
    // the first standstill measured the gyro bias of this noise-free IMU exactly, the
    // Earth's rate taken out in the frame the course found (in the session's own frame,
    // 1.2 rad off, it would be 6e-5 rad/s off; with the second stop, a quarter turn later,
    // in its means, 5e-7 after 30 s of fixes)
    assert!(
        garage.gyro_error < 1e-7,
        "gyro bias {:.2e} rad/s off",
        garage.gyro_error
    );
    // a 30 s outage at 10 m/s with a heading 1e-4 rad off is 3 cm (before the second
    // stop was kept out of the means: 6 cm)
    assert!(garage.drift < 0.03, "30 s outage: {:.3} m", garage.drift);

    // the same car joining at the exit, in motion: the bias is the grade's prior
    let late = run(EXIT, EXIT);
    assert!(late.aligning_since.is_none());
    assert!(
        late.gyro_error > 2.0 * garage.gyro_error.max(1e-7),
        "late {:.2e} rad/s, garage {:.2e} rad/s",
        late.gyro_error,
        garage.gyro_error
    );
    assert!(
        garage.drift < 0.5 * late.drift,
        "30 s outage: {:.3} m from the garage, {:.3} m joined at the exit",
        garage.drift,
        late.drift
    );
}

#[test]
fn a_session_snapshotted_in_the_garage_continues_exactly() {
    let (samples, _) = drive(EXIT);
    let mut whole = session();
    for s in &samples {
        whole.apply(s);
    }
    // taken while it dead reckons in its own frame, through JSON as a store keeps it
    let (mut first, mut rest) = (session(), None);
    for s in &samples {
        match &mut rest {
            None if s.t() > 50.0 => {
                assert!(first.aligning_since().is_some(), "aligning at 50 s");
                let json = serde_json::to_string(&first.snapshot()).expect("encoded");
                let mut again = session();
                again
                    .restore(&serde_json::from_str(&json).expect("decoded"))
                    .expect("restored");
                assert_eq!(again.aligning_since(), first.aligning_since());
                again.apply(s);
                rest = Some(again);
            }
            None => first.apply(s),
            Some(again) => again.apply(s),
        }
    }
    let (a, b) = (
        whole.pose().expect("a pose"),
        rest.expect("restored").pose().expect("a pose"),
    );
    assert_eq!(a.state, b.state, "the continuation differs");
    assert_eq!(a.position_cov, b.position_cov);
}

#[test]
fn a_garage_left_after_longer_than_a_journal_spans_is_no_worse_than_a_start_at_its_exit() {
    // 170 s in motion before the first fix: the journal (120 s at most) starts again
    // in the garage, after the standstill and both turns
    let long = run(0.0, LONG_EXIT);
    assert!(!long.pose_in_garage, "a pose before the first fix");
    assert!(long.aligning_since.is_some(), "aligning in the garage");
    let late = run(LONG_EXIT, LONG_EXIT);
    // restarted from the state it had then, the filter came out with its heading 0.094
    // rad off after 30 s of fixes and drifted 6.2 m in the outage (levelled again but
    // with its velocity kept: 1.4 m), against 0.26 m for a session that joins at the
    // exit; levelled again, 6e-4 rad and 0.27 m
    assert!(
        long.heading_error < 1e-3,
        "heading {:.2e} rad off",
        long.heading_error
    );
    assert!(long.position_error < 0.05, "{:.3} m", long.position_error);
    assert!(
        long.gyro_error < 1.5 * late.gyro_error,
        "gyro bias {:.2e} rad/s off, joined at the exit {:.2e}",
        long.gyro_error,
        late.gyro_error
    );
    assert!(
        long.drift < 1.5 * late.drift,
        "30 s outage: {:.3} m from the garage, {:.3} m joined at the exit",
        long.drift,
        late.drift
    );
}
