//! `swarm-agent`: the program every robot of the swarm runs.

use agent::config::{Config, RunArgs};
use agent::mapfile::{self, BarePlacement, LoadOptions, MapMode, SaveOptions};
use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "swarm-agent",
    version,
    about = "Swarm map stitching agent: one per robot, no master."
)]
struct Cli {
    /// More log lines: `-v` adds each pair's alignment and the estimates' details, `-vv`
    /// timings. `RUST_LOG` overrides it.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the agent: share this robot's map over the Zenoh mesh and merge everyone's, locally.
    Run(Box<RunArgs>),
    /// Print the configuration.
    Config(ConfigArgs),
    /// Merge maps in unknown relative poses into one, in map 0's frame.
    Merge(MergeArgs),
    /// Inspect and convert map_server map files.
    #[command(subcommand)]
    Map(MapCommand),
}

#[derive(Args)]
struct ConfigArgs {
    /// Print the default config file, every key commented.
    #[arg(long)]
    print_default: bool,
    /// Print the config that `run` would use with these flags, as TOML.
    #[command(flatten)]
    run: Box<RunArgs>,
}

#[derive(Args)]
struct MergeArgs {
    /// Map files (map_server YAML, or bare .pgm/.png with --resolution); the first is the
    /// reference frame.
    #[arg(required = true)]
    maps: Vec<PathBuf>,
    /// Write the merged map here (`NAME.pgm`, `NAME.png` or `NAME.yaml`), with its YAML.
    #[arg(long, visible_alias = "out")]
    output: Option<PathBuf>,
    /// Write the JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// A known pose `i=x,y,theta` of map i in map 0's frame (map0_from_mapi): a prior, checked
    /// like any other guess. Repeatable.
    #[arg(long = "known-pose", value_parser = parse_known_pose, allow_hyphen_values = true)]
    known_pose: Vec<(usize, [f64; 3])>,
    /// Place and judge every map as one rigid body: no bending of maps whose SLAM drifted.
    #[arg(long)]
    rigid: bool,
    /// Write each bent map's pieces' poses into the report.
    #[arg(long, conflicts_with = "rigid")]
    pieces: bool,
    #[command(flatten)]
    placement: PlacementArgs,
}

#[derive(Subcommand)]
enum MapCommand {
    /// Print what a map holds: size, resolution, origin, known area.
    Info {
        /// A map_server YAML, or a bare .pgm/.png with --resolution.
        map: PathBuf,
        #[command(flatten)]
        placement: PlacementArgs,
    },
    /// Read a map and write it again as map_saver would.
    Convert {
        /// The map to read (YAML, or bare image with --resolution).
        input: PathBuf,
        /// Where to write: `NAME.yaml` (image NAME.pgm beside it), `NAME.pgm` or `NAME.png`.
        #[arg(long, visible_alias = "out")]
        output: PathBuf,
        /// How to write cell values.
        #[arg(long, value_enum, default_value_t = ModeArg::Trinary)]
        mode: ModeArg,
        #[command(flatten)]
        placement: PlacementArgs,
    },
}

/// Placement of a bare image (no YAML).
#[derive(Args, Clone)]
struct PlacementArgs {
    /// Metres per cell, for a bare .pgm/.png.
    #[arg(long)]
    resolution: Option<f64>,
    /// Origin `x,y,yaw` (metres, radians) for a bare .pgm/.png.
    #[arg(long, value_parser = parse_origin, allow_hyphen_values = true, default_value = "0,0,0")]
    origin: [f64; 3],
    /// Refuse images wider or taller than this many cells.
    #[arg(long, default_value_t = mapfile::DEFAULT_MAX_SIDE_CELLS)]
    max_side_cells: u32,
}

impl PlacementArgs {
    fn load_options(&self) -> LoadOptions {
        LoadOptions {
            max_side_cells: self.max_side_cells,
            bare: self.resolution.map(|resolution| BarePlacement {
                resolution,
                origin: self.origin,
            }),
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum ModeArg {
    Trinary,
    Scale,
    Raw,
}

impl From<ModeArg> for MapMode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Trinary => MapMode::Trinary,
            ModeArg::Scale => MapMode::Scale,
            ModeArg::Raw => MapMode::Raw,
        }
    }
}

