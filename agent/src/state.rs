//! The agent's state file, `state.bin`: what [`Node::export_state`] gives, so that an agent
//! killed at any moment resumes from its last complete state (see [`crate::node::persist`] for
//! what is kept and the rules that come with it).
//!
//! Written whole through [`fsutil::atomic_write`] (a temporary file, fsync, rename, folder
//! fsync), so a reader sees the last complete file, never half of one; and read as outside
//! input all the same (a disk can rot, a person can copy the wrong file): every length is
//! checked against what is left and against a named limit before anything is allocated, the
//! whole file against a CRC-32, and every value on its way in. A file that fails any check is
//! refused with the reason, never half-used.
//!
//! ```text
//! offset  size  field
//!      0     4  magic "SWST"
//!      4     2  format version (1), little-endian like every number here
//!      6     2  record count r            (<= MAX_RECORDS)
//!      8     8  file length               (<= MAX_STATE_BYTES; equal to the bytes read)
//!     16     …  r records: kind (1 byte), length n (4 bytes), n bytes
//!    end-4   4  CRC-32 (IEEE) of every byte before it
//! ```
//!
//! Record kinds: 1, the meta record (JSON: ids, epoch, stream positions, placements, pairs;
//! exactly one, first); 2, the own map; 3, a peer's map. A map is one protocol snapshot
//! envelope (keyframe and features, zstd-compressed, with its own checksum), so it is decoded
//! by the protocol's bounded decoder, as a snapshot from the network would be.

use crate::convert;
use crate::fsutil;
use crate::node::peers::{MAX_EPOCHS_PER_PEER, MAX_PEERS, MapKey};
use crate::node::persist::{MapState, NodeState};
use crate::node::{Node, Now};
pub use meta::MAX_PAIR_RIVALS;
use meta::MetaJson;
use protocol::{Body, GridAssembler, GridEncoder, GridEncoderConfig, Meta, SnapshotBody};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The state file's name in the state folder.
pub const STATE_FILE: &str = "state.bin";
/// Where a refused state file is moved, for a person to look at.
pub const REFUSED_FILE: &str = "state.bin.refused";
/// First four bytes of a state file.
pub const MAGIC: [u8; 4] = *b"SWST";
/// The format this build writes and reads; another is refused.
pub const FORMAT_VERSION: u16 = 1;
/// Largest state file: far above a swarm's (a few MB for eight robots' maps), far below what
/// a robot could not hold.
pub const MAX_STATE_BYTES: u64 = 256 * 1024 * 1024;
/// Most records: the meta record, the own map and every peer map a node keeps.
pub const MAX_RECORDS: usize = 2 + MAX_PEERS * MAX_EPOCHS_PER_PEER;
/// Largest meta record (placements and pairs of a full peer table take well under 1 MB).
pub const MAX_META_BYTES: usize = 16 * 1024 * 1024;

const HEADER_BYTES: usize = 16;
const RECORD_HEADER_BYTES: usize = 5;
const CRC_BYTES: usize = 4;
const KIND_META: u8 = 1;
const KIND_OWN: u8 = 2;
const KIND_PEER: u8 = 3;

mod meta;

/// Why a state file was not written or not taken.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StateError {
    /// Reading or writing the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Larger than [`MAX_STATE_BYTES`].
    #[error("{len} bytes, more than the {max} a state file may have")]
    TooLarge {
        /// Its length.
        len: u64,
        /// The limit.
        max: u64,
    },
    /// Shorter than it says (a torn or cut file).
    #[error("truncated: {need} bytes needed, {got} there")]
    Truncated {
        /// Bytes it needs.
        need: u64,
        /// Bytes there are.
        got: u64,
    },
    /// Not a state file.
    #[error("not a state file (starts with {found:02x?})")]
    BadMagic {
        /// The first bytes.
        found: [u8; 4],
    },
    /// A format this build does not read.
    #[error("format version {found}; this agent reads {supported}")]
    Version {
        /// The file's.
        found: u16,
        /// This build's.
        supported: u16,
    },
    /// The length field disagrees with the bytes read.
    #[error("the file says it has {expected} bytes, and has {got}")]
    Length {
        /// What the header says.
        expected: u64,
        /// What was read.
        got: u64,
    },
    /// The checksum does not match (corrupt or torn).
    #[error("checksum mismatch: file says {expected:08x}, content gives {got:08x}")]
    Checksum {
        /// In the file.
        expected: u32,
        /// Computed.
        got: u32,
    },
    /// A record or value that breaks the format.
    #[error("record {index}: {detail}")]
    Record {
        /// Which record (0: the meta record).
        index: usize,
        /// What is wrong.
        detail: String,
    },
    /// The state could not be encoded.
    #[error("cannot encode the state: {0}")]
    Encode(String),
}

