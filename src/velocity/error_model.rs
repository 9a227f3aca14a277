//! How a source's errors behave beyond the sigma it gives with each estimate, per axis,
//! in two parts for two readers:
//!
//! * for whoever reads the velocity (the wire), a sigma scale: its sigmas recalibrated so
//!   that they cover what they claim, from 10 % to 90 %;
//! * for the filter's actual covariance, a variance scale and the part of the error that
//!   is correlated over time, with its correlation time, of what is left once the
//!   filter's scale state has taken the drive's scale error out of `v_x`.
//!
//! Identified on the validation split (`driftless calibrate`) from the source's error
//! against the truth, normalised by its own sigma: the sigma scale minimises the largest
//! coverage error over the levels; the variance scale is the mean square of the
//! normalised error; the correlated part and its time are the least-squares fit of
//! `ρ exp(-lag/τ)` to the normalised error's autocorrelation. A filter that takes a
//! source at 10-100 Hz as white noise averages an error that lasts seconds away and
//! becomes sure of a position it does not know (`docs/filter.md`).

use serde::{Deserialize, Serialize};

use super::{VelocityEstimate, VelocitySource};
use crate::sensors::{ExternalVelocitySample, OnboardSample};

/// One axis of an [`ErrorModel`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisError {
    /// Factor on the sigma the source gives, for the velocity it reports: the one whose
    /// coverage is closest to nominal at every level from 10 % to 90 %.
    #[serde(default = "one")]
    pub sigma_scale: f64,
    /// Factor on the source's own variance for its error in the filter (1: its sigmas
    /// are right).
    pub variance_scale: f64,
    /// Fraction of the (scaled) variance that is correlated over time, in `[0, 1]`.
    pub correlated: f64,
    /// Correlation time of that part (s).
    pub tau_s: f64,
}

impl AxisError {
    /// Sigmas as given, errors white.
    pub const WHITE: AxisError = AxisError {
        sigma_scale: 1.0,
        variance_scale: 1.0,
        correlated: 0.0,
        tau_s: 1.0,
    };

    /// The correlated variance `ρ k` times `factor`, the white `(1 - ρ) k` kept: a new
    /// variance scale `k (1 - ρ + ρ f)` of which `ρ f / (1 - ρ + ρ f)` is correlated.
    pub fn with_correlated_scale(&self, factor: f64) -> AxisError {
        if factor == 1.0 {
            return *self;
        }
        let (k, rho) = (self.variance_scale, self.correlated);
        let total = 1.0 - rho + rho * factor;
        if !(factor.is_finite() && factor >= 0.0 && total > 0.0) {
            return *self;
        }
        AxisError {
            variance_scale: k * total,
            correlated: rho * factor / total,
            ..*self
        }
    }

    fn check(&self, axis: &str) -> Result<(), String> {
        if !(self.sigma_scale.is_finite() && self.sigma_scale > 0.0) {
            return Err(format!("{axis}.sigma_scale: must be finite and > 0"));
        }
        if !(self.variance_scale.is_finite() && self.variance_scale > 0.0) {
            return Err(format!("{axis}.variance_scale: must be finite and > 0"));
        }
        if !(0.0..=1.0).contains(&self.correlated) {
            return Err(format!("{axis}.correlated: must be within [0, 1]"));
        }
        if !(self.tau_s.is_finite() && self.tau_s > 0.0) {
            return Err(format!("{axis}.tau_s: must be finite and > 0"));
        }
        Ok(())
    }
}

fn one() -> f64 {
    1.0
}

/// A source's error model, `v_x` and `v_y` (in the source's frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ErrorModel {
    /// Along the vehicle.
    pub vx: AxisError,
    /// Across it.
    pub vy: AxisError,
}

impl ErrorModel {
    /// Sigmas as given, errors white: what a source without an identified model gets.
    pub const WHITE: ErrorModel = ErrorModel {
        vx: AxisError::WHITE,
        vy: AxisError::WHITE,
    };

