use super::*;
use crate::world::{FREE, WALL, WorldSpec, generate};
use engine::geometry::{wrap_angle, xytheta};
use engine::grid::{GridGeometry, OccupancyGrid};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// A 6 m x 6 m room of 5 cm cells inside 0.5 m walls: free for x and y in [0.5, 6.5).
fn room() -> World {
    let g = GridGeometry::new(140, 140, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
    let mut grid = OccupancyGrid::filled(g, FREE);
    for r in 0..140 {
        for c in 0..140 {
            if !(10..130).contains(&c) || !(10..130).contains(&r) {
                grid.set(c, r, WALL);
            }
        }
    }
    World::from_map(grid).unwrap()
}

fn close(a: &Se2, x: f64, y: f64, th: f64, tol: f64) -> bool {
    let (ax, ay, ath) = xytheta(a);
    (ax - x).abs() < tol && (ay - y).abs() < tol && wrap_angle(ath - th).abs() < tol
}

#[test]
fn commands_are_limited_by_the_wheels() {
    let robot = DiffDrive::default();
    assert_eq!(robot.limit(1.0, 0.0), (0.5, 0.0));
    assert_eq!(robot.limit(0.0, 10.0), (0.0, 1.5));
    // Wheels at 0.5 ± 0.1875 m/s: scaled by 0.5 / 0.6875, keeping the curvature.
    let (v, w) = robot.limit(0.5, 1.5);
    assert!((v - 0.5 * 0.5 / 0.6875).abs() < 1e-12 && (w / v - 3.0).abs() < 1e-12);
    assert_eq!(robot.limit(f64::NAN, f64::INFINITY), (0.0, 0.0));
}

#[test]
fn motion_follows_the_arc() {
    let world = room();
    let robot = DiffDrive::default();
    let m = robot.step(&world, &se2(1.0, 1.0, 0.0), 0.4, 0.0, 1.0);
    assert!(!m.blocked && close(&m.world_from_robot, 1.4, 1.0, 0.0, 1e-12));
    // A quarter circle of radius 1 m: v = w = 0.3, for (π/2) / 0.3 s, in small steps.
    let mut pose = se2(2.0, 1.5, 0.0);
    let steps = 100;
    for _ in 0..steps {
        pose = robot
            .step(&world, &pose, 0.3, 0.3, FRAC_PI_2 / 0.3 / f64::from(steps))
            .world_from_robot;
    }
    assert!(close(&pose, 3.0, 2.5, FRAC_PI_2, 1e-9), "{pose}");
    // Backwards works too.
    let m = robot.step(&world, &se2(3.0, 3.0, 0.0), -0.2, 0.0, 1.0);
    assert!(close(&m.world_from_robot, 2.8, 3.0, 0.0, 1e-12));
}

#[test]
fn a_blocked_move_stops_the_robot_clear_of_the_wall() {
    let world = room();
    let robot = DiffDrive::default();
    let mut pose = se2(3.0, 3.0, PI);
    let mut blocked_at = None;
    for k in 0..200 {
        let m = robot.step(&world, &pose, 0.5, 0.0, 0.1);
        assert!(world.disc_is_free(m.world_from_robot.translation.vector.into(), robot.radius_m));
        if m.blocked {
            blocked_at.get_or_insert(k);
            // It stays put while the command pushes into the wall.
            assert!(m.world_from_robot.translation.x <= pose.translation.x + 1e-12);
        }
        pose = m.world_from_robot;
    }
    assert!(
        blocked_at.is_some_and(|k| k >= 45),
        "{blocked_at:?}: 2.35 m at 0.5 m/s"
    );
    // Stopped within a sub-step of the wall's face (x = 0.5) plus radius and margin.
    let x = pose.translation.x;
    assert!(
        (0.5 + 0.15..0.5 + 0.15 + 0.0065 + 0.0125 + 1e-9).contains(&x),
        "{x}"
    );
    // Turning on the spot is always allowed; driving away works.
    let m = robot.step(&world, &pose, 0.0, 1.0, 1.0);
    assert!(!m.blocked && close(&m.world_from_robot, x, 3.0, PI + 1.0, 1e-12));
    let m = robot.step(&world, &pose, -0.5, 0.0, 1.0);
    assert!(!m.blocked && (m.world_from_robot.translation.x - x - 0.5).abs() < 1e-9);
}

#[test]
fn random_driving_never_enters_a_wall() {
    let world = generate(&WorldSpec::office(4)).unwrap();
    let robot = DiffDrive::default();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut pose = se2(world.start_m().x, world.start_m().y, 0.0);
    assert!(robot.fits(&world, &pose));
    let (mut blocked, mut travelled, mut spin) = (0, 0.0, 0u32);
    for _ in 0..4000 {
        // Wander forwards; after bumping into something, back off a little and spin.
        let (v, w) = match spin {
            0 => (0.5, rng.random_range(-0.8..0.8)),
            s if s > 8 => (-0.1, 0.0),
            _ => (0.0, 1.2),
        };
        spin = spin.saturating_sub(1);
        let m = robot.step(&world, &pose, v, w, 0.1);
        // The exact disc, no margin: never on a wall cell.
        assert!(world.disc_is_free(m.world_from_robot.translation.vector.into(), robot.radius_m));
        if m.blocked {
            blocked += 1;
            spin = rng.random_range(10..20);
        }
        travelled += (m.world_from_robot.translation.vector - pose.translation.vector).norm();
        pose = m.world_from_robot;
    }
    assert!(
        blocked > 20 && travelled > 100.0,
        "{blocked} blocked, {travelled} m"
    );
}

#[test]
fn odometry_without_noise_is_exact() {
    let world = generate(&WorldSpec::office(4)).unwrap();
    let robot = DiffDrive::default();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let start = se2(world.start_m().x, world.start_m().y, 0.3);
    let mut odom = Odometry::new(start, OdometryNoise::none());
    let mut pose = start;
    for _ in 0..2000 {
        let (v, w) = (rng.random_range(-0.2..0.5), rng.random_range(-1.5..1.5));
        pose = robot.step(&world, &pose, v, w, 0.1).world_from_robot;
        odom.update(&pose, &mut rng);
    }
    let truth = start.inverse() * pose;
    let (x, y, th) = xytheta(&truth);
    assert!(close(&odom.odom_from_robot(), x, y, th, 1e-9));
}

/// Runs `trials` odometries along the same true path of `steps` equal increments
/// `se2(dx, 0, dth)`, and returns the final odometry poses.
fn drive(
    noise: &OdometryNoise,
    dx: f64,
    dth: f64,
    steps: usize,
    trials: usize,
    seed: u64,
) -> Vec<(f64, f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..trials)
        .map(|_| {
            let mut pose = se2(5.0, -2.0, 0.0);
            let mut odom = Odometry::new(pose, noise.clone());
            for _ in 0..steps {
                pose *= se2(dx, 0.0, dth);
                odom.update(&pose, &mut rng);
            }
            xytheta(&odom.odom_from_robot())
        })
        .collect()
}

