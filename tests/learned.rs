//! Parity of the learned backends on the shipped bundles: PyTorch's own outputs
//! (`parity.json`, written by `python -m driftless_lab export`) against the native Mamba
//! and ONNX Runtime, window and stream mode, single and batched.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use driftless::sensors::OnboardSample;
use driftless::velocity::VelocitySource;
use driftless::velocity::learned::{
    Bundle, Engine, Learned, Mamba, MambaState, Mode, OnnxRuntime, OnnxStep, OnnxWindow,
};
use driftless::velocity::registry::Geometry;

fn bundle_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models")
        .join(name)
}

/// The shipped bundles of the parity tests, plus any bundle folders in
/// `DRIFTLESS_PARITY_BUNDLES` (comma-separated: e.g. the paper-size bundle, too large
/// to commit).
fn parity_bundles(shipped: &[&str]) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = shipped.iter().map(|n| bundle_dir(n)).collect();
    if let Ok(extra) = std::env::var("DRIFTLESS_PARITY_BUNDLES") {
        dirs.extend(
            extra
                .split(',')
                .filter(|p| !p.is_empty())
                .map(|p| Path::new(env!("CARGO_MANIFEST_DIR")).join(p)),
        );
    }
    dirs
}

/// The fixture bundle with channels derived from the vehicle ([`CONDITIONED`]).
fn conditioned() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(CONDITIONED)
}

/// A bundle's `parity.json` (`docs/model-bundle.md`): inputs, PyTorch's fp32 outputs on
/// the exporting machine, the float64 references and, per output element, the bound on
/// how far any fp32 evaluation of the model may lie from its reference (derived from the
/// arithmetic by `python -m driftless_lab parity`; tight at `step_checkpoints`).
struct Parity {
    /// `[seq][t][channel]`
    inputs: Vec<Vec<Vec<f32>>>,
    /// `[seq][8]`, PyTorch fp32
    window: Vec<Vec<f32>>,
    /// `[seq][8]`
    window_ref: Vec<Vec<f64>>,
    /// `[seq][8]`
    window_bound: Vec<Vec<f64>>,
    /// Mamba only: `[seq][t][8]` PyTorch fp32, references and bounds
    step: Option<Steps>,
}

struct Steps {
    nig: Vec<Vec<Vec<f32>>>,
    reference: Vec<Vec<Vec<f64>>>,
    bound: Vec<Vec<Vec<f64>>>,
    /// `[seq][flat]` of the final `ssm` and `conv` states: references and bounds
    ssm: (Vec<Vec<f64>>, Vec<Vec<f64>>),
    conv: (Vec<Vec<f64>>, Vec<Vec<f64>>),
}

impl Steps {
    /// The state after sequence `s`'s last step within its bounds of the reference.
    fn assert_final_state(&self, s: usize, state: &MambaState, who: &str) {
        let (ssm, conv) = (&self.ssm, &self.conv);
        assert_within(
            &state.ssm,
            &ssm.0[s],
            &ssm.1[s],
            &format!("{who} ssm state"),
        );
        assert_within(
            &state.conv,
            &conv.0[s],
            &conv.1[s],
            &format!("{who} conv state"),
        );
    }
}

fn parity(name: &str) -> Parity {
    parity_in(&bundle_dir(name))
}

