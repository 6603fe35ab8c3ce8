//! Exact traversal of the cells a ray crosses (Amanatides & Woo, "A fast voxel traversal
//! algorithm", 1987), shared by the lidar model and local mapping.
//!
//! Everything is in *cell units* of an axis-aligned lattice: cell `(c, r)` spans
//! `[c, c+1) x [r, r+1)`. The walk visits every cell the ray passes through, in order, each
//! once, with the ray parameter at which the ray enters it; there is no fixed step, so no cell
//! is skipped and no thin wall is jumped over. A ray through a lattice corner steps in x first.

use nalgebra::{Point2, Vector2};

/// One cell of a walk.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellStep {
    /// Column (may be negative or beyond any grid; the caller decides what lies there).
    pub col: i64,
    /// Row.
    pub row: i64,
    /// Ray parameter where the ray enters this cell (0 for the start cell). With a unit
    /// direction it is the distance from the start in cells.
    pub t_enter: f64,
}

/// Iterator over the cells crossed by `origin + t·dir` for `t` in `[0, t_end]`.
#[derive(Clone, Debug)]
pub struct CellWalk {
    col: i64,
    row: i64,
    step_col: i64,
    step_row: i64,
    t_next_col: f64,
    t_next_row: f64,
    t_delta_col: f64,
    t_delta_row: f64,
    t_enter: f64,
    t_end: f64,
    finished: bool,
}

impl CellWalk {
    /// A walk from `origin` (cell units) along `dir` up to parameter `t_end`. A zero or
    /// non-finite direction gives only the start cell; a non-finite origin gives nothing.
    pub fn new(origin: Point2<f64>, dir: Vector2<f64>, t_end: f64) -> Self {
        let finite = origin.x.is_finite() && origin.y.is_finite();
        let (col, row) = if finite {
            (origin.x.floor() as i64, origin.y.floor() as i64)
        } else {
            (0, 0)
        };
        let axis = |o: f64, d: f64, cell: i64| -> (i64, f64, f64) {
            if d > 0.0 && d.is_finite() {
                (1, (cell as f64 + 1.0 - o) / d, 1.0 / d)
            } else if d < 0.0 && d.is_finite() {
                (-1, (o - cell as f64) / -d, -1.0 / d)
            } else {
                (0, f64::INFINITY, f64::INFINITY)
            }
        };
        let (step_col, t_next_col, t_delta_col) = axis(origin.x, dir.x, col);
        let (step_row, t_next_row, t_delta_row) = axis(origin.y, dir.y, row);
        Self {
            col,
            row,
            step_col,
            step_row,
            t_next_col,
            t_next_row,
            t_delta_col,
            t_delta_row,
            t_enter: 0.0,
            t_end: if t_end.is_nan() { 0.0 } else { t_end },
            finished: !finite,
        }
    }
}

impl Iterator for CellWalk {
    type Item = CellStep;

    fn next(&mut self) -> Option<CellStep> {
        if self.finished || self.t_enter > self.t_end {
            return None;
        }
        let here = CellStep {
            col: self.col,
            row: self.row,
            t_enter: self.t_enter,
        };
        // Advance to the next cell: across whichever cell boundary the ray meets first.
        if self.t_next_col <= self.t_next_row {
            if self.t_next_col.is_infinite() {
                self.finished = true;
            }
            self.t_enter = self.t_next_col;
            self.t_next_col += self.t_delta_col;
            self.col += self.step_col;
        } else {
            self.t_enter = self.t_next_row;
            self.t_next_row += self.t_delta_row;
            self.row += self.step_row;
        }
        Some(here)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cells(o: (f64, f64), d: (f64, f64), t_end: f64) -> Vec<(i64, i64)> {
        CellWalk::new(Point2::new(o.0, o.1), Vector2::new(d.0, d.1), t_end)
            .map(|s| (s.col, s.row))
            .collect()
    }

    #[test]
    fn axis_rays_visit_each_cell_once() {
        assert_eq!(
            cells((0.5, 0.5), (1.0, 0.0), 3.2),
            vec![(0, 0), (1, 0), (2, 0), (3, 0)]
        );
        assert_eq!(
            cells((0.5, 0.5), (0.0, -1.0), 2.0),
            vec![(0, 0), (0, -1), (0, -2)]
        );
        // Entry parameters are the distances to the cell faces.
        let t: Vec<f64> = CellWalk::new(Point2::new(0.25, 0.5), Vector2::new(1.0, 0.0), 2.0)
            .map(|s| s.t_enter)
            .collect();
        assert_eq!(t, vec![0.0, 0.75, 1.75]);
    }

    #[test]
    fn diagonal_ray_crosses_the_cells_it_touches() {
        // From (0.5, 0.2) at slope 1/2: crosses x=1 at y=0.45, y=1 at x=2.1, x=2 at y=0.95.
        let d = Vector2::new(2.0, 1.0).normalize();
        assert_eq!(
            cells((0.5, 0.2), (d.x, d.y), 2.2),
            vec![(0, 0), (1, 0), (2, 0), (2, 1)]
        );
    }

    #[test]
    fn degenerate_inputs_do_not_loop() {
        assert_eq!(cells((1.5, 1.5), (0.0, 0.0), 10.0), vec![(1, 1)]);
        assert_eq!(cells((f64::NAN, 1.0), (1.0, 0.0), 10.0), vec![]);
        assert_eq!(cells((1.5, 1.5), (1.0, 0.0), f64::NAN), vec![(1, 1)]);
    }

    proptest! {
        #[test]
        fn walk_is_four_connected_and_contains_the_ray(
            ox in -20.0..20.0f64, oy in -20.0..20.0f64, a in -3.2..3.2f64, len in 0.0..30.0f64,
        ) {
            let d = Vector2::new(a.cos(), a.sin());
            let walk: Vec<CellStep> = CellWalk::new(Point2::new(ox, oy), d, len).collect();
            prop_assert!(!walk.is_empty());
            for w in walk.windows(2) {
                let step = (w[1].col - w[0].col).abs() + (w[1].row - w[0].row).abs();
                prop_assert_eq!(step, 1);
                prop_assert!(w[1].t_enter >= w[0].t_enter);
            }
            // Points sampled densely along the ray all lie in visited cells.
            for k in 0..=200 {
                let t = len * f64::from(k) / 200.0;
                let p = Point2::new(ox, oy) + d * t;
                let (c, r) = (p.x.floor() as i64, p.y.floor() as i64);
                // Samples within 1e-9 of a face may round into the neighbour; allow that.
                let near_face = (p.x - p.x.round()).abs() < 1e-9 || (p.y - p.y.round()).abs() < 1e-9;
                prop_assert!(near_face || walk.iter().any(|s| s.col == c && s.row == r));
            }
        }
    }
}
