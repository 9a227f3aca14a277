//! `driftless eval`: the paper's evaluation on a data set's split.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use driftless::eval::{
    Backend, Errors, EvalConfig, LearnedOptions, evaluate, fit_consistency, identify_errors,
    identify_gnss_errors, tune_noise, write_report,
};
use driftless::velocity::learned::Mode;

/// Where learned models come from and how they run (`evc-mamba`, `transformer`).
#[derive(Debug, Args)]
pub struct LearnedArgs {
    /// Folder of model bundles by method name; evc-mamba falls back to the embedded one.
    #[arg(long, default_value = "models")]
    models: PathBuf,
    /// Backend of evc-mamba (a method NAME@native or NAME@onnx overrides it).
    #[arg(long, default_value_t = Backend::Native)]
    backend: Backend,
    /// Mamba: state carried per sample (stream) or sequence-to-one windows (window).
    #[arg(long, value_enum, default_value_t = ModeArg::Stream)]
    mode: ModeArg,
    /// Samples between two window inferences (window mode, and the Transformer).
    #[arg(long, default_value_t = 5)]
    window_stride: usize,
    /// Stream mode: samples between two estimates given to the filter (the model still
    /// steps on every sample).
    #[arg(long, default_value_t = driftless::velocity::registry::STREAM_EVERY)]
    stream_every: usize,
    /// The ONNX Runtime library (libonnxruntime.so.1.31.1), if not in the default places.
    #[arg(long)]
    onnxruntime: Option<PathBuf>,
    /// Error models by source name that replace the built-in and bundled ones (the JSON
    /// that `driftless calibrate --json` writes).
    #[arg(long)]
    error_models: Option<PathBuf>,
}

/// The models of a `{source: error_model}` file, and its `gnss` receiver model (one
/// axis for all three).
type ErrorModels = (
    std::collections::BTreeMap<String, driftless::velocity::ErrorModel>,
    Option<driftless::velocity::AxisError>,
);

/// The key of a calibration file under which `--consistency` lists its fits per source.
const CONSISTENCY_KEY: &str = "consistency";

/// A `{source: error_model, "gnss": axis}` file; every model checked, the error names
/// the source and field.
pub(super) fn read_error_models(path: &std::path::Path) -> anyhow::Result<ErrorModels> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut map: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    // what `calibrate --consistency` found, not a model
    map.remove(CONSISTENCY_KEY);
    let gnss = match map.remove("gnss") {
        None => None,
        Some(v) => {
            let a: driftless::velocity::AxisError = serde_json::from_value(v)
                .with_context(|| format!("parsing {}: gnss", path.display()))?;
            driftless::velocity::ErrorModel { vx: a, vy: a }
                .check()
                .map_err(|e| anyhow::anyhow!("{}: gnss: {e}", path.display()))?;
            Some(a)
        }
    };
    let mut models = std::collections::BTreeMap::new();
    for (name, v) in map {
        let m: driftless::velocity::ErrorModel = serde_json::from_value(v)
            .with_context(|| format!("parsing {}: {name}", path.display()))?;
        m.check()
            .map_err(|e| anyhow::anyhow!("{}: {name}.{e}", path.display()))?;
        models.insert(name, m);
    }
    Ok((models, gnss))
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum ModeArg {
    Stream,
    Window,
}

impl LearnedArgs {
    /// The library's options.
    pub fn options(&self) -> anyhow::Result<LearnedOptions> {
        anyhow::ensure!(self.window_stride > 0, "--window-stride must be at least 1");
        let (overrides, gnss) = match &self.error_models {
            None => Default::default(),
            Some(path) => read_error_models(path)?,
        };
        Ok(LearnedOptions {
            models: self.models.clone(),
            backend: self.backend,
            mode: match self.mode {
                ModeArg::Stream => Mode::Stream,
                ModeArg::Window => Mode::Window {
                    stride: self.window_stride,
                },
            },
            window_stride: self.window_stride,
            stream_every: self.stream_every.max(1),
            onnxruntime: self.onnxruntime.clone(),
            error_models: true,
            error_model_overrides: overrides,
            gnss_error_model: gnss,
        })
    }
}

