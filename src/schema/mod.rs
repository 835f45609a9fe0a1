//! The bank schema, in ONE place: format version, tensor names, dtypes, shapes, metadata keys
//! and file names. The shard writer, `verify`, `index`, `inspect` and the training crate's reader
//! all use these definitions, so they cannot drift. docs/FORMAT.md describes the same schema.
//! Adding a tensor: an entry in [`TENSORS`] and a field of [`FrameRecord`].

use crate::camera::Intrinsics;
use nalgebra::Matrix4;
use std::borrow::Cow;

mod layout;
mod source;
mod violation;

pub use layout::{ShardLayout, parse_shard_file_name, shard_file_name};
pub use source::LeRobotRow;
pub use violation::SchemaViolation;

/// The format tag in every shard's `__metadata__` and in `index.json`.
pub const FORMAT: &str = "viewbank/1";
/// The bank's index file.
pub const INDEX_FILE: &str = "index.json";

/// Tensor names.
pub mod tensor {
    /// U8 `[f, H, W, 3]`: the original image at the bank size.
    pub const SOURCE_IMAGE: &str = "source_image";
    /// U8 `[f, K, H, W, 3]`: the synthesized views (holes black).
    pub const VIEWS: &str = "views";
    /// BOOL `[f, K, H, W]`: 1 where a view pixel was hit by a point.
    pub const MASKS: &str = "masks";
    /// F32 `[f, K]`: valid pixels / all pixels per view.
    pub const COVERAGE: &str = "coverage";
    /// F64 `[f, K, 4, 4]`: the sampled ΔT of each view.
    pub const CAM_K_FROM_CAM: &str = "cam_k_from_cam";
    /// F64 `[f, K, 4, 4]`: `cam_k_from_cam · cam_from_robot`.
    pub const CAM_K_FROM_ROBOT: &str = "cam_k_from_robot";
    /// F64 `[f, 4, 4]`: the calibrated extrinsics.
    pub const CAM_FROM_ROBOT: &str = "cam_from_robot";
    /// F64 `[f, 3, 3]`: K at the bank size.
    pub const INTRINSICS: &str = "intrinsics";
    /// I64 `[f]`: the frame's 0-based manifest position.
    pub const FRAME_INDEX: &str = "frame_index";
    /// F32 `[f, T, D]`: robot-frame action chunk (when the manifest has actions).
    pub const ACTIONS: &str = "actions";
    /// F32 `[f, S]`: robot state (when the manifest has it).
    pub const STATE: &str = "state";
    /// BOOL `[f, T]`: 1 where the action chunk's position is a real action, 0 where it is
    /// padding past the episode's end (a repeat of its last action); with `actions`.
    pub const ACTION_VALID: &str = "action_valid";
    /// I64 `[f]`: the LeRobot row's global `index` (LeRobot inputs only).
    pub const LEROBOT_INDEX: &str = "lerobot_index";
    /// I64 `[f]`: the LeRobot `episode_index`.
    pub const LEROBOT_EPISODE_INDEX: &str = "lerobot_episode_index";
    /// I64 `[f]`: the LeRobot `frame_index` (the row's position within its episode).
    pub const LEROBOT_FRAME_INDEX: &str = "lerobot_frame_index";
    /// I64 `[f]`: the LeRobot `task_index` (its string is in the config's `source.tasks`).
    pub const LEROBOT_TASK_INDEX: &str = "lerobot_task_index";
    /// F32 `[f]`: the LeRobot `timestamp`, seconds since the episode's start.
    pub const LEROBOT_TIMESTAMP: &str = "lerobot_timestamp";
}

/// `__metadata__` keys (all values are strings; JSON where noted).
pub mod meta {
    /// `viewbank/1`.
    pub const FORMAT: &str = "format";
    /// JSON array of the frame ids written, in order.
    pub const FRAME_IDS: &str = "frame_ids";
    /// JSON array of episode names (null where a frame has none); only when the manifest has any.
    pub const EPISODES: &str = "episodes";
    /// JSON array of instructions (null where a frame has none); only when the manifest has any.
    pub const INSTRUCTIONS: &str = "instructions";
    /// Canonical JSON of every setting that affects the bytes.
    pub const CONFIG: &str = "config";
    /// The shard number s.
    pub const SHARD: &str = "shard";
    /// s · frames_per_shard: the first manifest frame index the shard covers.
    pub const FIRST_FRAME_INDEX: &str = "first_frame_index";
    /// Number of frames in the manifest.
    pub const MANIFEST_FRAMES: &str = "manifest_frames";
    /// JSON array of `{"id", "frame_index", "reason"}` for the shard's failed frames.
    pub const FAILED: &str = "failed";
    /// JSON array of `{"episode", "slots": [{"attempt", "min_coverage", "reached"}, ...]}` for
    /// the episodes with a frame in the shard's range; only with `--perturb-per episode`.
    pub const EPISODE_VIEWS: &str = "episode_views";
    /// BLAKE3 (hex) of what the shard was made from: its frames' image and depth file bytes,
    /// the calibration they used and the values passed through (docs/FORMAT.md). Resuming
    /// rebuilds a shard whose inputs no longer match.
    pub const INPUTS_BLAKE3: &str = "inputs_blake3";
}

