//! Replicas that share a Redis session store (a real `redis-server` on an ephemeral
//! port, real `driftless serve` processes): a vehicle whose replica is killed, or
//! drained, opens again on another replica and continues exactly where the store left
//! it, resending what came after the time its session acknowledges; a closed session is
//! forgotten by the store.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use driftless::drive::Drive;
use driftless::eval::open_spec;
use driftless::sensors::Sample;
use driftless::server::proto::localization_client::LocalizationClient;
use driftless::server::proto::{self as pb, server_message};
use driftless::server::{open_message, wire_batch, wire_batch_after as after};
use driftless::session::OpenSpec;

mod common;
use common::{Live, Redis, Server, metric, metrics_text, redis, rt, start};

/// A snapshot key file that the replicas share.
fn keys(dir: &Path) -> PathBuf {
    let path = dir.join("snapshot-keys");
    std::fs::write(&path, format!("{}\n", "7e".repeat(32))).expect("keys");
    path
}

fn replica(store: &Redis, keys: &Path) -> Server {
    replica_with(store, keys, &[])
}

/// A replica with `extra` flags.
fn replica_with(store: &Redis, keys: &Path, extra: &[&str]) -> Server {
    let mut flags = vec![
        "--store-url",
        &store.url,
        "--snapshot-keys-file",
        keys.to_str().expect("utf-8 path"),
        "--snapshot-every-s",
        "0.5",
        "--shutdown-delay-s",
        "0",
    ];
    flags.extend_from_slice(extra);
    start(&flags)
}

/// A store and two replicas that share it and a snapshot key (kept while the folder
/// lives).
fn two_replicas() -> (Redis, tempfile::TempDir, Server, Server) {
    let store = redis();
    let dir = tempfile::tempdir().expect("tempdir");
    let keys = keys(dir.path());
    let a = replica(&store, &keys);
    let b = replica(&store, &keys);
    (store, dir, a, b)
}

fn drive() -> Drive {
    Drive::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives/sim-s21-000"))
        .expect("fixture drive")
}

/// 100 ms batches of the drive's first `seconds`, with their last sample time.
fn batches(drive: &Drive, seconds: f64) -> Vec<(f64, pb::SampleBatch)> {
    batches_of(drive, seconds, |_| true)
}

/// [`batches`] of the samples `keep` keeps.
fn batches_of(
    drive: &Drive,
    seconds: f64,
    keep: impl Fn(&Sample) -> bool,
) -> Vec<(f64, pb::SampleBatch)> {
    let mut samples = drive.samples();
    samples.retain(|s| keep(s));
    driftless::sensors::in_order(&mut samples);
    let t0 = samples[0].t();
    let mut out: Vec<(f64, pb::SampleBatch)> = Vec::new();
    let mut current: Vec<Sample> = Vec::new();
    let mut end = t0 + 0.1;
    for s in samples.into_iter().take_while(|s| s.t() < t0 + seconds) {
        while s.t() > end {
            if let Some(last) = current.last() {
                out.push((last.t(), wire_batch(&current)));
                current.clear();
            }
            end += 0.1;
        }
        current.push(s);
    }
    if let Some(last) = current.last() {
        out.push((last.t(), wire_batch(&current)));
    }
    out
}

fn open(drive: &Drive, vehicle: &str) -> pb::OpenSession {
    open_message(&OpenSpec {
        output_rate_hz: 10.0,
        ..open_spec(&drive.meta, vehicle, "evc-mamba")
    })
}

/// One vehicle's stream on one server, whose batches are answered with poses.
struct Vehicle(Live);

impl Vehicle {
    async fn open(url: &str, open: pb::OpenSession) -> Vehicle {
        Vehicle(Live::open(url, open).await)
    }

    fn opened(&self) -> &pb::SessionInfo {
        &self.0.opened
    }

    async fn send(&mut self, b: pb::SampleBatch) -> pb::PoseBatch {
        match self.0.send(b).await {
            server_message::Message::Poses(p) => p,
            other => panic!("not poses: {other:?}"),
        }
    }
}

/// The poses' positions by time.
type Track = Vec<(f64, [f64; 3])>;

fn positions(p: &pb::PoseBatch) -> Track {
    p.poses
        .iter()
        .filter_map(|pose| {
            let v = pose.position_enu.as_ref()?;
            Some((pose.t, [v.x, v.y, v.z]))
        })
        .collect()
}

/// The same vehicle on one server that never fails.
async fn uninterrupted(url: &str, drive: &Drive, all: &[(f64, pb::SampleBatch)]) -> Track {
    let mut v = Vehicle::open(url, open(drive, "reference")).await;
    let mut track = Track::new();
    for (_, b) in all {
        track.extend(positions(&v.send(b.clone()).await));
    }
    track
}