/// Arguments of `driftless eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Data set folder (drive folders and split.json).
    #[arg(long)]
    data: PathBuf,
    /// Which split of split.json.
    #[arg(long, default_value = "test")]
    split: String,
    /// Velocity sources to compare: none, kinematic, correvit, evc-mamba, transformer (a
    /// learned one may end in @native or @onnx).
    #[arg(long, value_delimiter = ',', default_value = "none,kinematic,correvit")]
    methods: Vec<String>,
    /// Outage durations (s).
    #[arg(long, value_delimiter = ',', default_value = "120,300,600")]
    outages: Vec<f64>,
    /// Non-overlapping outage windows per duration, over the split's drives.
    #[arg(long, default_value_t = 5)]
    scenarios: usize,
    /// Seconds of GNSS after the standstill (and between windows) before an outage.
    #[arg(long, default_value_t = 60.0)]
    converge: f64,
    /// Start every session this many seconds into its drive (in motion); the outage
    /// windows are planned from there, and the same windows from sessions started at
    /// the drive's beginning are reported beside them (`drift_from_start`).
    #[arg(long, default_value_t = 0.0, value_parser = non_negative)]
    skip: f64,
    /// With --skip: every session starts with the calibration a session over the drive
    /// before the skip learned (scale, mounting angle, bias and noise of its sources), as
    /// the server starts a vehicle's next session from its last one's.
    #[arg(long, requires = "skip")]
    calibrated: bool,
    /// Every session starts with the calibration a session over the whole of the
    /// previous drive of its vehicle (`vehicle.id` in drive.json, the data set's drive
    /// before it by name) learned: a vehicle's next drive as the server starts it.
    #[arg(long, conflicts_with = "calibrated")]
    calibrated_by_vehicle: bool,
    /// At most this many outage windows per drive and duration (1: only the first,
    /// after --converge s of GNSS at the drive's start).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    windows_per_drive: Option<u64>,
    /// Factor on the filter's accelerometer white noise (from `driftless tune`).
    #[arg(long, default_value_t = 1.0)]
    accel_noise_scale: f64,
    /// Factor on the filter's gyro white noise (from `driftless tune`).
    #[arg(long, default_value_t = 1.0)]
    gyro_noise_scale: f64,
    /// Prior standard deviation of the velocity scale-factor state for every method
    /// (default: each source's own; 0 holds the scale fixed, an ablation).
    #[arg(long, value_parser = non_negative)]
    velocity_scale_std: Option<f64>,
    /// How the sources' errors reach the filter: their identified error models
    /// (recalibrated sigmas, the correlated part in the filter), recalibrated but white,
    /// or the raw sigmas taken as white (the ablation of docs/filter.md).
    #[arg(long, default_value_t = Errors::Identified)]
    errors: Errors,
    /// Sources each method falls back to when the source monitor suspends it, as the
    /// server's `fallback` (an empty value: none).
    #[arg(long, value_delimiter = ',', default_value = "kinematic")]
    fallback: Vec<String>,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the report folder here: report.md, report.json and the figures (SVG, PNG).
    #[arg(long)]
    report: Option<PathBuf>,
    #[command(flatten)]
    learned: LearnedArgs,
}

/// Arguments of `driftless tune`.
#[derive(Debug, Args)]
pub struct TuneArgs {
    /// Data set folder (drive folders and split.json).
    #[arg(long)]
    data: PathBuf,
    /// Which split to refine on (never the test split's numbers that you report).
    #[arg(long, default_value = "validation")]
    split: String,
    /// Outage durations (s).
    #[arg(long, value_delimiter = ',', default_value = "120")]
    outages: Vec<f64>,
    /// Windows per duration.
    #[arg(long, default_value_t = 5)]
    scenarios: usize,
    /// Seconds of GNSS before each outage.
    #[arg(long, default_value_t = 60.0)]
    converge: f64,
    /// Factors on the accelerometer white noise to try.
    #[arg(long, value_delimiter = ',', default_value = "0.5,1,2,4,8")]
    accel_scales: Vec<f64>,
    /// Factors on the gyro white noise to try.
    #[arg(long, value_delimiter = ',', default_value = "0.5,1,2,4,8")]
    gyro_scales: Vec<f64>,
    /// Write every point and the best as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Arguments of `driftless calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Data set folder (drive folders and split.json).
    #[arg(long)]
    data: PathBuf,
    /// Which splits to identify on, comma-separated (never a test split): the
    /// validation split, or every split but test of a data set set aside for it.
    #[arg(long, value_delimiter = ',', default_value = "validation")]
    split: Vec<String>,
    /// Velocity sources (with a sigma) to identify.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "kinematic,correvit,evc-mamba"
    )]
    methods: Vec<String>,
    /// Write the models as JSON here (`{method: error_model}`).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also write each learned model's into its bundle's model.json (`error_model`),
    /// under --models.
    #[arg(long)]
    write_bundles: bool,
    /// Also identify the GNSS receiver's error model (`gnss` in the JSON).
    #[arg(long)]
    gnss: bool,
    /// Then scale each source's correlated variance down (or up) to the least
    /// conservative model that still holds the truth in GNSS outages (--outages) on the
    /// same drives: nominal 2-sigma containment at every duration, misleading
    /// information at most 1e-3 (`fit_consistency`; six evaluations per ray of
    /// --vy-ratios and source).
    #[arg(long)]
    consistency: bool,
    /// Outage windows per duration for --consistency (with 5 the kinematic fit on the 24
    /// seed-2 drives missed a tail that 10 show).
    #[arg(long, default_value_t = 10)]
    scenarios: usize,
    /// Outage durations (s) for --consistency.
    #[arg(long, value_delimiter = ',', default_value = "120,300,600")]
    outages: Vec<f64>,
    /// Seconds of GNSS before each outage for --consistency.
    #[arg(long, default_value_t = 60.0)]
    converge: f64,
    /// For --consistency: the rays of the fit, the cross-track factor as a multiple of
    /// the along-track one (a bisection along each, six evaluations per ray; 1: one
    /// factor for both axes).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    vy_ratios: Vec<f64>,
    #[command(flatten)]
    learned: LearnedArgs,
}

