//! The bounded channels between Zenoh's callbacks and [`super::ZenohMesh`]'s `recv`: samples,
//! queries and replies in a fair queue (dropped and counted when full), liveliness on its own
//! channel (coalesced per robot when full, never lost).
//!
//! The fair queue keeps one queue per source (the robot a key names, or who a query says it
//! is) and hands events out round robin, so a peer that floods (a stranger, or a robot gone
//! wrong) fills its own queue and delays only itself: when the queue is full, the event that
//! goes is the newest of the longest queue. It is bounded in events ([`EVENT_CAPACITY`], at
//! most [`SOURCE_CAPACITY`] per source) and in bytes ([`QUEUED_BYTES_CAPACITY`]).

use super::{EVENT_CAPACITY, LIVELINESS_CAPACITY};
use crate::mesh::MeshEvent;
use protocol::RobotId;
use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;
use tokio::sync::Notify;
use tokio::sync::mpsc::{self, error::TrySendError};

/// Least time between two warnings about dropped events.
const DROP_WARN_INTERVAL_NANOS: u64 = 1_000_000_000;

/// `Drops::last_warn_nanos` before the first warning.
const NEVER_WARNED: u64 = u64::MAX;

/// Events one source may have waiting.
pub const SOURCE_CAPACITY: usize = EVENT_CAPACITY / 8;

/// Payload bytes waiting, over all sources (a message may be megabytes).
pub const QUEUED_BYTES_CAPACITY: usize = 64 << 20;

/// Sources with a queue of their own; events of further ones share [`SHARED_SOURCE`]'s.
pub const MAX_SOURCES: usize = 256;

/// The source of events that name nobody, or of sources beyond [`MAX_SOURCES`].
const SHARED_SOURCE: &str = "";

/// Samples, queries and replies waiting, per source.
#[derive(Default)]
struct FairQueue {
    queues: BTreeMap<String, VecDeque<MeshEvent>>,
    /// Sources with something waiting, in the order they are served.
    ready: VecDeque<String>,
    events: usize,
    bytes: usize,
}

fn payload_bytes(event: &MeshEvent) -> usize {
    match event {
        MeshEvent::Sample { payload, .. } | MeshEvent::Reply { payload, .. } => payload.len(),
        MeshEvent::Query { .. } | MeshEvent::Liveliness { .. } => 0,
    }
}

impl FairQueue {
    /// Queues `event` from `source`; gives back the event dropped to make room, if any.
    fn push(&mut self, source: &str, event: MeshEvent) -> Option<MeshEvent> {
        let own = self.queues.contains_key(source) || self.queues.len() < MAX_SOURCES;
        let source = if own { source } else { SHARED_SOURCE };
        if self
            .queues
            .get(source)
            .is_some_and(|q| q.len() >= SOURCE_CAPACITY)
        {
            return Some(event);
        }
        let size = payload_bytes(&event);
        let mut dropped = None;
        if self.events >= EVENT_CAPACITY || self.bytes + size > QUEUED_BYTES_CAPACITY {
            // Make room at the expense of the longest queue, unless that is this source's.
            let longest = self
                .queues
                .iter()
                .max_by_key(|(_, q)| q.len())
                .map(|(k, q)| (k.clone(), q.len()));
            let mine = self.queues.get(source).map_or(0, VecDeque::len);
            match longest {
                Some((victim, len)) if len > mine + 1 => {
                    dropped = self.pop_back(&victim);
                }
                _ => return Some(event),
            }
            if self.bytes + size > QUEUED_BYTES_CAPACITY {
                return dropped.or(Some(event));
            }
        }
        let queue = self.queues.entry(source.to_owned()).or_default();
        if queue.is_empty() {
            self.ready.push_back(source.to_owned());
        }
        queue.push_back(event);
        self.events += 1;
        self.bytes += size;
        dropped
    }

    fn pop_back(&mut self, source: &str) -> Option<MeshEvent> {
        let queue = self.queues.get_mut(source)?;
        let event = queue.pop_back()?;
        if queue.is_empty() {
            self.queues.remove(source);
            self.ready.retain(|s| s != source);
        }
        self.events -= 1;
        self.bytes -= payload_bytes(&event);
        Some(event)
    }

