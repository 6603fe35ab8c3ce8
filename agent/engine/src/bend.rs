//! Maps that bend: after the rigid merge, each map is cut into pieces whose poses are corrected
//! where the error is (the paper's "global error correction" done on pieces, not whole maps).
//!
//! A robot's SLAM drifts: two robots map one corridor a few cells apart, bent by a degree or
//! two over tens of metres, and one rigid transform per map leaves doubled walls at the far
//! end of the overlap. So, once a map is placed (its links verified, the pose graph solved):
//!
//! 1. **Pieces.** A lattice of nodes `piece_m` apart over the map's known cells; each wall
//!    belongs to its nearest node's piece. The result is a [`Warp`] over that lattice.
//! 2. **Piece links.** Each piece with walls is refined locally against every placed partner
//!    map it overlaps (a window of `window_m` and `window_rad` around where the rigid
//!    placement puts it) and verified on its own walls and the partner's walls that land on it
//!    with the same rules as a whole map (sides, agreement, conflicts: `verify::agreement_in`).
//!    A piece that does not agree well on enough wall gives no link: a piece link is a local
//!    fact, and a bad one is refused like a bad map link.
//! 3. **Correction.** One least-squares problem over the nodes' small corrections (a shift and
//!    a turn about the node each): every piece link pulls the warp where its walls are (the
//!    link measures the blended warp at the piece's wall centroid, so pieces pull what is drawn
//!    there); neighbouring nodes are tied by stiffness edges (their relative pose in the map,
//!    with an uncertainty that grows with their distance, as odometry drift does); every node is
//!    held weakly where the rigid placement put it, so pieces no link reaches follow their
//!    neighbours. The links' pull is robust (iteratively reweighted, Huber), and their
//!    information follows the walls that agree: a corridor's piece pins the warp across the
//!    corridor and hardly along it.
//! 4. **Bounds.** Elasticity is bounded by the drift model: once solved, no two neighbouring
//!    nodes may bend by more than `max_bend_xy` of their distance or `max_bend_theta_per_m`
//!    (the link that strains most is dropped and the solve runs again), and the bent map must
//!    agree with its partners at least as well as the rigid one, else the map stays rigid. A
//!    map whose links agree with the rigid placement comes out rigid to well under a cell.
//!
//! A live caller estimates the same maps again and again as they grow. A map bends again
//! from its last warp each round, unless its last bend still stands (its maps and their
//! arrangement did not change, [`Basis`]) or its last fits left it rigid: then it waits
//! longer after each such fit before it is fitted again ([`rounds_to_wait`]; a new partner
//! ends the wait), and is placed rigidly meanwhile.
//!
//! Map 0 is the reference and stays rigid; the others are bent one at a time, in the order the
//! verified links reach them from map 0, each against every placed map it may overlap, linked
//! to it or not: the maps bent before it as they were bent, the others as placed. Bent against
//! the maps before it alone, a map follows them where nothing holds it and leaves the map it
//! shares its far end with to meet it there, or to show its walls doubled (on replays of fhw
//! from corrected poses, whose maps need no bend, 0.918 of one merged map's walls were sharp,
//! against 0.955 rigid and 0.963 bent against every map). Two maps placed through others
//! overlap where the merged map would show their walls doubled, and a piece link there is as
//! local a fact as anywhere.

use crate::align::{self, AlignOptions, PreparedMap};
use crate::geometry::{Se2, wrap_angle};
use crate::merge::Estimate;
use crate::parallel;
use crate::verify::{self, Agreement};
use crate::warp::{self, Warp};
use nalgebra::{DMatrix, DVector, Matrix2, Point2, Vector2};

/// Every parameter of bending.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BendOptions {
    /// Distance between the lattice's nodes, metres: the size of a piece.
    pub piece_m: f64,
    /// How far a piece's local refinement may move it from the rigid placement, metres.
    pub window_m: f64,
    /// How far it may turn it, radians.
    pub window_rad: f64,
    /// Least agreeing wall in a piece for a link, metres (both directions summed).
    pub min_piece_agree_m: f64,
    /// Least acceptance index of a piece for a link.
    pub min_piece_acceptance: f64,
    /// Stiffness: standard deviation of a neighbour's relative shift per metre of distance.
    pub stiffness_xy: f64,
    /// Stiffness: standard deviation of a neighbour's relative turn per metre (radians).
    pub stiffness_theta_per_m: f64,
    /// Bound: the largest relative shift of two neighbouring nodes, per metre of distance, from
    /// scale drift; the stretch a heading drift gives walls seen from the side is added (a
    /// robot whose heading drifts by `max_bend_theta_per_m` maps a wall a piece's width
    /// beside its path that much longer or shorter, 4% at 8 m).
    pub max_bend_xy: f64,
    /// Bound: the largest relative turn of two neighbouring nodes, radians per metre.
    pub max_bend_theta_per_m: f64,
    /// Most nodes of a map's lattice (the spacing grows beyond): the solve is dense.
    pub max_nodes: usize,
    /// How weakly each node is held at the rigid placement (metres; radians below).
    pub hold_sigma_xy_m: f64,
    /// See `hold_sigma_xy_m`.
    pub hold_sigma_theta_rad: f64,
    /// Position uncertainty of one agreeing wall cell, cells.
    pub wall_sigma_cells: f64,
    /// Agreeing wall cells per independent sample (neighbouring cells of one wall share their
    /// error).
    pub walls_per_sample: f64,
    /// The best a piece's fit is good to, however many walls agree: its shift (cells) and its
    /// turn (radians), added to what the walls say (a piece of a few metres is a small lever
    /// for a turn, and its walls' errors are not independent).
    pub floor_sigma_cells: f64,
    /// See `floor_sigma_cells`.
    pub floor_sigma_theta_rad: f64,
}

impl Default for BendOptions {
    fn default() -> Self {
        Self {
            piece_m: 8.0,
            window_m: 0.5,
            window_rad: 3f64.to_radians(),
            min_piece_agree_m: 3.0,
            min_piece_acceptance: 0.85,
            stiffness_xy: 0.01,
            stiffness_theta_per_m: 0.15f64.to_radians(),
            max_bend_xy: 0.02,
            max_bend_theta_per_m: 0.3f64.to_radians(),
            max_nodes: 900,
            hold_sigma_xy_m: 2.0,
            hold_sigma_theta_rad: 0.2,
            wall_sigma_cells: 0.5,
            walls_per_sample: 4.0,
            floor_sigma_cells: 0.5,
            floor_sigma_theta_rad: 0.5f64.to_radians(),
        }
    }
}

