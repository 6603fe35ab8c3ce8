use super::*;
use crate::align::tests::floor;
use crate::compose::{ComposeInput, ComposeOptions, compose};
use crate::geometry::se2;
use crate::grid::{GridGeometry, OCCUPIED, OccupancyGrid, UNKNOWN};
use crate::ransac::fit_rigid;

/// Carries a robot map's frame into the world along an arc: the map's x axis through
/// `centre` curves by `kappa` radians per metre, as a drifting heading bends a corridor.
/// Rigid at `centre`; `base` places the unbent map.
fn arc(base: Se2, centre: Point2<f64>, kappa: f64) -> impl Fn(Point2<f64>) -> Point2<f64> {
    move |p: Point2<f64>| {
        let (s, t) = (p.x - centre.x, p.y - centre.y);
        let phi = kappa * s;
        let local = if kappa == 0.0 {
            Vector2::new(s, t)
        } else {
            Vector2::new(
                phi.sin() / kappa - t * phi.sin(),
                (1.0 - phi.cos()) / kappa + t * phi.cos(),
            )
        };
        base * (centre + local)
    }
}

/// A robot's map of `world` whose map-frame point `p` shows the world at `world_from_map(p)`,
/// known where that lands inside `world_rect` (metres: x0, y0, x1, y1).
fn bent_cut(
    world: &OccupancyGrid,
    world_rect: (f64, f64, f64, f64),
    geometry: GridGeometry,
    world_from_map: &impl Fn(Point2<f64>) -> Point2<f64>,
) -> OccupancyGrid {
    let (x0, y0, x1, y1) = world_rect;
    let mut cells = Vec::with_capacity(geometry.len());
    for r in 0..geometry.height() {
        for c in 0..geometry.width() {
            let w = world_from_map(geometry.cell_centre_m(i64::from(c), i64::from(r)));
            let inside = w.x >= x0 && w.x < x1 && w.y >= y0 && w.y < y1;
            cells.push(if inside {
                world.value_at(w).unwrap_or(UNKNOWN)
            } else {
                UNKNOWN
            });
        }
    }
    OccupancyGrid::new(geometry, cells).unwrap()
}

/// The map's known cells, every `stride`-th, as map-frame points.
fn known_points(grid: &OccupancyGrid, stride: usize) -> Vec<Point2<f64>> {
    let g = grid.geometry();
    let w = g.width() as usize;
    grid.cells()
        .iter()
        .enumerate()
        .filter(|(_, v)| **v != UNKNOWN)
        .step_by(stride)
        .map(|(i, _)| g.cell_centre_m((i % w) as i64, (i / w) as i64))
        .collect()
}

/// The map's wall cells, as map-frame points.
fn wall_points(grid: &OccupancyGrid) -> Vec<Point2<f64>> {
    let g = grid.geometry();
    let w = g.width() as usize;
    grid.cells()
        .iter()
        .enumerate()
        .filter(|(_, v)| **v == OCCUPIED)
        .map(|(i, _)| g.cell_centre_m((i % w) as i64, (i / w) as i64))
        .collect()
}

/// The rigid transform closest to `truth` over `points` (least squares).
fn rigid_fit(points: &[Point2<f64>], truth: &impl Fn(Point2<f64>) -> Point2<f64>) -> Se2 {
    let target: Vec<Point2<f64>> = points.iter().map(|p| truth(*p)).collect();
    let idx: Vec<usize> = (0..points.len()).collect();
    fit_rigid(points, &target, &idx).unwrap()
}

/// RMS distance, in cells, between where `carry` and `truth` put `points`.
fn rms_cells(
    points: &[Point2<f64>],
    carry: impl Fn(Point2<f64>) -> Point2<f64>,
    truth: &impl Fn(Point2<f64>) -> Point2<f64>,
    res: f64,
) -> f64 {
    let sum: f64 = points
        .iter()
        .map(|p| (carry(*p) - truth(*p)).norm_squared())
        .sum();
    (sum / points.len().max(1) as f64).sqrt() / res
}

struct Case {
    world: PreparedMap,
    map: PreparedMap,
    truth: Box<dyn Fn(Point2<f64>) -> Point2<f64>>,
    walls: Vec<Point2<f64>>,
}

