//! The server as exposed: TLS on both ports (and mTLS), a token per vehicle that reaches
//! its own vehicle's sessions only, the operator scope, the loopback rule without TLS,
//! and the per-caller rate and session quota, each against the real server with real
//! clients (tonic over rustls, ureq over rustls), certificates made with rcgen.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};

use driftless::server::auth::issue::{TokenSpec, ed25519_keypair, token};
use driftless::server::open_message;
use driftless::server::proto::localization_client::LocalizationClient;
use driftless::server::proto::{self as pb, client_message, server_message};
use driftless::server::tls::make::Ca;
use driftless::session::OpenSpec;

mod common;
use common::{metric, metrics_text, rt, start, start_tls};

/// Certificates, a token-signing key and its JWKS, in a temporary folder.
struct Keys {
    dir: tempfile::TempDir,
    ca: String,
    client: (String, String),
    signing: String,
}

impl Keys {
    fn new() -> Keys {
        let dir = tempfile::tempdir().expect("dir");
        let ca = Ca::new("driftless test CA").expect("ca");
        let server = ca.leaf(&["127.0.0.1", "localhost"], false).expect("server");
        let client = ca.leaf(&["fleet-gateway"], true).expect("client");
        let (signing, jwks) = ed25519_keypair("k1").expect("token key");
        for (name, text) in [
            ("ca.pem", &ca.cert),
            ("server.pem", &server.cert),
            ("server-key.pem", &server.key),
            ("jwks.json", &jwks),
            ("signing.pem", &signing),
        ] {
            std::fs::write(dir.path().join(name), text).expect("write");
        }
        Keys {
            dir,
            ca: ca.cert,
            client: (client.cert, client.key),
            signing,
        }
    }

    fn path(&self, name: &str) -> String {
        self.dir.path().join(name).display().to_string()
    }

    /// The flags of a server with TLS and tokens.
    fn tls_and_tokens(&self) -> Vec<String> {
        vec![
            "--tls-cert".into(),
            self.path("server.pem"),
            "--tls-key".into(),
            self.path("server-key.pem"),
            "--jwks".into(),
            self.path("jwks.json"),
        ]
    }

    fn token(&self, subject: &str, operator: bool, ttl_s: i64) -> String {
        token(
            &self.signing,
            &TokenSpec {
                subject,
                ttl_s,
                operator,
                kid: Some("k1"),
                ..Default::default()
            },
        )
        .expect("token")
    }

    async fn channel(
        &self,
        url: &str,
        client_cert: bool,
    ) -> Result<Channel, tonic::transport::Error> {
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&self.ca));
        if client_cert {
            tls = tls.identity(Identity::from_pem(&self.client.0, &self.client.1));
        }
        Channel::from_shared(url.to_string())
            .expect("url")
            .tls_config(tls)?
            .connect()
            .await
    }

    /// A REST agent trusting the test CA (with the client certificate for mTLS).
    fn agent(&self, client_cert: bool) -> ureq::Agent {
        use ureq::tls::{Certificate, ClientCert, PrivateKey, RootCerts, TlsConfig, TlsProvider};
        let ca = Certificate::from_pem(self.ca.as_bytes()).expect("ca");
        let mut tls = TlsConfig::builder()
            .provider(TlsProvider::Rustls)
            .unversioned_rustls_crypto_provider(Arc::new(ring_provider()))
            .root_certs(RootCerts::new_with_certs(&[ca]));
        if client_cert {
            let cert = Certificate::from_pem(self.client.0.as_bytes()).expect("cert");
            let key = PrivateKey::from_pem(self.client.1.as_bytes()).expect("key");
            tls = tls.client_cert(Some(ClientCert::new_with_certs(&[cert], key)));
        }
        ureq::Agent::config_builder()
            .tls_config(tls.build())
            .http_status_as_error(false)
            .build()
            .new_agent()
    }
}

