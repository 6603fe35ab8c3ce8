#![allow(clippy::unwrap_used, clippy::expect_used)]

use super::meta::xyt;
use super::*;
use crate::clock::ManualClock;
use crate::mesh::MeshEvent;
use crate::node::merger::Placed;
use crate::node::persist::PairState;
use crate::node::persist::{RestoreError, SEQ_RESUME_MARGIN, same_map};
use crate::node::{NodeConfig, Outgoing, Timing};
use engine::features::{FeatureSet, Keypoint};
use engine::geometry::{Se2, se2};
use engine::grid::{FREE, GridGeometry, OCCUPIED, OccupancyGrid, UNKNOWN};
use engine::merge::MergeOptions;
use proptest::prelude::*;
use protocol::{RobotId, SwarmId};
use std::time::Duration;

/// A room of `w` x `h` cells: walls around, free inside, unknown beyond column `known_cols`.
fn room(w: u32, h: u32, known_cols: u32) -> OccupancyGrid {
    let geometry = GridGeometry::new(w, h, 0.05, se2(-1.0, -2.0, 0.0)).unwrap();
    let mut g = OccupancyGrid::filled(geometry, UNKNOWN);
    for r in 0..h {
        for c in 0..known_cols.min(w) {
            let wall = c == 0 || r == 0 || r == h - 1 || c == w - 1;
            g.set(c, r, if wall { OCCUPIED } else { FREE });
        }
    }
    g
}

fn node(robot: &str, epoch: u64) -> Node {
    Node::new(NodeConfig {
        swarm: SwarmId::new("test").unwrap(),
        robot: RobotId::new(robot).unwrap(),
        epoch,
        timing: Timing::default(),
        keyframe_interval: 50,
        merge: MergeOptions::default(),
    })
}

fn now(clock: &ManualClock) -> Now {
    Now::of(clock)
}

/// What `from` publishes now, delivered to `to`.
fn deliver(out: &[Outgoing], to: &mut Node, at: Now) {
    for o in out {
        if let Outgoing::Put { key, payload } = o {
            let event = MeshEvent::Sample {
                key: key.clone(),
                payload: payload.clone(),
            };
            to.handle(event, at);
        }
    }
}

/// The grid stream's sequence numbers in `out`.
fn grid_seqs(out: &[Outgoing]) -> Vec<u64> {
    out.iter()
        .filter_map(|o| match o {
            Outgoing::Put { key, payload } if key.ends_with("/grid") => {
                Some(protocol::decode(payload).unwrap().header.meta.seq)
            }
            _ => None,
        })
        .collect()
}

fn features() -> FeatureSet {
    FeatureSet {
        keypoints: vec![Keypoint {
            x_cells: 3.5,
            y_cells: 7.25,
            angle_deg: 90.0,
            size_cells: 31.0,
            response: 0.01,
            octave: 1,
        }],
        descriptors: vec![[7u8; 32]],
    }
}

/// r0's state after hearing r1's map: its own map, r1's map with features, a placement of
/// r1's map and a record of the pair.
fn sample_state() -> (NodeState, MapKey) {
    let clock = ManualClock::new(0);
    let mut r1 = node("r1", 11);
    r1.set_local_grid(room(90, 70, 90));
    let mut r0 = node("r0", 10);
    r0.set_local_grid(room(100, 80, 100));
    assert_eq!(grid_seqs(&r0.poll(now(&clock))), vec![1]);
    deliver(&r1.poll(now(&clock)), &mut r0, now(&clock));
    let peer = MapKey {
        robot: RobotId::new("r1").unwrap(),
        epoch: 11,
    };
    let mut state = r0.export_state();
    assert_eq!(state.maps.len(), 1, "r0 holds r1's map");
    state.maps[0].features = Some((state.maps[0].revision, Arc::new(features())));
    state.placed.push((
        peer.clone(),
        Placed {
            my_from_map: se2(1.5, -0.25, 0.3),
            warp: None,
            bend: (0.0, 0.0),
            last_bend: None,
            bend_waits: false,
            confidence: 0.8,
            sigma: Some(nalgebra::Vector3::new(0.01, 0.02, 0.003)),
            acceptance: 0.9,
            agreeing_cells: 321,
            revision: state.maps[0].revision,
        },
    ));
    state.pairs.push(PairState {
        a: state.own.as_ref().unwrap().key.clone(),
        b: peer.clone(),
        a_map_from_b_map: se2(1.5, -0.25, 0.3),
        rivals: vec![se2(4.0, 0.0, 0.3), se2(1.5, 3.0, 3.4)],
        rivals_known: Some((7000, 6000)),
        known: (7000, 6300),
        first_known: (5000, 4000),
        first_agree: 250,
        proven: true,
        confidence: 0.8,
    });
    (state, peer)
}

