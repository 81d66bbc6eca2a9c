//! A small CDR (OMG XCDR1 "plain CDR", the ROS 2 `rmw` wire format) encoder and decoder.
//!
//! Layout: a 4-byte encapsulation header (`00 01 00 00` = CDR little-endian, `00 00 00 00` =
//! CDR big-endian; the last two bytes are options and ignored), then the fields in declaration
//! order. Every primitive of size `n` is aligned to a multiple of `n` **relative to the end of
//! the header** (so an `f64` after a `u32` at body offset 0 starts at body offset 8). Strings are
//! a `u32` length counting the terminating NUL, the bytes and the NUL; sequences are a `u32`
//! element count followed by the elements (each aligned as its own type).
//!
//! The decoder never panics and never allocates from a length field alone: every count is
//! checked against the bytes that remain before anything is reserved. The encoder always writes
//! little-endian; the decoder reads both byte orders.

/// A CDR decoding failure, with the body offset where it happened.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    /// The buffer is shorter than the 4-byte encapsulation header.
    #[error("CDR buffer of {0} bytes is shorter than the 4-byte encapsulation header")]
    NoHeader(usize),
    /// An encapsulation kind other than plain CDR (LE/BE).
    #[error("unsupported CDR encapsulation kind 0x{0:02x}{1:02x} (only plain CDR_LE/CDR_BE)")]
    Encapsulation(u8, u8),
    /// The data ended inside a field.
    #[error("CDR data ends at body offset {offset} while reading {what} ({need} more bytes needed)")]
    Eof {
        /// Body offset of the read.
        offset: usize,
        /// What was being read.
        what: &'static str,
        /// Bytes needed.
        need: usize,
    },
    /// A length field that cannot fit in the remaining data.
    #[error("CDR {what} length {len} at body offset {offset} exceeds the {remaining} bytes left")]
    Length {
        /// What was being read.
        what: &'static str,
        /// The length read.
        len: u64,
        /// Body offset of the length field.
        offset: usize,
        /// Bytes remaining after it.
        remaining: usize,
    },
    /// A string that is not UTF-8 or lacks its NUL terminator.
    #[error("CDR string at body offset {offset}: {reason}")]
    BadString {
        /// Body offset of the string.
        offset: usize,
        /// What is wrong.
        reason: &'static str,
    },
}

/// Reads CDR fields in order from a message buffer (header included).
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    /// Starts reading `data`, which begins with the encapsulation header.
    pub fn new(data: &'a [u8]) -> Result<CdrReader<'a>, CdrError> {
        if data.len() < 4 {
            return Err(CdrError::NoHeader(data.len()));
        }
        let little = match (data[0], data[1]) {
            (0, 1) => true,
            (0, 0) => false,
            (a, b) => return Err(CdrError::Encapsulation(a, b)),
        };
        Ok(CdrReader { body: &data[4..], pos: 0, little })
    }

    /// Current body offset (after the header).
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Bytes left after the current position.
    pub fn remaining(&self) -> usize {
        self.body.len().saturating_sub(self.pos)
    }

    fn align(&mut self, n: usize, what: &'static str) -> Result<(), CdrError> {
        let pad = (n - self.pos % n) % n;
        if self.remaining() < pad {
            return Err(CdrError::Eof { offset: self.pos, what, need: pad - self.remaining() });
        }
        self.pos += pad;
        Ok(())
    }

    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], CdrError> {
        if self.remaining() < n {
            return Err(CdrError::Eof { offset: self.pos, what, need: n - self.remaining() });
        }
        let s = &self.body[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn fixed<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], CdrError> {
        self.align(N, what)?;
        let s = self.take(N, what)?;
        let mut b = [0u8; N];
        b.copy_from_slice(s);
        if !self.little {
            b.reverse();
        }
        Ok(b)
    }

    /// An `uint8` / `byte` / `char`.
    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1, "uint8")?[0])
    }

    /// A `bool` (any non-zero byte is true).
    pub fn bool(&mut self) -> Result<bool, CdrError> {
        Ok(self.u8()? != 0)
    }

    /// An `uint32`.
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.fixed::<4>("uint32")?))
    }

    /// An `int32`.
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.fixed::<4>("int32")?))
    }

    /// A `float32`.
    pub fn f32(&mut self) -> Result<f32, CdrError> {
        Ok(f32::from_le_bytes(self.fixed::<4>("float32")?))
    }

    /// A `float64`.
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.fixed::<8>("float64")?))
    }

    /// A sequence length, checked against the remaining bytes for elements of `elem_size` bytes
    /// (so a corrupt count can never cause a large allocation).
    pub fn seq_len(&mut self, what: &'static str, elem_size: usize) -> Result<usize, CdrError> {
        let offset = self.pos;
        let n = self.u32()? as usize;
        let remaining = self.remaining();
        // For 8-byte elements up to 4 bytes of alignment padding precede the first element.
        let slack = if elem_size > 4 { 4 } else { 0 };
        if n.saturating_mul(elem_size.max(1)) > remaining + slack {
            return Err(CdrError::Length { what, len: n as u64, offset, remaining });
        }
        Ok(n)
    }

    /// A `string` (length with NUL, bytes, NUL). A length of 0 is accepted as the empty string,
    /// as some serializers write it.
    pub fn string(&mut self) -> Result<String, CdrError> {
        let offset = self.pos;
        let n = self.seq_len("string", 1)?;
        if n == 0 {
            return Ok(String::new());
        }
        let bytes = self.take(n, "string")?;
        let (text, nul) = bytes.split_at(n - 1);
        if nul != [0] {
            return Err(CdrError::BadString { offset, reason: "missing NUL terminator" });
        }
        String::from_utf8(text.to_vec()).map_err(|_| CdrError::BadString { offset, reason: "not valid UTF-8" })
    }

    /// A `uint8[]` (borrowed).
    pub fn bytes(&mut self) -> Result<&'a [u8], CdrError> {
        let n = self.seq_len("uint8[]", 1)?;
        self.take(n, "uint8[]")
    }

    /// A `float64[]`.
    pub fn f64_seq(&mut self) -> Result<Vec<f64>, CdrError> {
        let n = self.seq_len("float64[]", 8)?;
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            v.push(self.f64()?);
        }
        Ok(v)
    }

    /// A `string[]`.
    pub fn string_seq(&mut self) -> Result<Vec<String>, CdrError> {
        // Each string needs at least its 4-byte length.
        let n = self.seq_len("string[]", 4)?;
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            v.push(self.string()?);
        }
        Ok(v)
    }
}

