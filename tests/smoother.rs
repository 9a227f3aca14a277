//! The GNSS-aided filter's smoothed velocity (`driftless drive smooth`), the fine-tuning
//! target of the learned sources: closer to the truth than the forward filter, never less
//! sure, and the command writes what the library computes.

use std::path::{Path, PathBuf};
use std::process::Command;

use driftless::drive::Drive;
use driftless::eval::{check_against_truth, smooth_drive};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives/sim-s21-000")
}

#[test]
fn the_smoothed_velocity_is_closer_to_the_truth_than_the_filtered_one() {
    let drive = Drive::load(&fixture()).expect("fixture");
    let rows = smooth_drive(&drive, 0.1).expect("smoothed");
    // one row every 0.1 s from the filter's start to the drive's end
    let span = rows.last().unwrap().t - rows[0].t;
    assert!(rows.len() > 500, "{} rows", rows.len());
    assert!(
        (span / 0.1 - (rows.len() - 1) as f64).abs() < 2.0,
        "{span} s in {} rows",
        rows.len()
    );
    for r in &rows {
        for k in 0..2 {
            assert!(r.v[k].is_finite() && r.sigma[k].is_finite());
            // smoothing uses every fix after the row too: it is never less sure
            assert!(r.sigma[k] <= r.filtered_sigma[k] * (1.0 + 1e-9), "{r:?}");
        }
    }
    // the last row: only the fixes of its last 0.1 s after it, it moves within its sigma
    let last = rows.last().unwrap();
    for k in 0..2 {
        assert!(
            (last.v[k] - last.filtered[k]).abs() < last.filtered_sigma[k],
            "{last:?}"
        );
    }
    let check = check_against_truth(&drive, &rows).expect("truth");
    assert_eq!(check.marks, rows.len());
    for k in 0..2 {
        assert!(
            check.smoothed_rmse[k] < 0.5 * check.filtered_rmse[k],
            "axis {k}: smoothed {:?}, filtered {:?}",
            check.smoothed_rmse,
            check.filtered_rmse
        );
        // a learned source's error is ~0.1 m/s: the target must be far better than that
        assert!(check.smoothed_rmse[k] < 0.01, "{:?}", check.smoothed_rmse);
    }
    // a truth of one sample, at a mark's time, has nothing to compare between
    let mut one = drive.clone();
    let at = rows[10].t;
    one.truth = drive
        .truth
        .as_ref()
        .map(|t| t.iter().filter(|s| s.t == at).copied().take(1).collect());
    assert_eq!(
        one.truth.as_ref().map(Vec::len),
        Some(1),
        "a truth sample at {at}"
    );
    assert!(check_against_truth(&one, &rows).is_none());
}

#[test]
fn drive_smooth_writes_the_library_rows_as_csv() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("smoothed.csv");
    let status = Command::new(env!("CARGO_BIN_EXE_driftless"))
        .args(["drive", "smooth"])
        .arg(fixture())
        .arg("--out")
        .arg(&out)
        .args(["--every", "0.5"])
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&status.stdout).unwrap();
    let mut reader = csv::Reader::from_path(&out).unwrap();
    let header: Vec<String> = reader.headers().unwrap().iter().map(String::from).collect();
    assert_eq!(
        header[..5],
        ["t", "vx_h", "vy_h", "sigma_vx", "sigma_vy"].map(String::from)
    );
    let rows: Vec<Vec<f64>> = reader
        .records()
        .map(|r| r.unwrap().iter().map(|v| v.parse().unwrap()).collect())
        .collect();
    let want = smooth_drive(&Drive::load(&fixture()).unwrap(), 0.5).unwrap();
    assert_eq!(rows.len(), want.len());
    assert_eq!(summary["rows"], want.len());
    for (got, w) in rows.iter().zip(&want) {
        let expect = [w.t, w.v[0], w.v[1], w.sigma[0], w.sigma[1]];
        for (g, e) in got.iter().zip(expect) {
            assert!((g - e).abs() <= 5e-7, "{got:?} vs {w:?}");
        }
    }
    // a bad interval is refused, naming the flag
    let bad = Command::new(env!("CARGO_BIN_EXE_driftless"))
        .args(["drive", "smooth"])
        .arg(fixture())
        .arg("--out")
        .arg(&out)
        .args(["--every", "0"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--every"));
}
