//! Measuring a swarm against ground truth: coverage, map accuracy and transform errors.
//!
//! Frames: the world frame `W` is the truth's; agent `k`'s map frame is its robot's start pose,
//! so `world_from_map_k` is where robot `k` started, and the true `k_map_from_j_map` is
//! `world_from_map_k⁻¹ · world_from_map_j`. Everything here is pure: grids and transforms in,
//! numbers out.

use crate::world::{FREE, WALL, World};
use engine::geometry::{Se2, wrap_angle};
use engine::grid::{OccupancyGrid, UNKNOWN};
use nalgebra::{Point2, Vector2};
use std::sync::Arc;

/// A cell value at or above this is occupied in a map being scored (as the engine reads it).
pub const OCCUPIED_FROM: i8 = 65;
/// A known cell value below this is free.
pub const FREE_BELOW: i8 = 25;

/// Share (0..=1) of the world's reachable free cells that `grid` (whose map frame sits at
/// `world_from_map`) knows, looking at every `stride`-th cell along both axes. The paper's
/// coverage: how much of the free space has been seen.
pub fn coverage(world: &World, grid: &OccupancyGrid, world_from_map: &Se2, stride: usize) -> f64 {
    let geo = world.geometry();
    let (w, h) = (geo.width() as usize, geo.height() as usize);
    let stride = stride.max(1);
    let mask = world.reachable_mask();
    // World cell centres into the grid's fractional cells by one affine map, walked along each
    // row: the coverage of every map at every sample reads tens of thousands of points.
    let g = grid.geometry();
    let (gw, gh) = (g.width() as usize, g.height() as usize);
    let grid_from_world =
        g.map_from_grid().inverse() * world_from_map.inverse() * geo.map_from_grid();
    let (rw, rg) = (geo.res_m_per_cell(), g.res_m_per_cell());
    let step = grid_from_world.rotation * Vector2::new(stride as f64 * rw / rg, 0.0);
    let cells = grid.cells();
    let (mut total, mut seen) = (0usize, 0usize);
    for row in (0..h).step_by(stride) {
        let first = grid_from_world * Point2::new(0.5 * rw, (row as f64 + 0.5) * rw);
        let first = first.coords / rg;
        for (k, col) in (0..w).step_by(stride).enumerate() {
            if !mask[row * w + col] {
                continue;
            }
            total += 1;
            let q = first + step * k as f64;
            // Inside, the casts are floors (no call to `floor`).
            if q.x >= 0.0 && q.y >= 0.0 && q.x < gw as f64 && q.y < gh as f64 {
                seen += usize::from(cells[q.y as usize * gw + q.x as usize] >= 0);
            }
        }
    }
    if total == 0 {
        0.0
    } else {
        seen as f64 / total as f64
    }
}

/// Share of the world's reachable cells (every `stride`-th) that some robot's own map knows,
/// each map read in the world through its robot's start.
pub fn team_coverage(
    world: &World,
    starts: &[Se2],
    locals: &[Option<Arc<OccupancyGrid>>],
    stride: usize,
) -> f64 {
    let geo = world.geometry();
    let (w, h) = (geo.width() as usize, geo.height() as usize);
    let mask = world.reachable_mask();
    let frames: Vec<(Se2, &OccupancyGrid)> = starts
        .iter()
        .zip(locals)
        .filter_map(|(start, g)| Some((start.inverse(), g.as_deref()?)))
        .collect();
    let (mut total, mut seen) = (0usize, 0usize);
    for row in (0..h).step_by(stride.max(1)) {
        for col in (0..w).step_by(stride.max(1)) {
            if !mask[row * w + col] {
                continue;
            }
            total += 1;
            let p = geo.cell_centre_m(col as i64, row as i64);
            if frames
                .iter()
                .any(|(map_from_world, g)| g.value_at(map_from_world * p).is_some_and(|v| v >= 0))
            {
                seen += 1;
            }
        }
    }
    if total == 0 {
        0.0
    } else {
        seen as f64 / total as f64
    }
}

/// How well a map agrees with the world where it claims to know something.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Accuracy {
    /// Known cells of the map that were checked (free or occupied; uncertain ones are not).
    pub checked: usize,
    /// Of those, cells whose class matches the world's within one world cell.
    pub agreeing: usize,
    /// Occupied cells checked.
    pub occupied: usize,
    /// Occupied cells with a wall of the world within one cell.
    pub occupied_agreeing: usize,
}

impl Accuracy {
    /// Share of agreeing cells, 0..=1 (1 when nothing was checked).
    pub fn agreement(&self) -> f64 {
        ratio(self.agreeing, self.checked)
    }

    /// Share of occupied cells that lie on a wall, 0..=1.
    pub fn occupied_agreement(&self) -> f64 {
        ratio(self.occupied_agreeing, self.occupied)
    }
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 { 1.0 } else { a as f64 / b as f64 }
}

