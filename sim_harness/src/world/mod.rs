//! Ground truth: the world a simulated swarm explores.
//!
//! A [`World`] is an [`OccupancyGrid`] in the world frame holding only three values: [`FREE`]
//! (0), [`WALL`] (100) and [`OUTSIDE`] (-1, beyond the building: not traversable, and a lidar
//! beam entering it ends without a return), plus a start point. Its *reachable* free space is
//! the free cells 4-connected to the start: that is what coverage is measured against.
//!
//! Worlds come from [`generate`] (seeded indoor floors: rooms, corridors, doors, loops and
//! clutter) or from a real map_server map through [`World::from_map`].

mod generate;

pub use generate::{WorldSpec, generate};

use engine::grid::{GridGeometry, OccupancyGrid};
use nalgebra::Point2;
use rand::Rng;
use std::collections::VecDeque;

/// Value of a free cell.
pub const FREE: i8 = 0;
/// Value of a wall cell.
pub const WALL: i8 = 100;
/// Value of a cell outside the building.
pub const OUTSIDE: i8 = -1;

/// A world could not be built.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum WorldError {
    /// The map has no free cell to start from.
    #[error("the map has no free cell")]
    NoFreeSpace,
    /// A generator parameter is out of range.
    #[error("bad world spec: {0}")]
    BadSpec(String),
}

/// Ground-truth occupancy in the world frame, with a start point and its reachable free space.
#[derive(Clone, Debug)]
pub struct World {
    grid: OccupancyGrid,
    start_m: Point2<f64>,
    reachable: Vec<bool>,
    reachable_cells: usize,
}

impl World {
    /// A world from a real map (e.g. read with `agent::mapfile::load_map`): cells at 50 or
    /// above are walls, unknown cells are outside, the rest is free. The start is the free cell
    /// farthest from any non-free cell within the largest 4-connected free region, so free
    /// specks outside the building are left unreachable.
    pub fn from_map(grid: OccupancyGrid) -> Result<Self, WorldError> {
        let cells = grid
            .cells()
            .iter()
            .map(|&v| match v {
                v if v < 0 => OUTSIDE,
                v if v >= 50 => WALL,
                _ => FREE,
            })
            .collect();
        let grid = OccupancyGrid::new(*grid.geometry(), cells).map_err(|_| {
            // Unreachable: the geometry is the input's and every value is valid.
            WorldError::NoFreeSpace
        })?;
        let start = best_start_cell(&grid).ok_or(WorldError::NoFreeSpace)?;
        Ok(Self::with_start_cell(grid, start))
    }

    /// A world from cells already holding only `FREE`, `WALL` and `OUTSIDE`, started at a
    /// free cell (callers guarantee both).
    pub(crate) fn with_start_cell(grid: OccupancyGrid, start: (u32, u32)) -> Self {
        let start_m = grid
            .geometry()
            .cell_centre_m(i64::from(start.0), i64::from(start.1));
        let reachable = flood_fill_free(&grid, start);
        let reachable_cells = reachable.iter().filter(|r| **r).count();
        Self {
            grid,
            start_m,
            reachable,
            reachable_cells,
        }
    }

    /// The ground-truth grid (values `FREE`, `WALL`, `OUTSIDE`), in the world frame.
    pub fn grid(&self) -> &OccupancyGrid {
        &self.grid
    }

    /// The grid's geometry.
    pub fn geometry(&self) -> &GridGeometry {
        self.grid.geometry()
    }

    /// Metres per cell.
    pub fn res_m_per_cell(&self) -> f64 {
        self.grid.geometry().res_m_per_cell()
    }

    /// A free point from which every reachable cell can be reached (a cell centre).
    pub fn start_m(&self) -> Point2<f64> {
        self.start_m
    }

    /// True when the point lies in a free cell (walls, outside and off the grid are not).
    pub fn is_free(&self, p_world: Point2<f64>) -> bool {
        self.grid.value_at(p_world) == Some(FREE)
    }

