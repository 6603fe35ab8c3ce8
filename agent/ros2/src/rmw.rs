//! rmw_zenoh's conventions on top of Zenoh (from `docs/design.md` and
//! `rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`, `attachment_helpers.cpp`, `qos.cpp`,
//! `rmw_publisher_data.cpp` and `rmw_subscription_data.cpp` of ros2/rmw_zenoh).
//!
//! - A topic's data key: `<domain>/<topic without its outer slashes>/<pkg>::msg::dds_::<Name>_/
//!   RIHS01_<hex>` ([`topic_key`]).
//! - Every sample's attachment: sequence number (`i64` LE, from 1), source timestamp (`i64` LE,
//!   nanoseconds since the epoch), the length byte 16, the publisher's 16-byte GID
//!   ([`Attachment`]; rmw_zenoh drops samples without it).
//! - Graph discovery: liveliness tokens `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/
//!   <enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`, each name with `/` mangled to
//!   `%` ([`node_token`], [`endpoint_token`]).

use crate::error::{AttachmentError, NameError};
use sha2::{Digest, Sha256};

/// The admin space of rmw_zenoh's liveliness tokens.
pub const LIVELINESS_PREFIX: &str = "@ros2_lv";

/// Bytes of a GID.
pub const GID_LEN: usize = 16;

/// Bytes of an attachment.
pub const ATTACHMENT_LEN: usize = 8 + 8 + 1 + GID_LEN;

/// `pkg/msg/Name` as DDS names it, which rmw_zenoh uses in keys: `pkg::msg::dds_::Name_`.
pub fn dds_type_name(type_name: &str) -> String {
    let mut parts = type_name.rsplitn(2, '/');
    let name = parts.next().unwrap_or_default();
    let package = parts.next().unwrap_or_default();
    format!("{}::dds_::{name}_", package.replace('/', "::"))
}

fn check_chars(name: &str) -> Result<(), NameError> {
    let invalid = |why| NameError::Invalid {
        name: name.to_owned(),
        why,
    };
    if !name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '/')
    {
        return Err(invalid("only letters, digits, '_' and '/'"));
    }
    if name.contains("//") {
        return Err(invalid("an empty token ('//')"));
    }
    if name
        .split('/')
        .any(|token| token.starts_with(|c: char| c.is_ascii_digit()))
    {
        return Err(invalid("a token starting with a digit"));
    }
    Ok(())
}

/// A namespace made absolute: `""` and `"/"` are the root `"/"`; `robot1` is `/robot1`.
pub fn namespace(ns: &str) -> Result<String, NameError> {
    let trimmed = ns.trim_end_matches('/');
    if trimmed.is_empty() {
        return Ok("/".to_owned());
    }
    check_chars(trimmed)?;
    Ok(if trimmed.starts_with('/') {
        trimmed.to_owned()
    } else {
        format!("/{trimmed}")
    })
}

/// A topic name resolved in `ns` as ROS does: `/tf` stays, `map` in `/robot1` is
/// `/robot1/map`.
pub fn resolve_topic(ns: &str, topic: &str) -> Result<String, NameError> {
    if topic.is_empty() || topic == "/" {
        return Err(NameError::Empty);
    }
    check_chars(topic)?;
    if topic.ends_with('/') {
        return Err(NameError::Invalid {
            name: topic.to_owned(),
            why: "a '/' at the end",
        });
    }
    if topic.starts_with('/') {
        return Ok(topic.to_owned());
    }
    let ns = namespace(ns)?;
    Ok(if ns == "/" {
        format!("/{topic}")
    } else {
        format!("{ns}/{topic}")
    })
}

/// A node name: letters, digits and `_`, not starting with a digit.
pub fn node_name(name: &str) -> Result<String, NameError> {
    if name.is_empty() {
        return Err(NameError::Empty);
    }
    if name.contains('/') {
        return Err(NameError::Invalid {
            name: name.to_owned(),
            why: "a '/' in a node name",
        });
    }
    check_chars(name)?;
    Ok(name.to_owned())
}

/// The key a topic's samples are put on.
pub fn topic_key(domain: u32, topic: &str, type_name: &str, type_hash: &str) -> String {
    format!(
        "{domain}/{}/{}/{type_hash}",
        topic.trim_matches('/'),
        dds_type_name(type_name)
    )
}

