//! Transports only: the tonic gRPC service and the axum REST API over one
//! [`SessionManager`]; configuration; start and graceful shutdown. Nothing below this
//! module knows a transport.

pub mod auth;
mod codec;
mod convert;
pub mod fuzz;
mod grpc;
mod guard;
pub mod listen;
pub mod live;
mod metrics;
mod persist;
mod priority;
pub mod proto;
mod rest;
pub mod store;
pub mod tls;
mod ui;

use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::net::TcpListener;

use crate::session::{FeedLimits, ManagerLimits, SessionDefaults, SessionManager};
use crate::velocity::learned::Mode;
use crate::velocity::registry::{Backend, LearnedOptions, SourceRegistry};

pub use convert::{batch as wire_batch, batch_after as wire_batch_after, open_message};
/// The decoders of what a client sends (wire messages into the session's types), public
/// for the fuzz tests (`tests/fuzz.rs`).
pub use convert::{open_spec as open_from_wire, samples as samples_from_wire};
pub use grpc::Localization;
pub use guard::{Guard, IdentityLimits, Refusal};
pub use live::Live;
pub use persist::Persist;
pub use rest::{BodyLimits, Rest, router as rest_router};

/// Errors starting or running the server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The configuration is wrong.
    #[error("config: {0}")]
    Config(String),
    /// A socket could not be bound or served.
    #[error("{0}")]
    Io(String),
}