/// A floor of 45 x 22 m as the reference (a building's published map), and a robot's map of
/// a 39 x 12 m strip of it whose heading drifted by `kappa` (rad/m) along the strip, as a
/// robot driving along its middle would map it (see [`arc`]).
fn case(kappa: f64) -> Case {
    let world = floor(900, 440, 11);
    let base = se2(3.0, 2.0, 0.05);
    let centre = Point2::new(19.0, 9.5);
    let truth = arc(base, centre, kappa);
    let g = GridGeometry::new(900, 500, 0.05, se2(-3.0, -3.0, 0.0)).unwrap();
    let grid = bent_cut(&world, (2.0, 6.0, 41.0, 18.0), g, &truth);
    let walls = wall_points(&grid);
    let opts = AlignOptions::default();
    Case {
        world: PreparedMap::new(world, &opts).unwrap(),
        map: PreparedMap::new(grid, &opts).unwrap(),
        truth: Box::new(truth),
        walls,
    }
}

fn bend_case(case: &Case, rigid: &Se2) -> Bend {
    bend_case_from(case, rigid, None)
}

fn bend_case_from(case: &Case, rigid: &Se2, before: Option<BentBefore<'_>>) -> Bend {
    let reference = Warp::rigid(Se2::identity());
    let partner = Partner {
        map: &case.world,
        warp: &reference,
    };
    bend_map(
        &case.map,
        rigid,
        before,
        &[partner],
        &BendOptions::default(),
        &AlignOptions::default(),
        2,
    )
}

/// An estimate that placed the maps at `placed` (`map0_from_map`), joined by verified links
/// `(i, j)` at the relations those placements imply.
fn linked_estimate(placed: &[Se2], links: &[(usize, usize)]) -> Estimate {
    use crate::align::PairAlignment;
    use crate::merge::{PairReport, Placement};
    use crate::posegraph::Solution;
    let link = |&(i, j): &(usize, usize)| PairReport {
        i,
        j,
        alignment: PairAlignment::at_relation(
            Ok(()),
            placed[i].inverse() * placed[j],
            crate::verify::Agreement::default(),
            false,
        ),
        on_probation: false,
        dropped: false,
    };
    Estimate {
        placements: placed
            .iter()
            .map(|t| Placement {
                map0_from_map: Some(*t),
                confidence: 1.0,
                sigma: None,
            })
            .collect(),
        pairs: links.iter().map(link).collect(),
        solution: Solution {
            anchor_from: placed.iter().copied().map(Some).collect(),
            covariance: vec![None; placed.len()],
            accepted: vec![true; links.len()],
            rejected: Vec::new(),
            prior_accepted: Vec::new(),
            rejected_priors: Vec::new(),
            iterations: 0,
        },
        bends: Vec::new(),
    }
}

#[test]
fn a_synthetic_bend_is_recovered_within_a_cell() {
    // 2 degrees per 10 m, the largest: the rigid fit is several cells off at the ends.
    let c = case(2f64.to_radians() / 10.0);
    let rigid = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let before = rms_cells(&c.walls, |p| rigid * p, &c.truth, 0.05);
    let bend = bend_case(&c, &rigid);
    let after = rms_cells(&c.walls, |p| bend.warp.apply(p), &c.truth, 0.05);
    assert!(
        before > 3.0,
        "the rigid fit should be off: {before:.2} cells"
    );
    assert_eq!(bend.left_rigid, None, "{bend:?}");
    assert!(
        after < 1.0,
        "bent {after:.2} cells RMS (rigid {before:.2}): {bend:?}"
    );
    assert!(bend.bent.0 > bend.rigid.0, "{bend:?}");
    assert!(bend.turn_rad > 1f64.to_radians(), "{bend:?}");
}

#[test]
fn a_bend_started_from_the_last_one_lands_where_it_did() {
    // A live agent bends the same map at every estimate: started from its last warp, carried
    // along with a rigid placement that moved a little since, the bend lands on the same walls.
    let c = case(2f64.to_radians() / 10.0);
    let rigid = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let cold = bend_case(&c, &rigid);
    let moved = Se2::translation(0.03, -0.02) * Se2::rotation(0.002) * rigid;
    let before = BentBefore {
        rigid,
        bend: &cold,
        may_wait: true,
    };
    let warm = bend_case_from(&c, &moved, Some(before));
    assert_eq!(warm.left_rigid, None, "{warm:?}");
    let rms = |b: &Bend| rms_cells(&c.walls, |p| b.warp.apply(p), &c.truth, 0.05);
    let (cold_rms, warm_rms) = (rms(&cold), rms(&warm));
    assert!(
        warm_rms < 1.0 && warm_rms < cold_rms + 0.2,
        "warm {warm_rms:.2} cells RMS, cold {cold_rms:.2}: {warm:?}"
    );
    // Judged against its own rigid placement, not against where it started.
    let rigid_again = bend_case(&c, &moved);
    assert_eq!(warm.rigid, rigid_again.rigid);
}

