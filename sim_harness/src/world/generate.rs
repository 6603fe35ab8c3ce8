//! Seeded indoor floors: rooms off corridors, doors, loops and clutter.
//!
//! The floor is cut by binary space partition. A region whose longer side reaches
//! [`WorldSpec::corridor_from_m`] is cut by a corridor (two walls with a free strip between);
//! a smaller one by a single wall; a region no longer than a (randomly drawn) room size is a
//! room. Doors are cut into each new wall *before* its two sides are partitioned further, and
//! the walls cut later avoid them. That makes every floor connected by construction: each side
//! is connected by induction and a door joins them. A corridor's ends open into whatever lies
//! beyond the wall it meets, when there is room. The first wall (or corridor wall) gets two
//! doors at least 2 m apart when it is long enough, which puts a loop around the wall piece
//! between them. Clutter (square boxes, round pillars) goes into rooms last, keeping a free ring
//! around each piece so that no passage closes. Same spec and seed, same world.

use super::{FREE, WALL, World, WorldError};
use engine::geometry::se2;
use engine::grid::{GridGeometry, OccupancyGrid};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Largest world side accepted, in cells.
pub const MAX_SIDE_CELLS: usize = 10_000;

/// What to generate. [`WorldSpec::new`] fills in office-like defaults.
#[derive(Clone, Debug, PartialEq)]
pub struct WorldSpec {
    /// Outer size along x, walls included.
    pub width_m: f64,
    /// Outer size along y, walls included.
    pub height_m: f64,
    /// Seed of the layout.
    pub seed: u64,
    /// Metres per cell.
    pub res_m_per_cell: f64,
    /// Thickness of every wall (at least one cell).
    pub wall_thickness_m: f64,
    /// Width of a door.
    pub door_width_m: f64,
    /// Chance that a room along a corridor gets a door to it (besides the doors that keep the
    /// floor connected).
    pub room_door_prob: f64,
    /// Free width of a corridor.
    pub corridor_width_m: f64,
    /// Regions whose longer side is at least this long are cut by a corridor.
    pub corridor_from_m: f64,
    /// Smallest room side.
    pub room_min_m: f64,
    /// Largest room side (each region draws its own limit between 60% and 100% of this).
    pub room_max_m: f64,
    /// Chance that a wall between rooms gets a second door.
    pub extra_door_prob: f64,
    /// Boxes and pillars per 100 m² of room, on average.
    pub clutter_per_100_m2: f64,
}

impl WorldSpec {
    /// A floor of the given outer size with office-like defaults: 5 cm cells, 15 cm walls,
    /// 0.9 m doors, 1.8 m corridors in regions from 15 m, rooms 2.5 to 7 m.
    pub fn new(width_m: f64, height_m: f64, seed: u64) -> Self {
        Self {
            width_m,
            height_m,
            seed,
            res_m_per_cell: 0.05,
            wall_thickness_m: 0.15,
            door_width_m: 0.9,
            room_door_prob: 0.9,
            corridor_width_m: 1.8,
            corridor_from_m: 15.0,
            room_min_m: 2.5,
            room_max_m: 7.0,
            extra_door_prob: 0.3,
            clutter_per_100_m2: 5.0,
        }
    }

    /// The demo's office: 30 m x 20 m.
    pub fn office(seed: u64) -> Self {
        Self::new(30.0, 20.0, seed)
    }

    /// One room of `side_m` x `side_m` with clutter and no inner walls (the paper's room).
    pub fn single_room(side_m: f64, seed: u64) -> Self {
        Self {
            room_max_m: f64::INFINITY,
            corridor_from_m: f64::INFINITY,
            ..Self::new(side_m, side_m, seed)
        }
    }
}

