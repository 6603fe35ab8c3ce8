//! The bounded channels between Zenoh's callbacks and [`super::ZenohMesh`]'s `recv`: samples,
//! queries and replies on one channel (dropped and counted when full), liveliness on its own
//! (coalesced per robot when full, never lost).

use super::{EVENT_CAPACITY, LIVELINESS_CAPACITY};
use crate::mesh::MeshEvent;
use protocol::RobotId;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;
use tokio::sync::Notify;
use tokio::sync::mpsc::{self, error::TrySendError};

/// Least time between two warnings about dropped events.
const DROP_WARN_INTERVAL_NANOS: u64 = 1_000_000_000;

/// `Drops::last_warn_nanos` before the first warning.
const NEVER_WARNED: u64 = u64::MAX;

/// State shared by the sending and the receiving half.
pub(super) struct Shared {
    /// Liveliness changes that did not fit in their channel: each robot's latest state.
    overflow: Mutex<BTreeMap<RobotId, bool>>,
    /// Wakes `recv` when `overflow` gains an entry.
    overflowed: Notify,
    drops: Drops,
}

impl Shared {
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
    events: mpsc::Sender<MeshEvent>,
    liveliness: mpsc::Sender<(RobotId, bool)>,
    shared: Arc<Shared>,
}

impl Outbox {
    /// Events lost so far because the event channel was full.
    pub(super) fn dropped(&self) -> u64 {
        self.shared.drops.count.load(Ordering::Relaxed)
    }

    pub(super) fn event(&self, event: MeshEvent) {
        match self.events.try_send(event) {
            Ok(()) => {}
            Err(TrySendError::Full(event)) => self.shared.drops.record(event_name(&event)),
            // The endpoint is gone; nobody is listening.
            Err(TrySendError::Closed(_)) => {}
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
    events: mpsc::Receiver<MeshEvent>,
    liveliness: mpsc::Receiver<(RobotId, bool)>,
    shared: Arc<Shared>,
}

pub(super) fn channels() -> (Outbox, Inbox) {
    let (events_tx, events_rx) = mpsc::channel(EVENT_CAPACITY);
    let (liveliness_tx, liveliness_rx) = mpsc::channel(LIVELINESS_CAPACITY);
    let shared = Arc::new(Shared {
        overflow: Mutex::new(BTreeMap::new()),
        overflowed: Notify::new(),
        drops: Drops {
            count: AtomicU64::new(0),
            last_warn_nanos: AtomicU64::new(NEVER_WARNED),
            epoch: Instant::now(),
        },
    });
    let outbox = Outbox {
        events: events_tx,
        liveliness: liveliness_tx,
        shared: Arc::clone(&shared),
    };
    let inbox = Inbox {
        events: events_rx,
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
        self.try_liveliness()
            .or_else(|| self.events.try_recv().ok())
    }

    pub(super) async fn recv(&mut self) -> Option<MeshEvent> {
        loop {
            if let Some(event) = self.try_liveliness() {
                return Some(event);
            }
            tokio::select! {
                biased;
                // A robot came or went; it goes before data, which may be about it.
                Some(change) = self.liveliness.recv() => return Some(liveliness_event(change)),
                // Liveliness overflowed into the map: loop to hand it out.
                () = self.shared.overflowed.notified() => {}
                // Samples, queries and replies; `None` once every sender is gone.
                event = self.events.recv() => return event,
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

    #[test]
    fn a_full_event_channel_drops_and_counts_but_liveliness_still_passes() {
        let (outbox, mut inbox) = channels();
        for n in 0..EVENT_CAPACITY + 3 {
            outbox.event(sample(u8::try_from(n % 256).unwrap()));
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
        outbox.event(sample(1));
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
