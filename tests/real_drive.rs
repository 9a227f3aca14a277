//! The real Toyota minute (comma2k19, imported by `driftless drive import comma2k19`):
//! every source initialised in motion, outages of 30 s from 15 s and of 40 s from 20 s.
//! The targets of issue 12, as numbers a regression breaks:
//! * with GNSS the horizontal error stays below 1.5 m RMS and never exceeds 5 m;
//! * kinematic: at most 5 m in each outage, and at most a fifth of no correction's;
//! * the default learned model (it has never seen this car): never worse than no
//!   correction, at most twice the kinematic error.

use std::path::{Path, PathBuf};

use driftless::drive::Drive;
use driftless::eval::{Errors, EvalConfig, LearnedOptions, Report, evaluate, track};

fn drive_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/comma2k19/rav4-2018-08-02-seg40")
}

fn eval(outage: f64, converge: f64) -> Report {
    let config = EvalConfig {
        methods: vec!["none".into(), "kinematic".into(), "evc-mamba".into()],
        outages: vec![outage],
        scenarios: 1,
        converge,
        noise_scale: [1.0, 1.0],
        skip: 0.0,
        calibrated: false,
        calibrated_by_vehicle: false,
        windows_per_drive: None,
        velocity_scale_std: None,
        errors: Errors::Identified,
        velocity_table: true,
        fallback: driftless::eval::default_fallback(),
        learned: LearnedOptions::default(),
    };
    evaluate(&[drive_dir().as_path()], &config, |m| eprintln!("{m}")).expect("eval")
}

fn check(report: &Report, outage: f64) {
    let key = format!("{outage:.0}");
    let drift = |m: &str| {
        let d = &report.drift[m][&key];
        assert_eq!(d.n, 1, "{m}: one window");
        d.mean
    };
    let w = &report.windows[0];
    eprintln!(
        "outage {outage} s from {:.1} s: none {:.2} m, kinematic {:.2} m, evc-mamba {:.2} m",
        w.start,
        drift("none"),
        drift("kinematic"),
        drift("evc-mamba")
    );
    for (m, t) in &report.tracking {
        eprintln!("tracking {m}: {:.2} m RMS, {:.2} m max", t.rms_m, t.max_m);
        assert!(t.rms_m < 1.5 && t.max_m < 5.0, "{m} with GNSS: {t:?}");
    }
    let (none, kin, learned) = (drift("none"), drift("kinematic"), drift("evc-mamba"));
    assert!(kin <= 5.0, "kinematic {kin:.2} m in {outage} s");
    assert!(
        kin <= none / 5.0,
        "kinematic {kin:.2} m vs none {none:.2} m"
    );
    assert!(
        learned <= none,
        "evc-mamba {learned:.2} m vs none {none:.2} m"
    );
    assert!(
        learned <= 2.0 * kin,
        "evc-mamba {learned:.2} m vs kinematic {kin:.2} m"
    );
}

#[test]
fn a_30_s_outage_from_15_s() {
    let r = eval(30.0, 15.0);
    assert!((r.windows[0].start - 15.0).abs() < 0.1);
    check(&r, 30.0);
}

#[test]
fn a_40_s_outage_from_20_s() {
    let r = eval(40.0, 20.0);
    assert!((r.windows[0].start - 20.0).abs() < 0.1);
    check(&r, 40.0);
}

#[test]
fn every_source_starts_in_motion_within_two_seconds() {
    let drive = Drive::load(&drive_dir()).expect("drive");
    let osd = drive.onboard.as_ref().expect("osd");
    assert!(
        osd.iter().all(|s| s.mean_wheel_speed() > 7.0),
        "no standstill"
    );
    for m in ["none", "kinematic", "evc-mamba"] {
        let poses = track(
            &drive,
            m,
            &LearnedOptions::default(),
            f64::NEG_INFINITY,
            None,
        )
        .expect("track");
        let first = poses.first().expect("initialised").t;
        assert!(first < 2.0, "{m} initialised at {first} s");
    }
}
