use super::*;
use crate::explore::tests::grid_from_text;
use engine::geometry::se2;
use engine::grid::GridGeometry;
use proptest::prelude::*;

fn options() -> FrontierOptions {
    FrontierOptions {
        min_size_m: 0.5,
        goal_clearance_m: 0.25,
        ..FrontierOptions::default()
    }
}

/// A `side` x `side` free square at `(at, at)` in a 30 x 30 unknown grid of 0.1 m cells.
fn free_square(at: u32, side: u32) -> OccupancyGrid {
    let g = GridGeometry::new(30, 30, 0.1, se2(0.0, 0.0, 0.0)).unwrap();
    let mut grid = OccupancyGrid::filled(g, -1);
    for r in at..at + side {
        for c in at..at + side {
            grid.set(c, r, 0);
        }
    }
    grid
}

#[test]
fn a_free_square_in_the_unknown_is_one_frontier_around_it() {
    let found = frontiers(&free_square(10, 10), &options());
    assert_eq!(found.len(), 1, "{found:?}");
    let f = &found[0];
    // The square's border: 4 · 10 − 4 cells, 3.6 m.
    assert_eq!(f.size_cells, 36);
    assert!((f.size_m - 3.6).abs() < 1e-9);
    assert_eq!(f.cells.len(), 36);
    assert!(
        (f.centroid_m - Point2::new(1.5, 1.5)).norm() < 1e-9,
        "{}",
        f.centroid_m
    );
    // Every cell is on the border; the goal is one of them, as near the centre as any.
    for &(c, r) in &f.cells {
        assert!(c == 10 || c == 19 || r == 10 || r == 19, "({c}, {r})");
    }
    assert!(f.cells.contains(&f.goal_cell));
    assert!(
        (f.goal_m - f.centroid_m).norm() <= 0.4528,
        "{} {}",
        f.goal_m,
        f.centroid_m
    );
}

#[test]
fn a_room_closed_by_walls_has_no_frontier() {
    let grid = grid_from_text(
        &[
            "             ",
            " ########### ",
            " #.........# ",
            " #.........# ",
            " #....#....# ",
            " #.........# ",
            " ########### ",
            "             ",
        ],
        0.1,
    );
    assert!(frontiers(&grid, &options()).is_empty());
}

#[test]
fn two_separate_openings_are_two_frontiers() {
    let mut rows = vec!["                      ".to_string()];
    rows.push(" #################### ".into());
    for r in 0..14 {
        // Openings of 8 cells in the left and right walls, rows 3..11.
        let door = (3..11).contains(&r);
        let side = if door { '.' } else { '#' };
        rows.push(format!(" {side}{}{side} ", ".".repeat(18)));
    }
    rows.push(" #################### ".into());
    rows.push("                      ".into());
    let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
    let grid = grid_from_text(&refs, 0.1);
    let found = frontiers(&grid, &options());
    assert_eq!(found.len(), 2, "{found:?}");
    let mut xs: Vec<f64> = found.iter().map(|f| f.centroid_m.x).collect();
    xs.sort_by(f64::total_cmp);
    assert!(
        (xs[0] - 0.15).abs() < 1e-9 && (xs[1] - 2.05).abs() < 1e-9,
        "{xs:?}"
    );
    for f in &found {
        assert_eq!(f.size_cells, 8);
        // The goal is the middle of the opening, clear of the door posts.
        let (_, r) = f.goal_cell;
        assert!((7..=10).contains(&r), "{:?}", f.goal_cell);
    }
}

#[test]
fn specks_are_filtered() {
    // A big free square, a 2-cell free speck far from it and a 1-cell unknown hole inside it.
    let mut grid = free_square(2, 12);
    grid.set(25, 25, 0);
    grid.set(26, 25, 0);
    grid.set(8, 8, -1);
    let found = frontiers(&grid, &options());
    assert_eq!(found.len(), 1, "{found:?}");
    assert_eq!(found[0].size_cells, 4 * 12 - 4);
    // With no minimum, the speck (2 cells) and the hole's ring (4 cells) come back.
    let all = frontiers(
        &grid,
        &FrontierOptions {
            min_size_m: 0.0,
            ..options()
        },
    );
    let mut sizes: Vec<usize> = all.iter().map(|f| f.size_cells).collect();
    sizes.sort_unstable();
    assert_eq!(sizes, vec![2, 4, 44]);
}

#[test]
fn unsure_cells_count_as_unknown_and_slivers_where_the_robot_does_not_fit_are_dropped() {
    // Values between the free and occupied thresholds (here 40) count as unknown.
    let mut grid = free_square(5, 10);
    for r in 0..30 {
        for c in 0..30 {
            if grid.get(c, r) == Some(-1) {
                grid.set(c, r, 40);
            }
        }
    }
    assert_eq!(frontiers(&grid, &options()).len(), 1);
    // A free strip one cell from a wall, along unknown space: a long frontier, but the
    // robot fits nowhere along it.
    let strip = grid_from_text(&["##########", "..........", "          "], 0.1);
    assert!(frontiers(&strip, &options()).is_empty());
}

#[test]
fn is_frontier_cell_at_agrees_with_the_clusters() {
    let grid = free_square(10, 10);
    let th = Thresholds::default();
    assert!(is_frontier_cell_at(&grid, Point2::new(1.05, 1.45), &th));
    assert!(!is_frontier_cell_at(&grid, Point2::new(1.45, 1.45), &th));
    assert!(!is_frontier_cell_at(&grid, Point2::new(0.5, 0.5), &th));
    assert!(!is_frontier_cell_at(&grid, Point2::new(-1.0, 0.5), &th));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// On random maps every frontier is big enough, its cells are frontier cells, and its goal
    /// is one of them where no occupied cell lies within the clearance.
    #[test]
    fn frontiers_are_made_of_frontier_cells(cells in proptest::collection::vec(
        prop_oneof![3 => Just(0i8), 1 => Just(-1i8), 1 => Just(100i8)], 24 * 24)) {
        let g = GridGeometry::new(24, 24, 0.1, se2(0.0, 0.0, 0.0)).unwrap();
        let grid = OccupancyGrid::new(g, cells).unwrap();
        let opts = FrontierOptions { min_size_m: 0.3, goal_clearance_m: 0.15, ..options() };
        let th = Thresholds::default();
        let mut seen = std::collections::HashSet::new();
        for f in frontiers(&grid, &opts) {
            prop_assert!(f.size_cells >= 3 && f.size_cells == f.cells.len());
            prop_assert!(f.cells.contains(&f.goal_cell));
            for &(c, r) in &f.cells {
                prop_assert!(seen.insert((c, r)), "a cell in two clusters");
                let p = g.cell_centre_m(i64::from(c), i64::from(r));
                prop_assert!(is_frontier_cell_at(&grid, p, &th));
            }
            let (gc, gr) = (i64::from(f.goal_cell.0), i64::from(f.goal_cell.1));
            for r in 0..24i64 {
                for c in 0..24i64 {
                    let d2 = (c - gc).pow(2) + (r - gr).pow(2);
                    if d2 as f64 <= 1.5 * 1.5 {
                        prop_assert_ne!(grid.get(c as u32, r as u32), Some(100));
                    }
                }
            }
        }
    }
}
