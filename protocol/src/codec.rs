//! Limits, the bincode configuration, compression, the checksum and bounded serde helpers.
//!
//! Everything that turns bytes from the network into values goes through here, so the limits
//! live here too. Decoding checks each length against its limit before it allocates.

use std::cell::RefCell;

use serde::de::{self, DeserializeOwned, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{DecodeError, EncodeError};

/// Cells along one side of a tile.
pub const TILE_SIZE: u32 = 64;
/// Cells in one tile (every tile on the wire is full-size; cells outside the grid are unknown).
pub const TILE_CELLS: usize = (TILE_SIZE * TILE_SIZE) as usize;
/// Longest side of a grid on the wire, in cells.
pub const MAX_GRID_SIDE: u32 = 8192;
/// Most cells in a grid on the wire (4096 x 4096, 16.8 M cells: 205 m x 205 m at 5 cm). Map
/// files may be larger; such a grid must be cropped or coarsened before it is sent.
pub const MAX_GRID_CELLS: u64 = 4096 * 4096;
/// Most tiles in one grid body: the most tiles a window of [`MAX_GRID_SIDE`] and
/// [`MAX_GRID_CELLS`] can overlap at any alignment (129 x 33 = 4257), rounded up.
pub const MAX_TILES: usize = 4352;
/// Most features in one features body.
pub const MAX_FEATURES: usize = 16_384;
/// Most links in one links body.
pub const MAX_LINKS: usize = 256;
/// Most rivals given for one link.
pub const MAX_RIVALS: usize = 16;
/// Largest body once decompressed: a keyframe of [`MAX_TILES`] tiles plus room for features
/// (20 MiB). Also the bincode decode limit.
pub const MAX_DECOMPRESSED_BYTES: usize = 20 * 1024 * 1024;
/// Largest message on the wire: an uncompressed body of [`MAX_DECOMPRESSED_BYTES`] plus header
/// and checksum.
pub const MAX_MESSAGE_BYTES: usize = MAX_DECOMPRESSED_BYTES + 1024;
/// zstd level used for bodies (level 1: about 50x on real keyframes, see the README).
pub const ZSTD_LEVEL: i32 = 1;
/// Bodies shorter than this are sent uncompressed.
pub const COMPRESS_MIN_BYTES: usize = 64;

/// The bincode configuration of every body: little-endian, varint integers, decode limit
/// [`MAX_DECOMPRESSED_BYTES`].
pub(crate) fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_DECOMPRESSED_BYTES>()
}

pub(crate) fn to_bytes<T: Serialize>(value: &T) -> Result<Vec<u8>, EncodeError> {
    bincode::serde::encode_to_vec(value, bincode_config()).map_err(|e| EncodeError::Serialize {
        detail: e.to_string(),
    })
}

/// Decodes `T` from `bytes`; returns it and the number of bytes it used.
pub(crate) fn from_bytes<T: DeserializeOwned>(bytes: &[u8]) -> Result<(T, usize), DecodeError> {
    bincode::serde::decode_from_slice(bytes, bincode_config()).map_err(|e| DecodeError::Malformed {
        detail: e.to_string(),
    })
}

/// How a body is compressed on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Compression {
    /// Stored as is (tiny bodies, or bodies zstd cannot shrink).
    None,
    /// One zstd frame with its content size.
    Zstd,
}

impl Compression {
    pub(crate) fn tag(self) -> u8 {
        match self {
            Compression::None => 0,
            Compression::Zstd => 1,
        }
    }

    pub(crate) fn from_tag(tag: u8) -> Result<Self, DecodeError> {
        match tag {
            0 => Ok(Compression::None),
            1 => Ok(Compression::Zstd),
            other => Err(DecodeError::UnknownCompression(other)),
        }
    }
}

thread_local! {
    static COMPRESSOR: RefCell<Option<zstd::bulk::Compressor<'static>>> = const { RefCell::new(None) };
    static DECOMPRESSOR: RefCell<Option<zstd::bulk::Decompressor<'static>>> = const { RefCell::new(None) };
}

/// Compresses `raw` if that pays; returns the compression used and the body bytes.
pub(crate) fn compress(raw: Vec<u8>) -> Result<(Compression, Vec<u8>), EncodeError> {
    if raw.len() < COMPRESS_MIN_BYTES {
        return Ok((Compression::None, raw));
    }
    let compressed = COMPRESSOR.with(|cell| {
        let mut slot = cell.borrow_mut();
        let compressor = match &mut *slot {
            Some(compressor) => compressor,
            empty => empty.insert(zstd::bulk::Compressor::new(ZSTD_LEVEL)?),
        };
        compressor.compress(&raw)
    });
    let compressed = compressed.map_err(|e| EncodeError::Compress {
        detail: e.to_string(),
    })?;
    if compressed.len() < raw.len() {
        Ok((Compression::Zstd, compressed))
    } else {
        Ok((Compression::None, raw))
    }
}

