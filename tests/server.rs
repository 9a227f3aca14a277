//! The real server (`driftless serve`, ephemeral ports) with real clients: a fixture
//! drive over gRPC gives exactly `driftless eval`'s poses; the REST flow; bad input is
//! refused naming the field and changes nothing; many vehicles at once.

use std::path::Path;
use std::process::Command;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use driftless::drive::{Drive, DriveMeta};
use driftless::eval::{LearnedOptions, open_spec, track};
use driftless::sensors::Sample;
use driftless::server::open_message;
use driftless::server::proto::localization_client::LocalizationClient;
use driftless::server::proto::{self as pb, client_message, server_message};
use driftless::session::{Integrity, OpenSpec};

mod common;
use common::{Live, batches, fixture, rt, start};

/// The open request for a drive's vehicle, as `driftless replay` sends it.
fn open_for_drive(
    meta: &DriveMeta,
    vehicle_id: &str,
    source: &str,
    output_rate_hz: f64,
) -> pb::OpenSession {
    open_message(&OpenSpec {
        output_rate_hz,
        ..open_spec(meta, vehicle_id, source)
    })
}

/// A stream of `vehicle` opened on `server` for `drive` with the kinematic source.
async fn kinematic_stream(server: &common::Server, drive: &Drive, vehicle: &str) -> Live {
    Live::open(
        &server.grpc,
        open_for_drive(&drive.meta, vehicle, "kinematic", 0.0),
    )
    .await
}

fn samples_msg(b: pb::SampleBatch) -> pb::ClientMessage {
    pb::ClientMessage {
        message: Some(client_message::Message::Samples(b)),
    }
}

/// Opens a stream for `open` and sends `batches`; every answer.
async fn stream(
    url: &str,
    open: pb::OpenSession,
    batches: Vec<pb::SampleBatch>,
) -> Vec<server_message::Message> {
    let Live {
        tx,
        mut answers,
        opened,
    } = Live::open(url, open).await;
    let sender = tokio::spawn(async move {
        for b in batches {
            if tx.send(samples_msg(b)).await.is_err() {
                break;
            }
        }
    });
    let mut out = vec![server_message::Message::Opened(opened)];
    while let Some(m) = answers.message().await.expect("answer") {
        out.extend(m.message);
    }
    sender.await.expect("sender");
    out
}

#[test]
fn a_drive_streamed_over_grpc_gives_exactly_the_offline_poses() {
    let server = start(&[]);
    let drive = fixture("sim-s21-000");
    let outage = (70.0, 100.0);
    for source in ["kinematic", "evc-mamba"] {
        let offline = track(
            &drive,
            source,
            &LearnedOptions::default(),
            f64::NEG_INFINITY,
            Some(outage),
        )
        .expect("offline track");
        // 1000 Hz asks for a pose at every IMU sample
        let open = open_for_drive(&drive.meta, &format!("grpc-{source}"), source, 1000.0);
        let answers = rt().block_on(stream(&server.grpc, open, batches(&drive, outage)));
        let mut served = Vec::new();
        for a in &answers {
            match a {
                server_message::Message::Opened(info) => assert_eq!(info.velocity_source, source),
                server_message::Message::Poses(p) => served.extend(p.poses.iter().cloned()),
                server_message::Message::Rejected(r) => panic!("{source}: rejected {r:?}"),
            }
        }
        assert_eq!(
            served.len(),
            offline.len(),
            "{source}: one pose per IMU sample once initialised"
        );
        for (s, o) in served.iter().zip(&offline) {
            let p = s.position_enu.expect("position");
            let v = s.velocity_enu.expect("velocity");
            assert_eq!(s.t, o.t);
            assert_eq!(
                [p.x, p.y, p.z],
                [o.state.p.x, o.state.p.y, o.state.p.z],
                "{source} at {}",
                s.t
            );
            assert_eq!(
                [v.x, v.y, v.z],
                [o.state.v.x, o.state.v.y, o.state.v.z],
                "{source} at {}",
                s.t
            );
            assert_eq!(
                [s.qw, s.qx, s.qy, s.qz],
                [o.state.q.w, o.state.q.i, o.state.q.j, o.state.q.k]
            );
            // the protection level of the offline covariance, and the alert with it
            let pl = Integrity::default().protection_level(&o.position_cov);
            assert_eq!(s.protection_level_m, pl, "{source} at {}", s.t);
            assert_eq!(s.integrity_alert, pl > 1.5, "{source} at {}", s.t);
        }
        // through the outage the level grows until the pose is not one to act on
        let in_outage: Vec<_> = served
            .iter()
            .filter(|p| p.t >= outage.0 && p.t < outage.1)
            .collect();
        let (first, last) = (in_outage[0], in_outage[in_outage.len() - 1]);
        assert!(
            last.protection_level_m > first.protection_level_m,
            "{source}: {} then {}",
            first.protection_level_m,
            last.protection_level_m
        );
        let last = served.last().expect("poses");
        let status = last.status.as_ref().expect("status");
        assert_eq!(status.source, source);
        assert_eq!(last.covariance.len(), 81);
        // the chain: the session's own source, then the default fallback
        assert_eq!(status.source_in_use, source, "{status:?}");
        let chain: Vec<&str> = status.monitors.iter().map(|m| m.source.as_str()).collect();
        let want: &[&str] = if source == "kinematic" {
            &["kinematic"]
        } else {
            &["evc-mamba", "kinematic"]
        };
        assert_eq!(chain, want);
        assert!(
            status.monitors.iter().all(|m| m.state == "trusted"),
            "{status:?}"
        );
        // the scale factor is the filter's, with its uncertainty below the source's prior
        assert!(status.velocity_scale.abs() < 0.1, "{status:?}");
        assert!(
            status.velocity_scale_std > 0.0 && status.velocity_scale_std < 0.02,
            "{status:?}"
        );
        // wheel speeds and the models learned from them read in the vehicle's own frame
        assert_eq!(
            (
                status.velocity_boresight_rad,
                status.velocity_boresight_std_rad
            ),
            (0.0, 0.0)
        );
        assert!(last.position_wgs84.is_some(), "the drive has an origin");
        if source == "evc-mamba" {
            let vv = last.virtual_velocity.as_ref().expect("virtual velocity");
            assert!(vv.aleatoric_x > 0.0 && vv.epistemic_x > 0.0, "{vv:?}");
        }
        // inside the outage the pose says it dead-reckons
        let inside = served
            .iter()
            .find(|p| p.t > outage.0 + 5.0)
            .expect("pose in outage");
        assert!(inside.status.as_ref().is_some_and(|s| s.dead_reckoning));
    }
}

fn nan_batch(drive: &Drive) -> pb::SampleBatch {
    let mut b = batches(drive, (0.0, 0.0)).remove(0);
    b.imu[3].accel.as_mut().expect("accel").x = f64::NAN;
    b
}

#[test]
fn bad_input_is_refused_naming_the_field_and_changes_nothing() {
    let server = start(&["--max-message-bytes", "65536"]);
    let drive = fixture("sim-s21-001");
    let all = batches(&drive, (0.0, 0.0));
    rt().block_on(async {
        let mut client = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        // unknown source, bad lever arm, samples before an open
        let mut open = open_for_drive(&drive.meta, "bad", "warp-drive", 0.0);
        let e = client
            .create_session(open.clone())
            .await
            .expect_err("unknown source");
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("warp-drive"), "{}", e.message());
        open.velocity_source = "kinematic".into();
        open.imu
            .as_mut()
            .and_then(|m| m.position_m.as_mut())
            .expect("imu")
            .x = f64::INFINITY;
        let e = client
            .create_session(open)
            .await
            .expect_err("infinite lever arm");
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("imu.position_m"), "{}", e.message());
        let e = client
            .get_session(pb::SessionRef {
                session_id: "s999999".into(),
            })
            .await
            .expect_err("unknown");
        assert_eq!(e.code(), tonic::Code::NotFound);

        // a stream: good batches, then NaN, a batch from the past, an empty message
        let mut live = Live::open(
            &server.grpc,
            open_for_drive(&drive.meta, "careful", "kinematic", 0.0),
        )
        .await;
        let info = live.opened.clone();
        for b in &all[..300] {
            live.send(b.clone()).await;
        }
        let state = |c: &mut LocalizationClient<tonic::transport::Channel>| {
            let id = info.session_id.clone();
            let mut c = c.clone();
            async move {
                c.get_session(pb::SessionRef { session_id: id })
                    .await
                    .expect("get")
                    .into_inner()
            }
        };
        let before = state(&mut client).await;
        let mut bad = nan_batch(&drive);
        bad.imu.iter_mut().for_each(|s| s.t += 30.0);
        let mut past = all[10].clone();
        past.imu.truncate(1);
        // more samples than a batch may hold (default 10 000), refused before conversion
        let too_many = pb::SampleBatch {
            onboard: vec![Default::default(); 10_001],
            ..Default::default()
        };
        let mut no_gyro = all[300].clone();
        no_gyro.imu[2].gyro = None;
        for (msg, field) in [
            (samples_msg(bad), "samples.imu[3].accel.x"),
            (samples_msg(past), "samples.imu[0].t"),
            (samples_msg(too_many), "samples"),
            (samples_msg(no_gyro), "samples.imu[2].gyro"),
            (pb::ClientMessage { message: None }, "message"),
        ] {
            live.tx.send(msg).await.expect("send");
            match live
                .answers
                .message()
                .await
                .expect("answer")
                .and_then(|m| m.message)
            {
                Some(server_message::Message::Rejected(r)) => assert_eq!(r.field, field, "{r:?}"),
                other => panic!("expected a rejection of {field}, got {other:?}"),
            }
        }
        let after = state(&mut client).await;
        assert_eq!(
            before.pose, after.pose,
            "a refused batch leaves the session as it was"
        );
        assert_eq!(before.covariance15, after.covariance15);
        // and the stream goes on
        assert!(matches!(
            live.send(all[300].clone()).await,
            server_message::Message::Poses(_)
        ));
    });

    // REST: malformed JSON, a short vector, an oversized body, unknown sessions
    let http = &server.http;
    let agent = common::answering_agent();
    let post = |path: &str, body: &str| {
        let mut r = agent
            .post(&format!("{http}{path}"))
            .header("content-type", "application/json")
            .send(body)
            .expect("post");
        let code = r.status().as_u16();
        let text = r.body_mut().read_to_string().unwrap_or_default();
        (code, text)
    };
    let (code, text) = post("/v1/sessions", "{\"vehicle_id\": ");
    assert_eq!(code, 400, "{text}");
    let (code, text) = post(
        "/v1/sessions",
        r#"{"vehicle_id": "r", "imu": {"position_m": [1, 2]}}"#,
    );
    assert_eq!(code, 400);
    assert!(text.contains("\"field\":\"imu.position_m\""), "{text}");
    let (code, text) = post("/v1/sessions/s999999/samples", "{}");
    assert_eq!(code, 404, "{text}");
    // a bad sample named by its path in the body, not the proto's
    let (code, text) = post("/v1/sessions", r#"{"vehicle_id": "rest-bad-sample"}"#);
    assert_eq!(code, 201, "{text}");
    let opened: serde_json::Value = serde_json::from_str(&text).expect("json");
    let sid = opened["session_id"].as_str().expect("session_id");
    let (code, text) = post(
        &format!("/v1/sessions/{sid}/samples"),
        r#"{"imu": [{"t": 1, "accel": [0, 0, 9.8], "gyro": [0, 0, 0]},
                    {"t": 1.01, "accel": [1e9, 0, 9.8], "gyro": [0, 0, 0]}]}"#,
    );
    assert_eq!(code, 400, "{text}");
    assert!(text.contains("\"field\":\"imu[1].accel[0]\""), "{text}");
    let big = format!(
        "{{\"imu\": [{}]}}",
        vec!["{\"t\": 1, \"accel\": [0,0,9.8], \"gyro\": [0,0,0]}"; 2_000].join(",")
    );
    let (code, _) = post("/v1/sessions/s999999/samples", &big);
    assert_eq!(code, 413, "a body over max_message_bytes");
}

