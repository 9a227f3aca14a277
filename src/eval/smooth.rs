//! The GNSS-aided filter's smoothed velocity over a whole drive: the self-supervised
//! target of fine-tuning (`python -m driftless_lab finetune`), made from what a
//! customer's car records (IMU, GNSS, standstills), never from the truth.

use serde::Serialize;

use super::{EvalError, FilterSettings, LearnedOptions, Sources, stream};
use crate::drive::Drive;
use crate::filter::measurement::{horizontal_velocity, horizontal_velocity_jacobian};
use crate::filter::smoother::NAV;

/// The velocity at one mark, smoothed and as the filter had it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SmoothedVelocity {
    /// Time (s).
    pub t: f64,
    /// Smoothed CoG velocity `[v_x, v_y]` in the horizontal vehicle frame (m/s).
    pub v: [f64; 2],
    /// Its standard deviation per axis (m/s).
    pub sigma: [f64; 2],
    /// The forward filter's velocity at the same time (m/s).
    pub filtered: [f64; 2],
    /// Its standard deviation per axis (m/s).
    pub filtered_sigma: [f64; 2],
}

/// Runs `drive` through a session without a velocity source (IMU, every GNSS fix, the
/// standstills' zero-velocity updates) and smooths it backwards: the velocity every
/// `every` seconds from the filter's start on.
pub fn smooth_drive(drive: &Drive, every: f64) -> Result<Vec<SmoothedVelocity>, EvalError> {
    if !(every.is_finite() && every > 0.0) {
        return Err(EvalError::Config(format!(
            "the smoother's interval must be positive, not {every}"
        )));
    }
    if drive.gnss.as_deref().is_none_or(|g| g.is_empty()) {
        return Err(EvalError::Missing(format!(
            "{}: gnss.csv (the smoother's aiding)",
            drive.meta.name
        )));
    }
    let settings = FilterSettings {
        fallback: Vec::new(),
        ..FilterSettings::default()
    };
    let sources = Sources::new(LearnedOptions::default());
    let mut session = sources.session("none", drive, &settings)?;
    session.record_history(every);
    stream(
        &mut session,
        drive,
        f64::NEG_INFINITY,
        |_| false,
        |_, _| Ok(true),
    )?;
    let filtered: Vec<_> = session
        .filter()
        .and_then(|f| f.history())
        .map_or_else(Vec::new, |h| h.marks().collect());
    let smoothed = session.smoothed();
    if smoothed.is_empty() {
        return Err(EvalError::Missing(format!(
            "{}: the filter never started (no GNSS fix with the IMU)",
            drive.meta.name
        )));
    }
    Ok(smoothed
        .iter()
        .zip(&filtered)
        .map(|(s, f)| {
            let (v, sigma) = velocity_of(&s.x, &s.p);
            let (fv, fsigma) = velocity_of(&f.x, &f.p);
            SmoothedVelocity {
                t: s.t,
                v,
                sigma,
                filtered: fv,
                filtered_sigma: fsigma,
            }
        })
        .collect())
}

/// The horizontal velocity of a state and its sigma per axis from the navigation
/// covariance.
fn velocity_of(
    x: &crate::filter::Nominal,
    p: &crate::filter::smoother::NavCov,
) -> ([f64; 2], [f64; 2]) {
    let v = horizontal_velocity(x);
    let h = horizontal_velocity_jacobian(x);
    let h = h.fixed_columns::<NAV>(0);
    let cov = h * p * h.transpose();
    (
        [v.x, v.y],
        [cov[(0, 0)].max(0.0).sqrt(), cov[(1, 1)].max(0.0).sqrt()],
    )
}

/// The smoothed and the filtered velocity against a drive's truth (where it has one).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SmootherCheck {
    /// Marks compared (inside the truth's time span).
    pub marks: usize,
    /// RMS error of the smoothed velocity per axis (m/s).
    pub smoothed_rmse: [f64; 2],
    /// RMS error of the filtered velocity per axis (m/s).
    pub filtered_rmse: [f64; 2],
    /// The share of marks whose smoothed error per axis lies within its 2 sigma.
    pub smoothed_within_2sigma: [f64; 2],
}

/// Compares `smoothed` with the truth's horizontal velocity (linear between its
/// samples); `None` without a truth of two samples or more, or marks inside it.
pub fn check_against_truth(drive: &Drive, smoothed: &[SmoothedVelocity]) -> Option<SmootherCheck> {
    let truth = drive.truth.as_deref().filter(|t| t.len() >= 2)?;
    let (first, last) = (truth.first()?.t, truth.last()?.t);
    let mut n = 0usize;
    let (mut se_s, mut se_f, mut inside) = ([0.0; 2], [0.0; 2], [0usize; 2]);
    for s in smoothed.iter().filter(|s| s.t >= first && s.t <= last) {
        let i = truth
            .partition_point(|x| x.t < s.t)
            .clamp(1, truth.len() - 1);
        let (a, b) = (&truth[i - 1], &truth[i]);
        let w = if b.t > a.t {
            (s.t - a.t) / (b.t - a.t)
        } else {
            0.0
        };
        let v = a.velocity_h + (b.velocity_h - a.velocity_h) * w.clamp(0.0, 1.0);
        n += 1;
        for k in 0..2 {
            let e = s.v[k] - v[k];
            se_s[k] += e * e;
            se_f[k] += (s.filtered[k] - v[k]).powi(2);
            inside[k] += usize::from(e.abs() <= 2.0 * s.sigma[k]);
        }
    }
    if n == 0 {
        return None;
    }
    let rms = |se: [f64; 2]| se.map(|x| (x / n as f64).sqrt());
    Some(SmootherCheck {
        marks: n,
        smoothed_rmse: rms(se_s),
        filtered_rmse: rms(se_f),
        smoothed_within_2sigma: inside.map(|c| c as f64 / n as f64),
    })
}
