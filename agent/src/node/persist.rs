//! What a node keeps across a restart, without I/O: [`Node::export_state`] gives a
//! [`NodeState`] (written by the runtime through `crate::state`), and [`Node::restore`] takes
//! one back into a node that has not run yet.
//!
//! Restored knowledge is a prior, never a verdict. Peers' grids and features are what they
//! sent (their owners resend newer ones); placements are composed at once, so the merged map
//! is right from the first composition, but the pairs behind them are not settled: the first
//! estimate re-verifies each placement with the rivals its last search found, as it would
//! re-verify last round's.
//!
//! Two rules keep the restarted agent's messages from looking stale to its peers, which drop
//! what is not newer than what they heard from a map epoch (`Peer::fresh`, `apply_grid`):
//! every stream's sequence number and the own grid's revision resume [`SEQ_RESUME_MARGIN`]
//! above the persisted high-water marks, and the own epoch is kept only while the robot's map
//! is the same map ([`same_map`]): a map that no longer agrees with the persisted one is a new
//! map, and gets a new epoch, as a new SLAM map would.

use super::merger::Placed;
use super::peers::{GridOutcome, MapKey};
use super::{Node, Now};
use crate::convert;
use engine::features::{FeatureSet, WALL_THRESHOLD};
use engine::geometry::Se2;
use engine::grid::{OccupancyGrid, UNKNOWN};
use protocol::{GridEncoder, GridEncoderConfig, KeyKind, RobotId, SwarmId};
use std::hash::{Hash, Hasher};
use std::sync::Arc;

/// A restarted agent resumes each stream this far above the persisted high-water mark. The
/// state is written whenever a stream advanced by [`SEQ_WRITE_STEP`] (and at most
/// `MAX_STATE_INTERVAL` after anything else changed), and no stream goes faster than 1,000
/// messages a second (the rates' cap), so fewer than 2^18 + 60,000 messages can go out after
/// the last complete write: the margin, 2^20, covers them with room to spare, and u64 holds
/// 2^44 restarts of it.
pub const SEQ_RESUME_MARGIN: u64 = 1 << 20;
/// A stream that advanced this far since the last write makes the state worth writing again.
pub const SEQ_WRITE_STEP: u64 = 1 << 18;
/// The streams whose sequence numbers are persisted (snapshot replies reuse the grid's).
pub const STREAMS: [KeyKind; 5] = [
    KeyKind::Grid,
    KeyKind::Features,
    KeyKind::Pose,
    KeyKind::Links,
    KeyKind::Goal,
];
/// The robot's map after a restart is the persisted one if it still holds this share of the
/// persisted known cells, known and of the same kind (wall or not) at the same place in the
/// map frame. A map that grew keeps nearly all of them; a new SLAM map, a map re-anchored by a
/// relocalisation, or one a loop closure moved a lot, does not.
pub const SAME_MAP_SHARE: f64 = 0.9;

/// One map as persisted: its last consistent grid and the features computed on it.
#[derive(Debug, Clone)]
pub struct MapState {
    /// Whose map.
    pub key: MapKey,
    /// The grid's revision.
    pub revision: u64,
    /// The grid stream's position the grid stands for (the owner's sequence number).
    pub seq: u64,
    /// The grid.
    pub grid: Arc<OccupancyGrid>,
    /// Features and the revision they were computed on.
    pub features: Option<(u64, Arc<FeatureSet>)>,
    /// The owner's current map (the last epoch it spoke from).
    pub current: bool,
}

/// What this node believed of a pair of maps it verified.
#[derive(Debug, Clone, PartialEq)]
pub struct PairState {
    /// The first map.
    pub a: MapKey,
    /// The second.
    pub b: MapKey,
    /// Where the second lies in the first.
    pub a_map_from_b_map: Se2,
    /// The rivals judged against (`a_map_from_b_map`, best first).
    pub rivals: Vec<Se2>,
    /// Known cells of both maps at the search that found the rivals, if one did.
    pub rivals_known: Option<(usize, usize)>,
    /// Known cells of both maps when the pair was last accepted.
    pub known: (usize, usize),
    /// Known cells when it was first accepted at this placement.
    pub first_known: (usize, usize),
    /// Agreeing walls then.
    pub first_agree: usize,
    /// Accepted again on grown maps (else on probation).
    pub proven: bool,
    /// Confidence of the last acceptance.
    pub confidence: f64,
}

