//! The one place that opens a bank. `verify`, `inspect`, `index`, resume (in `generate`) and
//! the training crate all read through it, so a rule added here holds everywhere:
//! - [`read_index`]: `index.json`, its format checked before anything else ([`check_format`]);
//! - [`ShardFile::open_header`]: a shard's header (checked: offsets tile the data, the file
//!   has the size the header implies) and its typed metadata;
//! - [`ShardFile::schema_violations`]: the header against the schema ([`schema::TENSORS`]),
//!   as typed [`SchemaViolation`]s (`verify` collects them all, the train crate stops at the
//!   first);
//! - [`ShardData`]: a shard's bytes (read once, or memory-mapped by the caller) with typed
//!   little-endian [`TensorView`]s.

use super::episode_views::EpisodeViews;
use super::index::{BankIndex, FailedFrame};
use super::shard::{ShardHeader, TensorInfo, parse_header_bytes, read_shard_header};
use crate::config::BankConfig;
use crate::error::{Error, Result};
use crate::schema::{self, ShardDims, meta, tensor};
use std::path::{Path, PathBuf};

/// Fails unless `found` is the format this tool reads; `path` is the file that said it.
pub fn check_format(found: &str, path: &Path) -> Result<()> {
    if found == schema::FORMAT {
        Ok(())
    } else {
        Err(Error::FormatVersion {
            found: found.to_string(),
            expected: schema::FORMAT,
            path: path.to_path_buf(),
        })
    }
}

fn read_index_value(root: &Path) -> Result<(serde_json::Value, PathBuf)> {
    let path = root.join(schema::INDEX_FILE);
    // A missing index stays an I/O error (as callers expect); anything but a regular file is
    // refused before it is opened for reading.
    std::fs::metadata(&path).map_err(|e| Error::io("reading index", &path, e))?;
    let mut text = String::new();
    std::io::Read::read_to_string(
        &mut crate::fsio::open_regular(&path).map_err(|m| Error::BankIndex {
            msg: m,
            path: path.clone(),
        })?,
        &mut text,
    )
    .map_err(|e| Error::io("reading index", &path, e))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::BankIndex {
        msg: format!("bad index.json ({e})"),
        path: path.clone(),
    })?;
    Ok((value, path))
}

/// Reads `ROOT/index.json` for a reader of the bank: [`read_index_entries`], then its totals
/// against its entries and its entries against the shards present, so that a removed or
/// edited entry is refused rather than read as a smaller bank.
pub fn read_index(root: &Path) -> Result<BankIndex> {
    let index = read_index_entries(root)?;
    check_totals(&index, root, &root.join(schema::INDEX_FILE))?;
    Ok(index)
}

/// Reads `ROOT/index.json`: its `format` first (so another version says so, not a parse
/// error), then the whole index with its shard names checked — not its totals (`verify`
/// reports those among its problems).
pub fn read_index_entries(root: &Path) -> Result<BankIndex> {
    let (value, path) = read_index_value(root)?;
    let found = value.get("format").and_then(|f| f.as_str()).unwrap_or("");
    check_format(found, &path)?;
    check_statistics(&value, &path)?;
    let index: BankIndex = serde_json::from_value(value).map_err(|e| Error::BankIndex {
        msg: format!("bad index.json ({e})"),
        path: path.clone(),
    })?;
    check_shard_names(&index, &path)?;
    Ok(index)
}

