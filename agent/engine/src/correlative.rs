//! Stage 4b: exhaustive correlative matching with branch and bound.
//!
//! One map's wall points are scored against the other map's score field (high on and near
//! walls, negative on free space far from walls, zero where unknown) over every rotation and
//! every translation that leaves the maps overlapping. Branch and bound over translations, as in
//! Cartographer's fast correlative scan matcher: for a block of `2^k × 2^k` translations, the sum
//! over points of the field's maximum over that block bounds every translation in it, and those
//! maxima are precomputed once per depth. Best-first order makes the search exact: hits come out
//! in descending score, so the best hypothesis and its runners-up are found with certainty,
//! without a chance to miss a good overlap as feature matching can.
//!
//! Everything here works in cells of one resolution; callers convert to metres.

use crate::geometry::floor_i32;
use crate::grid;
use nalgebra::Point2;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// A score per cell, stored with padding so that windows hanging off the low edges are valid.
#[derive(Clone, Debug)]
pub struct ScoreField {
    width: i32,
    height: i32,
    scores: Vec<i16>,
}

impl ScoreField {
    /// A field from row-major scores (row 0 at the lowest y).
    pub fn new(width: u32, height: u32, scores: Vec<i16>) -> Option<Self> {
        (scores.len() == width as usize * height as usize).then_some(Self {
            width: i32::try_from(width).ok()?,
            height: i32::try_from(height).ok()?,
            scores,
        })
    }

    /// Columns.
    pub fn width(&self) -> i32 {
        self.width
    }

    /// Rows.
    pub fn height(&self) -> i32 {
        self.height
    }

    /// Score of a cell; zero (nothing known) outside.
    #[inline]
    pub fn get(&self, c: i32, r: i32) -> i16 {
        grid::cell_or_zero(
            &self.scores,
            self.width as usize,
            self.height as usize,
            i64::from(c),
            i64::from(r),
        )
    }

    /// Score at a fractional cell position, interpolated bilinearly between cell centres
    /// (inlined: refinement's hill climb reads it for every point of every step).
    #[inline]
    pub fn interpolate(&self, p: Point2<f64>) -> f64 {
        grid::bilinear_sized(
            &self.scores,
            self.width as usize,
            self.height as usize,
            p.x,
            p.y,
        )
    }

    /// The sum of [`ScoreField::get`] over `cells` shifted by `(dx, dy)` whole cells.
    /// Saturating: a wild prior's cells saturate, and must read as off the field.
    pub fn shifted_sum(&self, cells: &[(i32, i32)], dx: i32, dy: i32) -> i64 {
        cells
            .iter()
            .map(|&(c, r)| i64::from(self.get(c.saturating_add(dx), r.saturating_add(dy))))
            .sum()
    }

    /// The score of `cells` shifted by every whole-cell shift up to `window` cells each way,
    /// into `out` row-major by shift (dy, then dx, each from `-window`): for each shift, the
    /// sum of [`ScoreField::get`] over the shifted cells (saturating), exactly.
    ///
    /// A local refinement scores a few hundred to a few thousand points at every shift of a
    /// window; read one shift at a time, that is a bounds-checked gather per point and shift.
    /// Here each point adds, for each row of shifts, the field's cells under that row, which
    /// lie side by side in memory (clipped to the field: zero outside), in place: a copy of
    /// the field under the points' box costs as much as the sums for a bending map's pieces
    /// (180 x 180 cells under 200 points).
    pub fn shifted_sums(&self, cells: &[(i32, i32)], window: i32, out: &mut Vec<i64>) {
        let w = window.max(0);
        let side = 2 * w as usize + 1;
        out.clear();
        out.resize(side * side, 0);
        // i32 sums of i16 scores must not overflow (fewer than 2^16 points); else one shift at
        // a time, as `get` reads it.
        if cells.len() >= 1 << 16 {
            for (k, sum) in out.iter_mut().enumerate() {
                let (dx, dy) = ((k % side) as i32 - w, (k / side) as i32 - w);
                *sum = self.shifted_sum(cells, dx, dy);
            }
            return;
        }
        let (width, height) = (i64::from(self.width), i64::from(self.height));
        let (w64, side64) = (i64::from(w), side as i64);
        let mut acc = vec![0i32; side * side];
        for &(c, r) in cells {
            // The field columns under a row of shifts, [x0, x0 + side), clipped to the field
            // (in i64: a wild prior's cells are near the ends of i32, and read as off it).
            let (x0, y0) = (i64::from(c) - w64, i64::from(r) - w64);
            let (lo, hi) = (x0.max(0), (x0 + side64).min(width));
            if lo >= hi {
                continue;
            }
            let (skip, len) = ((lo - x0) as usize, (hi - lo) as usize);
            for (j, sums) in acc.chunks_exact_mut(side).enumerate() {
                let y = y0 + j as i64;
                if y < 0 || y >= height {
                    continue;
                }
                let at = (y * width + lo) as usize;
                for (s, v) in sums[skip..skip + len]
                    .iter_mut()
                    .zip(&self.scores[at..at + len])
                {
                    *s += i32::from(*v);
                }
            }
        }
        for (o, a) in out.iter_mut().zip(&acc) {
            *o = i64::from(*a);
        }
    }
}

