//! The Zenoh mesh over real peer sessions on loopback, with multicast scouting off.
//!
//! Each test builds its own swarm (named after the process and the test, so parallel tests and
//! parallel runs never cross): A listens on `tcp/127.0.0.1:0`, and B and C connect to the port
//! A reports through `locators`. B and C listen on loopback too, so that the peers they learn
//! of by gossip can reach them directly without any non-loopback interface. Every wait has a
//! timeout, so a failure fails instead of hanging.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use agent::mesh::zenoh::{ZenohMesh, ZenohSettings};
use agent::mesh::{Mesh, MeshError, MeshEvent};
use protocol::{KeyKind, RobotId, SwarmId, key, swarm_wildcard};
use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;
use tokio::time::{Instant, timeout};

/// Longest wait for something that should happen.
const WAIT: Duration = Duration::from_secs(10);

/// How long we listen for something that should not happen.
const QUIET: Duration = Duration::from_millis(500);

const LOOPBACK_ANY_PORT: &str = "tcp/127.0.0.1:0";

fn swarm(test: &str) -> SwarmId {
    SwarmId::new(&format!("t{}-{test}", std::process::id())).unwrap()
}

fn robot(name: &str) -> RobotId {
    RobotId::new(name).unwrap()
}

fn settings(connect: &[String]) -> ZenohSettings {
    ZenohSettings {
        listen: vec![LOOPBACK_ANY_PORT.to_owned()],
        connect: connect.to_vec(),
        multicast: false,
        config_file: None,
        tls: None,
    }
}

async fn open(settings: &ZenohSettings, swarm: &SwarmId, name: &str) -> ZenohMesh {
    timeout(WAIT, ZenohMesh::open(settings, swarm, &robot(name)))
        .await
        .unwrap_or_else(|_| panic!("opening {name} timed out"))
        .unwrap_or_else(|e| panic!("opening {name}: {e}"))
}

/// The one TCP locator `mesh` listens on, checked to be loopback with a real port.
async fn tcp_locator(mesh: &ZenohMesh) -> String {
    let locators = timeout(WAIT, mesh.locators()).await.unwrap();
    let [locator] = locators.as_slice() else {
        panic!("expected one locator, got {locators:?}");
    };
    let port: u16 = locator
        .strip_prefix("tcp/127.0.0.1:")
        .unwrap_or_else(|| panic!("not a loopback TCP locator: {locator}"))
        .parse()
        .unwrap();
    assert_ne!(port, 0, "zenoh reported port 0");
    locator.clone()
}

/// Waits until `mesh` has seen each of `robots` with liveliness `alive`; other events are
/// skipped, except that queries are answered with nothing (dropped).
async fn wait_liveliness(mesh: &mut ZenohMesh, who: &str, robots: &[&str], alive: bool) {
    let mut missing: BTreeSet<RobotId> = robots.iter().map(|r| robot(r)).collect();
    let deadline = Instant::now() + WAIT;
    while !missing.is_empty() {
        let event = tokio::time::timeout_at(deadline, mesh.recv())
            .await
            .unwrap_or_else(|_| panic!("{who} still waits for {missing:?} alive={alive}"))
            .expect("mesh closed");
        if let MeshEvent::Liveliness { robot, alive: now } = event {
            if now == alive {
                missing.remove(&robot);
            }
        }
    }
}

/// A listens; B and C connect to A; all three see the two others alive.
async fn trio(swarm: &SwarmId) -> (ZenohMesh, ZenohMesh, ZenohMesh) {
    let mut a = open(&settings(&[]), swarm, "a").await;
    let a_at = tcp_locator(&a).await;
    let to_a = settings(&[a_at]);
    let (mut b, mut c) = tokio::join!(open(&to_a, swarm, "b"), open(&to_a, swarm, "c"));
    wait_liveliness(&mut a, "a", &["b", "c"], true).await;
    wait_liveliness(&mut b, "b", &["a", "c"], true).await;
    wait_liveliness(&mut c, "c", &["a", "b"], true).await;
    (a, b, c)
}