/// `json` is the JSON of `driftless.v1.{message}`: an object with the proto's field
/// names, every one (an absent `optional` or message field aside), nested messages
/// likewise, repeated fields as arrays and scalars as the proto's types.
fn assert_proto_shaped(json: &serde_json::Value, message: &str) {
    use prost::Message;
    use prost_types::field_descriptor_proto::{Label, Type};
    let set = prost_types::FileDescriptorSet::decode(pb::DESCRIPTOR_SET).expect("descriptor");
    let messages: Vec<_> = set.file.iter().flat_map(|f| &f.message_type).collect();
    fn walk(
        messages: &[&prost_types::DescriptorProto],
        json: &serde_json::Value,
        message: &str,
        path: &str,
    ) {
        let d = messages
            .iter()
            .find(|m| m.name() == message)
            .unwrap_or_else(|| panic!("no message {message}"));
        let object = json
            .as_object()
            .unwrap_or_else(|| panic!("{path}: not an object: {json}"));
        for key in object.keys() {
            assert!(
                d.field.iter().any(|f| f.name() == key),
                "{path}.{key}: not a field of {message}"
            );
        }
        for f in &d.field {
            let at = format!("{path}.{}", f.name());
            let Some(v) = object.get(f.name()) else {
                assert!(
                    f.proto3_optional() || f.r#type() == Type::Message,
                    "{at}: missing"
                );
                continue;
            };
            let one = |v: &serde_json::Value, at: &str| match f.r#type() {
                Type::Message => {
                    let name = f.type_name().rsplit('.').next().expect("a type name");
                    if !v.is_null() {
                        walk(messages, v, name, at);
                    }
                }
                Type::Double => assert!(v.is_f64(), "{at}: not a number: {v}"),
                Type::Bool => assert!(v.is_boolean(), "{at}: not a bool: {v}"),
                Type::String => assert!(v.is_string(), "{at}: not a string: {v}"),
                Type::Uint32 | Type::Uint64 => assert!(v.is_u64(), "{at}: not a count: {v}"),
                other => panic!("{at}: {other:?} is not checked here"),
            };
            if f.label() == Label::Repeated {
                let items = v
                    .as_array()
                    .unwrap_or_else(|| panic!("{at}: not an array: {v}"));
                for (i, item) in items.iter().enumerate() {
                    one(item, &format!("{at}[{i}]"));
                }
            } else {
                one(v, &at);
            }
        }
    }
    walk(&messages, json, message, message);
}

#[test]
fn the_rest_flow_end_to_end() {
    let server = start(&[]);
    let http = &server.http;
    let agent = common::answering_agent();
    let json = |r: &mut ureq::http::Response<ureq::Body>| -> serde_json::Value {
        serde_json::from_str(&r.body_mut().read_to_string().expect("body")).expect("json")
    };
    let drive = fixture("sim-s21-000");
    let m = &drive.meta;
    let imu = m.mounts.imu.as_ref().expect("imu");
    let open = serde_json::json!({
        "vehicle_id": "rest-1",
        "velocity_source": "kinematic",
        "imu": {"position_m": imu.position_m, "rpy_rad": imu.rpy_rad.unwrap_or([0.0; 3])},
        "gnss_antenna": {"position_m": m.mounts.gnss_antenna.as_ref().expect("antenna").position_m},
        "vehicle": {"wheelbase_m": m.vehicle.wheelbase_m, "cog_to_front_axle_m": m.vehicle.cog_to_front_axle_m,
                    "steering_ratio": m.vehicle.steering_ratio},
        "origin": m.origin.as_ref().map(|o| serde_json::json!({"lat_deg": o.lat_deg, "lon_deg": o.lon_deg, "alt_m": o.alt_m})),
        "gravity_mps2": 9.81,
    });
    let mut r = agent
        .post(&format!("{http}/v1/sessions"))
        .send_json(&open)
        .expect("create");
    assert_eq!(r.status().as_u16(), 201);
    let id = json(&mut r)["session_id"].as_str().expect("id").to_string();
    // 60 s of the drive, 1 s per request
    let samples = drive.samples();
    let mut last = serde_json::Value::Null;
    for second in 0..60 {
        // every sample, the first batch with those stamped at 0 s
        let a = if second == 0 {
            f64::NEG_INFINITY
        } else {
            second as f64
        };
        let b = second as f64 + 1.0;
        let pick = |s: &&Sample| s.t() > a && s.t() <= b;
        let batch = serde_json::json!({
            "imu": samples.iter().filter(pick).filter_map(|s| match s { Sample::Imu(s) => Some(serde_json::json!({"t": s.t, "accel": [s.accel.x, s.accel.y, s.accel.z], "gyro": [s.gyro.x, s.gyro.y, s.gyro.z]})), _ => None }).collect::<Vec<_>>(),
            "onboard": samples.iter().filter(pick).filter_map(|s| match s { Sample::Onboard(o) => Some(serde_json::json!({"t": o.t, "speedometer": o.speedometer, "steering_wheel_angle": o.steering_wheel_angle, "yaw_rate": o.yaw_rate, "lateral_acceleration": o.lateral_acceleration, "brake_pressure": o.brake_pressure, "wheel_speed_fl": o.wheel_speed_fl, "wheel_speed_fr": o.wheel_speed_fr, "wheel_speed_rl": o.wheel_speed_rl, "wheel_speed_rr": o.wheel_speed_rr})), _ => None }).collect::<Vec<_>>(),
            "gnss": samples.iter().filter(pick).filter_map(|s| match s { Sample::Gnss(g) => Some(serde_json::json!({"t": g.t, "position": [g.position.x, g.position.y, g.position.z], "sigma": [g.sigma.x, g.sigma.y, g.sigma.z]})), _ => None }).collect::<Vec<_>>(),
        });
        let mut r = agent
            .post(&format!("{http}/v1/sessions/{id}/samples"))
            .send_json(&batch)
            .expect("samples");
        assert_eq!(r.status().as_u16(), 200);
        last = json(&mut r);
    }
    // driftless.v1.PoseBatch, field for field
    assert_proto_shaped(&last, "PoseBatch");
    let pose = &last["poses"][0];
    assert!(pose["position_enu"]["z"].is_f64(), "{last}");
    assert!(
        pose["protection_level_m"]
            .as_f64()
            .is_some_and(|pl| pl > 0.0)
            && pose["integrity_alert"].is_boolean(),
        "{pose}"
    );
    let status = &pose["status"];
    assert_eq!(status["source_in_use"], "kinematic", "{status}");
    assert_eq!(status["monitors"][0]["source"], "kinematic", "{status}");
    assert_eq!(status["monitors"][0]["state"], "trusted", "{status}");
    let offline = track(
        &drive,
        "kinematic",
        &LearnedOptions::default(),
        f64::NEG_INFINITY,
        None,
    )
    .expect("offline");
    let t = pose["t"].as_f64().expect("t");
    let o = offline
        .iter()
        .find(|p| p.t == t)
        .expect("the same time offline");
    assert_eq!(
        pose["position_enu"]["x"].as_f64(),
        Some(o.state.p.x),
        "REST gives the offline pose"
    );
    // the kinematic source's velocity is the body frame's, as gRPC says
    assert_eq!(pose["virtual_velocity"]["frame"], "body", "{pose}");
    assert_eq!(pose["status"]["initialised"], true, "{pose}");
    assert!(pose["status"]["onboard_delay_known"].is_boolean(), "{pose}");

    let mut r = agent
        .get(&format!("{http}/v1/sessions/{id}"))
        .call()
        .expect("get");
    // driftless.v1.SessionState: info, pose, the 15x15 covariance, the snapshot
    let state = json(&mut r);
    assert_proto_shaped(&state["info"], "SessionInfo");
    assert_proto_shaped(&state["pose"], "Pose");
    assert_eq!(state["pose"]["t"].as_f64(), Some(t));
    assert_eq!(state["info"]["session_id"], id.as_str(), "{state}");
    let cov = state["covariance15"].as_array().expect("covariance15");
    assert_eq!(cov.len(), 225);
    assert!(cov[0].as_f64().is_some_and(|v| v > 0.0));
    let snapshot = state["snapshot"].as_str().expect("snapshot").to_string();
    // a second session of another vehicle from this one's snapshot: refused
    let mut other = open.clone();
    other["vehicle_id"] = "rest-2".into();
    other["snapshot"] = snapshot.clone().into();
    let mut r = agent
        .post(&format!("{http}/v1/sessions"))
        .send_json(&other)
        .expect("create");
    assert_eq!(r.status().as_u16(), 400);
    assert_eq!(json(&mut r)["error"]["field"], "snapshot");
    let mut r = agent
        .get(&format!("{http}/v1/sessions"))
        .call()
        .expect("list");
    let listed = json(&mut r);
    assert_proto_shaped(&listed, "ListSessionsResponse");
    assert!(listed["sessions"].as_array().is_some_and(|s| s.len() == 1));
    let r = agent
        .delete(&format!("{http}/v1/sessions/{id}"))
        .call()
        .expect("delete");
    assert_eq!(r.status().as_u16(), 200);
    let r = agent
        .get(&format!("{http}/v1/sessions/{id}"))
        .call()
        .expect("get closed");
    assert_eq!(r.status().as_u16(), 404);
    // the vehicle's snapshot continues it: the same pose
    let mut again = open.clone();
    again["snapshot"] = snapshot.into();
    let mut r = agent
        .post(&format!("{http}/v1/sessions"))
        .send_json(&again)
        .expect("create from the snapshot");
    assert_eq!(r.status().as_u16(), 201);
    let id = json(&mut r)["session_id"].as_str().expect("id").to_string();
    let mut r = agent
        .get(&format!("{http}/v1/sessions/{id}"))
        .call()
        .expect("get");
    assert_eq!(json(&mut r)["pose"]["t"].as_f64(), Some(t), "continued");
    // reset: back to uninitialised
    let mut r = agent
        .post(&format!("{http}/v1/sessions/{id}/reset"))
        .send_empty()
        .expect("reset");
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(json(&mut r)["session_id"], id.as_str());
    let mut r = agent
        .get(&format!("{http}/v1/sessions/{id}"))
        .call()
        .expect("get");
    let state = json(&mut r);
    assert!(state["pose"].is_null(), "{state}");
    assert_eq!(state["covariance15"].as_array().map(Vec::len), Some(0));
    for path in ["/healthz", "/readyz"] {
        assert_eq!(
            agent
                .get(&format!("{http}{path}"))
                .call()
                .expect(path)
                .status()
                .as_u16(),
            200
        );
    }
    let mut r = agent
        .get(&format!("{http}/metrics"))
        .call()
        .expect("metrics");
    let text = r.body_mut().read_to_string().expect("metrics text");
    assert!(
        text.contains("driftless_samples_total") && text.contains("driftless_batch_seconds_bucket"),
        "{text}"
    );
    // the poses by the source in use: this session's kinematic source throughout
    assert!(
        text.contains("driftless_poses_total{source_in_use=\"kinematic\"}"),
        "{text}"
    );
}