/// Maxima of a field over `2^k` windows: `level(k)[c] = max field[c .. c + 2^k]` in x and y,
/// zero outside the field. Every level covers the same cells, the field plus a margin of `pad`
/// on each side, so that one row stride serves every level and a point's offset from the
/// translation it is scored at is one linear index for all of them.
struct Pyramid {
    pad: i32,
    stride: i32,
    rows: i32,
    levels: Vec<Vec<i16>>,
}

/// Cells a pyramid level may hold: beyond this the margin is cut (nodes whose points reach past
/// it take the checked path), so a huge map costs time rather than memory.
const MAX_LEVEL_CELLS: i64 = 4 << 20;

impl Pyramid {
    /// Levels `0..=depth`, with a margin of up to `want_pad` cells (at least `2^depth - 1`,
    /// which windows hanging off the low edges need), cut to keep a level within `max_cells`.
    fn new(field: &ScoreField, depth: u32, want_pad: i32, max_cells: i64) -> Self {
        let (w, h) = (i64::from(field.width), i64::from(field.height));
        let least = (1i64 << depth) - 1;
        let mut pad = i64::from(want_pad).max(least);
        while pad > least && (w + 2 * pad) * (h + 2 * pad) > max_cells {
            pad = (pad / 2).max(least);
        }
        // Each fits i32: the field's sides do, and the margin is cut to the budget above
        // (or is `2^depth - 1`, a few cells).
        let (pad, stride, rows) = (pad as i32, (w + 2 * pad) as i32, (h + 2 * pad) as i32);
        let mut pyramid = Self {
            pad,
            stride,
            rows,
            levels: Vec::with_capacity(depth as usize + 1),
        };
        let mut base = vec![0i16; stride as usize * rows as usize];
        for (r, row) in field
            .scores
            .chunks_exact(field.width.max(1) as usize)
            .enumerate()
        {
            let start = pyramid.index(0, r as i32);
            base[start..start + row.len()].copy_from_slice(row);
        }
        pyramid.levels.push(base);
        for k in 1..=depth {
            let half = 1i32 << (k - 1);
            let reach = (1i32 << k) - 1;
            let prev = &pyramid.levels[pyramid.levels.len() - 1];
            let at = |c: i32, r: i32| pyramid.get(prev, c, r);
            let mut values = vec![0i16; stride as usize * rows as usize];
            // Windows that reach no field cell hold zero, as the margin already does.
            for r in -reach..field.height {
                for c in -reach..field.width {
                    let m = at(c, r)
                        .max(at(c + half, r))
                        .max(at(c, r + half))
                        .max(at(c + half, r + half));
                    values[pyramid.index(c, r)] = m;
                }
            }
            pyramid.levels.push(values);
        }
        pyramid
    }

    /// Index of cell `(c, r)`, which must lie within the margin.
    #[inline]
    fn index(&self, c: i32, r: i32) -> usize {
        (r + self.pad) as usize * self.stride as usize + (c + self.pad) as usize
    }

    /// Value of cell `(c, r)` of a level; zero off the stored cells.
    #[inline]
    fn get(&self, level: &[i16], c: i32, r: i32) -> i16 {
        let pad = i64::from(self.pad);
        grid::cell_or_zero(
            level,
            self.stride as usize,
            self.rows as usize,
            i64::from(c) + pad,
            i64::from(r) + pad,
        )
    }