    /// Every field finite and in range; the error names the field.
    pub fn check(&self) -> Result<(), String> {
        self.vx.check("vx")?;
        self.vy.check("vy")
    }

    /// The same variance scales, all of the error white (the ablation of the
    /// correlated-error states).
    pub fn white(&self) -> ErrorModel {
        let w = |a: AxisError| AxisError {
            correlated: 0.0,
            ..a
        };
        ErrorModel {
            vx: w(self.vx),
            vy: w(self.vy),
        }
    }

    /// The same model with the correlated part's variance times `factor` and the white
    /// part as it is.
    pub fn with_correlated_scale(&self, factor: f64) -> ErrorModel {
        self.with_correlated_scales(factor, factor)
    }

    /// [`with_correlated_scale`](Self::with_correlated_scale) per axis: the correlated
    /// variance of `v_x` times `vx`, of `v_y` times `vy` (what
    /// [`fit_consistency`](crate::eval::fit_consistency) fits).
    pub fn with_correlated_scales(&self, vx: f64, vy: f64) -> ErrorModel {
        ErrorModel {
            vx: self.vx.with_correlated_scale(vx),
            vy: self.vy.with_correlated_scale(vy),
        }
    }

    /// The factor per axis from the variance a source gives to the one it reports
    /// (the square of the sigma scale).
    pub fn reported_variance_scale(&self) -> nalgebra::Vector2<f64> {
        nalgebra::Vector2::new(self.vx.sigma_scale.powi(2), self.vy.sigma_scale.powi(2))
    }

    /// Variance scale per axis, for the filter.
    pub fn variance_scale(&self) -> nalgebra::Vector2<f64> {
        nalgebra::Vector2::new(self.vx.variance_scale, self.vy.variance_scale)
    }

    /// Correlated fraction per axis.
    pub fn correlated(&self) -> nalgebra::Vector2<f64> {
        nalgebra::Vector2::new(self.vx.correlated, self.vy.correlated)
    }

    /// Correlation time per axis (s).
    pub fn tau(&self) -> nalgebra::Vector2<f64> {
        nalgebra::Vector2::new(self.vx.tau_s, self.vy.tau_s)
    }

    /// Scales an estimate's variances by the sigma scale (and their aleatoric and
    /// epistemic parts alike).
    pub fn recalibrate(&self, e: &mut VelocityEstimate) {
        let k = self.reported_variance_scale();
        e.var = e.var.component_mul(&k);
        if let Some(p) = &mut e.parts {
            p.aleatoric = p.aleatoric.component_mul(&k);
            p.epistemic = p.epistemic.component_mul(&k);
        }
    }
}

impl Default for ErrorModel {
    fn default() -> Self {
        ErrorModel::WHITE
    }
}

/// A source's estimates with its error model applied: variances recalibrated, and the
/// model there for the session to read. Wraps every backend alike.
pub struct Recalibrated {
    inner: Box<dyn VelocitySource>,
    model: ErrorModel,
}

impl Recalibrated {
    /// `inner` under `model`.
    pub fn new(inner: Box<dyn VelocitySource>, model: ErrorModel) -> Recalibrated {
        Recalibrated { inner, model }
    }

    fn apply(&self, e: Option<VelocityEstimate>) -> Option<VelocityEstimate> {
        e.map(|mut e| {
            self.model.recalibrate(&mut e);
            e
        })
    }
}

