//! What the node refuses from the mesh, and how much it gives away.
//!
//! - [`Refusals`]: messages refused, counted by reason ([`Refusal`]) for `status.json`, and
//!   logged at most once a second per reason with the count since the last line, so a flood of
//!   garbage is a few lines a second, not one per message.
//! - [`QueryBudget`]: snapshot queries answered, per requester and in all. A snapshot is a whole
//!   map; without a budget anyone on the network could make every robot send its map as fast as
//!   it asks. A requester is named by the query itself (the mesh passes on what it claims).
//!   Each name has its own budget; names of robots that never sent a valid message (strangers
//!   inventing names, or nobody) also share one pool, so they cannot use up what the swarm's
//!   robots are owed. A stranger that names itself after a real robot spends that robot's
//!   budget: only authentication (TLS and access control) tells them apart.

use std::collections::BTreeMap;
use std::time::Duration;

/// Why a message from the mesh was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Refusal {
    /// Not a protocol message: garbage, truncated, damaged, or a length over its limit.
    Undecodable,
    /// A protocol major version this agent does not speak.
    Version,
    /// An envelope whose sender is not the robot of the key it came on.
    Forged,
    /// A body on a key of another kind, or a snapshot nobody asked for.
    Misaddressed,
    /// Decoded, but contradicts the protocol (such as a delta that does not fit its map).
    Invalid,
    /// A sequence number already seen from that stream: a replay or a duplicate.
    Replayed,
    /// From a robot that found the peer table full of robots that had spoken.
    Crowded,
    /// A snapshot query over its requester's budget or the node's; not answered.
    QueryLimited,
}

impl Refusal {
    /// Every reason, in the order `status.json` lists them.
    pub const ALL: [Refusal; 8] = [
        Refusal::Undecodable,
        Refusal::Version,
        Refusal::Forged,
        Refusal::Misaddressed,
        Refusal::Invalid,
        Refusal::Replayed,
        Refusal::Crowded,
        Refusal::QueryLimited,
    ];

    /// Its name in logs and `status.json`.
    pub fn name(self) -> &'static str {
        match self {
            Refusal::Undecodable => "undecodable",
            Refusal::Version => "version",
            Refusal::Forged => "forged",
            Refusal::Misaddressed => "misaddressed",
            Refusal::Invalid => "invalid",
            Refusal::Replayed => "replayed",
            Refusal::Crowded => "crowded",
            Refusal::QueryLimited => "query_limited",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Least time between two log lines about one reason.
pub const LOG_INTERVAL: Duration = Duration::from_secs(1);

/// Refused messages by reason, with the log's rate limit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Refusals {
    counts: [u64; 8],
    /// Per reason: when it was last logged, and how many came since.
    logged: [(Option<Duration>, u64); 8],
}

impl Refusals {
    /// How many were refused for `reason`.
    pub fn count(&self, reason: Refusal) -> u64 {
        self.counts[reason.index()]
    }

    /// Every refusal except replays, which a lossy mesh's duplicates make in normal running.
    pub fn total(&self) -> u64 {
        Refusal::ALL
            .iter()
            .filter(|r| **r != Refusal::Replayed)
            .map(|r| self.count(*r))
            .sum()
    }

    /// Counts one refusal of the message on `key` for `reason`, and logs it unless this reason
    /// was logged less than [`LOG_INTERVAL`] ago (monotonic `now`).
    pub fn record(
        &mut self,
        reason: Refusal,
        key: &str,
        why: &dyn std::fmt::Display,
        now: Duration,
    ) {
        let i = reason.index();
        self.counts[i] = self.counts[i].saturating_add(1);
        let (last, since) = &mut self.logged[i];
        *since = since.saturating_add(1);
        if last.is_some_and(|t| now.saturating_sub(t) < LOG_INTERVAL) {
            return;
        }
        let (refused, total) = (*since, self.counts[i]);
        *last = Some(now);
        *since = 0;
        let replay = reason == Refusal::Replayed;
        let reason = reason.name();
        if replay {
            // Duplicates are normal on a lossy mesh; worth a line only when debugging.
            tracing::debug!(%key, reason, %why, refused, total, "message refused");
        } else {
            tracing::warn!(%key, reason, %why, refused, total, "message refused (refused: since the last such line)");
        }
    }
}

/// A token bucket: `burst` answers at once, then `per_second`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Bucket {
    tokens: f64,
    at: Duration,
}

impl Bucket {
    fn full(burst: f64, now: Duration) -> Self {
        Self {
            tokens: burst,
            at: now,
        }
    }

    fn refill(&mut self, burst: f64, per_second: f64, now: Duration) {
        let elapsed = now.saturating_sub(self.at).as_secs_f64();
        self.tokens = (self.tokens + elapsed * per_second).min(burst);
        self.at = self.at.max(now);
    }
}