    /// True when every cell of `lo..=hi` (inclusive corners) is stored.
    #[inline]
    fn holds(&self, lo: (i32, i32), hi: (i32, i32)) -> bool {
        lo.0 >= -self.pad
            && lo.1 >= -self.pad
            && hi.0 < self.stride - self.pad
            && hi.1 < self.rows - self.pad
    }
}

/// One layer's points under one rotation: cell offsets from the translation, the same as one
/// linear index step in the pyramid, and their bounding box.
struct Offsets {
    cells: Vec<(i32, i32)>,
    linear: Vec<isize>,
    lo: (i32, i32),
    hi: (i32, i32),
}

impl Offsets {
    fn new(cells: Vec<(i32, i32)>, stride: i32) -> Self {
        let linear = cells
            .iter()
            .map(|&(x, y)| y as isize * stride as isize + x as isize)
            .collect();
        let lo = cells
            .iter()
            .fold((i32::MAX, i32::MAX), |a, &(x, y)| (a.0.min(x), a.1.min(y)));
        let hi = cells
            .iter()
            .fold((i32::MIN, i32::MIN), |a, &(x, y)| (a.0.max(x), a.1.max(y)));
        Self {
            cells,
            linear,
            lo,
            hi,
        }
    }

    /// Sum of a level's values under the points shifted by `(x, y)`.
    #[inline]
    fn score(&self, pyramid: &Pyramid, level: &[i16], x: i32, y: i32) -> i64 {
        if self.cells.is_empty() {
            return 0;
        }
        let lo = (self.lo.0.saturating_add(x), self.lo.1.saturating_add(y));
        let hi = (self.hi.0.saturating_add(x), self.hi.1.saturating_add(y));
        if pyramid.holds(lo, hi) {
            // Every point lands on a stored cell: one index each, no edge checks. The
            // translation itself may lie off the stored cells (points all to one side of it),
            // so its index is signed.
            let base = (y as isize + pyramid.pad as isize) * pyramid.stride as isize
                + (x as isize + pyramid.pad as isize);
            self.linear
                .iter()
                .map(|&o| i64::from(level.get((base + o) as usize).copied().unwrap_or(0)))
                .sum()
        } else {
            self.cells
                .iter()
                .map(|&(ox, oy)| {
                    i64::from(pyramid.get(level, ox.saturating_add(x), oy.saturating_add(y)))
                })
                .sum()
        }
    }
}

/// Search settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SearchOptions {
    /// Depth of the coarsest translation block (`2^depth` cells on a side).
    pub depth: u32,
    /// Angular step in radians; `None` picks one so the farthest point moves about a cell.
    pub angle_step_rad: Option<f64>,
    /// Hits wanted (distinct ones, see the suppression radii). The search ranks on a blurred
    /// coarse field, where a small true overlap in a building of repeated parallel walls can
    /// rank about 20th behind placements that verification rejects at full resolution, so the
    /// default keeps two dozen: each costs one refinement (about 1 ms).
    pub max_hits: usize,
    /// A later hit within this many cells and `suppress_rad` of an earlier one is skipped.
    pub suppress_cells: f64,
    /// Angular suppression radius.
    pub suppress_rad: f64,
    /// Hits scoring below this share of the best possible (every point on a wall) are not kept.
    pub min_score_share: f64,
    /// Hits scoring below this share of the best hit are not kept. The search expands every
    /// block whose bound beats the last hit it returns, so a low last hit is what makes it
    /// slow; candidates that far behind on the coarse score are rarely what verification
    /// picks.
    pub min_best_share: f64,
    /// Limit on nodes expanded per part, so a pathological input cannot run away.
    pub max_expansions: usize,
    /// Threads to search with (the result is the same for any number).
    pub threads: usize,
}

impl Default for SearchOptions {
    fn default() -> Self {
        Self {
            depth: 4,
            angle_step_rad: None,
            max_hits: 24,
            suppress_cells: 4.0,
            suppress_rad: 0.09,
            min_score_share: 0.1,
            min_best_share: 0.5,
            max_expansions: 400_000,
            threads: 2,
        }
    }
}

/// A pose found by the search: rotate the source points by `theta` about the origin of the
/// source's cell frame, then shift by `(x, y)` cells.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Rotation, radians.
    pub theta: f64,
    /// Translation, cells.
    pub x: f64,
    /// Translation, cells.
    pub y: f64,
    /// Sum of field scores over the points.
    pub score: i64,
}

