//! Velocity sources by name (`none`, `kinematic`, `correvit`, `evc-mamba`,
//! `transformer`, a learned one optionally `NAME@native` / `NAME@onnx`), with the learned
//! bundles loaded once and shared: what `driftless eval` and the server build sessions
//! from.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, RwLock};

use super::learned::{Architecture, Bundle, Engine, Learned, Mamba, Mode, ModelError, OnnxRuntime};
use super::{
    AxisError, ErrorModel, External, Kinematic, KinematicParams, NoCorrection, Recalibrated,
    VelocitySource,
};

/// Why a source could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// Not a source this build knows.
    #[error(
        "unknown velocity source {0:?} (none, kinematic, correvit, evc-mamba, transformer; a learned one may end in @native or @onnx)"
    )]
    Unknown(String),
    /// The vehicle lacks what the source needs (the kinematic source, or a bundle with
    /// channels derived from the geometry).
    #[error("the velocity source needs the vehicle's {0}")]
    Geometry(&'static str),
    /// No bundle of that name under the models folder (the name only: a client is not
    /// told the server's paths).
    #[error("no model bundle for {0} under the models folder")]
    NoBundle(String),
    /// A learned model could not be loaded or run.
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// The longest source name, bundle and backend included (bytes).
const MAX_NAME: usize = 128;

/// A client's string for an error message: at most 64 characters, the rest elided.
pub fn shown(s: &str) -> String {
    let mut out: String = s.chars().take(64).collect();
    if out.len() < s.len() {
        out.push('…');
    }
    out
}

/// Stream mode's default: a velocity update every 5th onboard sample (10 Hz). Chosen on
/// the validation split by the 10-minute drift (`docs/learned.md`): with the filter's
/// scale-factor state, 1, 5, 10, 20 gave 1.19, 0.96, 1.09, 1.16 m.
pub const STREAM_EVERY: usize = 5;

/// One axis of a built-in error model.
const fn axis(sigma_scale: f64, variance_scale: f64, correlated: f64, tau_s: f64) -> AxisError {
    AxisError {
        sigma_scale,
        variance_scale,
        correlated,
        tau_s,
    }
}

/// The kinematic source's error model, identified on the drives set aside for it: every
/// drive but the test split's of the seed-2 simulated data set, 24 drives that no model
/// was trained, selected or tested on (`driftless calibrate --consistency`,
/// `docs/filter.md`): the correlated variance of the autocorrelation fit (variance
/// x0.0332 and x0.125, 87 % and 77 % correlated) times 0.649, the least conservative
/// factor that still held the truth in the outages of those drives. Its sigmas are wide: the filter's
/// gain keeps them (the design), its actual covariance takes these.
pub const KINEMATIC_ERRORS: ErrorModel = ErrorModel {
    vx: axis(0.692, 0.0230, 0.818, 2.32),
    vy: axis(0.331, 0.0912, 0.691, 21.5),
};

/// The Correvit's error model, identified as [`KINEMATIC_ERRORS`] (correlated variance
/// x0.049): its `v_y` error is the sensor's mounting angle times the speed, constant
/// over a drive (the longest correlation time the fit allows), and the filter's
/// mounting-angle state takes most of it out (before the consistency fit: variance
/// x0.306, 93 % correlated).
pub const CORREVIT_ERRORS: ErrorModel = ErrorModel {
    vx: axis(0.389, 0.0416, 0.0002, 5.4),
    vy: axis(0.575, 0.0351, 0.394, 500.0),
};

/// Which backend runs a learned model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The pure-Rust Mamba (Mamba bundles only).
    Native,
    /// ONNX Runtime (`step.onnx` in stream mode, `window.onnx` in window mode).
    Onnx,
}

