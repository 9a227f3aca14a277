//! Entry points of the coverage-guided fuzz targets (`fuzz/`, built with cargo-afl) and
//! of the suite's replay of their seeds (`tests/fuzz.rs`): a client's bytes through the
//! decoders it reaches, into a running session. Each returns quietly on bad input and
//! panics only where a property breaks: a panic anywhere below, or an accepted batch
//! that leaves the filter non-finite.

use std::sync::{Mutex, OnceLock};

use nalgebra::Vector3;
use prost::Message;

use super::{convert, proto as pb, rest};
use crate::sensors::{GnssSample, ImuSample, OnboardSample, Sample};
use crate::session::{ManagerLimits, OpenSpec, SessionManager, SnapshotKeys};
use crate::velocity::registry::{Geometry, LearnedOptions, SourceRegistry};

/// The key the harness signs snapshots with (a fuzzer cannot forge a MAC; the checks
/// behind it are what [`snapshot`] reaches).
const KEY: &str = "6675a7a3f0f1c2e4b5d6978899aabbccddeeff00112233445566778899aabbcc";

/// Executions between two fresh sessions: fuzzed batches move a session's clock, and a
/// session whose clock ran away refuses everything.
const REFRESH: u32 = 256;

struct Harness {
    manager: SessionManager,
    /// A session 20 s into the harness's drive, its filter running: where each round
    /// starts.
    warm: Vec<u8>,
    live: Mutex<(String, u32)>,
}

fn spec(snapshot: Vec<u8>) -> OpenSpec {
    let mut s = OpenSpec::new("fuzz", "kinematic");
    s.geometry = Geometry {
        wheelbase_m: 2.7,
        cog_to_front_axle_m: 1.2,
        steering_ratio: Some(15.0),
        track_rear_m: Some(1.55),
    };
    s.snapshot = snapshot;
    s.fresh = true;
    s
}

/// The harness's drive at `t` (s): standing until 5 s, 2 m/s² east until 10 s, then
/// 10 m/s east: (east position, speed, forward acceleration).
fn kinematics(t: f64) -> (f64, f64, f64) {
    match t {
        t if t < 5.0 => (0.0, 0.0, 0.0),
        t if t < 10.0 => ((t - 5.0).powi(2), 2.0 * (t - 5.0), 2.0),
        t => (25.0 + 10.0 * (t - 10.0), 10.0, 0.0),
    }
}

/// `seconds` of the harness's drive from `t0`: a car standing, moving off east and
/// driving straight (the filter starts from the standstill and the GNSS course): IMU at
/// 100 Hz, onboard at 50 Hz, a fix at 10 Hz.
pub fn drive(t0: f64, seconds: f64) -> Vec<Sample> {
    let mut v = Vec::new();
    let n = (seconds * 100.0).round() as usize;
    let k0 = (t0 * 100.0).round() as usize;
    for k in k0 + 1..=k0 + n {
        let t = k as f64 * 0.01;
        let (east, speed, accel) = kinematics(t);
        v.push(Sample::Imu(ImuSample {
            t,
            accel: Vector3::new(accel, 0.0, crate::units::G),
            gyro: Vector3::zeros(),
        }));
        if k % 2 == 0 {
            v.push(Sample::Onboard(OnboardSample {
                t,
                speedometer: speed,
                steering_wheel_angle: 0.0,
                yaw_rate: 0.0,
                lateral_acceleration: 0.0,
                brake_pressure: if speed == 0.0 { 2e6 } else { 0.0 },
                wheel_speed_fl: speed,
                wheel_speed_fr: speed,
                wheel_speed_rl: speed,
                wheel_speed_rr: speed,
            }));
        }
        if k % 10 == 0 {
            v.push(Sample::Gnss(GnssSample {
                t,
                position: Vector3::new(east, 0.0, 0.0),
                sigma: Vector3::new(0.5, 0.5, 1.0),
            }));
        }
    }
    v
}

fn harness() -> &'static Harness {
    static H: OnceLock<Harness> = OnceLock::new();
    H.get_or_init(|| {
        let keys = SnapshotKeys::from_hex_lines(KEY).unwrap_or_else(|e| panic!("key: {e}"));
        let manager = SessionManager::new(
            SourceRegistry::new(LearnedOptions::default()),
            ManagerLimits::default(),
            "kinematic",
            keys,
        );
        let info = manager
            .open(spec(Vec::new()))
            .unwrap_or_else(|e| panic!("{e}"));
        for chunk in drive(0.0, 20.0).chunks(16) {
            let batch: Vec<(usize, Sample)> = chunk.iter().copied().enumerate().collect();
            manager
                .push(&info.session_id, batch)
                .unwrap_or_else(|e| panic!("{e}"));
        }
        let warm = manager
            .with(&info.session_id, |m| m.snapshot())
            .unwrap_or_else(|e| panic!("{e}"));
        Harness {
            manager,
            warm,
            live: Mutex::new((info.session_id, 0)),
        }
    })
}

