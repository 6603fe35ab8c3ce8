//! Stage 5: does a hypothesis put one map where it belongs?
//!
//! Free-free agreement is everywhere and says little, so agreement is measured on walls, in
//! both directions: a wall of one map that lands within a cell or so of the other's walls
//! agrees; one that lands on the other's free space, away from its walls, conflicts; one that
//! lands on unknown says nothing. True placements of cut real maps agree on about 0.9 of their
//! walls, wrong ones near 0.3. Hypotheses are ranked by agreement minus conflicts, so a wrong
//! placement that lines up many walls but also drives walls through open space loses.
//!
//! Agreement along one straight wall, or two parallel ones, says where the map lies across the
//! wall but nothing about where along it: a hallway matches itself shifted by any amount. So
//! each agreeing wall cell also contributes its wall's normal to a direction tensor, whose
//! smaller eigenvalue is how much agreeing wall constrains the least constrained direction.
//! The same walls give the placement's information matrix ([`Agreement::information`]): how
//! well they pin B's pose across each wall, and its heading by how far apart they lie, so a
//! small overlap says little about the heading and a corridor little about its length.

use crate::fields::{CellKind, Fields};
use crate::geometry::{SymTensor2, floor_i64};
use nalgebra::{Isometry2, Matrix3, Point2, Vector3};
use std::borrow::Cow;

/// Verification thresholds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VerifyOptions {
    /// A wall landing within this distance of the other map's walls agrees (cells).
    pub agree_cells: f32,
    /// A wall landing on free space farther than this from any wall conflicts (cells).
    pub conflict_cells: f32,
    /// Weight of a conflict against an agreement in the ranking.
    pub conflict_weight: f64,
    /// Walls checked per direction at most (evenly subsampled beyond).
    pub max_points: usize,
    /// Half-width of the window whose wall cells give a wall cell's direction (cells).
    pub normal_radius: i64,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        Self {
            agree_cells: 1.5,
            conflict_cells: 2.5,
            conflict_weight: 2.0,
            max_points: 6_000,
            normal_radius: 3,
        }
    }
}

/// Wall agreement of a hypothesis, both directions summed.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Agreement {
    /// Walls landing on or near walls.
    pub agree: usize,
    /// Walls landing on open free space.
    pub conflict: usize,
    /// Walls of the source landing on cells the target knows.
    pub overlap_source: usize,
    /// Walls checked from the source.
    pub checked_source: usize,
    /// Walls of the target landing on cells the source knows.
    pub overlap_target: usize,
    /// Walls checked from the target.
    pub checked_target: usize,
    /// Share of the source's known cells landing on the target's known cells (zero from
    /// [`agreement_in`], which counts walls only).
    pub known_overlap_source: f64,
    /// Share of the target's known cells landing on the source's known cells (likewise).
    pub known_overlap_target: f64,
    /// Agreeing walls, in checked cells, across the least constrained direction: the smaller
    /// eigenvalue of the sum of their normals' outer products, each weighted by how straight
    /// its wall is there. Near zero when every agreeing wall is parallel.
    pub cross_agree: f64,
    /// The least constrained direction, radians in the target's cell frame.
    pub weak_axis: f64,
    /// Cells where both maps are known: the area the two maps can be checked against each
    /// other on (the mean of the two directions' estimates; zero from [`agreement_in`]).
    pub overlap_cells: f64,
    /// Information of the agreeing walls on a small motion of B, `(δx, δy)` in A's cells and
    /// `δθ` about A's cell origin: each agreeing wall cell adds `w·JᵀJ` with `J = [n, n·q⊥]`,
    /// its normal `n` and position `q` in A's cells, `w` its wall's straightness (point to
    /// line: it pins B across its wall only). Its shape, not its scale, is what it says.
    pub information: Matrix3<f64>,
}

impl Agreement {
    /// agree / (agree + conflict): the acceptance index on walls.
    pub fn acceptance(&self) -> f64 {
        let d = self.agree + self.conflict;
        if d == 0 {
            0.0
        } else {
            self.agree as f64 / d as f64
        }
    }

