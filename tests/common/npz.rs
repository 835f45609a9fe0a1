//! Reading the `.npz` files the LeRobot fixture script writes (`np.savez_compressed`): every
//! array as f64 values with its shape. Only little-endian C-order `u1`, `i8`, `f4`, `f8`.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

/// One array: shape and values (converted to f64).
#[derive(Clone, Debug)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl Array {
    /// The values as bytes (for `u1` images).
    pub fn u8s(&self) -> Vec<u8> {
        self.data.iter().map(|&x| x as u8).collect()
    }
}

fn header_value<'a>(header: &'a str, key: &str) -> &'a str {
    let at = header.find(&format!("'{key}'")).expect("npy header key") + key.len() + 3;
    let rest = header[at..].trim_start_matches([':', ' ']);
    if rest.starts_with('(') {
        &rest[..=rest.find(')').unwrap()]
    } else {
        rest.split([',', '}']).next().unwrap().trim()
    }
}

fn parse_npy(bytes: &[u8]) -> Array {
    assert_eq!(&bytes[..6], b"\x93NUMPY");
    let (len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        _ => (
            u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize,
            12,
        ),
    };
    let header = std::str::from_utf8(&bytes[start..start + len]).unwrap();
    assert_eq!(header_value(header, "fortran_order"), "False");
    let descr = header_value(header, "descr").trim_matches('\'').to_string();
    let shape: Vec<usize> = header_value(header, "shape")
        .trim_matches(['(', ')'])
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse().unwrap())
        .collect();
    let body = &bytes[start + len..];
    let data: Vec<f64> = match descr.as_str() {
        "|u1" | "<u1" => body.iter().map(|&b| f64::from(b)).collect(),
        "<u2" => body
            .chunks_exact(2)
            .map(|c| f64::from(u16::from_le_bytes(c.try_into().unwrap())))
            .collect(),
        "<i8" => body
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        "<f4" => body
            .chunks_exact(4)
            .map(|c| f64::from(f32::from_le_bytes(c.try_into().unwrap())))
            .collect(),
        "<f8" => body
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        d => panic!("unsupported npy dtype {d}"),
    };
    assert_eq!(
        data.len(),
        shape.iter().product::<usize>(),
        "{descr} {shape:?}"
    );
    Array { shape, data }
}

/// Every array of an `.npz`, by name (without `.npy`).
pub fn read_npz(path: &Path) -> BTreeMap<String, Array> {
    let file = std::fs::File::open(path).unwrap();
    let mut zip = zip::ZipArchive::new(file).unwrap();
    let mut out = BTreeMap::new();
    for i in 0..zip.len() {
        let mut entry = zip.by_index(i).unwrap();
        let name = entry.name().unwrap().trim_end_matches(".npy").to_string();
        let mut bytes = Vec::new();
        entry.read_to_end(&mut bytes).unwrap();
        out.insert(name, parse_npy(&bytes));
    }
    out
}
