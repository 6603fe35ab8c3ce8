//! A whole swarm in one process: simulated robots, each with the same agent [`Node`] a robot
//! runs, stepped together in simulated time.
//!
//! Each step (1/[`Scenario::control_hz`] of simulated time) every robot drives its last
//! command (with collisions), its odometry drifts, its lidar scans at the sensor's rate and its
//! mapper updates its own map in its own frame (its start pose). The map goes to its agent at
//! the map rate, the pose every step. Then every agent takes its mesh events, publishes,
//! estimates (inline: simulated time stands still while the engine works, so results do not
//! depend on the machine's speed) and recomposes its merged map at up to 20 Hz. Last, every
//! robot's explorer plans on its agent's merged map with the teammates' poses and claims that
//! agent knows, and its claim goes out through the agent.
//!
//! Nothing here knows the truth but the simulation itself and the metrics: robots and agents
//! see only their sensors and the mesh.

use crate::carmen::LaserScan;
use crate::explore::{Explorer, ExplorerOptions, Thresholds};
use crate::lidar;
use crate::mapping::{Anchor, LoopOptions, LoopStats, Mapper, MapperOptions};
use crate::metrics::{self, PairTrack, Tolerance};
use crate::robot::Odometry;
use crate::scenario::{MeshKind, Scenario, StartMode};
use crate::world::World;
use agent::clock::ManualClock;
use agent::mesh::memory::MemoryMesh;
use agent::mesh::{Mesh, MeshError, MeshEvent};
use agent::node::merger::{EstimateJob, EstimateOutcome, PreparationPool};
use agent::node::peers::MapKey;
use agent::node::{Node, NodeConfig, NodeStats, Now, Outgoing};
use engine::geometry::{Se2, se2};
use engine::grid::OccupancyGrid;
use engine::merge::MergeOptions;
use nalgebra::Point2;
use protocol::{RobotId, SwarmId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Most robots a run may have.
pub const MAX_ROBOTS: usize = 32;

/// Where the simulated clock starts (an arbitrary fixed date, so runs are reproducible).
const CLOCK_START_NANOS: u64 = 1_800_000_000_000_000_000;

/// A run could not be set up.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// The scenario does not make sense.
    #[error("bad scenario: {0}")]
    Scenario(String),
    /// No room to place the robots.
    #[error("cannot place {robots} robots in the world: {why}")]
    Placement {
        /// How many were asked for.
        robots: usize,
        /// What went wrong.
        why: String,
    },
    /// The mesh failed.
    #[error("mesh: {0}")]
    Mesh(#[from] MeshError),
    /// The mapper refused its options.
    #[error("mapping: {0}")]
    Mapping(String),
}

/// One simulated robot: truth, sensors, its own map and its explorer.
struct SimRobot {
    world_from_start: Se2,
    truth: Se2,
    /// The true pose at the mapper's last scan: the mapper's pose dates from that scan, and a
    /// robot turning at 1.5 rad/s turns up to 12 degrees between scans at 7 Hz.
    truth_at_scan: Se2,
    odometry: Odometry,
    mapper: Mapper,
    explorer: Explorer,
    command: (f64, f64),
    next_scan_s: f64,
    next_map_s: f64,
    rng: ChaCha8Rng,
    trajectory: Vec<Point2<f64>>,
    /// `(map_from_robot, world_from_robot)`, the mapper's pose and the true one at the same
    /// scan, kept at samples a quarter metre or 5 degrees apart: where its own map really lies
    /// (`metrics::Drift`).
    path: Vec<(Se2, Se2)>,
    /// Where each pose of `path` lies on the mapper's keyframes, with loop closure: a loop
    /// moves the map, and the path's poses move with it.
    anchors: Vec<Option<Anchor>>,
    /// Loop corrections `path` has followed.
    corrections_seen: u64,
    distance_m: f64,
    blocked_steps: u64,
    replay: Option<ReplayTrack>,
}

/// A robot replaying a piece of a real log.
struct ReplayTrack {
    scans: Vec<LaserScan>,
    next: usize,
    raw_odometry: bool,
}

/// Ranges at or beyond this in a real log are "no return" (CARMEN logs write the sensor's
/// maximum, often 81.9 m, for nothing seen).
const REPLAY_NO_RETURN_M: f32 = 40.0;

/// A logged scan as the mapper takes it.
fn scan_of(logged: &LaserScan) -> lidar::Scan {
    let n = logged.ranges_m.len();
    lidar::Scan {
        ranges_m: logged
            .ranges_m
            .iter()
            .map(|&r| (r.is_finite() && r > 0.01 && r < REPLAY_NO_RETURN_M).then_some(r))
            .collect(),
        angles_rad: (0..n).map(|i| logged.beam_angle_rad(i) as f32).collect(),
    }
}

/// One agent and its endpoint (`None` once it left the mesh).
struct SimAgent<M> {
    node: Node,
    mesh: Option<M>,
    bytes_sent: u64,
    pending: Option<PendingEstimate>,
}

/// What an agent's mesh endpoint delivered this step, and its estimate due back, if any
/// (joined where the agent takes it, inside the parallel phase).
type Inbox = (Vec<MeshEvent>, Option<PendingEstimate>);

/// What a robot's and its agent's step produced: messages to publish, an estimate to start on
/// a worker thread, the time an estimate run inline took, and where the time went.
#[derive(Default)]
struct Stepped {
    out: Vec<Outgoing>,
    job: Option<EstimateJob>,
    inline_s: f64,
    /// The estimate taken back this step: seconds it ran, and seconds this item waited for it.
    finished: Option<(f64, f64)>,
    /// Seconds spent by the robot, the agent and the explorer.
    times: [f64; 3],
}

/// An estimate running on a worker thread, taken back at a fixed simulated step.
struct PendingEstimate {
    handle: std::thread::JoinHandle<EstimateOutcome>,
    due_step: u64,
}

impl PendingEstimate {
    /// Waits for the job; a panic in the engine is a bug, and goes on as one.
    fn join(self) -> EstimateOutcome {
        self.handle
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    }
}

/// Cells of a peer's map read for a placement's overlap error at each sample.
const OVERLAP_SAMPLES: usize = 300;

/// One metrics sample.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Simulated time.
    pub t_s: f64,
    /// Per agent: coverage of the world's free space by its merged map (its own map if it has
    /// merged nothing yet).
    pub merged_coverage: Vec<f64>,
    /// Per robot: coverage by its own local map.
    pub local_coverage: Vec<f64>,
    /// Coverage by all local maps together, each in its true place: what the team has seen.
    pub team_coverage: f64,
    /// Per robot: its own pose estimate's error against the truth (its map frame is its start
    /// pose), metres.
    pub pose_error_m: Vec<f64>,
}