fn record_error(index: usize, detail: impl std::fmt::Display) -> StateError {
    StateError::Record {
        index,
        detail: detail.to_string(),
    }
}

/// Encodes a state as a state file's bytes.
pub fn encode(state: &NodeState) -> Result<Vec<u8>, StateError> {
    let meta = serde_json::to_vec(&MetaJson::of(state))
        .map_err(|e| StateError::Encode(format!("meta record: {e}")))?;
    let mut records: Vec<(u8, Vec<u8>)> = vec![(KIND_META, meta)];
    if let Some(own) = &state.own {
        records.push((KIND_OWN, map_envelope(own)?));
    }
    for map in &state.maps {
        records.push((KIND_PEER, map_envelope(map)?));
    }
    if records.len() > MAX_RECORDS {
        return Err(StateError::Encode(format!(
            "{} records, more than {MAX_RECORDS}",
            records.len()
        )));
    }
    let total: usize = HEADER_BYTES
        + records
            .iter()
            .map(|(_, r)| RECORD_HEADER_BYTES + r.len())
            .sum::<usize>()
        + CRC_BYTES;
    if total as u64 > MAX_STATE_BYTES {
        return Err(StateError::TooLarge {
            len: total as u64,
            max: MAX_STATE_BYTES,
        });
    }
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    // Both fit: checked against MAX_RECORDS and MAX_STATE_BYTES above.
    out.extend_from_slice(&(records.len() as u16).to_le_bytes());
    out.extend_from_slice(&(total as u64).to_le_bytes());
    for (kind, bytes) in &records {
        let len = u32::try_from(bytes.len()).map_err(|_| StateError::TooLarge {
            len: bytes.len() as u64,
            max: u64::from(u32::MAX),
        })?;
        out.push(*kind);
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(bytes);
    }
    let crc = protocol::codec::crc32(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    Ok(out)
}

/// One map as a protocol snapshot envelope: sender and epoch are the map's key, the sequence
/// number its grid stream's position.
fn map_envelope(map: &MapState) -> Result<Vec<u8>, StateError> {
    let keyframe = GridEncoder::new(GridEncoderConfig::default())
        .keyframe(&convert::snapshot_of(&map.grid, map.revision))
        .map_err(|e| StateError::Encode(format!("map of {}: {e}", map.key.robot)))?;
    let features = map
        .features
        .as_ref()
        .map(|(revision, f)| convert::features_body_of(f, *revision));
    let meta = Meta {
        sender: map.key.robot.clone(),
        map_epoch: map.key.epoch,
        seq: map.seq,
        stamp_nanos: 0,
    };
    let body = Body::Snapshot(Box::new(SnapshotBody {
        grid: keyframe,
        features,
    }));
    protocol::encode(&meta, &body)
        .map_err(|e| StateError::Encode(format!("map of {}: {e}", map.key.robot)))
}

/// A little-endian reader that reports truncation with the length needed.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, len: usize) -> Result<&'a [u8], StateError> {
        let end = self.at.checked_add(len).ok_or(StateError::Truncated {
            need: u64::MAX,
            got: self.bytes.len() as u64,
        })?;
        let slice = self.bytes.get(self.at..end).ok_or(StateError::Truncated {
            need: end as u64,
            got: self.bytes.len() as u64,
        })?;
        self.at = end;
        Ok(slice)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], StateError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }
}

