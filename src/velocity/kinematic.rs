//! The kinematic OSD baseline: speed from the wheel speeds, lateral velocity from a
//! kinematic single-track model with the steering angle.
//!
//! * `v_x`: mean of the rear wheel speeds and of the front ones projected on the body
//!   axis (`v_front cos δ`), where `δ = steering_wheel_angle / steering_ratio`;
//! * `v_y`: the kinematic CoG slip, `v_y = v_x tan δ l_r / l` (no tyre slip angles);
//! * variance: `σ_x = a_x + b_x |v_x| + c_x |dv_x/dt|` (tyre radius error, quantisation,
//!   and the longitudinal slip a driven or braked wheel needs, which grows with the
//!   acceleration) and
//!   `σ_y = a_y + b_y |a_lat|` (the tyres' slip angles grow with lateral acceleration,
//!   which the kinematic model ignores). The defaults are set from the simulated
//!   training split's baseline errors; `driftless eval` reports the calibration.

use nalgebra::Vector2;

use super::{SourceState, VelocityEstimate, VelocityFrame, VelocitySource};
use crate::sensors::OnboardSample;

/// Geometry and the variance model of the kinematic baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KinematicParams {
    /// Wheelbase `l` (m).
    pub wheelbase: f64,
    /// CoG to rear axle `l_r` (m).
    pub cog_to_rear_axle: f64,
    /// Steering wheel angle / road-wheel angle (1).
    pub steering_ratio: f64,
    /// `σ_x = sigma_x_abs + sigma_x_rel |v_x|` (m/s, 1).
    pub sigma_x_abs: f64,
    /// See `sigma_x_abs`.
    pub sigma_x_rel: f64,
    /// See `sigma_x_abs` (s).
    pub sigma_x_per_accel: f64,
    /// `σ_y = sigma_y_abs + sigma_y_slip |v_x a_lat|` (m/s, s²/m).
    pub sigma_y_abs: f64,
    /// See `sigma_y_abs`.
    pub sigma_y_slip: f64,
}

impl KinematicParams {
    /// The geometry of a vehicle with the default variance model.
    pub fn new(wheelbase: f64, cog_to_front_axle: f64, steering_ratio: f64) -> KinematicParams {
        KinematicParams {
            wheelbase,
            cog_to_rear_axle: wheelbase - cog_to_front_axle,
            steering_ratio,
            sigma_x_abs: 0.05,
            sigma_x_rel: 0.012,
            // a tyre's slip stiffness is about 15 times its load: slip ratio a / (15 g),
            // times the speed; 0.1 s bounds it to 35 m/s
            sigma_x_per_accel: 0.1,
            sigma_y_abs: 0.03,
            // the kinematic model has the rear axle roll without slip; in a curve its
            // tyres run at a slip angle of about a_lat / (20 g) (a cornering stiffness of
            // 20 times the load per radian), which moves the CoG sideways by v_x times it
            sigma_y_slip: 1.0 / (20.0 * crate::units::G),
        }
    }
}

/// Seconds over which the wheel-speed derivative is smoothed.
const ACCEL_TIME: f64 = 0.2;

/// The kinematic OSD baseline.
#[derive(Debug, Clone)]
pub struct Kinematic {
    params: KinematicParams,
    /// The previous `(t, v_x)` and the smoothed derivative of `v_x` (m/s²).
    previous: Option<(f64, f64)>,
    accel: f64,
}

impl Kinematic {
    /// A baseline for one vehicle.
    pub fn new(params: KinematicParams) -> Kinematic {
        Kinematic {
            params,
            previous: None,
            accel: 0.0,
        }
    }
}