/// Every pose of `got` is the reference's at its time, to the bit.
fn same_track(got: &Track, reference: &Track) {
    assert!(!got.is_empty(), "poses after the failover");
    for (t, p) in got {
        let (_, q) = reference
            .iter()
            .find(|(tr, _)| tr == t)
            .unwrap_or_else(|| panic!("the reference has no pose at {t}"));
        assert_eq!(p, q, "the pose at {t} s");
    }
}

/// A connection of its own to the store's Redis, to look at its keys.
/// The store's client on `store`: snapshots live a minute, commands wait 2 s.
async fn connected(store: &Redis) -> driftless::server::store::Store {
    driftless::server::store::Store::connect(
        &store.url,
        Duration::from_secs(60),
        Duration::from_secs(2),
    )
    .await
    .expect("store")
}

async fn raw(store: &Redis) -> redis::aio::MultiplexedConnection {
    redis::Client::open(store.url.as_str())
        .expect("url")
        .get_multiplexed_async_connection()
        .await
        .expect("connect")
}

/// Closes session `id` on the server at `url`.
async fn close(url: &str, id: &str) {
    LocalizationClient::connect(url.to_string())
        .await
        .expect("connect")
        .close_session(pb::SessionRef {
            session_id: id.to_string(),
        })
        .await
        .expect("closed");
}

#[test]
fn a_vehicle_continues_to_the_bit_on_another_replica_after_its_replica_is_killed() {
    let (_store, _keys, mut a, b) = two_replicas();
    let reference_server = start(&[]);
    let drive = drive();
    // poses begin at about 52 s, when the car moves off
    let all = batches(&drive, 62.0);
    rt().block_on(async {
        let reference = uninterrupted(&reference_server.grpc, &drive, &all).await;
        let mut v = Vehicle::open(&a.grpc, open(&drive, "car-1")).await;
        assert_eq!(v.opened().acknowledged_t, None, "a new session has nothing");
        let kill_at = all.len() - 40;
        let mut stored = None;
        for (t, batch) in &all[..kill_at] {
            let p = v.send(batch.clone()).await;
            assert_eq!(p.acknowledged_t, Some(*t), "every batch is acknowledged");
            stored = p.stored_t.or(stored);
        }
        // a write is due after snapshot_every_s, and runs in the background
        tokio::time::sleep(Duration::from_millis(600)).await;
        v.send(all[kill_at].1.clone()).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        // batches the store has not got: the vehicle resends them
        for (_, batch) in &all[kill_at + 1..kill_at + 6] {
            let p = v.send(batch.clone()).await;
            stored = p.stored_t.or(stored);
        }
        let stored = stored.expect("the store holds the session");
        assert_eq!(stored, all[kill_at].0, "the write after the pause");
        // the first write put the delay's logs, the later ones appended to them
        let text = metrics_text(&a.http);
        assert!(
            metric(&text, "driftless_store_appends_total") >= 1.0,
            "{text}"
        );
        a.child.kill().expect("SIGKILL");
        a.child.wait().expect("killed");

        // the vehicle opens again on the other replica and resends what came after
        let mut v = Vehicle::open(&b.grpc, open(&drive, "car-1")).await;
        let ack = v.opened().acknowledged_t.expect("loaded from the store");
        assert_eq!(ack, stored, "the stored state");
        let first = all.partition_point(|(t, _)| *t <= ack);
        assert!(first > 5, "the store held a state from well into the drive");
        // a resend of what the session has is dropped and counted, and yields nothing
        for (_, batch) in &all[first - 5..first] {
            let p = v.send(batch.clone()).await;
            let n = batch.imu.len()
                + batch.onboard.len()
                + batch.gnss.len()
                + batch.external_velocity.len();
            assert_eq!(p.duplicates as usize, n);
            assert!(p.poses.is_empty());
        }
        let mut track = Track::new();
        for (_, batch) in &all[first..] {
            let p = v.send(after(batch, ack)).await;
            track.extend(positions(&p));
        }
        same_track(&track, &reference);
    });
}

