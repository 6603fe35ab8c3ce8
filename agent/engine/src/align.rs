//! Pairwise alignment: stages 3 to 6 for one pair of prepared maps.
//!
//! Candidates come from three places: an exhaustive coarse correlative search (which cannot miss
//! a good overlap), ORB matches under rigid RANSAC, and a prior (the previous round's estimate or
//! a peer's link). Each candidate is refined at full resolution (a local exhaustive search, then
//! sub-cell hill climbing on the interpolated score field), verified on walls in both directions,
//! and ranked. The winner is accepted only if it agrees well, covers enough wall, and clearly
//! beats the best hypothesis that is not a small perturbation of it: in buildings whose corridors
//! look alike, rejecting is right and guessing is wrong.

use crate::bend::{BendOptions, Partner};
use crate::correlative::{self, Hit, Layer, ScoreField, SearchOptions};
use crate::features::{self, FeatureError, FeatureOptions, FeatureSet};
use crate::fields::{FieldOptions, Fields};
use crate::geometry::{Se2, floor_i32, wrap_angle};
use crate::grid::OccupancyGrid;
use crate::matching::{self, MatchOptions};
use crate::orientation::{self, OrientationHistogram, OrientationOptions};
use crate::parallel;
use crate::ransac::{self, RansacOptions};
use crate::verify::{self, Agreement, VerifyOptions};
use crate::warp::Warp;
use nalgebra::{Isometry2, Point2, Vector2};
use std::sync::OnceLock;

/// Every alignment parameter, with defaults that hold for every building.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlignOptions {
    /// ORB extraction.
    pub features: FeatureOptions,
    /// Descriptor matching.
    pub matching: MatchOptions,
    /// Rigid RANSAC (tolerance in cells).
    pub ransac: RansacOptions,
    /// Score field shape at full resolution (refinement).
    pub field: FieldOptions,
    /// Score field shape of the coarse search: conflicts weigh more there, because the search
    /// maximises a sum and would otherwise favour wall-dense wrong placements over small true
    /// overlaps.
    pub coarse_field: FieldOptions,
    /// Coarse branch-and-bound search (in coarse cells).
    pub search: SearchOptions,
    /// Wall verification.
    pub verify: VerifyOptions,
    /// Rotations proposed from wall directions.
    pub orientation: OrientationOptions,
    /// Cell size of the coarse search, metres.
    pub coarse_cell_m: f64,
    /// Source walls used by the coarse search at most.
    pub coarse_max_points: usize,
    /// Source walls used by refinement at most.
    pub fine_max_points: usize,
    /// Least acceptance index (wall agreement) for a merge.
    pub min_acceptance: f64,
    /// Least lower bound on the acceptance index at `acceptance_z` standard deviations (see
    /// [`Agreement::acceptance_bound`]): small fits must agree better than large ones.
    pub min_acceptance_bound: f64,
    /// Standard deviations for that bound.
    pub acceptance_z: f64,
    /// Least length of agreeing wall for a merge (metres, both directions summed).
    pub min_agree_m: f64,
    /// Least agreeing wall across the least constrained direction (metres, both directions
    /// summed; see [`Agreement::cross_agree`]): maps that agree only along parallel walls, a
    /// hallway seen from inside, fit anywhere along them.
    pub min_cross_agree_m: f64,
    /// Least area both maps know where one is placed on the other, m². A fit of two maps that
    /// are each a few scans wide is a local pattern that a large building repeats.
    pub min_overlap_m2: f64,
    /// A winner whose agreeing walls constrain one direction much less than the other
    /// (`cross_agree` below this share of `agree`: a hallway, not a room) is slid along that
    /// direction and tried again at each step as a rival: a hallway piece that fits as well a
    /// few metres along is ambiguous, and the search, keeping few hits, may not have seen it.
    pub slide_below_ratio: f64,
    /// Step of that slide, metres; it starts one step beyond `perturbation_m`.
    pub slide_step_m: f64,
    /// How far the slide goes each way at most, metres; within that, as far as the two maps'
    /// walls still overlap along the weak direction (a corridor repeats its doors all along).
    pub slide_max_m: f64,
    /// Of the slides, only those whose integer score reaches this share of the winner's are
    /// verified...
    pub slide_screen_share: f64,
    /// ...and at most this many, the best first (see `Refiner::slides`).
    pub slide_checks: usize,
    /// Every winner, weak direction or not, is slid this far beyond `perturbation_m` along
    /// its least constrained direction: a corridor with windows or pillars every metre or so
    /// fits as well one period along, and the search, whose hits are a coarse cell apart and
    /// few, need not have seen that rival (on the fhw log two maps agreed at 0.998 on 540
    /// walls 1.14 m from where they lie, and at 0.988 where they lie).
    pub near_slide_m: f64,
    /// Least overlap of known cells, as a share of the smaller map, for a merge. Correct
    /// placements of maps that must merge overlap by 0.15 or more; wrong placements that happen
    /// to line up a few walls overlap by almost nothing.
    pub min_overlap_share: f64,
    /// The best distinct runner-up may reach at most this share of the winner's rank.
    pub max_runner_up_ratio: f64,
    /// Hypotheses closer than this to the winner are perturbations of it, not rivals (metres).
    pub perturbation_m: f64,
    /// Angular perturbation radius, radians.
    pub perturbation_rad: f64,
    /// A relation re-verified from a prior that fails with fewer conflicting walls than this
    /// (checked walls) puts the maps apart: nothing there contradicts it. With more, the maps
    /// overlap there and disagree, whatever share of them overlaps.
    pub apart_max_conflicts: usize,
    /// A relation that fails with more conflicts than `apart_max_conflicts` and an acceptance
    /// below this is contradicted: the maps overlap there and their walls disagree.
    pub contradiction_acceptance: f64,
    /// A contradicted relation that a chain of links implies drops a link of the chain (the
    /// least confident whose drop resolves it) only if that link has fewer agreeing walls than this many per conflicting wall of the
    /// contradiction. On real logs, true relations of maps that barely overlap show tens of
    /// conflicting walls (people, doors, furniture moved between two passes), against
    /// thousands of agreeing walls in the links that imply them; a link that passed on thin
    /// margins has a few hundred.
    pub contradiction_weight: f64,
    /// Rivals a search found that are kept with the alignment (for re-verifications on grown
    /// maps to check them again without a search): those ranking at least this share of the
    /// winner...
    pub keep_rival_ratio: f64,
    /// ...and at most this many of them.
    pub keep_rivals: usize,
    /// Maps that bend: a candidate that fails only on acceptance (its shape checks pass and
    /// it agrees at least `elastic_min_acceptance`) is bent piece by piece onto the other map
    /// with these options (`crate::bend`), and is plausible if, bent within drift, it passes
    /// the acceptance thresholds. Its strongest rivals are then bent too before the margin is
    /// taken, so a symmetric floor stays ambiguous. `None` (the default): the rigid verdict
    /// alone.
    pub elastic: Option<BendOptions>,
    /// See `elastic`.
    pub elastic_min_acceptance: f64,
}

