//! The occupancy grid: cells, their placement in the map frame, views, resampling, rendering.
//!
//! Values follow ROS `nav_msgs/OccupancyGrid`: `-1` unknown, `0..=100` occupancy percent.
//! Data is row-major with row 0 at the lowest y. Cell `(c, r)` has its centre at
//! `map_from_grid ⊕ ((c + 0.5)·res, (r + 0.5)·res)`, where `map_from_grid` is the map_server
//! origin (the pose of the grid's lower-left corner, yaw included).

use crate::geometry::{Se2, floor_i64};
use nalgebra::{Point2, Vector2};

/// Value of a cell nobody has observed.
pub const UNKNOWN: i8 = -1;
/// Value of a cell known to be free.
pub const FREE: i8 = 0;
/// Value of a cell known to be occupied.
pub const OCCUPIED: i8 = 100;

/// Why a grid could not be built.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum GridError {
    /// Resolution must be a finite, positive number of metres per cell.
    #[error("resolution {0} m/cell is not a finite positive number")]
    BadResolution(f64),
    /// The origin must be finite.
    #[error("origin is not finite")]
    BadOrigin,
    /// Width times height does not fit in memory addressing.
    #[error("{width}x{height} cells is too large")]
    TooLarge {
        /// Columns asked for.
        width: u32,
        /// Rows asked for.
        height: u32,
    },
    /// The cell buffer does not have width times height entries.
    #[error("expected {expected} cells, got {actual}")]
    SizeMismatch {
        /// width * height
        expected: usize,
        /// length of the buffer given
        actual: usize,
    },
    /// A cell value outside -1..=100.
    #[error("cell {index} has value {value}, outside -1..=100")]
    BadCell {
        /// Row-major index of the cell.
        index: usize,
        /// The offending value.
        value: i8,
    },
    /// A sub-grid rectangle that does not lie inside the grid.
    #[error("rectangle {0:?} is not inside the grid")]
    BadRect(CellRect),
}

/// Size, resolution and placement of a grid, without its cells.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridGeometry {
    width: u32,
    height: u32,
    res_m_per_cell: f64,
    map_from_grid: Se2,
}

impl GridGeometry {
    /// Validates and builds a geometry. `map_from_grid` is the map_server origin.
    pub fn new(
        width: u32,
        height: u32,
        res_m_per_cell: f64,
        map_from_grid: Se2,
    ) -> Result<Self, GridError> {
        if !(res_m_per_cell.is_finite() && res_m_per_cell > 0.0) {
            return Err(GridError::BadResolution(res_m_per_cell));
        }
        let t = map_from_grid.translation.vector;
        if !(t.x.is_finite() && t.y.is_finite() && map_from_grid.rotation.angle().is_finite()) {
            return Err(GridError::BadOrigin);
        }
        usize::try_from(u64::from(width) * u64::from(height))
            .map_err(|_| GridError::TooLarge { width, height })?;
        Ok(Self {
            width,
            height,
            res_m_per_cell,
            map_from_grid,
        })
    }

    /// Number of columns.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Number of rows.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        // Checked in `new` to fit.
        self.width as usize * self.height as usize
    }

    /// True when the grid has no cells.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Metres per cell.
    pub fn res_m_per_cell(&self) -> f64 {
        self.res_m_per_cell
    }

    /// Pose of the grid's lower-left corner in the map frame (the map_server origin).
    pub fn map_from_grid(&self) -> Se2 {
        self.map_from_grid
    }

    /// Same cells and resolution, placed elsewhere.
    pub fn with_origin(self, map_from_grid: Se2) -> Self {
        Self {
            map_from_grid,
            ..self
        }
    }

    /// Row-major index of a cell, if it is inside.
    pub fn index(&self, col: u32, row: u32) -> Option<usize> {
        (col < self.width && row < self.height)
            .then(|| row as usize * self.width as usize + col as usize)
    }

    /// Centre of cell `(col, row)` in the map frame (for any integer cell, inside or not).
    pub fn cell_centre_m(&self, col: i64, row: i64) -> Point2<f64> {
        let res = self.res_m_per_cell;
        self.map_from_grid * Point2::new((col as f64 + 0.5) * res, (row as f64 + 0.5) * res)
    }

    /// Fractional cell coordinates of a map-frame point: cell `(c, r)` spans `[c, c+1)`.
    pub fn cell_coords(&self, p_map: Point2<f64>) -> Point2<f64> {
        let g = self.map_from_grid.inverse_transform_point(&p_map);
        Point2::new(g.x / self.res_m_per_cell, g.y / self.res_m_per_cell)
    }

    /// The cell holding a map-frame point, if it is inside the grid.
    pub fn cell_of(&self, p_map: Point2<f64>) -> Option<(u32, u32)> {
        let g = self.cell_coords(p_map);
        // Inside (which NaN is not), the coordinates are non-negative and the casts are floors:
        // no call to `floor`, which is a library call on baseline x86-64.
        (g.x >= 0.0 && g.y >= 0.0 && g.x < f64::from(self.width) && g.y < f64::from(self.height))
            .then_some((g.x as u32, g.y as u32))
    }

    /// Geometry of a sub-rectangle: same frame, origin moved to the rectangle's corner.
    pub fn sub(&self, rect: CellRect) -> Result<Self, GridError> {
        if !rect.fits_in(self.width, self.height) {
            return Err(GridError::BadRect(rect));
        }
        let res = self.res_m_per_cell;
        let shift = Se2::translation(f64::from(rect.col) * res, f64::from(rect.row) * res);
        Self::new(rect.width, rect.height, res, self.map_from_grid * shift)
    }
}

