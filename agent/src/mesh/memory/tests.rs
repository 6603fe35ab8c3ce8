use super::*;
use crate::clock::ManualClock;

fn ids() -> (SwarmId, RobotId, RobotId, RobotId) {
    (
        SwarmId::new("s").unwrap(),
        RobotId::new("a").unwrap(),
        RobotId::new("b").unwrap(),
        RobotId::new("c").unwrap(),
    )
}

fn drain(endpoint: &mut MemoryEndpoint) -> Vec<MeshEvent> {
    std::iter::from_fn(|| endpoint.try_recv()).collect()
}

fn alive_of(events: &[MeshEvent]) -> Vec<(String, bool)> {
    events
        .iter()
        .filter_map(|e| match e {
            MeshEvent::Liveliness { robot, alive } => Some((robot.to_string(), *alive)),
            _ => None,
        })
        .collect()
}

#[test]
fn latency_holds_samples_until_due_and_own_samples_stay_home() {
    let clock = ManualClock::new(0);
    let faults = Faults {
        latency: Duration::from_millis(100),
        ..Faults::default()
    };
    let hub = MemoryMesh::new(clock.clone(), faults, 1);
    let (s, a, b, _) = ids();
    let mut ea = hub.join(&s, &a).unwrap();
    let mut eb = hub.join(&s, &b).unwrap();
    ea.put("swarm/s/a/grid", vec![1, 2, 3]).unwrap();
    assert!(eb.try_recv().is_none(), "nothing is due before the latency");
    clock.advance(Duration::from_millis(100));
    let events = drain(&mut eb);
    assert_eq!(alive_of(&events), vec![("a".to_owned(), true)]);
    assert!(events.iter().any(
        |e| matches!(e, MeshEvent::Sample { key, payload } if key == "swarm/s/a/grid" && payload == &[1, 2, 3])
    ));
    let own = drain(&mut ea);
    assert!(own.iter().all(|e| !matches!(e, MeshEvent::Sample { .. })));
    assert_eq!(hub.bytes_sent_by(&a), 3);
}

#[test]
fn duplicate_ids_are_refused() {
    let hub = MemoryMesh::new(ManualClock::new(0), Faults::default(), 1);
    let (s, a, _, _) = ids();
    let _first = hub.join(&s, &a).unwrap();
    assert!(matches!(hub.join(&s, &a), Err(MeshError::DuplicateId(_))));
    // Another swarm may use the same name.
    assert!(hub.join(&SwarmId::new("t").unwrap(), &a).is_ok());
}

#[test]
fn partitions_cut_samples_and_liveliness_and_heal() {
    let clock = ManualClock::new(0);
    let hub = MemoryMesh::new(clock.clone(), Faults::default(), 1);
    let (s, a, b, c) = ids();
    let mut ea = hub.join(&s, &a).unwrap();
    let mut eb = hub.join(&s, &b).unwrap();
    let mut ec = hub.join(&s, &c).unwrap();
    clock.advance(Duration::from_millis(5));
    drain(&mut ea);
    drain(&mut eb);
    drain(&mut ec);
    hub.partition(&[&[a.clone(), b.clone()]]);
    ea.put("swarm/s/a/pose", vec![9]).unwrap();
    clock.advance(Duration::from_millis(5));
    assert_eq!(
        alive_of(&drain(&mut ec)),
        vec![("a".into(), false), ("b".into(), false)]
    );
    let at_b = drain(&mut eb);
    assert_eq!(alive_of(&at_b), vec![("c".into(), false)]);
    assert!(at_b.iter().any(|e| matches!(e, MeshEvent::Sample { .. })));
    hub.heal();
    clock.advance(Duration::from_millis(5));
    assert_eq!(
        alive_of(&drain(&mut ec)),
        vec![("a".into(), true), ("b".into(), true)]
    );
    assert_eq!(hub.stats().partitioned, 1);
}

