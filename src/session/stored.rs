//! A snapshot as a session store keeps it: a signed head and two logs that only grow.
//!
//! A store writes every session every second. Most of a snapshot is the onboard delay's
//! 20 s of yaw-rate history (`calibration/delay.rs`), and, while a filter aligns in a
//! frame of its own, its journal (`filter/journal.rs`, up to 1.6 MB); from one write to
//! the next only their newest second changes. So the store keeps them as logs of raw
//! little-endian numbers that each write appends its new ones to, and the head (the
//! snapshot without them, signed) says which of them are live: a history's first and
//! last time and how many samples, a journal's count (a journal begun again is written
//! anew). A log is a run of records (`u32` count, then the numbers), and the head
//! carries a SHA-256 chain over them
//! (`h₀ = SHA-256("driftless-log/1")`, `hₖ₊₁ = SHA-256(hₖ ‖ recordₖ)`): under the
//! head's MAC a log cannot be changed, cut or spliced without the load noticing. A log
//! is written anew once it holds twice its live samples, whenever the session began
//! another run (a reset, a restore), and when the store refused an append because a log
//! was not of the length the write expected (a write of unknown outcome that did not
//! arrive after all, a log that expired).
//!
//! The head is binary: `driftless-head/1`'s magic, the MAC of the body (BLAKE3 keyed
//! with a key derived from the snapshot keys, 32 bytes), and the body in CBOR, where the
//! packed numbers are bytes (`crate::packed`; the model's recurrent state among them,
//! through its source's state, `velocity/state.rs`). As JSON signed with HMAC-SHA256 it cost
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

/// The logs' names: the delay's two histories, in the order of
/// [`crate::calibration::DelayEstimator::take_histories`], and the journal of a filter
/// in a frame of its own (`filter/journal.rs`: up to 1.6 MB after two minutes).
pub const LOG_NAMES: [&str; LOGS] = ["gyro", "onboard", "journal"];
/// How many logs.
pub const LOGS: usize = 3;
/// A log is written anew once it holds more than this many times its live numbers...
const REWRITE_RATIO: usize = 2;
/// ...and at least this many bytes.
const REWRITE_MIN: usize = 16 * 1024;

/// What the head says of a log: its chain and which of its numbers are live.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogRef {
    /// The SHA-256 chain over the log's records (hex).
    chain: String,
    /// Live samples of a history (numbers of a journal).
    count: u64,
    /// A history's first live sample's time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    first_t: Option<f64>,
    /// A history's last live sample's time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    last_t: Option<f64>,
}

/// What one log held after a write: the writer's side.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LogMark {
    chain: [u8; 32],
    /// A history: the newest sample written (none: none yet).
    last_t: Option<f64>,
    /// A journal: when it started (none: no journal), and how many of its numbers were
    /// written.
    journal: Option<(f64, usize)>,
    /// Bytes in the log.
    stored: usize,
}

impl LogMark {
    /// An empty log.
    fn new() -> LogMark {
        LogMark {
            chain: chain_start(),
            last_t: None,
            journal: None,
            stored: 0,
        }
    }
}

/// What a session's logs held after its last successful write: the next one appends to
/// them. Kept by the writer per session; after a write of unknown outcome, what that
/// write would have left (the store refuses an append to logs that do not hold it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogMarks {
    generation: u64,
    logs: [LogMark; LOGS],
}

