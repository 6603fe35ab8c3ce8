use super::*;
use crate::geometry::se2;
use crate::grid::{FREE, GridGeometry, OCCUPIED};
use nalgebra::Point2;
use proptest::prelude::*;

fn grid(w: u32, h: u32, res: f64, origin: Se2, cells: Vec<i8>) -> OccupancyGrid {
    OccupancyGrid::new(GridGeometry::new(w, h, res, origin).unwrap(), cells).unwrap()
}

fn input(grid: &OccupancyGrid, merged_from_map: Se2) -> ComposeInput<'_> {
    ComposeInput::rigid(grid, merged_from_map)
}

/// A room: free inside, a wall ring with a doorway, a pillar, unknown outside.
fn room(w: u32, h: u32, res: f64, origin: Se2) -> OccupancyGrid {
    let mut g = OccupancyGrid::filled(GridGeometry::new(w, h, res, origin).unwrap(), UNKNOWN);
    for r in 2..h - 2 {
        for c in 2..w - 2 {
            let ring = r == 2 || c == 2 || r == h - 3 || c == w - 3;
            let door = r == 2 && (c > w / 2 && c < w / 2 + 4);
            let pillar = (c as i64 - w as i64 / 3).abs() < 2 && (r as i64 - h as i64 / 3).abs() < 3;
            let v = if (ring && !door) || pillar {
                OCCUPIED
            } else {
                FREE
            };
            g.set(c, r, v);
        }
    }
    g
}

#[test]
fn one_map_alone_is_reproduced_exactly() {
    let mut map = room(40, 30, 0.05, se2(-3.2, 1.7, 0.4));
    map.set(10, 10, 37); // a grey value survives too
    let out = compose(&[input(&map, Se2::identity())], &ComposeOptions::default()).unwrap();
    // Same resolution and axes, and every output cell sits on an input cell.
    let (g_in, g_out) = (map.geometry(), out.geometry());
    assert_eq!(g_out.res_m_per_cell(), 0.05);
    let rot_err = g_in
        .map_from_grid()
        .rotation
        .angle_to(&g_out.map_from_grid().rotation);
    assert!(rot_err.abs() < 1e-12);
    let known = map.known_bounds().unwrap();
    assert_eq!(
        (out.width(), out.height()),
        (known.width + 2, known.height + 2)
    );
    for r in 0..out.height() {
        for c in 0..out.width() {
            let centre = g_out.cell_centre_m(i64::from(c), i64::from(r));
            let (ci, ri) = g_in.cell_of(centre).unwrap();
            let back = g_in.cell_centre_m(i64::from(ci), i64::from(ri));
            assert!((back - centre).norm() < 1e-9);
            assert_eq!(out.get(c, r), map.get(ci, ri), "cell ({c}, {r})");
        }
    }
    // The known part, cropped out of both, is identical.
    let inner = CellRect {
        col: 1,
        row: 1,
        width: known.width,
        height: known.height,
    };
    assert_eq!(
        out.crop(inner).unwrap().cells(),
        map.crop(known).unwrap().cells()
    );
}

#[test]
fn moved_copy_lands_on_the_original() {
    // B is A seen from another map frame; composing B with the inverse transform must put
    // its walls back on A's walls.
    let a = room(80, 60, 0.05, se2(-1.0, -0.5, 0.0));
    let b_from_a = se2(2.3, -1.1, 0.7);
    let b_geometry = GridGeometry::new(110, 110, 0.05, se2(-2.0, -2.0, 0.0)).unwrap();
    let b = a.resample_nearest(b_geometry, &b_from_a);
    assert!(b.census().occupied > 100);
    let out = compose(
        &[input(&a, Se2::identity()), input(&b, b_from_a.inverse())],
        &ComposeOptions::default(),
    )
    .unwrap();
    let (mut walls, mut lost) = (0, 0);
    for r in 0..a.height() {
        for c in 0..a.width() {
            let centre = a.geometry().cell_centre_m(i64::from(c), i64::from(r));
            match (a.get(c, r), out.value_at(centre)) {
                (Some(OCCUPIED), Some(v)) if v >= 65 => walls += 1,
                (Some(OCCUPIED), _) => lost += 1,
                (Some(FREE), v) => assert!(v.is_some_and(|v| v != UNKNOWN)),
                _ => {}
            }
        }
    }
    assert_eq!(lost, 0);
    // Walls are not doubled: nearest resampling twice thickens them a little at most.
    let occupied = out.census().occupied;
    assert!(
        occupied >= walls && occupied < walls * 13 / 10,
        "{occupied} vs {walls}"
    );
}

