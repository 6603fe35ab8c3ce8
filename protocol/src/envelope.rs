//! The envelope: a fixed little-endian header, the (compressed) body and a CRC-32.
//!
//! ```text
//! offset  size  field
//!      0     4  magic "SWRM"
//!      4     1  major version            (checked first: another major is refused)
//!      5     2  minor version
//!      7     1  body kind                (1 grid, 2 features, 3 pose, 4 links, 5 snapshot, 6 goal)
//!      8     1  compression              (0 none, 1 zstd)
//!      9     1  sender id length n       (1..=32)
//!     10     n  sender robot id          ([a-z0-9_-])
//!   10+n     8  sender's map epoch
//!   18+n     8  sequence number          (per stream: per key the sender publishes on)
//!   26+n     8  stamp, ns since the UNIX epoch on the sender's clock
//!   34+n     4  body length once decompressed   (<= MAX_DECOMPRESSED_BYTES)
//!   38+n     4  body length on the wire  b      (<= MAX_DECOMPRESSED_BYTES)
//!   42+n     b  body: bincode 2 (standard config), compressed as stated
//! 42+n+b     4  CRC-32 (IEEE) of every byte before it
//! ```
//!
//! Decoding is two-phase: [`decode_header`] checks the frame (magic, version, lengths against
//! the limits, the exact total length, the checksum) without allocating or inflating anything;
//! [`decode`] then inflates the body into a buffer of the declared, bounded size and parses it.

use crate::codec::{
    self, Compression, MAX_DECOMPRESSED_BYTES, MAX_MESSAGE_BYTES, crc32, from_bytes, to_bytes,
};
use crate::error::{DecodeError, EncodeError, InvalidBody};
use crate::features::FeaturesBody;
use crate::goal::GoalBody;
use crate::grid::GridBody;
use crate::keys::{MAX_ID_LEN, RobotId};
use crate::links::{LinksBody, LinksBodyV1};
use crate::pose::PoseBody;
use serde::{Deserialize, Serialize};

/// First four bytes of every message.
pub const MAGIC: [u8; 4] = *b"SWRM";
/// Major version: messages of another major are refused ([`DecodeError::UnsupportedVersion`]).
pub const PROTOCOL_MAJOR: u8 = 1;
/// Minor version: a newer minor may append fields at the end of a body, which this version
/// ignores, or add a body kind, which this version reports as unknown. Minor 1 added goals;
/// minor 2 appended the links' rivals.
pub const PROTOCOL_MINOR: u16 = 2;
/// Bytes of the header before the sender id.
const FIXED_PREFIX: usize = 10;
/// Bytes of the header after the sender id.
const FIXED_SUFFIX: usize = 32;
/// Bytes of the trailing checksum.
const CRC_BYTES: usize = 4;

/// What a body is; the header's kind tag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum BodyKind {
    /// [`GridBody`].
    Grid,
    /// [`FeaturesBody`].
    Features,
    /// [`PoseBody`].
    Pose,
    /// [`LinksBody`].
    Links,
    /// [`SnapshotBody`].
    Snapshot,
    /// [`GoalBody`].
    Goal,
}

impl BodyKind {
    fn tag(self) -> u8 {
        match self {
            BodyKind::Grid => 1,
            BodyKind::Features => 2,
            BodyKind::Pose => 3,
            BodyKind::Links => 4,
            BodyKind::Snapshot => 5,
            BodyKind::Goal => 6,
        }
    }

    fn from_tag(tag: u8) -> Result<Self, DecodeError> {
        Ok(match tag {
            1 => BodyKind::Grid,
            2 => BodyKind::Features,
            3 => BodyKind::Pose,
            4 => BodyKind::Links,
            5 => BodyKind::Snapshot,
            6 => BodyKind::Goal,
            other => return Err(DecodeError::UnknownKind(other)),
        })
    }
}

/// The answer of the snapshot queryable: the sender's current grid as a keyframe (the state its
/// next delta builds on) and its latest features, if any.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SnapshotBody {
    /// A keyframe.
    pub grid: GridBody,
    /// Features of some grid revision (check `grid_revision`).
    pub features: Option<FeaturesBody>,
}