async fn close_all(meshes: Vec<ZenohMesh>) {
    for mesh in meshes {
        timeout(WAIT, mesh.close()).await.unwrap().unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_peers_see_each_others_liveliness() {
    let swarm = swarm("liveliness");
    let (a, b, c) = trio(&swarm).await;
    close_all(vec![a, b, c]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_put_reaches_the_others_but_not_its_sender() {
    let swarm = swarm("put");
    let (mut a, b, mut c) = trio(&swarm).await;
    let grid_key = key(&swarm, &robot("b"), KeyKind::Grid);
    let payload: Vec<u8> = (0..=255).chain([0, 7, 255]).collect();
    b.put(&grid_key, payload.clone()).unwrap();

    for (who, mesh) in [("a", &mut a), ("c", &mut c)] {
        let deadline = Instant::now() + WAIT;
        loop {
            let event = tokio::time::timeout_at(deadline, mesh.recv())
                .await
                .unwrap_or_else(|_| panic!("{who} never got b's sample"))
                .unwrap();
            if let MeshEvent::Sample { key, payload: got } = event {
                assert_eq!(key, grid_key, "{who}");
                assert_eq!(got, payload, "{who}");
                break;
            }
        }
    }

    // B hears nothing of its own: whatever it receives meanwhile is not a sample.
    let mut b = b;
    let quiet_until = Instant::now() + QUIET;
    while let Ok(event) = tokio::time::timeout_at(quiet_until, b.recv()).await {
        assert!(
            !matches!(event, Some(MeshEvent::Sample { .. })),
            "b received {event:?}"
        );
    }
    close_all(vec![a, b, c]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_snapshot_request_is_answered_by_each_peer() {
    let swarm = swarm("snapshot");
    let (mut a, mut b, mut c) = trio(&swarm).await;
    a.request(&swarm_wildcard(&swarm, KeyKind::Snapshot))
        .unwrap();

    for (name, mesh) in [("b", &mut b), ("c", &mut c)] {
        let deadline = Instant::now() + WAIT;
        loop {
            let event = tokio::time::timeout_at(deadline, mesh.recv())
                .await
                .unwrap_or_else(|_| panic!("{name} was never asked"))
                .unwrap();
            if let MeshEvent::Query {
                key: asked,
                requester,
                reply,
            } = event
            {
                assert_eq!(requester.as_deref(), Some("a"), "the query names who asks");
                assert_eq!(asked, key(&swarm, &robot(name), KeyKind::Snapshot));
                reply.send(format!("snapshot of {name}").into_bytes());
                break;
            }
        }
    }

    let mut replies = BTreeMap::new();
    let deadline = Instant::now() + WAIT;
    while replies.len() < 2 {
        let event = tokio::time::timeout_at(deadline, a.recv())
            .await
            .unwrap_or_else(|_| panic!("a got only {replies:?}"))
            .unwrap();
        match event {
            MeshEvent::Reply { key, payload } => {
                assert!(replies.insert(key, payload).is_none(), "a reply came twice");
            }
            MeshEvent::Query { .. } => panic!("a was asked its own request"),
            _ => {}
        }
    }
    let expected: BTreeMap<String, Vec<u8>> = ["b", "c"]
        .into_iter()
        .map(|name| {
            (
                key(&swarm, &robot(name), KeyKind::Snapshot),
                format!("snapshot of {name}").into_bytes(),
            )
        })
        .collect();
    assert_eq!(replies, expected);
    close_all(vec![a, b, c]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_agent_with_a_live_robot_id_is_refused() {
    let swarm = swarm("duplicate");
    let (a, b, c) = trio(&swarm).await;
    let a_at = tcp_locator(&a).await;
    let second = timeout(
        WAIT,
        ZenohMesh::open(&settings(&[a_at]), &swarm, &robot("b")),
    )
    .await
    .unwrap();
    match second {
        Err(MeshError::DuplicateId(id)) => assert_eq!(id, "b"),
        Err(other) => panic!("expected DuplicateId, got {other}"),
        Ok(mesh) => panic!("a second `b` was let in: {mesh:?}"),
    }
    close_all(vec![a, b, c]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closing_a_peer_is_seen_as_its_liveliness_going_away() {
    let swarm = swarm("close");
    let (mut a, mut b, c) = trio(&swarm).await;
    timeout(WAIT, c.close()).await.unwrap().unwrap();
    wait_liveliness(&mut a, "a", &["c"], false).await;
    wait_liveliness(&mut b, "b", &["c"], false).await;
    close_all(vec![a, b]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_settings_and_keys_are_typed_errors() {
    let swarm = swarm("errors");
    let missing = std::env::temp_dir().join(format!("no-such-zenoh-{}.json5", std::process::id()));
    let with_file = ZenohSettings {
        config_file: Some(missing.clone()),
        ..settings(&[])
    };
    match ZenohMesh::open(&with_file, &swarm, &robot("a")).await {
        Err(MeshError::Config(text)) => {
            assert!(text.contains(&missing.display().to_string()), "{text}");
        }
        other => panic!("expected a config error, got {other:?}"),
    }

    let bad_endpoint = ZenohSettings {
        listen: vec!["not an endpoint".to_owned()],
        ..settings(&[])
    };
    assert!(matches!(
        ZenohMesh::open(&bad_endpoint, &swarm, &robot("a")).await,
        Err(MeshError::Config(_))
    ));

    let a = open(&settings(&[]), &swarm, "a").await;
    assert!(matches!(
        a.put("swarm//a/grid", vec![1]),
        Err(MeshError::Key { .. })
    ));
    assert!(matches!(
        a.request("swarm//*/snapshot"),
        Err(MeshError::Key { .. })
    ));
    close_all(vec![a]).await;
}