/// Occupied/free agreement of `grid` (map frame at `world_from_map`) with the world. A cell
/// counts as agreeing when the world holds its class (wall for occupied, free for free) at its
/// centre or at one of the eight points a world cell away: a wall is one cell thick, and a
/// mapped wall may sit on either side of the true face. Every `stride`-th cell is checked.
pub fn accuracy(
    world: &World,
    grid: &OccupancyGrid,
    world_from_map: &Se2,
    stride: usize,
) -> Accuracy {
    let geo = grid.geometry();
    let (w, h) = (geo.width() as usize, geo.height() as usize);
    let stride = stride.max(1);
    let step = world.res_m_per_cell();
    let cells = grid.cells();
    let mut acc = Accuracy::default();
    for row in (0..h).step_by(stride) {
        for col in (0..w).step_by(stride) {
            let v = cells[row * w + col];
            let occupied = v >= OCCUPIED_FROM;
            if !(occupied || (0..FREE_BELOW).contains(&v)) {
                continue;
            }
            let p = world_from_map * geo.cell_centre_m(col as i64, row as i64);
            let want = if occupied { WALL } else { FREE };
            let near = |dx: f64, dy: f64| {
                world
                    .grid()
                    .value_at(Point2::new(p.x + dx * step, p.y + dy * step))
                    == Some(want)
            };
            let agrees = near(0.0, 0.0)
                || [-1.0, 0.0, 1.0]
                    .iter()
                    .any(|&dx| [-1.0, 0.0, 1.0].iter().any(|&dy| near(dx, dy)));
            acc.checked += 1;
            acc.agreeing += usize::from(agrees);
            if occupied {
                acc.occupied += 1;
                acc.occupied_agreeing += usize::from(agrees);
            }
        }
    }
    acc
}

/// What two robots' own maps both know, each in its true place: the area of `a`'s known cells
/// whose centres fall on known cells of `b` (square metres), and that as a share of the
/// smaller map's known area. Every `stride`-th cell of `a` each way is checked.
pub fn known_overlap(
    a: &OccupancyGrid,
    world_from_a: &Se2,
    b: &OccupancyGrid,
    world_from_b: &Se2,
    stride: usize,
) -> (f64, f64) {
    let (ga, gb) = (a.geometry(), b.geometry());
    let (w, h) = (ga.width() as usize, ga.height() as usize);
    let stride = stride.max(1);
    let b_from_a = world_from_b.inverse() * world_from_a;
    let (cells_a, cells_b) = (a.cells(), b.cells());
    let mut both = 0usize;
    for row in (0..h).step_by(stride) {
        for col in (0..w).step_by(stride) {
            if cells_a[row * w + col] == UNKNOWN {
                continue;
            }
            let p = b_from_a * ga.cell_centre_m(col as i64, row as i64);
            let known = gb
                .cell_of(p)
                .and_then(|(c, r)| gb.index(c, r))
                .is_some_and(|i| cells_b[i] != UNKNOWN);
            both += usize::from(known);
        }
    }
    let cell_m2 = |g: &engine::grid::GridGeometry| g.res_m_per_cell() * g.res_m_per_cell();
    let area = both as f64 * (stride * stride) as f64 * cell_m2(ga);
    let smaller = (a.known_cells() as f64 * cell_m2(ga)).min(b.known_cells() as f64 * cell_m2(gb));
    let share = if smaller > 0.0 { area / smaller } else { 0.0 };
    (area, share.min(1.0))
}

/// Error of an estimated `a_from_b` against the truth: translation (metres, where the estimate
/// puts `b`'s origin, i.e. the peer's start point) and rotation (degrees, absolute).
pub fn transform_error(estimate: &Se2, truth: &Se2) -> (f64, f64) {
    let dt = (estimate.translation.vector - truth.translation.vector).norm();
    let dth = wrap_angle(estimate.rotation.angle() - truth.rotation.angle())
        .abs()
        .to_degrees();
    (dt, dth)
}

/// Where a robot's own map really lies in the world. Its mapper drew what it saw from where
/// it believed it was, so near the pose it held at one moment the map is the world seen through
/// `world_from_robot · map_from_robot⁻¹` of that moment; a map without drift has one such
/// transform everywhere, its start pose. Built from the robot's path (the mapper's pose and the
/// true one, sampled as it drove), each point of the map read through the pose held nearest it.
#[derive(Clone, Debug)]
pub struct Drift {
    /// Per pose: its position in the map frame and in the world, and its `world_from_map`.
    poses: Vec<(Point2<f64>, Point2<f64>, Se2)>,
    by_map: Nearest,
    by_world: Nearest,
}