    /// Wilson score lower bound on the acceptance index at `z` standard deviations, counting
    /// each checked wall as one trial: a fit of a few metres of wall that agrees at 0.85 is
    /// a much weaker claim than one of a whole floor that does, since a search over a whole
    /// building finds some small patch that fits that well by chance.
    pub fn acceptance_bound(&self, z: f64) -> f64 {
        let n = (self.agree + self.conflict) as f64;
        if n == 0.0 {
            return 0.0;
        }
        let p = self.agree as f64 / n;
        let z2 = z * z;
        let centre = p + z2 / (2.0 * n);
        let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
        ((centre - half) / (1.0 + z2 / n)).max(0.0)
    }

    /// Overlap relative to the smaller map: the larger of the two known-cell overlap shares.
    pub fn overlap_share(&self) -> f64 {
        self.known_overlap_source.max(self.known_overlap_target)
    }

    /// Agreements minus weighted conflicts: how hypotheses are ranked.
    pub fn rank(&self, options: &VerifyOptions) -> f64 {
        self.agree as f64 - options.conflict_weight * self.conflict as f64
    }
}

struct Tally {
    agree: usize,
    conflict: usize,
    overlap: usize,
    checked: usize,
    /// Direction tensor of the agreeing walls' normals, in the common frame.
    tensor: SymTensor2,
    /// See [`Agreement::information`], in the common frame.
    information: Matrix3<f64>,
}

/// The unit normal of the wall through wall cell `(c, r)` of `fields`, weighted by the wall's
/// coherence there (1 on a straight wall, 0 at a corner or a blob), from the scatter of the
/// wall cells around it.
fn wall_normal(fields: &Fields, c: i64, r: i64, radius: i64) -> Option<(f64, f64)> {
    let mut scatter = SymTensor2::default();
    let mut n = 0usize;
    for dr in -radius..=radius {
        for dc in -radius..=radius {
            if fields.kind(c + dc, r + dr) == CellKind::Wall {
                scatter.add_outer(dc as f64, dr as f64, 1.0);
                n += 1;
            }
        }
    }
    if n < 3 {
        return None;
    }
    // Principal axis of the scatter is the wall's direction; the normal is across it.
    let total = scatter.xx + scatter.yy;
    if total <= 0.0 {
        return None;
    }
    let coherence = scatter.eigen_gap() / total;
    let normal = scatter.major_axis() + std::f64::consts::FRAC_PI_2;
    Some((coherence * normal.cos(), coherence * normal.sin()))
}

/// Every wall's [`wall_normal`] for `radius`, `[0, 0]` where it has none (a zero normal adds
/// nothing to a tensor, as no normal). A map is verified against its peers' maps many times
/// per revision, so the normals are computed once per `Fields` and kept; a call with another
/// radius than the kept one computes its own.
fn wall_normals(fields: &Fields, radius: i64) -> Cow<'_, [[f64; 2]]> {
    let compute = || -> Vec<[f64; 2]> {
        fields
            .walls
            .iter()
            .map(|p| {
                wall_normal(fields, floor_i64(p.x), floor_i64(p.y), radius)
                    .map_or([0.0, 0.0], |(x, y)| [x, y])
            })
            .collect()
    };
    let (kept_radius, kept) = fields.normals_cache().get_or_init(|| (radius, compute()));
    if *kept_radius == radius {
        Cow::Borrowed(kept)
    } else {
        Cow::Owned(compute())
    }
}