/// Why a map was left rigid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rigid {
    /// No piece agreed well enough with a partner: nothing says where it bends.
    NoLinks,
    /// The links asked for more bending than drift explains.
    BeyondDrift,
    /// Bent, it agreed no better with its partners than rigid.
    NoBetter,
}

/// What bending did to one map.
#[derive(Clone, Debug, PartialEq)]
pub struct Bend {
    /// The map's `merged_from_map` as a warp (rigid when `left_rigid` says why).
    pub warp: Warp,
    /// Nodes of the lattice.
    pub nodes: usize,
    /// Piece links used in the correction (in its last pass; when left rigid, those it had).
    pub links: usize,
    /// Piece fits refused (too little or disagreeing wall) or dropped (beyond drift).
    pub refused: usize,
    /// Agreeing and conflicting walls of the pieces with their partners, rigid.
    pub rigid: (usize, usize),
    /// The same, bent (equal to `rigid` when left rigid).
    pub bent: (usize, usize),
    /// Largest shift from the rigid placement where the map has walls (at the pieces' wall
    /// centroids), metres.
    pub shift_m: f64,
    /// Largest turn from the rigid placement there, radians.
    pub turn_rad: f64,
    /// `None` when bent; else why not.
    pub left_rigid: Option<Rigid>,
    /// Whether it was fitted this round, or taken from an earlier one.
    pub origin: Origin,
    /// Fits in a row, this one included, that left the map rigid (0 when it bent).
    pub rigid_streak: u32,
    /// What it was bent from.
    pub basis: Basis,
}

/// Where a round's bend of a map came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin {
    /// Its pieces were fitted this round.
    Fitted,
    /// Taken as it stood from an earlier round: its maps and their arrangement stand (see
    /// [`Basis`]).
    Kept,
    /// Left rigid without a fit, this many rounds after the last fit left it rigid (see
    /// [`rounds_to_wait`]).
    Waiting(u32),
}

impl Bend {
    /// Whether the map waits for its next fit: a later round owes it one.
    pub fn waits(&self) -> bool {
        matches!(self.origin, Origin::Waiting(_))
    }
}

/// Rounds a map whose last `streak` fits in a row left it rigid waits before it is fitted
/// again, unless it gains a partner: 1, 2, 4, then 8.
///
/// Nine in ten fits end rigid (on `swarm-sim bench --bend`, 751 of 835 bends in 60 s ended
/// "no better"), and a map that fits rigidly against its partners mostly still does once it
/// has grown: a map drifts over tens of metres, which a robot maps in tens of seconds, not
/// in one round. Bending refines a placement the rigid verdict has already made, so a map
/// that waits is only drawn as the rigid merge would draw it.
pub fn rounds_to_wait(streak: u32) -> u32 {
    match streak {
        0 => 0,
        s => 1 << (s - 1).min(MAX_WAIT_LOG2),
    }
}

/// `rounds_to_wait` grows no further than 2 to this.
const MAX_WAIT_LOG2: u32 = 3;

/// What a bend was computed from: the map, its rigid placement, and its partners as they
/// stood. A live caller estimates the same maps again and again; a map whose grid and whose
/// partners' grids are the ones it was bent against, its partners where they were relative
/// to it (within [`KEPT_CELLS`] wherever they have known cells), would bend to where it did,
/// so its bend is kept, carried with its rigid placement, as a pair verified on nearly the
/// same maps is taken as settled. Anything else is bent again, and judged again.
#[derive(Clone, Debug, PartialEq)]
pub struct Basis {
    /// [`PreparedMap::digest`] of the map.
    map: u64,
    /// Its `merged_from_map` then.
    rigid: Se2,
    /// The warp then, when it bent.
    warp: Option<Warp>,
    /// Each partner's digest and warp then.
    partners: Vec<(u64, Warp)>,
}

/// How far a map's partners may have moved relative to it for its bend to be kept, cells: a
/// bend's passes count as settled once the warp moves by less than this.
pub const KEPT_CELLS: f64 = 0.25;

/// A placed map that another is bent against, as it stands (rigid or already bent).
#[derive(Clone, Copy, Debug)]
pub struct Partner<'a> {
    /// The map.
    pub map: &'a PreparedMap,
    /// Its `merged_from_map`.
    pub warp: &'a Warp,
}

/// The nodes of a map's lattice, in the map's frame.
#[derive(Clone, Copy, Debug)]
struct Lattice {
    origin: Point2<f64>,
    spacing: f64,
    cols: usize,
    rows: usize,
}

impl Lattice {
    /// Over the known cells of `grid`, `piece_m` apart, or further when that would be more
    /// than `max_nodes`.
    fn over(map: &PreparedMap, options: &BendOptions) -> Option<Self> {
        let g = map.grid().geometry();
        let known = map.grid().known_bounds()?;
        let res = g.res_m_per_cell();
        let (lo, hi) = known.bounds_m(res, &g.map_from_grid());
        let mut spacing = options.piece_m.max(res);
        loop {
            let cols = ((hi.x - lo.x) / spacing).ceil() as usize + 1;
            let rows = ((hi.y - lo.y) / spacing).ceil() as usize + 1;
            if cols.saturating_mul(rows) <= options.max_nodes.max(1) {
                // Centred on the known box.
                let extra = Vector2::new(
                    (cols - 1) as f64 * spacing - (hi.x - lo.x),
                    (rows - 1) as f64 * spacing - (hi.y - lo.y),
                );
                return Some(Self {
                    origin: lo - extra * 0.5,
                    spacing,
                    cols,
                    rows,
                });
            }
            spacing *= 1.25;
        }
    }

    fn len(&self) -> usize {
        self.cols * self.rows
    }

    fn point(&self, k: usize) -> Point2<f64> {
        let (c, r) = (k % self.cols, k / self.cols);
        self.origin + Vector2::new(c as f64, r as f64) * self.spacing
    }

    /// The node whose piece holds map-frame point `p`.
    fn nearest(&self, p: Point2<f64>) -> usize {
        let d = (p - self.origin) / self.spacing;
        let clamp = |v: f64, n: usize| v.round().max(0.0).min((n - 1) as f64) as usize;
        clamp(d.y, self.rows) * self.cols + clamp(d.x, self.cols)
    }

