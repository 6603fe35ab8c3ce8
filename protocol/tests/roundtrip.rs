//! Round trips of every message, and grid streams reproducing the sender's grid exactly.
// Test and benchmark code: a panic is how it reports a failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use proptest::prelude::*;
use protocol::{
    ApplyError, Body, Feature, FeaturesBody, GoalBody, GridAssembler, GridBody, GridEncoder,
    GridEncoderConfig, GridSnapshot, Keypoint, Link, LinkRivals, LinksBody, Meta, NeedKeyframe,
    Pose2, PoseBody, RobotId, SnapshotBody, decode, decode_header, encode,
};

fn robot_id() -> impl Strategy<Value = RobotId> {
    "[a-z0-9_-]{1,32}".prop_map(|text| RobotId::new(&text).unwrap())
}

fn meta() -> impl Strategy<Value = Meta> {
    (robot_id(), any::<u64>(), any::<u64>(), any::<u64>()).prop_map(
        |(sender, map_epoch, seq, stamp_nanos)| Meta {
            sender,
            map_epoch,
            seq,
            stamp_nanos,
        },
    )
}

fn pose2() -> impl Strategy<Value = Pose2> {
    (-1e6..1e6f64, -1e6..1e6f64, -10.0..10.0f64).prop_map(|(x, y, theta)| Pose2::new(x, y, theta))
}

fn pose_body() -> impl Strategy<Value = PoseBody> {
    (
        pose2(),
        proptest::array::uniform9(-10.0..10.0f64),
        any::<u64>(),
        any::<u64>(),
    )
        .prop_map(|(map_from_robot, mut covariance, stamp_nanos, age_nanos)| {
            for i in [0, 4, 8] {
                covariance[i] = covariance[i].abs();
            }
            PoseBody {
                map_from_robot,
                covariance,
                stamp_nanos,
                age_nanos,
            }
        })
}

fn features_body() -> impl Strategy<Value = FeaturesBody> {
    let feature = (
        proptest::array::uniform5(-1e4..1e4f32),
        0..=31i32,
        proptest::array::uniform32(any::<u8>()),
    )
        .prop_map(
            |([x, y, angle, size, response], octave, descriptor)| Feature {
                keypoint: Keypoint {
                    x_cells: x,
                    y_cells: y,
                    angle_deg: angle,
                    size_cells: size.abs(),
                    response,
                    octave,
                },
                descriptor,
            },
        );
    (any::<u64>(), proptest::collection::vec(feature, 0..60)).prop_map(
        |(grid_revision, features)| FeaturesBody {
            grid_revision,
            features,
        },
    )
}

fn links_body() -> impl Strategy<Value = LinksBody> {
    let link = (
        robot_id(),
        any::<(u64, u64, u64, u64)>(),
        pose2(),
        0.0..=1.0f32,
        0.0..=1.0f32,
        any::<u32>(),
    )
        .prop_map(
            |(peer, (e1, e2, r1, r2), transform, confidence, acceptance, inliers)| Link {
                peer,
                sender_map_epoch: e1,
                peer_map_epoch: e2,
                sender_map_from_peer_map: transform,
                confidence,
                acceptance,
                inliers,
                sender_grid_revision: r1,
                peer_grid_revision: r2,
            },
        );
    let rivals = (
        any::<(u64, u64)>(),
        proptest::collection::vec(pose2(), 0..=protocol::MAX_RIVALS),
    );
    (
        proptest::collection::vec(link, 0..10),
        proptest::collection::vec(rivals, 0..10),
    )
        .prop_map(|(links, rivals)| {
            // One entry per link at most, for links that exist.
            let rivals = rivals
                .into_iter()
                .zip(0..links.len())
                .map(|(((s, p), poses), k)| LinkRivals {
                    link: k as u16,
                    sender_known_cells: s,
                    peer_known_cells: p,
                    sender_map_from_peer_map: poses,
                })
                .collect();
            LinksBody { links, rivals }
        })
}