/// For every square of [`NEAREST_CELL_M`] over some points' extent (plus
/// [`NEAREST_MARGIN_M`]), the point nearest its centre, by two raster sweeps from each point's
/// own square (an approximate Voronoi diagram: good to about a square); outside, the nearest
/// square's. A lookup is one index, whatever the number of points.
#[derive(Clone, Debug)]
struct Nearest {
    origin: Point2<f64>,
    cols: usize,
    rows: usize,
    index: Vec<u32>,
}

/// Side of a square of [`Nearest`], metres.
const NEAREST_CELL_M: f64 = 1.0;
/// How far beyond the points [`Nearest`] reaches, metres (about a lidar's range).
const NEAREST_MARGIN_M: f64 = 12.0;

impl Nearest {
    /// Over `points` (at least one).
    fn new(points: &[Point2<f64>]) -> Self {
        let (mut lo, mut hi) = (points[0], points[0]);
        for p in points {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let margin = Vector2::new(NEAREST_MARGIN_M, NEAREST_MARGIN_M);
        let origin = lo - margin;
        let size = hi - lo + margin * 2.0;
        let cols = (size.x / NEAREST_CELL_M).ceil() as usize + 1;
        let rows = (size.y / NEAREST_CELL_M).ceil() as usize + 1;
        let centre = |c: usize, r: usize| {
            origin + Vector2::new(c as f64 + 0.5, r as f64 + 0.5) * NEAREST_CELL_M
        };
        let mut index = vec![u32::MAX; cols * rows];
        let mut best = vec![f64::INFINITY; cols * rows];
        let mut grid = Self {
            origin,
            cols,
            rows,
            index: Vec::new(),
        };
        for (i, p) in points.iter().enumerate() {
            let k = grid.cell(*p);
            let (c, r) = (k % cols, k / cols);
            let d = (centre(c, r) - p).norm_squared();
            if d < best[k] {
                best[k] = d;
                index[k] = i as u32;
            }
        }
        // Forward and backward sweeps, each taking a neighbour's point when it is nearer.
        let mut relax = |c: usize, r: usize, nc: i64, nr: i64, index: &mut Vec<u32>| {
            if nc < 0 || nr < 0 || nc >= cols as i64 || nr >= rows as i64 {
                return;
            }
            let j = index[nr as usize * cols + nc as usize];
            if j == u32::MAX {
                return;
            }
            let k = r * cols + c;
            let d = (centre(c, r) - points[j as usize]).norm_squared();
            if d < best[k] {
                best[k] = d;
                index[k] = j;
            }
        };
        for r in 0..rows {
            for c in 0..cols {
                let (ci, ri) = (c as i64, r as i64);
                for (dc, dr) in [(-1, 0), (0, -1), (-1, -1), (1, -1)] {
                    relax(c, r, ci + dc, ri + dr, &mut index);
                }
            }
        }
        for r in (0..rows).rev() {
            for c in (0..cols).rev() {
                let (ci, ri) = (c as i64, r as i64);
                for (dc, dr) in [(1, 0), (0, 1), (1, 1), (-1, 1)] {
                    relax(c, r, ci + dc, ri + dr, &mut index);
                }
            }
        }
        grid.index = index;
        grid
    }

    /// The square holding `p`, clamped to the extent.
    fn cell(&self, p: Point2<f64>) -> usize {
        let d = (p - self.origin) / NEAREST_CELL_M;
        let c = d.x.floor().max(0.0).min((self.cols - 1) as f64) as usize;
        let r = d.y.floor().max(0.0).min((self.rows - 1) as f64) as usize;
        r * self.cols + c
    }

    /// The point nearest `p` (as the sweeps found it).
    fn nearest(&self, p: Point2<f64>) -> usize {
        self.index[self.cell(p)] as usize
    }
}

impl Drift {
    /// From the robot's start (its map frame) and its path as `(map_from_robot,
    /// world_from_robot)` pairs; with no path, the map is rigid at its start.
    pub fn new(world_from_start: &Se2, path: &[(Se2, Se2)]) -> Self {
        let mut poses: Vec<(Point2<f64>, Point2<f64>, Se2)> = path
            .iter()
            .map(|(m, w)| {
                (
                    Point2::from(m.translation.vector),
                    Point2::from(w.translation.vector),
                    w * m.inverse(),
                )
            })
            .collect();
        if poses.is_empty() {
            poses.push((
                Point2::origin(),
                Point2::from(world_from_start.translation.vector),
                *world_from_start,
            ));
        }
        let in_map: Vec<Point2<f64>> = poses.iter().map(|p| p.0).collect();
        let in_world: Vec<Point2<f64>> = poses.iter().map(|p| p.1).collect();
        let (by_map, by_world) = (Nearest::new(&in_map), Nearest::new(&in_world));
        Self {
            poses,
            by_map,
            by_world,
        }
    }

    /// `world_from_map` where the map shows point `p` (map frame).
    pub fn world_from_map_at(&self, p: Point2<f64>) -> Se2 {
        self.poses[self.by_map.nearest(p)].2
    }

