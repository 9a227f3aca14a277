//! Initialisation, at standstill or in motion.
//!
//! * Heading, position and velocity come from GNSS once the car drives straight and
//!   steady: the course over the last second or more of fixes, the newest fix.
//! * Roll and pitch come from gravity: at standstill the mean specific force; in motion
//!   the recent mean with the vehicle's own acceleration taken out (the wheel-speed
//!   derivative along the car, speed times yaw rate across it).
//! * The gyro bias is the standstill mean (less the Earth's rotation) when the car stood;
//!   in motion it is left to the filter under the IMU grade's prior.
//! * The standstill means leave out the last [`HOLD`] seconds before the wheels turn:
//!   wheel speeds stamped late (CAN behind the IMU) still read zero while the car already
//!   moves off, and its acceleration in the mean is a tilt the filter cannot tell from an
//!   accelerometer bias (0.3 s at 2 m/s² in a 48 s standstill: 1.3 mrad).
//!
//! Every variance of the prior follows from what was measured: the fixes' own sigma, the
//! length of the course, the grade's bias figures.

use std::collections::VecDeque;

use nalgebra::{UnitQuaternion, Vector3};

use crate::filter::{Eskf, GradeSpec, Nominal, Prior};
use crate::sensors::{GnssSample, OnboardSample};

/// Speed over ground (m/s) from which the GNSS course is trusted as the heading.
const MIN_SPEED: f64 = 3.0;
/// Yaw rate (rad/s) up to which the course, turned on by half its span's yaw, is taken
/// as the current heading.
const MAX_YAW_RATE: f64 = 0.05;
/// Longitudinal acceleration (m/s²) up to which the course velocity, carried on by half
/// its span's speed change, is taken as the current one.
const MAX_ACCEL: f64 = 1.5;
/// How well the course's correction for the span's turning and speed change holds (the
/// yaw rate and acceleration change within it), as a fraction of the correction.
const CORRECTION_SIGMA: f64 = 0.3;
/// Seconds of fixes a course spans at least.
const COURSE_SPAN: f64 = 1.0;
/// Seconds of IMU and wheel speeds the in-motion levelling averages.
const LEVEL_SPAN: f64 = 1.0;
/// How well the vehicle's own acceleration is known when it is taken out (m/s² per axis):
/// the wheel-speed derivative over half a second and the lateral term.
const OWN_ACCEL_SIGMA: f64 = 0.1;
/// Heading allowance for the car's slip angle and the course's curvature (rad).
const SLIP_SIGMA: f64 = 0.02;
/// Seconds of standstill samples held back from the means until the standstill has
/// lasted past them: longer than any onboard delay the session compensates.
const HOLD: f64 = crate::sensors::MAX_ONBOARD_DELAY + 0.2;
/// Most samples held back, whatever a client's sample rate: half a second at 2 kHz.
const HOLD_SAMPLES: usize = 1000;
/// Position variance of a frame of the car's own (m²): any; it is put where the first
/// fix says when the frame is turned into the navigation frame.
const PROVISIONAL_POSITION_VAR: f64 = 1.0;
/// Heading variance of a frame of the car's own (rad²): its heading defines the frame,
/// so it is known (0.1 mrad, as well as a course under RTK fixes knows it). A heading
/// the filter took as unknown would turn with every lateral velocity error instead of
/// the velocity and tilt states (0.4 rad in 75 s of a garage's spiral ramps).
const PROVISIONAL_HEADING_VAR: f64 = 1e-8;

/// How the session started, for its status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Start {
    /// Levelled and gyro bias measured at standstill.
    Standstill,
    /// Levelled on the move, gyro bias from the grade's prior.
    InMotion,
}

impl Start {
    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            Start::Standstill => "standstill",
            Start::InMotion => "in_motion",
        }
    }
}

/// A course: heading, the newest antenna fix, the mean velocity, heading sigma.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
struct Course {
    heading: f64,
    fix: GnssSample,
    velocity: Vector3<f64>,
    heading_sigma: f64,
    velocity_sigma: f64,
    span: f64,
}

