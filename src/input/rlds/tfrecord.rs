//! TFRecord framing: each record is `u64 length (LE)`, `u32 masked CRC32C of the length`, the
//! `length` data bytes, `u32 masked CRC32C of the data`. Both checksums are checked; a mask is
//! `((crc >> 15) | (crc << 17)) + 0xa282ead8` (wrapping), CRC32C the Castagnoli polynomial.

use std::io::{Read, Seek, SeekFrom};

/// The reflected Castagnoli polynomial.
const CASTAGNOLI: u32 = 0x82f6_3b78;

const fn crc_table() -> [u32; 256] {
    let mut t = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 == 1 {
                (c >> 1) ^ CASTAGNOLI
            } else {
                c >> 1
            };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
}

static TABLE: [u32; 256] = crc_table();

/// CRC32C (Castagnoli) of `data`.
pub fn crc32c(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c = TABLE[((c ^ u32::from(b)) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// TFRecord's masked CRC32C of `data`.
pub fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    // `(c >> 15) | (c << 17)`
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One record's place in its file: the byte offset of its header and its data length.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RecordAt {
    /// Byte offset of the record's length field.
    pub offset: u64,
    /// Data bytes.
    pub len: u64,
}

/// Bytes of framing around a record's data.
const FRAMING: u64 = 8 + 4 + 4;

/// Reads the record header at `offset` of a file of `file_len` bytes: its data length, with
/// the length's CRC checked and the record checked to fit the file.
fn header<R: Read>(r: &mut R, offset: u64, file_len: u64) -> Result<u64, String> {
    let mut h = [0u8; 12];
    r.read_exact(&mut h).map_err(|e| {
        format!(
            "truncated record header at byte {offset} ({} bytes left): {e}",
            file_len - offset
        )
    })?;
    let len = u64::from_le_bytes([h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7]]);
    let want = u32::from_le_bytes([h[8], h[9], h[10], h[11]]);
    if masked_crc(&h[..8]) != want {
        return Err(format!("length CRC mismatch at byte {offset}"));
    }
    let room = file_len - offset;
    if len.checked_add(FRAMING).is_none_or(|n| n > room) {
        return Err(format!(
            "record at byte {offset} says {len} data bytes but only {} follow its header (truncated)",
            room.saturating_sub(12)
        ));
    }
    Ok(len)
}

/// Every record of a TFRecord file, headers checked (length CRC, fits the file); the data
/// CRC is checked when a record is read ([`read_record`]).
pub fn scan<R: Read + Seek>(r: &mut R, file_len: u64) -> Result<Vec<RecordAt>, String> {
    let mut out = Vec::new();
    let mut offset = 0u64;
    while offset < file_len {
        r.seek(SeekFrom::Start(offset))
            .map_err(|e| format!("seeking to byte {offset}: {e}"))?;
        let len = header(r, offset, file_len).map_err(|m| format!("record {}: {m}", out.len()))?;
        out.push(RecordAt { offset, len });
        offset += len + FRAMING;
    }
    Ok(out)
}

/// The data of the record at `at`, both CRCs checked.
pub fn read_record<R: Read + Seek>(
    r: &mut R,
    at: RecordAt,
    file_len: u64,
) -> Result<Vec<u8>, String> {
    r.seek(SeekFrom::Start(at.offset))
        .map_err(|e| format!("seeking to byte {}: {e}", at.offset))?;
    let len = header(r, at.offset, file_len)?;
    if len != at.len {
        return Err(format!(
            "record at byte {} changed length ({} then {len} bytes)",
            at.offset, at.len
        ));
    }
    let n =
        usize::try_from(len).map_err(|_| format!("record at byte {} is too large", at.offset))?;
    let mut data = Vec::new();
    data.try_reserve_exact(n).map_err(|_| {
        format!(
            "cannot allocate {n} bytes for the record at byte {}",
            at.offset
        )
    })?;
    data.resize(n, 0);
    let mut crc = [0u8; 4];
    r.read_exact(&mut data)
        .and_then(|()| r.read_exact(&mut crc))
        .map_err(|e| format!("truncated record at byte {}: {e}", at.offset))?;
    if masked_crc(&data) != u32::from_le_bytes(crc) {
        return Err(format!(
            "data CRC mismatch in the record at byte {} (data bytes {}..{})",
            at.offset,
            at.offset + 12,
            at.offset + 12 + len
        ));
    }
    Ok(data)
}

/// `data` framed as one TFRecord (for tests and writers).
pub fn frame(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + FRAMING as usize);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    #[test]
    fn crc32c_known_values() {
        // RFC 3720 B.4 and the common check value.
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8a91_36aa);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62a8_ab43);
    }

    #[test]
    fn records_round_trip_and_corruption_is_refused() {
        let mut file = frame(b"hello");
        file.extend(frame(b""));
        file.extend(frame(&[7u8; 300]));
        let n = file.len() as u64;
        let at = scan(&mut Cursor::new(&file), n).unwrap();
        assert_eq!(at.iter().map(|a| a.len).collect::<Vec<_>>(), [5, 0, 300]);
        assert_eq!(
            read_record(&mut Cursor::new(&file), at[0], n).unwrap(),
            b"hello"
        );
        assert_eq!(
            read_record(&mut Cursor::new(&file), at[2], n).unwrap(),
            [7u8; 300]
        );

        let mut bad = file.clone();
        bad[13] ^= 1; // a data byte of the first record
        let e = read_record(&mut Cursor::new(&bad), at[0], n).unwrap_err();
        assert!(
            e.contains("data CRC mismatch in the record at byte 0"),
            "{e}"
        );

        let mut bad = file.clone();
        bad[0] ^= 1; // its length
        let e = scan(&mut Cursor::new(&bad), n).unwrap_err();
        assert!(e.contains("length CRC mismatch at byte 0"), "{e}");

        let cut = &file[..file.len() - 10];
        let e = scan(&mut Cursor::new(cut), cut.len() as u64).unwrap_err();
        assert!(e.contains("truncated"), "{e}");
        let cut = &file[..file.len() - 300];
        let e = scan(&mut Cursor::new(cut), cut.len() as u64).unwrap_err();
        assert!(e.contains("truncated"), "{e}");
    }

    #[test]
    fn a_huge_length_allocates_nothing() {
        let len = u64::MAX.to_le_bytes();
        let mut file = len.to_vec();
        file.extend_from_slice(&masked_crc(&len).to_le_bytes());
        let e = scan(&mut Cursor::new(&file), file.len() as u64).unwrap_err();
        assert!(e.contains("truncated"), "{e}");
    }
}
