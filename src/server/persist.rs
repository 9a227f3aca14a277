//! What the transports do with the session store (`store.rs`), in one place for gRPC and
//! REST: an open of a vehicle this replica does not hold loads its stored snapshot and
//! calibration; a session that took samples is written every `snapshot_every_s`, in the
//! background, and its answers say what the store holds (`stored_t`); a close forgets
//! the snapshot and keeps the calibration; a drain writes every session once more.
//! Without a store every call here does nothing, and the server works from memory.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::session::{
    ManagerError, OpenSpec, SessionInfo, SessionManager, StoredWrite, VehicleCalibration,
};

use super::store::{Cadence, Store};

/// The store and when each session was written to it.
#[derive(Debug, Clone)]
pub struct Persist {
    manager: Arc<SessionManager>,
    store: Option<Store>,
    cadence: Arc<Cadence>,
}

impl Persist {
    /// Sessions of `manager` written to `store` (none: nothing is) every `every`.
    pub fn new(manager: Arc<SessionManager>, store: Option<Store>, every: Duration) -> Persist {
        Persist {
            manager,
            store,
            cadence: Arc::new(Cadence::new(every)),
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
        let Some(store) = &self.store else {
            return self.manager.open_as(spec, owner);
        };
        let vehicle = spec.vehicle_id.clone();
        if !spec.fresh_calibration {
            self.load_calibration(&vehicle).await;
        }
        let mut loaded = false;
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
        match (self.manager.open_as(spec, owner.clone()), retry) {
            (Err(ManagerError::Invalid { field, reason }), Some(spec)) if field == "snapshot" => {
                tracing::warn!(
                    "{vehicle}: its stored snapshot does not load here ({reason}): opening anew"
                );
                super::metrics::store_load("unusable");
                self.manager.open_as(spec, owner)
            }
            (out, retry) => {
                if retry.is_some() && out.is_ok() {
                    super::metrics::store_load("loaded");
                }
                out
            }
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

    /// After a batch of session `id`: writes it in the background when its write is
    /// due; the newest sample time the store holds of it.
    pub fn after_push(&self, id: &str) -> Option<f64> {
        let store = self.store.as_ref()?;
        if self.cadence.begin(id, Instant::now()) {
            // the state under the session's lock; encoded and signed off the async workers
            match self.manager.with(id, |m| (m.info(), m.take_snapshot())) {
                Ok((info, taken)) => {
                    let (store, cadence, id) =
                        (store.clone(), self.cadence.clone(), id.to_string());
                    let marks = cadence.marks(&id);
                    tokio::spawn(async move {
                        let encoded = tokio::task::spawn_blocking(move || {
                            taken.encode_stored(marks.as_ref())
                        })
                        .await;
                        let done = match encoded {
                            Ok(w) => write(&store, &info, &w)
                                .await
                                .then_some((info.acknowledged_t, w.marks)),
                            Err(_) => None,
                        };
                        cadence.end(&id, done);
                    });
                }
                Err(_) => self.cadence.end(id, None),
            }
        }
        self.cadence.stored_t(id)
    }

    /// Writes session `id` now (a drain), waiting for a write under way to end first.
    pub async fn flush(&self, id: &str) {
        let Some(store) = &self.store else { return };
        let started = Instant::now();
        // a periodic write under way holds an older state: let it end, then write again
        while !self.cadence.begin_now(id) {
            if started.elapsed() > Duration::from_secs(2) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let marks = self.cadence.marks(id);
        let done = match self.manager.with(id, |m| (m.info(), m.take_snapshot())) {
            Ok((info, taken)) => {
                let w = taken.encode_stored(marks.as_ref());
                write(store, &info, &w)
                    .await
                    .then_some((info.acknowledged_t, w.marks))
            }
            Err(_) => None,
        };
        self.cadence.end(id, done);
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
        if let Err(e) = store.remove_snapshot(vehicle).await {
            tracing::warn!("{vehicle}: {e}");
        }
        if let Some(c) = self.manager.kept_calibration(vehicle)
            && let Ok(json) = serde_json::to_vec(&c)
            && let Err(e) = store.put_calibration(vehicle, &json).await
        {
            tracing::warn!("{vehicle}: {e}");
        }
    }

    /// Forgets the sessions that ended here without a close (evicted, replaced).
    pub fn prune(&self) {
        if self.store.is_some() {
            self.cadence.retain(&self.manager.live_ids());
        }
    }
}

/// Writes one snapshot; whether it was stored.
async fn write(store: &Store, info: &SessionInfo, w: &StoredWrite) -> bool {
    let started = Instant::now();
    let out = store.put_snapshot(&info.vehicle_id, w).await;
    super::metrics::store_write(w.bytes(), w.append, started.elapsed(), out.is_ok());
    match out {
        Ok(()) => true,
        Err(e) => {
            tracing::warn!("{}: {e}", info.vehicle_id);
            false
        }
    }
}
