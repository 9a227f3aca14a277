//! The velocity sources' monitor: each source's innovations against the filter, tested
//! over a sliding window, decide whether the session trusts it, de-weights it or
//! suspends it (and falls back to the next source of its chain) until it is consistent
//! again. A source that makes things worse than no correction must not go on doing so,
//! and the status must say so.
//!
//! The statistic is the window's mean normalised innovation squared per degree of
//! freedom, each sample's capped so that one outlier cannot decide alone: a consistent
//! source averages 1. The thresholds are far above the chi-square bound of a window
//! (1.3 for 100 samples of 3 degrees of freedom at 99.9 %) because the innovations of a
//! source sampled at 10 to 100 Hz are correlated and its sigma is not exact: the monitor
//! is for faults (a frozen wheel speed, a skewed steering angle, a model off its
//! vehicle), not for tuning.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// How far the session trusts a source.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceState {
    /// Its estimates are applied as they come.
    Trusted,
    /// Applied with their variance scaled up by the window's inconsistency.
    Inflated,
    /// Not applied; still tested, and re-admitted once consistent for a window.
    Suspended,
}

impl SourceState {
    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            SourceState::Trusted => "trusted",
            SourceState::Inflated => "inflated",
            SourceState::Suspended => "suspended",
        }
    }
}

/// The window the statistic is taken over (s): short, since every second a faulty
/// source is applied costs drift.
pub const WINDOW_S: f64 = 2.0;
/// A source de-weighted this long and still far off is suspended (s).
const SUSPEND_AFTER_S: f64 = 1.0;
/// A suspended source consistent again this long is re-admitted (s).
const READMIT_AFTER_S: f64 = 10.0;
/// Fewest estimates in the window for a decision.
const MIN_SAMPLES: usize = 10;
/// Each sample's NIS per degree of freedom counts at most this much.
const CAP: f64 = 100.0;
/// Above this mean NIS per degree of freedom a source is de-weighted.
pub const INFLATE_AT: f64 = 4.0;
/// Above this, after a second de-weighted, it is suspended: its errors are five times its
/// sigma.
pub const SUSPEND_AT: f64 = 25.0;
/// The most its variance is scaled by when de-weighted.
const MAX_INFLATION: f64 = 100.0;

/// One source's monitor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceMonitor {
    /// `(t, NIS per degree of freedom, capped)` of the window.
    window: VecDeque<(f64, f64)>,
    state: SourceState,
    /// When the state was entered (s; None: never left trusted).
    since: Option<f64>,
    /// Suspensions so far.
    suspensions: u32,
}

impl Default for SourceMonitor {
    fn default() -> Self {
        SourceMonitor {
            window: VecDeque::new(),
            state: SourceState::Trusted,
            since: None,
            suspensions: 0,
        }
    }
}

impl SourceMonitor {
    /// The state now.
    pub fn state(&self) -> SourceState {
        self.state
    }

    /// How often it was suspended.
    pub fn suspensions(&self) -> u32 {
        self.suspensions
    }

    /// The window's mean NIS per degree of freedom (None: too few estimates).
    pub fn statistic(&self) -> Option<f64> {
        (self.window.len() >= MIN_SAMPLES)
            .then(|| self.window.iter().map(|(_, v)| v).sum::<f64>() / self.window.len() as f64)
    }

    /// The factor on the source's variance its state asks for (1 when trusted).
    pub fn inflation(&self) -> f64 {
        match (self.state, self.statistic()) {
            (SourceState::Inflated, Some(s)) => s.clamp(1.0, MAX_INFLATION),
            _ => 1.0,
        }
    }

    /// Suspends the source now, whatever its innovations say: a check of its inputs
    /// found them faulty (a frozen wheel-speed stream). Re-admitted as any suspended
    /// source, once consistent for [`READMIT_AFTER_S`] after the last such call.
    pub fn fault(&mut self, t: f64) {
        if self.state != SourceState::Suspended {
            self.suspensions += 1;
            self.state = SourceState::Suspended;
        }
        self.since = Some(t);
    }

