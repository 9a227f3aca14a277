//! Every simulated drive under `tests/data/drives/` must load with the
//! strict reader and look like a drive: the files the filter and the
//! velocity model need, more than a minute long, starting at standstill
//! (for the filter's alignment), IMU at 100 Hz.

use std::path::Path;

use driftless::drive::checks::CheckStatus;
use driftless::drive::inspect::Summary;
use driftless::drive::{Drive, FileKind};

#[test]
fn simulated_drives_load_and_look_sane() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives");
    if !root.exists() {
        eprintln!(
            "note: {} does not exist yet; nothing to check",
            root.display()
        );
        return;
    }
    let mut dirs: Vec<_> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    assert!(!dirs.is_empty(), "{} holds no drive folder", root.display());

    for dir in dirs {
        let name = dir.display();
        let drive = Drive::load(&dir).unwrap_or_else(|e| panic!("{name}: {e}"));
        for kind in [
            FileKind::Imu,
            FileKind::Onboard,
            FileKind::Gnss,
            FileKind::Truth,
        ] {
            assert!(drive.present().contains(&kind), "{name}: no {kind}");
        }
        let s = Summary::of(&drive);
        let span = s.span.unwrap_or_else(|| panic!("{name}: empty"));
        assert!(span.duration > 60.0, "{name}: {} s long", span.duration);

        let standstill = s
            .standstill
            .as_ref()
            .unwrap_or_else(|| panic!("{name}: no standstill data"));
        let first = standstill
            .periods
            .first()
            .unwrap_or_else(|| panic!("{name}: no standstill ({})", standstill.source));
        assert!(
            first.start <= span.start + 1.0,
            "{name}: first standstill starts at {} s, the drive at {} s",
            first.start,
            span.start
        );

        let imu = s.file(FileKind::Imu).unwrap();
        let rate = imu.measured_rate_hz.unwrap();
        assert!((rate - 100.0).abs() <= 1.0, "{name}: IMU at {rate} Hz");
        for f in &s.files {
            assert!(f.rows >= 2, "{name}: {} has {} rows", f.file, f.rows);
        }
        // The simulator must get the ISO 8855 signs right too.
        let failed: Vec<_> = s
            .checks
            .iter()
            .filter(|c| c.status == CheckStatus::Fail)
            .collect();
        assert!(
            failed.is_empty(),
            "{name}: convention checks failed: {failed:?}"
        );
    }
}
