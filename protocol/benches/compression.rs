//! zstd (levels 1 and 3) against lz4 (lz4_flex) on the raw bodies of real keyframes: the
//! measurement behind the choice of zstd level 1.
// Test and benchmark code: a panic is how it reports a failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../tests/support/mod.rs"]
mod support;

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use protocol::{Body, GridEncoder, GridEncoderConfig, Meta, RobotId, encode};

/// The uncompressed body of a keyframe as the codec serializes it.
fn raw_keyframe(grid: &protocol::GridSnapshot) -> Vec<u8> {
    let body = GridEncoder::new(GridEncoderConfig::default())
        .keyframe(grid)
        .unwrap();
    let meta = Meta {
        sender: RobotId::new("r").unwrap(),
        map_epoch: 0,
        seq: 0,
        stamp_nanos: 0,
    };
    let message = encode(&meta, &Body::Grid(body)).unwrap();
    support::raw_body_of(&message)
}

fn compression(c: &mut Criterion) {
    let mut grids: Vec<(String, protocol::GridSnapshot)> = support::MAPS
        .iter()
        .map(|name| (name.to_string(), support::load_map(name)))
        .collect();
    grids.push(("dense_1000".into(), support::dense_1000()));
    for (name, grid) in &grids {
        let raw = raw_keyframe(grid);
        let cells = grid.cells.len() as f64;
        let z1 = zstd::bulk::compress(&raw, 1).unwrap().len();
        let z3 = zstd::bulk::compress(&raw, 3).unwrap().len();
        let lz4 = lz4_flex::compress(&raw).len();
        println!(
            "{name} ({}x{}): body {} bytes; zstd-1 {:.1}x, zstd-3 {:.1}x, lz4 {:.1}x (cells per compressed byte)",
            grid.width,
            grid.height,
            raw.len(),
            cells / z1 as f64,
            cells / z3 as f64,
            cells / lz4 as f64
        );
    }
    let raw = raw_keyframe(&support::dense_1000());
    let z1 = zstd::bulk::compress(&raw, 1).unwrap();
    let lz4 = lz4_flex::compress(&raw);
    let mut group = c.benchmark_group("compress_dense_1000_keyframe");
    group.bench_function("zstd-1 compress", |b| {
        b.iter(|| zstd::bulk::compress(black_box(&raw), 1).unwrap())
    });
    group.bench_function("zstd-3 compress", |b| {
        b.iter(|| zstd::bulk::compress(black_box(&raw), 3).unwrap())
    });
    group.bench_function("lz4 compress", |b| {
        b.iter(|| lz4_flex::compress(black_box(&raw)))
    });
    group.bench_function("zstd decompress", |b| {
        b.iter(|| zstd::bulk::decompress(black_box(&z1), raw.len()).unwrap())
    });
    group.bench_function("lz4 decompress", |b| {
        b.iter(|| lz4_flex::decompress(black_box(&lz4), raw.len()).unwrap())
    });
    group.finish();
}

fn config() -> Criterion {
    Criterion::default()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(2))
        .sample_size(20)
}

criterion_group! { name = benches; config = config(); targets = compression }
criterion_main!(benches);
