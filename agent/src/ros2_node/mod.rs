//! ROS 2 on the agent's own Zenoh session, speaking rmw_zenoh's format (no ROS code, no
//! bridge): the robot's map and pose in ([`Ros2Source`]), the merged map, teammates and TF out
//! ([`Ros2Sinks`]). The formats themselves are in the `ros2` crate.
//!
//! [`open`] declares one ROS node (`/<namespace>/<node_name>`, seen by `ros2 node list`) with
//! its subscriptions and publishers, each announced by rmw_zenoh's liveliness tokens so that
//! `ros2 topic list` and RViz see them.

mod convert;
mod endpoint;
mod sink;
mod source;

pub use convert::{ConvertError, TfTree};
pub use endpoint::{RosPublisher, RosSubscription, Topic};
pub use sink::Ros2Sinks;
pub use source::{Ros2Source, SourceStats};

use ros2::rmw::{self, NodeIdentity, Qos};
use serde::{Deserialize, Serialize};
use std::time::Duration;
use zenoh::Session;
use zenoh::liveliness::LivelinessToken;

/// What can go wrong talking ROS 2.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Ros2Error {
    /// Zenoh refused a declaration or a put.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// A type without a known definition (a bug: every type used is defined).
    #[error("type hash: {0}")]
    Type(String),
    /// A sample without rmw_zenoh's attachment.
    #[error("a sample without an attachment (not from rmw_zenoh?)")]
    NoAttachment,
    /// A sample whose attachment is not rmw_zenoh's layout.
    #[error("{0}")]
    Attachment(#[from] ros2::AttachmentError),
    /// A payload that is not the message.
    #[error("{0}")]
    Cdr(#[from] ros2::CdrError),
    /// A message whose values are unusable.
    #[error("{0}")]
    Convert(#[from] ConvertError),
    /// A name ROS would not accept.
    #[error("{0}")]
    Name(#[from] ros2::NameError),
}

/// Everything the ROS 2 side needs, checked (names resolved in the namespace).
#[derive(Debug, Clone, PartialEq)]
pub struct Ros2Settings {
    /// ROS domain id.
    pub domain: u32,
    /// Absolute namespace.
    pub namespace: String,
    /// This node's name.
    pub node_name: String,
    /// The robot's `OccupancyGrid`.
    pub map_topic: String,
    /// A `PoseStamped` topic for the robot's pose, instead of TF.
    pub pose_topic: Option<String>,
    /// `/tf`.
    pub tf_topic: String,
    /// `/tf_static` (read for the pose, written with `map -> <peer>/map`).
    pub tf_static_topic: String,
    /// The robot's map frame: the frame of its grid and of everything published.
    pub map_frame: String,
    /// The odometry frame between map and base (informational: the TF tree is walked from
    /// `base_frame` up to `map_frame` through whatever frames it holds).
    pub odom_frame: String,
    /// The robot's body frame.
    pub base_frame: String,
    /// Where the merged map goes.
    pub merged_topic: String,
    /// Where teammates' poses go.
    pub teammates_topic: String,
    /// How often the sinks look for something new to publish.
    pub publish_interval: Duration,
    /// Largest grid side accepted.
    pub max_side_cells: u32,
}

impl Ros2Settings {
    /// Resolves the names: `namespace` made absolute, each topic in it (absolute topics
    /// stay).
    pub fn resolve(raw: &Ros2Config, max_side_cells: u32) -> Result<Self, ros2::NameError> {
        let ns = rmw::namespace(&raw.namespace)?;
        let topic = |t: &str| rmw::resolve_topic(&ns, t);
        Ok(Self {
            domain: raw.domain_id,
            node_name: rmw::node_name(&raw.node_name)?,
            map_topic: topic(&raw.map_topic)?,
            pose_topic: match raw.pose_topic.as_str() {
                "" => None,
                t => Some(topic(t)?),
            },
            tf_topic: topic(&raw.tf_topic)?,
            tf_static_topic: topic(&raw.tf_static_topic)?,
            map_frame: raw.map_frame.clone(),
            odom_frame: raw.odom_frame.clone(),
            base_frame: raw.base_frame.clone(),
            merged_topic: topic(&raw.merged_topic)?,
            teammates_topic: topic(&raw.teammates_topic)?,
            namespace: ns,
            publish_interval: Duration::from_millis(raw.publish_interval_ms.max(50)),
            max_side_cells,
        })
    }
}

/// `[ros2]` of the agent's config: the names as configured, before resolution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ros2Config {
    /// The map source is ROS 2.
    pub enabled: bool,
    /// ROS domain id.
    pub domain_id: u32,
    /// Namespace.
    pub namespace: String,
    /// Node name.
    pub node_name: String,
    /// Map topic.
    pub map_topic: String,
    /// Pose topic (empty: TF).
    pub pose_topic: String,
    /// TF topic.
    pub tf_topic: String,
    /// Static TF topic.
    pub tf_static_topic: String,
    /// Map frame.
    pub map_frame: String,
    /// Odometry frame.
    pub odom_frame: String,
    /// Base frame.
    pub base_frame: String,
    /// Merged map topic.
    pub merged_topic: String,
    /// Teammates topic.
    pub teammates_topic: String,
    /// Publish interval, milliseconds.
    pub publish_interval_ms: u64,
}

impl Default for Ros2Config {
    fn default() -> Self {
        Self {
            enabled: false,
            domain_id: 0,
            namespace: String::new(),
            node_name: "swarm_agent".to_owned(),
            map_topic: "map".to_owned(),
            pose_topic: String::new(),
            tf_topic: "tf".to_owned(),
            tf_static_topic: "tf_static".to_owned(),
            map_frame: "map".to_owned(),
            odom_frame: "odom".to_owned(),
            base_frame: "base_link".to_owned(),
            merged_topic: "swarm/merged_map".to_owned(),
            teammates_topic: "swarm/teammates".to_owned(),
            publish_interval_ms: 1000,
        }
    }
}

/// The QoS of `/map` as map servers and SLAM nodes publish it, and of our merged map.
pub const LATCHED: Qos = Qos {
    reliable: true,
    transient_local: true,
    depth: 1,
};

/// `/tf`'s QoS (tf2's `DynamicListenerQoS`: reliable, volatile, depth 100).
pub const TF: Qos = Qos {
    reliable: true,
    transient_local: false,
    depth: 100,
};

/// A stream of poses.
pub const STREAM: Qos = Qos {
    reliable: true,
    transient_local: false,
    depth: 10,
};

/// This node's id within the session, and the first id of its endpoints.
const NODE_ID: u32 = 0;

/// The node's presence in the ROS graph, shared by its source and sinks.
pub(crate) struct NodeToken {
    _token: LivelinessToken,
}

/// Declares the node, its subscriptions (the source) and publishers (the sinks) on `session`.
pub async fn open(
    session: &Session,
    settings: &Ros2Settings,
) -> Result<(Ros2Source, Ros2Sinks), Ros2Error> {
    let node = NodeIdentity {
        domain: settings.domain,
        zid: session.zid().to_string(),
        node_id: NODE_ID,
        namespace: settings.namespace.clone(),
        name: settings.node_name.clone(),
    };
    let token_key = rmw::node_token(&node);
    let token = session
        .liveliness()
        .declare_token(token_key.clone())
        .await
        .map_err(|e| Ros2Error::Zenoh(format!("node token {token_key}: {e}")))?;
    let node_token = std::sync::Arc::new(NodeToken { _token: token });
    let source = Ros2Source::open(session, &node, settings, node_token.clone()).await?;
    let sinks = Ros2Sinks::open(session, &node, settings, node_token).await?;
    tracing::info!(
        node = %format!("{}/{}", settings.namespace.trim_end_matches('/'), settings.node_name),
        domain = settings.domain,
        map = %settings.map_topic,
        merged = %settings.merged_topic,
        "ROS 2 node up (rmw_zenoh format)"
    );
    Ok((source, sinks))
}
