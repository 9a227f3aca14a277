//! No correction: pure dead reckoning.

use super::{VelocityEstimate, VelocitySource};
use crate::sensors::OnboardSample;

/// Never gives a velocity: the filter dead-reckons on the IMU alone.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoCorrection;

impl VelocitySource for NoCorrection {
    fn name(&self) -> &'static str {
        "none"
    }

    fn on_onboard(&mut self, _sample: &OnboardSample) -> Option<VelocityEstimate> {
        None
    }
}
