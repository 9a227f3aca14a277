//! What the server tests share: the real `driftless serve` on ephemeral ports.

#![allow(dead_code)]

pub mod synthetic;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use driftless::server::proto::localization_client::LocalizationClient;
use driftless::server::proto::{self as pb, client_message, server_message};

/// A running server, killed on drop.
pub struct Server {
    pub child: Child,
    /// `http://` or `https://` and the gRPC address.
    pub grpc: String,
    /// The same for the HTTP port.
    pub http: String,
    /// The same for the metrics port, if it has one (`--metrics`).
    pub metrics: Option<String>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A plaintext server on loopback with `extra` flags.
pub fn start(extra: &[&str]) -> Server {
    launch(extra, "http")
}

/// A server with `extra` flags that give it TLS.
pub fn start_tls(extra: &[&str]) -> Server {
    launch(extra, "https")
}

/// A server with `extra` flags that may hold no more than `open_files` files (its soft
/// and hard limit, which it cannot raise).
pub fn start_with_open_files(open_files: u64, extra: &[&str]) -> Server {
    let mut shell = Command::new("sh");
    shell.args([
        "-c",
        &format!("ulimit -n {open_files} && exec \"$0\" \"$@\""),
        env!("CARGO_BIN_EXE_driftless"),
    ]);
    launch_from(shell, extra, "http")
}

fn launch(extra: &[&str], scheme: &str) -> Server {
    launch_from(Command::new(env!("CARGO_BIN_EXE_driftless")), extra, scheme)
}

fn launch_from(mut command: Command, extra: &[&str], scheme: &str) -> Server {
    let mut child = command
        .args(["serve", "--grpc", "127.0.0.1:0", "--http", "127.0.0.1:0"])
        .args(["--models", concat!(env!("CARGO_MANIFEST_DIR"), "/models")])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start driftless serve");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("the serving line");
    // "driftless: serving gRPC on A, HTTP on B[, metrics on C]"
    let grpc = line
        .split("gRPC on ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .unwrap_or_else(|| panic!("no gRPC address in {line:?}"))
        .trim()
        .to_string();
    let after = |label: &str| {
        line.split(label)
            .nth(1)
            .and_then(|s| s.split(',').next())
            .map(|s| s.trim().to_string())
    };
    let http = after("HTTP on ").expect("HTTP address");
    Server {
        child,
        grpc: format!("{scheme}://{grpc}"),
        http: format!("{scheme}://{http}"),
        metrics: after("metrics on ").map(|m| format!("{scheme}://{m}")),
    }
}

/// A stream opened for `open`, answered message by message.
pub struct Live {
    pub tx: mpsc::Sender<pb::ClientMessage>,
    pub answers: tonic::Streaming<pb::ServerMessage>,
    pub opened: pb::SessionInfo,
}

impl Live {
    pub async fn open(url: &str, open: pb::OpenSession) -> Live {
        let mut client = LocalizationClient::connect(url.to_string())
            .await
            .expect("connect");
        let (tx, rx) = mpsc::channel(4);
        tx.send(pb::ClientMessage {
            message: Some(client_message::Message::Open(open)),
        })
        .await
        .expect("open");
        let mut answers = client
            .stream(ReceiverStream::new(rx))
            .await
            .expect("stream")
            .into_inner();
        let Some(server_message::Message::Opened(opened)) = answers
            .message()
            .await
            .expect("opened")
            .and_then(|m| m.message)
        else {
            panic!("not opened")
        };
        Live {
            tx,
            answers,
            opened,
        }
    }

    /// Sends one batch; its answer.
    pub async fn send(&mut self, b: pb::SampleBatch) -> server_message::Message {
        self.tx
            .send(pb::ClientMessage {
                message: Some(client_message::Message::Samples(b)),
            })
            .await
            .expect("send");
        self.answers
            .message()
            .await
            .expect("answer")
            .and_then(|m| m.message)
            .expect("a message")
    }
}

/// A `redis-server` of its own on a free loopback port (the session store), killed on
/// drop.
pub struct Redis {
    child: Child,
    /// `redis://127.0.0.1:PORT/0`.
    pub url: String,
    _dir: tempfile::TempDir,
}

impl Drop for Redis {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Redis {
    /// Stops (`STOP`) or continues (`CONT`) the server: a store that hangs, then
    /// catches up with what was sent meanwhile.
    pub fn signal(&self, signal: &str) {
        let ok = Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(self.child.id().to_string())
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "kill -{signal} redis-server");
    }
}

/// Starts one (Debian's redis-server, which `scripts/setup-services` installs).
pub fn redis() -> Redis {
    let port = free_port();
    let dir = tempfile::tempdir().expect("tempdir");
    let child = Command::new("redis-server")
        .args(["--port", &port.to_string(), "--bind", "127.0.0.1"])
        .args(["--save", "", "--appendonly", "no"])
        .arg("--dir")
        .arg(dir.path())
        .stdout(Stdio::null())
        .spawn()
        .expect("redis-server (scripts/setup-services installs it)");
    let redis = Redis {
        child,
        url: format!("redis://127.0.0.1:{port}/0"),
        _dir: dir,
    };
    wait_for_port(port, "redis-server");
    redis
}

/// A port free on loopback now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// Waits until something listens on `port`.
pub fn wait_for_port(port: u16, what: &str) {
    for _ in 0..100 {
        if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("{what} did not come up on port {port}");
}

/// Batches of 100 ms of a drive, as a vehicle sends them, GNSS left out in `outage`.
pub fn batches(drive: &driftless::drive::Drive, outage: (f64, f64)) -> Vec<pb::SampleBatch> {
    use driftless::sensors::Sample;
    let samples = drive.samples();
    let mut out = Vec::new();
    let mut current = Vec::new();
    let mut end = samples[0].t() + 0.1;
    for s in samples {
        if matches!(s, Sample::Gnss(g) if g.t >= outage.0 && g.t < outage.1) {
            continue;
        }
        while s.t() > end {
            if !current.is_empty() {
                out.push(driftless::server::wire_batch(&current));
                current.clear();
            }
            end += 0.1;
        }
        current.push(s);
    }
    out.push(driftless::server::wire_batch(&current));
    out
}

/// A multi-threaded runtime for a test's async clients.
pub fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime")
}

/// A fixture drive of `tests/data/drives`.
pub fn fixture(name: &str) -> driftless::drive::Drive {
    driftless::drive::Drive::load(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/drives")
            .join(name),
    )
    .expect("fixture drive")
}

/// The server's Prometheus text (`GET {http}/metrics`, open without a token).
/// An HTTP client that hands back 4xx and 5xx answers as answers, not errors: the tests
/// read their status and JSON body.
pub fn answering_agent() -> ureq::Agent {
    ureq::Agent::new_with_config(
        ureq::config::Config::builder()
            .http_status_as_error(false)
            .build(),
    )
}

pub fn metrics_text(http: &str) -> String {
    ureq::get(format!("{http}/metrics"))
        .call()
        .expect("metrics")
        .body_mut()
        .read_to_string()
        .expect("text")
}

/// A sample of the Prometheus text `text`: the value after `name_and_labels`.
pub fn metric(text: &str, name_and_labels: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name_and_labels))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{name_and_labels} missing from\n{text}"))
}
