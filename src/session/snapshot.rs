//! Snapshots: everything of a session that changes as it runs, as bytes that continue
//! it on this server or another (`driftless-snapshot/3`: JSON, signed with an HMAC under
//! the servers' key, bound to its vehicle, checked on load).

use std::collections::BTreeMap;

use hmac::{Hmac, Mac as Mac_};
use nalgebra::Vector3;
use serde::Deserialize;
use sha2::Sha256;

use super::{Calibration, Feed, FeedLimits, GnssMonitor, Initializer, Session, Start};
use crate::filter::{Cov, Eskf, ImuMount};
use crate::velocity::VelocityEstimate;

/// The snapshot format.
pub const SNAPSHOT_FORMAT: &str = "driftless-snapshot/3";

/// Formats that still load: `/2` wrote the model state and the delay's history as JSON
/// numbers, `/3` packs them (`crate::packed`); the rest is the same.
const READS: [&str; 2] = ["driftless-snapshot/2", SNAPSHOT_FORMAT];

/// Everything of a session that changes as it runs, for a snapshot; with the same
/// configuration and source it continues exactly where it was taken.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SessionSnapshot {
    init: Initializer,
    mount_previous: Option<(f64, Vector3<f64>)>,
    filter: Option<crate::filter::EskfState>,
    /// A filter in a frame of its own (its journal is in `filter`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    provisional: Option<super::Provisional>,
    last_imu: Option<f64>,
    standstill: bool,
    last_velocity: Option<VelocityEstimate>,
    #[serde(default)]
    gnss: GnssMonitor,
    #[serde(default)]
    calibration: Calibration,
    #[serde(default)]
    start: Option<Start>,
    #[serde(default)]
    last_reading: Option<(Vector3<f64>, Vector3<f64>)>,
    source: String,
    source_state: crate::velocity::SourceState,
    /// The chain's fallbacks: name and state.
    #[serde(default)]
    fallback: Vec<(String, crate::velocity::SourceState)>,
    /// The monitor of each source of the chain, in order.
    #[serde(default)]
    monitors: Vec<super::SourceMonitor>,
    /// Each source's standby scale, in order.
    #[serde(default)]
    standby_scales: Vec<super::StandbyScale>,
    /// Each source's calibration learner, in order.
    #[serde(default)]
    learners: Vec<super::Learner>,
    /// The link in use.
    #[serde(default)]
    in_use: Option<usize>,
    /// The wheel-speed freeze check.
    #[serde(default)]
    wheels: super::WheelFreeze,
    /// The body's recent acceleration.
    #[serde(default)]
    accel: super::AccelHistory,
    /// The newest onboard sample's stamp.
    #[serde(default)]
    last_onboard: Option<f64>,
}

impl SessionSnapshot {
    /// The onboard delay's estimator, whose histories a session store keeps apart.
    pub(super) fn delay_mut(&mut self) -> &mut crate::calibration::DelayEstimator {
        self.calibration.delay_mut()
    }

    /// The journal of a filter in a frame of its own, which a session store keeps apart.
    pub(super) fn journal_mut(&mut self) -> Option<&mut crate::filter::JournalState> {
        self.filter.as_mut()?.journal.as_mut()
    }
}

impl Session {
    /// The session's changing state.
    pub fn snapshot(&self) -> SessionSnapshot {
        SessionSnapshot {
            init: self.init.clone(),
            mount_previous: self.mount.previous(),
            filter: self.filter.as_ref().map(Eskf::save),
            provisional: self.provisional,
            last_imu: self.last_imu,
            standstill: self.standstill,
            last_velocity: self.last_velocity,
            gnss: self.gnss.clone(),
            calibration: self.calibration.clone(),
            start: self.start,
            last_reading: self.last_reading,
            source: self.chain[0].source.name().to_string(),
            source_state: self.chain[0].source.save(),
            fallback: self.chain[1..]
                .iter()
                .map(|l| (l.source.name().to_string(), l.source.save()))
                .collect(),
            monitors: self.chain.iter().map(|l| l.monitor.clone()).collect(),
            standby_scales: self.chain.iter().map(|l| l.scale).collect(),
            learners: self.chain.iter().map(|l| l.learner.clone()).collect(),
            in_use: self.in_use,
            wheels: self.wheels,
            accel: self.accel.clone(),
            last_onboard: self.last_onboard,
        }
    }

