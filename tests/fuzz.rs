//! Mutation fuzzing of what a client reaches: protobuf messages into domain types and
//! through the session manager, and REST bodies through the router. Seeds are real
//! messages of a fixture drive (an open, 100 ms batches of a running filter); each
//! execution mutates one (bit flips, random bytes, inserted and deleted bytes, a
//! float's eight bytes set to NaN, infinities or 1e300, truncation) and feeds it on.
//! The properties: nothing panics; a refused batch leaves the session as it was; an
//! accepted one leaves its covariance finite. `DRIFTLESS_FUZZ_EXECS` sets the
//! executions per test (the suite's default is short; `docs/service.md` has the long
//! command and its figures).

use std::path::Path;
use std::sync::Arc;

use prost::Message;

use driftless::drive::Drive;
use driftless::sensors::Sample;
use driftless::server::proto as pb;
use driftless::server::{open_from_wire, samples_from_wire, wire_batch};
use driftless::session::{ManagerLimits, OpenSpec, SessionManager, SnapshotKeys};
use driftless::velocity::registry::{LearnedOptions, SourceRegistry};

/// xorshift64*: a seeded, dependency-free stream of mutations.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Rng {
        Rng(seed.max(1))
    }

    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// One mutation of `bytes`.
fn mutate(bytes: &mut Vec<u8>, rng: &mut Rng) {
    const EDGES: [f64; 8] = [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        1e300,
        -1e300,
        1e-300,
        -0.0,
        1.7e9,
    ];
    if bytes.is_empty() {
        bytes.push(rng.next() as u8);
        return;
    }
    let at = rng.below(bytes.len());
    match rng.below(7) {
        0 => bytes[at] ^= 1 << rng.below(8),
        1 => bytes[at] = rng.next() as u8,
        2 => bytes.insert(at, rng.next() as u8),
        3 => {
            bytes.remove(at);
        }
        4 | 5 if bytes.len() >= 8 => {
            let at = rng.below(bytes.len() - 7);
            let v = EDGES[rng.below(EDGES.len())];
            bytes[at..at + 8].copy_from_slice(&v.to_le_bytes());
        }
        _ => bytes.truncate(at),
    }
}

/// Executions per fuzz test.
fn execs(default: usize) -> usize {
    std::env::var("DRIFTLESS_FUZZ_EXECS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn drive() -> Drive {
    Drive::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives/sim-s21-000"))
        .unwrap_or_else(|e| panic!("fixture drive: {e}"))
}

/// The drive's samples in 100 ms batches, from `from` to `to` seconds.
fn batches(d: &Drive, from: f64, to: f64) -> Vec<pb::SampleBatch> {
    let samples: Vec<Sample> = d.samples();
    let mut out = Vec::new();
    let mut t = from;
    while t < to {
        let chunk: Vec<Sample> = samples
            .iter()
            .filter(|s| s.t() > t && s.t() <= t + 0.1)
            .copied()
            .collect();
        out.push(wire_batch(&chunk));
        t += 0.1;
    }
    out
}

fn open_spec(d: &Drive, vehicle: &str) -> OpenSpec {
    driftless::eval::open_spec(&d.meta, vehicle, "kinematic")
}

fn manager() -> SessionManager {
    let registry = SourceRegistry::new(LearnedOptions {
        models: Path::new(env!("CARGO_MANIFEST_DIR")).join("models"),
        ..Default::default()
    });
    SessionManager::new(
        registry,
        ManagerLimits::default(),
        "kinematic",
        SnapshotKeys::random().unwrap_or_else(|e| panic!("{e}")),
    )
}

/// A snapshot's bytes without its rejection counters and MAC, to compare states.
fn state(m: &SessionManager, id: &str) -> serde_json::Value {
    let bytes = m
        .with(id, |s| s.snapshot())
        .unwrap_or_else(|e| panic!("{e}"));
    let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("{e}"));
    v["mac"] = serde_json::Value::Null;
    v["body"]["rejected"] = serde_json::Value::Null;
    v
}