#[test]
fn many_vehicles_at_once_stay_apart_and_health_serves() {
    let server = start(&["--max-sessions", "12"]);
    let drive = fixture("sim-s21-001");
    let all = batches(&drive, (0.0, 0.0));
    rt().block_on(async {
        let channel = tonic::transport::Channel::from_shared(server.grpc.clone())
            .expect("url")
            .connect()
            .await
            .expect("connect");
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        let status = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "driftless.v1.Localization".into(),
            })
            .await
            .expect("check")
            .into_inner();
        assert_eq!(
            status.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
        let mut tasks = Vec::new();
        for k in 0..10 {
            let mut batches = all.clone();
            if k == 3 {
                // one vehicle sends garbage halfway: only it is told, nobody else notices
                batches.insert(200, nan_batch(&drive));
            }
            let open = open_for_drive(&drive.meta, &format!("fleet-{k}"), "kinematic", 0.0);
            let url = server.grpc.clone();
            tasks.push(tokio::spawn(
                async move { stream(&url, open, batches).await },
            ));
        }
        let mut finals = Vec::new();
        for (k, t) in tasks.into_iter().enumerate() {
            let answers = t.await.expect("vehicle");
            let rejected = answers
                .iter()
                .filter(|a| matches!(a, server_message::Message::Rejected(_)))
                .count();
            assert_eq!(rejected, usize::from(k == 3), "vehicle {k}");
            let last = answers.iter().rev().find_map(|a| match a {
                server_message::Message::Poses(p) => p.poses.last().cloned(),
                _ => None,
            });
            finals.push(last.expect("poses").position_enu.expect("position"));
        }
        // the same drive, so the same answer, bad batch or not
        for p in &finals {
            assert_eq!((p.x, p.y), (finals[0].x, finals[0].y));
        }
        // the limit on sessions
        let mut client = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        for k in 10..12 {
            client
                .create_session(open_for_drive(
                    &drive.meta,
                    &format!("extra-{k}"),
                    "none",
                    0.0,
                ))
                .await
                .expect("room");
        }
        let e = client
            .create_session(open_for_drive(&drive.meta, "one-too-many", "none", 0.0))
            .await
            .expect_err("full");
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
    });
}

#[test]
fn the_configuration_is_checked_at_start_naming_the_key() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = |toml: &str, env: &[(&str, &str)], flags: &[&str]| {
        let path = dir.path().join("c.toml");
        std::fs::write(&path, toml).expect("write");
        let out = Command::new(env!("CARGO_BIN_EXE_driftless"))
            .args([
                "serve",
                "--config",
                path.to_str().expect("utf-8"),
                "--print-config",
            ])
            .args(flags)
            .envs(env.iter().copied())
            .output()
            .expect("run");
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).to_string(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let (ok, _, err) = run("max_sessions = 0\n", &[], &[]);
    assert!(!ok && err.contains("max_sessions"), "{err}");
    let (ok, _, err) = run("max_sesions = 10\n", &[], &[]);
    assert!(!ok && err.contains("max_sesions"), "a misspelt key: {err}");
    let (ok, _, err) = run("backend = \"gpu\"\n", &[], &[]);
    assert!(!ok && err.contains("backend"), "{err}");
    let (ok, _, err) = run("integrity_risk = 1.5\n", &[], &[]);
    assert!(!ok && err.contains("integrity_risk"), "{err}");
    let (ok, out, err) = run("", &[("DRIFTLESS_ALERT_LIMIT_M", "0.8")], &[]);
    assert!(ok && out.contains("alert_limit_m = 0.8"), "{out} {err}");
    // file < environment < flags
    let (ok, out, err) = run(
        "max_sessions = 7\nidle_timeout_s = 9.0\n",
        &[("DRIFTLESS_MAX_SESSIONS", "8")],
        &["--idle-timeout-s", "11"],
    );
    assert!(ok, "{err}");
    assert!(
        out.contains("max_sessions = 8") && out.contains("idle_timeout_s = 11.0"),
        "{out}"
    );
    // every key has its variable, DRIFTLESS_ and the key in capitals
    let (ok, out, err) = run(
        "",
        &[
            ("DRIFTLESS_SHUTDOWN_GRACE_S", "3.5"),
            ("DRIFTLESS_STORE_TIMEOUT_S", "0.25"),
            ("DRIFTLESS_MAX_CONCURRENT_STREAMS", "64"),
        ],
        &["--stream-queue", "5"],
    );
    assert!(ok, "{err}");
    for line in [
        "shutdown_grace_s = 3.5",
        "store_timeout_s = 0.25",
        "max_concurrent_streams = 64",
        "stream_queue = 5",
    ] {
        assert!(out.contains(line), "{line} missing from {out}");
    }
    // a file's insecure_plaintext, turned off by the variable or the flag
    for (env, flags) in [
        (&[("DRIFTLESS_INSECURE_PLAINTEXT", "false")][..], &[][..]),
        (&[][..], &["--insecure-plaintext", "false"][..]),
    ] {
        let (ok, out, err) = run("insecure_plaintext = true\n", env, flags);
        assert!(
            ok && out.contains("insecure_plaintext = false"),
            "{out} {err}"
        );
    }
    let (ok, out, err) = run("", &[], &["--insecure-plaintext"]);
    assert!(
        ok && out.contains("insecure_plaintext = true"),
        "{out} {err}"
    );
}

#[test]
fn a_snapshot_continues_a_session_exactly_on_another_session() {
    let server = start(&[]);
    let drive = fixture("sim-s21-000");
    let all = batches(&drive, (0.0, 0.0));
    let offline = track(
        &drive,
        "evc-mamba",
        &LearnedOptions::default(),
        f64::NEG_INFINITY,
        None,
    )
    .expect("offline");
    rt().block_on(async {
        let mut client = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        let first = stream(
            &server.grpc,
            open_for_drive(&drive.meta, "snap-a", "evc-mamba", 0.0),
            all[..700].to_vec(),
        )
        .await;
        let Some(server_message::Message::Opened(a)) = first.first() else {
            panic!("not opened")
        };
        let state = client
            .get_session(pb::SessionRef {
                session_id: a.session_id.clone(),
            })
            .await
            .expect("get")
            .into_inner();
        assert!(!state.snapshot.is_empty());
        client
            .close_session(pb::SessionRef {
                session_id: a.session_id.clone(),
            })
            .await
            .expect("close");
        // a corrupt snapshot is refused, naming the field
        let mut open = open_for_drive(&drive.meta, "snap-a", "evc-mamba", 0.0);
        open.snapshot = state.snapshot[..state.snapshot.len() / 2].to_vec();
        let e = client
            .create_session(open.clone())
            .await
            .expect_err("corrupt");
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().starts_with("snapshot"), "{}", e.message());
        // the whole one continues where the first session stopped
        open.snapshot = state.snapshot.clone();
        let rest = stream(&server.grpc, open, all[700..].to_vec()).await;
        let last = rest
            .iter()
            .rev()
            .find_map(|a| match a {
                server_message::Message::Poses(p) => p.poses.last().cloned(),
                _ => None,
            })
            .expect("poses");
        let o = offline.last().expect("offline poses");
        let p = last.position_enu.expect("position");
        assert_eq!(last.t, o.t);
        assert_eq!(
            [p.x, p.y, p.z],
            [o.state.p.x, o.state.p.y, o.state.p.z],
            "bit for bit the uninterrupted run"
        );
    });
}

