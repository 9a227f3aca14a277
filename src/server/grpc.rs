//! The tonic service `driftless.v1.Localization` over the session manager.
//!
//! On a stream, a refused batch is answered in band (`ServerMessage.rejected`, naming the
//! field) and the stream stays open: one bad CAN frame must not cost a vehicle its
//! stream. A bad open ends the stream with `INVALID_ARGUMENT`. Unary calls answer
//! errors as status codes.

use std::pin::Pin;
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::session::{ManagerError, SessionManager};
use crate::velocity::registry::SourceError;

use super::convert;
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
        ManagerError::Full(_) => Status::resource_exhausted(e.to_string()),
    }
}

/// The service.
#[derive(Debug, Clone)]
pub struct Localization {
    manager: Arc<SessionManager>,
    /// Answers queued per stream before the server stops reading it (backpressure).
    queue: usize,
}

impl Localization {
    /// A service over `manager`.
    pub fn new(manager: Arc<SessionManager>, queue: usize) -> Localization {
        Localization { manager, queue }
    }
}

type Answers = Pin<Box<dyn Stream<Item = Result<pb::ServerMessage, Status>> + Send>>;

fn answer(m: Out) -> Result<pb::ServerMessage, Status> {
    Ok(pb::ServerMessage { message: Some(m) })
}

/// One stream's loop: read a message, answer it, until the client ends or goes away.
async fn drive_stream(
    manager: Arc<SessionManager>,
    mut inbound: Streaming<pb::ClientMessage>,
    tx: mpsc::Sender<Result<pb::ServerMessage, Status>>,
) {
    let mut session: Option<String> = None;
    loop {
        let msg = match inbound.message().await {
            Ok(Some(m)) => m,
            Ok(None) => break,
            Err(status) => {
                tracing::debug!("stream ended: {status}");
                break;
            }
        };
        let reply = match msg.message {
            Some(In::Open(o)) => match convert::open_spec(&o).and_then(|spec| manager.open(spec)) {
                Ok(info) => {
                    session = Some(info.session_id.clone());
                    answer(Out::Opened(convert::info(&info)))
                }
                Err(e) => {
                    let _ = tx.send(Err(status(e))).await;
                    break;
                }
            },
            Some(In::Samples(b)) => {
                let Some(id) = &session else {
                    let _ = tx
                        .send(Err(Status::failed_precondition(
                            "open the session before sending samples",
                        )))
                        .await;
                    break;
                };
                match convert::samples(&b).and_then(|s| manager.push(id, s)) {
                    Ok(poses) => answer(Out::Poses(pb::PoseBatch {
                        poses: poses.iter().map(convert::pose).collect(),
                    })),
                    Err(ManagerError::Batch(e)) => answer(Out::Rejected(pb::Rejection {
                        field: e.field,
                        reason: e.reason,
                    })),
                    Err(ManagerError::Invalid { field, reason }) => {
                        answer(Out::Rejected(pb::Rejection { field, reason }))
                    }
                    Err(e) => {
                        let _ = tx.send(Err(status(e))).await;
                        break;
                    }
                }
            }
            None => answer(Out::Rejected(pb::Rejection {
                field: "message".into(),
                reason: "empty: set open or samples".into(),
            })),
        };
        // a full queue waits here: the client is not reading, so stop reading it
        if tx.send(reply).await.is_err() {
            break;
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
        let (tx, rx) = mpsc::channel(self.queue);
        tokio::spawn(drive_stream(self.manager.clone(), request.into_inner(), tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn create_session(
        &self,
        request: Request<pb::OpenSession>,
    ) -> Result<Response<pb::SessionInfo>, Status> {
        let spec = convert::open_spec(request.get_ref()).map_err(status)?;
        let info = self.manager.open(spec).map_err(status)?;
        Ok(Response::new(convert::info(&info)))
    }

    async fn get_session(
        &self,
        request: Request<pb::SessionRef>,
    ) -> Result<Response<pb::SessionState>, Status> {
        let id = &request.get_ref().session_id;
        let state = self
            .manager
            .with(id, |m| pb::SessionState {
                info: Some(convert::info(m.info())),
                pose: m.current().map(|p| convert::pose(&p)),
                covariance15: m.covariance15().unwrap_or_default(),
                snapshot: m.snapshot(),
            })
            .map_err(status)?;
        Ok(Response::new(state))
    }

    async fn reset_session(
        &self,
        request: Request<pb::SessionRef>,
    ) -> Result<Response<pb::SessionInfo>, Status> {
        let info = self
            .manager
            .reset(&request.get_ref().session_id)
            .map_err(status)?;
        Ok(Response::new(convert::info(&info)))
    }

    async fn close_session(
        &self,
        request: Request<pb::SessionRef>,
    ) -> Result<Response<pb::SessionInfo>, Status> {
        let info = self
            .manager
            .close(&request.get_ref().session_id)
            .map_err(status)?;
        Ok(Response::new(convert::info(&info)))
    }

    async fn get_vehicle_calibration(
        &self,
        request: Request<pb::VehicleRef>,
    ) -> Result<Response<pb::VehicleCalibration>, Status> {
        let id = &request.get_ref().vehicle_id;
        let c = self.manager.vehicle_calibration(id).map_err(status)?;
        Ok(Response::new(convert::vehicle_calibration(id, &c)))
    }

    async fn list_sessions(
        &self,
        _request: Request<pb::ListSessionsRequest>,
    ) -> Result<Response<pb::ListSessionsResponse>, Status> {
        Ok(Response::new(pb::ListSessionsResponse {
            sessions: self.manager.list().iter().map(convert::info).collect(),
        }))
    }
}
