//! The agent beside a ROS 2 robot, over real Zenoh sessions on loopback.
//!
//! A plain Zenoh session plays the robot as rmw_zenoh would (node and publisher liveliness
//! tokens, data keys with the type hashes, the 33-byte attachment, an advanced publisher with
//! a cache for the latched `/map`): it publishes robot 0's map of `fixtures/cases/
//! trio_freiburg` and its TF. Agent r0 reads them through `--ros2`'s source; agent r1 has the
//! overlapping map. Once r0 placed r1, a late-joining session subscribes (transient local) to
//! the merged map and `/tf_static` and checks them against the case's truth.
//!
//! The keys here are written out by hand, with the hashes `rosbags` computed
//! (`agent/ros2/tests/golden/hashes.txt`), so that they check the agent's, not repeat them.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use agent::clock::SystemClock;
use agent::http::View;
use agent::mesh::zenoh::{ZenohMesh, ZenohSettings};
use agent::node::{Node, Now};
use agent::ros2_node::{self, Ros2Config, Ros2Settings};
use agent::runtime::{self, RuntimeOptions};
use agent::source::ChannelSource;
use agent::status::StatusJson;
use engine::geometry::{Se2, se2, xytheta};
use protocol::{RobotId, SwarmId};
use ros2::msg::{self, Header, Quaternion, TfMessage, Time, Transform, TransformStamped, Vector3};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use support::live;
use support::{assert_close, map_of_robot};
use tokio::sync::watch;
use zenoh::Wait;
use zenoh_ext::{
    AdvancedPublisherBuilderExt, AdvancedSubscriberBuilderExt, CacheConfig, HistoryConfig,
    MissDetectionConfig,
};

const DEADLINE: Duration = Duration::from_secs(60);

const GRID_HASH: &str = "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7";
const TF_HASH: &str = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087";
const POSE_ARRAY_HASH: &str =
    "RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0";

/// The robot's TF: map -> odom -> base_link.
fn map_from_odom() -> Se2 {
    se2(1.0, 2.0, 0.3)
}
fn odom_from_base() -> Se2 {
    se2(0.5, -0.25, 0.1)
}

fn robot(i: usize) -> RobotId {
    RobotId::new(&format!("r{i}")).unwrap()
}

fn node(swarm: &SwarmId, i: usize) -> Node {
    live::node(swarm, robot(i), 2000 + i as u64)
}

fn loopback(locators: &[String]) -> String {
    locators
        .iter()
        .find(|l| l.starts_with("tcp/127.0.0.1:"))
        .cloned()
        .unwrap_or_else(|| panic!("no loopback locator in {locators:?}"))
}

/// A plain peer session on loopback that connects to `hub`.
async fn plain_session(hub: &str) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"peer\"").unwrap();
    config
        .insert_json5("listen/endpoints", "[\"tcp/127.0.0.1:0\"]")
        .unwrap();
    config
        .insert_json5("connect/endpoints", &format!("[\"{hub}\"]"))
        .unwrap();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    // As rmw_zenoh's default session config.
    config.insert_json5("timestamping/enabled", "true").unwrap();
    zenoh::open(config).await.unwrap()
}

/// rmw_zenoh's attachment, byte by byte: seq i64 LE, timestamp i64 LE, 16, GID.
fn attachment(seq: i64) -> Vec<u8> {
    let mut a = Vec::with_capacity(33);
    a.extend_from_slice(&seq.to_le_bytes());
    a.extend_from_slice(&1_700_000_000_000_000_000i64.to_le_bytes());
    a.push(16);
    a.extend_from_slice(&[0xab; 16]);
    a
}

fn transform(parent: &str, child: &str, t: &Se2) -> TransformStamped {
    let (x, y, theta) = xytheta(t);
    TransformStamped {
        header: Header {
            stamp: Time::default(),
            frame_id: parent.to_owned(),
        },
        child_frame_id: child.to_owned(),
        transform: Transform {
            translation: Vector3 { x, y, z: 0.0 },
            rotation: Quaternion::from_yaw(theta),
        },
    }
}

fn ros2_settings() -> Ros2Settings {
    Ros2Settings::resolve(
        &Ros2Config {
            enabled: true,
            publish_interval_ms: 200,
            ..Ros2Config::default()
        },
        20_000,
    )
    .unwrap()
}

