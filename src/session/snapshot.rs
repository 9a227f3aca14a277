//! Snapshots: everything of a session that changes as it runs, as bytes that continue
//! it on this server or another (`driftless-snapshot/1`, JSON).

use std::collections::BTreeMap;

use nalgebra::Vector3;
use serde::Deserialize;

use super::{Calibration, Feed, GnssMonitor, Initializer, Session, Start};
use crate::filter::{Cov, Eskf, ImuMount};
use crate::velocity::VelocityEstimate;

/// The snapshot format.
pub const SNAPSHOT_FORMAT: &str = "driftless-snapshot/1";

/// Everything of a session that changes as it runs, for a snapshot; with the same
/// configuration and source it continues exactly where it was taken.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SessionSnapshot {
    init: Initializer,
    mount_previous: Option<(f64, Vector3<f64>)>,
    filter: Option<crate::filter::EskfState>,
    last_imu: Option<f64>,
    standstill: bool,
    last_velocity: Option<VelocityEstimate>,
    #[serde(default)]
    gnss: GnssMonitor,
    #[serde(default)]
    calibration: Calibration,
    #[serde(default)]
    start: Option<Start>,
    #[serde(default)]
    last_reading: Option<(Vector3<f64>, Vector3<f64>)>,
    source: String,
    source_state: serde_json::Value,
    /// The chain's fallbacks: name and state.
    #[serde(default)]
    fallback: Vec<(String, serde_json::Value)>,
    /// The monitor of each source of the chain, in order.
    #[serde(default)]
    monitors: Vec<super::SourceMonitor>,
    /// Each source's standby scale, in order.
    #[serde(default)]
    standby_scales: Vec<super::StandbyScale>,
    /// Each source's calibration learner, in order.
    #[serde(default)]
    learners: Vec<super::Learner>,
    /// The link in use.
    #[serde(default)]
    in_use: Option<usize>,
    /// The wheel-speed freeze check.
    #[serde(default)]
    wheels: super::WheelFreeze,
    /// The body's recent acceleration.
    #[serde(default)]
    accel: super::AccelHistory,
    /// The newest onboard sample's stamp.
    #[serde(default)]
    last_onboard: Option<f64>,
}

impl Session {
    /// The session's changing state.
    pub fn snapshot(&self) -> SessionSnapshot {
        SessionSnapshot {
            init: self.init.clone(),
            mount_previous: self.mount.previous(),
            filter: self.filter.as_ref().map(Eskf::save),
            last_imu: self.last_imu,
            standstill: self.standstill,
            last_velocity: self.last_velocity,
            gnss: self.gnss.clone(),
            calibration: self.calibration.clone(),
            start: self.start,
            last_reading: self.last_reading,
            source: self.chain[0].source.name().to_string(),
            source_state: self.chain[0].source.save(),
            fallback: self.chain[1..]
                .iter()
                .map(|l| (l.source.name().to_string(), l.source.save()))
                .collect(),
            monitors: self.chain.iter().map(|l| l.monitor.clone()).collect(),
            standby_scales: self.chain.iter().map(|l| l.scale).collect(),
            learners: self.chain.iter().map(|l| l.learner.clone()).collect(),
            in_use: self.in_use,
            wheels: self.wheels,
            accel: self.accel.clone(),
            last_onboard: self.last_onboard,
        }
    }

    /// Continues from a snapshot of a session with the same configuration and source.
    pub fn restore(&mut self, s: &SessionSnapshot) -> Result<(), String> {
        for (k, l) in s.learners.iter().enumerate() {
            l.check().map_err(|e| format!("learners[{k}]: {e}"))?;
        }
        let names: Vec<&str> = std::iter::once(s.source.as_str())
            .chain(s.fallback.iter().map(|(n, _)| n.as_str()))
            .collect();
        let ours: Vec<&str> = self.chain.iter().map(|l| l.source.name()).collect();
        // a snapshot from before the fallback chains carries the first source only
        if names[0] != ours[0] || (!s.fallback.is_empty() && names != ours) {
            return Err(format!(
                "the snapshot is of a {} session, this one runs {}",
                names.join(" -> "),
                ours.join(" -> ")
            ));
        }
        let states = std::iter::once(&s.source_state).chain(s.fallback.iter().map(|(_, v)| v));
        for (link, state) in self.chain.iter_mut().zip(states) {
            link.source.load(state)?;
        }
        for (link, m) in self.chain.iter_mut().zip(&s.monitors) {
            link.monitor = m.clone();
        }
        for (link, m) in self.chain.iter_mut().zip(&s.standby_scales) {
            link.scale = *m;
        }
        for (link, l) in self.chain.iter_mut().zip(&s.learners) {
            link.learner = l.clone();
        }
        if !s.monitors.is_empty() {
            self.in_use = s.in_use;
        }
        self.filter = match &s.filter {
            Some(st) => {
                let mut f = self.filter_at(st.x, Cov::zeros());
                f.load(st)?;
                Some(f)
            }
            None => None,
        };
        self.init = s.init.clone();
        self.calibration = s.calibration.clone();
        if let Some(fit) = self.calibration.mount() {
            self.mount = ImuMount::new(self.config.imu_position, fit.rpy);
        }
        self.mount.set_previous(s.mount_previous);
        self.last_imu = s.last_imu;
        self.standstill = s.standstill;
        self.last_velocity = s.last_velocity;
        self.gnss = s.gnss.clone();
        self.start = s.start;
        self.last_reading = s.last_reading;
        self.wheels = s.wheels;
        self.accel = s.accel.clone();
        self.last_onboard = s.last_onboard;
        Ok(())
    }
}

/// A managed session's snapshot: the session, its feed (held-back samples), the time of
/// its newest GNSS fix and its rejection counters.
#[derive(Debug, Deserialize)]
pub(super) struct Document {
    format: String,
    pub(super) session: SessionSnapshot,
    pub(super) feed: Feed,
    pub(super) rejected: BTreeMap<String, u64>,
}

/// The bytes of a managed session's snapshot.
pub(super) fn encode(
    vehicle_id: &str,
    session: &Session,
    feed: &Feed,
    rejected: &BTreeMap<String, u64>,
) -> Vec<u8> {
    let doc = serde_json::json!({
        "format": SNAPSHOT_FORMAT,
        "vehicle_id": vehicle_id,
        "session": session.snapshot(),
        "feed": feed,
        "rejected": rejected,
    });
    serde_json::to_vec(&doc).unwrap_or_default()
}

/// Reads [`encode`]'s bytes; the error says what is wrong with them.
pub(super) fn decode(bytes: &[u8]) -> Result<Document, String> {
    let doc: Document = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
    if doc.format != SNAPSHOT_FORMAT {
        return Err(format!(
            "format {:?}, expected {SNAPSHOT_FORMAT}",
            doc.format
        ));
    }
    Ok(doc)
}
