//! The live view's data: the fleet table and one vehicle's trace, as JSON and as
//! server-sent events. The fleet table is built once a second by one task for every
//! page open, and not at all while none is: a closed page costs the server nothing.
//! Each stream sends what its caller may see (an operator every vehicle, a vehicle's
//! token its own), ends when the caller's token expires, and ends at the drain.

use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::extract::{Path, Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use serde::{Deserialize, Serialize};
use serde_json::json;
use tokio::sync::{Semaphore, mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;

use crate::session::{
    Glance, Managed, Posted, SessionManager, TRACE_EVERY_S, TRACE_KEEP_S, TraceFix, TracePoint,
};

use super::auth::Caller;
use super::rest::{Admitted, ApiError, Rest, may_touch};

/// How often the streams send (s).
const EVERY: Duration = Duration::from_secs(1);

/// Most live-view streams open at once; past it a page is refused 429.
pub const MAX_WATCHERS: usize = 100;

/// Most live-view streams open at once with one vehicle's token (a page holds two): no
/// vehicle takes the others' places.
pub const MAX_WATCHERS_PER_VEHICLE: usize = 4;

/// Most live-view streams open at once with vehicles' tokens, all vehicles together:
/// the rest of [`MAX_WATCHERS`] is the operators' (25 vehicles' pages would otherwise
/// take every place).
pub const MAX_VEHICLE_WATCHERS: usize = 80;

/// A stream whose client has read nothing for this long is ended: its events would
/// otherwise wait for it, holding its place, past the drain and its token's expiry.
const STALLED: Duration = Duration::from_secs(10);

/// One row of the fleet table.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// The session.
    pub session_id: String,
    /// Its vehicle.
    pub vehicle_id: String,
    /// The source it was opened with.
    pub source: String,
    /// Samples taken per second (wall clock, over the last second).
    pub samples_per_s: f64,
    /// Since when its car, moving before its first fix, has been dead reckoned in a
    /// frame of its own (drive seconds); absent otherwise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub aligning_since: Option<f64>,
    /// The session now; absent before its first pose.
    #[serde(flatten)]
    pub glance: Option<Glance>,
}

fn row(p: &Posted) -> Row {
    let now = p.now();
    Row {
        session_id: p.session_id.clone(),
        vehicle_id: p.vehicle_id.clone(),
        source: p.source.clone(),
        samples_per_s: now.samples_per_s(),
        aligning_since: now.aligning_since,
        glance: now.glance.clone(),
    }
}

/// The fleet table at one moment, with the event that callers who see every vehicle
/// are sent: written once for all of them, shared by reference.
#[derive(Debug, Default)]
struct Table {
    rows: Vec<Row>,
    all: Bytes,
}

impl Table {
    fn of(manager: &SessionManager) -> Table {
        let mut rows: Vec<Row> = manager.posted().iter().map(|p| row(p)).collect();
        rows.sort_by(|a, b| a.vehicle_id.cmp(&b.vehicle_id));
        let all = event_bytes("fleet", &columns_json(rows.iter()));
        Table { rows, all }
    }

    /// The rows a caller may see, and only those built (a vehicle's token asks for its
    /// own row: the whole fleet's table is not made for it).
    fn rows_for(manager: &SessionManager, caller: &Caller) -> String {
        if caller.sees_all() {
            return Table::of(manager).json_for(caller);
        }
        let mut rows: Vec<Row> = manager
            .posted()
            .iter()
            .filter(|p| caller.may_act_for(&p.vehicle_id, "").is_ok())
            .map(|p| row(p))
            .collect();
        rows.sort_by(|a, b| a.session_id.cmp(&b.session_id));
        rows_json(rows.iter())
    }

    /// The JSON a caller may see.
    fn json_for(&self, caller: &Caller) -> String {
        rows_json(self.visible(caller))
    }

    /// The `fleet` event a caller may see.
    fn event_for(&self, caller: &Caller) -> Bytes {
        if caller.sees_all() {
            return self.all.clone();
        }
        event_bytes("fleet", &columns_json(self.visible(caller)))
    }

    fn visible<'a>(&'a self, caller: &'a Caller) -> impl Iterator<Item = &'a Row> {
        self.rows
            .iter()
            .filter(|r| caller.may_act_for(&r.vehicle_id, "").is_ok())
    }
}

/// `{"rows": [...]}`, written straight from the rows: through a `serde_json::Value`
/// first, every field of 1000 rows was a map entry allocated and dropped again each
/// second.
fn rows_json<'a>(rows: impl Iterator<Item = &'a Row>) -> String {
    #[derive(serde::Serialize)]
    struct Rows<'a> {
        rows: Vec<&'a Row>,
    }
    serde_json::to_string(&Rows {
        rows: rows.collect(),
    })
    // a row is numbers, strings and options of them: nothing JSON cannot write
    .unwrap_or_else(|e| {
        tracing::error!("fleet table: {e}");
        r#"{"rows":[]}"#.to_string()
    })
}

