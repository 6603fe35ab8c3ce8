//! The robot's own occupancy grid: log-odds cells in square tiles allocated as it explores.
//!
//! **Frame.** The grid frame is the map frame itself (axis-aligned, no offset): cell `(c, r)`
//! spans `[c·res, (c+1)·res) x [r·res, (r+1)·res)` in metres, for any signed `c`, `r`. The
//! map frame is wherever the first scan was inserted (for a [`Mapper`](super::Mapper), the
//! robot's start pose); the map never learns the world frame.
//!
//! **Storage.** Cells live in tiles of [`TILE_SIDE_CELLS`]² held by a small 2D table of tile
//! slots, grown (with slack) when a cell falls outside it: finding a cell is two shifts, a
//! subtraction and an index, no hashing. The allocated tiles must span at most
//! [`MAX_SIDE_CELLS`] along each axis; a cell beyond that is ignored and counted in
//! [`MapStats::cells_out_of_bounds`], so a wild pose can cost neither a panic nor memory.
//!
//! **Updates.** Log-odds are fixed-point `i16` (1/[`LOGODDS_SCALE`] per unit), clamped to
//! `[logit(p_min), logit(p_max)]`. A scan is applied as Cartographer does: first every hit cell
//! gets `logit(p_hit)`, then the cells along each beam up to (not including) its hit cell get
//! `logit(p_miss)`; each cell is updated at most once per scan (a per-cell scan stamp), so the
//! hundreds of beams crossing the cells next to the robot count once, and a beam grazing a wall
//! does not clear the hit another beam of the same scan put there. Each cell also counts the
//! scans that hit it (saturating at 65 535), which the scan matcher's surface weights read.
//!
//! **No echo.** A beam without a return clears nothing by default
//! ([`MappingOptions::no_echo_free_m`] = 0). The simulated X4 (like a real one) gives no echo not
//! only when nothing is in range but also on a random 1% of beams (dropouts) and for targets
//! closer than its minimum range; a real lidar adds glass and black surfaces. Clearing such a
//! beam to its maximum range would carve free space through the wall it missed and into the
//! unknown beyond, which the merge engine then reads as a conflict. Losing the free space of
//! beams that really saw nothing costs only coverage, which later scans from elsewhere restore.
//!
//! **Export.** [`LocalMap::to_grid`] gives ROS probabilities: `-1` unknown, else
//! `round(100·p)`, forced to `50..=100` when the log-odds are positive and `0..=49` otherwise.
//! The engine classifies a cell as a wall at 50 and above (`fields::CellKind::of`, ORB's wall
//! image), which is then exactly "more likely occupied than free", and the compositor fuses
//! these values in log-odds, so the confidence a trinary map would throw away still counts
//! when maps are merged.

use super::MappingError;
use crate::lidar::Scan;
use crate::raycast::CellWalk;
use engine::geometry::Se2;
use engine::grid::{GridGeometry, OccupancyGrid, UNKNOWN};
use nalgebra::{Point2, Vector2};

/// Cells along a tile's side (a power of two).
pub const TILE_SIDE_CELLS: i64 = 1 << TILE_SHIFT;
const TILE_SHIFT: u32 = 6;
const TILE_MASK: i64 = TILE_SIDE_CELLS - 1;
const TILE_LEN: usize = (TILE_SIDE_CELLS * TILE_SIDE_CELLS) as usize;

/// Largest extent of the map along either axis, in cells (410 m at 5 cm).
pub const MAX_SIDE_CELLS: i64 = 8192;
const MAX_SIDE_TILES: i64 = MAX_SIDE_CELLS / TILE_SIDE_CELLS;
/// Extra tile slots added on the side the table grows towards.
const TABLE_SLACK_TILES: i64 = 4;

/// A sensor farther than this from the map origin, in cells, is refused outright: nothing it
/// sees could be kept, and cell indices stay far from `i64` overflow.
pub const MAX_ABS_SENSOR_CELLS: f64 = (1u64 << 31) as f64;

/// Fixed-point scale of the stored log-odds.
pub const LOGODDS_SCALE: f64 = 1024.0;

/// Stored value of a cell nobody has observed.
const UNSEEN: i16 = i16::MIN;

