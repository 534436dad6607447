//! CRC-32C (Castagnoli), the checksum of TFRecords, of teacher-cache shards and of checkpoint files:
//! one implementation for every file ogd verifies.

use std::path::Path;

const fn crc32c_table() -> [u32; 256] {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { 0x82F6_3B78 ^ (c >> 1) } else { c >> 1 };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
}

static CRC32C: [u32; 256] = crc32c_table();

/// CRC-32C of `bytes` (crc32c("123456789") = 0xE3069283).
pub fn crc32c(bytes: &[u8]) -> u32 {
    crc32c_append(0, bytes)
}

/// The CRC-32C of what `crc` was computed over followed by `bytes`: a file's checksum in pieces.
pub fn crc32c_append(crc: u32, bytes: &[u8]) -> u32 {
    let mut c = !crc;
    for &b in bytes {
        c = CRC32C[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8);
    }
    !c
}

/// Size and CRC-32C of a file, read in pieces (files can be gigabytes).
pub fn file_crc(path: &Path) -> std::io::Result<(u64, u32)> {
    use std::io::Read;
    let mut f = std::fs::File::open(path)?;
    let mut buf = vec![0u8; 8 << 20];
    let (mut n, mut crc) = (0u64, 0u32);
    loop {
        let k = f.read(&mut buf)?;
        if k == 0 {
            return Ok((n, crc));
        }
        crc = crc32c_append(crc, &buf[..k]);
        n += k as u64;
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn crc32c_check_value() {
        assert_eq!(super::crc32c(b"123456789"), 0xE306_9283);
        let (a, b) = b"123456789".split_at(4);
        assert_eq!(super::crc32c_append(super::crc32c(a), b), 0xE306_9283);
    }
}
