//! TFRecord files: `u64 len | u32 masked_crc(len) | data | u32 masked_crc(data)`, little-endian, with
//! CRC-32C (Castagnoli). Reading checks both CRCs and reports the file and byte offset of a bad record;
//! it streams one record at a time, so memory stays bounded by the largest record.

use std::fs::File;
use std::io::{BufReader, BufWriter, ErrorKind, Read, Write};
use std::path::{Path, PathBuf};

use crate::{DataError, Result};

/// The largest record ogd accepts (a frame with 8 full-size JPEGs is a few MB).
pub const MAX_RECORD_BYTES: u64 = 1 << 30;

pub use ogd_checkpoints::crc::{crc32c, crc32c_append};

/// TFRecord's masked CRC: ((c >> 15) | (c << 17)) + 0xA282EAD8.
pub fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xA282_EAD8)
}

/// Appends records to a TFRecord stream.
pub struct TfRecordWriter<W: Write> {
    out: W,
}

impl TfRecordWriter<BufWriter<File>> {
    pub fn create(path: &Path) -> Result<Self> {
        let f = File::create(path).map_err(|e| DataError::io(path, e))?;
        Ok(TfRecordWriter { out: BufWriter::new(f) })
    }
}

impl<W: Write> TfRecordWriter<W> {
    pub fn new(out: W) -> Self {
        TfRecordWriter { out }
    }

    pub fn write(&mut self, data: &[u8]) -> std::io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc(&len).to_le_bytes())?;
        self.out.write_all(data)?;
        self.out.write_all(&masked_crc(data).to_le_bytes())
    }

    pub fn finish(mut self) -> std::io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

/// One record and where it starts.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub offset: u64,
    pub data: Vec<u8>,
}

/// Reads the records of one TFRecord stream in order.
pub struct TfRecordReader<R: Read> {
    input: R,
    file: PathBuf,
    offset: u64,
    done: bool,
}

impl TfRecordReader<BufReader<File>> {
    pub fn open(path: &Path) -> Result<Self> {
        let f = File::open(path).map_err(|e| DataError::io(path, e))?;
        Ok(TfRecordReader::new(BufReader::with_capacity(1 << 20, f), path))
    }
}

/// Read exactly `buf.len()` bytes; Ok(false) on a clean end of stream before the first byte.
fn read_full<R: Read>(r: &mut R, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

impl<R: Read> TfRecordReader<R> {
    pub fn new(input: R, file: &Path) -> Self {
        TfRecordReader { input, file: file.to_path_buf(), offset: 0, done: false }
    }

    fn corrupt(&mut self, offset: u64, what: String) -> DataError {
        DataError::Corrupt { file: self.file.clone(), offset, what }
    }

    /// The next record, `Ok(None)` at the end. After an error the reader is positioned after the
    /// bad record when its length could be trusted (so `--skip-corrupt` can go on), else at the end.
    pub fn next_record(&mut self) -> Result<Option<Record>> {
        if self.done {
            return Ok(None);
        }
        let start = self.offset;
        let mut head = [0u8; 12];
        let n = read_full(&mut self.input, &mut head).map_err(|e| DataError::io(&self.file, e))?;
        if n == 0 {
            self.done = true;
            return Ok(None);
        }
        if n < 12 {
            self.done = true;
            return Err(self.corrupt(start, format!("truncated record header ({n} of 12 bytes)")));
        }
        let len_bytes: [u8; 8] = head[..8].try_into().expect("8 bytes");
        let len = u64::from_le_bytes(len_bytes);
        let len_crc = u32::from_le_bytes(head[8..12].try_into().expect("4 bytes"));
        if masked_crc(&len_bytes) != len_crc {
            // The length cannot be trusted: nothing after it can be found again.
            self.done = true;
            return Err(self.corrupt(start, format!("length CRC mismatch (length field reads {len})")));
        }
        if len > MAX_RECORD_BYTES {
            self.done = true;
            return Err(self.corrupt(start, format!("record length {len} exceeds the limit of {MAX_RECORD_BYTES} bytes")));
        }
        let mut data = vec![0u8; len as usize];
        let got = read_full(&mut self.input, &mut data).map_err(|e| DataError::io(&self.file, e))?;
        let mut tail = [0u8; 4];
        let got_tail = if got == data.len() { read_full(&mut self.input, &mut tail).map_err(|e| DataError::io(&self.file, e))? } else { 0 };
        if got < data.len() || got_tail < 4 {
            self.done = true;
            return Err(self.corrupt(start, format!("truncated record: {len} data bytes + 4 CRC bytes expected, {} present", got + got_tail)));
        }
        self.offset = start + 12 + len + 4;
        if masked_crc(&data) != u32::from_le_bytes(tail) {
            return Err(self.corrupt(start, format!("data CRC mismatch in a record of {len} bytes")));
        }
        Ok(Some(Record { offset: start, data }))
    }
}

/// Files matching `patterns` (globs or plain paths), sorted, without duplicates.
pub fn expand_globs(patterns: &[String]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for p in patterns {
        let matches = glob::glob(p).map_err(|e| DataError::BadInput { what: format!("glob {p:?}"), message: e.to_string() })?;
        let before = files.len();
        for m in matches {
            files.push(m.map_err(|e| DataError::io(e.path(), std::io::Error::other(e.to_string())))?);
        }
        if files.len() == before {
            return Err(DataError::BadInput { what: format!("input {p:?}"), message: "matches no file".into() });
        }
    }
    files.sort();
    files.dedup();
    Ok(files)
}

/// Counts of a streaming read.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ReadStats {
    pub records: u64,
    pub corrupt: u64,
}