impl SnapshotBody {
    /// Checks the protocol's rules: a valid keyframe and valid features.
    pub fn validate(&self) -> Result<(), InvalidBody> {
        if !self.grid.is_keyframe() {
            return Err(InvalidBody::SnapshotDelta);
        }
        self.grid.validate()?;
        self.features
            .as_ref()
            .map_or(Ok(()), FeaturesBody::validate)
    }
}

/// Any message body.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum Body {
    /// Grid keyframe or delta, on `…/grid`.
    Grid(GridBody),
    /// ORB features, on `…/features`.
    Features(FeaturesBody),
    /// The sender's pose, on `…/pose`.
    Pose(PoseBody),
    /// The sender's alignments, on `…/links`.
    Links(LinksBody),
    /// Grid and features, the reply of `…/snapshot`.
    Snapshot(Box<SnapshotBody>),
    /// The sender's exploration goal, on `…/goal`.
    Goal(GoalBody),
}

impl Body {
    /// The kind tag of this body.
    pub fn kind(&self) -> BodyKind {
        match self {
            Body::Grid(_) => BodyKind::Grid,
            Body::Features(_) => BodyKind::Features,
            Body::Pose(_) => BodyKind::Pose,
            Body::Links(_) => BodyKind::Links,
            Body::Snapshot(_) => BodyKind::Snapshot,
            Body::Goal(_) => BodyKind::Goal,
        }
    }

    /// Checks the protocol's rules for the body.
    pub fn validate(&self) -> Result<(), InvalidBody> {
        match self {
            Body::Grid(body) => body.validate(),
            Body::Features(body) => body.validate(),
            Body::Pose(body) => body.validate(),
            Body::Links(body) => body.validate(),
            Body::Snapshot(body) => body.validate(),
            Body::Goal(body) => body.validate(),
        }
    }
}

/// Who sent a message, from which map, when, and its place in its stream.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Meta {
    /// The sending robot.
    pub sender: RobotId,
    /// Random id of the sender's current map frame; a new SLAM map gets a new epoch.
    pub map_epoch: u64,
    /// Sequence number in the sender's stream for this key; a gap means a lost message.
    pub seq: u64,
    /// Send time, nanoseconds since the UNIX epoch on the sender's (unsynchronised) clock.
    pub stamp_nanos: u64,
}

/// A checked envelope header.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Header {
    /// Sender's major version (always [`PROTOCOL_MAJOR`] once checked).
    pub major: u8,
    /// Sender's minor version.
    pub minor: u16,
    /// Body kind.
    pub kind: BodyKind,
    /// Body compression.
    pub compression: Compression,
    /// Sender, epoch, sequence number and stamp.
    pub meta: Meta,
    /// Body length once decompressed.
    pub raw_len: u32,
    /// Body length on the wire.
    pub body_len: u32,
}

/// A decoded message.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    /// The envelope header.
    pub header: Header,
    /// The body, validated.
    pub body: Body,
}

