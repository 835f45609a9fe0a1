//! Decoding frames' images wherever they are: image files, video files (one `ffmpeg` per
//! camera, reading forward, never a seek per frame) and PNG bytes inside a data parquet; and
//! LeRobot sensor depth the same ways (a 12-bit depth video, a depth image in the parquet).
//! Used by the pipeline's geometry stage, which asks for frames in manifest order.

use super::parquet::{Table, as_i64, get, image_bytes};
use crate::error::{Error, Result};
use crate::imageio::{DepthMap, Rgb8, decode_rgb_at_most, read_rgb_at_most};
use crate::input::tiff::{GraySamples, decode_gray_tiff, is_tiff};
use crate::input::video::{VideoDecoder, VideoPixels};
use crate::input::{DepthAt, Frame, ImageAt};
use std::collections::HashMap;
use std::path::PathBuf;

pub use super::video::TOLERANCE_S;
/// A later frame more than this far ahead of a decoder's position restarts it with one seek
/// instead of decoding the gap, seconds.
pub const SEEK_GAP_S: f64 = 5.0;
/// A (re)started decoder starts this long before the first time it is asked for, seconds, so
/// that float rounding of `from_timestamp + timestamp` cannot drop the frame.
pub const SEEK_MARGIN_S: f64 = 0.25;

/// Cached rows of one parquet row group's image column.
struct ImageRows {
    file: PathBuf,
    column: String,
    rows: HashMap<u64, Vec<u8>>,
}

/// Decodes frames' images (and LeRobot sensor depth); keeps one video decoder and one
/// image-row cache per camera, for its images and for its depth.
#[derive(Default)]
pub struct FrameDecoder {
    videos: HashMap<String, VideoDecoder>,
    images: HashMap<String, ImageRows>,
    depth_videos: HashMap<String, VideoDecoder>,
    depth_images: HashMap<String, ImageRows>,
    /// Per RLDS image feature, the images of the last record read: its shard, place, steps.
    records: HashMap<
        String,
        (
            PathBuf,
            crate::input::rlds::tfrecord::RecordAt,
            Vec<Vec<u8>>,
        ),
    >,
}

impl FrameDecoder {
    /// A decoder with nothing open.
    pub fn new() -> Self {
        FrameDecoder::default()
    }

    /// The RGB8 image of `frame`, checked against its camera's size.
    pub fn decode(&mut self, frame: &Frame) -> Result<Rgb8> {
        let fail = |msg: String| Error::Frame {
            frame_id: frame.id.clone(),
            msg,
            path: frame.image.clone(),
        };
        let image = match &frame.image_at {
            ImageAt::File => {
                read_rgb_at_most(&frame.image, frame.width, frame.height).map_err(fail)?
            }
            ImageAt::VideoTime(t) => {
                let rgb = video_frame(
                    &mut self.videos,
                    frame,
                    &frame.image,
                    *t,
                    VideoPixels::Rgb24,
                )
                .map_err(|m| fail(episode_msg(frame, m)))?;
                Rgb8 {
                    width: frame.width,
                    height: frame.height,
                    data: rgb,
                }
            }
            ImageAt::ParquetRow { column, index } => {
                let bytes = image_row(&mut self.images, frame, &frame.image, column, *index)?;
                decode_rgb_at_most(&bytes, frame.width, frame.height)
                    .map_err(|m| fail(episode_msg(frame, format!("`{column}`: {m}"))))?
            }
            ImageAt::TfRecord {
                feature,
                offset,
                len,
                step,
            } => {
                let at = crate::input::rlds::tfrecord::RecordAt {
                    offset: *offset,
                    len: *len,
                };
                let cached = self
                    .records
                    .get(feature)
                    .filter(|(p, a, _)| *p == frame.image && *a == at);
                if cached.is_none() {
                    let images = crate::input::rlds::record_images(&frame.image, feature, at)
                        .map_err(|m| fail(format!("`{feature}`: {m}")))?;
                    self.records
                        .insert(feature.clone(), (frame.image.clone(), at, images));
                }
                let bytes = self
                    .records
                    .get(feature)
                    .and_then(|(_, _, images)| images.get(*step))
                    .ok_or_else(|| fail(format!("`{feature}` has no step {step}")))?;
                decode_rgb_at_most(bytes, frame.width, frame.height)
                    .map_err(|m| fail(format!("`{feature}` step {step}: {m}")))?
            }
        };
        frame.check_size("image", (image.width, image.height), &frame.image)?;
        Ok(image)
    }

