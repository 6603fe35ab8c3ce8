//! Typed errors of every fallible operation in the crate.

use thiserror::Error;

/// A robot or swarm id that is not `[a-z0-9_-]{1,32}`.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum IdError {
    /// The id is empty.
    #[error("id is empty")]
    Empty,
    /// The id is longer than [`crate::MAX_ID_LEN`] bytes.
    #[error("id is {len} bytes long, at most {max} allowed")]
    TooLong {
        /// Length in bytes.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The id holds a character outside `[a-z0-9_-]`.
    #[error("id has {bad:?} at byte {index}; only a-z, 0-9, '_' and '-' are allowed")]
    BadChar {
        /// Byte index of the character.
        index: usize,
        /// The character.
        bad: char,
    },
}

/// A key expression that is not `swarm/<swarm>/<robot>/<kind>`.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum KeyError {
    /// Not four `/`-separated segments.
    #[error("key is not of the form swarm/<swarm>/<robot>/<kind>")]
    Shape,
    /// The first segment is not `swarm`.
    #[error("key does not start with 'swarm/'")]
    Prefix,
    /// The swarm segment is not a valid id.
    #[error("bad swarm id in key: {0}")]
    Swarm(#[source] IdError),
    /// The robot segment is not a valid id.
    #[error("bad robot id in key: {0}")]
    Robot(#[source] IdError),
    /// The last segment is not a known kind.
    #[error("unknown key kind (expected grid, features, pose, links, alive or snapshot)")]
    Kind,
}

/// A body whose values break the protocol's rules (found on decode, or refused on encode).
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum InvalidBody {
    /// A float that must be finite is NaN or infinite.
    #[error("{field} is not finite")]
    NonFinite {
        /// Which field.
        field: &'static str,
    },
    /// A value outside its allowed range.
    #[error("{field} is out of range ({value})")]
    OutOfRange {
        /// Which field.
        field: &'static str,
        /// The value, as a float for display.
        value: f64,
    },
    /// More items than the limit allows.
    #[error("{len} {what}, at most {max} allowed")]
    TooMany {
        /// What was counted.
        what: &'static str,
        /// How many.
        len: u64,
        /// The limit.
        max: u64,
    },
    /// Width or height zero, over [`crate::MAX_GRID_SIDE`], or more than
    /// [`crate::MAX_GRID_CELLS`] cells.
    #[error("grid of {width}x{height} cells is not allowed")]
    GridSize {
        /// Width in cells.
        width: u32,
        /// Height in cells.
        height: u32,
    },
    /// The grid window's cell offset from its anchor overflows tile arithmetic.
    #[error("grid offset ({col}, {row}) cells is out of range")]
    GridOffset {
        /// Column offset.
        col: i32,
        /// Row offset.
        row: i32,
    },
    /// The tile byte blob does not hold exactly one full tile per listed tile.
    #[error("tile data is {got} bytes, expected {expected}")]
    TileBytes {
        /// Expected length.
        expected: u64,
        /// Actual length.
        got: u64,
    },
    /// A tile that does not overlap the grid.
    #[error("tile ({tx}, {ty}) does not overlap the grid")]
    TileOutsideGrid {
        /// Tile column.
        tx: i32,
        /// Tile row.
        ty: i32,
    },
    /// A tile listed twice (or both sent and cleared).
    #[error("tile ({tx}, {ty}) is listed twice")]
    DuplicateTile {
        /// Tile column.
        tx: i32,
        /// Tile row.
        ty: i32,
    },
    /// Two rival entries for one link.
    #[error("link {link} has two rival entries")]
    DuplicateRivals {
        /// The link's index.
        link: u16,
    },
    /// A snapshot whose cell vector does not hold `width · height` cells.
    #[error("grid has {got} cells, expected {expected}")]
    CellCount {
        /// `width · height`.
        expected: u64,
        /// Actual number of cells.
        got: u64,
    },
    /// A cell value outside -1..=100.
    #[error("cell value {value} is outside -1..=100")]
    CellValue {
        /// The value.
        value: i8,
    },
    /// A trinary tile with the invalid code 3.
    #[error("trinary tile holds the invalid code 3")]
    TrinaryCode,
    /// A trinary delta tile on a tile that holds values other than -1, 0 and 100.
    #[error("trinary delta on a tile that is not trinary")]
    NotTrinary,
    /// A keyframe that lists cleared tiles (only deltas may clear).
    #[error("a keyframe cannot clear tiles")]
    ClearedInKeyframe,
    /// A snapshot whose grid is a delta.
    #[error("a snapshot must carry a keyframe")]
    SnapshotDelta,
}

/// Why an outgoing message could not be encoded.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum EncodeError {
    /// The body breaks the protocol's rules; a peer would refuse it.
    #[error("invalid body: {0}")]
    Invalid(#[from] InvalidBody),
    /// The encoded message would exceed a size limit.
    #[error("{what} would be {len} bytes, at most {max} allowed")]
    TooLarge {
        /// Which size.
        what: &'static str,
        /// The size.
        len: u64,
        /// The limit.
        max: u64,
    },
    /// The serializer failed.
    #[error("serialization failed: {detail}")]
    Serialize {
        /// The serializer's message.
        detail: String,
    },
    /// The compressor failed.
    #[error("compression failed: {detail}")]
    Compress {
        /// The compressor's message.
        detail: String,
    },
}

/// Why received bytes were refused. Every variant is a normal outcome for untrusted input.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// Fewer bytes than the header or its declared lengths need.
    #[error("message truncated: need {need} bytes, got {got}")]
    Truncated {
        /// Bytes needed.
        need: u64,
        /// Bytes present.
        got: u64,
    },
    /// Not a swarm protocol message.
    #[error("bad magic {found:02x?}, not a swarm message")]
    BadMagic {
        /// The first four bytes.
        found: [u8; 4],
    },
    /// A peer speaking another major version; log it and ignore the peer's messages.
    #[error(
        "peer speaks protocol {major}.{minor}, this agent speaks {supported_major}.x; refusing its messages"
    )]
    UnsupportedVersion {
        /// The peer's major version.
        major: u8,
        /// The peer's minor version.
        minor: u16,
        /// The major version this crate speaks.
        supported_major: u8,
    },
    /// A body kind tag this version does not know.
    #[error("unknown body kind {0}")]
    UnknownKind(u8),
    /// A compression tag this version does not know.
    #[error("unknown compression {0}")]
    UnknownCompression(u8),
    /// The sender id in the header is not a valid robot id.
    #[error("bad sender id: {0}")]
    Sender(#[source] IdError),
    /// A declared or actual length over its limit.
    #[error("{what} is {len} bytes, at most {max} allowed")]
    TooLarge {
        /// Which length.
        what: &'static str,
        /// The length.
        len: u64,
        /// The limit.
        max: u64,
    },
    /// The message has bytes past its checksum.
    #[error("message is {got} bytes, its header says {expected}")]
    Length {
        /// Length from the header.
        expected: u64,
        /// Actual length.
        got: u64,
    },
    /// The checksum does not match: the bytes were damaged.
    #[error("checksum mismatch: header says {expected:08x}, bytes give {got:08x}")]
    Checksum {
        /// Checksum carried by the message.
        expected: u32,
        /// Checksum of the bytes.
        got: u32,
    },
    /// The compressed body is damaged or inflates to another size than declared.
    #[error("decompression failed: {detail}")]
    Decompress {
        /// What went wrong.
        detail: String,
    },
    /// The body does not parse as its declared kind.
    #[error("malformed body: {detail}")]
    Malformed {
        /// The decoder's message.
        detail: String,
    },
    /// Bytes left after the body, from a sender of the same or an older minor version.
    #[error("{len} unexpected bytes after the body")]
    TrailingBytes {
        /// How many.
        len: u64,
    },
    /// The body parsed but breaks the protocol's rules.
    #[error("invalid body: {0}")]
    Invalid(#[from] InvalidBody),
}

/// Why a receiver needs a keyframe before it can go on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum NeedKeyframe {
    /// No grid yet: the first grid body must be a keyframe.
    NoBase,
    /// The delta was made against another revision than the one held.
    BaseMismatch {
        /// The revision held.
        have: u64,
        /// The revision the delta needs.
        base: u64,
    },
    /// The delta changes the resolution or the tile anchor.
    GeometryChanged,
}

/// Why a grid body could not be applied. The assembler's grid is unchanged in every case.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum ApplyError {
    /// The delta does not fit the grid held; ask the sender for a keyframe (its snapshot).
    #[error("need a keyframe: {0:?}")]
    NeedKeyframe(NeedKeyframe),
    /// The body breaks the protocol's rules (for example a delta that yields a cell outside
    /// -1..=100).
    #[error("invalid grid body: {0}")]
    Invalid(#[from] InvalidBody),
}