/// The index's totals agree with its entries, and its entries with the shards present: a
/// removed or edited entry is refused, not read as a smaller bank. (A partial index, `index
/// --allow-partial`, lists every shard present and no others.)
fn check_totals(index: &BankIndex, root: &Path, path: &Path) -> Result<()> {
    let bad = |msg: String| {
        Err(Error::BankIndex {
            msg,
            path: path.to_path_buf(),
        })
    };
    let in_entries: usize = index.shards.iter().map(|e| e.frames).sum();
    if in_entries != index.frames_written {
        return bad(format!(
            "frames_written is {} but its shard entries hold {in_entries} frames",
            index.frames_written
        ));
    }
    let accounted = index.frames_written.saturating_add(index.failed.len());
    if accounted > index.manifest_frames {
        return bad(format!(
            "{} frames written and {} failed, more than the manifest's {}",
            index.frames_written,
            index.failed.len(),
            index.manifest_frames
        ));
    }
    let layout = schema::ShardLayout::new(
        index.config.frames_per_shard as usize,
        index.manifest_frames,
    );
    if let Some(e) = index
        .shards
        .iter()
        .find(|e| schema::parse_shard_file_name(&e.file).is_none_or(|s| s >= layout.shards()))
    {
        return bad(format!(
            "{} is beyond the {} shards of a {}-frame manifest",
            e.file,
            layout.shards(),
            index.manifest_frames
        ));
    }
    if let Ok(present) = super::dir::shards_present(root)
        && let Some(s) = present.iter().find(|&&s| {
            let name = schema::shard_file_name(s);
            !index.shards.iter().any(|e| e.file == name)
        })
    {
        return bad(format!(
            "{} is in the bank but not in index.json (an entry was removed? run `viewbank index` to rebuild it)",
            schema::shard_file_name(*s)
        ));
    }
    Ok(())
}

/// `coverage` is null (no views) or holds finite numbers: JSON has no NaN, so a writer that
/// met one wrote `null`, and serde's "invalid type: null" would not say what is wrong.
fn check_statistics(value: &serde_json::Value, path: &Path) -> Result<()> {
    let Some(cov) = value.get("coverage").filter(|c| !c.is_null()) else {
        return Ok(());
    };
    for key in ["mean", "min", "p5"] {
        let v = cov.get(key);
        if !v.and_then(|v| v.as_f64()).is_some_and(f64::is_finite) {
            return Err(Error::BankIndex {
                msg: format!(
                    "coverage.{key} is {}, expected a finite number (a NaN or infinite statistic)",
                    v.map_or("missing".to_string(), |v| v.to_string())
                ),
                path: path.to_path_buf(),
            });
        }
    }
    Ok(())
}

/// Every shard `index.json` names is a plain shard file name of the bank
/// (`shard-NNNNN.safetensors`), in increasing order: nothing outside the bank directory is
/// ever opened. (A partial index, `index --allow-partial`, may skip numbers.)
fn check_shard_names(index: &BankIndex, path: &Path) -> Result<()> {
    let mut prev: Option<usize> = None;
    for (i, entry) in index.shards.iter().enumerate() {
        let s = schema::parse_shard_file_name(&entry.file);
        if s.is_none() || s <= prev {
            return Err(Error::BankIndex {
                msg: format!(
                    "shards[{i}].file is `{}`, expected a shard file name of the bank (shard-NNNNN.safetensors, in increasing order)",
                    entry.file
                ),
                path: path.to_path_buf(),
            });
        }
        prev = s;
    }
    Ok(())
}

/// Just the config of `ROOT/index.json` (what resume compares), whatever else it holds.
pub fn read_index_config(root: &Path) -> Result<BankConfig> {
    let (value, path) = read_index_value(root)?;
    serde_json::from_value(value.get("config").cloned().unwrap_or_default()).map_err(|e| {
        Error::BankIndex {
            msg: format!("index.json has no readable config ({e})"),
            path,
        }
    })
}

pub use crate::schema::SchemaViolation;

/// A shard's checked header and typed metadata.
#[derive(Clone, Debug)]
pub struct ShardFile {
    /// The shard's path.
    pub path: PathBuf,
    /// Its parsed header.
    pub header: ShardHeader,
}

impl ShardFile {
    /// Reads and checks the header of the shard at `path` (not its data).
    pub fn open_header(path: &Path) -> Result<ShardFile> {
        Ok(ShardFile {
            path: path.to_path_buf(),
            header: read_shard_header(path)?,
        })
    }

