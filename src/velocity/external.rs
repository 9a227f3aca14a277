//! An external optical velocity sensor (Correvit class), passed through: the hardware
//! upper bound of the paper's Table II.

use nalgebra::Vector2;

use super::{VelocityEstimate, VelocityFrame, VelocitySource};
use crate::sensors::{ExternalVelocitySample, OnboardSample};

/// Passes the sensor's CoG velocity (horizontal frame) through with a variance of
/// `(rel * |v| + abs)²` per axis: about 0.1 % of speed and a few mm/s for a Correvit.
#[derive(Debug, Clone, Copy)]
pub struct External {
    /// Relative 1-sigma (1).
    pub rel: f64,
    /// Absolute 1-sigma (m/s).
    pub abs: f64,
    /// 1-sigma of the angle (rad) about the vertical it is mounted at, which the filter
    /// learns while GNSS is there.
    pub angle: f64,
}

impl Default for External {
    fn default() -> Self {
        External {
            rel: 0.002,
            abs: 0.01,
            // twice the angle error of a sensor on its bracket that the simulator draws
            // (0.1 deg per drive, `docs/simulator.md`)
            angle: 0.2f64.to_radians(),
        }
    }
}

impl VelocitySource for External {
    fn name(&self) -> &'static str {
        "correvit"
    }

    fn on_onboard(&mut self, _sample: &OnboardSample) -> Option<VelocityEstimate> {
        None
    }

    /// A calibrated optical sensor: its specified accuracy, `rel` of the speed.
    fn scale_std(&self) -> f64 {
        self.rel
    }

    fn boresight_std(&self) -> f64 {
        self.angle
    }

    fn on_external_velocity(&mut self, s: &ExternalVelocitySample) -> Option<VelocityEstimate> {
        let sigma = self.rel * s.velocity.norm() + self.abs;
        Some(VelocityEstimate {
            t: s.t,
            v: s.velocity,
            var: Vector2::repeat(sigma * sigma),
            parts: None,
            frame: VelocityFrame::Horizontal,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_the_reading_through_with_a_speed_dependent_variance() {
        let mut e = External::default();
        let slow = e
            .on_external_velocity(&ExternalVelocitySample {
                t: 1.0,
                velocity: Vector2::new(1.0, 0.0),
            })
            .expect("estimate");
        let fast = e
            .on_external_velocity(&ExternalVelocitySample {
                t: 2.0,
                velocity: Vector2::new(30.0, 0.5),
            })
            .expect("estimate");
        assert_eq!(fast.v, Vector2::new(30.0, 0.5));
        assert_eq!(fast.frame, VelocityFrame::Horizontal);
        assert!(fast.var.x > slow.var.x);
    }
}
