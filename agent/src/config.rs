//! `swarm-agent run`'s configuration: a TOML file, every key also a flag and an environment
//! variable `SWARM_<KEY>`, with flag > environment > file > default.
//!
//! [`Config`] is the file's shape (an edge type, with serde); [`RunArgs`] the flags (clap reads
//! the environment too); [`Config::overlay`] applies the flags; [`Config::resolve`] checks
//! everything and gives [`Settings`], the typed values the runtime uses.

use crate::mesh::zenoh::{TlsSettings, ZenohSettings};
use crate::node::{NodeConfig, Timing};
pub use crate::ros2_node::Ros2Config;
use crate::ros2_node::Ros2Settings;
use clap::Args;
use engine::merge::MergeOptions;
use protocol::{RobotId, SwarmId};
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The default config, with every key commented; `swarm-agent config --print-default`.
pub const DEFAULT_TOML: &str = r#"# swarm-agent configuration. Every key is also a flag (--robot-id, --merge-hz, ...) and an
# environment variable (SWARM_ROBOT_ID, SWARM_MERGE_HZ, ...); flag > environment > file > default.

# This robot's id, [a-z0-9_-]{1,32}, unique in the swarm.
# Default: the hostname plus the first 6 hex digits of /etc/machine-id ("raspberrypi-3fa9c2").
# robot_id = "tb3-0"

# Swarm id: namespaces every key, so two swarms can share a LAN.
swarm = "default"

[map]
# The robot's own map: a map_server YAML, re-read when it changes. Without one the agent
# still relays and shows its peers, but merges nothing (a merge needs a map frame of its own).
# file = "/var/lib/swarm-agent/map.yaml"
# How often to look for a new map file, milliseconds.
check_interval_ms = 1000
# Refuse map images wider or taller than this many cells.
max_side_cells = 20000

[zenoh]
# Endpoints to listen on, e.g. ["tcp/0.0.0.0:7447"]. Empty: Zenoh's default.
listen = []
# Endpoints to connect to: peers or a Zenoh router (several LANs, rmw_zenoh set-ups).
connect = []
# Find peers on the LAN by UDP multicast scouting.
multicast = true
# A Zenoh JSON5 configuration file to start from; the keys above are applied on top.
# config_file = "/etc/swarm-agent/zenoh.json5"

[zenoh.tls]
# Mutual TLS with the swarm's own CA (make it with deploy/tls-certs.sh): links only over TLS
# (listen and connect endpoints tls/..., Zenoh's default listener becomes tls/[::]:0), both ends
# show a certificate the CA signed. Give all three, or none for plain TCP.
# ca = "/etc/swarm-agent/tls/ca.pem"
# cert = "/etc/swarm-agent/tls/robot.pem"
# key = "/etc/swarm-agent/tls/robot-key.pem"
# The swarm's robots, by their certificates' CN (= robot id), this robot included. With a list,
# access control is on: each robot may publish only on its own keys, and a certificate outside
# the list can neither publish, query nor hear anything. Empty: any certificate of the CA may.
robots = []

[rates]
# Recomposition of the merged map when something changed, per second.
merge_hz = 20.0
# Most grid messages (keyframes and deltas) per second.
grid_hz = 4.0
# Pose messages per second.
pose_hz = 5.0
# Least time between two runs of the merge engine (alignment, correction) for maps that
# changed, milliseconds; a map not seen before is placed at once.
estimate_interval_ms = 2000
# Links are re-sent this often for late joiners, milliseconds.
links_interval_ms = 5000
# Grid deltas between two keyframes.
keyframe_interval = 50

[merge]
# Bend peers' maps that drifted (pieces of about 8 m corrected within what drift explains)
# instead of placing each as one rigid body. Off by default: it makes merged walls sharper on
# replays of real logs, but takes about twice the CPU of rigid estimates while maps grow
# (`swarm-sim bench --bend`).
bend = false

[output]
# Folder for merged.pgm, merged.yaml and status.json, written atomically. Unset: no files.
# dir = "/var/lib/swarm-agent/out"
# How often to write them while the merged map changes, milliseconds (and always on shutdown).
interval_ms = 5000

[state]
# Keep what the agent needs to resume after a crash or a restart (peers' maps and features,
# placements, its map epoch and stream positions) in state.bin, written atomically.
enabled = true
# Its folder. Unset: the output folder (no state without either).
# dir = "/var/lib/swarm-agent"
# How often to write it while something changes, milliseconds (and always on shutdown);
# 100 to 60000.
interval_ms = 10000

[http]
# Serve the live view (/, /map.png, /status.json). Unset: off. Beyond loopback is your choice:
# the view is read-only but shows the whole map to anyone who can reach it.
# addr = "127.0.0.1:8080"

