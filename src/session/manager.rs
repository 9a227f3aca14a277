//! Many vehicles: one [`Managed`] session per vehicle, each behind its own lock (a
//! vehicle's trouble stays its own), a bound on their number, idle eviction.
//! What opens a session is in [`OpenSpec`], what it answers in [`PoseReport`], its
//! snapshot format in [`super::snapshot`].

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use super::{
    BatchError, Feed, FeedLimits, OpenSpec, Pose, PoseReport, Posted, Session, SessionDefaults,
    SnapshotKeys, Trace, VehicleCalibration, metrics, report, snapshot,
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
    /// The caller holds its maximum of sessions.
    #[error("this caller holds its maximum of {0} live sessions: close one first")]
    Quota(usize),
    /// The velocity source could not be made.
    #[error("velocity_source: {0}")]
    Source(#[from] SourceError),
    /// A batch was refused; the session is unchanged.
    #[error(transparent)]
    Batch(#[from] BatchError),
    /// The server failed at its own work (a task that ended abnormally).
    #[error("internal: {0}")]
    Internal(String),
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
    /// The newest sample the session has taken (none yet: `None`); a client that
    /// reconnects resends what came after it.
    pub acknowledged_t: Option<f64>,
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
    keys: Arc<SnapshotKeys>,
    /// Whose session quota it counts against.
    owner: Option<String>,
    /// What the live view shows of it.
    trace: Trace,
    /// Its row of the fleet table, posted after each batch.
    posted: Arc<Posted>,
    /// Which run of the session this is: a reset and a restore begin another.
    generation: u64,
}

/// A run of a session no other run in this process has: a store's logs continue only
/// the run that wrote them (`stored.rs`).
fn next_generation() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

impl std::fmt::Debug for Managed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Managed").field("info", &self.info).finish()
    }
}

impl Managed {
    /// The session's identity, with the time it acknowledges now.
    pub fn info(&self) -> SessionInfo {
        SessionInfo {
            acknowledged_t: self.feed.acknowledged(),
            ..self.info.clone()
        }
    }

    /// Applies a batch whole or refuses it whole (the session unchanged); the poses to
    /// answer with. Samples the session already has (a client's resend after it
    /// reconnected: at or before the acknowledged time) are dropped and counted.
    pub fn push(&mut self, samples: Vec<(usize, Sample)>) -> Result<Pushed, BatchError> {
        self.last_seen = Instant::now();
        if let Err(e) = self.feed.check(&samples, &self.limits) {
            *self.rejected.entry(e.kind.to_string()).or_default() += 1;
            return Err(e);
        }
        let n = samples.len();
        let mut batch: Vec<Sample> = samples
            .into_iter()
            .map(|(_, s)| s)
            .filter(|s| !self.feed.has(s))
            .collect();
        once_each(&mut batch);
        let duplicates = n - batch.len();
        let fixes: Vec<(f64, nalgebra::Vector3<f64>)> = batch
            .iter()
            .filter_map(|s| match s {
                Sample::Gnss(g) => Some((g.t, g.position)),
                _ => None,
            })
            .collect();
        let before: Vec<u32> = self
            .session
            .monitors()
            .map(|(_, m)| m.suspensions())
            .collect();
        let (session_before, feed_before) = (self.session.mark(), self.feed.clone());
        let poses = self.feed.take(&mut self.session, batch, &self.limits);
        if !self.session.is_finite() {
            self.session.rewind(session_before);
            self.feed = feed_before;
            let e = BatchError {
                field: "samples".into(),
                reason: "the batch would leave the filter non-finite; refused, the session \
                         is as it was"
                    .into(),
                kind: "diverged",
            };
            *self.rejected.entry(e.kind.to_string()).or_default() += 1;
            return Err(e);
        }
        self.session.commit();
        for ((name, m), was) in self.session.monitors().zip(before) {
            metrics::suspended(name, m.suspensions() - was);
        }
        metrics::in_use(self.session.source_in_use(), poses.len());
        metrics::duplicates(duplicates);
        let poses: Vec<PoseReport> = poses.into_iter().map(|p| self.report(p)).collect();
        self.trace.took(n, fixes.into_iter());
        self.trace.record(&poses);
        self.post();
        Ok(Pushed {
            poses,
            duplicates,
            acknowledged_t: self.feed.acknowledged(),
            aligning_since: self.session.aligning_since(),
        })
    }

    /// Its last minutes and its state now, as the live view shows them.
    pub fn trace(&self) -> &Trace {
        &self.trace
    }

    /// Posts its row of the fleet table.
    fn post(&self) {
        self.posted.post(&self.trace, self.session.aligning_since());
    }

    /// Since when its car has been dead reckoned before its first fix, while it is
    /// ([`Session::aligning_since`]).
    pub fn aligning_since(&self) -> Option<f64> {
        self.session.aligning_since()
    }

    /// The integrity settings its protection levels are judged by.
    pub fn integrity(&self) -> &super::Integrity {
        &self.integrity
    }

    /// The current pose report, once initialised.
    pub fn current(&self) -> Option<PoseReport> {
        self.session.pose().map(|p| self.report(p))
    }

    /// The session as bytes (`driftless-snapshot/3`, JSON signed with the server's
    /// key): filter, estimator state, held-back samples, counters.
    /// [`SessionManager::open`] with these bytes continues it, on this server or another
    /// that shares its snapshot keys, for the same vehicle.
    pub fn snapshot(&self) -> Vec<u8> {
        self.take_snapshot().encode()
    }

    /// The session's state for a snapshot, to encode outside its lock.
    pub fn take_snapshot(&self) -> snapshot::TakenSnapshot {
        snapshot::take(
            &self.keys,
            &self.info.vehicle_id,
            &self.session,
            &self.feed,
            &self.rejected,
            self.generation,
        )
    }