/// Everything a node persists; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct NodeState {
    /// The swarm.
    pub swarm: SwarmId,
    /// This robot.
    pub robot: RobotId,
    /// This robot's map epoch.
    pub epoch: u64,
    /// The own grid's revision high-water mark.
    pub own_revision: u64,
    /// Each stream's last sequence number.
    pub seq: Vec<(KeyKind, u64)>,
    /// The own map (to tell whether the map after a restart is the same map).
    pub own: Option<MapState>,
    /// Every peer map with a grid.
    pub maps: Vec<MapState>,
    /// Where each merged map sits in mine (rigid: warps are not kept).
    pub placed: Vec<(MapKey, Placed)>,
    /// The pairs this node verified.
    pub pairs: Vec<PairState>,
}

/// What [`Node::restore`] took in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Restored {
    /// Peer maps.
    pub maps: usize,
    /// Placements.
    pub placed: usize,
    /// Pair records.
    pub pairs: usize,
    /// Whether the persisted epoch is kept for now (until the first local grid says whether
    /// the map is the same).
    pub epoch_kept: bool,
}

/// A state that is not this node's.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RestoreError {
    /// Another robot's state.
    #[error("the state is robot `{found}`'s, and this agent is `{expected}`")]
    OtherRobot {
        /// This robot.
        expected: RobotId,
        /// The state's.
        found: RobotId,
    },
    /// Another swarm's state.
    #[error("the state is of swarm `{found}`, and this agent is in `{expected}`")]
    OtherSwarm {
        /// This swarm.
        expected: SwarmId,
        /// The state's.
        found: SwarmId,
    },
}

/// A restored epoch waiting for the first local grid.
#[derive(Debug)]
pub(super) struct Resume {
    own: Arc<OccupancyGrid>,
    own_revision: u64,
    fresh_epoch: u64,
}

impl Node {
    /// What this node would need to resume after a crash. Cheap: grids and features are
    /// shared, not copied.
    pub fn export_state(&self) -> NodeState {
        let own = match &self.resume {
            // Still waiting to know whether the map is the same: keep the persisted one.
            Some(r) => Some(MapState {
                key: self.me.clone(),
                revision: r.own_revision,
                seq: 0,
                grid: Arc::clone(&r.own),
                features: None,
                current: true,
            }),
            None => self.local.grid.as_ref().map(|grid| MapState {
                key: self.me.clone(),
                revision: self.local.revision,
                seq: self.publisher.last_seq(KeyKind::Grid),
                grid: Arc::clone(grid),
                features: None,
                current: true,
            }),
        };
        let maps = self
            .peers
            .maps()
            .filter_map(|(key, map)| {
                let current = self
                    .peers
                    .peer(&key.robot)
                    .is_some_and(|p| p.epoch == Some(key.epoch));
                Some(MapState {
                    key: key.clone(),
                    revision: map.revision()?,
                    seq: map.last_grid_seq()?,
                    grid: Arc::clone(map.grid()?),
                    features: map
                        .features()
                        .and_then(|f| Some((map.revision()?, Arc::clone(f)))),
                    current,
                })
            })
            .collect();
        NodeState {
            swarm: self.config.swarm.clone(),
            robot: self.config.robot.clone(),
            epoch: self.config.epoch,
            own_revision: self.local.revision,
            seq: STREAMS
                .iter()
                .map(|&k| (k, self.publisher.last_seq(k)))
                .collect(),
            own,
            maps,
            placed: self
                .merge
                .placed
                .iter()
                .map(|(k, p)| (k.clone(), p.clone()))
                .collect(),
            pairs: self.merge.placements.export(),
        }
    }