/// Collects what initialisation needs; yields the first state and its prior.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Initializer {
    antenna: Vector3<f64>,
    earth: Vector3<f64>,
    #[serde(default = "default_grade")]
    grade: (f64, f64, f64),
    standstill: bool,
    sum_f: Vector3<f64>,
    sum_w: Vector3<f64>,
    n: u32,
    /// The newest standstill samples, not yet in the sums (`HOLD`).
    #[serde(default)]
    held: VecDeque<(f64, Vector3<f64>, Vector3<f64>)>,
    fixes: Vec<GnssSample>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    course_fit: Option<Course>,
    #[serde(default)]
    recent: VecDeque<(f64, Vector3<f64>, Vector3<f64>)>,
    #[serde(default)]
    #[serde(with = "crate::packed::pairs")]
    speeds: VecDeque<(f64, f64)>,
    /// The standstill's means are of the standstill before a filter started in a frame
    /// of the car's own: a later stop, at another heading, would mix the Earth's rate of
    /// two attitudes into them.
    #[serde(default)]
    means_frozen: bool,
}

/// Navigation-grade figures for snapshots that predate the grades.
fn default_grade() -> (f64, f64, f64) {
    let g = crate::filter::ImuGrade::Navigation.spec();
    (g.accel_bias, g.gyro_bias, g.noise.gyro_white)
}

impl Initializer {
    /// For an antenna at `antenna` (vehicle frame) at latitude `latitude` (rad), with an
    /// IMU of `grade`.
    pub fn new(antenna: Vector3<f64>, latitude: f64, grade: &GradeSpec) -> Initializer {
        Initializer {
            antenna,
            earth: Eskf::earth_rate_enu(latitude),
            grade: (grade.accel_bias, grade.gyro_bias, grade.noise.gyro_white),
            standstill: false,
            sum_f: Vector3::zeros(),
            sum_w: Vector3::zeros(),
            n: 0,
            held: VecDeque::new(),
            fixes: Vec::new(),
            course_fit: None,
            recent: VecDeque::new(),
            speeds: VecDeque::new(),
            means_frozen: false,
        }
    }

    pub(crate) fn on_onboard(&mut self, s: &OnboardSample) {
        let v = s.mean_wheel_speed();
        self.standstill = v == 0.0;
        if !self.standstill {
            // the car may have moved off up to the onboard delay before this sample
            self.held.clear();
        }
        self.speeds.push_back((s.t, v));
        while self
            .speeds
            .front()
            .is_some_and(|(t, _)| s.t - t > 2.0 * LEVEL_SPAN)
        {
            self.speeds.pop_front();
        }
    }

    pub(crate) fn on_gnss(&mut self, s: &GnssSample) {
        self.fixes.push(*s);
        let keep = s.t - 2.0 * COURSE_SPAN;
        self.fixes.retain(|f| f.t >= keep);
        // a course over at least a second of fixes
        let Some(first) = self.fixes.iter().find(|f| s.t - f.t >= COURSE_SPAN) else {
            return;
        };
        let dt = s.t - first.t;
        let d = s.position - first.position;
        let v = d / dt;
        if v.xy().norm() < MIN_SPEED {
            self.course_fit = None;
            return;
        }
        // two independent fixes of sigma s: the difference has sigma s sqrt(2)
        let sigma = s.sigma.xy().norm().max(first.sigma.xy().norm());
        self.course_fit = Some(Course {
            heading: v.y.atan2(v.x),
            fix: *s,
            velocity: v,
            heading_sigma: sigma / d.xy().norm(),
            velocity_sigma: sigma / dt,
            span: dt,
        });
    }

    /// The wheel-speed derivative and mean speed over the last `LEVEL_SPAN`.
    fn speed_change(&self, t: f64) -> Option<(f64, f64)> {
        let (t1, v1) = *self.speeds.back()?;
        let &(t0, v0) = self.speeds.iter().find(|(ts, _)| t - ts <= LEVEL_SPAN)?;
        if t1 - t0 < 0.5 * LEVEL_SPAN {
            return None;
        }
        Some(((v1 - v0) / (t1 - t0), 0.5 * (v0 + v1)))
    }

    /// Gravity in the vehicle frame of the newest sample, from the recent specific force
    /// without the car's own acceleration: each sample turned into the newest one's frame
    /// by the gyro (the car pitches through a dip and rolls in a turn while the span
    /// lasts), less `ω × v` of the body and the speed's change, `(dv, v r, -v q)`.
    fn levelled_gravity(&self, dv: f64, speed: f64) -> Vector3<f64> {
        let mut sum = Vector3::zeros();
        // rotation from each sample's frame to the newest, integrated backwards
        let mut theta = Vector3::zeros();
        let mut later: Option<(f64, Vector3<f64>)> = None;
        for &(t, f, w) in self.recent.iter().rev() {
            if let Some((t1, w1)) = later {
                theta += 0.5 * (w + w1) * (t1 - t);
            }
            later = Some((t, w));
            let own = Vector3::new(dv, speed * w.z, -speed * w.y);
            let g = f - own;
            sum += g - theta.cross(&g);
        }
        sum / self.recent.len() as f64
    }

