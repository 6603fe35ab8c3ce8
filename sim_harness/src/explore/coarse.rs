//! The map exploration plans on: the merged map pooled into blocks of `factor × factor` cells.
//!
//! Planning cost grows with cells (a distance transform and a Dijkstra over all of them, every
//! replan, for every robot), while a robot 0.3 m across steering for a frontier gains nothing
//! from 5 cm cells. A block is *occupied* if any of its cells is, else *free* if any is, else
//! *unknown*: walls never thin, so a path planned on blocks keeps at least the clearance it
//! would keep on cells, and a doorway narrows by at most a block on each side.

use super::{CellClass, Thresholds};
use engine::grid::{FREE, GridGeometry, OCCUPIED, OccupancyGrid, UNKNOWN};
use nalgebra::Point2;

/// Blocks of about `plan_cell_m` on a grid of `res` m/cell: a whole number of cells, at least 1.
pub fn factor(plan_cell_m: f64, res: f64) -> u32 {
    let f = (plan_cell_m / res).round();
    if f.is_finite() && f >= 1.0 {
        f.min(16.0) as u32
    } else {
        1
    }
}

/// The class of block `(bc, br)` of `grid` (unknown off the grid).
pub fn block_class(
    grid: &OccupancyGrid,
    factor: u32,
    bc: i64,
    br: i64,
    thresholds: &Thresholds,
) -> CellClass {
    let f = i64::from(factor.max(1));
    let (w, h) = (i64::from(grid.width()), i64::from(grid.height()));
    let mut free = false;
    for r in (br * f).max(0)..((br + 1) * f).min(h) {
        for c in (bc * f).max(0)..((bc + 1) * f).min(w) {
            match grid.get(c as u32, r as u32).map(|v| thresholds.classify(v)) {
                Some(CellClass::Occupied) => return CellClass::Occupied,
                Some(CellClass::Free) => free = true,
                _ => {}
            }
        }
    }
    if free {
        CellClass::Free
    } else {
        CellClass::Unknown
    }
}

/// `grid` pooled into blocks (the same grid when `factor` is 1), with the same origin; cells
/// are `OCCUPIED`, `FREE` or `UNKNOWN`, whatever the thresholds (which they satisfy).
pub fn pooled(grid: &OccupancyGrid, factor: u32, thresholds: &Thresholds) -> OccupancyGrid {
    if factor <= 1 {
        return grid.clone();
    }
    let g = grid.geometry();
    let (w, h) = (g.width() as usize, g.height() as usize);
    let f = factor as usize;
    let (bw, bh) = (w.div_ceil(f), h.div_ceil(f));
    let Ok(geometry) = GridGeometry::new(
        bw as u32,
        bh as u32,
        g.res_m_per_cell() * f64::from(factor),
        g.map_from_grid(),
    ) else {
        return grid.clone();
    };
    // Row-major over the fine grid: each fine row folds into its block row.
    let mut occupied = vec![false; bw * bh];
    let mut free = vec![false; bw * bh];
    for (r, row) in grid.cells().chunks_exact(w.max(1)).enumerate() {
        let base = (r / f) * bw;
        for (c, &v) in row.iter().enumerate() {
            match thresholds.classify(v) {
                CellClass::Occupied => occupied[base + c / f] = true,
                CellClass::Free => free[base + c / f] = true,
                CellClass::Unknown => {}
            }
        }
    }
    let cells = occupied
        .iter()
        .zip(&free)
        .map(|(&o, &fr)| match (o, fr) {
            (true, _) => OCCUPIED,
            (false, true) => FREE,
            _ => UNKNOWN,
        })
        .collect();
    OccupancyGrid::new(geometry, cells).unwrap_or_else(|_| grid.clone())
}

