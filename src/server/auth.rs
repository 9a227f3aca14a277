//! Who is calling: per-vehicle bearer tokens (JWT signed with EdDSA or ES256) checked
//! against the public keys of a JWKS file. A token's subject is a vehicle id and reaches
//! that vehicle's sessions only; the `operator` scope reaches every vehicle's. Without a
//! JWKS the server does not authenticate, and callers are known by their address.

use std::net::IpAddr;
use std::time::{SystemTime, UNIX_EPOCH};

use jsonwebtoken::jwk::JwkSet;
use jsonwebtoken::{Algorithm, DecodingKey, Validation};
use serde::Deserialize;

/// The scope (space-separated `scope` claim) that reaches every vehicle's sessions.
pub const OPERATOR_SCOPE: &str = "operator";

/// Longest bearer token looked at (bytes); a longer one is refused unread.
const MAX_TOKEN_BYTES: usize = 8 << 10;

/// Clock skew allowed on `exp` and `nbf` (s) unless configured (`jwt_leeway_s`).
pub const DEFAULT_LEEWAY_S: u64 = 30;

/// A caller the server let in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Caller {
    /// Authentication is off: anyone, known by the peer's address.
    Anonymous(Option<IpAddr>),
    /// A vehicle's token: its own sessions only.
    Vehicle {
        /// The token's subject, a vehicle id.
        id: String,
        /// When the token stops being accepted: its `exp` plus the clock skew allowed
        /// (s since the Unix epoch).
        expires: u64,
    },
    /// An operator's token: every vehicle's sessions.
    Operator {
        /// The token's subject.
        id: String,
        /// When the token stops being accepted: its `exp` plus the clock skew allowed
        /// (s since the Unix epoch).
        expires: u64,
    },
}

/// Why a caller is not let in, or not to this vehicle.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    /// No `authorization: Bearer` token.
    #[error("authorization: a bearer token is required")]
    Missing,
    /// A token that does not verify (shape, signature, key, issuer, audience, claims).
    #[error("authorization: invalid token ({0})")]
    Invalid(&'static str),
    /// A token past its `exp`.
    #[error("authorization: the token has expired")]
    Expired,
    /// A good token for another vehicle.
    #[error(
        "{field}: this token is for vehicle {subject:?}; another vehicle's sessions need the operator scope"
    )]
    Forbidden {
        /// The field naming what it reached for.
        field: &'static str,
        /// The token's subject (a bounded echo).
        subject: String,
    },
}

impl AuthError {
    /// The label of the refusal in the metrics.
    pub fn reason(&self) -> &'static str {
        match self {
            AuthError::Missing => "auth_missing",
            AuthError::Invalid(_) => "auth_invalid",
            AuthError::Expired => "auth_expired",
            AuthError::Forbidden { .. } => "forbidden",
        }
    }

    /// True for the refusals of who the caller is (401), false for what it may do (403).
    pub fn unauthenticated(&self) -> bool {
        !matches!(self, AuthError::Forbidden { .. })
    }
}

fn now_s() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

impl Caller {
    /// May this caller act on `vehicle_id`'s sessions? `field` names the request's field
    /// in the refusal.
    pub fn may_act_for(&self, vehicle_id: &str, field: &'static str) -> Result<(), AuthError> {
        match self {
            Caller::Anonymous(_) | Caller::Operator { .. } => Ok(()),
            Caller::Vehicle { id, .. } if id == vehicle_id => Ok(()),
            Caller::Vehicle { id, .. } => Err(AuthError::Forbidden {
                field,
                subject: crate::velocity::registry::shown(id),
            }),
        }
    }

    /// The one vehicle a vehicle's token may act for; `None` for those who see all.
    pub fn vehicle(&self) -> Option<&str> {
        match self {
            Caller::Vehicle { id, .. } => Some(id),
            Caller::Anonymous(_) | Caller::Operator { .. } => None,
        }
    }

    /// Is the caller an operator or anyone (authentication off)?
    pub fn sees_all(&self) -> bool {
        !matches!(self, Caller::Vehicle { .. })
    }

    /// Has the token expired (a long stream outlives it)?
    pub fn expired(&self) -> bool {
        match self {
            Caller::Anonymous(_) => false,
            Caller::Vehicle { expires, .. } | Caller::Operator { expires, .. } => {
                now_s() > *expires
            }
        }
    }

