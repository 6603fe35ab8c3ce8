use super::*;
use crate::geometry::{se2, xytheta};
use crate::grid::{CellRect, FREE, GridGeometry, OCCUPIED, UNKNOWN, walled_room};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A floor of irregular rooms: free inside, one-cell walls with door gaps, some clutter.
pub(crate) fn floor(w: u32, h: u32, seed: u64) -> OccupancyGrid {
    let mut grid = walled_room(w, h);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let wall = |grid: &mut OccupancyGrid, c: u32, r: u32| {
        grid.set(c, r, OCCUPIED);
    };
    // Vertical walls at irregular spacing, each with a door; horizontal ones likewise.
    let mut c = rng.random_range(40..90);
    while c < w - 30 {
        let door = rng.random_range(10..h - 30);
        for r in 0..h {
            if !(door..door + 18).contains(&r) {
                wall(&mut grid, c, r);
            }
        }
        c += rng.random_range(45..110);
    }
    let mut r = rng.random_range(40..90);
    while r < h - 30 {
        let start = rng.random_range(0..w / 2);
        let len = rng.random_range(w / 4..w / 2 + 20);
        let door = rng.random_range(start..start + len / 2);
        for c in start..(start + len).min(w) {
            if !(door..door + 18).contains(&c) {
                wall(&mut grid, c, r);
            }
        }
        r += rng.random_range(45..100);
    }
    for _ in 0..60 {
        let (c, r) = (rng.random_range(5..w - 10), rng.random_range(5..h - 10));
        let (dw, dh) = (rng.random_range(2..7), rng.random_range(2..7));
        for cc in c..c + dw {
            for rr in r..r + dh {
                wall(&mut grid, cc, rr);
            }
        }
    }
    grid
}

/// A piece of the floor seen from a frame `world_from_piece`, unknown outside `rect`.
fn piece(
    world: &OccupancyGrid,
    rect: CellRect,
    world_from_piece: &Se2,
    seed: u64,
) -> OccupancyGrid {
    let crop = world.crop(rect).unwrap();
    // The piece's map frame is turned and shifted; its grid covers the crop generously.
    let diag = f64::from(rect.width.max(rect.height)) * 1.5;
    let side = diag.ceil() as u32;
    let res = world.geometry().res_m_per_cell();
    let centre_world = crop
        .geometry()
        .cell_centre_m(i64::from(rect.width / 2), i64::from(rect.height / 2));
    let centre_piece = world_from_piece.inverse() * centre_world;
    let half = f64::from(side) * res / 2.0;
    let target = GridGeometry::new(
        side,
        side,
        res,
        se2(centre_piece.x - half, centre_piece.y - half, 0.0),
    )
    .unwrap();
    let mut out = crop.resample_nearest(target, &world_from_piece.inverse());
    // Noise like the eval cases: lose a few wall cells.
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cells: Vec<i8> = out
        .cells()
        .iter()
        .map(|&v| {
            if v == OCCUPIED && rng.random_bool(0.03) {
                UNKNOWN
            } else {
                v
            }
        })
        .collect();
    out = OccupancyGrid::new(*out.geometry(), cells).unwrap();
    out
}

/// Both maps prepared with `opts`.
fn prepare(a: OccupancyGrid, b: OccupancyGrid, opts: &AlignOptions) -> (PreparedMap, PreparedMap) {
    (
        PreparedMap::new(a, opts).unwrap(),
        PreparedMap::new(b, opts).unwrap(),
    )
}

fn rect(col: u32, row: u32, width: u32, height: u32) -> CellRect {
    CellRect {
        col,
        row,
        width,
        height,
    }
}

/// Two overlapping pieces of floor `seed` prepared with the defaults, A in the floor's frame
/// and B's frame at `wb` (B's grid too, for checking placements).
fn overlapping_pieces(seed: u64, wb: &Se2) -> (PreparedMap, PreparedMap, OccupancyGrid) {
    let world = floor(600, 420, seed);
    let a = piece(&world, rect(0, 0, 400, 320), &se2(0.0, 0.0, 0.0), 1);
    let b = piece(&world, rect(150, 80, 420, 320), wb, 2);
    let (pa, pb) = prepare(a, b.clone(), &AlignOptions::default());
    (pa, pb, b)
}

fn check_placed(a_from_b: &Se2, truth: &Se2, grid_b: &OccupancyGrid) {
    // Error measured where B's walls are, in cells, as the scorer does.
    let g = grid_b.geometry();
    let mut worst: f64 = 0.0;
    for (i, v) in grid_b.cells().iter().enumerate().step_by(7) {
        if *v == OCCUPIED {
            let w = g.width() as usize;
            let p = g.cell_centre_m((i % w) as i64, (i / w) as i64);
            worst = worst.max((a_from_b * p - truth * p).norm() / g.res_m_per_cell());
        }
    }
    assert!(
        worst < 2.0,
        "worst wall error {worst:.2} cells: got {:?}, want {:?}",
        xytheta(a_from_b),
        xytheta(truth)
    );
}

#[test]
fn aligns_overlapping_pieces_of_a_floor() {
    let world = floor(600, 420, 3);
    let opts = AlignOptions::default();
    let wa = se2(0.4, -0.3, 0.0);
    let wb = se2(3.0, 1.0, 2.2);
    let a = piece(&world, rect(0, 0, 380, 300), &wa, 1);
    let b = piece(&world, rect(180, 100, 400, 300), &wb, 2);
    let (pa, pb) = prepare(a, b.clone(), &opts);
    let r = align_pair(&pa, &pb, None, &opts).unwrap();
    assert!(r.accepted(), "{r:?}");
    let truth = wa.inverse() * wb;
    check_placed(&r.a_map_from_b_map.unwrap(), &truth, &b);
    assert!(r.agreement.acceptance() > 0.85, "{r:?}");
}

