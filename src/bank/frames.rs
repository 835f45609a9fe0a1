//! One way out of a bank: its frames in order, each with every tensor decoded (views, masks,
//! extrinsics, intrinsics, actions, `action_valid`, state), its id and source metadata
//! (episode, instruction, the LeRobot row). Streams one shard at a time: memory is one shard,
//! whatever the bank's size. Exporters, `preview` and anyone reading a bank whole use this.
//!
//! Every shard is checked before its frames are yielded: its bytes against the digest
//! `index.json` records (BLAKE3, or SHA-256 for older banks) and its header against the
//! schema, so nothing corrupt or relabelled is ever read as data.

use super::index::BankIndex;
use super::reader::{ShardData, read_f32s, read_f64s, read_i64s, read_index};
use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use crate::schema::{FrameRecord, LeRobotRow, tensor};
use nalgebra::Matrix4;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};

/// One frame of a bank, decoded.
#[derive(Clone, Debug, PartialEq)]
pub struct BankFrame {
    /// The frame's id.
    pub id: String,
    /// Its episode name, when the input had one.
    pub episode: Option<String>,
    /// Its language instruction, when the input had one.
    pub instruction: Option<String>,
    /// The shard it is in (its number).
    pub shard: usize,
    /// Every tensor's value for this frame (the schema's record).
    pub record: FrameRecord,
}

/// The frames of a bank in manifest order, one shard in memory at a time.
pub struct BankFrames {
    bank: PathBuf,
    index: BankIndex,
    next_shard: usize,
    /// Frames of the next shard to drop (set by [`BankFrames::skip_to`]).
    skip_in_shard: usize,
    pending: VecDeque<BankFrame>,
}

impl BankFrames {
    /// Opens the bank's `index.json` (checked by [`read_index`]); no shard is read yet.
    pub fn open(bank: &Path) -> Result<BankFrames> {
        Ok(BankFrames {
            bank: bank.to_path_buf(),
            index: read_index(bank)?,
            next_shard: 0,
            skip_in_shard: 0,
            pending: VecDeque::new(),
        })
    }

    /// The bank's index.
    pub fn index(&self) -> &BankIndex {
        &self.index
    }

    /// Moves to written frame `i` (0-based, over all shards): the next item is that frame;
    /// the shards before it are not read. Past the last frame, the iteration ends.
    pub fn skip_to(&mut self, i: usize) {
        self.pending.clear();
        let mut before = 0;
        for (s, e) in self.index.shards.iter().enumerate() {
            if i < before + e.frames {
                self.next_shard = s;
                self.skip_in_shard = i - before;
                return;
            }
            before += e.frames;
        }
        self.next_shard = self.index.shards.len();
    }

    /// Reads, checks and decodes the next shard's frames.
    fn load_next_shard(&mut self) -> Result<()> {
        let entry = &self.index.shards[self.next_shard];
        let path = self.bank.join(&entry.file);
        let bytes = std::fs::read(&path).map_err(|e| Error::io("reading shard", &path, e))?;
        check_digest(
            &path,
            &bytes,
            entry.blake3.as_deref(),
            entry.sha256.as_deref(),
        )?;
        let data = ShardData::from_bytes(&path, bytes)?;
        let (views, h, w) = (
            self.index.views as usize,
            self.index.height as usize,
            self.index.width as usize,
        );
        let dims = data.file.dims(views, h, w);
        data.file.check_schema(&dims)?;
        let shard = crate::schema::parse_shard_file_name(&entry.file).unwrap_or(self.next_shard);
        let mut frames: VecDeque<BankFrame> = decode_shard(&data, shard, &dims)?.into();
        frames.drain(..self.skip_in_shard.min(frames.len()));
        self.skip_in_shard = 0;
        self.pending = frames;
        self.next_shard += 1;
        Ok(())
    }
}

impl Iterator for BankFrames {
    type Item = Result<BankFrame>;

    fn next(&mut self) -> Option<Result<BankFrame>> {
        while self.pending.is_empty() {
            if self.next_shard >= self.index.shards.len() {
                return None;
            }
            if let Err(e) = self.load_next_shard() {
                // Stop after an error: the next call ends the iteration.
                self.next_shard = self.index.shards.len();
                return Some(Err(e));
            }
        }
        self.pending.pop_front().map(Ok)
    }
}

/// The bank's frames in order (see [`BankFrames`]).
pub fn read_frames(bank: &Path) -> Result<BankFrames> {
    BankFrames::open(bank)
}