/// Identifies the sources' error models and prints them.
pub fn calibrate(args: CalibrateArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        !args.split.iter().any(|s| s == "test"),
        "error models are identified on the validation split, never on the test split"
    );
    let mut dirs = Vec::new();
    for split in &args.split {
        dirs.extend(split_dirs(&args.data, split)?);
    }
    let refs: Vec<&std::path::Path> = dirs.iter().map(|d| d.as_path()).collect();
    let learned = args.learned.options()?;
    let mut out = serde_json::Map::new();
    let mut fits = serde_json::Map::new();
    for method in &args.methods {
        let Some(mut model) = identify_errors(&refs, method, &learned)? else {
            eprintln!("calibrate: {method}: no sigmas or too little data, skipped");
            continue;
        };
        let mut consistency = None;
        if args.consistency {
            let config = EvalConfig {
                scenarios: args.scenarios,
                outages: args.outages.clone(),
                converge: args.converge,
                learned: learned.clone(),
                ..EvalConfig::standard(vec![method.clone()])
            };
            let fit = fit_consistency(&refs, method, &model, &config, 5, &args.vy_ratios, |p| {
                let per: Vec<String> = p
                    .per_duration
                    .iter()
                    .map(|c| format!("{:.1}", 100.0 * c))
                    .collect();
                eprintln!(
                    "calibrate: {method}: correlated variance x{:.3} (v_x), x{:.3} (v_y): 2-sigma containment {} %, misleading {:.4}{}",
                    p.factor_vx,
                    p.factor_vy,
                    per.join(" / "),
                    p.misleading_rate,
                    if p.holds() { "" } else { " (does not hold)" }
                )
            });
            let (best, points) = fit?;
            match &best {
                Some(b) => model = model.with_correlated_scales(b.factor_vx, b.factor_vy),
                None => eprintln!(
                    "calibrate: {method}: no factor up to 10 holds the truth on these drives; the identified model kept"
                ),
            }
            let fit = serde_json::json!({
                "factor_vx": best.as_ref().map(|b| b.factor_vx),
                "factor_vy": best.as_ref().map(|b| b.factor_vy),
                "vy_ratios": args.vy_ratios,
                "best": best,
                "points": points,
            });
            fits.insert(method.clone(), fit.clone());
            consistency = Some(fit);
        }
        for (axis, a) in [("vx", model.vx), ("vy", model.vy)] {
            println!(
                "{method} {axis}: sigma x{:.3}; in the filter variance x{:.3}, {:.0} % correlated over {:.2} s",
                a.sigma_scale,
                a.variance_scale,
                100.0 * a.correlated,
                a.tau_s
            );
        }
        if args.write_bundles && matches!(method.as_str(), "evc-mamba" | "transformer") {
            let path = learned.models.join(method).join("model.json");
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            let mut doc: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("parsing {}", path.display()))?;
            let obj = doc
                .as_object_mut()
                .with_context(|| format!("{}: not an object", path.display()))?;
            let mut entry = serde_json::to_value(model)?;
            if let Some(e) = entry.as_object_mut() {
                e.insert(
                    "identified_on".into(),
                    serde_json::json!({
                        "data": args.data.file_name().map(|n| n.to_string_lossy()),
                        "splits": args.split,
                        "drives": dirs.len(),
                        "consistency": consistency,
                    }),
                );
            }
            obj.insert("error_model".into(), entry);
            std::fs::write(&path, serde_json::to_string_pretty(&doc)? + "\n")
                .with_context(|| format!("writing {}", path.display()))?;
            eprintln!("calibrate: wrote {}", path.display());
        }
        out.insert(method.clone(), serde_json::to_value(model)?);
    }
    if args.gnss {
        match identify_gnss_errors(&dirs.iter().map(|d| d.as_path()).collect::<Vec<_>>())? {
            None => eprintln!("calibrate: gnss: no fixes with truth, skipped"),
            Some(a) => {
                println!(
                    "gnss (every axis): variance x{:.3}, {:.0} % correlated over {:.2} s",
                    a.variance_scale,
                    100.0 * a.correlated,
                    a.tau_s
                );
                out.insert("gnss".into(), serde_json::to_value(a)?);
            }
        }
    }
    if !fits.is_empty() {
        out.insert(CONSISTENCY_KEY.into(), fits.into());
    }
    if let Some(path) = args.json {
        std::fs::write(&path, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The drive folders of a split.
pub(super) fn split_dirs(data: &std::path::Path, split: &str) -> anyhow::Result<Vec<PathBuf>> {
    let split_file = data.join("split.json");
    let text = std::fs::read_to_string(&split_file)
        .with_context(|| format!("reading {}", split_file.display()))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", split_file.display()))?;
    let names = doc
        .get(split)
        .and_then(|v| v.as_array())
        .with_context(|| format!("{}: no split {split:?}", split_file.display()))?;
    let dirs: Vec<PathBuf> = names
        .iter()
        .filter_map(|n| n.as_str())
        .map(|n| data.join(n))
        .collect();
    anyhow::ensure!(
        !dirs.is_empty(),
        "{}: split {split:?} is empty",
        split_file.display()
    );
    Ok(dirs)
}

fn non_negative(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("{s:?} is not a number >= 0")),
    }
}

