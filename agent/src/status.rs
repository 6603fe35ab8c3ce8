//! `status.json`: what this agent knows, as the HTTP endpoint and the output folder show it.
//! An edge type with its own serde derives, converted from the node's state in one place.

use crate::node::guard::{Refusal, Refusals};
use crate::node::{Node, Now, PeerStatus};
use engine::geometry::{Se2, xytheta};
use serde::{Deserialize, Serialize};

/// A transform or pose, `{x, y, theta}` (metres, radians).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct XyTheta {
    /// x, metres.
    pub x: f64,
    /// y, metres.
    pub y: f64,
    /// Heading, radians.
    pub theta: f64,
}

impl From<&Se2> for XyTheta {
    fn from(t: &Se2) -> Self {
        let (x, y, theta) = xytheta(t);
        Self { x, y, theta }
    }
}

/// Geometry of the merged map, to draw robots over `map.png`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapInfo {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Metres per cell.
    pub resolution: f64,
    /// `my_map_from_grid`: the map-frame pose of cell (0, 0)'s corner (row 0 is the lowest y;
    /// the PNG's top row is the highest).
    pub origin: XyTheta,
}

/// One peer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeerJson {
    /// Its robot id.
    pub id: String,
    /// Its liveliness token is present.
    pub alive: bool,
    /// Seconds since we last heard from it.
    pub last_seen_s_ago: Option<f64>,
    /// Its current map epoch.
    pub map_epoch: Option<u64>,
    /// Its current map's revision as held here.
    pub grid_revision: Option<u64>,
    /// Its current map is placed in mine.
    pub merged: bool,
    /// `my_map_from_peer_map`, if merged: for a map that bends, its best rigid fit where it
    /// overlaps the maps it is linked to.
    pub transform: Option<XyTheta>,
    /// How much its map was bent into mine: the largest shift from `transform` where it has
    /// walls, metres (0 when placed rigidly; null when not merged).
    #[serde(default)]
    pub bend_m: Option<f64>,
    /// The largest turn from `transform` there, degrees.
    #[serde(default)]
    pub bend_deg: Option<f64>,
    /// Its robot's pose in my map frame, if merged and known.
    pub pose: Option<XyTheta>,
    /// Standard deviation of `pose`: position (metres).
    pub pose_sigma_m: Option<f64>,
    /// Standard deviation of `pose`: heading (radians).
    pub pose_sigma_rad: Option<f64>,
    /// Confidence of the placement, 0..=1.
    pub confidence: f64,
    /// Maps of its earlier epochs still in the merge.
    pub older_maps: usize,
    /// The frontier it is heading for, `[x, y]` in my map frame, if merged and claimed.
    pub goal: Option<[f64; 2]>,
}

/// Merge counters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MergeJson {
    /// Estimates run.
    pub estimates: u64,
    /// Duration of the last estimate, milliseconds.
    pub last_estimate_ms: f64,
    /// Compositions of the merged map.
    pub compositions: u64,
    /// Duration of the last composition, milliseconds.
    pub last_compose_ms: f64,
    /// Messages accepted.
    pub received: u64,
    /// Messages refused, for every reason but replays.
    pub rejected: u64,
    /// Messages refused, by reason.
    #[serde(default)]
    pub refused: RefusedJson,
}

/// Messages and queries refused, by reason (see `node::guard::Refusal`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RefusedJson {
    /// Not a protocol message: garbage, truncated, damaged, a length over its limit.
    pub undecodable: u64,
    /// Another protocol major version.
    pub version: u64,
    /// An envelope whose sender is not the robot of its key.
    pub forged: u64,
    /// A body on a key of another kind.
    pub misaddressed: u64,
    /// Decoded but contradicting the protocol.
    pub invalid: u64,
    /// An old sequence number: a replay or a duplicate.
    pub replayed: u64,
    /// From a robot that found the peer table full of robots that had spoken.
    pub crowded: u64,
    /// Snapshot queries over their requester's budget or the node's, not answered.
    pub query_limited: u64,
}

impl From<&Refusals> for RefusedJson {
    fn from(r: &Refusals) -> Self {
        Self {
            undecodable: r.count(Refusal::Undecodable),
            version: r.count(Refusal::Version),
            forged: r.count(Refusal::Forged),
            misaddressed: r.count(Refusal::Misaddressed),
            invalid: r.count(Refusal::Invalid),
            replayed: r.count(Refusal::Replayed),
            crowded: r.count(Refusal::Crowded),
            query_limited: r.count(Refusal::QueryLimited),
        }
    }
}

/// The whole status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusJson {
    /// This robot's id.
    pub robot_id: String,
    /// The swarm.
    pub swarm: String,
    /// This robot's map epoch.
    pub map_epoch: u64,
    /// This robot's pose in its own map frame.
    pub pose: Option<XyTheta>,
    /// The merged map's geometry, once there is one.
    pub map: Option<MapInfo>,
    /// Counters.
    pub merge: MergeJson,
    /// Every peer heard of, sorted by id.
    pub peers: Vec<PeerJson>,
}

impl StatusJson {
    /// The status of `node` at `now`.
    pub fn of(node: &Node, now: Now) -> Self {
        let stats = node.stats();
        let config = node.config();
        Self {
            robot_id: config.robot.to_string(),
            swarm: config.swarm.to_string(),
            map_epoch: config.epoch,
            pose: node.local_pose().as_ref().map(XyTheta::from),
            map: node.merged().map(|m| {
                let g = m.geometry();
                MapInfo {
                    width: g.width(),
                    height: g.height(),
                    resolution: g.res_m_per_cell(),
                    origin: XyTheta::from(&g.map_from_grid()),
                }
            }),
            merge: MergeJson {
                estimates: stats.estimates,
                last_estimate_ms: stats.last_estimate.as_secs_f64() * 1e3,
                compositions: stats.compositions,
                last_compose_ms: stats.last_compose.as_secs_f64() * 1e3,
                received: stats.received,
                rejected: stats.rejected,
                refused: RefusedJson::from(&stats.refused),
            },
            peers: node.peer_status(now).iter().map(PeerJson::from).collect(),
        }
    }
}

impl From<&PeerStatus> for PeerJson {
    fn from(p: &PeerStatus) -> Self {
        Self {
            id: p.robot.to_string(),
            alive: p.alive,
            last_seen_s_ago: p.last_seen_ago.map(|d| d.as_secs_f64()),
            map_epoch: p.epoch,
            grid_revision: p.grid_revision,
            merged: p.placed.is_some(),
            transform: p.placed.as_ref().map(|q| XyTheta::from(&q.my_from_map)),
            pose: p.pose.as_ref().map(XyTheta::from),
            pose_sigma_m: p.pose_sigma.map(|s| s.0),
            pose_sigma_rad: p.pose_sigma.map(|s| s.1),
            bend_m: p.placed.as_ref().map(|q| q.bend.0),
            bend_deg: p.placed.as_ref().map(|q| q.bend.1.to_degrees()),
            confidence: p.placed.as_ref().map_or(0.0, |q| q.confidence),
            older_maps: p.older_maps,
            goal: p.goal.map(|g| [g.x, g.y]),
        }
    }
}
