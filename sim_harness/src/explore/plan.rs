//! Where the robot can drive, and the cost of getting anywhere from where it is.
//!
//! [`Traversability`] inflates occupied cells by the robot's radius plus a margin: a cell is
//! *passable* when it is free and no occupied cell's centre lies within
//! [`PlanOptions::inflation_m`] of its centre (an exact Euclidean distance transform,
//! Felzenszwalb & Huttenlocher 2012, gives every cell its clearance in two linear passes).
//! Unknown cells are not passable, except within [`PlanOptions::unknown_near_robot_m`] of the
//! robot, so that a robot whose own footprint is not mapped yet can still set off. Passable
//! cells within [`PlanOptions::soft_band_m`] of the inflation cost more to cross (up to
//! `1 + soft_weight` times), which keeps paths off walls where there is room.
//!
//! [`Plan`] runs one Dijkstra from the robot's cell over 8-connected passable cells (no
//! diagonal step past an impassable corner), so one pass gives the cost to every frontier;
//! with integer step costs it uses a bucket queue (Dial's algorithm), constant time per cell.
//! Costs are integers, 100 per cell length (141 diagonally), times the soft factor; reported
//! in metres. Hand-written rather than taken from a crate because the search is over a flat
//! grid with flat arrays and wants the whole cost field, not one path.
//!
//! A robot standing in an inflated cell (it happens near walls, with a map that moved) must
//! still get out: from an impassable cell the search may step to any non-occupied neighbour
//! whose clearance is strictly larger, so it climbs out of the inflation by the way that
//! gains clearance, at the highest soft cost, and then goes on normally.
//!
//! Paths come back as map-frame waypoints: the cell chain shortcut by line of sight wherever the straight segment is as far from walls as the cells it replaces,
//! or in the open (beyond the soft band).

use super::frontier::NEIGHBOURS_8;
use super::{CellClass, Thresholds};
use crate::raycast::CellWalk;
use engine::grid::{GridGeometry, OccupancyGrid};
use nalgebra::{Point2, Vector2};

/// Cost of one straight cell step.
const STEP_STRAIGHT: u32 = 100;
/// Cost of one diagonal cell step (100·√2).
const STEP_DIAGONAL: u32 = 141;
/// Marks an unreached cell, or no parent.
const NONE: u32 = u32::MAX;

/// How the planner reads the map.
#[derive(Clone, Debug, PartialEq)]
pub struct PlanOptions {
    /// How cell values are read.
    pub thresholds: Thresholds,
    /// Radius of the robot's footprint (default 0.15 m).
    pub robot_radius_m: f64,
    /// Clearance kept beyond the radius (default 0.1 m): map error and path-following slack.
    pub margin_m: f64,
    /// Width of the band beyond the inflation where steps cost more (default 0.3 m).
    pub soft_band_m: f64,
    /// A step at the inflation's edge costs `1 + soft_weight` times a step in the open, falling
    /// linearly to 1 across the band (default 2).
    pub soft_weight: f64,
    /// Unknown cells within this distance of the robot are passable (default 0.3 m).
    pub unknown_near_robot_m: f64,
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self {
            thresholds: Thresholds::default(),
            robot_radius_m: 0.15,
            margin_m: 0.1,
            soft_band_m: 0.3,
            soft_weight: 2.0,
            unknown_near_robot_m: 0.3,
        }
    }
}

impl PlanOptions {
    /// How far occupied cells are grown: radius plus margin.
    pub fn inflation_m(&self) -> f64 {
        self.robot_radius_m + self.margin_m
    }
}

/// Why there is no plan.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum PlanError {
    /// The robot is not on the grid.
    #[error("the robot at ({x:.2}, {y:.2}) is off the map")]
    StartOffGrid {
        /// Map-frame x.
        x: f64,
        /// Map-frame y.
        y: f64,
    },
}

