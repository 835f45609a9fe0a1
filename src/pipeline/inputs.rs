//! What a shard is made from, as one BLAKE3 digest (`inputs_blake3` in the shard's metadata):
//! resuming compares it with the inputs as they are now and rebuilds a shard whose inputs
//! changed, instead of keeping it because its config matches.
//!
//! The digest covers, for each of the shard's frames in manifest order: the frame id; the
//! image file's path (relative to the dataset) and the BLAKE3 of its bytes, and where in that
//! file the frame is (a video time, a parquet row); the same for the depth file; the camera
//! size, intrinsics, `cam_from_robot` and depth scale the frame used; and the values passed
//! through to the bank (episode, instruction, actions and their validity, state, LeRobot row).
//! Each field is length-prefixed, so no two different inputs hash alike by concatenation.
//!
//! A file that many frames share (a video, a LeRobot data parquet holding PNG bytes) is hashed
//! once per run; a per-frame image or depth file is hashed each time it is needed, so the
//! cache stays small however many frames the dataset has.
//!
//! With `--perturb-per episode` a shard's views depend on every frame of its episodes, so its
//! digest covers those: the digest of each of its episodes (the frames' fields as above,
//! computed once per run and cached by episode name, 32 bytes each), in order.

use crate::digest::file_blake3;
use crate::error::{Error, Result};
use crate::input::{DepthAt, Frame, ImageAt};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// File digests of one run, with the shared files' digests cached.
#[derive(Default)]
pub(crate) struct InputDigests {
    shared: Mutex<HashMap<PathBuf, [u8; 32]>>,
    /// Digests of whole episodes (`--perturb-per episode`), by episode name.
    episodes: Mutex<HashMap<String, [u8; 32]>>,
}

impl InputDigests {
    /// The digest of the inputs of `frames` (one shard's, in manifest order), hex.
    pub fn shard(&self, root: &Path, frames: &[Frame]) -> Result<String> {
        let mut h = blake3::Hasher::new();
        field(&mut h, b"viewbank inputs/1");
        for f in frames {
            self.frame(&mut h, root, f)?;
        }
        Ok(h.finalize().to_hex().to_string())
    }

    /// The digest of a shard whose views depend on whole episodes (`--perturb-per
    /// episode`): each episode's name and the digest of its frames, in order; an episode's
    /// digest is computed once per run.
    pub fn shard_of_episodes(&self, root: &Path, episodes: &[(&str, &[Frame])]) -> Result<String> {
        let mut h = blake3::Hasher::new();
        field(&mut h, b"viewbank inputs/episodes/1");
        for &(name, frames) in episodes {
            let cached = self
                .episodes
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .get(name)
                .copied();
            let d = match cached {
                Some(d) => d,
                None => {
                    let mut e = blake3::Hasher::new();
                    for f in frames {
                        self.frame(&mut e, root, f)?;
                    }
                    let d: [u8; 32] = e.finalize().into();
                    self.episodes
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .insert(name.to_string(), d);
                    d
                }
            };
            field(&mut h, name.as_bytes());
            field(&mut h, &d);
        }
        Ok(h.finalize().to_hex().to_string())
    }