impl Backend {
    /// Its name in configuration, flags and `NAME@backend` methods.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Native => "native",
            Backend::Onnx => "onnx",
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Backend {
    type Err = String;

    fn from_str(s: &str) -> Result<Backend, String> {
        [Backend::Native, Backend::Onnx]
            .into_iter()
            .find(|b| b.name() == s)
            .ok_or_else(|| format!("unknown backend {s:?}: native or onnx"))
    }
}

/// Where learned models come from and how they run.
#[derive(Debug, Clone)]
pub struct LearnedOptions {
    /// Folder holding bundles by name (`<dir>/evc-mamba`, `<dir>/transformer`);
    /// `evc-mamba` falls back to the embedded default bundle when absent.
    pub models: PathBuf,
    /// Backend of Mamba bundles (`NAME@native` or `NAME@onnx` overrides it); the
    /// Transformer always runs in ONNX Runtime.
    pub backend: Backend,
    /// Stream or window mode for Mamba; the Transformer always runs windows.
    pub mode: Mode,
    /// Samples between two window inferences (window mode).
    pub window_stride: usize,
    /// Stream mode: samples between two estimates given to the filter.
    pub stream_every: usize,
    /// ONNX Runtime library, if not found by the default lookup.
    pub onnxruntime: Option<PathBuf>,
    /// Apply each source's identified error model (its recalibrated variances, its
    /// correlated part); false gives the sources as built, which is what
    /// `driftless calibrate` identifies the models from.
    pub error_models: bool,
    /// Error models by source name (`kinematic`, `evc-mamba`, ...) that replace the
    /// built-in or bundled ones (`driftless calibrate --json` writes such a map).
    pub error_model_overrides: BTreeMap<String, ErrorModel>,
    /// The GNSS receiver's error model in place of the built-in one
    /// (`session::GNSS_ERRORS`).
    pub gnss_error_model: Option<AxisError>,
}

impl Default for LearnedOptions {
    fn default() -> Self {
        LearnedOptions {
            models: PathBuf::from("models"),
            backend: Backend::Native,
            mode: Mode::Stream,
            window_stride: 5,
            stream_every: STREAM_EVERY,
            onnxruntime: None,
            error_models: true,
            error_model_overrides: BTreeMap::new(),
            gnss_error_model: None,
        }
    }
}

/// What the kinematic source and a model conditioned on the vehicle need of it (0 or
/// `None`: unknown).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Geometry {
    /// Wheelbase (m).
    pub wheelbase_m: f64,
    /// CoG to front axle (m).
    pub cog_to_front_axle_m: f64,
    /// Steering-wheel to road-wheel ratio, where known.
    pub steering_ratio: Option<f64>,
    /// Rear track width (m), where known.
    pub track_rear_m: Option<f64>,
}

type Loaded = (Arc<Bundle>, Option<Arc<Mamba>>);

/// Makes sources by name; learned bundles are loaded on first use and shared.
#[derive(Debug)]
pub struct SourceRegistry {
    options: LearnedOptions,
    bundles: RwLock<BTreeMap<String, Loaded>>,
}

impl SourceRegistry {
    /// A registry with these options.
    pub fn new(options: LearnedOptions) -> SourceRegistry {
        SourceRegistry {
            options,
            bundles: RwLock::new(BTreeMap::new()),
        }
    }

    /// The options.
    pub fn options(&self) -> &LearnedOptions {
        &self.options
    }

    /// `NAME[:BUNDLE][@backend]` into the source name, the bundle folder name (by default
    /// the source's) and the backend.
    fn parse(&self, method: &str) -> Result<(String, String, Backend), SourceError> {
        if method.len() > MAX_NAME {
            return Err(SourceError::Unknown(shown(method)));
        }
        let (rest, backend) = match method.split_once('@') {
            None => (method, self.options.backend),
            Some((rest, backend)) => (
                rest,
                backend
                    .parse()
                    .map_err(|_| SourceError::Unknown(method.into()))?,
            ),
        };
        let (name, bundle) = rest.split_once(':').unwrap_or((rest, rest));
        // a bundle is a folder name under the models folder, never a path
        if bundle.is_empty()
            || !bundle
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
            || bundle.starts_with('.')
        {
            return Err(SourceError::Unknown(method.into()));
        }
        Ok((name.to_string(), bundle.to_string(), backend))
    }

    fn split(&self, method: &str) -> Result<(String, Backend), SourceError> {
        self.parse(method).map(|(name, _, backend)| (name, backend))
    }

    /// Checks a name and loads what it needs (a bundle, ONNX Runtime), once.
    pub fn prepare(&self, method: &str) -> Result<(), SourceError> {
        let (name, backend) = self.split(method)?;
        if matches!(name.as_str(), "none" | "kinematic" | "correvit") && !method.contains('@') {
            return Ok(());
        }
        if !matches!(name.as_str(), "evc-mamba" | "transformer") {
            return Err(SourceError::Unknown(method.into()));
        }
        let (_, bundle, _) = self.parse(method)?;
        self.loaded(&name, &bundle)?;
        if backend == Backend::Onnx || name == "transformer" {
            OnnxRuntime::get(self.options.onnxruntime.as_deref())?;
        }
        Ok(())
    }

