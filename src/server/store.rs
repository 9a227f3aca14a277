//! The session store: Redis, where replicas keep each vehicle's latest snapshot and its
//! learned calibration, so that a vehicle whose replica died or drained continues on
//! another one. The snapshots are the servers' own signed bytes (`session/snapshot.rs`):
//! the store holds them and checks nothing; the replica that loads one checks it.
//!
//! A snapshot is kept as a head and two logs that each write appends to
//! (`session/stored.rs`): `driftless:{VEHICLE}:snapshot` and
//! `driftless:{VEHICLE}:log:gyro`, `...:log:onboard`, `...:log:journal`, written
//! together by one script (the writes due together go in one pipeline). Keys carry the
//! vehicle id in a hash tag, so that a vehicle's keys share a slot of a Redis Cluster. A
//! snapshot lives as long as an idle session would (`idle_timeout_s`); a calibration
//! lives until Redis evicts it.
//!
//! One session owns a vehicle's keys: the newest open of the vehicle, on whichever
//! replica, claims `driftless:{VEHICLE}:owner` with its session id, and a write or a
//! forget by any other session is refused. A replica that still holds the vehicle's
//! older session (its last batches, a connection the vehicle left without a close)
//! would otherwise write its older state over the new session's, and append to logs
//! that the new session wrote anew: the next load would find neither whole.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use redis::{AsyncCommands, Value};

use crate::session::{LOG_NAMES, LOGS, LogMarks, StoredWrite};
use redis::aio::{ConnectionManager, ConnectionManagerConfig};

/// A store that did not answer, or answered wrong.
#[derive(Debug, thiserror::Error)]
#[error("session store: {0}")]
pub struct StoreError(String);

impl From<redis::RedisError> for StoreError {
    fn from(e: redis::RedisError) -> Self {
        StoreError(e.to_string())
    }
}

/// What the store keeps of a vehicle's snapshot.
#[derive(Debug, Clone)]
pub struct Stored {
    /// The signed head.
    pub head: Vec<u8>,
    /// Its logs, in [`LOG_NAMES`]' order.
    pub logs: [Vec<u8>; LOGS],
}

/// The Redis session store.
#[derive(Clone)]
pub struct Store {
    con: ConnectionManager,
    /// A stored snapshot's lifetime.
    ttl: Duration,
    /// How long a command may take.
    timeout: Duration,
    /// The SHA-1 by which Redis knows [`PUT`].
    put_sha: String,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store").field("ttl", &self.ttl).finish()
    }
}

fn snapshot_key(vehicle: &str) -> String {
    format!("driftless:{{{vehicle}}}:snapshot")
}

fn log_key(vehicle: &str, log: &str) -> String {
    format!("driftless:{{{vehicle}}}:log:{log}")
}

fn owner_key(vehicle: &str) -> String {
    format!("driftless:{{{vehicle}}}:owner")
}

/// The keys of a vehicle's snapshot, its owner last: head, logs, owner.
fn snapshot_keys(vehicle: &str) -> Vec<String> {
    let mut keys = vec![snapshot_key(vehicle)];
    keys.extend(LOG_NAMES.iter().map(|name| log_key(vehicle, name)));
    keys.push(owner_key(vehicle));
    keys
}

