//! The delay of the onboard channels behind the IMU, from the yaw rate: the ESC's yaw
//! rate stamped at CAN receive time against the gyro's rate about the vehicle's
//! vertical, over the last seconds. The lag with the highest correlation is the delay
//! (refined between the candidate lags by a parabola through the peak); a delay is only
//! reported when the car turned enough for the correlation to tell.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// Seconds of history the correlation runs over.
const HISTORY: f64 = 20.0;
/// Largest delay considered (s).
const MAX_DELAY: f64 = crate::sensors::MAX_ONBOARD_DELAY;
/// Step between candidate lags (s).
const STEP: f64 = 0.002;
/// Standard deviation of the yaw rate (rad/s) below which the delay is not observable.
const MIN_EXCITATION: f64 = 0.005;
/// Correlation the peak must reach to be believed.
const MIN_CORRELATION: f64 = 0.8;
/// Seconds between two estimates.
const EVERY: f64 = 2.0;

/// An estimate of the delay.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DelayEstimate {
    /// Onboard channels lag the IMU by this much (s): a sample stamped `t` describes the
    /// car at `t - delay`.
    pub delay: f64,
    /// The correlation at the peak.
    pub correlation: f64,
}

/// Keeps the recent gyro and onboard yaw rates; re-estimates the delay every few seconds.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct DelayEstimator {
    gyro: VecDeque<(f64, f64)>,
    onboard: VecDeque<(f64, f64)>,
    last_run: Option<f64>,
    estimate: Option<DelayEstimate>,
}

impl DelayEstimator {
    /// Nothing seen yet.
    pub fn new() -> DelayEstimator {
        DelayEstimator::default()
    }

    /// The gyro's yaw rate (rad/s, vehicle vertical) at `t`.
    pub fn on_gyro(&mut self, t: f64, yaw_rate: f64) {
        if self.gyro.back().is_some_and(|(t0, _)| t <= *t0) {
            return;
        }
        self.gyro.push_back((t, yaw_rate));
        while self
            .gyro
            .front()
            .is_some_and(|(t0, _)| t - t0 > HISTORY + MAX_DELAY)
        {
            self.gyro.pop_front();
        }
    }

    /// The onboard yaw rate at `t` (CAN receive time); may update the estimate.
    pub fn on_onboard(&mut self, t: f64, yaw_rate: f64) {
        if self.onboard.back().is_some_and(|(t0, _)| t <= *t0) {
            return;
        }
        self.onboard.push_back((t, yaw_rate));
        while self.onboard.front().is_some_and(|(t0, _)| t - t0 > HISTORY) {
            self.onboard.pop_front();
        }
        if self.last_run.is_none_or(|t0| t - t0 >= EVERY) {
            self.last_run = Some(t);
            if let Some(e) = self.solve() {
                self.estimate = Some(e);
            }
        }
    }

    /// The latest estimate, if the car has turned enough for one.
    pub fn estimate(&self) -> Option<DelayEstimate> {
        self.estimate
    }

    fn correlation(&self, lag: f64) -> Option<f64> {
        let (mut n, mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        // both histories are in time order: one pass with a cursor into the gyro's
        // (the estimator runs every EVERY seconds over 20 s of both, at 151 lags)
        let mut i = 0;
        for &(t, b) in &self.onboard {
            let at = t - lag;
            while i < self.gyro.len() && self.gyro[i].0 < at {
                i += 1;
            }
            if i == 0 || i >= self.gyro.len() {
                continue;
            }
            let ((t0, r0), (t1, r1)) = (self.gyro[i - 1], self.gyro[i]);
            let a = r0 + (r1 - r0) * (at - t0) / (t1 - t0);
            n += 1.0;
            sa += a;
            sb += b;
            saa += a * a;
            sbb += b * b;
            sab += a * b;
        }
        if n < 50.0 {
            return None;
        }
        let va = saa / n - (sa / n).powi(2);
        let vb = sbb / n - (sb / n).powi(2);
        if va.sqrt() < MIN_EXCITATION || vb.sqrt() < MIN_EXCITATION {
            return None;
        }
        Some((sab / n - sa * sb / (n * n)) / (va * vb).sqrt())
    }

    fn solve(&self) -> Option<DelayEstimate> {
        let steps = (MAX_DELAY / STEP).round() as usize;
        // every COARSE-th lag, then every lag around the best of those: the correlation
        // of two yaw rates is smooth over tens of milliseconds
        const COARSE: usize = 5;
        let mut c: Vec<Option<f64>> = vec![None; steps + 1];
        for k in (0..=steps).step_by(COARSE) {
            c[k] = self.correlation(k as f64 * STEP);
        }
        let (coarse, _) = c
            .iter()
            .enumerate()
            .filter_map(|(k, v)| v.map(|v| (k, v)))
            .max_by(|a, b| a.1.total_cmp(&b.1))?;
        let around = coarse.saturating_sub(COARSE)..=(coarse + COARSE).min(steps);
        for (k, v) in c.iter_mut().enumerate().filter(|(k, _)| around.contains(k)) {
            if v.is_none() {
                *v = self.correlation(k as f64 * STEP);
            }
        }
        let (k, best) = c
            .iter()
            .enumerate()
            .filter_map(|(k, v)| v.map(|v| (k, v)))
            .max_by(|a, b| a.1.total_cmp(&b.1))?;
        if best < MIN_CORRELATION || k == 0 || k == steps {
            // a peak at the edge of the range is no estimate of where it lies
            return None;
        }
        let (l, r) = (c[k - 1]?, c[k + 1]?);
        let curvature = l - 2.0 * best + r;
        let shift = if curvature < 0.0 {
            0.5 * (l - r) / curvature
        } else {
            0.0
        };
        Some(DelayEstimate {
            delay: (k as f64 + shift.clamp(-0.5, 0.5)) * STEP,
            correlation: best,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_lag_of_the_onboard_yaw_rate() {
        let delay = 0.047;
        let rate = |t: f64| 0.1 * (0.9 * t).sin() + 0.04 * (2.3 * t).sin();
        let mut est = DelayEstimator::new();
        for k in 0..3000 {
            let t = f64::from(k) * 0.01;
            est.on_gyro(t, rate(t));
            if k % 2 == 1 {
                let t = t + 0.003;
                // quantised as a Toyota's 0.244 deg/s
                let q = 0.244f64.to_radians();
                est.on_onboard(t, (rate(t - delay) / q).round() * q);
            }
        }
        let e = est.estimate().expect("an estimate");
        assert!((e.delay - delay).abs() < 0.004, "{e:?}");
    }

    #[test]
    fn says_nothing_when_driving_straight() {
        let mut est = DelayEstimator::new();
        for k in 0..3000 {
            let t = f64::from(k) * 0.01;
            est.on_gyro(t, 1e-4 * (t * 3.0).sin());
            est.on_onboard(t, 0.0);
        }
        assert!(est.estimate().is_none());
    }
}
