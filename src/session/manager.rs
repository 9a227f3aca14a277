//! Many vehicles: one [`Managed`] session per vehicle, each behind its own lock (a
//! vehicle's trouble stays its own), a bound on their number, idle eviction.

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use nalgebra::SMatrix;

use crate::filter::{ErrorIndex as I, ImuNoise};
use crate::geo::{EnuFrame, Geodetic};
use crate::velocity::VelocityEstimate;
use crate::velocity::registry::{Geometry, SourceError, SourceRegistry};

use super::{BatchError, Feed, FeedLimits, Pose, Sample, Session, SessionConfig};

/// What opens a session.
#[derive(Debug, Clone)]
pub struct OpenSpec {
    /// The vehicle; one live session per vehicle (a second open resumes it).
    pub vehicle_id: String,
    /// Velocity source name; empty: the manager's default.
    pub source: String,
    /// Bundle folder name under the models folder for a learned source; empty: the
    /// source's own (`evc-mamba`, `transformer`).
    pub model: String,
    /// IMU position (m, vehicle frame from the CoG) and mounting rotation (rad).
    pub imu_position: [f64; 3],
    /// See `imu_position`.
    pub imu_rpy: [f64; 3],
    /// GNSS antenna lever arm (m).
    pub antenna: [f64; 3],
    /// Vehicle geometry (for the kinematic source).
    pub geometry: Geometry,
    /// ENU origin, if known: WGS84 output and the Earth rate.
    pub origin: Option<Geodetic>,
    /// Gravity magnitude (m/s²).
    pub gravity: f64,
    /// Poses per second in answers; 0: one per batch.
    pub output_rate_hz: f64,
    /// A snapshot to continue from (empty: start fresh).
    pub snapshot: Vec<u8>,
}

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

/// One vehicle's session and its feed.
pub struct Managed {
    info: SessionInfo,
    spec: OpenSpec,
    session: Session,
    feed: Feed,
    limits: FeedLimits,
    frame: Option<EnuFrame>,
    last_gnss: Option<f64>,
    rejected: BTreeMap<String, u64>,
    last_seen: Instant,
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
        for (_, s) in &samples {
            if let Sample::Gnss(g) = s {
                self.last_gnss = Some(self.last_gnss.map_or(g.t, |t| t.max(g.t)));
            }
        }
        let batch = samples.into_iter().map(|(_, s)| s).collect();
        let poses = self.feed.take(&mut self.session, batch, &self.limits);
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
        let doc = serde_json::json!({
            "format": SNAPSHOT_FORMAT,
            "vehicle_id": self.info.vehicle_id,
            "session": self.session.snapshot(),
            "feed": self.feed,
            "last_gnss": self.last_gnss,
            "rejected": self.rejected,
        });
        serde_json::to_vec(&doc).unwrap_or_default()
    }

    fn restore(&mut self, bytes: &[u8]) -> Result<(), ManagerError> {
        #[derive(serde::Deserialize)]
        struct Doc {
            format: String,
            session: super::SessionSnapshot,
            feed: Feed,
            last_gnss: Option<f64>,
            rejected: BTreeMap<String, u64>,
        }
        let bad = |reason: String| ManagerError::Invalid {
            field: "snapshot".into(),
            reason,
        };
        let doc: Doc = serde_json::from_slice(bytes).map_err(|e| bad(e.to_string()))?;
        if doc.format != SNAPSHOT_FORMAT {
            return Err(bad(format!(
                "format {:?}, expected {SNAPSHOT_FORMAT}",
                doc.format
            )));
        }
        self.session.restore(&doc.session).map_err(bad)?;
        self.feed = doc.feed;
        self.last_gnss = doc.last_gnss;
        self.rejected = doc.rejected;
        Ok(())
    }

    /// The 15x15 covariance of the navigation error state, row-major.
    pub fn covariance15(&self) -> Option<Vec<f64>> {
        let f = self.session.filter()?;
        let n = I::NAVIGATION;
        Some(
            (0..n)
                .flat_map(|r| (0..n).map(move |c| f.p[(r, c)]))
                .collect(),
        )
    }

    /// Back to uninitialised with the same configuration.
    pub fn reset(&mut self, registry: &SourceRegistry) -> Result<(), ManagerError> {
        self.session = build(&self.spec, registry, &self.info.source)?;
        self.feed.clear();
        self.last_gnss = None;
        Ok(())
    }

    fn report(&self, pose: Pose) -> PoseReport {
        let mut rejected = self.rejected.clone();
        let mut health = Health::Uninitialised;
        let mut covariance = Vec::new();
        let mut velocity_scale_std = 0.0;
        if let Some(f) = self.session.filter() {
            velocity_scale_std = f.p[(I::SCALE, I::SCALE)].max(0.0).sqrt();
            health = if self.session.recoveries() > 0 {
                Health::Recovering
            } else {
                Health::Ok
            };
            let idx = [
                I::P,
                I::P + 1,
                I::P + 2,
                I::V,
                I::V + 1,
                I::V + 2,
                I::THETA,
                I::THETA + 1,
                I::THETA + 2,
            ];
            let p9 = SMatrix::<f64, 9, 9>::from_fn(|r, c| f.p[(idx[r], idx[c])]);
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
        let since_gnss = self.last_gnss.map(|t| pose.t - t);
        PoseReport {
            geodetic: self.frame.as_ref().map(|f| f.to_geodetic(&pose.state.p)),
            covariance,
            velocity: self.session.last_velocity().copied(),
            dead_reckoning: since_gnss.is_none_or(|s| s > 1.0),
            since_gnss,
            health,
            rejected,
            source: self.info.source.clone(),
            velocity_scale_std,
            pose,
        }
    }
}

