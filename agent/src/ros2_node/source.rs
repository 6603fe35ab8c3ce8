//! [`Ros2Source`]: the robot's own map and pose from its ROS 2 topics, as a [`MapSource`].
//!
//! Zenoh calls back on its own threads; each callback decodes its sample (bounded: see the
//! `ros2` crate), converts it and leaves the result in a shared slot the runtime's poll takes.
//! A sample that cannot be used is counted and logged (the first of a run at `warn`), and the
//! last good map stays.

use super::convert::{self, TfTree};
use super::endpoint::{Delivery, RosSubscription, Topic};
use super::{LATCHED, NodeToken, Ros2Error, Ros2Settings, STREAM, TF};
use crate::mapfile::MapFileError;
use crate::source::{LocalUpdate, MapSource};
use engine::geometry::Se2;
use ros2::msg::{self, PoseStamped, TfMessage};
use ros2::rmw::NodeIdentity;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;
use zenoh::Session;

/// The covariance given to a pose from TF or a `PoseStamped` (neither carries one): 5 cm and
/// 3 degrees, row-major (x, y, theta).
const NOMINAL_COVARIANCE: [f64; 9] = [0.0025, 0.0, 0.0, 0.0, 0.0025, 0.0, 0.0, 0.0, 0.0027];

/// What the source has counted.
#[derive(Debug, Default)]
pub struct SourceStats {
    /// Maps taken.
    pub maps: AtomicU64,
    /// Poses taken.
    pub poses: AtomicU64,
    /// Samples refused (no attachment, bad CDR, unusable values).
    pub rejected: AtomicU64,
}

#[derive(Default)]
struct Pending {
    update: LocalUpdate,
    tf: TfTree,
}

struct Shared {
    pending: Mutex<Pending>,
    stats: Arc<SourceStats>,
    map_frame: String,
    base_frame: String,
    max_side_cells: u32,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Pending> {
        self.pending.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn reject(&self, topic: &str, error: &Ros2Error) {
        let n = self.stats.rejected.fetch_add(1, Ordering::Relaxed);
        if n == 0 {
            tracing::warn!(%topic, %error, "ROS 2 sample refused (further ones logged at debug)");
        } else {
            tracing::debug!(%topic, %error, rejected = n + 1, "ROS 2 sample refused");
        }
    }

    fn take_map(&self, delivery: Delivery) -> Result<(), Ros2Error> {
        let m: msg::OccupancyGrid = msg::decode(&delivery?)?;
        if m.header.frame_id != self.map_frame {
            tracing::debug!(frame = %m.header.frame_id, expected = %self.map_frame, "map in another frame than map_frame");
        }
        let grid = convert::grid_of(&m, self.max_side_cells)?;
        tracing::info!(
            width = grid.width(),
            height = grid.height(),
            "ROS 2 map received"
        );
        self.lock().update.grid = Some(grid);
        self.stats.maps.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    fn take_tf(&self, delivery: Delivery) -> Result<(), Ros2Error> {
        let m: TfMessage = msg::decode(&delivery?)?;
        // Converted first, so that a message with one bad transform changes nothing.
        let transforms = m
            .transforms
            .iter()
            .map(|t| Ok((t, convert::se2_of_transform(&t.transform)?)))
            .collect::<Result<Vec<_>, ConvertErrorOf>>()?;
        let mut pending = self.lock();
        for (t, parent_from_child) in transforms {
            if !pending
                .tf
                .insert(&t.header.frame_id, &t.child_frame_id, parent_from_child)
            {
                tracing::debug!(frame = %t.child_frame_id, "TF frame refused: too many frames");
            }
        }
        if let Some(map_from_base) = pending.tf.lookup(&self.map_frame, &self.base_frame) {
            pending.update.pose = Some((map_from_base, NOMINAL_COVARIANCE));
            self.stats.poses.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }

    fn take_pose(&self, delivery: Delivery) -> Result<(), Ros2Error> {
        let m: PoseStamped = msg::decode(&delivery?)?;
        let map_from_base: Se2 = convert::se2_of_pose(&m.pose)?;
        self.lock().update.pose = Some((map_from_base, NOMINAL_COVARIANCE));
        self.stats.poses.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }
}

type ConvertErrorOf = convert::ConvertError;

/// How a subscription's samples are taken in.
type Take = fn(&Shared, Delivery) -> Result<(), Ros2Error>;

/// The robot's map and pose from ROS 2.
pub struct Ros2Source {
    shared: Arc<Shared>,
    _subscriptions: Vec<RosSubscription>,
    _node: Arc<NodeToken>,
}

impl std::fmt::Debug for Ros2Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ros2Source")
            .field("stats", &self.shared.stats)
            .finish_non_exhaustive()
    }
}

fn subscribe(
    shared: &Arc<Shared>,
    topic: &Topic,
    take: Take,
) -> impl Fn(Delivery) + Send + Sync + 'static {
    let shared = shared.clone();
    let name = topic.name.clone();
    move |delivery| {
        if let Err(e) = take(&shared, delivery) {
            shared.reject(&name, &e);
        }
    }
}

impl Ros2Source {
    pub(super) async fn open(
        session: &Session,
        node: &NodeIdentity,
        settings: &Ros2Settings,
        node_token: Arc<NodeToken>,
    ) -> Result<Self, Ros2Error> {
        let shared = Arc::new(Shared {
            pending: Mutex::default(),
            stats: Arc::default(),
            map_frame: settings.map_frame.clone(),
            base_frame: settings.base_frame.clone(),
            max_side_cells: settings.max_side_cells,
        });
        let mut topics: Vec<(Topic, Take)> = vec![(
            Topic {
                name: settings.map_topic.clone(),
                type_name: "nav_msgs/msg/OccupancyGrid",
                qos: LATCHED,
            },
            Shared::take_map,
        )];
        match &settings.pose_topic {
            Some(pose) => topics.push((
                Topic {
                    name: pose.clone(),
                    type_name: "geometry_msgs/msg/PoseStamped",
                    qos: STREAM,
                },
                Shared::take_pose,
            )),
            None => {
                topics.push((
                    Topic {
                        name: settings.tf_topic.clone(),
                        type_name: "tf2_msgs/msg/TFMessage",
                        qos: TF,
                    },
                    Shared::take_tf,
                ));
                topics.push((
                    Topic {
                        name: settings.tf_static_topic.clone(),
                        type_name: "tf2_msgs/msg/TFMessage",
                        qos: LATCHED,
                    },
                    Shared::take_tf,
                ));
            }
        }
        let mut subscriptions = Vec::with_capacity(topics.len());
        for (i, (topic, take)) in topics.iter().enumerate() {
            let on_sample = subscribe(&shared, topic, *take);
            let id = super::NODE_ID + 1 + i as u32;
            subscriptions
                .push(RosSubscription::declare(session, node, id, topic, on_sample).await?);
        }
        Ok(Self {
            shared,
            _subscriptions: subscriptions,
            _node: node_token,
        })
    }

    /// What it counts, readable after the source moved into the runtime.
    pub fn stats(&self) -> Arc<SourceStats> {
        self.shared.stats.clone()
    }
}

impl MapSource for Ros2Source {
    fn poll(&mut self, _now: Duration) -> Result<LocalUpdate, MapFileError> {
        Ok(std::mem::take(&mut self.shared.lock().update))
    }
}
