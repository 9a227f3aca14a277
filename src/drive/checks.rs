//! Sign-convention checks on a drive.
//!
//! Sign conventions are where vehicle data go wrong silently: a lateral
//! acceleration positive to the right, a heading clockwise instead of
//! counter-clockwise. Each check here tests one convention of
//! `docs/drive-format.md` against physics that must hold in any real or
//! simulated drive (e.g. lateral acceleration = speed x yaw rate), and is
//! skipped when the drive does not excite it enough to tell.

use nalgebra::{Rotation3, Vector3};
use serde::Serialize;

use super::Drive;
use super::stats::median;

/// Outcome of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CheckStatus {
    /// The data agree with the convention.
    Pass,
    /// The data contradict the convention.
    Fail,
    /// Not enough excitation (or data) to tell.
    Skipped,
}

/// One check's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    /// What was checked, e.g. `osd.lateral_acceleration_sign`.
    pub name: &'static str,
    /// Outcome.
    pub status: CheckStatus,
    /// The evidence, in words and numbers.
    pub detail: String,
}

/// Minimum number of excited samples for a check to decide.
const MIN_SAMPLES: usize = 50;
/// |Pearson r| a sign check needs to decide.
const MIN_CORRELATION: f64 = 0.5;
/// Below this mean wheel speed the OSD checks ignore a sample (m/s).
const MIN_SPEED_OSD: f64 = 1.0;
/// Below this speed the truth heading checks ignore a sample (m/s).
const MIN_SPEED_TRUTH: f64 = 3.0;

/// Pearson correlation of two equally long series.
pub fn correlation(a: &[f64], b: &[f64]) -> Option<f64> {
    let n = a.len().min(b.len());
    if n < 2 {
        return None;
    }
    let mean = |v: &[f64]| v[..n].iter().sum::<f64>() / n as f64;
    let (ma, mb) = (mean(a), mean(b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let (da, db) = (a[i] - ma, b[i] - mb);
        sab += da * db;
        saa += da * da;
        sbb += db * db;
    }
    let r = sab / (saa * sbb).sqrt();
    r.is_finite().then_some(r)
}

fn skipped(name: &'static str, detail: impl Into<String>) -> Check {
    Check {
        name,
        status: CheckStatus::Skipped,
        detail: detail.into(),
    }
}

/// A sign check: `x` and `y` must correlate positively.
fn sign_check(name: &'static str, what: &str, x: &[f64], y: &[f64], excited: usize) -> Check {
    if excited < MIN_SAMPLES {
        return skipped(name, format!("{excited} excited samples (< {MIN_SAMPLES})"));
    }
    match correlation(x, y) {
        None => skipped(name, "no variation"),
        Some(r) => Check {
            name,
            status: if r >= MIN_CORRELATION {
                CheckStatus::Pass
            } else if r <= -MIN_CORRELATION {
                CheckStatus::Fail
            } else {
                CheckStatus::Skipped
            },
            detail: format!("r({what}) = {r:.3} over {} samples", x.len()),
        },
    }
}

/// An angle between two things that should agree (deg): under 10 passes, over 30
/// fails (a frame or sign error), in between says nothing either way.
fn grade_angle(median_deg: f64) -> CheckStatus {
    if median_deg < 10.0 {
        CheckStatus::Pass
    } else if median_deg > 30.0 {
        CheckStatus::Fail
    } else {
        CheckStatus::Skipped
    }
}

fn wrap(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    (a + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI
}

fn osd_checks(drive: &Drive, out: &mut Vec<Check>) {
    let Some(osd) = &drive.onboard else { return };
    let moving: Vec<_> = osd
        .iter()
        .filter(|s| s.mean_wheel_speed() > MIN_SPEED_OSD)
        .collect();
    let v: Vec<f64> = moving.iter().map(|s| s.mean_wheel_speed()).collect();
    let yaw: Vec<f64> = moving.iter().map(|s| s.yaw_rate).collect();
    let turning = yaw.iter().filter(|w| w.abs() > 0.05).count();

    // Centripetal acceleration of a turn is v * yaw_rate, both positive to
    // the left in ISO 8855.
    let vw: Vec<f64> = v.iter().zip(&yaw).map(|(v, w)| v * w).collect();
    let lat: Vec<f64> = moving.iter().map(|s| s.lateral_acceleration).collect();
    let excited = vw.iter().filter(|a| a.abs() > 0.3).count();
    out.push(sign_check(
        "osd.lateral_acceleration_sign",
        "lateral_acceleration, speed * yaw_rate",
        &lat,
        &vw,
        excited,
    ));

    // In a left turn the right wheels run on the outer, longer path.
    let diff: Vec<f64> = moving
        .iter()
        .map(|s| 0.5 * (s.wheel_speed_fr + s.wheel_speed_rr - s.wheel_speed_fl - s.wheel_speed_rl))
        .collect();
    out.push(sign_check(
        "osd.yaw_rate_sign",
        "yaw_rate, right - left wheel speed",
        &yaw,
        &diff,
        turning,
    ));

    // Steering to the left curves the path to the left.
    let curvature: Vec<f64> = yaw.iter().zip(&v).map(|(w, v)| w / v).collect();
    let steer: Vec<f64> = moving.iter().map(|s| s.steering_wheel_angle).collect();
    out.push(sign_check(
        "osd.steering_sign",
        "steering_wheel_angle, yaw_rate / speed",
        &steer,
        &curvature,
        turning,
    ));
}

fn imu_checks(drive: &Drive, out: &mut Vec<Check>) {
    let Some(imu) = &drive.imu else { return };
    const NAME: &str = "imu.gravity_up";
    let rpy = drive
        .meta
        .mounts
        .imu
        .and_then(|m| m.rpy_rad)
        .unwrap_or([0.0; 3]);
    let r = Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2]);
    let Some(az) = median(imu.iter().map(|s| (r * s.accel).z).collect()) else {
        out.push(skipped(NAME, "no samples"));
        return;
    };
    // Specific force at rest is +g along the vehicle's up axis.
    let g = crate::units::G;
    out.push(Check {
        name: NAME,
        status: if az > 0.5 * g {
            CheckStatus::Pass
        } else if az < -0.5 * g {
            CheckStatus::Fail
        } else {
            CheckStatus::Skipped
        },
        detail: format!("median vehicle-frame specific force z = {az:.3} m/s^2"),
    });
}

