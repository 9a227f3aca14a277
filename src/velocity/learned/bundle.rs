//! A model bundle: `model.json` (architecture, inputs with their normalization, output
//! frame and head), `weights.safetensors`, `window.onnx` and, for Mamba, `step.onnx`.
//! Loaded from a folder or from the copy compiled into the binary; checked on load so that
//! a backend never meets a bundle it would misread.

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::inputs::{Channel, InputMap};
use crate::velocity::VelocityFrame;
use crate::velocity::registry::Geometry;

/// Errors of loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A bundle file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A bundle file is malformed or inconsistent.
    #[error("{file}: {message}")]
    Invalid {
        /// Which file (and field).
        file: String,
        /// What is wrong.
        message: String,
    },
    /// ONNX Runtime is missing or failed.
    #[error("ONNX Runtime: {0}")]
    Onnx(String),
}

impl ModelError {
    pub(crate) fn invalid(file: impl Into<String>, message: impl Into<String>) -> ModelError {
        ModelError::Invalid {
            file: file.into(),
            message: message.into(),
        }
    }
}

/// The bundle format this build reads.
pub const FORMAT: &str = "driftless-model/1";

/// The head's output order, part of the format.
pub const OUTPUT_ORDER: [&str; 8] = [
    "gamma_x", "gamma_y", "nu_x", "nu_y", "alpha_x", "alpha_y", "beta_x", "beta_y",
];

/// The network family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Architecture {
    /// Mamba blocks with the evidential head (the paper's model).
    EvcMamba,
    /// A Transformer encoder with the same head (Table I's baseline).
    Transformer,
}

impl Architecture {
    /// The method name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Architecture::EvcMamba => "evc-mamba",
            Architecture::Transformer => "transformer",
        }
    }
}

/// Hyper-parameters (`model.json` `hyper`); Mamba's are required for the native backend.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Hyper {
    /// Model width `d`.
    pub d_model: usize,
    /// Number of blocks `n_k`.
    pub n_layers: usize,
    /// SSM state size `N`.
    #[serde(default)]
    pub d_state: Option<usize>,
    /// Causal convolution kernel.
    #[serde(default)]
    pub d_conv: Option<usize>,
    /// Inner width `expand * d`.
    #[serde(default)]
    pub d_inner: Option<usize>,
    /// Rank of the `Delta` projection.
    #[serde(default)]
    pub dt_rank: Option<usize>,
}

/// Input channels and their normalization (`model.json` `inputs`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Inputs {
    /// Channel names in input order (the OSD column names).
    pub channels: Vec<String>,
    /// SI units per channel.
    #[serde(default)]
    pub units: Vec<String>,
    /// Train-split mean per channel (applied inside the graphs).
    pub mean: Vec<f64>,
    /// Train-split standard deviation per channel.
    pub std: Vec<f64>,
}

/// The output (`model.json` `output`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Output {
    /// `horizontal` or `body`.
    pub frame: String,
    /// Head order; must be [`OUTPUT_ORDER`].
    pub order: Vec<String>,
    /// Target scale per axis (m/s).
    pub scale: Vec<f64>,
    /// Target offset per axis (m/s).
    pub offset: Vec<f64>,
}

/// `model.json`; the fields a backend needs are typed, the rest (training, metrics,
/// data set) kept as JSON.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelMeta {
    /// [`FORMAT`].
    pub format: String,
    /// Bundle name.
    pub name: String,
    /// Network family.
    pub architecture: Architecture,
    /// Hyper-parameters.
    pub hyper: Hyper,
    /// Inputs.
    pub inputs: Inputs,
    /// Output.
    pub output: Output,
    /// Input sample rate (Hz).
    pub sample_rate_hz: f64,
    /// Window length `L` (samples).
    pub window: usize,
    /// Training record.
    #[serde(default)]
    pub training: serde_json::Value,
    /// Validation and test metrics.
    #[serde(default)]
    pub metrics: serde_json::Value,
    /// The data set trained on.
    #[serde(default)]
    pub dataset: serde_json::Value,
    /// The error model identified on the validation split (`driftless calibrate`):
    /// variance scales and correlated parts, applied by every backend alike. Absent:
    /// sigmas as the network gives them, errors white.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error_model: Option<crate::velocity::ErrorModel>,
    /// The onboard channels' delay behind the IMU in the training drives (s), as the
    /// session measures it (from the yaw rate): the model's estimates allow for that
    /// much, and a vehicle whose channels lag more has its estimates carried forward by
    /// the difference. Absent: nothing is carried.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onboard_delay_s: Option<f64>,
}

impl ModelMeta {
    /// The frame of the predicted velocity.
    pub fn frame(&self) -> VelocityFrame {
        match self.output.frame.as_str() {
            "body" => VelocityFrame::Body,
            _ => VelocityFrame::Horizontal,
        }
    }

