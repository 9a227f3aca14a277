//! A learned model as a [`VelocitySource`]: onboard samples in, NIG estimates out.

use std::collections::VecDeque;
use std::sync::Arc;

use super::bundle::{Architecture, Bundle, ModelError};
use super::inputs::InputMap;
use super::native::{Mamba, MambaState};
use super::nig::Nig;
use super::onnx::{OnnxRuntime, OnnxStep, OnnxWindow};
use crate::sensors::OnboardSample;
use crate::velocity::{SourceState, VelocityEstimate, VelocityFrame, VelocitySource};

/// How the model sees the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// State carried from sample to sample (Mamba only): O(1) per estimate, one estimate
    /// per sample once a window's worth of samples has been seen.
    Stream,
    /// The paper's sequence-to-one inference over the last `L` samples, every `stride`
    /// samples.
    Window {
        /// Samples between two estimates.
        stride: usize,
    },
}

/// What runs the network.
pub enum Engine {
    /// The pure-Rust Mamba.
    Native(Arc<Mamba>),
    /// `step.onnx` in ONNX Runtime: stream mode.
    OnnxStep(OnnxStep),
    /// `window.onnx` in ONNX Runtime: window mode.
    OnnxWindow(OnnxWindow),
}

impl Engine {
    /// The native engine for a Mamba bundle.
    pub fn native(bundle: &Bundle) -> Result<Engine, ModelError> {
        Ok(Engine::Native(Arc::new(Mamba::from_bundle(bundle)?)))
    }

    /// An ONNX Runtime engine for `mode`.
    pub fn onnx(bundle: &Bundle, mode: Mode, runtime: &OnnxRuntime) -> Result<Engine, ModelError> {
        Ok(match mode {
            Mode::Stream => Engine::OnnxStep(OnnxStep::new(bundle, runtime)?),
            Mode::Window { .. } => Engine::OnnxWindow(OnnxWindow::new(bundle, runtime)?),
        })
    }
}

/// What of a [`Learned`] changes with each sample, for a mark.
struct Changing {
    rows: VecDeque<Vec<f32>>,
    seen: usize,
    state: MambaState,
    last_t: Option<f64>,
    failures: u64,
}

/// A learned virtual velocity sensor.
pub struct Learned {
    name: &'static str,
    bundle: Arc<Bundle>,
    /// The bundle's channels for this vehicle.
    inputs: InputMap,
    engine: Engine,
    mode: Mode,
    frame: VelocityFrame,
    window: usize,
    /// The last `window` raw input rows (window mode), or just their count (stream).
    rows: VecDeque<Vec<f32>>,
    seen: usize,
    state: MambaState,
    last_t: Option<f64>,
    /// A gap longer than this (s) restarts the model: its inputs assume a steady rate.
    max_gap: f64,
    failures: u64,
    /// Stream mode: an estimate every this many samples (the state advances on all).
    every: usize,
    /// `driftless_inference_seconds` of this source, looked up once: it is recorded at
    /// every onboard sample of every vehicle.
    inference: metrics::Histogram,
}

impl std::fmt::Debug for Learned {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Learned")
            .field("name", &self.name)
            .field("mode", &self.mode)
            .finish()
    }
}