    fn restore(&mut self, bytes: &[u8]) -> Result<(), ManagerError> {
        let bad = |reason: String| ManagerError::Invalid {
            field: "snapshot".into(),
            reason,
        };
        let doc = snapshot::decode(bytes, &self.keys, &self.info.vehicle_id, &self.limits)
            .map_err(bad)?;
        self.session.restore(&doc.session).map_err(bad)?;
        self.feed = doc.feed;
        self.rejected = doc.rejected;
        self.generation = next_generation();
        self.post();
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
        self.trace.clear();
        self.generation = next_generation();
        self.post();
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

/// What a batch did.
#[derive(Debug, Clone)]
pub struct Pushed {
    /// The poses to answer with.
    pub poses: Vec<PoseReport>,
    /// Samples dropped as ones the session already had.
    pub duplicates: usize,
    /// The newest sample the session has taken ([`Feed::acknowledged`]).
    pub acknowledged_t: Option<f64>,
    /// Since when the car has been dead reckoned before its first fix
    /// ([`Session::aligning_since`]), while it is.
    pub aligning_since: Option<f64>,
}

/// Why [`SessionManager::try_push`] did not apply a batch.
#[derive(Debug)]
pub enum TryPush {
    /// The session is busy: the batch, untouched.
    Busy(Vec<(usize, Sample)>),
    /// Refused, or no such session.
    Failed(ManagerError),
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

/// The fleet table's rows by session id.
type Board = HashMap<String, Arc<Posted>>;

/// All live sessions.
#[derive(Debug)]
pub struct SessionManager {
    sessions: Mutex<HashMap<String, Shared>>,
    /// The live sessions' rows of the fleet table, by session id: what the live view
    /// reads, under a lock no batch takes. A reader takes the map (an `Arc`) and lets
    /// go of the lock at once: the table thread runs at the idle priority, and one set
    /// aside by the core while it held the lock for a walk over the fleet held up every
    /// open and close. An open or a close copies the map only while a reader still has
    /// it.
    board: Mutex<Arc<Board>>,
    by_vehicle: Mutex<HashMap<String, String>>,
    /// Each live session's vehicle, by session id: a caller's permission is read here,
    /// not from the session (which a batch may hold) nor from the board (which the
    /// table thread, at the idle priority, may hold).
    vehicle_of: Mutex<HashMap<String, String>>,
    /// Live sessions by the identity that opened them, for the per-caller quota.
    owners: Mutex<HashMap<String, usize>>,
    calibrations: Mutex<CalibrationStore>,
    registry: SourceRegistry,
    limits: ManagerLimits,
    default_source: String,
    keys: Arc<SnapshotKeys>,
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

/// A new session id: 128 random bits from the operating system, in hex, so that ids
/// neither repeat across restarts and replicas nor tell a client anything about other
/// sessions. Should the system's generator fail, the time and a process-wide counter
/// stand in (unique, though guessable), and it says so.
fn session_id() -> String {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let mut bytes = [0u8; 16];
    if let Err(e) = getrandom::fill(&mut bytes) {
        tracing::error!("the system's random generator failed ({e}): session ids are guessable");
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        bytes[..8].copy_from_slice(&(nanos as u64).to_le_bytes());
        bytes[8..].copy_from_slice(&NEXT.fetch_add(1, Ordering::Relaxed).to_le_bytes());
    }
    let mut id = String::with_capacity(33);
    id.push('s');
    for b in bytes {
        id.push_str(&format!("{b:02x}"));
    }
    id
}

/// A live session's identity for an open that resumes it (and keeps it from idling out).
fn resumed(s: &Shared) -> SessionInfo {
    let mut m = lock(s);
    m.last_seen = Instant::now();
    let mut info = m.info();
    info.resumed = true;
    info
}

/// Locks a session; a session whose lock was poisoned by a panic is still readable
/// (its own state may be odd, no other session is touched).
fn lock(s: &Shared) -> MutexGuard<'_, Managed> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

impl SessionManager {
    /// A manager making sources from `registry`, `default_source` when an open names
    /// none, signing and checking snapshots with `keys`.
    pub fn new(
        registry: SourceRegistry,
        limits: ManagerLimits,
        default_source: &str,
        keys: SnapshotKeys,
    ) -> SessionManager {
        SessionManager {
            keys: Arc::new(keys),
            sessions: Mutex::new(HashMap::new()),
            board: Mutex::new(Arc::new(HashMap::new())),
            by_vehicle: Mutex::new(HashMap::new()),
            vehicle_of: Mutex::new(HashMap::new()),
            owners: Mutex::new(HashMap::new()),
            calibrations: Mutex::new(CalibrationStore::default()),
            registry,
            limits,
            default_source: default_source.into(),
        }
    }

    /// The whole snapshot of what a session store kept of `vehicle_id` (a head and its
    /// logs, `stored.rs`), checked under this server's keys; an open continues from it.
    pub fn join_stored(
        &self,
        vehicle_id: &str,
        head: &[u8],
        logs: [&[u8]; super::LOGS],
    ) -> Result<Vec<u8>, String> {
        super::stored::join(head, logs, &self.keys, vehicle_id, &self.limits.feed)
    }

    /// The limits.
    pub fn limits(&self) -> &ManagerLimits {
        &self.limits
    }

    /// Opens a session for a vehicle, or resumes the vehicle's live one.
    pub fn open(&self, spec: OpenSpec) -> Result<SessionInfo, ManagerError> {
        self.open_as(spec, None)
    }

    /// [`SessionManager::open`] for a caller `(identity, quota)` that may hold at most
    /// `quota` live sessions (a resumed one is not a new one).
    pub fn open_as(
        &self,
        spec: OpenSpec,
        owner: Option<(String, usize)>,
    ) -> Result<SessionInfo, ManagerError> {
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
        let live = self.lock_vehicles().get(&spec.vehicle_id).cloned();
        // the session out of the map first: its own lock is not waited on under the map's
        let live = live.and_then(|id| Some((id.clone(), self.lock_sessions().get(&id)?.clone())));
        if !spec.fresh
            && let Some((_, s)) = &live
        {
            return Ok(resumed(s));
        }
        // refused before any work where it would be refused after it (checked again on
        // admission, under the map's lock); a replacement frees its old session's room
        let replaced_owner = live
            .as_ref()
            .filter(|_| spec.fresh)
            .map(|(_, s)| lock(s).owner.clone());
        let live_sessions = self.lock_sessions().len();
        self.admissible(&owner, live_sessions, replaced_owner.as_ref())?;
        self.registry.prepare(&spec.source)?;
        let fallback = self.limits.defaults.fallback.clone();
        let session = build(&spec, &self.registry, &spec.source, &fallback)?;
        let restores = !spec.snapshot.is_empty();
        let fresh_calibration = spec.fresh_calibration;
        let mut managed = self.managed(spec, session, fallback, owner.as_ref())?;
        // only now that the new session stands is the one it replaces closed: a refused
        // open leaves the vehicle's live session as it was
        if let Some((id, _)) = live.as_ref().filter(|_| managed.spec.fresh) {
            // what it learned is stored, and the new session starts from it
            let _ = self.close(id);
        }
        if !restores
            && !fresh_calibration
            && let Some(c) = self.lock_calibrations().get(&managed.info.vehicle_id)
        {
            // (a snapshot carries its own)
            managed.session.start_calibrated(c);
        }
        self.admit(managed, owner)
    }

    /// A new session's managed state, restored from the open's snapshot if it has one.
    /// Not under the map of sessions' lock, which every batch of every vehicle takes: a
    /// restore checks, decodes and loads up to a message's worth of snapshot.
    fn managed(
        &self,
        spec: OpenSpec,
        session: Session,
        fallback: Vec<String>,
        owner: Option<&(String, usize)>,
    ) -> Result<Managed, ManagerError> {
        let id = session_id();
        let info = SessionInfo {
            session_id: id.clone(),
            vehicle_id: spec.vehicle_id.clone(),
            source: spec.source.clone(),
            resumed: false,
            acknowledged_t: None,
        };
        let limits = FeedLimits {
            output_rate_hz: spec.output_rate_hz,
            ..self.limits.feed
        };
        let mut managed = Managed {
            posted: Arc::new(Posted::new(
                id,
                info.vehicle_id.clone(),
                info.source.clone(),
            )),
            info,
            frame: spec.origin.map(EnuFrame::new),
            spec,
            session,
            feed: Feed::default(),
            limits,
            rejected: BTreeMap::new(),
            last_seen: Instant::now(),
            integrity: self.limits.defaults.integrity,
            fallback,
            keys: self.keys.clone(),
            owner: owner.map(|(who, _)| who.clone()),
            trace: Trace::default(),
            generation: next_generation(),
        };
        if !managed.spec.snapshot.is_empty() {
            let bytes = std::mem::take(&mut managed.spec.snapshot);
            managed.restore(&bytes)?;
        }
        Ok(managed)
    }

    /// Whether the server (of `live` sessions) and the caller `(identity, quota)` have
    /// room for one more session, once a session it replaces (of `replaced_owner`) is
    /// closed.
    fn admissible(
        &self,
        owner: &Option<(String, usize)>,
        live: usize,
        replaced_owner: Option<&Option<String>>,
    ) -> Result<(), ManagerError> {
        let freed = usize::from(replaced_owner.is_some());
        if live.saturating_sub(freed) >= self.limits.max_sessions {
            return Err(ManagerError::Full(self.limits.max_sessions));
        }
        if let Some((who, quota)) = owner {
            let freed = usize::from(replaced_owner.and_then(|o| o.as_ref()) == Some(who));
            let held = self.lock_owners().get(who).copied().unwrap_or(0);
            if held.saturating_sub(freed) >= *quota {
                return Err(ManagerError::Quota(*quota));
            }
        }
        Ok(())
    }

    /// Makes a managed session live, if the server and its caller still have room. An
    /// open of the same vehicle admitted while this one was built (a client that retried
    /// its open) is resumed, as if this open had come after it, or replaced by a fresh
    /// one: a vehicle never has two live sessions.
    fn admit(
        &self,
        managed: Managed,
        owner: Option<(String, usize)>,
    ) -> Result<SessionInfo, ManagerError> {
        let mut sessions = loop {
            let sessions = self.lock_sessions();
            let raced = self
                .lock_vehicles()
                .get(&managed.info.vehicle_id)
                .and_then(|id| Some((id.clone(), sessions.get(id)?.clone())));
            let Some((id, other)) = raced else {
                break sessions;
            };
            drop(sessions);
            if !managed.spec.fresh {
                return Ok(resumed(&other));
            }
            let _ = self.close(&id);
        };
        self.admissible(&owner, sessions.len(), None)?;
        if let Some(who) = &managed.owner {
            *self.lock_owners().entry(who.clone()).or_insert(0) += 1;
        }
        let info = managed.info();
        let id = info.session_id.clone();
        self.lock_vehicles()
            .insert(info.vehicle_id.clone(), id.clone());
        let posted = managed.posted.clone();
        posted.set_live(true);
        self.lock_vehicle_of()
            .insert(id.clone(), info.vehicle_id.clone());
        sessions.insert(id.clone(), Arc::new(Mutex::new(managed)));
        metrics::sessions(sessions.len());
        // not under the map's lock. A close in between took the post off before it was
        // put on: it is no longer live, and comes off again
        drop(sessions);
        let mut board = self.lock_board();
        let rows = Arc::make_mut(&mut board);
        rows.insert(id.clone(), posted.clone());
        if !posted.is_live() {
            rows.remove(&id);
        }
        Ok(info)
    }

    fn lock_sessions(&self) -> MutexGuard<'_, HashMap<String, Shared>> {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn lock_board(&self) -> MutexGuard<'_, Arc<Board>> {
        self.board.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The board as it is now, the lock let go of at once.
    fn board(&self) -> Arc<Board> {
        Arc::clone(&self.lock_board())
    }

    fn lock_owners(&self) -> MutexGuard<'_, HashMap<String, usize>> {
        self.owners.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn lock_vehicle_of(&self) -> MutexGuard<'_, HashMap<String, String>> {
        self.vehicle_of.lock().unwrap_or_else(|p| p.into_inner())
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

    /// Every live session's row of the fleet table as it last posted it, without
    /// taking a lock that a batch takes (the live view's table thread, at the idle
    /// priority, must not hold one while the core sets it aside).
    pub fn posted(&self) -> Vec<Arc<Posted>> {
        self.board()
            .values()
            .filter(|p| p.is_live())
            .cloned()
            .collect()
    }

    /// The ids of the live sessions.
    pub fn live_ids(&self) -> std::collections::HashSet<String> {
        self.lock_sessions().keys().cloned().collect()
    }

    /// Has the vehicle a live session here?
    pub fn is_live(&self, vehicle_id: &str) -> bool {
        self.lock_vehicles().contains_key(vehicle_id)
    }

    /// The vehicle's live session here, if it has one.
    pub fn live_session(&self, vehicle_id: &str) -> Option<String> {
        self.lock_vehicles().get(vehicle_id).cloned()
    }

    /// The calibration kept here of a vehicle whose sessions closed (its live session's
    /// learning left out).
    pub fn kept_calibration(&self, vehicle_id: &str) -> Option<VehicleCalibration> {
        self.lock_calibrations().get(vehicle_id).cloned()
    }

    /// Keeps a vehicle's calibration learned elsewhere (another replica's, through the
    /// session store) where this server keeps none of its own.
    pub fn remember_calibration(&self, vehicle_id: &str, calibration: VehicleCalibration) {
        let mut kept = self.lock_calibrations();
        if kept.get(vehicle_id).is_none() {
            kept.put(vehicle_id, calibration, self.limits.max_vehicles);
        }
    }

    /// The vehicle of a live session, not read from the session: a caller's permission
    /// is checked without waiting on a busy session.
    pub fn vehicle_of(&self, id: &str) -> Result<String, ManagerError> {
        self.lock_vehicle_of()
            .get(id)
            .cloned()
            .ok_or_else(|| ManagerError::NotFound(crate::velocity::registry::shown(id)))
    }

    /// A live session.
    pub fn get(&self, id: &str) -> Result<Shared, ManagerError> {
        self.lock_sessions()
            .get(id)
            .cloned()
            .ok_or_else(|| ManagerError::NotFound(crate::velocity::registry::shown(id)))
    }

    /// Whether a live session is busy now (a batch or a read under its lock).
    pub fn is_busy(&self, id: &str) -> bool {
        self.get(id)
            .is_ok_and(|s| matches!(s.try_lock(), Err(std::sync::TryLockError::WouldBlock)))
    }

    /// Runs `f` on a live session under its lock if it is not busy now (`Ok(None)`: it
    /// is; a caller that serves many sessions comes back to it rather than wait).
    pub fn try_with<T>(
        &self,
        id: &str,
        f: impl FnOnce(&mut Managed) -> T,
    ) -> Result<Option<T>, ManagerError> {
        let s = self.get(id)?;
        let mut m = match s.try_lock() {
            Ok(m) => m,
            Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner(),
            Err(std::sync::TryLockError::WouldBlock) => return Ok(None),
        };
        Ok(Some(f(&mut m)))
    }

    /// Runs `f` on a live session under its lock.
    pub fn with<T>(&self, id: &str, f: impl FnOnce(&mut Managed) -> T) -> Result<T, ManagerError> {
        let s = self.get(id)?;
        let mut m = lock(&s);
        Ok(f(&mut m))
    }

    /// Refuses (and counts) a batch of more samples than a batch may hold, before a
    /// transport spends anything on converting them.
    pub fn check_batch_size(&self, samples: usize) -> Result<(), ManagerError> {
        self.limits.feed.check_batch_size(samples).map_err(|e| {
            metrics::batch(samples, Duration::ZERO, Err(&e));
            ManagerError::Batch(e)
        })
    }

    /// Applies a batch to a session.
    pub fn push(&self, id: &str, samples: Vec<(usize, Sample)>) -> Result<Pushed, ManagerError> {
        let s = self.get(id)?;
        let mut m = lock(&s);
        Self::pushed(&mut m, samples)
    }

    /// [`SessionManager::push`] if the session is not busy with another batch (or a
    /// read); else the samples back, for a caller that must not wait here (an async
    /// worker thread, which every vehicle's requests share).
    pub fn try_push(&self, id: &str, samples: Vec<(usize, Sample)>) -> Result<Pushed, TryPush> {
        let s = self.get(id).map_err(TryPush::Failed)?;
        let mut m = match s.try_lock() {
            Ok(m) => m,
            Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner(),
            Err(std::sync::TryLockError::WouldBlock) => return Err(TryPush::Busy(samples)),
        };
        Self::pushed(&mut m, samples).map_err(TryPush::Failed)
    }

    fn pushed(m: &mut Managed, samples: Vec<(usize, Sample)>) -> Result<Pushed, ManagerError> {
        let started = Instant::now();
        let n = samples.len();
        let out = m.push(samples);
        metrics::batch(n, started.elapsed(), out.as_ref().map(|_| ()));
        Ok(out?)
    }

    /// Resets a session.
    pub fn reset(&self, id: &str) -> Result<SessionInfo, ManagerError> {
        let s = self.get(id)?;
        let mut m = lock(&s);
        m.reset(&self.registry)?;
        Ok(m.info())
    }

    /// Closes a session.
    pub fn close(&self, id: &str) -> Result<SessionInfo, ManagerError> {
        let s = self
            .lock_sessions()
            .remove(id)
            .ok_or_else(|| ManagerError::NotFound(crate::velocity::registry::shown(id)))?;
        Ok(self.retire(id, s))
    }

    /// What a close does once the session is out of the map.
    fn retire(&self, id: &str, s: Shared) -> SessionInfo {
        let (info, learned, owner) = {
            let m = lock(&s);
            m.posted.set_live(false);
            (m.info(), m.session.vehicle_calibration(), m.owner.clone())
        };
        Arc::make_mut(&mut self.lock_board()).remove(id);
        self.lock_vehicle_of().remove(id);
        if let Some(who) = owner {
            let mut owners = self.lock_owners();
            if let Some(n) = owners.get_mut(&who) {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    owners.remove(&who);
                }
            }
        }
        self.lock_calibrations()
            .put(&info.vehicle_id, learned, self.limits.max_vehicles);
        {
            let mut vehicles = self.lock_vehicles();
            if vehicles.get(&info.vehicle_id) == Some(&info.session_id) {
                vehicles.remove(&info.vehicle_id);
            }
        }
        // (the vehicles' lock let go first: the map's is taken before it, never after)
        metrics::sessions(self.lock_sessions().len());
        info
    }

    /// The live sessions of one vehicle (at most one), or of all with `None`: a vehicle
    /// that lists its own waits on no other vehicle's session.
    pub fn list_of(&self, vehicle: Option<&str>) -> Vec<SessionInfo> {
        let Some(vehicle) = vehicle else {
            return self.list();
        };
        let Some(id) = self.live_session(vehicle) else {
            return Vec::new();
        };
        let Some(s) = self.lock_sessions().get(&id).cloned() else {
            return Vec::new();
        };
        let info = lock(&s).info();
        vec![info]
    }

    /// All live sessions.
    pub fn list(&self) -> Vec<SessionInfo> {
        let sessions: Vec<Shared> = self.lock_sessions().values().cloned().collect();
        let mut v: Vec<SessionInfo> = sessions.iter().map(|s| lock(s).info()).collect();
        v.sort_by(|a, b| a.session_id.cmp(&b.session_id));
        v
    }

    /// Closes sessions idle longer than the limit; returns how many.
    pub fn evict_idle(&self) -> usize {
        // the map's lock only to copy it: every batch of every vehicle goes through it,
        // so it must not wait here on a session busy with a batch (a busy session is not
        // idle anyway, and is skipped)
        let all: Vec<(String, Shared)> = self
            .lock_sessions()
            .iter()
            .map(|(id, s)| (id.clone(), s.clone()))
            .collect();
        let idle = |s: &Shared| {
            let idle = |m: &Managed| m.last_seen.elapsed() > self.limits.idle_timeout;
            match s.try_lock() {
                Ok(m) => idle(&m),
                Err(std::sync::TryLockError::Poisoned(p)) => idle(&p.into_inner()),
                Err(std::sync::TryLockError::WouldBlock) => false,
            }
        };
        let candidates: Vec<String> = all
            .into_iter()
            .filter(|(_, s)| idle(s))
            .map(|(id, _)| id)
            .collect();
        let mut closed = 0;
        for id in &candidates {
            // asked again as it leaves the map: a batch or an open may have come since
            let out = {
                let mut sessions = self.lock_sessions();
                match sessions.get(id) {
                    Some(s) if idle(s) => sessions.remove(id),
                    _ => None,
                }
            };
            if let Some(s) = out {
                self.retire(id, s);
                closed += 1;
            }
        }
        closed
    }
}

/// Drops a batch's exact copies of its own samples (a client that joined what it had
/// not seen acknowledged with what it sends next), keeping the first of each.
fn once_each(batch: &mut Vec<Sample>) {
    // the usual batch: each stream's samples in time order, so no two of one key
    let mut previous = [f64::NEG_INFINITY; 4];
    let increasing = batch.iter().all(|s| {
        let (t, rank) = s.key();
        let p = &mut previous[usize::from(rank)];
        let later = t > *p;
        *p = t;
        later
    });
    if increasing {
        return;
    }
    let mut order: Vec<usize> = (0..batch.len()).collect();
    order.sort_by(|&a, &b| {
        let (ka, kb) = (batch[a].key(), batch[b].key());
        ka.0.total_cmp(&kb.0).then(ka.1.cmp(&kb.1))
    });
    let mut copy = vec![false; batch.len()];
    for w in order.windows(2) {
        if batch[w[0]] == batch[w[1]] {
            copy[w[1].max(w[0])] = true;
        }
    }
    if copy.iter().any(|c| *c) {
        let mut k = 0;
        batch.retain(|_| {
            k += 1;
            !copy[k - 1]
        });
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::sensors::samples::imu;
    use crate::sensors::{GnssSample, OnboardSample};
    use crate::session::{SessionConfig, SourceCalibration};
    use crate::velocity::NoCorrection;

    /// A managed session of a car filtering with `config`.
    fn driving(config: SessionConfig) -> Managed {
        Managed {
            info: SessionInfo {
                session_id: session_id(),
                vehicle_id: "car".into(),
                source: "none".into(),
                resumed: false,
                acknowledged_t: None,
            },
            spec: OpenSpec::new("car", "none"),
            session: Session::new(config, Box::new(NoCorrection)),
            feed: Feed::default(),
            limits: FeedLimits::default(),
            frame: None,
            rejected: BTreeMap::new(),
            last_seen: Instant::now(),
            integrity: Default::default(),
            fallback: Vec::new(),
            keys: Arc::new(SnapshotKeys::random().expect("key")),
            owner: None,
            trace: Trace::default(),
            posted: Arc::new(Posted::new("s".into(), "car".into(), "none".into())),
            generation: next_generation(),
        }
    }

    /// 0.1 s from `t0` of a car driving east at 10 m/s, level: IMU at 100 Hz, onboard
    /// at 50 Hz, a 10 Hz fix.
    fn tenth(t0: f64) -> Vec<(usize, Sample)> {
        let mut v: Vec<Sample> = (1..=10).map(|k| imu(t0 + 0.01 * k as f64)).collect();
        v.extend((1..=5).map(|k| {
            Sample::Onboard(OnboardSample {
                t: t0 + 0.02 * k as f64,
                ..OnboardSample::rolling(10.0, 0.0, 0.0)
            })
        }));
        v.push(Sample::Gnss(GnssSample {
            t: t0 + 0.1,
            position: Vector3::new(10.0 * (t0 + 0.1), 0.0, 0.0),
            sigma: Vector3::new(0.5, 0.5, 1.0),
        }));
        v.into_iter().enumerate().collect()
    }

    fn config() -> SessionConfig {
        crate::session::test_config()
    }

    #[test]
    fn a_batchs_exact_copies_of_its_own_samples_are_dropped_as_duplicates() {
        let mut m = driving(config());
        m.push(tenth(0.0)).expect("the first tenth");
        let mut batch = tenth(0.1);
        let copies: Vec<(usize, Sample)> = batch[..3].to_vec();
        batch.extend(copies);
        let pushed = m.push(batch).expect("copies are no refusal");
        assert_eq!(pushed.duplicates, 3);
        // the same as the batch without them
        let mut other = driving(config());
        other.push(tenth(0.0)).expect("the first tenth");
        other.push(tenth(0.1)).expect("the second");
        assert_eq!(
            m.session.filter().map(|f| *f.nominal()),
            other.session.filter().map(|f| *f.nominal())
        );
    }

    #[test]
    fn a_batch_that_would_leave_the_filter_non_finite_is_refused_and_changes_nothing() {
        // the same car filters normally
        let mut fine = driving(config());
        for k in 0..50 {
            fine.push(tenth(0.1 * k as f64)).expect("a standing car");
        }
        assert!(fine.session.filter().is_some(), "the filter started");
        // a process noise that is not a number turns the first prediction's covariance
        // into NaN: every batch that would start or run the filter is refused whole
        let mut c = config();
        c.noise.accel_white = f64::NAN;
        let mut m = driving(c);
        let mut refused = 0;
        for k in 0..50 {
            let before = m.snapshot();
            match m.push(tenth(0.1 * k as f64)) {
                Ok(_) => {}
                Err(e) => {
                    assert_eq!((e.kind, e.field.as_str()), ("diverged", "samples"));
                    refused += 1;
                    // as it was, but for the refusal's counter
                    let (mut a, mut b): (serde_json::Value, serde_json::Value) = (
                        serde_json::from_slice(&before).expect("json"),
                        serde_json::from_slice(&m.snapshot()).expect("json"),
                    );
                    for d in [&mut a, &mut b] {
                        d["body"]["rejected"] = serde_json::Value::Null;
                        d["mac"] = serde_json::Value::Null;
                    }
                    assert_eq!(a, b, "batch {k} changed the session");
                }
            }
        }
        assert!(refused > 0, "the filter never ran");
        assert!(m.session.is_finite());
        assert_eq!(m.rejected.get("diverged"), Some(&refused));
    }

    #[test]
    fn a_clock_that_jumps_is_refused_and_the_vehicles_own_clock_goes_on() {
        let mut m = driving(config());
        m.push(tenth(0.0)).expect("first");
        let mut jumped = tenth(1e6);
        jumped.truncate(3);
        let e = m.push(jumped).expect_err("a jump of 1e6 s");
        assert_eq!(
            (e.kind, e.field.as_str()),
            ("time_jump", "samples.imu[0].t")
        );
        assert!(e.reason.contains("max_time_jump_s"), "{}", e.reason);
        m.push(tenth(0.1))
            .expect("the vehicle's own clock still goes on");
    }

    /// The snapshot's body, changed by `edit` and signed again with the session's key:
    /// what a server with a bug, or a leaked key, could write.
    fn resigned(m: &Managed, edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
        let mut doc: serde_json::Value = serde_json::from_slice(&m.snapshot()).expect("json");
        edit(&mut doc["body"]);
        let body = serde_json::to_string(&doc["body"]).expect("body");
        let mac = m.keys.sign(body.as_bytes());
        format!(
            "{{\"format\":\"{}\",\"mac\":\"{mac}\",\"body\":{body}}}",
            crate::session::SNAPSHOT_FORMAT
        )
        .into_bytes()
    }

    /// Changes the filter's covariance in a snapshot's body (packed, `crate::packed`).
    fn edit_covariance(b: &mut serde_json::Value, f: impl FnOnce(&mut Vec<f64>)) {
        let p = &mut b["session"]["filter"]["p"];
        let mut values = crate::packed::f64s::deserialize(p.take()).expect("a covariance");
        f(&mut values);
        *p = crate::packed::f64s::encode(&values).into();
    }

    #[test]
    fn a_signed_snapshot_is_still_checked_value_by_value() {
        let mut m = driving(config());
        for k in 0..50 {
            m.push(tenth(0.1 * k as f64)).expect("driving");
        }
        let fresh = || driving(config());
        let load = |bytes: Vec<u8>| {
            let mut n = fresh();
            n.keys = m.keys.clone();
            n.restore(&bytes).map_err(|e| e.to_string())
        };
        load(resigned(&m, |_| {})).expect("the snapshot as taken");
        assert!(
            m.session.filter().is_some(),
            "a running filter in the snapshot"
        );
        type Edit = Box<dyn FnOnce(&mut serde_json::Value)>;
        let cases: Vec<(&str, Edit)> = vec![
            (
                "not positive definite",
                Box::new(|b| edit_covariance(b, |p| p[0] = -1.0)),
            ),
            (
                "beyond 1e14",
                Box::new(|b| edit_covariance(b, |p| p[0] = 1e308)),
            ),
            (
                "not a unit quaternion",
                Box::new(|b| {
                    b["session"]["filter"]["x"]["q"] = serde_json::json!([0.0, 0.0, 0.0, 0.0])
                }),
            ),
            (
                "feed: 30000 held-back samples",
                Box::new(|b| {
                    let one = serde_json::json!({"imu": {"t": 5.0, "accel": [0.0, 0.0, 9.8], "gyro": [0.0, 0.0, 0.0]}});
                    b["feed"]["pending"] = serde_json::Value::Array(vec![one; 30_000]);
                }),
            ),
            (
                "feed.last_applied: out of range",
                Box::new(|b| b["feed"]["last_applied"] = serde_json::json!([1e300, 3])),
            ),
            (
                "another vehicle",
                Box::new(|b| b["vehicle_id"] = "car-2".into()),
            ),
            (
                "session.last_imu: out of range",
                Box::new(|b| b["session"]["last_imu"] = serde_json::json!(1e300)),
            ),
            (
                "session.last_onboard: after the newest sample",
                Box::new(|b| {
                    let newest = b["feed"]["newest"].as_f64().unwrap_or(0.0);
                    b["session"]["last_onboard"] = serde_json::json!(newest + 5.0)
                }),
            ),
        ];
        for (why, edit) in cases {
            let e = load(resigned(&m, edit)).expect_err(why);
            assert!(e.starts_with("snapshot: ") && e.contains(why), "{why}: {e}");
        }
    }

    #[test]
    fn mutated_snapshots_signed_with_the_key_never_panic_or_load_a_broken_session() {
        // what a leaked key or a buggy server could write: the body mutated byte by
        // byte (the fuzz tests' mutations, tests/fuzz.rs), then signed again
        let mut m = driving(config());
        for k in 0..50 {
            m.push(tenth(0.1 * k as f64)).expect("driving");
        }
        let body: serde_json::Value = serde_json::from_slice(&m.snapshot()).expect("json");
        let body = serde_json::to_vec(&body["body"]).expect("body");
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let execs = std::env::var("DRIFTLESS_FUZZ_EXECS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(200usize);
        let edges: [&[u8]; 6] = [b"1e308", b"-1", b"NaN", b"null", b"0", b"[]"];
        let (mut loaded, mut refused) = (0, 0);
        for _ in 0..execs {
            let mut b = body.clone();
            for _ in 0..=(next() % 3) {
                let at = (next() as usize) % b.len();
                match next() % 4 {
                    0 => b[at] = next() as u8,
                    1 => {
                        // a number's digit made another digit
                        if b[at].is_ascii_digit() {
                            b[at] = b'0' + (next() % 10) as u8;
                        }
                    }
                    2 => {
                        let e = edges[(next() as usize) % edges.len()];
                        let end = (at + e.len()).min(b.len());
                        b.splice(at..end, e.iter().copied());
                    }
                    _ => b.truncate(at.max(1)),
                }
            }
            let Ok(text) = String::from_utf8(b) else {
                continue;
            };
            let mac = m.keys.sign(text.as_bytes());
            let bytes = format!(
                "{{\"format\":\"{}\",\"mac\":\"{mac}\",\"body\":{text}}}",
                crate::session::SNAPSHOT_FORMAT
            );
            let mut n = driving(config());
            n.keys = m.keys.clone();
            match n.restore(bytes.as_bytes()) {
                Ok(()) => {
                    loaded += 1;
                    assert!(n.session.is_finite(), "a loaded snapshot is finite");
                    let _ = n.push(tenth(5.0));
                    assert!(n.session.is_finite());
                }
                Err(_) => refused += 1,
            }
        }
        assert!(
            loaded > 0 && refused > 0,
            "{loaded} loaded, {refused} refused"
        );
    }

    /// A manager of `none` sessions with the default limits.
    fn plain_manager() -> SessionManager {
        SessionManager::new(
            SourceRegistry::new(Default::default()),
            ManagerLimits::default(),
            "none",
            SnapshotKeys::random().expect("key"),
        )
    }

    #[test]
    fn a_callers_quota_counts_its_live_sessions_and_frees_on_close() {
        let manager = plain_manager();
        let me = || Some(("addr:10.0.0.1".to_string(), 2));
        let a = manager
            .open_as(OpenSpec::new("a", "none"), me())
            .expect("a");
        manager
            .open_as(OpenSpec::new("b", "none"), me())
            .expect("b");
        // resuming a live one is not a new session
        let again = manager
            .open_as(OpenSpec::new("a", "none"), me())
            .expect("resumed");
        assert!(again.resumed);
        assert!(matches!(
            manager.open_as(OpenSpec::new("c", "none"), me()),
            Err(ManagerError::Quota(2))
        ));
        // another caller, and callers without a quota, are not touched
        manager
            .open_as(
                OpenSpec::new("c", "none"),
                Some(("addr:10.0.0.2".into(), 2)),
            )
            .expect("another caller");
        manager.open(OpenSpec::new("d", "none")).expect("no quota");
        manager.close(&a.session_id).expect("closed");
        manager
            .open_as(OpenSpec::new("e", "none"), me())
            .expect("a slot again");
        let mut fresh = OpenSpec::new("e", "none");
        fresh.fresh = true;
        manager
            .open_as(fresh, me())
            .expect("replacing its own session frees the old one first");
    }

    #[test]
    fn the_board_holds_each_live_sessions_row_as_its_last_batch_left_it() {
        let manager = plain_manager();
        let a = manager.open(OpenSpec::new("a", "none")).expect("a");
        let b = manager.open(OpenSpec::new("b", "none")).expect("b");
        let post = |id: &str| {
            manager
                .posted()
                .into_iter()
                .find(|p| p.session_id == id)
                .map(|p| p.now())
        };
        assert_eq!(manager.posted().len(), 2);
        assert!(post(&a.session_id).and_then(|n| n.glance.clone()).is_none());
        for k in 0..50 {
            manager
                .push(&a.session_id, tenth(0.1 * k as f64))
                .expect("driving");
        }
        let traced = manager
            .with(&a.session_id, |m| m.trace().glance().cloned())
            .expect("live");
        let posted = post(&a.session_id).and_then(|n| n.glance.clone());
        assert!(traced.is_some());
        assert_eq!(posted.map(|g| g.t), traced.map(|g| g.t));
        // a reset posts that it has nothing yet; a close takes the row off the board
        manager.reset(&a.session_id).expect("reset");
        assert!(post(&a.session_id).and_then(|n| n.glance.clone()).is_none());
        manager.close(&b.session_id).expect("closed");
        assert!(post(&b.session_id).is_none());
        assert_eq!(manager.posted().len(), 1);
    }

    #[test]
    fn opens_and_closes_go_on_while_the_table_walks_the_board() {
        let manager = Arc::new(plain_manager());
        let a = manager.open(OpenSpec::new("a", "none")).expect("a");
        // the table thread, set aside by the core halfway through its walk
        let walking = manager.board();
        let opened = {
            let (manager, a) = (manager.clone(), a.session_id.clone());
            finishes(Duration::from_secs(60), move || {
                let b = manager.open(OpenSpec::new("b", "none")).expect("b");
                manager.close(&a).expect("closed");
                b.session_id
            })
        };
        // its walk sees the board as it found it; the next sees the change
        assert_eq!(walking.keys().collect::<Vec<_>>(), [&a.session_id]);
        let now: Vec<String> = manager
            .posted()
            .iter()
            .map(|p| p.session_id.clone())
            .collect();
        assert_eq!(now, [opened.expect("the open and the close finished")]);
        drop(walking);
        assert_eq!(manager.board().len(), 1, "the closed session's row is gone");
    }

    #[test]
    fn an_open_restores_its_snapshot_while_other_vehicles_batches_go_on() {
        let manager = plain_manager();
        let a = manager.open(OpenSpec::new("a", "none")).expect("a");
        for k in 0..50 {
            manager
                .push(&a.session_id, tenth(0.1 * k as f64))
                .expect("driving");
        }
        let (snapshot, taken) = manager
            .with(&a.session_id, |m| (m.snapshot(), m.info()))
            .expect("live");
        manager.close(&a.session_id).expect("closed");
        let mut spec = OpenSpec::new("a", "none").with_defaults(&manager.limits.defaults);
        spec.snapshot = snapshot.clone();
        let session = build(&spec, &manager.registry, "none", &[]).expect("built");
        // the map of sessions held, as by a batch of another vehicle: the restore does
        // not wait for it (a deadlock here would hang; the timeout turns it into a failure)
        let held = manager.lock_sessions();
        let restored = std::thread::scope(|s| {
            let (tx, rx) = std::sync::mpsc::channel();
            let manager = &manager;
            s.spawn(move || {
                let _ = tx.send(Box::new(manager.managed(spec, session, Vec::new(), None)));
            });
            let got = rx.recv_timeout(Duration::from_secs(120));
            drop(held);
            *got.expect("the restore waited on the map of sessions' lock")
        })
        .expect("restored");
        assert_eq!(restored.info().acknowledged_t, taken.acknowledged_t);
        assert!(restored.info().acknowledged_t.is_some());
        assert!(restored.session.filter().is_some(), "a running filter");
        // admitted, it is the vehicle's live session and continues where it was
        let info = manager.admit(restored, None).expect("admitted");
        assert_eq!(manager.live_session("a"), Some(info.session_id.clone()));
        manager
            .push(&info.session_id, tenth(5.0))
            .expect("it goes on");
    }

    /// Runs `f` on another thread; `None` if it has not finished within `limit` (a
    /// deadlock, left hanging).
    fn finishes<T: Send + 'static>(
        limit: Duration,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Option<T> {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(f());
        });
        rx.recv_timeout(limit).ok()
    }

    #[test]
    fn opens_and_closes_of_many_vehicles_at_once_never_deadlock() {
        // a close took the vehicles' lock and then the map's, an admission the map's and
        // then the vehicles': two of them at once could each hold what the other waited on
        let manager = Arc::new(plain_manager());
        let churn = |name: &'static str| {
            let manager = manager.clone();
            move || {
                for k in 0..1500 {
                    let info = manager
                        .open(OpenSpec::new(&format!("{name}{k}"), "none"))
                        .expect("opened");
                    manager.close(&info.session_id).expect("closed");
                }
            }
        };
        let (a, b) = (churn("a"), churn("b"));
        let both = finishes(Duration::from_secs(300), move || {
            let t = std::thread::spawn(a);
            b();
            t.join().is_ok()
        });
        assert_eq!(both, Some(true), "deadlocked");
        assert!(manager.list().is_empty());
    }

    /// A shared plain manager with vehicles `a` and `b` open.
    fn a_and_b() -> (Arc<SessionManager>, SessionInfo, SessionInfo) {
        let manager = Arc::new(plain_manager());
        let a = manager.open(OpenSpec::new("a", "none")).expect("a");
        let b = manager.open(OpenSpec::new("b", "none")).expect("b");
        (manager, a, b)
    }

    #[test]
    fn a_resumed_open_does_not_hold_up_other_vehicles_while_its_session_is_busy() {
        let (manager, a, b) = a_and_b();
        let busy = manager.get(&a.session_id).expect("live");
        let guard = lock(&busy); // a's batch in progress
        let resuming = {
            let manager = manager.clone();
            std::thread::spawn(move || manager.open(OpenSpec::new("a", "none")))
        };
        // give the open time to reach a's lock (if it waited there under the map's lock,
        // b's batch below could not get through)
        std::thread::sleep(Duration::from_millis(300));
        let pushed = {
            let manager = manager.clone();
            finishes(Duration::from_secs(60), move || {
                manager.push(&b.session_id, tenth(0.0)).is_ok()
            })
        };
        drop(guard);
        assert_eq!(pushed, Some(true), "b waited on a's session");
        let resumed = resuming.join().expect("joined").expect("resumed");
        assert!(resumed.resumed);
        assert_eq!(resumed.session_id, a.session_id);
    }

    #[test]
    fn a_refused_fresh_open_leaves_the_vehicles_live_session_as_it_was() {
        let manager = plain_manager();
        let a = manager.open(OpenSpec::new("a", "none")).expect("a");
        for k in 0..20 {
            manager
                .push(&a.session_id, tenth(0.1 * k as f64))
                .expect("driving");
        }
        let before = manager.with(&a.session_id, |m| m.snapshot()).expect("live");
        let mut spec = OpenSpec::new("a", "none");
        spec.fresh = true;
        spec.snapshot = b"not a snapshot".to_vec();
        let e = manager.open(spec).expect_err("a broken snapshot");
        assert!(e.to_string().starts_with("snapshot: "), "{e}");
        assert_eq!(manager.live_session("a"), Some(a.session_id.clone()));
        let after = manager
            .with(&a.session_id, |m| m.snapshot())
            .expect("still live");
        assert_eq!(after, before);
        // a caller at its quota is refused before anything is closed, unless what it
        // replaces is its own
        let me = |n| Some(("addr:10.0.0.2".to_string(), n));
        let c = manager
            .open_as(OpenSpec::new("c", "none"), me(1))
            .expect("c");
        let mut fresh_a = OpenSpec::new("a", "none");
        fresh_a.fresh = true;
        assert!(matches!(
            manager.open_as(fresh_a.clone(), me(1)),
            Err(ManagerError::Quota(1))
        ));
        assert_eq!(manager.live_session("a"), Some(a.session_id.clone()));
        let mut fresh_c = OpenSpec::new("c", "none");
        fresh_c.fresh = true;
        let c2 = manager.open_as(fresh_c, me(1)).expect("its own replaced");
        assert_ne!(c2.session_id, c.session_id);
        assert_eq!(manager.live_session("c"), Some(c2.session_id));
    }

    #[test]
    fn idle_sessions_are_evicted_and_busy_ones_kept() {
        let manager = SessionManager::new(
            SourceRegistry::new(Default::default()),
            ManagerLimits {
                idle_timeout: Duration::ZERO,
                ..Default::default()
            },
            "none",
            SnapshotKeys::random().expect("key"),
        );
        let a = manager.open(OpenSpec::new("a", "none")).expect("a");
        let b = manager.open(OpenSpec::new("b", "none")).expect("b");
        std::thread::sleep(Duration::from_millis(5));
        let busy = manager.get(&b.session_id).expect("live");
        let guard = lock(&busy);
        assert_eq!(manager.evict_idle(), 1);
        // what serves many sessions comes back to a busy one rather than wait
        assert!(matches!(
            manager.try_with(&b.session_id, |m| m.info()),
            Ok(None)
        ));
        drop(guard);
        assert!(matches!(
            manager.try_with(&b.session_id, |m| m.info()),
            Ok(Some(_))
        ));
        assert!(!manager.is_live("a"));
        assert_eq!(manager.live_session("b"), Some(b.session_id.clone()));
        assert!(manager.get(&a.session_id).is_err());
        assert_eq!(manager.evict_idle(), 1);
        assert!(manager.list().is_empty());
    }

    #[test]
    fn a_vehicle_lists_its_own_session_without_waiting_on_anothers() {
        let (manager, a, b) = a_and_b();
        let busy = manager.get(&b.session_id).expect("live");
        let guard = lock(&busy); // b's batch in progress
        let listed = {
            let manager = manager.clone();
            finishes(Duration::from_secs(60), move || manager.list_of(Some("a")))
        };
        drop(guard);
        let listed = listed.expect("a waited on b's session");
        assert_eq!(listed.len(), 1);
        assert_eq!(listed[0].session_id, a.session_id);
        assert!(manager.list_of(Some("nobody")).is_empty());
        assert_eq!(manager.list_of(None).len(), 2);
        // whose a session is, with its session and the board held (a batch; the table
        // thread at the idle priority)
        let busy = manager.get(&a.session_id).expect("live");
        let (_session, _board) = (lock(&busy), manager.lock_board());
        let id = a.session_id.clone();
        let of = {
            let manager = manager.clone();
            finishes(Duration::from_secs(60), move || {
                manager.vehicle_of(&id).ok()
            })
        };
        assert_eq!(of, Some(Some("a".to_string())));
    }

    #[test]
    fn two_opens_of_one_vehicle_at_once_leave_it_one_live_session() {
        let manager = plain_manager();
        let me = || Some(("addr:10.0.0.1".to_string(), 5));
        let built = |fresh: bool| {
            let mut spec = OpenSpec::new("a", "none").with_defaults(&manager.limits.defaults);
            spec.fresh = fresh;
            let session = build(&spec, &manager.registry, "none", &[]).expect("built");
            manager
                .managed(spec, session, Vec::new(), me().as_ref())
                .expect("managed")
        };
        // an open built while another of the same vehicle (a client's retry) is admitted
        // first resumes that one
        let late = built(false);
        let first = manager
            .open_as(OpenSpec::new("a", "none"), me())
            .expect("first");
        let second = manager.admit(late, me()).expect("second");
        assert!(second.resumed);
        assert_eq!(second.session_id, first.session_id);
        assert_eq!(manager.list().len(), 1);
        // a fresh one replaces it
        let late = built(true);
        let again = manager
            .open_as(OpenSpec::new("a", "none"), me())
            .expect("resumed");
        assert_eq!(again.session_id, first.session_id);
        let fresh = manager.admit(late, me()).expect("fresh");
        assert!(!fresh.resumed);
        assert_ne!(fresh.session_id, first.session_id);
        assert_eq!(manager.list().len(), 1);
        assert_eq!(manager.live_session("a"), Some(fresh.session_id.clone()));
        assert!(matches!(
            manager.push(&first.session_id, tenth(0.0)),
            Err(ManagerError::NotFound(_))
        ));
        // the caller's quota counts the one live session
        assert_eq!(manager.lock_owners().get("addr:10.0.0.1"), Some(&1));
    }

    #[test]
    fn session_ids_are_128_random_bits() {
        let ids: std::collections::HashSet<String> = (0..1000).map(|_| session_id()).collect();
        assert_eq!(ids.len(), 1000);
        assert!(ids.iter().all(|i| i.len() == 33 && i.starts_with('s')));
        assert!(
            ids.iter()
                .all(|i| i[1..].chars().all(|c| c.is_ascii_hexdigit()))
        );
    }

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

    /// What the store keeps of `m` at a write after `previous`, folded into `logs` as the
    /// store's transaction would.
    fn stored_write(
        m: &Managed,
        previous: Option<&super::super::LogMarks>,
        logs: &mut [Vec<u8>; super::super::LOGS],
    ) -> super::super::StoredWrite {
        let w = m.take_snapshot().encode_stored(previous);
        for (log, bytes) in logs.iter_mut().zip(&w.logs) {
            if !w.append {
                log.clear();
            }
            log.extend_from_slice(bytes);
        }
        w
    }

    fn join(m: &Managed, head: &[u8], logs: &[Vec<u8>; 3]) -> Result<Vec<u8>, String> {
        super::super::stored::join(
            head,
            logs.each_ref().map(Vec::as_slice),
            &m.keys,
            &m.info.vehicle_id,
            &m.limits,
        )
    }

    #[test]
    fn a_store_keeps_a_head_and_logs_that_grow_and_they_join_to_the_sessions_snapshot() {
        let mut m = driving(config());
        let mut t = 0.0;
        let feed = |m: &mut Managed, seconds: f64, t: &mut f64| {
            while *t < seconds - 1e-9 {
                m.push(tenth(*t)).expect("a good batch");
                *t += 0.1;
            }
        };
        feed(&mut m, 3.0, &mut t);
        let mut logs: [Vec<u8>; 3] = Default::default();
        let first = stored_write(&m, None, &mut logs);
        assert!(!first.append, "nothing to append to");
        assert_eq!(join(&m, &first.head, &logs), Ok(m.snapshot()));
        let mut marks = first.marks;
        let mut largest = 0;
        for second in 4..=60 {
            feed(&mut m, second as f64, &mut t);
            let w = stored_write(&m, Some(&marks), &mut logs);
            marks = w.marks;
            // the whole snapshot, to the byte, from a head and a second of new samples
            assert_eq!(join(&m, &w.head, &logs), Ok(m.snapshot()), "at {second} s");
            if w.append {
                // 100 gyro and 50 onboard samples of 16 bytes, and a record's count
                assert_eq!(w.logs[0].len(), 4 + 100 * 16, "at {second} s");
                assert_eq!(w.logs[1].len(), 4 + 50 * 16, "at {second} s");
                // once the history is whole, most of a snapshot is not sent again
                if second > 25 {
                    let whole = m.snapshot().len();
                    assert!(
                        w.bytes() < whole / 3,
                        "at {second} s: {} of {whole}",
                        w.bytes()
                    );
                }
            }
            largest = largest.max(logs[0].len());
        }
        // 20.3 s of history live: written anew before the log holds twice that
        assert!(largest <= 2 * 2030 * 16 + 4 * 60, "{largest} bytes");
        assert!(largest > 2030 * 16, "{largest} bytes: it was appended to");
        // a reset is another run: its logs are written anew
        m.reset(&SourceRegistry::new(Default::default()))
            .expect("reset");
        feed(&mut m, 62.0, &mut t);
        let w = stored_write(&m, Some(&marks), &mut logs);
        assert!(
            !w.append,
            "a reset's histories do not continue the last run's"
        );
        assert_eq!(join(&m, &w.head, &logs), Ok(m.snapshot()));
    }

    #[test]
    fn a_stored_log_changed_cut_or_stale_is_refused_and_a_head_alone_opens_nothing() {
        let mut m = driving(config());
        for k in 0..30 {
            m.push(tenth(0.1 * k as f64)).expect("a good batch");
        }
        let mut logs: [Vec<u8>; 3] = Default::default();
        let first = stored_write(&m, None, &mut logs);
        let stale = logs.clone();
        for k in 30..40 {
            m.push(tenth(0.1 * k as f64)).expect("a good batch");
        }
        let w = stored_write(&m, Some(&first.marks), &mut logs);
        assert!(w.append);
        join(&m, &w.head, &logs).expect("as written");
        let mut changed = logs.clone();
        changed[1][100] ^= 1;
        let e = join(&m, &w.head, &changed).expect_err("a changed sample");
        assert!(e.contains("log onboard: not the log"), "{e}");
        let mut cut = logs.clone();
        cut[0].truncate(cut[0].len() - 16);
        let e = join(&m, &w.head, &cut).expect_err("cut short");
        assert!(e.contains("log gyro: a record cut short"), "{e}");
        let e = join(&m, &w.head, &stale).expect_err("the write before's logs");
        assert!(e.contains("not the log"), "{e}");
        let e = join(&m, &w.head, &Default::default()).expect_err("no logs");
        assert!(e.contains("not the log"), "{e}");
        // the head is signed as every snapshot is
        let mut head = w.head.clone();
        let at = head.len() - 20;
        head[at] = if head[at] == b'1' { b'2' } else { b'1' };
        assert!(join(&m, &head, &logs).is_err(), "a changed head");
        // and is not a snapshot a client may open from
        let e = m.restore(&w.head).expect_err("a head alone");
        assert!(e.to_string().contains("session store's head"), "{e}");
    }

    #[test]
    fn the_journal_of_a_car_that_aligns_before_its_first_fix_is_a_log_that_grows_too() {
        let mut m = driving(config());
        let no_fix = |t0: f64| -> Vec<(usize, Sample)> {
            tenth(t0)
                .into_iter()
                .map(|(_, s)| s)
                .filter(|s| !matches!(s, Sample::Gnss(_)))
                .enumerate()
                .collect()
        };
        let mut logs: [Vec<u8>; 3] = Default::default();
        let mut marks = None;
        let mut last = None;
        for k in 0..80 {
            m.push(no_fix(0.1 * k as f64)).expect("a good batch");
            if k % 10 == 9 {
                let w = stored_write(&m, marks.as_ref(), &mut logs);
                assert_eq!(join(&m, &w.head, &logs), Ok(m.snapshot()), "at batch {k}");
                marks = Some(w.marks);
                last = Some(w);
            }
        }
        assert!(
            m.session.aligning_since().is_some(),
            "it aligns in a frame of its own"
        );
        // its journal, signed, is refused without the frame it belongs to
        let mut n = driving(config());
        n.keys = m.keys.clone();
        n.restore(&resigned(&m, |_| {})).expect("as taken");
        let mut n = driving(config());
        n.keys = m.keys.clone();
        let e = n
            .restore(&resigned(&m, |b| {
                b["session"]["provisional"] = serde_json::Value::Null
            }))
            .expect_err("a journal without its frame");
        assert!(e.to_string().contains("a journal outside a frame"), "{e}");
        let last = last.expect("written");
        assert!(last.append, "a second of the journal appended");
        assert!(
            !last.logs[2].is_empty() && 4 * last.logs[2].len() < logs[2].len(),
            "a second's {} bytes of the journal's {}",
            last.logs[2].len(),
            logs[2].len()
        );
        // the first fix ends the journal: the logs are written anew
        m.push(tenth(8.0)).expect("a fix");
        let w = stored_write(&m, marks.as_ref(), &mut logs);
        assert_eq!(join(&m, &w.head, &logs), Ok(m.snapshot()));
        if m.session.aligning_since().is_none() {
            assert!(!w.append && logs[2].is_empty(), "no journal kept any more");
        }
    }
}