/// A grid with rectangles of random values (trinary or not).
fn grid() -> impl Strategy<Value = GridSnapshot> {
    (1..300u32, 1..300u32, pose2(), any::<u64>(), vec_of_edits()).prop_map(
        |(width, height, origin, revision, edits)| {
            let mut grid = GridSnapshot::unknown(width, height, 0.05, origin);
            grid.revision = revision;
            for edit in edits {
                edit.apply(&mut grid);
            }
            grid
        },
    )
}

#[derive(Debug, Clone)]
enum Edit {
    /// Fill a rectangle (fractions of the grid) with a value.
    Fill {
        x: f64,
        y: f64,
        w: f64,
        h: f64,
        value: i8,
    },
    /// Grow or shrink by whole cells on each side (origin follows).
    Resize {
        left: i32,
        bottom: i32,
        right: i32,
        top: i32,
    },
    /// Move the origin by a fraction of a cell (forces a keyframe).
    Nudge,
    /// Nothing changes and the revision stays.
    Nothing,
}

fn edit() -> impl Strategy<Value = Edit> {
    let value = prop_oneof![
        3 => prop_oneof![Just(-1i8), Just(0i8), Just(100i8)],
        1 => -1..=100i8,
    ];
    prop_oneof![
        8 => (0.0..1.0f64, 0.0..1.0f64, 0.0..0.5f64, 0.0..0.5f64, value)
            .prop_map(|(x, y, w, h, value)| Edit::Fill { x, y, w, h, value }),
        2 => (-70..70i32, -70..70i32, -70..70i32, -70..70i32)
            .prop_map(|(left, bottom, right, top)| Edit::Resize { left, bottom, right, top }),
        1 => Just(Edit::Nudge),
        1 => Just(Edit::Nothing),
    ]
}

fn vec_of_edits() -> impl Strategy<Value = Vec<Edit>> {
    proptest::collection::vec(edit(), 0..6)
}

impl Edit {
    fn apply(&self, grid: &mut GridSnapshot) {
        match *self {
            Edit::Fill { x, y, w, h, value } => {
                let (gw, gh) = (f64::from(grid.width), f64::from(grid.height));
                let c0 = (x * gw) as u32;
                let r0 = (y * gh) as u32;
                let c1 = ((x + w) * gw).min(gw) as u32;
                let r1 = ((y + h) * gh).min(gh) as u32;
                for r in r0..r1.max(r0 + 1).min(grid.height) {
                    for c in c0..c1.max(c0 + 1).min(grid.width) {
                        grid.cells[(r * grid.width + c) as usize] = value;
                    }
                }
            }
            Edit::Resize {
                left,
                bottom,
                right,
                top,
            } => {
                let width = i64::from(grid.width) + i64::from(left) + i64::from(right);
                let height = i64::from(grid.height) + i64::from(bottom) + i64::from(top);
                if !(1..=400).contains(&width) || !(1..=400).contains(&height) {
                    return;
                }
                let (width, height) = (width as u32, height as u32);
                let res = grid.res_m_per_cell;
                let origin = Pose2::new(
                    grid.origin.x - f64::from(left) * res,
                    grid.origin.y - f64::from(bottom) * res,
                    grid.origin.theta,
                );
                let mut next = GridSnapshot::unknown(width, height, res, origin);
                for r in 0..height as i64 {
                    for c in 0..width as i64 {
                        let (oc, or) = (c - i64::from(left), r - i64::from(bottom));
                        if (0..i64::from(grid.width)).contains(&oc)
                            && (0..i64::from(grid.height)).contains(&or)
                        {
                            next.cells[(r * width as i64 + c) as usize] =
                                grid.cells[(or * i64::from(grid.width) + oc) as usize];
                        }
                    }
                }
                grid.width = width;
                grid.height = height;
                grid.origin = origin;
                grid.cells = next.cells;
            }
            Edit::Nudge => grid.origin.x += 0.3 * grid.res_m_per_cell,
            Edit::Nothing => return,
        }
        grid.revision = grid.revision.wrapping_add(1);
    }
}

fn through_the_wire(meta: &Meta, body: Body) -> Body {
    let bytes = encode(meta, &body).unwrap();
    let header = decode_header(&bytes).unwrap();
    assert_eq!(&header.meta, meta);
    assert_eq!(header.kind, body.kind());
    let message = decode(&bytes).unwrap();
    assert_eq!(message.header, header);
    assert_eq!(message.body, body);
    message.body
}