/// Refines the filter's IMU white noise on a split and prints the best factors.
pub fn tune(args: TuneArgs) -> anyhow::Result<()> {
    let dirs = split_dirs(&args.data, &args.split)?;
    let refs: Vec<&std::path::Path> = dirs.iter().map(|d| d.as_path()).collect();
    let base = EvalConfig {
        methods: vec!["none".into()],
        outages: args.outages,
        scenarios: args.scenarios,
        converge: args.converge,
        noise_scale: [1.0, 1.0],
        skip: 0.0,
        calibrated: false,
        calibrated_by_vehicle: false,
        windows_per_drive: None,
        velocity_scale_std: None,
        errors: Errors::Identified,
        velocity_table: true,
        fallback: Vec::new(),
        learned: LearnedOptions::default(),
    };
    let (best, points) = tune_noise(&refs, &base, &args.accel_scales, &args.gyro_scales, |p| {
        eprintln!(
            "tune: accel x{} gyro x{}: drift {:.2} m, 2-sigma containment {:.1} %",
            p.accel_scale,
            p.gyro_scale,
            p.drift_mean,
            100.0 * p.containment_2sigma
        )
    })?;
    println!(
        "best: --accel-noise-scale {} --gyro-noise-scale {} (2-sigma containment {:.1} %, target 86.5 %; drift {:.2} m)",
        best.accel_scale,
        best.gyro_scale,
        100.0 * best.containment_2sigma,
        best.drift_mean
    );
    if let Some(path) = args.json {
        let doc = serde_json::json!({ "best": best, "points": points });
        std::fs::write(&path, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Runs the evaluation and prints its tables.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let dirs = split_dirs(&args.data, &args.split)?;
    let refs: Vec<&std::path::Path> = dirs.iter().map(|d| d.as_path()).collect();
    let config = EvalConfig {
        methods: args.methods,
        outages: args.outages,
        scenarios: args.scenarios,
        converge: args.converge,
        noise_scale: [args.accel_noise_scale, args.gyro_noise_scale],
        skip: args.skip,
        calibrated: args.calibrated,
        calibrated_by_vehicle: args.calibrated_by_vehicle,
        windows_per_drive: args.windows_per_drive.map(|k| k as usize),
        velocity_scale_std: args.velocity_scale_std,
        errors: args.errors,
        velocity_table: true,
        fallback: args
            .fallback
            .into_iter()
            .filter(|f| !f.is_empty())
            .collect(),
        learned: args.learned.options()?,
    };
    let report = evaluate(&refs, &config, |what| eprintln!("eval: {what}"))?;
    println!("{}", report.markdown());
    if let Some(path) = args.json {
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(dir) = args.report {
        for file in write_report(&report, &dir)? {
            eprintln!("eval: wrote {}", file.display());
        }
    }
    Ok(())
}
