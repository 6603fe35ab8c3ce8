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

use crate::geometry::Se2;
use crate::grid::{CellRect, GridError, GridGeometry, OccupancyGrid, UNKNOWN};
use nalgebra::{Point2, Vector2};

/// One grid to compose and where it goes.
#[derive(Clone, Copy, Debug)]
pub struct ComposeInput<'a> {
    /// The input map.
    pub grid: &'a OccupancyGrid,
    /// Takes the input's map-frame points into the merged frame.
    pub merged_from_map: Se2,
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

    // Extent in lattice cells (reference grid frame divided by the output resolution).
    let (mut lo, mut hi) = (
        Point2::new(f64::INFINITY, f64::INFINITY),
        Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    // Scanning for known cells costs as much as sampling them: do it once per input.
    let known: Vec<Option<CellRect>> = inputs.iter().map(|i| known_rect(i.grid)).collect();
    for (input, rect) in inputs.iter().zip(&known) {
        let Some(rect) = *rect else {
            continue;
        };
        let g = input.grid.geometry();
        let lattice_from_grid =
            merged_from_lattice.inverse() * input.merged_from_map * g.map_from_grid();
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
        return Ok(OccupancyGrid::filled(empty()?, UNKNOWN));
    }
    // Snap to whole cells, forgiving rounding noise on exact lattice corners.
    let margin = f64::from(options.margin_cells);
    let (c0, r0) = (
        (lo.x + 1e-9).floor() - margin,
        (lo.y + 1e-9).floor() - margin,
    );
    let (c1, r1) = ((hi.x - 1e-9).ceil() + margin, (hi.y - 1e-9).ceil() + margin);
    let (width_cells, height_cells) = (c1 - c0, r1 - r0);
    let too_large = ComposeError::TooLarge {
        width_cells,
        height_cells,
        max_cells: options.max_cells,
    };
    // Written so that NaN fails too.
    let fits = width_cells * height_cells <= options.max_cells as f64
        && width_cells <= f64::from(u32::MAX)
        && height_cells <= f64::from(u32::MAX);
    if !fits {
        return Err(too_large);
    }
    let (width, height) = (width_cells as u32, height_cells as u32);
    let geometry = GridGeometry::new(
        width,
        height,
        res,
        merged_from_lattice * Se2::translation(c0 * res, r0 * res),
    )?;

    let mut cells = vec![UNKNOWN; geometry.len()];
    let mut sums = vec![0f32; geometry.len()];
    for (input, rect) in inputs.iter().zip(&known) {
        if let Some(rect) = *rect {
            accumulate(input, rect, &geometry, &table, &mut cells, &mut sums);
        }
    }
    for (cell, &sum) in cells.iter_mut().zip(&sums) {
        if *cell == SEVERAL {
            *cell = table.value(sum);
        }
    }
    Ok(OccupancyGrid::new(geometry, cells)?)
}

/// The same rectangle as [`OccupancyGrid::known_bounds`], found by scanning each row from both
/// ends only as far as its first known cell; `known_bounds` divides at every known cell, which
/// on 1000x1000 maps cost as much as sampling them.
fn known_rect(grid: &OccupancyGrid) -> Option<CellRect> {
    let w = grid.width() as usize;
    let (mut c0, mut c1, mut rows) = (usize::MAX, 0, None);
    for (r, row) in grid.cells().chunks_exact(w.max(1)).enumerate() {
        let Some(first) = row.iter().position(|&v| v != UNKNOWN) else {
            continue;
        };
        let last = row.iter().rposition(|&v| v != UNKNOWN).unwrap_or(first);
        c0 = c0.min(first);
        c1 = c1.max(last);
        rows = Some(rows.map_or((r, r), |(r0, _)| (r0, r)));
    }
    let (r0, r1) = rows?;
    // Every index is below the grid's u32 width and height.
    Some(CellRect {
        col: c0 as u32,
        row: r0 as u32,
        width: (c1 - c0 + 1) as u32,
        height: (r1 - r0 + 1) as u32,
    })
}

