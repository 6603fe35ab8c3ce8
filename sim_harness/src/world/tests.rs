use super::*;
use engine::geometry::se2;
use std::path::Path;

/// A grid from rows of text, top row first: `#` wall (100), `o` 70, `f` 20, `.` free, anything
/// else unknown.
pub(crate) fn grid_from_text(rows: &[&str], res: f64) -> OccupancyGrid {
    let h = rows.len();
    let w = rows[0].len();
    let mut cells = Vec::with_capacity(w * h);
    for row in rows.iter().rev() {
        assert_eq!(row.len(), w);
        cells.extend(row.bytes().map(|b| match b {
            b'#' => 100,
            b'.' => 0,
            b'o' => 70,
            b'f' => 20,
            _ => -1,
        }));
    }
    let g = GridGeometry::new(w as u32, h as u32, res, se2(0.0, 0.0, 0.0)).unwrap();
    OccupancyGrid::new(g, cells).unwrap()
}

#[test]
fn from_map_keeps_three_values_and_starts_in_the_largest_region() {
    let grid = grid_from_text(
        &[
            "   #####      ",
            " ###...###  ..",
            " #.......#    ",
            " #...o...#  . ",
            " #.f.....#    ",
            " #########    ",
        ],
        1.0,
    );
    let world = World::from_map(grid).unwrap();
    let c = world.grid().cells();
    assert!(c.iter().all(|v| [FREE, WALL, OUTSIDE].contains(v)));
    // 70 became a wall, 20 free.
    assert!(world.is_wall(Point2::new(5.5, 2.5)));
    assert!(world.is_free(Point2::new(3.5, 1.5)));
    // The room holds 3 + 7 + 6 + 7 = 23 free cells; the specks outside are free but unreachable.
    assert_eq!(world.reachable_cells(), 23);
    assert!((world.free_area_m2() - 26.0).abs() < 1e-9);
    assert!((world.reachable_area_m2() - 23.0).abs() < 1e-9);
    // The start is the room's most open cell, the centre of the middle row.
    let s = world.start_m();
    assert!(
        world.is_free(s) && (2.0..9.0).contains(&s.x) && (1.0..5.0).contains(&s.y),
        "{s}"
    );
    assert!(!world.is_free(Point2::new(-1.0, 0.0)));
    assert!(!world.is_free(Point2::new(12.5, 5.5)) && !world.is_wall(Point2::new(12.5, 5.5)));
    assert!(world.is_free(Point2::new(12.5, 4.5)));
}

#[test]
fn a_map_without_free_space_is_refused() {
    let grid = grid_from_text(&["###", "# #"], 1.0);
    assert_eq!(World::from_map(grid).unwrap_err(), WorldError::NoFreeSpace);
}

#[test]
fn disc_fits_only_clear_of_walls() {
    // A 4 m x 4 m room of 0.1 m cells with walls 0.2 m thick at the border.
    let g = GridGeometry::new(40, 40, 0.1, se2(0.0, 0.0, 0.0)).unwrap();
    let mut grid = OccupancyGrid::filled(g, FREE);
    for i in 0..40 {
        for j in [0, 1, 38, 39] {
            grid.set(i, j, WALL);
            grid.set(j, i, WALL);
        }
    }
    let world = World::from_map(grid).unwrap();
    // The inner face of the left wall is at x = 0.2.
    assert!(world.disc_is_free(Point2::new(0.36, 2.0), 0.15));
    assert!(!world.disc_is_free(Point2::new(0.34, 2.0), 0.15));
    // A one-cell pillar at [2.0, 2.1)²: diagonally the distance is to its corner, so a disc
    // that a bounding-box test would refuse fits.
    let mut grid = world.grid().clone();
    grid.set(20, 20, WALL);
    let world = World::from_map(grid).unwrap();
    assert!(world.disc_is_free(Point2::new(1.88, 1.88), 0.15)); // 0.170 from the corner
    assert!(!world.disc_is_free(Point2::new(1.9, 1.9), 0.15)); // 0.141
    assert!(!world.disc_is_free(Point2::new(1.88, 2.05), 0.15)); // 0.12 from its face
    // Off the grid is never free.
    assert!(!world.disc_is_free(Point2::new(-1.0, 2.0), 0.15));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for _ in 0..50 {
        let p = world.sample_free_m(0.3, 100, &mut rng).unwrap();
        assert!(world.disc_is_free(p, 0.3));
    }
}

#[test]
fn a_real_map_becomes_a_world() {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/maps/freiburg_079_corrected.yaml");
    let map = agent::mapfile::load_map(&path, &Default::default()).unwrap();
    let world = World::from_map(map.grid).unwrap();
    assert!(world.is_free(world.start_m()));
    assert!(world.disc_is_free(world.start_m(), 0.3));
    // Most of the building's free space is one region.
    let (reach, all) = (world.reachable_area_m2(), world.free_area_m2());
    assert!(reach > 0.8 * all && reach > 100.0, "{reach} of {all} m²");
}

use rand::SeedableRng;