/// What one agent ended with.
#[derive(Clone, Debug)]
pub struct AgentOutcome {
    /// Its robot id.
    pub robot: RobotId,
    /// Where its map frame lies in the world (its robot's start).
    pub world_from_map: Se2,
    /// Its merged map (its own map when nothing merged), in its map frame.
    pub merged: Option<Arc<OccupancyGrid>>,
    /// Its robot's own map as its agent last had it, in its map frame.
    pub local: Option<Arc<OccupancyGrid>>,
    /// Where it believes each robot is, in its map frame (itself included; `None` if unknown).
    pub believed_positions: Vec<Option<Point2<f64>>>,
    /// Its view of each other robot, by robot index (its own entry is empty).
    pub pairs: Vec<PairTrack>,
    /// Node counters.
    pub stats: NodeStats,
    /// Bytes of the messages it published (envelopes, as handed to the mesh).
    pub bytes_sent: u64,
    /// The robot's true trajectory (world frame, one point per sample).
    pub trajectory: Vec<Point2<f64>>,
    /// Its mapper's pose and the true one along the way (`metrics::Drift`).
    pub path: Vec<(Se2, Se2)>,
    /// Distance driven.
    pub distance_m: f64,
    /// Where its mapper thinks the robot is against where it is, at the end (metres, deg).
    pub pose_error: (f64, f64),
    /// Its explorer found nothing left to explore.
    pub explored: bool,
    /// Steps at which a wall stopped the robot.
    pub blocked_steps: u64,
    /// What its mapping's loop closure did (`None` when off).
    pub loops: Option<LoopStats>,
}

/// What an agent held when it first placed a peer wrongly: the two maps it merged and the
/// placement, so the case can be re-run through `swarm-agent merge` and studied.
#[derive(Clone, Debug)]
pub struct FalseMergeEvidence {
    /// Simulated time of the sample that found it.
    pub t_s: f64,
    /// The agent (robot index).
    pub agent: usize,
    /// The peer it misplaced (robot index).
    pub peer: usize,
    /// Its estimate of the peer's map frame in its own.
    pub estimate: Se2,
    /// The true transform.
    pub truth: Se2,
    /// The agent's own map as its last estimate aligned it (its current map if none did).
    pub agent_map: Arc<OccupancyGrid>,
    /// The agent's copy of the peer's map, likewise.
    pub peer_map: Arc<OccupancyGrid>,
    /// The links the agent's peers published and it still held then, as (sender, peer,
    /// `sender_map_from_peer_map`): the hints that may have led there.
    pub heard_links: Vec<(RobotId, RobotId, Se2)>,
}

/// Where the wall-clock time of a run went, seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Profile {
    /// Wall time of the steps: robots, agents and explorers, in parallel (estimates aside,
    /// except where an agent waited for its own, see `estimate_wait_s`).
    pub steps_s: f64,
    /// Driving, odometry, lidar and each robot's own mapping (summed over threads).
    pub robots_s: f64,
    /// The agents' mesh traffic and bookkeeping (`handle`, `poll`), composition included
    /// (summed over threads).
    pub agents_s: f64,
    /// The merge engine's estimates (on worker threads when they take simulated time, so
    /// partly in parallel with the rest).
    pub estimates_s: f64,
    /// Waiting for an estimate due back before it had finished (summed over threads: an
    /// agent waits for its own while the other robots and agents step on).
    pub estimate_wait_s: f64,
    /// Exploration planning (summed over threads).
    pub explore_s: f64,
    /// Metrics against the truth (wall time).
    pub metrics_s: f64,
}