    /// True when the point lies in a wall cell.
    pub fn is_wall(&self, p_world: Point2<f64>) -> bool {
        self.grid.value_at(p_world) == Some(WALL)
    }

    /// True when a disc of `radius_m` centred at the point overlaps no cell that is not free
    /// (off-grid counts as not free): where a round robot may stand.
    pub fn disc_is_free(&self, centre_world: Point2<f64>, radius_m: f64) -> bool {
        let geo = self.grid.geometry();
        let c = geo.cell_coords(centre_world);
        let r = radius_m / geo.res_m_per_cell();
        if !(c.x.is_finite() && c.y.is_finite() && r.is_finite()) {
            return false;
        }
        let (w, h) = (i64::from(geo.width()), i64::from(geo.height()));
        let r2 = r * r;
        for row in (c.y - r).floor() as i64..=(c.y + r).floor() as i64 {
            for col in (c.x - r).floor() as i64..=(c.x + r).floor() as i64 {
                // Distance from the centre to the nearest point of the cell's square.
                let dx = (col as f64 - c.x).max(0.0).max(c.x - (col as f64 + 1.0));
                let dy = (row as f64 - c.y).max(0.0).max(c.y - (row as f64 + 1.0));
                if dx * dx + dy * dy >= r2 {
                    continue;
                }
                let inside = col >= 0 && row >= 0 && col < w && row < h;
                if !inside || self.grid.get(col as u32, row as u32) != Some(FREE) {
                    return false;
                }
            }
        }
        true
    }

    /// Area of all free cells, square metres.
    pub fn free_area_m2(&self) -> f64 {
        let n = self.grid.cells().iter().filter(|v| **v == FREE).count();
        n as f64 * self.res_m_per_cell().powi(2)
    }

    /// Area of the free cells reachable from the start, square metres.
    pub fn reachable_area_m2(&self) -> f64 {
        self.reachable_cells as f64 * self.res_m_per_cell().powi(2)
    }

    /// One flag per grid cell (row-major, like the grid): free and reachable from the start.
    pub fn reachable_mask(&self) -> &[bool] {
        &self.reachable
    }

    /// Number of reachable free cells.
    pub fn reachable_cells(&self) -> usize {
        self.reachable_cells
    }

    /// A uniformly drawn reachable point where a disc of `clearance_m` fits, or `None` after
    /// `attempts` misses (cell centres only, so the result is on the grid's lattice).
    pub fn sample_free_m<R: Rng + ?Sized>(
        &self,
        clearance_m: f64,
        attempts: usize,
        rng: &mut R,
    ) -> Option<Point2<f64>> {
        let geo = self.grid.geometry();
        if geo.is_empty() {
            return None;
        }
        let w = geo.width() as usize;
        for _ in 0..attempts {
            let i = rng.random_range(0..geo.len());
            if !self.reachable[i] {
                continue;
            }
            let p = geo.cell_centre_m((i % w) as i64, (i / w) as i64);
            if self.disc_is_free(p, clearance_m) {
                return Some(p);
            }
        }
        None
    }
}

/// Free cells 4-connected to `start` (none if `start` is not free).
pub fn flood_fill_free(grid: &OccupancyGrid, start: (u32, u32)) -> Vec<bool> {
    let (w, h) = (grid.width() as usize, grid.height() as usize);
    let cells = grid.cells();
    let mut seen = vec![false; cells.len()];
    let Some(s) = grid.geometry().index(start.0, start.1) else {
        return seen;
    };
    if cells[s] != FREE {
        return seen;
    }
    let mut queue = VecDeque::from([s]);
    seen[s] = true;
    while let Some(i) = queue.pop_front() {
        let (c, r) = (i % w, i / w);
        let mut visit = |j: usize| {
            if !seen[j] && cells[j] == FREE {
                seen[j] = true;
                queue.push_back(j);
            }
        };
        if c > 0 {
            visit(i - 1);
        }
        if c + 1 < w {
            visit(i + 1);
        }
        if r > 0 {
            visit(i - w);
        }
        if r + 1 < h {
            visit(i + w);
        }
    }
    seen
}

