//! How long exploration's replanning takes on a large map: a generated 50 m x 50 m floor
//! (1000 x 1000 cells of 5 cm), its left half revealed, the rest unknown.

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use engine::grid::{OccupancyGrid, UNKNOWN};
use sim_harness::explore::allocate::{AllocateOptions, choose};
use sim_harness::explore::frontier::{FrontierOptions, frontiers};
use sim_harness::explore::plan::{Plan, PlanOptions, Traversability};
use sim_harness::world::{WorldSpec, generate};

fn half_revealed() -> (OccupancyGrid, nalgebra::Point2<f64>) {
    let world = generate(&WorldSpec::new(50.0, 50.0, 1)).expect("world");
    let mut map = world.grid().clone();
    let w = map.width();
    for r in 0..map.height() {
        for c in w / 2..w {
            map.set(c, r, UNKNOWN);
        }
    }
    // Start from a free cell of the revealed half, the one reachable from the world's start.
    let start = world.start_m();
    let start = if start.x < 25.0 {
        start
    } else {
        let geo = world.geometry();
        let mask = world.reachable_mask();
        let i = (0..mask.len())
            .find(|&i| mask[i] && (i % w as usize) < w as usize / 4)
            .expect("a reachable cell on the left");
        geo.cell_centre_m((i % w as usize) as i64, (i / w as usize) as i64)
    };
    (map, start)
}

fn bench_explore(c: &mut Criterion) {
    let (map, start) = half_revealed();
    let fo = FrontierOptions::default();
    let po = PlanOptions::default();
    let ao = AllocateOptions::default();
    let found = frontiers(&map, &fo);
    let plan = Plan::new(&map, start, &po).unwrap();
    let reachable = found
        .iter()
        .filter(|f| f.reachable_goal(&plan).is_some())
        .count();
    eprintln!(
        "{} frontiers, {} reachable from {start}",
        found.len(),
        reachable
    );
    let mut group = c.benchmark_group("explore 1000x1000, half revealed");
    group.sample_size(20);
    group.bench_function("frontiers", |b| b.iter(|| frontiers(&map, &fo)));
    group.bench_function("inflate", |b| b.iter(|| Traversability::new(&map, &po)));
    group.bench_function("inflate + dijkstra", |b| {
        b.iter(|| Plan::new(&map, start, &po).unwrap())
    });
    group.bench_function("full replan (frontiers, plan, choose, path)", |b| {
        b.iter(|| {
            let found = frontiers(&map, &fo);
            let plan = Plan::new(&map, start, &po).unwrap();
            choose(&found, &plan, start, &[], &[], None, &ao)
        })
    });
    group.finish();
}

criterion_group!(benches, bench_explore);
criterion_main!(benches);