    /// Whether a point of the map's cells (`map_from_grid`, `res`) is in node `k`'s piece:
    /// `nearest(map_from_grid * (p * res)) == k`, as one affine step and four comparisons
    /// (the test runs for every wall and known sample a piece's box holds, and as `nearest`
    /// it was a sixth of bending's work).
    fn holds(
        &self,
        k: usize,
        map_from_grid: &Se2,
        res: f64,
    ) -> impl Fn(&Point2<f64>) -> bool + use<> {
        // Lattice coordinates of a cell: `d = a * p + b`.
        let a = map_from_grid.rotation.to_rotation_matrix().into_inner() * (res / self.spacing);
        let b = (Point2::from(map_from_grid.translation.vector) - self.origin) / self.spacing;
        // `round` takes halves away from zero, so node c holds [c - 0.5, c + 0.5), and the
        // nodes at the lattice's edges everything beyond.
        let span = |c: usize, n: usize| {
            let lo = if c == 0 {
                f64::NEG_INFINITY
            } else {
                c as f64 - 0.5
            };
            let hi = if c + 1 >= n {
                f64::INFINITY
            } else {
                c as f64 + 0.5
            };
            (lo, hi)
        };
        let (x, y) = (
            span(k % self.cols, self.cols),
            span(k / self.cols, self.rows),
        );
        move |p: &Point2<f64>| {
            let d = a * p.coords + b;
            x.0 <= d.x && d.x < x.1 && y.0 <= d.y && d.y < y.1
        }
    }

    /// Each node's 4-neighbours of higher index, once per edge.
    fn edges(&self) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for r in 0..self.rows {
            for c in 0..self.cols {
                let k = r * self.cols + c;
                if c + 1 < self.cols {
                    out.push((k, k + 1));
                }
                if r + 1 < self.rows {
                    out.push((k, k + self.cols));
                }
            }
        }
        out
    }

    /// The warp whose nodes are `f` at the nodes' points, if none departs from `rigid` further
    /// than the passes of one bend could move a piece (an earlier bend that departs further is
    /// no start: a start never lets a map reach where a bend from its rigid placement could
    /// not).
    fn resample(
        &self,
        f: impl Fn(Point2<f64>) -> Se2,
        rigid: &Se2,
        options: &BendOptions,
    ) -> Option<Warp> {
        let reach_m = PASSES as f64 * options.window_m;
        let reach_rad = PASSES as f64 * options.window_rad;
        let nodes: Vec<Se2> = (0..self.len()).map(|k| f(self.point(k))).collect();
        let near = nodes.iter().enumerate().all(|(k, t)| {
            let p = self.point(k);
            (t * p - rigid * p).norm() <= reach_m
                && wrap_angle(t.rotation.angle() - rigid.rotation.angle()).abs() <= reach_rad
        });
        near.then(|| Warp::new(self.origin, self.spacing, (self.cols, self.rows), nodes).ok())
            .flatten()
    }

    /// The warp these node corrections give (shift `d` and turn `th` about each node's image).
    fn warp(&self, rigid: &Se2, x: &DVector<f64>) -> Warp {
        let nodes = (0..self.len())
            .map(|k| correct(rigid, self.point(k), x[3 * k], x[3 * k + 1], x[3 * k + 2]))
            .collect();
        Warp::new(self.origin, self.spacing, (self.cols, self.rows), nodes)
            // The lattice is finite by construction and the solve's numbers are checked.
            .unwrap_or_else(|_| Warp::rigid(*rigid))
    }

    /// The square of node `k`'s piece, the map-frame points nearest to it within the
    /// lattice (every known cell of the map is within), as corners in the map's cells
    /// (`map_from_grid`, `res`).
    fn square_cells(&self, k: usize, map_from_grid: &Se2, res: f64) -> [Point2<f64>; 4] {
        let centre = self.point(k);
        let half = 0.5 * self.spacing;
        let grid_from_map = map_from_grid.inverse();
        [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)].map(|(sx, sy)| {
            let corner = grid_from_map * (centre + Vector2::new(sx * half, sy * half));
            Point2::from(corner.coords / res)
        })
    }

    /// The nodes around map-frame point `p` and their bilinear weights, as the warp blends.
    fn corners(&self, p: Point2<f64>) -> [(usize, f64); 4] {
        warp::bilinear(self.origin, self.spacing, (self.cols, self.rows), p)
    }
}

/// `rigid` corrected at map-frame point `c`: turned by `th` about where it puts `c`, then
/// shifted by `(dx, dy)` in the merged frame.
fn correct(rigid: &Se2, c: Point2<f64>, dx: f64, dy: f64, th: f64) -> Se2 {
    let at = rigid * c;
    Se2::translation(at.x + dx, at.y + dy)
        * Se2::rotation(th)
        * Se2::translation(-at.x, -at.y)
        * rigid
}

/// One piece's local fit against one partner: what it measures of the warp.
#[derive(Clone, Debug)]
struct PieceLink {
    /// The piece's wall centroid, map frame.
    at: Point2<f64>,
    /// Where the fit puts it, minus where the rigid placement does (merged frame).
    shift: Vector2<f64>,
    /// The fit's turn from the rigid placement.
    turn: f64,
    /// Information of `shift` (merged frame, 1/m²) and of `turn` (1/rad²).
    info_xy: Matrix2<f64>,
    info_theta: f64,
}

/// A piece against a partner, measured where the fit started (if asked) and (when it agrees)
/// fitted.
#[derive(Clone, Debug)]
struct PieceFit {
    start: Option<Agreement>,
    link: Option<PieceLink>,
}

/// One piece of the map with walls enough to be fitted: what every pass of every partner
/// reads of it, measured once.
struct Piece {
    /// Its lattice node.
    node: usize,
    /// Its wall points (cells) and the sides they were seen from.
    points: Vec<Point2<f64>>,
    sides: Vec<Vector2<f64>>,
    /// The walls' centroid, map frame.
    centroid: Point2<f64>,
    /// The farthest wall from the centroid, cells (at least 1).
    reach_cells: f64,
    /// The walls' mean squared distance from the centroid, m².
    spread_m2: f64,
}

/// One piece against one partner.
struct Job<'a> {
    partner: Partner<'a>,
    piece: &'a Piece,
}