    /// `map_from_world` where the world has point `x`.
    pub fn map_from_world_at(&self, x: Point2<f64>) -> Se2 {
        self.poses[self.by_world.nearest(x)].2.inverse()
    }
}

/// Error of an estimated placement of map `b` in map `a` (`a_from_b(p)`: the rigid transform
/// that carries `b` near its point `p`, one transform for a rigid placement, a warp's local
/// one for a map that bends) where the two maps overlap, each read through its drift: over
/// known cells of `b` (about `samples` of them, evenly spread) whose content lies where `a`
/// knows cells, or that the estimate lays on cells `a` knows, the mean distance between where
/// the estimate puts each and where `a` shows the same place (metres), and the mean turn
/// between the estimate and the local true relation (degrees). `None` when they overlap on
/// fewer than ten of the cells read. A cell's true place is read through the robot's pose
/// nearest it ([`Drift`]), a proxy for the poses that mapped it: good to the drift between
/// nearby poses. With drift, this is the error that matters: a placement right where the maps
/// overlap can be metres off at a peer's start.
pub fn overlap_error(
    a_from_b: &dyn Fn(Point2<f64>) -> Se2,
    a: &OccupancyGrid,
    drift_a: &Drift,
    b: &OccupancyGrid,
    drift_b: &Drift,
    samples: usize,
) -> Option<(f64, f64)> {
    let gb = b.geometry();
    let ga = a.geometry();
    let (w, h) = (gb.width() as usize, gb.height() as usize);
    // About four probes a sample: known cells are a share of the grid.
    let stride = ((w * h) as f64 / (4 * samples.max(1)) as f64)
        .sqrt()
        .floor()
        .max(1.0) as usize;
    let (mut n, mut sum_m, mut sum_deg) = (0usize, 0.0, 0.0);
    for row in (stride / 2..h).step_by(stride) {
        for col in (stride / 2..w).step_by(stride) {
            if b.cells()[row * w + col] == UNKNOWN {
                continue;
            }
            let p = gb.cell_centre_m(col as i64, row as i64);
            let estimate = a_from_b(p);
            let world_from_b = drift_b.world_from_map_at(p);
            let x = world_from_b * p;
            let a_from_world = drift_a.map_from_world_at(x);
            let q = a_from_world * x;
            let knows = |at: Point2<f64>| {
                ga.cell_of(at)
                    .and_then(|(c, r)| ga.index(c, r))
                    .is_some_and(|i| a.cells()[i] != UNKNOWN)
            };
            // Where the maps overlap in truth, or where the estimate says they do: a map placed
            // onto cells it truly shares nothing with is wrong there.
            if !(knows(q) || knows(estimate * p)) {
                continue;
            }
            let truth = a_from_world * world_from_b;
            n += 1;
            sum_m += (estimate * p - q).norm();
            sum_deg += wrap_angle(estimate.rotation.angle() - truth.rotation.angle())
                .abs()
                .to_degrees();
        }
    }
    (n >= MIN_OVERLAP_SAMPLES).then(|| (sum_m / n as f64, sum_deg / n as f64))
}

/// Fewest overlapping cells read for an overlap error: a handful of cells that a sliver of
/// overlap gives says more of the drift model than of the placement.
const MIN_OVERLAP_SAMPLES: usize = 10;

/// Distance from every world cell to the nearest wall, in cells (up to [`WALL_REACH`]; farther
/// reads as beyond), for scoring walls of maps against the world's.
#[derive(Clone, Debug)]
pub struct WallDistance {
    geometry: engine::grid::GridGeometry,
    cells: Vec<u32>,
}

/// Farthest wall distance kept, cells.
pub const WALL_REACH: u32 = 12;

impl WallDistance {
    /// Breadth-first from the world's walls (8-connected steps; a step counts one cell).
    pub fn new(world: &World) -> Self {
        let grid = world.grid();
        let geometry = *grid.geometry();
        let walls = grid
            .cells()
            .iter()
            .enumerate()
            .filter(|(_, v)| **v == WALL)
            .map(|(i, _)| (i, 0));
        let cells = crate::world::chebyshev_steps(
            geometry.width() as usize,
            geometry.height() as usize,
            walls,
            WALL_REACH,
        );
        Self { geometry, cells }
    }

    /// Cells from world point `p` to the nearest wall (`u32::MAX` beyond reach or outside).
    fn at(&self, p: Point2<f64>) -> u32 {
        self.geometry
            .cell_of(p)
            .and_then(|(c, r)| self.geometry.index(c, r))
            .map_or(u32::MAX, |i| self.cells[i])
    }
}

/// How sharp a map's walls are against the world, window by window.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LocalWalls {
    /// Wall cells scored.
    pub walls: usize,
    /// Of those, within one cell of a wall of the world after their window's best fit.
    pub on_wall: usize,
    /// Of those, off every wall but two to six cells from one: a wall mapped twice, side by
    /// side with where it is.
    pub doubled: usize,
}