/// Checks and decodes a state file's bytes. Never panics; allocates only what the checked
/// records hold.
pub fn decode(bytes: &[u8]) -> Result<NodeState, StateError> {
    if bytes.len() as u64 > MAX_STATE_BYTES {
        return Err(StateError::TooLarge {
            len: bytes.len() as u64,
            max: MAX_STATE_BYTES,
        });
    }
    let mut r = Reader { bytes, at: 0 };
    let magic = r.array::<4>()?;
    if magic != MAGIC {
        return Err(StateError::BadMagic { found: magic });
    }
    let version = u16::from_le_bytes(r.array()?);
    if version != FORMAT_VERSION {
        return Err(StateError::Version {
            found: version,
            supported: FORMAT_VERSION,
        });
    }
    let count = usize::from(u16::from_le_bytes(r.array()?));
    let total = u64::from_le_bytes(r.array()?);
    if total > MAX_STATE_BYTES {
        return Err(StateError::TooLarge {
            len: total,
            max: MAX_STATE_BYTES,
        });
    }
    // A cut file says so here, before any record is looked at.
    if (bytes.len() as u64) < total {
        return Err(StateError::Truncated {
            need: total,
            got: bytes.len() as u64,
        });
    }
    if bytes.len() as u64 != total {
        return Err(StateError::Length {
            expected: total,
            got: bytes.len() as u64,
        });
    }
    let body_end = bytes.len().saturating_sub(CRC_BYTES);
    let expected = bytes
        .get(body_end..)
        .and_then(|b| <[u8; 4]>::try_from(b).ok())
        .map(u32::from_le_bytes)
        .ok_or(StateError::Truncated {
            need: (HEADER_BYTES + CRC_BYTES) as u64,
            got: bytes.len() as u64,
        })?;
    let got = protocol::codec::crc32(bytes.get(..body_end).unwrap_or_default());
    if expected != got {
        return Err(StateError::Checksum { expected, got });
    }
    if count == 0 || count > MAX_RECORDS {
        return Err(record_error(
            0,
            format!("{count} records; a state file has 1 to {MAX_RECORDS}"),
        ));
    }
    let mut r = Reader {
        bytes: bytes.get(..body_end).unwrap_or_default(),
        at: HEADER_BYTES,
    };
    let mut meta: Option<MetaJson> = None;
    let mut own = None;
    let mut maps = Vec::new();
    for index in 0..count {
        let [kind] = r.array::<1>()?;
        let len = u32::from_le_bytes(r.array()?) as usize;
        let record = r.take(len)?;
        match (index, kind) {
            (0, KIND_META) => {
                if len > MAX_META_BYTES {
                    return Err(record_error(
                        0,
                        format!("meta record of {len} bytes, more than {MAX_META_BYTES}"),
                    ));
                }
                meta = Some(serde_json::from_slice(record).map_err(|e| record_error(0, e))?);
            }
            (0, _) => return Err(record_error(0, "the first record is not the meta record")),
            (_, KIND_OWN) if own.is_none() => own = Some(map_of(index, record)?),
            (_, KIND_PEER) => maps.push(map_of(index, record)?),
            (_, other) => return Err(record_error(index, format!("unexpected kind {other}"))),
        }
    }
    if r.at != r.bytes.len() {
        return Err(StateError::Length {
            expected: r.at as u64,
            got: r.bytes.len() as u64,
        });
    }
    let meta = meta.ok_or_else(|| record_error(0, "no meta record"))?;
    meta.into_state(own, maps)
}

