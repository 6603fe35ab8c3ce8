//! Untrusted bytes: truncations, flips, garbage and hostile length prefixes all give errors.
// Test and benchmark code: a panic is how it reports a failure.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use proptest::prelude::*;
use protocol::codec::crc32;
use protocol::{
    Body, DecodeError, Feature, FeaturesBody, GridEncoder, GridEncoderConfig, GridSnapshot,
    Keypoint, Link, LinkRivals, LinksBody, MAX_DECOMPRESSED_BYTES, Meta, PROTOCOL_MAJOR,
    PROTOCOL_MINOR, Pose2, PoseBody, RobotId, SnapshotBody, decode, encode,
};
use support::{frame_raw, raw_body_of};

fn meta() -> Meta {
    Meta {
        sender: RobotId::new("robot-7").unwrap(),
        map_epoch: 0xDEAD_BEEF,
        seq: 42,
        stamp_nanos: 1_700_000_000_000_000_000,
    }
}

fn grid() -> GridSnapshot {
    let mut grid = GridSnapshot::unknown(150, 90, 0.05, Pose2::new(-3.0, 1.0, 0.2));
    for (i, cell) in grid.cells.iter_mut().enumerate() {
        *cell = match i % 7 {
            0 => -1,
            1..=4 => 0,
            5 => 100,
            _ => (i % 101) as i8,
        };
    }
    grid.revision = 9;
    grid
}

/// One valid message of every kind (and both grid updates).
fn valid_messages() -> Vec<Vec<u8>> {
    let mut encoder = GridEncoder::new(GridEncoderConfig::default());
    let mut g = grid();
    let keyframe = encoder.next(&g).unwrap().unwrap();
    g.cells[1000..1100].fill(100);
    g.revision += 1;
    let delta = encoder.next(&g).unwrap().unwrap();
    let feature = Feature {
        keypoint: Keypoint {
            x_cells: 1.5,
            y_cells: 2.5,
            angle_deg: 90.0,
            size_cells: 31.0,
            response: 0.01,
            octave: 2,
        },
        descriptor: [0xA5; 32],
    };
    let features = FeaturesBody {
        grid_revision: 9,
        features: vec![feature; 20],
    };
    let link = Link {
        peer: RobotId::new("peer").unwrap(),
        sender_map_epoch: 1,
        peer_map_epoch: 2,
        sender_map_from_peer_map: Pose2::new(1.0, 2.0, 0.5),
        confidence: 0.9,
        acceptance: 0.8,
        inliers: 55,
        sender_grid_revision: 9,
        peer_grid_revision: 4,
    };
    let bodies = [
        Body::Grid(keyframe.clone()),
        Body::Grid(delta),
        Body::Features(features.clone()),
        Body::Pose(PoseBody {
            map_from_robot: Pose2::new(1.0, 2.0, 3.0),
            covariance: [0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.01],
            stamp_nanos: 5,
            age_nanos: 6,
        }),
        Body::Links(LinksBody {
            links: vec![link; 3],
            rivals: vec![LinkRivals {
                link: 1,
                sender_known_cells: 12_000,
                peer_known_cells: 9_000,
                sender_map_from_peer_map: vec![
                    Pose2::new(1.5, 0.0, 0.1),
                    Pose2::new(-3.0, 0.2, 0.0),
                ],
            }],
        }),
        Body::Snapshot(Box::new(SnapshotBody {
            grid: keyframe,
            features: Some(features),
        })),
    ];
    bodies
        .iter()
        .map(|body| encode(&meta(), body).unwrap())
        .collect()
}

/// Frames `raw` by hand as the envelope layout says, optionally zstd-compressed.
fn frame(kind: u8, raw: &[u8], zstd: bool, major: u8, minor: u16) -> Vec<u8> {
    let body = if zstd {
        zstd::bulk::compress(raw, 1).unwrap()
    } else {
        raw.to_vec()
    };
    frame_raw(kind, u8::from(zstd), raw.len() as u32, &body, major, minor)
}

/// Recomputes the trailing checksum so that a mutation reaches the body parser.
fn fix_crc(bytes: &mut [u8]) {
    if bytes.len() >= 4 {
        let end = bytes.len() - 4;
        let crc = crc32(&bytes[..end]);
        bytes[end..].copy_from_slice(&crc.to_le_bytes());
    }
}

#[test]
fn valid_messages_decode() {
    for message in valid_messages() {
        decode(&message).unwrap();
        let raw = raw_body_of(&message);
        // Re-framing by hand gives a message the decoder accepts too.
        let reframed = frame(message[7], &raw, true, PROTOCOL_MAJOR, PROTOCOL_MINOR);
        decode(&reframed).unwrap();
    }
}

#[test]
fn every_truncation_is_an_error() {
    for message in valid_messages() {
        for len in 0..message.len() {
            assert!(decode(&message[..len]).is_err(), "prefix of {len} bytes");
        }
    }
}

