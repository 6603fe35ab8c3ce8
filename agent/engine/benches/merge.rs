//! Merge engine benchmarks on 1000x1000 grids made from a real map (Freiburg 079): feature
//! extraction, preparing a map for alignment, aligning a pair, and composing the merged map.
//!
//! `cargo bench -p engine --bench merge`

#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use criterion::{Criterion, criterion_group, criterion_main};
use engine::align::{self, AlignOptions, PreparedMap};
use engine::compose::{ComposeInput, ComposeOptions, compose};
use engine::features::{self, FeatureOptions};
use engine::geometry::se2;
use engine::grid::{CellRect, GridGeometry, OccupancyGrid, UNKNOWN};
use std::hint::black_box;

/// The Freiburg map (trinary PNG) centred in a 1000x1000 grid, ROS row order.
fn world() -> OccupancyGrid {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../fixtures/maps/freiburg_079_corrected.png"
    );
    let img = image::open(path).unwrap().to_luma8();
    let (w, h) = img.dimensions();
    let g = GridGeometry::new(1000, 1000, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
    let mut grid = OccupancyGrid::filled(g, UNKNOWN);
    let (ox, oy) = ((1000 - w) / 2, (1000 - h) / 2);
    for y in 0..h {
        for x in 0..w {
            let v = match img.get_pixel(x, y)[0] {
                0 => 100,
                254 => 0,
                _ => UNKNOWN,
            };
            grid.set(ox + x, oy + (h - 1 - y), v);
        }
    }
    grid
}

/// Two overlapping pieces of the world, the second seen from a turned and shifted frame.
fn pair(world: &OccupancyGrid) -> (OccupancyGrid, OccupancyGrid) {
    let a = world
        .crop(CellRect {
            col: 0,
            row: 0,
            width: 1000,
            height: 1000,
        })
        .unwrap();
    let piece = world
        .crop(CellRect {
            col: 300,
            row: 250,
            width: 600,
            height: 500,
        })
        .unwrap();
    let world_from_b = se2(3.0, -2.0, 2.2);
    // B's grid is centred on the piece as B sees it, so none of it is cut off.
    let centre = world_from_b.inverse()
        * piece
            .geometry()
            .cell_centre_m(i64::from(piece.width() / 2), i64::from(piece.height() / 2));
    let target =
        GridGeometry::new(1000, 1000, 0.05, se2(centre.x - 25.0, centre.y - 25.0, 0.0)).unwrap();
    let b = piece.resample_nearest(target, &world_from_b.inverse());
    (a, b)
}

fn benches(c: &mut Criterion) {
    let world = world();
    let (a, b) = pair(&world);
    let opts = AlignOptions::default();

    c.bench_function("orb features 1000x1000", |bench| {
        bench.iter(|| features::extract(black_box(&a), &FeatureOptions::default()).unwrap())
    });
    c.bench_function("prepare map 1000x1000", |bench| {
        bench.iter(|| PreparedMap::new(black_box(a.clone()), &opts).unwrap())
    });
    let pa = PreparedMap::new(a.clone(), &opts).unwrap();
    let pb = PreparedMap::new(b.clone(), &opts).unwrap();
    let found = align::align_pair(&pa, &pb, None, &opts).unwrap();
    assert!(found.accepted(), "benchmark pair must align: {found:?}");
    let mut group = c.benchmark_group("align");
    group.sample_size(10);
    group.bench_function("pair 1000x1000, no prior", |bench| {
        bench.iter(|| align::align_pair(black_box(&pa), black_box(&pb), None, &opts).unwrap())
    });
    let prior = found.a_map_from_b_map.map(align::PairPrior::Previous);
    group.bench_function("pair 1000x1000, with last round's prior", |bench| {
        bench.iter(|| align::align_pair(&pa, &pb, prior.as_ref(), &opts).unwrap())
    });
    group.finish();
    let inputs = [
        ComposeInput::rigid(&a, se2(0.0, 0.0, 0.0)),
        ComposeInput::rigid(&b, found.a_map_from_b_map.unwrap()),
    ];
    c.bench_function("compose two 1000x1000", |bench| {
        bench.iter(|| compose(black_box(&inputs), &ComposeOptions::default()).unwrap())
    });
}

criterion_group!(merge, benches);
criterion_main!(merge);
