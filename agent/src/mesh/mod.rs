//! The mesh: how an agent reaches the others. One endpoint per agent, with two
//! implementations: [`zenoh`] (a real Zenoh peer session) and [`memory`] (in one process, for
//! tests and the simulator, with latency, loss, duplication and partitions).
//!
//! Both carry the same encoded bytes (the `protocol` envelope); the mesh knows keys and
//! payloads, not bodies. An endpoint announces its robot with a liveliness token, serves its
//! snapshot key through [`MeshEvent::Query`], and delivers everything else as events.

pub mod memory;
pub mod zenoh;

use protocol::RobotId;
use std::future::Future;

/// What an endpoint hands the runtime.
#[derive(Debug)]
pub enum MeshEvent {
    /// A message published on one of the swarm's keys (never one of our own).
    Sample {
        /// Its key expression, `swarm/<swarm>/<robot>/<kind>`.
        key: String,
        /// The encoded envelope.
        payload: Vec<u8>,
    },
    /// A robot's liveliness token appeared (`alive`) or went away.
    Liveliness {
        /// Whose token.
        robot: RobotId,
        /// Whether it is there now.
        alive: bool,
    },
    /// A peer asks for our snapshot; answer through `reply` (or drop it to answer nothing).
    Query {
        /// The key asked for (our snapshot key).
        key: String,
        /// The robot that asked, as the query names it (`None`: it does not say). Nothing
        /// proves it: only for budgets, never for trust.
        requester: Option<String>,
        /// Where the answer goes.
        reply: Responder,
    },
    /// An answer to one of our [`Mesh::request`]s.
    Reply {
        /// The key the answer came from.
        key: String,
        /// The encoded envelope.
        payload: Vec<u8>,
    },
}

/// The way back to a peer that queried us.
pub struct Responder(Box<dyn FnOnce(Vec<u8>) + Send>);

impl Responder {
    /// A responder that calls `send` with the answer.
    pub fn new(send: impl FnOnce(Vec<u8>) + Send + 'static) -> Self {
        Self(Box::new(send))
    }

    /// Sends the answer.
    pub fn send(self, payload: Vec<u8>) {
        (self.0)(payload);
    }
}

impl std::fmt::Debug for Responder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Responder")
    }
}

/// A mesh failure.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MeshError {
    /// Another live agent already uses this robot id in this swarm.
    #[error(
        "robot id `{0}` is already announced in this swarm by another agent; give this one a unique --robot-id"
    )]
    DuplicateId(String),
    /// The endpoint was closed.
    #[error("the mesh endpoint is closed")]
    Closed,
    /// A key that the mesh refused.
    #[error("invalid key expression `{key}`: {reason}")]
    Key {
        /// The key.
        key: String,
        /// Why.
        reason: String,
    },
    /// The Zenoh configuration was refused.
    #[error("zenoh configuration: {0}")]
    Config(String),
    /// Zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// One agent's endpoint on the mesh.
///
/// `put` and `request` never block: a congested mesh drops messages (the protocol repairs
/// gaps with keyframes) rather than stalling the agent's loop.
pub trait Mesh: Send + 'static {
    /// Publishes `payload` on `key`.
    fn put(&self, key: &str, payload: Vec<u8>) -> Result<(), MeshError>;
    /// Asks every queryable matching `selector`; answers arrive as [`MeshEvent::Reply`].
    fn request(&self, selector: &str) -> Result<(), MeshError>;
    /// The next event; `None` once the endpoint is closed.
    fn recv(&mut self) -> impl Future<Output = Option<MeshEvent>> + Send;
    /// The next event if one is ready now.
    fn try_recv(&mut self) -> Option<MeshEvent>;
    /// Withdraws the liveliness token and closes the endpoint.
    fn close(self) -> impl Future<Output = Result<(), MeshError>> + Send;
}

/// Whether key expression `key` matches `pattern`, where `*` stands for one chunk and `**` for
/// any number of chunks (Zenoh's rules for the patterns this crate uses).
pub fn key_matches(pattern: &str, key: &str) -> bool {
    fn go(p: &[&str], k: &[&str]) -> bool {
        match (p.first(), k.first()) {
            (None, None) => true,
            (Some(&"**"), _) => go(&p[1..], k) || (!k.is_empty() && go(p, &k[1..])),
            (Some(pc), Some(kc)) => (*pc == "*" || pc == kc) && go(&p[1..], &k[1..]),
            _ => false,
        }
    }
    let p: Vec<&str> = pattern.split('/').collect();
    let k: Vec<&str> = key.split('/').collect();
    go(&p, &k)
}

#[cfg(test)]
mod tests {
    use super::key_matches;

    #[test]
    fn key_patterns() {
        assert!(key_matches("swarm/s/*/snapshot", "swarm/s/a/snapshot"));
        assert!(key_matches("swarm/s/a/snapshot", "swarm/s/a/snapshot"));
        assert!(!key_matches("swarm/s/*/snapshot", "swarm/s/a/grid"));
        assert!(!key_matches("swarm/s/*/snapshot", "swarm/t/a/snapshot"));
        assert!(key_matches("swarm/s/**", "swarm/s/a/grid"));
        assert!(key_matches("swarm/**/grid", "swarm/s/a/grid"));
        assert!(!key_matches("swarm/s/*", "swarm/s/a/grid"));
    }
}
