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
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// A tensor to write: its spec and its data as a list of byte chunks (concatenated in order).
pub struct TensorData<'a> {
    /// Name, dtype and shape.
    pub spec: TensorSpec,
    /// The data, little-endian, as chunks concatenated in order.
    pub chunks: Vec<Cow<'a, [u8]>>,
}

/// Result of writing a shard.
#[derive(Clone, Debug)]
pub struct Written {
    /// File size, bytes.
    pub bytes: u64,
    /// BLAKE3 of the file, hex.
    pub blake3: String,
}

/// Write buffer of a [`ShardStream`]: chunks of this size or larger bypass it.
const WRITE_BUFFER_BYTES: usize = 64 << 10;

/// Writes a shard to `dir/name` atomically (temporary file, sync, rename) and returns its size
/// and sha256. Each chunk is dropped as soon as it is written, so owned chunks free their memory
/// progressively.
pub fn write_shard(
    dir: &Path,
    name: &str,
    metadata: &BTreeMap<String, String>,
    tensors: Vec<TensorData<'_>>,
) -> Result<Written> {
    write_shard_unsynced(dir, name, metadata, tensors)?.commit()
}

/// [`write_shard`] without the final sync and rename: the caller [`PendingShard::commit`]s it
/// (on another thread, so that the next shard is written while this one reaches the disk).
pub fn write_shard_unsynced(
    dir: &Path,
    name: &str,
    metadata: &BTreeMap<String, String>,
    tensors: Vec<TensorData<'_>>,
) -> Result<PendingShard> {
    for t in &tensors {
        let len: usize = t.chunks.iter().map(|c| c.len()).sum();
        if len != t.spec.bytes() {
            return Err(Error::Internal(format!(
                "{}: tensor {} has {len} bytes, shape {:?} of {} needs {}",
                dir.join(name).display(),
                t.spec.name,
                t.spec.shape,
                t.spec.dtype.name(),
                t.spec.bytes()
            )));
        }
    }
    let specs: Vec<TensorSpec> = tensors.iter().map(|t| t.spec.clone()).collect();
    let mut stream = ShardStream::create(dir, name, metadata, &specs)?;
    for t in tensors {
        for c in t.chunks {
            stream.write(&c)?;
        }
    }
    stream.finish()
}

/// A shard written front to back: [`ShardStream::create`] writes the header (from the tensors'
/// specs), the caller appends the tensors' data in spec order, and [`ShardStream::finish`]
/// checks that exactly the declared bytes came. The sha256 is computed on the way. Dropped
/// before `finish`, it removes its temporary file.
pub struct ShardStream {
    w: Option<BufWriter<std::fs::File>>,
    hasher: blake3::Hasher,
    tmp: PathBuf,
    fin: PathBuf,
    /// File bytes written so far.
    pos: u64,
    data_start: u64,
    /// File bytes the header declares.
    total: u64,
}