/// Stream every record of `files` in order into `f(file, record)`. With `skip_corrupt` a bad record is
/// logged, counted and skipped (the rest of a file whose framing is lost is skipped too); without it
/// the first bad record is the error.
pub fn for_each_record(
    files: &[PathBuf],
    skip_corrupt: bool,
    mut f: impl FnMut(&Path, Record) -> Result<()>,
) -> Result<ReadStats> {
    let mut stats = ReadStats::default();
    for file in files {
        let mut reader = TfRecordReader::open(file)?;
        loop {
            match reader.next_record() {
                Ok(Some(rec)) => {
                    stats.records += 1;
                    f(file, rec)?;
                }
                Ok(None) => break,
                Err(e @ DataError::Corrupt { .. }) if skip_corrupt => {
                    tracing::warn!("skipping: {e}");
                    stats.corrupt += 1;
                }
                Err(e) => return Err(e),
            }
        }
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_check_value() {
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
        assert_eq!(crc32c_append(crc32c(b"12345"), b"6789"), 0xE306_9283);
    }

    fn stream(records: &[&[u8]]) -> Vec<u8> {
        let mut w = TfRecordWriter::new(Vec::new());
        for r in records {
            w.write(r).unwrap();
        }
        w.finish().unwrap()
    }

    fn read_all(bytes: &[u8]) -> Vec<Result<Record>> {
        let mut r = TfRecordReader::new(bytes, Path::new("mem.tfrecord"));
        let mut out = Vec::new();
        loop {
            match r.next_record() {
                Ok(None) => break,
                x => out.push(x.map(|o| o.unwrap())),
            }
        }
        out
    }

    #[test]
    fn round_trip_with_offsets() {
        let bytes = stream(&[b"one", b"", b"three!"]);
        let recs: Vec<Record> = read_all(&bytes).into_iter().map(|r| r.unwrap()).collect();
        assert_eq!(recs.iter().map(|r| r.offset).collect::<Vec<_>>(), vec![0, 19, 35]);
        assert_eq!(recs[2].data, b"three!");
    }

    #[test]
    fn flipped_data_byte_is_reported_and_skippable() {
        let mut bytes = stream(&[b"first", b"second", b"third"]);
        bytes[19 + 12 + 2] ^= 0x40; // inside "second"
        let out = read_all(&bytes);
        assert_eq!(out.len(), 3);
        let e = out[1].as_ref().unwrap_err().to_string();
        assert!(e.contains("mem.tfrecord") && e.contains("offset 21") && e.contains("data CRC"), "{e}");
        assert_eq!(out[2].as_ref().unwrap().data, b"third");
    }

    #[test]
    fn truncated_and_bad_length() {
        let bytes = stream(&[b"first", b"second"]);
        let cut = &bytes[..bytes.len() - 3];
        let out = read_all(cut);
        assert!(out[1].as_ref().unwrap_err().to_string().contains("truncated record"), "{:?}", out[1]);
        let mut bad = bytes.clone();
        bad[21] ^= 1; // the second record's length field
        let out = read_all(&bad);
        assert_eq!(out.len(), 2);
        let e = out[1].as_ref().unwrap_err().to_string();
        assert!(e.contains("offset 21") && e.contains("length CRC"), "{e}");
    }
}
