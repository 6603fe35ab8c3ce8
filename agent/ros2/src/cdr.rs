//! Classic CDR (XCDR1, what ROS 2 middlewares put on the wire), written and read with bounds.
//!
//! A payload starts with a 4-byte encapsulation header (`00 01 00 00` little endian, `00 00 00
//! 00` big endian); alignment counts from the byte after it. Primitives align to their own size
//! (an `f64` to 8). A string is a `u32` length that counts its terminating NUL, the bytes, then
//! the NUL. A sequence is a `u32` count, then its elements.
//!
//! [`CdrReader`] trusts no length: before a sequence is allocated its count times the smallest
//! wire size of one element must fit in what is left of the payload, so a claimed count of
//! 2^32 − 1 costs one comparison, not 4 GiB (see the tests).

use crate::error::CdrError;

/// The encapsulation header of little-endian classic CDR, the one ROS 2 sends.
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// The encapsulation header of big-endian classic CDR (accepted on decode).
pub const CDR_BE: [u8; 4] = [0x00, 0x00, 0x00, 0x00];

/// Bytes of padding a writer may leave after the last field, which a reader accepts.
const MAX_TRAILING_PADDING: usize = 3;

/// Writes little-endian classic CDR after the encapsulation header.
#[derive(Debug, Clone)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    /// A writer holding only the header.
    pub fn new() -> Self {
        Self::with_capacity(64)
    }

    /// A writer with room for `bytes` of body (a caller that knows the size, e.g. a grid).
    pub fn with_capacity(bytes: usize) -> Self {
        let mut buf = Vec::with_capacity(bytes.saturating_add(CDR_LE.len()));
        buf.extend_from_slice(&CDR_LE);
        Self { buf }
    }

    fn align(&mut self, to: usize) {
        let body = self.buf.len() - CDR_LE.len();
        let pad = (to - body % to) % to;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    /// An `int8`.
    pub fn i8(&mut self, v: i8) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A `uint8`.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    /// An `int32`.
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A `uint32`.
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A `float32`.
    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A `float64`.
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A sequence's count. Fails for more than `u32::MAX` elements, which CDR cannot say.
    pub fn len(&mut self, n: usize) -> Result<(), CdrError> {
        let n = u32::try_from(n).map_err(|_| CdrError::TooLong { len: n as u64 })?;
        self.u32(n);
        Ok(())
    }

    /// A `string` (UTF-8, no NUL inside).
    pub fn string(&mut self, s: &str) -> Result<(), CdrError> {
        if s.as_bytes().contains(&0) {
            return Err(CdrError::BadString("a NUL inside"));
        }
        self.len(s.len() + 1)?;
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
        Ok(())
    }

    /// An `int8[]` (count, then the bytes).
    pub fn i8_seq(&mut self, values: &[i8]) -> Result<(), CdrError> {
        self.len(values.len())?;
        self.buf.extend(values.iter().map(|v| v.to_le_bytes()[0]));
        Ok(())
    }

    /// The payload: header and body.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Reads classic CDR, either endianness, never past its slice.
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    body: &'a [u8],
    at: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    /// A reader over a payload; checks its encapsulation header.
    pub fn new(payload: &'a [u8]) -> Result<Self, CdrError> {
        let (header, body) = payload
            .split_at_checked(CDR_LE.len())
            .ok_or(CdrError::Truncated { at: 0, need: 4 })?;
        // The options bytes (2 and 3) carry padding hints some writers set; they do not
        // change how the body reads.
        let little = match [header[0], header[1]] {
            [0x00, 0x01] => true,
            [0x00, 0x00] => false,
            kind => return Err(CdrError::BadHeader(kind)),
        };
        Ok(Self {
            body,
            at: 0,
            little,
        })
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.body.len() - self.at
    }

    /// Checks nothing but padding is left.
    pub fn finish(self) -> Result<(), CdrError> {
        match self.remaining() {
            n if n <= MAX_TRAILING_PADDING => Ok(()),
            n => Err(CdrError::Trailing(n)),
        }
    }

    fn align(&mut self, to: usize) -> Result<(), CdrError> {
        let pad = (to - self.at % to) % to;
        self.take(pad).map(|_| ())
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&end| end <= self.body.len())
            .ok_or(CdrError::Truncated {
                at: self.at,
                need: n,
            })?;
        let bytes = &self.body[self.at..end];
        self.at = end;
        Ok(bytes)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        self.align(N)?;
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        if !self.little {
            out.reverse();
        }
        Ok(out)
    }

    /// An `int8`.
    pub fn i8(&mut self) -> Result<i8, CdrError> {
        Ok(i8::from_le_bytes(self.array::<1>()?))
    }

    /// A `uint8`.
    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.array::<1>()?[0])
    }

    /// An `int32`.
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.array()?))
    }

    /// A `uint32`.
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    /// A `float32`.
    pub fn f32(&mut self) -> Result<f32, CdrError> {
        Ok(f32::from_le_bytes(self.array()?))
    }

    /// A `float64`.
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.array()?))
    }

    /// A sequence's count, checked against what is left: `min_element_bytes` is the smallest
    /// wire size of one element (at least 1), so the count can never promise more elements
    /// than the payload could hold.
    pub fn len(&mut self, min_element_bytes: usize) -> Result<usize, CdrError> {
        let n = self.u32()? as usize;
        let need = n.checked_mul(min_element_bytes.max(1));
        if need.is_none_or(|need| need > self.remaining()) {
            return Err(CdrError::TooLong { len: n as u64 });
        }
        Ok(n)
    }

    /// A `string`: UTF-8, ended by its NUL.
    pub fn string(&mut self) -> Result<String, CdrError> {
        let n = self.len(1)?;
        if n == 0 {
            // Some writers send an empty string as length 0 (no NUL).
            return Ok(String::new());
        }
        let bytes = self.take(n)?;
        let (text, nul) = bytes.split_at(n - 1);
        if nul != [0] {
            return Err(CdrError::BadString("no terminating NUL"));
        }
        if text.contains(&0) {
            return Err(CdrError::BadString("a NUL inside"));
        }
        let text = std::str::from_utf8(text).map_err(|_| CdrError::BadString("not UTF-8"))?;
        Ok(text.to_owned())
    }

    /// An `int8[]`.
    pub fn i8_seq(&mut self) -> Result<Vec<i8>, CdrError> {
        let n = self.len(1)?;
        Ok(self
            .take(n)?
            .iter()
            .map(|b| i8::from_le_bytes([*b]))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_counts_from_after_the_header() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.f64(1.5);
        let bytes = w.finish();
        // Header, one byte, seven of padding, eight of double.
        assert_eq!(bytes.len(), 4 + 1 + 7 + 8);
        assert_eq!(&bytes[..5], &[0, 1, 0, 0, 7]);
        let mut r = CdrReader::new(&bytes).unwrap();
        assert_eq!(r.u8().unwrap(), 7);
        assert_eq!(r.f64().unwrap(), 1.5);
        r.finish().unwrap();
    }

    #[test]
    fn a_sequence_of_four_billion_is_refused_before_any_allocation() {
        let mut bytes = CDR_LE.to_vec();
        bytes.extend_from_slice(&u32::MAX.to_le_bytes());
        bytes.extend_from_slice(&[0; 16]);
        let mut r = CdrReader::new(&bytes).unwrap();
        assert_eq!(
            r.i8_seq(),
            Err(CdrError::TooLong {
                len: u64::from(u32::MAX)
            })
        );
        let mut r = CdrReader::new(&bytes).unwrap();
        assert!(matches!(r.string(), Err(CdrError::TooLong { .. })));
        let mut r = CdrReader::new(&bytes).unwrap();
        assert!(matches!(r.len(48), Err(CdrError::TooLong { .. })));
    }

    #[test]
    fn strings_need_their_nul_and_utf8() {
        let mut w = CdrWriter::new();
        w.string("map").unwrap();
        let good = w.finish();
        assert_eq!(&good[4..], &[4, 0, 0, 0, b'm', b'a', b'p', 0]);
        assert_eq!(CdrReader::new(&good).unwrap().string().unwrap(), "map");
        let mut no_nul = good.clone();
        no_nul[11] = b'x';
        assert_eq!(
            CdrReader::new(&no_nul).unwrap().string(),
            Err(CdrError::BadString("no terminating NUL"))
        );
        let mut bad_utf8 = good;
        bad_utf8[8] = 0xff;
        assert_eq!(
            CdrReader::new(&bad_utf8).unwrap().string(),
            Err(CdrError::BadString("not UTF-8"))
        );
        assert!(CdrWriter::new().string("a\0b").is_err());
    }

    #[test]
    fn big_endian_reads_too_and_unknown_headers_are_refused() {
        let bytes = [0, 0, 0, 0, 0, 0, 0, 5];
        assert_eq!(CdrReader::new(&bytes).unwrap().u32().unwrap(), 5);
        assert_eq!(
            CdrReader::new(&[0, 2, 0, 0]).unwrap_err(),
            CdrError::BadHeader([0, 2])
        );
        assert!(matches!(
            CdrReader::new(&[0, 1]),
            Err(CdrError::Truncated { .. })
        ));
    }

    #[test]
    fn trailing_bytes_beyond_padding_are_refused() {
        let mut bytes = CDR_LE.to_vec();
        bytes.extend_from_slice(&[1, 0, 0, 0, 9, 9, 9, 9]);
        let mut r = CdrReader::new(&bytes).unwrap();
        r.u32().unwrap();
        assert_eq!(r.finish(), Err(CdrError::Trailing(4)));
    }
}