fn truth_checks(drive: &Drive, out: &mut Vec<Check>) {
    let Some(truth) = &drive.truth else { return };
    // Course from the position track over >= 0.5 s against the direction of
    // the ENU velocity: catches a heading convention error in the importer.
    const HEADING: &str = "truth.heading";
    let mut residuals = Vec::new();
    let mut j = 0;
    for (i, a) in truth.iter().enumerate() {
        if j < i {
            j = i;
        }
        while j < truth.len() && truth[j].t - a.t < 0.5 {
            j += 1;
        }
        let Some(b) = truth.get(j) else { break };
        let v = a.velocity.xy();
        if v.norm() < MIN_SPEED_TRUTH || b.t - a.t > 2.0 {
            continue;
        }
        let d = (b.position - a.position).xy();
        residuals.push(wrap(d.y.atan2(d.x) - v.y.atan2(v.x)).abs().to_degrees());
    }
    out.push(match (residuals.len(), median(residuals.clone())) {
        (n, Some(m)) if n >= MIN_SAMPLES => Check {
            name: HEADING,
            status: grade_angle(m),
            detail: format!(
                "median |course(position track) - course(velocity)| = {m:.2} deg over {n} samples"
            ),
        },
        (n, _) => skipped(
            HEADING,
            format!("{n} samples faster than {MIN_SPEED_TRUTH} m/s"),
        ),
    });

    // The body x axis must point roughly along the velocity (small slip).
    const SLIP: &str = "truth.slip_angle";
    let slips: Vec<f64> = truth
        .iter()
        .filter(|s| s.velocity.xy().norm() >= MIN_SPEED_TRUTH)
        .map(|s| {
            let v_body: Vector3<f64> = s.orientation.inverse() * s.velocity;
            v_body.y.atan2(v_body.x).abs().to_degrees()
        })
        .collect();
    let n = slips.len();
    out.push(match median(slips) {
        Some(m) if n >= MIN_SAMPLES => Check {
            name: SLIP,
            status: grade_angle(m),
            detail: format!("median |slip angle| = {m:.2} deg over {n} samples"),
        },
        _ => skipped(
            SLIP,
            format!("{n} samples faster than {MIN_SPEED_TRUTH} m/s"),
        ),
    });

    // vx_h, vy_h must be the ENU velocity rotated by -yaw.
    const FRAMES: &str = "truth.horizontal_velocity";
    let errors: Vec<f64> = truth
        .iter()
        .map(|s| {
            let yaw = (s.orientation * Vector3::x()).xy();
            let yaw = yaw.y.atan2(yaw.x);
            let (sy, cy) = yaw.sin_cos();
            let vh = nalgebra::Vector2::new(
                cy * s.velocity.x + sy * s.velocity.y,
                -sy * s.velocity.x + cy * s.velocity.y,
            );
            (vh - s.velocity_h).norm()
        })
        .collect();
    let n = errors.len();
    out.push(match median(errors) {
        Some(m) => Check {
            name: FRAMES,
            status: if m < 0.01 {
                CheckStatus::Pass
            } else {
                CheckStatus::Fail
            },
            detail: format!("median |Rz(-yaw) v_enu - v_h| = {m:.4} m/s over {n} samples"),
        },
        None => skipped(FRAMES, "no samples"),
    });
}