/// A rectangle of cells: columns `col..col+width`, rows `row..row+height`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CellRect {
    /// First column.
    pub col: u32,
    /// First row.
    pub row: u32,
    /// Number of columns.
    pub width: u32,
    /// Number of rows.
    pub height: u32,
}

impl CellRect {
    /// The bounding box (lowest and highest corner, metres) of the rectangle's corners in the
    /// frame `to_from_grid` leads to, for cells of `res` metres: the box holds every cell.
    pub fn bounds_m(&self, res: f64, to_from_grid: &Se2) -> (Point2<f64>, Point2<f64>) {
        let (c0, r0) = (f64::from(self.col), f64::from(self.row));
        let (c1, r1) = (c0 + f64::from(self.width), r0 + f64::from(self.height));
        [(c0, r0), (c1, r0), (c0, r1), (c1, r1)].into_iter().fold(
            (
                Point2::new(f64::INFINITY, f64::INFINITY),
                Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY),
            ),
            |(lo, hi), (c, r)| {
                let p = to_from_grid * Point2::new(c * res, r * res);
                (lo.inf(&p), hi.sup(&p))
            },
        )
    }

    fn fits_in(&self, width: u32, height: u32) -> bool {
        u64::from(self.col) + u64::from(self.width) <= u64::from(width)
            && u64::from(self.row) + u64::from(self.height) <= u64::from(height)
    }
}

/// An occupancy grid: geometry plus one `i8` per cell, every value in `-1..=100`.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyGrid {
    geometry: GridGeometry,
    cells: Vec<i8>,
}

impl OccupancyGrid {
    /// A grid with every cell set to `value` (clamped into the valid range).
    pub fn filled(geometry: GridGeometry, value: i8) -> Self {
        let value = value.clamp(UNKNOWN, OCCUPIED);
        Self {
            geometry,
            cells: vec![value; geometry.len()],
        }
    }

    /// Builds a grid from row-major cells (row 0 at the lowest y), checking every value.
    pub fn new(geometry: GridGeometry, cells: Vec<i8>) -> Result<Self, GridError> {
        if cells.len() != geometry.len() {
            return Err(GridError::SizeMismatch {
                expected: geometry.len(),
                actual: cells.len(),
            });
        }
        // Every grid built passes here (each composition of the merged map, each robot map
        // exported), so the usual case is a branch-free pass over chunks, which the compiler
        // vectorises: `v + 1` as a byte is at most 101 exactly for -1..=100.
        let valid = |chunk: &[i8]| {
            chunk
                .iter()
                .fold(true, |ok, &v| ok & ((v as u8).wrapping_add(1) <= 101))
        };
        if !cells.chunks(4096).all(valid) {
            if let Some((index, &value)) = cells
                .iter()
                .enumerate()
                .find(|(_, v)| !(UNKNOWN..=OCCUPIED).contains(*v))
            {
                return Err(GridError::BadCell { index, value });
            }
        }
        Ok(Self { geometry, cells })
    }

    /// Size, resolution and placement.
    pub fn geometry(&self) -> &GridGeometry {
        &self.geometry
    }

