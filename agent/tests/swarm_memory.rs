//! Several nodes on the in-memory mesh, stepped by hand in simulated time: late joiners,
//! lost deltas, partitions, departures, links reuse. Real maps (`fixtures/cases/trio_freiburg`,
//! three submaps of one building with known poses), real merge engine, no threads.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use agent::clock::{Clock, ManualClock};
use agent::mesh::Mesh;
use agent::mesh::memory::{Faults, MemoryEndpoint, MemoryMesh};
use agent::node::guard::Refusal;
use agent::node::peers::MapKey;
use agent::node::{Node, NodeConfig, Now, Timing};
use engine::geometry::{Se2, se2};
use engine::grid::{GridGeometry, OccupancyGrid, UNKNOWN};
use engine::merge::MergeOptions;
use nalgebra::Translation2;
use protocol::{RobotId, SwarmId};
use std::sync::Arc;
use std::time::Duration;
use support::map_of_robot;

const STEP: Duration = Duration::from_millis(50);

/// The part of `grid` left of `share` of its width known, the rest unknown: a map still being
/// explored.
fn partial(grid: &OccupancyGrid, share: f64) -> OccupancyGrid {
    let mut g = grid.clone();
    let cut = (f64::from(g.width()) * share) as u32;
    for row in 0..g.height() {
        for col in cut..g.width() {
            g.set(col, row, UNKNOWN);
        }
    }
    g
}

struct Agent {
    node: Node,
    endpoint: Option<MemoryEndpoint>,
    /// Estimates still to lose, as a worker whose job panicked would.
    lose_estimates: usize,
}

struct Swarm {
    clock: Arc<ManualClock>,
    hub: MemoryMesh,
    swarm: SwarmId,
    agents: Vec<Agent>,
}

fn robot(i: usize) -> RobotId {
    RobotId::new(&format!("r{i}")).unwrap()
}

impl Swarm {
    fn new(faults: Faults) -> Self {
        let clock = ManualClock::new(1_700_000_000_000_000_000);
        let hub = MemoryMesh::new(clock.clone(), faults, 42);
        Self {
            clock,
            hub,
            swarm: SwarmId::new("test").unwrap(),
            agents: Vec::new(),
        }
    }

    fn now(&self) -> Now {
        Now::of(&*self.clock)
    }

    /// Adds robot `i` with `grid`; returns its index.
    fn join(&mut self, i: usize, epoch: u64, grid: OccupancyGrid) -> usize {
        let config = NodeConfig {
            swarm: self.swarm.clone(),
            robot: robot(i),
            epoch,
            timing: Timing::default(),
            keyframe_interval: 50,
            merge: MergeOptions {
                threads: 1,
                ..MergeOptions::default()
            },
        };
        let mut node = Node::new(config);
        node.set_local_grid(grid);
        let endpoint = self.hub.join(&self.swarm, &robot(i)).unwrap();
        self.agents.push(Agent {
            node,
            endpoint: Some(endpoint),
            lose_estimates: 0,
        });
        self.agents.len() - 1
    }

    fn leave(&mut self, k: usize) {
        self.agents[k].endpoint = None;
    }

    /// One tick of every agent: events in, messages out, estimate (inline), compose.
    fn step(&mut self) {
        self.clock.advance(STEP);
        let now = self.now();
        for agent in &mut self.agents {
            let Some(endpoint) = agent.endpoint.as_mut() else {
                continue;
            };
            while let Some(event) = endpoint.try_recv() {
                agent.node.handle(event, now);
            }
            for out in agent.node.poll(now) {
                match out {
                    agent::node::Outgoing::Put { key, payload } => {
                        endpoint.put(&key, payload).unwrap()
                    }
                    agent::node::Outgoing::Request { selector } => {
                        endpoint.request(&selector).unwrap()
                    }
                }
            }
            if let Some(job) = agent.node.start_estimate(now) {
                if agent.lose_estimates > 0 {
                    agent.lose_estimates -= 1;
                    drop(job);
                    agent.node.abandon_estimate();
                } else {
                    agent.node.finish_estimate(job.run());
                }
            }
            agent.node.compose(now);
        }
    }

    fn run_for(&mut self, d: Duration) {
        let steps = d.as_millis() / STEP.as_millis();
        for _ in 0..steps {
            self.step();
        }
    }

