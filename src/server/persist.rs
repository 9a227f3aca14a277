//! What the transports do with the session store (`store.rs`), in one place for gRPC and
//! REST: an open of a vehicle this replica does not hold loads its stored snapshot and
//! calibration; a session that took samples is written every `snapshot_every_s`, in the
//! background, and its answers say what the store holds (`stored_t`); a close forgets
//! the snapshot and keeps the calibration; a drain writes every session once more.
//! Without a store every call here does nothing, and the server works from memory.
//!
//! Each open claims the vehicle in the store for its session (`store.rs`). A session
//! whose write is refused because a newer session of its vehicle owns the store's keys
//! has moved: it is closed here (the store keeps the new session's state), and its
//! stream ends `UNAVAILABLE`, so that a vehicle still connected here reconnects to the
//! state that goes on.
//!
//! The periodic writes go through one writer task: a batch says its session is due, and
//! the writer gathers what fell due over a tenth of the period (at most 100 ms), takes
//! and encodes those sessions' snapshots in one trip to the blocking pool, and sends them
//! in one pipeline. A write of its own per session cost the replica a task, a trip to
//! the blocking pool, a hop through the connection's driver and a reply each: for 200
//! vehicles 800 wakeups a second, against some 30 now.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use crate::session::{
    ManagerError, OpenSpec, SessionInfo, SessionManager, StoredWrite, VehicleCalibration,
};

use super::store::{Cadence, Put, Store};

/// The store and when each session was written to it.
#[derive(Debug, Clone)]
pub struct Persist {
    manager: Arc<SessionManager>,
    store: Option<Store>,
    cadence: Arc<Cadence>,
    /// To the writer: sessions whose periodic write is due.
    due: Option<mpsc::UnboundedSender<String>>,
    /// Sessions closed here because a newer session of their vehicle owns it, and when.
    /// Sessions closed here as moved: when, and their vehicle.
    moved: Arc<Mutex<HashMap<String, (Instant, String)>>>,
}

/// What a moved session's stream or request is told.
pub const MOVED: &str = "the session moved: its vehicle opened a newer session (here or on \
                         another replica), which holds the state; open the session again \
                         and resend the samples after its acknowledged_t";

/// How long a moved session's id is remembered, to tell its stream why it ended.
const MOVED_KEEP: Duration = Duration::from_secs(600);

impl Persist {
    /// Sessions of `manager` written to `store` (none: nothing is) every `every`. With a
    /// store, starts the writer on the current Tokio runtime; it ends with the last clone.
    pub fn new(manager: Arc<SessionManager>, store: Option<Store>, every: Duration) -> Persist {
        let cadence = Arc::new(Cadence::new(every));
        let moved = Arc::new(Mutex::new(HashMap::new()));
        let due = store.as_ref().map(|store| {
            let (tx, rx) = mpsc::unbounded_channel();
            let gather = (every / 10).min(Duration::from_millis(100));
            let p = Persist {
                manager: manager.clone(),
                store: Some(store.clone()),
                cadence: cadence.clone(),
                due: None,
                moved: moved.clone(),
            };
            tokio::spawn(writer(p, rx, gather));
            tx
        });
        Persist {
            manager,
            store,
            cadence,
            due,
            moved,
        }
    }

    /// Is there a store?
    pub fn enabled(&self) -> bool {
        self.store.is_some()
    }

