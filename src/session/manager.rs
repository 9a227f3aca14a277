//! Many vehicles: one [`Managed`] session per vehicle, each behind its own lock (a
//! vehicle's trouble stays its own), a bound on their number, idle eviction.
//! What opens a session is in [`OpenSpec`], what it answers in [`PoseReport`], its
//! snapshot format in [`super::snapshot`].

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use super::{
    BatchError, Feed, FeedLimits, OpenSpec, Pose, PoseReport, Session, SessionDefaults,
    VehicleCalibration, metrics, report, snapshot,
};
use crate::geo::EnuFrame;
use crate::sensors::Sample;
use crate::velocity::registry::{SourceError, SourceRegistry};

/// Errors of the manager (the transports map them to status codes).
#[derive(Debug, thiserror::Error)]
pub enum ManagerError {
    /// A field of a request is wrong.
    #[error("{field}: {reason}")]
    Invalid {
        /// The field.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// No such (live) session.
    #[error("session {0:?} not found (unknown, closed or evicted)")]
    NotFound(String),
    /// No session of the vehicle learned a calibration.
    #[error("vehicle_id: no calibration for this vehicle (none of its sessions ran {min:.0} s with GNSS)", min = super::MIN_SECONDS)]
    NoCalibration,
    /// The server holds its maximum of sessions.
    #[error("the server holds its maximum of {0} sessions")]
    Full(usize),
    /// The velocity source could not be made.
    #[error("velocity_source: {0}")]
    Source(#[from] SourceError),
    /// A batch was refused; the session is unchanged.
    #[error(transparent)]
    Batch(#[from] BatchError),
}

/// Identity of a session.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionInfo {
    /// Server-given id.
    pub session_id: String,
    /// The vehicle.
    pub vehicle_id: String,
    /// Its velocity source.
    pub source: String,
    /// True when an open found the vehicle's session alive.
    pub resumed: bool,
}

/// One vehicle's session and its feed.
pub struct Managed {
    info: SessionInfo,
    spec: OpenSpec,
    session: Session,
    feed: Feed,
    limits: FeedLimits,
    frame: Option<EnuFrame>,
    rejected: BTreeMap<String, u64>,
    last_seen: Instant,
    integrity: super::Integrity,
    fallback: Vec<String>,
}

impl std::fmt::Debug for Managed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Managed").field("info", &self.info).finish()
    }
}

impl Managed {
    /// The session's identity.
    pub fn info(&self) -> &SessionInfo {
        &self.info
    }

    /// Applies a batch whole or refuses it whole (the session unchanged); the poses to
    /// answer with.
    pub fn push(&mut self, samples: Vec<(usize, Sample)>) -> Result<Vec<PoseReport>, BatchError> {
        self.last_seen = Instant::now();
        if let Err(e) = self.feed.check(&samples, &self.limits) {
            *self.rejected.entry(e.kind.to_string()).or_default() += 1;
            return Err(e);
        }
        let batch = samples.into_iter().map(|(_, s)| s);
        let before: Vec<u32> = self
            .session
            .monitors()
            .map(|(_, m)| m.suspensions())
            .collect();
        let poses = self.feed.take(&mut self.session, batch, &self.limits);
        for ((name, m), was) in self.session.monitors().zip(before) {
            metrics::suspended(name, m.suspensions() - was);
        }
        metrics::in_use(self.session.source_in_use(), poses.len());
        Ok(poses.into_iter().map(|p| self.report(p)).collect())
    }

    /// The current pose report, once initialised.
    pub fn current(&self) -> Option<PoseReport> {
        self.session.pose().map(|p| self.report(p))
    }

    /// The session as bytes (`driftless-snapshot/1`, JSON): filter, estimator state,
    /// held-back samples, counters. [`SessionManager::open`] with these bytes continues
    /// it, on this server or another.
    pub fn snapshot(&self) -> Vec<u8> {
        snapshot::encode(
            &self.info.vehicle_id,
            &self.session,
            &self.feed,
            &self.rejected,
        )
    }

    fn restore(&mut self, bytes: &[u8]) -> Result<(), ManagerError> {
        let bad = |reason: String| ManagerError::Invalid {
            field: "snapshot".into(),
            reason,
        };
        let doc = snapshot::decode(bytes).map_err(bad)?;
        self.session.restore(&doc.session).map_err(bad)?;
        self.feed = doc.feed;
        self.rejected = doc.rejected;
        Ok(())
    }