    /// Steps until `done` holds (or fails after `limit` of simulated time).
    fn run_until(&mut self, limit: Duration, what: &str, done: impl Fn(&Swarm) -> bool) {
        let start = self.clock.now();
        while !done(self) {
            assert!(
                self.clock.now() - start < limit,
                "not within {limit:?}: {what}"
            );
            self.step();
        }
    }

    fn placement(&self, k: usize, peer: usize) -> Option<Se2> {
        let node = &self.agents[k].node;
        let epoch = node.peers().peer(&robot(peer)).and_then(|p| p.epoch)?;
        node.placement(&MapKey {
            robot: robot(peer),
            epoch,
        })
        .map(|p| p.my_from_map)
    }

    /// The grid agent `k` holds of robot `peer`'s map of `epoch`.
    fn held_grid(&self, k: usize, peer: usize, epoch: u64) -> Option<Arc<OccupancyGrid>> {
        let key = MapKey {
            robot: robot(peer),
            epoch,
        };
        self.agents[k].node.peers().map(&key)?.grid().cloned()
    }

    fn merged_all(&self, k: usize, peers: &[usize]) -> bool {
        peers.iter().all(|&p| self.placement(k, p).is_some())
    }

    /// Agent `k` places `peer`'s map where the truth says, within the engine's tolerance
    /// (0.15 m at the map's centre, 2 degrees).
    fn assert_correct(&self, k: usize, peer: usize) {
        let est = self.placement(k, peer).expect("merged");
        support::assert_close(k, peer, &est);
    }
}

#[test]
fn three_agents_merge_each_other_and_agree_with_the_truth() {
    let mut swarm = Swarm::new(Faults::default());
    for i in 0..3 {
        swarm.join(i, 100 + i as u64, map_of_robot(i));
    }
    swarm.run_until(Duration::from_secs(30), "all merged", |s| {
        s.merged_all(0, &[1, 2]) && s.merged_all(1, &[0, 2]) && s.merged_all(2, &[0, 1])
    });
    for k in 0..3 {
        for p in (0..3).filter(|&p| p != k) {
            swarm.assert_correct(k, p);
        }
        let merged = swarm.agents[k].node.merged().expect("a merged map");
        let own = map_of_robot(k).census().known_cells();
        assert!(
            merged.census().known_cells() > own,
            "merged map holds more than the own map"
        );
    }
}

#[test]
fn when_one_map_grows_the_pairs_of_the_others_are_settled_not_reverified() {
    let mut swarm = Swarm::new(Faults::default());
    swarm.join(0, 100, map_of_robot(0));
    swarm.join(1, 101, map_of_robot(1));
    swarm.join(2, 102, partial(&map_of_robot(2), 0.75));
    swarm.run_until(Duration::from_secs(30), "all merged", |s| {
        s.merged_all(0, &[1, 2])
    });
    swarm.run_for(Duration::from_secs(1));
    let before = swarm.agents[0].node.stats().estimates;
    // Robot 2 maps the rest of its part: a fifth more known cells starts an estimate in
    // which only the pairs with map 2 need work; maps 0 and 1 did not change.
    swarm.agents[2].node.set_local_grid(map_of_robot(2));
    swarm.run_until(
        Duration::from_secs(10),
        "an estimate after the growth",
        |s| s.agents[0].node.stats().estimates > before,
    );
    let stats = swarm.agents[0].node.stats();
    assert_eq!(stats.last_pairs.0, 3, "{stats:?}");
    assert_eq!(stats.last_settled_pairs, 1, "{stats:?}");
    swarm.assert_correct(0, 1);
    swarm.assert_correct(0, 2);
}

#[test]
fn an_estimate_that_never_comes_back_does_not_stop_merging() {
    let mut swarm = Swarm::new(Faults::default());
    for i in 0..2 {
        swarm.join(i, 100 + i as u64, map_of_robot(i));
    }
    swarm.agents[0].lose_estimates = 2;
    swarm.run_until(
        Duration::from_secs(30),
        "merged after lost estimates",
        |s| s.merged_all(0, &[1]),
    );
    assert_eq!(swarm.agents[0].lose_estimates, 0);
    assert!(!swarm.agents[0].node.estimate_in_flight());
    swarm.assert_correct(0, 1);
}