    /// The next event, round robin over the sources.
    fn pop(&mut self) -> Option<MeshEvent> {
        let source = self.ready.pop_front()?;
        let queue = self.queues.get_mut(&source)?;
        let event = queue.pop_front()?;
        if queue.is_empty() {
            self.queues.remove(&source);
        } else {
            self.ready.push_back(source);
        }
        self.events -= 1;
        self.bytes -= payload_bytes(&event);
        Some(event)
    }
}

/// State shared by the sending and the receiving half.
pub(super) struct Shared {
    /// Samples, queries and replies.
    events: Mutex<FairQueue>,
    /// Wakes `recv` when `events` gains one.
    events_ready: Notify,
    /// Liveliness changes that did not fit in their channel: each robot's latest state.
    overflow: Mutex<BTreeMap<RobotId, bool>>,
    /// Wakes `recv` when `overflow` gains an entry.
    overflowed: Notify,
    drops: Drops,
}

impl Shared {
    fn events(&self) -> MutexGuard<'_, FairQueue> {
        // Nothing panics while holding the lock; a poisoned queue is still a valid queue.
        self.events.lock().unwrap_or_else(PoisonError::into_inner)
    }

    pub(super) fn overflow(&self) -> MutexGuard<'_, BTreeMap<RobotId, bool>> {
        // Nothing panics while holding the lock; a poisoned map is still a valid map.
        self.overflow.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// Events lost to a full channel, and when we last said so.
pub(super) struct Drops {
    count: AtomicU64,
    last_warn_nanos: AtomicU64,
    epoch: Instant,
}

impl Drops {
    pub(super) fn record(&self, what: &'static str) {
        let total = self.count.fetch_add(1, Ordering::Relaxed).saturating_add(1);
        let now_nanos = u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(NEVER_WARNED - 1);
        let last = self.last_warn_nanos.load(Ordering::Relaxed);
        let due =
            last == NEVER_WARNED || now_nanos.saturating_sub(last) >= DROP_WARN_INTERVAL_NANOS;
        if due
            && self
                .last_warn_nanos
                .compare_exchange(last, now_nanos, Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
        {
            tracing::warn!(
                dropped_total = total,
                "mesh event channel full ({EVENT_CAPACITY}): dropped a {what}; \
                 the agent is not keeping up with the mesh"
            );
        }
    }
}

/// The sending half, cloned into every Zenoh callback. Never blocks.
#[derive(Clone)]
pub(super) struct Outbox {
    liveliness: mpsc::Sender<(RobotId, bool)>,
    shared: Arc<Shared>,
}

impl Outbox {
    /// Events lost so far because the event channel was full.
    pub(super) fn dropped(&self) -> u64 {
        self.shared.drops.count.load(Ordering::Relaxed)
    }

    /// Queues `event` from `source` (the robot it is from, as far as anyone can tell).
    pub(super) fn event(&self, source: &str, event: MeshEvent) {
        let dropped = self.shared.events().push(source, event);
        match dropped {
            Some(event) => self.shared.drops.record(event_name(&event)),
            None => self.shared.events_ready.notify_one(),
        }
    }

    pub(super) fn liveliness(&self, robot: RobotId, alive: bool) {
        let mut overflow = self.shared.overflow();
        // Once anything overflowed, later changes go to the map too, so none overtakes an
        // older one still waiting there.
        if overflow.is_empty() {
            match self.liveliness.try_send((robot, alive)) {
                Ok(()) | Err(TrySendError::Closed(_)) => return,
                Err(TrySendError::Full((robot, alive))) => {
                    tracing::debug!("liveliness channel full; keeping the latest state per robot");
                    overflow.insert(robot, alive);
                }
            }
        } else {
            overflow.insert(robot, alive);
        }
        drop(overflow);
        self.shared.overflowed.notify_one();
    }
}

fn event_name(event: &MeshEvent) -> &'static str {
    match event {
        MeshEvent::Sample { .. } => "sample",
        MeshEvent::Liveliness { .. } => "liveliness change",
        MeshEvent::Query { .. } => "snapshot query",
        MeshEvent::Reply { .. } => "reply",
    }
}

/// The receiving half, owned by the endpoint.
pub(super) struct Inbox {
    liveliness: mpsc::Receiver<(RobotId, bool)>,
    shared: Arc<Shared>,
}