    /// Continues from a snapshot of a session with the same configuration and source.
    pub fn restore(&mut self, s: &SessionSnapshot) -> Result<(), String> {
        for (k, l) in s.learners.iter().enumerate() {
            l.check().map_err(|e| format!("learners[{k}]: {e}"))?;
        }
        if s.provisional.is_some() && s.filter.as_ref().is_none_or(|f| f.journal.is_none()) {
            return Err("provisional: a filter in a frame of its own without its journal".into());
        }
        let names: Vec<&str> = std::iter::once(s.source.as_str())
            .chain(s.fallback.iter().map(|(n, _)| n.as_str()))
            .collect();
        let ours: Vec<&str> = self.chain.iter().map(|l| l.source.name()).collect();
        // a snapshot from before the fallback chains carries the first source only
        if names[0] != ours[0] || (!s.fallback.is_empty() && names != ours) {
            return Err(format!(
                "the snapshot is of a {} session, this one runs {}",
                names.join(" -> "),
                ours.join(" -> ")
            ));
        }
        let states = std::iter::once(&s.source_state).chain(s.fallback.iter().map(|(_, v)| v));
        for (link, state) in self.chain.iter_mut().zip(states) {
            link.source.load(state)?;
        }
        for (link, m) in self.chain.iter_mut().zip(&s.monitors) {
            link.monitor = m.clone();
        }
        for (link, m) in self.chain.iter_mut().zip(&s.standby_scales) {
            link.scale = *m;
        }
        for (link, l) in self.chain.iter_mut().zip(&s.learners) {
            link.learner = l.clone();
        }
        if !s.monitors.is_empty() {
            self.in_use = s.in_use;
        }
        self.filter = match &s.filter {
            Some(st) => {
                let mut f = self.filter_at(st.x, Cov::zeros());
                f.load(st)?;
                Some(f)
            }
            None => None,
        };
        self.provisional = s.provisional;
        self.init = s.init.clone();
        self.calibration = s.calibration.clone();
        if let Some(fit) = self.calibration.mount() {
            self.mount = ImuMount::new(self.config.imu_position, fit.rpy);
        }
        self.mount.set_previous(s.mount_previous);
        self.last_imu = s.last_imu;
        self.standstill = s.standstill;
        self.last_velocity = s.last_velocity;
        self.gnss = s.gnss.clone();
        self.start = s.start;
        self.last_reading = s.last_reading;
        self.wheels = s.wheels;
        self.accel = s.accel.clone();
        self.last_onboard = s.last_onboard;
        Ok(())
    }
}

/// A managed session's snapshot: the session, its feed (held-back samples), the time of
/// its newest GNSS fix and its rejection counters.
#[derive(Debug, Deserialize)]
pub(super) struct Document {
    pub(super) vehicle_id: String,
    pub(super) session: SessionSnapshot,
    pub(super) feed: Feed,
    pub(super) rejected: BTreeMap<String, u64>,
    /// A session store's head: the delay's histories are in logs beside it
    /// (`stored.rs`), and here only what they must hold.
    #[serde(default)]
    pub(super) logs: Option<Vec<super::stored::LogRef>>,
}

/// The envelope of the bytes: the body exactly as signed.
#[derive(Deserialize)]
struct Envelope<'a> {
    format: String,
    mac: String,
    #[serde(borrow)]
    body: &'a serde_json::value::RawValue,
}

type Mac = Hmac<Sha256>;

/// The keys of the snapshots' HMAC-SHA256: the first signs, every one is accepted (a
/// key rotation lists the new key first and the old one after it until no snapshot
/// under it is left). A snapshot is the filter state of a vehicle: only a server
/// holding a key may write one.
#[derive(Clone)]
pub struct SnapshotKeys(Vec<Vec<u8>>);

impl std::fmt::Debug for SnapshotKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SnapshotKeys({} keys)", self.0.len())
    }
}

impl SnapshotKeys {
    /// The fewest bytes of a key (HMAC-SHA256's output size).
    pub const MIN_BYTES: usize = 32;

