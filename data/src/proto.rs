//! The protobuf wire format, by hand: enough to read and write the WOD-E2E messages without a
//! generated schema. Repeated scalars are accepted packed and unpacked; unknown fields of every wire
//! type (groups included) are skipped.

use std::fmt;

/// Why bytes are not a valid message.
#[derive(Debug, Clone, PartialEq)]
pub struct WireError {
    /// Dotted path of the field being read, e.g. "frame.context.camera_calibrations.intrinsic".
    pub field: String,
    /// Byte offset inside the record.
    pub offset: usize,
    pub message: String,
}

impl fmt::Display for WireError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "field `{}` at record byte {}: {}", self.field, self.offset, self.message)
    }
}

pub type WireResult<T> = std::result::Result<T, WireError>;

/// Wire types.
pub const VARINT: u8 = 0;
pub const I64: u8 = 1;
pub const LEN: u8 = 2;
pub const SGROUP: u8 = 3;
pub const EGROUP: u8 = 4;
pub const I32: u8 = 5;

/// A cursor over one message's bytes. `base` is the message's offset in the record, for errors.
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    base: usize,
    path: String,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8], path: &str) -> Self {
        Reader { buf, pos: 0, base: 0, path: path.to_string() }
    }

    pub fn err(&self, field: &str, message: impl Into<String>) -> WireError {
        let field = if field.is_empty() { self.path.clone() } else { format!("{}.{field}", self.path) };
        WireError { field, offset: self.base + self.pos, message: message.into() }
    }

    pub fn done(&self) -> bool {
        self.pos >= self.buf.len()
    }

    pub fn varint(&mut self, field: &str) -> WireResult<u64> {
        let mut v = 0u64;
        for i in 0..10 {
            let Some(&b) = self.buf.get(self.pos) else {
                return Err(self.err(field, "truncated varint"));
            };
            self.pos += 1;
            v |= ((b & 0x7F) as u64) << (7 * i);
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(self.err(field, "varint longer than 10 bytes"))
    }

    fn take(&mut self, n: usize, field: &str) -> WireResult<&'a [u8]> {
        if self.buf.len() - self.pos < n {
            return Err(self.err(field, format!("{n} bytes announced, {} left", self.buf.len() - self.pos)));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    /// The next (field number, wire type), or None at the end of the message.
    pub fn tag(&mut self) -> WireResult<Option<(u32, u8)>> {
        if self.done() {
            return Ok(None);
        }
        let t = self.varint("")?;
        let (number, wire) = ((t >> 3) as u32, (t & 7) as u8);
        if number == 0 {
            return Err(self.err("", "field number 0"));
        }
        Ok(Some((number, wire)))
    }

    pub fn bytes(&mut self, field: &str) -> WireResult<&'a [u8]> {
        let n = self.varint(field)? as usize;
        self.take(n, field)
    }

    /// A nested message as its own reader.
    pub fn message(&mut self, field: &str) -> WireResult<Reader<'a>> {
        let n = self.varint(field)? as usize;
        let base = self.base + self.pos;
        let buf = self.take(n, field)?;
        Ok(Reader { buf, pos: 0, base, path: format!("{}.{field}", self.path) })
    }

    pub fn string(&mut self, field: &str) -> WireResult<String> {
        let b = self.bytes(field)?;
        String::from_utf8(b.to_vec()).map_err(|_| self.err(field, "not UTF-8"))
    }

    pub fn fixed32(&mut self, field: &str) -> WireResult<u32> {
        Ok(u32::from_le_bytes(self.take(4, field)?.try_into().expect("4 bytes")))
    }

    pub fn fixed64(&mut self, field: &str) -> WireResult<u64> {
        Ok(u64::from_le_bytes(self.take(8, field)?.try_into().expect("8 bytes")))
    }

    /// Skip a field of wire type `wire` (its tag already read), groups included.
    pub fn skip(&mut self, number: u32, wire: u8) -> WireResult<()> {
        match wire {
            VARINT => self.varint("").map(|_| ()),
            I64 => self.take(8, "").map(|_| ()),
            LEN => self.bytes("").map(|_| ()),
            I32 => self.take(4, "").map(|_| ()),
            SGROUP => loop {
                match self.tag()? {
                    None => return Err(self.err("", format!("group {number} not closed"))),
                    Some((n, EGROUP)) if n == number => return Ok(()),
                    Some((n, w)) => self.skip(n, w)?,
                }
            },
            EGROUP => Err(self.err("", format!("end of group {number} without a start"))),
            w => Err(self.err("", format!("invalid wire type {w}"))),
        }
    }

    /// Append one or many floats: packed (LEN) or one unpacked (I32).
    pub fn floats(&mut self, wire: u8, field: &str, out: &mut Vec<f32>) -> WireResult<()> {
        match wire {
            I32 => out.push(f32::from_bits(self.fixed32(field)?)),
            LEN => {
                let b = self.bytes(field)?;
                if b.len() % 4 != 0 {
                    return Err(self.err(field, format!("packed floats of {} bytes", b.len())));
                }
                out.extend(b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))));
            }
            w => return Err(self.err(field, format!("wire type {w} for a float"))),
        }
        Ok(())
    }

    /// Append one or many doubles: packed (LEN) or one unpacked (I64).
    pub fn doubles(&mut self, wire: u8, field: &str, out: &mut Vec<f64>) -> WireResult<()> {
        match wire {
            I64 => out.push(f64::from_bits(self.fixed64(field)?)),
            LEN => {
                let b = self.bytes(field)?;
                if b.len() % 8 != 0 {
                    return Err(self.err(field, format!("packed doubles of {} bytes", b.len())));
                }
                out.extend(b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))));
            }
            w => return Err(self.err(field, format!("wire type {w} for a double"))),
        }
        Ok(())
    }

    /// A single varint-encoded scalar (int32/int64/enum/bool), unpacked or the last of a packed run.
    pub fn int(&mut self, wire: u8, field: &str) -> WireResult<i64> {
        match wire {
            VARINT => Ok(self.varint(field)? as i64),
            LEN => {
                let mut inner = self.message(field)?;
                let mut last = 0;
                while !inner.done() {
                    last = inner.varint(field)? as i64;
                }
                Ok(last)
            }
            w => Err(self.err(field, format!("wire type {w} for an integer"))),
        }
    }

    /// Expect `wire` for `field`.
    pub fn expect(&self, wire: u8, want: u8, field: &str) -> WireResult<()> {
        if wire == want {
            Ok(())
        } else {
            Err(self.err(field, format!("wire type {wire}, expected {want}")))
        }
    }
}

