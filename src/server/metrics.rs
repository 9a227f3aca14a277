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
pub const REFUSALS: [&str; 7] = [
    "auth_missing",
    "auth_invalid",
    "auth_expired",
    "forbidden",
    "rate",
    "session_quota",
    "server_full",
];

/// A request refused for `reason` (one of [`REFUSALS`]).
pub fn refusal(reason: &'static str) {
    metrics::counter!("driftless_refusals_total", "reason" => reason).increment(1);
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
         (rate, session_quota, server_full)"
    );
    for reason in REFUSALS {
        metrics::counter!("driftless_refusals_total", "reason" => reason).absolute(0);
    }
    for method in RPCS {
        metrics::counter!("driftless_grpc_requests_total", "method" => method, "code" => "Ok")
            .absolute(0);
    }
    crate::session::describe_metrics();
}