/// Where a map was bent before: its rigid placement then and what bending did. A live caller
/// bends the same maps again and again as they grow; starting from the last warp (moved with
/// the rigid placement) the passes start near where they end, and most settle in one; and a
/// bend whose maps did not change is kept (see [`Basis`]).
#[derive(Clone, Copy, Debug)]
pub struct BentBefore<'a> {
    /// `merged_from_map` then.
    pub rigid: Se2,
    /// The bend then (bent or left rigid).
    pub bend: &'a Bend,
    /// Whether, left rigid then, it may wait for its next fit (see [`rounds_to_wait`]): not
    /// once its grid stands still, when no later round may come to fit it.
    pub may_wait: bool,
}

/// `before` carried to the map's rigid placement now, if it still stands: the same map and
/// the same partners, each where it was relative to the map (see [`Basis`]).
fn kept(
    before: &Bend,
    map: &PreparedMap,
    merged_from_map: &Se2,
    partners: &[Partner<'_>],
) -> Option<Bend> {
    let basis = &before.basis;
    if basis.map != map.digest() || basis.partners.len() != partners.len() {
        return None;
    }
    let moved = merged_from_map * basis.rigid.inverse();
    let tolerance = KEPT_CELLS * map.grid().geometry().res_m_per_cell();
    let stand = partners.iter().all(|p| {
        let digest = p.map.digest();
        basis
            .partners
            .iter()
            .any(|(d, then)| *d == digest && moved_with(p, then, &moved, tolerance))
    });
    stand.then(|| Bend {
        warp: basis
            .warp
            .as_ref()
            .map_or_else(|| Warp::rigid(*merged_from_map), |w| w.carried(&moved)),
        origin: Origin::Kept,
        ..before.clone()
    })
}

/// `before`, left rigid, still waiting for its next fit (see [`rounds_to_wait`]): the map
/// placed rigidly at `merged_from_map`, with what the last fit measured. A map that now
/// overlaps more maps than it was fitted against is fitted at once.
fn waiting(before: &Bend, merged_from_map: &Se2, partners: usize) -> Option<Bend> {
    before.left_rigid?;
    let waited = match before.origin {
        Origin::Waiting(n) => n,
        Origin::Fitted | Origin::Kept => 0,
    };
    (waited < rounds_to_wait(before.rigid_streak) && partners <= before.basis.partners.len()).then(
        || Bend {
            warp: Warp::rigid(*merged_from_map),
            origin: Origin::Waiting(waited + 1),
            ..before.clone()
        },
    )
}

/// Whether `partner` now lies where warp `then` put it, carried by `moved`, within
/// `tolerance` metres: at the corners and the centre of its known cells and at every node of
/// either warp.
fn moved_with(partner: &Partner<'_>, then: &Warp, moved: &Se2, tolerance: f64) -> bool {
    let g = partner.map.grid().geometry();
    // The box of its known cells (their samples: a scan of every cell would cost more than
    // the check), in its map frame.
    let samples = &partner.map.fine().known_samples;
    let Some(first) = samples.first() else {
        // Nothing known: nothing of it to lie anywhere.
        return true;
    };
    let (lo, hi) = samples
        .iter()
        .fold((*first, *first), |(lo, hi), p| (lo.inf(p), hi.sup(p)));
    let (res, map_from_grid) = (g.res_m_per_cell(), g.map_from_grid());
    let mut points: Vec<Point2<f64>> = [
        (lo.x, lo.y),
        (hi.x, lo.y),
        (hi.x, hi.y),
        (lo.x, hi.y),
        (0.5 * (lo.x + hi.x), 0.5 * (lo.y + hi.y)),
    ]
    .into_iter()
    .map(|(x, y)| map_from_grid * Point2::new(x * res, y * res))
    .collect();
    for warp in [partner.warp, then] {
        let (cols, rows) = warp.shape();
        points.extend((0..rows).flat_map(|r| (0..cols).map(move |c| warp.node_point(c, r))));
    }
    points
        .iter()
        .all(|&p| (partner.warp.apply(p) - moved * then.apply(p)).norm() <= tolerance)
}

/// Bends `map`, placed rigidly at `merged_from_map`, against `partners` (see the module docs),
/// starting from where it was bent `before` if given. The result is judged against the rigid
/// placement either way; the start changes only where the pieces are first fitted from.
pub fn bend_map(
    map: &PreparedMap,
    merged_from_map: &Se2,
    before: Option<BentBefore<'_>>,
    partners: &[Partner<'_>],
    options: &BendOptions,
    align_options: &AlignOptions,
    threads: usize,
) -> Bend {
    let basis = Basis {
        map: map.digest(),
        rigid: *merged_from_map,
        warp: None,
        partners: partners
            .iter()
            .map(|p| (p.map.digest(), p.warp.clone()))
            .collect(),
    };
    // A fit that leaves the map rigid extends the streak of the fits before it; a start from
    // a bend that was kept or waited carries the streak it had.
    let streak = before.map_or(0, |b| b.bend.rigid_streak) + 1;
    let rigid_bend = |nodes, links, refused, tally: (usize, usize), why| Bend {
        origin: Origin::Fitted,
        rigid_streak: streak,
        basis: basis.clone(),
        warp: Warp::rigid(*merged_from_map),
        nodes,
        links,
        refused,
        rigid: tally,
        bent: tally,
        shift_m: 0.0,
        turn_rad: 0.0,
        left_rigid: Some(why),
    };
    let Some(lattice) = Lattice::over(map, options) else {
        return rigid_bend(0, 0, 0, (0, 0), Rigid::NoLinks);
    };
    let g = map.grid().geometry();
    let res = g.res_m_per_cell();
    let map_of_cell = |p: &Point2<f64>| g.map_from_grid() * (p * res);
    // Walls by piece.
    let fine = map.fine();
    let mut points_of: Vec<Vec<Point2<f64>>> = vec![Vec::new(); lattice.len()];
    let mut sides_of: Vec<Vec<Vector2<f64>>> = vec![Vec::new(); lattice.len()];
    for (p, s) in fine.walls.iter().zip(&fine.free_sides) {
        let k = lattice.nearest(map_of_cell(p));
        points_of[k].push(*p);
        sides_of[k].push(*s);
    }
    let min_points = (options.min_piece_agree_m / res * 0.5).ceil() as usize;
    let pieces: Vec<Piece> = points_of
        .into_iter()
        .zip(sides_of)
        .enumerate()
        .filter(|(_, (points, _))| points.len() >= min_points)
        .map(|(node, (points, sides))| {
            let n = points.len() as f64;
            let centroid = Point2::from(
                points
                    .iter()
                    .map(|p| map_of_cell(p).coords)
                    .sum::<Vector2<f64>>()
                    / n,
            );
            let offsets = || points.iter().map(|p| map_of_cell(p) - centroid);
            Piece {
                node,
                reach_cells: offsets().map(|d| d.norm() / res).fold(1.0, f64::max),
                spread_m2: offsets().map(|d| d.norm_squared()).sum::<f64>() / n,
                centroid,
                points,
                sides,
            }
        })
        .collect();
    let jobs: Vec<Job<'_>> = partners
        .iter()
        .flat_map(|partner| {
            pieces.iter().map(|piece| Job {
                partner: *partner,
                piece,
            })
        })
        .collect();
    // Passes: each fits the pieces from where the last one's warp puts them, so a piece the
    // rigid placement left beyond its window is reached once its neighbours have bent. The
    // first starts from the earlier bend, if any, carried along with the rigid placement.
    let start = before
        .filter(|b| b.bend.left_rigid.is_none())
        .and_then(|b| {
            let moved = *merged_from_map * b.rigid.inverse();
            lattice.resample(|p| moved * b.bend.warp.local(p), merged_from_map, options)
        });
    let warm = start.is_some();
    let mut warp = start.unwrap_or_else(|| Warp::rigid(*merged_from_map));
    // Against the rigid placement: from the first pass's starts when that is where it
    // started, else measured here.
    let mut tally_rigid = if warm {
        jobs.iter()
            .map(|job| {
                let agr = piece_agreement(
                    map,
                    &job.partner,
                    merged_from_map,
                    &lattice,
                    job.piece,
                    align_options,
                );
                (agr.agree, agr.conflict)
            })
            .fold((0, 0), |(a, c), (da, dc)| (a + da, c + dc))
    } else {
        (0, 0)
    };
    let mut used = 0;
    let mut refused = 0;
    for pass in 0..PASSES {
        // The first pass of a cold start is where the rigid placement is measured.
        let tally = pass == 0 && !warm;
        let starts = Pass { warp: &warp, tally };
        let fits: Vec<Option<PieceFit>> =
            parallel::map_chunked(&jobs, threads, "bend", |job, _| {
                fit_piece(
                    map,
                    merged_from_map,
                    &starts,
                    &lattice,
                    job,
                    options,
                    align_options,
                )
            });
        let measured: Vec<&PieceFit> = fits.iter().flatten().collect();
        if tally {
            tally_rigid = measured
                .iter()
                .filter_map(|f| f.start.as_ref())
                .fold((0, 0), |(a, c), s| (a + s.agree, c + s.conflict));
        }
        let mut links: Vec<&PieceLink> = measured.iter().filter_map(|f| f.link.as_ref()).collect();
        refused = measured.len() - links.len();
        if links.is_empty() {
            if pass == 0 {
                return rigid_bend(lattice.len(), 0, refused, tally_rigid, Rigid::NoLinks);
            }
            break;
        }
        // Solve; while a neighbour pair bends beyond drift, drop the link that strains most.
        let solved = loop {
            let Some(x) = solve(&lattice, merged_from_map, &links, options) else {
                break None;
            };
            if within_drift(&lattice, merged_from_map, &x, &links, options, res) {
                break Some(x);
            }
            let worst = links
                .iter()
                .enumerate()
                .map(|(k, l)| (k, strain(&lattice, merged_from_map, &x, l)))
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(k, _)| k);
            match worst {
                Some(k) if links.len() > 1 => {
                    links.remove(k);
                    refused += 1;
                }
                _ => break None,
            }
        };
        let Some(solution) = solved else {
            return rigid_bend(
                lattice.len(),
                links.len(),
                refused,
                tally_rigid,
                Rigid::BeyondDrift,
            );
        };
        used = links.len();
        let next = lattice.warp(merged_from_map, &solution);
        // Converged (a rigid map at once): where the links are, the warp moved by under a
        // quarter of a cell since the last pass.
        let settled = links
            .iter()
            .all(|l| (next.apply(l.at) - warp.apply(l.at)).norm() < 0.25 * res);
        warp = next;
        if settled {
            break;
        }
    }
    // The bent map against its partners, piece by piece, under the warp's local transforms.
    let bent_tally = jobs
        .iter()
        .map(|job| {
            let local = warp.local(job.piece.centroid);
            let agr = piece_agreement(
                map,
                &job.partner,
                &local,
                &lattice,
                job.piece,
                align_options,
            );
            (agr.agree, agr.conflict)
        })
        .fold((0, 0), |(a, c), (da, dc)| (a + da, c + dc));
    let rank = |(a, c): (usize, usize)| a as f64 - align_options.verify.conflict_weight * c as f64;
    let acceptance = |(a, c): (usize, usize)| a as f64 / (a + c).max(1) as f64;
    // Bent, the map must agree as a whole as well as a placement must (pieces nudged one by
    // one cannot carry a wrong placement into agreement), and clearly better than rigid: by a
    // piece's worth of wall, or a hundredth of the walls checked. A map the rigid placement
    // fits stays rigid, not nudged by its pieces' noise.
    let gain = (options.min_piece_agree_m / res).max(0.01 * (tally_rigid.0 + tally_rigid.1) as f64);
    if acceptance(bent_tally) < align_options.min_acceptance
        || rank(bent_tally) < rank(tally_rigid) + gain
    {
        return rigid_bend(lattice.len(), used, refused, tally_rigid, Rigid::NoBetter);
    }
    // How far the warp moved the map where it has walls (the lattice's corners beyond them
    // only extrapolate).
    let (mut shift_m, mut turn_rad) = (0.0f64, 0.0f64);
    for piece in &pieces {
        let at = piece.centroid;
        let local = warp.local(at);
        shift_m = shift_m.max((local * at - merged_from_map * at).norm());
        turn_rad = turn_rad
            .max(wrap_angle(local.rotation.angle() - merged_from_map.rotation.angle()).abs());
    }
    Bend {
        basis: Basis {
            warp: Some(warp.clone()),
            ..basis
        },
        origin: Origin::Fitted,
        rigid_streak: 0,
        warp,
        nodes: lattice.len(),
        links: used,
        refused,
        rigid: tally_rigid,
        bent: bent_tally,
        shift_m,
        turn_rad,
        left_rigid: None,
    }
}

/// Where the partner is near merged point `q`: its local `merged_from_partner`.
fn partner_local(partner: &Partner<'_>, q: Point2<f64>) -> Se2 {
    partner.warp.local(partner.warp.invert(q))
}

/// Whether `piece` of `map`, carried by `merged_from_map`, lands on anything `partner`
/// knows: [`piece_agreement`]'s `overlap_source` above zero, without the counts.
fn piece_overlaps(
    map: &PreparedMap,
    partner: &Partner<'_>,
    merged_from_map: &Se2,
    lattice: &Lattice,
    piece: &Piece,
) -> bool {
    let (t, in_piece, corners) = piece_frame(map, partner, merged_from_map, lattice, piece);
    let region = verify::Region {
        corners,
        contains: &in_piece,
    };
    verify::overlaps_in(partner.map.fine(), map.fine(), &t, &region)
}

/// The cells of `partner` from the cells of `map` where `piece` is carried by
/// `merged_from_map`, the piece's cells and their box (`map`'s cells).
fn piece_frame(
    map: &PreparedMap,
    partner: &Partner<'_>,
    merged_from_map: &Se2,
    lattice: &Lattice,
    piece: &Piece,
) -> (Se2, impl Fn(&Point2<f64>) -> bool, [Point2<f64>; 4]) {
    let g = map.grid().geometry();
    let res = g.res_m_per_cell();
    let l = partner_local(partner, merged_from_map * piece.centroid);
    let t = align::cells_from_map(
        partner.map.grid(),
        map.grid(),
        &(l.inverse() * merged_from_map),
        res,
    );
    let in_piece = lattice.holds(piece.node, &g.map_from_grid(), res);
    let corners = lattice.square_cells(piece.node, &g.map_from_grid(), res);
    (t, in_piece, corners)
}

/// The agreement of `piece` of `map` with `partner` when the piece is carried by
/// `merged_from_map`.
fn piece_agreement(
    map: &PreparedMap,
    partner: &Partner<'_>,
    merged_from_map: &Se2,
    lattice: &Lattice,
    piece: &Piece,
    options: &AlignOptions,
) -> Agreement {
    let (t, in_piece, corners) = piece_frame(map, partner, merged_from_map, lattice, piece);
    let region = verify::Region {
        corners,
        contains: &in_piece,
    };
    verify::agreement_in(partner.map.fine(), map.fine(), &t, &region, &options.verify)
}

/// Where a pass fits the pieces from: the last pass's warp, and whether it measures the
/// pieces there too (a tally of the rigid placement).
struct Pass<'a> {
    warp: &'a Warp,
    tally: bool,
}

