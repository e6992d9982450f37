//! OMG CDR (XCDR1), the encoding of ROS 2 messages in MCAP (`message_encoding: cdr`): a
//! 4-byte encapsulation header (`00 01` little endian, `00 00` big endian, two option
//! bytes), then the fields in order, each primitive aligned to its own size counted from
//! the end of the header; strings as a u32 length that includes the NUL, the bytes and the
//! NUL; sequences as a u32 count and the elements; fixed arrays as the elements alone.
//!
//! The reader never trusts a length: every count is checked against the bytes left before
//! anything is reserved, so a hostile message costs at most its own size.

use std::fmt;

/// Why a message does not decode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CdrError {
    /// The message ends before `what` (at byte `at`).
    Truncated { what: &'static str, at: usize },
    /// The encapsulation header is not plain CDR (e.g. XCDR2 or parameter lists).
    Encapsulation([u8; 2]),
    /// A string is not NUL-terminated UTF-8.
    BadString(&'static str),
    /// A count or value nexo cannot accept.
    Invalid(String),
}

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CdrError::Truncated { what, at } => {
                write!(f, "CDR: message ends at byte {at}, inside {what}")
            }
            CdrError::Encapsulation(h) => write!(
                f,
                "CDR: encapsulation {:02x} {:02x} is not plain CDR (00 00 or 00 01)",
                h[0], h[1]
            ),
            CdrError::BadString(what) => write!(f, "CDR: {what} is not NUL-terminated UTF-8"),
            CdrError::Invalid(s) => write!(f, "CDR: {s}"),
        }
    }
}

impl std::error::Error for CdrError {}

pub type CdrResult<T> = std::result::Result<T, CdrError>;