    fn check(&self) -> Result<(), ModelError> {
        let bad = |field: &str, message: String| {
            ModelError::invalid(format!("model.json: {field}"), message)
        };
        if self.format != FORMAT {
            return Err(bad(
                "format",
                format!("{:?}, this build reads {FORMAT:?}", self.format),
            ));
        }
        if let Some(d) = self.onboard_delay_s
            && !(d.is_finite() && (0.0..=crate::sensors::MAX_ONBOARD_DELAY).contains(&d))
        {
            return Err(bad(
                "onboard_delay_s",
                format!(
                    "{d} s: must be within [0, {}] s",
                    crate::sensors::MAX_ONBOARD_DELAY
                ),
            ));
        }
        let m = self.inputs.channels.len();
        if m == 0 {
            return Err(bad("inputs.channels", "empty".into()));
        }
        for c in &self.inputs.channels {
            if Channel::from_name(c).is_none() {
                return Err(bad(
                    "inputs.channels",
                    format!("unknown onboard or derived channel {c:?}"),
                ));
            }
        }
        for (field, v) in [
            ("inputs.mean", &self.inputs.mean),
            ("inputs.std", &self.inputs.std),
        ] {
            if v.len() != m {
                return Err(bad(field, format!("{} values for {m} channels", v.len())));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(bad(field, "not finite".into()));
            }
        }
        if self.inputs.std.iter().any(|s| *s <= 0.0) {
            return Err(bad("inputs.std", "must be > 0".into()));
        }
        if self.output.order != OUTPUT_ORDER {
            return Err(bad(
                "output.order",
                format!("{:?}, expected {OUTPUT_ORDER:?}", self.output.order),
            ));
        }
        if !matches!(self.output.frame.as_str(), "horizontal" | "body") {
            return Err(bad(
                "output.frame",
                format!("{:?}: horizontal or body", self.output.frame),
            ));
        }
        for (field, v) in [
            ("output.scale", &self.output.scale),
            ("output.offset", &self.output.offset),
        ] {
            if v.len() != 2 || v.iter().any(|x| !x.is_finite()) {
                return Err(bad(field, "two finite values".into()));
            }
        }
        if self.window == 0 {
            return Err(bad("window", "must be > 0".into()));
        }
        if !(self.sample_rate_hz > 0.0 && self.sample_rate_hz.is_finite()) {
            return Err(bad("sample_rate_hz", "must be > 0".into()));
        }
        if let Some(m) = &self.error_model {
            m.check().map_err(|e| {
                let (field, message) = e.split_once(": ").unwrap_or((&e, ""));
                bad(&format!("error_model.{field}"), message.to_string())
            })?;
        }
        Ok(())
    }
}

/// A loaded bundle.
#[derive(Debug, Clone)]
pub struct Bundle {
    /// `model.json`.
    pub meta: ModelMeta,
    /// Where it came from (a folder, or `embedded`).
    pub origin: String,
    /// `weights.safetensors`, if present.
    pub weights: Option<Cow<'static, [u8]>>,
    /// `window.onnx`, if present.
    pub window_onnx: Option<Cow<'static, [u8]>>,
    /// `step.onnx`, if present.
    pub step_onnx: Option<Cow<'static, [u8]>>,
    /// What its arithmetic is: a hash of its weights (of its graphs, for a bundle without
    /// them), not of `model.json`, whose error models a calibration rewrites; a model's
    /// recurrent state is loaded only into the same model, whatever the bundle's name.
    pub fingerprint: String,
}

mod embedded {
    pub const MODEL_JSON: &str = include_str!("../../../models/evc-mamba/model.json");
    pub const WEIGHTS: &[u8] = include_bytes!("../../../models/evc-mamba/weights.safetensors");
    pub const WINDOW: &[u8] = include_bytes!("../../../models/evc-mamba/window.onnx");
    pub const STEP: &[u8] = include_bytes!("../../../models/evc-mamba/step.onnx");
}

impl Bundle {
    /// Reads a bundle folder.
    pub fn load(dir: &Path) -> Result<Bundle, ModelError> {
        let read = |name: &str| -> Result<Option<Vec<u8>>, ModelError> {
            let path = dir.join(name);
            match std::fs::read(&path) {
                Ok(bytes) => Ok(Some(bytes)),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                Err(source) => Err(ModelError::Io { path, source }),
            }
        };
        let json_path = dir.join("model.json");
        let text = std::fs::read_to_string(&json_path).map_err(|source| ModelError::Io {
            path: json_path.clone(),
            source,
        })?;
        Self::from_parts(
            &text,
            dir.display().to_string(),
            read("weights.safetensors")?.map(Cow::Owned),
            read("window.onnx")?.map(Cow::Owned),
            read("step.onnx")?.map(Cow::Owned),
        )
    }