fn numbers(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn rows(v: &serde_json::Value) -> Vec<Vec<f64>> {
    v.as_array().expect("array").iter().map(numbers).collect()
}

fn nested(v: &serde_json::Value) -> Vec<Vec<Vec<f64>>> {
    v.as_array().expect("array").iter().map(rows).collect()
}

fn f32s(v: Vec<Vec<f64>>) -> Vec<Vec<f32>> {
    v.into_iter()
        .map(|r| r.into_iter().map(|x| x as f32).collect())
        .collect()
}

fn parity_in(dir: &Path) -> Parity {
    let text = std::fs::read_to_string(dir.join("parity.json")).expect("parity.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("parse parity.json");
    let field = |name: &str| {
        v.get(name).unwrap_or_else(|| {
            panic!(
                "{}/parity.json has no {name}: python -m driftless_lab parity {} adds the bounds",
                dir.display(),
                dir.display()
            )
        })
    };
    let step = v.get("step_nig").map(|nig| {
        let (state_ref, state_bound) = (field("state_ref"), field("state_bound"));
        Steps {
            nig: nested(nig).into_iter().map(f32s).collect(),
            reference: nested(field("step_ref")),
            bound: nested(field("step_bound")),
            ssm: (rows(&state_ref["ssm"]), rows(&state_bound["ssm"])),
            conv: (rows(&state_ref["conv"]), rows(&state_bound["conv"])),
        }
    });
    Parity {
        inputs: nested(field("inputs")).into_iter().map(f32s).collect(),
        window: f32s(rows(field("window_nig"))),
        window_ref: rows(field("window_ref")),
        window_bound: rows(field("window_bound")),
        step,
    }
}

/// Every element of `got` within its bound of the reference.
fn assert_within(got: &[f32], reference: &[f64], bound: &[f64], what: &str) {
    assert_eq!(got.len(), reference.len(), "{what}");
    assert_eq!(bound.len(), reference.len(), "{what}");
    for (i, ((g, r), b)) in got.iter().zip(reference).zip(bound).enumerate() {
        let d = (f64::from(*g) - r).abs();
        assert!(
            d <= *b,
            "{what}[{i}]: {g} against the reference {r} (|diff| {d:e} > bound {b:e})"
        );
    }
}

fn runtime() -> &'static OnnxRuntime {
    OnnxRuntime::get(None).unwrap_or_else(|e| {
        panic!("{e} (scripts/test runs scripts/fetch-onnxruntime before the tests)")
    })
}

#[test]
fn native_mamba_matches_pytorch_in_window_and_stream_mode() {
    for dir in parity_bundles(&["evc-mamba"])
        .into_iter()
        .chain([conditioned()])
    {
        native_parity(&dir);
    }
}

fn native_parity(dir: &Path) {
    let bundle = Bundle::load(dir).expect("bundle");
    let mamba = Mamba::from_bundle(&bundle).expect("weights");
    let p = parity_in(dir);
    let steps = p.step.as_ref().expect("a Mamba bundle has step_nig");
    for (s, seq) in p.inputs.iter().enumerate() {
        let flat: Vec<f32> = seq.iter().flatten().copied().collect();
        let window = mamba.window(&flat);
        assert_within(
            &window,
            &p.window_ref[s],
            &p.window_bound[s],
            &format!("native window, sequence {s}"),
        );
        // PyTorch's fp32 outputs, from the machine that exported the bundle, fit too: the
        // bundle and the bounds are of one model
        assert_within(
            &p.window[s],
            &p.window_ref[s],
            &p.window_bound[s],
            &format!("pytorch window, sequence {s}"),
        );
        let mut state = mamba.state();
        let mut last = [0.0; 8];
        for (t, row) in seq.iter().enumerate() {
            assert_within(
                &steps.nig[s][t],
                &steps.reference[s][t],
                &steps.bound[s][t],
                &format!("pytorch step {t}, sequence {s}"),
            );
            last = mamba.step(&mut state, row);
            assert_within(
                &last,
                &steps.reference[s][t],
                &steps.bound[s][t],
                &format!("native step {t}, sequence {s}"),
            );
        }
        steps.assert_final_state(s, &state, "native");
        // the window batches the same steps' projections: row by row the same operations
        assert_eq!(
            last, window,
            "native stream against native window, sequence {s}"
        );
    }
}

#[test]
fn a_stale_state_falls_outside_the_bounds() {
    // a step that loses its state update (the state of step 63 not kept) shows at the
    // next checkpoint, step 64, far outside the bound of some output
    let dir = bundle_dir("evc-mamba");
    let bundle = Bundle::load(&dir).expect("bundle");
    let mamba = Mamba::from_bundle(&bundle).expect("weights");
    let p = parity_in(&dir);
    let steps = p.step.as_ref().expect("steps");
    for (s, seq) in p.inputs.iter().enumerate() {
        let mut state = mamba.state();
        for row in &seq[..63] {
            mamba.step(&mut state, row);
        }
        mamba.step(&mut state.clone(), &seq[63]);
        let got = mamba.step(&mut state, &seq[64]);
        let worst = got
            .iter()
            .zip(&steps.reference[s][64])
            .zip(&steps.bound[s][64])
            .map(|((g, r), b)| (f64::from(*g) - r).abs() / b)
            .fold(0.0, f64::max);
        assert!(worst > 3.0, "sequence {s}: only {worst:.2} times the bound");
    }
}

#[test]
fn batched_native_steps_equal_single_steps() {
    let bundle = Bundle::load(&bundle_dir("evc-mamba")).expect("bundle");
    let mamba = Mamba::from_bundle(&bundle).expect("weights");
    let p = parity("evc-mamba");
    // 32 vehicles, each on its own stretch of the two sequences
    let sessions = 32;
    let mut single: Vec<_> = (0..sessions).map(|_| mamba.state()).collect();
    let mut batched: Vec<_> = (0..sessions).map(|_| mamba.state()).collect();
    for t in 0..60 {
        let rows: Vec<&Vec<f32>> = (0..sessions)
            .map(|v| &p.inputs[v % 2][(t + 3 * v) % 250])
            .collect();
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        let mut refs: Vec<&mut _> = batched.iter_mut().collect();
        let out = mamba.step_batch(&mut refs, &flat);
        for (v, row) in rows.iter().enumerate() {
            let one = mamba.step(&mut single[v], row);
            assert_eq!(out[v], one, "vehicle {v}, step {t}");
        }
    }
    assert_eq!(single, batched);
}

#[test]
fn a_state_snapshot_restores_the_stream() {
    let bundle = Bundle::load(&bundle_dir("evc-mamba")).expect("bundle");
    let mamba = Mamba::from_bundle(&bundle).expect("weights");
    let p = parity("evc-mamba");
    let mut a = mamba.state();
    for row in &p.inputs[0][..100] {
        mamba.step(&mut a, row);
    }
    let bytes = a.to_bytes();
    assert_eq!(bytes.len(), a.bytes());
    let mut b = mamba.state();
    b.load_bytes(&bytes).expect("restore");
    for row in &p.inputs[0][100..] {
        assert_eq!(mamba.step(&mut a, row), mamba.step(&mut b, row));
    }
    assert!(
        b.load_bytes(&bytes[1..]).is_err(),
        "a truncated snapshot is refused"
    );
}

#[test]
fn onnx_runtime_matches_pytorch_for_both_bundles() {
    let rt = runtime();
    for dir in parity_bundles(&["evc-mamba", "transformer"])
        .into_iter()
        .chain([conditioned()])
    {
        assert!(
            dir.join("model.json").is_file(),
            "{} is missing",
            dir.display()
        );
        let name = dir.display().to_string();
        let bundle = Bundle::load(&dir).expect("bundle");
        let p = parity_in(&dir);
        let mut window = OnnxWindow::new(&bundle, rt).expect("window.onnx");
        let flat: Vec<f32> = p.inputs.iter().flatten().flatten().copied().collect();
        let out = window.run(&flat).expect("batch of windows");
        assert_eq!(
            out.len(),
            p.window_ref.len(),
            "{name}: one output per window"
        );
        for (s, got) in out.iter().enumerate() {
            assert_within(
                got,
                &p.window_ref[s],
                &p.window_bound[s],
                &format!("{name}: onnx window, sequence {s}"),
            );
        }
        if let Some(steps) = &p.step {
            let mut step = OnnxStep::new(&bundle, rt).expect("step.onnx");
            for (s, seq) in p.inputs.iter().enumerate() {
                let mut state = step.state();
                for (t, row) in seq.iter().enumerate() {
                    let got = step.step(&mut state, row).expect("step");
                    assert_within(
                        &got,
                        &steps.reference[s][t],
                        &steps.bound[s][t],
                        &format!("{name}: onnx step {t}, sequence {s}"),
                    );
                }
                // the ONNX state layout is the native one
                steps.assert_final_state(s, &state, &format!("{name}: onnx"));
            }
        }
    }
}

fn osd(row: &[f32], t: f64) -> OnboardSample {
    let v = |i: usize| f64::from(row[i]);
    OnboardSample {
        t,
        speedometer: v(0),
        steering_wheel_angle: v(1),
        yaw_rate: v(2),
        lateral_acceleration: v(3),
        brake_pressure: v(4),
        wheel_speed_fl: v(5),
        wheel_speed_fr: v(6),
        wheel_speed_rl: v(7),
        wheel_speed_rr: v(8),
    }
}

#[test]
fn the_velocity_source_gives_the_model_output_with_its_variance_parts() {
    let bundle = Arc::new(Bundle::load(&bundle_dir("evc-mamba")).expect("bundle"));
    assert_eq!(
        bundle.meta.inputs.channels[..],
        [
            "speedometer",
            "steering_wheel_angle",
            "yaw_rate",
            "lateral_acceleration",
            "brake_pressure",
            "wheel_speed_fl",
            "wheel_speed_fr",
            "wheel_speed_rl",
            "wheel_speed_rr"
        ],
        "parity rows are in this order"
    );
    let p = parity("evc-mamba");
    let steps = p.step.as_ref().expect("steps");
    for (engine, mode) in [
        (Engine::native(&bundle).expect("native"), Mode::Stream),
        (
            Engine::onnx(&bundle, Mode::Stream, runtime()).expect("onnx"),
            Mode::Stream,
        ),
        (
            Engine::native(&bundle).expect("native"),
            Mode::Window { stride: 1 },
        ),
    ] {
        let inputs = bundle
            .input_map(&Geometry::default())
            .expect("onboard channels only");
        let mut src = Learned::new(bundle.clone(), engine, mode, inputs).expect("source");
        let mut last = None;
        for (t, row) in p.inputs[1].iter().enumerate() {
            let e = src.on_onboard(&osd(row, t as f64 * 0.02));
            assert_eq!(
                e.is_some(),
                t == 249,
                "{mode:?}: an estimate once a window is seen, at {t}"
            );
            last = e.or(last);
        }
        let e = last.expect("estimate");
        // [gamma_x, gamma_y, nu_x, nu_y, alpha_x, alpha_y, beta_x, beta_y] at the last step
        let (r, b) = (&steps.reference[1][249], &steps.bound[1][249]);
        assert!(
            (e.v.x - r[0]).abs() <= b[0] && (e.v.y - r[1]).abs() <= b[1],
            "{mode:?}: {:?} against {r:?} (bounds {b:?})",
            e.v
        );
        // beta / (alpha - 1) with beta and alpha within their bounds, then a few f64
        // roundings
        let parts = e.parts.expect("aleatoric and epistemic");
        let alea = r[6] / (r[4] - 1.0);
        let bound = (b[6] + alea * b[4]) / (r[4] - 1.0 - b[4]) + 4.0 * f64::EPSILON * alea;
        assert!(
            (parts.aleatoric.x - alea).abs() <= bound,
            "{mode:?}: aleatoric {} against {alea} (bound {bound:e})",
            parts.aleatoric.x
        );
        // the total is their f64 sum: one rounding, and two more in this check
        for k in 0..2 {
            let (a, p) = (parts.aleatoric[k], parts.epistemic[k]);
            assert!((e.var[k] - a - p).abs() <= 2.0 * f64::EPSILON * (a.abs() + p.abs()));
        }
        // a state whose count of rows seen is short of the rows it keeps does not load
        // (the window's stride counts from it); the source's own does
        let saved = src.save();
        let mut forged: ciborium::Value = saved.typed().expect("a value");
        for (k, v) in forged.as_map_mut().expect("a map") {
            if k.as_text() == Some("seen") {
                *v = ciborium::Value::from(3);
            }
        }
        let forged = driftless::velocity::SourceState::of(&forged).expect("a state");
        if matches!(mode, Mode::Window { .. }) {
            assert!(src.load(&forged).is_err(), "{mode:?}: 3 seen of 250 kept");
        }
        src.load(&saved).expect("its own state");
        // a NaN input is skipped, not fed to the state
        let mut bad = osd(&p.inputs[1][0], 5.0);
        bad.yaw_rate = f64::NAN;
        assert!(src.on_onboard(&bad).is_none());
    }
}

/// A bundle conditioned on the vehicle (lab `train --derived`): a tiny model trained for
/// seconds on the fixture drives, for the wiring, not the accuracy.
const CONDITIONED: &str = "tests/data/bundles/evc-mamba-derived-tiny";

fn geometry(v: &driftless::drive::Vehicle) -> Geometry {
    Geometry {
        wheelbase_m: v.wheelbase_m,
        cog_to_front_axle_m: v.cog_to_front_axle_m,
        steering_ratio: v.steering_ratio,
        track_rear_m: Some(v.track_rear_m),
    }
}

#[test]
fn a_bundle_conditioned_on_the_vehicle_derives_its_inputs_from_the_drive_as_the_lab_did() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(CONDITIONED);
    let bundle = Arc::new(Bundle::load(&dir).expect("bundle"));
    assert_eq!(
        bundle.meta.inputs.channels[9..],
        ["steer_curvature", "wheel_yaw_rate", "kinematic_vy"]
    );
    let p = parity_in(&dir);
    let drive = driftless::drive::Drive::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives/sim-s21-000"),
    )
    .expect("fixture drive");
    let onboard = drive.onboard.as_ref().expect("onboard samples");
    let g = geometry(&drive.meta.vehicle);
    let inputs = bundle.input_map(&g).expect("the drive has the geometry");
    // parity.json's first sequence is 250 consecutive rows of this drive: find them by the
    // onboard columns, then every derived column must be what the lab computed
    let seq = &p.inputs[0];
    let start = onboard
        .iter()
        .position(|s| inputs.values(s)[..9] == seq[0][..9])
        .expect("the parity sequence comes from this drive");
    for (row, s) in seq.iter().zip(&onboard[start..start + 250]) {
        let got = inputs.values(s);
        assert_eq!(got[..9], row[..9]);
        // both sides evaluate the formula in f64 and round once to f32: a last-bit
        // difference of the f64 tan can move the rounding by one f32 ulp, no more
        for (a, b) in got[9..].iter().zip(&row[9..]) {
            assert!(
                (a - b).abs() <= b.abs() * f32::EPSILON,
                "derived input {a} against the lab's {b} at t = {}",
                s.t
            );
        }
    }
    // the source on the drive's samples gives the model's output at the sequence's end
    let steps = p.step.as_ref().expect("steps");
    let mut src = Learned::new(
        bundle.clone(),
        Engine::native(&bundle).expect("native"),
        Mode::Stream,
        inputs,
    )
    .expect("source");
    let mut last = None;
    for s in &onboard[start..start + 250] {
        last = src.on_onboard(s).or(last);
    }
    let e = last.expect("an estimate after a window");
    let (r, b) = (&steps.reference[0][249], &steps.bound[0][249]);
    assert!(
        (e.v.x - r[0]).abs() <= b[0] && (e.v.y - r[1]).abs() <= b[1],
        "{:?} against {r:?} (bounds {b:?})",
        e.v
    );

    // without the geometry it is made of, no source: the error names the field
    let models = dir.parent().expect("bundles folder").to_path_buf();
    let registry = driftless::velocity::registry::SourceRegistry::new(
        driftless::velocity::registry::LearnedOptions {
            models,
            ..Default::default()
        },
    );
    let method = "evc-mamba:evc-mamba-derived-tiny";
    let no_track = Geometry {
        track_rear_m: None,
        ..g
    };
    match registry.make(method, &no_track) {
        Err(e) => assert!(e.to_string().contains("track_rear_m"), "{e}"),
        Ok(_) => panic!("a source without the vehicle's track"),
    }
    registry.make(method, &g).expect("a source for the vehicle");
}

