//! Reading a view bank: `index.json`, then every shard memory-mapped (no full reads) and checked
//! against the schema of `viewbank::schema` (names, dtypes, shapes via `shard_tensors`). Tensor
//! data is decoded per frame on demand from the mapped bytes.

use crate::actions::ACTION_DIM;
use crate::error::{Result, TrainError};
use memmap2::Mmap;
use std::path::{Path, PathBuf};
use viewbank::bank::{BankIndex, ShardHeader, read_shard_header};
use viewbank::schema::{self, ShardDims, meta, tensor};

/// One memory-mapped shard.
struct Shard {
    header: ShardHeader,
    map: Mmap,
    frames: usize,
}

/// An open bank.
pub struct Bank {
    pub root: PathBuf,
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

impl Bank {
    /// Opens `root` (the directory holding `index.json`).
    pub fn open(root: &Path) -> Result<Bank> {
        let index = read_index(root)?;
        let (views, height, width) = (
            index.views as usize,
            index.height as usize,
            index.width as usize,
        );
        let mut shards = Vec::new();
        let (mut horizon, mut state_dim) = (None, None::<Option<usize>>);
        let (mut frame_ids, mut episodes, mut instructions, mut locs) =
            (vec![], vec![], vec![], vec![]);
        for (s, entry) in index.shards.iter().enumerate() {
            let path = root.join(&entry.file);
            let actual = std::fs::metadata(&path)
                .map_err(|e| TrainError::io("opening shard", &path, e))?
                .len();
            if actual < entry.bytes {
                return Err(TrainError::Truncated {
                    expected_bytes: entry.bytes,
                    actual_bytes: actual,
                    path,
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
            let header = read_shard_header(&path).map_err(TrainError::Shard)?;
            let fmt = header
                .metadata
                .get(meta::FORMAT)
                .map(String::as_str)
                .unwrap_or("");
            if fmt != schema::FORMAT {
                return Err(TrainError::FormatVersion {
                    found: fmt.to_string(),
                    expected: schema::FORMAT.to_string(),
                    path,
                });
            }
            let actions = header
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
                    path,
                });
            }
            let state = header
                .tensors
                .get(tensor::STATE)
                .and_then(|st| st.shape.get(1).copied());
            // T and S must agree across shards: take them from the first, check the rest.
            let t = *horizon.get_or_insert(t);
            let state = *state_dim.get_or_insert(state);
            let dims = ShardDims {
                frames: entry.frames,
                views,
                height,
                width,
                actions: Some((t, d)),
                state,
            };
            check_tensors(&header, &dims, &path)?;
            let ids: Vec<String> =
                meta_json(&header, meta::FRAME_IDS, &path)?.ok_or_else(|| {
                    TrainError::Metadata {
                        key: meta::FRAME_IDS.into(),
                        msg: "missing".into(),
                        path: path.clone(),
                    }
                })?;
            if ids.len() != entry.frames {
                return Err(TrainError::Metadata {
                    key: meta::FRAME_IDS.into(),
                    msg: format!("{} ids for {} frames", ids.len(), entry.frames),
                    path,
                });
            }
            let eps: Vec<Option<String>> =
                meta_json(&header, meta::EPISODES, &path)?.unwrap_or_else(|| vec![None; ids.len()]);
            let ins: Vec<Option<String>> = meta_json(&header, meta::INSTRUCTIONS, &path)?
                .unwrap_or_else(|| vec![None; ids.len()]);
            if eps.len() != ids.len() || ins.len() != ids.len() {
                return Err(TrainError::Metadata {
                    key: meta::EPISODES.into(),
                    msg: "episodes / instructions lists differ in length from frame_ids".into(),
                    path,
                });
            }
            let file = std::fs::File::open(&path)
                .map_err(|e| TrainError::io("opening shard", &path, e))?;
            let map =
                map_file(&file).map_err(|e| TrainError::io("memory-mapping shard", &path, e))?;
            if map.len() as u64 != header.file_bytes {
                return Err(TrainError::Truncated {
                    expected_bytes: header.file_bytes,
                    actual_bytes: map.len() as u64,
                    path,
                });
            }
            locs.extend((0..entry.frames).map(|f| (s, f)));
            frame_ids.extend(ids);
            episodes.extend(eps);
            instructions.extend(ins);
            shards.push(Shard {
                header,
                map,
                frames: entry.frames,
            });
        }
        if locs.is_empty() {
            return Err(TrainError::Index {
                msg: "the bank has no frames".into(),
                path: root.join(schema::INDEX_FILE),
            });
        }
        Ok(Bank {
            root: root.to_path_buf(),
            horizon: horizon.unwrap_or(0),
            state_dim: state_dim.flatten(),
            index,
            shards,
            locs,
            frame_ids,
            episodes,
            instructions,
        })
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

    pub fn frame_id(&self, i: usize) -> &str {
        &self.frame_ids[i]
    }

    pub fn episode(&self, i: usize) -> Option<&str> {
        self.episodes[i].as_deref()
    }

    pub fn instruction(&self, i: usize) -> Option<&str> {
        self.instructions[i].as_deref()
    }

    /// The bytes of tensor `name` for frame `i`: the frame's slab of the `[f, ...]` tensor.
    fn slab(&self, i: usize, name: &str) -> &[u8] {
        let (s, f) = self.locs[i];
        let sh = &self.shards[s];
        // Present and tiled as checked in `open`.
        let all = sh.header.tensor_bytes(&sh.map, name).unwrap_or(&[]);
        let per = all.len() / sh.frames.max(1);
        all.get(f * per..(f + 1) * per).unwrap_or(&[])
    }

    /// Robot-frame absolute targets `[T]` of frame `i`.
    pub fn actions(&self, i: usize) -> Vec<[f64; ACTION_DIM]> {
        let v = f32s(self.slab(i, tensor::ACTIONS));
        v.chunks_exact(ACTION_DIM)
            .map(|c| std::array::from_fn(|j| f64::from(c[j])))
            .collect()
    }

    /// The state of frame `i` (`S` values), when the bank has one.
    pub fn state(&self, i: usize) -> Option<Vec<f32>> {
        self.state_dim.map(|_| f32s(self.slab(i, tensor::STATE)))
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

    /// Synthesized view `k` of frame `i`, RGB8 `[H, W, 3]`.
    pub fn view(&self, i: usize, k: usize) -> &[u8] {
        let all = self.slab(i, tensor::VIEWS);
        let per = all.len() / self.views().max(1);
        all.get(k * per..(k + 1) * per).unwrap_or(&[])
    }
}

#[allow(unsafe_code)]
fn map_file(file: &std::fs::File) -> std::io::Result<Mmap> {
    // SAFETY: the map is read-only and private to this process. A bank must not be rewritten
    // while it is being trained on (viewbank writes new files under temporary names and renames
    // them, which leaves an existing mapping intact); truncation by another process would be UB,
    // as with every mmap reader.
    unsafe { Mmap::map(file) }
}

fn read_index(root: &Path) -> Result<BankIndex> {
    let path = root.join(schema::INDEX_FILE);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| TrainError::io("reading bank index", &path, e))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| TrainError::Index {
        msg: format!("not JSON ({e})"),
        path: path.clone(),
    })?;
    let found = value.get("format").and_then(|f| f.as_str()).unwrap_or("");
    if found != schema::FORMAT {
        return Err(TrainError::FormatVersion {
            found: found.into(),
            expected: schema::FORMAT.into(),
            path,
        });
    }
    serde_json::from_value(value).map_err(|e| TrainError::Index {
        msg: format!("{e}"),
        path,
    })
}

/// Checks every tensor the schema implies: present, with its dtype and shape.
fn check_tensors(header: &ShardHeader, dims: &ShardDims, path: &Path) -> Result<()> {
    for spec in schema::shard_tensors(dims) {
        let Some(info) = header.tensors.get(spec.name) else {
            return Err(TrainError::MissingTensor {
                tensor: spec.name.into(),
                path: path.into(),
            });
        };
        if info.dtype != spec.dtype {
            return Err(TrainError::DTypeMismatch {
                tensor: spec.name.into(),
                expected: spec.dtype.name().into(),
                actual: info.dtype.name().into(),
                path: path.into(),
            });
        }
        if info.shape != spec.shape {
            return Err(TrainError::ShapeMismatch {
                tensor: spec.name.into(),
                expected: spec.shape,
                actual: info.shape.clone(),
                path: path.into(),
            });
        }
    }
    Ok(())
}

fn meta_json<T: serde::de::DeserializeOwned>(
    header: &ShardHeader,
    key: &str,
    path: &Path,
) -> Result<Option<T>> {
    header
        .metadata
        .get(key)
        .map(|s| serde_json::from_str(s))
        .transpose()
        .map_err(|e| TrainError::Metadata {
            key: key.into(),
            msg: format!("bad JSON ({e})"),
            path: path.into(),
        })
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn mat(b: &[u8], k: usize) -> [f64; 16] {
    let b = b.get(k * 128..(k + 1) * 128).unwrap_or(&[]);
    let mut m = [0.0; 16];
    for (j, c) in b.chunks_exact(8).enumerate() {
        m[j] = f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
    }
    m
}

#[cfg(test)]
#[path = "bank_tests.rs"]
mod tests;
