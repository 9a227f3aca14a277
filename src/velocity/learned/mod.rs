//! Learned virtual velocity sensors from a model bundle (design notes, "Model bundles";
//! `docs/model-bundle.md`): EVC-Mamba and the Transformer baseline, behind the same
//! [`VelocitySource`](super::VelocitySource) trait as the kinematic and external sources.
//!
//! Backends: [`Mamba`], a pure-Rust Mamba reading `weights.safetensors` (window and
//! streaming mode, batched steps), and ONNX Runtime ([`OnnxWindow`], [`OnnxStep`]) for any
//! bundle's `window.onnx` and Mamba's `step.onnx`. Every backend maps the same raw SI
//! inputs to the same physical NIG parameters.

mod bundle;
mod inputs;
mod int8;
mod kernels;
mod native;
mod nig;
mod onnx;
mod source;

pub use bundle::{Architecture, Bundle, ModelError, ModelMeta};
pub use inputs::{Channel, Derived, InputMap, Onboard};
pub use native::{Mamba, MambaState};
pub use nig::Nig;
pub use onnx::{OnnxRuntime, OnnxStep, OnnxWindow};
pub use source::{Engine, Learned, Mode};
