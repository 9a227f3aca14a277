//! The Correvit's mounting angle, learned by the filter while GNSS is there: the
//! simulated fixture drive's optical sensor reads its velocity turned by 3.8 mrad.

use std::path::PathBuf;

use driftless::drive::Drive;
use driftless::eval::{LearnedOptions, track_session};

#[test]
fn the_filter_learns_the_optical_sensors_mounting_angle_within_its_sigma() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives/sim-s21-000");
    let drive = Drive::load(&dir).expect("fixture drive");
    let truth = drive.meta.source.details["settings"]["correvit_angle_error_rad"]
        .as_f64()
        .expect("the simulator's angle");
    let track = |method: &str| {
        let (_, session) = track_session(
            &drive,
            method,
            &[],
            &LearnedOptions::default(),
            f64::NEG_INFINITY,
            None,
        )
        .expect("track");
        session.filter().expect("initialised").boresight()
    };
    let (m, std) = track("correvit");
    // measured: 3.83 mrad against the simulator's 3.81, sigma 1.9 mrad (the prior's 3.5)
    assert!(
        (m - truth).abs() < 0.25 * truth.abs() && (m - truth).abs() < 2.0 * std,
        "estimated {m:.5} rad (sigma {std:.5}), the sensor's angle {truth:.5}"
    );
    assert!(std < 0.2f64.to_radians(), "sigma {std} not below the prior");
    // the wheel-based source's frame is the vehicle's: its angle is held at zero
    assert_eq!(track("kinematic"), (0.0, 0.0));
}
