//! [`Ros2Sinks`]: what the agent gives back to ROS 2, read from the runtime's [`View`] at
//! the publish interval and published only when it changed:
//!
//! - the merged map as `nav_msgs/msg/OccupancyGrid` in the robot's map frame, transient local
//!   (a late RViz gets the last one);
//! - teammates' poses in the map frame as `geometry_msgs/msg/PoseArray`;
//! - `map -> <peer>/map` for every placed peer as one `tf2_msgs/msg/TFMessage` on
//!   `/tf_static` (transient local; tf2 keeps the latest of each static child frame), so the
//!   peers' frames exist for as long as their placement holds.

use super::convert;
use super::endpoint::{RosPublisher, Topic};
use super::{LATCHED, NodeToken, Ros2Error, Ros2Settings, STREAM};
use crate::http::View;
use engine::geometry::se2;
use engine::grid::OccupancyGrid;
use ros2::msg::{self, Header, PoseArray, TfMessage, Time, TransformStamped};
use ros2::rmw::NodeIdentity;
use std::future::Future;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};
use tokio::sync::watch;
use zenoh::Session;

/// First entity id of the sinks (the source's come before).
const FIRST_ID: u32 = 10;

/// The publishers.
pub struct Ros2Sinks {
    merged: RosPublisher,
    teammates: RosPublisher,
    tf_static: RosPublisher,
    map_frame: String,
    interval: std::time::Duration,
    _node: Arc<NodeToken>,
}

impl std::fmt::Debug for Ros2Sinks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ros2Sinks")
            .field("merged", &self.merged.topic().name)
            .finish_non_exhaustive()
    }
}

fn now() -> Time {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX));
    Time::from_nanos(nanos)
}

/// A teammate's frame: `<peer>/map`.
pub fn peer_frame(peer: &str) -> String {
    format!("{peer}/map")
}

/// What was last published, to publish only changes.
#[derive(Default)]
struct Published {
    merged: Option<Arc<OccupancyGrid>>,
    teammates: Option<Vec<[f64; 3]>>,
    frames: Option<Vec<(String, [f64; 3])>>,
}

impl Ros2Sinks {
    pub(super) async fn open(
        session: &Session,
        node: &NodeIdentity,
        settings: &Ros2Settings,
        node_token: Arc<NodeToken>,
    ) -> Result<Self, Ros2Error> {
        let merged = Topic {
            name: settings.merged_topic.clone(),
            type_name: "nav_msgs/msg/OccupancyGrid",
            qos: LATCHED,
        };
        let teammates = Topic {
            name: settings.teammates_topic.clone(),
            type_name: "geometry_msgs/msg/PoseArray",
            qos: STREAM,
        };
        let tf_static = Topic {
            name: settings.tf_static_topic.clone(),
            type_name: "tf2_msgs/msg/TFMessage",
            qos: LATCHED,
        };
        Ok(Self {
            merged: RosPublisher::declare(session, node, FIRST_ID, merged).await?,
            teammates: RosPublisher::declare(session, node, FIRST_ID + 1, teammates).await?,
            tf_static: RosPublisher::declare(session, node, FIRST_ID + 2, tf_static).await?,
            map_frame: settings.map_frame.clone(),
            interval: settings.publish_interval,
            _node: node_token,
        })
    }

    /// Publishes what changed in `view` at the publish interval, until `shutdown`.
    pub async fn run(
        self,
        mut view: watch::Receiver<Arc<View>>,
        shutdown: impl Future<Output = ()>,
    ) {
        let mut tick = tokio::time::interval(self.interval);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut published = Published::default();
        tokio::pin!(shutdown);
        loop {
            tokio::select! {
                // The agent is stopping.
                () = &mut shutdown => break,
                // Time to look at the latest view.
                _ = tick.tick() => {}
            }
            let current = view.borrow_and_update().clone();
            if let Err(e) = self.publish(&current, &mut published).await {
                tracing::warn!(error = %e, "ROS 2 publication failed; retried at the next tick");
            }
        }
    }

    async fn publish(&self, view: &View, published: &mut Published) -> Result<(), Ros2Error> {
        let stamp = now();
        let header = Header {
            stamp,
            frame_id: self.map_frame.clone(),
        };
        if let Some(grid) = view
            .merged
            .as_ref()
            .filter(|g| published.merged.as_ref().is_none_or(|p| !Arc::ptr_eq(p, g)))
        {
            let payload = msg::encode_grid(&convert::grid_msg(grid, &self.map_frame, stamp))?;
            self.merged.put(payload).await?;
            published.merged = Some(grid.clone());
        }
        let peers = || view.status.peers.iter().filter(|p| p.merged);
        let poses: Vec<[f64; 3]> = peers()
            .filter_map(|p| p.pose)
            .map(|p| [p.x, p.y, p.theta])
            .collect();
        if published.teammates.as_ref() != Some(&poses) {
            let m = PoseArray {
                header: header.clone(),
                poses: poses
                    .iter()
                    .map(|[x, y, th]| convert::pose_of(&se2(*x, *y, *th)))
                    .collect(),
            };
            self.teammates.put(msg::encode(&m)?).await?;
            published.teammates = Some(poses);
        }
        let frames: Vec<(String, [f64; 3])> = peers()
            .filter_map(|p| p.transform.map(|t| (p.id.clone(), [t.x, t.y, t.theta])))
            .collect();
        if !frames.is_empty() && published.frames.as_ref() != Some(&frames) {
            let m = TfMessage {
                transforms: frames
                    .iter()
                    .map(|(id, [x, y, th])| TransformStamped {
                        header: header.clone(),
                        child_frame_id: peer_frame(id),
                        transform: convert::transform_of(&se2(*x, *y, *th)),
                    })
                    .collect(),
            };
            self.tf_static.put(msg::encode(&m)?).await?;
            published.frames = Some(frames);
        }
        Ok(())
    }
}