impl VelocitySource for Recalibrated {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn on_onboard(&mut self, sample: &OnboardSample) -> Option<VelocityEstimate> {
        let e = self.inner.on_onboard(sample);
        self.apply(e)
    }
    fn on_external_velocity(
        &mut self,
        sample: &ExternalVelocitySample,
    ) -> Option<VelocityEstimate> {
        let e = self.inner.on_external_velocity(sample);
        self.apply(e)
    }
    fn scale_std(&self) -> f64 {
        self.inner.scale_std()
    }
    fn boresight_std(&self) -> f64 {
        self.inner.boresight_std()
    }
    fn onboard_delay_allowed(&self) -> Option<f64> {
        self.inner.onboard_delay_allowed()
    }
    fn error_model(&self) -> ErrorModel {
        self.model
    }
    fn reset(&mut self) {
        self.inner.reset();
    }
    fn save(&self) -> super::SourceState {
        self.inner.save()
    }
    fn load(&mut self, state: &super::SourceState) -> Result<(), String> {
        self.inner.load(state)
    }
    fn mark(&self) -> super::Mark {
        self.inner.mark()
    }
    fn rewind(&mut self, mark: super::Mark) {
        self.inner.rewind(mark);
    }
}

/// A source's error against the truth at one estimate: time (s), error (m/s), the sigma
/// it gave (m/s).
pub type ErrorSample = (f64, f64, f64);

/// The lags the autocorrelation is fitted at (s).
const LAGS_S: [f64; 10] = [0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0];

/// Identifies one axis from per-drive series of a source's errors (each in time order,
/// from one source at its own rate). `None` without enough data.
pub fn identify(series: &[Vec<ErrorSample>]) -> Option<AxisError> {
    let (mut sum_u2, mut n) = (0.0, 0usize);
    for s in series {
        for &(_, e, sigma) in s {
            if sigma > 0.0 && e.is_finite() {
                sum_u2 += (e / sigma).powi(2);
                n += 1;
            }
        }
    }
    if n < 100 || sum_u2 <= 0.0 {
        return None;
    }
    let variance_scale = sum_u2 / n as f64;
    let acf: Vec<(f64, f64)> = LAGS_S
        .iter()
        .filter_map(|&lag| autocorrelation(series, lag).map(|a| (lag, a)))
        .collect();
    // ρ exp(-lag/τ): for each τ on a log grid the best ρ is linear least squares
    let mut best = (f64::INFINITY, 0.0, 1.0);
    for k in 0..=120 {
        let tau = 0.05 * 10f64.powf(f64::from(k) / 30.0); // 0.05 s to 500 s
        let m: Vec<f64> = acf.iter().map(|(lag, _)| (-lag / tau).exp()).collect();
        let mm: f64 = m.iter().map(|v| v * v).sum();
        if mm <= 0.0 {
            continue;
        }
        let rho = (acf.iter().zip(&m).map(|((_, a), m)| a * m).sum::<f64>() / mm).clamp(0.0, 1.0);
        let sse: f64 = acf
            .iter()
            .zip(&m)
            .map(|((_, a), m)| (a - rho * m).powi(2))
            .sum();
        if sse < best.0 {
            best = (sse, rho, tau);
        }
    }
    Some(AxisError {
        sigma_scale: 1.0,
        variance_scale,
        correlated: best.1,
        tau_s: best.2,
    })
}

/// The coverage levels a sigma scale is fitted at.
const LEVELS: [f64; 9] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9];