/// The fleet table's event, `{"n": N, "columns": {"session_id": [...], ...}}`: one array
/// per field of [`Row`], in the rows' order, `null` where a row has none. Each second a
/// page is sent every vehicle's row: as objects the field names were half the bytes
/// (318 bytes a row), as columns they are written once.
fn columns_json<'a>(rows: impl Iterator<Item = &'a Row>) -> String {
    let mut c = Columns::default();
    for r in rows {
        let g = r.glance.as_ref();
        c.session_id.push(&r.session_id);
        c.vehicle_id.push(&r.vehicle_id);
        c.source.push(&r.source);
        c.samples_per_s.push(r.samples_per_s);
        c.aligning_since.push(r.aligning_since);
        c.t.push(g.map(|g| g.t));
        c.source_in_use.push(g.map(|g| g.source_in_use.as_str()));
        c.monitor.push(g.map(|g| g.monitor));
        c.since_gnss.push(g.and_then(|g| g.since_gnss));
        c.dead_reckoning.push(g.map(|g| g.dead_reckoning));
        c.sigma_h.push(g.map(|g| g.sigma_h));
        c.protection_level.push(g.and_then(|g| g.protection_level));
        c.alert.push(g.map(|g| g.alert));
        c.health.push(g.map(|g| g.health));
    }
    #[derive(Serialize)]
    struct Event<'a> {
        n: usize,
        columns: Columns<'a>,
    }
    serde_json::to_string(&Event {
        n: c.session_id.len(),
        columns: c,
    })
    // numbers, strings and options of them: nothing JSON cannot write
    .unwrap_or_else(|e| {
        tracing::error!("fleet table: {e}");
        r#"{"n":0,"columns":{}}"#.to_string()
    })
}

/// [`Row`]'s fields as columns (`tests` checks that they are the same fields).
#[derive(Debug, Default, Serialize)]
struct Columns<'a> {
    session_id: Vec<&'a str>,
    vehicle_id: Vec<&'a str>,
    source: Vec<&'a str>,
    samples_per_s: Vec<f64>,
    aligning_since: Vec<Option<f64>>,
    t: Vec<Option<f64>>,
    source_in_use: Vec<Option<&'a str>>,
    monitor: Vec<Option<&'static str>>,
    since_gnss: Vec<Option<f64>>,
    dead_reckoning: Vec<Option<bool>>,
    sigma_h: Vec<Option<f64>>,
    protection_level: Vec<Option<f64>>,
    alert: Vec<Option<bool>>,
    health: Vec<Option<&'static str>>,
}

/// One server-sent event as its bytes on the wire. `data` is one line of JSON (serde
/// writes no newline), so it is one `data:` field.
fn event_bytes(name: &str, data: &str) -> Bytes {
    let mut b = String::with_capacity(name.len() + data.len() + 16);
    b.push_str("event: ");
    b.push_str(name);
    b.push_str("\ndata: ");
    b.push_str(data);
    b.push_str("\n\n");
    Bytes::from(b)
}

/// The fleet table of every session as its `fleet` event (columns): what the
/// live view's table thread builds each second for every operator's page (and what
/// `benches/session.rs` times).
pub fn fleet_event(manager: &SessionManager) -> Bytes {
    Table::of(manager).all
}

/// What the live view's handlers share.
#[derive(Clone)]
pub struct Live {
    manager: Arc<SessionManager>,
    table: watch::Sender<Arc<Table>>,
    drain: watch::Receiver<bool>,
    watchers: Arc<Semaphore>,
    /// Open streams by the vehicle whose token opened them.
    by_vehicle: Arc<std::sync::Mutex<std::collections::HashMap<String, usize>>>,
    ticking: Arc<AtomicBool>,
}

