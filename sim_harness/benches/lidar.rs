//! How long a simulated scan takes: 360 beams of up to 10 m in the demo's office.

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use engine::geometry::se2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sim_harness::lidar::{LidarSpec, scan};
use sim_harness::world::{WorldSpec, generate};

fn bench_scan(c: &mut Criterion) {
    let world = generate(&WorldSpec::office(1)).expect("office");
    let start = world.start_m();
    let pose = se2(start.x, start.y, 0.3);
    let spec = LidarSpec::ydlidar_x4();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    c.bench_function("lidar scan, YDLidar X4, office", |b| {
        b.iter(|| scan(&world, &pose, &spec, &mut rng))
    });
}

criterion_group!(benches, bench_scan);
criterion_main!(benches);