impl ShardStream {
    /// Creates the temporary file of `dir/name` and writes the header.
    pub fn create(
        dir: &Path,
        name: &str,
        metadata: &BTreeMap<String, String>,
        specs: &[TensorSpec],
    ) -> Result<ShardStream> {
        let header = encode_header(metadata, specs);
        let fin = dir.join(name);
        // The reader's limit, checked before anything is written.
        if header.len() as u64 > MAX_HEADER_BYTES {
            return Err(Error::shard_file(
                &fin,
                format!(
                    "its header would be {} bytes, above the {MAX_HEADER_BYTES}-byte limit",
                    header.len()
                ),
            ));
        }
        let tmp = dir.join(temp_name(name));
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&tmp)
            .map_err(|e| Error::io("creating shard", &tmp, e))?;
        let data_start = 8 + header.len() as u64;
        let mut stream = ShardStream {
            w: Some(BufWriter::with_capacity(WRITE_BUFFER_BYTES, file)),
            hasher: blake3::Hasher::new(),
            tmp,
            fin,
            pos: 0,
            data_start,
            total: data_start + specs.iter().map(|s| s.bytes() as u64).sum::<u64>(),
        };
        stream.put(&(header.len() as u64).to_le_bytes())?;
        stream.put(&header)?;
        Ok(stream)
    }

    fn put(&mut self, b: &[u8]) -> Result<()> {
        let w = self.w.as_mut().ok_or_else(|| {
            Error::Internal(format!("{} was already finished", self.fin.display()))
        })?;
        // Small tensors are buffered; anything of at least the buffer's size (every image)
        // goes straight to the file instead of being copied through the buffer first.
        w.write_all(b)
            .map_err(|e| Error::io("writing shard", &self.fin, e))?;
        self.hasher.update(b);
        self.pos += b.len() as u64;
        Ok(())
    }

    /// Appends tensor data (in spec order); more than the header declares is an error.
    pub fn write(&mut self, b: &[u8]) -> Result<()> {
        if self.pos + b.len() as u64 > self.total {
            return Err(Error::Internal(format!(
                "{}: {} bytes of data past the {} the header declares",
                self.fin.display(),
                self.pos + b.len() as u64 - self.total,
                self.total - self.data_start
            )));
        }
        self.put(b)
    }

    /// Reads back `len` bytes of data already written, at `offset` from the data section's start.
    pub fn read_back(&mut self, offset: u64, len: usize) -> Result<Vec<u8>> {
        use std::io::{Seek, SeekFrom};
        let at = self.data_start + offset;
        if at + len as u64 > self.pos {
            return Err(Error::Internal(format!(
                "{}: reading back {len} bytes at {at}, only {} written",
                self.fin.display(),
                self.pos
            )));
        }
        let w = self.w.as_mut().ok_or_else(|| {
            Error::Internal(format!("{} was already finished", self.fin.display()))
        })?;
        let res = (|| -> std::io::Result<Vec<u8>> {
            w.flush()?;
            let f = w.get_mut();
            f.seek(SeekFrom::Start(at))?;
            let mut out = vec![0u8; len];
            f.read_exact(&mut out)?;
            f.seek(SeekFrom::End(0))?;
            Ok(out)
        })();
        res.map_err(|e| Error::io("reading back shard", &self.tmp, e))
    }

    /// Flushes the data and checks its size; the shard is complete but not yet durable nor under
    /// its final name.
    pub fn finish(mut self) -> Result<PendingShard> {
        if self.pos != self.total {
            return Err(Error::Internal(format!(
                "{}: {} bytes of data, the header declares {}",
                self.fin.display(),
                self.pos.saturating_sub(self.data_start),
                self.total - self.data_start
            )));
        }
        let w = self.w.take().ok_or_else(|| {
            Error::Internal(format!("{} was already finished", self.fin.display()))
        })?;
        let file = w
            .into_inner()
            .map_err(|e| Error::io("writing shard", &self.fin, e.into_error()))?;
        let hasher = std::mem::take(&mut self.hasher);
        Ok(PendingShard {
            file: Some(file),
            tmp: std::mem::take(&mut self.tmp),
            fin: std::mem::take(&mut self.fin),
            written: Written {
                bytes: self.pos,
                blake3: hasher.finalize().to_hex().to_string(),
            },
        })
    }
}