fn mean_var(xs: impl Iterator<Item = f64>) -> (f64, f64, f64) {
    let xs: Vec<f64> = xs.collect();
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var, n)
}

#[test]
fn translation_noise_and_bias_match_the_model() {
    let noise = OdometryNoise {
        trans_sigma_m_per_sqrt_m: 0.05,
        trans_scale_bias: 0.02,
        ..OdometryNoise::none()
    };
    // 2 m in 50 or in 200 steps: the same spread, the model is a random walk in distance.
    for steps in [50, 200] {
        let end = drive(&noise, 2.0 / steps as f64, 0.0, steps, 3000, 11);
        let (mean, var, n) = mean_var(end.iter().map(|p| p.0 - 2.0));
        // Expected: mean 0.02 · 2 = 0.04, variance 0.05² · 2 = 0.005 (sd 0.071).
        let se = (0.005 / n).sqrt();
        assert!((mean - 0.04).abs() < 4.0 * se, "{steps}: mean {mean}");
        assert!((var / 0.005 - 1.0).abs() < 0.12, "{steps}: var {var}");
        assert!(
            end.iter().all(|p| p.1 == 0.0 && p.2 == 0.0),
            "no rotation noise configured"
        );
    }
}

#[test]
fn rotation_noise_matches_the_model() {
    let noise = OdometryNoise {
        rot_sigma_rad_per_sqrt_rad: 0.03,
        ..OdometryNoise::none()
    };
    // A full turn on the spot in 60 steps: mean 0, variance 0.03² · 2π = 0.00565.
    let end = drive(&noise, 0.0, TAU / 60.0, 60, 3000, 12);
    let (mean, var, n) = mean_var(end.iter().map(|p| wrap_angle(p.2)));
    let want = 0.03f64.powi(2) * TAU;
    assert!(mean.abs() < 4.0 * (want / n).sqrt(), "mean {mean}");
    assert!((var / want - 1.0).abs() < 0.12, "var {var}");
    // Turning does not move it.
    assert!(end.iter().all(|p| p.0.abs() < 1e-12 && p.1.abs() < 1e-12));
}

#[test]
fn heading_drift_per_metre_matches_the_model() {
    let noise = OdometryNoise {
        rot_sigma_rad_per_sqrt_m: 0.02,
        yaw_bias_rad_per_m: 0.01,
        ..OdometryNoise::none()
    };
    // 3 m straight: heading error mean 0.03 rad, variance 0.02² · 3 = 0.0012.
    let end = drive(&noise, 0.05, 0.0, 60, 3000, 13);
    let (mean, var, n) = mean_var(end.iter().map(|p| p.2));
    assert!(
        (mean - 0.03).abs() < 4.0 * (0.0012 / n).sqrt(),
        "mean {mean}"
    );
    assert!((var / 0.0012 - 1.0).abs() < 0.12, "var {var}");
    // The bias bends the path to the left: lateral error about bias · D² / 2 = 0.045 m.
    let (lateral, _, _) = mean_var(end.iter().map(|p| p.1));
    assert!((lateral - 0.045).abs() < 0.005, "lateral {lateral}");
}

#[test]
fn typical_odometry_drifts_more_the_farther_it_goes() {
    let noise = OdometryNoise::typical();
    let error_after = |steps: usize| {
        let end = drive(&noise, 0.05, 0.01, steps, 500, 14);
        let truth = (0..steps).fold(Se2::identity(), |p, _| p * se2(0.05, 0.0, 0.01));
        let (tx, ty, _) = xytheta(&truth);
        end.iter().map(|p| (p.0 - tx).hypot(p.1 - ty)).sum::<f64>() / end.len() as f64
    };
    let (short, long) = (error_after(40), error_after(400));
    assert!(
        short > 0.01 && long > 3.0 * short,
        "{short} m after 2 m, {long} m after 20 m"
    );
}