/// The server's provider (rustls marks ring's deprecated for its lack of post-quantum
/// key exchange).
#[allow(deprecated)]
fn ring_provider() -> rustls::crypto::CryptoProvider {
    rustls::crypto::ring::default_provider()
}

type Authed = LocalizationClient<
    tonic::service::interceptor::InterceptedService<
        Channel,
        Box<dyn FnMut(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> + Send>,
    >,
>;

/// A client whose calls carry `token` (none: no header).
fn with_token(channel: Channel, token: Option<String>) -> Authed {
    let header: Option<tonic::metadata::MetadataValue<_>> =
        token.map(|t| format!("Bearer {t}").parse().expect("header"));
    LocalizationClient::with_interceptor(
        channel,
        Box::new(move |mut r: tonic::Request<()>| {
            if let Some(h) = &header {
                r.metadata_mut().insert("authorization", h.clone());
            }
            Ok(r)
        }),
    )
}

fn open(vehicle: &str) -> pb::OpenSession {
    open_message(&OpenSpec::new(vehicle, "none"))
}

fn session(id: &str) -> pb::SessionRef {
    pb::SessionRef {
        session_id: id.into(),
    }
}

#[test]
fn over_tls_a_vehicles_token_reaches_its_own_sessions_only() {
    let keys = Keys::new();
    let flags = keys.tls_and_tokens();
    let server = start_tls(&flags.iter().map(String::as_str).collect::<Vec<_>>());
    rt().block_on(async {
        // plaintext to the TLS port gets nowhere
        let plain = server.grpc.replacen("https://", "http://", 1);
        if let Ok(ch) = Channel::from_shared(plain).expect("url").connect().await {
            let e = with_token(ch, Some(keys.token("car-a", false, 600)))
                .list_sessions(pb::ListSessionsRequest {})
                .await
                .expect_err("plaintext to a TLS port");
            assert_ne!(e.code(), Code::Ok);
        }
        let channel = keys.channel(&server.grpc, false).await.expect("TLS");
        // health stays open
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let h = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "driftless.v1.Localization".into(),
            })
            .await
            .expect("health without a token");
        assert_eq!(h.into_inner().status, 1);

        // who is calling
        let e = with_token(channel.clone(), None)
            .create_session(open("car-a"))
            .await
            .expect_err("no token");
        assert_eq!(e.code(), Code::Unauthenticated, "{e}");
        let e = with_token(channel.clone(), Some(keys.token("car-a", false, -120)))
            .create_session(open("car-a"))
            .await
            .expect_err("expired");
        assert_eq!(e.code(), Code::Unauthenticated);
        assert!(e.message().contains("expired"), "{e}");
        let (other_key, _) = ed25519_keypair("k1").expect("key");
        let forged = token(
            &other_key,
            &TokenSpec {
                subject: "car-a",
                ttl_s: 600,
                kid: Some("k1"),
                ..Default::default()
            },
        )
        .expect("token");
        let e = with_token(channel.clone(), Some(forged))
            .create_session(open("car-a"))
            .await
            .expect_err("signed with another key");
        assert_eq!(e.code(), Code::Unauthenticated);

        // what it may reach
        let mut a = with_token(channel.clone(), Some(keys.token("car-a", false, 600)));
        let mut b = with_token(channel.clone(), Some(keys.token("car-b", false, 600)));
        let e = a
            .create_session(open("car-b"))
            .await
            .expect_err("another vehicle");
        assert_eq!(e.code(), Code::PermissionDenied, "{e}");
        assert!(e.message().starts_with("vehicle_id: "), "{e}");
        // a malformed id is refused as malformed, whoever asks (as over REST)
        let e = a
            .create_session(open("car-a\n"))
            .await
            .expect_err("a control character");
        assert_eq!(e.code(), Code::InvalidArgument, "{e}");
        assert!(e.message().starts_with("vehicle_id"), "{e}");
        let sa = a
            .create_session(open("car-a"))
            .await
            .expect("own")
            .into_inner();
        let sb = b
            .create_session(open("car-b"))
            .await
            .expect("own")
            .into_inner();
        for e in [
            b.get_session(session(&sa.session_id)).await.map(|_| ()),
            b.reset_session(session(&sa.session_id)).await.map(|_| ()),
            b.close_session(session(&sa.session_id)).await.map(|_| ()),
            b.get_vehicle_calibration(pb::VehicleRef {
                vehicle_id: "car-a".into(),
            })
            .await
            .map(|_| ()),
        ] {
            let e = e.expect_err("car-a's session with car-b's token");
            assert_eq!(e.code(), Code::PermissionDenied, "{e}");
        }
        b.get_session(session(&sb.session_id))
            .await
            .expect("own session");
        let listed = b
            .list_sessions(pb::ListSessionsRequest {})
            .await
            .expect("list")
            .into_inner()
            .sessions;
        assert_eq!(
            listed
                .iter()
                .map(|s| s.vehicle_id.as_str())
                .collect::<Vec<_>>(),
            ["car-b"]
        );
        // on a stream too
        let (tx, rx) = mpsc::channel(2);
        tx.send(pb::ClientMessage {
            message: Some(client_message::Message::Open(open("car-a"))),
        })
        .await
        .expect("send");
        let outcome = match b.stream(ReceiverStream::new(rx)).await {
            Err(e) => e,
            Ok(r) => r.into_inner().message().await.expect_err("refused"),
        };
        assert_eq!(outcome.code(), Code::PermissionDenied, "{outcome}");

        // an operator reaches every vehicle
        let mut ops = with_token(channel.clone(), Some(keys.token("ops", true, 600)));
        let all = ops
            .list_sessions(pb::ListSessionsRequest {})
            .await
            .expect("list")
            .into_inner()
            .sessions;
        assert_eq!(all.len(), 2);
        ops.close_session(session(&sa.session_id))
            .await
            .expect("operator closes car-a's");
    });

    // REST on the same terms
    let agent = keys.agent(false);
    let url = |p: &str| format!("{}{p}", server.http);
    let r = agent.get(url("/healthz")).call().expect("healthz");
    assert_eq!(r.status().as_u16(), 200);
    let mut r = agent.get(url("/v1/sessions")).call().expect("list");
    assert_eq!(r.status().as_u16(), 401);
    assert_eq!(
        r.headers()
            .get("www-authenticate")
            .and_then(|v| v.to_str().ok()),
        Some("Bearer")
    );
    let body: serde_json::Value = r.body_mut().read_json().expect("json");
    assert_eq!(body["error"]["field"], "authorization", "{body}");
    let bearer = |s: &str, op: bool| format!("Bearer {}", keys.token(s, op, 600));
    let mut r = agent
        .post(url("/v1/sessions"))
        .header("authorization", bearer("car-c", false))
        .send_json(serde_json::json!({"vehicle_id": "car-c", "velocity_source": "none"}))
        .expect("open");
    assert_eq!(r.status().as_u16(), 201);
    let opened: serde_json::Value = r.body_mut().read_json().expect("json");
    let id = opened["session_id"].as_str().expect("id").to_string();
    let r = agent
        .post(url("/v1/sessions"))
        .header("authorization", bearer("car-d", false))
        .send_json(serde_json::json!({"vehicle_id": "car-c"}))
        .expect("open");
    assert_eq!(r.status().as_u16(), 403);
    for (method, path) in [
        ("GET", format!("/v1/sessions/{id}")),
        ("DELETE", format!("/v1/sessions/{id}")),
        ("POST", format!("/v1/sessions/{id}/reset")),
    ] {
        let req = ureq::http::Request::builder()
            .method(method)
            .uri(url(&path))
            .header("authorization", bearer("car-d", false))
            .header("content-type", "application/json")
            .body(())
            .expect("request");
        let mut r = agent.run(req).expect("request");
        assert_eq!(r.status().as_u16(), 403, "{method} {path}");
        let body: serde_json::Value = r.body_mut().read_json().expect("json");
        assert_eq!(body["error"]["field"], "session_id", "{body}");
    }
    let r = agent
        .delete(url(&format!("/v1/sessions/{id}")))
        .header("authorization", bearer("ops", true))
        .call()
        .expect("close");
    assert_eq!(r.status().as_u16(), 200);
    let text = agent
        .get(url("/metrics"))
        .call()
        .expect("metrics stay open")
        .body_mut()
        .read_to_string()
        .expect("text");
    assert!(metric(&text, "driftless_refusals_total{reason=\"auth_missing\"}") >= 2.0);
    assert!(metric(&text, "driftless_refusals_total{reason=\"auth_expired\"}") >= 1.0);
    assert!(metric(&text, "driftless_refusals_total{reason=\"auth_invalid\"}") >= 1.0);
    assert!(metric(&text, "driftless_refusals_total{reason=\"forbidden\"}") >= 9.0);
    // and plaintext HTTP to the TLS port is no answer
    let plain = ureq::get(url("/healthz").replacen("https://", "http://", 1)).call();
    assert!(plain.is_err() || plain.is_ok_and(|r| r.status().as_u16() != 200));
}

