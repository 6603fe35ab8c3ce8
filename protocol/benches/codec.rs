//! Timings of the figures in the README: a 1000x1000 real keyframe and a typical exploration
//! delta, each encoded (serialize + compress + frame) and decoded (check + inflate + parse +
//! validate); plus the encoder's diff and the assembler's apply.
// Test and benchmark code: a panic is how it reports a failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../tests/support/mod.rs"]
mod support;

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use protocol::{
    Body, GridAssembler, GridBody, GridEncoder, GridEncoderConfig, Meta, RobotId, decode, encode,
};

fn meta() -> Meta {
    Meta {
        sender: RobotId::new("bench").unwrap(),
        map_epoch: 1,
        seq: 1,
        stamp_nanos: 1,
    }
}

fn keyframe(c: &mut Criterion) {
    for (name, grid) in [
        ("fhw_padded_1000", support::padded_1000("fhw_corrected")),
        ("dense_1000", support::dense_1000()),
    ] {
        let body = GridEncoder::new(GridEncoderConfig::default())
            .keyframe(&grid)
            .unwrap();
        let bytes = encode(&meta(), &Body::Grid(body.clone())).unwrap();
        println!(
            "keyframe {name}: {} bytes on the wire, {:.1}x",
            bytes.len(),
            grid.cells.len() as f64 / bytes.len() as f64
        );
        let mut group = c.benchmark_group(format!("keyframe_{name}"));
        group.bench_function("tile+encode+compress", |b| {
            b.iter(|| {
                let body = GridEncoder::new(GridEncoderConfig::default())
                    .keyframe(black_box(&grid))
                    .unwrap();
                encode(&meta(), &Body::Grid(body)).unwrap()
            })
        });
        group.bench_function("encode+compress", |b| {
            let body = Body::Grid(body.clone());
            b.iter(|| encode(&meta(), black_box(&body)).unwrap())
        });
        group.bench_function("decode+decompress", |b| {
            b.iter(|| decode(black_box(&bytes)).unwrap())
        });
        group.bench_function("decode+decompress+apply", |b| {
            b.iter(|| {
                let Body::Grid(body) = decode(black_box(&bytes)).unwrap().body else {
                    unreachable!()
                };
                GridAssembler::new().apply(&body).unwrap()
            })
        });
        group.finish();
    }
}

/// Deltas of a robot exploring FHW in a 1000x1000 grid; returns the one of median size, the
/// snapshots around it and the receiver state before it.
fn typical_delta() -> (GridBody, GridEncoder, protocol::GridSnapshot, GridAssembler) {
    let mut explorer = support::Explorer::new(support::padded_1000("fhw_corrected"), 7);
    let mut encoder = GridEncoder::new(GridEncoderConfig::default());
    let mut receiver = GridAssembler::new();
    let mut sizes = Vec::new();
    let mut states = Vec::new();
    for step in 0..300 {
        let grid = explorer.step().clone();
        let before_encoder = encoder.clone();
        let before_receiver = receiver.clone();
        let Some(body) = encoder.next(&grid).unwrap() else {
            continue;
        };
        let len = encode(&meta(), &Body::Grid(body.clone())).unwrap().len();
        receiver.apply(&body).unwrap();
        if !body.is_keyframe() && step >= 100 {
            sizes.push((len, states.len()));
            states.push((body, before_encoder, grid, before_receiver));
        }
    }
    sizes.sort();
    let (len, index) = sizes[sizes.len() / 2];
    println!(
        "typical delta (median of {}): {len} bytes, {} tiles; max {} bytes",
        sizes.len(),
        states[index].0.tiles.len(),
        sizes.last().unwrap().0
    );
    states.swap_remove(index)
}

fn delta(c: &mut Criterion) {
    let (body, encoder_before, grid, receiver_before) = typical_delta();
    let bytes = encode(&meta(), &Body::Grid(body.clone())).unwrap();
    let mut group = c.benchmark_group("delta_fhw_1000");
    let wire_body = Body::Grid(body.clone());
    group.bench_function("encode+compress", |b| {
        b.iter(|| encode(&meta(), black_box(&wire_body)).unwrap())
    });
    group.bench_function("decode+decompress", |b| {
        b.iter(|| decode(black_box(&bytes)).unwrap())
    });
    group.bench_function("diff (GridEncoder::next on 1000x1000)", |b| {
        b.iter_batched(
            || encoder_before.clone(),
            |mut encoder| encoder.next(black_box(&grid)).unwrap(),
            criterion::BatchSize::LargeInput,
        )
    });
    group.bench_function("apply (GridAssembler::apply)", |b| {
        b.iter_batched(
            || receiver_before.clone(),
            |mut receiver| receiver.apply(black_box(&body)).unwrap(),
            criterion::BatchSize::LargeInput,
        )
    });
    group.finish();
}

fn config() -> Criterion {
    Criterion::default()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3))
        .sample_size(30)
}

criterion_group! { name = benches; config = config(); targets = keyframe, delta }
criterion_main!(benches);