impl Default for AlignOptions {
    fn default() -> Self {
        Self {
            features: FeatureOptions::default(),
            matching: MatchOptions::default(),
            ransac: RansacOptions::default(),
            field: FieldOptions::default(),
            coarse_field: FieldOptions {
                free_penalty: -200,
                wall_penalty: -150,
                ..FieldOptions::default()
            },
            search: SearchOptions::default(),
            verify: VerifyOptions::default(),
            orientation: OrientationOptions::default(),
            coarse_cell_m: 0.2,
            coarse_max_points: 400,
            fine_max_points: 800,
            min_acceptance: 0.85,
            min_acceptance_bound: 0.82,
            acceptance_z: 2.0,
            min_agree_m: 4.0,
            min_cross_agree_m: 0.4,
            min_overlap_share: 0.08,
            min_overlap_m2: 12.0,
            slide_below_ratio: 0.2,
            slide_step_m: 0.25,
            slide_max_m: 15.0,
            near_slide_m: 1.25,
            slide_screen_share: 0.5,
            slide_checks: 6,
            max_runner_up_ratio: 0.8,
            perturbation_m: 1.0,
            perturbation_rad: 0.12,
            apart_max_conflicts: 12,
            contradiction_acceptance: 0.7,
            contradiction_weight: 5.0,
            keep_rival_ratio: 0.4,
            keep_rivals: 4,
            elastic: None,
            elastic_min_acceptance: 0.5,
        }
    }
}

/// Alignment failed for a reason other than the maps not matching.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AlignError {
    /// OpenCV failed.
    #[error(transparent)]
    Features(#[from] FeatureError),
    /// The two maps are not at one resolution (resample first).
    #[error("maps at {0} and {1} m/cell: resample to one resolution first")]
    ResolutionMismatch(f64, f64),
}

/// One grid made ready for alignment; keep one per grid revision and reuse it.
///
/// The fine fields are built at once: every alignment needs them, and building them checks
/// that OpenCV takes the grid. What only a search uses (the coarse fields, ORB features and
/// wall directions) is built on first use, once, by whichever thread needs it first while
/// others wait: a pair whose last placement still holds is only re-verified on the fine
/// fields, and in a live swarm most pairs are such pairs, so most revisions never need the
/// rest. A part that fails to build is logged once and left out of every search on this
/// revision (the search goes on with the candidates the other parts give).
#[derive(Clone, Debug)]
pub struct PreparedMap {
    grid: OccupancyGrid,
    fine: Fields,
    coarse_factor: u32,
    coarse_field: FieldOptions,
    feature_options: FeatureOptions,
    coarse: OnceLock<Option<Fields>>,
    features: OnceLock<Option<FeatureSet>>,
    directions: OnceLock<Option<OrientationHistogram>>,
    digest: OnceLock<u64>,
}

impl PreparedMap {
    /// Builds the fine fields of a grid; the rest comes when a search needs it.
    pub fn new(grid: OccupancyGrid, options: &AlignOptions) -> Result<Self, AlignError> {
        let res = grid.geometry().res_m_per_cell();
        let coarse_factor = (options.coarse_cell_m / res).round().clamp(1.0, 64.0) as u32;
        let clock = std::time::Instant::now();
        let fine = Fields::new(&grid, &options.field)?;
        tracing::trace!(
            ms = clock.elapsed().as_secs_f64() * 1e3,
            "prepare timing: fine fields"
        );
        Ok(Self {
            grid,
            fine,
            coarse_factor,
            coarse_field: options.coarse_field,
            feature_options: options.features,
            coarse: OnceLock::new(),
            features: OnceLock::new(),
            directions: OnceLock::new(),
            digest: OnceLock::new(),
        })
    }

    /// Like [`new`](Self::new) for a grid whose ORB features were computed elsewhere (a peer
    /// publishes its own, for the same grid revision), saving the extraction. Features only
    /// propose candidates; every verdict is still measured on the grid.
    pub fn with_features(
        grid: OccupancyGrid,
        features: FeatureSet,
        options: &AlignOptions,
    ) -> Result<Self, AlignError> {
        let map = Self::new(grid, options)?;
        // A fresh cell: the set cannot fail.
        let _ = map.features.set(Some(features));
        Ok(map)
    }

    /// The grid it was made from.
    pub fn grid(&self) -> &OccupancyGrid {
        &self.grid
    }

    /// Its fields at full resolution.
    pub fn fine(&self) -> &Fields {
        &self.fine
    }

    /// Its ORB features, extracted now if nothing asked for them before; `None` when the
    /// extraction failed (logged).
    pub fn features(&self) -> Option<&FeatureSet> {
        part(&self.features, "ORB features", || {
            features::extract(&self.grid, &self.feature_options)
        })
    }

    /// Its ORB features if they are at hand (given, or extracted for a search), without
    /// extracting them.
    pub fn features_at_hand(&self) -> Option<&FeatureSet> {
        self.features.get().and_then(Option::as_ref)
    }

    /// Its coarse fields, for the exhaustive search.
    fn coarse(&self) -> Option<&Fields> {
        part(&self.coarse, "coarse fields", || {
            Fields::coarsen(&self.grid, self.coarse_factor, &self.coarse_field)
        })
    }

    /// Its wall directions, for the search's rotation windows.
    fn directions(&self) -> Option<&OrientationHistogram> {
        part(&self.directions, "wall directions", || {
            OrientationHistogram::new(&self.grid)
        })
    }

    /// Builds now what a search would build on first use: for a caller that will search
    /// every pair and has a thread per map to spare.
    pub fn build_search_parts(&self) {
        let _ = (self.coarse(), self.features(), self.directions());
    }

    /// Number of wall cells.
    pub fn wall_cells(&self) -> usize {
        self.fine.walls.len()
    }

    /// A digest of the grid (its geometry and every cell), computed on first use: how a
    /// caller that keeps results across rounds tells the same grid from another without
    /// keeping the old one (see [`crate::bend`]).
    pub fn digest(&self) -> u64 {
        *self.digest.get_or_init(|| {
            use std::hash::{Hash, Hasher};
            let mut h = std::hash::DefaultHasher::new();
            let g = self.grid.geometry();
            (g.width(), g.height(), g.res_m_per_cell().to_bits()).hash(&mut h);
            let origin = g.map_from_grid();
            for v in [
                origin.translation.x,
                origin.translation.y,
                origin.rotation.angle(),
            ] {
                v.to_bits().hash(&mut h);
            }
            self.grid.cells().hash(&mut h);
            h.finish()
        })
    }
}

/// The part in `cell`, built by `build` on first use; a failure is logged once and kept.
fn part<'a, T>(
    cell: &'a OnceLock<Option<T>>,
    what: &str,
    build: impl FnOnce() -> Result<T, FeatureError>,
) -> Option<&'a T> {
    cell.get_or_init(|| {
        let clock = std::time::Instant::now();
        let built = build();
        tracing::trace!(
            part = what,
            ms = clock.elapsed().as_secs_f64() * 1e3,
            "prepare timing"
        );
        built
            .map_err(|e| {
                tracing::warn!(part = what, error = %e, "left out of this map's searches");
            })
            .ok()
    })
    .as_ref()
}

