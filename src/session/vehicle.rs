//! What a vehicle's sessions learn about its velocity sources while GNSS is good, kept
//! per vehicle so that its next session starts calibrated: each source's scale factor
//! and mounting angle (the filter's own states), the bias per axis its residuals keep
//! once those states have taken theirs out, and how much noisier than its sigma it is
//! on this vehicle. The tyres, the steering's offset and the learned model's bias on
//! this car do not change between drives; the filter's states forget them with every
//! new session unless told.

use std::collections::BTreeMap;

use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Seconds of memory of the bias and noise averages: long against a source's
/// correlation times (2 to 20 s), so that the bias is the vehicle's and not a curve's.
const MEMORY_S: f64 = 600.0;
/// Fewest seconds of GNSS-aided updates behind a calibration worth keeping.
pub const MIN_SECONDS: f64 = 60.0;
/// How far the scale factor and the mounting angle may have moved between two sessions
/// of a vehicle, as seconds of the filter's own random walk of the scale
/// ([`super::VELOCITY_SCALE_WALK`]): a day (0.9 % for the scale). Tyre pressure follows
/// the temperature; a sensor bracket is knocked.
pub const BETWEEN_SESSIONS_S: f64 = 86_400.0;
/// Sigmas a bias must stand out by before a session subtracts it.
pub const BIAS_SIGNIFICANCE: f64 = 3.0;
/// The most a stored noise ratio inflates a source by (a source that much noisier than
/// its sigma is the monitor's to suspend, not a calibration).
const MAX_NOISE: f64 = 25.0;

/// One velocity source's calibration on one vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SourceCalibration {
    /// The source reads `(1 + scale)` times the true `v_x` (the filter's scale state).
    pub scale: f64,
    /// Its 1-sigma.
    pub scale_std: f64,
    /// The source's mounting angle about the vertical (rad; the filter's state, 0 for
    /// a source without one).
    pub boresight_rad: f64,
    /// Its 1-sigma (rad).
    pub boresight_std_rad: f64,
    /// What the source reads beyond the truth once scale and angle are out, per axis
    /// (`v_x`, `v_y`, m/s): subtracted from its estimates.
    pub bias_mps: [f64; 2],
    /// The 1-sigma of each bias (m/s).
    pub bias_std_mps: [f64; 2],
    /// Mean squared residual over its variance per axis (1: the source's sigma is right
    /// on this vehicle); above 1 the session inflates the source's variance by it.
    pub noise_ratio: [f64; 2],
    /// Seconds of GNSS-aided updates behind it, over all sessions.
    pub seconds: f64,
}

impl SourceCalibration {
    /// Every field finite and in range; the error names the field.
    pub fn check(&self) -> Result<(), String> {
        let finite = |name: &str, v: f64| {
            v.is_finite()
                .then_some(())
                .ok_or_else(|| format!("{name}: must be finite"))
        };
        finite("scale", self.scale)?;
        finite("boresight_rad", self.boresight_rad)?;
        for k in 0..2 {
            finite("bias_mps", self.bias_mps[k])?;
        }
        let positive = |name: &str, v: f64| {
            (v.is_finite() && v >= 0.0)
                .then_some(())
                .ok_or_else(|| format!("{name}: must be finite and >= 0"))
        };
        positive("scale_std", self.scale_std)?;
        positive("boresight_std_rad", self.boresight_std_rad)?;
        positive("seconds", self.seconds)?;
        for k in 0..2 {
            positive("bias_std_mps", self.bias_std_mps[k])?;
            positive("noise_ratio", self.noise_ratio[k])?;
        }
        Ok(())
    }

