//! The agent's core, without I/O: a state machine fed with mesh events, local map updates and
//! the time, that says what to publish and when to merge. The async runtime
//! ([`crate::runtime`]) and the simulator drive it; tests step it by hand.
//!
//! - [`peers`]: the peer table (per robot and per map; a full table forgets silent robots).
//! - [`guard`]: messages refused, counted by reason, and the snapshot-query budget.
//! - [`merger`]: estimate jobs (pure, run on any thread) and composition.
//! - `schedule`: when an estimate runs and on which revision of each map, and when a map moved
//!   in its own frame rather than grew.
//! - `placements`: what the node believes of each pair it verified (proven or on probation,
//!   settled, rivals) and which peers it links to directly.
//! - [`persist`]: what a node keeps across a restart ([`Node::export_state`],
//!   [`Node::restore`]).
//!
//! A node never waits: [`Node::poll`] returns messages to send, [`Node::start_estimate`] hands
//! out a job when one is due, and [`Node::finish_estimate`] takes its outcome back. Time comes
//! in as [`Now`] on every call.

pub mod guard;
pub mod merger;
pub mod peers;
pub mod persist;
mod placements;
mod schedule;

use crate::convert;
use crate::mesh::MeshEvent;
use engine::compose::{ComposeInput, ComposeItem, Compositor};
use engine::features::FeatureSet;
use engine::geometry::{Se2, xytheta};
use engine::grid::OccupancyGrid;
use engine::merge::MergeOptions;
use engine::warp::Warp;
use guard::{QueryBudget, Refusal, Refusals};
use merger::{Placed, PreparationPool, Prepared};
use nalgebra::Point2;
use peers::{GridOutcome, MAX_PEERS, MapKey, PeerGoal, PeerPose, PeerTable};
pub use placements::HeardLink;
use placements::Placements;
use protocol::{
    Body, DecodeError, GoalBody, GridEncoder, GridEncoderConfig, KeyKind, Link, Meta, PoseBody,
    RobotId, SnapshotBody, SwarmId, key, parse_key, swarm_wildcard,
};
use schedule::Rung;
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
    /// Messages refused for every reason but replays (see [`Refusals::total`]).
    pub rejected: u64,
    /// Messages refused, by reason.
    pub refused: Refusals,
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
    /// Pairs searched, over all estimates...
    pub searches: u64,
    /// ...of the pairs aligned (searched or re-verified; settled pairs are not aligned).
    pub alignments: u64,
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
    /// A peer withdrew a link (or its links expired) since the last estimate started.
    withdrawn: bool,
    /// A map moved in its own frame since the last estimate started (`schedule::jumped`).
    jumped: bool,
    in_flight: bool,
    started_at: Option<Duration>,
    merged: Option<Arc<OccupancyGrid>>,
    compose_dirty: bool,
    composed_at: Option<Duration>,
    compositor: Option<Compositor>,
    compose_ids: BTreeMap<MapKey, u64>,
    /// Where each peer's map was last drawn (see [`Drawn`]).
    drawn: BTreeMap<MapKey, Drawn>,
    /// Known cells per map revision (counted once per revision).
    known: BTreeMap<MapKey, (u64, usize)>,
    /// Known cells of each input of the estimate in flight.
    started_known: BTreeMap<MapKey, usize>,
    /// Pairs whose last try failed: (known cells of both maps, when); see [`search_again`].
    failed: BTreeMap<(MapKey, MapKey), (usize, usize, Duration)>,
    /// What this node believes of the pairs it verified.
    placements: Placements,
    /// Preparations shared with the other nodes of this process, if any.
    pool: Option<PreparationPool>,
    /// The revision of each map that estimates take; see [`Rung`].
    rungs: BTreeMap<MapKey, Rung>,
    /// Each map's newest revision and when this node first saw it (see
    /// [`schedule::STILL_FOR`]).
    newest: BTreeMap<MapKey, (u64, Duration)>,
    /// A map's rung moved to its newest revision since the last estimate started.
    stood_still: bool,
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
    queries: QueryBudget,
    /// A restored epoch not yet confirmed by the first local grid (see [`persist`]).
    resume: Option<persist::Resume>,
}

/// Room kept around the merged map's extent for maps that grow (cells on each side), so that
/// exploring robots rarely force a full recomposition.
const COMPOSE_SLACK_CELLS: u32 = 64;

/// How long a peer's map must have stood still here before links showing it newer elsewhere
/// make us ask for its snapshot (a delta in flight is not a loss).
const BEHIND_AFTER: Duration = Duration::from_secs(2);