#[test]
fn a_start_beyond_what_a_bend_reaches_is_not_taken() {
    // A wrong placement 2 m off with an earlier warp that puts the map right (as no earlier
    // round could have left it): the start departs beyond a bend's reach, is dropped, and the
    // wrong placement stays refused.
    let c = case(1f64.to_radians() / 10.0);
    let right = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let good = bend_case(&c, &right);
    let wrong = Se2::translation(2.0, 0.0) * right;
    let before = BentBefore {
        rigid: wrong,
        bend: &good,
        may_wait: true,
    };
    let bend = bend_case_from(&c, &wrong, Some(before));
    assert!(bend.left_rigid.is_some(), "{bend:?}");
    assert_eq!(bend.warp, Warp::rigid(wrong));
}

#[test]
fn a_bend_is_kept_only_while_its_maps_and_their_arrangement_stand() {
    let c = case(2f64.to_radians() / 10.0);
    let rigid = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let bend = bend_case(&c, &rigid);
    assert_eq!(bend.left_rigid, None, "{bend:?}");
    let reference = Warp::rigid(Se2::identity());
    let partner = |warp| Partner {
        map: &c.world,
        warp,
    };
    // The same maps where they were: kept as it was.
    let carries = |a: &Bend, by: &Se2| {
        known_points(c.map.grid(), 101)
            .into_iter()
            .all(|p| (a.warp.apply(p) - by * bend.warp.apply(p)).norm() < 1e-9)
    };
    let same = kept(&bend, &c.map, &rigid, &[partner(&reference)]).expect("kept");
    assert!(same.origin == Origin::Kept && same.left_rigid.is_none());
    assert!(carries(&same, &Se2::identity()));
    // Everything moved together (the merged frame's own map was placed anew): kept, carried.
    let all = Se2::translation(1.5, -0.4) * Se2::rotation(0.3);
    let moved_partner = Warp::rigid(all);
    let carried = kept(&bend, &c.map, &(all * rigid), &[partner(&moved_partner)]).expect("kept");
    assert!(carries(&carried, &all));
    // The map moved against its partner, by a third of a cell or by a thousandth of a
    // radian: bent again.
    for nudge in [Se2::translation(0.017, 0.0), Se2::rotation(0.001)] {
        assert!(kept(&bend, &c.map, &(nudge * rigid), &[partner(&reference)]).is_none());
    }
    // Another grid, or other partners: bent again.
    let other = case(1f64.to_radians() / 10.0);
    assert!(kept(&bend, &other.map, &rigid, &[partner(&reference)]).is_none());
    assert!(kept(&bend, &c.map, &rigid, &[]).is_none());
    let stranger = Partner {
        map: &other.map,
        warp: &reference,
    };
    assert!(kept(&bend, &c.map, &rigid, &[stranger]).is_none());
    // A wrong placement takes nothing from a bend made at the right one.
    let wrong = Se2::translation(2.0, 0.0) * rigid;
    assert!(kept(&bend, &c.map, &wrong, &[partner(&reference)]).is_none());
}

