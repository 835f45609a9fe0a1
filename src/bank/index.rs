//! `index.json`: the bank's table of contents, rebuilt from the shards present (which is how
//! partitions are merged). Built from the same function by `generate` and `viewbank index`, so
//! N partition runs plus `index` give the same bytes as one single-process run.

use super::shard::{read_f32s, read_shard_header};
use crate::config::BankConfig;
use crate::error::{Error, Result};
use crate::schema::{self, meta, tensor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

/// A frame that was recorded as failed and skipped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FailedFrame {
    pub id: String,
    pub frame_index: usize,
    /// `coverage` or `no geometry`.
    pub reason: String,
}

/// One shard's entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    pub file: String,
    pub frames: usize,
    pub first_frame_index: usize,
    pub bytes: u64,
    pub sha256: String,
}

/// Coverage over all kept views (fractions of the image).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CoverageSummary {
    pub mean: f64,
    pub min: f64,
    /// 5th percentile, nearest-rank (the ⌈0.05·n⌉-th smallest value).
    pub p5: f64,
}

/// The contents of `index.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BankIndex {
    pub format: String,
    pub tool_version: String,
    pub config: BankConfig,
    pub views: u32,
    pub width: u32,
    pub height: u32,
    pub manifest_frames: usize,
    pub frames_written: usize,
    pub failed: Vec<FailedFrame>,
    pub shards: Vec<ShardEntry>,
    pub coverage: Option<CoverageSummary>,
}

impl BankIndex {
    /// Reads `BANK/index.json`.
    pub fn read(bank: &Path) -> Result<BankIndex> {
        let path = bank.join(schema::INDEX_FILE);
        let text =
            std::fs::read_to_string(&path).map_err(|e| Error::io("reading index", &path, e))?;
        let idx: BankIndex = serde_json::from_str(&text)
            .map_err(|e| Error::bank(&path, format!("bad index.json ({e})")))?;
        if idx.format != schema::FORMAT {
            return Err(Error::bank(
                &path,
                format!(
                    "format is `{}`, this tool reads `{}`",
                    idx.format,
                    schema::FORMAT
                ),
            ));
        }
        Ok(idx)
    }

    /// The JSON bytes written to `index.json` (pretty, trailing newline).
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).unwrap_or_default();
        s.push('\n');
        s
    }

    /// Writes `BANK/index.json` atomically.
    pub fn write(&self, bank: &Path) -> Result<()> {
        super::write_atomic(bank, schema::INDEX_FILE, self.to_json().as_bytes())
    }
}

/// Shard numbers present in `bank` (sorted).
pub fn shards_present(bank: &Path) -> Result<Vec<usize>> {
    let mut found = Vec::new();
    let rd = std::fs::read_dir(bank).map_err(|e| Error::io("listing bank", bank, e))?;
    for entry in rd {
        let entry = entry.map_err(|e| Error::io("listing bank", bank, e))?;
        if let Some(s) = entry
            .file_name()
            .to_str()
            .and_then(schema::parse_shard_file_name)
        {
            found.push(s);
        }
    }
    found.sort_unstable();
    Ok(found)
}

