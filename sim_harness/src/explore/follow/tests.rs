use super::*;
use crate::world::{FREE, WALL, World};
use engine::geometry::se2;
use engine::grid::{GridGeometry, OccupancyGrid};
use std::f64::consts::PI;

/// A 5 m x 5 m block of 5 cm cells, walls everywhere but an L-shaped corridor 1 m wide:
/// along y = 1 from x = 0.5 to 4.5, then up x = 4 to y = 4.5.
fn l_corridor() -> World {
    let g = GridGeometry::new(100, 100, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
    let mut grid = OccupancyGrid::filled(g, WALL);
    for r in 0..100u32 {
        for c in 0..100u32 {
            let (x, y) = (f64::from(c) * 0.05 + 0.025, f64::from(r) * 0.05 + 0.025);
            let leg1 = (0.5..4.5).contains(&x) && (0.5..1.5).contains(&y);
            let leg2 = (3.5..4.5).contains(&x) && (0.5..4.5).contains(&y);
            if leg1 || leg2 {
                grid.set(c, r, FREE);
            }
        }
    }
    World::from_map(grid).unwrap()
}

/// Runs the follower on a simulated robot for at most `max_s`; returns the final pose, the
/// time of arrival (if any) and whether any step was blocked by a wall.
fn drive(
    world: &World,
    path: Vec<Point2<f64>>,
    start: Se2,
    max_s: f64,
) -> (Se2, Option<f64>, bool) {
    let robot = DiffDrive::default();
    let mut follower = Follower::new(
        path,
        FollowOptions::for_robot(&robot),
        start.translation.vector.into(),
        0.0,
    );
    let mut pose = start;
    let mut blocked = false;
    let dt = 0.1;
    for k in 0..(max_s / dt) as usize {
        let now = k as f64 * dt;
        let out = follower.step(&pose, now);
        match out.status {
            FollowStatus::Arrived => return (pose, Some(now), blocked),
            FollowStatus::Stuck => return (pose, None, blocked),
            FollowStatus::Following => {}
        }
        let m = robot.step(world, &pose, out.v_mps, out.w_rps, dt);
        blocked |= m.blocked;
        pose = m.world_from_robot;
    }
    (pose, None, blocked)
}

#[test]
fn a_robot_follows_an_l_shaped_path_to_its_end_without_touching_a_wall() {
    let world = l_corridor();
    let path = vec![
        Point2::new(1.0, 1.0),
        Point2::new(4.0, 1.0),
        Point2::new(4.0, 4.0),
    ];
    // Starting the wrong way round: it turns on the spot first.
    let (pose, arrived, blocked) = drive(&world, path, se2(1.0, 1.0, PI), 40.0);
    assert!(!blocked);
    // 6 m at 0.4 m/s is 15 s, plus turns and slowing down.
    let t = arrived.expect("arrives");
    assert!(t < 25.0, "{t}");
    assert!((Point2::from(pose.translation.vector) - Point2::new(4.0, 4.0)).norm() <= 0.15);
}

#[test]
fn a_large_heading_error_turns_on_the_spot() {
    let path = vec![Point2::new(0.0, 0.0), Point2::new(2.0, 0.0)];
    let mut f = Follower::new(path, FollowOptions::default(), Point2::origin(), 0.0);
    let out = f.step(&se2(0.0, 0.0, PI / 2.0), 0.0);
    assert_eq!(out.status, FollowStatus::Following);
    assert_eq!(out.v_mps, 0.0);
    assert!(out.w_rps < 0.0, "turns clockwise towards +x: {}", out.w_rps);
    // Facing the path: drives at full speed, straight.
    let out = f.step(&se2(0.0, 0.0, 0.0), 0.1);
    assert!(
        (out.v_mps - 0.4).abs() < 1e-9 && out.w_rps.abs() < 1e-9,
        "{out:?}"
    );
    // Near the end it slows down.
    let out = f.step(&se2(1.7, 0.0, 0.0), 0.2);
    assert!(out.v_mps < 0.25 && out.v_mps > 0.0, "{out:?}");
}

#[test]
fn no_progress_is_reported_as_stuck() {
    let path = vec![Point2::new(0.0, 0.0), Point2::new(2.0, 0.0)];
    let options = FollowOptions::default();
    let mut f = Follower::new(path, options.clone(), Point2::origin(), 0.0);
    let pose = se2(0.0, 0.0, 0.0);
    assert_eq!(
        f.step(&pose, options.stuck_after_s - 0.1).status,
        FollowStatus::Following
    );
    assert_eq!(
        f.step(&pose, options.stuck_after_s + 0.1).status,
        FollowStatus::Stuck
    );
    // Moving resets the clock.
    let mut f = Follower::new(
        vec![Point2::new(0.0, 0.0), Point2::new(2.0, 0.0)],
        options.clone(),
        Point2::origin(),
        0.0,
    );
    assert_eq!(
        f.step(&se2(0.5, 0.0, 0.0), 5.0).status,
        FollowStatus::Following
    );
    assert_eq!(
        f.step(&se2(0.5, 0.0, 0.0), 10.0).status,
        FollowStatus::Following
    );
    assert_eq!(
        f.step(&se2(0.5, 0.0, 0.0), 11.5).status,
        FollowStatus::Stuck
    );
}

#[test]
fn the_end_of_the_path_is_arrival() {
    let mut f = Follower::new(
        vec![Point2::new(0.0, 0.0), Point2::new(1.0, 0.0)],
        FollowOptions::default(),
        Point2::origin(),
        0.0,
    );
    let out = f.step(&se2(0.9, 0.05, 0.0), 1.0);
    assert_eq!(
        out,
        FollowOutput {
            v_mps: 0.0,
            w_rps: 0.0,
            status: FollowStatus::Arrived
        }
    );
    let mut empty = Follower::new(Vec::new(), FollowOptions::default(), Point2::origin(), 0.0);
    assert_eq!(
        empty.step(&se2(0.0, 0.0, 0.0), 0.0).status,
        FollowStatus::Arrived
    );
}