async fn stop_future(mut stop: watch::Receiver<bool>) {
    while !*stop.borrow_and_update() {
        if stop.changed().await.is_err() {
            break;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_ros2_robot_gets_the_merged_map_and_its_teammates_frames() {
    let swarm = SwarmId::new(&format!("ros{}", std::process::id())).unwrap();
    let listen = vec!["tcp/127.0.0.1:0".to_owned()];
    let mesh0 = ZenohMesh::open(
        &ZenohSettings {
            listen: listen.clone(),
            ..ZenohSettings::default()
        },
        &swarm,
        &robot(0),
    )
    .await
    .unwrap();
    let hub = loopback(&mesh0.locators().await);

    // The ROS 2 robot, as rmw_zenoh declares a latched /map publisher and a /tf one.
    let rosbot = plain_session(&hub).await;
    let zid = rosbot.zid().to_string();
    let _node_token = rosbot
        .liveliness()
        .declare_token(format!("@ros2_lv/0/{zid}/0/0/NN/%/%/slam_toolbox"))
        .await
        .unwrap();
    let map_key = format!("0/map/nav_msgs::msg::dds_::OccupancyGrid_/{GRID_HASH}");
    let _map_token = rosbot
        .liveliness()
        .declare_token(format!(
            "@ros2_lv/0/{zid}/0/1/MP/%/%/slam_toolbox/%map/nav_msgs::msg::dds_::OccupancyGrid_/{GRID_HASH}/:1:,1:,:,:,,"
        ))
        .await
        .unwrap();
    let map_publisher = rosbot
        .declare_publisher(map_key)
        .advanced()
        .cache(CacheConfig::default().max_samples(1))
        .publisher_detection()
        // As rmw_zenoh for reliable transient local: sporadic heartbeats every 500 ms.
        .sample_miss_detection(
            MissDetectionConfig::default().sporadic_heartbeat(Duration::from_millis(500)),
        )
        .await
        .unwrap();
    let own_map = map_of_robot(0);
    let grid = msg::encode(&ros2_node_grid(&own_map)).unwrap();
    // Published before the agent listens: it must come from the cache (transient local).
    map_publisher
        .put(grid)
        .attachment(attachment(1))
        .await
        .unwrap();
    let tf_key = format!("0/tf/tf2_msgs::msg::dds_::TFMessage_/{TF_HASH}");
    let tf_publisher = rosbot.declare_publisher(tf_key.clone()).await.unwrap();
    let tf = msg::encode(&TfMessage {
        transforms: vec![
            transform("map", "odom", &map_from_odom()),
            transform("odom", "base_link", &odom_from_base()),
        ],
    })
    .unwrap();
    // A TF of four billion transforms, and a sample without rmw_zenoh's attachment: both
    // refused and counted, neither a crash.
    let mut hostile = tf.clone();
    hostile[4..8].copy_from_slice(&u32::MAX.to_le_bytes());

    // Agent r0 reads the robot through ROS 2; agent r1 has the overlapping map.
    let (source, sinks) = ros2_node::open(mesh0.session(), &ros2_settings())
        .await
        .unwrap();
    let source_stats = source.stats();
    let mesh1 = ZenohMesh::open(
        &ZenohSettings {
            listen,
            connect: vec![hub.clone()],
            ..ZenohSettings::default()
        },
        &swarm,
        &robot(1),
    )
    .await
    .unwrap();
    // The teammates topic is volatile: listen from the start, keep the latest.
    let teammates: Arc<Mutex<Option<msg::PoseArray>>> = Arc::default();
    let seen = teammates.clone();
    let _teammates_sub = rosbot
        .declare_subscriber(format!(
            "0/swarm/teammates/geometry_msgs::msg::dds_::PoseArray_/{POSE_ARRAY_HASH}"
        ))
        .callback(move |s| {
            if let Ok(m) = msg::decode(&s.payload().to_bytes()) {
                *seen.lock().unwrap() = Some(m);
            }
        })
        .await
        .unwrap();

    let (stop_tx, stop_rx) = watch::channel(false);
    let clock = SystemClock::shared();
    let node0 = node(&swarm, 0);
    let (view0_tx, view0) = watch::channel(Arc::new(View {
        status: StatusJson::of(&node0, Now::of(&*clock)),
        merged: None,
    }));
    let sink_task = tokio::spawn(sinks.run(view0.clone(), stop_future(stop_rx.clone())));
    let agent0 = tokio::spawn(runtime::run(
        node0,
        mesh0,
        source,
        clock.clone(),
        RuntimeOptions::default(),
        view0_tx,
        stop_future(stop_rx.clone()),
    ));
    let node1 = node(&swarm, 1);
    let (source1, handle1) = ChannelSource::new();
    handle1.set_grid(map_of_robot(1));
    let r1_pose = se2(-2.0, 1.0, 0.7);
    handle1.set_pose(
        r1_pose,
        [0.0025, 0.0, 0.0, 0.0, 0.0025, 0.0, 0.0, 0.0, 0.0027],
    );
    let (view1_tx, _view1) = watch::channel(Arc::new(View {
        status: StatusJson::of(&node1, Now::of(&*clock)),
        merged: None,
    }));
    let agent1 = tokio::spawn(runtime::run(
        node1,
        mesh1,
        source1,
        clock,
        RuntimeOptions::default(),
        view1_tx,
        stop_future(stop_rx),
    ));

    // The robot's TF streams, as a robot's does; the hostile samples go out once.
    let start = Instant::now();
    let mut hostile_sent = false;
    let status = loop {
        tf_publisher
            .put(tf.clone())
            .attachment(attachment(2))
            .await
            .unwrap();
        if !hostile_sent && start.elapsed() > Duration::from_secs(1) {
            tf_publisher
                .put(hostile.clone())
                .attachment(attachment(3))
                .await
                .unwrap();
            tf_publisher.put(tf.clone()).await.unwrap();
            hostile_sent = true;
        }
        let status = view0.borrow().status.clone();
        let placed = status
            .peers
            .iter()
            .any(|p| p.id == "r1" && p.merged && p.pose.is_some());
        if placed && hostile_sent && teammates.lock().unwrap().is_some() {
            break status;
        }
        assert!(
            start.elapsed() < DEADLINE,
            "r0 did not place r1: {status:#?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };

    // The pose came from TF: map <- odom <- base_link.
    let pose = status.pose.expect("a pose from TF");
    let (x, y, th) = xytheta(&(map_from_odom() * odom_from_base()));
    assert!(
        (pose.x - x).abs() < 1e-6 && (pose.y - y).abs() < 1e-6 && (pose.theta - th).abs() < 1e-6,
        "{pose:?}"
    );
    assert!(source_stats.maps.load(Ordering::Relaxed) >= 1);
    assert!(
        source_stats.rejected.load(Ordering::Relaxed) >= 2,
        "the hostile and the unattached samples are counted"
    );

    // A late joiner: RViz opening now, subscribing transient local.
    let late = plain_session(&hub).await;
    let (merged_tx, merged_rx) = std::sync::mpsc::sync_channel::<(Vec<u8>, Vec<u8>)>(4);
    let _merged_sub = late
        .declare_subscriber(format!(
            "0/swarm/merged_map/nav_msgs::msg::dds_::OccupancyGrid_/{GRID_HASH}"
        ))
        .history(HistoryConfig::default().detect_late_publishers())
        .callback(move |s| {
            let attachment = s
                .attachment()
                .map(|a| a.to_bytes().to_vec())
                .unwrap_or_default();
            merged_tx
                .try_send((s.payload().to_bytes().to_vec(), attachment))
                .ok();
        })
        .await
        .unwrap();
    let (tf_tx, tf_rx) = std::sync::mpsc::sync_channel::<Vec<u8>>(16);
    let _tf_sub = late
        .declare_subscriber(format!(
            "0/tf_static/tf2_msgs::msg::dds_::TFMessage_/{TF_HASH}"
        ))
        .history(HistoryConfig::default().detect_late_publishers())
        .callback(move |s| {
            tf_tx.try_send(s.payload().to_bytes().to_vec()).ok();
        })
        .await
        .unwrap();
    // The cache may still hold a merged map from before the peer was placed (the sink
    // publishes what changed once per interval): take samples until one holds the peer's map.
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut known = 0;
    while known <= own_map.census().known_cells() {
        let (payload, attachment) = merged_rx
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .unwrap_or_else(|_| {
                panic!("no merged map holding more than the robot's own (last: {known} known)")
            });
        assert_eq!(attachment.len(), 33, "rmw_zenoh's attachment");
        assert_eq!(attachment[16], 16);
        assert!(i64::from_le_bytes(attachment[..8].try_into().unwrap()) >= 1);
        let merged: msg::OccupancyGrid = msg::decode(&payload).unwrap();
        assert_eq!(merged.header.frame_id, "map");
        assert!((f64::from(merged.info.resolution) - 0.05).abs() < 1e-6);
        assert_eq!(
            merged.data.len(),
            merged.info.width as usize * merged.info.height as usize
        );
        known = merged.data.iter().filter(|v| **v >= 0).count();
    }
    // The peer's frame, against the truth.
    let deadline = Instant::now() + Duration::from_secs(10);
    let r1_map = loop {
        let payload = tf_rx
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .expect("a TFMessage on /tf_static");
        let m: TfMessage = msg::decode(&payload).unwrap();
        if let Some(t) = m.transforms.iter().find(|t| t.child_frame_id == "r1/map") {
            break t.clone();
        }
    };
    assert_eq!(r1_map.header.frame_id, "map");
    let t = &r1_map.transform;
    let map_from_r1 = se2(t.translation.x, t.translation.y, t.rotation.yaw());
    assert_close(0, 1, &map_from_r1);
    // Teammates: r1's pose in r0's map frame.
    let poses = teammates.lock().unwrap().clone().unwrap();
    assert_eq!(poses.header.frame_id, "map");
    assert_eq!(poses.poses.len(), 1);
    let p = &poses.poses[0];
    let expected = map_from_r1 * r1_pose;
    let (ex, ey, _) = xytheta(&expected);
    assert!(
        (p.position.x - ex).abs() < 0.05 && (p.position.y - ey).abs() < 0.05,
        "{p:?} vs {expected:?}"
    );

    // The ROS graph sees the agent's node, its subscription to /map and its merged map.
    let tokens: Vec<String> = late
        .liveliness()
        .get("@ros2_lv/0/**")
        .timeout(Duration::from_secs(2))
        .wait()
        .unwrap()
        .iter()
        .filter_map(|r| r.into_result().ok())
        .map(|s| s.key_expr().to_string())
        .collect();
    let has = |suffix: &str| tokens.iter().any(|t| t.ends_with(suffix));
    assert!(has("/NN/%/%/swarm_agent"), "{tokens:#?}");
    assert!(
        has(&format!(
            "/MS/%/%/swarm_agent/%map/nav_msgs::msg::dds_::OccupancyGrid_/{GRID_HASH}/:1:,1:,:,:,,"
        )),
        "{tokens:#?}"
    );
    assert!(
        has(&format!(
            "/MP/%/%/swarm_agent/%swarm%merged_map/nav_msgs::msg::dds_::OccupancyGrid_/{GRID_HASH}/:1:,1:,:,:,,"
        )),
        "{tokens:#?}"
    );

    stop_tx.send(true).unwrap();
    for task in [agent0, agent1] {
        tokio::time::timeout(Duration::from_secs(10), task)
            .await
            .expect("the agent stops promptly")
            .unwrap();
    }
    tokio::time::timeout(Duration::from_secs(5), sink_task)
        .await
        .expect("the sinks stop promptly")
        .unwrap();
}

/// The robot's grid as its SLAM node would publish it.
fn ros2_node_grid(grid: &engine::grid::OccupancyGrid) -> msg::OccupancyGrid {
    let g = grid.geometry();
    let (x, y, theta) = xytheta(&g.map_from_grid());
    msg::OccupancyGrid {
        header: Header {
            stamp: Time::default(),
            frame_id: "map".to_owned(),
        },
        info: msg::MapMetaData {
            map_load_time: Time::default(),
            resolution: g.res_m_per_cell() as f32,
            width: g.width(),
            height: g.height(),
            origin: msg::Pose {
                position: msg::Point { x, y, z: 0.0 },
                orientation: Quaternion::from_yaw(theta),
            },
        },
        data: grid.cells().to_vec(),
    }
}