impl LocalWalls {
    /// Share of walls on a wall of the world (1 when there are none).
    pub fn accuracy(&self) -> f64 {
        ratio(self.on_wall, self.walls)
    }

    /// Share of walls that double a wall of the world (0 when there are none).
    pub fn doubled_share(&self) -> f64 {
        if self.walls == 0 {
            0.0
        } else {
            self.doubled as f64 / self.walls as f64
        }
    }
}

/// Side of the windows of [`local_walls`], metres.
pub const WALL_WINDOW_M: f64 = 10.0;

/// The local wall accuracy of `grid` (a map in a frame that `drift` places in the world; its
/// own robot's map frame, whose drift it shares): its walls in windows of [`WALL_WINDOW_M`],
/// each window fitted rigidly to the world on its own (the best of shifts within 5 cells and
/// turns within 2 degrees of where `drift` puts the window's centre, by walls on walls), then
/// scored. Drift bends a map as a whole; what a window shows is whether its walls are sharp
/// (on a wall) or doubled (a band beside one), whatever the bend around it.
pub fn local_walls(grid: &OccupancyGrid, drift: &Drift, distance: &WallDistance) -> LocalWalls {
    let g = grid.geometry();
    let (w, h) = (g.width() as usize, g.height() as usize);
    let side = ((WALL_WINDOW_M / g.res_m_per_cell()).round() as usize).max(1);
    let res_world = distance.geometry.res_m_per_cell();
    let mut out = LocalWalls::default();
    for r0 in (0..h).step_by(side) {
        for c0 in (0..w).step_by(side) {
            let walls: Vec<Point2<f64>> = (r0..(r0 + side).min(h))
                .flat_map(|r| (c0..(c0 + side).min(w)).map(move |c| (c, r)))
                .filter(|&(c, r)| grid.cells()[r * w + c] >= OCCUPIED_FROM)
                .map(|(c, r)| g.cell_centre_m(c as i64, r as i64))
                .collect();
            if walls.is_empty() {
                continue;
            }
            let centre = Point2::from(
                walls.iter().map(|p| p.coords).sum::<Vector2<f64>>() / walls.len() as f64,
            );
            let start = drift.world_from_map_at(centre);
            // The fit scores a subsample; the count uses every wall.
            let probe: Vec<Point2<f64>> = walls
                .iter()
                .step_by(walls.len().div_ceil(150).max(1))
                .copied()
                .collect();
            let on = |t: &Se2, p: &Point2<f64>| distance.at(t * p) <= 1;
            let mut best = (0usize, start);
            for k in -4i32..=4 {
                let turn = f64::from(k) * 0.5f64.to_radians();
                let at = start * centre;
                let turned = Se2::translation(at.x, at.y)
                    * Se2::rotation(turn)
                    * Se2::translation(-at.x, -at.y)
                    * start;
                for dy in -5i32..=5 {
                    for dx in -5i32..=5 {
                        let t =
                            Se2::translation(f64::from(dx) * res_world, f64::from(dy) * res_world)
                                * turned;
                        let score = probe.iter().filter(|p| on(&t, p)).count();
                        if score > best.0 {
                            best = (score, t);
                        }
                    }
                }
            }
            let t = best.1;
            for p in &walls {
                let d = distance.at(t * p);
                out.walls += 1;
                if d <= 1 {
                    out.on_wall += 1;
                } else if (2..=6).contains(&d) {
                    out.doubled += 1;
                }
            }
        }
    }
    out
}

/// How one agent's view of one peer evolved.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PairTrack {
    /// Simulated time of the first sample at which the placement was correct.
    pub first_merge_s: Option<f64>,
    /// Simulated time of the first sample at which a placement was wrong.
    pub first_false_s: Option<f64>,
    /// The last sampled error, if placed then.
    pub last_error: Option<(f64, f64)>,
    /// Every sample: time, and the error if placed.
    pub samples: Vec<(f64, Option<(f64, f64)>)>,
    /// Simulated time of the first sample at which the placement was wrong where the maps
    /// overlap ([`overlap_error`] beyond the false-merge tolerance).
    pub first_false_overlap_s: Option<f64>,
    /// The last sampled overlap error (metres, degrees), if placed then and overlapping.
    pub last_overlap_error: Option<(f64, f64)>,
    /// The largest overlap error sampled (metres, and degrees at that sample).
    pub worst_overlap_error: Option<(f64, f64)>,
}

/// When a placement counts as correct, and when as a false merge.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tolerance {
    /// Correct: translation error at most this.
    pub correct_m: f64,
    /// Correct: rotation error at most this.
    pub correct_deg: f64,
    /// False merge: translation error above this.
    pub false_m: f64,
    /// False merge: rotation error above this.
    pub false_deg: f64,
}

