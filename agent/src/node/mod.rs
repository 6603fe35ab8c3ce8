//! The agent's core, without I/O: a state machine fed with mesh events, local map updates and
//! the time, that says what to publish and when to merge. The async runtime
//! ([`crate::runtime`]) and the simulator drive it; tests step it by hand.
//!
//! - [`peers`]: the peer table (per robot and per map).
//! - [`merger`]: estimate jobs (pure, run on any thread) and composition.
//!
//! A node never waits: [`Node::poll`] returns messages to send, [`Node::start_estimate`] hands
//! out a job when one is due, and [`Node::finish_estimate`] takes its outcome back. Time comes
//! in as [`Now`] on every call.

pub mod merger;
pub mod peers;

use crate::convert;
use crate::mesh::MeshEvent;
use engine::align::PairAlignment;
use engine::compose::{ComposeInput, ComposeItem, Compositor};
use engine::features::FeatureSet;
use engine::geometry::{Se2, xytheta};
use engine::grid::OccupancyGrid;
use engine::merge::{MergeOptions, PairHint, PairReport};
use merger::{EstimateJob, EstimateOutcome, MergeInput, Placed, PreparationPool, Prepared};
use nalgebra::Point2;
use peers::{GridOutcome, MapKey, PeerGoal, PeerPose, PeerTable};
use protocol::{
    Body, GoalBody, GridEncoder, GridEncoderConfig, KeyKind, Link, LinksBody, Meta, PoseBody,
    RobotId, SnapshotBody, SwarmId, key, parse_key, swarm_wildcard,
};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

/// The time, as every node call takes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Now {
    /// Monotonic time: rates, timeouts and ages.
    pub mono: Duration,
    /// This robot's wall clock, for stamps only.
    pub unix_nanos: u64,
}

impl Now {
    /// Reads a clock.
    pub fn of(clock: &dyn crate::clock::Clock) -> Self {
        Self {
            mono: clock.now(),
            unix_nanos: clock.unix_nanos(),
        }
    }
}

/// Rates and intervals of a node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    /// Least time between two grid messages.
    pub grid_interval: Duration,
    /// Time between two pose messages.
    pub pose_interval: Duration,
    /// Time between two links messages when nothing changed (late joiners get them).
    pub links_interval: Duration,
    /// Least time between the starts of two estimates for maps that changed (a new map is
    /// estimated at once).
    pub estimate_interval: Duration,
    /// Least time between two compositions of the merged map (20 Hz by default).
    pub compose_interval: Duration,
    /// Least time between two snapshot requests to one peer.
    pub snapshot_retry: Duration,
    /// A peer's exploration goal not heard again within this long counts as withdrawn.
    pub goal_expiry: Duration,
}

impl Default for Timing {
    fn default() -> Self {
        Self {
            grid_interval: Duration::from_millis(250),
            pose_interval: Duration::from_millis(200),
            links_interval: Duration::from_secs(5),
            estimate_interval: Duration::from_secs(2),
            compose_interval: Duration::from_millis(50),
            snapshot_retry: Duration::from_secs(1),
            goal_expiry: Duration::from_secs(3),
        }
    }
}

/// Everything a node is made from.
#[derive(Debug, Clone)]
pub struct NodeConfig {
    /// The swarm.
    pub swarm: SwarmId,
    /// This robot.
    pub robot: RobotId,
    /// Random id of this robot's map frame.
    pub epoch: u64,
    /// Rates.
    pub timing: Timing,
    /// Deltas between two grid keyframes (0: only when needed).
    pub keyframe_interval: u32,
    /// Merge engine parameters.
    pub merge: MergeOptions,
}

/// Something the node wants sent.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outgoing {
    /// Publish `payload` on `key`.
    Put {
        /// Key expression.
        key: String,
        /// Encoded envelope.
        payload: Vec<u8>,
    },
    /// Ask the queryables matching `selector` for their snapshots.
    Request {
        /// Key expression, maybe with wildcards.
        selector: String,
    },
}

/// Counters, for the status page, logs and benchmarks.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NodeStats {
    /// Messages accepted.
    pub received: u64,
    /// Messages refused (undecodable, misaddressed, invalid).
    pub rejected: u64,
    /// Snapshot requests sent.
    pub snapshot_requests: u64,
    /// Estimates finished.
    pub estimates: u64,
    /// Duration of the last estimate.
    pub last_estimate: Duration,
    /// Pairs in the last estimate, and how many of them were re-verified rather than searched.
    pub last_pairs: (usize, usize),
    /// Pairs of the last estimate taken as settled: verified lately on nearly the same maps,
    /// neither searched nor re-verified.
    pub last_settled_pairs: usize,
    /// Compositions of the merged map.
    pub compositions: u64,
    /// Duration of the last composition.
    pub last_compose: Duration,
}

/// A peer as the status reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct PeerStatus {
    /// Its id.
    pub robot: RobotId,
    /// Its liveliness token is present.
    pub alive: bool,
    /// How long ago we heard from it.
    pub last_seen_ago: Option<Duration>,
    /// Its current map epoch.
    pub epoch: Option<u64>,
    /// Its current map's revision here.
    pub grid_revision: Option<u64>,
    /// Where its current map sits in mine, if merged.
    pub placed: Option<Placed>,
    /// Its pose in my map frame.
    pub pose: Option<Se2>,
    /// Standard deviation of that pose: (position metres, heading radians).
    pub pose_sigma: Option<(f64, f64)>,
    /// Maps of earlier epochs still merged.
    pub older_maps: usize,
    /// The frontier it is heading for, in my map frame (if its map is merged and its claim
    /// was heard within [`Timing::goal_expiry`]).
    pub goal: Option<Point2<f64>>,
}

struct Local {
    grid: Option<Arc<OccupancyGrid>>,
    revision: u64,
    pose: Option<(Se2, [f64; 9], Duration)>,
    features: Option<(u64, Arc<FeatureSet>)>,
    /// The exploration goal in my map frame; `Some(None)` once a goal was withdrawn, so that
    /// the withdrawal goes out too.
    goal: Option<Option<Point2<f64>>>,
}

struct Publisher {
    encoder: GridEncoder,
    seq: BTreeMap<KeyKind, u64>,
    grid_sent_at: Option<Duration>,
    pose_sent_at: Option<Duration>,
    goal_sent_at: Option<Duration>,
    goal_changed: bool,
    links_sent_at: Option<Duration>,
    features_sent: Option<u64>,
    links_changed: bool,
    asked_everyone: bool,
}

