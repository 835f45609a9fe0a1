//! `index.json`: the bank's table of contents, rebuilt from the shards present (which is how
//! partitions are merged). Built from the same function by `generate` and `viewbank index`, so
//! N partition runs plus `index` give the same bytes as one single-process run.

use super::episode_views::{self, EpisodeViews, EpisodeViewsSummary};
use super::reader::{SchemaViolation, ShardFile, read_f32s, read_tensor};
use crate::config::BankConfig;
use crate::error::{Error, Result};
use crate::perturb::PerturbPer;
use crate::schema::ShardLayout;
use crate::schema::{self, meta, tensor};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// A frame that was recorded as failed and skipped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FailedFrame {
    /// The frame's id.
    pub id: String,
    /// Its 0-based position in the manifest.
    pub frame_index: usize,
    /// `coverage` or `no geometry`.
    pub reason: String,
}

/// One shard's entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// The shard's file name, `shard-NNNNN.safetensors`.
    pub file: String,
    /// Frames it holds.
    pub frames: usize,
    /// s · frames_per_shard: the first manifest frame index its range covers.
    pub first_frame_index: usize,
    /// File size, bytes.
    pub bytes: u64,
    /// BLAKE3 of the whole file, hex (what this version writes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub blake3: Option<String>,
    /// SHA-256 of the whole file, hex (banks written before BLAKE3; `verify` still checks it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
}

/// Coverage over all kept views (fractions of the image).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CoverageSummary {
    /// Mean coverage.
    pub mean: f64,
    /// Smallest coverage.
    pub min: f64,
    /// 5th percentile, nearest-rank (the ⌈0.05·n⌉-th smallest value).
    pub p5: f64,
}

/// The contents of `index.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BankIndex {
    /// The format tag, `viewbank/1`.
    pub format: String,
    /// Version of the viewbank that wrote the index.
    pub tool_version: String,
    /// Every setting that affects the bank's bytes.
    pub config: BankConfig,
    /// Views per frame K.
    pub views: u32,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Frames in the manifest.
    pub manifest_frames: usize,
    /// Frames in the shards.
    pub frames_written: usize,
    /// Frames recorded as failed, by manifest position.
    pub failed: Vec<FailedFrame>,
    /// The shards, in order.
    pub shards: Vec<ShardEntry>,
    /// Coverage over all kept views (`None` for a bank without views).
    pub coverage: Option<CoverageSummary>,
    /// What `--perturb-per episode` kept: counts and the slots below the minimum coverage
    /// (absent for banks made per frame, so they keep their bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_views: Option<EpisodeViewsSummary>,
}

impl BankIndex {
    /// Reads `BANK/index.json` (through [`super::reader::read_index`]).
    pub fn read(bank: &Path) -> Result<BankIndex> {
        super::reader::read_index(bank)
    }

    /// The JSON bytes written to `index.json` (pretty, trailing newline).
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).unwrap_or_default();
        s.push('\n');
        s
    }

    /// Writes `BANK/index.json` atomically.
    pub fn write(&self, bank: &Path) -> Result<()> {
        let json = self.to_json();
        // An unchanged index is not rewritten, so a complete bank on a read-only mount reruns
        // (and resumes to "all kept") without an error.
        if std::fs::read(bank.join(schema::INDEX_FILE)).is_ok_and(|old| old == json.as_bytes()) {
            return Ok(());
        }
        super::write_atomic(bank, schema::INDEX_FILE, json.as_bytes())
    }
}

pub use super::dir::shards_present;

/// BLAKE3 of a shard file, hex.
pub fn file_blake3(path: &Path) -> Result<String> {
    crate::digest::file_blake3_hex(path).map_err(|msg| Error::shard_file(path, msg))
}

/// sha256 of a shard file, hex (for banks written before BLAKE3).
pub fn file_sha256(path: &Path) -> Result<String> {
    crate::digest::file_sha256_hex(path).map_err(|msg| Error::shard_file(path, msg))
}