    /// One estimate's NIS against the filter (computed with its own variance, not the
    /// inflated one) and its degrees of freedom, at `t`; the state after it.
    pub fn observe(&mut self, t: f64, nis: f64, dof: usize) -> SourceState {
        let v = if nis.is_finite() {
            (nis / dof.max(1) as f64).min(CAP)
        } else {
            CAP
        };
        self.window.push_back((t, v));
        // the window in estimates too, whatever the spacing of a client's samples
        let most = (WINDOW_S * crate::sensors::MAX_BUFFERED_RATE_HZ) as usize;
        while self.window.len() > most
            || self.window.front().is_some_and(|(t0, _)| t - t0 > WINDOW_S)
        {
            self.window.pop_front();
        }
        let Some(stat) = self.statistic() else {
            return self.state;
        };
        let held = self.since.map_or(f64::INFINITY, |s| t - s);
        let next = match self.state {
            SourceState::Trusted if stat > INFLATE_AT => SourceState::Inflated,
            SourceState::Inflated if stat <= INFLATE_AT => SourceState::Trusted,
            SourceState::Inflated if held >= SUSPEND_AFTER_S && stat > SUSPEND_AT => {
                SourceState::Suspended
            }
            // consistent again: from the first consistent window on, for READMIT_AFTER_S
            SourceState::Suspended if stat > INFLATE_AT => {
                self.since = Some(t);
                SourceState::Suspended
            }
            SourceState::Suspended if held >= READMIT_AFTER_S => SourceState::Trusted,
            s => s,
        };
        if next != self.state {
            if next == SourceState::Suspended {
                self.suspensions += 1;
            }
            self.state = next;
            self.since = Some(t);
        }
        self.state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feed(m: &mut SourceMonitor, from: f64, to: f64, nis_per_dof: f64) {
        let mut t = from;
        while t < to {
            m.observe(t, 3.0 * nis_per_dof, 3);
            t += 0.1;
        }
    }

    #[test]
    fn its_window_keeps_a_bounded_number_of_estimates() {
        let mut m = SourceMonitor::default();
        // a hundred thousand estimates within a second of sample time
        for k in 0..100_000 {
            m.observe(f64::from(k) * 1e-5, 3.0, 3);
        }
        let most = (WINDOW_S * crate::sensors::MAX_BUFFERED_RATE_HZ) as usize;
        assert_eq!(m.window.len(), most);
        assert_eq!(m.state(), SourceState::Trusted);
    }

    #[test]
    fn a_consistent_source_stays_trusted_and_one_outlier_does_not_move_it() {
        let mut m = SourceMonitor::default();
        feed(&mut m, 0.0, 30.0, 1.0);
        m.observe(30.0, f64::INFINITY, 3);
        feed(&mut m, 30.1, 40.0, 1.0);
        assert_eq!(m.state(), SourceState::Trusted);
        assert_eq!(m.inflation(), 1.0);
    }

    #[test]
    fn a_faulty_source_is_de_weighted_then_suspended_then_readmitted() {
        let mut m = SourceMonitor::default();
        feed(&mut m, 0.0, 10.0, 1.0);
        // a fault: its errors are 8 sigma
        feed(&mut m, 10.0, 10.5, 64.0);
        assert_eq!(m.state(), SourceState::Inflated);
        assert!(m.inflation() > INFLATE_AT);
        feed(&mut m, 10.5, 20.0, 64.0);
        assert_eq!(m.state(), SourceState::Suspended);
        assert_eq!(m.suspensions(), 1);
        assert_eq!(
            m.inflation(),
            1.0,
            "a suspended source is not applied at all"
        );
        // repaired: consistent again for ten seconds, then trusted
        feed(&mut m, 20.0, 28.0, 1.0);
        assert_eq!(m.state(), SourceState::Suspended, "not before ten seconds");
        feed(&mut m, 28.0, 35.0, 1.0);
        assert_eq!(m.state(), SourceState::Trusted);
    }

    #[test]
    fn a_faulted_source_is_suspended_at_once_and_readmitted_only_after_the_fault() {
        let mut m = SourceMonitor::default();
        feed(&mut m, 0.0, 10.0, 1.0);
        m.fault(10.0);
        assert_eq!(m.state(), SourceState::Suspended);
        feed(&mut m, 10.0, 15.0, 1.0);
        m.fault(15.0);
        assert_eq!(m.suspensions(), 1, "one fault, however long");
        feed(&mut m, 15.0, 24.9, 1.0);
        assert_eq!(m.state(), SourceState::Suspended);
        feed(&mut m, 24.9, 26.0, 1.0);
        assert_eq!(m.state(), SourceState::Trusted);
    }

    #[test]
    fn a_source_a_little_off_is_only_de_weighted() {
        let mut m = SourceMonitor::default();
        feed(&mut m, 0.0, 60.0, 9.0);
        assert_eq!(m.state(), SourceState::Inflated);
        assert!((m.inflation() - 9.0).abs() < 1e-9);
    }
}