/// Everything a run produced.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// Simulated time reached.
    pub sim_s: f64,
    /// Wall-clock time taken.
    pub wall_s: f64,
    /// Steps run.
    pub steps: u64,
    /// Metrics over time.
    pub samples: Vec<Sample>,
    /// Per agent.
    pub agents: Vec<AgentOutcome>,
    /// The tolerance the pair tracks were judged by.
    pub tolerance: Tolerance,
    /// Where the time went.
    pub profile: Profile,
    /// The maps behind each pair's first false merge.
    pub false_merge_evidence: Vec<FalseMergeEvidence>,
}

impl Outcome {
    /// Simulated seconds per wall-clock second.
    pub fn real_time_factor(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.sim_s / self.wall_s
        } else {
            f64::INFINITY
        }
    }

    /// First sampled time at which the team's maps together cover `share` of the free space.
    pub fn team_time_to(&self, share: f64) -> Option<f64> {
        self.samples
            .iter()
            .find(|s| s.team_coverage >= share)
            .map(|s| s.t_s)
    }

    /// First sampled time at which some agent's merged map covers `share`.
    pub fn merged_time_to(&self, share: f64) -> Option<f64> {
        self.samples
            .iter()
            .find(|s| s.merged_coverage.iter().any(|&c| c >= share))
            .map(|s| s.t_s)
    }

    /// Pairs (agent, peer) that ever held a false merge.
    pub fn false_merges(&self) -> usize {
        self.agents
            .iter()
            .map(|a| a.pairs.iter().filter(|p| p.ever_false()).count())
            .sum()
    }

    /// The same by the overlap measure (`metrics::overlap_error`): pairs that at some sample
    /// placed the peer wrongly where the two maps overlap.
    pub fn false_merges_overlap(&self) -> usize {
        self.agents
            .iter()
            .map(|a| a.pairs.iter().filter(|p| p.ever_false_overlap()).count())
            .sum()
    }
}

/// The robot ids of a run: `r0`, `r1`, ...
pub fn robot_id(i: usize) -> RobotId {
    // `r` plus a number is always a valid id.
    RobotId::new(&format!("r{i}")).unwrap_or_else(|_| unreachable!("valid robot id"))
}

/// Start poses for the robots, in the world frame.
fn start_poses(
    world: &World,
    scenario: &Scenario,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<Se2>, SimError> {
    let fits = |p: Point2<f64>| scenario.drive.fits(world, &se2(p.x, p.y, 0.0));
    let clearance = scenario.drive.radius_m + 0.15;
    let min_apart = 2.0 * scenario.drive.radius_m + 0.2;
    let mut poses: Vec<Se2> = Vec::new();
    let far_enough = |poses: &[Se2], p: Point2<f64>| {
        poses
            .iter()
            .all(|q| (q.translation.vector - p.coords).norm() >= min_apart)
    };
    match scenario.start {
        StartMode::Together => {
            // A spiral of spots around the start point, 0.5 m apart, nearest first.
            let centre = world.start_m();
            let mut spots = vec![centre];
            for ring in 1..=12 {
                let r = 0.5 * f64::from(ring);
                let n = 6 * ring;
                for k in 0..n {
                    let a = std::f64::consts::TAU * f64::from(k) / f64::from(n);
                    spots.push(centre + nalgebra::Vector2::new(r * a.cos(), r * a.sin()));
                }
            }
            for p in spots {
                if poses.len() == scenario.robots {
                    break;
                }
                if world.disc_is_free(p, clearance) && fits(p) && far_enough(&poses, p) {
                    poses.push(se2(
                        p.x,
                        p.y,
                        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
                    ));
                }
            }
        }
        StartMode::Scattered => {
            for _ in 0..scenario.robots * 200 {
                if poses.len() == scenario.robots {
                    break;
                }
                let Some(p) = world.sample_free_m(clearance, 1000, rng) else {
                    break;
                };
                if fits(p) && far_enough(&poses, p) {
                    poses.push(se2(
                        p.x,
                        p.y,
                        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
                    ));
                }
            }
        }
    }
    if poses.len() < scenario.robots {
        return Err(SimError::Placement {
            robots: scenario.robots,
            why: format!("only {} free spots found", poses.len()),
        });
    }
    Ok(poses)
}

/// The explorers' options: a robot's own map marks a cell free from its first observation
/// (p = 0.4, value 40, until more scans agree), so anything observed as more likely free than
/// not counts as free.
fn explorer_options(scenario: &Scenario) -> ExplorerOptions {
    let mut options = ExplorerOptions::for_robot(&scenario.drive);
    let thresholds = Thresholds {
        free_below: 50,
        occupied_from: 65,
    };
    options.frontier.thresholds = thresholds;
    options.plan.thresholds = thresholds;
    options
}

/// Samples the coverage grids with at most about this many cells per map.
const COVERAGE_SAMPLES: f64 = 40_000.0;

fn coverage_stride(world: &World) -> usize {
    let cells = world.geometry().len() as f64;
    ((cells / COVERAGE_SAMPLES).sqrt().ceil() as usize).max(1)
}

/// Runs `scenario` in `world` on the in-memory mesh or real Zenoh sessions, calling
/// `progress` with the simulated time now and then.
pub fn run(
    world: &World,
    scenario: &Scenario,
    progress: &mut dyn FnMut(f64),
) -> Result<Outcome, SimError> {
    scenario.validate().map_err(SimError::Scenario)?;
    let clock = ManualClock::new(CLOCK_START_NANOS);
    let swarm_id = SwarmId::new(&format!("sim{}", scenario.seed % 1_000_000))
        .map_err(|e| SimError::Scenario(e.to_string()))?;
    match &scenario.mesh {
        MeshKind::Memory(faults) => {
            let hub = MemoryMesh::new(clock.clone(), *faults, scenario.seed);
            let mut meshes = Vec::new();
            for i in 0..scenario.robots {
                meshes.push(hub.join(&swarm_id, &robot_id(i))?);
            }
            let partition = scenario.partition;
            let ids: Vec<RobotId> = (0..scenario.robots).map(robot_id).collect();
            let mut partitioned = false;
            let mut partition_hook = |t_s: f64| {
                let Some(p) = partition else {
                    return;
                };
                let inside = t_s >= p.from_s && t_s < p.until_s;
                if inside && !partitioned {
                    tracing::info!(t_s, split = p.split, "partitioning the swarm");
                    hub.partition(&[&ids[..p.split], &ids[p.split..]]);
                    partitioned = true;
                } else if !inside && partitioned {
                    tracing::info!(t_s, "healing the partition");
                    hub.heal();
                    partitioned = false;
                }
            };
            let sim = Sim::new(world, scenario, clock.clone(), &swarm_id, meshes)?;
            let (outcome, _meshes) = sim.run(progress, &mut partition_hook)?;
            Ok(outcome)
        }
        MeshKind::Zenoh => crate::zenoh_sim::run(world, scenario, clock, &swarm_id, progress),
    }
}

/// The simulation proper, over any mesh.
pub(crate) struct Sim<'w, M> {
    world: &'w World,
    scenario: &'w Scenario,
    clock: Arc<ManualClock>,
    robots: Vec<SimRobot>,
    agents: Vec<SimAgent<M>>,
    tracks: Vec<Vec<PairTrack>>,
    evidence: Vec<FalseMergeEvidence>,
    samples: Vec<Sample>,
    tolerance: Tolerance,
    stride: usize,
    profile: Profile,
}

