//! The agent's runtime under load, on the in-memory mesh in real time: 8 peers with 1000x1000
//! maps cut from a real building (`fixtures/maps/belgioioso_corrected`), each rotated into its
//! own frame. Prints:
//! - recomposition time of the merged map from 9 maps,
//! - time from a new peer's keyframe arriving to its map being placed,
//! - CPU use of the steady loop (8 merged peers, no new grids, poses at 5 Hz from each).
//!
//! `cargo bench -p agent --bench runtime`; with `SWARM_BEND=true` the agent bends maps, as
//! `--bend` does (these cuts are rigid, so it shows what bending costs). Figures, not
//! assertions: the numbers depend on the machine.

#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use agent::clock::{Clock, SystemClock};
use agent::convert;
use agent::http::View;
use agent::mapfile::{LoadOptions, load_map};
use agent::mesh::Mesh;
use agent::mesh::memory::{Faults, MemoryEndpoint, MemoryMesh};
use agent::node::{Node, NodeConfig, Now, Timing};
use agent::runtime::{self, RuntimeOptions};
use agent::source::ChannelSource;
use agent::status::StatusJson;
use engine::compose::{ComposeInput, ComposeItem, Compositor};
use engine::geometry::{Se2, se2};
use engine::grid::{CellRect, GridGeometry, OccupancyGrid};
use engine::merge::MergeOptions;
use protocol::{
    Body, GridEncoder, GridEncoderConfig, KeyKind, Meta, Pose2, PoseBody, RobotId, SwarmId, key,
};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::watch;

const SIDE: u32 = 1000;
const RES: f64 = 0.05;

/// `world_from_map` of map `k` of 9, and the map: a 600x760-cell window of the building,
/// 110 rows further along per map, rotated by a different angle into a 1000x1000 grid centred
/// on the window.
fn maps() -> Vec<(Se2, OccupancyGrid)> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../fixtures/maps/belgioioso_corrected.yaml");
    let world = load_map(&path, &LoadOptions::default()).unwrap().grid;
    (0..9)
        .map(|k| {
            let rect = CellRect {
                col: 30,
                row: 60 + 110 * k,
                width: 600,
                height: 760,
            };
            let window = world.crop(rect).unwrap();
            let g = window.geometry();
            let centre = g.cell_centre_m(300, 380);
            let theta = if k == 0 {
                0.0
            } else {
                0.4 * f64::from(k) - 1.7
            };
            let world_from_map = se2(centre.x, centre.y, theta);
            let half = f64::from(SIDE) * RES / 2.0;
            let geometry = GridGeometry::new(SIDE, SIDE, RES, se2(-half, -half, 0.0)).unwrap();
            (
                world_from_map,
                window.resample_nearest(geometry, &world_from_map.inverse()),
            )
        })
        .collect()
}

/// CPU time of this process so far (user + system), from `/proc/self/stat` (clock ticks,
/// 100 per second on Linux).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap();
    let after = &stat[stat.rfind(')').unwrap() + 2..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
    ticks / 100.0
}

struct Peer {
    endpoint: MemoryEndpoint,
    robot: RobotId,
    seq: u64,
}

impl Peer {
    fn send(&mut self, swarm: &SwarmId, kind: KeyKind, body: &Body, clock: &dyn Clock) {
        self.seq += 1;
        let meta = Meta {
            sender: self.robot.clone(),
            map_epoch: 7,
            seq: self.seq,
            stamp_nanos: clock.unix_nanos(),
        };
        let bytes = protocol::encode(&meta, body).unwrap();
        self.endpoint
            .put(&key(swarm, &self.robot, kind), bytes)
            .unwrap();
    }
}

fn merged_count(view: &watch::Receiver<Arc<View>>) -> usize {
    view.borrow()
        .status
        .peers
        .iter()
        .filter(|p| p.merged)
        .count()
}

