//! The sampling walk of composition: which output cell reads which input cell.
//!
//! Each output cell centre is mapped into the input grid and read by nearest neighbour. Input
//! cell coordinates are affine in the output `(col, row)`, so rows are walked incrementally in
//! fixed point, and only over the part of each row that falls inside a rectangle of input
//! cells (the input's known bounds, or a part of them that changed).
//!
//! Which input cell an output cell reads depends only on the two geometries and the transform,
//! never on the rectangle: the fixed-point walk restarts at columns that are multiples of
//! [`BLOCK`], wherever the rectangle's span begins. So sampling a grid's rectangles one by one
//! visits each output cell exactly as sampling the whole grid would, which is what lets a
//! compositor redo only the part of a map that changed.

use super::ComposeInput;
use crate::grid::{CellRect, GridGeometry};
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
    let one = f64::from(1u32 << FRAC_BITS);
    let (dx, dy) = (
        (d_col.x * one).round() as i64,
        (d_col.y * one).round() as i64,
    );
    let kw = u64::from(known.width) << FRAC_BITS;
    let kh = u64::from(known.height) << FRAC_BITS;
    let (k_x0, k_y0) = (
        i64::from(known.col) << FRAC_BITS,
        i64::from(known.row) << FRAC_BITS,
    );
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
        // Blocks on multiples of BLOCK, wherever the span starts (see the module docs).
        for block_start in (lo / BLOCK * BLOCK..hi).step_by(BLOCK) {
            let block_end = (block_start + BLOCK).min(hi);
            for (r, cols) in band.clone().zip(&spans) {
                let cols = cols.start.max(block_start)..cols.end.min(block_end);
                if cols.is_empty() {
                    continue;
                }
                // Fixed point from each block's exact start: integer steps, one unsigned
                // compare per axis (negative wraps high), no float-to-int conversions.
                let p = start + d_row * r as f64 + d_col * block_start as f64;
                let skip = (cols.start - block_start) as i64;
                let mut ux = (p.x * one).floor() as i64 + dx * skip - k_x0;
                let mut uy = (p.y * one).floor() as i64 + dy * skip - k_y0;
                for c in cols {
                    if (ux as u64) < kw && (uy as u64) < kh {
                        let row = (uy >> FRAC_BITS) as usize + known.row as usize;
                        let col = (ux >> FRAC_BITS) as usize + known.col as usize;
                        visit(r, c, src[row * src_w + col]);
                    }
                    ux += dx;
                    uy += dy;
                }
            }
        }
    }
}

/// Output rows and columns per block of the sampling walk (see [`sample`]).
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
