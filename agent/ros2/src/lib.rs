//! ROS 2 as rmw_zenoh puts it on Zenoh, without ROS and without I/O: what the agent needs to
//! read a robot's `/map` and pose and to give back its merged map, teammates and TF.
//!
//! - [`cdr`]: classic CDR, written and read with bounds (a hostile length is an error, never
//!   an allocation).
//! - [`msg`]: the messages (`nav_msgs/msg/OccupancyGrid`, `tf2_msgs/msg/TFMessage`,
//!   `geometry_msgs/msg/PoseStamped`, `PoseArray`, and what they nest) and [`msg::Message`].
//! - [`typehash`]: RIHS01 type hashes computed from the definitions (REP 2011).
//! - [`rmw`]: rmw_zenoh's key expressions, sample attachment, QoS strings and liveliness
//!   tokens.
//!
//! ```
//! use ros2::msg::{self, StringMsg};
//! let bytes = msg::encode(&StringMsg { data: "hi".into() }).unwrap();
//! assert_eq!(bytes, [0, 1, 0, 0, 3, 0, 0, 0, b'h', b'i', 0]);
//! assert_eq!(msg::decode::<StringMsg>(&bytes).unwrap().data, "hi");
//! let key = ros2::rmw::topic_key(0, "/chatter", "std_msgs/msg/String",
//!     &ros2::typehash::rihs01("std_msgs/msg/String").unwrap());
//! assert!(key.starts_with("0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74"));
//! ```
//!
//! This crate knows nothing of Zenoh sessions, tokio or the merge engine; the agent's `ros2`
//! module is the glue.

#![deny(missing_docs)]

pub mod cdr;
pub mod error;
pub mod msg;
pub mod rmw;
pub mod typehash;

pub use error::{AttachmentError, CdrError, NameError};