/// How a [`LocalMap`] turns beams into occupancy.
#[derive(Clone, Debug, PartialEq)]
pub struct MappingOptions {
    /// Metres per cell.
    pub res_m_per_cell: f64,
    /// Occupancy probability a hit gives a cell with no other evidence (> 0.5).
    pub p_hit: f64,
    /// Occupancy probability a beam passing through gives a cell with no other evidence (< 0.5).
    pub p_miss: f64,
    /// Lowest occupancy probability a cell can reach: free space can still turn into a wall.
    pub p_min: f64,
    /// Highest occupancy probability a cell can reach: a wall can still turn free (a door).
    pub p_max: f64,
    /// Beams reporting more than this are ignored (and counted): it bounds every ray walk.
    pub max_range_m: f64,
    /// A beam with no echo marks free space this far along it (0: nothing; see the module docs).
    pub no_echo_free_m: f64,
}

impl Default for MappingOptions {
    /// 5 cm cells; OctoMap's sensor model (hit 0.7, miss 0.4, clamps 0.12 and 0.97, the same
    /// clamps the compositor uses); beams up to 12 m (above the X4's 10 m); no-echo beams
    /// clear nothing.
    fn default() -> Self {
        Self {
            res_m_per_cell: 0.05,
            p_hit: 0.7,
            p_miss: 0.4,
            p_min: 0.12,
            p_max: 0.97,
            max_range_m: 12.0,
            no_echo_free_m: 0.0,
        }
    }
}

/// What happened to the input so far: nothing bad is fatal, everything dropped is counted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MapStats {
    /// Scans applied.
    pub scans_inserted: u64,
    /// Scans refused whole: a non-finite sensor pose, or one beyond [`MAX_ABS_SENSOR_CELLS`].
    pub scans_rejected: u64,
    /// Beams ignored: non-finite or negative range or angle, or a range past `max_range_m`.
    pub beams_rejected: u64,
    /// Cell updates dropped because the cell lies beyond [`MAX_SIDE_CELLS`] of the map.
    pub cells_out_of_bounds: u64,
}

/// One cell: fixed-point log-odds ([`UNSEEN`] when never observed), the stamp of the last
/// scan that updated it, and how many scans hit it (saturating; the scan matcher's surface
/// weights).
#[derive(Clone, Copy)]
struct Cell {
    logodds: i16,
    stamp: u16,
    hits: u16,
}

struct Tile {
    cells: Vec<Cell>,
}

impl Tile {
    fn new() -> Box<Self> {
        Box::new(Self {
            cells: vec![
                Cell {
                    logodds: UNSEEN,
                    stamp: 0,
                    hits: 0,
                };
                TILE_LEN
            ],
        })
    }
}

/// Inclusive rectangle of cells or tiles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Bounds {
    c0: i64,
    r0: i64,
    c1: i64,
    r1: i64,
}

impl Bounds {
    fn point(c: i64, r: i64) -> Self {
        Self {
            c0: c,
            r0: r,
            c1: c,
            r1: r,
        }
    }

    fn with(self, c: i64, r: i64) -> Self {
        Self {
            c0: self.c0.min(c),
            r0: self.r0.min(r),
            c1: self.c1.max(c),
            r1: self.r1.max(r),
        }
    }

    fn width(&self) -> i64 {
        self.c1 - self.c0 + 1
    }

    fn height(&self) -> i64 {
        self.r1 - self.r0 + 1
    }
}

/// The fixed-point sensor model.
#[derive(Clone, Copy, Debug)]
struct Model {
    hit: i32,
    miss: i32,
    min: i32,
    max: i32,
}

/// Fixed-point log-odds of a probability.
fn logit_q(p: f64) -> i32 {
    ((p / (1.0 - p)).ln() * LOGODDS_SCALE).round() as i32
}

/// A growing log-odds occupancy grid in the robot's own map frame. See the module docs.
pub struct LocalMap {
    options: MappingOptions,
    model: Model,
    /// Exported value per stored log-odds, from `model.min` on.
    lut: Vec<i8>,
    /// Tile slots, row-major over `table` (in tile units).
    tiles: Vec<Option<Box<Tile>>>,
    table: Option<Bounds>,
    /// Tiles allocated so far, in tile units.
    allocated: Option<Bounds>,
    /// Cells observed so far.
    known: Option<Bounds>,
    known_cells: usize,
    stamp: u16,
    revision: u64,
    stats: MapStats,
    /// A valid empty geometry at this resolution, for the empty export.
    empty: GridGeometry,
}

impl std::fmt::Debug for LocalMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LocalMap")
            .field("options", &self.options)
            .field("known", &self.known)
            .field("known_cells", &self.known_cells)
            .field("revision", &self.revision)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