/// Reads the fields of one CDR message in order.
pub struct CdrReader<'a> {
    buf: &'a [u8],
    /// Offset from the start of the message (after the encapsulation header).
    pos: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header and starts at the first field.
    pub fn new(msg: &'a [u8]) -> CdrResult<CdrReader<'a>> {
        if msg.len() < 4 {
            return Err(CdrError::Truncated {
                what: "the encapsulation header",
                at: msg.len(),
            });
        }
        let little = match [msg[0], msg[1]] {
            [0, 1] => true,
            [0, 0] => false,
            h => return Err(CdrError::Encapsulation(h)),
        };
        Ok(CdrReader {
            buf: &msg[4..],
            pos: 0,
            little,
        })
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn align(&mut self, n: usize, what: &'static str) -> CdrResult<()> {
        let pad = (n - self.pos % n) % n;
        if self.remaining() < pad {
            return Err(self.truncated(what));
        }
        self.pos += pad;
        Ok(())
    }

    fn truncated(&self, what: &'static str) -> CdrError {
        CdrError::Truncated {
            what,
            at: self.pos + 4,
        }
    }

    fn take(&mut self, n: usize, what: &'static str) -> CdrResult<&'a [u8]> {
        if self.remaining() < n {
            return Err(self.truncated(what));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn fixed<const N: usize>(&mut self, what: &'static str) -> CdrResult<[u8; N]> {
        self.align(N, what)?;
        let mut b = [0u8; N];
        b.copy_from_slice(self.take(N, what)?);
        if !self.little {
            b.reverse();
        }
        Ok(b)
    }

    pub fn u8(&mut self, what: &'static str) -> CdrResult<u8> {
        Ok(self.take(1, what)?[0])
    }

    pub fn bool(&mut self, what: &'static str) -> CdrResult<bool> {
        match self.u8(what)? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(CdrError::Invalid(format!("{what}: bool byte {v}"))),
        }
    }

    pub fn u32(&mut self, what: &'static str) -> CdrResult<u32> {
        Ok(u32::from_le_bytes(self.fixed::<4>(what)?))
    }

    pub fn i32(&mut self, what: &'static str) -> CdrResult<i32> {
        Ok(i32::from_le_bytes(self.fixed::<4>(what)?))
    }

    pub fn f64(&mut self, what: &'static str) -> CdrResult<f64> {
        Ok(f64::from_le_bytes(self.fixed::<8>(what)?))
    }

    /// A string (u32 length with the NUL, bytes, NUL).
    pub fn string(&mut self, what: &'static str) -> CdrResult<&'a str> {
        let n = self.u32(what)? as usize;
        if n == 0 {
            // Some writers encode the empty string as length 0 without a NUL.
            return Ok("");
        }
        let b = self.take(n, what)?;
        let (last, body) = b.split_last().ok_or(CdrError::BadString(what))?;
        if *last != 0 {
            return Err(CdrError::BadString(what));
        }
        std::str::from_utf8(body).map_err(|_| CdrError::BadString(what))
    }

    /// A sequence count, checked against the bytes left for elements of `elem` bytes each.
    pub fn count(&mut self, what: &'static str, elem: usize) -> CdrResult<usize> {
        let n = self.u32(what)? as usize;
        if n.saturating_mul(elem.max(1)) > self.remaining() {
            return Err(CdrError::Invalid(format!(
                "{what}: {n} elements do not fit in the {} bytes left",
                self.remaining()
            )));
        }
        Ok(n)
    }

    /// A `uint8[]`, borrowed.
    pub fn bytes(&mut self, what: &'static str) -> CdrResult<&'a [u8]> {
        let n = self.count(what, 1)?;
        self.take(n, what)
    }

    /// A `float64[]`.
    pub fn f64_seq(&mut self, what: &'static str) -> CdrResult<Vec<f64>> {
        let n = self.count(what, 8)?;
        (0..n).map(|_| self.f64(what)).collect()
    }

    /// A `float64[N]`.
    pub fn f64_array<const N: usize>(&mut self, what: &'static str) -> CdrResult<[f64; N]> {
        let mut a = [0.0; N];
        for v in &mut a {
            *v = self.f64(what)?;
        }
        Ok(a)
    }
}

/// Writes one CDR message, little endian.
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    pub fn new() -> CdrWriter {
        CdrWriter::with_capacity(64)
    }

    pub fn with_capacity(n: usize) -> CdrWriter {
        let mut buf = Vec::with_capacity(n + 4);
        buf.extend_from_slice(&[0, 1, 0, 0]);
        CdrWriter { buf }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn bool(&mut self, v: bool) {
        self.buf.push(v as u8);
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
    }

    /// A `uint8[]` of f32 values (little endian), as 32FC1 image data.
    pub fn f32_bytes(&mut self, v: &[f32]) {
        self.u32((v.len() * 4) as u32);
        if cfg!(target_endian = "little") {
            self.buf.extend_from_slice(bytemuck::cast_slice(v));
        } else {
            self.buf.reserve(v.len() * 4);
            for x in v {
                self.buf.extend_from_slice(&x.to_le_bytes());
            }
        }
    }

    pub fn f64_seq(&mut self, v: &[f64]) {
        self.u32(v.len() as u32);
        for &x in v {
            self.f64(x);
        }
    }

    pub fn f64_array(&mut self, v: &[f64]) {
        for &x in v {
            self.f64(x);
        }
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_alignment() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.f64(1.5);
        w.string("base_link");
        w.bool(true);
        w.u32(42);
        w.f64_seq(&[1.0, -2.0]);
        let msg = w.finish();
        // u8 at 0, f64 aligned to 8.
        assert_eq!(&msg[4 + 8..4 + 16], &1.5f64.to_le_bytes());
        let mut r = CdrReader::new(&msg).unwrap();
        assert_eq!(r.u8("a").unwrap(), 7);
        assert_eq!(r.f64("b").unwrap(), 1.5);
        assert_eq!(r.string("c").unwrap(), "base_link");
        assert!(r.bool("d").unwrap());
        assert_eq!(r.u32("e").unwrap(), 42);
        assert_eq!(r.f64_seq("f").unwrap(), vec![1.0, -2.0]);
        assert_eq!(r.remaining(), 0);
        assert!(matches!(r.u8("g"), Err(CdrError::Truncated { .. })));
    }

    #[test]
    fn big_endian_and_hostile_counts() {
        // Big endian u32 = 1 then a string.
        let msg = [0u8, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 2, b'x', 0];
        let mut r = CdrReader::new(&msg).unwrap();
        assert_eq!(r.u32("n").unwrap(), 1);
        assert_eq!(r.string("s").unwrap(), "x");
        // A sequence that claims 2^32-1 elements is refused before anything is reserved.
        let msg = [0u8, 1, 0, 0, 0xff, 0xff, 0xff, 0xff];
        let mut r = CdrReader::new(&msg).unwrap();
        assert!(matches!(r.f64_seq("d"), Err(CdrError::Invalid(_))));
        assert!(matches!(
            CdrReader::new(&[0, 3, 0, 0]),
            Err(CdrError::Encapsulation([0, 3]))
        ));
        // A string without its NUL.
        let msg = [0u8, 1, 0, 0, 1, 0, 0, 0, b'x'];
        let mut r = CdrReader::new(&msg).unwrap();
        assert!(matches!(r.string("s"), Err(CdrError::BadString("s"))));
    }
}
