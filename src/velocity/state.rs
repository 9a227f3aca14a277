//! A source's changing state as a snapshot carries it.
//!
//! A learned source's state is mostly its model's recurrent state, some 20 kB of `f32`
//! (`crate::packed`). Held as a JSON value it could only be base64 text, which a session
//! store's binary head (CBOR) then carried as text: a third larger, and encoded to
//! base64 at every write. Held as a CBOR value it keeps those numbers as bytes, which a
//! binary format writes as they are and a JSON snapshot as the same base64 text as
//! before.

use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use ciborium::Value;
use serde::de::DeserializeOwned;
use serde::ser::{Error as _, SerializeMap, SerializeSeq};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A source's state: what [`crate::velocity::VelocitySource::save`] gives and
/// [`crate::velocity::VelocitySource::load`] takes back.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceState(Value);

impl Default for SourceState {
    fn default() -> SourceState {
        SourceState::NONE
    }
}

impl SourceState {
    /// No state (a stateless source).
    pub const NONE: SourceState = SourceState(Value::Null);

    /// `state` as a source state. Runs of numbers that serialize as bytes
    /// (`crate::packed`) stay bytes.
    pub fn of<T: Serialize + ?Sized>(state: &T) -> Result<SourceState, String> {
        Value::serialized(state)
            .map(SourceState)
            .map_err(|e| format!("source state: {e}"))
    }

    /// The state as a `T`; the error says what does not fit.
    pub fn typed<T: DeserializeOwned>(&self) -> Result<T, String> {
        self.0.deserialized().map_err(|e| e.to_string())
    }

    /// Whether it is no state.
    pub fn is_none(&self) -> bool {
        self.0.is_null()
    }
}

impl Serialize for SourceState {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        Tree(&self.0).serialize(s)
    }
}

impl<'de> Deserialize<'de> for SourceState {
    /// From a binary format, bytes where they were written; from JSON, the base64 text
    /// that the packed numbers' own deserializers read as well.
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<SourceState, D::Error> {
        Value::deserialize(d).map(SourceState)
    }
}

/// A value written for the format at hand: bytes as base64 text for a human-readable
/// format, every float as an `f64` (CBOR's own `Value` writes a float that fits an `f32`
/// as one, which JSON would print as the `f32`'s shortest digits: read back as `f64`,
/// another number).
struct Tree<'a>(&'a Value);

impl Serialize for Tree<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self.0 {
            Value::Null => s.serialize_unit(),
            Value::Bool(b) => s.serialize_bool(*b),
            Value::Text(t) => s.serialize_str(t),
            Value::Float(x) => s.serialize_f64(*x),
            Value::Integer(i) => {
                let i = i128::from(*i);
                match (u64::try_from(i), i64::try_from(i)) {
                    (Ok(u), _) => s.serialize_u64(u),
                    (_, Ok(n)) => s.serialize_i64(n),
                    _ => s.serialize_i128(i),
                }
            }
            Value::Bytes(b) if s.is_human_readable() => s.serialize_str(&STANDARD.encode(b)),
            Value::Bytes(b) => s.serialize_bytes(b),
            Value::Array(items) => {
                let mut seq = s.serialize_seq(Some(items.len()))?;
                for item in items {
                    seq.serialize_element(&Tree(item))?;
                }
                seq.end()
            }
            Value::Map(entries) => {
                let mut map = s.serialize_map(Some(entries.len()))?;
                for (k, v) in entries {
                    map.serialize_entry(&Tree(k), &Tree(v))?;
                }
                map.end()
            }
            // a source's own types serialize to none of these
            other => Err(S::Error::custom(format!(
                "source state: {other:?} has no place in a snapshot"
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct Saved {
        #[serde(with = "crate::packed::f32s")]
        numbers: Vec<f32>,
        rows: Vec<Vec<f32>>,
        t: Option<f64>,
        widened: f64,
        seen: u64,
        back: i64,
    }

    fn saved() -> Saved {
        Saved {
            numbers: vec![0.1, -3.5e-7, f32::MAX, 1.0 / 3.0],
            rows: vec![vec![0.1, 2.5], vec![]],
            t: Some(61.250_000_000_1),
            // an f64 that an f32 holds exactly, whose f32 digits ("0.1") read as f64
            // are another number
            widened: f64::from(0.1f32),
            seen: u64::MAX,
            back: -7,
        }
    }

    #[test]
    fn a_state_comes_back_to_the_bit_through_json_and_through_cbor() {
        let state = SourceState::of(&saved()).expect("state");
        let json = serde_json::to_string(&state).expect("json");
        let from_json: SourceState = serde_json::from_str(&json).expect("from json");
        assert_eq!(from_json.typed::<Saved>(), Ok(saved()));
        let mut cbor = Vec::new();
        ciborium::into_writer(&state, &mut cbor).expect("cbor");
        let from_cbor: SourceState = ciborium::from_reader(cbor.as_slice()).expect("from cbor");
        assert_eq!(from_cbor, state);
        assert_eq!(from_cbor.typed::<Saved>(), Ok(saved()));
    }

    #[test]
    fn json_carries_packed_numbers_as_base64_and_cbor_as_their_bytes() {
        let state = SourceState::of(&saved()).expect("state");
        let json: serde_json::Value = serde_json::to_value(&state).expect("json");
        assert_eq!(
            json["numbers"].as_str(),
            Some(crate::packed::f32s::encode(&saved().numbers).as_str())
        );
        assert_eq!(json["widened"].as_f64(), Some(f64::from(0.1f32)));
        let mut cbor = Vec::new();
        ciborium::into_writer(&state, &mut cbor).expect("cbor");
        let raw: Value = ciborium::from_reader(cbor.as_slice()).expect("cbor value");
        let numbers = raw
            .as_map()
            .and_then(|m| m.iter().find(|(k, _)| k.as_text() == Some("numbers")))
            .map(|(_, v)| v.clone());
        assert_eq!(
            numbers.and_then(|v| v.into_bytes().ok()).map(|b| b.len()),
            Some(16)
        );
    }

    #[test]
    fn a_state_of_a_snapshot_that_wrote_its_numbers_as_json_numbers_loads() {
        // `driftless-snapshot/2`: the recurrent state as a sequence of numbers, as
        // serde_json writes floats (always with a point or an exponent)
        let json = r#"{"numbers":[0.10000000149011612,-2.0,0.0],"rows":[[0.5]],"t":null,
                       "widened":1e-3,"seen":4,"back":-1}"#;
        let state: SourceState = serde_json::from_str(json).expect("a state");
        let s: Saved = state.typed().expect("loads");
        assert_eq!(s.numbers, vec![0.1, -2.0, 0.0]);
        assert_eq!(
            (s.rows, s.t, s.widened, s.seen),
            (vec![vec![0.5]], None, 1e-3, 4)
        );
    }

    #[test]
    fn a_state_that_does_not_fit_says_so() {
        let state = SourceState::of(&serde_json::json!({"numbers": "x"})).expect("state");
        assert!(state.typed::<Saved>().is_err());
        assert!(SourceState::NONE.is_none());
        assert!(SourceState::NONE.typed::<Saved>().is_err());
    }
}