#[test]
fn idle_sessions_are_evicted() {
    let server = start(&["--idle-timeout-s", "1"]);
    let drive = fixture("sim-s21-000");
    rt().block_on(async {
        let mut client = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        let info = client
            .create_session(open_for_drive(&drive.meta, "idle", "none", 0.0))
            .await
            .expect("create")
            .into_inner();
        // the evictor looks every 5 s
        tokio::time::sleep(std::time::Duration::from_secs(7)).await;
        let e = client
            .get_session(pb::SessionRef {
                session_id: info.session_id,
            })
            .await
            .expect_err("evicted");
        assert_eq!(e.code(), tonic::Code::NotFound);
        assert!(
            client
                .list_sessions(pb::ListSessionsRequest {})
                .await
                .expect("list")
                .into_inner()
                .sessions
                .is_empty()
        );
    });
}

#[test]
fn sigterm_drains_health_off_open_streams_end_unavailable_and_opens_are_refused() {
    let mut server = start(&["--idle-timeout-s", "60"]);
    let drive = fixture("sim-s21-000");
    let all = batches(&drive, (0.0, 0.0));
    let pid = server.child.id().to_string();
    rt().block_on(async {
        let channel = tonic::transport::Channel::from_shared(server.grpc.clone())
            .expect("url")
            .connect()
            .await
            .expect("connect");
        let mut client = LocalizationClient::new(channel.clone());
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        let (tx, rx) = mpsc::channel(4);
        tx.send(pb::ClientMessage {
            message: Some(client_message::Message::Open(open_for_drive(
                &drive.meta,
                "draining",
                "none",
                0.0,
            ))),
        })
        .await
        .expect("open");
        let mut answers = client
            .stream(ReceiverStream::new(rx))
            .await
            .expect("stream")
            .into_inner();
        answers.message().await.expect("opened");
        tx.send(samples_msg(all[0].clone())).await.expect("send");
        let Some(server_message::Message::Poses(first)) = answers
            .message()
            .await
            .expect("answer")
            .and_then(|m| m.message)
        else {
            panic!("poses");
        };
        let last_t = all[0]
            .imu
            .iter()
            .map(|s| s.t)
            .chain(all[0].onboard.iter().map(|s| s.t))
            .chain(all[0].gnss.iter().map(|s| s.t))
            .fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(
            first.acknowledged_t,
            Some(last_t),
            "the batch is acknowledged"
        );

        // a vehicle streaming over REST
        let agent = common::answering_agent();
        let mut r = agent
            .post(&format!("{}/v1/sessions", server.http))
            .header("content-type", "application/json")
            .send(r#"{"vehicle_id": "rest-draining", "velocity_source": "none"}"#)
            .expect("open");
        assert_eq!(r.status().as_u16(), 201);
        let opened: serde_json::Value =
            serde_json::from_str(&r.body_mut().read_to_string().expect("body")).expect("json");
        let rest_id = opened["session_id"].as_str().expect("id").to_string();
        let push = |agent: &ureq::Agent| {
            let mut r = agent
                .post(&format!("{}/v1/sessions/{rest_id}/samples", server.http))
                .header("content-type", "application/json")
                .send(r#"{"imu": [{"t": 0.01, "accel": [0, 0, 9.81], "gyro": [0, 0, 0]}]}"#)
                .expect("push");
            (
                r.status().as_u16(),
                r.body_mut().read_to_string().unwrap_or_default(),
            )
        };
        assert_eq!(push(&agent).0, 200);

        let killed = Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .expect("kill");
        assert!(killed.success());
        // the open stream ends at once, UNAVAILABLE: the vehicle reconnects elsewhere
        let e = tokio::time::timeout(std::time::Duration::from_secs(2), async {
            loop {
                match answers.message().await {
                    Ok(Some(_)) => continue,
                    Ok(None) => panic!("the stream ended without a status"),
                    Err(e) => break e,
                }
            }
        })
        .await
        .expect("the stream is ended within 2 s of SIGTERM");
        assert_eq!(e.code(), tonic::Code::Unavailable, "{e}");
        assert!(e.message().contains("acknowledged_t"), "{e}");
        for service in ["", "driftless.v1.Localization"] {
            let status = health
                .check(tonic_health::pb::HealthCheckRequest {
                    service: service.into(),
                })
                .await
                .expect("check")
                .into_inner();
            assert_eq!(
                status.status,
                tonic_health::pb::health_check_response::ServingStatus::NotServing as i32,
                "health of {service:?}"
            );
        }
        // and no new session starts here
        let e = client
            .create_session(open_for_drive(&drive.meta, "late-comer", "none", 0.0))
            .await
            .expect_err("draining");
        assert_eq!(e.code(), tonic::Code::Unavailable, "{e}");
        // nor does a REST batch go in after the drain stored the session
        let (code, body) = push(&agent);
        assert_eq!(code, 503, "{body}");
        assert!(body.contains("acknowledged_t"), "{body}");
        // nor a REST open, which is told to go elsewhere whatever it holds (as gRPC's)
        for body in [r#"{"vehicle_id": "rest-late"}"#, r#"{"vehicle_id": 7}"#] {
            let r = agent
                .post(&format!("{}/v1/sessions", server.http))
                .header("content-type", "application/json")
                .send(body)
                .expect("open");
            assert_eq!(r.status().as_u16(), 503, "{body}");
        }
    });
    let status = server.child.wait().expect("exit");
    assert!(status.success(), "a clean exit after draining: {status:?}");
}

#[test]
fn open_session_picks_the_model_bundle_by_name() {
    let server = start(&[]);
    let drive = fixture("sim-s21-000");
    rt().block_on(async {
        let mut client = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        let mut open = open_for_drive(&drive.meta, "m1", "transformer", 0.0);
        open.model = "transformer".into();
        let info = client
            .create_session(open.clone())
            .await
            .expect("the transformer bundle")
            .into_inner();
        assert_eq!(info.velocity_source, "transformer:transformer");
        open.vehicle_id = "m2".into();
        open.velocity_source = "evc-mamba".into();
        let e = client
            .create_session(open.clone())
            .await
            .expect_err("a transformer bundle for evc-mamba");
        assert!(
            e.message().contains("is not a evc-mamba bundle"),
            "{}",
            e.message()
        );
        open.model = "../../etc".into();
        let e = client.create_session(open).await.expect_err("a path");
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
    });
}

/// `driftless replay` of the real Toyota minute against the server, as a user would run
/// it: the targets of `tests/real_drive.rs` hold through gRPC as well.
#[test]
fn the_real_drive_through_replay_meets_its_targets() {
    let server = start(&[]);
    let dir = tempfile::tempdir().expect("tmp");
    let drive = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/comma2k19/rav4-2018-08-02-seg40"
    );
    let replay = |source: &str, outage: &str| -> serde_json::Value {
        let json = dir
            .path()
            .join(format!("{source}-{outage}.json").replace(':', "_"));
        let o = Command::new(env!("CARGO_BIN_EXE_driftless"))
            .args(["replay", "--server", &server.grpc, "--drive", drive])
            .args(["--source", source, "--speed", "0", "--outage", outage])
            .arg("--json")
            .arg(&json)
            .output()
            .expect("run driftless replay");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_str(&std::fs::read_to_string(&json).expect("report")).expect("json")
    };
    for outage in ["15:30", "20:40"] {
        let mut worst = std::collections::BTreeMap::new();
        for source in ["none", "kinematic", "evc-mamba"] {
            let r = replay(source, outage);
            assert_eq!(r["rejected_batches"], 0, "{r}");
            let tracking = (r["tracking_rms_m"].as_f64(), r["tracking_max_m"].as_f64());
            assert!(
                matches!(tracking, (Some(rms), Some(max)) if rms < 1.5 && max < 5.0),
                "{source} with GNSS: {tracking:?}"
            );
            let m = r["outages"][0]["max_error_max_m"]
                .as_f64()
                .expect("max error");
            eprintln!("replay {source}, outage {outage}: {m:.2} m");
            worst.insert(source, m);
        }
        let (none, kin, learned) = (worst["none"], worst["kinematic"], worst["evc-mamba"]);
        assert!(
            kin <= 5.0 && kin <= none / 5.0,
            "{outage}: kinematic {kin} vs none {none}"
        );
        assert!(
            learned <= none && learned <= 2.0 * kin,
            "{outage}: evc-mamba {learned}"
        );
    }
    // --from: the vehicle joins 10 s into the drive and is localized from there
    let json = dir.path().join("from.json");
    let latencies = dir.path().join("latencies.csv");
    let started = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock")
        .as_secs_f64();
    let o = Command::new(env!("CARGO_BIN_EXE_driftless"))
        .args(["replay", "--server", &server.grpc, "--drive", drive])
        .args([
            "--source",
            "kinematic",
            "--speed",
            "0",
            "--from",
            "10",
            "--outage",
            "25:30",
        ])
        .arg("--json")
        .arg(&json)
        .arg("--latencies")
        .arg(&latencies)
        .output()
        .expect("run driftless replay");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ended = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("clock")
        .as_secs_f64();
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("report")).expect("json");
    // --latencies: one row per answered batch (50 s of 100 ms batches), in the run's
    // wall-clock span, in order, the same latencies the report's percentiles are of
    let text = std::fs::read_to_string(&latencies).expect("latencies");
    let rows: Vec<(f64, f64)> = text
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[1].parse().expect("time"), f[2].parse().expect("ms"))
        })
        .collect();
    assert!((495..=505).contains(&rows.len()), "{} rows", rows.len());
    assert!(
        rows.iter()
            .all(|&(at, ms)| at >= started && at <= ended && ms > 0.0)
    );
    assert!(rows.windows(2).all(|w| w[1].0 >= w[0].0));
    let max = rows.iter().map(|r| r.1).fold(0.0, f64::max);
    assert!((max - r["latency_all_ms"]["max"].as_f64().expect("max")).abs() < 1e-6);
    // 50 s at 10 poses per second, less the few seconds before the filter starts (a
    // course over a second of fixes, a second of levelling, straight and steady)
    let poses = r["poses"].as_u64().expect("poses");
    assert!((440..=500).contains(&poses), "{poses} poses");
    let m = r["outages"][0]["max_error_max_m"]
        .as_f64()
        .expect("max error");
    assert!(m <= 5.0, "joined at 10 s: {m} m in the outage");
}