/// Checks a shard's bytes against the digest its index entry records.
fn check_digest(path: &Path, bytes: &[u8], b3: Option<&str>, sha: Option<&str>) -> Result<()> {
    let (what, recorded, now) = match (b3, sha) {
        (Some(r), _) => ("BLAKE3", r, blake3::hash(bytes).to_hex().to_string()),
        (None, Some(r)) => {
            use sha2::Digest;
            (
                "SHA-256",
                r,
                crate::digest::hex(&sha2::Sha256::digest(bytes)),
            )
        }
        (None, None) => return Ok(()),
    };
    if recorded != now {
        return Err(Error::shard_file(
            path,
            format!(
                "{what} digest {now} differs from the {recorded} index.json records (the shard changed after it was written; regenerate it)"
            ),
        ));
    }
    Ok(())
}

/// Every frame of a checked shard, decoded.
fn decode_shard(
    data: &ShardData<Vec<u8>>,
    shard: usize,
    dims: &crate::schema::ShardDims,
) -> Result<Vec<BankFrame>> {
    let f = &data.file;
    let ids = f.frame_ids()?;
    let episodes = f.episodes()?;
    let instructions = f.instructions()?;
    let t = |name: &str| data.tensor(name);
    let frame_bytes = |name: &str, i: usize| t(name).map(|v| v.frame(i).to_vec());
    let mut out = Vec::with_capacity(dims.frames);
    for (i, id) in ids.into_iter().enumerate().take(dims.frames) {
        let split = |bytes: Vec<u8>| -> Vec<Vec<u8>> {
            let per = bytes.len() / dims.views.max(1);
            bytes.chunks(per.max(1)).map(<[u8]>::to_vec).collect()
        };
        let mats = |name: &str| -> Vec<Matrix4<f64>> {
            t(name).map_or_else(Vec::new, |v| {
                read_f64s(v.frame(i))
                    .chunks_exact(16)
                    .map(Matrix4::from_row_slice)
                    .collect()
            })
        };
        let k = t(tensor::INTRINSICS).map_or_else(Vec::new, |v| read_f64s(v.frame(i)));
        let int = |name: &str| t(name).map(|v| read_i64s(v.frame(i))[0]);
        let lerobot = int(tensor::LEROBOT_INDEX).map(|index| LeRobotRow {
            index,
            episode_index: int(tensor::LEROBOT_EPISODE_INDEX).unwrap_or_default(),
            frame_index: int(tensor::LEROBOT_FRAME_INDEX).unwrap_or_default(),
            timestamp: t(tensor::LEROBOT_TIMESTAMP)
                .map(|v| read_f32s(v.frame(i))[0])
                .unwrap_or_default(),
            task_index: int(tensor::LEROBOT_TASK_INDEX).unwrap_or_default(),
        });
        let record = FrameRecord {
            frame_index: int(tensor::FRAME_INDEX).unwrap_or_default() as usize,
            source_image: frame_bytes(tensor::SOURCE_IMAGE, i).unwrap_or_default(),
            views: split(frame_bytes(tensor::VIEWS, i).unwrap_or_default()),
            masks: split(frame_bytes(tensor::MASKS, i).unwrap_or_default()),
            coverage: t(tensor::COVERAGE).map_or_else(Vec::new, |v| read_f32s(v.frame(i))),
            cam_k_from_cam: mats(tensor::CAM_K_FROM_CAM),
            cam_k_from_robot: mats(tensor::CAM_K_FROM_ROBOT),
            cam_from_robot: mats(tensor::CAM_FROM_ROBOT)
                .first()
                .copied()
                .unwrap_or_else(Matrix4::identity),
            intrinsics: Intrinsics {
                fx: k.first().copied().unwrap_or_default(),
                skew: k.get(1).copied().unwrap_or_default(),
                cx: k.get(2).copied().unwrap_or_default(),
                fy: k.get(4).copied().unwrap_or_default(),
                cy: k.get(5).copied().unwrap_or_default(),
            },
            actions: t(tensor::ACTIONS).map(|v| read_f32s(v.frame(i))),
            state: t(tensor::STATE).map(|v| read_f32s(v.frame(i))),
            action_valid: frame_bytes(tensor::ACTION_VALID, i)
                .map(|b| b.into_iter().map(|x| x != 0).collect()),
            lerobot,
        };
        out.push(BankFrame {
            id,
            episode: episodes.as_ref().and_then(|e| e.get(i).cloned().flatten()),
            instruction: instructions
                .as_ref()
                .and_then(|e| e.get(i).cloned().flatten()),
            shard,
            record,
        });
    }
    Ok(out)
}
