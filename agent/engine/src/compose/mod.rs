//! Composing the merged map (merge stage 9): many grids, each with its pose in the merged frame,
//! fused into one [`OccupancyGrid`].
//!
//! **Frame and lattice.** The output lives in the merged frame (usually map 0's frame: each
//! input gives `merged_from_map`). Its resolution is the finest input's. Its grid axes are those
//! of the reference input `inputs[0]` (`merged_from_map · map_from_grid`), and its cell corners
//! lie on the reference grid's lattice at the output resolution, so at equal resolution every
//! output cell coincides with a reference cell: composing map 0 alone gives back map 0's cells
//! exactly (on an extent cropped or grown to its known cells plus a margin). The extent is the
//! bounding box of every input's known cells in that lattice, plus `margin_cells`, and must not
//! exceed `max_cells`: a wildly wrong transform gives an error instead of a huge allocation.
//!
//! **Sampling.** Each output cell centre is mapped into each input grid and read by nearest
//! neighbour. Input cell coordinates are affine in the output `(col, row)`, so rows are walked
//! incrementally (as [`OccupancyGrid::resample_nearest`] does), and only over the part of each
//! row that falls inside the input's known bounds.
//!
//! **Fusion** is in log-odds, so every observation counts and none is final. Trinary maps hold
//! 0 and 100, whose log-odds are infinite, so values are first squeezed into
//! `[p_free_clamp, p_occ_clamp]`, piecewise linearly with 50 fixed at 0.5 (no evidence): 0 maps
//! to `p_free_clamp`, 100 to `p_occ_clamp`. (A plain clamp of `v/100` would turn a lone map's
//! 0 into 12 and merge 1..=11 together; the squeeze keeps every value distinct, so it can be
//! undone.) The log-odds of every input that knows a cell are summed and the sum mapped back
//! through the inverse squeeze, rounded, to 0..=100. A cell known by exactly one input keeps that
//! input's value exactly. Unknown never overwrites known: a cell is unknown in the output only if
//! no input knows it.
//!
//! The clamps are asymmetric on purpose: `|logit(p_occ_clamp)|` (3.48 at 0.97) exceeds
//! `|logit(p_free_clamp)|` (1.99 at 0.12), so one robot's wall over another robot's free cell
//! (a slight misalignment, a thin wall seen from one side only, a door since opened) stays a
//! wall (84), while two robots' free against one wall gives an uncertain 34, not a wall. Free
//! space is seen everywhere and is cheap evidence; walls are what navigation must not lose.

mod compositor;
mod sample;

pub use compositor::{ComposeItem, Compositor};

use crate::geometry::Se2;
use crate::grid::{CellRect, GridError, GridGeometry, OccupancyGrid, UNKNOWN};
use crate::warp::Warp;
use nalgebra::{Point2, Vector2};

/// One grid to compose and where it goes.
#[derive(Clone, Copy, Debug)]
pub struct ComposeInput<'a> {
    /// The input map.
    pub grid: &'a OccupancyGrid,
    /// Takes the input's map-frame points into the merged frame (for a map that bends, its
    /// best rigid fit: the reference input's lattice follows it).
    pub merged_from_map: Se2,
    /// A map that bends: the warp that carries it instead of `merged_from_map` (see
    /// [`crate::warp`]). Each output cell is read through the warp's inverse, so pieces meet
    /// without tears or steps.
    pub warp: Option<&'a Warp>,
}

impl<'a> ComposeInput<'a> {
    /// A grid placed by one rigid transform.
    pub fn rigid(grid: &'a OccupancyGrid, merged_from_map: Se2) -> Self {
        Self {
            grid,
            merged_from_map,
            warp: None,
        }
    }

    /// The warp, unless it is one rigid transform (then `merged_from_map` carries the map).
    fn bent(&self) -> Option<&'a Warp> {
        self.warp.filter(|w| !w.is_rigid())
    }
}

/// Fusion clamps and size limits of [`compose`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ComposeOptions {
    /// Probability a free cell (value 0) stands for, in (0, 0.5). Default 0.12 (see the module
    /// docs for why it is weaker than the occupied clamp).
    pub p_free_clamp: f64,
    /// Probability an occupied cell (value 100) stands for, in (0.5, 1). Default 0.97.
    pub p_occ_clamp: f64,
    /// Unknown cells added around the known extent on every side. Default 1.
    pub margin_cells: u32,
    /// Most output cells (width × height). Default 64 Mi: 256 MiB of accumulator plus 64 MiB
    /// of cells, a 400 m square at 5 cm.
    pub max_cells: u64,
}

impl Default for ComposeOptions {
    fn default() -> Self {
        Self {
            p_free_clamp: 0.12,
            p_occ_clamp: 0.97,
            margin_cells: 1,
            max_cells: 64 << 20,
        }
    }
}

