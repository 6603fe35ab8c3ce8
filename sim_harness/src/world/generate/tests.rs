use super::*;
use crate::world::OUTSIDE;
use std::collections::VecDeque;

fn free_cells(w: &World) -> usize {
    w.grid().cells().iter().filter(|v| **v == FREE).count()
}

/// Every free cell is reachable from the start, the start is free, and nothing but the three
/// world values appears.
fn assert_connected(world: &World, what: &str) {
    assert!(world.is_free(world.start_m()), "{what}: start not free");
    assert_eq!(
        world.reachable_cells(),
        free_cells(world),
        "{what}: unreachable free cells"
    );
    assert!(
        world
            .grid()
            .cells()
            .iter()
            .all(|v| [FREE, WALL, OUTSIDE].contains(v)),
        "{what}"
    );
}

/// Every wall cell lies in a row or column run of at least `t` wall cells, and no two free
/// cells touch only by a corner between two walls (a leak a beam could slip through).
fn assert_walls_thick(world: &World, t: usize, what: &str) {
    let g = world.grid();
    let (w, h) = (g.width() as usize, g.height() as usize);
    let c = g.cells();
    let wall = |x: usize, y: usize| c[y * w + x] == WALL;
    let run = |x: usize, y: usize, dx: i64, dy: i64| {
        let mut n = 0;
        let (mut i, mut j) = (x as i64 + dx, y as i64 + dy);
        while i >= 0
            && j >= 0
            && (i as usize) < w
            && (j as usize) < h
            && wall(i as usize, j as usize)
        {
            n += 1;
            i += dx;
            j += dy;
        }
        n
    };
    for y in 0..h {
        for x in 0..w {
            if !wall(x, y) {
                continue;
            }
            let across_x = 1 + run(x, y, 1, 0) + run(x, y, -1, 0);
            let across_y = 1 + run(x, y, 0, 1) + run(x, y, 0, -1);
            assert!(
                across_x >= t || across_y >= t,
                "{what}: thin wall at ({x}, {y})"
            );
        }
    }
    for y in 0..h - 1 {
        for x in 0..w - 1 {
            let (a, b, cc, d) = (
                wall(x, y),
                wall(x + 1, y),
                wall(x, y + 1),
                wall(x + 1, y + 1),
            );
            let diagonal_only = (a && d && !b && !cc) || (b && cc && !a && !d);
            assert!(!diagonal_only, "{what}: corner leak at ({x}, {y})");
        }
    }
}

/// Largest bounding-box side, in metres, of an 8-connected non-free component that does not
/// touch the grid's edge: a loop in the free space goes around it.
fn largest_island_m(world: &World) -> f64 {
    let g = world.grid();
    let (w, h) = (g.width() as usize, g.height() as usize);
    let c = g.cells();
    let mut seen = vec![false; c.len()];
    let mut best = 0usize;
    for s in 0..c.len() {
        if c[s] == FREE || seen[s] {
            continue;
        }
        seen[s] = true;
        let mut queue = VecDeque::from([s]);
        let (mut x0, mut y0, mut x1, mut y1, mut edge) = (w, h, 0, 0, false);
        while let Some(i) = queue.pop_front() {
            let (x, y) = (i % w, i / w);
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            edge |= x == 0 || y == 0 || x + 1 == w || y + 1 == h;
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if !seen[j] && c[j] != FREE {
                        seen[j] = true;
                        queue.push_back(j);
                    }
                }
            }
        }
        if !edge {
            best = best.max((x1 - x0 + 1).max(y1 - y0 + 1));
        }
    }
    best as f64 * world.res_m_per_cell()
}