proptest! {
    #[test]
    fn pose_round_trips(meta in meta(), body in pose_body()) {
        through_the_wire(&meta, Body::Pose(body));
    }

    #[test]
    fn features_round_trip(meta in meta(), body in features_body()) {
        through_the_wire(&meta, Body::Features(body));
    }

    #[test]
    fn goals_round_trip(meta in meta(), target in proptest::option::of((-1e6..1e6f64, -1e6..1e6f64))) {
        through_the_wire(&meta, Body::Goal(GoalBody { target: target.map(|(x, y)| [x, y]) }));
    }

    #[test]
    fn links_round_trip(meta in meta(), body in links_body()) {
        through_the_wire(&meta, Body::Links(body));
    }

    #[test]
    fn keyframes_round_trip_and_rebuild_the_grid(meta in meta(), grid in grid()) {
        let body = GridEncoder::new(GridEncoderConfig::default()).keyframe(&grid).unwrap();
        let Body::Grid(body) = through_the_wire(&meta, Body::Grid(body)) else { unreachable!() };
        let mut assembler = GridAssembler::new();
        assembler.apply(&body).unwrap();
        prop_assert_eq!(assembler.grid(), Some(&grid));
    }

    #[test]
    fn snapshots_round_trip(meta in meta(), grid in grid(), features in proptest::option::of(features_body())) {
        let grid_body = GridEncoder::new(GridEncoderConfig::default()).keyframe(&grid).unwrap();
        through_the_wire(&meta, Body::Snapshot(Box::new(SnapshotBody { grid: grid_body, features })));
    }

    /// Deltas applied in order reproduce the sender's grid exactly after every step, through
    /// growth, shrinking, origin shifts, clearing and periodic keyframes; a late joiner that
    /// starts from `current_keyframe` follows the same stream.
    #[test]
    fn grid_streams_reproduce_the_sender_exactly(
        meta in meta(),
        start in grid(),
        steps in proptest::collection::vec(vec_of_edits(), 1..25),
        interval in 0..6u32,
        join_at in 0..25usize,
    ) {
        let mut grid = start;
        let mut encoder = GridEncoder::new(GridEncoderConfig { keyframe_interval: interval });
        let mut receiver = GridAssembler::new();
        let mut late: Option<GridAssembler> = None;
        for (i, edits) in std::iter::once(Vec::new()).chain(steps).enumerate() {
            for edit in edits {
                edit.apply(&mut grid);
            }
            if i == join_at {
                if let Some(snapshot) = encoder.current_keyframe() {
                    let Body::Grid(body) = through_the_wire(&meta, Body::Grid(snapshot)) else { unreachable!() };
                    let mut joiner = GridAssembler::new();
                    joiner.apply(&body).unwrap();
                    late = Some(joiner);
                }
            }
            match encoder.next(&grid).unwrap() {
                Some(body) => {
                    let Body::Grid(body) = through_the_wire(&meta, Body::Grid(body)) else { unreachable!() };
                    receiver.apply(&body).unwrap();
                    if let Some(joiner) = &mut late {
                        joiner.apply(&body).unwrap();
                    }
                }
                None => prop_assert_eq!(receiver.revision(), Some(grid.revision)),
            }
            prop_assert_eq!(receiver.grid(), Some(&grid));
            if let Some(joiner) = &late {
                prop_assert_eq!(joiner.grid(), Some(&grid));
            }
        }
    }
}

fn small_grid(revision: u64) -> GridSnapshot {
    let mut grid = GridSnapshot::unknown(130, 70, 0.05, Pose2::new(1.0, 2.0, 0.0));
    grid.revision = revision;
    grid
}

