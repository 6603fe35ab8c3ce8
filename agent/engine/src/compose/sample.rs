//! The sampling walk of composition: which output cell reads which input cell.
//!
//! Each output cell centre is mapped into the input grid and read by nearest neighbour. Input
//! cell coordinates are affine in the output `(col, row)`, and only the part of each row that
//! falls inside a rectangle of input cells (the input's known bounds, or a part of them that
//! changed) is walked.
//!
//! Which input cell an output cell reads depends only on the two geometries and the transform,
//! never on the rectangle: each cell's position is computed from its row and column by the
//! same float operations, not stepped from wherever the rectangle's span begins (a fixed-point
//! walk drifts by up to 1e-4 cell, so a cell that close to an input boundary could fall to
//! either side depending on where the walk started). So sampling a grid's rectangles one by
//! one visits each output cell exactly as sampling the whole grid does, which is what lets a
//! compositor redo only the part of a map that changed; and two output grids on one lattice
//! read the same input cell for the same output cell up to rounding of 1e-12 cell.

use super::ComposeInput;
use crate::grid::{CellRect, GridGeometry};
use crate::warp::Warp;
use nalgebra::{Point2, Vector2};

/// Visits every cell of `out` whose centre falls on a cell of `input` inside `known` (a
/// rectangle of input cells), with the output cell's row and column and the input's value
/// there, unknown values included.
pub(super) fn sample(
    input: &ComposeInput<'_>,
    known: CellRect,
    out: &GridGeometry,
    mut visit: impl FnMut(usize, usize, i8),
) {
    if let Some(warp) = input.bent() {
        return sample_warped(input, warp, known, out, visit);
    }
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
                // Each cell's input position from its row and column alone: the same float
                // operations whatever the rectangle (see the module docs).
                let a = start + d_row * r as f64;
                for c in cols.start.max(block_start)..cols.end.min(block_end) {
                    let (x, y) = (a.x + d_col.x * c as f64, a.y + d_col.y * c as f64);
                    // Inside, both are non-negative, so the casts are floors.
                    if x >= k_c0 && y >= k_r0 && x < k_c1 && y < k_r1 {
                        visit(r, c, src[y as usize * src_w + x as usize]);
                    }
                }
            }
        }
    }
}

/// [`sample`] through a warp: each output cell centre taken back through the warp's inverse
/// over the box the known rectangle's image can reach. A cell's position depends on its row
/// and column alone, as in the rigid walk: the inverse is solved in full on a lattice of
/// output cells [`INVERSE_STEP`] apart, anchored at output cell (0, 0); between, the lattice's
/// bilinear interpolation is corrected by one step of [`Warp::invert_near`]. That costs one
/// lookup of the warp's nodes and no sine or cosine, where the full solve takes five lookups,
/// each with both.
///
/// The interpolation alone is off by up to 0.15 cells where a seam of a strongly bent warp
/// crosses (a turn of 0.015 rad between nodes 2 m apart; the error grows with the kink and
/// the lattice step); the step leaves under 0.01 cells of it (the turn between the middle
/// node and the seam times that).
fn sample_warped(
    input: &ComposeInput<'_>,
    warp: &Warp,
    known: CellRect,
    out: &GridGeometry,
    mut visit: impl FnMut(usize, usize, i8),
) {
    let g = input.grid.geometry();
    let (res_in, res_out) = (g.res_m_per_cell(), out.res_m_per_cell());
    let out_from_merged = out.map_from_grid().inverse();
    let (lo, hi) = super::input_box(input, &known, &out_from_merged, res_out);
    let (w_out, h_out) = (f64::from(out.width()), f64::from(out.height()));
    let rows = clamp_range(lo.y.floor(), hi.y.ceil(), h_out);
    let cols = clamp_range(lo.x.floor(), hi.x.ceil(), w_out);
    if rows.is_empty() || cols.is_empty() {
        return;
    }
    let (k_c0, k_r0) = (f64::from(known.col), f64::from(known.row));
    let (k_c1, k_r1) = (
        k_c0 + f64::from(known.width),
        k_r0 + f64::from(known.height),
    );
    let grid_from_map = g.map_from_grid().inverse();
    let merged_from_out = out.map_from_grid();
    let centre = |c: usize, r: usize| {
        merged_from_out * Point2::new((c as f64 + 0.5) * res_out, (r as f64 + 0.5) * res_out)
    };
    const STEP: usize = INVERSE_STEP;
    // Lattice columns `b0..=b1` (times STEP) span the columns walked; their points are the
    // map-frame inverses of those output cells' centres.
    let (b0, b1) = (cols.start / STEP, (cols.end - 1) / STEP + 1);
    let lattice_row = |r: usize| -> Vec<Vector2<f64>> {
        (b0..=b1)
            .map(|b| warp.invert(centre(b * STEP, r)).coords)
            .collect()
    };
    let (src, src_w) = (input.grid.cells(), g.width() as usize);
    let first = rows.start / STEP;
    let mut top = lattice_row(first * STEP);
    for band in first..=(rows.end - 1) / STEP {
        let bottom = lattice_row((band + 1) * STEP);
        let band_rows = (band * STEP).max(rows.start)..((band + 1) * STEP).min(rows.end);
        for r in band_rows {
            let fy = (r - band * STEP) as f64 / STEP as f64;
            for c in cols.clone() {
                let (k, fx) = (c / STEP - b0, (c % STEP) as f64 / STEP as f64);
                let guess = (top[k] * (1.0 - fx) + top[k + 1] * fx) * (1.0 - fy)
                    + (bottom[k] * (1.0 - fx) + bottom[k + 1] * fx) * fy;
                let p = (grid_from_map * warp.invert_near(centre(c, r), guess.into())) / res_in;
                // Inside, both are non-negative, so the casts are floors.
                if p.x >= k_c0 && p.y >= k_r0 && p.x < k_c1 && p.y < k_r1 {
                    visit(r, c, src[p.y as usize * src_w + p.x as usize]);
                }
            }
        }
        top = bottom;
    }
}

/// Output cells between the points where [`sample_warped`] solves the warp's inverse in full.
const INVERSE_STEP: usize = 8;

/// Output rows and columns per block of the sampling walk (see [`sample`]).
const BLOCK: usize = 64;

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
