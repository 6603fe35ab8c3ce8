//! The swarm agent: everything a robot runs besides the pure merge engine.
//!
//! Layout:
//! - [`mapfile`]: ROS map_server map files (YAML + PGM/PNG), read and written exactly.
//! - [`fsutil`]: durable, atomic file writes.
//! - [`merge_files`]: `swarm-agent merge`, map files in, merged map and report out.
//! - [`state`]: the state file an agent resumes from after a crash.
//! - [`ros2_node`]: the robot's ROS 2 map and pose in, merged map, teammates and TF out, over
//!   the agent's Zenoh session in rmw_zenoh's format.
//!
//! The merge engine itself lives in the `engine` crate, which knows nothing of files, tasks or
//! the network; this crate is the edge where bytes on disk become grids and back.

pub mod clock;
pub mod config;
pub mod convert;
pub mod fsutil;
pub mod http;
pub mod mapfile;
pub mod merge_files;
pub mod mesh;
pub mod node;
pub mod ros2_node;
pub mod runtime;
pub mod source;
pub mod state;
pub mod status;