impl Live {
    /// The live view of `manager`'s sessions; its streams end when `drain` turns true.
    pub fn new(manager: Arc<SessionManager>, drain: watch::Receiver<bool>) -> Live {
        Live {
            manager,
            table: watch::channel(Arc::new(Table::default())).0,
            drain,
            watchers: Arc::new(Semaphore::new(MAX_WATCHERS)),
            by_vehicle: Arc::default(),
            ticking: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Starts, with the first page, the thread that builds the fleet table each second
    /// while some page watches it. The thread runs at the scheduler's idle priority:
    /// on a busy replica the table waits for a free moment rather than hold up a
    /// vehicle's batch (the table of 1000 sessions takes about a millisecond, and the
    /// batches queued behind it showed in the poses' p99).
    fn tick(&self) {
        if self.ticking.swap(true, Ordering::SeqCst) {
            return;
        }
        let (sender, manager, drain) = (
            self.table.clone(),
            Arc::downgrade(&self.manager),
            self.drain.clone(),
        );
        let started = std::thread::Builder::new()
            .name("live-table".into())
            .spawn(move || {
                if let Err(e) = super::priority::background() {
                    tracing::warn!("live view's table at normal priority: {e}");
                }
                let mut next = std::time::Instant::now();
                loop {
                    next += EVERY;
                    let now = std::time::Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    } else {
                        next = now;
                    }
                    // the server is gone or draining: its streams end on their own
                    let Some(m) = manager.upgrade() else { break };
                    if *drain.borrow() {
                        break;
                    }
                    // `Live` keeps a sender for its handlers; receivers are open pages
                    if sender.receiver_count() > 0 {
                        sender.send_replace(Arc::new(Table::of(&m)));
                    }
                }
            });
        if let Err(e) = started {
            tracing::error!("live view's table thread: {e}");
            self.ticking.store(false, Ordering::SeqCst);
        }
    }

    fn admit(&self, caller: &Caller) -> Result<Watcher, Response> {
        let refused = |reason: String| {
            super::metrics::refusal("live_watchers");
            ApiError(StatusCode::TOO_MANY_REQUESTS, String::new(), reason).into_response()
        };
        let vehicle = caller.vehicle().map(str::to_string);
        if let Some(v) = &vehicle {
            let mut open = lock_counts(&self.by_vehicle);
            if open.values().sum::<usize>() >= MAX_VEHICLE_WATCHERS {
                return Err(refused(format!(
                    "vehicles hold {MAX_VEHICLE_WATCHERS} live views open, the most they \
                     may together; try again later"
                )));
            }
            let n = open.entry(v.clone()).or_insert(0);
            if *n >= MAX_WATCHERS_PER_VEHICLE {
                return Err(refused(format!(
                    "this vehicle's token holds {MAX_WATCHERS_PER_VEHICLE} live views open, \
                     the most it may; close one first"
                )));
            }
            *n += 1;
        }
        let counted = Counted {
            vehicle,
            counts: self.by_vehicle.clone(),
        };
        match self.watchers.clone().try_acquire_owned() {
            Ok(permit) => Ok(Watcher::new(permit, counted)),
            Err(_) => Err(refused(format!(
                "too many live views open ({MAX_WATCHERS}); try again later"
            ))),
        }
    }
}

fn lock_counts(
    m: &std::sync::Mutex<std::collections::HashMap<String, usize>>,
) -> std::sync::MutexGuard<'_, std::collections::HashMap<String, usize>> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// A vehicle's place among its live views, given back when dropped.
struct Counted {
    vehicle: Option<String>,
    counts: Arc<std::sync::Mutex<std::collections::HashMap<String, usize>>>,
}

impl Drop for Counted {
    fn drop(&mut self) {
        let Some(v) = &self.vehicle else { return };
        let mut open = lock_counts(&self.counts);
        if let Some(n) = open.get_mut(v) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                open.remove(v);
            }
        }
    }
}

/// Sends an event, or gives up on a client that has read nothing for [`STALLED`].
async fn send(tx: &mpsc::Sender<Bytes>, event: Bytes) -> bool {
    send_within(tx, event, STALLED).await
}

