//! The session manager's Prometheus metrics, named once (the exporter is the server's).

use std::time::Duration;

use super::BatchError;

/// The reasons a batch is refused for (`BatchError::kind`).
const REFUSALS: [&str; 7] = [
    "not_finite",
    "invalid",
    "late",
    "too_many",
    "too_dense",
    "time_jump",
    "diverged",
];

/// Describes the session metrics and registers them at zero.
pub fn describe() {
    metrics::describe_gauge!("driftless_sessions", "Live sessions");
    metrics::describe_histogram!(
        "driftless_batch_seconds",
        metrics::Unit::Seconds,
        "Time of one batch under its session's lock"
    );
    metrics::describe_counter!("driftless_samples_total", "Samples applied");
    metrics::describe_counter!(
        "driftless_rejected_batches_total",
        "Batches refused, by reason (the session unchanged)"
    );
    metrics::describe_counter!(
        "driftless_source_suspensions_total",
        "Velocity sources suspended by the source monitor, by source"
    );
    metrics::describe_counter!(
        "driftless_poses_total",
        "Poses answered, by the velocity source in use"
    );
    metrics::describe_counter!(
        "driftless_duplicate_samples_total",
        "Samples dropped as ones their session already had (resends after a reconnect)"
    );
    metrics::gauge!("driftless_sessions").set(0.0);
    metrics::counter!("driftless_samples_total").absolute(0);
    metrics::counter!("driftless_duplicate_samples_total").absolute(0);
    for reason in REFUSALS {
        metrics::counter!("driftless_rejected_batches_total", "reason" => reason).absolute(0);
    }
}

/// Live sessions.
pub(super) fn sessions(n: usize) {
    metrics::gauge!("driftless_sessions").set(n as f64);
}

/// One batch: its time under the session's lock, and its samples or why it was refused.
pub(super) fn batch(samples: usize, took: Duration, outcome: Result<(), &BatchError>) {
    metrics::histogram!("driftless_batch_seconds").record(took.as_secs_f64());
    match outcome {
        Ok(()) => metrics::counter!("driftless_samples_total").increment(samples as u64),
        Err(e) => {
            metrics::counter!("driftless_rejected_batches_total", "reason" => e.kind).increment(1)
        }
    }
}

/// Samples of one batch dropped as duplicates.
pub(super) fn duplicates(n: usize) {
    if n > 0 {
        metrics::counter!("driftless_duplicate_samples_total").increment(n as u64);
    }
}

/// A source's suspensions by the source monitor in one batch.
pub(super) fn suspended(source: &'static str, n: u32) {
    if n > 0 {
        metrics::counter!("driftless_source_suspensions_total", "source" => source)
            .increment(u64::from(n));
    }
}

/// Poses answered with `source` in use (the session's own, a fallback, or `none`).
pub(super) fn in_use(source: &'static str, poses: usize) {
    if poses > 0 {
        metrics::counter!("driftless_poses_total", "source_in_use" => source)
            .increment(poses as u64);
    }
}
