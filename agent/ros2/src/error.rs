//! Typed errors of the crate.

use thiserror::Error;

/// A CDR payload that cannot be read (or a value CDR cannot say).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum CdrError {
    /// The payload ends before a field does.
    #[error("truncated: {need} bytes wanted at body byte {at}")]
    Truncated {
        /// Body offset of the read.
        at: usize,
        /// Bytes it needed.
        need: usize,
    },
    /// The encapsulation header is not classic CDR.
    #[error("encapsulation {0:02x?} is not classic CDR (00 00 or 00 01)")]
    BadHeader([u8; 2]),
    /// A sequence or string longer than what is left of the payload could hold.
    #[error("a length of {len} does not fit in the payload")]
    TooLong {
        /// The claimed length.
        len: u64,
    },
    /// A string that is not UTF-8, not NUL-terminated, or holds a NUL.
    #[error("bad string: {0}")]
    BadString(&'static str),
    /// Bytes left after the message, beyond alignment padding.
    #[error("{0} bytes after the end of the message")]
    Trailing(usize),
}

/// A ROS name (topic, namespace, node, frame) that rmw_zenoh could not carry.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum NameError {
    /// Empty.
    #[error("name is empty")]
    Empty,
    /// Holds something other than `[A-Za-z0-9_/~]`, or `//`, or a `/` at the end.
    #[error("{name:?} is not a valid ROS name ({why})")]
    Invalid {
        /// The name.
        name: String,
        /// Which rule it breaks.
        why: &'static str,
    },
}

/// An rmw_zenoh sample attachment that is not the 33-byte layout.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum AttachmentError {
    /// Not 33 bytes.
    #[error(
        "attachment is {0} bytes, not 33 (sequence, timestamp, GID); an rmw_zenoh older than 0.2.4 / 0.6.0?"
    )]
    Length(usize),
    /// The GID's length byte is not 16.
    #[error("attachment GID length byte is {0}, not 16")]
    GidLength(u8),
}
