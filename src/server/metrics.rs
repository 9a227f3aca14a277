//! The transports' Prometheus metrics, and every metric of the server described and
//! registered when it starts, so that a fresh server's `/metrics` lists them all with
//! their `# HELP`.

use std::time::Duration;

/// The gRPC methods, as counted.
const RPCS: [&str; 7] = [
    "Stream",
    "CreateSession",
    "GetSession",
    "ResetSession",
    "CloseSession",
    "GetVehicleCalibration",
    "ListSessions",
];

/// One gRPC call: by method and status code, and its time (a stream's from open to end).
pub fn rpc(method: &'static str, code: tonic::Code, took: Duration) {
    let code = format!("{code:?}");
    metrics::counter!("driftless_grpc_requests_total", "method" => method, "code" => code)
        .increment(1);
    metrics::histogram!("driftless_grpc_request_seconds", "method" => method)
        .record(took.as_secs_f64());
}

/// One HTTP request: by route, method and status, and its time.
pub fn http(route: String, method: String, status: u16, took: Duration) {
    metrics::counter!(
        "driftless_http_requests_total",
        "route" => route.clone(),
        "method" => method,
        "status" => status.to_string()
    )
    .increment(1);
    metrics::histogram!("driftless_http_request_seconds", "route" => route)
        .record(took.as_secs_f64());
}

/// The reasons a request is refused at the door, as counted.
pub const REFUSALS: [&str; 8] = [
    "auth_missing",
    "auth_invalid",
    "auth_expired",
    "forbidden",
    "rate",
    "session_quota",
    "server_full",
    "live_watchers",
];

/// A request refused for `reason` (one of [`REFUSALS`]).
pub fn refusal(reason: &'static str) {
    metrics::counter!("driftless_refusals_total", "reason" => reason).increment(1);
}

/// A live-view stream opened (+1) or ended (-1).
pub fn live_streams(delta: f64) {
    metrics::gauge!("driftless_live_streams").increment(delta);
}

/// One snapshot written to the session store (or not).
pub fn store_write(
    bytes: usize,
    appended: bool,
    took: Duration,
    out: Result<super::store::Put, ()>,
) {
    use super::store::Put;
    let outcome = match out {
        Ok(Put::Stored) => "ok",
        Ok(Put::Moved) => "moved",
        Ok(Put::Diverged) => "diverged",
        Err(()) => "failed",
    };
    metrics::counter!("driftless_store_writes_total", "outcome" => outcome).increment(1);
    if out == Ok(Put::Stored) {
        metrics::counter!("driftless_store_written_bytes_total").increment(bytes as u64);
        if appended {
            metrics::counter!("driftless_store_appends_total").increment(1);
        }
    }
    metrics::histogram!("driftless_store_write_seconds").record(took.as_secs_f64());
}

/// What an open of a vehicle not held here found in the session store.
pub const STORE_LOADS: [&str; 4] = ["loaded", "none", "unusable", "failed"];

/// An open looked the vehicle up in the store: one of [`STORE_LOADS`].
pub fn store_load(outcome: &'static str) {
    metrics::counter!("driftless_store_loads_total", "outcome" => outcome).increment(1);
}

/// Describes every metric and registers those that count from zero.
pub fn describe() {
    metrics::describe_counter!(
        "driftless_grpc_requests_total",
        "gRPC calls by method and status code"
    );
    metrics::describe_histogram!(
        "driftless_grpc_request_seconds",
        metrics::Unit::Seconds,
        "gRPC call time by method (a stream: open to end)"
    );
    metrics::describe_counter!(
        "driftless_http_requests_total",
        "HTTP requests by route, method and status"
    );
    metrics::describe_histogram!(
        "driftless_http_request_seconds",
        metrics::Unit::Seconds,
        "HTTP request time by route"
    );
    metrics::describe_counter!(
        "driftless_refusals_total",
        "requests refused by authentication (auth_*), authorization (forbidden) and limits \
         (rate, session_quota, server_full, live_watchers)"
    );
    metrics::describe_gauge!(
        "driftless_live_streams",
        "Live-view event streams open (fleet table and vehicle traces)"
    );
    metrics::gauge!("driftless_live_streams").set(0.0);
    for reason in REFUSALS {
        metrics::counter!("driftless_refusals_total", "reason" => reason).absolute(0);
    }
    metrics::describe_counter!(
        "driftless_store_writes_total",
        "Session snapshots written to the session store, by outcome (ok; failed; moved: \
         refused, a newer session of the vehicle owns it, and the session was closed here; \
         diverged: refused, the logs are not where the session's last write left them, \
         and its next write replaces them)"
    );
    metrics::describe_counter!(
        "driftless_store_written_bytes_total",
        metrics::Unit::Bytes,
        "Bytes of the snapshots written to the session store"
    );
    metrics::describe_counter!(
        "driftless_store_appends_total",
        "Snapshot writes that appended to the delay's logs in the store instead of \
         writing them anew (`docs/service.md`)"
    );
    metrics::counter!("driftless_store_appends_total").absolute(0);
    metrics::describe_histogram!(
        "driftless_store_write_seconds",
        metrics::Unit::Seconds,
        "Time of one snapshot write to the session store"
    );
    metrics::describe_counter!(
        "driftless_store_loads_total",
        "Opens of a vehicle not held here, by what the session store had: loaded, none, \
         unusable (did not load here: opened anew), failed (the store did not answer)"
    );
    for outcome in ["ok", "failed", "moved", "diverged"] {
        metrics::counter!("driftless_store_writes_total", "outcome" => outcome).absolute(0);
    }
    for outcome in STORE_LOADS {
        metrics::counter!("driftless_store_loads_total", "outcome" => outcome).absolute(0);
    }
    for method in RPCS {
        metrics::counter!("driftless_grpc_requests_total", "method" => method, "code" => "Ok")
            .absolute(0);
    }
    crate::session::describe_metrics();
}
