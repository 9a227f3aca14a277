//! A frozen onboard stream: a CAN gateway or ECU that goes on sending its last wheel
//! speeds. The innovation monitor finds it only after the frozen readings have pulled the
//! filter along with them for seconds (its innovations are taken against a state those
//! readings already moved); the IMU tells at once. Four wheel speeds that repeat bit for
//! bit while the car moves, and while the IMU integrates a change of speed far beyond
//! what its biases and tilt allow, are frozen: every source that reads them is suspended
//! until they change again.
//!
//! Real wheel speeds repeat too: a CAN message sampled faster than it is sent repeats for
//! a few samples (0.06 s at most in the ReV-StED sample's 50 Hz, 0.02 s resolution;
//! never on the Toyota; 0.06 s in the simulated drives), and at a steady cruise a coarse
//! resolution can hold them longer. That is why repetition alone decides nothing: the
//! speed has to change under them.

use serde::{Deserialize, Serialize};

/// The change of longitudinal speed the IMU must integrate under wheel speeds that do not
/// change (m/s), at least: what a consumer IMU's 1 deg tilt (0.17 m/s²) integrates over a
/// second of repetition; above it, twice the wheel speeds' own resolution, so that a
/// quantised wheel that has not ticked over yet is not frozen.
const MIN_DV: f64 = 0.15;
/// The resolution assumed until the stream shows its own (m/s): 1 km/h, the coarsest in
/// common use.
const COARSEST: f64 = 1.0 / 3.6;
/// Repetitions shorter than this are never frozen (s): four times the longest that real
/// CAN data showed.
const MIN_RUN_S: f64 = 0.25;

/// The state of the check over the current run of repeated wheel speeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WheelFreeze {
    /// The last sample's time (s) and wheel speeds (m/s).
    last: Option<(f64, [f64; 4])>,
    /// The smallest change of a wheel speed seen between two samples (m/s): the stream's
    /// resolution.
    quantum: f64,
    /// When the run of repeated readings began (s) and the change of speed the IMU
    /// integrated since (m/s); `None`: they changed at the last sample, or the car stands.
    run: Option<(f64, f64)>,
    /// The run went past the thresholds: frozen until the wheels change.
    frozen: bool,
}

impl Default for WheelFreeze {
    fn default() -> Self {
        WheelFreeze {
            last: None,
            quantum: COARSEST,
            run: None,
            frozen: false,
        }
    }
}

impl WheelFreeze {
    /// One onboard sample's wheel speeds at `t`; whether the stream is frozen now.
    pub fn on_wheels(&mut self, t: f64, wheels: [f64; 4]) -> bool {
        let previous = self.last.replace((t, wheels));
        let Some((t0, before)) = previous else {
            return false;
        };
        for (a, b) in wheels.iter().zip(&before) {
            let d = (a - b).abs();
            if d > 0.0 && d.is_finite() {
                self.quantum = self.quantum.min(d);
            }
        }
        if before == wheels && wheels.iter().any(|w| *w != 0.0) {
            self.run.get_or_insert((t0, 0.0));
        } else {
            self.run = None;
            self.frozen = false;
        }
        self.frozen
    }

    /// The IMU's longitudinal acceleration (m/s², gravity taken out) over the `dt` (s)
    /// up to `t`.
    pub fn on_acceleration(&mut self, t: f64, a_x: f64, dt: f64) {
        if let Some((since, dv)) = &mut self.run {
            *dv += a_x * dt;
            if t - *since >= MIN_RUN_S && dv.abs() > MIN_DV.max(2.0 * self.quantum) {
                self.frozen = true;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` samples at 100 Hz from `t`, wheels `w`, the IMU sensing `a`; when it froze.
    fn drive(f: &mut WheelFreeze, t: &mut f64, n: usize, w: [f64; 4], a: f64) -> Option<f64> {
        let mut at = None;
        for _ in 0..n {
            *t += 0.01;
            f.on_acceleration(*t, a, 0.01);
            if f.on_wheels(*t, w) && at.is_none() {
                at = Some(*t);
            }
        }
        at
    }

    #[test]
    fn repeated_wheels_are_frozen_only_once_the_imu_says_the_speed_changed_under_them() {
        let mut f = WheelFreeze::default();
        let mut t = 0.0;
        // a stream of 0.05 km/h resolution
        f.on_wheels(t, [20.0, 20.0, 20.0, 20.0]);
        let w = [20.0 + 0.05 / 3.6, 20.0, 20.0, 20.0];
        // a steady cruise: repeated readings, a little acceleration, for a long while
        assert_eq!(drive(&mut f, &mut t, 500, w, 0.01), None);
        // hard braking under readings that repeat for a CAN message's time: nothing
        let w = [19.0, 19.0, 19.0, 19.0];
        assert_eq!(drive(&mut f, &mut t, 10, w, -8.0), None);
        // braking at 2 m/s² under frozen readings: frozen after 0.25 s (0.5 m/s)
        let w = [18.0, 18.0, 18.0, 18.0];
        let start = t;
        let at = drive(&mut f, &mut t, 100, w, -2.0).expect("frozen");
        assert!(
            (at - start - 0.26).abs() < 0.015,
            "frozen after {:.2} s",
            at - start
        );
        // a new reading ends it
        assert!(!f.on_wheels(t + 0.01, [17.0, 17.0, 17.0, 17.0]));
    }

    #[test]
    fn a_coarse_stream_is_allowed_twice_its_resolution() {
        let mut f = WheelFreeze::default();
        let mut t = 0.0;
        // 1 km/h steps: a slow deceleration ticks the wheels over every 2.8 s
        for k in 0..10 {
            let v = 20.0 - f64::from(k) / 3.6;
            assert_eq!(drive(&mut f, &mut t, 280, [v; 4], -0.1), None, "step {k}");
        }
    }

    #[test]
    fn a_car_at_rest_is_never_frozen() {
        let mut f = WheelFreeze::default();
        let mut t = 0.0;
        assert_eq!(drive(&mut f, &mut t, 1000, [0.0; 4], 1.0), None);
    }
}
