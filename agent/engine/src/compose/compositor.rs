//! Incremental composition: a canvas of log-odds sums kept between calls, and per input the
//! value it gave each canvas cell, so that an update takes out what changed, adds it again and
//! re-reads only the cells it touched. A live agent recomposes at 20 Hz while its peers' maps
//! grow; redoing the other maps each time would cost them all.
//!
//! A new revision of a map at the same place is patched rather than resampled: the compositor
//! keeps the cells it last sampled, compares them with the new ones tile by tile (a robot's
//! map changes only around the robot) and resamples only the tiles that differ. That holds
//! when the map grew, too, as long as its cells stayed on the same lattice (the origin moved by
//! whole cells, as a growing SLAM map's does). Sampling a rectangle visits each output cell
//! exactly as sampling the whole map does (see [`super::sample`]), so a patched canvas is the
//! canvas a full resample would give.
//!
//! The canvas is the output lattice (see the [module docs](super)) over the inputs' known
//! extent plus some slack, so growing maps rarely force a rebuild. It is rebuilt, with every
//! input, when the reference input moves off its lattice (a move by whole cells is the same
//! lattice), the resolution changes or the extent outgrows it.

use super::sample::sample;
use super::{
    ComposeError, ComposeInput, ComposeOptions, LogOdds, check_size, extent, input_box,
    lattice_rect,
};
use crate::geometry::Se2;
use crate::grid::{CellRect, GridGeometry, OccupancyGrid, UNKNOWN};
use crate::warp::Warp;
use nalgebra::{Point2, Vector2};
use std::collections::BTreeMap;

/// One input of [`Compositor::update`]: an input, its stable id, and its revision. An input
/// whose id, revision and transform are those of the last update is not sampled again.
#[derive(Clone, Copy, Debug)]
pub struct ComposeItem<'a> {
    /// Stable id of the map (the same map keeps its id across updates).
    pub id: u64,
    /// Revision of its grid: a new revision means new cells.
    pub revision: u64,
    /// The grid and where it goes.
    pub input: ComposeInput<'a>,
}

/// Input cells per side of the tiles a new revision is compared in.
const PATCH_TILE: u32 = 16;

/// A rectangle of canvas cells, half-open (the default is empty).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Area {
    c0: usize,
    r0: usize,
    c1: usize,
    r1: usize,
}

impl Area {
    fn width(&self) -> usize {
        self.c1 - self.c0
    }

    fn is_empty(&self) -> bool {
        self.c1 <= self.c0 || self.r1 <= self.r0
    }

    fn contains(&self, other: &Area) -> bool {
        other.is_empty()
            || (other.c0 >= self.c0
                && other.r0 >= self.r0
                && other.c1 <= self.c1
                && other.r1 <= self.r1)
    }

    /// The smallest area holding both (an empty one adds nothing).
    fn union(&self, other: &Area) -> Area {
        if self.is_empty() {
            return *other;
        }
        if other.is_empty() {
            return *self;
        }
        Area {
            c0: self.c0.min(other.c0),
            r0: self.r0.min(other.r0),
            c1: self.c1.max(other.c1),
            r1: self.r1.max(other.r1),
        }
    }
}

/// What one input added to the canvas.
struct Layer {
    revision: u64,
    geometry: GridGeometry,
    merged_from_map: Se2,
    /// The warp it was sampled through, if it bends.
    warp: Option<Warp>,
    known: Option<CellRect>,
    /// The cells sampled, to find what a later revision changed.
    source: Vec<i8>,
    /// The canvas cells this input can reach, and the value it gave each (unknown: none).
    area: Area,
    values: Vec<i8>,
}

impl Layer {
    /// Whether this layer was sampled from `item`'s grid: same revision and same geometry (a
    /// caller that reuses a revision for other cells of the same size gets stale cells, never
    /// a read out of bounds).
    fn holds(&self, item: &ComposeItem<'_>) -> bool {
        self.revision == item.revision && self.geometry == *item.input.grid.geometry()
    }

