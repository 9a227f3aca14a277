//! The tonic service `driftless.v1.Localization` over the session manager.
//!
//! On a stream, a refused batch is answered in band (`ServerMessage.rejected`, naming the
//! field) and the stream stays open: one bad CAN frame must not cost a vehicle its
//! stream. A bad open ends the stream with `INVALID_ARGUMENT`. Unary calls answer
//! errors as status codes.

use std::pin::Pin;
use std::sync::Arc;

use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;

use tonic::{Request, Response, Status, Streaming};

use crate::session::{ManagerError, SessionManager};
use crate::velocity::registry::SourceError;

use super::auth::{AuthError, Caller};
use super::convert;
use super::guard::{Guard, Refusal};
use super::metrics;
use super::persist::Persist;
use super::proto as pb;
use super::proto::client_message::Message as In;
use super::proto::server_message::Message as Out;

/// Maps a manager error to a gRPC status.
pub fn status(e: ManagerError) -> Status {
    match &e {
        ManagerError::Invalid { .. } | ManagerError::Batch(_) => {
            Status::invalid_argument(e.to_string())
        }
        ManagerError::Source(
            SourceError::Unknown(_) | SourceError::Geometry(_) | SourceError::NoBundle(_),
        ) => Status::invalid_argument(e.to_string()),
        ManagerError::Source(SourceError::Model(_)) => Status::failed_precondition(e.to_string()),
        ManagerError::NotFound(_) | ManagerError::NoCalibration => Status::not_found(e.to_string()),
        ManagerError::Full(_) => {
            metrics::refusal("server_full");
            Status::resource_exhausted(e.to_string())
        }
        ManagerError::Quota(_) => {
            metrics::refusal("session_quota");
            Status::resource_exhausted(e.to_string())
        }
        ManagerError::Internal(_) => Status::internal(e.to_string()),
    }
}

/// Maps a refusal at the door to a gRPC status.
pub fn refused(r: Refusal) -> Status {
    match r {
        Refusal::Auth(e) => denied(e),
        Refusal::Rate { .. } => Status::resource_exhausted(r.to_string()),
    }
}

fn denied(e: AuthError) -> Status {
    if e.unauthenticated() {
        Status::unauthenticated(e.to_string())
    } else {
        Status::permission_denied(e.to_string())
    }
}

/// What bounds a stream.
#[derive(Debug, Clone, Copy)]
pub struct StreamLimits {
    /// Answers queued per stream before the server stops reading it (backpressure).
    pub queue: usize,
    /// A stream that sends nothing this long is ended (`DEADLINE_EXCEEDED`).
    pub idle: Duration,
    /// The largest message (bytes): a larger one, up to the transport's decoding limit
    /// ([`StreamLimits::decoding_limit`]), is refused in band and the stream goes on.
    pub max_message: usize,
}

impl StreamLimits {
    /// What the transport decodes at most: twice `max_message`, so that a frame a
    /// little over the limit is answered in band; beyond it the transport gives up on
    /// the stream (`OUT_OF_RANGE`), as it must not buffer without bound.
    pub fn decoding_limit(&self) -> usize {
        self.max_message.saturating_mul(2)
    }
}

/// What a stream or an open is told while the server drains.
const DRAINING: &str = "the server is draining: open the session again (another replica \
                        takes it) and resend the samples after its acknowledged_t";

/// The service.
#[derive(Debug, Clone)]
pub struct Localization {
    manager: Arc<SessionManager>,
    guard: Arc<Guard>,
    limits: StreamLimits,
    /// Turns true when the server drains (SIGTERM): open streams end `UNAVAILABLE` and
    /// new ones are refused, so that vehicles reconnect to another replica at once.
    drain: watch::Receiver<bool>,
    /// The session store's side of opens, batches, closes and the drain.
    persist: Persist,
}

impl Localization {
    /// A service over `manager`, its callers let in by `guard`.
    pub fn new(
        manager: Arc<SessionManager>,
        guard: Arc<Guard>,
        limits: StreamLimits,
    ) -> Localization {
        Localization {
            guard,
            limits,
            drain: watch::channel(false).1,
            persist: Persist::new(manager.clone(), None, Duration::from_secs(1)),
            manager,
        }
    }

