//! What a robot's mapping costs per scan: inserting a YDLidar X4 scan, matching one, and
//! exporting a map of about 1000 x 1000 cells.

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use engine::geometry::{Se2, se2};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sim_harness::lidar::{LidarSpec, scan};
use sim_harness::mapping::{LocalMap, MappingOptions, MatchOptions, ScanMatcher};
use sim_harness::world::{WorldSpec, generate};

fn bench_mapping(c: &mut Criterion) {
    let world = generate(&WorldSpec::office(1)).expect("office");
    let start = world.start_m();
    let world_from_start = se2(start.x, start.y, 0.3);
    let spec = LidarSpec::ydlidar_x4();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let first = scan(&world, &world_from_start, &spec, &mut rng);

    let mut map = LocalMap::new(MappingOptions::default()).unwrap();
    map.insert_scan(&Se2::identity(), &first);
    c.bench_function("mapping insert_scan, YDLidar X4, office", |b| {
        b.iter(|| map.insert_scan(&Se2::identity(), &first))
    });

    let moved = se2(0.1, 0.05, 0.02);
    let second = scan(&world, &(world_from_start * moved), &spec, &mut rng);
    let matcher = ScanMatcher::new(MatchOptions::default()).unwrap();
    let predicted = moved * se2(0.08, -0.05, 0.03);
    c.bench_function("mapping match_scan, ±0.25 m ±5°, office", |b| {
        b.iter(|| matcher.match_scan(&map, &predicted, &second))
    });

    // A 50 m x 50 m floor scanned from many places: about 1000 x 1000 cells known.
    let big = generate(&WorldSpec::new(50.0, 50.0, 2)).expect("floor");
    let mut big_map = LocalMap::new(MappingOptions::default()).unwrap();
    let origin = se2(big.start_m().x, big.start_m().y, 0.0);
    for _ in 0..150 {
        let Some(p) = big.sample_free_m(0.2, 1000, &mut rng) else {
            continue;
        };
        let pose = se2(p.x, p.y, 0.0);
        let s = scan(&big, &pose, &spec, &mut rng);
        big_map.insert_scan(&(origin.inverse() * pose), &s);
    }
    let grid = big_map.to_grid();
    let name = format!("mapping to_grid, {}x{} cells", grid.width(), grid.height());
    c.bench_function(&name, |b| b.iter(|| big_map.to_grid()));
}

criterion_group!(benches, bench_mapping);
criterion_main!(benches);
