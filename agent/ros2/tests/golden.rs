//! Our CDR against an independent serialiser, and our RIHS01 hashes against an independent
//! implementation: both from the Python package `rosbags` (see `golden/make_golden.py`, which
//! made the fixtures). Plus round trips, truncations and garbage.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use proptest::prelude::*;
use ros2::msg::{self, *};
use ros2::typehash::rihs01;

fn header(sec: i32, nanosec: u32, frame: &str) -> Header {
    Header {
        stamp: Time { sec, nanosec },
        frame_id: frame.to_owned(),
    }
}

fn pose(x: f64, y: f64, z: f64, q: [f64; 4]) -> Pose {
    Pose {
        position: Point { x, y, z },
        orientation: Quaternion {
            x: q[0],
            y: q[1],
            z: q[2],
            w: q[3],
        },
    }
}

fn tf(parent: &str, child: &str, x: f64, y: f64, qz: f64, qw: f64, sec: i32) -> TransformStamped {
    TransformStamped {
        header: header(sec, 5, parent),
        child_frame_id: child.to_owned(),
        transform: Transform {
            translation: Vector3 { x, y, z: 0.0 },
            rotation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: qz,
                w: qw,
            },
        },
    }
}

fn grid() -> OccupancyGrid {
    OccupancyGrid {
        header: header(1_700_000_000, 123_456_789, "map"),
        info: MapMetaData {
            map_load_time: Time {
                sec: 1_699_999_999,
                nanosec: 1,
            },
            resolution: 0.05,
            width: 3,
            height: 2,
            origin: pose(
                -10.0,
                -5.5,
                0.0,
                [0.0, 0.0, 0.258_819_045_102_520_74, 0.965_925_826_289_068_3],
            ),
        },
        data: vec![-1, 0, 100, 50, -1, 0],
    }
}

fn tf_message() -> TfMessage {
    TfMessage {
        transforms: vec![
            tf("map", "odom", 1.5, -2.0, 0.0, 1.0, 42),
            tf(
                "odom",
                "base_link",
                0.25,
                0.125,
                std::f64::consts::FRAC_1_SQRT_2,
                std::f64::consts::FRAC_1_SQRT_2,
                43,
            ),
        ],
    }
}

fn pose_stamped() -> PoseStamped {
    PoseStamped {
        header: header(7, 8, "map"),
        pose: pose(1.0, 2.0, 0.0, [0.0, 0.0, 0.5, 0.866_025_403_784_438_6]),
    }
}

fn pose_array() -> PoseArray {
    PoseArray {
        header: header(9, 10, "tb3_0/map"),
        poses: vec![
            pose(1.0, 2.0, 0.0, [0.0, 0.0, 0.0, 1.0]),
            pose(-3.0, 4.5, 0.0, [0.0, 0.0, 1.0, 0.0]),
        ],
    }
}

/// Encodes to the golden bytes, and decodes them back to the value.
fn check<M: Message + PartialEq + std::fmt::Debug>(golden: &[u8], value: &M) {
    assert_eq!(msg::encode(value).unwrap(), golden, "{}", M::TYPE_NAME);
    assert_eq!(
        &msg::decode::<M>(golden).unwrap(),
        value,
        "{}",
        M::TYPE_NAME
    );
    // Every strict prefix but the padding-sized ones is an error, never a panic.
    for cut in 0..golden.len().saturating_sub(3) {
        assert!(
            msg::decode::<M>(&golden[..cut]).is_err(),
            "{} cut at {cut}",
            M::TYPE_NAME
        );
    }
}

#[test]
fn string_matches_rosbags() {
    check(
        include_bytes!("golden/string.cdr"),
        &StringMsg {
            data: "hello".to_owned(),
        },
    );
}

#[test]
fn occupancy_grid_matches_rosbags() {
    check(include_bytes!("golden/occupancy_grid.cdr"), &grid());
    assert_eq!(
        msg::encode_grid(&grid()).unwrap(),
        include_bytes!("golden/occupancy_grid.cdr")
    );
}

#[test]
fn tf_message_matches_rosbags() {
    check(include_bytes!("golden/tf_message.cdr"), &tf_message());
    check(
        include_bytes!("golden/empty_tf_message.cdr"),
        &TfMessage::default(),
    );
}

