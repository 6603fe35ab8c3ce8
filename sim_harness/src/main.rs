//! `swarm-sim`: simulated swarms and real-log replay on one machine.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "swarm-sim",
    version,
    about = "Run a simulated swarm of agents in one process."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Summarise a CARMEN laser log (plain or .gz): scans, beams, duration, path.
    LogInfo {
        /// The log file.
        log: PathBuf,
    },
}

fn main() -> ExitCode {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::LogInfo { log } => {
            let scans = sim_harness::carmen::read_log(&log)?;
            let mut out = std::io::stdout().lock();
            writeln!(out, "log:      {}", log.display())?;
            writeln!(out, "scans:    {}", scans.len())?;
            let (Some(first), Some(last)) = (scans.first(), scans.last()) else {
                return Ok(());
            };
            let beams: std::collections::BTreeSet<usize> =
                scans.iter().map(|s| s.ranges_m.len()).collect();
            writeln!(out, "beams:    {beams:?}")?;
            writeln!(out, "duration: {:.1} s", last.stamp_s - first.stamp_s)?;
            let path_m: f64 = scans
                .windows(2)
                .map(|w| {
                    (w[1].world_from_laser.translation.vector
                        - w[0].world_from_laser.translation.vector)
                        .norm()
                })
                .sum();
            writeln!(out, "path:     {path_m:.1} m")?;
        }
    }
    Ok(())
}
