//! Frontiers: where known free space meets the unknown, so where looking pays.
//!
//! A *frontier cell* is a free cell with an unknown cell among its 4 neighbours (4 rather
//! than 8 so that a frontier is one cell thick and a free cell touching unknown space only at a
//! corner, which a lidar resolves in passing, is not one). Cells off the grid count as unknown:
//! the merged map grows as robots see more, so its edge is unexplored, not a wall. Frontier
//! cells are clustered 8-connected (a diagonal frontier is still one line) and clusters shorter
//! than [`FrontierOptions::min_size_m`] are dropped: specks of noise, or gaps too small to
//! matter.
//!
//! Each frontier gets a *goal*: of its cells, the one nearest its centroid where the robot
//! fits (no occupied cell within [`FrontierOptions::goal_clearance_m`]). A cluster with no
//! such cell (a sliver along a wall) is dropped too, since nobody can go and look. Whether the
//! goal can be *reached* is the planner's question: [`Frontier::reachable_goal`] takes the
//! first of the cells, ordered by distance to the centroid, that a [`Plan`] reaches.
//!
//! One pass marks frontier cells, one flood fill labels them; on a 1000 x 1000 grid it takes a
//! few milliseconds.

use super::{CellClass, Thresholds};
use crate::explore::plan::Plan;
use engine::grid::OccupancyGrid;
use nalgebra::Point2;
use std::collections::VecDeque;

/// How frontiers are found.
#[derive(Clone, Debug, PartialEq)]
pub struct FrontierOptions {
    /// How cell values are read.
    pub thresholds: Thresholds,
    /// Clusters with fewer than `min_size_m / resolution` cells are dropped (default 0.5 m).
    pub min_size_m: f64,
    /// A goal cell has no occupied cell within this distance (default: the planner's
    /// inflation, robot radius plus margin).
    pub goal_clearance_m: f64,
}

impl Default for FrontierOptions {
    fn default() -> Self {
        Self {
            thresholds: Thresholds::default(),
            min_size_m: 0.5,
            goal_clearance_m: super::plan::PlanOptions::default().inflation_m(),
        }
    }
}

/// One cluster of frontier cells.
#[derive(Clone, Debug, PartialEq)]
pub struct Frontier {
    /// The cells `(col, row)`, nearest to the centroid first (ties by row-major index).
    pub cells: Vec<(u32, u32)>,
    /// Number of cells.
    pub size_cells: usize,
    /// Size in metres: cells times resolution (the length of a one-cell-thick frontier).
    pub size_m: f64,
    /// Mean of the cell centres, map frame (may lie off the frontier, e.g. for an arc).
    pub centroid_m: Point2<f64>,
    /// The goal: the cell nearest the centroid where the robot fits.
    pub goal_cell: (u32, u32),
    /// Centre of the goal cell, map frame.
    pub goal_m: Point2<f64>,
}

impl Frontier {
    /// The first cell (nearest the centroid) that the plan reaches and where the robot fits,
    /// with its centre and its cost to go in metres.
    pub fn reachable_goal(&self, plan: &Plan) -> Option<((u32, u32), Point2<f64>, f64)> {
        self.cells.iter().find_map(|&(c, r)| {
            let cost = plan.cost_m(c, r)?;
            plan.is_goal_cell(c, r).then(|| {
                (
                    (c, r),
                    plan.geometry().cell_centre_m(i64::from(c), i64::from(r)),
                    cost,
                )
            })
        })
    }
}

/// Every frontier of `grid` at least `min_size_m` long with a goal where the robot fits, in
/// the order their first cells come in row-major order.
pub fn frontiers(grid: &OccupancyGrid, options: &FrontierOptions) -> Vec<Frontier> {
    let geo = grid.geometry();
    let (w, h) = (geo.width() as usize, geo.height() as usize);
    if w == 0 || h == 0 {
        return Vec::new();
    }
    let th = &options.thresholds;
    let classes: Vec<CellClass> = grid.cells().iter().map(|&v| th.classify(v)).collect();
    let mut is_frontier = vec![false; classes.len()];
    for r in 0..h {
        for c in 0..w {
            let i = r * w + c;
            if classes[i] == CellClass::Free {
                is_frontier[i] = touches_unknown(&classes, w, h, c, r);
            }
        }
    }
    let res = geo.res_m_per_cell();
    let min_cells = (options.min_size_m / res).ceil().max(1.0) as usize;
    let clearance_cells = (options.goal_clearance_m / res).max(0.0);
    let mut seen = vec![false; classes.len()];
    let mut queue = VecDeque::new();
    let mut out = Vec::new();
    for s in 0..classes.len() {
        if !is_frontier[s] || seen[s] {
            continue;
        }
        seen[s] = true;
        queue.push_back(s);
        let mut members = Vec::new();
        while let Some(i) = queue.pop_front() {
            members.push(i);
            let (c, r) = ((i % w) as i64, (i / w) as i64);
            for (dc, dr) in NEIGHBOURS_8 {
                let (nc, nr) = (c + dc, r + dr);
                if nc < 0 || nr < 0 || nc >= w as i64 || nr >= h as i64 {
                    continue;
                }
                let j = nr as usize * w + nc as usize;
                if is_frontier[j] && !seen[j] {
                    seen[j] = true;
                    queue.push_back(j);
                }
            }
        }
        if members.len() < min_cells {
            continue;
        }
        if let Some(f) = cluster(grid, &classes, members, clearance_cells) {
            out.push(f);
        }
    }
    out
}