#[test]
fn rejects_pieces_that_do_not_overlap() {
    let world = floor(900, 420, 5);
    let opts = AlignOptions::default();
    let a = piece(&world, rect(0, 0, 330, 420), &se2(0.0, 0.0, 0.0), 1);
    let b = piece(&world, rect(560, 0, 340, 420), &se2(1.0, 2.0, -1.0), 2);
    let (pa, pb) = prepare(a, b, &opts);
    let r = align_pair(&pa, &pb, None, &opts).unwrap();
    assert!(!r.accepted(), "{r:?}");
}

#[test]
fn a_good_prior_is_kept_and_a_wrong_one_is_not_trusted() {
    let opts = AlignOptions::default();
    let wb = se2(-2.0, 4.0, 0.9);
    let (pa, pb, b) = overlapping_pieces(8, &wb);
    let wrong = se2(5.0, -3.0, 0.2);
    let r = align_pair(&pa, &pb, Some(&PairPrior::Guess(wrong)), &opts).unwrap();
    assert!(r.accepted(), "{r:?}");
    check_placed(&r.a_map_from_b_map.unwrap(), &wb, &b);
    // A wrong previous estimate that puts the maps apart is not trusted, and not searched
    // either: nothing overlaps there to check (the caller drops the placement and searches
    // next round, without a prior).
    let r = align_pair(&pa, &pb, Some(&PairPrior::Previous(wrong)), &opts).unwrap();
    assert_eq!(r.candidates, 1, "{r:?}");
    assert!(!r.accepted(), "{r:?}");
    // A wrong previous estimate where the maps do overlap no longer verifies, so the search
    // runs and finds the truth.
    let near_miss = wb * se2(0.6, -0.4, 0.15);
    let r = align_pair(&pa, &pb, Some(&PairPrior::Previous(near_miss)), &opts).unwrap();
    assert!(r.candidates > 1, "{r:?}");
    assert!(r.accepted(), "{r:?}");
    check_placed(&r.a_map_from_b_map.unwrap(), &wb, &b);
}

#[test]
fn a_previous_estimate_is_reverified_without_searching() {
    let opts = AlignOptions::default();
    let wb = se2(1.5, -0.5, -2.0);
    let (pa, pb, b) = overlapping_pieces(21, &wb);
    // Last round's estimate, a little off: refined back onto the walls from it alone.
    let nudged = se2(0.08, -0.05, 0.01) * wb;
    // With the pair's rivals known (here: none worth checking), no search.
    let prior = PairPrior::Previous(nudged);
    let r = align_pair_knowing(&pa, &pb, Some(&prior), Rivals::Known(&[]), &opts).unwrap();
    assert!(r.accepted(), "{r:?}");
    assert!(!r.searched, "searched although the prior held");
    check_placed(&r.a_map_from_b_map.unwrap(), &wb, &b);
    // Nothing only a search uses was built for it...
    for p in [&pa, &pb] {
        assert!(p.features_at_hand().is_none());
        assert!(p.coarse.get().is_none() && p.directions.get().is_none());
    }
    assert_eq!(r.keypoints, (0, 0));
    // ...and a search builds it, once, on the same prepared maps.
    let searched = align_pair(&pa, &pb, None, &opts).unwrap();
    assert!(searched.accepted(), "{searched:?}");
    for p in [&pa, &pb] {
        let features = p
            .features_at_hand()
            .expect("features extracted for the search");
        assert!(!features.is_empty());
        assert!(p.coarse.get().is_some_and(Option::is_some));
        assert!(p.directions.get().is_some_and(Option::is_some));
    }
    assert!(searched.keypoints.0 > 0 && searched.keypoints.1 > 0);
}

#[test]
fn search_parts_can_be_built_ahead() {
    let world = floor(600, 420, 21);
    let opts = AlignOptions::default();
    let map = PreparedMap::new(
        piece(&world, rect(0, 0, 400, 320), &se2(0.0, 0.0, 0.0), 1),
        &opts,
    )
    .unwrap();
    assert!(map.features_at_hand().is_none());
    map.build_search_parts();
    assert!(map.features_at_hand().is_some_and(|f| !f.is_empty()));
    assert!(map.coarse.get().is_some_and(Option::is_some));
    assert!(map.directions.get().is_some_and(Option::is_some));
}

#[test]
fn features_given_with_a_map_are_at_hand_and_used() {
    let world = floor(600, 420, 21);
    let opts = AlignOptions::default();
    let a = piece(&world, rect(0, 0, 400, 320), &se2(0.0, 0.0, 0.0), 1);
    let extracted = PreparedMap::new(a.clone(), &opts).unwrap();
    let features = extracted.features().unwrap().clone();
    let given = PreparedMap::with_features(a, features.clone(), &opts).unwrap();
    assert_eq!(given.features_at_hand(), Some(&features));
    // A set that is not this grid's would be used as it is: it proposes, the grid decides.
    let none = PreparedMap::with_features(
        piece(&world, rect(0, 0, 400, 320), &se2(0.0, 0.0, 0.0), 1),
        FeatureSet::default(),
        &opts,
    )
    .unwrap();
    assert_eq!(none.features().map(FeatureSet::len), Some(0));
}

