//! `driftless eval` end to end on the fixture drives: the JSON contract, and the order
//! of the methods in an outage (Correvit best, no correction worst).

use std::path::Path;
use std::process::{Command, Output};

/// Two 30 s outages after 30 s of GNSS: a short evaluation of the fixture drives.
const SHORT_OUTAGES: [&str; 6] = ["--outages", "30", "--scenarios", "2", "--converge", "30"];

/// `driftless eval` on the fixture drives' train split, with more arguments.
fn eval_command(args: &[&str]) -> Command {
    let data = format!("{}/tests/data/drives", env!("CARGO_MANIFEST_DIR"));
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_driftless"));
    cmd.args(["eval", "--data", &data, "--split", "train"])
        .args(args);
    cmd
}

/// [`eval_command`], run.
fn eval_fixtures(args: &[&str]) -> Output {
    eval_command(args).output().expect("run driftless eval")
}

/// Runs `cmd` with `--json FILE` and parses FILE (the run must succeed).
fn json_output(mut cmd: Command) -> serde_json::Value {
    let dir = tempfile::tempdir().expect("tempdir");
    let json = dir.path().join("out.json");
    let out = cmd
        .arg("--json")
        .arg(&json)
        .output()
        .expect("run driftless");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parse")
}

/// `driftless eval` on the fixtures with `args`, its JSON report (the run must succeed).
fn eval_report(args: &[&str]) -> serde_json::Value {
    json_output(eval_command(args))
}