/// Why a pair was not merged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rejection {
    /// No hypothesis at all (a map without walls, say).
    NoCandidate,
    /// The best hypothesis disagrees with too many walls.
    LowAcceptance,
    /// The best hypothesis explains too little wall to be sure.
    SmallOverlap,
    /// The agreeing walls all run one way: the placement along them is a guess.
    Degenerate,
    /// Another, different hypothesis is nearly as good: ambiguous.
    Ambiguous,
    /// A prior holds on its own, but nothing was there to judge it against: no search ran
    /// ([`Rivals::NotNow`]) and no rivals were known. Not a merge until it is judged.
    Unjudged,
}

/// The result of aligning map B to map A.
#[derive(Clone, Debug, PartialEq)]
pub struct PairAlignment {
    /// `Ok(())` when accepted.
    pub verdict: Result<(), Rejection>,
    /// Best hypothesis, taking B's map-frame points into A's map frame.
    pub a_map_from_b_map: Option<Se2>,
    /// Its wall agreement.
    pub agreement: Agreement,
    /// Best distinct runner-up's rank over the winner's (0 when none).
    pub runner_up_ratio: f64,
    /// In [0, 1]: acceptance times the margin over the runner-up.
    pub confidence: f64,
    /// Keypoints of A and B; `(0, 0)` when the pair was only re-verified (no search, so no
    /// features looked at).
    pub keypoints: (usize, usize),
    /// One-to-one ratio-tested matches.
    pub matches: usize,
    /// Inliers of the best RANSAC fit.
    pub orb_inliers: usize,
    /// Candidates refined and verified.
    pub candidates: usize,
    /// The distinct rivals worth checking again (`a_map_from_b_map`, best first): what a
    /// search found besides the winner, or the rivals a re-verification was given. A caller
    /// that keeps them can re-verify the winner on grown maps with the full verdict and no
    /// search.
    pub rivals: Vec<Se2>,
    /// A prior was re-verified and the maps overlap there and disagree (see
    /// [`AlignOptions::contradiction_acceptance`]): evidence against that relation, whatever
    /// the search found after.
    pub contradicted: bool,
    /// A search ran (ORB and the coarse search): `rivals` are then the search's.
    pub searched: bool,
}

impl PairAlignment {
    /// True when the pair should be merged.
    pub fn accepted(&self) -> bool {
        self.verdict.is_ok()
    }

    /// The pair judged at one relation, `a_map_from_b_map`, without a search: no keypoints,
    /// matches or rivals, and one candidate.
    pub(crate) fn at_relation(
        verdict: Result<(), Rejection>,
        a_map_from_b_map: Se2,
        agreement: Agreement,
        contradicted: bool,
    ) -> Self {
        Self {
            verdict,
            a_map_from_b_map: Some(a_map_from_b_map),
            agreement,
            runner_up_ratio: 0.0,
            confidence: 0.0,
            keypoints: (0, 0),
            matches: 0,
            orb_inliers: 0,
            candidates: 1,
            rivals: Vec::new(),
            contradicted,
            searched: false,
        }
    }
}

/// What the walls say of one given relation between two maps, re-verified near it without a
/// search.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RelationCheck {
    /// It passes every check a placement must pass on its own.
    Agrees,
    /// The maps barely overlap there (few conflicting walls): nothing to say.
    Apart,
    /// The maps overlap there and disagree.
    Contradicted,
    /// Neither: some agreement, some conflict, not enough to decide.
    Unclear,
}

impl RelationCheck {
    fn of(agr: &Agreement, res: f64, options: &AlignOptions) -> Self {
        if absolute_verdict(agr, res, options).is_ok() {
            Self::Agrees
        } else if agr.conflict < options.apart_max_conflicts {
            Self::Apart
        } else if agr.acceptance() < options.contradiction_acceptance {
            Self::Contradicted
        } else {
            Self::Unclear
        }
    }
}

/// Cells of B into cells of A, from the metric `a_map_from_b_map`.
pub(crate) fn cells_from_map(
    a: &OccupancyGrid,
    b: &OccupancyGrid,
    a_map_from_b_map: &Se2,
    res: f64,
) -> Se2 {
    let m =
        a.geometry().map_from_grid().inverse() * a_map_from_b_map * b.geometry().map_from_grid();
    Isometry2::new(m.translation.vector / res, m.rotation.angle())
}

pub(crate) fn map_from_cells(
    a: &OccupancyGrid,
    b: &OccupancyGrid,
    a_from_b_cells: &Se2,
    res: f64,
) -> Se2 {
    let m = Isometry2::new(
        a_from_b_cells.translation.vector * res,
        a_from_b_cells.rotation.angle(),
    );
    a.geometry().map_from_grid() * m * b.geometry().map_from_grid().inverse()
}

fn subsample<T: Copy>(points: &[T], max: usize) -> Vec<T> {
    let stride = points.len().div_ceil(max.max(1)).max(1);
    points.iter().step_by(stride).copied().collect()
}

/// Candidates a verdict tries to bend at most (see [`AlignOptions::elastic`]).
const ELASTIC_TRIES: usize = 3;

/// Fewest facing points a refinement runs on; with fewer, all points are used.
const MIN_FACING: usize = 20;

/// The wall points of B (with their free sides) that, under `t`, face cells A knows: the ones
/// that can be A's walls seen from the same side. A partition mapped from both its rooms is
/// two surfaces a wall's thickness apart, and on the blurred field each pulls the other's
/// map by that thickness; refining on facing points only keeps the pull of the right ones.
pub(crate) fn facing(
    a: &Fields,
    points: &[Point2<f64>],
    sides: &[Vector2<f64>],
    t: &Se2,
) -> Vec<Point2<f64>> {
    let kept: Vec<Point2<f64>> = points
        .iter()
        .zip(sides)
        .filter(|(p, s)| a.faces(t * *p, t.rotation * *s))
        .map(|(p, _)| *p)
        .collect();
    if kept.len() < MIN_FACING.min(points.len()) {
        points.to_vec()
    } else {
        kept
    }
}

fn hit_to_se2(h: &Hit, scale: f64) -> Se2 {
    Isometry2::new(Vector2::new(h.x * scale, h.y * scale), h.theta)
}

/// Every point's cell under `t`.
fn cells_under(points: &[Point2<f64>], t: &Se2, out: &mut Vec<(i32, i32)>) {
    out.clear();
    out.extend(points.iter().map(|p| {
        let q = t * p;
        (floor_i32(q.x), floor_i32(q.y))
    }));
}

fn smooth_score(field: &ScoreField, points: &[Point2<f64>], t: &Se2) -> f64 {
    points.iter().map(|p| field.interpolate(t * p)).sum()
}

/// Local refinement: exhaustive over a small window, then sub-cell hill climbing.
pub(crate) fn refine(
    field: &ScoreField,
    points: &[Point2<f64>],
    start: &Se2,
    window_cells: i32,
    angle_steps: i32,
    angle_step: f64,
) -> Se2 {
    let best = best_in_window(field, points, start, window_cells, angle_steps, angle_step);
    climb(field, points, &best, angle_step)
}

/// `t` perturbed about where `pivot` lands: turned by `dth` there and shifted by `(dx, dy)`
/// cells, so that rotation and translation steps are independent.
fn around(t: &Se2, pivot: Point2<f64>, dth: f64, dx: f64, dy: f64) -> Se2 {
    let landed = t * pivot;
    let rot = Isometry2::rotation(dth);
    Isometry2::translation(landed.x + dx, landed.y + dy)
        * rot
        * Isometry2::translation(-landed.x, -landed.y)
        * t
}