/// Fuses values cell by cell: two 2x1 maps on the same cells, the second cell known by the
/// first map only so the extent never collapses.
fn fused(a: i8, b: i8) -> i8 {
    let origin = se2(0.3, 0.2, 0.1);
    let ga = grid(2, 1, 0.1, origin, vec![a, FREE]);
    let gb = grid(2, 1, 0.1, origin, vec![b, UNKNOWN]);
    let inputs = [input(&ga, Se2::identity()), input(&gb, Se2::identity())];
    let out = compose(&inputs, &ComposeOptions::default()).unwrap();
    out.value_at(ga.geometry().cell_centre_m(0, 0)).unwrap()
}

#[test]
fn fusion_rules() {
    let check = |a: i8, b: i8, ok: &dyn Fn(i8) -> bool, why: &str| {
        let (ab, ba) = (fused(a, b), fused(b, a));
        assert_eq!(ab, ba, "{a} + {b} depends on order");
        assert!(ok(ab), "{a} + {b} = {ab}: expected {why}");
    };
    check(FREE, FREE, &|v| v == FREE, "free");
    check(OCCUPIED, OCCUPIED, &|v| v == OCCUPIED, "occupied");
    check(OCCUPIED, FREE, &|v| v >= 65, "still a wall");
    check(UNKNOWN, FREE, &|v| v == FREE, "free");
    check(UNKNOWN, OCCUPIED, &|v| v == OCCUPIED, "occupied");
    check(UNKNOWN, 37, &|v| v == 37, "the known value");
    check(UNKNOWN, UNKNOWN, &|v| v == UNKNOWN, "unknown");
    check(50, 37, &|v| v == 37, "50 is no evidence");
    check(50, 80, &|v| v == 80, "50 is no evidence");
    check(70, 70, &|v| v > 70 && v < 100, "more sure of occupied");
    check(30, 30, &|v| v < 30 && v > 0, "more sure of free");
    check(
        20,
        80,
        &|v| v > 50 && v < 80,
        "in between, leaning occupied",
    );
    // Exact figures for the defaults (documented in the module docs).
    assert_eq!(fused(OCCUPIED, FREE), 84);
    // Two frees against one wall: uncertain, neither free nor a wall.
    let origin = se2(0.0, 0.0, 0.0);
    let maps = [FREE, FREE, OCCUPIED].map(|v| grid(1, 1, 0.1, origin, vec![v]));
    let inputs: Vec<_> = maps.iter().map(|m| input(m, Se2::identity())).collect();
    let out = compose(&inputs, &ComposeOptions::default()).unwrap();
    assert_eq!(out.get(1, 1), Some(34));
}

#[test]
fn single_values_round_trip() {
    for v in 0..=100 {
        assert_eq!(fused(v, UNKNOWN), v);
        let table = LogOdds::new(&ComposeOptions::default()).unwrap();
        assert_eq!(table.value(table.of(v)), v);
    }
}

#[test]
fn different_resolutions_merge_at_the_finest() {
    // A coarse map first (it is the reference), a fine one second.
    let coarse = grid(
        2,
        2,
        0.1,
        se2(1.0, 1.0, 0.0),
        vec![OCCUPIED, FREE, FREE, FREE],
    );
    let fine = grid(2, 1, 0.05, se2(1.2, 1.0, 0.0), vec![OCCUPIED, FREE]);
    let inputs = [
        input(&coarse, Se2::identity()),
        input(&fine, Se2::identity()),
    ];
    let out = compose(&inputs, &ComposeOptions::default()).unwrap();
    assert_eq!(out.geometry().res_m_per_cell(), 0.05);
    // Coarse cells split into 2x2 fine cells on the coarse lattice; the fine map adds cells.
    let at = |x: f64, y: f64| out.value_at(Point2::new(x, y));
    for (x, y) in [(1.025, 1.025), (1.075, 1.075)] {
        assert_eq!(at(x, y), Some(OCCUPIED));
    }
    assert_eq!(at(1.125, 1.025), Some(FREE));
    assert_eq!(at(1.225, 1.025), Some(OCCUPIED));
    assert_eq!(at(1.275, 1.025), Some(FREE));
    assert_eq!(at(1.225, 1.075), Some(UNKNOWN));
    let corner = out.geometry().cell_centre_m(1, 1);
    assert!(
        (corner - Point2::new(1.025, 1.025)).norm() < 1e-9,
        "{corner}"
    );
}