impl VelocitySource for Kinematic {
    fn name(&self) -> &'static str {
        "kinematic"
    }

    fn on_onboard(&mut self, s: &OnboardSample) -> Option<VelocityEstimate> {
        let p = &self.params;
        let delta = s.steering_wheel_angle / p.steering_ratio;
        let front = 0.5 * (s.wheel_speed_fl + s.wheel_speed_fr) * delta.cos();
        let rear = 0.5 * (s.wheel_speed_rl + s.wheel_speed_rr);
        let vx = 0.5 * (front + rear);
        let vy = vx * delta.tan() * p.cog_to_rear_axle / p.wheelbase;
        if let Some((t0, v0)) = self.previous
            && s.t > t0
        {
            let alpha = ((s.t - t0) / ACCEL_TIME).min(1.0);
            self.accel += ((vx - v0) / (s.t - t0) - self.accel) * alpha;
        }
        self.previous = Some((s.t, vx));
        let sx = p.sigma_x_abs + p.sigma_x_rel * vx.abs() + p.sigma_x_per_accel * self.accel.abs();
        let sy = p.sigma_y_abs + p.sigma_y_slip * (vx * s.lateral_acceleration).abs();
        Some(VelocityEstimate {
            t: s.t,
            v: Vector2::new(vx, vy),
            var: Vector2::new(sx * sx, sy * sy),
            parts: None,
            frame: VelocityFrame::Body,
        })
    }

    fn reset(&mut self) {
        self.previous = None;
        self.accel = 0.0;
    }

    fn save(&self) -> SourceState {
        #[derive(serde::Serialize)]
        struct State {
            previous: Option<(f64, f64)>,
            accel: f64,
        }
        SourceState::of(&State {
            previous: self.previous,
            accel: self.accel,
        })
        // two numbers: nothing that does not serialize
        .unwrap_or_default()
    }

    fn load(&mut self, state: &SourceState) -> Result<(), String> {
        if state.is_none() {
            self.reset(); // a snapshot of a server whose kinematic source kept nothing
            return Ok(());
        }
        #[derive(serde::Deserialize)]
        struct State {
            previous: Option<(f64, f64)>,
            accel: f64,
        }
        let s: State = state.typed()?;
        if !s.accel.is_finite()
            || s.previous
                .is_some_and(|(t, v)| !(t.is_finite() && v.is_finite()))
        {
            return Err("kinematic state: not finite".into());
        }
        self.previous = s.previous;
        self.accel = s.accel;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(speed: f64, steering_wheel_angle: f64, lat: f64) -> OnboardSample {
        OnboardSample::rolling(speed, steering_wheel_angle, lat)
    }

    #[test]
    fn straight_ahead_is_the_wheel_speed() {
        let mut k = Kinematic::new(KinematicParams::new(2.6, 1.2, 15.0));
        let e = k.on_onboard(&sample(10.0, 0.0, 0.0)).expect("estimate");
        assert!((e.v - Vector2::new(10.0, 0.0)).norm() < 1e-12);
        assert_eq!(e.frame, VelocityFrame::Body);
    }

    #[test]
    fn steering_left_gives_the_kinematic_slip_to_the_left() {
        let p = KinematicParams::new(2.6, 1.2, 15.0);
        let mut k = Kinematic::new(p);
        let sw = 15.0 * 0.1; // 0.1 rad at the road wheels
        let e = k.on_onboard(&sample(5.0, sw, 1.0)).expect("estimate");
        let vx = 0.5 * (5.0 * 0.1f64.cos() + 5.0);
        assert!((e.v.x - vx).abs() < 1e-12);
        assert!((e.v.y - vx * 0.1f64.tan() * 1.4 / 2.6).abs() < 1e-12);
        assert!(e.v.y > 0.0);
        // more lateral acceleration, more lateral variance
        let hard = k.on_onboard(&sample(5.0, sw, 8.0)).expect("estimate");
        assert!(hard.var.y > e.var.y);
    }

    #[test]
    fn accelerating_widens_the_longitudinal_variance_and_a_snapshot_keeps_it() {
        let mut k = Kinematic::new(KinematicParams::new(2.6, 1.2, 15.0));
        let at = |t: f64, v: f64| OnboardSample {
            t,
            ..sample(v, 0.0, 0.0)
        };
        let steady = (0..50)
            .map(|i| k.on_onboard(&at(f64::from(i) * 0.02, 10.0)))
            .last()
            .flatten()
            .expect("estimate");
        // 3 m/s² for a second: the wheels slip, the speed is less certain
        let mut hard = steady;
        for i in 0..50 {
            let t = 1.0 + f64::from(i) * 0.02;
            hard = k
                .on_onboard(&at(t, 10.0 + 3.0 * (t - 1.0)))
                .expect("estimate");
        }
        let sx = |e: &VelocityEstimate| e.var.x.sqrt();
        let expected = 0.05 + 0.012 * hard.v.x + 0.1 * 3.0;
        assert!(
            (sx(&hard) - expected).abs() < 0.01,
            "{} vs {expected}",
            sx(&hard)
        );
        assert!(sx(&steady) < 0.05 + 0.012 * 10.0 + 1e-9);
        // the derivative is state: a snapshot carries it
        let mut back = Kinematic::new(KinematicParams::new(2.6, 1.2, 15.0));
        back.load(&k.save()).expect("load");
        let t = 2.0;
        let (a, b) = (
            k.on_onboard(&at(t, 13.0)).expect("estimate"),
            back.on_onboard(&at(t, 13.0)).expect("estimate"),
        );
        assert_eq!(a, b);
        assert!(
            back.load(
                &SourceState::of(&serde_json::json!({"previous": null, "accel": "x"}))
                    .expect("a state")
            )
            .is_err()
        );
    }
}