/// The points' centroid, which [`around`] turns about.
fn pivot_of(points: &[Point2<f64>]) -> Point2<f64> {
    Point2::from(points.iter().map(|p| p.coords).sum::<Vector2<f64>>() / points.len().max(1) as f64)
}

/// The best whole-cell shift up to `window_cells` each way of `start`, turned by each of
/// `-angle_steps..=angle_steps` steps of `angle_step`: the first best in angle order, then
/// row-major by shift.
pub(crate) fn best_in_window(
    field: &ScoreField,
    points: &[Point2<f64>],
    start: &Se2,
    window_cells: i32,
    angle_steps: i32,
    angle_step: f64,
) -> Se2 {
    let pivot = pivot_of(points);
    let mut best = *start;
    let mut best_score = i64::MIN;
    // A shift by whole cells moves every point's cell by the same whole cells: one transform
    // of the points per angle, then integer lookups for the window.
    let mut cells = Vec::with_capacity(points.len());
    let mut sums = Vec::new();
    let w = window_cells.max(0);
    let side = 2 * w + 1;
    for a in -angle_steps..=angle_steps {
        let turned = around(start, pivot, f64::from(a) * angle_step, 0.0, 0.0);
        cells_under(points, &turned, &mut cells);
        // Every shift's score, row-major by (dy, dx): the first best in that order wins.
        field.shifted_sums(&cells, w, &mut sums);
        for (k, &s) in sums.iter().enumerate() {
            if s > best_score {
                best_score = s;
                let k = k as i32;
                let (dx, dy) = (k % side - w, k / side - w);
                best = Isometry2::translation(f64::from(dx), f64::from(dy)) * turned;
            }
        }
    }
    best
}

/// Sub-cell hill climbing from `start` on the interpolated field: shifts from half a cell and
/// turns from half of `angle_step`, halved four times.
fn climb(field: &ScoreField, points: &[Point2<f64>], start: &Se2, angle_step: f64) -> Se2 {
    let pivot = pivot_of(points);
    let mut best = *start;
    let mut current = smooth_score(field, points, &best);
    let (mut step, mut astep) = (0.5, angle_step * 0.5);
    for _ in 0..4 {
        let moves = [
            (astep, 0.0, 0.0),
            (-astep, 0.0, 0.0),
            (0.0, step, 0.0),
            (0.0, -step, 0.0),
            (0.0, 0.0, step),
            (0.0, 0.0, -step),
        ];
        // The moves in turn, round and round, until all six in a row failed from where the
        // climb stands: a move tried again from the same place scores the same and fails
        // again, so passes that end in a full pass without a gain accept exactly these moves.
        let (mut k, mut failed) = (0, 0);
        while failed < moves.len() {
            let (dth, dx, dy) = moves[k];
            let t = around(&best, pivot, dth, dx, dy);
            let s = smooth_score(field, points, &t);
            if s > current + 1e-9 {
                current = s;
                best = t;
                failed = 0;
            } else {
                failed += 1;
            }
            k = (k + 1) % moves.len();
        }
        step *= 0.5;
        astep *= 0.5;
    }
    best
}

fn is_perturbation(x: &Se2, y: &Se2, pivot: Point2<f64>, cells: f64, rad: f64) -> bool {
    let dth = wrap_angle(x.rotation.angle() - y.rotation.angle()).abs();
    let d = (x * pivot - y * pivot).norm();
    dth <= rad && d <= cells
}

/// A guess of `a_map_from_b_map` handed to [`align_pair`]. None of them is trusted: each
/// placement passes the same verdict as a searched one (see [`align_pair_knowing`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PairPrior {
    /// An estimate this pair already passed verification with (the previous round's, or a
    /// peer's link): it is refined and re-verified; if it holds, it is judged against the
    /// pair's known rivals (or a search's); if the maps are apart there (few conflicting
    /// walls), there is nothing to check and no search; otherwise the search runs.
    Previous(Se2),
    /// A guess of unknown quality (a user's known pose): one more candidate of the search.
    Guess(Se2),
    /// What other verified links already imply: handled like `Previous`.
    Implied(Se2),
}

/// Refinement and verification of candidates at full resolution.
struct Refiner<'a> {
    a: &'a PreparedMap,
    b: &'a PreparedMap,
    options: &'a AlignOptions,
    fine_points: Vec<Point2<f64>>,
    fine_sides: Vec<Vector2<f64>>,
    refine_points: Vec<Point2<f64>>,
    refine_sides: Vec<Vector2<f64>>,
    fine_step: f64,
    angle_steps: i32,
    window: i32,
}

impl<'a> Refiner<'a> {
    fn new(a: &'a PreparedMap, b: &'a PreparedMap, options: &'a AlignOptions) -> Self {
        let fine_points = subsample(&b.fine.walls, options.fine_max_points);
        let fine_sides = subsample(&b.fine.free_sides, options.fine_max_points);
        let radius = {
            let n = fine_points.len().max(1) as f64;
            let c = fine_points.iter().map(|p| p.coords).sum::<Vector2<f64>>() / n;
            fine_points
                .iter()
                .map(|p| (p.coords - c).norm())
                .fold(1.0f64, f64::max)
        };
        let factor = f64::from(a.coarse_factor);
        let fine_step = (1.0 / radius).clamp(1e-4, 0.05);
        let coarse_step = (1.0 / (radius / factor)).clamp(1e-3, 0.2);
        Self {
            a,
            b,
            options,
            refine_points: subsample(&fine_points, 300),
            refine_sides: subsample(&fine_sides, 300),
            fine_points,
            fine_sides,
            fine_step,
            // The coarse search is good to a coarse cell and a coarse angle step.
            angle_steps: ((coarse_step / fine_step).ceil() as i32).clamp(1, 12),
            window: a.coarse_factor as i32 + 1,
        }
    }

    /// Refines a candidate (cells of B into cells of A) from the coarse search or RANSAC,
    /// good to a coarse cell and a coarse angle step, and measures it.
    fn refine_and_verify(&self, c: &Se2) -> (Se2, Agreement, f64) {
        self.refine_within(c, self.window, self.angle_steps)
    }

    /// Like `refine_and_verify` for a placement that passed verification last round: the maps
    /// have moved since only by their robots' drift (millimetres to centimetres, a fraction of
    /// a degree), so a window of two fine cells and two fine angle steps each way, then the
    /// sub-cell climb, which may go further. A fifth of the window's work, and if it no longer
    /// verifies the search runs as for a new pair.
    fn reverify(&self, c: &Se2) -> (Se2, Agreement, f64) {
        self.refine_within(c, 2, self.angle_steps.min(2))
    }

    /// [`reverify`](Self::reverify) a given relation and say what the walls make of it.
    fn check(&self, c: &Se2, what: &'static str) -> ((Se2, Agreement, f64), RelationCheck) {
        let reverified = self.reverify(c);
        let agr = &reverified.1;
        let res = self.a.grid.geometry().res_m_per_cell();
        let check = RelationCheck::of(agr, res, self.options);
        tracing::debug!(
            what,
            ?check,
            agree = agr.agree,
            conflict = agr.conflict,
            overlap = format_args!("{:.3}", agr.overlap_share()),
            "relation checked"
        );
        (reverified, check)
    }

