//! The live view's data against the real server: the fleet table and a vehicle's trace
//! as JSON and as server-sent events, what a vehicle's token may see of them, the bound
//! on open streams, and the page itself (embedded, with its content policy).

use std::io::{BufRead, BufReader, Read};
use std::time::{Duration, Instant};

use driftless::eval::open_spec;
use driftless::server::auth::issue::{TokenSpec, ed25519_keypair, token};
use driftless::server::open_message;
use driftless::session::OpenSpec;
use serde_json::Value;

mod common;
use common::{Live, batches, fixture, rt, start};

fn agent() -> ureq::Agent {
    ureq::Agent::new_with_config(
        ureq::config::Config::builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(30)))
            .build(),
    )
}

/// `GET path` with an optional token: status and JSON body.
fn get(base: &str, path: &str, token: Option<&str>) -> (u16, Value) {
    let mut req = agent().get(&format!("{base}{path}"));
    if let Some(t) = token {
        req = req.header("authorization", &format!("Bearer {t}"));
    }
    let mut r = req.call().expect("GET");
    let code = r.status().as_u16();
    let text = r.body_mut().read_to_string().unwrap_or_default();
    (code, serde_json::from_str(&text).unwrap_or(Value::Null))
}

/// The first `n` events of a server-sent-event stream: (event, data as JSON).
fn events(base: &str, path: &str, token: Option<&str>, n: usize) -> Vec<(String, Value)> {
    let mut req = agent().get(&format!("{base}{path}"));
    if let Some(t) = token {
        req = req.header("authorization", &format!("Bearer {t}"));
    }
    let r = req.call().expect("GET events");
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(
        r.headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok()),
        Some("text/event-stream")
    );
    let mut lines = BufReader::new(r.into_body().into_reader()).lines();
    let mut out = Vec::new();
    let (mut name, mut data) = (String::new(), String::new());
    while out.len() < n {
        let line = lines.next().expect("an event").expect("line");
        if let Some(v) = line.strip_prefix("event:") {
            name = v.trim().to_string();
        } else if let Some(v) = line.strip_prefix("data:") {
            data.push_str(v.trim_start());
        } else if line.is_empty() && !data.is_empty() {
            out.push((
                std::mem::take(&mut name),
                serde_json::from_str(&std::mem::take(&mut data)).expect("event JSON"),
            ));
        }
    }
    out
}

fn f(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} in {v}"))
}

