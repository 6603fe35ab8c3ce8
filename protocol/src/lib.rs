//! The wire protocol of the swarm mesh: the only thing two agents must agree on.
//!
//! It defines the key expressions robots publish on, a versioned envelope, the message bodies
//! (tiled grid keyframes and deltas, ORB features, poses, pairwise links, snapshots, exploration goals), their
//! encoding (serde + bincode 2, then zstd), and decoding that is bounded in memory and time and
//! never panics on untrusted bytes.
//!
//! It knows nothing of tokio, Zenoh sessions, OpenCV or files: it turns values into bytes and
//! back. Its types carry serde derives because this crate *is* the serialization boundary; the
//! agent converts its own types to and from them.
//!
//! # Layout
//! - [`keys`]: [`RobotId`], [`SwarmId`] and the key expressions ([`key`], [`swarm_wildcard`],
//!   [`parse_key`]).
//! - [`envelope`]: the header ([`Meta`], [`Header`]), [`Body`], and [`encode`] /
//!   [`decode_header`] / [`decode`].
//! - [`grid`]: [`GridBody`], [`GridSnapshot`], and the two ends of a grid stream:
//!   [`GridEncoder`] (sender) and [`GridAssembler`] (receiver).
//! - [`features`], [`pose`], [`links`], [`goal`]: the other bodies.
//! - [`codec`]: limits (`MAX_*`), bincode configuration, zstd, CRC-32.
//! - [`error`]: typed errors.
//!
//! # Example
//! ```
//! use protocol::{
//!     Body, GridAssembler, GridEncoder, GridEncoderConfig, GridSnapshot, Meta, Pose2, RobotId,
//!     decode, encode,
//! };
//!
//! // Sender: a 200x100 grid with one known row.
//! let mut grid = GridSnapshot::unknown(200, 100, 0.05, Pose2::new(-5.0, -2.5, 0.0));
//! grid.cells[..200].fill(0);
//! grid.revision = 1;
//! let mut encoder = GridEncoder::new(GridEncoderConfig::default());
//! let body = encoder.next(&grid)?.expect("first body is a keyframe");
//! let meta = Meta { sender: RobotId::new("tb3_0")?, map_epoch: 7, seq: 0, stamp_nanos: 1 };
//! let bytes = encode(&meta, &Body::Grid(body))?;
//!
//! // Receiver.
//! let message = decode(&bytes)?;
//! assert_eq!(message.header.meta, meta);
//! let mut assembler = GridAssembler::new();
//! if let Body::Grid(body) = &message.body {
//!     assembler.apply(body)?;
//! }
//! assert_eq!(assembler.grid(), Some(&grid));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod codec;
pub mod envelope;
pub mod error;
pub mod features;
pub mod goal;
pub mod grid;
pub mod keys;
pub mod links;
pub mod pose;

pub use codec::{
    Compression, MAX_DECOMPRESSED_BYTES, MAX_FEATURES, MAX_GRID_CELLS, MAX_GRID_SIDE, MAX_LINKS,
    MAX_MESSAGE_BYTES, MAX_RIVALS, MAX_TILES, TILE_CELLS, TILE_SIZE,
};
pub use envelope::{
    Body, BodyKind, Header, MAGIC, Message, Meta, PROTOCOL_MAJOR, PROTOCOL_MINOR, SnapshotBody,
    decode, decode_header, encode,
};
pub use error::{
    ApplyError, DecodeError, EncodeError, IdError, InvalidBody, KeyError, NeedKeyframe,
};
pub use features::{DESCRIPTOR_BYTES, Feature, FeaturesBody, Keypoint};
pub use goal::GoalBody;
pub use grid::{
    Applied, GridAssembler, GridBody, GridEncoder, GridEncoderConfig, GridGeometry, GridSnapshot,
    GridUpdate, TileEncoding, TileEntry, TileIndex, UNKNOWN,
};
pub use keys::{KeyKind, MAX_ID_LEN, ParsedKey, RobotId, SwarmId, key, parse_key, swarm_wildcard};
pub use links::{Link, LinkRivals, LinksBody};
pub use pose::{Pose2, PoseBody};
