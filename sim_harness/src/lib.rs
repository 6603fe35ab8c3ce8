//! The simulation harness: a whole swarm in one process, measured against ground truth.
//!
//! Layout:
//! - [`world`]: ground truth, generated indoor floors or a real map; [`raycast`]: exact cell
//!   traversal; [`lidar`]: the YDLidar X4-like sensor; [`noise`]: Gaussian samples.
//! - [`robot`]: differential drive with collisions, odometry that drifts.
//! - [`mapping`]: each robot's own log-odds map in its own frame, with scan matching.
//! - [`explore`]: frontiers, paths, claims and path following on the merged map.
//! - [`scenario`], [`swarm`]: N robots with N real agent nodes stepped in simulated time on
//!   the in-memory mesh (or real Zenoh sessions on loopback).
//! - [`metrics`], [`report`], [`picture`], [`plot`]: measuring against the truth and writing
//!   `report.json`, maps, pictures and charts; [`sweep`]: the paper's time analysis.
//! - [`carmen`]: real laser logs (CARMEN `FLASER` lines), the real-data mode: one corrected
//!   trajectory split into pieces gives robots whose relative transforms are exactly known.
//!
//! This crate drives the same agent code a robot runs; it may depend on `agent`, `engine` and
//! `protocol`, and nothing depends on it but the integration tests.

pub mod carmen;
pub mod explore;
pub mod lidar;
pub mod mapping;
pub mod metrics;
pub mod noise;
pub mod picture;
pub mod plot;
pub mod raycast;
pub mod report;
pub mod robot;
pub mod scenario;
pub mod swarm;
pub mod sweep;
pub mod world;
mod zenoh_sim;