[ros2]
# Take the robot's map and pose from ROS 2 (rmw_zenoh, over this agent's Zenoh session; connect
# it to the robot's router with [zenoh] connect) and give back the merged map, teammates' poses
# and TF. A map source: not together with [map] file. See docs/ros2.md.
enabled = false
# ROS_DOMAIN_ID of the robot's ROS 2 graph.
domain_id = 0
# The robot's namespace ("" or "/" for none); relative topics below resolve in it.
namespace = ""
# This agent's node name in the ROS graph.
node_name = "swarm_agent"
# The robot's nav_msgs/msg/OccupancyGrid (transient local, as SLAM nodes publish it).
map_topic = "map"
# A geometry_msgs/msg/PoseStamped topic for the robot's pose; empty: from TF instead.
pose_topic = ""
# TF topics: the pose is map_frame <- ... <- base_frame (usually map -> odom -> base_link).
tf_topic = "tf"
tf_static_topic = "tf_static"
map_frame = "map"
odom_frame = "odom"
base_frame = "base_link"
# Where the merged map goes (nav_msgs/msg/OccupancyGrid, transient local, in map_frame).
merged_topic = "swarm/merged_map"
# Where teammates' poses go (geometry_msgs/msg/PoseArray, in map_frame). Each placed teammate's
# map also gets a TF frame "<robot>/map" under map_frame, on tf_static_topic.
teammates_topic = "swarm/teammates"
# How often to publish what changed, milliseconds.
publish_interval_ms = 1000
"#;

/// The config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// This robot's id.
    pub robot_id: Option<String>,
    /// Swarm id.
    pub swarm: String,
    /// The map source.
    pub map: MapConfig,
    /// Zenoh.
    pub zenoh: ZenohConfig,
    /// Rates.
    pub rates: RatesConfig,
    /// The merge engine.
    pub merge: MergeConfig,
    /// Output files.
    pub output: OutputConfig,
    /// Crash-safe state.
    pub state: StateConfig,
    /// HTTP view.
    pub http: HttpConfig,
    /// ROS 2.
    pub ros2: Ros2Config,
}

/// `[map]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapConfig {
    /// map_server YAML.
    pub file: Option<PathBuf>,
    /// Check interval, milliseconds.
    pub check_interval_ms: u64,
    /// Largest image side accepted.
    pub max_side_cells: u32,
}

/// `[zenoh]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohConfig {
    /// Listen endpoints.
    pub listen: Vec<String>,
    /// Connect endpoints.
    pub connect: Vec<String>,
    /// Multicast scouting.
    pub multicast: bool,
    /// Zenoh JSON5 file.
    pub config_file: Option<PathBuf>,
    /// `[zenoh.tls]`.
    pub tls: TlsConfig,
}

/// `[zenoh.tls]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TlsConfig {
    /// The swarm CA's certificate.
    pub ca: Option<PathBuf>,
    /// This robot's certificate.
    pub cert: Option<PathBuf>,
    /// Its private key.
    pub key: Option<PathBuf>,
    /// The swarm's robots (certificate CNs).
    pub robots: Vec<String>,
}

/// `[rates]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RatesConfig {
    /// Compositions per second.
    pub merge_hz: f64,
    /// Grid messages per second.
    pub grid_hz: f64,
    /// Pose messages per second.
    pub pose_hz: f64,
    /// Estimate interval, milliseconds.
    pub estimate_interval_ms: u64,
    /// Links interval, milliseconds.
    pub links_interval_ms: u64,
    /// Deltas per keyframe.
    pub keyframe_interval: u32,
}

/// `[merge]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MergeConfig {
    /// Bend peers' maps (`engine::bend`).
    pub bend: bool,
}

/// `[output]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputConfig {
    /// Folder.
    pub dir: Option<PathBuf>,
    /// Interval, milliseconds.
    pub interval_ms: u64,
}

/// `[state]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StateConfig {
    /// Keep a state file.
    pub enabled: bool,
    /// Its folder (unset: the output folder).
    pub dir: Option<PathBuf>,
    /// Interval, milliseconds.
    pub interval_ms: u64,
}

/// Bounds of `state.interval_ms`: the resumed streams' margin (`node::persist`) assumes at
/// most a minute between writes.
pub const STATE_INTERVAL_MS: std::ops::RangeInclusive<u64> = 100..=60_000;

impl Default for StateConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            dir: None,
            interval_ms: 10_000,
        }
    }
}

/// `[http]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HttpConfig {
    /// Listen address.
    pub addr: Option<String>,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            robot_id: None,
            swarm: "default".to_owned(),
            map: MapConfig::default(),
            zenoh: ZenohConfig::default(),
            rates: RatesConfig::default(),
            merge: MergeConfig::default(),
            output: OutputConfig::default(),
            state: StateConfig::default(),
            http: HttpConfig::default(),
            ros2: Ros2Config::default(),
        }
    }
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            file: None,
            check_interval_ms: 1000,
            max_side_cells: crate::mapfile::DEFAULT_MAX_SIDE_CELLS,
        }
    }
}

impl Default for ZenohConfig {
    fn default() -> Self {
        Self {
            listen: Vec::new(),
            connect: Vec::new(),
            multicast: true,
            config_file: None,
            tls: TlsConfig::default(),
        }
    }
}

impl Default for RatesConfig {
    fn default() -> Self {
        Self {
            merge_hz: 20.0,
            grid_hz: 4.0,
            pose_hz: 5.0,
            estimate_interval_ms: 2000,
            links_interval_ms: 5000,
            keyframe_interval: 50,
        }
    }
}

impl Default for OutputConfig {
    fn default() -> Self {
        Self {
            dir: None,
            interval_ms: 5000,
        }
    }
}

/// A configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not valid TOML for this config.
    #[error("config file {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What the parser said (with line and column).
        message: String,
    },
    /// A value is out of range.
    #[error("{key}: {message}")]
    Invalid {
        /// The config key.
        key: &'static str,
        /// Why.
        message: String,
    },
}

