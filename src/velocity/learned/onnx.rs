//! ONNX Runtime backend through `ort` (loaded at run time from
//! `libonnxruntime.so.1.31.1`: `scripts/fetch-onnxruntime` puts it in
//! `target/onnxruntime/`). Runs any bundle's `window.onnx` and Mamba's `step.onnx`.
//!
//! `ort` panics if its library is missing when first used, so every entry point here goes
//! through [`OnnxRuntime::get`], which loads the library explicitly and turns a missing or
//! wrong library into a [`ModelError::Onnx`] naming the path.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::TensorRef;

use super::bundle::{Bundle, ModelError};
use super::native::MambaState;

/// The library file name `ort` 2.0.0-rc.15 (`api-31`) is built against.
pub const LIBRARY: &str = "libonnxruntime.so.1.31.1";

/// The loaded ONNX Runtime (one environment per process).
pub struct OnnxRuntime {
    /// The library file in use.
    pub library: PathBuf,
    environment: ort::environment::Environment,
}

impl std::fmt::Debug for OnnxRuntime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxRuntime")
            .field("library", &self.library)
            .finish()
    }
}

static RUNTIME: OnceLock<Result<OnnxRuntime, String>> = OnceLock::new();

fn onnx<E: std::fmt::Display>(what: &str) -> impl FnOnce(E) -> ModelError + '_ {
    move |e| ModelError::Onnx(format!("{what}: {e}"))
}

impl OnnxRuntime {
    /// Where the library is looked for: `explicit` or else `$ORT_DYLIB_PATH` (either one,
    /// when given, is the only place), else next to the executable, then `target/onnxruntime/`
    /// of this source tree (where `scripts/fetch-onnxruntime` puts it).
    pub fn candidates(explicit: Option<&Path>) -> Vec<PathBuf> {
        if let Some(p) = explicit {
            return vec![p.to_path_buf()];
        }
        if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
            return vec![PathBuf::from(p)];
        }
        let mut c = Vec::new();
        if let Some(dir) = std::env::current_exe()
            .ok()
            .and_then(|e| e.parent().map(Path::to_path_buf))
        {
            c.push(dir.join(LIBRARY));
        }
        c.push(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("target/onnxruntime")
                .join(LIBRARY),
        );
        c
    }

    /// Loads the library once per process (`explicit` only counts on the first call).
    pub fn get(explicit: Option<&Path>) -> Result<&'static OnnxRuntime, ModelError> {
        RUNTIME
            .get_or_init(|| {
                let candidates = Self::candidates(explicit);
                let Some(library) = candidates.iter().find(|p| p.is_file()).cloned() else {
                    return Err(format!(
                        "{LIBRARY} not found at {}; run scripts/fetch-onnxruntime, or point --onnxruntime or ORT_DYLIB_PATH at the library",
                        candidates
                            .iter()
                            .map(|p| p.display().to_string())
                            .collect::<Vec<_>>()
                            .join(" or ")
                    ));
                };
                let builder = ort::init_from(&library)
                    .map_err(|e| format!("loading {}: {e}", library.display()))?;
                let environment = builder
                    .with_name("driftless")
                    .build()
                    .map_err(|e| format!("{}: {e}", library.display()))?;
                Ok(OnnxRuntime {
                    library,
                    environment,
                })
            })
            .as_ref()
            .map_err(|e| ModelError::Onnx(e.clone()))
    }

    fn session(&self, graph: &[u8], what: &str) -> Result<Session, ModelError> {
        Session::builder(&self.environment)
            .map_err(onnx(what))?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(onnx(what))?
            .with_intra_threads(1)
            .map_err(onnx(what))?
            .commit_from_memory(graph)
            .map_err(onnx(what))
    }
}

fn nig(
    outputs: &ort::session::SessionOutputs<'_>,
    what: &str,
    batch: usize,
) -> Result<Vec<[f32; 8]>, ModelError> {
    let (shape, data) = outputs["nig"]
        .try_extract_tensor::<f32>()
        .map_err(onnx(what))?;
    if data.len() != batch * 8 {
        return Err(ModelError::Onnx(format!(
            "{what}: output nig has shape {shape:?}, expected [{batch}, 8]"
        )));
    }
    Ok(data
        .chunks_exact(8)
        .map(|c| [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])
        .collect())
}

/// `window.onnx`: `osd [batch, L, m]` -> `nig [batch, 8]`.
pub struct OnnxWindow {
    session: Session,
    window: usize,
    m: usize,
}

impl std::fmt::Debug for OnnxWindow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxWindow")
            .field("window", &self.window)
            .finish()
    }
}