/// The inflated grid: each cell's class, clearance and step cost factor.
#[derive(Clone, Debug)]
pub struct Traversability {
    geometry: GridGeometry,
    classes: Vec<CellClass>,
    /// Squared distance in cells from the cell's centre to the nearest occupied cell's
    /// (`f32::INFINITY` on a map without any).
    clearance_sq: Vec<f32>,
    /// Free and clear of the inflation.
    passable: Vec<bool>,
    /// Step cost factor in percent (100 in the open).
    factor_pct: Vec<u16>,
    inflation_sq_cells: f32,
    /// Squared clearance beyond which a cell is in the open (inflation plus soft band).
    open_sq_cells: f32,
    max_factor_pct: u16,
}

impl Traversability {
    /// Inflates `grid`'s occupied cells as `options` say.
    pub fn new(grid: &OccupancyGrid, options: &PlanOptions) -> Self {
        let geometry = *grid.geometry();
        let th = &options.thresholds;
        let classes: Vec<CellClass> = grid.cells().iter().map(|&v| th.classify(v)).collect();
        let res = geometry.res_m_per_cell();
        let infl = (options.inflation_m() / res).max(0.0);
        let band = (options.soft_band_m / res).max(0.0);
        let (w, h) = (geometry.width() as usize, geometry.height() as usize);
        let clearance_sq = clearance_sq_cells(&classes, w, h, (infl + band).ceil() as usize + 1);
        let weight = options.soft_weight.clamp(0.0, 100.0);
        let max_factor_pct = (100.0 * (1.0 + weight)).round() as u16;
        let inflation_sq_cells = (infl * infl) as f32;
        let mut passable = Vec::with_capacity(classes.len());
        let mut factor_pct = Vec::with_capacity(classes.len());
        let open_sq_cells = ((infl + band) * (infl + band)) as f32;
        for (class, &d2) in classes.iter().zip(&clearance_sq) {
            passable.push(*class == CellClass::Free && d2 > inflation_sq_cells);
            if d2 >= open_sq_cells {
                // In the open (most cells): no square root needed.
                factor_pct.push(100);
                continue;
            }
            let beyond = f64::from(d2).sqrt() - infl;
            let soft = if band > 0.0 && beyond < band {
                weight * (1.0 - beyond.max(0.0) / band)
            } else {
                0.0
            };
            factor_pct.push((100.0 * (1.0 + soft)).round() as u16);
        }
        Self {
            geometry,
            classes,
            clearance_sq,
            passable,
            factor_pct,
            inflation_sq_cells,
            open_sq_cells,
            max_factor_pct,
        }
    }

    /// The grid's geometry.
    pub fn geometry(&self) -> &GridGeometry {
        &self.geometry
    }

    /// True when the cell is free and clear of the inflation (false off the grid).
    pub fn is_passable(&self, col: u32, row: u32) -> bool {
        self.geometry
            .index(col, row)
            .is_some_and(|i| self.passable[i])
    }

    /// Distance from the cell's centre to the nearest occupied cell's centre (infinite on a
    /// map with none).
    pub fn clearance_m(&self, col: u32, row: u32) -> Option<f64> {
        let i = self.geometry.index(col, row)?;
        Some(f64::from(self.clearance_sq[i]).sqrt() * self.geometry.res_m_per_cell())
    }
}

/// The cost to go from the robot to every cell it can reach.
#[derive(Clone, Debug)]
pub struct Plan {
    trav: Traversability,
    cost: Vec<u32>,
    parent: Vec<u32>,
    start: (u32, u32),
    start_m: Point2<f64>,
}

impl Plan {
    /// Inflates `grid` and searches from `start_m` (map frame).
    pub fn new(
        grid: &OccupancyGrid,
        start_m: Point2<f64>,
        options: &PlanOptions,
    ) -> Result<Self, PlanError> {
        Self::from_traversability(Traversability::new(grid, options), start_m, options)
    }