    /// A LeRobot frame's sensor depth in metres (`depth_at` a depth video or a parquet depth
    /// image), checked against its camera's size; 0.0 where the depth is missing (docs/FORMAT.md).
    pub fn decode_depth(&mut self, frame: &Frame) -> Result<DepthMap> {
        let path = frame.depth.clone().unwrap_or_default();
        let fail = |msg: String| Error::Frame {
            frame_id: frame.id.clone(),
            msg: episode_msg(frame, msg),
            path: path.clone(),
        };
        let (w, h) = (frame.width, frame.height);
        let depth_m = match &frame.depth_at {
            DepthAt::File => {
                return Err(fail(
                    "has a depth file, not LeRobot sensor depth (an internal mix-up)".into(),
                ));
            }
            DepthAt::VideoTime {
                time_s,
                quantization,
            } => {
                let bytes = video_frame(
                    &mut self.depth_videos,
                    frame,
                    &path,
                    *time_s,
                    VideoPixels::Gray12le,
                )
                .map_err(&fail)?;
                let codes: Vec<u16> = bytes
                    .chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]]))
                    .collect();
                let mut out = Vec::with_capacity(codes.len());
                quantization.metres(&codes, &mut out);
                out
            }
            DepthAt::ParquetRow {
                column,
                index,
                unit_m,
            } => {
                let bytes = image_row(&mut self.depth_images, frame, &path, column, *index)?;
                let (size, mut m) = depth_image_metres(&bytes, *unit_m, w, h)
                    .map_err(|m| fail(format!("`{column}`: {m}")))?;
                frame.check_size("depth", size, &path)?;
                for d in &mut m {
                    if !(d.is_finite() && *d > 0.0) {
                        *d = 0.0;
                    }
                }
                m
            }
        };
        Ok(DepthMap {
            width: w,
            height: h,
            depth_m,
        })
    }
}

/// The next frame at `time_s` of `path` from the camera's decoder in `videos`, (re)started when
/// the file changes or the time jumps back or ahead by more than [`SEEK_GAP_S`].
fn video_frame(
    videos: &mut HashMap<String, VideoDecoder>,
    frame: &Frame,
    path: &std::path::Path,
    time_s: f64,
    pixels: VideoPixels,
) -> std::result::Result<Vec<u8>, String> {
    let reuse = videos.get(&frame.camera).is_some_and(|d| {
        d.path() == path
            && d.last_time_s()
                .is_none_or(|last| time_s > last - TOLERANCE_S && time_s - last < SEEK_GAP_S)
    });
    if !reuse {
        let start = (time_s - SEEK_MARGIN_S).max(0.0);
        let d = VideoDecoder::open(path, frame.width, frame.height, start, pixels)?;
        videos.insert(frame.camera.clone(), d);
    }
    let d = videos.get_mut(&frame.camera).ok_or("no decoder")?;
    d.frame_at(time_s, TOLERANCE_S)
}

/// A depth image's size and metres: lerobot's one-channel TIFF (16-bit × `unit_m`, default
/// millimetres; float × `unit_m`, default metres) or a 16-bit grey PNG (× `unit_m`, default
/// millimetres), refused from its header when larger than `max_w`×`max_h`.
fn depth_image_metres(
    bytes: &[u8],
    unit_m: Option<f64>,
    max_w: u32,
    max_h: u32,
) -> std::result::Result<((u32, u32), Vec<f32>), String> {
    if is_tiff(bytes) {
        let t = decode_gray_tiff(bytes, max_w, max_h)?;
        let m = match t.samples {
            GraySamples::U16(v) => {
                let s = unit_m.unwrap_or(0.001);
                v.iter().map(|&x| (f64::from(x) * s) as f32).collect()
            }
            GraySamples::F32(v) => {
                let s = unit_m.unwrap_or(1.0);
                v.iter().map(|&x| (f64::from(x) * s) as f32).collect()
            }
        };
        return Ok(((t.width, t.height), m));
    }
    let map = crate::imageio::decode_depth_png(bytes, unit_m.unwrap_or(0.001), max_w, max_h)?;
    Ok(((map.width, map.height), map.depth_m))
}