    /// The identity that quotas and rates count against.
    pub fn identity(&self) -> String {
        match self {
            Caller::Anonymous(Some(ip)) => format!("addr:{ip}"),
            Caller::Anonymous(None) => "addr:unknown".into(),
            Caller::Vehicle { id, .. } => format!("vehicle:{id}"),
            Caller::Operator { id, .. } => format!("operator:{id}"),
        }
    }
}

/// The claims read from a token.
#[derive(Debug, Deserialize)]
struct Claims {
    sub: String,
    exp: u64,
    #[serde(default)]
    scope: String,
}

/// One verifying key of the JWKS.
struct Key {
    kid: Option<String>,
    alg: Algorithm,
    key: DecodingKey,
}

/// Verifies bearer tokens against the keys of a JWKS.
pub struct Authenticator {
    keys: Vec<Key>,
    issuer: Option<String>,
    audience: Option<String>,
    /// Clock skew allowed on `exp` and `nbf` (s).
    leeway: u64,
}

impl std::fmt::Debug for Authenticator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Authenticator")
            .field("keys", &self.keys.len())
            .field("issuer", &self.issuer)
            .field("audience", &self.audience)
            .finish()
    }
}

impl Authenticator {
    /// Reads a JWKS (`{"keys": [...]}`): Ed25519 (`OKP`) keys verify EdDSA tokens and
    /// P-256 (`EC`) keys ES256 ones; any other key is an error, as is an empty set. A
    /// key that says it is not for verifying signatures (`use` other than `sig`,
    /// `key_ops` without `verify`: an identity provider's set may hold encryption keys)
    /// is left out, and one whose `alg` names another algorithm than its curve's is an
    /// error. `issuer` and `audience`, when given, are required of every token.
    pub fn from_jwks(
        text: &str,
        issuer: Option<&str>,
        audience: Option<&str>,
    ) -> Result<Authenticator, String> {
        use jsonwebtoken::jwk::{
            AlgorithmParameters, EllipticCurve, KeyAlgorithm, KeyOperations, PublicKeyUse,
        };
        let set: JwkSet = serde_json::from_str(text).map_err(|e| format!("not a JWKS: {e}"))?;
        let mut keys = Vec::new();
        for (i, jwk) in set.keys.iter().enumerate() {
            let c = &jwk.common;
            let verifies = c
                .public_key_use
                .as_ref()
                .is_none_or(|u| *u == PublicKeyUse::Signature)
                && c.key_operations
                    .as_ref()
                    .is_none_or(|ops| ops.contains(&KeyOperations::Verify));
            if !verifies {
                continue;
            }
            let alg = match &jwk.algorithm {
                AlgorithmParameters::OctetKeyPair(p) if p.curve == EllipticCurve::Ed25519 => {
                    Algorithm::EdDSA
                }
                AlgorithmParameters::EllipticCurve(p) if p.curve == EllipticCurve::P256 => {
                    Algorithm::ES256
                }
                _ => {
                    return Err(format!(
                        "key {i}: only Ed25519 (EdDSA) and P-256 (ES256) keys are accepted"
                    ));
                }
            };
            let named = match c.key_algorithm {
                None => alg,
                Some(KeyAlgorithm::EdDSA) => Algorithm::EdDSA,
                Some(KeyAlgorithm::ES256) => Algorithm::ES256,
                Some(other) => {
                    return Err(format!(
                        "key {i}: alg {other:?} is not its curve's ({alg:?})"
                    ));
                }
            };
            if named != alg {
                return Err(format!(
                    "key {i}: alg {named:?} is not its curve's ({alg:?})"
                ));
            }
            let key = DecodingKey::from_jwk(jwk).map_err(|e| format!("key {i}: {e}"))?;
            keys.push(Key {
                kid: jwk.common.key_id.clone(),
                alg,
                key,
            });
        }
        if keys.is_empty() {
            return Err("no keys that verify signatures".into());
        }
        Ok(Authenticator {
            keys,
            issuer: issuer.map(str::to_string),
            audience: audience.map(str::to_string),
            leeway: DEFAULT_LEEWAY_S,
        })
    }

