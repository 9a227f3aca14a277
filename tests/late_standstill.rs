//! A car that stops and moves off again while its wheel speeds come late (CAN behind the
//! IMU): the wheels still read zero for the delay after the car has moved off, and a
//! zero-velocity update taken at face value tells the filter it stands while it
//! accelerates. Synthetic and exact: a level road, a slalom that lets the session measure
//! the delay, a stop in a garage (no GNSS from before the stop on), a move-off at 2 m/s².

use driftless::sensors::Sample;
use nalgebra::Vector3;

mod common;
use common::synthetic::{self, Synthetic, Truth};

const LATITUDE: f64 = 0.8;
/// GNSS ends here: the car drives into a garage and stops.
const GARAGE: f64 = 85.0;
const MOVE_OFF: f64 = 95.0;
const END: f64 = 100.0;

/// Speed (m/s), its rate (m/s²) and the yaw rate (rad/s) at `t`.
fn profile(t: f64) -> (f64, f64, f64) {
    match t {
        t if t < 20.0 => (0.0, 0.0, 0.0),
        t if t < 30.0 => (t - 20.0, 1.0, 0.0),
        t if t < 70.0 => (
            10.0,
            0.0,
            0.1 * (2.0 * std::f64::consts::PI * (t - 30.0) / 5.0).sin(),
        ),
        t if t < 80.0 => (80.0 - t, -1.0, 0.0),
        t if t < MOVE_OFF => (0.0, 0.0, 0.0),
        t => (2.0 * (t - MOVE_OFF), 2.0, 0.0),
    }
}

/// The drive's samples (onboard stamped `late` s after the car's time) and its truth
/// at every IMU sample.
fn drive(late: f64) -> (Vec<Sample>, Vec<Truth>) {
    synthetic::drive(&Synthetic {
        profile: &profile,
        end: END,
        latitude: LATITUDE,
        heading: 0.3,
        gyro_bias: Vector3::zeros(),
        onboard_late: late,
        gnss: &|t| t < GARAGE,
    })
}

/// The horizontal position error at the drive's end, the delay the session measured and
/// the zero-velocity updates its filter refused.
fn run(late: f64) -> (f64, Option<f64>, u64) {
    let (samples, truth) = drive(late);
    let mut session = synthetic::session(LATITUDE);
    for s in &samples {
        session.apply(s);
    }
    let pose = session.pose().expect("initialised");
    let &Truth { t, p, .. } = truth.last().expect("truth");
    assert!((pose.t - t).abs() < 1e-9);
    let error = (pose.state.p - p).xy().norm();
    let refused = session
        .filter()
        .and_then(|f| f.rejections().gated.get("zero_velocity").copied())
        .unwrap_or(0);
    (error, session.calibration().onboard_delay(), refused)
}

#[test]
fn a_move_off_under_late_wheel_speeds_is_not_taken_for_standstill() {
    let (on_time, _, _) = run(0.0);
    let (late, delay, refused) = run(0.25);
    let delay = delay.expect("the slalom lets the session measure the delay");
    assert!((delay - 0.25).abs() < 0.01, "measured {delay:.3} s");
    // taken at face value, the zero-velocity updates told the filter it stood for the
    // 0.25 s the car had already moved off, and its gate refused them once the IMU's
    // velocity had grown past a few mm/s (measured before: 26 refused; the gate kept the
    // position, 0.000 m at the end either way); the standstill is now of the car at the
    // wheels' stamp less the delay, carried to the filter's time by what the IMU sensed
    // since, and the filter takes every one
    assert_eq!(refused, 0, "zero-velocity updates refused at the move-off");
    assert!(
        late <= on_time + 0.05,
        "5 s after the move-off: {late:.3} m with the wheel speeds 0.25 s late, \
         {on_time:.3} m on time"
    );
}