impl<'w, M: Mesh> Sim<'w, M> {
    pub(crate) fn new(
        world: &'w World,
        scenario: &'w Scenario,
        clock: Arc<ManualClock>,
        swarm: &SwarmId,
        meshes: Vec<M>,
    ) -> Result<Self, SimError> {
        let mut rng = ChaCha8Rng::seed_from_u64(scenario.seed);
        let starts = match &scenario.replay {
            Some(replay) => replay
                .pieces
                .iter()
                .filter_map(|p| p.first().map(|s| s.world_from_laser))
                .collect(),
            None => start_poses(world, scenario, &mut rng)?,
        };
        let mut robots = Vec::new();
        let mut agents = Vec::new();
        let pool = PreparationPool::default();
        for (i, (start, mesh)) in starts.iter().zip(meshes).enumerate() {
            tracing::debug!(robot = i, start = ?engine::geometry::xytheta(start), "robot starts");
            let mapper = Mapper::new(MapperOptions {
                scan_matching: scenario.scan_matching,
                loop_closure: scenario.loop_closure.then(LoopOptions::default),
                ..MapperOptions::default()
            })
            .map_err(|e| SimError::Mapping(e.to_string()))?;
            robots.push(SimRobot {
                world_from_start: *start,
                truth: *start,
                truth_at_scan: *start,
                odometry: Odometry::new(*start, scenario.odometry.clone()),
                mapper,
                explorer: Explorer::new(explorer_options(scenario)),
                command: (0.0, 0.0),
                next_scan_s: 0.0,
                next_map_s: 0.0,
                rng: ChaCha8Rng::seed_from_u64(
                    scenario.seed.wrapping_mul(1000).wrapping_add(i as u64 + 1),
                ),
                trajectory: vec![start.translation.vector.into()],
                path: Vec::new(),
                anchors: Vec::new(),
                corrections_seen: 0,
                distance_m: 0.0,
                blocked_steps: 0,
                replay: scenario.replay.as_ref().and_then(|r| {
                    Some(ReplayTrack {
                        scans: r.pieces.get(i)?.clone(),
                        next: 0,
                        raw_odometry: r.raw_odometry,
                    })
                }),
            });
            let config = NodeConfig {
                swarm: swarm.clone(),
                robot: robot_id(i),
                epoch: rng.random(),
                timing: scenario.timing,
                keyframe_interval: 50,
                merge: MergeOptions {
                    threads: 1,
                    ..MergeOptions::default()
                }
                .bending(scenario.bend),
            };
            // One process prepares each map revision once for all agents, as each robot
            // would on its own core (the same cells give the same preparation).
            let mut node = Node::new(config);
            node.share_preparations(pool.clone());
            agents.push(SimAgent {
                node,
                mesh: Some(mesh),
                bytes_sent: 0,
                pending: None,
            });
        }
        let n = scenario.robots;
        Ok(Self {
            world,
            scenario,
            clock,
            robots,
            agents,
            tracks: vec![vec![PairTrack::default(); n]; n],
            evidence: Vec::new(),
            samples: Vec::new(),
            tolerance: Tolerance::default(),
            stride: coverage_stride(world),
            profile: Profile::default(),
        })
    }