impl Learned {
    /// A source running `bundle` on `engine` in `mode`, fed by `inputs` (the bundle's
    /// channels for one vehicle, [`Bundle::input_map`]). Stream mode needs a Mamba bundle.
    pub fn new(
        bundle: Arc<Bundle>,
        engine: Engine,
        mode: Mode,
        inputs: InputMap,
    ) -> Result<Learned, ModelError> {
        let meta = &bundle.meta;
        if inputs.len() != meta.inputs.channels.len() {
            return Err(ModelError::invalid(
                "inputs",
                format!(
                    "{} inputs for a bundle of {} channels",
                    inputs.len(),
                    meta.inputs.channels.len()
                ),
            ));
        }
        let state = match (&engine, mode) {
            (_, Mode::Window { stride: 0 }) => {
                return Err(ModelError::invalid(
                    "mode",
                    "window stride must be at least 1",
                ));
            }
            (Engine::Native(m), _) => m.state(),
            (Engine::OnnxStep(s), Mode::Stream) => s.state(),
            (Engine::OnnxWindow(_), Mode::Window { .. }) => MambaState {
                conv: Vec::new(),
                ssm: Vec::new(),
            },
            _ => {
                return Err(ModelError::invalid(
                    "mode",
                    "the engine was built for the other mode",
                ));
            }
        };
        if mode == Mode::Stream && meta.architecture != Architecture::EvcMamba {
            return Err(ModelError::invalid(
                format!("{}/model.json: architecture", bundle.origin),
                format!(
                    "{} has no recurrent state: use window mode",
                    meta.architecture.name()
                ),
            ));
        }
        let name = meta.architecture.name();
        Ok(Learned {
            name,
            frame: meta.frame(),
            window: meta.window,
            max_gap: 5.0 / meta.sample_rate_hz,
            bundle,
            inputs,
            engine,
            mode,
            rows: VecDeque::new(),
            seen: 0,
            state,
            last_t: None,
            failures: 0,
            every: 1,
            inference: metrics::histogram!("driftless_inference_seconds", "source" => name),
        })
    }

    /// Stream mode: give an estimate every `n` samples only (the state still advances
    /// on every sample). The filter takes each estimate as independent; the model's
    /// errors are correlated over seconds, so fewer updates keep it from trusting a
    /// biased stretch `n` times over.
    pub fn with_stream_every(mut self, n: usize) -> Learned {
        self.every = n.max(1);
        self
    }

    /// Inferences that failed (a backend error or invalid NIG parameters); no estimate
    /// is made from them.
    pub fn failures(&self) -> u64 {
        self.failures
    }

    /// The recurrent state (stream mode).
    pub fn state(&self) -> &MambaState {
        &self.state
    }

    fn infer(&mut self, input: &[f32]) -> Result<Option<[f32; 8]>, ModelError> {
        match (self.mode, &mut self.engine) {
            (Mode::Stream, Engine::Native(m)) => Ok(Some(m.step(&mut self.state, input))),
            (Mode::Stream, Engine::OnnxStep(s)) => s.step(&mut self.state, input).map(Some),
            (Mode::Window { stride }, engine) => {
                if self.rows.len() == self.window {
                    self.rows.pop_front();
                }
                self.rows.push_back(input.to_vec());
                if self.rows.len() < self.window
                    || !(self.seen - self.window).is_multiple_of(stride)
                {
                    return Ok(None);
                }
                let flat: Vec<f32> = self.rows.iter().flatten().copied().collect();
                match engine {
                    Engine::Native(m) => Ok(Some(m.window(&flat))),
                    Engine::OnnxWindow(w) => Ok(w.run(&flat)?.first().copied()),
                    // `Learned::new` pairs engines and modes
                    Engine::OnnxStep(_) => Err(ModelError::invalid("mode", "no window engine")),
                }
            }
            (Mode::Stream, Engine::OnnxWindow(_)) => {
                Err(ModelError::invalid("mode", "no step engine"))
            }
        }
    }
}