async fn wait_merged(view: &watch::Receiver<Arc<View>>, n: usize, limit: Duration) -> Duration {
    let start = Instant::now();
    while merged_count(view) < n {
        assert!(
            start.elapsed() < limit,
            "only {} of {n} merged",
            merged_count(view)
        );
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    start.elapsed()
}

/// Largest placement error of any merged peer against the truth, at the map centre (metres).
fn worst_error(view: &watch::Receiver<Arc<View>>, truth: &[(Se2, OccupancyGrid)]) -> f64 {
    let status = view.borrow().status.clone();
    status
        .peers
        .iter()
        .filter_map(|p| {
            let k: usize = p.id.trim_start_matches('p').parse().ok()?;
            let t = p.transform?;
            let est = se2(t.x, t.y, t.theta);
            let real = truth[0].0.inverse() * truth[k].0;
            let c = nalgebra::Point2::new(0.0, 0.0);
            Some((est * c - real * c).norm())
        })
        .fold(0.0, f64::max)
}

fn main() {
    // RUST_LOG=debug shows the engine's timings.
    if std::env::var_os("RUST_LOG").is_some() {
        tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
            .with_writer(std::io::stderr)
            .init();
    }
    let maps = maps();
    let bend = std::env::var("SWARM_BEND").is_ok_and(|v| v == "true" || v == "1");
    println!(
        "maps: 9 x {SIDE}x{SIDE} cells at {RES} m/cell, {}",
        if bend { "bending" } else { "rigid" }
    );

    // Recomposition alone, from 9 placed maps (what the node does at up to 20 Hz): all of it
    // once, then with one map changed (a peer's new revision), as a live agent does.
    let options = MergeOptions::default().compose;
    let placed: Vec<Se2> = maps.iter().map(|(t, _)| maps[0].0.inverse() * t).collect();
    let items = |revision: u64| -> Vec<ComposeItem<'_>> {
        maps.iter()
            .zip(&placed)
            .enumerate()
            .map(|(k, ((_, g), t))| ComposeItem {
                id: k as u64,
                revision: if k == 8 { revision } else { 0 },
                input: ComposeInput::rigid(g, *t),
            })
            .collect()
    };
    let mut full = Vec::new();
    let mut one = Vec::new();
    for round in 0..10 {
        let mut compositor = Compositor::new(options, 64).unwrap();
        let t = Instant::now();
        std::hint::black_box(compositor.update(&items(0)).unwrap());
        full.push(t.elapsed().as_secs_f64() * 1e3);
        for r in 1..4 {
            let t = Instant::now();
            std::hint::black_box(compositor.update(&items(round * 10 + r)).unwrap());
            one.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    full.sort_by(f64::total_cmp);
    one.sort_by(f64::total_cmp);
    println!(
        "recompose 9 maps: all {:.1} ms, one changed {:.1} ms (medians of {} and {})",
        full[full.len() / 2],
        one[one.len() / 2],
        full.len(),
        one.len()
    );

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        let clock = SystemClock::shared();
        let hub = MemoryMesh::new(clock.clone(), Faults::default(), 1);
        let swarm = SwarmId::new("bench").unwrap();
        let me = RobotId::new("me").unwrap();
        let node = Node::new(NodeConfig {
            swarm: swarm.clone(),
            robot: me.clone(),
            epoch: 1,
            timing: Timing::default(),
            keyframe_interval: 50,
            merge: MergeOptions::default().bending(bend),
        });
        let (source, handle) = ChannelSource::new();
        handle.set_grid(maps[0].1.clone());
        let (view_tx, view) = watch::channel(Arc::new(View {
            status: StatusJson::of(&node, Now::of(&*clock)),
            merged: None,
        }));
        let (stop_tx, mut stop_rx) = watch::channel(false);
        let endpoint = hub.join(&swarm, &me).unwrap();
        let agent = tokio::spawn(runtime::run(
            node,
            endpoint,
            source,
            clock.clone(),
            RuntimeOptions::default(),
            view_tx,
            async move {
                while !*stop_rx.borrow_and_update() {
                    if stop_rx.changed().await.is_err() {
                        break;
                    }
                }
            },
        ));
        let keyframe = |grid: &OccupancyGrid| {
            let mut encoder = GridEncoder::new(GridEncoderConfig::default());
            Body::Grid(encoder.keyframe(&convert::snapshot_of(grid, 1)).unwrap())
        };
        let mut peers: Vec<Peer> = Vec::new();
        for (k, (_, grid)) in maps.iter().enumerate().skip(1).take(7) {
            let robot = RobotId::new(&format!("p{k}")).unwrap();
            let mut peer = Peer {
                endpoint: hub.join(&swarm, &robot).unwrap(),
                robot,
                seq: 0,
            };
            peer.send(&swarm, KeyKind::Grid, &keyframe(grid), &*clock);
            peers.push(peer);
        }
        let first = wait_merged(&view, 7, Duration::from_secs(300)).await;
        println!(
            "7 peers arriving at once: all placed {:.2} s after their keyframes",
            first.as_secs_f64()
        );

        // The 8th peer: from its keyframe's arrival to its placement.
        tokio::time::sleep(Duration::from_secs(2)).await;
        let robot = RobotId::new("p8").unwrap();
        let mut late = Peer {
            endpoint: hub.join(&swarm, &robot).unwrap(),
            robot,
            seq: 0,
        };
        tokio::time::sleep(Duration::from_millis(200)).await;
        let body = keyframe(&maps[8].1);
        late.send(&swarm, KeyKind::Grid, &body, &*clock);
        let placed = wait_merged(&view, 8, Duration::from_secs(120)).await;
        peers.push(late);
        println!(
            "new peer (8th): placed {:.3} s after its keyframe arrived (that estimate took {:.0} ms)",
            placed.as_secs_f64(),
            view.borrow().status.merge.last_estimate_ms
        );
        println!(
            "largest placement error among the 8 peers: {:.3} m",
            worst_error(&view, &maps)
        );

        // Steady state: every peer sends its pose at 5 Hz, no grid changes.
        tokio::time::sleep(Duration::from_secs(3)).await;
        let estimates_before = view.borrow().status.merge.estimates;
        let (cpu0, wall0) = (cpu_seconds(), Instant::now());
        for step in 0..50 {
            for peer in &mut peers {
                let body = Body::Pose(PoseBody {
                    map_from_robot: Pose2::new(f64::from(step) * 0.01, 0.0, 0.0),
                    covariance: [0.0; 9],
                    stamp_nanos: clock.unix_nanos(),
                    age_nanos: 0,
                });
                peer.send(&swarm, KeyKind::Pose, &body, &*clock);
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        let cpu = cpu_seconds() - cpu0;
        let wall = wall0.elapsed().as_secs_f64();
        let status = view.borrow().status.clone();
        println!(
            "steady loop, 8 merged peers, 40 poses/s: {:.1}% of one core over {wall:.1} s \
             ({} estimates meanwhile; last recomposition {:.1} ms)",
            100.0 * cpu / wall,
            status.merge.estimates - estimates_before,
            status.merge.last_compose_ms
        );
        stop_tx.send(true).unwrap();
        agent.await.unwrap();
    });
}