    fn now(&self) -> Now {
        Now::of(&*self.clock)
    }

    /// Runs to the end; `hook` is called with the simulated time before every step.
    pub(crate) fn run(
        mut self,
        progress: &mut dyn FnMut(f64),
        hook: &mut dyn FnMut(f64),
    ) -> Result<(Outcome, Vec<M>), SimError> {
        let started = Instant::now();
        let dt = self.scenario.dt_s();
        let steps_total = (self.scenario.seconds / dt).round() as u64;
        let sample_every = ((self.scenario.sample_interval_s / dt).round() as u64).max(1);
        let progress_every = ((1.0 / dt).round() as u64).max(1);
        let mut steps = 0;
        while steps < steps_total {
            steps += 1;
            let t_s = steps as f64 * dt;
            hook(t_s);
            self.clock.advance(Duration::from_secs_f64(dt));
            let t0 = Instant::now();
            self.step(steps, t_s, dt);
            let t1 = Instant::now();
            self.profile.steps_s += (t1 - t0).as_secs_f64();
            if steps % sample_every == 0 {
                self.sample(t_s);
                self.profile.metrics_s += t1.elapsed().as_secs_f64();
                let target = self.scenario.stop_at_coverage;
                if let (Some(share), Some(last)) = (target, self.samples.last()) {
                    if last.team_coverage >= share {
                        tracing::info!(t_s, share, "coverage target reached");
                        break;
                    }
                }
            }
            if steps % progress_every == 0 {
                progress(t_s);
            }
        }
        let sim_s = steps as f64 * dt;
        if self.samples.last().is_none_or(|s| s.t_s < sim_s) {
            self.sample(sim_s);
        }
        Ok(self.finish(sim_s, started.elapsed().as_secs_f64(), steps))
    }
}

/// One robot's step: it follows its command (or its log), and its mapper's pose estimate,
/// with its map when one is due for its agent.
fn step_robot(
    robot: &mut SimRobot,
    world: &World,
    scenario: &Scenario,
    t_s: f64,
    dt: f64,
) -> (Se2, Option<OccupancyGrid>) {
    let scan_period = 1.0 / scenario.lidar.rate_hz;
    let estimate = if let Some(track) = robot.replay.as_mut() {
        replay_step(
            &mut robot.mapper,
            track,
            &mut robot.truth,
            &mut robot.distance_m,
            &robot.world_from_start,
            t_s,
        );
        robot.truth_at_scan = robot.truth;
        robot.mapper.map_from_robot()
    } else {
        drive_step(robot, world, scenario, t_s, dt, scan_period)
    };
    let grid = (t_s >= robot.next_map_s).then(|| {
        robot.next_map_s += scenario.map_interval_s;
        robot.mapper.map().to_grid()
    });
    (estimate, grid)
}

/// One explorer's step on its agent's merged map (its own before anything merged): the
/// robot's next command, and the frontier it heads for, which the agent publishes. A
/// replayed robot follows its log.
fn explore(robot: &mut SimRobot, node: &mut Node, now: Now, t_s: f64) {
    if robot.replay.is_some() {
        return;
    }
    let Some(map) = node.merged().or(node.local_grid()).cloned() else {
        return;
    };
    let Some(pose) = node.local_pose() else {
        return;
    };
    let status = node.peer_status(now);
    let teammates: Vec<Point2<f64>> = status
        .iter()
        .filter_map(|p| p.pose.map(|q| q.translation.vector.into()))
        .collect();
    let claims: Vec<Point2<f64>> = status.iter().filter_map(|p| p.goal).collect();
    let command = robot.explorer.step(&map, &pose, &teammates, &claims, t_s);
    robot.command = (command.v_mps, command.w_rps);
    node.set_goal(command.goal);
}

/// `f` over `items` on rayon's pool (one thread per core), results in item order. Each item
/// is independent work (one robot, one agent), so the result is the same for any number of
/// threads. Items are handed out one at a time as threads free up: a robot replanning or an
/// agent composing takes milliseconds while the others take microseconds, and fixed shares
/// left the other core idle while one waited on its heavy item.
fn in_parallel<T: Send, R: Send>(items: Vec<T>, f: &(dyn Fn(T) -> R + Sync)) -> Vec<R> {
    use rayon::prelude::*;
    items.into_par_iter().with_max_len(1).map(f).collect()
}

/// Feeds the mapper every logged scan due by `t_s` (piece time, from its first scan).
fn replay_step(
    mapper: &mut Mapper,
    track: &mut ReplayTrack,
    truth: &mut Se2,
    distance_m: &mut f64,
    world_from_start: &Se2,
    t_s: f64,
) {
    let Some(t0) = track.scans.first().map(|s| s.stamp_s) else {
        return;
    };
    while let Some(logged) = track.scans.get(track.next) {
        if logged.stamp_s - t0 > t_s {
            break;
        }
        track.next += 1;
        *distance_m +=
            (logged.world_from_laser.translation.vector - truth.translation.vector).norm();
        *truth = logged.world_from_laser;
        let odom = if track.raw_odometry {
            logged.odom_from_robot
        } else {
            world_from_start.inverse() * logged.world_from_laser
        };
        mapper.update(&odom, &scan_of(logged), &Se2::identity());
    }
}