    /// Number of columns.
    pub fn width(&self) -> u32 {
        self.geometry.width
    }

    /// Number of rows.
    pub fn height(&self) -> u32 {
        self.geometry.height
    }

    /// Row-major cells, row 0 at the lowest y.
    pub fn cells(&self) -> &[i8] {
        &self.cells
    }

    /// Gives the cells back.
    pub fn into_cells(self) -> Vec<i8> {
        self.cells
    }

    /// The same cells placed elsewhere in the map frame.
    pub fn with_origin(self, map_from_grid: Se2) -> Self {
        Self {
            geometry: self.geometry.with_origin(map_from_grid),
            ..self
        }
    }

    /// Value of a cell, `None` outside the grid.
    pub fn get(&self, col: u32, row: u32) -> Option<i8> {
        self.geometry.index(col, row).map(|i| self.cells[i])
    }

    /// Sets a cell (clamped into `-1..=100`); returns false outside the grid.
    pub fn set(&mut self, col: u32, row: u32, value: i8) -> bool {
        match self.geometry.index(col, row) {
            Some(i) => {
                self.cells[i] = value.clamp(UNKNOWN, OCCUPIED);
                true
            }
            None => false,
        }
    }

    /// Value at a map-frame point, `None` outside the grid.
    pub fn value_at(&self, p_map: Point2<f64>) -> Option<i8> {
        let (c, r) = self.geometry.cell_of(p_map)?;
        self.get(c, r)
    }

    /// Cells that are not unknown: `census().known_cells()` in one branch-free pass (the agent
    /// counts every revision of every map it hears).
    pub fn known_cells(&self) -> usize {
        // Byte-wide counts over runs of 255 cells vectorise sixteen cells to an instruction;
        // a `usize` count takes two.
        self.cells
            .chunks(255)
            .map(|run| {
                let n = run
                    .iter()
                    .fold(0u8, |n, &v| n.wrapping_add(u8::from(v != UNKNOWN)));
                usize::from(n)
            })
            .sum()
    }

    /// Counts of (unknown, free, occupied) cells; values 1..=99 count as occupied at >= 50.
    pub fn census(&self) -> Census {
        let mut census = Census::default();
        for &v in &self.cells {
            match v {
                UNKNOWN => census.unknown += 1,
                v if v >= 50 => census.occupied += 1,
                _ => census.free += 1,
            }
        }
        census
    }

    /// Smallest rectangle holding every known cell, `None` if all are unknown. Each row is
    /// scanned from both ends only as far as its first known cell: on 1000x1000 maps a scan
    /// that looks at every known cell cost as much as composing them.
    pub fn known_bounds(&self) -> Option<CellRect> {
        let w = self.width() as usize;
        let (mut c0, mut c1, mut rows) = (usize::MAX, 0, None);
        for (r, row) in self.cells.chunks_exact(w.max(1)).enumerate() {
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

    /// A borrowed view of a rectangle of cells.
    pub fn view(&self, rect: CellRect) -> Result<GridView<'_>, GridError> {
        let geometry = self.geometry.sub(rect)?;
        Ok(GridView {
            grid: self,
            rect,
            geometry,
        })
    }

    /// An owned copy of a rectangle of cells, placed where it was.
    pub fn crop(&self, rect: CellRect) -> Result<Self, GridError> {
        self.view(rect).map(|v| v.to_grid())
    }

    /// Resamples this grid (nearest cell) onto `target`, whose map frame is `target_from_self`
    /// away from this grid's map frame. Target cells that fall outside this grid are unknown.
    pub fn resample_nearest(&self, target: GridGeometry, target_from_self: &Se2) -> Self {
        let mut cells = vec![UNKNOWN; target.len()];
        // Cell coordinates in this grid are affine in the target's (col, row): step along.
        let self_grid_from_target_grid = self.geometry.map_from_grid.inverse()
            * target_from_self.inverse()
            * target.map_from_grid;
        let scale = target.res_m_per_cell / self.geometry.res_m_per_cell;
        let rot = self_grid_from_target_grid.rotation;
        let d_col = rot * Vector2::new(scale, 0.0);
        let d_row = rot * Vector2::new(0.0, scale);
        let half = Point2::new(0.5 * target.res_m_per_cell, 0.5 * target.res_m_per_cell);
        let start = (self_grid_from_target_grid * half) / self.geometry.res_m_per_cell;
        let (w, h) = (
            f64::from(self.geometry.width),
            f64::from(self.geometry.height),
        );
        let sw = self.geometry.width as usize;
        for (r, row) in cells
            .chunks_exact_mut(target.width.max(1) as usize)
            .enumerate()
        {
            let mut p = start + d_row * r as f64;
            for cell in row.iter_mut() {
                // Inside, the casts are floors (see `cell_of`).
                if p.x >= 0.0 && p.y >= 0.0 && p.x < w && p.y < h {
                    *cell = self.cells[p.y as usize * sw + p.x as usize];
                }
                p += d_col;
            }
        }
        Self {
            geometry: target,
            cells,
        }
    }

    /// Renders to 8-bit grey, one byte per cell in grid order (row 0 at the lowest y).
    pub fn render(&self, palette: Palette) -> Vec<u8> {
        self.cells.iter().map(|&v| palette.shade(v)).collect()
    }
}

/// How grid values become grey levels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Palette {
    /// map_saver's trinary output: free (<= 25) 254, occupied (>= 65) 0, anything else 205.
    MapSaverTrinary,
    /// Linear in occupancy: 0 → 255, 100 → 0; unknown 205 (nav2 map_saver's scale mode).
    Scale,
}

