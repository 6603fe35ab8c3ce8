//! A stranger on the swarm's Zenoh network, over loopback: a plain Zenoh session that holds
//! 1,000 liveliness tokens of robots that do not exist, publishes garbage, truncations, huge
//! length claims, another protocol version, forged senders and replays on the swarm's keys as
//! fast as it can, and floods the snapshot queryable. Agent r0 must refuse each kind (counted
//! by reason in its status), answer the stranger's queries only within its budget, and still
//! list, place and compose a real robot (r1) that arrives in the middle of all that.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use agent::mesh::zenoh::{ZenohMesh, ZenohSettings};
use agent::node::guard::{NODE_BURST, NODE_RATE, REQUESTER_BURST, REQUESTER_RATE};
use agent::node::peers::MAX_PEERS;
use agent::status::{StatusJson, XyTheta};
use engine::geometry::se2;
use protocol::{Body, KeyKind, Meta, PoseBody, RobotId, SwarmId, key};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};
use support::live::{self, LiveAgent};
use support::{assert_close, map_of_robot};
use tokio::sync::watch;
use zenoh::Wait;

const DEADLINE: Duration = Duration::from_secs(60);

fn robot(i: usize) -> RobotId {
    RobotId::new(&format!("r{i}")).unwrap()
}

fn start(i: usize, swarm: &SwarmId, mesh: ZenohMesh, stop: watch::Receiver<bool>) -> LiveAgent {
    let node = live::node(swarm, robot(i), 1000 + i as u64);
    live::start(node, map_of_robot(i), mesh, stop)
}

