//! Reading a view bank through viewbank's one bank reader (`viewbank::bank::reader`):
//! `index.json` and the format check, every shard's header checked against the schema, then
//! memory-mapped (no full reads); tensor data is decoded per frame on demand from the mapped
//! bytes with the reader's little-endian views.

use crate::actions::ACTION_DIM;
use crate::error::{Result, TrainError};
use memmap2::Mmap;
use std::path::{Path, PathBuf};
use viewbank::bank::reader::{self, ShardData, ShardFile, read_f32s, read_f64s};
use viewbank::bank::{BankIndex, SchemaViolation, ShardEntry};
use viewbank::schema::{self, ShardDims, meta, tensor};

/// One memory-mapped shard.
struct Shard {
    data: ShardData<Mmap>,
}

/// An open bank.
pub struct Bank {
    /// The bank directory.
    pub root: PathBuf,
    /// Its `index.json`.
    pub index: BankIndex,
    /// Chunk length T.
    pub horizon: usize,
    /// State size S, when the bank has `state`.
    pub state_dim: Option<usize>,
    shards: Vec<Shard>,
    /// (shard, frame within the shard) of each bank frame, in index order.
    locs: Vec<(usize, usize)>,
    frame_ids: Vec<String>,
    episodes: Vec<Option<String>>,
    instructions: Vec<Option<String>>,
}

/// What one shard adds to the bank's per-frame lists.
struct ShardFrames {
    ids: Vec<String>,
    episodes: Vec<Option<String>>,
    instructions: Vec<Option<String>>,
}

impl Bank {
    /// Opens `root` (the directory holding `index.json`).
    pub fn open(root: &Path) -> Result<Bank> {
        let index = reader::read_index(root)?;
        let mut bank = Bank {
            root: root.to_path_buf(),
            index,
            horizon: 0,
            state_dim: None,
            shards: Vec::new(),
            locs: Vec::new(),
            frame_ids: Vec::new(),
            episodes: Vec::new(),
            instructions: Vec::new(),
        };
        let mut dims_seen: Option<(usize, Option<usize>)> = None;
        for (s, entry) in bank.index.shards.clone().iter().enumerate() {
            let path = root.join(&entry.file);
            check_size(root, entry, &path)?;
            let file = ShardFile::open_header(&path)?;
            file.check_format()?;
            // T and S must agree across shards: take them from the first, check the rest.
            let (t, state) = *dims_seen.get_or_insert(action_dims(&file, entry)?);
            let dims = ShardDims {
                frames: entry.frames,
                views: bank.index.views as usize,
                height: bank.index.height as usize,
                width: bank.index.width as usize,
                actions: Some((t, ACTION_DIM)),
                state,
                action_valid: file.has_tensor(viewbank::schema::tensor::ACTION_VALID),
                lerobot: false,
            };
            // Extra tensors are left to `viewbank verify`; every tensor read here must conform.
            if let Some(violation) = file
                .schema_violations(&dims)
                .into_iter()
                .find(|v| !matches!(v, SchemaViolation::Unexpected { .. }))
            {
                return Err(viewbank::Error::Schema { violation, path }.into());
            }
            let frames = shard_frames(&file, entry.frames)?;
            let map = map_shard(&path)?;
            let data = ShardData::from_bytes(&path, map)?;
            if data.bytes.len() as u64 != file.header.file_bytes {
                return Err(TrainError::Truncated {
                    expected_bytes: file.header.file_bytes,
                    actual_bytes: data.bytes.len() as u64,
                    path,
                });
            }
            bank.locs.extend((0..entry.frames).map(|f| (s, f)));
            bank.frame_ids.extend(frames.ids);
            bank.episodes.extend(frames.episodes);
            bank.instructions.extend(frames.instructions);
            bank.shards.push(Shard { data });
        }
        if bank.locs.is_empty() {
            return Err(TrainError::Index {
                msg: "the bank has no frames".into(),
                path: root.join(schema::INDEX_FILE),
            });
        }
        (bank.horizon, bank.state_dim) = dims_seen.unwrap_or((0, None));
        Ok(bank)
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.locs.len()
    }