pub(super) fn channels() -> (Outbox, Inbox) {
    let (liveliness_tx, liveliness_rx) = mpsc::channel(LIVELINESS_CAPACITY);
    let shared = Arc::new(Shared {
        events: Mutex::new(FairQueue::default()),
        events_ready: Notify::new(),
        overflow: Mutex::new(BTreeMap::new()),
        overflowed: Notify::new(),
        drops: Drops {
            count: AtomicU64::new(0),
            last_warn_nanos: AtomicU64::new(NEVER_WARNED),
            epoch: Instant::now(),
        },
    });
    let outbox = Outbox {
        liveliness: liveliness_tx,
        shared: Arc::clone(&shared),
    };
    let inbox = Inbox {
        liveliness: liveliness_rx,
        shared,
    };
    (outbox, inbox)
}

fn liveliness_event((robot, alive): (RobotId, bool)) -> MeshEvent {
    MeshEvent::Liveliness { robot, alive }
}

impl Inbox {
    /// A liveliness change if one is waiting: the channel first (older), then the overflow.
    pub(super) fn try_liveliness(&mut self) -> Option<MeshEvent> {
        if let Ok(change) = self.liveliness.try_recv() {
            return Some(liveliness_event(change));
        }
        self.shared.overflow().pop_first().map(liveliness_event)
    }

    pub(super) fn try_recv(&mut self) -> Option<MeshEvent> {
        self.try_liveliness().or_else(|| self.shared.events().pop())
    }

