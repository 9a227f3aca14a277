//! GNSS is never lost while it is there: which fixes the filter took, and the reset when
//! it refuses fixes that agree with each other.
//!
//! A filter that has walked away from the fixes gates them all out and never comes back:
//! its covariance says it cannot be that wrong. Two steps bring it back:
//! * after [`INFLATE_AFTER`] refused fixes in a row the filter admits it is less sure of
//!   where it is (position and velocity variances opened up) and the fix is offered again;
//! * as PX4's EKF2 does after its GNSS fusion timeout, a run of refused fixes that lasts
//!   [`RESET_AFTER`] seconds and fits a smooth (constant-acceleration) track within the
//!   fixes' own sigma puts position and velocity back on that track.
//!
//! The status counts from the last *accepted* fix, so a vehicle sees dead reckoning for
//! what it is, and health is `recovering` from either step until the filter takes
//! [`HEALTHY_AFTER`] fixes in a row again.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::sensors::GnssSample;
use crate::velocity::AxisError;

/// The GNSS receiver's error model, one for its three axes (normalised by each fix's own
/// sigma): the variance scale, the fraction correlated over time and its time. The
/// filter's gain takes each fix as white with its sigma; the actual covariance takes
/// this (`docs/filter.md`). Identified by `driftless calibrate` on the drives set aside
/// for it (every drive but the test split's of the seed-2 simulated data set): an RTK
/// fix's error wanders over a minute (multipath, atmosphere), so a filter that averages
/// ten of them a second is no surer of its position than one of them makes it.
pub const GNSS_ERRORS: AxisError = AxisError {
    sigma_scale: 1.0,
    variance_scale: 0.851,
    correlated: 0.35,
    tau_s: 50.0,
};

/// Seconds of refused fixes after which a consistent run resets the filter.
pub const RESET_AFTER: f64 = 3.0;
/// Refused fixes in a row after which the filter's position and velocity are opened up.
pub const INFLATE_AFTER: usize = 10;
/// Fixes in a row the filter must accept after a reset to be healthy again.
pub const HEALTHY_AFTER: u32 = 10;
/// Normalised residual (per axis, of the fixes about their straight track) below which
/// the refused fixes agree with each other.
const CONSISTENT: f64 = 3.0;

/// What the monitor tells the session to do with the filter after a refused fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Recovery {
    /// Nothing yet.
    Wait,
    /// Open up position and velocity and offer the fix again.
    Inflate,
    /// Put position and velocity on the refused fixes' track.
    Reset(Reset),
}

/// Where the refused fixes say the vehicle is.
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
    #[serde(default)]
    inflations: u32,
}

impl GnssMonitor {
    /// The filter took the fix at `t`.
    pub fn accepted(&mut self, t: f64) {
        self.refused.clear();
        self.last_accepted = Some(t);
        self.accepted_run = self.accepted_run.saturating_add(1);
    }

    /// The filter refused `fix`: what to do about it.
    pub fn refused(&mut self, fix: &GnssSample) -> Recovery {
        self.refused.push(*fix);
        self.accepted_run = 0;
        let first = self.refused.first().map_or(fix.t, |f| f.t);
        if fix.t - first >= RESET_AFTER {
            if let Some(reset) = track(&self.refused) {
                self.resets += 1;
                self.refused.clear();
                self.last_accepted = Some(fix.t);
                return Recovery::Reset(reset);
            }
            // they disagree among themselves: keep the newest RESET_AFTER seconds
            self.refused.retain(|f| fix.t - f.t < RESET_AFTER);
        }
        if self.refused.len().is_multiple_of(INFLATE_AFTER) {
            self.inflations += 1;
            return Recovery::Inflate;
        }
        Recovery::Wait
    }

    /// Times the filter was opened up after refusing fixes in a row.
    pub fn inflations(&self) -> u32 {
        self.inflations
    }

    /// Time of the last fix the filter took (or reset to).
    pub fn last_accepted(&self) -> Option<f64> {
        self.last_accepted
    }

    /// Resets so far.
    pub fn resets(&self) -> u32 {
        self.resets
    }

    /// True from a reset or an opening-up until the [`HEALTHY_AFTER`]th fix accepted
    /// after it.
    pub fn recovering(&self) -> bool {
        (self.resets > 0 || self.inflations > 0) && self.accepted_run < HEALTHY_AFTER
    }
}

/// The least-squares constant-acceleration track through `fixes`, if they lie on it
/// within their sigma: position and velocity at the newest fix.
fn track(fixes: &[GnssSample]) -> Option<Reset> {
    let n = fixes.len();
    if n < 5 {
        return None;
    }
    let newest = fixes[n - 1];
    // p(t) = a + b dt + c dt², dt from the newest fix
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    let mut rhs = nalgebra::Matrix3::<f64>::zeros();
    for f in fixes {
        let dt = f.t - newest.t;
        let phi = Vector3::new(1.0, dt, dt * dt);
        m += phi * phi.transpose();
        rhs += phi * f.position.transpose();
    }
    let inv = m.try_inverse()?;
    let coef = inv * rhs; // rows a, b, c; columns x, y, z
    let mut chi = 0.0;
    for f in fixes {
        let dt = f.t - newest.t;
        let phi = Vector3::new(1.0, dt, dt * dt);
        let r = f.position - (coef.transpose() * phi);
        let s = f.sigma.map(|x| x.max(1e-3));
        chi += r.component_div(&s).norm_squared();
    }
    // mean squared normalised residual per axis (3 (n - 3) degrees of freedom)
    let rms = (chi / (3.0 * (n as f64 - 3.0))).sqrt();
    if rms.is_nan() || rms > CONSISTENT {
        return None;
    }
    let var = newest.sigma.component_mul(&newest.sigma);
    Some(Reset {
        position: Vector3::new(coef[(0, 0)], coef[(0, 1)], coef[(0, 2)]),
        velocity: Vector3::new(coef[(1, 0)], coef[(1, 1)], coef[(1, 2)]),
        // the fit's own variances at dt = 0, in units of the fixes' variance
        position_var: var * inv[(0, 0)].max(1.0 / n as f64),
        velocity_var: var * inv[(1, 1)],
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
        let mut inflations = 0;
        for k in 1..=40 {
            let t = f64::from(k) * 0.1;
            // accelerating at 1 m/s²
            match m.refused(&fix(t, 10.0 * t + 0.5 * t * t)) {
                Recovery::Reset(r) => {
                    assert!(reset.is_none(), "one reset");
                    reset = Some((t, r));
                }
                Recovery::Inflate => inflations += 1,
                Recovery::Wait => {}
            }
        }
        // opened up after 10, 20 and 30 refusals, then reset
        assert_eq!(inflations, 3);
        let (t, r) = reset.expect("a reset");
        // the run spans RESET_AFTER seconds: 0.1 .. 3.1 s
        assert!((t - 3.1).abs() < 1e-9);
        assert!((r.velocity.x - 13.1).abs() < 1e-9, "{r:?}");
        assert!(
            (r.position.x - (31.0 + 0.5 * 3.1 * 3.1)).abs() < 1e-9,
            "{r:?}"
        );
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
            assert!(!matches!(m.refused(&fix(t, x)), Recovery::Reset(_)));
        }
        assert_eq!(m.resets(), 0);
        assert_eq!(m.last_accepted(), None);
    }
}