    /// Samples `item` onto the canvas afresh.
    fn sample(
        item: &ComposeItem<'_>,
        known: Option<CellRect>,
        canvas: &mut Canvas,
        table: &LogOdds,
    ) -> Layer {
        let area = known.map_or(Area::default(), |k| canvas.reach(&item.input, k));
        let mut layer = Layer {
            revision: item.revision,
            geometry: *item.input.grid.geometry(),
            merged_from_map: item.input.merged_from_map,
            warp: item.input.bent().cloned(),
            known,
            source: item.input.grid.cells().to_vec(),
            area,
            values: vec![UNKNOWN; area.width() * (area.r1 - area.r0)],
        };
        if let Some(rect) = known {
            layer.resample(&item.input, rect, canvas, table, None);
        }
        canvas.refresh(&layer.area, table);
        layer
    }

    /// Takes this layer's cells out of the canvas.
    fn remove(&self, canvas: &mut Canvas, table: &LogOdds) {
        let w = canvas.geometry.width() as usize;
        for (k, row) in (self.area.r0..self.area.r1).enumerate() {
            let values = &self.values[k * self.area.width()..(k + 1) * self.area.width()];
            for (&v, c) in values.iter().zip(self.area.c0..) {
                if v != UNKNOWN {
                    canvas.take(row * w + c, v, table);
                }
            }
        }
        canvas.refresh(&self.area, table);
    }

    /// Samples `rect` of `input` again, recording each canvas cell whose value changed in
    /// `changed` (when given).
    fn resample(
        &mut self,
        input: &ComposeInput<'_>,
        rect: CellRect,
        canvas: &mut Canvas,
        table: &LogOdds,
        mut changed: Option<&mut Vec<u32>>,
    ) {
        let w = canvas.geometry.width() as usize;
        let area = self.area;
        let (values, geometry) = (&mut self.values, canvas.geometry);
        sample(input, rect, &geometry, |r, c, v| {
            // `reach` has a cell of slack on every side, so every sample lands in the area;
            // the check keeps a rounding surprise from writing elsewhere.
            if r < area.r0 || r >= area.r1 || c < area.c0 || c >= area.c1 {
                return;
            }
            let slot = &mut values[(r - area.r0) * area.width() + (c - area.c0)];
            let old = *slot;
            if old == v {
                return;
            }
            let i = r * w + c;
            if old != UNKNOWN {
                canvas.take(i, old, table);
            }
            if v != UNKNOWN {
                canvas.add(i, v, table);
            }
            *slot = v;
            if let Some(changed) = changed.as_deref_mut() {
                // Canvas indices fit u32: the canvas is at most `max_cells` (checked).
                changed.push(i as u32);
            }
        });
    }

