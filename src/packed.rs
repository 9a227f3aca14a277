//! Long runs of numbers in snapshots as base64 of their little-endian bytes, not as JSON
//! numbers: a session's snapshot carries its model's recurrent state (thousands of
//! `f32`), 20 s of the onboard delay's history (thousands of `f64` pairs) and its
//! covariances, and as
//! text they made a snapshot 230 kB and most of its encoding time. The bytes keep every
//! bit. Reading accepts both forms, so that snapshots written as numbers still load.

use std::collections::VecDeque;
use std::fmt;

use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use serde::de::{self, SeqAccess, Visitor};
use serde::{Deserializer, Serializer};

fn decode<E: de::Error>(s: &str, width: usize) -> Result<Vec<u8>, E> {
    let bytes = STANDARD
        .decode(s)
        .map_err(|_| E::custom("packed numbers: not base64"))?;
    if !bytes.len().is_multiple_of(width) {
        return Err(E::custom("packed numbers: a partial value"));
    }
    Ok(bytes)
}

/// `Vec<f32>` as base64 (`#[serde(with = "crate::packed::f32s")]`).
pub mod f32s {
    use super::*;

    /// The values' little-endian bytes, in base64.
    pub fn encode(v: &[f32]) -> String {
        let mut bytes = Vec::with_capacity(4 * v.len());
        for x in v {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        STANDARD.encode(bytes)
    }

    /// [`encode`] as a serializer.
    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&encode(v))
    }

    /// Base64 of little-endian bytes, or a sequence of numbers.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Vec<f32>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("base64 of f32 values, or a sequence of numbers")
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<Vec<f32>, E> {
                Ok(decode::<E>(s, 4)?
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect())
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f32>, A::Error> {
                let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 16));
                while let Some(x) = seq.next_element::<f32>()? {
                    out.push(x);
                }
                Ok(out)
            }
        }
        d.deserialize_any(V)
    }
}

/// `Vec<f64>` as base64 (`#[serde(with = "crate::packed::f64s")]`).
pub mod f64s {
    use super::*;

    /// The values' little-endian bytes, in base64.
    pub fn encode(v: &[f64]) -> String {
        let mut bytes = Vec::with_capacity(8 * v.len());
        for x in v {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        STANDARD.encode(bytes)
    }

    /// [`encode`] as a serializer.
    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&encode(v))
    }

    pub(super) struct V;
    impl<'de> Visitor<'de> for V {
        type Value = Vec<f64>;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("base64 of f64 values, or a sequence of numbers")
        }
        fn visit_str<E: de::Error>(self, s: &str) -> Result<Vec<f64>, E> {
            Ok(decode::<E>(s, 8)?
                .chunks_exact(8)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    f64::from_le_bytes(b)
                })
                .collect())
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f64>, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 16));
            while let Some(x) = seq.next_element::<f64>()? {
                out.push(x);
            }
            Ok(out)
        }
    }

    /// Base64 of little-endian bytes, or a sequence of numbers.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        d.deserialize_any(V)
    }
}

/// `Option<Vec<f64>>` as base64 or null (`#[serde(with = "crate::packed::opt_f64s")]`).
pub mod opt_f64s {
    use super::*;

    /// Null, or [`f64s::encode`].
    pub fn serialize<S: Serializer>(v: &Option<Vec<f64>>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(v) => s.serialize_some(&f64s::encode(v)),
            None => s.serialize_none(),
        }
    }

    /// Null, base64 of little-endian bytes, or a sequence of numbers.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<f64>>, D::Error> {
        struct O;
        impl<'de> Visitor<'de> for O {
            type Value = Option<Vec<f64>>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("null, or packed f64 values")
            }
            fn visit_none<E: de::Error>(self) -> Result<Self::Value, E> {
                Ok(None)
            }
            fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
                Ok(None)
            }
            fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
                d.deserialize_any(f64s::V).map(Some)
            }
        }
        d.deserialize_option(O)
    }
}