#[test]
fn mutated_client_messages_never_panic_and_a_refused_batch_changes_nothing() {
    let d = drive();
    let m = manager();
    // a running filter: 50 s of the drive, then its snapshot, which every execution
    // starts from
    let warm = m
        .open(open_spec(&d, "warm"))
        .unwrap_or_else(|e| panic!("{e}"));
    for b in batches(&d, -0.1, 50.0) {
        let s = samples_from_wire(&b).unwrap_or_else(|e| panic!("{e}"));
        m.push(&warm.session_id, s)
            .unwrap_or_else(|e| panic!("{e}"));
    }
    let snapshot = m
        .with(&warm.session_id, |s| s.snapshot())
        .unwrap_or_else(|e| panic!("{e}"));
    m.close(&warm.session_id).unwrap_or_else(|e| panic!("{e}"));
    let seeds: Vec<Vec<u8>> = batches(&d, 50.0, 60.0)
        .iter()
        .map(Message::encode_to_vec)
        .collect();
    let open_seed = driftless::server::open_message(&open_spec(&d, "warm")).encode_to_vec();
    let mut rng = Rng::new(0x5eed);
    let (mut opened, mut accepted, mut refused) = (0, 0, 0);
    for _ in 0..execs(300) {
        let mut open = open_seed.clone();
        if rng.below(4) == 0 {
            mutate(&mut open, &mut rng);
        }
        let Ok(mut o) = pb::OpenSession::decode(open.as_slice()) else {
            continue;
        };
        if o.vehicle_id == "warm" {
            o.snapshot = snapshot.clone();
        }
        let Ok(spec) = open_from_wire(&o) else {
            continue;
        };
        let Ok(info) = m.open(spec) else {
            continue;
        };
        opened += 1;
        let start = rng.below(seeds.len());
        for k in 0..4 {
            let mut bytes = seeds[(start + k) % seeds.len()].clone();
            for _ in 0..=rng.below(3) {
                mutate(&mut bytes, &mut rng);
            }
            let Ok(b) = pb::SampleBatch::decode(bytes.as_slice()) else {
                continue;
            };
            let Ok(samples) = samples_from_wire(&b) else {
                continue;
            };
            let before = state(&m, &info.session_id);
            match m.push(&info.session_id, samples) {
                Ok(_) => {
                    accepted += 1;
                    let cov = m
                        .with(&info.session_id, |s| s.covariance15())
                        .unwrap_or_else(|e| panic!("{e}"));
                    assert!(
                        cov.iter().flatten().all(|v| v.is_finite()),
                        "an accepted batch left the covariance non-finite"
                    );
                }
                Err(_) => {
                    refused += 1;
                    assert_eq!(
                        before,
                        state(&m, &info.session_id),
                        "a refused batch changed it"
                    );
                }
            }
        }
        let _ = m.close(&info.session_id);
    }
    assert!(
        opened > 0 && accepted > 0 && refused > 0,
        "{opened} {accepted} {refused}"
    );
}