/// The factor on a source's sigmas whose Gaussian coverage of its errors is closest to
/// nominal at the worst of the levels 10 % .. 90 % (on a log grid from 0.01 to 100),
/// with that worst coverage error. `None` without enough data.
pub fn fit_sigma_scale(series: &[Vec<ErrorSample>]) -> Option<(f64, f64)> {
    use statrs::distribution::{ContinuousCDF, Normal};
    let mut u: Vec<f64> = series
        .iter()
        .flatten()
        .filter(|(_, e, sigma)| *sigma > 0.0 && e.is_finite())
        .map(|&(_, e, sigma)| (e / sigma).abs())
        .collect();
    if u.len() < 100 {
        return None;
    }
    u.sort_by(f64::total_cmp);
    let normal = Normal::standard();
    let z: Vec<f64> = LEVELS
        .iter()
        .map(|l| normal.inverse_cdf(0.5 + l / 2.0))
        .collect();
    let n = u.len() as f64;
    let worst = |k: f64| {
        LEVELS
            .iter()
            .zip(&z)
            .map(|(l, z)| (u.partition_point(|v| *v <= z * k) as f64 / n - l).abs())
            .fold(0.0, f64::max)
    };
    (0..=400)
        .map(|i| 0.01 * 10f64.powf(f64::from(i) / 100.0))
        .map(|k| (k, worst(k)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// The autocorrelation of the normalised error at `lag` (s), pooled over the series: each
/// sample paired with the first one at least `lag` later (within a tenth of the lag or
/// two sample intervals).
fn autocorrelation(series: &[Vec<ErrorSample>], lag: f64) -> Option<f64> {
    let (mut cross, mut sq0, mut sq1, mut pairs) = (0.0, 0.0, 0.0, 0usize);
    for s in series {
        let u: Vec<(f64, f64)> = s
            .iter()
            .filter(|(_, e, sigma)| *sigma > 0.0 && e.is_finite())
            .map(|&(t, e, sigma)| (t, e / sigma))
            .collect();
        let mut j = 0;
        for i in 0..u.len() {
            let want = u[i].0 + lag;
            if j < i {
                j = i;
            }
            while j < u.len() && u[j].0 < want - 1e-9 {
                j += 1;
            }
            if j >= u.len() {
                break;
            }
            let step = if j + 1 < u.len() {
                u[j + 1].0 - u[j].0
            } else {
                0.0
            };
            if u[j].0 - want > (0.1 * lag).max(2.0 * step) {
                continue; // a gap in the series
            }
            cross += u[i].1 * u[j].1;
            sq0 += u[i].1 * u[i].1;
            sq1 += u[j].1 * u[j].1;
            pairs += 1;
        }
    }
    (pairs >= 50 && sq0 > 0.0 && sq1 > 0.0).then(|| cross / (sq0 * sq1).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A white part and a Gauss-Markov part of known variance and time, at 50 Hz.
    fn series(rho: f64, tau: f64, sigma_claimed: f64, seconds: f64, seed: u64) -> Vec<ErrorSample> {
        let mut state = seed;
        let mut normal = move || {
            // Box-Muller on a 64-bit LCG: deterministic on every machine
            let mut u = || {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (a, b) = (u(), u());
            (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
        };
        let dt = 0.02;
        let phi = (-dt / tau).exp();
        let mut c = normal() * rho.sqrt();
        (0..(seconds / dt) as usize)
            .map(|k| {
                c = phi * c + (rho * (1.0 - phi * phi)).sqrt() * normal();
                let e = c + (1.0 - rho).sqrt() * normal();
                (k as f64 * dt, e, sigma_claimed)
            })
            .collect()
    }

    #[test]
    fn identifies_the_scale_the_correlated_part_and_its_time() {
        // true sigma 1, claimed 0.5: variance scale 4; 60 % correlated over 3 s
        let s: Vec<_> = (0..20)
            .map(|k| series(0.6, 3.0, 0.5, 600.0, k + 1))
            .collect();
        let a = identify(&s).expect("enough data");
        // 12000 s of a 3 s process: about 4000 independent stretches, a few % spread
        assert!((a.variance_scale - 4.0).abs() < 0.2, "{a:?}");
        assert!((a.correlated - 0.6).abs() < 0.06, "{a:?}");
        assert!((a.tau_s - 3.0).abs() < 0.6, "{a:?}");
    }

    #[test]
    fn a_correlated_scale_keeps_the_white_part_and_scales_the_correlated_one() {
        let a = AxisError {
            sigma_scale: 0.7,
            variance_scale: 0.3,
            correlated: 0.8,
            tau_s: 4.0,
        };
        for f in [0.0, 0.1, 1.0, 3.0] {
            let b = a.with_correlated_scale(f);
            let white = |x: &AxisError| x.variance_scale * (1.0 - x.correlated);
            let corr = |x: &AxisError| x.variance_scale * x.correlated;
            assert!((white(&b) - white(&a)).abs() < 1e-12, "{f}: white {b:?}");
            assert!(
                (corr(&b) - f * corr(&a)).abs() < 1e-12,
                "{f}: correlated {b:?}"
            );
            assert_eq!((b.sigma_scale, b.tau_s), (a.sigma_scale, a.tau_s));
            assert!(b.check("vx").is_ok());
        }
        assert_eq!(a.with_correlated_scale(1.0), a);
        // per axis: each axis its own factor, the other untouched
        let m = ErrorModel {
            vx: a,
            vy: AxisError { tau_s: 20.0, ..a },
        };
        let b = m.with_correlated_scales(0.2, 3.0);
        assert_eq!(b.vx, m.vx.with_correlated_scale(0.2));
        assert_eq!(b.vy, m.vy.with_correlated_scale(3.0));
        assert_eq!(m.with_correlated_scales(1.0, 1.0), m);
    }

    #[test]
    fn the_sigma_scale_makes_the_coverage_nominal() {
        // errors of sigma 1 claimed as 0.5: a sigma scale of 2, and at it every level
        // within the sampling error of 30 000 draws
        let s: Vec<_> = (0..5)
            .map(|k| series(0.0, 1.0, 0.5, 120.0, k + 3))
            .collect();
        let (k, worst) = fit_sigma_scale(&s).expect("enough data");
        assert!((k - 2.0).abs() < 0.05, "k = {k}");
        assert!(worst < 0.01, "worst coverage error {worst}");
        assert!(fit_sigma_scale(&[s[0][..50].to_vec()]).is_none());
    }

    #[test]
    fn white_errors_have_no_correlated_part() {
        let s: Vec<_> = (0..5)
            .map(|k| series(0.0, 1.0, 1.0, 600.0, k + 7))
            .collect();
        let a = identify(&s).expect("enough data");
        assert!(a.correlated < 0.03, "{a:?}");
        assert!((a.variance_scale - 1.0).abs() < 0.05, "{a:?}");
    }

    #[test]
    fn a_model_out_of_range_is_refused_by_field() {
        let mut m = ErrorModel::WHITE;
        m.vy.correlated = 1.5;
        assert_eq!(
            m.check().unwrap_err(),
            "vy.correlated: must be within [0, 1]"
        );
        m.vy.correlated = 0.5;
        m.vx.tau_s = f64::NAN;
        assert!(m.check().unwrap_err().starts_with("vx.tau_s"));
    }

    #[test]
    fn recalibration_scales_the_total_and_both_parts() {
        let mut e = VelocityEstimate {
            t: 0.0,
            v: nalgebra::Vector2::new(10.0, 0.1),
            var: nalgebra::Vector2::new(0.01, 0.04),
            parts: Some(super::super::Variance {
                aleatoric: nalgebra::Vector2::new(0.006, 0.03),
                epistemic: nalgebra::Vector2::new(0.004, 0.01),
            }),
            frame: super::super::VelocityFrame::Body,
        };
        let m = ErrorModel {
            vx: AxisError {
                sigma_scale: 2f64.sqrt(),
                ..AxisError::WHITE
            },
            vy: AxisError {
                sigma_scale: 0.5f64.sqrt(),
                variance_scale: 3.0,
                ..AxisError::WHITE
            },
        };
        m.recalibrate(&mut e);
        assert!((e.var - nalgebra::Vector2::new(0.02, 0.02)).norm() < 1e-15);
        // the filter's variance scale is not the reported one
        assert_eq!(m.variance_scale(), nalgebra::Vector2::new(1.0, 3.0));
        let p = e.parts.expect("parts");
        assert!((p.aleatoric + p.epistemic - e.var).norm() < 1e-15);
    }
}
