//! The evidential head's Normal-Inverse-Gamma parameters and what the filter takes from
//! them (paper eq. for delta_v; design notes, "NIG output").

use nalgebra::Vector2;

use crate::velocity::{Variance, VelocityEstimate, VelocityFrame};

/// NIG parameters per axis `[v_x, v_y]`, physical units (m/s, and m²/s² for `beta`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nig {
    /// Mean velocity.
    pub gamma: [f32; 2],
    /// Inverse-variance weight of the mean (> 0).
    pub nu: [f32; 2],
    /// Inverse-gamma shape (> 1).
    pub alpha: [f32; 2],
    /// Inverse-gamma scale (> 0).
    pub beta: [f32; 2],
}

impl Nig {
    /// From a backend's output in bundle order
    /// `gamma_x, gamma_y, nu_x, nu_y, alpha_x, alpha_y, beta_x, beta_y`.
    pub fn from_output(o: &[f32; 8]) -> Nig {
        Nig {
            gamma: [o[0], o[1]],
            nu: [o[2], o[3]],
            alpha: [o[4], o[5]],
            beta: [o[6], o[7]],
        }
    }

    /// Back to the bundle order.
    pub fn to_output(&self) -> [f32; 8] {
        [
            self.gamma[0],
            self.gamma[1],
            self.nu[0],
            self.nu[1],
            self.alpha[0],
            self.alpha[1],
            self.beta[0],
            self.beta[1],
        ]
    }

    /// Aleatoric variance `beta / (alpha - 1)`: noise in the data.
    pub fn aleatoric(&self) -> Vector2<f64> {
        Vector2::from_fn(|i, _| f64::from(self.beta[i]) / (f64::from(self.alpha[i]) - 1.0))
    }

    /// Epistemic variance `beta / (nu (alpha - 1))`: the model's own uncertainty.
    pub fn epistemic(&self) -> Vector2<f64> {
        Vector2::from_fn(|i, _| {
            f64::from(self.beta[i]) / (f64::from(self.nu[i]) * (f64::from(self.alpha[i]) - 1.0))
        })
    }

    /// The parameters are usable: finite, `nu, beta > 0`, `alpha > 1`.
    pub fn is_valid(&self) -> bool {
        (0..2).all(|i| {
            self.gamma[i].is_finite()
                && self.nu[i].is_finite()
                && self.nu[i] > 0.0
                && self.alpha[i].is_finite()
                && self.alpha[i] > 1.0
                && self.beta[i].is_finite()
                && self.beta[i] > 0.0
        })
    }

    /// The estimate the filter fuses: `v = gamma`, total variance = aleatoric + epistemic.
    pub fn estimate(&self, t: f64, frame: VelocityFrame) -> VelocityEstimate {
        let (aleatoric, epistemic) = (self.aleatoric(), self.epistemic());
        VelocityEstimate {
            t,
            v: Vector2::new(f64::from(self.gamma[0]), f64::from(self.gamma[1])),
            var: aleatoric + epistemic,
            parts: Some(Variance {
                aleatoric,
                epistemic,
            }),
            frame,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variances_follow_the_design_notes() {
        let nig = Nig::from_output(&[1.0, -0.5, 2.0, 4.0, 3.0, 1.5, 0.02, 0.01]);
        assert_eq!(Nig::from_output(&nig.to_output()), nig);
        let e = nig.estimate(7.0, VelocityFrame::Horizontal);
        let parts = e.parts.expect("parts");
        approx::assert_relative_eq!(parts.aleatoric.x, 0.02 / 2.0, epsilon = 1e-9);
        approx::assert_relative_eq!(parts.epistemic.x, 0.02 / (2.0 * 2.0), epsilon = 1e-9);
        approx::assert_relative_eq!(parts.aleatoric.y, 0.01 / 0.5, epsilon = 1e-9);
        approx::assert_relative_eq!(parts.epistemic.y, 0.01 / (4.0 * 0.5), epsilon = 1e-9);
        approx::assert_relative_eq!(e.var, parts.aleatoric + parts.epistemic);
        assert_eq!(e.v, Vector2::new(1.0, -0.5));
        assert!(nig.is_valid());
        let mut bad = nig;
        bad.alpha[1] = 1.0;
        assert!(!bad.is_valid(), "alpha must exceed 1 for a finite variance");
    }
}
