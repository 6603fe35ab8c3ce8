//! A stand-in ROS 2 robot for demos: publishes a map_server map as a SLAM node on rmw_zenoh
//! would (latched `OccupancyGrid` on `<namespace>/map`, with the node's and publisher's
//! liveliness tokens and rmw_zenoh's attachment) and its TF (`map -> odom -> base_link`) at
//! 10 Hz, until Ctrl-C. `scripts/ros2-demo.sh` runs three of them beside three
//! `swarm-agent run --ros2`; with a real rmw_zenoh router, RViz can watch.
//!
//! ```sh
//! cargo run --example ros2_robot -- --map fixtures/cases/trio_freiburg/map_2.yaml \
//!     --namespace r0 --connect tcp/127.0.0.1:7447
//! ```

use anyhow::{Context, Result, bail};
use clap::Parser;
use engine::geometry::xytheta;
use ros2::msg::{self, Header, Quaternion, TfMessage, Time, Transform, TransformStamped, Vector3};
use ros2::rmw::{self, Attachment, Endpoint, NodeIdentity};
use std::path::PathBuf;
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use zenoh_ext::{AdvancedPublisherBuilderExt, CacheConfig, MissDetectionConfig};

#[derive(Parser)]
struct Args {
    /// The robot's map (map_server YAML).
    #[arg(long)]
    map: PathBuf,
    /// The robot's namespace.
    #[arg(long, default_value = "")]
    namespace: String,
    /// ROS domain id.
    #[arg(long, default_value_t = 0)]
    domain: u32,
    /// Zenoh endpoint to connect to (a router, or an agent's listener).
    #[arg(long)]
    connect: Vec<String>,
    /// The robot's pose in its map frame, `x,y,theta`.
    #[arg(long, default_value = "0,0,0", allow_hyphen_values = true)]
    pose: String,
}

fn now_nanos() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

fn parse_pose(s: &str) -> Result<[f64; 3]> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("`{s}` is not x,y,theta"))?;
    match v.as_slice() {
        [x, y, th] if v.iter().all(|v| v.is_finite()) => Ok([*x, *y, *th]),
        _ => bail!("`{s}` is not x,y,theta"),
    }
}

/// A publisher as rmw_zenoh declares one, with its token and attachment sequence.
struct Publisher {
    inner: zenoh_ext::AdvancedPublisher<'static>,
    _token: zenoh::liveliness::LivelinessToken,
    gid: [u8; 16],
    sequence: i64,
}

impl Publisher {
    async fn declare(
        session: &zenoh::Session,
        node: &NodeIdentity,
        id: u32,
        topic: &str,
        type_name: &str,
        qos: rmw::Qos,
    ) -> Result<Self> {
        let hash = ros2::typehash::rihs01(type_name)?;
        let key = rmw::topic_key(node.domain, topic, type_name, &hash);
        let token =
            rmw::endpoint_token(node, id, Endpoint::Publisher, topic, type_name, &hash, qos);
        let mut builder = session.declare_publisher(key).advanced();
        if qos.transient_local {
            builder = builder
                .cache(CacheConfig::default().max_samples(1))
                .publisher_detection()
                .sample_miss_detection(
                    MissDetectionConfig::default().sporadic_heartbeat(Duration::from_millis(500)),
                );
        }
        let inner = builder.await.map_err(|e| anyhow::anyhow!("{e}"))?;
        let _token = session
            .liveliness()
            .declare_token(token.clone())
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(Self {
            inner,
            _token,
            gid: rmw::gid_of(&token),
            sequence: 1,
        })
    }

    async fn put(&mut self, payload: Vec<u8>) -> Result<()> {
        let attachment = Attachment {
            sequence: self.sequence,
            source_timestamp_ns: now_nanos(),
            gid: self.gid,
        };
        self.sequence += 1;
        self.inner
            .put(payload)
            .attachment(attachment.to_bytes().to_vec())
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))
    }
}

fn transform(parent: &str, child: &str, [x, y, theta]: [f64; 3], stamp: Time) -> TransformStamped {
    TransformStamped {
        header: Header {
            stamp,
            frame_id: parent.to_owned(),
        },
        child_frame_id: child.to_owned(),
        transform: Transform {
            translation: Vector3 { x, y, z: 0.0 },
            rotation: Quaternion::from_yaw(theta),
        },
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let pose = parse_pose(&args.pose)?;
    let map = agent::mapfile::load_map(&args.map, &agent::mapfile::LoadOptions::default())?;
    let namespace = rmw::namespace(&args.namespace)?;
    let mut config = zenoh::Config::default();
    let set = |config: &mut zenoh::Config, key: &str, value: String| {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("{key}: {e}"))
    };
    set(&mut config, "mode", "\"peer\"".to_owned())?;
    set(
        &mut config,
        "connect/endpoints",
        serde_json::to_string(&args.connect)?,
    )?;
    set(&mut config, "listen/endpoints", "[]".to_owned())?;
    set(&mut config, "timestamping/enabled", "true".to_owned())?;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let node = NodeIdentity {
        domain: args.domain,
        zid: session.zid().to_string(),
        node_id: 0,
        namespace: namespace.clone(),
        name: "slam_stand_in".to_owned(),
    };
    let _node_token = session
        .liveliness()
        .declare_token(rmw::node_token(&node))
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let latched = rmw::Qos {
        reliable: true,
        transient_local: true,
        depth: 1,
    };
    let volatile = rmw::Qos {
        reliable: true,
        transient_local: false,
        depth: 100,
    };
    let map_topic = rmw::resolve_topic(&namespace, "map")?;
    let tf_topic = rmw::resolve_topic(&namespace, "tf")?;
    let mut map_pub = Publisher::declare(
        &session,
        &node,
        1,
        &map_topic,
        "nav_msgs/msg/OccupancyGrid",
        latched,
    )
    .await?;
    let mut tf_pub = Publisher::declare(
        &session,
        &node,
        2,
        &tf_topic,
        "tf2_msgs/msg/TFMessage",
        volatile,
    )
    .await?;
    let g = map.grid.geometry();
    let (ox, oy, oth) = xytheta(&g.map_from_grid());
    let stamp = Time::from_nanos(now_nanos());
    let grid = msg::OccupancyGrid {
        header: Header {
            stamp,
            frame_id: "map".to_owned(),
        },
        info: msg::MapMetaData {
            map_load_time: stamp,
            resolution: g.res_m_per_cell() as f32,
            width: g.width(),
            height: g.height(),
            origin: msg::Pose {
                position: msg::Point {
                    x: ox,
                    y: oy,
                    z: 0.0,
                },
                orientation: Quaternion::from_yaw(oth),
            },
        },
        data: map.grid.cells().to_vec(),
    };
    map_pub.put(msg::encode_grid(&grid)?).await?;
    tracing::info!(topic = %map_topic, width = g.width(), height = g.height(), "map published (latched)");
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    loop {
        tokio::select! {
            // Ctrl-C ends the stand-in.
            _ = tokio::signal::ctrl_c() => break,
            // TF at 10 Hz, as a robot's odometry would.
            _ = tick.tick() => {
                let stamp = Time::from_nanos(now_nanos());
                let tf = TfMessage {
                    transforms: vec![
                        transform("map", "odom", [0.0, 0.0, 0.0], stamp),
                        transform("odom", "base_link", pose, stamp),
                    ],
                };
                tf_pub.put(msg::encode(&tf)?).await?;
            }
        }
    }
    session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}