/// Refines one piece against one partner from where `pass` puts it and measures it (where it
/// starts too, if the pass tallies); `None` when the piece does not overlap the partner.
fn fit_piece(
    map: &PreparedMap,
    merged_from_map: &Se2,
    pass: &Pass<'_>,
    lattice: &Lattice,
    job: &Job<'_>,
    options: &BendOptions,
    align_options: &AlignOptions,
) -> Option<PieceFit> {
    let g = map.grid().geometry();
    let res = g.res_m_per_cell();
    let partner = &job.partner;
    if (partner.map.grid().geometry().res_m_per_cell() - res).abs() > 1e-12 {
        return None;
    }
    let piece = job.piece;
    let centroid = piece.centroid;
    let from = pass.warp.local(centroid);
    let local = partner_local(partner, from * centroid);
    let partner_from_map = local.inverse() * from;
    let start = align::cells_from_map(partner.map.grid(), map.grid(), &partner_from_map, res);
    let a = partner.map.fine();
    // Nothing of the partner here: no fit, and nothing to count. Only a tally needs the
    // counts; the question alone stops at the first wall that lands on a known cell.
    let at_start = if pass.tally {
        let agr = piece_agreement(map, partner, &from, lattice, piece, align_options);
        if agr.overlap_source == 0 {
            return None;
        }
        Some(agr)
    } else if piece_overlaps(map, partner, &from, lattice, piece) {
        None
    } else {
        return None;
    };
    // Angle steps of about a cell at the piece's reach.
    let step = (1.0 / piece.reach_cells).clamp(1e-4, 0.05);
    let window = (options.window_m / res).round().max(1.0) as i32;
    let steps = (options.window_rad / step).round().clamp(1.0, 24.0) as i32;
    // The window's best whole-cell shift and angle step, then a sub-cell climb from there on
    // the walls that face the partner at it (a climb before it would only move the start of
    // the second window, which reaches a cell and half a step each way anyway).
    let points = align::facing(a, &piece.points, &piece.sides, &start);
    let near = align::best_in_window(&a.score, &points, &start, window, steps, step);
    let points = align::facing(a, &piece.points, &piece.sides, &near);
    let t = align::refine(&a.score, &points, &near, 1, 1, step * 0.5);
    let fitted = align::map_from_cells(partner.map.grid(), map.grid(), &t, res);
    let merged_fit = local * fitted;
    let agr = piece_agreement(map, partner, &merged_fit, lattice, piece, align_options);
    // The climb after the window may wander on: a fit beyond the window is no local fact.
    let moved = (merged_fit * centroid - from * centroid).norm();
    let turned = wrap_angle(merged_fit.rotation.angle() - from.rotation.angle()).abs();
    let good = agr.acceptance() >= options.min_piece_acceptance
        && agr.agree as f64 * res >= options.min_piece_agree_m
        && moved <= options.window_m + res
        && turned <= options.window_rad + step;
    let link = good.then(|| {
        let shift = merged_fit * centroid - merged_from_map * centroid;
        let turn = wrap_angle(merged_fit.rotation.angle() - merged_from_map.rotation.angle());
        // The agreeing walls' direction tensor, rebuilt from its smaller eigenvalue and the
        // axis it is along, turned from the partner's cells into the merged frame.
        let cross = agr.cross_agree.max(0.0);
        let strong = (agr.agree as f64 - cross).max(cross);
        let axis = agr.weak_axis
            + (local * partner.map.grid().geometry().map_from_grid())
                .rotation
                .angle();
        let w = Vector2::new(axis.cos(), axis.sin());
        let n = Vector2::new(-w.y, w.x);
        let sigma_m = options.wall_sigma_cells * res;
        let per = 1.0 / (options.walls_per_sample * sigma_m * sigma_m);
        let floor_xy = (options.floor_sigma_cells * res).powi(2);
        let soften = |info: f64| 1.0 / (1.0 / info.max(1e-12) + floor_xy);
        let info_xy =
            n * n.transpose() * soften(strong * per) + w * w.transpose() * soften(cross * per);
        let info_theta = 1.0
            / (1.0 / (agr.agree as f64 * piece.spread_m2 * per).max(1e-12)
                + options.floor_sigma_theta_rad.powi(2));
        PieceLink {
            at: centroid,
            shift,
            turn,
            info_xy,
            info_theta,
        }
    });
    Some(PieceFit {
        start: at_start,
        link,
    })
}