/// Generates the world a spec describes.
pub fn generate(spec: &WorldSpec) -> Result<World, WorldError> {
    let p = Params::of(spec)?;
    let (w, h) = (p.w, p.h);
    let mut layout = Layout {
        w,
        h,
        cells: vec![FREE; w * h],
        rng: ChaCha8Rng::seed_from_u64(spec.seed),
        p,
        rooms: Vec::new(),
        corridor_walls: Vec::new(),
        start: None,
    };
    let t = layout.p.wt;
    layout.fill(Rect::new(0, 0, w, t), WALL);
    layout.fill(Rect::new(0, h - t, w, h), WALL);
    layout.fill(Rect::new(0, 0, t, h), WALL);
    layout.fill(Rect::new(w - t, 0, w, h), WALL);
    let inner = Rect::new(t, t, w - t, h - t);
    layout.split(inner, true);
    let start = match layout.start {
        Some(s) => s,
        None => {
            let biggest = layout
                .rooms
                .iter()
                .max_by_key(|r| r.area())
                .unwrap_or(&inner);
            biggest.centre()
        }
    };
    layout.start = Some(start);
    for wall in layout.corridor_walls.clone() {
        layout.room_doors(wall);
    }
    for room in layout.rooms.clone() {
        layout.clutter(room);
    }
    let geometry = GridGeometry::new(w as u32, h as u32, spec.res_m_per_cell, se2(0.0, 0.0, 0.0))
        .map_err(|e| WorldError::BadSpec(e.to_string()))?;
    let grid = OccupancyGrid::new(geometry, layout.cells)
        .map_err(|e| WorldError::BadSpec(e.to_string()))?;
    Ok(World::with_start_cell(
        grid,
        (start.0 as u32, start.1 as u32),
    ))
}

/// The spec in cells, checked.
#[derive(Clone, Copy, Debug)]
struct Params {
    w: usize,
    h: usize,
    res: f64,
    wt: usize,
    dw: usize,
    cw: usize,
    room_min: usize,
    margin: usize,
    door_sep: usize,
    clearance: usize,
    spec_room_max_m: f64,
    spec_corridor_from_m: f64,
    room_door_prob: f64,
    extra_door_prob: f64,
    clutter_per_100_m2: f64,
}

impl Params {
    fn of(s: &WorldSpec) -> Result<Self, WorldError> {
        let bad = |what: &str| Err(WorldError::BadSpec(what.to_owned()));
        let res = s.res_m_per_cell;
        if !(res.is_finite() && (0.005..=0.5).contains(&res)) {
            return bad("resolution must be between 0.005 and 0.5 m per cell");
        }
        let cells = |m: f64| (m / res).round();
        let positive = [
            s.wall_thickness_m,
            s.door_width_m,
            s.corridor_width_m,
            s.room_min_m,
        ];
        if positive.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return bad("wall, door, corridor and room sizes must be finite and positive");
        }
        if !(s.room_max_m >= s.room_min_m && s.corridor_from_m > 0.0) {
            return bad("room_max_m must be at least room_min_m, corridor_from_m positive");
        }
        let probability = |v: f64| (0.0..=1.0).contains(&v);
        if !(probability(s.extra_door_prob)
            && probability(s.room_door_prob)
            && s.clutter_per_100_m2 >= 0.0)
        {
            return bad("door probabilities must be in 0..=1 and clutter non-negative");
        }
        let (wf, hf) = (cells(s.width_m), cells(s.height_m));
        let wt = cells(s.wall_thickness_m).max(1.0);
        let room_min = cells(s.room_min_m).max(1.0);
        let margin = cells(0.3).max(1.0);
        let dw = cells(s.door_width_m).max(1.0);
        if !(wf.is_finite() && hf.is_finite()) || wf.min(hf) < room_min + 2.0 * wt {
            return bad("the floor must hold at least one room of room_min_m");
        }
        if wf.max(hf) > MAX_SIDE_CELLS as f64 {
            return bad("the floor is larger than 10000 cells on a side");
        }
        if dw + 2.0 * margin > room_min {
            return bad("a door with 0.3 m either side must fit in the smallest room");
        }
        Ok(Self {
            w: wf as usize,
            h: hf as usize,
            res,
            wt: wt as usize,
            dw: dw as usize,
            cw: cells(s.corridor_width_m).max(1.0) as usize,
            room_min: room_min as usize,
            margin: margin as usize,
            door_sep: cells(2.0) as usize,
            clearance: cells(0.7).max(1.0) as usize,
            spec_room_max_m: s.room_max_m,
            spec_corridor_from_m: s.corridor_from_m,
            room_door_prob: s.room_door_prob,
            extra_door_prob: s.extra_door_prob,
            clutter_per_100_m2: s.clutter_per_100_m2,
        })
    }
}

