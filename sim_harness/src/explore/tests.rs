use super::*;
use crate::raycast::CellWalk;
use crate::world::{OUTSIDE, WALL, World, WorldSpec, generate};
use engine::geometry::se2;
use engine::grid::{GridGeometry, OCCUPIED, UNKNOWN};
use nalgebra::Vector2;

/// A grid from rows of text, top row first: `#` occupied (100), `.` free (0), anything else
/// unknown. Cells of `res` metres, origin at (0, 0).
pub(crate) fn grid_from_text(rows: &[&str], res: f64) -> OccupancyGrid {
    let h = rows.len();
    let w = rows[0].len();
    let mut cells = Vec::with_capacity(w * h);
    for row in rows.iter().rev() {
        assert_eq!(row.len(), w);
        cells.extend(row.bytes().map(|b| match b {
            b'#' => 100,
            b'.' => 0,
            _ => -1,
        }));
    }
    let g = GridGeometry::new(w as u32, h as u32, res, se2(0.0, 0.0, 0.0)).unwrap();
    OccupancyGrid::new(g, cells).unwrap()
}

/// A stand-in for the local mapper: marks what a 360-beam lidar of `range_m` at `pose` sees
/// of the truth into `map` (same geometry as the world): free up to the first wall, the wall
/// occupied; nothing past an outside cell.
fn reveal(world: &World, map: &mut OccupancyGrid, pose: &Se2, range_m: f64) {
    let geo = *world.geometry();
    let origin = geo.cell_coords(pose.translation.vector.into());
    let (w, h) = (i64::from(geo.width()), i64::from(geo.height()));
    for k in 0..360 {
        let a = f64::from(k) * std::f64::consts::TAU / 360.0;
        let walk = CellWalk::new(
            origin,
            Vector2::new(a.cos(), a.sin()),
            range_m / geo.res_m_per_cell(),
        );
        for cell in walk {
            if cell.col < 0 || cell.row < 0 || cell.col >= w || cell.row >= h {
                break;
            }
            let (c, r) = (cell.col as u32, cell.row as u32);
            match world.grid().get(c, r) {
                Some(WALL) => {
                    map.set(c, r, OCCUPIED);
                    break;
                }
                Some(OUTSIDE) | None => break,
                Some(_) => {
                    map.set(c, r, engine::grid::FREE);
                }
            }
        }
    }
}

/// Share of the world's reachable free cells that the map knows as free.
fn coverage(world: &World, map: &OccupancyGrid) -> f64 {
    let th = Thresholds::default();
    let seen = world
        .reachable_mask()
        .iter()
        .zip(map.cells())
        .filter(|(r, v)| **r && th.classify(**v) == CellClass::Free)
        .count();
    seen as f64 / world.reachable_cells() as f64
}

struct Run {
    coverage: f64,
    done_at_s: Option<f64>,
    blocked_steps: usize,
}

/// One robot exploring `world` with a lidar of `range_m`, for at most `max_s` simulated
/// seconds at 10 Hz control and 5 Hz scans.
fn explore(world: &World, range_m: f64, max_s: f64) -> Run {
    let robot = DiffDrive::default();
    let mut map = OccupancyGrid::filled(*world.geometry(), UNKNOWN);
    let start = world.start_m();
    let mut pose = se2(start.x, start.y, 0.0);
    let mut explorer = Explorer::new(ExplorerOptions::for_robot(&robot));
    let dt = 0.1;
    let mut blocked_steps = 0;
    for k in 0..(max_s / dt) as usize {
        let now = k as f64 * dt;
        if k % 2 == 0 {
            reveal(world, &mut map, &pose, range_m);
        }
        let cmd = explorer.step(&map, &pose, &[], &[], now);
        if explorer.done() {
            return Run {
                coverage: coverage(world, &map),
                done_at_s: Some(now),
                blocked_steps,
            };
        }
        let m = robot.step(world, &pose, cmd.v_mps, cmd.w_rps, dt);
        blocked_steps += usize::from(m.blocked);
        pose = m.world_from_robot;
    }
    Run {
        coverage: coverage(world, &map),
        done_at_s: None,
        blocked_steps,
    }
}

#[test]
fn one_robot_explores_a_generated_floor() {
    // Rooms, doors and a corridor; a short-sighted lidar, so the robot must go through them.
    let world = generate(&WorldSpec::new(20.0, 15.0, 7)).unwrap();
    let run = explore(&world, 3.0, 1500.0);
    assert!(run.coverage > 0.9, "coverage {:.3}", run.coverage);
    let done = run.done_at_s.expect("done within the time");
    assert!(
        run.blocked_steps < 20,
        "blocked {} steps",
        run.blocked_steps
    );
    assert!(done < 1500.0, "{done}");
}

#[test]
fn one_robot_explores_a_cluttered_room() {
    let world = generate(&WorldSpec::single_room(10.0, 3)).unwrap();
    let run = explore(&world, 4.0, 600.0);
    assert!(run.coverage > 0.9, "coverage {:.3}", run.coverage);
    assert!(run.done_at_s.is_some());
}

#[test]
fn a_fully_mapped_room_is_done_at_once() {
    let grid = grid_from_text(
        &[
            "##########",
            "#........#",
            "#........#",
            "#........#",
            "#........#",
            "##########",
        ],
        0.1,
    );
    let mut explorer = Explorer::new(ExplorerOptions::default());
    let cmd = explorer.step(&grid, &se2(0.45, 0.3, 0.0), &[], &[], 0.0);
    assert!(explorer.done());
    assert_eq!(
        cmd,
        Command {
            v_mps: 0.0,
            w_rps: 0.0,
            goal: None
        }
    );
}

#[test]
fn two_explorers_in_one_place_claim_different_frontiers() {
    // A corridor open at both ends, the robots in its middle.
    let g = GridGeometry::new(61, 15, 0.1, se2(0.0, 0.0, 0.0)).unwrap();
    let mut grid = OccupancyGrid::filled(g, 0);
    for c in 0..61 {
        grid.set(c, 0, 100);
        grid.set(c, 14, 100);
        for r in 0..15 {
            if !(5..56).contains(&c) {
                grid.set(c, r, -1);
            }
        }
    }
    let pose = se2(3.05, 0.75, 0.0);
    let me = Point2::new(3.05, 0.75);
    let mut a = Explorer::new(ExplorerOptions::default());
    let mut b = Explorer::new(ExplorerOptions::default());
    let ca = a.step(&grid, &pose, &[me], &[], 0.0);
    let goal_a = ca.goal.expect("a goal");
    let cb = b.step(&grid, &pose, &[me], &[goal_a], 0.0);
    let goal_b = cb.goal.expect("a goal");
    assert!((goal_a - goal_b).norm() > 4.0, "{goal_a} {goal_b}");
    // They keep them while following, without replanning every step.
    let ca = a.step(&grid, &pose, &[me], &[goal_b], 0.1);
    assert_eq!(ca.goal, Some(goal_a));
    assert!(ca.v_mps != 0.0 || ca.w_rps != 0.0);
}