    /// Searches from `start_m` over an inflated grid.
    pub fn from_traversability(
        trav: Traversability,
        start_m: Point2<f64>,
        options: &PlanOptions,
    ) -> Result<Self, PlanError> {
        let geo = trav.geometry;
        let (sc, sr) = geo.cell_of(start_m).ok_or(PlanError::StartOffGrid {
            x: start_m.x,
            y: start_m.y,
        })?;
        let (w, h) = (geo.width() as usize, geo.height() as usize);
        let n = w * h;
        let start = sr as usize * w + sc as usize;
        // This search's step cost factor per cell, zero where it may not go: the map's
        // passable cells, plus unknown ones near the robot. One array for both, so a
        // neighbour costs one read (factors are at least 100, never zero).
        let mut step: Vec<u16> = trav
            .passable
            .iter()
            .zip(&trav.factor_pct)
            .map(|(&p, &f)| if p { f } else { 0 })
            .collect();
        let unknown_r = (options.unknown_near_robot_m / geo.res_m_per_cell()).max(0.0);
        let k = unknown_r.floor() as i64;
        for dr in -k..=k {
            for dc in -k..=k {
                let (c, r) = (i64::from(sc) + dc, i64::from(sr) + dr);
                let inside = c >= 0 && r >= 0 && c < w as i64 && r < h as i64;
                if !inside || ((dc * dc + dr * dr) as f64) > unknown_r * unknown_r {
                    continue;
                }
                let j = r as usize * w + c as usize;
                if trav.classes[j] == CellClass::Unknown
                    && trav.clearance_sq[j] > trav.inflation_sq_cells
                {
                    step[j] = trav.factor_pct[j];
                }
            }
        }
        let pass = |i: usize| step[i] != 0;
        let mut cost = vec![NONE; n];
        let mut parent = vec![NONE; n];
        // Dial's algorithm: integer costs, every step at most `max_step`, so a ring of
        // `max_step + 1` buckets holds everything queued.
        let max_step = STEP_DIAGONAL * u32::from(trav.max_factor_pct) / 100;
        // A power of two, so that a bucket is a mask away rather than a division; any size
        // of at least `max_step + 1` gives the same order.
        let ring = (max_step as usize + 1).next_power_of_two();
        let mask = ring - 1;
        let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); ring];
        let mut pending = 1usize;
        cost[start] = 0;
        buckets[0].push(start as u32);
        // Each neighbour as linear offsets: of the cell itself, and of the two cells a
        // diagonal step passes (the cell beside along the row, and along the column).
        let wi = w as isize;
        let moves = NEIGHBOURS_8.map(|(dc, dr)| {
            let diagonal = dc != 0 && dr != 0;
            let base = if diagonal {
                STEP_DIAGONAL
            } else {
                STEP_STRAIGHT
            };
            (
                dc,
                dr,
                dr as isize * wi + dc as isize,
                dc as isize,
                dr as isize * wi,
                diagonal,
                base,
            )
        });
        // Cell indices fit u32 (the buckets hold them so): a 32-bit division per cell.
        let (wu, hu) = (w as u32, h as u32);
        let mut d = 0u32;
        while pending > 0 && d != NONE {
            let slot = d as usize & mask;
            while let Some(u) = buckets[slot].pop() {
                pending -= 1;
                let u = u as usize;
                if cost[u] != d {
                    continue; // Superseded by a cheaper way in.
                }
                let (c, r) = (i64::from(u as u32 % wu), i64::from(u as u32 / wu));
                // Away from the edges no neighbour can be off the grid.
                let interior = c > 0 && r > 0 && c + 1 < i64::from(wu) && r + 1 < i64::from(hu);
                let escaping = !pass(u);
                for &(dc, dr, off, beside, above, diagonal, base) in &moves {
                    if !interior {
                        let (nc, nr) = (c + dc, r + dr);
                        if nc < 0 || nr < 0 || nc >= i64::from(wu) || nr >= i64::from(hu) {
                            continue;
                        }
                    }
                    let at = |o: isize| (u as isize + o) as usize;
                    let v = at(off);
                    let factor = if escaping {
                        // Only uphill in clearance, never into a wall.
                        let uphill = trav.classes[v] != CellClass::Occupied
                            && trav.clearance_sq[v] > trav.clearance_sq[u];
                        if !(pass(v) || uphill) {
                            continue;
                        }
                        trav.max_factor_pct
                    } else {
                        let f = step[v];
                        // No diagonal step past an impassable corner.
                        if f == 0 || (diagonal && !(pass(at(beside)) && pass(at(above)))) {
                            continue;
                        }
                        f
                    };
                    let nd = d.saturating_add(base * u32::from(factor) / 100);
                    if nd < cost[v] {
                        cost[v] = nd;
                        parent[v] = u as u32;
                        buckets[nd as usize & mask].push(v as u32);
                        pending += 1;
                    }
                }
            }
            d += 1;
        }
        Ok(Self {
            trav,
            cost,
            parent,
            start: (sc, sr),
            start_m,
        })
    }

    /// The grid's geometry.
    pub fn geometry(&self) -> &GridGeometry {
        &self.trav.geometry
    }

    /// The inflated grid the plan was made on.
    pub fn traversability(&self) -> &Traversability {
        &self.trav
    }

    /// The robot's cell.
    pub fn start_cell(&self) -> (u32, u32) {
        self.start
    }

    /// Cost to go to a cell in metres (path length weighted by the soft band), or `None` if
    /// it cannot be reached.
    pub fn cost_m(&self, col: u32, row: u32) -> Option<f64> {
        let i = self.trav.geometry.index(col, row)?;
        let c = self.cost[i];
        (c != NONE)
            .then(|| f64::from(c) / f64::from(STEP_STRAIGHT) * self.trav.geometry.res_m_per_cell())
    }

    /// True when a cell is a place to stop: reached, and passable (not merely escaped through).
    pub fn is_goal_cell(&self, col: u32, row: u32) -> bool {
        self.trav.is_passable(col, row) && self.cost_m(col, row).is_some()
    }

    /// Simplified map-frame waypoints from the robot to the centre of the cell holding
    /// `goal_m`: the robot's position first, the goal's cell centre last. `None` if the goal
    /// is off the grid or unreachable.
    pub fn path_to(&self, goal_m: Point2<f64>) -> Option<Vec<Point2<f64>>> {
        let (c, r) = self.trav.geometry.cell_of(goal_m)?;
        self.path_to_cell(c, r)
    }

    /// Like [`path_to`](Self::path_to), to a cell.
    pub fn path_to_cell(&self, col: u32, row: u32) -> Option<Vec<Point2<f64>>> {
        let geo = &self.trav.geometry;
        let goal = geo.index(col, row)?;
        if self.cost[goal] == NONE {
            return None;
        }
        let mut chain = vec![goal];
        let mut i = goal;
        while self.parent[i] != NONE {
            i = self.parent[i] as usize;
            chain.push(i);
            if chain.len() > self.cost.len() {
                return None; // A cycle cannot happen; refuse rather than loop.
            }
        }
        chain.reverse();
        let kept = self.simplify(&chain);
        let w = geo.width() as usize;
        let mut out: Vec<Point2<f64>> = kept
            .iter()
            .map(|&i| geo.cell_centre_m((i % w) as i64, (i / w) as i64))
            .collect();
        if let Some(first) = out.first_mut() {
            *first = self.start_m;
        }
        if out.len() == 1 {
            out.push(geo.cell_centre_m(i64::from(col), i64::from(row)));
        }
        Some(out)
    }

    /// The cells of `chain` kept as waypoints: from each kept cell, the farthest cell of the
    /// chain in line of sight (galloping, then bisecting, so a few checks per waypoint).
    fn simplify(&self, chain: &[usize]) -> Vec<usize> {
        let n = chain.len();
        if n <= 2 {
            return chain.to_vec();
        }
        let visible = |a: usize, b: usize| {
            let min_clear = chain[a..=b]
                .iter()
                .map(|&i| self.trav.clearance_sq[i])
                .fold(f32::INFINITY, f32::min);
            // One cell of slack: a walk along a diagonal crosses the cells beside it.
            let needed = (min_clear.min(self.trav.open_sq_cells).sqrt() - 1.0).max(0.0);
            self.line_of_sight(chain[a], chain[b], needed * needed)
        };
        let mut kept = vec![chain[0]];
        let mut a = 0;
        while a + 1 < n {
            let (mut good, mut bad) = (a + 1, n);
            let mut step = 2;
            while good + 1 < n {
                let b = (a + step).min(n - 1);
                if visible(a, b) {
                    good = b;
                    step *= 2;
                } else {
                    bad = b;
                    break;
                }
            }
            while bad - good > 1 {
                let mid = good + (bad - good) / 2;
                if visible(a, mid) {
                    good = mid;
                } else {
                    bad = mid;
                }
            }
            kept.push(chain[good]);
            a = good;
        }
        kept
    }

    /// True when every cell the segment between two cell centres crosses was reached and is
    /// at least `min_clearance_sq` from walls.
    fn line_of_sight(&self, from: usize, to: usize, min_clearance_sq: f32) -> bool {
        let w = self.trav.geometry.width() as usize;
        let h = self.trav.geometry.height() as usize;
        let p = |i: usize| Point2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
        let (a, b) = (p(from), p(to));
        let d: Vector2<f64> = b - a;
        let len = d.norm();
        if len == 0.0 {
            return true;
        }
        CellWalk::new(a, d / len, len).all(|cell| {
            let inside = cell.col >= 0
                && cell.row >= 0
                && (cell.col as usize) < w
                && (cell.row as usize) < h;
            inside && {
                let i = cell.row as usize * w + cell.col as usize;
                self.cost[i] != NONE && self.trav.clearance_sq[i] >= min_clearance_sq
            }
        })
    }
}