/// Marks, during fusion, a cell that more than one input knows (its value is in the sums).
const SEVERAL: i8 = -2;

/// Log-odds of each input value, and the boundaries that turn a sum back into a value.
struct LogOdds {
    of_value: [f32; 101],
    /// `thresholds[k]` is the log-odds of value `k + 0.5`; increasing.
    thresholds: [f32; 100],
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
            (p / (1.0 - p)).ln() as f32
        };
        Ok(Self {
            of_value: std::array::from_fn(|v| logit(v as f64)),
            thresholds: std::array::from_fn(|k| logit(k as f64 + 0.5)),
        })
    }

    /// Log-odds of a known value (0..=100).
    fn of(&self, v: i8) -> f32 {
        self.of_value[v.clamp(0, 100) as usize]
    }

    /// The value (0..=100) whose log-odds interval holds `sum`.
    fn value(&self, sum: f32) -> i8 {
        self.thresholds.partition_point(|&t| t <= sum) as i8
    }
}

/// Adds one input's known cells into the output cells and log-odds sums.
fn accumulate(
    input: &ComposeInput<'_>,
    known: CellRect,
    out: &GridGeometry,
    table: &LogOdds,
    cells: &mut [i8],
    sums: &mut [f32],
) {
    let g = input.grid.geometry();
    let (res_in, res_out) = (g.res_m_per_cell(), out.res_m_per_cell());
    let in_grid_from_out_grid =
        (input.merged_from_map * g.map_from_grid()).inverse() * out.map_from_grid();
    let scale = res_out / res_in;
    let rot = in_grid_from_out_grid.rotation;
    let d_col = rot * Vector2::new(scale, 0.0);
    let d_row = rot * Vector2::new(0.0, scale);
    let half = Point2::new(0.5 * res_out, 0.5 * res_out);
    let start = (in_grid_from_out_grid * half) / res_in;
    // Known bounds in input cells, half-open.
    let (k_c0, k_r0) = (f64::from(known.col), f64::from(known.row));
    let (k_c1, k_r1) = (
        k_c0 + f64::from(known.width),
        k_r0 + f64::from(known.height),
    );
    // Output rows that can reach the known bounds: invert the corners.
    let out_from_in = in_grid_from_out_grid.inverse();
    let (mut row_lo, mut row_hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (c, r) in [(k_c0, k_r0), (k_c1, k_r0), (k_c0, k_r1), (k_c1, k_r1)] {
        let y = (out_from_in * Point2::new(c * res_in, r * res_in)).y / res_out;
        row_lo = row_lo.min(y);
        row_hi = row_hi.max(y);
    }
    let (w_out, h_out) = (f64::from(out.width()), f64::from(out.height()));
    let rows = clamp_range(row_lo.floor() - 1.0, row_hi.ceil() + 1.0, h_out);
    let (src, src_w) = (input.grid.cells(), g.width() as usize);
    let out_w = out.width() as usize;
    let one = f64::from(1u32 << FRAC_BITS);
    let (dx, dy) = (
        (d_col.x * one).round() as i64,
        (d_col.y * one).round() as i64,
    );
    let kw = u64::from(known.width) << FRAC_BITS;
    let kh = u64::from(known.height) << FRAC_BITS;
    // Walk the output in bands of rows and, within a band, in blocks of columns, so that the
    // input cells one block reads stay in cache (a rotated row alone touches a new input row
    // every few cells).
    for band_start in rows.clone().step_by(BLOCK) {
        let band = band_start..(band_start + BLOCK).min(rows.end);
        // Columns where each row's samples fall inside the known bounds, one cell of slack.
        let spans: Vec<std::ops::Range<usize>> = band
            .clone()
            .map(|r| {
                let a = start + d_row * r as f64;
                let (x0, x1) = span(a.x, d_col.x, k_c0, k_c1);
                let (y0, y1) = span(a.y, d_col.y, k_r0, k_r1);
                clamp_range(x0.max(y0).floor() - 1.0, x1.min(y1).ceil() + 1.0, w_out)
            })
            .collect();
        let lo = spans.iter().map(|s| s.start).min().unwrap_or(0);
        let hi = spans.iter().map(|s| s.end).max().unwrap_or(0);
        for block_start in (lo..hi).step_by(BLOCK) {
            let block_end = (block_start + BLOCK).min(hi);
            for (r, cols) in band.clone().zip(&spans) {
                let cols = cols.start.max(block_start)..cols.end.min(block_end);
                // Fixed point from each block's exact start: integer steps, one unsigned
                // compare per axis (negative wraps high), no float-to-int conversions.
                let p = start + d_row * r as f64 + d_col * cols.start as f64;
                let mut ux = ((p.x - k_c0) * one).floor() as i64;
                let mut uy = ((p.y - k_r0) * one).floor() as i64;
                let base = r * out_w;
                for c in cols {
                    if (ux as u64) < kw && (uy as u64) < kh {
                        let row = (uy >> FRAC_BITS) as usize + known.row as usize;
                        let v = src[row * src_w + (ux >> FRAC_BITS) as usize + known.col as usize];
                        if v != UNKNOWN {
                            let i = base + c;
                            if cells[i] == UNKNOWN {
                                cells[i] = v;
                                sums[i] = table.of(v);
                            } else {
                                cells[i] = SEVERAL;
                                sums[i] += table.of(v);
                            }
                        }
                    }
                    ux += dx;
                    uy += dy;
                }
            }
        }
    }
}

/// Output rows and columns per block of the sampling walk (see [`accumulate`]).
const BLOCK: usize = 64;

/// Fractional bits of the fixed-point input coordinates: steps are exact to 1e-6 cell, and
/// since each block restarts from floating point, drift stays below 1e-4 cell.
const FRAC_BITS: u32 = 20;

/// The `t` interval where `a + t·d` lies in `[lo, hi)` (all of it, or none, when `d` is ~0).
fn span(a: f64, d: f64, lo: f64, hi: f64) -> (f64, f64) {
    if d.abs() < 1e-12 {
        if a >= lo && a < hi {
            (f64::NEG_INFINITY, f64::INFINITY)
        } else {
            (f64::INFINITY, f64::NEG_INFINITY)
        }
    } else {
        let (t0, t1) = ((lo - a) / d, (hi - a) / d);
        (t0.min(t1), t0.max(t1))
    }
}

/// `lo..hi` clipped to `0..len` as indices (empty when `hi <= lo`).
fn clamp_range(lo: f64, hi: f64, len: f64) -> std::ops::Range<usize> {
    // `max`/`min` rather than `clamp`: they cannot panic, even on NaN.
    let lo = lo.max(0.0).min(len);
    let hi = hi.min(len).max(lo);
    lo as usize..hi as usize
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se2;
    use crate::grid::{FREE, OCCUPIED};
    use proptest::prelude::*;

    fn grid(w: u32, h: u32, res: f64, origin: Se2, cells: Vec<i8>) -> OccupancyGrid {
        OccupancyGrid::new(GridGeometry::new(w, h, res, origin).unwrap(), cells).unwrap()
    }

    fn input(grid: &OccupancyGrid, merged_from_map: Se2) -> ComposeInput<'_> {
        ComposeInput {
            grid,
            merged_from_map,
        }
    }

    /// A room: free inside, a wall ring with a doorway, a pillar, unknown outside.
    fn room(w: u32, h: u32, res: f64, origin: Se2) -> OccupancyGrid {
        let mut g = OccupancyGrid::filled(GridGeometry::new(w, h, res, origin).unwrap(), UNKNOWN);
        for r in 2..h - 2 {
            for c in 2..w - 2 {
                let ring = r == 2 || c == 2 || r == h - 3 || c == w - 3;
                let door = r == 2 && (c > w / 2 && c < w / 2 + 4);
                let pillar =
                    (c as i64 - w as i64 / 3).abs() < 2 && (r as i64 - h as i64 / 3).abs() < 3;
                let v = if (ring && !door) || pillar {
                    OCCUPIED
                } else {
                    FREE
                };
                g.set(c, r, v);
            }
        }
        g
    }

    #[test]
    fn one_map_alone_is_reproduced_exactly() {
        let mut map = room(40, 30, 0.05, se2(-3.2, 1.7, 0.4));
        map.set(10, 10, 37); // a grey value survives too
        let out = compose(&[input(&map, Se2::identity())], &ComposeOptions::default()).unwrap();
        // Same resolution and axes, and every output cell sits on an input cell.
        let (g_in, g_out) = (map.geometry(), out.geometry());
        assert_eq!(g_out.res_m_per_cell(), 0.05);
        let rot_err = g_in
            .map_from_grid()
            .rotation
            .angle_to(&g_out.map_from_grid().rotation);
        assert!(rot_err.abs() < 1e-12);
        let known = map.known_bounds().unwrap();
        assert_eq!(
            (out.width(), out.height()),
            (known.width + 2, known.height + 2)
        );
        for r in 0..out.height() {
            for c in 0..out.width() {
                let centre = g_out.cell_centre_m(i64::from(c), i64::from(r));
                let (ci, ri) = g_in.cell_of(centre).unwrap();
                let back = g_in.cell_centre_m(i64::from(ci), i64::from(ri));
                assert!((back - centre).norm() < 1e-9);
                assert_eq!(out.get(c, r), map.get(ci, ri), "cell ({c}, {r})");
            }
        }
        // The known part, cropped out of both, is identical.
        let inner = CellRect {
            col: 1,
            row: 1,
            width: known.width,
            height: known.height,
        };
        assert_eq!(
            out.crop(inner).unwrap().cells(),
            map.crop(known).unwrap().cells()
        );
    }

    #[test]
    fn moved_copy_lands_on_the_original() {
        // B is A seen from another map frame; composing B with the inverse transform must put
        // its walls back on A's walls.
        let a = room(80, 60, 0.05, se2(-1.0, -0.5, 0.0));
        let b_from_a = se2(2.3, -1.1, 0.7);
        let b_geometry = GridGeometry::new(110, 110, 0.05, se2(-2.0, -2.0, 0.0)).unwrap();
        let b = a.resample_nearest(b_geometry, &b_from_a);
        assert!(b.census().occupied > 100);
        let out = compose(
            &[input(&a, Se2::identity()), input(&b, b_from_a.inverse())],
            &ComposeOptions::default(),
        )
        .unwrap();
        let (mut walls, mut lost) = (0, 0);
        for r in 0..a.height() {
            for c in 0..a.width() {
                let centre = a.geometry().cell_centre_m(i64::from(c), i64::from(r));
                match (a.get(c, r), out.value_at(centre)) {
                    (Some(OCCUPIED), Some(v)) if v >= 65 => walls += 1,
                    (Some(OCCUPIED), _) => lost += 1,
                    (Some(FREE), v) => assert!(v.is_some_and(|v| v != UNKNOWN)),
                    _ => {}
                }
            }
        }
        assert_eq!(lost, 0);
        // Walls are not doubled: nearest resampling twice thickens them a little at most.
        let occupied = out.census().occupied;
        assert!(
            occupied >= walls && occupied < walls * 13 / 10,
            "{occupied} vs {walls}"
        );
    }

    /// Fuses values cell by cell: two 2x1 maps on the same cells, the second cell known by the
    /// first map only so the extent never collapses.
    fn fused(a: i8, b: i8) -> i8 {
        let origin = se2(0.3, 0.2, 0.1);
        let ga = grid(2, 1, 0.1, origin, vec![a, FREE]);
        let gb = grid(2, 1, 0.1, origin, vec![b, UNKNOWN]);
        let inputs = [input(&ga, Se2::identity()), input(&gb, Se2::identity())];
        let out = compose(&inputs, &ComposeOptions::default()).unwrap();
        out.value_at(ga.geometry().cell_centre_m(0, 0)).unwrap()
    }

    #[test]
    fn fusion_rules() {
        let check = |a: i8, b: i8, ok: &dyn Fn(i8) -> bool, why: &str| {
            let (ab, ba) = (fused(a, b), fused(b, a));
            assert_eq!(ab, ba, "{a} + {b} depends on order");
            assert!(ok(ab), "{a} + {b} = {ab}: expected {why}");
        };
        check(FREE, FREE, &|v| v == FREE, "free");
        check(OCCUPIED, OCCUPIED, &|v| v == OCCUPIED, "occupied");
        check(OCCUPIED, FREE, &|v| v >= 65, "still a wall");
        check(UNKNOWN, FREE, &|v| v == FREE, "free");
        check(UNKNOWN, OCCUPIED, &|v| v == OCCUPIED, "occupied");
        check(UNKNOWN, 37, &|v| v == 37, "the known value");
        check(UNKNOWN, UNKNOWN, &|v| v == UNKNOWN, "unknown");
        check(50, 37, &|v| v == 37, "50 is no evidence");
        check(50, 80, &|v| v == 80, "50 is no evidence");
        check(70, 70, &|v| v > 70 && v < 100, "more sure of occupied");
        check(30, 30, &|v| v < 30 && v > 0, "more sure of free");
        check(
            20,
            80,
            &|v| v > 50 && v < 80,
            "in between, leaning occupied",
        );
        // Exact figures for the defaults (documented in the module docs).
        assert_eq!(fused(OCCUPIED, FREE), 84);
        // Two frees against one wall: uncertain, neither free nor a wall.
        let origin = se2(0.0, 0.0, 0.0);
        let maps = [FREE, FREE, OCCUPIED].map(|v| grid(1, 1, 0.1, origin, vec![v]));
        let inputs: Vec<_> = maps.iter().map(|m| input(m, Se2::identity())).collect();
        let out = compose(&inputs, &ComposeOptions::default()).unwrap();
        assert_eq!(out.get(1, 1), Some(34));
    }

    #[test]
    fn single_values_round_trip() {
        for v in 0..=100 {
            assert_eq!(fused(v, UNKNOWN), v);
            let table = LogOdds::new(&ComposeOptions::default()).unwrap();
            assert_eq!(table.value(table.of(v)), v);
        }
    }

    #[test]
    fn different_resolutions_merge_at_the_finest() {
        // A coarse map first (it is the reference), a fine one second.
        let coarse = grid(
            2,
            2,
            0.1,
            se2(1.0, 1.0, 0.0),
            vec![OCCUPIED, FREE, FREE, FREE],
        );
        let fine = grid(2, 1, 0.05, se2(1.2, 1.0, 0.0), vec![OCCUPIED, FREE]);
        let inputs = [
            input(&coarse, Se2::identity()),
            input(&fine, Se2::identity()),
        ];
        let out = compose(&inputs, &ComposeOptions::default()).unwrap();
        assert_eq!(out.geometry().res_m_per_cell(), 0.05);
        // Coarse cells split into 2x2 fine cells on the coarse lattice; the fine map adds cells.
        let at = |x: f64, y: f64| out.value_at(Point2::new(x, y));
        for (x, y) in [(1.025, 1.025), (1.075, 1.075)] {
            assert_eq!(at(x, y), Some(OCCUPIED));
        }
        assert_eq!(at(1.125, 1.025), Some(FREE));
        assert_eq!(at(1.225, 1.025), Some(OCCUPIED));
        assert_eq!(at(1.275, 1.025), Some(FREE));
        assert_eq!(at(1.225, 1.075), Some(UNKNOWN));
        let corner = out.geometry().cell_centre_m(1, 1);
        assert!(
            (corner - Point2::new(1.025, 1.025)).norm() < 1e-9,
            "{corner}"
        );
    }

    #[test]
    fn absurd_extent_is_an_error() {
        let a = room(20, 20, 0.05, Se2::identity());
        let inputs = [input(&a, Se2::identity()), input(&a, se2(1e9, 0.0, 0.0))];
        let err = compose(&inputs, &ComposeOptions::default()).unwrap_err();
        assert!(matches!(err, ComposeError::TooLarge { .. }), "{err}");
        assert!(
            err.to_string().contains("over the limit of 67108864"),
            "{err}"
        );
        let nan = [input(&a, se2(f64::NAN, 0.0, 0.0))];
        assert_eq!(
            compose(&nan, &ComposeOptions::default()),
            Err(ComposeError::NonFiniteTransform { index: 0 })
        );
    }

    #[test]
    fn degenerate_inputs() {
        assert_eq!(
            compose(&[], &ComposeOptions::default()),
            Err(ComposeError::NoInputs)
        );
        let blank = OccupancyGrid::filled(
            GridGeometry::new(5, 5, 0.05, Se2::identity()).unwrap(),
            UNKNOWN,
        );
        let out = compose(
            &[input(&blank, Se2::identity())],
            &ComposeOptions::default(),
        )
        .unwrap();
        assert!(out.geometry().is_empty());
        let bad = ComposeOptions {
            p_free_clamp: 0.6,
            ..ComposeOptions::default()
        };
        assert!(matches!(
            compose(&[input(&blank, Se2::identity())], &bad),
            Err(ComposeError::BadClamps { .. })
        ));
    }

    proptest! {
        #[test]
        fn one_moved_map_keeps_its_cells(w in 1u32..15, h in 1u32..15, seed in any::<u64>(),
                                         x in -50.0..50.0f64, y in -50.0..50.0f64,
                                         th in -3.1..3.1f64, ox in -5.0..5.0f64, oth in -3.1..3.1f64) {
            // The lattice follows the reference grid's axes, so a lone map keeps its cells
            // wherever it is put.
            let cells: Vec<i8> = (0..w * h)
                .map(|i| ((u64::from(i).wrapping_mul(seed | 1) >> 7) % 102) as i8 - 1)
                .collect();
            let map = grid(w, h, 0.05, se2(ox, 0.3, oth), cells);
            let merged_from_map = se2(x, y, th);
            let out = compose(&[input(&map, merged_from_map)], &ComposeOptions::default()).unwrap();
            for r in 0..h {
                for c in 0..w {
                    let centre = merged_from_map * map.geometry().cell_centre_m(i64::from(c), i64::from(r));
                    let v = map.get(c, r).unwrap();
                    let got = out.value_at(centre);
                    prop_assert!(got == Some(v) || (v == UNKNOWN && got.is_none()), "{:?} vs {}", got, v);
                }
            }
            prop_assert_eq!(out.census().occupied, map.census().occupied);
            prop_assert_eq!(out.census().free, map.census().free);
        }
    }

    #[test]
    fn eight_large_maps_compose() {
        // Timing is printed, never asserted (run with --release -- --nocapture to see it).
        let base = room(1000, 1000, 0.05, Se2::identity());
        let poses: Vec<Se2> = (0..8)
            .map(|k| {
                let k = f64::from(k);
                se2(20.0 * (k * 0.9).cos(), 20.0 * (k * 0.9).sin(), 0.7 * k)
            })
            .collect();
        let inputs: Vec<_> = poses.iter().map(|t| input(&base, *t)).collect();
        let started = std::time::Instant::now();
        let out = compose(&inputs, &ComposeOptions::default()).unwrap();
        let elapsed = started.elapsed();
        println!(
            "composed 8 maps of 1000x1000 into {}x{} in {:.1} ms",
            out.width(),
            out.height(),
            elapsed.as_secs_f64() * 1e3
        );
        assert!(out.census().occupied > base.census().occupied);
    }
}
