//! What a run leaves behind: `report.json`, each agent's merged map (map_server PGM + YAML and
//! a PNG with the robots it knows of), a picture of the world with the true trajectories, and
//! charts of coverage and transform error over time.

use crate::mapping::LoopStats;
use crate::metrics;
use crate::picture;
use crate::plot::{self, Chart, Series};
use crate::scenario::{MeshKind, Scenario, StartMode};
use crate::swarm::{Outcome, robot_id};
use crate::world::World;
use agent::mapfile::{SaveOptions, save_map};
use engine::geometry::Se2;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Writing the outputs failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReportError {
    /// A file could not be written.
    #[error("writing `{path}`: {message}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> ReportError {
    ReportError::Write {
        path: path.to_owned(),
        message: e.to_string(),
    }
}

/// `report.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// What ran.
    pub scenario: ScenarioJson,
    /// The world.
    pub world: WorldJson,
    /// Simulated seconds run (less than asked when a coverage target stopped the run).
    pub sim_seconds: f64,
    /// Wall-clock seconds taken.
    pub wall_seconds: f64,
    /// Simulated seconds per wall-clock second.
    pub real_time_factor: f64,
    /// Steps per simulated second: the rate of every agent's merge loop.
    pub loop_hz: f64,
    /// The smallest share (0..=1) of the world's reachable free space that an agent's merged
    /// map covers at the end: every agent knows at least this much.
    pub coverage_final: f64,
    /// The share covered by all robots' own maps together, each in its true place.
    pub team_coverage_final: f64,
    /// Pairs (agent, peer) that at some sample placed the peer's map wrongly (beyond
    /// `tolerance.false_m` or `tolerance.false_deg`), over all agents.
    pub false_merges: usize,
    /// Pairs (agent, peer) placed correctly at the end, and how many pairs there are.
    pub pairs_merged: (usize, usize),
    /// The same for the pairs whose robots' own maps overlap, each in its true place, by at
    /// least [`OVERLAP_M2`] and [`OVERLAP_SHARE`] of the smaller: pairs that should merge.
    pub pairs_overlapping: (usize, usize),
    /// Pairs that at some sample placed the peer wrongly where the two robots' maps overlap,
    /// each read through its drift (`metrics::overlap_error` beyond `tolerance.false_m` or
    /// `tolerance.false_deg`): a wrong match, not a map that bends.
    #[serde(default)]
    pub false_merges_overlap: usize,
    /// Of the pairs that should merge (as `pairs_overlapping`), those placed within
    /// `tolerance.correct_m` and `correct_deg` at the end by the overlap measure.
    #[serde(default)]
    pub pairs_overlapping_by_overlap: (usize, usize),
    /// First sampled times at which coverage thresholds were reached, seconds.
    pub time_to_coverage_s: TimesJson,
    /// How placements were judged.
    pub tolerance: ToleranceJson,
    /// Per agent.
    pub agents: Vec<AgentJson>,
    /// The sampled metrics over time.
    pub series: SeriesJson,
}

/// Metrics over time, one entry per sample.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeriesJson {
    /// Simulated time of each sample, seconds.
    pub t_s: Vec<f64>,
    /// Per sample, per agent: coverage by its merged map.
    pub merged_coverage: Vec<Vec<f64>>,
    /// Per sample: coverage by all robots' maps together.
    pub team_coverage: Vec<f64>,
    /// Per sample, per robot: its own pose error, metres.
    pub pose_error_m: Vec<Vec<f64>>,
}

/// The scenario, as run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScenarioJson {
    /// Robots.
    pub robots: usize,
    /// The world's name (`office`, `room`, or a map file).
    pub world: String,
    /// Simulated seconds asked for.
    pub seconds: f64,
    /// Seed.
    pub seed: u64,
    /// `memory` or `zenoh`.
    pub mesh: String,
    /// `together` or `scattered`.
    pub start: String,
    /// Scan matching on.
    pub scan_matching: bool,
    /// The robots' mapping closed loops.
    #[serde(default)]
    pub loop_closure: bool,
    /// The agents bent peers' maps.
    #[serde(default)]
    pub bend: bool,
}