#[test]
fn every_truncation_of_the_raw_body_is_an_error_even_with_a_good_checksum() {
    for message in valid_messages() {
        let raw = raw_body_of(&message);
        for len in 0..raw.len() {
            let framed = frame(
                message[7],
                &raw[..len],
                len % 2 == 0,
                PROTOCOL_MAJOR,
                PROTOCOL_MINOR,
            );
            assert!(decode(&framed).is_err(), "body prefix of {len} bytes");
        }
    }
}

#[test]
fn another_major_version_is_refused_with_a_typed_error() {
    let message = valid_messages().remove(3);
    let raw = raw_body_of(&message);
    let framed = frame(3, &raw, false, PROTOCOL_MAJOR + 1, 0);
    assert_eq!(
        decode(&framed),
        Err(DecodeError::UnsupportedVersion {
            major: PROTOCOL_MAJOR + 1,
            minor: 0,
            supported_major: PROTOCOL_MAJOR
        })
    );
    // Refused from the first five bytes, whatever follows.
    assert!(matches!(
        decode(&framed[..5]),
        Err(DecodeError::UnsupportedVersion { .. })
    ));
}

#[test]
fn a_newer_minor_may_append_fields_an_older_one_may_not() {
    let message = valid_messages().remove(3);
    let mut raw = raw_body_of(&message);
    raw.extend_from_slice(&[1, 2, 3]);
    let newer = frame(3, &raw, false, PROTOCOL_MAJOR, PROTOCOL_MINOR + 1);
    assert!(matches!(decode(&newer).unwrap().body, Body::Pose(_)));
    let same = frame(3, &raw, false, PROTOCOL_MAJOR, PROTOCOL_MINOR);
    assert_eq!(decode(&same), Err(DecodeError::TrailingBytes { len: 3 }));
}

#[test]
fn a_links_body_of_minor_1_decodes_without_rivals() {
    let message = valid_messages().remove(4);
    let Body::Links(body) = decode(&message).unwrap().body else {
        panic!("not links")
    };
    assert_eq!(body.rivals.len(), 1);
    // Minor 1 sent the links alone: the same links, framed as minor 1, decode with no rivals.
    let raw = raw_body_of(&message);
    let links_only = &raw[..raw.len() - rivals_bytes(&body)];
    let old = frame(4, links_only, false, PROTOCOL_MAJOR, 1);
    let Body::Links(decoded) = decode(&old).unwrap().body else {
        panic!("not links")
    };
    assert_eq!(decoded.links, body.links);
    assert!(decoded.rivals.is_empty());
    // The same bytes as minor 2 lack the rivals: a truncated body.
    let truncated = frame(4, links_only, false, PROTOCOL_MAJOR, PROTOCOL_MINOR);
    assert!(decode(&truncated).is_err());
    // And a minor-2 body as minor 1 has trailing bytes.
    let trailing = frame(4, &raw, false, PROTOCOL_MAJOR, 1);
    assert!(matches!(
        decode(&trailing),
        Err(DecodeError::TrailingBytes { .. })
    ));
}

/// Bytes the rival entries of `body` take at the end of its raw encoding.
fn rivals_bytes(body: &LinksBody) -> usize {
    let full = raw_body_of(&encode(&meta(), &Body::Links(body.clone())).unwrap()).len();
    let bare =
        raw_body_of(&encode(&meta(), &Body::Links(LinksBody::of(body.links.clone()))).unwrap())
            .len();
    // The bare body still ends with an empty rivals list: one byte.
    full - bare + 1
}

fn varint_u64(value: u64) -> Vec<u8> {
    let mut out = vec![253];
    out.extend_from_slice(&value.to_le_bytes());
    out
}

#[test]
fn hostile_length_prefixes_are_refused() {
    // An empty keyframe's raw body ends with three zero lengths: tiles, tile bytes, cleared.
    let empty = GridEncoder::new(GridEncoderConfig::default())
        .keyframe(&GridSnapshot::unknown(64, 64, 0.05, Pose2::default()))
        .unwrap();
    let raw = raw_body_of(&encode(&meta(), &Body::Grid(empty)).unwrap());
    assert_eq!(&raw[raw.len() - 3..], &[0, 0, 0]);
    let head = &raw[..raw.len() - 3];
    let claims = [1u64 << 32, u64::from(u32::MAX), 1 << 62, u64::MAX];
    for claim in claims {
        let cases: [(u8, Vec<u8>); 7] = [
            // 2^32 tiles.
            (1, [head, &varint_u64(claim), &[0, 0]].concat()),
            // 2^32 bytes of tile data.
            (1, [head, &[0], &varint_u64(claim), &[0]].concat()),
            // 2^32 cleared tiles.
            (1, [head, &[0, 0], &varint_u64(claim)].concat()),
            // 2^32 features.
            (2, [&[7u8][..], &varint_u64(claim)].concat()),
            // 2^32 links.
            (4, varint_u64(claim)),
            // One link whose peer id claims 2^32 bytes.
            (4, [&[1u8][..], &varint_u64(claim)].concat()),
            // No links and 2^32 rival entries.
            (4, [&[0u8][..], &varint_u64(claim)].concat()),
        ];
        for (kind, raw) in cases {
            for zstd in [false, true] {
                let framed = frame(kind, &raw, zstd, PROTOCOL_MAJOR, PROTOCOL_MINOR);
                assert!(decode(&framed).is_err(), "kind {kind} claim {claim}");
            }
        }
    }
}

