use super::*;
use engine::geometry::se2;
use engine::grid::GridGeometry;
use proptest::prelude::*;

/// A 4 m x 2.5 m room of 5 cm cells (80 x 50) inside one-cell walls, with a wall 2 cells
/// thick (columns 39..41, x in [1.95, 2.05)) rising from the floor to row 34 (y < 1.75).
fn room_with_wall() -> OccupancyGrid {
    let g = GridGeometry::new(80, 50, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
    let mut grid = OccupancyGrid::filled(g, 0);
    for r in 0..50 {
        for c in 0..80 {
            let outer = c == 0 || r == 0 || c == 79 || r == 49;
            let inner = (39..41).contains(&c) && r < 35;
            if outer || inner {
                grid.set(c, r, 100);
            }
        }
    }
    grid
}

fn length_m(path: &[Point2<f64>]) -> f64 {
    path.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}

/// True when every point along the path (every centimetre) lies in a passable cell.
fn stays_passable(plan: &Plan, path: &[Point2<f64>]) -> bool {
    path.windows(2).all(|w| {
        let n = ((w[1] - w[0]).norm() / 0.01).ceil().max(1.0) as usize;
        (0..=n).all(|k| {
            let p = w[0] + (w[1] - w[0]) * (k as f64 / n as f64);
            plan.geometry()
                .cell_of(p)
                .is_some_and(|(c, r)| plan.traversability().is_passable(c, r))
        })
    })
}

#[test]
fn the_path_goes_around_a_wall_about_as_short_as_it_can() {
    let grid = room_with_wall();
    let options = PlanOptions {
        soft_weight: 0.0,
        ..PlanOptions::default()
    };
    let (start, goal) = (Point2::new(1.025, 0.525), Point2::new(3.025, 0.525));
    let plan = Plan::new(&grid, start, &options).unwrap();
    let path = plan.path_to(goal).unwrap();
    assert_eq!(path[0], start);
    assert!((path[path.len() - 1] - goal).norm() < 1e-9);
    assert!(stays_passable(&plan, &path), "{path:?}");
    // Passable cell centres are more than 0.25 m from the wall cells' centres (x 1.975 and
    // 2.025, top row at y 1.725), so the cells above the wall up to y = 2.0 are not passable
    // and any path crosses x = 2 at y >= 2: through that point is a lower bound.
    let top = Point2::new(2.0, 2.0);
    let bound = (top - start).norm() + (goal - top).norm();
    let len = length_m(&path);
    assert!(len >= bound - 0.05, "{len} vs {bound}: {path:?}");
    // The true shortest path for a disc of 0.25 m around the wall's top cells' centres:
    // tangent, arc over the first, 5 cm along, arc over the second, tangent.
    let r = 0.25;
    let (c1, c2) = (Point2::new(1.975, 1.725), Point2::new(2.025, 1.725));
    let tangent = |p: Point2<f64>, c: Point2<f64>| ((p - c).norm_squared() - r * r).sqrt();
    let arc = |p: Point2<f64>, c: Point2<f64>| {
        // From straight up to the tangent point towards `p`.
        let d = p - c;
        let to_p = d.y.atan2(d.x.abs());
        r * (std::f64::consts::FRAC_PI_2 - to_p - (r / d.norm()).acos())
    };
    let shortest = tangent(start, c1) + arc(start, c1) + 0.05 + arc(goal, c2) + tangent(goal, c2);
    assert!((shortest - 3.627).abs() < 0.01, "{shortest}");
    assert!(len <= 1.05 * shortest, "{len} vs {shortest}: {path:?}");
    // The cost is the grid's path length, within the 8-connected grid's detour.
    let cost = plan.cost_m(60, 10).unwrap();
    assert!(cost >= len - 1e-6 && cost <= 1.09 * len, "{cost} vs {len}");
    // Few waypoints: the simplification took the staircase out.
    assert!(path.len() <= 6, "{path:?}");
}

#[test]
fn soft_costs_keep_the_path_passable_and_a_little_longer() {
    let grid = room_with_wall();
    let (start, goal) = (Point2::new(1.025, 0.525), Point2::new(3.025, 0.525));
    let hard = Plan::new(
        &grid,
        start,
        &PlanOptions {
            soft_weight: 0.0,
            ..PlanOptions::default()
        },
    )
    .unwrap();
    let soft = Plan::new(&grid, start, &PlanOptions::default()).unwrap();
    let path = soft.path_to(goal).unwrap();
    assert!(stays_passable(&soft, &path));
    assert!(soft.cost_m(60, 10).unwrap() > hard.cost_m(60, 10).unwrap());
}

#[test]
fn an_unreachable_goal_has_no_path() {
    let mut grid = room_with_wall();
    // Box the goal in: a closed square of wall around (3.0, 0.5).
    for k in 50..70 {
        for (c, r) in [(k, 1), (k, 20), (50, k - 49), (69, k - 49)] {
            grid.set(c, r, 100);
        }
    }
    let plan = Plan::new(&grid, Point2::new(1.025, 0.525), &PlanOptions::default()).unwrap();
    assert!(plan.path_to(Point2::new(3.025, 0.525)).is_none());
    assert!(plan.cost_m(60, 10).is_none());
    // Off the grid: no path either, and a robot off the grid is an error.
    assert!(plan.path_to(Point2::new(-1.0, 0.5)).is_none());
    assert_eq!(
        Plan::new(&grid, Point2::new(-1.0, 0.5), &PlanOptions::default()).unwrap_err(),
        PlanError::StartOffGrid { x: -1.0, y: 0.5 }
    );
}

#[test]
fn a_robot_inside_the_inflation_still_plans_out() {
    let grid = room_with_wall();
    // 0.1 m from the inner wall's face: well inside the 0.25 m inflation.
    let start = Point2::new(1.875, 0.525);
    let plan = Plan::new(&grid, start, &PlanOptions::default()).unwrap();
    let (sc, sr) = plan.start_cell();
    assert!(!plan.traversability().is_passable(sc, sr));
    let path = plan.path_to(Point2::new(1.025, 1.525)).unwrap();
    // Once out of the inflation, it stays out.
    let tail = path
        .iter()
        .position(|p| {
            plan.geometry()
                .cell_of(*p)
                .is_some_and(|(c, r)| plan.traversability().is_passable(c, r))
        })
        .unwrap();
    assert!(tail <= 1, "{path:?}");
    assert!(stays_passable(&plan, &path[tail..]), "{path:?}");
    // And it reaches the other side of the wall, too.
    assert!(plan.path_to(Point2::new(3.025, 0.525)).is_some());
    // Without the escape rule nothing would be reachable: check the start has no passable
    // neighbour.
    let neighbours_passable = NEIGHBOURS_8.iter().any(|(dc, dr)| {
        plan.traversability()
            .is_passable((i64::from(sc) + dc) as u32, (i64::from(sr) + dr) as u32)
    });
    assert!(!neighbours_passable);
}

#[test]
fn unknown_cells_are_passable_only_near_the_robot() {
    let g = GridGeometry::new(40, 10, 0.1, se2(0.0, 0.0, 0.0)).unwrap();
    let mut grid = OccupancyGrid::filled(g, 0);
    // An unknown band at x in [1.0, 1.5).
    for r in 0..10 {
        for c in 10..15 {
            grid.set(c, r, -1);
        }
    }
    let far = Plan::new(&grid, Point2::new(0.25, 0.55), &PlanOptions::default()).unwrap();
    assert!(far.path_to(Point2::new(3.05, 0.55)).is_none());
    let near = Plan::new(&grid, Point2::new(1.25, 0.55), &PlanOptions::default()).unwrap();
    assert!(near.path_to(Point2::new(3.05, 0.55)).is_some());
    assert!(near.path_to(Point2::new(0.25, 0.55)).is_some());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// The distance transform is the brute-force nearest occupied cell.
    #[test]
    fn distance_transform_is_exact(occupied in proptest::collection::vec(prop::bool::weighted(0.08), 17 * 13)) {
        let (w, h) = (17usize, 13usize);
        let classes: Vec<CellClass> = occupied
            .iter()
            .map(|&o| if o { CellClass::Occupied } else { CellClass::Free })
            .collect();
        let d = distance_transform_sq(&classes, w, h);
        for (i, &di) in d.iter().enumerate() {
            let (c, r) = ((i % w) as i64, (i / w) as i64);
            let brute = (0..w * h)
                .filter(|&j| occupied[j])
                .map(|j| ((j % w) as i64 - c).pow(2) + ((j / w) as i64 - r).pow(2))
                .min()
                .map_or(f32::INFINITY, |m| m as f32);
            prop_assert_eq!(di, brute, "cell {}", i);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Computing only around the walls changes nothing the planner can see: a cell is either
    /// exact or at least the margin away from every wall.
    #[test]
    fn clearance_around_the_walls_only_is_exact_where_it_matters(
        occupied in proptest::collection::vec(prop::bool::weighted(0.02), 40 * 30),
    ) {
        let (w, h, margin) = (40usize, 30usize, 4usize);
        let classes: Vec<CellClass> = occupied
            .iter()
            .enumerate()
            // Walls only in the lower-left part, so the box is smaller than the grid.
            .map(|(i, &o)| if o && i % w < 15 && i / w < 12 { CellClass::Occupied } else { CellClass::Free })
            .collect();
        let full = distance_transform_sq(&classes, w, h);
        let boxed = clearance_sq_cells(&classes, w, h, margin);
        for (i, (f, b)) in full.iter().zip(&boxed).enumerate() {
            prop_assert!(f == b || (b.is_infinite() && *f >= (margin * margin) as f32), "cell {}: {} {}", i, f, b);
        }
    }
}