#[test]
fn a_store_that_hangs_past_a_writes_timeout_is_appended_to_after_it_catches_up() {
    let store = redis();
    let dir = tempfile::tempdir().expect("tempdir");
    let keys = keys(dir.path());
    let mut a = replica_with(&store, &keys, &["--store-timeout-s", "0.5"]);
    let b = replica(&store, &keys);
    let reference_server = start(&[]);
    let drive = drive();
    let all = batches(&drive, 62.0);
    let full_writes = |text: &str| {
        metric(text, "driftless_store_writes_total{outcome=\"ok\"}")
            - metric(text, "driftless_store_appends_total")
    };
    rt().block_on(async {
        let reference = uninterrupted(&reference_server.grpc, &drive, &all).await;
        let mut v = Vehicle::open(&a.grpc, open(&drive, "car-1")).await;
        let mut next = all.iter();
        for (_, batch) in next.by_ref().take(400) {
            v.send(batch.clone()).await;
        }
        // a batch every 200 ms (a write falls due every 0.5 s) until the store says `done`
        let metric_of = |name: &str| metric(&metrics_text(&a.http), name);
        let mut stored = None;
        let mut until = async |done: &dyn Fn() -> bool| {
            for _ in 0..50 {
                if done() {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
                let p = v.send(next.next().expect("a batch").1.clone()).await;
                stored = p.stored_t.or(stored);
            }
            panic!("not within 10 s: {}", metrics_text(&a.http));
        };
        // the first write puts the logs; the next appends to them
        until(&|| metric_of("driftless_store_appends_total") >= 1.0).await;
        let before = full_writes(&metrics_text(&a.http));
        assert!(before >= 1.0);
        // a write while the store hangs times out; Redis runs it once it goes on
        store.signal("STOP");
        until(&|| metric_of("driftless_store_writes_total{outcome=\"failed\"}") >= 1.0).await;
        store.signal("CONT");
        // the writes after it append to the logs as the timed-out write left them
        let appended = metric_of("driftless_store_appends_total");
        until(&|| metric_of("driftless_store_appends_total") >= appended + 3.0).await;
        let text = metrics_text(&a.http);
        assert_eq!(
            full_writes(&text),
            before,
            "no log written anew after the hang: {text}"
        );
        assert_eq!(
            metric(&text, "driftless_store_writes_total{outcome=\"diverged\"}"),
            0.0,
            "{text}"
        );
        let stored = stored.expect("stored");
        // and what they stored is whole: the vehicle continues to the bit elsewhere
        a.child.kill().expect("SIGKILL");
        a.child.wait().expect("killed");
        let mut v = Vehicle::open(&b.grpc, open(&drive, "car-1")).await;
        let ack = v.opened().acknowledged_t.expect("loaded from the store");
        // (a write may have ended after the last answer that told of one)
        assert!(
            ack >= stored,
            "the state stored last: {ack} against {stored}"
        );
        let first = all.partition_point(|(t, _)| *t <= ack);
        let mut track = Track::new();
        for (_, batch) in &all[first..] {
            track.extend(positions(&v.send(after(batch, ack)).await));
        }
        same_track(&track, &reference);
    });
}

/// A drain whose store hangs writes for its grace period, not for every session's
/// timeout in turn: with 600 sessions, 16 written at a time, each write waiting its
/// 0.5 s timeout, the drain would take at least 19 s; it gives up after the 2.5 s it
/// is allowed (three timeouts and a second, over a grace of 1 s) and the process exits.
#[test]
fn a_drain_while_the_store_hangs_ends_within_its_bound() {
    let store = redis();
    let dir = tempfile::tempdir().expect("tempdir");
    let keys = keys(dir.path());
    let mut a = replica_with(
        &store,
        &keys,
        &["--store-timeout-s", "0.5", "--shutdown-grace-s", "1"],
    );
    rt().block_on(async {
        let mut client = LocalizationClient::connect(a.grpc.clone())
            .await
            .expect("connect");
        for k in 0..600 {
            client
                .create_session(pb::OpenSession {
                    vehicle_id: format!("parked-{k}"),
                    velocity_source: "none".into(),
                    ..Default::default()
                })
                .await
                .expect("open");
        }
    });
    store.signal("STOP");
    let started = std::time::Instant::now();
    let term = Command::new("kill")
        .args(["-TERM", &a.child.id().to_string()])
        .status()
        .expect("kill");
    assert!(term.success());
    let mut exited = None;
    // far over the bound, and under half of what writing each session in turn takes
    while started.elapsed() < Duration::from_secs(9) {
        if let Some(status) = a.child.try_wait().expect("wait") {
            exited = Some(status);
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    store.signal("CONT");
    let status = exited.expect("the drain outlasted its bound");
    assert!(status.success(), "{status}");
}

/// How a vehicle drops its session's state.
#[derive(Debug, Clone, Copy)]
enum Dropping {
    GrpcReset,
    RestReset,
    FreshOpen,
}

#[test]
fn a_reset_or_a_fresh_open_is_stored_before_it_is_answered() {
    for how in [
        Dropping::GrpcReset,
        Dropping::RestReset,
        Dropping::FreshOpen,
    ] {
        drop_then_kill(how);
    }
}

/// A vehicle drops its session's state and its replica is killed at once: the next
/// replica loads the state it dropped to.
fn drop_then_kill(how: Dropping) {
    let (_store, _keys, mut a, b) = two_replicas();
    let drive = drive();
    let all = batches(&drive, 20.0);
    rt().block_on(async {
        let mut v = Vehicle::open(&a.grpc, open(&drive, "car-1")).await;
        let (before, later) = all.split_at(80);
        for (_, batch) in before {
            v.send(batch.clone()).await;
        }
        // the writes the batches begin run in the background: until one is answered
        let mut stored = None;
        for (_, batch) in later {
            if stored.is_some() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
            stored = v.send(batch.clone()).await.stored_t;
        }
        assert!(stored.is_some(), "the store holds the session's state");
        // a write the last batches began ends before the reset: only the reset's own
        // write can then store the state after it
        tokio::time::sleep(Duration::from_secs(1)).await;
        let id = v.opened().session_id.clone();
        match how {
            Dropping::RestReset => {
                let url = format!("{}/v1/sessions/{id}/reset", a.http);
                let status = tokio::task::spawn_blocking(move || {
                    ureq::post(&url).send_empty().map(|r| r.status().as_u16())
                })
                .await
                .expect("the request's task")
                .expect("reset");
                assert_eq!(status, 200);
            }
            Dropping::GrpcReset => {
                let mut client = LocalizationClient::connect(a.grpc.clone())
                    .await
                    .expect("connect");
                let info = client
                    .reset_session(pb::SessionRef { session_id: id })
                    .await
                    .expect("reset")
                    .into_inner();
                assert_eq!(info.acknowledged_t, None, "a reset session has nothing");
            }
            Dropping::FreshOpen => {
                let again = Vehicle::open(
                    &a.grpc,
                    pb::OpenSession {
                        fresh: true,
                        ..open(&drive, "car-1")
                    },
                )
                .await;
                assert_eq!(again.opened().acknowledged_t, None, "a new session");
            }
        }
        // no batch since: only the reset or the open can have written the store
        a.child.kill().expect("SIGKILL");
        a.child.wait().expect("killed");
        let v = Vehicle::open(&b.grpc, open(&drive, "car-1")).await;
        let text = metrics_text(&b.http);
        assert_eq!(
            metric(&text, "driftless_store_loads_total{outcome=\"loaded\"}"),
            1.0,
            "loaded from the store: {text}"
        );
        assert_eq!(
            v.opened().acknowledged_t,
            None,
            "the state the vehicle dropped to, not the one it dropped ({how:?})"
        );
    });
}

#[test]
fn sigterm_stores_each_streams_last_state_before_ending_it_and_a_close_forgets_it() {
    let (_store, _keys, mut a, b) = two_replicas();
    let drive = drive();
    let all = batches(&drive, 56.0);
    let pid = a.child.id().to_string();
    rt().block_on(async {
        let mut v = Vehicle::open(&a.grpc, open(&drive, "car-2")).await;
        let mut last = 0.0;
        for (t, batch) in &all {
            v.send(batch.clone()).await;
            last = *t;
        }
        assert!(
            Command::new("kill")
                .args(["-TERM", &pid])
                .status()
                .expect("kill")
                .success()
        );
        let e = loop {
            match v.0.answers.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => panic!("ended without a status"),
                Err(e) => break e,
            }
        };
        assert_eq!(e.code(), tonic::Code::Unavailable);
        // the final state, not the last periodic write: nothing to resend
        let v = Vehicle::open(&b.grpc, open(&drive, "car-2")).await;
        assert_eq!(v.opened().acknowledged_t, Some(last));
        close(&b.grpc, &v.opened().session_id).await;
        drop(v);
        let again = Vehicle::open(&b.grpc, open(&drive, "car-2")).await;
        assert_eq!(
            again.opened().acknowledged_t,
            None,
            "a closed session is forgotten"
        );
    });
    assert!(
        a.child.wait().expect("exit").success(),
        "a clean exit after the drain"
    );
}

#[test]
fn what_a_vehicle_learned_on_one_replica_is_read_and_used_on_another() {
    let (_store, _keys, a, b) = two_replicas();
    let drive = drive();
    // the whole drive with GNSS, with the kinematic source
    let all = batches(&drive, f64::INFINITY);
    let kinematic = || {
        open_message(&OpenSpec {
            output_rate_hz: 10.0,
            ..open_spec(&drive.meta, "car-3", "kinematic")
        })
    };
    rt().block_on(async {
        let mut v = Vehicle::open(&a.grpc, kinematic()).await;
        for (_, batch) in &all {
            v.send(batch.clone()).await;
        }
        let mut on_a = LocalizationClient::connect(a.grpc.clone())
            .await
            .expect("connect");
        let learned = on_a
            .get_vehicle_calibration(pb::VehicleRef {
                vehicle_id: "car-3".into(),
            })
            .await
            .expect("learned")
            .into_inner();
        on_a.close_session(pb::SessionRef {
            session_id: v.opened().session_id.clone(),
        })
        .await
        .expect("closed");
        // the other replica never saw the vehicle, and reads what it learned
        let mut on_b = LocalizationClient::connect(b.grpc.clone())
            .await
            .expect("connect");
        let read = on_b
            .get_vehicle_calibration(pb::VehicleRef {
                vehicle_id: "car-3".into(),
            })
            .await
            .expect("from the store")
            .into_inner();
        assert_eq!(read, learned);
        // and its next session there starts calibrated
        let mut next = Vehicle::open(&b.grpc, kinematic()).await;
        assert_eq!(
            next.opened().acknowledged_t,
            None,
            "a new session, not the old one"
        );
        let mut first = None;
        for (_, batch) in &all {
            if let Some(pose) = next.send(batch.clone()).await.poses.first() {
                first = Some(pose.clone());
                break;
            }
        }
        let status = first
            .and_then(|p| p.status)
            .expect("a pose with its status");
        assert!(status.calibrated, "{status:?}");
    });
}

#[test]
fn writes_sent_together_succeed_or_fail_each_on_its_own() {
    use driftless::server::store::Put;
    use driftless::session::{LogMarks, StoredWrite};
    use redis::AsyncCommands;

    let store = redis();
    rt().block_on(async {
        let s = connected(&store).await;
        let mut con = raw(&store).await;
        // car-b's gyro log is not a string: appending to it fails
        let () = con
            .hset("driftless:{car-b}:log:gyro", "x", 1)
            .await
            .expect("hset");
        let write = |head: &[u8]| StoredWrite {
            head: head.to_vec(),
            logs: [vec![1, 2, 3], Vec::new(), Vec::new()],
            append: true,
            appends_to: [0; 3],
            marks: LogMarks::default(),
        };
        let (a, b, c) = (write(b"head a"), write(b"head b"), write(b"head c"));
        let outcomes = s
            .put_snapshots(&[
                ("car-a", "s-a", &a),
                ("car-b", "s-b", &b),
                ("car-c", "s-c", &c),
            ])
            .await
            .expect("the round trip");
        assert!(matches!(outcomes[0], Ok(Put::Stored)), "{:?}", outcomes[0]);
        let e = outcomes[1].as_ref().expect_err("car-b's append fails");
        assert!(e.to_string().contains("WRONGTYPE"), "{e}");
        assert!(matches!(outcomes[2], Ok(Put::Stored)), "{:?}", outcomes[2]);
        for (vehicle, head) in [("car-a", &b"head a"[..]), ("car-c", b"head c")] {
            let got: Vec<u8> = con
                .get(format!("driftless:{{{vehicle}}}:snapshot"))
                .await
                .expect("get");
            assert_eq!(got, head, "{vehicle}'s head");
            let log: Vec<u8> = con
                .get(format!("driftless:{{{vehicle}}}:log:gyro"))
                .await
                .expect("get");
            assert_eq!(log, [1, 2, 3], "{vehicle}'s log appended to");
        }
        let loaded = s.snapshot("car-c").await.expect("read").expect("stored");
        assert_eq!(loaded.head, b"head c");
        // a batch that cannot reach the store fails as a whole
        drop(store);
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert!(s.put_snapshots(&[("car-a", "s-a", &a)]).await.is_err());
    });
}

#[test]
fn an_append_to_logs_not_where_the_session_left_them_writes_nothing() {
    use driftless::server::store::Put;
    use driftless::session::{LogMarks, StoredWrite};
    use redis::AsyncCommands;

    let store = redis();
    rt().block_on(async {
        let s = connected(&store).await;
        let mut con = raw(&store).await;
        let write = |head: &[u8], gyro: &[u8], appends_to: Option<[usize; 3]>| StoredWrite {
            head: head.to_vec(),
            logs: [gyro.to_vec(), vec![9], Vec::new()],
            append: appends_to.is_some(),
            appends_to: appends_to.unwrap_or_default(),
            marks: LogMarks::default(),
        };
        let put = async |w: &StoredWrite| {
            let mut out = s
                .put_snapshots(&[("car-1", "s-1", w)])
                .await
                .expect("the round trip");
            out.pop().expect("one outcome").expect("written or refused")
        };
        let held = async || {
            let got = s.snapshot("car-1").await.expect("read").expect("stored");
            (got.head, got.logs[0].clone(), got.logs[1].clone())
        };
        assert_eq!(put(&write(b"h1", &[1, 2, 3], None)).await, Put::Stored);
        assert_eq!(put(&write(b"h2", &[4], Some([3, 1, 0]))).await, Put::Stored);
        assert_eq!(held().await, (b"h2".to_vec(), vec![1, 2, 3, 4], vec![9, 9]));
        // an append after the logs as they were before h2: as if h2's answer had been
        // lost and the writer had guessed wrong that it did not arrive
        assert_eq!(
            put(&write(b"h3", &[5], Some([3, 1, 0]))).await,
            Put::Diverged
        );
        assert_eq!(
            held().await,
            (b"h2".to_vec(), vec![1, 2, 3, 4], vec![9, 9]),
            "nothing written"
        );
        // the lengths the store holds: appended
        assert_eq!(put(&write(b"h3", &[5], Some([4, 2, 0]))).await, Put::Stored);
        assert_eq!(
            held().await,
            (b"h3".to_vec(), vec![1, 2, 3, 4, 5], vec![9, 9, 9])
        );
        // a log that went (evicted) is not appended to as if it were whole
        let () = con.del("driftless:{car-1}:log:onboard").await.expect("del");
        assert_eq!(
            put(&write(b"h4", &[6], Some([5, 3, 0]))).await,
            Put::Diverged
        );
        // a replacement checks nothing
        assert_eq!(put(&write(b"h4", &[6], None)).await, Put::Stored);
        assert_eq!(held().await, (b"h4".to_vec(), vec![6], vec![9]));
    });
}

#[test]
fn only_the_session_that_owns_a_vehicle_writes_or_forgets_its_keys() {
    use driftless::server::store::Put;
    use driftless::session::{LogMarks, StoredWrite};

    let store = redis();
    rt().block_on(async {
        let s = connected(&store).await;
        let write = |head: &[u8], append: bool| StoredWrite {
            head: head.to_vec(),
            logs: [vec![7; 4], Vec::new(), vec![1]],
            append,
            appends_to: [0; 3],
            marks: LogMarks::default(),
        };
        let (old, new) = (write(b"old", true), write(b"new", false));
        let put = async |session: &str, w: &StoredWrite| {
            let mut out = s
                .put_snapshots(&[("car-1", session, w)])
                .await
                .expect("the round trip");
            out.pop().expect("one outcome").expect("written or refused")
        };
        // no one owns a vehicle never written: its first write claims it
        assert_eq!(put("s-old", &old).await, Put::Stored);
        assert_eq!(
            s.owner("car-1").await.expect("owner").as_deref(),
            Some("s-old")
        );
        // a newer open of the vehicle claims it: the older session neither writes ...
        s.claim("car-1", "s-new").await.expect("claim");
        assert_eq!(put("s-old", &old).await, Put::Moved);
        let held = s.snapshot("car-1").await.expect("read").expect("stored");
        assert_eq!(
            held.head, b"old",
            "the head as the old session last stored it"
        );
        assert_eq!(held.logs[0], [7; 4], "not appended to again");
        // ... nor forgets
        assert_eq!(
            s.remove_snapshot("car-1", "s-old").await.expect("forget"),
            Put::Moved
        );
        assert!(s.snapshot("car-1").await.expect("read").is_some(), "kept");
        // the owner writes (anew) and forgets
        assert_eq!(put("s-new", &new).await, Put::Stored);
        let held = s.snapshot("car-1").await.expect("read").expect("stored");
        assert_eq!(
            (held.head.as_slice(), held.logs[0].as_slice()),
            (&b"new"[..], &[7u8; 4][..])
        );
        assert_eq!(
            s.remove_snapshot("car-1", "s-new").await.expect("forget"),
            Put::Stored
        );
        assert!(
            s.snapshot("car-1").await.expect("read").is_none(),
            "forgotten"
        );
        // the owner is left a closed mark: a write of the closed session still under way,
        // or of an older one on another replica, does not put the state back
        assert_eq!(
            s.owner("car-1").await.expect("owner").as_deref(),
            Some("closed:s-new")
        );
        for late in ["s-new", "s-old"] {
            assert_eq!(put(late, &new).await, Put::Moved, "{late}");
        }
        assert!(s.snapshot("car-1").await.expect("read").is_none());
        // the vehicle's next open claims it over the mark
        s.claim("car-1", "s-next").await.expect("claim");
        assert_eq!(put("s-next", &new).await, Put::Stored);
        assert!(s.snapshot("car-1").await.expect("read").is_some());
    });
}

/// The vehicle streams the first half of `all` to replica `a`, which stores it; then it
/// opens again on `b` (its stream to `a` left open), which loads a's last write, goes on
/// and stores its own. The stream to `a`, the one to `b`, the index of a's last batch,
/// and the newest sample time b stored.
async fn moved_on(
    a: &Server,
    b: &Server,
    drive: &Drive,
    all: &[(f64, pb::SampleBatch)],
) -> (Vehicle, Vehicle, usize, f64) {
    let mut old = Vehicle::open(&a.grpc, open(drive, "car-1")).await;
    let half = all.len() / 2;
    for (_, batch) in &all[..half] {
        old.send(batch.clone()).await;
    }
    // a write is due after snapshot_every_s, and runs in the background
    tokio::time::sleep(Duration::from_millis(600)).await;
    old.send(all[half].1.clone()).await;
    tokio::time::sleep(Duration::from_millis(300)).await;

    let mut new = Vehicle::open(&b.grpc, open(drive, "car-1")).await;
    let ack = new.opened().acknowledged_t.expect("loaded from the store");
    assert_eq!(ack, all[half].0, "a's last write");
    let first = all.partition_point(|(t, _)| *t <= ack);
    for (_, batch) in &all[first..first + 10] {
        new.send(after(batch, ack)).await;
    }
    tokio::time::sleep(Duration::from_millis(600)).await;
    new.send(all[first + 10].1.clone()).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let stored = new
        .send(all[first + 11].1.clone())
        .await
        .stored_t
        .expect("b stores its session");
    assert_eq!(stored, all[first + 10].0);
    (old, new, half, stored)
}

/// `batch` on a moved session's stream ends it `UNAVAILABLE`, saying it moved.
async fn told_it_moved(v: &mut Vehicle, batch: pb::SampleBatch) {
    v.0.tx
        .send(pb::ClientMessage {
            message: Some(pb::client_message::Message::Samples(batch)),
        })
        .await
        .expect("send");
    let e = v.0.answers.message().await.expect_err("the stream ends");
    assert_eq!(e.code(), tonic::Code::Unavailable, "{e:?}");
    assert!(e.message().contains("moved"), "{e:?}");
}

/// A vehicle that opens again on another replica while its connection to the first
/// stays open (it left without a close): the first replica's session, given one more
/// batch, has its write refused, is closed there and ends its stream `UNAVAILABLE`; the
/// store holds the newer session's state whole, and a third open continues from it.
#[test]
fn an_older_session_of_a_vehicle_opened_again_elsewhere_writes_nothing_and_ends() {
    let (_store, _keys, a, mut b) = two_replicas();
    let drive = drive();
    let all = batches(&drive, 62.0);
    rt().block_on(async {
        let (mut old, _new, half, new_stored) = moved_on(&a, &b, &drive, &all).await;

        // the old connection sends again: its session takes the batch, but not the store
        old.send(all[half + 1].1.clone()).await;
        tokio::time::sleep(Duration::from_millis(400)).await;
        let text = metrics_text(&a.http);
        assert_eq!(
            metric(&text, "driftless_store_writes_total{outcome=\"moved\"}"),
            1.0,
            "{text}"
        );
        // and its next batch ends the stream: the vehicle is told to open again
        told_it_moved(&mut old, all[half + 2].1.clone()).await;
        // a REST batch to the moved session is told the same (409)
        let mut r = common::answering_agent()
            .post(&format!(
                "{}/v1/sessions/{}/samples",
                a.http,
                old.opened().session_id
            ))
            .header("content-type", "application/json")
            .send(r#"{"imu": []}"#)
            .expect("push");
        let body = r.body_mut().read_to_string().unwrap_or_default();
        assert_eq!(r.status().as_u16(), 409, "{body}");
        assert!(body.contains("moved"), "{body}");

        // what the store holds is b's whole: with b gone, a continues from it
        b.child.kill().expect("SIGKILL");
        b.child.wait().expect("killed");
        let again = Vehicle::open(&a.grpc, open(&drive, "car-1")).await;
        assert_eq!(
            again.opened().acknowledged_t,
            Some(new_stored),
            "b's last write"
        );
    });
}

/// A close of a vehicle's older session, while a newer one on another replica owns the
/// vehicle, forgets nothing of the store's and writes no calibration over the newer
/// session's; the newer one's close does both.
#[test]
fn a_close_of_an_older_session_leaves_the_newer_sessions_snapshot_and_calibration() {
    use redis::AsyncCommands;

    let (store, _keys, a, b) = two_replicas();
    let drive = drive();
    // the whole drive with GNSS: the session learns a calibration of the vehicle
    let all = batches(&drive, f64::INFINITY);
    rt().block_on(async {
        let mut con = raw(&store).await;
        let mut old = Vehicle::open(&a.grpc, open(&drive, "car-1")).await;
        for (_, batch) in &all {
            old.send(batch.clone()).await;
        }
        tokio::time::sleep(Duration::from_millis(600)).await;
        old.send(all[all.len() - 1].1.clone()).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        let new = Vehicle::open(&b.grpc, open(&drive, "car-1")).await;
        assert!(
            new.opened().acknowledged_t.is_some(),
            "loaded from the store"
        );

        let has = async |con: &mut redis::aio::MultiplexedConnection, key: &str| -> bool {
            con.exists(format!("driftless:{{car-1}}:{key}"))
                .await
                .expect("exists")
        };
        close(&a.grpc, &old.opened().session_id).await;
        assert!(
            has(&mut con, "snapshot").await,
            "the newer session's snapshot stays"
        );
        assert!(
            !has(&mut con, "calibration").await,
            "no calibration of the older one"
        );
        close(&b.grpc, &new.opened().session_id).await;
        assert!(
            !has(&mut con, "snapshot").await,
            "forgotten by its owner's close"
        );
        assert!(has(&mut con, "calibration").await, "its calibration kept");
    });
}

/// A vehicle back on a replica that still holds its older session (it went on on
/// another replica, which then died, within the idle timeout: a scale-out and back)
/// continues from the store's newer state; the older session is not resumed.
#[test]
fn a_vehicle_back_on_a_replica_that_still_holds_its_older_session_continues_from_the_store() {
    let (_store, _keys, a, mut b) = two_replicas();
    let drive = drive();
    let all = batches(&drive, 62.0);
    rt().block_on(async {
        let (mut old, _new, half, new_stored) = moved_on(&a, &b, &drive, &all).await;
        b.child.kill().expect("SIGKILL");
        b.child.wait().expect("killed");

        // a still holds the older session, which never wrote after the move
        let again = Vehicle::open(&a.grpc, open(&drive, "car-1")).await;
        assert!(!again.opened().resumed, "the older session is not resumed");
        assert_ne!(again.opened().session_id, old.opened().session_id);
        assert_eq!(
            again.opened().acknowledged_t,
            Some(new_stored),
            "b's last write"
        );
        // and the older session's stream is told it moved
        told_it_moved(&mut old, all[half + 1].1.clone()).await;
    });
}

#[test]
fn a_vehicle_that_aligns_before_its_first_fix_continues_to_the_bit_on_another_replica() {
    use redis::AsyncCommands;

    let (store, _keys, mut a, b) = two_replicas();
    let reference_server = start(&[]);
    let drive = drive();
    // no GNSS before 70 s: the car moves off at 48.2 s in a garage, its filter journals
    // in a frame of its own until the first course
    let all = batches_of(
        &drive,
        80.0,
        |s| !matches!(s, Sample::Gnss(g) if g.t < 70.0),
    );
    rt().block_on(async {
        let reference = uninterrupted(&reference_server.grpc, &drive, &all).await;
        let mut v = Vehicle::open(&a.grpc, open(&drive, "car-g")).await;
        let kill_at = all.partition_point(|(t, _)| *t < 62.0);
        let mut stored = None;
        for (_, batch) in &all[..kill_at] {
            let p = v.send(batch.clone()).await;
            stored = p.stored_t.or(stored);
        }
        // a write is due after snapshot_every_s: this batch's, then the answers after
        tokio::time::sleep(Duration::from_millis(1100)).await;
        let p = v.send(all[kill_at].1.clone()).await;
        assert!(p.aligning_since_s.is_some(), "aligning when killed");
        tokio::time::sleep(Duration::from_millis(500)).await;
        for (_, batch) in &all[kill_at + 1..kill_at + 4] {
            stored = v.send(batch.clone()).await.stored_t.or(stored);
        }
        let stored = stored.expect("the store holds the session");
        assert_eq!(stored, all[kill_at].0, "the write after the pause");
        let mut con = raw(&store).await;
        let journal: usize = con
            .strlen("driftless:{car-g}:log:journal")
            .await
            .expect("strlen");
        // about 14 kB a second of journal since the move-off
        assert!(journal > 50_000, "a journal log of {journal} bytes");
        a.child.kill().expect("SIGKILL");
        a.child.wait().expect("killed");

        let mut v = Vehicle::open(&b.grpc, open(&drive, "car-g")).await;
        let ack = v.opened().acknowledged_t.expect("loaded from the store");
        assert_eq!(ack, stored, "the stored state");
        let first = all.partition_point(|(t, _)| *t <= ack);
        let mut track = Track::new();
        let mut aligning = false;
        for (_, batch) in &all[first..] {
            let p = v.send(after(batch, ack)).await;
            aligning |= p.aligning_since_s.is_some();
            track.extend(positions(&p));
        }
        assert!(aligning, "still aligning on the other replica");
        // the journal told again at the first course there: every pose the same bits
        same_track(&track, &reference);
        assert!(
            track.first().is_some_and(|(t, _)| (70.0..73.0).contains(t)),
            "poses from the first course: {:?}",
            track.first()
        );
    });
}