/// Like [`distance_transform_sq`], but computed only over the occupied cells' bounding box
/// grown by `margin` cells: beyond it every cell is at least `margin` from any wall and gets
/// infinity, which no threshold of the planner tells apart from the true value (the margin
/// covers the inflation and the soft band). On a map that is mostly unexplored, this is most
/// of the saving.
fn clearance_sq_cells(classes: &[CellClass], w: usize, h: usize, margin: usize) -> Vec<f32> {
    let mut out = vec![f32::INFINITY; w * h];
    if w == 0 {
        return out;
    }
    // Bounds of the occupied cells, a row at a time (a search from each end of the row).
    let mut bounds: Option<(usize, usize, usize, usize)> = None;
    for (r, row) in classes.chunks_exact(w).enumerate() {
        let occupied = |c: &CellClass| *c == CellClass::Occupied;
        let (Some(first), Some(last)) = (
            row.iter().position(occupied),
            row.iter().rposition(occupied),
        ) else {
            continue;
        };
        bounds = Some(match bounds {
            None => (first, r, last, r),
            Some((c0, r0, c1, r1)) => (c0.min(first), r0, c1.max(last), r1.max(r)),
        });
    }
    let Some((c0, r0, c1, r1)) = bounds else {
        return out;
    };
    let (c0, r0) = (c0.saturating_sub(margin), r0.saturating_sub(margin));
    let (c1, r1) = ((c1 + margin).min(w - 1), (r1 + margin).min(h - 1));
    distance_transform_window(classes, w, (c0, r0, c1 - c0 + 1, r1 - r0 + 1), &mut out);
    out
}