/// Builds the index from the shards in `bank`. All shards the config implies must be present
/// unless `allow_partial`; all must share one config.
pub fn build_index(bank: &Path, allow_partial: bool) -> Result<BankIndex> {
    build_index_with_hashes(bank, allow_partial, &BTreeMap::new())
}

/// What the index takes from one shard.
struct IndexedShard {
    entry: ShardEntry,
    config: BankConfig,
    manifest_frames: usize,
    failed: Vec<FailedFrame>,
    coverage: Vec<f32>,
    /// Its `episode_views` records (`--perturb-per episode`).
    episode_views: Vec<EpisodeViews>,
    /// Its frame ids (checked distinct across the bank).
    ids: Vec<String>,
    /// `(width, height)` of its source images.
    size: Option<(u32, u32)>,
}

/// Reads shard `s` of `bank` for the index (`known`: see [`build_index_with_hashes`]).
fn index_shard(
    bank: &Path,
    s: usize,
    known: &BTreeMap<String, (u64, String)>,
) -> Result<IndexedShard> {
    let name = schema::shard_file_name(s);
    let path = bank.join(&name);
    let shard = ShardFile::open_header(&path)?;
    shard.check_format()?;
    if !shard.header.tensors.contains_key(tensor::FRAME_INDEX) {
        return Err(Error::Schema {
            violation: SchemaViolation::Missing {
                tensor: tensor::FRAME_INDEX,
            },
            path,
        });
    }
    let size = shard
        .header
        .tensors
        .get(tensor::SOURCE_IMAGE)
        .filter(|t| t.shape.len() == 4)
        .map(|t| (t.shape[2] as u32, t.shape[1] as u32));
    let config = shard.config()?;
    let (w, h) = config
        .resize
        .map_or(size.unwrap_or((0, 0)), |[w, h]| (w, h));
    shard.check_schema(&shard.dims(config.views as usize, h as usize, w as usize))?;
    let first_frame_index = shard.first_frame_index()?;
    check_frame_range(&shard, s, &config, first_frame_index)?;
    let bytes = shard.header.file_bytes;
    let blake3 = match known.get(&name) {
        Some((b, digest)) if *b == bytes => digest.clone(),
        _ => file_blake3(&path)?,
    };
    let ids = check_frame_lists(&shard)?;
    let coverage = read_f32s(&read_tensor(&shard, tensor::COVERAGE)?);
    if let Some(i) = coverage.iter().position(|c| !c.is_finite()) {
        let views = (config.views as usize).max(1);
        let ids = shard.frame_ids().unwrap_or_default();
        let frame = ids.get(i / views).map_or("?", String::as_str);
        return Err(Error::bank_layout(
            &shard.path,
            format!(
                "coverage of frame {frame} view {} is {}, expected a finite fraction",
                i % views,
                coverage[i]
            ),
        ));
    }
    Ok(IndexedShard {
        entry: ShardEntry {
            file: name,
            frames: shard.frames(),
            first_frame_index,
            bytes,
            blake3: Some(blake3),
            sha256: None,
        },
        config,
        manifest_frames: shard.manifest_frames()?,
        failed: shard.failed()?,
        coverage,
        episode_views: shard.episode_views()?.unwrap_or_default(),
        size,
        ids,
    })
}

/// The shard's per-frame metadata lists (ids, episodes, instructions) have one entry per
/// frame, and its ids are distinct.
fn check_frame_lists(shard: &ShardFile) -> Result<Vec<String>> {
    let frames = shard.frames();
    let bad = |msg: String| Err(Error::bank_layout(&shard.path, msg));
    let ids = shard.frame_ids()?;
    if ids.len() != frames {
        return bad(format!(
            "frame_ids lists {} ids for {frames} frames",
            ids.len()
        ));
    }
    for (key, list) in [
        (meta::EPISODES, shard.episodes()?),
        (meta::INSTRUCTIONS, shard.instructions()?),
    ] {
        if let Some(l) = list.filter(|l| l.len() != frames) {
            return bad(format!(
                "{key} lists {} entries for {frames} frames",
                l.len()
            ));
        }
    }
    let mut seen = std::collections::HashSet::new();
    if let Some(dup) = ids.iter().find(|id| !seen.insert(id.as_str())) {
        return bad(format!("frame id {dup} appears twice"));
    }
    Ok(ids)
}