#[test]
fn pose_stamped_matches_rosbags() {
    check(include_bytes!("golden/pose_stamped.cdr"), &pose_stamped());
}

#[test]
fn pose_array_matches_rosbags() {
    check(include_bytes!("golden/pose_array.cdr"), &pose_array());
}

#[test]
fn every_type_hash_matches_rosbags() {
    let hashes = include_str!("golden/hashes.txt");
    let mut checked = 0;
    for line in hashes.lines() {
        let (type_name, hash) = line.split_once(' ').unwrap();
        assert_eq!(rihs01(type_name).unwrap(), hash, "{type_name}");
        checked += 1;
    }
    assert_eq!(checked, 10);
}

#[test]
fn a_grid_claiming_four_billion_cells_is_refused_cheaply() {
    let mut bytes = include_bytes!("golden/occupancy_grid.cdr").to_vec();
    // The data's count sits right before the 6 cells at the end.
    let at = bytes.len() - 6 - 4;
    bytes[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(
        msg::decode::<OccupancyGrid>(&bytes),
        Err(ros2::CdrError::TooLong { .. })
    ));
}

#[test]
fn a_tf_message_claiming_four_billion_transforms_is_refused_cheaply() {
    let mut bytes = include_bytes!("golden/tf_message.cdr").to_vec();
    bytes[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(
        msg::decode::<TfMessage>(&bytes),
        Err(ros2::CdrError::TooLong { .. })
    ));
}

fn finite() -> impl Strategy<Value = f64> {
    -1e6f64..1e6
}

fn any_pose() -> impl Strategy<Value = Pose> {
    prop::array::uniform7(finite()).prop_map(|v| pose(v[0], v[1], v[2], [v[3], v[4], v[5], v[6]]))
}

fn any_header() -> impl Strategy<Value = Header> {
    (any::<i32>(), any::<u32>(), "[a-z_/]{0,12}").prop_map(|(s, n, f)| header(s, n, &f))
}

proptest! {
    #[test]
    fn grids_round_trip(
        h in any_header(),
        origin in any_pose(),
        res in 0.001f32..1.0,
        data in prop::collection::vec(any::<i8>(), 0..200),
    ) {
        let g = OccupancyGrid {
            header: h,
            info: MapMetaData {
                map_load_time: Time::default(),
                resolution: res,
                width: data.len() as u32,
                height: 1,
                origin,
            },
            data,
        };
        prop_assert_eq!(msg::decode::<OccupancyGrid>(&msg::encode(&g).unwrap()).unwrap(), g);
    }

    #[test]
    fn tf_messages_round_trip(
        items in prop::collection::vec((any_header(), "[a-z_]{0,9}", any_pose()), 0..6),
    ) {
        let m = TfMessage {
            transforms: items
                .into_iter()
                .map(|(header, child, p)| TransformStamped {
                    header,
                    child_frame_id: child,
                    transform: Transform {
                        translation: Vector3 { x: p.position.x, y: p.position.y, z: p.position.z },
                        rotation: p.orientation,
                    },
                })
                .collect(),
        };
        prop_assert_eq!(msg::decode::<TfMessage>(&msg::encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn pose_arrays_round_trip(h in any_header(), poses in prop::collection::vec(any_pose(), 0..8)) {
        let m = PoseArray { header: h, poses };
        prop_assert_eq!(msg::decode::<PoseArray>(&msg::encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn garbage_is_an_error_or_a_message_never_a_panic(
        body in prop::collection::vec(any::<u8>(), 0..400),
    ) {
        let mut payload = vec![0, 1, 0, 0];
        payload.extend(body);
        // Whatever comes back, it came back.
        let _ = msg::decode::<OccupancyGrid>(&payload);
        let _ = msg::decode::<TfMessage>(&payload);
        let _ = msg::decode::<PoseArray>(&payload);
        let _ = msg::decode::<PoseStamped>(&payload);
    }

    #[test]
    fn flipped_bytes_of_a_golden_grid_never_panic(at in 0usize..110, bit in 0u8..8) {
        let mut bytes = include_bytes!("golden/occupancy_grid.cdr").to_vec();
        bytes[at] ^= 1 << bit;
        if let Ok(g) = msg::decode::<OccupancyGrid>(&bytes) {
            prop_assert!(g.data.len() <= bytes.len());
        }
    }
}
