//! What alignment needs from one grid, computed once per grid revision: wall distances, the
//! score field the correlative search climbs, wall points, and a coarse copy of all of it.

use crate::correlative::ScoreField;
use crate::features::{FeatureError, WALL_THRESHOLD};
use crate::geometry::floor_i64;
use crate::grid::{OccupancyGrid, UNKNOWN};
use nalgebra::{Point2, Vector2};
use opencv::core::Mat;
use opencv::imgproc;
use opencv::prelude::*;
use std::sync::OnceLock;

/// Score of a cell on a wall; the field falls off from there.
pub const WALL_SCORE: i16 = 100;

/// How the score field is shaped.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FieldOptions {
    /// Fall-off of the score with distance from a wall (Gaussian sigma, cells).
    pub sigma_cells: f64,
    /// Beyond this distance from any wall the field says "not a wall" (cells).
    pub reach_cells: f64,
    /// Score of free space beyond `reach_cells`: a wall landing there is a conflict.
    pub free_penalty: i16,
    /// Free cells at least this far from their own map's walls are interior free space (cells).
    pub interior_cells: f32,
    /// Score of the other map's interior free space landing on a wall: the reverse conflict.
    pub wall_penalty: i16,
}

impl Default for FieldOptions {
    fn default() -> Self {
        Self {
            sigma_cells: 1.0,
            reach_cells: 2.5,
            free_penalty: -60,
            interior_cells: 2.0,
            wall_penalty: -60,
        }
    }
}

/// Wall state of one cell of a grid, for verification.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CellKind {
    /// Nobody has observed it.
    Unknown,
    /// Observed free.
    Free,
    /// Observed occupied.
    Wall,
}

impl CellKind {
    /// The kind of a grid value.
    pub fn of(v: i8) -> Self {
        match v {
            UNKNOWN => CellKind::Unknown,
            v if v >= WALL_THRESHOLD => CellKind::Wall,
            _ => CellKind::Free,
        }
    }
}

/// The reverse-conflict layer of the coarse search.
#[derive(Clone, Debug)]
pub struct SearchLayer {
    /// Centres of interior free cells (farther than `interior_cells` from walls), in cells.
    pub free_interior: Vec<Point2<f64>>,
    /// `wall_penalty` on wall cells, zero elsewhere: what the other map's free space scores.
    pub wall_penalty: ScoreField,
}

/// One grid made ready for alignment at one resolution.
#[derive(Clone, Debug)]
pub struct Fields {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Distance from each cell centre to the nearest wall cell centre, in tenths of a cell
    /// (255: farther than 25 cells). A byte a cell keeps a 4000x4000 map's fields small.
    wall_distance: Vec<u8>,
    /// State of each cell.
    pub kinds: Vec<CellKind>,
    /// The score field over the grid.
    pub score: ScoreField,
    /// Centres of wall cells that touch another wall cell (speckle left out), in cells.
    pub walls: Vec<Point2<f64>>,
    /// For each of `walls`, the side it was seen from: the unit vector towards the free cells
    /// around it (zero when none are near). A wall is a surface seen from one side; the same
    /// 15 cm partition mapped from its two rooms is two surfaces three cells apart, and only
    /// walls seen from the same side should be laid onto each other (see [`FREE_SIDE_CELLS`]).
    pub free_sides: Vec<Vector2<f64>>,
    /// What the coarse search needs besides `score` (coarse fields only).
    pub search: Option<SearchLayer>,
    /// Centres of known cells, evenly subsampled to at most `MAX_KNOWN_SAMPLES`.
    pub known_samples: Vec<Point2<f64>>,
    /// Known cells in all.
    pub known_cells: usize,
    /// Each wall's weighted normal for verification, with the neighbourhood radius it was
    /// computed for; built on first use (see `verify`).
    normals: OnceLock<(i64, Vec<[f64; 2]>)>,
}

/// Known cells kept for measuring overlap.
pub const MAX_KNOWN_SAMPLES: usize = 6_000;