    /// Opens a session as [`SessionManager::open_as`] does; a vehicle without a live
    /// session here continues from its stored snapshot (a replica that died or drained
    /// wrote it), and starts from its stored calibration. A stored snapshot that does
    /// not load here (another key, another configuration) is set aside with a warning.
    pub async fn open(
        &self,
        mut spec: OpenSpec,
        owner: Option<(String, usize)>,
    ) -> Result<SessionInfo, ManagerError> {
        // an id no session may have is asked of no store
        crate::session::check_vehicle_id(&spec.vehicle_id)?;
        // a resumed open waits on its busy session, and a restore decodes a snapshot:
        // neither on an async worker
        let open_as = |spec: OpenSpec, owner: Option<(String, usize)>| {
            super::blocking(&self.manager, move |m| m.open_as(spec, owner))
        };
        let Some(store) = &self.store else {
            return open_as(spec, owner).await;
        };
        let (vehicle, fresh) = (spec.vehicle_id.clone(), spec.fresh);
        if !spec.fresh_calibration {
            self.load_calibration(&vehicle).await;
        }
        let mut loaded = false;
        if !spec.fresh && spec.snapshot.is_empty() {
            self.give_way(store, &vehicle).await;
        }
        if !spec.fresh && spec.snapshot.is_empty() && !self.manager.is_live(&vehicle) {
            match store.snapshot(&vehicle).await {
                Ok(Some(stored)) => {
                    let logs = stored.logs.each_ref().map(Vec::as_slice);
                    match self.manager.join_stored(&vehicle, &stored.head, logs) {
                        Ok(bytes) => {
                            spec.snapshot = bytes;
                            loaded = true;
                        }
                        // the vehicle starts anew rather than not at all
                        Err(reason) => {
                            super::metrics::store_load("unusable");
                            tracing::warn!(
                                "{vehicle}: its stored snapshot does not load here ({reason}): \
                                 opening anew"
                            );
                        }
                    }
                }
                Ok(None) => super::metrics::store_load("none"),
                // the vehicle starts anew rather than not at all
                Err(e) => {
                    super::metrics::store_load("failed");
                    tracing::warn!("{vehicle}: {e}: opening without its snapshot");
                }
            }
        }
        let retry = loaded.then(|| OpenSpec {
            snapshot: Vec::new(),
            ..spec.clone()
        });
        let opened = match (open_as(spec, owner.clone()).await, retry) {
            (Err(ManagerError::Invalid { field, reason }), Some(spec)) if field == "snapshot" => {
                tracing::warn!(
                    "{vehicle}: its stored snapshot does not load here ({reason}): opening anew"
                );
                super::metrics::store_load("unusable");
                open_as(spec, owner).await
            }
            (out, retry) => {
                if retry.is_some() && out.is_ok() {
                    super::metrics::store_load("loaded");
                }
                out
            }
        }?;
        // the vehicle is here now: an older session of it elsewhere writes no more. If
        // the claim fails, this session's first write claims the vehicle where no one
        // owns it, and is refused where an older session still does: it then ends, and
        // the vehicle opens again
        if let Err(e) = store.claim(&vehicle, &opened.session_id).await {
            tracing::warn!("{vehicle}: {e}: its session not claimed in the store");
        }
        // a vehicle that opened anew on purpose is stored anew before it is answered:
        // until this session's first batch the store would hold the state it replaced,
        // for a replica that takes over now to load
        if fresh {
            self.flush(&opened.session_id).await;
        }
        Ok(opened)
    }

    /// A session of `vehicle` held here that the store says is not its owner is older
    /// than the vehicle's state: the vehicle went on on another replica since (a
    /// scale-out, then back). It is closed as moved, and the open continues from the
    /// store instead of resuming it.
    async fn give_way(&self, store: &Store, vehicle: &str) {
        let Some(here) = self.manager.live_session(vehicle) else {
            return;
        };
        match store.owner(vehicle).await {
            Ok(Some(owner)) if owner != here => self.has_moved(&here),
            Ok(_) => {}
            // resumed as without a store
            Err(e) => tracing::warn!("{vehicle}: {e}: its owner not read"),
        }
    }

    /// Was session `id` closed here because a newer session of its vehicle owns it?
    pub fn moved(&self, id: &str) -> bool {
        self.lock_moved().contains_key(id)
    }

    /// The vehicle of session `id`, if it was closed here as moved (a caller's right to
    /// be told so is checked on it).
    pub fn moved_vehicle(&self, id: &str) -> Option<String> {
        self.lock_moved().get(id).map(|(_, v)| v.clone())
    }

    fn lock_moved(&self) -> std::sync::MutexGuard<'_, HashMap<String, (Instant, String)>> {
        self.moved.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A write of session `id` was refused: a newer session of its vehicle owns the
    /// store's keys. The session is closed here, keeping what it learned of the vehicle.
    fn has_moved(&self, id: &str) {
        self.cadence.forget(id);
        let vehicle = self.manager.vehicle_of(id).unwrap_or_default();
        self.lock_moved()
            .insert(id.to_string(), (Instant::now(), vehicle));
        if let Ok(info) = self.manager.close(id) {
            tracing::info!(
                "{}: session {} moved to a newer session of the vehicle: closed here",
                info.vehicle_id,
                info.session_id
            );
        }
    }

    /// Keeps here the vehicle's calibration from the store (another replica's sessions
    /// learned it) where this server keeps none: before an open, and before it is read.
    pub async fn load_calibration(&self, vehicle: &str) {
        let Some(store) = &self.store else { return };
        // an id no session may have is looked up nowhere
        if crate::session::check_vehicle_id(vehicle).is_err()
            || self.manager.kept_calibration(vehicle).is_some()
        {
            return;
        }
        match store.calibration(vehicle).await {
            Ok(Some(json)) => match serde_json::from_slice::<VehicleCalibration>(&json) {
                Ok(c) => self.manager.remember_calibration(vehicle, c),
                Err(e) => tracing::warn!("{vehicle}: stored calibration unreadable: {e}"),
            },
            Ok(None) => {}
            Err(e) => tracing::warn!("{vehicle}: {e}"),
        }
    }