impl Default for Tolerance {
    /// Correct within 0.25 m and 2°; a false merge beyond 1 m or 5°: a map placed where it
    /// would mislead a robot, not one refined a little late.
    fn default() -> Self {
        Self {
            correct_m: 0.25,
            correct_deg: 2.0,
            false_m: 1.0,
            false_deg: 5.0,
        }
    }
}

impl PairTrack {
    /// Records the placement at `t_s`: the estimate (if placed) against the truth.
    pub fn sample(&mut self, t_s: f64, estimate: Option<&Se2>, truth: &Se2, tol: &Tolerance) {
        let error = estimate.map(|e| transform_error(e, truth));
        if let Some((m, deg)) = error {
            if m <= tol.correct_m && deg <= tol.correct_deg && self.first_merge_s.is_none() {
                self.first_merge_s = Some(t_s);
            }
            if (m > tol.false_m || deg > tol.false_deg) && self.first_false_s.is_none() {
                self.first_false_s = Some(t_s);
            }
        }
        self.last_error = error;
        self.samples.push((t_s, error));
    }

    /// Whether the pair ever held a false merge.
    pub fn ever_false(&self) -> bool {
        self.first_false_s.is_some()
    }

    /// Records the placement's overlap error at `t_s` (`None` when not placed, or placed
    /// where the maps do not overlap).
    pub fn sample_overlap(
        &mut self,
        t_s: f64,
        placed: bool,
        error: Option<(f64, f64)>,
        tol: &Tolerance,
    ) {
        self.last_overlap_error = error.filter(|_| placed);
        if let Some((m, deg)) = self.last_overlap_error {
            if (m > tol.false_m || deg > tol.false_deg) && self.first_false_overlap_s.is_none() {
                self.first_false_overlap_s = Some(t_s);
            }
            if self.worst_overlap_error.is_none_or(|(w, _)| m > w) {
                self.worst_overlap_error = Some((m, deg));
            }
        }
    }