impl Publisher {
    /// The next sequence number on `kind`'s stream.
    fn next_seq(&mut self, kind: KeyKind) -> u64 {
        let seq = self.seq.entry(kind).or_insert(0);
        *seq += 1;
        *seq
    }

    fn last_seq(&self, kind: KeyKind) -> u64 {
        self.seq.get(&kind).copied().unwrap_or(0)
    }
}

/// The merge's state in the node.
#[derive(Default)]
struct MergeState {
    cache: BTreeMap<MapKey, Prepared>,
    placed: BTreeMap<MapKey, Placed>,
    estimated: Vec<(MapKey, u64)>,
    hints_seen: u64,
    hints_version: u64,
    in_flight: bool,
    started_at: Option<Duration>,
    merged: Option<Arc<OccupancyGrid>>,
    compose_dirty: bool,
    composed_at: Option<Duration>,
    compositor: Option<Compositor>,
    compose_ids: BTreeMap<MapKey, u64>,
    /// Known cells per map revision (counted once per revision).
    known: BTreeMap<MapKey, (u64, usize)>,
    /// Known cells of each input of the estimate in flight.
    started_known: BTreeMap<MapKey, usize>,
    /// Pairs whose last try failed: (known cells of both maps, when); see [`search_again`].
    failed: BTreeMap<(MapKey, MapKey), (usize, usize, Duration)>,
    /// Pairs this node's last estimates verified, in the order they were aligned in; see
    /// [`Verified`].
    verified: BTreeMap<(MapKey, MapKey), Verified>,
    /// Preparations shared with the other nodes of this process, if any.
    pool: Option<PreparationPool>,
    /// The revision of each map that estimates take; see [`Rung`].
    rungs: BTreeMap<MapKey, Rung>,
}

/// The revision of a map that estimates align: the first revision seen whose known cells
/// reached its rung of a ladder of [`RUNG_GROWTH`] steps, kept while later revisions stay on
/// that rung. An estimate finds where a map's frame lies, which a map grown by a few percent
/// does not move, while preparing each new revision (fields, features, a coarse copy) was the
/// largest part of estimating. The rung depends only on the map's revisions, so every agent
/// that heard them takes the same revision and the preparation is shared; composition still
/// takes every new revision.
#[derive(Debug, Clone)]
struct Rung {
    step: i64,
    revision: u64,
    grid: Arc<OccupancyGrid>,
    features: Option<Arc<FeatureSet>>,
    known_cells: usize,
}

/// Known cells grow by this factor from one rung to the next.
const RUNG_GROWTH: f64 = 1.05;

/// The rung of a map that knows `known` cells.
fn rung_step(known: usize) -> i64 {
    if known == 0 {
        -1
    } else {
        ((known as f64).ln() / RUNG_GROWTH.ln()).floor() as i64
    }
}

/// A pair this node verified: the known cells of both maps then, when, and the alignment.
/// Until either map grows by [`SETTLED_GROWTH`] or [`SETTLED_FOR`] has passed, the pair is
/// taken as settled: re-verifying it would put it where it is, at the cost of most of an
/// estimate (with N maps there are N(N-1)/2 pairs to re-verify, at every agent).
struct Verified {
    known: (usize, usize),
    at: Duration,
    alignment: PairAlignment,
}

/// A verified pair stays settled until one of its maps has this factor of known cells...
const SETTLED_GROWTH: f64 = 1.1;
/// ...or for this long.
const SETTLED_FOR: Duration = ESTIMATE_REFRESH;

/// An input that grew by this factor of known cells since the last estimate is worth a new
/// one...
const ESTIMATE_GROWTH: f64 = 1.2;
/// ...and every map that changed at all gets one at least this often.
const ESTIMATE_REFRESH: Duration = Duration::from_secs(20);

/// A failed pair is searched again once either map knows this many times more cells...
const SEARCH_AGAIN_GROWTH: f64 = 1.5;
/// ...or this long after the failure, whichever comes first. Searches are the expensive part
/// of an estimate; maps that did not overlap a moment ago rarely do until one has grown.
const SEARCH_AGAIN_AFTER: Duration = Duration::from_secs(60);

/// Whether a pair that failed with `(known_a, known_b)` cells at `failed_at` is worth
/// searching again now that the maps know `(now_a, now_b)`.
fn search_again(
    failed: (usize, usize, Duration),
    now_a: usize,
    now_b: usize,
    now: Duration,
) -> bool {
    let grown = |now: usize, then: usize| now as f64 >= then as f64 * SEARCH_AGAIN_GROWTH;
    grown(now_a, failed.0)
        || grown(now_b, failed.1)
        || now.saturating_sub(failed.2) >= SEARCH_AGAIN_AFTER
}

/// The agent's core; see the [module docs](self).
pub struct Node {
    config: NodeConfig,
    me: MapKey,
    local: Local,
    publisher: Publisher,
    peers: PeerTable,
    want_snapshot: Vec<RobotId>,
    merge: MergeState,
    stats: NodeStats,
}

/// Room kept around the merged map's extent for maps that grow (cells on each side), so that
/// exploring robots rarely force a full recomposition.
const COMPOSE_SLACK_CELLS: u32 = 64;

/// Stream numbers for [`peers::Peer::fresh`].
const STREAM_POSE: u8 = 0;
const STREAM_LINKS: u8 = 1;
const STREAM_FEATURES: u8 = 2;
const STREAM_GOAL: u8 = 3;

impl Node {
    /// A node that knows nothing yet.
    pub fn new(config: NodeConfig) -> Self {
        let encoder = GridEncoder::new(GridEncoderConfig {
            keyframe_interval: config.keyframe_interval,
        });
        let me = MapKey {
            robot: config.robot.clone(),
            epoch: config.epoch,
        };
        Self {
            config,
            me,
            local: Local {
                grid: None,
                revision: 0,
                pose: None,
                features: None,
                goal: None,
            },
            publisher: Publisher {
                encoder,
                seq: BTreeMap::new(),
                grid_sent_at: None,
                pose_sent_at: None,
                goal_sent_at: None,
                goal_changed: false,
                links_sent_at: None,
                features_sent: None,
                links_changed: false,
                asked_everyone: false,
            },
            peers: PeerTable::default(),
            want_snapshot: Vec::new(),
            merge: MergeState::default(),
            stats: NodeStats::default(),
        }
    }

    /// This node's configuration.
    pub fn config(&self) -> &NodeConfig {
        &self.config
    }

