//! `driftless replay`: streams a recorded drive to a server over gRPC, as N vehicles, in
//! real time or faster, with GNSS cut for outages; reports the drift against the truth
//! and the pose latency (batch sent to its answer received).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use serde::Serialize;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use driftless::drive::Drive;
use driftless::eval::{open_spec, truth_position_at};
use driftless::sensors::Sample;
use driftless::server::proto::{self as pb, client_message, server_message};
use driftless::server::{open_message, wire_batch, wire_batch_after as after};
use driftless::session::OpenSpec;

/// Arguments of `driftless replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The server's gRPC address (`https://` for a server with TLS).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    #[command(flatten)]
    client: super::client::ClientArgs,
    /// Sign each vehicle a token of its own with this Ed25519 key (PKCS#8 PEM, as
    /// `driftless keys token` writes), its subject the vehicle id: a fleet of
    /// vehicles each with its credentials, instead of one `--token` for all.
    #[arg(long, conflicts_with = "token")]
    token_key: Option<PathBuf>,
    /// The key id (`kid`) of `--token-key`'s tokens.
    #[arg(long, requires = "token_key")]
    token_kid: Option<String>,
    /// The drive folder to stream.
    #[arg(long)]
    drive: PathBuf,
    /// Concurrent vehicles, each streaming the drive on its own stream.
    #[arg(long, default_value_t = 1)]
    vehicles: usize,
    /// Drive seconds per wall second; 0: as fast as the server answers.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Velocity source of the sessions.
    #[arg(long, default_value = "evc-mamba")]
    source: String,
    /// GNSS outages as START:DURATION in drive seconds (repeatable, comma-separated).
    #[arg(long, value_delimiter = ',')]
    outage: Vec<String>,
    /// Stream only the first this many seconds of the drive.
    #[arg(long)]
    seconds: Option<f64>,
    /// Start streaming this many seconds into the drive (the vehicle joins in motion);
    /// outage starts stay in seconds from the drive's beginning.
    #[arg(long, default_value_t = 0.0)]
    from: f64,
    /// Drive time per batch (ms).
    #[arg(long, default_value_t = 100.0)]
    batch_ms: f64,
    /// Poses per second asked for.
    #[arg(long, default_value_t = 10.0)]
    output_rate: f64,
    /// Leave each vehicle's first this many drive seconds out of the latency
    /// percentiles (`latency_ms`; `latency_all_ms` keeps them): its connection, its open
    /// and a fleet's simultaneous start are not its steady pose latency.
    #[arg(long, default_value_t = 0.0)]
    warmup_s: f64,
    /// Vehicles start spread over this many seconds (default: one batch): a fleet's
    /// vehicles are not in step, so the work that comes every few seconds of a drive
    /// (the onboard delay's estimate) does not come for all of them at once.
    #[arg(long)]
    stagger_s: Option<f64>,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write every pose's ENU position here (CSV: vehicle, t, x, y, z), to compare a run
    /// with another (`scripts/cluster`).
    #[arg(long)]
    poses: Option<PathBuf>,
    /// Write every batch's answer here (CSV: vehicle, answered at in s since the Unix
    /// epoch, latency in ms), to compare stretches of one run (`scripts/bench-ui`).
    #[arg(long)]
    latencies: Option<PathBuf>,
    /// Keep sent batches this long (drive seconds) behind what the server acknowledged,
    /// to resend after a reconnect, where the server does not say what it stored
    /// (`PoseBatch.stored_t`).
    #[arg(long, default_value_t = 30.0)]
    resend_buffer_s: f64,
    /// Give up on a vehicle that no server took back within this long (s).
    #[arg(long, default_value_t = 60.0)]
    reconnect_timeout_s: f64,
}

#[derive(Debug, Default, Serialize)]
struct VehicleResult {
    vehicle: String,
    poses: usize,
    rejected_batches: usize,
    latencies_ms: Vec<f64>,
    /// Every batch's latency, the warm-up's too.
    latencies_all_ms: Vec<f64>,
    /// Per outage, the maximum horizontal error (m).
    outage_max_error_m: Vec<f64>,
    /// Horizontal RMS error over all poses (m).
    rms_error_m: f64,
    /// Horizontal RMS and maximum error of the poses outside the outages (m).
    tracking_rms_m: f64,
    tracking_max_m: f64,
    /// Streams opened again after the stream failed or the server drained it.
    reconnects: usize,
    /// Each reconnect's time from the failure to the session's answer (s).
    reconnect_s: Vec<f64>,
    /// Samples resent after reconnecting.
    resent_samples: usize,
    /// Samples the server answered as duplicates.
    duplicates: usize,
    /// Samples neither the session it got back had nor this client could resend.
    samples_lost: usize,
    /// The poses' ENU positions `(t, x, y, z)`, for `--poses`.
    #[serde(skip)]
    track: Option<Vec<(f64, f64, f64, f64)>>,
    /// Each answer's wall time (s since the Unix epoch) and latency (ms), for
    /// `--latencies`.
    #[serde(skip)]
    answers: Option<Vec<(f64, f64)>>,
}