    /// Allows `seconds` of clock skew on `exp` and `nbf` (a token is taken until `exp`
    /// plus that, and a stream ended at its next message after).
    pub fn with_leeway(mut self, seconds: u64) -> Authenticator {
        self.leeway = seconds;
        self
    }

    /// The caller of a request whose `authorization` header (if any) is `header`.
    pub fn verify(&self, header: Option<&str>) -> Result<Caller, AuthError> {
        let header = header.ok_or(AuthError::Missing)?;
        if header.len() > MAX_TOKEN_BYTES {
            return Err(AuthError::Invalid("too long"));
        }
        // the scheme's name is case-insensitive (RFC 9110, 11.1)
        let token = header
            .split_once(' ')
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .ok_or(AuthError::Invalid("not a bearer token"))?
            .1
            .trim();
        let head = jsonwebtoken::decode_header(token).map_err(|_| AuthError::Invalid("shape"))?;
        let candidates = self.keys.iter().filter(|k| {
            k.alg == head.alg && (head.kid.is_none() || k.kid.is_none() || k.kid == head.kid)
        });
        let mut last = AuthError::Invalid("no key of the token's kid and alg");
        for k in candidates {
            let mut v = Validation::new(k.alg);
            v.leeway = self.leeway;
            // an issuer or audience configured is required, not only checked if present
            let mut required = vec!["exp", "sub"];
            required.extend(self.issuer.as_ref().map(|_| "iss"));
            required.extend(self.audience.as_ref().map(|_| "aud"));
            v.set_required_spec_claims(&required);
            v.validate_nbf = true;
            match &self.audience {
                Some(a) => v.set_audience(&[a]),
                None => v.validate_aud = false,
            }
            if let Some(i) = &self.issuer {
                v.set_issuer(&[i]);
            }
            match jsonwebtoken::decode::<Claims>(token, &k.key, &v) {
                Ok(data) => return caller(data.claims, self.leeway),
                Err(e) => {
                    use jsonwebtoken::errors::ErrorKind as K;
                    last = match e.kind() {
                        K::ExpiredSignature => return Err(AuthError::Expired),
                        K::InvalidSignature => AuthError::Invalid("signature"),
                        K::InvalidIssuer => return Err(AuthError::Invalid("issuer")),
                        K::InvalidAudience => return Err(AuthError::Invalid("audience")),
                        K::ImmatureSignature => return Err(AuthError::Invalid("not yet valid")),
                        K::MissingRequiredClaim(_) | K::InvalidClaimFormat(_) | K::Json(_) => {
                            return Err(AuthError::Invalid("claims"));
                        }
                        _ => AuthError::Invalid("signature"),
                    };
                }
            }
        }
        Err(last)
    }
}

fn caller(c: Claims, leeway: u64) -> Result<Caller, AuthError> {
    let expires = c.exp.saturating_add(leeway);
    if crate::session::check_vehicle_id(&c.sub).is_err() {
        return Err(AuthError::Invalid("subject"));
    }
    if c.scope.split(' ').any(|s| s == OPERATOR_SCOPE) {
        Ok(Caller::Operator { id: c.sub, expires })
    } else {
        Ok(Caller::Vehicle { id: c.sub, expires })
    }
}

/// Makes signing keys and tokens: what `driftless keys` and the tests use.
pub mod issue {
    use base64::Engine;
    use jsonwebtoken::{Algorithm, EncodingKey, Header};
    use serde::Serialize;

    /// An Ed25519 signing key (PKCS#8 PEM) and the JWKS of its public half under `kid`.
    pub fn ed25519_keypair(kid: &str) -> Result<(String, String), String> {
        let pair = rcgen::KeyPair::generate_for(&rcgen::PKCS_ED25519).map_err(|e| e.to_string())?;
        let x = base64::engine::general_purpose::URL_SAFE_NO_PAD.encode(pair.public_key_raw());
        let jwks = serde_json::json!({"keys": [{
            "kty": "OKP", "crv": "Ed25519", "x": x, "kid": kid, "alg": "EdDSA", "use": "sig",
        }]});
        Ok((pair.serialize_pem(), format!("{jwks:#}\n")))
    }