    /// Brings the layer to `item`'s new revision by resampling only the tiles that changed;
    /// `false` (and nothing done) when the new grid is not on the old one's lattice at the
    /// same place, and must be sampled afresh.
    fn patch(
        &mut self,
        item: &ComposeItem<'_>,
        known: Option<CellRect>,
        canvas: &mut Canvas,
        table: &LogOdds,
    ) -> bool {
        let grid = item.input.grid;
        let g = grid.geometry();
        if !same(&self.merged_from_map, &item.input.merged_from_map)
            || self.warp.as_ref() != item.input.bent()
        {
            return false;
        }
        let Some((dc, dr)) = cell_offset(&self.geometry, g) else {
            return false;
        };
        // The cells to compare, in new-grid cells: the new known bounds and the old ones
        // (cells known before may be unknown now). Both must lie in the new grid.
        let (w1, h1) = (i64::from(g.width()), i64::from(g.height()));
        let rect_of = |k: &CellRect, dc: i64, dr: i64| {
            let (c, r) = (i64::from(k.col) - dc, i64::from(k.row) - dr);
            (c, r, c + i64::from(k.width), r + i64::from(k.height))
        };
        let mut region: Option<(i64, i64, i64, i64)> = None;
        for r in [
            known.map(|k| rect_of(&k, 0, 0)),
            self.known.map(|k| rect_of(&k, dc, dr)),
        ]
        .into_iter()
        .flatten()
        {
            region = Some(region.map_or(r, |q| {
                (q.0.min(r.0), q.1.min(r.1), q.2.max(r.2), q.3.max(r.3))
            }));
        }
        let Some((x0, y0, x1, y1)) = region else {
            // Nothing known, before or now.
            self.advance(item, known);
            return true;
        };
        if x0 < 0 || y0 < 0 || x1 > w1 || y1 > h1 {
            return false;
        }
        let region = CellRect {
            col: x0 as u32,
            row: y0 as u32,
            width: (x1 - x0) as u32,
            height: (y1 - y0) as u32,
        };
        let need = canvas.reach(&item.input, region);
        if !self.area.contains(&need) {
            self.grow(self.area.union(&need));
        }
        let (old, w0, h0) = (
            &self.source,
            i64::from(self.geometry.width()),
            i64::from(self.geometry.height()),
        );
        let new = grid.cells();
        // Row by row: one comparison of a row's whole span finds most rows unchanged, where
        // one per tile and row was mostly call overhead (4.2% of `swarm-sim bench`'s CPU in
        // perf). Only a row that differs is compared tile by tile.
        let tiles = region.width.div_ceil(PATCH_TILE) as usize;
        let mut band_dirty = vec![false; tiles];
        let mut dirty: Vec<CellRect> = Vec::new();
        let (c0, c1) = (region.col as usize, (region.col + region.width) as usize);
        let (oc0, oc1) = (c0 as i64 + dc, c1 as i64 + dc);
        for ty in (region.row..region.row + region.height).step_by(PATCH_TILE as usize) {
            let height = PATCH_TILE.min(region.row + region.height - ty);
            band_dirty.fill(false);
            for r in ty..ty + height {
                let now = &new[r as usize * w1 as usize..][c0..c1];
                let or = i64::from(r) + dr;
                let row_inside = or >= 0 && or < h0;
                if row_inside && oc0 >= 0 && oc1 <= w0 {
                    let base = (or * w0) as usize;
                    let was = &old[base + oc0 as usize..base + oc1 as usize];
                    if now == was {
                        continue;
                    }
                    for (flag, (a, b)) in band_dirty.iter_mut().zip(
                        now.chunks(PATCH_TILE as usize)
                            .zip(was.chunks(PATCH_TILE as usize)),
                    ) {
                        *flag |= a != b;
                    }
                } else {
                    // At the old grid's edge (the map grew there): cell by cell, unknown
                    // beyond it.
                    for (k, (&v, oc)) in now.iter().zip(oc0..).enumerate() {
                        let was = if row_inside && oc >= 0 && oc < w0 {
                            old[(or * w0 + oc) as usize]
                        } else {
                            UNKNOWN
                        };
                        if v != was {
                            band_dirty[k / PATCH_TILE as usize] = true;
                        }
                    }
                }
            }
            for (k, _) in band_dirty.iter().enumerate().filter(|&(_, &d)| d) {
                let tx = region.col + k as u32 * PATCH_TILE;
                let tile = CellRect {
                    col: tx,
                    row: ty,
                    width: PATCH_TILE.min(region.col + region.width - tx),
                    height,
                };
                // A run of dirty tiles along a row is sampled as one rectangle: the same
                // cells (see `sample`), at one call's set-up instead of one per tile.
                match dirty.last_mut() {
                    Some(run) if run.row == tile.row && run.col + run.width == tile.col => {
                        run.width += tile.width;
                    }
                    _ => dirty.push(tile),
                }
            }
        }
        let mut changed = Vec::new();
        for tile in dirty {
            self.resample(&item.input, tile, canvas, table, Some(&mut changed));
        }
        canvas.refresh_cells(&changed, table);
        self.advance(item, known);
        true
    }