    /// Like `refine_and_verify` for a candidate already at the right angle and within a cell
    /// or two across (the winner slid along its weak direction): a much smaller window.
    fn touch_up_and_verify(&self, c: &Se2) -> (Se2, Agreement, f64) {
        self.refine_within(c, 3, 1)
    }

    /// Exhaustive within `window` cells and `angle_steps` fine steps on a subsample, a finer
    /// pass on more walls, then the verdict's measures.
    fn refine_within(&self, c: &Se2, window: i32, angle_steps: i32) -> (Se2, Agreement, f64) {
        let field = &self.a.fine.score;
        let near = refine(
            field,
            &facing(&self.a.fine, &self.refine_points, &self.refine_sides, c),
            c,
            window,
            angle_steps,
            self.fine_step,
        );
        let points = facing(&self.a.fine, &self.fine_points, &self.fine_sides, &near);
        let t = refine(field, &points, &near, 1, 1, self.fine_step * 0.5);
        let agr = verify::agreement(&self.a.fine, &self.b.fine, &t, &self.options.verify);
        let rank = agr.rank(&self.options.verify);
        (t, agr, rank)
    }
}

impl Refiner<'_> {
    /// Candidate `t` (cells of B into cells of A) with B bent onto A within drift (see
    /// [`AlignOptions::elastic`]): whether it then passes the acceptance thresholds, and its
    /// rank bent; `None` without elastic options, or for a candidate too far from plausible
    /// to try (its shape checks fail, or it agrees below `elastic_min_acceptance`).
    fn bent(&self, t: &Se2, agr: &Agreement) -> Option<(bool, f64)> {
        let (a, b, options) = (self.a, self.b, self.options);
        let bend = options.elastic.as_ref()?;
        let res = a.grid.geometry().res_m_per_cell();
        if agr.acceptance() < options.elastic_min_acceptance
            || shape_verdict(agr, res, options).is_err()
        {
            return None;
        }
        let reference = Warp::rigid(Se2::identity());
        let partner = Partner {
            map: a,
            warp: &reference,
        };
        let a_from_b = map_from_cells(&a.grid, &b.grid, t, res);
        let bent = crate::bend::bend_map(b, &a_from_b, None, &[partner], bend, options, 1);
        let (agree, conflict) = bent.bent;
        let holds = bent.left_rigid.is_none() && agrees_enough(agree, conflict, options);
        let rank = agree as f64 - options.verify.conflict_weight * conflict as f64;
        tracing::debug!(
            rigid = ?bent.rigid,
            bent = ?bent.bent,
            left_rigid = ?bent.left_rigid,
            holds,
            "candidate judged bent"
        );
        Some((holds, rank))
    }
}

/// The checks a placement must pass on its own, whatever its rivals.
fn absolute_verdict(agr: &Agreement, res: f64, options: &AlignOptions) -> Result<(), Rejection> {
    if !agrees_enough(agr.agree, agr.conflict, options) {
        Err(Rejection::LowAcceptance)
    } else {
        shape_verdict(agr, res, options)
    }
}

/// Whether `agree` agreeing and `conflict` conflicting walls pass the acceptance thresholds.
fn agrees_enough(agree: usize, conflict: usize, options: &AlignOptions) -> bool {
    let tally = Agreement {
        agree,
        conflict,
        ..Agreement::default()
    };
    tally.acceptance() >= options.min_acceptance
        && tally.acceptance_bound(options.acceptance_z) >= options.min_acceptance_bound
}

/// The checks of [`absolute_verdict`] beyond acceptance: enough overlap, wall across.
fn shape_verdict(agr: &Agreement, res: f64, options: &AlignOptions) -> Result<(), Rejection> {
    if (agr.agree as f64) * res < options.min_agree_m
        || agr.overlap_share() < options.min_overlap_share
        || agr.overlap_cells * res * res < options.min_overlap_m2
    {
        Err(Rejection::SmallOverlap)
    } else if agr.cross_agree * res < options.min_cross_agree_m {
        Err(Rejection::Degenerate)
    } else {
        Ok(())
    }
}

impl PairPrior {
    fn inverse(&self) -> Self {
        match self {
            PairPrior::Previous(t) => PairPrior::Previous(t.inverse()),
            PairPrior::Guess(t) => PairPrior::Guess(t.inverse()),
            PairPrior::Implied(t) => PairPrior::Implied(t.inverse()),
        }
    }
}

impl PairAlignment {
    /// The same result seen from the other map: A to B instead of B to A.
    fn inverse(self) -> Self {
        let g = self.agreement;
        Self {
            a_map_from_b_map: self.a_map_from_b_map.map(|t| t.inverse()),
            agreement: Agreement {
                overlap_source: g.overlap_target,
                checked_source: g.checked_target,
                overlap_target: g.overlap_source,
                checked_target: g.checked_source,
                known_overlap_source: g.known_overlap_target,
                known_overlap_target: g.known_overlap_source,
                ..g
            },
            keypoints: (self.keypoints.1, self.keypoints.0),
            rivals: self.rivals.iter().map(Se2::inverse).collect(),
            ..self
        }
    }
}

/// What a prior that holds is judged against (see [`align_pair_knowing`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Rivals<'a> {
    /// The rivals a search of this pair on nearly these maps kept
    /// ([`PairAlignment::rivals`], `a_map_from_b_map`): re-verified in place of a search.
    Known(&'a [Se2]),
    /// A search's: it runs, with the prior as one more candidate.
    Search,
    /// None: the pair is not searched now (the caller searches it later, or others do and
    /// send its rivals). A prior that holds is reported [`Rejection::Unjudged`], one that
    /// does not is reported as it was checked, and nothing is searched.
    NotNow,
}

/// Aligns B to A, optionally starting from a prior (see [`PairPrior`]), with nothing known
/// of the pair's rivals: see [`align_pair_knowing`].
pub fn align_pair(
    a: &PreparedMap,
    b: &PreparedMap,
    prior: Option<&PairPrior>,
    options: &AlignOptions,
) -> Result<PairAlignment, AlignError> {
    align_pair_knowing(a, b, prior, Rivals::Search, options)
}

/// Aligns B to A, optionally starting from a prior (see [`PairPrior`]).
///
/// Every path gets one verdict: a placement that arrives by a prior passes the same checks
/// as a searched one, its rivals and the slide along a weak direction included. A prior only
/// makes it cheaper: known `rivals` are re-verified in place of a search; otherwise a prior
/// that still holds is checked against a search's rivals, or (for [`Rivals::NotNow`]) not
/// accepted at all.
///
/// The map with fewer walls is moved over the other, whichever way round the pair was given:
/// its smaller reach means fewer rotations to try and fewer points to score, and the verdict
/// is measured in both directions either way.
pub fn align_pair_knowing(
    a: &PreparedMap,
    b: &PreparedMap,
    prior: Option<&PairPrior>,
    rivals: Rivals<'_>,
    options: &AlignOptions,
) -> Result<PairAlignment, AlignError> {
    if b.fine.walls.len() > a.fine.walls.len() {
        let prior = prior.map(PairPrior::inverse);
        let inverted: Vec<Se2>;
        let rivals = match rivals {
            Rivals::Known(r) => {
                inverted = r.iter().map(Se2::inverse).collect();
                Rivals::Known(&inverted)
            }
            other => other,
        };
        return align_directed(b, a, prior.as_ref(), rivals, options).map(PairAlignment::inverse);
    }
    align_directed(a, b, prior, rivals, options)
}

