//! `driftless serve`: the localization service (gRPC and REST), configured from a TOML
//! file, `DRIFTLESS_*` environment variables and flags, in rising precedence.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Args;

use driftless::server::{ServeConfig, Server};
use driftless::velocity::registry::Backend;

/// Arguments of `driftless serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// TOML configuration file (keys: docs/service.md); flags and environment win.
    #[arg(long, env = "DRIFTLESS_CONFIG")]
    config: Option<PathBuf>,
    /// gRPC listen address.
    #[arg(long, env = "DRIFTLESS_GRPC_ADDR")]
    grpc: Option<SocketAddr>,
    /// REST, health and metrics listen address.
    #[arg(long, env = "DRIFTLESS_HTTP_ADDR")]
    http: Option<SocketAddr>,
    /// Velocity source of sessions that name none (default evc-mamba, the embedded model).
    #[arg(long, env = "DRIFTLESS_DEFAULT_SOURCE")]
    default_source: Option<String>,
    /// IMU grade of sessions that name none: navigation, tactical, automotive, consumer.
    #[arg(long, env = "DRIFTLESS_DEFAULT_IMU_GRADE")]
    default_imu_grade: Option<driftless::filter::ImuGrade>,
    /// Sessions that send no IMU mount estimate it from the data (mount: auto).
    #[arg(long, env = "DRIFTLESS_DEFAULT_IMU_MOUNT_AUTO")]
    default_imu_mount_auto: Option<bool>,
    /// Velocity sources to fall back to, in order, when a session's own is suspended
    /// (comma-separated; default kinematic; "none" for no fallback but no correction).
    #[arg(long, env = "DRIFTLESS_FALLBACK", value_delimiter = ',')]
    fallback: Option<Vec<String>>,
    /// Probability per pose that the error exceeds its protection level (default 1e-3).
    #[arg(long, env = "DRIFTLESS_INTEGRITY_RISK")]
    integrity_risk: Option<f64>,
    /// Horizontal alert limit in metres (default 1.5).
    #[arg(long, env = "DRIFTLESS_ALERT_LIMIT_M")]
    alert_limit_m: Option<f64>,
    /// Folder of model bundles by name.
    #[arg(long, env = "DRIFTLESS_MODELS")]
    models: Option<PathBuf>,
    /// Backend of Mamba models: native or onnx.
    #[arg(long, env = "DRIFTLESS_BACKEND")]
    backend: Option<Backend>,
    /// ONNX Runtime library (libonnxruntime.so.1.31.1).
    #[arg(long, env = "DRIFTLESS_ONNXRUNTIME")]
    onnxruntime: Option<PathBuf>,
    /// Most live sessions.
    #[arg(long, env = "DRIFTLESS_MAX_SESSIONS")]
    max_sessions: Option<usize>,
    /// Most vehicles whose calibration is kept after their sessions closed.
    #[arg(long, env = "DRIFTLESS_MAX_VEHICLES")]
    max_vehicles: Option<usize>,
    /// Idle sessions are closed after this many seconds.
    #[arg(long, env = "DRIFTLESS_IDLE_TIMEOUT_S")]
    idle_timeout_s: Option<f64>,
    /// Samples may arrive this many seconds late and still be applied in order.
    #[arg(long, env = "DRIFTLESS_REORDER_WINDOW_S")]
    reorder_window_s: Option<f64>,
    /// A sample more than this far (s) ahead of its session's clock is refused.
    #[arg(long, env = "DRIFTLESS_MAX_TIME_JUMP_S")]
    max_time_jump_s: Option<f64>,
    /// File of the snapshots' HMAC keys (hex, one per line; the first signs).
    #[arg(long, env = "DRIFTLESS_SNAPSHOT_KEYS_FILE")]
    snapshot_keys_file: Option<std::path::PathBuf>,
    /// An HTTP client that has not sent its headers this long (s) is dropped.
    #[arg(long, env = "DRIFTLESS_HTTP_HEADER_TIMEOUT_S")]
    http_header_timeout_s: Option<f64>,
    /// A REST body not all arrived this long (s) after its headers is answered 408.
    #[arg(long, env = "DRIFTLESS_HTTP_BODY_TIMEOUT_S")]
    http_body_timeout_s: Option<f64>,
    /// A stream that sends nothing this long (s) is ended.
    #[arg(long, env = "DRIFTLESS_STREAM_IDLE_S")]
    stream_idle_s: Option<f64>,
    /// Largest gRPC message and REST body (bytes).
    #[arg(long, env = "DRIFTLESS_MAX_MESSAGE_BYTES")]
    max_message_bytes: Option<usize>,
    /// `/metrics` on a port of its own instead (the HTTP port then answers it 404).
    #[arg(long, env = "DRIFTLESS_METRICS_ADDR")]
    metrics: Option<SocketAddr>,
    /// The server's TLS certificate chain (PEM); with --tls-key both ports speak TLS.
    #[arg(long, env = "DRIFTLESS_TLS_CERT_FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// Its private key (PEM).
    #[arg(long, env = "DRIFTLESS_TLS_KEY_FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// A CA (PEM) whose client certificates are required (mTLS).
    #[arg(long, env = "DRIFTLESS_TLS_CLIENT_CA_FILE")]
    tls_client_ca: Option<PathBuf>,
    /// The JWKS of the bearer tokens' keys: callers must present a token.
    #[arg(long, env = "DRIFTLESS_JWKS_FILE")]
    jwks: Option<PathBuf>,
    /// Tokens must carry this issuer (`iss`).
    #[arg(long, env = "DRIFTLESS_JWT_ISSUER")]
    jwt_issuer: Option<String>,
    /// Tokens must carry this audience (`aud`).
    #[arg(long, env = "DRIFTLESS_JWT_AUDIENCE")]
    jwt_audience: Option<String>,
    /// Clock skew allowed on a token's `exp` and `nbf` (s; default 30).
    #[arg(long, env = "DRIFTLESS_JWT_LEEWAY_S")]
    jwt_leeway_s: Option<u64>,
    /// Listen beyond loopback without TLS or tokens (behind a proxy that does both);
    /// `--insecure-plaintext false` (or the variable `false`) turns a file's `true` off.
    #[arg(long, env = "DRIFTLESS_INSECURE_PLAINTEXT", num_args = 0..=1,
          default_missing_value = "true")]
    insecure_plaintext: Option<bool>,
    /// Requests per second of one caller (0: unlimited; default 200 with --jwks, else
    /// unlimited).
    #[arg(long, env = "DRIFTLESS_REQUESTS_PER_IDENTITY_S")]
    requests_per_identity_s: Option<u32>,
    /// Requests above the rate a burst may take.
    #[arg(long, env = "DRIFTLESS_REQUEST_BURST")]
    request_burst: Option<u32>,
    /// Live sessions one caller may have opened (operators are exempt; default 100 with
    /// --jwks, else unlimited).
    #[arg(long, env = "DRIFTLESS_MAX_SESSIONS_PER_IDENTITY")]
    max_sessions_per_identity: Option<usize>,
    /// The session store (`redis://HOST:PORT/DB`): replicas that share it (and
    /// `--snapshot-keys-file`) continue each other's vehicles.
    #[arg(long, env = "DRIFTLESS_STORE_URL", hide_env_values = true)]
    store_url: Option<String>,
    /// A session that took samples is written to the store this often (s; default 1).
    #[arg(long, env = "DRIFTLESS_SNAPSHOT_EVERY_S")]
    snapshot_every_s: Option<f64>,
    /// On SIGTERM the server drains, then stays up NOT_SERVING this long (s; default 2),
    /// counted from the drain's start.
    #[arg(long, env = "DRIFTLESS_SHUTDOWN_DELAY_S")]
    shutdown_delay_s: Option<f64>,
    /// The drain's last session writes, and then the connections left, each get this
    /// long (s; default 10).
    #[arg(long, env = "DRIFTLESS_SHUTDOWN_GRACE_S")]
    shutdown_grace_s: Option<f64>,
    /// A session store command that takes longer fails (s; default 1).
    #[arg(long, env = "DRIFTLESS_STORE_TIMEOUT_S")]
    store_timeout_s: Option<f64>,
    /// A learned source runs its model every this many onboard samples (default 5).
    #[arg(long, env = "DRIFTLESS_LEARNED_UPDATE_EVERY")]
    learned_update_every: Option<usize>,
    /// Samples one batch may carry (default 10000).
    #[arg(long, env = "DRIFTLESS_MAX_BATCH_SAMPLES")]
    max_batch_samples: Option<usize>,
    /// Samples a session may hold back, out of order (default 20000).
    #[arg(long, env = "DRIFTLESS_MAX_PENDING_SAMPLES")]
    max_pending_samples: Option<usize>,
    /// Answers queued per stream before the server stops reading it (default 32).
    #[arg(long, env = "DRIFTLESS_STREAM_QUEUE")]
    stream_queue: Option<usize>,
    /// HTTP/2 initial stream window (bytes; default 1 MiB).
    #[arg(long, env = "DRIFTLESS_HTTP2_STREAM_WINDOW_BYTES")]
    http2_stream_window_bytes: Option<u32>,
    /// HTTP/2 initial connection window (bytes; default 16 MiB).
    #[arg(long, env = "DRIFTLESS_HTTP2_CONNECTION_WINDOW_BYTES")]
    http2_connection_window_bytes: Option<u32>,
    /// HTTP/2 streams per connection (default 2048).
    #[arg(long, env = "DRIFTLESS_MAX_CONCURRENT_STREAMS")]
    max_concurrent_streams: Option<u32>,
    /// Connections each port holds open at once; more wait until one closes (default
    /// 10000).
    #[arg(long, env = "DRIFTLESS_MAX_CONNECTIONS")]
    max_connections: Option<usize>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