    /// One IMU sample at the CoG, vehicle frame. Returns the initial state when ready.
    pub(crate) fn on_imu(
        &mut self,
        t: f64,
        accel: &Vector3<f64>,
        gyro: &Vector3<f64>,
    ) -> Option<(Nominal, Prior, Start)> {
        if self.standstill {
            if self.means_frozen {
                return None;
            }
            self.held.push_back((t, *accel, *gyro));
            while let Some(&(ts, f, w)) = self.held.front() {
                if t - ts <= HOLD && self.held.len() <= HOLD_SAMPLES {
                    break;
                }
                self.sum_f += f;
                self.sum_w += w;
                self.n += 1;
                self.held.pop_front();
            }
            return None;
        }
        self.recent.push_back((t, *accel, *gyro));
        while self
            .recent
            .front()
            .is_some_and(|(ts, _, _)| t - ts > LEVEL_SPAN)
        {
            self.recent.pop_front();
        }
        let c = self.course_fit?;
        // not turning or speeding up much: the course, carried on, is the heading and
        // the velocity
        // without wheel speeds, the course's own speed taken as steady
        let (dv, speed) = self
            .speed_change(t)
            .unwrap_or((0.0, c.velocity.xy().norm()));
        let level = self.level(dv, speed)?;
        // the course is the mean over its span: the car has turned and sped up since
        let half = 0.5 * c.span;
        let heading = c.heading + level.yaw_rate * half;
        let v = c.velocity.xy().norm() + dv * half;
        let v_var =
            c.velocity_sigma.powi(2) + (CORRECTION_SIGMA * dv * half).powi(2) + 0.05f64.powi(2);
        let heading_var = c.heading_sigma.powi(2)
            + SLIP_SIGMA.powi(2)
            + (CORRECTION_SIGMA * level.yaw_rate * half).powi(2);
        let q = level.attitude(heading);
        let (x, prior) = self.state(
            &level,
            q,
            c.fix.position - q * self.antenna,
            c.fix.sigma.component_mul(&c.fix.sigma),
            Vector3::new(v * heading.cos(), v * heading.sin(), 0.0),
            v_var,
            heading_var,
        );
        Some((x, prior, level.start))
    }

    /// Lets go of the samples it kept for a start (the standstill's means stay): the
    /// filter has started.
    pub(crate) fn forget_samples(&mut self) {
        self.held = VecDeque::new();
        self.fixes = Vec::new();
        self.course_fit = None;
        self.recent = VecDeque::new();
        self.speeds = VecDeque::new();
    }

    /// Keeps the standstill's means as they are (see `means_frozen`).
    pub(crate) fn freeze_means(&mut self) {
        self.means_frozen = true;
    }

    /// Whether a fix came within `span` seconds before `t`.
    pub(crate) fn fix_within(&self, t: f64, span: f64) -> bool {
        self.fixes.last().is_some_and(|f| t - f.t <= span)
    }

    /// A state for a car that moves without GNSS: levelled as for a start, its heading
    /// and position those of a frame of its own (zero), its velocity the wheel speeds'
    /// along it. A filter from it runs until the first course turns it into the
    /// navigation frame (`Session`, [`crate::filter::Journal`]).
    pub(crate) fn provisional(&self, t: f64) -> Option<(Nominal, Prior)> {
        if self.standstill {
            return None;
        }
        let (dv, speed) = self.speed_change(t)?;
        let level = self.level(dv, speed)?;
        let q = level.attitude(0.0);
        let v_var = provisional_speed_var(speed);
        Some(self.state(
            &level,
            q,
            Vector3::zeros(),
            Vector3::repeat(PROVISIONAL_POSITION_VAR),
            q * Vector3::new(speed, 0.0, 0.0),
            v_var,
            PROVISIONAL_HEADING_VAR,
        ))
    }

