//! Long runs of numbers in snapshots as base64 of their little-endian bytes, not as JSON
//! numbers: a session's snapshot carries its model's recurrent state (thousands of
//! `f32`), 20 s of the onboard delay's history (thousands of `f64` pairs) and its
//! covariances, and as
//! text they made a snapshot 230 kB and most of its encoding time. The bytes keep every
//! bit. Reading accepts both forms, so that snapshots written as numbers still load. A
//! binary format (the session store's heads, CBOR) gets the bytes themselves.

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
    whole::<E>(&bytes, width)?;
    Ok(bytes)
}

fn whole<E: de::Error>(bytes: &[u8], width: usize) -> Result<(), E> {
    if !bytes.len().is_multiple_of(width) {
        return Err(E::custom("packed numbers: a partial value"));
    }
    Ok(())
}

/// `bytes` as base64 text for a text format, as themselves for a binary one.
fn put<S: Serializer>(bytes: &[u8], s: S) -> Result<S::Ok, S::Error> {
    if s.is_human_readable() {
        s.serialize_str(&STANDARD.encode(bytes))
    } else {
        s.serialize_bytes(bytes)
    }
}

fn le_f32s(v: &[f32]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(4 * v.len());
    for x in v {
        bytes.extend_from_slice(&x.to_le_bytes());
    }
    bytes
}

fn le_f64s(v: &[f64]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(8 * v.len());
    for x in v {
        bytes.extend_from_slice(&x.to_le_bytes());
    }
    bytes
}

fn f32s_of(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn f64_of(c: &[u8]) -> f64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(c);
    f64::from_le_bytes(b)
}

/// `Vec<f32>` as base64 (`#[serde(with = "crate::packed::f32s")]`).
pub mod f32s {
    use super::*;

    /// The values' little-endian bytes, in base64.
    pub fn encode(v: &[f32]) -> String {
        STANDARD.encode(le_f32s(v))
    }

    /// [`encode`] as a serializer (the bytes themselves for a binary format).
    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        put(&le_f32s(v), s)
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
                Ok(f32s_of(&decode::<E>(s, 4)?))
            }
            fn visit_bytes<E: de::Error>(self, b: &[u8]) -> Result<Vec<f32>, E> {
                whole::<E>(b, 4)?;
                Ok(f32s_of(b))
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
        STANDARD.encode(le_f64s(v))
    }

    /// [`encode`] as a serializer (the bytes themselves for a binary format).
    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        put(&le_f64s(v), s)
    }

    pub(super) struct V;
    impl<'de> Visitor<'de> for V {
        type Value = Vec<f64>;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("base64 of f64 values, or a sequence of numbers")
        }
        fn visit_str<E: de::Error>(self, s: &str) -> Result<Vec<f64>, E> {
            self.visit_bytes(&decode::<E>(s, 8)?)
        }
        fn visit_bytes<E: de::Error>(self, b: &[u8]) -> Result<Vec<f64>, E> {
            whole::<E>(b, 8)?;
            Ok(b.chunks_exact(8).map(f64_of).collect())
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

    /// Null, or [`f64s::serialize`].
    pub fn serialize<S: Serializer>(v: &Option<Vec<f64>>, s: S) -> Result<S::Ok, S::Error> {
        struct Packed<'a>(&'a [f64]);
        impl serde::Serialize for Packed<'_> {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                f64s::serialize(self.0, s)
            }
        }
        match v {
            Some(v) => s.serialize_some(&Packed(v)),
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

    /// The pairs' little-endian bytes, in base64 (themselves for a binary format).
    pub fn serialize<S: Serializer>(v: &VecDeque<(f64, f64)>, s: S) -> Result<S::Ok, S::Error> {
        let mut bytes = Vec::with_capacity(16 * v.len());
        for (a, b) in v {
            bytes.extend_from_slice(&a.to_le_bytes());
            bytes.extend_from_slice(&b.to_le_bytes());
        }
        put(&bytes, s)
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
                self.visit_bytes(&decode::<E>(s, 16)?)
            }
            fn visit_bytes<E: de::Error>(self, b: &[u8]) -> Result<Self::Value, E> {
                whole::<E>(b, 16)?;
                Ok(b.chunks_exact(16)
                    .map(|c| (f64_of(&c[..8]), f64_of(&c[8..])))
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

    #[test]
    fn a_binary_format_gets_the_bytes_themselves() {
        #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
        struct All {
            #[serde(with = "f32s")]
            a: Vec<f32>,
            #[serde(with = "pairs")]
            b: VecDeque<(f64, f64)>,
            #[serde(with = "f64s")]
            c: Vec<f64>,
            #[serde(with = "opt_f64s")]
            d: Option<Vec<f64>>,
        }
        let v = All {
            a: vec![0.1, f32::MIN_POSITIVE],
            b: VecDeque::from(vec![(1.0 / 7.0, -0.0)]),
            c: vec![1e-310, f64::NAN],
            d: Some(vec![-2.5]),
        };
        let mut cbor = Vec::new();
        ciborium::into_writer(&v, &mut cbor).expect("cbor");
        // the fields' names and 4 + 8 + 16 + 8 + 16 bytes of numbers, with their headers
        assert!(cbor.len() < 70, "{} bytes: not base64", cbor.len());
        let back: All = ciborium::from_reader(cbor.as_slice()).expect("read");
        assert_eq!(back.a, v.a);
        assert_eq!(back.b, v.b);
        assert_eq!(
            back.c.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            v.c.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(back.d, v.d);
        // a partial value is refused in bytes as in text
        use ciborium::Value as C;
        let field = |k: &str, v: C| (C::Text(k.into()), v);
        let cut = C::Map(vec![
            field("a", C::Bytes(vec![0, 0, 0])),
            field("b", C::Bytes(Vec::new())),
            field("c", C::Bytes(Vec::new())),
            field("d", C::Null),
        ]);
        let mut bytes = Vec::new();
        ciborium::into_writer(&cut, &mut bytes).expect("cbor");
        let e = ciborium::from_reader::<All, _>(bytes.as_slice()).expect_err("3 bytes");
        assert!(e.to_string().contains("partial value"), "{e}");
    }
}