/// Pushes a batch into the harness's live session; an accepted one must leave the filter
/// finite.
fn push(samples: Vec<(usize, Sample)>) {
    let h = harness();
    let mut live = h.live.lock().unwrap_or_else(|p| p.into_inner());
    live.1 += 1;
    if live.1 >= REFRESH {
        let info = h
            .manager
            .open(spec(h.warm.clone()))
            .unwrap_or_else(|e| panic!("the warm snapshot: {e}"));
        *live = (info.session_id, 0);
    }
    if h.manager.push(&live.0, samples).is_ok() {
        let finite = h
            .manager
            .with(&live.0, |m| {
                m.covariance15()
                    .is_none_or(|c| c.iter().all(|v| v.is_finite()))
                    && m.current()
                        .is_none_or(|p| p.covariance.iter().all(|v| v.is_finite()))
            })
            .unwrap_or(true);
        assert!(finite, "an accepted batch left the filter non-finite");
    }
}

/// gRPC: the first byte picks the message, `OpenSession` (even) or `SampleBatch` (odd);
/// the rest is its protobuf encoding.
pub fn grpc(data: &[u8]) {
    let Some((&kind, bytes)) = data.split_first() else {
        return;
    };
    if kind % 2 == 0 {
        let Ok(o) = pb::OpenSession::decode(bytes) else {
            return;
        };
        if let Ok(spec) = convert::open_spec(&o) {
            let _ = spec.validate();
        }
    } else {
        let Ok(b) = pb::SampleBatch::decode(bytes) else {
            return;
        };
        if let Ok(samples) = convert::samples(&b) {
            push(samples);
        }
    }
}

/// REST: the first byte picks the body, `POST /v1/sessions` (even) or
/// `POST /v1/sessions/{id}/samples` (odd); the rest is the JSON.
pub fn rest(data: &[u8]) {
    let Some((&kind, body)) = data.split_first() else {
        return;
    };
    if kind % 2 == 0 {
        if let Some(spec) = rest::fuzz_open(body) {
            let _ = spec.validate();
        }
    } else if let Some(samples) = rest::fuzz_batch(body) {
        push(samples);
    }
}

/// Snapshots: `data` as a snapshot's body, signed with the harness's key, opened as a
/// session; a session it opens must take a batch.
pub fn snapshot(data: &[u8]) {
    let h = harness();
    let Ok(body) = std::str::from_utf8(data) else {
        return;
    };
    let keys = SnapshotKeys::from_hex_lines(KEY).unwrap_or_else(|e| panic!("key: {e}"));
    let doc = format!(
        "{{\"format\":\"{}\",\"mac\":\"{}\",\"body\":{body}}}",
        crate::session::SNAPSHOT_FORMAT,
        keys.sign(body.as_bytes())
    );
    let mut s = spec(doc.into_bytes());
    s.vehicle_id = "fuzz-snapshot".into();
    if let Ok(info) = h.manager.open(s) {
        let t = h
            .manager
            .with(&info.session_id, |m| m.current().map_or(0.0, |p| p.pose.t))
            .unwrap_or(0.0);
        let next: Vec<(usize, Sample)> = drive(t, 0.1).into_iter().enumerate().collect();
        let _ = h.manager.push(&info.session_id, next);
        let _ = h.manager.close(&info.session_id);
    }
}

/// The seeds the targets start from, by target: real messages of the harness's drive.
pub fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let mut out = Vec::new();
    let open = convert::open_message(&spec(Vec::new()));
    out.push((
        "grpc",
        "open".into(),
        [&[0u8][..], &open.encode_to_vec()].concat(),
    ));
    let later = drive(20.0, 0.3);
    for (k, chunk) in later.chunks(16).enumerate() {
        let b = convert::batch(chunk);
        out.push((
            "grpc",
            format!("batch-{k}"),
            [&[1u8][..], &b.encode_to_vec()].concat(),
        ));
        out.push((
            "rest",
            format!("batch-{k}"),
            [&[1u8][..], rest::fuzz_batch_json(chunk).as_bytes()].concat(),
        ));
    }
    out.push((
        "rest",
        "open".into(),
        [&b"\x00"[..], br#"{"vehicle_id":"car-1","velocity_source":"kinematic","vehicle":{"wheelbase_m":2.7,"cog_to_front_axle_m":1.2,"steering_ratio":15},"imu":{"position_m":[0,0,0.3],"rpy_rad":[0,0,0]},"origin":{"lat_deg":48.1,"lon_deg":11.6,"alt_m":520}}"#].concat(),
    ));
    let h = harness();
    if let Ok(doc) = serde_json::from_slice::<serde_json::Value>(&h.warm) {
        out.push((
            "snapshot",
            "warm".into(),
            doc["body"].to_string().into_bytes(),
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_seeds_run_through_their_targets() {
        let seeds = seeds();
        assert!(seeds.iter().any(|s| s.0 == "snapshot"));
        for (target, _, bytes) in &seeds {
            match *target {
                "grpc" => grpc(bytes),
                "rest" => rest(bytes),
                _ => snapshot(bytes),
            }
        }
        // the session the batches go into has its filter running
        let h = harness();
        let live = h.live.lock().expect("lock").0.clone();
        let running = h
            .manager
            .with(&live, |m| m.covariance15().is_some())
            .expect("live session");
        assert!(running, "the warm session's filter does not run");
    }
}
