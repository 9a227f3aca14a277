//! Integrity: how far from the estimate the vehicle can be, at a stated risk, and
//! whether that is too far to act on.
//!
//! The horizontal protection level of a pose bounds its error at the integrity risk
//! under the filter's Gaussian: with `λ` the largest eigenvalue of the horizontal
//! covariance, `|e|² ≤ λ eᵀP⁻¹e` and `eᵀP⁻¹e` is χ² with 2 degrees of freedom, whose tail
//! is `exp(-r²/2)`; so `P(|e| > r) ≤ exp(-r²/(2λ))` and `HPL = sqrt(-2 ln(risk) λ)`
//! (3.72 σ of the major axis at 1e-3). The bound is exact for a circular covariance and
//! conservative otherwise. It is only as honest as the covariance: `driftless eval`
//! measures how often the error exceeded it (the misleading-information rate).

use nalgebra::Matrix2;

/// What a pose's integrity is judged against.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Integrity {
    /// Probability per pose that the error exceeds the protection level.
    pub risk: f64,
    /// Horizontal alert limit (m): a protection level above it raises the alert.
    pub alert_limit_m: f64,
}

impl Default for Integrity {
    /// 1e-3 per pose and 1.5 m, about half a lane.
    fn default() -> Self {
        Integrity {
            risk: 1e-3,
            alert_limit_m: 1.5,
        }
    }
}

impl Integrity {
    /// Both fields in range; the error names the field.
    pub fn check(&self) -> Result<(), String> {
        if !(self.risk > 0.0 && self.risk < 1.0) {
            return Err("integrity_risk: must be within (0, 1)".into());
        }
        if !(self.alert_limit_m.is_finite() && self.alert_limit_m > 0.0) {
            return Err("alert_limit_m: must be a finite number > 0".into());
        }
        Ok(())
    }

    /// The horizontal protection level (m) of a horizontal position covariance (m²);
    /// infinite for one that is not finite.
    pub fn protection_level(&self, cov: &Matrix2<f64>) -> f64 {
        let (a, b, d) = (cov[(0, 0)], 0.5 * (cov[(0, 1)] + cov[(1, 0)]), cov[(1, 1)]);
        let major = 0.5 * (a + d) + (0.25 * (a - d) * (a - d) + b * b).sqrt();
        if !major.is_finite() {
            return f64::INFINITY;
        }
        (-2.0 * self.risk.ln() * major.max(0.0)).sqrt()
    }

    /// True when a protection level is above the alert limit: the pose is not good
    /// enough to act on at the configured risk.
    pub fn alert(&self, protection_level: f64) -> bool {
        exceeds(protection_level, self.alert_limit_m)
    }
}

/// `value > bound`, and true where either is not a number: an unknown error or level
/// never passes as within its bound.
pub fn exceeds(value: f64, bound: f64) -> bool {
    !matches!(
        value.partial_cmp(&bound),
        Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_circular_covariance_gets_the_exact_rayleigh_quantile() {
        let i = Integrity::default();
        let sigma = 0.4;
        let pl = i.protection_level(&(Matrix2::identity() * sigma * sigma));
        // P(|e| > r) = exp(-r² / 2σ²) for a circular Gaussian
        assert!(((-pl * pl / (2.0 * sigma * sigma)).exp() - 1e-3).abs() < 1e-12);
        assert!((pl / sigma - 3.7169).abs() < 1e-4);
        assert!(!i.alert(pl));
        assert!(i.alert(i.protection_level(&(Matrix2::identity() * 0.25))));
        assert!(i.alert(f64::NAN));
    }

    #[test]
    fn the_bound_holds_for_an_elongated_rotated_covariance() {
        // sample a 2-D Gaussian (deterministic generator) and count the errors beyond it
        let (s1, s2, angle) = (1.0f64, 0.2f64, 0.7f64);
        let (c, s) = (angle.cos(), angle.sin());
        let r = Matrix2::new(c, -s, s, c);
        let cov = r * Matrix2::new(s1 * s1, 0.0, 0.0, s2 * s2) * r.transpose();
        let i = Integrity {
            risk: 0.01,
            alert_limit_m: 1.0,
        };
        let pl = i.protection_level(&cov);
        let mut state = 42u64;
        let mut uniform = move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let n = 200_000;
        let mut beyond = 0;
        for _ in 0..n {
            let (u, v) = (uniform(), uniform());
            let rad = (-2.0 * u.ln()).sqrt();
            let (a, b) = (
                rad * (std::f64::consts::TAU * v).cos(),
                rad * (std::f64::consts::TAU * v).sin(),
            );
            let e = r * nalgebra::Vector2::new(s1 * a, s2 * b);
            if e.norm() > pl {
                beyond += 1;
            }
        }
        let rate = f64::from(beyond) / f64::from(n);
        // conservative (at most the risk) but not absurdly so for a 5:1 ellipse, whose
        // tail is nearly the major axis's alone (2 * (1 - Φ(3.03)) = 0.0024)
        assert!(rate <= 0.01 && rate > 0.001, "rate {rate}");
    }

    #[test]
    fn out_of_range_settings_are_refused_by_name() {
        let bad = Integrity {
            risk: 0.0,
            ..Integrity::default()
        };
        assert!(bad.check().unwrap_err().starts_with("integrity_risk"));
        let bad = Integrity {
            alert_limit_m: f64::INFINITY,
            ..Integrity::default()
        };
        assert!(bad.check().unwrap_err().starts_with("alert_limit_m"));
        Integrity::default().check().expect("defaults");
    }
}