/// Outcome of one cell update.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Touch {
    /// Updated now.
    Updated,
    /// Already updated by this scan.
    Again,
    /// Beyond the map's maximum extent.
    OutOfBounds,
}

impl LocalMap {
    /// An empty map; fails on options that make no sense.
    pub fn new(options: MappingOptions) -> Result<Self, MappingError> {
        let o = &options;
        let bad = |what: &str| Err(MappingError::BadOption(what.to_string()));
        if !(o.res_m_per_cell.is_finite() && o.res_m_per_cell >= 1e-3) {
            return bad("res_m_per_cell must be at least 1 mm");
        }
        if !(o.p_hit > 0.5 && o.p_hit < 1.0 && o.p_miss > 0.0 && o.p_miss < 0.5) {
            return bad("need 0 < p_miss < 0.5 < p_hit < 1");
        }
        if !(o.p_min > 0.0 && o.p_min < 0.5 && o.p_max > 0.5 && o.p_max < 1.0) {
            return bad("need 0 < p_min < 0.5 < p_max < 1");
        }
        if !(o.max_range_m.is_finite() && o.max_range_m > 0.0) {
            return bad("max_range_m must be finite and positive");
        }
        if !(o.no_echo_free_m.is_finite() && (0.0..=o.max_range_m).contains(&o.no_echo_free_m)) {
            return bad("no_echo_free_m must lie in 0..=max_range_m");
        }
        let model = Model {
            hit: logit_q(o.p_hit),
            miss: logit_q(o.p_miss),
            min: logit_q(o.p_min),
            max: logit_q(o.p_max),
        };
        // The clamps keep every stored value well inside i16 and away from the sentinel.
        let limit = i32::from(i16::MAX) / 2;
        if [model.hit, model.miss, model.min, model.max]
            .iter()
            .any(|v| v.abs() > limit)
            || model.hit == 0
            || model.miss == 0
        {
            return bad("probabilities too close to 0, 0.5 or 1");
        }
        let lut = (model.min..=model.max).map(export_value).collect();
        let empty = GridGeometry::new(0, 0, o.res_m_per_cell, Se2::identity())
            .map_err(|e| MappingError::BadOption(e.to_string()))?;
        Ok(Self {
            options,
            model,
            lut,
            tiles: Vec::new(),
            table: None,
            allocated: None,
            known: None,
            known_cells: 0,
            stamp: 0,
            revision: 0,
            stats: MapStats::default(),
            empty,
        })
    }

    /// The options it was built with.
    pub fn options(&self) -> &MappingOptions {
        &self.options
    }

    /// Metres per cell.
    pub fn res_m_per_cell(&self) -> f64 {
        self.options.res_m_per_cell
    }

    /// Bumped by every scan that changed at least one cell.
    pub fn revision(&self) -> u64 {
        self.revision
    }

    /// Makes the revision later than `before`: a map rebuilt in place of another (a loop
    /// closed) must not look older than it to whoever watches the revision.
    pub fn set_revision_after(&mut self, before: u64) {
        self.revision = self.revision.max(before.saturating_add(1));
    }

    /// Cells observed at least once.
    pub fn known_cells(&self) -> usize {
        self.known_cells
    }

    /// What was applied and what was dropped.
    pub fn stats(&self) -> MapStats {
        self.stats
    }

    /// The cell holding a map-frame point (any point; far ones give far indices).
    pub fn cell_of(&self, p_map: Point2<f64>) -> (i64, i64) {
        let res = self.options.res_m_per_cell;
        (
            (p_map.x / res).floor() as i64,
            (p_map.y / res).floor() as i64,
        )
    }

    /// Occupancy probability of a cell, `None` if never observed.
    pub fn probability(&self, col: i64, row: i64) -> Option<f64> {
        let l = self.get(col, row)?;
        Some(1.0 / (1.0 + (-f64::from(l) / LOGODDS_SCALE).exp()))
    }