async fn send_within(tx: &mpsc::Sender<Bytes>, event: Bytes, limit: Duration) -> bool {
    matches!(
        tokio::time::timeout(limit, tx.send(event)).await,
        Ok(Ok(()))
    )
}

/// Waits for the drain (its guard not held across later awaits).
async fn drained(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|d| *d).await;
}

/// One open stream: its place under [`MAX_WATCHERS`], counted in the metrics while it
/// lasts.
struct Watcher {
    _permit: tokio::sync::OwnedSemaphorePermit,
    _counted: Counted,
}

impl Watcher {
    fn new(permit: tokio::sync::OwnedSemaphorePermit, counted: Counted) -> Watcher {
        super::metrics::live_streams(1.0);
        Watcher {
            _permit: permit,
            _counted: counted,
        }
    }
}

impl Drop for Watcher {
    fn drop(&mut self) {
        super::metrics::live_streams(-1.0);
    }
}

/// A stream of server-sent events, each already written as its bytes (so that one
/// fleet table goes to every operator's page without a copy per page). Every stream
/// here sends at least once a second, so it needs no keep-alive comments.
fn event_stream(rx: mpsc::Receiver<Bytes>) -> Response {
    use tokio_stream::StreamExt;
    let body = axum::body::Body::from_stream(ReceiverStream::new(rx).map(Ok::<_, Infallible>));
    (
        [
            (header::CONTENT_TYPE, "text/event-stream"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

/// Why a stream stopped, as its last event: the page says so and reconnects.
fn end(reason: &str) -> Bytes {
    event_bytes("end", &json!({ "reason": reason }).to_string())
}

/// `GET /v1/fleet`: the fleet table now.
#[utoipa::path(get, path = "/v1/fleet", responses(
    (status = 200, description = "`{\"rows\": [...]}`: per session its ids and source, samples per second, since when it has been aligning (a car that moved before its first fix), and once it has a pose: source in use, monitor state, time since GNSS, dead reckoning, horizontal sigma, protection level, alert, health (a vehicle's token: its own vehicle's rows only)"),
    (status = 401, description = "no valid token (with jwks_file)", body = super::rest::ErrorJson),
    (status = 429, description = "over the caller's rate", body = super::rest::ErrorJson)))]
pub(super) async fn fleet(State(s): State<Rest>, Admitted(caller): Admitted) -> Response {
    let m = s.manager.clone();
    match tokio::task::spawn_blocking(move || Table::rows_for(&m, &caller)).await {
        Ok(json) => (
            [(axum::http::header::CONTENT_TYPE, "application/json")],
            json,
        )
            .into_response(),
        Err(_) => StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    }
}

/// `GET /v1/fleet/events`: the fleet table every second (`event: fleet`), as
/// server-sent events.
pub(super) async fn fleet_events(State(s): State<Rest>, Admitted(caller): Admitted) -> Response {
    let live = s.live.clone();
    let permit = match live.admit(&caller) {
        Ok(p) => p,
        Err(r) => return r,
    };
    live.tick();
    let (tx, rx) = mpsc::channel::<Bytes>(2);
    let mut table = live.table.subscribe();
    let mut drain = live.drain.clone();
    let manager = live.manager.clone();
    tokio::spawn(async move {
        let _permit = permit;
        // the first table at once, not at the next tick
        let first = tokio::task::spawn_blocking(move || Table::of(&manager)).await;
        let mut current = first.map(Arc::new).unwrap_or_default();
        loop {
            if caller.expired() {
                send(&tx, end("token expired")).await;
                break;
            }
            if !send(&tx, current.event_for(&caller)).await {
                break;
            }
            tokio::select! {
                changed = table.changed() => {
                    if changed.is_err() {
                        break;
                    }
                    current = table.borrow_and_update().clone();
                }
                _ = drained(&mut drain) => {
                    send(&tx, end("server draining")).await;
                    break;
                }
                _ = tx.closed() => break,
            }
        }
    });
    event_stream(rx)
}

/// `?since=T`: only what came after drive time `T`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Since {
    since: Option<f64>,
}

/// One vehicle's trace after a time.
#[derive(Debug, Serialize)]
struct TraceJson {
    session_id: String,
    vehicle_id: String,
    source: String,
    alert_limit_m: f64,
    every_s: f64,
    keep_s: f64,
    samples_per_s: f64,
    /// As in the fleet table's row.
    #[serde(skip_serializing_if = "Option::is_none")]
    aligning_since: Option<f64>,
    glance: Option<Glance>,
    /// The trace began anew (the session was reset): what the reader had is gone.
    restart: bool,
    points: Vec<TracePoint>,
    fixes: Vec<TraceFix>,
}