#[test]
fn a_late_joiner_catches_up_and_reuses_the_links_of_others() {
    let mut swarm = Swarm::new(Faults::default());
    swarm.join(0, 10, map_of_robot(0));
    swarm.join(1, 11, map_of_robot(1));
    swarm.run_until(Duration::from_secs(20), "0 and 1 merged", |s| {
        s.merged_all(0, &[1]) && s.merged_all(1, &[0])
    });
    // Let the links go out.
    swarm.run_for(Duration::from_secs(1));
    let late = swarm.join(2, 12, map_of_robot(2));
    // Static maps prove a new link only after its probation (10 s), and the joiner meets one
    // map after the other.
    swarm.run_until(
        Duration::from_secs(40),
        "the late joiner merged both",
        |s| s.merged_all(late, &[0, 1]),
    );
    swarm.assert_correct(late, 0);
    swarm.assert_correct(late, 1);
    // Static maps send no more grid messages after their first keyframe: the joiner got them
    // from snapshots. Its estimate had the pair (0, 1) from their links: verified, not searched.
    let stats = swarm.agents[late].node.stats();
    let (_, reverified) = stats.last_pairs;
    assert!(reverified >= 1, "pairs reverified: {:?}", stats.last_pairs);
    swarm.run_until(
        Duration::from_secs(20),
        "the others merged the joiner",
        |s| s.merged_all(0, &[2]) && s.merged_all(1, &[2]),
    );
}

#[test]
fn a_lost_delta_is_detected_and_repaired_by_a_snapshot() {
    let mut swarm = Swarm::new(Faults::default());
    let full = map_of_robot(1);
    swarm.join(0, 10, map_of_robot(0));
    swarm.join(1, 11, partial(&full, 0.4));
    swarm.run_for(Duration::from_secs(2));
    let held = |s: &Swarm| s.held_grid(0, 1, 11);
    assert_eq!(held(&swarm).unwrap().cells(), partial(&full, 0.4).cells());
    // The next delta is lost...
    swarm.hub.set_faults(Faults {
        drop_probability: 1.0,
        ..Faults::default()
    });
    swarm.agents[1].node.set_local_grid(partial(&full, 0.7));
    swarm.run_for(Duration::from_millis(500));
    swarm.hub.set_faults(Faults::default());
    // ...and the one after it cannot apply: agent 0 asks for a snapshot and catches up.
    swarm.agents[1].node.set_local_grid(full.clone());
    let asked_before = swarm.agents[0].node.stats().snapshot_requests;
    swarm.run_until(Duration::from_secs(5), "agent 0 holds the full map", |s| {
        held(s).is_some_and(|g| g.cells() == full.cells())
    });
    assert!(swarm.agents[0].node.stats().snapshot_requests > asked_before);
    assert!(swarm.hub.stats().dropped > 0);
}

#[test]
fn duplicated_and_delayed_messages_do_no_harm() {
    let mut swarm = Swarm::new(Faults {
        latency: Duration::from_millis(120),
        jitter: Duration::from_millis(80),
        duplicate_probability: 0.5,
        drop_probability: 0.1,
    });
    swarm.join(0, 10, partial(&map_of_robot(0), 0.5));
    swarm.join(1, 11, map_of_robot(1));
    swarm.run_for(Duration::from_secs(1));
    swarm.agents[0].node.set_local_grid(map_of_robot(0));
    swarm.run_until(Duration::from_secs(30), "merged both ways", |s| {
        s.merged_all(0, &[1]) && s.merged_all(1, &[0])
    });
    let key = MapKey {
        robot: robot(0),
        epoch: 10,
    };
    swarm.run_until(Duration::from_secs(10), "the full map arrived", |s| {
        s.agents[1]
            .node
            .peers()
            .map(&key)
            .and_then(|m| m.grid().cloned())
            .is_some_and(|g| g.cells() == map_of_robot(0).cells())
    });
    swarm.assert_correct(1, 0);
    assert!(swarm.hub.stats().duplicated > 0);
}