    /// Counters.
    pub fn stats(&self) -> NodeStats {
        self.stats
    }

    /// The local map changed. A grid equal to the current one is ignored.
    pub fn set_local_grid(&mut self, grid: OccupancyGrid) {
        if let Some(current) = &self.local.grid {
            if current.geometry() == grid.geometry() && current.cells() == grid.cells() {
                return;
            }
        }
        self.local.grid = Some(Arc::new(grid));
        self.local.revision += 1;
        self.merge.compose_dirty = true;
        let me = self.me.clone();
        self.climb(&me);
    }

    /// The robot moved: `map_from_robot` in its own map frame, observed at `observed_at`.
    pub fn set_local_pose(&mut self, map_from_robot: Se2, covariance: [f64; 9], now: Now) {
        self.local.pose = Some((map_from_robot, covariance, now.mono));
    }

    /// The robot is heading for `goal` (a frontier, in my map frame), or for nothing. The claim
    /// goes out at once when it changes and again at the pose rate.
    pub fn set_goal(&mut self, goal: Option<Point2<f64>>) {
        let finite = goal.is_none_or(|p| p.x.is_finite() && p.y.is_finite());
        if !finite || self.local.goal == Some(goal) {
            return;
        }
        // Nothing to withdraw if no goal was ever set.
        if goal.is_none() && self.local.goal.is_none() {
            return;
        }
        self.local.goal = Some(goal);
        self.publisher.goal_changed = true;
    }

    /// The local grid, if any.
    pub fn local_grid(&self) -> Option<&Arc<OccupancyGrid>> {
        self.local.grid.as_ref()
    }

    /// The merged map, in my map frame.
    pub fn merged(&self) -> Option<&Arc<OccupancyGrid>> {
        self.merge.merged.as_ref()
    }

    /// The peer table.
    pub fn peers(&self) -> &PeerTable {
        &self.peers
    }

    fn meta(&mut self, kind: KeyKind, now: Now) -> Meta {
        Meta {
            sender: self.config.robot.clone(),
            map_epoch: self.config.epoch,
            seq: self.publisher.next_seq(kind),
            stamp_nanos: now.unix_nanos,
        }
    }

    fn put(&mut self, kind: KeyKind, body: &Body, now: Now, out: &mut Vec<Outgoing>) {
        let meta = self.meta(kind, now);
        match protocol::encode(&meta, body) {
            Ok(payload) => out.push(Outgoing::Put {
                key: key(&self.config.swarm, &self.config.robot, kind),
                payload,
            }),
            Err(e) => tracing::error!(%kind, error = %e, "could not encode a message; not sent"),
        }
    }

    /// Takes one mesh event.
    pub fn handle(&mut self, event: MeshEvent, now: Now) {
        match event {
            MeshEvent::Sample { key, payload } => self.on_message(&key, &payload, false, now),
            MeshEvent::Reply { key, payload } => self.on_message(&key, &payload, true, now),
            MeshEvent::Liveliness { robot, alive } => self.on_liveliness(robot, alive, now),
            MeshEvent::Query { key, reply } => {
                if let Some(bytes) = self.snapshot_bytes(now) {
                    reply.send(bytes);
                } else {
                    tracing::debug!(%key, "asked for a snapshot before having a grid");
                }
            }
        }
    }

    fn on_liveliness(&mut self, robot: RobotId, alive: bool, now: Now) {
        if robot == self.config.robot {
            return;
        }
        let Some(peer) = self.peers.peer_mut(&robot) else {
            tracing::warn!(%robot, "too many peers; ignoring one more");
            return;
        };
        let arrived = alive && !peer.alive;
        peer.alive = alive;
        if arrived {
            // A newcomer should hear our links before it searches what we already found.
            self.publisher.links_changed = true;
        }
        if alive {
            peer.last_seen = Some(now.mono);
            let has_grid = peer.epoch.is_some_and(|epoch| {
                self.peers
                    .map(&MapKey {
                        robot: robot.clone(),
                        epoch,
                    })
                    .is_some_and(|m| m.grid().is_some())
            });
            if !has_grid {
                self.want_snapshot.push(robot.clone());
            }
            tracing::info!(%robot, "peer is alive");
        } else {
            tracing::info!(%robot, "peer left; its map stays in the merge");
        }
    }

    fn reject(&mut self, key: &str, why: impl std::fmt::Display) {
        self.stats.rejected += 1;
        tracing::warn!(%key, reason = %why, "message refused");
    }

    fn on_message(&mut self, key_expr: &str, payload: &[u8], is_reply: bool, now: Now) {
        let parsed = match parse_key(key_expr) {
            Ok(parsed) => parsed,
            Err(e) => return self.reject(key_expr, e),
        };
        if parsed.swarm != self.config.swarm || parsed.robot == self.config.robot {
            return;
        }
        let message = match protocol::decode(payload) {
            Ok(message) => message,
            Err(e) => return self.reject(key_expr, e),
        };
        let meta = &message.header.meta;
        if meta.sender != parsed.robot {
            return self.reject(
                key_expr,
                format!("sent by `{}` on another robot's key", meta.sender),
            );
        }
        let expected = match message.body {
            Body::Grid(_) => KeyKind::Grid,
            Body::Features(_) => KeyKind::Features,
            Body::Pose(_) => KeyKind::Pose,
            Body::Links(_) => KeyKind::Links,
            Body::Snapshot(_) => KeyKind::Snapshot,
            Body::Goal(_) => KeyKind::Goal,
            _ => return self.reject(key_expr, "unknown body"),
        };
        if expected != parsed.kind || (expected == KeyKind::Snapshot) != is_reply {
            return self.reject(
                key_expr,
                format!("a {expected} body on a {} key", parsed.kind),
            );
        }
        let robot = parsed.robot;
        let epoch = meta.map_epoch;
        let seq = meta.seq;
        let Some(peer) = self.peers.peer_mut(&robot) else {
            tracing::warn!(%robot, "too many peers; ignoring one more");
            return;
        };
        self.stats.received += 1;
        peer.last_seen = Some(now.mono);
        if peer.epoch != Some(epoch) {
            if let Some(old) = peer.epoch {
                tracing::info!(%robot, old, new = epoch, "peer started a new map");
            }
            peer.epoch = Some(epoch);
        }
        let map_key = MapKey {
            robot: robot.clone(),
            epoch,
        };
        match message.body {
            Body::Grid(body) => {
                let outcome = self
                    .peers
                    .map_mut(&map_key)
                    .apply_grid(seq, &body, now.mono);
                self.on_grid_outcome(&map_key, outcome, key_expr);
            }
            Body::Snapshot(snapshot) => {
                let outcome = self.peers.map_mut(&map_key).apply_snapshot(
                    seq,
                    &snapshot.grid,
                    snapshot.features.as_ref(),
                    now.mono,
                );
                self.on_grid_outcome(&map_key, outcome, key_expr);
            }
            Body::Features(body) if peer.fresh(epoch, STREAM_FEATURES, seq) => {
                self.peers.map_mut(&map_key).set_features(&body);
                self.climb(&map_key);
            }
            Body::Pose(body) if peer.fresh(epoch, STREAM_POSE, seq) => {
                let age = Duration::from_nanos(body.age_nanos);
                peer.pose = Some(PeerPose {
                    epoch,
                    map_from_robot: convert::se2_of(&body.map_from_robot),
                    covariance: body.covariance,
                    observed_at: now.mono.saturating_sub(age),
                });
            }
            Body::Goal(body) if peer.fresh(epoch, STREAM_GOAL, seq) => {
                peer.goal = Some(PeerGoal {
                    epoch,
                    target: body.target.map(|[x, y]| Point2::new(x, y)),
                    heard_at: now.mono,
                });
            }
            Body::Links(body) if peer.fresh(epoch, STREAM_LINKS, seq) => {
                // Links are re-sent now and then; only news is worth a new estimate.
                let news = peer
                    .links
                    .as_ref()
                    .is_none_or(|(e, old)| *e != epoch || !same_links(old, &body.links));
                peer.links = Some((epoch, body.links));
                if news {
                    self.merge.hints_version += 1;
                }
            }
            _ => {}
        }
    }