/// `swarm-agent run`'s flags; each also reads `SWARM_<KEY>` from the environment.
#[derive(Debug, Clone, Default, Args)]
pub struct RunArgs {
    /// TOML config file (see `swarm-agent config --print-default`).
    #[arg(long, env = "SWARM_CONFIG")]
    pub config: Option<PathBuf>,
    /// This robot's id, [a-z0-9_-]{1,32} [default: hostname-machineid]
    #[arg(long, env = "SWARM_ROBOT_ID")]
    pub robot_id: Option<String>,
    /// Swarm id [default: default]
    #[arg(long, env = "SWARM_SWARM")]
    pub swarm: Option<String>,
    /// The robot's map (map_server YAML), re-read when it changes.
    #[arg(long, env = "SWARM_MAP")]
    pub map: Option<PathBuf>,
    /// How often to look for a new map file, milliseconds [default: 1000]
    #[arg(long, env = "SWARM_MAP_CHECK_INTERVAL_MS")]
    pub map_check_interval_ms: Option<u64>,
    /// Refuse map images larger than this on a side [default: 20000]
    #[arg(long, env = "SWARM_MAX_SIDE_CELLS")]
    pub max_side_cells: Option<u32>,
    /// Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; comma-separated in the
    /// environment).
    #[arg(long, env = "SWARM_LISTEN", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Zenoh endpoint to connect to, e.g. tcp/192.168.1.10:7447: a peer or a router
    /// (repeatable; comma-separated in the environment).
    #[arg(long, env = "SWARM_CONNECT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// Turn off multicast scouting (use --listen/--connect or a router).
    #[arg(long)]
    pub no_multicast: bool,
    /// Multicast scouting on or off [default: true]
    #[arg(long, env = "SWARM_MULTICAST", conflicts_with = "no_multicast")]
    pub multicast: Option<bool>,
    /// A Zenoh JSON5 config file to start from.
    #[arg(long, env = "SWARM_ZENOH_CONFIG")]
    pub zenoh_config: Option<PathBuf>,
    /// The swarm CA's certificate (PEM): TLS only, with --tls-cert and --tls-key.
    #[arg(long, env = "SWARM_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// This robot's certificate (PEM), signed by the swarm CA, CN = robot id.
    #[arg(long, env = "SWARM_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// This robot's private key (PKCS#8 PEM).
    #[arg(long, env = "SWARM_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// The swarm's robot ids, for access control (repeatable; comma-separated in the
    /// environment) [default: none, no access control]
    #[arg(long, env = "SWARM_TLS_ROBOTS", value_delimiter = ',')]
    pub tls_robots: Vec<String>,
    /// Merged-map recompositions per second when something changed [default: 20]
    #[arg(long, env = "SWARM_MERGE_HZ")]
    pub merge_hz: Option<f64>,
    /// Most grid messages per second [default: 4]
    #[arg(long, env = "SWARM_GRID_HZ")]
    pub grid_hz: Option<f64>,
    /// Pose messages per second [default: 5]
    #[arg(long, env = "SWARM_POSE_HZ")]
    pub pose_hz: Option<f64>,
    /// Least time between two merge-engine runs for changed maps, milliseconds [default: 2000]
    #[arg(long, env = "SWARM_ESTIMATE_INTERVAL_MS")]
    pub estimate_interval_ms: Option<u64>,
    /// Links re-sent this often, milliseconds [default: 5000]
    #[arg(long, env = "SWARM_LINKS_INTERVAL_MS")]
    pub links_interval_ms: Option<u64>,
    /// Grid deltas between two keyframes [default: 50]
    #[arg(long, env = "SWARM_KEYFRAME_INTERVAL")]
    pub keyframe_interval: Option<u32>,
    /// Bend peers' maps that drifted instead of placing each rigidly [default: false]
    #[arg(long, env = "SWARM_BEND")]
    pub bend: Option<bool>,
    /// Folder for merged.pgm, merged.yaml and status.json.
    #[arg(long, visible_alias = "out", env = "SWARM_OUTPUT")]
    pub output: Option<PathBuf>,
    /// Output interval, milliseconds [default: 5000]
    #[arg(long, env = "SWARM_OUTPUT_INTERVAL_MS")]
    pub output_interval_ms: Option<u64>,
    /// Keep a state file to resume from after a crash [default: true]
    #[arg(long, env = "SWARM_STATE")]
    pub state: Option<bool>,
    /// Folder of the state file [default: the output folder]
    #[arg(long, env = "SWARM_STATE_DIR")]
    pub state_dir: Option<PathBuf>,
    /// State write interval, milliseconds, 100 to 60000 [default: 10000]
    #[arg(long, env = "SWARM_STATE_INTERVAL_MS")]
    pub state_interval_ms: Option<u64>,
    /// Serve the live view here, e.g. 127.0.0.1:8080 [default: off]
    #[arg(long, env = "SWARM_HTTP")]
    pub http: Option<String>,
    /// Take the map and pose from ROS 2 (rmw_zenoh) and publish the merged map back
    /// [default: false]
    #[arg(long, env = "SWARM_ROS2", num_args = 0..=1, default_missing_value = "true")]
    pub ros2: Option<bool>,
    /// ROS_DOMAIN_ID of the robot [default: 0]
    #[arg(long, env = "SWARM_ROS2_DOMAIN_ID")]
    pub ros2_domain_id: Option<u32>,
    /// The robot's ROS namespace [default: none]
    #[arg(long, env = "SWARM_ROS2_NAMESPACE")]
    pub ros2_namespace: Option<String>,
    /// This agent's ROS node name [default: swarm_agent]
    #[arg(long, env = "SWARM_ROS2_NODE_NAME")]
    pub ros2_node_name: Option<String>,
    /// The robot's OccupancyGrid topic [default: map]
    #[arg(long, env = "SWARM_ROS2_MAP_TOPIC")]
    pub ros2_map_topic: Option<String>,
    /// A PoseStamped topic for the pose instead of TF [default: none]
    #[arg(long, env = "SWARM_ROS2_POSE_TOPIC")]
    pub ros2_pose_topic: Option<String>,
    /// TF topic [default: tf]
    #[arg(long, env = "SWARM_ROS2_TF_TOPIC")]
    pub ros2_tf_topic: Option<String>,
    /// Static TF topic [default: tf_static]
    #[arg(long, env = "SWARM_ROS2_TF_STATIC_TOPIC")]
    pub ros2_tf_static_topic: Option<String>,
    /// The robot's map frame [default: map]
    #[arg(long, env = "SWARM_ROS2_MAP_FRAME")]
    pub ros2_map_frame: Option<String>,
    /// The robot's odometry frame [default: odom]
    #[arg(long, env = "SWARM_ROS2_ODOM_FRAME")]
    pub ros2_odom_frame: Option<String>,
    /// The robot's base frame [default: base_link]
    #[arg(long, env = "SWARM_ROS2_BASE_FRAME")]
    pub ros2_base_frame: Option<String>,
    /// Merged map topic [default: swarm/merged_map]
    #[arg(long, env = "SWARM_ROS2_MERGED_TOPIC")]
    pub ros2_merged_topic: Option<String>,
    /// Teammates' poses topic [default: swarm/teammates]
    #[arg(long, env = "SWARM_ROS2_TEAMMATES_TOPIC")]
    pub ros2_teammates_topic: Option<String>,
    /// How often to publish to ROS 2, milliseconds [default: 1000]
    #[arg(long, env = "SWARM_ROS2_PUBLISH_INTERVAL_MS")]
    pub ros2_publish_interval_ms: Option<u64>,
}