/// True when the map-frame point lies in a frontier cell of `grid`.
pub fn is_frontier_cell_at(
    grid: &OccupancyGrid,
    p_map: Point2<f64>,
    thresholds: &Thresholds,
) -> bool {
    let Some((c, r)) = grid.geometry().cell_of(p_map) else {
        return false;
    };
    if grid.get(c, r).map(|v| thresholds.classify(v)) != Some(CellClass::Free) {
        return false;
    }
    let (c, r) = (i64::from(c), i64::from(r));
    NEIGHBOURS_4.iter().any(|(dc, dr)| {
        let (nc, nr) = (c + dc, r + dr);
        let inside =
            nc >= 0 && nr >= 0 && nc < i64::from(grid.width()) && nr < i64::from(grid.height());
        !inside
            || grid
                .get(nc as u32, nr as u32)
                .map(|v| thresholds.classify(v))
                == Some(CellClass::Unknown)
    })
}

/// The 4-neighbourhood, as `(dcol, drow)`.
pub(crate) const NEIGHBOURS_4: [(i64, i64); 4] = [(1, 0), (-1, 0), (0, 1), (0, -1)];
/// The 8-neighbourhood, as `(dcol, drow)`.
pub(crate) const NEIGHBOURS_8: [(i64, i64); 8] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (-1, 1),
    (1, -1),
    (-1, -1),
];

fn touches_unknown(classes: &[CellClass], w: usize, h: usize, c: usize, r: usize) -> bool {
    let unknown = |j: usize| classes[j] == CellClass::Unknown;
    c == 0
        || r == 0
        || c + 1 == w
        || r + 1 == h
        || unknown(r * w + c - 1)
        || unknown(r * w + c + 1)
        || unknown((r - 1) * w + c)
        || unknown((r + 1) * w + c)
}

/// A frontier from its cells (row-major indices), or `None` when the robot fits at none.
fn cluster(
    grid: &OccupancyGrid,
    classes: &[CellClass],
    mut members: Vec<usize>,
    clearance_cells: f64,
) -> Option<Frontier> {
    let geo = grid.geometry();
    let w = geo.width() as usize;
    let n = members.len() as f64;
    let (sc, sr) = members.iter().fold((0.0, 0.0), |(a, b), &i| {
        (a + (i % w) as f64, b + (i / w) as f64)
    });
    // Centroid in cell units (cell centres at +0.5), then in the map frame.
    let (cc, cr) = (sc / n + 0.5, sr / n + 0.5);
    let d2 = |i: usize| {
        let (dx, dy) = ((i % w) as f64 + 0.5 - cc, (i / w) as f64 + 0.5 - cr);
        dx * dx + dy * dy
    };
    members.sort_by(|&a, &b| d2(a).total_cmp(&d2(b)).then(a.cmp(&b)));
    let goal = *members
        .iter()
        .find(|&&i| fits(classes, w, geo.height() as usize, i, clearance_cells))?;
    let res = geo.res_m_per_cell();
    let to_cell = |i: usize| ((i % w) as u32, (i / w) as u32);
    let centroid_m = geo.map_from_grid() * Point2::new(cc * res, cr * res);
    let goal_cell = to_cell(goal);
    Some(Frontier {
        size_cells: members.len(),
        size_m: n * res,
        centroid_m,
        goal_cell,
        goal_m: geo.cell_centre_m(i64::from(goal_cell.0), i64::from(goal_cell.1)),
        cells: members.into_iter().map(to_cell).collect(),
    })
}

/// True when no occupied cell's centre lies within `radius_cells` of cell `i`'s centre.
fn fits(classes: &[CellClass], w: usize, h: usize, i: usize, radius_cells: f64) -> bool {
    let (c, r) = ((i % w) as i64, (i / w) as i64);
    let k = radius_cells.floor() as i64;
    let r2 = radius_cells * radius_cells;
    for dr in -k..=k {
        for dc in -k..=k {
            if ((dc * dc + dr * dr) as f64) > r2 {
                continue;
            }
            let (nc, nr) = (c + dc, r + dr);
            if nc < 0 || nr < 0 || nc >= w as i64 || nr >= h as i64 {
                continue;
            }
            if classes[nr as usize * w + nc as usize] == CellClass::Occupied {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests;