    /// Records that the layer now holds `item`'s revision.
    fn advance(&mut self, item: &ComposeItem<'_>, known: Option<CellRect>) {
        self.revision = item.revision;
        self.geometry = *item.input.grid.geometry();
        self.known = known;
        self.source.clear();
        self.source.extend_from_slice(item.input.grid.cells());
    }

    /// Widens the area to `area` (which contains it, unless it is empty), keeping the values.
    fn grow(&mut self, area: Area) {
        let mut values = vec![UNKNOWN; area.width() * (area.r1 - area.r0)];
        let (old, w) = (self.area, self.area.width());
        let rows = if old.is_empty() { 0..0 } else { old.r0..old.r1 };
        for (k, row) in rows.enumerate() {
            let at = (row - area.r0) * area.width() + (old.c0 - area.c0);
            values[at..at + w].copy_from_slice(&self.values[k * w..(k + 1) * w]);
        }
        self.area = area;
        self.values = values;
    }
}

/// `(dc, dr)` such that cell `(c, r)` of `new` is cell `(c + dc, r + dr)` of `old`, when both
/// grids lie on the same lattice (same resolution and axes, origins whole cells apart).
fn cell_offset(old: &GridGeometry, new: &GridGeometry) -> Option<(i64, i64)> {
    let res = old.res_m_per_cell();
    if new.res_m_per_cell() != res {
        return None;
    }
    let (a, b) = (old.map_from_grid(), new.map_from_grid());
    if a.rotation != b.rotation {
        return None;
    }
    whole_cells(&a, &b, res)
}

/// Where `b`'s origin lies in `a`'s frame, in cells of `res`, when that is whole cells (to
/// 1e-6 cell, and within a billion); the caller checks that the axes agree.
fn whole_cells(a: &Se2, b: &Se2, res: f64) -> Option<(i64, i64)> {
    let d: Vector2<f64> = a
        .inverse_transform_point(&Point2::from(b.translation.vector))
        .coords
        / res;
    let (dc, dr) = (d.x.round(), d.y.round());
    let whole = (d.x - dc).abs() < 1e-6 && (d.y - dr).abs() < 1e-6;
    (whole && dc.abs() < 1e9 && dr.abs() < 1e9).then_some((dc as i64, dr as i64))
}

/// Sums over the canvas.
struct Canvas {
    res: f64,
    merged_from_lattice: Se2,
    /// Canvas cell (0, 0) in lattice cells.
    col0: i64,
    row0: i64,
    geometry: GridGeometry,
    sums: Vec<i32>,
    counts: Vec<u16>,
    cells: Vec<i8>,
}

/// Composes the same maps again and again, redoing only what changed; see the module docs.
pub struct Compositor {
    options: ComposeOptions,
    table: LogOdds,
    slack_cells: u32,
    canvas: Option<Canvas>,
    layers: BTreeMap<u64, Layer>,
    /// New revisions patched in place, for tests.
    patched: u64,
}

impl std::fmt::Debug for Compositor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Compositor")
            .field("layers", &self.layers.len())
            .finish_non_exhaustive()
    }
}

fn finite(t: &Se2) -> bool {
    t.translation.vector.iter().all(|v| v.is_finite()) && t.rotation.angle().is_finite()
}

fn same(a: &Se2, b: &Se2) -> bool {
    a.translation.vector == b.translation.vector && a.rotation.angle() == b.rotation.angle()
}

impl Compositor {
    /// A compositor with nothing composed yet. `slack_cells` of room are kept around the
    /// extent on each side when the canvas is (re)built, for maps that grow.
    pub fn new(options: ComposeOptions, slack_cells: u32) -> Result<Self, ComposeError> {
        Ok(Self {
            table: LogOdds::new(&options)?,
            options,
            slack_cells,
            canvas: None,
            layers: BTreeMap::new(),
            patched: 0,
        })
    }

    /// New revisions patched in place so far.
    #[cfg(test)]
    pub(super) fn patched(&self) -> u64 {
        self.patched
    }