/// True when the map-frame point lies in a frontier block: a free block with an unknown block
/// (or the grid's edge) among its 4 neighbours. The same test as
/// [`super::frontier::is_frontier_cell_at`] on [`pooled`], without pooling the whole grid.
pub fn is_frontier_block_at(
    grid: &OccupancyGrid,
    factor: u32,
    p_map: Point2<f64>,
    thresholds: &Thresholds,
) -> bool {
    let Some((c, r)) = grid.geometry().cell_of(p_map) else {
        return false;
    };
    let f = i64::from(factor.max(1));
    let (bc, br) = (i64::from(c) / f, i64::from(r) / f);
    if block_class(grid, factor, bc, br, thresholds) != CellClass::Free {
        return false;
    }
    let (bw, bh) = (
        i64::from(grid.width().div_ceil(factor.max(1))),
        i64::from(grid.height().div_ceil(factor.max(1))),
    );
    super::frontier::NEIGHBOURS_4.iter().any(|(dc, dr)| {
        let (nc, nr) = (bc + dc, br + dr);
        let inside = nc >= 0 && nr >= 0 && nc < bw && nr < bh;
        !inside || block_class(grid, factor, nc, nr, thresholds) == CellClass::Unknown
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::explore::frontier::is_frontier_cell_at;
    use engine::geometry::se2;
    use proptest::prelude::*;

    fn grid(w: u32, h: u32, cells: Vec<i8>) -> OccupancyGrid {
        let g = GridGeometry::new(w, h, 0.05, se2(1.0, -2.0, 0.3)).unwrap();
        OccupancyGrid::new(g, cells).unwrap()
    }

    #[test]
    fn a_block_is_occupied_if_any_cell_is_then_free_if_any_is() {
        // 4 x 2 cells: block 0 has a wall and free cells, block 1 free and unknown cells.
        let g = grid(4, 2, vec![0, 90, 0, -1, 10, 0, -1, -1]);
        let p = pooled(&g, 2, &Thresholds::default());
        assert_eq!((p.width(), p.height()), (2, 1));
        assert_eq!(p.cells(), &[OCCUPIED, FREE]);
        assert!((p.geometry().res_m_per_cell() - 0.1).abs() < 1e-12);
        assert_eq!(p.geometry().map_from_grid(), g.geometry().map_from_grid());
        // Values between the thresholds are unknown, as on cells.
        let g = grid(2, 2, vec![40, 40, 40, -1]);
        assert_eq!(pooled(&g, 2, &Thresholds::default()).cells(), &[UNKNOWN]);
    }

    #[test]
    fn ragged_edges_make_partial_blocks() {
        let g = grid(3, 3, vec![0; 9]);
        let p = pooled(&g, 2, &Thresholds::default());
        assert_eq!((p.width(), p.height()), (2, 2));
        assert!(p.cells().iter().all(|&v| v == FREE));
        assert_eq!(pooled(&g, 1, &Thresholds::default()), g);
    }

    #[test]
    fn the_factor_is_a_whole_number_of_cells() {
        assert_eq!(factor(0.1, 0.05), 2);
        assert_eq!(factor(0.1, 0.1), 1);
        assert_eq!(factor(0.01, 0.05), 1);
        assert_eq!(factor(f64::NAN, 0.05), 1);
        assert_eq!(factor(1e9, 0.05), 16);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// The frontier test on blocks is the frontier test on the pooled grid, everywhere.
        #[test]
        fn the_block_frontier_test_agrees_with_the_pooled_grid(
            cells in proptest::collection::vec(prop_oneof![Just(-1i8), Just(0i8), Just(100i8), Just(40i8)], 7 * 5),
            f in 1u32..4,
        ) {
            let g = grid(7, 5, cells);
            let th = Thresholds::default();
            let p = pooled(&g, f, &th);
            for r in 0..g.height() {
                for c in 0..g.width() {
                    let at = g.geometry().cell_centre_m(i64::from(c), i64::from(r));
                    prop_assert_eq!(
                        is_frontier_block_at(&g, f, at, &th),
                        is_frontier_cell_at(&p, at, &th),
                        "cell ({}, {}) factor {}", c, r, f
                    );
                }
            }
        }
    }
}
