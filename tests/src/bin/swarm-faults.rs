//! `swarm-faults`: the fault harness. `run`: a whole profile. `forward` and `delay`: what `run`
//! starts in each robot's namespace (its HTTP view to a Unix socket; the packet delayer).

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use tests::faults::plan::{Profile, plan};
use tests::faults::{agents, delay, forward, netns, run};

#[derive(Parser)]
#[command(
    name = "swarm-faults",
    about = "Real agents in network namespaces under faults."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a profile: namespaces, agents, faults, convergence checks, report (needs root).
    Run {
        /// Which schedule.
        #[arg(long, value_enum, default_value_t = Profile::Short)]
        profile: Profile,
        /// Seed of the schedule (robots picked, kill moments, partition halves).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Where the run's files and report go.
        #[arg(long, visible_alias = "out")]
        output: PathBuf,
        /// The `swarm-agent` binary [default: beside this one].
        #[arg(long)]
        agent: Option<PathBuf>,
        /// The fixture case [default: the repository's trio_freiburg].
        #[arg(long)]
        case: Option<PathBuf>,
        /// Whom each agent connects to.
        #[arg(long, value_enum, default_value_t = run::ConnectMode::Lower)]
        connect: run::ConnectMode,
    },
    /// Print how long a TCP connect to an address takes in milliseconds (one round trip).
    Probe {
        /// The address.
        #[arg(long)]
        connect: SocketAddr,
    },
    /// Forward a Unix socket to a TCP address (an agent's HTTP view in its namespace).
    Forward {
        /// The socket to create.
        #[arg(long)]
        unix: PathBuf,
        /// Where its connections go.
        #[arg(long)]
        to: SocketAddr,
    },
    /// Hold every packet of netfilter queue 0 (run in a robot's namespace).
    Delay {
        /// Milliseconds every packet is held.
        #[arg(long)]
        ms: u64,
        /// Up to this many milliseconds more, drawn per packet (packets overtake each other).
        #[arg(long, default_value_t = 0)]
        jitter_ms: u64,
        /// Seeds the draws.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn main() -> ExitCode {
    match real_main() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn real_main() -> Result<ExitCode> {
    match Cli::parse().command {
        Command::Forward { unix, to } => {
            forward::serve(&unix, to)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Probe { connect } => {
            let start = std::time::Instant::now();
            let stream =
                std::net::TcpStream::connect_timeout(&connect, std::time::Duration::from_secs(5))
                    .with_context(|| format!("connecting to {connect}"))?;
            println!("{:.3}", start.elapsed().as_secs_f64() * 1e3);
            drop(stream);
            Ok(ExitCode::SUCCESS)
        }
        Command::Delay {
            ms,
            jitter_ms,
            seed,
        } => {
            let ms_ = std::time::Duration::from_millis;
            delay::serve(ms_(ms), ms_(jitter_ms), seed)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Run {
            profile,
            seed,
            output,
            agent,
            case,
            connect,
        } => {
            if let Some(why) = netns::missing_rights() {
                bail!("cannot run: {why}");
            }
            let me = std::env::current_exe()?;
            let dir = me.parent().context("no folder for this binary")?;
            let agent_bin = agent.unwrap_or_else(|| dir.join("swarm-agent"));
            if !agent_bin.exists() {
                bail!(
                    "{} not found: build it (cargo build -p agent --bin swarm-agent) or pass --agent",
                    agent_bin.display()
                );
            }
            let case_dir = case.unwrap_or_else(|| {
                PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/cases/trio_freiburg")
            });
            std::fs::create_dir_all(&output)?;
            let output = output.canonicalize()?;
            let options = run::Options {
                paths: agents::Paths {
                    agent_bin,
                    harness_bin: me.clone(),
                    run_dir: output.join("run"),
                },
                case_dir,
                plan: plan(profile, 3, seed),
                prefix: format!("swf{}", std::process::id()),
                connect,
                seed,
                verbose: true,
            };
            let report = run::run(options)?;
            let md = run::markdown(&report);
            std::fs::write(output.join("report.md"), &md)?;
            std::fs::write(
                output.join("report.json"),
                serde_json::to_vec_pretty(&report)?,
            )?;
            println!("{md}");
            Ok(if report.passed() {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
    }
}