#[test]
fn absurd_extent_is_an_error() {
    let a = room(20, 20, 0.05, Se2::identity());
    let inputs = [input(&a, Se2::identity()), input(&a, se2(1e9, 0.0, 0.0))];
    let err = compose(&inputs, &ComposeOptions::default()).unwrap_err();
    assert!(matches!(err, ComposeError::TooLarge { .. }), "{err}");
    assert!(
        err.to_string().contains("over the limit of 67108864"),
        "{err}"
    );
    let nan = [input(&a, se2(f64::NAN, 0.0, 0.0))];
    assert_eq!(
        compose(&nan, &ComposeOptions::default()),
        Err(ComposeError::NonFiniteTransform { index: 0 })
    );
}

#[test]
fn degenerate_inputs() {
    assert_eq!(
        compose(&[], &ComposeOptions::default()),
        Err(ComposeError::NoInputs)
    );
    let blank = OccupancyGrid::filled(
        GridGeometry::new(5, 5, 0.05, Se2::identity()).unwrap(),
        UNKNOWN,
    );
    let out = compose(
        &[input(&blank, Se2::identity())],
        &ComposeOptions::default(),
    )
    .unwrap();
    assert!(out.geometry().is_empty());
    let bad = ComposeOptions {
        p_free_clamp: 0.6,
        ..ComposeOptions::default()
    };
    assert!(matches!(
        compose(&[input(&blank, Se2::identity())], &bad),
        Err(ComposeError::BadClamps { .. })
    ));
}

proptest! {
    #[test]
    fn one_moved_map_keeps_its_cells(w in 1u32..15, h in 1u32..15, seed in any::<u64>(),
                                     x in -50.0..50.0f64, y in -50.0..50.0f64,
                                     th in -3.1..3.1f64, ox in -5.0..5.0f64, oth in -3.1..3.1f64) {
        // The lattice follows the reference grid's axes, so a lone map keeps its cells
        // wherever it is put.
        let cells: Vec<i8> = (0..w * h)
            .map(|i| ((u64::from(i).wrapping_mul(seed | 1) >> 7) % 102) as i8 - 1)
            .collect();
        let map = grid(w, h, 0.05, se2(ox, 0.3, oth), cells);
        let merged_from_map = se2(x, y, th);
        let out = compose(&[input(&map, merged_from_map)], &ComposeOptions::default()).unwrap();
        for r in 0..h {
            for c in 0..w {
                let centre = merged_from_map * map.geometry().cell_centre_m(i64::from(c), i64::from(r));
                let v = map.get(c, r).unwrap();
                let got = out.value_at(centre);
                prop_assert!(got == Some(v) || (v == UNKNOWN && got.is_none()), "{:?} vs {}", got, v);
            }
        }
        prop_assert_eq!(out.census().occupied, map.census().occupied);
        prop_assert_eq!(out.census().free, map.census().free);
    }
}

#[test]
fn eight_large_maps_compose() {
    // Timing is printed, never asserted (run with --release -- --nocapture to see it).
    let base = room(1000, 1000, 0.05, Se2::identity());
    let poses: Vec<Se2> = (0..8)
        .map(|k| {
            let k = f64::from(k);
            se2(20.0 * (k * 0.9).cos(), 20.0 * (k * 0.9).sin(), 0.7 * k)
        })
        .collect();
    let inputs: Vec<_> = poses.iter().map(|t| input(&base, *t)).collect();
    let started = std::time::Instant::now();
    let out = compose(&inputs, &ComposeOptions::default()).unwrap();
    let elapsed = started.elapsed();
    println!(
        "composed 8 maps of 1000x1000 into {}x{} in {:.1} ms",
        out.width(),
        out.height(),
        elapsed.as_secs_f64() * 1e3
    );
    assert!(out.census().occupied > base.census().occupied);
}