    /// The default bundle compiled into the binary (`models/evc-mamba`).
    pub fn embedded() -> Bundle {
        // the embedded bundle is checked by a unit test, so this cannot fail in a release
        Self::from_parts(
            embedded::MODEL_JSON,
            "embedded".into(),
            Some(Cow::Borrowed(embedded::WEIGHTS)),
            Some(Cow::Borrowed(embedded::WINDOW)),
            Some(Cow::Borrowed(embedded::STEP)),
        )
        .unwrap_or_else(|e| panic!("the embedded model bundle is broken: {e}"))
    }

    fn from_parts(
        model_json: &str,
        origin: String,
        weights: Option<Cow<'static, [u8]>>,
        window_onnx: Option<Cow<'static, [u8]>>,
        step_onnx: Option<Cow<'static, [u8]>>,
    ) -> Result<Bundle, ModelError> {
        let meta: ModelMeta = serde_json::from_str(model_json)
            .map_err(|e| ModelError::invalid(format!("{origin}/model.json"), e.to_string()))?;
        meta.check().map_err(|e| match e {
            ModelError::Invalid { file, message } => ModelError::Invalid {
                file: format!("{origin}/{file}"),
                message,
            },
            other => other,
        })?;
        // the weights where there are (the graphs are exported from them), else the graphs
        let parts = match &weights {
            Some(w) => vec![w.as_ref()],
            None => [&step_onnx, &window_onnx]
                .map(|g| g.as_deref().unwrap_or_default())
                .to_vec(),
        };
        let mut hash = blake3::Hasher::new();
        for bytes in parts {
            hash.update(&(bytes.len() as u64).to_le_bytes());
            hash.update(bytes);
        }
        let fingerprint = hash.finalize().to_hex()[..32].to_string();
        Ok(Bundle {
            meta,
            origin,
            weights,
            window_onnx,
            step_onnx,
            fingerprint,
        })
    }

    /// The bundle's inputs for a vehicle of `geometry`; the error names the geometry a
    /// derived channel needs and the vehicle lacks.
    pub fn input_map(&self, geometry: &Geometry) -> Result<InputMap, &'static str> {
        let channels: Vec<Channel> = self
            .meta
            .inputs
            .channels
            .iter()
            .filter_map(|c| Channel::from_name(c))
            .collect();
        // `check` refused unknown names when the bundle loaded
        debug_assert_eq!(channels.len(), self.meta.inputs.channels.len());
        InputMap::new(&channels, geometry)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_bundle_loads_and_names_the_nine_channels() {
        let b = Bundle::embedded();
        assert_eq!(b.meta.architecture, Architecture::EvcMamba);
        assert_eq!(b.meta.inputs.channels.len(), 9);
        assert_eq!(b.meta.window, 250);
        assert!(b.weights.is_some() && b.window_onnx.is_some() && b.step_onnx.is_some());
    }

    #[test]
    fn a_bad_model_json_names_the_field() {
        let mut meta: serde_json::Value = serde_json::from_str(embedded::MODEL_JSON).expect("json");
        meta["inputs"]["channels"][3] = "warp_drive".into();
        let err = Bundle::from_parts(&meta.to_string(), "x".into(), None, None, None)
            .expect_err("unknown channel");
        let text = err.to_string();
        assert!(
            text.contains("inputs.channels") && text.contains("warp_drive"),
            "{text}"
        );

        let mut meta: serde_json::Value = serde_json::from_str(embedded::MODEL_JSON).expect("json");
        meta["inputs"]["std"][0] = 0.0.into();
        let err = Bundle::from_parts(&meta.to_string(), "x".into(), None, None, None)
            .expect_err("zero std");
        assert!(err.to_string().contains("inputs.std"), "{err}");

        let mut meta: serde_json::Value = serde_json::from_str(embedded::MODEL_JSON).expect("json");
        meta["format"] = "driftless-model/9".into();
        let err = Bundle::from_parts(&meta.to_string(), "x".into(), None, None, None)
            .expect_err("format");
        assert!(err.to_string().contains("format"), "{err}");
    }

    #[test]
    fn a_bundle_with_derived_channels_needs_the_geometry_they_are_made_of() {
        let mut meta: serde_json::Value = serde_json::from_str(embedded::MODEL_JSON).expect("json");
        meta["inputs"]["channels"][8] = "wheel_yaw_rate".into();
        let b = Bundle::from_parts(&meta.to_string(), "x".into(), None, None, None)
            .expect("a derived channel is a known input");
        assert_eq!(
            b.input_map(&Geometry::default()).expect_err("no track"),
            "track_rear_m"
        );
        let g = Geometry {
            track_rear_m: Some(1.5),
            ..Geometry::default()
        };
        assert_eq!(b.input_map(&g).expect("track known").len(), 9);
    }

    #[test]
    fn a_missing_folder_is_an_io_error_naming_the_file() {
        let err = Bundle::load(Path::new("/nonexistent/bundle")).expect_err("missing");
        assert!(
            err.to_string().contains("/nonexistent/bundle/model.json"),
            "{err}"
        );
    }
}