/// One step of a simulated robot: drive its command (stopping at walls), drift, and scan and
/// map when the lidar is due. Returns the robot's pose estimate: the mapper's correction
/// applied to the latest odometry.
fn drive_step(
    robot: &mut SimRobot,
    world: &World,
    scenario: &Scenario,
    t_s: f64,
    dt: f64,
    scan_period: f64,
) -> Se2 {
    let (v, w) = robot.command;
    let motion = scenario.drive.step(world, &robot.truth, v, w, dt);
    robot.distance_m +=
        (motion.world_from_robot.translation.vector - robot.truth.translation.vector).norm();
    robot.blocked_steps += u64::from(motion.blocked);
    robot.truth = motion.world_from_robot;
    let odom = robot.odometry.update(&robot.truth, &mut robot.rng);
    if t_s >= robot.next_scan_s {
        robot.next_scan_s += scan_period;
        let scan = lidar::scan(world, &robot.truth, &scenario.lidar, &mut robot.rng);
        robot.mapper.update(&odom, &scan, &Se2::identity());
        robot.truth_at_scan = robot.truth;
    }
    robot
        .mapper
        .map_from_odom()
        .map_or(odom, |map_from_odom| map_from_odom * odom)
}

impl<'w, M: Mesh> Sim<'w, M> {
    /// One step of every robot and its agent: the robot drives, scans and maps, its agent
    /// handles what the mesh delivered, publishes, starts an estimate and composes, and its
    /// explorer plans on the result.
    ///
    /// Each robot and its agent touch only themselves (each robot has its own random stream),
    /// so they step in parallel, in one phase: a robot matching a scan, an agent composing and
    /// an explorer replanning take milliseconds while the rest take microseconds, and with
    /// one phase for each the other core waited at every barrier. The mesh is read before and
    /// written after, in agent order, so runs stay reproducible.
    ///
    /// An estimate that takes simulated time runs on its own thread from the step it starts
    /// and is taken back exactly `estimate_latency_s` later, waiting for it if need be: the
    /// outcome lands at the same simulated instant however fast the machine is, while the
    /// estimates of several agents and the robots' stepping share the machine's cores.
    fn step(&mut self, step: u64, t_s: f64, dt: f64) {
        let now = self.now();
        let latency_steps =
            (self.scenario.estimate_latency_s / self.scenario.dt_s()).round() as u64;
        // In agent order: what each mesh endpoint delivered, and the estimates due back.
        let mut inboxes = Vec::with_capacity(self.agents.len());
        for agent in &mut self.agents {
            let Some(mesh) = agent.mesh.as_mut() else {
                inboxes.push(None);
                continue;
            };
            let mut events = Vec::new();
            while let Some(event) = mesh.try_recv() {
                events.push(event);
            }
            let due = agent.pending.take_if(|p| step >= p.due_step);
            inboxes.push(Some((events, due)));
        }
        let (world, scenario) = (self.world, self.scenario);
        let inline = latency_steps == 0;
        let work = |((robot, node), inbox): ((&mut SimRobot, &mut Node), Option<Inbox>)| {
            // Every agent of the swarm logs from this one process: say whose line it is. At
            // warn level, so that the default filter's warnings carry it too.
            let _agent = tracing::warn_span!("agent", me = %node.me().robot).entered();
            let t0 = Instant::now();
            let mut stepped = Stepped::default();
            let (estimate, grid) = step_robot(robot, world, scenario, t_s, dt);
            if let Some(grid) = grid {
                node.set_local_grid(grid);
            }
            // A scan matcher's pose is good to a few centimetres; say so.
            node.set_local_pose(
                estimate,
                [0.0025, 0.0, 0.0, 0.0, 0.0025, 0.0, 0.0, 0.0, 0.0003],
                now,
            );
            let t1 = Instant::now();
            if let Some((events, finished)) = inbox {
                for event in events {
                    node.handle(event, now);
                }
                stepped.out = node.poll(now);
                if let Some(pending) = finished {
                    // Joined here rather than before the phase: while this agent waits for
                    // its estimate, the other threads step the other robots and agents. It
                    // lands at the same point of the node's step either way.
                    let started = Instant::now();
                    let outcome = pending.join();
                    stepped.finished = Some((
                        outcome.elapsed.as_secs_f64(),
                        started.elapsed().as_secs_f64(),
                    ));
                    node.finish_estimate(outcome);
                }
                // While one runs, the node starts no other.
                stepped.job = node.start_estimate(now);
                if inline {
                    if let Some(job) = stepped.job.take() {
                        let started = Instant::now();
                        node.finish_estimate(job.run());
                        stepped.inline_s = started.elapsed().as_secs_f64();
                    }
                }
            }
            node.compose(now);
            let t2 = Instant::now();
            explore(robot, node, now, t_s);
            stepped.times = [t1 - t0, t2 - t1, t2.elapsed()].map(|d| d.as_secs_f64());
            stepped
        };
        let pairs = self
            .robots
            .iter_mut()
            .zip(self.agents.iter_mut().map(|a| &mut a.node));
        let stepped = in_parallel(pairs.zip(inboxes).collect(), &work);
        // In agent order again: what each published, and the estimates it started.
        for (agent, stepped) in self.agents.iter_mut().zip(stepped) {
            let [robots_s, agents_s, explore_s] = stepped.times;
            let (ran_s, waited_s) = stepped.finished.unwrap_or_default();
            self.profile.robots_s += robots_s;
            self.profile.agents_s += agents_s - stepped.inline_s - waited_s;
            self.profile.explore_s += explore_s;
            self.profile.estimates_s += stepped.inline_s + ran_s;
            self.profile.estimate_wait_s += waited_s;
            let Some(mesh) = agent.mesh.as_mut() else {
                continue;
            };
            for out in stepped.out {
                let sent = match out {
                    Outgoing::Put { key, payload } => {
                        agent.bytes_sent += payload.len() as u64;
                        mesh.put(&key, payload)
                    }
                    Outgoing::Request { selector } => mesh.request(&selector),
                };
                if let Err(e) = sent {
                    tracing::warn!(robot = %agent.node.me().robot, error = %e, "mesh refused a message");
                }
            }
            if let Some(job) = stepped.job {
                agent.pending = Some(PendingEstimate {
                    handle: std::thread::spawn(move || job.run()),
                    due_step: step + latency_steps,
                });
            }
        }
    }