/// Snapshot queries one requester gets answered at once...
pub const REQUESTER_BURST: f64 = 3.0;
/// ...and then per second (one every 2 s: a peer asks again only after its retry interval).
pub const REQUESTER_RATE: f64 = 0.5;
/// Snapshot queries the node answers at once to requesters it does not know...
pub const NODE_BURST: f64 = 16.0;
/// ...and then per second.
pub const NODE_RATE: f64 = 2.0;
/// Requesters remembered; beyond, the one heard from longest ago is forgotten.
pub const MAX_REQUESTERS: usize = 256;

/// The snapshot-query budget, per requester and for the node.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryBudget {
    node: Option<Bucket>,
    requesters: BTreeMap<String, Bucket>,
}

impl Default for QueryBudget {
    fn default() -> Self {
        Self::new()
    }
}

/// Who a query without a name is counted as.
const ANONYMOUS: &str = "";

impl QueryBudget {
    /// A budget with nothing spent.
    pub fn new() -> Self {
        Self {
            node: None,
            requesters: BTreeMap::new(),
        }
    }

    /// Whether a query from `requester` (as it names itself; `None`: unnamed, all such share
    /// one budget) may be answered at monotonic `now`; spends the budget if so. `known`: the
    /// name is a robot that sent valid messages, whose queries do not draw on the strangers'
    /// pool.
    pub fn allow(&mut self, requester: Option<&str>, known: bool, now: Duration) -> bool {
        let name = requester.unwrap_or(ANONYMOUS);
        let node = self
            .node
            .get_or_insert_with(|| Bucket::full(NODE_BURST, now));
        node.refill(NODE_BURST, NODE_RATE, now);
        if !self.requesters.contains_key(name) && self.requesters.len() >= MAX_REQUESTERS {
            // Forgetting a requester gives it a full bucket again, so forget the one that
            // would have refilled most by now anyway.
            if let Some(oldest) = self
                .requesters
                .iter()
                .min_by_key(|(_, b)| b.at)
                .map(|(k, _)| k.clone())
            {
                self.requesters.remove(&oldest);
            }
        }
        let own = self
            .requesters
            .entry(name.to_owned())
            .or_insert_with(|| Bucket::full(REQUESTER_BURST, now));
        own.refill(REQUESTER_BURST, REQUESTER_RATE, now);
        let known = known && requester.is_some();
        if own.tokens < 1.0 || (!known && node.tokens < 1.0) {
            return false;
        }
        own.tokens -= 1.0;
        if !known {
            node.tokens -= 1.0;
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(secs: f64) -> Duration {
        Duration::from_secs_f64(secs)
    }

    #[test]
    fn refusals_count_every_message_and_log_a_line_a_second() {
        let mut r = Refusals::default();
        for i in 0..100 {
            r.record(Refusal::Forged, "k", &"x", s(f64::from(i) * 0.01));
        }
        assert_eq!(r.count(Refusal::Forged), 100);
        assert_eq!(r.count(Refusal::Undecodable), 0);
        // One line at t = 0; the 99 since are waiting for the next one.
        assert_eq!(r.logged[Refusal::Forged.index()], (Some(s(0.0)), 99));
        r.record(Refusal::Forged, "k", &"x", s(1.5));
        assert_eq!(r.logged[Refusal::Forged.index()], (Some(s(1.5)), 0));
        r.record(Refusal::Replayed, "k", &"x", s(1.5));
        assert_eq!(r.total(), 101, "replays are counted apart");
        assert_eq!(r.count(Refusal::Replayed), 1);
    }

    #[test]
    fn one_requester_gets_its_burst_then_its_rate() {
        let mut b = QueryBudget::new();
        let answered = (0..100)
            .filter(|_| b.allow(Some("a"), false, s(0.0)))
            .count();
        assert_eq!(answered, 3);
        // Another requester is not held back by the first one's flood.
        assert!(b.allow(Some("b"), false, s(0.0)));
        // Two seconds later the first gets one more.
        assert!(b.allow(Some("a"), false, s(2.0)));
        assert!(!b.allow(Some("a"), false, s(2.1)));
    }

    #[test]
    fn strangers_inventing_names_get_the_node_budget_at_most() {
        let mut b = QueryBudget::new();
        let answered = (0..1000)
            .filter(|i| b.allow(Some(&format!("fake{i}")), false, s(0.0)))
            .count();
        assert_eq!(answered, 16);
        // Ten seconds of flooding with new names: at most the node's rate.
        let later = (0..1000)
            .filter(|i| b.allow(Some(&format!("new{i}")), false, s(10.0)))
            .count();
        assert_eq!(later, 16, "refilled to the burst, no more");
        assert!(b.requesters.len() <= MAX_REQUESTERS);
        // A robot of the swarm is still answered: strangers spent their pool, not its budget.
        assert!(b.allow(Some("r1"), true, s(10.0)));
        assert!(
            !b.allow(Some("r2"), false, s(10.0)),
            "an unknown name waits"
        );
    }

    #[test]
    fn unnamed_queries_share_one_budget() {
        let mut b = QueryBudget::new();
        let answered = (0..10).filter(|_| b.allow(None, true, s(0.0))).count();
        assert_eq!(answered, 3);
    }
}