    /// The merged grid of `items` (the first is the reference; see [`super::compose`]).
    pub fn update(&mut self, items: &[ComposeItem<'_>]) -> Result<OccupancyGrid, ComposeError> {
        let Some(reference) = items.first() else {
            return Err(ComposeError::NoInputs);
        };
        for (index, item) in items.iter().enumerate() {
            if !finite(&item.input.merged_from_map) {
                return Err(ComposeError::NonFiniteTransform { index });
            }
        }
        let res = items
            .iter()
            .map(|i| i.input.grid.geometry().res_m_per_cell())
            .fold(f64::INFINITY, f64::min);
        let merged_from_lattice =
            reference.input.merged_from_map * reference.input.grid.geometry().map_from_grid();
        if let Some(c) = &mut self.canvas {
            if !c.move_lattice(res, merged_from_lattice) {
                self.canvas = None;
                self.layers.clear();
            }
        }
        // Known bounds: scanning costs as much as sampling, so unchanged inputs reuse theirs.
        let known: Vec<Option<CellRect>> = items
            .iter()
            .map(|item| match self.layers.get(&item.id) {
                Some(layer) if layer.holds(item) => layer.known,
                _ => item.input.grid.known_bounds(),
            })
            .collect();
        let inputs = items.iter().map(|i| i.input).zip(known.iter().copied());
        let Some((c0, r0, c1, r1)) = extent(inputs, &merged_from_lattice, res) else {
            let empty = GridGeometry::new(0, 0, res, merged_from_lattice)?;
            return Ok(OccupancyGrid::filled(empty, UNKNOWN));
        };
        let margin = f64::from(self.options.margin_cells);
        let (c0, r0, c1, r1) = (c0 - margin, r0 - margin, c1 + margin, r1 + margin);
        check_size(c1 - c0, r1 - r0, self.options.max_cells)?;
        let fits = self.canvas.as_ref().is_some_and(|c| {
            let (w, h) = (
                i64::from(c.geometry.width()),
                i64::from(c.geometry.height()),
            );
            c0 as i64 >= c.col0
                && r0 as i64 >= c.row0
                && c1 as i64 <= c.col0 + w
                && r1 as i64 <= c.row0 + h
        });
        if !fits {
            // Grown around the old canvas where the limit allows, keeping every layer: maps
            // that grow past the slack, as exploring robots' do, cost a copy, not a resample.
            let slack = f64::from(self.slack_cells);
            let max_cells = self.options.max_cells as f64;
            let layers = &mut self.layers;
            let grown = self.canvas.take().and_then(|old| {
                let (w, h) = (
                    f64::from(old.geometry.width()),
                    f64::from(old.geometry.height()),
                );
                let (oc0, or0) = (old.col0 as f64, old.row0 as f64);
                let rect = (
                    (c0 - slack).min(oc0),
                    (r0 - slack).min(or0),
                    (c1 + slack).max(oc0 + w),
                    (r1 + slack).max(or0 + h),
                );
                if (rect.2 - rect.0) * (rect.3 - rect.1) > max_cells {
                    return None;
                }
                let mut new = Canvas::blank(res, merged_from_lattice, rect).ok()?;
                new.take_over(&old, layers);
                Some(new)
            });
            self.canvas = match grown {
                Some(canvas) => Some(canvas),
                None => {
                    self.layers.clear();
                    Some(self.canvas_for(res, merged_from_lattice, (c0, r0, c1, r1))?)
                }
            };
        }
        let Some(canvas) = self.canvas.as_mut() else {
            return Err(ComposeError::NoInputs);
        };

        // Inputs that left: take their cells out.
        let ids: Vec<u64> = items.iter().map(|i| i.id).collect();
        let gone: Vec<u64> = self
            .layers
            .keys()
            .copied()
            .filter(|id| !ids.contains(id))
            .collect();
        for id in gone {
            if let Some(layer) = self.layers.remove(&id) {
                layer.remove(canvas, &self.table);
            }
        }
        // Inputs that changed: patched where only their cells changed, else out with the
        // old cells and in with the new.
        for (item, known) in items.iter().zip(known) {
            let unchanged = self.layers.get(&item.id).is_some_and(|l| {
                l.holds(item)
                    && same(&l.merged_from_map, &item.input.merged_from_map)
                    && l.warp.as_ref() == item.input.bent()
            });
            if unchanged {
                continue;
            }
            let layer = match self.layers.remove(&item.id) {
                Some(mut layer) => {
                    if layer.patch(item, known, canvas, &self.table) {
                        self.patched += 1;
                    } else {
                        layer.remove(canvas, &self.table);
                        layer = Layer::sample(item, known, canvas, &self.table);
                    }
                    layer
                }
                None => Layer::sample(item, known, canvas, &self.table),
            };
            self.layers.insert(item.id, layer);
        }
        canvas.crop(c0 as i64, r0 as i64, c1 as i64, r1 as i64)
    }

    fn canvas_for(
        &self,
        res: f64,
        merged_from_lattice: Se2,
        (c0, r0, c1, r1): (f64, f64, f64, f64),
    ) -> Result<Canvas, ComposeError> {
        let mut slack = f64::from(self.slack_cells);
        let within =
            |s: f64| (c1 - c0 + 2.0 * s) * (r1 - r0 + 2.0 * s) <= self.options.max_cells as f64;
        if !within(slack) {
            slack = 0.0;
        }
        Canvas::blank(
            res,
            merged_from_lattice,
            (c0 - slack, r0 - slack, c1 + slack, r1 + slack),
        )
    }
}

impl Canvas {
    /// An empty canvas over lattice cells `c0..c1 × r0..r1` (whole numbers).
    fn blank(
        res: f64,
        merged_from_lattice: Se2,
        (c0, r0, c1, r1): (f64, f64, f64, f64),
    ) -> Result<Canvas, ComposeError> {
        let size = ((c1 - c0) as u32, (r1 - r0) as u32);
        let geometry = lattice_rect(&merged_from_lattice, res, (c0, r0), size)?;
        let len = geometry.len();
        Ok(Canvas {
            res,
            merged_from_lattice,
            col0: c0 as i64,
            row0: r0 as i64,
            geometry,
            sums: vec![0; len],
            counts: vec![0; len],
            cells: vec![UNKNOWN; len],
        })
    }

