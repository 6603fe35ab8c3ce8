//! Incremental composition: a canvas of log-odds sums kept between calls, and per input the
//! cells it added, so that an update subtracts what changed, adds it again and re-reads only
//! the cells it touched. A live agent recomposes at 20 Hz while one peer's map grows; redoing
//! the other maps each time would cost them all.
//!
//! The canvas is the output lattice (see the [module docs](super)) over the inputs' known
//! extent plus some slack, so growing maps rarely force a rebuild. It is rebuilt, with every
//! input, when the reference input moves, the resolution changes or the extent outgrows it.

use super::sample::sample;
use super::{ComposeError, ComposeInput, ComposeOptions, LogOdds, known_rect};
use crate::geometry::Se2;
use crate::grid::{CellRect, GridGeometry, OccupancyGrid, UNKNOWN};
use nalgebra::Point2;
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

/// What one input added to the canvas.
struct Layer {
    revision: u64,
    geometry: GridGeometry,
    merged_from_map: Se2,
    known: Option<CellRect>,
    /// Canvas indices and the value sampled there.
    index: Vec<u32>,
    value: Vec<i8>,
}

impl Layer {
    /// Whether this layer was sampled from `item`'s grid: same revision and same geometry (a
    /// caller that reuses a revision for other cells of the same size gets stale cells, never
    /// a read out of bounds).
    fn holds(&self, item: &ComposeItem<'_>) -> bool {
        self.revision == item.revision && self.geometry == *item.input.grid.geometry()
    }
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
        })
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
        let lattice_moved = self
            .canvas
            .as_ref()
            .is_some_and(|c| c.res != res || !same(&c.merged_from_lattice, &merged_from_lattice));
        if lattice_moved {
            self.canvas = None;
            self.layers.clear();
        }
        // Known bounds: scanning costs as much as sampling, so unchanged inputs reuse theirs.
        let known: Vec<Option<CellRect>> = items
            .iter()
            .map(|item| match self.layers.get(&item.id) {
                Some(layer) if layer.holds(item) => layer.known,
                _ => known_rect(item.input.grid),
            })
            .collect();
        let Some((c0, r0, c1, r1)) = extent(items, &known, &merged_from_lattice, res) else {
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
            self.layers.clear();
            self.canvas = Some(self.canvas_for(res, merged_from_lattice, (c0, r0, c1, r1))?);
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
                canvas.remove(&layer, &self.table);
                canvas.refresh(&layer.index, &self.table);
            }
        }
        // Inputs that changed: out with the old cells, in with the new.
        for (item, known) in items.iter().zip(known) {
            let unchanged = self.layers.get(&item.id).is_some_and(|l| {
                l.holds(item) && same(&l.merged_from_map, &item.input.merged_from_map)
            });
            if unchanged {
                continue;
            }
            if let Some(old) = self.layers.remove(&item.id) {
                canvas.remove(&old, &self.table);
                canvas.refresh(&old.index, &self.table);
            }
            let mut layer = Layer {
                revision: item.revision,
                geometry: *item.input.grid.geometry(),
                merged_from_map: item.input.merged_from_map,
                known,
                index: Vec::new(),
                value: Vec::new(),
            };
            if let Some(rect) = known {
                // About one sample per known-rect cell at the output resolution.
                let scale = item.input.grid.geometry().res_m_per_cell() / res;
                let area = f64::from(rect.width) * f64::from(rect.height) * scale * scale;
                let capacity = (area * 1.05) as usize + 16;
                layer.index.reserve(capacity.min(canvas.sums.len()));
                layer.value.reserve(capacity.min(canvas.sums.len()));
                let (sums, counts, table) = (&mut canvas.sums, &mut canvas.counts, &self.table);
                sample(&item.input, rect, &canvas.geometry, |i, v| {
                    if let (Some(sum), Some(count)) = (sums.get_mut(i), counts.get_mut(i)) {
                        *sum += table.of(v);
                        *count += 1;
                        // Canvas indices fit u32: the canvas is at most `max_cells` (checked).
                        layer.index.push(i as u32);
                        layer.value.push(v);
                    }
                });
            }
            canvas.refresh(&layer.index, &self.table);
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
        let (c0, r0, c1, r1) = (c0 - slack, r0 - slack, c1 + slack, r1 + slack);
        let (width, height) = ((c1 - c0) as u32, (r1 - r0) as u32);
        let geometry = GridGeometry::new(
            width,
            height,
            res,
            merged_from_lattice * Se2::translation(c0 * res, r0 * res),
        )?;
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
}

