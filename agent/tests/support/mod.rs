//! Shared by the swarm tests: the `trio_freiburg` case (three submaps of one building with
//! known poses) and how far a placement is from the truth.

#![allow(clippy::unwrap_used, clippy::expect_used, dead_code)]

pub mod live;

use agent::mapfile::{LoadOptions, load_map};
use engine::geometry::{Se2, se2};
use engine::grid::OccupancyGrid;
use std::path::PathBuf;

/// The case's folder.
pub fn case_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/cases/trio_freiburg")
}

/// Robot `i` maps case map `[2, 1, 0][i]`: robots 0 and 1 overlap well (maps 2 and 1), and a
/// third robot overlaps robot 0 (map 0; maps 0 and 1 barely overlap).
pub fn case_index(robot: usize) -> usize {
    [2, 1, 0][robot]
}

/// The map file of robot `i`.
pub fn map_path_of_robot(robot: usize) -> PathBuf {
    case_dir().join(format!("map_{}.yaml", case_index(robot)))
}

/// The map of robot `i`.
pub fn map_of_robot(robot: usize) -> OccupancyGrid {
    load_map(&map_path_of_robot(robot), &LoadOptions::default())
        .unwrap()
        .grid
}

/// `world_from_map` of robot `i`'s map.
fn world_from(robot: usize) -> Se2 {
    let text = std::fs::read_to_string(case_dir().join("truth.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let t = &json["T_world"][case_index(robot)];
    se2(
        t[0].as_f64().unwrap(),
        t[1].as_f64().unwrap(),
        t[2].as_f64().unwrap(),
    )
}

/// The true `me_map_from_peer_map`.
pub fn truth(me: usize, peer: usize) -> Se2 {
    world_from(me).inverse() * world_from(peer)
}

/// Error of `estimate` (`me_map_from_peer_map`) at the centre of the peer's map: metres and
/// degrees.
pub fn placement_error(me: usize, peer: usize, estimate: &Se2) -> (f64, f64) {
    let truth = truth(me, peer);
    let grid = map_of_robot(peer);
    let g = grid.geometry();
    let centre = g.cell_centre_m(i64::from(g.width() / 2), i64::from(g.height() / 2));
    let err = (estimate * centre - truth * centre).norm();
    let dth = engine::geometry::wrap_angle(estimate.rotation.angle() - truth.rotation.angle())
        .abs()
        .to_degrees();
    (err, dth)
}

/// The engine's tolerance: 3 cells (0.15 m) and 2 degrees.
pub fn assert_close(me: usize, peer: usize, estimate: &Se2) {
    let (err, dth) = placement_error(me, peer, estimate);
    assert!(
        err < 0.15 && dth < 2.0,
        "robot {me} places robot {peer} off by {err:.3} m, {dth:.2} deg"
    );
}