#[test]
fn worlds_of_every_size_are_connected_with_thick_walls_and_loops() {
    for (w_m, h_m, seeds) in [
        (10.0, 10.0, 0..6),
        (30.0, 20.0, 0..6),
        (12.0, 40.0, 0..3),
        (50.0, 50.0, 0..2),
    ] {
        for seed in seeds {
            let what = format!("{w_m}x{h_m} seed {seed}");
            let world = generate(&WorldSpec::new(w_m, h_m, seed)).unwrap();
            assert_eq!(world.grid().width(), (w_m / 0.05) as u32, "{what}");
            assert_eq!(world.grid().height(), (h_m / 0.05) as u32, "{what}");
            assert_connected(&world, &what);
            assert_walls_thick(&world, 3, &what);
            // Larger than clutter (at most 1.2 m) and at least the 2 m between two doors.
            assert!(largest_island_m(&world) >= 2.0, "{what}: no loop");
            assert!(
                world.disc_is_free(world.start_m(), 0.5),
                "{what}: start is cramped"
            );
        }
    }
}

#[test]
fn a_hundred_metre_floor_is_connected() {
    let world = generate(&WorldSpec::new(100.0, 100.0, 3)).unwrap();
    assert_connected(&world, "100x100");
    assert!(largest_island_m(&world) >= 2.0);
    // Mostly rooms and corridors, not walls: walls take well under a fifth of the floor.
    let share = world.free_area_m2() / 10_000.0;
    assert!((0.8..0.97).contains(&share), "{share}");
}

#[test]
fn the_office_has_rooms_corridors_and_clutter() {
    let world = generate(&WorldSpec::office(1)).unwrap();
    assert_eq!((world.grid().width(), world.grid().height()), (600, 400));
    assert_connected(&world, "office");
    let area = world.free_area_m2();
    assert!((450.0..590.0).contains(&area), "{area}");
    // The start is in the first corridor: free for 0.8 m either side across it.
    assert!(world.disc_is_free(world.start_m(), 0.8));
    // Clutter: islands smaller than 1.3 m that are not the big loops.
    let mut spec = WorldSpec::office(1);
    spec.clutter_per_100_m2 = 0.0;
    let bare = generate(&spec).unwrap();
    assert!(bare.free_area_m2() > area + 1.0, "clutter takes some floor");
}

#[test]
fn same_seed_same_world_other_seed_other_world() {
    let a = generate(&WorldSpec::office(5)).unwrap();
    let b = generate(&WorldSpec::office(5)).unwrap();
    let c = generate(&WorldSpec::office(6)).unwrap();
    assert_eq!(a.grid(), b.grid());
    assert_eq!(a.start_m(), b.start_m());
    assert_ne!(a.grid(), c.grid());
}

#[test]
fn a_single_room_has_no_inner_walls() {
    let world = generate(&WorldSpec::single_room(10.0, 2)).unwrap();
    assert_connected(&world, "room");
    // Interior 9.7 m square less a few pieces of clutter.
    let area = world.free_area_m2();
    assert!((85.0..=9.7 * 9.7 + 1e-6).contains(&area), "{area}");
}

#[test]
fn thin_walls_still_hold() {
    let mut spec = WorldSpec::new(30.0, 20.0, 9);
    spec.wall_thickness_m = 0.05;
    let world = generate(&spec).unwrap();
    assert_connected(&world, "thin");
    assert_walls_thick(&world, 1, "thin");
}

#[test]
fn bad_specs_are_refused() {
    type Edit = fn(&mut WorldSpec);
    let cases: [(&str, Edit); 5] = [
        ("too small", |s| s.width_m = 2.0),
        ("zero resolution", |s| s.res_m_per_cell = 0.0),
        ("huge", |s| s.height_m = 1000.0),
        ("door wider than a room", |s| s.door_width_m = 3.0),
        ("negative clutter", |s| s.clutter_per_100_m2 = -1.0),
    ];
    for (what, break_it) in cases {
        let mut spec = WorldSpec::office(0);
        break_it(&mut spec);
        assert!(
            matches!(generate(&spec), Err(WorldError::BadSpec(_))),
            "{what}"
        );
    }
}