#[test]
fn a_partitioned_swarm_merges_again_after_the_partition_heals() {
    let mut swarm = Swarm::new(Faults::default());
    swarm.hub.partition(&[&[robot(0), robot(1)], &[robot(2)]]);
    for i in 0..3 {
        swarm.join(i, 20 + i as u64, map_of_robot(i));
    }
    swarm.hub.partition(&[&[robot(0), robot(1)], &[robot(2)]]);
    swarm.run_until(Duration::from_secs(20), "0 and 1 merged", |s| {
        s.merged_all(0, &[1]) && s.merged_all(1, &[0])
    });
    swarm.run_for(Duration::from_secs(2));
    assert!(!swarm.merged_all(0, &[2]) && !swarm.merged_all(2, &[0]));
    swarm.hub.heal();
    // New links wait out their probation (static maps: 10 s), one round for each map met.
    swarm.run_until(Duration::from_secs(40), "everyone merged everyone", |s| {
        s.merged_all(0, &[1, 2]) && s.merged_all(1, &[0, 2]) && s.merged_all(2, &[0, 1])
    });
    swarm.assert_correct(2, 0);
    swarm.assert_correct(0, 2);
}

/// `grid` moved in its own map frame: its cells shifted by `(dc, dr)` cells (a SLAM map that
/// relocalised, same origin) and then its origin moved by `origin` (a frame that jumped).
/// Returns the grid and the move `m` (new map point = `m` * old map point of the same wall).
fn moved(grid: &OccupancyGrid, dc: i64, dr: i64, origin: Se2) -> (OccupancyGrid, Se2) {
    let g = grid.geometry();
    let mut shifted = OccupancyGrid::filled(*g, UNKNOWN);
    for row in 0..g.height() {
        for col in 0..g.width() {
            let (c, r) = (i64::from(col) + dc, i64::from(row) + dr);
            if let (Ok(c), Ok(r)) = (u32::try_from(c), u32::try_from(r)) {
                if c < g.width() && r < g.height() {
                    shifted.set(c, r, grid.get(col, row).unwrap());
                }
            }
        }
    }
    let res = g.res_m_per_cell();
    let in_map = g.map_from_grid()
        * Translation2::new(dc as f64 * res, dr as f64 * res)
        * g.map_from_grid().inverse();
    let geometry =
        GridGeometry::new(g.width(), g.height(), res, origin * g.map_from_grid()).unwrap();
    let jumped = OccupancyGrid::new(geometry, shifted.cells().to_vec()).unwrap();
    (jumped, origin * in_map)
}

/// A robot whose SLAM relocalises: its map moves in its own frame (the same walls, shifted
/// and turned). Its peers must place it again where it now is, and when it is the own map,
/// every peer again, not keep the old placements.
#[test]
fn a_map_that_jumps_is_placed_again_where_it_now_is() {
    for (who, dc, dr, origin) in [
        (1, 0, 0, se2(1.5, -0.8, 0.1)),
        (1, 24, -16, Se2::identity()),
        (0, -20, 12, Se2::identity()),
    ] {
        let mut swarm = Swarm::new(Faults::default());
        swarm.join(0, 50, map_of_robot(0));
        swarm.join(1, 51, map_of_robot(1));
        swarm.run_until(Duration::from_secs(20), "merged", |s| s.merged_all(0, &[1]));
        swarm.assert_correct(0, 1);
        let (grid, m) = moved(&map_of_robot(who), dc, dr, origin);
        swarm.agents[who].node.set_local_grid(grid);
        // Where robot 0 must now place robot 1's map: the walls did not move, the frame did.
        let truth = if who == 1 {
            support::truth(0, 1) * m.inverse()
        } else {
            m * support::truth(0, 1)
        };
        let g = map_of_robot(1);
        let g = g.geometry();
        let centre = g.cell_centre_m(i64::from(g.width() / 2), i64::from(g.height() / 2));
        let centre = if who == 1 { m * centre } else { centre };
        let off = |s: &Swarm| {
            s.placement(0, 1)
                .map(|est| (est * centre - truth * centre).norm())
        };
        swarm.run_until(Duration::from_secs(60), "placed where it now is", |s| {
            off(s).is_some_and(|e| e < 0.15)
        });
    }
}

