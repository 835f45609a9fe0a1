//! Writing and reading safetensors shards.
//!
//! The writer emits the safetensors layout itself (8-byte little-endian header length, JSON
//! header padded with spaces to a multiple of 8, then the tensor data) so that the bytes are
//! fully determined: `__metadata__` first with its keys sorted, then the tensors in
//! [`crate::schema::shard_tensors`] order, data contiguous in that order.

use super::temp_name;
use crate::error::{Error, Result};
use crate::schema::{DType, TensorSpec};
use serde_json::{Map, Value};
use sha2::{Digest, Sha256};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{BufWriter, Read, Write};
use std::path::Path;

/// A tensor to write: its spec and its data as a list of byte chunks (concatenated in order).
pub struct TensorData<'a> {
    pub spec: TensorSpec,
    pub chunks: Vec<Cow<'a, [u8]>>,
}

/// Result of writing a shard.
#[derive(Clone, Debug)]
pub struct Written {
    pub bytes: u64,
    pub sha256: String,
}

/// Write buffer of [`write_shard`]: chunks of this size or larger bypass it.
const WRITE_BUFFER_BYTES: usize = 64 << 10;

/// Writes a shard to `dir/name` atomically and returns its size and sha256. Each chunk is
/// dropped as soon as it is written, so owned chunks free their memory progressively.
pub fn write_shard(
    dir: &Path,
    name: &str,
    metadata: &BTreeMap<String, String>,
    tensors: Vec<TensorData<'_>>,
) -> Result<Written> {
    let header = encode_header(metadata, &tensors).map_err(|m| Error::bank(dir.join(name), m))?;
    let tmp = dir.join(temp_name(name));
    let fin = dir.join(name);
    let res = (|| -> std::io::Result<Written> {
        let file = std::fs::File::create(&tmp)?;
        let mut hasher = Sha256::new();
        let mut total = 0u64;
        // Small tensors are buffered; anything of at least the buffer's size (every image)
        // goes straight to the file instead of being copied through the buffer first.
        let mut w = BufWriter::with_capacity(WRITE_BUFFER_BYTES, file);
        let mut put = |w: &mut BufWriter<std::fs::File>, b: &[u8]| -> std::io::Result<()> {
            hasher.update(b);
            total += b.len() as u64;
            w.write_all(b)
        };
        put(&mut w, &(header.len() as u64).to_le_bytes())?;
        put(&mut w, &header)?;
        for t in tensors {
            for c in t.chunks {
                put(&mut w, &c)?;
            }
        }
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&tmp, &fin)?;
        Ok(Written {
            bytes: total,
            sha256: crate::dataset::hex(&hasher.finalize()),
        })
    })();
    res.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io("writing shard", fin, e)
    })
}

fn encode_header(
    metadata: &BTreeMap<String, String>,
    tensors: &[TensorData<'_>],
) -> std::result::Result<Vec<u8>, String> {
    // serde_json's Map is ordered by key; write the JSON by hand for a fixed tensor order.
    let mut out = String::from("{\"__metadata__\":");
    let meta: Map<String, Value> = metadata
        .iter()
        .map(|(k, v)| (k.clone(), Value::String(v.clone())))
        .collect();
    out.push_str(&Value::Object(meta).to_string());
    let mut offset = 0usize;
    for t in tensors {
        let len: usize = t.chunks.iter().map(|c| c.len()).sum();
        if len != t.spec.bytes() {
            return Err(format!(
                "tensor {} has {len} bytes, shape {:?} of {} needs {}",
                t.spec.name,
                t.spec.shape,
                t.spec.dtype.name(),
                t.spec.bytes()
            ));
        }
        out.push_str(&format!(
            ",{}:{{\"dtype\":\"{}\",\"shape\":{},\"data_offsets\":[{},{}]}}",
            Value::String(t.spec.name.to_string()),
            t.spec.dtype.name(),
            serde_json::to_string(&t.spec.shape).unwrap_or_default(),
            offset,
            offset + len
        ));
        offset += len;
    }
    out.push('}');
    let mut bytes = out.into_bytes();
    bytes.resize(bytes.len().next_multiple_of(8), b' ');
    Ok(bytes)
}

/// One tensor's entry in a shard header.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorInfo {
    pub dtype: DType,
    pub shape: Vec<usize>,
    /// Byte range relative to the start of the data section.
    pub data_offsets: (usize, usize),
}

/// A parsed shard header.
#[derive(Clone, Debug)]
pub struct ShardHeader {
    /// Offset of the data section in the file (8 + header length).
    pub data_start: u64,
    pub metadata: BTreeMap<String, String>,
    pub tensors: BTreeMap<String, TensorInfo>,
    /// Tensor names in data order.
    pub order: Vec<String>,
    /// Size of the file in bytes.
    pub file_bytes: u64,
}