/// What the walls say of `a_map_from_b_map`, re-verified near it (a small window, no
/// search): whether it holds, puts the maps apart, or is contradicted, and the agreement
/// that says so.
pub fn check_relation(
    a: &PreparedMap,
    b: &PreparedMap,
    a_map_from_b_map: &Se2,
    options: &AlignOptions,
) -> Result<(RelationCheck, Agreement), AlignError> {
    relation_walls(a, b, a_map_from_b_map, |a, b, cells| {
        let ((_, agr, _), check) = Refiner::new(a, b, options).check(cells, "relation");
        (check, agr)
    })
}

/// What the walls say of `a_map_from_b_map` exactly where it lies, with no re-fit: as
/// [`check_relation`], for a relation that must hold as it is (a global solve's, which the
/// composition draws), where a re-fit would find the link it strains.
pub fn measure_relation(
    a: &PreparedMap,
    b: &PreparedMap,
    a_map_from_b_map: &Se2,
    options: &AlignOptions,
) -> Result<(RelationCheck, Agreement), AlignError> {
    relation_walls(a, b, a_map_from_b_map, |a, b, cells| {
        let agr = verify::agreement(&a.fine, &b.fine, cells, &options.verify);
        let res = a.grid.geometry().res_m_per_cell();
        (RelationCheck::of(&agr, res, options), agr)
    })
}

/// `judge` of a relation, in cells, with the map with fewer walls moving as in a search;
/// maps without walls are apart.
fn relation_walls(
    a: &PreparedMap,
    b: &PreparedMap,
    a_map_from_b_map: &Se2,
    judge: impl FnOnce(&PreparedMap, &PreparedMap, &Se2) -> (RelationCheck, Agreement),
) -> Result<(RelationCheck, Agreement), AlignError> {
    let res = one_resolution(a, b)?;
    if a.fine.walls.is_empty() || b.fine.walls.is_empty() {
        return Ok((RelationCheck::Apart, Agreement::default()));
    }
    let (a, b, t) = if b.fine.walls.len() > a.fine.walls.len() {
        (b, a, a_map_from_b_map.inverse())
    } else {
        (a, b, *a_map_from_b_map)
    };
    Ok(judge(a, b, &cells_from_map(&a.grid, &b.grid, &t, res)))
}

/// The resolution both maps are at, or why they cannot be aligned as they are.
fn one_resolution(a: &PreparedMap, b: &PreparedMap) -> Result<f64, AlignError> {
    let res = a.grid.geometry().res_m_per_cell();
    let res_b = b.grid.geometry().res_m_per_cell();
    if (res - res_b).abs() > 1e-9 * res {
        return Err(AlignError::ResolutionMismatch(res, res_b));
    }
    Ok(res)
}

fn align_directed(
    a: &PreparedMap,
    b: &PreparedMap,
    prior: Option<&PairPrior>,
    rivals: Rivals<'_>,
    options: &AlignOptions,
) -> Result<PairAlignment, AlignError> {
    let res = one_resolution(a, b)?;
    let refiner = Refiner::new(a, b, options);
    let nothing = |keypoints, matches, orb_inliers, contradicted| PairAlignment {
        verdict: Err(Rejection::NoCandidate),
        a_map_from_b_map: None,
        agreement: Agreement::default(),
        runner_up_ratio: 0.0,
        confidence: 0.0,
        keypoints,
        matches,
        orb_inliers,
        candidates: 0,
        rivals: Vec::new(),
        contradicted,
        searched: false,
    };
    if b.fine.walls.is_empty() || a.fine.walls.is_empty() {
        return Ok(nothing((0, 0), 0, 0, false));
    }
    let to_cells = |t: &Se2| cells_from_map(&a.grid, &b.grid, t, res);

    // Re-verify last round's estimate: if it still holds, its known rivals are checked again
    // in place of a search; if the maps are apart there, there is nothing to search for.
    let mut contradicted = false;
    if let Some(PairPrior::Previous(p) | PairPrior::Implied(p)) = prior {
        let ((t, agr, rank), check) = refiner.check(&to_cells(p), "prior");
        // The prior as checked, for a result without a search.
        let checked = |verdict, contradicted| {
            let relation = map_from_cells(&a.grid, &b.grid, &t, res);
            PairAlignment::at_relation(verdict, relation, agr, contradicted)
        };
        match (check, rivals) {
            (RelationCheck::Agrees, Rivals::Known(rivals)) => {
                let mut verified = vec![(t, agr, rank)];
                verified.extend(rivals.iter().map(|r| refiner.reverify(&to_cells(r))));
                let counts = Counts {
                    keypoints: (0, 0),
                    matches: 0,
                    orb_inliers: 0,
                };
                // The known rivals include the slides the search tried.
                return Ok(refiner.judge(verified, counts, false, false));
            }
            (RelationCheck::Agrees, Rivals::NotNow) => {
                return Ok(checked(Err(Rejection::Unjudged), false));
            }
            (RelationCheck::Apart, _) => {
                return Ok(checked(absolute_verdict(&agr, res, options), false));
            }
            (RelationCheck::Contradicted, Rivals::NotNow) => {
                return Ok(checked(absolute_verdict(&agr, res, options), true));
            }
            (RelationCheck::Unclear, Rivals::NotNow) => {
                return Ok(checked(absolute_verdict(&agr, res, options), false));
            }
            (RelationCheck::Contradicted, _) => contradicted = true,
            (RelationCheck::Agrees | RelationCheck::Unclear, _) => {}
        }
    }
    if rivals == Rivals::NotNow {
        // Nothing to re-verify (no prior, or only a guess) and no search now.
        return Ok(nothing((0, 0), 0, 0, false));
    }
    let mut candidates: Vec<Se2> = Vec::new();
    if let Some(PairPrior::Previous(p) | PairPrior::Guess(p) | PairPrior::Implied(p)) = prior {
        candidates.push(to_cells(p));
    }

    // ORB matches under rigid RANSAC, in fine cells.
    let clock = std::time::Instant::now();
    let (features_a, features_b) = (a.features(), b.features());
    let keypoints = (
        features_a.map_or(0, FeatureSet::len),
        features_b.map_or(0, FeatureSet::len),
    );
    let (src, dst): (Vec<Point2<f64>>, Vec<Point2<f64>>) = match (features_a, features_b) {
        (Some(fa), Some(fb)) => {
            let keypoint =
                |k: &features::Keypoint| Point2::new(f64::from(k.x_cells), f64::from(k.y_cells));
            matching::match_features(fa, fb, &options.matching)
                .iter()
                .map(|m| (keypoint(&fb.keypoints[m.b]), keypoint(&fa.keypoints[m.a])))
                .unzip()
        }
        _ => (Vec::new(), Vec::new()),
    };
    let matches = src.len();
    let fits = ransac::ransac_rigid(&src, &dst, &options.ransac);
    let orb_inliers = fits.first().map_or(0, |f| f.inliers.len());
    candidates.extend(fits.iter().map(|f| f.target_from_source));
    let t_orb = clock.elapsed();

    // The exhaustive coarse search, in coarse cells, scaled to fine cells.
    // Without wall directions every rotation is searched, as for a map too plain to say.
    let windows = a
        .directions()
        .zip(b.directions())
        .and_then(|(da, db)| orientation::rotation_windows(da, db, &options.orientation));
    tracing::trace!(
        windows_deg = ?windows.as_ref().map(|ws| ws.iter().map(|w| w.0.to_degrees().round()).collect::<Vec<_>>()),
        "rotation windows (cells of B into cells of A)"
    );
    let hits = match (a.coarse(), b.coarse()) {
        (Some(coarse_a), Some(coarse_b)) => {
            let coarse_points = subsample(&coarse_b.walls, options.coarse_max_points);
            let coarse_free = coarse_b.search.as_ref().map_or_else(Vec::new, |s| {
                subsample(&s.free_interior, options.coarse_max_points / 2)
            });
            let mut layers = vec![Layer {
                field: &coarse_a.score,
                points: &coarse_points,
            }];
            if let Some(s) = &coarse_a.search {
                layers.push(Layer {
                    field: &s.wall_penalty,
                    points: &coarse_free,
                });
            }
            correlative::search(&layers, windows.as_deref(), &options.search)
        }
        _ => Vec::new(),
    };
    let t_search = clock.elapsed();
    let factor = f64::from(a.coarse_factor);
    candidates.extend(hits.iter().map(|h| hit_to_se2(h, factor)));
    if candidates.is_empty() {
        let mut none = nothing(keypoints, matches, orb_inliers, contradicted);
        none.searched = true;
        return Ok(none);
    }

    // Refine every candidate at full resolution and verify it.
    let verified: Vec<(Se2, Agreement, f64)> =
        parallel::map_chunked(&candidates, options.search.threads, "refine", |c, _| {
            refiner.refine_and_verify(c)
        });
    tracing::debug!(
        rotation_windows = windows.as_ref().map_or(0, Vec::len),
        orb_ms = t_orb.as_secs_f64() * 1e3,
        search_ms = (t_search - t_orb).as_secs_f64() * 1e3,
        refine_ms = (clock.elapsed() - t_search).as_secs_f64() * 1e3,
        "pair timing"
    );
    let counts = Counts {
        keypoints,
        matches,
        orb_inliers,
    };
    Ok(refiner.judge(verified, counts, contradicted, true))
}