    /// Applies one scan taken from `map_from_sensor`. See the module docs for the model; bad
    /// input is dropped and counted in [`stats`](Self::stats), never fatal.
    pub fn insert_scan(&mut self, map_from_sensor: &Se2, scan: &Scan) {
        let res = self.options.res_m_per_cell;
        let t = map_from_sensor.translation.vector;
        let yaw = map_from_sensor.rotation.angle();
        let origin = Point2::new(t.x / res, t.y / res);
        let sane = |v: f64| v.is_finite() && v.abs() <= MAX_ABS_SENSOR_CELLS;
        if !(sane(origin.x) && sane(origin.y) && yaw.is_finite()) {
            self.stats.scans_rejected += 1;
            return;
        }
        self.next_stamp();
        let max_cells = self.options.max_range_m / res;
        let no_echo_cells = self.options.no_echo_free_m / res;
        // Each usable beam: direction (cells) and length (cells); `hit` when it has an echo.
        let mut beams: Vec<(Vector2<f64>, f64, bool)> = Vec::with_capacity(scan.ranges_m.len());
        for (&angle, range) in scan.angles_rad.iter().zip(&scan.ranges_m) {
            let a = yaw + f64::from(angle);
            if !a.is_finite() {
                self.stats.beams_rejected += 1;
                continue;
            }
            let dir = Vector2::new(a.cos(), a.sin());
            match range.map(f64::from) {
                Some(r) if r.is_finite() && r >= 0.0 && r / res <= max_cells => {
                    beams.push((dir, r / res, true));
                }
                Some(_) => self.stats.beams_rejected += 1,
                None if no_echo_cells > 0.0 => beams.push((dir, no_echo_cells, false)),
                None => {}
            }
        }
        let mut changed = false;
        // Hits first, so that no beam of this scan clears a cell another one hit.
        let mut hit_cells = Vec::with_capacity(beams.len());
        for &(dir, len, hit) in &beams {
            if !hit {
                hit_cells.push(None);
                continue;
            }
            let end = origin + dir * len;
            let cell = (end.x.floor() as i64, end.y.floor() as i64);
            match self.touch(cell.0, cell.1, self.model.hit, true) {
                Touch::Updated => changed = true,
                Touch::Again => {}
                Touch::OutOfBounds => self.stats.cells_out_of_bounds += 1,
            }
            hit_cells.push(Some(cell));
        }
        for (&(dir, len, _), hit_cell) in beams.iter().zip(&hit_cells) {
            for step in CellWalk::new(origin, dir, len) {
                if Some((step.col, step.row)) == *hit_cell {
                    break;
                }
                match self.touch(step.col, step.row, self.model.miss, false) {
                    Touch::Updated => changed = true,
                    Touch::Again => {}
                    Touch::OutOfBounds => self.stats.cells_out_of_bounds += 1,
                }
            }
        }
        self.stats.scans_inserted += 1;
        if changed {
            self.revision += 1;
        }
    }

    /// The observed part of the map as a ROS grid in the map frame (cropped to the cells seen;
    /// 0 x 0 before anything is seen). Values as in the module docs.
    pub fn to_grid(&self) -> OccupancyGrid {
        let Some(known) = self.known else {
            return OccupancyGrid::filled(self.empty, UNKNOWN);
        };
        let res = self.options.res_m_per_cell;
        let origin = Se2::translation(known.c0 as f64 * res, known.r0 as f64 * res);
        // The known box lies inside the allocated tiles, at most MAX_SIDE_CELLS a side.
        let (w, h) = (known.width() as u32, known.height() as u32);
        let Ok(geometry) = GridGeometry::new(w, h, res, origin) else {
            return OccupancyGrid::filled(self.empty, UNKNOWN);
        };
        let (lo, lut) = (self.model.min, &self.lut);
        let cells = self.window(known, UNKNOWN, |c| {
            lut.get((i32::from(c.logodds) - lo) as usize)
                .copied()
                .unwrap_or(UNKNOWN)
        });
        // Every value comes from the table (0..=100) or is UNKNOWN, so this cannot fail.
        OccupancyGrid::new(geometry, cells)
            .unwrap_or_else(|_| OccupancyGrid::filled(geometry, UNKNOWN))
    }

    /// Cells `col0..col0+width` x `row0..row0+height`, row-major from the lowest row: `f` of
    /// the stored log-odds and hit count where observed, `unseen` elsewhere (the matcher's
    /// window reader).
    pub(crate) fn read_window<T: Copy>(
        &self,
        col0: i64,
        row0: i64,
        width: usize,
        height: usize,
        unseen: T,
        f: impl Fn(i16, u16) -> T,
    ) -> Vec<T> {
        if width == 0 || height == 0 {
            return Vec::new();
        }
        let b = Bounds {
            c0: col0,
            r0: row0,
            c1: col0 + width as i64 - 1,
            r1: row0 + height as i64 - 1,
        };
        self.window(b, unseen, |c| f(c.logodds, c.hits))
    }

