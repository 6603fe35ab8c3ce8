//! What "converged" means, checked on the agents' `status.json`: every running agent has every
//! other running robot alive, on its current map epoch, merged, and placed within the merge
//! tolerance of the truth; and every robot's map is held at the same revision by everyone who
//! watches it, newer than before the stage if it grew. Pure: statuses in, a verdict out.

use agent::mapfile::{LoadOptions, load_map};
use agent::status::StatusJson;
use anyhow::{Context, Result};
use engine::geometry::{Se2, se2, wrap_angle};
use engine::grid::OccupancyGrid;
use nalgebra::Point2;
use std::collections::BTreeMap;
use std::path::Path;

/// The engine's tolerance, as in the agent's own swarm tests: 3 cells (0.15 m) at the centre
/// of the peer's map, and 2 degrees.
pub const TOLERANCE_M: f64 = 0.15;
/// See [`TOLERANCE_M`].
pub const TOLERANCE_DEG: f64 = 2.0;

/// A fixture case: robot `i` maps case map `order[i]`, whose `world_from_map` is known.
#[derive(Debug, Clone)]
pub struct Truth {
    world_from_map: Vec<Se2>,
    maps: Vec<OccupancyGrid>,
}

/// Robot `i` maps case map `[2, 1, 0][i]` of `trio_freiburg`, as the agent's swarm tests do:
/// robots 0 and 1 overlap well, robot 2 overlaps robot 0, and 1 and 2 barely overlap, so
/// robot 1 places robot 2 only through robot 0's map.
pub const TRIO_ORDER: [usize; 3] = [2, 1, 0];

impl Truth {
    /// Reads `case_dir`'s `truth.json` and maps, robot `i` taking map `order[i]`.
    pub fn load(case_dir: &Path, order: &[usize]) -> Result<Self> {
        let path = case_dir.join("truth.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let json: serde_json::Value = serde_json::from_str(&text)?;
        let mut world_from_map = Vec::new();
        let mut maps = Vec::new();
        for &k in order {
            let t = json
                .get("T_world")
                .and_then(|t| t.get(k))
                .and_then(serde_json::Value::as_array)
                .with_context(|| format!("{}: no T_world[{k}]", path.display()))?;
            let n = |j: usize| {
                t.get(j)
                    .and_then(serde_json::Value::as_f64)
                    .with_context(|| format!("{}: T_world[{k}][{j}]", path.display()))
            };
            world_from_map.push(se2(n(0)?, n(1)?, n(2)?));
            let map = case_dir.join(format!("map_{k}.yaml"));
            maps.push(
                load_map(&map, &LoadOptions::default())
                    .with_context(|| format!("reading {}", map.display()))?
                    .grid,
            );
        }
        Ok(Self {
            world_from_map,
            maps,
        })
    }

    /// Robots in the case.
    pub fn robots(&self) -> usize {
        self.maps.len()
    }

    /// Robot `i`'s whole map.
    pub fn map(&self, i: usize) -> Option<&OccupancyGrid> {
        self.maps.get(i)
    }

    /// The true `me_map_from_peer_map`.
    pub fn truth(&self, me: usize, peer: usize) -> Option<Se2> {
        Some(self.world_from_map.get(me)?.inverse() * self.world_from_map.get(peer)?)
    }

    /// How far `estimate` (`me_map_from_peer_map`) is from the truth at the centre of the
    /// peer's map: metres and degrees.
    pub fn error(&self, me: usize, peer: usize, estimate: &Se2) -> Option<(f64, f64)> {
        let truth = self.truth(me, peer)?;
        let g = self.maps.get(peer)?.geometry();
        let centre: Point2<f64> =
            g.cell_centre_m(i64::from(g.width() / 2), i64::from(g.height() / 2));
        let err = (estimate * centre - truth * centre).norm();
        let dth = wrap_angle(estimate.rotation.angle() - truth.rotation.angle())
            .abs()
            .to_degrees();
        Some((err, dth))
    }
}

/// The robot id of robot `i`.
pub fn robot_id(i: usize) -> String {
    format!("r{i}")
}

fn index_of(id: &str) -> Option<usize> {
    id.strip_prefix('r')?.parse().ok()
}

/// What a converged swarm shows.
#[derive(Debug, Clone, Default)]
pub struct Expect {
    /// The robots running, each with its current map epoch.
    pub epochs: BTreeMap<usize, u64>,
    /// A robot whose map grew must be held at a revision above this one.
    pub newer_than: BTreeMap<usize, u64>,
}

/// A converged swarm's figures.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Agreement {
    /// The revision of each robot's map that all its watchers hold.
    pub revisions: BTreeMap<usize, u64>,
    /// The largest placement error over all agents and peers: metres, degrees.
    pub worst_m: f64,
    /// See `worst_m`.
    pub worst_deg: f64,
    /// `(me, peer)` → `me_map_from_peer_map` as `[x, y, theta]`.
    pub transforms: BTreeMap<(usize, usize), [f64; 3]>,
}

