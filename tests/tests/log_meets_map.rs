//! The CARMEN reader (sim_harness) and the map-file reader (agent) agree on frames: every beam
//! endpoint of a corrected log lands on a wall of the map rendered from that log. This breaks if
//! either side gets the origin, the row order or the beam angles wrong.

use agent::mapfile::{LoadOptions, load_map};
use engine::grid::OccupancyGrid;
use nalgebra::Point2;
use std::path::Path;

fn fixture(rel: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fixtures")
        .join(rel)
}

fn near_wall(grid: &OccupancyGrid, p: Point2<f64>) -> bool {
    let Some((c, r)) = grid.geometry().cell_of(p) else {
        return false;
    };
    (-1i64..=1).any(|dr| {
        (-1i64..=1).any(|dc| {
            let (cc, rr) = (i64::from(c) + dc, i64::from(r) + dr);
            u32::try_from(cc)
                .ok()
                .zip(u32::try_from(rr).ok())
                .and_then(|(cc, rr)| grid.get(cc, rr))
                == Some(100)
        })
    })
}

#[test]
fn beam_endpoints_land_on_walls() {
    for (log, map) in [
        ("logs/fhw-corrected.log.gz", "maps/fhw_corrected.yaml"),
        (
            "logs/belgioioso-corrected.log.gz",
            "maps/belgioioso_corrected.yaml",
        ),
    ] {
        let scans = sim_harness::carmen::read_log(&fixture(log)).unwrap();
        let grid = load_map(&fixture(map), &LoadOptions::default())
            .unwrap()
            .grid;
        let (mut hits, mut total) = (0usize, 0usize);
        for scan in scans.iter().step_by(5) {
            for (i, &r) in scan.ranges_m.iter().enumerate() {
                if !(0.1..20.0).contains(&r) {
                    continue;
                }
                let a = scan.beam_angle_rad(i);
                let p_laser = Point2::new(f64::from(r) * a.cos(), f64::from(r) * a.sin());
                total += 1;
                hits += usize::from(near_wall(&grid, scan.world_from_laser * p_laser));
            }
        }
        let share = hits as f64 / total as f64;
        assert!(total > 5_000, "{log}: only {total} beams");
        assert!(
            share > 0.8,
            "{log}: {share:.3} of beam endpoints near a wall"
        );
    }
}