/// The world.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldJson {
    /// Width, metres.
    pub width_m: f64,
    /// Height, metres.
    pub height_m: f64,
    /// Metres per cell.
    pub resolution_m: f64,
    /// Reachable free area, square metres.
    pub free_area_m2: f64,
}

/// Times to coverage thresholds (`null`: not reached).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TimesJson {
    /// The team's maps together cover 90%.
    pub team_90: Option<f64>,
    /// The team's maps together cover 95%.
    pub team_95: Option<f64>,
    /// Some agent's merged map covers 90%.
    pub merged_90: Option<f64>,
    /// Some agent's merged map covers 95%.
    pub merged_95: Option<f64>,
}

/// The placement tolerance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ToleranceJson {
    /// Correct within this translation error, metres.
    pub correct_m: f64,
    /// Correct within this rotation error, degrees.
    pub correct_deg: f64,
    /// False beyond this translation error, metres.
    pub false_m: f64,
    /// False beyond this rotation error, degrees.
    pub false_deg: f64,
}

/// One agent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentJson {
    /// Robot id.
    pub id: String,
    /// Share of the free space its merged map covers at the end.
    pub coverage_final: f64,
    /// Share its own robot's map covers.
    pub local_coverage_final: f64,
    /// Occupied/free agreement of its merged map with the world (0..=1).
    pub map_accuracy: f64,
    /// Share of its merged map's occupied cells that lie on a wall.
    pub occupied_accuracy: f64,
    /// Share of its merged map's walls within a cell of a wall of the world, each 10 m window
    /// fitted to the world on its own (`metrics::local_walls`): sharp walls, whatever the bend.
    #[serde(default)]
    pub local_wall_accuracy: f64,
    /// Share of its merged map's walls that double a wall of the world (2-6 cells beside it).
    #[serde(default)]
    pub doubled_wall_share: f64,
    /// The same two for its robot's own map.
    #[serde(default)]
    pub own_local_wall_accuracy: f64,
    /// See `own_local_wall_accuracy`.
    #[serde(default)]
    pub own_doubled_wall_share: f64,
    /// Bytes it published per simulated second.
    pub bytes_sent_per_s: f64,
    /// Compositions of its merged map per simulated second (it recomposes only on change).
    pub compose_hz: f64,
    /// Estimates (merge-engine runs) it made.
    pub estimates: u64,
    /// Its robot drove this far.
    pub distance_m: f64,
    /// Its robot's own pose estimate against the truth at the end: metres.
    pub pose_error_m: f64,
    /// The same: degrees.
    pub pose_error_deg: f64,
    /// Its explorer found nothing left to explore.
    pub explored: bool,
    /// What its robot's loop closure did (`None` when off).
    #[serde(default)]
    pub loops: Option<LoopStats>,
    /// Its view of each peer.
    pub peers: Vec<PeerJson>,
}

/// One agent's view of one peer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PeerJson {
    /// The peer's robot id.
    pub id: String,
    /// Placed at the end.
    pub merged: bool,
    /// Translation error of the final placement (where it puts the peer's start), metres.
    pub transform_error_m: Option<f64>,
    /// Rotation error of the final placement, degrees.
    pub rotation_error_deg: Option<f64>,
    /// Simulated time of the first correct placement, seconds.
    pub first_merge_s: Option<f64>,
    /// Whether a wrong placement was ever held.
    pub false_merge: bool,
    /// Simulated time of the first wrong placement, seconds.
    pub first_false_s: Option<f64>,
    /// The largest translation error sampled while placed, metres.
    pub worst_error_m: Option<f64>,
    /// Area the two robots' own maps both know at the end, each in its true place, m².
    pub overlap_m2: f64,
    /// That as a share of the smaller map's known area.
    pub overlap_share: f64,
    /// Mean error of the final placement where the two maps overlap, each read through its
    /// drift, metres (`metrics::overlap_error`).
    #[serde(default)]
    pub overlap_error_m: Option<f64>,
    /// The same, degrees.
    #[serde(default)]
    pub overlap_error_deg: Option<f64>,
    /// The largest overlap error sampled while placed, metres.
    #[serde(default)]
    pub worst_overlap_error_m: Option<f64>,
    /// Whether a placement wrong by the overlap measure was ever held.
    #[serde(default)]
    pub false_merge_overlap: bool,
    /// Simulated time of the first placement wrong by the overlap measure, seconds.
    #[serde(default)]
    pub first_false_overlap_s: Option<f64>,
}