/// Regression: a map that grew while its robot was cut off never arrived after the heal when
/// it did not change again. The deltas sent meanwhile were lost, and with no later delta to
/// show the gap, nothing asked for the snapshot (found by the fault harness on real links: a
/// 15 s cut, then a map that stayed as it was).
#[test]
fn a_map_that_grew_behind_a_partition_arrives_after_the_heal() {
    let mut swarm = Swarm::new(Faults::default());
    let full = map_of_robot(1);
    swarm.join(0, 40, map_of_robot(0));
    swarm.join(1, 41, partial(&full, 0.8));
    swarm.run_until(Duration::from_secs(20), "merged", |s| s.merged_all(0, &[1]));
    swarm.hub.partition(&[&[robot(0)], &[robot(1)]]);
    swarm.run_for(Duration::from_secs(1));
    swarm.agents[1].node.set_local_grid(full.clone());
    swarm.run_for(Duration::from_secs(3));
    let held = |s: &Swarm| s.held_grid(0, 1, 41);
    assert_ne!(held(&swarm).unwrap().cells(), full.cells(), "cut off");
    swarm.hub.heal();
    swarm.run_until(Duration::from_secs(10), "the grown map arrived", |s| {
        held(s).is_some_and(|g| g.cells() == full.cells())
    });
    swarm.assert_correct(0, 1);
}

#[test]
fn a_peer_that_leaves_keeps_its_map_and_a_new_epoch_is_a_new_map() {
    let mut swarm = Swarm::new(Faults::default());
    swarm.join(0, 30, map_of_robot(0));
    let b = swarm.join(1, 31, map_of_robot(1));
    swarm.run_until(Duration::from_secs(20), "merged", |s| s.merged_all(0, &[1]));
    let known_before = swarm.agents[0]
        .node
        .merged()
        .unwrap()
        .census()
        .known_cells();
    swarm.leave(b);
    swarm.run_for(Duration::from_secs(2));
    let status = swarm.agents[0].node.peer_status(swarm.now());
    let gone = status.iter().find(|p| p.robot == robot(1)).unwrap();
    assert!(!gone.alive, "shown as gone");
    assert!(gone.placed.is_some(), "still merged");
    assert_eq!(
        swarm.agents[0]
            .node
            .merged()
            .unwrap()
            .census()
            .known_cells(),
        known_before,
        "its knowledge stays in the merged map"
    );
    // It returns with a new SLAM map (new epoch): a new map to place, the old one kept.
    swarm.agents.pop();
    swarm.join(1, 32, partial(&map_of_robot(1), 0.8));
    swarm.run_until(Duration::from_secs(20), "new epoch merged", |s| {
        s.agents[0]
            .node
            .placement(&MapKey {
                robot: robot(1),
                epoch: 32,
            })
            .is_some()
    });
    let status = swarm.agents[0].node.peer_status(swarm.now());
    let back = status.iter().find(|p| p.robot == robot(1)).unwrap();
    assert!(back.alive);
    assert_eq!(back.epoch, Some(32));
    assert_eq!(back.older_maps, 1);
}

#[test]
fn peer_poses_are_carried_into_my_frame() {
    let mut swarm = Swarm::new(Faults::default());
    swarm.join(0, 40, map_of_robot(0));
    swarm.join(1, 41, map_of_robot(1));
    let pose_in_1 = se2(3.0, 4.0, 0.7);
    let now = swarm.now();
    swarm.agents[1].node.set_local_pose(
        pose_in_1,
        [0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.001],
        now,
    );
    swarm.run_until(Duration::from_secs(20), "merged", |s| s.merged_all(0, &[1]));
    swarm.run_for(Duration::from_millis(500));
    let status = swarm.agents[0].node.peer_status(swarm.now());
    let peer = status.iter().find(|p| p.robot == robot(1)).unwrap();
    let pose = peer.pose.expect("a pose in my frame");
    let truth = support::truth(0, 1) * pose_in_1;
    let err = (pose.translation.vector - truth.translation.vector).norm();
    assert!(err < 0.2, "pose off by {err:.3} m");
    let (sigma_m, sigma_rad) = peer.pose_sigma.unwrap();
    assert!((0.1..1.0).contains(&sigma_m), "sigma {sigma_m}");
    assert!(sigma_rad > 0.0);
}