/// A map from its snapshot envelope, checked by the protocol's decoder.
fn map_of(index: usize, bytes: &[u8]) -> Result<MapState, StateError> {
    let message = protocol::decode(bytes).map_err(|e| record_error(index, e))?;
    let Body::Snapshot(snapshot) = message.body else {
        return Err(record_error(index, "not a snapshot"));
    };
    let mut assembler = GridAssembler::new();
    let applied = assembler
        .apply(&snapshot.grid)
        .map_err(|e| record_error(index, e))?;
    let grid = assembler
        .grid()
        .ok_or_else(|| record_error(index, "no grid"))
        .and_then(|g| convert::grid_of(g).map_err(|e| record_error(index, e)))?;
    let meta = message.header.meta;
    Ok(MapState {
        key: MapKey {
            robot: meta.sender,
            epoch: meta.map_epoch,
        },
        revision: applied.revision,
        seq: meta.seq,
        grid: Arc::new(grid),
        features: snapshot
            .features
            .as_ref()
            .map(|f| (f.grid_revision, Arc::new(convert::feature_set_of(f)))),
        // Set from the meta record's list of current maps.
        current: false,
    })
}

/// Reads the state in `dir`: `None` if there is none.
pub fn load(dir: &Path) -> Result<Option<NodeState>, StateError> {
    let path = dir.join(STATE_FILE);
    let io = |source| StateError::Io {
        path: path.clone(),
        source,
    };
    let len = match std::fs::metadata(&path) {
        Ok(m) => m.len(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io(e)),
    };
    // Refused before it is read into memory.
    if len > MAX_STATE_BYTES {
        return Err(StateError::TooLarge {
            len,
            max: MAX_STATE_BYTES,
        });
    }
    let bytes = std::fs::read(&path).map_err(io)?;
    decode(&bytes).map(Some)
}

/// Writes `state` into `dir` atomically and durably; returns the bytes written.
pub fn save(dir: &Path, state: &NodeState) -> Result<usize, StateError> {
    let bytes = encode(state)?;
    let io = |source| StateError::Io {
        path: dir.to_owned(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    fsutil::atomic_write(&dir.join(STATE_FILE), &bytes).map_err(io)?;
    Ok(bytes.len())
}

/// Resumes `node` (new, not run yet) from the state in `dir`, if there is one it can take,
/// then writes the state back at once: the streams' new positions are on disk before any
/// message goes out, so a crash before the next write cannot make the run after it reuse
/// them. Temporaries of writes a kill interrupted are removed first. A refused file is moved
/// aside (to [`REFUSED_FILE`]) and logged; the node then starts afresh with `fresh_epoch`,
/// which it has already.
pub fn resume(node: &mut Node, dir: &Path, fresh_epoch: u64, now: Now) {
    let path = dir.join(STATE_FILE);
    // A kill mid-write leaves the write's temporary file; the state file itself is whole.
    match fsutil::remove_temporaries(dir) {
        Ok(0) => {}
        Ok(n) => {
            tracing::info!(dir = %dir.display(), n, "removed temporaries of interrupted writes")
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => tracing::warn!(dir = %dir.display(), error = %e, "temporaries not removed"),
    }
    match load(dir) {
        Ok(None) => tracing::info!(path = %path.display(), "no saved state; starting afresh"),
        Ok(Some(state)) => match node.restore(state, fresh_epoch, now) {
            Ok(r) => tracing::info!(
                path = %path.display(),
                epoch = node.config().epoch,
                epoch_kept = r.epoch_kept,
                maps = r.maps,
                placed = r.placed,
                pairs = r.pairs,
                "state restored"
            ),
            Err(e) => refuse(dir, &e.to_string()),
        },
        Err(e) => refuse(dir, &e.to_string()),
    }
    match save(dir, &node.export_state()) {
        Ok(bytes) => tracing::debug!(bytes, "state written"),
        Err(e) => tracing::warn!(error = %e, "state not written"),
    }
}

fn refuse(dir: &Path, why: &str) {
    let (from, to) = (dir.join(STATE_FILE), dir.join(REFUSED_FILE));
    tracing::warn!(path = %from.display(), reason = why, "state refused; starting afresh");
    if let Err(e) = std::fs::rename(&from, &to) {
        tracing::warn!(path = %from.display(), error = %e, "refused state not moved aside");
    }
}

#[cfg(test)]
mod tests;
