//! `viewbank replace-views`: a copy of a bank whose synthesized views are images rendered
//! elsewhere at the same poses (a simulator, a ground-truth renderer: the "oracle" bank of
//! docs/EVIDENCE.md), so that what a better renderer would give can be measured with
//! everything else — frames, sampled `cam_k_from_cam`, actions, state — held fixed.
//!
//! The images come from a directory `FROM/<frame id>/view-<k>.png` (k = 0 … K−1, every view of
//! every written frame): RGB (or grey, or RGBA with the alpha dropped) PNG/JPEG, either of the
//! bank's size or any larger size of the same aspect ratio (`w · H = h · W`), which is resized
//! with the same filter `generate --resize` applies to source images (docs/FORMAT.md). A
//! replacement view is a complete image: every mask pixel is 1 and every coverage 1.0. All
//! other tensors and the shard metadata are copied; the config gains `replaced_views`
//! (`{"blake3": …}`, the BLAKE3 of every replacement file's name and bytes in bank order), so a
//! replaced bank never passes for a generated one and `generate` will not resume into it.
//!
//! Nothing half-written: the new bank is built in a temporary directory next to `--out` and
//! renamed to it when complete (index included); any error removes it.

use crate::bank::reader::ShardData;
use crate::bank::shard::{TensorData, write_shard};
use crate::bank::{BankIndex, ShardEntry};
use crate::config::{BankConfig, ReplacedViews};
use crate::error::{Error, Result};
use crate::imageio::{Rgb8, read_rgb, resize_rgb};
use crate::progress::Progress;
use crate::schema::{TensorSpec, meta, tensor, tensor_def};
use rayon::prelude::*;
use std::borrow::Cow;
use std::path::{Path, PathBuf};

/// What [`replace_views`] did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ReplaceSummary {
    /// The new bank.
    pub out: PathBuf,
    /// Shards written.
    pub shards: usize,
    /// Frames written.
    pub frames: usize,
    /// Views replaced (frames × views).
    pub views: usize,
    /// Replacement images that were resized to the bank's size.
    pub resized: usize,
    /// The recorded digest of the replacement files.
    pub blake3: String,
}

/// The file holding view `k` of frame `frame_id` under `from`.
pub fn view_path(from: &Path, frame_id: &str, k: usize) -> PathBuf {
    from.join(frame_id).join(format!("view-{k}.png"))
}