    /// Sessions kept in `persist`'s store.
    pub fn with_persist(mut self, persist: Persist) -> Localization {
        self.persist = persist;
        self
    }

    /// The service drains when `drain` turns true.
    pub fn with_drain(mut self, drain: watch::Receiver<bool>) -> Localization {
        self.drain = drain;
        self
    }

    /// Refuses an open while the server drains.
    fn open_allowed(&self) -> Result<(), Status> {
        if *self.drain.borrow() {
            return Err(Status::unavailable(DRAINING));
        }
        Ok(())
    }

    /// The caller of a request (its bearer token, or its address without authentication),
    /// within its rate.
    fn admit<T>(&self, request: &Request<T>) -> Result<Caller, Status> {
        let token = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        let peer = request.remote_addr().map(|a| a.ip());
        self.guard.admit(token, peer).map_err(refused)
    }

    /// May `caller` act on session `id` (its vehicle's)?
    fn may_touch(&self, caller: &Caller, id: &str) -> Result<(), Status> {
        if caller.sees_all() {
            return Ok(());
        }
        let vehicle = self.manager.vehicle_of(id).map_err(status)?;
        caller
            .may_act_for(&vehicle, "session_id")
            .map_err(|e| denied(self.guard.forbidden(e)))
    }

    /// A unary request's size against the limit (`OUT_OF_RANGE`, as the transport's own
    /// refusal of larger ones).
    fn fits(&self, m: &impl prost::Message) -> Result<(), Status> {
        let n = m.encoded_len();
        if n > self.limits.max_message {
            return Err(Status::out_of_range(format!(
                "message: {n} bytes, more than max_message_bytes ({})",
                self.limits.max_message
            )));
        }
        Ok(())
    }
}

type Answers = Pin<Box<dyn Stream<Item = Result<pb::ServerMessage, Status>> + Send>>;

/// Runs a unary call, counting it by its status code and timing it.
async fn timed<T>(
    rpc: &'static str,
    call: impl Future<Output = Result<T, Status>>,
) -> Result<T, Status> {
    let started = Instant::now();
    let out = call.await;
    let code = out.as_ref().map_or_else(Status::code, |_| tonic::Code::Ok);
    metrics::rpc(rpc, code, started.elapsed());
    out
}

fn answer(m: Out) -> Result<pb::ServerMessage, Status> {
    Ok(pb::ServerMessage { message: Some(m) })
}