impl ShardHeader {
    /// A metadata value, or a bank error naming the missing key.
    pub fn meta(&self, path: &Path, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| Error::bank(path, format!("shard metadata lacks `{key}`")))
    }

    /// The bytes of a tensor from the file's full contents.
    pub fn tensor_bytes<'a>(&self, file: &'a [u8], name: &str) -> Option<&'a [u8]> {
        let t = self.tensors.get(name)?;
        let start = self.data_start as usize + t.data_offsets.0;
        let end = self.data_start as usize + t.data_offsets.1;
        file.get(start..end)
    }
}

/// Reads and checks a shard's header (without reading the data): the header must be valid JSON,
/// every tensor's offsets must match its shape and dtype, tensors must tile the data section,
/// and the file must have exactly the size the header implies (so a truncated file is caught).
pub fn read_shard_header(path: &Path) -> Result<ShardHeader> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io("opening shard", path, e))?;
    let file_bytes = f
        .metadata()
        .map_err(|e| Error::io("reading shard", path, e))?
        .len();
    let mut len_buf = [0u8; 8];
    f.read_exact(&mut len_buf)
        .map_err(|_| Error::bank(path, "truncated shard: no header length"))?;
    let n = u64::from_le_bytes(len_buf);
    if n > 100_000_000 || 8 + n > file_bytes {
        return Err(Error::bank(
            path,
            format!("truncated or corrupt shard: header length {n} exceeds file size {file_bytes}"),
        ));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .map_err(|e| Error::io("reading shard header", path, e))?;
    parse_header(&header, 8 + n, file_bytes).map_err(|m| Error::bank(path, m))
}

fn parse_header(
    header: &[u8],
    data_start: u64,
    file_bytes: u64,
) -> std::result::Result<ShardHeader, String> {
    let v: Value =
        serde_json::from_slice(header).map_err(|e| format!("bad shard header JSON ({e})"))?;
    let obj = v.as_object().ok_or("shard header is not a JSON object")?;
    let mut metadata = BTreeMap::new();
    let mut tensors = BTreeMap::new();
    let mut ranges = Vec::new();
    for (name, entry) in obj {
        if name == "__metadata__" {
            let m = entry.as_object().ok_or("__metadata__ is not an object")?;
            for (k, v) in m {
                let s = v
                    .as_str()
                    .ok_or_else(|| format!("metadata `{k}` is not a string"))?;
                metadata.insert(k.clone(), s.to_owned());
            }
            continue;
        }
        let dtype_name = entry
            .get("dtype")
            .and_then(Value::as_str)
            .ok_or_else(|| format!("tensor {name}: no dtype"))?;
        let dtype = DType::from_name(dtype_name)
            .ok_or_else(|| format!("tensor {name}: unsupported dtype {dtype_name}"))?;
        let shape: Vec<usize> = entry
            .get("shape")
            .and_then(Value::as_array)
            .ok_or_else(|| format!("tensor {name}: no shape"))?
            .iter()
            .map(|d| {
                d.as_u64()
                    .map(|d| d as usize)
                    .ok_or_else(|| format!("tensor {name}: bad shape"))
            })
            .collect::<std::result::Result<_, _>>()?;
        let offs = entry
            .get("data_offsets")
            .and_then(Value::as_array)
            .filter(|a| a.len() == 2)
            .and_then(|a| Some((a[0].as_u64()? as usize, a[1].as_u64()? as usize)))
            .ok_or_else(|| format!("tensor {name}: bad data_offsets"))?;
        let need = shape.iter().product::<usize>() * dtype.size();
        if offs.1 < offs.0 || offs.1 - offs.0 != need {
            return Err(format!(
                "tensor {name}: data_offsets {offs:?} do not match shape {shape:?} of {dtype_name}"
            ));
        }
        ranges.push((offs, name.clone()));
        tensors.insert(
            name.clone(),
            TensorInfo {
                dtype,
                shape,
                data_offsets: offs,
            },
        );
    }
    ranges.sort();
    let mut end = 0;
    for ((a, b), name) in &ranges {
        if *a != end {
            return Err(format!(
                "tensor {name}: data does not start where the previous tensor ends"
            ));
        }
        end = *b;
    }
    if data_start + end as u64 != file_bytes {
        return Err(format!(
            "truncated or corrupt shard: header describes {} bytes, file has {file_bytes}",
            data_start + end as u64
        ));
    }
    Ok(ShardHeader {
        data_start,
        metadata,
        tensors,
        order: ranges.into_iter().map(|(_, n)| n).collect(),
        file_bytes,
    })
}

/// Little-endian bytes of f64 values.
pub fn f64_bytes(values: impl IntoIterator<Item = f64>) -> Vec<u8> {
    values.into_iter().flat_map(f64::to_le_bytes).collect()
}

/// Little-endian bytes of f32 values.
pub fn f32_bytes(values: impl IntoIterator<Item = f32>) -> Vec<u8> {
    values.into_iter().flat_map(f32::to_le_bytes).collect()
}

/// Decodes little-endian f32 values.
pub fn read_f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Decodes little-endian f64 values.
pub fn read_f64s(bytes: &[u8]) -> Vec<f64> {
    bytes
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect()
}

/// Decodes little-endian i64 values.
pub fn read_i64s(bytes: &[u8]) -> Vec<i64> {
    bytes
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect()
}