#[derive(Debug, Serialize)]
struct Report {
    drive: String,
    vehicles: usize,
    source: String,
    speed: f64,
    poses: usize,
    rejected_batches: usize,
    /// After each vehicle's first `warmup_s`.
    latency_ms: Percentiles,
    warmup_s: f64,
    /// Every batch.
    latency_all_ms: Percentiles,
    outages: Vec<OutageReport>,
    rms_error_m: f64,
    /// Horizontal error while GNSS was sent (m): RMS over every vehicle's poses, maximum.
    tracking_rms_m: f64,
    tracking_max_m: f64,
    /// Streams opened again (a failed stream, a draining server), over all vehicles.
    reconnects: usize,
    /// Time from a stream's failure to its session's answer (s).
    reconnect_s: Percentiles,
    resent_samples: usize,
    duplicates: usize,
    samples_lost: usize,
    wall_s: f64,
    /// Per vehicle: its reconnects, their times (s), the samples it lost.
    per_vehicle: Vec<VehicleContinuity>,
}

#[derive(Debug, Serialize)]
struct VehicleContinuity {
    vehicle: String,
    reconnects: usize,
    reconnect_s: Vec<f64>,
    samples_lost: usize,
    duplicates: usize,
}

#[derive(Debug, Serialize)]
struct Percentiles {
    p50: f64,
    p90: f64,
    p99: f64,
    max: f64,
}

#[derive(Debug, Serialize)]
struct OutageReport {
    start_s: f64,
    duration_s: f64,
    max_error_mean_m: f64,
    max_error_max_m: f64,
}

fn parse_outages(specs: &[String], t0: f64) -> anyhow::Result<Vec<(f64, f64)>> {
    specs
        .iter()
        .map(|s| {
            let (a, d) = s
                .split_once(':')
                .with_context(|| format!("--outage {s:?}: START:DURATION"))?;
            let (a, d): (f64, f64) = (
                a.parse()
                    .with_context(|| format!("--outage {s:?}: START"))?,
                d.parse()
                    .with_context(|| format!("--outage {s:?}: DURATION"))?,
            );
            anyhow::ensure!(
                a >= 0.0 && d > 0.0,
                "--outage {s:?}: START >= 0, DURATION > 0"
            );
            Ok((t0 + a, t0 + a + d))
        })
        .collect()
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn samples_in(b: &pb::SampleBatch) -> usize {
    b.imu.len() + b.onboard.len() + b.gnss.len() + b.external_velocity.len()
}

/// One vehicle's open stream.
struct Link {
    tx: mpsc::Sender<pb::ClientMessage>,
    answers: tonic::Streaming<pb::ServerMessage>,
}

/// Opens the vehicle's stream: its session (resumed here, or loaded from the session
/// store by another replica) and the time it acknowledges.
async fn connect(
    client: &mut super::client::Client,
    open: &pb::OpenSession,
    id: &str,
) -> anyhow::Result<(Link, pb::SessionInfo)> {
    let (tx, rx) = mpsc::channel(16);
    tx.send(pb::ClientMessage {
        message: Some(client_message::Message::Open(open.clone())),
    })
    .await?;
    let mut request = tonic::Request::new(ReceiverStream::new(rx));
    // a gateway routes a vehicle's streams by it (consistent hashing, deploy/haproxy.cfg)
    request.metadata_mut().insert(
        "x-vehicle-id",
        id.parse().context("the vehicle id is not a header value")?,
    );
    let mut answers = client.stream(request).await?.into_inner();
    match answers.message().await? {
        Some(pb::ServerMessage {
            message: Some(server_message::Message::Opened(info)),
        }) => Ok((Link { tx, answers }, info)),
        other => anyhow::bail!("{id}: the server did not open the session: {other:?}"),
    }
}

/// What a vehicle keeps of its poses for the report.
struct Scoring<'a> {
    truth: &'a [driftless::drive::TruthSample],
    outages: &'a [(f64, f64)],
    sq: f64,
    track_sq: f64,
    track_n: usize,
}

