use super::*;
use crate::explore::frontier::{FrontierOptions, frontiers};
use crate::explore::plan::PlanOptions;
use engine::geometry::se2;
use engine::grid::{GridGeometry, OccupancyGrid};

/// A corridor 6.1 m long (0.1 m cells), walls along rows 0 and 14, open to the unknown at
/// both ends (columns 0..5 and 56..61): one frontier at column 5, one at column 55, both with
/// goals on row 7 (y = 0.75).
fn corridor() -> OccupancyGrid {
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
    grid
}

const LEFT: Point2<f64> = Point2::new(0.55, 0.75);
const RIGHT: Point2<f64> = Point2::new(5.55, 0.75);

fn pick(
    me: Point2<f64>,
    teammates: &[Point2<f64>],
    claims: &[Point2<f64>],
    current: Option<Point2<f64>>,
) -> Choice {
    let grid = corridor();
    let found = frontiers(&grid, &FrontierOptions::default());
    assert_eq!(found.len(), 2, "{found:?}");
    let plan = Plan::new(&grid, me, &PlanOptions::default()).unwrap();
    choose(
        &found,
        &plan,
        me,
        teammates,
        claims,
        current,
        &AllocateOptions::default(),
    )
    .unwrap()
}

fn at(col: u32) -> Point2<f64> {
    Point2::new(f64::from(col) * 0.1 + 0.05, 0.75)
}

#[test]
fn a_robot_takes_the_nearer_frontier_when_nothing_is_claimed() {
    let left = pick(at(20), &[], &[], None);
    assert!((left.goal_m - LEFT).norm() < 1e-9, "{}", left.goal_m);
    assert!((left.cost_m - 1.5).abs() < 1e-9, "{}", left.cost_m);
    assert_eq!(left.path_m.first(), Some(&at(20)));
    assert!((left.path_m[left.path_m.len() - 1] - LEFT).norm() < 1e-9);
    let right = pick(at(40), &[], &[], None);
    assert!((right.goal_m - RIGHT).norm() < 1e-9, "{}", right.goal_m);
}

#[test]
fn two_robots_in_one_place_split_once_one_has_claimed() {
    let me = at(30);
    let first = pick(me, &[], &[], None);
    // Symmetric: the tie goes to the lower cell index, deterministically.
    assert!((first.goal_m - LEFT).norm() < 1e-9);
    assert_eq!(pick(me, &[], &[], None), first);
    let second = pick(me, &[me], &[first.goal_m], None);
    assert!((second.goal_m - RIGHT).norm() < 1e-9, "{}", second.goal_m);
    // A claim a little off the goal (another robot's map is not exactly ours) still counts.
    let third = pick(
        me,
        &[me],
        &[first.goal_m + nalgebra::Vector2::new(0.4, 0.3)],
        None,
    );
    assert!((third.goal_m - RIGHT).norm() < 1e-9);
    // With both claimed, the cheapest claimed one is still better than nothing.
    let fourth = pick(me, &[me], &[LEFT, RIGHT], None);
    assert!((fourth.goal_m - LEFT).norm() < 1e-9);
}

#[test]
fn a_robot_prefers_a_frontier_away_from_teammates() {
    // A teammate standing at the left end makes the equally far right end better.
    let c = pick(at(30), &[LEFT], &[], None);
    assert!((c.goal_m - RIGHT).norm() < 1e-9);
}

#[test]
fn hysteresis_keeps_the_goal_unless_another_is_much_better() {
    // From column 28 the left end is 0.4 m nearer: not enough to give up the right one.
    let kept = pick(at(28), &[], &[], Some(RIGHT));
    assert!((kept.goal_m - RIGHT).norm() < 1e-9, "{}", kept.goal_m);
    // Without a current goal the left one wins.
    assert!((pick(at(28), &[], &[], None).goal_m - LEFT).norm() < 1e-9);
    // A frontier that moved a little is still the current goal.
    let moved = pick(
        at(28),
        &[],
        &[],
        Some(RIGHT + nalgebra::Vector2::new(-0.3, 0.2)),
    );
    assert!((moved.goal_m - RIGHT).norm() < 1e-9);
    // From column 20 the left end is 2 m nearer: switch.
    let switched = pick(at(20), &[], &[], Some(RIGHT));
    assert!((switched.goal_m - LEFT).norm() < 1e-9);
    // A goal that is no longer a frontier is dropped.
    let dropped = pick(at(28), &[], &[], Some(Point2::new(3.0, 0.75)));
    assert!((dropped.goal_m - LEFT).norm() < 1e-9);
}

#[test]
fn no_reachable_frontier_means_no_choice() {
    let mut grid = corridor();
    // Wall the robot in between columns 20 and 40.
    for r in 0..15 {
        grid.set(20, r, 100);
        grid.set(40, r, 100);
    }
    let found = frontiers(&grid, &FrontierOptions::default());
    assert_eq!(found.len(), 2);
    let plan = Plan::new(&grid, at(30), &PlanOptions::default()).unwrap();
    assert!(
        choose(
            &found,
            &plan,
            at(30),
            &[],
            &[],
            Some(LEFT),
            &AllocateOptions::default()
        )
        .is_none()
    );
}