/// Chebyshev distance in cells from each cell to the nearest non-free cell or the grid's edge
/// (0 on non-free cells), by a multi-source breadth-first search.
fn clearance_cells(grid: &OccupancyGrid) -> Vec<u32> {
    let (w, h) = (grid.width() as usize, grid.height() as usize);
    let seeds = grid.cells().iter().enumerate().filter_map(|(i, &v)| {
        let (c, r) = (i % w, i / w);
        if v != FREE {
            Some((i, 0))
        } else if c == 0 || r == 0 || c + 1 == w || r + 1 == h {
            Some((i, 1))
        } else {
            None
        }
    });
    chebyshev_steps(w, h, seeds, u32::MAX)
}

/// 8-connected steps from the nearest of `seeds` (cell index and its own distance) for every
/// cell of a `w` x `h` grid, by a multi-source breadth-first search that stops spreading at
/// `reach` steps; `u32::MAX` where no seed reaches.
pub(crate) fn chebyshev_steps(
    w: usize,
    h: usize,
    seeds: impl IntoIterator<Item = (usize, u32)>,
    reach: u32,
) -> Vec<u32> {
    let mut dist = vec![u32::MAX; w * h];
    let mut queue = VecDeque::new();
    for (i, d) in seeds {
        dist[i] = d;
        queue.push_back(i);
    }
    while let Some(i) = queue.pop_front() {
        if dist[i] >= reach {
            continue;
        }
        let (c, r) = ((i % w) as i64, (i / w) as i64);
        for (dc, dr) in [
            (-1, -1),
            (0, -1),
            (1, -1),
            (-1, 0),
            (1, 0),
            (-1, 1),
            (0, 1),
            (1, 1),
        ] {
            let (nc, nr) = (c + dc, r + dr);
            if nc < 0 || nr < 0 || nc >= w as i64 || nr >= h as i64 {
                continue;
            }
            let j = nr as usize * w + nc as usize;
            if dist[j] == u32::MAX {
                dist[j] = dist[i] + 1;
                queue.push_back(j);
            }
        }
    }
    dist
}

/// The most open cell of the largest 4-connected free region (lowest index on ties).
fn best_start_cell(grid: &OccupancyGrid) -> Option<(u32, u32)> {
    let (w, h) = (grid.width() as usize, grid.height() as usize);
    let cells = grid.cells();
    // Label the free regions in one pass, each by breadth-first search.
    let mut label = vec![0u32; cells.len()];
    let (mut best_label, mut best_size, mut next) = (0u32, 0usize, 0u32);
    let mut queue = VecDeque::new();
    for s in 0..cells.len() {
        if cells[s] != FREE || label[s] != 0 {
            continue;
        }
        next += 1;
        label[s] = next;
        queue.push_back(s);
        let mut size = 0;
        while let Some(i) = queue.pop_front() {
            size += 1;
            let (c, r) = (i % w, i / w);
            let neighbours = [
                (c > 0).then(|| i - 1),
                (c + 1 < w).then(|| i + 1),
                (r > 0).then(|| i - w),
                (r + 1 < h).then(|| i + w),
            ];
            for j in neighbours.into_iter().flatten() {
                if cells[j] == FREE && label[j] == 0 {
                    label[j] = next;
                    queue.push_back(j);
                }
            }
        }
        if size > best_size {
            (best_label, best_size) = (next, size);
        }
    }
    if best_size == 0 {
        return None;
    }
    let dist = clearance_cells(grid);
    let mut best: Option<(usize, u32)> = None;
    for (j, &d) in dist.iter().enumerate() {
        if label[j] == best_label && best.is_none_or(|(_, bd)| d > bd) {
            best = Some((j, d));
        }
    }
    best.map(|(i, _)| ((i % w) as u32, (i / w) as u32))
}

#[cfg(test)]
mod tests;