impl Palette {
    /// The grey level of one cell value.
    pub fn shade(self, v: i8) -> u8 {
        match self {
            Palette::MapSaverTrinary => match v {
                0..=25 => 254,
                65..=100 => 0,
                _ => 205,
            },
            Palette::Scale => match v {
                0..=100 => (255.0 * (100.0 - f64::from(v)) / 100.0).round() as u8,
                _ => 205,
            },
        }
    }
}

/// Counts of cells by state.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Census {
    /// Cells at -1.
    pub unknown: usize,
    /// Cells below 50.
    pub free: usize,
    /// Cells at 50 or above.
    pub occupied: usize,
}

impl Census {
    /// Cells that are not unknown.
    pub fn known_cells(&self) -> usize {
        self.free + self.occupied
    }
}

/// A borrowed rectangle of a grid, with its own geometry (same frame, shifted origin).
#[derive(Clone, Copy, Debug)]
pub struct GridView<'a> {
    grid: &'a OccupancyGrid,
    rect: CellRect,
    geometry: GridGeometry,
}

impl GridView<'_> {
    /// Geometry of the view, origin at the view's corner.
    pub fn geometry(&self) -> &GridGeometry {
        &self.geometry
    }

    /// Value of a cell in view coordinates.
    pub fn get(&self, col: u32, row: u32) -> Option<i8> {
        if col >= self.rect.width || row >= self.rect.height {
            return None;
        }
        self.grid.get(self.rect.col + col, self.rect.row + row)
    }

    /// One row of the view, as a slice of the underlying grid.
    pub fn row(&self, row: u32) -> Option<&[i8]> {
        if row >= self.rect.height {
            return None;
        }
        let w = self.grid.width() as usize;
        let start = (self.rect.row + row) as usize * w + self.rect.col as usize;
        self.grid.cells.get(start..start + self.rect.width as usize)
    }

    /// Copies the view into an owned grid.
    pub fn to_grid(&self) -> OccupancyGrid {
        let mut cells = Vec::with_capacity(self.geometry.len());
        for r in 0..self.rect.height {
            if let Some(row) = self.row(r) {
                cells.extend_from_slice(row);
            }
        }
        OccupancyGrid {
            geometry: self.geometry,
            cells,
        }
    }
}

/// Cell `(c, r)` of a row-major field `width` x `height` cells; zero (`T::default()`) off the
/// field. The score fields of alignment, the search's pyramids and the scan matcher's
/// likelihood field are all read this way.
#[inline]
pub fn cell_or_zero<T: Copy + Default>(
    values: &[T],
    width: usize,
    height: usize,
    c: i64,
    r: i64,
) -> T {
    // One unsigned comparison per axis also rejects negatives.
    if c as u64 >= width as u64 || r as u64 >= height as u64 {
        T::default()
    } else {
        values
            .get(r as usize * width + c as usize)
            .copied()
            .unwrap_or_default()
    }
}