/// Inflates one zstd frame that must hold exactly `raw_len` bytes (`raw_len` is already checked
/// against [`MAX_DECOMPRESSED_BYTES`]). The frame's own content size must agree before anything
/// is allocated, and the output buffer is never grown past `raw_len`.
pub(crate) fn decompress(body: &[u8], raw_len: usize) -> Result<Vec<u8>, DecodeError> {
    let fail = |detail: String| DecodeError::Decompress { detail };
    match zstd::zstd_safe::get_frame_content_size(body) {
        Ok(Some(size)) if size == raw_len as u64 => {}
        Ok(Some(size)) => {
            return Err(fail(format!(
                "frame says {size} bytes, header says {raw_len}"
            )));
        }
        Ok(None) => return Err(fail("frame does not state its size".into())),
        Err(_) => return Err(fail("not a zstd frame".into())),
    }
    match zstd::zstd_safe::find_frame_compressed_size(body) {
        Ok(len) if len == body.len() => {}
        _ => return Err(fail("body is not exactly one zstd frame".into())),
    }
    let mut out = Vec::with_capacity(raw_len);
    let written = DECOMPRESSOR.with(|cell| {
        let mut slot = cell.borrow_mut();
        let decompressor = match &mut *slot {
            Some(decompressor) => decompressor,
            empty => empty.insert(zstd::bulk::Decompressor::new()?),
        };
        decompressor.decompress_to_buffer(body, &mut out)
    });
    let written = written.map_err(|e| fail(e.to_string()))?;
    if written != raw_len || out.len() != raw_len {
        return Err(fail(format!(
            "inflated to {written} bytes, expected {raw_len}"
        )));
    }
    Ok(out)
}

const CRC_TABLE: [u32; 256] = crc_table();

const fn crc_table() -> [u32; 256] {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = i as u32;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

/// CRC-32 (IEEE 802.3, as in zlib and PNG) of `bytes`: the envelope's trailing checksum.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &byte in bytes {
        crc = CRC_TABLE[((crc ^ u32::from(byte)) & 0xFF) as usize] ^ (crc >> 8);
    }
    !crc
}

/// Serde helpers for a `Vec<T>` whose decoded length is checked against `MAX` before any
/// element is read (`#[serde(deserialize_with = "bounded_vec::<_, MAX>")]`).
pub(crate) fn bounded_vec<'de, D, T, const MAX: usize>(deserializer: D) -> Result<Vec<T>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    struct BoundedVisitor<T, const MAX: usize>(std::marker::PhantomData<T>);

    impl<'de, T: Deserialize<'de>, const MAX: usize> Visitor<'de> for BoundedVisitor<T, MAX> {
        type Value = Vec<T>;

        fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "a sequence of at most {MAX} items")
        }

        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
            let hint = seq.size_hint().unwrap_or(0);
            if hint > MAX {
                return Err(de::Error::invalid_length(hint, &self));
            }
            // Cautious: a length prefix is a claim, not a promise; grow with the data.
            let mut items = Vec::with_capacity(hint.min(1024));
            while let Some(item) = seq.next_element()? {
                if items.len() >= MAX {
                    return Err(de::Error::invalid_length(MAX + 1, &self));
                }
                items.push(item);
            }
            Ok(items)
        }
    }

    deserializer.deserialize_seq(BoundedVisitor::<T, MAX>(std::marker::PhantomData))
}

/// Serde helpers for a byte blob serialized as one length-prefixed run (fast with bincode),
/// bounded by `MAX` bytes on decode.
pub(crate) mod blob {
    use super::*;

    pub(crate) fn serialize<S: Serializer>(bytes: &[u8], serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_bytes(bytes)
    }

    pub(crate) fn deserialize<'de, D, const MAX: usize>(
        deserializer: D,
    ) -> Result<Vec<u8>, D::Error>
    where
        D: Deserializer<'de>,
    {
        struct BlobVisitor<const MAX: usize>;

        impl<const MAX: usize> BlobVisitor<MAX> {
            fn check<E: de::Error>(&self, len: usize) -> Result<(), E> {
                if len > MAX {
                    Err(E::invalid_length(len, self))
                } else {
                    Ok(())
                }
            }
        }

        impl<'de, const MAX: usize> Visitor<'de> for BlobVisitor<MAX> {
            type Value = Vec<u8>;

            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "at most {MAX} bytes")
            }

            fn visit_bytes<E: de::Error>(self, bytes: &[u8]) -> Result<Vec<u8>, E> {
                self.check(bytes.len())?;
                Ok(bytes.to_vec())
            }

            fn visit_byte_buf<E: de::Error>(self, bytes: Vec<u8>) -> Result<Vec<u8>, E> {
                self.check(bytes.len())?;
                Ok(bytes)
            }

            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<u8>, A::Error> {
                self.check(seq.size_hint().unwrap_or(0))?;
                let mut bytes = Vec::new();
                while let Some(byte) = seq.next_element()? {
                    if bytes.len() >= MAX {
                        return Err(de::Error::invalid_length(MAX + 1, &self));
                    }
                    bytes.push(byte);
                }
                Ok(bytes)
            }
        }

        deserializer.deserialize_byte_buf(BlobVisitor::<MAX>)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn decompress_refuses_a_frame_that_lies_about_its_size() {
        let raw = vec![7u8; 10_000];
        let (kind, body) = compress(raw.clone()).unwrap();
        assert_eq!(kind, Compression::Zstd);
        assert_eq!(decompress(&body, raw.len()).unwrap(), raw);
        assert!(decompress(&body, raw.len() - 1).is_err());
        assert!(decompress(&body, raw.len() + 1).is_err());
        let mut two = body.clone();
        two.extend_from_slice(&body);
        assert!(decompress(&two, raw.len()).is_err());
        assert!(decompress(&body[..body.len() - 1], raw.len()).is_err());
    }
}
