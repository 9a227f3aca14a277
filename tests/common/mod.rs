//! What the server tests share: the real `driftless serve` on ephemeral ports.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

/// A running server, killed on drop.
pub struct Server {
    pub child: Child,
    /// `http://` or `https://` and the gRPC address.
    pub grpc: String,
    /// The same for the HTTP port.
    pub http: String,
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

fn launch(extra: &[&str], scheme: &str) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_driftless"))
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
    // "driftless: serving gRPC on A, HTTP on B"
    let grpc = line
        .split("gRPC on ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .unwrap_or_else(|| panic!("no gRPC address in {line:?}"))
        .trim()
        .to_string();
    let http = line
        .split("HTTP on ")
        .nth(1)
        .expect("HTTP address")
        .trim()
        .to_string();
    Server {
        child,
        grpc: format!("{scheme}://{grpc}"),
        http: format!("{scheme}://{http}"),
    }
}
