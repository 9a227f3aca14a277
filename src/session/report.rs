//! What a session answers with: the pose, its uncertainty and the session's status.

use std::collections::BTreeMap;

use super::{Integrity, Pose, Session, SourceState, Start};
use crate::filter::ImuGrade;
use crate::geo::{EnuFrame, Geodetic};
use crate::velocity::VelocityEstimate;

/// Health of a session's filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Health {
    /// Not initialised yet (standstill and GNSS course needed).
    Uninitialised,
    /// Running.
    Ok,
    /// The filter was reset to GNSS after refusing consistent fixes and has not taken
    /// enough fixes in a row since to be trusted again.
    Recovering,
}

impl Health {
    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            Health::Uninitialised => "uninitialised",
            Health::Ok => "ok",
            Health::Recovering => "recovering",
        }
    }
}

/// Everything a pose answer carries.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseReport {
    /// The pose (time, nominal state, horizontal covariance).
    pub pose: Pose,
    /// WGS84 position, when the session has an origin.
    pub geodetic: Option<Geodetic>,
    /// Covariance of `[p, v, dtheta]`, 9x9 row-major.
    pub covariance: Vec<f64>,
    /// Horizontal protection level at the configured integrity risk (m); None before
    /// the filter runs.
    pub protection_level: Option<f64>,
    /// The protection level is above the alert limit (or unknown): not a pose to act on.
    pub integrity_alert: bool,
    /// The last virtual velocity.
    pub velocity: Option<VelocityEstimate>,
    /// Seconds since the last GNSS fix the filter accepted (None: never).
    pub since_gnss: Option<f64>,
    /// Dead reckoning: no fix accepted for more than 1 s.
    pub dead_reckoning: bool,
    /// Resets of position and velocity to GNSS after refused, consistent fixes.
    pub gnss_resets: u32,
    /// The onboard channels' delay behind the IMU (s) the session compensates, once
    /// estimated.
    pub onboard_delay: Option<f64>,
    /// The estimated IMU mount (`mount: auto`): roll, pitch, yaw and their 1-sigma (rad).
    pub imu_mount: Option<([f64; 3], [f64; 3])>,
    /// The IMU grade the session filters with.
    pub imu_grade: ImuGrade,
    /// How the filter started (None: not yet).
    pub start: Option<Start>,
    /// Filter health.
    pub health: Health,
    /// Rejections by reason: refused batches and gated or refused filter updates.
    pub rejected: BTreeMap<String, u64>,
    /// Source name.
    pub source: String,
    /// The source the filter takes now (`none`: every one of the chain suspended).
    pub source_in_use: String,
    /// Each source of the chain: name, state, window statistic, suspensions.
    pub monitors: Vec<MonitorReport>,
    /// Standard deviation of the velocity scale factor (`pose.state.s`).
    pub velocity_scale_std: f64,
    /// Standard deviation of the velocity source's mounting angle (`pose.state.m`, rad).
    pub velocity_boresight_std: f64,
    /// The session started from the vehicle's stored calibration
    /// ([`Session::start_calibrated`]).
    pub calibrated: bool,
}

/// One source of a session's chain as its monitor judges it.
#[derive(Debug, Clone, PartialEq)]
pub struct MonitorReport {
    /// Source name.
    pub source: String,
    /// Trusted, inflated or suspended.
    pub state: SourceState,
    /// Mean NIS per degree of freedom over the window (None: too few estimates).
    pub statistic: Option<f64>,
    /// Suspensions so far.
    pub suspensions: u32,
}

/// What a report needs beside the session: the session's frame, the batches it refused
/// and its source's name.
pub(super) struct Context<'a> {
    pub frame: Option<&'a EnuFrame>,
    pub rejected: &'a BTreeMap<String, u64>,
    pub source: &'a str,
    pub integrity: &'a Integrity,
}

impl PoseReport {
    /// The report of `pose`, a pose of `session`.
    pub(super) fn new(pose: Pose, session: &Session, cx: &Context<'_>) -> PoseReport {
        let mut rejected = cx.rejected.clone();
        let mut health = Health::Uninitialised;
        let mut covariance = Vec::new();
        let mut velocity_scale_std = 0.0;
        let mut velocity_boresight_std = 0.0;
        if let Some(f) = session.filter() {
            velocity_scale_std = f.scale_std();
            velocity_boresight_std = f.boresight().1;
            health = if session.gnss().recovering() {
                Health::Recovering
            } else {
                Health::Ok
            };
            let p9 = f.pose_covariance();
            covariance = (0..9)
                .flat_map(|r| (0..9).map(move |c| p9[(r, c)]))
                .collect();
            for (kind, n) in &f.rejections().gated {
                *rejected.entry(format!("gated_{kind}")).or_default() += n;
            }
            for (kind, n) in &f.rejections().not_positive_definite {
                *rejected
                    .entry(format!("not_positive_definite_{kind}"))
                    .or_default() += n;
            }
        }
        let since_gnss = session.gnss().last_accepted().map(|t| pose.t - t);
        let protection_level = session
            .filter()
            .map(|_| cx.integrity.protection_level(&pose.position_cov));
        PoseReport {
            geodetic: cx.frame.map(|f| f.to_geodetic(&pose.state.p)),
            covariance,
            integrity_alert: protection_level.is_none_or(|pl| cx.integrity.alert(pl)),
            protection_level,
            velocity: session.last_velocity().copied(),
            dead_reckoning: since_gnss.is_none_or(|s| s > 1.0),
            since_gnss,
            gnss_resets: session.gnss().resets(),
            onboard_delay: session.calibration().onboard_delay(),
            imu_mount: session.calibration().mount().map(|m| (m.rpy, m.sigma)),
            imu_grade: session.grade(),
            start: session.start(),
            health,
            rejected,
            source: cx.source.to_string(),
            source_in_use: session.source_in_use().to_string(),
            monitors: session
                .monitors()
                .map(|(name, m)| MonitorReport {
                    source: name.to_string(),
                    state: m.state(),
                    statistic: m.statistic(),
                    suspensions: m.suspensions(),
                })
                .collect(),
            velocity_scale_std,
            velocity_boresight_std,
            calibrated: session.started_calibrated(),
            pose,
        }
    }
}