/// Validates, serializes, compresses and frames one message.
pub fn encode(meta: &Meta, body: &Body) -> Result<Vec<u8>, EncodeError> {
    body.validate()?;
    let raw = match body {
        Body::Grid(body) => to_bytes(body)?,
        Body::Features(body) => to_bytes(body)?,
        Body::Pose(body) => to_bytes(body)?,
        Body::Links(body) => to_bytes(body)?,
        Body::Snapshot(body) => to_bytes(body.as_ref())?,
        Body::Goal(body) => to_bytes(body)?,
    };
    let too_large = |len: usize| EncodeError::TooLarge {
        what: "body",
        len: len as u64,
        max: MAX_DECOMPRESSED_BYTES as u64,
    };
    if raw.len() > MAX_DECOMPRESSED_BYTES {
        return Err(too_large(raw.len()));
    }
    let raw_len = u32::try_from(raw.len()).map_err(|_| too_large(raw.len()))?;
    let (compression, wire) = codec::compress(raw)?;
    let body_len = u32::try_from(wire.len()).map_err(|_| too_large(wire.len()))?;
    let id = meta.sender.as_str().as_bytes();
    let id_len = u8::try_from(id.len()).map_err(|_| too_large(id.len()))?;

    let mut out =
        Vec::with_capacity(FIXED_PREFIX + id.len() + FIXED_SUFFIX + wire.len() + CRC_BYTES);
    out.extend_from_slice(&MAGIC);
    out.push(PROTOCOL_MAJOR);
    out.extend_from_slice(&PROTOCOL_MINOR.to_le_bytes());
    out.push(body.kind().tag());
    out.push(compression.tag());
    out.push(id_len);
    out.extend_from_slice(id);
    out.extend_from_slice(&meta.map_epoch.to_le_bytes());
    out.extend_from_slice(&meta.seq.to_le_bytes());
    out.extend_from_slice(&meta.stamp_nanos.to_le_bytes());
    out.extend_from_slice(&raw_len.to_le_bytes());
    out.extend_from_slice(&body_len.to_le_bytes());
    out.extend_from_slice(&wire);
    let crc = crc32(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    if out.len() > MAX_MESSAGE_BYTES {
        return Err(EncodeError::TooLarge {
            what: "message",
            len: out.len() as u64,
            max: MAX_MESSAGE_BYTES as u64,
        });
    }
    Ok(out)
}

/// A little-endian reader over the header that reports truncation with the length needed.
struct Cursor<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, len: usize) -> Result<&'a [u8], DecodeError> {
        let end = self.at.saturating_add(len);
        let slice = self.bytes.get(self.at..end).ok_or(DecodeError::Truncated {
            need: end as u64,
            got: self.bytes.len() as u64,
        })?;
        self.at = end;
        Ok(slice)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.array::<1>()?[0])
    }
}

/// Phase one: checks the frame and returns its header, without inflating or allocating more
/// than the sender id. Checks, in order: magic, major version, header fields, lengths against
/// [`MAX_MESSAGE_BYTES`] and [`MAX_DECOMPRESSED_BYTES`], exact total length, checksum.
pub fn decode_header(bytes: &[u8]) -> Result<Header, DecodeError> {
    let (header, _) = check(bytes)?;
    Ok(header)
}