impl Default for LogMarks {
    /// The marks of no run: a write after them replaces the logs.
    fn default() -> LogMarks {
        LogMarks {
            generation: 0,
            logs: [LogMark::new(); LOGS],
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
    pub logs: [Vec<u8>; LOGS],
    /// Whether `logs` are appended to what the store has.
    pub append: bool,
    /// Per log, the bytes it holds before an append (the store appends only where it
    /// holds exactly these: a log that expired, or one an earlier write of unknown
    /// outcome did or did not reach, is written anew instead); none for a replacement.
    pub appends_to: [usize; LOGS],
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

/// A record of the `n` numbers of `numbers` (`u32` count, then the numbers), or nothing
/// for none.
fn record(n: usize, numbers: impl Iterator<Item = f64>) -> Vec<u8> {
    if n == 0 {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(4 + 8 * n);
    // a second of a session's numbers: far below u32::MAX
    out.extend_from_slice(&u32::try_from(n).unwrap_or(u32::MAX).to_le_bytes());
    for x in numbers {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

/// What a log is of, taken out of the snapshot.
enum Content {
    /// A history: `(t, value)` samples in time order.
    History(VecDeque<(f64, f64)>),
    /// A journal's start time and its numbers, if the filter keeps one.
    Journal(Option<(f64, Vec<f64>)>),
}

impl Content {
    /// Numbers live, as a log holds them.
    fn numbers(&self) -> usize {
        match self {
            Content::History(h) => 2 * h.len(),
            Content::Journal(j) => j.as_ref().map_or(0, |(_, ops)| ops.len()),
        }
    }

    /// Whether a log written as `m` continues into this content.
    fn continues(&self, m: &LogMark) -> bool {
        let bounded = m.stored <= (REWRITE_RATIO * 8 * self.numbers()).max(REWRITE_MIN);
        bounded
            && match self {
                // a history older than what was written is not this run's
                Content::History(h) => m.last_t.is_none_or(|t| h.back().is_none_or(|b| b.0 >= t)),
                // a journal begun again is another one
                Content::Journal(j) => match (j, m.journal) {
                    (Some((t0, ops)), Some((w0, n))) => {
                        t0.to_bits() == w0.to_bits() && ops.len() >= n
                    }
                    (None, None) => true,
                    _ => false,
                },
            }
    }

    /// The record of what came after `m`, the mark after it, and what the head says.
    fn append(&self, m: &LogMark) -> (Vec<u8>, LogMark, LogRef) {
        let (rec, next, r) = match self {
            Content::History(h) => {
                let from = m.last_t.map_or(0, |t| h.partition_point(|(s, _)| *s <= t));
                let samples = h.range(from..);
                let rec = record(2 * samples.len(), samples.flat_map(|&(t, v)| [t, v]));
                let next = LogMark {
                    last_t: h.back().map(|b| b.0).or(m.last_t),
                    ..*m
                };
                let r = LogRef {
                    chain: String::new(),
                    count: h.len() as u64,
                    first_t: h.front().map(|f| f.0),
                    last_t: h.back().map(|b| b.0),
                };
                (rec, next, r)
            }
            Content::Journal(j) => {
                let written = m.journal.map_or(0, |(_, n)| n);
                let (rec, journal) = match j {
                    Some((t0, ops)) => (
                        {
                            let new = &ops[written.min(ops.len())..];
                            record(new.len(), new.iter().copied())
                        },
                        Some((*t0, ops.len())),
                    ),
                    None => (Vec::new(), None),
                };
                let r = LogRef {
                    chain: String::new(),
                    count: j.as_ref().map_or(0, |(_, ops)| ops.len() as u64),
                    first_t: None,
                    last_t: None,
                };
                (rec, LogMark { journal, ..*m }, r)
            }
        };
        let chain = if rec.is_empty() {
            m.chain
        } else {
            chained(&m.chain, &rec)
        };
        let next = LogMark {
            chain,
            stored: m.stored + rec.len(),
            ..next
        };
        let r = LogRef {
            chain: hex::encode(chain),
            ..r
        };
        (rec, next, r)
    }
}

impl TakenSnapshot {
    /// This state as the store keeps it, appending to the logs that `previous` (the
    /// session's last successful write) left where it can.
    pub fn encode_stored(mut self, previous: Option<&LogMarks>) -> StoredWrite {
        let [gyro, onboard] = self.session.delay_mut().take_histories();
        let journal = self
            .session
            .journal_mut()
            .map(|j| (j.t0, std::mem::take(&mut j.ops)));
        let contents = [
            Content::History(gyro),
            Content::History(onboard),
            Content::Journal(journal),
        ];
        let append = previous.filter(|p| {
            p.generation == self.generation
                && contents.iter().zip(&p.logs).all(|(c, m)| c.continues(m))
        });
        let mut logs: [Vec<u8>; LOGS] = Default::default();
        let mut marks = [LogMark::new(); LOGS];
        let mut refs = Vec::with_capacity(LOGS);
        for (k, c) in contents.iter().enumerate() {
            let start = append.map_or(LogMark::new(), |p| p.logs[k]);
            let (rec, mark, r) = c.append(&start);
            (logs[k], marks[k]) = (rec, mark);
            refs.push(r);
        }
        self.logs = Some(refs);
        let generation = self.generation;
        let head = self.encode_head();
        StoredWrite {
            head,
            logs,
            append: append.is_some(),
            appends_to: append.map_or([0; LOGS], |p| p.logs.map(|m| m.stored)),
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

/// The numbers of a log, its chain checked against its head's; the error says what is
/// wrong.
fn read_log(bytes: &[u8], r: &LogRef) -> Result<Vec<f64>, String> {
    let mut chain = chain_start();
    let mut out = Vec::new();
    let mut rest = bytes;
    while !rest.is_empty() {
        let n = rest
            .get(..4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
            .ok_or("a record cut short")?;
        let len = n
            .checked_mul(8)
            .and_then(|b| b.checked_add(4))
            .filter(|&len| len <= rest.len())
            .ok_or("a record cut short")?;
        let (rec, tail) = rest.split_at(len);
        chain = chained(&chain, rec);
        out.extend(rec[4..].chunks_exact(8).map(|c| {
            let mut b = [0u8; 8];
            b.copy_from_slice(c);
            f64::from_le_bytes(b)
        }));
        rest = tail;
    }
    if hex::encode(chain) != r.chain {
        return Err("not the log its head was written with".into());
    }
    Ok(out)
}

/// The live samples of a history's log.
fn history(numbers: &[f64], r: &LogRef) -> Result<VecDeque<(f64, f64)>, String> {
    if !numbers.len().is_multiple_of(2) {
        return Err("half a sample".into());
    }
    let mut out = VecDeque::with_capacity(usize::try_from(r.count).unwrap_or(0).min(1 << 16));
    for p in numbers.chunks_exact(2) {
        let (t, v) = (p[0], p[1]);
        if r.first_t.is_some_and(|f| t >= f) && r.last_t.is_some_and(|l| t <= l) {
            if out.back().is_some_and(|b: &(f64, f64)| b.0 >= t) {
                return Err("samples out of order".into());
            }
            out.push_back((t, v));
        }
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
    logs: [&[u8]; LOGS],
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
    if refs.len() != LOGS {
        return Err(format!("{} logs where {LOGS} are kept", refs.len()));
    }
    let mut numbers = Vec::with_capacity(LOGS);
    for (k, (bytes, r)) in logs.iter().zip(&refs).enumerate() {
        numbers.push(read_log(bytes, r).map_err(|e| format!("log {}: {e}", LOG_NAMES[k]))?);
    }
    let in_log = |k: usize, e: String| format!("log {}: {e}", LOG_NAMES[k]);
    let gyro = history(&numbers[0], &refs[0]).map_err(|e| in_log(0, e))?;
    let onboard = history(&numbers[1], &refs[1]).map_err(|e| in_log(1, e))?;
    doc.session.delay_mut().set_histories([gyro, onboard]);
    let ops = std::mem::take(&mut numbers[2]);
    if ops.len() as u64 != refs[2].count {
        return Err(in_log(
            2,
            format!("{} numbers where the head has {}", ops.len(), refs[2].count),
        ));
    }
    match doc.session.journal_mut() {
        Some(j) => j.ops = ops,
        None if ops.is_empty() => {}
        None => return Err(in_log(2, "a journal of a filter that keeps none".into())),
    }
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