fn parse_origin(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let nums: Result<Vec<f64>, _> = parts.iter().map(|p| p.parse::<f64>()).collect();
    match nums.as_deref() {
        Ok([x, y, yaw]) if [x, y, yaw].iter().all(|v| v.is_finite()) => Ok([*x, *y, *yaw]),
        _ => Err(format!("`{s}` is not x,y,yaw (three finite numbers)")),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging(cli.verbose);
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            // The one place errors are reported: the whole chain, then a non-zero exit.
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn init_logging(verbose: u8) {
    let level = match verbose {
        0 => "info",
        1 => "info,agent=debug,engine=debug",
        _ => "info,agent=trace,engine=trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

/// The engine's options for `swarm-agent merge`: maps bend, and a pair is judged bent too,
/// unless `rigid`.
fn merge_options(rigid: bool) -> engine::merge::MergeOptions {
    engine::merge::MergeOptions::default().bending(!rigid)
}

fn parse_known_pose(s: &str) -> Result<(usize, [f64; 3]), String> {
    let (i, pose) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}` is not i=x,y,theta"))?;
    let i = i
        .trim()
        .parse::<usize>()
        .map_err(|_| format!("`{i}` is not a map index"))?;
    Ok((i, parse_origin(pose)?))
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Run(args) => return run_agent(&args),
        Command::Config(args) => {
            let mut stdout = std::io::stdout().lock();
            if args.print_default {
                stdout.write_all(agent::config::DEFAULT_TOML.as_bytes())?;
            } else {
                let config = Config::from_args(&args.run)?;
                config.resolve(0)?;
                stdout.write_all(toml::to_string(&config)?.as_bytes())?;
            }
        }
        Command::Merge(args) => {
            let request = agent::merge_files::MergeRequest {
                inputs: args.maps,
                load: args.placement.load_options(),
                known: args
                    .known_pose
                    .iter()
                    .map(|(i, [x, y, th])| (*i, engine::geometry::se2(*x, *y, *th)))
                    .collect(),
                output: args.output,
                report: args.report,
                options: merge_options(args.rigid),
                pieces: args.pieces,
            };
            let report = agent::merge_files::merge_files(&request)?;
            let placed = report.maps.iter().filter(|m| m.merged).count();
            println!(
                "merged {placed} of {} maps in {:.0} ms",
                report.maps.len(),
                report.elapsed_ms
            );
        }
        Command::Map(MapCommand::Info { map, placement }) => {
            map_info(&map, &placement.load_options())?;
        }
        Command::Map(MapCommand::Convert {
            input,
            output,
            mode,
            placement,
        }) => {
            let loaded = mapfile::load_map(&input, &placement.load_options())?;
            let saved =
                mapfile::save_map(&loaded.grid, &output, &SaveOptions { mode: mode.into() })?;
            tracing::info!(yaml = %saved.yaml.display(), image = %saved.image.display(), "map written");
            map_info(&saved.yaml, &LoadOptions::default())
                .with_context(|| format!("re-reading {}", saved.yaml.display()))?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn map_info(path: &Path, options: &LoadOptions) -> Result<()> {
    let m = mapfile::load_map(path, options)?;
    let g = m.grid.geometry();
    let (x, y, yaw) = engine::geometry::xytheta(&g.map_from_grid());
    let c = m.grid.census();
    let total = g.len().max(1) as f64;
    let res = g.res_m_per_cell();
    let mut out = std::io::stdout().lock();
    writeln!(out, "map:        {}", path.display())?;
    writeln!(out, "image:      {}", m.image_path.display())?;
    writeln!(
        out,
        "size:       {} x {} cells ({:.2} m x {:.2} m)",
        g.width(),
        g.height(),
        f64::from(g.width()) * res,
        f64::from(g.height()) * res
    )?;
    writeln!(out, "resolution: {res} m/cell")?;
    writeln!(out, "origin:     x {x} m, y {y} m, yaw {yaw} rad")?;
    writeln!(
        out,
        "mode:       {}{}",
        m.interpretation.mode.as_str(),
        if m.interpretation.negate {
            " (negated)"
        } else {
            ""
        }
    )?;
    writeln!(
        out,
        "occupied:   {} cells ({:.1}%)",
        c.occupied,
        100.0 * c.occupied as f64 / total
    )?;
    writeln!(
        out,
        "free:       {} cells ({:.1}%), {:.1} m²",
        c.free,
        100.0 * c.free as f64 / total,
        c.free as f64 * res * res
    )?;
    writeln!(
        out,
        "unknown:    {} cells ({:.1}%)",
        c.unknown,
        100.0 * c.unknown as f64 / total
    )?;
    match m.grid.known_bounds() {
        Some(b) => writeln!(
            out,
            "known area: columns {}..{}, rows {}..{}",
            b.col,
            b.col + b.width,
            b.row,
            b.row + b.height
        )?,
        None => bail!("{}: every cell is unknown", path.display()),
    }
    Ok(())
}

/// `swarm-agent run`: the mesh, the map source, the HTTP view and the loop, until a signal.
fn run_agent(args: &RunArgs) -> Result<ExitCode> {
    let config = Config::from_args(args)?;
    // This run's map epoch, unless a saved state shows the robot's map is the same map.
    let settings = config.resolve(rand::random::<u64>())?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("swarm-agent")
        .build()
        .context("cannot start the async runtime")?;
    runtime.block_on(serve_agent(settings))?;
    Ok(ExitCode::SUCCESS)
}

async fn serve_agent(settings: agent::config::Settings) -> Result<()> {
    use agent::clock::SystemClock;
    use agent::mesh::zenoh::ZenohMesh;
    use agent::runtime::{self, RuntimeOptions};
    use agent::source::{ChannelSource, FileSource, MapSource};
    use std::sync::Arc;

    let node_config = settings.node.clone();
    tracing::info!(robot = %node_config.robot, swarm = %node_config.swarm, "starting");
    let mesh = ZenohMesh::open(&settings.zenoh, &node_config.swarm, &node_config.robot)
        .await
        .context("cannot join the Zenoh mesh")?;
    for locator in mesh.locators().await {
        tracing::info!(%locator, "listening");
    }
    let mut ros2_sinks = None;
    let source: Box<dyn MapSource> = match (&settings.map_file, &settings.ros2) {
        (_, Some(ros2)) => {
            let (source, sinks) = agent::ros2_node::open(mesh.session(), ros2)
                .await
                .context("cannot declare the ROS 2 node")?;
            ros2_sinks = Some(sinks);
            Box::new(source)
        }
        (Some(path), None) => {
            // A robot's first boot may come before SLAM has written a map: wait for it (the
            // source retries and logs the problem once).
            if !path.exists() {
                tracing::warn!(path = %path.display(), "map file not there yet; waiting for it");
            }
            Box::new(FileSource::new(
                path,
                LoadOptions {
                    max_side_cells: settings.max_side_cells,
                    bare: None,
                },
                settings.map_check_interval,
            ))
        }
        (None, None) => {
            tracing::warn!("no --map or --ros2: relaying only, nothing to merge into");
            Box::new(ChannelSource::new().0)
        }
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        // Ends when the flag is set or the sender is gone; both mean stop.
        while !*rx.borrow_and_update() {
            if rx.changed().await.is_err() {
                break;
            }
        }
    };
    let clock = SystemClock::shared();
    let mut node = agent::node::Node::new(node_config);
    if let Some(dir) = settings.state_dir.clone() {
        let (fresh_epoch, now) = (node.config().epoch, agent::node::Now::of(&*clock));
        // Before the loop sends anything: see `agent::state::resume`.
        node = tokio::task::spawn_blocking(move || {
            agent::state::resume(&mut node, &dir, fresh_epoch, now);
            node
        })
        .await
        .context("restoring the saved state")?;
    }
    tracing::info!(epoch = node.config().epoch, "map epoch");
    let initial = agent::http::View {
        status: agent::status::StatusJson::of(&node, agent::node::Now::of(&*clock)),
        merged: None,
    };
    let (view_tx, view_rx) = tokio::sync::watch::channel(Arc::new(initial));
    let ros2 =
        ros2_sinks.map(|sinks| tokio::spawn(sinks.run(view_rx.clone(), stopped(stop_rx.clone()))));
    let http = match settings.http {
        Some(addr) => {
            if !addr.ip().is_loopback() {
                tracing::warn!(%addr, "HTTP view reachable beyond this machine: it shows the whole map to anyone on the network");
            }
            let listener = tokio::net::TcpListener::bind(addr)
                .await
                .with_context(|| format!("cannot listen for HTTP on {addr}"))?;
            let serve = agent::http::serve(listener, view_rx, stopped(stop_rx.clone()));
            Some(tokio::spawn(serve))
        }
        None => None,
    };
    let signals = tokio::spawn(async move {
        wait_for_signal().await;
        tracing::info!("shutting down");
        // Fails only if everyone already stopped.
        if stop_tx.send(true).is_err() {
            tracing::debug!("nobody left to stop");
        }
    });
    let options = RuntimeOptions {
        tick: settings
            .node
            .timing
            .compose_interval
            .min(std::time::Duration::from_millis(50)),
        output_dir: settings.output_dir.clone(),
        output_interval: settings.output_interval,
        state_dir: settings.state_dir.clone(),
        state_interval: settings.state_interval,
        ..RuntimeOptions::default()
    };
    let summary = runtime::run(
        node,
        mesh,
        source,
        clock,
        options,
        view_tx,
        stopped(stop_rx),
    )
    .await;
    signals.abort();
    if let Some(ros2) = ros2 {
        if let Err(e) = ros2.await {
            tracing::warn!(error = %e, "ROS 2 publisher task failed");
        }
    }
    if let Some(http) = http {
        match http.await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::warn!(error = %e, "HTTP view failed"),
            Err(e) => tracing::warn!(error = %e, "HTTP view task failed"),
        }
    }
    tracing::info!(writes = summary.writes, "bye");
    Ok(())
}

/// Resolves on SIGINT or SIGTERM (systemd stops services with SIGTERM).
async fn wait_for_signal() {
    let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(term) => Some(term),
        Err(e) => {
            tracing::warn!(error = %e, "cannot watch SIGTERM; only Ctrl-C stops the agent");
            None
        }
    };
    tokio::select! {
        // Ctrl-C or SIGINT.
        result = tokio::signal::ctrl_c() => {
            if let Err(e) = result {
                tracing::warn!(error = %e, "cannot watch SIGINT");
                std::future::pending::<()>().await;
            }
        }
        // systemd's stop.
        () = async {
            match term.as_mut() {
                Some(term) => { term.recv().await; }
                None => std::future::pending::<()>().await,
            }
        } => {}
    }
}