/// The snapshot format.
pub const SNAPSHOT_FORMAT: &str = "driftless-snapshot/1";

/// Limits of the manager.
#[derive(Debug, Clone, Copy)]
pub struct ManagerLimits {
    /// Most live sessions.
    pub max_sessions: usize,
    /// Sessions idle this long are closed.
    pub idle_timeout: Duration,
    /// Per-session feed limits (the output rate comes from each open).
    pub feed: FeedLimits,
}

impl Default for ManagerLimits {
    fn default() -> Self {
        ManagerLimits {
            max_sessions: 1000,
            idle_timeout: Duration::from_secs(300),
            feed: FeedLimits::default(),
        }
    }
}

type Shared = Arc<Mutex<Managed>>;

/// All live sessions.
#[derive(Debug)]
pub struct SessionManager {
    sessions: Mutex<HashMap<String, Shared>>,
    by_vehicle: Mutex<HashMap<String, String>>,
    registry: SourceRegistry,
    limits: ManagerLimits,
    default_source: String,
    next: AtomicU64,
}

fn build(
    spec: &OpenSpec,
    registry: &SourceRegistry,
    source: &str,
) -> Result<Session, ManagerError> {
    let config = SessionConfig::vehicle(
        spec.imu_position,
        spec.imu_rpy,
        spec.antenna,
        spec.origin.map_or(0.0, |o| o.lat_deg.to_radians()),
        spec.gravity,
        ImuNoise::NAVIGATION,
    );
    Ok(Session::new(config, registry.make(source, &spec.geometry)?))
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

    fn check(spec: &OpenSpec) -> Result<(), ManagerError> {
        let invalid = |field: &str, reason: &str| ManagerError::Invalid {
            field: field.into(),
            reason: reason.into(),
        };
        if spec.vehicle_id.is_empty() || spec.vehicle_id.len() > 128 {
            return Err(invalid("vehicle_id", "must be 1 to 128 characters"));
        }
        let finite = |field: &str, v: &[f64]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(invalid(field, "not a finite number"))
            }
        };
        finite("imu.position_m", &spec.imu_position)?;
        finite("imu.rpy_rad", &spec.imu_rpy)?;
        finite("gnss_antenna.position_m", &spec.antenna)?;
        if spec
            .imu_position
            .iter()
            .chain(&spec.antenna)
            .any(|v| v.abs() > 20.0)
        {
            return Err(invalid(
                "imu.position_m",
                "a lever arm beyond 20 m is not a car",
            ));
        }
        if !(spec.gravity > 9.0 && spec.gravity < 10.5) {
            return Err(invalid("gravity_mps2", "must be within 9.0 .. 10.5 m/s^2"));
        }
        if !(spec.output_rate_hz.is_finite() && (0.0..=1000.0).contains(&spec.output_rate_hz)) {
            return Err(invalid("output_rate_hz", "must be within 0 .. 1000"));
        }
        if let Some(o) = spec.origin
            && !(o.lat_deg.abs() <= 90.0 && o.lon_deg.abs() <= 180.0 && o.alt_m.is_finite())
        {
            return Err(invalid(
                "origin",
                "latitude within ±90°, longitude within ±180°",
            ));
        }
        Ok(())
    }

    /// Opens a session for a vehicle, or resumes the vehicle's live one.
    pub fn open(&self, mut spec: OpenSpec) -> Result<SessionInfo, ManagerError> {
        Self::check(&spec)?;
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
        let session = build(&spec, &self.registry, &spec.source)?;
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
            last_gnss: None,
            rejected: BTreeMap::new(),
            last_seen: Instant::now(),
        };
        if !managed.spec.snapshot.is_empty() {
            let bytes = std::mem::take(&mut managed.spec.snapshot);
            managed.restore(&bytes)?;
        }
        self.lock_vehicles()
            .insert(info.vehicle_id.clone(), id.clone());
        sessions.insert(id, Arc::new(Mutex::new(managed)));
        metrics::gauge!("driftless_sessions").set(sessions.len() as f64);
        Ok(info)
    }

    fn lock_sessions(&self) -> MutexGuard<'_, HashMap<String, Shared>> {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn lock_vehicles(&self) -> MutexGuard<'_, HashMap<String, String>> {
        self.by_vehicle.lock().unwrap_or_else(|p| p.into_inner())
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
        metrics::histogram!("driftless_batch_seconds").record(started.elapsed().as_secs_f64());
        match &out {
            Ok(_) => metrics::counter!("driftless_samples_total").increment(n as u64),
            Err(e) => metrics::counter!("driftless_rejected_batches_total", "reason" => e.kind)
                .increment(1),
        }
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
        let info = lock(&s).info.clone();
        let mut vehicles = self.lock_vehicles();
        if vehicles.get(&info.vehicle_id) == Some(&info.session_id) {
            vehicles.remove(&info.vehicle_id);
        }
        metrics::gauge!("driftless_sessions").set(self.lock_sessions().len() as f64);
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
