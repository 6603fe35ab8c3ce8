//! Prints the grid traffic of a simulated exploration (20 updates/s, one 360-beam scan per
//! update, 1 m/s) on every real map, as a fraction of sending the raw grid at every update.
//!
//! `cargo run --release -p protocol --example stream_bandwidth [updates]`
// Test and benchmark code: a panic is how it reports a failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../tests/support/mod.rs"]
mod support;

use protocol::GridEncoderConfig;

fn main() {
    let updates: u64 = std::env::args()
        .nth(1)
        .and_then(|arg| arg.parse().ok())
        .unwrap_or(1200);
    let mut maps: Vec<(String, protocol::GridSnapshot)> = support::MAPS
        .iter()
        .map(|name| (name.to_string(), support::load_map(name)))
        .collect();
    maps.push((
        "fhw in 1000x1000".into(),
        support::padded_1000("fhw_corrected"),
    ));
    for (name, truth) in maps {
        let (w, h) = (truth.width, truth.height);
        let (stats, _) =
            support::simulate_stream(truth, updates, GridEncoderConfig::default(), |_| {});
        println!(
            "{name:24} {w}x{h}: {} updates ({} keyframes, {} deltas), {:.1} kB keyframes + {:.1} kB deltas = {:.3}% of raw ({:.0} B/update)",
            stats.updates,
            stats.keyframes,
            stats.deltas,
            stats.keyframe_bytes as f64 / 1e3,
            stats.delta_bytes as f64 / 1e3,
            100.0 * stats.ratio(),
            (stats.keyframe_bytes + stats.delta_bytes) as f64 / stats.updates as f64,
        );
    }
}
