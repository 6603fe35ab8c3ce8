//! What this agent knows of its peers: per robot its liveliness, last pose and links, and per
//! map (robot and map epoch) the last consistent grid and the features computed on it.
//!
//! A map is the unit of merging: a robot that restarts with a new SLAM map gets a new epoch and
//! a new map here, and its old map stays (its knowledge is not lost). Everything is bounded:
//! [`MAX_PEERS`] robots, [`MAX_EPOCHS_PER_PEER`] maps each (the oldest goes first). A full
//! table makes room by forgetting a robot that never sent a valid message (a liveliness token
//! costs nothing to forge), never one that did.

use crate::convert;
use engine::features::FeatureSet;
use engine::geometry::Se2;
use engine::grid::OccupancyGrid;
use nalgebra::Point2;
use protocol::{ApplyError, FeaturesBody, GridAssembler, GridBody, LinksBody, RobotId};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

/// Most robots tracked; messages from more are ignored (and logged).
pub const MAX_PEERS: usize = 64;
/// Most maps (epochs) kept per robot.
pub const MAX_EPOCHS_PER_PEER: usize = 3;

/// A map: whose, and which of its map frames.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct MapKey {
    /// The robot.
    pub robot: RobotId,
    /// Its map epoch.
    pub epoch: u64,
}

/// A peer's map as rebuilt from its stream.
#[derive(Debug, Default)]
pub struct PeerMap {
    assembler: GridAssembler,
    grid: Option<Arc<OccupancyGrid>>,
    features: Option<(u64, Arc<FeatureSet>)>,
    last_grid_seq: Option<u64>,
    /// When the grid last changed (monotonic).
    pub updated_at: Option<Duration>,
}

/// What applying a grid message did.
#[derive(Debug, PartialEq, Eq)]
pub enum GridOutcome {
    /// The grid changed to this revision.
    Applied(u64),
    /// An old or repeated message; nothing changed.
    Stale,
    /// The stream has a gap (or we never had a keyframe): a snapshot is needed.
    NeedSnapshot,
    /// The body contradicts the protocol.
    Invalid(String),
}

impl PeerMap {
    /// The last consistent grid.
    pub fn grid(&self) -> Option<&Arc<OccupancyGrid>> {
        self.grid.as_ref()
    }

    /// Its revision.
    pub fn revision(&self) -> Option<u64> {
        self.assembler.revision()
    }

    /// The grid stream's position the grid stands for.
    pub fn last_grid_seq(&self) -> Option<u64> {
        self.last_grid_seq
    }

    /// The peer's features, if they were computed on the current revision.
    pub fn features(&self) -> Option<&Arc<FeatureSet>> {
        let (revision, features) = self.features.as_ref()?;
        (Some(*revision) == self.revision()).then_some(features)
    }

    /// Applies a grid message with sequence number `seq`.
    pub fn apply_grid(&mut self, seq: u64, body: &GridBody, now: Duration) -> GridOutcome {
        if self.last_grid_seq.is_some_and(|last| seq <= last) {
            return GridOutcome::Stale;
        }
        match self.assembler.apply(body) {
            Ok(applied) => {
                self.last_grid_seq = Some(seq);
                self.refresh(now);
                GridOutcome::Applied(applied.revision)
            }
            Err(ApplyError::NeedKeyframe(_)) => GridOutcome::NeedSnapshot,
            Err(e) => GridOutcome::Invalid(e.to_string()),
        }
    }

    /// Replaces the grid with a snapshot's keyframe; `seq` is the grid stream's position it
    /// stands for.
    pub fn apply_snapshot(
        &mut self,
        seq: u64,
        keyframe: &GridBody,
        features: Option<&FeaturesBody>,
        now: Duration,
    ) -> GridOutcome {
        if self.last_grid_seq.is_some_and(|last| seq < last) {
            return GridOutcome::Stale;
        }
        let mut fresh = GridAssembler::new();
        if let Err(e) = fresh.apply(keyframe) {
            return GridOutcome::Invalid(e.to_string());
        }
        let revision = fresh.revision().unwrap_or_default();
        let changed = self.assembler.revision() != Some(revision) || self.grid.is_none();
        self.assembler = fresh;
        self.last_grid_seq = Some(seq);
        if let Some(f) = features {
            self.set_features(f);
        }
        if changed {
            self.refresh(now);
            GridOutcome::Applied(revision)
        } else {
            GridOutcome::Stale
        }
    }

    /// Keeps features (used only while their revision is the grid's).
    pub fn set_features(&mut self, body: &FeaturesBody) {
        self.features = Some((body.grid_revision, Arc::new(convert::feature_set_of(body))));
    }

    fn refresh(&mut self, now: Duration) {
        self.grid = self
            .assembler
            .grid()
            .and_then(|snapshot| convert::grid_of(snapshot).ok())
            .map(Arc::new);
        self.updated_at = Some(now);
    }
}

/// A peer's last pose, as it sent it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeerPose {
    /// The map epoch the pose is in.
    pub epoch: u64,
    /// `peer_map_from_robot`.
    pub map_from_robot: Se2,
    /// Covariance of (x, y, theta), row-major.
    pub covariance: [f64; 9],
    /// When it arrived (our monotonic clock) minus its stated age: when it was observed.
    pub observed_at: Duration,
}