/// `VecDeque<(f64, f64)>` as base64 (`#[serde(with = "crate::packed::pairs")]`).
pub mod pairs {
    use super::*;

    /// The pairs' little-endian bytes, in base64.
    pub fn serialize<S: Serializer>(v: &VecDeque<(f64, f64)>, s: S) -> Result<S::Ok, S::Error> {
        let mut bytes = Vec::with_capacity(16 * v.len());
        for (a, b) in v {
            bytes.extend_from_slice(&a.to_le_bytes());
            bytes.extend_from_slice(&b.to_le_bytes());
        }
        s.serialize_str(&STANDARD.encode(bytes))
    }

    /// Base64 of little-endian bytes, or a sequence of pairs.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<VecDeque<(f64, f64)>, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = VecDeque<(f64, f64)>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("base64 of f64 pairs, or a sequence of pairs")
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<Self::Value, E> {
                let f = |c: &[u8]| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    f64::from_le_bytes(b)
                };
                Ok(decode::<E>(s, 16)?
                    .chunks_exact(16)
                    .map(|c| (f(&c[..8]), f(&c[8..])))
                    .collect())
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
                let mut out = VecDeque::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 16));
                while let Some(x) = seq.next_element::<(f64, f64)>()? {
                    out.push_back(x);
                }
                Ok(out)
            }
        }
        d.deserialize_any(V)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    struct Both {
        #[serde(with = "f32s")]
        a: Vec<f32>,
        #[serde(with = "pairs")]
        b: VecDeque<(f64, f64)>,
    }

    #[test]
    fn packed_numbers_keep_every_bit_and_the_old_form_still_reads() {
        let v = Both {
            a: vec![0.1, -3.5e-38, f32::MAX, 1.0 / 3.0],
            b: VecDeque::from(vec![(1.0 / 7.0, -0.0), (1e300, 5e-324)]),
        };
        let text = serde_json::to_string(&v).expect("json");
        assert!(!text.contains('['), "packed, not numbers: {text}");
        let back: Both = serde_json::from_str(&text).expect("read");
        assert_eq!(
            back.a.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            v.a.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(
            back.b
                .iter()
                .map(|(x, y)| (x.to_bits(), y.to_bits()))
                .collect::<Vec<_>>(),
            v.b.iter()
                .map(|(x, y)| (x.to_bits(), y.to_bits()))
                .collect::<Vec<_>>()
        );
        let old: Both =
            serde_json::from_str(r#"{"a": [0.5, 2.0], "b": [[1.0, 2.0]]}"#).expect("numbers");
        assert_eq!(old.a, vec![0.5, 2.0]);
        assert_eq!(old.b, VecDeque::from(vec![(1.0, 2.0)]));
        #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
        struct Doubles {
            #[serde(with = "f64s")]
            c: Vec<f64>,
            #[serde(default, with = "opt_f64s")]
            d: Option<Vec<f64>>,
        }
        for v in [
            Doubles {
                c: vec![0.1, -0.0, 1e-310],
                d: Some(vec![f64::MAX]),
            },
            Doubles { c: vec![], d: None },
        ] {
            let text = serde_json::to_string(&v).expect("json");
            let back: Doubles = serde_json::from_str(&text).expect("read");
            assert_eq!(
                back.c.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                v.c.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            );
            assert_eq!(back.d, v.d);
        }
        let old: Doubles = serde_json::from_str(r#"{"c": [1.5], "d": [2.5]}"#).expect("numbers");
        assert_eq!((old.c, old.d), (vec![1.5], Some(vec![2.5])));
        let absent: Doubles = serde_json::from_str(r#"{"c": []}"#).expect("no d");
        assert_eq!(absent.d, None);
        for bad in [r#"{"a": "!!", "b": ""}"#, r#"{"a": "AAA=", "b": ""}"#] {
            assert!(serde_json::from_str::<Both>(bad).is_err(), "{bad}");
        }
    }
}
