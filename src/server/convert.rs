//! Wire messages to domain types and back. Everything a client sends is checked here
//! or in the session (finite numbers, lengths, required parts); errors name the field.

use nalgebra::{Vector2, Vector3};

use crate::filter::ImuGrade;
use crate::geo::Geodetic;
use crate::sensors::{ExternalVelocitySample, GnssSample, ImuSample, OnboardSample, Sample};
use crate::session::{
    ManagerError, OpenSpec, PoseReport, Pushed, SessionInfo, Start, VehicleCalibration,
};
use crate::units;
use crate::velocity::registry::Geometry;

use super::proto as pb;

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> ManagerError {
    ManagerError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// A wire vector, with the field's name made only for an error: a batch's samples are
/// converted at every batch of every vehicle.
fn vec3(
    v: &Option<pb::Vector3>,
    field: impl FnOnce() -> String,
) -> Result<Vector3<f64>, ManagerError> {
    let v = v.as_ref().ok_or_else(|| invalid(field(), "missing"))?;
    Ok(Vector3::new(v.x, v.y, v.z))
}

/// Samples in a batch, of every stream.
pub fn count(b: &pb::SampleBatch) -> usize {
    b.imu.len() + b.onboard.len() + b.gnss.len() + b.external_velocity.len()
}

fn arr(v: Option<&pb::Vector3>) -> [f64; 3] {
    v.map_or([0.0; 3], |v| [v.x, v.y, v.z])
}

/// The IMU grade of an open request: empty means the server's default.
pub fn grade(name: &str) -> Result<Option<ImuGrade>, ManagerError> {
    if name.is_empty() {
        return Ok(None);
    }
    name.parse().map(Some).map_err(|_| ManagerError::Invalid {
        field: "imu_grade".into(),
        reason: format!(
            "unknown IMU grade {:?} (navigation, tactical, automotive, consumer)",
            crate::velocity::registry::shown(name)
        ),
    })
}

/// The GNSS antenna's mount: a position only (an antenna is a point; a rotation or
/// `auto` for it would be silently meaningless, so it is refused).
fn antenna(m: Option<&pb::Mount>) -> Result<[f64; 3], ManagerError> {
    let Some(m) = m else {
        return Ok([0.0; 3]);
    };
    antenna_mount(arr(m.position_m.as_ref()), arr(m.rpy_rad.as_ref()), m.auto)
}

/// The antenna's position from a mount message (gRPC's or REST's): a zero rotation and
/// no `auto` are what an unset field reads, and are taken as left out.
pub(super) fn antenna_mount(
    position_m: [f64; 3],
    rpy_rad: [f64; 3],
    auto: bool,
) -> Result<[f64; 3], ManagerError> {
    if rpy_rad.iter().any(|a| *a != 0.0) {
        return Err(ManagerError::Invalid {
            field: "gnss_antenna.rpy_rad".into(),
            reason: "an antenna is a point: leave its rotation out".into(),
        });
    }
    if auto {
        return Err(ManagerError::Invalid {
            field: "gnss_antenna.auto".into(),
            reason: "only the IMU's mount is estimated".into(),
        });
    }
    Ok(position_m)
}

/// An open request into what the manager needs (absent mounts: at the CoG, unrotated).
pub fn open_spec(o: &pb::OpenSession) -> Result<OpenSpec, ManagerError> {
    let imu = o.imu.as_ref();
    let vehicle = o.vehicle.unwrap_or_default();
    Ok(OpenSpec {
        vehicle_id: o.vehicle_id.clone(),
        source: o.velocity_source.clone(),
        model: o.model.clone(),
        imu_position: arr(imu.and_then(|m| m.position_m.as_ref())),
        imu_rpy: arr(imu.and_then(|m| m.rpy_rad.as_ref())),
        mount_auto: imu.map(|m| m.auto),
        imu_grade: grade(&o.imu_grade)?,
        antenna: antenna(o.gnss_antenna.as_ref())?,
        geometry: Geometry {
            wheelbase_m: vehicle.wheelbase_m,
            cog_to_front_axle_m: vehicle.cog_to_front_axle_m,
            steering_ratio: (vehicle.steering_ratio != 0.0).then_some(vehicle.steering_ratio),
            track_rear_m: (vehicle.track_rear_m != 0.0).then_some(vehicle.track_rear_m),
        },
        origin: o.origin.map(|g| Geodetic {
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            alt_m: g.alt_m,
        }),
        gravity: if o.gravity_mps2 == 0.0 {
            units::G
        } else {
            o.gravity_mps2
        },
        output_rate_hz: o.output_rate_hz,
        snapshot: o.snapshot.clone(),
        fresh_calibration: o.fresh_calibration,
        fresh: o.fresh,
    })
}

/// A batch into samples, each with its index in its stream (for messages).
pub fn samples(b: &pb::SampleBatch) -> Result<Vec<(usize, Sample)>, ManagerError> {
    let mut out = Vec::with_capacity(count(b));
    for (i, s) in b.imu.iter().enumerate() {
        out.push((
            i,
            Sample::Imu(ImuSample {
                t: s.t,
                accel: vec3(&s.accel, || format!("samples.imu[{i}].accel"))?,
                gyro: vec3(&s.gyro, || format!("samples.imu[{i}].gyro"))?,
            }),
        ));
    }
    for (i, s) in b.onboard.iter().enumerate() {
        out.push((
            i,
            Sample::Onboard(OnboardSample {
                t: s.t,
                speedometer: s.speedometer,
                steering_wheel_angle: s.steering_wheel_angle,
                yaw_rate: s.yaw_rate,
                lateral_acceleration: s.lateral_acceleration,
                brake_pressure: s.brake_pressure,
                wheel_speed_fl: s.wheel_speed_fl,
                wheel_speed_fr: s.wheel_speed_fr,
                wheel_speed_rl: s.wheel_speed_rl,
                wheel_speed_rr: s.wheel_speed_rr,
            }),
        ));
    }
    for (i, s) in b.gnss.iter().enumerate() {
        out.push((
            i,
            Sample::Gnss(GnssSample {
                t: s.t,
                position: vec3(&s.position, || format!("samples.gnss[{i}].position"))?,
                sigma: vec3(&s.sigma, || format!("samples.gnss[{i}].sigma"))?,
            }),
        ));
    }
    for (i, s) in b.external_velocity.iter().enumerate() {
        out.push((
            i,
            Sample::ExternalVelocity(ExternalVelocitySample {
                t: s.t,
                velocity: Vector2::new(s.vx, s.vy),
            }),
        ));
    }
    Ok(out)
}

/// A wire batch's samples after `t`: what a client resends to a session that
/// acknowledges `t` (the resume protocol).
pub fn batch_after(b: &pb::SampleBatch, t: f64) -> pb::SampleBatch {
    pb::SampleBatch {
        imu: b.imu.iter().filter(|s| s.t > t).cloned().collect(),
        onboard: b.onboard.iter().filter(|s| s.t > t).cloned().collect(),
        gnss: b.gnss.iter().filter(|s| s.t > t).cloned().collect(),
        external_velocity: b
            .external_velocity
            .iter()
            .filter(|s| s.t > t)
            .cloned()
            .collect(),
    }
}

/// Samples into a wire batch (the replay client).
pub fn batch(samples: &[Sample]) -> pb::SampleBatch {
    let v = |v: &Vector3<f64>| {
        Some(pb::Vector3 {
            x: v.x,
            y: v.y,
            z: v.z,
        })
    };
    let mut b = pb::SampleBatch::default();
    for s in samples {
        match s {
            Sample::Imu(s) => b.imu.push(pb::ImuSample {
                t: s.t,
                accel: v(&s.accel),
                gyro: v(&s.gyro),
            }),
            Sample::Onboard(s) => b.onboard.push(pb::OnboardSample {
                t: s.t,
                speedometer: s.speedometer,
                steering_wheel_angle: s.steering_wheel_angle,
                yaw_rate: s.yaw_rate,
                lateral_acceleration: s.lateral_acceleration,
                brake_pressure: s.brake_pressure,
                wheel_speed_fl: s.wheel_speed_fl,
                wheel_speed_fr: s.wheel_speed_fr,
                wheel_speed_rl: s.wheel_speed_rl,
                wheel_speed_rr: s.wheel_speed_rr,
            }),
            Sample::Gnss(s) => b.gnss.push(pb::GnssSample {
                t: s.t,
                position: v(&s.position),
                sigma: v(&s.sigma),
            }),
            Sample::ExternalVelocity(s) => b.external_velocity.push(pb::ExternalVelocitySample {
                t: s.t,
                vx: s.velocity.x,
                vy: s.velocity.y,
            }),
        }
    }
    b
}

/// Session identity to the wire.
pub fn info(i: &SessionInfo) -> pb::SessionInfo {
    pb::SessionInfo {
        session_id: i.session_id.clone(),
        vehicle_id: i.vehicle_id.clone(),
        velocity_source: i.source.clone(),
        resumed: i.resumed,
        acknowledged_t: i.acknowledged_t,
    }
}

/// A pose report to the wire.
pub fn pose(r: &PoseReport) -> pb::Pose {
    let x = &r.pose.state;
    let v3 = |v: &Vector3<f64>| {
        Some(pb::Vector3 {
            x: v.x,
            y: v.y,
            z: v.z,
        })
    };
    pb::Pose {
        t: r.pose.t,
        position_enu: v3(&x.p),
        position_wgs84: r.geodetic.map(|g| pb::Geodetic {
            lat_deg: g.lat_deg,
            lon_deg: g.lon_deg,
            alt_m: g.alt_m,
        }),
        qw: x.q.w,
        qx: x.q.i,
        qy: x.q.j,
        qz: x.q.k,
        velocity_enu: v3(&x.v),
        covariance: r.covariance.clone(),
        protection_level_m: r.protection_level.unwrap_or(0.0),
        integrity_alert: r.integrity_alert,
        virtual_velocity: r.velocity.map(|e| {
            let parts = e.parts;
            pb::VirtualVelocity {
                t: e.t,
                vx: e.v.x,
                vy: e.v.y,
                var_x: e.var.x,
                var_y: e.var.y,
                aleatoric_x: parts.map_or(0.0, |p| p.aleatoric.x),
                aleatoric_y: parts.map_or(0.0, |p| p.aleatoric.y),
                epistemic_x: parts.map_or(0.0, |p| p.epistemic.x),
                epistemic_y: parts.map_or(0.0, |p| p.epistemic.y),
                frame: e.frame.name().into(),
            }
        }),
        status: Some(pb::Status {
            initialised: true,
            since_gnss_s: r.since_gnss.unwrap_or(-1.0),
            dead_reckoning: r.dead_reckoning,
            health: r.health.name().into(),
            rejected: r
                .rejected
                .iter()
                .map(|(reason, count)| pb::RejectionCount {
                    reason: reason.clone(),
                    count: *count,
                })
                .collect(),
            source: r.source.clone(),
            velocity_scale: r.pose.state.s,
            velocity_scale_std: r.velocity_scale_std,
            velocity_boresight_rad: r.pose.state.m,
            velocity_boresight_std_rad: r.velocity_boresight_std,
            calibrated: r.calibrated,
            gnss_resets: r.gnss_resets,
            onboard_delay_s: r.onboard_delay.unwrap_or(0.0),
            onboard_delay_known: r.onboard_delay.is_some(),
            imu_mount_estimated: r.imu_mount.is_some(),
            imu_rpy_rad: r.imu_mount.and_then(|(a, _)| v3(&Vector3::from(a))),
            imu_rpy_sigma_rad: r.imu_mount.and_then(|(_, s)| v3(&Vector3::from(s))),
            imu_grade: r.imu_grade.name().into(),
            start: r.start.map_or("", Start::name).into(),
            source_in_use: r.source_in_use.clone(),
            monitors: r
                .monitors
                .iter()
                .map(|m| pb::SourceMonitor {
                    source: m.source.clone(),
                    state: m.state.name().into(),
                    statistic: m.statistic.unwrap_or(-1.0),
                    suspensions: m.suspensions,
                })
                .collect(),
        }),
    }
}

/// A batch's answer to the wire; `stored_t` the session's newest stored sample time
/// (with a session store).
pub fn pose_batch(pushed: &Pushed, stored_t: Option<f64>) -> pb::PoseBatch {
    pb::PoseBatch {
        poses: pushed.poses.iter().map(pose).collect(),
        acknowledged_t: pushed.acknowledged_t,
        duplicates: u32::try_from(pushed.duplicates).unwrap_or(u32::MAX),
        stored_t,
        aligning_since_s: pushed.aligning_since,
    }
}

/// An open request onto the wire (the replay client): the inverse of [`open_spec`]
/// (the antenna's rotation is not part of a session).
pub fn open_message(spec: &OpenSpec) -> pb::OpenSession {
    let v3 = |a: [f64; 3]| {
        Some(pb::Vector3 {
            x: a[0],
            y: a[1],
            z: a[2],
        })
    };
    let g = &spec.geometry;
    pb::OpenSession {
        vehicle_id: spec.vehicle_id.clone(),
        velocity_source: spec.source.clone(),
        model: spec.model.clone(),
        imu: Some(pb::Mount {
            position_m: v3(spec.imu_position),
            rpy_rad: v3(spec.imu_rpy),
            auto: spec.mount_auto.unwrap_or(false),
        }),
        gnss_antenna: Some(pb::Mount {
            position_m: v3(spec.antenna),
            rpy_rad: v3([0.0; 3]),
            auto: false,
        }),
        imu_grade: spec.imu_grade.map_or("", ImuGrade::name).into(),
        vehicle: Some(pb::VehicleGeometry {
            wheelbase_m: g.wheelbase_m,
            cog_to_front_axle_m: g.cog_to_front_axle_m,
            steering_ratio: g.steering_ratio.unwrap_or(0.0),
            track_rear_m: g.track_rear_m.unwrap_or(0.0),
        }),
        origin: spec.origin.map(|o| pb::Origin {
            lat_deg: o.lat_deg,
            lon_deg: o.lon_deg,
            alt_m: o.alt_m,
        }),
        output_rate_hz: spec.output_rate_hz,
        gravity_mps2: spec.gravity,
        snapshot: spec.snapshot.clone(),
        fresh_calibration: spec.fresh_calibration,
        fresh: spec.fresh,
    }
}

/// A vehicle's calibration on the wire.
pub fn vehicle_calibration(vehicle_id: &str, c: &VehicleCalibration) -> pb::VehicleCalibration {
    pb::VehicleCalibration {
        vehicle_id: vehicle_id.into(),
        sources: c
            .sources
            .iter()
            .map(|(name, s)| pb::SourceCalibration {
                source: name.clone(),
                scale: s.scale,
                scale_std: s.scale_std,
                boresight_rad: s.boresight_rad,
                boresight_std_rad: s.boresight_std_rad,
                bias_x_mps: s.bias_mps[0],
                bias_y_mps: s.bias_mps[1],
                bias_x_std_mps: s.bias_std_mps[0],
                bias_y_std_mps: s.bias_std_mps[1],
                noise_ratio_x: s.noise_ratio[0],
                noise_ratio_y: s.noise_ratio[1],
                seconds: s.seconds,
            })
            .collect(),
    }
}