/// Half-width of the window whose free cells give a wall cell's free side (cells).
const SIDE_RADIUS: i64 = 2;

/// How far in front of a wall point, towards its free side, the other map must know a cell
/// for the point to face that map's walls (cells). On the true placement the other map saw
/// the same surface from the same room, so it knows the free cells in front of it; a wall of
/// the room next door, seen from the other side, has in front of it cells the other map never
/// saw. Two cells keeps the test right for placements a cell or two off.
///
/// The cell one further in is asked too ([`Fields::faces`]): far from its sensor a map's free
/// space is a fan of rays with unknown cells between them, and the one cell two in front of a
/// wall it did see can fall between two rays. Asking that cell alone lost a piece of a real
/// building that the dev suite places (69 agreeing walls of 88 at the true placement, below
/// the 4 m needed); the third cell is still in the room next door for a partition's far face.
pub const FREE_SIDE_CELLS: f64 = 2.0;

impl Fields {
    /// The per-wall cache of normals a verification fills (`verify` computes them).
    pub(crate) fn normals_cache(&self) -> &OnceLock<(i64, Vec<[f64; 2]>)> {
        &self.normals
    }

    /// Builds the fields of a grid.
    pub fn new(grid: &OccupancyGrid, options: &FieldOptions) -> Result<Self, FeatureError> {
        let kinds: Vec<CellKind> = grid.cells().iter().map(|&v| CellKind::of(v)).collect();
        Self::from_kinds(grid.width(), grid.height(), kinds, options, false)
    }

    fn from_kinds(
        width: u32,
        height: u32,
        kinds: Vec<CellKind>,
        options: &FieldOptions,
        with_search_layer: bool,
    ) -> Result<Self, FeatureError> {
        let wall_distance = distance_to_walls(width, height, &kinds)?;
        let two_s2 = 2.0 * options.sigma_cells * options.sigma_cells;
        let scores: Vec<i16> = wall_distance
            .iter()
            .zip(&kinds)
            .map(|(&d, &k)| {
                let d = f64::from(d);
                if d <= options.reach_cells {
                    (f64::from(WALL_SCORE) * (-d * d / two_s2).exp()).round() as i16
                } else if k == CellKind::Free {
                    options.free_penalty
                } else {
                    0
                }
            })
            .collect();
        let w = width as usize;
        let centre = |i: usize| Point2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
        // Structure only: a lone occupied cell is speckle (a person, a chair leg, sensor noise),
        // which differs from map to map and would count as a conflict wherever it lands.
        let kind = |c: i64, r: i64| kind_in(&kinds, width, height, c, r);
        let is_wall = |c: i64, r: i64| kind(c, r) == CellKind::Wall;
        let walls = kinds
            .iter()
            .enumerate()
            .filter(|(i, k)| {
                let (c, r) = ((i % w) as i64, (i / w) as i64);
                **k == CellKind::Wall
                    && (-1..=1).any(|dr| {
                        (-1..=1).any(|dc| (dc != 0 || dr != 0) && is_wall(c + dc, r + dr))
                    })
            })
            .map(|(i, _)| centre(i))
            .collect::<Vec<_>>();
        let free_sides = walls
            .iter()
            .map(|p: &Point2<f64>| {
                let (c, r) = (p.x as i64, p.y as i64);
                let mut side = Vector2::zeros();
                for dr in -SIDE_RADIUS..=SIDE_RADIUS {
                    for dc in -SIDE_RADIUS..=SIDE_RADIUS {
                        if kind(c + dc, r + dr) == CellKind::Free {
                            side += Vector2::new(dc as f64, dr as f64);
                        }
                    }
                }
                side.try_normalize(1e-9).unwrap_or_else(Vector2::zeros)
            })
            .collect();
        let known = kinds.iter().filter(|k| **k != CellKind::Unknown).count();
        let stride = known.div_ceil(MAX_KNOWN_SAMPLES).max(1);
        let known_samples = kinds
            .iter()
            .enumerate()
            .filter(|(_, k)| **k != CellKind::Unknown)
            .step_by(stride)
            .map(|(i, _)| centre(i))
            .collect();
        let field = |v| {
            ScoreField::new(width, height, v).ok_or_else(|| {
                FeatureError(opencv::Error::new(
                    opencv::core::StsBadSize,
                    "score field size".to_string(),
                ))
            })
        };
        let score = field(scores)?;
        let search = if with_search_layer {
            let free_interior = kinds
                .iter()
                .zip(&wall_distance)
                .enumerate()
                .filter(|(_, (k, d))| **k == CellKind::Free && **d >= options.interior_cells)
                .map(|(i, _)| centre(i))
                .collect();
            let penalties = kinds
                .iter()
                .map(|k| {
                    if *k == CellKind::Wall {
                        options.wall_penalty
                    } else {
                        0
                    }
                })
                .collect();
            Some(SearchLayer {
                free_interior,
                wall_penalty: field(penalties)?,
            })
        } else {
            None
        };
        let wall_distance = wall_distance
            .iter()
            .map(|d| (d * 10.0).round().min(255.0) as u8)
            .collect();
        Ok(Self {
            width,
            height,
            wall_distance,
            kinds,
            score,
            walls,
            free_sides,
            known_samples,
            known_cells: known,
            search,
            normals: OnceLock::new(),
        })
    }