/// sha256 of a file, hex.
pub fn file_sha256(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io("opening", path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .map_err(|e| Error::io("reading", path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(crate::dataset::hex(&h.finalize()))
}

/// Builds the index from the shards in `bank`. All shards the config implies must be present
/// unless `allow_partial`; all must share one config.
pub fn build_index(bank: &Path, allow_partial: bool) -> Result<BankIndex> {
    build_index_with_hashes(bank, allow_partial, &BTreeMap::new())
}

/// [`build_index`], taking the sha256 of shards this process has just written (file name →
/// (bytes, sha256)) instead of reading them again; other shards are hashed from disk.
pub fn build_index_with_hashes(
    bank: &Path,
    allow_partial: bool,
    known: &BTreeMap<String, (u64, String)>,
) -> Result<BankIndex> {
    let present = shards_present(bank)?;
    if present.is_empty() {
        return Err(Error::bank(
            bank,
            "no shard-NNNNN.safetensors files: not a bank (or nothing generated yet)",
        ));
    }
    let mut config: Option<BankConfig> = None;
    let mut manifest_frames = 0usize;
    let (mut width, mut height) = (0u32, 0u32);
    let mut shards = Vec::new();
    let mut failed = Vec::new();
    let mut coverage_all: Vec<f32> = Vec::new();
    for &s in &present {
        let name = schema::shard_file_name(s);
        let path = bank.join(&name);
        let header = read_shard_header(&path)?;
        let fmt = header.meta(&path, meta::FORMAT)?;
        if fmt != schema::FORMAT {
            return Err(Error::bank(
                &path,
                format!("format is `{fmt}`, expected `{}`", schema::FORMAT),
            ));
        }
        let cfg = BankConfig::from_json(header.meta(&path, meta::CONFIG)?)
            .map_err(|m| Error::bank(&path, m))?;
        match &config {
            None => config = Some(cfg),
            Some(c) if *c != cfg => {
                return Err(Error::bank(
                    &path,
                    format!(
                        "shard config differs from shard {} ({})",
                        present[0],
                        cfg.diff(c)
                    ),
                ));
            }
            _ => {}
        }
        let parse_usize = |key: &str| -> Result<usize> {
            header
                .meta(&path, key)?
                .parse()
                .map_err(|_| Error::bank(&path, format!("metadata `{key}` is not a number")))
        };
        manifest_frames = parse_usize(meta::MANIFEST_FRAMES)?;
        let first = parse_usize(meta::FIRST_FRAME_INDEX)?;
        let mut shard_failed: Vec<FailedFrame> =
            serde_json::from_str(header.meta(&path, meta::FAILED)?).map_err(|e| {
                Error::bank(
                    &path,
                    format!("metadata `failed` is not a list of failures ({e})"),
                )
            })?;
        failed.append(&mut shard_failed);
        let frames = header
            .tensors
            .get(tensor::FRAME_INDEX)
            .map(|t| t.shape.first().copied().unwrap_or(0))
            .ok_or_else(|| Error::bank(&path, "shard lacks `frame_index`"))?;
        if let Some(t) = header.tensors.get(tensor::SOURCE_IMAGE)
            && t.shape.len() == 4
        {
            height = t.shape[1] as u32;
            width = t.shape[2] as u32;
        }
        coverage_all.extend(read_coverage(&path, &header)?);
        shards.push(ShardEntry {
            file: name.clone(),
            frames,
            first_frame_index: first,
            bytes: header.file_bytes,
            sha256: match known.get(&name) {
                Some((bytes, sha)) if *bytes == header.file_bytes => sha.clone(),
                _ => file_sha256(&path)?,
            },
        });
    }
    let config = config.ok_or_else(|| Error::bank(bank, "no shards"))?;
    if let Some([w, h]) = config.resize {
        width = w;
        height = h;
    }
    let expected = manifest_frames.div_ceil(config.frames_per_shard as usize);
    let missing: Vec<usize> = (0..expected).filter(|s| !present.contains(s)).collect();
    if !missing.is_empty() && !allow_partial {
        let list: Vec<String> = missing
            .iter()
            .take(8)
            .map(|s| schema::shard_file_name(*s))
            .collect();
        return Err(Error::bank(
            bank,
            format!(
                "bank incomplete: {} of {expected} shards missing ({}{}); run the remaining partitions first",
                missing.len(),
                list.join(", "),
                if missing.len() > 8 { ", ..." } else { "" }
            ),
        ));
    }
    if let Some(&s) = present.iter().find(|&&s| s >= expected) {
        return Err(Error::bank(
            bank,
            format!(
                "{} is beyond the {expected} shards of a {manifest_frames}-frame manifest",
                schema::shard_file_name(s)
            ),
        ));
    }
    Ok(BankIndex {
        format: schema::FORMAT.to_string(),
        tool_version: crate::TOOL_VERSION.to_string(),
        views: config.views,
        config,
        width,
        height,
        manifest_frames,
        frames_written: shards.iter().map(|s| s.frames).sum(),
        failed,
        shards,
        coverage: coverage_summary(&coverage_all),
    })
}

/// Reads just the `coverage` tensor of a shard.
pub fn read_coverage(path: &Path, header: &super::ShardHeader) -> Result<Vec<f32>> {
    use std::io::Seek;
    let cov = header
        .tensors
        .get(tensor::COVERAGE)
        .ok_or_else(|| Error::bank(path, "shard lacks `coverage`"))?;
    let mut f = std::fs::File::open(path).map_err(|e| Error::io("opening shard", path, e))?;
    f.seek(std::io::SeekFrom::Start(
        header.data_start + cov.data_offsets.0 as u64,
    ))
    .map_err(|e| Error::io("reading shard", path, e))?;
    let mut buf = vec![0u8; cov.data_offsets.1 - cov.data_offsets.0];
    f.read_exact(&mut buf)
        .map_err(|e| Error::io("reading shard", path, e))?;
    Ok(read_f32s(&buf))
}

/// Mean, min and nearest-rank 5th percentile.
pub fn coverage_summary(values: &[f32]) -> Option<CoverageSummary> {
    if values.is_empty() {
        return None;
    }
    let mut v: Vec<f64> = values.iter().map(|&x| f64::from(x)).collect();
    v.sort_by(f64::total_cmp);
    let rank = ((0.05 * v.len() as f64).ceil() as usize).clamp(1, v.len());
    Some(CoverageSummary {
        mean: v.iter().sum::<f64>() / v.len() as f64,
        min: v[0],
        p5: v[rank - 1],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentile() {
        let v: Vec<f32> = (1..=100).map(|i| i as f32 / 100.0).collect();
        let s = coverage_summary(&v).unwrap();
        assert_eq!(s.p5, f64::from(0.05f32));
        assert_eq!(s.min, f64::from(0.01f32));
        assert!(coverage_summary(&[]).is_none());
        assert_eq!(coverage_summary(&[0.7]).unwrap().p5, f64::from(0.7f32));
    }
}