    /// One random key from the operating system: snapshots of this process only.
    pub fn random() -> Result<SnapshotKeys, String> {
        let mut key = vec![0u8; Self::MIN_BYTES];
        getrandom::fill(&mut key).map_err(|e| format!("no random key: {e}"))?;
        Ok(SnapshotKeys(vec![key]))
    }

    /// Keys from text: one hex key per line (blank lines and `#` comments ignored), at
    /// least [`Self::MIN_BYTES`] bytes each; the error names the line, never the key.
    pub fn from_hex_lines(text: &str) -> Result<SnapshotKeys, String> {
        let mut keys = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let key = hex::decode(line).map_err(|_| format!("line {}: not hex", n + 1))?;
            if key.len() < Self::MIN_BYTES {
                return Err(format!(
                    "line {}: {} bytes, at least {} needed",
                    n + 1,
                    key.len(),
                    Self::MIN_BYTES
                ));
            }
            keys.push(key);
        }
        if keys.is_empty() {
            return Err("no key".into());
        }
        Ok(SnapshotKeys(keys))
    }

    fn mac(key: &[u8]) -> Mac {
        // HMAC takes a key of any length
        <Mac as Mac_>::new_from_slice(key).unwrap_or_else(|_| unreachable!())
    }

    /// The MAC of `body` under the signing key (hex).
    pub fn sign(&self, body: &[u8]) -> String {
        hex::encode(self.tag(body))
    }

    /// The MAC of `body` under the signing key.
    fn tag(&self, body: &[u8]) -> [u8; 32] {
        let mut m = Self::mac(&self.0[0]);
        m.update(body);
        m.finalize().into_bytes().into()
    }

    /// The key of a session store's heads derived from `key`: their MAC is BLAKE3's
    /// keyed hash, which takes a third of SHA-256's time on the 40 kB a store writes
    /// of every vehicle every second (`stored.rs`).
    fn head_key(key: &[u8]) -> [u8; 32] {
        blake3::derive_key("driftless session store head MAC 1", key)
    }

    /// The MAC of a store's head `body` under the signing key.
    pub(super) fn head_tag(&self, body: &[u8]) -> [u8; 32] {
        *blake3::keyed_hash(&Self::head_key(&self.0[0]), body).as_bytes()
    }

    /// Whether `tag` is the MAC of a store's head `body` under one of the keys (in
    /// constant time per key).
    pub(super) fn verify_head_tag(&self, body: &[u8], tag: &[u8]) -> bool {
        let Ok(tag) = <[u8; 32]>::try_from(tag) else {
            return false;
        };
        let tag = blake3::Hash::from_bytes(tag);
        self.0
            .iter()
            .any(|k| blake3::keyed_hash(&Self::head_key(k), body) == tag)
    }

    /// Whether `mac` (hex) is the HMAC of `body` under one of the keys (in constant
    /// time per key).
    fn verify(&self, body: &[u8], mac: &str) -> bool {
        hex::decode(mac).is_ok_and(|tag| self.verify_tag(body, &tag))
    }

    /// Whether `tag` is the HMAC of `body` under one of the keys (in constant time per
    /// key).
    fn verify_tag(&self, body: &[u8], tag: &[u8]) -> bool {
        self.0.iter().any(|k| {
            let mut m = Self::mac(k);
            m.update(body);
            m.verify_slice(tag).is_ok()
        })
    }
}

/// Hex digits of an HMAC-SHA256.
const MAC_HEX: usize = 64;
/// Bytes reserved for an encoded snapshot: the learned model's session with its delay
/// history is about 110 kB, and a buffer grown by doubling copies it twice over.
const ENCODED_CAPACITY: usize = 160 * 1024;

/// A managed session's state, taken (under its lock) to be encoded and signed later,
/// elsewhere: the encoding is most of a snapshot's cost, and a session store takes one
/// of every vehicle every second.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TakenSnapshot {
    #[serde(skip)]
    pub(super) keys: std::sync::Arc<SnapshotKeys>,
    pub(super) vehicle_id: String,
    pub(super) session: SessionSnapshot,
    pub(super) feed: Feed,
    pub(super) rejected: BTreeMap<String, u64>,
    /// Which run of the session it is of: a reset or a restore begins another, whose
    /// histories do not continue the last one's (`stored.rs`).
    #[serde(skip)]
    pub(super) generation: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) logs: Option<Vec<super::stored::LogRef>>,
}