    /// A copy `factor` times coarser: a block is a wall if any of its cells is, else free if
    /// any is free, else unknown.
    pub fn coarsen(
        grid: &OccupancyGrid,
        factor: u32,
        options: &FieldOptions,
    ) -> Result<Self, FeatureError> {
        let factor = factor.max(1);
        let (w, h) = (grid.width(), grid.height());
        let (cw, ch) = (w.div_ceil(factor), h.div_ceil(factor));
        let mut kinds = vec![CellKind::Unknown; cw as usize * ch as usize];
        for (i, &v) in grid.cells().iter().enumerate() {
            let (c, r) = (
                (i % w as usize) as u32 / factor,
                (i / w as usize) as u32 / factor,
            );
            let slot = &mut kinds[(r * cw + c) as usize];
            let k = CellKind::of(v);
            *slot = match (*slot, k) {
                (CellKind::Wall, _) | (_, CellKind::Wall) => CellKind::Wall,
                (CellKind::Free, _) | (_, CellKind::Free) => CellKind::Free,
                _ => CellKind::Unknown,
            };
        }
        Self::from_kinds(cw, ch, kinds, options, true)
    }

    /// Kind of a cell; unknown outside.
    #[inline]
    pub fn kind(&self, c: i64, r: i64) -> CellKind {
        kind_in(&self.kinds, self.width, self.height, c, r)
    }

    /// Distance to the nearest wall; infinite outside.
    #[inline]
    pub fn distance(&self, c: i64, r: i64) -> f32 {
        if c < 0 || r < 0 || c >= i64::from(self.width) || r >= i64::from(self.height) {
            f32::INFINITY
        } else {
            match self.wall_distance[(r * i64::from(self.width) + c) as usize] {
                u8::MAX => f32::INFINITY,
                d => f32::from(d) / 10.0,
            }
        }
    }

    /// True unless wall point `p` of another map, whose free side is `side` (both already in
    /// this map's cells), faces a part of this map that never saw that side: then it cannot be
    /// one of this map's walls seen from the same room. This map must know the cell
    /// [`FREE_SIDE_CELLS`] in front of it, or the next one along.
    #[inline]
    pub fn faces(&self, p: Point2<f64>, side: Vector2<f64>) -> bool {
        let known = |d: f64| {
            let q = p + d * side;
            self.kind(floor_i64(q.x), floor_i64(q.y)) != CellKind::Unknown
        };
        side == Vector2::zeros() || known(FREE_SIDE_CELLS) || known(FREE_SIDE_CELLS + 1.0)
    }
}