    fn on_grid_outcome(&mut self, map_key: &MapKey, outcome: GridOutcome, key_expr: &str) {
        match outcome {
            GridOutcome::Applied(revision) => {
                tracing::debug!(robot = %map_key.robot, revision, "peer grid updated");
                if self.merge.placed.contains_key(map_key) {
                    self.merge.compose_dirty = true;
                }
                self.climb(map_key);
            }
            GridOutcome::Stale => {}
            GridOutcome::NeedSnapshot => {
                tracing::debug!(robot = %map_key.robot, "gap in a peer's grid stream");
                self.want_snapshot.push(map_key.robot.clone());
            }
            GridOutcome::Invalid(why) => self.reject(key_expr, why),
        }
    }

    /// Our snapshot, encoded: the keyframe our next delta builds on, and our features.
    fn snapshot_bytes(&mut self, now: Now) -> Option<Vec<u8>> {
        let grid = self.publisher.encoder.current_keyframe()?;
        let features = self.local.features.as_ref().and_then(|(revision, f)| {
            (Some(*revision) == self.publisher.encoder.revision())
                .then(|| convert::features_body_of(f, *revision))
        });
        let meta = Meta {
            sender: self.config.robot.clone(),
            map_epoch: self.config.epoch,
            seq: self.publisher.last_seq(KeyKind::Grid),
            stamp_nanos: now.unix_nanos,
        };
        let body = Body::Snapshot(Box::new(SnapshotBody { grid, features }));
        match protocol::encode(&meta, &body) {
            Ok(bytes) => Some(bytes),
            Err(e) => {
                tracing::error!(error = %e, "could not encode our snapshot");
                None
            }
        }
    }

    /// What to send now.
    pub fn poll(&mut self, now: Now) -> Vec<Outgoing> {
        let mut out = Vec::new();
        let timing = self.config.timing;
        let due = |last: Option<Duration>, every: Duration| {
            last.is_none_or(|t| now.mono.saturating_sub(t) >= every)
        };
        if !self.publisher.asked_everyone {
            self.publisher.asked_everyone = true;
            out.push(Outgoing::Request {
                selector: swarm_wildcard(&self.config.swarm, KeyKind::Snapshot),
            });
        }
        // Grid: keyframes and deltas, at most at the grid rate.
        if let Some(grid) = self.local.grid.clone() {
            let unsent = self.publisher.encoder.revision() != Some(self.local.revision);
            if unsent && due(self.publisher.grid_sent_at, timing.grid_interval) {
                let snapshot = convert::snapshot_of(&grid, self.local.revision);
                match self.publisher.encoder.next(&snapshot) {
                    Ok(Some(body)) => {
                        self.publisher.grid_sent_at = Some(now.mono);
                        self.put(KeyKind::Grid, &Body::Grid(body), now, &mut out);
                    }
                    Ok(None) => {}
                    Err(e) => tracing::error!(error = %e, "local grid cannot be sent"),
                }
            }
        }
        // Features: once per revision they were computed on, if that revision went out.
        if let Some((revision, features)) = self.local.features.clone() {
            let sent = self.publisher.encoder.revision() == Some(revision);
            if sent && self.publisher.features_sent != Some(revision) {
                self.publisher.features_sent = Some(revision);
                let body = Body::Features(convert::features_body_of(&features, revision));
                self.put(KeyKind::Features, &body, now, &mut out);
            }
        }
        // Pose, at the pose rate.
        if let Some((map_from_robot, covariance, observed_at)) = self.local.pose {
            if due(self.publisher.pose_sent_at, timing.pose_interval) {
                self.publisher.pose_sent_at = Some(now.mono);
                let age = now.mono.saturating_sub(observed_at);
                let body = Body::Pose(PoseBody {
                    map_from_robot: convert::pose2_of(&map_from_robot),
                    covariance,
                    stamp_nanos: now.unix_nanos,
                    age_nanos: u64::try_from(age.as_nanos()).unwrap_or(u64::MAX),
                });
                self.put(KeyKind::Pose, &body, now, &mut out);
            }
        }
        // Goal: when it changes, and at the pose rate.
        if let Some(goal) = self.local.goal {
            if self.publisher.goal_changed || due(self.publisher.goal_sent_at, timing.pose_interval)
            {
                self.publisher.goal_changed = false;
                self.publisher.goal_sent_at = Some(now.mono);
                let body = Body::Goal(GoalBody {
                    target: goal.map(|p| [p.x, p.y]),
                });
                self.put(KeyKind::Goal, &body, now, &mut out);
            }
        }
        // Links: when they change, and now and then for late joiners.
        let links = self.links();
        if !links.is_empty()
            && (self.publisher.links_changed
                || due(self.publisher.links_sent_at, timing.links_interval))
        {
            self.publisher.links_changed = false;
            self.publisher.links_sent_at = Some(now.mono);
            self.put(
                KeyKind::Links,
                &Body::Links(LinksBody { links }),
                now,
                &mut out,
            );
        }
        // Snapshots of peers whose streams we cannot follow.
        let mut asked: Vec<RobotId> = std::mem::take(&mut self.want_snapshot);
        asked.sort();
        asked.dedup();
        for robot in asked {
            let Some(peer) = self.peers.peer_mut(&robot) else {
                continue;
            };
            if !due(peer.snapshot_asked_at, timing.snapshot_retry) {
                // Asked recently; ask again later if still needed.
                self.want_snapshot.push(robot);
                continue;
            }
            peer.snapshot_asked_at = Some(now.mono);
            self.stats.snapshot_requests += 1;
            out.push(Outgoing::Request {
                selector: key(&self.config.swarm, &robot, KeyKind::Snapshot),
            });
        }
        out
    }