    /// The 15x15 covariance of the navigation error state, row-major.
    pub fn covariance15(&self) -> Option<Vec<f64>> {
        let p = self.session.filter()?.navigation_covariance();
        Some(
            (0..p.nrows())
                .flat_map(|r| (0..p.ncols()).map(move |c| p[(r, c)]))
                .collect(),
        )
    }

    /// Back to uninitialised with the same configuration.
    pub fn reset(&mut self, registry: &SourceRegistry) -> Result<(), ManagerError> {
        self.session = build(&self.spec, registry, &self.info.source, &self.fallback)?;
        self.feed.clear();
        Ok(())
    }

    fn report(&self, pose: Pose) -> PoseReport {
        let cx = report::Context {
            frame: self.frame.as_ref(),
            rejected: &self.rejected,
            source: &self.info.source,
            integrity: &self.integrity,
        };
        PoseReport::new(pose, &self.session, &cx)
    }
}

/// Limits of the manager.
#[derive(Debug, Clone)]
pub struct ManagerLimits {
    /// Most live sessions.
    pub max_sessions: usize,
    /// Sessions idle this long are closed.
    pub idle_timeout: Duration,
    /// Most vehicles whose calibration is kept after their sessions closed (the least
    /// recently closed is forgotten first).
    pub max_vehicles: usize,
    /// Per-session feed limits (the output rate comes from each open).
    pub feed: FeedLimits,
    /// What a session assumes when its open request does not say.
    pub defaults: SessionDefaults,
}

impl Default for ManagerLimits {
    fn default() -> Self {
        ManagerLimits {
            max_sessions: 1000,
            idle_timeout: Duration::from_secs(300),
            max_vehicles: 100_000,
            feed: FeedLimits::default(),
            defaults: SessionDefaults::default(),
        }
    }
}

type Shared = Arc<Mutex<Managed>>;

/// The calibrations of vehicles whose sessions closed, by vehicle id, bounded: past
/// its bound the least recently stored is forgotten.
#[derive(Debug, Default)]
struct CalibrationStore {
    by_vehicle: HashMap<String, (u64, VehicleCalibration)>,
    order: BTreeMap<u64, String>,
    next: u64,
}

impl CalibrationStore {
    fn get(&self, vehicle_id: &str) -> Option<&VehicleCalibration> {
        self.by_vehicle.get(vehicle_id).map(|(_, c)| c)
    }

    /// Stores what a closing session learned over what the vehicle had (source by source).
    fn put(&mut self, vehicle_id: &str, learned: VehicleCalibration, max: usize) {
        if learned.is_empty() {
            return;
        }
        let seq = self.next;
        self.next += 1;
        let mut calibration = match self.by_vehicle.remove(vehicle_id) {
            Some((old, c)) => {
                self.order.remove(&old);
                c
            }
            None => VehicleCalibration::default(),
        };
        calibration.merge(learned);
        self.by_vehicle
            .insert(vehicle_id.to_string(), (seq, calibration));
        self.order.insert(seq, vehicle_id.to_string());
        while self.by_vehicle.len() > max {
            let Some((_, id)) = self.order.pop_first() else {
                break;
            };
            self.by_vehicle.remove(&id);
        }
    }
}

/// All live sessions.
#[derive(Debug)]
pub struct SessionManager {
    sessions: Mutex<HashMap<String, Shared>>,
    by_vehicle: Mutex<HashMap<String, String>>,
    calibrations: Mutex<CalibrationStore>,
    registry: SourceRegistry,
    limits: ManagerLimits,
    default_source: String,
    next: AtomicU64,
}

