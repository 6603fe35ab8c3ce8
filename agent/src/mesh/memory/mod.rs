//! An in-memory mesh: every agent of a process on one hub, with the faults a real network has.
//!
//! Messages carry the same encoded bytes as Zenoh. Each endpoint has a queue ordered by
//! delivery time, read on the hub's [`Clock`], so latency works in real time (the async
//! runtime) and in simulated time (a simulator that steps a [`ManualClock`](crate::clock::ManualClock)
//! and drains endpoints with [`Mesh::try_recv`]). Faults are seeded: the same seed drops and
//! duplicates the same messages.

use super::{Mesh, MeshError, MeshEvent, Responder, key_matches};
use crate::clock::SharedClock;
use protocol::{KeyKind, RobotId, SwarmId, key};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::cmp::Ordering;
use std::collections::{BTreeMap, BinaryHeap};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::Notify;

/// Events an endpoint holds before it drops new samples (backpressure of a slow reader).
pub const QUEUE_CAPACITY: usize = 8192;

/// Faults applied to every sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Faults {
    /// One-way delay.
    pub latency: Duration,
    /// Extra delay, uniform in `0..=jitter`.
    pub jitter: Duration,
    /// Probability that a sample is lost.
    pub drop_probability: f64,
    /// Probability that a sample arrives twice.
    pub duplicate_probability: f64,
}

impl Default for Faults {
    fn default() -> Self {
        Self {
            latency: Duration::from_millis(1),
            jitter: Duration::ZERO,
            drop_probability: 0.0,
            duplicate_probability: 0.0,
        }
    }
}

/// Counters of what the hub did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct HubStats {
    /// Samples delivered (duplicates included).
    pub delivered: u64,
    /// Samples lost on purpose.
    pub dropped: u64,
    /// Samples delivered twice.
    pub duplicated: u64,
    /// Samples lost to a full queue.
    pub overflowed: u64,
    /// Samples not delivered because of a partition.
    pub partitioned: u64,
    /// Payload bytes published, per robot.
    pub bytes_sent: u64,
}

struct Pending {
    at: Duration,
    order: u64,
    event: MeshEvent,
}