/// The IMU grade and `mount: auto` from an open request (or the server's defaults) reach
/// the session, and its status says what it estimated; a bad grade is refused by name.
#[test]
fn imu_grade_and_mount_auto_reach_the_status() {
    let server = start(&["--default-imu-grade", "automotive"]);
    let drive = fixture("sim-s21-000");
    let mut open = open_for_drive(&drive.meta, "auto-mount", "kinematic", 0.0);
    open.imu_grade = "phone".into();
    let e = rt()
        .block_on(async {
            let mut client = LocalizationClient::connect(server.grpc.clone())
                .await
                .expect("connect");
            client.create_session(open.clone()).await
        })
        .expect_err("an unknown grade");
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("imu_grade"), "{}", e.message());

    // mount: auto over gRPC, the grade left to the server's default
    open.imu_grade = String::new();
    let imu = open.imu.as_mut().expect("imu");
    imu.auto = true;
    imu.rpy_rad = None;
    let answers = rt().block_on(stream(&server.grpc, open, batches(&drive, (0.0, 0.0))));
    let status = answers
        .iter()
        .rev()
        .find_map(|a| match a {
            server_message::Message::Poses(p) => p.poses.last().and_then(|p| p.status.clone()),
            _ => None,
        })
        .expect("a status");
    assert_eq!(status.imu_grade, "automotive");
    // the mount is known once the car has driven off: the filter starts in motion
    assert_eq!(status.start, "in_motion");
    assert_eq!(status.gnss_resets, 0);
    assert!(status.imu_mount_estimated);
    let rpy = status.imu_rpy_rad.expect("the estimated mount");
    let truth = drive
        .meta
        .mounts
        .imu
        .as_ref()
        .and_then(|m| m.rpy_rad)
        .expect("mount");
    for (k, (e, t)) in [rpy.x, rpy.y, rpy.z].iter().zip(truth).enumerate() {
        assert!((e - t).abs() < 0.3f64.to_radians(), "axis {k}: {e} vs {t}");
    }
    assert!(
        status.onboard_delay_known && status.onboard_delay_s > 0.0,
        "{status:?}"
    );
    assert!(
        status.since_gnss_s >= 0.0 && status.since_gnss_s < 0.2,
        "{status:?}"
    );

    // and over REST
    let http = &server.http;
    let agent = common::answering_agent();
    let post = |body: serde_json::Value| {
        let mut r = agent
            .post(&format!("{http}/v1/sessions"))
            .send_json(&body)
            .expect("post");
        let code = r.status().as_u16();
        (code, r.body_mut().read_to_string().unwrap_or_default())
    };
    let (code, text) = post(serde_json::json!({"vehicle_id": "rest-grade", "imu_grade": "phone"}));
    assert_eq!(code, 400, "{text}");
    assert!(text.contains("imu_grade"), "{text}");
    let (code, text) = post(
        serde_json::json!({"vehicle_id": "rest-grade", "velocity_source": "none",
                                      "imu_grade": "consumer", "imu": {"auto": true}}),
    );
    assert_eq!(code, 201, "{text}");
}

/// The last pose's status of a stream's answers.
fn last_status(answers: &[server_message::Message]) -> pb::Status {
    answers
        .iter()
        .rev()
        .find_map(|a| match a {
            server_message::Message::Poses(p) => p.poses.last().and_then(|p| p.status.clone()),
            _ => None,
        })
        .expect("a status")
}

/// The first pose's status of a stream's answers.
fn first_status(answers: &[server_message::Message]) -> pb::Status {
    answers
        .iter()
        .find_map(|a| match a {
            server_message::Message::Poses(p) => p.poses.first().and_then(|p| p.status.clone()),
            _ => None,
        })
        .expect("a status")
}

#[test]
fn a_vehicles_next_session_starts_from_what_its_last_one_learned() {
    let server = start(&[]);
    let drive = fixture("sim-s21-000");
    let all = batches(&drive, (0.0, 0.0));
    let agent = common::answering_agent();
    let get = |vehicle: &str| {
        let mut r = agent
            .get(&format!(
                "{}/v1/vehicles/{vehicle}/calibration",
                server.http
            ))
            .call()
            .expect("get");
        let code = r.status().as_u16();
        let body: serde_json::Value =
            serde_json::from_str(&r.body_mut().read_to_string().expect("body")).expect("json");
        (code, body)
    };
    // nothing learned yet: not found, naming the field
    let (code, body) = get("cal-1");
    assert_eq!(code, 404, "{body}");
    assert_eq!(body["error"]["field"], "vehicle_id", "{body}");
    rt().block_on(async {
        let mut client = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        let vehicle = |id: &str| pb::VehicleRef {
            vehicle_id: id.into(),
        };
        let e = client
            .get_vehicle_calibration(vehicle("cal-1"))
            .await
            .expect_err("nothing learned");
        assert_eq!(e.code(), tonic::Code::NotFound);

        // the whole two-minute drive with GNSS
        let first = stream(
            &server.grpc,
            open_for_drive(&drive.meta, "cal-1", "kinematic", 0.0),
            all.clone(),
        )
        .await;
        let Some(server_message::Message::Opened(a)) = first.first() else {
            panic!("not opened")
        };
        let learned = last_status(&first);
        assert!(!learned.calibrated, "a first session starts from nothing");
        // while it is live its calibration is readable already
        let live = client
            .get_vehicle_calibration(vehicle("cal-1"))
            .await
            .expect("live")
            .into_inner();
        client
            .close_session(pb::SessionRef {
                session_id: a.session_id.clone(),
            })
            .await
            .expect("close");
        let c = client
            .get_vehicle_calibration(vehicle("cal-1"))
            .await
            .expect("stored")
            .into_inner();
        assert_eq!(
            c, live,
            "the stored calibration is the live one's at its close"
        );
        assert_eq!(c.vehicle_id, "cal-1");
        let k = c
            .sources
            .iter()
            .find(|s| s.source == "kinematic")
            .expect("the kinematic source's");
        let duration = drive.samples().last().map(|s| s.t()).expect("samples");
        assert!(k.seconds >= 60.0 && k.seconds <= duration, "{k:?}");
        // the filter's own scale at the drive's last velocity update (a fix after it
        // moves it by a sliver of its sigma), and a bias and noise learned
        assert!(
            (k.scale - learned.velocity_scale).abs() < 0.1 * k.scale_std,
            "{k:?} {learned:?}"
        );
        assert!(k.scale_std > 0.0 && k.scale_std < 0.02, "{k:?}");
        for v in [
            k.bias_x_std_mps,
            k.bias_y_std_mps,
            k.noise_ratio_x,
            k.noise_ratio_y,
        ] {
            assert!(v.is_finite() && v > 0.0, "{k:?}");
        }

        // the same over REST
        let (code, body) = get("cal-1");
        assert_eq!(code, 200, "{body}");
        assert_eq!(
            body,
            serde_json::to_value(&c).expect("json"),
            "REST answers the gRPC message, field for field"
        );
        assert_eq!(
            body["sources"][0]["noise_ratio_y"].as_f64(),
            Some(k.noise_ratio_y)
        );

        // the vehicle's next session starts from it: the filter's scale where the last
        // one left it (the car stands when the filter starts: nothing moves the scale),
        // its sigma no more than the source's prior
        let second = stream(
            &server.grpc,
            open_for_drive(&drive.meta, "cal-1", "kinematic", 0.0),
            all[..700].to_vec(),
        )
        .await;
        let start = first_status(&second);
        assert!(start.calibrated, "{start:?}");
        assert_eq!(start.velocity_scale, k.scale);
        assert!(
            start.velocity_scale_std > k.scale_std && start.velocity_scale_std <= 0.02,
            "{start:?}"
        );
        let Some(server_message::Message::Opened(b)) = second.first() else {
            panic!("not opened")
        };
        client
            .close_session(pb::SessionRef {
                session_id: b.session_id.clone(),
            })
            .await
            .expect("close");
        // 70 s, most of them standing (the filter starts at 52 s), learn nothing new:
        // the stored one stays
        let again = client
            .get_vehicle_calibration(vehicle("cal-1"))
            .await
            .expect("stored")
            .into_inner();
        let kept = again.sources.iter().find(|s| s.source == "kinematic");
        assert_eq!(kept.map(|s| s.seconds), Some(k.seconds));

        // a vehicle whose tyres changed asks for a fresh start
        let mut fresh = open_for_drive(&drive.meta, "cal-1", "kinematic", 0.0);
        fresh.fresh_calibration = true;
        let third = stream(&server.grpc, fresh, all[..700].to_vec()).await;
        let start = first_status(&third);
        assert!(!start.calibrated, "{start:?}");
        assert_eq!(start.velocity_scale, 0.0);
        // another vehicle never sees it
        let e = client
            .get_vehicle_calibration(vehicle("cal-2"))
            .await
            .expect_err("another vehicle");
        assert_eq!(e.code(), tonic::Code::NotFound);
    });
}

