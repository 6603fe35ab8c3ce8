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