#[test]
fn a_map_left_rigid_waits_longer_for_each_fit_that_leaves_it_rigid() {
    let c = case(0.0);
    let rigid = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let maps = [&c.world, &c.map];
    // `before`: the last round's bend and where the map was placed then.
    let round = |before: Option<&(Bend, Se2)>, estimate: &Estimate, may_wait: bool| {
        let before = [
            None,
            before.map(|(bend, rigid)| BentBefore {
                rigid: *rigid,
                bend,
                may_wait,
            }),
        ];
        let options = (BendOptions::default(), AlignOptions::default());
        bend_estimate(&maps, estimate, &before, &options.0, &options.1, 2)[1]
            .clone()
            .unwrap()
    };
    // Each round the map lies elsewhere on a circle of 0.4 cells about its fit, more than a
    // kept bend allows from any other round's, so no bend is kept as it stood.
    let mut seen = Vec::new();
    let mut last: Option<(Bend, Se2)> = None;
    for r in 0..8 {
        let at = f64::from(r) * std::f64::consts::FRAC_PI_4;
        let nudge = Se2::translation(0.02 * at.cos(), 0.02 * at.sin());
        let estimate = linked_estimate(&[Se2::identity(), nudge * rigid], &[(0, 1)]);
        let bend = round(last.as_ref(), &estimate, true);
        assert_eq!(bend.left_rigid, Some(Rigid::NoBetter), "{bend:?}");
        // Rigid where it is placed now, fitted or not.
        assert_eq!(bend.warp, Warp::rigid(nudge * rigid));
        seen.push((bend.origin, bend.rigid_streak));
        last = Some((bend, nudge * rigid));
    }
    use Origin::{Fitted, Waiting};
    assert_eq!(
        seen,
        [
            (Fitted, 1),
            (Waiting(1), 1),
            (Fitted, 2),
            (Waiting(1), 2),
            (Waiting(2), 2),
            (Fitted, 3),
            (Waiting(1), 3),
            (Waiting(2), 3),
        ]
    );
    // Standing still, it gets no later round: fitted at once.
    assert!(last.as_ref().unwrap().0.waits());
    let estimate = linked_estimate(&[Se2::identity(), rigid], &[(0, 1)]);
    let still = round(last.as_ref(), &estimate, false);
    assert_eq!((still.origin, still.rigid_streak), (Fitted, 4));
    assert!(!still.waits());
    // A partner it did not have when it was fitted: fitted at once.
    let (waiting, at) = last.unwrap();
    assert!(super::waiting(&waiting, &at, 1).is_some());
    assert!(super::waiting(&waiting, &at, 2).is_none());
    // A map that bent does not wait.
    let d = case(2f64.to_radians() / 10.0);
    let fit = rigid_fit(&known_points(d.map.grid(), 37), &d.truth);
    let bent = bend_case(&d, &fit);
    assert_eq!((bent.left_rigid, bent.rigid_streak), (None, 0), "{bent:?}");
    assert!(super::waiting(&bent, &fit, 1).is_none());
    assert_eq!(
        (0..6).map(rounds_to_wait).collect::<Vec<_>>(),
        [0, 1, 2, 4, 8, 8]
    );
}

#[test]
fn stiffness_keeps_a_rigid_map_rigid() {
    let c = case(0.0);
    let rigid = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let bend = bend_case(&c, &rigid);
    // Its pieces agree with the rigid placement: nothing to gain by bending.
    assert_eq!(bend.left_rigid, Some(Rigid::NoBetter), "{bend:?}");
    assert_eq!(bend.warp, Warp::rigid(rigid));
    assert!(bend.links > 10, "{bend:?}");
}

#[test]
fn a_wrong_rigid_placement_does_not_bend_into_agreement() {
    // Two metres off: beyond any piece's window and any drift, so no piece may pull it there.
    let c = case(1f64.to_radians() / 10.0);
    let right = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    for wrong in [
        Se2::translation(2.0, 0.0) * right,
        Se2::translation(0.0, -1.5) * right,
        // A symmetric floor turned half a turn is the case the rival check exists for.
        Se2::rotation(std::f64::consts::PI) * right,
    ] {
        let bend = bend_case(&c, &wrong);
        assert!(bend.left_rigid.is_some(), "{bend:?}");
        assert_eq!(bend.warp, Warp::rigid(wrong));
    }
}

