//! `swarm-sim`: simulated swarms and real-log replay on one machine.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use sim_harness::report::{Report, write_outputs};
use sim_harness::scenario::{MeshKind, Partition, Replay, Scenario, StartMode};
use sim_harness::sweep;
use sim_harness::world::{World, WorldSpec, generate};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "swarm-sim",
    version,
    about = "Run a simulated swarm of agents in one process and measure it against ground truth."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a swarm: robots explore a world, their agents merge each other's maps.
    Run(RunArgs),
    /// The README's scenario: 4 robots explore a generated office for 240 s.
    Demo {
        /// Where the report, maps and charts go.
        #[arg(long, default_value = "sim-out/demo")]
        out: PathBuf,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// The paper's time analysis: a 10 m x 10 m room mapped by 1 to 4 robots, several seeds.
    Sweep {
        /// Where the table, the plot and each run's report go.
        #[arg(long, default_value = "sim-out/sweep")]
        out: PathBuf,
        /// Seeds per robot count.
        #[arg(long, default_value_t = 5)]
        seeds: u64,
        /// Largest robot count.
        #[arg(long, default_value_t = 4)]
        max_robots: usize,
        /// Longest a run may take (simulated seconds).
        #[arg(long, default_value_t = 600.0)]
        seconds: f64,
    },
    /// The speed target: 8 robots on a 50 m x 50 m world; prints the real-time factor.
    Bench {
        /// Robots.
        #[arg(long, default_value_t = 8)]
        robots: usize,
        /// World side, metres.
        #[arg(long, default_value_t = 50.0)]
        side: f64,
        /// Simulated seconds.
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// How the robots start.
        #[arg(long, value_enum, default_value = "together")]
        start: StartArg,
        /// The agents bend peers' maps that drifted (`swarm-agent run --bend`).
        #[arg(long)]
        bend: bool,
    },
    /// The real-data mode: robots replay consecutive pieces of a real CARMEN log, each mapping
    /// in its own frame; their agents merge as on robots.
    Replay {
        /// The log (plain or .gz).
        #[arg(long)]
        log: PathBuf,
        /// The building's map (map_server YAML) in the log's frame, for the metrics.
        #[arg(long)]
        world: PathBuf,
        /// Robots: pieces the log is cut into.
        #[arg(long, default_value_t = 3)]
        robots: usize,
        /// Simulated seconds (default: the longest piece plus 20 s for the merges to settle).
        #[arg(long)]
        seconds: Option<f64>,
        /// Map from the log's raw odometry with scan matching, not from its corrected poses.
        #[arg(long)]
        raw_odometry: bool,
        /// The agents bend peers' maps that drifted (`swarm-agent run --bend`).
        #[arg(long)]
        bend: bool,
        /// Each robot's mapping closes loops, as a real robot's SLAM does (with
        /// `--raw-odometry`; the corrected poses have no drift to close).
        #[arg(long)]
        loop_closure: bool,
        /// Where the report, maps and charts go.
        #[arg(long, default_value = "sim-out/replay")]
        out: PathBuf,
    },
    /// Summarise a CARMEN laser log (plain or .gz): scans, beams, duration, path.
    LogInfo {
        /// The log file.
        log: PathBuf,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum MeshArg {
    /// In-memory mesh in simulated time.
    Memory,
    /// Real Zenoh sessions on loopback.
    Zenoh,
}

#[derive(Clone, Copy, ValueEnum)]
enum StartArg {
    /// Side by side near the world's start.
    Together,
    /// At random free places.
    Scattered,
}

#[derive(Args)]
struct RunArgs {
    /// Robots (each with its own agent).
    #[arg(long, default_value_t = 4)]
    robots: usize,
    /// `office` (generated 30 m x 20 m), `room` (10 m x 10 m), `floor` (50 m x 50 m), or a
    /// map_server `.yaml` used as the world.
    #[arg(long, default_value = "office")]
    world: String,
    /// Simulated seconds.
    #[arg(long, default_value_t = 240.0)]
    seconds: f64,
    /// Seed of the world and of everything random.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The mesh between the agents.
    #[arg(long, value_enum, default_value = "memory")]
    mesh: MeshArg,
    /// How the robots start.
    #[arg(long, value_enum, default_value = "together")]
    start: StartArg,
    /// One-way latency of the memory mesh, milliseconds.
    #[arg(long, default_value_t = 5)]
    latency_ms: u64,
    /// Share of messages the memory mesh loses (0..1).
    #[arg(long, default_value_t = 0.0)]
    loss: f64,
    /// Partition the swarm in two halves from A to B seconds (memory mesh), e.g. `30:60`.
    #[arg(long, value_name = "A:B")]
    partition: Option<String>,
    /// Trust odometry: no scan matching.
    #[arg(long)]
    no_scan_matching: bool,
    /// The agents bend peers' maps that drifted (`swarm-agent run --bend`).
    #[arg(long)]
    bend: bool,
    /// Each robot's mapping closes loops, as a real robot's SLAM does.
    #[arg(long)]
    loop_closure: bool,
    /// Simulated seconds a merge estimate takes (it runs beside the robots, as on a robot's
    /// spare core); 0 runs it inline, at once.
    #[arg(long, default_value_t = 0.5)]
    estimate_latency: f64,
    /// Where the report, maps and charts go.
    #[arg(long, default_value = "sim-out/run")]
    out: PathBuf,
}

fn main() -> ExitCode {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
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
        Command::Run(args) => {
            let (world, name) = load_world(&args.world, args.seed)?;
            let scenario = scenario_of(&args)?;
            simulate(&world, &name, &scenario, &args.out)?;
        }
        Command::Demo { out, seed } => {
            let world = generate(&WorldSpec::office(seed)).context("generating the office")?;
            simulate(&world, "office", &Scenario::demo(seed), &out)?;
        }
        Command::Sweep {
            out,
            seeds,
            max_robots,
            seconds,
        } => {
            if seeds == 0 || max_robots == 0 {
                bail!("--seeds and --max-robots must be at least 1");
            }
            let bar = bar(seeds * max_robots as u64, "runs");
            let table = sweep::run(&out, 1..=max_robots, seeds, seconds, &mut |done| {
                bar.set_position(done as u64);
            })?;
            bar.finish_and_clear();
            let mut stdout = std::io::stdout().lock();
            write!(stdout, "{}", table.markdown())?;
            writeln!(stdout, "table, plot and reports in {}", out.display())?;
        }
        Command::Bench {
            robots,
            side,
            seconds,
            seed,
            start,
            bend,
        } => {
            let world =
                generate(&WorldSpec::new(side, side, seed)).context("generating the world")?;
            let scenario = Scenario {
                start: start_mode(start),
                bend,
                ..Scenario::new(robots, seconds, seed)
            };
            let bar = bar(seconds.ceil() as u64, "simulated s");
            let cpu = cpu_time::ProcessTime::try_now().context("reading the process's CPU time")?;
            let outcome = sim_harness::swarm::run(&world, &scenario, &mut |t| {
                bar.set_position(t as u64);
            })?;
            let cpu_s = cpu
                .try_elapsed()
                .context("reading the process's CPU time")?
                .as_secs_f64();
            bar.finish_and_clear();
            let loops = outcome.steps as f64 / outcome.sim_s;
            let mut stdout = std::io::stdout().lock();
            writeln!(
                stdout,
                "world:            {side} m x {side} m, {robots} robots, seed {seed}{}",
                if bend { ", peers' maps bent" } else { "" }
            )?;
            writeln!(stdout, "simulated:        {:.1} s", outcome.sim_s)?;
            writeln!(stdout, "wall clock:       {:.1} s", outcome.wall_s)?;
            writeln!(
                stdout,
                "real-time factor: {:.2}x (target at least 5x)",
                outcome.real_time_factor()
            )?;
            writeln!(
                stdout,
                "merge loop:       {loops:.1} Hz per agent (simulated time)"
            )?;
            writeln!(
                stdout,
                "CPU:              {cpu_s:.1} s, all threads (user and system), over {} cores",
                std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
            )?;
            let p = outcome.profile;
            writeln!(
                stdout,
                "wall time in:     steps {:.1} s, metrics {:.1} s; waiting for estimates {:.1} s (summed over threads)",
                p.steps_s, p.metrics_s, p.estimate_wait_s
            )?;
            // Time inside each part as its thread saw it, summed: more than its CPU when the
            // estimates' threads and the steps' share the cores.
            writeln!(
                stdout,
                "steps' threads:   robots and mapping {:.1} s, agents (mesh, compose) {:.1} s, exploration {:.1} s (wall time, summed)",
                p.robots_s, p.agents_s, p.explore_s,
            )?;
            let (searches, alignments) = outcome.agents.iter().fold((0, 0), |(s, n), a| {
                (s + a.stats.searches, n + a.stats.alignments)
            });
            writeln!(
                stdout,
                "estimates:        {:.1} s on worker threads (wall time, summed), alongside the rest; {searches} searches in {alignments} pair alignments",
                p.estimates_s
            )?;
            for a in &outcome.agents {
                writeln!(
                    stdout,
                    "  {}: {} estimates, last {:.0} ms; {} compositions, last {:.1} ms",
                    a.robot,
                    a.stats.estimates,
                    a.stats.last_estimate.as_secs_f64() * 1e3,
                    a.stats.compositions,
                    a.stats.last_compose.as_secs_f64() * 1e3,
                )?;
            }
        }
        Command::Replay {
            log,
            world,
            robots,
            seconds,
            raw_odometry,
            bend,
            loop_closure,
            out,
        } => {
            let scans = sim_harness::carmen::read_log(&log)?;
            let mut replay = Replay::split(scans, robots).map_err(anyhow::Error::msg)?;
            replay.raw_odometry = raw_odometry;
            let seconds = seconds.unwrap_or(replay.duration_s() + 20.0);
            let name = world.display().to_string();
            let (world, _) = load_world(&name, 0)?;
            let scenario = Scenario {
                replay: Some(replay),
                scan_matching: raw_odometry,
                loop_closure,
                bend,
                ..Scenario::new(robots, seconds, 0)
            };
            scenario.validate().map_err(anyhow::Error::msg)?;
            simulate(&world, &log.display().to_string(), &scenario, &out)?;
        }
        Command::LogInfo { log } => log_info(&log)?,
    }
    Ok(())
}

fn bar(len: u64, unit: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    let template =
        format!("{{elapsed_precise}} [{{bar:40}}] {{pos}}/{{len}} {unit} ({{eta}} left)");
    if let Ok(style) = ProgressStyle::with_template(&template) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.enable_steady_tick(Duration::from_millis(250));
    bar
}

fn load_world(spec: &str, seed: u64) -> Result<(World, String)> {
    let generated = |s: WorldSpec| generate(&s).with_context(|| format!("generating `{spec}`"));
    Ok(match spec {
        "office" => (generated(WorldSpec::office(seed))?, "office".into()),
        "room" => (
            generated(WorldSpec::single_room(10.0, seed))?,
            "room".into(),
        ),
        "floor" => (generated(WorldSpec::new(50.0, 50.0, seed))?, "floor".into()),
        path => {
            let loaded = agent::mapfile::load_map(path.as_ref(), &Default::default())
                .with_context(|| format!("loading the world `{path}`"))?;
            let world =
                World::from_map(loaded.grid).with_context(|| format!("`{path}` as a world"))?;
            (world, path.to_owned())
        }
    })
}

fn start_mode(start: StartArg) -> StartMode {
    match start {
        StartArg::Together => StartMode::Together,
        StartArg::Scattered => StartMode::Scattered,
    }
}

fn scenario_of(args: &RunArgs) -> Result<Scenario> {
    if !(0.0..1.0).contains(&args.loss) {
        bail!("--loss {} (give a share in [0, 1))", args.loss);
    }
    let mesh = match args.mesh {
        MeshArg::Memory => MeshKind::Memory(agent::mesh::memory::Faults {
            latency: Duration::from_millis(args.latency_ms),
            drop_probability: args.loss,
            ..Default::default()
        }),
        MeshArg::Zenoh => MeshKind::Zenoh,
    };
    let partition = args
        .partition
        .as_deref()
        .map(|p| -> Result<Partition> {
            let (a, b) = p
                .split_once(':')
                .context("--partition wants A:B, e.g. 30:60")?;
            Ok(Partition {
                from_s: a.trim().parse().context("--partition start")?,
                until_s: b.trim().parse().context("--partition end")?,
                split: args.robots / 2,
            })
        })
        .transpose()?;
    if partition.is_some() && matches!(mesh, MeshKind::Zenoh) {
        bail!("--partition needs the memory mesh");
    }
    let scenario = Scenario {
        start: start_mode(args.start),
        mesh,
        partition,
        scan_matching: !args.no_scan_matching,
        loop_closure: args.loop_closure,
        bend: args.bend,
        estimate_latency_s: args.estimate_latency,
        ..Scenario::new(args.robots, args.seconds, args.seed)
    };
    scenario.validate().map_err(anyhow::Error::msg)?;
    Ok(scenario)
}

fn simulate(
    world: &World,
    name: &str,
    scenario: &Scenario,
    out: &std::path::Path,
) -> Result<Report> {
    let bar = bar(scenario.seconds.ceil() as u64, "simulated s");
    let outcome = sim_harness::swarm::run(world, scenario, &mut |t| bar.set_position(t as u64))?;
    bar.finish_and_clear();
    let report = write_outputs(out, world, name, scenario, &outcome)?;
    let mut stdout = std::io::stdout().lock();
    writeln!(
        stdout,
        "{} robots, {name}, {:.0} s simulated in {:.1} s ({:.1}x real time)",
        scenario.robots, report.sim_seconds, report.wall_seconds, report.real_time_factor
    )?;
    writeln!(
        stdout,
        "coverage {:.1}% (team {:.1}%), pairs merged {}/{}, false merges {}, \
         overlapping pairs merged {}/{}",
        100.0 * report.coverage_final,
        100.0 * report.team_coverage_final,
        report.pairs_merged.0,
        report.pairs_merged.1,
        report.false_merges,
        report.pairs_overlapping.0,
        report.pairs_overlapping.1
    )?;
    let worst_overlap = report
        .agents
        .iter()
        .flat_map(|a| &a.peers)
        .filter_map(|p| Some((p.overlap_error_m?, p.overlap_error_deg?)))
        .fold((0.0f64, 0.0f64), |w, e| (w.0.max(e.0), w.1.max(e.1)));
    writeln!(
        stdout,
        "where maps overlap: false merges {}, overlapping pairs merged {}/{}, \
         worst final error {:.3} m / {:.2} deg",
        report.false_merges_overlap,
        report.pairs_overlapping_by_overlap.0,
        report.pairs_overlapping_by_overlap.1,
        worst_overlap.0,
        worst_overlap.1
    )?;
    for a in &report.agents {
        let worst = a
            .peers
            .iter()
            .filter_map(|p| Some((p.transform_error_m?, p.rotation_error_deg?)))
            .fold((0.0f64, 0.0f64), |w, e| (w.0.max(e.0), w.1.max(e.1)));
        writeln!(
            stdout,
            "  {}: coverage {:.1}%, accuracy {:.1}%, worst peer error {:.3} m / {:.2} deg, {:.0} B/s, \
             walls sharp {:.1}% doubled {:.1}% (own map {:.1}% / {:.1}%)",
            a.id,
            100.0 * a.coverage_final,
            100.0 * a.map_accuracy,
            worst.0,
            worst.1,
            a.bytes_sent_per_s,
            100.0 * a.local_wall_accuracy,
            100.0 * a.doubled_wall_share,
            100.0 * a.own_local_wall_accuracy,
            100.0 * a.own_doubled_wall_share
        )?;
        if let Some(l) = &a.loops {
            writeln!(
                stdout,
                "      loops: {} tried, {} closed, {} moved the map, {} refused, {} slid",
                l.attempts, l.loops, l.corrections, l.refused, l.ambiguous
            )?;
        }
    }
    writeln!(stdout, "report, maps and charts in {}", out.display())?;
    Ok(report)
}

fn log_info(log: &std::path::Path) -> Result<()> {
    let scans = sim_harness::carmen::read_log(log)?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "log:      {}", log.display())?;
    writeln!(out, "scans:    {}", scans.len())?;
    let (Some(first), Some(last)) = (scans.first(), scans.last()) else {
        return Ok(());
    };
    let beams: std::collections::BTreeSet<usize> = scans.iter().map(|s| s.ranges_m.len()).collect();
    writeln!(out, "beams:    {beams:?}")?;
    writeln!(out, "duration: {:.1} s", last.stamp_s - first.stamp_s)?;
    let path_m: f64 = scans
        .windows(2)
        .map(|w| {
            (w[1].world_from_laser.translation.vector - w[0].world_from_laser.translation.vector)
                .norm()
        })
        .sum();
    writeln!(out, "path:     {path_m:.1} m")?;
    Ok(())
}