/// Counts `from`'s walls landing on `onto`; `common_from_walls` takes `from`'s cells into the
/// frame the two directions' tensors are summed in.
fn count(
    from: &Fields,
    onto: &Fields,
    onto_from_walls: &Isometry2<f64>,
    common_from_walls: &Isometry2<f64>,
    within: &Within<'_>,
    options: &VerifyOptions,
) -> Tally {
    let mut out = Tally {
        agree: 0,
        conflict: 0,
        overlap: 0,
        checked: 0,
        tensor: SymTensor2::default(),
        information: Matrix3::zeros(),
    };
    let (sin, cos) = common_from_walls.rotation.angle().sin_cos();
    let walls = &from.walls;
    // A region is small: every wall of it counts.
    let stride = match within {
        Within::All => walls.len().div_ceil(options.max_points.max(1)).max(1),
        _ => 1,
    };
    let normals = wall_normals(from, options.normal_radius);
    let screen = within.screen(walls, onto_from_walls);
    let rows = screen.rows.clone();
    for ((p, side), normal) in walls[rows.clone()]
        .iter()
        .zip(&from.free_sides[rows.clone()])
        .zip(&normals[rows])
        .step_by(stride)
    {
        if !screen.inside(p) {
            continue;
        }
        let q = onto_from_walls * p;
        if !within.keeps(p, &q) {
            continue;
        }
        let (c, r) = (floor_i64(q.x), floor_i64(q.y));
        out.checked += 1;
        let kind = onto.kind(c, r);
        if kind == CellKind::Unknown {
            continue;
        }
        out.overlap += 1;
        let d = onto.distance(c, r);
        if d <= options.agree_cells {
            if !onto.faces(q, onto_from_walls.rotation * side) {
                // Near a wall, but one seen from the other side (a partition's far surface):
                // it says nothing about this placement, as a wall landing on unknown.
                continue;
            }
            out.agree += 1;
            // Weighted normal turned into the common frame; its outer product, whose trace is
            // the coherence squared, so a straight wall cell counts about one.
            let [nx, ny] = *normal;
            let (x, y) = (cos * nx - sin * ny, sin * nx + cos * ny);
            let w = (x * x + y * y).sqrt();
            if w > 0.0 {
                out.tensor.add_outer(x, y, 1.0 / w);
                let c = common_from_walls * p;
                let j = Vector3::new(x, y, y * c.x - x * c.y) / w;
                out.information += w * j * j.transpose();
            }
        } else if kind == CellKind::Free && d > options.conflict_cells {
            out.conflict += 1;
        }
    }
    out
}

/// Share of `from`'s known samples that land on cells `onto` knows.
fn known_overlap(from: &Fields, onto: &Fields, onto_from: &Isometry2<f64>) -> f64 {
    let seen = from.known_samples.len();
    let hits = from
        .known_samples
        .iter()
        .filter(|p| {
            let q = onto_from * **p;
            onto.kind(floor_i64(q.x), floor_i64(q.y)) != CellKind::Unknown
        })
        .count();
    if seen == 0 {
        0.0
    } else {
        hits as f64 / seen as f64
    }
}

/// Which points of one direction's count take part: all, or those in a region of B (a piece
/// of a map that bends, see [`agreement_in`]), by where they lie in B's cells.
enum Within<'a> {
    All,
    /// B's own points, by where they are.
    SourceIn(&'a Region<'a>),
    /// A's points, by where they land in B.
    LandingIn(&'a Region<'a>),
}

impl Within<'_> {
    fn keeps(&self, p: &Point2<f64>, q: &Point2<f64>) -> bool {
        match self {
            Self::All => true,
            Self::SourceIn(region) => (region.contains)(p),
            Self::LandingIn(region) => (region.contains)(q),
        }
    }

    /// The run of `points` (row-major, in the counting map's cells) that can take part, and
    /// the columns of the region's box there: every point that `keeps` keeps is in both.
    /// `onto_from` carries the counting map's cells into the other's.
    fn screen(&self, points: &[Point2<f64>], onto_from: &Isometry2<f64>) -> Screen {
        let corners = match self {
            Self::All => return Screen::all(points.len()),
            Self::SourceIn(region) => region.corners,
            Self::LandingIn(region) => {
                let from_onto = onto_from.inverse();
                region.corners.map(|c| from_onto * c)
            }
        };
        // The box's bounds, a cell wider each way for rounding.
        let (mut lo, mut hi) = (corners[0], corners[0]);
        for c in &corners[1..] {
            lo = Point2::new(lo.x.min(c.x), lo.y.min(c.y));
            hi = Point2::new(hi.x.max(c.x), hi.y.max(c.y));
        }
        let start = points.partition_point(|p| p.y < lo.y - 1.0);
        let end = start + points[start..].partition_point(|p| p.y <= hi.y + 1.0);
        Screen {
            rows: start..end,
            cols: (lo.x - 1.0, hi.x + 1.0),
        }
    }
}