#[test]
fn composition_through_the_warp_lays_walls_on_walls() {
    let c = case(2f64.to_radians() / 10.0);
    let rigid = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let bend = bend_case(&c, &rigid);
    let world = c.world.grid();
    let merged_with = |warp: Option<&Warp>| {
        compose(
            &[
                ComposeInput::rigid(world, Se2::identity()),
                ComposeInput {
                    grid: c.map.grid(),
                    merged_from_map: rigid,
                    warp,
                },
            ],
            &ComposeOptions::default(),
        )
        .unwrap()
    };
    // Walls of the merged map that are no wall of the world: doubled walls.
    let stray = |merged: &OccupancyGrid| {
        let g = merged.geometry();
        let w = g.width() as usize;
        merged
            .cells()
            .iter()
            .enumerate()
            .filter(|(_, v)| **v >= 65)
            .map(|(i, _)| g.cell_centre_m((i % w) as i64, (i / w) as i64))
            .filter(|p| {
                let near_wall = (-1..=1).any(|dx| {
                    (-1..=1).any(|dy| {
                        let q = *p + Vector2::new(f64::from(dx), f64::from(dy)) * 0.05;
                        world.value_at(q) == Some(OCCUPIED)
                    })
                });
                !near_wall
            })
            .count()
    };
    let (rigid_stray, bent_stray) = (
        stray(&merged_with(None)),
        stray(&merged_with(Some(&bend.warp))),
    );
    assert!(
        bent_stray * 10 < rigid_stray,
        "stray walls rigid {rigid_stray}, bent {bent_stray}"
    );
    // A rigid warp composes exactly as no warp.
    assert_eq!(merged_with(Some(&Warp::rigid(rigid))), merged_with(None));
}

fn elastic() -> AlignOptions {
    AlignOptions {
        elastic: Some(BendOptions::default()),
        ..AlignOptions::default()
    }
}

#[test]
fn a_map_bent_beyond_the_rigid_verdict_is_accepted_once_bent() {
    let c = case(2f64.to_radians() / 10.0);
    let rigid = crate::align::align_pair(&c.world, &c.map, None, &AlignOptions::default()).unwrap();
    assert!(
        !rigid.accepted(),
        "the rigid verdict refuses it: {:?}",
        rigid.verdict
    );
    let found = crate::align::align_pair(&c.world, &c.map, None, &elastic()).unwrap();
    assert!(
        found.accepted(),
        "{:?} {:?}",
        found.verdict,
        found.agreement
    );
    let placed = found.a_map_from_b_map.unwrap();
    let fit = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let off = rms_cells(&c.walls, |p| placed * p, &|p| fit * p, 0.05);
    // A bent map has no exact rigid placement: the best rigid fit is 5 cells RMS from the
    // truth here, and the verdict's refinement weighs the walls otherwise.
    assert!(off < 6.0, "{off:.2} cells from the best rigid fit");
    let bend = bend_case(&c, &placed);
    let after = rms_cells(&c.walls, |p| bend.warp.apply(p), &c.truth, 0.05);
    assert!(after < 1.0, "bent {after:.2} cells RMS");
}

#[test]
fn a_symmetric_floor_stays_ambiguous_however_its_pieces_bend() {
    // A floor and the same floor turned half a turn beside it: every placement of a map of it
    // has a twin turned by 180 degrees that fits as well.
    let half = floor(450, 440, 5);
    let g = GridGeometry::new(900, 440, 0.05, Se2::identity()).unwrap();
    let cells = (0..440u32)
        .flat_map(|r| (0..900u32).map(move |c| (c, r)))
        .map(|(c, r)| {
            if c < 450 {
                half.get(c, r).unwrap()
            } else {
                half.get(899 - c, 439 - r).unwrap()
            }
        })
        .collect();
    let world = OccupancyGrid::new(g, cells).unwrap();
    let truth = arc(
        se2(3.0, 2.0, 0.05),
        Point2::new(19.0, 9.5),
        1f64.to_radians() / 10.0,
    );
    let geometry = GridGeometry::new(900, 500, 0.05, se2(-3.0, -3.0, 0.0)).unwrap();
    let grid = bent_cut(&world, (2.0, 3.0, 43.0, 19.0), geometry, &truth);
    let opts = elastic();
    let (world, map) = (
        PreparedMap::new(world, &opts).unwrap(),
        PreparedMap::new(grid, &opts).unwrap(),
    );
    let found = crate::align::align_pair(&world, &map, None, &opts).unwrap();
    assert!(
        !found.accepted() || found.runner_up_ratio > 0.8,
        "a half turn of a symmetric floor must stay ambiguous: {:?} {:?}",
        found.verdict,
        found.a_map_from_b_map
    );
}