#[test]
fn the_trace_and_the_fleet_table_follow_a_streamed_drive_through_its_outage() {
    let server = start(&[]);
    let drive = fixture("sim-s21-000");
    let outage = (70.0, 100.0);
    let open = open_message(&OpenSpec {
        output_rate_hz: 10.0,
        ..open_spec(&drive.meta, "live-1", "kinematic")
    });
    // the stream stays open: the session lives while the checks run
    let rt = rt();
    let mut live = rt.block_on(Live::open(&server.grpc, open));
    let sid = live.opened.session_id.clone();
    rt.block_on(async {
        for b in batches(&drive, outage) {
            live.send(b).await;
        }
    });

    let (code, trace) = get(&server.http, &format!("/v1/sessions/{sid}/trace"), None);
    assert_eq!(code, 200, "{trace}");
    assert_eq!(trace["vehicle_id"], "live-1");
    assert_eq!(f(&trace, "alert_limit_m"), 1.5);
    let points = trace["points"].as_array().expect("points");
    let t: Vec<f64> = points.iter().map(|p| f(p, "t")).collect();
    // a point every half second of drive time from the first pose to the last
    assert!(t.windows(2).all(|w| w[1] - w[0] >= 0.5 - 1e-9), "{t:?}");
    let span = t.last().copied().unwrap_or(0.0) - t[0];
    assert!(
        points.len() as f64 >= span / 0.5 - 1.0 && points.len() as f64 <= span / 0.5 + 2.0,
        "{} points over {span} s",
        points.len()
    );
    let dr = |p: &Value| p["dead_reckoning"].as_bool().expect("dead_reckoning");
    let sigma = |p: &Value| f(p, "sigma_h");
    let at = |time: f64| {
        points
            .iter()
            .min_by(|a, b| {
                (f(a, "t") - time)
                    .abs()
                    .total_cmp(&(f(b, "t") - time).abs())
            })
            .expect("a point")
    };
    // the outage is dead reckoning (from 1 s after its last fix), GNSS before and after
    assert!(!dr(at(65.0)) && dr(at(72.0)) && dr(at(99.5)) && !dr(at(110.0)));
    assert!(
        sigma(at(99.5)) > 5.0 * sigma(at(69.5)),
        "{} {}",
        sigma(at(69.5)),
        sigma(at(99.5))
    );
    assert!(sigma(at(110.0)) < 0.5 * sigma(at(99.5)));
    for p in points {
        let c: Vec<f64> = p["cov"]
            .as_array()
            .expect("cov")
            .iter()
            .map(|x| x.as_f64().expect("number"))
            .collect();
        // the semi-major axis is that of the covariance sent with it (f32 on the wire)
        let mean = 0.5 * (c[0] + c[2]);
        let major = (mean + (0.25 * (c[0] - c[2]).powi(2) + c[1] * c[1]).sqrt()).sqrt();
        assert!((major - sigma(p)).abs() <= 1e-5 * major.max(1e-3), "{p}");
    }
    let fixes = trace["fixes"].as_array().expect("fixes");
    assert!(!fixes.is_empty());
    assert!(
        fixes
            .iter()
            .all(|x| !(f(x, "t") >= outage.0 && f(x, "t") < outage.1)),
        "a fix in the outage"
    );
    // only what is new after a time
    let (_, later) = get(
        &server.http,
        &format!("/v1/sessions/{sid}/trace?since=110"),
        None,
    );
    assert!(
        later["points"]
            .as_array()
            .expect("points")
            .iter()
            .all(|p| f(p, "t") > 110.0)
    );
    assert!(
        later["fixes"]
            .as_array()
            .expect("fixes")
            .iter()
            .all(|p| f(p, "t") > 110.0)
    );
    for bad in ["since=nan", "since=inf", "since=ten", "until=3"] {
        let (code, e) = get(
            &server.http,
            &format!("/v1/sessions/{sid}/trace?{bad}"),
            None,
        );
        assert_eq!(code, 400, "{bad}: {e}");
        assert_eq!(e["error"]["field"], "since", "{bad}: {e}");
    }
    let (code, e) = get(&server.http, "/v1/sessions/nope/trace", None);
    assert_eq!(
        (code, e["error"]["field"].as_str()),
        (404, Some("session_id"))
    );

    // the fleet table: the same session now, as JSON and as events every second
    let (code, fleet) = get(&server.http, "/v1/fleet", None);
    assert_eq!(code, 200);
    let rows = fleet["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 1);
    let row = &rows[0];
    assert_eq!(row["session_id"], sid.as_str());
    assert_eq!(row["vehicle_id"], "live-1");
    assert_eq!(row["source_in_use"], "kinematic");
    assert_eq!(row["monitor"], "trusted");
    assert_eq!(row["health"], "ok");
    assert_eq!(row["dead_reckoning"], false);
    assert_eq!(f(row, "t"), f(&trace["glance"], "t"));
    assert_eq!(f(row, "sigma_h"), f(&trace["glance"], "sigma_h"));
    let started = Instant::now();
    let got = events(&server.http, "/v1/fleet/events", None, 3);
    assert!(got.iter().all(|(name, data)| name == "fleet"
        && data["n"] == 1
        && data["columns"]["session_id"][0] == sid.as_str()));
    // the event's columns hold the table's row (the vehicle sends no more: only its
    // samples per wall-clock second may have changed)
    let columns = got[0].1["columns"].as_object().expect("columns");
    for (field, value) in row.as_object().expect("row") {
        if field != "samples_per_s" {
            assert_eq!(&columns[field][0], value, "{field}");
        }
    }
    // the first at once, then one a second
    assert!(
        started.elapsed() >= Duration::from_millis(900),
        "{:?}",
        started.elapsed()
    );
    let got = events(
        &server.http,
        &format!("/v1/sessions/{sid}/trace/events"),
        None,
        2,
    );
    assert_eq!(got[0].0, "trace");
    assert_eq!(
        got[0].1["points"].as_array().map(Vec::len),
        Some(points.len())
    );
    // the second has only what is new: nothing, the vehicle is not sending
    assert_eq!(got[1].1["points"].as_array().map(Vec::len), Some(0));
    assert_eq!(got[1].1["restart"], false);

    // a reset voids what a reader has: the next event says so and starts again
    let url = format!("{}/v1/sessions/{sid}/trace/events", server.http);
    let r = agent().get(&url).call().expect("trace events");
    let mut lines = BufReader::new(r.into_body().into_reader()).lines();
    let mut data = || loop {
        let line = lines.next().expect("an event").expect("line");
        if let Some(d) = line.strip_prefix("data:") {
            return serde_json::from_str::<Value>(d.trim_start()).expect("json");
        }
    };
    assert!(!data()["points"].as_array().expect("points").is_empty());
    let mut r = agent()
        .post(&format!("{}/v1/sessions/{sid}/reset", server.http))
        .send_empty()
        .expect("reset");
    assert_eq!(
        r.status().as_u16(),
        200,
        "{}",
        r.body_mut().read_to_string().unwrap_or_default()
    );
    let next = data();
    assert_eq!(next["restart"], true, "{next}");
    assert_eq!(next["points"].as_array().map(Vec::len), Some(0));
    assert_eq!(next["glance"], Value::Null);

    // the page: served from the binary, with a policy that loads nothing from elsewhere
    let mut r = agent()
        .get(&format!("{}/ui/", server.http))
        .call()
        .expect("page");
    assert_eq!(r.status().as_u16(), 200);
    let policy = r.headers()["content-security-policy"]
        .to_str()
        .expect("policy")
        .to_string();
    assert!(policy.contains("default-src 'none'") && policy.contains("script-src 'self'"));
    let html = r.body_mut().read_to_string().expect("html");
    assert!(html.contains("app.js"));
    let r = agent()
        .get(&format!("{}/ui/app.js", server.http))
        .call()
        .expect("js");
    assert!(
        r.headers()["content-type"]
            .to_str()
            .expect("type")
            .starts_with("text/javascript")
    );
    let (code, e) = get(&server.http, "/ui/../Cargo.toml", None);
    assert_eq!(code, 404, "{e}");
}

#[test]
fn with_tokens_a_vehicle_sees_only_its_own_vehicle_and_streams_are_bounded() {
    let dir = tempfile::tempdir().expect("dir");
    let (signing, jwks) = ed25519_keypair("k1").expect("key");
    let jwks_path = dir.path().join("jwks.json");
    std::fs::write(&jwks_path, jwks).expect("jwks");
    let tok = |subject: &str, operator: bool| {
        token(
            &signing,
            &TokenSpec {
                subject,
                ttl_s: 600,
                operator,
                kid: Some("k1"),
                ..Default::default()
            },
        )
        .expect("token")
    };
    let (operator, car_a) = (tok("ops", true), tok("car-a", false));
    let server = start(&["--jwks", jwks_path.to_str().expect("path")]);
    let open = |vehicle: &str| {
        let mut r = agent()
            .post(&format!("{}/v1/sessions", server.http))
            .header("authorization", &format!("Bearer {operator}"))
            .send_json(serde_json::json!({"vehicle_id": vehicle, "velocity_source": "none"}))
            .expect("open");
        assert_eq!(r.status().as_u16(), 201);
        let v: Value =
            serde_json::from_str(&r.body_mut().read_to_string().expect("body")).expect("json");
        v["session_id"].as_str().expect("id").to_string()
    };
    let (a, b) = (open("car-a"), open("car-b"));

    for path in [
        "/v1/fleet",
        "/v1/fleet/events",
        &format!("/v1/sessions/{a}/trace"),
    ] {
        let (code, e) = get(&server.http, path, None);
        assert_eq!(
            (code, e["error"]["field"].as_str()),
            (401, Some("authorization")),
            "{path}"
        );
    }
    let ids = |v: &Value| -> Vec<String> {
        v["rows"]
            .as_array()
            .expect("rows")
            .iter()
            .map(|r| r["session_id"].as_str().expect("id").to_string())
            .collect()
    };
    let (_, all) = get(&server.http, "/v1/fleet", Some(&operator));
    let mut both = vec![a.clone(), b.clone()];
    both.sort();
    let mut seen = ids(&all);
    seen.sort();
    assert_eq!(seen, both);
    let (_, own) = get(&server.http, "/v1/fleet", Some(&car_a));
    assert_eq!(ids(&own), vec![a.clone()]);
    let streamed = events(&server.http, "/v1/fleet/events", Some(&car_a), 2);
    assert!(
        streamed
            .iter()
            .all(|(_, d)| d["n"] == 1 && d["columns"]["session_id"] == serde_json::json!([a]))
    );
    let (code, _) = get(
        &server.http,
        &format!("/v1/sessions/{a}/trace"),
        Some(&car_a),
    );
    assert_eq!(code, 200);
    for path in [
        format!("/v1/sessions/{b}/trace"),
        format!("/v1/sessions/{b}/trace/events"),
    ] {
        let (code, e) = get(&server.http, &path, Some(&car_a));
        assert_eq!(
            (code, e["error"]["field"].as_str()),
            (403, Some("session_id")),
            "{path}"
        );
    }
    // the page's files are not data: no token needed
    let (code, _) = get(&server.http, "/ui/app.css", None);
    assert_eq!(code, 200);

    // a vehicle's token holds a few streams at most: it does not take the operators'
    let stream = |tok: &str, path: &str| {
        agent()
            .get(&format!("{}{path}", server.http))
            .header("authorization", &format!("Bearer {tok}"))
            .call()
            .expect("stream")
    };
    let open_all = |tok: &str, n: usize, path: &dyn Fn(usize) -> String| -> Vec<_> {
        (0..n)
            .map(|k| {
                let r = stream(tok, &path(k));
                assert_eq!(r.status().as_u16(), 200);
                r
            })
            .collect()
    };
    // one more stream is refused 429, saying why
    let refused = |tok: &str, why: &str| {
        let (code, e) = get(&server.http, "/v1/fleet/events", Some(tok));
        assert_eq!(code, 429, "{e}");
        assert!(
            e["error"]["reason"]
                .as_str()
                .is_some_and(|r| r.contains(why)),
            "{e}"
        );
    };
    let mine = open_all(
        &car_a,
        driftless::server::live::MAX_WATCHERS_PER_VEHICLE,
        &|k| {
            if k % 2 == 0 {
                "/v1/fleet/events".to_string()
            } else {
                format!("/v1/sessions/{a}/trace/events")
            }
        },
    );
    refused(&car_a, "this vehicle's token");
    assert_eq!(stream(&operator, "/v1/fleet/events").status().as_u16(), 200);
    // vehicles together leave the operators their share
    let per = driftless::server::live::MAX_WATCHERS_PER_VEHICLE;
    let others: Vec<String> = (1..driftless::server::live::MAX_VEHICLE_WATCHERS / per)
        .map(|k| tok(&format!("car-{k}"), false))
        .collect();
    let theirs: Vec<_> = others
        .iter()
        .flat_map(|t| open_all(t, per, &|_| "/v1/fleet/events".to_string()))
        .collect();
    refused(&tok("car-late", false), "vehicles hold");
    assert_eq!(stream(&operator, "/v1/fleet/events").status().as_u16(), 200);
    drop(theirs);
    drop(mine);
    let metrics_text = || common::metrics_text(&server.http);
    // their places come back as the server sees the readers gone
    let deadline = Instant::now() + Duration::from_secs(10);
    while !metrics_text()
        .lines()
        .any(|l| l == "driftless_live_streams 0")
    {
        assert!(Instant::now() < deadline, "the streams' places came back");
        std::thread::sleep(Duration::from_millis(50));
    }

    // at most MAX_WATCHERS streams at once; one more is told to come back
    let held = open_all(&operator, driftless::server::live::MAX_WATCHERS, &|_| {
        "/v1/fleet/events".to_string()
    });
    refused(&operator, "live views");
    let metrics = metrics_text();
    let value = |name: &str| -> f64 {
        metrics
            .lines()
            .find_map(|l| l.strip_prefix(name)?.trim().parse().ok())
            .unwrap_or_else(|| panic!("{name} in {metrics}"))
    };
    let streams = driftless::server::live::MAX_WATCHERS as f64;
    assert_eq!(value("driftless_live_streams "), streams);
    assert!(value("driftless_refusals_total{reason=\"live_watchers\"} ") >= 1.0);
    drop(held);
    // the streams end with their readers: the bound frees again
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let r = agent()
            .get(&format!("{}/v1/fleet/events", server.http))
            .header("authorization", &format!("Bearer {operator}"))
            .call()
            .expect("stream");
        if r.status().as_u16() == 200 {
            let mut first = [0u8; 16];
            let _ = r.into_body().into_reader().read(&mut first);
            break;
        }
        assert!(Instant::now() < deadline, "the bound did not free");
        std::thread::sleep(Duration::from_millis(200));
    }
}