    /// The gyro bias measured at standstill with the Earth's rate taken out for the
    /// attitude `q` (None: the car did not stand).
    pub(crate) fn gyro_bias_at(&self, q: &UnitQuaternion<f64>) -> Option<Vector3<f64>> {
        (self.n > 0).then(|| self.sum_w / f64::from(self.n) - q.inverse() * self.earth)
    }

    /// Roll and pitch and how well they and the gyro bias are known: from the standstill
    /// means where the car stood, else from the last second in motion. None while the
    /// car turns or speeds up too much to take its own acceleration out.
    fn level(&self, dv: f64, speed: f64) -> Option<Level> {
        self.level_as(dv, speed, self.n > 0)
    }

    /// Roll and pitch from the last second in motion, the wheels' speed, and what is
    /// known of them and of the gyro bias at a start in motion: what a filter that has
    /// driven since its standstill levels again from (None: the car stands, or turns or
    /// speeds up too much now).
    pub(crate) fn level_in_motion(&self, t: f64) -> Option<crate::filter::Relevel> {
        if self.standstill {
            return None;
        }
        let (dv, speed) = self.speed_change(t)?;
        let l = self.level_as(dv, speed, false)?;
        Some(crate::filter::Relevel {
            roll: l.roll,
            pitch: l.pitch,
            tilt_var: l.tilt_var,
            speed,
            speed_var: provisional_speed_var(speed),
            gyro_bias_var: l.gyro_bias_var,
        })
    }

    /// [`Initializer::level`] from the standstill's means (`standing`) or from the
    /// last second in motion.
    fn level_as(&self, dv: f64, speed: f64, standing: bool) -> Option<Level> {
        let yaw_rate =
            self.recent.iter().map(|(_, _, w)| w.z).sum::<f64>() / self.recent.len().max(1) as f64;
        if yaw_rate.abs() > MAX_YAW_RATE || dv.abs() > MAX_ACCEL {
            return None;
        }
        let (accel_bias, gyro_bias, gyro_white) = self.grade;
        let g = 9.81;
        let (f, start) = if standing {
            (self.sum_f / f64::from(self.n), Start::Standstill)
        } else {
            if self.recent.len() < 3 {
                return None;
            }
            (self.levelled_gravity(dv, speed), Start::InMotion)
        };
        let (gyro_bias_var, tilt_var) = match start {
            // the mean of n samples at the IMU rate (about 100 Hz): white noise over
            // n/100 s, and what stays of the bias's change (0.65 deg/h)
            Start::Standstill => (
                gyro_white * gyro_white / (f64::from(self.n) / 100.0) + 1e-11,
                (accel_bias / g).powi(2) + 4e-6,
            ),
            Start::InMotion => (
                gyro_bias * gyro_bias,
                (accel_bias / g).powi(2) + (OWN_ACCEL_SIGMA / g).powi(2),
            ),
        };
        Some(Level {
            roll: f.y.atan2(f.z),
            pitch: (-f.x).atan2((f.y * f.y + f.z * f.z).sqrt()),
            start,
            yaw_rate,
            gyro_bias_var,
            tilt_var,
        })
    }

    /// The first state and its prior from a levelling, an attitude with the heading put
    /// in, and what is known of position, velocity and heading.
    #[allow(clippy::too_many_arguments)]
    fn state(
        &self,
        level: &Level,
        q: UnitQuaternion<f64>,
        p: Vector3<f64>,
        p_var: Vector3<f64>,
        v: Vector3<f64>,
        v_var: f64,
        heading_var: f64,
    ) -> (Nominal, Prior) {
        let (accel_bias, _, _) = self.grade;
        let x = Nominal {
            p,
            v,
            q,
            b_a: Vector3::zeros(),
            b_w: self.gyro_bias_at(&q).unwrap_or_else(Vector3::zeros),
            s: 0.0,
            c: nalgebra::Vector2::zeros(),
            gnss: Vector3::zeros(),
            m: 0.0,
        };
        let prior = Prior {
            position: p_var,
            velocity: Vector3::new(v_var, v_var, 0.1f64.powi(2)),
            attitude: Vector3::new(level.tilt_var, level.tilt_var, heading_var),
            accel_bias: Vector3::repeat(accel_bias * accel_bias),
            gyro_bias: Vector3::repeat(level.gyro_bias_var),
            // the wheel-speed prior; the session puts its source's in its place
            scale: crate::velocity::WHEEL_SCALE_STD.powi(2),
            // the source's correlated error: raised to its own variance at its first
            // estimate (`Eskf::set_correlated_error`)
            correlated: nalgebra::Vector2::zeros(),
            // the receiver's: raised at the first fix (`Eskf::set_receiver_error`)
            gnss: Vector3::zeros(),
            // the source's mounting angle: the session puts its source's prior in
            boresight: 0.0,
        };
        (x, prior)
    }
}

