//! The bank schema, in ONE place: format version, tensor names, dtypes, shapes, metadata keys
//! and file names. The shard writer, `verify`, `index`, `inspect` and the training crate's reader
//! all use these definitions, so they cannot drift. docs/FORMAT.md describes the same schema.

/// The format tag in every shard's `__metadata__` and in `index.json`.
pub const FORMAT: &str = "viewbank/1";
/// The bank's index file.
pub const INDEX_FILE: &str = "index.json";

/// Tensor names.
pub mod tensor {
    pub const SOURCE_IMAGE: &str = "source_image";
    pub const VIEWS: &str = "views";
    pub const MASKS: &str = "masks";
    pub const COVERAGE: &str = "coverage";
    pub const CAM_K_FROM_CAM: &str = "cam_k_from_cam";
    pub const CAM_K_FROM_ROBOT: &str = "cam_k_from_robot";
    pub const CAM_FROM_ROBOT: &str = "cam_from_robot";
    pub const INTRINSICS: &str = "intrinsics";
    pub const FRAME_INDEX: &str = "frame_index";
    pub const ACTIONS: &str = "actions";
    pub const STATE: &str = "state";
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
    pub name: &'static str,
    pub dtype: DType,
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
    pub height: usize,
    pub width: usize,
    /// `(T, D)` of the actions when the manifest has them.
    pub actions: Option<(usize, usize)>,
    /// `S` of the state when the manifest has it.
    pub state: Option<usize>,
}

/// The tensors of a shard in file order. Every tensor's data starts at an offset that is a
/// multiple of its element size: when H·W is a multiple of 8 (so each frame's images and masks
/// take a multiple of 8 bytes), the images come first — views, masks, source image — and then
/// the F64, I64 and F32 tensors; otherwise the widest elements come first (F64, I64, F32, then
/// the bytes). The views-first order lets `generate` stream a shard's views to disk frame by
/// frame. Readers use the header's offsets, never this order.
pub fn shard_tensors(d: &ShardDims) -> Vec<TensorSpec> {
    let (f, k, h, w) = (d.frames, d.views, d.height, d.width);
    let spec = |name, dtype, shape: &[usize]| TensorSpec {
        name,
        dtype,
        shape: shape.to_vec(),
    };
    let images = [
        spec(tensor::VIEWS, DType::U8, &[f, k, h, w, 3]),
        spec(tensor::MASKS, DType::Bool, &[f, k, h, w]),
        spec(tensor::SOURCE_IMAGE, DType::U8, &[f, h, w, 3]),
    ];
    let mut wide = vec![
        spec(tensor::CAM_FROM_ROBOT, DType::F64, &[f, 4, 4]),
        spec(tensor::CAM_K_FROM_CAM, DType::F64, &[f, k, 4, 4]),
        spec(tensor::CAM_K_FROM_ROBOT, DType::F64, &[f, k, 4, 4]),
        spec(tensor::INTRINSICS, DType::F64, &[f, 3, 3]),
        spec(tensor::FRAME_INDEX, DType::I64, &[f]),
    ];
    if let Some((t, dd)) = d.actions {
        wide.push(spec(tensor::ACTIONS, DType::F32, &[f, t, dd]));
    }
    wide.push(spec(tensor::COVERAGE, DType::F32, &[f, k]));
    if let Some(s) = d.state {
        wide.push(spec(tensor::STATE, DType::F32, &[f, s]));
    }
    if views_first(d) {
        images.into_iter().chain(wide).collect()
    } else {
        wide.into_iter().chain(images).collect()
    }
}

/// Whether a shard of these dimensions stores its images first (see [`shard_tensors`]).
pub fn views_first(d: &ShardDims) -> bool {
    (d.height * d.width).is_multiple_of(8)
}

/// File name of shard s: `shard-NNNNN.safetensors`.
pub fn shard_file_name(shard: usize) -> String {
    format!("shard-{shard:05}.safetensors")
}

/// Parses a shard file name back to its number.
pub fn parse_shard_file_name(name: &str) -> Option<usize> {
    let digits = name.strip_prefix("shard-")?.strip_suffix(".safetensors")?;
    if digits.len() != 5 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// Whether a file name is a temporary file of this tool (left by a killed run).
pub fn is_temp_file_name(name: &str) -> bool {
    name.starts_with('.') && name.contains(".tmp-")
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
