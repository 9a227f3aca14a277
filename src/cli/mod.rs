//! Command-line definitions and dispatch.

mod bench;
mod client;
mod drive;
mod eval;
mod health;
mod keys;
mod replay;
mod serve;

use clap::{Parser, Subcommand};

/// driftless: vehicle localization from IMU and onboard (CAN) data.
#[derive(Debug, Parser)]
#[command(name = "driftless", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Recorded drives: inspect, import.
    Drive {
        #[command(subcommand)]
        command: drive::DriveCommand,
    },
    /// The paper's evaluation: velocity accuracy, drift in GNSS outages, calibration.
    Eval(eval::EvalArgs),
    /// Refine the filter's IMU noise on a split (validation): pure dead reckoning whose
    /// 2-sigma containment comes closest to 86.5 %.
    Tune(eval::TuneArgs),
    /// Identify the velocity sources' error models on a split (validation): variance
    /// scales and correlated parts, for model.json and the built-in sources.
    Calibrate(eval::CalibrateArgs),
    /// The localization service: gRPC streaming and REST over per-vehicle sessions.
    Serve(Box<serve::ServeArgs>),
    /// Stream a recorded drive to a server over gRPC and report drift and latency.
    Replay(replay::ReplayArgs),
    /// Ask a server's gRPC health service; exit 0 when it is serving.
    Health(health::HealthArgs),
    /// Make TLS certificates or a token-signing key with its JWKS.
    Keys {
        #[command(subcommand)]
        command: keys::KeysCommand,
    },
    /// Print a bearer token for a vehicle (or an operator), signed with a key of
    /// `driftless keys token`.
    Token(keys::TokenArgs),
    /// Throughput figures (not tests): offline replay speed.
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
}

/// Runs the parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Drive { command } => drive::run(command),
        Command::Eval(args) => eval::run(args),
        Command::Tune(args) => eval::tune(args),
        Command::Calibrate(args) => eval::calibrate(args),
        Command::Bench { command } => bench::run(command),
        Command::Serve(args) => serve::run(*args),
        Command::Replay(args) => replay::run(args),
        Command::Health(args) => health::run(args),
        Command::Keys { command } => keys::run(command),
        Command::Token(args) => keys::token(args),
    }
}