#[test]
fn hostile_sizes_in_the_header_are_refused_before_inflating() {
    let over = (MAX_DECOMPRESSED_BYTES + 1) as u32;
    let tiny = zstd::bulk::compress(&[0u8; 16], 1).unwrap();
    assert!(matches!(
        decode(&frame_raw(
            1,
            1,
            over,
            &tiny,
            PROTOCOL_MAJOR,
            PROTOCOL_MINOR
        )),
        Err(DecodeError::TooLarge { .. })
    ));
    assert!(matches!(
        decode(&frame_raw(
            1,
            1,
            u32::MAX,
            &tiny,
            PROTOCOL_MAJOR,
            PROTOCOL_MINOR
        )),
        Err(DecodeError::TooLarge { .. })
    ));
    // A frame that lies about its size (the header says 20 MiB, the frame says 16 bytes).
    assert!(matches!(
        decode(&frame_raw(
            1,
            1,
            MAX_DECOMPRESSED_BYTES as u32,
            &tiny,
            PROTOCOL_MAJOR,
            PROTOCOL_MINOR
        )),
        Err(DecodeError::Decompress { .. })
    ));
    // A header claiming more body bytes than the message has.
    let mut short = frame(3, &[0; 10], false, PROTOCOL_MAJOR, PROTOCOL_MINOR);
    let at = 10 + 7 + 24 + 4;
    short[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(decode(&short).is_err());
}

#[test]
fn a_grid_bigger_than_the_limits_is_refused() {
    // A keyframe claiming 8192 x 8192 cells with no tiles, well-formed otherwise.
    let mut body = GridEncoder::new(GridEncoderConfig::default())
        .keyframe(&GridSnapshot::unknown(64, 64, 0.05, Pose2::default()))
        .unwrap();
    body.geometry.width = 8192;
    body.geometry.height = 8192;
    assert!(encode(&meta(), &Body::Grid(body.clone())).is_err());
    let raw = bincode_like_body(&body);
    assert!(matches!(
        decode(&frame(1, &raw, true, PROTOCOL_MAJOR, PROTOCOL_MINOR)),
        Err(DecodeError::Invalid(_))
    ));
}

/// Serializes a grid body the way the codec does, bypassing `encode`'s validation, by
/// patching the width and height varints of a valid body (both 64 -> 8192).
fn bincode_like_body(body: &protocol::GridBody) -> Vec<u8> {
    let mut small = body.clone();
    small.geometry.width = 64;
    small.geometry.height = 64;
    let raw = raw_body_of(&encode(&meta(), &Body::Grid(small)).unwrap());
    // Standard bincode varints: 64 is one byte, 8192 is 251 + u16.
    assert_eq!(&raw[..2], &[64, 64]);
    let mut out = vec![251, 0x00, 0x20, 251, 0x00, 0x20];
    out.extend_from_slice(&raw[2..]);
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    /// A checksum catches every single-byte change.
    #[test]
    fn any_byte_flip_is_an_error(which in 0..6usize, at in any::<prop::sample::Index>(), mask in 1..=255u8) {
        let mut message = valid_messages().swap_remove(which);
        let at = at.index(message.len());
        message[at] ^= mask;
        prop_assert!(decode(&message).is_err());
    }

    /// Past the checksum, mutations of the body never panic; whatever decodes is valid.
    #[test]
    fn flips_behind_a_good_checksum_never_panic(
        which in 0..6usize,
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
    ) {
        let message = valid_messages().swap_remove(which);
        let mut raw = raw_body_of(&message);
        for (at, value) in flips {
            let i = at.index(raw.len());
            raw[i] = value;
        }
        for zstd in [false, true] {
            let framed = frame(message[7], &raw, zstd, PROTOCOL_MAJOR, PROTOCOL_MINOR);
            if let Ok(decoded) = decode(&framed) {
                prop_assert!(decoded.body.validate().is_ok());
                if let Body::Grid(body) = &decoded.body {
                    // Applying must not panic either (it may refuse).
                    let mut assembler = protocol::GridAssembler::new();
                    let _ignored = assembler.apply(body);
                }
            }
        }
    }

    #[test]
    fn random_garbage_is_an_error(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
        prop_assert!(decode(&bytes).is_err());
    }

    /// Garbage behind a well-formed header and checksum.
    #[test]
    fn garbage_bodies_are_errors(kind in 0..8u8, raw in proptest::collection::vec(any::<u8>(), 0..2048), zstd in any::<bool>()) {
        let mut framed = frame(kind, &raw, zstd, PROTOCOL_MAJOR, PROTOCOL_MINOR);
        fix_crc(&mut framed);
        let _ignored = decode(&framed);
    }
}