/// The server's configuration: a TOML file (`--config`), then `DRIFTLESS_*`
/// environment variables and flags over it; checked before anything starts.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServeConfig {
    /// gRPC listen address.
    pub grpc_addr: SocketAddr,
    /// REST, health and metrics listen address.
    pub http_addr: SocketAddr,
    /// `/metrics` on a port of its own instead (`http_addr` then answers it 404).
    pub metrics_addr: Option<SocketAddr>,
    /// The server's TLS certificate chain (PEM): with `tls_key_file`, both ports speak
    /// TLS only.
    pub tls_cert_file: Option<PathBuf>,
    /// Its private key (PEM).
    pub tls_key_file: Option<PathBuf>,
    /// A CA (PEM) whose client certificates every connection must present (mTLS).
    pub tls_client_ca_file: Option<PathBuf>,
    /// The public keys (a JWKS) of the vehicles' and operators' bearer tokens; without it
    /// the server does not authenticate.
    pub jwks_file: Option<PathBuf>,
    /// Tokens must carry this `iss`.
    pub jwt_issuer: Option<String>,
    /// Tokens must carry this `aud`.
    pub jwt_audience: Option<String>,
    /// Clock skew allowed on a token's `exp` and `nbf` (s): a token is taken until its
    /// `exp` plus this, and a stream that outlives it is ended at its next message.
    pub jwt_leeway_s: u64,
    /// Listen beyond loopback without TLS or without tokens (behind a mesh or proxy that
    /// does both); without it such an address is a configuration error.
    pub insecure_plaintext: bool,
    /// Requests per second of one caller (a token's subject, or an address without
    /// authentication): calls, stream messages, HTTP requests; 0: unlimited. Unset: 200
    /// with tokens, unlimited without (a loopback test bench streams as fast as it can).
    pub requests_per_identity_s: Option<u32>,
    /// Requests above that rate that a burst may take (unset: twice the rate).
    pub request_burst: Option<u32>,
    /// Live sessions one caller may have opened (operators are exempt; a vehicle's
    /// token opens its one session). Unset: 100 with tokens, unlimited without.
    pub max_sessions_per_identity: Option<usize>,
    /// Velocity source of sessions that name none.
    pub default_source: String,
    /// IMU grade of sessions that name none: navigation, tactical, automotive, consumer.
    pub default_imu_grade: crate::filter::ImuGrade,
    /// For sessions that send no IMU mount: estimate it from the data (`true`, `mount:
    /// auto`) or take the IMU as aligned with the vehicle (`false`).
    pub default_imu_mount_auto: bool,
    /// Velocity sources a session falls back to, in order, when its own is suspended by
    /// the source monitor (no correction after them): `["kinematic"]`.
    pub fallback: Vec<String>,
    /// Probability per pose that the error exceeds its protection level.
    pub integrity_risk: f64,
    /// Horizontal alert limit (m): a pose whose protection level is above it carries
    /// `integrity_alert`.
    pub alert_limit_m: f64,
    /// Folder of model bundles by name (the embedded default model needs none).
    pub models: PathBuf,
    /// Backend of Mamba models: `native` or `onnx`.
    pub backend: Backend,
    /// ONNX Runtime library, if not in the default places.
    pub onnxruntime: Option<PathBuf>,
    /// Learned sources in stream mode: onboard samples between two velocity updates.
    pub learned_update_every: usize,
    /// Most live sessions.
    pub max_sessions: usize,
    /// Most vehicles whose calibration is kept after their sessions closed.
    pub max_vehicles: usize,
    /// Idle sessions are closed after this long (s).
    pub idle_timeout_s: f64,
    /// Samples may arrive this late (s) and still be applied in order.
    pub reorder_window_s: f64,
    /// A sample more than this far (s) ahead of its session's clock is refused (a clock
    /// that jumped); a vehicle whose clock restarted opens with `fresh`.
    pub max_time_jump_s: f64,
    /// Keys of the snapshots' HMAC: a file of hex keys (32 bytes or more), one per line,
    /// the first signs and every one is accepted (a rotation lists the new key first,
    /// the old after it). Replicas that hand sessions to each other share it; without
    /// it the server makes a key of its own at start and only its own snapshots load.
    pub snapshot_keys_file: Option<PathBuf>,
    /// Most samples per batch.
    pub max_batch_samples: usize,
    /// Most samples held back per session.
    pub max_pending_samples: usize,
    /// Largest gRPC message and REST body (bytes).
    pub max_message_bytes: usize,
    /// Answers queued per stream before the server stops reading it.
    pub stream_queue: usize,
    /// A stream that sends no message this long is ended with `DEADLINE_EXCEEDED` (s).
    pub stream_idle_s: f64,
    /// An HTTP client that has not sent its request headers this long is dropped (s).
    pub http_header_timeout_s: f64,
    /// A REST request whose body has not all arrived this long after its headers is
    /// answered 408 and its connection closed (s).
    pub http_body_timeout_s: f64,
    /// HTTP/2 initial stream window (bytes).
    pub http2_stream_window_bytes: u32,
    /// HTTP/2 initial connection window (bytes).
    pub http2_connection_window_bytes: u32,
    /// HTTP/2 streams per connection.
    pub max_concurrent_streams: u32,
    /// Connections each port holds open at once: past it, the next waits in the kernel's
    /// backlog until one closes (a vehicle keeps one; the process's open files stay
    /// within its limit).
    pub max_connections: usize,
    /// After SIGTERM the server drains at once (streams are ended `UNAVAILABLE`, new
    /// ones and opens refused, every session written to the store), and stays up
    /// NOT_SERVING until this long after the drain began (s), so that load balancers see
    /// it leave before it stops listening.
    pub shutdown_delay_s: f64,
    /// The drain's session writes get this long (s; at least three store timeouts and a
    /// second); once the server stops listening, so do the connections left. A shutdown
    /// takes at most `max(shutdown_delay_s, writes) + shutdown_grace_s`.
    pub shutdown_grace_s: f64,
    /// The session store (`redis://HOST:PORT/DB`, `rediss://` with TLS): replicas that
    /// share it and `snapshot_keys_file` continue each other's vehicles. Unset: sessions
    /// live in this process's memory only.
    pub store_url: Option<String>,
    /// A session that took samples is written to the store this often (s).
    pub snapshot_every_s: f64,
    /// A store command that takes longer fails (s): a session goes on without its write.
    pub store_timeout_s: f64,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            http_addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            metrics_addr: None,
            tls_cert_file: None,
            tls_key_file: None,
            tls_client_ca_file: None,
            jwks_file: None,
            jwt_issuer: None,
            jwt_audience: None,
            jwt_leeway_s: auth::DEFAULT_LEEWAY_S,
            insecure_plaintext: false,
            requests_per_identity_s: None,
            request_burst: None,
            max_sessions_per_identity: None,
            default_source: "evc-mamba".into(),
            default_imu_grade: crate::filter::ImuGrade::Navigation,
            default_imu_mount_auto: false,
            fallback: crate::session::DEFAULT_FALLBACK
                .iter()
                .map(|s| s.to_string())
                .collect(),
            integrity_risk: crate::session::Integrity::default().risk,
            alert_limit_m: crate::session::Integrity::default().alert_limit_m,
            models: PathBuf::from("models"),
            backend: Backend::Native,
            onnxruntime: None,
            learned_update_every: crate::velocity::registry::STREAM_EVERY,
            max_sessions: 1000,
            max_vehicles: 100_000,
            idle_timeout_s: 300.0,
            reorder_window_s: 0.0,
            max_time_jump_s: crate::session::MAX_TIME_JUMP_S,
            snapshot_keys_file: None,
            max_batch_samples: 10_000,
            max_pending_samples: 20_000,
            max_message_bytes: 4 << 20,
            stream_queue: 32,
            stream_idle_s: 60.0,
            http_header_timeout_s: 10.0,
            http_body_timeout_s: 30.0,
            http2_stream_window_bytes: 1 << 20,
            http2_connection_window_bytes: 16 << 20,
            max_concurrent_streams: 2048,
            max_connections: 10_000,
            shutdown_delay_s: 2.0,
            shutdown_grace_s: 10.0,
            store_url: None,
            snapshot_every_s: 1.0,
            store_timeout_s: 1.0,
        }
    }
}