impl Drop for ShardStream {
    fn drop(&mut self) {
        // `finish` takes `tmp` when it hands the file on; otherwise (an error on the way,
        // a flush that failed with ENOSPC included) the temporary file goes.
        drop(self.w.take());
        if !self.tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// A complete shard under its temporary name. [`PendingShard::commit`] makes it durable and
/// renames it; dropped uncommitted, it removes the temporary file.
pub struct PendingShard {
    file: Option<std::fs::File>,
    tmp: PathBuf,
    fin: PathBuf,
    /// Its size and sha256.
    pub written: Written,
}

impl PendingShard {
    /// Syncs the file to disk and renames it to its final name.
    pub fn commit(mut self) -> Result<Written> {
        let res = (|| -> std::io::Result<()> {
            if let Some(f) = self.file.take() {
                f.sync_all()?;
            }
            std::fs::rename(&self.tmp, &self.fin)
        })();
        match res {
            Ok(()) => {
                self.tmp = PathBuf::new();
                Ok(self.written.clone())
            }
            Err(e) => Err(Error::io("writing shard", &self.fin, e)),
        }
    }
}

impl Drop for PendingShard {
    fn drop(&mut self) {
        if !self.tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

fn encode_header(metadata: &BTreeMap<String, String>, specs: &[TensorSpec]) -> Vec<u8> {
    // serde_json's Map is ordered by key; write the JSON by hand for a fixed tensor order.
    let mut out = String::from("{\"__metadata__\":");
    let meta: Map<String, Value> = metadata
        .iter()
        .map(|(k, v)| (k.clone(), Value::String(v.clone())))
        .collect();
    out.push_str(&Value::Object(meta).to_string());
    let mut offset = 0usize;
    for t in specs {
        let len = t.bytes();
        out.push_str(&format!(
            ",{}:{{\"dtype\":\"{}\",\"shape\":{},\"data_offsets\":[{},{}]}}",
            Value::String(t.name.to_string()),
            t.dtype.name(),
            serde_json::to_string(&t.shape).unwrap_or_default(),
            offset,
            offset + len
        ));
        offset += len;
    }
    out.push('}');
    let mut bytes = out.into_bytes();
    bytes.resize(bytes.len().next_multiple_of(8), b' ');
    bytes
}

/// One tensor's entry in a shard header.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorInfo {
    /// Element type.
    pub dtype: DType,
    /// Shape.
    pub shape: Vec<usize>,
    /// Byte range relative to the start of the data section.
    pub data_offsets: (usize, usize),
}

/// A parsed shard header.
#[derive(Clone, Debug)]
pub struct ShardHeader {
    /// Offset of the data section in the file (8 + header length).
    pub data_start: u64,
    /// `__metadata__` (string values; JSON where the schema says so).
    pub metadata: BTreeMap<String, String>,
    /// Tensors by name.
    pub tensors: BTreeMap<String, TensorInfo>,
    /// Tensor names in data order.
    pub order: Vec<String>,
    /// Size of the file in bytes.
    pub file_bytes: u64,
}

impl ShardHeader {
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
    // A regular file only: a FIFO or device under a shard's name is an error, not a hang.
    let mut f = crate::fsio::open_regular(path).map_err(|m| Error::shard_file(path, m))?;
    let file_bytes = f
        .metadata()
        .map_err(|e| Error::io("reading shard", path, e))?
        .len();
    let mut len_buf = [0u8; 8];
    f.read_exact(&mut len_buf)
        .map_err(|_| Error::shard_file(path, "truncated shard: no header length"))?;
    let n = u64::from_le_bytes(len_buf);
    check_header_length(n, file_bytes).map_err(|m| Error::shard_file(path, m))?;
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .map_err(|e| Error::io("reading shard header", path, e))?;
    parse_header(&header, 8 + n, file_bytes).map_err(|m| Error::shard_file(path, m))
}

/// Largest shard header this tool reads, bytes.
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

fn check_header_length(n: u64, file_bytes: u64) -> std::result::Result<(), String> {
    if n > MAX_HEADER_BYTES {
        return Err(format!(
            "header length {n} is above the {MAX_HEADER_BYTES}-byte limit"
        ));
    }
    if 8 + n > file_bytes {
        return Err(format!(
            "truncated or corrupt shard: header length {n} exceeds file size {file_bytes}"
        ));
    }
    Ok(())
}

/// [`read_shard_header`] from a whole file already in memory.
pub fn parse_header_bytes(file: &[u8]) -> std::result::Result<ShardHeader, String> {
    let file_bytes = file.len() as u64;
    let len: [u8; 8] = file
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .ok_or("truncated shard: no header length")?;
    let n = u64::from_le_bytes(len);
    check_header_length(n, file_bytes)?;
    parse_header(&file[8..8 + n as usize], 8 + n, file_bytes)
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

pub use super::reader::{read_f32s, read_f64s, read_i64s};