/// `/` to `%`, as rmw_zenoh mangles names inside one key chunk.
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// The QoS of an endpoint, as far as the agent uses them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Reliable (else best effort).
    pub reliable: bool,
    /// Transient local (else volatile): late joiners get the last `depth` samples.
    pub transient_local: bool,
    /// Keep-last depth.
    pub depth: u32,
}

/// rmw_zenoh's default depth, left out of the QoS string.
const DEFAULT_DEPTH: u32 = 42;

impl Qos {
    /// The QoS string of liveliness tokens: `reliability:durability:history,depth:deadline:
    /// lifespan:liveliness`, each left empty where it equals rmw_zenoh's default (reliable,
    /// volatile, keep last 42, infinite durations, automatic liveliness).
    pub fn token(&self) -> String {
        // rmw's enums: RELIABILITY_BEST_EFFORT = 2, DURABILITY_TRANSIENT_LOCAL = 1.
        let reliability = if self.reliable { "" } else { "2" };
        let durability = if self.transient_local { "1" } else { "" };
        let depth = if self.depth == DEFAULT_DEPTH {
            String::new()
        } else {
            self.depth.to_string()
        };
        format!("{reliability}:{durability}:,{depth}:,:,:,,")
    }
}

/// Which kind of endpoint a token announces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endpoint {
    /// A publisher (`MP`).
    Publisher,
    /// A subscription (`MS`).
    Subscription,
}

/// The node a set of tokens belongs to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeIdentity {
    /// ROS domain id.
    pub domain: u32,
    /// The Zenoh session id, as Zenoh writes it.
    pub zid: String,
    /// The node's id within the session.
    pub node_id: u32,
    /// Absolute namespace (`/` for the root).
    pub namespace: String,
    /// Node name.
    pub name: String,
}

impl NodeIdentity {
    fn prefix(&self, entity_id: u32, kind: &str) -> String {
        format!(
            "{LIVELINESS_PREFIX}/{}/{}/{}/{entity_id}/{kind}/%/{}/{}",
            self.domain,
            self.zid,
            self.node_id,
            mangle(&self.namespace),
            self.name
        )
    }
}

/// The node's token (`NN`; its entity id is its node id).
pub fn node_token(node: &NodeIdentity) -> String {
    node.prefix(node.node_id, "NN")
}

/// A publisher's or subscription's token.
pub fn endpoint_token(
    node: &NodeIdentity,
    entity_id: u32,
    kind: Endpoint,
    topic: &str,
    type_name: &str,
    type_hash: &str,
    qos: Qos,
) -> String {
    let kind = match kind {
        Endpoint::Publisher => "MP",
        Endpoint::Subscription => "MS",
    };
    format!(
        "{}/{}/{}/{type_hash}/{}",
        node.prefix(entity_id, kind),
        mangle(topic),
        dds_type_name(type_name),
        qos.token()
    )
}

/// A GID for an endpoint, from its liveliness token. rmw_zenoh takes XXH3-128 of the token;
/// any stable 16 bytes unique per endpoint serve (subscribers only pass it on).
pub fn gid_of(token: &str) -> [u8; GID_LEN] {
    let digest = Sha256::digest(token.as_bytes());
    let mut gid = [0u8; GID_LEN];
    gid.copy_from_slice(&digest[..GID_LEN]);
    gid
}

/// What rmw_zenoh attaches to every sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    /// The publisher's sequence number, from 1.
    pub sequence: i64,
    /// When it was published, nanoseconds since the epoch.
    pub source_timestamp_ns: i64,
    /// The publisher's GID.
    pub gid: [u8; GID_LEN],
}

impl Attachment {
    /// The 33 bytes: zenoh-ext's serialisation of (i64, i64, [u8; 16]), the array with its
    /// length as one LEB128 byte.
    pub fn to_bytes(&self) -> [u8; ATTACHMENT_LEN] {
        let mut out = [0u8; ATTACHMENT_LEN];
        out[..8].copy_from_slice(&self.sequence.to_le_bytes());
        out[8..16].copy_from_slice(&self.source_timestamp_ns.to_le_bytes());
        out[16] = GID_LEN as u8;
        out[17..].copy_from_slice(&self.gid);
        out
    }

