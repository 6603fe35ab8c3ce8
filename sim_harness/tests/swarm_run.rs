//! Whole simulated swarms: robots explore, their real agent nodes merge each other's maps, and
//! the report is checked against the truth. Kept short (small worlds, tens of simulated
//! seconds) so that CI runs them on every change.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use sim_harness::report::{Report, write_outputs};
use sim_harness::robot::OdometryNoise;
use sim_harness::scenario::{MeshKind, Partition, Scenario};
use sim_harness::swarm::{self, Outcome};
use sim_harness::world::{World, WorldSpec, generate};

fn small_world(seed: u64) -> World {
    generate(&WorldSpec::new(14.0, 10.0, seed)).unwrap()
}

fn run(world: &World, scenario: &Scenario) -> Outcome {
    swarm::run(world, scenario, &mut |_| {}).unwrap()
}

/// Every agent placed every peer within the demo's bounds, and nobody ever held a wrong one.
fn assert_all_merged_within(report: &Report, max_m: f64, max_deg: f64) {
    assert_eq!(report.false_merges, 0, "false merges");
    for agent in &report.agents {
        assert_eq!(agent.peers.len(), report.agents.len() - 1);
        for peer in &agent.peers {
            assert!(peer.merged, "{} has not merged {}", agent.id, peer.id);
            let (m, deg) = (
                peer.transform_error_m.unwrap(),
                peer.rotation_error_deg.unwrap(),
            );
            assert!(
                m < max_m && deg < max_deg,
                "{} places {} off by {m:.3} m, {deg:.2} deg",
                agent.id,
                peer.id
            );
            assert!(peer.first_merge_s.is_some());
            assert!(!peer.false_merge);
        }
    }
}