/// Element types used by banks (safetensors dtype names).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    U8,
    Bool,
    F32,
    F64,
    I64,
}

impl DType {
    /// The safetensors name.
    pub fn name(self) -> &'static str {
        match self {
            DType::U8 => "U8",
            DType::Bool => "BOOL",
            DType::F32 => "F32",
            DType::F64 => "F64",
            DType::I64 => "I64",
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::U8 | DType::Bool => 1,
            DType::F32 => 4,
            DType::F64 | DType::I64 => 8,
        }
    }

    /// Parses a safetensors dtype name.
    pub fn from_name(s: &str) -> Option<Self> {
        Some(match s {
            "U8" => DType::U8,
            "BOOL" => DType::Bool,
            "F32" => DType::F32,
            "F64" => DType::F64,
            "I64" => DType::I64,
            _ => return None,
        })
    }
}

/// One tensor's name, dtype and shape.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// The tensor's name.
    pub name: &'static str,
    /// Element type.
    pub dtype: DType,
    /// Shape.
    pub shape: Vec<usize>,
}

impl TensorSpec {
    /// Size of the data in bytes.
    pub fn bytes(&self) -> usize {
        self.shape.iter().product::<usize>() * self.dtype.size()
    }
}

/// Dimensions that fix a shard's tensor shapes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShardDims {
    /// Frames written in the shard.
    pub frames: usize,
    /// Views per frame.
    pub views: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Image width, pixels.
    pub width: usize,
    /// `(T, D)` of the actions when the manifest has them.
    pub actions: Option<(usize, usize)>,
    /// `S` of the state when the manifest has it.
    pub state: Option<usize>,
    /// Whether the shard has `action_valid` (every bank written with actions has it; banks
    /// written before it existed have none, and read as all valid).
    pub action_valid: bool,
    /// Whether the shard has the `lerobot_*` tensors (LeRobot inputs).
    pub lerobot: bool,
}

/// One frame's contribution to a shard: the value of every per-frame tensor. The writer turns a
/// shard's records into its tensors through [`TENSORS`].
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRecord {
    /// The frame's 0-based position in the manifest (`frame_index`).
    pub frame_index: usize,
    /// The original image at the bank's size, RGB8 `[H, W, 3]`.
    pub source_image: Vec<u8>,
    /// One RGB8 `[H, W, 3]` buffer per kept view (K of them).
    pub views: Vec<Vec<u8>>,
    /// One 0/1 `[H, W]` mask per kept view.
    pub masks: Vec<Vec<u8>>,
    /// Coverage (valid pixels / all pixels) per view.
    pub coverage: Vec<f32>,
    /// The sampled ΔT of each view (maps the original camera frame into view k's).
    pub cam_k_from_cam: Vec<Matrix4<f64>>,
    /// `cam_k_from_cam · cam_from_robot` of each view.
    pub cam_k_from_robot: Vec<Matrix4<f64>>,
    /// The frame's calibrated extrinsics (robot frame → camera frame).
    pub cam_from_robot: Matrix4<f64>,
    /// K at the bank's image size.
    pub intrinsics: Intrinsics,
    /// `T×D` robot-frame action chunk, row-major, when the dataset has actions.
    pub actions: Option<Vec<f32>>,
    /// `S` state values, when the dataset has a state.
    pub state: Option<Vec<f32>>,
    /// `T` validity flags of the action chunk (all true when the input has none).
    pub action_valid: Option<Vec<bool>>,
    /// The LeRobot row of the frame (LeRobot inputs).
    pub lerobot: Option<LeRobotRow>,
}

/// Byte chunks of a tensor's data, concatenated in order.
pub type Chunks = Vec<Cow<'static, [u8]>>;

/// One tensor of the schema: its name, dtype, shape, where it goes in the file, and how a
/// frame's value is written. Adding a tensor is one entry in [`TENSORS`] (and a field of
/// [`FrameRecord`]); the writer, `verify` and every reader follow this table.
pub struct TensorDef {
    /// The tensor's name in the shard.
    pub name: &'static str,
    /// Its element type.
    pub dtype: DType,
    /// Its shape in a shard of these dimensions; `None` when the shard has no such tensor.
    pub shape: fn(&ShardDims) -> Option<Vec<usize>>,
    /// An image tensor (views, masks, source image): stored first when H·W is a multiple of 8.
    pub image: bool,
    /// Appends one frame's data (little-endian); image buffers move out of the record.
    pub encode: fn(&mut FrameRecord, &mut Chunks),
}

