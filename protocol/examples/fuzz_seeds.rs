//! Writes one valid message of every kind into a folder, as seeds for the `decode` fuzz target
//! (each prefixed with the target's mode byte, 1: "recompute the checksum").
//!
//! `cargo run -p protocol --example fuzz_seeds -- protocol/fuzz/corpus/decode`

use protocol::{
    Body, Feature, FeaturesBody, GridEncoder, GridEncoderConfig, GridSnapshot, Keypoint, Link,
    LinkRivals, LinksBody, Meta, Pose2, PoseBody, RobotId, SnapshotBody, encode,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args().nth(1).ok_or("usage: fuzz_seeds DIR")?;
    std::fs::create_dir_all(&dir)?;
    let meta = Meta {
        sender: RobotId::new("seed")?,
        map_epoch: 1,
        seq: 2,
        stamp_nanos: 3,
    };
    let mut grid = GridSnapshot::unknown(130, 70, 0.05, Pose2::new(1.0, 2.0, 0.0));
    grid.cells[..500].fill(0);
    grid.cells[500..540].fill(100);
    grid.cells[600] = 42;
    grid.revision = 1;
    let mut encoder = GridEncoder::new(GridEncoderConfig::default());
    let keyframe = encoder.next(&grid)?.ok_or("no keyframe")?;
    grid.cells[200..300].fill(100);
    grid.cells[..100].fill(-1);
    grid.revision = 2;
    let delta = encoder.next(&grid)?.ok_or("no delta")?;
    let features = FeaturesBody {
        grid_revision: 1,
        features: vec![
            Feature {
                keypoint: Keypoint {
                    x_cells: 1.0,
                    y_cells: 2.0,
                    angle_deg: 3.0,
                    size_cells: 4.0,
                    response: 5.0,
                    octave: 1,
                },
                descriptor: [7; 32],
            };
            3
        ],
    };
    let bodies = [
        Body::Grid(keyframe.clone()),
        Body::Grid(delta),
        Body::Features(features.clone()),
        Body::Pose(PoseBody {
            map_from_robot: Pose2::new(1.0, 2.0, 0.5),
            covariance: [0.0; 9],
            stamp_nanos: 1,
            age_nanos: 2,
        }),
        Body::Links(LinksBody {
            links: vec![Link {
                peer: RobotId::new("peer")?,
                sender_map_epoch: 1,
                peer_map_epoch: 2,
                sender_map_from_peer_map: Pose2::default(),
                confidence: 0.5,
                acceptance: 0.5,
                inliers: 9,
                sender_grid_revision: 1,
                peer_grid_revision: 2,
            }],
            rivals: vec![LinkRivals {
                link: 0,
                sender_known_cells: 100,
                peer_known_cells: 200,
                sender_map_from_peer_map: vec![Pose2::new(1.0, 0.0, 0.0)],
            }],
        }),
        Body::Snapshot(Box::new(SnapshotBody {
            grid: keyframe,
            features: Some(features),
        })),
    ];
    for (i, body) in bodies.iter().enumerate() {
        let mut seed = vec![1u8];
        seed.extend(encode(&meta, body)?);
        std::fs::write(format!("{dir}/seed-{i}"), seed)?;
    }
    Ok(())
}