    /// A metadata value.
    pub fn meta(&self, key: &'static str) -> Result<&str> {
        self.header
            .metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| self.meta_error(key, "is missing".into()))
    }

    fn meta_error(&self, key: &'static str, msg: String) -> Error {
        Error::ShardMetadata {
            key,
            msg,
            path: self.path.clone(),
        }
    }

    fn meta_json<T: serde::de::DeserializeOwned>(&self, key: &'static str) -> Result<T> {
        serde_json::from_str(self.meta(key)?)
            .map_err(|e| self.meta_error(key, format!("is not valid ({e})")))
    }

    fn meta_usize(&self, key: &'static str) -> Result<usize> {
        self.meta(key)?
            .parse()
            .map_err(|_| self.meta_error(key, "is not a number".into()))
    }

    /// The format tag, checked.
    pub fn check_format(&self) -> Result<()> {
        check_format(self.meta(meta::FORMAT)?, &self.path)
    }

    /// The bank config the shard was made with.
    pub fn config(&self) -> Result<BankConfig> {
        BankConfig::from_json(self.meta(meta::CONFIG)?)
            .map_err(|m| self.meta_error(meta::CONFIG, m))
    }

    /// Frames the shard holds (the length of `frame_index`; 0 when it is absent).
    pub fn frames(&self) -> usize {
        self.header
            .tensors
            .get(tensor::FRAME_INDEX)
            .and_then(|t| t.shape.first().copied())
            .unwrap_or(0)
    }

    /// `first_frame_index` metadata.
    pub fn first_frame_index(&self) -> Result<usize> {
        self.meta_usize(meta::FIRST_FRAME_INDEX)
    }

    /// `manifest_frames` metadata.
    pub fn manifest_frames(&self) -> Result<usize> {
        self.meta_usize(meta::MANIFEST_FRAMES)
    }

    /// The frames recorded as failed in this shard's range.
    pub fn failed(&self) -> Result<Vec<FailedFrame>> {
        self.meta_json(meta::FAILED)
    }

    /// What `--perturb-per episode` kept for the episodes of the shard's range (`None` for a
    /// bank made per frame).
    pub fn episode_views(&self) -> Result<Option<Vec<EpisodeViews>>> {
        match self.header.metadata.contains_key(meta::EPISODE_VIEWS) {
            true => self.meta_json(meta::EPISODE_VIEWS).map(Some),
            false => Ok(None),
        }
    }

    /// The ids of the frames written, in order.
    pub fn frame_ids(&self) -> Result<Vec<String>> {
        self.meta_json(meta::FRAME_IDS)
    }

    /// Per frame episode names (`None` when the bank has none).
    pub fn episodes(&self) -> Result<Option<Vec<Option<String>>>> {
        self.optional_list(meta::EPISODES)
    }

    /// Per frame instructions (`None` when the bank has none).
    pub fn instructions(&self) -> Result<Option<Vec<Option<String>>>> {
        self.optional_list(meta::INSTRUCTIONS)
    }

    fn optional_list(&self, key: &'static str) -> Result<Option<Vec<Option<String>>>> {
        match self.header.metadata.contains_key(key) {
            true => self.meta_json(key).map(Some),
            false => Ok(None),
        }
    }

    /// Whether the header has tensor `name`.
    pub fn has_tensor(&self, name: &str) -> bool {
        self.header.tensors.contains_key(name)
    }

    /// `(T, D)` of `actions` and `S` of `state` as the header has them.
    fn action_state_dims(&self) -> (Option<(usize, usize)>, Option<usize>) {
        let t = &self.header.tensors;
        let actions = t
            .get(tensor::ACTIONS)
            .and_then(|t| (t.shape.len() == 3).then(|| (t.shape[1], t.shape[2])));
        let state = t
            .get(tensor::STATE)
            .and_then(|t| (t.shape.len() == 2).then(|| t.shape[1]));
        (actions, state)
    }

    /// The shard's dimensions for a bank of `views` views of `height`×`width`, with its frame
    /// count and action/state sizes taken from the header.
    pub fn dims(&self, views: usize, height: usize, width: usize) -> ShardDims {
        let (actions, state) = self.action_state_dims();
        ShardDims {
            frames: self.frames(),
            views,
            height,
            width,
            actions,
            state,
            action_valid: self.header.tensors.contains_key(tensor::ACTION_VALID),
            lerobot: self.header.tensors.contains_key(tensor::LEROBOT_INDEX),
        }
    }

    /// Every way the header departs from the schema for `dims` (empty = conforms).
    pub fn schema_violations(&self, dims: &ShardDims) -> Vec<SchemaViolation> {
        let expected = schema::shard_tensors(dims);
        let mut found = Vec::new();
        for spec in &expected {
            match self.header.tensors.get(spec.name) {
                None => found.push(SchemaViolation::Missing { tensor: spec.name }),
                Some(t) if t.dtype != spec.dtype || t.shape != spec.shape => {
                    found.push(SchemaViolation::Mismatch {
                        tensor: spec.name,
                        expected_dtype: spec.dtype,
                        expected_shape: spec.shape.clone(),
                        actual_dtype: t.dtype,
                        actual_shape: t.shape.clone(),
                    })
                }
                _ => {}
            }
        }
        for name in self.header.tensors.keys() {
            if !expected.iter().any(|s| s.name == name) {
                found.push(SchemaViolation::Unexpected {
                    tensor: name.clone(),
                });
            }
        }
        found
    }

    /// [`ShardFile::schema_violations`], the first as an error.
    pub fn check_schema(&self, dims: &ShardDims) -> Result<()> {
        match self.schema_violations(dims).into_iter().next() {
            None => Ok(()),
            Some(violation) => Err(Error::Schema {
                violation,
                path: self.path.clone(),
            }),
        }
    }
}