fn f64_chunk(out: &mut Chunks, values: impl IntoIterator<Item = f64>) {
    out.push(Cow::Owned(
        values.into_iter().flat_map(f64::to_le_bytes).collect(),
    ));
}

fn f32_chunk(out: &mut Chunks, values: impl IntoIterator<Item = f32>) {
    out.push(Cow::Owned(
        values.into_iter().flat_map(f32::to_le_bytes).collect(),
    ));
}

fn i64_chunk(out: &mut Chunks, values: impl IntoIterator<Item = i64>) {
    out.push(Cow::Owned(
        values.into_iter().flat_map(i64::to_le_bytes).collect(),
    ));
}

/// Row-major entries of 4×4 matrices.
fn row_major4(ms: &[Matrix4<f64>]) -> impl Iterator<Item = f64> + '_ {
    ms.iter()
        .flat_map(|m| (0..4).flat_map(move |i| (0..4).map(move |j| m[(i, j)])))
}

/// Every tensor of the schema, in file order within each group (images, then the rest).
pub static TENSORS: [TensorDef; 17] = [
    TensorDef {
        name: tensor::VIEWS,
        dtype: DType::U8,
        shape: |d| Some(vec![d.frames, d.views, d.height, d.width, 3]),
        image: true,
        encode: |r, out| out.extend(std::mem::take(&mut r.views).into_iter().map(Cow::Owned)),
    },
    TensorDef {
        name: tensor::MASKS,
        dtype: DType::Bool,
        shape: |d| Some(vec![d.frames, d.views, d.height, d.width]),
        image: true,
        encode: |r, out| out.extend(std::mem::take(&mut r.masks).into_iter().map(Cow::Owned)),
    },
    TensorDef {
        name: tensor::SOURCE_IMAGE,
        dtype: DType::U8,
        shape: |d| Some(vec![d.frames, d.height, d.width, 3]),
        image: true,
        encode: |r, out| out.push(Cow::Owned(std::mem::take(&mut r.source_image))),
    },
    TensorDef {
        name: tensor::CAM_FROM_ROBOT,
        dtype: DType::F64,
        shape: |d| Some(vec![d.frames, 4, 4]),
        image: false,
        encode: |r, out| f64_chunk(out, row_major4(std::slice::from_ref(&r.cam_from_robot))),
    },
    TensorDef {
        name: tensor::CAM_K_FROM_CAM,
        dtype: DType::F64,
        shape: |d| Some(vec![d.frames, d.views, 4, 4]),
        image: false,
        encode: |r, out| f64_chunk(out, row_major4(&r.cam_k_from_cam)),
    },
    TensorDef {
        name: tensor::CAM_K_FROM_ROBOT,
        dtype: DType::F64,
        shape: |d| Some(vec![d.frames, d.views, 4, 4]),
        image: false,
        encode: |r, out| f64_chunk(out, row_major4(&r.cam_k_from_robot)),
    },
    TensorDef {
        name: tensor::INTRINSICS,
        dtype: DType::F64,
        shape: |d| Some(vec![d.frames, 3, 3]),
        image: false,
        encode: |r, out| {
            let k = r.intrinsics.matrix();
            f64_chunk(out, (0..3).flat_map(|i| (0..3).map(move |j| k[(i, j)])));
        },
    },
    TensorDef {
        name: tensor::FRAME_INDEX,
        dtype: DType::I64,
        shape: |d| Some(vec![d.frames]),
        image: false,
        encode: |r, out| out.push(Cow::Owned((r.frame_index as i64).to_le_bytes().to_vec())),
    },
    TensorDef {
        name: tensor::LEROBOT_INDEX,
        dtype: DType::I64,
        shape: |d| d.lerobot.then(|| vec![d.frames]),
        image: false,
        encode: |r, out| i64_chunk(out, r.lerobot.map(|l| l.index)),
    },
    TensorDef {
        name: tensor::LEROBOT_EPISODE_INDEX,
        dtype: DType::I64,
        shape: |d| d.lerobot.then(|| vec![d.frames]),
        image: false,
        encode: |r, out| i64_chunk(out, r.lerobot.map(|l| l.episode_index)),
    },
    TensorDef {
        name: tensor::LEROBOT_FRAME_INDEX,
        dtype: DType::I64,
        shape: |d| d.lerobot.then(|| vec![d.frames]),
        image: false,
        encode: |r, out| i64_chunk(out, r.lerobot.map(|l| l.frame_index)),
    },
    TensorDef {
        name: tensor::LEROBOT_TASK_INDEX,
        dtype: DType::I64,
        shape: |d| d.lerobot.then(|| vec![d.frames]),
        image: false,
        encode: |r, out| i64_chunk(out, r.lerobot.map(|l| l.task_index)),
    },
    TensorDef {
        name: tensor::ACTIONS,
        dtype: DType::F32,
        shape: |d| d.actions.map(|(t, dd)| vec![d.frames, t, dd]),
        image: false,
        encode: |r, out| f32_chunk(out, r.actions.clone().unwrap_or_default()),
    },
    TensorDef {
        name: tensor::COVERAGE,
        dtype: DType::F32,
        shape: |d| Some(vec![d.frames, d.views]),
        image: false,
        encode: |r, out| f32_chunk(out, r.coverage.iter().copied()),
    },
    TensorDef {
        name: tensor::STATE,
        dtype: DType::F32,
        shape: |d| d.state.map(|s| vec![d.frames, s]),
        image: false,
        encode: |r, out| f32_chunk(out, r.state.clone().unwrap_or_default()),
    },
    TensorDef {
        name: tensor::LEROBOT_TIMESTAMP,
        dtype: DType::F32,
        shape: |d| d.lerobot.then(|| vec![d.frames]),
        image: false,
        encode: |r, out| f32_chunk(out, r.lerobot.map(|l| l.timestamp)),
    },
    TensorDef {
        name: tensor::ACTION_VALID,
        dtype: DType::Bool,
        shape: |d| match (d.actions, d.action_valid) {
            (Some((t, _)), true) => Some(vec![d.frames, t]),
            _ => None,
        },
        image: false,
        encode: |r, out| {
            let valid = r
                .action_valid
                .iter()
                .flatten()
                .map(|&b| u8::from(b))
                .collect();
            out.push(Cow::Owned(valid));
        },
    },
];

