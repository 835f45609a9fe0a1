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

/// Parses `.npy` bytes holding a 2-D `<f4` or `<f8` C-order array.
pub fn read_f32_2d(bytes: &[u8]) -> Result<Npy2, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated .npy header".into());
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = bytes
        .get(start..start + header_len)
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(header).map_err(|_| "non-UTF-8 .npy header")?;
    let descr = dict_value(header, "descr").ok_or("missing descr in .npy header")?;
    let fortran = dict_value(header, "fortran_order").ok_or("missing fortran_order")?;
    let shape = dict_value(header, "shape").ok_or("missing shape")?;
    if fortran.trim() != "False" {
        return Err("Fortran-order .npy arrays are not supported (save with C order)".into());
    }
    let width = match descr.trim().trim_matches(|c| c == '\'' || c == '"') {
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
    let n = dims[0] * dims[1];
    let body = &bytes[start + header_len..];
    if body.len() != n * width {
        return Err(format!(
            "data holds {} bytes, shape ({}, {}) needs {}",
            body.len(),
            dims[0],
            dims[1],
            n * width
        ));
    }
    let data = if width == 4 {
        body.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        body.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
            .collect()
    };
    Ok(Npy2 {
        rows: dims[0],
        cols: dims[1],
        data,
    })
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