#[test]
fn a_state_round_trips() {
    let (state, peer) = sample_state();
    let bytes = encode(&state).unwrap();
    let back = decode(&bytes).unwrap();
    assert_eq!((back.robot.as_str(), back.swarm.as_str()), ("r0", "test"));
    assert_eq!((back.epoch, back.own_revision), (10, state.own_revision));
    assert_eq!(back.seq, state.seq);
    assert_eq!(back.seq[0], (protocol::KeyKind::Grid, 1));
    let (own, own_back) = (state.own.as_ref().unwrap(), back.own.as_ref().unwrap());
    assert_eq!(own_back.key, own.key);
    assert_eq!(own_back.grid.cells(), own.grid.cells());
    assert_eq!(own_back.grid.geometry(), own.grid.geometry());
    let (map, map_back) = (&state.maps[0], &back.maps[0]);
    assert_eq!(map_back.key, peer);
    assert!(map_back.current);
    assert_eq!((map_back.revision, map_back.seq), (map.revision, map.seq));
    assert_eq!(map_back.grid.cells(), map.grid.cells());
    assert_eq!(
        map_back.features.as_ref().map(|(r, f)| (*r, (**f).clone())),
        Some((map.revision, features()))
    );
    // Transforms go through (x, y, theta): equal to rounding.
    let close = |a: &Se2, b: &Se2| {
        let (d, e) = (xyt(a), xyt(b));
        d.iter().zip(&e).all(|(x, y)| (x - y).abs() < 1e-12)
    };
    let ((k, p), (k_back, p_back)) = (&state.placed[0], &back.placed[0]);
    assert_eq!(k_back, k);
    assert!(close(&p_back.my_from_map, &p.my_from_map));
    assert_eq!(
        Placed {
            my_from_map: p.my_from_map,
            ..p_back.clone()
        },
        *p
    );
    let (q, q_back) = (&state.pairs[0], &back.pairs[0]);
    assert!(close(&q_back.a_map_from_b_map, &q.a_map_from_b_map));
    assert!(
        q_back
            .rivals
            .iter()
            .zip(&q.rivals)
            .all(|(a, b)| close(a, b))
    );
    assert_eq!(
        PairState {
            a_map_from_b_map: q.a_map_from_b_map,
            rivals: q.rivals.clone(),
            ..q_back.clone()
        },
        *q
    );
}

#[test]
fn every_truncation_is_refused() {
    let (state, _) = sample_state();
    let bytes = encode(&state).unwrap();
    for len in 0..bytes.len() {
        assert!(
            decode(&bytes[..len]).is_err(),
            "cut at {len} of {}",
            bytes.len()
        );
    }
    // And a byte more.
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(matches!(decode(&longer), Err(StateError::Length { .. })));
}

/// Rewrites the trailing checksum after a deliberate change, so the check under test is the
/// one that speaks.
fn reseal(bytes: &mut [u8]) {
    let end = bytes.len() - 4;
    let crc = protocol::codec::crc32(&bytes[..end]);
    bytes[end..].copy_from_slice(&crc.to_le_bytes());
}

#[test]
fn absurd_lengths_are_refused_before_anything_is_allocated() {
    let (state, _) = sample_state();
    let bytes = encode(&state).unwrap();
    // The file claims an exabyte.
    let mut huge = bytes.clone();
    huge[8..16].copy_from_slice(&u64::MAX.to_le_bytes());
    assert!(matches!(decode(&huge), Err(StateError::TooLarge { .. })));
    // The meta record claims 4 GiB, checksum intact: cut short, not allocated.
    let mut record = bytes.clone();
    record[HEADER_BYTES + 1..HEADER_BYTES + 5].copy_from_slice(&u32::MAX.to_le_bytes());
    reseal(&mut record);
    assert!(matches!(decode(&record), Err(StateError::Truncated { .. })));
    // 65,535 records.
    let mut count = bytes.clone();
    count[6..8].copy_from_slice(&u16::MAX.to_le_bytes());
    reseal(&mut count);
    assert!(matches!(decode(&count), Err(StateError::Record { .. })));
    // A file larger than the limit is refused from its size, unread (sparse: no disk used).
    let dir = tempfile::tempdir().unwrap();
    let file = std::fs::File::create(dir.path().join(STATE_FILE)).unwrap();
    file.set_len(MAX_STATE_BYTES + 1).unwrap();
    assert!(matches!(load(dir.path()), Err(StateError::TooLarge { .. })));
    // Another format version, or not a state file.
    let mut version = bytes.clone();
    version[4] = 9;
    assert!(matches!(
        decode(&version),
        Err(StateError::Version { found: 9, .. })
    ));
    assert!(matches!(
        decode(b"P5\n10 10\n255\n"),
        Err(StateError::BadMagic { .. })
    ));
}