    fn window<T: Copy>(&self, b: Bounds, unseen: T, f: impl Fn(&Cell) -> T) -> Vec<T> {
        let (w, h) = (b.width() as usize, b.height() as usize);
        let mut out = vec![unseen; w * h];
        let Some(table) = self.table else {
            return out;
        };
        // Only the tiles of the table that overlap the window.
        let tc0 = (b.c0 >> TILE_SHIFT).max(table.c0);
        let tc1 = (b.c1 >> TILE_SHIFT).min(table.c1);
        let tr0 = (b.r0 >> TILE_SHIFT).max(table.r0);
        let tr1 = (b.r1 >> TILE_SHIFT).min(table.r1);
        for ty in tr0..=tr1 {
            for tx in tc0..=tc1 {
                let slot = ((ty - table.r0) * table.width() + (tx - table.c0)) as usize;
                let Some(Some(tile)) = self.tiles.get(slot) else {
                    continue;
                };
                let c_lo = (tx << TILE_SHIFT).max(b.c0);
                let c_hi = ((tx << TILE_SHIFT) + TILE_MASK).min(b.c1);
                let r_lo = (ty << TILE_SHIFT).max(b.r0);
                let r_hi = ((ty << TILE_SHIFT) + TILE_MASK).min(b.r1);
                for r in r_lo..=r_hi {
                    let src0 = (((r & TILE_MASK) << TILE_SHIFT) + (c_lo & TILE_MASK)) as usize;
                    let n = (c_hi - c_lo + 1) as usize;
                    let dst0 = (r - b.r0) as usize * w + (c_lo - b.c0) as usize;
                    let (Some(src), Some(dst)) =
                        (tile.cells.get(src0..src0 + n), out.get_mut(dst0..dst0 + n))
                    else {
                        continue;
                    };
                    for (d, s) in dst.iter_mut().zip(src) {
                        if s.logodds != UNSEEN {
                            *d = f(s);
                        }
                    }
                }
            }
        }
        out
    }

    /// Stored log-odds of a cell, `None` if unseen or outside.
    fn get(&self, col: i64, row: i64) -> Option<i16> {
        let slot = self.slot(col >> TILE_SHIFT, row >> TILE_SHIFT)?;
        let tile = self.tiles.get(slot)?.as_ref()?;
        let cell = tile.cells.get(cell_index(col, row))?;
        (cell.logodds != UNSEEN).then_some(cell.logodds)
    }

    /// Index of a tile's slot in the table, if the table covers it.
    #[inline]
    fn slot(&self, tx: i64, ty: i64) -> Option<usize> {
        let t = self.table?;
        let (x, y) = (tx - t.c0, ty - t.r0);
        (x >= 0 && y >= 0 && x < t.width() && y < t.height()).then(|| (y * t.width() + x) as usize)
    }

    /// Adds `delta` to a cell unless this scan already updated it.
    #[inline]
    fn touch(&mut self, col: i64, row: i64, delta: i32, hit: bool) -> Touch {
        let (tx, ty) = (col >> TILE_SHIFT, row >> TILE_SHIFT);
        let slot = match self.slot(tx, ty) {
            Some(s) if matches!(self.tiles.get(s), Some(Some(_))) => s,
            _ => match self.allocate(tx, ty) {
                Some(s) => s,
                None => return Touch::OutOfBounds,
            },
        };
        let (stamp, model) = (self.stamp, self.model);
        let Some(cell) = self
            .tiles
            .get_mut(slot)
            .and_then(|t| t.as_mut())
            .and_then(|t| t.cells.get_mut(cell_index(col, row)))
        else {
            return Touch::OutOfBounds;
        };
        if cell.stamp == stamp {
            return Touch::Again;
        }
        cell.stamp = stamp;
        if hit {
            cell.hits = cell.hits.saturating_add(1);
        }
        let first = cell.logodds == UNSEEN;
        let before = if first { 0 } else { i32::from(cell.logodds) };
        // Clamped into [min, max], well inside i16 (checked in `new`).
        cell.logodds = (before + delta).clamp(model.min, model.max) as i16;
        if first {
            self.known_cells += 1;
            self.known = Some(match self.known {
                Some(k) => k.with(col, row),
                None => Bounds::point(col, row),
            });
        }
        Touch::Updated
    }

