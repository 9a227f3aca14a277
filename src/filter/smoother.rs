//! A Rauch-Tung-Striebel smoother over a filter run's navigation states.
//!
//! The forward pass keeps, at every step where something other than time passed (an
//! update, a reset) and at the marks a caller asks for, the filter's state and covariance
//! after it, what it predicted just before it, and the transition from the step before
//! (the product of the IMU samples' transitions). The backward pass is the textbook RTS
//! recursion in the error state (Särkkä, "Bayesian Filtering and Smoothing", 2013,
//! sec. 8.2; the correction injected with [`Nominal::inject`]):
//!
//! ```text
//! C_k   = P_k Fᵀ P⁻_{k+1}⁻¹
//! x^s_k = x_k ⊕ C_k (x^s_{k+1} ⊖ x⁻_{k+1})
//! P^s_k = P_k + C_k (P^s_{k+1} - P⁻_{k+1}) C_kᵀ
//! ```
//!
//! It smooths the 15 navigation states alone, which is exact where the rest of the state
//! never correlates with them: a run without a velocity source (GNSS, zero-velocity
//! updates), whose smoothed velocity is the fine-tuning target of the learned sources
//! (`docs/filter.md`). Process noise added between steps (an inflation) is taken as part
//! of the prediction.

use nalgebra::SMatrix;

use super::state::{ErrorIndex, ErrorVec, Nominal};

/// The navigation error states: position, velocity, attitude, accelerometer and gyro bias.
pub const NAV: usize = ErrorIndex::NAVIGATION;
/// A covariance (or transition) of the navigation error states.
pub type NavCov = SMatrix<f64, NAV, NAV>;

/// A state at a marked time (smoothed, or as the filter had it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smoothed {
    /// Time of the mark (s).
    pub t: f64,
    /// The smoothed nominal state (its non-navigation parts are the filter's).
    pub x: Nominal,
    /// The smoothed covariance of the navigation error states.
    pub p: NavCov,
}

/// One step of the forward pass.
#[derive(Debug, Clone)]
struct Step {
    /// The caller's mark, if this is one.
    t: Option<f64>,
    /// The state after the step.
    x: Nominal,
    p: NavCov,
    /// What the filter predicted just before the step; `None` where nothing but time
    /// passed (a mark): the prediction is the state.
    prior: Option<(Nominal, NavCov)>,
    /// The transition from the step before.
    f: NavCov,
}

/// The forward pass of a filter run, for [`History::smooth`].
#[derive(Debug, Clone)]
pub struct History {
    steps: Vec<Step>,
    /// The transition since the last step.
    f: NavCov,
}

/// The navigation block of a full covariance or transition.
pub fn navigation_block<const M: usize>(m: &SMatrix<f64, M, M>) -> NavCov {
    m.fixed_view::<NAV, NAV>(0, 0).into_owned()
}

impl History {
    /// A history that starts at the filter's state `x` with covariance `p`.
    pub fn new(x: Nominal, p: NavCov) -> History {
        History {
            steps: vec![Step {
                t: None,
                x,
                p,
                prior: None,
                f: NavCov::identity(),
            }],
            f: NavCov::identity(),
        }
    }

    /// One IMU sample's transition.
    pub fn predict(&mut self, f: &NavCov) {
        self.f = f * self.f;
    }

    /// A step that changed the state: `prior` before it, `x` and `p` after.
    pub fn step(&mut self, prior: (Nominal, NavCov), x: Nominal, p: NavCov) {
        self.push(None, x, p, Some(prior));
    }

    /// A mark at time `t` with the filter's state then: [`History::smooth`] returns the
    /// smoothed state of each mark.
    pub fn mark(&mut self, t: f64, x: Nominal, p: NavCov) {
        self.push(Some(t), x, p, None);
    }

    fn push(&mut self, t: Option<f64>, x: Nominal, p: NavCov, prior: Option<(Nominal, NavCov)>) {
        let f = std::mem::replace(&mut self.f, NavCov::identity());
        self.steps.push(Step { t, x, p, prior, f });
    }

    /// The number of steps kept.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether nothing but the start is kept.
    pub fn is_empty(&self) -> bool {
        self.steps.len() <= 1
    }