/// What the warp with corrections `x` predicts of a link: the shift and turn at its point.
fn predicted(
    lattice: &Lattice,
    rigid: &Se2,
    x: &DVector<f64>,
    link: &PieceLink,
) -> (Vector2<f64>, f64) {
    let at = rigid * link.at;
    let (mut shift, mut turn) = (Vector2::zeros(), 0.0);
    for (k, w) in lattice.corners(link.at) {
        let lever = at - rigid * lattice.point(k);
        let th = x[3 * k + 2];
        shift += w * (Vector2::new(x[3 * k], x[3 * k + 1]) + th * Vector2::new(-lever.y, lever.x));
        turn += w * th;
    }
    (shift, turn)
}

/// A link's Mahalanobis residual under corrections `x`.
fn strain(lattice: &Lattice, rigid: &Se2, x: &DVector<f64>, link: &PieceLink) -> f64 {
    let (shift, turn) = predicted(lattice, rigid, x, link);
    let r = shift - link.shift;
    let rt = turn - link.turn;
    ((r.transpose() * link.info_xy * r)[0] + rt * rt * link.info_theta)
        .max(0.0)
        .sqrt()
}

/// The node corrections (shift x, y and turn per node, in the merged frame) that best fit the
/// links, the stiffness edges and the weak hold; `None` when the numbers are not finite.
fn solve(
    lattice: &Lattice,
    rigid: &Se2,
    links: &[&PieceLink],
    options: &BendOptions,
) -> Option<DVector<f64>> {
    let n = 3 * lattice.len();
    let mut weights = vec![1.0; links.len()];
    let mut x = DVector::zeros(n);
    for _round in 0..IRLS_ROUNDS {
        let mut h = DMatrix::<f64>::zeros(n, n);
        let mut b = DVector::<f64>::zeros(n);
        // Hold.
        let (hx, ht) = (
            1.0 / options.hold_sigma_xy_m.powi(2),
            1.0 / options.hold_sigma_theta_rad.powi(2),
        );
        for k in 0..lattice.len() {
            h[(3 * k, 3 * k)] += hx;
            h[(3 * k + 1, 3 * k + 1)] += hx;
            h[(3 * k + 2, 3 * k + 2)] += ht;
        }
        // Stiffness: d_l - d_k - mean turn x perp(lever) = 0, turn_l - turn_k = 0.
        for (k, l) in lattice.edges() {
            let lever = rigid * lattice.point(l) - rigid * lattice.point(k);
            let dist = lever.norm();
            let ix = 1.0 / (options.stiffness_xy * dist).powi(2);
            let it = 1.0 / (options.stiffness_theta_per_m * dist).powi(2);
            let perp = Vector2::new(-lever.y, lever.x);
            for axis in 0..2 {
                let mut row = [(0usize, 0.0f64); 4];
                row[0] = (3 * l + axis, 1.0);
                row[1] = (3 * k + axis, -1.0);
                row[2] = (3 * k + 2, -0.5 * perp[axis]);
                row[3] = (3 * l + 2, -0.5 * perp[axis]);
                add_row(&mut h, &mut b, &row, 0.0, ix);
            }
            add_row(
                &mut h,
                &mut b,
                &[(3 * l + 2, 1.0), (3 * k + 2, -1.0)],
                0.0,
                it,
            );
        }
        // Links: the blended warp at each link's point.
        for (link, &w) in links.iter().zip(&weights) {
            let at = rigid * link.at;
            let corners = lattice.corners(link.at);
            // Shift rows in the merged frame; their information is a full 2x2, so add the
            // block J' I J directly.
            let mut jx = Vec::with_capacity(12);
            let mut jy = Vec::with_capacity(12);
            for (k, cw) in corners {
                let lever = at - rigid * lattice.point(k);
                jx.push((3 * k, cw));
                jx.push((3 * k + 2, -cw * lever.y));
                jy.push((3 * k + 1, cw));
                jy.push((3 * k + 2, cw * lever.x));
            }
            let i = link.info_xy * w;
            let rows = [(&jx, 0usize), (&jy, 1usize)];
            for (ra, a) in rows {
                for (rb, bb) in rows {
                    let iab = i[(a, bb)];
                    for &(p, vp) in ra.iter() {
                        for &(q, vq) in rb.iter() {
                            h[(p, q)] += vp * iab * vq;
                        }
                    }
                }
                let z = i[(a, 0)] * link.shift.x + i[(a, 1)] * link.shift.y;
                for &(p, vp) in ra.iter() {
                    b[p] += vp * z;
                }
            }
            let turn: Vec<(usize, f64)> = corners.iter().map(|&(k, cw)| (3 * k + 2, cw)).collect();
            add_row(&mut h, &mut b, &turn, link.turn, link.info_theta * w);
        }
        x = h.cholesky()?.solve(&b);
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        // Huber: a link whose residual is beyond `HUBER` sigmas pulls with constant force.
        for (w, link) in weights.iter_mut().zip(links) {
            let r = strain(lattice, rigid, &x, link);
            *w = if r > HUBER { HUBER / r } else { 1.0 };
        }
    }
    Some(x)
}