#[test]
fn a_map_bends_against_a_placed_map_it_overlaps_without_a_link() {
    // The bent strip (map 2) is placed through a small room 500 m off (map 1) and overlaps
    // the floor (map 0) without a link of its own to it: where the two overlap, the merged
    // map would show doubled walls, so the strip bends against the floor all the same.
    let c = case(2f64.to_radians() / 10.0);
    let rigid = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let before = rms_cells(&c.walls, |p| rigid * p, &c.truth, 0.05);
    let room =
        PreparedMap::new(crate::grid::walled_room(80, 60), &AlignOptions::default()).unwrap();
    let far = se2(500.0, 0.0, 0.0);
    let estimate = linked_estimate(&[Se2::identity(), far, rigid], &[(0, 1), (1, 2)]);
    let maps = [&c.world, &room, &c.map];
    let bends = bend_estimate(
        &maps,
        &estimate,
        &[],
        &BendOptions::default(),
        &AlignOptions::default(),
        2,
    );
    let strip = bends[2].as_ref().unwrap();
    assert_eq!(strip.left_rigid, None, "{strip:?}");
    let after = rms_cells(&c.walls, |p| strip.warp.apply(p), &c.truth, 0.05);
    assert!(
        after < 1.0 && before > 3.0,
        "bent {after:.2} cells RMS (rigid {before:.2}): {strip:?}"
    );
    // The room, far from both, has nothing to bend against.
    assert_eq!(bends[1].as_ref().unwrap().left_rigid, Some(Rigid::NoLinks));
}

#[test]
fn a_map_bends_against_the_placed_maps_bent_after_it_too() {
    // The bent strip (map 1) runs from the floor's west end (map 0) to its east end (map 2),
    // both rigid and placed exactly, and is bent first. Bent against the west end alone, its
    // east end carries on as the west end bends, away from map 2; bent against both, it meets
    // both, and map 2 stays where it is.
    let c = case(2f64.to_radians() / 10.0);
    let cut = |x0: f64, x1: f64| {
        let world = c.world.grid();
        let grid = bent_cut(world, (x0, 0.0, x1, 22.0), *world.geometry(), &|p| p);
        PreparedMap::new(grid, &AlignOptions::default()).unwrap()
    };
    let (west, east) = (cut(0.0, 15.0), cut(30.0, 45.0));
    let rigid = rigid_fit(&known_points(c.map.grid(), 37), &c.truth);
    let estimate = linked_estimate(
        &[Se2::identity(), rigid, Se2::identity()],
        &[(0, 1), (1, 2)],
    );
    let bends = bend_estimate(
        &[&west, &c.map, &east],
        &estimate,
        &[],
        &BendOptions::default(),
        &AlignOptions::default(),
        2,
    );
    let strip = bends[1].as_ref().unwrap();
    assert_eq!(strip.left_rigid, None, "{strip:?}");
    let rms = |walls: &[Point2<f64>], warp: &Warp, truth: &dyn Fn(Point2<f64>) -> Point2<f64>| {
        rms_cells(walls, |p| warp.apply(p), &truth, 0.05)
    };
    let before = rms_cells(&c.walls, |p| rigid * p, &c.truth, 0.05);
    let after = rms(&c.walls, &strip.warp, &c.truth);
    assert!(
        after < 1.0 && before > 3.0,
        "strip bent {after:.2} cells RMS (rigid {before:.2}): {strip:?}"
    );
    // The east end, exact, stays where it is.
    let end = bends[2].as_ref().unwrap();
    let east_walls = wall_points(east.grid());
    let moved = rms(&east_walls, &end.warp, &|p| p);
    assert!(moved < 1.0, "east end moved {moved:.2} cells RMS: {end:?}");
}

proptest::proptest! {
    #[test]
    fn a_piece_holds_the_cells_whose_nearest_node_it_is(
        (ox, oy, yaw) in (-30.0..30.0f64, -30.0..30.0f64, -3.2..3.2f64),
        (cols, rows) in (1usize..7, 1usize..7),
        cells in proptest::collection::vec((-300.0..1500.0f64, -300.0..1500.0f64), 1..200),
    ) {
        let lattice = Lattice {
            origin: Point2::new(ox, oy),
            spacing: 8.0,
            cols,
            rows,
        };
        let map_from_grid = se2(-ox, oy, yaw);
        let res = 0.05;
        for (x, y) in cells {
            let p = Point2::new(x, y);
            let nearest = lattice.nearest(map_from_grid * (p * res));
            for k in 0..lattice.len() {
                proptest::prop_assert_eq!(
                    lattice.holds(k, &map_from_grid, res)(&p),
                    k == nearest,
                    "cell {:?}, node {}", p, k
                );
            }
        }
    }
}