#[test]
fn an_implied_relation_between_maps_apart_needs_no_search() {
    // Where other links put two maps side by side without overlap, the pair is left out at once.
    let world = floor(900, 420, 5);
    let opts = AlignOptions::default();
    let wb = se2(1.0, 2.0, -1.0);
    let a = piece(&world, rect(0, 0, 330, 420), &se2(0.0, 0.0, 0.0), 1);
    let b = piece(&world, rect(560, 0, 340, 420), &wb, 2);
    let (pa, pb) = prepare(a, b, &opts);
    let r = align_pair(&pa, &pb, Some(&PairPrior::Implied(wb)), &opts).unwrap();
    assert!(!r.accepted(), "{r:?}");
    assert_eq!(
        r.candidates, 1,
        "searched although the maps are apart: {r:?}"
    );
}

#[test]
fn an_absurd_prior_is_left_out_without_a_panic() {
    // A peer's link can say anything: a prior a billion metres off puts every wall beyond
    // the grid (cells saturate), where the search must read nothing rather than overflow.
    let world = floor(300, 240, 4);
    let opts = AlignOptions::default();
    let a = piece(&world, rect(0, 0, 200, 200), &se2(0.0, 0.0, 0.0), 1);
    let b = piece(&world, rect(80, 40, 200, 200), &se2(0.5, 0.2, 0.3), 2);
    let (pa, pb) = prepare(a, b, &opts);
    let absurd = se2(1e9, -1e9, 0.5);
    let r = align_pair(&pa, &pb, Some(&PairPrior::Implied(absurd)), &opts).unwrap();
    assert!(!r.accepted(), "{r:?}");
}

#[test]
fn same_input_same_answer() {
    let world = floor(500, 400, 13);
    let opts = AlignOptions::default();
    let a = piece(&world, rect(0, 0, 320, 300), &se2(0.0, 0.0, 0.0), 1);
    let b = piece(&world, rect(120, 60, 320, 300), &se2(1.0, 1.0, 1.0), 2);
    let (pa, pb) = prepare(a, b, &opts);
    assert_eq!(
        align_pair(&pa, &pb, None, &opts).unwrap(),
        align_pair(&pa, &pb, None, &opts).unwrap()
    );
}