/// The definition of tensor `name`, if the schema has one.
pub fn tensor_def(name: &str) -> Option<&'static TensorDef> {
    TENSORS.iter().find(|t| t.name == name)
}

/// The tensors of a shard in file order. Every tensor's data starts at an offset that is a
/// multiple of its element size: when H·W is a multiple of 8 (so each frame's images and masks
/// take a multiple of 8 bytes), the images come first — views, masks, source image — and then
/// the F64, I64 and F32 tensors; otherwise the widest elements come first (F64, I64, F32, then
/// the bytes). The views-first order lets `generate` stream a shard's views to disk frame by
/// frame. Readers use the header's offsets, never this order.
pub fn shard_tensors(d: &ShardDims) -> Vec<TensorSpec> {
    let group = |image: bool| {
        TENSORS
            .iter()
            .filter(move |t| t.image == image)
            .filter_map(|t| {
                (t.shape)(d).map(|shape| TensorSpec {
                    name: t.name,
                    dtype: t.dtype,
                    shape,
                })
            })
    };
    let first = views_first(d);
    group(first).chain(group(!first)).collect()
}

/// The data of tensor `name` for `records` (in order), as chunks. The image buffers move out of
/// the records, so that each is freed as soon as it is on disk.
pub fn encode_tensor(name: &str, records: &mut [FrameRecord]) -> Option<Chunks> {
    let def = tensor_def(name)?;
    let mut out = Vec::with_capacity(records.len());
    for r in records {
        (def.encode)(r, &mut out);
    }
    Some(out)
}

/// Whether a shard of these dimensions stores its images first (see [`shard_tensors`]).
pub fn views_first(d: &ShardDims) -> bool {
    (d.height * d.width).is_multiple_of(8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_names_round_trip() {
        assert_eq!(shard_file_name(3), "shard-00003.safetensors");
        assert_eq!(parse_shard_file_name("shard-00003.safetensors"), Some(3));
        assert_eq!(parse_shard_file_name("shard-3.safetensors"), None);
        assert_eq!(
            parse_shard_file_name(".shard-00003.safetensors.tmp-1"),
            None
        );
    }

    #[test]
    fn file_order_keeps_alignment() {
        for (frames, height, width, actions, state) in [
            (3, 5, 7, Some((4, 8)), Some(3)),
            (1, 1, 1, Some((3, 1)), Some(1)),
            (16, 480, 640, Some((8, 7)), Some(5)),
            (5, 72, 96, None, None),
            (2, 6, 4, Some((1, 1)), None),
            (7, 3, 3, None, Some(1)),
        ] {
            let d = ShardDims {
                frames,
                views: 3,
                height,
                width,
                actions,
                state,
                action_valid: actions.is_some(),
                lerobot: frames % 2 == 1,
            };
            let order = shard_tensors(&d);
            assert_eq!(order[0].name == tensor::VIEWS, views_first(&d));
            assert_eq!(views_first(&d), (height * width) % 8 == 0);
            let mut offset = 0;
            for t in order {
                assert_eq!(offset % t.dtype.size(), 0, "{} misaligned in {d:?}", t.name);
                offset += t.bytes();
            }
        }
    }
}