#[test]
fn a_short_seeded_run_meets_the_demo_targets_and_writes_its_outputs() {
    let world = small_world(3);
    let scenario = Scenario::new(3, 90.0, 3);
    let outcome = run(&world, &scenario);
    let dir = tempfile::tempdir().unwrap();
    let report = write_outputs(dir.path(), &world, "small", &scenario, &outcome).unwrap();
    assert!(
        report.coverage_final > 0.9,
        "coverage {}",
        report.coverage_final
    );
    assert_all_merged_within(&report, 0.1, 1.0);
    assert_eq!(report.pairs_merged, (6, 6));
    // Robots that explore one small world together all overlap (coverage is above 90%), and
    // every such pair merged.
    assert_eq!(report.pairs_overlapping, (6, 6));
    for peer in report.agents.iter().flat_map(|a| &a.peers) {
        assert!(
            peer.overlap_m2 >= 12.0 && peer.overlap_share > 0.15,
            "{peer:?}"
        );
    }
    assert!((report.loop_hz - 20.0).abs() < 1e-9);
    for agent in &report.agents {
        assert!(
            agent.map_accuracy > 0.9,
            "{}: {}",
            agent.id,
            agent.map_accuracy
        );
        assert!(agent.bytes_sent_per_s > 0.0);
        assert!(agent.estimates > 0 && agent.compose_hz > 0.0);
        assert!(agent.distance_m > 1.0, "{} did not move", agent.id);
    }
    // report.json holds the fields the issue names, with these values.
    let text = std::fs::read_to_string(dir.path().join("report.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let coverage = json["coverage_final"].as_f64().unwrap();
    assert!((coverage - report.coverage_final).abs() < 1e-12);
    assert_eq!(json["false_merges"].as_u64(), Some(0));
    let peer = &json["agents"][0]["peers"][0];
    for key in ["transform_error_m", "rotation_error_deg", "first_merge_s"] {
        assert!(peer[key].is_number(), "{key} in {peer}");
    }
    // Maps, pictures and charts are there and decode.
    for name in [
        "world.png",
        "coverage.png",
        "transform_error.png",
        "rotation_error.png",
        "pose_error.png",
        "merged_r0.png",
        "merged_r2.png",
    ] {
        let img = image::open(dir.path().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(img.width() > 10 && img.height() > 10, "{name}");
    }
    let merged = agent::mapfile::load_map(&dir.path().join("merged_r1.yaml"), &Default::default())
        .unwrap()
        .grid;
    assert!(merged.census().known_cells() > 10_000);
}

#[test]
fn the_same_seed_gives_the_same_run() {
    let world = small_world(5);
    // Estimates run on worker threads and land a fixed simulated time later, and the robots
    // step in parallel: neither may let the machine's timing into the run.
    let scenario = Scenario::new(2, 15.0, 5);
    assert!(scenario.estimate_latency_s > 0.0);
    let a = run(&world, &scenario);
    let b = run(&world, &scenario);
    assert!(
        a.agents[0].pairs[1].first_merge_s.is_some(),
        "nothing merged"
    );
    assert_eq!(a.samples, b.samples);
    for (x, y) in a.agents.iter().zip(&b.agents) {
        assert_eq!(x.trajectory, y.trajectory);
        assert_eq!(x.pairs, y.pairs);
        assert_eq!(x.bytes_sent, y.bytes_sent);
    }
    // Another seed drives elsewhere.
    let c = run(&world, &Scenario::new(2, 15.0, 6));
    assert_ne!(a.agents[0].trajectory, c.agents[0].trajectory);
}

#[test]
fn the_path_pairs_each_mapper_pose_with_the_truth_of_its_scan() {
    // With perfect odometry and no scan matching a map lies exactly at its start: every pose
    // of the path must say so, turns included (the overlap error reads a map's drift from it).
    let world = small_world(4);
    let scenario = Scenario {
        odometry: OdometryNoise::none(),
        scan_matching: false,
        ..Scenario::new(2, 20.0, 4)
    };
    let outcome = run(&world, &scenario);
    for agent in &outcome.agents {
        assert!(agent.path.len() > 10, "{} barely moved", agent.robot);
        let turned = agent
            .path
            .windows(2)
            .map(|w| (w[0].1.inverse() * w[1].1).rotation.angle().abs())
            .fold(0.0, f64::max);
        assert!(turned > 0.2, "{} never turned", agent.robot);
        for (map_from_robot, world_from_robot) in &agent.path {
            let drift =
                agent.world_from_map.inverse() * world_from_robot * map_from_robot.inverse();
            assert!(
                drift.translation.vector.norm() < 1e-6 && drift.rotation.angle().abs() < 1e-6,
                "{} reads drift {drift:?} on a rigid map",
                agent.robot
            );
        }
    }
}

#[test]
fn a_partitioned_swarm_merges_across_only_after_the_partition_heals() {
    let world = small_world(7);
    let scenario = Scenario {
        partition: Some(Partition {
            from_s: 0.0,
            until_s: 20.0,
            split: 1,
        }),
        ..Scenario::new(3, 40.0, 7)
    };
    let outcome = run(&world, &scenario);
    let report = sim_harness::report::report(&world, "small", &scenario, &outcome);
    assert_eq!(report.false_merges, 0);
    for agent in &report.agents {
        for peer in &agent.peers {
            let first = peer
                .first_merge_s
                .unwrap_or_else(|| panic!("{} never merged {}", agent.id, peer.id));
            let across = (agent.id == "r0") != (peer.id == "r0");
            if across {
                assert!(
                    first > 20.0,
                    "{} merged {} at {first} s, inside the partition",
                    agent.id,
                    peer.id
                );
            } else {
                assert!(
                    first < 20.0,
                    "{} merged {} only at {first} s",
                    agent.id,
                    peer.id
                );
            }
        }
    }
}

#[test]
fn real_zenoh_sessions_on_loopback_carry_a_swarm_too() {
    let world = small_world(11);
    let scenario = Scenario {
        mesh: MeshKind::Zenoh,
        ..Scenario::new(2, 20.0, 11)
    };
    let outcome = run(&world, &scenario);
    let report = sim_harness::report::report(&world, "small", &scenario, &outcome);
    assert_all_merged_within(&report, 0.15, 2.0);
    assert!(report.agents.iter().all(|a| a.bytes_sent_per_s > 0.0));
}

#[test]
fn nonsense_scenarios_are_refused_with_a_reason() {
    let world = small_world(1);
    for (scenario, what) in [
        (Scenario::new(0, 10.0, 1), "robots"),
        (Scenario::new(2, -1.0, 1), "seconds"),
        (Scenario::new(200, 10.0, 1), "robots"),
        (
            Scenario {
                estimate_latency_s: f64::NAN,
                ..Scenario::new(2, 10.0, 1)
            },
            "estimate_latency_s",
        ),
    ] {
        let err = swarm::run(&world, &scenario, &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(err.contains(what), "{err}");
    }
}

#[test]
fn a_real_log_replayed_as_three_robots_merges_where_the_log_says() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let scans =
        sim_harness::carmen::read_log(&root.join("fixtures/logs/freiburg-079-corrected.log.gz"))
            .unwrap();
    let map = agent::mapfile::load_map(
        &root.join("fixtures/maps/freiburg_079_corrected.yaml"),
        &Default::default(),
    )
    .unwrap();
    let world = World::from_map(map.grid).unwrap();
    // Cut in three: each robot's path ends where the next one's begins.
    let replay = sim_harness::scenario::Replay::split(scans, 3).unwrap();
    let seconds = replay.duration_s() + 15.0;
    let scenario = Scenario {
        replay: Some(replay),
        scan_matching: false,
        ..Scenario::new(3, seconds, 0)
    };
    let outcome = run(&world, &scenario);
    let report = sim_harness::report::report(&world, "freiburg-079", &scenario, &outcome);
    // Every agent ends with every peer placed where the log says.
    assert_eq!(report.pairs_merged, (6, 6));
    for agent in &report.agents {
        for peer in &agent.peers {
            let (m, deg) = (
                peer.transform_error_m.unwrap(),
                peer.rotation_error_deg.unwrap(),
            );
            assert!(
                m < 0.1 && deg < 1.0,
                "{} places {} off by {m:.3} m, {deg:.2} deg",
                agent.id,
                peer.id
            );
        }
        assert!(
            agent.map_accuracy > 0.95,
            "{}: {}",
            agent.id,
            agent.map_accuracy
        );
    }
    assert!(report.coverage_final > 0.95, "{}", report.coverage_final);
    // Never placed wrongly, not even while the maps held only a few scans: this log is where
    // the engine once merged two tiny maps 18 m apart (before the overlap-area, direction and
    // slide checks of verification).
    let wrong: Vec<_> = outcome
        .false_merge_evidence
        .iter()
        .map(|e| (e.t_s, e.agent, e.peer))
        .collect();
    assert_eq!(report.false_merges, 0, "(time, agent, peer): {wrong:?}");
}