/// Whether `statuses` (each running robot's, by index) show a converged swarm; if not, what
/// is missing, one line each.
pub fn verdict(
    statuses: &BTreeMap<usize, StatusJson>,
    expect: &Expect,
    truth: &Truth,
) -> Result<Agreement, Vec<String>> {
    let mut missing = Vec::new();
    let mut agreement = Agreement::default();
    let mut held: BTreeMap<usize, Vec<u64>> = BTreeMap::new();
    for (&me, &epoch) in &expect.epochs {
        let Some(status) = statuses.get(&me) else {
            missing.push(format!("r{me}: no status"));
            continue;
        };
        if status.map_epoch != epoch {
            missing.push(format!(
                "r{me}: status of epoch {}, not {epoch}",
                status.map_epoch
            ));
            continue;
        }
        for (&peer, &peer_epoch) in expect.epochs.iter().filter(|(p, _)| **p != me) {
            let Some(p) = status.peers.iter().find(|p| index_of(&p.id) == Some(peer)) else {
                missing.push(format!("r{me}: has not heard of r{peer}"));
                continue;
            };
            if !p.alive {
                missing.push(format!("r{me}: r{peer} not alive"));
            }
            if p.map_epoch != Some(peer_epoch) {
                missing.push(format!(
                    "r{me}: r{peer} at epoch {:?}, not {peer_epoch}",
                    p.map_epoch
                ));
                continue;
            }
            let Some(t) = p.transform.filter(|_| p.merged) else {
                missing.push(format!("r{me}: r{peer} not merged"));
                continue;
            };
            let estimate = se2(t.x, t.y, t.theta);
            let Some((m, deg)) = truth.error(me, peer, &estimate) else {
                missing.push(format!("r{peer}: no truth"));
                continue;
            };
            if m >= TOLERANCE_M || deg >= TOLERANCE_DEG {
                missing.push(format!(
                    "r{me}: r{peer} placed {m:.3} m, {deg:.2} deg from the truth"
                ));
            }
            agreement.worst_m = agreement.worst_m.max(m);
            agreement.worst_deg = agreement.worst_deg.max(deg);
            agreement.transforms.insert((me, peer), [t.x, t.y, t.theta]);
            match p.grid_revision {
                Some(rev) => held.entry(peer).or_default().push(rev),
                None => missing.push(format!("r{me}: no revision of r{peer}")),
            }
        }
    }
    for (peer, revs) in held {
        let (lo, hi) = (
            revs.iter().copied().min().unwrap_or(0),
            revs.iter().copied().max().unwrap_or(0),
        );
        if lo != hi {
            missing.push(format!("r{peer}'s map held at revisions {revs:?}"));
        } else if expect.newer_than.get(&peer).is_some_and(|&old| lo <= old) {
            missing.push(format!("r{peer}'s new map not arrived (revision {lo})"));
        } else {
            agreement.revisions.insert(peer, lo);
        }
    }
    if missing.is_empty() {
        Ok(agreement)
    } else {
        Err(missing)
    }
}

/// What a fault-free merge of the whole maps gives in robot `me`'s frame, at the truth: the
/// reference for its final merged map's known cells.
pub fn reference_known_cells(truth: &Truth, me: usize) -> Result<usize> {
    let mut inputs = Vec::new();
    for peer in std::iter::once(me).chain((0..truth.robots()).filter(|&p| p != me)) {
        inputs.push(engine::compose::ComposeInput {
            grid: truth.map(peer).context("no such robot")?,
            merged_from_map: truth.truth(me, peer).context("no truth")?,
            warp: None,
        });
    }
    let merged = engine::compose::compose(&inputs, &engine::compose::ComposeOptions::default())?;
    Ok(merged.known_cells())
}