impl Scoring<'_> {
    fn pose(&mut self, r: &mut VehicleResult, pose: &pb::Pose) {
        r.poses += 1;
        let Some(pos) = &pose.position_enu else {
            return;
        };
        if let Some(out) = &mut r.track {
            out.push((pose.t, pos.x, pos.y, pos.z));
        }
        if self.truth.is_empty() {
            return;
        }
        let tr = truth_position_at(self.truth, pose.t);
        let e = (pos.x - tr.x).hypot(pos.y - tr.y);
        self.sq += e * e;
        let mut in_outage = false;
        for (k, (a, b)) in self.outages.iter().enumerate() {
            if pose.t >= *a && pose.t <= *b {
                in_outage = true;
                r.outage_max_error_m[k] = r.outage_max_error_m[k].max(e);
            }
        }
        if !in_outage {
            self.track_sq += e * e;
            self.track_n += 1;
            r.tracking_max_m = r.tracking_max_m.max(e);
        }
    }
}

/// Streams one vehicle's batches in real time (or faster). When its stream fails or the
/// server drains it, it opens the session again with backoff and resends, from the
/// batches it keeps, every sample after the time the session it gets back acknowledges
/// (the resume protocol, `docs/service.md`).
async fn vehicle(
    args: Arc<ReplayArgs>,
    drive: Arc<Drive>,
    batches: Arc<Vec<(f64, pb::SampleBatch)>>,
    outages: Arc<Vec<(f64, f64)>>,
    id: String,
    offset: Duration,
) -> anyhow::Result<VehicleResult> {
    use tokio_stream::StreamExt;
    let token = match &args.token_key {
        Some(path) => {
            let pem = std::fs::read_to_string(path)
                .with_context(|| format!("--token-key {}", path.display()))?;
            let spec = driftless::server::auth::issue::TokenSpec {
                subject: &id,
                ttl_s: 3600,
                kid: args.token_kid.as_deref(),
                ..Default::default()
            };
            Some(
                driftless::server::auth::issue::token(&pem, &spec)
                    .map_err(|e| anyhow::anyhow!("--token-key: {e}"))?,
            )
        }
        None => None,
    };
    let mut client = args
        .client
        .client(&args.server, token.as_deref())
        .await?
        .max_decoding_message_size(64 << 20);
    let open = open_message(&OpenSpec {
        output_rate_hz: args.output_rate,
        ..open_spec(&drive.meta, &id, &args.source)
    });
    let (mut link, info) = connect(&mut client, &open, &id).await?;
    let mut session_id = info.session_id;
    let mut r = VehicleResult {
        vehicle: id.clone(),
        outage_max_error_m: vec![0.0; outages.len()],
        track: args.poses.as_ref().map(|_| Vec::new()),
        answers: args.latencies.as_ref().map(|_| Vec::new()),
        ..Default::default()
    };
    let mut score = Scoring {
        truth: drive.truth.as_deref().unwrap_or(&[]),
        outages: &outages,
        sq: 0.0,
        track_sq: 0.0,
        track_n: 0,
    };
    // sent, not yet answered: when, its drive time from the start, resent or not
    let mut inflight: VecDeque<(Instant, f64, bool)> = VecDeque::new();
    // sent and not yet safe (stored by the server, or within --resend-buffer-s of what
    // it acknowledged): what a reconnect resends from; by index into `batches`
    let mut kept: VecDeque<usize> = VecDeque::new();
    // the newest drive time this vehicle can no longer resend
    let mut forgotten: Option<f64> = None;
    let mut acknowledged: Option<f64> = None;
    let start = Instant::now() + offset;
    let t0 = batches.first().map_or(0.0, |b| b.0);
    let mut next = 0;
    loop {
        let done_sending = next >= batches.len();
        if done_sending && inflight.is_empty() {
            // everything answered: the session has it all
            break;
        }
        let due = if done_sending || args.speed <= 0.0 {
            None
        } else {
            Some(start + Duration::from_secs_f64(((batches[next].0 - t0) / args.speed).max(0.0)))
        };
        // an answer, or the time to send the next batch
        let answer = tokio::select! {
            biased;
            a = link.answers.next() => Some(a),
            () = async {
                match due {
                    Some(d) => tokio::time::sleep_until(d.into()).await,
                    None if !done_sending => {}
                    None => std::future::pending().await,
                }
            } => None,
        };
        let failed = match answer {
            None => {
                let (t_end, batch) = &batches[next];
                inflight.push_back((Instant::now(), t_end - t0, false));
                kept.push_back(next);
                next += 1;
                link.tx
                    .send(pb::ClientMessage {
                        message: Some(client_message::Message::Samples(batch.clone())),
                    })
                    .await
                    .err()
                    .map(|_| "the stream closed".to_string())
            }
            Some(Some(Ok(msg))) => {
                if let Some((at, since_start, resent)) = inflight.pop_front()
                    && !resent
                {
                    let ms = at.elapsed().as_secs_f64() * 1e3;
                    r.latencies_all_ms.push(ms);
                    if let Some(a) = &mut r.answers {
                        let now = std::time::SystemTime::now()
                            .duration_since(std::time::UNIX_EPOCH)
                            .map_or(0.0, |d| d.as_secs_f64());
                        a.push((now, ms));
                    }
                    if since_start >= args.warmup_s {
                        r.latencies_ms.push(ms);
                    }
                }
                match msg.message {
                    Some(server_message::Message::Poses(p)) => {
                        for pose in &p.poses {
                            score.pose(&mut r, pose);
                        }
                        r.duplicates += p.duplicates as usize;
                        acknowledged = p.acknowledged_t.or(acknowledged);
                        // what the server keeps safe need not be kept here
                        let safe = p
                            .stored_t
                            .or_else(|| acknowledged.map(|a| a - args.resend_buffer_s));
                        while let Some(&k) = kept.front() {
                            if safe.is_some_and(|s| batches[k].0 <= s) {
                                forgotten = Some(batches[k].0);
                                kept.pop_front();
                            } else {
                                break;
                            }
                        }
                    }
                    Some(server_message::Message::Rejected(rej)) => {
                        r.rejected_batches += 1;
                        tracing::warn!("{}: batch rejected: {}: {}", id, rej.field, rej.reason);
                    }
                    _ => {}
                }
                None
            }
            Some(Some(Err(status))) => Some(format!("{}: {}", status.code(), status.message())),
            Some(None) => Some("the stream ended".to_string()),
        };
        let Some(why) = failed else { continue };
        // reconnect with backoff, then resend what the session does not have
        let lost_at = Instant::now();
        tracing::info!("{id}: {why}: reconnecting");
        let mut wait = Duration::from_millis(50);
        let ack = loop {
            match connect(&mut client, &open, &id).await {
                Ok((l, info)) => {
                    link = l;
                    session_id = info.session_id;
                    break info.acknowledged_t;
                }
                Err(e) => {
                    tracing::debug!("{id}: reconnect: {e:#}");
                    if lost_at.elapsed() > Duration::from_secs_f64(args.reconnect_timeout_s) {
                        anyhow::bail!(
                            "{id}: no server took the session back in {} s: {e:#}",
                            args.reconnect_timeout_s
                        );
                    }
                    tokio::time::sleep(wait).await;
                    wait = (wait * 2).min(Duration::from_secs(1));
                }
            }
        };
        r.reconnects += 1;
        r.reconnect_s.push(lost_at.elapsed().as_secs_f64());
        // what the session lacks and this vehicle can no longer send
        let from = ack.unwrap_or(f64::NEG_INFINITY);
        if let Some(f) = forgotten
            && from < f
        {
            r.samples_lost += batches
                .iter()
                .map(|(_, b)| samples_in(&after(b, from)) - samples_in(&after(b, f)))
                .sum::<usize>();
        }
        acknowledged = ack;
        inflight.clear();
        for &k in &kept {
            let b = after(&batches[k].1, from);
            if samples_in(&b) == 0 {
                continue;
            }
            r.resent_samples += samples_in(&b);
            inflight.push_back((Instant::now(), batches[k].0 - t0, true));
            if link
                .tx
                .send(pb::ClientMessage {
                    message: Some(client_message::Message::Samples(b)),
                })
                .await
                .is_err()
            {
                break;
            }
        }
    }
    drop(link.tx);
    r.rms_error_m = (score.sq / r.poses.max(1) as f64).sqrt();
    r.tracking_rms_m = (score.track_sq / score.track_n.max(1) as f64).sqrt();
    // through a gateway, every call of the vehicle goes where its stream went
    let mut close = tonic::Request::new(pb::SessionRef { session_id });
    close.metadata_mut().insert(
        "x-vehicle-id",
        id.parse().context("the vehicle id is not a header value")?,
    );
    client
        .close_session(close)
        .await
        .with_context(|| format!("{id}: closing the session"))?;
    Ok(r)
}