/// Two robots' maps overlap enough to be merged when they both know at least this area...
pub const OVERLAP_M2: f64 = 12.0;
/// ...and this share of the smaller map (the merge engine's own floors are 12 m² and 0.08; a
/// true placement of maps that must merge shares 0.15 or more).
pub const OVERLAP_SHARE: f64 = 0.15;

/// Summarises a run.
pub fn report(world: &World, world_name: &str, scenario: &Scenario, outcome: &Outcome) -> Report {
    let stride = 1;
    let last = outcome.samples.last();
    let sim_s = outcome.sim_s.max(f64::MIN_POSITIVE);
    let tol = &outcome.tolerance;
    let mut pairs_merged = (0, 0);
    let mut pairs_overlapping = (0, 0);
    let mut pairs_overlapping_by_overlap = (0, 0);
    // What each pair of robots' own maps both know, by robot index (either order).
    let overlaps: BTreeMap<(usize, usize), (f64, f64)> = (0..outcome.agents.len())
        .flat_map(|i| (i + 1..outcome.agents.len()).map(move |j| (i, j)))
        .filter_map(|(i, j)| {
            let (a, b) = (&outcome.agents[i], &outcome.agents[j]);
            let (la, lb) = (a.local.as_deref()?, b.local.as_deref()?);
            let overlap = metrics::known_overlap(la, &a.world_from_map, lb, &b.world_from_map, 2);
            Some(((i, j), overlap))
        })
        .collect();
    let overlap_of = |i: usize, j: usize| {
        overlaps
            .get(&(i.min(j), i.max(j)))
            .copied()
            .unwrap_or((0.0, 0.0))
    };
    let walls = metrics::WallDistance::new(world);
    let agents: Vec<AgentJson> = outcome
        .agents
        .iter()
        .enumerate()
        .map(|(k, a)| {
            let drift = metrics::Drift::new(&a.world_from_map, &a.path);
            let local_walls = |g: Option<&engine::OccupancyGrid>| {
                g.map(|g| metrics::local_walls(g, &drift, &walls))
                    .unwrap_or_default()
            };
            let (merged_walls, own_walls) = (
                local_walls(a.merged.as_deref()),
                local_walls(a.local.as_deref()),
            );
            let acc = a
                .merged
                .as_deref()
                .map(|g| metrics::accuracy(world, g, &a.world_from_map, stride))
                .unwrap_or_default();
            let peers = a
                .pairs
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != k)
                .map(|(j, p)| {
                    let err = p.last_error;
                    let right =
                        err.is_some_and(|(m, d)| m <= tol.correct_m && d <= tol.correct_deg);
                    pairs_merged.1 += 1;
                    pairs_merged.0 += usize::from(right);
                    let (overlap_m2, overlap_share) = overlap_of(k, j);
                    let by_overlap = p.last_overlap_error;
                    if overlap_m2 >= OVERLAP_M2 && overlap_share >= OVERLAP_SHARE {
                        pairs_overlapping.1 += 1;
                        pairs_overlapping.0 += usize::from(right);
                        pairs_overlapping_by_overlap.1 += 1;
                        pairs_overlapping_by_overlap.0 += usize::from(
                            by_overlap
                                .is_some_and(|(m, d)| m <= tol.correct_m && d <= tol.correct_deg),
                        );
                    }
                    PeerJson {
                        id: outcome.agents[j].robot.to_string(),
                        merged: err.is_some(),
                        transform_error_m: err.map(|e| e.0),
                        rotation_error_deg: err.map(|e| e.1),
                        first_merge_s: p.first_merge_s,
                        false_merge: p.ever_false(),
                        first_false_s: p.first_false_s,
                        worst_error_m: p
                            .samples
                            .iter()
                            .filter_map(|(_, e)| e.map(|e| e.0))
                            .reduce(f64::max),
                        overlap_m2,
                        overlap_share,
                        overlap_error_m: by_overlap.map(|e| e.0),
                        overlap_error_deg: by_overlap.map(|e| e.1),
                        worst_overlap_error_m: p.worst_overlap_error.map(|e| e.0),
                        false_merge_overlap: p.ever_false_overlap(),
                        first_false_overlap_s: p.first_false_overlap_s,
                    }
                })
                .collect();
            AgentJson {
                id: a.robot.to_string(),
                coverage_final: last.map_or(0.0, |s| s.merged_coverage[k]),
                local_coverage_final: last.map_or(0.0, |s| s.local_coverage[k]),
                map_accuracy: acc.agreement(),
                occupied_accuracy: acc.occupied_agreement(),
                local_wall_accuracy: merged_walls.accuracy(),
                doubled_wall_share: merged_walls.doubled_share(),
                own_local_wall_accuracy: own_walls.accuracy(),
                own_doubled_wall_share: own_walls.doubled_share(),
                bytes_sent_per_s: a.bytes_sent as f64 / sim_s,
                compose_hz: a.stats.compositions as f64 / sim_s,
                estimates: a.stats.estimates,
                distance_m: a.distance_m,
                pose_error_m: a.pose_error.0,
                pose_error_deg: a.pose_error.1,
                explored: a.explored,
                loops: a.loops,
                peers,
            }
        })
        .collect();
    let geo = world.geometry();
    Report {
        scenario: ScenarioJson {
            robots: scenario.robots,
            world: world_name.to_owned(),
            seconds: scenario.seconds,
            seed: scenario.seed,
            mesh: match scenario.mesh {
                MeshKind::Memory(_) => "memory".into(),
                MeshKind::Zenoh => "zenoh".into(),
            },
            start: match scenario.start {
                StartMode::Together => "together".into(),
                StartMode::Scattered => "scattered".into(),
            },
            scan_matching: scenario.scan_matching,
            loop_closure: scenario.loop_closure,
            bend: scenario.bend,
        },
        world: WorldJson {
            width_m: f64::from(geo.width()) * geo.res_m_per_cell(),
            height_m: f64::from(geo.height()) * geo.res_m_per_cell(),
            resolution_m: geo.res_m_per_cell(),
            free_area_m2: world.reachable_area_m2(),
        },
        sim_seconds: outcome.sim_s,
        wall_seconds: outcome.wall_s,
        real_time_factor: outcome.real_time_factor(),
        loop_hz: outcome.steps as f64 / sim_s,
        coverage_final: last.map_or(0.0, |s| {
            s.merged_coverage.iter().copied().fold(1.0, f64::min)
        }),
        team_coverage_final: last.map_or(0.0, |s| s.team_coverage),
        false_merges: outcome.false_merges(),
        pairs_merged,
        pairs_overlapping,
        false_merges_overlap: outcome.false_merges_overlap(),
        pairs_overlapping_by_overlap,
        time_to_coverage_s: TimesJson {
            team_90: outcome.team_time_to(0.90),
            team_95: outcome.team_time_to(0.95),
            merged_90: outcome.merged_time_to(0.90),
            merged_95: outcome.merged_time_to(0.95),
        },
        tolerance: ToleranceJson {
            correct_m: tol.correct_m,
            correct_deg: tol.correct_deg,
            false_m: tol.false_m,
            false_deg: tol.false_deg,
        },
        agents,
        series: SeriesJson {
            t_s: outcome.samples.iter().map(|s| s.t_s).collect(),
            merged_coverage: outcome
                .samples
                .iter()
                .map(|s| s.merged_coverage.clone())
                .collect(),
            team_coverage: outcome.samples.iter().map(|s| s.team_coverage).collect(),
            pose_error_m: outcome
                .samples
                .iter()
                .map(|s| s.pose_error_m.clone())
                .collect(),
        },
    }
}

