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
/// Seconds between two estimates. (Every 10 s once an estimate exists would save a
/// loaded server about 4 % of its CPU, but the first estimates of a real drive are not
/// its best: the comma2k19 minute then ends at 6 ms instead of 28 ms.)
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
///
/// Between [`DelayEstimator::mark`] and [`DelayEstimator::commit`] nothing is dropped
/// from the histories (samples older than the history are skipped instead), so that
/// [`DelayEstimator::rewind`] undoes the samples since the mark by truncating: a mark
/// costs a few numbers, not a copy of 20 s of samples.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct DelayEstimator {
    #[serde(with = "crate::packed::pairs")]
    gyro: VecDeque<(f64, f64)>,
    #[serde(with = "crate::packed::pairs")]
    onboard: VecDeque<(f64, f64)>,
    last_run: Option<f64>,
    estimate: Option<DelayEstimate>,
    /// Marked: keep everything until the commit.
    #[serde(skip)]
    holding: bool,
}

/// What [`DelayEstimator::rewind`] goes back to.
#[derive(Debug, Clone, Copy)]
pub struct DelayMark {
    gyro: usize,
    onboard: usize,
    last_run: Option<f64>,
    estimate: Option<DelayEstimate>,
}

/// The index of the first sample of `h` within `span` of its newest: the samples before
/// it are out of the history (dropped at once, or at the commit when marked).
fn front(h: &VecDeque<(f64, f64)>, span: f64) -> usize {
    match h.back() {
        Some(&(newest, _)) => h.partition_point(|(t, _)| newest - t > span),
        None => 0,
    }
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
        if !self.holding {
            self.trim();
        }
    }

    /// The onboard yaw rate at `t` (CAN receive time); may update the estimate.
    pub fn on_onboard(&mut self, t: f64, yaw_rate: f64) {
        if self.onboard.back().is_some_and(|(t0, _)| t <= *t0) {
            return;
        }
        self.onboard.push_back((t, yaw_rate));
        if !self.holding {
            self.trim();
        }
        if self.last_run.is_none_or(|t0| t - t0 >= EVERY) {
            self.last_run = Some(t);
            if let Some(e) = self.solve() {
                self.estimate = Some(e);
            }
        }
    }

    /// The two histories, gyro then onboard, oldest first: a session store keeps them
    /// as logs that only grow, apart from the snapshot's other state
    /// (`session/stored.rs`).
    pub fn take_histories(&mut self) -> [VecDeque<(f64, f64)>; 2] {
        [
            std::mem::take(&mut self.gyro),
            std::mem::take(&mut self.onboard),
        ]
    }

    /// Puts back histories that [`DelayEstimator::take_histories`] took.
    pub fn set_histories(&mut self, [gyro, onboard]: [VecDeque<(f64, f64)>; 2]) {
        self.gyro = gyro;
        self.onboard = onboard;
    }

    /// The latest estimate, if the car has turned enough for one.
    pub fn estimate(&self) -> Option<DelayEstimate> {
        self.estimate
    }

    /// From here on nothing is dropped until [`DelayEstimator::commit`], so that
    /// [`DelayEstimator::rewind`] can go back here. Commits an earlier mark.
    pub fn mark(&mut self) -> DelayMark {
        self.commit();
        self.holding = true;
        DelayMark {
            gyro: self.gyro.len(),
            onboard: self.onboard.len(),
            last_run: self.last_run,
            estimate: self.estimate,
        }
    }

    /// Back to the state at `m`, a mark of this estimator not committed since.
    pub fn rewind(&mut self, m: DelayMark) {
        self.gyro.truncate(m.gyro);
        self.onboard.truncate(m.onboard);
        self.last_run = m.last_run;
        self.estimate = m.estimate;
        self.holding = false;
    }

    /// Keeps the samples since the mark and drops what has left the history.
    pub fn commit(&mut self) {
        self.holding = false;
        self.trim();
    }

    fn trim(&mut self) {
        // from the front, which is all it touches (a search would miss the cache)
        for (h, span) in [
            (&mut self.gyro, HISTORY + MAX_DELAY),
            (&mut self.onboard, HISTORY),
        ] {
            let Some(&(newest, _)) = h.back() else {
                continue;
            };
            // the span in samples too, at the highest rate a history is sized for
            let most = (span * crate::sensors::MAX_BUFFERED_RATE_HZ) as usize;
            while h.len() > most || h.front().is_some_and(|(t, _)| newest - t > span) {
                h.pop_front();
            }
        }
    }

    /// The correlation at `lag` of the onboard yaw rates `onboard` against the gyro's
    /// `gyro` interpolated at their times less the lag (both in time order, and
    /// contiguous: indexing a ring buffer in this loop costs more than the sums).
    fn correlation(lag: f64, gyro: &[(f64, f64)], onboard: &[(f64, f64)]) -> Option<f64> {
        let (mut n, mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        // one pass with a cursor into the gyro's (the estimator runs every EVERY seconds
        // over 20 s of both, at about 40 lags)
        let mut i = 0;
        for &(t, b) in onboard {
            let at = t - lag;
            while i < gyro.len() && gyro[i].0 < at {
                i += 1;
            }
            if i == 0 || i >= gyro.len() {
                continue;
            }
            let ((t0, r0), (t1, r1)) = (gyro[i - 1], gyro[i]);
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
        // from the fronts of the histories: a marked estimator keeps older samples
        let gyro: Vec<(f64, f64)> = self
            .gyro
            .range(front(&self.gyro, HISTORY + MAX_DELAY)..)
            .copied()
            .collect();
        let onboard: Vec<(f64, f64)> = self
            .onboard
            .range(front(&self.onboard, HISTORY)..)
            .copied()
            .collect();
        let correlation = |k: usize| Self::correlation(k as f64 * STEP, &gyro, &onboard);
        let mut c: Vec<Option<f64>> = vec![None; steps + 1];
        for k in (0..=steps).step_by(COARSE) {
            c[k] = correlation(k);
        }
        let (coarse, _) = c
            .iter()
            .enumerate()
            .filter_map(|(k, v)| v.map(|v| (k, v)))
            .max_by(|a, b| a.1.total_cmp(&b.1))?;
        let around = coarse.saturating_sub(COARSE)..=(coarse + COARSE).min(steps);
        for (k, v) in c.iter_mut().enumerate().filter(|(k, _)| around.contains(k)) {
            if v.is_none() {
                *v = correlation(k);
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
    fn its_histories_keep_a_bounded_number_of_samples() {
        let mut est = DelayEstimator::new();
        // a client's samples a microsecond apart: 200 000 in 0.2 s of sample time
        for k in 0..200_000 {
            let t = f64::from(k) * 1e-6;
            est.on_gyro(t, 0.0);
            est.on_onboard(t, 0.0);
        }
        let rate = crate::sensors::MAX_BUFFERED_RATE_HZ;
        assert_eq!(est.gyro.len(), ((HISTORY + MAX_DELAY) * rate) as usize);
        assert_eq!(est.onboard.len(), (HISTORY * rate) as usize);
    }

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
    fn a_rewound_mark_leaves_it_as_it_was_and_a_committed_one_as_if_unmarked() {
        let rate = |t: f64| 0.1 * (0.9 * t).sin() + 0.04 * (2.3 * t).sin();
        let feed = |e: &mut DelayEstimator, ks: std::ops::Range<u32>| {
            for k in ks {
                let t = f64::from(k) * 0.01;
                e.on_gyro(t, rate(t));
                if k % 2 == 1 {
                    e.on_onboard(t + 0.003, rate(t - 0.05));
                }
            }
        };
        let json = |e: &DelayEstimator| serde_json::to_string(e).expect("json");
        let mut plain = DelayEstimator::new();
        feed(&mut plain, 0..4000);
        let mut marked = DelayEstimator::new();
        feed(&mut marked, 0..2500);
        let before = json(&marked);
        // 15 s in one marked stretch: samples that left the history are kept until the
        // commit, and must not count in the estimate meanwhile
        let m = marked.mark();
        feed(&mut marked, 2500..4000);
        marked.rewind(m);
        assert_eq!(json(&marked), before);
        marked.mark();
        feed(&mut marked, 2500..4000);
        assert!(plain.estimate().is_some());
        assert_eq!(marked.estimate(), plain.estimate());
        marked.commit();
        assert_eq!(json(&marked), json(&plain));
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
