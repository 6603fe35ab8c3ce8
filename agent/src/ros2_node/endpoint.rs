//! One ROS 2 publisher or subscription on a Zenoh session, as rmw_zenoh declares it: the data
//! key with the type's hash, a liveliness token for the ROS graph, the 33-byte attachment on
//! every sample, and for transient local an advanced publisher with a cache (or an advanced
//! subscriber that asks late publishers for their history).

use super::Ros2Error;
use ros2::rmw::{self, Attachment, Endpoint, NodeIdentity, Qos};
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use zenoh::Session;
use zenoh::liveliness::LivelinessToken;
use zenoh::qos::{CongestionControl, Reliability};
use zenoh::sample::Sample;
use zenoh_ext::{
    AdvancedPublisher, AdvancedPublisherBuilderExt, AdvancedSubscriber,
    AdvancedSubscriberBuilderExt, CacheConfig, HistoryConfig, MissDetectionConfig,
};

/// rmw_zenoh's heartbeat period for reliable transient-local publishers
/// (`SAMPLE_MISS_DETECTION_HEARTBEAT_PERIOD`, sporadic).
const HEARTBEAT: Duration = Duration::from_millis(500);

/// What one endpoint is: its topic, type and QoS.
#[derive(Debug, Clone)]
pub struct Topic {
    /// Absolute topic name.
    pub name: String,
    /// `pkg/msg/Name`.
    pub type_name: &'static str,
    /// QoS.
    pub qos: Qos,
}

impl Topic {
    fn hash(&self) -> Result<String, Ros2Error> {
        ros2::typehash::rihs01(self.type_name).map_err(|e| Ros2Error::Type(e.to_string()))
    }

    /// The data key.
    pub fn key(&self, domain: u32) -> Result<String, Ros2Error> {
        Ok(rmw::topic_key(
            domain,
            &self.name,
            self.type_name,
            &self.hash()?,
        ))
    }

    fn token(
        &self,
        node: &NodeIdentity,
        entity_id: u32,
        kind: Endpoint,
    ) -> Result<String, Ros2Error> {
        Ok(rmw::endpoint_token(
            node,
            entity_id,
            kind,
            &self.name,
            self.type_name,
            &self.hash()?,
            self.qos,
        ))
    }
}

fn now_nanos() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

/// A ROS 2 publisher.
pub struct RosPublisher {
    topic: Topic,
    publisher: AdvancedPublisher<'static>,
    _token: LivelinessToken,
    gid: [u8; rmw::GID_LEN],
    sequence: AtomicI64,
}

impl std::fmt::Debug for RosPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RosPublisher")
            .field("topic", &self.topic.name)
            .finish_non_exhaustive()
    }
}

impl RosPublisher {
    /// Declares the publisher and its token.
    pub async fn declare(
        session: &Session,
        node: &NodeIdentity,
        entity_id: u32,
        topic: Topic,
    ) -> Result<Self, Ros2Error> {
        let key = topic.key(node.domain)?;
        let token_key = topic.token(node, entity_id, Endpoint::Publisher)?;
        let mut builder = session
            .declare_publisher(key.clone())
            // A congested link drops a sample rather than stall the agent; the next map
            // replaces it.
            .congestion_control(CongestionControl::Drop)
            .advanced()
            .reliability(if topic.qos.reliable {
                Reliability::Reliable
            } else {
                Reliability::BestEffort
            });
        if topic.qos.transient_local {
            builder = builder
                .cache(CacheConfig::default().max_samples(topic.qos.depth.max(1) as usize))
                .publisher_detection();
            if topic.qos.reliable {
                builder = builder.sample_miss_detection(
                    MissDetectionConfig::default().sporadic_heartbeat(HEARTBEAT),
                );
            }
        }
        let publisher = builder
            .await
            .map_err(|e| Ros2Error::Zenoh(format!("publisher on {key}: {e}")))?;
        let token = session
            .liveliness()
            .declare_token(token_key.clone())
            .await
            .map_err(|e| Ros2Error::Zenoh(format!("token {token_key}: {e}")))?;
        tracing::debug!(%key, token = %token_key, "ROS 2 publisher declared");
        Ok(Self {
            gid: rmw::gid_of(&token_key),
            topic,
            publisher,
            _token: token,
            sequence: AtomicI64::new(1),
        })
    }

    /// Publishes one payload (CDR with its header) with rmw_zenoh's attachment.
    pub async fn put(&self, payload: Vec<u8>) -> Result<(), Ros2Error> {
        let attachment = Attachment {
            sequence: self.sequence.fetch_add(1, Ordering::Relaxed),
            source_timestamp_ns: now_nanos(),
            gid: self.gid,
        };
        self.publisher
            .put(payload)
            .attachment(attachment.to_bytes().to_vec())
            .await
            .map_err(|e| Ros2Error::Zenoh(format!("put on {}: {e}", self.topic.name)))
    }

    /// The topic.
    pub fn topic(&self) -> &Topic {
        &self.topic
    }
}

/// A ROS 2 subscription: the subscriber and its token, kept alive together.
pub struct RosSubscription {
    _subscriber: AdvancedSubscriber<()>,
    _token: LivelinessToken,
}

impl std::fmt::Debug for RosSubscription {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RosSubscription").finish_non_exhaustive()
    }
}

/// A sample as a subscription hands it on: its payload, if it carried rmw_zenoh's attachment.
pub type Delivery = Result<Vec<u8>, Ros2Error>;

impl RosSubscription {
    /// Declares the subscription and its token; `on_sample` runs on Zenoh's thread for each
    /// sample and must not block.
    pub async fn declare(
        session: &Session,
        node: &NodeIdentity,
        entity_id: u32,
        topic: &Topic,
        on_sample: impl Fn(Delivery) + Send + Sync + 'static,
    ) -> Result<Self, Ros2Error> {
        let key = topic.key(node.domain)?;
        let token_key = topic.token(node, entity_id, Endpoint::Subscription)?;
        let callback = move |sample: Sample| on_sample(delivery(&sample));
        let builder = session.declare_subscriber(key.clone()).advanced();
        let builder = if topic.qos.transient_local {
            // As rmw_zenoh: ask every publisher, late joiners included, for its cache.
            builder
                .history(
                    HistoryConfig::default()
                        .detect_late_publishers()
                        .max_samples(topic.qos.depth.max(1) as usize),
                )
                .subscriber_detection()
        } else {
            builder
        };
        let subscriber = builder
            .callback(callback)
            .await
            .map_err(|e| Ros2Error::Zenoh(format!("subscriber on {key}: {e}")))?;
        let token = session
            .liveliness()
            .declare_token(token_key.clone())
            .await
            .map_err(|e| Ros2Error::Zenoh(format!("token {token_key}: {e}")))?;
        tracing::debug!(%key, token = %token_key, "ROS 2 subscription declared");
        Ok(Self {
            _subscriber: subscriber,
            _token: token,
        })
    }
}

/// The payload of an rmw_zenoh sample; rmw_zenoh drops samples without a valid attachment,
/// and so do we.
fn delivery(sample: &Sample) -> Delivery {
    let attachment = sample.attachment().ok_or(Ros2Error::NoAttachment)?;
    Attachment::from_bytes(&attachment.to_bytes()).map_err(Ros2Error::Attachment)?;
    Ok(sample.payload().to_bytes().into_owned())
}
