//! A snapshot as a session store keeps it: a signed head and two logs that only grow.
//!
//! A store writes every session every second. Most of a snapshot is the onboard delay's
//! 20 s of yaw-rate history (`calibration/delay.rs`), and from one write to the next
//! only its newest second changes. So the store keeps the histories as logs of raw
//! little-endian `(t, value)` pairs that each write appends its new samples to, and the
//! head (the snapshot without them, signed as every snapshot is) says which samples of
//! the logs are live: the first and last time and how many. A log is a run of records
//! (`u32` count, then the pairs), and the head carries a SHA-256 chain over them
//! (`h₀ = SHA-256("driftless-log/1")`, `hₖ₊₁ = SHA-256(hₖ ‖ recordₖ)`): under the
//! head's MAC a log cannot be changed, cut or spliced without the load noticing. A log
//! is written anew once it holds twice its live samples, and whenever the session began
//! another run (a reset, a restore) or the last write's outcome is unknown.
//!
//! The head is binary: `driftless-head/1`'s magic, the MAC of the body (BLAKE3 keyed
//! with a key derived from the snapshot keys, 32 bytes), and the body in CBOR, where the
//! packed numbers are bytes (`crate::packed`). As JSON signed with HMAC-SHA256 it cost
//! the store's every write three passes over its base64 text (encoding, JSON's
//! escaping, the MAC) and the text of every float: 112 µs against 69 µs in CBOR, and
//! about 45 µs with BLAKE3 (`cargo bench --bench session -- snapshot`).
//!
//! Joined again, head and logs give the very snapshot [`TakenSnapshot::encode`] would
//! have written: the session continues to the bit.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::FeedLimits;
use super::snapshot::{Document, SnapshotKeys, TakenSnapshot, checked, decode_any};

/// The first bytes of a binary head.
pub(super) const MAGIC: &[u8; 16] = b"driftless-head/1";
/// Bytes of its MAC.
const TAG: usize = 32;

/// The logs' names, in the order of [`crate::calibration::DelayEstimator::take_histories`].
pub const LOG_NAMES: [&str; 2] = ["gyro", "onboard"];
/// Bytes of a sample in a log.
const PAIR: usize = 16;
/// A log is written anew once it holds more than this many times its live samples...
const REWRITE_RATIO: usize = 2;
/// ...and at least this many bytes.
const REWRITE_MIN: usize = 16 * 1024;

/// What the head says of a log: its chain and which of its samples are live.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogRef {
    /// The SHA-256 chain over the log's records (hex).
    chain: String,
    /// Live samples.
    count: u64,
    /// The first live sample's time.
    first_t: Option<f64>,
    /// The last live sample's time.
    last_t: Option<f64>,
}

/// What one log held after a write: the writer's side.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LogMark {
    chain: [u8; 32],
    /// The newest sample written (none: the log has none).
    last_t: Option<f64>,
    /// Bytes in the log.
    stored: usize,
}

/// What a session's logs held after its last successful write: the next one appends to
/// them. Kept by the writer per session; forgotten when a write fails.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogMarks {
    generation: u64,
    logs: [LogMark; 2],
}

impl Default for LogMarks {
    /// The marks of no run: a write after them replaces the logs.
    fn default() -> LogMarks {
        LogMarks {
            generation: 0,
            logs: [LogMark {
                chain: chain_start(),
                last_t: None,
                stored: 0,
            }; 2],
        }
    }
}

/// One write of a session to the store.
#[derive(Debug, Clone)]
pub struct StoredWrite {
    /// The signed head.
    pub head: Vec<u8>,
    /// Per log, in [`LOG_NAMES`]' order: the bytes to append, or (`append` false) the
    /// log's whole new content.
    pub logs: [Vec<u8>; 2],
    /// Whether `logs` are appended to what the store has.
    pub append: bool,
    /// What the logs hold once this write succeeded.
    pub marks: LogMarks,
}

impl StoredWrite {
    /// Bytes sent.
    pub fn bytes(&self) -> usize {
        self.head.len() + self.logs.iter().map(Vec::len).sum::<usize>()
    }
}

fn chain_start() -> [u8; 32] {
    Sha256::digest(b"driftless-log/1").into()
}

fn chained(chain: &[u8; 32], record: &[u8]) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(chain);
    h.update(record);
    h.finalize().into()
}