    fn frame(&self, h: &mut blake3::Hasher, root: &Path, f: &Frame) -> Result<()> {
        field(h, f.id.as_bytes());
        field(h, relative(root, &f.image).as_bytes());
        let shared = !matches!(f.image_at, ImageAt::File);
        field(h, &self.file(&f.image, shared, &f.id)?);
        match &f.image_at {
            ImageAt::File => field(h, b"file"),
            ImageAt::VideoTime(t) => field(h, &t.to_le_bytes()),
            ImageAt::ParquetRow { column, index } => {
                field(h, column.as_bytes());
                field(h, &index.to_le_bytes());
            }
            ImageAt::TfRecord {
                feature,
                offset,
                len,
                step,
            } => {
                field(h, feature.as_bytes());
                for n in [*offset, *len, *step as u64] {
                    field(h, &n.to_le_bytes());
                }
            }
        }
        match &f.depth {
            Some(d) => {
                field(h, relative(root, d).as_bytes());
                let shared = !matches!(f.depth_at, DepthAt::File);
                field(h, &self.file(d, shared, &f.id)?);
            }
            None => field(h, b""),
        }
        match &f.depth_at {
            DepthAt::File => {} // as before sensor depth, so older banks keep their digests
            DepthAt::VideoTime {
                time_s,
                quantization: q,
            } => {
                field(h, b"depth video");
                field(
                    h,
                    &f64s(&[
                        *time_s,
                        q.depth_min_m,
                        q.depth_max_m,
                        q.shift_m,
                        f64::from(u8::from(q.use_log)),
                    ]),
                );
            }
            DepthAt::ParquetRow {
                column,
                index,
                unit_m,
            } => {
                field(h, b"depth image");
                field(h, column.as_bytes());
                field(h, &index.to_le_bytes());
                field(h, &f64s(&[unit_m.unwrap_or(f64::NAN)]));
            }
        }
        let k = &f.k;
        let numbers: Vec<f64> = [f64::from(f.width), f64::from(f.height)]
            .into_iter()
            .chain([k.fx, k.fy, k.cx, k.cy, k.skew])
            .chain(f.cam_from_robot.iter().copied())
            .chain([f.depth_scale])
            .collect();
        field(h, &f64s(&numbers));
        optional(h, f.episode.as_deref().map(str::as_bytes));
        optional(h, f.instruction.as_deref().map(str::as_bytes));
        let actions = f.actions.as_ref().map(|a| {
            let mut b = (a.steps as u64).to_le_bytes().to_vec();
            b.extend((a.dims as u64).to_le_bytes());
            b.extend(a.data.iter().flat_map(|v| v.to_le_bytes()));
            b
        });
        optional(h, actions.as_deref());
        let valid: Option<Vec<u8>> = f
            .action_valid
            .as_ref()
            .map(|v| v.iter().map(|&b| u8::from(b)).collect());
        optional(h, valid.as_deref());
        let state: Option<Vec<u8>> = f
            .state
            .as_ref()
            .map(|s| s.iter().flat_map(|v| v.to_le_bytes()).collect());
        optional(h, state.as_deref());
        let row = f.lerobot.map(|r| {
            [r.index, r.episode_index, r.frame_index, r.task_index]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .chain(r.timestamp.to_le_bytes())
                .collect::<Vec<u8>>()
        });
        optional(h, row.as_deref());
        Ok(())
    }

    /// BLAKE3 of a file's bytes; cached when the file is `shared` by many frames.
    fn file(&self, path: &Path, shared: bool, frame_id: &str) -> Result<[u8; 32]> {
        if shared && let Some(d) = self.lock().get(path) {
            return Ok(*d);
        }
        let d = file_blake3(path).map_err(|msg| Error::Frame {
            frame_id: frame_id.to_string(),
            msg: format!("hashing its input: {msg}"),
            path: path.to_path_buf(),
        })?;
        if shared {
            self.lock().insert(path.to_path_buf(), d);
        }
        Ok(d)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<PathBuf, [u8; 32]>> {
        // A panic elsewhere cannot leave the map half-updated: insert is one call.
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// A path relative to the dataset directory (so that moving the dataset keeps its digests).
fn relative(root: &Path, path: &Path) -> String {
    path.strip_prefix(root)
        .unwrap_or(path)
        .to_string_lossy()
        .into_owned()
}

fn field(h: &mut blake3::Hasher, bytes: &[u8]) {
    h.update(&(bytes.len() as u64).to_le_bytes());
    h.update(bytes);
}

fn optional(h: &mut blake3::Hasher, bytes: Option<&[u8]>) {
    match bytes {
        Some(b) => {
            h.update(&[1]);
            field(h, b);
        }
        None => {
            h.update(&[0]);
        }
    }
}

fn f64s(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_length_prefixed() {
        let digest = |parts: &[&[u8]]| {
            let mut h = blake3::Hasher::new();
            for p in parts {
                field(&mut h, p);
            }
            h.finalize()
        };
        assert_ne!(digest(&[b"ab", b"c"]), digest(&[b"a", b"bc"]));
    }
}