fn build(
    spec: &OpenSpec,
    registry: &SourceRegistry,
    source: &str,
    fallback: &[String],
) -> Result<Session, ManagerError> {
    let mut chain = Vec::new();
    for name in super::spec::fallback_chain(source, fallback) {
        match registry.make(&name, &spec.geometry) {
            Ok(s) => chain.push(s),
            // a vehicle without the geometry of a fallback simply does not have it
            Err(SourceError::Geometry(_)) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(Session::new(spec.config(), registry.make(source, &spec.geometry)?).with_fallback(chain))
}

/// Locks a session; a session whose lock was poisoned by a panic is still readable
/// (its own state may be odd, no other session is touched).
fn lock(s: &Shared) -> MutexGuard<'_, Managed> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

impl SessionManager {
    /// A manager making sources from `registry`, `default_source` when an open names none.
    pub fn new(
        registry: SourceRegistry,
        limits: ManagerLimits,
        default_source: &str,
    ) -> SessionManager {
        SessionManager {
            sessions: Mutex::new(HashMap::new()),
            by_vehicle: Mutex::new(HashMap::new()),
            calibrations: Mutex::new(CalibrationStore::default()),
            registry,
            limits,
            default_source: default_source.into(),
            next: AtomicU64::new(1),
        }
    }

    /// The limits.
    pub fn limits(&self) -> &ManagerLimits {
        &self.limits
    }

    /// Opens a session for a vehicle, or resumes the vehicle's live one.
    pub fn open(&self, spec: OpenSpec) -> Result<SessionInfo, ManagerError> {
        let mut spec = spec.with_defaults(&self.limits.defaults);
        spec.validate()?;
        if spec.source.is_empty() {
            spec.source = self.default_source.clone();
        }
        if !spec.model.is_empty() {
            if spec.source.contains(':') {
                return Err(ManagerError::Invalid {
                    field: "model".into(),
                    reason: "give the bundle either in model or as SOURCE:BUNDLE, not both".into(),
                });
            }
            spec.source = match spec.source.split_once('@') {
                Some((name, backend)) => format!("{name}:{}@{backend}", spec.model),
                None => format!("{}:{}", spec.source, spec.model),
            };
        }
        if let Some(id) = self.lock_vehicles().get(&spec.vehicle_id).cloned()
            && let Some(s) = self.lock_sessions().get(&id).cloned()
        {
            let mut m = lock(&s);
            m.last_seen = Instant::now();
            let mut info = m.info.clone();
            info.resumed = true;
            return Ok(info);
        }
        self.registry.prepare(&spec.source)?;
        let fallback = self.limits.defaults.fallback.clone();
        let mut session = build(&spec, &self.registry, &spec.source, &fallback)?;
        if !spec.fresh_calibration
            && let Some(c) = self.lock_calibrations().get(&spec.vehicle_id)
        {
            // a snapshot below replaces it with the snapshot's own
            session.start_calibrated(c);
        }
        let mut sessions = self.lock_sessions();
        if sessions.len() >= self.limits.max_sessions {
            return Err(ManagerError::Full(self.limits.max_sessions));
        }
        let id = format!("s{:06}", self.next.fetch_add(1, Ordering::Relaxed));
        let info = SessionInfo {
            session_id: id.clone(),
            vehicle_id: spec.vehicle_id.clone(),
            source: spec.source.clone(),
            resumed: false,
        };
        let limits = FeedLimits {
            output_rate_hz: spec.output_rate_hz,
            ..self.limits.feed
        };
        let mut managed = Managed {
            info: info.clone(),
            frame: spec.origin.map(EnuFrame::new),
            spec,
            session,
            feed: Feed::default(),
            limits,
            rejected: BTreeMap::new(),
            last_seen: Instant::now(),
            integrity: self.limits.defaults.integrity,
            fallback,
        };
        if !managed.spec.snapshot.is_empty() {
            let bytes = std::mem::take(&mut managed.spec.snapshot);
            managed.restore(&bytes)?;
        }
        self.lock_vehicles()
            .insert(info.vehicle_id.clone(), id.clone());
        sessions.insert(id, Arc::new(Mutex::new(managed)));
        metrics::sessions(sessions.len());
        Ok(info)
    }

    fn lock_sessions(&self) -> MutexGuard<'_, HashMap<String, Shared>> {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn lock_vehicles(&self) -> MutexGuard<'_, HashMap<String, String>> {
        self.by_vehicle.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn lock_calibrations(&self) -> MutexGuard<'_, CalibrationStore> {
        self.calibrations.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// What a vehicle's sessions learned about its velocity sources: its live session's
    /// over its stored one.
    pub fn vehicle_calibration(
        &self,
        vehicle_id: &str,
    ) -> Result<VehicleCalibration, ManagerError> {
        let mut out = self.lock_calibrations().get(vehicle_id).cloned();
        let live = self.lock_vehicles().get(vehicle_id).cloned();
        if let Some(s) = live.and_then(|id| self.lock_sessions().get(&id).cloned()) {
            let learned = lock(&s).session.vehicle_calibration();
            if !learned.is_empty() {
                out.get_or_insert_with(VehicleCalibration::default)
                    .merge(learned);
            }
        }
        out.ok_or(ManagerError::NoCalibration)
    }

    /// A live session.
    pub fn get(&self, id: &str) -> Result<Shared, ManagerError> {
        self.lock_sessions()
            .get(id)
            .cloned()
            .ok_or_else(|| ManagerError::NotFound(id.into()))
    }

    /// Runs `f` on a live session under its lock.
    pub fn with<T>(&self, id: &str, f: impl FnOnce(&mut Managed) -> T) -> Result<T, ManagerError> {
        let s = self.get(id)?;
        let mut m = lock(&s);
        Ok(f(&mut m))
    }

    /// Applies a batch to a session.
    pub fn push(
        &self,
        id: &str,
        samples: Vec<(usize, Sample)>,
    ) -> Result<Vec<PoseReport>, ManagerError> {
        let started = Instant::now();
        let n = samples.len();
        let out = self.with(id, |m| m.push(samples))?;
        metrics::batch(n, started.elapsed(), out.as_ref().map(|_| ()));
        Ok(out?)
    }

    /// Resets a session.
    pub fn reset(&self, id: &str) -> Result<SessionInfo, ManagerError> {
        let s = self.get(id)?;
        let mut m = lock(&s);
        m.reset(&self.registry)?;
        Ok(m.info.clone())
    }

    /// Closes a session.
    pub fn close(&self, id: &str) -> Result<SessionInfo, ManagerError> {
        let s = self
            .lock_sessions()
            .remove(id)
            .ok_or_else(|| ManagerError::NotFound(id.into()))?;
        let (info, learned) = {
            let m = lock(&s);
            (m.info.clone(), m.session.vehicle_calibration())
        };
        self.lock_calibrations()
            .put(&info.vehicle_id, learned, self.limits.max_vehicles);
        let mut vehicles = self.lock_vehicles();
        if vehicles.get(&info.vehicle_id) == Some(&info.session_id) {
            vehicles.remove(&info.vehicle_id);
        }
        metrics::sessions(self.lock_sessions().len());
        Ok(info)
    }

    /// All live sessions.
    pub fn list(&self) -> Vec<SessionInfo> {
        let sessions: Vec<Shared> = self.lock_sessions().values().cloned().collect();
        let mut v: Vec<SessionInfo> = sessions.iter().map(|s| lock(s).info.clone()).collect();
        v.sort_by(|a, b| a.session_id.cmp(&b.session_id));
        v
    }

    /// Closes sessions idle longer than the limit; returns how many.
    pub fn evict_idle(&self) -> usize {
        let idle: Vec<String> = self
            .lock_sessions()
            .iter()
            .filter(|(_, s)| lock(s).last_seen.elapsed() > self.limits.idle_timeout)
            .map(|(id, _)| id.clone())
            .collect();
        for id in &idle {
            let _ = self.close(id);
        }
        idle.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::SourceCalibration;

    fn one(source: &str, seconds: f64) -> VehicleCalibration {
        let c = SourceCalibration {
            scale: 0.01,
            scale_std: 0.001,
            boresight_rad: 0.0,
            boresight_std_rad: 0.0,
            bias_mps: [0.0; 2],
            bias_std_mps: [0.01; 2],
            noise_ratio: [1.0; 2],
            seconds,
        };
        VehicleCalibration {
            sources: [(source.to_string(), c)].into(),
        }
    }

    #[test]
    fn the_store_merges_per_source_and_forgets_the_least_recent_past_its_bound() {
        let mut store = CalibrationStore::default();
        store.put("a", one("kinematic", 60.0), 2);
        store.put("b", one("kinematic", 60.0), 2);
        // a's second session ran another source: both kept, a now the most recent
        store.put("a", one("evc-mamba", 90.0), 2);
        store.put("a", VehicleCalibration::default(), 2);
        let a = store.get("a").expect("a");
        assert_eq!(a.sources.len(), 2);
        assert_eq!(a.sources["evc-mamba"].seconds, 90.0);
        store.put("c", one("kinematic", 60.0), 2);
        assert!(store.get("b").is_none(), "b was stored least recently");
        assert!(store.get("a").is_some() && store.get("c").is_some());
        assert_eq!(store.by_vehicle.len(), store.order.len());
    }
}