/// A shard's bytes with its header: `B` is a `Vec<u8>` read once, or a memory map.
pub struct ShardData<B> {
    /// Header and metadata.
    pub file: ShardFile,
    /// The whole file.
    pub bytes: B,
}

impl<B: AsRef<[u8]>> ShardData<B> {
    /// Parses the header from the file's bytes (no second read).
    pub fn from_bytes(path: &Path, bytes: B) -> Result<ShardData<B>> {
        let header = parse_header_bytes(bytes.as_ref()).map_err(|m| Error::shard_file(path, m))?;
        Ok(ShardData {
            file: ShardFile {
                path: path.to_path_buf(),
                header,
            },
            bytes,
        })
    }

    /// Tensor `name`, if the shard has it.
    pub fn tensor(&self, name: &str) -> Option<TensorView<'_>> {
        let info = self.file.header.tensors.get(name)?;
        let bytes = self.file.header.tensor_bytes(self.bytes.as_ref(), name)?;
        Some(TensorView { info, bytes })
    }

    /// Tensor `name`'s bytes (empty when absent; callers check the schema first).
    pub fn tensor_bytes(&self, name: &str) -> &[u8] {
        self.tensor(name).map_or(&[], |t| t.bytes)
    }
}

/// One tensor's data in a shard, decoded on demand (little-endian).
#[derive(Clone, Copy, Debug)]
pub struct TensorView<'a> {
    /// dtype, shape and offsets.
    pub info: &'a TensorInfo,
    /// The raw data.
    pub bytes: &'a [u8],
}

impl<'a> TensorView<'a> {
    /// Frame `i`'s slab of a `[f, ...]` tensor.
    pub fn frame(&self, i: usize) -> &'a [u8] {
        let frames = self.info.shape.first().copied().unwrap_or(0).max(1);
        let per = self.bytes.len() / frames;
        self.bytes.get(i * per..(i + 1) * per).unwrap_or(&[])
    }

    /// All values as f32.
    pub fn f32s(&self) -> Vec<f32> {
        read_f32s(self.bytes)
    }

    /// All values as f64.
    pub fn f64s(&self) -> Vec<f64> {
        read_f64s(self.bytes)
    }

    /// All values as i64.
    pub fn i64s(&self) -> Vec<i64> {
        read_i64s(self.bytes)
    }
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

/// Reads just one tensor of a shard from disk (e.g. `coverage`, without the images).
pub fn read_tensor(shard: &ShardFile, name: &'static str) -> Result<Vec<u8>> {
    use std::io::{Read, Seek};
    let t = shard
        .header
        .tensors
        .get(name)
        .ok_or_else(|| Error::Schema {
            violation: SchemaViolation::Missing { tensor: name },
            path: shard.path.clone(),
        })?;
    let path = &shard.path;
    let mut f = crate::fsio::open_regular(path).map_err(|m| Error::shard_file(path, m))?;
    f.seek(std::io::SeekFrom::Start(
        shard.header.data_start + t.data_offsets.0 as u64,
    ))
    .map_err(|e| Error::io("reading shard", path, e))?;
    let mut buf = vec![0u8; t.data_offsets.1 - t.data_offsets.0];
    f.read_exact(&mut buf)
        .map_err(|e| Error::io("reading shard", path, e))?;
    Ok(buf)
}