#[test]
fn values_that_make_no_sense_are_refused_even_with_a_good_checksum() {
    let (mut state, _) = sample_state();
    state.placed[0].1.confidence = 7.0;
    let bytes = encode(&state).unwrap();
    let err = decode(&bytes).unwrap_err();
    assert!(err.to_string().contains("not in [0, 1]"), "{err}");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// A file with bits flipped anywhere is refused: the checksum (or a check before it).
    #[test]
    fn flipped_bits_are_refused(flips in prop::collection::vec((any::<prop::sample::Index>(), 0u8..8), 1..8)) {
        let (state, _) = sample_state();
        let mut bytes = encode(&state).unwrap();
        let original = bytes.clone();
        for (at, bit) in &flips {
            let i = at.index(bytes.len());
            bytes[i] ^= 1 << bit;
        }
        // Flips that cancel out leave the file as it was.
        prop_assume!(bytes != original);
        prop_assert!(decode(&bytes).is_err());
    }
}

/// A state file around `records`, with a correct header and checksum.
fn sealed(records: &[(u8, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(records.len() as u16).to_le_bytes());
    out.extend_from_slice(&[0; 8]);
    for (kind, bytes) in records {
        out.push(*kind);
        out.extend_from_slice(&(bytes.len() as u32).to_le_bytes());
        out.extend_from_slice(bytes);
    }
    let total = (out.len() + 4) as u64;
    out[8..16].copy_from_slice(&total.to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    reseal(&mut out);
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    /// Records that pass the checksum but hold anything (a forged or buggy file) are refused,
    /// never a panic (random bytes are never a meta record).
    #[test]
    fn sealed_garbage_never_panics(
        records in prop::collection::vec((0u8..5, prop::collection::vec(any::<u8>(), 0..300)), 0..6),
    ) {
        prop_assert!(decode(&sealed(&records)).is_err());
    }

    /// The same with a real meta record first and garbage after it.
    #[test]
    fn a_real_meta_record_and_garbage_maps_are_refused(
        garbage in prop::collection::vec(any::<u8>(), 0..2000),
    ) {
        let (state, _) = sample_state();
        let meta = serde_json::to_vec(&MetaJson::of(&state)).unwrap();
        let bytes = sealed(&[(KIND_META, meta), (KIND_PEER, garbage)]);
        let refused = matches!(decode(&bytes), Err(StateError::Record { index: 1, .. }));
        prop_assert!(refused);
    }
}

#[test]
fn a_restored_agent_resumes_its_streams_above_what_its_peer_heard() {
    let clock = ManualClock::new(0);
    let mut before = node("r0", 10);
    let mut peer = node("r1", 11);
    before.set_local_grid(room(100, 80, 60));
    let mut sent = Vec::new();
    for cols in 61..66 {
        clock.advance(Duration::from_secs(1));
        before.set_local_grid(room(100, 80, cols));
        let out = before.poll(now(&clock));
        sent.extend(grid_seqs(&out));
        deliver(&out, &mut peer, now(&clock));
    }
    let r0 = |peer: &Node| {
        let s = peer.peer_status(now(&clock));
        s.iter()
            .find(|p| p.robot.as_str() == "r0")
            .map(|p| (p.epoch, p.grid_revision))
    };
    let (epoch_heard, revision_heard) = r0(&peer).unwrap();
    assert_eq!(epoch_heard, Some(10));
    // Killed without a last write: the saved state is from before the last two messages.
    let state = before.export_state();
    clock.advance(Duration::from_secs(1));
    before.set_local_grid(room(100, 80, 70));
    let late = before.poll(now(&clock));
    deliver(&late, &mut peer, now(&clock));
    drop(before);
    let (_, revision_late) = r0(&peer).unwrap();

    let mut after = node("r0", 99);
    let restored = after.restore(state, 99, now(&clock)).unwrap();
    assert!(restored.epoch_kept && after.epoch_pending());
    assert_eq!(after.config().epoch, 10);
    // The same map, grown: the epoch holds, and the peer takes its messages as news.
    after.set_local_grid(room(100, 80, 75));
    assert!(!after.epoch_pending());
    assert_eq!(after.config().epoch, 10);
    clock.advance(Duration::from_secs(1));
    let out = after.poll(now(&clock));
    let seqs = grid_seqs(&out);
    assert!(
        seqs[0] > sent.iter().max().unwrap() + SEQ_RESUME_MARGIN / 2,
        "{seqs:?}"
    );
    deliver(&out, &mut peer, now(&clock));
    let (epoch_now, revision_now) = r0(&peer).unwrap();
    assert_eq!(epoch_now, Some(10));
    assert!(
        revision_now > revision_late && revision_late > revision_heard,
        "{revision_heard:?} {revision_late:?} {revision_now:?}"
    );
}

#[test]
fn another_map_after_a_restart_gets_a_new_epoch_and_drops_the_placements() {
    let (state, peer) = sample_state();
    let clock = ManualClock::new(0);
    let mut same = node("r0", 77);
    same.restore(state.clone(), 77, now(&clock)).unwrap();
    assert!(same.placement(&peer).is_some());
    same.set_local_grid(room(100, 80, 100));
    assert_eq!(same.config().epoch, 10);
    assert!(same.placement(&peer).is_some());

    let mut other = node("r0", 77);
    other.restore(state, 77, now(&clock)).unwrap();
    // A new SLAM map: smaller, elsewhere in the frame.
    let geometry = GridGeometry::new(40, 40, 0.05, se2(3.0, 3.0, 0.0)).unwrap();
    other.set_local_grid(OccupancyGrid::filled(geometry, FREE));
    assert_eq!(other.config().epoch, 77);
    assert_eq!(other.me().epoch, 77);
    assert!(other.placement(&peer).is_none());
    // The peer's map stays: it is the peer's knowledge, in its own frame.
    assert!(other.peers().map(&peer).is_some_and(|m| m.grid().is_some()));
}

#[test]
fn the_same_map_is_told_from_another() {
    let saved = room(100, 80, 80);
    assert!(same_map(&saved, &saved));
    // Grown, and re-origined by whole cells as a SLAM map grows.
    let grown_geometry = GridGeometry::new(140, 100, 0.05, se2(-2.0, -3.0, 0.0)).unwrap();
    let mut grown = OccupancyGrid::filled(grown_geometry, UNKNOWN);
    for r in 0..80 {
        for c in 0..80 {
            grown.set(c + 20, r + 20, saved.get(c, r).unwrap());
        }
    }
    assert!(same_map(&saved, &grown));
    // Shifted by half a metre: the same room, another frame.
    let shifted = OccupancyGrid::new(
        GridGeometry::new(100, 80, 0.05, se2(-0.5, -2.0, 0.0)).unwrap(),
        saved.cells().to_vec(),
    )
    .unwrap();
    assert!(!same_map(&saved, &shifted));
    // Half of it forgotten.
    assert!(!same_map(&saved, &room(100, 80, 40)));
}

#[test]
fn a_restored_placement_is_composed_at_once() {
    let (state, peer) = sample_state();
    let clock = ManualClock::new(0);
    let mut n = node("r0", 5);
    let restored = n.restore(state, 5, now(&clock)).unwrap();
    assert_eq!((restored.maps, restored.placed, restored.pairs), (1, 1, 1));
    let status = n.peer_status(now(&clock));
    assert!(status[0].placed.is_some() && !status[0].alive);
    n.set_local_grid(room(100, 80, 100));
    assert!(n.compose(now(&clock)));
    assert_eq!(n.stats().estimates, 0);
    let merged = n.merged().unwrap();
    let own = room(100, 80, 100).known_cells();
    assert!(
        merged.known_cells() > own,
        "the peer's map is in the merged map"
    );
    // The placement was taken as it was saved.
    let t = n.placement(&peer).unwrap().my_from_map;
    assert!((t.translation.vector.x - 1.5).abs() < 1e-12);
}

#[test]
fn another_robots_state_is_refused_and_a_refused_file_moved_aside() {
    let (state, _) = sample_state();
    let clock = ManualClock::new(0);
    let mut n = node("r7", 5);
    assert!(matches!(
        n.restore(state.clone(), 5, now(&clock)),
        Err(RestoreError::OtherRobot { .. })
    ));
    let dir = tempfile::tempdir().unwrap();
    let bytes = encode(&state).unwrap();
    std::fs::write(dir.path().join(STATE_FILE), &bytes[..bytes.len() / 2]).unwrap();
    let mut fresh = node("r0", 5);
    resume(&mut fresh, dir.path(), 5, now(&clock));
    assert_eq!(fresh.config().epoch, 5);
    assert!(!fresh.epoch_pending());
    assert!(dir.path().join(REFUSED_FILE).exists());
    // The fresh state was written back, and reads.
    let written = load(dir.path()).unwrap().unwrap();
    assert_eq!(written.epoch, 5);
}