impl ServeArgs {
    fn config(&self) -> anyhow::Result<ServeConfig> {
        let mut c = match &self.config {
            Some(p) => ServeConfig::from_file(p)?,
            None => ServeConfig::default(),
        };
        macro_rules! over {
            ($($field:ident => $key:ident),*) => {$(
                if let Some(v) = &self.$field {
                    c.$key = v.clone();
                }
            )*};
        }
        over!(grpc => grpc_addr, http => http_addr, default_source => default_source, models => models,
              default_imu_grade => default_imu_grade, default_imu_mount_auto => default_imu_mount_auto,
              integrity_risk => integrity_risk, alert_limit_m => alert_limit_m, fallback => fallback,
              backend => backend, max_sessions => max_sessions, max_vehicles => max_vehicles,
              idle_timeout_s => idle_timeout_s,
              reorder_window_s => reorder_window_s, max_time_jump_s => max_time_jump_s,
              stream_idle_s => stream_idle_s, http_header_timeout_s => http_header_timeout_s,
              http_body_timeout_s => http_body_timeout_s,
              max_message_bytes => max_message_bytes, snapshot_every_s => snapshot_every_s,
              shutdown_delay_s => shutdown_delay_s, shutdown_grace_s => shutdown_grace_s,
              store_timeout_s => store_timeout_s, learned_update_every => learned_update_every,
              max_batch_samples => max_batch_samples, max_pending_samples => max_pending_samples,
              stream_queue => stream_queue, http2_stream_window_bytes => http2_stream_window_bytes,
              http2_connection_window_bytes => http2_connection_window_bytes,
              max_concurrent_streams => max_concurrent_streams, max_connections => max_connections,
              insecure_plaintext => insecure_plaintext);
        macro_rules! some {
            ($($field:ident => $key:ident),*) => {$(
                if self.$field.is_some() {
                    c.$key = self.$field.clone();
                }
            )*};
        }
        some!(onnxruntime => onnxruntime, metrics => metrics_addr, tls_cert => tls_cert_file,
              tls_key => tls_key_file, tls_client_ca => tls_client_ca_file, jwks => jwks_file,
              jwt_issuer => jwt_issuer, jwt_audience => jwt_audience,
              requests_per_identity_s => requests_per_identity_s, request_burst => request_burst,
              max_sessions_per_identity => max_sessions_per_identity, store_url => store_url);
        if let Some(s) = self.jwt_leeway_s {
            c.jwt_leeway_s = s;
        }
        if self.snapshot_keys_file.is_some() {
            c.snapshot_keys_file = self.snapshot_keys_file.clone();
        }
        c.check()?;
        Ok(c)
    }
}