/// Writes the report, every agent's merged map and its robot's own map (`own_<id>`, raw mode),
/// and every picture and chart into `dir` (created if needed); returns the report.
pub fn write_outputs(
    dir: &Path,
    world: &World,
    world_name: &str,
    scenario: &Scenario,
    outcome: &Outcome,
) -> Result<Report, ReportError> {
    std::fs::create_dir_all(dir).map_err(|e| write_err(dir, e))?;
    let report = report(world, world_name, scenario, outcome);
    let json = serde_json::to_vec_pretty(&report).map_err(|e| write_err(dir, e))?;
    agent::fsutil::atomic_write(&dir.join("report.json"), &json)
        .map_err(|e| write_err(&dir.join("report.json"), e))?;
    for a in &outcome.agents {
        let Some(grid) = a.merged.as_deref() else {
            continue;
        };
        let yaml = dir.join(format!("merged_{}.yaml", a.robot));
        save_map(grid, &yaml, &SaveOptions::default()).map_err(|e| write_err(&yaml, e))?;
        let png = dir.join(format!("merged_{}.png", a.robot));
        picture::map_with_robots(grid, &a.believed_positions)
            .save(&png)
            .map_err(|e| write_err(&png, e))?;
        // The robot's own map, losslessly, for `swarm-agent merge` of the robots' maps.
        if let Some(own) = a.local.as_deref() {
            let yaml = dir.join(format!("own_{}.yaml", a.robot));
            let raw = SaveOptions {
                mode: agent::mapfile::MapMode::Raw,
            };
            save_map(own, &yaml, &raw).map_err(|e| write_err(&yaml, e))?;
        }
    }
    let trajectories: Vec<_> = outcome
        .agents
        .iter()
        .map(|a| a.trajectory.clone())
        .collect();
    let world_png = dir.join("world.png");
    picture::world_with_trajectories(world, &trajectories)
        .save(&world_png)
        .map_err(|e| write_err(&world_png, e))?;
    charts(dir, outcome)?;
    write_evidence(dir, outcome)?;
    Ok(report)
}