#[test]
fn a_clock_that_jumps_is_refused_and_a_vehicle_whose_clock_restarted_opens_fresh() {
    let server = start(&[]);
    let drive = fixture("sim-s21-001");
    let all = batches(&drive, (0.0, 0.0));
    rt().block_on(async {
        let mut live = kinematic_stream(&server, &drive, "clock").await;
        for b in &all[..300] {
            live.send(b.clone()).await;
        }
        // one sample at t = 1e6 s (an attacker's, or a clock that jumped): refused, naming
        // the field, and the vehicle's own batches go on being taken
        let mut jump = all[300].clone();
        jump.imu.truncate(1);
        jump.imu[0].t = 1e6;
        match live.send(jump).await {
            server_message::Message::Rejected(r) => {
                assert_eq!(r.field, "samples.imu[0].t", "{r:?}");
                assert!(r.reason.contains("max_time_jump_s"), "{r:?}");
            }
            other => panic!("expected a rejection, got {other:?}"),
        }
        for (k, absurd) in [1e300, -2e10].into_iter().enumerate() {
            let mut b = all[300].clone();
            b.imu[k].t = absurd;
            match live.send(b).await {
                server_message::Message::Rejected(r) => {
                    assert_eq!(r.field, format!("samples.imu[{k}].t"), "{r:?}")
                }
                other => panic!("expected a rejection of t = {absurd}, got {other:?}"),
            }
        }
        let mut last = None;
        for b in &all[300..600] {
            match live.send(b.clone()).await {
                server_message::Message::Poses(p) => last = p.poses.last().cloned(),
                other => panic!("the vehicle's own batch was refused: {other:?}"),
            }
        }
        let last = last.expect("poses");
        let p = last.position_enu.expect("position");
        let truth =
            driftless::eval::truth_position_at(drive.truth.as_deref().expect("truth"), last.t);
        let err = ((p.x - truth.x).powi(2) + (p.y - truth.y).powi(2)).sqrt();
        assert!(err < 5.0, "{err} m off after the refused jump");

        // the ECU reboots: its clock starts again from the drive's beginning. The live
        // session refuses it as late (further back than a resend could be); an open with
        // `fresh` replaces the session
        let id = live.opened.session_id.clone();
        match live.send(all[0].clone()).await {
            server_message::Message::Rejected(r) => assert!(
                r.reason.contains("before the last applied sample") && r.reason.contains("fresh"),
                "{r:?}"
            ),
            other => panic!("expected late, got {other:?}"),
        }
        let resumed = Live::open(
            &server.grpc,
            open_for_drive(&drive.meta, "clock", "kinematic", 0.0),
        )
        .await;
        assert!(resumed.opened.resumed);
        assert_eq!(resumed.opened.session_id, id);
        let mut open = open_for_drive(&drive.meta, "clock", "kinematic", 0.0);
        open.fresh = true;
        let mut fresh = Live::open(&server.grpc, open).await;
        assert!(!fresh.opened.resumed);
        assert_ne!(fresh.opened.session_id, id);
        for b in &all[..100] {
            assert!(
                matches!(
                    fresh.send(b.clone()).await,
                    server_message::Message::Poses(_)
                ),
                "the restarted clock is taken"
            );
        }
        let mut client = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        let e = client
            .get_session(pb::SessionRef { session_id: id })
            .await
            .expect_err("the old session is closed");
        assert_eq!(e.code(), tonic::Code::NotFound);
    });
}

