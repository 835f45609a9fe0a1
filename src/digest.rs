//! Digests of bytes and files: lowercase hex, BLAKE3 (inputs, shards) and SHA-256 (banks written
//! before BLAKE3). A leaf: it imports nothing of the crate but the regular-file open.

use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::Path;

/// Bytes per read; a read that fills it is hashed with BLAKE3's rayon-parallel update.
const READ_BYTES: usize = 4 << 20;

/// Lowercase hex of bytes.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// BLAKE3 of a regular file's bytes. A full 4 MiB read is hashed with the rayon-parallel
/// update (on the calling rayon pool); the digest is the same either way.
pub fn file_blake3(path: &Path) -> Result<[u8; 32], String> {
    let mut h = blake3::Hasher::new();
    for_each_read(path, |buf, full| {
        if full {
            h.update_rayon(buf);
        } else {
            h.update(buf);
        }
    })?;
    Ok(*h.finalize().as_bytes())
}

/// [`file_blake3`] as lowercase hex.
pub fn file_blake3_hex(path: &Path) -> Result<String, String> {
    file_blake3(path).map(|d| hex(&d))
}

/// SHA-256 of a regular file's bytes, lowercase hex.
pub fn file_sha256_hex(path: &Path) -> Result<String, String> {
    let mut h = Sha256::new();
    for_each_read(path, |buf, _| h.update(buf))?;
    Ok(hex(&h.finalize()))
}

/// Feeds a regular file to `each` in reads of up to [`READ_BYTES`] (`full`: the read filled
/// the buffer).
fn for_each_read(path: &Path, mut each: impl FnMut(&[u8], bool)) -> Result<(), String> {
    let mut f = crate::fsio::open_regular(path)?;
    let mut buf = vec![0u8; READ_BYTES];
    loop {
        let n = read_full(&mut f, &mut buf).map_err(|e| format!("cannot read ({e})"))?;
        each(&buf[..n], n == READ_BYTES);
        if n < READ_BYTES {
            return Ok(());
        }
    }
}

/// Reads until `buf` is full or the file ends; the bytes read.
fn read_full(f: &mut std::fs::File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_digests_equal_the_digests_of_the_bytes_across_the_parallel_threshold() {
        let dir = tempfile::tempdir().unwrap();
        for len in [
            0,
            1,
            READ_BYTES - 1,
            READ_BYTES,
            READ_BYTES + 7,
            2 * READ_BYTES,
        ] {
            let bytes: Vec<u8> = (0..len).map(|i| (i * 31 % 251) as u8).collect();
            let p = dir.path().join(format!("f{len}"));
            std::fs::write(&p, &bytes).unwrap();
            assert_eq!(
                file_blake3_hex(&p).unwrap(),
                blake3::hash(&bytes).to_hex().to_string()
            );
            assert_eq!(file_sha256_hex(&p).unwrap(), hex(&Sha256::digest(&bytes)));
        }
    }

    #[test]
    fn a_fifo_is_refused_not_waited_on() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("fifo");
        let ok = std::process::Command::new("mkfifo")
            .arg(&p)
            .status()
            .unwrap();
        assert!(ok.success());
        assert!(file_blake3(&p).unwrap_err().contains("not a regular file"));
        assert!(file_blake3(dir.path()).unwrap_err().contains("directory"));
    }
}