#[cfg(test)]
mod tests {
    use super::*;
    use agent::status::{MergeJson, PeerJson, XyTheta};
    use std::path::PathBuf;

    fn truth() -> Truth {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/cases/trio_freiburg");
        Truth::load(&dir, &TRIO_ORDER).unwrap()
    }

    fn peer(truth: &Truth, me: usize, p: usize, rev: u64) -> PeerJson {
        let t = truth.truth(me, p).unwrap();
        PeerJson {
            id: robot_id(p),
            alive: true,
            last_seen_s_ago: Some(0.1),
            map_epoch: Some(100 + p as u64),
            grid_revision: Some(rev),
            merged: true,
            transform: Some(XyTheta::from(&t)),
            bend_m: Some(0.0),
            bend_deg: Some(0.0),
            pose: None,
            pose_sigma_m: None,
            pose_sigma_rad: None,
            confidence: 0.9,
            older_maps: 0,
            goal: None,
        }
    }

    fn statuses(truth: &Truth) -> BTreeMap<usize, StatusJson> {
        (0..3)
            .map(|me| {
                (
                    me,
                    StatusJson {
                        robot_id: robot_id(me),
                        swarm: "s".to_owned(),
                        map_epoch: 100 + me as u64,
                        pose: None,
                        map: None,
                        merge: MergeJson {
                            estimates: 1,
                            last_estimate_ms: 1.0,
                            compositions: 1,
                            last_compose_ms: 1.0,
                            received: 1,
                            rejected: 0,
                            refused: Default::default(),
                        },
                        peers: (0..3)
                            .filter(|&p| p != me)
                            .map(|p| peer(truth, me, p, 5))
                            .collect(),
                    },
                )
            })
            .collect()
    }

    fn expect() -> Expect {
        Expect {
            epochs: (0..3).map(|i| (i, 100 + i as u64)).collect(),
            newer_than: BTreeMap::new(),
        }
    }

    #[test]
    fn a_swarm_at_the_truth_has_converged() {
        let truth = truth();
        let a = verdict(&statuses(&truth), &expect(), &truth).unwrap();
        assert!(a.worst_m < 1e-9 && a.worst_deg < 1e-9);
        assert_eq!(a.revisions.values().copied().collect::<Vec<_>>(), [5, 5, 5]);
        assert_eq!(a.transforms.len(), 6);
    }

    #[test]
    fn an_off_placement_a_dead_peer_an_old_epoch_or_revision_is_not_convergence() {
        let truth = truth();
        let mut s = statuses(&truth);
        let p = &mut s.get_mut(&1).unwrap().peers[0];
        let t = p.transform.as_mut().unwrap();
        t.x += 0.2;
        let why = verdict(&s, &expect(), &truth).unwrap_err();
        assert!(
            why.iter().any(|w| w.contains("r1: r0 placed 0.200 m")),
            "{why:?}"
        );

        let mut s = statuses(&truth);
        s.get_mut(&2).unwrap().peers[1].alive = false;
        assert!(verdict(&s, &expect(), &truth).is_err());

        let mut e = expect();
        e.epochs.insert(0, 999);
        let why = verdict(&statuses(&truth), &e, &truth).unwrap_err();
        assert!(
            why.iter()
                .any(|w| w.contains("r0: status of epoch 100, not 999"))
        );

        let mut s = statuses(&truth);
        s.get_mut(&2).unwrap().peers[0].grid_revision = Some(6);
        let why = verdict(&s, &expect(), &truth).unwrap_err();
        assert!(
            why.iter().any(|w| w.contains("r0's map held at revisions")),
            "{why:?}"
        );

        let mut e = expect();
        e.newer_than.insert(1, 5);
        let why = verdict(&statuses(&truth), &e, &truth).unwrap_err();
        assert!(
            why.iter().any(|w| w.contains("r1's new map not arrived")),
            "{why:?}"
        );
    }

    #[test]
    fn the_reference_merge_holds_more_than_any_one_map() {
        let truth = truth();
        for me in 0..3 {
            let known = reference_known_cells(&truth, me).unwrap();
            for p in 0..3 {
                assert!(known > truth.map(p).unwrap().known_cells());
            }
        }
    }
}