    #[derive(Serialize)]
    struct Claims<'a> {
        sub: &'a str,
        exp: u64,
        iat: u64,
        #[serde(skip_serializing_if = "str::is_empty")]
        scope: &'a str,
        #[serde(skip_serializing_if = "Option::is_none")]
        iss: Option<&'a str>,
        #[serde(skip_serializing_if = "Option::is_none")]
        aud: Option<&'a str>,
    }

    /// What a token says.
    #[derive(Debug, Clone, Default)]
    pub struct TokenSpec<'a> {
        /// The vehicle id (or an operator's name).
        pub subject: &'a str,
        /// Seconds from now until it expires (negative: already expired).
        pub ttl_s: i64,
        /// With the operator scope.
        pub operator: bool,
        /// The key id to name in the header.
        pub kid: Option<&'a str>,
        /// `iss` and `aud` claims.
        pub issuer: Option<&'a str>,
        /// See `issuer`.
        pub audience: Option<&'a str>,
    }

    /// A token signed with the Ed25519 key `pem` (PKCS#8).
    pub fn token(pem: &str, spec: &TokenSpec) -> Result<String, String> {
        let key = EncodingKey::from_ed_pem(pem.as_bytes()).map_err(|e| e.to_string())?;
        let now = super::now_s();
        let mut header = Header::new(Algorithm::EdDSA);
        header.kid = spec.kid.map(str::to_string);
        let claims = Claims {
            sub: spec.subject,
            exp: now.saturating_add_signed(spec.ttl_s),
            iat: now,
            scope: if spec.operator {
                super::OPERATOR_SCOPE
            } else {
                ""
            },
            iss: spec.issuer,
            aud: spec.audience,
        };
        jsonwebtoken::encode(&header, &claims, &key).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::issue::{TokenSpec, ed25519_keypair, token};
    use super::*;

    fn spec(subject: &str) -> TokenSpec<'_> {
        TokenSpec {
            subject,
            ttl_s: 600,
            kid: Some("k1"),
            ..Default::default()
        }
    }

    #[test]
    fn a_vehicle_token_reaches_its_own_vehicle_only() {
        let (pem, jwks) = ed25519_keypair("k1").expect("keys");
        let auth = Authenticator::from_jwks(&jwks, None, None).expect("jwks");
        let t = token(&pem, &spec("car-7")).expect("token");
        let c = auth.verify(Some(&format!("Bearer {t}"))).expect("verifies");
        for scheme in ["bearer", "BEARER", "BeArEr"] {
            assert!(
                auth.verify(Some(&format!("{scheme} {t}"))).is_ok(),
                "{scheme}"
            );
        }
        for not in [format!("Basic {t}"), t.clone(), format!("Bearer{t}")] {
            assert!(auth.verify(Some(&not)).is_err(), "{not}");
        }
        assert!(matches!(&c, Caller::Vehicle { id, .. } if id == "car-7"));
        assert!(c.may_act_for("car-7", "vehicle_id").is_ok());
        let e = c
            .may_act_for("car-8", "vehicle_id")
            .expect_err("another vehicle");
        assert!(!e.unauthenticated());
        assert!(!c.sees_all());
        let op = token(
            &pem,
            &TokenSpec {
                operator: true,
                ..spec("ops")
            },
        )
        .expect("token");
        let c = auth
            .verify(Some(&format!("Bearer {op}")))
            .expect("verifies");
        assert!(c.may_act_for("car-8", "vehicle_id").is_ok() && c.sees_all());
    }

    #[test]
    fn bad_tokens_are_refused_by_reason() {
        let (pem, jwks) = ed25519_keypair("k1").expect("keys");
        let (other_pem, _) = ed25519_keypair("k1").expect("keys");
        let auth = Authenticator::from_jwks(&jwks, Some("fleet"), Some("driftless")).expect("jwks");
        let good = TokenSpec {
            issuer: Some("fleet"),
            audience: Some("driftless"),
            ..spec("car")
        };
        let bearer = |s: &TokenSpec| format!("Bearer {}", token(&pem, s).expect("token"));
        assert!(auth.verify(Some(&bearer(&good))).is_ok());
        assert_eq!(auth.verify(None), Err(AuthError::Missing));
        let expired = TokenSpec {
            ttl_s: -120,
            ..good.clone()
        };
        assert_eq!(
            auth.verify(Some(&bearer(&expired))),
            Err(AuthError::Expired)
        );
        let wrong_aud = TokenSpec {
            audience: Some("else"),
            ..good.clone()
        };
        assert_eq!(
            auth.verify(Some(&bearer(&wrong_aud))),
            Err(AuthError::Invalid("audience"))
        );
        let no_iss = TokenSpec {
            issuer: None,
            ..good.clone()
        };
        assert!(auth.verify(Some(&bearer(&no_iss))).is_err());
        let forged = format!("Bearer {}", token(&other_pem, &good).expect("token"));
        assert_eq!(
            auth.verify(Some(&forged)),
            Err(AuthError::Invalid("signature"))
        );
        for junk in ["Basic abc", "Bearer ", "Bearer a.b.c", &"x".repeat(10_000)] {
            assert!(
                matches!(auth.verify(Some(junk)), Err(AuthError::Invalid(_))),
                "{junk:.20}"
            );
        }
        // a token whose signature is cut off, and one with "alg": "none"
        let t = token(&pem, &good).expect("token");
        let (unsigned, _) = t.rsplit_once('.').expect("three parts");
        assert!(auth.verify(Some(&format!("Bearer {unsigned}."))).is_err());
        use base64::Engine;
        let b64 = base64::engine::general_purpose::URL_SAFE_NO_PAD;
        let payload = unsigned.split('.').nth(1).expect("payload");
        let none = format!(
            "{}.{payload}.",
            b64.encode(br#"{"alg":"none","typ":"JWT"}"#)
        );
        assert!(auth.verify(Some(&format!("Bearer {none}"))).is_err());
    }

    #[test]
    fn jwks_with_other_keys_are_refused() {
        assert!(Authenticator::from_jwks(r#"{"keys": []}"#, None, None).is_err());
        let hmac = r#"{"keys": [{"kty": "oct", "k": "c2VjcmV0", "alg": "HS256"}]}"#;
        let e = Authenticator::from_jwks(hmac, None, None).expect_err("an HMAC key");
        assert!(e.contains("key 0"), "{e}");
        assert!(Authenticator::from_jwks("not json", None, None).is_err());
    }

    /// A key the set marks for encryption, or for operations other than verifying,
    /// verifies no token; a key whose `alg` is not its curve's is an error.
    #[test]
    fn only_keys_for_verifying_signatures_verify_tokens() {
        let (pem, jwks) = ed25519_keypair("k1").expect("keys");
        let (_, other) = ed25519_keypair("k2").expect("keys");
        let token = issue::token(&pem, &spec("car-1")).expect("token");
        let header = format!("Bearer {token}");
        let with = |edit: &dyn Fn(&mut serde_json::Value)| {
            let mut set: serde_json::Value = serde_json::from_str(&jwks).expect("json");
            // a second, usable key keeps the set from being empty
            let k2: serde_json::Value = serde_json::from_str(&other).expect("json");
            edit(&mut set["keys"][0]);
            set["keys"]
                .as_array_mut()
                .expect("keys")
                .push(k2["keys"][0].clone());
            Authenticator::from_jwks(&set.to_string(), None, None)
        };
        let verified = |edit: &dyn Fn(&mut serde_json::Value)| {
            with(edit).expect("a set").verify(Some(&header)).is_ok()
        };
        assert!(verified(&|_| {}));
        assert!(verified(&|k| k["use"] = "sig".into()));
        assert!(verified(&|k| k["key_ops"] = serde_json::json!(["verify"])));
        assert!(!verified(&|k| k["use"] = "enc".into()));
        assert!(!verified(&|k| k["key_ops"] = serde_json::json!(["encrypt"])));
        assert!(verified(&|k| k["alg"] = "EdDSA".into()));
        let e = with(&|k| k["alg"] = "ES256".into()).expect_err("another alg");
        assert!(e.contains("key 0"), "{e}");
        // a set of nothing but encryption keys is no set
        let mut set: serde_json::Value = serde_json::from_str(&jwks).expect("json");
        set["keys"][0]["use"] = "enc".into();
        let e = Authenticator::from_jwks(&set.to_string(), None, None).expect_err("empty");
        assert!(e.contains("no keys"), "{e}");
    }
}