/// Cells `[x0, x1) x [y0, y1)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Rect {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
}

impl Rect {
    fn new(x0: usize, y0: usize, x1: usize, y1: usize) -> Self {
        Self { x0, y0, x1, y1 }
    }

    fn area(&self) -> usize {
        (self.x1 - self.x0) * (self.y1 - self.y0)
    }

    fn centre(&self) -> (usize, usize) {
        ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)
    }
}

/// The cells `[a0, a1)` along and `[c0, c1)` across a wall; a vertical wall runs along y.
fn span_rect(vertical: bool, (a0, a1): (usize, usize), (c0, c1): (usize, usize)) -> Rect {
    if vertical {
        Rect::new(c0, a0, c1, a1)
    } else {
        Rect::new(a0, c0, a1, c1)
    }
}

/// A straight wall, one wall thickness across from `at`, along `[from, to)`.
#[derive(Clone, Copy, Debug)]
struct Wall {
    vertical: bool,
    at: usize,
    from: usize,
    to: usize,
}

struct Layout {
    w: usize,
    h: usize,
    cells: Vec<i8>,
    rng: ChaCha8Rng,
    p: Params,
    rooms: Vec<Rect>,
    corridor_walls: Vec<Wall>,
    start: Option<(usize, usize)>,
}

impl Layout {
    fn fill(&mut self, r: Rect, v: i8) {
        for y in r.y0..r.y1.min(self.h) {
            let row = y * self.w;
            self.cells[row + r.x0..row + r.x1.min(self.w)].fill(v);
        }
    }

    fn all(&self, r: Rect, v: i8) -> bool {
        (r.y0..r.y1).all(|y| {
            self.cells[y * self.w + r.x0..y * self.w + r.x1]
                .iter()
                .all(|c| *c == v)
        })
    }

    fn metres(&self, cells: usize) -> f64 {
        cells as f64 * self.p.res
    }

    /// Cuts a region into rooms.
    fn split(&mut self, r: Rect, root: bool) {
        let p = self.p;
        let vertical = r.x1 - r.x0 >= r.y1 - r.y0;
        let (lo, hi) = if vertical { (r.x0, r.x1) } else { (r.y0, r.y1) };
        let (from, to) = if vertical { (r.y0, r.y1) } else { (r.x0, r.x1) };
        let long_m = self.metres(hi - lo);
        let limit_m = p.spec_room_max_m * self.rng.random_range(0.6..=1.0);
        if long_m <= limit_m {
            self.rooms.push(r);
            return;
        }
        let block = 2 * p.wt + p.cw;
        let corridor = long_m >= p.spec_corridor_from_m && hi - lo >= 2 * p.room_min + block;
        let mut k = if corridor { block } else { p.wt };
        let mut at = self.split_position(r, vertical, lo, hi, k);
        if at.is_none() && corridor {
            k = p.wt;
            at = self.split_position(r, vertical, lo, hi, k);
        }
        let Some(s) = at else {
            self.rooms.push(r);
            return;
        };
        let corridor = k == block;
        let wall = |at| Wall {
            vertical,
            at,
            from,
            to,
        };
        let (a, b) = if vertical {
            (Rect { x1: s, ..r }, Rect { x0: s + k, ..r })
        } else {
            (Rect { y1: s, ..r }, Rect { y0: s + k, ..r })
        };
        if corridor {
            let (w1, w2) = (wall(s), wall(s + p.wt + p.cw));
            let strip = span_rect(vertical, (from, to), (s + p.wt, s + p.wt + p.cw));
            for w in [w1, w2] {
                self.fill(span_rect(vertical, (from, to), (w.at, w.at + p.wt)), WALL);
            }
            // One door each way now keeps the floor connected; rooms get theirs later.
            self.doors(w1, if root { 2 } else { 1 });
            self.doors(w2, 1);
            self.corridor_walls.extend([w1, w2]);
            // Open the corridor's ends into what lies beyond the walls they meet.
            self.open_end(
                vertical,
                s + p.wt,
                from.checked_sub(p.wt + 1),
                from.checked_sub(p.wt),
            );
            self.open_end(vertical, s + p.wt, Some(to + p.wt), Some(to));
            if self.start.is_none() {
                self.start = Some(strip.centre());
            }
        } else {
            let w1 = wall(s);
            self.fill(span_rect(vertical, (from, to), (s, s + p.wt)), WALL);
            let extra = usize::from(self.rng.random_bool(p.extra_door_prob));
            self.doors(w1, if root { 2 } else { 1 + extra });
        }
        self.split(a, false);
        self.split(b, false);
    }