/// Streams the drive and prints the report.
pub fn run(args: ReplayArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.vehicles >= 1, "--vehicles must be at least 1");
    // a batch under a millisecond is not a vehicle's, and below the spacing of a Unix
    // clock's floats it would never end
    anyhow::ensure!(
        args.batch_ms.is_finite() && (1.0..=60_000.0).contains(&args.batch_ms),
        "--batch-ms must be within 1 .. 60000"
    );
    // 0: as fast as the server answers; otherwise a real-time factor whose waits are
    // durations (a drive of days at 1e-6 would be one)
    anyhow::ensure!(
        args.speed == 0.0 || (args.speed.is_finite() && (1e-3..=1e6).contains(&args.speed)),
        "--speed must be 0 (as fast as answered) or within 0.001 .. 1e6"
    );
    anyhow::ensure!(
        args.warmup_s.is_finite() && args.warmup_s >= 0.0,
        "--warmup-s must be >= 0"
    );
    anyhow::ensure!(
        args.reconnect_timeout_s.is_finite()
            && (0.0..=86_400.0).contains(&args.reconnect_timeout_s),
        "--reconnect-timeout-s must be within 0 .. 86400"
    );
    anyhow::ensure!(
        args.resend_buffer_s.is_finite() && args.resend_buffer_s >= 0.0,
        "--resend-buffer-s must be >= 0"
    );
    anyhow::ensure!(
        args.seconds.is_none_or(|s| s.is_finite() && s > 0.0),
        "--seconds must be > 0"
    );
    let drive = Drive::load(&args.drive)?;
    let samples = drive.samples();
    let t0 = samples.first().map_or(0.0, Sample::t);
    let outages = parse_outages(&args.outage, t0)?;
    // batches of batch_ms of drive time, GNSS left out in the outages
    let width = args.batch_ms / 1e3;
    let mut batches: Vec<(f64, pb::SampleBatch)> = Vec::new();
    anyhow::ensure!(
        args.from.is_finite() && args.from >= 0.0,
        "--from must be >= 0"
    );
    let mut current: Vec<Sample> = Vec::new();
    let first = t0 + args.from;
    let mut end = first + width;
    let stop = args.seconds.map_or(f64::INFINITY, |s| t0 + s);
    for s in samples {
        if s.t() > stop {
            break;
        }
        if s.t() < first {
            continue;
        }
        if let Sample::Gnss(g) = &s
            && outages.iter().any(|(a, b)| g.t >= *a && g.t < *b)
        {
            continue;
        }
        while s.t() > end {
            if !current.is_empty() {
                batches.push((end, wire_batch(&current)));
                current.clear();
            }
            end += width;
        }
        current.push(s);
    }
    if !current.is_empty() {
        batches.push((end, wire_batch(&current)));
    }
    // a replay of nothing would report an empty run as a good one
    anyhow::ensure!(
        !batches.is_empty(),
        "nothing to stream: {} has no samples from --from {} s to --seconds {} (both in \
         seconds from the drive's start)",
        args.drive.display(),
        args.from,
        args.seconds
            .map_or("the end".to_string(), |s| format!("{s} s")),
    );
    let args = Arc::new(args);
    let drive = Arc::new(drive);
    let batches = Arc::new(batches);
    let outage_windows = Arc::new(outages.clone());
    let stagger = args.stagger_s.unwrap_or(args.batch_ms / 1e3);
    anyhow::ensure!(
        stagger.is_finite() && (0.0..=86_400.0).contains(&stagger),
        "--stagger-s must be within 0 .. 86400"
    );
    let started = Instant::now();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let results: Vec<VehicleResult> = rt.block_on(async {
        let mut tasks = Vec::new();
        for k in 0..args.vehicles {
            tasks.push(tokio::spawn(vehicle(
                args.clone(),
                drive.clone(),
                batches.clone(),
                outage_windows.clone(),
                format!("{}-{k}", drive.meta.name),
                Duration::from_secs_f64(stagger * k as f64 / args.vehicles as f64),
            )));
        }
        let mut out = Vec::new();
        for t in tasks {
            out.push(t.await??);
        }
        anyhow::Ok(out)
    })?;
    let percentiles = |pick: fn(&VehicleResult) -> &Vec<f64>| {
        let mut lat: Vec<f64> = results
            .iter()
            .flat_map(|r| pick(r).iter().copied())
            .collect();
        lat.sort_by(f64::total_cmp);
        Percentiles {
            p50: percentile(&lat, 0.5),
            p90: percentile(&lat, 0.9),
            p99: percentile(&lat, 0.99),
            max: lat.last().copied().unwrap_or(0.0),
        }
    };
    let report = Report {
        drive: drive.meta.name.clone(),
        vehicles: args.vehicles,
        source: args.source.clone(),
        speed: args.speed,
        poses: results.iter().map(|r| r.poses).sum(),
        rejected_batches: results.iter().map(|r| r.rejected_batches).sum(),
        latency_ms: percentiles(|r| &r.latencies_ms),
        warmup_s: args.warmup_s,
        latency_all_ms: percentiles(|r| &r.latencies_all_ms),
        outages: outages
            .iter()
            .enumerate()
            .map(|(k, (a, b))| {
                let m: Vec<f64> = results.iter().map(|r| r.outage_max_error_m[k]).collect();
                OutageReport {
                    start_s: a - t0,
                    duration_s: b - a,
                    max_error_mean_m: m.iter().sum::<f64>() / m.len().max(1) as f64,
                    max_error_max_m: m.iter().copied().fold(0.0, f64::max),
                }
            })
            .collect(),
        rms_error_m: (results.iter().map(|r| r.rms_error_m.powi(2)).sum::<f64>()
            / results.len() as f64)
            .sqrt(),
        tracking_rms_m: (results
            .iter()
            .map(|r| r.tracking_rms_m.powi(2))
            .sum::<f64>()
            / results.len() as f64)
            .sqrt(),
        tracking_max_m: results.iter().map(|r| r.tracking_max_m).fold(0.0, f64::max),
        reconnects: results.iter().map(|r| r.reconnects).sum(),
        reconnect_s: percentiles(|r| &r.reconnect_s),
        resent_samples: results.iter().map(|r| r.resent_samples).sum(),
        duplicates: results.iter().map(|r| r.duplicates).sum(),
        samples_lost: results.iter().map(|r| r.samples_lost).sum(),
        wall_s: started.elapsed().as_secs_f64(),
        per_vehicle: results
            .iter()
            .map(|r| VehicleContinuity {
                vehicle: r.vehicle.clone(),
                reconnects: r.reconnects,
                reconnect_s: r.reconnect_s.clone(),
                samples_lost: r.samples_lost,
                duplicates: r.duplicates,
            })
            .collect(),
    };
    println!(
        "{} vehicle(s), {} poses, {} rejected batches in {:.1} s; pose latency p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, max {:.2} ms; RMS horizontal error {:.2} m, with GNSS {:.2} m RMS and {:.2} m max",
        report.vehicles,
        report.poses,
        report.rejected_batches,
        report.wall_s,
        report.latency_ms.p50,
        report.latency_ms.p90,
        report.latency_ms.p99,
        report.latency_ms.max,
        report.rms_error_m,
        report.tracking_rms_m,
        report.tracking_max_m
    );
    for o in &report.outages {
        println!(
            "outage {:.0} s from {:.0} s: max horizontal error {:.2} m (mean over vehicles), {:.2} m (worst)",
            o.duration_s, o.start_s, o.max_error_mean_m, o.max_error_max_m
        );
    }
    if report.reconnects > 0 {
        println!(
            "{} reconnects (p99 {:.2} s, max {:.2} s), {} samples resent, {} duplicates, {} lost",
            report.reconnects,
            report.reconnect_s.p99,
            report.reconnect_s.max,
            report.resent_samples,
            report.duplicates,
            report.samples_lost
        );
    }
    if let Some(path) = &args.poses {
        let mut w =
            csv::Writer::from_path(path).with_context(|| format!("--poses {}", path.display()))?;
        w.write_record(["vehicle", "t", "x", "y", "z"])?;
        for r in &results {
            for (t, x, y, z) in r.track.iter().flatten() {
                w.serialize((&r.vehicle, t, x, y, z))?;
            }
        }
        w.flush()?;
    }
    if let Some(path) = &args.latencies {
        let mut w = csv::Writer::from_path(path)
            .with_context(|| format!("--latencies {}", path.display()))?;
        w.write_record(["vehicle", "answered_unix_s", "latency_ms"])?;
        for r in &results {
            for (at, ms) in r.answers.iter().flatten() {
                w.serialize((&r.vehicle, at, ms))?;
            }
        }
        w.flush()?;
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
