//! The door of both transports: who calls ([`super::auth`]), and how much each identity
//! may ask for: requests per second (a GCRA limiter per identity, `governor`) and live
//! sessions. Refusals are counted by reason in the metrics.

use std::net::IpAddr;
use std::num::NonZeroU32;

use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter};

use super::auth::{AuthError, Authenticator, Caller};
use super::metrics;

/// How much one identity may ask for.
#[derive(Debug, Clone, Copy)]
pub struct IdentityLimits {
    /// Requests per second (calls, stream messages, HTTP requests); 0: unlimited.
    pub requests_per_s: u32,
    /// Requests beyond the rate that a burst may take.
    pub burst: u32,
    /// Live sessions an identity may have opened (operators are exempt; `usize::MAX`:
    /// unlimited).
    pub max_sessions: usize,
}

/// Why a request is refused at the door.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// Who the caller is, or what it may reach.
    #[error(transparent)]
    Auth(#[from] AuthError),
    /// Over the identity's request rate.
    #[error("rate: more than {per_s} requests per second for this caller; retry in {retry_ms} ms")]
    Rate {
        /// The rate.
        per_s: u32,
        /// When the next request would be let in (ms).
        retry_ms: u64,
    },
}

impl Refusal {
    /// The label of the refusal in the metrics.
    pub fn reason(&self) -> &'static str {
        match self {
            Refusal::Auth(e) => e.reason(),
            Refusal::Rate { .. } => "rate",
        }
    }
}

/// Authentication and limits, shared by the gRPC and REST services.
#[derive(Debug)]
pub struct Guard {
    auth: Option<Authenticator>,
    rate: Option<DefaultKeyedRateLimiter<String>>,
    limits: IdentityLimits,
}

impl Guard {
    /// A guard checking tokens with `auth` (none: authentication off) under `limits`.
    pub fn new(auth: Option<Authenticator>, limits: IdentityLimits) -> Guard {
        let rate = NonZeroU32::new(limits.requests_per_s).map(|per_s| {
            let burst = NonZeroU32::new(limits.burst.max(limits.requests_per_s)).unwrap_or(per_s);
            RateLimiter::keyed(Quota::per_second(per_s).allow_burst(burst))
        });
        Guard { auth, rate, limits }
    }

    /// Does the server authenticate?
    pub fn authenticates(&self) -> bool {
        self.auth.is_some()
    }

    /// The limits.
    pub fn limits(&self) -> IdentityLimits {
        self.limits
    }

    /// Lets a request in: the caller its `authorization` header names (anyone from
    /// `peer` when authentication is off), within the caller's rate.
    pub fn admit(
        &self,
        authorization: Option<&str>,
        peer: Option<IpAddr>,
    ) -> Result<Caller, Refusal> {
        let caller = match &self.auth {
            Some(a) => a
                .verify(authorization)
                .map_err(|e| self.refused(e.into()))?,
            None => Caller::Anonymous(peer),
        };
        self.within_rate(&caller)?;
        Ok(caller)
    }

    /// One more request of `caller` (a message on its stream): within its rate, and its
    /// token still good?
    pub fn within_rate(&self, caller: &Caller) -> Result<(), Refusal> {
        if caller.expired() {
            return Err(self.refused(AuthError::Expired.into()));
        }
        let Some(rate) = &self.rate else {
            return Ok(());
        };
        rate.check_key(&caller.identity()).map_err(|not_until| {
            use governor::clock::{Clock, DefaultClock};
            let wait = not_until.wait_time_from(DefaultClock::default().now());
            self.refused(Refusal::Rate {
                per_s: self.limits.requests_per_s,
                retry_ms: wait.as_millis().try_into().unwrap_or(u64::MAX).max(1),
            })
        })
    }

    /// Counts an authorization refusal found after the door (another vehicle's session).
    pub fn forbidden(&self, e: AuthError) -> AuthError {
        metrics::refusal(e.reason());
        e
    }

    fn refused(&self, r: Refusal) -> Refusal {
        metrics::refusal(r.reason());
        r
    }

    /// The session quota of `caller`: `None` for operators and when unlimited.
    pub fn session_quota(&self, caller: &Caller) -> Option<(String, usize)> {
        match caller {
            Caller::Operator { .. } => None,
            _ if self.limits.max_sessions == usize::MAX => None,
            c => Some((c.identity(), self.limits.max_sessions)),
        }
    }

    /// Forgets the rate state of identities quiet for a while (bounded memory).
    pub fn upkeep(&self) {
        if let Some(r) = &self.rate {
            r.retain_recent();
            r.shrink_to_fit();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_burst_over_the_rate_is_refused_for_that_identity_only() {
        let g = Guard::new(
            None,
            IdentityLimits {
                requests_per_s: 5,
                burst: 5,
                max_sessions: 10,
            },
        );
        let a = Some(IpAddr::from([10, 0, 0, 1]));
        let b = Some(IpAddr::from([10, 0, 0, 2]));
        for _ in 0..5 {
            g.admit(None, a).expect("within the burst");
        }
        let e = g.admit(None, a).expect_err("over it");
        assert!(matches!(e, Refusal::Rate { per_s: 5, retry_ms } if retry_ms >= 1));
        assert!(e.to_string().starts_with("rate: "), "{e}");
        g.admit(None, b).expect("another identity is not touched");
        g.upkeep();
    }

    #[test]
    fn a_stream_whose_token_expired_is_refused_at_its_next_message() {
        let g = Guard::new(
            None,
            IdentityLimits {
                requests_per_s: 0,
                burst: 0,
                max_sessions: 1,
            },
        );
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .expect("clock")
            .as_secs();
        let live = Caller::Vehicle {
            id: "car".into(),
            expires: now + 600,
        };
        assert!(g.within_rate(&live).is_ok());
        // past its exp and the clock skew allowed
        let expired = Caller::Vehicle {
            id: "car".into(),
            expires: now - 120,
        };
        assert_eq!(
            g.within_rate(&expired),
            Err(Refusal::Auth(AuthError::Expired))
        );
    }

    #[test]
    fn unlimited_rate_and_operators_without_quota() {
        let g = Guard::new(
            None,
            IdentityLimits {
                requests_per_s: 0,
                burst: 0,
                max_sessions: 3,
            },
        );
        for _ in 0..1000 {
            g.admit(None, None).expect("no rate");
        }
        let op = Caller::Operator {
            id: "ops".into(),
            expires: u64::MAX / 2,
        };
        assert_eq!(g.session_quota(&op), None);
        assert_eq!(
            g.session_quota(&Caller::Anonymous(None)),
            Some(("addr:unknown".into(), 3))
        );
    }
}
