//! The fault harness: real `swarm-agent run` processes, each in its own network namespace,
//! joined by veth pairs to a bridge, under a seeded schedule of faults, and checked against the
//! truth of `fixtures/cases/trio_freiburg`.
//!
//! - [`plan`]: the schedule (pure, seeded): a short profile for `cargo test`, a long one with
//!   the figures.
//! - [`netns`]: namespaces, veths, the bridge, and the faults the kernel can make without
//!   `netem`: loss and duplication (nftables), rate (tbf), a cut link, a partition.
//! - [`delay`]: packet delay in user space, through netfilter's queue.
//! - [`forward`]: a Unix socket to an agent's HTTP view inside its namespace.
//! - [`agents`]: the processes, their HTTP view, their memory.
//! - [`check`]: what convergence means, on `status.json` (pure).
//! - [`run`]: one whole run and its report.
//!
//! Robot `i` has address `10.77.0.(10+i)` inside its namespace only; its agent listens there
//! on port 7447 and connects to every other robot's, with Zenoh's default configuration
//! (gossip on, multicast off). Nothing is sent to any address outside the namespaces.

pub mod agents;
pub mod check;
pub mod delay;
pub mod forward;
pub mod netns;
pub mod plan;
pub mod run;