#[test]
fn a_delta_on_the_wrong_base_asks_for_a_keyframe() {
    let mut encoder = GridEncoder::new(GridEncoderConfig::default());
    let mut grid = small_grid(1);
    grid.cells[5] = 0;
    let keyframe = encoder.next(&grid).unwrap().unwrap();
    grid.cells[6] = 100;
    grid.revision = 2;
    let first = encoder.next(&grid).unwrap().unwrap();
    grid.cells[7] = 100;
    grid.revision = 3;
    let second = encoder.next(&grid).unwrap().unwrap();

    let mut receiver = GridAssembler::new();
    assert_eq!(
        receiver.apply(&first),
        Err(ApplyError::NeedKeyframe(NeedKeyframe::NoBase))
    );
    receiver.apply(&keyframe).unwrap();
    // `first` was lost.
    assert_eq!(
        receiver.apply(&second),
        Err(ApplyError::NeedKeyframe(NeedKeyframe::BaseMismatch {
            have: 1,
            base: 2
        }))
    );
    assert_eq!(receiver.revision(), Some(1));
    // Recovery: the sender's snapshot, then the stream goes on.
    receiver
        .apply(&encoder.current_keyframe().unwrap())
        .unwrap();
    assert_eq!(receiver.grid(), Some(&grid));
    grid.cells[8] = 0;
    grid.revision = 4;
    receiver
        .apply(&encoder.next(&grid).unwrap().unwrap())
        .unwrap();
    assert_eq!(receiver.grid(), Some(&grid));
}

#[test]
fn a_delta_on_another_anchor_asks_for_a_keyframe() {
    let mut a = GridEncoder::new(GridEncoderConfig::default());
    let mut b = GridEncoder::new(GridEncoderConfig::default());
    let mut grid = small_grid(1);
    grid.cells[0] = 0;
    let mut other = grid.clone();
    other.origin.x += 0.01;
    let mut receiver = GridAssembler::new();
    receiver.apply(&a.next(&grid).unwrap().unwrap()).unwrap();
    b.next(&other).unwrap();
    other.revision = 2;
    other.cells[1] = 0;
    let delta: GridBody = b.next(&other).unwrap().unwrap();
    let mut delta = delta;
    delta.update = protocol::GridUpdate::Delta { base_revision: 1 };
    assert_eq!(
        receiver.apply(&delta),
        Err(ApplyError::NeedKeyframe(NeedKeyframe::GeometryChanged))
    );
}

#[test]
fn an_unchanged_grid_sends_nothing() {
    let mut encoder = GridEncoder::new(GridEncoderConfig::default());
    let mut grid = small_grid(1);
    grid.cells[3] = 0;
    assert!(encoder.next(&grid).unwrap().is_some());
    assert!(encoder.next(&grid).unwrap().is_none());
    grid.revision = 2;
    let delta = encoder.next(&grid).unwrap().unwrap();
    assert!(delta.tiles.is_empty() && delta.cleared.is_empty());
}

#[test]
fn tiles_cleared_to_unknown_travel_as_cleared() {
    let mut encoder = GridEncoder::new(GridEncoderConfig::default());
    let mut receiver = GridAssembler::new();
    let mut grid = small_grid(1);
    grid.cells[..130].fill(0);
    receiver
        .apply(&encoder.next(&grid).unwrap().unwrap())
        .unwrap();
    grid.cells[..130].fill(-1);
    grid.revision = 2;
    let delta = encoder.next(&grid).unwrap().unwrap();
    assert_eq!(delta.cleared.len(), 3);
    assert!(delta.tiles.is_empty());
    receiver.apply(&delta).unwrap();
    assert_eq!(receiver.grid(), Some(&grid));
}

#[test]
fn a_growing_map_keeps_its_tiles_and_sends_deltas() {
    let mut encoder = GridEncoder::new(GridEncoderConfig::default());
    let mut receiver = GridAssembler::new();
    let mut grid = small_grid(1);
    grid.cells.fill(0);
    receiver
        .apply(&encoder.next(&grid).unwrap().unwrap())
        .unwrap();
    // Grow by 10 cells to the left and 5 below, as a SLAM map does.
    Edit::Resize {
        left: 10,
        bottom: 5,
        right: 0,
        top: 0,
    }
    .apply(&mut grid);
    let delta = encoder.next(&grid).unwrap().unwrap();
    assert!(!delta.is_keyframe());
    assert!(delta.tiles.is_empty(), "no cell changed");
    receiver.apply(&delta).unwrap();
    assert_eq!(receiver.grid(), Some(&grid));
}
