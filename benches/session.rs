//! What a batch costs a session, and the share of it that the rollback mark takes
//! (`session/rollback.rs`: every batch is marked so that one that would leave the filter
//! non-finite can be undone). A fixture drive is fed to 60 s (the filter running with
//! the default learned model), then side by side: the mark alone, and a 100 ms batch
//! applied and rewound (mark, apply, rewind: the steady-state work of a pushed batch).
//! Then what a session store costs per write and per failover: a session's snapshot
//! taken (encoded and signed), a store's write a second after the last (the head and a
//! second of appended history, `session/stored.rs`) and a session opened from it. Then what an open live view
//! costs the server each second: the fleet table of 1000 running sessions built and
//! written as JSON.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};

use driftless::drive::Drive;
use driftless::eval::open_spec;
use driftless::sensors::{Sample, in_order};
use driftless::session::{Feed, FeedLimits, ManagerLimits, Session, SessionManager, SnapshotKeys};
use driftless::velocity::registry::{LearnedOptions, SourceRegistry};

fn bench(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let drive = Drive::load(&root.join("tests/data/drives/sim-s21-000")).expect("fixture drive");
    let registry = SourceRegistry::new(LearnedOptions {
        models: root.join("models"),
        ..Default::default()
    });
    let mut samples = drive.samples();
    in_order(&mut samples);
    let (before, rest): (Vec<Sample>, Vec<Sample>) =
        samples.into_iter().partition(|s| s.t() < 60.0);
    let batch: Vec<Sample> = rest.into_iter().filter(|s| s.t() < 60.1).collect();
    let limits = FeedLimits::default();
    let mut g = c.benchmark_group("session");
    for source in ["kinematic", "evc-mamba"] {
        let spec = open_spec(&drive.meta, "bench", source);
        let made = registry.make(source, &spec.geometry).expect("source");
        let mut session = Session::new(spec.config(), made);
        let mut feed = Feed::default();
        feed.take(&mut session, before.clone(), &limits);
        assert!(session.filter().is_some(), "the filter runs at 60 s");
        g.bench_function(format!("{source}: rollback mark"), |b| {
            b.iter(|| black_box(session.mark()))
        });
        g.bench_function(format!("{source}: 100 ms batch, marked and rewound"), |b| {
            b.iter(|| {
                let (mark, f) = (session.mark(), feed.clone());
                black_box(feed.take(&mut session, batch.iter().copied(), &limits));
                session.rewind(mark);
                feed = f;
            })
        });
    }
    g.finish();

    let mut g = c.benchmark_group("snapshot");
    let manager = SessionManager::new(
        registry,
        ManagerLimits::default(),
        "evc-mamba",
        SnapshotKeys::random().expect("a key"),
    );
    let spec = open_spec(&drive.meta, "bench", "evc-mamba");
    let id = manager.open(spec.clone()).expect("open").session_id;
    for chunk in before.chunks(1000) {
        manager
            .push(&id, chunk.iter().copied().enumerate().collect())
            .expect("a good batch");
    }
    let bytes = manager.with(&id, |m| m.snapshot()).expect("live");
    println!(
        "snapshot of the evc-mamba session at 60 s: {} bytes",
        bytes.len()
    );
    g.bench_function("evc-mamba: take", |b| {
        b.iter(|| black_box(manager.with(&id, |m| m.snapshot()).expect("live")))
    });
    // a session store's write a second after the last: the head, and a second of the
    // delay's history appended to its logs
    let previous = manager
        .with(&id, |m| m.take_snapshot().encode_stored(None))
        .expect("live")
        .marks;
    let mut second = drive.samples();
    in_order(&mut second);
    second.retain(|s| (60.0..61.0).contains(&s.t()));
    manager
        .push(&id, second.into_iter().enumerate().collect())
        .expect("a good batch");
    let w = manager
        .with(&id, |m| m.take_snapshot().encode_stored(Some(&previous)))
        .expect("live");
    assert!(w.append, "a second later, the logs are appended to");
    println!("a store's write a second later: {} bytes", w.bytes());
    g.bench_function("evc-mamba: a store's write a second later", |b| {
        b.iter(|| {
            let taken = manager.with(&id, |m| m.take_snapshot()).expect("live");
            black_box(taken.encode_stored(Some(&previous)))
        })
    });
    g.bench_function("evc-mamba: open from it", |b| {
        b.iter(|| {
            let mut spec = spec.clone();
            spec.vehicle_id = "bench".into();
            spec.snapshot = bytes.clone();
            spec.fresh = true;
            black_box(manager.open(spec).expect("restored"))
        })
    });
    g.finish();

    // 1000 running sessions (source `none`, fed to 53 s: the filter runs, each has a glance
    // and a trace)
    let mut g = c.benchmark_group("live");
    let manager = SessionManager::new(
        SourceRegistry::new(LearnedOptions::default()),
        ManagerLimits::default(),
        "none",
        SnapshotKeys::random().expect("a key"),
    );
    let start: Vec<Sample> = before.iter().copied().filter(|s| s.t() < 53.0).collect();
    for k in 0..1000 {
        let id = manager
            .open(open_spec(&drive.meta, &format!("car-{k:04}"), "none"))
            .expect("open")
            .session_id;
        for chunk in start.chunks(2000) {
            manager
                .push(&id, chunk.iter().copied().enumerate().collect())
                .expect("a good batch");
        }
    }
    let event = driftless::server::live::fleet_event(&manager);
    let text = String::from_utf8_lossy(&event);
    let data: serde_json::Value = text
        .lines()
        .find_map(|l| l.strip_prefix("data: "))
        .and_then(|d| serde_json::from_str(d).ok())
        .expect("one data line of JSON");
    let sigmas = data["columns"]["sigma_h"].as_array().expect("sigma_h");
    assert!(
        sigmas.len() == 1000 && sigmas.iter().all(|s| s.is_number()),
        "every session has a pose"
    );
    println!(
        "fleet table of 1000 sessions: {} bytes of event",
        text.len()
    );
    g.bench_function(
        "fleet table of 1000 sessions, built and as its event",
        |b| b.iter(|| black_box(driftless::server::live::fleet_event(&manager))),
    );
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