async fn signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(_) => {
                    let _ = ctrl_c.await;
                    return;
                }
            };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}

/// Runs the server until SIGTERM or Ctrl-C.
pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let config = args.config()?;
    if args.print_config {
        print!("{}", toml::to_string(&config)?);
        return Ok(());
    }
    match driftless::server::listen::raise_open_files() {
        Ok(n) => {
            tracing::info!("open files: up to {n}");
            let ports = 2 + usize::from(config.metrics_addr.is_some());
            let wanted = ports
                .saturating_mul(config.max_connections)
                .saturating_add(256);
            if wanted as u64 > n {
                tracing::warn!(
                    "max_connections ({}) on {ports} ports, and the server's own files, are \
                     more than the {n} open files the process may have: past them the \
                     listeners pause between accepts",
                    config.max_connections
                );
            }
        }
        Err(e) => tracing::warn!("open-file limit not raised: {e}"),
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let server = Server::bind(config).await?;
        let (g, h) = (server.grpc_addr(), server.http_addr());
        // one line tests and scripts read the ports from
        println!(
            "driftless: serving gRPC on {}, HTTP on {}{}",
            g.map_or("?".into(), |a| a.to_string()),
            h.map_or("?".into(), |a| a.to_string()),
            server
                .metrics_addr()
                .map_or(String::new(), |a| format!(", metrics on {a}"))
        );
        if let Some(a) = h {
            let scheme = if server.serves_tls() { "https" } else { "http" };
            eprintln!("driftless: live view on {scheme}://{a}/ui/");
        }
        eprintln!("driftless: {}", server.security());
        server.run(signal()).await?;
        anyhow::Ok(())
    })
}