/// How often a peer that speaks but whose map we lack is asked for its snapshot again.
const MISSING_SNAPSHOT_RETRY: Duration = Duration::from_secs(5);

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
            queries: QueryBudget::new(),
            resume: None,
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
        self.settle_epoch(&grid);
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
            MeshEvent::Query {
                key,
                requester,
                reply,
            } => {
                let known = requester.as_deref().is_some_and(|name| {
                    RobotId::new(name)
                        .ok()
                        .and_then(|r| self.peers.peer(&r).map(|p| p.spoke))
                        .unwrap_or(false)
                });
                if !self.queries.allow(requester.as_deref(), known, now.mono) {
                    let who = requester.as_deref().unwrap_or("an unnamed requester");
                    // Dropping the responder ends the query with no answer.
                    return self.reject(
                        &key,
                        Refusal::QueryLimited,
                        &format!("asked by {who}"),
                        now,
                    );
                }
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
        let known = if alive {
            self.peers.admit(&robot, false)
        } else {
            // A token that leaves a robot we do not list is nothing to us.
            self.peers.peer_mut(&robot)
        };
        let Some(peer) = known else {
            if alive {
                tracing::debug!(%robot, "peer table full of robots that spoke; ignoring a token");
            }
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
            // A peer back from a cut link or a partition may have changed its map while away,
            // and what it sent then is lost: with no later delta to show the gap, only its
            // snapshot brings us up to date (the same revision again is ignored).
            if !has_grid || arrived {
                self.want_snapshot.push(robot.clone());
            }
            tracing::info!(%robot, "peer is alive");
        } else {
            tracing::info!(%robot, "peer left; its map stays in the merge");
        }
    }

    fn reject(&mut self, key: &str, reason: Refusal, why: &dyn std::fmt::Display, now: Now) {
        self.stats.refused.record(reason, key, why, now.mono);
        self.stats.rejected = self.stats.refused.total();
    }

    fn on_message(&mut self, key_expr: &str, payload: &[u8], is_reply: bool, now: Now) {
        let parsed = match parse_key(key_expr) {
            Ok(parsed) => parsed,
            Err(e) => return self.reject(key_expr, Refusal::Misaddressed, &e, now),
        };
        if parsed.swarm != self.config.swarm || parsed.robot == self.config.robot {
            return;
        }
        let message = match protocol::decode(payload) {
            Ok(message) => message,
            Err(e) => {
                let reason = match e {
                    DecodeError::UnsupportedVersion { .. } => Refusal::Version,
                    _ => Refusal::Undecodable,
                };
                return self.reject(key_expr, reason, &e, now);
            }
        };
        let meta = &message.header.meta;
        if meta.sender != parsed.robot {
            let why = format!("sent by `{}` on another robot's key", meta.sender);
            return self.reject(key_expr, Refusal::Forged, &why, now);
        }
        let expected = match message.body {
            Body::Grid(_) => KeyKind::Grid,
            Body::Features(_) => KeyKind::Features,
            Body::Pose(_) => KeyKind::Pose,
            Body::Links(_) => KeyKind::Links,
            Body::Snapshot(_) => KeyKind::Snapshot,
            Body::Goal(_) => KeyKind::Goal,
            _ => return self.reject(key_expr, Refusal::Invalid, &"unknown body", now),
        };
        if expected != parsed.kind || (expected == KeyKind::Snapshot) != is_reply {
            let why = format!("a {expected} body on a {} key", parsed.kind);
            return self.reject(key_expr, Refusal::Misaddressed, &why, now);
        }
        let robot = parsed.robot;
        let epoch = meta.map_epoch;
        let seq = meta.seq;
        let Some(peer) = self.peers.admit(&robot, true) else {
            let why = format!("{MAX_PEERS} robots that spoke are listed already");
            return self.reject(key_expr, Refusal::Crowded, &why, now);
        };
        if peer.last_seen.is_none() {
            // Listed by this message: it spoke before its token reached us, or it was
            // forgotten while silent. Speaking is a sign of life; a newcomer hears our links.
            peer.alive = true;
            self.publisher.links_changed = true;
        }
        peer.last_seen = Some(now.mono);
        // A replay is refused below; everything else that got this far was accepted.
        let replays = self.stats.refused.count(Refusal::Replayed);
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
                self.on_grid_outcome(&map_key, outcome, key_expr, true, now);
            }
            Body::Snapshot(snapshot) => {
                let outcome = self.peers.map_mut(&map_key).apply_snapshot(
                    seq,
                    &snapshot.grid,
                    snapshot.features.as_ref(),
                    now.mono,
                );
                self.on_grid_outcome(&map_key, outcome, key_expr, false, now);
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
                // Links are re-sent now and then; only news is worth a new estimate, and a
                // link withdrawn (or one that expired unheard) is news whatever else came.
                let expired = peer.held_links(now.mono, LINKS_EXPIRE).is_none();
                let withdrawn = peer.links.as_ref().is_some_and(|(e, old)| {
                    !old.links.is_empty()
                        && (*e != epoch
                            || expired
                            || old.links.iter().any(|o| {
                                !body.links.iter().any(|l| {
                                    l.peer == o.peer && l.peer_map_epoch == o.peer_map_epoch
                                })
                            }))
                });
                let news = withdrawn
                    || peer
                        .links
                        .as_ref()
                        .is_none_or(|(e, old)| *e != epoch || !same_links(&old.links, &body.links));
                // The revisions its links were made on say which maps it had by then.
                let seen: Vec<(MapKey, u64)> = body
                    .links
                    .iter()
                    .flat_map(|l| {
                        let sender = MapKey {
                            robot: robot.clone(),
                            epoch: l.sender_map_epoch,
                        };
                        let other = MapKey {
                            robot: l.peer.clone(),
                            epoch: l.peer_map_epoch,
                        };
                        [
                            (sender, l.sender_grid_revision),
                            (other, l.peer_grid_revision),
                        ]
                    })
                    .collect();
                peer.links = Some((epoch, body));
                peer.links_heard_at = Some(now.mono);
                self.catch_up(&seen, now);
                if news {
                    self.merge.hints_version += 1;
                }
                if withdrawn {
                    self.merge.withdrawn = true;
                }
            }
            // A pose, goal, links or features message not newer than the last one heard.
            _ => self.reject(key_expr, Refusal::Replayed, &format!("seq {seq}"), now),
        }
        if self.stats.refused.count(Refusal::Replayed) == replays {
            self.stats.received += 1;
        }
    }

    /// Asks for the snapshot of each map that a peer's links show newer than our copy, when
    /// ours has not changed for [`BEHIND_AFTER`]: its stream lost a message that no later
    /// one repairs (a map that stopped growing sends no more deltas).
    fn catch_up(&mut self, seen: &[(MapKey, u64)], now: Now) {
        for (map_key, revision) in seen {
            if map_key.robot == self.config.robot {
                continue;
            }
            let current = self
                .peers
                .peer(&map_key.robot)
                .is_some_and(|p| p.epoch == Some(map_key.epoch));
            let behind = self.peers.map(map_key).is_some_and(|m| {
                m.revision().is_some_and(|held| held < *revision)
                    && m.updated_at
                        .is_none_or(|t| now.mono.saturating_sub(t) >= BEHIND_AFTER)
            });
            if current && behind {
                tracing::debug!(robot = %map_key.robot, revision, "behind a peer's map; asking for its snapshot");
                self.want_snapshot.push(map_key.robot.clone());
            }
        }
    }

    fn on_grid_outcome(
        &mut self,
        map_key: &MapKey,
        outcome: GridOutcome,
        key_expr: &str,
        stream: bool,
        now: Now,
    ) {
        match outcome {
            GridOutcome::Applied(revision) => {
                tracing::debug!(robot = %map_key.robot, revision, "peer grid updated");
                if self.merge.placed.contains_key(map_key) {
                    self.merge.compose_dirty = true;
                }
                self.climb(map_key);
            }
            // A snapshot may repeat what the stream brought; a grid message may not.
            GridOutcome::Stale if stream => {
                self.reject(key_expr, Refusal::Replayed, &"an old grid message", now);
            }
            GridOutcome::Stale => {}
            GridOutcome::NeedSnapshot => {
                tracing::debug!(robot = %map_key.robot, "gap in a peer's grid stream");
                self.want_snapshot.push(map_key.robot.clone());
            }
            GridOutcome::Invalid(why) => self.reject(key_expr, Refusal::Invalid, &why, now),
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
        // Pose, at the pose rate (not while a restored epoch waits for the map to confirm it).
        let pose = self.local.pose.filter(|_| !self.epoch_pending());
        if let Some((map_from_robot, covariance, observed_at)) = pose {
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
        if let Some(goal) = self.local.goal.filter(|_| !self.epoch_pending()) {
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
        // Links: when they change, and now and then for late joiners, from the first estimate
        // on. An empty list goes out too: it withdraws what was linked before, and it tells
        // peers that this agent merges, so they leave its pairs to it (and wait for its links
        // with their rivals) instead of searching them too.
        let links = self.links();
        if self.stats.estimates > 0
            && (self.publisher.links_changed
                || due(self.publisher.links_sent_at, timing.links_interval))
        {
            self.publisher.links_changed = false;
            self.publisher.links_sent_at = Some(now.mono);
            self.put(KeyKind::Links, &Body::Links(links), now, &mut out);
        }
        // Snapshots of peers whose streams we cannot follow, and again now and then of peers
        // that speak but whose map we still lack (a request can go unanswered: lost, or
        // refused by a peer whose query budget a flood used up).
        let missing: Vec<RobotId> = self
            .peers
            .peers()
            .filter(|(robot, p)| {
                p.spoke
                    && p.alive
                    && due(p.snapshot_asked_at, MISSING_SNAPSHOT_RETRY)
                    && p.epoch.is_none_or(|epoch| {
                        self.peers
                            .map(&MapKey {
                                robot: (*robot).clone(),
                                epoch,
                            })
                            .is_none_or(|m| m.grid().is_none())
                    })
            })
            .map(|(robot, _)| robot.clone())
            .collect();
        self.want_snapshot.extend(missing);
        let mut asked: Vec<RobotId> = std::mem::take(&mut self.want_snapshot);
        asked.sort();
        asked.dedup();
        for robot in asked {
            // A robot forgotten since (a silent one, when the table filled up) is not asked.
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
        type Input = (MapKey, u64, Arc<OccupancyGrid>, Se2, Option<Arc<Warp>>);
        let mut inputs: Vec<Input> = vec![(
            self.me.clone(),
            self.local.revision,
            own,
            Se2::identity(),
            None,
        )];
        let mut drawn = BTreeMap::new();
        for (k, p) in &self.merge.placed {
            if *k == self.me {
                continue;
            }
            let Some(map) = self.peers.map(k) else {
                continue;
            };
            if let (Some(grid), Some(revision)) = (map.grid(), map.revision()) {
                // A placement that wobbled by a hair is drawn where it was, so its layer
                // stands (a warp moved at all is a new layer for the compositor).
                let d = match self.merge.drawn.get(k) {
                    Some(d) if d.holds(p) => d.clone(),
                    _ => Drawn {
                        my_from_map: p.my_from_map,
                        warp: p.warp.clone(),
                    },
                };
                inputs.push((
                    k.clone(),
                    revision,
                    Arc::clone(grid),
                    d.my_from_map,
                    d.warp.clone(),
                ));
                drawn.insert(k.clone(), d);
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
            .map(|((_, revision, grid, t, warp), &id)| ComposeItem {
                id,
                revision: *revision,
                input: ComposeInput {
                    grid,
                    merged_from_map: *t,
                    warp: warp.as_deref(),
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
                self.merge.drawn = drawn;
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
                    .cloned();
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
                    let here = Point2::from(pose.map_from_robot.translation.vector);
                    Some((p.local(here) * pose.map_from_robot, pose_sigma(p, pose)))
                });
                let goal = peer.goal.as_ref().and_then(|goal| {
                    let fresh =
                        now.mono.saturating_sub(goal.heard_at) <= self.config.timing.goal_expiry;
                    let key = MapKey {
                        robot: robot.clone(),
                        epoch: goal.epoch,
                    };
                    let p = self.merge.placed.get(&key)?;
                    Some(p.carry(goal.target.filter(|_| fresh)?))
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

/// Where a peer's map was last drawn in the merged map: the rigid placement and the warp
/// handed to the compositor.
#[derive(Clone)]
struct Drawn {
    my_from_map: Se2,
    warp: Option<Arc<Warp>>,
}

impl Drawn {
    /// Whether `placed` draws the same: its placement [`same_pose`] as this one and its warp,
    /// if it bends, near this one by the same bounds at every node. Re-verified placements and
    /// bends refitted from the last one wobble by a hair between rounds; each drawn anew would
    /// cost a resample of the whole map, for nothing a user could see.
    fn holds(&self, placed: &Placed) -> bool {
        let bent = |w: &Option<Arc<Warp>>| w.clone().filter(|w| !w.is_rigid());
        same_pose(&self.my_from_map, &placed.my_from_map)
            && match (bent(&self.warp), bent(&placed.warp)) {
                (None, None) => true,
                (Some(a), Some(b)) => a.near(&b, SAME_POSE_M, SAME_POSE_RAD),
                _ => false,
            }
    }
}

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

/// A peer's links not heard again within this long no longer count (they are re-sent every
/// [`Timing::links_interval`], 5 s by default): a peer that went quiet, or whose links stopped,
/// keeps nothing circulating.
const LINKS_EXPIRE: Duration = Duration::from_secs(15);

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
    use super::merger::EstimateOutcome;
    use super::schedule::{STILL_FOR, rung_step};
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

    /// A node with its own map, estimated once at `clock`'s time.
    fn estimated_node(clock: &crate::clock::ManualClock) -> Node {
        let mut node = node();
        node.set_local_grid(grid(4100));
        let job = node.start_estimate(Now::of(clock)).unwrap();
        node.finish_estimate(job.run());
        node
    }

    /// An estimate of `inputs` that placed `placed` with these pairs, and did nothing else.
    fn outcome(
        inputs: Vec<(MapKey, u64)>,
        placed: BTreeMap<MapKey, Placed>,
        usable_pairs: Vec<(MapKey, MapKey)>,
        failed_pairs: Vec<(MapKey, MapKey)>,
    ) -> EstimateOutcome {
        EstimateOutcome {
            pairs: inputs.len().saturating_sub(1),
            inputs,
            prepared: Vec::new(),
            placed: Ok(placed),
            reverified_pairs: 0,
            searched_pairs: 0,
            failed_pairs,
            aligned_pairs: Vec::new(),
            verified: Vec::new(),
            usable_pairs,
            settled_pairs: 0,
            elapsed: Duration::ZERO,
        }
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
    fn a_map_that_stood_still_is_taken_at_its_newest_revision() {
        let clock = crate::clock::ManualClock::new(0);
        let mono = || Now::of(&*clock).mono;
        let mut node = node();
        node.set_local_grid(grid(4100));
        // 2% more, on the same rung: estimates keep revision 1 while the map may grow on.
        node.set_local_grid(grid(4180));
        node.settle_rungs(mono());
        clock.advance(STILL_FOR - Duration::from_millis(1));
        node.settle_rungs(mono());
        assert_eq!(node.inputs()[0].revision, 1);
        assert!(!node.merge.stood_still);
        // Still for STILL_FOR: estimates take the newest revision, and one is due.
        clock.advance(Duration::from_millis(1));
        node.settle_rungs(mono());
        let inputs = node.inputs();
        assert_eq!((inputs[0].revision, inputs[0].known_cells), (2, 4180));
        assert!(node.merge.stood_still);
        // Its pairs are judged as files are, without probation.
        assert_eq!(node.still_inputs(&inputs, mono()), vec![0]);
        // A revision that only adds a few cells, standing still as long, changes nothing.
        node.merge.stood_still = false;
        node.set_local_grid(grid(4190));
        node.settle_rungs(mono());
        clock.advance(STILL_FOR * 2);
        node.settle_rungs(mono());
        assert_eq!(node.inputs()[0].revision, 2);
        assert!(!node.merge.stood_still);
        // Kept at that rung, the map is still once its newest revision is.
        let inputs = node.inputs();
        assert_eq!(node.still_inputs(&inputs, mono()), vec![0]);
        node.set_local_grid(grid(4195));
        node.settle_rungs(mono());
        let inputs = node.inputs();
        assert!(node.still_inputs(&inputs, mono()).is_empty());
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

    /// A links message from robot `r1` (map epoch 7) holding `links`, with sequence `seq`.
    fn links_from_r1(links: Vec<Link>, seq: u64) -> MeshEvent {
        let robot = RobotId::new("r1").unwrap();
        let meta = Meta {
            sender: robot.clone(),
            map_epoch: 7,
            seq,
            stamp_nanos: 0,
        };
        let payload =
            protocol::encode(&meta, &Body::Links(protocol::LinksBody::of(links))).unwrap();
        MeshEvent::Sample {
            key: key(&SwarmId::new("test").unwrap(), &robot, KeyKind::Links),
            payload,
        }
    }

    fn token(name: &str) -> MeshEvent {
        MeshEvent::Liveliness {
            robot: RobotId::new(name).unwrap(),
            alive: true,
        }
    }

    #[test]
    fn tokens_alone_cannot_crowd_out_a_robot_that_speaks() {
        let mut node = node();
        let now = Now::of(&*crate::clock::ManualClock::new(0));
        for i in 0..1000 {
            node.handle(token(&format!("fake{i}")), now);
        }
        assert_eq!(node.peers.peers().count(), MAX_PEERS);
        // A robot arriving after the flood speaks, and gets in by forgetting a silent one.
        node.handle(links_from_r1(vec![], 1), now);
        let r1 = node
            .peers
            .peer(&RobotId::new("r1").unwrap())
            .expect("r1 listed");
        assert!(r1.spoke && r1.alive);
        assert_eq!(node.peers.peers().count(), MAX_PEERS);
        // More tokens only displace each other, never r1.
        for i in 0..1000 {
            node.handle(token(&format!("late{i}")), now);
        }
        assert!(node.peers.peer(&RobotId::new("r1").unwrap()).is_some());
        assert_eq!(node.stats().refused.count(Refusal::Crowded), 0);
    }

    #[test]
    fn a_table_full_of_robots_that_spoke_refuses_one_more() {
        let mut node = node();
        let now = Now::of(&*crate::clock::ManualClock::new(0));
        for i in 0..MAX_PEERS {
            let robot = RobotId::new(&format!("p{i}")).unwrap();
            let meta = Meta {
                sender: robot.clone(),
                map_epoch: 1,
                seq: 1,
                stamp_nanos: 0,
            };
            let body = Body::Links(protocol::LinksBody::of(vec![]));
            node.handle(
                MeshEvent::Sample {
                    key: key(&node.config.swarm, &robot, KeyKind::Links),
                    payload: protocol::encode(&meta, &body).unwrap(),
                },
                now,
            );
        }
        node.handle(links_from_r1(vec![], 1), now);
        node.handle(token("r2"), now);
        assert!(node.peers.peer(&RobotId::new("r1").unwrap()).is_none());
        assert!(node.peers.peer(&RobotId::new("r2").unwrap()).is_none());
        assert_eq!(node.stats().refused.count(Refusal::Crowded), 1);
    }

    #[test]
    fn refusals_are_counted_by_reason() {
        let mut node = node();
        let now = Now::of(&*crate::clock::ManualClock::new(0));
        let r1 = RobotId::new("r1").unwrap();
        let swarm = node.config.swarm.clone();
        node.handle(links_from_r1(vec![], 5), now);
        // The same sequence number again: a replay.
        node.handle(links_from_r1(vec![], 5), now);
        // r1's envelope on r2's key: forged.
        let MeshEvent::Sample { payload, .. } = links_from_r1(vec![], 6) else {
            unreachable!()
        };
        let r2 = RobotId::new("r2").unwrap();
        let sample = |key: String, payload: Vec<u8>| MeshEvent::Sample { key, payload };
        node.handle(
            sample(key(&swarm, &r2, KeyKind::Links), payload.clone()),
            now,
        );
        // Links on r1's pose key: misaddressed.
        node.handle(
            sample(key(&swarm, &r1, KeyKind::Pose), payload.clone()),
            now,
        );
        // Another major version.
        let mut other = payload.clone();
        other[4] = other[4].wrapping_add(1);
        node.handle(sample(key(&swarm, &r1, KeyKind::Links), other), now);
        // Cut short, and garbage.
        let cut = payload[..payload.len() / 2].to_vec();
        node.handle(sample(key(&swarm, &r1, KeyKind::Links), cut), now);
        node.handle(sample(key(&swarm, &r1, KeyKind::Grid), vec![0xff; 64]), now);
        let refused = node.stats().refused;
        let counts: Vec<(&str, u64)> = Refusal::ALL
            .iter()
            .map(|r| (r.name(), refused.count(*r)))
            .collect();
        assert_eq!(
            counts,
            vec![
                ("undecodable", 2),
                ("version", 1),
                ("forged", 1),
                ("misaddressed", 1),
                ("invalid", 0),
                ("replayed", 1),
                ("crowded", 0),
                ("query_limited", 0)
            ]
        );
        assert_eq!(node.stats().rejected, 5, "replays apart");
        assert_eq!(node.stats().received, 1);
    }

    #[test]
    fn snapshot_queries_are_answered_within_their_budget() {
        let mut node = node();
        let clock = crate::clock::ManualClock::new(0);
        node.set_local_grid(grid(4100));
        node.poll(Now::of(&*clock));
        let answered = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let ask = |node: &mut Node, who: &str, now: Now| {
            let answered = Arc::clone(&answered);
            node.handle(
                MeshEvent::Query {
                    key: "swarm/test/r0/snapshot".to_owned(),
                    requester: Some(who.to_owned()),
                    reply: crate::mesh::Responder::new(move |_| {
                        answered.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }),
                },
                now,
            );
        };
        for _ in 0..50 {
            ask(&mut node, "stranger", Now::of(&*clock));
        }
        ask(&mut node, "r1", Now::of(&*clock));
        let count = || answered.load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(count(), guard::REQUESTER_BURST as usize + 1);
        assert_eq!(node.stats().refused.count(Refusal::QueryLimited), 47);
        clock.advance(Duration::from_secs(2));
        ask(&mut node, "stranger", Now::of(&*clock));
        assert_eq!(count(), guard::REQUESTER_BURST as usize + 2);
    }

    fn link_to_r2() -> Link {
        Link {
            peer: RobotId::new("r2").unwrap(),
            sender_map_epoch: 7,
            peer_map_epoch: 9,
            sender_map_from_peer_map: convert::pose2_of(&Se2::identity()),
            confidence: 0.9,
            acceptance: 0.9,
            inliers: 100,
            sender_grid_revision: 3,
            peer_grid_revision: 4,
        }
    }

    #[test]
    fn a_peer_whose_map_never_came_is_asked_again() {
        let clock = crate::clock::ManualClock::new(0);
        let mut node = node();
        let requests = |out: Vec<Outgoing>| {
            out.into_iter()
                .filter(
                    |o| matches!(o, Outgoing::Request { selector } if selector.contains("/r1/")),
                )
                .count()
        };
        node.handle(token("r1"), Now::of(&*clock));
        node.handle(links_from_r1(vec![], 1), Now::of(&*clock));
        assert_eq!(requests(node.poll(Now::of(&*clock))), 1, "asked on arrival");
        clock.advance(Duration::from_secs(2));
        assert_eq!(requests(node.poll(Now::of(&*clock))), 0);
        // No answer came: ask again.
        clock.advance(MISSING_SNAPSHOT_RETRY);
        assert_eq!(requests(node.poll(Now::of(&*clock))), 1);
        // A robot that never spoke (a bare token) is asked once, not again and again.
        node.handle(token("ghost"), Now::of(&*clock));
        let ghost = |out: Vec<Outgoing>| {
            out.into_iter()
                .filter(
                    |o| matches!(o, Outgoing::Request { selector } if selector.contains("/ghost/")),
                )
                .count()
        };
        assert_eq!(ghost(node.poll(Now::of(&*clock))), 1);
        clock.advance(MISSING_SNAPSHOT_RETRY * 3);
        assert_eq!(ghost(node.poll(Now::of(&*clock))), 0);
    }

    #[test]
    fn links_showing_a_newer_map_than_ours_ask_for_its_snapshot() {
        let clock = crate::clock::ManualClock::new(0);
        let mut node = node();
        // r1's map (epoch 7) at revision 1, by its grid stream.
        hear_grid(&mut node, "r1", Now::of(&*clock));
        let snapshot_requests = |out: Vec<Outgoing>| {
            out.into_iter()
                .filter(
                    |o| matches!(o, Outgoing::Request { selector } if selector.contains("/r1/")),
                )
                .count()
        };
        snapshot_requests(node.poll(Now::of(&*clock)));
        // Its links say it was at revision 3: a delta in flight, not yet a loss.
        node.handle(links_from_r1(vec![link_to_r2()], 1), Now::of(&*clock));
        assert_eq!(snapshot_requests(node.poll(Now::of(&*clock))), 0);
        // Still at revision 1 here when the links come again: ask for the snapshot.
        clock.advance(BEHIND_AFTER);
        node.handle(links_from_r1(vec![link_to_r2()], 2), Now::of(&*clock));
        assert_eq!(snapshot_requests(node.poll(Now::of(&*clock))), 1);
        // Links on the revision we hold ask for nothing.
        let mut same = link_to_r2();
        same.sender_grid_revision = 1;
        clock.advance(Duration::from_secs(5));
        node.handle(links_from_r1(vec![same], 3), Now::of(&*clock));
        assert_eq!(snapshot_requests(node.poll(Now::of(&*clock))), 0);
    }

    #[test]
    fn a_withdrawn_link_starts_an_estimate_and_links_expire_unheard() {
        let clock = crate::clock::ManualClock::new(0);
        let now = || Now::of(&*clock);
        let mut node = estimated_node(&clock);
        clock.advance(Duration::from_secs(3));
        // Nothing changed: no estimate.
        assert!(node.start_estimate(now()).is_none());
        node.handle(links_from_r1(vec![link_to_r2()], 1), now());
        assert_eq!(
            node.peers()
                .peer(&RobotId::new("r1").unwrap())
                .map(|p| p.links.is_some()),
            Some(true)
        );
        // The same links again are no news.
        node.handle(links_from_r1(vec![link_to_r2()], 2), now());
        assert!(node.start_estimate(now()).is_none());
        // An empty list withdraws the link: news, and an estimate starts.
        node.handle(links_from_r1(Vec::new(), 3), now());
        assert!(node.start_estimate(now()).is_some());
        node.abandon_estimate();
        // Links held are reported until they expire unheard.
        node.handle(links_from_r1(vec![link_to_r2()], 4), now());
        assert_eq!(node.heard_peer_links(now()).len(), 1);
        clock.advance(LINKS_EXPIRE);
        assert!(node.heard_peer_links(now()).is_empty());
    }

    #[test]
    fn a_bend_owed_a_fit_on_a_map_that_stands_still_starts_an_estimate() {
        let clock = crate::clock::ManualClock::new(0);
        let now = || Now::of(&*clock);
        let mut node = estimated_node(&clock);
        clock.advance(STILL_FOR);
        // Nothing changed: no estimate.
        assert!(node.start_estimate(now()).is_none());
        // The map's last fit left it rigid and it waits for the next: owed one now.
        let me = node.me().clone();
        node.merge.placed.get_mut(&me).unwrap().bend_waits = true;
        let job = node.start_estimate(now()).unwrap();
        node.finish_estimate(job.run());
        // Fitted (here: not bent at all), it is owed nothing.
        assert!(!node.merge.placed[&me].bend_waits);
        clock.advance(STILL_FOR);
        assert!(node.start_estimate(now()).is_none());
    }

    #[test]
    fn a_new_bend_is_taken_though_no_placement_moved() {
        let mut node = estimated_node(&crate::clock::ManualClock::new(0));
        let me = node.me().clone();
        let mut placed = node.merge.placed.clone();
        let own = placed.get_mut(&me).unwrap();
        // A millimetre off (the wobble of a re-solve), and bent now.
        own.my_from_map = Se2::translation(0.001, 0.0) * own.my_from_map;
        own.warp = Some(Arc::new(Warp::rigid(own.my_from_map)));
        own.bend_waits = true;
        node.merge.compose_dirty = false;
        node.merge.in_flight = true;
        node.finish_estimate(outcome(
            vec![(me.clone(), 1)],
            placed,
            Vec::new(),
            Vec::new(),
        ));
        let own = &node.merge.placed[&me];
        assert!(own.warp.is_some() && own.bend_waits);
        assert!(node.merge.compose_dirty);
        // The placement itself is the one held.
        assert_eq!(own.my_from_map, Se2::identity());
    }

    /// A peer's map placed at `my_from_map` (through `warp` if given), revision 1, by a link
    /// of confidence and acceptance 0.9 on 100 agreeing cells.
    fn placed_at(my_from_map: Se2, warp: Option<Arc<Warp>>) -> Placed {
        Placed {
            my_from_map,
            warp,
            bend: (0.0, 0.0),
            last_bend: None,
            bend_waits: false,
            confidence: 0.9,
            sigma: None,
            acceptance: 0.9,
            agreeing_cells: 100,
            revision: 1,
        }
    }

    /// `name`'s map (epoch 7) at revision 1, heard by its grid stream.
    fn hear_grid(node: &mut Node, name: &str, now: Now) -> MapKey {
        let robot = RobotId::new(name).unwrap();
        let mut encoder = GridEncoder::new(GridEncoderConfig {
            keyframe_interval: 50,
        });
        let body = encoder
            .next(&convert::snapshot_of(&grid(4000), 1))
            .unwrap()
            .unwrap();
        let meta = Meta {
            sender: robot.clone(),
            map_epoch: 7,
            seq: 1,
            stamp_nanos: 0,
        };
        let key = key(&node.config.swarm, &robot, KeyKind::Grid);
        let payload = protocol::encode(&meta, &Body::Grid(body)).unwrap();
        node.handle(MeshEvent::Sample { key, payload }, now);
        MapKey { robot, epoch: 7 }
    }

    #[test]
    fn a_placement_that_moved_by_a_hair_is_drawn_where_it_was() {
        let clock = crate::clock::ManualClock::new(0);
        let now = Now::of(&*clock);
        let mut node = estimated_node(&clock);
        let me = node.me().clone();
        let (r1, r2) = (
            hear_grid(&mut node, "r1", now),
            hear_grid(&mut node, "r2", now),
        );
        // r1 bends: its far node sits `far` beyond its near one.
        let bent = |dy: f64, far: f64| {
            let near = Se2::translation(1.0, dy);
            let nodes = vec![near, Se2::translation(1.0, dy + far)];
            Arc::new(Warp::new(Point2::origin(), 2.0, (2, 1), nodes).unwrap())
        };
        let inputs = vec![(me.clone(), 1), (r1.clone(), 1), (r2.clone(), 1)];
        let finish = |node: &mut Node, r2_at: Se2, r1_warp: Arc<Warp>| {
            let mut placed = node.merge.placed.clone();
            placed.insert(
                r1.clone(),
                placed_at(Se2::translation(1.0, 0.0), Some(r1_warp)),
            );
            placed.insert(r2.clone(), placed_at(r2_at, None));
            node.merge.in_flight = true;
            node.finish_estimate(outcome(inputs.clone(), placed, Vec::new(), Vec::new()));
        };
        let r1_drawn = |node: &Node| node.merge.drawn[&r1].warp.clone().unwrap();
        finish(&mut node, Se2::translation(0.0, 2.0), bent(0.0, 0.02));
        assert!(node.recompose(now));
        let first = r1_drawn(&node);
        // Only r1's warp moved, 4 mm: nothing to draw.
        finish(&mut node, Se2::translation(0.0, 2.0), bent(0.004, 0.02));
        assert!(!node.merge.compose_dirty);
        assert_eq!(node.merge.placed[&r1].warp, Some(bent(0.004, 0.02)));
        // r2 moved 5 cm, r1's warp 4 mm: r2 is drawn anew, r1 where it was.
        finish(&mut node, Se2::translation(0.05, 2.0), bent(0.004, 0.02));
        assert!(node.recompose(now));
        assert!(Arc::ptr_eq(&r1_drawn(&node), &first));
        assert_eq!(
            node.merge.drawn[&r2].my_from_map,
            Se2::translation(0.05, 2.0)
        );
        // r1's far node moved 3 cm: drawn anew.
        finish(&mut node, Se2::translation(0.05, 2.0), bent(0.004, 0.05));
        assert!(node.merge.compose_dirty && node.recompose(now));
        assert_eq!(r1_drawn(&node), bent(0.004, 0.05));
    }

    #[test]
    fn links_go_out_only_for_direct_proven_pairs_and_an_empty_list_withdraws() {
        let clock = crate::clock::ManualClock::new(0);
        let now = || Now::of(&*clock);
        let mut node = node();
        node.set_local_grid(grid(4100));
        let links_sent = |out: &[Outgoing]| -> Option<Vec<Link>> {
            out.iter().find_map(|o| match o {
                Outgoing::Put { key, payload } if key.ends_with("/links") => {
                    match protocol::decode(payload).unwrap().body {
                        Body::Links(body) => Some(body.links),
                        _ => None,
                    }
                }
                _ => None,
            })
        };
        let peer = MapKey {
            robot: RobotId::new("r1").unwrap(),
            epoch: 7,
        };
        let placed = placed_at(Se2::identity(), None);
        // Before any estimate, nothing goes out.
        node.merge.placed.insert(peer.clone(), placed);
        node.publisher.links_changed = true;
        assert_eq!(links_sent(&node.poll(now())), None);
        // Verified directly and proven: its link goes out.
        let me = node.me().clone();
        // An estimate of my map and the peer's that placed `placed` with these pairs.
        let finish = |node: &mut Node, placed, usable_pairs, failed_pairs| {
            node.merge.in_flight = true;
            node.finish_estimate(outcome(
                vec![(me.clone(), 1), (peer.clone(), 1)],
                placed,
                usable_pairs,
                failed_pairs,
            ));
        };
        let placed_now = node.merge.placed.clone();
        // Placed (through a chain, say) but not verified directly: an empty list goes out
        // (this agent merges).
        finish(&mut node, placed_now.clone(), Vec::new(), Vec::new());
        clock.advance(Duration::from_secs(1));
        node.publisher.links_changed = true;
        assert_eq!(links_sent(&node.poll(now())), Some(Vec::new()));
        finish(
            &mut node,
            placed_now,
            vec![(me.clone(), peer.clone())],
            Vec::new(),
        );
        clock.advance(Duration::from_secs(1));
        let sent = links_sent(&node.poll(now())).unwrap();
        assert_eq!(sent.len(), 1);
        // Placed nowhere any more: the empty list goes out, as a withdrawal.
        finish(
            &mut node,
            BTreeMap::new(),
            Vec::new(),
            vec![(me.clone(), peer.clone())],
        );
        clock.advance(Duration::from_secs(1));
        assert_eq!(links_sent(&node.poll(now())), Some(Vec::new()));
    }
}