    /// Copies `old` (on the same lattice, inside this canvas) in, and moves the layers'
    /// areas to this canvas's cells.
    fn take_over(&mut self, old: &Canvas, layers: &mut BTreeMap<u64, Layer>) {
        // Both are non-negative: this canvas contains the old one.
        let dc = usize::try_from(old.col0 - self.col0).unwrap_or(0);
        let dr = usize::try_from(old.row0 - self.row0).unwrap_or(0);
        let (ow, w) = (
            old.geometry.width() as usize,
            self.geometry.width() as usize,
        );
        for r in 0..old.geometry.height() as usize {
            let (from, to) = (r * ow, (r + dr) * w + dc);
            self.sums[to..to + ow].copy_from_slice(&old.sums[from..from + ow]);
            self.counts[to..to + ow].copy_from_slice(&old.counts[from..from + ow]);
            self.cells[to..to + ow].copy_from_slice(&old.cells[from..from + ow]);
        }
        for layer in layers.values_mut() {
            let a = &mut layer.area;
            (a.c0, a.c1, a.r0, a.r1) = (a.c0 + dc, a.c1 + dc, a.r0 + dr, a.r1 + dr);
        }
    }

    fn add(&mut self, i: usize, v: i8, table: &LogOdds) {
        if let (Some(sum), Some(count)) = (self.sums.get_mut(i), self.counts.get_mut(i)) {
            *sum += table.of(v);
            *count += 1;
        }
    }

    fn take(&mut self, i: usize, v: i8, table: &LogOdds) {
        if let (Some(sum), Some(count)) = (self.sums.get_mut(i), self.counts.get_mut(i)) {
            *sum -= table.of(v);
            *count = count.saturating_sub(1);
        }
    }