/// Kind of cell `(c, r)` of a `width` x `height` grid of `kinds`; unknown outside.
#[inline]
fn kind_in(kinds: &[CellKind], width: u32, height: u32, c: i64, r: i64) -> CellKind {
    if c < 0 || r < 0 || c >= i64::from(width) || r >= i64::from(height) {
        CellKind::Unknown
    } else {
        kinds[(r * i64::from(width) + c) as usize]
    }
}

/// Euclidean distance transform (OpenCV) from every cell to the nearest wall.
fn distance_to_walls(
    width: u32,
    height: u32,
    kinds: &[CellKind],
) -> Result<Vec<f32>, FeatureError> {
    let n = kinds.len();
    if n == 0 {
        return Ok(Vec::new());
    }
    if !kinds.contains(&CellKind::Wall) {
        return Ok(vec![f32::INFINITY; n]);
    }
    let src: Vec<u8> = kinds
        .iter()
        .map(|k| if *k == CellKind::Wall { 0 } else { 255 })
        .collect();
    let src = Mat::new_rows_cols_with_data(height as i32, width as i32, &src)?;
    let mut dst = Mat::default();
    imgproc::distance_transform(
        &src,
        &mut dst,
        imgproc::DIST_L2,
        imgproc::DIST_MASK_PRECISE,
        opencv::core::CV_32F,
    )?;
    Ok(dst.data_typed::<f32>()?.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::se2;
    use crate::grid::{FREE, GridGeometry, OCCUPIED};

    #[test]
    fn field_is_high_on_walls_negative_on_far_free_zero_unknown() {
        let g = GridGeometry::new(20, 10, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut grid = OccupancyGrid::filled(g, UNKNOWN);
        for c in 0..15 {
            for r in 0..10 {
                grid.set(c, r, FREE);
            }
        }
        for r in 0..10 {
            grid.set(2, r, OCCUPIED);
        }
        let f = Fields::new(&grid, &FieldOptions::default()).unwrap();
        assert_eq!(f.score.get(2, 5), WALL_SCORE);
        assert_eq!(f.distance(4, 5), 2.0);
        assert!(f.score.get(3, 5) > 50 && f.score.get(3, 5) < 100);
        assert_eq!(f.score.get(10, 5), -60);
        assert_eq!(f.score.get(18, 5), 0);
        assert_eq!(f.walls.len(), 10);
        assert_eq!(f.kind(18, 5), CellKind::Unknown);

        let coarse = Fields::coarsen(&grid, 4, &FieldOptions::default()).unwrap();
        assert_eq!((coarse.width, coarse.height), (5, 3));
        assert_eq!(coarse.kind(0, 1), CellKind::Wall);
        assert_eq!(coarse.kind(2, 1), CellKind::Free);
        assert_eq!(coarse.kind(4, 1), CellKind::Unknown);
    }

    #[test]
    fn a_wall_faces_a_map_that_knows_a_cell_two_or_three_in_front_of_it() {
        // This map knows one ray along row 5 (every other cell of it, as far from a sensor
        // the cells of a ray are seen) and nothing else.
        let g = GridGeometry::new(20, 10, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut grid = OccupancyGrid::filled(g, UNKNOWN);
        for c in (9..20).step_by(2) {
            grid.set(c, 5, FREE);
        }
        let f = Fields::new(&grid, &FieldOptions::default()).unwrap();
        let right = Vector2::new(1.0, 0.0);
        // A wall point at (6.5, 5.5) seen from the right: two cells in front is (8, 5),
        // unknown, three is (9, 5), known.
        assert!(f.faces(Point2::new(6.5, 5.5), right));
        // One cell further left, neither (7, 5) nor (8, 5) is known.
        assert!(!f.faces(Point2::new(5.5, 5.5), right));
        // A point at the ray's end seen from the left: its front, (6, 5) and (5, 5), is unknown.
        assert!(!f.faces(Point2::new(8.5, 5.5), -right));
        // A point with no free side faces everything.
        assert!(f.faces(Point2::new(0.5, 0.5), Vector2::zeros()));
    }
}