    /// Whether the bank has no frames (never true for an opened bank).
    pub fn is_empty(&self) -> bool {
        self.locs.is_empty()
    }

    /// Synthesized views per frame K.
    pub fn views(&self) -> usize {
        self.index.views as usize
    }

    /// `(height, width)` of every image.
    pub fn image_size(&self) -> (usize, usize) {
        (self.index.height as usize, self.index.width as usize)
    }

    /// The id of frame `i`.
    pub fn frame_id(&self, i: usize) -> &str {
        &self.frame_ids[i]
    }

    /// The episode of frame `i`, when the bank has episodes.
    pub fn episode(&self, i: usize) -> Option<&str> {
        self.episodes[i].as_deref()
    }

    /// The instruction of frame `i`, when the bank has instructions.
    pub fn instruction(&self, i: usize) -> Option<&str> {
        self.instructions[i].as_deref()
    }

    /// The bytes of tensor `name` for frame `i`: the frame's slab of the `[f, ...]` tensor.
    fn slab(&self, i: usize, name: &str) -> &[u8] {
        let (s, f) = self.locs[i];
        // Present and tiled as checked in `open`.
        self.shards[s].data.tensor(name).map_or(&[], |t| t.frame(f))
    }

    /// Robot-frame absolute targets `[T]` of frame `i`.
    pub fn actions(&self, i: usize) -> Vec<[f64; ACTION_DIM]> {
        let v = read_f32s(self.slab(i, tensor::ACTIONS));
        v.chunks_exact(ACTION_DIM)
            .map(|c| std::array::from_fn(|j| f64::from(c[j])))
            .collect()
    }

    /// Per chunk position of frame `i`, whether the action is real: the bank's `action_valid`
    /// (0 = padding past the episode's end), or all true for banks written before it existed.
    pub fn action_valid(&self, i: usize) -> Vec<bool> {
        let slab = self.slab(i, tensor::ACTION_VALID);
        if slab.len() == self.horizon {
            slab.iter().map(|&b| b != 0).collect()
        } else {
            vec![true; self.horizon]
        }
    }

    /// The state of frame `i` (`S` values), when the bank has one.
    pub fn state(&self, i: usize) -> Option<Vec<f32>> {
        self.state_dim
            .map(|_| read_f32s(self.slab(i, tensor::STATE)))
    }

    /// `cam_from_robot` of frame `i` (row-major 4×4).
    pub fn cam_from_robot(&self, i: usize) -> [f64; 16] {
        mat(self.slab(i, tensor::CAM_FROM_ROBOT), 0)
    }

    /// `cam_k_from_robot` of view `k` of frame `i` (row-major 4×4).
    pub fn cam_k_from_robot(&self, i: usize, k: usize) -> [f64; 16] {
        mat(self.slab(i, tensor::CAM_K_FROM_ROBOT), k)
    }

    /// The original image of frame `i`, RGB8 `[H, W, 3]`.
    pub fn source_image(&self, i: usize) -> &[u8] {
        self.slab(i, tensor::SOURCE_IMAGE)
    }

    /// The validity mask of synthesized view `k` of frame `i`, 0/1 `[H, W]`.
    pub fn mask(&self, i: usize, k: usize) -> &[u8] {
        let all = self.slab(i, tensor::MASKS);
        let per = all.len() / self.views().max(1);
        all.get(k * per..(k + 1) * per).unwrap_or(&[])
    }

    /// Synthesized view `k` of frame `i`, RGB8 `[H, W, 3]`.
    pub fn view(&self, i: usize, k: usize) -> &[u8] {
        let all = self.slab(i, tensor::VIEWS);
        let per = all.len() / self.views().max(1);
        all.get(k * per..(k + 1) * per).unwrap_or(&[])
    }
}

