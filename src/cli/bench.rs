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
