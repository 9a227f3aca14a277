//! Virtual velocity sensors: anything that turns the car's onboard data (or an
//! external sensor) into a planar CoG velocity with a variance, behind one trait.
//!
//! A source knows nothing of the filter; the filter knows nothing of sources. The
//! learned models ([`learned`]) implement the same trait.

mod error_model;
mod external;
mod kinematic;
pub mod learned;
mod none;
pub mod registry;
mod state;

use nalgebra::Vector2;

use crate::sensors::{ExternalVelocitySample, OnboardSample};

pub use error_model::{
    AxisError, ErrorModel, ErrorSample, Recalibrated, fit_sigma_scale, identify,
};
pub use external::External;
pub use kinematic::{Kinematic, KinematicParams};
pub use none::NoCorrection;
pub use state::SourceState;

/// The frame a source's `[v_x, v_y]` is given in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum VelocityFrame {
    /// Yaw-aligned and levelled (the ReV-StED INS target, the Correvit).
    Horizontal,
    /// The vehicle body frame (wheel-based estimates: the wheels run in the road plane).
    Body,
}

impl VelocityFrame {
    /// Its name on the wire: `horizontal` or `body`.
    pub fn name(self) -> &'static str {
        match self {
            VelocityFrame::Horizontal => "horizontal",
            VelocityFrame::Body => "body",
        }
    }
}

/// One velocity estimate of the CoG.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VelocityEstimate {
    /// Time the estimate is valid for (s).
    pub t: f64,
    /// `[v_x, v_y]` (m/s) in `frame`.
    pub v: Vector2<f64>,
    /// Total variance per axis (m²/s²): what the filter uses.
    pub var: Vector2<f64>,
    /// The aleatoric and epistemic parts, where the source knows them (evidential models).
    pub parts: Option<Variance>,
    /// Frame of `v`.
    pub frame: VelocityFrame,
}

/// The two parts of a variance.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Variance {
    /// Noise in the data (m²/s²).
    pub aleatoric: Vector2<f64>,
    /// The model's own uncertainty (m²/s²).
    pub epistemic: Vector2<f64>,
}

/// Tyre-radius errors (wear, pressure, load) of a few percent: the scale prior of sources
/// built on wheel speeds.
pub const WHEEL_SCALE_STD: f64 = 0.02;

/// A virtual velocity sensor, fed sample by sample in time order.
pub trait VelocitySource: Send {
    /// The method's name in reports (`none`, `kinematic`, `correvit`, ...).
    fn name(&self) -> &'static str;
    /// One onboard sample; an estimate if the source makes one from it.
    fn on_onboard(&mut self, sample: &OnboardSample) -> Option<VelocityEstimate>;
    /// One external velocity reading; only sources built on such a sensor use it.
    fn on_external_velocity(
        &mut self,
        _sample: &ExternalVelocitySample,
    ) -> Option<VelocityEstimate> {
        None
    }
    /// Prior standard deviation of the scale factor of this source's `v_x` (1), which
    /// the filter learns while GNSS is there and holds through an outage. Wheel speeds,
    /// and models learned from them, carry the vehicle's tyre-radius error of a few
    /// percent (the default); a calibrated sensor overrides it with its specification.
    fn scale_std(&self) -> f64 {
        WHEEL_SCALE_STD
    }
    /// Prior standard deviation of the angle (rad) about the vertical by which the source
    /// reads its velocity turned: the mounting of a sensor on its bracket, which the
    /// filter learns while GNSS is there. Sources in the vehicle's own frame (wheel
    /// speeds, models learned from them) answer 0, the angle held at zero.
    fn boresight_std(&self) -> f64 {
        0.0
    }
    /// How much of the onboard channels' delay behind the IMU (s) the estimates from
    /// onboard samples already allow for: the session carries them forward by the rest
    /// of the delay it measures. A source that takes the samples at face value answers 0
    /// (the default); a learned source the delay of its training data, whose receive-time
    /// targets it learned (`onboard_delay_s` in `model.json`), or `None` where that is
    /// not known and nothing is carried.
    fn onboard_delay_allowed(&self) -> Option<f64> {
        Some(0.0)
    }
    /// How its errors behave beyond each estimate's sigma (see [`ErrorModel`]): the
    /// session models the correlated part in the filter. Sources as built answer white;
    /// the registry wraps them in their identified model ([`Recalibrated`]).
    fn error_model(&self) -> ErrorModel {
        ErrorModel::WHITE
    }
    /// Forget any state (a new drive or a session reset).
    fn reset(&mut self) {}
    /// The source's state for a session snapshot (stateless sources: none).
    fn save(&self) -> SourceState {
        SourceState::NONE
    }
    /// Restores [`VelocitySource::save`]'s output; an error says what does not fit.
    fn load(&mut self, _state: &SourceState) -> Result<(), String> {
        Ok(())
    }
    /// A copy of the changing state that [`VelocitySource::rewind`] puts back: the
    /// session takes one before every batch and rewinds a batch it refuses. The default
    /// goes through [`VelocitySource::save`]; a source with a large state copies it.
    fn mark(&self) -> Mark {
        Mark::new(self.save())
    }
    /// Back to the state of [`VelocitySource::mark`] (a mark of another source is
    /// ignored).
    fn rewind(&mut self, mark: Mark) {
        if let Some(state) = mark.take::<SourceState>() {
            // the source's own save: it loads
            let _ = self.load(&state);
        }
    }
}

/// A source's state as [`VelocitySource::mark`] copied it.
pub struct Mark(Box<dyn std::any::Any + Send>);

impl Mark {
    /// Wraps a state.
    pub fn new<T: std::any::Any + Send>(state: T) -> Mark {
        Mark(Box::new(state))
    }

    /// The state, if it is a `T`.
    pub fn take<T: std::any::Any>(self) -> Option<T> {
        self.0.downcast::<T>().ok().map(|b| *b)
    }
}