impl ServeConfig {
    /// Reads a TOML file over the defaults.
    pub fn from_file(path: &Path) -> Result<ServeConfig, ServeError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ServeError::Config(format!("{}: {e}", path.display())))?;
        toml::from_str(&text).map_err(|e| ServeError::Config(format!("{}: {e}", path.display())))
    }

    /// The protection levels' settings.
    pub fn integrity(&self) -> crate::session::Integrity {
        crate::session::Integrity {
            risk: self.integrity_risk,
            alert_limit_m: self.alert_limit_m,
        }
    }

    /// Checks every value; the first problem names its key.
    pub fn check(&self) -> Result<(), ServeError> {
        let bad = |key: &str, why: &str| Err(ServeError::Config(format!("{key}: {why}")));
        self.integrity().check().map_err(ServeError::Config)?;
        if self.max_sessions == 0 {
            return bad("max_sessions", "must be at least 1");
        }
        if self.max_sessions_per_identity == Some(0) {
            return bad("max_sessions_per_identity", "must be at least 1");
        }
        if self.requests_per_identity_s.unwrap_or(0) > 1_000_000 {
            return bad("requests_per_identity_s", "must be at most 1000000");
        }
        if self.request_burst.unwrap_or(0) > 2_000_000 {
            return bad("request_burst", "must be at most 2000000");
        }
        if self.jwt_leeway_s > 3600 {
            return bad(
                "jwt_leeway_s",
                "must be at most 3600 (an hour of clock skew)",
            );
        }
        if self.tls_cert_file.is_some() != self.tls_key_file.is_some() {
            return bad(
                "tls_key_file",
                "give tls_cert_file and tls_key_file together",
            );
        }
        if self.tls_client_ca_file.is_some() && self.tls_cert_file.is_none() {
            return bad("tls_client_ca_file", "needs tls_cert_file and tls_key_file");
        }
        let tls = self.tls_cert_file.is_some();
        let tokens = self.jwks_file.is_some();
        let ports = [
            ("grpc_addr", Some(self.grpc_addr)),
            ("http_addr", Some(self.http_addr)),
            ("metrics_addr", self.metrics_addr),
        ];
        for (key, addr) in ports {
            let Some(addr) = addr else { continue };
            if addr.ip().is_loopback() || self.insecure_plaintext {
                continue;
            }
            if !tls {
                return Err(ServeError::Config(format!(
                    "{key}: {addr} is beyond loopback: serve it with TLS (tls_cert_file, \
                     tls_key_file), or set insecure_plaintext behind a proxy that does TLS"
                )));
            }
            if !tokens {
                return Err(ServeError::Config(format!(
                    "{key}: {addr} is beyond loopback: authenticate callers (jwks_file), or \
                     set insecure_plaintext behind a proxy that does"
                )));
            }
        }
        if self.max_vehicles == 0 {
            return bad("max_vehicles", "must be at least 1");
        }
        // bounded: each becomes a Duration, which a huge float cannot be
        if !(self.idle_timeout_s.is_finite()
            && self.idle_timeout_s > 0.0
            && self.idle_timeout_s <= 30.0 * 86_400.0)
        {
            return bad(
                "idle_timeout_s",
                "must be > 0 and at most 30 days (2592000 s)",
            );
        }
        if !(self.reorder_window_s.is_finite() && (0.0..=10.0).contains(&self.reorder_window_s)) {
            return bad("reorder_window_s", "must be within 0 .. 10 s");
        }
        if !(self.max_time_jump_s.is_finite()
            && self.max_time_jump_s > self.reorder_window_s
            && self.max_time_jump_s <= 3600.0)
        {
            return bad(
                "max_time_jump_s",
                "must be above reorder_window_s and at most 3600 s",
            );
        }
        if self.max_batch_samples > codec::MAX_DECODED_SAMPLES {
            return bad(
                "max_batch_samples",
                &format!(
                    "must be at most {} (what one message may decode into)",
                    codec::MAX_DECODED_SAMPLES
                ),
            );
        }
        if self.max_batch_samples == 0 || self.max_pending_samples < self.max_batch_samples {
            return bad(
                "max_pending_samples",
                "must be at least max_batch_samples (> 0)",
            );
        }
        if self.max_message_bytes < 1024 {
            return bad("max_message_bytes", "must be at least 1024");
        }
        if self.learned_update_every == 0 {
            return bad("learned_update_every", "must be at least 1");
        }
        if self.stream_queue == 0 {
            return bad("stream_queue", "must be at least 1");
        }
        if self.max_connections == 0 {
            return bad("max_connections", "must be at least 1");
        }
        if !(self.stream_idle_s.is_finite() && (1.0..=3600.0).contains(&self.stream_idle_s)) {
            return bad("stream_idle_s", "must be within 1 .. 3600 s");
        }
        if !(self.http_header_timeout_s.is_finite()
            && (0.1..=300.0).contains(&self.http_header_timeout_s))
        {
            return bad("http_header_timeout_s", "must be within 0.1 .. 300 s");
        }
        if !(self.http_body_timeout_s.is_finite()
            && (0.1..=3600.0).contains(&self.http_body_timeout_s))
        {
            return bad("http_body_timeout_s", "must be within 0.1 .. 3600 s");
        }
        if !(self.shutdown_delay_s.is_finite() && (0.0..=60.0).contains(&self.shutdown_delay_s)) {
            return bad("shutdown_delay_s", "must be within 0 .. 60 s");
        }
        if !(self.shutdown_grace_s.is_finite() && (0.0..=3600.0).contains(&self.shutdown_grace_s)) {
            return bad("shutdown_grace_s", "must be within 0 .. 3600 s");
        }
        if !(self.snapshot_every_s.is_finite() && (0.05..=3600.0).contains(&self.snapshot_every_s))
        {
            return bad("snapshot_every_s", "must be within 0.05 .. 3600 s");
        }
        if !(self.store_timeout_s.is_finite() && (0.01..=60.0).contains(&self.store_timeout_s)) {
            return bad("store_timeout_s", "must be within 0.01 .. 60 s");
        }
        if let Some(url) = &self.store_url
            && let Err(e) = redis::Client::open(url.as_str())
        {
            // the URL may hold a password: name the problem, not the URL
            return bad(
                "store_url",
                &format!("not a Redis URL (redis://HOST:PORT/DB): {:?}", e.kind()),
            );
        }
        if self.max_concurrent_streams == 0 {
            return bad("max_concurrent_streams", "must be at least 1");
        }
        if self.http2_stream_window_bytes < 65_535
            || self.http2_connection_window_bytes < self.http2_stream_window_bytes
        {
            return bad(
                "http2_connection_window_bytes",
                "windows must be >= 65535 and connection >= stream",
            );
        }
        Ok(())
    }

    /// What one caller may ask for, the defaults resolved.
    pub fn identity_limits(&self) -> IdentityLimits {
        let tokens = self.jwks_file.is_some();
        let per_s = self
            .requests_per_identity_s
            .unwrap_or(if tokens { 200 } else { 0 });
        IdentityLimits {
            requests_per_s: per_s,
            burst: self.request_burst.unwrap_or(per_s.saturating_mul(2)),
            max_sessions: self.max_sessions_per_identity.unwrap_or(if tokens {
                100
            } else {
                usize::MAX
            }),
        }
    }

    /// The token verifier of `jwks_file`, if any.
    fn authenticator(&self) -> Result<Option<auth::Authenticator>, ServeError> {
        let Some(path) = &self.jwks_file else {
            return Ok(None);
        };
        let text = std::fs::read_to_string(path)
            .map_err(|e| ServeError::Config(format!("jwks_file: cannot read it ({e})")))?;
        auth::Authenticator::from_jwks(
            &text,
            self.jwt_issuer.as_deref(),
            self.jwt_audience.as_deref(),
        )
        .map(|a| Some(a.with_leeway(self.jwt_leeway_s)))
        .map_err(|e| ServeError::Config(format!("jwks_file: {e}")))
    }

    /// The TLS files, if any.
    fn tls(&self) -> Result<Option<tls::TlsFiles>, ServeError> {
        match (&self.tls_cert_file, &self.tls_key_file) {
            (Some(cert), Some(key)) => {
                tls::TlsFiles::load(cert, key, self.tls_client_ca_file.as_deref()).map(Some)
            }
            _ => Ok(None),
        }
    }

    /// The snapshot keys: the configured file's, or a random key of this process.
    fn snapshot_keys(&self) -> Result<crate::session::SnapshotKeys, ServeError> {
        use crate::session::SnapshotKeys;
        match &self.snapshot_keys_file {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|e| {
                    ServeError::Config(format!("snapshot_keys_file: cannot read it ({e})"))
                })?;
                SnapshotKeys::from_hex_lines(&text)
                    .map_err(|e| ServeError::Config(format!("snapshot_keys_file: {e}")))
            }
            None => {
                tracing::info!(
                    "no snapshot_keys_file: snapshots are signed with a key of this process \
                     and load only here"
                );
                SnapshotKeys::random().map_err(ServeError::Config)
            }
        }
    }

    fn registry(&self) -> SourceRegistry {
        SourceRegistry::new(LearnedOptions {
            models: self.models.clone(),
            backend: self.backend,
            mode: Mode::Stream,
            window_stride: 5,
            stream_every: self.learned_update_every,
            onnxruntime: self.onnxruntime.clone(),
            error_models: true,
            error_model_overrides: Default::default(),
            gnss_error_model: None,
        })
    }
}