/// The inputs' known extent in lattice cells, snapped to whole cells: `(c0, r0, c1, r1)`.
fn extent(
    items: &[ComposeItem<'_>],
    known: &[Option<CellRect>],
    merged_from_lattice: &Se2,
    res: f64,
) -> Option<(f64, f64, f64, f64)> {
    let (mut lo, mut hi) = (
        Point2::new(f64::INFINITY, f64::INFINITY),
        Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    for (item, rect) in items.iter().zip(known) {
        let Some(rect) = *rect else {
            continue;
        };
        let g = item.input.grid.geometry();
        let lattice_from_grid =
            merged_from_lattice.inverse() * item.input.merged_from_map * g.map_from_grid();
        let r = g.res_m_per_cell();
        for (c, rr) in [
            (rect.col, rect.row),
            (rect.col + rect.width, rect.row),
            (rect.col, rect.row + rect.height),
            (rect.col + rect.width, rect.row + rect.height),
        ] {
            let p = lattice_from_grid * Point2::new(f64::from(c) * r, f64::from(rr) * r) / res;
            lo = lo.inf(&p);
            hi = hi.sup(&p);
        }
    }
    if lo.x > hi.x {
        return None;
    }
    // Snap to whole cells, forgiving rounding noise on exact lattice corners.
    Some((
        (lo.x + 1e-9).floor(),
        (lo.y + 1e-9).floor(),
        (hi.x - 1e-9).ceil(),
        (hi.y - 1e-9).ceil(),
    ))
}

fn check_size(width_cells: f64, height_cells: f64, max_cells: u64) -> Result<(), ComposeError> {
    // Written so that NaN fails too.
    let fits = width_cells * height_cells <= max_cells as f64
        && width_cells <= f64::from(u32::MAX)
        && height_cells <= f64::from(u32::MAX);
    if fits {
        Ok(())
    } else {
        Err(ComposeError::TooLarge {
            width_cells,
            height_cells,
            max_cells,
        })
    }
}

impl Canvas {
    fn remove(&mut self, layer: &Layer, table: &LogOdds) {
        for (&i, &v) in layer.index.iter().zip(&layer.value) {
            let i = i as usize;
            if let (Some(sum), Some(count)) = (self.sums.get_mut(i), self.counts.get_mut(i)) {
                *sum -= table.of(v);
                *count = count.saturating_sub(1);
            }
        }
    }

    /// Re-reads the cells at `index` from their sums.
    fn refresh(&mut self, index: &[u32], table: &LogOdds) {
        for &i in index {
            let i = i as usize;
            if let (Some(cell), Some(&sum), Some(&count)) =
                (self.cells.get_mut(i), self.sums.get(i), self.counts.get(i))
            {
                *cell = if count == 0 {
                    UNKNOWN
                } else {
                    table.value(sum)
                };
            }
        }
    }

    /// The cells of lattice rectangle `c0..c1 × r0..r1` (inside the canvas) as a grid.
    fn crop(&self, c0: i64, r0: i64, c1: i64, r1: i64) -> Result<OccupancyGrid, ComposeError> {
        let (width, height) = ((c1 - c0) as u32, (r1 - r0) as u32);
        let res = self.res;
        let geometry = GridGeometry::new(
            width,
            height,
            res,
            self.merged_from_lattice * Se2::translation(c0 as f64 * res, r0 as f64 * res),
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
