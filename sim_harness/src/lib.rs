//! The simulation harness: a whole swarm in one process, measured against ground truth.
//!
//! Layout (growing with the simulator issue):
//! - [`carmen`]: real laser logs (CARMEN `FLASER` lines), the real-data mode: one corrected
//!   trajectory split into pieces gives robots whose relative transforms are exactly known.
//! - [`mapping`]: each simulated robot's own mapping (a growing log-odds grid in its own map
//!   frame, scan-to-map matching against odometry drift), what its SLAM would give the agent.
//!
//! This crate drives the same agent code a robot runs; it may depend on `agent`, `engine` and
//! `protocol`, and nothing depends on it but the integration tests.

pub mod carmen;
pub mod lidar;
pub mod mapping;
pub mod noise;
pub mod raycast;
pub mod robot;
pub mod world;