/// One session's write of its vehicle's keys, done only if the session owns them (or
/// no one does). KEYS: [`snapshot_keys`]. ARGV: the session id, the lifetime (ms), `1`
/// to append to the logs (else they are replaced), the head, each log's bytes, then
/// each log's length that an append expects. Answers 1 when written, 0 when another
/// session owns the vehicle, 2 when a log to append to is not of the length expected
/// (nothing written in either case).
const PUT: &str = r"
local owner = redis.call('GET', KEYS[#KEYS])
if owner and owner ~= ARGV[1] then return 0 end
if ARGV[3] == '1' then
  for i = 2, #KEYS - 1 do
    if redis.call('STRLEN', KEYS[i]) ~= tonumber(ARGV[#KEYS + 1 + i]) then return 2 end
  end
end
local ms = ARGV[2]
redis.call('SET', KEYS[1], ARGV[4], 'PX', ms)
for i = 2, #KEYS - 1 do
  local bytes = ARGV[3 + i]
  if ARGV[3] == '1' then
    if #bytes > 0 then redis.call('APPEND', KEYS[i], bytes) end
    redis.call('PEXPIRE', KEYS[i], ms)
  else
    redis.call('SET', KEYS[i], bytes, 'PX', ms)
  end
end
redis.call('SET', KEYS[#KEYS], ARGV[1], 'PX', ms)
return 1
";

/// A session's forget of its vehicle's snapshot, done only if the session owns it (or
/// no one does). KEYS: [`snapshot_keys`]. ARGV: the session id, the lifetime (ms).
/// Answers 1 when forgotten, 0 when another session owns the vehicle. The owner is not
/// deleted but left to a closed mark for a snapshot's lifetime: a write of the closed
/// session (or of an older one on another replica) still under way would otherwise
/// find no owner, and put the forgotten state back. The vehicle's next open claims
/// the keys over it.
const FORGET: &str = r"
local owner = redis.call('GET', KEYS[#KEYS])
if owner and owner ~= ARGV[1] then return 0 end
redis.call('DEL', unpack(KEYS, 1, #KEYS - 1))
redis.call('SET', KEYS[#KEYS], 'closed:' .. ARGV[1], 'PX', ARGV[2])
return 1
";

/// What became of one session's write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Put {
    /// Stored.
    Stored,
    /// Not written: a newer session of the vehicle (on this replica or another) owns
    /// its keys.
    Moved,
    /// Not written: the logs are not what the session's last write left (it expired,
    /// or a write of unknown outcome did not reach the store); the next write replaces
    /// them.
    Diverged,
}

/// A script's answer: 1 done, 0 refused because another session owns the vehicle, 2
/// refused because the logs are not where the write expected them.
fn owned(answer: &Value) -> Result<Put, StoreError> {
    match answer {
        Value::Int(1) => Ok(Put::Stored),
        Value::Int(0) => Ok(Put::Moved),
        Value::Int(2) => Ok(Put::Diverged),
        Value::ServerError(e) => Err(StoreError(e.to_string())),
        other => Err(StoreError(format!(
            "unexpected answer to a write: {other:?}"
        ))),
    }
}

fn calibration_key(vehicle: &str) -> String {
    format!("driftless:{{{vehicle}}}:calibration")
}

impl Store {
    /// Connects to `url` (`redis://HOST:PORT/DB`, `rediss://` for TLS); commands that
    /// take longer than `timeout` fail (a session goes on without its write), and the
    /// connection is made again in the background when it breaks.
    pub async fn connect(url: &str, ttl: Duration, timeout: Duration) -> Result<Store, StoreError> {
        let client = redis::Client::open(url).map_err(|e| StoreError(format!("store_url: {e}")))?;
        let config = ConnectionManagerConfig::new()
            .set_response_timeout(Some(timeout))
            .set_connection_timeout(Some(timeout))
            .set_min_delay(Duration::from_millis(50))
            .set_max_delay(Duration::from_secs(2));
        let mut con = client.get_connection_manager_with_config(config).await?;
        let put_sha: String = redis::cmd("SCRIPT")
            .arg("LOAD")
            .arg(PUT)
            .query_async(&mut con)
            .await?;
        Ok(Store {
            con,
            ttl,
            timeout,
            put_sha,
        })
    }

    /// How long a command may take before it fails.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// Stores writes of vehicles' snapshots, each over the vehicle's previous one (the
    /// head, and its logs appended to or replaced), in one round trip: each write one
    /// script run by the session it names (a vehicle's keys share a Cluster slot,
    /// several vehicles' need not), and each one's outcome, in `writes`' order. The
    /// error is the round trip's own: then none of them is known to be stored.
    pub async fn put_snapshots(
        &self,
        writes: &[(&str, &str, &StoredWrite)],
    ) -> Result<Vec<Result<Put, StoreError>>, StoreError> {
        if writes.is_empty() {
            return Ok(Vec::new());
        }
        let mut con = self.con.clone();
        let ms = self.ttl_ms();
        let mut pipe = redis::pipe();
        // each script answers for its vehicle; one vehicle's error is not the others'
        pipe.ignore_errors();
        // a Redis that restarted since the connect knows no script: once per round trip,
        // rather than the script's text in every write
        pipe.cmd("SCRIPT").arg("LOAD").arg(PUT).ignore();
        for (vehicle, session, w) in writes {
            let keys = snapshot_keys(vehicle);
            let cmd = pipe
                .cmd("EVALSHA")
                .arg(&self.put_sha)
                .arg(keys.len())
                .arg(&keys)
                .arg(session)
                .arg(ms)
                .arg(if w.append { "1" } else { "0" })
                .arg(&w.head);
            for bytes in &w.logs {
                cmd.arg(bytes);
            }
            for len in w.appends_to {
                cmd.arg(len);
            }
        }
        let answers: Vec<Value> = pipe.query_async(&mut con).await?;
        if answers.len() != writes.len() {
            return Err(StoreError(format!(
                "{} answers to {} writes",
                answers.len(),
                writes.len()
            )));
        }
        Ok(answers.iter().map(owned).collect())
    }

    /// Makes `session` the owner of `vehicle`'s keys (the newest open of a vehicle owns
    /// them): from now on the vehicle's other sessions neither write nor forget them.
    pub async fn claim(&self, vehicle: &str, session: &str) -> Result<(), StoreError> {
        let mut con = self.con.clone();
        let () = redis::cmd("SET")
            .arg(owner_key(vehicle))
            .arg(session)
            .arg("PX")
            .arg(self.ttl_ms())
            .query_async(&mut con)
            .await?;
        Ok(())
    }

    /// The session that owns `vehicle`'s keys, if one does.
    pub async fn owner(&self, vehicle: &str) -> Result<Option<String>, StoreError> {
        let mut con = self.con.clone();
        Ok(con.get(owner_key(vehicle)).await?)
    }

    fn ttl_ms(&self) -> u64 {
        u64::try_from(self.ttl.as_millis())
            .unwrap_or(u64::MAX)
            .max(1)
    }

    /// A vehicle's latest snapshot, if the store has one: its head and its logs (empty
    /// where the store has none), read in one transaction: a replica that still writes
    /// the vehicle (its last batches, a drain) cannot put its next write between the
    /// head and the logs, whose chains would then not match and the snapshot be lost.
    pub async fn snapshot(&self, vehicle: &str) -> Result<Option<Stored>, StoreError> {
        let mut con = self.con.clone();
        let mut pipe = redis::pipe();
        pipe.atomic();
        pipe.get(snapshot_key(vehicle));
        for name in LOG_NAMES {
            pipe.get(log_key(vehicle, name));
        }
        let [head, logs @ ..]: [Option<Vec<u8>>; 1 + LOGS] = pipe.query_async(&mut con).await?;
        Ok(head.map(|head| Stored {
            head,
            logs: logs.map(Option::unwrap_or_default),
        }))
    }

    /// Forgets a vehicle's snapshot: `session` was closed, and the vehicle's next
    /// session starts anew. Nothing is forgotten if another session owns the vehicle
    /// (a newer open of it holds the state): [`Put::Moved`].
    pub async fn remove_snapshot(&self, vehicle: &str, session: &str) -> Result<Put, StoreError> {
        let mut con = self.con.clone();
        let keys = snapshot_keys(vehicle);
        let answer: Value = redis::cmd("EVAL")
            .arg(FORGET)
            .arg(keys.len())
            .arg(&keys)
            .arg(session)
            .arg(self.ttl_ms())
            .query_async(&mut con)
            .await?;
        owned(&answer)
    }

    /// Stores a vehicle's calibration (JSON).
    pub async fn put_calibration(&self, vehicle: &str, json: &[u8]) -> Result<(), StoreError> {
        let mut con = self.con.clone();
        let () = con.set(calibration_key(vehicle), json).await?;
        Ok(())
    }

    /// A vehicle's stored calibration (JSON), if any.
    pub async fn calibration(&self, vehicle: &str) -> Result<Option<Vec<u8>>, StoreError> {
        let mut con = self.con.clone();
        Ok(con.get(calibration_key(vehicle)).await?)
    }
}

/// When each session was last written to the store, and what that write held: a session
/// is written at most every `every`, and only when it took samples since.
#[derive(Debug)]
pub struct Cadence {
    every: Duration,
    by_session: Mutex<HashMap<String, Written>>,
}

#[derive(Debug, Clone, Copy, Default)]
struct Written {
    /// Closed: no write begins any more (one under way may still end).
    closed: bool,
    /// When the last write began (`None`: never).
    at: Option<Instant>,
    /// The newest sample time in the last stored snapshot.
    stored_t: Option<f64>,
    /// A write is under way.
    busy: bool,
    /// What the store's logs hold after the last write, or would after one of unknown
    /// outcome (`None`: unknown, the next write replaces them).
    marks: Option<LogMarks>,
}

impl Cadence {
    /// Writes every `every`.
    pub fn new(every: Duration) -> Cadence {
        Cadence {
            every,
            by_session: Mutex::new(HashMap::new()),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Written>> {
        self.by_session.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Is a write of `session` due now (and none under way)? If so it is taken as begun.
    pub fn begin(&self, session: &str, now: Instant) -> bool {
        let mut all = self.lock();
        let w = all.entry(session.to_string()).or_default();
        let due =
            !w.closed && !w.busy && w.at.is_none_or(|at| now.duration_since(at) >= self.every);
        if due {
            w.busy = true;
            w.at = Some(now);
        }
        due
    }

    /// Begins a write of `session` now, due or not, unless one is under way.
    pub fn begin_now(&self, session: &str) -> bool {
        let mut all = self.lock();
        let w = all.entry(session.to_string()).or_default();
        if w.busy || w.closed {
            return false;
        }
        w.busy = true;
        w.at = Some(Instant::now());
        true
    }

    /// When the last write of `session` began.
    pub fn written_at(&self, session: &str) -> Option<Instant> {
        self.lock().get(session).and_then(|w| w.at)
    }

    /// A write begun by [`Cadence::begin`] ended: where it succeeded, the newest sample
    /// time it stored and what its logs hold; otherwise (refused) the next write
    /// replaces the logs.
    pub fn end(&self, session: &str, stored: Option<(Option<f64>, LogMarks)>) {
        if let Some(w) = self.lock().get_mut(session) {
            w.busy = false;
            w.marks = stored.map(|(_, m)| m);
            if let Some((t, _)) = stored {
                w.stored_t = t;
            }
        }
    }

    /// A write begun by [`Cadence::begin`] was refused, its logs not where the session
    /// left them: it is due again at once, to write them anew.
    pub fn refused(&self, session: &str) {
        if let Some(w) = self.lock().get_mut(session) {
            w.busy = false;
            w.marks = None;
            w.at = None;
        }
    }

    /// A write begun by [`Cadence::begin`] may or may not have reached the store (its
    /// round trip failed or timed out): the next write appends as if it had (a write
    /// still queued in Redis when its answer timed out runs all the same), and the
    /// store refuses that append where it had not ([`Put::Diverged`]). The stored time
    /// stays what is known to be stored.
    pub fn unknown(&self, session: &str, would_leave: LogMarks) {
        if let Some(w) = self.lock().get_mut(session) {
            w.busy = false;
            w.marks = Some(would_leave);
        }
    }

    /// A write begun by [`Cadence::begin`] did not take place (the session was busy): it
    /// is due again at once, and the store holds what it held.
    pub fn skip(&self, session: &str) {
        if let Some(w) = self.lock().get_mut(session) {
            w.busy = false;
            w.at = None;
        }
    }

    /// What the store's logs of `session` hold, as far as this server knows.
    pub fn marks(&self, session: &str) -> Option<LogMarks> {
        self.lock().get(session).and_then(|w| w.marks)
    }

    /// The newest sample time the store holds of `session`.
    pub fn stored_t(&self, session: &str) -> Option<f64> {
        self.lock().get(session).and_then(|w| w.stored_t)
    }

    /// Closes `session`: no write of it begins any more; whether one is still under way.
    pub fn close(&self, session: &str) -> bool {
        let mut all = self.lock();
        let w = all.entry(session.to_string()).or_default();
        w.closed = true;
        w.busy
    }

    /// Forgets every session but `live`.
    pub fn retain(&self, live: &std::collections::HashSet<String>) {
        self.lock().retain(|id, _| live.contains(id));
    }

    /// Forgets a session that ended here.
    pub fn forget(&self, session: &str) {
        self.lock().remove(session);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_session_is_written_once_per_period_and_never_twice_at_once() {
        let c = Cadence::new(Duration::from_secs(1));
        let t0 = Instant::now();
        assert!(c.begin("a", t0), "never written: due");
        assert!(!c.begin("a", t0 + Duration::from_secs(2)), "one under way");
        c.end("a", Some((Some(12.5), LogMarks::default())));
        assert_eq!(c.marks("a"), Some(LogMarks::default()));
        assert_eq!(c.stored_t("a"), Some(12.5));
        assert!(!c.begin("a", t0 + Duration::from_millis(900)), "not yet");
        assert!(c.begin("a", t0 + Duration::from_secs(1)));
        // a write of unknown outcome: the next appends as if it had arrived, and the
        // stored time stays what is known to be stored
        c.unknown("a", LogMarks::default());
        assert_eq!(c.marks("a"), Some(LogMarks::default()));
        assert_eq!(c.stored_t("a"), Some(12.5));
        assert!(c.begin("a", t0 + Duration::from_secs(2)), "not under way");
        c.end("a", Some((Some(12.5), LogMarks::default())));
        assert!(c.begin("a", t0 + Duration::from_secs(3)));
        // a refused write keeps what the store had, and is due again at once to write
        // the logs anew
        c.refused("a");
        assert_eq!(c.stored_t("a"), Some(12.5));
        assert_eq!(
            c.marks("a"),
            None,
            "its logs are unknown: written anew next"
        );
        assert!(c.begin("a", t0 + Duration::from_millis(3100)), "due again");
        c.end("a", None);
        // a write skipped (its session was busy) is due again at once, the store's logs
        // as they were
        assert!(c.begin("a", t0 + Duration::from_millis(4100)));
        c.end("a", Some((Some(13.0), LogMarks::default())));
        assert!(c.begin("a", t0 + Duration::from_millis(5100)));
        c.skip("a");
        assert_eq!(c.marks("a"), Some(LogMarks::default()));
        assert_eq!(c.stored_t("a"), Some(13.0));
        assert!(
            c.written_at("a").is_none(),
            "not written: a drain writes it"
        );
        assert!(c.begin("a", t0 + Duration::from_millis(5200)), "due again");
        assert!(c.begin("b", t0), "sessions are their own");
        assert!(c.close("b"), "closed with its write under way");
        c.end("b", Some((Some(1.0), LogMarks::default())));
        assert!(!c.close("b"), "and none after it ended");
        assert!(
            !c.begin("b", t0 + Duration::from_secs(9)),
            "a closed session is not written"
        );
        assert!(!c.begin_now("b"), "not even by a drain");
        c.forget("a");
        assert_eq!(c.stored_t("a"), None);
    }

    #[test]
    fn keys_put_a_vehicles_keys_in_one_cluster_slot() {
        assert_eq!(snapshot_key("car-7"), "driftless:{car-7}:snapshot");
        assert_eq!(log_key("car-7", "gyro"), "driftless:{car-7}:log:gyro");
        assert_eq!(calibration_key("car-7"), "driftless:{car-7}:calibration");
    }
}