/// The shard's size against `index.json` (a shorter file is a truncated copy).
fn check_size(root: &Path, entry: &ShardEntry, path: &Path) -> Result<()> {
    let actual = std::fs::metadata(path)
        .map_err(|e| TrainError::io("opening shard", path, e))?
        .len();
    if actual < entry.bytes {
        return Err(TrainError::Truncated {
            expected_bytes: entry.bytes,
            actual_bytes: actual,
            path: path.to_path_buf(),
        });
    }
    if actual != entry.bytes {
        return Err(TrainError::Index {
            msg: format!(
                "{} has {actual} bytes, index.json says {}",
                entry.file, entry.bytes
            ),
            path: root.join(schema::INDEX_FILE),
        });
    }
    Ok(())
}

/// `(T, S)` of a shard: its `actions` must be `[f, T, 8]`.
fn action_dims(file: &ShardFile, entry: &ShardEntry) -> Result<(usize, Option<usize>)> {
    let path = &file.path;
    let actions = file
        .header
        .tensors
        .get(tensor::ACTIONS)
        .ok_or_else(|| TrainError::NoActions { path: path.clone() })?;
    let (t, d) = match actions.shape[..] {
        [_, t, d] if t > 0 => (t, d),
        _ => (0, 0),
    };
    if d != ACTION_DIM {
        return Err(TrainError::ShapeMismatch {
            tensor: tensor::ACTIONS.into(),
            expected: vec![entry.frames, t.max(1), ACTION_DIM],
            actual: actions.shape.clone(),
            path: path.clone(),
        });
    }
    let state = file
        .header
        .tensors
        .get(tensor::STATE)
        .and_then(|st| st.shape.get(1).copied());
    Ok((t, state))
}

/// Frame ids, episodes and instructions of a shard of `frames` frames.
fn shard_frames(file: &ShardFile, frames: usize) -> Result<ShardFrames> {
    let ids = file.frame_ids()?;
    if ids.len() != frames {
        return Err(TrainError::Metadata {
            key: meta::FRAME_IDS.into(),
            msg: format!("{} ids for {frames} frames", ids.len()),
            path: file.path.clone(),
        });
    }
    let episodes = file.episodes()?.unwrap_or_else(|| vec![None; ids.len()]);
    let instructions = file
        .instructions()?
        .unwrap_or_else(|| vec![None; ids.len()]);
    if episodes.len() != ids.len() || instructions.len() != ids.len() {
        return Err(TrainError::Metadata {
            key: meta::EPISODES.into(),
            msg: "episodes / instructions lists differ in length from frame_ids".into(),
            path: file.path.clone(),
        });
    }
    Ok(ShardFrames {
        ids,
        episodes,
        instructions,
    })
}

fn map_shard(path: &Path) -> Result<Mmap> {
    let file = std::fs::File::open(path).map_err(|e| TrainError::io("opening shard", path, e))?;
    map_file(&file).map_err(|e| TrainError::io("memory-mapping shard", path, e))
}

#[allow(unsafe_code)]
fn map_file(file: &std::fs::File) -> std::io::Result<Mmap> {
    // SAFETY: the map is read-only and private to this process. A bank must not be rewritten
    // while it is being trained on (viewbank writes new files under temporary names and renames
    // them, which leaves an existing mapping intact); truncation by another process would be UB,
    // as with every mmap reader.
    unsafe { Mmap::map(file) }
}

fn mat(b: &[u8], k: usize) -> [f64; 16] {
    let v = read_f64s(b.get(k * 128..(k + 1) * 128).unwrap_or(&[]));
    std::array::from_fn(|j| v.get(j).copied().unwrap_or(0.0))
}

#[cfg(test)]
#[path = "bank_tests.rs"]
mod tests;