/// Bilinear interpolation between cell centres of a row-major field `width` cells wide, at
/// the fractional cell position `(x, y)`; cells off the field read as zero. The score fields
/// of alignment and of scan matching are both read this way.
pub fn bilinear<T: Copy + Default + Into<f64>>(values: &[T], width: usize, x: f64, y: f64) -> f64 {
    let height = values.len().checked_div(width).unwrap_or(0);
    bilinear_sized(values, width, height, x, y)
}

/// [`bilinear`] of a field `width` x `height` cells, for callers that know the height: small
/// enough to inline into a loop over points (refinement's and scan matching's hill climbs
/// read it millions of times), the usual point, whose four cells are all on the field, taking
/// one branch.
#[inline]
pub fn bilinear_sized<T: Copy + Default + Into<f64>>(
    values: &[T],
    width: usize,
    height: usize,
    x: f64,
    y: f64,
) -> f64 {
    let (x, y) = (x - 0.5, y - 0.5);
    let (c, r) = (floor_i64(x), floor_i64(y));
    let (fx, fy) = (x - c as f64, y - r as f64);
    // All four cells inside (the usual case): two row slices instead of four checked reads.
    let inside = (c as u64) < (width as u64).saturating_sub(1)
        && (r as u64) < (height as u64).saturating_sub(1);
    let [v00, v10, v01, v11] = if inside {
        let i = r as usize * width + c as usize;
        let j = i + width;
        match (values.get(i..i + 2), values.get(j..j + 2)) {
            (Some(&[a, b]), Some(&[d, e])) => [a.into(), b.into(), d.into(), e.into()],
            _ => [0.0; 4],
        }
    } else {
        corners_or_zero(values, width, height, c, r)
    };
    (1.0 - fy) * ((1.0 - fx) * v00 + fx * v10) + fy * ((1.0 - fx) * v01 + fx * v11)
}

/// The four cells from `(c, r)` to `(c + 1, r + 1)`, zero off the field: [`bilinear_sized`]'s
/// rare case, kept out of line.
#[cold]
#[inline(never)]
fn corners_or_zero<T: Copy + Default + Into<f64>>(
    values: &[T],
    width: usize,
    height: usize,
    c: i64,
    r: i64,
) -> [f64; 4] {
    let at = |dc: i64, dr: i64| -> f64 {
        cell_or_zero(
            values,
            width,
            height,
            c.saturating_add(dc),
            r.saturating_add(dr),
        )
        .into()
    };
    [at(0, 0), at(1, 0), at(0, 1), at(1, 1)]
}