/// Adds one scalar factor `Σ v·x[i] = z` with information `info` to the normal equations.
fn add_row(h: &mut DMatrix<f64>, b: &mut DVector<f64>, row: &[(usize, f64)], z: f64, info: f64) {
    for &(p, vp) in row {
        for &(q, vq) in row {
            h[(p, q)] += vp * info * vq;
        }
        b[p] += vp * info * z;
    }
}

/// Whether every pair of neighbouring nodes that the links reach bends within the drift
/// bounds (a cell of slack). Nodes no link reaches only carry the map's edges, beyond its
/// walls, by extrapolation; their bend says nothing of the map's.
fn within_drift(
    lattice: &Lattice,
    rigid: &Se2,
    x: &DVector<f64>,
    links: &[&PieceLink],
    options: &BendOptions,
    res: f64,
) -> bool {
    let mut reached = vec![false; lattice.len()];
    for link in links {
        for (k, w) in lattice.corners(link.at) {
            if w > 0.0 {
                reached[k] = true;
            }
        }
    }
    lattice.edges().into_iter().all(|(k, l)| {
        if !(reached[k] && reached[l]) {
            return true;
        }
        let lever = rigid * lattice.point(l) - rigid * lattice.point(k);
        let dist = lever.norm();
        let (tk, tl) = (x[3 * k + 2], x[3 * l + 2]);
        let mean = 0.5 * (tk + tl);
        let rel = Vector2::new(x[3 * l] - x[3 * k], x[3 * l + 1] - x[3 * k + 1])
            - mean * Vector2::new(-lever.y, lever.x);
        // A piece reaches about a spacing from the path its robot mapped it from, so a
        // heading drift within bounds stretches it by up to that lever arm's share.
        let stretch = options.max_bend_xy + options.max_bend_theta_per_m * lattice.spacing;
        (tl - tk).abs() <= options.max_bend_theta_per_m * dist + 1e-9
            && rel.norm() <= stretch * dist + res
    })
}