    /// Our links: where each merged peer map sits in mine.
    fn links(&self) -> Vec<Link> {
        self.merge
            .placed
            .iter()
            .filter(|(k, _)| **k != self.me)
            .take(protocol::MAX_LINKS)
            .map(|(k, p)| Link {
                peer: k.robot.clone(),
                sender_map_epoch: self.config.epoch,
                peer_map_epoch: k.epoch,
                sender_map_from_peer_map: convert::pose2_of(&p.my_from_map),
                confidence: p.confidence as f32,
                acceptance: p.acceptance as f32,
                inliers: u32::try_from(p.agreeing_cells).unwrap_or(u32::MAX),
                sender_grid_revision: self.merge.placed.get(&self.me).map_or(0, |me| me.revision),
                peer_grid_revision: p.revision,
            })
            .collect()
    }

    /// The maps an estimate can take, at their rungs: own map first, then every peer map
    /// with a grid.
    fn mergeable(&self) -> impl Iterator<Item = (&MapKey, &Rung)> {
        let own = self
            .local
            .grid
            .as_ref()
            .and_then(|_| self.merge.rungs.get_key_value(&self.me));
        let peers = self.peers.maps().filter_map(|(k, m)| {
            m.grid()?;
            self.merge.rungs.get_key_value(k)
        });
        own.into_iter().chain(peers)
    }

    /// Puts the map `key` on its rung after a new revision or new features: a new rung when
    /// its known cells climbed to one (or it had none), else the rung's revision stays, and
    /// takes the owner's features for it if they came after the grid.
    fn climb(&mut self, key: &MapKey) {
        let (grid, revision, features) = if *key == self.me {
            let Some(grid) = self.local.grid.clone() else {
                return;
            };
            (grid, self.local.revision, None)
        } else {
            let Some(map) = self.peers.map(key) else {
                return;
            };
            let (Some(grid), Some(revision)) = (map.grid().cloned(), map.revision()) else {
                return;
            };
            (grid, revision, map.features().cloned())
        };
        let known_cells = self.known_cells(key, revision, &grid);
        let step = rung_step(known_cells);
        match self.merge.rungs.get_mut(key) {
            Some(rung) if rung.step == step && rung.revision <= revision => {
                if rung.revision == revision && rung.features.is_none() {
                    rung.features = features;
                }
            }
            _ => {
                self.merge.rungs.insert(
                    key.clone(),
                    Rung {
                        step,
                        revision,
                        grid,
                        features,
                        known_cells,
                    },
                );
            }
        }
    }

    /// The maps an estimate would run on, own map first, at their rungs.
    fn inputs(&mut self) -> Vec<MergeInput> {
        // Maps no longer heard of leave their rungs behind.
        let live: Vec<MapKey> = self.mergeable().map(|(k, _)| k.clone()).collect();
        self.merge.rungs.retain(|k, _| live.contains(k));
        self.mergeable()
            .map(|(key, rung)| MergeInput {
                key: key.clone(),
                grid: Arc::clone(&rung.grid),
                revision: rung.revision,
                features: rung.features.clone(),
                known_cells: rung.known_cells,
            })
            .collect()
    }

    /// Links peers published, as hints between inputs.
    fn hints(&self, inputs: &[MergeInput]) -> Vec<PairHint> {
        let index = |robot: &RobotId, epoch: u64| {
            inputs
                .iter()
                .position(|i| i.key.robot == *robot && i.key.epoch == epoch)
        };
        let mut hints = Vec::new();
        for (robot, peer) in self.peers.peers() {
            let Some((epoch, links)) = &peer.links else {
                continue;
            };
            let Some(i) = index(robot, *epoch) else {
                continue;
            };
            for link in links {
                if let Some(j) = index(&link.peer, link.peer_map_epoch) {
                    if i != j {
                        hints.push(PairHint {
                            i,
                            j,
                            i_from_j: convert::se2_of(&link.sender_map_from_peer_map),
                        });
                    }
                }
            }
        }
        hints
    }

    /// An estimate job, if one is due and none is running: a map not seen before arrived
    /// (placed as soon as possible), or some map changed or a peer published new links and
    /// the estimate interval has passed since the last start.
    pub fn start_estimate(&mut self, now: Now) -> Option<EstimateJob> {
        if self.merge.in_flight {
            return None;
        }
        let new_map = self
            .mergeable()
            .any(|(k, ..)| !self.merge.estimated.iter().any(|(e, _)| e == k));
        let interval = self.config.timing.estimate_interval;
        let waited = self
            .merge
            .started_at
            .is_none_or(|t| now.mono.saturating_sub(t) >= interval);
        if !(new_map || waited) {
            return None;
        }
        // Only now, as this counts the known cells of every new revision.
        let inputs = self.inputs();
        if inputs.first().map(|i| &i.key) != Some(&self.me) {
            return None;
        }
        let revisions: Vec<(MapKey, u64)> =
            inputs.iter().map(|i| (i.key.clone(), i.revision)).collect();
        // New links matter only where they could change something: a pair joining a placed
        // map to an unplaced one, or two placed maps this agent puts elsewhere.
        let new_hints = self.merge.hints_version != self.merge.hints_seen
            && self.hints(&inputs).iter().any(|h| {
                let placed = |k: usize| inputs.get(k).and_then(|i| self.merge.placed.get(&i.key));
                match (placed(h.i), placed(h.j)) {
                    (Some(a), Some(b)) => {
                        !same_link(&(a.my_from_map.inverse() * b.my_from_map), &h.i_from_j)
                    }
                    (Some(_), None) | (None, Some(_)) => true,
                    (None, None) => false,
                }
            });
        if revisions == self.merge.estimated && !new_hints {
            return None;
        }
        // Maps that changed only a little keep their placements (the merged map still shows
        // their new cells): an estimate is worth it for a new map, new links, a map that grew
        // by a fifth, or now and then.
        let refresh = self
            .merge
            .started_at
            .is_none_or(|t| now.mono.saturating_sub(t) >= ESTIMATE_REFRESH);
        let grew = self.grew_since_estimate(&inputs);
        if !(new_map || new_hints || refresh || grew) {
            return None;
        }
        tracing::debug!(new_map, new_hints, refresh, grew, "estimate due");
        self.merge.in_flight = true;
        self.merge.started_at = Some(now.mono);
        self.merge.hints_seen = self.merge.hints_version;
        let hints = self.hints(&inputs);
        let skip = self.skipped_pairs(&inputs, now);
        let settled = self.settled_pairs(&inputs, &hints, now);
        let placed = &self.merge.placed;
        Some(
            EstimateJob::new(
                inputs,
                &self.merge.cache,
                |k| placed.get(k).map(|p| p.my_from_map),
                hints,
                skip,
                settled,
                self.config.merge,
            )
            .sharing(self.merge.pool.clone()),
        )
    }