    /// Where a wall block `k` cells thick may cut `[lo, hi)`: both sides at least a room wide,
    /// away from the doors in the walls it would meet; near the middle when possible.
    fn split_position(
        &mut self,
        r: Rect,
        vertical: bool,
        lo: usize,
        hi: usize,
        k: usize,
    ) -> Option<usize> {
        let p = self.p;
        let (first, last) = (lo + p.room_min, hi.checked_sub(p.room_min + k)?);
        if first > last {
            return None;
        }
        for attempt in 0..24 {
            let s = if attempt < 12 {
                // Mean of two uniforms: peaked in the middle.
                (self.rng.random_range(first..=last) + self.rng.random_range(first..=last)) / 2
            } else {
                self.rng.random_range(first..=last)
            };
            let across = (s.saturating_sub(p.margin), s + k + p.margin);
            // The rows (or columns) just outside the region, where the new walls end.
            let (b_lo, b_hi) = if vertical {
                (r.y0 - 1, r.y1)
            } else {
                (r.x0 - 1, r.x1)
            };
            if self.all(span_rect(vertical, (b_lo, b_lo + 1), across), WALL)
                && self.all(span_rect(vertical, (b_hi, b_hi + 1), across), WALL)
            {
                return Some(s);
            }
        }
        None
    }

    /// Cuts up to `n` doors into a wall, away from its ends and at least 2 m apart.
    fn doors(&mut self, wall: Wall, n: usize) {
        let p = self.p;
        let (first, Some(last)) = (wall.from + p.margin, wall.to.checked_sub(p.margin + p.dw))
        else {
            return;
        };
        if first > last {
            return;
        }
        let mut placed: Vec<usize> = Vec::new();
        for _ in 0..n {
            for _ in 0..20 {
                let d = self.rng.random_range(first..=last);
                if placed.iter().all(|&q| d.abs_diff(q) >= p.dw + p.door_sep) {
                    placed.push(d);
                    self.fill(
                        span_rect(wall.vertical, (d, d + p.dw), (wall.at, wall.at + p.wt)),
                        FREE,
                    );
                    break;
                }
            }
        }
    }

    /// Gives a door to every room along a corridor wall that has none yet (with probability
    /// `room_door_prob`): the wall's stretches between junctions are one room each.
    fn room_doors(&mut self, wall: Wall) {
        let p = self.p;
        let cell = |s: &Self, along: usize, across: usize| {
            let (x, y) = if wall.vertical {
                (across, along)
            } else {
                (along, across)
            };
            s.cells[y * s.w + x]
        };
        let sides_free = |s: &Self, q: usize| {
            cell(s, q, wall.at - 1) == FREE && cell(s, q, wall.at + p.wt) == FREE
        };
        let mut q = wall.from;
        while q < wall.to {
            if !sides_free(self, q) {
                q += 1;
                continue;
            }
            let r0 = q;
            while q < wall.to && sides_free(self, q) {
                q += 1;
            }
            let has_door = (r0..q).any(|a| cell(self, a, wall.at) == FREE);
            let (first, last) = (r0 + p.margin, q.saturating_sub(p.margin + p.dw));
            if !has_door && first <= last && self.rng.random_bool(p.room_door_prob) {
                let d = self.rng.random_range(first..=last);
                self.fill(
                    span_rect(wall.vertical, (d, d + p.dw), (wall.at, wall.at + p.wt)),
                    FREE,
                );
            }
        }
    }