/// A shard holds the frames its file name implies: shard s starts at manifest frame
/// s · frames_per_shard (so a shard copied or renamed over another is refused), and its
/// `frame_index` values increase strictly inside that range.
fn check_frame_range(
    shard: &ShardFile,
    s: usize,
    config: &BankConfig,
    first_frame_index: usize,
) -> Result<()> {
    let fps = config.frames_per_shard as usize;
    let start = s.saturating_mul(fps);
    let bad = |msg: String| Err(Error::bank_layout(&shard.path, msg));
    if first_frame_index != start {
        return bad(format!(
            "holds frames from {first_frame_index} on, but by its name it is shard {s} and must start at frame {start} (copied or renamed from another shard?)"
        ));
    }
    let frame_index = crate::bank::reader::read_i64s(&read_tensor(shard, tensor::FRAME_INDEX)?);
    let mut prev: Option<i64> = None;
    for (i, &fi) in frame_index.iter().enumerate() {
        let inside = usize::try_from(fi).is_ok_and(|f| (start..start + fps).contains(&f));
        if !inside || prev.is_some_and(|p| fi <= p) {
            return bad(format!(
                "frame_index[{i}] = {fi} is not increasing within [{start}, {})",
                start + fps
            ));
        }
        prev = Some(fi);
    }
    Ok(())
}

/// [`build_index`], taking the BLAKE3 of shards this process has just written (file name →
/// (bytes, blake3)) instead of reading them again; other shards are hashed from disk.
pub fn build_index_with_hashes(
    bank: &Path,
    allow_partial: bool,
    known: &BTreeMap<String, (u64, String)>,
) -> Result<BankIndex> {
    let present = shards_present(bank)?;
    if present.is_empty() {
        return Err(Error::bank_layout(
            bank,
            "no shard-NNNNN.safetensors files: not a bank (or nothing generated yet)",
        ));
    }
    let recorded = recorded_digests(bank);
    let mut shards: Vec<IndexedShard> = Vec::with_capacity(present.len());
    let mut ids: std::collections::HashMap<String, usize> = std::collections::HashMap::new();
    for &s in &present {
        let mut one = index_shard(bank, s, known)?;
        for id in std::mem::take(&mut one.ids) {
            if let Some(other) = ids.insert(id.clone(), s) {
                return Err(Error::bank_layout(
                    bank.join(&one.entry.file),
                    format!(
                        "frame id {id} is also in {}",
                        schema::shard_file_name(other)
                    ),
                ));
            }
        }
        if let Some(first) = shards.first()
            && first.config != one.config
        {
            return Err(Error::bank_layout(
                bank.join(&one.entry.file),
                format!(
                    "shard config differs from shard {} ({})",
                    present[0],
                    one.config.diff(&first.config)
                ),
            ));
        }
        shards.push(one);
    }
    let last = shards
        .last()
        .ok_or_else(|| Error::bank_layout(bank, "no shards"))?;
    let (config, manifest_frames) = (last.config.clone(), last.manifest_frames);
    check_shard_set(bank, &present, &config, manifest_frames, allow_partial)?;
    // Last, so that a more specific problem of a shard is the one reported.
    for one in shards.iter().filter(|s| !known.contains_key(&s.entry.file)) {
        check_recorded(bank, &one.entry, recorded.get(&one.entry.file))?;
    }
    let (width, height) = match config.resize {
        Some([w, h]) => (w, h),
        None => last.size.unwrap_or((0, 0)),
    };
    let coverage: Vec<f32> = shards
        .iter()
        .flat_map(|s| s.coverage.iter().copied())
        .collect();
    let episode_views = match config.perturb_per {
        PerturbPer::Frame => None,
        PerturbPer::Episode => {
            let records: Vec<(&str, &[EpisodeViews])> = shards
                .iter()
                .map(|s| (s.entry.file.as_str(), &s.episode_views[..]))
                .collect();
            Some(episode_views::summarize(&episode_views::merge(
                bank, &records,
            )?))
        }
    };
    Ok(BankIndex {
        format: schema::FORMAT.to_string(),
        tool_version: crate::TOOL_VERSION.to_string(),
        views: config.views,
        config,
        width,
        height,
        manifest_frames,
        frames_written: shards.iter().map(|s| s.entry.frames).sum(),
        failed: shards
            .iter_mut()
            .flat_map(|s| std::mem::take(&mut s.failed))
            .collect(),
        coverage: coverage_summary(&coverage),
        shards: shards.into_iter().map(|s| s.entry).collect(),
        episode_views,
    })
}