impl TakenSnapshot {
    /// The vehicle whose snapshot it is.
    pub fn vehicle_id(&self) -> &str {
        &self.vehicle_id
    }

    /// The bytes, signed with the first key.
    pub fn encode(&self) -> Vec<u8> {
        // written straight from the session's types into the envelope (no JSON tree, no
        // copy of the body): the MAC's 64 hex digits are put in their place once the body
        // they sign is written
        let head = format!("{{\"format\":\"{SNAPSHOT_FORMAT}\",\"mac\":\"");
        let mac_at = head.len();
        let mut out = Vec::with_capacity(ENCODED_CAPACITY);
        out.extend_from_slice(head.as_bytes());
        out.extend_from_slice(&[b'0'; MAC_HEX]);
        out.extend_from_slice(b"\",\"body\":");
        let body_at = out.len();
        if serde_json::to_writer(&mut out, self).is_err() {
            // the session's own types always serialize; an empty body fails every check
            out.truncate(body_at);
            out.extend_from_slice(b"null");
        }
        let mac = self.keys.sign(&out[body_at..]);
        out[mac_at..mac_at + MAC_HEX].copy_from_slice(mac.as_bytes());
        out.push(b'}');
        out
    }
}

/// A managed session's state, to encode.
pub(super) fn take(
    keys: &std::sync::Arc<SnapshotKeys>,
    vehicle_id: &str,
    session: &Session,
    feed: &Feed,
    rejected: &BTreeMap<String, u64>,
    generation: u64,
) -> TakenSnapshot {
    TakenSnapshot {
        keys: keys.clone(),
        vehicle_id: vehicle_id.to_string(),
        session: session.snapshot(),
        feed: feed.clone(),
        rejected: rejected.clone(),
        generation,
        logs: None,
    }
}

/// The bytes of a managed session's snapshot, signed with the first key.
#[cfg(test)]
fn encode(
    keys: &SnapshotKeys,
    vehicle_id: &str,
    session: &Session,
    feed: &Feed,
    rejected: &BTreeMap<String, u64>,
) -> Vec<u8> {
    take(
        &std::sync::Arc::new(keys.clone()),
        vehicle_id,
        session,
        feed,
        rejected,
        0,
    )
    .encode()
}

/// Reads [`encode`]'s bytes for `vehicle_id`: the format, the HMAC under one of `keys`,
/// the vehicle and the feed's bounds; the error says what is wrong (never echoing the
/// bytes). The session's own state is checked as it is restored. A session store's
/// head is refused: without its logs it is not the whole state.
pub(super) fn decode(
    bytes: &[u8],
    keys: &SnapshotKeys,
    vehicle_id: &str,
    limits: &FeedLimits,
) -> Result<Document, String> {
    if bytes.starts_with(super::stored::MAGIC) {
        return Err(
            "it is a session store's head, not a whole snapshot (GetSession \
                    gives one)"
                .into(),
        );
    }
    let doc = decode_any(bytes, keys, vehicle_id, limits)?;
    if doc.logs.is_some() {
        return Err(
            "it is a session store's head, not a whole snapshot (GetSession \
                    gives one)"
                .into(),
        );
    }
    Ok(doc)
}

/// [`decode`], heads of a session store included.
pub(super) fn decode_any(
    bytes: &[u8],
    keys: &SnapshotKeys,
    vehicle_id: &str,
    limits: &FeedLimits,
) -> Result<Document, String> {
    let env: Envelope = serde_json::from_slice(bytes).map_err(|e| {
        format!(
            "not a {SNAPSHOT_FORMAT} document (line {} column {})",
            e.line(),
            e.column()
        )
    })?;
    if !READS.contains(&env.format.as_str()) {
        return Err(format!(
            "format {:?}, expected {SNAPSHOT_FORMAT}",
            env.format.chars().take(40).collect::<String>()
        ));
    }
    if !keys.verify(env.body.get().as_bytes(), &env.mac) {
        return Err(
            "its signature does not verify: not taken by this server or one sharing its \
             snapshot keys, or changed since"
                .into(),
        );
    }
    let doc: Document = serde_json::from_str(env.body.get()).map_err(|e| {
        let e = e.to_string();
        e.chars().take(200).collect::<String>()
    })?;
    checked(doc, vehicle_id, limits)
}

