//! Minimal `.npy` (NumPy format 1.0–3.0) reading of 2-D little-endian float32/float64 arrays in
//! C order, and writing of 2-D float32 arrays.

/// A 2-D array read from `.npy`, converted to f32.
#[derive(Debug, Clone)]
pub struct Npy2 {
    /// First dimension (e.g. image height H).
    pub rows: usize,
    /// Second dimension (e.g. image width W).
    pub cols: usize,
    /// The `rows · cols` values, row-major (C order).
    pub data: Vec<f32>,
}

/// Largest `.npy` header read, bytes (NumPy writes a few hundred).
pub const MAX_HEADER_BYTES: usize = 1 << 16;

/// The header of a 2-D `<f4`/`<f8` C-order `.npy` array.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NpyHeader {
    /// First dimension.
    pub rows: usize,
    /// Second dimension.
    pub cols: usize,
    /// Bytes per value: 4 (`<f4`) or 8 (`<f8`).
    pub value_bytes: usize,
    /// Offset of the data in the file.
    pub data_offset: usize,
    /// Bytes of data the shape needs (checked arithmetic: a shape whose product overflows is
    /// an error).
    pub data_bytes: usize,
}

/// Reads and checks the header from the start of `r` (at most [`MAX_HEADER_BYTES`] of it),
/// leaving `r` at the data.
pub fn read_header(r: &mut impl std::io::Read) -> Result<NpyHeader, String> {
    let mut prefix = [0u8; 12];
    r.read_exact(&mut prefix[..10])
        .map_err(|_| "not a .npy file (shorter than its magic)".to_string())?;
    if &prefix[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    let (header_len, start) = match prefix[6] {
        1 => (u16::from_le_bytes([prefix[8], prefix[9]]) as usize, 10),
        2 | 3 => {
            r.read_exact(&mut prefix[10..12])
                .map_err(|_| "truncated .npy header".to_string())?;
            let n = u32::from_le_bytes([prefix[8], prefix[9], prefix[10], prefix[11]]);
            (usize::try_from(n).unwrap_or(usize::MAX), 12)
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    if header_len > MAX_HEADER_BYTES {
        return Err(format!(
            "header of {header_len} bytes, larger than the {MAX_HEADER_BYTES} this reader accepts"
        ));
    }
    let mut header = vec![0u8; header_len];
    r.read_exact(&mut header)
        .map_err(|_| "truncated .npy header".to_string())?;
    let header = std::str::from_utf8(&header).map_err(|_| "non-UTF-8 .npy header")?;
    parse_header(header, start + header_len)
}

fn parse_header(header: &str, data_offset: usize) -> Result<NpyHeader, String> {
    let descr = dict_value(header, "descr").ok_or("missing descr in .npy header")?;
    let fortran = dict_value(header, "fortran_order").ok_or("missing fortran_order")?;
    let shape = dict_value(header, "shape").ok_or("missing shape")?;
    if fortran.trim() != "False" {
        return Err("Fortran-order .npy arrays are not supported (save with C order)".into());
    }
    let value_bytes = match descr.trim().trim_matches(|c| c == '\'' || c == '"') {
        "<f4" => 4,
        "<f8" => 8,
        other => {
            return Err(format!(
                "expected dtype float32 or float64 (<f4/<f8), found {other}"
            ));
        }
    };
    let dims: Vec<usize> = shape
        .trim()
        .trim_start_matches('(')
        .trim_end_matches(')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape {shape}")))
        .collect::<Result<_, _>>()?;
    if dims.len() != 2 {
        return Err(format!("expected a 2-D array, found shape {shape}"));
    }
    let data_bytes = dims[0]
        .checked_mul(dims[1])
        .and_then(|n| n.checked_mul(value_bytes))
        .ok_or_else(|| format!("shape {shape} is too large (its size overflows)"))?;
    Ok(NpyHeader {
        rows: dims[0],
        cols: dims[1],
        value_bytes,
        data_offset,
        data_bytes,
    })
}

/// Converts the data of a checked header to f32.
fn values(h: &NpyHeader, body: &[u8]) -> Result<Npy2, String> {
    if body.len() != h.data_bytes {
        return Err(format!(
            "data holds {} bytes, shape ({}, {}) needs {}",
            body.len(),
            h.rows,
            h.cols,
            h.data_bytes
        ));
    }
    let mut data = Vec::new();
    data.try_reserve_exact(h.rows * h.cols).map_err(|_| {
        format!(
            "out of memory for an array of shape ({}, {})",
            h.rows, h.cols
        )
    })?;
    if h.value_bytes == 4 {
        data.extend(
            body.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
        );
    } else {
        data.extend(
            body.chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32),
        );
    }
    Ok(Npy2 {
        rows: h.rows,
        cols: h.cols,
        data,
    })
}

/// Parses `.npy` bytes holding a 2-D `<f4` or `<f8` C-order array.
pub fn read_f32_2d(bytes: &[u8]) -> Result<Npy2, String> {
    let mut cursor = std::io::Cursor::new(bytes);
    let h = read_header(&mut cursor)?;
    values(&h, bytes.get(h.data_offset..).unwrap_or(&[]))
}

/// Reads a 2-D `<f4`/`<f8` `.npy` file of `file_len` bytes from `r`: the header first, checked
/// against `max_rows × max_cols` (the camera) and the file's length, and only then the data,
/// so a small or lying file never makes the reader allocate what its header claims.
pub fn read_f32_2d_bounded(
    r: &mut impl std::io::Read,
    file_len: u64,
    max_rows: usize,
    max_cols: usize,
) -> Result<Npy2, String> {
    let h = read_header(r)?;
    if h.rows > max_rows || h.cols > max_cols {
        return Err(format!(
            "array of shape ({}, {}) is {}x{} (WxH), larger than its camera's {max_cols}x{max_rows}; a depth .npy's shape is (H, W), here at most ({max_rows}, {max_cols}) (refused before reading it)",
            h.rows, h.cols, h.cols, h.rows
        ));
    }
    let expected = (h.data_offset as u64).saturating_add(h.data_bytes as u64);
    if file_len != expected {
        return Err(format!(
            "file holds {file_len} bytes, shape ({}, {}) needs {expected}",
            h.rows, h.cols
        ));
    }
    use std::io::Read as _;
    let mut body = Vec::new();
    body.try_reserve_exact(h.data_bytes)
        .map_err(|_| format!("out of memory reading {} bytes", h.data_bytes))?;
    r.take(h.data_bytes as u64)
        .read_to_end(&mut body)
        .map_err(|e| format!("cannot read ({e})"))?;
    values(&h, &body)
}

/// The raw text of a key's value in the header's Python dict literal.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pos = header
        .find(&format!("'{key}'"))
        .or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = &header[pos + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else {
        rest.find([',', '}'])?
    };
    Some(&rest[..end])
}

/// Encodes a 2-D float32 array as `.npy` version 1.0 bytes.
pub fn write_f32_2d(rows: usize, cols: usize, data: &[f32]) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat(total.next_multiple_of(64) - total));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + 4 * data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for x in data {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let data = [1.0f32, -2.5, 0.0, f32::NAN, 3.25, 1e-3];
        let bytes = write_f32_2d(2, 3, &data);
        assert_eq!(bytes.len() % 64, 24); // header padded to 64, then 24 bytes of data
        let a = read_f32_2d(&bytes).unwrap();
        assert_eq!((a.rows, a.cols), (2, 3));
        assert_eq!(a.data[..3], data[..3]);
        assert!(a.data[3].is_nan());
    }

    #[test]
    fn rejects_wrong_dtype_and_rank() {
        let mut bytes = write_f32_2d(2, 3, &[0.0; 6]);
        let h = String::from_utf8_lossy(&bytes).replace("<f4", "<i4");
        bytes = h.into_bytes();
        assert!(read_f32_2d(&bytes).is_err());
        assert!(read_f32_2d(b"hello").is_err());
    }
}