/// Writes a copy of `bank` at `out` (absent or an empty directory) with its views replaced by
/// the images under `from` (see the module doc). The source bank must be complete and is not
/// changed.
pub fn replace_views(
    bank: &Path,
    from: &Path,
    out: &Path,
    progress: &dyn Progress,
) -> Result<ReplaceSummary> {
    crate::fsio::check_new_dir(out)?;
    let index = crate::bank::read_index(bank)?;
    if index.config.replaced_views.is_some() {
        return Err(Error::bank_layout(
            bank.join("index.json"),
            "its views are already replaced (config replaced_views); replace the views of the bank it was made from",
        ));
    }
    if !from.is_dir() {
        return Err(Error::Config(format!(
            "--from {}: not a directory (expected FROM/<frame id>/view-<k>.png)",
            from.display()
        )));
    }
    // Every file is read and checked (and hashed) before anything is written.
    let digest = digest_files(bank, &index, from)?;
    let mut config = index.config.clone();
    config.replaced_views = Some(ReplacedViews {
        blake3: digest.clone(),
    });
    let tmp = crate::fsio::temp_dir_next_to(out, "replace-views");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| Error::io("removing", &tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io("creating", &tmp, e))?;
    progress.start(index.frames_written as u64);
    let written = write_all(bank, &index, from, &config, &tmp, progress).and_then(|resized| {
        let new_index = crate::bank::index::build_index(&tmp, false)?;
        new_index.write(&tmp)?;
        if out.is_dir() {
            std::fs::remove_dir(out).map_err(|e| Error::io("replacing", out, e))?;
        }
        std::fs::rename(&tmp, out).map_err(|e| Error::io("renaming into", out, e))?;
        Ok((resized, new_index))
    });
    progress.finish();
    let (resized, new_index) = match written {
        Ok(w) => w,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    Ok(ReplaceSummary {
        out: out.to_path_buf(),
        shards: new_index.shards.len(),
        frames: new_index.frames_written,
        views: new_index.frames_written * index.views as usize,
        resized,
        blake3: digest,
    })
}

/// The frame ids of a shard of `bank`.
fn shard_ids(bank: &Path, entry: &ShardEntry) -> Result<Vec<String>> {
    crate::bank::reader::ShardFile::open_header(&bank.join(&entry.file))?.frame_ids()
}

/// BLAKE3 over every replacement file in bank order (each missing file is an error naming it).
fn digest_files(bank: &Path, index: &BankIndex, from: &Path) -> Result<String> {
    let mut hasher = blake3::Hasher::new();
    let k = index.views as usize;
    for entry in &index.shards {
        for id in shard_ids(bank, entry)? {
            for v in 0..k {
                let path = view_path(from, &id, v);
                let bytes = std::fs::read(&path).map_err(|e| Error::Frame {
                    frame_id: id.clone(),
                    msg: format!(
                        "view {v}: {e} (every view of every written frame needs an image)"
                    ),
                    path: path.clone(),
                })?;
                let rel = path.strip_prefix(from).unwrap_or(&path).to_string_lossy();
                for part in [rel.as_bytes(), bytes.as_slice()] {
                    hasher.update(&(part.len() as u64).to_le_bytes());
                    hasher.update(part);
                }
            }
        }
    }
    Ok(hasher.finalize().to_hex().to_string())
}

/// Writes every shard of `bank` into `dir` with its views replaced; returns how many images
/// were resized.
fn write_all(
    bank: &Path,
    index: &BankIndex,
    from: &Path,
    config: &BankConfig,
    dir: &Path,
    progress: &dyn Progress,
) -> Result<usize> {
    let mut resized = 0;
    for entry in &index.shards {
        let path = bank.join(&entry.file);
        let bytes = std::fs::read(&path).map_err(|e| Error::io("reading", &path, e))?;
        let shard = ShardData::from_bytes(&path, bytes)?;
        let (w, h, k) = (index.width, index.height, index.views as usize);
        shard
            .file
            .check_schema(&shard.file.dims(k, h as usize, w as usize))?;
        let ids = shard.file.frame_ids()?;
        let loaded: Vec<(Vec<u8>, bool)> = ids
            .par_iter()
            .flat_map_iter(|id| (0..k).map(move |v| (id, v)))
            .map(|(id, v)| load_view(&view_path(from, id, v), id, v, w, h))
            .collect::<Result<_>>()?;
        resized += loaded.iter().filter(|(_, r)| *r).count();
        let views: Vec<u8> = loaded.into_iter().flat_map(|(d, _)| d).collect();
        let mut metadata = shard.file.header.metadata.clone();
        metadata.insert(meta::CONFIG.into(), config.canonical_json());
        let f = ids.len();
        let mut tensors = Vec::new();
        for name in &shard.file.header.order {
            let (Some(info), Some(def)) = (shard.file.header.tensors.get(name), tensor_def(name))
            else {
                return Err(Error::shard_file(
                    &path,
                    format!("unexpected tensor {name}"),
                ));
            };
            let data: Cow<'_, [u8]> = match name.as_str() {
                tensor::VIEWS => Cow::Borrowed(views.as_slice()),
                tensor::MASKS => Cow::Owned(vec![1u8; f * k * (w * h) as usize]),
                tensor::COVERAGE => Cow::Owned(crate::bank::shard::f32_bytes(std::iter::repeat_n(
                    1.0,
                    f * k,
                ))),
                _ => Cow::Borrowed(shard.tensor_bytes(name)),
            };
            tensors.push(TensorData {
                spec: TensorSpec {
                    name: def.name,
                    dtype: info.dtype,
                    shape: info.shape.clone(),
                },
                chunks: vec![data],
            });
        }
        write_shard(dir, &entry.file, &metadata, tensors)?;
        for _ in 0..f {
            progress.frame_done(k as u64, false);
        }
        progress.shard_done(&entry.file, f, false);
    }
    Ok(resized)
}

/// Reads one replacement view at the bank's size `w×h` (resizing a larger image of the same
/// aspect ratio); returns its RGB bytes and whether it was resized.
fn load_view(path: &Path, id: &str, v: usize, w: u32, h: u32) -> Result<(Vec<u8>, bool)> {
    let img: Rgb8 = read_rgb(path).map_err(|msg| Error::Frame {
        frame_id: id.to_string(),
        path: path.to_path_buf(),
        msg: format!("view {v}: {msg}"),
    })?;
    if (img.width, img.height) == (w, h) {
        return Ok((img.data, false));
    }
    let same_aspect = u64::from(img.width) * u64::from(h) == u64::from(img.height) * u64::from(w);
    if img.width < w || !same_aspect {
        return Err(Error::Frame {
            frame_id: id.to_string(),
            path: path.to_path_buf(),
            msg: format!(
                "view {v} is {}x{}; expected the bank's {w}x{h} or a larger image of the same aspect ratio",
                img.width, img.height
            ),
        });
    }
    Ok((resize_rgb(&img, w, h).data, true))
}