/// Serves the HTTP port: HTTP/1.1 and h2c (h2 by ALPN under TLS), upgrades, a bound on
/// how long a client may take to finish the TLS handshake and send its request headers
/// (a half-sent request is dropped after it, not held), the peer's address for the
/// handlers (`ConnectInfo`), and on `stop` no new connections while the open ones finish.
async fn serve_http(
    listener: TcpListener,
    app: axum::Router,
    tls: Option<tokio_rustls::TlsAcceptor>,
    header_timeout: Duration,
    connections: listen::Connections,
    stop: impl Future<Output = ()>,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
    use hyper_util::server::conn::auto::Builder;
    use hyper_util::server::graceful::GracefulShutdown;
    use hyper_util::service::TowerToHyperService;

    let mut builder = Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(header_timeout);
    // a peer gone without a word is found out, as on the gRPC port
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(Duration::from_secs(30))
        .keep_alive_timeout(Duration::from_secs(20));
    let builder = Arc::new(builder);
    let graceful = GracefulShutdown::new();
    tokio::pin!(stop);
    loop {
        // a place among the port's connections first: past them, the next waits in the
        // kernel's backlog until one closes
        let permit = tokio::select! {
            p = connections.admit() => p,
            _ = &mut stop => break,
        };
        tokio::select! {
            accepted = listener.accept() => {
                let (stream, peer) = match accepted {
                    Ok(s) => s,
                    Err(e) => {
                        // out of descriptors and the like: let them drain
                        tracing::warn!("HTTP accept: {e}");
                        tokio::time::sleep(listen::ACCEPT_BACKOFF).await;
                        continue;
                    }
                };
                let _ = stream.set_nodelay(true);
                let app = app.clone();
                let service = TowerToHyperService::new(tower::util::MapRequest::new(
                    app,
                    move |mut req: axum::extract::Request<hyper::body::Incoming>| {
                        req.extensions_mut().insert(axum::extract::ConnectInfo(peer));
                        req
                    },
                ));
                let (builder, watcher, tls) = (builder.clone(), graceful.watcher(), tls.clone());
                tokio::spawn(async move {
                    let _permit = permit;
                    let done = match tls {
                        None => {
                            let conn = builder
                                .serve_connection_with_upgrades(TokioIo::new(stream), service);
                            watcher.watch(conn.into_owned()).await
                        }
                        Some(acceptor) => {
                            let Ok(Ok(tls)) =
                                tokio::time::timeout(header_timeout, acceptor.accept(stream)).await
                            else {
                                tracing::debug!("HTTP TLS handshake from {peer} failed or timed out");
                                return;
                            };
                            let conn = builder
                                .serve_connection_with_upgrades(TokioIo::new(tls), service);
                            watcher.watch(conn.into_owned()).await
                        }
                    };
                    if let Err(e) = done {
                        tracing::debug!("HTTP connection: {e}");
                    }
                });
            }
            _ = &mut stop => break,
        }
    }
    drop(listener);
    graceful.shutdown().await;
    Ok(())
}