/// A hallway `len` cells long, 40 wide (rows 20 to 59 of an 80-row grid, unknown outside),
/// walls one cell thick, with identical doors every `period` cells on both sides. Each door
/// has a short wall running outwards from each jamb, as the rooms behind it would.
fn hallway(len: u32, period: Option<u32>) -> OccupancyGrid {
    let g = GridGeometry::new(len, 80, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
    let mut grid = OccupancyGrid::filled(g, UNKNOWN);
    for c in 0..len {
        for r in 21..59 {
            grid.set(c, r, FREE);
        }
        let door = period.is_some_and(|p| c % p >= 20 && c % p < 38);
        if door {
            for r in [20, 59] {
                grid.set(c, r, FREE);
            }
        } else {
            grid.set(c, 20, OCCUPIED);
            grid.set(c, 59, OCCUPIED);
        }
        // The jambs' walls, outwards from the hallway.
        if period.is_some_and(|p| c % p == 19 || c % p == 38) {
            for r in (15..20).chain(60..65) {
                grid.set(c, r, OCCUPIED);
            }
        }
    }
    grid
}

/// Options under which the search returns a single hit and ORB proposes nothing, so a rival
/// can only come from the checks under test.
fn single_hit_options() -> AlignOptions {
    let mut opts = AlignOptions::default();
    opts.search.max_hits = 1;
    opts.ransac.min_inliers = usize::MAX;
    opts
}

#[test]
fn a_piece_of_a_featureless_hallway_is_degenerate() {
    let opts = single_hit_options();
    let a = hallway(1200, None);
    let b = piece(&a, rect(400, 0, 200, 80), &se2(1.0, -2.0, 0.7), 4);
    let (pa, pb) = prepare(a, b, &opts);
    let r = align_pair(&pa, &pb, None, &opts).unwrap();
    // It fits anywhere along the hallway, and with no rival to compare, only the direction
    // of its agreeing walls says so.
    assert_eq!(r.verdict, Err(Rejection::Degenerate), "{r:?}");
    assert!(r.agreement.acceptance() > 0.9, "{r:?}");
}

#[test]
fn a_hallway_piece_that_fits_one_door_along_is_ambiguous() {
    let opts = single_hit_options();
    let a = hallway(1200, Some(60));
    let b = piece(&a, rect(400, 0, 240, 80), &se2(1.0, -2.0, 0.7), 4);
    let (pa, pb) = prepare(a, b, &opts);
    let r = align_pair(&pa, &pb, None, &opts).unwrap();
    // The door walls pin it across and along, so it is not degenerate; but it fits as well
    // three metres along, where sliding the winner finds the rival the search did not keep.
    assert_eq!(r.verdict, Err(Rejection::Ambiguous), "{r:?}");
    assert!(r.runner_up_ratio > 0.9, "{r:?}");
    let no_slide = AlignOptions {
        slide_step_m: 0.0,
        ..opts
    };
    let r = align_pair(&pa, &pb, None, &no_slide).unwrap();
    assert!(
        r.accepted(),
        "without the slide the guess goes through: {r:?}"
    );
}

/// A 3.4 m x 2.6 m room, fully seen, with an L-shaped wall inside that breaks its symmetry.
fn small_room() -> OccupancyGrid {
    let mut grid = walled_room(68, 52);
    for c in 12..30 {
        grid.set(c, 14, OCCUPIED);
    }
    for r in 14..34 {
        grid.set(12, r, OCCUPIED);
    }
    grid
}

#[test]
fn maps_of_a_few_square_metres_are_not_merged() {
    let opts = AlignOptions::default();
    let room = small_room();
    let wb = se2(0.7, -0.4, 1.1);
    let a = piece(&room, rect(0, 0, 68, 52), &se2(0.0, 0.0, 0.0), 1);
    let b = piece(&room, rect(0, 0, 68, 52), &wb, 2);
    let (pa, pb) = prepare(a, b.clone(), &opts);
    let r = align_pair(&pa, &pb, None, &opts).unwrap();
    // It agrees, but 9 m² of room is a pattern a building repeats: not enough to merge on.
    assert_eq!(r.verdict, Err(Rejection::SmallOverlap), "{r:?}");
    let anything = AlignOptions {
        min_overlap_m2: 0.0,
        ..opts
    };
    let r = align_pair(&pa, &pb, None, &anything).unwrap();
    assert!(r.accepted(), "{r:?}");
    check_placed(&r.a_map_from_b_map.unwrap(), &wb, &b);
}

#[test]
fn an_estimate_takes_settled_pairs_as_they_stand_and_aligns_the_rest() {
    use crate::merge::{MergeOptions, PairReport, Priors, estimate};
    let world = floor(600, 420, 13);
    let opts = MergeOptions::default();
    let truths = [
        se2(0.0, 0.0, 0.0),
        se2(-2.0, 4.0, 0.9),
        se2(1.5, -0.5, -2.0),
    ];
    let rects = [
        rect(0, 0, 400, 320),
        rect(150, 80, 420, 320),
        rect(100, 40, 400, 330),
    ];
    let maps: Vec<PreparedMap> = truths
        .iter()
        .zip(rects)
        .enumerate()
        .map(|(k, (t, r))| PreparedMap::new(piece(&world, r, t, k as u64), &opts.align).unwrap())
        .collect();
    let refs: Vec<&PreparedMap> = maps.iter().collect();
    let first = estimate(&refs, &Priors::default(), &opts).unwrap();
    assert_eq!(first.pairs.len(), 3, "{:?}", first.pairs);
    assert!(first.pairs.iter().all(|p| p.alignment.accepted()));
    // Pair (1, 2) settled, with a transform a little off: it must come back as given, not
    // re-verified onto the walls, while (0, 1) and (0, 2) are aligned again.
    let mut settled = first
        .pairs
        .iter()
        .find(|p| (p.i, p.j) == (1, 2))
        .unwrap()
        .clone();
    let nudged = settled.alignment.a_map_from_b_map.unwrap() * se2(0.03, 0.0, 0.0);
    settled.alignment.a_map_from_b_map = Some(nudged);
    let reports = [settled.clone()];
    let previous: Vec<Option<Se2>> = first.placements.iter().map(|p| p.map0_from_map).collect();
    let priors = Priors {
        previous: &previous,
        settled: &reports,
        ..Priors::default()
    };
    let second = estimate(&refs, &priors, &opts).unwrap();
    let pair = |e: &crate::merge::Estimate, i, j| -> PairReport {
        e.pairs
            .iter()
            .find(|p| (p.i, p.j) == (i, j))
            .unwrap()
            .clone()
    };
    assert_eq!(pair(&second, 1, 2), settled);
    for j in [1, 2] {
        let again = pair(&second, 0, j).alignment.a_map_from_b_map.unwrap();
        check_placed(&again, &truths[j], maps[j].grid());
    }
}

/// What a lidar at each of `observers` (cells) would map of `world`: the cells its rays cross
/// are free, the first wall cell each ray meets is a wall, and the rest is unknown. A thick
/// wall is then seen as its near surface only, as a robot sees it.
fn seen_from(world: &OccupancyGrid, observers: &[(f64, f64)]) -> OccupancyGrid {
    let (w, h) = (world.width(), world.height());
    let mut seen = OccupancyGrid::filled(*world.geometry(), UNKNOWN);
    for &(x, y) in observers {
        for k in 0..2880 {
            let (sin, cos) = (f64::from(k) * std::f64::consts::TAU / 2880.0).sin_cos();
            let mut d = 0.0;
            while d < 400.0 {
                let (c, r) = ((x + d * cos).floor(), (y + d * sin).floor());
                if c < 0.0 || r < 0.0 || c >= f64::from(w) || r >= f64::from(h) {
                    break;
                }
                let (c, r) = (c as u32, r as u32);
                if world.get(c, r) == Some(OCCUPIED) {
                    seen.set(c, r, OCCUPIED);
                    break;
                }
                seen.set(c, r, FREE);
                d += 0.25;
            }
        }
    }
    seen
}

/// Two rooms either side of a partition three cells thick (15 cm) in columns 118..121, with a
/// door in rows 112..122 if `door`, and some furniture in each room.
fn two_rooms(door: bool) -> OccupancyGrid {
    let (w, h) = (240, 140);
    let geometry = GridGeometry::new(w, h, 0.05, Se2::identity()).unwrap();
    let mut world = OccupancyGrid::filled(geometry, FREE);
    let mut block = |c0: u32, r0: u32, c1: u32, r1: u32| {
        for r in r0..r1 {
            for c in c0..c1 {
                world.set(c, r, OCCUPIED);
            }
        }
    };
    block(0, 0, w, 3);
    block(0, h - 3, w, h);
    block(0, 0, 3, h);
    block(w - 3, 0, w, h);
    block(118, 0, 121, 112);
    block(118, 122, 121, h);
    if !door {
        block(118, 112, 121, 122);
    }
    for (c0, r0, c1, r1) in [
        (30, 30, 45, 40),
        (70, 90, 78, 110),
        (85, 20, 90, 45),
        (20, 75, 40, 80),
        (95, 60, 105, 64),
        (160, 25, 170, 50),
        (200, 95, 215, 102),
    ] {
        block(c0, r0, c1, r1);
    }
    world
}

/// The left room as a robot inside it maps it.
fn left_room_seen(world: &OccupancyGrid) -> OccupancyGrid {
    seen_from(world, &[(60.0, 70.0), (90.0, 40.0), (40.0, 110.0)])
}

#[test]
fn walls_know_the_side_they_were_seen_from() {
    let world = two_rooms(true);
    let f = Fields::new(&left_room_seen(&world), &FieldOptions::default()).unwrap();
    assert_eq!(f.free_sides.len(), f.walls.len());
    // The partition's surface in the left room (column 118) was seen from the left.
    let on_partition: Vec<_> = f
        .walls
        .iter()
        .zip(&f.free_sides)
        .filter(|(p, _)| p.x == 118.5 && p.y > 10.0 && p.y < 100.0)
        .collect();
    assert!(on_partition.len() > 50, "{}", on_partition.len());
    for (p, side) in on_partition {
        assert!(side.x < -0.9, "{p:?}: {side:?}");
    }
}

#[test]
fn only_walls_seen_from_the_same_side_agree() {
    // A maps the left room, B the right one: each sees the partition from its own side, two
    // cells apart. Shifted two cells left, B's surface lies exactly on A's, but it is the
    // other face of the wall, and agrees with nothing (the door is shut: neither map sees
    // into the other room).
    let world = two_rooms(false);
    let a = Fields::new(&left_room_seen(&world), &FieldOptions::default()).unwrap();
    let b_grid = seen_from(&world, &[(180.0, 70.0), (150.0, 110.0), (205.0, 40.0)]);
    let b = Fields::new(&b_grid, &FieldOptions::default()).unwrap();
    let shifted = se2(-2.0, 0.0, 0.0);
    let on_a_surface = b
        .walls
        .iter()
        .filter(|p| p.x == 120.5 && p.y > 10.0 && p.y < 100.0)
        .count();
    assert!(on_a_surface > 50, "{on_a_surface}");
    let options = VerifyOptions::default();
    let agr = verify::agreement(&a, &b, &shifted, &options);
    assert_eq!(agr.agree, 0, "{agr:?}");
    // Refinement likewise leaves them out: none of B's partition points faces A there.
    let facing_a = b
        .walls
        .iter()
        .zip(&b.free_sides)
        .filter(|(p, side)| p.x == 120.5 && a.faces(shifted * **p, **side))
        .count();
    assert_eq!(facing_a, 0);
}

#[test]
fn a_partition_seen_from_its_two_rooms_does_not_pull_the_maps_apart() {
    // B maps the right room and, through the door, some of the left one, in a frame of its
    // own turned off A's lattice. Only its walls seen from the left room are laid onto A's.
    let world = two_rooms(true);
    let a = left_room_seen(&world);
    let b = seen_from(
        &world,
        &[(180.0, 70.0), (150.0, 110.0), (205.0, 40.0), (112.0, 125.0)],
    );
    let wb = se2(0.3, -0.2, 0.5);
    let b = piece(&b, rect(0, 0, world.width(), world.height()), &wb, 4);
    let opts = AlignOptions::default();
    let (pa, pb) = prepare(a, b, &opts);
    let r = align_pair(&pa, &pb, None, &opts).unwrap();
    assert!(r.accepted(), "{r:?}");
    let t = r.a_map_from_b_map.unwrap();
    // Measured at the far corners of both rooms.
    let worst = [(0.2, 0.2), (11.8, 0.2), (0.2, 6.8), (11.8, 6.8)]
        .iter()
        .map(|&(x, y)| {
            let p = wb.inverse() * Point2::new(x, y);
            (t * p - wb * p).norm()
        })
        .fold(0.0f64, f64::max);
    assert!(worst < 0.02, "worst error {worst:.3} m: {:?}", xytheta(&t));
}

#[test]
fn a_prior_gets_the_verdict_of_a_search() {
    // The hallway piece that fits as well one door along: a search finds it ambiguous. Given
    // the search's own winner as a prior (a peer's link, say), the same verdict comes back,
    // whether the pair's rivals must come from a search or are the ones that search kept
    // (its slide along the hallway found the rival).
    let opts = single_hit_options();
    let a = hallway(1200, Some(60));
    let b = piece(&a, rect(400, 0, 240, 80), &se2(1.0, -2.0, 0.7), 4);
    let (pa, pb) = prepare(a, b, &opts);
    let searched = align_pair(&pa, &pb, None, &opts).unwrap();
    assert_eq!(searched.verdict, Err(Rejection::Ambiguous), "{searched:?}");
    let prior = PairPrior::Previous(searched.a_map_from_b_map.unwrap());
    let hinted = align_pair(&pa, &pb, Some(&prior), &opts).unwrap();
    assert_eq!(hinted.verdict, Err(Rejection::Ambiguous), "{hinted:?}");
    assert!(hinted.searched);
    assert!(!searched.rivals.is_empty());
    let known = align_pair_knowing(
        &pa,
        &pb,
        Some(&prior),
        Rivals::Known(&searched.rivals),
        &opts,
    )
    .unwrap();
    assert_eq!(known.verdict, Err(Rejection::Ambiguous), "{known:?}");
    assert!(!known.searched);
}

#[test]
fn a_known_rival_is_checked_again_without_a_search() {
    // A rival a search found and kept is measured again when the winner is re-verified: with
    // it, a placement that passes on its own is still ambiguous.
    let opts = AlignOptions {
        slide_step_m: 0.0,
        ..single_hit_options()
    };
    let a = hallway(1200, Some(60));
    let b = piece(&a, rect(400, 0, 240, 80), &se2(1.0, -2.0, 0.7), 4);
    let (pa, pb) = prepare(a, b, &opts);
    let r = align_pair(&pa, &pb, None, &opts).unwrap();
    assert!(r.accepted(), "{r:?}");
    let winner = r.a_map_from_b_map.unwrap();
    // The rival three metres along the hallway (one door spacing), in A's map frame.
    let rival = se2(3.0, 0.0, 0.0) * winner;
    let prior = PairPrior::Previous(winner);
    let without = align_pair_knowing(&pa, &pb, Some(&prior), Rivals::Known(&[]), &opts).unwrap();
    assert!(without.accepted(), "{without:?}");
    let with = align_pair_knowing(&pa, &pb, Some(&prior), Rivals::Known(&[rival]), &opts).unwrap();
    assert_eq!(with.verdict, Err(Rejection::Ambiguous), "{with:?}");
    assert!(!with.searched);
}

#[test]
fn a_relation_with_many_conflicts_is_contradicted_however_little_overlaps() {
    let opts = AlignOptions::default();
    let wb = se2(-2.0, 4.0, 0.9);
    let (pa, pb, _) = overlapping_pieces(8, &wb);
    assert_eq!(
        check_relation(&pa, &pb, &wb, &opts).unwrap().0,
        RelationCheck::Agrees
    );
    // Far off: nothing overlaps, nothing to say.
    let far = se2(80.0, 0.0, 0.0) * wb;
    assert_eq!(
        check_relation(&pa, &pb, &far, &opts).unwrap().0,
        RelationCheck::Apart
    );
    // Slid so that only a strip a few percent of the maps wide overlaps, where B's walls
    // cross A's rooms: few cells overlap, but they disagree.
    let strip = se2(11.0, 0.0, 0.0) * wb;
    let (_, _, theta) = xytheta(&strip);
    let prior = PairPrior::Implied(strip);
    let r = align_pair(&pa, &pb, Some(&prior), &opts).unwrap();
    assert!(r.contradicted, "{r:?} at {theta}");
    assert_eq!(
        check_relation(&pa, &pb, &strip, &opts).unwrap().0,
        RelationCheck::Contradicted
    );
}

#[test]
fn a_pair_not_searched_now_is_checked_but_not_accepted_without_rivals() {
    let opts = AlignOptions::default();
    let wb = se2(-2.0, 4.0, 0.9);
    let (pa, pb, _) = overlapping_pieces(8, &wb);
    // The true relation holds, but nothing was there to judge it against.
    let prior = PairPrior::Implied(wb);
    let unjudged = align_pair_knowing(&pa, &pb, Some(&prior), Rivals::NotNow, &opts).unwrap();
    assert_eq!(unjudged.verdict, Err(Rejection::Unjudged), "{unjudged:?}");
    assert!(!unjudged.searched && !unjudged.contradicted);
    // With rivals known (none, here), the same prior is judged and accepted.
    let judged = align_pair_knowing(&pa, &pb, Some(&prior), Rivals::Known(&[]), &opts).unwrap();
    assert!(judged.accepted(), "{judged:?}");
    // A contradicted relation still says so, without a search.
    let strip = PairPrior::Implied(se2(11.0, 0.0, 0.0) * wb);
    let r = align_pair_knowing(&pa, &pb, Some(&strip), Rivals::NotNow, &opts).unwrap();
    assert!(r.contradicted && !r.searched && !r.accepted(), "{r:?}");
    // And without a prior there is nothing to do.
    let none = align_pair_knowing(&pa, &pb, None, Rivals::NotNow, &opts).unwrap();
    assert_eq!(none.verdict, Err(Rejection::NoCandidate));
    assert!(!none.searched);
}

/// Three maps of a long floor from left to right: 0 and 1 overlap, 1 and 2 overlap, 0 and 2
/// do not.
fn three_in_a_row() -> (Vec<PreparedMap>, [Se2; 3]) {
    let world = floor(1100, 360, 31);
    let truths = [
        se2(0.0, 0.0, 0.0),
        se2(-2.0, 4.0, 0.9),
        se2(1.5, -0.5, -2.0),
    ];
    let rects = [
        rect(0, 0, 460, 360),
        rect(300, 0, 460, 360),
        rect(600, 0, 460, 360),
    ];
    (prepared_pieces(&[&world; 3], &rects, &truths), truths)
}

/// Piece `k` of `sources[k]` in `rects[k]`, seen from `truths[k]`, prepared with the defaults.
fn prepared_pieces(
    sources: &[&OccupancyGrid],
    rects: &[CellRect],
    truths: &[Se2],
) -> Vec<PreparedMap> {
    let opts = AlignOptions::default();
    sources
        .iter()
        .zip(rects.iter().zip(truths))
        .enumerate()
        .map(|(k, (w, (r, t)))| PreparedMap::new(piece(w, *r, t, k as u64), &opts).unwrap())
        .collect()
}

#[test]
fn a_chain_that_a_direct_check_contradicts_loses_its_weakest_link() {
    use crate::merge::{MergeOptions, PairReport, Priors, estimate};
    let (maps, truths) = three_in_a_row();
    let refs: Vec<&PreparedMap> = maps.iter().collect();
    let opts = MergeOptions::default();
    let first = estimate(&refs, &Priors::default(), &opts).unwrap();
    let placed = |e: &crate::merge::Estimate, k: usize| e.placements[k].map0_from_map;
    check_placed(&placed(&first, 2).unwrap(), &truths[2], maps[2].grid());
    // A wrong link between 1 and 2 that puts map 2 onto map 0's rooms, weaker than the true
    // link of 0 and 1 and passed on thin margins (a settled pair is taken as it stands, as a
    // peer's chain would be).
    let true_12 = truths[1].inverse() * truths[2];
    let onto_0 = truths[1].inverse() * se2(-28.0, 0.5, 0.0) * truths[2];
    let thin = |agreement: Agreement| Agreement {
        agree: 120,
        conflict: 10,
        ..agreement
    };
    let base = first
        .pairs
        .iter()
        .find(|p| (p.i, p.j) == (1, 2))
        .map(|p| p.alignment.clone())
        .unwrap_or_else(|| first.pairs[0].alignment.clone());
    let wrong = PairReport {
        i: 1,
        j: 2,
        alignment: PairAlignment {
            a_map_from_b_map: Some(onto_0),
            confidence: 0.3,
            agreement: thin(base.agreement),
            ..base
        },
        on_probation: false,
        dropped: false,
    };
    assert!(!crate::merge::same_placement(&onto_0, &true_12));
    let reports = [wrong.clone()];
    let skip = [(0, 2)];
    let priors = Priors {
        settled: &reports,
        skip_search: &skip,
        ..Priors::default()
    };
    let second = estimate(&refs, &priors, &opts).unwrap();
    let link = second.pairs.iter().find(|p| (p.i, p.j) == (1, 2)).unwrap();
    assert!(link.dropped, "{:?}", second.pairs);
    assert_eq!(placed(&second, 2), None, "{:?}", second.placements);
    check_placed(&placed(&second, 1).unwrap(), &truths[1], maps[1].grid());
    // The same wrong link with the support of a whole floor outweighs the contradiction (on
    // real logs true relations of maps that barely overlap show tens of conflicting walls).
    let strong = PairReport {
        alignment: PairAlignment {
            agreement: Agreement {
                agree: 100_000,
                ..wrong.alignment.agreement
            },
            ..wrong.alignment.clone()
        },
        ..wrong
    };
    let reports = [strong];
    let priors = Priors {
        settled: &reports,
        skip_search: &skip,
        ..Priors::default()
    };
    let third = estimate(&refs, &priors, &opts).unwrap();
    assert!(third.pairs.iter().all(|p| !p.dropped), "{:?}", third.pairs);
    assert!(placed(&third, 2).is_some());
}

/// Four maps on the corners of a square floor, each overlapping its two neighbours widely
/// and the one across a little (a 7 m square in the middle), map 2 cut from `world_2`.
fn four_corners(world: &OccupancyGrid, world_2: &OccupancyGrid) -> (Vec<PreparedMap>, [Se2; 4]) {
    let truths = [
        se2(0.0, 0.0, 0.0),
        se2(3.0, -1.0, 0.7),
        se2(-2.0, 2.0, -1.9),
        se2(1.0, 4.0, 2.6),
    ];
    let rects = [
        rect(0, 0, 520, 520),
        rect(380, 0, 520, 520),
        rect(380, 380, 520, 520),
        rect(0, 380, 520, 520),
    ];
    let sources = [world, world, world_2, world];
    (prepared_pieces(&sources, &rects, &truths), truths)
}

/// An accepted link of maps i and j (posed at `truths`) at their true relation moved by
/// `off`, with this confidence, on thin margins, taken as it stands (a settled pair).
fn settled_link(
    truths: &[Se2],
    i: usize,
    j: usize,
    off: Se2,
    confidence: f64,
) -> crate::merge::PairReport {
    let agreement = Agreement {
        agree: 120,
        conflict: 10,
        ..Agreement::default()
    };
    let i_from_j = truths[i].inverse() * truths[j] * off;
    crate::merge::PairReport {
        i,
        j,
        alignment: PairAlignment {
            confidence,
            ..PairAlignment::at_relation(Ok(()), i_from_j, agreement, false)
        },
        on_probation: false,
        dropped: false,
    }
}

/// The square of links 0-1, 1-2, 0-3, 2-3 with 0-1 moved by `off_01`, the diagonal pairs
/// not searched, estimated: the links dropped, and the estimate.
fn estimate_square(
    maps: &[PreparedMap],
    truths: &[Se2],
    off_01: Se2,
) -> (Vec<(usize, usize)>, crate::merge::Estimate) {
    use crate::merge::{MergeOptions, Priors, estimate};
    let refs: Vec<&PreparedMap> = maps.iter().collect();
    // Prim's tree from map 0 takes 0-1, 1-2 and 0-3: 1-2 is the weakest link of the chain
    // from 0 to 2.
    let id = Se2::identity();
    let settled = [
        settled_link(truths, 0, 1, off_01, 0.95),
        settled_link(truths, 1, 2, id, 0.92),
        settled_link(truths, 0, 3, id, 0.9),
        settled_link(truths, 2, 3, id, 0.8),
    ];
    let skip = [(0, 2), (1, 3)];
    let priors = Priors {
        settled: &settled,
        skip_search: &skip,
        ..Priors::default()
    };
    let e = estimate(&refs, &priors, &MergeOptions::default()).unwrap();
    let dropped = e
        .pairs
        .iter()
        .filter(|p| p.dropped)
        .map(|p| (p.i, p.j))
        .collect();
    (dropped, e)
}

#[test]
fn a_contradiction_drops_no_link_whose_own_walls_refuse_what_the_others_make_of_it() {
    // Link 0-1 slid by a metre, as drift around a cycle makes some link do: the relation
    // the tree implies across the square (0 to 2) is contradicted. Dropping its weakest link,
    // 1-2, would join maps 1 and 2 through 0-3 and 2-3, the slide now between them across
    // their whole shared strip.
    let world = floor(900, 900, 41);
    let (maps, truths) = four_corners(&world, &world);
    let (dropped, e) = estimate_square(&maps, &truths, se2(0.8, 0.6, 0.0));
    // The slid link goes: without it, its maps are joined where they truly are.
    assert_eq!(dropped, vec![(0, 1)], "{:?}", e.pairs);
    for k in 1..4 {
        let placed = e.placements[k].map0_from_map.unwrap();
        check_placed(&placed, &truths[k], maps[k].grid());
    }
}

#[test]
fn a_contradiction_that_no_single_link_made_drops_none() {
    // Map 2 saw the middle of the floor 0.6 m off (its walls there bent), so its walls
    // contradict map 0's at their true relation, whichever true links join them.
    let world = floor(900, 900, 41);
    let mut bent = world.clone();
    for row in 380..520 {
        for col in 380..520 {
            bent.set(col, row, world.get(col - 12, row).unwrap());
        }
    }
    let (maps, truths) = four_corners(&world, &bent);
    let (dropped, e) = estimate_square(&maps, &truths, Se2::identity());
    assert_eq!(dropped, vec![], "{:?}", e.pairs);
    for k in 1..4 {
        let placed = e.placements[k].map0_from_map.unwrap();
        check_placed(&placed, &truths[k], maps[k].grid());
    }
}

#[test]
fn a_new_link_on_probation_places_nothing() {
    use crate::merge::{MergeOptions, PairHint, Priors, ProvenLink, estimate};
    let (maps, truths) = three_in_a_row();
    let refs: Vec<&PreparedMap> = maps.iter().collect();
    let opts = MergeOptions::default();
    // Nothing proven yet: every accepted pair is on probation, and nothing is placed.
    let none: [ProvenLink; 0] = [];
    let new = Priors {
        proven: Some(&none),
        ..Priors::default()
    };
    let e = estimate(&refs, &new, &opts).unwrap();
    assert!(e.pairs.iter().any(|p| p.alignment.accepted()));
    assert!(e.pairs.iter().all(|p| !p.usable()), "{:?}", e.pairs);
    assert_eq!(e.placements[1].map0_from_map, None);
    assert_eq!(e.placements[2].map0_from_map, None);
    // Proven at the true placement of 0 and 1 only: map 1 is placed, and map 2, whose only
    // link is still on probation, is not placed through it.
    let at = |i_from_j: Se2, min_agree: usize| ProvenLink {
        hint: PairHint {
            i: 0,
            j: 1,
            i_from_j,
        },
        min_agree,
    };
    let proven = [at(truths[1], 0)];
    let some = Priors {
        proven: Some(&proven),
        ..Priors::default()
    };
    // Map 1 placed at its truth, map 2 not placed.
    let places_map_1_only = |priors: &Priors| {
        let e = estimate(&refs, priors, &opts).unwrap();
        check_placed(
            &e.placements[1].map0_from_map.unwrap(),
            &truths[1],
            maps[1].grid(),
        );
        assert_eq!(e.placements[2].map0_from_map, None, "{:?}", e.pairs);
    };
    places_map_1_only(&some);
    // Proven at another placement, the pair is new again.
    let elsewhere = [at(se2(3.0, 0.0, 0.0) * truths[1], 0)];
    let moved = Priors {
        proven: Some(&elsewhere),
        ..Priors::default()
    };
    let e = estimate(&refs, &moved, &opts).unwrap();
    assert_eq!(e.placements[1].map0_from_map, None);
    // At the right placement but asking for more agreeing walls than the maps show: new.
    let more = [at(truths[1], 1_000_000)];
    let demanding = Priors {
        proven: Some(&more),
        ..Priors::default()
    };
    let e = estimate(&refs, &demanding, &opts).unwrap();
    assert_eq!(e.placements[1].map0_from_map, None);
    // Maps 0 and 1 no longer change: their pair is judged as files are, and places map 1;
    // map 2, whose map may still grow, stays unplaced.
    let still = [0, 1];
    let final_maps = Priors {
        proven: Some(&none),
        still: &still,
        ..Priors::default()
    };
    places_map_1_only(&final_maps);
}

#[test]
fn a_known_pose_alone_places_nothing() {
    use crate::merge::{MergeOptions, Priors, estimate};
    let (maps, truths) = three_in_a_row();
    let refs: Vec<&PreparedMap> = vec![&maps[0], &maps[2]];
    let opts = MergeOptions::default();
    // Maps 0 and 2 do not overlap: at their true relation nothing can be verified, so the
    // prior does not place map 2 however right it is.
    let known = [None, Some(truths[2])];
    let priors = Priors {
        known: &known,
        ..Priors::default()
    };
    let e = estimate(&refs, &priors, &opts).unwrap();
    assert_eq!(e.placements[1].map0_from_map, None, "{:?}", e.pairs);
    assert_eq!(e.placements[1].confidence, 0.0);
}

#[test]
fn a_relation_measured_where_it_lies_is_not_refitted() {
    let wb = se2(2.0, -1.5, 0.6);
    let (a, b, _) = overlapping_pieces(5, &wb);
    let options = AlignOptions::default();
    let (at_truth, _) = measure_relation(&a, &b, &wb, &options).unwrap();
    assert_eq!(at_truth, RelationCheck::Agrees);
    // Turned a degree and a half about B's origin: a re-verification re-fits and agrees; the
    // walls where the relation puts them conflict.
    let turned = wb * se2(0.0, 0.0, 1.5f64.to_radians());
    let (refitted, _) = check_relation(&a, &b, &turned, &options).unwrap();
    assert_eq!(refitted, RelationCheck::Agrees);
    let (measured, agr) = measure_relation(&a, &b, &turned, &options).unwrap();
    assert_eq!(measured, RelationCheck::Contradicted, "{agr:?}");
}
