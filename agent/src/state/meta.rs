//! The state file's meta record: ids, epoch, stream positions, placements and pairs, as JSON
//! (an edge type: the node's types carry no serde), every value checked on the way in.

use super::{MAX_RECORDS, StateError, record_error};
use crate::node::merger::Placed;
use crate::node::peers::MapKey;
use crate::node::persist::{MapState, NodeState, PairState, STREAMS};
use engine::geometry::{Se2, se2, xytheta};
use protocol::{RobotId, SwarmId};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Most rivals kept per pair.
pub const MAX_PAIR_RIVALS: usize = 64;

/// `{x, y, theta}` as three numbers.
type Xyt = [f64; 3];

pub(super) fn xyt(t: &Se2) -> Xyt {
    let (x, y, theta) = xytheta(t);
    [x, y, theta]
}

fn se2_of(index: usize, [x, y, theta]: Xyt) -> Result<Se2, StateError> {
    if [x, y, theta].iter().all(|v| v.is_finite()) {
        Ok(se2(x, y, theta))
    } else {
        Err(record_error(index, "a transform that is not finite"))
    }
}

/// The meta record (an edge type: the node's types carry no serde).
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct MetaJson {
    robot: String,
    swarm: String,
    epoch: u64,
    own_revision: u64,
    /// Last sequence number per stream, by key segment (`grid`, `pose`, ...).
    seq: BTreeMap<String, u64>,
    /// Each peer's current map.
    current: Vec<KeyJson>,
    placed: Vec<PlacedJson>,
    pairs: Vec<PairJson>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct KeyJson {
    robot: String,
    epoch: u64,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlacedJson {
    map: KeyJson,
    /// `my_map_from_map`.
    my_from_map: Xyt,
    confidence: f64,
    sigma: Option<Xyt>,
    acceptance: f64,
    agreeing_cells: u64,
    revision: u64,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PairJson {
    a: KeyJson,
    b: KeyJson,
    a_map_from_b_map: Xyt,
    rivals: Vec<Xyt>,
    rivals_known: Option<[u64; 2]>,
    known: [u64; 2],
    first_known: [u64; 2],
    first_agree: u64,
    proven: bool,
    confidence: f64,
}

impl KeyJson {
    fn of(k: &MapKey) -> Self {
        Self {
            robot: k.robot.to_string(),
            epoch: k.epoch,
        }
    }

    fn key(&self) -> Result<MapKey, StateError> {
        Ok(MapKey {
            robot: RobotId::new(&self.robot).map_err(|e| record_error(0, e))?,
            epoch: self.epoch,
        })
    }
}

fn pair_of(p: [usize; 2]) -> [u64; 2] {
    p.map(|n| n as u64)
}

fn cells(index: usize, [a, b]: [u64; 2]) -> Result<(usize, usize), StateError> {
    let one = |n: u64| usize::try_from(n).map_err(|_| record_error(index, "a count too large"));
    Ok((one(a)?, one(b)?))
}

fn unit(value: f64) -> Result<f64, StateError> {
    if value.is_finite() && (0.0..=1.0).contains(&value) {
        Ok(value)
    } else {
        Err(record_error(0, format!("{value} is not in [0, 1]")))
    }
}

impl MetaJson {
    pub(super) fn of(s: &NodeState) -> Self {
        Self {
            robot: s.robot.to_string(),
            swarm: s.swarm.to_string(),
            epoch: s.epoch,
            own_revision: s.own_revision,
            seq: s
                .seq
                .iter()
                .map(|(k, n)| (k.as_str().to_owned(), *n))
                .collect(),
            current: s
                .maps
                .iter()
                .filter(|m| m.current)
                .map(|m| KeyJson::of(&m.key))
                .collect(),
            placed: s
                .placed
                .iter()
                .map(|(k, p)| PlacedJson {
                    map: KeyJson::of(k),
                    my_from_map: xyt(&p.my_from_map),
                    confidence: p.confidence,
                    sigma: p.sigma.map(|v| [v.x, v.y, v.z]),
                    acceptance: p.acceptance,
                    agreeing_cells: p.agreeing_cells as u64,
                    revision: p.revision,
                })
                .collect(),
            pairs: s
                .pairs
                .iter()
                .map(|p| PairJson {
                    a: KeyJson::of(&p.a),
                    b: KeyJson::of(&p.b),
                    a_map_from_b_map: xyt(&p.a_map_from_b_map),
                    rivals: p.rivals.iter().take(MAX_PAIR_RIVALS).map(xyt).collect(),
                    rivals_known: p.rivals_known.map(|(a, b)| pair_of([a, b])),
                    known: pair_of([p.known.0, p.known.1]),
                    first_known: pair_of([p.first_known.0, p.first_known.1]),
                    first_agree: p.first_agree as u64,
                    proven: p.proven,
                    confidence: p.confidence,
                })
                .collect(),
        }
    }

    pub(super) fn into_state(
        self,
        own: Option<MapState>,
        mut maps: Vec<MapState>,
    ) -> Result<NodeState, StateError> {
        let robot = RobotId::new(&self.robot).map_err(|e| record_error(0, e))?;
        let swarm = SwarmId::new(&self.swarm).map_err(|e| record_error(0, e))?;
        let bound = |what: &str, n: usize, max: usize| {
            if n > max {
                Err(record_error(0, format!("{n} {what}, more than {max}")))
            } else {
                Ok(())
            }
        };
        let maps_max = MAX_RECORDS;
        bound("current maps", self.current.len(), maps_max)?;
        bound("placements", self.placed.len(), maps_max)?;
        bound("pairs", self.pairs.len(), maps_max * maps_max)?;
        let current = self
            .current
            .iter()
            .map(KeyJson::key)
            .collect::<Result<Vec<_>, _>>()?;
        for m in &mut maps {
            m.current = current.contains(&m.key);
        }
        if let Some(name) = self
            .seq
            .keys()
            .find(|name| !STREAMS.iter().any(|k| k.as_str() == name.as_str()))
        {
            return Err(record_error(0, format!("unknown stream `{name}`")));
        }
        let seq = STREAMS
            .into_iter()
            .filter_map(|k| Some((k, *self.seq.get(k.as_str())?)))
            .collect();
        let placed = self
            .placed
            .iter()
            .map(|p| {
                let sigma = p
                    .sigma
                    .map(|s| {
                        if s.iter().all(|v| v.is_finite() && *v >= 0.0) {
                            Ok(nalgebra::Vector3::new(s[0], s[1], s[2]))
                        } else {
                            Err(record_error(0, "a placement's sigma is not finite"))
                        }
                    })
                    .transpose()?;
                Ok((
                    p.map.key()?,
                    Placed {
                        my_from_map: se2_of(0, p.my_from_map)?,
                        warp: None,
                        bend: (0.0, 0.0),
                        last_bend: None,
                        bend_waits: false,
                        confidence: unit(p.confidence)?,
                        sigma,
                        acceptance: unit(p.acceptance)?,
                        agreeing_cells: cells(0, [p.agreeing_cells, 0])?.0,
                        revision: p.revision,
                    },
                ))
            })
            .collect::<Result<Vec<_>, StateError>>()?;
        let pairs = self
            .pairs
            .iter()
            .map(|p| {
                bound("rivals", p.rivals.len(), MAX_PAIR_RIVALS)?;
                Ok(PairState {
                    a: p.a.key()?,
                    b: p.b.key()?,
                    a_map_from_b_map: se2_of(0, p.a_map_from_b_map)?,
                    rivals: p
                        .rivals
                        .iter()
                        .map(|r| se2_of(0, *r))
                        .collect::<Result<_, _>>()?,
                    rivals_known: p.rivals_known.map(|k| cells(0, k)).transpose()?,
                    known: cells(0, p.known)?,
                    first_known: cells(0, p.first_known)?,
                    first_agree: cells(0, [p.first_agree, 0])?.0,
                    proven: p.proven,
                    confidence: unit(p.confidence)?,
                })
            })
            .collect::<Result<Vec<_>, StateError>>()?;
        Ok(NodeState {
            swarm,
            robot,
            epoch: self.epoch,
            own_revision: self.own_revision,
            seq,
            own,
            maps,
            placed,
            pairs,
        })
    }
}