/// A bound, not yet serving server.
pub struct Server {
    config: ServeConfig,
    grpc: TcpListener,
    http: TcpListener,
    metrics: Option<TcpListener>,
    manager: Arc<SessionManager>,
    guard: Arc<Guard>,
    tls: Option<tls::TlsFiles>,
    persist: persist::Persist,
}

impl Server {
    /// Checks the configuration, loads the default source (a broken model fails here, not
    /// at the first vehicle) and binds both sockets.
    pub async fn bind(config: ServeConfig) -> Result<Server, ServeError> {
        config.check()?;
        let registry = config.registry();
        registry
            .prepare(&config.default_source)
            .map_err(|e| ServeError::Config(format!("default_source: {e}")))?;
        for name in &config.fallback {
            registry
                .prepare(name)
                .map_err(|e| ServeError::Config(format!("fallback: {e}")))?;
        }
        let limits = ManagerLimits {
            max_sessions: config.max_sessions,
            idle_timeout: Duration::from_secs_f64(config.idle_timeout_s),
            max_vehicles: config.max_vehicles,
            feed: FeedLimits {
                reorder_window: config.reorder_window_s,
                max_pending: config.max_pending_samples,
                max_batch: config.max_batch_samples,
                output_rate_hz: 0.0,
                max_time_jump: config.max_time_jump_s,
            },
            defaults: SessionDefaults {
                imu_grade: config.default_imu_grade,
                imu_mount_auto: config.default_imu_mount_auto,
                integrity: config.integrity(),
                fallback: config.fallback.clone(),
            },
        };
        let keys = config.snapshot_keys()?;
        let tls = config.tls()?;
        let guard = Arc::new(Guard::new(
            config.authenticator()?,
            config.identity_limits(),
        ));
        let manager = Arc::new(SessionManager::new(
            registry,
            limits,
            &config.default_source,
            keys,
        ));
        let store = match &config.store_url {
            Some(url) => Some(
                store::Store::connect(
                    url,
                    Duration::from_secs_f64(config.idle_timeout_s),
                    Duration::from_secs_f64(config.store_timeout_s),
                )
                .await
                .map_err(|e| ServeError::Config(format!("store_url: {e}")))?,
            ),
            None => None,
        };
        let persist = persist::Persist::new(
            manager.clone(),
            store,
            Duration::from_secs_f64(config.snapshot_every_s),
        );
        let grpc = TcpListener::bind(config.grpc_addr)
            .await
            .map_err(|e| ServeError::Io(format!("binding gRPC {}: {e}", config.grpc_addr)))?;
        let http = TcpListener::bind(config.http_addr)
            .await
            .map_err(|e| ServeError::Io(format!("binding HTTP {}: {e}", config.http_addr)))?;
        let metrics = match config.metrics_addr {
            Some(addr) => Some(
                TcpListener::bind(addr)
                    .await
                    .map_err(|e| ServeError::Io(format!("binding metrics {addr}: {e}")))?,
            ),
            None => None,
        };
        Ok(Server {
            config,
            grpc,
            http,
            metrics,
            manager,
            guard,
            tls,
            persist,
        })
    }