/// What a search looked at, for the report.
struct Counts {
    keypoints: (usize, usize),
    matches: usize,
    orb_inliers: usize,
}

impl Refiner<'_> {
    /// The verdict over refined and verified hypotheses (cells of B into cells of A), the
    /// same whether they came from a search or from a prior and its known rivals: the best
    /// plausible one, polished, slid along its weak direction as far as the maps overlap,
    /// and with a clear margin over every distinct rival.
    fn judge(
        &self,
        mut verified: Vec<(Se2, Agreement, f64)>,
        counts: Counts,
        contradicted: bool,
        searched: bool,
    ) -> PairAlignment {
        let (a, b, options) = (self.a, self.b, self.options);
        let res = a.grid.geometry().res_m_per_cell();
        // Best rank first; the sort is stable, so ties keep candidate order (deterministic).
        verified.sort_by(|x, y| y.2.total_cmp(&x.2));
        // The winner is the best candidate that is a plausible placement on its own; a wrong
        // placement that lines up a few walls where the maps barely touch can outrank the true
        // one but fails the overlap check. If none is plausible, the best overall says why not.
        // Bending is tried on at most a few candidates, the best first: it costs a refinement
        // of every piece.
        let mut bent_tries = 0;
        let mut plausible = |t: &Se2, agr: &Agreement| {
            if absolute_verdict(agr, res, options).is_ok() {
                return Some(false);
            }
            if options.elastic.is_none()
                || bent_tries >= ELASTIC_TRIES
                || agr.acceptance() < options.elastic_min_acceptance
            {
                return None;
            }
            bent_tries += 1;
            self.bent(t, agr).filter(|(holds, _)| *holds).map(|_| true)
        };
        // `elastic`: the winner holds only once bent.
        let (winner, mut elastic) = verified
            .iter()
            .enumerate()
            .find_map(|(k, (t, agr, _))| plausible(t, agr).map(|bent| (k, bent)))
            .unwrap_or((0, false));
        let (mut best, mut agr, best_rank) = verified[winner];
        // Polish the winner against every wall it has (up to the verification budget):
        // sub-cell accuracy over the whole map, where a small overlap leaves the rotation
        // least pinned.
        let all_walls = facing(
            &a.fine,
            &subsample(&b.fine.walls, options.verify.max_points),
            &subsample(&b.fine.free_sides, options.verify.max_points),
            &best,
        );
        let polished = refine(&a.fine.score, &all_walls, &best, 0, 0, self.fine_step);
        let polished_agr = verify::agreement(&a.fine, &b.fine, &polished, &options.verify);
        if polished_agr.rank(&options.verify) >= agr.rank(&options.verify) {
            best = polished;
            agr = polished_agr;
        }
        // A polished winner that now holds rigid needs no bending; one that held bent is
        // judged bent again where it now is.
        // The winner's rank bent, to weigh its rivals bent too.
        let mut bent_rank = None;
        if elastic && absolute_verdict(&agr, res, options).is_err() {
            bent_rank = self.bent(&best, &agr).filter(|(h, _)| *h).map(|(_, r)| r);
        }
        elastic = bent_rank.is_some();
        let holds = absolute_verdict(&agr, res, options).is_ok() || elastic;
        let pivot = Point2::from(
            b.fine.walls.iter().map(|p| p.coords).sum::<Vector2<f64>>()
                / b.fine.walls.len().max(1) as f64,
        );
        let distinct = |t: &Se2| {
            !is_perturbation(
                t,
                &best,
                pivot,
                options.perturbation_m / res,
                options.perturbation_rad,
            )
        };
        // Rivals along the weak direction: the search keeps few hits and may have found only
        // one of a hallway's many equally good places, so the winner slid along it is tried
        // too, as far as the maps' walls still overlap that way for a hallway, and a little
        // beyond a perturbation for any winner.
        let anisotropic = agr.cross_agree < options.slide_below_ratio * agr.agree as f64;
        // A search slides its winner; a re-verification with known rivals checks the slides
        // that search kept among them, until the maps grow enough for a new search.
        if searched && holds && options.slide_step_m > 0.0 {
            let (sin, cos) = agr.weak_axis.sin_cos();
            let reach = if anisotropic {
                options.slide_max_m
            } else {
                (options.perturbation_m + options.near_slide_m).min(options.slide_max_m)
            };
            for slid in self.slides(&best, Vector2::new(cos, sin), reach) {
                verified.push(self.touch_up_and_verify(&slid));
            }
        }
        // Rivals are other real placements (enough overlap to be true), whatever their
        // agreement.
        let rivals: Vec<(usize, f64)> = verified
            .iter()
            .enumerate()
            .filter(|(k, (t, agr, _))| {
                *k != winner && agr.overlap_share() >= options.min_overlap_share && distinct(t)
            })
            .map(|(k, (_, _, r))| (k, *r))
            .collect();
        // A share of the winner's rank, as the margin is taken.
        let share = |rank: f64, of: f64| {
            if of > 0.0 {
                (rank.max(0.0) / of).min(1.0)
            } else if rank > 0.0 {
                1.0
            } else {
                0.0
            }
        };
        let runner_up_ratio = match bent_rank {
            None => {
                let runner_up = rivals.iter().map(|(_, r)| *r).fold(0.0, f64::max);
                if best_rank > 0.0 {
                    (runner_up / best_rank).min(1.0)
                } else {
                    1.0
                }
            }
            // A winner that holds only bent meets its strongest rivals bent as well (a
            // symmetric floor's twin placement bends into agreement as the true one does),
            // each against the winner bent; a rival that cannot be bent is measured rigid
            // against the winner rigid (bent ranks count every wall of every piece, rigid ones
            // a subsample: the two do not compare).
            Some(winner_bent) => {
                let mut by_rank = rivals.clone();
                by_rank.sort_by(|x, y| y.1.total_cmp(&x.1));
                by_rank
                    .iter()
                    .enumerate()
                    .map(|(n, &(k, r))| {
                        let (t, agr, _) = &verified[k];
                        match (n < ELASTIC_TRIES).then(|| self.bent(t, agr)).flatten() {
                            Some((_, bent)) => share(bent, winner_bent),
                            None => share(r, best_rank),
                        }
                    })
                    .fold(0.0, f64::max)
            }
        };
        let own = if elastic {
            Ok(())
        } else {
            absolute_verdict(&agr, res, options)
        };
        let verdict = own.and(if runner_up_ratio > options.max_runner_up_ratio {
            Err(Rejection::Ambiguous)
        } else {
            Ok(())
        });
        let confidence = (agr.acceptance() * (1.0 - runner_up_ratio)).clamp(0.0, 1.0);
        // The rivals worth keeping, slides included, strongest first.
        let mut kept: Vec<(Se2, f64)> = verified
            .iter()
            .enumerate()
            .filter(|(k, (t, agr, rank))| {
                *k != winner
                    && agr.overlap_share() >= options.min_overlap_share
                    && *rank >= options.keep_rival_ratio * best_rank
                    && distinct(t)
            })
            .map(|(_, (t, _, rank))| (*t, *rank))
            .collect();
        kept.sort_by(|x, y| y.1.total_cmp(&x.1));
        kept.truncate(options.keep_rivals);
        PairAlignment {
            verdict,
            a_map_from_b_map: Some(map_from_cells(&a.grid, &b.grid, &best, res)),
            agreement: agr,
            runner_up_ratio,
            confidence,
            keypoints: counts.keypoints,
            matches: counts.matches,
            orb_inliers: counts.orb_inliers,
            candidates: verified.len(),
            rivals: kept
                .iter()
                .map(|(t, _)| map_from_cells(&a.grid, &b.grid, t, res))
                .collect(),
            contradicted,
            searched,
        }
    }

    /// The places along the unit direction `dir` (cells of A) where the winner `best` (cells
    /// of B into cells of A), slid there, might rival it: every step of `slide_step_m` from
    /// one beyond `perturbation_m` to `reach_m` each way, as far as the maps' walls overlap
    /// that way, is screened on the integer score field (the winner's walls shifted by whole
    /// cells, the best offset within the step along and two cells across), and at most
    /// `slide_checks` of them whose score reaches `slide_screen_share` of the winner's own go
    /// on to be verified. Verifying every step was most of a search's work in hallways (up to
    /// 112 touch-ups), and steps that score far below the winner never rank near it.
    fn slides(&self, best: &Se2, dir: Vector2<f64>, reach_m: f64) -> Vec<Se2> {
        let options = self.options;
        let res = self.a.grid.geometry().res_m_per_cell();
        let (ahead, behind) = self.overlap_along(best, dir);
        let across = Vector2::new(-dir.y, dir.x);
        let mut cells = Vec::with_capacity(self.refine_points.len());
        cells_under(&self.refine_points, best, &mut cells);
        let field = &self.a.fine.score;
        // Best score with the walls shifted `along` cells along `dir`, within two across.
        let score_at = |along: f64| -> (i64, Vector2<f64>) {
            (-2..=2)
                .map(|k| {
                    let shift = along * dir + f64::from(k) * across;
                    let (dx, dy) = (shift.x.round() as i32, shift.y.round() as i32);
                    (
                        field.shifted_sum(&cells, dx, dy),
                        Vector2::new(f64::from(dx), f64::from(dy)),
                    )
                })
                .max_by_key(|(score, _)| *score)
                .unwrap_or((i64::MIN, Vector2::zeros()))
        };
        let own = (-1..=1)
            .map(|a| score_at(f64::from(a)).0)
            .max()
            .unwrap_or(0);
        let step = options.slide_step_m / res;
        let half = (step / 2.0).floor() as i32;
        let mut screened: Vec<(i64, f64, Vector2<f64>)> = Vec::new();
        let mut d = options.perturbation_m + options.slide_step_m;
        while d <= reach_m + 1e-9 {
            for signed in [d / res, -d / res] {
                let room = if signed > 0.0 { ahead } else { behind };
                if signed.abs() > room {
                    continue;
                }
                let (score, shift) = (-half..=half)
                    .map(|o| score_at(signed + f64::from(o)))
                    .max_by_key(|(score, _)| *score)
                    .unwrap_or((i64::MIN, Vector2::zeros()));
                screened.push((score, signed, shift));
            }
            d += options.slide_step_m;
        }
        let floor = if own > 0 {
            (options.slide_screen_share * own as f64).ceil() as i64
        } else {
            i64::MIN
        };
        screened.retain(|(score, ..)| *score >= floor);
        // Best first; ties nearer first, then ahead first (deterministic).
        screened.sort_by(|x, y| {
            y.0.cmp(&x.0)
                .then(x.1.abs().total_cmp(&y.1.abs()))
                .then(y.1.total_cmp(&x.1))
        });
        screened
            .iter()
            .take(options.slide_checks)
            .map(|(_, _, shift)| Isometry2::translation(shift.x, shift.y) * best)
            .collect()
    }

    /// How far B, placed by `t` (cells of B into cells of A), can slide along the unit
    /// direction `dir` each way (cells ahead, cells behind) before its walls no longer
    /// overlap A's along it.
    fn overlap_along(&self, t: &Se2, dir: Vector2<f64>) -> (f64, f64) {
        let span = |points: &mut dyn Iterator<Item = f64>| {
            points.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
                (lo.min(x), hi.max(x))
            })
        };
        let (a_lo, a_hi) = span(&mut self.a.fine.walls.iter().map(|p| p.coords.dot(&dir)));
        let (b_lo, b_hi) = span(&mut self.fine_points.iter().map(|p| (t * p).coords.dot(&dir)));
        ((a_hi - b_lo).max(0.0), (b_hi - a_lo).max(0.0))
    }
}

#[cfg(test)]
pub(crate) mod tests;