/// One step of a compositor's life: the maps it is given this time.
#[derive(Clone, Debug)]
struct Present {
    /// (id, revision, which map, transform) per input; the first is the reference.
    inputs: Vec<(u64, u64, usize, Se2)>,
}

/// Updates `compositor` with `items` and checks the result against a fresh composition
/// (`what` names the step in a failure).
fn update_like_fresh(compositor: &mut Compositor, items: &[ComposeItem<'_>], what: &str) {
    let plain: Vec<ComposeInput<'_>> = items.iter().map(|i| i.input).collect();
    let fresh = compose(&plain, &ComposeOptions::default()).unwrap();
    let again = compositor.update(items).unwrap();
    assert_eq!(again.geometry(), fresh.geometry(), "{what}");
    assert_eq!(again.cells(), fresh.cells(), "{what}");
}

fn check_incremental(maps: &[OccupancyGrid], steps: &[Present], slack: u32) {
    let options = ComposeOptions::default();
    let mut compositor = Compositor::new(options, slack).unwrap();
    for (k, step) in steps.iter().enumerate() {
        let items: Vec<ComposeItem<'_>> = step
            .inputs
            .iter()
            .map(|&(id, revision, m, t)| ComposeItem {
                id,
                revision,
                input: input(&maps[m], t),
            })
            .collect();
        update_like_fresh(&mut compositor, &items, &format!("step {k}"));
    }
}

#[test]
fn a_compositor_gives_what_a_fresh_composition_gives() {
    let small = room(40, 30, 0.05, se2(0.0, 0.0, 0.0));
    let grown = room(60, 45, 0.05, se2(0.0, 0.0, 0.0));
    let other = room(50, 50, 0.05, se2(-1.0, 0.5, 0.3));
    let maps = [small, grown, other];
    let at = |x: f64, y: f64, th: f64| se2(x, y, th);
    let steps = [
        // One map, then a peer arrives.
        Present {
            inputs: vec![(0, 1, 0, Se2::identity())],
        },
        Present {
            inputs: vec![(0, 1, 0, Se2::identity()), (7, 1, 2, at(0.5, 0.2, 0.4))],
        },
        // The peer's map grows (new revision) and is placed slightly differently.
        Present {
            inputs: vec![(0, 1, 0, Se2::identity()), (7, 2, 0, at(0.6, 0.2, 0.41))],
        },
        // My own map grows past the canvas; a third map arrives far away.
        Present {
            inputs: vec![
                (0, 2, 1, Se2::identity()),
                (7, 2, 0, at(0.6, 0.2, 0.41)),
                (9, 1, 2, at(-6.0, 4.0, -1.2)),
            ],
        },
        // The peer leaves the merge; the reference map moves (everything is redone).
        Present {
            inputs: vec![(0, 2, 1, Se2::identity()), (9, 1, 2, at(-6.0, 4.0, -1.2))],
        },
        Present {
            inputs: vec![(0, 2, 1, at(0.1, 0.0, 0.0)), (9, 1, 2, at(-6.0, 4.0, -1.2))],
        },
        // Nothing changes.
        Present {
            inputs: vec![(0, 2, 1, at(0.1, 0.0, 0.0)), (9, 1, 2, at(-6.0, 4.0, -1.2))],
        },
    ];
    for slack in [0, 16, 200] {
        check_incremental(&maps, &steps, slack);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn compositor_updates_match_fresh_compositions(
        ops in prop::collection::vec((0u64..4, any::<bool>(), 0usize..3, -2.0f64..2.0, -2.0f64..2.0, -3.2f64..3.2), 1..8),
        slack in 0u32..40,
    ) {
        let maps = [
            room(20, 16, 0.05, se2(0.0, 0.0, 0.0)),
            room(24, 30, 0.05, se2(0.3, -0.2, 0.5)),
            room(12, 12, 0.1, se2(-0.5, 0.5, -0.7)),
        ];
        // Each op replaces or adds one input (by id); id 0 is always the reference, first.
        let mut current: Vec<(u64, u64, usize, Se2)> = vec![(0, 0, 0, Se2::identity())];
        let mut steps = vec![Present { inputs: current.clone() }];
        for (step, (id, leave, m, x, y, th)) in ops.into_iter().enumerate() {
            // A new revision whenever the cells may differ (the compositor's contract).
            let entry = (id, step as u64 + 1, m, se2(x, y, th));
            match current.iter().position(|e| e.0 == id) {
                Some(k) if id != 0 && leave => { current.remove(k); }
                Some(k) => current[k] = entry,
                None => current.push(entry),
            }
            steps.push(Present { inputs: current.clone() });
        }
        check_incremental(&maps, &steps, slack);
    }
}

#[test]
fn one_changed_map_among_nine_is_recomposed_quickly() {
    // Timing is printed, never asserted (run with --release -- --nocapture to see it).
    let base = room(1000, 1000, 0.05, Se2::identity());
    let grown = room(1000, 1000, 0.05, se2(0.05, 0.0, 0.0));
    let poses: Vec<Se2> = (0..9)
        .map(|k| {
            let k = f64::from(k);
            se2(10.0 * (k * 0.9).cos(), 10.0 * (k * 0.9).sin(), 0.7 * k)
        })
        .collect();
    fn items<'a>(
        poses: &[Se2],
        base: &'a OccupancyGrid,
        last: &'a OccupancyGrid,
        revision: u64,
    ) -> Vec<ComposeItem<'a>> {
        poses
            .iter()
            .enumerate()
            .map(|(k, t)| ComposeItem {
                id: k as u64,
                revision: if k == 8 { revision } else { 0 },
                input: input(if k == 8 { last } else { base }, *t),
            })
            .collect()
    }
    let mut compositor = Compositor::new(ComposeOptions::default(), 64).unwrap();
    let first = std::time::Instant::now();
    compositor.update(&items(&poses, &base, &base, 0)).unwrap();
    let t_full = first.elapsed();
    let again = std::time::Instant::now();
    let out = compositor.update(&items(&poses, &base, &grown, 1)).unwrap();
    let t_one = again.elapsed();
    println!(
        "9 maps of 1000x1000: full {:.1} ms, one changed {:.1} ms",
        t_full.as_secs_f64() * 1e3,
        t_one.as_secs_f64() * 1e3
    );
    assert!(out.census().occupied > base.census().occupied);
}