/// What [`Within::screen`] leaves to check: a run of points, and a range of columns.
struct Screen {
    rows: std::ops::Range<usize>,
    cols: (f64, f64),
}

impl Screen {
    fn all(n: usize) -> Self {
        Self {
            rows: 0..n,
            cols: (f64::NEG_INFINITY, f64::INFINITY),
        }
    }

    fn inside(&self, p: &Point2<f64>) -> bool {
        p.x >= self.cols.0 && p.x <= self.cols.1
    }
}

/// Measures a hypothesis `a_from_b` (cells of B into cells of A).
pub fn agreement(
    a: &Fields,
    b: &Fields,
    a_from_b: &Isometry2<f64>,
    options: &VerifyOptions,
) -> Agreement {
    let mut agr = measure(a, b, a_from_b, (&Within::All, &Within::All), options);
    agr.known_overlap_source = known_overlap(b, a, a_from_b);
    agr.known_overlap_target = known_overlap(a, b, &a_from_b.inverse());
    agr.overlap_cells = 0.5
        * (agr.known_overlap_source * b.known_cells as f64
            + agr.known_overlap_target * a.known_cells as f64);
    agr
}

/// A part of map B for [`agreement_in`]: the points of B's cells that `contains` keeps,
/// within the convex quadrilateral `corners` (B's cells), which must hold every point of the
/// part that lies in B's known cells.
pub struct Region<'a> {
    /// Corners of a convex box around the part, B's cells.
    pub corners: [Point2<f64>; 4],
    /// Whether a point of B's cells in the box is in the part.
    pub contains: &'a dyn Fn(&Point2<f64>) -> bool,
}

/// [`agreement`] of `region` of B, and of the part of A that lands there: how one piece of a
/// map that bends fits under its own transform. Every wall of the region is checked (no
/// subsampling). Points of A that land beyond the region's box are left out: they would land
/// on B's unknown cells, so only the count of A's points checked (`checked_target`) can tell.
/// Known cells are not measured (`known_overlap_source`, `known_overlap_target` and
/// `overlap_cells` are zero): a piece is judged on its walls, and the known samples were three
/// fifths of a piece's measure on `swarm-sim bench --bend`.
///
/// Walls are in row-major order, so the walls a box can hold are one run of rows of them,
/// screened by column: a piece is a small part of a map, and testing every point of both maps
/// against it was a third of bending's work.
pub fn agreement_in(
    a: &Fields,
    b: &Fields,
    a_from_b: &Isometry2<f64>,
    region: &Region<'_>,
    options: &VerifyOptions,
) -> Agreement {
    measure(
        a,
        b,
        a_from_b,
        (&Within::SourceIn(region), &Within::LandingIn(region)),
        options,
    )
}

/// Whether any wall of `region` of B lands on a cell A knows under `a_from_b`: what
/// [`agreement_in`]'s `overlap_source` being above zero says, without counting. A piece that
/// overlaps nothing of a partner is not fitted to it; where the count at the start is not
/// needed, this answer is.
pub fn overlaps_in(a: &Fields, b: &Fields, a_from_b: &Isometry2<f64>, region: &Region<'_>) -> bool {
    let within = Within::SourceIn(region);
    let screen = within.screen(&b.walls, a_from_b);
    b.walls[screen.rows.clone()]
        .iter()
        .filter(|p| screen.inside(p))
        .any(|p| {
            let q = a_from_b * p;
            within.keeps(p, &q) && a.kind(floor_i64(q.x), floor_i64(q.y)) != CellKind::Unknown
        })
}

