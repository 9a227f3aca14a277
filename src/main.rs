//! The `driftless` command line. Thin: argument parsing, logging set-up
//! and error printing; the work is in the library (`driftless::...`) and
//! the command implementations in `cli`.

mod cli;

use std::io::IsTerminal;
use std::process::ExitCode;

use clap::Parser;

/// mimalloc gives freed memory back to the system (it purges unused pages after a short
/// delay), where glibc's malloc kept a server's arenas at their peak after every burst
/// of vehicles (`scripts/bench-memory`, `docs/service.md`).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    // Warnings (e.g. an importer leaving a file out) go to stderr; RUST_LOG
    // overrides the level.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        .without_time()
        .init();
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