    /// A digest of what [`export_state`](Self::export_state) would hold that is worth
    /// writing again when it changes: epoch, revisions, features, placements, estimates, and
    /// the streams' positions in steps of [`SEQ_WRITE_STEP`].
    pub fn state_version(&self) -> u64 {
        let mut h = std::hash::DefaultHasher::new();
        self.config.epoch.hash(&mut h);
        self.resume.is_some().hash(&mut h);
        self.local.revision.hash(&mut h);
        self.stats.estimates.hash(&mut h);
        for (k, p) in &self.merge.placed {
            (k, p.revision).hash(&mut h);
        }
        for (k, m) in self.peers.maps() {
            (k, m.revision(), m.features().is_some()).hash(&mut h);
        }
        for (k, p) in self.peers.peers() {
            (k, p.epoch).hash(&mut h);
        }
        for kind in STREAMS {
            (self.publisher.last_seq(kind) / SEQ_WRITE_STEP).hash(&mut h);
        }
        h.finish()
    }

    /// Takes a persisted state into this node, which must not have run yet. Streams and the
    /// own revision resume above the persisted ones; the persisted epoch is kept until the
    /// first local grid shows whether the robot's map is the same map (else `fresh_epoch`
    /// takes over, and the placements, which are in the old map's frame, are dropped).
    pub fn restore(
        &mut self,
        state: NodeState,
        fresh_epoch: u64,
        now: Now,
    ) -> Result<Restored, RestoreError> {
        if state.robot != self.config.robot {
            return Err(RestoreError::OtherRobot {
                expected: self.config.robot.clone(),
                found: state.robot,
            });
        }
        if state.swarm != self.config.swarm {
            return Err(RestoreError::OtherSwarm {
                expected: self.config.swarm.clone(),
                found: state.swarm,
            });
        }
        let mut restored = Restored::default();
        for kind in STREAMS {
            let last = state
                .seq
                .iter()
                .find(|(k, _)| *k == kind)
                .map_or(0, |(_, s)| *s);
            self.publisher
                .seq
                .insert(kind, last.saturating_add(SEQ_RESUME_MARGIN));
        }
        self.local.revision = state.own_revision.saturating_add(SEQ_RESUME_MARGIN);
        let own = state
            .own
            .filter(|own| own.key.robot == state.robot && own.key.epoch == state.epoch);
        // Without a map of its own there is nothing to tell a new map by: a new epoch.
        if let Some(own) = own {
            self.set_epoch(state.epoch);
            self.resume = Some(Resume {
                own: own.grid,
                own_revision: own.revision,
                fresh_epoch,
            });
            restored.epoch_kept = true;
        } else {
            self.set_epoch(fresh_epoch);
        }
        let mut keyframes = GridEncoder::new(GridEncoderConfig::default());
        for map in state.maps {
            if map.key.robot == self.config.robot {
                continue;
            }
            // Its map came from valid messages: it spoke, and is not one to forget first.
            let Some(peer) = self.peers.admit(&map.key.robot, true) else {
                tracing::warn!(robot = %map.key.robot, "too many peers; a saved map left out");
                continue;
            };
            if map.current || peer.epoch.is_none() {
                peer.epoch = Some(map.key.epoch);
            }
            let keyframe = match keyframes.keyframe(&convert::snapshot_of(&map.grid, map.revision))
            {
                Ok(k) => k,
                Err(e) => {
                    tracing::warn!(robot = %map.key.robot, error = %e, "a saved map left out");
                    continue;
                }
            };
            let features = map
                .features
                .as_ref()
                .map(|(revision, f)| convert::features_body_of(f, *revision));
            let outcome = self.peers.map_mut(&map.key).apply_snapshot(
                map.seq,
                &keyframe,
                features.as_ref(),
                now.mono,
            );
            match outcome {
                GridOutcome::Applied(_) => {
                    self.climb(&map.key);
                    restored.maps += 1;
                }
                other => {
                    tracing::warn!(robot = %map.key.robot, ?other, "a saved map left out");
                }
            }
        }
        if restored.epoch_kept {
            for (key, mut placed) in state.placed {
                let known =
                    key == self.me || self.peers.map(&key).is_some_and(|m| m.grid().is_some());
                if known {
                    // A warp is not kept: the map is placed rigidly until an estimate bends it.
                    placed.warp = None;
                    placed.bend = (0.0, 0.0);
                    placed.last_bend = None;
                    placed.bend_waits = false;
                    self.merge.placed.insert(key, placed);
                }
            }
            restored.placed = self.merge.placed.keys().filter(|k| **k != self.me).count();
            self.merge.compose_dirty = true;
        }
        let present: Vec<MapKey> = std::iter::once(self.me.clone())
            .chain(self.peers.maps().map(|(k, _)| k.clone()))
            .collect();
        let pairs: Vec<PairState> = state
            .pairs
            .into_iter()
            .filter(|p| present.contains(&p.a) && present.contains(&p.b))
            .collect();
        restored.pairs = pairs.len();
        self.merge.placements.restore(pairs, now.mono);
        Ok(restored)
    }