fn measure(
    a: &Fields,
    b: &Fields,
    a_from_b: &Isometry2<f64>,
    (b_part, a_part): (&Within<'_>, &Within<'_>),
    options: &VerifyOptions,
) -> Agreement {
    let b_from_a = a_from_b.inverse();
    let ab = count(b, a, a_from_b, a_from_b, b_part, options);
    let ba = count(a, b, &b_from_a, &Isometry2::identity(), a_part, options);
    let tensor = ab.tensor.plus(&ba.tensor);
    Agreement {
        agree: ab.agree + ba.agree,
        conflict: ab.conflict + ba.conflict,
        overlap_source: ab.overlap,
        checked_source: ab.checked,
        overlap_target: ba.overlap,
        checked_target: ba.checked,
        known_overlap_source: 0.0,
        known_overlap_target: 0.0,
        information: ab.information + ba.information,
        cross_agree: tensor.min_eigenvalue().max(0.0),
        weak_axis: tensor.major_axis() + std::f64::consts::FRAC_PI_2,
        overlap_cells: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fields::FieldOptions;
    use crate::geometry::se2;
    use crate::grid::{FREE, GridGeometry, OCCUPIED, OccupancyGrid, walled_room};

    /// A free room with walls around and a wall across its middle.
    fn room() -> OccupancyGrid {
        let mut grid = walled_room(60, 40);
        for r in 0..25 {
            grid.set(30, r, OCCUPIED);
        }
        grid
    }

    #[test]
    fn wall_normals_are_kept_for_the_radius_they_were_computed_for() {
        let g = room();
        let f = Fields::new(&g, &FieldOptions::default()).unwrap();
        let o = VerifyOptions::default();
        assert!(f.normals_cache().get().is_none());
        let first = agreement(&f, &f, &se2(0.0, 0.0, 0.0), &o);
        let (radius, kept) = f
            .normals_cache()
            .get()
            .expect("kept by the first verification");
        assert_eq!(*radius, o.normal_radius);
        let fresh = |radius| -> Vec<[f64; 2]> {
            f.walls
                .iter()
                .map(|p| {
                    wall_normal(&f, floor_i64(p.x), floor_i64(p.y), radius)
                        .map_or([0.0, 0.0], |(x, y)| [x, y])
                })
                .collect()
        };
        assert_eq!(kept, &fresh(o.normal_radius));
        // A straight wall's normal is across it, at full coherence.
        assert!(kept.iter().any(|n| (n[0].abs() - 1.0).abs() < 1e-9));
        // The same verdict again from the kept normals; another radius computes its own.
        assert_eq!(agreement(&f, &f, &se2(0.0, 0.0, 0.0), &o), first);
        assert_eq!(&*wall_normals(&f, 1), &fresh(1)[..]);
        assert_ne!(fresh(1), fresh(o.normal_radius));
    }

    #[test]
    fn true_placement_agrees_and_shifted_one_conflicts() {
        let g = room();
        let f = Fields::new(&g, &FieldOptions::default()).unwrap();
        let o = VerifyOptions::default();
        let same = agreement(&f, &f, &se2(0.0, 0.0, 0.0), &o);
        assert_eq!(same.conflict, 0);
        assert_eq!(same.acceptance(), 1.0);
        assert_eq!(same.agree, 2 * f.walls.len());
        // Shifted by 10 cells: the middle wall lands in open space, the outer walls partly too.
        let off = agreement(&f, &f, &se2(10.0, 0.0, 0.0), &o);
        assert!(off.conflict > 20, "{off:?}");
        assert!(off.acceptance() < 0.8, "{off:?}");
        assert!(off.rank(&o) < same.rank(&o));
    }

    #[test]
    fn parallel_walls_constrain_one_direction_only() {
        // A hallway: two long parallel walls and nothing across them.
        let g = GridGeometry::new(80, 12, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut hall = OccupancyGrid::filled(g, FREE);
        for c in 0..80 {
            hall.set(c, 0, OCCUPIED);
            hall.set(c, 11, OCCUPIED);
        }
        let f = Fields::new(&hall, &FieldOptions::default()).unwrap();
        let o = VerifyOptions::default();
        let same = agreement(&f, &f, &se2(0.0, 0.0, 0.0), &o);
        let slid = agreement(&f, &f, &se2(20.0, 0.0, 0.0), &o);
        // Sliding along the hall agrees as well as the truth: only the tensor can tell.
        assert_eq!(slid.conflict, 0);
        assert!(same.agree > 300, "{same:?}");
        assert!(same.cross_agree < 5.0, "{same:?}");
        // The weak direction runs along the hall.
        assert!(same.weak_axis.sin().abs() < 0.05, "{same:?}");
        // The room's walls run both ways, and so does its agreement, however it is turned.
        let room = Fields::new(&room(), &FieldOptions::default()).unwrap();
        let r = agreement(&room, &room, &se2(0.0, 0.0, 0.0), &o);
        assert!(r.cross_agree > 100.0, "{r:?}");
    }

    /// Heading information that no shift explains: the Schur complement of the translation
    /// block, per unit of information across the walls.
    fn heading_information(m: &Matrix3<f64>) -> f64 {
        let t = m.fixed_view::<2, 2>(0, 0).into_owned();
        let b = m.fixed_view::<2, 1>(0, 2).into_owned();
        let inv = t.try_inverse().unwrap();
        (m[(2, 2)] - (b.transpose() * inv * b)[(0, 0)]) / t.trace()
    }

    #[test]
    fn information_pins_heading_by_how_far_apart_the_walls_lie() {
        let o = VerifyOptions::default();
        let info = |g: &OccupancyGrid| {
            let f = Fields::new(g, &FieldOptions::default()).unwrap();
            agreement(&f, &f, &se2(0.0, 0.0, 0.0), &o).information
        };
        // A hallway says nothing along itself.
        let g = GridGeometry::new(80, 12, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut hall = OccupancyGrid::filled(g, FREE);
        for c in 0..80 {
            hall.set(c, 0, OCCUPIED);
            hall.set(c, 11, OCCUPIED);
        }
        let h = info(&hall);
        assert!(h[(0, 0)] < 0.05 * h[(1, 1)], "{h}");
        // A room twice as wide and long: about four times the heading information per unit
        // across the walls (a little more: corners, whose normals blur, weigh less in it).
        let (small, large) = (info(&walled_room(60, 40)), info(&walled_room(120, 80)));
        let ratio = heading_information(&large) / heading_information(&small);
        assert!((3.5..5.0).contains(&ratio), "{ratio}");
    }

    #[test]
    fn the_tensor_sums_both_directions_in_one_frame() {
        // The hallway against a copy of itself stood on end: B's walls run up the page, and
        // the hypothesis turns them onto A's. Summed in one frame, every normal points across
        // the hall; summed in each map's own frame, they would look like walls both ways.
        let g = GridGeometry::new(80, 12, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut hall = OccupancyGrid::filled(g, FREE);
        let g = GridGeometry::new(12, 80, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
        let mut upright = OccupancyGrid::filled(g, FREE);
        for k in 0..80 {
            hall.set(k, 0, OCCUPIED);
            hall.set(k, 11, OCCUPIED);
            upright.set(0, k, OCCUPIED);
            upright.set(11, k, OCCUPIED);
        }
        let a = Fields::new(&hall, &FieldOptions::default()).unwrap();
        let b = Fields::new(&upright, &FieldOptions::default()).unwrap();
        let o = VerifyOptions::default();
        let t = se2(0.0, 12.0, -std::f64::consts::FRAC_PI_2);
        let agr = agreement(&a, &b, &t, &o);
        assert!(agr.agree > 300 && agr.conflict == 0, "{agr:?}");
        assert!(agr.cross_agree < 5.0, "{agr:?}");
        assert!(agr.weak_axis.sin().abs() < 0.05, "{agr:?}");
    }

    #[test]
    fn a_region_counts_what_its_box_screens_as_if_every_point_were_tested() {
        // The room against itself turned and shifted a little; the region is the lower left
        // part of B, where the middle wall begins (unbounded below and left, as a piece at a
        // lattice's corner is; the box ends at the grid).
        let g = room();
        let (a, b) = (
            Fields::new(&g, &FieldOptions::default()).unwrap(),
            Fields::new(&g, &FieldOptions::default()).unwrap(),
        );
        let o = VerifyOptions::default();
        let inside = |p: &Point2<f64>| p.x < 32.0 && p.y < 21.0;
        let square =
            [(0.0, 0.0), (32.0, 0.0), (32.0, 21.0), (0.0, 21.0)].map(|(x, y)| Point2::new(x, y));
        let far =
            [(-1e6, -1e6), (1e6, -1e6), (1e6, 1e6), (-1e6, 1e6)].map(|(x, y)| Point2::new(x, y));
        for t in [
            se2(0.0, 0.0, 0.0),
            se2(1.3, -0.7, 0.02),
            se2(-2.0, 1.5, -0.05),
        ] {
            let region = |corners| Region {
                corners,
                contains: &inside,
            };
            let screened = agreement_in(&a, &b, &t, &region(square), &o);
            let every = agreement_in(&a, &b, &t, &region(far), &o);
            assert!(screened.agree > 50, "{screened:?}");
            assert!(overlaps_in(&a, &b, &t, &region(square)));
            // The box holds the whole region, so nothing it keeps is lost (A's points land
            // inside it or not at all: the room's known cells are all in the grid).
            assert_eq!(screened, every);
        }
        // Carried off the room, the region lands on nothing A knows.
        let away = se2(500.0, 0.0, 0.0);
        let whole = Region {
            corners: far,
            contains: &inside,
        };
        let off = agreement_in(&a, &b, &away, &whole, &o);
        assert_eq!(off.overlap_source, 0);
        assert!(!overlaps_in(&a, &b, &away, &whole));
        // One wall of the region left on A's known cells is enough.
        let corner = |p: &Point2<f64>| p.x < 1.0 && p.y < 1.0;
        let one = Region {
            corners: far,
            contains: &corner,
        };
        let t = se2(0.0, 0.0, 0.0);
        assert_eq!(agreement_in(&a, &b, &t, &one, &o).overlap_source, 1);
        assert!(overlaps_in(&a, &b, &t, &one));
    }

    #[test]
    fn the_acceptance_bound_asks_more_of_little_evidence() {
        let of = |agree, conflict| Agreement {
            agree,
            conflict,
            ..Agreement::default()
        };
        let (small, large) = (of(190, 33), of(2_300, 310));
        assert!((small.acceptance() - 0.852).abs() < 1e-3);
        assert!(large.acceptance() > 0.88);
        // Same z: the bound of the small fit falls well below its index, the large one's not.
        assert!(
            small.acceptance_bound(2.0) < 0.81,
            "{}",
            small.acceptance_bound(2.0)
        );
        assert!(
            large.acceptance_bound(2.0) > 0.86,
            "{}",
            large.acceptance_bound(2.0)
        );
        assert_eq!(of(0, 0).acceptance_bound(2.0), 0.0);
        assert!(of(10, 0).acceptance_bound(2.0) < 1.0);
    }

    #[test]
    fn unknown_says_nothing() {
        let g = room();
        let f = Fields::new(&g, &FieldOptions::default()).unwrap();
        let far = agreement(&f, &f, &se2(1000.0, 0.0, 0.0), &VerifyOptions::default());
        assert_eq!((far.agree, far.conflict, far.overlap_source), (0, 0, 0));
        assert_eq!(far.acceptance(), 0.0);
    }
}