#[test]
fn exploration_goals_are_carried_into_my_frame_withdrawn_and_expired() {
    let mut swarm = Swarm::new(Faults::default());
    swarm.join(0, 50, map_of_robot(0));
    swarm.join(1, 51, map_of_robot(1));
    let goal_in_1 = nalgebra::Point2::new(2.0, -1.5);
    swarm.agents[1].node.set_goal(Some(goal_in_1));
    swarm.run_until(Duration::from_secs(20), "merged", |s| s.merged_all(0, &[1]));
    swarm.run_for(Duration::from_millis(500));
    let goal_of_1 = |s: &Swarm| {
        let status = s.agents[0].node.peer_status(s.now());
        status.iter().find(|p| p.robot == robot(1)).unwrap().goal
    };
    let goal = goal_of_1(&swarm).expect("a goal in my frame");
    let err = (goal - support::truth(0, 1) * goal_in_1).norm();
    assert!(err < 0.2, "goal off by {err:.3} m");
    // A withdrawal goes out at once.
    swarm.agents[1].node.set_goal(None);
    swarm.run_for(Duration::from_millis(200));
    assert_eq!(goal_of_1(&swarm), None);
    // A claim that stops being heard expires.
    swarm.agents[1].node.set_goal(Some(goal_in_1));
    swarm.run_for(Duration::from_millis(500));
    assert!(goal_of_1(&swarm).is_some());
    swarm.leave(1);
    swarm.run_for(Timing::default().goal_expiry + Duration::from_millis(500));
    assert_eq!(goal_of_1(&swarm), None, "an unheard claim expired");
}

#[test]
fn garbage_from_the_network_is_refused_and_counted() {
    let mut swarm = Swarm::new(Faults::default());
    swarm.join(0, 50, map_of_robot(0));
    let intruder = swarm.hub.join(&swarm.swarm, &robot(9)).unwrap();
    intruder
        .put("swarm/test/r9/grid", vec![0xde, 0xad])
        .unwrap();
    intruder
        .put("swarm/test/r9/pose", b"SWRM but not really".to_vec())
        .unwrap();
    intruder.put("not/a/key", vec![1]).unwrap();
    swarm.run_for(Duration::from_millis(200));
    let stats = swarm.agents[0].node.stats();
    assert_eq!(stats.rejected, 3);
    assert_eq!(stats.received, 0);
    let refused = |reason| stats.refused.count(reason);
    assert_eq!(refused(Refusal::Undecodable), 1, "garbage");
    // "SWRM", then ' ' as the major version.
    assert_eq!(refused(Refusal::Version), 1, "the magic, then nonsense");
    assert_eq!(
        refused(Refusal::Misaddressed),
        1,
        "a key outside the protocol"
    );
}

#[test]
fn a_new_link_is_on_probation_unpublished_and_placing_nothing_until_proven() {
    let mut swarm = Swarm::new(Faults::default());
    swarm.join(0, 100, map_of_robot(0));
    swarm.join(1, 101, map_of_robot(1));
    // The first estimates accept the pair, on probation: nobody places anybody yet, and no
    // links go out.
    swarm.run_until(Duration::from_secs(10), "a first estimate", |s| {
        s.agents.iter().all(|a| a.node.stats().estimates >= 1)
    });
    swarm.run_for(Duration::from_secs(1));
    assert_eq!(swarm.placement(0, 1), None);
    assert_eq!(swarm.placement(1, 0), None);
    let links_of = |s: &Swarm, k: usize, from: usize| {
        s.agents[k]
            .node
            .peers()
            .peer(&robot(from))
            .and_then(|p| p.links.as_ref())
            .map(|(_, links)| links.links.len())
    };
    assert_eq!(links_of(&swarm, 1, 0).unwrap_or(0), 0);
    // These maps do not grow: a later estimate proves the link after its probation.
    swarm.run_until(Duration::from_secs(20), "proven and merged", |s| {
        s.merged_all(0, &[1]) && s.merged_all(1, &[0])
    });
    swarm.assert_correct(0, 1);
    swarm.assert_correct(1, 0);
    swarm.run_for(Duration::from_secs(1));
    assert_eq!(links_of(&swarm, 1, 0), Some(1));
    // The link carries the rivals of the search that found it, for peers to judge it by.
    let rivals = swarm.agents[1]
        .node
        .peers()
        .peer(&robot(0))
        .and_then(|p| p.links.as_ref())
        .and_then(|(_, links)| links.rivals_of(0).cloned());
    let rivals = rivals.expect("the link's rivals");
    assert!(rivals.sender_known_cells > 0 && rivals.peer_known_cells > 0);
}