    /// The bias per axis where it stands out of its own uncertainty
    /// ([`BIAS_SIGNIFICANCE`] sigmas), zero where it does not: a mean that a few curves
    /// of one drive made is not the vehicle's (on the simulated drives the kinematic
    /// source's cross-track mean over five minutes was 0.09 +- 0.09 m/s on one drive,
    /// and subtracting it made a 2-minute outage 2.6 times worse).
    pub fn significant_bias(&self) -> Vector2<f64> {
        Vector2::from(self.bias_mps).zip_map(&Vector2::from(self.bias_std_mps), |b, s| {
            if b.abs() > BIAS_SIGNIFICANCE * s {
                b
            } else {
                0.0
            }
        })
    }

    /// The factor per axis on the source's variance: its noise ratio, never below 1
    /// (one vehicle's drives do not make a source better than its identified model).
    pub fn inflation(&self) -> Vector2<f64> {
        Vector2::from(self.noise_ratio).map(|r| r.clamp(1.0, MAX_NOISE))
    }
}

/// A vehicle's calibration: one entry per velocity source that ran long enough with
/// GNSS.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VehicleCalibration {
    /// By source name.
    pub sources: BTreeMap<String, SourceCalibration>,
}

impl VehicleCalibration {
    /// Nothing learned.
    pub fn is_empty(&self) -> bool {
        self.sources.is_empty()
    }

    /// This calibration with `newer`'s sources replacing its own.
    pub fn merge(&mut self, newer: VehicleCalibration) {
        self.sources.extend(newer.sources);
    }
}

/// One source's learning within a session: exponentially weighted averages of its
/// residuals against the filter while GNSS is good and it is applied.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Learner {
    /// The calibration the session started with (its bias is subtracted from every
    /// estimate, its noise ratio inflates the variance).
    start: Option<SourceCalibration>,
    /// Seconds of updates, exponentially forgotten over [`MEMORY_S`], and the sums of
    /// the residual, its square and its square over its variance with the same weights.
    weight: f64,
    mean: [f64; 2],
    square: [f64; 2],
    ratio: [f64; 2],
    /// Seconds of updates learned from.
    seconds: f64,
    last: Option<f64>,
    /// The filter's scale and angle with their sigmas at the last update learned from.
    states: Option<[f64; 4]>,
}

impl Learner {
    /// A learner that starts from `start`.
    pub fn from(start: Option<SourceCalibration>) -> Learner {
        Learner {
            start,
            ..Learner::default()
        }
    }

    /// Its calibration in range and its sums finite (a snapshot is client data).
    pub fn check(&self) -> Result<(), String> {
        if let Some(c) = &self.start {
            c.check()?;
        }
        let sums = [self.weight, self.seconds]
            .into_iter()
            .chain(self.mean)
            .chain(self.square)
            .chain(self.ratio);
        if !sums.into_iter().all(f64::is_finite) || self.weight < 0.0 || self.seconds < 0.0 {
            return Err("its sums must be finite and its weights >= 0".into());
        }
        Ok(())
    }

    /// The calibration this session started with.
    pub fn start(&self) -> Option<&SourceCalibration> {
        self.start.as_ref()
    }

    /// The bias to subtract from the source's estimates (m/s).
    pub fn bias(&self) -> Vector2<f64> {
        self.start
            .map_or_else(Vector2::zeros, |c| c.significant_bias())
    }

    /// The factor on the source's variance.
    pub fn inflation(&self) -> Vector2<f64> {
        self.start
            .map_or_else(|| Vector2::new(1.0, 1.0), |c| c.inflation())
    }

    /// One applied update at `t` with GNSS good: the residual of the (bias-corrected,
    /// inflated) estimate and its variances, and the filter's scale and angle
    /// `[s, σ_s, m, σ_m]` before it. Each update counts for the time since the one
    /// before (at most a second), so that the averages are over time whatever the
    /// source's rate.
    pub fn observe(
        &mut self,
        t: f64,
        residual: &Vector3<f64>,
        var: &Vector3<f64>,
        states: [f64; 4],
    ) {
        let dt = self.last.map_or(0.0, |t0| (t - t0).clamp(0.0, 1.0));
        self.last = Some(t);
        let usable = residual.iter().all(|v| v.is_finite())
            && var.iter().all(|v| v.is_finite() && *v > 0.0)
            && states.iter().all(|v| v.is_finite());
        if !usable || dt == 0.0 {
            return;
        }
        let keep = (-dt / MEMORY_S).exp();
        self.weight = self.weight * keep + dt;
        for k in 0..2 {
            let r = residual[k];
            self.mean[k] = self.mean[k] * keep + r * dt;
            self.square[k] = self.square[k] * keep + r * r * dt;
            self.ratio[k] = self.ratio[k] * keep + r * r / var[k] * dt;
        }
        self.seconds += dt;
        self.states = Some(states);
    }