    fn cell_of(&self, i: usize, table: &LogOdds) -> Option<i8> {
        let (&sum, &count) = (self.sums.get(i)?, self.counts.get(i)?);
        Some(if count == 0 {
            UNKNOWN
        } else {
            table.value(sum)
        })
    }

    /// Re-reads the cells of `area` from their sums.
    fn refresh(&mut self, area: &Area, table: &LogOdds) {
        let w = self.geometry.width() as usize;
        for row in area.r0..area.r1 {
            for i in row * w + area.c0..row * w + area.c1 {
                if let Some(v) = self.cell_of(i, table) {
                    self.cells[i] = v;
                }
            }
        }
    }

    /// Re-reads the cells at `index` from their sums.
    fn refresh_cells(&mut self, index: &[u32], table: &LogOdds) {
        for &i in index {
            let i = i as usize;
            if let Some(v) = self.cell_of(i, table) {
                self.cells[i] = v;
            }
        }
    }

    /// The canvas cells that samples of `rect` (input cells of `input`) can land on: the
    /// bounding box of its corners, a cell of slack on every side, within the canvas.
    fn reach(&self, input: &ComposeInput<'_>, rect: CellRect) -> Area {
        let (lo, hi) = input_box(
            input,
            &rect,
            &self.geometry.map_from_grid().inverse(),
            self.geometry.res_m_per_cell(),
        );
        let (w, h) = (
            f64::from(self.geometry.width()),
            f64::from(self.geometry.height()),
        );
        // `max`/`min` rather than `clamp`: they cannot panic, even on NaN.
        let clip = |v: f64, len: f64| v.max(0.0).min(len) as usize;
        let (c0, r0) = (clip(lo.x.floor() - 1.0, w), clip(lo.y.floor() - 1.0, h));
        let (c1, r1) = (clip(hi.x.ceil() + 1.0, w), clip(hi.y.ceil() + 1.0, h));
        Area {
            c0,
            r0,
            c1: c1.max(c0),
            r1: r1.max(r0),
        }
    }

    /// Follows the reference to `merged_from_lattice` at resolution `res`; `false` when that
    /// is not this canvas's lattice (another resolution, axes, or a move by part of a cell).
    fn move_lattice(&mut self, res: f64, merged_from_lattice: Se2) -> bool {
        if self.res != res {
            return false;
        }
        if same(&self.merged_from_lattice, &merged_from_lattice) {
            return true;
        }
        let (a, b) = (self.merged_from_lattice, merged_from_lattice);
        // The rotations must agree to rounding, as composing the same lattice gives.
        if a.rotation.angle_to(&b.rotation).abs() > 1e-12 {
            return false;
        }
        let Some((dc, dr)) = whole_cells(&a, &b, res) else {
            return false;
        };
        // The canvas stays where it is; only its address in the new lattice changes.
        self.col0 -= dc;
        self.row0 -= dr;
        self.merged_from_lattice = merged_from_lattice;
        true
    }

    /// The cells of lattice rectangle `c0..c1 × r0..r1` (inside the canvas) as a grid.
    fn crop(&self, c0: i64, r0: i64, c1: i64, r1: i64) -> Result<OccupancyGrid, ComposeError> {
        let (width, height) = ((c1 - c0) as u32, (r1 - r0) as u32);
        let geometry = lattice_rect(
            &self.merged_from_lattice,
            self.res,
            (c0 as f64, r0 as f64),
            (width, height),
        )?;
        let canvas_w = self.geometry.width() as usize;
        let (dc, dr) = ((c0 - self.col0) as usize, (r0 - self.row0) as usize);
        let mut cells = Vec::with_capacity(geometry.len());
        for row in 0..height as usize {
            let start = (dr + row) * canvas_w + dc;
            cells.extend_from_slice(self.cells.get(start..start + width as usize).unwrap_or(&[]));
        }
        Ok(OccupancyGrid::new(geometry, cells)?)
    }
}