    /// Shares map preparations with the other nodes of this process that get the same pool
    /// (a simulated swarm): see [`PreparationPool`]. Results are the same either way.
    pub fn share_preparations(&mut self, pool: PreparationPool) {
        self.merge.pool = Some(pool);
    }

    /// Pairs of inputs (by index, `i < j`) verified lately on nearly the same maps; see
    /// [`Verified`].
    fn settled_pairs(
        &self,
        inputs: &[MergeInput],
        hints: &[PairHint],
        now: Now,
    ) -> Vec<PairReport> {
        let mut settled = Vec::new();
        for (i, a) in inputs.iter().enumerate() {
            for (j, b) in inputs.iter().enumerate().skip(i + 1) {
                let Some(v) = self.merge.verified.get(&(a.key.clone(), b.key.clone())) else {
                    continue;
                };
                let small = |now: usize, then: usize| (now as f64) < then as f64 * SETTLED_GROWTH;
                let grew = !(small(a.known_cells, v.known.0) && small(b.known_cells, v.known.1));
                // Two peers' maps: their owners re-verify the pair as the maps grow, and while
                // they find it where this node did, so would this node.
                let confirmed = i > 0
                    && engine::merge::hinted(hints, i, j)
                        .zip(v.alignment.a_map_from_b_map)
                        .is_some_and(|(h, t)| same_link(&t, &h));
                if (!grew || confirmed) && now.mono.saturating_sub(v.at) < SETTLED_FOR {
                    settled.push(PairReport {
                        i,
                        j,
                        alignment: v.alignment.clone(),
                    });
                }
            }
        }
        settled
    }

    /// Known cells of a map's revision (counted once per revision).
    fn known_cells(&mut self, key: &MapKey, revision: u64, grid: &OccupancyGrid) -> usize {
        let cached = self
            .merge
            .known
            .get(key)
            .filter(|(r, _)| *r == revision)
            .map(|(_, n)| *n);
        let n = cached.unwrap_or_else(|| grid.known_cells());
        self.merge.known.insert(key.clone(), (revision, n));
        n
    }

    /// Whether some input knows [`ESTIMATE_GROWTH`] times the cells it knew at the last
    /// estimate's start.
    fn grew_since_estimate(&self, inputs: &[MergeInput]) -> bool {
        inputs.iter().any(|input| {
            let then = self
                .merge
                .started_known
                .get(&input.key)
                .copied()
                .unwrap_or(0);
            input.known_cells as f64 >= then as f64 * ESTIMATE_GROWTH
        })
    }

    /// Pairs of input indices not worth searching again yet; records the inputs' known cells.
    fn skipped_pairs(&mut self, inputs: &[MergeInput], now: Now) -> Vec<(usize, usize)> {
        let known: Vec<usize> = inputs.iter().map(|i| i.known_cells).collect();
        self.merge
            .known
            .retain(|k, _| inputs.iter().any(|i| i.key == *k));
        self.merge.started_known = inputs
            .iter()
            .map(|i| i.key.clone())
            .zip(known.iter().copied())
            .collect();
        let alive = |k: &MapKey| {
            self.peers
                .peer(&k.robot)
                .is_some_and(|p| p.alive && p.epoch == Some(k.epoch))
        };
        // A peer that publishes links runs its own merge: it searches its pairs itself.
        let merging =
            |k: &MapKey| alive(k) && self.peers.peer(&k.robot).is_some_and(|p| p.links.is_some());
        let mut skip = Vec::new();
        for i in 0..inputs.len() {
            for j in i + 1..inputs.len() {
                // Two live peers, one of them merging, align their maps themselves and publish
                // the link, which comes back here as a hint to re-verify: searching their pair
                // too would make the swarm's work grow with the cube of its size. Pairs of
                // peers that publish no links (yet) are searched here.
                let (a, b) = (&inputs[i].key, &inputs[j].key);
                if i > 0 && alive(a) && alive(b) && (merging(a) || merging(b)) {
                    skip.push((i, j));
                    continue;
                }
                let pair = (inputs[i].key.clone(), inputs[j].key.clone());
                let failed = self.merge.failed.get(&pair).copied();
                if failed.is_some_and(|f| !search_again(f, known[i], known[j], now.mono)) {
                    skip.push((i, j));
                }
            }
        }
        skip
    }