#[test]
fn a_stream_that_outlives_its_token_is_ended_unauthenticated_at_its_next_message() {
    let keys = Keys::new();
    let mut flags = keys.tls_and_tokens();
    flags.extend(["--jwt-leeway-s".to_string(), "0".to_string()]);
    let server = start_tls(&flags.iter().map(String::as_str).collect::<Vec<_>>());
    rt().block_on(async {
        let channel = keys.channel(&server.grpc, false).await.expect("TLS");
        // `exp` is in whole seconds: 3 s from now is 2-3 s of validity
        let mut client = with_token(channel, Some(keys.token("car-e", false, 3)));
        let (tx, rx) = mpsc::channel(8);
        tx.send(pb::ClientMessage {
            message: Some(client_message::Message::Open(open("car-e"))),
        })
        .await
        .expect("send");
        let mut answers = client
            .stream(ReceiverStream::new(rx))
            .await
            .expect("a stream with a valid token")
            .into_inner();
        match answers
            .message()
            .await
            .expect("opened")
            .and_then(|m| m.message)
        {
            Some(server_message::Message::Opened(_)) => {}
            other => panic!("{other:?}"),
        }
        tokio::time::sleep(std::time::Duration::from_millis(4200)).await;
        tx.send(pb::ClientMessage { message: None })
            .await
            .expect("send");
        let e = answers.message().await.expect_err("the token has expired");
        assert_eq!(e.code(), Code::Unauthenticated, "{e}");
        assert!(e.message().contains("expired"), "{e}");
    });
    // the default skew of 30 s still takes a token a few seconds past its `exp`
    let server = start_tls(
        &keys
            .tls_and_tokens()
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    rt().block_on(async {
        let channel = keys.channel(&server.grpc, false).await.expect("TLS");
        with_token(channel, Some(keys.token("car-e", false, -5)))
            .list_sessions(pb::ListSessionsRequest {})
            .await
            .expect("within the default leeway");
    });
    let e = serve_outcome(&["--jwks", &keys.path("jwks.json"), "--jwt-leeway-s", "7200"])
        .expect_err("a day of skew");
    assert!(e.contains("jwt_leeway_s"), "{e}");
}

#[test]
fn with_mutual_tls_a_client_without_a_certificate_is_turned_away() {
    let keys = Keys::new();
    let (cert, key, ca) = (
        keys.path("server.pem"),
        keys.path("server-key.pem"),
        keys.path("ca.pem"),
    );
    let server = start_tls(&[
        "--tls-cert",
        &cert,
        "--tls-key",
        &key,
        "--tls-client-ca",
        &ca,
    ]);
    rt().block_on(async {
        let refused = match keys.channel(&server.grpc, false).await {
            Err(_) => true,
            Ok(ch) => LocalizationClient::new(ch)
                .list_sessions(pb::ListSessionsRequest {})
                .await
                .is_err(),
        };
        assert!(refused, "a client without a certificate was served");
        let ch = keys.channel(&server.grpc, true).await.expect("with one");
        LocalizationClient::new(ch)
            .list_sessions(pb::ListSessionsRequest {})
            .await
            .expect("served");
    });
    let url = format!("{}/healthz", server.http);
    assert!(keys.agent(false).get(&url).call().is_err());
    let r = keys
        .agent(true)
        .get(&url)
        .call()
        .expect("with a certificate");
    assert_eq!(r.status().as_u16(), 200);
}

/// `driftless serve` with `args`: its first line, or its error (it exits).
fn serve_outcome(args: &[&str]) -> Result<String, String> {
    use std::io::{BufRead, BufReader};
    let mut child = Command::new(env!("CARGO_BIN_EXE_driftless"))
        .arg("serve")
        .args(["--models", concat!(env!("CARGO_MANIFEST_DIR"), "/models")])
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let mut line = String::new();
    let _ = BufReader::new(child.stdout.take().expect("stdout")).read_line(&mut line);
    let _ = child.kill();
    let out = child.wait_with_output().expect("wait");
    if line.contains("serving") {
        Ok(line)
    } else {
        Err(String::from_utf8_lossy(&out.stderr).into_owned())
    }
}

#[test]
fn beyond_loopback_the_server_needs_tls_and_tokens_or_says_it_goes_without() {
    let keys = Keys::new();
    let wild = ["--grpc", "0.0.0.0:0", "--http", "127.0.0.1:0"];
    let e = serve_outcome(&wild).expect_err("plaintext beyond loopback");
    assert!(e.contains("grpc_addr") && e.contains("TLS"), "{e}");
    let (cert, key) = (keys.path("server.pem"), keys.path("server-key.pem"));
    let mut with_tls = wild.to_vec();
    with_tls.extend(["--tls-cert", &cert, "--tls-key", &key]);
    let e = serve_outcome(&with_tls).expect_err("TLS without tokens");
    assert!(e.contains("jwks_file"), "{e}");
    let jwks = keys.path("jwks.json");
    let mut both = with_tls.clone();
    both.extend(["--jwks", &jwks]);
    serve_outcome(&both).expect("TLS and tokens");
    let mut insecure = wild.to_vec();
    insecure.push("--insecure-plaintext");
    serve_outcome(&insecure).expect("told to go without");
    let e = serve_outcome(&[
        "--grpc",
        "127.0.0.1:0",
        "--http",
        "127.0.0.1:0",
        "--tls-cert",
        &cert,
    ])
    .expect_err("a certificate without its key");
    assert!(e.contains("tls"), "{e}");
    let bad_jwks = keys.path("server.pem");
    let e = serve_outcome(&[
        "--grpc",
        "127.0.0.1:0",
        "--http",
        "127.0.0.1:0",
        "--jwks",
        &bad_jwks,
    ])
    .expect_err("a JWKS that is not one");
    assert!(e.contains("jwks_file"), "{e}");
}

#[test]
fn a_caller_over_its_rate_or_session_quota_is_refused_and_others_are_not() {
    let server = start(&[
        "--requests-per-identity-s",
        "5",
        "--request-burst",
        "5",
        "--max-sessions-per-identity",
        "2",
    ]);
    rt().block_on(async {
        let ch = Channel::from_shared(server.grpc.clone())
            .expect("url")
            .connect()
            .await
            .expect("connect");
        let mut c = LocalizationClient::new(ch);
        c.create_session(open("q1")).await.expect("first");
        c.create_session(open("q2")).await.expect("second");
        let e = c.create_session(open("q3")).await.expect_err("a third");
        assert_eq!(e.code(), Code::ResourceExhausted);
        assert!(e.message().contains("maximum of 2"), "{e}");
        // the rate: a burst of calls well over 5 per second
        let mut limited = 0;
        for _ in 0..20 {
            if let Err(e) = c.list_sessions(pb::ListSessionsRequest {}).await {
                assert_eq!(e.code(), Code::ResourceExhausted);
                assert!(e.message().starts_with("rate: "), "{e}");
                limited += 1;
            }
        }
        assert!(limited >= 5, "{limited} of 20 refused");
        // a stream over the rate is answered in band and stays open
        tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
        let (tx, rx) = mpsc::channel(64);
        let mut answers = c
            .stream(ReceiverStream::new(rx))
            .await
            .expect("stream")
            .into_inner();
        let empty = || pb::ClientMessage { message: None };
        let mut fields = Vec::new();
        for _ in 0..20 {
            tx.send(empty()).await.expect("send");
            match answers
                .message()
                .await
                .expect("answer")
                .and_then(|m| m.message)
            {
                Some(server_message::Message::Rejected(r)) => fields.push(r.field),
                other => panic!("{other:?}"),
            }
        }
        assert!(fields.iter().any(|f| f == "rate"), "{fields:?}");
        tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
        tx.send(empty()).await.expect("send");
        match answers
            .message()
            .await
            .expect("answer")
            .and_then(|m| m.message)
        {
            Some(server_message::Message::Rejected(r)) => {
                assert_eq!(r.field, "message", "the stream goes on: {r:?}")
            }
            other => panic!("{other:?}"),
        }
    });
    // REST: 429 with Retry-After and the JSON body
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .new_agent();
    let mut saw = None;
    for _ in 0..20 {
        let r = agent
            .get(format!("{}/v1/sessions", server.http))
            .call()
            .expect("list");
        if r.status().as_u16() == 429 {
            saw = Some(r);
            break;
        }
    }
    let mut r = saw.expect("a 429 within 20 quick requests");
    assert!(r.headers().get("retry-after").is_some());
    let body: serde_json::Value = r.body_mut().read_json().expect("json");
    assert_eq!(body["error"]["field"], "rate", "{body}");
    let text = metrics_text(&server.http);
    assert!(metric(&text, "driftless_refusals_total{reason=\"rate\"}") >= 6.0);
    assert!(metric(&text, "driftless_refusals_total{reason=\"session_quota\"}") >= 1.0);
}

#[test]
fn replay_streams_over_tls_with_a_token_of_its_own_per_vehicle() {
    let keys = Keys::new();
    let flags = keys.tls_and_tokens();
    let server = start_tls(&flags.iter().map(String::as_str).collect::<Vec<_>>());
    let drive: PathBuf = [env!("CARGO_MANIFEST_DIR"), "tests/data/drives/sim-s21-001"]
        .iter()
        .collect();
    let report = keys.dir.path().join("replay.json");
    let replay = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_driftless"))
            .args([
                "replay",
                "--server",
                &server.grpc,
                "--ca",
                &keys.path("ca.pem"),
            ])
            .args(["--drive", &drive.display().to_string(), "--source", "none"])
            .args(args)
            .output()
            .expect("replay")
    };
    let (key, report_path) = (keys.path("signing.pem"), report.display().to_string());
    // 10x real time: 100 batches a second per vehicle, within the default rate of a token
    let out = replay(&[
        "--token-key",
        &key,
        "--token-kid",
        "k1",
        "--vehicles",
        "3",
        "--speed",
        "10",
        "--seconds",
        "120",
        "--json",
        &report_path,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).expect("report")).expect("json");
    assert_eq!(r["vehicles"], 3);
    assert!(r["poses"].as_u64().is_some_and(|n| n > 0), "{r}");
    assert_eq!(r["rejected_batches"], 0, "{r}");
    // one --token for every vehicle is another vehicle's token for all but one
    let one = keys.token(&format!("{}-0", "sim-s21-001"), false, 600);
    let out = replay(&[
        "--token",
        &one,
        "--vehicles",
        "2",
        "--speed",
        "0",
        "--seconds",
        "5",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("PermissionDenied") || err.contains("permission"),
        "{err}"
    );
}
