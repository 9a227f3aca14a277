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
            source: self.source.name().to_string(),
            source_state: self.source.save(),
        }
    }

    /// Continues from a snapshot of a session with the same configuration and source.
    pub fn restore(&mut self, s: &SessionSnapshot) -> Result<(), String> {
        if s.source != self.source.name() {
            return Err(format!(
                "the snapshot is of a {} session, this one runs {}",
                s.source,
                self.source.name()
            ));
        }
        self.source.load(&s.source_state)?;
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