impl PartialEq for Pending {
    fn eq(&self, other: &Self) -> bool {
        (self.at, self.order) == (other.at, other.order)
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Pending {
    // Earliest first out of a max-heap.
    fn cmp(&self, other: &Self) -> Ordering {
        (other.at, other.order).cmp(&(self.at, self.order))
    }
}

struct Member {
    swarm: SwarmId,
    robot: RobotId,
    queue: BinaryHeap<Pending>,
    notify: Arc<Notify>,
    group: usize,
    bytes_sent: u64,
}

struct State {
    members: BTreeMap<u64, Member>,
    next_id: u64,
    order: u64,
    faults: Faults,
    rng: ChaCha8Rng,
    stats: HubStats,
}

struct Shared {
    clock: SharedClock,
    state: Mutex<State>,
}

/// The hub all endpoints of a process join.
#[derive(Clone)]
pub struct MemoryMesh {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for MemoryMesh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MemoryMesh").finish_non_exhaustive()
    }
}

impl MemoryMesh {
    /// A hub on `clock`, with `faults` and a seed for them.
    pub fn new(clock: SharedClock, faults: Faults, seed: u64) -> Self {
        Self {
            shared: Arc::new(Shared {
                clock,
                state: Mutex::new(State {
                    members: BTreeMap::new(),
                    next_id: 0,
                    order: 0,
                    faults,
                    rng: ChaCha8Rng::seed_from_u64(seed),
                    stats: HubStats::default(),
                }),
            }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        lock(&self.shared)
    }

    /// Joins `robot` to `swarm`: announces it to the others and tells it who is there.
    pub fn join(&self, swarm: &SwarmId, robot: &RobotId) -> Result<MemoryEndpoint, MeshError> {
        let now = self.shared.clock.now();
        let mut state = self.lock();
        if state
            .members
            .values()
            .any(|m| m.swarm == *swarm && m.robot == *robot)
        {
            return Err(MeshError::DuplicateId(robot.to_string()));
        }
        let id = state.next_id;
        state.next_id += 1;
        let notify = Arc::new(Notify::new());
        state.members.insert(
            id,
            Member {
                swarm: swarm.clone(),
                robot: robot.clone(),
                queue: BinaryHeap::new(),
                notify: Arc::clone(&notify),
                group: 0,
                bytes_sent: 0,
            },
        );
        let others: Vec<(u64, RobotId)> = state
            .members
            .iter()
            .filter(|(other, m)| **other != id && m.swarm == *swarm)
            .map(|(other, m)| (*other, m.robot.clone()))
            .collect();
        for (other, other_robot) in others {
            if !state.reachable(id, other) {
                continue;
            }
            let latency = state.faults.latency;
            state.push(
                other,
                now + latency,
                MeshEvent::Liveliness {
                    robot: robot.clone(),
                    alive: true,
                },
            );
            state.push(
                id,
                now + latency,
                MeshEvent::Liveliness {
                    robot: other_robot,
                    alive: true,
                },
            );
        }
        Ok(MemoryEndpoint {
            hub: self.clone(),
            id,
            robot: robot.clone(),
            notify,
            closed: false,
        })
    }

    /// Changes the faults from now on.
    pub fn set_faults(&self, faults: Faults) {
        self.lock().faults = faults;
    }

    /// Splits the mesh: robots in `groups[k]` reach only robots of the same group; robots not
    /// named form one more group of their own. Liveliness follows, as on a real network.
    pub fn partition(&self, groups: &[&[RobotId]]) {
        self.regroup(|robot| {
            groups
                .iter()
                .position(|g| g.contains(robot))
                .map_or(groups.len() + 1, |k| k + 1)
        });
    }

    /// Joins every group again.
    pub fn heal(&self) {
        self.regroup(|_| 0);
    }

    fn regroup(&self, group_of: impl Fn(&RobotId) -> usize) {
        let now = self.shared.clock.now();
        let mut state = self.lock();
        let before: Vec<(u64, usize)> = state.members.iter().map(|(i, m)| (*i, m.group)).collect();
        for m in state.members.values_mut() {
            m.group = group_of(&m.robot);
        }
        let ids: Vec<u64> = before.iter().map(|(i, _)| *i).collect();
        let was = |i: u64| before.iter().find(|(j, _)| *j == i).map(|(_, g)| *g);
        for &a in &ids {
            for &b in &ids {
                if a == b || !state.same_swarm(a, b) {
                    continue;
                }
                let then = was(a) == was(b);
                let now_reachable = state.reachable(a, b);
                if then != now_reachable {
                    if let Some(robot) = state.members.get(&b).map(|m| m.robot.clone()) {
                        let at = now + state.faults.latency;
                        state.push(
                            a,
                            at,
                            MeshEvent::Liveliness {
                                robot,
                                alive: now_reachable,
                            },
                        );
                    }
                }
            }
        }
    }

    /// What the hub has done so far.
    pub fn stats(&self) -> HubStats {
        self.lock().stats
    }

    /// Payload bytes `robot` has published so far.
    pub fn bytes_sent_by(&self, robot: &RobotId) -> u64 {
        self.lock()
            .members
            .values()
            .filter(|m| m.robot == *robot)
            .map(|m| m.bytes_sent)
            .sum()
    }
}

fn lock(shared: &Shared) -> MutexGuard<'_, State> {
    // A panic while holding the lock leaves plain queues behind; they are still usable.
    shared
        .state
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl State {
    fn same_swarm(&self, a: u64, b: u64) -> bool {
        match (self.members.get(&a), self.members.get(&b)) {
            (Some(x), Some(y)) => x.swarm == y.swarm,
            _ => false,
        }
    }

    fn reachable(&self, a: u64, b: u64) -> bool {
        match (self.members.get(&a), self.members.get(&b)) {
            (Some(x), Some(y)) => x.swarm == y.swarm && x.group == y.group,
            _ => false,
        }
    }

    fn delay(&mut self) -> Duration {
        let jitter = self.faults.jitter;
        let extra = if jitter.is_zero() {
            Duration::ZERO
        } else {
            let nanos = u64::try_from(jitter.as_nanos()).unwrap_or(u64::MAX);
            Duration::from_nanos(self.rng.random_range(0..=nanos))
        };
        self.faults.latency + extra
    }

    /// Queues an event; samples beyond the queue's capacity are lost (counted).
    fn push(&mut self, to: u64, at: Duration, event: MeshEvent) {
        let order = self.order;
        self.order += 1;
        let Some(member) = self.members.get_mut(&to) else {
            return;
        };
        if member.queue.len() >= QUEUE_CAPACITY && matches!(event, MeshEvent::Sample { .. }) {
            self.stats.overflowed += 1;
            return;
        }
        member.queue.push(Pending { at, order, event });
        member.notify.notify_one();
    }
}

/// One agent's endpoint on a [`MemoryMesh`]. Dropping it leaves the mesh.
pub struct MemoryEndpoint {
    hub: MemoryMesh,
    id: u64,
    robot: RobotId,
    notify: Arc<Notify>,
    closed: bool,
}

impl std::fmt::Debug for MemoryEndpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MemoryEndpoint")
            .field("robot", &self.robot)
            .finish_non_exhaustive()
    }
}

impl MemoryEndpoint {
    /// The robot this endpoint speaks for.
    pub fn robot(&self) -> &RobotId {
        &self.robot
    }

    /// When the next queued event is due, if any.
    pub fn next_due(&self) -> Option<Duration> {
        self.hub
            .lock()
            .members
            .get(&self.id)
            .and_then(|m| m.queue.peek().map(|p| p.at))
    }