#[test]
fn queries_reach_matching_peers_and_replies_come_back() {
    let clock = ManualClock::new(0);
    let hub = MemoryMesh::new(clock.clone(), Faults::default(), 1);
    let (s, a, b, c) = ids();
    let mut ea = hub.join(&s, &a).unwrap();
    let mut eb = hub.join(&s, &b).unwrap();
    let mut ec = hub.join(&s, &c).unwrap();
    ea.request("swarm/s/*/snapshot").unwrap();
    clock.advance(Duration::from_millis(5));
    for (endpoint, answer) in [(&mut eb, 2u8), (&mut ec, 3u8)] {
        for event in drain(endpoint) {
            if let MeshEvent::Query { key, reply, .. } = event {
                assert!(key.ends_with("/snapshot"));
                reply.send(vec![answer]);
            }
        }
    }
    clock.advance(Duration::from_millis(5));
    let mut replies: Vec<(String, Vec<u8>)> = drain(&mut ea)
        .into_iter()
        .filter_map(|e| match e {
            MeshEvent::Reply { key, payload } => Some((key, payload)),
            _ => None,
        })
        .collect();
    replies.sort();
    assert_eq!(
        replies,
        vec![
            ("swarm/s/b/snapshot".into(), vec![2]),
            ("swarm/s/c/snapshot".into(), vec![3])
        ]
    );
}

#[test]
fn seeded_loss_and_duplication_are_counted() {
    let clock = ManualClock::new(0);
    let faults = Faults {
        drop_probability: 0.3,
        duplicate_probability: 0.2,
        ..Faults::default()
    };
    let hub = MemoryMesh::new(clock.clone(), faults, 7);
    let (s, a, b, _) = ids();
    let ea = hub.join(&s, &a).unwrap();
    let mut eb = hub.join(&s, &b).unwrap();
    for k in 0..1000u32 {
        ea.put("swarm/s/a/pose", k.to_le_bytes().to_vec()).unwrap();
    }
    clock.advance(Duration::from_millis(5));
    let samples = drain(&mut eb)
        .iter()
        .filter(|e| matches!(e, MeshEvent::Sample { .. }))
        .count() as u64;
    let stats = hub.stats();
    assert_eq!(samples, stats.delivered);
    assert_eq!(stats.delivered, 1000 - stats.dropped + stats.duplicated);
    assert!((250..350).contains(&stats.dropped), "{stats:?}");
    assert!(stats.duplicated > 80, "{stats:?}");
}

#[test]
fn leaving_announces_departure() {
    let clock = ManualClock::new(0);
    let hub = MemoryMesh::new(clock.clone(), Faults::default(), 1);
    let (s, a, b, _) = ids();
    let mut ea = hub.join(&s, &a).unwrap();
    let eb = hub.join(&s, &b).unwrap();
    drop(eb);
    clock.advance(Duration::from_millis(5));
    assert_eq!(
        alive_of(&drain(&mut ea)),
        vec![("b".into(), true), ("b".into(), false)]
    );
    // The name is free again.
    assert!(hub.join(&s, &b).is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recv_waits_for_real_latency() {
    let clock = crate::clock::SystemClock::shared();
    let faults = Faults {
        latency: Duration::from_millis(30),
        ..Faults::default()
    };
    let hub = MemoryMesh::new(clock, faults, 1);
    let (s, a, b, _) = ids();
    let ea = hub.join(&s, &a).unwrap();
    let mut eb = hub.join(&s, &b).unwrap();
    let start = std::time::Instant::now();
    ea.put("swarm/s/a/grid", vec![5]).unwrap();
    let mut got = None;
    while got.is_none() {
        let event = tokio::time::timeout(Duration::from_secs(5), eb.recv())
            .await
            .unwrap()
            .unwrap();
        if let MeshEvent::Sample { payload, .. } = event {
            got = Some(payload);
        }
    }
    assert_eq!(got, Some(vec![5]));
    assert!(start.elapsed() >= Duration::from_millis(29));
}