    /// The bound gRPC address (port 0 resolved).
    pub fn grpc_addr(&self) -> Option<SocketAddr> {
        self.grpc.local_addr().ok()
    }

    /// The bound HTTP address.
    pub fn http_addr(&self) -> Option<SocketAddr> {
        self.http.local_addr().ok()
    }

    /// The bound metrics address, if `/metrics` has a port of its own.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics.as_ref().and_then(|l| l.local_addr().ok())
    }

    /// Does it serve TLS (both ports)?
    pub fn serves_tls(&self) -> bool {
        self.tls.is_some()
    }

    /// How the server meets its callers, for its start line: `TLS`, `mTLS` or
    /// `plaintext`, and `tokens` or `no authentication`.
    pub fn security(&self) -> String {
        let transport = match &self.tls {
            Some(t) if t.mutual() => "mTLS",
            Some(_) => "TLS",
            None => "plaintext",
        };
        let auth = if self.guard.authenticates() {
            "tokens"
        } else {
            "no authentication"
        };
        format!("{transport}, {auth}")
    }

    /// Serves until `shutdown` resolves; then drains (see
    /// [`ServeConfig::shutdown_delay_s`] and [`ServeConfig::shutdown_grace_s`]).
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        use proto::localization_server::LocalizationServer;

        let metrics = metrics_exporter_prometheus::PrometheusBuilder::new()
            .set_buckets(&[1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1])
            .ok()
            .and_then(|b| b.install_recorder().ok());
        if metrics.is_some() {
            self::metrics::describe();
        }
        let (health, health_service) = tonic_health::server::health_reporter();
        health
            .set_serving::<LocalizationServer<Localization>>()
            .await;
        let reflection_v1 = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()
            .map_err(|e| ServeError::Io(format!("reflection: {e}")))?;
        let reflection_v1alpha = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1alpha()
            .map_err(|e| ServeError::Io(format!("reflection: {e}")))?;
        let limits = grpc::StreamLimits {
            queue: self.config.stream_queue,
            idle: Duration::from_secs_f64(self.config.stream_idle_s),
            max_message: self.config.max_message_bytes,
        };
        let (drain_tx, drain_rx) = tokio::sync::watch::channel(false);
        let live = live::Live::new(self.manager.clone(), drain_rx.clone());
        let service = LocalizationServer::new(
            Localization::new(self.manager.clone(), self.guard.clone(), limits)
                .with_drain(drain_rx)
                .with_persist(self.persist.clone()),
        )
        .max_decoding_message_size(limits.decoding_limit())
        .max_encoding_message_size(self.config.max_message_bytes.max(16 << 20));

        // one signal, three listeners: the gRPC and HTTP servers and the evictor
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let ready = Arc::new(AtomicBool::new(true));
        {
            let ready = ready.clone();
            let health = health.clone();
            let persist = self.persist.clone();
            let delay = Duration::from_secs_f64(self.config.shutdown_delay_s);
            // the drain's writes get the grace period, and at least one write's time (a
            // write under way, then its own): a store that hangs does not hold the
            // process past it
            let writes_for = Duration::from_secs_f64(self.config.shutdown_grace_s).max(
                Duration::from_secs_f64(3.0 * self.config.store_timeout_s + 1.0),
            );
            tokio::spawn(async move {
                shutdown.await;
                tracing::info!(
                    "draining: NOT_SERVING, open streams ended UNAVAILABLE, new ones refused; \
                     stopping in {delay:?}"
                );
                ready.store(false, Ordering::SeqCst);
                // the overall health (the empty service name) too: that is what load
                // balancers and Kubernetes ask
                health
                    .set_service_status("", tonic_health::ServingStatus::NotServing)
                    .await;
                health
                    .set_not_serving::<LocalizationServer<Localization>>()
                    .await;
                let drained = std::time::Instant::now();
                let _ = drain_tx.send(true);
                // each stream writes its own session before it ends; then the rest
                if tokio::time::timeout(writes_for, persist.flush_all(drained))
                    .await
                    .is_err()
                {
                    tracing::warn!(
                        "the session store did not take every session's last state in \
                         {writes_for:?}: the rest continue from their last periodic write"
                    );
                }
                tokio::time::sleep(delay.saturating_sub(drained.elapsed())).await;
                let _ = stop_tx.send(true);
                // the streams have ended: nothing is left for the drain's receivers
                drop(drain_tx);
            });
        }
        let wait = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
            let _ = rx.wait_for(|s| *s).await;
        };
        {
            let manager = self.manager.clone();
            let mut rx = stop_rx.clone();
            let exporter = metrics.clone();
            let guard = self.guard.clone();
            let persist = self.persist.clone();
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(Duration::from_secs(5));
                loop {
                    tokio::select! {
                        _ = tick.tick() => {
                            let n = manager.evict_idle();
                            if n > 0 {
                                tracing::info!("evicted {n} idle sessions");
                            }
                            // the exporter holds every histogram sample until it folds
                            // them in: without a scrape they would pile up unbounded
                            if let Some(h) = &exporter {
                                h.run_upkeep();
                            }
                            guard.upkeep();
                            persist.prune();
                        }
                        _ = rx.wait_for(|s| *s) => break,
                    }
                }
            });
        }
        let grace = Duration::from_secs_f64(self.config.shutdown_grace_s);
        let handshake = Duration::from_secs_f64(self.config.http_header_timeout_s);
        let mut builder = tonic::transport::Server::builder();
        if let Some(t) = &self.tls {
            builder = builder
                .tls_config(t.grpc(handshake))
                .map_err(|e| ServeError::Config(format!("TLS: {e}")))?;
        }
        let http_tls = self.tls.as_ref().map(tls::TlsFiles::http).transpose()?;
        let grpc = builder
            .initial_stream_window_size(self.config.http2_stream_window_bytes)
            .initial_connection_window_size(self.config.http2_connection_window_bytes)
            .max_concurrent_streams(self.config.max_concurrent_streams)
            .http2_max_pending_accept_reset_streams(Some(4096))
            .http2_keepalive_interval(Some(Duration::from_secs(30)))
            .add_service(health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(service)
            .serve_with_incoming_shutdown(
                listen::Accepting::new(
                    self.grpc,
                    listen::Connections::new(self.config.max_connections),
                ),
                wait(stop_rx.clone()),
            );
        let state = rest::Rest {
            manager: self.manager.clone(),
            guard: self.guard.clone(),
            metrics,
            ready,
            persist: self.persist.clone(),
            live,
        };
        // with a port of its own, /metrics is served there alone: an operator who gave it
        // one keeps the fleet's numbers off the port vehicles reach
        let metrics_here = self.metrics.is_none();
        if let Some(listener) = self.metrics {
            let app = rest::metrics_router(state.clone());
            tokio::spawn(serve_http(
                listener,
                app,
                http_tls.clone(),
                handshake,
                listen::Connections::new(self.config.max_connections),
                wait(stop_rx.clone()),
            ));
        }
        let app = rest::router(
            state,
            rest::BodyLimits {
                max_bytes: self.config.max_message_bytes,
                timeout: Duration::from_secs_f64(self.config.http_body_timeout_s),
            },
            metrics_here,
        );
        let http = serve_http(
            self.http,
            app,
            http_tls,
            handshake,
            listen::Connections::new(self.config.max_connections),
            wait(stop_rx.clone()),
        );
        let grpc = tokio::spawn(grpc);
        let http = tokio::spawn(http);
        let mut rx = stop_rx;
        let drained = async {
            let g = grpc.await;
            let h = http.await;
            (g, h)
        };
        tokio::pin!(drained);
        let (g, h) = tokio::select! {
            r = &mut drained => r,
            _ = async { let _ = rx.wait_for(|s| *s).await; tokio::time::sleep(grace).await; } => {
                tracing::warn!("streams still open after {grace:?}: closing");
                return Ok(());
            }
        };
        g.map_err(|e| ServeError::Io(e.to_string()))?
            .map_err(|e| ServeError::Io(format!("gRPC: {e}")))?;
        h.map_err(|e| ServeError::Io(e.to_string()))?
            .map_err(|e| ServeError::Io(format!("HTTP: {e}")))?;
        Ok(())
    }
}

