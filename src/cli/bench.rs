//! `driftless bench ...`: throughput figures that are not unit tests (the numbers depend
//! on the machine; report them side by side from one run).

use std::path::PathBuf;
use std::time::Instant;

use clap::{Args, Subcommand};

use driftless::drive::Drive;
use driftless::eval::replay_drive;

use super::eval::split_dirs;

/// `driftless bench` subcommands.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Offline replay speed: whole drives through a session, per method, on this thread.
    Replay(ReplayArgs),
    /// The server's work per batch without its transport: many vehicles of one drive
    /// pushed through the session manager in the batches a vehicle streams, taken in
    /// turn as a server takes them; time per vehicle-second standing and driving. (Its
    /// instructions: `valgrind --tool=callgrind --toggle-collect='*SessionManager::push*'`.)
    Push(PushArgs),
}

/// Arguments of `driftless bench push`.
#[derive(Debug, Args)]
pub struct PushArgs {
    /// Drive folder.
    #[arg(long, default_value = "tests/data/drives/sim-s21-000")]
    drive: PathBuf,
    /// Vehicles, each a session of the same drive.
    #[arg(long, default_value_t = 100)]
    vehicles: usize,
    /// Velocity source of every session.
    #[arg(long, default_value = "evc-mamba")]
    method: String,
    /// Seconds of samples per batch (a streaming vehicle sends one batch per 100 ms).
    #[arg(long, default_value_t = 0.1)]
    batch_s: f64,
    #[command(flatten)]
    learned: super::eval::LearnedArgs,
}

/// Arguments of `driftless bench replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// Data set folder (drive folders and split.json).
    #[arg(long)]
    data: PathBuf,
    /// Which split of split.json.
    #[arg(long, default_value = "test")]
    split: String,
    /// Velocity sources to time.
    #[arg(long, value_delimiter = ',', default_value = "none,kinematic,correvit")]
    methods: Vec<String>,
    /// GNSS off this many seconds into each drive (the rest is dead reckoning with the
    /// source, the pose read at every IMU sample).
    #[arg(long, default_value_t = 120.0)]
    gnss_off: f64,
    #[command(flatten)]
    learned: super::eval::LearnedArgs,
}

/// Runs a bench subcommand.
pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Replay(args) => replay(args),
        BenchCommand::Push(args) => push(args),
    }
}

fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    let dirs = split_dirs(&args.data, &args.split)?;
    let learned = args.learned.options()?;
    let started = Instant::now();
    let drives: Vec<Drive> = dirs
        .iter()
        .map(|d| Drive::load(d))
        .collect::<Result<_, _>>()?;
    let load = started.elapsed().as_secs_f64();
    let hours: f64 = drives
        .iter()
        .filter_map(|d| {
            let imu = d.imu.as_deref()?;
            Some(imu.last()?.t - imu.first()?.t)
        })
        .sum::<f64>()
        / 3600.0;
    println!(
        "{} drives, {hours:.3} h of driving, one thread\n\n| step | s | s per hour of drive | IMU samples per s |\n|---|---|---|---|",
        drives.len()
    );
    println!("| load (CSV parse) | {load:.2} | {:.2} | |", load / hours);
    for method in &args.methods {
        let started = Instant::now();
        let mut samples = 0;
        for d in &drives {
            samples += replay_drive(d, method, &learned, args.gnss_off)?;
        }
        let s = started.elapsed().as_secs_f64();
        println!(
            "| replay {method} | {s:.2} | {:.2} | {:.0} |",
            s / hours,
            samples as f64 / s
        );
    }
    Ok(())
}

fn push(args: PushArgs) -> anyhow::Result<()> {
    use driftless::sensors::{Sample, in_order};
    use driftless::session::{ManagerLimits, SessionManager, SnapshotKeys};
    use driftless::velocity::registry::SourceRegistry;

    anyhow::ensure!(args.vehicles > 0, "--vehicles must be at least 1");
    anyhow::ensure!(
        args.batch_s.is_finite() && args.batch_s > 0.0,
        "--batch-s must be a positive number of seconds"
    );
    let drive = Drive::load(&args.drive)?;
    let mut samples = drive.samples();
    in_order(&mut samples);
    // the car stands until its wheels first turn
    let moves = drive
        .onboard
        .as_deref()
        .and_then(|o| o.iter().find(|s| s.mean_wheel_speed() > 0.0))
        .map_or(f64::INFINITY, |s| s.t);
    let mut batches: Vec<Vec<(usize, Sample)>> = Vec::new();
    let mut current: Option<i64> = None;
    for s in samples {
        let k = (s.t() / args.batch_s).floor() as i64;
        if current != Some(k) {
            batches.push(Vec::new());
            current = Some(k);
        }
        if let Some(b) = batches.last_mut() {
            let i = b.len();
            b.push((i, s));
        }
    }
    let limits = ManagerLimits {
        max_sessions: args.vehicles + 1,
        ..ManagerLimits::default()
    };
    let manager = SessionManager::new(
        SourceRegistry::new(args.learned.options()?),
        limits,
        &args.method,
        SnapshotKeys::random().map_err(anyhow::Error::msg)?,
    );
    let ids: Vec<String> = (0..args.vehicles)
        .map(|k| {
            let spec =
                driftless::eval::open_spec(&drive.meta, &format!("car-{k:05}"), &args.method);
            manager.open(spec).map(|i| i.session_id)
        })
        .collect::<Result<_, _>>()?;
    let (standing, driving): (Vec<_>, Vec<_>) = batches
        .into_iter()
        .partition(|b| b.first().is_some_and(|(_, s)| s.t() < moves));
    let span = |b: &[Vec<(usize, Sample)>]| -> f64 {
        let t = |s: &(usize, Sample)| s.1.t();
        match (
            b.first().and_then(|x| x.first()),
            b.last().and_then(|x| x.last()),
        ) {
            (Some(a), Some(z)) => t(z) - t(a),
            _ => 0.0,
        }
    };
    let (s_span, d_span) = (span(&standing), span(&driving));
    let s_time = push_all(&manager, &ids, standing)?;
    let d_time = push_all(&manager, &ids, driving)?;
    let n = args.vehicles as f64;
    println!(
        "{} vehicles, {}, batches of {} s, one thread\n\n| phase | drive s | poses | s | µs per vehicle-second |\n|---|---|---|---|---|",
        args.vehicles, args.method, args.batch_s
    );
    for (phase, span, (time, poses)) in [("standing", s_span, s_time), ("driving", d_span, d_time)]
    {
        println!(
            "| {phase} | {span:.1} | {poses} | {time:.3} | {:.0} |",
            1e6 * time / (n * span.max(1e-9))
        );
    }
    Ok(())
}

/// Every batch to every vehicle, batch by batch; the seconds it took and the poses
/// answered.
fn push_all(
    manager: &driftless::session::SessionManager,
    ids: &[String],
    batches: Vec<Vec<(usize, driftless::sensors::Sample)>>,
) -> anyhow::Result<(f64, usize)> {
    let started = Instant::now();
    let mut poses = 0;
    for batch in batches {
        for id in ids {
            poses += manager.push(id, batch.clone())?.poses.len();
        }
    }
    Ok((started.elapsed().as_secs_f64(), poses))
}