    /// Takes an estimate's outcome.
    pub fn finish_estimate(&mut self, outcome: EstimateOutcome) {
        self.merge.in_flight = false;
        let started = self.merge.started_at.unwrap_or_default();
        let started_known = &self.merge.started_known;
        let known = |k: &MapKey| started_known.get(k).copied().unwrap_or(0);
        for (a, b) in &outcome.failed_pairs {
            let entry = (known(a), known(b), started);
            let pair = if a <= b {
                (a.clone(), b.clone())
            } else {
                (b.clone(), a.clone())
            };
            self.merge.failed.insert(pair, entry);
        }
        for (a, b) in &outcome.aligned_pairs {
            self.merge.failed.remove(&(a.clone(), b.clone()));
            self.merge.failed.remove(&(b.clone(), a.clone()));
        }
        for (a, b) in &outcome.failed_pairs {
            self.merge.verified.remove(&(a.clone(), b.clone()));
            self.merge.verified.remove(&(b.clone(), a.clone()));
        }
        for (a, b, alignment) in outcome.verified {
            let entry = Verified {
                known: (known(&a), known(&b)),
                at: started,
                alignment,
            };
            self.merge.verified.remove(&(b.clone(), a.clone()));
            self.merge.verified.insert((a, b), entry);
        }
        self.stats.estimates += 1;
        self.stats.last_estimate = outcome.elapsed;
        self.stats.last_pairs = (outcome.pairs, outcome.reverified_pairs);
        self.stats.last_settled_pairs = outcome.settled_pairs;
        for (k, p) in outcome.prepared {
            if k == self.me && self.local.revision == p.revision {
                if let Some(features) = p.map.features_at_hand() {
                    self.local.features = Some((p.revision, Arc::new(features.clone())));
                }
            }
            self.merge.cache.insert(k, p);
        }
        let present: Vec<MapKey> = outcome.inputs.iter().map(|(k, _)| k.clone()).collect();
        self.merge.cache.retain(|k, _| present.contains(k));
        self.merge
            .failed
            .retain(|(a, b), _| present.contains(a) && present.contains(b));
        self.merge
            .verified
            .retain(|(a, b), _| present.contains(a) && present.contains(b));
        self.merge.estimated = outcome.inputs;
        match outcome.placed {
            Ok(placed) => {
                // Re-verified placements wobble by a hair between rounds; only a real move
                // is worth recomposing and telling the peers about.
                let changed = placed.len() != self.merge.placed.len()
                    || placed.iter().any(|(k, p)| {
                        self.merge
                            .placed
                            .get(k)
                            .is_none_or(|old| !same_pose(&old.my_from_map, &p.my_from_map))
                    });
                if changed {
                    for k in placed.keys() {
                        if !self.merge.placed.contains_key(k) && *k != self.me {
                            tracing::info!(robot = %k.robot, epoch = k.epoch, "peer map merged");
                        }
                    }
                    self.merge.compose_dirty = true;
                    self.publisher.links_changed = true;
                    self.merge.placed = placed;
                }
            }
            Err(e) => tracing::warn!(error = %e, "estimate failed; keeping the last placements"),
        }
        tracing::debug!(
            ms = merger::ms(self.stats.last_estimate),
            pairs = self.stats.last_pairs.0,
            reverified = self.stats.last_pairs.1,
            settled = self.stats.last_settled_pairs,
            placed = self.merge.placed.len(),
            "estimate done"
        );
    }

    /// Gives up on the estimate in flight, whose outcome will never come (its worker
    /// panicked): the next may start when due, and the last placements stand.
    pub fn abandon_estimate(&mut self) {
        if self.merge.in_flight {
            tracing::warn!("estimate abandoned; keeping the last placements");
        }
        self.merge.in_flight = false;
    }

    /// Whether an estimate is running.
    pub fn estimate_in_flight(&self) -> bool {
        self.merge.in_flight
    }

    /// Recomposes the merged map if something changed and the compose interval has passed.
    /// Returns whether it did.
    pub fn compose(&mut self, now: Now) -> bool {
        if !self.merge.compose_dirty {
            return false;
        }
        let interval = self.config.timing.compose_interval;
        if self
            .merge
            .composed_at
            .is_some_and(|t| now.mono.saturating_sub(t) < interval)
        {
            return false;
        }
        self.recompose(now)
    }

    /// Recomposes the merged map now if something changed, whatever the interval (a final
    /// flush). Returns whether it did.
    pub fn recompose(&mut self, now: Now) -> bool {
        if !self.merge.compose_dirty {
            return false;
        }
        let Some(own) = self.local.grid.clone() else {
            return false;
        };
        self.merge.compose_dirty = false;
        self.merge.composed_at = Some(now.mono);
        let clock = std::time::Instant::now();
        let mut inputs: Vec<(MapKey, u64, Arc<OccupancyGrid>, Se2)> =
            vec![(self.me.clone(), self.local.revision, own, Se2::identity())];
        for (k, p) in &self.merge.placed {
            if *k == self.me {
                continue;
            }
            let Some(map) = self.peers.map(k) else {
                continue;
            };
            if let (Some(grid), Some(revision)) = (map.grid(), map.revision()) {
                inputs.push((k.clone(), revision, Arc::clone(grid), p.my_from_map));
            }
        }
        // Each map keeps one id for the compositor for as long as this node runs.
        let ids: Vec<u64> = inputs
            .iter()
            .map(|(k, ..)| {
                let fresh = self.merge.compose_ids.len() as u64;
                *self.merge.compose_ids.entry(k.clone()).or_insert(fresh)
            })
            .collect();
        let items: Vec<ComposeItem<'_>> = inputs
            .iter()
            .zip(&ids)
            .map(|((_, revision, grid, t), &id)| ComposeItem {
                id,
                revision: *revision,
                input: ComposeInput {
                    grid,
                    merged_from_map: *t,
                },
            })
            .collect();
        let compositor = match &mut self.merge.compositor {
            Some(c) => c,
            slot => match Compositor::new(self.config.merge.compose, COMPOSE_SLACK_CELLS) {
                Ok(c) => slot.insert(c),
                Err(e) => {
                    tracing::error!(error = %e, "bad composition options; no merged map");
                    return false;
                }
            },
        };
        match compositor.update(&items) {
            Ok(merged) => {
                self.merge.merged = Some(Arc::new(merged));
                self.stats.compositions += 1;
                self.stats.last_compose = clock.elapsed();
                true
            }
            Err(e) => {
                tracing::warn!(error = %e, "merged map not composed");
                false
            }
        }
    }

    /// Where a map sits in mine, if merged.
    pub fn placement(&self, key: &MapKey) -> Option<&Placed> {
        self.merge.placed.get(key)
    }

    /// This node's own map key.
    pub fn me(&self) -> &MapKey {
        &self.me
    }

    /// This robot's own pose in its map.
    pub fn local_pose(&self) -> Option<Se2> {
        self.local.pose.map(|(p, _, _)| p)
    }