/// The shard entries of the `index.json` already in `bank`, by file name (none when there is
/// none, or it cannot be parsed at all).
fn recorded_digests(bank: &Path) -> BTreeMap<String, ShardEntry> {
    let Ok(text) = std::fs::read_to_string(bank.join(schema::INDEX_FILE)) else {
        return BTreeMap::new();
    };
    #[derive(Deserialize)]
    struct Entries {
        shards: Vec<ShardEntry>,
    }
    serde_json::from_str::<Entries>(&text)
        .map(|e| e.shards.into_iter().map(|e| (e.file.clone(), e)).collect())
        .unwrap_or_default()
}

/// A shard the index already records must still have the recorded bytes: `index` never
/// re-hashes a changed shard into trust (regenerate it instead).
fn check_recorded(bank: &Path, now: &ShardEntry, recorded: Option<&ShardEntry>) -> Result<()> {
    let Some(r) = recorded else {
        return Ok(());
    };
    let path = bank.join(&now.file);
    let (what, was, is) = match (&r.blake3, &r.sha256) {
        (Some(b3), _) => ("BLAKE3", b3.clone(), now.blake3.clone().unwrap_or_default()),
        (None, Some(sha)) => ("SHA-256", sha.clone(), file_sha256(&path)?),
        (None, None) => return Ok(()),
    };
    if was != is {
        return Err(Error::shard_file(
            &path,
            format!(
                "{what} is {is} but index.json recorded {was}: the shard changed after it was written; regenerate it (`viewbank generate` with the same flags rebuilds it) instead of indexing it"
            ),
        ));
    }
    Ok(())
}

/// Refuses missing shards (unless `allow_partial`) and shards beyond the manifest.
fn check_shard_set(
    bank: &Path,
    present: &[usize],
    config: &BankConfig,
    manifest_frames: usize,
    allow_partial: bool,
) -> Result<()> {
    let expected = ShardLayout::new(config.frames_per_shard as usize, manifest_frames).shards();
    let missing: Vec<usize> = (0..expected).filter(|s| !present.contains(s)).collect();
    if !missing.is_empty() && !allow_partial {
        let list: Vec<String> = missing
            .iter()
            .take(8)
            .map(|s| schema::shard_file_name(*s))
            .collect();
        return Err(Error::bank_layout(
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
        return Err(Error::bank_layout(
            bank,
            format!(
                "{} is beyond the {expected} shards of a {manifest_frames}-frame manifest",
                schema::shard_file_name(s)
            ),
        ));
    }
    Ok(())
}

/// Reads just the `coverage` tensor of a shard.
pub fn read_coverage(shard: &ShardFile) -> Result<Vec<f32>> {
    Ok(read_f32s(&read_tensor(shard, tensor::COVERAGE)?))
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
