//! The scale-out end to end: `deploy/haproxy.cfg` (Debian's haproxy) in front of three
//! replicas that share a `redis-server`, vehicles streaming through it with
//! `driftless replay`. The replica that holds a vehicle is killed (SIGKILL) in the
//! middle of the drive, and another is drained (SIGTERM) later: every vehicle
//! reconnects through the gateway, loses no sample, and its poses are those of an
//! uninterrupted run.

use std::collections::HashMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use driftless::server::proto::localization_client::LocalizationClient;
use driftless::server::proto::{self as pb};

mod common;
use common::{free_port, redis, start, wait_for_port};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const BIN: &str = env!("CARGO_BIN_EXE_driftless");

struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn host(url: &str) -> &str {
    url.trim_start_matches("http://")
}

/// Which of the replicas at `urls` holds `vehicle`.
async fn holder(urls: &[String], vehicle: &str) -> Option<usize> {
    for (k, url) in urls.iter().enumerate() {
        let Ok(mut c) = LocalizationClient::connect(url.clone()).await else {
            continue;
        };
        if let Ok(list) = c.list_sessions(pb::ListSessionsRequest {}).await
            && list
                .into_inner()
                .sessions
                .iter()
                .any(|s| s.vehicle_id == vehicle)
        {
            return Some(k);
        }
    }
    None
}

/// Every pose's position by vehicle and time, from `replay --poses`.
fn poses(path: &Path) -> HashMap<(String, String), Vec<String>> {
    let mut out: HashMap<(String, String), Vec<String>> = HashMap::new();
    let mut r = csv::Reader::from_path(path).expect("poses csv");
    for rec in r.records() {
        let rec = rec.expect("a record");
        out.entry((rec[0].to_string(), rec[1].to_string()))
            .or_default()
            .push(format!("{},{},{}", &rec[2], &rec[3], &rec[4]));
    }
    out
}

fn replay(server: &str, dir: &Path, name: &str, speed: &str) -> Command {
    let mut c = Command::new(BIN);
    c.args(["replay", "--server", server])
        .arg("--drive")
        .arg(Path::new(ROOT).join("tests/data/drives/sim-s21-000"))
        .args(["--vehicles", "6", "--seconds", "80", "--speed", speed])
        .args(["--outage", "56:20"])
        .arg("--poses")
        .arg(dir.join(format!("{name}.csv")))
        .arg("--json")
        .arg(dir.join(format!("{name}.json")))
        .stdout(Stdio::null());
    c
}

#[test]
fn vehicles_go_on_through_the_gateway_when_their_replicas_are_killed_or_drained() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = redis();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, format!("{}\n", "5a".repeat(32))).expect("keys");
    let url = store.url.clone();
    let replicas: Vec<common::Server> = (0..3)
        .map(|_| {
            start(&[
                "--store-url",
                &url,
                "--snapshot-keys-file",
                keys.to_str().expect("utf-8"),
                "--shutdown-delay-s",
                "1",
            ])
        })
        .collect();
    let gateway_port = free_port();
    let _haproxy = Killed(
        Command::new("haproxy")
            .arg("-f")
            .arg(Path::new(ROOT).join("deploy/haproxy.cfg"))
            .env("DRIFTLESS_GATEWAY", format!("127.0.0.1:{gateway_port}"))
            .env("DRIFTLESS_REPLICA_1", host(&replicas[0].grpc))
            .env("DRIFTLESS_REPLICA_2", host(&replicas[1].grpc))
            .env("DRIFTLESS_REPLICA_3", host(&replicas[2].grpc))
            .stderr(Stdio::null())
            .spawn()
            .expect("haproxy (scripts/setup-services installs it)"),
    );
    wait_for_port(gateway_port, "haproxy");
    // every replica is checked up (rise 2 at 250 ms)
    std::thread::sleep(Duration::from_millis(1500));
    let reference = start(&[]);
    let status = replay(&reference.grpc, dir.path(), "reference", "0")
        .status()
        .expect("the reference replay");
    assert!(status.success());

    let gateway = format!("http://127.0.0.1:{gateway_port}");
    let mut run = replay(&gateway, dir.path(), "failover", "4")
        .spawn()
        .expect("replay through the gateway");
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let mut replicas = replicas;
    // in the outage (from 56 s of drive, 14 s of wall time at 4x): SIGKILL a replica
    // that holds vehicles, then SIGTERM another
    let started = Instant::now();
    for (at, signal) in [(14.5, "-KILL"), (16.5, "-TERM")] {
        while started.elapsed().as_secs_f64() < at {
            std::thread::sleep(Duration::from_millis(50));
        }
        // a replica that holds vehicles now
        let urls: Vec<String> = replicas.iter().map(|r| r.grpc.clone()).collect();
        let k = (0..6)
            .find_map(|v| rt.block_on(holder(&urls, &format!("sim-s21-000-{v}"))))
            .expect("a replica holds a vehicle");
        let mut server = replicas.remove(k);
        let pid = server.child.id().to_string();
        assert!(
            Command::new("kill")
                .args([signal, &pid])
                .status()
                .expect("kill")
                .success()
        );
        // killed, or drained: it exits by itself
        let exit = server.child.wait().expect("exit");
        assert!(
            signal == "-KILL" || exit.success(),
            "a clean exit after the drain: {exit:?}"
        );
    }
    assert!(
        run.wait().expect("replay").success(),
        "the replay through the gateway"
    );

    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("failover.json")).expect("report"),
    )
    .expect("json");
    println!("{report}");
    assert!(report["reconnects"].as_u64().unwrap_or(0) >= 2, "{report}");
    assert_eq!(report["samples_lost"], 0, "{report}");
    assert!(
        report["reconnect_s"]["max"].as_f64().unwrap_or(f64::MAX) < 2.0,
        "{report}"
    );
    let (got, want) = (
        poses(&dir.path().join("failover.csv")),
        poses(&dir.path().join("reference.csv")),
    );
    for (key, reference) in &want {
        let p = got
            .get(key)
            .unwrap_or_else(|| panic!("no pose at {key:?} after the failovers"));
        // a pose recomputed after a resend is the same pose
        for q in p {
            assert_eq!(q, &reference[0], "the pose of {key:?}");
        }
    }
}