/// The trace after `after` (points, fixes); the whole one if the session went back
/// before it.
fn trace_of(m: &Managed, after: (Option<f64>, Option<f64>)) -> TraceJson {
    let info = m.info();
    let restart = matches!((m.trace().newest(), after.0), (Some(n), Some(a)) if n < a)
        || (m.trace().newest().is_none() && after.0.is_some());
    let after = if restart { (None, None) } else { after };
    let (points, fixes) = m.trace().since(after.0, after.1);
    TraceJson {
        session_id: info.session_id,
        vehicle_id: info.vehicle_id,
        source: info.source,
        alert_limit_m: m.integrity().alert_limit_m,
        every_s: TRACE_EVERY_S,
        keep_s: TRACE_KEEP_S,
        samples_per_s: m.trace().samples_per_s(),
        aligning_since: m.aligning_since(),
        glance: m.trace().glance().cloned(),
        restart,
        points,
        fixes,
    }
}

fn since(
    q: Result<Query<Since>, axum::extract::rejection::QueryRejection>,
) -> Result<Option<f64>, Response> {
    let bad =
        |reason: String| ApiError(StatusCode::BAD_REQUEST, "since".into(), reason).into_response();
    let Query(Since { since }) = q.map_err(|e| bad(e.body_text()))?;
    match since {
        Some(t) if !t.is_finite() => Err(bad("must be a finite time (s)".into())),
        t => Ok(t),
    }
}

/// `GET /v1/sessions/{id}/trace?since=T`: the session's last minutes.
#[utoipa::path(get, path = "/v1/sessions/{id}/trace", params(
        ("id" = String, Path, description = "session id"),
        ("since" = Option<f64>, Query, description = "only points and fixes after this drive time (s)")),
    responses(
    (status = 200, description = "the session's trace: a point every 0.5 s of drive time over the last 300 s and the GNSS fixes"),
    (status = 400, description = "a bad `since`", body = super::rest::ErrorJson),
    (status = 401, description = "no valid token (with jwks_file)", body = super::rest::ErrorJson),
    (status = 403, description = "another vehicle's (the token's subject is not its vehicle)", body = super::rest::ErrorJson),
    (status = 404, description = "unknown session", body = super::rest::ErrorJson),
    (status = 429, description = "over the caller's rate", body = super::rest::ErrorJson)))]
pub(super) async fn trace(
    State(s): State<Rest>,
    Admitted(caller): Admitted,
    Path(id): Path<String>,
    q: Result<Query<Since>, axum::extract::rejection::QueryRejection>,
) -> Response {
    let t = match since(q) {
        Ok(t) => t,
        Err(r) => return r,
    };
    if let Err(r) = may_touch(&s, &caller, &id) {
        return r;
    }
    let read = id.clone();
    match super::unblocked(&s.manager, &id, move |m| {
        m.with(&read, |m| trace_of(m, (t, t)))
    })
    .await
    {
        Ok(tr) => axum::Json(tr).into_response(),
        Err(e) => ApiError::from(e).into_response(),
    }
}