#[test]
fn mutated_rest_bodies_never_panic_the_router() {
    use axum::body::Body;
    use axum::http::Request;
    use tower::ServiceExt;

    let d = drive();
    let m = Arc::new(manager());
    let app = driftless::server::rest_router(
        driftless::server::Rest {
            manager: m.clone(),
            guard: Arc::new(driftless::server::Guard::new(
                None,
                driftless::server::IdentityLimits {
                    requests_per_s: 0,
                    burst: 0,
                    max_sessions: usize::MAX,
                },
            )),
            metrics: None,
            live: driftless::server::Live::new(m.clone(), tokio::sync::watch::channel(false).1),
            persist: driftless::server::Persist::new(
                m.clone(),
                None,
                std::time::Duration::from_secs(1),
            ),
            ready: Arc::new(std::sync::atomic::AtomicBool::new(true)),
        },
        driftless::server::BodyLimits {
            max_bytes: 1 << 20,
            timeout: std::time::Duration::from_secs(30),
        },
        true,
    );
    // with timers, as the server's: a body's read has a deadline
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .unwrap_or_else(|e| panic!("{e}"));
    let info = m
        .open(open_spec(&d, "rest-fuzz"))
        .unwrap_or_else(|e| panic!("{e}"));
    let open_seed = br#"{"vehicle_id": "r", "velocity_source": "kinematic", "imu": {"position_m": [0.1, 0, 0.2], "rpy_rad": [0, 0, 0]}, "gnss_antenna": {"position_m": [0, 0, 1]}, "vehicle": {"wheelbase_m": 2.8, "cog_to_front_axle_m": 1.3, "steering_ratio": 15.5}, "origin": {"lat_deg": 48.1, "lon_deg": 11.5, "alt_m": 500}}"#.to_vec();
    let batch_seed = br#"{"imu": [{"t": 1.0, "accel": [0, 0, 9.81], "gyro": [0, 0, 0]}], "onboard": [{"t": 1.0, "speedometer": 0, "steering_wheel_angle": 0, "yaw_rate": 0, "lateral_acceleration": 0, "brake_pressure": 0, "wheel_speed_fl": 0, "wheel_speed_fr": 0, "wheel_speed_rl": 0, "wheel_speed_rr": 0}], "gnss": [{"t": 1.0, "position": [0, 0, 0], "sigma": [0.1, 0.1, 0.2]}]}"#.to_vec();
    let mut rng = Rng::new(0xbeef);
    for _ in 0..execs(300) {
        let (path, mut body) = if rng.below(2) == 0 {
            ("/v1/sessions".to_string(), open_seed.clone())
        } else {
            (
                format!("/v1/sessions/{}/samples", info.session_id),
                batch_seed.clone(),
            )
        };
        for _ in 0..=rng.below(3) {
            mutate(&mut body, &mut rng);
        }
        let req = Request::post(path)
            .header("content-type", "application/json")
            .body(Body::from(body))
            .unwrap_or_else(|e| panic!("{e}"));
        let res = rt
            .block_on(app.clone().oneshot(req))
            .unwrap_or_else(|e| match e {});
        assert!(
            !res.status().is_server_error() || res.status().as_u16() == 503,
            "{}",
            res.status()
        );
        // what a mutated open created does not pile up
        for s in m.list() {
            if s.session_id != info.session_id {
                let _ = m.close(&s.session_id);
            }
        }
    }
}

/// The coverage-guided targets' seeds and the corpus their runs kept (`fuzz/seeds`,
/// `fuzz/corpus`, `fuzz/README.md`), replayed through the targets: the suite's short run
/// of them, which keeps every finding that was fixed.
#[test]
fn the_coverage_guided_targets_inputs_replay_without_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut ran = 0;
    for (target, run) in [
        ("grpc", driftless::server::fuzz::grpc as fn(&[u8])),
        ("rest", driftless::server::fuzz::rest),
        ("snapshot", driftless::server::fuzz::snapshot),
    ] {
        let mut here = 0;
        for dir in ["seeds", "corpus"] {
            let Ok(entries) = std::fs::read_dir(root.join(dir).join(target)) else {
                continue;
            };
            for e in entries.flatten() {
                let bytes = std::fs::read(e.path()).unwrap_or_else(|err| panic!("{err}"));
                run(&bytes);
                here += 1;
            }
        }
        assert!(here > 0, "no inputs for the {target} target");
        ran += here;
    }
    // the committed seeds are the ones the library makes
    let made = driftless::server::fuzz::seeds();
    for (target, name, bytes) in &made {
        let path = root.join("seeds").join(target).join(name);
        let committed = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(
            committed == *bytes || *target == "snapshot",
            "{} is stale: cargo run --bin write-seeds in fuzz/",
            path.display()
        );
    }
    assert!(ran >= made.len());
}