/// Each pair's first false merge as a folder a developer can feed to `swarm-agent merge`:
/// the two maps as the agent's estimate aligned them, saved losslessly (map_server raw mode:
/// the grey level is the cell value, so the mapper's weakly seen cells stay what they were),
/// the links its peers had published then, and what was estimated against the truth. When a
/// peer's link joined the two maps, the rerun takes it as a known pose, a prior that gets the
/// verdict a link gets.
fn write_evidence(dir: &Path, outcome: &Outcome) -> Result<(), ReportError> {
    let lossless = SaveOptions {
        mode: agent::mapfile::MapMode::Raw,
    };
    for e in &outcome.false_merge_evidence {
        let (agent, peer) = (robot_id(e.agent), robot_id(e.peer));
        let sub = dir
            .join("false_merges")
            .join(format!("{agent}_{peer}_t{:.1}", e.t_s));
        std::fs::create_dir_all(&sub).map_err(|err| write_err(&sub, err))?;
        for (name, grid) in [("agent", &e.agent_map), ("peer", &e.peer_map)] {
            let yaml = sub.join(format!("{name}.yaml"));
            save_map(grid, &yaml, &lossless).map_err(|err| write_err(&yaml, err))?;
        }
        let pose = |t: &Se2| {
            serde_json::json!({
                "x": t.translation.x,
                "y": t.translation.y,
                "theta": t.rotation.angle(),
            })
        };
        // A link between the two maps, as agent_map_from_peer_map.
        let hint = e.heard_links.iter().find_map(|(from, to, t)| {
            if *from == agent && *to == peer {
                Some(*t)
            } else if *from == peer && *to == agent {
                Some(t.inverse())
            } else {
                None
            }
        });
        let rerun = match hint {
            Some(t) => format!(
                "swarm-agent merge -v --report r.json --known-pose 1={:.6},{:.6},{:.6} agent.yaml peer.yaml",
                t.translation.x,
                t.translation.y,
                t.rotation.angle()
            ),
            None => "swarm-agent merge -v --report r.json agent.yaml peer.yaml".to_owned(),
        };
        let links: Vec<serde_json::Value> = e
            .heard_links
            .iter()
            .map(|(from, to, t)| {
                serde_json::json!({
                    "sender": from.to_string(),
                    "peer": to.to_string(),
                    "sender_map_from_peer_map": pose(t),
                })
            })
            .collect();
        let (error_m, error_deg) = metrics::transform_error(&e.estimate, &e.truth);
        let info = serde_json::json!({
            "t_s": e.t_s,
            "agent": agent.to_string(),
            "peer": peer.to_string(),
            "estimate": pose(&e.estimate),
            "truth": pose(&e.truth),
            "error_m": error_m,
            "error_deg": error_deg,
            "heard_links": links,
            "hint_between_them": hint.as_ref().map(pose),
            "rerun": rerun,
        });
        let path = sub.join("evidence.json");
        let json = serde_json::to_vec_pretty(&info).map_err(|err| write_err(&path, err))?;
        agent::fsutil::atomic_write(&path, &json).map_err(|err| write_err(&path, err))?;
    }
    Ok(())
}