/// A peer's last exploration goal, as it sent it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeerGoal {
    /// The map epoch the goal is in.
    pub epoch: u64,
    /// The goal in the peer's map frame; `None`: the peer withdrew its claim.
    pub target: Option<Point2<f64>>,
    /// When it arrived (our monotonic clock).
    pub heard_at: Duration,
}

/// One robot of the swarm.
#[derive(Debug)]
pub struct Peer {
    /// Whether its liveliness token is present.
    pub alive: bool,
    /// When we last heard anything from it.
    pub last_seen: Option<Duration>,
    /// Its current map epoch (the last one it spoke from).
    pub epoch: Option<u64>,
    /// Its last pose.
    pub pose: Option<PeerPose>,
    /// Its last exploration goal.
    pub goal: Option<PeerGoal>,
    /// Its last published links (and their rivals), with the epoch of the map they start
    /// from. An empty list is news too: the peer withdrew what it linked before.
    pub links: Option<(u64, LinksBody)>,
    /// When those links were last heard (links are re-sent now and then; unheard, they
    /// expire).
    pub links_heard_at: Option<Duration>,
    /// When we last asked for its snapshot.
    pub snapshot_asked_at: Option<Duration>,
    /// Whether it ever sent a valid message (not only a liveliness token).
    pub spoke: bool,
    last_seq: BTreeMap<(u64, u8), u64>,
}

impl Peer {
    fn new() -> Self {
        Self {
            alive: false,
            last_seen: None,
            epoch: None,
            pose: None,
            goal: None,
            links: None,
            links_heard_at: None,
            snapshot_asked_at: None,
            spoke: false,
            last_seq: BTreeMap::new(),
        }
    }

    /// Its links with the epoch of the map they start from, if heard within `expire` before
    /// `now` (monotonic).
    pub fn held_links(&self, now: Duration, expire: Duration) -> Option<(u64, &LinksBody)> {
        let heard = self.links_heard_at?;
        let (epoch, links) = self.links.as_ref()?;
        (now.saturating_sub(heard) < expire).then_some((*epoch, links))
    }

    /// Whether message `seq` of stream `stream` (pose, links, features) from `epoch` is newer
    /// than what we have; records it if so.
    pub fn fresh(&mut self, epoch: u64, stream: u8, seq: u64) -> bool {
        if self
            .last_seq
            .get(&(epoch, stream))
            .is_some_and(|&last| seq <= last)
        {
            return false;
        }
        self.last_seq.insert((epoch, stream), seq);
        true
    }
}

/// Every peer and every peer map.
#[derive(Debug, Default)]
pub struct PeerTable {
    peers: BTreeMap<RobotId, Peer>,
    maps: BTreeMap<MapKey, PeerMap>,
}

impl PeerTable {
    /// The peer, if known.
    pub fn peer_mut(&mut self, robot: &RobotId) -> Option<&mut Peer> {
        self.peers.get_mut(robot)
    }

    /// The peer, created if there is room; `spoke`: it just sent a valid message. A full
    /// table forgets the silent robot (no valid message ever) heard from longest ago to make
    /// room; with none silent, a newcomer is refused (`None`). So tokens alone can fill the
    /// table only with each other, and a robot that speaks always gets in while a silent one
    /// is listed.
    pub fn admit(&mut self, robot: &RobotId, spoke: bool) -> Option<&mut Peer> {
        if !self.peers.contains_key(robot) {
            if self.peers.len() >= MAX_PEERS {
                let silent = self
                    .peers
                    .iter()
                    .filter(|(_, p)| !p.spoke)
                    .min_by_key(|(_, p)| p.last_seen)
                    .map(|(r, _)| r.clone());
                let victim = silent?;
                tracing::debug!(%victim, newcomer = %robot, "peer table full: forgetting a silent robot");
                self.peers.remove(&victim);
            }
            self.peers.insert(robot.clone(), Peer::new());
        }
        let peer = self.peers.get_mut(robot)?;
        peer.spoke |= spoke;
        Some(peer)
    }

    /// A peer, if known.
    pub fn peer(&self, robot: &RobotId) -> Option<&Peer> {
        self.peers.get(robot)
    }

    /// Every peer, sorted by id.
    pub fn peers(&self) -> impl Iterator<Item = (&RobotId, &Peer)> {
        self.peers.iter()
    }

    /// The map of `key`, created if there is room (dropping the robot's oldest map).
    pub fn map_mut(&mut self, key: &MapKey) -> &mut PeerMap {
        if !self.maps.contains_key(key) {
            let mine: Vec<MapKey> = self
                .maps
                .iter()
                .filter(|(k, _)| k.robot == key.robot)
                .map(|(k, _)| k.clone())
                .collect();
            if mine.len() >= MAX_EPOCHS_PER_PEER {
                // Oldest by last change; maps never updated go first.
                if let Some(oldest) = mine
                    .iter()
                    .min_by_key(|k| self.maps.get(*k).and_then(|m| m.updated_at))
                {
                    tracing::info!(robot = %oldest.robot, epoch = oldest.epoch, "dropping a peer's oldest map");
                    self.maps.remove(oldest);
                }
            }
        }
        self.maps.entry(key.clone()).or_default()
    }

    /// A map, if known.
    pub fn map(&self, key: &MapKey) -> Option<&PeerMap> {
        self.maps.get(key)
    }

    /// Every map, sorted by key.
    pub fn maps(&self) -> impl Iterator<Item = (&MapKey, &PeerMap)> {
        self.maps.iter()
    }
}