/// Squared Euclidean distance in cells from each cell's centre to the nearest occupied cell's
/// centre (0 on occupied cells, infinite when there are none).
#[cfg(test)]
fn distance_transform_sq(classes: &[CellClass], w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![f32::INFINITY; w * h];
    distance_transform_window(classes, w, (0, 0, w, h), &mut out);
    out
}

/// No occupied cell in the column (a column distance).
const NO_WALL: u32 = u32::MAX;

/// [`distance_transform_sq`] of the window `(c0, r0, bw, bh)` of a `w`-wide grid, on the
/// window's cells alone, written into the same window of `out`.
fn distance_transform_window(
    classes: &[CellClass],
    w: usize,
    (c0, r0, bw, bh): (usize, usize, usize, usize),
    out: &mut [f32],
) {
    // First pass, along columns: on a binary image it is the distance to the nearest occupied
    // cell of the same column, which two sweeps over whole rows give (row-major, so
    // cache-friendly, unlike walking each column).
    let mut col_dist = vec![NO_WALL; bw * bh];
    for r in 0..bh {
        let src = &classes[(r0 + r) * w + c0..(r0 + r) * w + c0 + bw];
        let (done, rest) = col_dist.split_at_mut(r * bw);
        let row = &mut rest[..bw];
        let above = done.get(done.len().saturating_sub(bw)..).filter(|_| r > 0);
        for (c, (d, class)) in row.iter_mut().zip(src).enumerate() {
            *d = if *class == CellClass::Occupied {
                0
            } else {
                above.map_or(NO_WALL, |a| a[c].saturating_add(1))
            };
        }
    }
    for r in (0..bh.saturating_sub(1)).rev() {
        let (row, below) = col_dist[r * bw..(r + 2) * bw].split_at_mut(bw);
        for (d, b) in row.iter_mut().zip(below.iter()) {
            *d = (*d).min(b.saturating_add(1));
        }
    }
    // Second pass, along rows, on exact integers: no cell is farther than the grid is wide
    // and high, so squares and the envelope's cross products fit i64 with room to spare.
    let mut env = Vec::new();
    for r in 0..bh {
        let start = (r0 + r) * w + c0;
        edt_1d(
            &col_dist[r * bw..(r + 1) * bw],
            &mut out[start..start + bw],
            &mut env,
        );
    }
}