    fn sample(&mut self, t_s: f64) {
        let now = self.now();
        let n = self.robots.len();
        let mut merged_coverage = Vec::with_capacity(n);
        let mut local_coverage = Vec::with_capacity(n);
        let mut pose_error_m = Vec::with_capacity(n);
        let locals: Vec<Option<Arc<OccupancyGrid>>> = self
            .agents
            .iter()
            .map(|a| a.node.local_grid().cloned())
            .collect();
        let starts: Vec<Se2> = self.robots.iter().map(|r| r.world_from_start).collect();
        for robot in &mut self.robots {
            let now = (robot.mapper.map_from_robot(), robot.truth_at_scan);
            let moved = robot.path.last().is_none_or(|(m, _)| {
                let d = m.inverse() * now.0;
                d.translation.vector.norm() >= 0.25 || d.rotation.angle().abs() >= 5f64.to_radians()
            });
            if moved {
                robot.path.push(now);
                robot.anchors.push(robot.mapper.anchor());
            }
            let corrections = robot.mapper.loop_stats().map_or(0, |l| l.corrections);
            if corrections != robot.corrections_seen {
                robot.corrections_seen = corrections;
                for ((pose, _), anchor) in robot.path.iter_mut().zip(&robot.anchors) {
                    if let Some(moved) = anchor.and_then(|a| robot.mapper.pose_at(&a)) {
                        *pose = moved;
                    }
                }
            }
        }
        let drifts: Vec<metrics::Drift> = self
            .robots
            .iter()
            .map(|r| metrics::Drift::new(&r.world_from_start, &r.path))
            .collect();
        // Coverage reads every world cell per map: the costly part, each agent's own.
        type Maps = (Option<Arc<OccupancyGrid>>, Option<Arc<OccupancyGrid>>, Se2);
        let maps: Vec<Maps> = self
            .agents
            .iter()
            .zip(&locals)
            .zip(&starts)
            .map(|((agent, local), start)| {
                let merged = agent.node.merged().cloned().or_else(|| local.clone());
                (merged, local.clone(), *start)
            })
            .collect();
        let (world, stride) = (self.world, self.stride);
        // The team's coverage reads every world cell once more: beside the agents' own.
        let (covers, team_coverage) = rayon::join(
            || {
                in_parallel(maps, &|(merged, local, start)| {
                    let cover = |g: Option<Arc<OccupancyGrid>>| {
                        g.map_or(0.0, |g| metrics::coverage(world, &g, &start, stride))
                    };
                    (cover(merged), cover(local))
                })
            },
            || metrics::team_coverage(world, &starts, &locals, stride),
        );
        // Each placement judged where the maps overlap, each map through its drift, the peer's
        // map carried as the agent carries it (bent or rigid); every agent's on its own thread.
        let nodes: Vec<&Node> = self.agents.iter().map(|a| &a.node).collect();
        let overlaps: Vec<Vec<Option<(f64, f64)>>> = in_parallel((0..n).collect(), &|k| {
            (0..n)
                .map(|j| {
                    if j == k {
                        return None;
                    }
                    let node = nodes[k];
                    let placed = node.placement(&current_map(node, j)?)?;
                    let own = locals[k].as_deref()?;
                    let peer = peer_grid(node, j)?;
                    metrics::overlap_error(
                        &|p| placed.local(p),
                        own,
                        &drifts[k],
                        &peer,
                        &drifts[j],
                        OVERLAP_SAMPLES,
                    )
                })
                .collect()
        });
        for (k, (robot, agent)) in self.robots.iter_mut().zip(&self.agents).enumerate() {
            robot.trajectory.push(robot.truth.translation.vector.into());
            let truth_in_map = robot.world_from_start.inverse() * robot.truth;
            let estimate = agent.node.local_pose().unwrap_or_else(Se2::identity);
            pose_error_m.push(metrics::transform_error(&estimate, &truth_in_map).0);
            let (merged, local) = covers[k];
            merged_coverage.push(merged);
            local_coverage.push(local);
            for (j, track) in self.tracks[k].iter_mut().enumerate() {
                if j == k {
                    continue;
                }
                let truth = starts[k].inverse() * starts[j];
                let estimate = placement(&agent.node, j);
                let was_false = track.ever_false();
                track.sample(t_s, estimate.as_ref(), &truth, &self.tolerance);
                let overlap = overlaps[k][j];
                if let Some((m, deg)) = overlap.filter(|_| estimate.is_some()) {
                    if m > 0.5 * self.tolerance.false_m || deg > 0.5 * self.tolerance.false_deg {
                        tracing::debug!(
                            t_s,
                            agent = k,
                            peer = j,
                            overlap_error_m = m,
                            overlap_error_deg = deg,
                            "placement far off where the maps overlap"
                        );
                    }
                }
                track.sample_overlap(t_s, estimate.is_some(), overlap, &self.tolerance);
                if track.ever_false() && !was_false {
                    // The maps as the estimate that placed the peer saw them, so that a rerun
                    // judges what the agent judged.
                    let node = &agent.node;
                    let estimated = |key: Option<MapKey>| {
                        key.and_then(|key| node.estimated_grid(&key).cloned().map(Arc::new))
                    };
                    let agent_map =
                        estimated(Some(node.me().clone())).or_else(|| locals[k].clone());
                    let peer_map = estimated(current_map(node, j)).or_else(|| peer_grid(node, j));
                    if let (Some(estimate), Some(agent_map), Some(peer_map)) =
                        (estimate, agent_map, peer_map)
                    {
                        self.evidence.push(FalseMergeEvidence {
                            t_s,
                            agent: k,
                            peer: j,
                            estimate,
                            truth,
                            agent_map,
                            peer_map,
                            heard_links: node.heard_peer_links(now),
                        });
                    }
                }
            }
        }
        self.samples.push(Sample {
            t_s,
            merged_coverage,
            local_coverage,
            team_coverage,
            pose_error_m,
        });
    }

