//! The simulation harness: a whole swarm in one process, measured against ground truth.
//!
//! Layout (growing with the simulator issue):
//! - [`carmen`]: real laser logs (CARMEN `FLASER` lines), the real-data mode: one corrected
//!   trajectory split into pieces gives robots whose relative transforms are exactly known.
//! - [`mapping`]: each robot's own log-odds grid in its own frame, with scan-to-map matching.
//! - [`explore`]: frontier exploration on a robot's merged map, with decentralised allocation
//!   of frontiers by claims, shortest paths over the inflated grid and pure-pursuit following.
//!
//! This crate drives the same agent code a robot runs; it may depend on `agent`, `engine` and
//! `protocol`, and nothing depends on it but the integration tests.

pub mod carmen;
pub mod explore;
pub mod lidar;
pub mod mapping;
pub mod noise;
pub mod raycast;
pub mod robot;
pub mod world;