/// A parabola of the lower envelope: rooted at sample `q`, lowest from `from` on (a fraction
/// `num / den`, `den > 0`; `None` for minus infinity).
#[derive(Clone, Copy)]
struct Parabola {
    q: i64,
    from: Option<(i64, i64)>,
}

/// One-dimensional squared distance transform of the column distances `col` (lower envelope
/// of parabolas `(x - q)² + col[q]²` over the samples that are not [`NO_WALL`]),
/// Felzenszwalb & Huttenlocher's, with the intersections kept as exact fractions; infinite
/// everywhere when every sample is `NO_WALL`.
fn edt_1d(col: &[u32], out: &mut [f32], env: &mut Vec<Parabola>) {
    env.clear();
    let f = |q: i64| {
        let d = i64::from(col[q as usize]);
        d * d
    };
    let height = |q: i64| f(q) + q * q;
    for (q, &d) in col.iter().enumerate() {
        if d == NO_WALL {
            continue;
        }
        let q = q as i64;
        let fq = f(q);
        loop {
            let Some(last) = env.last() else {
                env.push(Parabola { q, from: None });
                break;
            };
            // Where the parabolas at `last.q` and `q` cross: num / den.
            let p = last.q;
            let (num, den) = ((fq + q * q) - height(p), 2 * (q - p));
            // At or before where `last` starts to be lowest: `last` is never lowest.
            let hidden = last.from.is_some_and(|(zn, zd)| num * zd <= zn * den);
            if hidden {
                env.pop();
            } else {
                env.push(Parabola {
                    q,
                    from: Some((num, den)),
                });
                break;
            }
        }
    }
    if env.is_empty() {
        out.fill(f32::INFINITY);
        return;
    }
    let mut k = 0;
    for (x, o) in out.iter_mut().enumerate() {
        let x = x as i64;
        while env
            .get(k + 1)
            .and_then(|p| p.from)
            .is_some_and(|(zn, zd)| zn < x * zd)
        {
            k += 1;
        }
        let q = env[k].q;
        let d = x - q;
        *o = (d * d + f(q)) as f32;
    }
}

#[cfg(test)]
mod tests;