/// `GET /v1/sessions/{id}/trace/events`: the session's trace (`event: trace`), first
/// whole, then what is new every second; `event: end` when the session closes.
pub(super) async fn trace_events(
    State(s): State<Rest>,
    Admitted(caller): Admitted,
    Path(id): Path<String>,
) -> Response {
    if let Err(r) = may_touch(&s, &caller, &id) {
        return r;
    }
    let live = s.live.clone();
    let permit = match live.admit(&caller) {
        Ok(p) => p,
        Err(r) => return r,
    };
    let (tx, rx) = mpsc::channel::<Bytes>(2);
    let mut drain = live.drain.clone();
    tokio::spawn(async move {
        let _permit = permit;
        let mut last: (Option<f64>, Option<f64>) = (None, None);
        let mut tick = tokio::time::interval(EVERY);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => {}
                _ = drained(&mut drain) => {
                    send(&tx, end("server draining")).await;
                    break;
                }
                _ = tx.closed() => break,
            }
            if caller.expired() {
                send(&tx, end("token expired")).await;
                break;
            }
            let read = id.clone();
            let traced = super::unblocked(&live.manager, &id, move |m| {
                m.with(&read, |m| trace_of(m, last))
            });
            let Ok(tr) = traced.await else {
                send(&tx, end("session closed")).await;
                break;
            };
            if tr.restart {
                last = (None, None);
            }
            if let Some(p) = tr.points.last() {
                last.0 = Some(p.t);
            }
            if let Some(f) = tr.fixes.last() {
                last.1 = Some(f.t);
            }
            let data = serde_json::to_string(&tr).unwrap_or_default();
            if !send(&tx, event_bytes("trace", &data)).await {
                break;
            }
        }
    });
    event_stream(rx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_stream_whose_client_reads_nothing_is_given_up() {
        let (tx, mut rx) = mpsc::channel::<Bytes>(1);
        let limit = Duration::from_millis(50);
        assert!(send_within(&tx, Bytes::from_static(b"a"), limit).await);
        // the channel is full and nobody reads: the send gives up, it does not wait on
        assert!(!send_within(&tx, Bytes::from_static(b"b"), limit).await);
        assert_eq!(rx.recv().await.as_deref(), Some(&b"a"[..]));
        assert!(send_within(&tx, Bytes::from_static(b"c"), limit).await);
        drop(rx);
        assert!(!send_within(&tx, Bytes::from_static(b"d"), limit).await);
    }

    fn rows() -> Vec<Row> {
        let glance = Glance {
            t: 61.25,
            source_in_use: "kinematic".into(),
            monitor: "trusted",
            since_gnss: None,
            dead_reckoning: true,
            sigma_h: 0.061_234_567_891,
            protection_level: Some(0.2),
            alert: false,
            health: "ok",
        };
        let row = |i: usize, glance: Option<Glance>, aligning_since: Option<f64>| Row {
            session_id: format!("s{i}"),
            vehicle_id: format!("car-{i}"),
            source: "evc-mamba".into(),
            samples_per_s: 150.0 + i as f64,
            aligning_since,
            glance,
        };
        vec![
            row(0, Some(glance), None),
            row(1, None, Some(12.5)),
            row(2, None, None),
        ]
    }

    #[test]
    fn the_fleet_events_columns_are_the_rows_fields_with_their_values() {
        let rows = rows();
        let event: serde_json::Value =
            serde_json::from_str(&columns_json(rows.iter())).expect("json");
        assert_eq!(event["n"], 3);
        let columns = event["columns"].as_object().expect("columns");
        let mut names: Vec<&String> = columns.keys().collect();
        names.sort();
        // every field a row can have: the first row has a glance, the second aligns
        let mut fields: Vec<String> = ["session_id", "aligning_since"]
            .into_iter()
            .map(String::from)
            .collect();
        for r in &rows[..2] {
            let v = serde_json::to_value(r).expect("row");
            fields.extend(v.as_object().expect("object").keys().cloned());
        }
        fields.sort();
        fields.dedup();
        assert_eq!(names, fields.iter().collect::<Vec<_>>());
        // each row's value in each column, null where the row has none, to the bit
        for (i, r) in rows.iter().enumerate() {
            let v = serde_json::to_value(r).expect("row");
            for (name, column) in columns {
                let want = v.get(name).cloned().unwrap_or(serde_json::Value::Null);
                assert_eq!(column[i], want, "row {i}, {name}");
            }
        }
        assert_eq!(columns["sigma_h"][0].as_f64(), Some(0.061_234_567_891));
    }

    #[test]
    fn a_fleet_event_is_one_data_line_and_shorter_than_its_rows() {
        let rows: Vec<Row> = (0..100).flat_map(|_| rows()).collect();
        let event = event_bytes("fleet", &columns_json(rows.iter()));
        let text = std::str::from_utf8(&event).expect("utf-8");
        assert!(text.starts_with("event: fleet\ndata: {"), "{text:.40}");
        assert!(text.ends_with("}\n\n"));
        assert_eq!(text.matches('\n').count(), 3, "one event of one data line");
        let objects = rows_json(rows.iter()).len();
        assert!(
            event.len() * 10 < objects * 7,
            "{} bytes as columns, {objects} as objects",
            event.len()
        );
    }
}