    /// Reads the 33 bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, AttachmentError> {
        let bytes: &[u8; ATTACHMENT_LEN] = bytes
            .try_into()
            .map_err(|_| AttachmentError::Length(bytes.len()))?;
        if bytes[16] != GID_LEN as u8 {
            return Err(AttachmentError::GidLength(bytes[16]));
        }
        let mut sequence = [0u8; 8];
        sequence.copy_from_slice(&bytes[..8]);
        let mut stamp = [0u8; 8];
        stamp.copy_from_slice(&bytes[8..16]);
        let mut gid = [0u8; GID_LEN];
        gid.copy_from_slice(&bytes[17..]);
        Ok(Self {
            sequence: i64::from_le_bytes(sequence),
            source_timestamp_ns: i64::from_le_bytes(stamp),
            gid,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_as_rmw_zenoh_writes_them() {
        assert_eq!(
            dds_type_name("nav_msgs/msg/OccupancyGrid"),
            "nav_msgs::msg::dds_::OccupancyGrid_"
        );
        assert_eq!(
            topic_key(0, "/map", "nav_msgs/msg/OccupancyGrid", "RIHS01_ab"),
            "0/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_ab"
        );
        assert_eq!(
            topic_key(
                7,
                "/robot1/swarm/merged_map",
                "nav_msgs/msg/OccupancyGrid",
                "H"
            ),
            "7/robot1/swarm/merged_map/nav_msgs::msg::dds_::OccupancyGrid_/H"
        );
    }

    #[test]
    fn names_resolve_in_their_namespace() {
        assert_eq!(resolve_topic("", "map").unwrap(), "/map");
        assert_eq!(resolve_topic("/", "map").unwrap(), "/map");
        assert_eq!(resolve_topic("robot1", "map").unwrap(), "/robot1/map");
        assert_eq!(resolve_topic("/robot1/", "tf").unwrap(), "/robot1/tf");
        assert_eq!(resolve_topic("/robot1", "/tf").unwrap(), "/tf");
        for bad in ["", "/", "map/", "a//b", "m ap", "2map", "é"] {
            assert!(resolve_topic("", bad).is_err(), "{bad:?}");
        }
        assert!(namespace("/a b").is_err());
        assert!(node_name("a/b").is_err());
    }

    #[test]
    fn qos_strings_leave_defaults_empty() {
        let map = Qos {
            reliable: true,
            transient_local: true,
            depth: 1,
        };
        assert_eq!(map.token(), ":1:,1:,:,:,,");
        let default = Qos {
            reliable: true,
            transient_local: false,
            depth: 42,
        };
        assert_eq!(default.token(), "::,:,:,:,,");
        let sensor = Qos {
            reliable: false,
            transient_local: false,
            depth: 5,
        };
        assert_eq!(sensor.token(), "2::,5:,:,:,,");
    }

    #[test]
    fn tokens_have_every_chunk_and_mangled_names() {
        let node = NodeIdentity {
            domain: 0,
            zid: "1f2e".to_owned(),
            node_id: 0,
            namespace: "/robot1".to_owned(),
            name: "swarm_agent".to_owned(),
        };
        assert_eq!(
            node_token(&node),
            "@ros2_lv/0/1f2e/0/0/NN/%/%robot1/swarm_agent"
        );
        let token = endpoint_token(
            &node,
            3,
            Endpoint::Subscription,
            "/robot1/map",
            "nav_msgs/msg/OccupancyGrid",
            "RIHS01_00",
            Qos {
                reliable: true,
                transient_local: true,
                depth: 1,
            },
        );
        assert_eq!(
            token,
            "@ros2_lv/0/1f2e/0/3/MS/%/%robot1/swarm_agent/%robot1%map/\
             nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_00/:1:,1:,:,:,,"
        );
        // rmw_zenoh refuses tokens with empty chunks: the root namespace is "%".
        let root = NodeIdentity {
            namespace: "/".to_owned(),
            ..node
        };
        assert!(!node_token(&root).contains("//"));
        assert_ne!(gid_of(&token), gid_of(&node_token(&root)));
    }

    #[test]
    fn attachments_are_33_bytes_and_checked() {
        let a = Attachment {
            sequence: 1,
            source_timestamp_ns: 1_700_000_000_000_000_000,
            gid: [7; 16],
        };
        let bytes = a.to_bytes();
        assert_eq!(bytes.len(), 33);
        assert_eq!(&bytes[..8], &[1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(bytes[16], 16);
        assert_eq!(Attachment::from_bytes(&bytes), Ok(a));
        assert_eq!(
            Attachment::from_bytes(&bytes[..32]),
            Err(AttachmentError::Length(32))
        );
        let mut bad = bytes;
        bad[16] = 15;
        assert_eq!(
            Attachment::from_bytes(&bad),
            Err(AttachmentError::GidLength(15))
        );
    }
}