/// Why a merged map could not be composed.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum ComposeError {
    /// Nothing to compose.
    #[error("no input maps to compose")]
    NoInputs,
    /// An input's `merged_from_map` is not finite.
    #[error("input {index} has a non-finite transform into the merged frame")]
    NonFiniteTransform {
        /// Index of the input.
        index: usize,
    },
    /// The clamps must satisfy `0 < p_free_clamp < 0.5 < p_occ_clamp < 1`.
    #[error("fusion clamps free {p_free} / occupied {p_occ} must satisfy 0 < free < 0.5 < occ < 1")]
    BadClamps {
        /// `p_free_clamp` given.
        p_free: f64,
        /// `p_occ_clamp` given.
        p_occ: f64,
    },
    /// The merged extent is larger than `max_cells` (usually a wrong transform).
    #[error(
        "merged map would be {width_cells:.0} x {height_cells:.0} cells, over the limit of \
         {max_cells}; an input transform is probably wrong"
    )]
    TooLarge {
        /// Columns the extent needs.
        width_cells: f64,
        /// Rows the extent needs.
        height_cells: f64,
        /// The limit.
        max_cells: u64,
    },
    /// The output geometry could not be built.
    #[error(transparent)]
    Grid(#[from] GridError),
}

/// Fuses `inputs` into one grid in the merged frame; see the module docs.
///
/// When no input knows any cell the result is an empty (0 × 0) grid at the reference origin.
/// A [`Compositor`] gives the same result and, kept across calls, redoes only what changed.
pub fn compose(
    inputs: &[ComposeInput<'_>],
    options: &ComposeOptions,
) -> Result<OccupancyGrid, ComposeError> {
    let Some(reference) = inputs.first() else {
        return Err(ComposeError::NoInputs);
    };
    let table = LogOdds::new(options)?;
    for (index, input) in inputs.iter().enumerate() {
        let t = &input.merged_from_map;
        if !(t.translation.vector.iter().all(|v| v.is_finite()) && t.rotation.angle().is_finite()) {
            return Err(ComposeError::NonFiniteTransform { index });
        }
    }
    let res = inputs
        .iter()
        .map(|i| i.grid.geometry().res_m_per_cell())
        .fold(f64::INFINITY, f64::min);
    let merged_from_lattice = reference.merged_from_map * reference.grid.geometry().map_from_grid();
    let empty = || GridGeometry::new(0, 0, res, merged_from_lattice);

    // Scanning for known cells costs as much as sampling them: do it once per input.
    let known: Vec<Option<CellRect>> = inputs.iter().map(|i| i.grid.known_bounds()).collect();
    let Some((c0, r0, c1, r1)) = extent(
        inputs.iter().copied().zip(known.iter().copied()),
        &merged_from_lattice,
        res,
    ) else {
        return Ok(OccupancyGrid::filled(empty()?, UNKNOWN));
    };
    let margin = f64::from(options.margin_cells);
    let (c0, r0, c1, r1) = (c0 - margin, r0 - margin, c1 + margin, r1 + margin);
    let (width_cells, height_cells) = (c1 - c0, r1 - r0);
    check_size(width_cells, height_cells, options.max_cells)?;
    let size = (width_cells as u32, height_cells as u32);
    let geometry = lattice_rect(&merged_from_lattice, res, (c0, r0), size)?;

    let mut cells = vec![UNKNOWN; geometry.len()];
    let mut sums = vec![0i32; geometry.len()];
    for (input, rect) in inputs.iter().zip(&known) {
        if let Some(rect) = *rect {
            let w = geometry.width() as usize;
            sample::sample(input, rect, &geometry, |r, c, v| {
                let i = r * w + c;
                if v == UNKNOWN {
                    return;
                }
                if let (Some(cell), Some(sum)) = (cells.get_mut(i), sums.get_mut(i)) {
                    if *cell == UNKNOWN {
                        *cell = v;
                        *sum = table.of(v);
                    } else {
                        *cell = SEVERAL;
                        *sum += table.of(v);
                    }
                }
            });
        }
    }
    for (cell, &sum) in cells.iter_mut().zip(&sums) {
        if *cell == SEVERAL {
            *cell = table.value(sum);
        }
    }
    Ok(OccupancyGrid::new(geometry, cells)?)
}

/// The bounding box, in cells of `res_out` of the frame `out_from_merged` leads to, of the
/// input cells `rect` of `input` where it is placed, rigid or through its warp (whose image of
/// the rectangle is bounded by the image of its border, sampled every few cells, with a cell
/// of slack for the curve between samples).
fn input_box(
    input: &ComposeInput<'_>,
    rect: &CellRect,
    out_from_merged: &Se2,
    res_out: f64,
) -> (Point2<f64>, Point2<f64>) {
    let g = input.grid.geometry();
    let res_in = g.res_m_per_cell();
    let Some(warp) = input.bent() else {
        // The corners bound a rigid image; dividing by the output resolution keeps the order.
        let out_from_grid = out_from_merged * input.merged_from_map * g.map_from_grid();
        let (lo, hi) = rect.bounds_m(res_in, &out_from_grid);
        return (lo / res_out, hi / res_out);
    };
    let (mut lo, mut hi) = (
        Point2::new(f64::INFINITY, f64::INFINITY),
        Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    let (c0, r0) = (f64::from(rect.col), f64::from(rect.row));
    let (c1, r1) = (c0 + f64::from(rect.width), r0 + f64::from(rect.height));
    let mut visit = |c: f64, r: f64| {
        let p = g.map_from_grid() * Point2::new(c * res_in, r * res_in);
        let q = out_from_merged * warp.apply(p) / res_out;
        lo = lo.inf(&q);
        hi = hi.sup(&q);
    };
    let steps = |len: u32| (len / BORDER_STEP_CELLS).max(1);
    for k in 0..=steps(rect.width) {
        let c = c0 + (c1 - c0) * f64::from(k) / f64::from(steps(rect.width));
        visit(c, r0);
        visit(c, r1);
    }
    for k in 0..=steps(rect.height) {
        let r = r0 + (r1 - r0) * f64::from(k) / f64::from(steps(rect.height));
        visit(c0, r);
        visit(c1, r);
    }
    let slack = Vector2::new(1.0, 1.0);
    (lo - slack, hi + slack)
}

/// Border sampling of a warped input's box, input cells.
const BORDER_STEP_CELLS: u32 = 8;

/// The known extent of `inputs` (each with its known cells, if any) in lattice cells, snapped
/// to whole cells: `(c0, r0, c1, r1)`; `None` when nothing is known.
fn extent<'a>(
    inputs: impl IntoIterator<Item = (ComposeInput<'a>, Option<CellRect>)>,
    merged_from_lattice: &Se2,
    res: f64,
) -> Option<(f64, f64, f64, f64)> {
    let (mut lo, mut hi) = (
        Point2::new(f64::INFINITY, f64::INFINITY),
        Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    for (input, rect) in inputs {
        let Some(rect) = rect else {
            continue;
        };
        let (a, b) = input_box(&input, &rect, &merged_from_lattice.inverse(), res);
        lo = lo.inf(&a);
        hi = hi.sup(&b);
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

/// An extent of `width_cells` x `height_cells` within `max_cells` (a wrong transform gives
/// an error here, not a huge allocation).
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

/// The geometry of the lattice cells `c0..c0 + width` x `r0..r0 + height` (whole numbers),
/// at `res`: the output's, a compositor's canvas and its crops are all laid out this way.
fn lattice_rect(
    merged_from_lattice: &Se2,
    res: f64,
    (c0, r0): (f64, f64),
    (width, height): (u32, u32),
) -> Result<GridGeometry, GridError> {
    let origin = merged_from_lattice * Se2::translation(c0 * res, r0 * res);
    GridGeometry::new(width, height, res, origin)
}

/// Marks, during fusion, a cell that more than one input knows (its value is in the sums).
const SEVERAL: i8 = -2;

/// Fixed-point scale of log-odds sums: integer sums add and subtract exactly, so a compositor
/// that removes an input gets what it would have got without it. One unit is 1/4096; adjacent
/// values differ by at least 0.03 in log-odds, so a lone value always reads back exactly.
const LOGODDS_SCALE: f64 = 4096.0;

/// Log-odds of each input value, and the boundaries that turn a sum back into a value.
struct LogOdds {
    of_value: [i32; 101],
    /// The value of every sum from `lut_lo` on: sums below read 0, sums past the end 100.
    /// (A search over the 100 boundaries per cell cost more than sampling the cell.)
    lut: Vec<i8>,
    lut_lo: i32,
}

impl LogOdds {
    fn new(options: &ComposeOptions) -> Result<Self, ComposeError> {
        let (pf, po) = (options.p_free_clamp, options.p_occ_clamp);
        if !(pf > 0.0 && pf < 0.5 && po > 0.5 && po < 1.0) {
            return Err(ComposeError::BadClamps {
                p_free: pf,
                p_occ: po,
            });
        }
        let logit = |v: f64| {
            let p = if v <= 50.0 {
                pf + (0.5 - pf) * v / 50.0
            } else {
                0.5 + (po - 0.5) * (v - 50.0) / 50.0
            };
            (p / (1.0 - p)).ln() * LOGODDS_SCALE
        };
        // `thresholds[k]` is the scaled log-odds of value `k + 0.5`; increasing.
        let thresholds: [f64; 100] = std::array::from_fn(|k| logit(k as f64 + 0.5));
        let lut_lo = thresholds[0].floor() as i32;
        let lut_hi = thresholds[99].ceil() as i32;
        let lut = (lut_lo..=lut_hi)
            .map(|sum| thresholds.partition_point(|&t| t <= f64::from(sum)) as i8)
            .collect();
        Ok(Self {
            of_value: std::array::from_fn(|v| logit(v as f64).round() as i32),
            lut,
            lut_lo,
        })
    }

    /// Scaled log-odds of a known value (0..=100).
    fn of(&self, v: i8) -> i32 {
        self.of_value[v.clamp(0, 100) as usize]
    }

    /// The value (0..=100) whose log-odds interval holds `sum`.
    fn value(&self, sum: i32) -> i8 {
        if sum < self.lut_lo {
            return 0;
        }
        let offset = usize::try_from(i64::from(sum) - i64::from(self.lut_lo)).unwrap_or(usize::MAX);
        self.lut.get(offset).copied().unwrap_or(100)
    }
}

#[cfg(test)]
mod tests;