/// A fully known free room of `w` x `h` cells at 0.05 m, with one-cell walls all round: what
/// the tests' hand-made grids start from.
#[cfg(test)]
pub(crate) fn walled_room(w: u32, h: u32) -> OccupancyGrid {
    let g = GridGeometry::new(w, h, 0.05, crate::geometry::se2(0.0, 0.0, 0.0))
        .unwrap_or_else(|e| panic!("test room {w}x{h}: {e}"));
    let mut grid = OccupancyGrid::filled(g, FREE);
    for c in 0..w {
        grid.set(c, 0, OCCUPIED);
        grid.set(c, h - 1, OCCUPIED);
    }
    for r in 0..h {
        grid.set(0, r, OCCUPIED);
        grid.set(w - 1, r, OCCUPIED);
    }
    grid
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se2;
    use proptest::prelude::*;
    use std::f64::consts::FRAC_PI_2;

    fn close(a: Point2<f64>, x: f64, y: f64) -> bool {
        (a.x - x).abs() < 1e-9 && (a.y - y).abs() < 1e-9
    }

    #[test]
    fn rect_bounds_turned_a_quarter() {
        // Cells 1..3 x 0..1 at 0.5 m: corners (0.5, 0) .. (1.5, 0.5); a quarter turn about the
        // origin then a shift of (10, 0) puts them at x 9.5..10, y 0.5..1.5.
        let rect = CellRect {
            col: 1,
            row: 0,
            width: 2,
            height: 1,
        };
        let (lo, hi) = rect.bounds_m(0.5, &se2(10.0, 0.0, FRAC_PI_2));
        assert!(close(lo, 9.5, 0.5), "{lo:?}");
        assert!(close(hi, 10.0, 1.5), "{hi:?}");
    }

    #[test]
    fn cell_centre_with_origin_and_yaw() {
        // Hand computed: origin (2, 1) turned 90 degrees, 0.5 m cells. Cell (1, 0) has its centre
        // at (0.75, 0.25) in the grid frame; R(90°)·(0.75, 0.25) = (-0.25, 0.75); plus (2, 1).
        let g = GridGeometry::new(4, 3, 0.5, se2(2.0, 1.0, FRAC_PI_2)).unwrap();
        assert!(close(g.cell_centre_m(1, 0), 1.75, 1.75));
        // And back: that point lies in cell (1, 0); a point just outside the corner does not.
        assert_eq!(g.cell_of(Point2::new(1.75, 1.75)), Some((1, 0)));
        assert_eq!(g.cell_of(Point2::new(2.1, 0.9)), None);
        // Cell (3, 2), the far corner: grid (1.75, 1.25) → (-1.25, 1.75) + (2, 1).
        assert!(close(g.cell_centre_m(3, 2), 0.75, 2.75));
    }

    #[test]
    fn cell_centre_without_yaw() {
        // Like the Freiburg map's origin: (-26.392004, -10.123681), 0.05 m.
        let g = GridGeometry::new(875, 402, 0.05, se2(-26.392004, -10.123681, 0.0)).unwrap();
        assert!(close(g.cell_centre_m(0, 0), -26.367004, -10.098681));
        assert!(close(g.cell_centre_m(10, 20), -25.867004, -9.098681));
        assert_eq!(
            g.cell_of(Point2::new(-25.867004, -9.098681)),
            Some((10, 20))
        );
    }

    #[test]
    fn rejects_bad_geometry_and_cells() {
        let id = se2(0.0, 0.0, 0.0);
        assert_eq!(
            GridGeometry::new(2, 2, 0.0, id),
            Err(GridError::BadResolution(0.0))
        );
        assert!(GridGeometry::new(2, 2, f64::NAN, id).is_err());
        assert_eq!(
            GridGeometry::new(2, 2, 0.1, se2(f64::INFINITY, 0.0, 0.0)),
            Err(GridError::BadOrigin)
        );
        let g = GridGeometry::new(2, 2, 0.1, id).unwrap();
        assert_eq!(
            OccupancyGrid::new(g, vec![0; 3]),
            Err(GridError::SizeMismatch {
                expected: 4,
                actual: 3
            })
        );
        assert_eq!(
            OccupancyGrid::new(g, vec![0, 0, 101, 0]),
            Err(GridError::BadCell {
                index: 2,
                value: 101
            })
        );
    }

    #[test]
    fn view_and_crop_keep_cells_in_place() {
        let g = GridGeometry::new(4, 3, 0.5, se2(2.0, 1.0, FRAC_PI_2)).unwrap();
        let grid = OccupancyGrid::new(g, (0..12).map(|v| v as i8).collect()).unwrap();
        let rect = CellRect {
            col: 1,
            row: 1,
            width: 2,
            height: 2,
        };
        let crop = grid.crop(rect).unwrap();
        assert_eq!(crop.cells(), &[5, 6, 9, 10]);
        // The crop's cell (0, 0) is the grid's (1, 1), in the same place.
        let a = crop.geometry().cell_centre_m(0, 0);
        let b = grid.geometry().cell_centre_m(1, 1);
        assert!((a - b).norm() < 1e-9);
        assert_eq!(grid.view(rect).unwrap().get(1, 1), Some(10));
        assert!(
            grid.view(CellRect {
                col: 3,
                row: 0,
                width: 2,
                height: 1
            })
            .is_err()
        );
    }

    #[test]
    fn known_bounds_and_census() {
        let g = GridGeometry::new(5, 4, 0.1, se2(0.0, 0.0, 0.0)).unwrap();
        let mut grid = OccupancyGrid::filled(g, UNKNOWN);
        assert_eq!(grid.known_bounds(), None);
        grid.set(1, 2, FREE);
        grid.set(3, 1, OCCUPIED);
        assert_eq!(
            grid.known_bounds(),
            Some(CellRect {
                col: 1,
                row: 1,
                width: 3,
                height: 2
            })
        );
        let c = grid.census();
        assert_eq!((c.unknown, c.free, c.occupied), (18, 1, 1));
        assert_eq!(grid.known_cells(), c.known_cells());
        grid.set(4, 3, 100);
        assert_eq!(grid.known_cells(), 3);
        // Past one run of 255 cells, and a run with every cell known (a byte's count at full).
        let g = GridGeometry::new(700, 3, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let cells: Vec<i8> = (0..2100)
            .map(|i| if i < 600 || i % 7 == 0 { 0 } else { UNKNOWN })
            .collect();
        let big = OccupancyGrid::new(g, cells).unwrap();
        assert_eq!(big.known_cells(), big.census().known_cells());
        assert_eq!(
            big.known_cells(),
            600 + (600..2100).filter(|i| i % 7 == 0).count()
        );
    }

    #[test]
    fn resample_by_quarter_turn_moves_cells() {
        // A 3x2 grid at the origin; the target map frame is this one turned by +90 degrees.
        let g = GridGeometry::new(3, 2, 1.0, se2(0.0, 0.0, 0.0)).unwrap();
        let grid = OccupancyGrid::new(g, vec![0, 10, 20, 30, 40, 50]).unwrap();
        let target_from_self = se2(0.0, 0.0, FRAC_PI_2);
        // Source x in [0,3), y in [0,2) lands at x in (-2,0], y in [0,3).
        let target = GridGeometry::new(2, 3, 1.0, se2(-2.0, 0.0, 0.0)).unwrap();
        let out = grid.resample_nearest(target, &target_from_self);
        // Target cell (c, r) centre (-2 + c + 0.5, r + 0.5) came from source (y, -x) = (r + .5, 1.5 - c).
        assert_eq!(out.cells(), &[30, 0, 40, 10, 50, 20]);
    }

    proptest! {
        #[test]
        fn cells_are_accepted_exactly_when_all_are_unknown_or_0_to_100(
            cells in prop::collection::vec(UNKNOWN..=OCCUPIED, 1..9000),
            bad in prop::option::of((
                any::<prop::sample::Index>(),
                prop::sample::select(vec![-128i8, -3, -2, 101, 102, 127]),
            )),
        ) {
            // Valid cells, and maybe one bad value just outside the range or at an extreme.
            let mut cells = cells;
            let first_bad = bad.map(|(at, v)| {
                let k = at.index(cells.len());
                cells[k] = v;
                k
            });
            let g = GridGeometry::new(cells.len() as u32, 1, 0.05, Se2::identity()).unwrap();
            match (OccupancyGrid::new(g, cells.clone()), first_bad) {
                (Ok(grid), None) => prop_assert_eq!(grid.cells(), &cells[..]),
                (Err(GridError::BadCell { index, value }), Some(k)) => {
                    prop_assert_eq!(index, k);
                    prop_assert_eq!(value, cells[k]);
                }
                (got, want) => {
                    prop_assert!(false, "{:?} for the bad cell at {:?}", got.map(|_| ()), want)
                }
            }
        }

        #[test]
        fn resample_identity_is_exact(w in 1u32..20, h in 1u32..20, seed in any::<u64>(),
                                      x in -10.0..10.0f64, y in -10.0..10.0f64, th in -3.0..3.0f64) {
            let g = GridGeometry::new(w, h, 0.05, se2(x, y, th)).unwrap();
            let cells: Vec<i8> = (0..w * h)
                .map(|i| ((u64::from(i).wrapping_mul(seed | 1) >> 7) % 102) as i8 - 1)
                .collect();
            let grid = OccupancyGrid::new(g, cells).unwrap();
            let out = grid.resample_nearest(g, &se2(0.0, 0.0, 0.0));
            prop_assert_eq!(out.cells(), grid.cells());
        }

        #[test]
        fn resample_moves_values_with_the_transform(x in -3.0..3.0f64, y in -3.0..3.0f64,
                                                    th in -3.1..3.1f64, c in 0u32..10, r in 0u32..10) {
            // One occupied cell; after moving the map by `t`, it must be found at t·centre.
            let g = GridGeometry::new(10, 10, 0.1, se2(0.3, -0.2, 0.4)).unwrap();
            let mut grid = OccupancyGrid::filled(g, FREE);
            grid.set(c, r, OCCUPIED);
            let t = se2(x, y, th);
            let target = GridGeometry::new(280, 280, 0.05, se2(-7.0, -7.0, 0.0)).unwrap();
            let out = grid.resample_nearest(target, &t);
            let moved = t * g.cell_centre_m(i64::from(c), i64::from(r));
            prop_assert_eq!(out.value_at(moved), Some(OCCUPIED));
        }
    }
}