#[derive(PartialEq, Eq)]
struct Node {
    bound: i64,
    depth: u32,
    angle: usize,
    x: i32,
    y: i32,
}

impl Ord for Node {
    fn cmp(&self, other: &Self) -> Ordering {
        // Highest bound first; at equal bounds, leaves first, then a fixed order for determinism.
        self.bound
            .cmp(&other.bound)
            .then(other.depth.cmp(&self.depth))
            .then(other.angle.cmp(&self.angle))
            .then(other.x.cmp(&self.x))
            .then(other.y.cmp(&self.y))
    }
}

impl PartialOrd for Node {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// One set of source points and the target field they are scored against.
#[derive(Clone, Copy, Debug)]
pub struct Layer<'a> {
    /// Target field (all layers' fields cover the same target cells).
    pub field: &'a ScoreField,
    /// Source points, in source cells.
    pub points: &'a [Point2<f64>],
}

/// Best distinct poses of the source (its layers of points) against the target, over every
/// rotation, or only those within `windows` (`(centre, half_width)` radians) when given.
/// The score of a pose is the sum over layers of the field scores at the moved points; the
/// first layer is the primary one (walls), which sets the translation range and `min_score`.
/// Hits are in the `theta, x, y` form that applies to the raw points.
pub fn search(
    layers: &[Layer<'_>],
    windows: Option<&[(f64, f64)]>,
    options: &SearchOptions,
) -> Vec<Hit> {
    let Some(primary) = layers.first() else {
        return Vec::new();
    };
    let (field, points) = (primary.field, primary.points);
    if points.is_empty() || field.width == 0 || field.height == 0 {
        return Vec::new();
    }
    let n = points.len() as f64;
    let pivot = Point2::from(
        points
            .iter()
            .map(|p| p.coords)
            .sum::<nalgebra::Vector2<f64>>()
            / n,
    );
    let radius = layers
        .iter()
        .flat_map(|l| l.points.iter())
        .map(|p| (p - pivot).norm())
        .fold(1.0f64, f64::max);
    let step = options
        .angle_step_rad
        .unwrap_or_else(|| (1.0 / radius).clamp(1e-3, 0.2));
    let n_angles = (std::f64::consts::TAU / step).ceil() as usize;
    let step = std::f64::consts::TAU / n_angles as f64;
    let angles: Vec<f64> = (0..n_angles)
        .map(|a| a as f64 * step)
        .filter(|th| {
            windows.is_none_or(|ws| {
                ws.iter()
                    .any(|(c, half)| crate::geometry::wrap_angle(th - c).abs() <= half + 0.5 * step)
            })
        })
        .collect();
    let top = options.depth;
    let block = 1i32 << top;
    // Translations run `reach` beyond the field and points lie within `radius` of the pivot:
    // a margin of both, and a block, holds every lookup of the search.
    let reach = radius.ceil() as i32 + 1;
    let want_pad = reach.saturating_mul(2).saturating_add(block + 2);
    let pyramids: Vec<Pyramid> = layers
        .iter()
        .map(|l| Pyramid::new(l.field, options.depth, want_pad, MAX_LEVEL_CELLS))
        .collect();

    // Rotated offsets of every point about the pivot, rounded to cells, per angle and layer.
    let offsets: Vec<Vec<Offsets>> = angles
        .iter()
        .map(|th| {
            let (s, c) = th.sin_cos();
            layers
                .iter()
                .zip(&pyramids)
                .map(|(l, pyr)| {
                    let cells = l
                        .points
                        .iter()
                        .map(|p| {
                            let d = p - pivot;
                            let q = (c * d.x - s * d.y, s * d.x + c * d.y);
                            (floor_i32(q.0), floor_i32(q.1))
                        })
                        .collect();
                    Offsets::new(cells, pyr.stride)
                })
                .collect()
        })
        .collect();

    // A layer whose field is never positive adds at most zero to a bound; above the leaves'
    // parent level its maxima are almost always zero, so skipping it there keeps the bound valid
    // and saves the lookups.
    let never_positive: Vec<bool> = layers
        .iter()
        .map(|l| l.field.scores.iter().all(|&v| v <= 0))
        .collect();
    let score = |depth: u32, angle: usize, x: i32, y: i32| -> i64 {
        pyramids
            .iter()
            .zip(&offsets[angle])
            .zip(&never_positive)
            .filter(|(_, skip)| depth <= 1 || !**skip)
            .map(|((pyr, offs), _)| offs.score(pyr, &pyr.levels[depth as usize], x, y))
            .sum()
    };

    // Translations that put the rotated pivot anywhere from which some point can land inside.
    let (x_lo, x_hi) = (-reach, field.width + reach);
    let (y_lo, y_hi) = (-reach, field.height + reach);
    let max_cell = i64::from(field.scores.iter().copied().max().unwrap_or(0).max(1));
    let min_score = (options.min_score_share * n * max_cell as f64) as i64;

    let to_hit = |node: &Node| -> Hit {
        let theta = angles[node.angle];
        // Raw points: q = R·(p - pivot) + t  =  R·p + (t - R·pivot).
        let (s, c) = theta.sin_cos();
        let rp = (c * pivot.x - s * pivot.y, s * pivot.x + c * pivot.y);
        Hit {
            theta,
            x: f64::from(node.x) - rp.0,
            y: f64::from(node.y) - rp.1,
            score: node.bound,
        }
    };
    let near = |h: &Hit, other: &Hit| -> bool {
        let dth = crate::geometry::wrap_angle(h.theta - other.theta).abs();
        // Compare where the pivot lands, which is what a perturbation moves little.
        let land = |t: &Hit| {
            let (s, c) = t.theta.sin_cos();
            (
                c * pivot.x - s * pivot.y + t.x,
                s * pivot.x + c * pivot.y + t.y,
            )
        };
        let (p, q) = (land(h), land(other));
        let d = ((p.0 - q.0).powi(2) + (p.1 - q.1).powi(2)).sqrt();
        dth <= options.suppress_rad && d <= options.suppress_cells
    };

    // Best-first branch and bound over the given angles; hits come out best first.
    let run = |subset: &[usize]| -> (Vec<Hit>, usize) {
        let mut heap = BinaryHeap::new();
        for &a in subset {
            let mut y = y_lo;
            while y < y_hi {
                let mut x = x_lo;
                while x < x_hi {
                    let bound = score(top, a, x, y);
                    if bound >= min_score {
                        heap.push(Node {
                            bound,
                            depth: top,
                            angle: a,
                            x,
                            y,
                        });
                    }
                    x += block;
                }
                y += block;
            }
        }
        let mut hits: Vec<Hit> = Vec::new();
        let mut expansions = 0usize;
        while let Some(node) = heap.pop() {
            if hits.len() >= options.max_hits || expansions >= options.max_expansions {
                break;
            }
            if hits
                .first()
                .is_some_and(|h| (node.bound as f64) < options.min_best_share * h.score as f64)
            {
                break;
            }
            if node.depth == 0 {
                let hit = to_hit(&node);
                if !hits.iter().any(|h| near(h, &hit)) {
                    hits.push(hit);
                }
                continue;
            }
            expansions += 1;
            let d = node.depth - 1;
            let half = 1i32 << d;
            for (dx, dy) in [(0, 0), (half, 0), (0, half), (half, half)] {
                let (x, y) = (node.x + dx, node.y + dy);
                let bound = score(d, node.angle, x, y);
                if bound >= min_score {
                    heap.push(Node {
                        bound,
                        depth: d,
                        angle: node.angle,
                        x,
                        y,
                    });
                }
            }
        }
        (hits, expansions)
    };

    // The angles are split into a fixed number of parts searched independently (in parallel
    // when threads allow), so results do not depend on the machine. Each part's best distinct
    // hits contain the overall best distinct hits that fall in it.
    let parts: Vec<Vec<usize>> = (0..SEARCH_PARTS)
        .map(|k| (k..angles.len()).step_by(SEARCH_PARTS).collect())
        .collect();
    let results: Vec<(Vec<Hit>, usize)> =
        crate::parallel::map_chunked(&parts, options.threads, "search", |part, _| run(part));
    let expansions: usize = results.iter().map(|r| r.1).sum();
    let mut all: Vec<Hit> = results.into_iter().flat_map(|r| r.0).collect();
    all.sort_by(|a, b| {
        b.score
            .cmp(&a.score)
            .then(a.theta.total_cmp(&b.theta))
            .then(a.x.total_cmp(&b.x))
            .then(a.y.total_cmp(&b.y))
    });
    let mut hits: Vec<Hit> = Vec::new();
    // Each part cut its hits against its own best; the cut that counts is the overall best.
    let floor = all
        .first()
        .map_or(0.0, |h| options.min_best_share * h.score as f64);
    for h in all {
        if hits.len() >= options.max_hits || (h.score as f64) < floor {
            break;
        }
        if !hits.iter().any(|k| near(k, &h)) {
            hits.push(h);
        }
    }
    tracing::debug!(
        angles = angles.len(),
        points = points.len(),
        expansions,
        best = hits.first().map_or(0, |h| h.score),
        hits = hits.len(),
        "correlative search"
    );
    hits
}

/// Parts the angles are split into (see [`search`]).
const SEARCH_PARTS: usize = 2;

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shift's sum read one at a time, as `shifted_sums` must give it.
    fn sums_one_by_one(field: &ScoreField, cells: &[(i32, i32)], w: i32) -> Vec<i64> {
        (-w..=w)
            .flat_map(|dy| (-w..=w).map(move |dx| (dx, dy)))
            .map(|(dx, dy)| {
                cells
                    .iter()
                    .map(|&(c, r)| i64::from(field.get(c.saturating_add(dx), r.saturating_add(dy))))
                    .sum()
            })
            .collect()
    }

    proptest::proptest! {
        #[test]
        fn shifted_sums_are_each_shift_read_one_at_a_time(
            scores in proptest::collection::vec(-300i16..300, 30 * 20),
            cells in proptest::collection::vec((-12i32..45, -12i32..35), 0..40),
            w in 0i32..6,
            wild in proptest::bool::ANY,
        ) {
            let field = ScoreField::new(30, 20, scores).unwrap();
            let mut cells = cells;
            // A wild prior's cells saturate: they must read as off the field.
            if wild {
                cells.push((i32::MAX, 3));
                cells.push((4, i32::MIN));
            }
            let mut out = Vec::new();
            field.shifted_sums(&cells, w, &mut out);
            proptest::prop_assert_eq!(out, sums_one_by_one(&field, &cells, w));
        }
    }

    /// A field with an L-shaped wall and a few posts; 100 on walls, 50 next to them.
    fn field() -> (ScoreField, Vec<Point2<f64>>) {
        let (w, h) = (120u32, 90u32);
        let mut walls = vec![false; (w * h) as usize];
        let mut pts = Vec::new();
        let mut wall = |c: u32, r: u32| {
            walls[(r * w + c) as usize] = true;
            pts.push(Point2::new(f64::from(c) + 0.5, f64::from(r) + 0.5));
        };
        for c in 10..100 {
            wall(c, 15);
        }
        for r in 15..80 {
            wall(10, r);
        }
        for (c, r) in [
            (40, 50),
            (41, 50),
            (70, 30),
            (70, 31),
            (90, 70),
            (55, 60),
            (56, 61),
        ] {
            wall(c, r);
        }
        let mut scores = vec![0i16; (w * h) as usize];
        for r in 0..h as i32 {
            for c in 0..w as i32 {
                let mut s = 0;
                for dr in -1..=1 {
                    for dc in -1..=1 {
                        let (cc, rr) = (c + dc, r + dr);
                        if cc >= 0
                            && rr >= 0
                            && cc < w as i32
                            && rr < h as i32
                            && walls[(rr * w as i32 + cc) as usize]
                        {
                            s = s.max(if dc == 0 && dr == 0 { 100 } else { 50 });
                        }
                    }
                }
                scores[(r * w as i32 + c) as usize] = s;
            }
        }
        (ScoreField::new(w, h, scores).unwrap(), pts)
    }

    #[test]
    fn finds_the_true_pose_first() {
        let (f, pts) = field();
        // Move the wall points by a known pose; the search must undo it.
        let (theta, tx, ty) = (0.7f64, 12.0, -8.0);
        let (s, c) = theta.sin_cos();
        let moved: Vec<Point2<f64>> = pts
            .iter()
            .map(|p| Point2::new(c * p.x - s * p.y + tx, s * p.x + c * p.y + ty))
            .collect();
        let hits = search(
            &[Layer {
                field: &f,
                points: &moved,
            }],
            None,
            &SearchOptions::default(),
        );
        let best = hits[0];
        // Applying the hit to the moved points must bring them back onto the walls.
        let (hs, hc) = best.theta.sin_cos();
        let err: f64 = moved
            .iter()
            .zip(&pts)
            .map(|(m, p)| {
                ((hc * m.x - hs * m.y + best.x - p.x).powi(2)
                    + (hs * m.x + hc * m.y + best.y - p.y).powi(2))
                .sqrt()
            })
            .fold(0.0, f64::max);
        assert!(err < 2.5, "max error {err} cells, hit {best:?}");
        // Hits come out best first.
        assert!(hits.windows(2).all(|w| w[0].score >= w[1].score));
    }

    #[test]
    fn exact_against_brute_force() {
        // Branch and bound must return the same best score as trying every pose.
        let (f, pts) = field();
        let sub: Vec<Point2<f64>> = pts
            .iter()
            .step_by(3)
            .map(|p| Point2::new(p.x - 20.0, p.y + 7.0))
            .collect();
        let opts = SearchOptions {
            angle_step_rad: Some(std::f64::consts::TAU / 24.0),
            max_hits: 1,
            ..SearchOptions::default()
        };
        let best = search(
            &[Layer {
                field: &f,
                points: &sub,
            }],
            None,
            &opts,
        )[0];
        let n = sub.len() as f64;
        let pivot = Point2::from(sub.iter().map(|p| p.coords).sum::<nalgebra::Vector2<f64>>() / n);
        let mut brute = i64::MIN;
        for a in 0..24 {
            let th = a as f64 * std::f64::consts::TAU / 24.0;
            let (s, c) = th.sin_cos();
            let offs: Vec<(i32, i32)> = sub
                .iter()
                .map(|p| {
                    let d = p - pivot;
                    (
                        (c * d.x - s * d.y).floor() as i32,
                        (s * d.x + c * d.y).floor() as i32,
                    )
                })
                .collect();
            for y in -200..300 {
                for x in -200..300 {
                    let sc: i64 = offs
                        .iter()
                        .map(|&(ox, oy)| i64::from(f.get(ox + x, oy + y)))
                        .sum();
                    brute = brute.max(sc);
                }
            }
        }
        assert_eq!(best.score, brute);
    }

    /// A margin cut to fit the memory budget changes no score: lookups past it take the
    /// checked path and read zero, as they would from a wider margin.
    #[test]
    fn a_cut_margin_scores_as_a_full_one() {
        let (f, pts) = field();
        let pivot = Point2::new(60.0, 45.0);
        let full = Pyramid::new(&f, 3, 200, i64::MAX);
        let cut = Pyramid::new(&f, 3, 200, 1);
        assert_eq!(cut.pad, 7, "cut to the least margin windows need");
        assert!(full.pad == 200);
        // The last pivot lies off the points, so they all fall to one side of the translation.
        for (th, pivot) in [
            (0.0f64, pivot),
            (0.4, pivot),
            (2.0, pivot),
            (0.0, Point2::new(-400.0, -300.0)),
        ] {
            let (s, c) = th.sin_cos();
            let cells: Vec<(i32, i32)> = pts
                .iter()
                .map(|p| {
                    let d = p - pivot;
                    (floor_i32(c * d.x - s * d.y), floor_i32(s * d.x + c * d.y))
                })
                .collect();
            let (a, b) = (
                Offsets::new(cells.clone(), full.stride),
                Offsets::new(cells, cut.stride),
            );
            for k in 0..=3 {
                for y in (-500..250).step_by(7) {
                    for x in (-600..250).step_by(5) {
                        assert_eq!(
                            a.score(&full, &full.levels[k], x, y),
                            b.score(&cut, &cut.levels[k], x, y),
                            "level {k} at ({x}, {y}), angle {th}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn hits_far_behind_the_best_are_not_kept() {
        let (f, pts) = field();
        let layer = [Layer {
            field: &f,
            points: &pts,
        }];
        let all = SearchOptions {
            min_best_share: 0.0,
            ..SearchOptions::default()
        };
        let loose = search(&layer, None, &all);
        let best = loose[0].score as f64;
        // The L fits itself in one place only: other distinct hits trail far behind.
        assert!(
            loose.iter().any(|h| (h.score as f64) < 0.55 * best),
            "{loose:?}"
        );
        let share = SearchOptions {
            min_best_share: 0.55,
            ..SearchOptions::default()
        };
        let kept = search(&layer, None, &share);
        assert!(kept.len() < loose.len(), "{kept:?}");
        assert!(
            kept.iter().all(|h| h.score as f64 >= 0.55 * best),
            "{kept:?}"
        );
        assert_eq!(kept[0], loose[0]);
    }
}