    /// The bundle `bundle` for source `name`, loaded once; its architecture must be the
    /// source's.
    fn loaded(&self, name: &str, bundle_name: &str) -> Result<Loaded, SourceError> {
        let l = self.load(bundle_name)?;
        if l.0.meta.architecture.name() != name {
            return Err(SourceError::Model(
                crate::velocity::learned::ModelError::invalid(
                    format!("{}/model.json: architecture", l.0.origin),
                    format!("{} is not a {name} bundle", l.0.meta.architecture.name()),
                ),
            ));
        }
        Ok(l)
    }

    fn load(&self, bundle_name: &str) -> Result<Loaded, SourceError> {
        if let Some(l) = self
            .bundles
            .read()
            .ok()
            .and_then(|b| b.get(bundle_name).cloned())
        {
            return Ok(l);
        }
        let dir = self.options.models.join(bundle_name);
        let bundle = if dir.join("model.json").is_file() {
            Bundle::load(&dir)?
        } else if bundle_name == "evc-mamba" {
            Bundle::embedded()
        } else {
            tracing::debug!("no bundle at {}", dir.display());
            return Err(SourceError::NoBundle(bundle_name.into()));
        };
        let native = match bundle.meta.architecture {
            Architecture::EvcMamba => Some(Arc::new(Mamba::from_bundle(&bundle)?)),
            Architecture::Transformer => None,
        };
        let loaded = (Arc::new(bundle), native);
        if let Ok(mut b) = self.bundles.write() {
            b.insert(bundle_name.to_string(), loaded.clone());
        }
        Ok(loaded)
    }

    /// A fresh source for one vehicle, under its error model (unless the options turn
    /// the models off).
    pub fn make(
        &self,
        method: &str,
        vehicle: &Geometry,
    ) -> Result<Box<dyn VelocitySource>, SourceError> {
        let (source, model) = self.make_raw(method, vehicle)?;
        let name = self.split(method)?.0;
        let model = self
            .options
            .error_model_overrides
            .get(&name)
            .copied()
            .or(model);
        Ok(match model {
            Some(m) if self.options.error_models => Box::new(Recalibrated::new(source, m)),
            _ => source,
        })
    }

    fn make_raw(
        &self,
        method: &str,
        vehicle: &Geometry,
    ) -> Result<(Box<dyn VelocitySource>, Option<ErrorModel>), SourceError> {
        Ok(match method {
            "none" => (Box::new(NoCorrection), None),
            "kinematic" => {
                let ratio = vehicle
                    .steering_ratio
                    .filter(|r| r.is_finite() && *r > 0.0)
                    .ok_or(SourceError::Geometry("steering_ratio"))?;
                if !(vehicle.wheelbase_m > 0.0 && vehicle.cog_to_front_axle_m.is_finite()) {
                    return Err(SourceError::Geometry("wheelbase_m and cog_to_front_axle_m"));
                }
                (
                    Box::new(Kinematic::new(KinematicParams::new(
                        vehicle.wheelbase_m,
                        vehicle.cog_to_front_axle_m,
                        ratio,
                    ))),
                    Some(KINEMATIC_ERRORS),
                )
            }
            "correvit" => (Box::new(External::default()), Some(CORREVIT_ERRORS)),
            _ => {
                let (name, bundle_name, backend) = self.parse(method)?;
                if !matches!(name.as_str(), "evc-mamba" | "transformer") {
                    return Err(SourceError::Unknown(method.into()));
                }
                let (bundle, native) = self.loaded(&name, &bundle_name)?;
                let window = Mode::Window {
                    stride: self.options.window_stride,
                };
                let runtime = || OnnxRuntime::get(self.options.onnxruntime.as_deref());
                let (engine, mode) = match (&native, backend, self.options.mode) {
                    (Some(m), Backend::Native, Mode::Stream) => {
                        (Engine::Native(m.clone()), Mode::Stream)
                    }
                    (Some(m), Backend::Native, Mode::Window { .. }) => {
                        (Engine::Native(m.clone()), window)
                    }
                    (Some(_), Backend::Onnx, Mode::Stream) => (
                        Engine::onnx(&bundle, Mode::Stream, runtime()?)?,
                        Mode::Stream,
                    ),
                    (Some(_), Backend::Onnx, Mode::Window { .. }) | (None, _, _) => {
                        (Engine::onnx(&bundle, window, runtime()?)?, window)
                    }
                };
                let model = bundle.meta.error_model;
                let inputs = bundle.input_map(vehicle).map_err(SourceError::Geometry)?;
                (
                    Box::new(
                        Learned::new(bundle, engine, mode, inputs)?
                            .with_stream_every(self.options.stream_every),
                    ),
                    model,
                )
            }
        })
    }
}