/// Passes of fitting pieces and solving (see `bend_map`).
const PASSES: usize = 3;
/// Reweighting rounds of the solve.
const IRLS_ROUNDS: usize = 5;
/// Huber threshold, in sigmas of a link's residual.
const HUBER: f64 = 3.0;

/// Bends every placed map of `estimate` but map 0 (see the module docs), each from where it
/// was bent `before` (by map index; missing or `None`: from its rigid placement): the warp of
/// each map, `None` for maps not placed. Map 0's is the identity.
pub fn bend_estimate(
    maps: &[&PreparedMap],
    estimate: &Estimate,
    before: &[Option<BentBefore<'_>>],
    options: &BendOptions,
    align_options: &AlignOptions,
    threads: usize,
) -> Vec<Option<Bend>> {
    let n = maps.len().min(estimate.placements.len());
    let placed: Vec<Option<Se2>> = estimate
        .placements
        .iter()
        .map(|p| p.map0_from_map)
        .collect();
    let mut out: Vec<Option<Bend>> = vec![None; n];
    if n == 0 {
        return out;
    }
    let neighbours = |j: usize| -> Vec<usize> {
        estimate
            .pairs
            .iter()
            .filter(|p| p.usable())
            .filter_map(|p| {
                if p.i == j {
                    Some(p.j)
                } else if p.j == j {
                    Some(p.i)
                } else {
                    None
                }
            })
            .filter(|&k| k < n && placed[k].is_some())
            .collect()
    };
    // Each placed map's known box in the merged frame, widened by what bending can move it:
    // a map is bent against every placed map whose box meets its own, linked or not (see the
    // module docs).
    let reach = PASSES as f64 * options.window_m;
    let boxes: Vec<Option<(Point2<f64>, Point2<f64>)>> = (0..n)
        .map(|k| {
            let t = placed[k]?;
            let g = maps[k].grid().geometry();
            let known = maps[k].grid().known_bounds()?;
            let (lo, hi) = known.bounds_m(g.res_m_per_cell(), &(t * g.map_from_grid()));
            let margin = Vector2::new(reach, reach);
            Some((lo - margin, hi + margin))
        })
        .collect();
    let meet = |j: usize, k: usize| match (boxes[j], boxes[k]) {
        (Some((lo_j, hi_j)), Some((lo_k, hi_k))) => {
            lo_j.x <= hi_k.x && lo_k.x <= hi_j.x && lo_j.y <= hi_k.y && lo_k.y <= hi_j.y
        }
        _ => false,
    };
    let mut done = vec![false; n];
    let rigid_warps: Vec<Option<Warp>> = placed.iter().map(|p| p.map(Warp::rigid)).collect();
    let mut warps: Vec<Option<Warp>> = vec![None; n];
    if let Some(t) = placed[0] {
        warps[0] = Some(Warp::rigid(t));
        done[0] = true;
    }
    // Breadth first from map 0 over the verified links, lowest index first at each step.
    let mut frontier = vec![0usize];
    while !frontier.is_empty() {
        let mut next = Vec::new();
        for &i in &frontier {
            let mut reached = neighbours(i);
            reached.sort_unstable();
            for j in reached {
                if done[j] || next.contains(&j) {
                    continue;
                }
                next.push(j);
            }
        }
        next.sort_unstable();
        for &j in &next {
            let Some(rigid) = placed[j] else { continue };
            // Every placed map it may overlap: bent if bent already, else as placed.
            let partners: Vec<Partner<'_>> = (0..n)
                .filter(|&k| k != j && meet(j, k))
                .filter_map(|k| {
                    warps[k]
                        .as_ref()
                        .or(rigid_warps[k].as_ref())
                        .map(|w| Partner {
                            map: maps[k],
                            warp: w,
                        })
                })
                .collect();
            let before = before.get(j).copied().flatten();
            let bend = before
                .and_then(|b| kept(b.bend, maps[j], &rigid, &partners))
                .or_else(|| {
                    before
                        .filter(|b| b.may_wait)
                        .and_then(|b| waiting(b.bend, &rigid, partners.len()))
                })
                .unwrap_or_else(|| {
                    bend_map(
                        maps[j],
                        &rigid,
                        before,
                        &partners,
                        options,
                        align_options,
                        threads,
                    )
                });
            tracing::debug!(
                map = j,
                nodes = bend.nodes,
                links = bend.links,
                refused = bend.refused,
                rigid = ?bend.rigid,
                bent = ?bend.bent,
                shift_m = format_args!("{:.3}", bend.shift_m),
                turn_deg = format_args!("{:.2}", bend.turn_rad.to_degrees()),
                left_rigid = ?bend.left_rigid,
                origin = ?bend.origin,
                "map bent"
            );
            warps[j] = Some(bend.warp.clone());
            out[j] = Some(bend);
        }
        for &j in &next {
            done[j] = true;
        }
        frontier = next;
    }
    out
}

#[cfg(test)]
mod tests;