#[test]
fn stream_mode_needs_a_mamba_bundle() {
    let dir = bundle_dir("transformer");
    let bundle = Arc::new(Bundle::load(&dir).expect("bundle"));
    assert!(
        Mamba::from_bundle(&bundle).is_err(),
        "no native Transformer"
    );
    let engine = Engine::onnx(&bundle, Mode::Window { stride: 1 }, runtime()).expect("window");
    let inputs = bundle
        .input_map(&Geometry::default())
        .expect("onboard channels only");
    assert!(Learned::new(bundle.clone(), engine, Mode::Stream, inputs).is_err());
    assert!(
        OnnxStep::new(&bundle, runtime()).is_err(),
        "a Transformer bundle has no step.onnx"
    );
}

#[test]
fn a_source_state_loads_only_into_the_model_that_saved_it() {
    let dir = bundle_dir("evc-mamba");
    let bundle = Arc::new(Bundle::load(&dir).expect("bundle"));
    // the same weights under another name and with other error models: the same model
    let renamed = tempfile::tempdir().expect("tmp");
    let changed = tempfile::tempdir().expect("tmp");
    for d in [renamed.path(), changed.path()] {
        for f in ["model.json", "weights.safetensors"] {
            std::fs::copy(dir.join(f), d.join(f)).expect("copy");
        }
    }
    let mut meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("model.json")).expect("read"))
            .expect("json");
    meta["name"] = "renamed".into();
    std::fs::write(renamed.path().join("model.json"), meta.to_string()).expect("write");
    // one weight's last byte changed: another model of the same shape
    let mut weights = std::fs::read(dir.join("weights.safetensors")).expect("read");
    let last = weights.len() - 1;
    weights[last] ^= 1;
    std::fs::write(changed.path().join("weights.safetensors"), weights).expect("write");
    let source = |b: Arc<Bundle>| {
        let inputs = b.input_map(&Geometry::default()).expect("inputs");
        let engine = Engine::native(&b).expect("native");
        Learned::new(b, engine, Mode::Stream, inputs).expect("source")
    };
    let p = parity("evc-mamba");
    let mut a = source(bundle.clone());
    for (t, row) in p.inputs[1][..50].iter().enumerate() {
        a.on_onboard(&osd(row, t as f64 * 0.02));
    }
    let saved = a.save();
    let same = Arc::new(Bundle::load(renamed.path()).expect("renamed"));
    let other = Arc::new(Bundle::load(changed.path()).expect("changed"));
    assert_eq!(same.fingerprint, bundle.fingerprint);
    assert_ne!(other.fingerprint, bundle.fingerprint);
    source(same).load(&saved).expect("the same model");
    let e = source(other).load(&saved).expect_err("another model");
    assert!(e.contains("another model"), "{e}");
}