/// Everything the runtime needs, checked.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The node.
    pub node: NodeConfig,
    /// The Zenoh session.
    pub zenoh: ZenohSettings,
    /// The map file.
    pub map_file: Option<PathBuf>,
    /// How often to check it.
    pub map_check_interval: Duration,
    /// Largest image side.
    pub max_side_cells: u32,
    /// Output folder.
    pub output_dir: Option<PathBuf>,
    /// Output interval.
    pub output_interval: Duration,
    /// Folder of the state file, if one is kept.
    pub state_dir: Option<PathBuf>,
    /// State write interval.
    pub state_interval: Duration,
    /// HTTP address.
    pub http: Option<SocketAddr>,
    /// ROS 2, when it is the map source.
    pub ros2: Option<Ros2Settings>,
}

impl Config {
    /// Reads a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })
    }

    /// The file's config (or the defaults) with the flags and environment on top.
    pub fn from_args(args: &RunArgs) -> Result<Self, ConfigError> {
        let mut config = match &args.config {
            Some(path) => Self::load(path)?,
            None => Self::default(),
        };
        config.overlay(args);
        Ok(config)
    }

    /// Applies flags (and the environment, which clap already folded into them).
    pub fn overlay(&mut self, args: &RunArgs) {
        fn set<T: Clone>(slot: &mut T, value: &Option<T>) {
            if let Some(v) = value {
                *slot = v.clone();
            }
        }
        if args.robot_id.is_some() {
            self.robot_id.clone_from(&args.robot_id);
        }
        set(&mut self.swarm, &args.swarm);
        if args.map.is_some() {
            self.map.file.clone_from(&args.map);
        }
        set(&mut self.map.check_interval_ms, &args.map_check_interval_ms);
        set(&mut self.map.max_side_cells, &args.max_side_cells);
        if !args.listen.is_empty() {
            self.zenoh.listen.clone_from(&args.listen);
        }
        if !args.connect.is_empty() {
            self.zenoh.connect.clone_from(&args.connect);
        }
        set(&mut self.zenoh.multicast, &args.multicast);
        if args.no_multicast {
            self.zenoh.multicast = false;
        }
        if args.zenoh_config.is_some() {
            self.zenoh.config_file.clone_from(&args.zenoh_config);
        }
        let tls = &mut self.zenoh.tls;
        for (slot, flag) in [
            (&mut tls.ca, &args.tls_ca),
            (&mut tls.cert, &args.tls_cert),
            (&mut tls.key, &args.tls_key),
        ] {
            if flag.is_some() {
                slot.clone_from(flag);
            }
        }
        if !args.tls_robots.is_empty() {
            tls.robots.clone_from(&args.tls_robots);
        }
        set(&mut self.rates.merge_hz, &args.merge_hz);
        set(&mut self.rates.grid_hz, &args.grid_hz);
        set(&mut self.rates.pose_hz, &args.pose_hz);
        set(
            &mut self.rates.estimate_interval_ms,
            &args.estimate_interval_ms,
        );
        set(&mut self.rates.links_interval_ms, &args.links_interval_ms);
        set(&mut self.rates.keyframe_interval, &args.keyframe_interval);
        set(&mut self.merge.bend, &args.bend);
        if args.output.is_some() {
            self.output.dir.clone_from(&args.output);
        }
        set(&mut self.output.interval_ms, &args.output_interval_ms);
        set(&mut self.state.enabled, &args.state);
        if args.state_dir.is_some() {
            self.state.dir.clone_from(&args.state_dir);
        }
        set(&mut self.state.interval_ms, &args.state_interval_ms);
        if args.http.is_some() {
            self.http.addr.clone_from(&args.http);
        }
        let r = &mut self.ros2;
        set(&mut r.enabled, &args.ros2);
        set(&mut r.domain_id, &args.ros2_domain_id);
        set(&mut r.namespace, &args.ros2_namespace);
        set(&mut r.node_name, &args.ros2_node_name);
        set(&mut r.map_topic, &args.ros2_map_topic);
        set(&mut r.pose_topic, &args.ros2_pose_topic);
        set(&mut r.tf_topic, &args.ros2_tf_topic);
        set(&mut r.tf_static_topic, &args.ros2_tf_static_topic);
        set(&mut r.map_frame, &args.ros2_map_frame);
        set(&mut r.odom_frame, &args.ros2_odom_frame);
        set(&mut r.base_frame, &args.ros2_base_frame);
        set(&mut r.merged_topic, &args.ros2_merged_topic);
        set(&mut r.teammates_topic, &args.ros2_teammates_topic);
        set(&mut r.publish_interval_ms, &args.ros2_publish_interval_ms);
    }

    /// Checks every value; `epoch` is this run's map epoch.
    pub fn resolve(&self, epoch: u64) -> Result<Settings, ConfigError> {
        let robot_text = self.robot_id.clone().unwrap_or_else(default_robot_id);
        let robot = RobotId::new(&robot_text).map_err(|e| ConfigError::Invalid {
            key: "robot_id",
            message: e.to_string(),
        })?;
        let swarm = SwarmId::new(&self.swarm).map_err(|e| ConfigError::Invalid {
            key: "swarm",
            message: e.to_string(),
        })?;
        let period = |key: &'static str, hz: f64| {
            if hz.is_finite() && hz > 0.0 && hz <= 1000.0 {
                Ok(Duration::from_secs_f64(1.0 / hz))
            } else {
                Err(ConfigError::Invalid {
                    key,
                    message: format!("{hz} per second; give a rate in (0, 1000]"),
                })
            }
        };
        let http = self
            .http
            .addr
            .as_deref()
            .map(|a| {
                a.parse::<SocketAddr>().map_err(|e| ConfigError::Invalid {
                    key: "http.addr",
                    message: format!("`{a}`: {e} (give IP:PORT, e.g. 127.0.0.1:8080)"),
                })
            })
            .transpose()?;
        let ros2 = self.ros2_settings()?;
        if !STATE_INTERVAL_MS.contains(&self.state.interval_ms) {
            return Err(ConfigError::Invalid {
                key: "state.interval_ms",
                message: format!(
                    "{} ms; give {} to {}",
                    self.state.interval_ms,
                    STATE_INTERVAL_MS.start(),
                    STATE_INTERVAL_MS.end()
                ),
            });
        }
        let state_dir = self
            .state
            .enabled
            .then(|| self.state.dir.clone().or_else(|| self.output.dir.clone()))
            .flatten();
        let tls = self.tls_settings(&robot)?;
        let timing = Timing {
            grid_interval: period("rates.grid_hz", self.rates.grid_hz)?,
            pose_interval: period("rates.pose_hz", self.rates.pose_hz)?,
            links_interval: Duration::from_millis(self.rates.links_interval_ms.max(100)),
            estimate_interval: Duration::from_millis(self.rates.estimate_interval_ms),
            compose_interval: period("rates.merge_hz", self.rates.merge_hz)?,
            ..Timing::default()
        };
        Ok(Settings {
            node: NodeConfig {
                swarm,
                robot,
                epoch,
                timing,
                keyframe_interval: self.rates.keyframe_interval,
                merge: MergeOptions::default().bending(self.merge.bend),
            },
            zenoh: ZenohSettings {
                listen: self.zenoh.listen.clone(),
                connect: self.zenoh.connect.clone(),
                multicast: self.zenoh.multicast,
                config_file: self.zenoh.config_file.clone(),
                tls,
            },
            map_file: self.map.file.clone(),
            map_check_interval: Duration::from_millis(self.map.check_interval_ms.max(10)),
            max_side_cells: self.map.max_side_cells,
            output_dir: self.output.dir.clone(),
            output_interval: Duration::from_millis(self.output.interval_ms.max(100)),
            state_dir,
            state_interval: Duration::from_millis(self.state.interval_ms),
            http,
            ros2,
        })
    }

    /// `[zenoh.tls]`, checked: all three files or none, each readable, the roster valid and
    /// holding this robot, and every endpoint TLS (or loopback TCP for the ROS 2 router).
    fn tls_settings(&self, robot: &RobotId) -> Result<Option<TlsSettings>, ConfigError> {
        let t = &self.zenoh.tls;
        let (Some(ca), Some(cert), Some(key)) = (&t.ca, &t.cert, &t.key) else {
            let missing: Vec<&str> = [("ca", &t.ca), ("cert", &t.cert), ("key", &t.key)]
                .into_iter()
                .filter(|(_, path)| path.is_none())
                .map(|(name, _)| name)
                .collect();
            return match (missing.len(), t.robots.is_empty()) {
                (3, true) => Ok(None),
                (3, false) => Err(ConfigError::Invalid {
                    key: "zenoh.tls.robots",
                    message: "access control tells robots apart by their TLS certificates: \
                              give zenoh.tls ca, cert and key too"
                        .to_owned(),
                }),
                _ => Err(ConfigError::Invalid {
                    key: "zenoh.tls",
                    message: format!(
                        "give ca, cert and key together (missing: {})",
                        missing.join(", ")
                    ),
                }),
            };
        };
        for (key, path) in [
            ("zenoh.tls.ca", ca),
            ("zenoh.tls.cert", cert),
            ("zenoh.tls.key", key),
        ] {
            // Zenoh would say only that the session did not open; name the file here.
            if let Err(e) = std::fs::File::open(path) {
                return Err(ConfigError::Invalid {
                    key,
                    message: format!("cannot read {}: {e}", path.display()),
                });
            }
        }
        let roster = t
            .robots
            .iter()
            .map(|r| RobotId::new(r))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| ConfigError::Invalid {
                key: "zenoh.tls.robots",
                message: e.to_string(),
            })?;
        if !roster.is_empty() && !roster.contains(robot) {
            return Err(ConfigError::Invalid {
                key: "zenoh.tls.robots",
                message: format!("this robot, `{robot}`, is not in the list"),
            });
        }
        let local_ros2_domain = self.ros2.enabled.then_some(self.ros2.domain_id);
        for (key, endpoints) in [
            ("zenoh.listen", &self.zenoh.listen),
            ("zenoh.connect", &self.zenoh.connect),
        ] {
            for endpoint in endpoints {
                let allowed = endpoint.starts_with("tls/")
                    || (local_ros2_domain.is_some() && is_loopback_tcp(endpoint));
                if !allowed {
                    return Err(ConfigError::Invalid {
                        key,
                        message: format!(
                            "`{endpoint}`: with zenoh.tls every endpoint is tls/HOST:PORT \
                             (with ros2, also tcp/127.0.0.1:PORT for the robot's router)"
                        ),
                    });
                }
            }
        }
        Ok(Some(TlsSettings {
            ca: ca.clone(),
            cert: cert.clone(),
            key: key.clone(),
            roster,
            local_ros2_domain,
        }))
    }

    fn ros2_settings(&self) -> Result<Option<Ros2Settings>, ConfigError> {
        let r = &self.ros2;
        if !r.enabled {
            return Ok(None);
        }
        if self.map.file.is_some() {
            return Err(ConfigError::Invalid {
                key: "ros2.enabled",
                message: "map.file and ros2 are both map sources; give one".to_owned(),
            });
        }
        for (key, frame) in [
            ("ros2.map_frame", &r.map_frame),
            ("ros2.base_frame", &r.base_frame),
        ] {
            if frame.is_empty() {
                return Err(ConfigError::Invalid {
                    key,
                    message: "a frame name cannot be empty".to_owned(),
                });
            }
        }
        // rmw_zenoh's key starts with the domain id; ROS allows 0..=232 (DDS's port maths).
        if r.domain_id > 232 {
            return Err(ConfigError::Invalid {
                key: "ros2.domain_id",
                message: format!("{} is not a ROS domain id (0..=232)", r.domain_id),
            });
        }
        Ros2Settings::resolve(r, self.map.max_side_cells)
            .map(Some)
            .map_err(|e| ConfigError::Invalid {
                key: "ros2",
                message: e.to_string(),
            })
    }
}