impl OnnxWindow {
    /// A session on the bundle's window graph.
    pub fn new(bundle: &Bundle, runtime: &OnnxRuntime) -> Result<OnnxWindow, ModelError> {
        let graph = bundle.window_onnx.as_deref().ok_or_else(|| {
            ModelError::invalid(format!("{}/window.onnx", bundle.origin), "missing")
        })?;
        Ok(OnnxWindow {
            session: runtime.session(graph, "window.onnx")?,
            window: bundle.meta.window,
            m: bundle.meta.inputs.channels.len(),
        })
    }

    /// NIG parameters of each window in `rows` (`[batch, L, m]`, oldest first).
    pub fn run(&mut self, rows: &[f32]) -> Result<Vec<[f32; 8]>, ModelError> {
        let per = self.window * self.m;
        if rows.is_empty() || !rows.len().is_multiple_of(per) {
            return Err(ModelError::Onnx(format!(
                "window.onnx: {} values, not a multiple of {per}",
                rows.len()
            )));
        }
        let batch = rows.len() / per;
        let input = TensorRef::from_array_view(([batch, self.window, self.m], rows))
            .map_err(onnx("window.onnx input"))?;
        let outputs = self
            .session
            .run(ort::inputs!["osd" => input])
            .map_err(onnx("window.onnx"))?;
        nig(&outputs, "window.onnx", batch)
    }
}

/// `step.onnx`: one sample and the state in, NIG parameters and the new state out.
pub struct OnnxStep {
    session: Session,
    layers: usize,
    di: usize,
    k: usize,
    n: usize,
    m: usize,
}

impl std::fmt::Debug for OnnxStep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxStep")
            .field("layers", &self.layers)
            .finish()
    }
}

impl OnnxStep {
    /// A session on the bundle's step graph.
    pub fn new(bundle: &Bundle, runtime: &OnnxRuntime) -> Result<OnnxStep, ModelError> {
        let graph = bundle.step_onnx.as_deref().ok_or_else(|| {
            ModelError::invalid(
                format!("{}/step.onnx", bundle.origin),
                "missing (only Mamba bundles step)",
            )
        })?;
        let h = &bundle.meta.hyper;
        let field = |v: Option<usize>, name: &str| {
            v.ok_or_else(|| {
                ModelError::invalid(
                    format!("{}/model.json: hyper.{name}", bundle.origin),
                    "missing",
                )
            })
        };
        Ok(OnnxStep {
            session: runtime.session(graph, "step.onnx")?,
            layers: h.n_layers,
            di: field(h.d_inner, "d_inner")?,
            k: field(h.d_conv, "d_conv")?,
            n: field(h.d_state, "d_state")?,
            m: bundle.meta.inputs.channels.len(),
        })
    }

    /// A zero state in the graph's layout (the native layout at batch 1).
    pub fn state(&self) -> MambaState {
        MambaState {
            conv: vec![0.0; self.layers * self.di * (self.k - 1)],
            ssm: vec![0.0; self.layers * self.di * self.n],
        }
    }

    /// Advances one vehicle by one raw input row.
    pub fn step(&mut self, state: &mut MambaState, input: &[f32]) -> Result<[f32; 8], ModelError> {
        if input.len() != self.m || state.conv.len() != self.layers * self.di * (self.k - 1) {
            return Err(ModelError::Onnx(
                "step.onnx: input or state of the wrong size".into(),
            ));
        }
        let osd =
            TensorRef::from_array_view(([1, self.m], input)).map_err(onnx("step.onnx osd"))?;
        let conv =
            TensorRef::from_array_view(([self.layers, 1, self.di, self.k - 1], &state.conv[..]))
                .map_err(onnx("step.onnx conv_state"))?;
        let ssm = TensorRef::from_array_view(([self.layers, 1, self.di, self.n], &state.ssm[..]))
            .map_err(onnx("step.onnx ssm_state"))?;
        let outputs = self
            .session
            .run(ort::inputs!["osd" => osd, "conv_state" => conv, "ssm_state" => ssm])
            .map_err(onnx("step.onnx"))?;
        let out = nig(&outputs, "step.onnx", 1)?;
        for (name, dst) in [
            ("conv_state_out", &mut state.conv),
            ("ssm_state_out", &mut state.ssm),
        ] {
            let (_, data) = outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(onnx("step.onnx state"))?;
            if data.len() != dst.len() {
                return Err(ModelError::Onnx(format!(
                    "step.onnx: {name} has {} values, expected {}",
                    data.len(),
                    dst.len()
                )));
            }
            dst.copy_from_slice(data);
        }
        Ok(out[0])
    }
}
