use super::*;
use crate::world::{FREE, WorldSpec, generate};
use engine::geometry::se2;
use engine::grid::{GridGeometry, OccupancyGrid};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

const RES: f64 = 0.05;

/// A world of `w` x `h` cells of 5 cm, free inside, with `wall` cells of wall at the border,
/// after `edit` has had its say; placed by `map_from_grid`.
fn world(
    w: u32,
    h: u32,
    wall: u32,
    map_from_grid: Se2,
    edit: impl Fn(&mut OccupancyGrid),
) -> World {
    let g = GridGeometry::new(w, h, RES, map_from_grid).unwrap();
    let mut grid = OccupancyGrid::filled(g, FREE);
    for r in 0..h {
        for c in 0..w {
            if c < wall || r < wall || c >= w - wall || r >= h - wall {
                grid.set(c, r, WALL);
            }
        }
    }
    edit(&mut grid);
    World::from_map(grid).unwrap()
}

/// A 6 m x 6 m room inside 0.5 m walls: free for x and y in [0.5, 6.5).
fn square_room() -> World {
    world(140, 140, 10, se2(0.0, 0.0, 0.0), |_| {})
}

fn exact() -> LidarSpec {
    LidarSpec::ydlidar_x4().noise_free()
}

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Distance from `(x, y)` inside the square `[lo, hi]²` to its boundary along angle `phi`.
fn to_square(x: f64, y: f64, phi: f64, lo: f64, hi: f64) -> f64 {
    let (c, s) = (phi.cos(), phi.sin());
    let tx = if c > 1e-12 {
        (hi - x) / c
    } else if c < -1e-12 {
        (lo - x) / c
    } else {
        f64::INFINITY
    };
    let ty = if s > 1e-12 {
        (hi - y) / s
    } else if s < -1e-12 {
        (lo - y) / s
    } else {
        f64::INFINITY
    };
    tx.min(ty)
}

#[test]
fn square_room_ranges_are_exact_for_every_beam() {
    let room = square_room();
    for (x, y, yaw) in [
        (3.5, 3.5, 0.0),
        (3.5, 3.5, 0.3),
        (2.0, 4.7, -2.0),
        (0.9, 6.1, 1.0),
    ] {
        let scan = scan(&room, &se2(x, y, yaw), &exact(), &mut rng(0));
        assert_eq!(scan.ranges_m.len(), 360);
        for (i, r) in scan.ranges_m.iter().enumerate() {
            let phi = yaw + exact().beam_angle_rad(i);
            let want = to_square(x, y, phi, 0.5, 6.5);
            let got = f64::from(r.unwrap());
            // f32 ranges: a few micrometres of rounding; the model itself is exact.
            assert!(
                (got - want).abs() < 1e-5,
                "({x}, {y}, {yaw}) beam {i}: {got} vs {want}"
            );
        }
    }
    // From the centre the four axis beams see 3 m and the diagonals 3·√2.
    let s = scan(&room, &se2(3.5, 3.5, 0.0), &exact(), &mut rng(0));
    for (i, want) in [
        (0, 3.0),
        (90, 3.0),
        (180, 3.0),
        (45, 3.0 * 2f64.sqrt()),
        (315, 3.0 * 2f64.sqrt()),
    ] {
        assert!(
            (f64::from(s.ranges_m[i].unwrap()) - want).abs() < 1e-5,
            "beam {i}"
        );
    }
}

#[test]
fn a_rotated_grid_is_seen_in_the_world_frame() {
    // The same room, its grid turned a quarter turn and moved: free for x in [-6.5, -0.5),
    // y in [10.5, 16.5).
    let room = world(140, 140, 10, se2(0.0, 10.0, FRAC_PI_2), |_| {});
    let (x, y) = (-3.0, 13.0);
    let s = scan(&room, &se2(x, y, 0.2), &exact(), &mut rng(0));
    for (i, r) in s.ranges_m.iter().enumerate() {
        let phi = 0.2 + exact().beam_angle_rad(i);
        // Shift into the unrotated square's frame: same distances.
        let want = to_square(x + 7.0, y - 10.0, phi, 0.5, 6.5);
        assert!((f64::from(r.unwrap()) - want).abs() < 1e-5, "beam {i}");
    }
}

#[test]
fn a_beam_through_a_doorway_reaches_the_far_wall() {
    // Two rooms, x in [0.5, 5) and [5.2, 10.5), y in [0.5, 6.5); the dividing wall has a door
    // for y in [2.5, 3.5).
    let rooms = world(220, 140, 10, se2(0.0, 0.0, 0.0), |g| {
        for r in 0..140 {
            for c in 100..104 {
                if !(50..70).contains(&r) {
                    g.set(c, r, WALL);
                }
            }
        }
    });
    let s = scan(&rooms, &se2(2.0, 3.0, 0.0), &exact(), &mut rng(0));
    let range = |deg: usize| f64::from(s.ranges_m[(180 + deg) % 360].unwrap());
    assert!(
        (range(0) - 8.5).abs() < 1e-5,
        "through the door: {}",
        range(0)
    );
    // 5° up meets x = 5 at y = 3.26, inside the door, and goes on to the far wall.
    let five = 5f64.to_radians();
    assert!((range(5) - 8.5 / five.cos()).abs() < 1e-4, "{}", range(5));
    // 15° up meets x = 5 at y = 3.80: the dividing wall.
    let fifteen = 15f64.to_radians();
    assert!(
        (range(15) - 3.0 / fifteen.cos()).abs() < 1e-5,
        "{}",
        range(15)
    );
}