    /// What this session learned, with the calibration it started from carried in (the
    /// bias it subtracted, the inflation it applied); `None` before [`MIN_SECONDS`] of
    /// updates with GNSS. `tau` is the source's correlation time per axis (s): the
    /// residuals of `seconds` of driving hold about `seconds / 2τ` independent values.
    pub fn learned(&self, tau: Vector2<f64>) -> Option<SourceCalibration> {
        let [s, s_std, m, m_std] = self.states?;
        if self.seconds < MIN_SECONDS || self.weight <= 0.0 {
            return None;
        }
        // the forgotten sums hold about `weight` seconds of independent-enough data
        let span = self.weight;
        let before = self.start;
        let applied = self.bias();
        let inflation = self.inflation();
        let mut bias = [0.0; 2];
        let mut bias_std = [0.0; 2];
        let mut noise = [0.0; 2];
        let earlier = before.map_or(0.0, |c| c.seconds);
        for k in 0..2 {
            let mean = self.mean[k] / self.weight;
            let var = (self.square[k] / self.weight - mean * mean).max(0.0);
            let independent = (span / (2.0 * tau[k].max(0.01))).max(1.0);
            // this session's estimate of the whole bias, then with the earlier sessions'
            // by inverse variance (the bias is the vehicle's: constant)
            let (b, v) = (applied[k] + mean, var / independent);
            (bias[k], bias_std[k]) = match before {
                Some(c) if c.bias_std_mps[k] > 0.0 && v > 0.0 => {
                    let (w0, w1) = (c.bias_std_mps[k].powi(-2), 1.0 / v);
                    (
                        (w0 * c.bias_mps[k] + w1 * b) / (w0 + w1),
                        (w0 + w1).powf(-0.5),
                    )
                }
                _ => (b, v.sqrt()),
            };
            // the ratio against the variance as inflated, back to the source's own; the
            // sessions' ratios by their seconds
            let ratio = inflation[k] * self.ratio[k] / self.weight;
            noise[k] = match before {
                Some(c) => {
                    (c.noise_ratio[k] * earlier + ratio * self.seconds) / (earlier + self.seconds)
                }
                None => ratio,
            };
        }
        Some(SourceCalibration {
            scale: s,
            scale_std: s_std,
            boresight_rad: m,
            boresight_std_rad: m_std,
            bias_mps: bias,
            bias_std_mps: bias_std,
            noise_ratio: noise,
            seconds: self.seconds + earlier,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A source reading `bias` plus white noise of sigma `sigma`, at 10 Hz for `seconds`,
    /// its variance claimed as `claimed²`.
    fn run(l: &mut Learner, bias: [f64; 2], sigma: f64, claimed: f64, seconds: f64, seed: u64) {
        let mut state = seed;
        let mut noise = || {
            // Box-Muller on a 64-bit LCG: reproducible, no dependency
            let mut u = || {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (a, b) = (u(), u());
            (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
        };
        let applied = l.bias();
        let inflation = l.inflation();
        let n = (seconds * 10.0) as usize;
        for i in 0..n {
            let r = Vector3::new(
                bias[0] - applied[0] + sigma * noise(),
                bias[1] - applied[1] + sigma * noise(),
                0.0,
            );
            let var = Vector3::new(
                claimed * claimed * inflation[0],
                claimed * claimed * inflation[1],
                1.0,
            );
            l.observe(i as f64 * 0.1, &r, &var, [0.01, 0.001, 0.0, 0.0]);
        }
    }

    #[test]
    fn learns_the_bias_and_the_noise_and_nothing_before_a_minute() {
        let tau = Vector2::new(0.1, 0.1);
        let mut l = Learner::default();
        run(&mut l, [0.05, -0.02], 0.1, 0.05, 30.0, 1);
        assert_eq!(l.learned(tau), None, "half a minute is not a calibration");
        let mut l = Learner::default();
        run(&mut l, [0.05, -0.02], 0.1, 0.05, 300.0, 2);
        let c = l.learned(tau).expect("five minutes");
        // 3000 samples of sigma 0.1: the mean to 0.002
        for (k, want) in [0.05, -0.02].into_iter().enumerate() {
            assert!((c.bias_mps[k] - want).abs() < 0.01, "{c:?}");
            assert!(
                c.bias_std_mps[k] > 0.0005 && c.bias_std_mps[k] < 0.005,
                "{c:?}"
            );
            // residual sigma 0.1 against a claimed 0.05 (the bias counts too)
            let ratio = (0.1f64.powi(2) + want * want) / 0.05f64.powi(2);
            assert!((c.noise_ratio[k] / ratio - 1.0).abs() < 0.1, "{c:?}");
        }
        assert_eq!((c.scale, c.scale_std), (0.01, 0.001));
        assert!((c.seconds - 299.9).abs() < 1e-6);
        assert!(c.check().is_ok());
    }

    #[test]
    fn a_second_session_from_the_first_keeps_its_bias_and_inflation() {
        let tau = Vector2::new(0.1, 0.1);
        let mut first = Learner::default();
        run(&mut first, [0.05, -0.02], 0.1, 0.05, 300.0, 3);
        let c1 = first.learned(tau).expect("calibrated");
        let mut second = Learner::from(Some(c1));
        assert_eq!(second.bias(), Vector2::from(c1.bias_mps));
        run(&mut second, [0.05, -0.02], 0.1, 0.05, 300.0, 4);
        let c2 = second.learned(tau).expect("calibrated");
        for k in 0..2 {
            // the residual is what is left of the bias: the total is the vehicle's
            assert!((c2.bias_mps[k] - [0.05, -0.02][k]).abs() < 0.01, "{c2:?}");
            // against the inflated variance the ratio is near 1; times the inflation it
            // is the source's again
            assert!(
                (c2.noise_ratio[k] / c1.noise_ratio[k] - 1.0).abs() < 0.15,
                "{c2:?}"
            );
        }
        assert!((c2.seconds - 2.0 * 299.9).abs() < 1e-6);
    }

    #[test]
    fn a_calibration_with_a_bad_field_names_it() {
        let c = SourceCalibration {
            scale: 0.0,
            scale_std: 0.01,
            boresight_rad: 0.0,
            boresight_std_rad: 0.0,
            bias_mps: [0.0, f64::NAN],
            bias_std_mps: [0.0; 2],
            noise_ratio: [1.0; 2],
            seconds: 60.0,
        };
        assert!(c.check().unwrap_err().contains("bias_mps"));
        let c = SourceCalibration {
            bias_mps: [0.0; 2],
            noise_ratio: [-1.0, 1.0],
            ..c
        };
        assert!(c.check().unwrap_err().contains("noise_ratio"));
        assert_eq!(c.inflation(), Vector2::new(1.0, 1.0));
        // a bias is subtracted only where it stands out of its sigma
        let c = SourceCalibration {
            bias_mps: [0.09, 0.05],
            bias_std_mps: [0.09, 0.01],
            ..c
        };
        assert_eq!(c.significant_bias(), Vector2::new(0.0, 0.05));
        assert_eq!(Learner::from(Some(c)).bias(), Vector2::new(0.0, 0.05));
    }
}