    /// Opens a corridor's end (its free strip starts at `strip_at` across) through the wall
    /// it meets, which starts at `wall_at` along, if the cells just `beyond` that wall are free
    /// all along the opening (and are not past the outer wall).
    fn open_end(
        &mut self,
        vertical: bool,
        strip_at: usize,
        beyond: Option<usize>,
        wall_at: Option<usize>,
    ) {
        let p = self.p;
        let (Some(beyond), Some(wall_at)) = (beyond, wall_at) else {
            return;
        };
        let limit = if vertical { self.h } else { self.w };
        let opening = (
            strip_at + p.margin,
            strip_at + p.cw.saturating_sub(p.margin),
        );
        if beyond >= limit - p.wt || opening.1 <= opening.0 + p.margin {
            return;
        }
        let probe = (strip_at, strip_at + p.cw);
        if self.all(span_rect(vertical, (beyond, beyond + 1), probe), FREE) {
            self.fill(
                span_rect(vertical, (wall_at, wall_at + p.wt), opening),
                FREE,
            );
        }
    }

    /// Scatters boxes and round pillars in a room, each with a free ring around it.
    fn clutter(&mut self, room: Rect) {
        let p = self.p;
        let area_m2 = self.metres(1).powi(2) * room.area() as f64;
        let n =
            (area_m2 * p.clutter_per_100_m2 / 100.0 + self.rng.random::<f64>()).floor() as usize;
        let c = p.clearance;
        for _ in 0..n {
            let round = self.rng.random_bool(0.4);
            let cells = |m: f64| ((m / p.res).round() as usize).max(1);
            let (bw, bh) = if round {
                let d = cells(self.rng.random_range(0.2..0.45));
                (d, d)
            } else {
                (
                    cells(self.rng.random_range(0.3..1.2)),
                    cells(self.rng.random_range(0.3..0.8)),
                )
            };
            let (Some(x_last), Some(y_last)) =
                (room.x1.checked_sub(bw + c), room.y1.checked_sub(bh + c))
            else {
                continue;
            };
            let (x_first, y_first) = (room.x0 + c, room.y0 + c);
            if x_first > x_last || y_first > y_last {
                continue;
            }
            for _ in 0..20 {
                let (x, y) = (
                    self.rng.random_range(x_first..=x_last),
                    self.rng.random_range(y_first..=y_last),
                );
                let ring = Rect::new(x - c, y - c, x + bw + c, y + bh + c);
                let start_inside = self.start.is_some_and(|(sx, sy)| {
                    (ring.x0..ring.x1).contains(&sx) && (ring.y0..ring.y1).contains(&sy)
                });
                if start_inside || !self.all(ring, FREE) {
                    continue;
                }
                if round {
                    self.disc(x, y, bw);
                } else {
                    self.fill(Rect::new(x, y, x + bw, y + bh), WALL);
                }
                break;
            }
        }
    }

    /// Fills the disc inscribed in the `d` x `d` square at `(x, y)`.
    fn disc(&mut self, x: usize, y: usize, d: usize) {
        let r = d as f64 / 2.0;
        for j in 0..d {
            for i in 0..d {
                let (dx, dy) = (i as f64 + 0.5 - r, j as f64 + 0.5 - r);
                if dx * dx + dy * dy <= r * r {
                    self.cells[(y + j) * self.w + x + i] = WALL;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