fn charts(dir: &Path, outcome: &Outcome) -> Result<(), ReportError> {
    let size = (900, 500);
    let mut coverage: Vec<Series> = outcome
        .agents
        .iter()
        .enumerate()
        .map(|(k, a)| Series {
            name: format!("{} merged", a.robot),
            points: outcome
                .samples
                .iter()
                .map(|s| (s.t_s, s.merged_coverage[k]))
                .collect(),
        })
        .collect();
    coverage.push(Series {
        name: "team (truth)".into(),
        points: outcome
            .samples
            .iter()
            .map(|s| (s.t_s, s.team_coverage))
            .collect(),
    });
    let path = dir.join("coverage.png");
    plot::line_chart(
        &path,
        &Chart {
            title: "Coverage of the free space",
            x_label: "simulated time (s)",
            y_label: "share covered",
            y_range: Some((0.0, 1.0)),
            log_y: false,
        },
        &coverage,
        size,
    )
    .map_err(|e| write_err(&path, e))?;
    let pose: Vec<Series> = outcome
        .agents
        .iter()
        .enumerate()
        .map(|(k, a)| Series {
            name: a.robot.to_string(),
            points: outcome
                .samples
                .iter()
                .map(|s| (s.t_s, s.pose_error_m[k]))
                .collect(),
        })
        .collect();
    let path = dir.join("pose_error.png");
    plot::line_chart(
        &path,
        &Chart {
            title: "Each robot's own pose error (odometry + scan matching)",
            x_label: "simulated time (s)",
            y_label: "error (m)",
            y_range: None,
            log_y: false,
        },
        &pose,
        size,
    )
    .map_err(|e| write_err(&path, e))?;
    // Per agent, the worst error over the peers it has placed at each sample.
    let worst = |pick: fn((f64, f64)) -> f64| -> Vec<Series> {
        outcome
            .agents
            .iter()
            .map(|a| {
                let samples = a.pairs.iter().map(|p| p.samples.len()).max().unwrap_or(0);
                let points = (0..samples)
                    .filter_map(|i| {
                        let mut t = None;
                        let mut worst: Option<f64> = None;
                        for p in &a.pairs {
                            if let Some((ts, e)) = p.samples.get(i) {
                                t = Some(*ts);
                                if let Some(e) = e {
                                    worst = Some(worst.map_or(pick(*e), |w| w.max(pick(*e))));
                                }
                            }
                        }
                        Some((t?, worst?))
                    })
                    .collect();
                Series {
                    name: a.robot.to_string(),
                    points,
                }
            })
            .collect()
    };
    for (file, title, label, pick) in [
        (
            "transform_error.png",
            "Worst transform error over placed peers",
            "translation error (m)",
            (|e: (f64, f64)| e.0) as fn((f64, f64)) -> f64,
        ),
        (
            "rotation_error.png",
            "Worst rotation error over placed peers",
            "rotation error (deg)",
            |e: (f64, f64)| e.1,
        ),
    ] {
        let path = dir.join(file);
        plot::line_chart(
            &path,
            &Chart {
                title,
                x_label: "simulated time (s)",
                y_label: label,
                y_range: None,
                log_y: true,
            },
            &worst(pick),
            size,
        )
        .map_err(|e| write_err(&path, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::metrics::Tolerance;
    use crate::swarm::{FalseMergeEvidence, Profile};
    use agent::mapfile::{LoadOptions, load_map};
    use engine::align::PreparedMap;
    use engine::geometry::se2;
    use engine::grid::OccupancyGrid;
    use engine::merge::{MergeOptions, Priors, estimate};
    use std::sync::Arc;

    fn fixture(name: &str) -> OccupancyGrid {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fixtures/cases/pair_freiburg")
            .join(name);
        load_map(&path, &LoadOptions::default()).unwrap().grid
    }

    /// A mapper's map: every fifth free cell only weakly seen (26-64, which trinary files
    /// turn into unknown).
    fn weakly_seen(grid: &OccupancyGrid) -> OccupancyGrid {
        let cells = grid
            .cells()
            .iter()
            .enumerate()
            .map(|(k, &v)| {
                if v == 0 && k % 5 == 0 {
                    26 + (k % 39) as i8
                } else {
                    v
                }
            })
            .collect();
        OccupancyGrid::new(*grid.geometry(), cells).unwrap()
    }

    fn placements(a: &OccupancyGrid, b: &OccupancyGrid, known: Option<Se2>) -> Vec<Option<Se2>> {
        let opts = MergeOptions::default();
        let maps = [
            PreparedMap::new(a.clone(), &opts.align).unwrap(),
            PreparedMap::new(b.clone(), &opts.align).unwrap(),
        ];
        let refs: Vec<&PreparedMap> = maps.iter().collect();
        let known = [None, known];
        let priors = Priors {
            known: &known,
            ..Priors::default()
        };
        let e = estimate(&refs, &priors, &opts).unwrap();
        e.placements.iter().map(|p| p.map0_from_map).collect()
    }

    #[test]
    fn false_merge_evidence_keeps_the_maps_exactly_and_reruns_to_the_same_verdict() {
        let (agent_map, peer_map) = (
            weakly_seen(&fixture("map_0.yaml")),
            weakly_seen(&fixture("map_1.yaml")),
        );
        let hint = se2(0.3, -0.2, 0.05);
        let evidence = FalseMergeEvidence {
            t_s: 12.5,
            agent: 0,
            peer: 1,
            estimate: hint,
            truth: Se2::identity(),
            agent_map: Arc::new(agent_map.clone()),
            peer_map: Arc::new(peer_map.clone()),
            heard_links: vec![(robot_id(1), robot_id(0), hint.inverse())],
        };
        let outcome = Outcome {
            sim_s: 0.0,
            wall_s: 0.0,
            steps: 0,
            samples: Vec::new(),
            agents: Vec::new(),
            tolerance: Tolerance::default(),
            profile: Profile::default(),
            false_merge_evidence: vec![evidence],
        };
        let dir = tempfile::tempdir().unwrap();
        write_evidence(dir.path(), &outcome).unwrap();
        let sub = dir.path().join("false_merges/r0_r1_t12.5");
        let load = |name: &str| {
            load_map(&sub.join(name), &LoadOptions::default())
                .unwrap()
                .grid
        };
        let (agent_back, peer_back) = (load("agent.yaml"), load("peer.yaml"));
        // Cell for cell, the weakly seen ones included.
        assert_eq!(agent_back, agent_map);
        assert_eq!(peer_back, peer_map);
        // The peer's link between the two is the rerun's known pose, agent_map_from_peer_map.
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(sub.join("evidence.json")).unwrap()).unwrap();
        let rerun = info["rerun"].as_str().unwrap();
        assert!(
            rerun.contains("--known-pose 1=0.300000,-0.200000,0.050000"),
            "{rerun}"
        );
        assert_eq!(info["heard_links"].as_array().map(Vec::len), Some(1));
        // And the merge of the saved files gives the verdict the maps themselves give.
        assert_eq!(
            placements(&agent_back, &peer_back, Some(hint)),
            placements(&agent_map, &peer_map, Some(hint))
        );
    }
}