/// The bytes of `column` at row `index` of the parquet `file`, through the camera's cache in
/// `cache` (one row group read per miss).
fn image_row(
    cache: &mut HashMap<String, ImageRows>,
    frame: &Frame,
    file: &std::path::Path,
    column: &str,
    index: u64,
) -> Result<Vec<u8>> {
    let cached = cache
        .get_mut(&frame.camera)
        .filter(|c| c.file == file && c.column == column);
    if let Some(c) = cached
        && let Some(b) = c.rows.remove(&index)
    {
        return Ok(b);
    }
    let t = Table::open(file)?;
    let mut rows = HashMap::new();
    t.for_each_row(&["index", column], Some(index..index + 1), |row| {
        let i = get(row, "index").and_then(as_i64).and_then(|i| u64::try_from(i).ok());
        match (i, get(row, column).and_then(image_bytes)) {
            (Some(i), Some(b)) if i >= index => {
                rows.insert(i, b.to_vec());
            }
            (Some(_), Some(_)) => {}
            (i, _) => {
                return Err(Error::Frame {
                    frame_id: frame.id.clone(),
                    msg: episode_msg(frame, format!(
                        "row index {}: `{column}` holds no image bytes (expected struct<bytes, path>)",
                        i.map_or("?".to_string(), |i| i.to_string())
                    )),
                    path: file.to_path_buf(),
                });
            }
        }
        Ok(true)
    })?;
    let bytes = rows.remove(&index).ok_or_else(|| Error::Frame {
        frame_id: frame.id.clone(),
        msg: episode_msg(frame, format!("no row with index {index} in this file")),
        path: file.to_path_buf(),
    })?;
    cache.insert(
        frame.camera.clone(),
        ImageRows {
            file: file.to_path_buf(),
            column: column.to_string(),
            rows,
        },
    );
    Ok(bytes)
}

fn episode_msg(frame: &Frame, msg: String) -> String {
    match &frame.lerobot {
        Some(r) => format!(
            "episode {}, frame {}: {msg}",
            r.episode_index, r.frame_index
        ),
        None => msg,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // A one-strip little-endian TIFF, as PIL writes lerobot's depth images.
    use crate::input::tiff::tests::tiff;

    #[test]
    fn depth_images_follow_their_unit() {
        let mm: Vec<u8> = [0u16, 1500].iter().flat_map(|v| v.to_le_bytes()).collect();
        let m: Vec<u8> = [0.25f32, 2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let cases = [
            (tiff(2, 1, 16, 1, &mm), None, [0.0, 1.5]), // lerobot's "mm" for uint16
            (tiff(2, 1, 16, 1, &mm), Some(0.0005), [0.0, 0.75]),
            (tiff(2, 1, 32, 3, &m), None, [0.25, 2.0]), // "m" for float
            (tiff(2, 1, 32, 3, &m), Some(0.001), [0.00025, 0.002]),
        ];
        for (bytes, unit, want) in cases {
            let (size, d) = depth_image_metres(&bytes, unit, 2, 1).unwrap();
            assert_eq!(size, (2, 1));
            for (a, b) in d.iter().zip(want) {
                assert!(
                    (f64::from(*a) - b).abs() < 1e-7,
                    "{unit:?}: {d:?} vs {want:?}"
                );
            }
        }
        let mut png = Vec::new();
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(2, 1, vec![0u16, 1500])
            .unwrap()
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let (_, d) = depth_image_metres(&png, Some(0.001), 2, 1).unwrap();
        assert_eq!(d, vec![0.0, 1.5]);
        assert!(
            depth_image_metres(&png, None, 1, 1).is_err(),
            "larger than its camera"
        );
    }
}