/// Whether `endpoint` is plain TCP to or on this machine's loopback (`tcp/127.x.y.z:PORT`,
/// `tcp/[::1]:PORT`, `tcp/localhost:PORT`).
fn is_loopback_tcp(endpoint: &str) -> bool {
    let Some(address) = endpoint.strip_prefix("tcp/") else {
        return false;
    };
    // Endpoint options or metadata (`#...`, `?...`) do not change the address.
    let address = address.split(['#', '?']).next().unwrap_or_default();
    match address.parse::<SocketAddr>() {
        Ok(socket) => socket.ip().is_loopback(),
        Err(_) => address.strip_prefix("localhost:").is_some(),
    }
}

/// The hostname made into a robot id, with a machine-specific suffix so that a fleet of
/// freshly flashed Pis (all called `raspberrypi`) still gets unique ids.
pub fn default_robot_id() -> String {
    let host = gethostname::gethostname().to_string_lossy().to_lowercase();
    let machine = std::fs::read_to_string("/etc/machine-id").unwrap_or_default();
    robot_id_from(&host, machine.trim())
}

/// See [`default_robot_id`].
pub fn robot_id_from(host: &str, machine_id: &str) -> String {
    let mut base: String = host
        .chars()
        .map(|c| match c.to_ascii_lowercase() {
            c @ ('a'..='z' | '0'..='9' | '_' | '-') => c,
            _ => '-',
        })
        .collect();
    if base.is_empty() {
        base = "robot".to_owned();
    }
    let suffix: String = machine_id
        .chars()
        .filter(char::is_ascii_hexdigit)
        .take(6)
        .collect::<String>()
        .to_lowercase();
    let room = protocol::MAX_ID_LEN
        - if suffix.is_empty() {
            0
        } else {
            suffix.len() + 1
        };
    base.truncate(room);
    if suffix.is_empty() {
        base
    } else {
        format!("{base}-{suffix}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        run: RunArgs,
    }

    #[test]
    fn the_printed_default_is_the_default() {
        let parsed: Config = toml::from_str(DEFAULT_TOML).unwrap();
        assert_eq!(parsed, Config::default());
    }

    #[test]
    fn ros2_names_resolve_in_the_namespace_and_conflict_with_a_map_file() {
        let cli = Cli::parse_from([
            "x",
            "--robot-id",
            "r0",
            "--ros2",
            "--ros2-namespace",
            "robot1",
            "--ros2-domain-id",
            "7",
            "--ros2-pose-topic",
            "/amcl_pose",
        ]);
        let config = Config::from_args(&cli.run).unwrap();
        assert!(config.ros2.enabled);
        let ros2 = config.resolve(0).unwrap().ros2.unwrap();
        assert_eq!(ros2.domain, 7);
        assert_eq!(ros2.namespace, "/robot1");
        assert_eq!(ros2.map_topic, "/robot1/map");
        assert_eq!(ros2.tf_topic, "/robot1/tf");
        assert_eq!(ros2.merged_topic, "/robot1/swarm/merged_map");
        assert_eq!(ros2.pose_topic.as_deref(), Some("/amcl_pose"));
        // Off by default, and then nothing is resolved.
        let off = Cli::parse_from(["x", "--robot-id", "r0"]);
        assert!(
            Config::from_args(&off.run)
                .unwrap()
                .resolve(0)
                .unwrap()
                .ros2
                .is_none()
        );
        let both = Cli::parse_from(["x", "--robot-id", "r0", "--ros2", "--map", "m.yaml"]);
        let err = Config::from_args(&both.run)
            .unwrap()
            .resolve(0)
            .unwrap_err();
        assert!(err.to_string().contains("both map sources"), "{err}");
        let bad = Cli::parse_from([
            "x",
            "--robot-id",
            "r0",
            "--ros2",
            "--ros2-map-topic",
            "my map",
        ]);
        let err = Config::from_args(&bad.run).unwrap().resolve(0).unwrap_err();
        assert!(err.to_string().starts_with("ros2:"), "{err}");
        let domain = Cli::parse_from([
            "x",
            "--robot-id",
            "r0",
            "--ros2=true",
            "--ros2-domain-id",
            "300",
        ]);
        assert!(Config::from_args(&domain.run).unwrap().resolve(0).is_err());
    }

    #[test]
    fn flags_override_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("agent.toml");
        std::fs::write(
            &path,
            "robot_id = \"from-file\"\nswarm = \"lab\"\n[rates]\nmerge_hz = 10.0\n[zenoh]\nconnect = [\"tcp/127.0.0.1:7000\"]\n",
        )
        .unwrap();
        let cli = Cli::parse_from([
            "x",
            "--config",
            path.to_str().unwrap(),
            "--robot-id",
            "from-flag",
            "--no-multicast",
            "--listen",
            "tcp/127.0.0.1:0",
            "--http",
            "127.0.0.1:8080",
        ]);
        let config = Config::from_args(&cli.run).unwrap();
        assert_eq!(config.robot_id.as_deref(), Some("from-flag"));
        assert_eq!(config.swarm, "lab");
        assert_eq!(config.rates.merge_hz, 10.0);
        assert!(!config.zenoh.multicast);
        assert_eq!(config.zenoh.connect, vec!["tcp/127.0.0.1:7000".to_owned()]);
        assert_eq!(config.zenoh.listen, vec!["tcp/127.0.0.1:0".to_owned()]);
        let settings = config.resolve(5).unwrap();
        assert_eq!(settings.node.robot.as_str(), "from-flag");
        assert_eq!(
            settings.node.timing.compose_interval,
            Duration::from_millis(100)
        );
        assert_eq!(settings.http.map(|a| a.port()), Some(8080));
    }

    #[test]
    fn the_state_folder_defaults_to_the_output_folder_and_its_interval_is_bounded() {
        let resolve = |args: &[&str]| {
            let cli = Cli::parse_from([&["x", "--robot-id", "r0"], args].concat());
            Config::from_args(&cli.run).unwrap().resolve(1)
        };
        assert_eq!(resolve(&[]).unwrap().state_dir, None);
        let out = resolve(&["--output", "/tmp/out"]).unwrap();
        assert_eq!(out.state_dir, Some(PathBuf::from("/tmp/out")));
        assert_eq!(out.state_interval, Duration::from_secs(10));
        let own = resolve(&["--output", "/tmp/out", "--state-dir", "/tmp/st"]).unwrap();
        assert_eq!(own.state_dir, Some(PathBuf::from("/tmp/st")));
        let off = resolve(&["--output", "/tmp/out", "--state", "false"]).unwrap();
        assert_eq!(off.state_dir, None);
        for bad in ["99", "60001"] {
            let err = resolve(&["--state-interval-ms", bad]).unwrap_err();
            assert!(err.to_string().contains("state.interval_ms"), "{err}");
        }
    }

    #[test]
    fn bad_values_name_their_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("agent.toml");
        std::fs::write(&path, "[rates]\nmerge_hz = \"fast\"\n").unwrap();
        let err = Config::load(&path).unwrap_err().to_string();
        assert!(
            err.contains("agent.toml") && err.contains("merge_hz"),
            "{err}"
        );
        std::fs::write(&path, "colour = 1\n").unwrap();
        assert!(
            Config::load(&path)
                .unwrap_err()
                .to_string()
                .contains("colour")
        );
        let mut config = Config::default();
        config.rates.merge_hz = 0.0;
        assert!(
            config
                .resolve(1)
                .unwrap_err()
                .to_string()
                .contains("rates.merge_hz")
        );
        let mut config = Config {
            robot_id: Some("Bad Name!".into()),
            ..Config::default()
        };
        assert!(
            config
                .resolve(1)
                .unwrap_err()
                .to_string()
                .contains("robot_id")
        );
        config.robot_id = Some("ok".into());
        config.http.addr = Some("localhost".into());
        assert!(
            config
                .resolve(1)
                .unwrap_err()
                .to_string()
                .contains("http.addr")
        );
    }

    #[test]
    fn tls_takes_three_readable_files_a_roster_with_us_and_tls_endpoints() {
        let dir = tempfile::tempdir().unwrap();
        for f in ["ca.pem", "robot.pem", "robot-key.pem"] {
            std::fs::write(dir.path().join(f), "pem").unwrap();
        }
        let path = |f: &str| dir.path().join(f).to_str().unwrap().to_owned();
        let file = dir.path().join("agent.toml");
        std::fs::write(
            &file,
            format!(
                "robot_id = \"r1\"\n[zenoh]\nlisten = [\"tls/0.0.0.0:7447\"]\n[zenoh.tls]\n\
                 ca = \"{}\"\ncert = \"{}\"\nkey = \"/nowhere/key.pem\"\nrobots = [\"r0\"]\n",
                path("ca.pem"),
                path("robot.pem")
            ),
        )
        .unwrap();
        let resolve = |args: &[&str]| {
            let mut all = vec!["x", "--config", file.to_str().unwrap()];
            all.extend_from_slice(args);
            Config::from_args(&Cli::parse_from(all).run)
                .unwrap()
                .resolve(0)
                .map_err(|e| e.to_string())
        };
        // The file's key path is unreadable; the error names the key and the file.
        let err = resolve(&[]).unwrap_err();
        assert!(
            err.starts_with("zenoh.tls.key") && err.contains("/nowhere/key.pem"),
            "{err}"
        );
        let key = path("robot-key.pem");
        // The roster must hold this robot.
        let err = resolve(&["--tls-key", &key]).unwrap_err();
        assert!(
            err.starts_with("zenoh.tls.robots") && err.contains("r1"),
            "{err}"
        );
        let settings = resolve(&["--tls-key", &key, "--tls-robots", "r0,r1"]).unwrap();
        let tls = settings.zenoh.tls.unwrap();
        assert_eq!(tls.key, dir.path().join("robot-key.pem"));
        assert_eq!(tls.roster.len(), 2);
        assert_eq!(tls.local_ros2_domain, None);
        // Plain TCP endpoints are refused, except loopback for the ROS 2 router.
        let tcp = [
            "--tls-key",
            &key,
            "--tls-robots",
            "r1",
            "--connect",
            "tcp/127.0.0.1:7447",
        ];
        assert!(resolve(&tcp).unwrap_err().starts_with("zenoh.connect"));
        let ros2 = resolve(&[&tcp[..], &["--ros2", "--ros2-domain-id", "4"]].concat()).unwrap();
        assert_eq!(ros2.zenoh.tls.unwrap().local_ros2_domain, Some(4));
        let remote = [
            "--tls-key",
            &key,
            "--tls-robots",
            "r1",
            "--ros2",
            "--connect",
            "tcp/10.0.0.1:7447",
        ];
        assert!(resolve(&remote).unwrap_err().starts_with("zenoh.connect"));

        // Not all three files, or a roster without TLS.
        let mut partial = Config {
            robot_id: Some("r0".into()),
            ..Config::default()
        };
        partial.zenoh.tls.ca = Some(dir.path().join("ca.pem"));
        let err = partial.resolve(0).unwrap_err().to_string();
        assert!(err.contains("missing: cert, key"), "{err}");
        partial.zenoh.tls.ca = None;
        partial.zenoh.tls.robots = vec!["r0".into()];
        let err = partial.resolve(0).unwrap_err().to_string();
        assert!(err.starts_with("zenoh.tls.robots"), "{err}");
        partial.zenoh.tls.robots.clear();
        assert!(partial.resolve(0).unwrap().zenoh.tls.is_none());
    }

    #[test]
    fn loopback_tcp_endpoints() {
        for yes in [
            "tcp/127.0.0.1:7447",
            "tcp/[::1]:7447",
            "tcp/localhost:7447",
            "tcp/127.0.0.2:1#x",
        ] {
            assert!(is_loopback_tcp(yes), "{yes}");
        }
        for no in [
            "tcp/10.0.0.1:7447",
            "tls/127.0.0.1:7447",
            "tcp/[::]:7447",
            "udp/127.0.0.1:1",
        ] {
            assert!(!is_loopback_tcp(no), "{no}");
        }
    }

    #[test]
    fn default_ids_are_valid_and_machine_specific() {
        let a = robot_id_from("raspberrypi", "3fa9c2d1e0");
        assert_eq!(a, "raspberrypi-3fa9c2");
        assert!(RobotId::new(&a).is_ok());
        let long = robot_id_from("A Very.Long Hostname For A Robot In The Lab", "abcdef0123");
        assert!(RobotId::new(&long).is_ok(), "{long}");
        assert!(long.ends_with("-abcdef"));
        assert_eq!(robot_id_from("", ""), "robot");
        assert!(RobotId::new(&default_robot_id()).is_ok());
    }
}