    /// Allocates tile `(tx, ty)`, growing the table if needed; `None` when the map would then
    /// span more than [`MAX_SIDE_CELLS`].
    fn allocate(&mut self, tx: i64, ty: i64) -> Option<usize> {
        let allocated = match self.allocated {
            Some(a) => a.with(tx, ty),
            None => Bounds::point(tx, ty),
        };
        if allocated.width() > MAX_SIDE_TILES || allocated.height() > MAX_SIDE_TILES {
            return None;
        }
        if self.slot(tx, ty).is_none() {
            self.grow_table(tx, ty);
        }
        let slot = self.slot(tx, ty)?;
        let entry = self.tiles.get_mut(slot)?;
        if entry.is_none() {
            *entry = Some(Tile::new());
        }
        self.allocated = Some(allocated);
        Some(slot)
    }

    /// Re-lays the table to cover tile `(tx, ty)` too, with slack on the side it grew
    /// towards; its side stays below `MAX_SIDE_TILES + 2·TABLE_SLACK_TILES`.
    fn grow_table(&mut self, tx: i64, ty: i64) {
        let old = self.table;
        let new = match old {
            None => Bounds {
                c0: tx - TABLE_SLACK_TILES,
                r0: ty - TABLE_SLACK_TILES,
                c1: tx + TABLE_SLACK_TILES,
                r1: ty + TABLE_SLACK_TILES,
            },
            Some(t) => Bounds {
                c0: if tx < t.c0 {
                    tx - TABLE_SLACK_TILES
                } else {
                    t.c0
                },
                r0: if ty < t.r0 {
                    ty - TABLE_SLACK_TILES
                } else {
                    t.r0
                },
                c1: if tx > t.c1 {
                    tx + TABLE_SLACK_TILES
                } else {
                    t.c1
                },
                r1: if ty > t.r1 {
                    ty + TABLE_SLACK_TILES
                } else {
                    t.r1
                },
            },
        };
        // Keep the table no larger than the allocation limit allows around the new tile.
        let alloc = self
            .allocated
            .map_or(Bounds::point(tx, ty), |a| a.with(tx, ty));
        let new = Bounds {
            c0: new.c0.max(alloc.c1 - MAX_SIDE_TILES - TABLE_SLACK_TILES),
            r0: new.r0.max(alloc.r1 - MAX_SIDE_TILES - TABLE_SLACK_TILES),
            c1: new.c1.min(alloc.c0 + MAX_SIDE_TILES + TABLE_SLACK_TILES),
            r1: new.r1.min(alloc.r0 + MAX_SIDE_TILES + TABLE_SLACK_TILES),
        };
        let mut tiles: Vec<Option<Box<Tile>>> = Vec::new();
        tiles.resize_with((new.width() * new.height()) as usize, || None);
        if let Some(t) = old {
            for (i, tile) in std::mem::take(&mut self.tiles).into_iter().enumerate() {
                let (x, y) = (t.c0 + i as i64 % t.width(), t.r0 + i as i64 / t.width());
                let inside = x >= new.c0 && x <= new.c1 && y >= new.r0 && y <= new.r1;
                if let (true, Some(tile)) = (inside, tile) {
                    let j = ((y - new.r0) * new.width() + (x - new.c0)) as usize;
                    if let Some(slot) = tiles.get_mut(j) {
                        *slot = Some(tile);
                    }
                }
            }
        }
        self.tiles = tiles;
        self.table = Some(new);
    }

    /// Starts a new scan's stamp; when the 16-bit stamp wraps, every cell's is reset so that
    /// no cell looks already updated by a scan 65536 scans ago.
    fn next_stamp(&mut self) {
        self.stamp = self.stamp.wrapping_add(1);
        if self.stamp == 0 {
            for tile in self.tiles.iter_mut().flatten() {
                for cell in &mut tile.cells {
                    cell.stamp = 0;
                }
            }
            self.stamp = 1;
        }
    }
}

/// Index of a cell within its tile.
#[inline]
fn cell_index(col: i64, row: i64) -> usize {
    (((row & TILE_MASK) << TILE_SHIFT) | (col & TILE_MASK)) as usize
}

/// The exported value of fixed-point log-odds (see the module docs).
fn export_value(l: i32) -> i8 {
    let p = 1.0 / (1.0 + (-f64::from(l) / LOGODDS_SCALE).exp());
    let v = (100.0 * p).round() as i8;
    if l > 0 {
        v.clamp(50, 100)
    } else {
        v.clamp(0, 49)
    }
}
