//! The session manager's Prometheus metrics, named once (the exporter is the server's).

use std::time::Duration;

use super::BatchError;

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