/// A record of `samples`, or nothing for none.
fn record<'a>(samples: impl ExactSizeIterator<Item = &'a (f64, f64)>) -> Vec<u8> {
    let n = samples.len();
    if n == 0 {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(4 + PAIR * n);
    // a history is 20 s of one channel: far below u32::MAX samples
    out.extend_from_slice(&u32::try_from(n).unwrap_or(u32::MAX).to_le_bytes());
    for (t, v) in samples {
        out.extend_from_slice(&t.to_le_bytes());
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

impl TakenSnapshot {
    /// This state as the store keeps it, appending to the logs that `previous` (the
    /// session's last successful write) left where it can.
    pub fn encode_stored(mut self, previous: Option<&LogMarks>) -> StoredWrite {
        let histories = self.session.delay_mut().take_histories();
        let live = |h: &VecDeque<(f64, f64)>| PAIR * h.len();
        let append = previous.filter(|p| {
            p.generation == self.generation
                && p.logs.iter().zip(&histories).all(|(m, h)| {
                    m.stored <= (REWRITE_RATIO * live(h)).max(REWRITE_MIN)
                        // a history older than what was written: not this run's
                        && m.last_t.is_none_or(|t| h.back().is_none_or(|b| b.0 >= t))
                })
        });
        let mut logs: [Vec<u8>; 2] = Default::default();
        let mut marks = [LogMark {
            chain: chain_start(),
            last_t: None,
            stored: 0,
        }; 2];
        let mut refs = Vec::with_capacity(2);
        for (k, h) in histories.iter().enumerate() {
            let start = append.map_or(marks[k], |p| p.logs[k]);
            let from = start
                .last_t
                .map_or(0, |t| h.partition_point(|(s, _)| *s <= t));
            logs[k] = record(h.range(from..));
            marks[k] = LogMark {
                chain: if logs[k].is_empty() {
                    start.chain
                } else {
                    chained(&start.chain, &logs[k])
                },
                last_t: h.back().map(|b| b.0).or(start.last_t),
                stored: start.stored + logs[k].len(),
            };
            refs.push(LogRef {
                chain: hex::encode(marks[k].chain),
                count: h.len() as u64,
                first_t: h.front().map(|f| f.0),
                last_t: h.back().map(|b| b.0),
            });
        }
        let [gyro, onboard] = [refs.remove(0), refs.remove(0)];
        self.logs = Some([gyro, onboard]);
        let generation = self.generation;
        let head = self.encode_head();
        StoredWrite {
            head,
            logs,
            append: append.is_some(),
            marks: LogMarks {
                generation,
                logs: marks,
            },
        }
    }
}

impl TakenSnapshot {
    /// The binary head: magic, MAC, CBOR body.
    fn encode_head(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(64 * 1024);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&[0; TAG]);
        if ciborium::into_writer(self, &mut out).is_err() {
            // the session's own types always serialize; an empty body fails every check
            out.truncate(MAGIC.len() + TAG);
        }
        let tag = self.keys.head_tag(&out[MAGIC.len() + TAG..]);
        out[MAGIC.len()..MAGIC.len() + TAG].copy_from_slice(&tag);
        out
    }
}

/// A binary head for `vehicle_id`, checked; the error says what is wrong.
fn decode_head(
    bytes: &[u8],
    keys: &SnapshotKeys,
    vehicle_id: &str,
    limits: &FeedLimits,
) -> Result<Document, String> {
    let (tag, body) = bytes
        .get(MAGIC.len()..)
        .filter(|rest| rest.len() >= TAG)
        .ok_or("a head cut short")?
        .split_at(TAG);
    if !keys.verify_head_tag(body, tag) {
        return Err(
            "its signature does not verify: not written by a server sharing this one's \
             snapshot keys, or changed since"
                .into(),
        );
    }
    let doc: Document = ciborium::from_reader(body).map_err(|e| {
        let e = e.to_string();
        format!("head: {}", e.chars().take(200).collect::<String>())
    })?;
    checked(doc, vehicle_id, limits)
}

/// The live samples of a log that its head describes; the error says what is wrong.
fn read_log(bytes: &[u8], r: &LogRef) -> Result<VecDeque<(f64, f64)>, String> {
    let mut chain = chain_start();
    let mut out = VecDeque::with_capacity(usize::try_from(r.count).unwrap_or(0).min(1 << 16));
    let mut rest = bytes;
    while !rest.is_empty() {
        let n = rest
            .get(..4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
            .ok_or("a record cut short")?;
        let len = n
            .checked_mul(PAIR)
            .and_then(|b| b.checked_add(4))
            .filter(|&len| len <= rest.len())
            .ok_or("a record cut short")?;
        let (rec, tail) = rest.split_at(len);
        chain = chained(&chain, rec);
        for p in rec[4..].chunks_exact(PAIR) {
            let mut t = [0u8; 8];
            let mut v = [0u8; 8];
            t.copy_from_slice(&p[..8]);
            v.copy_from_slice(&p[8..]);
            let (t, v) = (f64::from_le_bytes(t), f64::from_le_bytes(v));
            if r.first_t.is_some_and(|f| t >= f) && r.last_t.is_some_and(|l| t <= l) {
                if out.back().is_some_and(|b: &(f64, f64)| b.0 >= t) {
                    return Err("samples out of order".into());
                }
                out.push_back((t, v));
            }
        }
        rest = tail;
    }
    if hex::encode(chain) != r.chain {
        return Err("not the log its head was written with".into());
    }
    if out.len() as u64 != r.count {
        return Err(format!(
            "{} live samples where the head has {}",
            out.len(),
            r.count
        ));
    }
    Ok(out)
}

/// The whole snapshot of a head and its logs (in [`LOG_NAMES`]' order) that a store
/// kept for `vehicle_id`, signed again with the first key; a whole snapshot is given
/// back as it is. The error says what is wrong.
pub fn join(
    head: &[u8],
    logs: [&[u8]; 2],
    keys: &SnapshotKeys,
    vehicle_id: &str,
    limits: &FeedLimits,
) -> Result<Vec<u8>, String> {
    let mut doc = if head.starts_with(MAGIC) {
        decode_head(head, keys, vehicle_id, limits)?
    } else {
        decode_any(head, keys, vehicle_id, limits)?
    };
    let Some(refs) = doc.logs.take() else {
        return Ok(head.to_vec());
    };
    let mut histories: [VecDeque<(f64, f64)>; 2] = Default::default();
    for (k, (bytes, r)) in logs.iter().zip(&refs).enumerate() {
        histories[k] = read_log(bytes, r).map_err(|e| format!("log {}: {e}", LOG_NAMES[k]))?;
    }
    doc.session.delay_mut().set_histories(histories);
    Ok(TakenSnapshot {
        keys: std::sync::Arc::new(keys.clone()),
        vehicle_id: doc.vehicle_id,
        session: doc.session,
        feed: doc.feed,
        rejected: doc.rejected,
        generation: 0,
        logs: None,
    }
    .encode())
}