    /// After a batch of session `id`: has the writer write it when its write is due;
    /// the newest sample time the store holds of it.
    pub fn after_push(&self, id: &str) -> Option<f64> {
        let due = self.due.as_ref()?;
        if self.cadence.begin(id, Instant::now()) && due.send(id.to_string()).is_err() {
            // no writer (the runtime is ending): nothing will write it
            self.cadence.end(id, None);
        }
        self.cadence.stored_t(id)
    }

    /// Writes session `id` now (a drain, a reset, a fresh open), waiting for a write under
    /// way to end first.
    pub async fn flush(&self, id: &str) {
        let Some(store) = &self.store else { return };
        let started = Instant::now();
        // a periodic write under way holds an older state: let it end, then write again.
        // It may wait behind the writer's round trip before its own, each up to the
        // store's timeout, and the gathering
        let limit = 2 * store.timeout() + Duration::from_secs(1);
        while !self.cadence.begin_now(id) {
            if started.elapsed() > limit {
                tracing::warn!("{id}: a write under way did not end in {limit:?}: not written now");
                return;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let marks = self.cadence.marks(id);
        let read = id.to_string();
        let taken = super::unblocked(&self.manager, id, move |m| {
            m.with(&read, |m| (m.info(), m.take_snapshot()))
        });
        match taken.await {
            Ok((info, taken)) => {
                let w = taken.encode_stored(marks.as_ref());
                let writes = [(id.to_string(), info, w)];
                let outcome = write_all(store, &writes).await;
                let [(id, info, w)] = writes;
                self.settle(
                    &id,
                    &info,
                    &w,
                    outcome.first().copied().unwrap_or(Outcome::Unknown),
                );
            }
            Err(_) => self.cadence.end(id, None),
        }
    }

    /// What the store's answer to a write of session `id` leaves.
    fn settle(&self, id: &str, info: &SessionInfo, w: &StoredWrite, outcome: Outcome) {
        match outcome {
            Outcome::Done(Put::Stored) => {
                self.cadence.end(id, Some((info.acknowledged_t, w.marks)))
            }
            Outcome::Done(Put::Moved) => self.has_moved(id),
            Outcome::Done(Put::Diverged) | Outcome::Refused => self.cadence.refused(id),
            // an append that arrived or not is told apart by the logs' lengths; a
            // replacement's may happen to equal the logs it replaced
            Outcome::Unknown if w.append => self.cadence.unknown(id, w.marks),
            Outcome::Unknown => self.cadence.end(id, None),
        }
    }

    /// Writes every live session not written since `since` (a drain: the sessions
    /// without a stream, and streams that did not write their own).
    pub async fn flush_all(&self, since: Instant) {
        if self.store.is_none() {
            return;
        }
        let ids: Vec<String> = self
            .manager
            .list()
            .into_iter()
            .map(|i| i.session_id)
            .filter(|id| self.cadence.written_at(id).is_none_or(|at| at < since))
            .collect();
        // a few at a time: each is a snapshot taken under its session's lock
        for chunk in ids.chunks(16) {
            let mut writes = tokio::task::JoinSet::new();
            for id in chunk {
                let (p, id) = (self.clone(), id.clone());
                writes.spawn(async move { p.flush(&id).await });
            }
            while writes.join_next().await.is_some() {}
        }
    }

    /// A session was closed by its client: the store forgets its snapshot (its next
    /// session starts anew) and keeps what the vehicle's sessions learned.
    pub async fn closed(&self, info: &SessionInfo) {
        let Some(store) = &self.store else {
            self.cadence.forget(&info.session_id);
            return;
        };
        // no write begins now; one under way would put the snapshot back after the delete
        let started = Instant::now();
        while self.cadence.close(&info.session_id) && started.elapsed() < Duration::from_secs(2) {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        self.cadence.forget(&info.session_id);
        let vehicle = &info.vehicle_id;
        // a newer session of the vehicle owns what the store has: its snapshot stays, and
        // so does the calibration, which that session learned further and writes itself
        match store.remove_snapshot(vehicle, &info.session_id).await {
            Ok(Put::Moved) => return,
            // a forget checks no logs
            Ok(Put::Stored | Put::Diverged) => {}
            Err(e) => tracing::warn!("{vehicle}: {e}"),
        }
        if let Some(c) = self.manager.kept_calibration(vehicle)
            && let Ok(json) = serde_json::to_vec(&c)
            && let Err(e) = store.put_calibration(vehicle, &json).await
        {
            tracing::warn!("{vehicle}: {e}");
        }
    }

    /// Forgets the sessions that ended here without a close (evicted, replaced), and
    /// moved sessions after [`MOVED_KEEP`].
    pub fn prune(&self) {
        if self.store.is_some() {
            self.cadence.retain(&self.manager.live_ids());
            self.lock_moved()
                .retain(|_, (at, _)| at.elapsed() < MOVED_KEEP);
        }
    }
}

/// The writer: writes the sessions `due` names, those that fell due together in one
/// pipeline, until every sender is gone.
async fn writer(p: Persist, mut due: mpsc::UnboundedReceiver<String>, gather: Duration) {
    let Some(store) = p.store.clone() else { return };
    let mut ids = Vec::new();
    loop {
        if due.recv_many(&mut ids, usize::MAX).await == 0 {
            return;
        }
        // the sessions falling due over the next moment go along
        tokio::time::sleep(gather).await;
        while let Ok(id) = due.try_recv() {
            ids.push(id);
        }
        let batch = std::mem::take(&mut ids);
        // each state taken under its session's lock, if the session is not busy (the
        // others' writes do not wait on it: it is written at its next batch); encoded and
        // signed off the async workers
        let (m, c, ids_taken) = (p.manager.clone(), p.cadence.clone(), batch.clone());
        let taken = tokio::task::spawn_blocking(move || {
            ids_taken
                .into_iter()
                .map(|id| {
                    let marks = c.marks(&id);
                    let w = match m.try_with(&id, |m| (m.info(), m.take_snapshot())) {
                        Ok(Some((info, taken))) => {
                            Taken::Now(info, Box::new(taken.encode_stored(marks.as_ref())))
                        }
                        Ok(None) => Taken::Busy,
                        Err(_) => Taken::Closed,
                    };
                    (id, w)
                })
                .collect::<Vec<_>>()
        })
        .await;
        let Ok(taken) = taken else {
            tracing::error!("taking {} sessions' snapshots failed", batch.len());
            for id in &batch {
                p.cadence.end(id, None);
            }
            continue;
        };
        let mut writes = Vec::with_capacity(taken.len());
        for (id, w) in taken {
            match w {
                Taken::Now(info, w) => writes.push((id, info, *w)),
                Taken::Busy => p.cadence.skip(&id),
                Taken::Closed => p.cadence.end(&id, None),
            }
        }
        let outcomes = write_all(&store, &writes).await;
        for ((id, info, w), outcome) in writes.iter().zip(outcomes) {
            p.settle(id, info, w, outcome);
        }
    }
}

/// What the writer took of a session that fell due.
enum Taken {
    /// Its state, encoded against what the store's logs hold.
    Now(SessionInfo, Box<StoredWrite>),
    /// Busy with a batch: skipped this time.
    Busy,
    /// Closed meanwhile.
    Closed,
}

/// What became of one write of a round trip.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Outcome {
    /// The store's answer.
    Done(Put),
    /// The store answered with an error (warned of): nothing of the write is known to
    /// be there, and the next write replaces the logs.
    Refused,
    /// The round trip failed or timed out (warned of): the write may have reached the
    /// store, and most likely did (a timed-out write still runs once Redis gets to it).
    Unknown,
}

/// Writes several sessions' snapshots in one round trip; what became of each.
async fn write_all(store: &Store, writes: &[(String, SessionInfo, StoredWrite)]) -> Vec<Outcome> {
    if writes.is_empty() {
        return Vec::new();
    }
    let started = Instant::now();
    let batch: Vec<(&str, &str, &StoredWrite)> = writes
        .iter()
        .map(|(_, info, w)| (info.vehicle_id.as_str(), info.session_id.as_str(), w))
        .collect();
    let outcomes = store.put_snapshots(&batch).await;
    let took = started.elapsed();
    let each: Vec<Outcome> = match outcomes {
        Ok(each) => each
            .into_iter()
            .zip(writes)
            .map(|(out, (_, info, _))| match out {
                Ok(put) => Outcome::Done(put),
                Err(e) => {
                    tracing::warn!("{}: {e}", info.vehicle_id);
                    Outcome::Refused
                }
            })
            .collect(),
        Err(e) => {
            tracing::warn!("{} sessions not known to be stored: {e}", writes.len());
            vec![Outcome::Unknown; writes.len()]
        }
    };
    for ((_, _, w), out) in writes.iter().zip(&each) {
        let out = match out {
            Outcome::Done(put) => Ok(*put),
            Outcome::Refused | Outcome::Unknown => Err(()),
        };
        super::metrics::store_write(w.bytes(), w.append, took, out);
    }
    each
}