    /// Every peer's state, sorted by id.
    pub fn peer_status(&self, now: Now) -> Vec<PeerStatus> {
        self.peers
            .peers()
            .map(|(robot, peer)| {
                let current = peer.epoch.map(|epoch| MapKey {
                    robot: robot.clone(),
                    epoch,
                });
                let placed = current
                    .as_ref()
                    .and_then(|k| self.merge.placed.get(k))
                    .copied();
                let older_maps = self
                    .merge
                    .placed
                    .keys()
                    .filter(|k| k.robot == *robot && Some(k.epoch) != peer.epoch)
                    .count();
                let pose_in_mine = peer.pose.as_ref().and_then(|pose| {
                    let key = MapKey {
                        robot: robot.clone(),
                        epoch: pose.epoch,
                    };
                    let p = self.merge.placed.get(&key)?;
                    Some((p.my_from_map * pose.map_from_robot, pose_sigma(p, pose)))
                });
                let goal = peer.goal.as_ref().and_then(|goal| {
                    let fresh =
                        now.mono.saturating_sub(goal.heard_at) <= self.config.timing.goal_expiry;
                    let key = MapKey {
                        robot: robot.clone(),
                        epoch: goal.epoch,
                    };
                    let p = self.merge.placed.get(&key)?;
                    Some(p.my_from_map * goal.target.filter(|_| fresh)?)
                });
                PeerStatus {
                    robot: robot.clone(),
                    alive: peer.alive,
                    last_seen_ago: peer.last_seen.map(|t| now.mono.saturating_sub(t)),
                    epoch: peer.epoch,
                    grid_revision: current
                        .as_ref()
                        .and_then(|k| self.peers.map(k))
                        .and_then(peers::PeerMap::revision),
                    placed,
                    pose: pose_in_mine.map(|(p, _)| p),
                    pose_sigma: pose_in_mine.map(|(_, s)| s),
                    older_maps,
                    goal,
                }
            })
            .collect()
    }
}

/// Uncertainty of a peer's pose carried into my frame: the placement's and the pose's own,
/// with the heading error of the placement acting over the robot's distance from its origin.
fn pose_sigma(placed: &Placed, pose: &PeerPose) -> (f64, f64) {
    let (sx, sy, st) = placed.sigma.map_or((0.0, 0.0, 0.0), |s| (s.x, s.y, s.z));
    let c = &pose.covariance;
    let lever = pose.map_from_robot.translation.vector.norm();
    let xy = (sx * sx + sy * sy + c[0].max(0.0) + c[4].max(0.0) + (lever * st).powi(2)).sqrt();
    let theta = (st * st + c[8].max(0.0)).sqrt();
    (xy, theta)
}

/// A placement that moved less than this is the same placement (a fifth of a 5 cm cell).
const SAME_POSE_M: f64 = 0.01;
/// The same for headings (about 0.1 degree).
const SAME_POSE_RAD: f64 = 0.002;

fn same_pose(a: &Se2, b: &Se2) -> bool {
    let (ax, ay, at) = xytheta(a);
    let (bx, by, bt) = xytheta(b);
    (ax - bx).hypot(ay - by) < SAME_POSE_M
        && engine::geometry::wrap_angle(at - bt).abs() < SAME_POSE_RAD
}

/// Whether two estimates of one pair's `i_from_j` are the same link (no news).
fn same_link(a: &Se2, b: &Se2) -> bool {
    let (dx, dy, dt) = xytheta(&(a.inverse() * b));
    dx.hypot(dy) < LINK_NEWS_M && engine::geometry::wrap_angle(dt).abs() < LINK_NEWS_RAD
}

/// Links that moved less than this are no news (a prior within it is re-verified to the same
/// place anyway); refinements of a few millimetres would otherwise start an estimate at every
/// peer every round, and theirs would start mine again.
const LINK_NEWS_M: f64 = 0.05;
/// The same for headings (about 0.6 degree).
const LINK_NEWS_RAD: f64 = 0.01;

fn same_links(a: &[Link], b: &[Link]) -> bool {
    let close = |x: &Link, y: &Link| {
        let (ax, ay, at) = xytheta(&convert::se2_of(&x.sender_map_from_peer_map));
        let (bx, by, bt) = xytheta(&convert::se2_of(&y.sender_map_from_peer_map));
        (ax - bx).hypot(ay - by) < LINK_NEWS_M
            && engine::geometry::wrap_angle(at - bt).abs() < LINK_NEWS_RAD
    };
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x.peer == y.peer && x.peer_map_epoch == y.peer_map_epoch && close(x, y))
}

#[cfg(test)]
mod tests {
    use super::*;
    use engine::grid::{FREE, GridGeometry, UNKNOWN};

    /// A 100 x 100 grid that knows its first `n` cells, row by row.
    fn grid(n: u32) -> OccupancyGrid {
        let geometry = GridGeometry::new(100, 100, 0.05, Se2::identity()).unwrap();
        let mut g = OccupancyGrid::filled(geometry, UNKNOWN);
        for i in 0..n {
            g.set(i % 100, i / 100, FREE);
        }
        g
    }

    fn node() -> Node {
        Node::new(NodeConfig {
            swarm: SwarmId::new("test").unwrap(),
            robot: RobotId::new("r0").unwrap(),
            epoch: 1,
            timing: Timing::default(),
            keyframe_interval: 50,
            merge: MergeOptions::default(),
        })
    }

    #[test]
    fn estimates_take_a_map_at_its_rung_and_composition_every_revision() {
        let mut node = node();
        // 4100 known cells: rung 170, which runs from 4001 to 4201 cells.
        node.set_local_grid(grid(4100));
        // 2% more: the same rung, so estimates keep revision 1.
        node.set_local_grid(grid(4200));
        assert_eq!(node.local.revision, 2);
        let inputs = node.inputs();
        assert_eq!((inputs[0].revision, inputs[0].known_cells), (1, 4100));
        assert_eq!(inputs[0].grid.cells(), grid(4100).cells());
        // 4400: the next rung, at the revision that reached it.
        node.set_local_grid(grid(4400));
        let inputs = node.inputs();
        assert_eq!((inputs[0].revision, inputs[0].known_cells), (3, 4400));
        // The merged map is composed from the newest revision whatever the rung.
        node.set_local_grid(grid(4405));
        assert_eq!(node.inputs()[0].revision, 3);
        assert!(node.recompose(Now::of(&*crate::clock::ManualClock::new(0))));
        let merged = node.merged().unwrap();
        assert_eq!(merged.census().known_cells(), 4405);
    }

    #[test]
    fn rungs_climb_by_a_fixed_factor() {
        assert_eq!(rung_step(0), -1);
        let steps: Vec<i64> = [1000, 1040, 1049, 1051, 1103, 1104]
            .iter()
            .map(|&k| rung_step(k))
            .collect();
        // 1000 is rung 141 (1.05^141 = 977.7): 1026.6 starts rung 142 and 1077.9 rung 143.
        assert_eq!(steps, vec![141, 142, 142, 142, 143, 143]);
    }
}