#[test]
fn eval_writes_the_report_and_velocity_sources_bound_the_drift() {
    let dir = tempfile::tempdir().expect("tempdir");
    let json = dir.path().join("eval.json");
    let json_arg = json.to_str().expect("utf-8 path");
    let report = dir.path().join("report");
    let out = eval_fixtures(&[
        "--report",
        report.to_str().expect("utf-8 path"),
        "--outages",
        "30",
        "--scenarios",
        "2",
        "--converge",
        "30",
        "--json",
        json_arg,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("| kinematic |") && stdout.contains("| correvit |"),
        "{stdout}"
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parse");
    for m in ["kinematic", "correvit"] {
        for axis in ["vx", "vy"] {
            let v = &r["velocity"][m][axis];
            assert!(
                v["mae"].as_f64().expect("mae") > 0.0
                    && v["rmse"].as_f64().expect("rmse") >= v["mae"].as_f64().expect("mae")
            );
            let c = &r["calibration"][m][axis];
            assert_eq!(c["levels"].as_array().expect("levels").len(), 9);
            assert_eq!(c["coverage"].as_array().expect("coverage").len(), 9);
            assert!(c["pearson_r"].as_f64().is_some());
        }
    }
    let drift = |m: &str| {
        let d = &r["drift"][m]["30"];
        assert_eq!(d["n"].as_u64(), Some(2), "{m}: {d}");
        assert!(d["std"].as_f64().is_some());
        d["mean"].as_f64().expect("mean")
    };
    let (none, kin, ext) = (drift("none"), drift("kinematic"), drift("correvit"));
    assert!(
        ext < kin && ext < none,
        "none {none}, kinematic {kin}, correvit {ext}"
    );
    assert!(
        r["velocity"].get("none").is_none(),
        "no correction has no velocity to score"
    );
    // integrity: rates are fractions of the outage poses; the Stanford points carry a
    // protection level that, for no correction, grows with its error
    for m in ["none", "kinematic", "correvit"] {
        let d = &r["drift"][m]["30"];
        for key in ["misleading_rate", "availability"] {
            let v = d[key].as_f64().expect(key);
            assert!((0.0..=1.0).contains(&v), "{m} {key} {v}");
        }
        // healthy simulated drives: the monitor suspends no baseline source
        assert_eq!(d["windows_suspended"].as_u64(), Some(0), "{m}: {d}");
        let nees = r["nees_curve"][m]["30"].as_array().expect("nees curve");
        assert!(nees.len() >= 29 && nees.iter().all(|p| p[1].as_f64().is_some_and(|v| v >= 0.0)));
    }
    let stanford = r["stanford"]["none"].as_array().expect("stanford");
    assert!(stanford.len() >= 2 * 29, "{} points", stanford.len());
    let pl = |p: &serde_json::Value| p[1].as_f64().expect("pl");
    assert!(
        pl(&stanford[28]) > pl(&stanford[0]),
        "no correction's protection level grows through its outage"
    );
    assert_eq!(r["integrity"]["risk"].as_f64(), Some(1e-3));
    assert_eq!(r["integrity"]["alert_limit_m"].as_f64(), Some(1.5));
    // the drift curve starts near zero and ends at most at the maximum
    let curve = r["drift_curve"]["none"]["30"].as_array().expect("curve");
    assert!(curve.len() >= 29, "{} seconds", curve.len());
    let last = curve.last().and_then(|p| p[1].as_f64()).expect("last");
    assert!(
        last <= drift("none") + 1e-9,
        "mean of the last errors above the mean maximum"
    );

    // the report folder: the same JSON, the tables and every figure in both formats
    let md = std::fs::read_to_string(report.join("report.md")).expect("report.md");
    assert!(
        md.contains("| kinematic |")
            && md.contains("## Calibration")
            && md.contains("## Integrity"),
        "{md}"
    );
    let folder_json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(report.join("report.json")).expect("report.json"),
    )
    .expect("parse");
    assert_eq!(folder_json["drift"], r["drift"]);
    for name in ["trajectory", "drift", "nees", "stanford", "calibration"] {
        let svg = std::fs::read_to_string(report.join(format!("{name}.svg"))).expect("svg");
        assert!(svg.starts_with("<svg"), "{name}.svg");
        for m in ["kinematic", "correvit"] {
            assert!(svg.contains(m), "{name}.svg has no {m} legend");
        }
        let png = std::fs::read(report.join(format!("{name}.png"))).expect("png");
        assert!(
            png.starts_with(b"\x89PNG") && png.len() > 5_000,
            "{name}.png"
        );
    }
    let trajectory = std::fs::read_to_string(report.join("trajectory.svg")).expect("svg");
    assert!(trajectory.contains("none") && trajectory.contains("truth"));
}

#[test]
fn eval_rejects_an_unknown_method() {
    let out = eval_fixtures(&["--methods", "magic"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown velocity source \"magic\""));
}

#[test]
fn tune_refines_the_noise_on_a_split_and_eval_applies_it() {
    let data = format!("{}/tests/data/drives", env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().expect("tempdir");
    let json = dir.path().join("tune.json");
    let out = Command::new(env!("CARGO_BIN_EXE_driftless"))
        .args([
            "tune",
            "--data",
            &data,
            "--split",
            "train",
            "--outages",
            "30",
            "--scenarios",
            "2",
        ])
        .args([
            "--converge",
            "30",
            "--accel-scales",
            "1,16",
            "--gyro-scales",
            "1",
        ])
        .arg("--json")
        .arg(&json)
        .output()
        .expect("run driftless tune");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parse");
    let points = r["points"].as_array().expect("points");
    assert_eq!(points.len(), 2);
    // more process noise, a wider ellipse: containment does not shrink
    let c = |i: usize| {
        points[i]["containment_2sigma"]
            .as_f64()
            .expect("containment")
    };
    assert!(c(1) >= c(0), "{r}");
    let best = r["best"]["accel_scale"].as_f64().expect("best");
    assert!(best == 1.0 || best == 16.0);
    // eval takes the factors
    let base = [&["--methods", "none"][..], &SHORT_OUTAGES[..]].concat();
    let scaled = eval_fixtures(&base);
    let wide = eval_fixtures(&[&base[..], &["--accel-noise-scale", "16"]].concat());
    assert!(scaled.status.success() && wide.status.success());
    assert_ne!(
        scaled.stdout, wide.stdout,
        "the noise factor changes the result"
    );
}

#[test]
fn the_scale_state_can_be_held_fixed_for_an_ablation() {
    let base = [&["--methods", "kinematic"][..], &SHORT_OUTAGES[..]].concat();
    let learned = eval_fixtures(&base);
    let fixed = eval_fixtures(&[&base[..], &["--velocity-scale-std", "0"]].concat());
    assert!(learned.status.success() && fixed.status.success());
    assert_ne!(
        learned.stdout, fixed.stdout,
        "the scale state changes the kinematic result"
    );
    let bad = eval_fixtures(&[&base[..], &["--velocity-scale-std=-1"]].concat());
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("--velocity-scale-std") && err.contains(">= 0"),
        "{err}"
    );
}

/// The sources' error models change the covariance a session reports, not its
/// estimate: the same drift, and with them the truth inside the 2-sigma ellipse more
/// often than with the sigmas alone taken as white (measured on the fixtures: kinematic
/// 81 % against 43 %, misleading 0 against 25 % of the poses; Correvit 100 % against 91
/// %, misleading 0 against 2.5 %. Before the filter estimated the Correvit's mounting
/// angle, its sigmas alone held the truth 9 % of the time: the angle times the speed was
/// its largest error, which only the error model's correlated part took in).
#[test]
fn the_error_models_widen_the_covariance_to_hold_the_truth_and_move_no_estimate() {
    let base = [&["--methods", "kinematic,correvit"][..], &SHORT_OUTAGES[..]].concat();
    let modelled = eval_report(&[&base[..], &["--errors", "identified"]].concat());
    let raw = eval_report(&[&base[..], &["--errors", "raw"]].concat());
    for method in ["kinematic", "correvit"] {
        let (m, r) = (
            &modelled["drift"][method]["30"],
            &raw["drift"][method]["30"],
        );
        // the same estimate up to the rounding of the sigma's scale and its inverse
        let drift = |v: &serde_json::Value| v["mean"].as_f64().expect("mean");
        assert!(
            (drift(m) - drift(r)).abs() <= 1e-9 * drift(r),
            "{method}: the estimate moved, {} against {}",
            drift(m),
            drift(r)
        );
        let c = |v: &serde_json::Value| v["containment_2sigma"].as_f64().expect("containment");
        let widened = if method == "kinematic" { 0.3 } else { 0.0 };
        assert!(
            c(m) >= 0.75 && c(m) >= c(r) + widened,
            "{method}: containment {} with the error models, {} without",
            c(m),
            c(r)
        );
        let mi = |v: &serde_json::Value| v["misleading_rate"].as_f64().expect("misleading");
        assert!(
            mi(m) < mi(r),
            "{method}: misleading {} with the error models, {} without",
            mi(m),
            mi(r)
        );
    }
}
/// `driftless bench ARGS` in the repository's root.
fn bench(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_driftless"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("bench")
        .args(args)
        .output()
        .expect("run driftless bench")
}

/// The standard output of a `driftless bench` that succeeded.
fn bench_ok(args: &[&str]) -> String {
    let out = bench(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn bench_replay_times_every_method_on_a_split() {
    let data = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/drives");
    let stdout = bench_ok(&[
        "replay",
        "--data",
        data,
        "--split",
        "train",
        "--methods",
        "none,kinematic",
        "--gnss-off",
        "60",
    ]);
    assert!(stdout.contains("2 drives"), "{stdout}");
    for row in [
        "| load (CSV parse) |",
        "| replay none |",
        "| replay kinematic |",
    ] {
        assert!(stdout.contains(row), "{row} missing: {stdout}");
    }
    assert!(!stdout.contains("correvit"), "{stdout}");
}

#[test]
fn bench_push_times_the_managers_batches_standing_and_driving() {
    let stdout = bench_ok(&["push", "--method", "kinematic", "--vehicles", "2"]);
    assert!(stdout.contains("2 vehicles, kinematic"), "{stdout}");
    // | phase | drive s | poses | s | µs per vehicle-second |
    let row = |phase: &str| -> Vec<f64> {
        let line = stdout
            .lines()
            .find(|l| l.starts_with(&format!("| {phase} |")))
            .unwrap_or_else(|| panic!("no {phase} row: {stdout}"));
        line.split('|')
            .skip(2)
            .filter_map(|c| c.trim().parse().ok())
            .collect()
    };
    let (standing, driving) = (row("standing"), row("driving"));
    // the fixture stands 48 s, then drives to 120 s; its filter runs from about 52 s
    assert!((standing[0] - 48.0).abs() < 1.0, "{stdout}");
    assert!((driving[0] - 72.0).abs() < 1.0, "{stdout}");
    assert_eq!(standing[1], 0.0, "no pose before the filter runs: {stdout}");
    // 10 poses a second (the manager's default output rate) of each vehicle from ~52 s
    assert!(driving[1] > 2.0 * 10.0 * 60.0, "{stdout}");
    assert!(driving[3] > 0.0 && standing[3] > 0.0, "{stdout}");
    let bad = bench(&["push", "--method", "kinematic", "--vehicles", "0"]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--vehicles"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

#[test]
fn learned_methods_run_on_both_backends_with_the_same_numbers() {
    let r = eval_report(&[
        "--methods",
        "evc-mamba,evc-mamba@onnx",
        "--outages",
        "30",
        "--scenarios",
        "1",
        "--converge",
        "30",
    ]);
    for axis in ["vx", "vy"] {
        let native = r["velocity"]["evc-mamba"][axis]["rmse"]
            .as_f64()
            .expect("native");
        let onnx = r["velocity"]["evc-mamba@onnx"][axis]["rmse"]
            .as_f64()
            .expect("onnx");
        assert!(
            (native - onnx).abs() < 1e-4,
            "{axis}: native {native}, onnx {onnx}"
        );
        let c = &r["calibration"]["evc-mamba"][axis];
        assert_eq!(c["coverage"].as_array().map(Vec::len), Some(9));
        // the evidential model's two variances, each a part of the whole: both backends
        for m in ["evc-mamba", "evc-mamba@onnx"] {
            let v = &r["velocity"][m][axis];
            let part = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{m} {axis}: {k}"));
            let (a, e) = (part("mean_aleatoric_var"), part("mean_epistemic_var"));
            assert!(a > 0.0 && e > 0.0, "{m} {axis}: {a} {e}");
        }
        let onnx = r["velocity"]["evc-mamba@onnx"][axis]["mean_epistemic_var"].as_f64();
        let native = r["velocity"]["evc-mamba"][axis]["mean_epistemic_var"].as_f64();
        assert!((native.unwrap_or(0.0) / onnx.unwrap_or(1.0) - 1.0).abs() < 1e-3);
    }
    let drift = |m: &str| r["drift"][m]["30"]["mean"].as_f64().expect("drift");
    assert!((drift("evc-mamba") - drift("evc-mamba@onnx")).abs() < 1e-3);
    assert_eq!(r["drift"]["evc-mamba"]["30"]["n"].as_u64(), Some(1));
}

#[test]
fn a_missing_model_or_runtime_is_a_clear_error() {
    let out = eval_fixtures(&[
        "--methods",
        "evc-mamba@onnx",
        "--onnxruntime",
        "/nonexistent/libonnxruntime.so",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/nonexistent/libonnxruntime.so") && err.contains("fetch-onnxruntime"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    let out = eval_fixtures(&[
        "--methods",
        "transformer",
        "--models",
        "/nonexistent/models",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no model bundle for transformer"), "{err}");
    let out = eval_fixtures(&["--methods", "evc-mamba@tpu"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("evc-mamba@tpu"));
}

/// `--skip S`: every session joins S seconds into its drive (in motion), the windows are
/// planned from there, and the report carries the same windows from sessions started at
/// the drive's beginning, and the error while GNSS was there.
#[test]
fn eval_skip_starts_the_sessions_in_motion_and_reports_both_starts() {
    let r = eval_report(&[
        "--methods",
        "none,kinematic",
        "--outages",
        "30",
        "--scenarios",
        "2",
        "--converge",
        "20",
        "--skip",
        "30",
    ]);
    assert_eq!(r["skip_s"], 30.0);
    for w in r["windows"].as_array().expect("windows") {
        // the drives start at 0 s: 30 s of skip, then 20 s of GNSS
        assert!(w["start"].as_f64().expect("start") >= 50.0, "{w}");
    }
    for m in ["none", "kinematic"] {
        let skip = r["drift"][m]["30"]["mean"].as_f64().expect("drift");
        let start = r["drift_from_start"][m]["30"]["mean"]
            .as_f64()
            .expect("from start");
        assert!(skip > 0.0 && start > 0.0, "{m}: {skip} {start}");
        let t = &r["tracking"][m];
        assert!(t["rms_m"].as_f64().expect("rms") < 0.5, "{m}: {t}");
        assert!(t["n"].as_u64().expect("n") > 1000, "{m}: {t}");
    }
    // in motion from 30 s, the kinematic source still bounds the drift
    let kin = r["drift"]["kinematic"]["30"]["mean"]
        .as_f64()
        .expect("drift");
    let none = r["drift"]["none"]["30"]["mean"].as_f64().expect("drift");
    assert!(kin < none, "kinematic {kin} vs none {none}");
}

/// The mean maximum drift of `method` in the outages of `duration` (s) of a report.
fn mean_drift(report: &serde_json::Value, method: &str, duration: &str) -> f64 {
    report["drift"][method][duration]["mean"]
        .as_f64()
        .unwrap_or_else(|| panic!("drift.{method}.{duration}.mean"))
}

/// `driftless calibrate` on the fixture drives' train split with `args`, its JSON.
fn calibrate_fixtures(args: &[&str]) -> serde_json::Value {
    let data = format!("{}/tests/data/drives", env!("CARGO_MANIFEST_DIR"));
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_driftless"));
    cmd.args(["calibrate", "--data", &data, "--split", "train"])
        .args(["--methods", "kinematic"])
        .args(args);
    json_output(cmd)
}

#[test]
fn calibrate_fits_the_least_conservative_correlated_variance_that_holds_the_truth() {
    let plain = calibrate_fixtures(&[]);
    let fitted = calibrate_fixtures(
        &[
            &["--consistency", "--vy-ratios", "1,0.25"][..],
            &SHORT_OUTAGES[..],
        ]
        .concat(),
    );
    let fit = &fitted["consistency"]["kinematic"];
    let points = fit["points"].as_array().expect("points");
    assert_eq!(
        points.len(),
        12,
        "per ray, one evaluation at 1 and five halvings: {fit}"
    );
    let nominal = 1.0 - (-2.0f64).exp();
    let f = |m: &serde_json::Value, k: &str| m[k].as_f64().expect(k);
    // (v_x factor, v_y factor, lowest containment, misleading, highest containment)
    let point = |p: &serde_json::Value| {
        let per: Vec<f64> = p["per_duration"]
            .as_array()
            .expect("per_duration")
            .iter()
            .map(|c| c.as_f64().expect("containment"))
            .collect();
        (
            f(p, "factor_vx"),
            f(p, "factor_vy"),
            f(p, "containment_2sigma"),
            f(p, "misleading_rate"),
            per.iter().copied().fold(0.0, f64::max),
        )
    };
    let holds = |p: &(f64, f64, f64, f64, f64)| p.2 >= nominal && p.3 <= 1e-3;
    let tried: Vec<_> = points.iter().map(point).collect();
    let mut rays_best = Vec::new();
    for (k, ratio) in [1.0, 0.25].into_iter().enumerate() {
        let ray = &tried[6 * k..6 * (k + 1)];
        assert_eq!((ray[0].0, ray[0].1), (1.0, ratio), "each ray from 1: {fit}");
        assert!(
            ray.iter().all(|p| (p.1 - ratio * p.0).abs() <= 1e-12 * p.0),
            "on the ray: {fit}"
        );
        // a wider correlated error, a wider ellipse and a higher protection level, the
        // same estimate: containment never falls and misleading information never rises
        // with it
        let mut sorted = ray.to_vec();
        sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
        for w in sorted.windows(2) {
            assert!(w[0].0 < w[1].0, "distinct factors: {fit}");
            assert!(w[0].2 <= w[1].2 && w[0].3 >= w[1].3, "monotone: {fit}");
        }
        // the smallest factor of the ray that holds
        if let Some(b) = sorted.iter().find(|p| holds(p)) {
            assert!(sorted.iter().filter(|p| p.0 > b.0).all(holds), "{fit}");
            rays_best.push(*b);
        }
    }
    let chosen = match (fit["factor_vx"].as_f64(), fit["factor_vy"].as_f64()) {
        (Some(x), Some(y)) => Some((x, y)),
        _ => None,
    };
    match chosen {
        // of the rays' smallest holding points, the least conservative at its most
        // conservative duration
        Some((x, y)) => {
            let c = rays_best
                .iter()
                .find(|p| (p.0, p.1) == (x, y))
                .expect("a ray's smallest holding point");
            assert!(rays_best.iter().all(|p| c.4 <= p.4), "{fit}");
        }
        None => assert!(rays_best.is_empty() && !tried.iter().any(holds), "{fit}"),
    }
    let (kx, ky) = chosen.unwrap_or((1.0, 1.0));
    for (axis, k) in [("vx", kx), ("vy", ky)] {
        let (a, b) = (&plain["kinematic"][axis], &fitted["kinematic"][axis]);
        let white = |m| f(m, "variance_scale") * (1.0 - f(m, "correlated"));
        let corr = |m| f(m, "variance_scale") * f(m, "correlated");
        // the white part as identified, the correlated part times the axis's factor
        assert!(
            (white(a) - white(b)).abs() <= 1e-9 * white(a),
            "{axis}: {a} {b}"
        );
        assert!(
            (corr(b) - k * corr(a)).abs() <= 1e-9 * corr(a).max(1e-12),
            "{axis}"
        );
        assert_eq!(f(a, "tau_s"), f(b, "tau_s"));
        assert_eq!(f(a, "sigma_scale"), f(b, "sigma_scale"));
    }
}

#[test]
fn eval_calibrated_starts_each_joined_session_from_the_drive_before() {
    // the highway cut: in motion from its first sample, so that the 70 s before the
    // skip are a minute of driving with GNSS to learn from
    let data = format!("{}/tests/data/drives-highway", env!("CARGO_MANIFEST_DIR"));
    let report = |extra: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_driftless"));
        cmd.args(["eval", "--data", &data, "--split", "train"])
            .args(["--methods", "kinematic", "--skip", "70", "--converge", "5"])
            .args(["--outages", "10"])
            .args(extra);
        json_output(cmd)
    };
    let plain = report(&[]);
    let calibrated = report(&["--calibrated"]);
    assert_eq!(plain["calibrated"], false);
    assert_eq!(calibrated["calibrated"], true);
    let drift = |r: &serde_json::Value| mean_drift(r, "kinematic", "10");
    assert!(drift(&calibrated).is_finite());
    assert_ne!(
        drift(&plain),
        drift(&calibrated),
        "the calibration moved the estimate"
    );
    // a calibration needs a drive before the session
    let out = eval_command(&["--methods", "kinematic", "--calibrated"])
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--skip"));
}

#[test]
fn eval_calibrated_by_vehicle_starts_a_vehicles_drive_from_its_drive_before() {
    // the two fixture drives as two drives of one vehicle
    let dir = tempfile::tempdir().expect("tempdir");
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives");
    for name in ["sim-s21-000", "sim-s21-001"] {
        let to = dir.path().join(name);
        std::fs::create_dir_all(&to).expect("mkdir");
        for f in std::fs::read_dir(fixtures.join(name)).expect("fixture") {
            let f = f.expect("entry").path();
            if f.is_file() {
                std::fs::copy(&f, to.join(f.file_name().expect("name"))).expect("copy");
            }
        }
        let meta = to.join("drive.json");
        let mut doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&meta).expect("meta")).expect("json");
        doc["vehicle"]["id"] = "car-1".into();
        std::fs::write(&meta, doc.to_string()).expect("write");
    }
    std::fs::copy(fixtures.join("split.json"), dir.path().join("split.json")).expect("split");
    let data = dir.path().to_string_lossy().to_string();
    let report = |extra: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_driftless"));
        cmd.args([
            "eval",
            "--data",
            &data,
            "--split",
            "train",
            "--methods",
            "kinematic",
        ])
        .args(["--outages", "20", "--converge", "20", "--scenarios", "10"])
        .args(["--windows-per-drive", "1"])
        .args(extra);
        json_output(cmd)
    };
    let plain = report(&[]);
    let calibrated = report(&["--calibrated-by-vehicle"]);
    // one window per drive, the first after the standstill and 20 s of GNSS
    assert_eq!(
        plain["windows"].as_array().map(Vec::len),
        Some(2),
        "{}",
        plain["windows"]
    );
    assert!(plain.get("calibrated_from").is_none());
    assert_eq!(
        calibrated["calibrated_from"]["sim-s21-000"],
        serde_json::Value::Null
    );
    assert_eq!(calibrated["calibrated_from"]["sim-s21-001"], "sim-s21-000");
    let drift = |r: &serde_json::Value| mean_drift(r, "kinematic", "20");
    assert!(drift(&calibrated).is_finite());
    assert_ne!(
        drift(&plain),
        drift(&calibrated),
        "the second drive started calibrated"
    );
}

#[test]
fn a_drive_the_server_would_not_open_is_not_evaluated() {
    use driftless::eval::{EvalConfig, evaluate};
    let dir = tempfile::tempdir().expect("tmp");
    let drive = dir.path().join("sim-s21-000");
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives/sim-s21-000");
    std::fs::create_dir_all(&drive).expect("mkdir");
    for entry in std::fs::read_dir(&fixture).expect("fixture") {
        let entry = entry.expect("entry");
        if entry.file_type().expect("type").is_file() {
            std::fs::copy(entry.path(), drive.join(entry.file_name())).expect("copy");
        }
    }
    // the CoG behind the rear axle: a kinematic source would flip v_y's sign
    let meta = drive.join("drive.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&meta).expect("read")).expect("json");
    json["vehicle"]["cog_to_front_axle_m"] = serde_json::json!(4.0);
    std::fs::write(&meta, json.to_string()).expect("write");
    let mut config = EvalConfig::standard(vec!["kinematic".into()]);
    (config.outages, config.scenarios, config.converge) = (vec![30.0], 1, 10.0);
    config.velocity_table = false;
    let e = match evaluate(&[drive.as_path()], &config, |_| {}) {
        Ok(_) => panic!("evaluated"),
        Err(e) => e.to_string(),
    };
    assert!(
        e.contains("sim-s21-000") && e.contains("vehicle.cog_to_front_axle_m"),
        "{e}"
    );
}

#[test]
fn an_evaluations_settings_out_of_range_are_refused_by_name() {
    use driftless::eval::EvalConfig;
    let ok = EvalConfig::standard(vec!["none".into()]);
    assert!(ok.check().is_ok());
    let refused = |change: fn(&mut EvalConfig)| {
        let mut c = ok.clone();
        change(&mut c);
        c.check().expect_err("refused").to_string()
    };
    assert!(refused(|c| c.outages = vec![0.0]).contains("outages"));
    assert!(refused(|c| c.outages = vec![-60.0]).contains("outages"));
    assert!(refused(|c| c.outages = vec![f64::NAN]).contains("outages"));
    assert!(refused(|c| c.outages = vec![120.0, 120.0]).contains("twice"));
    assert!(refused(|c| c.converge = -1.0).contains("converge"));
    assert!(refused(|c| c.scenarios = 1_000_000_000_000).contains("scenarios"));
    assert!(refused(|c| c.noise_scale = [f64::NAN, 1.0]).contains("noise"));
    assert!(refused(|c| c.skip = f64::INFINITY).contains("skip"));
}