/// A signed document's checks beyond its signature: its vehicle and its feed's bounds.
pub(super) fn checked(
    doc: Document,
    vehicle_id: &str,
    limits: &FeedLimits,
) -> Result<Document, String> {
    if doc.vehicle_id != vehicle_id {
        return Err("it is another vehicle's snapshot".into());
    }
    doc.feed.check_state(limits)?;
    check_times(&doc.session, doc.feed.acknowledged())?;
    Ok(doc)
}

/// The session's own clocks within range and none after the newest sample its feed
/// took (a last IMU time of 1e300 would leave no later sample an interval); a journal
/// only in a frame of the car's own, whose first fix ends it.
fn check_times(s: &SessionSnapshot, newest: Option<f64>) -> Result<(), String> {
    for (name, t) in [
        ("last_imu", s.last_imu),
        ("last_onboard", s.last_onboard),
        ("provisional.since", s.provisional.map(|p| p.since)),
    ] {
        let Some(t) = t else { continue };
        if t.is_nan() || t.abs() > crate::sensors::MAX_TIME_S {
            return Err(format!("session.{name}: out of range"));
        }
        if newest.is_none_or(|n| t > n) {
            return Err(format!(
                "session.{name}: after the newest sample the feed took"
            ));
        }
    }
    if s.provisional.is_none() && s.filter.as_ref().is_some_and(|f| f.journal.is_some()) {
        return Err("session.filter.journal: a journal outside a frame of the car's own".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::velocity::NoCorrection;

    fn session() -> Session {
        Session::new(crate::session::test_config(), Box::new(NoCorrection))
    }

    fn keys(byte: u8) -> SnapshotKeys {
        SnapshotKeys(vec![vec![byte; 32]])
    }

    #[test]
    fn a_snapshot_loads_only_under_its_key_for_its_vehicle() {
        let (s, feed) = (session(), Feed::default());
        let limits = FeedLimits::default();
        let bytes = encode(&keys(1), "car-1", &s, &feed, &BTreeMap::new());
        decode(&bytes, &keys(1), "car-1", &limits).expect("its own");
        let e = decode(&bytes, &keys(2), "car-1", &limits).expect_err("another key");
        assert!(e.contains("signature"), "{e}");
        // a rotation: the new key signs, the old one still verifies
        let rotated = SnapshotKeys(vec![vec![2; 32], vec![1; 32]]);
        decode(&bytes, &rotated, "car-1", &limits).expect("old key during rotation");
        let e = decode(&bytes, &keys(1), "car-2", &limits).expect_err("another vehicle");
        assert!(e.contains("another vehicle"), "{e}");
        // one byte of the body changed
        let text = String::from_utf8(bytes).expect("utf-8");
        let forged = text.replacen("\"car-1\"", "\"car-9\"", 1);
        let e = decode(forged.as_bytes(), &keys(1), "car-9", &limits).expect_err("forged");
        assert!(e.contains("signature"), "{e}");
    }

    #[test]
    fn keys_come_from_hex_lines_and_errors_name_the_line_not_the_key() {
        let k = SnapshotKeys::from_hex_lines(&format!(
            "# new\n{}\n\n{}\n",
            "ab".repeat(32),
            "cd".repeat(40)
        ))
        .expect("two keys");
        assert_eq!(k.0.len(), 2);
        let e = SnapshotKeys::from_hex_lines(&"ab".repeat(16)).expect_err("short");
        assert!(e.starts_with("line 1: 16 bytes"), "{e}");
        let e = SnapshotKeys::from_hex_lines("secret-zz").expect_err("not hex");
        assert!(!e.contains("secret"), "{e}");
        assert!(SnapshotKeys::from_hex_lines("# nothing\n").is_err());
    }
}