/// Waits until `done` holds for `agent`'s status, or fails with `what`.
async fn wait_for(agent: &LiveAgent, what: &str, done: impl Fn(&StatusJson) -> bool) -> StatusJson {
    let start = Instant::now();
    loop {
        let s = agent.status();
        if done(&s) {
            return s;
        }
        assert!(start.elapsed() < DEADLINE, "{what}: {s:#?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn vm_hwm_kib() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = text.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// What the stranger publishes: each kind of bad message the agent must refuse.
fn hostile_messages(swarm: &SwarmId) -> Vec<(String, Vec<u8>)> {
    let evil = RobotId::new("evil").unwrap();
    let pose = |sender: &RobotId, seq: u64| {
        let meta = Meta {
            sender: sender.clone(),
            map_epoch: 66,
            seq,
            stamp_nanos: 0,
        };
        let body = Body::Pose(PoseBody {
            map_from_robot: protocol::Pose2 {
                x: 1.0,
                y: 2.0,
                theta: 0.0,
            },
            covariance: [0.0; 9],
            stamp_nanos: 0,
            age_nanos: 0,
        });
        protocol::encode(&meta, &body).unwrap()
    };
    let valid = pose(&evil, 1);
    let on = |robot: &RobotId, kind| key(swarm, robot, kind);
    let mut messages = vec![
        // Garbage on every kind of key.
        (on(&evil, KeyKind::Grid), vec![0x5a; 300]),
        (on(&evil, KeyKind::Features), vec![0; 1]),
        (on(&evil, KeyKind::Links), b"SWRM".to_vec()),
        // Another major version.
        (on(&evil, KeyKind::Pose), {
            let mut v = valid.clone();
            v[4] = v[4].wrapping_add(1);
            v
        }),
        // r1's name in an envelope on evil's key, and evil's on r0's own key (ignored: ours).
        (on(&evil, KeyKind::Pose), pose(&robot(1), 1)),
        // The same valid message again and again: one is news, the rest replays.
        (on(&evil, KeyKind::Pose), valid.clone()),
    ];
    // Every cut of a valid message, and huge length claims (the raw-length field set to
    // its maximum at each position a length could sit).
    for cut in (0..valid.len()).step_by(7) {
        messages.push((on(&evil, KeyKind::Pose), valid[..cut].to_vec()));
    }
    for at in 8..valid.len().saturating_sub(4) {
        let mut v = valid.clone();
        v[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        messages.push((on(&evil, KeyKind::Pose), v));
    }
    messages
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stranger_on_the_network_is_refused_and_a_real_robot_still_merges() {
    let swarm = SwarmId::new(&format!("hostile{}", std::process::id())).unwrap();
    let listen = vec!["tcp/127.0.0.1:0".to_owned()];
    let settings = ZenohSettings {
        listen: listen.clone(),
        ..ZenohSettings::default()
    };
    let mesh0 = ZenohMesh::open(&settings, &swarm, &robot(0)).await.unwrap();
    let hub = mesh0
        .locators()
        .await
        .into_iter()
        .find(|l| l.starts_with("tcp/127.0.0.1:"))
        .expect("a loopback locator");
    let (stop_tx, stop_rx) = watch::channel(false);
    let r0 = start(0, &swarm, mesh0, stop_rx.clone());

    // The stranger: a plain Zenoh peer connected to r0.
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"peer\"").unwrap();
    config
        .insert_json5(
            "connect/endpoints",
            &serde_json::to_string(&[&hub]).unwrap(),
        )
        .unwrap();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    let stranger = zenoh::open(config).await.unwrap();

    // 1,000 robots that do not exist fill r0's peer table.
    let mut tokens = Vec::new();
    for i in 0..1000 {
        let alive = key(
            &swarm,
            &RobotId::new(&format!("fake{i}")).unwrap(),
            KeyKind::Alive,
        );
        tokens.push(stranger.liveliness().declare_token(alive).await.unwrap());
    }
    wait_for(&r0, "the tokens fill the table", |s| {
        s.peers.len() == MAX_PEERS
    })
    .await;
    let hwm_before = vm_hwm_kib();

    // Then a flood of bad messages and snapshot queries, on threads, while r1 arrives.
    let flooding = Arc::new(AtomicBool::new(true));
    let sent = Arc::new(AtomicU64::new(0));
    let messages = hostile_messages(&swarm);
    let publisher = {
        let (session, flooding, sent) = (stranger.clone(), flooding.clone(), sent.clone());
        std::thread::spawn(move || {
            while flooding.load(Ordering::Relaxed) {
                for (k, payload) in &messages {
                    // Dropped when congested, as a flood at line rate would be.
                    session.put(k, payload.clone()).wait().ok();
                    sent.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
    };
    let replies = Arc::new(AtomicU64::new(0));
    let queries = Arc::new(AtomicU64::new(0));
    let snapshot_key = key(&swarm, &robot(0), KeyKind::Snapshot);
    let querier = {
        let (session, flooding) = (stranger.clone(), flooding.clone());
        let (replies, queries) = (replies.clone(), queries.clone());
        std::thread::spawn(move || {
            let mut n = 0u64;
            while flooding.load(Ordering::Relaxed) {
                // Unnamed, under one name, and under a new made-up name each time. (Under a real
                // robot's name it would spend that robot's budget: only TLS and access control
                // tell a robot from a stranger using its name; see docs/reliability.md.)
                let selector = match n % 3 {
                    0 => snapshot_key.clone(),
                    1 => format!("{snapshot_key}?from=evil"),
                    _ => format!("{snapshot_key}?from=fake{n}"),
                };
                n += 1;
                let replies = replies.clone();
                let asked = session
                    .get(selector)
                    .timeout(Duration::from_secs(2))
                    .callback(move |reply| {
                        if reply.result().is_ok() {
                            replies.fetch_add(1, Ordering::Relaxed);
                        }
                    })
                    .wait();
                if asked.is_ok() {
                    queries.fetch_add(1, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    let flood_start = Instant::now();
    tokio::time::sleep(Duration::from_secs(1)).await;

    // r1 arrives while the table is full of tokens and the flood goes on.
    let mesh1 = ZenohMesh::open(
        &ZenohSettings {
            listen,
            connect: vec![hub],
            ..ZenohSettings::default()
        },
        &swarm,
        &robot(1),
    )
    .await
    .unwrap();
    let r1 = start(1, &swarm, mesh1, stop_rx);
    let placed = |s: &StatusJson| s.peers.iter().any(|p| p.id == "r1" && p.merged);
    let during = wait_for(&r0, "r0 places r1 during the flood", placed).await;
    // r1's map grows: r0 must follow it and compose again while still flooded.
    let revision_of_r1 = |s: &StatusJson| {
        s.peers
            .iter()
            .find(|p| p.id == "r1")
            .and_then(|p| p.grid_revision)
    };
    let mut grown = map_of_robot(1);
    let (w, h) = (grown.geometry().width(), grown.geometry().height());
    let unknown: Vec<(u32, u32)> = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .filter(|&(x, y)| grown.get(x, y) == Some(engine::grid::UNKNOWN))
        .take(400)
        .collect();
    assert_eq!(unknown.len(), 400);
    for (x, y) in unknown {
        grown.set(x, y, engine::grid::FREE);
    }
    r1.source.set_grid(grown);
    let followed = wait_for(&r0, "r0 follows r1's map during the flood", |s| {
        revision_of_r1(s) > revision_of_r1(&during)
            && s.merge.compositions > during.merge.compositions
    })
    .await;
    flooding.store(false, Ordering::Relaxed);
    let flood_s = flood_start.elapsed().as_secs_f64();
    publisher.join().unwrap();
    querier.join().unwrap();
    let after = r0.status();
    assert!(after.merge.compositions >= followed.merge.compositions);

    let peer = after.peers.iter().find(|p| p.id == "r1").unwrap();
    assert!(peer.alive && peer.merged);
    let XyTheta { x, y, theta } = peer.transform.unwrap();
    assert_close(0, 1, &se2(x, y, theta));
    assert!(after.peers.len() <= MAX_PEERS);

    let refused = after.merge.refused;
    assert!(refused.undecodable > 0, "{refused:?}");
    assert!(refused.version > 0, "{refused:?}");
    assert!(refused.forged > 0, "{refused:?}");
    assert!(refused.replayed > 0, "{refused:?}");
    assert!(refused.query_limited > 0, "{refused:?}");
    assert_eq!(
        refused.crowded, 0,
        "only tokens filled the table: {refused:?}"
    );

    // Answers: at most the node's budget over the flood (r1 asks too, and is answered).
    let answered = replies.load(Ordering::Relaxed);
    let asked = queries.load(Ordering::Relaxed);
    // The strangers' pool, and the budget of `evil`, a name that sent valid messages (which
    // is all a robot is, without authentication).
    let t = flood_s + 3.0;
    let budget = NODE_BURST + NODE_RATE * t + REQUESTER_BURST + REQUESTER_RATE * t;
    assert!(
        (answered as f64) <= budget,
        "{answered} of {asked} queries answered in {flood_s:.1} s"
    );
    assert!(
        asked > 10 * answered,
        "the flood was a flood: {asked} queries"
    );
    // r1 placed r0 too: its own query was answered or its stream followed.
    wait_for(&r1, "r1 places r0", |s| {
        s.peers.iter().any(|p| p.id == "r0" && p.merged)
    })
    .await;

    let hwm_after = vm_hwm_kib();
    eprintln!(
        "stranger: {} messages, {asked} queries ({answered} answered) in {flood_s:.1} s; \
         r0 refused {refused:?}; peak RSS of the test process {hwm_before:?} -> {hwm_after:?} KiB",
        sent.load(Ordering::Relaxed)
    );
    if let (Some(before), Some(after)) = (hwm_before, hwm_after) {
        // Bounded: the flood adds buffers, not a copy of every message.
        assert!(after < before + 512 * 1024, "{before} -> {after} KiB");
    }

    drop(tokens);
    stranger.close().await.unwrap();
    stop_tx.send(true).unwrap();
    for agent in [r0, r1] {
        agent.stopped().await;
    }
}