/// Runs every check the drive's files allow.
pub fn run(drive: &Drive) -> Vec<Check> {
    let mut out = Vec::new();
    osd_checks(drive, &mut out);
    imu_checks(drive, &mut out);
    truth_checks(drive, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::TruthSample;
    use crate::drive::tests::sample_drive;
    use crate::sensors::OnboardSample;
    use nalgebra::{UnitQuaternion, Vector2};

    fn turning_osd(n: usize, lat_sign: f64) -> Vec<OnboardSample> {
        (0..n)
            .map(|i| {
                let w = 0.3 * (i as f64 * 0.05).sin();
                let v = 10.0;
                OnboardSample {
                    t: i as f64 * 0.02,
                    speedometer: v,
                    steering_wheel_angle: 15.0 * w * 2.7 / v,
                    yaw_rate: w,
                    lateral_acceleration: lat_sign * v * w,
                    brake_pressure: 0.0,
                    wheel_speed_fl: v - 0.75 * w,
                    wheel_speed_fr: v + 0.75 * w,
                    wheel_speed_rl: v - 0.75 * w,
                    wheel_speed_rr: v + 0.75 * w,
                }
            })
            .collect()
    }

    fn status(checks: &[Check], name: &str) -> CheckStatus {
        checks.iter().find(|c| c.name == name).unwrap().status
    }

    #[test]
    fn correlation_basics() {
        assert!((correlation(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.1]).unwrap() - 1.0).abs() < 1e-3);
        assert!((correlation(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        assert_eq!(correlation(&[1.0, 1.0], &[1.0, 2.0]), None);
    }

    #[test]
    fn osd_signs() {
        let mut d = sample_drive();
        d.onboard = Some(turning_osd(500, 1.0));
        let c = run(&d);
        assert_eq!(
            status(&c, "osd.lateral_acceleration_sign"),
            CheckStatus::Pass
        );
        assert_eq!(status(&c, "osd.yaw_rate_sign"), CheckStatus::Pass);
        assert_eq!(status(&c, "osd.steering_sign"), CheckStatus::Pass);
        d.onboard = Some(turning_osd(500, -1.0));
        assert_eq!(
            status(&run(&d), "osd.lateral_acceleration_sign"),
            CheckStatus::Fail
        );
        // The sample drive's OSD barely moves: skipped, not passed.
        assert_eq!(
            status(&run(&sample_drive()), "osd.yaw_rate_sign"),
            CheckStatus::Skipped
        );
    }

    #[test]
    fn gravity_up() {
        let mut d = sample_drive();
        assert_eq!(status(&run(&d), "imu.gravity_up"), CheckStatus::Pass);
        for s in d.imu.as_mut().unwrap() {
            s.accel.z = -9.81;
        }
        assert_eq!(status(&run(&d), "imu.gravity_up"), CheckStatus::Fail);
        // Mounted upside down (roll = pi): -g in the sensor frame is +g up.
        d.meta.mounts.imu.as_mut().unwrap().rpy_rad = Some([std::f64::consts::PI, 0.0, 0.0]);
        assert_eq!(status(&run(&d), "imu.gravity_up"), CheckStatus::Pass);
    }

    fn circle(n: usize, yaw_offset: f64) -> Vec<TruthSample> {
        // 10 m/s on a 100 m circle, counter-clockwise.
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.01;
                let a = 0.1 * t;
                let heading = a + std::f64::consts::FRAC_PI_2;
                let v = Vector3::new(-10.0 * a.sin(), 10.0 * a.cos(), 0.0);
                let yaw = heading + yaw_offset;
                let (s, c) = yaw.sin_cos();
                TruthSample {
                    t,
                    position: Vector3::new(100.0 * a.cos(), 100.0 * a.sin(), 0.0),
                    orientation: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
                    velocity: v,
                    velocity_h: Vector2::new(c * v.x + s * v.y, -s * v.x + c * v.y),
                }
            })
            .collect()
    }

    #[test]
    fn truth_heading() {
        let mut d = sample_drive();
        d.truth = Some(circle(1000, 0.0));
        let c = run(&d);
        assert_eq!(status(&c, "truth.heading"), CheckStatus::Pass, "{c:?}");
        assert_eq!(status(&c, "truth.slip_angle"), CheckStatus::Pass);
        assert_eq!(status(&c, "truth.horizontal_velocity"), CheckStatus::Pass);
        // Velocity inconsistent with the track (a mirrored heading).
        let mut t = circle(1000, 0.0);
        for s in &mut t {
            s.velocity.x = -s.velocity.x;
        }
        d.truth = Some(t);
        let c = run(&d);
        assert_eq!(status(&c, "truth.heading"), CheckStatus::Fail, "{c:?}");
        d.truth = Some(circle(1000, 1.0));
        assert_eq!(status(&run(&d), "truth.slip_angle"), CheckStatus::Fail);
    }
}