    fn leave(&mut self) {
        if self.closed {
            return;
        }
        self.closed = true;
        let now = self.hub.shared.clock.now();
        let mut state = self.hub.lock();
        let others: Vec<u64> = state
            .members
            .keys()
            .copied()
            .filter(|&o| o != self.id && state.reachable(self.id, o))
            .collect();
        for other in others {
            let at = now + state.faults.latency;
            state.push(
                other,
                at,
                MeshEvent::Liveliness {
                    robot: self.robot.clone(),
                    alive: false,
                },
            );
        }
        state.members.remove(&self.id);
    }
}

impl Drop for MemoryEndpoint {
    fn drop(&mut self) {
        self.leave();
    }
}

impl Mesh for MemoryEndpoint {
    fn put(&self, key_expr: &str, payload: Vec<u8>) -> Result<(), MeshError> {
        if self.closed {
            return Err(MeshError::Closed);
        }
        let now = self.hub.shared.clock.now();
        let mut state = self.hub.lock();
        let len = payload.len() as u64;
        state.stats.bytes_sent += len;
        if let Some(me) = state.members.get_mut(&self.id) {
            me.bytes_sent += len;
        }
        let targets: Vec<u64> = state
            .members
            .keys()
            .copied()
            .filter(|&o| o != self.id && state.same_swarm(self.id, o))
            .collect();
        for target in targets {
            if !state.reachable(self.id, target) {
                state.stats.partitioned += 1;
                continue;
            }
            let drop_p = state.faults.drop_probability;
            let dup_p = state.faults.duplicate_probability;
            if drop_p > 0.0 && state.rng.random_bool(drop_p.clamp(0.0, 1.0)) {
                state.stats.dropped += 1;
                continue;
            }
            let copies = if dup_p > 0.0 && state.rng.random_bool(dup_p.clamp(0.0, 1.0)) {
                state.stats.duplicated += 1;
                2
            } else {
                1
            };
            for _ in 0..copies {
                let at = now + state.delay();
                state.stats.delivered += 1;
                state.push(
                    target,
                    at,
                    MeshEvent::Sample {
                        key: key_expr.to_owned(),
                        payload: payload.clone(),
                    },
                );
            }
        }
        Ok(())
    }

    fn request(&self, selector: &str) -> Result<(), MeshError> {
        if self.closed {
            return Err(MeshError::Closed);
        }
        let now = self.hub.shared.clock.now();
        let mut state = self.hub.lock();
        let targets: Vec<(u64, String)> = state
            .members
            .iter()
            .filter(|(o, _)| **o != self.id && state.reachable(self.id, **o))
            .map(|(o, m)| (*o, key(&m.swarm, &m.robot, KeyKind::Snapshot)))
            .filter(|(_, k)| key_matches(selector, k))
            .collect();
        let requester = state.members.get(&self.id).map(|m| m.robot.to_string());
        for (target, snapshot_key) in targets {
            let hub = self.hub.clone();
            let asker = self.id;
            let reply_key = snapshot_key.clone();
            let reply = Responder::new(move |payload| {
                let now = hub.shared.clock.now();
                let mut state = hub.lock();
                if !state.reachable(asker, target) {
                    return;
                }
                let at = now + state.delay();
                state.push(
                    asker,
                    at,
                    MeshEvent::Reply {
                        key: reply_key,
                        payload,
                    },
                );
            });
            let at = now + state.delay();
            state.push(
                target,
                at,
                MeshEvent::Query {
                    key: snapshot_key,
                    requester: requester.clone(),
                    reply,
                },
            );
        }
        Ok(())
    }

    async fn recv(&mut self) -> Option<MeshEvent> {
        loop {
            if self.closed {
                return None;
            }
            if let Some(event) = self.try_recv() {
                return Some(event);
            }
            let wait = self
                .next_due()
                .map(|at| at.saturating_sub(self.hub.shared.clock.now()));
            let notify = Arc::clone(&self.notify);
            match wait {
                // A queued event is not due yet: wait for it, or for an earlier one.
                Some(wait) => {
                    tokio::select! {
                        // A new event arrived, maybe due sooner.
                        () = notify.notified() => {}
                        // The earliest event is due.
                        () = tokio::time::sleep(wait.max(Duration::from_micros(100))) => {}
                    }
                }
                // Nothing queued: wait for something to arrive.
                None => notify.notified().await,
            }
        }
    }

    fn try_recv(&mut self) -> Option<MeshEvent> {
        let now = self.hub.shared.clock.now();
        let mut state = self.hub.lock();
        let member = state.members.get_mut(&self.id)?;
        if member.queue.peek().is_some_and(|p| p.at <= now) {
            return member.queue.pop().map(|p| p.event);
        }
        None
    }

    async fn close(mut self) -> Result<(), MeshError> {
        self.leave();
        Ok(())
    }
}

#[cfg(test)]
mod tests;