    fn finish(mut self, sim_s: f64, wall_s: f64, steps: u64) -> (Outcome, Vec<M>) {
        let now = Now::of(&*self.clock);
        // Estimates still running are taken, as if the run ended once they had landed.
        for agent in &mut self.agents {
            if let Some(pending) = agent.pending.take() {
                let outcome = pending.join();
                self.profile.estimates_s += outcome.elapsed.as_secs_f64();
                agent.node.finish_estimate(outcome);
            }
        }
        let mut agents = Vec::new();
        let mut meshes = Vec::new();
        for (k, ((robot, agent), pairs)) in self
            .robots
            .into_iter()
            .zip(self.agents)
            .zip(self.tracks)
            .enumerate()
        {
            let node = &agent.node;
            let status = node.peer_status(now);
            let believed_positions = (0..pairs.len())
                .map(|j| {
                    if j == k {
                        node.local_pose().map(|p| p.translation.vector.into())
                    } else {
                        status
                            .iter()
                            .find(|p| p.robot == robot_id(j))
                            .and_then(|p| p.pose)
                            .map(|p| p.translation.vector.into())
                    }
                })
                .collect();
            let estimate = node.local_pose().unwrap_or_else(Se2::identity);
            let truth_in_map = robot.world_from_start.inverse() * robot.truth;
            let pose_error = metrics::transform_error(&estimate, &truth_in_map);
            agents.push(AgentOutcome {
                robot: robot_id(k),
                world_from_map: robot.world_from_start,
                merged: node.merged().or(node.local_grid()).cloned(),
                local: node.local_grid().cloned(),
                believed_positions,
                pairs,
                stats: node.stats(),
                bytes_sent: agent.bytes_sent,
                trajectory: robot.trajectory,
                path: robot.path,
                distance_m: robot.distance_m,
                pose_error,
                explored: robot.explorer.done(),
                blocked_steps: robot.blocked_steps,
                loops: robot.mapper.loop_stats(),
            });
            meshes.extend(agent.mesh);
        }
        let outcome = Outcome {
            sim_s,
            wall_s,
            steps,
            samples: self.samples,
            agents,
            tolerance: self.tolerance,
            profile: self.profile,
            false_merge_evidence: self.evidence,
        };
        (outcome, meshes)
    }
}

/// The agent's copy of robot `j`'s current map.
fn peer_grid(node: &Node, j: usize) -> Option<Arc<OccupancyGrid>> {
    node.peers().map(&current_map(node, j)?)?.grid().cloned()
}

/// Agent's current placement of robot `j`'s current map.
fn placement(node: &Node, j: usize) -> Option<Se2> {
    node.placement(&current_map(node, j)?)
        .map(|p| p.my_from_map)
}

/// The key of robot `j`'s current map, as the agent knows it.
fn current_map(node: &Node, j: usize) -> Option<MapKey> {
    let robot = robot_id(j);
    let epoch = node.peers().peer(&robot).and_then(|p| p.epoch)?;
    Some(MapKey { robot, epoch })
}