/// The variance of a speed taken from the wheels (m²/s²): their scale's and 5 cm/s.
fn provisional_speed_var(speed: f64) -> f64 {
    (crate::velocity::WHEEL_SCALE_STD * speed).powi(2) + 0.05f64.powi(2)
}

/// Roll and pitch from gravity and how well they are known.
struct Level {
    roll: f64,
    pitch: f64,
    start: Start,
    /// The mean yaw rate over the levelling's span (rad/s).
    yaw_rate: f64,
    gyro_bias_var: f64,
    tilt_var: f64,
}

impl Level {
    fn attitude(&self, heading: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(self.roll, self.pitch, heading)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::ImuGrade;
    use crate::sensors::OnboardSample;

    fn osd(t: f64, speed: f64) -> OnboardSample {
        OnboardSample {
            t,
            ..OnboardSample::rolling(speed, 0.0, 0.0)
        }
    }

    fn nav() -> GradeSpec {
        ImuGrade::Navigation.spec()
    }

    #[test]
    fn levels_from_standstill_and_heads_along_the_gnss_course() {
        let lat = 48.0f64.to_radians();
        let mut init = Initializer::new(Vector3::new(0.0, 0.0, 1.0), lat, &nav());
        // standing, pitched 2 deg nose up (ISO: negative pitch), gyro bias 1e-4 on x
        let pitch: f64 = -2.0f64.to_radians();
        let tilt = UnitQuaternion::from_euler_angles(0.0, pitch, 0.0);
        let heading = 0.7;
        let q = UnitQuaternion::from_euler_angles(0.0, pitch, heading);
        let f = tilt.inverse() * Vector3::new(0.0, 0.0, 9.81);
        let w = Vector3::new(1e-4, 0.0, 0.0) + q.inverse() * Eskf::earth_rate_enu(lat);
        init.on_onboard(&osd(0.0, 0.0));
        for k in 0..200 {
            assert!(init.on_imu(-2.0 + f64::from(k) * 0.01, &f, &w).is_none());
        }
        init.on_onboard(&osd(0.1, 5.0));
        let dir = Vector3::new(heading.cos(), heading.sin(), 0.0);
        for k in 0..20 {
            let t = f64::from(k) * 0.1;
            init.on_gnss(&GnssSample {
                t,
                position: dir * 5.0 * t,
                sigma: Vector3::repeat(0.01),
            });
        }
        let (x, prior, start) = init
            .on_imu(2.0, &f, &Vector3::zeros())
            .expect("initialised");
        assert_eq!(start, Start::Standstill);
        let p = prior.covariance();
        let (r, pch, y) = x.q.euler_angles();
        assert!(r.abs() < 1e-9 && (pch - pitch).abs() < 1e-9 && (y - heading).abs() < 1e-9);
        assert!((x.b_w - Vector3::new(1e-4, 0.0, 0.0)).norm() < 1e-9);
        assert!((x.v.xy().norm() - 5.0).abs() < 1e-9, "{}", x.v);
        // positive definite but for the source's correlated error, which its first
        // estimate sets
        let free = p
            .fixed_view::<{ crate::filter::ErrorIndex::C }, { crate::filter::ErrorIndex::C }>(0, 0);
        assert!(free.into_owned().cholesky().is_some());
        // the position prior is the fix's own sigma
        assert!((prior.position.x - 1e-4).abs() < 1e-12);
    }

    #[test]
    fn a_standstill_levels_without_the_move_off_that_late_wheel_speeds_still_call_still() {
        let mut init = Initializer::new(Vector3::zeros(), 0.8, &nav());
        let level = Vector3::new(0.0, 0.0, 9.81);
        init.on_onboard(&osd(0.0, 0.0));
        // 10 s standing, then 0.3 s of 2 m/s² before the (late) wheel speeds turn
        for k in 0..1030 {
            let t = f64::from(k) * 0.01;
            let f = if t < 10.0 {
                level
            } else {
                level + Vector3::new(2.0, 0.0, 0.0)
            };
            assert!(init.on_imu(t, &f, &Vector3::zeros()).is_none());
        }
        init.on_onboard(&osd(10.3, 0.6));
        assert_eq!(init.n, 1030 - 50 - 1, "{} samples in the means", init.n);
        let pitch = (-init.sum_f.x / f64::from(init.n)).atan2(9.81);
        assert!(
            pitch.abs() < 1e-12,
            "pitch {pitch} from the held-back move-off"
        );
        // (without the hold the mean would have tilted by 0.3 s x 2 m/s² over 10.3 s:
        // 5.9 mrad)
    }

    #[test]
    fn levels_in_motion_without_the_cars_own_acceleration() {
        let grade = ImuGrade::Consumer.spec();
        let mut init = Initializer::new(Vector3::zeros(), 0.6, &grade);
        let (roll, pitch, heading) = (0.02f64, -0.03f64, 1.2f64);
        let tilt = UnitQuaternion::from_euler_angles(roll, pitch, 0.0);
        // accelerating at 0.3 m/s² from 15 m/s, turning at 0.01 rad/s
        let (a, r) = (0.3, 0.01);
        let mut out = None;
        let mut position = Vector3::zeros();
        let mut yaw = heading;
        for k in 0..300 {
            let t = f64::from(k) * 0.01;
            let v = 15.0 + a * t;
            if k > 0 {
                yaw += r * 0.01;
                position += Vector3::new(yaw.cos(), yaw.sin(), 0.0) * v * 0.01;
            }
            if k % 2 == 0 {
                init.on_onboard(&osd(t, v));
            }
            if k % 10 == 0 {
                init.on_gnss(&GnssSample {
                    t,
                    position,
                    sigma: Vector3::repeat(0.5),
                });
            }
            let f = Vector3::new(a, v * r, 0.0) + tilt.inverse() * Vector3::new(0.0, 0.0, 9.81);
            if let Some(x) = init.on_imu(t, &f, &Vector3::new(0.0, 0.0, r)) {
                out = Some((x, yaw));
                break;
            }
        }
        let ((x, prior, start), heading) = out.expect("initialised in motion");
        assert_eq!(start, Start::InMotion);
        let (r0, p0, y0) = x.q.euler_angles();
        // the levelling error is the lateral term's (the speed changes within the window)
        assert!((r0 - roll).abs() < 2e-3, "roll {r0} vs {roll}");
        assert!((p0 - pitch).abs() < 2e-3, "pitch {p0} vs {pitch}");
        // the course of the last fixes, turned on by half their span's yaw
        assert!((y0 - heading).abs() < 1e-3, "heading {y0} vs {heading}");
        assert_eq!(x.b_w, Vector3::zeros());
        // the gyro bias is the grade's prior, the position the fix's sigma
        assert!((prior.gyro_bias.z - grade.gyro_bias.powi(2)).abs() < 1e-15);
        assert!((prior.position.x - 0.25).abs() < 1e-12);
    }

    #[test]
    fn waits_while_turning_or_accelerating() {
        let mut init = Initializer::new(Vector3::zeros(), 0.8, &nav());
        for k in 0..20 {
            let t = f64::from(k) * 0.1;
            init.on_gnss(&GnssSample {
                t,
                position: Vector3::new(5.0 * t, 0.0, 0.0),
                sigma: Vector3::repeat(0.01),
            });
        }
        let g = Vector3::new(0.0, 0.0, 9.81);
        // turning
        for k in 0..50 {
            let t = 2.0 + f64::from(k) * 0.01;
            init.on_onboard(&osd(t, 5.0));
            assert!(init.on_imu(t, &g, &Vector3::new(0.0, 0.0, 0.3)).is_none());
        }
        // speeding up at 2 m/s²
        for k in 0..50 {
            let t = 2.5 + f64::from(k) * 0.01;
            init.on_onboard(&osd(t, 5.0 + 2.0 * (t - 2.5)));
            assert!(init.on_imu(t, &g, &Vector3::zeros()).is_none());
        }
        // steady
        let mut started = false;
        for k in 0..60 {
            let t = 3.0 + f64::from(k) * 0.01;
            init.on_onboard(&osd(t, 6.0));
            started |= init.on_imu(t, &g, &Vector3::zeros()).is_some();
        }
        assert!(started);
    }
}