    /// The next event. The Zenoh session holds the sending half until the endpoint closes,
    /// so this waits rather than ending.
    pub(super) async fn recv(&mut self) -> Option<MeshEvent> {
        loop {
            // A robot came or went; it goes before data, which may be about it.
            if let Some(event) = self.try_recv() {
                return Some(event);
            }
            tokio::select! {
                biased;
                Some(change) = self.liveliness.recv() => return Some(liveliness_event(change)),
                // Liveliness overflowed into the map, or an event was queued: loop.
                () = self.shared.overflowed.notified() => {}
                () = self.shared.events_ready.notified() => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn robot(name: &str) -> RobotId {
        RobotId::new(name).unwrap()
    }

    fn sample(n: u8) -> MeshEvent {
        MeshEvent::Sample {
            key: "swarm/s/b/grid".to_owned(),
            payload: vec![n],
        }
    }

    fn changes(inbox: &mut Inbox) -> Vec<(String, bool)> {
        changes_upto(inbox, usize::MAX)
    }

    fn changes_upto(inbox: &mut Inbox, n: usize) -> Vec<(String, bool)> {
        std::iter::from_fn(|| inbox.try_recv())
            .take(n)
            .map(|event| match event {
                MeshEvent::Liveliness { robot, alive } => (robot.to_string(), alive),
                other => panic!("expected liveliness, got {other:?}"),
            })
            .collect()
    }

    fn sample_from(source: &str, n: usize) -> MeshEvent {
        MeshEvent::Sample {
            key: format!("swarm/s/{source}/grid"),
            payload: n.to_le_bytes().to_vec(),
        }
    }

    fn key_of(event: &MeshEvent) -> String {
        match event {
            MeshEvent::Sample { key, .. } => key.clone(),
            other => panic!("expected a sample, got {other:?}"),
        }
    }

    #[test]
    fn a_full_event_queue_drops_and_counts_but_liveliness_still_passes() {
        let (outbox, mut inbox) = channels();
        // Sixteen sources fill the queue; three more events find no room.
        for n in 0..EVENT_CAPACITY + 3 {
            outbox.event(&format!("s{}", n % 16), sample_from("x", n));
        }
        outbox.liveliness(robot("c"), true);
        assert_eq!(outbox.shared.drops.count.load(Ordering::Relaxed), 3);
        assert!(matches!(
            inbox.try_recv(),
            Some(MeshEvent::Liveliness { alive: true, .. })
        ));
        let samples = std::iter::from_fn(|| inbox.try_recv()).count();
        assert_eq!(samples, EVENT_CAPACITY);
    }

    #[test]
    fn a_flooding_source_delays_only_itself() {
        let (outbox, mut inbox) = channels();
        for n in 0..10_000 {
            outbox.event("evil", sample_from("evil", n));
        }
        outbox.event("r1", sample_from("r1", 0));
        // The flood kept its own queue's worth; r1 is served next, not after it.
        let first: Vec<String> = std::iter::from_fn(|| inbox.try_recv())
            .take(2)
            .map(|e| key_of(&e))
            .collect();
        assert_eq!(first, ["swarm/s/evil/grid", "swarm/s/r1/grid"]);
        assert_eq!(
            outbox.shared.drops.count.load(Ordering::Relaxed),
            10_000 - SOURCE_CAPACITY as u64
        );
    }

    #[test]
    fn a_full_queue_makes_room_from_the_longest_one() {
        let (outbox, mut inbox) = channels();
        // Strangers under many names fill the queue to the brim.
        for n in 0..EVENT_CAPACITY {
            outbox.event(&format!("fake{}", n % 8), sample_from("fake", n));
        }
        // A robot that sends little still gets in, at a stranger's expense.
        for n in 0..3 {
            outbox.event("r1", sample_from("r1", n));
        }
        let events: Vec<String> = std::iter::from_fn(|| inbox.try_recv())
            .map(|e| key_of(&e))
            .collect();
        assert_eq!(events.len(), EVENT_CAPACITY);
        assert_eq!(events.iter().filter(|k| k.contains("/r1/")).count(), 3);
        // Sources beyond MAX_SOURCES share one queue rather than growing the map.
        for n in 0..MAX_SOURCES + 10 {
            outbox.event(&format!("n{n}"), sample_from("n", n));
        }
        assert!(outbox.shared.events().queues.len() <= MAX_SOURCES + 1);
    }

    #[test]
    fn queued_bytes_are_bounded() {
        let (outbox, mut inbox) = channels();
        let big = |n: usize| MeshEvent::Sample {
            key: "swarm/s/b/grid".to_owned(),
            payload: vec![u8::try_from(n % 256).unwrap(); 8 << 20],
        };
        for n in 0..16 {
            outbox.event(&format!("s{n}"), big(n));
        }
        assert!(outbox.shared.events().bytes <= QUEUED_BYTES_CAPACITY);
        let kept = std::iter::from_fn(|| inbox.try_recv()).count();
        assert_eq!(kept, QUEUED_BYTES_CAPACITY / (8 << 20));
    }

    #[test]
    fn liveliness_beyond_its_channel_is_coalesced_in_order() {
        let (outbox, mut inbox) = channels();
        for n in 0..LIVELINESS_CAPACITY {
            outbox.liveliness(robot(&format!("r{n:03}")), true);
        }
        outbox.liveliness(robot("x"), true);
        outbox.liveliness(robot("x"), false);
        outbox.liveliness(robot("y"), true);
        // Room in the channel again, but the overflow is not empty: `z` must queue behind it.
        assert_eq!(changes_upto(&mut inbox, 1), [("r000".to_owned(), true)]);
        outbox.liveliness(robot("z"), true);

        let got = changes(&mut inbox);
        let mut expected: Vec<(String, bool)> = (1..LIVELINESS_CAPACITY)
            .map(|n| (format!("r{n:03}"), true))
            .collect();
        expected.extend([
            ("x".to_owned(), false),
            ("y".to_owned(), true),
            ("z".to_owned(), true),
        ]);
        assert_eq!(got, expected);
    }

    #[tokio::test]
    async fn recv_puts_liveliness_first_and_wakes_on_overflow() {
        let (outbox, mut inbox) = channels();
        outbox.event("b", sample(1));
        outbox.liveliness(robot("b"), true);
        assert!(matches!(
            inbox.recv().await,
            Some(MeshEvent::Liveliness { .. })
        ));
        assert!(matches!(inbox.recv().await, Some(MeshEvent::Sample { .. })));

        // A change that lands only in the overflow map still wakes a waiting `recv`.
        let waiting = tokio::spawn(async move { inbox.recv().await.map(|e| format!("{e:?}")) });
        tokio::task::yield_now().await;
        outbox.shared.overflow().insert(robot("c"), false);
        outbox.shared.overflowed.notify_one();
        let got = tokio::time::timeout(Duration::from_secs(5), waiting)
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        assert!(
            got.contains("\"c\"") && got.contains("alive: false"),
            "{got}"
        );
    }
}