/// Writes a message. Repeated scalars are written packed, as proto3 and modern proto2 writers do for
/// `[packed = true]` fields; `unpacked_*` write the proto2 default.
#[derive(Default)]
pub struct Writer {
    pub buf: Vec<u8>,
}

impl Writer {
    pub fn varint(&mut self, mut v: u64) {
        loop {
            let b = (v & 0x7F) as u8;
            v >>= 7;
            if v == 0 {
                self.buf.push(b);
                return;
            }
            self.buf.push(b | 0x80);
        }
    }

    pub fn tag(&mut self, number: u32, wire: u8) {
        self.varint(((number as u64) << 3) | wire as u64);
    }

    pub fn bytes(&mut self, number: u32, b: &[u8]) {
        self.tag(number, LEN);
        self.varint(b.len() as u64);
        self.buf.extend_from_slice(b);
    }

    pub fn message(&mut self, number: u32, m: Writer) {
        self.bytes(number, &m.buf);
    }

    pub fn int(&mut self, number: u32, v: i64) {
        self.tag(number, VARINT);
        self.varint(v as u64);
    }

    pub fn float(&mut self, number: u32, v: f32) {
        self.tag(number, I32);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn packed_floats(&mut self, number: u32, v: &[f32]) {
        if v.is_empty() {
            return;
        }
        self.tag(number, LEN);
        self.varint(4 * v.len() as u64);
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }

    pub fn unpacked_doubles(&mut self, number: u32, v: &[f64]) {
        for x in v {
            self.tag(number, I64);
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
}