/// Checks the frame; returns the header and the body's byte range.
fn check(bytes: &[u8]) -> Result<(Header, std::ops::Range<usize>), DecodeError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(DecodeError::TooLarge {
            what: "message",
            len: bytes.len() as u64,
            max: MAX_MESSAGE_BYTES as u64,
        });
    }
    let mut cursor = Cursor { bytes, at: 0 };
    let magic = cursor.array::<4>()?;
    if magic != MAGIC {
        return Err(DecodeError::BadMagic { found: magic });
    }
    let major = cursor.u8()?;
    if major != PROTOCOL_MAJOR {
        // The minor is only for the log line; another major may have moved it.
        let minor = match bytes.get(5..7) {
            Some(&[low, high]) => u16::from_le_bytes([low, high]),
            _ => 0,
        };
        return Err(DecodeError::UnsupportedVersion {
            major,
            minor,
            supported_major: PROTOCOL_MAJOR,
        });
    }
    let minor = u16::from_le_bytes(cursor.array()?);
    let kind = BodyKind::from_tag(cursor.u8()?)?;
    let compression = Compression::from_tag(cursor.u8()?)?;
    let id_len = usize::from(cursor.u8()?);
    if id_len > MAX_ID_LEN {
        return Err(DecodeError::Sender(crate::error::IdError::TooLong {
            len: id_len,
            max: MAX_ID_LEN,
        }));
    }
    let id = cursor.take(id_len)?;
    // Ids are ASCII, so any other byte is refused before it is read as text.
    if let Some((index, &byte)) = id.iter().enumerate().find(|(_, b)| !b.is_ascii()) {
        return Err(DecodeError::Sender(crate::error::IdError::BadChar {
            index,
            bad: char::from(byte),
        }));
    }
    let sender = std::str::from_utf8(id)
        .map_err(|_| {
            DecodeError::Sender(crate::error::IdError::BadChar {
                index: 0,
                bad: char::REPLACEMENT_CHARACTER,
            })
        })
        .and_then(|text| RobotId::new(text).map_err(DecodeError::Sender))?;
    let map_epoch = u64::from_le_bytes(cursor.array()?);
    let seq = u64::from_le_bytes(cursor.array()?);
    let stamp_nanos = u64::from_le_bytes(cursor.array()?);
    let raw_len = u32::from_le_bytes(cursor.array()?);
    let body_len = u32::from_le_bytes(cursor.array()?);
    for (what, len) in [("decompressed body", raw_len), ("body", body_len)] {
        if len as usize > MAX_DECOMPRESSED_BYTES {
            return Err(DecodeError::TooLarge {
                what,
                len: u64::from(len),
                max: MAX_DECOMPRESSED_BYTES as u64,
            });
        }
    }
    if compression == Compression::None && raw_len != body_len {
        return Err(DecodeError::Length {
            expected: u64::from(raw_len),
            got: u64::from(body_len),
        });
    }
    let body_start = cursor.at;
    let body_end = body_start + body_len as usize;
    let total = body_end + CRC_BYTES;
    if bytes.len() < total {
        return Err(DecodeError::Truncated {
            need: total as u64,
            got: bytes.len() as u64,
        });
    }
    if bytes.len() > total {
        return Err(DecodeError::Length {
            expected: total as u64,
            got: bytes.len() as u64,
        });
    }
    cursor.at = body_end;
    let expected = u32::from_le_bytes(cursor.array()?);
    let got = crc32(bytes.get(..body_end).unwrap_or_default());
    if expected != got {
        return Err(DecodeError::Checksum { expected, got });
    }
    let header = Header {
        major,
        minor,
        kind,
        compression,
        meta: Meta {
            sender,
            map_epoch,
            seq,
            stamp_nanos,
        },
        raw_len,
        body_len,
    };
    Ok((header, body_start..body_end))
}

/// Checks, inflates, parses and validates one message. Never panics; memory is bounded by
/// [`MAX_DECOMPRESSED_BYTES`] plus the decoded values.
pub fn decode(bytes: &[u8]) -> Result<Message, DecodeError> {
    let (header, range) = check(bytes)?;
    let wire = bytes.get(range).unwrap_or_default();
    let inflated;
    let raw: &[u8] = match header.compression {
        Compression::None => wire,
        Compression::Zstd => {
            inflated = codec::decompress(wire, header.raw_len as usize)?;
            &inflated
        }
    };
    let (body, used) = match header.kind {
        BodyKind::Grid => from_bytes(raw).map(|(b, n)| (Body::Grid(b), n))?,
        BodyKind::Features => from_bytes(raw).map(|(b, n)| (Body::Features(b), n))?,
        BodyKind::Pose => from_bytes(raw).map(|(b, n)| (Body::Pose(b), n))?,
        // Before minor 2 a links body ended after the links.
        BodyKind::Links if header.minor < 2 => {
            from_bytes::<LinksBodyV1>(raw).map(|(b, n)| (Body::Links(LinksBody::from(b)), n))?
        }
        BodyKind::Links => from_bytes(raw).map(|(b, n)| (Body::Links(b), n))?,
        BodyKind::Snapshot => {
            from_bytes::<SnapshotBody>(raw).map(|(b, n)| (Body::Snapshot(Box::new(b)), n))?
        }
        BodyKind::Goal => from_bytes(raw).map(|(b, n)| (Body::Goal(b), n))?,
    };
    let trailing = raw.len().saturating_sub(used);
    let from_newer_minor = header.minor > PROTOCOL_MINOR;
    if trailing > 0 && !from_newer_minor {
        return Err(DecodeError::TrailingBytes {
            len: trailing as u64,
        });
    }
    body.validate()?;
    Ok(Message { header, body })
}