#[test]
fn limits_give_no_hit() {
    // A 30 m corridor: x in [0.5, 29.5), y in [0.5, 2.5).
    let corridor = world(600, 60, 10, se2(0.0, 0.0, 0.0), |_| {});
    let spec = exact();
    let s = scan(&corridor, &se2(1.0, 1.5, 0.0), &spec, &mut rng(0));
    assert_eq!(s.ranges_m[180], None, "28.5 m away, beyond 10 m");
    assert!(
        (f64::from(s.ranges_m[0].unwrap()) - 0.5).abs() < 1e-5,
        "behind"
    );
    // Too close: 0.08 m from the wall is under the 0.12 m minimum, but the truth is there.
    let s = scan(&corridor, &se2(0.58, 1.5, 0.0), &spec, &mut rng(0));
    assert_eq!(s.ranges_m[0], None);
    let truth = true_range_m(&corridor, &se2(0.58, 1.5, 0.0), std::f64::consts::PI, 10.0).unwrap();
    assert!((truth - 0.08).abs() < 1e-9);
    // Outside cells end a beam without a return: knock a hole to the outside in the far wall.
    let open = world(200, 60, 10, se2(0.0, 0.0, 0.0), |g| {
        for r in 20..40 {
            for c in 190..200 {
                g.set(c, r, -1);
            }
        }
    });
    let s = scan(&open, &se2(5.0, 1.5, 0.0), &spec, &mut rng(0));
    assert_eq!(s.ranges_m[180], None);
    // Off the grid: nothing.
    assert_eq!(true_range_m(&open, &se2(-1.0, 1.5, 0.0), 0.0, 10.0), None);
}

#[test]
fn noise_free_scans_are_deterministic_and_land_on_walls() {
    let office = generate(&WorldSpec::office(2)).unwrap();
    let pose = se2(office.start_m().x, office.start_m().y, 0.7);
    let a = scan(&office, &pose, &exact(), &mut rng(1));
    let b = scan(&office, &pose, &exact(), &mut rng(2));
    assert_eq!(a, b);
    let mut hits = 0;
    for (angle, r) in a.hits() {
        let d = Vector2::new((0.7 + angle).cos(), (0.7 + angle).sin());
        let p = pose.translation.vector + d * r;
        // Just before the range is free, just after is wall.
        assert!(office.is_free((p - d * 1e-4).into()), "{angle}");
        assert!(office.is_wall((p + d * 1e-4).into()), "{angle}");
        hits += 1;
    }
    assert!(hits > 300, "{hits}");
}

#[test]
fn dropouts_happen_at_the_configured_rate() {
    let room = square_room();
    let spec = LidarSpec {
        range_sigma_frac: 0.0,
        range_sigma_min_m: 0.0,
        ..LidarSpec::ydlidar_x4()
    };
    let mut rng = rng(42);
    let (mut none, mut total) = (0usize, 0usize);
    for k in 0..200 {
        let s = scan(&room, &se2(3.5, 3.5, 0.01 * f64::from(k)), &spec, &mut rng);
        none += s.ranges_m.iter().filter(|r| r.is_none()).count();
        total += s.ranges_m.len();
    }
    // 72 000 beams at 1%: 720 expected, standard deviation 27.
    let rate = none as f64 / total as f64;
    assert!((0.0085..0.0115).contains(&rate), "{rate}");
}

#[test]
fn range_noise_has_the_configured_spread() {
    let room = square_room();
    let spec = LidarSpec {
        dropout_prob: 0.0,
        ..LidarSpec::ydlidar_x4()
    };
    assert!(
        (spec.range_sigma_m(1.0) - 0.02).abs() < 1e-12,
        "the floor below 2 m"
    );
    assert!(
        (spec.range_sigma_m(4.0) - 0.04).abs() < 1e-12,
        "1% above it"
    );
    let mut rng = rng(3);
    let mut z = Vec::new();
    for k in 0..200 {
        let pose = se2(3.0, 4.0, FRAC_PI_4 * f64::from(k % 8));
        let s = scan(&room, &pose, &spec, &mut rng);
        for (i, r) in s.ranges_m.iter().enumerate() {
            let truth = true_range_m(&room, &pose, spec.beam_angle_rad(i), 10.0).unwrap();
            z.push((f64::from(r.unwrap()) - truth) / spec.range_sigma_m(truth));
        }
    }
    let n = z.len() as f64;
    let mean = z.iter().sum::<f64>() / n;
    let sd = (z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    // 72 000 samples: standard errors 0.004 on the mean and 0.003 on the spread.
    assert!(mean.abs() < 0.02, "{mean}");
    assert!((sd - 1.0).abs() < 0.02, "{sd}");
}

#[test]
fn partial_fields_of_view_span_their_ends() {
    let spec = LidarSpec {
        beams: 181,
        first_angle_rad: -FRAC_PI_2,
        fov_rad: std::f64::consts::PI,
        ..exact()
    };
    assert!((spec.beam_angle_rad(0) + FRAC_PI_2).abs() < 1e-12);
    assert!((spec.beam_angle_rad(180) - FRAC_PI_2).abs() < 1e-12);
    assert!(
        (exact().beam_angle_rad(359) - (std::f64::consts::PI - 1f64.to_radians())).abs() < 1e-12
    );
}
