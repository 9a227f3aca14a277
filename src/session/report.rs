//! What a session answers with: the pose, its uncertainty and the session's status.

use std::collections::BTreeMap;

use super::{Pose, Session};
use crate::geo::{EnuFrame, Geodetic};
use crate::velocity::VelocityEstimate;

/// Health of a session's filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Health {
    /// Not initialised yet (standstill and GNSS course needed).
    Uninitialised,
    /// Running.
    Ok,
    /// GNSS refused too often; the covariance was reopened at least once.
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
    /// The last virtual velocity.
    pub velocity: Option<VelocityEstimate>,
    /// Seconds since the last GNSS fix (None: never).
    pub since_gnss: Option<f64>,
    /// Dead reckoning: no GNSS for more than 1 s.
    pub dead_reckoning: bool,
    /// Filter health.
    pub health: Health,
    /// Rejections by reason: refused batches and gated or refused filter updates.
    pub rejected: BTreeMap<String, u64>,
    /// Source name.
    pub source: String,
    /// Standard deviation of the velocity scale factor (`pose.state.s`).
    pub velocity_scale_std: f64,
}

/// What a report needs beside the session: the session's frame, the time of its newest
/// GNSS fix, the batches it refused and its source's name.
pub(super) struct Context<'a> {
    pub frame: Option<&'a EnuFrame>,
    pub last_gnss: Option<f64>,
    pub rejected: &'a BTreeMap<String, u64>,
    pub source: &'a str,
}

impl PoseReport {
    /// The report of `pose`, a pose of `session`.
    pub(super) fn new(pose: Pose, session: &Session, cx: &Context<'_>) -> PoseReport {
        let mut rejected = cx.rejected.clone();
        let mut health = Health::Uninitialised;
        let mut covariance = Vec::new();
        let mut velocity_scale_std = 0.0;
        if let Some(f) = session.filter() {
            velocity_scale_std = f.scale_std();
            health = if session.recoveries() > 0 {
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
        let since_gnss = cx.last_gnss.map(|t| pose.t - t);
        PoseReport {
            geodetic: cx.frame.map(|f| f.to_geodetic(&pose.state.p)),
            covariance,
            velocity: session.last_velocity().copied(),
            dead_reckoning: since_gnss.is_none_or(|s| s > 1.0),
            since_gnss,
            health,
            rejected,
            source: cx.source.to_string(),
            velocity_scale_std,
            pose,
        }
    }
}