impl VelocitySource for Learned {
    fn name(&self) -> &'static str {
        self.name
    }

    fn on_onboard(&mut self, s: &OnboardSample) -> Option<VelocityEstimate> {
        let input = self.inputs.values(s);
        if input.iter().any(|v| !v.is_finite()) {
            return None;
        }
        if self
            .last_t
            .is_some_and(|t| s.t - t > self.max_gap || s.t < t)
        {
            self.reset();
        }
        self.last_t = Some(s.t);
        self.seen += 1;
        let started = std::time::Instant::now();
        let inferred = self.infer(&input);
        self.inference.record(started.elapsed().as_secs_f64());
        match inferred {
            Ok(Some(out)) => {
                // a stream needs a window's worth of samples before its state means much
                if self.seen < self.window {
                    return None;
                }
                if self.mode == Mode::Stream
                    && !(self.seen - self.window).is_multiple_of(self.every)
                {
                    return None;
                }
                let nig = Nig::from_output(&out);
                if nig.is_valid() {
                    Some(nig.estimate(s.t, self.frame))
                } else {
                    self.failures += 1;
                    None
                }
            }
            Ok(None) => None,
            Err(e) => {
                self.failures += 1;
                tracing::warn!("{}: inference failed: {e}", self.name);
                None
            }
        }
    }

    fn onboard_delay_allowed(&self) -> Option<f64> {
        self.bundle.meta.onboard_delay_s
    }

    fn save(&self) -> SourceState {
        // the recurrent state packed: thousands of numbers in every snapshot, as bytes
        #[derive(serde::Serialize)]
        struct Saving<'a> {
            #[serde(with = "crate::packed::f32s")]
            conv: &'a [f32],
            #[serde(with = "crate::packed::f32s")]
            ssm: &'a [f32],
            rows: &'a VecDeque<Vec<f32>>,
            seen: usize,
            last_t: Option<f64>,
            model: &'a str,
        }
        SourceState::of(&Saving {
            conv: &self.state.conv,
            ssm: &self.state.ssm,
            rows: &self.rows,
            seen: self.seen,
            last_t: self.last_t,
            model: &self.bundle.fingerprint,
        })
        .unwrap_or_else(|e| {
            // numbers only: this does not happen, and a state of none fails the load
            tracing::error!("{}: {e}", self.name);
            SourceState::NONE
        })
    }

    fn load(&mut self, v: &SourceState) -> Result<(), String> {
        #[derive(serde::Deserialize)]
        struct Saved {
            #[serde(with = "crate::packed::f32s")]
            conv: Vec<f32>,
            #[serde(with = "crate::packed::f32s")]
            ssm: Vec<f32>,
            rows: VecDeque<Vec<f32>>,
            seen: usize,
            last_t: Option<f64>,
            /// The model's [`Bundle::fingerprint`] (absent in snapshots from before it).
            #[serde(default)]
            model: Option<String>,
        }
        let s: Saved = v.typed().map_err(|e| format!("{} state: {e}", self.name))?;
        if s.model
            .as_ref()
            .is_some_and(|m| *m != self.bundle.fingerprint)
        {
            return Err(format!(
                "{} state: of another model (another bundle's weights)",
                self.name
            ));
        }
        let m = self.bundle.meta.inputs.channels.len();
        if s.conv.len() != self.state.conv.len()
            || s.ssm.len() != self.state.ssm.len()
            || s.rows.len() > self.window
            || s.rows.iter().any(|r| r.len() != m)
            || s.seen > 1 << 48
            // every row kept was seen: the window's stride counts from `seen`
            || s.seen < s.rows.len()
        {
            return Err(format!("{} state: does not fit this model", self.name));
        }
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        if !finite(&s.conv) || !finite(&s.ssm) || s.rows.iter().any(|r| !finite(r)) {
            return Err(format!("{} state: not finite", self.name));
        }
        if s.last_t
            .is_some_and(|t| t.abs() > crate::sensors::MAX_TIME_S)
        {
            return Err(format!("{} state: last_t out of range", self.name));
        }
        self.state = MambaState {
            conv: s.conv,
            ssm: s.ssm,
        };
        self.rows = s.rows;
        self.seen = s.seen;
        self.last_t = s.last_t;
        Ok(())
    }

    fn mark(&self) -> crate::velocity::Mark {
        crate::velocity::Mark::new(Changing {
            rows: self.rows.clone(),
            seen: self.seen,
            state: self.state.clone(),
            last_t: self.last_t,
            failures: self.failures,
        })
    }

    fn rewind(&mut self, mark: crate::velocity::Mark) {
        if let Some(c) = mark.take::<Changing>() {
            self.rows = c.rows;
            self.seen = c.seen;
            self.state = c.state;
            self.last_t = c.last_t;
            self.failures = c.failures;
        }
    }

    fn reset(&mut self) {
        self.rows.clear();
        self.state.clear();
        self.seen = 0;
        self.last_t = None;
    }
}