/// One stream's loop: read a message, answer it, until the client ends or goes away;
/// the status it ended with (OK when the client ended it).
async fn drive_stream(
    service: Localization,
    caller: Caller,
    mut inbound: Streaming<pb::ClientMessage>,
    tx: mpsc::Sender<Result<pb::ServerMessage, Status>>,
) -> tonic::Code {
    let Localization {
        manager,
        guard,
        limits,
        mut drain,
        persist,
    } = service;
    let mut session: Option<String> = None;
    let end = |status: Status| {
        let tx = tx.clone();
        async move {
            let code = status.code();
            let _ = tx.send(Err(status)).await;
            code
        }
    };
    let draining = async move {
        // a server without a drain signal (its sender gone) never drains
        if drain.wait_for(|d| *d).await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    tokio::pin!(draining);
    loop {
        let next = tokio::select! {
            biased;
            () = &mut draining => {
                // the session's last state where another replica finds it, then away
                if let Some(id) = &session {
                    persist.flush(id).await;
                }
                return end(Status::unavailable(DRAINING)).await;
            }
            next = tokio::time::timeout(limits.idle, inbound.message()) => next,
        };
        let msg = match next {
            Ok(Ok(Some(m))) => m,
            Ok(Ok(None)) => return tonic::Code::Ok,
            Ok(Err(status)) => {
                // the transport gave up on the stream (a frame over its decoding limit,
                // a reset): say so rather than end with OK
                tracing::debug!("stream ended: {status}");
                return end(status).await;
            }
            Err(_) => {
                return end(Status::deadline_exceeded(format!(
                    "no message for {} s (stream_idle_s)",
                    limits.idle.as_secs_f64()
                )))
                .await;
            }
        };
        match guard.within_rate(&caller) {
            Ok(()) => {}
            Err(Refusal::Auth(e)) => return end(denied(e)).await,
            Err(r @ Refusal::Rate { .. }) => {
                // in band: the vehicle slows down and keeps its stream
                let reply = answer(Out::Rejected(pb::Rejection {
                    field: "rate".into(),
                    reason: r.to_string(),
                }));
                if tx.send(reply).await.is_err() {
                    return tonic::Code::Cancelled;
                }
                continue;
            }
        }
        let size = prost::Message::encoded_len(&msg);
        if size > limits.max_message {
            let reply = answer(Out::Rejected(pb::Rejection {
                field: "message".into(),
                reason: format!(
                    "{size} bytes, more than max_message_bytes ({}): split the batch",
                    limits.max_message
                ),
            }));
            if tx.send(reply).await.is_err() {
                return tonic::Code::Cancelled;
            }
            continue;
        }
        let reply = match msg.message {
            Some(In::Open(o)) => {
                // a malformed id is the request's fault, whoever asks (as over REST)
                let spec = match convert::open_spec(&o).and_then(|spec| {
                    crate::session::check_vehicle_id(&spec.vehicle_id)?;
                    Ok(spec)
                }) {
                    Ok(spec) => spec,
                    Err(e) => return end(status(e)).await,
                };
                if let Err(e) = caller.may_act_for(&spec.vehicle_id, "open.vehicle_id") {
                    return end(denied(guard.forbidden(e))).await;
                }
                match persist.open(spec, guard.session_quota(&caller)).await {
                    Ok(info) => {
                        session = Some(info.session_id.clone());
                        answer(Out::Opened(convert::info(&info)))
                    }
                    Err(e) => return end(status(e)).await,
                }
            }
            Some(In::Samples(b)) => {
                let Some(id) = &session else {
                    return end(Status::failed_precondition(
                        "open the session before sending samples",
                    ))
                    .await;
                };
                let pushed = match manager
                    .check_batch_size(convert::count(&b))
                    .and_then(|()| convert::samples(&b))
                {
                    Ok(s) => super::push(&manager, id, s).await,
                    Err(e) => Err(e),
                };
                match pushed {
                    Ok(pushed) => answer(Out::Poses(convert::pose_batch(
                        &pushed,
                        persist.after_push(id),
                    ))),
                    Err(ManagerError::Batch(e)) => answer(Out::Rejected(pb::Rejection {
                        field: e.field,
                        reason: e.reason,
                    })),
                    Err(ManagerError::Invalid { field, reason }) => {
                        answer(Out::Rejected(pb::Rejection { field, reason }))
                    }
                    Err(ManagerError::NotFound(_)) if persist.moved(id) => {
                        return end(Status::unavailable(super::persist::MOVED)).await;
                    }
                    Err(e) => return end(status(e)).await,
                }
            }
            None => answer(Out::Rejected(pb::Rejection {
                field: "message".into(),
                reason: "empty: set open or samples".into(),
            })),
        };
        // a full queue waits here: the client is not reading, so stop reading it
        if tx.send(reply).await.is_err() {
            return tonic::Code::Cancelled;
        }
    }
}

#[tonic::async_trait]
impl pb::localization_server::Localization for Localization {
    type StreamStream = Answers;

    async fn stream(
        &self,
        request: Request<Streaming<pb::ClientMessage>>,
    ) -> Result<Response<Answers>, Status> {
        let caller = match self.admit(&request) {
            Ok(c) => c,
            Err(s) => {
                metrics::rpc("Stream", s.code(), Duration::ZERO);
                return Err(s);
            }
        };
        if let Err(s) = self.open_allowed() {
            metrics::rpc("Stream", s.code(), Duration::ZERO);
            return Err(s);
        }
        let (tx, rx) = mpsc::channel(self.limits.queue);
        let service = self.clone();
        tokio::spawn(async move {
            let started = Instant::now();
            let code = drive_stream(service, caller, request.into_inner(), tx).await;
            metrics::rpc("Stream", code, started.elapsed());
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn create_session(
        &self,
        request: Request<pb::OpenSession>,
    ) -> Result<Response<pb::SessionInfo>, Status> {
        timed("CreateSession", async {
            let caller = self.admit(&request)?;
            self.open_allowed()?;
            self.fits(request.get_ref())?;
            let spec = convert::open_spec(request.get_ref()).map_err(status)?;
            // a malformed id is the request's fault, whoever asks (as over REST)
            crate::session::check_vehicle_id(&spec.vehicle_id).map_err(status)?;
            caller
                .may_act_for(&spec.vehicle_id, "vehicle_id")
                .map_err(|e| denied(self.guard.forbidden(e)))?;
            let info = self
                .persist
                .open(spec, self.guard.session_quota(&caller))
                .await
                .map_err(status)?;
            Ok(Response::new(convert::info(&info)))
        })
        .await
    }

    async fn get_session(
        &self,
        request: Request<pb::SessionRef>,
    ) -> Result<Response<pb::SessionState>, Status> {
        timed("GetSession", async {
            let caller = self.admit(&request)?;
            let id = request.get_ref().session_id.clone();
            self.may_touch(&caller, &id)?;
            let state = super::unblocked(&self.manager, &id.clone(), move |manager| {
                manager.with(&id, |m| pb::SessionState {
                    info: Some(convert::info(&m.info())),
                    pose: m.current().map(|p| convert::pose(&p)),
                    covariance15: m.covariance15().unwrap_or_default(),
                    snapshot: m.snapshot(),
                })
            })
            .await
            .map_err(status)?;
            Ok(Response::new(state))
        })
        .await
    }

    async fn reset_session(
        &self,
        request: Request<pb::SessionRef>,
    ) -> Result<Response<pb::SessionInfo>, Status> {
        timed("ResetSession", async {
            let caller = self.admit(&request)?;
            let id = request.get_ref().session_id.clone();
            self.may_touch(&caller, &id)?;
            let info = super::unblocked(&self.manager, &id.clone(), move |m| m.reset(&id))
                .await
                .map_err(status)?;
            // stored before the answer: a replica that dies now leaves the reset state,
            // not the one the vehicle asked to drop, for the next to load
            self.persist.flush(&info.session_id).await;
            Ok(Response::new(convert::info(&info)))
        })
        .await
    }

    async fn close_session(
        &self,
        request: Request<pb::SessionRef>,
    ) -> Result<Response<pb::SessionInfo>, Status> {
        timed("CloseSession", async {
            let caller = self.admit(&request)?;
            let id = request.get_ref().session_id.clone();
            self.may_touch(&caller, &id)?;
            let info = super::unblocked(&self.manager, &id.clone(), move |m| m.close(&id))
                .await
                .map_err(status)?;
            self.persist.closed(&info).await;
            Ok(Response::new(convert::info(&info)))
        })
        .await
    }

    async fn get_vehicle_calibration(
        &self,
        request: Request<pb::VehicleRef>,
    ) -> Result<Response<pb::VehicleCalibration>, Status> {
        timed("GetVehicleCalibration", async {
            let caller = self.admit(&request)?;
            let id = &request.get_ref().vehicle_id;
            caller
                .may_act_for(id, "vehicle_id")
                .map_err(|e| denied(self.guard.forbidden(e)))?;
            self.persist.load_calibration(id).await;
            let c = self.manager.vehicle_calibration(id).map_err(status)?;
            Ok(Response::new(convert::vehicle_calibration(id, &c)))
        })
        .await
    }

    async fn list_sessions(
        &self,
        request: Request<pb::ListSessionsRequest>,
    ) -> Result<Response<pb::ListSessionsResponse>, Status> {
        timed("ListSessions", async {
            // a vehicle sees its own sessions; operators every vehicle's
            let caller = self.admit(&request)?;
            let sessions = super::listed(&self.manager, &caller)
                .await
                .iter()
                .map(convert::info)
                .collect();
            Ok(Response::new(pb::ListSessionsResponse { sessions }))
        })
        .await
    }
}