#[test]
fn snapshots_are_signed_bound_to_their_vehicle_and_load_on_a_replica_sharing_the_key() {
    let dir = tempfile::tempdir().expect("tempdir");
    let keys = dir.path().join("snapshot.keys");
    std::fs::write(
        &keys,
        format!("# rotated\n{}\n{}\n", "5a".repeat(32), "a5".repeat(32)),
    )
    .expect("keys");
    let old_only = dir.path().join("old.keys");
    std::fs::write(&old_only, "a5".repeat(32)).expect("keys");
    let key_args = |p: &Path| vec!["--snapshot-keys-file".to_string(), p.display().to_string()];
    let a = start(
        &key_args(&keys)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    let b = start(
        &key_args(&keys)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    let old = start(
        &key_args(&old_only)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    let stranger = start(&[]);
    let drive = fixture("sim-s21-000");
    let all = batches(&drive, (0.0, 0.0));
    rt().block_on(async {
        let first = stream(
            &a.grpc,
            open_for_drive(&drive.meta, "snap-1", "kinematic", 0.0),
            all[..400].to_vec(),
        )
        .await;
        let Some(server_message::Message::Opened(info)) = first.first() else {
            panic!("not opened")
        };
        assert_eq!(
            info.session_id.len(),
            33,
            "128 random bits: {}",
            info.session_id
        );
        let mut client = LocalizationClient::connect(a.grpc.clone())
            .await
            .expect("connect");
        let snapshot = client
            .get_session(pb::SessionRef {
                session_id: info.session_id.clone(),
            })
            .await
            .expect("get")
            .into_inner()
            .snapshot;
        let open_with = |vehicle: &str, bytes: Vec<u8>| {
            let mut o = open_for_drive(&drive.meta, vehicle, "kinematic", 0.0);
            o.snapshot = bytes;
            o
        };
        let refused = |url: String, open: pb::OpenSession| async move {
            let mut c = LocalizationClient::connect(url).await.expect("connect");
            let e = c.create_session(open).await.expect_err("refused");
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.message().starts_with("snapshot: "), "{}", e.message());
            e.message().to_string()
        };
        // another vehicle's snapshot
        let m = refused(b.grpc.clone(), open_with("snap-2", snapshot.clone())).await;
        assert!(m.contains("another vehicle"), "{m}");
        // a server with a key of its own
        let m = refused(stranger.grpc.clone(), open_with("snap-1", snapshot.clone())).await;
        assert!(m.contains("signature"), "{m}");
        // forged: the feed's newest time moved (any byte of the body breaks the MAC)
        let text = String::from_utf8(snapshot.clone()).expect("utf-8");
        let forged = text.replacen("\"newest\":", "\"newest\":1", 1);
        assert_ne!(forged, text);
        let m = refused(b.grpc.clone(), open_with("snap-1", forged.into_bytes())).await;
        assert!(m.contains("signature"), "{m}");
        // a rotation: the new key signs, so a server that holds only the old one
        // refuses the new snapshots, while the old server's still load on the new ones
        let m = refused(old.grpc.clone(), open_with("snap-1", snapshot.clone())).await;
        assert!(m.contains("signature"), "{m}");
        let before = stream(
            &old.grpc,
            open_for_drive(&drive.meta, "snap-old", "kinematic", 0.0),
            all[..200].to_vec(),
        )
        .await;
        let Some(server_message::Message::Opened(o)) = before.first() else {
            panic!("not opened")
        };
        let old_snapshot = LocalizationClient::connect(old.grpc.clone())
            .await
            .expect("connect")
            .get_session(pb::SessionRef {
                session_id: o.session_id.clone(),
            })
            .await
            .expect("get")
            .into_inner()
            .snapshot;
        LocalizationClient::connect(b.grpc.clone())
            .await
            .expect("connect")
            .create_session(open_with("snap-old", old_snapshot))
            .await
            .expect("the old key is still accepted");
        // and the replica sharing the key continues the session
        let rest = stream(
            &b.grpc,
            open_with("snap-1", snapshot.clone()),
            all[400..].to_vec(),
        )
        .await;
        assert!(
            rest.iter()
                .any(|m| matches!(m, server_message::Message::Poses(p) if !p.poses.is_empty())),
            "the replica continues the session"
        );
        assert!(
            !rest
                .iter()
                .any(|m| matches!(m, server_message::Message::Rejected(_))),
            "{rest:?}"
        );
    });
}

#[test]
fn open_requests_are_range_checked_and_errors_neither_echo_nor_leak() {
    let server = start(&["--max-message-bytes", "65536"]);
    let drive = fixture("sim-s21-001");
    rt().block_on(async {
        let mut client = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        let shared = client.clone();
        let refused = |open: pb::OpenSession| {
            let mut c = shared.clone();
            async move {
                let e = c.create_session(open).await.expect_err("refused");
                assert_eq!(e.code(), tonic::Code::InvalidArgument, "{}", e.message());
                e.message().to_string()
            }
        };
        let base = || open_for_drive(&drive.meta, "checked", "kinematic", 0.0);
        let mut o = base();
        o.gnss_antenna = Some(pb::Mount {
            position_m: Some(pb::Vector3 {
                x: 0.0,
                y: 0.0,
                z: 1.0,
            }),
            rpy_rad: Some(pb::Vector3 {
                x: 0.0,
                y: 3.0,
                z: 0.0,
            }),
            auto: false,
        });
        assert!(refused(o).await.starts_with("gnss_antenna.rpy_rad"));
        let mut o = base();
        o.gnss_antenna = Some(pb::Mount {
            position_m: Some(pb::Vector3 {
                x: 0.0,
                y: 0.0,
                z: 25.0,
            }),
            ..Default::default()
        });
        assert!(refused(o).await.starts_with("gnss_antenna.position_m"));
        for id in ["car\u{202e}1", "car\n1", "car\0", &"v".repeat(129)] {
            let mut o = base();
            o.vehicle_id = id.to_string();
            assert!(refused(o).await.starts_with("vehicle_id"), "{id:?}");
        }
        let mut o = base();
        o.origin = Some(pb::Origin {
            lat_deg: 48.0,
            lon_deg: 11.0,
            alt_m: 1e300,
        });
        assert!(refused(o).await.starts_with("origin"));
        // an unknown bundle: named, the server's folders not
        let mut o = open_for_drive(&drive.meta, "checked", "evc-mamba", 0.0);
        o.model = "nope".into();
        let m = refused(o).await;
        assert!(m.contains("\"nope\"") || m.contains("nope"), "{m}");
        assert!(!m.contains('/'), "a server path in {m}");
        // ids of any length are not echoed whole
        let long = "x".repeat(10_000);
        let e = client
            .get_session(pb::SessionRef { session_id: long })
            .await
            .expect_err("unknown");
        assert_eq!(e.code(), tonic::Code::NotFound);
        assert!(e.message().len() < 200, "{} bytes", e.message().len());
        let mut o = base();
        o.velocity_source = "y".repeat(10_000);
        let m = refused(o).await;
        assert!(m.len() < 400, "{} bytes", m.len());
    });

    // REST: JSON only, and every 4xx answers the JSON error body
    let agent = common::answering_agent();
    let send = |method: &str, path: &str, content_type: Option<&str>, body: &str| {
        let url = format!("{}{path}", server.http);
        let mut req = ureq::http::Request::builder().method(method).uri(url);
        if let Some(ct) = content_type {
            req = req.header("content-type", ct);
        }
        let mut r = agent
            .run(req.body(body.to_string()).expect("request"))
            .expect("answer");
        let code = r.status().as_u16();
        let json: serde_json::Value =
            serde_json::from_str(&r.body_mut().read_to_string().unwrap_or_default())
                .unwrap_or(serde_json::Value::Null);
        (code, json)
    };
    let open = r#"{"vehicle_id": "rest-checked"}"#;
    for ct in [Some("text/plain"), Some("application/xml"), None] {
        let (code, json) = send("POST", "/v1/sessions", ct, open);
        assert_eq!(code, 415, "{ct:?}: {json}");
        assert_eq!(json["error"]["field"], "content-type", "{json}");
    }
    let (code, json) = send(
        "POST",
        "/v1/sessions",
        Some("application/json; charset=utf-8"),
        open,
    );
    assert_eq!(code, 201, "{json}");
    let (code, json) = send("PUT", "/v1/sessions", Some("application/json"), open);
    assert_eq!(
        (code, json["error"]["field"].as_str()),
        (405, Some("method")),
        "{json}"
    );
    let big = format!("{{\"vehicle_id\": \"{}\"}}", "b".repeat(70_000));
    let (code, json) = send("POST", "/v1/sessions", Some("application/json"), &big);
    assert_eq!(
        (code, json["error"]["field"].as_str()),
        (413, Some("body")),
        "{json}"
    );
    let (code, json) = send(
        "POST",
        "/v1/sessions",
        Some("application/json"),
        r#"{"vehicle_id": "r", "imu": {"position_m": [1, 2, 3, 4]}}"#,
    );
    assert_eq!(code, 400, "{json}");
    assert_eq!(json["error"]["field"], "imu.position_m", "{json}");
    assert!(
        json["error"]["reason"]
            .as_str()
            .is_some_and(|r| r.contains("expected 3 numbers (x, y, z), got 4")),
        "{json}"
    );
    let (code, json) = send(
        "POST",
        "/v1/sessions",
        Some("application/json"),
        r#"{"vehicle_id": "r", "gnss_antenna": {"rpy_rad": [0, 1, 0]}}"#,
    );
    assert_eq!(code, 400, "{json}");
    assert_eq!(json["error"]["field"], "gnss_antenna.rpy_rad", "{json}");
    // what gRPC reads from an unset field, written out: unknown, the default, left out
    let (code, json) = send(
        "POST",
        "/v1/sessions",
        Some("application/json"),
        r#"{"vehicle_id": "rest-zeros", "gravity_mps2": 0,
            "vehicle": {"steering_ratio": 0, "track_rear_m": 0},
            "gnss_antenna": {"position_m": [0, 0, 1], "rpy_rad": [0, 0, 0], "auto": false}}"#,
    );
    assert_eq!(code, 201, "{json}");
    // a client's strings are not echoed whole: a value of the wrong type, an unknown key
    for body in [
        format!(
            r#"{{"vehicle_id": "r", "output_rate_hz": "{}"}}"#,
            "z".repeat(30_000)
        ),
        format!(r#"{{"vehicle_id": "r", "{}": 1}}"#, "k".repeat(30_000)),
    ] {
        let (code, json) = send("POST", "/v1/sessions", Some("application/json"), &body);
        assert_eq!(code, 400, "{json}");
        let e = json["error"].to_string();
        assert!(e.len() < 600, "{} bytes: {e}", e.len());
    }
    // the source named as the gRPC answer names it
    let (code, json) = send(
        "POST",
        "/v1/sessions",
        Some("application/json"),
        r#"{"vehicle_id": "r", "velocity_source": "bogus"}"#,
    );
    assert_eq!(code, 400, "{json}");
    assert_eq!(json["error"]["field"], "velocity_source", "{json}");
}

#[test]
fn a_fresh_server_lists_every_metric_and_counts_calls_by_status() {
    let server = start(&[]);
    let agent = common::answering_agent();
    let metrics = || common::metrics_text(&server.http);
    let fresh = metrics();
    for line in [
        "# HELP driftless_grpc_requests_total",
        "# HELP driftless_rejected_batches_total",
        "# HELP driftless_sessions",
        "driftless_rejected_batches_total{reason=\"time_jump\"} 0",
        "driftless_grpc_requests_total{method=\"CreateSession\",code=\"Ok\"} 0",
        "driftless_sessions 0",
    ] {
        assert!(fresh.contains(line), "{line} missing from\n{fresh}");
    }
    let drive = fixture("sim-s21-001");
    rt().block_on(async {
        let mut c = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        c.create_session(open_for_drive(&drive.meta, "m-1", "none", 0.0))
            .await
            .expect("open");
        let _ = c
            .get_session(pb::SessionRef {
                session_id: "nope".into(),
            })
            .await
            .expect_err("unknown");
    });
    let r = agent
        .post(&format!("{}/v1/sessions", server.http))
        .header("content-type", "application/json")
        .send(r#"{"vehicle_id": "m-2", "velocity_source": "none"}"#)
        .expect("post");
    assert_eq!(r.status().as_u16(), 201);
    let after = metrics();
    for line in [
        "driftless_grpc_requests_total{method=\"CreateSession\",code=\"Ok\"} 1",
        "driftless_grpc_requests_total{method=\"GetSession\",code=\"NotFound\"} 1",
        "driftless_http_requests_total{route=\"/v1/sessions\",method=\"POST\",status=\"201\"} 1",
        "driftless_sessions 2",
    ] {
        assert!(after.contains(line), "{line} missing from\n{after}");
    }
}

/// A client that sends its headers and then trickles its body, or stops halfway, is
/// answered 408 at `http_body_timeout_s` and its connection closed; one that sends its
/// body in time is served on the same kind of connection.
#[test]
fn a_rest_body_that_does_not_all_arrive_in_time_is_answered_408() {
    use std::io::{Read, Write};
    let server = start(&["--http-body-timeout-s", "0.5"]);
    let addr = server.http.trim_start_matches("http://").to_string();
    let request = |body: &str, declared: usize| {
        format!(
            "POST /v1/sessions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\
             Content-Length: {declared}\r\n\r\n{body}"
        )
    };
    let answer = |tcp: &mut std::net::TcpStream| {
        tcp.set_read_timeout(Some(std::time::Duration::from_secs(10)))
            .expect("timeout");
        let mut text = String::new();
        // to the end: the server closes the connection after its answer (a read that
        // times out instead is an error)
        tcp.read_to_string(&mut text)
            .expect("the connection closed after the answer");
        text
    };
    // half a body, then nothing
    let whole = r#"{"vehicle_id": "slow-1", "velocity_source": "none"}"#;
    // (the client waits 10 s, twenty times the deadline: an answer is the server's)
    let mut tcp = std::net::TcpStream::connect(&addr).expect("connect");
    tcp.write_all(request(&whole[..20], whole.len()).as_bytes())
        .expect("send");
    let text = answer(&mut tcp);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("\"field\":\"body\""), "{text}");
    assert!(text.contains("http_body_timeout_s"), "{text}");
    // a trickle that keeps sending, a byte every 0.1 s, is no way around it
    let mut tcp = std::net::TcpStream::connect(&addr).expect("connect");
    tcp.write_all(request("", whole.len()).as_bytes())
        .expect("send");
    for b in whole.as_bytes()[..10].iter() {
        if tcp.write_all(&[*b]).is_err() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    assert!(answer(&mut tcp).starts_with("HTTP/1.1 408"));
    // a body sent in time is served, and opens the vehicle anew (201): the late ones
    // opened nothing
    let mut tcp = std::net::TcpStream::connect(&addr).expect("connect");
    tcp.write_all(
        request(whole, whole.len())
            .replace("HTTP/1.1\r\n", "HTTP/1.1\r\nConnection: close\r\n")
            .as_bytes(),
    )
    .expect("send");
    let text = answer(&mut tcp);
    assert!(text.starts_with("HTTP/1.1 201"), "{text}");
}

/// The CPU time (s) process `pid` has used so far (Linux: `/proc/PID/stat`, in clock
/// ticks of 1/100 s).
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("stat");
    // the fields after the command's name, which is in parentheses
    let rest = stat.rsplit_once(')').expect("a stat line").1;
    let field = |k: usize| -> f64 {
        rest.split_whitespace()
            .nth(k)
            .and_then(|v| v.parse().ok())
            .expect("a tick count")
    };
    // utime and stime: fields 14 and 15 of the line, 12 and 13 after the name
    (field(11) + field(12)) / 100.0
}

/// Out of file descriptors, a listener pauses between accepts rather than spinning a
/// core (tonic's own loop goes straight on after a failed accept), and serves again once
/// connections close.
#[test]
fn a_server_out_of_file_descriptors_waits_rather_than_spins() {
    let server = common::start_with_open_files(64, &[]);
    let pid = server.child.id();
    let grpc = server.grpc.trim_start_matches("http://").to_string();
    // more connections than the process may hold files: the last ones wait in the backlog
    let held: Vec<_> = (0..100)
        .map(|_| std::net::TcpStream::connect(&grpc).expect("connect"))
        .collect();
    std::thread::sleep(std::time::Duration::from_millis(500));
    let before = cpu_seconds(pid);
    std::thread::sleep(std::time::Duration::from_secs(2));
    let used = cpu_seconds(pid) - before;
    // a loop that spins uses the 2 s whole; one that waits 50 ms between tries, nothing
    assert!(used < 0.5, "{used} s of CPU in 2 s out of descriptors");
    drop(held);
    rt().block_on(async {
        let mut client = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connects again");
        client
            .create_session(pb::OpenSession {
                vehicle_id: "after".into(),
                velocity_source: "none".into(),
                ..Default::default()
            })
            .await
            .expect("served again");
    });
}

/// A port holds at most `max_connections` open: the next connection waits, unanswered,
/// until one closes, and is then served.
#[test]
fn a_port_at_its_most_connections_serves_the_next_once_one_closes() {
    let server = start(&["--max-connections", "2", "--http-header-timeout-s", "60"]);
    let addr = server.http.trim_start_matches("http://").to_string();
    let held: Vec<_> = (0..2)
        .map(|_| std::net::TcpStream::connect(&addr).expect("connect"))
        .collect();
    // (the server accepts in its own time: give it the two first)
    std::thread::sleep(std::time::Duration::from_millis(300));
    let ask = |timeout_s: u64| {
        let agent = ureq::Agent::new_with_config(
            ureq::config::Config::builder()
                .timeout_global(Some(std::time::Duration::from_secs(timeout_s)))
                .build(),
        );
        agent
            .get(&format!("{}/healthz", server.http))
            .call()
            .map(|r| r.status().as_u16())
    };
    assert!(ask(1).is_err(), "a third while two are open");
    drop(held);
    assert_eq!(ask(10).expect("served"), 200, "once they closed");
}

/// `--metrics` moves `/metrics` to a port of its own: the port vehicles reach no longer
/// tells the fleet's numbers (the count of sessions, who was refused and why).
#[test]
fn metrics_on_a_port_of_their_own_are_served_there_alone() {
    let server = start(&["--metrics", "127.0.0.1:0"]);
    let agent = common::answering_agent();
    let own = server.metrics.as_deref().expect("the metrics address");
    let text = common::metrics_text(own);
    assert!(text.contains("# HELP driftless_sessions"), "{text}");
    let mut r = agent
        .get(&format!("{}/metrics", server.http))
        .call()
        .expect("get");
    assert_eq!(r.status().as_u16(), 404, "not on the HTTP port");
    let body: serde_json::Value = r.body_mut().read_json().expect("a JSON error");
    assert!(body["error"]["reason"].is_string(), "{body}");
    // the metrics port serves nothing else
    let r = agent
        .get(&format!("{own}/v1/sessions"))
        .call()
        .expect("get");
    assert_eq!(r.status().as_u16(), 404);
    let r = agent
        .get(&format!("{}/healthz", server.http))
        .call()
        .expect("get");
    assert_eq!(r.status().as_u16(), 200, "the rest of the HTTP port stays");
}

#[test]
fn an_oversize_frame_is_refused_in_band_and_a_silent_stream_is_ended() {
    let server = start(&["--max-message-bytes", "65536", "--stream-idle-s", "1"]);
    let drive = fixture("sim-s21-001");
    let all = batches(&drive, (0.0, 0.0));
    // a batch of about 90 kB: over the limit, under the transport's
    let mut big = all[0].clone();
    let one = big.imu[0];
    big.imu = (0..1500)
        .map(|k| pb::ImuSample {
            t: one.t + 1e-5 * k as f64,
            ..one
        })
        .collect();
    let size = prost::Message::encoded_len(&big);
    assert!(size > 65_536 && size < 2 * 65_536, "{size}");
    rt().block_on(async {
        let mut live = Live::open(
            &server.grpc,
            open_for_drive(&drive.meta, "big", "kinematic", 0.0),
        )
        .await;
        match live.send(big.clone()).await {
            server_message::Message::Rejected(r) => {
                assert_eq!(r.field, "message", "{r:?}");
                assert!(r.reason.contains("max_message_bytes"), "{r:?}");
            }
            other => panic!("expected an in-band refusal, got {other:?}"),
        }
        assert!(
            matches!(
                live.send(all[1].clone()).await,
                server_message::Message::Poses(_)
            ),
            "the stream goes on"
        );
        // far over: the transport gives up on the stream, and says so
        let mut huge = big.clone();
        huge.imu = huge.imu.iter().cycle().take(6000).copied().collect();
        live.tx.send(samples_msg(huge)).await.expect("send");
        let e = live.answers.message().await.expect_err("ended");
        assert_eq!(e.code(), tonic::Code::OutOfRange, "{e}");

        // unary: over the limit is OUT_OF_RANGE too
        let mut c = LocalizationClient::connect(server.grpc.clone())
            .await
            .expect("connect");
        let mut open = open_for_drive(&drive.meta, "big-unary", "kinematic", 0.0);
        open.snapshot = vec![b'x'; 70_000];
        let e = c.create_session(open).await.expect_err("too large");
        assert_eq!(e.code(), tonic::Code::OutOfRange, "{e}");

        // a stream that sends nothing after its open is ended after stream_idle_s
        let mut silent = Live::open(
            &server.grpc,
            open_for_drive(&drive.meta, "silent", "kinematic", 0.0),
        )
        .await;
        let started = std::time::Instant::now();
        let e = silent.answers.message().await.expect_err("ended");
        assert_eq!(e.code(), tonic::Code::DeadlineExceeded, "{e}");
        assert!(started.elapsed() < std::time::Duration::from_secs(10));
    });
}

#[test]
fn a_message_of_more_samples_than_any_may_hold_is_not_decoded() {
    // 150 000 empty samples are 300 kB on the wire, 12 MB decoded: counted first, and
    // the stream ended as for a frame beyond the transport's limit
    let server = start(&[]);
    let drive = fixture("sim-s21-001");
    let all = batches(&drive, (0.0, 0.0));
    rt().block_on(async {
        let mut live = kinematic_stream(&server, &drive, "many").await;
        assert!(matches!(
            live.send(all[0].clone()).await,
            server_message::Message::Poses(_)
        ));
        let many = pb::SampleBatch {
            onboard: vec![Default::default(); 150_000],
            ..Default::default()
        };
        assert!(prost::Message::encoded_len(&many) < 4 << 20);
        live.tx.send(samples_msg(many)).await.expect("send");
        let e = live.answers.message().await.expect_err("ended");
        assert_eq!(e.code(), tonic::Code::OutOfRange, "{e}");
        assert!(
            e.message().starts_with("samples: 150000 in one message"),
            "{e}"
        );
    });
    // nor may a server be set to take batches larger than that
    let e = driftless::server::ServeConfig {
        max_batch_samples: 200_000,
        max_pending_samples: 200_000,
        ..Default::default()
    }
    .check()
    .expect_err("too large");
    assert!(e.to_string().contains("max_batch_samples"), "{e}");
}

#[test]
fn a_client_that_never_finishes_its_headers_is_dropped() {
    use std::io::{Read, Write};
    let server = start(&["--http-header-timeout-s", "1"]);
    let addr = server.http.trim_start_matches("http://").to_string();
    let mut c = std::net::TcpStream::connect(&addr).expect("connect");
    c.set_read_timeout(Some(std::time::Duration::from_secs(20)))
        .expect("timeout");
    c.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .expect("half a request");
    let started = std::time::Instant::now();
    let mut buf = [0u8; 256];
    // the server closes it (with or without a 408) instead of waiting for the rest
    let closed = loop {
        match c.read(&mut buf) {
            Ok(0) => break true,
            Ok(_) => continue,
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => break true,
            Err(_) => break false,
        }
    };
    assert!(closed, "the connection was held");
    assert!(started.elapsed() < std::time::Duration::from_secs(15));
    // a whole request still works
    let mut c = std::net::TcpStream::connect(&addr).expect("connect");
    c.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .expect("request");
    let mut text = String::new();
    c.read_to_string(&mut text).expect("answer");
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
}

#[test]
fn a_car_that_moves_before_its_first_fix_is_answered_aligning_then_with_poses() {
    let server = start(&[]);
    let drive = fixture("sim-s21-000");
    // no GNSS before 70 s: the car stands in a garage and moves off at 48.2 s
    let all = batches(&drive, (0.0, 70.0));
    let first_t = |b: &pb::SampleBatch| b.imu.first().map_or(0.0, |s| s.t);
    rt().block_on(async {
        let mut live = Live::open(
            &server.grpc,
            open_for_drive(&drive.meta, "garage", "kinematic", 0.0),
        )
        .await;
        let (mut aligning, mut first_pose) = (Vec::new(), None);
        for b in all.iter().filter(|b| first_t(b) < 80.0) {
            let server_message::Message::Poses(p) = live.send(b.clone()).await else {
                panic!("a batch refused at {} s", first_t(b))
            };
            if let Some(since) = p.aligning_since_s {
                assert!(p.poses.is_empty(), "a pose while aligning");
                if aligning.len() == 100 {
                    // the live view's fleet table says so too
                    let url = format!("{}/v1/fleet", server.http);
                    let fleet: serde_json::Value = tokio::task::spawn_blocking(move || {
                        let mut r = ureq::get(&url).call().expect("GET /v1/fleet");
                        r.body_mut().read_json().expect("JSON")
                    })
                    .await
                    .expect("fetched");
                    assert_eq!(fleet["rows"][0]["aligning_since"].as_f64(), Some(since));
                    assert!(fleet["rows"][0]["health"].is_null(), "{fleet}");
                }
                aligning.push(since);
            } else if first_pose.is_none() && !p.poses.is_empty() {
                first_pose = Some(p.poses[0].t);
            }
        }
        let since = *aligning
            .first()
            .expect("answered aligning before the first fix");
        assert!(
            aligning.iter().all(|s| *s == since),
            "one start: {aligning:?}"
        );
        assert!((48.0..51.0).contains(&since), "aligning since {since} s");
        // 100 ms batches from the move-off to the first course, a second after 70 s
        assert!(aligning.len() > 150, "{} answers aligning", aligning.len());
        let first = first_pose.expect("poses after the first course");
        assert!((70.0..73.0).contains(&first), "first pose at {first} s");
    });
}