    /// Whether the node still waits for its first local grid to decide its epoch (it then
    /// publishes nothing that carries the epoch).
    pub fn epoch_pending(&self) -> bool {
        self.resume.is_some()
    }

    fn set_epoch(&mut self, epoch: u64) {
        self.config.epoch = epoch;
        self.me.epoch = epoch;
    }

    /// The first local grid after a restore: the same map keeps the epoch, another map gets
    /// the fresh one and loses what was placed in the old map's frame.
    pub(super) fn settle_epoch(&mut self, grid: &OccupancyGrid) {
        let Some(resume) = self.resume.take() else {
            return;
        };
        let share = agreeing_share(&resume.own, grid);
        if share >= SAME_MAP_SHARE {
            tracing::info!(
                epoch = self.config.epoch,
                agreeing = share,
                "own map agrees with the saved one: keeping map epoch"
            );
            return;
        }
        let old = self.me.clone();
        self.set_epoch(resume.fresh_epoch);
        tracing::warn!(
            old = old.epoch,
            new = self.config.epoch,
            agreeing = share,
            "own map differs from the saved one: new map epoch, saved placements dropped"
        );
        self.merge.placed.clear();
        self.merge.placements.forget(&old);
        self.merge.rungs.remove(&old);
        self.merge.known.remove(&old);
        self.merge.compose_dirty = true;
    }
}

/// Whether `now` is the map `saved` was: see [`SAME_MAP_SHARE`].
pub fn same_map(saved: &OccupancyGrid, now: &OccupancyGrid) -> bool {
    agreeing_share(saved, now) >= SAME_MAP_SHARE
}

/// The share of `saved`'s known cells that `now` knows, of the same kind (wall or not), at
/// the same place of the map frame; 0 for another resolution or a map with nothing known.
fn agreeing_share(saved: &OccupancyGrid, now: &OccupancyGrid) -> f64 {
    let (gs, gn) = (saved.geometry(), now.geometry());
    let res = gs.res_m_per_cell();
    if (res - gn.res_m_per_cell()).abs() > 1e-9 * res {
        return 0.0;
    }
    let wall = |v: i8| v >= WALL_THRESHOLD;
    let (mut known, mut agree) = (0usize, 0usize);
    for row in 0..gs.height() {
        for col in 0..gs.width() {
            let Some(v) = saved.get(col, row).filter(|&v| v != UNKNOWN) else {
                continue;
            };
            known += 1;
            let here = gs.cell_centre_m(i64::from(col), i64::from(row));
            if now
                .value_at(here)
                .is_some_and(|w| w != UNKNOWN && wall(w) == wall(v))
            {
                agree += 1;
            }
        }
    }
    if known == 0 {
        0.0
    } else {
        agree as f64 / known as f64
    }
}
