use super::*;
use crate::lidar::{self, LidarSpec};
use crate::robot::{DiffDrive, Odometry, OdometryNoise};
use crate::world::{FREE, OUTSIDE, WALL, World, WorldSpec, generate};
use engine::geometry::se2;
use engine::grid::{GridGeometry, OccupancyGrid, UNKNOWN};
use nalgebra::Point2;
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, PI};

const RES: f64 = 0.05;

fn map() -> LocalMap {
    LocalMap::new(MappingOptions::default()).unwrap()
}

/// A scan of the given `(angle_rad, range_m)` beams.
fn beams(b: &[(f64, Option<f64>)]) -> Scan {
    Scan {
        angles_rad: b.iter().map(|(a, _)| *a as f32).collect(),
        ranges_m: b.iter().map(|(_, r)| r.map(|r| r as f32)).collect(),
    }
}

fn at(grid: &OccupancyGrid, x: f64, y: f64) -> Option<i8> {
    grid.value_at(Point2::new(x, y))
}

/// A world of `w` x `h` cells of 5 cm at the origin, walls `wall` cells thick at the border,
/// after `edit`.
fn room(w: u32, h: u32, wall: u32, edit: impl Fn(&mut OccupancyGrid)) -> World {
    let g = GridGeometry::new(w, h, RES, se2(0.0, 0.0, 0.0)).unwrap();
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

/// Walls over the cells `cols` x `rows`.
fn block(g: &mut OccupancyGrid, cols: std::ops::Range<u32>, rows: std::ops::Range<u32>) {
    for r in rows {
        for c in cols.clone() {
            g.set(c, r, WALL);
        }
    }
}

/// 8 m x 6 m inside 0.15 m walls, an inner wall from the bottom (x 4.0..4.15, y up to 3.5) and
/// a 0.5 m box at (1.5..2.0, 4.0..4.5).
fn furnished_room() -> World {
    room(166, 126, 3, |g| {
        block(g, 80..83, 0..70);
        block(g, 30..40, 80..90);
    })
}

#[test]
fn single_beam_frees_its_path_and_marks_its_end() {
    let mut m = map();
    m.insert_scan(&se2(0.025, 0.025, 0.0), &beams(&[(0.0, Some(1.02))]));
    let g = m.to_grid();
    // Cells 0..=19 along row 0 passed through once (p_miss 0.4), cell 20 hit once (p_hit 0.7).
    for c in 0..20 {
        assert_eq!(at(&g, 0.05 * c as f64 + 0.025, 0.025), Some(40), "cell {c}");
    }
    assert_eq!(at(&g, 1.025, 0.025), Some(70));
    // Nothing else is known: the export is cropped to the 21 cells seen.
    assert_eq!((g.width(), g.height()), (21, 1));
    assert_eq!(at(&g, 1.075, 0.025), None);
    assert_eq!(m.known_cells(), 21);
    assert_eq!(m.revision(), 1);
}

#[test]
fn repeated_hits_saturate_at_the_clamps() {
    let mut m = map();
    for _ in 0..100 {
        m.insert_scan(&se2(0.025, 0.025, 0.0), &beams(&[(0.0, Some(1.02))]));
    }
    let g = m.to_grid();
    assert_eq!(at(&g, 1.025, 0.025), Some(97), "p_max 0.97");
    assert_eq!(at(&g, 0.525, 0.025), Some(12), "p_min 0.12");
    let p = m.probability(20, 0).unwrap();
    assert!((p - 0.97).abs() < 1e-3, "{p}");
    assert_eq!(m.revision(), 100);
}

#[test]
fn a_cell_seen_free_many_times_then_hit_once_stays_free() {
    let mut m = map();
    for _ in 0..50 {
        m.insert_scan(&se2(0.025, 0.025, 0.0), &beams(&[(0.0, Some(2.02))]));
    }
    m.insert_scan(&se2(0.025, 0.025, 0.0), &beams(&[(0.0, Some(1.02))]));
    let v = at(&m.to_grid(), 1.025, 0.025).unwrap();
    // logit 0.12 + logit 0.7 = -1.14: p = 0.24.
    assert!((0..=30).contains(&v), "{v}");
}

#[test]
fn a_beam_does_not_clear_a_cell_another_beam_of_the_scan_hit() {
    let mut m = map();
    // Two beams along the same line: the longer one passes through the shorter one's hit.
    m.insert_scan(
        &se2(0.025, 0.025, 0.0),
        &beams(&[(0.0, Some(2.02)), (0.0, Some(1.02))]),
    );
    let g = m.to_grid();
    assert_eq!(at(&g, 1.025, 0.025), Some(70));
    assert_eq!(at(&g, 2.025, 0.025), Some(70));
    assert_eq!(at(&g, 1.525, 0.025), Some(40));
}

#[test]
fn export_places_cells_at_negative_coordinates() {
    let mut m = map();
    // From the centre of cell (-60, -40) towards -x, hitting the centre of cell (-80, -40)...
    m.insert_scan(&se2(-2.975, -1.975, 0.0), &beams(&[(PI, Some(1.0))]));
    // ... and from cell (20, 20) up, hitting cell (20, 30): the map spans both sides of 0.
    m.insert_scan(&se2(1.025, 1.025, 0.0), &beams(&[(FRAC_PI_2, Some(0.5))]));
    let g = m.to_grid();
    let origin = g.geometry().map_from_grid();
    assert!((origin.translation.vector - nalgebra::Vector2::new(-4.0, -2.0)).norm() < 1e-9);
    assert_eq!(origin.rotation.angle(), 0.0);
    assert_eq!((g.width(), g.height()), (101, 71));
    assert_eq!(at(&g, -3.975, -1.975), Some(70));
    assert_eq!(at(&g, -3.5, -1.975), Some(40));
    assert_eq!(
        at(&g, -2.975, -1.975),
        Some(40),
        "the sensor's own cell is passed through"
    );
    assert_eq!(at(&g, 1.025, 1.525), Some(70));
    assert_eq!(at(&g, 1.025, 1.3), Some(40));
    assert_eq!(at(&g, 0.0, 0.0), Some(UNKNOWN));
    assert_eq!(
        m.probability(-80, -40).map(|p| (p * 100.0).round()),
        Some(70.0)
    );
}

/// Share of the known cells of `grid` (map frame) whose wall/free state agrees with the truth
/// (`world_from_map`), over the cells whose truth is a wall or free; and the same for the
/// occupied cells only, counting a wall within one cell as agreement.
fn agreement(grid: &OccupancyGrid, world: &World, world_from_map: &Se2) -> (f64, f64, usize) {
    let geo = grid.geometry();
    let (mut agree, mut total, mut walls_near, mut walls) = (0, 0, 0, 0);
    for r in 0..grid.height() {
        for c in 0..grid.width() {
            let v = grid.get(c, r).unwrap();
            if v == UNKNOWN {
                continue;
            }
            let p = world_from_map * geo.cell_centre_m(i64::from(c), i64::from(r));
            let truth = world.grid().value_at(p);
            if truth.is_none() || truth == Some(OUTSIDE) {
                continue;
            }
            total += 1;
            if (v >= 50) == (truth == Some(WALL)) {
                agree += 1;
            }
            if v >= 50 {
                walls += 1;
                let near = (-1..=1).any(|dy| {
                    (-1..=1).any(|dx| {
                        let q =
                            p + nalgebra::Vector2::new(f64::from(dx) * RES, f64::from(dy) * RES);
                        world.is_wall(q)
                    })
                });
                walls_near += usize::from(near);
            }
        }
    }
    (
        agree as f64 / total.max(1) as f64,
        walls_near as f64 / walls.max(1) as f64,
        total,
    )
}

/// Maps `world` from exact poses along a tour of the furnished room, started at `start`.
fn map_tour(world: &World, start: Se2) -> (Mapper, Se2) {
    // Exact odometry and no matching, so the poses stay exact.
    let mut mapper = Mapper::new(MapperOptions {
        scan_matching: false,
        ..MapperOptions::default()
    })
    .unwrap();
    let spec = LidarSpec::ydlidar_x4();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // World positions, all in the free space of the furnished room.
    let tour = [
        (1.0, 1.0),
        (2.0, 1.5),
        (3.0, 1.2),
        (3.0, 3.0),
        (3.0, 5.0),
        (5.0, 5.0),
        (6.0, 4.0),
        (6.5, 1.5),
        (7.0, 3.0),
    ];
    // The first scan, from `start`, fixes the map frame.
    let poses = std::iter::once(start).chain(
        tour.iter()
            .enumerate()
            .map(|(i, &(x, y))| se2(x, y, 0.3 * i as f64)),
    );
    for (i, world_from_robot) in poses.enumerate() {
        assert!(
            world.is_free(world_from_robot.translation.vector.into()),
            "pose {i}"
        );
        let scan = lidar::scan(world, &world_from_robot, &spec, &mut rng);
        mapper.update(
            &(start.inverse() * world_from_robot),
            &scan,
            &Se2::identity(),
        );
    }
    (mapper, start)
}

#[test]
fn mapping_a_room_from_exact_poses_agrees_with_the_truth() {
    let world = furnished_room();
    // On the lattice: map cells coincide with world cells.
    let (mapper, start) = map_tour(&world, se2(1.0, 1.0, 0.0));
    let (share, walls_ok, total) = agreement(&mapper.map().to_grid(), &world, &start);
    assert!(total > 10_000, "{total}");
    assert!(share > 0.97, "agreement {share}");
    assert!(walls_ok > 0.97, "walls {walls_ok}");
}

#[test]
fn a_map_started_with_a_yaw_lands_in_the_start_frame() {
    let world = furnished_room();
    // Off the lattice and turned: the map's axes are the start pose's, not the world's.
    let (mapper, start) = map_tour(&world, se2(1.01, 0.97, 0.7));
    let grid = mapper.map().to_grid();
    let (share, walls_ok, total) = agreement(&grid, &world, &start);
    assert!(total > 10_000, "{total}");
    assert!(share > 0.95, "agreement {share}");
    assert!(walls_ok > 0.95, "walls {walls_ok}");
    // The same grid read in the world frame instead would be wrong.
    let (_, wrong_walls, _) = agreement(&grid, &world, &se2(1.01, 0.97, 0.0));
    assert!(
        wrong_walls < 0.5,
        "walls {walls_ok}, read in the world frame {wrong_walls}"
    );
}

/// A drive through an office: odometry and scans at 7 Hz, with the truth.
struct Drive {
    odom: Vec<Se2>,
    scans: Vec<Scan>,
    truth_start_from_robot: Vec<Se2>,
}

/// Drives `seconds` through office `seed`, turning away from whatever is close ahead.
fn drive(seed: u64, noise: OdometryNoise, seconds: f64) -> Drive {
    drive_with(seed, noise, LidarSpec::ydlidar_x4(), seconds)
}

/// [`drive`] with another lidar.
fn drive_with(seed: u64, noise: OdometryNoise, spec: LidarSpec, seconds: f64) -> Drive {
    let world = generate(&WorldSpec::office(seed)).unwrap();
    let robot = DiffDrive::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let start = se2(world.start_m().x, world.start_m().y, 0.0);
    let mut pose = start;
    let mut odometry = Odometry::new(pose, noise);
    let dt = 1.0 / spec.rate_hz;
    let mut turning: Option<f64> = None;
    let mut d = Drive {
        odom: Vec::new(),
        scans: Vec::new(),
        truth_start_from_robot: Vec::new(),
    };
    for _ in 0..(seconds / dt) as usize {
        let scan = lidar::scan(&world, &pose, &spec, &mut rng);
        d.odom.push(odometry.odom_from_robot());
        d.truth_start_from_robot.push(start.inverse() * pose);
        // Clearance per side: the nearest hit within 30° ahead, and the openness left/right.
        let range = |i: usize| scan.ranges_m[i].map_or(spec.max_range_m, f64::from);
        let ahead = (150..=210).map(range).fold(f64::INFINITY, f64::min);
        let left: f64 = (210..300).map(range).sum();
        let right: f64 = (60..150).map(range).sum();
        d.scans.push(scan);
        let (v, w) = match turning {
            Some(w) if ahead < 1.2 => (0.0, w),
            _ if ahead < 0.7 => {
                let w = if left > right { 1.0 } else { -1.0 };
                turning = Some(w);
                (0.0, w)
            }
            _ => {
                turning = None;
                (0.4, (0.002 * (left - right)).clamp(-0.4, 0.4))
            }
        };
        for _ in 0..4 {
            pose = robot.step(&world, &pose, v, w, dt / 4.0).world_from_robot;
            odometry.update(&pose, &mut rng);
        }
    }
    d
}

/// The mapper's error against the truth at every scan of a drive mapped with `options`, and
/// the mapper at the end.
fn errors_along(d: &Drive, options: MapperOptions) -> (Vec<Se2>, Mapper) {
    let mut mapper = Mapper::new(options).unwrap();
    let errors = d
        .odom
        .iter()
        .zip(&d.scans)
        .zip(&d.truth_start_from_robot)
        .map(|((odom, scan), truth)| truth.inverse() * mapper.update(odom, scan, &Se2::identity()))
        .collect();
    (errors, mapper)
}

/// Final position error and the largest along the way.
fn run(d: &Drive, scan_matching: bool) -> (f64, f64, Mapper) {
    let options = MapperOptions {
        scan_matching,
        ..MapperOptions::default()
    };
    let (errors, mapper) = errors_along(d, options);
    let norms: Vec<f64> = errors.iter().map(|e| e.translation.vector.norm()).collect();
    let last = norms.last().copied().unwrap_or(0.0);
    (last, norms.iter().copied().fold(0.0, f64::max), mapper)
}

#[test]
fn scan_matching_keeps_drift_bounded_in_an_office() {
    let n = OdometryNoise::typical();
    let noisy = OdometryNoise {
        trans_sigma_m_per_sqrt_m: 3.0 * n.trans_sigma_m_per_sqrt_m,
        rot_sigma_rad_per_sqrt_rad: 3.0 * n.rot_sigma_rad_per_sqrt_rad,
        rot_sigma_rad_per_sqrt_m: 3.0 * n.rot_sigma_rad_per_sqrt_m,
        trans_scale_bias: 3.0 * n.trans_scale_bias,
        yaw_bias_rad_per_m: 3.0 * n.yaw_bias_rad_per_m,
    };
    let d = drive(4, noisy, 60.0);
    let travelled: f64 = d
        .truth_start_from_robot
        .windows(2)
        .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
        .sum();
    assert!(travelled > 10.0, "the robot hardly moved: {travelled} m");
    let (odom_err, _, _) = run(&d, false);
    let (matched_err, matched_worst, mapper) = run(&d, true);
    assert!(
        matched_err < 0.1,
        "with matching: {matched_err} m (odometry alone {odom_err} m)"
    );
    assert!(
        matched_err < 0.5 * odom_err,
        "with matching {matched_err} m, without {odom_err} m"
    );
    assert!(matched_worst < 0.1, "worst along the way {matched_worst} m");
    assert!(matches!(
        mapper.last_match().map(|m| m.verdict),
        Some(MatchVerdict::Accepted)
    ));
}

#[test]
fn surface_weights_keep_the_pose_closer_than_flat_walls() {
    // X4 range noise and typical odometry: the range noise makes walls bands of cells, and
    // a field with equal peaks lets each match slide across them. Measured where scans were
    // inserted, the poses the map is built from (between them the pose is odometry's).
    let d = drive(3, OdometryNoise::typical(), 90.0);
    // Facing walls (which also thin a band to the cells the sensor sees first) left out, to
    // measure the surface weights alone.
    let mut weighted = MapperOptions::default();
    weighted.matching.facing_cells = 0.0;
    let mut flat = weighted.clone();
    let weighted = inserted_rms_errors(&d, weighted);
    flat.matching.surface_radius_cells = 0;
    let flat = inserted_rms_errors(&d, flat);
    assert!(
        weighted.0 < 0.03 && weighted.1 < 0.2,
        "surface weights: {weighted:?} (flat walls {flat:?})"
    );
    assert!(
        weighted.1 < 0.7 * flat.1,
        "surface weights {weighted:?}, flat walls {flat:?}"
    );
}

#[test]
fn with_an_exact_lidar_matching_removes_odometry_drift_to_millimetres() {
    // What is left of the drift in the test above comes from the lidar's range noise, not
    // from the matcher: with exact ranges, typical odometry is corrected almost entirely
    // (at the inserted scans, as above).
    let d = drive_with(
        3,
        OdometryNoise::typical(),
        LidarSpec::ydlidar_x4().noise_free(),
        90.0,
    );
    let matched = inserted_rms_errors(&d, MapperOptions::default());
    let odometry = inserted_rms_errors(
        &d,
        MapperOptions {
            scan_matching: false,
            ..MapperOptions::default()
        },
    );
    assert!(
        matched.0 < 0.005 && matched.1 < 0.05,
        "matched {matched:?}, odometry alone {odometry:?}"
    );
    assert!(odometry.0 > 10.0 * matched.0, "odometry alone {odometry:?}");
}

/// A room mapped from exact poses, for matcher tests.
fn mapped_room() -> (World, LocalMap, Se2) {
    let world = furnished_room();
    let mut m = map();
    let spec = LidarSpec::ydlidar_x4().noise_free();
    let start = se2(2.5, 2.0, 0.2);
    for (dx, dy) in [(0.0, 0.0), (0.5, 0.3), (-0.4, 0.6)] {
        let pose = start * se2(dx, dy, 0.0);
        let scan = lidar::scan(&world, &pose, &spec, &mut ChaCha8Rng::seed_from_u64(0));
        m.insert_scan(&(start.inverse() * pose), &scan);
    }
    (world, m, start)
}

#[test]
fn matcher_recovers_an_offset_inside_its_window() {
    let (world, m, start) = mapped_room();
    let matcher = ScanMatcher::new(MatchOptions::default()).unwrap();
    let truth = se2(0.3, 0.2, 0.1);
    let scan = lidar::scan(
        &world,
        &(start * truth),
        &LidarSpec::ydlidar_x4(),
        &mut ChaCha8Rng::seed_from_u64(9),
    );
    let predicted = truth * se2(0.15, -0.12, 3f64.to_radians());
    let r = matcher.match_scan(&m, &predicted, &scan);
    assert_eq!(r.verdict, MatchVerdict::Accepted);
    let err = truth.inverse() * r.map_from_sensor;
    assert!(err.translation.vector.norm() < 0.02, "{err}");
    assert!(err.rotation.angle().abs() < 0.3f64.to_radians(), "{err}");
    assert!(r.score > r.predicted_score);
}

#[test]
fn matcher_keeps_the_prediction_without_hits_or_map() {
    let (_, m, _) = mapped_room();
    let matcher = ScanMatcher::new(MatchOptions::default()).unwrap();
    let predicted = se2(0.3, 0.2, 0.1);
    let empty = beams(&vec![(0.0, None); 360]);
    let r = matcher.match_scan(&m, &predicted, &empty);
    assert_eq!(
        (r.map_from_sensor, r.verdict),
        (predicted, MatchVerdict::TooFewHits)
    );
    // A full scan against an empty map: nothing to match.
    let full = beams(
        &(0..360)
            .map(|i| (f64::from(i).to_radians(), Some(2.0)))
            .collect::<Vec<_>>(),
    );
    let r = matcher.match_scan(&map(), &predicted, &full);
    assert_eq!(
        (r.map_from_sensor, r.verdict),
        (predicted, MatchVerdict::MapTooYoung)
    );
    // Points nowhere near any wall: too low a score.
    let r = matcher.match_scan(&m, &se2(40.0, 40.0, 0.0), &full);
    assert_ne!(r.verdict, MatchVerdict::Accepted);
    assert_eq!(r.map_from_sensor, se2(40.0, 40.0, 0.0));
    let r = matcher.match_scan(&m, &se2(f64::NAN, 0.0, 0.0), &full);
    assert_eq!(r.verdict, MatchVerdict::BadPrediction);
}

#[test]
fn absurd_input_is_ignored_and_counted() {
    let mut m = map();
    let good = beams(&[(0.0, Some(1.02))]);
    m.insert_scan(&se2(f64::NAN, 0.0, 0.0), &good);
    m.insert_scan(&se2(0.0, 0.0, f64::INFINITY), &good);
    m.insert_scan(&se2(1e9, -1e9, 0.0), &good);
    assert_eq!(m.stats().scans_rejected, 3);
    assert_eq!((m.revision(), m.known_cells()), (0, 0));
    assert_eq!(m.to_grid().geometry().len(), 0);
    let bad = beams(&[
        (0.0, Some(f64::NAN)),
        (0.0, Some(f64::INFINITY)),
        (0.0, Some(-1.0)),
        (0.0, Some(1e30)),
        (f64::NAN, Some(1.0)),
        (FRAC_PI_2, Some(0.5)),
    ]);
    m.insert_scan(&se2(0.025, 0.025, 0.0), &bad);
    assert_eq!(m.stats().beams_rejected, 5);
    assert_eq!(m.known_cells(), 11);
    // 500 m away: within the sensor limit, but beyond MAX_SIDE_CELLS of what is mapped.
    m.insert_scan(&se2(500.0, 0.0, 0.0), &good);
    assert_eq!(m.stats().cells_out_of_bounds, 21);
    assert_eq!(m.known_cells(), 11);
    let g = m.to_grid();
    assert!(g.width() <= MAX_SIDE_CELLS as u32 && g.height() <= MAX_SIDE_CELLS as u32);

    let mut mapper = Mapper::new(MapperOptions::default()).unwrap();
    let first = mapper.update(&se2(0.0, 0.0, 0.0), &good, &Se2::identity());
    assert_eq!(first, Se2::identity());
    let after = mapper.update(&se2(f64::NAN, 1.0, 0.0), &good, &Se2::identity());
    assert_eq!(after, first);
    assert_eq!(mapper.updates_rejected(), 1);
    assert!(
        Mapper::new(MapperOptions {
            mapping: MappingOptions {
                p_hit: 0.4,
                ..MappingOptions::default()
            },
            ..MapperOptions::default()
        })
        .is_err()
    );
}

#[test]
fn the_first_scan_fixes_the_map_frame_at_the_start_pose() {
    let mut mapper = Mapper::new(MapperOptions::default()).unwrap();
    let s = beams(&[(0.0, Some(1.02))]);
    // Odometry that does not start at the identity: the map frame is still the first pose.
    let est = mapper.update(&se2(5.0, -2.0, 1.0), &s, &se2(0.025, 0.025, 0.0));
    assert_eq!(est, Se2::identity());
    assert_eq!(at(&mapper.map().to_grid(), 1.025, 0.025), Some(70));
    // Without matching, later poses are odometry relative to the first.
    let mut mapper = Mapper::new(MapperOptions {
        scan_matching: false,
        ..MapperOptions::default()
    })
    .unwrap();
    mapper.update(&se2(5.0, -2.0, 1.0), &s, &Se2::identity());
    let est = mapper.update(
        &(se2(5.0, -2.0, 1.0) * se2(1.0, 0.5, 0.2)),
        &s,
        &Se2::identity(),
    );
    let want = se2(1.0, 0.5, 0.2);
    assert!((est.translation.vector - want.translation.vector).norm() < 1e-9);
    assert!((est.rotation.angle() - 0.2).abs() < 1e-9);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// The export agrees cell by cell with the stored cells, across tile boundaries and signs.
    #[test]
    fn export_matches_every_stored_cell(
        poses in prop::collection::vec((-8.0..8.0f64, -8.0..8.0f64, -PI..PI), 1..4),
        ranges in prop::collection::vec(prop::option::of(0.0..6.0f64), 1..40),
    ) {
        let mut m = map();
        let n = ranges.len();
        let scan = beams(&ranges.iter().enumerate().map(|(i, r)| (i as f64 * std::f64::consts::TAU / n as f64, *r)).collect::<Vec<_>>());
        for (x, y, th) in &poses {
            m.insert_scan(&se2(*x, *y, *th), &scan);
        }
        let g = m.to_grid();
        let origin = g.geometry().map_from_grid().translation.vector;
        let (c0, r0) = ((origin.x / RES).round() as i64, (origin.y / RES).round() as i64);
        let mut known = 0;
        for r in 0..g.height() {
            for c in 0..g.width() {
                let v = g.get(c, r).unwrap();
                let p = m.probability(c0 + i64::from(c), r0 + i64::from(r));
                prop_assert_eq!(v == UNKNOWN, p.is_none());
                if let Some(p) = p {
                    known += 1;
                    prop_assert!((f64::from(v) - 100.0 * p).abs() <= 1.0, "{} vs {}", v, p);
                    prop_assert_eq!(v >= 50, p > 0.5);
                }
            }
        }
        prop_assert_eq!(known, m.known_cells());
    }

    /// Any pose and any ranges: no panic, and the map never outgrows its limit.
    #[test]
    fn wild_input_never_panics_or_outgrows_the_limit(
        x in prop_oneof![-1e3..1e3f64, -1e12..1e12f64, Just(f64::NAN)],
        y in prop_oneof![-1e3..1e3f64, Just(f64::INFINITY)],
        th in prop_oneof![-10.0..10.0f64, Just(f64::NAN)],
        ranges in prop::collection::vec(prop::option::of(prop_oneof![0.0..12.0f64, Just(f64::NAN), Just(1e30), -5.0..0.0f64]), 0..30),
    ) {
        let mut m = map();
        let scan = beams(&ranges.iter().enumerate().map(|(i, r)| (i as f64 * 0.2, *r)).collect::<Vec<_>>());
        m.insert_scan(&se2(0.0, 0.0, 0.0), &scan);
        m.insert_scan(&se2(x, y, th), &scan);
        let g = m.to_grid();
        prop_assert!(g.width() <= MAX_SIDE_CELLS as u32 && g.height() <= MAX_SIDE_CELLS as u32);
        let matcher = ScanMatcher::new(MatchOptions::default()).unwrap();
        let _ = matcher.match_scan(&m, &se2(x, y, th), &scan);
    }
}

/// RMS position and heading errors (metres, degrees) at the scans a drive's mapper inserted
/// (the poses its map is built from), and the scans it matched.
fn inserted_rms_errors(d: &Drive, options: MapperOptions) -> (f64, f64, u64) {
    let mut mapper = Mapper::new(options).unwrap();
    let mut errors = Vec::new();
    for ((odom, scan), truth) in d.odom.iter().zip(&d.scans).zip(&d.truth_start_from_robot) {
        let before = mapper.last_insert;
        let error = truth.inverse() * mapper.update(odom, scan, &Se2::identity());
        if mapper.last_insert != before {
            errors.push(error);
        }
    }
    let n = errors.len().max(1) as f64;
    let rms = |f: fn(&Se2) -> f64| (errors.iter().map(|e| f(e).powi(2)).sum::<f64>() / n).sqrt();
    (
        rms(|e| e.translation.vector.norm()),
        rms(|e| e.rotation.angle().to_degrees()),
        mapper.scans_matched(),
    )
}

#[test]
fn matching_only_the_scans_due_for_insertion_keeps_the_map_as_good() {
    // A scan that is not inserted changes nothing in the map, and the next insertion's
    // match corrects what odometry drifted in between, so matching it buys the map nothing.
    let d = drive(3, OdometryNoise::typical(), 90.0);
    let every = inserted_rms_errors(
        &d,
        MapperOptions {
            match_every_scan: true,
            ..MapperOptions::default()
        },
    );
    let due = inserted_rms_errors(&d, MapperOptions::default());
    assert!(
        due.0 < 0.02 && due.1 < 0.2,
        "due scans only: {due:?}, every scan: {every:?}"
    );
    assert!(
        due.0 < 1.5 * every.0 + 0.002 && due.1 < 1.5 * every.1 + 0.02,
        "due scans only: {due:?}, every scan: {every:?}"
    );
    assert_eq!(
        every.2 + 1,
        d.scans.len() as u64,
        "the first scan is not matched"
    );
    assert!(
        2 * due.2 < every.2,
        "matched {} of {} scans",
        due.2,
        every.2
    );
}

/// Poses every 5 cm along the closed polyline `corners` (world frame), heading along it,
/// `laps` times round.
fn laps_round(corners: &[(f64, f64)], laps: usize) -> Vec<Se2> {
    let mut poses = Vec::new();
    for _ in 0..laps {
        for (k, &(x0, y0)) in corners.iter().enumerate() {
            let (x1, y1) = corners[(k + 1) % corners.len()];
            let (dx, dy) = (x1 - x0, y1 - y0);
            let len = dx.hypot(dy);
            let heading = dy.atan2(dx);
            let steps = (len / 0.05).round() as usize;
            for s in 0..steps {
                let f = s as f64 / steps as f64;
                poses.push(se2(x0 + f * dx, y0 + f * dy, heading));
            }
        }
    }
    poses
}

/// Maps `world` along `truth` (world poses) with odometry that turns `turn_gain` times as far
/// as the robot does, trusting odometry (no scan matching) so that the drift stays in the
/// map unless loops take it out; a scan at each pose.
fn map_with_turn_bias(
    world: &World,
    truth: &[Se2],
    turn_gain: f64,
    loop_closure: Option<LoopOptions>,
) -> (Mapper, Se2) {
    let mut mapper = Mapper::new(MapperOptions {
        scan_matching: false,
        loop_closure,
        ..MapperOptions::default()
    })
    .unwrap();
    let spec = LidarSpec::ydlidar_x4();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut odom = Se2::identity();
    let mut last = truth[0];
    let mut estimate = Se2::identity();
    for pose in truth {
        let step = last.inverse() * pose;
        odom *= Se2::new(step.translation.vector, step.rotation.angle() * turn_gain);
        last = *pose;
        let scan = lidar::scan(world, pose, &spec, &mut rng);
        estimate = mapper.update(&odom, &scan, &Se2::identity());
    }
    let truth_in_map = truth[0].inverse() * truth[truth.len() - 1];
    (mapper, truth_in_map.inverse() * estimate)
}

/// 10 m x 8 m with a 6 m x 4 m block in the middle, a box in one corridor and a post in
/// another, so that places along the ring look different.
fn ring() -> World {
    room(206, 166, 3, |g| {
        block(g, 43..163, 43..123);
        block(g, 90..100, 8..18);
        block(g, 150..156, 140..146);
    })
}

#[test]
fn a_loop_closed_takes_the_drift_out_of_the_map() {
    let world = ring();
    let corners = [(1.0, 1.2), (9.1, 1.2), (9.1, 7.1), (1.0, 7.1)];
    let truth = laps_round(&corners, 2);
    let start = truth[0];
    // Odometry turns 1.5% too far: 5.4 degrees and about half a metre off after a lap.
    let (open, open_error) = map_with_turn_bias(&world, &truth, 1.015, None);
    let (closed, closed_error) =
        map_with_turn_bias(&world, &truth, 1.015, Some(LoopOptions::default()));
    let stats = closed.loop_stats().unwrap();
    assert!(stats.corrections >= 1, "{stats:?}");
    let (_, open_walls, _) = agreement(&open.map().to_grid(), &world, &start);
    let (_, closed_walls, _) = agreement(&closed.map().to_grid(), &world, &start);
    let (e_open, e_closed) = (
        open_error.translation.vector.norm(),
        closed_error.translation.vector.norm(),
    );
    assert!(e_open > 0.3, "the drift to take out: {e_open} m");
    assert!(
        e_closed < 0.3 * e_open,
        "end pose {e_closed} m with loops, {e_open} m without"
    );
    assert!(
        closed_walls > open_walls + 0.1 && closed_walls > 0.8,
        "walls within a cell: {closed_walls} with loops, {open_walls} without"
    );
    // The map frame stays the first scan's.
    assert!(closed.map().revision() > 0);
}

#[test]
fn a_featureless_corridor_slides_and_closes_no_loop_along_it() {
    // 32 m x 1.6 m: in its middle, every place looks alike within the lidar's 10 m.
    let world = room(646, 38, 3, |_| {});
    let corners = [(0.8, 0.95), (31.5, 0.95)];
    // There and back, twice: places revisited after far more than a loop's travel.
    let truth = laps_round(&corners, 2);
    let (mapper, error) = map_with_turn_bias(&world, &truth, 1.0, Some(LoopOptions::default()));
    let stats = mapper.loop_stats().unwrap();
    assert!(stats.attempts > 10, "{stats:?}");
    assert!(stats.ambiguous > 0, "the middle slides: {stats:?}");
    // Exact odometry: whatever loops it closed near the ends moved nothing far.
    assert!(error.translation.vector.norm() < 0.1, "{error:?}");
    let (_, walls, _) = agreement(&mapper.map().to_grid(), &world, &truth[0]);
    assert!(walls > 0.95, "walls within a cell: {walls}");
}

#[test]
fn bad_loop_options_are_refused() {
    let bad = LoopOptions {
        distinct_ratio: 1.5,
        ..LoopOptions::default()
    };
    let mapper = Mapper::new(MapperOptions {
        loop_closure: Some(bad),
        ..MapperOptions::default()
    });
    assert!(matches!(mapper, Err(MappingError::BadOption(_))));
}