/// Applies a batch to a session from an async task. A session busy with another batch
/// (the same vehicle's, sent at once) is waited for on the blocking pool: waited for on
/// this worker thread, which every vehicle's requests share, a vehicle that sent batches
/// side by side would hold up the fleet.
async fn push(
    manager: &Arc<SessionManager>,
    id: &str,
    samples: Vec<(usize, crate::sensors::Sample)>,
) -> Result<crate::session::Pushed, crate::session::ManagerError> {
    use crate::session::{ManagerError, TryPush};
    match manager.try_push(id, samples) {
        Ok(pushed) => Ok(pushed),
        Err(TryPush::Failed(e)) => Err(e),
        Err(TryPush::Busy(samples)) => {
            let (manager, id) = (manager.clone(), id.to_string());
            tokio::task::spawn_blocking(move || manager.push(&id, samples))
                .await
                .unwrap_or_else(|e| Err(ManagerError::Internal(format!("a batch's task: {e}"))))
        }
    }
}

/// Runs a call on session `id` from an async task: on the blocking pool if the session
/// is busy (as [`push`] does), so that waiting for it holds up no worker thread.
async fn unblocked<T: Send + 'static>(
    manager: &Arc<SessionManager>,
    id: &str,
    call: impl FnOnce(&SessionManager) -> Result<T, crate::session::ManagerError> + Send + 'static,
) -> Result<T, crate::session::ManagerError> {
    if !manager.is_busy(id) {
        return call(manager);
    }
    blocking(manager, call).await
}

/// Runs a call on the blocking pool: one that may wait on sessions' locks (a list, a
/// resumed open) or restore a snapshot, which on an async worker, shared by every
/// vehicle's requests, would hold them all up behind one busy session.
async fn blocking<T: Send + 'static>(
    manager: &Arc<SessionManager>,
    call: impl FnOnce(&SessionManager) -> Result<T, crate::session::ManagerError> + Send + 'static,
) -> Result<T, crate::session::ManagerError> {
    let manager = manager.clone();
    tokio::task::spawn_blocking(move || call(&manager))
        .await
        .unwrap_or_else(|e| {
            Err(crate::session::ManagerError::Internal(format!(
                "a session's task: {e}"
            )))
        })
}

