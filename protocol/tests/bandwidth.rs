//! Size targets on real maps (sizes only; timings live in the benches).
// Test and benchmark code: a panic is how it reports a failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use protocol::{
    Body, GridAssembler, GridEncoder, GridEncoderConfig, Meta, RobotId, decode, encode,
};

fn meta() -> Meta {
    Meta {
        sender: RobotId::new("r1").unwrap(),
        map_epoch: 1,
        seq: 0,
        stamp_nanos: 0,
    }
}

fn keyframe_ratio(grid: &protocol::GridSnapshot) -> (usize, f64) {
    let body = GridEncoder::new(GridEncoderConfig::default())
        .keyframe(grid)
        .unwrap();
    let bytes = encode(&meta(), &Body::Grid(body)).unwrap();
    (bytes.len(), grid.cells.len() as f64 / bytes.len() as f64)
}

#[test]
fn keyframes_of_real_maps_padded_to_1000x1000_compress_at_least_40x() {
    for name in support::MAPS {
        let (bytes, ratio) = keyframe_ratio(&support::padded_1000(name));
        println!("{name} in 1000x1000: {bytes} bytes, {ratio:.1}x");
        assert!(ratio >= 40.0, "{name}: ratio {ratio:.1}x");
    }
}

#[test]
fn keyframes_of_real_maps_compress_at_least_25x_without_margins() {
    for name in support::MAPS {
        let grid = support::load_map(name);
        let (bytes, ratio) = keyframe_ratio(&grid);
        println!(
            "{name} {}x{}: {bytes} bytes, {ratio:.1}x",
            grid.width, grid.height
        );
        assert!(ratio >= 25.0, "{name}: ratio {ratio:.1}x");
    }
    let (bytes, ratio) = keyframe_ratio(&support::dense_1000());
    println!("dense 1000x1000: {bytes} bytes, {ratio:.1}x");
    assert!(ratio >= 25.0, "dense: ratio {ratio:.1}x");
}

#[test]
fn exploration_stream_stays_below_2_percent_of_raw_and_reproduces_the_grid() {
    let truth = support::load_map("freiburg_079_corrected");
    let mut receiver = GridAssembler::new();
    let (stats, seen) =
        support::simulate_stream(truth, 400, GridEncoderConfig::default(), |bytes| {
            let message = decode(bytes).unwrap();
            let Body::Grid(body) = message.body else {
                panic!("not a grid body")
            };
            receiver.apply(&body).unwrap();
        });
    println!("{stats:?} ratio {:.3}%", 100.0 * stats.ratio());
    assert!(stats.keyframes >= 2, "{stats:?}");
    assert!(stats.ratio() < 0.02, "{stats:?}");
    assert_eq!(receiver.grid(), Some(&seen));
}