/// `grid` with unknown cells added on each side (`[left, bottom, right, top]`): the same cells
/// on the same lattice, as a growing SLAM map is exported.
fn extended(grid: &OccupancyGrid, [left, bottom, right, top]: [u32; 4]) -> OccupancyGrid {
    let g = grid.geometry();
    let res = g.res_m_per_cell();
    let (w, h) = (g.width() + left + right, g.height() + bottom + top);
    let origin =
        g.map_from_grid() * Se2::translation(-f64::from(left) * res, -f64::from(bottom) * res);
    let mut out = OccupancyGrid::filled(GridGeometry::new(w, h, res, origin).unwrap(), UNKNOWN);
    for r in 0..g.height() {
        for c in 0..g.width() {
            out.set(c + left, r + bottom, grid.get(c, r).unwrap());
        }
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn patched_revisions_match_fresh_compositions(
        edits in prop::collection::vec(
            (0usize..3, prop::array::uniform4(0u32..4), (0u32..40, 0u32..40, 1u32..14, 1u32..14), -1i8..=100, any::<bool>()),
            1..10,
        ),
        peer_at in (-1.5f64..1.5, -1.5f64..1.5, -3.2f64..3.2),
        slack in 0u32..24,
    ) {
        // A rotated reference, a peer on its own lattice and a coarser one, all growing and
        // changing in patches, as robots' maps do between revisions.
        let mut maps = [
            room(30, 24, 0.05, se2(0.1, -0.2, 0.3)),
            room(26, 20, 0.05, se2(0.2, 0.1, -0.4)),
            room(14, 12, 0.1, se2(-0.6, 0.3, 1.1)),
        ];
        let mut revisions = [0u64; 3];
        let mut places = [Se2::identity(), se2(peer_at.0, peer_at.1, peer_at.2), se2(0.4, -0.3, 2.0)];
        let options = ComposeOptions::default();
        let mut compositor = Compositor::new(options, slack).unwrap();
        let steps = edits.into_iter().map(Some).chain([None]);
        for (step, edit) in steps.enumerate() {
            let items: Vec<ComposeItem<'_>> = (0..3)
                .map(|k| ComposeItem { id: k as u64, revision: revisions[k], input: input(&maps[k], places[k]) })
                .collect();
            let plain: Vec<ComposeInput<'_>> = items.iter().map(|i| i.input).collect();
            let fresh = compose(&plain, &options).unwrap();
            let again = compositor.update(&items).unwrap();
            prop_assert_eq!(again.geometry(), fresh.geometry(), "step {}", step);
            prop_assert_eq!(again.cells(), fresh.cells(), "step {}", step);
            let Some((m, grow, (c, r, w, h), v, moved)) = edit else {
                break;
            };
            // The next revision of map `m`: grown, then a rectangle set to `v`.
            let mut next = extended(&maps[m], grow);
            for rr in r..(r + h).min(next.height()) {
                for cc in c..(c + w).min(next.width()) {
                    next.set(cc, rr, v);
                }
            }
            maps[m] = next;
            revisions[m] += 1;
            // Now and then a peer is placed anew (resampled afresh).
            if moved && m != 0 {
                places[m] *= se2(0.01, 0.0, 0.002);
            }
        }
    }
}

#[test]
fn a_grown_map_at_the_same_place_is_patched_not_resampled() {
    let mut maps = vec![
        room(40, 30, 0.05, se2(0.1, -0.2, 0.3)),
        room(36, 28, 0.05, se2(0.2, 0.1, -0.4)),
    ];
    let places = [Se2::identity(), se2(0.7, -0.4, 1.9)];
    let options = ComposeOptions::default();
    let mut compositor = Compositor::new(options, 64).unwrap();
    let mut check = |maps: &[OccupancyGrid], revision: u64| {
        let items: Vec<ComposeItem<'_>> = (0..2)
            .map(|k| ComposeItem {
                id: k as u64,
                revision,
                input: input(&maps[k], places[k]),
            })
            .collect();
        update_like_fresh(&mut compositor, &items, &format!("revision {revision}"));
        compositor.patched()
    };
    assert_eq!(check(&maps, 0), 0);
    // Both maps grow by a few cells to the lower left (their origins move by whole cells,
    // the reference's lattice with it) and see a new wall in a corner.
    for map in &mut maps {
        *map = extended(map, [3, 2, 1, 0]);
        for c in 0..6 {
            map.set(c, 1, OCCUPIED);
        }
    }
    assert_eq!(check(&maps, 1), 2, "both maps patched in place");
    // Cells known before and unknown now are taken out too.
    for c in 10..20 {
        maps[1].set(c, 10, UNKNOWN);
    }
    assert_eq!(check(&maps, 2), 4);
    // Growing past the canvas's slack (64 cells) widens the canvas and keeps the layers.
    for map in &mut maps {
        *map = extended(map, [70, 0, 0, 80]);
        map.set(1, 1, OCCUPIED);
    }
    assert_eq!(check(&maps, 3), 6, "both maps patched on a wider canvas");
}

#[test]
fn a_map_that_knew_nothing_is_patched_when_it_learns_something() {
    let reference = room(30, 24, 0.05, se2(0.1, -0.2, 0.3));
    let blank = OccupancyGrid::filled(
        GridGeometry::new(20, 20, 0.05, se2(0.5, 0.3, -0.4)).unwrap(),
        UNKNOWN,
    );
    let mut later = blank.clone();
    for c in 12..18 {
        later.set(c, 15, OCCUPIED);
        later.set(c, 14, FREE);
    }
    let place = se2(0.3, -0.2, 0.7);
    let options = ComposeOptions::default();
    let mut compositor = Compositor::new(options, 16).unwrap();
    for (revision, peer) in [(0, &blank), (1, &later)] {
        let items = [
            ComposeItem {
                id: 0,
                revision: 0,
                input: input(&reference, Se2::identity()),
            },
            ComposeItem {
                id: 1,
                revision,
                input: input(peer, place),
            },
        ];
        update_like_fresh(&mut compositor, &items, &format!("revision {revision}"));
    }
    assert_eq!(compositor.patched(), 1);
}

/// A warp over `grid`'s frame that bends it a little along x (nodes 2 m apart).
fn gentle_warp(base: Se2, bend: f64) -> Warp {
    let nodes = (0..3)
        .flat_map(|r| {
            (0..4).map(move |c| {
                let k = f64::from(c);
                base * se2(
                    0.01 * k * k * bend,
                    0.02 * k * bend + 0.005 * f64::from(r),
                    0.01 * k * bend,
                )
            })
        })
        .collect();
    Warp::new(Point2::new(0.0, 0.0), 2.0, (4, 3), nodes).unwrap()
}

#[test]
fn composition_through_a_warp_follows_it_and_updates_like_fresh() {
    let reference = room(60, 45, 0.05, se2(0.0, 0.0, 0.0));
    let small = room(80, 50, 0.05, se2(0.0, 0.0, 0.0));
    let mut grown = room(100, 60, 0.05, se2(0.0, 0.0, 0.0));
    grown.set(50, 30, OCCUPIED);
    let base = se2(1.0, 0.5, 0.2);
    let (w1, w2) = (gentle_warp(base, 1.0), gentle_warp(base, 1.5));
    // A wall cell lands where the warp carries it.
    let out = compose(
        &[ComposeInput {
            grid: &grown,
            merged_from_map: base,
            warp: Some(&w2),
        }],
        &ComposeOptions::default(),
    )
    .unwrap();
    let centre = grown.geometry().cell_centre_m(50, 30);
    assert_eq!(out.value_at(w2.apply(centre)), Some(OCCUPIED));
    assert_ne!(out.value_at(base * centre), Some(OCCUPIED));
    // A compositor fed the same warps, new warps and new revisions gives a fresh composition.
    let mut compositor = Compositor::new(ComposeOptions::default(), 8).unwrap();
    let item = |id, revision, grid, merged_from_map, warp| ComposeItem {
        id,
        revision,
        input: ComposeInput {
            grid,
            merged_from_map,
            warp,
        },
    };
    let r = item(0, 1, &reference, se2(0.0, 0.0, 0.0), None);
    let steps: [Vec<ComposeItem<'_>>; 4] = [
        vec![r, item(1, 1, &small, base, Some(&w1))],
        vec![r, item(1, 1, &small, base, Some(&w1))],
        vec![r, item(1, 1, &small, base, Some(&w2))],
        vec![r, item(1, 2, &grown, base, Some(&w2))],
    ];
    for (k, items) in steps.iter().enumerate() {
        update_like_fresh(&mut compositor, items, &format!("step {k}"));
    }
}

#[test]
fn a_warped_map_is_read_where_the_warps_inverse_puts_each_cell() {
    // Each input cell's value tells it from its neighbours (steps of 1 and 23 modulo 97).
    let (w, h) = (120u32, 90u32);
    let cells = (0..w * h).map(|k| (k % 97) as i8).collect();
    let map = grid(w, h, 0.05, se2(0.0, 0.0, 0.0), cells);
    let base = se2(1.0, 0.5, 0.2);
    let warp = gentle_warp(base, 1.5);
    let input = ComposeInput {
        grid: &map,
        merged_from_map: base,
        warp: Some(&warp),
    };
    let out = GridGeometry::new(200, 160, 0.05, se2(-1.0, -1.0, 0.0)).unwrap();
    let all = crate::grid::CellRect {
        col: 0,
        row: 0,
        width: w,
        height: h,
    };
    let mut read = std::collections::HashMap::new();
    super::sample::sample(&input, all, &out, |r, c, v| {
        read.insert((c, r), v);
    });
    let grid_from_map = map.geometry().map_from_grid().inverse();
    let (mut checked, mut on_edges) = (0, 0);
    for r in 0..out.height() as usize {
        for c in 0..out.width() as usize {
            let q =
                out.map_from_grid() * Point2::new((c as f64 + 0.5) * 0.05, (r as f64 + 0.5) * 0.05);
            let p = (grid_from_map * warp.invert(q)) / 0.05;
            // Within a hundredth of a cell of an input cell's edge, either side is right.
            let (fx, fy) = (p.x - p.x.floor(), p.y - p.y.floor());
            if fx.min(1.0 - fx).min(fy).min(1.0 - fy) < 0.01 {
                on_edges += 1;
                continue;
            }
            checked += 1;
            let inside = p.x >= 0.0 && p.y >= 0.0 && p.x < f64::from(w) && p.y < f64::from(h);
            let expected = inside.then(|| map.cells()[p.y as usize * w as usize + p.x as usize]);
            assert_eq!(
                read.get(&(c, r)).copied(),
                expected,
                "output cell ({c}, {r})"
            );
        }
    }
    assert!(
        checked > 20 * on_edges,
        "{checked} checked, {on_edges} on edges"
    );
}
