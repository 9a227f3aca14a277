//! The body's recent acceleration, to carry a late velocity to the filter's time.
//!
//! An onboard velocity describes the car the onboard channels' delay before its stamp
//! (up to [`MAX_ONBOARD_DELAY`]); the filter is at its last IMU sample. Carried first
//! order by the acceleration sensed now, a velocity 0.2 s late was off by half the jerk
//! times 0.04 s² and the acceleration's noise times 0.2 s: a few cm/s on a car that
//! changes speed, the sigma of a learned source, whose estimates the filter then took
//! into its biases (EVC-Mamba drifted 0.07 m in the fixture's outage on time, 1.10 m
//! with its onboard stream 0.2 s late). The integral of the body acceleration the filter
//! propagated with, over exactly the delay, is what the IMU says the velocity did.

use std::collections::VecDeque;

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::sensors::MAX_ONBOARD_DELAY;

/// Seconds of history kept: the largest delay and a margin (a velocity stamped between
/// IMU samples, the IMU's own interval, an onboard stream at 10 Hz).
pub const SPAN_S: f64 = MAX_ONBOARD_DELAY + 0.1;
/// Most steps kept, whatever a client's IMU rate: 0.4 s at 2.5 kHz.
const MAX_STEPS: usize = 1000;

/// The body-frame horizontal acceleration (m/s²) of each IMU interval `(t0, t1]`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AccelHistory {
    steps: VecDeque<(f64, f64, Vector2<f64>)>,
}

impl AccelHistory {
    /// The acceleration over the interval `(t0, t1]`.
    pub fn push(&mut self, t0: f64, t1: f64, a: Vector2<f64>) {
        self.steps.push_back((t0, t1, a));
        while self.steps.len() > MAX_STEPS
            || self
                .steps
                .front()
                .is_some_and(|(_, end, _)| t1 - end > SPAN_S)
        {
            self.steps.pop_front();
        }
    }

    /// The newest acceleration.
    pub fn latest(&self) -> Option<Vector2<f64>> {
        self.steps.back().map(|s| s.2)
    }

    /// The change of velocity from `from` to the newest step's end (m/s): each step's
    /// acceleration over its part of the span; before the oldest step (a gap in the
    /// IMU), the oldest acceleration; a `from` after the newest step's end gives the
    /// negative integral of the newest acceleration. `None` without history or for a
    /// `from` more than [`SPAN_S`] before the newest step's end.
    pub fn change_since(&self, from: f64) -> Option<Vector2<f64>> {
        let &(first_t0, _, first_a) = self.steps.front()?;
        let &(_, last_t1, last_a) = self.steps.back()?;
        if last_t1 - from > SPAN_S {
            return None;
        }
        if from >= last_t1 {
            return Some(-last_a * (from - last_t1));
        }
        let mut dv = first_a * (first_t0 - from).max(0.0);
        for &(t0, t1, a) in self.steps.iter().rev() {
            if t1 <= from {
                break;
            }
            dv += a * (t1 - t0.max(from));
        }
        Some(dv)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_change_is_the_integral_over_exactly_the_span() {
        let mut h = AccelHistory::default();
        assert_eq!(h.change_since(0.0), None);
        // 10 ms steps; the acceleration ramps up by 1 m/s² per second along x
        for k in 0..100 {
            let t0 = f64::from(k) * 0.01;
            h.push(t0, t0 + 0.01, Vector2::new(t0 + 0.005, -1.0));
        }
        // from 0.8 s to 1.0 s: ∫ t dt = (1 - 0.64) / 2
        let dv = h.change_since(0.8).expect("history");
        assert!((dv.x - 0.18).abs() < 1e-12, "{dv}");
        assert!((dv.y + 0.2).abs() < 1e-12, "{dv}");
        // from inside a step: its part of it
        let dv = h.change_since(0.805).expect("history");
        assert!((dv.x - 0.18 + 0.805 * 0.005).abs() < 1e-12, "{dv}");
        // ahead of the newest step: back by the newest acceleration
        let dv = h.change_since(1.02).expect("history");
        assert!((dv.x + 0.995 * 0.02).abs() < 1e-12, "{dv}");
        // the history is bounded to the largest delay and its margin
        assert!(h.steps.len() <= 41, "{} steps", h.steps.len());
        // beyond it: nothing to tell
        assert_eq!(h.change_since(1.0 - SPAN_S - 0.01), None);
        // a gap in the IMU before the oldest step: the oldest acceleration over it
        let mut gap = AccelHistory::default();
        gap.push(0.9, 1.0, Vector2::new(2.0, 0.0));
        let dv = gap.change_since(0.8).expect("history");
        assert!((dv.x - 0.4).abs() < 1e-12, "{dv}");
    }
}