/// Writes CDR fields (little-endian, with the encapsulation header).
#[derive(Debug, Clone)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        CdrWriter::new()
    }
}

impl CdrWriter {
    /// A writer holding just the `CDR_LE` header.
    pub fn new() -> CdrWriter {
        CdrWriter { buf: vec![0, 1, 0, 0] }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    /// An `uint8`.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    /// An `uint32`.
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// An `int32`.
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A `float64`.
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn len_u32(&mut self, n: usize) {
        // Lengths above u32::MAX cannot be expressed in CDR; such messages are far beyond any
        // MCAP record a recorder writes, so saturate (the reader then rejects the message).
        self.u32(u32::try_from(n).unwrap_or(u32::MAX));
    }

    /// A `string`.
    pub fn string(&mut self, s: &str) {
        self.len_u32(s.len() + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// A `uint8[]`.
    pub fn bytes(&mut self, b: &[u8]) {
        self.len_u32(b.len());
        self.buf.extend_from_slice(b);
    }

    /// A `float64[]`.
    pub fn f64_seq(&mut self, v: &[f64]) {
        self.len_u32(v.len());
        for &x in v {
            self.f64(x);
        }
    }

    /// A `string[]`.
    pub fn string_seq(&mut self, v: &[String]) {
        self.len_u32(v.len());
        for s in v {
            self.string(s);
        }
    }

    /// The encoded message.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_is_relative_to_the_body() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.f64(1.5);
        w.string("ab");
        w.f64_seq(&[2.0, -3.0]);
        let b = w.finish();
        // header(4) u8(1) pad(7) f64(8) len(4) "ab\0"(3) pad(1) len(4) pad(4) 2×f64(16)
        assert_eq!(b.len(), 4 + 1 + 7 + 8 + 4 + 3 + 1 + 4 + 4 + 16);
        let mut r = CdrReader::new(&b).expect("header");
        assert_eq!(r.u8(), Ok(7));
        assert_eq!(r.f64(), Ok(1.5));
        assert_eq!(r.string().as_deref(), Ok("ab"));
        assert_eq!(r.f64_seq(), Ok(vec![2.0, -3.0]));
        assert_eq!(r.remaining(), 0);
    }

    #[test]
    fn big_endian_is_read() {
        let data = [0u8, 0, 0, 0, 0, 0, 0, 5];
        let mut r = CdrReader::new(&data).expect("header");
        assert_eq!(r.u32(), Ok(5));
    }

    #[test]
    fn corrupt_lengths_are_rejected_without_allocating() {
        let mut data = vec![0u8, 1, 0, 0];
        data.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(CdrReader::new(&data).expect("h").f64_seq(), Err(CdrError::Length { .. })));
        assert!(matches!(CdrReader::new(&data).expect("h").string(), Err(CdrError::Length { .. })));
        assert!(matches!(CdrReader::new(&data).expect("h").string_seq(), Err(CdrError::Length { .. })));
        assert!(matches!(CdrReader::new(&[0, 1]), Err(CdrError::NoHeader(2))));
        assert!(matches!(CdrReader::new(&[0, 7, 0, 0]), Err(CdrError::Encapsulation(0, 7))));
        let no_nul = [0u8, 1, 0, 0, 2, 0, 0, 0, b'a', b'b'];
        assert!(matches!(CdrReader::new(&no_nul).expect("h").string(), Err(CdrError::BadString { .. })));
        assert!(matches!(CdrReader::new(&[0, 1, 0, 0, 1]).expect("h").u32(), Err(CdrError::Eof { .. })));
    }
}
