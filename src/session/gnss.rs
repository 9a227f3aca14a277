//! GNSS is never lost while it is there: which fixes the filter took, and the reset when
//! it refuses fixes that agree with each other.
//!
//! A filter that has walked away from the fixes gates them all out and never comes back:
//! its covariance says it cannot be that wrong. As PX4's EKF2 does after its GNSS fusion
//! timeout, a run of refused fixes that lasts [`RESET_AFTER`] seconds and fits a straight
//! constant-velocity track within the fixes' own sigma puts position and velocity back
//! on that track. The status counts from the last *accepted* fix, so a vehicle sees dead
//! reckoning for what it is, and health is `recovering` from a reset until the filter
//! takes [`HEALTHY_AFTER`] fixes in a row again.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::sensors::GnssSample;

/// Seconds of refused fixes after which a consistent run resets the filter.
pub const RESET_AFTER: f64 = 3.0;
/// Fixes in a row the filter must accept after a reset to be healthy again.
pub const HEALTHY_AFTER: u32 = 10;
/// Normalised residual (per axis, of the fixes about their straight track) below which
/// the refused fixes agree with each other.
const CONSISTENT: f64 = 3.0;

/// What the monitor tells the session to do with the filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reset {
    /// Antenna position at the newest fix (ENU, m).
    pub position: Vector3<f64>,
    /// Velocity of the track (ENU, m/s).
    pub velocity: Vector3<f64>,
    /// Variance of each position component (m²).
    pub position_var: Vector3<f64>,
    /// Variance of each velocity component (m²/s²).
    pub velocity_var: Vector3<f64>,
}

/// The session's record of the GNSS fixes it was given.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct GnssMonitor {
    refused: Vec<GnssSample>,
    last_accepted: Option<f64>,
    accepted_run: u32,
    resets: u32,
}

impl GnssMonitor {
    /// The filter took the fix at `t`.
    pub fn accepted(&mut self, t: f64) {
        self.refused.clear();
        self.last_accepted = Some(t);
        self.accepted_run = self.accepted_run.saturating_add(1);
    }

    /// The filter refused `fix`; a reset when the run of refusals calls for one.
    pub fn refused(&mut self, fix: &GnssSample) -> Option<Reset> {
        self.refused.push(*fix);
        self.accepted_run = 0;
        let first = self.refused.first()?.t;
        if fix.t - first < RESET_AFTER {
            return None;
        }
        let reset = track(&self.refused);
        if reset.is_some() {
            self.resets += 1;
            self.refused.clear();
            self.last_accepted = Some(fix.t);
        } else {
            // they disagree among themselves: keep the newest RESET_AFTER seconds
            self.refused.retain(|f| fix.t - f.t < RESET_AFTER);
        }
        reset
    }

    /// Time of the last fix the filter took (or reset to).
    pub fn last_accepted(&self) -> Option<f64> {
        self.last_accepted
    }

    /// Resets so far.
    pub fn resets(&self) -> u32 {
        self.resets
    }

    /// True between a reset and the [`HEALTHY_AFTER`]th fix accepted after it.
    pub fn recovering(&self) -> bool {
        self.resets > 0 && self.accepted_run < HEALTHY_AFTER
    }
}

/// The least-squares straight track through `fixes`, if they lie on it within their sigma.
fn track(fixes: &[GnssSample]) -> Option<Reset> {
    let n = fixes.len();
    if n < 3 {
        return None;
    }
    let nf = n as f64;
    let t_mean = fixes.iter().map(|f| f.t).sum::<f64>() / nf;
    let p_mean = fixes.iter().map(|f| f.position).sum::<Vector3<f64>>() / nf;
    let stt: f64 = fixes.iter().map(|f| (f.t - t_mean).powi(2)).sum();
    if stt <= 0.0 {
        return None;
    }
    let v = fixes
        .iter()
        .map(|f| (f.position - p_mean) * (f.t - t_mean))
        .sum::<Vector3<f64>>()
        / stt;
    let mut chi = 0.0;
    for f in fixes {
        let r = f.position - (p_mean + v * (f.t - t_mean));
        let s = f.sigma.map(|x| x.max(1e-3));
        chi += r.component_div(&s).norm_squared();
    }
    // mean squared normalised residual per axis (3 (n - 2) degrees of freedom)
    let rms = (chi / (3.0 * (nf - 2.0))).sqrt();
    if !(rms <= CONSISTENT) {
        return None;
    }
    let newest = fixes[n - 1];
    let var = newest.sigma.component_mul(&newest.sigma);
    Some(Reset {
        position: newest.position,
        velocity: v,
        position_var: var,
        velocity_var: var / stt,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fix(t: f64, x: f64) -> GnssSample {
        GnssSample {
            t,
            position: Vector3::new(x, 0.0, 0.0),
            sigma: Vector3::repeat(0.5),
        }
    }

    #[test]
    fn resets_to_refused_fixes_that_agree() {
        let mut m = GnssMonitor::default();
        m.accepted(0.0);
        let mut reset = None;
        for k in 1..=40 {
            let t = f64::from(k) * 0.1;
            let r = m.refused(&fix(t, 10.0 * t));
            if r.is_some() {
                assert!(reset.is_none(), "one reset");
                reset = r.map(|r| (t, r));
            }
        }
        let (t, r) = reset.expect("a reset");
        // the run spans RESET_AFTER seconds: 0.1 .. 3.1 s
        assert!((t - 3.1).abs() < 1e-9);
        assert!((r.velocity.x - 10.0).abs() < 1e-9 && (r.position.x - 31.0).abs() < 1e-9);
        assert_eq!(m.last_accepted(), Some(t));
        assert!(m.recovering());
        for k in 0..HEALTHY_AFTER {
            m.accepted(4.0 + f64::from(k) * 0.1);
        }
        assert!(!m.recovering());
        assert_eq!(m.resets(), 1);
    }

    #[test]
    fn fixes_that_disagree_do_not_reset() {
        let mut m = GnssMonitor::default();
        for k in 1..=60 {
            let t = f64::from(k) * 0.1;
            // jumping 20 m back and forth: multipath, not a track
            let x = if k % 2 == 0 { 20.0 } else { 0.0 };
            assert!(m.refused(&fix(t, x)).is_none());
        }
        assert_eq!(m.resets(), 0);
        assert_eq!(m.last_accepted(), None);
    }
}