/// The live sessions a caller may see (a vehicle's token its own vehicle's), off the
/// async workers (see [`blocking`]).
async fn listed(
    manager: &Arc<SessionManager>,
    caller: &auth::Caller,
) -> Vec<crate::session::SessionInfo> {
    let vehicle = caller.vehicle().map(str::to_string);
    let all = blocking(manager, move |m| Ok(m.list_of(vehicle.as_deref())))
        .await
        .unwrap_or_default();
    all.into_iter()
        .filter(|i| caller.may_act_for(&i.vehicle_id, "").is_ok())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_a_configuration_gives_are_bounded() {
        assert!(ServeConfig::default().check().is_ok());
        for (key, set) in [
            (
                "idle_timeout_s",
                (|c: &mut ServeConfig| c.idle_timeout_s = 1e20) as fn(&mut _),
            ),
            ("idle_timeout_s", |c| c.idle_timeout_s = f64::NAN),
            ("shutdown_grace_s", |c| c.shutdown_grace_s = 1e20),
            ("shutdown_grace_s", |c| c.shutdown_grace_s = -1.0),
            ("http_body_timeout_s", |c| c.http_body_timeout_s = 0.0),
            ("http_body_timeout_s", |c| {
                c.http_body_timeout_s = f64::INFINITY
            }),
        ] {
            let mut c = ServeConfig::default();
            set(&mut c);
            let e = c.check().expect_err("refused").to_string();
            assert!(e.contains(key), "{e}");
            // what the server makes of the ones it accepts
            let mut ok = ServeConfig::default();
            (ok.idle_timeout_s, ok.shutdown_grace_s) = (30.0 * 86_400.0, 3600.0);
            assert!(ok.check().is_ok());
            let _ = (
                Duration::from_secs_f64(ok.idle_timeout_s),
                Duration::from_secs_f64(ok.shutdown_grace_s),
            );
        }
    }

    #[test]
    fn a_batch_for_a_busy_session_waits_off_the_async_workers() {
        use crate::sensors::samples::imu;
        use crate::session::{OpenSpec, SnapshotKeys};
        use std::sync::mpsc::channel;
        let manager = Arc::new(SessionManager::new(
            SourceRegistry::new(Default::default()),
            ManagerLimits::default(),
            "none",
            SnapshotKeys::random().expect("key"),
        ));
        let a = manager
            .open(OpenSpec::new("a", "none"))
            .expect("a")
            .session_id;
        let a_id = a.clone();
        let b = manager
            .open(OpenSpec::new("b", "none"))
            .expect("b")
            .session_id;
        // a's batch in progress on another thread, until told to end
        let (held, release) = (channel(), channel::<()>());
        let busy = manager.get(&a).expect("live");
        let holder = std::thread::spawn(move || {
            let _guard = busy.lock();
            let _ = held.0.send(());
            let _ = release.1.recv();
        });
        held.1.recv().expect("held");
        // one worker thread: a second batch of a, waited for on it, would leave none for b
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .expect("runtime");
        let (done, finished) = channel();
        let m = manager.clone();
        let driver = std::thread::spawn(move || {
            runtime.block_on(async move {
                let waiting = tokio::spawn({
                    let (m, a) = (m.clone(), a.clone());
                    async move { push(&m, &a, vec![(0, imu(0.01))]).await.is_ok() }
                });
                let reading = tokio::spawn({
                    let (m, a) = (m.clone(), a.clone());
                    async move {
                        let id = a.clone();
                        unblocked(&m, &a, move |m| m.with(&id, |s| s.info().vehicle_id)).await
                    }
                });
                // a list, which reads every session, a's among them
                let listing = tokio::spawn({
                    let m = m.clone();
                    async move { listed(&m, &auth::Caller::Anonymous(None)).await.len() }
                });
                tokio::time::sleep(Duration::from_millis(200)).await;
                let other =
                    tokio::spawn(async move { push(&m, &b, vec![(0, imu(0.01))]).await.is_ok() });
                let _ = done.send(other.await.ok());
                let read = reading.await.ok().and_then(Result::ok);
                let both = listing.await.ok() == Some(2);
                waiting
                    .await
                    .ok()
                    .filter(|_| read.as_deref() == Some("a") && both)
            })
        });
        let b_pushed = finished.recv_timeout(Duration::from_secs(60));
        // whose a is, without waiting on it (a caller's permission is checked so)
        assert_eq!(manager.vehicle_of(&a_id).ok().as_deref(), Some("a"));
        let _ = release.0.send(());
        holder.join().expect("holder");
        assert_eq!(b_pushed, Ok(Some(true)), "b waited on a's session");
        // and a's batch went in, and its read and the list were answered, once a was free
        assert_eq!(driver.join().expect("driver"), Some(true));
    }
}