    /// The filtered state at every mark, in order.
    pub fn marks(&self) -> impl Iterator<Item = Smoothed> + '_ {
        self.steps
            .iter()
            .filter_map(|s| s.t.map(|t| Smoothed { t, x: s.x, p: s.p }))
    }

    /// The smoothed state at every mark, in order. A step whose prediction has no
    /// Cholesky factor (never for a filter whose process noise is positive) starts the
    /// recursion afresh from the filtered state.
    pub fn smooth(&self) -> Vec<Smoothed> {
        let Some(last) = self.steps.last() else {
            return Vec::new();
        };
        let mut out = Vec::new();
        let (mut xs, mut ps) = (last.x, last.p);
        if let Some(t) = last.t {
            out.push(Smoothed { t, x: xs, p: ps });
        }
        for k in (0..self.steps.len() - 1).rev() {
            let (here, next) = (&self.steps[k], &self.steps[k + 1]);
            let (x_pred, p_pred) = next.prior.unwrap_or((next.x, next.p));
            (xs, ps) = match p_pred.cholesky() {
                Some(chol) => {
                    // C = P Fᵀ P⁻⁻¹, from P⁻ Cᵀ = F P (P and P⁻ symmetric)
                    let c = chol.solve(&(next.f * here.p)).transpose();
                    let d = xs.difference(&x_pred);
                    let mut dx = ErrorVec::zeros();
                    dx.fixed_rows_mut::<NAV>(0)
                        .copy_from(&(c * d.fixed_rows::<NAV>(0)));
                    let mut p = here.p + c * (ps - p_pred) * c.transpose();
                    p = 0.5 * (p + p.transpose());
                    (here.x.inject(&dx), p)
                }
                None => (here.x, here.p),
            };
            if let Some(t) = here.t {
                out.push(Smoothed { t, x: xs, p: ps });
            }
        }
        out.reverse();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Vector3, Vector6};

    /// Reproducible standard normals (Box-Muller on a 64-bit LCG).
    struct Normal(u64);

    impl Normal {
        fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn next(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    fn at(p: Vector3<f64>, v: Vector3<f64>) -> Nominal {
        Nominal {
            p,
            v,
            ..Nominal::identity()
        }
    }

    /// A linear problem the smoother must solve exactly: position and velocity along
    /// three axes (a constant-velocity model with acceleration noise), positions measured;
    /// the smoothed means are the batch least-squares solution of all measurements and
    /// the prior, and the smoothed covariances the inverse of its information at each step.
    #[test]
    fn the_smoothed_states_are_the_batch_solution_of_a_linear_problem() {
        let (dt, q_acc, r_pos, steps) = (0.5, 0.3, 0.4, 12);
        let mut rng = Normal(7);
        // the navigation state's p and v blocks carry the problem; the rest stays fixed
        let mut f = NavCov::identity();
        let mut q = NavCov::zeros();
        for k in 0..3 {
            f[(k, 3 + k)] = dt;
            q[(k, k)] = q_acc * q_acc * dt.powi(3) / 3.0;
            q[(k, 3 + k)] = q_acc * q_acc * dt * dt / 2.0;
            q[(3 + k, k)] = q[(k, 3 + k)];
            q[(3 + k, 3 + k)] = q_acc * q_acc * dt;
        }
        // attitude and biases: unit variance, no dynamics, never measured
        let mut p0 = NavCov::identity();
        for k in 0..6 {
            p0[(k, k)] = 4.0;
        }
        let x0 = Vector6::new(1.0, -2.0, 0.5, 2.0, 0.3, -0.1);
        let zs: Vec<Vector3<f64>> = (0..steps)
            .map(|_| Vector3::new(rng.next(), rng.next(), rng.next()) * 3.0)
            .collect();
        // forward: a Kalman filter with position measurements, recorded as the ESKF does
        let six = |x: &Nominal| Vector6::new(x.p.x, x.p.y, x.p.z, x.v.x, x.v.y, x.v.z);
        let from6 = |v: &Vector6<f64>| {
            at(
                Vector3::new(v[0], v[1], v[2]),
                Vector3::new(v[3], v[4], v[5]),
            )
        };
        let mut x = from6(&x0);
        let mut p = p0;
        let mut history = History::new(x, p);
        let mut filtered = Vec::new();
        let mut h = SMatrix::<f64, 3, NAV>::zeros();
        for k in 0..3 {
            h[(k, k)] = 1.0;
        }
        let r = SMatrix::<f64, 3, 3>::identity() * r_pos * r_pos;
        for (i, z) in zs.iter().enumerate() {
            let s6 = f.fixed_view::<6, 6>(0, 0) * six(&x);
            x = from6(&s6);
            p = f * p * f.transpose() + q;
            history.predict(&f);
            let prior = (x, p);
            let s = h * p * h.transpose() + r;
            let k = p * h.transpose() * s.try_inverse().unwrap();
            let y = z - x.p;
            let dx = k * y;
            x = from6(&(six(&x) + dx.fixed_rows::<6>(0)));
            p = (NavCov::identity() - k * h) * p;
            p = 0.5 * (p + p.transpose());
            history.step(prior, x, p);
            history.mark(i as f64, x, p);
            filtered.push(p);
        }
        let smoothed = history.smooth();
        assert_eq!(smoothed.len(), steps);
        // batch: the stacked state [x_1 .. x_n] (6 each), information form
        let n = 6 * steps;
        let mut info = nalgebra::DMatrix::<f64>::zeros(n, n);
        let mut rhs = nalgebra::DVector::<f64>::zeros(n);
        let f6 = f.fixed_view::<6, 6>(0, 0).into_owned();
        let q6_inv = q
            .fixed_view::<6, 6>(0, 0)
            .into_owned()
            .try_inverse()
            .unwrap();
        let p06_pred =
            f6 * p0.fixed_view::<6, 6>(0, 0) * f6.transpose() + q.fixed_view::<6, 6>(0, 0);
        let p06_inv = p06_pred.try_inverse().unwrap();
        let x1_prior = f6 * x0;
        let mut add = |i: usize, j: usize, m: &SMatrix<f64, 6, 6>| {
            let mut v = info.view_mut((6 * i, 6 * j), (6, 6));
            v += m;
        };
        add(0, 0, &p06_inv);
        rhs.rows_mut(0, 6).copy_from(&(p06_inv * x1_prior));
        for i in 1..steps {
            // x_i = F x_{i-1} + w: the quadratic (x_i - F x_{i-1})ᵀ Q⁻¹ (x_i - F x_{i-1})
            add(i, i, &q6_inv);
            add(i - 1, i - 1, &(f6.transpose() * q6_inv * f6));
            add(i, i - 1, &(-q6_inv * f6));
            add(i - 1, i, &(-f6.transpose() * q6_inv));
        }
        let h6 = h.fixed_view::<3, 6>(0, 0).into_owned();
        let r_inv = r.try_inverse().unwrap();
        for (i, z) in zs.iter().enumerate() {
            add(i, i, &(h6.transpose() * r_inv * h6));
            let mut b = rhs.rows_mut(6 * i, 6);
            b += h6.transpose() * r_inv * z;
        }
        let cov = info.clone().try_inverse().unwrap();
        let mean = &cov * rhs;
        for (i, s) in smoothed.iter().enumerate() {
            let got = six(&s.x);
            for j in 0..6 {
                let want = mean[6 * i + j];
                assert!(
                    (got[j] - want).abs() < 1e-9,
                    "step {i} state {j}: {} vs {want}",
                    got[j]
                );
                for l in 0..6 {
                    let want = cov[(6 * i + j, 6 * i + l)];
                    let got = s.p[(j, l)];
                    assert!(
                        (got - want).abs() < 1e-9,
                        "step {i} cov ({j},{l}): {got} vs {want}"
                    );
                }
            }
            // the never-measured states keep their prior
            assert!((s.p[(9, 9)] - 1.0).abs() < 1e-12);
        }
        // the last smoothed state is the filtered one, and smoothing never adds variance
        assert_eq!(smoothed[steps - 1].x, x);
        for (s, p) in smoothed.iter().zip(&filtered) {
            for j in 0..6 {
                assert!(s.p[(j, j)] <= p[(j, j)] + 1e-12);
            }
        }
        assert!(smoothed[0].p[(0, 0)] < 0.9 * filtered[0][(0, 0)]);
    }

    #[test]
    fn marks_between_updates_are_smoothed_from_the_update_after_them() {
        // a mark half-way between two steps with an identity transition: its smoothed
        // state is the next step's smoothed state (nothing happens in between)
        let x = at(Vector3::zeros(), Vector3::zeros());
        let p = NavCov::identity();
        let mut h = History::new(x, p);
        h.mark(0.5, x, p);
        let updated = at(Vector3::new(0.4, 0.0, 0.0), Vector3::zeros());
        let mut p1 = p;
        p1[(0, 0)] = 0.5;
        h.step((x, p), updated, p1);
        h.mark(1.0, updated, p1);
        let s = h.smooth();
        assert_eq!(s.len(), 2);
        assert!((s[0].x.p.x - 0.4).abs() < 1e-12);
        assert!((s[0].p[(0, 0)] - 0.5).abs() < 1e-12);
        assert_eq!(s[1].x, updated);
    }
}