    /// Whether the pair ever held a false merge by the overlap measure.
    pub fn ever_false_overlap(&self) -> bool {
        self.first_false_overlap_s.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use engine::geometry::se2;
    use engine::grid::{GridGeometry, UNKNOWN};

    /// A 4 m x 2 m room (walls one cell thick) at 0.1 m.
    fn room() -> World {
        let geo = GridGeometry::new(40, 20, 0.1, Se2::identity()).unwrap();
        let mut g = OccupancyGrid::filled(geo, FREE);
        for c in 0..40 {
            g.set(c, 0, WALL);
            g.set(c, 19, WALL);
        }
        for r in 0..20 {
            g.set(0, r, WALL);
            g.set(39, r, WALL);
        }
        World::from_map(g).unwrap()
    }

    #[test]
    fn the_truth_itself_covers_everything_and_agrees_everywhere() {
        let world = room();
        let truth = world.grid().clone();
        assert_eq!(coverage(&world, &truth, &Se2::identity(), 1), 1.0);
        let acc = accuracy(&world, &truth, &Se2::identity(), 1);
        assert_eq!(acc.checked, 800);
        assert_eq!(acc.agreement(), 1.0);
        assert_eq!(acc.occupied, 116);
    }

    #[test]
    fn half_a_map_in_its_own_frame_covers_half() {
        let world = room();
        // The left half of the room, in a frame whose origin sits at (1, 0.5) in the world,
        // turned by 90 degrees.
        let world_from_map = se2(1.0, 0.5, std::f64::consts::FRAC_PI_2);
        // Map x in [-1, 2] and y in [-3, 1]: world x in [0, 4], y in [-0.5, 2.5].
        let geo = GridGeometry::new(30, 40, 0.1, se2(-1.0, -3.0, 0.0)).unwrap();
        let mut g = OccupancyGrid::filled(geo, UNKNOWN);
        for r in 0..40u32 {
            for c in 0..30u32 {
                let p = world_from_map * geo.cell_centre_m(i64::from(c), i64::from(r));
                if p.x < 2.0 {
                    g.set(c, r, 0);
                }
            }
        }
        let cov = coverage(&world, &g, &world_from_map, 1);
        // 19 of the 38 free columns.
        assert!((cov - 0.5).abs() < 0.03, "{cov}");
        // The same map put in the wrong place covers less (here: nothing).
        let wrong = se2(1.0, 3.0, std::f64::consts::FRAC_PI_2);
        assert_eq!(coverage(&world, &g, &wrong, 1), 0.0);
    }

    #[test]
    fn known_overlap_is_the_area_both_maps_know_in_their_true_places() {
        // Two 4 m x 4 m maps at 0.1 m, known everywhere.
        let known = |origin| {
            let geo = GridGeometry::new(40, 40, 0.1, origin).unwrap();
            OccupancyGrid::filled(geo, 0)
        };
        let a = known(Se2::identity());
        let b = known(se2(-4.0, -4.0, 0.0));
        // b's cells are at map x, y in [-4, 0]; turned by pi about (1, 0), in the world they
        // are at x in [1, 5], y in [0, 4]: 3 m x 4 m of a's 4 m x 4 m.
        let world_from_b = se2(1.0, 0.0, std::f64::consts::PI);
        let (area, share) = known_overlap(&a, &Se2::identity(), &b, &world_from_b, 1);
        assert!((area - 12.0).abs() < 0.5, "{area}");
        assert!((share - 0.75).abs() < 0.03, "{share}");
        // The same from b's side.
        let (back, _) = known_overlap(&b, &world_from_b, &a, &Se2::identity(), 1);
        assert!((back - area).abs() < 0.5, "{back} against {area}");
        // Placed apart, nothing; and an unknown map shares nothing.
        let apart = se2(20.0, 0.0, 0.0);
        assert_eq!(
            known_overlap(&a, &Se2::identity(), &b, &apart, 1),
            (0.0, 0.0)
        );
        let blank = OccupancyGrid::filled(*a.geometry(), UNKNOWN);
        assert_eq!(
            known_overlap(&a, &Se2::identity(), &blank, &Se2::identity(), 1),
            (0.0, 0.0)
        );
    }

    /// Coverage as the definition reads: each sampled world cell's centre into the map, one
    /// point at a time.
    fn coverage_by_points(
        world: &World,
        grid: &OccupancyGrid,
        world_from_map: &Se2,
        stride: usize,
    ) -> f64 {
        let geo = world.geometry();
        let (w, h) = (geo.width() as usize, geo.height() as usize);
        let mask = world.reachable_mask();
        let (mut total, mut seen) = (0usize, 0usize);
        for row in (0..h).step_by(stride) {
            for col in (0..w).step_by(stride) {
                if mask[row * w + col] {
                    total += 1;
                    let p = world_from_map.inverse() * geo.cell_centre_m(col as i64, row as i64);
                    seen += usize::from(grid.value_at(p).is_some_and(|v| v >= 0));
                }
            }
        }
        seen as f64 / total.max(1) as f64
    }

    #[test]
    fn coverage_walks_the_rows_as_the_points_would_land() {
        let world = room();
        // A map on its own lattice (finer, turned, shifted) knowing a disc of the room.
        let geo = GridGeometry::new(70, 70, 0.07, se2(-2.5, -2.0, 0.4)).unwrap();
        let mut g = OccupancyGrid::filled(geo, UNKNOWN);
        for r in 0..70u32 {
            for c in 0..70u32 {
                if (f64::from(c) - 35.0).hypot(f64::from(r) - 30.0) < 28.0 {
                    g.set(c, r, 0);
                }
            }
        }
        for (x, y, th) in [(1.9, 1.1, 0.3), (2.0, 0.8, -2.0), (0.5, 0.2, 3.0)] {
            for stride in [1, 3] {
                let t = se2(x, y, th);
                let walked = coverage(&world, &g, &t, stride);
                let pointwise = coverage_by_points(&world, &g, &t, stride);
                assert!((walked - pointwise).abs() < 1e-9, "{walked} vs {pointwise}");
                assert!(walked > 0.05, "{walked}");
            }
        }
    }

    #[test]
    fn a_wall_mapped_inside_the_room_is_counted_wrong() {
        let world = room();
        let mut g = world.grid().clone();
        for r in 5..15 {
            g.set(20, r, 100);
        }
        let acc = accuracy(&world, &g, &Se2::identity(), 1);
        assert_eq!(acc.checked - acc.agreeing, 10);
        assert!(acc.occupied_agreement() < 1.0);
    }

    /// A map of `w` x `h` metres at 0.1 m, known in columns from `x0` to `x1` metres.
    fn strip(w: f64, h: f64, x0: f64, x1: f64) -> OccupancyGrid {
        let geo =
            GridGeometry::new((w * 10.0) as u32, (h * 10.0) as u32, 0.1, Se2::identity()).unwrap();
        let mut g = OccupancyGrid::filled(geo, UNKNOWN);
        for c in (x0 * 10.0) as u32..(x1 * 10.0) as u32 {
            for r in 0..geo.height() {
                g.set(c, r, FREE);
            }
        }
        g
    }

    #[test]
    fn overlap_error_is_measured_where_the_maps_overlap_through_their_drift() {
        let a = strip(12.0, 2.0, 8.0, 12.0);
        let b = strip(12.0, 2.0, 0.0, 10.0);
        let rigid = Drift::new(&Se2::identity(), &[]);
        // Rigid maps: the true relation has no error, a shifted one its shift.
        let (m, deg) = overlap_error(&|_| Se2::identity(), &a, &rigid, &b, &rigid, 300).unwrap();
        assert!(m < 1e-9 && deg < 1e-9, "{m} {deg}");
        let (m, _) = overlap_error(&|_| se2(1.0, 0.0, 0.0), &a, &rigid, &b, &rigid, 300).unwrap();
        assert!((m - 1.0).abs() < 1e-9, "{m}");
        // B's mapper drifted sideways 5 cm a metre: near x = 9 its map is 0.45 m off the
        // world, so the start's relation is wrong where the maps overlap and the local one right.
        let path: Vec<(Se2, Se2)> = (0..=20)
            .map(|k| {
                let x = f64::from(k) * 0.5;
                (se2(x, 1.0, 0.0), se2(x, 1.0 + 0.05 * x, 0.0))
            })
            .collect();
        let drifted = Drift::new(&Se2::identity(), &path);
        let (start, _) =
            overlap_error(&|_| Se2::identity(), &a, &rigid, &b, &drifted, 300).unwrap();
        let (local, _) =
            overlap_error(&|_| se2(0.0, 0.45, 0.0), &a, &rigid, &b, &drifted, 300).unwrap();
        assert!(start > 0.35 && local < 0.1, "start {start}, local {local}");
        // Maps that share nothing have no overlap error.
        let far = strip(12.0, 2.0, 0.0, 3.0);
        assert_eq!(
            overlap_error(&|_| Se2::identity(), &a, &rigid, &far, &rigid, 300),
            None
        );
    }

    #[test]
    fn a_pair_track_counts_false_merges_by_the_overlap_measure() {
        let tol = Tolerance::default();
        let mut track = PairTrack::default();
        track.sample_overlap(1.0, true, Some((0.3, 1.0)), &tol);
        assert!(!track.ever_false_overlap());
        track.sample_overlap(2.0, false, Some((3.0, 1.0)), &tol);
        assert!(!track.ever_false_overlap(), "not placed: nothing held");
        track.sample_overlap(3.0, true, Some((0.2, 6.0)), &tol);
        assert_eq!(track.first_false_overlap_s, Some(3.0));
        assert_eq!(track.worst_overlap_error, Some((0.3, 1.0)));
        assert_eq!(track.last_overlap_error, Some((0.2, 6.0)));
    }

    #[test]
    fn local_walls_are_sharp_where_a_window_fits_and_doubled_beside_a_wall() {
        let world = room();
        let distance = WallDistance::new(&world);
        let rigid = Drift::new(&Se2::identity(), &[]);
        let exact = local_walls(world.grid(), &rigid, &distance);
        assert_eq!((exact.accuracy(), exact.doubled_share()), (1.0, 0.0));
        // A map 0.3 m off where its drift says it is: the window's own fit finds it.
        let off = Drift::new(&se2(0.3, 0.0, 0.0), &[]);
        assert_eq!(local_walls(world.grid(), &off, &distance).accuracy(), 1.0);
        // The bottom wall mapped a second time 0.4 m in: a doubled wall.
        let mut twice = world.grid().clone();
        for c in 1..39 {
            twice.set(c, 4, WALL);
        }
        let scored = local_walls(&twice, &rigid, &distance);
        // All but the ends, which touch the side walls.
        assert_eq!(scored.doubled, 36);
        assert!(scored.accuracy() < 0.8, "{scored:?}");
    }

    #[test]
    fn the_nearest_point_is_found_to_within_a_square() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let points: Vec<Point2<f64>> = (0..200)
            .map(|_| Point2::new(rng.random_range(-20.0..30.0), rng.random_range(-5.0..15.0)))
            .collect();
        let grid = Nearest::new(&points);
        for _ in 0..500 {
            let q = Point2::new(rng.random_range(-30.0..40.0), rng.random_range(-15.0..25.0));
            let truth = points
                .iter()
                .map(|p| (p - q).norm())
                .fold(f64::INFINITY, f64::min);
            let found = (points[grid.nearest(q)] - q).norm();
            assert!(
                found <= truth + 1.5 * NEAREST_CELL_M,
                "{q}: {found} against {truth}"
            );
        }
    }

    #[test]
    fn pair_tracks_record_the_first_correct_and_the_first_false_merge() {
        let tol = Tolerance::default();
        let truth = se2(2.0, 1.0, 0.3);
        let mut t = PairTrack::default();
        t.sample(1.0, None, &truth, &tol);
        t.sample(2.0, Some(&se2(2.5, 1.0, 0.3)), &truth, &tol);
        assert_eq!(t.first_merge_s, None);
        t.sample(3.0, Some(&se2(2.1, 1.0, 0.31)), &truth, &tol);
        assert_eq!(t.first_merge_s, Some(3.0));
        assert!(!t.ever_false());
        t.sample(4.0, Some(&se2(2.0, 1.0, 0.5)), &truth, &tol);
        assert_eq!(t.first_false_s, Some(4.0));
        let (m, deg) = transform_error(&se2(2.0, 1.0, 0.5), &truth);
        assert!(m < 1e-12 && (deg - 0.2f64.to_degrees()).abs() < 1e-9);
    }
}
