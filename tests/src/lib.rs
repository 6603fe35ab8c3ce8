//! Integration tests across crates live in `tests/tests/`. This library holds what they share
//! with the `swarm-faults` binary:
//!
//! - [`faults`]: real `swarm-agent run` processes, each in its own network namespace, joined by
//!   veth pairs to a bridge, under a seeded schedule of link faults, kills and partitions, and
//!   checked against the truth of a fixture case. Its plan, relay and checks are pure enough
//!   to test without rights; creating namespaces needs root.

pub mod faults;
